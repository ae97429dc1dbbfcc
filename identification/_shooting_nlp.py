"""The joint fit's NLP: variables, scaling, the compiled kernels, the objective and its linearisation.

The part of :class:`identification.shooting.ShootingProblem` that builds the
problem (:class:`_ShootingNLP`, a mixin):

* the variables ``V = (h, Z_1, Z_2, ...)``: the head ``h`` (the free
  parameters scaled to O(1): log form for the strictly positive ``alpha,
  beta, gamma, omega_s, L``, a linear scale with a bound at zero for the
  damping; the free swing-plane geometry; four per rod) and each trial's
  shooting nodes, scaled by the measured states' spread; gravity ties the
  scales, ``g = omega_s^2 beta L / alpha``, so one parameter may be derived;
* per trial, compiled kernels mapped over its samples (:class:`_Mapped`): the
  RK4 sample (:func:`choose_substeps` sub-steps) and the marker positions
  through the geometry model, with their Jacobians;
* the objective: the marker residuals divided by the noise level (missing
  samples masked per channel) plus the ``[known]`` priors, subject to the
  continuity of each trial's RK4 samples; evaluated (:meth:`_ShootingNLP._evaluate`)
  and linearised for the condensed Gauss-Newton iteration
  (:meth:`_ShootingNLP._linearise`, :mod:`identification._condensed`);
* IPOPT's NLP in MX, built on first use (:meth:`_ShootingNLP._ipopt_solver`,
  with the iteration callback :class:`_Progress`).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import casadi as ca
import numpy as np

from pendulum_rig import (
    GEOMETRY_NAMES,
    PARAMETER_NAMES,
    DataError,
    Geometry,
    ModelOptions,
    NondimensionalParameters,
    build_model,
)
from pendulum_rig.compiled import compiled, compiled_together
from pendulum_rig.geometry import marker_functions

from ._shooting_types import ParameterSpec, ShootingOptions, TrialData
from ._condensed import Condensed, Linearisation, TrialLinearisation

__all__ = ["choose_substeps"]

_LOG_PARAMS = ("alpha", "beta", "gamma", "omega_s", "L")
_YAW_SCALE = 1e-3  # rad per unit of the scaled yaw: 1 mrad moves a marker ~0.4 mm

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
        self._in: list[np.ndarray] = [np.zeros((n, fun.sparsity_in(i).numel())) for i in range(fun.n_in())]
        self._out: list[np.ndarray] = []
        for i in range(fun.n_out()):
            sp_out = fun.sparsity_out(i)
            shape = (n, sp_out.size1()) if sp_out.size2() == 1 else (n, sp_out.size2(), sp_out.size1())
            self._out.append(np.zeros(shape))
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]  # as in pendulum_rig.kernels
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))  # type: ignore[arg-type]

    def __call__(self, *args) -> list[np.ndarray]:
        for a, v in zip(self._in, args, strict=True):
            a[...] = np.reshape(v, (self.n, -1)) if np.ndim(v) and np.size(v) == a.size else np.ravel(v)[None, :]
        self._eval()
        return self._out


class _Substeps:
    """One sample as ``n`` chained RK4 sub-steps of a mapped one-sub-step kernel (:class:`_Mapped`).

    Called as the kernel is, with the sample's ``dt``: ``(x_next,)`` for
    ``step`` and ``(x_next, dx_next/dx, dx_next/dp)`` for ``step_jac``, the
    Jacobians chained by the product rule over the sub-steps (``A = A_n ...
    A_1``, ``B <- A_s B + B_s``): the same numbers as differentiating the
    unrolled sample, to round-off. The outputs are reused by the next call.
    """

    def __init__(self, kernel: _Mapped, n: int):
        self.kernel, self.n = kernel, n

    def __call__(self, x, p, dt, eps) -> list[np.ndarray]:
        h = np.asarray(dt, dtype=float) / self.n
        out = self.kernel(x, p, h, eps)
        if len(out) == 1:
            for _ in range(self.n - 1):
                out = self.kernel(out[0], p, h, eps)
            return out
        A, B = out[1].copy(), out[2].copy()
        for _ in range(self.n - 1):
            out = self.kernel(out[0], p, h, eps)
            B = np.matmul(out[1], B) + out[2]
            A = np.matmul(out[1], A)
        return [out[0], A, B]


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


class _ShootingNLP:
    """The construction, data, evaluation and linearisation of :class:`~identification.shooting.ShootingProblem`."""

    # set by ShootingProblem.__init__
    trials: tuple[TrialData, ...]
    spec: ParameterSpec
    options: ShootingOptions
    sigma0: float
    substeps: int
    _ipopt: ca.Function | None
    _ipopt_build_s: float | None
    _report: Callable[[str], None] | None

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
        self._cache: tuple[np.ndarray, Any, Condensed | None] | None = None  # (x, data key, Linearisation)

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
        # one RK4 sub-step of length dt, chained substeps times at run time (:class:`_Substeps`): the
        # compiled code does not grow with the sub-step count, nor does a new count compile it again
        # (32 sub-steps unrolled were a 1.7 MB library that took gcc 76 s)
        xn = model.step(1)(x, ca.DM.zeros(model.n_dof, 1), p, dt, eps)
        step_jac = ca.Function(f"gn_substep_jac_{t.kind}", [x, p, dt, eps], [xn, _jac_t(xn, x), _jac_t(xn, p)])
        step = ca.Function(f"gn_substep_{t.kind}", [x, p, dt, eps], [xn])
        funcs = marker_functions()
        q = ca.SX.sym("q", len(PARAMETER_NAMES) + len(GEOMETRY_NAMES) + 4)
        qp, qg, qr = q[:9], q[9:17], q[17:21]
        parts = []
        for key in channels:
            if key == "pendulum":
                parts.append(funcs["pendulum"](x[0], qg))
            elif key == "slider" and t.kind == "coupled":
                parts.append(funcs["slider"](x[0], x[2], qg))
            elif key == "slider":  # locked: the slider clamped at its equilibrium L
                parts.append(funcs["slider"](x[0], qp[PARAMETER_NAMES.index("L")], qg))
            else:
                parts.append(funcs["rod"](x[0], qr))
        pos = ca.vertcat(*parts)
        ctag = f"{t.kind}_{'_'.join(channels)}"
        mark_jac = ca.Function(f"gn_markers_jac_{ctag}", [x, q], [pos, _jac_t(pos, x), _jac_t(pos, q)])
        mark = ca.Function(f"gn_markers_{ctag}", [x, q], [pos])
        if self.options.compile:
            # one library per trial (one gcc run, their common code once): a first run compiles 3, not 12
            step_jac, step, mark_jac, mark = compiled_together([step_jac, step, mark_jac, mark])
        return {"step_jac": _Substeps(_Mapped(step_jac, N - 1), self.substeps),
                "step": _Substeps(_Mapped(step, N - 1), self.substeps),
                "markers_jac": _Mapped(mark_jac, N), "markers": _Mapped(mark, N)}

    def _step(self, model) -> ca.Function:
        if not (self.options.compile and self.options.hessian == "gauss-newton"):
            return model.step(self.substeps)
        # one compiled sub-step (and its Jacobian) called substeps times: as :class:`_Substeps`, the
        # library does not grow with the count
        one = compiled(model.step(1))
        x, w = ca.MX.sym("x", model.n_states), ca.MX.sym("w", model.n_dof)
        p, dt, eps = ca.MX.sym("p", len(PARAMETER_NAMES)), ca.MX.sym("dt"), ca.MX.sym("eps")
        xk = x
        for _ in range(self.substeps):
            xk = one(xk, w, p, dt / self.substeps, eps)
        return ca.Function(f"rk4_{model.kind}_{self.substeps}", [x, w, p, dt, eps], [xk],
                           ["x", "w", "p", "dt", "eps"], ["x_next"])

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
            trials.append({"Y": Y, "M": M, "YT": np.ascontiguousarray(Y.T),
                           "WT": np.ascontiguousarray(M.T) / self.sigma0,
                           "dt": np.diff(t.time_s)})
        return {"eps": float(eps), "trials": trials, "n_obs": n_obs, "key": (float(eps), markers is None)}

    def _data_vector(self, data: dict) -> np.ndarray:
        """IPOPT's parameter vector (:meth:`_nlp` order) of a stage's :meth:`_data`."""
        parts = [np.array([data["eps"]])]
        for lay, d in zip(self.layout, data["trials"], strict=True):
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
        for lay, d in zip(self.layout, data["trials"], strict=True):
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
        """The Gauss-Newton linearisation at ``x`` (:class:`identification._condensed.Linearisation`)."""
        h = x[:self.n_head]
        out = self._head(h)
        p = out[0].full().ravel()
        Hp = out[1].full()
        rp = out[2].full().ravel()
        Jp = out[3].full().reshape(self.n_priors, self.n_head)
        gv = self.g_ref + self._Hg @ h
        eps = data["eps"]
        trials = []
        for lay, d in zip(self.layout, data["trials"], strict=True):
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
        for lay, dz in zip(self.layout, dZ, strict=True):
            k0, n = lay["k0"], lay["nx"] * lay["N"]
            xn[k0:k0 + n] += alpha * dz.ravel()
        return xn

    def linearise(self, x: np.ndarray, eps: float, markers: dict | None = None) -> Condensed | None:
        """The condensed Gauss-Newton system at ``x`` for the stage ``eps`` (tests, diagnostics)."""
        lin = self._linearise(np.asarray(x, dtype=float), self._data(eps, markers))
        return None if lin is None else Condensed(lin)
