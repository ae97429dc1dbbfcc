"""The estimation NLP over a window of samples, built once and solved many times.

One :class:`WindowProblem` is the multiple-shooting least-squares problem

    min   1/2 |S (x_0 - xbar, theta - theta_bar)|^2            arrival cost (prior; theta optional)
        + 1/2 sum_k |w_k|^2 dt_k / q^2                           process noise on the accelerations
        + sum_k  rho( M_k (y_k - h(x_k, theta)) / sigma )        measurements (masked per channel)
    s.t.  x_{k+1} = F(x_k, w_k, dt_k, p)                          k = 0 .. N-2

over the nodes ``x_0..x_{N-1}``, disturbances ``w_0..w_{N-2}`` and, optionally,
a few model parameters ``theta`` estimated with the states (``S`` is then
the joint square-root information of ``(x_0, theta)``). Everything
that changes from one window to the next (the data ``y``, the mask ``M``, the
intervals ``dt``, the prior ``xbar, S``, the nominal parameters) is a parameter
of the NLP, so the solver is built once (rockit-style: model, problem and
solver apart) and warm-started by shifting. ``rho`` is the quadratic loss or a
pseudo-Huber loss on each frame's normalised residual norm (marker swaps and
ghost markers move all three coordinates of a frame at once).

Variables are corrections to a nominal trajectory (the warm start), scaled to O(1):
``x_k = xnom_k + xsc z_k`` and ``w_k = q/sqrt(dt_k) v_k``. ``xnom`` (the
warm start) and ``xsc`` are NLP parameters: the MHE passes the shifted
previous solution and the arrival cost's std, so every window starts at
``z = 0`` with the prior's information of order one (IPOPT's tolerances then
mean the same from window to window, however small the uncertainty gets).
The Hessian is the Gauss-Newton one ``J^T J`` of the stacked residuals
(the problem is a nonlinear least-squares problem; its exact Hessian adds
only curvature terms weighted by the residuals).

Solvers (all on the same NLP):

``gauss-newton`` (default)
    Gauss-Newton SQP iterated to convergence: each iteration solves the
    equality-constrained QP's KKT system by a sparse QR inside one CasADi
    function over the compiled model kernels (about 0.25 ms at N = 20); a
    window where it has not converged after ``gn_max_iter`` steps (or
    produced a non-finite step) is solved again by IPOPT from the same start,
    so the default is as robust as IPOPT and, warm-started, typically needs
    one or two steps.
``ipopt``
    Interior point, Gauss-Newton Hessian, warm-started primal and dual.
``sqpmethod``
    CasADi's SQP with the ``qrqp`` active-set QP solver, Gauss-Newton Hessian.
``rti``
    Real-time iteration: one Gauss-Newton SQP step per sample from the shifted
    previous solution (the equality-constrained QP's KKT system solved by a
    sparse QR inside one compiled CasADi function).

The MHE's compiled engine (:mod:`mhe._frame`) solves the same Gauss-Newton QP
by its structure instead (:mod:`mhe._riccati`: a Kalman filter and RTS
smoother over the window, linear in ``N``), inside one generated function per
frame; this module's QR kernel and IPOPT remain the Python engine's, and IPOPT
the fallback of both.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError
from pendulum_rig.interrupt import solver_interrupts
from pendulum_rig.kalman import check_inputs
from pendulum_rig.kernels import Kernel
from pendulum_rig.statespace import StateSpaceModel
from pendulum_rig.status import Outcome, Status

__all__ = ["WindowOptions", "WindowProblem", "SOLVERS", "LOSSES", "Solver", "Loss", "check_log", "GN_CONVERGED",
           "RTI_STEP"]

#: The window solvers (see the module docstring).
Solver = Literal["gauss-newton", "ipopt", "sqpmethod", "rti"]
#: The measurement losses.
Loss = Literal["quadratic", "huber"]
SOLVERS: tuple[str, ...] = get_args(Solver)
LOSSES: tuple[str, ...] = get_args(Loss)

#: A window the Gauss-Newton iteration solved (its step below ``gn_tol``).
GN_CONVERGED = Status(Outcome.SUCCESS, solver="Gauss-Newton", detail="converged")
#: The real-time iteration's one step: its normal end, by design.
RTI_STEP = Status(Outcome.SUCCESS, solver="rti", detail="rti step")
_RTI_NON_FINITE = Status(Outcome.INVALID_NUMBER, solver="rti", detail="rti step (non-finite)")


@dataclass(frozen=True)
class WindowOptions:
    """Options of the window NLP and its solver.

    Attributes
    ----------
    solver : {"gauss-newton", "ipopt", "sqpmethod", "rti"}
    loss : {"huber", "quadratic"}, default "huber"
        Measurement loss; ``huber`` is the pseudo-Huber loss of each frame's
        normalised residual norm, quadratic inside ``huber_delta`` and linear
        outside (the Gauss-Newton solvers use its exact curvature, see
        :meth:`WindowProblem._huber_gauss_newton`); ``quadratic`` is the
        Gaussian one (on a linear model the MHE is then the Kalman filter).
    huber_delta : float, default 3.0
        Huber threshold in units of the marker noise (a 3-sigma frame is
        still fully trusted).
    max_iter : int, default 30
        Iteration limit of IPOPT / sqpmethod.
    tol : float, default 1e-6
        IPOPT's / sqpmethod's tolerance (and the Gauss-Newton iteration's
        fallback's): a window's estimate is good enough at 1e-6 (the
        full-log smoother asks 1e-8 for itself).
    gn_max_iter : int, default 6
        Gauss-Newton steps before ``gauss-newton`` hands the window to IPOPT.
    gn_tol : float, default 1e-6
        ``gauss-newton`` has converged when the largest step of the scaled
        variables is below this.
    estimate : tuple of str
        Names of entries of the model's ``p`` estimated jointly with the
        states; the prior of the window's first node is then joint over
        ``(x_0, those parameters)``.
    prior_std : tuple of float
        Std of each re-estimated entry around the calibration at the start
        (units of ``p``).
    compile : bool, default True
        C-compile the residual, Jacobian and RTI kernels.
    solver_options : dict
        Extra plugin options (merged last).
    """

    solver: Solver = "gauss-newton"
    loss: Loss = "huber"
    huber_delta: float = 3.0
    max_iter: int = 30
    tol: float = 1e-6
    gn_max_iter: int = 6
    gn_tol: float = 1e-6
    estimate: tuple[str, ...] = ()
    prior_std: tuple[float, ...] = ()
    compile: bool = True
    solver_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise DataError(None, "solver", f"one of {SOLVERS}", repr(self.solver))
        if self.loss not in LOSSES:
            raise DataError(None, "loss", f"one of {LOSSES}", repr(self.loss))
        if not (self.huber_delta > 0):
            raise DataError(None, "huber_delta", "a positive threshold (in noise std)", repr(self.huber_delta))
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise DataError(None, "max_iter", "a positive integer", repr(self.max_iter))
        object.__setattr__(self, "estimate", tuple(self.estimate))
        object.__setattr__(self, "prior_std", tuple(float(s) for s in self.prior_std))
        if len(self.prior_std) != len(self.estimate):
            raise DataError(None, "prior_std", f"one std per re-estimated parameter ({len(self.estimate)})",
                            f"{len(self.prior_std)} values")
        if any(not (s > 0) for s in self.prior_std):
            raise DataError(None, "prior_std", "positive values", repr(self.prior_std))


def check_log(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, x0: ArrayLike, P0: ArrayLike
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The filters' checks of a log and its prior, plus at least two frames (a window's two nodes).

    Parameters
    ----------
    model : StateSpaceModel
    time_s, Y, x0, P0
        As for :func:`pendulum_rig.kalman.check_inputs`.

    Returns
    -------
    tuple
        ``(t, dt, Y, x0, P0)``.
    """
    t, dt, Y, x0, P0 = check_inputs(model, time_s, Y, x0, P0)
    if t.size < 2:
        raise DataError(None, "time_s", "at least 2 sample times (s)", f"{t.size}")
    return t, dt, Y, x0, P0


class WindowProblem:
    """The estimation NLP over ``n_nodes`` samples (see the module docstring).

    Parameters
    ----------
    model : StateSpaceModel
    n_nodes : int
        Samples in the window (``N >= 2``).
    x_scale : array_like, shape (nx,)
        Default scale of the state corrections (used when a caller has no
        better one, e.g. the smoother).
    options : WindowOptions, keyword-only
    """

    _kernel: Kernel                                # with _buffers, for rti and gauss-newton (buffers())
    _buffers: tuple[np.ndarray, np.ndarray]

    def __init__(self, model: StateSpaceModel, n_nodes: int, x_scale: ArrayLike, *,
                 options: WindowOptions = WindowOptions()):
        if not (isinstance(n_nodes, (int, np.integer)) and n_nodes >= 2):
            raise DataError(None, "horizon", "an integer number of samples >= 2", repr(n_nodes))
        self.model = model
        self.N = int(n_nodes)
        self.options = options
        self.x_scale = np.asarray(x_scale, dtype=float).ravel()
        if self.x_scale.size != model.nx or np.any(~(self.x_scale > 0)):
            raise DataError(None, "x_scale", f"{model.nx} positive scales", repr(x_scale))
        names = model.p_names
        unknown = [n for n in options.estimate if n not in names]
        if unknown:
            raise DataError(None, "estimate", f"entries of the model's parameters {names}", repr(unknown))
        self.est_index = np.array([names.index(n) for n in options.estimate], dtype=int)
        self._build()

    # --- construction -------------------------------------------------------------------
    def _expressions(self, sym: type[ca.MX] | type[ca.SX], step: ca.Function, output: ca.Function
                     ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
        """Variables ``w``, parameters ``P``, residuals ``e`` and constraints ``g`` in ``sym`` (SX or MX)."""
        m, N, o = self.model, self.N, self.options
        nx, nw, ny, npar, ne = m.nx, m.nw, m.ny, m.np, len(self.est_index)
        Z = sym.sym("Z", nx, N)
        V = sym.sym("V", nw, N - 1)
        T = sym.sym("T", ne)
        Y = sym.sym("Y", ny, N)
        M = sym.sym("M", ny, N)
        DT = sym.sym("DT", 1, N - 1)
        xnom = sym.sym("xnom", nx, N)
        xsc = sym.sym("xsc", nx)
        psc = sym.sym("psc", ne)          # std of the re-estimated parameters (their variables' scale)
        xbar = sym.sym("xbar", nx)
        S = sym.sym("S", nx + ne, nx + ne)  # joint square-root information of (x_0, parameters)
        p = sym.sym("p", npar)
        wsd = sym.sym("wsd", nw, N - 1)   # std of w_k (q / sqrt(dt_k)); a parameter, so dt = 0 padding works
        X = xnom + ca.repmat(xsc, 1, N) * Z
        pe = p
        if ne:
            # p holds the prior mean of the re-estimated entries; they move by psc * T
            sel = np.zeros((npar, ne))
            sel[self.est_index, np.arange(ne)] = 1.0
            pe = p + ca.DM(sel) @ (psc * T)
        Xn = step.map(N - 1)(X[:, :-1], wsd * V, DT, pe)
        g = ca.vec((Xn - X[:, 1:]) / ca.repmat(xsc, 1, N - 1))
        Hy = output.map(N)(X, pe)
        E = M * (Y - Hy) / ca.repmat(ca.DM(m.sigma), 1, N)
        prior = X[:, 0] - xbar if not ne else ca.vertcat(X[:, 0] - xbar, psc * T)
        self._raw = (ca.vertcat(S @ prior, ca.vec(V)), E)   # for the Gauss-Newton step of the Huber loss
        if o.loss == "huber":
            # pseudo-Huber as a residual: r = e sqrt(2 / (sqrt(1 + |e|^2/d^2) + 1)) gives
            # 1/2 |r|^2 = d^2 (sqrt(1 + |e|^2/d^2) - 1): smooth, |e|^2/2 near 0, ~ d |e| far out
            scale = ca.sqrt(2.0 / (ca.sqrt(1.0 + ca.sum1(E * E) / o.huber_delta**2) + 1.0))
            E = E * ca.repmat(scale, ny, 1)
        e = ca.vertcat(S @ prior, ca.vec(V), ca.vec(E))
        w = ca.vertcat(ca.vec(Z), ca.vec(V), T)
        P = ca.vertcat(ca.vec(Y), ca.vec(M), ca.vec(DT), ca.vec(xnom), xsc, psc, xbar, ca.vec(S), p, ca.vec(wsd))
        self._sizes = dict(nx=nx, nw=nw, ny=ny, np=npar, ne=ne)
        return w, P, e, g

    def _build(self) -> None:
        m, o = self.model, self.options
        # an MX graph over maps of the compiled sample functions (their Jacobians compiled too)
        w, P, e, g = self._expressions(ca.MX, m.fast_step, m.fast_output)
        self.nV, self.ng, self.nP = w.numel(), g.numel(), P.numel()
        J = ca.jacobian(e, w)
        self.solver: ca.Function | None = None
        self._rti: ca.Function | None = None
        if o.solver in ("rti", "gauss-newton"):
            self._build_rti(w, P, e, g, J)
        if o.solver != "rti":
            # gauss-newton keeps IPOPT as its fallback
            self.solver = self._nlpsol(w, P, 0.5 * ca.sumsqr(e), g, J, dict(o.solver_options),
                                       "ipopt" if o.solver == "gauss-newton" else o.solver)

    def _nlpsol(self, w: ca.MX, P: ca.MX, f: ca.MX, g: ca.MX, J: ca.MX, opts: dict[str, Any], name: str
                ) -> ca.Function:
        o = self.options
        nlp = {"x": w, "p": P, "f": f, "g": g}
        base = {"print_time": False, "error_on_fail": False}
        sym = ca.MX if isinstance(w, ca.MX) else ca.SX
        lam_g = sym.sym("lam_g", self.ng)
        sigma = sym.sym("sigma")
        JtJ = J.T @ J
        hess = ca.Function("nlp_hess_l", [w, P, sigma, lam_g], [sigma * ca.triu(JtJ)],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        hess_full = ca.Function("nlp_hess_l", [w, P, sigma, lam_g], [sigma * JtJ],
                                ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        if name == "ipopt":
            s = {**base, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": o.max_iter,
                 "ipopt.tol": o.tol, "ipopt.acceptable_tol": max(1e-4, o.tol), "ipopt.acceptable_iter": 1,
                 "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                 "ipopt.hessian_constant": "no", "hess_lag": hess}
            s.update(opts)
            solver = ca.nlpsol("mhe_window", "ipopt", nlp, s)
        else:  # sqpmethod
            s = {**base, "qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False,
                                                          "error_on_fail": False},
                 "print_header": False, "print_iteration": False, "print_status": False,
                 "max_iter": o.max_iter, "tol_pr": o.tol, "tol_du": o.tol, "hess_lag": hess_full,
                 "convexify_strategy": "none"}
            s.update(opts)
            solver = ca.nlpsol("mhe_window", "sqpmethod", nlp, s)
        return solver

    def _build_rti(self, w: ca.MX, P: ca.MX, e: ca.MX, g: ca.MX, J: ca.MX) -> None:
        # One Gauss-Newton SQP step on the equality-constrained least squares,
        # [J'J A'; A 0] [dw; lam] = [-J'e; -g], solved by CasADi's sparse QR: one
        # Function call per sample (the model kernels inside are compiled C).
        A = ca.jacobian(g, w)
        if self.options.loss == "huber":
            H, grad = self._huber_gauss_newton(w)
        else:
            H, grad = J.T @ J, J.T @ e
        K = ca.blockcat([[H, A.T], [A, ca.MX(self.ng, self.ng)]])
        rhs = ca.vertcat(-grad, -g)
        sol = ca.solve(K, rhs, "qr")
        dw = sol[: self.nV]
        self._rti = ca.Function("gn_step", [w, P], [w + dw, -sol[self.nV:], ca.norm_inf(dw)],
                                ["w", "P"], ["w_next", "lam_g", "step_inf"])

    def _huber_gauss_newton(self, w: ca.MX) -> tuple[ca.MX, ca.MX]:
        """Generalised Gauss-Newton Hessian and gradient of the pseudo-Huber window cost.

        The Gauss-Newton step on the pseudo-Huber residual ``r = e sqrt(2 / (sqrt(1 + |e|^2/d^2) + 1))``
        neglects the curvature of ``r(e)``, which is not small at noise-level residuals: it
        converged linearly (3.7 steps a window on the sample log, against 2.2 with the
        quadratic loss: 0.93 against 0.58 ms a frame). Here the loss is differentiated exactly
        and only the model is linearised (generalised Gauss-Newton): per frame
        ``grad rho = wt e`` and ``hess rho = wt (I - (1 - wt^2) u u^T)`` (``u = e/|e|``,
        ``wt = 1/sqrt(1 + |e|^2/d^2)``, positive definite: eigenvalues ``wt`` and ``wt^3``), whose
        square root ``sqrt(wt) (I - (1 - wt) u u^T)`` scales the frame's Jacobian rows. The
        gradient is that of the same objective, so the stationary point (the estimate) is the
        same; the steps converge as in the quadratic case. IPOPT and sqpmethod keep the
        Gauss-Newton Hessian of ``r``.

        Returns ``(H, grad)``: the Hessian approximation (nV, nV) and gradient (nV,) in ``w``.
        """
        head, E = self._raw
        ny, N = E.shape
        d2 = self.options.huber_delta**2
        sq = ca.sqrt(1.0 + ca.sum1(E * E) / d2)                # 1 x N
        wt = 1.0 / sq
        # (1 - wt) u u^T = gam e e^T with gam = (1 - wt)/|e|^2 = wt / (d^2 (1 + sq)): no 0/0 at e = 0.
        # Safeguard: far out the loss's curvature along e (wt^3) vanishes like |e|^-3 and a full
        # Newton step overshoots: in the start-up windows, where every residual is large and the
        # state still poorly known, the iteration diverged. Beyond |e| = 1.5 d a frame keeps the
        # IRLS curvature wt along e too (gam = 0: the loss's quadratic majoriser, whose step
        # cannot overshoot). Clean frames are inside (P(chi2_3 > 20) = 1.5e-4) and get the exact
        # curvature; outliers carry little weight in the step either way. Measured on the sample
        # log: 2.22 steps a window (quadratic loss: 2.24); a switch at 2 d let the real-time
        # iteration's start-up go astray (0.0067 deg RMSE instead of 0.0022), at d it costs
        # 2.54 steps a window.
        n2 = ca.sum1(E * E)
        gam = ca.if_else(n2 <= (1.5**2) * d2, wt / (d2 * (1.0 + sq)), 0.0)
        eye = ca.DM.eye(ny)
        root = ca.diagcat(*[ca.sqrt(wt[k]) * (eye - gam[k] * (E[:, k] @ E[:, k].T)) for k in range(N)])
        Jh = ca.jacobian(head, w)
        JE = ca.jacobian(ca.vec(E), w)
        Jt = ca.vertcat(Jh, root @ JE)
        grad = Jh.T @ head + JE.T @ ca.vec(E * ca.repmat(wt, ny, 1))
        return Jt.T @ Jt, grad

    # --- packing ------------------------------------------------------------------------
    def parameter_slices(self) -> dict[str, slice]:
        """Where each block sits in the flat NLP parameter vector (see :meth:`pack_parameters`)."""
        z = self._sizes
        N, nx, nw, ny, npar, ne = self.N, z["nx"], z["nw"], z["ny"], z["np"], z["ne"]
        out, i = {}, 0
        for name, n in (("Y", N * ny), ("M", N * ny), ("DT", N - 1), ("xnom", N * nx), ("xsc", nx), ("psc", ne),
                        ("xbar", nx), ("S", (nx + ne) ** 2), ("p", npar), ("wsd", nw * (N - 1))):
            out[name] = slice(i, i + n)
            i += n
        return out

    def pack_parameters(self, Y: ArrayLike, M: ArrayLike, DT: ArrayLike, xnom: ArrayLike, xsc: ArrayLike,
                        xbar: ArrayLike, S: ArrayLike, p: ArrayLike, wsd: ArrayLike, psc: ArrayLike = ()) -> np.ndarray:
        """Flat NLP parameter vector. Shapes: Y, M (N, ny); DT (N-1,); xnom (N, nx); xsc, xbar (nx,);
        S (nx + ne, nx + ne); p (np,); wsd (N-1, nw); psc (ne,)."""
        return np.concatenate([np.asarray(Y).ravel(), np.asarray(M).ravel(), np.asarray(DT).ravel(),
                               np.asarray(xnom).ravel(), xsc, np.asarray(psc, dtype=float).ravel(), xbar,
                               np.asarray(S).ravel(order="F"), p, np.asarray(wsd).ravel()])

    def unpack_variables(self, w: ArrayLike, xnom: np.ndarray, xsc: np.ndarray,
                         wsd: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nodes (N, nx), disturbances (N-1, nw) and scaled parameter offsets from the flat variables."""
        s = self._sizes
        N, nx, nw = self.N, s["nx"], s["nw"]
        w = np.asarray(w).ravel()
        Zs = w[: nx * N].reshape(N, nx)
        V = w[nx * N: nx * N + nw * (N - 1)].reshape(N - 1, nw)
        T = w[nx * N + nw * (N - 1):]
        X = xnom + xsc * Zs
        return X, V * np.asarray(wsd).reshape(N - 1, nw), T

    def parameter_values(self, p: ArrayLike, theta: ArrayLike, psc: ArrayLike) -> np.ndarray:
        """``p`` with the re-estimated entries moved to ``p + psc * theta``."""
        p = np.array(p, dtype=float, copy=True)
        if self.est_index.size:
            p[self.est_index] += np.asarray(psc) * np.asarray(theta)
        return p

    # --- solve --------------------------------------------------------------------------
    def buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """The variable and parameter vectors ``(w, P)`` that :meth:`solve_in_place` works on.

        Fill ``P`` (see :meth:`parameter_slices`) and ``w`` in place; for
        ``rti``/``gauss-newton`` they are the compiled step's own input
        buffers, so nothing is copied per window.
        """
        if getattr(self, "_buffers", None) is None:
            if self._rti is not None:
                self._kernel = Kernel(self._rti)  # the zero-copy evaluator shared with the filters
                self._buffers = cast(tuple[np.ndarray, np.ndarray], tuple(self._kernel.raw_in))  # (w, P)
            else:
                self._buffers = (np.zeros(self.nV), np.zeros(self.nP))
        return self._buffers

    def solve_in_place(self, lam_g0: np.ndarray | None = None, *, max_iter: int | None = None
                       ) -> tuple[np.ndarray | None, Status, int]:
        """Solve from the current ``w`` buffer, leaving the solution in it.

        Parameters
        ----------
        lam_g0 : ndarray, optional
            The constraints' multipliers to start from (IPOPT, sqpmethod).
        max_iter : int, optional, keyword-only
            ``gauss-newton`` only: at most this many Gauss-Newton steps and no IPOPT fallback
            (1: the real-time iteration's one step, for a frame that arrives late); default
            ``gn_max_iter`` with the fallback.

        Returns
        -------
        tuple
            ``(lam_g, status, iterations)``; ``lam_g`` is None for the
            Gauss-Newton solvers (they need no dual warm start). ``status``
            (:class:`~pendulum_rig.status.Status`): ``converged`` (the
            Gauss-Newton iteration), ``rti step``, or the NLP solver's own
            name; ``fallback`` when the Gauss-Newton iteration handed the
            window to IPOPT.
        """
        o = self.options
        w, P = self.buffers()
        if o.solver in ("rti", "gauss-newton"):
            kern = self._kernel
            w_next, _, step = kern.raw_out
            w_start = w.copy() if o.solver == "gauss-newton" else None
            capped = o.solver == "gauss-newton" and max_iter is not None
            n_max = 1 if o.solver == "rti" else (cast(int, max_iter) if capped else o.gn_max_iter)
            for it in range(1, n_max + 1):
                kern()
                if not np.isfinite(step[0]):
                    break
                w[:] = w_next
                if o.solver == "rti":
                    return None, RTI_STEP, 1
                if step[0] < o.gn_tol or (capped and it == n_max):
                    return None, GN_CONVERGED if step[0] < o.gn_tol else RTI_STEP, it
            if o.solver == "rti" or capped:
                return None, _RTI_NON_FINITE, it
            # not converged in gn_max_iter steps: IPOPT from the same start
            assert w_start is not None  # (gauss-newton)
            sol_w, _, status, iters = self._nlpsol_solve(P, w_start, None)
            w[:] = sol_w
            return None, dataclasses.replace(status, fallback=True), o.gn_max_iter + iters
        sol_w, lam, status, iters = self._nlpsol_solve(P, w.copy(), lam_g0)
        w[:] = sol_w
        return lam, status, iters

    def solve(self, Pvec: np.ndarray, w0: np.ndarray, lam_g0: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray | None, Status, int]:
        """Solve from ``w0`` with parameters ``Pvec``.

        Parameters
        ----------
        Pvec : ndarray (nP,)
            The NLP's parameters (:meth:`pack_parameters`).
        w0 : ndarray (nV,)
            The variables to start from.
        lam_g0 : ndarray, optional
            As for :meth:`solve_in_place`.

        Returns
        -------
        tuple
            ``(w, lam_g, status, iterations)``, ``status`` as for :meth:`solve_in_place`.
        """
        w, P = self.buffers()
        P[:] = Pvec
        w[:] = w0
        lam, status, iters = self.solve_in_place(lam_g0)
        return w.copy(), lam, status, iters

    def _nlpsol_solve(self, Pvec: np.ndarray, w0: np.ndarray, lam_g0: np.ndarray | None
                      ) -> tuple[np.ndarray, np.ndarray, Status, int]:
        args = {"x0": w0, "p": Pvec, "lbg": 0.0, "ubg": 0.0}
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        # IPOPT and sqpmethod catch Ctrl-C and return a failed status; without this the MHE would
        # take it for one window that did not converge and run on to the end of the log
        assert self.solver is not None  # (built for every solver but rti)
        with solver_interrupts():
            sol = self.solver(**args)
        st = self.solver.stats()
        name = str(st.get("return_status", "unknown"))
        success = bool(st.get("success", False)) or name == "Solved_To_Acceptable_Level"
        solver = "sqpmethod" if self.options.solver == "sqpmethod" else "IPOPT"
        status = Status.from_solver(name, solver=solver)
        if status.success != success:                  # the solver's own verdict decides
            status = Status(Outcome.ACCEPTABLE if success else Outcome.FAILED, solver=solver, detail=name)
        iters = int(st.get("iter_count", 0))
        return np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_g"]).ravel(), status, iters
