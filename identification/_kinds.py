"""Does each calibration trial move the way its kind says? Checks of the motion, not of the rig.

A manifest labels each trial ``locked``, ``slider`` or ``coupled``. A wrong
label fits the wrong model to the data, so it is refused; but a rig's own
dimensions (how far the slider marker sits from the rod or from the
pendulum marker's plane, how long the pendulum is) are parameters to fit,
never reasons to refuse. Every check here therefore compares a property of
the *motion* with the *marker noise measured in the same trial*:

``slider`` (the slider on a horizontal rod, paper Eq. 13)
    The marker moves along a straight line: the curvature of its path (the
    quadratic term of the off-line coordinates against the along-line one)
    is not significantly different from zero. A swinging marker traces an
    arc, whose curvature stands out of the noise by orders of magnitude.
``locked`` and ``coupled`` (swinging trials)
    The swinging marker (the pendulum marker, else the slider marker) moves,
    and on an arc, not a line.
``locked`` (slider clamped at ``r = L``, paper Eq. 11)
    The slider keeps its distance along the rod: that distance varies no
    more than the marker noise explains.
``coupled``
    The slider moves along the swinging rod: its distance along the rod
    varies significantly more than the noise explains.

The noise reference of the last two is the scatter of the coordinates that
are constant whatever the kind: the slider marker's and the pendulum
marker's distances from the swing plane (after removing any tilt of the
fitted plane). Through the angle, the pendulum marker's noise reaches the
slider's along-rod distance scaled by ``lateral offset / pendulum marker
radius``; that is included. The thresholds are asymmetric on purpose: a
legitimate trial must not be refused, so a label is refused only when the
data clearly contradict it.
"""

from __future__ import annotations

import math

import numpy as np

from pendulum_rig import DataError

__all__ = ["path_shape", "check_slider_trial", "check_swing_trial", "check_slider_on_rod"]

#: |t| of the path's curvature above which a path is an arc, below which a line. For white
#: noise |t| ~ N(0, 1); motion-capture smoothing (e.g. a 6 Hz Woltring filter at 100 Hz)
#: correlates the noise over a few samples, which inflates |t| by about 2-3. A swing of
#: 0.25 rad seen by a marker 100 mm from the pivot through 0.8 mm noise has |t| > 100.
CURVATURE_T = 12.0
#: A marker "moves" when the range of its path is this many times its noise. The range leaves out the
#: 1 % most extreme frames at either end, but never more than :data:`_TAIL_FRAMES`: a decay that ends
#: stuck (heavy friction) moves for a second of a 90 s trial, under the 1 % a percentile would leave
#: out. For noise alone that range is 4.65 sigma (1 %) and below 9.5 sigma up to ten million frames
#: (10 frames left out: 2 z(1 - 10 / n) sigma). Not a std (a stuck decay would read as no motion),
#: not a moving average (a 10 Hz slider at 50 Hz has 5 frames a period).
MOVES_SIGMAS = 10.0
_TAIL_FRAMES = 10
#: A clamped slider's along-rod variance may exceed the noise's by this factor before a locked
#: trial is refused (anisotropic camera noise can differ by ~2x in std between directions).
CLAMPED_VARIANCE_RATIO = 9.0
#: Significance (in standard errors of the variance ratio, ~2 / sqrt(n)) a coupled trial's
#: along-rod variance must exceed the noise's by.
MOVING_SIGMAS = 3.0


def path_shape(points) -> dict:
    """Shape of a marker path: travel, noise, curvature significance, direction.

    Parameters
    ----------
    points : array_like, shape (T, 3)
        Marker positions, mm (NaN rows ignored).

    Returns
    -------
    dict
        ``travel_mm`` (range along the principal direction, the extreme 1 % or 10 frames left out), ``noise_mm`` (RMS
        scatter off the path's best plane after a quadratic fit), ``curvature_t``
        (largest |t| of the quadratic term of the two off-line coordinates
        against the along-line one), ``direction`` (unit principal direction,
        shape (3,)), ``n`` (frames used).
    """
    P = np.asarray(points, dtype=float)
    P = P[np.all(np.isfinite(P), axis=1)]
    n = P.shape[0]
    if n < 10:
        return {"travel_mm": 0.0, "noise_mm": float("nan"), "curvature_t": 0.0, "direction": np.zeros(3), "n": n}
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    coords = (P - c) @ vt.T
    s = coords[:, 0]
    x = s / max(float(np.std(s)), 1e-12)
    X = np.column_stack([np.ones(n), x, x**2])
    XtX_inv = np.linalg.pinv(X.T @ X)
    ts, resid_rms = [], []
    for j in (1, 2):
        beta, *_ = np.linalg.lstsq(X, coords[:, j], rcond=None)
        r = coords[:, j] - X @ beta
        s2 = float(r @ r) / max(n - 3, 1)
        se = math.sqrt(max(s2 * XtX_inv[2, 2], 1e-300))
        ts.append(abs(beta[2]) / se)
        resid_rms.append(math.sqrt(s2))
    k = min(math.ceil(0.01 * n), _TAIL_FRAMES)
    ends = np.partition(s, (k - 1, n - k))
    travel = float(ends[n - k] - ends[k - 1])
    return {"travel_mm": travel, "noise_mm": resid_rms[1], "curvature_t": float(max(ts)),
            "direction": vt[0], "n": n}


