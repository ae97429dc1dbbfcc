"""Vicon Nexus CSV exports (Trajectories and Devices sections): read and write."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_file
from .errors import DataError
from ._formats import (LENGTH_UNITS, _unit_choices, _strip_subject, _pick_markers, _add_unique, _frame_grid,
                       _analog_layout)
from ._trial_type import Trial, _time_problem
from ._textcells import _trim, _blank, _parse_columns, _data_block, _repr_floats


@dataclass
class _Section:
    name: str
    rate: float
    names: list[str]
    header: list[str]
    units: list[str]
    cells: np.ndarray
    lines: np.ndarray
    title_line: int  # 1-based line numbers, for messages
    names_line: int
    header_line: int
    units_line: int


def _nexus_sections(p: Path, rows: list[list[str]]) -> dict[str, _Section]:
    sections: dict[str, _Section] = {}
    n = len(rows)
    i = 0

    def need(k: int, what: str, name: str) -> list[str]:
        if k >= n:
            raise DataError(p, f"line {k + 1}", f"{what} of section {name!r}", "the end of the file")
        return rows[k]

    while i < n:
        if _blank(rows[i]):
            i += 1
            continue
        title = _trim(rows[i])
        if len(title) != 1 or _is_number(title[0]):
            raise DataError(
                p, f"line {i + 1}", "a section name line (Trajectories or Devices) after a blank line",
                repr(",".join(rows[i]))
            )
        name = title[0]
        rate_row = _trim(need(i + 1, "the rate line", name))
        if len(rate_row) != 1 or not _is_number(rate_row[0]) or not float(rate_row[0]) > 0:
            raise DataError(p, f"line {i + 2}", f"the rate in Hz of section {name!r} (one positive number)",
                            repr(",".join(rate_row)))
        names = need(i + 2, "the names line", name)
        header = _trim(need(i + 3, "the header line (Frame,Sub Frame,...)", name))
        if len(header) < 3 or header[0].lower() != "frame" or header[1].lower() != "sub frame" or not all(header[2:]):
            raise DataError(
                p, f"line {i + 4}", f"the header line 'Frame,Sub Frame,<columns>' of section {name!r}",
                repr(",".join(rows[i + 3]))
            )
        width = len(header)
        names = _fit_names(p, names, width, i + 3, "names line")
        units = _fit_names(p, need(i + 4, "the units line", name), width, i + 5, "units line")
        if names[0] or names[1] or units[0] or units[1]:
            raise DataError(p, f"line {i + 3}", "names and units lines starting with two empty cells",
                            "a value under Frame or Sub Frame")
        start = i + 5
        stop = start
        while stop < n and not _blank(rows[stop]):
            stop += 1
        if stop == start:
            raise DataError(p, f"line {start + 1}", f"data rows in section {name!r}", "none")
        cells, lines = _data_block(p, rows, start, stop, width, i + 4)
        if name in sections:
            raise DataError(p, f"line {i + 1}", f"one {name!r} section",
                            f"a second one (the first on line {sections[name].title_line})")
        sections[name] = _Section(name, float(rate_row[0]), names, header, units, cells, lines, i + 1, i + 3, i + 4,
                                  i + 5)
        i = stop
    return sections


def _fit_names(p: Path, row: list[str], width: int, line: int, what: str) -> list[str]:
    # names and units lines may stop early when their last cells are empty
    if any(row[width:]):
        raise DataError(p, f"line {line}", f"a {what} no wider than the header ({width} cells)",
                        f"{len(_trim(row))} cells")
    row = row[:width]
    return row + [""] * (width - len(row))


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _frames(p: Path, sec: _Section) -> tuple[np.ndarray, np.ndarray]:
    frame, sub = _parse_columns(p, sec.cells[:, :2], sec.header[:2], sec.lines, required=[True, True])
    for col, label in ((frame, sec.header[0]), (sub, sec.header[1])):
        bad = np.flatnonzero((col != np.round(col)) | (col < 0))
        if bad.size:
            raise DataError(p, f"column {label!r}", "a whole number", f"{col[bad[0]]:g} on line {sec.lines[bad[0]]}")
    return frame, sub


def _read_nexus(p: Path, rows: list[list[str]], length_unit: str | None, wanted: Sequence[str] | None) -> Trial:
    """The trial of a Nexus CSV export's rows: markers from Trajectories, analog channels from Devices."""
    sections = _nexus_sections(p, rows)
    if "Trajectories" not in sections:
        raise DataError(p, "Trajectories", "a Trajectories section with the markers", f"only {', '.join(sections)}")
    traj = sections["Trajectories"]
    cols_of, units_of = _marker_columns(p, traj, length_unit)
    if wanted is not None:
        cols_of = _pick_markers(cols_of, wanted, p)

    found: dict[str, np.ndarray] = {}
    frame, _ = _frames(p, traj)
    f0 = frame[0]
    time_s = (frame - f0) / traj.rate
    problem = _time_problem(time_s, lambda i: f"line {traj.lines[i]}")
    if problem:
        raise DataError(p, "Frame (Trajectories)", "strictly increasing frame numbers", problem)
    for key, idx in cols_of.items():
        vals = _parse_columns(p, traj.cells[:, idx], [f"{key} {traj.header[j]}" for j in idx], traj.lines)
        found[key] = np.column_stack(vals) * LENGTH_UNITS[units_of[key]]

    analogs: dict[str, np.ndarray] = {}
    analog_units: dict[str, str] = {}
    analog_time = np.empty(0)
    analog_rate = None
    if "Devices" in sections:
        analogs, analog_units, analog_time = _device_channels(p, sections["Devices"], traj, f0)
        analog_rate = sections["Devices"].rate

    return Trial(
        time_s=time_s,
        markers=found,
        analog_time_s=analog_time,
        analogs=analogs,
        rate_hz=traj.rate,
        analog_rate_hz=analog_rate,
        analog_units=analog_units,
        source=str(p),
    )


