"""Monitoring during estimation: each frame's innovation against the calibrated model.

Every estimator predicts the next frame's marker from its estimate so far;
the *normalised innovation squared* ``nis_k = e_k^T S_k^-1 e_k`` (``e_k`` the
measured minus the predicted marker, ``S_k = H P_pred H^T + R`` its
covariance) is chi-square with ``m_k`` degrees of freedom (the measured
coordinates) when the trial fits the calibration. Three uses:

*gross outliers* (:data:`GROSS_Z`)
    A frame whose innovation is beyond ``GROSS_Z`` std per coordinate is not
    a marker of this rig (a 1e9 mm spike, a marker 1 m away): it is treated
    as missing, flagged an outlier, and never reaches a solver (so it cannot
    make CasADi print warnings or pull theta by a degree). Its covariance
    grows in a gap, so a marker that really jumped (the rig bumped) comes
    back in once the prediction's uncertainty covers it.
*a sustained mismatch* (:class:`InnovationMonitor`)
    When the median normalised innovation ``z = sqrt(nis / m)`` over a second
    of tracked frames (at least :data:`MISMATCH_MIN_FRAMES`) exceeds
    :data:`MISMATCH_Z`, the data do not fit the calibration (the rig moved, a
    marker was re-attached, the wrong calibration): the run stops with a
    :class:`MismatchError` naming when it started, or, with
    ``on_mismatch="continue"``, goes on and marks those frames. The median of
    a second of frames is blind to the isolated corruption events of real
    logs (ghosts, swaps, jumps of 1-10 frames) and a clean frame's ``z`` has
    median 0.89 (3 coordinates), so ``MISMATCH_Z = 10`` means the typical
    frame is ten times further from the model than the noise allows.
*the noise level* (:func:`noise_ratio`)
    The median ``z`` over the whole log against its clean value: above
    :data:`NOISE_WARN_RATIO` the marker noise is larger than the calibration's
    (another camera set-up, a loose marker): a warning, not an error.
"""

from __future__ import annotations

import math
from typing import Literal, cast

import numpy as np
from scipy.stats import chi2

from pendulum_rig import DataError
from pendulum_rig.errors import MismatchError
from pendulum_rig.gaussian import GROSS_Z

__all__ = [
    "ABSURD_MM",
    "GROSS_Z",
    "MISMATCH_MIN_FRAMES",
    "MISMATCH_SECONDS",
    "MISMATCH_Z",
    "NOISE_WARN_RATIO",
    "InnovationMonitor",
    "MismatchError",
    "gross",
    "noise_ratio",
]

# GROSS_Z (pendulum_rig.gaussian): a frame whose innovation is beyond that many std per coordinate
# (``sqrt(nis / m)``) is a gross outlier, treated as missing (the filters' gate too).
#: A coordinate beyond this (mm: 10 km) is not a measurement of any motion-capture volume: the frame
#: is a gross outlier before any arithmetic (a 1e308 mm cell would overflow the first square).
ABSURD_MM = 1e7
#: A sustained mismatch: the median ``sqrt(nis / m)`` of a second of tracked frames beyond this.
MISMATCH_Z = 10.0
#: The span of that median, s.
MISMATCH_SECONDS = 1.0
#: ... and at least this many tracked frames (low frame rates).
MISMATCH_MIN_FRAMES = 50
#: The median ``z`` over the log above this many times its clean value: the noise is larger than
#: the calibration's (a warning).
NOISE_WARN_RATIO = 2.0
#: The median of ``sqrt(chi2(m) / m)`` for m = 1, 2, 3 measured coordinates.
_CLEAN_MEDIAN_Z = {m: math.sqrt(chi2.median(m) / m) for m in (1, 2, 3)}


def gross(nis: float, m: int) -> bool:
    """Whether a frame's innovation (``nis`` over ``m`` coordinates) is a gross outlier (:data:`GROSS_Z`)."""
    return m > 0 and not nis <= GROSS_Z**2 * m      # NaN / inf count as gross


def noise_ratio(z, m) -> float:
    """The log's median normalised innovation over its clean value (1 for a trial that fits)."""
    z = np.asarray(z, dtype=float)
    m = np.asarray(m)
    ok = np.isfinite(z) & (m > 0) & (z < GROSS_Z)
    if not ok.any():
        return float("nan")
    clean = np.array([_CLEAN_MEDIAN_Z.get(int(c), 0.89) for c in m[ok]])
    return float(np.median(z[ok]) / np.median(clean))


