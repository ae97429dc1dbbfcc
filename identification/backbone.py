"""Backbone curves of a free decay (paper Eqs. 1-2, Feldman's FREEVIB).

A free decay ``y(t)`` of a weakly damped oscillator is read as a slowly
varying amplitude ``A(t)`` and frequency ``omega(t)``. Plotted against each
other they give the *frequency backbone* ``omega(A)``; the instantaneous
damping ratio against ``A`` gives the *damping backbone* ``zeta(A)``. The
shapes of the two curves identify the stiffness and damping laws (MODEL.md,
"Backbone curves" and "Equivalent linear damping, by harmonic balance").

This module owns the backbone type and its two estimators (one result type,
:class:`Backbone`):

:func:`peak_backbone`
    The paper's method. Extrema with sub-sample refinement, their amplitudes
    ``A_i = |y_i - offset|``, the instantaneous periods between consecutive
    same-side extrema, the frequency at each extremum by paper Eq. (1) (the
    "three-period mean", :func:`three_period_frequency`) and the damping by
    Feldman's formula (below).
:func:`hilbert_backbone`
    Feldman's FREEVIB: the analytic signal ``z = y + i H[y]`` gives ``A = |z|``
    and ``omega = d arg(z) / dt`` continuously.

and the extrema of a decay however few (:func:`decay_extrema`, the detection
of :mod:`identification._extrema`).

Damping (the paper's printed Eq. 2 is garbled; Feldman's form, MODEL.md)::

    h = -(A_dot / A + omega_dot / (2 omega)),   zeta = h / omega,   omega = 2 pi F

For ``x'' + 2 h x' + omega_0^2 x = 0`` this gives ``h`` exactly; the
``omega_dot`` term removes the part of the amplitude change that comes from a
changing frequency (a softening pendulum speeds up as it decays).

The fits that read the backbones (harmonic balance) are in
:mod:`identification.damping`; :func:`identification.plots.plot_backbone`
draws them.

numpy, scipy and pandas only.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, cast

import numpy as np
from numpy.typing import ArrayLike, DTypeLike
import pandas as pd
from scipy.fft import next_fast_len
from scipy.interpolate import CubicSpline
from scipy.signal import hilbert

from pendulum_rig.errors import DataError
from pendulum_rig.gaps import fill_gaps

from ._extrema import _Extrema, _find_extrema
from ._signal import _boxcar2, _check_positive, _dilate, _local_poly, _segments

__all__ = [
    "Backbone",
    "peak_backbone",
    "hilbert_backbone",
    "three_period_frequency",
    "decay_extrema",
]

# The smallest number of extrema a backbone needs: Eq. (1) at extremum i uses
# extrema i-2 .. i+2, so five give one frequency.
_MIN_EXTREMA = 5


# --- result type ----------------------------------------------------------------------
#: A decay's rest value: estimated (None or "extrema", "tail") or given.
_Offset = float | Literal["extrema", "tail"] | None


def _frozen_array(a: ArrayLike, dtype: DTypeLike = float) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True).ravel()
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Backbone:
    """Amplitude, frequency and damping of a free decay, point by point.

    One point per extremum (:func:`peak_backbone`) or per sample of the
    decimated analytic signal (:func:`hilbert_backbone`). Entries that cannot
    be computed (the first and last two extrema of a run have no Eq. (1)
    frequency) are NaN; fits skip them.

    Attributes
    ----------
    time_s : ndarray, shape (n,)
        Time of the point, s (the refined extremum time for the peak method).
    amplitude : ndarray, shape (n,)
        Amplitude ``|y - offset|``, in the units of ``y`` (rad for the
        pendulum angle, m for the slider displacement).
    frequency_hz : ndarray, shape (n,)
        Instantaneous (damped) frequency ``F``, Hz.
    zeta : ndarray, shape (n,)
        Instantaneous damping ratio ``h / omega`` (Feldman), 1.
    side : ndarray of int8, shape (n,)
        +1 for a maximum, -1 for a minimum, 0 for a Hilbert sample.
    segment : ndarray of int, shape (n,)
        Run of consecutive extrema (or contiguous valid samples) the point
        belongs to; a NaN gap or a lost extremum starts a new run, and
        periods are never paired across runs.
    method : str
        ``"peak"`` or ``"hilbert"``.
    offset : float
        The rest value removed from ``y`` before taking amplitudes, units of ``y``.
    noise_std : float
        Estimated standard deviation of the measurement noise on ``y``
        (robust, from sixth differences), units of ``y``; an upper bound when
        the sampling is coarse (the signal itself leaks into the differences).
    """

    time_s: np.ndarray
    amplitude: np.ndarray
    frequency_hz: np.ndarray
    zeta: np.ndarray
    side: np.ndarray
    segment: np.ndarray
    method: str
    offset: float
    noise_std: float = float("nan")

    def __post_init__(self) -> None:
        n = np.asarray(self.time_s).size
        for name, dtype in (("time_s", float), ("amplitude", float), ("frequency_hz", float),
                            ("zeta", float), ("side", np.int8), ("segment", np.int64)):
            arr = _frozen_array(getattr(self, name), dtype)
            if arr.size != n:
                raise DataError(None, name, f"{n} values like time_s", f"{arr.size} values")
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "offset", float(self.offset))
        object.__setattr__(self, "noise_std", float(self.noise_std))

    def __len__(self) -> int:
        return int(self.time_s.size)

    @property
    def omega_rad_s(self) -> np.ndarray:
        """Instantaneous angular frequency ``2 pi F``, rad/s, shape (n,)."""
        return cast(np.ndarray, 2.0 * math.pi * self.frequency_hz)

    @property
    def valid(self) -> np.ndarray:
        """Points where amplitude, frequency and zeta are all finite, bool (n,)."""
        return cast(np.ndarray, np.isfinite(self.amplitude) & np.isfinite(self.frequency_hz) & np.isfinite(self.zeta))

    def subset(self, mask: ArrayLike) -> "Backbone":
        """The points where ``mask`` (bool, shape (n,)) is true."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != self.time_s.shape:
            raise DataError(None, "mask", f"a boolean array of shape {self.time_s.shape}", f"shape {mask.shape}")
        return dataclasses.replace(self, time_s=self.time_s[mask], amplitude=self.amplitude[mask],
                                   frequency_hz=self.frequency_hz[mask], zeta=self.zeta[mask],
                                   side=self.side[mask], segment=self.segment[mask])

    def to_frame(self) -> pd.DataFrame:
        """The points as a table.

        Columns ``time_s, amplitude, frequency_hz, omega_rad_s, zeta, side,
        segment``; ``method``, ``offset`` and ``noise_std`` in ``attrs``.
        """
        frame = pd.DataFrame({
            "time_s": self.time_s, "amplitude": self.amplitude, "frequency_hz": self.frequency_hz,
            "omega_rad_s": self.omega_rad_s, "zeta": self.zeta, "side": self.side, "segment": self.segment,
        })
        frame.attrs.update(method=self.method, offset=self.offset, noise_std=self.noise_std)
        return frame


