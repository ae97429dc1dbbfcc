"""Write output files atomically: all of the new file or none of it.

A run that is interrupted (an exception, Ctrl-C, a killed job) must never leave
a half-written result that looks complete at the target path: the next run, or a
person, would take it for a finished one. Every writer therefore writes to a
temporary file *in the same directory* (so that the final rename stays on one
file system and is atomic) and renames it over the target with
:func:`os.replace` only once the writer has returned and the file is checked.
On failure the temporary file is removed and a pre-existing target is left
untouched.

The file is checked before the rename: :func:`atomic_file` counts the bytes its
writer handed over and compares them with the file's size once it is closed
(and ``fsync``-ed); :func:`atomic_path` (for writers that want a name, such as
ezc3d) takes a ``check`` of the finished file (the C3D writer reads its header
and parameters back and compares its size with what they announce). A full
disk, a quota, a file-size limit, a name too long, a read-only file system or
a missing permission ends in one :class:`~pendulum_rig.errors.OutputError`
naming the target and the cause, whichever writer met it.

Examples
--------
>>> import json, tempfile, pathlib
>>> out = pathlib.Path(tempfile.mkdtemp()) / "fit.json"
>>> with atomic_file(out, "w") as f:
...     _ = f.write(json.dumps({"ok": True}))
>>> out.read_text()
'{"ok": true}'
"""

from __future__ import annotations

import io
import os
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from .errors import DataError, OutputError

__all__ = ["atomic_path", "atomic_file", "write_text_atomic", "write_bytes_atomic", "save_png", "make_dirs",
           "name_max", "path_max", "temp_name", "short_file_error", "restore_on_error", "remove_file"]

#: NAME_MAX and PATH_MAX where the system cannot tell (:func:`os.pathconf` missing or refusing).
DEFAULT_NAME_MAX, DEFAULT_PATH_MAX = 255, 4096
#: The random part of a temporary name: 12 hex digits.
_TOKEN_HEX = 6
#: Inside :func:`restore_on_error`: the files replaced so far, target to the hard link of its old content.
_KEPT: ContextVar[dict[Path, Path] | None] = ContextVar("pendulum_rig_atomic_kept", default=None)


def name_max(directory: str | os.PathLike) -> int:
    """The longest file name, in bytes, the file system of `directory` accepts (``PC_NAME_MAX``; 255 if unknown)."""
    return _pathconf(directory, "PC_NAME_MAX", DEFAULT_NAME_MAX)


def path_max(directory: str | os.PathLike) -> int:
    """The longest path, in bytes and with its final NUL, a system call accepts under `directory`
    (``PC_PATH_MAX``; 4096 if unknown)."""
    return _pathconf(directory, "PC_PATH_MAX", DEFAULT_PATH_MAX)


def _pathconf(directory: str | os.PathLike, name: str, default: int) -> int:
    try:
        value = os.pathconf(directory, name)
    except (OSError, ValueError, AttributeError):   # not POSIX, or not a directory (yet)
        return default
    return value if value > 0 else default


