"""Estimation on a user-model rig (issue 24, step E): :func:`estimate_user`, :func:`write_user_estimate`.

A user calibration (:class:`identification.UserCalibration`) names its model
file; the estimators run on :func:`pendulum_rig.user_state_space` of that model
at the calibrated parameters, the calibration's marker noise and its
process-noise level (:func:`identification.user_process_noise`). The prior
is the trial's first frames' inverse kinematics with a generous std
(:func:`identification.user_noise.user_prior`: 3 typical sizes on each
coordinate, 30 per s on its rate). Missing marker frames (NaN) are the
estimators' masks. A model with known inputs is refused (known inputs: next
step).

Example::

    cal = read_user_calibration("wobble/calibration.json")
    res = estimate_user("wobble/log.c3d", cal, method="mhe")
    write_user_estimate(res, "estimate.csv")
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from identification import UserCalibration, read_user_calibration
from identification.user_noise import calibrated_model, user_estimator_model, user_prior, user_process_noise
from pendulum_rig import Trial, read_trial
from pendulum_rig.atomic import atomic_file
from pendulum_rig.errors import DataError, name_list
from pendulum_rig.kalman import FilterResult, ekf, ukf
from pendulum_rig.progress import ProgressOption
from pendulum_rig.user_manifest import UserRig, read_user_rig
from pendulum_rig.usermodel import UserModel, load_model

from .horizon import MHEOptions, MovingHorizonEstimator
from .result import EstimateResult
from .smoother import smooth

__all__ = ["estimate_user", "write_user_estimate", "user_csv_frame", "USER_METHODS"]

#: The methods of :func:`estimate_user`.
USER_METHODS = ("mhe", "ekf", "ukf", "smoother")


def _model(calibration: UserCalibration) -> UserModel:
    model = load_model(calibration.model_file, name=calibration.model_object)
    if model.inputs:
        raise DataError(calibration.model_file, "inputs", "a model without known inputs (known inputs: next step)",
                        name_list(i.name for i in model.inputs))
    return model


def _q(model: UserModel, calibration: UserCalibration, rig: UserRig | None, progress: ProgressOption,
       where: Path | None) -> np.ndarray:
    if calibration.process_q is None and rig is not None:
        calibration = user_process_noise(calibration, rig, progress=progress)
    if calibration.process_q is None:
        raise DataError(where, "process_q", "a process-noise level (`pendulum-mhe identify` on the "
                        "user-model rig chooses it), or a rig (--rig) whose calibration trials choose it", "none")
    names = [c.name for c in model.state_coordinates]
    missing = [n for n in names if n not in calibration.process_q]
    if missing:
        raise DataError(where, "process_q", f"one level per coordinate ({name_list(names)})",
                        f"none for {missing[0]}")
    return np.array([calibration.process_q[n] for n in names])


def _markers(trial: Trial, model: UserModel) -> np.ndarray:
    for m in model.markers:
        if m not in trial.marker_names:
            raise DataError(trial.source, f"marker {m!r}", f"the model's markers ({name_list(model.markers)})",
                            f"missing (the trial has {name_list(trial.marker_names)})")
    return np.hstack([np.asarray(trial.marker(m), dtype=float) for m in model.markers])


def _from_filter(fr: FilterResult, method: str, info: dict[str, Any]) -> EstimateResult:
    t = fr.time_s
    return EstimateResult(time_s=t, x=fr.x, x_std=fr.std, state_names=fr.state_names, method=method,
                          step_s=fr.step_s, iterations=np.zeros(t.size, dtype=int),
                          outlier=np.zeros(t.size, bool) if fr.gated is None else fr.gated,
                          info={**info, "loglik": fr.loglik}, nis=fr.nis)


def estimate_user(trial: Trial | str | os.PathLike[str], calibration: UserCalibration | str | os.PathLike[str], *,
                  method: str = "mhe", rig: UserRig | str | os.PathLike[str] | None = None,
                  options: MHEOptions | None = None, progress: ProgressOption = None) -> EstimateResult:
    """Estimate a user model's states at every frame of a trial.

    Parameters
    ----------
    trial : Trial or path
        The log (C3D, CSV or TRC); it must have every marker of the model.
    calibration : UserCalibration or path
        A user calibration (:func:`identification.read_user_calibration`) with a process-noise level.
    method : {"mhe", "ekf", "ukf", "smoother"}, default "mhe", keyword-only
    rig : UserRig or path, optional, keyword-only
        When the calibration has no process-noise level: its calibration trials choose one
        (:func:`identification.user_process_noise`).
    options : MHEOptions, optional, keyword-only
        The MHE's (default ``MHEOptions()``, a horizon of 20 samples); the smoother takes its loss.
    progress : callable(str), bool or None, default None, keyword-only
        :data:`pendulum_rig.progress.ProgressOption`.

    Returns
    -------
    EstimateResult
        ``state_names`` the model's (rigid coordinates first), ``info`` with the model, ``q`` and ``sigma_mm``.

    Raises
    ------
    DataError
        One line: an unknown method, a model with known inputs, no process-noise level, a missing marker.
    """
    if method not in USER_METHODS:
        raise DataError(None, "method", f"one of {USER_METHODS}", repr(method))
    cal = calibration if isinstance(calibration, UserCalibration) else read_user_calibration(calibration)
    model = _model(cal)
    rig_ = rig if isinstance(rig, UserRig) or rig is None else read_user_rig(rig)
    q = _q(model, cal, rig_, progress, None if isinstance(calibration, UserCalibration) else Path(calibration))
    tr = trial if isinstance(trial, Trial) else read_trial(trial)
    Y = _markers(tr, model)
    t = np.asarray(tr.time_s, dtype=float)
    ss = user_estimator_model(model, cal, q)
    x0, P0 = user_prior(calibrated_model(model, cal.parameters), t, Y)
    info = {"model": model.name, "q": q.tolist(), "sigma_mm": ss.sigma.tolist(), "x0": x0.tolist()}
    if method == "mhe":
        est = MovingHorizonEstimator(ss, options=options if options is not None else MHEOptions())
        res = est.run(t, Y, x0=x0, P0=P0, progress=progress)
        return dataclasses.replace(res, info={**res.info, **info})
    if method in ("ekf", "ukf"):
        return _from_filter((ekf if method == "ekf" else ukf)(ss, t, Y, x0=x0, P0=P0, progress=progress), method,
                            info)
    fr = ekf(ss, t, Y, x0=x0, P0=P0, progress=False)
    gated = np.zeros(t.size, bool) if fr.gated is None else fr.gated
    kw: dict[str, Any] = ({} if options is None else
                          {"loss": options.window.loss, "huber_delta": options.window.huber_delta})
    res = smooth(ss, t, np.where(gated[:, None], np.nan, Y), x0=x0, P0=P0, initial=fr.x, progress=progress, **kw)
    return dataclasses.replace(res, outlier=res.outlier | gated, info={**res.info, **info})


def user_csv_frame(result: EstimateResult) -> pd.DataFrame:
    """A user estimate's table: ``time_s``, each state, each state's ``<name>_std``, ``status``.

    Parameters
    ----------
    result : EstimateResult
        Of :func:`estimate_user`.

    Returns
    -------
    pandas.DataFrame
    """
    d: dict[str, Any] = {"time_s": result.time_s}
    for i, n in enumerate(result.state_names):
        d[n] = result.x[:, i]
    for i, n in enumerate(result.state_names):
        d[f"{n}_std"] = result.x_std[:, i]
    d["status"] = result.status_text()
    return pd.DataFrame(d)


def write_user_estimate(result: EstimateResult, path: str | os.PathLike[str]) -> Path:
    """Write a user estimate's ``estimate.csv`` (:func:`user_csv_frame`) atomically.

    Parameters
    ----------
    result : EstimateResult
    path : str or Path
        A ``.csv`` file; its directory must exist.

    Returns
    -------
    Path
    """
    path = Path(path)
    if path.suffix.lower() != ".csv":
        raise DataError(path, "suffix", "'.csv' (a user model's estimate)", repr(path.suffix))
    with atomic_file(path, "w") as f:
        f.write(user_csv_frame(result).to_csv(index=False, float_format="%.17g"))
    return path
