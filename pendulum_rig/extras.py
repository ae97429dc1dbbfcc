"""The optional parts of the package (its extras) and the check that one is installed.

``pip install pendulum-mhe`` installs what identification, estimation and the
demo need. Batch studies on Dask (``batch``, ``study``: Dask's scheduler,
Parquet, the HTML report) and online estimation over the Lab Streaming Layer
(``stream``, ``replay``) are extras: ``pip install "pendulum-mhe[batch]"``,
``"pendulum-mhe[lsl]"``, or ``"pendulum-mhe[all]"``. Whatever needs one calls
:func:`require_extra` first, so that a missing extra is one line naming the
``pip install`` that adds it, not an ``ImportError`` from deep inside a run.

Examples
--------
>>> require_extra("batch", what="a batch")        # installed here: nothing happens
>>> sorted(EXTRAS)
['batch', 'lsl']
"""

from __future__ import annotations

import importlib.util

from .errors import DataError, MissingExtraError

__all__ = ["EXTRAS", "require_extra", "missing_modules"]

#: Each extra's importable modules (pyproject.toml's ``[project.optional-dependencies]``).
EXTRAS: dict[str, tuple[str, ...]] = {
    "batch": ("dask", "distributed", "pyarrow", "jinja2"),
    "lsl": ("pylsl",),
}


def missing_modules(extra: str) -> list[str]:
    """The modules of `extra` that cannot be imported (found without importing them)."""
    if extra not in EXTRAS:
        raise DataError(None, "extra", f"one of {', '.join(sorted(EXTRAS))}", repr(extra))
    missing = []
    for name in EXTRAS[extra]:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):   # a broken install, or a module set to None in sys.modules
            found = False
        if not found:
            missing.append(name)
    return missing


def require_extra(extra: str, *, what: str) -> None:
    """Raise :class:`~pendulum_rig.errors.MissingExtraError` unless every module of `extra` is importable.

    Parameters
    ----------
    extra : {"batch", "lsl"}
    what : str, keyword-only
        What needs it, for the message (``"pendulum-mhe batch"``).
    """
    missing = missing_modules(extra)
    if missing:
        raise MissingExtraError(extra, missing, what)
