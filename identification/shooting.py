"""Joint identification by direct multiple shooting (CasADi + IPOPT).

One NLP fits every calibration trial of a rig at once against the raw 3-D
marker positions:

* decision variables: the free parameters (scaled to O(1): log form for the
  strictly positive ``alpha, beta, gamma, omega_s, L``, a linear scale with a
  bound at zero for the damping ``delta1, delta2, eta, mu``), the geometry
  (pivot, swing-plane yaw, marker offsets; one rod per horizontal-slider
  trial), and a shooting node per sample of every trial (states scaled by the
  measured states' spread);
* constraints: continuity of each trial's RK4 samples (one CasADi ``Function``
  mapped over the trial, interval lengths from the timestamps);
* cost: the marker residuals through the geometry model divided by the noise
  level, missing samples masked per channel, plus the ``[known]`` priors;
* gravity ties the scales, ``g = omega_s^2 beta L / alpha``: with ``g`` known
  one parameter (``beta`` unless the manifest fixes it) is derived, not fitted.

The NLP is built once per rig (:class:`ShootingProblem`); the data, masks,
intervals and the friction smoothing ``eps`` are its parameters, so the
continuation on ``eps`` (smooth first, then sharper, each stage warm-started
from the last) reuses one solver.

Hessian. Two choices: ``"gauss-newton"`` (default), the generalised
Gauss-Newton ``J^T J`` of the residuals, which ignores the dynamics'
curvature, and ``"exact"``, IPOPT with the exact Hessian of the Lagrangian.
For this small-residual problem Gauss-Newton converges in a handful of
iterations (the curvature it drops is multiplied by residuals of the size of
the noise) and each iteration is cheaper; ``scripts/bench_identify.py``
measures both.

Uncertainty. At the solution, the shooting nodes are eliminated through the
continuity constraints (a sparse block-triangular solve), which leaves the
Jacobian of the residuals with respect to the parameters, the geometry and
each trial's initial state; its Gauss-Newton covariance is scaled by the
residual variance. Parameters on a bound are held there and reported as such,
with no variance.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pendulum_rig import (
    GEOMETRY_NAMES,
    PARAMETER_NAMES,
    DataError,
    Geometry,
    ModelOptions,
    NondimensionalParameters,
    PhysicalParameters,
    RodGeometry,
    build_model,
    simulate_reference,
)
from pendulum_rig.compiled import compiled
from pendulum_rig.geometry import marker_functions

__all__ = ["ShootingOptions", "ShootingProblem", "TrialData", "ParameterSpec", "SolverError", "ShootingSolution",
           "choose_substeps"]

_LOG_PARAMS = ("alpha", "beta", "gamma", "omega_s", "L")
_DERIVE_ORDER = ("beta", "alpha", "L", "omega_s")
_YAW_SCALE = 1e-3  # rad per unit of the scaled yaw: 1 mrad moves a marker ~0.4 mm


class SolverError(RuntimeError):
    """The NLP solver did not converge: its status and the last iterate's figures."""

    def __init__(self, status: str, iterations: int, cost: float, infeasibility: float, stage: str = ""):
        self.status = status
        self.iterations = iterations
        self.cost = cost
        self.infeasibility = infeasibility
        where = f" ({stage})" if stage else ""
        super().__init__(f"joint fit failed{where}: IPOPT status {status} after {iterations} iterations, "
                         f"last cost {cost:.6g}, constraint violation {infeasibility:.3g}")


@dataclass(frozen=True)
class ShootingOptions:
    """Options of the joint multiple-shooting fit.

    Attributes
    ----------
    hessian : {"gauss-newton", "exact"}
    substeps : int or None
        RK4 sub-steps per sample; None (default) chooses them per rig
        (:func:`choose_substeps`: the smallest of 2, 4, 8, 16, 32 that keeps
        the step inside the slider's period and the smoothed friction's
        stiffness at the last ``eps``).
    eps_schedule : tuple of float
        Friction smoothing widths, solved in order, each warm-started from the
        previous. When a later stage does not converge (the sharpest smoothing
        can stall IPOPT on a long-stuck slider), the fit degrades to the last
        stage that did, says so, and the bias correction covers the larger
        smoothing; only a failed first stage is a failure.
    max_iter : int
        IPOPT iterations of the first stage.
    stage_max_iter : int
        IPOPT iterations of each later, warm-started stage and of the bias
        refit (they converge in 10-25; one that has not by then is cycling).
    tol : float
        IPOPT tolerance.
    model : ModelOptions
        Friction form and smoothing kind (its ``eps`` is replaced by the schedule).
    compile : bool
        Run the RK4 sample and its Jacobian as compiled C
        (:func:`pendulum_rig.compiled.compiled`; about 15 times faster than
        CasADi's virtual machine). Gauss-Newton only: the exact Hessian needs
        second derivatives, which the compiled kernel does not carry.
    ipopt : dict
        Extra IPOPT options (``{"ipopt.linear_solver": ...}``).
    bias_correction : bool
        Estimate the bias of the smoothed model by refitting it to the
        non-smooth reference simulator's motion at the fitted parameters
        (:meth:`ShootingProblem.solve`), report the parameters corrected by
        it and count a share of it in their standard deviation.
    bias_std_fraction : float
        That share: ``std^2 = std_noise^2 + (bias_std_fraction * bias)^2``
        (the correction is a first-order estimate of a trajectory-dependent
        bias; see the README's coverage study).
    """

    hessian: str = "gauss-newton"
    substeps: int | None = None
    eps_schedule: tuple = (1e-2, 3e-3, 1e-3)
    max_iter: int = 200
    stage_max_iter: int = 60
    tol: float = 1e-8
    model: ModelOptions = ModelOptions()
    compile: bool = True
    ipopt: dict = field(default_factory=dict)
    bias_correction: bool = True
    bias_iterations: int = 1
    bias_std_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.hessian not in ("gauss-newton", "exact"):
            raise DataError(None, "hessian", "'gauss-newton' or 'exact'", repr(self.hessian))
        if self.substeps is not None and (not isinstance(self.substeps, int) or self.substeps < 1):
            raise DataError(None, "substeps", "a positive integer or None (chosen per rig)", repr(self.substeps))
        if not (self.bias_std_fraction >= 0 and math.isfinite(self.bias_std_fraction)):
            raise DataError(None, "bias_std_fraction", "a non-negative number", repr(self.bias_std_fraction))
        if not self.eps_schedule or any(not (e > 0) for e in self.eps_schedule):
            raise DataError(None, "eps_schedule", "one or more positive smoothing widths", repr(self.eps_schedule))
        if self.max_iter < 1:
            raise DataError(None, "max_iter", "a positive iteration count", repr(self.max_iter))


