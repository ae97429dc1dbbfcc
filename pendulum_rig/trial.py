"""One recorded trial of the rig: marker trajectories and analog channels.

A :class:`Trial` holds what the camera system recorded: marker positions in
millimetres (NaN where a marker was not tracked) on the marker frame times, and
any analog channels (an encoder, a load cell) on their own sample times. It is
immutable and validated on construction, so that code downstream can rely on
strictly increasing times and ``(T, 3)`` marker arrays without checking again.

Files
-----
:func:`read_trial` chooses the reader by suffix:

``.c3d``
    Read with ezc3d, in a child process, after a check of the file's
    structure (:func:`read_c3d`, :mod:`pendulum_rig.c3d_layout`).
``.csv``
    Either the *tidy* layout this package writes, or a *Vicon Nexus* CSV
    export; told apart by the first line (:func:`read_csv`).

The tidy CSV layout is one header line and one row per marker frame::

    time_s,PEND_x,PEND_y,PEND_z,SLIDER_x,SLIDER_y,SLIDER_z,ENCODER
    0.0,12.3456,-4.5,1002.25,,,,0.013
    0.01,12.4011,-4.5,1002.19,100.5,3.25,998.0,0.014

``time_s`` first (seconds), then ``<MARKER>_x``, ``<MARKER>_y``,
``<MARKER>_z`` for each marker (in the length unit of the file, millimetres
unless told otherwise: the layout has no unit line), then any other column is an
analog channel sampled at the marker times. An empty cell is a missing sample.

Writers (:func:`write_c3d`, :func:`write_csv`, :func:`write_nexus_csv`) write
atomically (:mod:`pendulum_rig.atomic`): a failed or interrupted write leaves
no file, or the previous file untouched, at the target path.

All bad input raises :class:`~pendulum_rig.errors.DataError` naming the file,
the field (column, marker, parameter or line) and what was expected.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from .atomic import atomic_path
from .c3d_layout import C3DLayout, check_c3d
from .errors import DataError
from .isolated import ChildFailed, run_in_child

__all__ = [
    "LENGTH_UNITS",
    "Trial",
    "read_trial",
    "read_c3d",
    "read_csv",
    "write_c3d",
    "write_csv",
    "write_nexus_csv",
]

#: Length units understood in files and in ``length_unit`` arguments, with the
#: factor that converts them to millimetres.
LENGTH_UNITS: dict[str, float] = {"mm": 1.0, "m": 1000.0}

#: How far (in sample periods) a time may be off the uniform grid
#: ``first/rate + k/rate`` and still be written to a format that stores frame
#: numbers instead of times (C3D, Nexus CSV). Large enough to accept times that
#: were printed with 4 decimals at 200 Hz (an error of 1 % of a period), small
#: enough that a genuinely irregular time base is refused, not silently snapped.
GRID_TOLERANCE = 0.05

_AXES = ("x", "y", "z")
_NEXUS_SECTIONS = ("Trajectories", "Devices")
_C3D_MAX_FRAME = 65535  # frame numbers are 16-bit unsigned in the C3D header


# ---------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------


def _fmt_s(t: float) -> str:
    return f"{t:.9g} s"


def _time_problem(t: np.ndarray, label: Callable[[int], str]) -> str | None:
    """Describe the first place where `t` is not strictly increasing, or None."""
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size == 0:
        return None
    i = int(bad[0])
    if t[i + 1] == t[i]:
        return f"a duplicated timestamp: {label(i)} and {label(i + 1)} are both at {_fmt_s(t[i])}"
    return f"time going back at {label(i + 1)}: {_fmt_s(t[i + 1])} after {_fmt_s(t[i])} at {label(i)}"


def _frame_label(i: int) -> str:
    return f"frame {i}"


def _as_float_array(x: Any, file: str | None, what: str) -> np.ndarray:
    # always a copy: the Trial must not share memory with the caller's arrays
    try:
        return np.array(x, dtype=float, copy=True)
    except (TypeError, ValueError):
        raise DataError(file, what, "an array of numbers", f"a {type(x).__name__} that is not numeric") from None


def _rate_from_time(t: np.ndarray) -> float:
    """1 / median sample interval, rounded to 9 significant digits.

    The rounding removes the decimal round-off of printed times (0.03 - 0.02 is
    0.009999999999999998 in binary), so that a 100 Hz file reads as 100 Hz.
    """
    return float(f"{1.0 / float(np.median(np.diff(t))):.9g}")


def _check_length_unit(length_unit: str | None, file: Path | str | None, *, allow_none: bool = True) -> None:
    if length_unit is None and allow_none:
        return
    if length_unit not in LENGTH_UNITS:
        raise DataError(file, "length_unit", _unit_choices(), repr(length_unit))


def _unit_choices() -> str:
    return " or ".join(repr(u) for u in LENGTH_UNITS)


def _strip_subject(label: str) -> str:
    """``"Subject:PEND"`` -> ``"PEND"`` (Vicon prefixes markers with the subject)."""
    return label.rpartition(":")[2].strip()


def _interp_nan(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Linear interpolation that keeps gaps as gaps.

    Unlike :func:`numpy.interp` this gives NaN outside ``[xp[0], xp[-1]]`` (no
    extrapolation) and where either neighbouring sample is NaN; a target time
    that coincides with a sample (to 1e-9 of the interval, so that times
    computed two ways still match) takes that sample as is.
    """
    out = np.full(x.shape, np.nan)
    if xp.size == 0:
        return out
    inside = (x >= xp[0]) & (x <= xp[-1])
    xi = x[inside]
    j = np.clip(np.searchsorted(xp, xi, side="right") - 1, 0, xp.size - 1)
    res = fp[j].astype(float)
    nxt = j < xp.size - 1
    jj = j[nxt]
    w = (xi[nxt] - xp[jj]) / (xp[jj + 1] - xp[jj])
    blend = fp[jj] * (1.0 - w) + fp[jj + 1] * w
    blend = np.where(w < 1e-9, fp[jj], np.where(w > 1.0 - 1e-9, fp[jj + 1], blend))
    res[nxt] = blend
    out[inside] = res
    return out