class InnovationMonitor:
    """Watch the normalised innovations frame by frame for a sustained mismatch.

    Parameters
    ----------
    time_s : ndarray, shape (T,), optional
        A log's frame times, s (then :attr:`z` and :attr:`mismatch` are per-frame arrays).
        Without it (a stream) the monitor keeps only the last second and :attr:`runs`.
    rate_hz : float, optional, keyword-only
        The frame rate (the second's frames); default from ``time_s``, else 100.
    on_mismatch : {"raise", "continue"}
        Stop at the first sustained run (:class:`MismatchError`) or mark it and go on.
    file : str or Path, optional
        For the error message.
    field : str
        For the error message (e.g. ``marker 'SLIDER'``).

    Notes
    -----
    :meth:`push` is called once per frame; it keeps the last second's ``z``
    of tracked frames in a ring buffer and takes its median every quarter
    of the buffer (a few microseconds per frame on average).
    """

    def __init__(self, time_s=None, *, rate_hz: float | None = None,
                 on_mismatch: Literal["raise", "continue"] = "raise", file=None, field: str = "marker"):
        if on_mismatch not in ("raise", "continue"):
            raise DataError(None, "on_mismatch", "'raise' or 'continue'", repr(on_mismatch))
        t = None if time_s is None else np.asarray(time_s, dtype=float)
        if rate_hz is None:
            rate_hz = (t.size - 1) / (t[-1] - t[0]) if t is not None and t.size > 1 and t[-1] > t[0] else 100.0
        self.W = max(MISMATCH_MIN_FRAMES, round(float(MISMATCH_SECONDS * rate_hz)))
        self.t = t
        self.on_mismatch = on_mismatch
        self.file, self.field = file, field
        # per-frame arrays for a log of known length; a stream keeps only the ring and the runs
        self.z = None if t is None else np.full(t.size, np.nan)
        self._mismatch = None if t is None else np.zeros(t.size, dtype=bool)
        #: the mismatched runs of frames so far, ``(first, last)`` inclusive (``on_mismatch="continue"``)
        self.runs: list[tuple[int, int]] = []
        self._ring = np.empty(self.W)
        self._frames = np.empty(self.W, dtype=np.int64)
        self._times = np.empty(self.W)
        self._n = 0                                    # tracked frames pushed
        self._every = max(1, self.W // 4)

    @property
    def mismatch(self) -> np.ndarray:
        """The frames inside a mismatched run, shape (T,) (a monitor made with the log's ``time_s``)."""
        if self._mismatch is None:
            raise DataError(None, "mismatch", "a monitor made with the log's time_s", "a stream's monitor")
        return self._mismatch

    def push(self, k: int, nis: float, m: int, time_s: float | None = None) -> None:
        """Record frame ``k``'s innovation (``m`` = 0: nothing measured); raise on a sustained mismatch.

        ``time_s``: the frame's time, for the error message (default ``time_s[k]`` of the log).
        """
        if m <= 0:
            return
        z = math.sqrt(nis / m) if nis >= 0 and math.isfinite(nis) else math.inf
        if self.z is not None:
            self.z[k] = z
        i = self._n % self.W
        self._ring[i] = z
        self._frames[i] = k
        self._times[i] = cast(np.ndarray, self.t)[k] if time_s is None else time_s  # (a log's monitor)
        self._n += 1
        if self._n >= self.W and self._n % self._every == 0:
            self._check(k)

    def oldest(self) -> int | None:
        """The oldest frame a later check could still mark (the ring's oldest; None: nothing pushed)."""
        if self._n == 0:
            return None
        return int(self._frames[self._n % self.W]) if self._n >= self.W else int(self._frames[0])

    def flagged(self, k: int) -> bool:
        """Whether frame ``k`` is inside a mismatched run."""
        return any(a <= k <= b for a, b in reversed(self.runs))

    def forget(self, k: int) -> None:
        """Drop the runs that end before frame ``k`` (a stream's frames before it are written)."""
        if self.runs and self.runs[0][1] < k:
            self.runs = [r for r in self.runs if r[1] >= k]

    def _check(self, k: int) -> None:
        med = float(np.median(self._ring))
        if med > MISMATCH_Z:
            # the run starts at the first frame of the buffer beyond the limit (in time order)
            beyond = self._ring > MISMATCH_Z
            j = int(np.argmin(np.where(beyond, self._frames, np.iinfo(np.int64).max)))
            first = int(self._frames[j])
            if self.on_mismatch == "raise":
                raise MismatchError(self.file, self.field, float(self._times[j]), med, self.W, MISMATCH_Z)
            if self.runs and first <= self.runs[-1][1] + 1:
                first = min(first, self.runs[-1][0])
                self.runs[-1] = (first, k)
            else:
                self.runs.append((first, k))
            if self._mismatch is not None:
                self._mismatch[first:k + 1] = True

    def finish(self) -> None:
        """The last check, at the log's end (the frames since the last periodic one)."""
        if self._n >= self.W and self._n % self._every:
            self._check(int(self._frames[(self._n - 1) % self.W]))

    def run(self, nis, m) -> InnovationMonitor:
        """Push a whole log's innovations (the filters, after their run), then :meth:`finish`."""
        nis = np.asarray(nis, dtype=float)
        m = np.asarray(m)
        for k in range(nis.size):
            self.push(k, nis[k], int(m[k]))
        self.finish()
        return self
