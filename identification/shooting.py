"""Joint identification by direct multiple shooting (CasADi; condensed Gauss-Newton, IPOPT).

One NLP fits every calibration trial of a rig at once against the raw 3-D
marker positions:

* decision variables: the free parameters (scaled to O(1): log form for the
  strictly positive ``alpha, beta, gamma, omega_s, L``, a linear scale with a
  bound at zero for the damping ``delta1, delta2, eta, mu``), the geometry
  (pivot, swing-plane yaw, marker offsets; one rod per horizontal-slider
  trial), and a shooting node per sample of every trial (states scaled by the
  measured states' spread);
* constraints: continuity of each trial's RK4 samples (one compiled kernel
  mapped over the trial, interval lengths from the timestamps);
* cost: the marker residuals through the geometry model divided by the noise
  level, missing samples masked per channel, plus the ``[known]`` priors;
* gravity ties the scales, ``g = omega_s^2 beta L / alpha``: with ``g`` known
  one parameter (``beta`` unless the manifest fixes it) is derived, not fitted.

The problem is built once per rig (:class:`ShootingProblem`); the data,
masks, intervals and the friction smoothing ``eps`` are inputs of its kernels
(and parameters of IPOPT's NLP), so the continuation on ``eps`` (smooth first,
then sharper, each stage warm-started from the last) and the bias refit (other
marker data) reuse them.

Solver. The default is Bock's generalised Gauss-Newton method with
condensing (:mod:`identification.condensed`): small compiled kernels give the
RK4 samples and the marker residuals with their Jacobians node by node, each
trial's nodes are eliminated through the linearised continuity constraints,
and the step solves a dense least-squares problem in the head variables and
each trial's first node (an active set holds parameters on their bounds; a
line search on the exact l1 merit function globalises it). The cost of an
iteration is linear in the number of samples. IPOPT (the NLP built with MX,
once, only when needed) solves a stage the Gauss-Newton iteration did not
(``fallback``), and is the solver of ``hessian="exact"`` (the exact Hessian of
the Lagrangian) and of ``solver="ipopt"`` (the Gauss-Newton Hessian ``J^T J``,
the fit as it was before the condensed solver); ``scripts/bench_identify.py``
measures them.

Uncertainty. At the solution, the condensed system is the Gauss-Newton
information matrix of the parameters, the geometry and each trial's initial
state (the shooting nodes eliminated through the continuity constraints); its
inverse is scaled by the residual variance. Parameters on a bound are held
there and reported as such, with no variance.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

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
from pendulum_rig.errors import FitError
from pendulum_rig.interrupt import solver_interrupts

from .condensed import Condensed, Linearisation, StageResult, TrialLinearisation, solve_stage

__all__ = ["ShootingOptions", "ShootingProblem", "TrialData", "ParameterSpec", "ShootingSolution",
           "choose_substeps"]

_LOG_PARAMS = ("alpha", "beta", "gamma", "omega_s", "L")
_DERIVE_ORDER = ("beta", "alpha", "L", "omega_s")
_YAW_SCALE = 1e-3  # rad per unit of the scaled yaw: 1 mrad moves a marker ~0.4 mm


@dataclass(frozen=True, kw_only=True)
class ShootingOptions:
    """Options of the joint multiple-shooting fit (keyword arguments, validated).

    Attributes
    ----------
    hessian : {"gauss-newton", "exact"}
        ``"gauss-newton"`` (default): the generalised Gauss-Newton Hessian
        ``J^T J``, by the condensed Gauss-Newton iteration (or IPOPT with
        ``solver="ipopt"``). ``"exact"``: IPOPT with the exact Hessian of the
        Lagrangian (uncompiled; ``solver`` is then ignored).
    solver : {"gauss-newton", "ipopt"}
        Algorithm of the Gauss-Newton fit: ``"gauss-newton"`` (default),
        Bock's condensed Gauss-Newton SQP (:mod:`identification.condensed`),
        whose iteration costs time linear in the samples; ``"ipopt"``, IPOPT
        on the whole NLP with the ``J^T J`` Hessian (its build and its sparse
        KKT factorisation grow faster than the data; kept for comparison).
    fallback : bool
        Hand a stage the Gauss-Newton iteration does not solve (iteration
        limit, failed line search, a non-finite evaluation) to IPOPT, from the
        stage's start (default True). IPOPT's NLP is built then, once.
    substeps : int or None
        RK4 sub-steps per sample; None (default) chooses them per rig
        (:func:`choose_substeps`: the smallest of 2, 4, 8, 16, 32 that keeps
        the step inside the slider's period and the smoothed friction's
        stiffness at the last ``eps``).
    eps_schedule : tuple of float
        Friction smoothing widths, solved in order, each warm-started from the
        previous. When a later stage does not converge (the sharpest smoothing
        can stall the fit on a long-stuck slider), the fit degrades to the last
        stage that did, says so, and the bias correction covers the larger
        smoothing; only a failed first stage is a failure.
    max_iter : int
        Iterations of the first stage (Gauss-Newton steps, or IPOPT's).
    stage_max_iter : int
        Iterations of each later, warm-started stage and of the bias refit
        (they converge in a few; one that has not by then is cycling).
    tol : float
        IPOPT tolerance (``ipopt.tol``).
    step_tol : float
        Gauss-Newton convergence: the step changes the fitted residuals by
        ``|J dV| <= step_tol`` (in units of the marker noise, so no variable
        moves by more than ``step_tol`` of its standard deviation when the
        residuals are at the noise level); default 1e-6.
    constr_tol : float
        Gauss-Newton convergence: largest continuity defect, in units of each
        state's spread over its trial; default 1e-8.
    model : ModelOptions
        Friction form and smoothing kind (its ``eps`` is replaced by the schedule).
    compile : bool
        Run the kernels (the RK4 sample with its Jacobians, the marker
        residuals with theirs) as compiled C (:func:`pendulum_rig.compiled.compiled`;
        10-20 times faster than CasADi's virtual machine). IPOPT's exact
        Hessian needs second derivatives and always runs uncompiled.
    ipopt : dict
        Extra IPOPT options (``{"ipopt.linear_solver": ...}``).
    bias_correction : bool
        Estimate the bias of the smoothed model by refitting it to the
        non-smooth reference simulator's motion at the fitted parameters
        (:meth:`ShootingProblem.solve`), report the parameters corrected by
        it and count a share of it in their standard deviation.
    bias_iterations : int
        Refits of the bias correction (indirect inference; 1 is a first-order
        correction).
    bias_std_fraction : float
        That share: ``std^2 = std_noise^2 + (bias_std_fraction * bias)^2``
        (the correction is a first-order estimate of a trajectory-dependent
        bias; see the README's coverage study).
    """

    hessian: str = "gauss-newton"
    solver: str = "gauss-newton"
    fallback: bool = True
    substeps: int | None = None
    eps_schedule: tuple = (1e-2, 3e-3, 1e-3)
    max_iter: int = 200
    stage_max_iter: int = 60
    tol: float = 1e-8
    step_tol: float = 1e-6
    constr_tol: float = 1e-8
    model: ModelOptions = ModelOptions()
    compile: bool = True
    ipopt: dict = field(default_factory=dict)
    bias_correction: bool = True
    bias_iterations: int = 1
    bias_std_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.hessian not in ("gauss-newton", "exact"):
            raise DataError(None, "hessian", "'gauss-newton' or 'exact'", repr(self.hessian))
        if self.solver not in ("gauss-newton", "ipopt"):
            raise DataError(None, "solver", "'gauss-newton' or 'ipopt'", repr(self.solver))
        if self.substeps is not None and (not isinstance(self.substeps, int) or self.substeps < 1):
            raise DataError(None, "substeps", "a positive integer or None (chosen per rig)", repr(self.substeps))
        if not (self.bias_std_fraction >= 0 and math.isfinite(self.bias_std_fraction)):
            raise DataError(None, "bias_std_fraction", "a non-negative number", repr(self.bias_std_fraction))
        if not self.eps_schedule or any(not (e > 0) for e in self.eps_schedule):
            raise DataError(None, "eps_schedule", "one or more positive smoothing widths", repr(self.eps_schedule))
        for name in ("max_iter", "stage_max_iter", "bias_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise DataError(None, name, "a positive iteration count", repr(v))
        for name in ("tol", "step_tol", "constr_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise DataError(None, name, "a positive tolerance", repr(v))

    @property
    def uses_gauss_newton(self) -> bool:
        """Whether the stages are solved by the condensed Gauss-Newton iteration (else by IPOPT)."""
        return self.hessian == "gauss-newton" and self.solver == "gauss-newton"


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
    :data:`GEOMETRY_NAMES` order). ``timings`` holds wall times (s): ``fit``
    (the eps continuation), ``bias`` (of which ``bias_reference``, the
    reference simulation), ``covariance`` (the solution's residuals and
    covariance) and ``ipopt_build`` when IPOPT's NLP was built. The estimators run the smoothed model with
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
    timings: dict = field(default_factory=dict)


def _jac_t(y: ca.SX, x: ca.SX) -> ca.SX:
    """``dy/dx`` transposed and dense: its column-major entries are the Jacobian's rows (see :class:`_Mapped`)."""
    return ca.densify(ca.jacobian(y, x).T)


class _Mapped:
    """A kernel mapped over ``n`` samples, evaluated straight into numpy arrays (``Function.buffer``).

    Calling it with per-sample inputs ``(n, k)`` (or one shared value,
    broadcast) returns per-sample outputs: ``(n, r)`` for an ``r``-vector,
    ``(n, r, c)`` for an ``r x c`` matrix given transposed by :func:`_jac_t`.
    The output arrays are reused by the next call: copy what must outlive it.
    Converting CasADi's DM outputs instead costs more than the kernels
    themselves on a long trial (the entries pass through Python lists).
    """

    def __init__(self, fun: ca.Function, n: int):
        self.n = n
        self.fun = fun.map(n)
        self._buf, self._eval = self.fun.buffer()
        self._in = [np.zeros((n, fun.sparsity_in(i).numel())) for i in range(fun.n_in())]
        self._out = []
        for i in range(fun.n_out()):
            sp_out = fun.sparsity_out(i)
            shape = (n, sp_out.size1()) if sp_out.size2() == 1 else (n, sp_out.size2(), sp_out.size1())
            self._out.append(np.zeros(shape))
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, *args) -> list[np.ndarray]:
        for a, v in zip(self._in, args):
            a[...] = np.reshape(v, (self.n, -1)) if np.ndim(v) and np.size(v) == a.size else np.ravel(v)[None, :]
        self._eval()
        return self._out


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


class ShootingProblem:
    """The joint multiple-shooting problem of one rig, built once.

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

    Notes
    -----
    The variables are ``V = (h, Z_1, Z_2, ...)``: the head ``h`` (the scaled
    parameters ``s``, the free swing-plane geometry ``sg``, each rod's
    ``s_rod``) and each trial's nodes, column-major ``(nx, N)``. Building
    makes the head functions and, per trial, compiled kernels mapped over its
    samples (:meth:`_kernels`: the RK4 sample, alone and with its Jacobians
    in the state and the nine parameters; all the trial's marker channels,
    alone and with their Jacobians in the state and in the parameters,
    geometry and rod); IPOPT's MX NLP is built only when IPOPT is asked for
    (:meth:`_ipopt_solver`).
    """

    def __init__(self, trials, spec: ParameterSpec, geometry: Geometry | None, rods: dict, sigma_mm: float, *,
                 options: ShootingOptions = ShootingOptions()):
        self.trials = tuple(trials)
        self.spec = spec
        self.options = options
        if not self.trials:
            raise DataError(None, "trials", "at least one trial", "none")
        for t in self.trials:
            if np.asarray(t.time_s).size < 2:
                raise DataError(None, f"{t.name}.time_s", "at least two samples", f"{np.asarray(t.time_s).size}")
        self.sigma0 = max(float(sigma_mm), 0.02)  # normalisation only: noise-free data still scales sanely
        rate = max(1.0 / float(np.median(np.diff(t.time_s))) for t in self.trials)
        self.substeps = options.substeps or choose_substeps(spec.initial, rate, options.eps_schedule[-1])
        self._ipopt = None
        self._ipopt_build_s = None
        self._report = None
        self._build(geometry, rods)

    # --- construction ------------------------------------------------------------------
    def _param_expr(self, s, kind=ca.MX):
        """The nine parameters (:data:`PARAMETER_NAMES` order) as expressions of the scaled ``s`` (SX or MX)."""
        spec = self.spec
        p0 = spec.initial.to_dict()
        expr = {}
        for i, name in enumerate(self.free):
            if name in _LOG_PARAMS:
                expr[name] = p0[name] * ca.exp(s[i])
            else:
                expr[name] = self.lin_scale[name] * s[i]
        for name, value in spec.fixed.items():
            expr[name] = kind(value)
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

    def _prior_expr(self, pvec):
        """The priors' normalised residuals (``spec.priors`` order) of the parameters ``pvec``."""
        p_of = {n: pvec[i] for i, n in enumerate(PARAMETER_NAMES)}
        out = []
        for name, (mean, std) in self.spec.priors.items():
            if name == "g":
                out.append((p_of["omega_s"] ** 2 * p_of["beta"] * p_of["L"] / p_of["alpha"] - mean) / std)
            else:
                out.append((p_of[name] - mean) / std)
        return out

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
        self._rod_scale = np.array([1.0, 1.0, 1.0, _YAW_SCALE])
        self._rod_names = [t.name for t in rod_trials]

        # the head: s, sg, then 4 per rod
        n_s = len(self.free)
        self._n_s = n_s
        self.n_head = nh = n_s + len(g_free) + 4 * len(rod_trials)
        self._rod_slice = {t.name: slice(n_s + len(g_free) + 4 * i, n_s + len(g_free) + 4 * i + 4)
                           for i, t in enumerate(rod_trials)}
        # geometry and rods are affine in the head: value = ref + H h
        self._Hg = np.zeros((len(GEOMETRY_NAMES), nh))
        for j, i in enumerate(g_free):
            self._Hg[i, n_s + j] = g_scale[i]
        self._Hrod = {}
        for name, sl in self._rod_slice.items():
            H = np.zeros((4, nh))
            H[np.arange(4), np.arange(sl.start, sl.stop)] = self._rod_scale
            self._Hrod[name] = H
        h = ca.SX.sym("h", nh)
        pvec = self._param_expr(h[:n_s], ca.SX)
        prior = self._prior_expr(pvec)
        prior = ca.vertcat(*prior) if prior else ca.SX(0, 1)
        self._head = ca.Function("head", [h], [pvec, ca.jacobian(pvec, h), prior, ca.jacobian(prior, h)],
                                 ["h"], ["p", "dp_dh", "prior", "dprior_dh"])
        self.n_priors = int(prior.numel())

        self.layout = []
        k = nh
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
            channels = [key for key in ("pendulum", "slider", "rod") if key in t.markers]
            lay = {"trial": t, "nx": nx, "N": N, "off": off, "sc": sc, "channels": channels, "model": model,
                   "k0": k}
            lay.update(self._kernels(t, model, channels))
            self.layout.append(lay)
            k += nx * N
        self.nV = k
        self.ng = sum(lay["nx"] * (lay["N"] - 1) for lay in self.layout)
        self.n_residuals = sum(3 * lay["N"] * len(lay["channels"]) for lay in self.layout)
        self._cache = None   # (x, data key, Linearisation) of the last linearisation

    def _kernels(self, t: TrialData, model, channels) -> dict:
        """A trial's kernels, mapped over its samples (:class:`_Mapped`).

        ``step(x, p, dt, eps) -> x_next`` and ``step_jac -> (x_next,
        dx_next/dx, dx_next/dp)`` over the ``N - 1`` intervals; ``markers(x,
        q) -> pos`` and ``markers_jac -> (pos, dpos/dx, dpos/dq)`` over the
        ``N`` samples, with ``pos`` all the trial's channels stacked (3 rows
        each) and ``q = (p, geometry, rod)`` (9 + 8 + 4).
        """
        nx, N = model.n_states, t.time_s.size
        x = ca.SX.sym("x", nx)
        p = ca.SX.sym("p", len(PARAMETER_NAMES))
        dt = ca.SX.sym("dt")
        eps = ca.SX.sym("eps")
        xn = model.step(self.substeps)(x, ca.DM.zeros(model.n_dof, 1), p, dt, eps)
        tag = f"{t.kind}_{self.substeps}"
        step_jac = ca.Function(f"gn_step_jac_{tag}", [x, p, dt, eps], [xn, _jac_t(xn, x), _jac_t(xn, p)])
        step = ca.Function(f"gn_step_{tag}", [x, p, dt, eps], [xn])
        funcs = marker_functions()
        q = ca.SX.sym("q", len(PARAMETER_NAMES) + len(GEOMETRY_NAMES) + 4)
        qp, qg, qr = q[:9], q[9:17], q[17:21]
        pos = []
        for key in channels:
            if key == "pendulum":
                pos.append(funcs["pendulum"](x[0], qg))
            elif key == "slider" and t.kind == "coupled":
                pos.append(funcs["slider"](x[0], x[2], qg))
            elif key == "slider":  # locked: the slider clamped at its equilibrium L
                pos.append(funcs["slider"](x[0], qp[PARAMETER_NAMES.index("L")], qg))
            else:
                pos.append(funcs["rod"](x[0], qr))
        pos = ca.vertcat(*pos)
        ctag = f"{t.kind}_{'_'.join(channels)}"
        mark_jac = ca.Function(f"gn_markers_jac_{ctag}", [x, q], [pos, _jac_t(pos, x), _jac_t(pos, q)])
        mark = ca.Function(f"gn_markers_{ctag}", [x, q], [pos])
        if self.options.compile:
            step_jac, step, mark_jac, mark = (compiled(f, jacobian=False) for f in (step_jac, step, mark_jac, mark))
        return {"step_jac": _Mapped(step_jac, N - 1), "step": _Mapped(step, N - 1),
                "markers_jac": _Mapped(mark_jac, N), "markers": _Mapped(mark, N)}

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

    # --- IPOPT (built on first use) -------------------------------------------------------
    def _nlp(self) -> dict:
        """The whole NLP in MX: ``{"x", "p", "f", "g", "e"}`` (``e`` the residuals, priors last).

        The parameter vector ``p`` is :meth:`_data_vector`'s; the variables and
        constraints are ordered as the condensed solver's.
        """
        funcs = marker_functions()
        n_s = self._n_s
        s = ca.MX.sym("s", n_s)
        sg = ca.MX.sym("sg", len(self.g_free))
        s_rod = {name: ca.MX.sym(f"srod_{name}", 4) for name in self._rod_names}
        pvec = self._param_expr(s, ca.MX)
        gvec_parts, j = [], 0
        for i in range(len(GEOMETRY_NAMES)):
            if i in self.g_free:
                gvec_parts.append(self.g_ref[i] + self.g_scale[i] * sg[j])
                j += 1
            else:
                gvec_parts.append(ca.MX(self.g_ref[i]))
        gvec = ca.vertcat(*gvec_parts)
        Lsym = pvec[PARAMETER_NAMES.index("L")]
        eps = ca.MX.sym("eps")
        data_syms, head = [eps], [s, sg] + [s_rod[name] for name in self._rod_names]
        node_syms, residuals, continuity = [], [], []
        for lay in self.layout:
            t, model, N, nx = lay["trial"], lay["model"], lay["N"], lay["nx"]
            off, sc = lay["off"], lay["sc"]
            Z = ca.MX.sym(f"Z_{t.name}", nx, N)
            node_syms.append(Z)
            X = ca.repmat(ca.DM(off), 1, N) + ca.repmat(ca.DM(sc), 1, N) * Z
            DT = ca.MX.sym(f"DT_{t.name}", 1, N - 1)
            F = self._step(model).map(N - 1)
            Xn = F(X[:, :-1], ca.DM.zeros(model.n_dof, 1), pvec, DT, eps)
            continuity.append(ca.vec((Xn - X[:, 1:]) / ca.repmat(ca.DM(sc), 1, N - 1)))
            for key in lay["channels"]:
                Y = ca.MX.sym(f"Y_{t.name}_{key}", 3, N)
                M = ca.MX.sym(f"M_{t.name}_{key}", 3, N)
                if key == "pendulum":
                    pos = funcs["pendulum"].map(N)(X[0, :], gvec)
                elif key == "slider" and t.kind == "coupled":
                    pos = funcs["slider"].map(N)(X[0, :], X[2, :], gvec)
                elif key == "slider":
                    pos = funcs["slider"].map(N)(X[0, :], ca.repmat(Lsym, 1, N), gvec)
                else:
                    rv = ca.DM(self.rod_ref[t.name]) + ca.DM(self._rod_scale) * s_rod[t.name]
                    pos = funcs["rod"].map(N)(X[0, :], rv)
                residuals.append(ca.vec(M * (pos - Y)) / self.sigma0)
                data_syms += [Y, M]
            data_syms.append(DT)
        prior = self._prior_expr(pvec)
        V = ca.vertcat(*[ca.vec(v) for v in head], *[ca.vec(z) for z in node_syms])
        P = ca.vertcat(*[ca.vec(d) for d in data_syms])
        e = ca.vertcat(*residuals, *prior)
        return {"x": V, "p": P, "f": 0.5 * ca.sumsqr(e), "g": ca.vertcat(*continuity), "e": e}

    def _ipopt_solver(self) -> ca.Function:
        """IPOPT on the whole NLP (built once, on first use: tens of seconds on a long 200 Hz rig)."""
        if self._ipopt is not None:
            return self._ipopt
        opts = self.options
        nlp = self._nlp()
        V, P = nlp["x"], nlp["p"]
        solver_opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                       "ipopt.max_iter": opts.max_iter, "ipopt.tol": opts.tol,
                       "ipopt.acceptable_tol": 1e-6, "ipopt.acceptable_iter": 3, "ipopt.mu_strategy": "adaptive",
                       **opts.ipopt}
        self._progress = _Progress(self.nV, self.ng, int(P.numel()), None)
        solver_opts["iteration_callback"] = self._progress
        if opts.hessian == "gauss-newton":
            J = ca.jacobian(nlp["e"], V)
            sigma = ca.MX.sym("sigma")
            lam_g = ca.MX.sym("lam_g", self.ng)
            H = ca.triu(ca.mtimes(J.T, J))
            solver_opts["hess_lag"] = ca.Function("nlp_hess_l", {"x": V, "p": P, "lam_f": sigma, "lam_g": lam_g,
                                                                 "hess_gamma_x_x": sigma * H},
                                                  ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        self._ipopt = ca.nlpsol("joint_fit", "ipopt", {"x": V, "p": P, "f": nlp["f"], "g": nlp["g"]}, solver_opts)
        return self._ipopt

    # --- data and initial guess ---------------------------------------------------------
    def _data(self, eps: float, markers: dict | None = None) -> dict:
        """The data of a stage: ``eps`` and per trial the stacked channels.

        ``markers[(trial, channel)]`` replaces a trial's data (the bias refit).
        Per trial: ``Y`` (m, N) mm with missing samples as 0, ``M`` (m, N) the
        mask, their transposes ``YT`` and ``WT = M^T / sigma0`` (N, m) and ``dt`` (N - 1,).
        """
        trials, n_obs = [], 0
        for lay in self.layout:
            t = lay["trial"]
            Ys = []
            for key in lay["channels"]:
                data = t.markers[key] if markers is None else markers[(t.name, key)]
                Ys.append(np.asarray(data, dtype=float).T)  # (3, N)
            Y = np.vstack(Ys)
            M = np.isfinite(Y).astype(float)
            n_obs += int(M.sum())
            Y = np.nan_to_num(Y)
            # the kernels' layout, one row per sample: YT, WT (N, m)
            trials.append({"Y": Y, "M": M, "YT": np.ascontiguousarray(Y.T), "WT": np.ascontiguousarray(M.T) / self.sigma0,
                           "dt": np.diff(t.time_s)})
        return {"eps": float(eps), "trials": trials, "n_obs": n_obs, "key": (float(eps), markers is None)}

    def _data_vector(self, data: dict) -> np.ndarray:
        """IPOPT's parameter vector (:meth:`_nlp` order) of a stage's :meth:`_data`."""
        parts = [np.array([data["eps"]])]
        for lay, d in zip(self.layout, data["trials"]):
            for c in range(len(lay["channels"])):
                parts += [d["Y"][3 * c:3 * c + 3].ravel(order="F"), d["M"][3 * c:3 * c + 3].ravel(order="F")]
            parts.append(d["dt"])
        return np.concatenate(parts)

    def _initial_vector(self, head: np.ndarray | None = None, states: dict | None = None) -> np.ndarray:
        """Start of the fit: parameters, geometry (``head``, default the initial guess) and the nodes
        (``states[trial]``, default each trial's ``initial_states``).

        The default head is the initial guess itself: the log parameters at 0
        and the damping at ``s = guess / scale`` (1 unless the guess is below
        its floor). Starting the damping at 0, on its bound, as the fit did
        before, costs the first stage about 10 more iterations (15 against 6 on
        the sample rig and the 200 Hz rig, to the same optimum).
        """
        if head is None:
            head = np.zeros(self.n_head)
            head[:self._n_s] = self._s_of_p(self.spec.initial)
        parts = [head]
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

    # --- evaluation ---------------------------------------------------------------------
    def _unpack(self, x: np.ndarray) -> list[np.ndarray]:
        """Parameters (:data:`PARAMETER_NAMES`), geometry (:data:`GEOMETRY_NAMES`) and each rod of ``x``
        (the whole vector or its head)."""
        h = np.asarray(x, dtype=float)[:self.n_head]
        p = self._head(h)[0].full().ravel()
        out = [p, self.g_ref + self._Hg @ h]
        out += [self.rod_ref[name] + self._Hrod[name] @ h for name in self._rod_names]
        return out

    def _q(self, lay, p, gv, h):
        rod = self.rod_ref[lay["trial"].name] + self._Hrod[lay["trial"].name] @ h if lay["trial"].kind == "slider" \
            else np.zeros(4)
        return np.concatenate([p, gv, rod])

    def _nodes(self, x, lay) -> np.ndarray:
        """The trial's states ``X`` (N, nx) of ``x``."""
        k0, N, nx = lay["k0"], lay["N"], lay["nx"]
        return lay["off"] + lay["sc"] * x[k0:k0 + nx * N].reshape(N, nx)

    def _evaluate(self, x: np.ndarray, data: dict):
        """``(cost, |g|_1, max |g|)`` at ``x`` (no derivatives); None when something is not finite."""
        h = x[:self.n_head]
        out = self._head(h)
        p = out[0].full().ravel()
        rp = out[2].full().ravel()
        gv = self.g_ref + self._Hg @ h
        cost, l1, inf = 0.5 * float(rp @ rp), 0.0, 0.0
        eps = data["eps"]
        for lay, d in zip(self.layout, data["trials"]):
            X = self._nodes(x, lay)
            (Xn,) = lay["step"](X[:-1], p, d["dt"], eps)
            g = (Xn - X[1:]) / lay["sc"]
            (pos,) = lay["markers"](X, self._q(lay, p, gv, h))
            e = d["WT"] * (pos - d["YT"])
            cost += 0.5 * float(np.sum(e * e))
            ag = np.abs(g)
            l1 += float(ag.sum())
            inf = max(inf, float(ag.max()))
        if not (math.isfinite(cost) and math.isfinite(l1)):
            return None
        return cost, l1, inf

    def _linearise(self, x: np.ndarray, data: dict) -> Linearisation | None:
        """The Gauss-Newton linearisation at ``x`` (:class:`identification.condensed.Linearisation`)."""
        h = x[:self.n_head]
        out = self._head(h)
        p = out[0].full().ravel()
        Hp = out[1].full()
        rp = out[2].full().ravel()
        Jp = out[3].full().reshape(self.n_priors, self.n_head)
        gv = self.g_ref + self._Hg @ h
        eps = data["eps"]
        trials = []
        for lay, d in zip(self.layout, data["trials"]):
            sc = lay["sc"]
            X = self._nodes(x, lay)
            Xn, A, Bp = lay["step_jac"](X[:-1], p, d["dt"], eps)
            g = (Xn - X[1:]) / sc                                           # (N-1, nx)
            # scaled nodes: dZ_{k+1} = S^-1 A S dZ_k + S^-1 B dh
            A = A * (sc[None, None, :] / sc[None, :, None])
            B = np.matmul(Bp, Hp) / sc[None, :, None]
            name = lay["trial"].name
            Hq = np.vstack([Hp, self._Hg, self._Hrod[name] if name in self._Hrod else np.zeros((4, self.n_head))])
            pos, Px, Pq = lay["markers_jac"](X, self._q(lay, p, gv, h))
            W = d["WT"]                                                       # (N, m)
            E = W[:, :, None] * Px * sc[None, None, :]
            D = W[:, :, None] * np.matmul(Pq, Hq)
            e = W * (pos - d["YT"])
            trials.append(TrialLinearisation(A=A, B=B, g=g, E=E, D=D, e=e))
        lin = Linearisation(trials=trials, prior_r=rp, prior_J=Jp, n_head=self.n_head)
        if not (math.isfinite(lin.cost()) and all(np.all(np.isfinite(t.A)) and np.all(np.isfinite(t.B))
                                                  and np.all(np.isfinite(t.E)) for t in trials)):
            return None
        return lin

    def _apply_step(self, x, u, dZ, alpha, held, lbx, ubx) -> np.ndarray:
        nh = self.n_head
        xn = x.copy()
        xn[:nh] = np.clip(x[:nh] + alpha * u[:nh], lbx[:nh], ubx[:nh])
        if alpha == 1.0:
            # a variable held on its bound lands exactly on it (no round-off off the bound)
            for i in np.flatnonzero(held[:nh]):
                target = x[i] + u[i]
                xn[i] = lbx[i] if abs(target - lbx[i]) <= abs(target - ubx[i]) else ubx[i]
        for lay, dz in zip(self.layout, dZ):
            k0, n = lay["k0"], lay["nx"] * lay["N"]
            xn[k0:k0 + n] += alpha * dz.ravel()
        return xn

    def linearise(self, x: np.ndarray, eps: float, markers: dict | None = None) -> Condensed | None:
        """The condensed Gauss-Newton system at ``x`` for the stage ``eps`` (tests, diagnostics)."""
        lin = self._linearise(np.asarray(x, dtype=float), self._data(eps, markers))
        return None if lin is None else Condensed(lin)

    # --- solve --------------------------------------------------------------------------
    def solve(self, *, progress: Callable[[str], None] | None = None, raise_on_failure: bool = True,
              uncertainty: bool = True) -> ShootingSolution:
        """Run the eps continuation, then the bias correction, and return the solution with its uncertainty.

        Each stage is solved by the condensed Gauss-Newton iteration
        (:func:`identification.condensed.solve_stage`), or by IPOPT when the
        options ask for it or when the iteration fails the stage
        (``options.fallback``; the stage's record says so).

        Bias correction (``options.bias_correction``): the smoothed friction
        and the RK4 steps make the model differ from the rig; on a stuck
        slider the smoothed force lets it creep. The non-smooth reference
        simulator (:func:`pendulum_rig.simulate_reference`, true stick-slip)
        is run at the fitted parameters from each trial's fitted initial
        state, its markers (through the fitted geometry, with the data's
        missing samples) are fitted by the same problem at the last ``eps`` (warm
        started from the fit, its nodes at the simulated states), and the
        difference between that fit and the parameters simulated is the
        model's bias ``b``: the reported parameters are ``p - b``. A failed
        correction is reported in ``bias_status`` and leaves the fit as it is.

        Raises
        ------
        FitError
            When the first stage ends without convergence (``raise_on_failure``; a later
            stage that fails degrades the fit to the last one that converged).
        """
        lbx, ubx = self._bounds()
        t0 = time.perf_counter()
        self._report = progress
        run = self._continuation(self._initial_vector(), self.options.eps_schedule, None, lbx, ubx)
        stages = run["stages"]
        done = [st for st in stages if "parameters" in st]
        status, success, cost, x = run["status"], run["success"], run["cost"], run["x"]
        note = ""
        if not success and done:
            # degrade: keep the last stage that converged (x and the status are its own)
            failed = stages[len(done)]
            last = done[-1]
            note = (f"eps = {failed['eps']:g} did not converge ({failed['status']}): the fit stays at eps = "
                    f"{last['eps']:g}")
            status, success, cost = last["status"], True, last["cost"]
        if not success and raise_on_failure:
            last = stages[-1]
            raise FitError(status, last["iterations"], run["last"][0], run["last"][1],
                              stage=f"eps = {last['eps']:g}", solver=last["solver_name"], note=last.get("note", ""))
        eps = done[-1]["eps"] if done else self.options.eps_schedule[0]
        total_iter = run["iterations"]
        timings = {"fit": time.perf_counter() - t0}
        bias = None
        bias_status = "not run"
        if success and self.options.bias_correction:
            t_bias = time.perf_counter()
            bias, bias_status, it, bstages, t_ref = self._bias(x, lbx, ubx, eps)
            total_iter += it
            timings.update(bias=time.perf_counter() - t_bias, bias_reference=t_ref)
            stages.append({"eps": eps, "status": bias_status, "iterations": it, "stage": "bias",
                           "solver": "+".join(st["solver"] for st in bstages) or "none",
                           "wall_s": timings["bias"] - t_ref, "reference_s": t_ref})
        t_sol = time.perf_counter()
        sol = self._solution(x, self._data(eps), lbx, ubx, status, success, total_iter, cost, 0.0, stages,
                             uncertainty, bias, bias_status)
        timings["covariance"] = time.perf_counter() - t_sol
        timings.update({k: v for st in stages for k, v in (("ipopt_build", st.get("ipopt_build_s")),) if v})
        return dataclasses.replace(sol, eps=eps, note=note, wall_s=time.perf_counter() - t0, timings=timings)

    def _continuation(self, x, schedule, markers, lbx, ubx, label="eps") -> dict:
        """Solve at each ``eps`` of ``schedule`` in turn, warm-starting each from the last.

        Returns a dict: ``x`` (the last converged stage's solution, else the
        start), ``stages`` (one record per stage: eps, status, iterations,
        cost, wall_s, solver, and the parameters when it converged), ``status``,
        ``success``, ``iterations`` (all solvers' iterations), ``cost`` and
        ``last`` (cost and infeasibility of the last iterate).
        """
        stages, total_iter = [], 0
        status, success, cost, last = "", False, float("nan"), (float("nan"), float("nan"))
        x = np.clip(x, lbx, ubx)
        for n, eps in enumerate(schedule):
            data = self._data(eps, markers)
            # the first stage of the fit gets max_iter; warm-started stages and the bias refit the stage cap
            first = n == 0 and markers is None
            limit = self.options.max_iter if first else self.options.stage_max_iter
            tag = f"{label}={eps:.0e}"
            t_stage = time.perf_counter()
            rec = {"eps": eps}
            if self.options.uses_gauss_newton:
                res = self._gauss_newton(x, data, limit, lbx, ubx, tag)
                total_iter += res.iterations
                rec.update(status=res.status, iterations=res.iterations, cost=res.cost, solver="gauss-newton",
                           solver_name="Gauss-Newton")
                last = (res.cost, res.infeasibility)
                ok, x_new = res.success, res.x
                if not ok and self.options.fallback:
                    gn = {"status": res.status, "iterations": res.iterations}
                    self._say(f"  {tag}: Gauss-Newton {res.status} after {res.iterations} iterations; "
                              "the stage goes to IPOPT")
                    ok, x_new, st, it, cost_i, last = self._ipopt_stage(x, data, limit, lbx, ubx, tag)
                    total_iter += it
                    rec.update(status=st, iterations=it, cost=cost_i, solver="ipopt (fallback)", solver_name="IPOPT",
                               gauss_newton=gn,
                               note=f"Gauss-Newton first: {gn['status']} after {gn['iterations']} iterations")
            else:
                ok, x_new, st, it, cost_i, last = self._ipopt_stage(x, data, limit, lbx, ubx, tag)
                total_iter += it
                rec.update(status=st, iterations=it, cost=cost_i, solver="ipopt", solver_name="IPOPT")
            rec["wall_s"] = time.perf_counter() - t_stage
            if self._ipopt_build_s is not None:
                rec["ipopt_build_s"] = self._ipopt_build_s    # included in wall_s
                self._ipopt_build_s = None
            stages.append(rec)
            status, success, cost = rec["status"], ok, rec["cost"]
            if not ok:
                break
            x = x_new
            rec["parameters"] = self._unpack(x)[0]
        return {"x": x, "stages": stages, "status": status, "success": success, "iterations": total_iter,
                "cost": cost, "last": last}

    def _say(self, line: str) -> None:
        if self._report is not None:
            self._report(line)

    def _gauss_newton(self, x, data, limit, lbx, ubx, tag) -> StageResult:
        """One stage by the condensed Gauss-Newton iteration; caches the linearisation at its solution."""
        nh = self.n_head

        def report(it, cost, inf, extra):
            self._say(f"  {tag} iter {it:4d}  cost {cost:14.6e}  infeasibility {inf:9.2e}  {extra}")

        res = solve_stage(x, linearise=lambda v: self._linearise(v, data), evaluate=lambda v: self._evaluate(v, data),
                          apply_step=lambda v, u, dZ, a, held: self._apply_step(v, u, dZ, a, held, lbx, ubx),
                          lo=lbx[:nh], hi=ubx[:nh], max_iter=limit, step_tol=self.options.step_tol,
                          constr_tol=self.options.constr_tol, report=report)
        if res.success and data["key"][1]:  # the fit's own data (not the bias refit's): kept for the covariance
            self._cache = (res.x.copy(), data["key"], res.system)
        return res

    def _ipopt_stage(self, x, data, limit, lbx, ubx, tag):
        """One stage by IPOPT from ``x``: ``(ok, x, status, iterations, cost, (last cost, infeasibility))``.

        The first call builds IPOPT's NLP; its wall time is left in ``self._ipopt_build_s``.
        """
        built = self._ipopt is not None
        # IPOPT catches Ctrl-C and returns a failed status: solver_interrupts turns it back into
        # KeyboardInterrupt (an interrupted fit is not a failed one); the build is covered too
        with solver_interrupts():
            t = time.perf_counter()
            solver = self._ipopt_solver()
            if not built:
                self._ipopt_build_s = time.perf_counter() - t
            self._progress.report = self._report
            self._progress.iteration = 0
            self._progress.stage = tag
            # IPOPT's own max_iter is the first stage's; the callback stops a capped stage earlier
            self._progress.limit = limit if limit < self.options.max_iter else None
            sol = solver(x0=x, p=self._data_vector(data), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        st = solver.stats()
        status = st["return_status"]
        if status == "User_Requested_Stop":  # our own iteration cap of a warm-started stage
            status = f"Maximum_Iterations_Exceeded (stage cap {self._progress.limit})"
        ok = bool(st["success"]) or status == "Solved_To_Acceptable_Level"
        x_new = np.clip(np.asarray(sol["x"]).ravel(), lbx, ubx)
        return ok, x_new, status, int(st["iter_count"]), float(sol["f"]), self._progress.last

    def _reference_motion(self, x: np.ndarray) -> tuple[dict, dict]:
        """The reference simulator's states and markers at the fitted parameters and initial states."""
        out = self._unpack(x)
        p = NondimensionalParameters.from_vector(out[0])
        phys = _physical(p)
        geometry = Geometry.from_vector(out[1])
        rods = {name: RodGeometry(origin_mm=tuple(v[:3]), yaw_rad=float(v[3])) for name, v in zip(self._rod_names,
                                                                                                 out[2:])}
        states, markers = {}, {}
        for lay in self.layout:
            t = lay["trial"]
            x0 = self._nodes(x, lay)[0]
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

    def _bias(self, x: np.ndarray, lbx, ubx, eps: float) -> tuple[list | None, str, int, list, float]:
        """The smoothed model's bias at the fit ``x`` (see :meth:`solve`).

        Returns ``(b, status, iterations, stages, reference_s)``, the last the
        reference simulation's wall time.

        ``b`` is a list like :meth:`_unpack`'s outputs: the parameters' bias
        (:data:`PARAMETER_NAMES` order), the swing-plane geometry's
        (:data:`GEOMETRY_NAMES` order) and each rod's.
        """
        x = np.clip(x, lbx, ubx)
        nh = self.n_head
        h_fit = x[:nh].copy()
        h = h_fit.copy()
        total = 0
        status = ""
        stages = []
        t_ref = 0.0
        for _ in range(self.options.bias_iterations):
            # indirect inference: the head h whose reference motion the smoothed model fits as h_fit
            xk = x.copy()
            xk[:nh] = h
            t = time.perf_counter()
            try:
                states, markers = self._reference_motion(xk)
            except (RuntimeError, DataError) as exc:
                return None, f"reference simulation failed: {str(exc).splitlines()[0]}", total, stages, t_ref
            t_ref += time.perf_counter() - t
            start = self._initial_vector(head=h, states=states)
            run = self._continuation(start, (eps,), markers, lbx, ubx, label="bias eps")
            total += run["iterations"]
            stages += run["stages"]
            status = run["status"]
            if not run["success"]:
                return None, f"refit of the reference motion: {status}", total, stages, t_ref
            h = np.clip(h + (h_fit - run["x"][:nh]), lbx[:nh], ubx[:nh])
        xk = x.copy()
        xk[:nh] = h
        fit = self._unpack(x)
        true = self._unpack(xk)
        return [a - b for a, b in zip(fit, true)], status, total, stages, t_ref

    def _solution(self, x, data, lbx, ubx, status, success, iters, cost, wall, stages, uncertainty,
                  bias=None, bias_status=""):
        x = np.clip(x, lbx, ubx)
        n_obs = data["n_obs"]
        out = self._unpack(x)
        p_fit = out[0]
        p = model_p = NondimensionalParameters.from_vector(p_fit)
        g_fit = out[1]
        rod_fit = out[2:]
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
        states = {lay["trial"].name: self._nodes(x, lay) for lay in self.layout}
        # the condensed system at the solution: the last stage's own when it was solved there, else built now
        if self._cache is not None and self._cache[1] == data["key"] and np.array_equal(self._cache[0], x):
            system = self._cache[2]
        else:
            system = self.linearise(x, data["eps"])
        if system is None:
            raise FitError("Invalid_Number_Detected", iters, cost, float("nan"), stage="covariance",
                              solver="Gauss-Newton")
        lin = system.lin
        e2 = sum(float(np.sum(t.e * t.e)) for t in lin.trials)
        dof = max(n_obs - (self.nV - self.ng), 1)
        s2 = e2 / dof
        sigma_mm = self.sigma0 * math.sqrt(s2)
        # per-trial, per-channel residual RMS (mm)
        res_rms = {}
        for lay, t, d in zip(self.layout, lin.trials, data["trials"]):
            for c, key in enumerate(lay["channels"]):
                seg = t.e[:, 3 * c:3 * c + 3] * self.sigma0
                m = d["M"][3 * c:3 * c + 3].T > 0
                res_rms[f"{lay['trial'].name}.{key}"] = float(np.sqrt(np.mean(seg[m] ** 2)))
        at_bounds = {}
        for i, name in enumerate(self.free):
            if np.isfinite(lbx[i]) and x[i] - lbx[i] < 1e-6:
                at_bounds[name] = "at lower bound"
            elif np.isfinite(ubx[i]) and ubx[i] - x[i] < 1e-6:
                at_bounds[name] = "at upper bound"
        cov_p = cov_d = corr = cov_pg = None
        if uncertainty and success:
            cov_h = self._covariance(system.H, s2, [i for i, n in enumerate(self.free) if n in at_bounds])
            if cov_h is not None:
                T = self._head(x[:self.n_head])[1].full()[:, :self._n_s]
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

    def _covariance(self, H: np.ndarray, s2: float, held: list[int]) -> np.ndarray | None:
        """Covariance of the free parameters' and the geometry's variables from the condensed system.

        ``H`` (:attr:`identification.condensed.Condensed.H`) is the
        Gauss-Newton information of ``theta`` = the head and each trial's
        initial state, the other nodes eliminated through the continuity
        constraints (``dX_dep / dtheta = -A_dep^{-1} A_free``): ``H = J_r^T
        J_r`` with ``J_r = J_free + J_dep dX_dep/dtheta``, so the covariance
        is ``s^2 H^-1``. Parameters on a bound are held (dropped from
        ``theta``) and get no variance.
        """
        keep = [i for i in range(H.shape[0]) if i not in set(held)]
        try:
            cov_all = np.linalg.inv(H[np.ix_(keep, keep)]) * s2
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
