"""The one error type for bad input data.

Every reader, the manifest loader and the command line raise :class:`DataError`
for input a user must fix. Its message names the file, the field, what was
expected and what was found, so that the command line can print it as one line
and exit non-zero without a traceback.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["DataError"]


class DataError(ValueError):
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
        self.file = None if file is None else str(file)
        self.field = field
        self.expected = expected
        self.found = found
        prefix = "" if file is None else f"{file}: "
        super().__init__(f"{prefix}{field}: expected {expected}, found {found}")

    def __reduce__(self):  # keep the four fields through pickling (multiprocessing)
        return (type(self), (self.file, self.field, self.expected, self.found))
