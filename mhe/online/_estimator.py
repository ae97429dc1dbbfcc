"""Online estimation: theta frame by frame as the cameras record (:class:`OnlineEstimator`).

An :class:`OnlineEstimator` is made once from a calibration (its model and
window NLP are built once, as for :func:`mhe.estimate.estimate`) and takes
one frame at a time: :meth:`OnlineEstimator.push` returns the estimate of
the frames it could estimate (the pushed one; none while the first frames
gather the prior; those held at once when they have), in the calibration's
output convention. It is the offline moving-horizon estimator itself:
``estimate(trial, calibration)`` with the default method is
:meth:`OnlineEstimator.run` over the trial's slider marker, so the two give
identical numbers by construction (tested).

What a live stream brings, and what the estimator does with it
(:mod:`mhe._loop`):

* a dropped marker: NaN coordinates, a gap (the prediction);
* a frame late, out of order or sent twice: a frame whose time is not after
  the last accepted one is dropped and counted (:attr:`OnlineEstimator.rejected`),
  never reordered;
* a stall: an interval longer than 1.5 frame intervals is bridged by
  prediction at the frame rate, like a gap; after more than 10 s
  (:data:`mhe._loop.RESTART_AFTER_S`) the estimator starts again from the next frames;
* a caller that falls behind (:func:`mhe.online.stream`): ``mode="rti"``
  solves a frame's window by one Gauss-Newton step instead of iterating
  to convergence, ``mode="predict"`` not at all (the frame's data stay in
  the window for the next solve).

Rows for ``estimate.csv`` (:meth:`OnlineEstimator.pop_settled`) are handed
over once their outlier and mismatch flags are final: a frame's outlier test
needs its residual as it leaves the window (N - 1 frames later), the
mismatch test a second of frames after it. The estimate itself is final at
once.
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass
from typing import Any, Literal, TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError
from pendulum_rig.progress import Progress, ProgressOption

from .._built import built_estimator
from .._loop import RESTART_AFTER_S, FrameLoop, Row
from .._monitor import ABSURD_MM, InnovationMonitor
from .._stepper import MODES, Mode
from ..horizon import MHEOptions, MovingHorizonEstimator, with_rig_horizon
from ..result import EstimateResult, first_attempt, status_label

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from identification.result import Calibration
    from pendulum_rig.status import Status

__all__ = ["OnlineEstimator", "FrameEstimate", "OUTPUT_CHANNELS"]

#: The estimate's channels, as the LSL output stream carries them (:mod:`mhe.online`).
OUTPUT_CHANNELS = ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s", "theta_std_rad")


@dataclass(frozen=True)
class FrameEstimate:
    """The estimate of one frame, as :meth:`OnlineEstimator.push` returns it.

    Attributes
    ----------
    frame : int
        The frame's number among those accepted (0 for the first).
    time_s : float
        Its time, s (as pushed).
    theta_rad, theta_dot_rad_s, r_m, r_dot_m_s : float
        The filtering estimate (NaN before the first tracked frame), theta in
        the calibration's output convention.
    theta_std_rad : float
    status : str
        ``ok`` (converged at the first attempt) or what happened (as
        estimate.csv's status column: ``late fallback: rti step``, ...).
    """

    frame: int
    time_s: float
    theta_rad: float
    theta_dot_rad_s: float
    r_m: float
    r_dot_m_s: float
    theta_std_rad: float
    status: str

    def values(self) -> tuple[float, ...]:
        """The :data:`OUTPUT_CHANNELS` values, in that order."""
        return (self.theta_rad, self.theta_dot_rad_s, self.r_m, self.r_dot_m_s, self.theta_std_rad)


class OnlineEstimator:
    """The moving-horizon estimator fed one frame at a time (see the module docstring).

    Parameters
    ----------
    calibration : identification.Calibration
        Parameters, geometry, noise levels, the output convention.
    options : MHEOptions, optional, keyword-only
        As for :func:`mhe.estimate.estimate` (default ``MHEOptions()``).
    rate_hz : float, keyword-only
        The camera's frame rate, Hz: pauses are bridged at it and the
        mismatch monitor takes a second of frames at it.
    estimator : MovingHorizonEstimator, optional, keyword-only
        One built already (its model must be this calibration's); default
        built (or found built) for ``calibration`` and ``options``.
    on_mismatch : {"raise", "continue"}, default "raise", keyword-only
        A sustained mismatch with the calibration (:mod:`mhe._monitor`):
        :meth:`push` raises :class:`~pendulum_rig.errors.MismatchError`, or
        the rows are marked.
    source : str, optional, keyword-only
        Named in errors (a file, an LSL stream).
    field : str, default "slider marker", keyword-only
        Named in errors.
    restart_after_s : float, keyword-only
        A pause longer than this restarts the estimator (:data:`mhe._loop.RESTART_AFTER_S`).

    Examples
    --------
    >>> online = OnlineEstimator(cal, rate_hz=100.0)            # doctest: +SKIP
    >>> for t, xyz in frames:                                     # doctest: +SKIP
    ...     for e in online.push(t, xyz):
    ...         print(e.time_s, e.theta_rad)
    """

    _loop: FrameLoop

    def __init__(self, calibration: Calibration, *, options: MHEOptions | None = None, rate_hz: float,
                 estimator: MovingHorizonEstimator | None = None,
                 on_mismatch: Literal["raise", "continue"] = "raise", source: str | None = None,
                 field: str = "slider marker",
                 restart_after_s: float | None = RESTART_AFTER_S):
        if not (isinstance(rate_hz, numbers.Real) and not isinstance(rate_hz, bool) and math.isfinite(rate_hz)
                and rate_hz > 0):
            raise DataError(source, "rate_hz", "a positive frame rate in Hz", repr(rate_hz))
        if estimator is None:
            estimator = built_estimator(calibration, with_rig_horizon(options if options is not None else MHEOptions(),
                                                                      calibration, rate_hz))
        elif options is not None and options != estimator.options:
            raise DataError(None, "options", "no options with a built estimator (it has its own)", repr(options))
        self.calibration: Calibration = calibration
        self.estimator: MovingHorizonEstimator = estimator
        self.rate_hz = float(rate_hz)
        self.source: str | None = source
        monitor = InnovationMonitor(rate_hz=self.rate_hz, on_mismatch=on_mismatch, file=source, field=field)
        self._loop = FrameLoop(estimator, geometry=calibration.geometry, rate_hz=self.rate_hz, monitor=monitor,
                               theta_offset=calibration.theta_offset_rad, absurd=ABSURD_MM,
                               restart_after_s=restart_after_s)
        self._labels: dict[Status, str] = {}

    # --- counts ---------------------------------------------------------------------------
    @property
    def frames(self) -> int:
        """Frames accepted so far."""
        return self._loop.k

    @property
    def rejected(self) -> dict[str, Any]:
        """Frames dropped: ``{"out_of_order": n, "duplicate": n}``."""
        return dict(self._loop.rejected)

    @property
    def bridged(self) -> int:
        """Frames of prediction inserted to bridge pauses."""
        return self._loop.bridged

    @property
    def restarts(self) -> int:
        return self._loop.restarts

    # --- frames ---------------------------------------------------------------------------
    def push(self, time_s: float, slider_mm: ArrayLike, *, mode: Mode = "converged") -> tuple[FrameEstimate, ...]:
        """Take one frame; return the estimates of the frames estimated now.

        Parameters
        ----------
        time_s : float
            The frame's time, s (must be after the last accepted frame's, else
            the frame is dropped and counted in :attr:`rejected`).
        slider_mm : array_like (3,)
            The slider marker, mm, NaN when the cameras lost it.
        mode : {"converged", "rti", "predict"}, default "converged", keyword-only
            How the window is solved: to convergence, by one Gauss-Newton
            step (a late frame), or not at all (the prediction).

        Returns
        -------
        tuple of FrameEstimate
            Usually the pushed frame's; empty while the first tracked frames
            gather the prior (and for a rejected frame); several when they have.

        Raises
        ------
        MismatchError
            A sustained mismatch with the calibration (``on_mismatch="raise"``).
        """
        if mode not in MODES:
            raise DataError(None, "mode", f"one of {MODES}", repr(mode))
        y = np.asarray(slider_mm, dtype=float).reshape(-1)
        if y.shape != (3,):
            raise DataError(self.source, "slider_mm", "3 coordinates (x, y, z) in mm", f"shape {np.shape(slider_mm)}")
        return tuple(self._estimate(r) for r in self._loop.push(time_s, y, mode=mode))

    def _estimate(self, r: Row) -> FrameEstimate:
        x = r.x
        return FrameEstimate(frame=r.k, time_s=r.time_s, theta_rad=float(x[0]), theta_dot_rad_s=float(x[1]),
                             r_m=float(x[2]), r_dot_m_s=float(x[3]), theta_std_rad=float(r.std[0]),
                             status=self._label(r.status))

    def _label(self, status: Status) -> str:
        text = self._labels.get(status)
        if text is None:
            text = self._labels[status] = "ok" if first_attempt(status) else status_label(status)
        return text

    def prepare(self) -> None:
        """Build now what the first estimated frame would build (the compiled frame kernels: about
        0.2 s, once per estimator): :func:`mhe.online.stream` calls it before its first frame, so
        that frame's solve does not keep the next ones waiting. The numbers are unchanged."""
        if self.estimator.options.uses_compiled:
            self.estimator._frame_kernels()

    def pop_settled_rows(self) -> list[Row]:
        """The rows of :meth:`pop_settled` as the frame loop keeps them (:class:`mhe._loop.Row`; no
        table made: a few microseconds a row). For a caller that makes the table elsewhere
        (:mod:`mhe.online._writer`, on its own thread); each row is handed over once, by one of the two."""
        return self._loop.pop_settled()

    def finish_rows(self, *, check: bool = True) -> list[Row]:
        """The rows of :meth:`finish` as the frame loop keeps them (see :meth:`pop_settled_rows`)."""
        return self._loop.finish(check=check)

    def pop_settled(self) -> EstimateResult | None:
        """The rows whose outlier and mismatch flags are final since the last call (None: no new one).

        Their ``to_frame()`` is estimate.csv's rows (the columns of :data:`mhe.estimate.CSV_COLUMNS`).
        """
        return self._rows(self._loop.pop_settled())

    def flush(self) -> tuple[FrameEstimate, ...]:
        """The estimates of the frames still held for the prior (a stream that ends during its
        first frames), made with the tracked frames there are (none with fewer than 2)."""
        return tuple(self._estimate(r) for r in self._loop.flush() if r.step >= 0)

    def finish(self, *, check: bool = True) -> EstimateResult | None:
        """End of the frames: the rest of the rows, all final (call once, at the end).

        ``check``: the mismatch monitor's last check (False once it has raised).
        """
        return self._rows(self._loop.finish(check=check))

    def _rows(self, rows: list[Row]) -> EstimateResult | None:
        if not rows:
            return None
        return self._loop.rows_result(rows, info=self._info())

    def _info(self) -> dict[str, Any]:
        off = self.calibration.theta_offset_rad
        return {"theta_offset_rad": off} if off else {}

    def run(self, time_s: ArrayLike, slider_mm: ArrayLike, *,
            progress: ProgressOption | Progress = None) -> EstimateResult:
        """The offline run: every frame of a log pushed (converged), then :meth:`finish`.

        Parameters
        ----------
        time_s : array_like (T,)
            Strictly increasing frame times, s.
        slider_mm : array_like (T, 3)
            The slider marker, mm, NaN in gaps.
        progress : callable(str), bool, None or pendulum_rig.progress.Progress, default None, keyword-only
            Progress over the frames (:data:`pendulum_rig.progress.ProgressOption`: logging,
            a bar where a person watches, ``False`` silent), or a :class:`~pendulum_rig.progress.Progress`
            made by the caller.

        Returns
        -------
        EstimateResult
            One row per frame (those before the first tracked frame have no
            estimate); ``info["first_tracked_frame"]`` when that is not frame 0.
        """
        t = np.asarray(time_s, dtype=float)
        Y = np.asarray(slider_mm, dtype=float)
        if t.ndim != 1 or Y.shape != (t.size, 3):
            raise DataError(self.source, "slider_mm", f"shape ({t.size}, 3) for {t.size} frame times",
                            f"shape {Y.shape}")
        if t.size < 2 or not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise DataError(self.source, "time_s", "at least 2 finite, strictly increasing frame times (s)",
                            f"{t.size} times" if t.size < 2 else "times that are not")
        if self._loop.k:
            raise DataError(self.source, "run", "a fresh OnlineEstimator (run is the whole log)",
                            f"one that has taken {self._loop.k} frames")
        info = self._info()
        report = progress if isinstance(progress, Progress) else Progress.of(progress, "mhe", log)
        try:
            res = self._loop.run(t, Y, progress=report, info=info)
        finally:
            if report is not None:
                report.close()      # an error or Ctrl-C: the bar stops where it was
        k0 = self._loop.first_tracked
        if k0:
            res = EstimateResult(**{**res.__dict__, "info": {**res.info, "first_tracked_frame": k0}})
        return res