def _marker_columns(
    p: Path, traj: _Section, length_unit: str | None
) -> tuple[dict[str, list[int]], dict[str, str]]:
    """Each marker's X, Y, Z columns and its unit, by name without the subject, from the Trajectories header."""
    width = len(traj.header)
    if (width - 2) % 3:
        raise DataError(p, f"line {traj.header_line}", "X,Y,Z columns for every marker",
                        f"{width - 2} columns after Sub Frame")
    units_of: dict[str, str] = {}
    cols_of: dict[str, list[int]] = {}
    for j in range(2, width, 3):
        label = traj.names[j]
        if not label or traj.names[j + 1] or traj.names[j + 2]:
            raise DataError(
                p, f"line {traj.names_line}", f"one marker name per X,Y,Z triple (at column {j + 1})",
                repr(",".join(traj.names[j : j + 3]))
            )
        if [h.upper() for h in traj.header[j : j + 3]] != ["X", "Y", "Z"]:
            raise DataError(p, f"line {traj.header_line}", f"X,Y,Z under marker {label!r}",
                            repr(",".join(traj.header[j : j + 3])))
        key = _strip_subject(label)
        if not key:
            raise DataError(p, f"line {traj.names_line}", "a marker name after the subject", repr(label))
        _add_unique(cols_of, key, [j, j + 1, j + 2], p, "marker", label)
        units_of[key] = _marker_unit(p, traj, j, key, length_unit)
    return cols_of, units_of


def _marker_unit(p: Path, traj: _Section, j: int, key: str, length_unit: str | None) -> str:
    """The unit of the marker in columns j to j + 2: one for X, Y and Z, known, as `length_unit` when given."""
    unit_cells = {u.lower() for u in traj.units[j : j + 3]}
    if len(unit_cells) != 1:
        raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", "one unit for X, Y and Z",
                        repr(",".join(traj.units[j : j + 3])))
    unit = unit_cells.pop() or length_unit
    if unit is None:
        raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", _unit_choices(), "an empty unit")
    if unit not in LENGTH_UNITS:
        raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", _unit_choices(),
                        repr(traj.units[j]))
    if length_unit is not None and unit != length_unit:
        raise DataError(
            p, f"units of marker {key!r} (line {traj.units_line})", f"{length_unit!r} as passed in length_unit",
            repr(unit)
        )
    return unit


