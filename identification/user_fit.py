"""The joint multiple-shooting fit of a user model over its calibration trials (issue 24, step C).

:func:`fit_user` fits the parameters of a :class:`~pendulum_rig.usermodel.UserModel`
(those with ``fitted=True``; the others held at their guesses) to the markers
of one or more trials, as the built-in rig's joint fit
(:mod:`identification.shooting`) does: multiple shooting with one node per
sample, Bock's condensed Gauss-Newton iteration
(:mod:`identification._condensed`), a continuation on the friction smoothing
``eps``, the marker noise estimated from the residuals, the Gauss-Newton
covariance and 95 % intervals (Wald, or the profile likelihood near a bound).

Example::

    model = load_model("wobbler.py")
    trials = [UserTrial.from_trial(read_trial(f), model) for f in ("swing1.c3d", "swing2.c3d")]
    fit = fit_user(model, trials)
    print(fit.status, fit.to_frame())          # value, std, low, high, fitted, unit per parameter
    fit.interval_95["k"]                       # (low, high), N/m

The pieces: :mod:`identification._user_fit_problem` (variables, kernels,
residuals), :mod:`identification._user_fit_init` (the nodes' start from the
markers), :mod:`identification._user_fit_solve` (the stages, the noise, the
covariance and intervals), :mod:`identification._user_fit_stats` (the
statistics).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from pendulum_rig.errors import DataError, name_list
from pendulum_rig.progress import ProgressOption, Steps, check_progress
from pendulum_rig.status import Status
from pendulum_rig import Trial
from pendulum_rig.usermodel import UserModel

from ._user_fit_init import initial_states
from ._user_fit_problem import UserProblem, choose_user_substeps
from ._user_fit_solve import estimate_sigma, run_fit, uncertainty

__all__ = ["UserTrial", "UserFitOptions", "UserFit", "fit_user"]

log = logging.getLogger(__name__)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)   # arrays: no single truth value (compare them when needed)
class UserTrial:
    """One calibration trial of a user model: its marker trajectories and its known inputs.

    Parameters
    ----------
    name : str
        The trial's name (named in errors and the results).
    time_s : array_like, shape (T,)
        Sample times, s: finite, strictly increasing, ``T >= 3``.
    markers : mapping of str to array_like, shape (T, 3)
        Label -> positions, mm (x, y, z); NaN where the marker is missing.
    inputs : array_like, shape (T, 3 m), optional
        ``[u, u_dot, u_ddot]`` per known input (:attr:`UserModel.input_names`
        order) at each sample, finite; None for a model without inputs.

    Raises
    ------
    DataError
        One line naming the trial and the field: a bad name, times not 1-D,
        not finite or not increasing, no markers, a label not a non-empty
        string, a marker not of shape (T, 3), inputs not (T, k) or not finite.
    """

    name: str
    time_s: np.ndarray
    markers: Mapping[str, np.ndarray]
    inputs: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name):
            raise DataError(None, "trial name", "a non-empty string", repr(self.name))
        where = f"trial {self.name!r}"
        t = np.asarray(self.time_s, dtype=float)
        if t.ndim != 1 or t.size < 3:
            raise DataError(None, f"{where}: time_s", "a 1-D array of at least 3 times (s)", f"shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise DataError(None, f"{where}: time_s", "finite times", f"{int(np.sum(~np.isfinite(t)))} not finite")
        if np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            raise DataError(None, f"{where}: time_s", "strictly increasing times", f"time_s[{i + 1}] <= time_s[{i}]")
        object.__setattr__(self, "time_s", _readonly(t))
        if not isinstance(self.markers, Mapping) or not self.markers:
            raise DataError(None, f"{where}: markers", "a mapping of labels to (T, 3) arrays", "none")
        markers = {}
        for label, value in self.markers.items():
            if not (isinstance(label, str) and label):
                raise DataError(None, f"{where}: markers", "non-empty string labels", repr(label))
            a = np.asarray(value, dtype=float)
            if a.shape != (t.size, 3):
                raise DataError(None, f"{where}: marker {label!r}", f"shape ({t.size}, 3) mm", f"shape {a.shape}")
            markers[label] = _readonly(a)
        object.__setattr__(self, "markers", markers)
        if self.inputs is not None:
            u = np.asarray(self.inputs, dtype=float)
            if u.ndim != 2 or u.shape[0] != t.size:
                raise DataError(None, f"{where}: inputs", f"shape ({t.size}, 3 m)", f"shape {u.shape}")
            if not np.all(np.isfinite(u)):
                raise DataError(None, f"{where}: inputs", "finite values", f"{int(np.sum(~np.isfinite(u)))} not")
            object.__setattr__(self, "inputs", _readonly(u))

    @classmethod
    def from_trial(cls, trial: Trial, model: UserModel, *, name: str | None = None,
                   inputs: ArrayLike | None = None) -> "UserTrial":
        """The model's markers of a :class:`~pendulum_rig.Trial`.

        Parameters
        ----------
        trial : Trial
            Its ``time_s`` and the model's markers (``trial.marker(label)``).
        model : UserModel
        name : str, optional, keyword-only
            Default the trial's name.
        inputs : array_like, shape (T, 3 m), optional, keyword-only
            The known inputs (:class:`UserTrial`).

        Returns
        -------
        UserTrial

        Raises
        ------
        DataError
            The trial without one of the model's markers (naming the trial and the marker).
        """
        label = name if name is not None else getattr(trial, "name", "trial")
        missing = [m for m in model.markers if m not in trial.markers]
        if missing:
            raise DataError(getattr(trial, "source", None), f"trial {label!r}: marker {missing[0]!r}",
                            f"the model's markers ({name_list(model.markers)})",
                            f"only {name_list(trial.markers)}")
        return cls(name=label, time_s=trial.time_s, markers={m: trial.marker(m) for m in model.markers},
                   inputs=None if inputs is None else np.asarray(inputs, dtype=float))


def _positive(name: str, value: object, *, integer: bool = False) -> None:
    ok = not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
    if not (ok and math.isfinite(float(value)) and float(value) > 0):  # type: ignore[arg-type]
        raise DataError(None, f"UserFitOptions.{name}", "a positive integer" if integer else "a positive number",
                        repr(value))


@dataclass(frozen=True)
class UserFitOptions:
    """Options of :func:`fit_user`.

    Parameters
    ----------
    eps_schedule : tuple of float, default (1e-2, 3e-3, 1e-3), keyword-only
        The friction smoothing's continuation: positive, decreasing; each stage
        warm-started from the last (a model without Coulomb terms: one stage).
    loss : {"huber", "quadratic"}, default "huber", keyword-only
    huber_delta : float, default 3.0, keyword-only
        Huber's threshold in units of the marker noise.
    substeps : int or "auto", default "auto", keyword-only
        RK4 sub-steps per sample; "auto": enough for the fastest mode of the
        model at the guesses (:func:`identification._user_fit_problem.choose_user_substeps`).
    max_iter : int, default 50, keyword-only
        Gauss-Newton iterations per stage.
    step_tol : float, default 1e-3, keyword-only
        Convergence: the step changes the residuals by at most this (noise units).
    constr_tol : float, default 1e-8, keyword-only
        Convergence: the largest continuity defect (states over their ``x_scale``).
    profile : bool, default True, keyword-only
        Profile-likelihood intervals near a bound (False: Wald's, clipped, everywhere).
    compile : bool, default True, keyword-only
        C-compile the kernels (cached on disk; without a compiler they run interpreted).

    Raises
    ------
    DataError
        An unknown or bad value, naming the field.
    """

    _: KW_ONLY
    eps_schedule: tuple[float, ...] = (1e-2, 3e-3, 1e-3)
    loss: Literal["huber", "quadratic"] = "huber"
    huber_delta: float = 3.0
    substeps: int | Literal["auto"] = "auto"
    max_iter: int = 50
    step_tol: float = 1e-3
    constr_tol: float = 1e-8
    profile: bool = True
    compile: bool = True

    def __post_init__(self) -> None:
        eps = self.eps_schedule
        if not (isinstance(eps, (tuple, list)) and eps):
            raise DataError(None, "UserFitOptions.eps_schedule", "a tuple of positive numbers", repr(eps))
        for v in eps:
            _positive("eps_schedule", v)
        if any(b >= a for a, b in zip(eps, eps[1:], strict=False)):
            raise DataError(None, "UserFitOptions.eps_schedule", "decreasing values", repr(eps))
        object.__setattr__(self, "eps_schedule", tuple(float(v) for v in eps))
        if self.loss not in ("huber", "quadratic"):
            raise DataError(None, "UserFitOptions.loss", "'huber' or 'quadratic'", repr(self.loss))
        _positive("huber_delta", self.huber_delta)
        if self.substeps != "auto":
            _positive("substeps", self.substeps, integer=True)
        _positive("max_iter", self.max_iter, integer=True)
        _positive("step_tol", self.step_tol)
        _positive("constr_tol", self.constr_tol)
        for name in ("profile", "compile"):
            if not isinstance(getattr(self, name), bool):
                raise DataError(None, f"UserFitOptions.{name}", "True or False", repr(getattr(self, name)))


@dataclass(frozen=True, eq=False)
class UserFit:
    """The outcome of :func:`fit_user`.

    Parameters
    ----------
    model : str
        The model's name.
    parameters : dict of str to float
        Every parameter (the fitted ones' estimates, the others' guesses), the model's units.
    std : dict of str to float
        The fitted parameters' standard deviations (NaN where the covariance is singular).
    covariance : (tuple of str, ndarray)
        The fitted parameters' names and their covariance matrix (n_fitted, n_fitted), model units.
    interval_95 : dict of str to (float, float)
        95 % interval of every fitted parameter: Wald ``value +- 1.96 std``
        clipped to the bounds, or the profile likelihood's ends for a parameter
        at or within 2 std of a bound (``(bound, high)`` at the bound); NaN
        ends where the std is NaN.
    status : Status
        The fit's solver status (``status.success`` False: the fit failed, its values are the last iterate).
    warnings : tuple of str
        Identifiability (parameters the trials cannot separate), parameters at a bound, stages not converged.
    marker_sigma_mm : dict of str to float
        The marker noise per coordinate (:attr:`UserModel.output_names`), mm: the residuals' RMS.
    residual_rms_mm : dict of str to float
        Per trial, the RMS of its marker residuals over every tracked coordinate, mm.
    trial_states : dict of str to ndarray
        Per trial, the fitted states (T, 2 n) at its samples (:attr:`UserModel.state_names` order).
    iterations : int
        Gauss-Newton iterations in all the stages (profile refits not counted).
    wall_s : float
        Wall time of the fit, s.
    units : dict of str to str
        Each parameter's unit.
    substeps : int
        RK4 sub-steps per sample used.
    """

    model: str
    parameters: dict[str, float]
    std: dict[str, float]
    covariance: tuple[tuple[str, ...], np.ndarray]
    interval_95: dict[str, tuple[float, float]]
    status: Status
    warnings: tuple[str, ...]
    marker_sigma_mm: dict[str, float]
    residual_rms_mm: dict[str, float]
    trial_states: dict[str, np.ndarray]
    iterations: int
    wall_s: float
    units: dict[str, str]
    substeps: int

    def to_frame(self) -> pd.DataFrame:
        """One row per parameter.

        Returns
        -------
        pandas.DataFrame
            Indexed by the parameter's name: ``value``, ``std``, ``low``, ``high``
            (the 95 % interval; NaN for a parameter not fitted), ``fitted``, ``unit``.
        """
        rows = []
        for name, value in self.parameters.items():
            low, high = self.interval_95.get(name, (math.nan, math.nan))
            rows.append({"parameter": name, "value": value, "std": self.std.get(name, math.nan), "low": low,
                         "high": high, "fitted": name in self.std, "unit": self.units[name]})
        return pd.DataFrame(rows).set_index("parameter")


def _check_trials(model: UserModel, trials: object) -> list[UserTrial]:
    if isinstance(trials, UserTrial):
        trials = [trials]
    if not isinstance(trials, Sequence) or isinstance(trials, str) or not trials:
        raise DataError(model.source, "trials", "a non-empty sequence of UserTrial", type(trials).__name__)
    names: set[str] = set()
    m3 = len(model.input_names)
    for k, t in enumerate(trials):
        if not isinstance(t, UserTrial):
            raise DataError(model.source, f"trials[{k}]", "a UserTrial", type(t).__name__)
        if t.name in names:
            raise DataError(model.source, f"trial {t.name!r}", "a name used once", "used twice")
        names.add(t.name)
        missing = [m for m in model.markers if m not in t.markers]
        if missing:
            raise DataError(model.source, f"trial {t.name!r}: marker {missing[0]!r}",
                            f"the model's markers ({name_list(model.markers)})", f"only {name_list(t.markers)}")
        if m3 and (t.inputs is None or t.inputs.shape[1] != m3):
            raise DataError(model.source, f"trial {t.name!r}: inputs", f"{m3} columns ({name_list(model.input_names)})",
                            "none" if t.inputs is None else f"{t.inputs.shape[1]} columns")
        if not m3 and t.inputs is not None:
            raise DataError(model.source, f"trial {t.name!r}: inputs", "None (the model has no known inputs)",
                            f"{t.inputs.shape[1]} columns")
    return list(trials)


def _start(model: UserModel, trials: list[UserTrial], options: UserFitOptions,
           schedule: tuple[float, ...]) -> tuple[UserProblem, np.ndarray]:
    """The problem and its start: the nodes from the markers, the parameters at their guesses."""
    states = []
    for t in trials:
        Y = np.column_stack([t.markers[m] for m in model.markers])
        X = initial_states(model, t.time_s, Y)
        if not np.all(np.isfinite(X)):
            raise DataError(model.source, f"trial {t.name!r}", "markers the model's coordinates can be found from",
                            "non-finite coordinates at the start")
        states.append(X)
    if options.substeps == "auto":
        rate = max(1.0 / float(np.median(np.diff(t.time_s))) for t in trials)
        rows = np.vstack([model.x_initial] + [X[:: max(1, len(X) // 20)] for X in states])
        substeps = choose_user_substeps(model, rows, rate, min(schedule))
    else:
        substeps = int(options.substeps)
    problem = UserProblem(model, trials, substeps=substeps, compile_c=options.compile)
    x0 = problem.vector(np.zeros(problem.nh), states)
    bad = problem.bad_trial(x0)
    if bad is not None:
        raise DataError(model.source, f"trial {bad!r}", "finite residuals and dynamics at the start (the guesses "
                        "and the nodes from the markers)", "NaN or Inf")
    return problem, x0


def fit_user(model: UserModel, trials: Sequence[UserTrial], *, options: UserFitOptions = UserFitOptions(),
             progress: ProgressOption = None) -> UserFit:
    """Fit a user model's parameters to its calibration trials by joint multiple shooting.

    One shooting node per sample (the states scaled by :attr:`UserModel.x_scale`,
    the fitted parameters by their guesses), the residuals each marker
    coordinate over its noise, the continuity of each trial's RK4 samples
    (known inputs interpolated linearly between the samples) as constraints,
    the parameters within the model's bounds, the fixed parameters at their
    guesses. The nodes start from the markers (:mod:`identification._user_fit_init`);
    the fit runs the eps continuation at a first noise level of 1 mm, estimates
    the noise per coordinate from the residuals and refits once
    (:mod:`identification._user_fit_solve`). Progress: lines to logging
    (``identification.user_fit``, INFO: each Gauss-Newton iteration, each
    stage's end, the noise, the profile intervals) and `progress` (a
    :class:`pendulum_rig.progress.Steps` bar over the stages where a person watches).

    Parameters
    ----------
    model : UserModel
    trials : sequence of UserTrial
        Each with the model's markers (and its inputs, for a model with known inputs).
    options : UserFitOptions, keyword-only
    progress : callable, bool or None, keyword-only
        :data:`pendulum_rig.progress.ProgressOption`.

    Returns
    -------
    UserFit
        Its ``status`` says whether the fit converged (a failure is never a silent success).

    Raises
    ------
    DataError
        One line naming the item: not a UserModel, no trials, a trial without
        one of the model's markers or its inputs, bad options, NaN or Inf at
        the start (naming the trial).
    """
    t0 = time.perf_counter()
    if not isinstance(model, UserModel):
        raise DataError(None, "model", "a UserModel", type(model).__name__)
    if not isinstance(options, UserFitOptions):
        raise DataError(model.source, "options", "a UserFitOptions", type(options).__name__)
    progress = check_progress(progress)
    trial_list = _check_trials(model, trials)
    schedule = options.eps_schedule if model.coulomb else options.eps_schedule[-1:]
    names = [f"eps {e:g}" for e in schedule] + ["noise", "intervals"]
    with Steps(progress, "fit_user", ["initialise"] + names, logger=log) as steps:
        steps.step("initialise")
        problem, x0 = _start(model, trial_list, options, schedule)
        steps.say(f"fit_user {model.name}: {len(trial_list)} trial(s), {problem.nh} fitted parameters, "
                  f"{problem.substeps} RK4 sub-steps per sample")
        run = run_fit(problem, x0, schedule, options, steps)
        unc = uncertainty(problem, run, options, steps)
    return _result(model, problem, run, unc, time.perf_counter() - t0)


def _result(model: UserModel, problem: UserProblem, run: Any, unc: Any, wall_s: float) -> UserFit:
    x = run.x
    p = problem.parameters(x)
    fitted = [model.parameters[i].name for i in problem.fitted]
    sigma = estimate_sigma(problem, x)
    resid = problem.residual_mm(x)
    rms = {lay["name"]: float(np.sqrt(np.nanmean(R * R))) for lay, R in zip(problem.layout, resid, strict=True)}
    states = {}
    for lay in problem.layout:
        X = problem.nodes(x, lay).copy()
        X.flags.writeable = False
        states[lay["name"]] = X
    cov = unc.cov.copy()
    cov.flags.writeable = False
    return UserFit(
        model=model.name, parameters={n: float(v) for n, v in zip(model.parameter_names, p, strict=True)},
        std={n: float(s) for n, s in zip(fitted, unc.std, strict=True)}, covariance=(tuple(fitted), cov),
        interval_95={n: (float(a), float(b)) for n, a, b in zip(fitted, unc.low, unc.high, strict=True)},
        status=run.status, warnings=tuple(run.notes + unc.warnings),
        marker_sigma_mm={n: float(s) for n, s in zip(model.output_names, sigma, strict=True)},
        residual_rms_mm=rms, trial_states=states, iterations=run.iterations, wall_s=float(wall_s),
        units={q.name: q.unit for q in model.parameters}, substeps=problem.substeps)