def temp_name(name: str, suffix: str, limit: int = DEFAULT_NAME_MAX, *, token: str | None = None) -> str:
    """The temporary name of an output called `name`: ``.<name>.<12 hex>.tmp<suffix>``, at most `limit` bytes.

    When the whole name would be longer than `limit` (a target name within 22
    bytes of the file system's NAME_MAX), the copy of `name` in it is cut
    short, so that any name the file system accepts can be written. A suffix
    longer than 16 bytes (a name with a dot in the middle) is left out.

    Parameters
    ----------
    name : str
        The target's file name.
    suffix : str
        How the temporary name ends (``".c3d"``: ezc3d insists on it).
    limit : int, default 255
        NAME_MAX of the folder, bytes.
    token : str, optional
        The random part (default: 12 fresh hex digits).

    Examples
    --------
    >>> temp_name("e.csv", ".csv", token="0123456789ab")
    '.e.csv.0123456789ab.tmp.csv'
    >>> len(temp_name("x" * 250 + ".csv", ".csv"))
    255
    """
    if len(os.fsencode(suffix)) > 16:
        suffix = ""
    tail = f".{token or secrets.token_hex(_TOKEN_HEX)}.tmp{suffix}"
    head = "." + name
    room = limit - len(os.fsencode(tail))
    while len(os.fsencode(head)) > room and len(head) > 1:
        head = head[:-1]
    return head + tail


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None,
                check: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield a temporary path next to `path`; move it onto `path` once the body wrote it and it is checked.

    Parameters
    ----------
    path : str or PathLike
        The final file. Its directory must exist.
    suffix : str, optional
        How the temporary file's name ends. Defaults to the suffix of `path`,
        so that writers which choose the format from the extension
        (``matplotlib.savefig``) or insist on one (``ezc3d`` appends ``.c3d``
        to any other name) write the right thing to the temporary name.
    check : callable(Path), optional
        Called with the temporary file once the body returned, before the
        rename: raises (an :class:`OutputError`, see :func:`short_file_error`)
        when the file is not whole.

    Yields
    ------
    Path
        A path that does not exist yet, in the same directory as `path`
        (a hidden name, :func:`temp_name`). The body must create the file there.

    Raises
    ------
    DataError
        If the directory of `path` does not exist or `path` is a directory.
    OutputError
        For any :class:`OSError` of the body, the check, the flush or the
        rename (a full disk, a quota, a file-size limit, a name too long, a
        read-only file system, a permission): the message names `path` and
        the cause; the temporary file is removed and `path` left as it was.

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
    try:
        if not parent.is_dir():
            raise DataError(target, "path", "a file in an existing directory", f"no directory {str(parent)!r}")
        if target.is_dir():
            raise DataError(target, "path", "a file name", "a directory")
    except OSError as exc:  # a name or path too long for the system
        raise OutputError.from_os_error(target, exc) from None
    if suffix is None:
        suffix = target.suffix
    # a random name (not mkstemp) so that the writer creates the file itself,
    # with the same permissions it would give the target
    tmp = parent / temp_name(target.name, suffix, name_max(parent))
    try:
        yield tmp
        if check is not None:
            check(tmp)
        _fsync_file(tmp)
        _keep_old(target, parent)
        os.replace(tmp, target)
    except OSError as exc:
        _remove(tmp)
        raise OutputError.from_os_error(target, exc) from None
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(parent)


@contextmanager
def restore_on_error(errors: tuple[type[BaseException], ...] = (DataError,)) -> Iterator[None]:
    """Put back every file an atomic write replaced in the block when the block raises one of `errors`.

    A command that writes several files (``estimate --report``, ``simulate``,
    ``demo``) and fails on the fifth (a full disk) has replaced four existing
    ones already. Inside this block every replacement first keeps the old file
    as a hard link next to it (``.<name>.<12 hex>.tmp.bak``: no data copied,
    no room needed but a directory entry); on one of `errors` the old files
    are renamed back over the new ones, so the folder holds what it held
    before; otherwise (success, or another exception such as an interruption,
    which keeps what was completed) the links are removed. A file system
    without hard links keeps no old file (the new one stays).
    :func:`pendulum_rig.paths.remove_on_error` uses this, then removes what
    the block created.

    Parameters
    ----------
    errors : tuple of exception types, default (DataError,)
        The failures that mean "nothing written".
    """
    kept: dict[Path, Path] = {}
    token = _KEPT.set(kept)
    try:
        yield
    except errors:
        _KEPT.reset(token)
        for target, old in reversed(list(kept.items())):
            with suppress(OSError):
                os.replace(old, target)
        raise
    except BaseException:
        _KEPT.reset(token)
        _drop(kept)
        raise
    _KEPT.reset(token)
    outer = _KEPT.get()
    if outer is None:
        _drop(kept)
    else:                       # a block inside another: the outer one may still fail
        for target, old in kept.items():
            outer.setdefault(target, old)


def _keep_old(target: Path, parent: Path) -> None:
    kept = _KEPT.get()
    if kept is None or target in kept or target.is_symlink() or not target.is_file():
        return
    old = parent / temp_name(target.name, ".bak", name_max(parent))
    try:
        os.link(target, old)
    except (OSError, NotImplementedError):   # no hard links here (FAT, some network file systems)
        return
    kept[target] = old


def remove_file(path: str | os.PathLike) -> None:
    """Remove the output file `path` (one from an earlier run that this run has no result for).

    Inside :func:`restore_on_error` it is kept as a hard link first, so that a
    run that fails afterwards puts it back with the files it replaced.

    Raises
    ------
    OutputError
        When the system refuses (a read-only file system, a permission).
    """
    p = Path(path)
    _keep_old(p, p.parent)
    try:
        p.unlink(missing_ok=True)
    except OSError as exc:
        raise OutputError.from_os_error(p, exc) from None


def _drop(kept: dict[Path, Path]) -> None:
    for old in kept.values():
        _remove(old)