# ---------------------------------------------------------------------------
# Trial
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class Trial:
    """One recorded trial: marker trajectories (mm) and analog channels.

    Time runs along axis 0 of every array. The arrays are copies of what was
    passed in and are read-only, so a Trial cannot change after validation.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Marker frame times in seconds, strictly increasing, ``T >= 2``.
    markers : mapping of str to array_like, shape (T, 3)
        Marker positions in **millimetres** (readers convert on read), columns
        x, y, z. NaN marks a frame where the marker was not tracked; a frame
        with any NaN coordinate is set missing in all three. Every marker must
        be tracked in at least one frame. At least one marker.
    analog_time_s : array_like, shape (Ta,), optional
        Sample times of the analog channels in seconds, strictly increasing.
        Empty (``Ta = 0``, the default) when there are no analog channels.
    analogs : mapping of str to array_like, shape (Ta,), optional
        Analog channels in their own units, on `analog_time_s` (their own rate
        in C3D and Nexus files, the marker times in tidy CSV). NaN allowed.
    rate_hz : float, optional
        Marker frame rate in Hz. Default: ``1 / median(diff(time_s))``.
    analog_rate_hz : float, optional
        Analog sample rate in Hz; None when there are no analog channels.
        Default when there are channels: ``1 / median(diff(analog_time_s))``.
    analog_units : mapping of str to str, optional
        Unit of each analog channel (``""`` when unknown); channels not listed
        get ``""``.
    source : str, optional
        The file the trial was read from, used in error messages.
    name : str, optional
        A short name; default the stem of `source`, or ``"trial"``.

    Raises
    ------
    DataError
        On any inconsistency: times not strictly increasing (naming the first
        offending frame and calling out duplicated timestamps), fewer than two
        frames, a marker array not of shape (T, 3), a marker missing in every
        frame, analog channels not matching `analog_time_s`.

    Notes
    -----
    ``eq`` is identity (arrays have no single truth value); compare the arrays
    when needed.
    """

    time_s: np.ndarray
    markers: dict[str, np.ndarray]
    analog_time_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    analogs: dict[str, np.ndarray] = field(default_factory=dict)
    rate_hz: float | None = None
    analog_rate_hz: float | None = None
    analog_units: dict[str, str] = field(default_factory=dict)
    source: str | None = None
    name: str = ""

    # -- validation ---------------------------------------------------------

    def __post_init__(self) -> None:
        def put(attr: str, value: Any) -> None:  # frozen: the one way to set a field
            object.__setattr__(self, attr, value)

        file = None if self.source is None else str(self.source)
        put("source", file)

        t = _as_float_array(self.time_s, file, "time_s")
        if t.ndim != 1:
            raise DataError(file, "time_s", "a 1-D array of shape (T,)", f"shape {t.shape}")
        n = t.size
        if n < 2:
            raise DataError(file, "time_s", "at least 2 frames", f"{n}")
        if not np.all(np.isfinite(t)):
            i = int(np.flatnonzero(~np.isfinite(t))[0])
            raise DataError(file, "time_s", "a finite time in every frame", f"{t[i]} at frame {i}")
        problem = _time_problem(t, _frame_label)
        if problem:
            raise DataError(file, "time_s", "strictly increasing times", problem)
        t.setflags(write=False)
        put("time_s", t)

        if not isinstance(self.markers, Mapping) or len(self.markers) == 0:
            raise DataError(file, "markers", "at least one marker", "none")
        markers: dict[str, np.ndarray] = {}
        for key, value in self.markers.items():
            if not isinstance(key, str) or not key.strip():
                raise DataError(file, "markers", "non-empty marker names", repr(key))
            what = f"marker {key!r}"
            a = _as_float_array(value, file, what)
            if a.shape != (n, 3):
                raise DataError(file, what, f"shape ({n}, 3) to match time_s", f"shape {a.shape}")
            if np.isinf(a).any():
                i = int(np.flatnonzero(np.isinf(a).any(axis=1))[0])
                raise DataError(file, what, "finite coordinates or NaN", f"an infinite value at frame {i}")
            # a position is tracked or not: one NaN coordinate makes the frame missing
            a[np.isnan(a).any(axis=1)] = np.nan
            if np.isnan(a[:, 0]).all():
                raise DataError(file, what, "at least one tracked frame", f"all {n} frames missing")
            a.setflags(write=False)
            markers[key] = a
        put("markers", markers)

        rate = self.rate_hz
        rate = _rate_from_time(t) if rate is None else rate
        if not isinstance(rate, (int, float, np.number)) or not math.isfinite(rate) or rate <= 0:
            raise DataError(file, "rate_hz", "a positive frame rate in Hz", repr(rate))
        put("rate_hz", float(rate))

        ta = _as_float_array(self.analog_time_s, file, "analog_time_s")
        if ta.ndim != 1:
            raise DataError(file, "analog_time_s", "a 1-D array of shape (Ta,)", f"shape {ta.shape}")
        if not isinstance(self.analogs, Mapping):
            raise DataError(file, "analogs", "a mapping of channel name to samples", type(self.analogs).__name__)
        if self.analogs and ta.size == 0:
            raise DataError(file, "analog_time_s", "sample times for the analog channels", "none")
        if not np.all(np.isfinite(ta)):
            i = int(np.flatnonzero(~np.isfinite(ta))[0])
            raise DataError(file, "analog_time_s", "a finite time for every sample", f"{ta[i]} at sample {i}")
        problem = _time_problem(ta, lambda i: f"sample {i}")
        if problem:
            raise DataError(file, "analog_time_s", "strictly increasing times", problem)
        ta.setflags(write=False)
        put("analog_time_s", ta)

        analogs: dict[str, np.ndarray] = {}
        for key, value in self.analogs.items():
            if not isinstance(key, str) or not key.strip():
                raise DataError(file, "analogs", "non-empty channel names", repr(key))
            what = f"analog {key!r}"
            a = _as_float_array(value, file, what)
            if a.shape != ta.shape:
                raise DataError(file, what, f"shape {ta.shape} to match analog_time_s", f"shape {a.shape}")
            if np.isinf(a).any():
                i = int(np.flatnonzero(np.isinf(a))[0])
                raise DataError(file, what, "finite samples or NaN", f"an infinite value at sample {i}")
            a.setflags(write=False)
            analogs[key] = a
        put("analogs", analogs)

        arate = self.analog_rate_hz
        if arate is None and analogs:
            if ta.size < 2:
                raise DataError(file, "analog_rate_hz", "a rate for a single analog sample", "none")
            arate = _rate_from_time(ta)
        if arate is not None:
            if not isinstance(arate, (int, float, np.number)) or not math.isfinite(arate) or arate <= 0:
                raise DataError(file, "analog_rate_hz", "a positive sample rate in Hz", repr(arate))
            arate = float(arate)
        put("analog_rate_hz", arate)

        if not isinstance(self.analog_units, Mapping):
            raise DataError(file, "analog_units", "a mapping of channel name to unit", type(self.analog_units).__name__)
        for key, unit in self.analog_units.items():
            if key not in analogs:
                raise DataError(file, f"analog_units {key!r}", "the name of an analog channel", "no such channel")
            if not isinstance(unit, str):
                raise DataError(file, f"analog_units {key!r}", "a unit string", repr(unit))
        put("analog_units", {key: str(self.analog_units.get(key, "")) for key in analogs})

        name = self.name
        if not name:
            name = Path(file).stem if file else "trial"
        put("name", str(name))

    # -- access -------------------------------------------------------------

    def __repr__(self) -> str:
        return (
            f"Trial(name={self.name!r}, frames={self.n_frames}, rate_hz={self.rate_hz:g}, "
            f"markers={list(self.markers)}, analogs={list(self.analogs)}, source={self.source!r})"
        )

    @property
    def n_frames(self) -> int:
        """Number of marker frames ``T``."""
        return int(self.time_s.size)

    @property
    def duration_s(self) -> float:
        """``time_s[-1] - time_s[0]`` in seconds."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def marker_names(self) -> tuple[str, ...]:
        """Marker names in file order."""
        return tuple(self.markers)

    @property
    def analog_names(self) -> tuple[str, ...]:
        """Analog channel names in file order."""
        return tuple(self.analogs)

    def marker(self, name: str) -> np.ndarray:
        """Positions of one marker.

        Parameters
        ----------
        name : str

        Returns
        -------
        ndarray, shape (T, 3)
            Millimetres, NaN where missing; read-only.

        Raises
        ------
        DataError
            Naming the file, the marker and the markers that are there.
        """
        try:
            return self.markers[name]
        except (KeyError, TypeError):
            raise DataError(
                self.source, f"marker {name!r}", f"one of the markers {', '.join(self.markers)}", "no such marker"
            ) from None

    def analog(self, name: str) -> np.ndarray:
        """Samples of one analog channel.

        Returns
        -------
        ndarray, shape (Ta,)
            On :attr:`analog_time_s`; read-only.

        Raises
        ------
        DataError
            Naming the file, the channel and the channels that are there.
        """
        try:
            return self.analogs[name]
        except (KeyError, TypeError):
            if not self.analogs:
                raise DataError(self.source, f"analog {name!r}", "an analog channel", "a trial without analog channels") from None
            raise DataError(
                self.source, f"analog {name!r}", f"one of the analog channels {', '.join(self.analogs)}", "no such channel"
            ) from None

    def missing_summary(self) -> dict[str, dict[str, float]]:
        """How much of each marker is missing.

        Returns
        -------
        dict of str to dict
            Per marker: ``frames_missing`` (int), ``n_gaps`` (int, runs of
            consecutive missing frames, including one at either end),
            ``longest_gap_frames`` (int) and ``longest_gap_s`` (float,
            ``longest_gap_frames / rate_hz``: the time not covered by samples).
        """
        out: dict[str, dict[str, float]] = {}
        for key, a in self.markers.items():
            miss = np.isnan(a[:, 0]).astype(np.int8)
            edges = np.diff(np.concatenate(([0], miss, [0])))
            starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
            longest = int((stops - starts).max()) if starts.size else 0
            out[key] = {
                "frames_missing": int(miss.sum()),
                "n_gaps": int(starts.size),
                "longest_gap_frames": longest,
                "longest_gap_s": longest / self.rate_hz,
            }
        return out

    def analogs_aligned(self) -> bool:
        """True if the analog channels are sampled at the marker times.

        Times match within 1e-6 of a frame period (times computed as
        ``first/rate + k/rate`` and ``t0 + j/analog_rate`` differ by round-off).
        """
        ta = self.analog_time_s
        return bool(
            self.analogs
            and ta.size == self.time_s.size
            and np.allclose(ta, self.time_s, rtol=0.0, atol=1e-6 / self.rate_hz)
        )

    def resample_analogs(self, times_s: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Analog channels linearly interpolated onto other times.

        Parameters
        ----------
        times_s : array_like, shape (N,), optional
            Target times in seconds; default the marker times :attr:`time_s`.

        Returns
        -------
        dict of str to ndarray, shape (N,)
            NaN outside the analog time span and next to missing samples. No
            anti-alias filtering: this is for writing slow channels (an
            encoder) next to markers, not for signal processing; at the marker
            times the samples of a C3D or Nexus file coincide with a marker
            frame, so they are taken as they are.
        """
        x = self.time_s if times_s is None else _as_float_array(times_s, self.source, "times_s")
        if times_s is None and self.analogs_aligned():
            return {key: np.array(a) for key, a in self.analogs.items()}
        return {key: _interp_nan(x, self.analog_time_s, a) for key, a in self.analogs.items()}

    def to_frame(self) -> pd.DataFrame:
        """The markers (and aligned analogs) as a DataFrame in the tidy CSV layout.

        Returns
        -------
        pandas.DataFrame, shape (T, 1 + 3 * n_markers [+ n_analogs])
            Columns ``time_s``, ``<M>_x``, ``<M>_y``, ``<M>_z`` (mm) per
            marker, then the analog channels only if they are sampled at the
            marker times (:meth:`analogs_aligned`); analogs at their own rate
            are left out rather than resampled (see :meth:`resample_analogs`).
        """
        cols: dict[str, np.ndarray] = {"time_s": np.array(self.time_s)}
        for key, a in self.markers.items():
            for k, axis in enumerate(_AXES):
                cols[f"{key}_{axis}"] = np.array(a[:, k])
        if self.analogs_aligned():
            for key, a in self.analogs.items():
                cols.setdefault(key, np.array(a))
        return pd.DataFrame(cols)

    def select(
        self,
        markers: Iterable[str] | None = None,
        *,
        start_s: float | None = None,
        stop_s: float | None = None,
        analogs: Iterable[str] | None = None,
    ) -> "Trial":
        """A new Trial with some markers, channels and/or a time window.

        Parameters
        ----------
        markers : iterable of str, optional
            Markers to keep, in this order; default all.
        start_s, stop_s : float, optional
            Keep marker frames with ``start_s <= time_s <= stop_s``; analog
            samples from the first kept frame up to (not including) one frame
            period after the last, so that a C3D-style trial keeps a whole
            number of analog samples per frame.
        analogs : iterable of str, optional
            Channels to keep; default all.

        Raises
        ------
        DataError
            For an unknown marker or channel, a window with fewer than two
            frames, or a marker missing throughout the window.
        """
        names = list(self.markers) if markers is None else list(markers)
        chans = list(self.analogs) if analogs is None else list(analogs)
        for key in names:
            self.marker(key)
        for key in chans:
            self.analog(key)
        t = self.time_s
        keep = np.ones(t.size, dtype=bool)
        if start_s is not None:
            keep &= t >= start_s
        if stop_s is not None:
            keep &= t <= stop_s
        idx = np.flatnonzero(keep)
        ta = self.analog_time_s
        akeep = np.zeros(ta.size, dtype=bool)
        if idx.size and ta.size:
            lo, hi = t[idx[0]], t[idx[-1]] + (1.0 - 1e-6) / self.rate_hz
            akeep = (ta >= lo - 1e-6 / self.rate_hz) & (ta < hi)
        if not chans:
            akeep[:] = False
        return Trial(
            time_s=t[idx],
            markers={key: self.markers[key][idx] for key in names},
            analog_time_s=ta[akeep],
            analogs={key: self.analogs[key][akeep] for key in chans},
            rate_hz=self.rate_hz,
            analog_rate_hz=self.analog_rate_hz if chans else None,
            analog_units={key: self.analog_units[key] for key in chans},
            source=self.source,
            name=self.name,
        )

    def with_markers(self, names: Iterable[str]) -> "Trial":
        """A new Trial with only these markers (see :meth:`select`)."""
        return self.select(list(names))


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def read_trial(
    path: str | os.PathLike,
    *,
    length_unit: str | None = None,
    markers: Sequence[str] | None = None,
) -> Trial:
    """Read a trial from a C3D, CSV or TRC file, chosen by suffix.

    Parameters
    ----------
    path : str or PathLike
        A ``.c3d`` file (:func:`read_c3d`), a ``.csv`` file, tidy or Vicon
        Nexus export (:func:`read_csv`), or an OpenSim ``.trc`` marker file
        (:func:`pendulum_rig.trc.read_trc`). The suffix is case-insensitive.
    length_unit : {"mm", "m"}, optional
        The length unit of the file when the file does not say: tidy CSV
        (default ``"mm"``), or a C3D file without ``POINT:UNITS``. When the
        file does say (C3D ``POINT:UNITS``, the Nexus units line), the file
        decides and a different `length_unit` is an error.
    markers : sequence of str, optional
        Read only these markers (after removing ``Subject:`` prefixes). Real
        C3D files often carry labels that are never tracked in a trial; those
        would otherwise fail validation (a marker missing in every frame).

    Returns
    -------
    Trial
        Markers in millimetres.

    Raises
    ------
    DataError
        Missing, empty, truncated or malformed file; unknown suffix or unit.
    """
    p = Path(path)
    _check_length_unit(length_unit, p)
    suffix = p.suffix.lower()
    if suffix == ".c3d":
        return read_c3d(p, length_unit=length_unit, markers=markers)
    if suffix == ".csv":
        return read_csv(p, length_unit=length_unit, markers=markers)
    if suffix == ".trc":
        from .trc import read_trc   # its own module; it builds on this one's helpers

        return read_trc(p, length_unit=length_unit, markers=markers)
    raise DataError(p, "file suffix", "'.c3d', '.csv' or '.trc'", repr(p.suffix) if p.suffix else "no suffix")


