"""Text files as rows of cells: reading, row widths, cells to numbers, column names (what the CSV,
Nexus and TRC readers and writers share)."""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DataError
from ._formats import _check_readable
from ._trial_type import _AXES, Trial

#: The most columns (cells in a line) a text trial file is read whole with: a tidy CSV wider than
#: this is read only by the columns named (:mod:`pendulum_rig._widecsv`), a wider Nexus export or
#: TRC file is refused before its cells are parsed. A rig's trial has a few markers; a full-body
#: capture a few hundred columns.
MAX_COLUMNS = 10_000


def _check_widths(p: Path, lines: Iterable[bytes | str], sep: bytes | str, what: str) -> None:
    """DataError naming the first line of more than :data:`MAX_COLUMNS` cells (`sep` between them):
    before a reader that holds every cell as a string (25 times the file's size) parses any."""
    for i, line in enumerate(lines):
        n = line.count(sep) + 1           # type: ignore[arg-type]  # bytes with bytes, str with str
        if n > MAX_COLUMNS:
            raise DataError(p, f"line {i + 1}", f"at most {MAX_COLUMNS:,} cells in a line ({what})", f"{n:,} cells")


def _read_rows(p: Path) -> list[list[str]]:
    """The file as rows of stripped cells, one row per physical line.

    Splitting lines first (``str.splitlines`` knows ``\\r\\n``) makes the line
    numbers in error messages exact; quoted cells spanning lines are not part
    of either CSV layout.
    """
    return _rows(p, _read_text(p))


def _rows(p: Path, text: str) -> list[list[str]]:
    try:
        return [[c.strip() for c in row] for row in csv.reader(text.splitlines())]
    except csv.Error as e:
        raise DataError(p, "file", "comma-separated text", str(e)) from None


def _read_text(p: Path) -> str:
    """The file's text (UTF-8, else Latin-1), refusing binary and empty files."""
    return _decode(p, _read_bytes(p))


def _read_bytes(p: Path) -> bytes:
    """The file's bytes, refusing binary files."""
    _check_readable(p)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise DataError(p, "file", "a readable file", e.strerror or type(e).__name__) from None
    if b"\x00" in raw:
        raise DataError(p, "file", "a text (CSV) file", "binary data")
    if not raw.replace(b"\xef\xbb\xbf", b"", 1).strip():
        raise DataError(p, "file", "a header line and data rows", "an empty file (only blank lines)")
    return raw


def _decode(p: Path, raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")  # -sig: Excel puts a byte-order mark first
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # Windows exports (a degree sign in a unit); never fails


def _trim(row: list[str]) -> list[str]:
    """Drop trailing empty cells (trailing commas)."""
    n = len(row)
    while n and not row[n - 1]:
        n -= 1
    return row[:n]


def _blank(row: list[str]) -> bool:
    return not any(row)


def _fit_width(row: list[str], width: int, p: Path, line: int, header_line: int) -> list[str]:
    """A data row cut to the header's width; strict about short rows.

    Extra empty cells (trailing commas) are dropped; extra non-empty cells or
    too few cells mean a broken file (a row cut short by an interrupted
    export, a pasted fragment).
    """
    if len(row) > width:
        if any(row[width:]):
            raise DataError(
                p, f"line {line}", f"{width} cells as in the header on line {header_line}", f"{len(_trim(row))} cells"
            )
        row = row[:width]
    elif len(row) < width:
        raise DataError(
            p,
            f"line {line}",
            f"{width} cells as in the header on line {header_line}",
            f"{len(row)} cells (truncated or ragged row)",
        )
    return row


def _parse_columns(
    p: Path, cells: np.ndarray, names: Sequence[str], lines: np.ndarray, *, required: Sequence[bool] | None = None
) -> list[np.ndarray]:
    """Convert string columns to floats; empty cell -> NaN, garbage -> DataError.

    Parameters
    ----------
    cells : ndarray of str, shape (N, len(names))
    names : column names for messages
    lines : ndarray of int, shape (N,), file line of each row
    required : per column, True if an empty cell is an error (time, frame)
    """
    out = []
    for j, name in enumerate(names):
        col = cells[:, j]
        empty = col == ""
        vals = pd.to_numeric(pd.Series(col, dtype=object), errors="coerce").to_numpy(dtype=float)
        suspicious = np.flatnonzero((np.isnan(vals) & ~empty) | np.isinf(vals))
        for i in suspicious:
            if not _is_nan_text(col[i]):  # a literal "nan" is a missing sample, as an empty cell
                raise DataError(p, f"column {name!r}", "a finite number or an empty cell",
                                f"{str(col[i])!r} on line {lines[i]}")
        if required is not None and required[j]:
            gaps = np.flatnonzero(np.isnan(vals))
            if gaps.size:
                raise DataError(p, f"column {name!r}", "a value on every row",
                                f"an empty cell on line {lines[gaps[0]]}")
        out.append(vals)
    return out


def _is_nan_text(cell: str) -> bool:
    """``nan`` as programs write it: ``nan``, ``NaN``, C++ streams' ``-nan`` (a NaN with its sign bit
    set, as OpenSim writes it), MSVC's ``nan(ind)`` and ``-nan(ind)``."""
    text = cell.lower().lstrip("+-")
    return text == "nan" or (text.startswith("nan(") and text.endswith(")"))


def _data_block(
    p: Path, rows: list[list[str]], start: int, stop: int, width: int, header_line: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``start:stop`` (0-based indices) as a string array and their line numbers."""
    block = [_fit_width(rows[i], width, p, i + 1, header_line) for i in range(start, stop)]
    lines = np.arange(start, stop) + 1
    cells = np.array(block, dtype=str).reshape(len(block), width)
    return cells, lines


def _column_names(trial: Trial, p: Path, channels: Iterable[str]) -> list[str]:
    cols = ["time_s"] + [f"{k}_{a}" for k in trial.markers for a in _AXES]
    for ch in channels:
        base, sep, axis = ch.rpartition("_")
        if ch == "time_s" or ch in cols or (sep and base and axis in _AXES):
            raise DataError(
                p,
                f"analog {ch!r}",
                "a channel name that is not time_s, not a marker column and does not end in _x, _y or _z "
                "(it would be read back as a marker column)",
                repr(ch),
            )
        cols.append(ch)
    return cols


def _repr_floats(a: np.ndarray) -> list[str]:
    # shortest text that reads back as the same double; "" for a missing sample
    return ["" if v != v else repr(v) for v in a.tolist()]


def exact_texts(a: np.ndarray) -> list[str]:
    """Each number as the shortest text that reads back as the same double (Python's ``repr``):
    the times of every writer, so that a Unix-epoch time (1.7e9 s, a double's step 2.4e-7 s)
    keeps its microseconds and 0.01 stays ``0.01``; ``nan`` for NaN."""
    return [repr(v) for v in np.asarray(a, dtype=float).tolist()]


