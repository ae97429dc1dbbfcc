"""The rig's equations of motion in CasADi, derived by Lagrange.

Every model here is a :class:`Model`: a CasADi ``Function``

    ode(x, w, p, eps) -> x_dot

in SI time with SI states, where ``w`` is an additive disturbance on the
accelerations (zero in simulation; the process noise of moving-horizon
estimation), ``p`` the nine identified parameters in
:data:`~pendulum_rig.params.PARAMETER_NAMES` order and ``eps`` the friction
smoothing width (an input, not a constant, so that an NLP built once can run a
continuation on it). One sample is an RK4 ``Function`` with sub-steps
(:meth:`Model.step`); horizons are ``mapaccum`` of that step
(:meth:`Model.trajectory`); both are built once and cached.

The kinds (MODEL.md):

``coupled``
    The pendulum with its slider, ``x = [theta, theta_dot, r, r_dot]``
    (rad, rad/s, m, m/s); paper Eq. (6) with Eq. (5) corrected.
``locked``
    The slider clamped at ``r = L`` (paper Eq. 11), ``x = [theta, theta_dot]``.
``slider``
    The slider on a horizontal rigid rod (paper Eq. 13), ``x = [x, x_dot]``
    (m, m/s), ``x`` measured from the rest position along the rod.
``equivalent``
    The nonresonant equivalent pendulum (paper Eqs. 9-10), ``x = [theta,
    theta_dot]``; the quasi-static slider is :meth:`Model.output` ``r``.

The coupled equations are not typed in: they are derived from the kinetic and
potential energies and the generalised forces (MODEL.md "System") by
:func:`lagrange_accelerations`, once in physical form
(:func:`coupled_physical_ode`, SI parameters) and once in nondimensional form
(:func:`coupled_nondimensional_ode`, time ``tau = omega_s t``). The tests check
both against the hand-written MODEL.md forms and against each other.

Friction. The Coulomb force on the slider is ``-mu N sgn(r_dot)`` with the
normal force ``N`` in one of two forms (:class:`ModelOptions`):
``physical`` (default), ``N = |m g sin(theta) + m (r theta_ddot + 2 r_dot
theta_dot)|``, and ``paper``, the literal ``N = m g sin(theta)`` of paper Eq. (4)
that injects energy whenever ``theta < 0``. For gradient-based solvers
``sgn`` and ``|.|`` are smoothed (``tanh`` or ``sqrt`` form, width ``eps``);
``eps`` acts on the nondimensional slider velocity ``q' = r_dot / (L omega_s)``
and on the nondimensional normal force ``n = N / (m g)``, so the same ``eps``
means the same thing in every form. The quadratic drag ``|theta_dot|
theta_dot`` is left exact: it is continuously differentiable already.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Literal, get_args

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import DataError
from .params import PARAMETER_NAMES, NondimensionalParameters, PhysicalParameters

__all__ = [
    "ModelOptions",
    "Model",
    "build_model",
    "MODEL_KINDS",
    "lagrange_accelerations",
    "coupled_physical_ode",
    "coupled_nondimensional_ode",
    "coupled_energy",
    "PHYSICAL_NAMES",
]

#: The models of the rig's trial kinds (``build_model(kind)``).
ModelKind = Literal["coupled", "locked", "slider", "equivalent"]
MODEL_KINDS: tuple[str, ...] = get_args(ModelKind)
PHYSICAL_NAMES = ("M", "Rc", "Jc", "m", "Ic", "k1", "k2", "l1", "b", "c_theta", "d", "c_r", "mu", "g")
_N_P = len(PARAMETER_NAMES)


@dataclass(frozen=True)
class ModelOptions:
    """How friction is modelled.

    Attributes
    ----------
    normal_force : {"physical", "paper"}
        ``physical`` (default): ``N = |m g sin(theta) + m (r theta_ddot + 2 r_dot
        theta_dot)|`` (MODEL.md). ``paper``: ``N = m g sin(theta)`` as printed in
        paper Eq. (4), kept to reproduce the paper's figures; it injects energy
        whenever ``theta < 0``.
    smoothing : {"tanh", "sqrt"}
        ``sgn(v) ~ tanh(v / eps)`` or ``v / sqrt(v^2 + eps^2)``;
        ``|x| ~ sqrt(x^2 + eps^2)`` in both.
    eps : float
        Default smoothing width, on the nondimensional slider velocity and
        normal force (the value :meth:`Model.simulate` uses when given none).
    """

    normal_force: Literal["physical", "paper"] = "physical"
    smoothing: Literal["tanh", "sqrt"] = "tanh"
    eps: float = 1e-3

    def __post_init__(self) -> None:
        if self.normal_force not in ("physical", "paper"):
            raise DataError(None, "normal_force", "'physical' or 'paper'", repr(self.normal_force))
        if self.smoothing not in ("tanh", "sqrt"):
            raise DataError(None, "smoothing", "'tanh' or 'sqrt'", repr(self.smoothing))
        if not (isinstance(self.eps, (int, float)) and self.eps > 0 and np.isfinite(self.eps)):
            raise DataError(None, "eps", "a positive finite smoothing width", repr(self.eps))

    def sgn(self, v: ca.SX, eps: ca.SX | float) -> ca.SX:
        """Smoothed sign."""
        if self.smoothing == "tanh":
            return ca.tanh(v / eps)
        return v / ca.sqrt(v**2 + eps**2)

    @staticmethod
    def abs(v: ca.SX, eps: ca.SX | float) -> ca.SX:
        """Smoothed absolute value."""
        return ca.sqrt(v**2 + eps**2)


# --- Lagrange -------------------------------------------------------------------------
def lagrange_accelerations(KE: ca.SX, PE: ca.SX, q: ca.SX, qd: ca.SX,
                           forces: Callable[[int, list[ca.SX]], ca.SX]) -> ca.SX:
    """Accelerations from Lagrange's equations for a diagonal mass matrix.

    ``d/dt dKE/dqd - d(KE - PE)/dq = Q``. The mass matrix ``d^2 KE / dqd^2``
    must be diagonal (it is for this rig: ``diag(I0 + m r^2, m)``), so the
    coordinates can be solved one after another and the generalised force of
    a later coordinate may depend on the accelerations of the earlier ones:
    the Coulomb normal force needs ``theta_ddot`` (MODEL.md: "``theta_ddot``
    does not depend on ``r_ddot``, so ``N`` can be evaluated explicitly").

    Parameters
    ----------
    KE, PE : casadi.SX
        Kinetic and potential energy, scalars.
    q, qd : casadi.SX
        Coordinates and velocities, column vectors of length n.
    forces : callable
        ``forces(i, qdd_so_far) -> SX``: the generalised force on coordinate
        ``i`` given the accelerations of coordinates ``0..i-1``.

    Returns
    -------
    casadi.SX
        ``qdd``, column vector of length n.
    """
    n = q.numel()
    Lag = KE - PE
    p_momentum = ca.gradient(KE, qd)
    mass = ca.jacobian(p_momentum, qd)
    for i in range(n):
        for j in range(n):
            if i != j and not ca.is_equal(ca.simplify(mass[i, j]), ca.SX(0)):
                raise ValueError("lagrange_accelerations needs a diagonal mass matrix")
    # everything of d/dt(dKE/dqd) except mass @ qdd, minus dL/dq
    bias = ca.jacobian(p_momentum, q) @ qd - ca.gradient(Lag, q)
    qdd: list[ca.SX] = []
    for i in range(n):
        qdd.append((forces(i, qdd) - bias[i]) / mass[i, i])
    return ca.vertcat(*qdd)


def _physical_symbols() -> tuple[ca.SX, dict[str, ca.SX]]:
    s = ca.SX.sym("pphys", len(PHYSICAL_NAMES))
    return s, {name: s[i] for i, name in enumerate(PHYSICAL_NAMES)}


def coupled_energy() -> ca.Function:
    """``E(x, pphys) -> [KE, PE]`` of the coupled rig in SI (MODEL.md "System")."""
    x = ca.SX.sym("x", 4)
    ps, P = _physical_symbols()
    KE, PE = _coupled_energies_physical(x, P)
    return ca.Function("energy", [x, ps], [KE, PE], ["x", "pphys"], ["KE", "PE"])


def _coupled_energies_physical(x: ca.SX, P: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    th, thd, r, rd = x[0], x[1], x[2], x[3]
    I0 = P["Jc"] + P["M"] * P["Rc"] ** 2 + P["Ic"]
    KE = 0.5 * (I0 + P["m"] * r**2) * thd**2 + 0.5 * P["m"] * rd**2
    PE = (-(P["M"] * P["Rc"] + P["m"] * r) * P["g"] * ca.cos(th)
          + 0.5 * P["k1"] * (r - P["l1"]) ** 2 + 0.5 * P["k2"] * (P["l1"] + P["b"] - r) ** 2)
    return KE, PE


def coupled_physical_ode(options: ModelOptions = ModelOptions()) -> ca.Function:
    """The coupled rig from physical parameters, derived by Lagrange.

    ``ode(x, pphys, eps) -> x_dot`` with ``x = [theta, theta_dot, r, r_dot]`` and
    ``pphys`` the fourteen physical parameters in :data:`PHYSICAL_NAMES` order.
    """
    x = ca.SX.sym("x", 4)
    eps = ca.SX.sym("eps")
    ps, P = _physical_symbols()
    th, thd, r, rd = x[0], x[1], x[2], x[3]
    KE, PE = _coupled_energies_physical(x, P)
    k = P["k1"] + P["k2"]
    L = P["l1"] + (P["k2"] * P["b"] + P["m"] * P["g"]) / k
    I0 = P["Jc"] + P["M"] * P["Rc"] ** 2 + P["Ic"]
    omega_s = ca.sqrt(P["g"] * (P["M"] * P["Rc"] + P["m"] * L) / (I0 + P["m"] * L**2))
    mg = P["m"] * P["g"]

    def forces(i: int, qdd: list[ca.SX]) -> ca.SX:
        if i == 0:
            return -P["c_theta"] * thd - P["d"] * ca.fabs(thd) * thd
        if options.normal_force == "physical":
            n = options.abs(ca.sin(th) + (r * qdd[0] + 2 * rd * thd) / P["g"], eps)
        else:
            n = ca.sin(th)
        return -P["c_r"] * rd - P["mu"] * mg * n * options.sgn(rd / (L * omega_s), eps)

    qdd = lagrange_accelerations(KE, PE, ca.vertcat(th, r), ca.vertcat(thd, rd), forces)
    xdot = ca.vertcat(thd, qdd[0], rd, qdd[1])
    return ca.Function("ode_physical", [x, ps, eps], [xdot], ["x", "pphys", "eps"], ["xdot"])


def coupled_nondimensional_ode(options: ModelOptions = ModelOptions()) -> ca.Function:
    """The coupled rig in nondimensional form, derived by Lagrange.

    ``ode(z, pnd, eps) -> z'`` with ``z = [theta, theta', q, q']`` (derivatives in
    ``tau = omega_s t``, ``q = (r - L) / L``) and ``pnd = [alpha, beta, gamma,
    delta1, delta2, eta, mu]``. Energies scaled by ``It omega_s^2`` (MODEL.md):

        KE = 1/2 [1 + alpha (2 + q) q] theta'^2 + 1/2 alpha q'^2
        PE = -(1 + beta q) cos(theta) + beta q + 1/2 beta gamma q^2
        Q_theta = -(delta1 + delta2 |theta'|) theta'
        Q_q = -alpha eta q' - mu beta n sgn(q')
    """
    z = ca.SX.sym("z", 4)
    eps = ca.SX.sym("eps")
    pnd = ca.SX.sym("pnd", 7)
    al, be, ga, d1, d2, eta, mu = (pnd[i] for i in range(7))
    th, thd, q, qd = z[0], z[1], z[2], z[3]
    KE = 0.5 * (1 + al * (2 + q) * q) * thd**2 + 0.5 * al * qd**2
    PE = -(1 + be * q) * ca.cos(th) + be * q + 0.5 * be * ga * q**2

    def forces(i: int, qdd: list[ca.SX]) -> ca.SX:
        if i == 0:
            return -(d1 + d2 * ca.fabs(thd)) * thd
        if options.normal_force == "physical":
            n = options.abs(ca.sin(th) + (al / be) * ((1 + q) * qdd[0] + 2 * qd * thd), eps)
        else:
            n = ca.sin(th)
        return -al * eta * qd - mu * be * n * options.sgn(qd, eps)

    qdd = lagrange_accelerations(KE, PE, ca.vertcat(th, q), ca.vertcat(thd, qd), forces)
    zdot = ca.vertcat(thd, qdd[0], qd, qdd[1])
    return ca.Function("ode_nondimensional", [z, pnd, eps], [zdot], ["z", "pnd", "eps"], ["zdot"])


# --- the working models (SI time, identified parameters) -------------------------------
class Model:
    """One rig model: its ODE, its RK4 step and its horizons, built once.

    Use :func:`build_model` to get one (cached per kind and options).

    Attributes
    ----------
    kind : str
        One of :data:`MODEL_KINDS`.
    options : ModelOptions
    state_names : tuple of str
        Names with units, e.g. ``("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")``.
    n_states, n_dof : int
        State size and number of accelerations (the size of ``w``).
    ode : casadi.Function
        ``ode(x, w, p, eps) -> xdot``; shapes (n_states,), (n_dof,), (9,), scalar.
    """

    def __init__(self, kind: str, options: ModelOptions, state_names: tuple[str, ...],
                 ode: ca.Function, outputs: ca.Function | None = None):
        self.kind = kind
        self.options = options
        self.state_names = state_names
        self.n_states = len(state_names)
        self.n_dof = self.n_states // 2
        self.ode = ode
        self.outputs = outputs

    def __repr__(self) -> str:
        return f"Model(kind={self.kind!r}, options={self.options!r})"

    @functools.lru_cache(maxsize=None)  # noqa: B019  (a few models, kept for the process: intended)
    def step(self, substeps: int = 4) -> ca.Function:
        """One sample by classical RK4 with ``substeps`` equal sub-steps.

        ``F(x, w, p, dt, eps) -> x_next``; ``dt`` (s) is an input so irregular
        sampling works; ``w`` is held constant over the sample.
        """
        if not isinstance(substeps, int) or substeps < 1:
            raise DataError(None, "substeps", "a positive integer", repr(substeps))
        x = ca.SX.sym("x", self.n_states)
        w = ca.SX.sym("w", self.n_dof)
        p = ca.SX.sym("p", _N_P)
        dt = ca.SX.sym("dt")
        eps = ca.SX.sym("eps")
        h = dt / substeps
        xk = x
        for _ in range(substeps):
            k1 = self.ode(xk, w, p, eps)
            k2 = self.ode(xk + h / 2 * k1, w, p, eps)
            k3 = self.ode(xk + h / 2 * k2, w, p, eps)
            k4 = self.ode(xk + h * k3, w, p, eps)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function(f"rk4_{self.kind}", [x, w, p, dt, eps], [xk],
                           ["x", "w", "p", "dt", "eps"], ["x_next"])

    @functools.lru_cache(maxsize=None)  # noqa: B019  (a few models, kept for the process: intended)
    def trajectory(self, n_steps: int, substeps: int = 4) -> ca.Function:
        """``n_steps`` samples chained by ``mapaccum``.

        ``X(x0, W, P, DT, eps) -> X`` with ``W`` (n_dof, n_steps), ``P``
        (9, n_steps), ``DT`` (1, n_steps); returns the states after each step,
        (n_states, n_steps). Cached per ``(n_steps, substeps)``.
        """
        F = self.step(substeps)
        # eps is the same for every step: a non-accumulated, repeated input
        return F.mapaccum(f"traj_{self.kind}_{n_steps}", n_steps)

    def simulate(self, x0: ArrayLike, params: NondimensionalParameters | PhysicalParameters | ArrayLike,
                 time_s: ArrayLike, *, substeps: int = 4, eps: float | None = None,
                 w: ArrayLike | None = None) -> np.ndarray:
        """Simulate from ``x0`` at the given sample times.

        Parameters
        ----------
        x0 : array_like, shape (n_states,)
            State at ``time_s[0]``.
        params : NondimensionalParameters or PhysicalParameters or array_like (9,)
        time_s : array_like, shape (T,)
            Strictly increasing sample times, s (irregular spacing allowed).
        substeps : int, default 4
            RK4 sub-steps per sample.
        eps : float, optional
            Friction smoothing width; default ``options.eps``.
        w : array_like, shape (T - 1, n_dof), optional
            Acceleration disturbance per interval.

        Returns
        -------
        ndarray, shape (T, n_states)
            States at ``time_s`` (time along axis 0), the first row ``x0``.
        """
        p = _param_vector(params)
        t = np.asarray(time_s, dtype=float).ravel()
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.size != self.n_states:
            raise DataError(None, "x0", f"{self.n_states} values {self.state_names}", f"{x0.size} values")
        if t.size < 1 or not np.all(np.isfinite(t)):
            raise DataError(None, "time_s", "at least one finite sample time", f"{t.size} values")
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.argmax(dt <= 0))
            raise DataError(None, "time_s", "strictly increasing times", f"time_s[{i + 1}] <= time_s[{i}]")
        n = dt.size
        if n == 0:
            return x0[None, :].copy()
        W = np.zeros((self.n_dof, n)) if w is None else np.asarray(w, dtype=float).reshape(n, self.n_dof).T
        traj = self.trajectory(n, substeps)
        X = traj(x0, W, np.repeat(p[:, None], n, axis=1), dt[None, :], self.options.eps if eps is None else eps)
        return np.vstack([x0[None, :], np.asarray(X).T])

    def derivative(self, x: ArrayLike, params: NondimensionalParameters | PhysicalParameters | ArrayLike, *,
                   eps: float | None = None) -> np.ndarray:
        """``x_dot`` at one state (numpy convenience), shape (n_states,)."""
        p = _param_vector(params)
        w = np.zeros(self.n_dof)
        return np.asarray(self.ode(np.asarray(x, float), w, p, self.options.eps if eps is None else eps)).ravel()


def _param_vector(params: NondimensionalParameters | PhysicalParameters | ArrayLike) -> np.ndarray:
    if isinstance(params, PhysicalParameters):
        params = params.to_nondimensional()
    if isinstance(params, NondimensionalParameters):
        return params.to_vector()
    p = np.asarray(params, dtype=float).ravel()
    if p.size != _N_P:
        raise DataError(None, "params", f"{_N_P} values {PARAMETER_NAMES}", f"{p.size} values")
    return p


def _symbols(n_states: int, n_dof: int) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, dict[str, ca.SX]]:
    x = ca.SX.sym("x", n_states)
    w = ca.SX.sym("w", n_dof)
    p = ca.SX.sym("p", _N_P)
    eps = ca.SX.sym("eps")
    names = dict(zip(PARAMETER_NAMES, (p[i] for i in range(_N_P)), strict=True))
    return x, w, p, eps, names


def _coupled(options: ModelOptions) -> Model:
    # SI state -> nondimensional state, the Lagrange-derived nondimensional
    # equations, and back: x_dot = [theta_dot, omega_s^2 theta'', r_dot, L omega_s^2 q''].
    nd = coupled_nondimensional_ode(options)
    x, w, p, eps, P = _symbols(4, 2)
    ws, L = P["omega_s"], P["L"]
    z = ca.vertcat(x[0], x[1] / ws, (x[2] - L) / L, x[3] / (L * ws))
    zdot = nd(z, p[:7], eps)
    xdot = ca.vertcat(x[1], ws**2 * zdot[1] + w[0], x[3], L * ws**2 * zdot[3] + w[1])
    ode = ca.Function("ode_coupled", [x, w, p, eps], [xdot], ["x", "w", "p", "eps"], ["xdot"])
    return Model("coupled", options, ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s"), ode)


def _locked(options: ModelOptions) -> Model:
    # Paper Eq. (11) with omega_n = omega_s, hat_delta1 = delta1 omega_s, hat_delta2 = delta2.
    x, w, p, eps, P = _symbols(2, 1)
    ws = P["omega_s"]
    thdd = -ws**2 * ca.sin(x[0]) - P["delta1"] * ws * x[1] - P["delta2"] * ca.fabs(x[1]) * x[1] + w[0]
    ode = ca.Function("ode_locked", [x, w, p, eps], [ca.vertcat(x[1], thdd)], ["x", "w", "p", "eps"], ["xdot"])
    return Model("locked", options, ("theta_rad", "theta_dot_rad_s"), ode)


def _slider(options: ModelOptions) -> Model:
    # Paper Eq. (13): omega_r = omega_q omega_s, 2 zeta_r omega_r = c_r / m = eta omega_s,
    # N = m g so the friction deceleration is mu g with g = omega_s^2 beta L / alpha.
    x, w, p, eps, P = _symbols(2, 1)
    ws, L = P["omega_s"], P["L"]
    omega_r2 = P["beta"] * P["gamma"] / P["alpha"] * ws**2
    g = ws**2 * P["beta"] * L / P["alpha"]
    xdd = (-omega_r2 * x[0] - P["eta"] * ws * x[1]
           - P["mu"] * g * options.sgn(x[1] / (L * ws), eps) + w[0])
    ode = ca.Function("ode_slider", [x, w, p, eps], [ca.vertcat(x[1], xdd)], ["x", "w", "p", "eps"], ["xdot"])
    return Model("slider", options, ("x_m", "x_dot_m_s"), ode)


def _equivalent(options: ModelOptions) -> Model:
    # Paper Eqs. (9)-(10): the slider follows quasi-statically (q_bar), no slider damping.
    x, w, p, eps, P = _symbols(2, 1)
    ws = P["omega_s"]
    al, be, ga = P["alpha"], P["beta"], P["gamma"]
    th, thp = x[0], x[1] / ws
    qbar = (thp**2 - (be / al) * (1 - ca.cos(th))) / ((be / al) * ga - thp**2)
    thpp = (-(P["delta1"] + P["delta2"] * ca.fabs(thp)) * thp - (1 + be * qbar) * ca.sin(th)) / (
        1 + al * (2 + qbar) * qbar)
    ode = ca.Function("ode_equivalent", [x, w, p, eps], [ca.vertcat(x[1], ws**2 * thpp + w[0])],
                      ["x", "w", "p", "eps"], ["xdot"])
    r = ca.Function("r_equivalent", [x, p], [P["L"] * (1 + qbar)], ["x", "p"], ["r_m"])
    return Model("equivalent", options, ("theta_rad", "theta_dot_rad_s"), ode, outputs=r)


_BUILDERS = {"coupled": _coupled, "locked": _locked, "slider": _slider, "equivalent": _equivalent}


@functools.lru_cache(maxsize=None)
def build_model(kind: ModelKind = "coupled", options: ModelOptions = ModelOptions()) -> Model:
    """The model of one rig kind (cached: the same object for the same arguments).

    Parameters
    ----------
    kind : {"coupled", "locked", "slider", "equivalent"}
    options : ModelOptions
        Friction form and smoothing.
    """
    if kind not in _BUILDERS:
        raise DataError(None, "kind", f"one of {MODEL_KINDS}", repr(kind))
    if not isinstance(options, ModelOptions):
        raise DataError(None, "options", "a ModelOptions", type(options).__name__)
    return _BUILDERS[kind](options)
