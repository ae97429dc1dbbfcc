"""Backbone curves of a free decay (paper Eqs. 1-2, Feldman's FREEVIB).

A free decay ``y(t)`` of a weakly damped oscillator is read as a slowly
varying amplitude ``A(t)`` and frequency ``omega(t)``. Plotted against each
other they give the *frequency backbone* ``omega(A)``; the instantaneous
damping ratio against ``A`` gives the *damping backbone* ``zeta(A)``. The
shapes of the two curves identify the stiffness and damping laws (MODEL.md,
"Backbone curves" and "Equivalent linear damping, by harmonic balance").

Two estimators, one result type (:class:`Backbone`):

:func:`peak_backbone`
    The paper's method. Extrema with sub-sample refinement, their amplitudes
    ``A_i = |y_i - offset|``, the instantaneous periods between consecutive
    same-side extrema, the frequency at each extremum by paper Eq. (1) (the
    "three-period mean", :func:`three_period_frequency`) and the damping by
    Feldman's formula (below).
:func:`hilbert_backbone`
    Feldman's FREEVIB: the analytic signal ``z = y + i H[y]`` gives ``A = |z|``
    and ``omega = d arg(z) / dt`` continuously.

Damping (the paper's printed Eq. 2 is garbled; Feldman's form, MODEL.md)::

    h = -(A_dot / A + omega_dot / (2 omega)),   zeta = h / omega,   omega = 2 pi F

For ``x'' + 2 h x' + omega_0^2 x = 0`` this gives ``h`` exactly; the
``omega_dot`` term removes the part of the amplitude change that comes from a
changing frequency (a softening pendulum speeds up as it decays).

Fits that read the backbones (harmonic balance, MODEL.md):

=====================================  =================================================
:func:`fit_softening`                  ``omega(A) = omega_n (1 - A^2 / 16)`` (pendulum)
:func:`fit_log_decrement`              ``ln A_i = c - zeta omega t_i`` (the paper's log fit)
:func:`fit_quadratic_damping`          ``zeta(A) = zeta1 + (4 / (3 pi)) hat_delta2 A``
:func:`fit_coulomb_damping`            ``zeta(A) = zeta1 + 2 mu g / (pi omega_n^2 A)``
:func:`fit_coulomb_decay`              ``A_dot = -zeta1 omega_n A - 2 mu g / (pi omega_n)``
                                       (the "almost linear decay rate": ``4 mu g / omega_n^2``
                                       amplitude lost per cycle)
=====================================  =================================================

Every fit is linear least squares; its standard errors are the square roots of
the diagonal of ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance. Backbone
points are not independent (each is smoothed over neighbouring extrema or over
``smooth_s``), so the standard errors are a lower bound, not a confidence
interval.

:func:`plot_backbone` draws the two backbones with fitted curves overlaid,
like the paper's Figs. 2b-c and 3b-c.

numpy, scipy, pandas and matplotlib only.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from scipy.fft import next_fast_len
from scipy.interpolate import CubicSpline
from scipy.ndimage import uniform_filter1d
from scipy.signal import find_peaks, hilbert

from pendulum_rig.atomic import save_png
from pendulum_rig.errors import DataError

__all__ = [
    "Backbone",
    "peak_backbone",
    "hilbert_backbone",
    "three_period_frequency",
    "SofteningFit",
    "LogDecrementFit",
    "QuadraticDampingFit",
    "CoulombDampingFit",
    "CoulombDecayFit",
    "fit_softening",
    "fit_log_decrement",
    "fit_quadratic_damping",
    "fit_coulomb_damping",
    "fit_coulomb_decay",
    "plot_backbone",
    "decay_extrema",
]

# The smallest number of extrema a backbone needs: Eq. (1) at extremum i uses
# extrema i-2 .. i+2, so five give one frequency.
_MIN_EXTREMA = 5
# Extremum detection: a peak must stand out of the noise by this many noise
# standard deviations (prominence). A true extremum of a decay has prominence
# ~2 A; noise wiggles on the flank of a peak have a few sigma.
_PROMINENCE_SIGMAS = 10.0
# A same-side spacing this far from its neighbours' median breaks period pairing
# (an extremum lost in a gap or below the detection threshold).
_SPACING_BREAK = (0.6, 1.6)


# --- result types -----------------------------------------------------------------------
def _frozen_array(a, dtype=float) -> np.ndarray:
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
        return 2.0 * math.pi * self.frequency_hz

    @property
    def valid(self) -> np.ndarray:
        """Points where amplitude, frequency and zeta are all finite, bool (n,)."""
        return np.isfinite(self.amplitude) & np.isfinite(self.frequency_hz) & np.isfinite(self.zeta)

    def subset(self, mask) -> "Backbone":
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


class _FitTable:
    """Shared ``to_frame`` of the fit results: one row per estimated quantity."""

    _rows: tuple[tuple[str, str, str], ...] = ()  # (attribute, standard-error attribute or "", unit)

    def to_frame(self) -> pd.DataFrame:
        """Estimates as a table.

        Index: quantity; columns ``estimate``, ``std_error`` (NaN where not
        estimated), ``unit``; ``n_points`` and ``rms`` in ``attrs``.
        """
        rows = []
        for name, se_name, unit in self._rows:
            se = getattr(self, se_name) if se_name else float("nan")
            rows.append({"quantity": name, "estimate": float(getattr(self, name)), "std_error": float(se),
                         "unit": unit})
        frame = pd.DataFrame(rows).set_index("quantity")
        frame.attrs.update(kind=type(self).__name__, n_points=int(self.n_points), rms=float(self.rms))
        return frame


@dataclass(frozen=True)
class SofteningFit(_FitTable):
    """The frequency backbone of a pendulum extrapolated to zero amplitude.

    Attributes
    ----------
    omega_n : float
        Natural frequency from ``omega = omega_n (1 - A^2 / 16)``, rad/s.
    omega_n_se : float
        Its standard error, rad/s.
    omega_n_free, omega_n_free_se : float
        Intercept of the free fit ``omega = omega_n_free (1 - c A^2)``, rad/s
        (NaN with fewer than three points).
    curvature, curvature_se : float
        ``c`` of the free fit, 1/rad^2; a pendulum has ``1/16 = 0.0625``.
    n_points : int
        Points used.
    rms : float
        Residual RMS of the fixed-curvature fit, rad/s.
    """

    omega_n: float
    omega_n_se: float
    omega_n_free: float
    omega_n_free_se: float
    curvature: float
    curvature_se: float
    n_points: int
    rms: float

    _rows = (("omega_n", "omega_n_se", "rad/s"), ("omega_n_free", "omega_n_free_se", "rad/s"),
             ("curvature", "curvature_se", "1/rad^2"))

    @property
    def frequency_hz(self) -> float:
        """``omega_n / (2 pi)``, Hz."""
        return self.omega_n / (2.0 * math.pi)

    def omega(self, amplitude) -> np.ndarray:
        """The fitted backbone ``omega_n (1 - A^2 / 16)``, rad/s."""
        a = np.asarray(amplitude, dtype=float)
        return self.omega_n * (1.0 - a**2 / 16.0)


@dataclass(frozen=True)
class LogDecrementFit(_FitTable):
    """Linear fit of ``ln A_i`` against time (the paper's logarithmic fit).

    Attributes
    ----------
    zeta, zeta_se : float
        Damping ratio ``rate / omega`` and its standard error, 1.
    rate_per_s, rate_se : float
        Exponential decay rate ``-d ln A / dt`` and its standard error, 1/s.
    omega_rad_s : float
        Frequency used to turn the rate into ``zeta``, rad/s.
    n_points : int
        Amplitudes used.
    rms : float
        Residual RMS of ``ln A``, 1.
    """

    zeta: float
    zeta_se: float
    rate_per_s: float
    rate_se: float
    omega_rad_s: float
    n_points: int
    rms: float

    _rows = (("zeta", "zeta_se", "1"), ("rate_per_s", "rate_se", "1/s"), ("omega_rad_s", "", "rad/s"))


@dataclass(frozen=True)
class QuadraticDampingFit(_FitTable):
    """Linear plus quadratic (air) drag from the damping backbone.

    ``zeta(A) = zeta1 + (4 / (3 pi)) hat_delta2 A`` (harmonic balance of
    ``hat_delta1 theta_dot + hat_delta2 |theta_dot| theta_dot``).

    Attributes
    ----------
    zeta1, zeta1_se : float
        Linear damping ratio and its standard error, 1.
    hat_delta2, hat_delta2_se : float
        Quadratic drag coefficient of paper Eq. (11) (``d / It``, equal to the
        nondimensional ``delta2``) and its standard error, 1/rad.
    omega_n : float
        Natural frequency used for ``hat_delta1``, rad/s.
    n_points : int
    rms : float
        Residual RMS of ``zeta``, 1.
    """

    zeta1: float
    zeta1_se: float
    hat_delta2: float
    hat_delta2_se: float
    omega_n: float
    n_points: int
    rms: float

    _rows = (("zeta1", "zeta1_se", "1"), ("hat_delta2", "hat_delta2_se", "1/rad"),
             ("hat_delta1", "hat_delta1_se", "1/s"), ("delta1", "delta1_se", "1"), ("omega_n", "", "rad/s"))

    @property
    def hat_delta1(self) -> float:
        """``2 zeta1 omega_n``, 1/s (paper Eq. 11)."""
        return 2.0 * self.zeta1 * self.omega_n

    @property
    def hat_delta1_se(self) -> float:
        return 2.0 * self.zeta1_se * self.omega_n

    @property
    def delta1(self) -> float:
        """Nondimensional ``delta1 = 2 zeta1``."""
        return 2.0 * self.zeta1

    @property
    def delta1_se(self) -> float:
        return 2.0 * self.zeta1_se

    def zeta(self, amplitude) -> np.ndarray:
        """The fitted damping backbone at ``amplitude`` (rad)."""
        a = np.asarray(amplitude, dtype=float)
        return self.zeta1 + 4.0 / (3.0 * math.pi) * self.hat_delta2 * a


@dataclass(frozen=True)
class CoulombDampingFit(_FitTable):
    """Linear damping plus Coulomb friction from the damping backbone.

    ``zeta(A) = zeta1 + 2 mu g / (pi omega_n^2 A)`` (harmonic balance of
    ``2 zeta1 omega_n x_dot + mu g sgn(x_dot)``, paper Eq. 13).

    Attributes
    ----------
    zeta1, zeta1_se : float
        Linear damping ratio and its standard error, 1.
    mu, mu_se : float
        Coulomb coefficient and its standard error, 1.
    omega_n, g : float
        Natural frequency (rad/s) and gravity (m/s^2) used.
    n_points : int
    rms : float
        Residual RMS of ``zeta``, 1.
    """

    zeta1: float
    zeta1_se: float
    mu: float
    mu_se: float
    omega_n: float
    g: float
    n_points: int
    rms: float

    _rows = (("zeta1", "zeta1_se", "1"), ("mu", "mu_se", "1"), ("omega_n", "", "rad/s"), ("g", "", "m/s^2"))

    def zeta(self, amplitude) -> np.ndarray:
        """The fitted damping backbone at ``amplitude`` (m)."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore"):
            return self.zeta1 + 2.0 * self.mu * self.g / (math.pi * self.omega_n**2 * a)