def check_slider_trial(file, marker: str, points) -> dict:
    """A ``slider`` trial: the marker moves, along a straight line. Returns :func:`path_shape`.

    Raises
    ------
    DataError
        When the marker does not move (nothing can be fitted) or its path is curved (a swinging marker).
    """
    shape = path_shape(points)
    if not shape["travel_mm"] > MOVES_SIGMAS * shape["noise_mm"]:
        raise DataError(file, marker, "a slider moving on the horizontal rod (a slider trial)",
                        f"a marker that does not move: {shape['travel_mm']:.3g} mm of travel "
                        f"against {shape['noise_mm']:.3g} mm of noise; nothing can be fitted from this trial")
    if shape["curvature_t"] > CURVATURE_T:
        raise DataError(file, marker, "a slider moving along a straight rod (a slider trial: the curvature of its "
                        f"path within {CURVATURE_T:g} standard errors of zero)",
                        f"a curved path (curvature {shape['curvature_t']:.0f} standard errors from zero, "
                        f"{shape['travel_mm']:.1f} mm of travel): a swinging marker; is the trial's kind right?")
    return shape


def check_swing_trial(file, kind: str, marker: str, points) -> dict:
    """A ``locked`` or ``coupled`` trial: the marker swings, on an arc. Returns :func:`path_shape`."""
    shape = path_shape(points)
    if not shape["travel_mm"] > MOVES_SIGMAS * shape["noise_mm"]:
        raise DataError(file, marker, f"a marker swinging about the pivot (a {kind} trial)",
                        f"a marker that does not move: {shape['travel_mm']:.3g} mm of travel "
                        f"against {shape['noise_mm']:.3g} mm of noise; is the trial's kind right?")
    if shape["curvature_t"] < CURVATURE_T:
        raise DataError(file, marker, f"a marker swinging about the pivot on an arc (a {kind} trial: the curvature "
                        f"of its path at least {CURVATURE_T:g} standard errors from zero)",
                        f"a straight path (curvature {shape['curvature_t']:.1f} standard errors from zero over "
                        f"{shape['travel_mm']:.1f} mm of travel): a slider on the horizontal rod? is the trial's "
                        "kind right?")
    return shape


def _detrended_var(values: np.ndarray, plane_xy: np.ndarray) -> float:
    """Variance of ``values`` after a least-squares fit on ``[1, a, b]`` (removes a tilted plane)."""
    X = np.column_stack([np.ones(values.size), plane_xy])
    beta, *_ = np.linalg.lstsq(X, values, rcond=None)
    r = values - X @ beta
    return float(r @ r) / max(values.size - X.shape[1], 1)


def check_slider_on_rod(file, kind: str, slider: str, along_mm, slider_abc, pendulum_abc,
                        lateral_mm: float, pendulum_radius_mm: float) -> float:
    """A ``locked`` trial's slider is clamped; a ``coupled`` trial's slider moves along the rod.

    Parameters
    ----------
    file, kind, slider
        For the message: the trial file, its kind and the slider marker's name.
    along_mm : ndarray, shape (T,)
        The slider marker's distance along the rod, mm (NaN where missing).
    slider_abc, pendulum_abc : ndarray, shape (T, 3)
        Both markers in the swing-plane frame (in-plane ``a, b``, out-of-plane ``c``), mm.
    lateral_mm : float
        The slider marker's lateral offset from the rod (carries the angle's noise into ``along_mm``).
    pendulum_radius_mm : float
        The pendulum marker's distance from the pivot (sets the angle's noise).

    Returns
    -------
    float
        The along-rod variance over what noise explains (about 1 for a clamped slider).
    """
    ok_s = np.isfinite(along_mm) & np.all(np.isfinite(slider_abc), axis=1)
    ok_p = np.all(np.isfinite(pendulum_abc), axis=1)
    if ok_s.sum() < 20 or ok_p.sum() < 20:
        return float("nan")
    a = along_mm[ok_s]
    var_a = float(np.var(a))
    var_s = _detrended_var(slider_abc[ok_s, 2], slider_abc[ok_s, :2])
    var_p = _detrended_var(pendulum_abc[ok_p, 2], pendulum_abc[ok_p, :2])
    var_noise = var_s + (lateral_mm / max(pendulum_radius_mm, 1e-9)) ** 2 * var_p
    ratio = var_a / max(var_noise, 1e-300)
    n = int(ok_s.sum())
    significant = ratio > 1.0 + MOVING_SIGMAS * 2.0 / math.sqrt(n)
    found = (f"its distance along the rod varies by {math.sqrt(var_a):.3g} mm RMS against {math.sqrt(var_noise):.3g} "
             f"mm that the marker noise explains (variance ratio {ratio:.3g} over {n} frames)")
    if kind == "locked" and significant and ratio > CLAMPED_VARIANCE_RATIO:
        raise DataError(file, slider, "a slider clamped on the rod (a locked trial: its distance along the rod varies "
                        "by no more than the marker noise)", found + ": a moving slider; is the trial's kind right?")
    if kind == "coupled" and not significant:
        raise DataError(file, slider, "a slider moving along the swinging rod (a coupled trial: its distance along "
                        "the rod varies by more than the marker noise)",
                        found + ": a clamped slider; is the trial's kind right (locked?)")
    return ratio
