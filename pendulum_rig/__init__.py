"""pendulum_rig: the shared base of pendulum-mhe.

The physical model of the pendulum-slider rig (paper Eqs. 3-13 as corrected
in MODEL.md), its parameters, the marker geometry, motion-capture trials and
rig manifests, and synthetic rigs with known parameters. ``identification``
and ``mhe`` both build on this package; it imports neither.
"""

from .errors import (DataError, EstimationError, FitError, MismatchError, MissingExtraError, PendulumMHEError,
                     SolverError)
from .status import Outcome, Status
from .params import (
    PARAMETER_NAMES,
    PRESETS,
    NondimensionalParameters,
    PhysicalParameters,
    load_parameters,
    paper_nondimensional,
    paper_preset,
)
from .model import MODEL_KINDS, PHYSICAL_NAMES, Model, ModelOptions, build_model
from .geometry import (
    GEOMETRY_NAMES,
    Geometry,
    RodGeometry,
    angle_in_plane,
    fit_circle,
    fit_plane,
    plane_frame,
    project_to_plane,
    slider_angle,
    slider_states,
)
from .gaps import fill_gaps
from .trial import Trial, read_trial, write_c3d, write_csv
from .trc import read_trc, write_trc
from .mot import read_mot, write_mot
from .manifest import TRIAL_KINDS, Known, Rig, TrialEntry, read_rig
from .nonsmooth import simulate_nonsmooth
from .synth import SynthOptions, TrialSpec, simulate_rig
from .statespace import StateSpaceModel, linear_model, rig_model
from .usermodel import Coordinate, Coulomb, Input, Parameter, UserModel, load_model, user_state_space
from .usersim import UserSimResult, simulate_user, write_user_trial
from .user_manifest import UserRig, UserTrialEntry, manifest_kind, read_user_rig
from .kalman import FilterResult, ekf, rts_smoother, ukf
from .sample import sample_dir, sample_path
from .version import __version__

__all__ = [
    "__version__",
    "PendulumMHEError", "DataError", "MismatchError", "SolverError", "FitError", "EstimationError", "MissingExtraError",
    "Status", "Outcome",
    "PARAMETER_NAMES", "PRESETS", "NondimensionalParameters", "PhysicalParameters", "load_parameters",
    "paper_nondimensional", "paper_preset",
    "MODEL_KINDS", "PHYSICAL_NAMES", "Model", "ModelOptions", "build_model",
    "GEOMETRY_NAMES", "Geometry", "RodGeometry", "angle_in_plane", "fit_circle", "fit_plane", "plane_frame",
    "project_to_plane", "slider_angle", "slider_states", "fill_gaps",
    "Trial", "read_trial", "write_c3d", "write_csv", "read_trc", "write_trc",
    "read_mot", "write_mot",
    "TRIAL_KINDS", "Known", "Rig", "TrialEntry", "read_rig",
    "simulate_nonsmooth",
    "SynthOptions", "TrialSpec", "simulate_rig",
    "StateSpaceModel", "rig_model", "linear_model",
    "Coordinate", "Parameter", "Input", "Coulomb", "UserModel", "load_model", "user_state_space",
    "UserSimResult", "simulate_user", "write_user_trial",
    "UserRig", "UserTrialEntry", "read_user_rig", "manifest_kind",
    "ekf", "ukf", "rts_smoother", "FilterResult",
    "sample_path", "sample_dir",
]
