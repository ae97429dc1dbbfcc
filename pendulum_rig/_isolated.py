"""Run a function in a child process, so that a native crash cannot take the caller down.

A C++ library fed a damaged file can crash the interpreter (a segmentation
fault, an abort) or run for ever; no ``try`` catches either. :func:`run_in_child`
runs the call in a child process and gives back its result, its exception, or
a :class:`ChildFailed` saying how the child died.

Two ways of starting the child:

``"fork"`` (the default on Linux)
    ``os.fork()``: the child is a copy of the caller, with every module
    already imported, and returns its result through a pipe. It costs a few
    milliseconds. The child runs only the given function, pickles the result
    and leaves with ``os._exit`` (no ``atexit`` handlers, no flushing of the
    parent's buffered output a second time).
``"spawn"`` (elsewhere: macOS, Windows)
    A new interpreter (``sys.executable``) runs the function and writes the
    pickled result to a temporary file. It costs an interpreter start-up plus
    the function's imports: with ``standalone=True`` the function's module is
    loaded from its file alone, without the package around it.

Forking a process that has other threads (numpy's BLAS pool is one) is safe
here because the child takes no lock another thread could hold: it imports
nothing (the caller imports what the function needs first), does not log,
and only allocates memory (glibc's allocator is reset at fork) and writes to
its pipe before ``os._exit``.
"""

from __future__ import annotations

import faulthandler
import inspect
import os
import pickle
import select
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .interrupt import INTERRUPT_SIGNALS

__all__ = ["ChildFailed", "run_in_child", "default_method"]

_STDERR_TAIL = 4096  # bytes of the child's stderr kept for the message (an abort's last words)


class ChildFailed(RuntimeError):
    """The child gave no result: killed by a signal, exited with an error status, or ran out of time.

    Attributes
    ----------
    reason : str
        In words, e.g. ``"crashed (signal SIGSEGV)"``,
        ``"did not finish within 30 s (killed)"``, ``"exited with status 1"``.
    signal_name : str or None
        ``"SIGSEGV"``... when a signal ended it.
    timed_out : bool
    stderr_tail : str
        The end of what the child wrote on stderr (often empty).
    """

    def __init__(self, reason: str, *, signal_name: str | None = None, timed_out: bool = False, stderr_tail: str = ""):
        self.reason = reason
        self.signal_name = signal_name
        self.timed_out = timed_out
        self.stderr_tail = stderr_tail
        super().__init__(reason + (f": {stderr_tail}" if stderr_tail else ""))


def default_method() -> str:
    """``"fork"`` on Linux, else ``"spawn"`` (macOS system libraries are not safe to use after fork)."""
    return "fork" if sys.platform.startswith("linux") and hasattr(os, "fork") else "spawn"


def run_in_child(
    func: Callable[..., Any],
    *args: Any,
    timeout_s: float,
    memory_bytes: int | None = None,
    method: str | None = None,
    standalone: bool = False,
) -> Any:
    """Call ``func(*args)`` in a child process and return its result.

    Parameters
    ----------
    func : callable
        A module-level function (``"spawn"`` imports it by name). Its result
        and its exceptions must pickle.
    *args
        Its arguments (they must pickle for ``"spawn"``).
    timeout_s : float
        Wall-clock limit; the child is killed (SIGKILL) when it is exceeded.
    memory_bytes : int, optional
        Linux, ``"fork"``: address space the child may add to what it
        inherits (``RLIMIT_AS``), so that a huge allocation fails in the child
        (a MemoryError or an abort) instead of pushing the machine into swap.
    method : {"fork", "spawn"}, optional
        Default :func:`default_method`.
    standalone : bool, default False
        ``"spawn"`` only: load `func`'s module from its file alone (it must
        import only the standard library and installed packages), which
        avoids importing the package it belongs to.

    Returns
    -------
    object
        What `func` returned.

    Raises
    ------
    Exception
        Whatever `func` raised, re-raised in the caller.
    ChildFailed
        The child gave no result.
    KeyboardInterrupt
        Interrupted (Ctrl-C, or :class:`~pendulum_rig.interrupt.Terminated` for the command line's
        SIGTERM and SIGHUP); the child is killed first.
    """
    method = method or default_method()
    if method == "fork":
        ok, value = _run_forked(func, args, timeout_s, memory_bytes)
    elif method == "spawn":
        ok, value = _run_spawned(func, args, timeout_s, standalone)
    else:
        raise ValueError(f"method must be 'fork' or 'spawn', not {method!r}")
    if ok:
        return value
    raise value


def _signal_name(num: int) -> str:
    try:
        return signal.Signals(num).name
    except ValueError:
        return f"signal {num}"


def _died(status: int, err: bytes) -> ChildFailed:
    tail = err.decode("utf-8", "replace").strip().splitlines()
    tail_s = tail[-1].strip() if tail else ""
    if os.WIFSIGNALED(status):
        name = _signal_name(os.WTERMSIG(status))
        return ChildFailed(f"crashed (signal {name})", signal_name=name, stderr_tail=tail_s)
    return ChildFailed(f"exited with status {os.waitstatus_to_exitcode(status)} without a result", stderr_tail=tail_s)


# -- fork --------------------------------------------------------------------------


