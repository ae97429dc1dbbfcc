"""Check a command's input and output paths before any work starts.

A run that fails must fail at once and leave nothing behind: a missing output
directory found after an hour of estimation, or an output that silently
replaces the raw recording it was computed from, are the failures this module
exists to prevent. Every command of the command line calls these checks on
every path it was given *before* it reads a trial or starts a solver:

* :func:`check_input_file`: the file exists and is a readable regular file
  (:func:`input_file_problem`: a directory, a FIFO, a device or a symlink loop
  is named as what it is, never "no such file", and is not opened);
* :func:`check_output_file`: the suffix fits, every name in the path fits the
  file system's NAME_MAX and the path (with its temporary file's name) its
  PATH_MAX, the directory exists and is writable (a one-byte probe: a full
  disk or an exceeded quota is found here), the path is not a directory and
  not one of the inputs (the same file by :func:`os.path.samefile`, or the
  same resolved path);
* :func:`check_output_dir`: a folder that exists is reused, one that does not
  is created later (so its nearest existing ancestor must be a writable
  directory), and none of the files the command will write into it is one of
  the inputs or an existing directory.

The checks create nothing (the writability probe removes its file at once).
:func:`remove_on_error` then removes what a run created before it failed on
bad input. Existing output files are replaced atomically by the writers
(:mod:`pendulum_rig.atomic`).

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> check_output_file(d / "estimate.csv", suffixes=(".csv", ".mot"), what="--out").name
'estimate.csv'
>>> try:
...     check_output_file(d / "estimate.txt", suffixes=(".csv", ".mot"), what="--out")
... except DataError as exc:
...     print(exc.field, "|", exc.expected, "|", exc.found)
--out | a file name ending in .csv or .mot | suffix '.txt'
"""

from __future__ import annotations

import errno
import os
import secrets
import shutil
import stat
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .atomic import name_max, path_max, restore_on_error, temp_name
from .errors import DataError, OutputError

__all__ = ["check_input_file", "check_output_file", "check_output_dir", "remove_on_error", "input_file_problem",
           "resolved"]

PathLike = str | os.PathLike

#: What a path that is not a regular file is, by its ``st_mode`` (:func:`input_file_problem`).
_FILE_TYPES = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def input_file_problem(path: PathLike) -> str | None:
    """Why `path` cannot be read as an input file, in words; None when it is a readable regular file.

    The path is looked at with ``os.stat`` (symlinks followed) and opened only
    when it is a regular file: a FIFO would block the reader, a device
    (``/dev/zero``) would stream forever, so neither is ever opened.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    str or None
        ``"no such file"``, ``"a broken symlink to '...'"``, ``"a symlink loop"``,
        ``"a directory"``, ``"a FIFO"``, ``"a character device"``, ``"a block device"``,
        ``"a socket"``, ``"not readable: permission denied (EACCES)"``,
        ``"file name too long (ENAMETOOLONG)"``..., or None.

    Examples
    --------
    >>> input_file_problem("/dev/null")
    'a character device'
    """
    p = os.fspath(path)
    try:
        mode = os.stat(p).st_mode
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "a symlink loop"
        if exc.errno in (errno.ENOENT, errno.ENOTDIR):
            if os.path.islink(p):
                return f"a broken symlink to {os.readlink(p)!r}"
            return "no such file"
        return OutputError.from_os_error(p, exc).found      # "file name too long (ENAMETOOLONG)"
    except ValueError:                                 # an embedded NUL byte
        return "not a valid path"
    if not stat.S_ISREG(mode):
        return next((words for test, words in _FILE_TYPES if test(mode)), "not a regular file")
    try:
        os.close(os.open(p, os.O_RDONLY))           # a regular file: opening it never blocks
    except OSError as exc:
        return f"not readable: {OutputError.from_os_error(p, exc).found}"   # "...: permission denied (EACCES)"
    return None


def check_input_file(path: PathLike, *, what: str, expected: str = "an existing file") -> Path:
    """Check that an input file exists and is a file.

    Parameters
    ----------
    path : str or PathLike
    what : str, keyword-only
        The field the path came from (``"--calibration"``, ``"trial"``...).
    expected : str, keyword-only
        What the file should be, in words (``"a calibration.json"``).

    Returns
    -------
    Path

    Raises
    ------
    DataError
        ``no such file``, ``a directory``, ``a FIFO``, ``a symlink loop``... (:func:`input_file_problem`).
    """
    p = Path(path)
    problem = input_file_problem(p)
    if problem is not None:
        raise DataError(p, what, expected, problem)
    return p


