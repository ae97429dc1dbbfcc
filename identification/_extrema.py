"""Extrema of a sampled free decay, found above the noise and refined to sub-sample accuracy.

The detection behind :func:`identification.backbone.peak_backbone`,
:func:`~identification.backbone.hilbert_backbone` and
:func:`~identification.backbone.decay_extrema`: per stretch of finite samples
(short NaN gaps bridged), ``scipy.signal.find_peaks`` with a prominence of
``10 noise_std``; maxima and minima forced to alternate; each extremum refined
by a least-squares parabola over a fraction of the local period; and *runs* of
consecutive extrema, which a lost extremum or a long gap breaks, so that the
periods of paper Eq. (1) are never paired across one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import find_peaks

from ._signal import _noise_std, _segments

# Extremum detection: a peak must stand out of the noise by this many noise
# standard deviations (prominence). A true extremum of a decay has prominence
# ~2 A; noise wiggles on the flank of a peak have a few sigma.
_PROMINENCE_SIGMAS = 10.0
# A same-side spacing this far from its neighbours' median breaks period pairing
# (an extremum lost in a gap or below the detection threshold).
_SPACING_BREAK = (0.6, 1.6)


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
    for i, s in zip(idx.tolist(), side.tolist(), strict=True):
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
        for k, (c, s) in enumerate(zip(idx.tolist(), sd.tolist(), strict=True)):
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
    prominence: float | None
    prominence = max(_PROMINENCE_SIGMAS * noise, 1e-9 * spread, 0.0 if min_amplitude is None else min_amplitude)
    prominence = prominence if prominence > 0 else None
    opts: dict[str, Any] = dict(half_window=half_window, window_periods=window_periods, dt=dt)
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
