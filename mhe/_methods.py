"""The estimation methods as objects: one protocol, one class per method, the name -> class table.

:func:`mhe.estimate` looks the method's name up in :data:`METHOD_CLASSES` and
runs the instance on a :class:`Job` (the log, its slider marker, the
calibration and the options, checked already). Every method implements
:class:`EstimationMethod`: ``run(job) -> (result, k0)``, the result on the
log's frames from ``k0`` on. The MHE estimates every frame (``k0 = 0``: the
online estimator bridges the untracked start); the others start at the first
tracked frame, since before it there is nothing to estimate from (a prior
extrapolated over seconds of no data would start a filter far from the truth).

``mhe``
    :class:`MHEMethod`: the online estimator run over the log (:mod:`mhe.online`).
``smoother``, ``ekf``, ``ukf``
    :class:`SmootherMethod`, :class:`EKFMethod`, :class:`UKFMethod`: the
    Kalman filters on the same model and noise levels; the smoother starts
    from the EKF's estimate with the EKF's gross outliers left out.
``geometric``, ``naive``, ``lowpass``
    :class:`GeometricMethod`, :class:`NaiveMethod`, :class:`LowpassMethod`:
    frame-by-frame geometry, no model and no outlier test.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol, cast

import numpy as np

from pendulum_rig.geometry import slider_states
from pendulum_rig.kalman import FilterResult, ekf, ukf
from pendulum_rig.marker_states import initial_prior, lowpass_states
from pendulum_rig.progress import Progress, ProgressOption

from ._built import _BUILT, _fingerprint, built_estimator, estimator_model
from ._monitor import InnovationMonitor, noise_ratio
from .horizon import MHEOptions, MovingHorizonEstimator, with_rig_horizon
from .online import OnlineEstimator
from .result import STATE_NAMES, EstimateResult, nis_outliers
from .smoother import smooth

if TYPE_CHECKING:
    from identification import Calibration
    from pendulum_rig import StateSpaceModel, Trial

log = logging.getLogger(__name__)

__all__ = ["Job", "EstimationMethod", "METHOD_CLASSES", "MHEMethod", "SmootherMethod", "EKFMethod", "UKFMethod",
           "GeometricMethod", "NaiveMethod", "LowpassMethod", "log_rate"]


@dataclass(frozen=True)
class Job:
    """One estimation's inputs, as :func:`mhe.estimate` hands them to a method.

    Attributes
    ----------
    trial : Trial
        The log, its slider marker's absurd frames NaN.
    slider_raw_mm : ndarray, shape (T, 3)
        The slider marker as read (the MHE's innovation monitor sees the absurd frames itself), mm.
    slider_mm : ndarray, shape (T, 3)
        The slider marker with its absurd frames NaN, mm.
    calibration : Calibration
        With its process-noise level.
    options : MHEOptions or None
        The MHE's options (the smoother takes their loss).
    field : str
        The slider marker as errors name it (``marker 'SLIDER'``).
    progress : progress option
        As :func:`mhe.estimate` got it.
    on_mismatch : {"raise", "continue"}
        What a sustained mismatch with the calibration does.
    """

    trial: Trial
    slider_raw_mm: np.ndarray
    slider_mm: np.ndarray
    calibration: Calibration
    options: MHEOptions | None
    field: str
    progress: ProgressOption
    on_mismatch: Literal["raise", "continue"]


class EstimationMethod(Protocol):
    """What every estimation method implements (:data:`METHOD_CLASSES`)."""

    name: ClassVar[str]

    def run(self, job: Job) -> tuple[EstimateResult, int]:
        """The estimate of the job's log from frame ``k0`` on: ``(result, k0)``."""
        ...


def log_rate(trial: Trial) -> float:
    """The log's frame rate, Hz, from its times (the median interval: pauses are bridged at it, so a
    declared rate that its times do not keep must not set it), else the declared one."""
    t = trial.time_s
    dt = np.diff(t)
    if dt.size and np.isfinite(dt).all() and np.median(dt) > 0:
        return float(1.0 / np.median(dt))
    return float(trial.rate_hz) if trial.rate_hz else 100.0


@dataclass(frozen=True)
class MHEMethod:
    """``mhe``: the online estimator run over the log, so the numbers are a stream's (:mod:`mhe.online`).

    Attributes
    ----------
    estimator : MovingHorizonEstimator or None
        One built already (its own options); None: built (once per calibration and options) from
        the job's options, its window no longer than the log.
    """

    name: ClassVar[str] = "mhe"
    estimator: MovingHorizonEstimator | None = None

    def run(self, job: Job) -> tuple[EstimateResult, int]:
        """Every frame of the log estimated (``k0 = 0``)."""
        trial, estimator = job.trial, self.estimator
        if estimator is None:
            opts = with_rig_horizon(job.options if job.options is not None else MHEOptions(), job.calibration,
                                    log_rate(trial))
            if cast(int, opts.horizon) > trial.n_frames:      # a window longer than the log: the whole log
                opts = dataclasses.replace(opts, horizon=max(trial.n_frames, 2))
            estimator = built_estimator(job.calibration, opts)
        online = OnlineEstimator(job.calibration, estimator=estimator, rate_hz=log_rate(trial),
                                 on_mismatch=job.on_mismatch, source=trial.source, field=job.field)
        report = Progress.of(job.progress, "  mhe", log)
        return online.run(trial.time_s, job.slider_raw_mm, progress=report), 0


class _FromFirstTracked:
    """A method that starts at the log's first tracked frame (all but the MHE)."""

    name: ClassVar[str]

    def run(self, job: Job) -> tuple[EstimateResult, int]:
        """The estimate from the first tracked frame ``k0`` on (0 when none but the last is tracked)."""
        Y_all = job.slider_mm
        tracked = np.flatnonzero(np.isfinite(Y_all).all(axis=1))
        k0 = int(tracked[0]) if tracked.size and tracked[0] < job.trial.n_frames - 1 else 0
        return self.estimate(job.trial.time_s[k0:], Y_all[k0:], job), k0

    def estimate(self, t: np.ndarray, Y: np.ndarray, job: Job) -> EstimateResult:
        """The estimate on frames ``t`` (s) of the slider marker ``Y`` (mm)."""
        raise NotImplementedError


class _Geometric(_FromFirstTracked):
    """Frame-by-frame geometry: no model, no residual, no outlier test (the outlier column stays 0)."""

    def states(self, t: np.ndarray, Y: np.ndarray, job: Job) -> np.ndarray:
        """The states ``(T, 4)`` on the frames."""
        raise NotImplementedError

    def estimate(self, t: np.ndarray, Y: np.ndarray, job: Job) -> EstimateResult:
        """The states with no std, the wall time shared out over the frames."""
        T = t.size
        tic = time.perf_counter()
        X = self.states(t, Y, job)
        wall = time.perf_counter() - tic
        return EstimateResult(time_s=t, x=X, x_std=np.full((T, 4), np.nan), state_names=STATE_NAMES,
                              method=self.name, step_s=np.full(T, wall / T), iterations=np.zeros(T, dtype=int),
                              info={"outlier_test": False})


class GeometricMethod(_Geometric):
    """``geometric``: the slider marker's angle about the calibrated pivot, corrected
    (:func:`pendulum_rig.slider_states`)."""

    name: ClassVar[str] = "geometric"

    def states(self, t: np.ndarray, Y: np.ndarray, job: Job) -> np.ndarray:
        """The corrected geometric states."""
        return slider_states(t, Y, job.calibration.geometry, corrected=True)


class NaiveMethod(_Geometric):
    """``naive``: the slider marker's angle about the pivot, uncorrected."""

    name: ClassVar[str] = "naive"

    def states(self, t: np.ndarray, Y: np.ndarray, job: Job) -> np.ndarray:
        """The naive geometric states."""
        return slider_states(t, Y, job.calibration.geometry, corrected=False)


class LowpassMethod(_Geometric):
    """``lowpass``: the corrected angle low-pass filtered without phase lag."""

    name: ClassVar[str] = "lowpass"

    def states(self, t: np.ndarray, Y: np.ndarray, job: Job) -> np.ndarray:
        """The low-passed geometric states."""
        return lowpass_states(t, Y, job.calibration.geometry)


@dataclass(frozen=True)
class _Filtered:
    """A Kalman filter's run on a log, what the filter-based methods share."""

    model: StateSpaceModel
    result: FilterResult
    gated: np.ndarray            # (T,) bool: the filter's gross outliers
    monitor: InnovationMonitor   # run on the filter's innovations
    prior: tuple[np.ndarray, np.ndarray]
    info: dict[str, Any]


class _FilterBased(_FromFirstTracked):
    """The methods on the state-space model: a Kalman filter first (the UKF's own, else the EKF)."""

    filter: ClassVar[Any] = staticmethod(ekf)
    show_filter_progress: ClassVar[bool] = True

    def filtered(self, t: np.ndarray, Y: np.ndarray, job: Job) -> _Filtered:
        """The filter's run, with its innovation monitor run after it (the filters are fast)."""
        calibration = job.calibration
        x0, P0 = initial_prior(t, Y, calibration.geometry)
        model = _BUILT.get(("model", _fingerprint(calibration)), lambda: estimator_model(calibration))
        m_all = np.isfinite(Y).sum(axis=1)
        monitor = InnovationMonitor(t, on_mismatch=job.on_mismatch, file=job.trial.source, field=job.field)
        fr = type(self).filter(model, t, Y, x0=x0, P0=P0,
                               progress=job.progress if self.show_filter_progress else False)
        assert fr.gated is not None  # (the filters mark their gross outliers)
        monitor.run(fr.nis, m_all)
        info = {"gross_outliers": int(fr.gated.sum()), "innovation_ratio": noise_ratio(monitor.z, m_all),
                "sigma_mm": float(np.median(model.sigma))}
        return _Filtered(model, fr, fr.gated, monitor, (x0, P0), info)

    def estimate(self, t: np.ndarray, Y: np.ndarray, job: Job) -> EstimateResult:
        """The filter's estimate, its outliers the gated frames and the NIS test's."""
        f = self.filtered(t, Y, job)
        fr = f.result
        return EstimateResult(time_s=t, x=fr.x, x_std=fr.std, state_names=STATE_NAMES, method=self.name,
                              step_s=fr.step_s, iterations=np.zeros(t.size, dtype=int),
                              outlier=nis_outliers(fr.nis, Y) | f.gated,
                              info={"q": f.model.q.tolist(), "loglik": fr.loglik, **f.info},
                              nis=fr.nis, mismatch=f.monitor.mismatch)


class EKFMethod(_FilterBased):
    """``ekf``: the extended Kalman filter (:func:`pendulum_rig.kalman.ekf`)."""

    name: ClassVar[str] = "ekf"


class UKFMethod(_FilterBased):
    """``ukf``: the unscented Kalman filter (:func:`pendulum_rig.kalman.ukf`)."""

    name: ClassVar[str] = "ukf"
    filter: ClassVar[Any] = staticmethod(ukf)


class SmootherMethod(_FilterBased):
    """``smoother``: the full-log smoother (:func:`mhe.smooth`), initialised by the EKF (cheap, and
    already close) on the frames the EKF used; the MHE options' loss if given."""

    name: ClassVar[str] = "smoother"
    show_filter_progress: ClassVar[bool] = False   # the smoother's own progress is the one shown

    def estimate(self, t: np.ndarray, Y: np.ndarray, job: Job) -> EstimateResult:
        """The smoother's estimate, the EKF's gross outliers left out of its data and marked."""
        f = self.filtered(t, Y, job)
        fr, options, (x0, P0) = f.result, job.options, f.prior
        Yc = np.where(f.gated[:, None], np.nan, Y)
        kw: dict[str, Any] = ({} if options is None else
                              {"loss": options.window.loss, "huber_delta": options.window.huber_delta})
        res = smooth(f.model, t, Yc, x0=x0, P0=P0, initial=fr.x, progress=job.progress, **kw)
        return dataclasses.replace(res, outlier=res.outlier | f.gated, nis=fr.nis, mismatch=f.monitor.mismatch,
                                   info={**res.info, **f.info})


#: Method name -> its class (:func:`mhe.estimate`'s ``method``, the command line's ``--method``).
METHOD_CLASSES: dict[str, type[EstimationMethod]] = {
    cls.name: cls for cls in (MHEMethod, SmootherMethod, EKFMethod, UKFMethod, GeometricMethod, NaiveMethod,
                              LowpassMethod)}
