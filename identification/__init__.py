"""identification: batch parameter identification of the pendulum-slider rig.

* :func:`identify`: one verb from a rig manifest to a :class:`Calibration`,
  by the paper's backbone procedure (``method="classical"``) or the joint
  multiple-shooting fit over all calibration trials (``method="shooting"``).
* Backbone curves of free decays (paper Eqs. 1-2, Feldman's FREEVIB):
  :func:`peak_backbone`, :func:`hilbert_backbone` and their fits (:mod:`.damping`),
  drawn by :func:`plot_backbone` (:mod:`.plots`).
* The geometric calibration from the markers: :func:`calibrate_geometry`.
* A :class:`Calibration`'s typed parts: :class:`FitInfo`, :class:`EncoderAlignment`
  (the reference channel against the markers), :class:`ProcessNoise` (the
  estimators' process-noise level, chosen by :func:`identification.process_noise`).
* A user model's joint fit over its trials: :func:`fit_user` (:class:`UserTrial`,
  :class:`UserFitOptions`, :class:`UserFit`; :mod:`.user_fit`), its calibration on disk:
  :class:`UserCalibration`, :func:`read_user_calibration` (:mod:`.user_calibration`).
"""

from pendulum_rig.errors import FitError

from .backbone import Backbone, hilbert_backbone, peak_backbone, three_period_frequency
from .classical import classical_calibration
from .damping import fit_coulomb_damping, fit_coulomb_decay, fit_log_decrement, fit_quadratic_damping, fit_softening
from .geometric import EncoderAlignment, GeometricCalibration, calibrate_geometry
from .identify import METHODS, identify
from .noise import process_noise
from .noise_level import ProcessNoise
from .plots import plot_backbone
from .result import Calibration, FitInfo, compare_calibrations, read_calibration
from .shooting import ShootingOptions
from .user_fit import UserFit, UserFitOptions, UserTrial, fit_user
from .user_calibration import UserCalibration, read_user_calibration, user_trial, user_trials
from .user_noise import user_process_noise

__all__ = [
    "identify", "METHODS", "process_noise", "ShootingOptions", "FitError",
    "Calibration", "FitInfo", "ProcessNoise", "EncoderAlignment", "read_calibration", "compare_calibrations",
    "classical_calibration", "GeometricCalibration", "calibrate_geometry",
    "Backbone", "peak_backbone", "hilbert_backbone", "three_period_frequency", "fit_softening",
    "fit_log_decrement", "fit_quadratic_damping", "fit_coulomb_damping", "fit_coulomb_decay", "plot_backbone",
    "fit_user", "UserTrial", "UserFitOptions", "UserFit",
    "UserCalibration", "read_user_calibration", "user_trial", "user_trials", "user_process_noise",
]
