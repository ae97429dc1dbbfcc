"""Tidy CSV files (``time_s``, ``<MARKER>_x/_y/_z``, analog columns): read and write. A file whose first
line is a Nexus section name is read by :mod:`pendulum_rig.nexus`."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .atomic import atomic_file
from .errors import DataError, name_list
from .nexus import _read_nexus
from ._formats import LENGTH_UNITS, _NEXUS_SECTIONS, _check_length_unit, _pick_markers
from ._trial_type import _AXES, Trial, _time_problem, _rate_from_time
from ._textcells import (_rows, _read_bytes, _decode, _trim, _blank, _parse_columns, _data_block,
                        _column_names, _repr_floats, _check_widths, _check_readable)
from ._textcells import MAX_COLUMNS as MAX_COLUMNS
from ._textcells import exact_texts as exact_texts   # the times of every writer, exactly (re-exported)
from ._widecsv import CsvHeader as CsvHeader
from ._widecsv import read_wide, split_names


def csv_header(path: str | os.PathLike[str]) -> CsvHeader | None:
    """The markers and channels a tidy CSV names, from its first line alone (no data row is read).

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    CsvHeader or None
        Its column counts, its first markers and channels, and
        ``has_marker(name)``, ``has_analog(name)`` (a search of the line, not
        a Python object a column). None for a Vicon Nexus export (its names
        are in its sections: read it). A reader that needs only some columns
        passes them to :func:`read_csv` (a file of more than
        :data:`MAX_COLUMNS` columns is read only so).
    """
    p = Path(path)
    _check_readable(p)
    try:
        with open(p, "rb") as f:
            first = f.readline().removeprefix(b"\xef\xbb\xbf").rstrip(b"\r\n")
    except OSError as e:
        raise DataError(p, "file", "a readable file", e.strerror or type(e).__name__) from None
    if first.decode("latin-1").strip().rstrip(",").strip() in _NEXUS_SECTIONS:
        return None
    return CsvHeader(p, first)


def _tidy_fast(raw: bytes) -> tuple[list[str], np.ndarray] | None:
    """A tidy CSV's header and data as floats (N, width) by pandas' C parser, or None.

    The strict path (:func:`_read_rows`, :func:`_parse_columns`) holds every
    cell as a Python string: about 25 times the file's size in memory (a
    1-hour log at 100 Hz, 26 MB, took 630 MB). This path parses the numbers
    from the bytes directly and accepts the result only when it is certainly
    what the strict path would give: ASCII, every row exactly as wide as the
    header (the separators counted), no blank line, every cell a number,
    empty or ``nan``, no infinity; otherwise None, and the strict path reads
    the file and names the line at fault.
    """
    import io

    if not raw.isascii() or b'"' in raw or b"\r" in raw.replace(b"\r\n", b""):
        return None                                     # quoted cells, old Mac line ends...: strict path
    first = raw.partition(b"\n")[0].rstrip(b"\r")
    header = [c.strip() for c in first.decode("ascii").split(",")]
    if not header or header[-1] == "":
        return None
    try:
        df = pd.read_csv(io.BytesIO(raw), header=0, dtype=float, na_values=["", "nan", "NaN"],
                         keep_default_na=False, skip_blank_lines=False, engine="c", skipinitialspace=True)
    except (ValueError, pd.errors.ParserError, OverflowError):
        return None
    data = df.to_numpy(dtype=float)
    del df
    body = raw.rstrip(b"\r\n")
    n_lines = body.count(b"\n") + 1
    if (data.shape != (n_lines - 1, len(header)) or body.count(b",") != (len(header) - 1) * n_lines
            or np.isinf(data).any() or (data.size and np.isnan(data[:, 0]).any())):
        return None
    return header, data


def read_csv(
    path: str | os.PathLike[str],
    *,
    length_unit: str | None = None,
    markers: Sequence[str] | None = None,
    analogs: Sequence[str] | None = None,
) -> Trial:
    """Read a tidy CSV or a Vicon Nexus CSV export.

    A file whose first line is a section name, ``Trajectories`` or
    ``Devices``, is a Nexus export; any other is the tidy layout (module
    docstring).

    Parameters
    ----------
    path : str or PathLike
    length_unit : {"mm", "m"}, optional
        Tidy CSV: the unit of the marker columns, default ``"mm"``. Nexus:
        the units line decides; a different `length_unit` is an error.
    markers : sequence of str, optional
        Read only these markers.
    analogs : sequence of str, optional
        Read only these analog channels (``()``: none).

    Returns
    -------
    Trial
        Tidy: ``rate_hz = 1 / median(diff(time_s))``; the analog channels are
        on the marker times. Nexus: see Notes.

    Raises
    ------
    DataError
        Naming the file and the line, column, marker or channel. A tidy file
        of more than :data:`MAX_COLUMNS` columns is read only by the columns
        named (`markers` and `analogs`, each checked against the header before
        any data row is parsed; at most :data:`MAX_COLUMNS` of them); a Nexus
        export with a line of more cells is refused before its cells are parsed.

    Notes
    -----
    *Nexus exports.* Each section is: the section name, the rate in Hz, a
    names line, a header line (``Frame,Sub Frame,...``), a units line, data
    rows, and a blank line (or the end of the file). ``Trajectories`` names
    each marker over its ``X,Y,Z`` columns as ``Subject:Marker``; the prefix
    is removed. ``Devices`` names each device output over its channels
    (``Encoder - ENCODER``) and the header gives the channel names.

    - marker times: ``(Frame - first Frame) / trajectory rate``;
    - device times: ``(Frame - first trajectory Frame) / trajectory rate +
      Sub Frame / device rate`` (one frame of the trajectories holds
      ``device rate / trajectory rate`` sub-frames), so that both share one
      clock;
    - analog channel names: the channel header as Nexus shows it (``ENCODER``,
      ``Fx``); when two devices have a channel of the same name, both become
      ``<Device - Output>:<channel>`` (``Force Plate 1 - Force:Fx``);
    - sections other than Trajectories and Devices (Model Outputs, Joints...)
      are skipped; a Trajectories section is required.
    """
    p = Path(path)
    _check_length_unit(length_unit, p)
    raw = _read_bytes(p)
    if raw.startswith(b"\xef\xbb\xbf"):              # Excel's byte-order mark
        raw = raw[3:]
    line1 = raw.lstrip().partition(b"\n")[0]
    head = [c.strip() for c in line1.decode("latin-1").split(",", 2)]
    if not (_trim(head) and len(_trim(head)) == 1 and _trim(head)[0] in _NEXUS_SECTIONS):
        if line1.count(b",") >= MAX_COLUMNS:           # wide: only the columns asked for
            header, data, lines = read_wide(p, raw, markers, analogs)
            return _tidy_trial(p, header, data, lines, length_unit or "mm", markers, analogs)
        fast = _tidy_fast(raw)
        if fast is not None:
            header, data = fast
            _check_tidy_header(p, header)
            return _tidy_trial(p, header, data, np.arange(data.shape[0]) + 2, length_unit or "mm", markers,
                               analogs)
    # the strict path holds every cell as a string: no line wider than MAX_COLUMNS
    _check_widths(p, raw.split(b"\n"), b",", "a CSV file of more columns is read by the columns named; a "
                  "Vicon Nexus export is read whole")
    rows = _rows(p, _decode(p, raw))
    first = _trim(rows[0]) if rows else []
    if len(first) == 1 and first[0] in _NEXUS_SECTIONS:
        trial = _read_nexus(p, rows, length_unit, markers)
        return trial if analogs is None else trial.select(analogs=analogs)
    return _read_tidy(p, rows, length_unit or "mm", markers, analogs)


def _check_tidy_header(p: Path, header: list[str]) -> None:
    if not header or header[0] != "time_s":
        found = repr(header[0]) if header else "an empty first line"
        raise DataError(p, "header (line 1)", "'time_s' as the first column", found)
    seen: dict[str, int] = {}
    for j, name in enumerate(header):
        if not name:
            raise DataError(p, "header (line 1)", "a name for every column", f"an empty name in column {j + 1}")
        if name in seen:                                 # a dict, not header.index: linear in the width
            raise DataError(p, f"column {name!r}", "unique column names", f"{name!r} twice in the header")
        seen[name] = j


def _read_tidy(p: Path, rows: list[list[str]], length_unit: str, wanted: Sequence[str] | None,
               analogs: Sequence[str] | None) -> Trial:
    header = _trim(rows[0])
    _check_tidy_header(p, header)
    width = len(header)

    # trailing blank lines are harmless (an editor's last newline); blank lines
    # between data rows mean two files pasted together or a damaged file
    stop = len(rows)
    while stop > 1 and _blank(rows[stop - 1]):
        stop -= 1
    for i in range(1, stop):
        if _blank(rows[i]):
            raise DataError(p, f"line {i + 1}", "a data row", "a blank line between data rows")
    cells, lines = _data_block(p, rows, 1, stop, width, 1)
    # strings to numbers, each column checked (the cell at fault named by its line)
    time_col = _parse_columns(p, cells[:, [0]], ["time_s"], lines, required=[True])[0]
    data = np.column_stack([time_col] + _parse_columns(p, cells[:, 1:], header[1:], lines))
    return _tidy_trial(p, header, data, lines, length_unit, wanted, analogs)


def _tidy_trial(p: Path, header: list[str], data: np.ndarray, lines: np.ndarray, length_unit: str,
                wanted: Sequence[str] | None, analogs: Sequence[str] | None = None) -> Trial:
    """The Trial of a tidy CSV's header and numbers (N, width), ``lines`` the file line of each row."""
    # markers: every <name>_x/_y/_z triple, in order of first appearance
    groups, analog_cols = split_names(header)
    for base, axes in groups.items():
        for axis in _AXES:
            if axis not in axes:
                have = ", ".join(f"{base}_{a}" for a in _AXES if a in axes)
                raise DataError(
                    p, f"column '{base}_{axis}'", f"columns {base}_x, {base}_y and {base}_z for marker {base!r}",
                    f"only {have}"
                )
    if not groups:
        raise DataError(p, "header (line 1)", "marker columns <name>_x, <name>_y, <name>_z", "none")
    if wanted is not None:
        chosen = _pick_markers({b: None for b in groups}, wanted, p)
        groups = {b: groups[b] for b in chosen}
    if analogs is not None:
        by_name = {header[j]: j for j in analog_cols}
        for key in [analogs] if isinstance(analogs, str) else analogs:
            if key not in by_name:
                raise DataError(p, f"analog {key!r}", f"one of the analog channels {name_list(by_name)}"
                                if by_name else "an analog channel", "no such channel")
        analog_cols = [by_name[key] for key in ([analogs] if isinstance(analogs, str) else analogs)]

    time_col = data[:, 0]
    if time_col.size < 2:
        raise DataError(p, "time_s", "at least 2 data rows", f"{time_col.size}")
    problem = _time_problem(time_col, lambda i: f"line {lines[i]}")
    if problem:
        raise DataError(p, "time_s", "strictly increasing times", problem)

    factor = LENGTH_UNITS[length_unit]
    found: dict[str, np.ndarray] = {}
    for base, axes in groups.items():
        idx = [axes[a] for a in _AXES]
        found[base] = data[:, idx] * factor
    analog_names = [header[j] for j in analog_cols]
    channels = {name: data[:, j].copy() for name, j in zip(analog_names, analog_cols, strict=True)}
    rate = _rate_from_time(time_col)
    return Trial(
        time_s=time_col,
        markers=found,
        analog_time_s=time_col if channels else np.empty(0),
        analogs=channels,
        rate_hz=rate,
        analog_rate_hz=rate if channels else None,
        source=str(p),
    )