def check_output_file(path: PathLike, *, suffixes: Iterable[str], inputs: Iterable[PathLike | None] = (),
                      what: str) -> Path:
    """Check, before any work, that an output file can be written at `path`.

    Parameters
    ----------
    path : str or PathLike
        The output file. An existing file is fine: the writers replace it
        atomically.
    suffixes : iterable of str, keyword-only
        Allowed suffixes, with the dot (compared case-insensitively).
    inputs : iterable of path or None, keyword-only
        The command's input files; the output must be none of them (None
        entries are skipped).
    what : str, keyword-only
        The option the path came from (``"--out"``), named in the error.

    Returns
    -------
    Path

    Raises
    ------
    DataError
        Naming `path` and `what`: a wrong suffix, a name longer than NAME_MAX
        or a path longer than PATH_MAX, an existing directory, a directory
        that does not exist, is not writable or has no room, or one of the
        inputs.
    """
    p = Path(path)
    allowed = tuple(s.lower() for s in suffixes)
    if allowed and p.suffix.lower() not in allowed:
        raise DataError(p, what, f"a file name ending in {' or '.join(allowed)}",
                        f"suffix {p.suffix!r}" if p.suffix else "no suffix")
    _check_lengths(p, p, what)
    if p.is_dir():
        raise DataError(p, what, "a file name", "an existing directory")
    parent = p.parent
    if not parent.exists():
        raise DataError(p, what, "a file in an existing directory", f"no directory {str(parent)!r}")
    if not parent.is_dir():
        raise DataError(p, what, "a file in an existing directory", f"{str(parent)!r} is a file")
    _check_writable(parent, p, what)
    _check_not_input(p, inputs, what)
    return p


def check_output_dir(path: PathLike, *, inputs: Iterable[PathLike | None] = (), files: Iterable[str] = (),
                     what: str) -> Path:
    """Check, before any work, that an output folder can be used at `path`.

    An existing folder is reused (the files of the same names are replaced,
    others are left as they are); a missing one is created by the writer, so
    its nearest existing ancestor must be a writable directory. Nothing is
    created here.

    Parameters
    ----------
    path : str or PathLike
        The output folder.
    inputs : iterable of path or None, keyword-only
        The command's input files: none of `files` may be one of them.
    files : iterable of str, keyword-only
        The files the command will write, relative to `path` (``"report/accuracy.csv"``).
    what : str, keyword-only
        The option the path came from (``"--report"``), named in the error.

    Returns
    -------
    Path

    Raises
    ------
    DataError
        Naming `path` and `what`: an existing file where the folder (or one
        of its sub-folders) should be, a directory where a file should be, a
        folder that cannot be written, a planned file that is an input.
    """
    p = Path(path)
    files = list(files)
    for rel in files or ["-" * 64]:   # no names given: room for a 64-byte one
        _check_lengths(p / rel, p, what)
    if p.exists() and not p.is_dir():
        raise DataError(p, what, "a folder (created if missing, reused if it exists)", "an existing file")
    inputs = [i for i in inputs if i is not None]
    probed = set()
    for rel in ("", *files):
        target = p / rel if rel else p
        folder = target.parent if rel else target
        # every folder on the way must be a folder, or not exist yet (it will be created)
        part = p
        for name in folder.relative_to(p).parts:
            part = part / name
            if part.exists() and not part.is_dir():
                raise DataError(p, what, f"a folder at {str(part)!r}", "an existing file there")
        if rel:
            if target.is_dir():
                raise DataError(p, what, f"{str(target)!r} free for a file", "a directory there")
            _check_not_input(target, inputs, what, shown=p)
        existing = _nearest_existing(folder)
        if not existing.is_dir():
            raise DataError(p, what, "a folder path", f"{str(existing)!r} is a file")
        if existing not in probed:
            _check_writable(existing, p, what)
            probed.add(existing)
    return p