def _check_readable(p: Path) -> int:
    """Raise DataError unless `p` is an existing non-empty file; return its size."""
    try:
        st = p.stat()
    except FileNotFoundError:
        raise DataError(p, "file", "an existing file", "no such file") from None
    except OSError as e:
        raise DataError(p, "file", "a readable file", e.strerror or type(e).__name__) from None
    if not p.is_file():
        raise DataError(p, "file", "a file", "a directory" if p.is_dir() else "not a regular file")
    if st.st_size == 0:
        raise DataError(p, "file", "a non-empty file", "an empty file (0 bytes)")
    return st.st_size


def _pick_markers(
    found: dict[str, np.ndarray], wanted: Sequence[str] | None, file: Path
) -> dict[str, np.ndarray]:
    if wanted is None:
        return found
    if isinstance(wanted, str):  # a lone name is a sequence of characters; help the caller
        wanted = [wanted]
    out = {}
    for key in wanted:
        if key not in found:
            raise DataError(file, f"marker {key!r}", f"one of the markers {', '.join(found)}", "no such marker")
        out[key] = found[key]
    return out


def _add_unique(store: dict[str, Any], key: str, value: Any, file: Path, kind: str, original: str) -> None:
    if key in store:
        raise DataError(file, f"{kind} {key!r}", f"unique {kind} names", f"{original!r} repeats the name {key!r}")
    store[key] = value


