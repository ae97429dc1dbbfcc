"""The one error hierarchy of pendulum-mhe.

* :class:`PendulumMHEError`: the base of every error the package raises on
  purpose (catch it to catch them all).
* :class:`DataError` (a :class:`ValueError`): input a user must fix. Every
  reader, the manifest loader and the command line raise it; its message names
  the file, the field, what was expected and what was found, so that the
  command line prints it as one line and exits 2 without a traceback (each
  part at most :data:`MAX_PART_CHARS` characters; :func:`name_list` shows the
  first few of a list of names and counts the others).
  :class:`MismatchError` is the data error of a trial that does not fit its
  calibration (found during estimation); :class:`OutputError` the one of an
  output the system would not let us write (a full disk, a quota, a file-size
  limit, a name too long, a read-only file system, no permission).
* :class:`SolverError` (a :class:`RuntimeError`): a solve that ended without a
  usable result; it carries the :class:`~pendulum_rig.status.Status`.
  :class:`FitError` is the joint identification fit's,
  :class:`EstimationError` an estimator's (a filter diverged, theta not finite
  on tracked frames).
* :class:`MissingExtraError` (an :class:`ImportError`): a command or function
  that needs an optional part of the package (the ``batch`` or ``lsl`` extra)
  that is not installed; its message names the ``pip install`` that adds it.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .status import Outcome, Status

__all__ = ["PendulumMHEError", "DataError", "MismatchError", "OutputError", "SolverError", "FitError",
           "EstimationError", "MissingExtraError"]


#: Characters of a DataError's field, expected or found text kept in its one line (the rest is
#: counted): a name list of a million-column file was a 10.9 MB line.
MAX_PART_CHARS = 400
#: Characters of names :func:`name_list` shows before it counts the others.
NAMES_CHARS = 160


def name_list(names: Iterable[object], *, quote: bool = False, limit: int = 10, total: int | None = None) -> str:
    """Names for one line of a message: the first few (up to `limit`, about :data:`NAMES_CHARS`
    characters), then ``... and 999,996 more``.

    Parameters
    ----------
    names : iterable
        Marker, column or channel names (each shown as ``str``, or ``repr`` with `quote`).
    quote : bool, default False, keyword-only
        Show each name quoted (``'SLIDER'``).
    limit : int, default 10, keyword-only
        At most this many names (at least one is always shown).
    total : int, optional, keyword-only
        How many names there are, when `names` are only the first of them.

    Examples
    --------
    >>> name_list([f"M{i}" for i in range(1000)], limit=3)
    'M0, M1, M2 ... and 997 more'
    """
    items = list(names)
    shown: list[str] = []
    used = 0
    for n in items[:limit]:
        text = repr(n) if quote else str(n)
        if shown and used + len(text) > NAMES_CHARS:
            break
        shown.append(text[:NAMES_CHARS] + ("..." if len(text) > NAMES_CHARS else ""))
        used += len(text) + 2
    more = max(len(items) if total is None else total, len(items)) - len(shown)
    return ", ".join(shown) + (f" ... and {more:,} more" if more else "")


def one_line(text: str) -> str:
    """`text` on one line: a control character (a newline in a file's name, a tab, an escape) shown as its
    escape, so that a message stays the one line it promises whatever the names in it.

    Examples
    --------
    >>> one_line("we\\nird.csv: time_s")
    'we\\\\nird.csv: time_s'
    """
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _capped(text: str) -> str:
    """`text` kept to :data:`MAX_PART_CHARS` characters, the rest counted."""
    if len(text) <= MAX_PART_CHARS:
        return text
    return f"{text[:MAX_PART_CHARS - 60]}... ({len(text) - MAX_PART_CHARS + 60:,} more characters)"


class PendulumMHEError(Exception):
    """The base of every error pendulum-mhe raises on purpose."""


class DataError(PendulumMHEError, ValueError):
    """Bad input data: a file, a field, what was expected, what was found.

    Parameters
    ----------
    file : str or Path or None
        The file the problem is in (``None`` for in-memory data: the message
        then starts with the field).
    field : str
        The field, column, marker, key or argument at fault.
    expected : str
        What was expected, in words.
    found : str
        What was found instead, in words.

    Examples
    --------
    >>> str(DataError("trial.csv", "time_s", "strictly increasing", "row 12 repeats 0.11 s"))
    'trial.csv: time_s: expected strictly increasing, found row 12 repeats 0.11 s'
    """

    def __init__(self, file: str | Path | None, field: str, expected: str, found: str):
        # one line, whatever the input: a part beyond MAX_PART_CHARS is cut and counted (the
        # lists of names are cut before, by name_list)
        field, expected, found = _capped(field), _capped(expected), _capped(found)
        self.file = None if file is None else str(file)
        self.field = field
        self.expected = expected
        self.found = found
        prefix = "" if file is None else f"{file}: "
        super().__init__(one_line(f"{prefix}{field}: expected {expected}, found {found}"))

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:  # keep the four fields through pickling (multiprocessing)
        return (type(self), (self.file, self.field, self.expected, self.found))


class MismatchError(DataError):
    """The trial does not fit the calibration: a sustained run of large innovations.

    Parameters
    ----------
    file : str or Path or None
        The trial file.
    field : str
        The marker watched.
    start_s : float
        Time of the first frame of the run, s.
    median_z : float
        The run's median normalised innovation (std per coordinate).
    frames : int
        Tracked frames in the run.
    threshold : float
        The median beyond which a run stops the estimate.
    """

    def __init__(self, file: str | Path | None, field: str, start_s: float, median_z: float, frames: int,
                 threshold: float):
        self.start_s, self.median_z, self.frames = float(start_s), float(median_z), int(frames)
        self.threshold = float(threshold)
        super().__init__(file, field, f"a trial that fits the calibration (innovations of about 1 noise std; "
                         f"a sustained median beyond {threshold:g} stops the run)",
                         f"from t = {start_s:.6g} s a median innovation of {median_z:,.0f} std over {frames} "
                         f"tracked frames: was the rig moved, a marker re-attached, or is this the wrong "
                         f"calibration? (--continue-on-mismatch goes on and marks the frames)")

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (type(self), (self.file, self.field, self.start_s, self.median_z, self.frames, self.threshold))


#: What an output refused with each errno needed (what was found is the system's strerror).
_OUTPUT_EXPECTED = {
    "ENOSPC": "room to write it",
    "EDQUOT": "room to write it",
    "EFBIG": "a file size the system allows (the file system's or the process's limit)",
    "ENAMETOOLONG": "a name the file system accepts",
    "EROFS": "a writable file system",
    "EACCES": "permission to write it",
    "EPERM": "permission to write it",
}


class OutputError(DataError):
    """An output file that could not be written: its path and the system's cause (its errno's name and words).

    Raised by :mod:`pendulum_rig.atomic` (and the checks of
    :mod:`pendulum_rig.paths`) instead of the :class:`OSError` of a full disk,
    an exceeded quota, a file-size limit, a name too long, a read-only file
    system or a missing permission, so that every command prints it as one
    line (exit 2, like every input the user must fix) and removes what it
    wrote. The field is always ``output``.

    Parameters
    ----------
    file : str or Path
        The output file (the target, not its temporary name).
    expected, found : str
        As for :class:`DataError`.
    errno : int or None
        The :mod:`errno` code, when there is one.

    Examples
    --------
    >>> import errno
    >>> str(OutputError.from_os_error("out/e.csv", OSError(errno.ENOSPC, "No space left on device")))
    'out/e.csv: output: expected room to write it, found no space left on device (ENOSPC)'
    """

    def __init__(self, file: str | Path | None, expected: str, found: str, errno: int | None = None):
        self.errno = errno
        super().__init__(file, "output", expected, found)

    @classmethod
    def from_os_error(cls, file: str | Path, exc: OSError, *, detail: str = "") -> OutputError:
        """The output error of `exc`, raised while `file` was written.

        Parameters
        ----------
        file : str or Path
            The output file named in the message.
        exc : OSError
            The system's error.
        detail : str, keyword-only
            Words appended to what was found (``": 24,576 of 241,152 bytes written"``).
        """
        import errno as errno_module
        import os

        code = exc.errno
        name = errno_module.errorcode.get(code, "") if code is not None else ""
        words = exc.strerror or (os.strerror(code) if code is not None else "") or str(exc) or type(exc).__name__
        found = words[:1].lower() + words[1:]         # "No space left on device": inside a sentence
        return cls(file, _OUTPUT_EXPECTED.get(name, "the file written"),
                   f"{found} ({name or type(exc).__name__}){detail}", code)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (type(self), (self.file, self.expected, self.found, self.errno))


def _as_status(status: Status | str, solver: str = "") -> Status:
    return status if isinstance(status, Status) else Status.from_solver(str(status), solver=solver)


class SolverError(PendulumMHEError, RuntimeError):
    """A solve that ended without a usable result.

    Parameters
    ----------
    message : str
        One line: what failed and why.
    status : Status or str
        How the solve ended (a solver's status name is turned into a
        :class:`~pendulum_rig.status.Status`).

    Attributes
    ----------
    status : Status
    """

    def __init__(self, message: str, status: Status | str):
        self.status = _as_status(status)
        super().__init__(message)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (SolverError, (str(self), self.status))


class FitError(SolverError):
    """The joint identification fit did not converge: its status and the last iterate's figures.

    Parameters
    ----------
    status : Status or str
        The solver's status (IPOPT's ``return_status`` names where one exists:
        ``Maximum_Iterations_Exceeded``, ...; the Gauss-Newton iteration adds
        ``Line_Search_Failed``).
    iterations : int
        Iterations of the solver whose status this is.
    cost, infeasibility : float
        Cost and largest constraint violation of its last iterate.
    stage : str
        The stage of the eps schedule (``""``: none).
    solver : str
        ``"IPOPT"`` or ``"Gauss-Newton"``.
    note : str
        More words, appended to the message.
    """

    def __init__(self, status: Status | str, iterations: int, cost: float, infeasibility: float, stage: str = "",
                 solver: str = "IPOPT", note: str = ""):
        self.iterations = iterations
        self.cost = cost
        self.infeasibility = infeasibility
        self.solver = solver
        self._args = (status, iterations, cost, infeasibility, stage, solver, note)
        st = _as_status(status, solver)
        where = f" ({stage})" if stage else ""
        extra = f"; {note}" if note else ""
        super().__init__(f"joint fit failed{where}: {solver} status {st} after {iterations} iterations, "
                         f"cost {cost:.6g}, infeasibility {infeasibility:.3g}{extra}", st)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (FitError, self._args)


class EstimationError(SolverError):
    """An estimation with no usable result (a filter diverged, theta not finite on tracked frames).

    Parameters
    ----------
    method : str
        The estimator (``"mhe"``, ``"ekf"``, ...).
    status : Status or str
        How it ended; a string is one line of explanation.

    Attributes
    ----------
    method : str
    status : Status
    """

    def __init__(self, method: str, status: Status | str):
        self.method = method
        st = status if isinstance(status, Status) else Status(Outcome.FAILED, solver=method, detail=str(status))
        super().__init__(f"{method}: {st}", st)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (EstimationError, (self.method, self.status))


class MissingExtraError(PendulumMHEError, ImportError):
    """An optional part of the package that is not installed: what needs it, and how to add it.

    Parameters
    ----------
    extra : str
        The extra (``"batch"``, ``"lsl"``).
    missing : sequence of str
        The modules of the extra that cannot be imported.
    what : str
        What needs them (``"pendulum-mhe batch"``, ``"mhe.stream()"``).

    Examples
    --------
    >>> str(MissingExtraError("lsl", ["pylsl"], "pendulum-mhe stream"))
    'pendulum-mhe stream needs the optional package pylsl, not installed: pip install "pendulum-mhe[lsl]"'
    """

    def __init__(self, extra: str, missing: list[str] | tuple[str, ...], what: str):
        self.extra, self.missing, self.what = extra, tuple(missing), what
        plural = "s" if len(self.missing) > 1 else ""
        super().__init__(f"{what} needs the optional package{plural} {', '.join(self.missing)}, not installed: "
                         f'pip install "pendulum-mhe[{extra}]"')

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (MissingExtraError, (self.extra, self.missing, self.what))
