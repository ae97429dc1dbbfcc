"""mhe: moving-horizon estimation of the pendulum angle from the slider marker.

* :func:`estimate`: one verb from a trial and a calibration to theta(t) by
  any of :data:`METHODS` (``mhe`` by default; ``smoother``, ``ekf``,
  ``ukf``, and the geometric baselines ``geometric``, ``naive``,
  ``lowpass``), returning an :class:`EstimateResult` (``.to_frame()``).
* :class:`MovingHorizonEstimator` (:class:`MHEOptions`, its window NLP's
  :class:`WindowOptions` in ``window``): the MHE of any
  :class:`StateSpaceModel`, its NLP built once and run on any number of
  logs; :func:`smooth`: the full-log smoother; :func:`full_information`: the
  best estimate from past frames only, at chosen frames (what the MHE is judged
  against); :func:`ekf`, :func:`ukf`,
  :func:`rts_smoother`: the Kalman baselines on the same model (the filter
  core lives in the base package: :mod:`pendulum_rig.statespace`,
  :mod:`pendulum_rig.kalman`, re-exported here).
* :func:`rig_model`: the rig seen through its slider marker, from a
  calibration (its process-noise level: :func:`identification.process_noise`,
  maximum likelihood on the calibration trials, run by ``identify``).
* :func:`accuracy_report`, :func:`plot_accuracy`: accuracy against an
  encoder or the pendulum marker (paper Eq. 12, Figs. 6-9).
* Per frame, an :class:`EstimateResult` names the solver status
  (``frame_status`` into ``status_names``, :class:`~pendulum_rig.status.Status`
  values; a convergence at the first attempt is written ``ok``) and marks outlier
  measurements (``outlier``, :data:`mhe.result.OUTLIER_WEIGHT`); :func:`estimate`
  raises :class:`EstimationError` when there is no usable result.
  :func:`corrupt_marker`: seeded ghost markers, swaps and jumps for
  robustness checks.
* Trust in the input: :func:`preflight` refuses a trial that does not fit the
  calibration before any work (units, a moved rig, another rig, the rate);
  during estimation every frame's normalised innovation is watched
  (:mod:`mhe._monitor`): gross outliers are left out, a sustained mismatch
  stops the run (:class:`MismatchError`) or is marked.
* Many rigs and logs: :func:`batch` (``pendulum-mhe batch``) identifies every
  rig and estimates all its logs as Dask tasks (one process, a LocalCluster,
  or a cluster's scheduler), resumable, into one results table and an HTML
  report; :func:`study` is a simulation study of accuracy against the rig's
  and cameras' settings (:mod:`mhe.batch`).
"""

import sys as _sys

from pendulum_rig.errors import EstimationError, MismatchError
from pendulum_rig.kalman import FilterResult, ekf, rts_smoother, ukf
from pendulum_rig.statespace import StateSpaceModel, linear_model, rig_model
from pendulum_rig.version import __version__

from .batch import BatchOptions, BatchResult, batch, study
from .corrupt import Corruption, corrupt_marker
from .estimate import METHODS, estimate, estimator_model, reference_angle, write_estimate
from .full_information import full_information
from .horizon import MHEOptions, MovingHorizonEstimator, mhe
from .online import FrameEstimate, LatePolicy, OnlineEstimator, StreamResult, replay, stream
from .plots import plot_accuracy
from .preflight import PreflightReport, preflight
from .report import AccuracyReport, MethodAccuracy, accuracy_report
from .result import EstimateResult
from .smoother import smooth
from .user_estimate import estimate_user, write_user_estimate
from .window import WindowOptions
from .batch import _report as _batch_report, _study as _batch_study
from .online import _lsl as _online_lsl, _stream as _online_stream
from .workflow import parameter_prior_std, report_accuracy

# the modules' paths before mhe.online and mhe.batch (issue 23): `from mhe.stream import LatePolicy`
# and the like still import, the same module objects
_sys.modules.setdefault("mhe.stream", _online_stream)
_sys.modules.setdefault("mhe.lsl", _online_lsl)
_sys.modules.setdefault("mhe.study", _batch_study)
_sys.modules.setdefault("mhe.batch_report", _batch_report)

__all__ = [
    "__version__",
    "estimate", "METHODS", "estimator_model", "reference_angle", "write_estimate",
    "estimate_user", "write_user_estimate",
    "parameter_prior_std", "report_accuracy",
    "MovingHorizonEstimator", "MHEOptions", "WindowOptions", "EstimateResult",
    "EstimationError", "MismatchError",
    "mhe", "smooth", "ekf", "ukf", "rts_smoother", "FilterResult", "full_information",
    "preflight", "PreflightReport",
    "corrupt_marker", "Corruption",
    "accuracy_report", "plot_accuracy", "AccuracyReport", "MethodAccuracy",
    "StateSpaceModel", "rig_model", "linear_model",
    "batch", "study", "BatchOptions", "BatchResult",
    "OnlineEstimator", "FrameEstimate", "stream", "StreamResult", "LatePolicy", "replay",
]