class _CountingWriter(io.BufferedWriter):
    """A buffered binary file that remembers how far its writer wrote (bytes)."""

    def __init__(self, raw: io.RawIOBase):
        super().__init__(raw)
        self.end = 0

    def write(self, b: Any) -> int:
        pos = self.tell()
        n = super().write(b)
        self.end = max(self.end, pos + n)
        return n


@contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "wb", *, encoding: str = "utf-8",
                suffix: str | None = None) -> Iterator[Any]:
    """Yield a new file open for writing next to `path`; check it and move it onto `path` on success.

    Every writer that takes a file object goes through here (pandas' CSV and
    Parquet, gzip, matplotlib's PNG, JSON and text): the bytes it writes are
    counted, and once it has returned the file is flushed, ``fsync``-ed and
    closed, and its size must equal that count before it is renamed over
    `path` (see :func:`atomic_path` for the rest).

    Parameters
    ----------
    path : str or PathLike
        The final file; its directory must exist.
    mode : {"wb", "w"}
        Binary, or text (`encoding`, no newline translation).
    encoding : str, default "utf-8"
        Of a text file.
    suffix : str, optional
        How the temporary name ends (default the suffix of `path`).

    Yields
    ------
    file object
        A :class:`io.BufferedWriter` (``"wb"``) or :class:`io.TextIOWrapper` (``"w"``).

    Raises
    ------
    OutputError
        The disk, the quota, a limit or the permissions refused the file, or
        it is shorter than what was written: one line naming `path` and the
        cause; nothing left behind, an existing `path` untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', not {mode!r}")
    target = Path(path)
    with atomic_path(target, suffix=suffix) as tmp:
        counted = _CountingWriter(open(tmp, "xb", buffering=0))
        f: Any = counted if mode == "wb" else io.TextIOWrapper(counted, encoding=encoding, newline="")
        try:
            yield f
            f.flush()
        except BaseException:
            with suppress(OSError):
                f.close()
            raise
        f.close()
        size = os.stat(tmp).st_size
        if size != counted.end:
            raise short_file_error(target, tmp, f"{size:,} of the {counted.end:,} bytes written are in the file")


def short_file_error(target: str | Path, tmp: str | os.PathLike, found: str) -> OutputError:
    """The error of a file `tmp` that came out shorter than its writer meant (before it became `target`).

    A writer that does not check its writes (ezc3d's C++ stream) returns
    success with a truncated file when the disk fills up. This finds out why:
    it tries to write two more blocks at the end of `tmp` (which is removed
    anyway). When the system refuses them, the error names that cause (no
    space left, the quota, the file-size limit); else the file is just short.

    Parameters
    ----------
    target : str or PathLike
        The output, named in the message.
    tmp : str or PathLike
        The temporary file that is short.
    found : str
        What was found, in words (``"24,576 of the 241,152 bytes ..."``).
    """
    try:
        with open(tmp, "ab", buffering=0) as f:
            block = bytes(2 * max(os.fstat(f.fileno()).st_blksize, 4096))
            done = 0
            while done < len(block):
                done += f.write(block[done:]) or 0
    except OSError as exc:
        return OutputError.from_os_error(target, exc, detail=f": {found}")
    return OutputError(target, "the whole file written", found)


def make_dirs(path: str | os.PathLike) -> Path:
    """Create the output folder `path` and its parents (an existing one is fine).

    Raises
    ------
    OutputError
        When the system refuses (a full disk, a read-only file system, a name too long...).
    """
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError.from_os_error(p, exc) from None
    return p


def write_text_atomic(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    """Write `text` to `path` atomically and checked (see :func:`atomic_file`).

    Parameters
    ----------
    path : str or PathLike
        The file to write; its directory must exist.
    text : str
        The whole content, written as given (no newline translation).
    encoding : str, default "utf-8"

    Returns
    -------
    Path
        `path`.
    """
    return write_bytes_atomic(path, text.encode(encoding))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically and checked (see :func:`atomic_file`).

    Returns
    -------
    Path
        `path`.
    """
    with atomic_file(path) as f:
        f.write(data)
    return Path(path)


def save_png(fig: Any, path: str | os.PathLike, *, dpi: int = 100, layout: bool = True) -> Path:
    """Write a matplotlib figure as a PNG, atomically and checked; returns the path.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : str or PathLike
    dpi : int, default 100
        Dots per inch.
    layout : bool, default True
        Lay the figure out first (``tight_layout``).
    """
    path = Path(path)
    if layout:
        fig.tight_layout()
    with atomic_file(path, suffix=".png") as f:
        fig.savefig(f, format="png", dpi=dpi)
    return path


def _remove(path: Path) -> None:
    with suppress(OSError):
        path.unlink()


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
