"""Write output files atomically: all of the new file or none of it.

A run that is interrupted (an exception, Ctrl-C, a killed job) must never leave
a half-written result that looks complete at the target path: the next run, or a
person, would take it for a finished one. Every writer therefore writes to a
temporary file *in the same directory* (so that the final rename stays on one
file system and is atomic) and renames it over the target with
:func:`os.replace` only once the writer has returned. On failure the temporary
file is removed and a pre-existing target is left untouched.

Examples
--------
>>> import json, tempfile, pathlib
>>> out = pathlib.Path(tempfile.mkdtemp()) / "fit.json"
>>> with atomic_path(out) as tmp:
...     _ = tmp.write_text(json.dumps({"ok": True}))
>>> out.read_text()
'{"ok": true}'
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from .errors import DataError

__all__ = ["atomic_path", "write_text_atomic", "write_bytes_atomic", "save_png"]


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to `path`; move it onto `path` on success.

    Parameters
    ----------
    path : str or PathLike
        The final file. Its directory must exist.
    suffix : str, optional
        How the temporary file's name ends. Defaults to the suffix of `path`,
        so that writers which choose the format from the extension
        (``matplotlib.savefig``) or insist on one (``ezc3d`` appends ``.c3d``
        to any other name) write the right thing to the temporary name.

    Yields
    ------
    Path
        A path that does not exist yet, in the same directory as `path`
        (a hidden name, ``.<name>.<random>.tmp<suffix>``). The body must
        create the file there.

    Raises
    ------
    DataError
        If the directory of `path` does not exist or `path` is a directory.

    Notes
    -----
    The file is flushed to disk (``fsync``) before the rename, so that after
    a power cut the target holds either the old or the new content, never an
    empty file. The temporary file is created by the body, not here, so it
    gets the ordinary permissions (umask) rather than ``mkstemp``'s 0600.
    Any exception in the body (including ``KeyboardInterrupt``) removes the
    temporary file and propagates; the target is not touched.
    """
    target = Path(path)
    parent = target.parent
    if not parent.is_dir():
        raise DataError(target, "path", "a file in an existing directory", f"no directory {str(parent)!r}")
    if target.is_dir():
        raise DataError(target, "path", "a file name", "a directory")
    if suffix is None:
        suffix = target.suffix
    # a random name (not mkstemp) so that the writer creates the file itself,
    # with the same permissions it would give the target
    tmp = parent / f".{target.name}.{secrets.token_hex(6)}.tmp{suffix}"
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:
        with suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(parent)


def write_text_atomic(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    """Write `text` to `path` atomically (see :func:`atomic_path`).

    Parameters
    ----------
    path : str or PathLike
        The file to write; its directory must exist.
    text : str
        The whole content.
    encoding : str, default "utf-8"

    Returns
    -------
    Path
        `path`.
    """
    with atomic_path(path) as tmp:
        # newline="" : write the text as given, no platform translation
        with open(tmp, "w", encoding=encoding, newline="") as f:
            f.write(text)
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically (see :func:`atomic_path`).

    Returns
    -------
    Path
        `path`.
    """
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def save_png(fig, path: str | os.PathLike, *, dpi: int = 100) -> Path:
    """Lay out and write a matplotlib figure as a PNG, atomically; returns the path."""
    path = Path(path)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(directory: Path) -> None:
    # makes the rename itself durable; not possible on every platform
    # (Windows cannot open a directory), and not needed for correctness
    # of the all-or-nothing property, hence best effort
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