# -- C3D ---------------------------------------------------------------------


def _ezc3d():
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
    """ezc3d's reading of `p`, done in a child process (:mod:`pendulum_rig.isolated`).

    :func:`~pendulum_rig.c3d_layout.check_c3d` refuses the damage known to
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
        got = run_in_child(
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


def _c3d_strings(group: Mapping, name: str) -> list[str] | None:
    """A CHAR parameter and its continuations (``LABELS``, ``LABELS2``, ...)."""
    if name not in group:
        return None
    values = list(group[name]["value"])
    k = 2
    while f"{name}{k}" in group:
        values.extend(group[f"{name}{k}"]["value"])
        k += 1
    return [str(v).strip() for v in values]


def _c3d_float(group: Mapping, name: str) -> float | None:
    if name not in group:
        return None
    value = np.asarray(group[name]["value"], dtype=float).ravel()
    return float(value[0]) if value.size else None


def read_c3d(
    path: str | os.PathLike,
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
    :func:`~pendulum_rig.c3d_layout.check_c3d` reads its header and parameter
    section (Intel and DEC formats; SGI/MIPS is refused, ezc3d cannot read
    it) and checks that the data section has the size the parameters
    announce, to the block. ezc3d then runs in a child process
    (:mod:`pendulum_rig.isolated`; forked on Linux, a few milliseconds), so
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

    units = _c3d_strings(point, "UNITS")
    unit = units[0].lower() if units and units[0] else None
    if unit is None:
        if length_unit is None:
            raise DataError(p, "POINT:UNITS", f"{_unit_choices()} (or pass length_unit=)", "no units in the file")
        unit = length_unit
    elif unit not in LENGTH_UNITS:
        raise DataError(p, "POINT:UNITS", _unit_choices(), repr(units[0]))
    elif length_unit is not None and length_unit != unit:
        raise DataError(p, "POINT:UNITS", f"{length_unit!r} as passed in length_unit", repr(units[0]))
    factor = LENGTH_UNITS[unit]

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
    chosen = _pick_markers(found, markers, p)

    time_s = (first + np.arange(n_frames)) / rate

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
        t0 = time_s[0] if n_frames else first / rate
        analog_time = t0 + np.arange(n_samples) / analog_rate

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


# -- CSV ---------------------------------------------------------------------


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
            if col[i].lower() != "nan":  # a literal "nan" is a missing sample, as an empty cell
                raise DataError(p, f"column {name!r}", "a finite number or an empty cell", f"{str(col[i])!r} on line {lines[i]}")
        if required is not None and required[j]:
            gaps = np.flatnonzero(np.isnan(vals))
            if gaps.size:
                raise DataError(p, f"column {name!r}", "a value on every row", f"an empty cell on line {lines[gaps[0]]}")
        out.append(vals)
    return out


def read_csv(
    path: str | os.PathLike,
    *,
    length_unit: str | None = None,
    markers: Sequence[str] | None = None,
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

    Returns
    -------
    Trial
        Tidy: ``rate_hz = 1 / median(diff(time_s))``; the analog channels are
        on the marker times. Nexus: see Notes.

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
    head = [c.strip() for c in raw.lstrip().partition(b"\n")[0].decode("latin-1").split(",")]
    if not (_trim(head) and len(_trim(head)) == 1 and _trim(head)[0] in _NEXUS_SECTIONS):
        fast = _tidy_fast(raw)
        if fast is not None:
            header, data = fast
            _check_tidy_header(p, header)
            return _tidy_trial(p, header, data, np.arange(data.shape[0]) + 2, length_unit or "mm", markers)
    rows = _rows(p, _decode(p, raw))
    first = _trim(rows[0]) if rows else []
    if len(first) == 1 and first[0] in _NEXUS_SECTIONS:
        return _read_nexus(p, rows, length_unit, markers)
    return _read_tidy(p, rows, length_unit or "mm", markers)


def _data_block(
    p: Path, rows: list[list[str]], start: int, stop: int, width: int, header_line: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``start:stop`` (0-based indices) as a string array and their line numbers."""
    block = [_fit_width(rows[i], width, p, i + 1, header_line) for i in range(start, stop)]
    lines = np.arange(start, stop) + 1
    cells = np.array(block, dtype=str).reshape(len(block), width)
    return cells, lines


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