def _device_channels(
    p: Path, dev: _Section, traj: _Section, f0: float
) -> tuple[dict[str, np.ndarray], dict[str, str], np.ndarray]:
    """The Devices section's channels by name (``device:channel`` when a name repeats), their units, their times."""
    dframe, dsub = _frames(p, dev)
    per_frame = dev.rate / traj.rate
    bad = np.flatnonzero(dsub >= per_frame * (1 + 1e-9))
    if bad.size:
        raise DataError(
            p,
            f"line {dev.lines[bad[0]]}",
            f"Sub Frame below {per_frame:g} (device rate {dev.rate:g} Hz / trajectory rate {traj.rate:g} Hz)",
            f"{dsub[bad[0]]:g}",
        )
    analog_time = (dframe - f0) / traj.rate + dsub / dev.rate
    problem = _time_problem(analog_time, lambda i: f"line {dev.lines[i]}")
    if problem:
        raise DataError(p, "Frame, Sub Frame (Devices)", "strictly increasing device samples", problem)
    if not dev.names[2]:
        raise DataError(p, f"line {dev.names_line}", "a device name above the first channel", "an empty cell")
    owners, owner = [], ""
    for j in range(2, len(dev.header)):
        owner = dev.names[j] or owner
        owners.append(owner)
    channels = dev.header[2:]
    repeated = {c for c in channels if channels.count(c) > 1}
    values = _parse_columns(p, dev.cells[:, 2:], channels, dev.lines)
    analogs: dict[str, np.ndarray] = {}
    analog_units: dict[str, str] = {}
    for ch, own, unit, samples in zip(channels, owners, dev.units[2:], values, strict=True):
        key = f"{own}:{ch}" if ch in repeated else ch
        _add_unique(analogs, key, samples, p, "analog", key)
        analog_units[key] = unit
    return analogs, analog_units, analog_time


def write_nexus_csv(trial: Trial, path: str | os.PathLike, *, subject: str = "Subject") -> Path:
    """Write a trial as a Vicon Nexus CSV export, atomically.

    A ``Devices`` section (if there are analog channels) and a
    ``Trajectories`` section, as Nexus writes them; :func:`read_csv` reads it
    back. Marker names get the ``<subject>:`` prefix; each analog channel is
    its own device output ``<subject> - <channel>``.

    Parameters
    ----------
    trial : Trial
    path : str or PathLike
    subject : str, default "Subject"

    Returns
    -------
    Path
        `path`.

    Raises
    ------
    DataError
        Times off a uniform grid, or analogs not at an integer multiple of the
        marker rate starting with the first frame (as for :func:`write_c3d`).

    Notes
    -----
    Frames are numbered from 1, so the trial read back starts at time 0.
    Coordinates are written in mm with 6 decimals, analogs with the shortest
    exact text.
    """
    p = Path(path)
    _frame_grid(trial, p, "Nexus CSV")
    per = _analog_layout(trial, p, "Nexus CSV") if trial.analogs else 0
    n = trial.n_frames
    lines: list[list[str]] = []
    if trial.analogs:
        chans = list(trial.analogs)
        lines.append(["Devices"])
        lines.append([f"{trial.analog_rate_hz:g}"])
        lines.append(["", ""] + [f"{subject} - {ch}" for ch in chans])
        lines.append(["Frame", "Sub Frame"] + chans)
        lines.append(["", ""] + [trial.analog_units.get(ch, "") for ch in chans])
        vals = [_repr_floats(trial.analogs[ch]) for ch in chans]
        for j in range(n * per):
            lines.append([str(1 + j // per), str(j % per)] + [v[j] for v in vals])
        lines.append([])
    names = list(trial.markers)
    lines.append(["Trajectories"])
    lines.append([f"{trial.rate_hz:g}"])
    row = ["", ""]
    for key in names:
        row += [f"{subject}:{key}", "", ""]
    lines.append(row)
    lines.append(["Frame", "Sub Frame"] + ["X", "Y", "Z"] * len(names))
    lines.append(["", ""] + ["mm"] * (3 * len(names)))
    coords = []
    for key in names:
        for k in range(3):
            coords.append(np.char.mod("%.6f", trial.markers[key][:, k]))
    missing = [np.isnan(trial.markers[key][:, 0]) for key in names for _ in range(3)]
    for i in range(n):
        lines.append([str(i + 1), "0"] + ["" if m[i] else c[i] for c, m in zip(coords, missing, strict=True)])
    with atomic_file(p, "w") as f:
        csv.writer(f, lineterminator="\r\n").writerows(lines)  # Nexus is a Windows program
    return p
