"""The command line's console: its stdout lines, the package's log lines, and a stdout that fails.

Standard output is where a command's progress goes, and on a cluster it is
often a file on the same full disk as the outputs (``> job.log``), or a pipe
whose reader left (``| head``). Neither may cost the work: a line that
stdout refuses (ENOSPC, EDQUOT, EFBIG, EPIPE, EIO...) stops the stdout lines
from there on (stdout is pointed at ``os.devnull``, so that Python's own
flush at exit does not fail either), the command goes on and writes its
files, and :func:`lost_stdout` then gives the one warning line that says so
(none for a closed pipe: its reader wanted no more). The exit status stays
the command's.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import sys
from collections.abc import Iterator

from pendulum_rig.errors import OutputError, one_line

__all__ = ["LOGGERS", "PROG", "console_logging", "say", "lost_stdout", "reset_stdout"]

PROG = "pendulum-mhe"

#: The package's loggers: the command line prints what they log (the library adds no handler).
LOGGERS = ("pendulum_rig", "identification", "mhe", "pendulum_mhe")

_LOST: list[OSError] = []


def reset_stdout() -> None:
    """Forget a stdout failure of an earlier command run in this process (``main`` is called per command)."""
    _LOST.clear()


def _lose(exc: OSError) -> None:
    _LOST.append(exc)
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(fd, sys.stdout.fileno())
        finally:
            os.close(fd)
    except (OSError, ValueError, AttributeError):   # a stdout without a file descriptor (a capture)
        pass


def say(msg: str) -> None:
    """One line on stdout; nothing once stdout has refused a line (:func:`lost_stdout`)."""
    if _LOST:
        return
    try:
        print(msg, flush=True)
    except OSError as exc:
        _lose(exc)


def lost_stdout() -> str | None:
    """The warning line when stdout refused a line during the command, else None (also for a closed pipe)."""
    if not _LOST or _LOST[0].errno == errno.EPIPE:
        return None
    cause = OutputError.from_os_error("standard output", _LOST[0]).found
    return (f"{PROG}: warning: standard output refused a line: {cause}; the lines after it are lost, "
            "the files are written as the exit status says")


class _Console(logging.Handler):
    """The command line's log lines: INFO and DEBUG on stdout as they are (written above a progress
    bar, through ``tqdm.write``), WARNING and above on stderr as ``pendulum-mhe: warning: ...``.

    The streams are looked up at each line (``sys.stdout`` then), so a caller that replaces them
    (a test's capture) gets the lines.
    """

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
            if record.levelno >= logging.WARNING:
                print(f"{PROG}: warning: {one_line(msg)}", file=sys.stderr, flush=True)
            elif not _LOST:
                from tqdm import tqdm

                try:
                    tqdm.write(msg, file=sys.stdout)
                    sys.stdout.flush()
                except OSError as exc:
                    _lose(exc)
        except Exception:   # logging's rule: a handler never raises into the code that logs
            self.handleError(record)


@contextlib.contextmanager
def console_logging(level: int) -> Iterator[None]:
    """Print the package's log lines at `level` and above while the block runs (then as before).

    ``--quiet`` is WARNING, the default INFO (the progress lines), ``-v``/``--verbose`` DEBUG.
    """
    handler = _Console(level)
    saved = []
    for name in LOGGERS:
        logger = logging.getLogger(name)
        saved.append((logger, logger.level))
        logger.setLevel(level)
        logger.addHandler(handler)
    try:
        yield
    finally:
        for logger, old in saved:
            logger.removeHandler(handler)
            logger.setLevel(old)