def _read_tidy(p: Path, rows: list[list[str]], length_unit: str, wanted: Sequence[str] | None) -> Trial:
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
    return _tidy_trial(p, header, data, lines, length_unit, wanted)


def _tidy_trial(p: Path, header: list[str], data: np.ndarray, lines: np.ndarray, length_unit: str,
                wanted: Sequence[str] | None) -> Trial:
    """The Trial of a tidy CSV's header and numbers (N, width), ``lines`` the file line of each row."""
    # markers: every <name>_x/_y/_z triple, in order of first appearance
    groups: dict[str, dict[str, int]] = {}
    analog_cols: list[int] = []
    for j, name in enumerate(header[1:], start=1):
        base, sep, axis = name.rpartition("_")
        if sep and base and axis in _AXES:
            groups.setdefault(base, {})[axis] = j
        else:
            analog_cols.append(j)
    for base, axes in groups.items():
        for axis in _AXES:
            if axis not in axes:
                have = ", ".join(f"{base}_{a}" for a in _AXES if a in axes)
                raise DataError(
                    p, f"column '{base}_{axis}'", f"columns {base}_x, {base}_y and {base}_z for marker {base!r}", f"only {have}"
                )
    if not groups:
        raise DataError(p, "header (line 1)", "marker columns <name>_x, <name>_y, <name>_z", "none")
    if wanted is not None:
        chosen = _pick_markers({b: None for b in groups}, wanted, p)  # type: ignore[arg-type]
        groups = {b: groups[b] for b in chosen}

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
    analogs = {name: data[:, j].copy() for name, j in zip(analog_names, analog_cols)}
    rate = _rate_from_time(time_col)
    return Trial(
        time_s=time_col,
        markers=found,
        analog_time_s=time_col if analogs else np.empty(0),
        analogs=analogs,
        rate_hz=rate,
        analog_rate_hz=rate if analogs else None,
        source=str(p),
    )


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
                p, f"line {i + 1}", "a section name line (Trajectories or Devices) after a blank line", repr(",".join(rows[i]))
            )
        name = title[0]
        rate_row = _trim(need(i + 1, "the rate line", name))
        if len(rate_row) != 1 or not _is_number(rate_row[0]) or not float(rate_row[0]) > 0:
            raise DataError(p, f"line {i + 2}", f"the rate in Hz of section {name!r} (one positive number)", repr(",".join(rate_row)))
        names = need(i + 2, "the names line", name)
        header = _trim(need(i + 3, "the header line (Frame,Sub Frame,...)", name))
        if len(header) < 3 or header[0].lower() != "frame" or header[1].lower() != "sub frame" or not all(header[2:]):
            raise DataError(
                p, f"line {i + 4}", f"the header line 'Frame,Sub Frame,<columns>' of section {name!r}", repr(",".join(rows[i + 3]))
            )
        width = len(header)
        names = _fit_names(p, names, width, i + 3, "names line")
        units = _fit_names(p, need(i + 4, "the units line", name), width, i + 5, "units line")
        if names[0] or names[1] or units[0] or units[1]:
            raise DataError(p, f"line {i + 3}", "names and units lines starting with two empty cells", "a value under Frame or Sub Frame")
        start = i + 5
        stop = start
        while stop < n and not _blank(rows[stop]):
            stop += 1
        if stop == start:
            raise DataError(p, f"line {start + 1}", f"data rows in section {name!r}", "none")
        cells, lines = _data_block(p, rows, start, stop, width, i + 4)
        if name in sections:
            raise DataError(p, f"line {i + 1}", f"one {name!r} section", f"a second one (the first on line {sections[name].title_line})")
        sections[name] = _Section(name, float(rate_row[0]), names, header, units, cells, lines, i + 1, i + 3, i + 4, i + 5)
        i = stop
    return sections