#: Candidate RK4 sub-step counts (few distinct values: each is a compiled kernel, cached on disk).
_SUBSTEP_CHOICES = (2, 4, 8, 16, 32)
#: Largest ``h Omega_r`` (RK4's relative frequency error is ``(h omega)^4 / 120``: 7e-5 here) and
#: largest ``h lambda`` of the smoothed friction's stiffness (the Newton iterations of the fit on a
#: stuck slider stall beyond about 0.6; measured on randomised heavy-friction rigs).
_H_OMEGA, _H_LAMBDA = 0.3, 0.5


def choose_substeps(p: NondimensionalParameters, rate_hz: float, eps: float) -> int:
    """RK4 sub-steps per sample for a rig: the step resolves the slider and the friction smoothing.

    The smoothed Coulomb force ``mu N tanh(r_dot / (eps L omega_s))`` has the
    stiffness ``lambda = mu g / (eps L omega_s)`` (1/s) on a stuck slider
    (``N <= m g``); the slider oscillates at ``Omega_r``. The step ``h =
    1 / (rate_hz * substeps)`` must keep ``h Omega_r <= 0.3`` and ``h lambda
    <= 0.5``; the smallest count of ``(2, 4, 8, 16, 32)`` that does is used.
    """
    g = p.g_implied
    lam = p.mu * g / (eps * p.L * p.omega_s)
    h_max = _H_OMEGA / p.Omega_r
    if lam > 0:
        h_max = min(h_max, _H_LAMBDA / lam)
    for n in _SUBSTEP_CHOICES:
        if 1.0 / (rate_hz * n) <= h_max:
            return n
    return _SUBSTEP_CHOICES[-1]


def _physical(p: NondimensionalParameters) -> PhysicalParameters:
    """Some physical parameters with the motion of ``p`` (a unit slider mass; the split is free)."""
    m = 1.0
    It = m * p.L**2 / p.alpha
    m_rc = m * p.L / p.beta - m * p.L
    return p.to_physical(m=m, Rc=0.5 * (It - m * p.L**2) / m_rc)


@dataclass(frozen=True)
class ParameterSpec:
    """How each of the nine parameters enters the fit.

    Attributes
    ----------
    initial : NondimensionalParameters
        Initial guess (and the scaling reference).
    fixed : dict of str to float
        Parameters held at a value.
    priors : dict of str to (mean, std)
        Gaussian priors on parameters (or on ``g``).
    g : float or None
        Fixed gravity, m/s^2 (``None`` when ``g`` has a prior).
    """

    initial: NondimensionalParameters
    fixed: dict = field(default_factory=dict)
    priors: dict = field(default_factory=dict)
    g: float | None = 9.81

    def derived_name(self) -> str | None:
        """The parameter eliminated by ``g = omega_s^2 beta L / alpha`` (None if g has a prior)."""
        if self.g is None:
            return None
        for name in _DERIVE_ORDER:
            if name not in self.fixed and name not in self.priors:
                return name
        raise DataError(None, "known", "at most three of alpha, beta, L, omega_s known when g is fixed",
                        "all four given: the set is over-determined")

    def free_names(self) -> tuple[str, ...]:
        d = self.derived_name()
        return tuple(n for n in PARAMETER_NAMES if n not in self.fixed and n != d)


@dataclass(frozen=True)
class TrialData:
    """One trial prepared for the fit.

    Attributes
    ----------
    name, kind : str
    time_s : ndarray (N,)
    markers : dict of {"pendulum", "slider", "rod"} to ndarray (N, 3)
        Measured positions, mm (NaN = missing).
    initial_states : ndarray (N, n_states)
        Node initial guess (e.g. :func:`identification.geometric.measured_states`).
    """

    name: str
    kind: str
    time_s: np.ndarray
    markers: dict
    initial_states: np.ndarray


