"""C-compiled copies of small CasADi functions, cached on disk.

CasADi evaluates SX functions in a virtual machine at about 10 ns per
instruction; one RK4 sample of the coupled rig with its Jacobian is about
10,000 instructions, so a long trial spends seconds per Jacobian there.
Compiled C runs the same code 10-20 times faster. :func:`compiled` generates C
for a function and its Jacobian (``jac_<name>``, which CasADi's external
loader picks up, and which ``jac_penalty = 0`` makes the AD of any map of it
use), compiles it once with the system C compiler and caches the shared
library under a hash of the source, so later runs load it at once.

Without a working C compiler the original function is returned, with a
warning: everything still works, only slower.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

__all__ = ["compiled", "compiled_together", "cache_dir", "compiler_available"]

_FLAGS = ("-O2", "-fPIC", "-shared")


def cache_dir() -> Path:
    """Where compiled functions are kept: ``$PENDULUM_MHE_CACHE`` or ``~/.cache/pendulum-mhe``."""
    root = os.environ.get("PENDULUM_MHE_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "pendulum-mhe"


@functools.lru_cache(maxsize=None)
def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def compiler_available() -> bool:
    """Whether a C compiler is there (``$CC``, ``gcc``, ``cc`` or ``clang``): without one nothing is compiled.

    Returns
    -------
    bool
    """
    return _compiler() is not None


def compiled(fun: ca.Function, *, jacobian: bool = True) -> ca.Function:
    """A C-compiled, disk-cached copy of ``fun`` (and of its Jacobian).

    Parameters
    ----------
    fun : casadi.Function
        A function of SX or MX type (any size; intended for small kernels).
    jacobian : bool, default True
        Also compile ``fun.jacobian()`` and make derivative requests use it.

    Returns
    -------
    casadi.Function
        An external function with the same signature, or ``fun`` itself when
        no C compiler works here.
    """
    return compiled_together([fun], jacobian=jacobian)[0]


def compiled_together(funs, *, jacobian: bool = False) -> list[ca.Function]:
    """C-compiled copies of several functions from one generated file (their common code once).

    Parameters
    ----------
    funs : sequence of casadi.Function
        The first one names the library.
    jacobian : bool, default False, keyword-only
        As for :func:`compiled` (for every function).

    Returns
    -------
    list of casadi.Function
        External functions in the order given, or the functions themselves when no C compiler
        works here.
    """
    funs = list(funs)
    cc = _compiler()
    if cc is None:
        warnings.warn("no C compiler found: CasADi functions run uncompiled (slower)", RuntimeWarning, stacklevel=3)
        return funs
    name = funs[0].name()
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for fun in funs:
            gen.add(fun)
            if jacobian:
                gen.add(fun.jacobian())
        gen.generate(tmp + os.sep)
        source = (Path(tmp) / f"{name}.c").read_bytes()
        key = hashlib.sha256(source + " ".join((cc,) + _FLAGS).encode() + ca.__version__.encode()).hexdigest()[:20]
        target = cache_dir() / f"{name}_{key}.so"
        if not target.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(f".{target.name}.{os.getpid()}.tmp")
            cmd = [cc, *_FLAGS, str(Path(tmp) / f"{name}.c"), "-o", str(partial), "-lm"]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    warnings.warn(f"compiling {name} failed ({proc.stderr.strip()[:200]}): running it uncompiled",
                                  RuntimeWarning, stacklevel=3)
                    return funs
                os.replace(partial, target)  # atomic: a half-written library never has the final name
            finally:
                # a failed or interrupted (Ctrl-C) compile leaves no partial library in the cache
                partial.unlink(missing_ok=True)
    opts = {"jac_penalty": 0} if jacobian else {}
    return [ca.external(fun.name(), str(target), opts) for fun in funs]
