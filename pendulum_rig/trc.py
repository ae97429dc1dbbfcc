"""OpenSim marker files (``.trc``): read and write.

The layout OpenSim reads and writes (tab-separated)::

    PathFileType  4  (X/Y/Z)  walk.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    100.00    100.00      6001       2           mm     100.00        1                   6001
    Frame#  Time      PEND                    SLIDER
                      X1      Y1      Z1      X2      Y2      Z2
    <blank line, optional>
    1       0.000000  12.3    45.6    789.0   ...

Each marker's name sits above its first column; an empty cell, a ``nan`` (also
``NaN``, ``-nan``: what C++ streams write), or a row that ends early (missing
trailing columns) is a missing sample. :func:`write_trc` writes a missing
sample as ``NaN``, every row as wide as the header: OpenSim's reader
(``TRCFileAdapter``, ``TimeSeriesTableVec3``) counts the cells of each row
and refuses a row that ends early (trailing empty cells are not counted), and
stops at the first blank line between rows (:func:`read_trc` refuses one).
``Units`` is ``mm`` or ``m`` (the file decides; a different ``length_unit``
asked for is an error, as for Nexus exports). ``NumMarkers`` must match the
names and ``NumFrames`` the data rows: a file cut short is refused, not read
as a short trial. A TRC has no analog channels: a trial read from one has no
encoder (the pendulum marker, if present, is the reference).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .atomic import write_text_atomic
from .errors import DataError
from ._textcells import _check_widths, _parse_columns, _read_text, exact_texts
from ._formats import LENGTH_UNITS, _check_length_unit, _pick_markers
from ._trial_type import Trial, _rate_from_time, _time_problem

__all__ = ["read_trc", "write_trc"]

_HEADER_KEYS = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                "OrigDataStartFrame", "OrigNumFrames")


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.rstrip("\r\n").split("\t")]


def _positive_int(p: Path, name: str, text: str) -> int:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0 and v == int(v)):
        raise DataError(p, f"{name} (line 3)", "a whole number", repr(text))
    return int(v)


def read_trc(path: str | os.PathLike[str], *, length_unit: str | None = None,
             markers: Sequence[str] | None = None) -> Trial:
    """Read an OpenSim ``.trc`` marker file.

    Parameters
    ----------
    path : str or PathLike
    length_unit : {"mm", "m"}, optional
        Must agree with the file's ``Units`` when given.
    markers : sequence of str, optional
        Read only these markers.

    Returns
    -------
    Trial
        Markers in millimetres, times from the ``Time`` column, the rate from
        ``DataRate``.

    Raises
    ------
    DataError
        Naming the file and the line or field: not a TRC header, an unknown
        unit, marker names that do not match ``NumMarkers``, rows that do not
        match ``NumFrames``, a cell that is not a number, times that do not
        increase.
    """
    p = Path(path)
    _check_length_unit(length_unit, p)
    lines = _read_text(p).splitlines()
    _check_widths(p, lines, "\t", "a TRC file is read whole")   # before a cell is held as a string
    rate, n_frames, n_markers, unit = _trc_header(p, lines, length_unit)
    names = _trc_names(p, lines, n_markers)
    table, line_no = _trc_rows(p, lines, n_markers, n_frames)
    time_s = _parse_columns(p, table[:, [1]], ["Time"], line_no, required=[True])[0]
    problem = _time_problem(time_s, lambda i: f"line {line_no[i]}")
    if problem:
        raise DataError(p, "Time", "strictly increasing times", problem)
    factor = LENGTH_UNITS[unit]
    found = {}
    for j, name in enumerate(names):
        cols = [2 + 3 * j + a for a in range(3)]
        xyz = _parse_columns(p, table[:, cols], [f"{name} {a}" for a in "XYZ"], line_no)
        found[name] = np.column_stack(xyz) * factor
    found = _pick_markers(found, markers, p)
    measured = _rate_from_time(time_s)
    if abs(measured - rate) > 1e-3 * rate:
        raise DataError(p, "DataRate (line 3)", f"the rate of the Time column ({measured:.6g} Hz)", f"{rate:g} Hz")
    return Trial(time_s=time_s, markers=found, rate_hz=rate, source=str(p), name=p.stem)


def _trc_header(p: Path, lines: list[str], length_unit: str | None) -> tuple[float, int, int, str]:
    """Lines 1-3: DataRate, NumFrames, NumMarkers and Units, checked (the unit against `length_unit`)."""
    if len(lines) < 5:
        raise DataError(p, "header", "the 5 header lines of a TRC file", f"{len(lines)} lines")
    if _cells(lines[0])[0] != "PathFileType":
        raise DataError(p, "line 1", "'PathFileType' (an OpenSim .trc file)", repr(_cells(lines[0])[0][:40]))
    keys, values = _cells(lines[1]), _cells(lines[2])
    head = dict(zip(keys, values, strict=False))
    for key in ("DataRate", "NumFrames", "NumMarkers", "Units"):
        if key not in head:
            raise DataError(p, "line 2", f"the header keys {', '.join(_HEADER_KEYS[:5])}, ...", f"no {key}")
    try:
        rate = float(head["DataRate"])
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise DataError(p, "DataRate (line 3)", "a positive frame rate, Hz", repr(head["DataRate"]))
    n_frames = _positive_int(p, "NumFrames", head["NumFrames"])
    n_markers = _positive_int(p, "NumMarkers", head["NumMarkers"])
    unit = head["Units"]
    if unit not in LENGTH_UNITS:
        raise DataError(p, "Units (line 3)", f"one of {sorted(LENGTH_UNITS)}", repr(unit))
    if length_unit is not None and length_unit != unit:
        raise DataError(p, "Units (line 3)", f"{length_unit!r} as passed in length_unit", repr(unit))
    return rate, n_frames, n_markers, unit


def _trc_names(p: Path, lines: list[str], n_markers: int) -> list[str]:
    """Line 4: the marker names, one above each X column, NumMarkers of them, each once."""
    names_row = _cells(lines[3])
    if names_row[:2] != ["Frame#", "Time"]:
        raise DataError(p, "line 4", "'Frame#' and 'Time' as the first two columns", repr(names_row[:2]))
    names = [c for c in names_row[2:] if c]
    # each name heads its X column: columns 2, 5, 8, ...
    placed = [names_row[2 + 3 * i] if 2 + 3 * i < len(names_row) else "" for i in range(len(names))]
    if names != placed or len(names) != n_markers:
        raise DataError(p, "line 4", f"{n_markers} marker names (NumMarkers), one above each X column",
                        f"{len(names)} names: {names[:6]}")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise DataError(p, f"marker {dup!r}", "unique marker names", f"{dup!r} twice on line 4")
    return names


def _trc_rows(p: Path, lines: list[str], n_markers: int, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The data rows as a table of cells, each as wide as the header, and their line numbers (from 1)."""
    # the data rows: after the coordinate line (5) and an optional blank line; trailing blank lines ok
    start = 5
    while start < len(lines) and not lines[start].strip():
        start += 1
    stop = len(lines)
    while stop > start and not lines[stop - 1].strip():
        stop -= 1
    width = 2 + 3 * n_markers
    rows = []
    for i in range(start, stop):
        cells = _cells(lines[i])
        if not any(cells):
            raise DataError(p, f"line {i + 1}", "a data row", "a blank line between data rows")
        if len(cells) > width:
            if any(cells[width:]):
                raise DataError(p, f"line {i + 1}", f"at most {width} cells (Frame#, Time, 3 per marker)",
                                f"{len(cells)} cells")
            cells = cells[:width]
        rows.append(cells + [""] * (width - len(cells)))   # a row that ends early: missing samples
    if len(rows) != n_frames:
        raise DataError(p, "NumFrames (line 3)", f"{n_frames} data rows as it says",
                        f"{len(rows)} rows: is the file cut short or edited?")
    if n_frames < 2:
        raise DataError(p, "NumFrames (line 3)", "at least 2 frames", f"{n_frames}")
    table = np.array(rows, dtype=str).reshape(len(rows), width)
    line_no = np.arange(start, stop) + 1
    return table, line_no


