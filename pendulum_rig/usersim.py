"""Simulate a :class:`~pendulum_rig.usermodel.UserModel` (issue 24, step B): its exact equations, true stick-slip.

:func:`simulate_user` integrates a user model's Lagrange equations as they are, not the smoothed
``UserModel.ode()`` the estimators use:

* without Coulomb terms, the ODE ``M q_ddot = Q_free`` (the mass matrix solved at every
  evaluation) by scipy's ``DOP853`` with its dense output at the sample times (``eps`` plays no part);
* with Coulomb terms, true stick-slip, event-driven: every term slipping one way or the other
  (the force ``-mu |N| sgn(q_dot)``, no smoothing) or stuck (its coordinate held, the friction the
  force that holds it), each set of modes integrated by ``DOP853`` up to the next stop, breakaway
  or kink of ``|N|``. The normal forces that read the accelerations are solved exactly, together
  with the accelerations and the holding forces, in one linear system (a normal force is affine in
  the accelerations); the algorithm and its guards (Zeno nudge, ``max_events``, event functions
  never sitting at 0, step cap) are those of :mod:`pendulum_rig.nonsmooth`, generalised
  (``pendulum_rig/_usersim_modes.py`` has the details).

Example::

    model = load_model("pendulum_slider.py")
    result = simulate_user(model, np.arange(0, 10, 0.01), x0=[0.6, 0.0, 0.3, 0.0], parameters={"mu": 0.2})
    frame = result.to_frame()                 # time_s, theta_rad, ..., mode_r (+1, -1, 0 stuck)
    write_user_trial(result, model, {"mu": 0.2}, "trial.c3d", noise_mm=0.2, seed=1)   # its markers, a trial

:func:`write_user_trial` writes a simulated trial's markers (the model's ``marker_function``, with
Gaussian noise if asked) through the project's writers (C3D, tidy CSV, TRC by suffix), a file
:func:`~pendulum_rig.trial.read_trial` reads back.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from ._trial_type import Trial
from ._usersim_modes import run_modes, step_frequency
from .c3d import write_c3d
from .csvfiles import write_csv
from .errors import DataError, name_list
from .nonsmooth import check_times
from .trc import write_trc
from .usermodel import UserModel, _parameter_vector

__all__ = ["UserSimResult", "simulate_user", "write_user_trial"]

#: The default absolute tolerance, per state: this fraction of ``rtol`` times the state's typical size
#: (``UserModel.x_scale``), so that a state at 1 % of its typical size is still held to ``rtol``.
_ATOL_OF_SCALE = 1e-2
#: The trial writers by suffix (synth.py's): the markers only, in mm.
_WRITERS: dict[str, Callable[[Trial, Path], Path]] = {".c3d": write_c3d, ".csv": write_csv, ".trc": write_trc}


@dataclass(frozen=True)
class UserSimResult:
    """Output of :func:`simulate_user`.

    Parameters
    ----------
    time_s : ndarray, shape (T,)
        The requested sample times, s.
    x : ndarray, shape (T, 2 n)
        The states at `time_s`, :attr:`UserModel.state_names` order (the coordinates' units and per s).
    state_names : tuple of str
        The columns of `x`.
    coulomb_coordinates : tuple of str
        The coordinate of each Coulomb term (k of them), the columns of `modes` and `coulomb_force`.
    modes : ndarray of int8, shape (T, k)
        Each term's mode at each sample: +1 or -1 slipping (the sign of its velocity), 0 stuck.
    coulomb_force : ndarray, shape (T, k)
        Each term's generalised friction force at each sample (N or N m: the unit of the coordinate's
        force): ``-mu |N| sgn`` while slipping, the holding force while stuck.
    n_events : int
        Stick/slip switches handled (stops and breakaways; the restarts at a normal force's kink not counted).
    """

    time_s: np.ndarray
    x: np.ndarray
    state_names: tuple[str, ...]
    coulomb_coordinates: tuple[str, ...]
    modes: np.ndarray
    coulomb_force: np.ndarray
    n_events: int

    def __post_init__(self) -> None:
        for name in ("time_s", "x", "modes", "coulomb_force"):   # a frozen result: its arrays read-only too
            getattr(self, name).flags.writeable = False

    @property
    def stuck(self) -> np.ndarray:
        """Where each Coulomb term is stuck, bool array of shape (T, k)."""
        return np.asarray(self.modes == 0)

    def to_frame(self) -> pd.DataFrame:
        """The samples as a table.

        Returns
        -------
        pandas.DataFrame
            ``time_s``, the state columns, then per Coulomb term ``mode_<coordinate>``.
        """
        frame = pd.DataFrame(self.x, columns=list(self.state_names))
        frame.insert(0, "time_s", self.time_s)
        for j, name in enumerate(self.coulomb_coordinates):
            frame[f"mode_{name}"] = self.modes[:, j]
        return frame


def _check_x0(model: UserModel, x0: ArrayLike | None) -> np.ndarray:
    if x0 is None:
        return model.x_initial
    x = np.asarray(x0, dtype=float).ravel()
    nx = len(model.state_names)
    if x.size != nx:
        raise DataError(model.source, "x0", f"{nx} values ({name_list(model.state_names)})", f"{x.size} values")
    if not np.all(np.isfinite(x)):
        raise DataError(model.source, "x0", "finite values", repr(x.tolist()))
    return x


def _check_inputs(model: UserModel, inputs: Callable[[float], ArrayLike] | None,
                  t0: float) -> Callable[[float], np.ndarray] | None:
    m3 = len(model.input_names)
    if not model.inputs:
        if inputs is not None:
            raise DataError(model.source, "inputs", "None (the model has no known inputs)", type(inputs).__name__)
        return None
    if inputs is None or not callable(inputs):
        raise DataError(model.source, "inputs", f"a function t -> [{name_list(model.input_names)}] "
                        f"(the model's known inputs {name_list(i.name for i in model.inputs)})",
                        "none" if inputs is None else type(inputs).__name__)

    def u(t: float) -> np.ndarray:
        v = np.asarray(inputs(t), dtype=float).ravel()
        if v.size != m3 or not np.all(np.isfinite(v)):
            raise DataError(model.source, "inputs", f"{m3} finite values ({name_list(model.input_names)}) at "
                            f"every time", f"{v.size} values at t = {t:.9g} s")
        return v

    u(t0)                                 # checked before any work
    return u


def _check_options(model: UserModel, rtol: float, atol: ArrayLike | None, max_events: int) -> np.ndarray:
    if isinstance(rtol, bool) or not (isinstance(rtol, (int, float)) and math.isfinite(rtol) and rtol > 0):
        raise DataError(model.source, "rtol", "a positive finite tolerance", repr(rtol))
    if isinstance(max_events, bool) or not (isinstance(max_events, int) and max_events >= 1):
        raise DataError(model.source, "max_events", "a positive integer", repr(max_events))
    nx = len(model.state_names)
    if atol is None:
        return np.asarray(float(rtol) * _ATOL_OF_SCALE * model.x_scale, dtype=float)
    a = np.asarray(atol, dtype=float)
    a = np.full(nx, float(a)) if a.ndim == 0 else a.ravel()
    if a.size != nx or not np.all(np.isfinite(a) & (a > 0)):
        raise DataError(model.source, "atol", f"a positive tolerance, or {nx} of them (one per state)",
                        repr(np.asarray(atol).tolist()))
    return a


def simulate_user(model: UserModel, time_s: ArrayLike, *, x0: ArrayLike | None = None,
                  parameters: Mapping[str, float] | None = None,
                  inputs: Callable[[float], ArrayLike] | None = None, rtol: float = 1e-10,
                  atol: ArrayLike | None = None, max_events: int = 100_000,
                  max_step: float | None = None) -> UserSimResult:
    """Simulate a user model: its Lagrange equations integrated exactly, Coulomb friction as true stick-slip.

    Parameters
    ----------
    model : UserModel
        At most one Coulomb term per coordinate.
    time_s : array_like, shape (T,)
        Strictly increasing sample times, s (the simulation starts at ``time_s[0]``).
    x0 : array_like, shape (2 n,), optional, keyword-only
        The state at ``time_s[0]`` (:attr:`UserModel.state_names` order); default ``model.x_initial``
        (every coordinate at its ``initial`` value, at rest). A Coulomb coordinate at rest starts
        stuck unless the force it needs exceeds the friction bound.
    parameters : mapping of str to float, optional, keyword-only
        Values of some parameters; the others at their guesses.
    inputs : callable, optional, keyword-only
        ``inputs(t) -> array (3 m,)``: ``[u, u_dot, u_ddot]`` per known input (:attr:`UserModel.input_names`
        order) at time ``t`` (s); required for a model with inputs, None for one without. Smooth in ``t``
        (the integrator's error control assumes it; a kink is best placed at a sample time).
    rtol : float, default 1e-10, keyword-only
        ``solve_ivp``'s relative tolerance.
    atol : float or array_like (2 n,), optional, keyword-only
        ``solve_ivp``'s absolute tolerance per state; default ``rtol * 0.01 * model.x_scale``.
    max_events : int, default 100000, keyword-only
        Cap on the number of terminal events (Zeno guard).
    max_step : float, optional, keyword-only
        A largest step (s) smaller than the default ``0.5 / omega``, ``omega`` the fastest frequency of
        the model linearised at `x0` and at ``model.x_initial`` (events are found between step ends: a
        step must not hold two velocity zeros). Set it for known inputs faster than the model.

    Returns
    -------
    UserSimResult
        States sampled exactly at `time_s` from each segment's dense output, each term's mode and force.

    Raises
    ------
    DataError
        One line naming the item: `model` not a UserModel or with two Coulomb terms on one coordinate,
        `time_s` empty, not finite or not increasing, `x0` of the wrong length or not finite, an unknown
        parameter, `inputs` missing (or given to a model without inputs, or of the wrong size),
        bad tolerances, `max_events` or `max_step`.
    SolverError
        More than `max_events` events (status ``MAX_ITERATIONS``), or the integrator failed (``FAILED``).
    """
    if not isinstance(model, UserModel):
        raise DataError(None, "model", "a UserModel", type(model).__name__)
    on = [c.coordinate for c in model.coulomb]
    twice = sorted({c for c in on if on.count(c) > 1})
    if twice:
        raise DataError(model.source, "coulomb", "one Coulomb term per coordinate", f"two on {twice[0]!r}")
    t = check_times(time_s)
    x = _check_x0(model, x0)
    p = _parameter_vector(model, parameters)
    u = _check_inputs(model, inputs, float(t[0]))
    atol_v = _check_options(model, rtol, atol, max_events)
    if max_step is not None and (isinstance(max_step, bool) or not isinstance(max_step, (int, float))
                                 or not (math.isfinite(max_step) and max_step > 0)):
        raise DataError(model.source, "max_step", "a positive finite step (s)", repr(max_step))
    pieces = model._pieces
    u0 = u(float(t[0])) if u is not None else np.zeros(0)
    omega = step_frequency(pieces, [x, model.x_initial], u0, p)
    seg = run_modes(pieces, model.n_dof, p, u, x, t, rtol=float(rtol), atol=atol_v, max_events=max_events,
                    omega=omega, max_step=None if max_step is None else float(max_step))
    return UserSimResult(time_s=t.copy(), x=seg.x, state_names=model.state_names,
                         coulomb_coordinates=tuple(on), modes=seg.modes, coulomb_force=seg.force,
                         n_events=seg.n_events)


def write_user_trial(result: UserSimResult, model: UserModel, parameters: Mapping[str, float] | None,
                     path: str | Path, *, noise_mm: float = 0.0, seed: int = 0) -> Path:
    """Write the markers of a simulated trial as a trial file (C3D, tidy CSV or TRC, by suffix).

    Parameters
    ----------
    result : UserSimResult
        A :func:`simulate_user` result of `model` (at least two samples, on a uniform grid for C3D and TRC).
    model : UserModel
        Its markers (``marker_function``) give the file's markers, named as in the model, mm.
    parameters : mapping of str to float or None
        The parameters the result was simulated with (the others at their guesses); the markers may use them.
    path : str or Path
        ``.c3d``, ``.csv`` or ``.trc``; the directory must exist. Written atomically by the format's writer.
    noise_mm : float, default 0.0, keyword-only
        Standard deviation of independent Gaussian noise added to every marker coordinate, mm.
    seed : int, default 0, keyword-only
        Seed of the noise (``numpy.random.default_rng``).

    Returns
    -------
    Path
        `path`.

    Raises
    ------
    DataError
        `result` not of `model` (other states), an unknown parameter, `noise_mm` negative or not finite, an
        unknown suffix, or what the writer refuses (a time grid C3D cannot hold, fewer than two frames).
    """
    if not isinstance(model, UserModel):
        raise DataError(None, "model", "a UserModel", type(model).__name__)
    if not isinstance(result, UserSimResult) or result.state_names != model.state_names:
        found = result.state_names if isinstance(result, UserSimResult) else (type(result).__name__,)
        raise DataError(model.source, "result", f"a simulate_user result of the model (states "
                        f"{name_list(model.state_names)})", name_list(found))
    p = _parameter_vector(model, parameters)
    if isinstance(noise_mm, bool) or not (isinstance(noise_mm, (int, float)) and math.isfinite(noise_mm)
                                          and noise_mm >= 0):
        raise DataError(model.source, "noise_mm", "a finite standard deviation >= 0 (mm)", repr(noise_mm))
    out = Path(path)
    writer = _WRITERS.get(out.suffix.lower())
    if writer is None:
        raise DataError(out, "file suffix", "'.c3d', '.csv' or '.trc'", repr(out.suffix) if out.suffix else "none")
    T = result.time_s.size
    Y = np.asarray(model.marker_function().map(T)(result.x.T, p), dtype=float).T    # (T, 3 n_markers), mm
    if noise_mm > 0:
        Y = Y + np.random.default_rng(seed).normal(0.0, float(noise_mm), size=Y.shape)
    markers = {name: Y[:, 3 * i:3 * i + 3] for i, name in enumerate(model.markers)}
    trial = Trial(time_s=result.time_s, markers=markers, name=out.stem)
    return writer(trial, out)
