"""C3D files: read (checked block by block in Python, ezc3d in a child process) and write."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_path, short_file_error
from .errors import DataError
from ._c3d_layout import C3DLayout, check_c3d
from ._isolated import ChildFailed, run_in_child
from ._formats import (LENGTH_UNITS, _C3D_MAX_FRAME, _check_length_unit, _unit_choices, _strip_subject,
                       _check_readable, _pick_markers, _add_unique, _frame_grid, _analog_layout)
from ._trial_type import Trial


def _ezc3d() -> Any:  # the ezc3d module (no type information)
    # imported on first use: the CSV paths do not need the C++ library
    import ezc3d

    return ezc3d


#: Time allowed to the child process that reads a C3D file with ezc3d: a
#: start-up allowance plus the file at 2 MB/s (ezc3d reads about 13 MB/s on
#: one core of a laptop). A reader that takes longer is stuck on a damaged file.
_C3D_TIMEOUT_BASE_S = 30.0
_C3D_TIMEOUT_BYTES_PER_S = 2e6
#: Memory the child may allocate: ezc3d holds about 30 times the file size
#: (an object per point and frame); a small file that asks for gigabytes is damaged.
_C3D_MEMORY_BASE = 512 * 2**20
_C3D_MEMORY_PER_BYTE = 100


def _read_c3d_isolated(p: Path, size: int, timeout_s: float | None) -> dict[str, Any]:
    """ezc3d's reading of `p`, done in a child process (:mod:`pendulum_rig._isolated`).

    :func:`~pendulum_rig._c3d_layout.check_c3d` refuses the damage known to
    crash or mislead ezc3d; the child process contains the rest: a crash, a
    hang or a runaway allocation in ezc3d becomes a DataError here, never the
    end of the caller's process. There is no in-process path: no check short
    of reading the whole file the way ezc3d does would prove a file safe, and
    the child costs some 30 ms.
    """
    from . import _ezc3d_child

    _ezc3d()  # imported here, before the fork: the child must not import anything
    limit = _C3D_TIMEOUT_BASE_S + size / _C3D_TIMEOUT_BYTES_PER_S if timeout_s is None else timeout_s
    try:
        got: dict[str, Any] = run_in_child(
            _ezc3d_child.read,
            str(p),
            timeout_s=limit,
            memory_bytes=_C3D_MEMORY_BASE + _C3D_MEMORY_PER_BYTE * size,
            standalone=True,
        )
    except ChildFailed as e:
        last = f" ({e.stderr_tail})" if e.stderr_tail else ""
        if e.timed_out:
            found = f"the reader did not finish within {limit:g} s and was stopped: is the file damaged?"
        else:
            found = f"the reader {e.reason}{last}: the file is damaged in a way the checks before reading did not catch"
        raise DataError(p, "file", "a C3D file ezc3d can read", found) from None
    if "error" in got:
        if got["stage"] == "read":
            raise DataError(p, "file", "a readable C3D file", got["error"])
        raise DataError(p, "file", "a C3D file with a POINT group and point data", got["error"])
    return got


def _check_c3d_data(p: Path, layout: C3DLayout, pts: np.ndarray, an: np.ndarray) -> None:
    """What ezc3d returned against what the parameters announce; no infinite values."""
    want = (layout.n_points, layout.n_frames)
    if pts.ndim != 3 or pts.shape[0] < 3 or pts.shape[1:] != want:
        raise DataError(
            p, "data section", f"{want[1]} frames of {want[0]} points as the parameters say",
            f"ezc3d read an array of shape {pts.shape} (4, points, frames)",
        )
    if layout.n_analog:
        want_a = (1, layout.n_analog, layout.n_frames * layout.analog_per_frame)
        if an.shape != want_a:
            raise DataError(
                p, "data section", f"{want_a[2]} samples of {want_a[1]} analog channels as the parameters say",
                f"ezc3d read an array of shape {an.shape} (1, channels, samples)",
            )
    bad = np.isinf(pts[:3]).any(axis=0).T  # (frames, points): the first frame first
    if bad.any():
        i, k = (int(v[0]) for v in np.nonzero(bad))
        raise DataError(
            p, f"data section: point {layout.labels[k]!r}", "finite coordinates (or NaN for a missing sample)",
            f"an infinite coordinate at frame {i}",
        )
    if layout.n_analog and np.isinf(an).any():
        j, k = (int(v[0]) for v in np.nonzero(np.isinf(an[0]).T))
        raise DataError(
            p, f"data section: analog {layout.analog_labels[k]!r}", "finite samples (or NaN for a dropout)",
            f"an infinite sample at sample {j}",
        )


def _c3d_strings(group: Mapping[str, Any], name: str) -> list[str] | None:
    """A CHAR parameter and its continuations (``LABELS``, ``LABELS2``, ...)."""
    if name not in group:
        return None
    values = list(group[name]["value"])
    k = 2
    while f"{name}{k}" in group:
        values.extend(group[f"{name}{k}"]["value"])
        k += 1
    return [str(v).strip() for v in values]


def _c3d_float(group: Mapping[str, Any], name: str) -> float | None:
    if name not in group:
        return None
    value = np.asarray(group[name]["value"], dtype=float).ravel()
    return float(value[0]) if value.size else None


def read_c3d(
    path: str | os.PathLike[str],
    *,
    length_unit: str | None = None,
    markers: Sequence[str] | None = None,
    timeout_s: float | None = None,
) -> Trial:
    """Read a C3D file with ezc3d, in a child process, after checking its structure.

    Parameters
    ----------
    path : str or PathLike
    length_unit : {"mm", "m"}, optional
        Only used when the file has no ``POINT:UNITS``; must agree with it
        otherwise.
    markers : sequence of str, optional
        Read only these markers (see :func:`read_trial`).
    timeout_s : float, optional
        Time allowed to ezc3d; default 30 s plus 1 s per 2 MB of file.

    Returns
    -------
    Trial
        ``time_s = (first_frame + k) / POINT:RATE`` with ``first_frame`` the
        zero-based first frame of the header (so a trial cut out of a longer
        recording keeps its times, and :func:`write_c3d` writes them back);
        markers converted to mm from ``POINT:UNITS``; analogs on
        ``time_s[0] + j / ANALOG:RATE``.

    Notes
    -----
    *Missing samples.* A point is missing in a frame when its residual is
    negative (the C3D convention, ezc3d already gives NaN then), when any
    coordinate is NaN, or when all three coordinates are exactly zero (how
    several systems store a gap with a zero residual; a real marker at the
    exact origin of the lab does not happen).

    *Names.* A ``Subject:`` prefix (Vicon) is removed from point labels, as in
    Nexus CSV exports, so that the same trial read from either format has the
    same marker names. Two labels that become equal are an error.

    *Analog scaling.* ezc3d 1.7.2 returns analog data already converted to
    physical values, ``(raw - ANALOG:OFFSET) * ANALOG:SCALE * ANALOG:GEN_SCALE``,
    and applies the inverse when writing (with OFFSET reset to 0); the values
    are therefore used as they are, never scaled a second time.

    *Damaged files.* Before ezc3d sees the file,
    :func:`~pendulum_rig._c3d_layout.check_c3d` reads its header and parameter
    section (Intel and DEC formats; SGI/MIPS is refused, ezc3d cannot read
    it) and checks that the data section has the size the parameters
    announce, to the block. ezc3d then runs in a child process
    (:mod:`pendulum_rig._isolated`; forked on Linux, a few milliseconds), so
    that a crash, a hang or a runaway allocation inside it is a DataError,
    not the end of the program. What ezc3d returns must have the shape the
    parameters announce, and no infinite coordinate or analog sample (a NaN
    coordinate is a missing sample, a NaN analog sample a dropout).

    Raises
    ------
    DataError
        Naming the file and the section or parameter at fault (``header``,
        ``parameter section: POINT:USED``, ``data section``, ``file``...).
    """
    p = Path(path)
    _check_length_unit(length_unit, p)
    size = _check_readable(p)
    layout = check_c3d(p, size)
    got = _read_c3d_isolated(p, size, timeout_s)
    point = got["parameters"].get("POINT", {})
    analog_group = got["parameters"].get("ANALOG", {})
    pts, res, an = got["points"], got["residuals"], got["analogs"]
    first, header_rate, header_analog_rate = got["first_frame"], got["frame_rate"], got["analog_frame_rate"]
    _check_c3d_data(p, layout, pts, an)

    rate = _c3d_float(point, "RATE") or header_rate
    if not (math.isfinite(rate) and rate > 0):
        raise DataError(p, "POINT:RATE", "a positive frame rate in Hz", repr(rate))
    factor = _c3d_length_factor(p, point, length_unit)
    chosen, n_frames = _c3d_markers(p, point, pts, res, factor, markers)
    time_s = (first + np.arange(n_frames)) / rate
    analogs, analog_units, analog_time, analog_rate = _c3d_analogs(
        p, analog_group, an, header_analog_rate, time_s, first, rate
    )

    return Trial(
        time_s=time_s,
        markers=chosen,
        analog_time_s=analog_time,
        analogs=analogs,
        rate_hz=rate,
        analog_rate_hz=analog_rate,
        analog_units=analog_units,
        source=str(p),
    )


def _c3d_length_factor(p: Path, point: Mapping[str, Any], length_unit: str | None) -> float:
    """The factor to mm of the markers: from POINT:UNITS, else `length_unit`; both given must agree."""
    units = _c3d_strings(point, "UNITS") or []
    unit = units[0].lower() if units and units[0] else None
    if unit is None:
        if length_unit is None:
            raise DataError(p, "POINT:UNITS", f"{_unit_choices()} (or pass length_unit=)", "no units in the file")
        unit = length_unit
    elif unit not in LENGTH_UNITS:
        raise DataError(p, "POINT:UNITS", _unit_choices(), repr(units[0]))
    elif length_unit is not None and length_unit != unit:
        raise DataError(p, "POINT:UNITS", f"{length_unit!r} as passed in length_unit", repr(units[0]))
    return LENGTH_UNITS[unit]


def _c3d_markers(
    p: Path, point: Mapping[str, Any], pts: np.ndarray, res: np.ndarray, factor: float,
    markers: Sequence[str] | None,
) -> tuple[dict[str, np.ndarray], int]:
    """The chosen markers in mm by name (missing samples NaN) and the number of frames."""
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise DataError(p, "points", "point data of shape (4, n_points, n_frames)", f"shape {pts.shape}")
    n_points, n_frames = pts.shape[1], pts.shape[2]
    labels = _c3d_strings(point, "LABELS") or []
    if len(labels) < n_points:
        raise DataError(p, "POINT:LABELS", f"{n_points} labels, one per point", f"{len(labels)}")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * factor  # (T, n_points, 3)
    missing = np.isnan(xyz).any(axis=2) | (xyz == 0.0).all(axis=2)
    if res.shape == (1, n_points, n_frames):
        missing |= res[0].T < 0
    xyz[missing] = np.nan

    found: dict[str, np.ndarray] = {}
    for k in range(n_points):
        label = labels[k]
        key = _strip_subject(label)
        if not key:
            raise DataError(p, f"POINT:LABELS[{k}]", "a non-empty point label", repr(label))
        _add_unique(found, key, xyz[:, k, :], p, "marker", label)
    return _pick_markers(found, markers, p), n_frames


def _c3d_analogs(
    p: Path, analog_group: Mapping[str, Any], an: np.ndarray, header_analog_rate: float, time_s: np.ndarray,
    first: int, rate: float,
) -> tuple[dict[str, np.ndarray], dict[str, str], np.ndarray, float | None]:
    """The analog channels by label, their units, their times from the first frame and their rate (None: none)."""
    analogs: dict[str, np.ndarray] = {}
    analog_units: dict[str, str] = {}
    analog_time = np.empty(0)
    analog_rate = None
    if an.ndim == 3 and an.shape[1] > 0 and an.shape[2] > 0:
        n_ch, n_samples = an.shape[1], an.shape[2]
        analog_rate = _c3d_float(analog_group, "RATE") or header_analog_rate
        if not (math.isfinite(analog_rate) and analog_rate > 0):
            raise DataError(p, "ANALOG:RATE", "a positive sample rate in Hz", repr(analog_rate))
        alabels = _c3d_strings(analog_group, "LABELS") or []
        if len(alabels) < n_ch:
            raise DataError(p, "ANALOG:LABELS", f"{n_ch} labels, one per channel", f"{len(alabels)}")
        aunits = _c3d_strings(analog_group, "UNITS") or []
        aunits = aunits + [""] * (n_ch - len(aunits))
        for k in range(n_ch):
            if not alabels[k]:
                raise DataError(p, f"ANALOG:LABELS[{k}]", "a non-empty channel label", repr(alabels[k]))
            _add_unique(analogs, alabels[k], an[0, k, :], p, "analog", alabels[k])
            analog_units[alabels[k]] = aunits[k]
        t0 = time_s[0] if len(time_s) else first / rate
        analog_time = t0 + np.arange(n_samples) / analog_rate
    return analogs, analog_units, analog_time, analog_rate


def write_c3d(trial: Trial, path: str | os.PathLike[str]) -> Path:
    """Write a trial to a C3D file (ezc3d), atomically.

    Parameters
    ----------
    trial : Trial
    path : str or PathLike
        Must end in ``.c3d`` (any case); its directory must exist.

    Returns
    -------
    Path
        `path`.

    Raises
    ------
    DataError
        If the trial does not fit C3D: times not on a uniform grid
        ``(first + k) / rate_hz`` with ``first >= 0`` (``first`` goes to the
        header so that :func:`read_c3d` gives back the same times), more than
        65535 frames, an analog rate that is not an integer multiple of the
        marker rate, or analog samples not covering every frame. Nothing is
        written then.

    Notes
    -----
    Points are stored as 32-bit floats in mm (``POINT:SCALE = -1``), so
    coordinates come back to float32 precision (about 1e-4 mm at 1 m).
    Missing samples are written as NaN coordinates with residual -1 (the C3D
    mark of an invalid point); tracked samples get residual 0. Analog channels
    are written with ``SCALE = 1``, ``OFFSET = 0``, so the stored numbers are
    the values (float32), with ``ANALOG:UNITS`` from ``analog_units``.
    """
    p = Path(path)
    if p.suffix.lower() != ".c3d":
        raise DataError(p, "file suffix", "'.c3d'", repr(p.suffix) if p.suffix else "no suffix")
    first = _frame_grid(trial, p, "C3D")
    n = trial.n_frames
    if first + n > _C3D_MAX_FRAME:
        raise DataError(
            p, "time_s", f"frames 1 to {_C3D_MAX_FRAME} (the C3D header limit)", f"frames {first + 1} to {first + n}"
        )
    per = _analog_layout(trial, p, "C3D") if trial.analogs else 0

    ezc3d = _ezc3d()
    names = list(trial.markers)
    xyz = np.stack([trial.markers[k] for k in names], axis=1)  # (T, n_points, 3)
    missing = np.isnan(xyz[:, :, 0])
    pts = np.ones((4, len(names), n))
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    res = np.zeros((1, len(names), n))
    res[0] = np.where(missing.T, -1.0, 0.0)

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = np.array([trial.rate_hz])
    c["parameters"]["POINT"]["LABELS"]["value"] = names
    c.add_parameter("POINT", "UNITS", ["mm"])
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": res}
    if trial.analogs:
        chans = list(trial.analogs)
        c["parameters"]["ANALOG"]["RATE"]["value"] = np.array([trial.rate_hz * per])
        c["parameters"]["ANALOG"]["LABELS"]["value"] = chans
        c.add_parameter("ANALOG", "UNITS", [trial.analog_units.get(k, "") for k in chans])
        c["data"]["analogs"] = np.stack([trial.analogs[k] for k in chans])[None, :, :]
    else:
        c["data"]["analogs"] = np.zeros((1, 0, 0))
    c["header"]["points"]["first_frame"] = first

    # ezc3d appends ".c3d" to any other name: the temporary name must end so
    expect = (len(names), n, len(trial.analogs), per if trial.analogs else 0)
    with atomic_path(p, suffix=".c3d", check=lambda tmp: _check_written(p, tmp, expect)) as tmp:
        try:
            c.write(str(tmp))
        except (RuntimeError, ValueError, TypeError) as e:   # an OSError is the atomic layer's OutputError
            raise DataError(p, "file", "a C3D file written by ezc3d", f"{type(e).__name__}: {e}") from None
    return p


def _check_written(p: Path, tmp: Path, expect: tuple[int, int, int, int]) -> None:
    """The C3D file ezc3d wrote at `tmp` for `p`, read back before it is renamed: header, parameters and size.

    ezc3d writes through a C++ stream and does not check it: on a full disk
    (or at a file-size limit) it returns success and leaves a short file. The
    header and parameter section are read back (:func:`check_c3d`, no ezc3d),
    the data section's size must be what they announce, and the points,
    frames and analog channels what was written (`expect`: points, frames,
    channels, analog samples per frame).
    """
    if not tmp.exists():   # ezc3d could not open it (a read-only folder...) and said nothing
        raise short_file_error(p, tmp, "ezc3d wrote no file")
    size = tmp.stat().st_size
    try:
        layout = check_c3d(tmp)
    except DataError as exc:
        raise short_file_error(p, tmp, f"ezc3d's file ends at {size:,} bytes, short of what its header and "
                               f"parameters announce ({exc.field})") from None
    found = (layout.n_points, layout.n_frames, layout.n_analog, layout.analog_per_frame)
    if found != expect:
        raise short_file_error(p, tmp, "a C3D file of {} points, {} frames, {} analog channels at {} samples a "
                               "frame read back".format(*found))