@dataclass(frozen=True)
class ShootingSolution:
    """Raw outcome of :meth:`ShootingProblem.solve`.

    ``parameters`` are corrected for the smoothed model's bias when the bias
    correction ran (``bias``: the bias in :data:`PARAMETER_NAMES` order,
    ``model_parameters``: the smoothed model's own best fit, before the
    correction); otherwise ``parameters`` is that fit and ``bias`` is None.
    ``cov_model`` is the noise covariance of the parameters and the
    swing-plane geometry together, shape (17, 17), :data:`PARAMETER_NAMES`
    then :data:`GEOMETRY_NAMES` (mm, rad), zero for what is held.
    ``geometry`` and ``rods`` are corrected likewise (``geometry_bias`` in
    :data:`GEOMETRY_NAMES` order). The estimators run the smoothed model with
    the corrected values: on randomised rigs their theta is as accurate as
    with the uncorrected fit, or more (the geometry's correction matters most:
    a pivot biased 0.3 mm along the rod costs a heavy-friction rig 0.005 deg).
    """

    parameters: NondimensionalParameters
    geometry: Geometry | None
    rods: dict
    states: dict
    status: str
    success: bool
    iterations: int
    cost: float
    wall_s: float
    stages: tuple
    cov_params: np.ndarray | None
    cov_derived: np.ndarray | None
    free_names: tuple
    correlation: np.ndarray | None
    sigma_mm: float
    at_bounds: dict
    residual_rms_mm: dict
    n_observations: int
    model_parameters: NondimensionalParameters | None = None
    cov_model: np.ndarray | None = None
    bias: np.ndarray | None = None
    geometry_bias: np.ndarray | None = None
    bias_status: str = ""
    eps: float = float("nan")
    note: str = ""


