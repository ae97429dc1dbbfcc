"""The rig's slider marker read geometrically: baselines and the estimators' start.

Everything here inverts the marker geometry of :mod:`pendulum_rig.geometry`
frame by frame, with no dynamics:

* ``naive``: the angle of the slider marker about the pivot, ignoring the
  marker's lateral offset from the rod axis (what one gets from "the marker
  is on the pendulum");
* ``geometric``: the corrected angle, the lateral offset removed with the
  calibrated geometry (:func:`identification.slider_angle`), and ``r`` the
  marker's distance along the rod;
* ``lowpass``: the corrected angle through a zero-phase Butterworth filter
  (gaps bridged by linear interpolation for the filter, then blanked again:
  the filter has nothing to say inside a gap).

Rates are central differences (NaN next to a gap). :func:`initial_prior` turns
the first tracked frames into the prior of the filters and the MHE.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from identification.geometric import fill_gaps, slider_angle
from pendulum_rig import DataError, Geometry, plane_frame

__all__ = ["slider_states", "lowpass_states", "initial_prior", "DEFAULT_CUTOFF_HZ"]

#: Low-pass cutoff of the filtered geometric baseline. The pendulum swings at
#: about 0.9 Hz and the slider's resonance is near 10 Hz on the paper's rig:
#: 3 Hz keeps the third harmonic of the swing and removes most of the slider's
#: oscillation and the marker noise.
DEFAULT_CUTOFF_HZ = 3.0


def _rates(time_s: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.full_like(y, np.nan)
    t = time_s
    ok = np.isfinite(y)
    mid = ok[:-2] & ok[2:]
    out[1:-1][mid] = (y[2:][mid] - y[:-2][mid]) / (t[2:][mid] - t[:-2][mid])
    if ok[0] and ok[1]:
        out[0] = (y[1] - y[0]) / (t[1] - t[0])
    if ok[-1] and ok[-2]:
        out[-1] = (y[-1] - y[-2]) / (t[-1] - t[-2])
    return out


def slider_states(time_s, slider_mm, geometry: Geometry, *, corrected: bool = True) -> np.ndarray:
    """States read off the slider marker alone, shape (T, 4): theta, theta_dot, r, r_dot (SI).

    Parameters
    ----------
    time_s : array_like, shape (T,)
    slider_mm : array_like, shape (T, 3)
        Slider marker, mm, NaN where missing.
    geometry : Geometry
        The calibrated geometry (pivot, plane, marker offsets).
    corrected : bool, default True
        Remove the marker's lateral offset (``False``: the naive angle and
        the marker's distance from the pivot).
    """
    t = np.asarray(time_s, dtype=float).ravel()
    pts = np.asarray(slider_mm, dtype=float)
    if pts.shape != (t.size, 3):
        raise DataError(None, "slider_mm", f"shape ({t.size}, 3)", f"shape {pts.shape}")
    theta = slider_angle(pts, geometry, corrected=corrected)
    u, v, _ = plane_frame(geometry.plane_normal)
    d = pts - np.asarray(geometry.pivot_mm)
    a, b = d @ u, d @ v
    rho2 = a**2 + b**2
    if corrected:
        rho2 = rho2 - geometry.slider_lateral_mm**2
    r = np.sqrt(np.maximum(rho2, 0.0)) / 1000.0
    return np.column_stack([theta, _rates(t, theta), r, _rates(t, r)])


def lowpass_states(time_s, slider_mm, geometry: Geometry, *, cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                   order: int = 4) -> np.ndarray:
    """The corrected geometric states through a zero-phase Butterworth low-pass, shape (T, 4).

    Gaps are bridged by linear interpolation for the filter only and blanked
    (NaN) in the result.

    Parameters
    ----------
    time_s : array_like, shape (T,)
    slider_mm : array_like, shape (T, 3)
        The slider marker, mm.
    geometry : Geometry
    cutoff_hz : float, default 3.0, keyword-only
    order : int, default 4, keyword-only
        Butterworth filter, run forward and backward (no phase lag).
    """
    t = np.asarray(time_s, dtype=float).ravel()
    raw = slider_states(t, slider_mm, geometry, corrected=True)
    fs = 1.0 / np.median(np.diff(t))
    if not (0 < cutoff_hz < fs / 2):
        raise DataError(None, "cutoff_hz", f"a cutoff in (0, {fs / 2:g}) Hz (below Nyquist)", repr(cutoff_hz))
    missing = ~np.isfinite(raw[:, 0])
    sos = butter(order, cutoff_hz, fs=fs, output="sos")
    out = np.full_like(raw, np.nan)
    for j in (0, 2):
        y = fill_gaps(t, raw[:, j])
        if not np.all(np.isfinite(y)):
            continue
        f = sosfiltfilt(sos, y)
        out[:, j] = f
        out[:, j + 1] = np.gradient(f, t)
    out[missing] = np.nan
    return out


def initial_prior(time_s, slider_mm, geometry: Geometry, *, n_frames: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Prior ``(x0, P0)`` of the state at ``time_s[0]`` from the first tracked frames.

    A straight line through the corrected angle and elongation of the first
    ``n_frames`` tracked frames gives the values at ``time_s[0]`` and the rates.
    The std are generous (20 mrad, 1 rad/s, 2 mm, 0.1 m/s), doubled for each
    frame the marker is missing at the start: the prior only has to put the
    first window in the right basin; the data take over within a few frames.

    Parameters
    ----------
    time_s : array_like, shape (T,)
    slider_mm : array_like, shape (T, 3)
        The slider marker, mm.
    geometry : Geometry
    n_frames : int, default 5, keyword-only
        Tracked frames the straight line goes through.

    Raises
    ------
    DataError
        When fewer than 2 frames have the slider marker.
    """
    t = np.asarray(time_s, dtype=float).ravel()
    s = slider_states(t, slider_mm, geometry, corrected=True)
    ok = np.flatnonzero(np.isfinite(s[:, 0]) & np.isfinite(s[:, 2]))
    if ok.size < 2:
        raise DataError(None, "slider marker", "at least 2 tracked frames", f"{ok.size}")
    use = ok[:n_frames]
    tt = t[use] - t[0]
    x0 = np.empty(4)
    for j, col in enumerate((0, 2)):
        slope, icept = np.polyfit(tt, s[use, col], 1)
        x0[2 * j], x0[2 * j + 1] = icept, slope
    std = np.array([0.02, 1.0, 2e-3, 0.1]) * (2.0 ** min(int(ok[0]), 10))
    return x0, np.diag(std**2)
