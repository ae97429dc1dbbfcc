"""The :class:`Trial` type: one recorded trial, validated on construction.

A :class:`Trial` holds what the camera system recorded: marker positions in
millimetres (NaN where a marker was not tracked) on the marker frame times, and
any analog channels (an encoder, a load cell) on their own sample times. It is
immutable and validated on construction, so that code downstream can rely on
strictly increasing times and ``(T, 3)`` marker arrays without checking again.

This module imports no file format: the readers and writers
(:mod:`pendulum_rig.c3d`, :mod:`pendulum_rig.csvfiles`, :mod:`pendulum_rig.nexus`,
:mod:`pendulum_rig.trc`, :mod:`pendulum_rig.mot`) build on it, and
:mod:`pendulum_rig.trial` (``read_trial``, the dispatcher by suffix) sits above them
and re-exports :class:`Trial`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from .errors import DataError, name_list
from .gaps import resample_keeping_gaps

__all__ = ["Trial"]

_AXES = ("x", "y", "z")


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
    """1 / the median sample interval, rounded to 9 significant digits (0.03 - 0.02 is
    0.009999999999999998: a 100 Hz file reads as 100 Hz). The interval is the mean of those within
    4 steps of a double of the median: at a Unix-epoch time (1.7e9 s, steps of 2.4e-7 s) 100 Hz
    intervals are 0.01 s +- 2.4e-7 s, and one of them would read as 100.000095 Hz."""
    d = np.diff(t)
    med = float(np.median(d))
    near = d[np.abs(d - med) <= 4 * np.spacing(float(np.abs(t).max()))]
    return float(f"{1.0 / float(near.mean() if near.size else med):.9g}")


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
    rate_hz: float = None  # type: ignore[assignment]  # None: from time_s; a float once built (__post_init__)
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
        t = _checked_frame_times(self.time_s, file)
        put("time_s", t)
        markers = _checked_markers(self.markers, t.size, file)
        put("markers", markers)
        rate = self.rate_hz
        rate = _rate_from_time(t) if rate is None else rate
        if not isinstance(rate, (int, float, np.number)) or not math.isfinite(rate) or rate <= 0:
            raise DataError(file, "rate_hz", "a positive frame rate in Hz", repr(rate))
        put("rate_hz", float(rate))
        ta = _checked_analog_times(self.analog_time_s, self.analogs, file)
        put("analog_time_s", ta)
        analogs = _checked_analogs(self.analogs, ta, file)
        put("analogs", analogs)
        put("analog_rate_hz", _checked_analog_rate(self.analog_rate_hz, analogs, ta, file))
        put("analog_units", _checked_analog_units(self.analog_units, analogs, file))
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
                self.source, f"marker {name!r}", f"one of the markers {name_list(self.markers)}", "no such marker"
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
                raise DataError(self.source, f"analog {name!r}", "an analog channel",
                                "a trial without analog channels") from None
            raise DataError(
                self.source, f"analog {name!r}", f"one of the analog channels {name_list(self.analogs)}",
                "no such channel"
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
        return {key: resample_keeping_gaps(x, self.analog_time_s, a) for key, a in self.analogs.items()}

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


# -- the checks of Trial's fields (Trial.__post_init__, in its order) ---------------------------


def _checked_frame_times(time_s: Any, file: str | None) -> np.ndarray:
    """``time_s`` as a read-only float array: 1-D, at least 2 frames, finite, strictly increasing."""
    t = _as_float_array(time_s, file, "time_s")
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
    return t


def _checked_markers(given: Any, n: int, file: str | None) -> dict[str, np.ndarray]:
    """The markers as read-only ``(n, 3)`` arrays, a frame with one NaN coordinate all NaN."""
    if not isinstance(given, Mapping) or len(given) == 0:
        raise DataError(file, "markers", "at least one marker", "none")
    markers: dict[str, np.ndarray] = {}
    for key, value in given.items():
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
    return markers


def _checked_analog_times(analog_time_s: Any, analogs: Any, file: str | None) -> np.ndarray:
    """``analog_time_s`` as a read-only float array (1-D, finite, increasing; given with analogs)."""
    ta = _as_float_array(analog_time_s, file, "analog_time_s")
    if ta.ndim != 1:
        raise DataError(file, "analog_time_s", "a 1-D array of shape (Ta,)", f"shape {ta.shape}")
    if not isinstance(analogs, Mapping):
        raise DataError(file, "analogs", "a mapping of channel name to samples", type(analogs).__name__)
    if analogs and ta.size == 0:
        raise DataError(file, "analog_time_s", "sample times for the analog channels", "none")
    if not np.all(np.isfinite(ta)):
        i = int(np.flatnonzero(~np.isfinite(ta))[0])
        raise DataError(file, "analog_time_s", "a finite time for every sample", f"{ta[i]} at sample {i}")
    problem = _time_problem(ta, lambda i: f"sample {i}")
    if problem:
        raise DataError(file, "analog_time_s", "strictly increasing times", problem)
    ta.setflags(write=False)
    return ta


def _checked_analogs(given: Mapping[str, Any], ta: np.ndarray, file: str | None) -> dict[str, np.ndarray]:
    """The analog channels as read-only arrays of ``analog_time_s``'s shape (NaN allowed, no inf)."""
    analogs: dict[str, np.ndarray] = {}
    for key, value in given.items():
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
    return analogs


def _checked_analog_rate(arate: Any, analogs: dict[str, np.ndarray], ta: np.ndarray,
                         file: str | None) -> float | None:
    """The analog rate given, or from the analog times when there are channels; None without."""
    if arate is None and analogs:
        if ta.size < 2:
            raise DataError(file, "analog_rate_hz", "a rate for a single analog sample", "none")
        arate = _rate_from_time(ta)
    if arate is not None:
        if not isinstance(arate, (int, float, np.number)) or not math.isfinite(arate) or arate <= 0:
            raise DataError(file, "analog_rate_hz", "a positive sample rate in Hz", repr(arate))
        return float(arate)
    return None


def _checked_analog_units(units: Any, analogs: dict[str, np.ndarray], file: str | None) -> dict[str, str]:
    """A unit string for every analog channel ("" when not given); a unit names an existing channel."""
    if not isinstance(units, Mapping):
        raise DataError(file, "analog_units", "a mapping of channel name to unit", type(units).__name__)
    for key, unit in units.items():
        if key not in analogs:
            raise DataError(file, f"analog_units {key!r}", "the name of an analog channel", "no such channel")
        if not isinstance(unit, str):
            raise DataError(file, f"analog_units {key!r}", "a unit string", repr(unit))
    return {key: str(units.get(key, "")) for key in analogs}