@dataclass(frozen=True)
class CoulombDecayFit(_FitTable):
    """Coulomb friction from the (almost) linear decay of the amplitudes.

    The harmonic-balance envelope ``A_dot = -a A - B`` with ``a = zeta1
    omega_n`` (given, 0 for pure Coulomb) and ``B = 2 mu g / (pi omega_n)``,
    solved exactly: ``A(t) = A0 exp(-a t) - (B / a) (1 - exp(-a t))`` (``A0 -
    B t`` for ``a = 0``); one ``A0`` per side.

    Attributes
    ----------
    mu, mu_se : float
        Coulomb coefficient and its standard error, 1.
    rate_m_s, rate_se : float
        ``B``, the Coulomb part of the amplitude decay rate, and its standard
        error, m/s.
    zeta1 : float
        The linear damping ratio assumed, 1.
    omega_n, g : float
        Natural frequency (rad/s) and gravity (m/s^2) used.
    n_points : int
    rms : float
        Residual RMS of the amplitudes, m.
    """

    mu: float
    mu_se: float
    rate_m_s: float
    rate_se: float
    zeta1: float
    omega_n: float
    g: float
    n_points: int
    rms: float

    _rows = (("mu", "mu_se", "1"), ("rate_m_s", "rate_se", "m/s"), ("drop_per_cycle_m", "", "m"),
             ("zeta1", "", "1"), ("omega_n", "", "rad/s"), ("g", "", "m/s^2"))

    @property
    def drop_per_cycle_m(self) -> float:
        """Amplitude lost per cycle to friction, ``4 mu g / omega_n^2``, m."""
        return 4.0 * self.mu * self.g / self.omega_n**2

    def zeta(self, amplitude) -> np.ndarray:
        """The equivalent damping backbone ``zeta1 + 2 mu g / (pi omega_n^2 A)``."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore"):
            return self.zeta1 + 2.0 * self.mu * self.g / (math.pi * self.omega_n**2 * a)


# --- input checks -----------------------------------------------------------------------
def _check_series(time_s, y, *, min_samples: int = 2 * _MIN_EXTREMA + 1) -> tuple[np.ndarray, np.ndarray]:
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


def _check_positive(name: str, value, *, allow_none: bool = False, allow_zero: bool = False):
    if value is None and allow_none:
        return None
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    ok = ok and math.isfinite(float(value)) and (float(value) > 0 or (allow_zero and float(value) == 0))
    if not ok:
        what = "a non-negative" if allow_zero else "a positive"
        raise DataError(None, name, f"{what} finite number{' or None' if allow_none else ''}", repr(value))
    return float(value)


def _check_offset(offset):
    if offset is None or (isinstance(offset, str) and offset in ("extrema", "tail")):
        return "extrema" if offset is None else offset
    if isinstance(offset, (int, float, np.integer, np.floating)) and not isinstance(offset, bool) \
            and math.isfinite(float(offset)):
        return float(offset)
    raise DataError(None, "offset", "None, 'extrema', 'tail' or a finite rest value", repr(offset))


def _check_trim(trim) -> tuple[int, int]:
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


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges of the runs of True in ``valid``."""
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    d = np.diff(v)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), stops.tolist()))


