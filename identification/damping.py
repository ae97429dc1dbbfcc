"""Damping and softening fits that read the backbones (harmonic balance, MODEL.md).

The backbones are :class:`~identification.backbone.Backbone` results of
:func:`~identification.backbone.peak_backbone` or
:func:`~identification.backbone.hilbert_backbone`; each fit returns a frozen
result with a ``to_frame`` table:

=====================================  =================================================
:func:`fit_softening`                  ``omega(A) = omega_n (1 - A^2 / 16)`` (pendulum)
:func:`fit_log_decrement`              ``ln A_i = c - zeta omega t_i`` (the paper's log fit)
:func:`fit_quadratic_damping`          ``zeta(A) = zeta1 + (4 / (3 pi)) hat_delta2 A``
                                       (paper Eq. 11)
:func:`fit_coulomb_damping`            ``zeta(A) = zeta1 + 2 mu g / (pi omega_n^2 A)``
                                       (paper Eq. 13)
:func:`fit_coulomb_decay`              ``A_dot = -zeta1 omega_n A - 2 mu g / (pi omega_n)``
                                       (the "almost linear decay rate": ``4 mu g / omega_n^2``
                                       amplitude lost per cycle)
=====================================  =================================================

Every fit is linear least squares; its standard errors are the square roots of
the diagonal of ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance. Backbone
points are not independent (each is smoothed over neighbouring extrema or over
``smooth_s``), so the standard errors are a lower bound, not a confidence
interval.

numpy and pandas only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, cast

import numpy as np
from numpy.typing import ArrayLike
import pandas as pd

from pendulum_rig.errors import DataError

from ._signal import _check_positive
from .backbone import Backbone, _check_backbone

__all__ = [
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
]


# --- result types ---------------------------------------------------------------------
class _FitTable:
    """Shared ``to_frame`` of the fit results: one row per estimated quantity."""

    _rows: tuple[tuple[str, str, str], ...] = ()  # (attribute, standard-error attribute or "", unit)
    n_points: int  # fields of every fit
    rms: float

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

    def omega(self, amplitude: ArrayLike) -> np.ndarray:
        """The fitted backbone ``omega_n (1 - A^2 / 16)``, rad/s."""
        a = np.asarray(amplitude, dtype=float)
        return cast(np.ndarray, self.omega_n * (1.0 - a**2 / 16.0))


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

    def zeta(self, amplitude: ArrayLike) -> np.ndarray:
        """The fitted damping backbone at ``amplitude`` (rad)."""
        a = np.asarray(amplitude, dtype=float)
        return cast(np.ndarray, self.zeta1 + 4.0 / (3.0 * math.pi) * self.hat_delta2 * a)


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

    def zeta(self, amplitude: ArrayLike) -> np.ndarray:
        """The fitted damping backbone at ``amplitude`` (m)."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore"):
            return cast(np.ndarray, self.zeta1 + 2.0 * self.mu * self.g / (math.pi * self.omega_n**2 * a))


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

    def zeta(self, amplitude: ArrayLike) -> np.ndarray:
        """The equivalent damping backbone ``zeta1 + 2 mu g / (pi omega_n^2 A)``."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore"):
            return cast(np.ndarray, self.zeta1 + 2.0 * self.mu * self.g / (math.pi * self.omega_n**2 * a))


# --- fits -----------------------------------------------------------------------------
def _select(bb: Backbone, need: Sequence[str], amplitude_range: tuple[float, float] | None, n_min: int) -> np.ndarray:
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


def fit_softening(backbone: Backbone, *, amplitude_range: tuple[float, float] | None = None) -> SofteningFit:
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


def fit_log_decrement(backbone: Backbone, *, omega: float | None = None,
                      amplitude_range: tuple[float, float] | None = None) -> LogDecrementFit:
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


def fit_quadratic_damping(backbone: Backbone, omega_n: float, *,
                          amplitude_range: tuple[float, float] | None = None) -> QuadraticDampingFit:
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


def fit_coulomb_damping(backbone: Backbone, omega_n: float, *, g: float = 9.81,
                        amplitude_range: tuple[float, float] | None = None) -> CoulombDampingFit:
    """Linear damping and Coulomb friction from the damping backbone of the slider.

    Least squares of the hyperbola ``zeta_i = zeta1 + 2 mu g / (pi omega_n^2 A_i)``
    (harmonic balance of paper Eq. 13, MODEL.md); linear in ``(zeta1, mu)``.

    Parameters
    ----------
    backbone : Backbone
        With ``amplitude`` the displacement amplitude, m.
    omega_n : float
        Natural frequency, rad/s.
    g : float, default 9.81, keyword-only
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


def fit_coulomb_decay(backbone: Backbone, omega_n: float, *, g: float = 9.81, zeta1: float = 0.0,
                      amplitude_range: tuple[float, float] | None = None) -> CoulombDecayFit:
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
    g : float, default 9.81, keyword-only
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
