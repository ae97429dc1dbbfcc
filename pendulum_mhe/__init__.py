"""pendulum-mhe: rigid-body motion from markers on an elastic appendage.

The one import for users. A compound pendulum carries a spring-loaded
slider; a camera system tracks a marker on the slider, and a nonlinear
physical model recovers the pendulum angle theta(t) that the marker only
shows indirectly. The three verbs::

    import pendulum_mhe as pm

    rig = pm.read_rig(pm.sample_path("rig.toml"))      # a rig manifest: markers, encoder, trials
    cal = pm.identify(rig)                               # parameters from the calibration trials
    res = pm.estimate(pm.sample_path("coupled_holdout.c3d"), cal, rig=rig)   # theta(t) by the MHE
    res.to_frame()                                       # one row per frame, time_s first

(``identify`` and ``estimate`` take paths or loaded objects.)

* Trials and rigs (:mod:`pendulum_rig`): :func:`read_trial` (C3D, tidy CSV,
  Vicon Nexus CSV, OpenSim TRC), :func:`read_rig`, :func:`simulate_rig` (a
  synthetic rig with known parameters), :func:`sample_path` (the sample rig
  installed with the package).
* Identification (:mod:`identification`): :func:`identify` ->
  :class:`Calibration` (``write_json``; :func:`read_calibration`).
* Estimation (:mod:`mhe`): :func:`estimate` by any of :data:`METHODS`
  -> :class:`EstimateResult`; :func:`write_estimate` (``.csv`` or OpenSim
  ``.mot``); :func:`preflight`; :func:`report_accuracy` against an encoder;
  :class:`OnlineEstimator` one frame at a time.
* Extras: :func:`batch` and :func:`study` need ``pendulum-mhe[batch]``,
  :func:`stream` and :func:`replay` need ``pendulum-mhe[lsl]``; without them
  they raise :class:`MissingExtraError` naming the ``pip install``.
* ``python -m pendulum_mhe`` is the ``pendulum-mhe`` command line
  (:func:`mhe.cli.main`).

The implementation lives in three packages, each importing only those
before it: ``pendulum_rig`` (model, geometry, trials, the filter core),
``identification`` and ``mhe``; their ``__init__`` modules are their own
public surfaces, for the finer tools.
"""

from identification import (
    Calibration,
    FitError,
    ShootingOptions,
    compare_calibrations,
    identify,
    process_noise,
    read_calibration,
)
from mhe import (
    METHODS,
    AccuracyReport,
    BatchOptions,
    BatchResult,
    EstimateResult,
    EstimationError,
    FrameEstimate,
    MHEOptions,
    MismatchError,
    MovingHorizonEstimator,
    OnlineEstimator,
    PreflightReport,
    StreamResult,
    WindowOptions,
    accuracy_report,
    batch,
    estimate,
    plot_accuracy,
    preflight,
    replay,
    report_accuracy,
    stream,
    study,
    write_estimate,
)
from pendulum_rig import (
    DataError,
    PendulumMHEError,
    PhysicalParameters,
    Rig,
    SolverError,
    Status,
    SynthOptions,
    Trial,
    read_rig,
    read_trial,
    simulate_rig,
    write_c3d,
    write_csv,
    write_trc,
)
from pendulum_rig.errors import MissingExtraError
from pendulum_rig.sample import sample_dir, sample_path
from pendulum_rig.version import __version__

__all__ = [
    "__version__",
    # trials, rigs, the sample
    "read_trial", "read_rig", "Trial", "Rig", "write_c3d", "write_csv", "write_trc", "simulate_rig",
    "SynthOptions", "PhysicalParameters", "sample_path", "sample_dir",
    # identification
    "identify", "Calibration", "read_calibration", "compare_calibrations", "ShootingOptions", "process_noise",
    # estimation
    "estimate", "METHODS", "EstimateResult", "write_estimate", "MHEOptions", "WindowOptions",
    "MovingHorizonEstimator", "preflight", "PreflightReport", "report_accuracy", "accuracy_report",
    "AccuracyReport", "plot_accuracy", "OnlineEstimator", "FrameEstimate",
    # the extras
    "batch", "study", "BatchOptions", "BatchResult", "stream", "StreamResult", "replay",
    # errors and statuses
    "PendulumMHEError", "DataError", "MismatchError", "SolverError", "FitError", "EstimationError",
    "MissingExtraError", "Status",
]