def _noise_std(y: np.ndarray, segs) -> float:
    """Robust noise standard deviation from sixth differences (MAD).

    The sixth difference of white noise has variance ``C(12, 6) sigma^2 = 924
    sigma^2``; a smooth signal sampled finely contributes ``(omega dt)^6 A``,
    nothing. With coarse sampling the signal leaks in and the estimate is an
    upper bound.
    """
    parts = [np.diff(y[a:b], 6) for a, b in segs if b - a > 6]
    if not parts:
        return 0.0
    d6 = np.concatenate(parts)
    return float(np.median(np.abs(d6)) / 0.6744897501960817 / math.sqrt(924.0))


# --- extrema ------------------------------------------------------------------------------
@dataclass
class _Extrema:
    """Refined extrema in time order (internal)."""

    time: np.ndarray       # s
    value: np.ndarray      # units of y (offset not removed)
    side: np.ndarray       # +1 / -1
    run: np.ndarray        # run id: periods pair only within a run
    noise: float
    dt: float              # median sample spacing, s
    max_gap_s: float = 0.0  # NaN gaps up to this were bridged for detection


def _alternate(idx: np.ndarray, side: np.ndarray, yv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge maxima and minima so that they alternate.

    Of two consecutive same-side extrema the more extreme is kept; an
    extremum of the other side is missing between them, so the run is broken
    on both sides of the kept one. Returns (indices, sides, break-before flags).
    """
    order = np.argsort(idx, kind="stable")
    idx, side = idx[order], side[order]
    keep_i: list[int] = []
    keep_s: list[int] = []
    brk: list[bool] = []
    pending = False
    for i, s in zip(idx.tolist(), side.tolist()):
        if keep_s and keep_s[-1] == s:
            if s * yv[i] > s * yv[keep_i[-1]]:
                keep_i[-1] = i
            brk[-1] = True
            pending = True
            continue
        keep_i.append(i)
        keep_s.append(s)
        brk.append(pending)
        pending = False
    return np.asarray(keep_i, dtype=int), np.asarray(keep_s, dtype=int), np.asarray(brk, dtype=bool)


def _refine(t: np.ndarray, y: np.ndarray, a: int, b: int, c: int, s: int, hw: int) -> tuple[float, float] | None:
    """Least-squares parabola through samples ``c-hw .. c+hw`` (inside ``[a, b)``), re-centred.

    With ``hw = 1`` this is the parabola through the three samples around the
    extremum. The three samples around the extremum must be finite; in a wider
    window NaN samples are skipped as long as three quarters of it are
    finite. The window is moved onto the vertex and the fit repeated (up to
    three times). Returns (time, value) of the vertex, or None when the window
    leaves the segment, touches a NaN next to the extremum, or the parabola is
    not an extremum of side ``s``.
    """
    for attempt in range(4):
        lo, hi = c - hw, c + hw + 1
        if lo < a or hi > b or not np.all(np.isfinite(y[c - 1:c + 2])):
            return None
        yy = y[lo:hi]
        fin = np.isfinite(yy)
        if fin.sum() < max(3, 0.75 * (2 * hw + 1)):
            return None
        tau = t[lo:hi][fin] - t[c]
        scale = float(np.max(np.abs(tau)))
        x = tau / scale
        V = np.column_stack([np.ones_like(x), x, x * x])
        (p0, p1, p2), *_ = np.linalg.lstsq(V, yy[fin], rcond=None)
        if not s * p2 < 0:
            return None
        xv = -p1 / (2.0 * p2)
        if abs(xv) > 1.0 and hw == 1:
            return None  # a 3-point vertex outside its samples: not a clean extremum
        tv = t[c] + xv * scale
        c_new = int(np.argmin(np.abs(t[a:b] - tv))) + a
        if c_new == c or attempt == 3:
            if abs(xv) > 1.0:
                return None
            return float(tv), float(p0 - p1 * p1 / (4.0 * p2))
        c = c_new  # move the window onto the vertex and fit again
    return None


def _bridge(t: np.ndarray, finite: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Samples usable for detection: finite ones and those in interior NaN gaps of at most ``max_gap_s``.

    A gap's length is the time between the finite samples around it minus
    one sample spacing (one missing sample at spacing dt is a gap of dt).
    """
    usable = finite.copy()
    if max_gap_s <= 0 or finite.all():
        return usable
    dt = float(np.median(np.diff(t)))
    for a, b in _segments(~finite):
        if a == 0 or b == t.size:
            continue  # leading / trailing NaN: nothing to bridge
        if t[b] - t[a - 1] - dt <= max_gap_s * (1 + 1e-9):
            usable[a:b] = True
    return usable


def _detect(t: np.ndarray, y: np.ndarray, usable: np.ndarray, prominence, *, half_window, window_periods,
            dt: float):
    """Extrema of each usable segment, refined; lists of time, value, side and run id."""
    finite = np.isfinite(y)
    filled = y if finite.all() else np.where(finite, y, np.interp(t, t[finite], y[finite]))
    times, values, sides, runs = [], [], [], []
    run = 0
    for a, b in _segments(usable):
        if b - a < 3:
            continue
        ys = filled[a:b]
        imax, _ = find_peaks(ys, prominence=prominence)
        imin, _ = find_peaks(-ys, prominence=prominence)
        idx = np.concatenate([imax, imin]) + a
        sd = np.concatenate([np.ones(imax.size, int), -np.ones(imin.size, int)])
        if idx.size == 0:
            continue
        idx, sd, brk = _alternate(idx, sd, filled)
        half = np.diff(t[idx])
        run += 1
        for k, (c, s) in enumerate(zip(idx.tolist(), sd.tolist())):
            if brk[k]:
                run += 1
            if half_window is not None:
                hw = half_window
            else:
                near = half[max(0, k - 1):k + 1]
                period = 2.0 * float(np.median(near)) if near.size else 0.0
                hw = max(1, int(round(window_periods * period / dt)))
                hw = min(hw, max(1, int(0.2 * period / dt)))  # keep the window on the cap of the peak
            r = _refine(t, y, a, b, c, s, hw)
            if r is None:
                run += 1  # a lost extremum breaks period pairing
                continue
            times.append(r[0])
            values.append(r[1])
            sides.append(s)
            runs.append(run)
        run += 1
    return times, values, sides, runs


def _find_extrema(t: np.ndarray, y: np.ndarray, *, min_amplitude: float | None, half_window: int | None,
                  window_periods: float, max_gap_s: float | None) -> _Extrema:
    finite = np.isfinite(y)
    noise = _noise_std(y, _segments(finite))
    dt = float(np.median(np.diff(t)))
    yok = y[finite]
    spread = float(np.max(yok) - np.min(yok)) if yok.size else 0.0
    prominence = max(_PROMINENCE_SIGMAS * noise, 1e-9 * spread, 0.0 if min_amplitude is None else min_amplitude)
    prominence = prominence if prominence > 0 else None
    opts = dict(half_window=half_window, window_periods=window_periods, dt=dt)
    if max_gap_s is None:
        if finite.all():
            max_gap_s = 0.0
        else:
            # first pass without bridging, for the period that sets the default
            tt, *_, rr = _detect(t, y, finite, prominence, **opts)
            sp = np.diff(np.asarray(tt))[np.diff(np.asarray(rr)) == 0] if len(tt) > 1 else np.array([])
            max_gap_s = 0.1 * 2.0 * float(np.median(sp)) if sp.size else 0.0
    usable = _bridge(t, finite, max_gap_s)
    times, values, sides, runs = _detect(t, y, usable, prominence, **opts)
    ext = _Extrema(np.asarray(times, dtype=float), np.asarray(values, dtype=float), np.asarray(sides, dtype=int),
                   np.asarray(runs, dtype=int), noise, dt)
    ext.max_gap_s = max_gap_s
    _split_runs_on_spacing(ext)
    return ext


def decay_extrema(time_s, y, *, with_release: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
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


def _split_runs_on_spacing(ext: _Extrema) -> None:
    """Start a new run where a half-period spacing is far from its neighbours' (an extremum was lost)."""
    n = ext.time.size
    if n < 3:
        return
    run = ext.run
    new = run.copy()
    shift = 0
    for k in range(1, n):
        if run[k] != run[k - 1]:
            new[k] = run[k] + shift
            continue
        same = np.flatnonzero(run == run[k])
        sp = np.diff(ext.time[same])
        j = int(np.searchsorted(same, k)) - 1  # spacing index between k-1 and k
        lo, hi = max(0, j - 3), min(sp.size, j + 4)
        neigh = np.delete(sp[lo:hi], j - lo)
        ref = float(np.median(neigh)) if neigh.size else float(sp[j])
        if not (_SPACING_BREAK[0] * ref <= sp[j] <= _SPACING_BREAK[1] * ref) or ext.side[k] == ext.side[k - 1]:
            shift += 1
        new[k] = run[k] + shift
    ext.run = new


def _estimate_offset(ext: _Extrema, t: np.ndarray, y: np.ndarray, how, tail_fraction: float) -> float:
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


def three_period_frequency(times_s) -> np.ndarray:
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


def _local_poly(t: np.ndarray, v: np.ndarray, half: int, degree: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Value and first derivative of a local least-squares polynomial at each point.

    The window holds ``2 half + 1`` consecutive points centred on the point
    (shifted inwards at the ends, so it keeps its size); a degree-2 fit on a
    symmetric window has the derivative of a degree-1 fit (Savitzky-Golay on
    irregular times).
    """
    n = t.size
    val = np.full(n, np.nan)
    der = np.full(n, np.nan)
    if n < 2:
        return val, der
    w = min(2 * half + 1, n)
    deg = min(degree, w - 1)
    for i in range(n):
        lo = min(max(0, i - half), n - w)
        tau = t[lo:lo + w] - t[i]
        scale = float(np.max(np.abs(tau)))
        V = np.vander(tau / scale, deg + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(V, v[lo:lo + w], rcond=None)
        val[i] = coef[0]
        der[i] = coef[1] / scale
    return val, der


# --- the peak backbone --------------------------------------------------------------------
def peak_backbone(time_s, y, *, min_amplitude: float | None = None, trim=1, offset=None,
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
    min_amplitude = _check_positive("min_amplitude", min_amplitude, allow_none=True, allow_zero=True)
    trim0, trim1 = _check_trim(trim)
    how = _check_offset(offset)
    if not (isinstance(smooth, (int, np.integer)) and not isinstance(smooth, bool) and smooth >= 1):
        raise DataError(None, "smooth", "a positive integer number of extrema", repr(smooth))
    if half_window is not None and not (isinstance(half_window, (int, np.integer))
                                        and not isinstance(half_window, bool) and half_window >= 1):
        raise DataError(None, "half_window", "a positive integer number of samples or None", repr(half_window))
    window_periods = _check_positive("window_periods", window_periods)
    tail_fraction = _check_positive("tail_fraction", tail_fraction)

    max_gap_s = _check_positive("max_gap_s", max_gap_s, allow_none=True, allow_zero=True)
    ext = _find_extrema(t, v, min_amplitude=min_amplitude, half_window=half_window, window_periods=window_periods,
                        max_gap_s=max_gap_s)
    off = _estimate_offset(ext, t, v, how, tail_fraction)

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
    return Backbone(time_s=tt, amplitude=aa, frequency_hz=F, zeta=zeta, side=ss, segment=rr,
                    method="peak", offset=off, noise_std=ext.noise)


# --- the Hilbert backbone -----------------------------------------------------------------
def _boxcar2(x: np.ndarray, n: int) -> np.ndarray:
    """Moving average of ``n`` samples applied twice (zero phase, a triangle of 2n - 1)."""
    if n <= 1:
        return x.copy()
    return uniform_filter1d(uniform_filter1d(x, n, mode="nearest"), n, mode="nearest")


def _fill(x: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Replace ``x[bad]`` by linear interpolation over the good samples."""
    if not bad.any():
        return x
    i = np.arange(x.size)
    out = x.copy()
    out[bad] = np.interp(i[bad], i[~bad], x[~bad])
    return out


def _dilate(mask: np.ndarray, n: int) -> np.ndarray:
    if n <= 0 or not mask.any():
        return mask.copy()
    return uniform_filter1d(mask.astype(float), 2 * n + 1, mode="constant", cval=0.0) > 1e-9


def hilbert_backbone(time_s, y, *, smooth_s: float | None = None, trim_s: float | None = None, offset=None,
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
    spacings = [np.diff(ext.time[ext.run == r]) for r in np.unique(ext.run)]
    spacings = np.concatenate([s for s in spacings if s.size]) if any(s.size for s in spacings) else np.array([])
    if spacings.size == 0:
        raise DataError(None, "y", "a free decay with consecutive extrema", "no pair of neighbouring extrema")
    period = 2.0 * float(np.median(spacings))
    smooth_s = period if smooth_s is None else smooth_s
    trim_s = 3.0 * period if trim_s is None else trim_s
    trim_s = max(trim_s, smooth_s)
    step_s = 0.5 * period if step_s is None else step_s
    max_gap_s = ext.max_gap_s if max_gap_s is None else max_gap_s

    # uniform grid, NaN where a sample is missing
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
    long_bad = (missing & ~short) | (tu > ext.time[-1] + 0.25 * period)
    if long_bad.all():
        raise DataError(None, "y", "valid samples during the motion", "none")
    x = yu - off
    if short.any():
        ok_u = ~missing
        x[short] = CubicSpline(tu[ok_u], x[ok_u])(tu[short])
    x = _fill(x, ~np.isfinite(x))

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
    lnA_s = _boxcar2(_fill(lnA, long_bad), n_s)
    phase_s = _boxcar2(_fill(phase, long_bad), n_s)
    omega = np.gradient(phase_s, tu)
    dlnA = np.gradient(lnA_s, tu)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        wdot_over_w = np.gradient(omega, tu) / omega
        h = -(dlnA + 0.5 * wdot_over_w)
        zeta = h / omega
        A_s = np.exp(lnA_s)
    ok = ~invalid & (omega > 0) & np.isfinite(zeta)
    if min_amplitude is not None:
        ok &= A_s >= min_amplitude
    step_n = max(1, int(round(step_s / dt)))
    pick = np.flatnonzero(ok & (np.arange(n_u) % step_n == 0))
    if pick.size < 2:
        raise DataError(None, "y", f"a decay longer than 2 trim_s = {2 * trim_s:.3g} s plus gaps",
                        f"{int(ok.sum())} valid samples after trimming")
    # number the valid stretches
    starts = np.concatenate([[True], ~ok[:-1]]) & ok
    stretch = np.cumsum(starts)
    return Backbone(time_s=tu[pick], amplitude=A_s[pick], frequency_hz=omega[pick] / (2.0 * math.pi),
                    zeta=zeta[pick], side=np.zeros(pick.size, dtype=np.int8), segment=stretch[pick] - 1,
                    method="hilbert", offset=off, noise_std=ext.noise)


# --- fits ------------------------------------------------------------------------------------
def _check_backbone(backbone) -> Backbone:
    if not isinstance(backbone, Backbone):
        raise DataError(None, "backbone", "a Backbone (peak_backbone or hilbert_backbone)",
                        type(backbone).__name__)
    return backbone


def _select(bb: Backbone, need: Sequence[str], amplitude_range, n_min: int) -> np.ndarray:
    mask = np.ones(len(bb), dtype=bool)
    for name in need:
        mask &= np.isfinite(getattr(bb, name))
    mask &= bb.amplitude > 0
    if amplitude_range is not None:
        try:
            lo, hi = (float(x) for x in amplitude_range)
        except (TypeError, ValueError):
            raise DataError(None, "amplitude_range", "a pair (low, high) of amplitudes", repr(amplitude_range)) \
                from None
        if not lo < hi:
            raise DataError(None, "amplitude_range", "low < high", repr(amplitude_range))
        mask &= (bb.amplitude >= lo) & (bb.amplitude <= hi)
    if int(mask.sum()) < n_min:
        raise DataError(None, "backbone", f"at least {n_min} points with finite {', '.join(need)}"
                        + ("" if amplitude_range is None else " in amplitude_range"), f"{int(mask.sum())}")
    return mask


def _lstsq(J: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Coefficients, standard errors (from ``s^2 (J^T J)^-1``), residual RMS and the covariance."""
    coef, *_ = np.linalg.lstsq(J, target, rcond=None)
    res = target - J @ coef
    n, p = J.shape
    rms = float(np.sqrt(np.mean(res**2)))
    if n > p:
        s2 = float(res @ res) / (n - p)
        cov = s2 * np.linalg.pinv(J.T @ J)
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    else:
        cov = np.full((p, p), np.nan)
        se = np.full(p, np.nan)
    return coef, se, rms, cov


def fit_softening(backbone: Backbone, *, amplitude_range=None) -> SofteningFit:
    """Natural frequency from a softening (pendulum) frequency backbone.

    Least squares of ``omega_i = omega_n (1 - A_i^2 / 16)`` for ``omega_n``:
    the backbone extrapolated to zero amplitude. For diagnosis, also the free
    fit ``omega_i = omega_n_free (1 - c A_i^2)`` (a pendulum has ``c = 1/16``).

    Parameters
    ----------
    backbone : Backbone
        With ``amplitude`` the angle amplitude, rad.
    amplitude_range : (float, float), optional
        Only points with amplitudes in this range, rad.

    Returns
    -------
    SofteningFit

    Notes
    -----
    The next term of the exact pendulum, ``+ 11 A^4 / 3072``, is 2e-4 at
    0.5 rad; ``omega`` is the damped frequency (``omega_n sqrt(1 - zeta^2)``).
    """
    bb = _check_backbone(backbone)
    m = _select(bb, ("amplitude", "frequency_hz"), amplitude_range, 2)
    A, w = bb.amplitude[m], bb.omega_rad_s[m]
    g = 1.0 - A**2 / 16.0
    coef, se, rms, _ = _lstsq(g[:, None], w)
    w_free = se_free = c = c_se = float("nan")
    if m.sum() >= 3 and np.ptp(A) > 0:
        cf, sef, _, cov = _lstsq(np.column_stack([np.ones_like(A), -(A**2)]), w)
        a, b = cf
        w_free, se_free = float(a), float(sef[0])
        c = float(b / a)
        grad = np.array([-b / a**2, 1.0 / a])  # dc/da, dc/db
        c_se = float(np.sqrt(max(grad @ cov @ grad, 0.0))) if np.all(np.isfinite(cov)) else float("nan")
    return SofteningFit(omega_n=float(coef[0]), omega_n_se=float(se[0]), omega_n_free=w_free,
                        omega_n_free_se=se_free, curvature=c, curvature_se=c_se, n_points=int(m.sum()), rms=rms)


def fit_log_decrement(backbone: Backbone, *, omega: float | None = None, amplitude_range=None) -> LogDecrementFit:
    """Damping ratio from a linear fit of ``ln A_i`` against time.

    ``ln A_i = c_side - rate t_i`` with one intercept per side (maxima and
    minima; it absorbs a small offset error) and a common rate;
    ``zeta = rate / omega``. The paper's "logarithmic fitting of the maximum
    amplitude". Exact for linear damping; for amplitude-dependent damping it
    is an average over the record.

    Parameters
    ----------
    backbone : Backbone
        Peak or Hilbert backbone.
    omega : float, optional
        Angular frequency, rad/s. Default: the median of the backbone's
        ``omega`` over the points used.
    amplitude_range : (float, float), optional
        Only amplitudes in this range.

    Returns
    -------
    LogDecrementFit
    """
    bb = _check_backbone(backbone)
    m = _select(bb, ("amplitude",), amplitude_range, 3)
    if omega is None:
        w = bb.omega_rad_s[m]
        w = w[np.isfinite(w)]
        if w.size == 0:
            raise DataError(None, "backbone", "some finite frequencies (or pass omega)", "none")
        omega = float(np.median(w))
    omega = _check_positive("omega", omega)
    t = bb.time_s[m] - bb.time_s[m][0]
    sides = bb.side[m]
    cols = [(sides == s).astype(float) for s in np.unique(sides)]
    J = np.column_stack(cols + [-t])
    coef, se, rms, _ = _lstsq(J, np.log(bb.amplitude[m]))
    rate, rate_se = float(coef[-1]), float(se[-1])
    return LogDecrementFit(zeta=rate / omega, zeta_se=rate_se / omega, rate_per_s=rate, rate_se=rate_se,
                           omega_rad_s=omega, n_points=int(m.sum()), rms=rms)


def fit_quadratic_damping(backbone: Backbone, omega_n: float, *, amplitude_range=None) -> QuadraticDampingFit:
    """Linear and quadratic drag from the damping backbone of the locked pendulum.

    Least squares of the line ``zeta_i = zeta1 + (4 / (3 pi)) hat_delta2 A_i``
    (harmonic balance of paper Eq. 11, MODEL.md).

    Parameters
    ----------
    backbone : Backbone
        With ``amplitude`` the angle amplitude, rad.
    omega_n : float
        Natural frequency, rad/s (e.g. :func:`fit_softening`); gives
        ``hat_delta1 = 2 zeta1 omega_n``.
    amplitude_range : (float, float), optional

    Returns
    -------
    QuadraticDampingFit
    """
    bb = _check_backbone(backbone)
    omega_n = _check_positive("omega_n", omega_n)
    m = _select(bb, ("amplitude", "zeta"), amplitude_range, 3)
    A = bb.amplitude[m]
    J = np.column_stack([np.ones_like(A), 4.0 / (3.0 * math.pi) * A])
    coef, se, rms, _ = _lstsq(J, bb.zeta[m])
    return QuadraticDampingFit(zeta1=float(coef[0]), zeta1_se=float(se[0]), hat_delta2=float(coef[1]),
                               hat_delta2_se=float(se[1]), omega_n=omega_n, n_points=int(m.sum()), rms=rms)


def fit_coulomb_damping(backbone: Backbone, omega_n: float, g: float = 9.81, *,
                        amplitude_range=None) -> CoulombDampingFit:
    """Linear damping and Coulomb friction from the damping backbone of the slider.

    Least squares of the hyperbola ``zeta_i = zeta1 + 2 mu g / (pi omega_n^2 A_i)``
    (harmonic balance of paper Eq. 13, MODEL.md); linear in ``(zeta1, mu)``.

    Parameters
    ----------
    backbone : Backbone
        With ``amplitude`` the displacement amplitude, m.
    omega_n : float
        Natural frequency, rad/s.
    g : float, default 9.81
        Gravity, m/s^2.
    amplitude_range : (float, float), optional
        Only amplitudes in this range, m.

    Returns
    -------
    CoulombDampingFit
    """
    bb = _check_backbone(backbone)
    omega_n = _check_positive("omega_n", omega_n)
    g = _check_positive("g", g)
    m = _select(bb, ("amplitude", "zeta"), amplitude_range, 3)
    A = bb.amplitude[m]
    J = np.column_stack([np.ones_like(A), 2.0 * g / (math.pi * omega_n**2 * A)])
    coef, se, rms, _ = _lstsq(J, bb.zeta[m])
    return CoulombDampingFit(zeta1=float(coef[0]), zeta1_se=float(se[0]), mu=float(coef[1]), mu_se=float(se[1]),
                             omega_n=omega_n, g=g, n_points=int(m.sum()), rms=rms)


def fit_coulomb_decay(backbone: Backbone, omega_n: float, g: float = 9.81, *, zeta1: float = 0.0,
                      amplitude_range=None) -> CoulombDecayFit:
    """Coulomb friction from the amplitude decay itself (a cross-check).

    Pure Coulomb friction takes ``4 mu g / omega_n^2`` off the amplitude every
    cycle: the decay is linear in time with slope ``-B``, ``B = 2 mu g / (pi
    omega_n)``. With linear damping ``a = zeta1 omega_n`` the envelope obeys
    ``A_dot = -a A - B``, fitted in its exact solution ``A(t) = A0_side
    exp(-a t) - (B / a) (1 - exp(-a t))``; linear in ``(A0_max, A0_min, B)``.

    Parameters
    ----------
    backbone : Backbone
        With ``amplitude`` the displacement amplitude, m (a peak backbone:
        every extremum counts, frequencies and damping are not used).
    omega_n : float
        Natural frequency, rad/s.
    g : float, default 9.81
        Gravity, m/s^2.
    zeta1 : float, default 0
        Known linear damping ratio (e.g. from :func:`fit_coulomb_damping`);
        0 reads the slope as all friction, which over-estimates ``mu`` by
        about ``zeta1 omega_n mean(A) / B``.
    amplitude_range : (float, float), optional

    Returns
    -------
    CoulombDecayFit
    """
    bb = _check_backbone(backbone)
    omega_n = _check_positive("omega_n", omega_n)
    g = _check_positive("g", g)
    zeta1 = _check_positive("zeta1", zeta1, allow_zero=True)
    m = _select(bb, ("amplitude",), amplitude_range, 3)
    t = bb.time_s[m] - bb.time_s[m][0]
    a = zeta1 * omega_n
    if a > 0:
        decay = np.exp(-a * t)
        slope_col = -(1.0 - decay) / a
    else:
        decay = np.ones_like(t)
        slope_col = -t
    sides = bb.side[m]
    cols = [(sides == s) * decay for s in np.unique(sides)]
    coef, se, rms, _ = _lstsq(np.column_stack(cols + [slope_col]), bb.amplitude[m])
    B, B_se = float(coef[-1]), float(se[-1])
    k = math.pi * omega_n / (2.0 * g)
    return CoulombDecayFit(mu=B * k, mu_se=B_se * k, rate_m_s=B, rate_se=B_se, zeta1=zeta1, omega_n=omega_n,
                           g=g, n_points=int(m.sum()), rms=rms)


# --- plot ----------------------------------------------------------------------------------
def plot_backbone(backbone: Backbone, path, *, title: str | None = None, fits=(),
                  amplitude_label: str = "amplitude") -> Path:
    """Frequency and damping backbones as a PNG (paper Figs. 2b-c, 3b-c).

    Left: amplitude against frequency (Hz); right: amplitude against damping
    ratio. Maxima are drawn as up-triangles, minima as down-triangles,
    Hilbert samples as a line. Fitted curves are overlaid.

    Parameters
    ----------
    backbone : Backbone
    path : str or PathLike
        The PNG to write, atomically (:func:`pendulum_rig.atomic.save_png`).
    title : str, optional
    fits : fit result or sequence of them
        :class:`SofteningFit` (frequency panel), :class:`QuadraticDampingFit`,
        :class:`CoulombDampingFit`, :class:`CoulombDecayFit` (damping panel,
        as curves) and :class:`LogDecrementFit` (damping panel, a vertical line).
    amplitude_label : str, default "amplitude"
        Axis label, e.g. ``"amplitude (rad)"``.

    Returns
    -------
    Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    bb = _check_backbone(backbone)
    path = Path(path)
    if isinstance(fits, (SofteningFit, LogDecrementFit, QuadraticDampingFit, CoulombDampingFit, CoulombDecayFit)):
        fits = (fits,)
    fits = tuple(fits)
    for f in fits:
        if not isinstance(f, (SofteningFit, LogDecrementFit, QuadraticDampingFit, CoulombDampingFit,
                              CoulombDecayFit)):
            raise DataError(None, "fits", "fit results of this module", type(f).__name__)

    fig = Figure(figsize=(10.0, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax_f, ax_z = fig.subplots(1, 2, sharey=True)
    ok = np.isfinite(bb.amplitude)
    if bb.method == "peak":
        for s, marker, label in ((1, "^", "maxima"), (-1, "v", "minima")):
            sel = ok & (bb.side == s)
            ax_f.plot(bb.frequency_hz[sel], bb.amplitude[sel], marker, ms=4, ls="none", label=label)
            ax_z.plot(bb.zeta[sel], bb.amplitude[sel], marker, ms=4, ls="none", label=label)
    else:
        ax_f.plot(bb.frequency_hz[ok], bb.amplitude[ok], ".", ms=3, label="Hilbert")
        ax_z.plot(bb.zeta[ok], bb.amplitude[ok], ".", ms=3, label="Hilbert")
    a_max = float(np.nanmax(bb.amplitude)) if ok.any() else 1.0
    a_min = float(np.nanmin(bb.amplitude[ok])) if ok.any() else 0.0
    grid = np.linspace(max(a_min * 0.9, 1e-12), a_max * 1.05, 200)
    for f in fits:
        if isinstance(f, SofteningFit):
            g0 = np.linspace(0.0, a_max * 1.05, 200)
            ax_f.plot(f.omega(g0) / (2 * math.pi), g0, "k-",
                      label=f"omega_n (1 - A^2/16): {f.frequency_hz:.4f} Hz")
            if math.isfinite(f.omega_n_free):
                ax_f.plot(f.omega_n_free * (1 - f.curvature * g0**2) / (2 * math.pi), g0, "k--", lw=0.8,
                          label=f"free: c = {f.curvature:.4f}")
        elif isinstance(f, QuadraticDampingFit):
            ax_z.plot(f.zeta(grid), grid, "k-",
                      label=f"zeta1 = {f.zeta1:.4g}, hat_delta2 = {f.hat_delta2:.4g}")
        elif isinstance(f, CoulombDampingFit):
            ax_z.plot(f.zeta(grid), grid, "k-", label=f"zeta1 = {f.zeta1:.3g}, mu = {f.mu:.4g}")
        elif isinstance(f, CoulombDecayFit):
            ax_z.plot(f.zeta(grid), grid, "k:", label=f"linear decay: mu = {f.mu:.4g}")
        elif isinstance(f, LogDecrementFit):
            ax_z.axvline(f.zeta, color="0.4", ls="--", label=f"log fit: zeta = {f.zeta:.4g}")
    ax_f.set_xlabel("frequency (Hz)")
    ax_f.set_ylabel(amplitude_label)
    ax_f.set_title("frequency backbone")
    ax_z.set_xlabel("damping ratio zeta")
    ax_z.set_title("damping backbone")
    for ax in (ax_f, ax_z):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_png(fig, path)
    return path