def _check_backbone(backbone: object) -> Backbone:
    if not isinstance(backbone, Backbone):
        raise DataError(None, "backbone", "a Backbone (peak_backbone or hilbert_backbone)",
                        type(backbone).__name__)
    return backbone


# --- input checks ---------------------------------------------------------------------
def _check_series(time_s: ArrayLike, y: ArrayLike, *,
                  min_samples: int = 2 * _MIN_EXTREMA + 1) -> tuple[np.ndarray, np.ndarray]:
    try:
        t = np.asarray(time_s, dtype=float)
    except (TypeError, ValueError):
        raise DataError(None, "time_s", "a 1-D array of sample times, s", f"{type(time_s).__name__}") from None
    if t.ndim != 1:
        raise DataError(None, "time_s", "a 1-D array of sample times, s", f"shape {t.shape}")
    if t.size < min_samples:
        raise DataError(None, "time_s", f"at least {min_samples} samples", f"{t.size}")
    bad = ~np.isfinite(t)
    if bad.any():
        raise DataError(None, "time_s", "finite sample times", f"{int(bad.sum())} non-finite, first at index "
                        f"{int(np.argmax(bad))}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise DataError(None, "time_s", "strictly increasing times",
                        f"time_s[{i + 1}] = {t[i + 1]:g} <= time_s[{i}] = {t[i]:g}")
    try:
        v = np.asarray(y, dtype=float)
    except (TypeError, ValueError):
        raise DataError(None, "y", "a 1-D array of numbers (NaN for gaps)", f"{type(y).__name__}") from None
    if v.shape != t.shape:
        raise DataError(None, "y", f"shape {t.shape}, like time_s", f"shape {v.shape}")
    if np.isinf(v).any():
        raise DataError(None, "y", "finite values (NaN marks a gap)", f"{int(np.isinf(v).sum())} infinite values")
    n_ok = int(np.isfinite(v).sum())
    if n_ok < min_samples:
        raise DataError(None, "y", f"at least {min_samples} finite samples", f"{n_ok}")
    return t, v