def _run_forked(func, args, timeout_s, memory_bytes) -> tuple[bool, Any]:
    r_out, w_out = os.pipe()
    r_err, w_err = os.pipe()
    # SIGINT, SIGTERM and SIGHUP blocked across the fork: Python would run a Ctrl-C's handler inside
    # the at-fork callbacks (logging's lock release), where its KeyboardInterrupt is printed and
    # dropped, and the interrupt lost (the command line's SIGTERM and SIGHUP raise one too). Blocked,
    # it waits for the mask's restore below, in the parent's own code (the child starts with nothing
    # pending)
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(INTERRUPT_SIGNALS))
    try:
        with warnings.catch_warnings():
            # Python 3.12+ warns about fork in a multi-threaded process; see the module docstring
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
    except BaseException:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        raise
    if pid == 0:  # the child: never return into the caller's stack
        status = 70
        try:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            os.close(r_out)
            os.close(r_err)
            _child_setup(w_err, memory_bytes)
            try:
                result = (True, func(*args))
            except BaseException as e:  # handed to the parent, which re-raises it
                result = (False, e)
            try:
                payload = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as e:
                payload = pickle.dumps((False,
                                        TypeError(f"the child's result does not pickle: {type(e).__name__}: {e}")))
            _write_all(w_out, payload)
            status = 0
        finally:
            os._exit(status)

    os.close(w_out)
    os.close(w_err)
    try:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)   # a Ctrl-C during the fork is raised here
        out, err, finished = _collect(r_out, r_err, time.monotonic() + timeout_s)
    except BaseException:
        _kill(pid)
        raise
    finally:
        os.close(r_out)
        os.close(r_err)
    if not finished:
        _kill(pid)
        raise ChildFailed(f"did not finish within {timeout_s:g} s (killed)", timed_out=True, stderr_tail="")
    _, status = os.waitpid(pid, 0)
    if os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and out:
        return pickle.loads(out)
    raise _died(status, err)


def _child_setup(w_err: int, memory_bytes: int | None) -> None:
    # the child's own output would break the caller's one-line error contract:
    # stdout goes nowhere, stderr to the parent (only its last line is kept)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(w_err, 2)
    os.close(devnull)
    os.close(w_err)
    # faulthandler (pytest, python -X faulthandler) keeps its own copy of the caller's stderr:
    # a crash in the child would print a traceback there, which is the caller's to report
    faulthandler.disable()
    if memory_bytes is not None and sys.platform.startswith("linux"):
        try:
            import resource

            with open("/proc/self/statm") as f:
                current = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            _, hard = resource.getrlimit(resource.RLIMIT_AS)
            limit = current + int(memory_bytes)
            if hard != resource.RLIM_INFINITY:
                limit = min(limit, hard)
            resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
        except (OSError, ValueError, ImportError):
            pass  # a limit is a safeguard, not a condition for reading


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]
    os.close(fd)


def _collect(r_out: int, r_err: int, deadline: float) -> tuple[bytes, bytes, bool]:
    """Read both pipes until the child closes them (it exits) or the deadline passes."""
    chunks: list[bytes] = []
    err = b""
    open_fds = {r_out, r_err}
    while open_fds:
        left = deadline - time.monotonic()
        if left <= 0:
            return b"".join(chunks), err, False
        ready, _, _ = select.select(list(open_fds), [], [], left)
        for fd in ready:
            data = os.read(fd, 1 << 20)
            if not data:
                open_fds.discard(fd)
            elif fd == r_out:
                chunks.append(data)
            else:
                err = (err + data)[-_STDERR_TAIL:]
    return b"".join(chunks), err, True


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:
        pass


# -- spawn -------------------------------------------------------------------------

_BOOT = """
import importlib.util, pickle, sys
src, name, inp, out = sys.argv[1:5]
with open(inp, "rb") as f:
    packed = pickle.load(f)
if src:
    spec = importlib.util.spec_from_file_location("_isolated_target", src)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    func, args = getattr(mod, name), packed
else:
    func, args = packed
try:
    result = (True, func(*args))
except BaseException as e:
    result = (False, e)
with open(out, "wb") as f:
    pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
"""


def _run_spawned(func, args, timeout_s, standalone) -> tuple[bool, Any]:
    with tempfile.TemporaryDirectory(prefix="pendulum-child-") as tmp:
        inp, out = Path(tmp) / "in.pkl", Path(tmp) / "out.pkl"
        src = inspect.getfile(func) if standalone else ""
        with open(inp, "wb") as f:
            pickle.dump(args if standalone else (func, args), f, protocol=pickle.HIGHEST_PROTOCOL)
        cmd = [sys.executable, "-c", _BOOT, src, func.__name__, str(inp), str(out)]
        try:
            proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ChildFailed(f"did not finish within {timeout_s:g} s (killed)", timed_out=True) from None
        if proc.returncode == 0 and out.exists():
            with open(out, "rb") as f:
                return pickle.load(f)
        tail = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        tail_s = tail[-1].strip() if tail else ""
        if proc.returncode < 0:
            name = _signal_name(-proc.returncode)
            raise ChildFailed(f"crashed (signal {name})", signal_name=name, stderr_tail=tail_s)
        # Windows reports an access violation as the status 0xC0000005
        raise ChildFailed(f"exited with status {proc.returncode:#x} without a result", stderr_tail=tail_s)
