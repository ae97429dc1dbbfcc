"""The process-noise level of a user model's calibration (issue 24, step E): :func:`user_process_noise`.

As :func:`identification.process_noise` for the built-in rig: one spectral
density per coordinate (the white acceleration disturbance on its
``q_ddot``, the coordinate's unit s^-1.5), chosen by **maximum EKF
innovation likelihood** (:func:`identification.noise.likelihood`) on the
rig's calibration trials by coordinate-wise bounded Brent searches in
``log q`` (two sweeps). Each coordinate's bounds are :data:`USER_Q_BOUNDS`
times its ``scale`` (its typical size): 1e-2 to 1e3 typical sizes per
s^1.5 (the wobbler's theta, scale 0.1 rad: 1e-3 to 100 rad s^-1.5; its
spring, scale 1 mm: 1e-5 to 1 m s^-1.5), wide enough for a model off by
far more than its scale each second. Clean data drive ``q`` to the floor;
the floor is not lower because below it the filters trust the model past
its RK4 steps and its fitted parameters' error: on the wobbler (0.2 mm
noise) a floor of 1e-3 typical sizes left the MHE's theta within 3 std on
only 73 % of the frames (100 % at 1e-2, tests/test_user_estimate.py).

Each trial's prior is its first frames' states (:func:`initial_states`:
inverse kinematics and smoothed differences at the calibrated parameters)
with the generous std of :func:`user_prior`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from pendulum_rig.errors import DataError
from pendulum_rig.progress import ProgressOption, check_progress, line_sink
from pendulum_rig.statespace import StateSpaceModel
from pendulum_rig.user_manifest import UserRig
from pendulum_rig.usermodel import UserModel, user_state_space

from ._user_fit_init import initial_states
from .noise import MAX_FRAMES, _edge_minimum, likelihood
from .user_calibration import UserCalibration, user_trials

__all__ = ["user_process_noise", "user_prior", "user_estimator_model", "calibrated_model", "USER_Q_BOUNDS",
           "USER_RULE", "PRIOR_FRAMES", "PRIOR_STD"]

log = logging.getLogger(__name__)

#: Search bounds of each coordinate's q, in typical sizes (the coordinate's ``scale``) per s^1.5.
USER_Q_BOUNDS = (1e-2, 1e3)
#: The rule as written into the user calibration.
USER_RULE = "maximum EKF innovation likelihood on the calibration trials"
#: Frames whose inverse kinematics give the prior's mean (0.25 s at 100 Hz).
PRIOR_FRAMES = 25
#: The prior's std in typical sizes: ``PRIOR_STD[0] * scale`` on each coordinate, ``PRIOR_STD[1] * scale`` per s
#: on its rate (the first frame's inverse kinematics are within the marker noise, the smoothed differences
#: within a few; this leaves the filters free to correct both).
PRIOR_STD = (3.0, 30.0)


def calibrated_model(model: UserModel, parameters: dict[str, float]) -> UserModel:
    """`model` with its parameters' guesses at `parameters` (where the inverse kinematics are computed).

    Parameters
    ----------
    model : UserModel
    parameters : dict of str to float

    Returns
    -------
    UserModel
    """
    ps = tuple(dataclasses.replace(p, guess=float(parameters[p.name])) if p.name in parameters else p
               for p in model.parameters)
    return dataclasses.replace(model, parameters=ps)


def user_prior(model: UserModel, time_s: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prior ``(x0, P0)`` of a trial: :func:`initial_states` on its first :data:`PRIOR_FRAMES` frames.

    Parameters
    ----------
    model : UserModel
        At the calibrated parameters (:func:`calibrated_model`).
    time_s : ndarray, shape (T,)
    Y : ndarray, shape (T, ny)
        Markers, mm, in the model's output order.

    Returns
    -------
    x0 : ndarray, shape (nx,)
    P0 : ndarray, shape (nx, nx)
        Diagonal, :data:`PRIOR_STD` typical sizes.
    """
    n = min(PRIOR_FRAMES, time_s.size)
    x0 = initial_states(model, time_s[:n], Y[:n])[0]
    scale = np.array([c.scale for c in model.state_coordinates])
    std = np.empty(2 * scale.size)
    std[0::2], std[1::2] = PRIOR_STD[0] * scale, PRIOR_STD[1] * scale
    return x0, np.diag(std**2)