def write_csv(
    trial: Trial,
    path: str | os.PathLike[str],
    *,
    length_unit: str = "mm",
    float_format: str | None = None,
) -> Path:
    """Write a trial in the tidy CSV layout, atomically.

    Parameters
    ----------
    trial : Trial
    path : str or PathLike
        The directory must exist.
    length_unit : {"mm", "m"}, default "mm"
        Unit of the marker columns. The layout has no unit line: read the file
        back with the same ``length_unit``.
    float_format : str, optional
        printf-style format of the marker coordinates in `length_unit`.
        Default ``"%.4f"`` for mm and ``"%.7f"`` for m, the same 1e-4 mm
        resolution (a fixed ``"%.4f"`` in metres would round to 0.1 mm).

    Returns
    -------
    Path
        `path`.

    Notes
    -----
    ``time_s`` and the analog channels are written with the shortest text that
    reads back as the same number, so times and rates survive exactly. Analog
    channels go in columns after the markers, *on the marker times*: channels
    at another rate are linearly interpolated (:meth:`Trial.resample_analogs`;
    at the C3D/Nexus layout the samples at the frame starts are taken as they
    are, the others dropped). Analog units are not written (the layout has no
    place for them). Missing samples are empty cells.
    """
    p = Path(path)
    _check_length_unit(length_unit, p, allow_none=False)
    ff = float_format or ("%.4f" if length_unit == "mm" else "%.7f")
    try:
        ff % 1.0
    except (TypeError, ValueError):
        raise DataError(p, "float_format", "a printf-style format for one number, such as '%.4f'", repr(ff)) from None
    analogs = trial.resample_analogs()
    cols = _column_names(trial, p, analogs)
    factor = LENGTH_UNITS[length_unit]

    data: dict[str, Any] = {"time_s": _repr_floats(trial.time_s)}
    for key, a in trial.markers.items():
        for k, axis in enumerate(_AXES):
            data[f"{key}_{axis}"] = a[:, k] / factor
    for key, a in analogs.items():
        data[key] = _repr_floats(a)
    frame = pd.DataFrame(data, columns=cols)
    with atomic_file(p, "w") as f:
        frame.to_csv(f, index=False, float_format=ff, na_rep="", lineterminator="\n")
    return p


