"""Seeded, realistic corruption of a marker trajectory: the outliers a robust estimator must survive.

Motion capture corrupts a labelled marker in a few recognisable ways; each
event here moves the marker by 20-50 mm (``distance_mm``, about 130-330 noise
std at 0.15 mm) in a random 3-D direction:

``ghost``
    One frame: a reflection or a stray marker is reconstructed in its place.
``swap``
    2-5 frames: the label jumps to a neighbouring marker that moves with the
    slider (a constant offset), then comes back.
``jump``
    5-10 frames: the reconstruction jumps away and drifts back linearly as the
    tracker re-acquires the marker (the last frames are only a few mm off, so
    not every corrupted frame is a gross outlier).

Events start on tracked frames after ``skip_s`` (the estimators' start-up),
cover only tracked frames, and are at least ``min_gap_s`` apart. Used by
``scripts/bench_loss.py`` and the tests, with the same seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError

__all__ = ["Corruption", "corrupt_marker", "CORRUPTION_KINDS"]

CORRUPTION_KINDS = ("ghost", "swap", "jump")
_LENGTH = {"ghost": (1, 1), "swap": (2, 5), "jump": (5, 10)}   # frames, inclusive


@dataclass(frozen=True)
class Corruption:
    """A corrupted copy of a marker trajectory and what was done to it.

    Attributes
    ----------
    marker_mm : ndarray, shape (T, 3)
        The corrupted trajectory, mm (NaN where the original is missing).
    displacement_mm : ndarray, shape (T,)
        ``|corrupted - original|`` per frame, mm (0 on untouched frames).
    events : tuple of (str, int, int, float)
        ``(kind, first frame, frames, distance mm)`` of each event, in time order.
    """

    marker_mm: np.ndarray
    displacement_mm: np.ndarray
    events: tuple[Any, ...]

    @property
    def injected(self) -> np.ndarray:
        """Frames moved by an event, shape (T,) bool."""
        return self.displacement_mm > 0


def corrupt_marker(time_s: ArrayLike, marker_mm: ArrayLike, *, seed: int, n_events: int = 12,
                   kinds: Sequence[str] = CORRUPTION_KINDS,
                   distance_mm: tuple[float, float] = (20.0, 50.0), skip_s: float = 1.0,
                   min_gap_s: float = 1.0) -> Corruption:
    """Inject ``n_events`` corruption events (the kinds in turn, in random order) into a copy of a marker.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Frame times, s.
    marker_mm : array_like, shape (T, 3)
        The marker, mm; NaN = missing (never corrupted).
    seed : int
        Seed of ``numpy.random.default_rng``: the same seed gives the same events.
    n_events : int, default 12
    kinds : tuple of str
        Among :data:`CORRUPTION_KINDS`; ``n_events`` is shared out among them in turn.
    distance_mm : (float, float)
        Range of the displacement at the event's first frame, mm (uniform).
    skip_s, min_gap_s : float
        No event in the first ``skip_s`` seconds; event starts at least ``min_gap_s`` apart.

    Returns
    -------
    Corruption
    """
    t = np.asarray(time_s, dtype=float)
    Y = np.array(marker_mm, dtype=float, copy=True)
    if Y.shape != (t.size, 3):
        raise DataError(None, "marker_mm", f"shape ({t.size}, 3)", f"shape {Y.shape}")
    unknown = [k for k in kinds if k not in _LENGTH]
    if unknown or not kinds:
        raise DataError(None, "kinds", f"some of {CORRUPTION_KINDS}", repr(kinds))
    lo, hi = distance_mm
    if not (0 < lo <= hi):
        raise DataError(None, "distance_mm", "0 < low <= high (mm)", repr(distance_mm))
    rng = np.random.default_rng(seed)
    order = [kinds[i % len(kinds)] for i in range(n_events)]
    rng.shuffle(order)
    tracked = np.isfinite(Y).all(axis=1)
    starts: list[int] = []
    events = []
    for kind in order:
        n_lo, n_hi = _LENGTH[kind]
        n = int(rng.integers(n_lo, n_hi + 1))
        for _ in range(10_000):   # rejection sampling: a free, fully tracked span
            k = int(rng.integers(0, t.size - n))
            if (t[k] >= t[0] + skip_s and tracked[k:k + n].all()
                    and all(abs(t[k] - t[j]) >= min_gap_s for j in starts)):
                break
        else:
            raise DataError(None, "n_events", f"at most as many events as fit {min_gap_s:g} s apart in the "
                            "tracked frames", f"{n_events}")
        starts.append(k)
        d = float(rng.uniform(lo, hi))
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if kind == "jump":
            ramp = 1.0 - np.arange(n) / n           # d, ..., d / n: drifting back
        else:
            ramp = np.ones(n)
        Y[k:k + n] += ramp[:, None] * d * u
        events.append((kind, k, n, d))
    disp = np.linalg.norm(np.nan_to_num(Y - np.asarray(marker_mm, dtype=float)), axis=1)
    return Corruption(marker_mm=Y, displacement_mm=disp, events=tuple(sorted(events, key=lambda e: e[1])))