def _fit_names(p: Path, row: list[str], width: int, line: int, what: str) -> list[str]:
    # names and units lines may stop early when their last cells are empty
    if any(row[width:]):
        raise DataError(p, f"line {line}", f"a {what} no wider than the header ({width} cells)", f"{len(_trim(row))} cells")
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
    sections = _nexus_sections(p, rows)
    if "Trajectories" not in sections:
        raise DataError(p, "Trajectories", "a Trajectories section with the markers", f"only {', '.join(sections)}")
    traj = sections["Trajectories"]
    width = len(traj.header)
    if (width - 2) % 3:
        raise DataError(p, f"line {traj.header_line}", "X,Y,Z columns for every marker", f"{width - 2} columns after Sub Frame")

    found: dict[str, np.ndarray] = {}
    units_of: dict[str, str] = {}
    cols_of: dict[str, list[int]] = {}
    for j in range(2, width, 3):
        label = traj.names[j]
        if not label or traj.names[j + 1] or traj.names[j + 2]:
            raise DataError(
                p, f"line {traj.names_line}", f"one marker name per X,Y,Z triple (at column {j + 1})", repr(",".join(traj.names[j : j + 3]))
            )
        if [h.upper() for h in traj.header[j : j + 3]] != ["X", "Y", "Z"]:
            raise DataError(p, f"line {traj.header_line}", f"X,Y,Z under marker {label!r}", repr(",".join(traj.header[j : j + 3])))
        key = _strip_subject(label)
        if not key:
            raise DataError(p, f"line {traj.names_line}", "a marker name after the subject", repr(label))
        _add_unique(cols_of, key, [j, j + 1, j + 2], p, "marker", label)
        unit_cells = {u.lower() for u in traj.units[j : j + 3]}
        if len(unit_cells) != 1:
            raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", "one unit for X, Y and Z", repr(",".join(traj.units[j : j + 3])))
        unit = unit_cells.pop() or length_unit
        if unit is None:
            raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", _unit_choices(), "an empty unit")
        if unit not in LENGTH_UNITS:
            raise DataError(p, f"units of marker {key!r} (line {traj.units_line})", _unit_choices(), repr(traj.units[j]))
        if length_unit is not None and unit != length_unit:
            raise DataError(
                p, f"units of marker {key!r} (line {traj.units_line})", f"{length_unit!r} as passed in length_unit", repr(unit)
            )
        units_of[key] = unit
    if wanted is not None:
        cols_of = _pick_markers(cols_of, wanted, p)  # type: ignore[arg-type]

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
        dev = sections["Devices"]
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
        for ch, own, unit, vals in zip(channels, owners, dev.units[2:], values):
            key = f"{own}:{ch}" if ch in repeated else ch
            _add_unique(analogs, key, vals, p, "analog", key)
            analog_units[key] = unit
        analog_rate = dev.rate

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


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def _frame_grid(trial: Trial, p: Path, fmt: str) -> int:
    """The zero-based frame number of ``time_s[0]``; DataError off the grid.

    Formats that store frame numbers (C3D, Nexus) can only hold
    ``time_s = (first + k) / rate_hz``.
    """
    rate, t = trial.rate_hz, trial.time_s
    f = t[0] * rate
    first = int(round(f))
    if first < 0 or abs(f - first) > GRID_TOLERANCE:
        raise DataError(
            p,
            "time_s",
            f"time_s[0] a non-negative multiple of 1/rate_hz = {1 / rate:.6g} s ({fmt} stores frame numbers, not times)",
            _fmt_s(t[0]),
        )
    off = np.abs(t * rate - (first + np.arange(t.size)))
    i = int(np.argmax(off))
    if off[i] > GRID_TOLERANCE:
        raise DataError(
            p,
            "time_s",
            f"uniform sampling at rate_hz = {rate:g} Hz ({fmt} has one frame rate)",
            f"frame {i} at {_fmt_s(t[i])}, {off[i]:.3g} frame periods off the grid",
        )
    return first