def _check_offset(offset: _Offset) -> Literal["extrema", "tail"] | float:
    if offset is None or (isinstance(offset, str) and offset in ("extrema", "tail")):
        return "extrema" if offset is None else offset
    if isinstance(offset, (int, float, np.integer, np.floating)) and not isinstance(offset, bool) \
            and math.isfinite(float(offset)):
        return float(offset)
    raise DataError(None, "offset", "None, 'extrema', 'tail' or a finite rest value", repr(offset))


def _check_trim(trim: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(trim, (int, np.integer)) and not isinstance(trim, bool):
        pair = (int(trim), int(trim))
    elif isinstance(trim, (tuple, list)) and len(trim) == 2 and all(
            isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in trim):
        pair = (int(trim[0]), int(trim[1]))
    else:
        raise DataError(None, "trim", "a non-negative integer or a pair (start, end) of them", repr(trim))
    if min(pair) < 0:
        raise DataError(None, "trim", "non-negative numbers of extrema", repr(trim))
    return pair


# --- extrema --------------------------------------------------------------------------
def decay_extrema(time_s: ArrayLike, y: ArrayLike, *,
                  with_release: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The extrema of a decay, however few: what a too-short backbone still gives.

    The same detection as :func:`peak_backbone` (prominence above the noise,
    sub-sample refinement, alternation), with no minimum count. A decay
    released from rest starts at an extremum that peak detection cannot see
    (it has no left neighbour): with ``with_release`` the first finite sample
    is added as one when it lies beyond the first detected extremum's rest
    level on the other side and is farther out than the first extremum
    (the release of a decaying swing).

    Returns
    -------
    times_s, values, sides : ndarray, shape (n,)
        Extremum times (s), values (units of ``y``) and sides (+1 maxima, -1 minima).
    noise_std : float
        The noise standard deviation found in ``y``.
    """
    t, v = _check_series(time_s, y, min_samples=5)
    ext = _find_extrema(t, v, min_amplitude=None, half_window=None, window_periods=0.1, max_gap_s=None)
    times, values, sides = ext.time, ext.value, ext.side
    first = int(np.argmax(np.isfinite(v)))
    if with_release and times.size and t[first] < times[0]:
        mid = float(np.median(values)) if times.size >= 2 else float(np.nanmean(v))
        if sides[0] * (v[first] - mid) < 0 and abs(v[first] - mid) >= abs(values[0] - mid):
            times = np.concatenate([[t[first]], times])
            values = np.concatenate([[v[first]], values])
            sides = np.concatenate([[-sides[0]], sides])
    return times, values, sides, ext.noise


def _estimate_offset(ext: _Extrema, t: np.ndarray, y: np.ndarray, how: Literal["extrema", "tail"] | float,
                     tail_fraction: float) -> float:
    if not isinstance(how, str):
        return float(how)
    if how == "extrema":
        mids = []
        for r in np.unique(ext.run):
            v = ext.value[ext.run == r]
            if v.size >= 3:
                # (v[k-1] + 2 v[k] + v[k+1]) / 4: cancels a linearly decaying amplitude exactly
                mids.append((v[:-2] + 2.0 * v[1:-1] + v[2:]) / 4.0)
        if mids:
            return float(np.median(np.concatenate(mids)))
    ok = np.isfinite(y)
    t_cut = t[0] + (1.0 - tail_fraction) * (t[-1] - t[0])
    tail = y[ok & (t >= t_cut)]
    if tail.size == 0:
        tail = y[ok]
    return float(np.mean(tail))


def three_period_frequency(times_s: ArrayLike) -> np.ndarray:
    """Frequency at each extremum by paper Eq. (1), the "three-period mean".

    ``times_s`` are the times of consecutive, alternating extrema (max, min,
    max, ...) of one run. The instantaneous period centred on extremum ``k`` is
    the time between its two neighbours, which are extrema of the same side::

        T_k = t_{k+1} - t_{k-1}

    and the frequency at extremum ``i`` is the mean of the three neighbouring
    instantaneous frequencies (paper Eq. 1)::

        F_i = (1 / T_{i-1} + 1 / T_i + 1 / T_{i+1}) / 3

    i.e. the two same-side periods that end and start at extremum ``i`` and
    the opposite-side period that straddles it (the paper's "three opposite
    consecutive instantaneous periods"); it spans extrema ``i-2 .. i+2``.

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Strictly increasing extremum times, s.

    Returns
    -------
    ndarray, shape (n,)
        ``F_i`` in Hz; NaN for the first two and the last two extrema.
    """
    t = np.asarray(times_s, dtype=float)
    if t.ndim != 1:
        raise DataError(None, "times_s", "a 1-D array of extremum times, s", f"shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise DataError(None, "times_s", "finite extremum times", "non-finite values")
    if np.any(np.diff(t) <= 0):
        raise DataError(None, "times_s", "strictly increasing extremum times", "a non-increasing step")
    n = t.size
    F = np.full(n, np.nan)
    if n < _MIN_EXTREMA:
        return F
    T = np.full(n, np.nan)
    T[1:-1] = t[2:] - t[:-2]
    F[2:-2] = (1.0 / T[1:-3] + 1.0 / T[2:-2] + 1.0 / T[3:-1]) / 3.0
    return F


# --- the peak backbone ----------------------------------------------------------------
def peak_backbone(time_s: ArrayLike, y: ArrayLike, *, min_amplitude: float | None = None,
                  trim: int | tuple[int, int] = 1, offset: _Offset = None,
                  smooth: int = 3, half_window: int | None = None, window_periods: float = 0.1,
                  max_gap_s: float | None = None, tail_fraction: float = 0.1) -> Backbone:
    """Backbone from the extrema of a free decay (the paper's method).

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Strictly increasing sample times, s. Near-uniform sampling is assumed
        for the refinement window (its width is set from the median spacing).
    y : array_like, shape (T,)
        The decaying signal (rad or m); NaN marks missing samples.
    min_amplitude : float, optional
        Extrema with ``|y_i - offset|`` below this are dropped, and it is the
        least prominence a detected extremum must have. Default: none beyond
        the noise threshold (prominence ``10 noise_std``).
    trim : int or (int, int), default 1
        Number of extrema dropped at the start and at the end of the record
        (the release and the last, often stick-affected, swing).
    offset : None, "extrema", "tail" or float
        The decay's rest value, removed before taking amplitudes. ``None`` or
        ``"extrema"`` (default): median of ``(y_{k-1} + 2 y_k + y_{k+1}) / 4``
        over consecutive extremum values, which cancels a linearly decaying
        amplitude; ``"tail"``: mean of the last ``tail_fraction`` of the record;
        a number: used as given.
    smooth : int, default 3
        Half-width, in same-side extrema, of the local quadratic fits that
        differentiate ``A`` (per side) and ``ln omega`` (over ``2 smooth``
        alternating extrema, the same time span); ``2 smooth + 1`` points each.
    half_window : int, optional
        Half-width in samples of the least-squares parabola that refines each
        extremum; 1 is the parabola through the three samples around it.
        Default: ``window_periods`` of the local period (at least 1, at most
        0.2 periods), so that noisy, finely sampled data use many samples and
        coarse data (10 samples per cycle) use three.
    window_periods : float, default 0.1
        See ``half_window``. A parabola fitted over +-0.1 period of a cosine
        under-reads its peak by ``(0.2 pi)^4 / 280 = 6e-4`` relative, the same
        for every extremum, so it cancels in ``A_dot / A``.
    max_gap_s : float, optional
        NaN gaps up to this long are bridged (linearly, for detection only):
        the extrema on either side stay paired, and an extremum whose three
        samples touch the gap is dropped, which breaks the run there. Longer
        gaps always break period pairing. Default: a tenth of the period (too
        short to hide a pair of extrema); 0 breaks pairing at every gap.
    tail_fraction : float, default 0.1
        Part of the record used by ``offset="tail"``.

    Returns
    -------
    Backbone
        One point per kept extremum, ``method="peak"``. Amplitudes
        ``A_i = |y_i - offset|`` (maxima and minima kept apart by ``side``);
        ``frequency_hz`` by paper Eq. (1) (:func:`three_period_frequency`);
        ``zeta = h / omega`` with ``h = -(A_dot / A + omega_dot / (2 omega))``,
        where ``A_dot / A`` comes from the local quadratic fit of the same
        side's amplitudes (value and slope at the extremum) and
        ``omega_dot / omega`` from that of ``ln omega`` over the alternating
        sequence. NaN where the neighbours needed are missing.
        Differentiating ``A`` (not ``ln A``) is exact for Coulomb friction's
        linear decay; for an exponential decay the 7-point quadratic reads
        the rate high by ``1.17 (2 pi zeta)^2`` (0.02 % at zeta = 0.002,
        1.2 % at 0.016).

    Raises
    ------
    DataError
        ``time_s`` not 1-D, too short, not finite or not strictly increasing;
        ``y`` of another shape or infinite; bad options; fewer than five
        usable extrema (field ``y``).

    Notes
    -----
    Extrema are found per stretch of finite (or bridged) samples with
    ``scipy.signal.find_peaks`` (prominence above the noise threshold) and
    forced to alternate. An extremum is dropped when its three central
    samples touch a NaN, when its refinement window leaves the stretch or is
    less than three quarters finite, or when it lies on the wrong side of the
    offset. A dropped or undetected extremum (two same-side extrema in a row,
    or a half-period spacing off its neighbours' by more than -40 / +60 %)
    starts a new run: periods and derivatives never reach across a lost
    extremum or a long gap.
    """
    t, v = _check_series(time_s, y)
    min_amplitude, (trim0, trim1), how, window_periods, tail_fraction, max_gap_s = _check_peak_options(
        min_amplitude, trim, offset, smooth, half_window, window_periods, tail_fraction, max_gap_s)
    ext = _find_extrema(t, v, min_amplitude=min_amplitude, half_window=half_window, window_periods=window_periods,
                        max_gap_s=max_gap_s)
    off = _estimate_offset(ext, t, v, how, tail_fraction)
    tt, aa, ss, rr = _usable_extrema(ext, off, min_amplitude, trim0, trim1)
    F, zeta = _peak_rates(tt, aa, ss, rr, smooth)
    return Backbone(time_s=tt, amplitude=aa, frequency_hz=F, zeta=zeta, side=ss, segment=rr,
                    method="peak", offset=off, noise_std=ext.noise)


def _check_peak_options(
    min_amplitude: float | None, trim: int | tuple[int, int], offset: _Offset, smooth: int, half_window: int | None,
    window_periods: float, tail_fraction: float, max_gap_s: float | None,
) -> tuple[float | None, tuple[int, int], Literal["extrema", "tail"] | float, float, float, float | None]:
    """:func:`peak_backbone`'s options checked, in the order of its signature (max_gap_s last)."""
    min_amplitude = _check_positive("min_amplitude", min_amplitude, allow_none=True, allow_zero=True)
    trims = _check_trim(trim)
    how = _check_offset(offset)
    if not (isinstance(smooth, (int, np.integer)) and not isinstance(smooth, bool) and smooth >= 1):
        raise DataError(None, "smooth", "a positive integer number of extrema", repr(smooth))
    if half_window is not None and not (isinstance(half_window, (int, np.integer))
                                        and not isinstance(half_window, bool) and half_window >= 1):
        raise DataError(None, "half_window", "a positive integer number of samples or None", repr(half_window))
    window_periods = _check_positive("window_periods", window_periods)
    tail_fraction = _check_positive("tail_fraction", tail_fraction)

    max_gap_s = _check_positive("max_gap_s", max_gap_s, allow_none=True, allow_zero=True)
    return min_amplitude, trims, how, window_periods, tail_fraction, max_gap_s


def _usable_extrema(
    ext: _Extrema, off: float, min_amplitude: float | None, trim0: int, trim1: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The kept extrema's times, amplitudes, sides and runs (numbered from 0), enough of them for Eq. (1)."""
    # amplitudes; an extremum on the wrong side of the rest value (or too small) is dropped
    amp = ext.side * (ext.value - off)
    keep = amp > (0.0 if min_amplitude is None else min_amplitude)
    n = ext.time.size
    keep[:min(trim0, n)] = False
    if trim1:
        keep[max(0, n - trim1):] = False
    # a dropped extremum inside a run breaks the run there
    run = ext.run.copy()
    breaks = np.cumsum(~keep)
    run = run * (n + 1) + breaks
    tt, aa, ss, rr = ext.time[keep], amp[keep], ext.side[keep], run[keep]
    if tt.size < _MIN_EXTREMA:
        raise DataError(None, "y", f"a free decay with at least {_MIN_EXTREMA} usable extrema",
                        f"{tt.size} (of {n} detected; noise_std {ext.noise:.3g})")
    _, rr = np.unique(rr, return_inverse=True)
    if np.bincount(rr).max() < _MIN_EXTREMA:
        raise DataError(None, "y", f"a run of at least {_MIN_EXTREMA} consecutive extrema (paper Eq. 1)",
                        f"runs of at most {np.bincount(rr).max()} between gaps")
    return tt, aa, ss, rr


def _peak_rates(
    tt: np.ndarray, aa: np.ndarray, ss: np.ndarray, rr: np.ndarray, smooth: int
) -> tuple[np.ndarray, np.ndarray]:
    """Frequency (Eq. 1) and damping ratio at each extremum, run by run; NaN where neighbours are missing."""
    F = np.full(tt.size, np.nan)
    zeta = np.full(tt.size, np.nan)
    for r in np.unique(rr):
        sel = np.flatnonzero(rr == r)
        F[sel] = three_period_frequency(tt[sel])
        okf = sel[np.isfinite(F[sel])]
        if okf.size == 0:
            continue
        omega = 2.0 * math.pi * F[okf]
        _, dlnw = _local_poly(tt[okf], np.log(omega), 2 * smooth)
        # A_dot / A per side, from the value and slope of a local quadratic in A
        adot_over_a = np.full(tt.size, np.nan)
        for s in (1, -1):
            ss_sel = sel[ss[sel] == s]
            if ss_sel.size >= 2:
                a_fit, a_der = _local_poly(tt[ss_sel], aa[ss_sel], smooth)
                with np.errstate(divide="ignore", invalid="ignore"):
                    adot_over_a[ss_sel] = a_der / a_fit
        h = -(adot_over_a[okf] + 0.5 * dlnw)
        zeta[okf] = h / omega
    return F, zeta


# --- the Hilbert backbone -------------------------------------------------------------
def hilbert_backbone(time_s: ArrayLike, y: ArrayLike, *, smooth_s: float | None = None, trim_s: float | None = None,
                     offset: _Offset = None,
                     step_s: float | None = None, min_amplitude: float | None = None,
                     max_gap_s: float | None = None) -> Backbone:
    """Backbone from the analytic signal (Feldman's FREEVIB).

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Strictly increasing sample times, s; resampled linearly onto a uniform
        grid of the median spacing when not uniform.
    y : array_like, shape (T,)
        The decaying signal (rad or m); NaN marks missing samples.
    smooth_s : float, optional
        Length of the moving average, applied twice (a zero-phase triangle of
        twice this length), that smooths ``ln A`` and the phase. Default: one
        mean period, which nulls the ripple at twice the frequency (and its
        harmonics) that a non-sinusoidal waveform leaves in ``A`` and ``omega``.
    trim_s : float, optional
        Time discarded at both ends of the record, of each NaN gap and of the
        end of motion (the last extremum), where the transform has end
        effects. Default: three mean periods (the end error of the
        damping falls from ~6 % at two periods to ~1.6 % at three); never less
        than ``smooth_s``.
    offset : None, "extrema", "tail" or float
        Rest value removed before the transform; as in :func:`peak_backbone`.
    step_s : float, optional
        Spacing of the returned points, s (the estimates are smoothed over
        ``smooth_s`` anyway). Default: half a mean period.
    min_amplitude : float, optional
        Points with a smaller amplitude are dropped; also the extremum
        detection threshold (see :func:`peak_backbone`).
    max_gap_s : float, optional
        Interior NaN gaps up to this long are filled by a cubic spline for the
        transform (relative error at most ``(omega g)^4 / 384`` for a gap
        ``g``, 4e-4 at a tenth of a period) and only the gap, widened by its
        own length each side, is marked invalid; longer gaps are filled
        linearly and everything within ``trim_s`` of them is invalid.
        Default: a tenth of the mean period.

    Returns
    -------
    Backbone
        ``method="hilbert"``, ``side`` 0, ``segment`` numbering the valid
        stretches. ``amplitude = |z|`` (the fundamental's amplitude: it reads
        a pendulum's peak amplitude low by about ``A^3 / 192``),
        ``frequency_hz = (d phase / dt) / (2 pi)``, ``zeta = h / omega``.

    Raises
    ------
    DataError
        As :func:`peak_backbone`; also when nothing is left after trimming.

    Notes
    -----
    NaN gaps are filled for the transform only (see ``max_gap_s``); the
    samples after the last extremum (the motion has stopped or sunk below the
    detection threshold) are treated as a long gap. The derivatives
    are central differences (``numpy.gradient``) of the smoothed ``ln A`` and
    phase; ``omega_dot / omega`` is the central difference of the smoothed
    ``omega`` divided by it.
    """
    t, v = _check_series(time_s, y)
    smooth_s = _check_positive("smooth_s", smooth_s, allow_none=True)
    trim_s = _check_positive("trim_s", trim_s, allow_none=True, allow_zero=True)
    step_s = _check_positive("step_s", step_s, allow_none=True)
    min_amplitude = _check_positive("min_amplitude", min_amplitude, allow_none=True, allow_zero=True)
    how = _check_offset(offset)

    max_gap_s = _check_positive("max_gap_s", max_gap_s, allow_none=True, allow_zero=True)
    ext = _find_extrema(t, v, min_amplitude=min_amplitude, half_window=None, window_periods=0.1,
                        max_gap_s=max_gap_s)
    if ext.time.size < 3:
        raise DataError(None, "y", "a free decay with at least 3 extrema (to set the mean period)",
                        f"{ext.time.size} extrema")
    off = _estimate_offset(ext, t, v, how, 0.1)
    period = _mean_period(ext)
    smooth_s = period if smooth_s is None else smooth_s
    trim_s = 3.0 * period if trim_s is None else trim_s
    trim_s = max(trim_s, smooth_s)
    step_s = 0.5 * period if step_s is None else step_s
    max_gap_s = ext.max_gap_s if max_gap_s is None else max_gap_s

    dt, tu, yu = _uniform_grid(t, v)
    missing, short, short_guard, long_bad = _gap_masks(tu, yu, dt, max_gap_s, ext.time[-1] + 0.25 * period)
    samples, x = _bridged(tu, yu - off, missing, short)
    A_s, omega, zeta, invalid = _analytic_rates(tu, samples, x, dt, smooth_s, trim_s, long_bad, short_guard)
    pick, stretch = _picked(~invalid & (omega > 0) & np.isfinite(zeta), A_s, min_amplitude, step_s, dt, trim_s)
    return Backbone(time_s=tu[pick], amplitude=A_s[pick], frequency_hz=omega[pick] / (2.0 * math.pi),
                    zeta=zeta[pick], side=np.zeros(pick.size, dtype=np.int8), segment=stretch[pick] - 1,
                    method="hilbert", offset=off, noise_std=ext.noise)


def _mean_period(ext: _Extrema) -> float:
    """The mean period: twice the median spacing of neighbouring extrema within runs."""
    runs = [np.diff(ext.time[ext.run == r]) for r in np.unique(ext.run)]
    spacings = np.concatenate([s for s in runs if s.size]) if any(s.size for s in runs) else np.array([])
    if spacings.size == 0:
        raise DataError(None, "y", "a free decay with consecutive extrema", "no pair of neighbouring extrema")
    return 2.0 * float(np.median(spacings))


def _uniform_grid(t: np.ndarray, v: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The median spacing, a uniform grid of it and the signal on it (NaN where a sample is missing)."""
    dt = float(np.median(np.diff(t)))
    fin = np.isfinite(v)
    if np.allclose(np.diff(t), dt, rtol=1e-6, atol=0.0):
        tu, yu = t, v.copy()
    else:
        nu = int(math.floor((t[-1] - t[0]) / dt * (1 + 1e-12))) + 1
        tu = t[0] + dt * np.arange(nu)
        j = np.clip(np.searchsorted(t, tu), 1, t.size - 1)
        hole = ~(fin[j] & fin[j - 1]) | (t[j] - t[j - 1] > 1.5 * dt)
        yu = np.interp(tu, t[fin], v[fin])
        yu[hole] = np.nan
    return dt, tu, yu


def _gap_masks(
    tu: np.ndarray, yu: np.ndarray, dt: float, max_gap_s: float, motion_end_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The missing samples, the short interior gaps, their guard bands, and the long gaps with the end of motion."""
    missing = ~np.isfinite(yu)
    n_u = tu.size
    # short interior gaps: bridged by a cubic spline, invalid only near themselves;
    # long gaps and the end of motion: invalid within trim_s (end effects)
    short = np.zeros(n_u, dtype=bool)
    short_guard = np.zeros(n_u, dtype=bool)
    for a, b in _segments(missing):
        if a > 0 and b < n_u and (b - a) * dt <= max_gap_s * (1 + 1e-9):
            short[a:b] = True
            short_guard[max(0, 2 * a - b):min(n_u, 2 * b - a)] = True
    long_bad = (missing & ~short) | (tu > motion_end_s)
    if long_bad.all():
        raise DataError(None, "y", "valid samples during the motion", "none")
    return missing, short, short_guard, long_bad


def _bridged(tu: np.ndarray, x: np.ndarray, missing: np.ndarray, short: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sample numbers and the signal with short gaps filled by a cubic spline, the others linearly."""
    if short.any():
        ok_u = ~missing
        x[short] = CubicSpline(tu[ok_u], x[ok_u])(tu[short])
    samples = np.arange(x.size)           # the grid is uniform: interpolate by sample
    return samples, fill_gaps(samples, x)


def _picked(
    ok: np.ndarray, A_s: np.ndarray, min_amplitude: float | None, step_s: float, dt: float, trim_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The valid samples returned, every ``step_s``, and the number (from 1) of the valid stretch of each sample."""
    if min_amplitude is not None:
        ok &= A_s >= min_amplitude
    step_n = max(1, int(round(step_s / dt)))
    pick = np.flatnonzero(ok & (np.arange(ok.size) % step_n == 0))
    if pick.size < 2:
        raise DataError(None, "y", f"a decay longer than 2 trim_s = {2 * trim_s:.3g} s plus gaps",
                        f"{int(ok.sum())} valid samples after trimming")
    # number the valid stretches
    starts = np.concatenate([[True], ~ok[:-1]]) & ok
    return pick, np.cumsum(starts)


def _analytic_rates(
    tu: np.ndarray, samples: np.ndarray, x: np.ndarray, dt: float, smooth_s: float, trim_s: float,
    long_bad: np.ndarray, short_guard: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed amplitude, angular frequency and damping ratio from the analytic signal, and the samples invalid."""
    n_u = tu.size
    z = hilbert(x, next_fast_len(x.size))[:x.size]
    amp = np.abs(z)
    lnA = np.log(np.maximum(amp, np.finfo(float).tiny))
    phase = np.unwrap(np.angle(z))
    n_s = max(1, int(round(smooth_s / dt)))
    n_s += 1 - n_s % 2  # odd: centred
    guard = int(math.ceil(trim_s / dt))
    invalid = _dilate(long_bad, guard) | short_guard
    invalid[:guard] = True
    invalid[max(0, n_u - guard):] = True
    lnA_s = _boxcar2(fill_gaps(samples, lnA, missing=long_bad), n_s)
    phase_s = _boxcar2(fill_gaps(samples, phase, missing=long_bad), n_s)
    omega = np.gradient(phase_s, tu)
    dlnA = np.gradient(lnA_s, tu)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        wdot_over_w = np.gradient(omega, tu) / omega
        h = -(dlnA + 0.5 * wdot_over_w)
        zeta = h / omega
        A_s = np.exp(lnA_s)
    return A_s, omega, zeta, invalid
