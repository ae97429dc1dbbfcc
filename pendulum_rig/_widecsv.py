"""A tidy CSV wider than :data:`~pendulum_rig._textcells.MAX_COLUMNS`, read by the columns named.

The whole-file readers hold every column (pandas' parser builds one array per
column; the strict path one Python string per cell): a file of one million
columns and 2 rows (54 MB) took 2 minutes and 5 GB. Here the header line is
read first and checked against what the caller asked for (``time_s`` first,
each marker's ``_x``, ``_y``, ``_z`` and each channel there once), before any
data row is parsed; then each row is cut at its commas (their positions found
by numpy on the row's bytes, without a copy) and only the chosen cells become
numbers, by the strict parser (:func:`~pendulum_rig._textcells._parse_columns`:
the same messages, naming the line). Time and memory grow with the file's size
and the columns chosen, not with a Python object per column.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import DataError, name_list
from ._trial_type import _AXES
from ._textcells import MAX_COLUMNS, _parse_columns

_COMMA = 44
#: The columns CsvHeader names one by one (for messages and summaries).
_PREFIX = 400


def header_names(first: bytes) -> list[str]:
    """The names of a header line (bytes, without its line end), trailing empty ones dropped."""
    names = [c.strip() for c in _text(first).split(",")]
    while names and not names[-1]:
        names.pop()
    return names


def split_names(names: Sequence[str]) -> tuple[dict[str, dict[str, int]], list[int]]:
    """A tidy header's markers (``{base: {axis: column}}``, in order of first appearance) and the
    columns of its analog channels (every other column after ``time_s``)."""
    groups: dict[str, dict[str, int]] = {}
    analog_cols: list[int] = []
    for j, name in enumerate(names[1:], start=1):
        base, sep, axis = name.rpartition("_")
        if sep and base and axis in _AXES:
            groups.setdefault(base, {})[axis] = j
        else:
            analog_cols.append(j)
    return groups, analog_cols


def _text(b: bytes) -> str:
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError:
        return b.decode("latin-1")


class CsvHeader:
    """A tidy CSV's header line, its names found by searching its bytes, not one Python object a
    column (a million names took 3 s and 200 MB as strings and dicts; a search takes 15 ms).

    Parameters
    ----------
    path : Path
        The file (for messages).
    first : bytes
        The header line, without its line end.

    Attributes
    ----------
    n_columns : int
        The columns, ``time_s`` included (trailing empty ones dropped).
    n_markers, n_analogs : int
        The markers (``<name>_x`` columns) and analog channels (the other columns after ``time_s``).
    first_markers, first_analogs : list of str
        The markers and channels among the first 400 columns, for messages and summaries.
    """

    def __init__(self, path: Path, first: bytes):
        self.path = path
        self.first = first.rstrip(b", \t")
        self.padded = b"," + self.first + b","
        self.n_columns = self.first.count(b",") + 1 if self.first else 0
        self.n_marker_columns = sum(self.padded.count(f"_{a},".encode()) for a in _AXES)
        self.n_markers = self.padded.count(b"_x,")    # (each marker has its _x: a file without is refused)
        self.n_analogs = max(self.n_columns - 1 - self.n_marker_columns, 0)
        prefix = header_names(b",".join(self.first.split(b",", _PREFIX)[:_PREFIX]))
        groups, analog_cols = split_names(prefix)
        self.time_name = prefix[0] if prefix else ""
        self.first_markers = list(groups)
        self.first_analogs = [prefix[j] for j in analog_cols]

    def has_marker(self, name: str) -> bool:
        """Whether the header has the marker's three columns."""
        return all(self.index(f"{name}_{a}") is not None for a in _AXES)

    def has_analog(self, name: str) -> bool:
        """Whether the header has the channel's column."""
        base, sep, axis = name.rpartition("_")
        return not (sep and base and axis in _AXES) and self.index(name) is not None

    def index(self, name: str) -> int | None:
        """The column of `name` (None: not there); DataError when it is there twice."""
        p = self.path
        for enc in ("utf-8", "latin-1"):
            try:
                nb = name.encode(enc)
            except UnicodeEncodeError:
                continue
            exact = b"," + nb + b","
            k = self.padded.find(exact)
            if k >= 0:
                twice = self.padded.find(exact, k + 1) >= 0
            else:                                        # spaces around the name: the regular expression
                found = re.compile(rb",[ \t]*" + re.escape(nb) + rb"[ \t]*(?=,)")
                m = found.search(self.padded)
                if m is None:
                    continue
                k, twice = m.start(), found.search(self.padded, m.end()) is not None
            if twice:
                raise DataError(p, f"column {name!r}", "unique column names", f"{name!r} twice in the header")
            return self.padded.count(b",", 0, k)
        return None

    def markers_text(self) -> str:
        """The markers for a message: the first few, then how many more."""
        return name_list(self.first_markers, total=self.n_markers)

    def analogs_text(self) -> str:
        """The analog channels for a message: the first few, then how many more."""
        return name_list(self.first_analogs, total=self.n_analogs)


