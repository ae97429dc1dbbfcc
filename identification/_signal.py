"""Signal helpers private to identification: the checks and the numerics that several modules share.

* :func:`_check_positive`: a finite positive (or non-negative) option value, else a
  :class:`~pendulum_rig.errors.DataError` naming it (the backbones and the damping fits);
* :func:`_segments`: the runs of valid samples of a mask;
* :func:`_noise_std`: the measurement noise from sixth differences (MAD);
* :func:`_local_poly`: value and slope of local least-squares polynomials (Savitzky-Golay on
  irregular times);
* :func:`_boxcar2`, :func:`_dilate`: moving averages of a signal and of a mask;
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import uniform_filter1d

from pendulum_rig.errors import DataError


def _check_positive(name: str, value, *, allow_none: bool = False, allow_zero: bool = False):
    if value is None and allow_none:
        return None
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    ok = ok and math.isfinite(float(value)) and (float(value) > 0 or (allow_zero and float(value) == 0))
    if not ok:
        what = "a non-negative" if allow_zero else "a positive"
        raise DataError(None, name, f"{what} finite number{' or None' if allow_none else ''}", repr(value))
    return float(value)


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges of the runs of True in ``valid``."""
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    d = np.diff(v)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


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


def _boxcar2(x: np.ndarray, n: int) -> np.ndarray:
    """Moving average of ``n`` samples applied twice (zero phase, a triangle of 2n - 1)."""
    if n <= 1:
        return x.copy()
    return uniform_filter1d(uniform_filter1d(x, n, mode="nearest"), n, mode="nearest")


def _dilate(mask: np.ndarray, n: int) -> np.ndarray:
    if n <= 0 or not mask.any():
        return mask.copy()
    return uniform_filter1d(mask.astype(float), 2 * n + 1, mode="constant", cval=0.0) > 1e-9