def _analog_layout(trial: Trial, p: Path, fmt: str) -> int:
    """Analog samples per marker frame; DataError unless the layout fits `fmt`.

    C3D and Nexus store a whole number of analog samples in every marker
    frame, starting with the frame.
    """
    rate, arate = trial.rate_hz, trial.analog_rate_hz
    if arate is None:  # Trial fills it in when there are analogs; kept for direct callers
        raise DataError(p, "analog_rate_hz", "a rate for the analog channels", "none")
    ratio = arate / rate
    per = int(round(ratio))
    if per < 1 or abs(ratio - per) > 1e-6 * ratio:
        raise DataError(
            p,
            "analog_rate_hz",
            f"an integer multiple of the marker rate {rate:g} Hz ({fmt} stores a whole number of analog samples per frame)",
            f"{arate:g} Hz ({ratio:.6g} times the marker rate)",
        )
    n = trial.n_frames * per
    if trial.analog_time_s.size != n:
        raise DataError(
            p, "analog_time_s", f"{n} samples ({per} per frame x {trial.n_frames} frames)", f"{trial.analog_time_s.size}"
        )
    off = np.abs((trial.analog_time_s - trial.time_s[0]) * arate - np.arange(n))
    i = int(np.argmax(off))
    if off[i] > GRID_TOLERANCE:
        raise DataError(
            p,
            "analog_time_s",
            f"samples every 1/{arate:g} s from the first marker frame",
            f"sample {i} at {_fmt_s(trial.analog_time_s[i])}",
        )
    return per


def write_c3d(trial: Trial, path: str | os.PathLike) -> Path:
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
    with atomic_path(p, suffix=".c3d") as tmp:
        try:
            c.write(str(tmp))
        except (OSError, RuntimeError, ValueError, TypeError) as e:
            raise DataError(p, "file", "a C3D file written by ezc3d", f"{type(e).__name__}: {e}") from None
    return p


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


def write_csv(
    trial: Trial,
    path: str | os.PathLike,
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
    with atomic_path(p) as tmp:
        frame.to_csv(tmp, index=False, float_format=ff, na_rep="", lineterminator="\n")
    return p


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
        lines.append([str(i + 1), "0"] + ["" if m[i] else c[i] for c, m in zip(coords, missing)])
    with atomic_path(p) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            csv.writer(f, lineterminator="\r\n").writerows(lines)  # Nexus is a Windows program
    return p