def _chosen(p: Path, raw_first: bytes, markers: Sequence[str] | None,
            analogs: Sequence[str] | None) -> tuple[list[str], list[int]]:
    """The names and columns to read (``time_s`` first), checked against the header; DataError
    naming the first name that is not there once, or a choice of more than MAX_COLUMNS."""
    h = CsvHeader(p, raw_first)
    if h.time_name != "time_s":
        raise DataError(p, "header (line 1)", "'time_s' as the first column",
                        repr(h.time_name[:40]) if h.n_columns else "an empty first line")
    asked = ((3 * h.n_markers if markers is None else 3 * len(markers))
             + (h.n_analogs if analogs is None else len(analogs)))
    if asked > MAX_COLUMNS:
        raise DataError(p, "header (line 1)", f"at most {MAX_COLUMNS:,} columns read from a file of more (name "
                        "the markers and channels to read: read_trial(markers=..., analogs=...))",
                        f"{h.n_columns:,} columns ({h.n_markers:,} markers, {h.n_analogs:,} analog channels), "
                        f"{asked:,} of them asked for")
    if markers is None or analogs is None:          # every marker or channel: their names, one by one
        names = header_names(h.first)
        groups, analog_cols = split_names(names)
        markers = list(groups) if markers is None else markers
        analogs = [names[j] for j in analog_cols] if analogs is None else analogs
    names, cols = ["time_s"], [0]
    for key in [markers] if isinstance(markers, str) else markers:
        at = [h.index(f"{key}_{a}") for a in _AXES]
        if all(j is None for j in at):
            raise DataError(p, f"marker {key!r}", f"one of the markers {h.markers_text()}", "no such marker")
        if any(j is None for j in at):
            raise DataError(p, f"column '{key}_{_AXES[at.index(None)]}'", f"columns {key}_x, {key}_y and {key}_z "
                            f"for marker {key!r}", "only " + ", ".join(f"{key}_{a}" for a, j in zip(_AXES, at,
                                                                                              strict=True) if j))
        names += [f"{key}_{a}" for a in _AXES]
        cols += [int(j) for j in at if j is not None]
    for key in [analogs] if isinstance(analogs, str) else analogs:
        base, sep, axis = key.rpartition("_")
        j = None if (sep and base and axis in _AXES) else h.index(key)
        if j is None:
            raise DataError(p, f"analog {key!r}", f"one of the analog channels {h.analogs_text()}"
                            if h.n_analogs else "an analog channel", "no such channel")
        names.append(key)
        cols.append(j)
    return names, cols


def read_wide(p: Path, raw: bytes, markers: Sequence[str] | None,
              analogs: Sequence[str] | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The chosen columns of a wide tidy CSV: their header names (``time_s`` first), their numbers
    (N, k) and the file line of each row, for :func:`pendulum_rig.csvfiles._tidy_trial`."""
    end = raw.find(b"\n")
    first = raw[: len(raw) if end < 0 else end].rstrip(b"\r")
    header, cols = _chosen(p, first, markers, analogs)
    width = first.rstrip(b", \t").count(b",") + 1
    quote = raw.find(b'"')
    if quote >= 0:
        at = raw.count(b"\n", 0, quote) + 1
        raise DataError(p, f"line {at}", f"cells without quotes (a file of more than {MAX_COLUMNS:,} columns is "
                        "read by the commas' positions)", "a quoted cell")
    view = memoryview(raw)
    rows: list[list[str]] = []
    lines: list[int] = []
    blank_at = None
    pos, line = (len(raw) if end < 0 else end + 1), 1
    take = np.asarray(cols)
    while pos < len(raw):
        stop = raw.find(b"\n", pos)
        stop = len(raw) if stop < 0 else stop
        line += 1
        row = view[pos:stop]
        pos = stop + 1
        if row[-1:].tobytes() == b"\r":
            row = row[:-1]
        if not row[:64].tobytes().strip() and not row.tobytes().strip():
            blank_at = blank_at or line              # trailing blank lines are harmless
            continue
        if blank_at is not None:
            raise DataError(p, f"line {blank_at}", "a data row", "a blank line between data rows")
        commas = np.flatnonzero(np.frombuffer(row, dtype=np.uint8) == _COMMA)
        if commas.size < width - 1:
            raise DataError(p, f"line {line}", f"{width:,} cells as in the header on line 1",
                            f"{commas.size + 1:,} cells (truncated or ragged row)")
        if commas.size > width - 1 and row[commas[width - 1]:].tobytes().replace(b",", b"").strip():
            raise DataError(p, f"line {line}", f"{width:,} cells as in the header on line 1",
                            f"{commas.size + 1:,} cells")
        starts = np.concatenate(([0], commas + 1))[take]
        stops = np.append(commas, len(row))[take]
        rows.append([_text(row[a:b].tobytes()).strip() for a, b in zip(starts.tolist(), stops.tolist(),
                                                                        strict=True)])
        lines.append(line)
    cells = np.array(rows, dtype=str).reshape(len(rows), len(cols))
    line_no = np.asarray(lines, dtype=int)
    parsed = _parse_columns(p, cells, header, line_no, required=[True] + [False] * (len(cols) - 1))
    return header, np.column_stack(parsed).reshape(len(rows), len(cols)), line_no