class _Progress(ca.Callback):
    """IPOPT iteration callback: one line per iteration (cost and infeasibility)."""

    def __init__(self, nx: int, ng: int, npar: int, report: Callable[[str], None] | None):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.npar = nx, ng, npar
        self.report = report
        self.iteration = 0
        self.limit = None  # stop IPOPT after this many iterations of the current stage
        self.last = (float("nan"), float("nan"))
        self.stage = ""
        self.construct("progress", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        if name == "lam_p":
            return ca.Sparsity.dense(self.npar)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        f = float(arg[ca.nlpsol_out().index("f")])
        g = np.asarray(arg[ca.nlpsol_out().index("g")]).ravel()
        inf = float(np.max(np.abs(g))) if g.size else 0.0
        self.last = (f, inf)
        if self.report is not None:
            self.report(f"  {self.stage} iter {self.iteration:4d}  cost {f:14.6e}  infeasibility {inf:9.2e}")
        self.iteration += 1
        # a non-zero return asks IPOPT to stop (status User_Requested_Stop)
        return [1 if self.limit is not None and self.iteration > self.limit else 0]


def _dm_to_scipy(m: ca.DM) -> sp.csc_matrix:
    sparsity = m.sparsity()
    rows, cols = sparsity.get_triplet()
    return sp.csc_matrix((np.asarray(m.nonzeros()), (rows, cols)), shape=m.shape)


class ShootingProblem:
    """The joint multiple-shooting NLP of one rig, built once.

    Parameters
    ----------
    trials : sequence of TrialData
        Calibration trials (kinds ``locked``, ``slider``, ``coupled``).
    spec : ParameterSpec
        Initial guess, fixed values, priors and gravity.
    geometry : Geometry or None
        Initial swing-plane geometry (None when no trial swings).
    rods : dict of str to RodGeometry
        Initial rod of each slider trial (by trial name).
    sigma_mm : float
        Marker noise used to normalise the residuals (from the geometric calibration).
    options : ShootingOptions, keyword-only
    """

    def __init__(self, trials, spec: ParameterSpec, geometry: Geometry | None, rods: dict, sigma_mm: float, *,
                 options: ShootingOptions = ShootingOptions()):
        self.trials = tuple(trials)
        self.spec = spec
        self.options = options
        if not self.trials:
            raise DataError(None, "trials", "at least one trial", "none")
        self.sigma0 = max(float(sigma_mm), 0.02)  # normalisation only: noise-free data still scales sanely
        rate = max(1.0 / float(np.median(np.diff(t.time_s))) for t in self.trials)
        self.substeps = options.substeps or choose_substeps(spec.initial, rate, options.eps_schedule[-1])
        self._build(geometry, rods)

    # --- construction ------------------------------------------------------------------
    def _param_expr(self, s: ca.MX) -> ca.MX:
        spec = self.spec
        p0 = spec.initial.to_dict()
        expr = {}
        for i, name in enumerate(self.free):
            if name in _LOG_PARAMS:
                expr[name] = p0[name] * ca.exp(s[i])
            else:
                expr[name] = self.lin_scale[name] * s[i]
        for name, value in spec.fixed.items():
            expr[name] = ca.MX(value)
        d = self.derived
        if d is not None:
            g = spec.g
            if d == "beta":
                expr[d] = g * expr["alpha"] / (expr["omega_s"] ** 2 * expr["L"])
            elif d == "alpha":
                expr[d] = expr["omega_s"] ** 2 * expr["beta"] * expr["L"] / g
            elif d == "L":
                expr[d] = g * expr["alpha"] / (expr["omega_s"] ** 2 * expr["beta"])
            else:
                expr[d] = ca.sqrt(g * expr["alpha"] / (expr["beta"] * expr["L"]))
        return ca.vertcat(*[expr[n] for n in PARAMETER_NAMES])

    def _s_of_p(self, p: NondimensionalParameters) -> np.ndarray:
        p0 = self.spec.initial.to_dict()
        out = []
        for name in self.free:
            v = getattr(p, name)
            out.append(math.log(v / p0[name]) if name in _LOG_PARAMS else v / self.lin_scale[name])
        return np.array(out)

    def _build(self, geometry: Geometry | None, rods: dict) -> None:
        spec, opts = self.spec, self.options
        self.derived = spec.derived_name()
        self.free = spec.free_names()
        p0 = spec.initial.to_dict()
        # damping parameters scaled by their initial guess, floored so a zero guess still moves
        floors = {"delta1": 1e-3, "delta2": 1e-4, "eta": 1e-3, "mu": 1e-2}
        self.lin_scale = {n: max(abs(p0[n]), floors[n]) for n in floors}

        funcs = marker_functions()
        swing = [t for t in self.trials if t.kind in ("locked", "coupled")]
        has_pend = any("pendulum" in t.markers for t in swing)
        has_slider = any("slider" in t.markers for t in swing)
        if swing and geometry is None:
            raise DataError(None, "geometry", "an initial swing-plane geometry", "None")
        # which geometry entries the data can see (the rest stay at their initial value)
        g_free = []
        if swing:
            g_free = [0, 1, 2, 3]
            if has_pend:
                g_free.append(4)
            if has_slider:
                g_free += [6, 7]
        self.g_free = g_free
        self.g_ref = geometry.to_vector() if geometry is not None else np.zeros(len(GEOMETRY_NAMES))
        g_scale = np.ones(len(GEOMETRY_NAMES))
        g_scale[3] = _YAW_SCALE
        self.g_scale = g_scale
        rod_trials = [t for t in self.trials if t.kind == "slider"]
        for t in rod_trials:
            if t.name not in rods:
                raise DataError(None, f"rods[{t.name!r}]", "an initial rod geometry for each slider trial", "missing")
        self.rod_ref = {t.name: rods[t.name].to_vector() for t in rod_trials}
        rod_scale = np.array([1.0, 1.0, 1.0, _YAW_SCALE])

        n_s = len(self.free)
        s = ca.MX.sym("s", n_s)
        sg = ca.MX.sym("sg", len(g_free))
        s_rod = {t.name: ca.MX.sym(f"srod_{t.name}", 4) for t in rod_trials}
        pvec = self._param_expr(s)
        gvec_parts = []
        j = 0
        for i in range(len(GEOMETRY_NAMES)):
            if i in g_free:
                gvec_parts.append(self.g_ref[i] + g_scale[i] * sg[j])
                j += 1
            else:
                gvec_parts.append(ca.MX(self.g_ref[i]))
        gvec = ca.vertcat(*gvec_parts)
        Lsym = pvec[PARAMETER_NAMES.index("L")]

        eps = ca.MX.sym("eps")
        data_syms, head = [eps], [s, sg] + [s_rod[t.name] for t in rod_trials]
        self.n_head = int(sum(h.numel() for h in head))
        node_syms, residuals, continuity, self.layout = [], [], [], []
        for t in self.trials:
            model = build_model(t.kind, ModelOptions(normal_force=opts.model.normal_force,
                                                     smoothing=opts.model.smoothing))
            N = t.time_s.size
            nx = model.n_states
            X0 = np.asarray(t.initial_states, dtype=float)
            if X0.shape != (N, nx):
                raise DataError(None, f"{t.name}.initial_states", f"shape ({N}, {nx})", f"shape {X0.shape}")
            off = X0.mean(axis=0)
            sc = np.maximum(X0.std(axis=0), self._state_floor(t.kind))
            Z = ca.MX.sym(f"Z_{t.name}", nx, N)
            node_syms.append(Z)
            X = ca.repmat(ca.DM(off), 1, N) + ca.repmat(ca.DM(sc), 1, N) * Z
            DT = ca.MX.sym(f"DT_{t.name}", 1, N - 1)
            F = self._step(model).map(N - 1)
            Xn = F(X[:, :-1], ca.DM.zeros(model.n_dof, 1), pvec, DT, eps)
            continuity.append(ca.vec((Xn - X[:, 1:]) / ca.repmat(ca.DM(sc), 1, N - 1)))
            channels = []
            for key in ("pendulum", "slider", "rod"):
                if key not in t.markers:
                    continue
                Y = ca.MX.sym(f"Y_{t.name}_{key}", 3, N)
                M = ca.MX.sym(f"M_{t.name}_{key}", 3, N)
                if key == "pendulum":
                    pos = funcs["pendulum"].map(N)(X[0, :], gvec)
                elif key == "slider" and t.kind == "coupled":
                    pos = funcs["slider"].map(N)(X[0, :], X[2, :], gvec)
                elif key == "slider":  # locked: the slider clamped at its equilibrium L
                    pos = funcs["slider"].map(N)(X[0, :], ca.repmat(Lsym, 1, N), gvec)
                else:
                    rv = ca.DM(self.rod_ref[t.name]) + ca.DM(rod_scale) * s_rod[t.name]
                    pos = funcs["rod"].map(N)(X[0, :], rv)
                residuals.append(ca.vec(M * (pos - Y)) / self.sigma0)
                data_syms += [Y, M]
                channels.append(key)
            data_syms.append(DT)
            self.layout.append({"trial": t, "nx": nx, "N": N, "off": off, "sc": sc, "channels": channels,
                                "model": model})

        prior_res = []
        p_of = {n: pvec[i] for i, n in enumerate(PARAMETER_NAMES)}
        for name, (mean, std) in spec.priors.items():
            if name == "g":
                g_expr = p_of["omega_s"] ** 2 * p_of["beta"] * p_of["L"] / p_of["alpha"]
                prior_res.append((g_expr - mean) / std)
            else:
                prior_res.append((p_of[name] - mean) / std)

        V = ca.vertcat(*[ca.vec(h) for h in head], *[ca.vec(z) for z in node_syms])
        P = ca.vertcat(*[ca.vec(d) for d in data_syms])
        e_data = ca.vertcat(*residuals)
        e = ca.vertcat(e_data, *prior_res) if prior_res else e_data
        gcon = ca.vertcat(*continuity)
        f = 0.5 * ca.sumsqr(e)
        self._data_syms = data_syms
        self.nV, self.ng, self.nP = V.numel(), gcon.numel(), P.numel()

        solver_opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                       "ipopt.max_iter": opts.max_iter, "ipopt.tol": opts.tol,
                       "ipopt.acceptable_tol": 1e-6, "ipopt.acceptable_iter": 3, "ipopt.mu_strategy": "adaptive", **opts.ipopt}
        self._progress = _Progress(self.nV, self.ng, self.nP, None)
        solver_opts["iteration_callback"] = self._progress
        J = ca.jacobian(e, V)
        if opts.hessian == "gauss-newton":
            sigma = ca.MX.sym("sigma")
            lam_g = ca.MX.sym("lam_g", self.ng)
            H = ca.triu(ca.mtimes(J.T, J))
            solver_opts["hess_lag"] = ca.Function("nlp_hess_l", {"x": V, "p": P, "lam_f": sigma, "lam_g": lam_g,
                                                                 "hess_gamma_x_x": sigma * H},
                                                  ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        self.solver = ca.nlpsol("joint_fit", "ipopt", {"x": V, "p": P, "f": f, "g": gcon}, solver_opts)
        # functions for the uncertainty and the report, built once with the solver
        self._jac = ca.Function("jacobians", [V, P], [J, ca.jacobian(gcon, V), e_data],
                                ["x", "p"], ["J", "A", "e"])
        self._unpack = ca.Function("unpack", [V], [pvec, gvec] + [ca.DM(self.rod_ref[t.name]) + ca.DM(rod_scale)
                                                                  * s_rod[t.name] for t in rod_trials])
        self._dp_ds = ca.Function("dp_ds", [V], [ca.jacobian(pvec, s)])
        self._rod_names = [t.name for t in rod_trials]
        self._n_s = n_s
        self.n_residuals = int(e_data.numel())

    def _step(self, model) -> ca.Function:
        F = model.step(self.substeps)
        if self.options.compile and self.options.hessian == "gauss-newton":
            F = compiled(F)
        return F

    @staticmethod
    def _state_floor(kind: str) -> np.ndarray:
        # smallest state scales: 1 mrad, 10 mrad/s, 0.1 mm, 1 mm/s
        if kind == "coupled":
            return np.array([1e-3, 1e-2, 1e-4, 1e-3])
        if kind == "locked":
            return np.array([1e-3, 1e-2])
        return np.array([1e-4, 1e-3])

    # --- data and initial guess ---------------------------------------------------------
    def _data_vector(self, eps: float, markers: dict | None = None) -> tuple[np.ndarray, int]:
        """The NLP's parameter vector; ``markers[(trial, channel)]`` replaces a trial's data."""
        parts = [np.array([eps])]
        n_obs = 0
        for lay in self.layout:
            t = lay["trial"]
            for key in lay["channels"]:
                data = t.markers[key] if markers is None else markers[(t.name, key)]
                Y = np.asarray(data, dtype=float).T  # (3, N)
                M = np.isfinite(Y).astype(float)
                n_obs += int(M.sum())
                parts += [np.nan_to_num(Y).ravel(order="F"), M.ravel(order="F")]
            parts.append(np.diff(t.time_s))
        return np.concatenate(parts), n_obs

    def _initial_vector(self, head: np.ndarray | None = None, states: dict | None = None) -> np.ndarray:
        """Start of the NLP: parameters, geometry (``head``, default the initial guess) and the nodes
        (``states[trial]``, default each trial's ``initial_states``)."""
        parts = [np.zeros(self.n_head) if head is None else head]
        for lay in self.layout:
            name = lay["trial"].name
            X0 = np.asarray(lay["trial"].initial_states if states is None else states[name], dtype=float)
            Z = (X0 - lay["off"]) / lay["sc"]
            parts.append(Z.T.ravel(order="F"))  # column-major of (nx, N)
        return np.concatenate(parts)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lbx = np.full(self.nV, -np.inf)
        ubx = np.full(self.nV, np.inf)
        for i, name in enumerate(self.free):
            if name in _LOG_PARAMS:
                lbx[i], ubx[i] = -5.0, 5.0  # a factor e^5 ~ 150 either way of the initial guess
            else:
                lbx[i] = 0.0
        return lbx, ubx

    # --- solve --------------------------------------------------------------------------
    def solve(self, *, progress: Callable[[str], None] | None = None, raise_on_failure: bool = True,
              uncertainty: bool = True) -> ShootingSolution:
        """Run the eps continuation, then the bias correction, and return the solution with its uncertainty.

        Bias correction (``options.bias_correction``): the smoothed friction
        and the RK4 steps make the model differ from the rig; on a stuck
        slider the smoothed force lets it creep. The non-smooth reference
        simulator (:func:`pendulum_rig.simulate_reference`, true stick-slip)
        is run at the fitted parameters from each trial's fitted initial
        state, its markers (through the fitted geometry, with the data's
        missing samples) are fitted by the same NLP at the last ``eps`` (warm
        started from the fit, its nodes at the simulated states), and the
        difference between that fit and the parameters simulated is the
        model's bias ``b``: the reported parameters are ``p - b``. A failed
        correction is reported in ``bias_status`` and leaves the fit as it is.

        Raises
        ------
        SolverError
            When the first stage ends without convergence (``raise_on_failure``; a later
            stage that fails degrades the fit to the last one that converged).
        """
        lbx, ubx = self._bounds()
        t0 = time.perf_counter()
        self._progress.report = progress
        x, lam, pvals, n_obs, stages, status, success, total_iter, cost = self._continuation(
            self._initial_vector(), None, self.options.eps_schedule, None, lbx, ubx)
        done = [st for st in stages if "parameters" in st]
        note = ""
        if not success and done:
            # degrade: keep the last stage that converged (x, pvals and the status are its own)
            failed = stages[len(done)]
            last = done[-1]
            note = (f"eps = {failed['eps']:g} did not converge ({failed['status']}): the fit stays at eps = "
                    f"{last['eps']:g}")
            status, success, cost = last["status"], True, last["cost"]
            pvals, n_obs = self._data_vector(last["eps"])
        if not success:
            if raise_on_failure:
                raise SolverError(status, total_iter, self._progress.last[0], self._progress.last[1],
                                  stage=f"eps = {stages[-1]['eps']:g}")
        eps = done[-1]["eps"] if done else self.options.eps_schedule[0]
        bias = None
        bias_status = "not run"
        if success and self.options.bias_correction:
            bias, bias_status, it = self._bias(x, lbx, ubx, eps)
            total_iter += it
            stages.append({"eps": eps, "status": bias_status, "iterations": it, "stage": "bias"})
        wall = time.perf_counter() - t0
        sol = self._solution(x, pvals, n_obs, lbx, ubx, status, success, total_iter, cost, wall, stages,
                             uncertainty, bias, bias_status)
        return dataclasses.replace(sol, eps=eps, note=note)

    def _continuation(self, x, lam, schedule, markers, lbx, ubx, label="eps"):
        """Solve at each ``eps`` of ``schedule`` in turn, warm-starting each from the last."""
        stages, total_iter = [], 0
        status, success, cost = "", False, float("nan")
        pvals = n_obs = None
        for eps in schedule:
            pvals, n_obs = self._data_vector(eps, markers)
            self._progress.iteration = 0
            self._progress.stage = f"{label}={eps:.0e}"
            self._progress.limit = None if lam is None and markers is None else self.options.stage_max_iter
            args = dict(x0=x, p=pvals, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
            if lam is not None:
                args.update(lam_x0=lam[0], lam_g0=lam[1])
            t_stage = time.perf_counter()
            sol = self.solver(**args)
            t_stage = time.perf_counter() - t_stage
            st = self.solver.stats()
            status = st["return_status"]
            if status == "User_Requested_Stop":  # our own iteration cap of a warm-started stage
                status = f"Maximum_Iterations_Exceeded (stage cap {self._progress.limit})"
            success = bool(st["success"]) or status == "Solved_To_Acceptable_Level"
            iters = int(st["iter_count"])
            total_iter += iters
            cost = float(sol["f"])
            stages.append({"eps": eps, "status": status, "iterations": iters, "cost": cost,
                           "wall_s": t_stage})  # own clock: CasADi records no t_wall_total with print_time off
            if not success:
                break
            x = np.asarray(sol["x"]).ravel()
            lam = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
            stages[-1]["parameters"] = np.asarray(self._unpack(np.clip(x, lbx, ubx))[0]).ravel()
        return x, lam, pvals, n_obs, stages, status, success, total_iter, cost

    def _reference_motion(self, x: np.ndarray) -> tuple[dict, dict]:
        """The reference simulator's states and markers at the fitted parameters and initial states."""
        out = self._unpack(x)
        p = NondimensionalParameters.from_vector(np.asarray(out[0]).ravel())
        phys = _physical(p)
        geometry = Geometry.from_vector(np.asarray(out[1]).ravel())
        rods = {name: RodGeometry(origin_mm=tuple(np.asarray(v).ravel()[:3]), yaw_rad=float(np.asarray(v).ravel()[3]))
                for name, v in zip(self._rod_names, out[2:])}
        states, markers, k = {}, {}, self.n_head
        for lay in self.layout:
            t = lay["trial"]
            x0 = lay["off"] + lay["sc"] * x[k:k + lay["nx"]]
            k += lay["nx"] * lay["N"]
            X = simulate_reference(t.kind, x0, phys, t.time_s, normal_force=self.options.model.normal_force).states
            states[t.name] = X
            for key in lay["channels"]:
                if key == "pendulum":
                    pos = geometry.pendulum_marker(X[:, 0])
                elif key == "slider":
                    pos = geometry.slider_marker(X[:, 0], X[:, 2] if t.kind == "coupled" else p.L)
                else:
                    pos = rods[t.name].marker(X[:, 0])
                pos[~np.all(np.isfinite(np.asarray(t.markers[key], dtype=float)), axis=1)] = np.nan
                markers[(t.name, key)] = pos
        return states, markers

    def _bias(self, x: np.ndarray, lbx, ubx, eps: float) -> tuple[list | None, str, int]:
        """The smoothed model's bias at the fit ``x`` (see :meth:`solve`): ``(b, status, iterations)``.

        ``b`` is a list like :meth:`_unpack`'s outputs: the parameters' bias
        (:data:`PARAMETER_NAMES` order), the swing-plane geometry's
        (:data:`GEOMETRY_NAMES` order) and each rod's.
        """
        x = np.clip(x, lbx, ubx)  # IPOPT's bound relaxation can leave a damping at -1e-10
        nh = self.n_head
        h_fit = x[:nh].copy()
        h = h_fit.copy()
        total = 0
        status = ""
        for _ in range(self.options.bias_iterations):
            # indirect inference: the head h whose reference motion the smoothed model fits as h_fit
            xk = x.copy()
            xk[:nh] = h
            try:
                states, markers = self._reference_motion(xk)
            except (RuntimeError, DataError) as exc:
                return None, f"reference simulation failed: {str(exc).splitlines()[0]}", total
            start = self._initial_vector(head=h, states=states)
            xb, _, _, _, _, status, ok, iters, _ = self._continuation(start, None, (eps,), markers, lbx, ubx,
                                                                      label="bias eps")
            total += iters
            if not ok:
                return None, f"refit of the reference motion: {status}", total
            h = np.clip(h + (h_fit - np.clip(xb, lbx, ubx)[:nh]), lbx[:nh], ubx[:nh])
        xk = x.copy()
        xk[:nh] = h
        fit = [np.asarray(v).ravel() for v in self._unpack(x)]
        true = [np.asarray(v).ravel() for v in self._unpack(xk)]
        return [a - b for a, b in zip(fit, true)], status, total

    def _solution(self, x, pvals, n_obs, lbx, ubx, status, success, iters, cost, wall, stages, uncertainty,
                  bias=None, bias_status=""):
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor): put the iterate back inside them
        x = np.clip(x, lbx, ubx)
        out = self._unpack(x)
        p_fit = np.asarray(out[0]).ravel()
        p = model_p = NondimensionalParameters.from_vector(p_fit)
        g_fit = np.asarray(out[1]).ravel()
        rod_fit = [np.asarray(v).ravel() for v in out[2:]]
        if bias is not None:
            try:
                p = NondimensionalParameters.from_vector(_corrected(p_fit, bias[0], self.free))
                # the geometry is kinematics, not model: its corrected value is what the estimators use
                g_fit = g_fit - bias[1]
                rod_fit = [r - b for r, b in zip(rod_fit, bias[2:])]
            except DataError as exc:
                bias, bias_status = None, f"correction left the valid range ({exc.field}): not applied"
        geometry = Geometry.from_vector(g_fit) if any(lay["trial"].kind != "slider" for lay in self.layout) else None
        rods = {name: RodGeometry(origin_mm=tuple(v[:3]), yaw_rad=float(v[3])) for name, v in zip(self._rod_names,
                                                                                                 rod_fit)}
        states, k = {}, self.n_head
        for lay in self.layout:
            n = lay["nx"] * lay["N"]
            Z = x[k:k + n].reshape(lay["N"], lay["nx"])
            states[lay["trial"].name] = lay["off"] + lay["sc"] * Z
            k += n
        J, A, e = self._jac(x, pvals)
        e = np.asarray(e).ravel()
        dof = max(n_obs - (self.nV - self.ng), 1)
        s2 = float(e @ e) / dof
        sigma_mm = self.sigma0 * math.sqrt(s2)
        # per-trial, per-channel residual RMS (mm)
        res_rms, k = {}, 0
        for lay in self.layout:
            for key in lay["channels"]:
                n = 3 * lay["N"]
                seg = e[k:k + n] * self.sigma0
                m = np.isfinite(np.asarray(lay["trial"].markers[key]).T.ravel(order="F"))
                res_rms[f"{lay['trial'].name}.{key}"] = float(np.sqrt(np.mean(seg[m] ** 2)))
                k += n
        at_bounds = {}
        for i, name in enumerate(self.free):
            if np.isfinite(lbx[i]) and x[i] - lbx[i] < 1e-6:
                at_bounds[name] = "at lower bound"
            elif np.isfinite(ubx[i]) and ubx[i] - x[i] < 1e-6:
                at_bounds[name] = "at upper bound"
        cov_p = cov_d = corr = cov_pg = None
        if uncertainty and success:
            cov_h = self._covariance(_dm_to_scipy(J), _dm_to_scipy(A), s2, [i for i, n in enumerate(self.free)
                                                                             if n in at_bounds])
            if cov_h is not None:
                T = np.asarray(self._dp_ds(x))
                # (parameters, geometry) from their scaled variables: p = p(s), g = g_ref + g_scale sg
                n_s = self._n_s
                Jh = np.zeros((len(PARAMETER_NAMES) + len(GEOMETRY_NAMES), cov_h.shape[0]))
                Jh[:len(PARAMETER_NAMES), :n_s] = T
                for j, i in enumerate(self.g_free):
                    Jh[len(PARAMETER_NAMES) + i, n_s + j] = self.g_scale[i]
                cov_pg = Jh @ cov_h @ Jh.T
                cov_s = cov_h[:n_s, :n_s]
                cov_p = T @ cov_s @ T.T
                sd = np.sqrt(np.maximum(np.diag(cov_s), 0))
                with np.errstate(invalid="ignore", divide="ignore"):
                    corr = cov_s / np.outer(sd, sd)
                cov_d = _derived_covariance(p, cov_p)
        return ShootingSolution(parameters=p, geometry=geometry, rods=rods, states=states, status=status,
                                success=success, iterations=iters, cost=cost, wall_s=wall, stages=tuple(stages),
                                cov_params=cov_p, cov_derived=cov_d, free_names=self.free, correlation=corr,
                                cov_model=cov_pg,
                                sigma_mm=sigma_mm, at_bounds=at_bounds, residual_rms_mm=res_rms,
                                n_observations=n_obs, model_parameters=model_p,
                                bias=None if bias is None else bias[0],
                                geometry_bias=None if bias is None else bias[1], bias_status=bias_status)

    def _covariance(self, J: sp.csc_matrix, A: sp.csc_matrix, s2: float, held: list[int]) -> np.ndarray | None:
        """Covariance of the free parameters' and the geometry's variables by eliminating the shooting nodes.

        Every node after a trial's first is fixed by the continuity
        constraints, so ``dX_dep / dtheta = -A_dep^{-1} A_free`` with
        ``theta`` the parameters, the geometry and each trial's initial state.
        ``A_dep`` is block lower-bidiagonal (the RK4 step Jacobians below a
        diagonal of ``-I``), so its LU in natural order has no fill. The
        reduced Jacobian ``J_free + J_dep dX_dep/dtheta`` gives the
        Gauss-Newton covariance ``s^2 (J_r^T J_r)^{-1}``; parameters on a bound
        are held (dropped from ``theta``) and get no variance.
        """
        free = list(range(self.n_head))
        k = self.n_head
        for lay in self.layout:
            free += list(range(k, k + lay["nx"]))
            k += lay["nx"] * lay["N"]
        dep = np.setdiff1d(np.arange(self.nV), free)
        keep = [i for i in free if i not in set(held)]
        A_dep = A[:, dep].tocsc()
        if A_dep.shape[0] != A_dep.shape[1]:
            return None
        try:
            lu = spla.splu(A_dep, permc_spec="NATURAL")
            D = -lu.solve(A[:, keep].toarray())
        except RuntimeError:
            return None
        Jr = J[:, keep].toarray() + J[:, dep] @ D
        try:
            info = Jr.T @ Jr
            cov_all = np.linalg.inv(info) * s2
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(cov_all)):
            return None
        n = self._n_s + len(self.g_free)   # the parameters' and the swing-plane geometry's variables
        cov = np.zeros((n, n))
        rows = [keep.index(i) if i in keep else None for i in range(n)]
        for a, ra in enumerate(rows):
            for b, rb in enumerate(rows):
                if ra is not None and rb is not None:
                    cov[a, b] = cov_all[ra, rb]
        return 0.5 * (cov + cov.T)


def _corrected(p_fit: np.ndarray, bias: np.ndarray, free) -> np.ndarray:
    """``p_fit - bias``, the damping parameters kept at or above zero (their physical bound)."""
    out = p_fit - bias
    for name in ("delta1", "delta2", "eta", "mu"):
        i = PARAMETER_NAMES.index(name)
        out[i] = max(out[i], 0.0)
    return out


def _derived_covariance(p: NondimensionalParameters, cov_p: np.ndarray) -> np.ndarray:
    """Delta-method covariance of (zeta_theta, zeta_q, omega_q/omega_theta, Omega_r)."""
    v = ca.SX.sym("v", len(PARAMETER_NAMES))
    P = {n: v[i] for i, n in enumerate(PARAMETER_NAMES)}
    ratio = ca.sqrt(P["beta"] * P["gamma"] / P["alpha"])
    d = ca.vertcat(P["delta1"] / 2, P["eta"] / (2 * ratio), ratio, ratio * P["omega_s"])
    D = np.asarray(ca.Function("d", [v], [ca.jacobian(d, v)])(p.to_vector()))
    return D @ cov_p @ D.T