@contextmanager
def remove_on_error(*paths: PathLike | None, errors: tuple = (DataError,)) -> Iterator[None]:
    """Remove what the body created at `paths` when it raises one of `errors`.

    A command that fails on bad input writes nothing; when the bad input is
    only found after a first output was written (an inconsistent ``[known]``
    table found after the backbone plots, a full disk at the fifth file),
    this takes the new files away again and puts back the files the block
    replaced (:func:`pendulum_rig.atomic.restore_on_error`). Only what did
    not exist before is removed; a folder that existed keeps its earlier
    files, as they were.

    Parameters
    ----------
    *paths : path or None
        Output files and folders (None entries are skipped).
    errors : tuple of exception types, keyword-only
        The failures that mean "nothing written" (default: :class:`DataError`).
        Others (a solver failure, an interruption) keep what was completed.
    """
    before: list[tuple[Path, set[Path] | None]] = []
    for path in paths:
        if path is None:
            continue
        p = Path(path)
        top = _first_missing(p)
        if top is not None:
            before.append((top, None))
        elif p.is_dir():
            before.append((p, {q for q in p.rglob("*")}))
        else:
            before.append((p, {p}))
    try:
        with restore_on_error(errors):   # the files the block replaced: put back on one of `errors`
            yield
    except errors:
        for p, existed in before:
            if existed is None:
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                elif p.exists():
                    p.unlink(missing_ok=True)
            elif p.is_dir():
                new = sorted((q for q in p.rglob("*") if q not in existed), key=lambda q: len(q.parts), reverse=True)
                for q in new:
                    if q.is_dir():
                        shutil.rmtree(q, ignore_errors=True)
                    else:
                        q.unlink(missing_ok=True)
        raise


def _first_missing(p: Path) -> Path | None:
    """The top-most ancestor of `p` (or `p`) that does not exist: what creating `p` creates first."""
    if p.exists() or p.is_symlink():
        return None
    top = p
    while not top.parent.exists() and top.parent != top:
        top = top.parent
    return top


def _nearest_existing(p: Path) -> Path:
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def _check_lengths(target: Path, shown: Path, what: str) -> None:
    """Every name on the way to `target` within NAME_MAX, and its temporary file's path within PATH_MAX.

    The temporary name (:func:`pendulum_rig.atomic.temp_name`) is cut to fit
    NAME_MAX, so any name the file system takes can be written; the path of
    the temporary file can still be 22 bytes longer than the target's.
    """
    base = target.parent
    while not os.path.isdir(base) and base.parent != base:   # isdir: False, never an error, for a name too long
        base = base.parent
    limit = name_max(base)
    for part in target.parts:
        n = len(os.fsencode(part))
        if n > limit:
            raise DataError(shown, what, f"names of at most {limit} bytes (the file system's NAME_MAX)",
                            f"a name of {n} bytes")
    longest = max(len(os.fsencode(str(target))),
                  len(os.fsencode(str(target.parent / temp_name(target.name, target.suffix, limit)))))
    plimit = path_max(base)
    if longest >= plimit:
        raise DataError(shown, what, f"a path shorter than {plimit} bytes with its temporary file's name (the "
                        f"system's PATH_MAX)", f"{longest} bytes")


def _check_writable(directory: Path, shown: Path, what: str) -> None:
    # a real probe, not os.access: ACLs, read-only mounts and root's rights all answer here; its one
    # byte finds a full disk or an exceeded quota before the work rather than after it
    probe = directory / f".pendulum-mhe-probe-{secrets.token_hex(6)}"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError as exc:
        raise DataError(shown, what, "a writable directory",
                        f"{str(directory)!r} is not writable ({OutputError.from_os_error(directory, exc).found})"
                        ) from None
    try:
        os.write(fd, b"\0")
    except OSError as exc:
        raise DataError(shown, what, "a writable directory with room for the output",
                        f"{str(directory)!r} is not writable ({OutputError.from_os_error(directory, exc).found})"
                        ) from None
    finally:
        os.close(fd)
        try:
            os.unlink(probe)
        except OSError:
            pass


def resolved(p: PathLike) -> Path:
    """``Path(p).resolve()``, or the absolute path where it cannot resolve (a symlink loop:
    ``RuntimeError`` in Python < 3.13, ``OSError`` after)."""
    try:
        return Path(p).resolve()
    except (OSError, RuntimeError):
        return Path(os.path.abspath(p))


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        # one of them does not exist (yet): the same resolved path is still the same file
        return resolved(a) == resolved(b)


def _check_not_input(p: Path, inputs: Iterable[PathLike | None], what: str, shown: Path | None = None) -> None:
    for i in inputs:
        if i is not None and _same_file(p, Path(i)):
            where = "" if shown is None or str(p) == str(i) else f" (as {str(p)!r})"
            raise DataError(shown if shown is not None else p, what,
                            "an output apart from the inputs (it would replace one)",
                            f"the input {str(i)!r}{where}")
