"""The accuracy report's inputs, checked, and the reference angle as an oscillation.

:func:`check_inputs` turns the arrays given to :func:`mhe.accuracy_report`
and :func:`mhe.plot_accuracy` into checked float arrays (time along axis 0)
or raises :class:`~pendulum_rig.errors.DataError`; :func:`dominant_period`,
:func:`find_extrema` and :func:`reference_rate` read the reference's period,
its discrete extrema (where paper Eq. 12 is evaluated) and its rate.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import find_peaks, savgol_filter

from pendulum_rig.errors import DataError

__all__ = ["ESTIMATE_KEYS", "as_vector", "check_inputs", "dominant_period", "find_extrema", "reference_rate"]

#: The keys an estimate dict may hold (``theta_rad`` is required).
ESTIMATE_KEYS = ("theta_rad", "theta_dot_rad_s", "theta_std_rad")

_NAN = float("nan")


# --------------------------------------------------------------------- inputs


def as_vector(x, name: str, n: int | None) -> np.ndarray:
    """`x` as a 1-D float array (of `n` samples unless `n` is None); DataError naming `name` otherwise."""
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise DataError(None, name, "an array of numbers", f"{type(x).__name__}") from None
    if v.ndim != 1:
        raise DataError(None, name, "a 1-D array (time along axis 0)", f"shape {v.shape}")
    if n is not None and v.size != n:
        raise DataError(None, name, f"{n} samples (one per time_s)", f"{v.size}")
    return v


def check_inputs(time_s: ArrayLike, reference_theta_rad: ArrayLike, estimates: Mapping[str, Mapping[str, Any]],
                 gap_mask: ArrayLike | None
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, dict[str, np.ndarray]], np.ndarray]:
    """The inputs of :func:`mhe.accuracy_report` checked: ``(t, ref, est, gap)`` as float arrays and a bool mask.

    ``est`` maps each method to its arrays (a ``None`` value left out);
    ``gap`` is all false without a `gap_mask`.

    Raises
    ------
    DataError
        Naming the argument: a wrong shape or length, non-finite or not
        increasing times, no finite reference sample, an estimate without
        ``theta_rad`` or with unknown keys, a negative std, a non-bool mask.
    """
    t = as_vector(time_s, "time_s", None)
    n = t.size
    if n < 3:
        raise DataError(None, "time_s", "at least 3 samples", f"{n}")
    if not np.isfinite(t).all():
        raise DataError(None, "time_s", "finite times", f"{int((~np.isfinite(t)).sum())} non-finite")
    if not (np.diff(t) > 0).all():
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise DataError(None, "time_s", "strictly increasing", f"sample {k + 1} at {t[k + 1]:g} s after {t[k]:g} s")
    ref = as_vector(reference_theta_rad, "reference_theta_rad", n)
    if not np.isfinite(ref).any():
        raise DataError(None, "reference_theta_rad", "at least one finite angle", "no finite sample")
    if not isinstance(estimates, Mapping) or not estimates:
        raise DataError(None, "estimates", "a non-empty dict: method name -> dict of arrays",
                        "empty" if isinstance(estimates, Mapping) else type(estimates).__name__)
    est = {}
    for name, d in estimates.items():
        if not isinstance(name, str) or not name:
            raise DataError(None, "estimates", "method names that are non-empty strings", repr(name))
        if not isinstance(d, Mapping):
            raise DataError(None, f"estimates[{name!r}]", f"a dict with keys {', '.join(ESTIMATE_KEYS)}",
                            type(d).__name__)
        unknown = [k for k in d if k not in ESTIMATE_KEYS]
        if unknown:
            raise DataError(None, f"estimates[{name!r}]", f"only the keys {', '.join(ESTIMATE_KEYS)}",
                            f"unknown key(s) {', '.join(map(repr, unknown))}")
        if "theta_rad" not in d:
            raise DataError(None, f"estimates[{name!r}]", "the key 'theta_rad'", f"keys {sorted(d)}")
        arrays = {k: as_vector(v, f"estimates[{name!r}][{k!r}]", n) for k, v in d.items() if v is not None}
        std = arrays.get("theta_std_rad")
        if std is not None and (std[np.isfinite(std)] < 0).any():
            raise DataError(None, f"estimates[{name!r}]['theta_std_rad']", "standard deviations >= 0",
                            "negative values")
        est[name] = arrays
    if gap_mask is None:
        gap = np.zeros(n, dtype=bool)
    else:
        g = np.asarray(gap_mask)
        if g.ndim != 1 or g.size != n:
            raise DataError(None, "gap_mask", f"a 1-D bool array of {n} samples", f"shape {g.shape}")
        if g.dtype != bool:
            if not np.isin(g, (0, 1)).all():
                raise DataError(None, "gap_mask", "bool values", f"dtype {g.dtype} with values other than 0/1")
            g = g.astype(bool)
        gap = g
    return t, ref, est, gap



# ------------------------------------------------------------------ signal


def dominant_period(time_s: np.ndarray, y: np.ndarray, *, hysteresis: float | None = None) -> float:
    """Dominant period of an oscillation from its crossings of its median (s).

    A crossing counts only once the signal has gone from below
    ``median - hysteresis`` to above ``median + hysteresis`` or back (a
    Schmitt trigger), so that noise near the crossing does not add crossings.
    The period is twice the median interval between successive crossings.

    Parameters
    ----------
    time_s : ndarray, shape (T,)
        Increasing times (s).
    y : ndarray, shape (T,)
        The signal; non-finite samples are skipped.
    hysteresis : float, optional
        Half-width of the dead band (units of `y`). Default: 1 % of the
        largest ``|y - median|``.

    Returns
    -------
    float
        The period (s), ``nan`` with fewer than three crossings.
    """
    ok = np.isfinite(y)
    t, v = time_s[ok], y[ok]
    if v.size < 3:
        return _NAN
    v = v - np.median(v)
    h = 0.01 * float(np.max(np.abs(v))) if hysteresis is None else float(hysteresis)
    if h <= 0:
        return _NAN
    state = 0
    crossings = []
    for ti, vi in zip(t.tolist(), v.tolist(), strict=True):
        s = 1 if vi > h else (-1 if vi < -h else 0)
        if s and s != state:
            if state:
                crossings.append(ti)
            state = s
    if len(crossings) < 3:
        return _NAN
    return 2.0 * float(np.median(np.diff(crossings)))


def find_extrema(time_s: np.ndarray, y: np.ndarray, *, min_abs: float,
                 period_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Discrete local extrema of a (noisy) oscillation: frames of the maxima and minima.

    ``scipy.signal.find_peaks`` on ``+y`` and ``-y`` with a minimum distance
    of half the dominant period (so noise cannot split one peak in two) and a
    prominence of at least `min_abs`. An extremum is then kept only if
    ``|y| >= min_abs`` (a relative error against a near-zero angle means
    nothing) and its frame and both neighbours are finite (an extremum next to
    a dropout of `y` may be an artefact of the dropout). No sub-sample
    refinement: the frames are samples of `y`.

    Parameters
    ----------
    time_s : ndarray, shape (T,)
        Increasing times (s).
    y : ndarray, shape (T,)
        The signal; non-finite samples are bridged linearly for the search.
    min_abs : float
        Smallest ``|y|`` and prominence of an extremum (units of `y`).
    period_s : float, optional
        Dominant period (s); default :func:`dominant_period`. Without one
        (``nan``) there is no minimum distance.

    Returns
    -------
    imax, imin : ndarray of int
        Frames of the maxima and of the minima, increasing.
    """
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return np.array([], dtype=int), np.array([], dtype=int)
    filled = y if ok.all() else np.interp(time_s, time_s[ok], y[ok])
    if period_s is None:
        period_s = dominant_period(time_s, y)
    dt = float(np.median(np.diff(time_s)))
    distance = max(1, int(0.5 * period_s / dt)) if np.isfinite(period_s) else 1
    prominence = min_abs if min_abs > 0 else None
    near_ok = ok & np.r_[True, ok[:-1]] & np.r_[ok[1:], True]
    out = []
    for sign in (1.0, -1.0):
        idx, _ = find_peaks(sign * filled, distance=distance, prominence=prominence)
        idx = idx[near_ok[idx] & (np.abs(filled[idx]) >= min_abs)]
        out.append(idx.astype(int))
    return out[0], out[1]


def reference_rate(t: np.ndarray, ref: np.ndarray, period_s: float) -> np.ndarray:
    """Rate of the reference: cubic Savitzky-Golay derivative over ~1/20 period (NaN near gaps)."""
    ok = np.isfinite(ref)
    filled = ref if ok.all() else np.interp(t, t[ok], ref[ok])
    dt = np.diff(t)
    h = float(np.median(dt))
    window_s = period_s / 20.0 if np.isfinite(period_s) else 0.05
    win = max(5, int(round(window_s / h)) | 1)
    uniform = np.max(np.abs(dt - h)) <= 1e-3 * h
    if uniform and win < t.size:
        rate = savgol_filter(filled, win, 3, deriv=1, delta=h, mode="interp")
        half = win // 2
    else:
        rate = np.gradient(filled, t)
        half = 1
    if not ok.all():  # interpolated samples, and those whose window reaches them, carry no rate
        bad = np.convolve(~ok, np.ones(2 * half + 1), mode="same") > 0
        rate = np.where(bad, np.nan, rate)
    return rate