def user_estimator_model(model: UserModel, calibration: UserCalibration, q: Any) -> StateSpaceModel:
    """The estimators' state-space model of a user calibration at process noise `q`.

    Parameters
    ----------
    model : UserModel
        The calibration's model.
    calibration : UserCalibration
    q : array_like, shape (n_dof,)
        Per coordinate, state order.

    Returns
    -------
    StateSpaceModel
    """
    missing = [n for n in model.output_names if n not in calibration.marker_sigma_mm]
    if missing:
        raise DataError(calibration.model_file, "marker_sigma_mm", "one value per marker coordinate of the model",
                        f"none for {missing[0]}")
    sigma = np.array([calibration.marker_sigma_mm[n] for n in model.output_names])
    return user_state_space(model, q=q, sigma_mm=sigma, parameters=calibration.parameters,
                            substeps=calibration.substeps, eps=calibration.eps)


def user_process_noise(calibration: UserCalibration, rig: UserRig, *, sweeps: int = 2, xatol: float = 0.1,
                       progress: ProgressOption = None) -> UserCalibration:
    """Choose each coordinate's process-noise level by maximum likelihood; the calibration with it.

    Parameters
    ----------
    calibration : UserCalibration
        Of `rig`'s model.
    rig : UserRig
        Its calibration trials set the levels (at most :data:`identification.noise.MAX_FRAMES` frames each).
    sweeps : int, default 2, keyword-only
        Coordinate sweeps.
    xatol : float, default 0.1, keyword-only
        Tolerance of each line search in ``log q``.
    progress : callable(str), bool or None, default None, keyword-only
        A line per sweep (:data:`pendulum_rig.progress.ProgressOption`).

    Returns
    -------
    UserCalibration
        A copy with ``process_q`` (coordinate name -> q) and ``process_q_rule`` (:data:`USER_RULE`).
    """
    say = line_sink(check_progress(progress), log)
    model = rig.model
    if model.inputs:
        raise DataError(rig.path, "inputs", "a model without known inputs (known inputs: next step)",
                        ", ".join(i.name for i in model.inputs))
    trials = user_trials(rig)
    if not trials:
        raise DataError(rig.path, "[[trial]]", "a calibration trial to set the process noise from", "none")
    cmodel = calibrated_model(model, calibration.parameters)
    coords = model.state_coordinates
    scale = np.array([c.scale for c in coords])
    logs: list[tuple[np.ndarray, ...]] = []
    for tr in trials:
        n = min(tr.time_s.size, MAX_FRAMES)
        t = np.asarray(tr.time_s, dtype=float)[:n]
        Y = np.hstack([np.asarray(tr.markers[m], dtype=float)[:n] for m in model.markers])
        logs.append((t, Y, *user_prior(cmodel, t, Y)))
    ss = user_estimator_model(model, calibration, scale)
    bounds = np.log(np.outer(scale, USER_Q_BOUNDS))
    logq = np.log(scale * 1e-1)
    cache: dict[tuple[float, ...], float] = {}

    def ll(lq: np.ndarray) -> float:
        key = tuple(np.round(lq, 6))
        if key not in cache:
            cache[key] = likelihood(ss, logs, np.exp(lq))
        return cache[key]

    for sweep in range(sweeps):
        for j in range(scale.size):
            def neg_ll(v: float, j: int = j) -> float:
                lq = logq.copy()
                lq[j] = v
                return min(-ll(lq), 1e300)
            box = (float(bounds[j][0]), float(bounds[j][1]))
            tol = 3 * xatol if sweep == 0 and sweeps > 1 else xatol
            v = _edge_minimum(neg_ll, box, tol)
            if v is None:
                v = float(minimize_scalar(neg_ll, bounds=box, method="bounded", options={"xatol": tol}).x)
            logq[j] = v
        say(f"  process noise: sweep {sweep + 1}/{sweeps}: " + ", ".join(
            f"q_{c.name} = {math.exp(v):.3g} {c.unit} s^-1.5" for c, v in zip(coords, logq, strict=True))
            + f", loglik = {ll(logq):.1f}")
    q = {c.name: float(math.exp(v)) for c, v in zip(coords, logq, strict=True)}
    return dataclasses.replace(calibration, process_q=q, process_q_rule=USER_RULE)