def write_trc(trial: Trial, path: str | os.PathLike[str], *, length_unit: str = "mm") -> Path:
    """Write a trial's markers as an OpenSim ``.trc`` file, atomically (analog channels are not written).

    A missing sample is written ``NaN`` (OpenSim 4.6 reads every row and every column); times
    exactly (the shortest text that reads back as the same double), coordinates with 4 decimals
    in mm, 7 in m.

    Parameters
    ----------
    trial : Trial
    path : str or PathLike
        The directory must exist.
    length_unit : {"mm", "m"}, default "mm"

    Returns
    -------
    Path
    """
    p = Path(path)
    _check_length_unit(length_unit, p, allow_none=False)
    names = list(trial.marker_names)
    rate = trial.rate_hz
    T = trial.n_frames
    scale = 1.0 / LENGTH_UNITS[length_unit]
    fmt = "%.4f" if length_unit == "mm" else "%.7f"
    out = [f"PathFileType\t4\t(X/Y/Z)\t{p.name}",
           "\t".join(_HEADER_KEYS),
           f"{rate:g}\t{rate:g}\t{T}\t{len(names)}\t{length_unit}\t{rate:g}\t1\t{T}",
           "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names).rstrip("\t"),
           "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(len(names))),
           ""]
    data = np.column_stack([trial.marker(n) * scale for n in names]) if names else np.zeros((T, 0))
    times = exact_texts(trial.time_s)   # a Unix-epoch time keeps its microseconds (%.6f: 1 us steps)
    for k in range(T):
        # NaN, not an empty cell: OpenSim counts the cells of a row, and trailing empty ones are lost
        vals = ["NaN" if not math.isfinite(v) else fmt % v for v in data[k]]
        out.append(f"{k + 1}\t{times[k]}\t" + "\t".join(vals))
    write_text_atomic(p, "\n".join(out) + "\n")
    return p
