"""The slider marker read without dynamics: the low-pass baseline and the estimators' prior.

:func:`pendulum_rig.slider_states` inverts the marker geometry frame by frame
(the ``geometric`` and, uncorrected, the ``naive`` estimates). Here:

* :func:`lowpass_states`: the corrected states through a zero-phase
  Butterworth filter (the ``lowpass`` estimate; gaps bridged by linear
  interpolation for the filter, then blanked again: the filter has nothing to
  say inside a gap);
* :func:`initial_prior`: the first tracked frames as the prior of the filters,
  the smoother and the MHE.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from .errors import DataError
from .gaps import fill_gaps
from .geometry import Geometry, slider_states

__all__ = ["lowpass_states", "initial_prior", "DEFAULT_CUTOFF_HZ"]

#: Low-pass cutoff of the filtered geometric baseline. The pendulum swings at
#: about 0.9 Hz and the slider's resonance is near 10 Hz on the paper's rig:
#: 3 Hz keeps the third harmonic of the swing and removes most of the slider's
#: oscillation and the marker noise.
DEFAULT_CUTOFF_HZ = 3.0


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
