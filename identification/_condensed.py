"""Condensed generalised Gauss-Newton for the joint multiple-shooting fit (Bock's method).

The joint fit (:mod:`identification.shooting`) is an equality-constrained
nonlinear least-squares problem in the head variables ``h`` (parameters,
geometry, rods: a few dozen, O(1) by construction) and the shooting nodes
``Z_k`` of every trial (scaled states, one per sample):

    min 1/2 |e(h, Z)|^2   s.t.   g_k = Z_{k+1}^- - Z_{k+1} = 0,   lb <= h <= ub,

with ``Z_{k+1}^-`` the RK4 sample from ``Z_k``. One Gauss-Newton SQP step
linearises both (Bock 1983; Bock and Plitt 1984; Nocedal and Wright 2006,
sec. 10.3 and 18.1) and solves the convex QP

    min 1/2 |e + J dV|^2   s.t.   g + A dV = 0,   lb <= h + dh <= ub.

Condensing (Bock and Plitt 1984) eliminates every node after a trial's first
through the linearised continuity constraints: with ``A_k = dZ^-_{k+1}/dZ_k``
and ``B_k = dZ^-_{k+1}/dh``,

    dZ_{k+1} = A_k dZ_k + B_k dh + g_k,   so   dZ_k = G_k [dh; dZ_0] + c_k

by one forward recursion per trial (``G_0 = [0 I]``, ``c_0 = 0``; the block
lower-bidiagonal system solved in natural order, without fill). What is left is
a dense least-squares problem in ``u = (dh, each trial's dZ_0)`` (some 30
unknowns against all the residuals): its normal equations ``H u = -b`` (``H =
J_r^T J_r`` summed over the nodes, Jacobi-scaled and factored by Cholesky),
solved here with the bounds on the head by a primal active-set method
(Nocedal and Wright, Alg. 16.3): a variable that would leave its bound is held
at it and its column dropped, and released when its multiplier says so.

The constraint multipliers come from one backward (transposed) recursion,
``lambda_{k-1} = A_k^T lambda_k + J_k^T rho_k`` (``rho`` the linearised
residual after the step), and set the penalty of the exact l1 merit function
``phi = 1/2 |e|^2 + rho_pen |g|_1`` (Nocedal and Wright, sec. 15.4 and
Thm. 18.2: the step is a descent direction of ``phi`` whenever ``rho_pen >
|lambda|_inf``), on which a backtracking Armijo line search globalises the
iteration.

Convergence (the analogue of IPOPT's test): the constraint violation
``max |g|`` is below ``constr_tol`` and the step changes the fitted residuals
by ``|J dV| <= step_tol`` (in units of the marker noise: by Cauchy-Schwarz no
variable then moves by more than ``step_tol / s`` of its standard deviation,
``s^2`` the residual variance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.linalg as sla

from pendulum_rig.status import Status

__all__ = ["TrialLinearisation", "Linearisation", "Condensed", "StageResult", "solve_stage", "box_qp",
           "linear_recursion",
           "STATUS_CONVERGED", "STATUS_MAX_ITER", "STATUS_LINE_SEARCH", "STATUS_NON_FINITE"]

# the outcomes of solve_stage, named as IPOPT's statuses where one exists
STATUS_CONVERGED = Status.from_solver("Solve_Succeeded", solver="Gauss-Newton")
STATUS_MAX_ITER = Status.from_solver("Maximum_Iterations_Exceeded", solver="Gauss-Newton")
STATUS_ACCEPTABLE = Status.from_solver("Solved_To_Acceptable_Level", solver="Gauss-Newton")
STATUS_LINE_SEARCH = Status.from_solver("Line_Search_Failed", solver="Gauss-Newton")
STATUS_NON_FINITE = Status.from_solver("Invalid_Number_Detected", solver="Gauss-Newton")

_ARMIJO = 1e-4        # sufficient-decrease fraction of the merit's directional derivative
_ALPHA_MIN = 1e-8     # smallest step fraction before the line search gives up
_ROUNDOFF = 1e-13     # relative slack of the merit comparison: below it a decrease is round-off
_BLOCK = 2048         # nodes per block of the reduced rows


@dataclass
class TrialLinearisation:
    """One trial's continuity constraints and residuals, linearised (scaled variables).

    Attributes
    ----------
    A : ndarray (N-1, nx, nx)
        ``dZ^-_{k+1} / dZ_k``.
    B : ndarray (N-1, nx, nh)
        ``dZ^-_{k+1} / dh``.
    g : ndarray (N-1, nx)
        Defects ``Z^-_{k+1} - Z_{k+1}``.
    E : ndarray (N, m, nx)
        ``de_k / dZ_k`` of the ``m`` residuals of node ``k`` (all its channels, masked).
    D : ndarray (N, m, nh)
        ``de_k / dh``.
    e : ndarray (N, m)
        Residuals.
    """

    A: np.ndarray
    B: np.ndarray
    g: np.ndarray
    E: np.ndarray
    D: np.ndarray
    e: np.ndarray


@dataclass
class Linearisation:
    """The whole problem linearised at an iterate: the trials and the priors' residuals of the head."""

    trials: list
    prior_r: np.ndarray
    prior_J: np.ndarray
    n_head: int

    def cost(self) -> float:
        return 0.5 * (sum(float(np.sum(t.e * t.e)) for t in self.trials) + float(self.prior_r @ self.prior_r))

    def l1(self) -> float:
        return sum(float(np.sum(np.abs(t.g))) for t in self.trials)

    def infeasibility(self) -> float:
        return max((float(np.max(np.abs(t.g))) for t in self.trials if t.g.size), default=0.0)


def _spd_factor(H: np.ndarray):
    """Cholesky of the Jacobi-scaled ``H``; a Levenberg-Marquardt shift only when it is not positive definite.

    Returns ``(factor, scale, shift)``: ``H + shift diag(H) = diag(1/scale) L L^T diag(1/scale)``.
    """
    d = np.sqrt(np.abs(np.diag(H)))
    d[~(d > 0) | ~np.isfinite(d)] = 1.0
    Hs = H / d[:, None] / d[None, :]
    shift = 0.0
    n = H.shape[0]
    while True:
        try:
            c = sla.cho_factor(Hs + shift * np.eye(n), lower=True, check_finite=True)
            # a pivot at round-off level is a direction without information: damp it too
            piv = np.abs(np.diag(c[0])) ** 2
            if n == 0 or piv.min() > 1e-14 * max(piv.max(), 1.0) or shift >= 1.0:
                return c, d, shift
        except (np.linalg.LinAlgError, ValueError):
            if not np.all(np.isfinite(Hs)):
                raise np.linalg.LinAlgError("the reduced Gauss-Newton matrix is not finite") from None
        shift = 1e-12 if shift == 0.0 else shift * 100.0


def _spd_solve(H: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    c, d, _ = _spd_factor(H)
    return sla.cho_solve(c, rhs / d) / d


def linear_recursion(A: np.ndarray, P: np.ndarray, X0: np.ndarray) -> np.ndarray:
    """All ``X_k`` of ``X_0 = X0``, ``X_{k+1} = A_k X_k + P_k`` (``k < n``), shape ``(n + 1, nx, q)``.

    In chunks, so that Python steps ``O(sqrt n)`` times rather than ``n``
    (the recursion is sequential; a loop over 18,000 nodes costs more in the
    interpreter than in arithmetic): the ``n`` steps are cut into ``C``
    chunks of ``l ~ sqrt(n)``, all chunks are run side by side from zero with
    their transition matrices ``Phi_j = A_{s+j-1} ... A_s``, the chunks'
    starting values are chained (``C`` steps), and ``X_{s+j} = Phi_j X_s +
    X^local_j`` follows for every node at once. The same products as the
    plain recursion, associated differently.
    """
    n, nx = A.shape[0], A.shape[1]
    q = X0.shape[1]
    out = np.empty((n + 1, nx, q))
    out[0] = X0
    if n <= 64:
        for k in range(n):
            np.matmul(A[k], out[k], out=out[k + 1])
            out[k + 1] += P[k]
        return out
    ell = int(math.ceil(math.sqrt(n)))
    C = -(-n // ell)
    pad = C * ell - n
    if pad:
        A = np.concatenate([A, np.broadcast_to(np.eye(nx), (pad, nx, nx))])
        P = np.concatenate([P, np.zeros((pad, nx, q))])
    # step-major (ell, C, ...): each step of all chunks is one contiguous batch
    Ab = np.ascontiguousarray(A.reshape(C, ell, nx, nx).swapaxes(0, 1))
    Pb = np.ascontiguousarray(P.reshape(C, ell, nx, q).swapaxes(0, 1))
    Xl = np.empty((ell + 1, C, nx, q))
    Phi = np.empty((ell + 1, C, nx, nx))
    Xl[0] = 0.0
    Phi[0] = np.eye(nx)
    for j in range(ell):
        np.matmul(Ab[j], Xl[j], out=Xl[j + 1])
        Xl[j + 1] += Pb[j]
        np.matmul(Ab[j], Phi[j], out=Phi[j + 1])
    starts = np.empty((C, nx, q))
    starts[0] = X0
    for c in range(C - 1):
        starts[c + 1] = Phi[ell, c] @ starts[c] + Xl[ell, c]
    full = np.matmul(Phi[1:], starts[None]) + Xl[1:]              # (ell, C, nx, q): X_{c ell + j + 1}
    out[1:] = full.swapaxes(0, 1).reshape(C * ell, nx, q)[:n]
    return out


def box_qp(H: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int | None = None):
    """Minimise ``1/2 u^T H u + b^T u`` subject to ``lo <= u <= hi`` (``lo <= 0 <= hi``), ``H`` positive.

    Primal active-set method (Nocedal and Wright 2006, Alg. 16.3) from ``u =
    0``: the working set starts with the variables on a bound whose gradient
    points out of the box; each iteration solves the equality-constrained
    problem with the working set held, steps to the first bound in the way
    (adding it) or, at the full step, releases the held variable whose
    multiplier has the wrong sign.

    Returns
    -------
    u : ndarray
    held : ndarray of bool
        Variables held on a bound at the solution (``u`` exactly ``lo`` or ``hi`` there).
    nu : ndarray
        Gradient ``H u + b`` at the solution: the bound multipliers on ``held``
        (``>= 0`` at a lower bound, ``<= 0`` at an upper one), ~0 elsewhere.
    """
    n = b.size
    u = np.zeros(n)
    at_lo = (lo == 0.0) & (b >= 0.0)
    at_hi = (hi == 0.0) & (b <= 0.0) & ~at_lo
    held = at_lo | at_hi
    max_iter = max_iter or 10 * n + 10
    for _ in range(max_iter):
        free = ~held
        target = u.copy()
        if free.any():
            rhs = -(b[free] + H[np.ix_(free, held)] @ u[held])
            target[free] = _spd_solve(H[np.ix_(free, free)], rhs)
        p = target - u
        block: int | np.integer
        tau, block = 1.0, -1
        for i in np.flatnonzero(free):
            if p[i] < 0 and np.isfinite(lo[i]) and u[i] + p[i] < lo[i]:
                t = (lo[i] - u[i]) / p[i]
            elif p[i] > 0 and np.isfinite(hi[i]) and u[i] + p[i] > hi[i]:
                t = (hi[i] - u[i]) / p[i]
            else:
                continue
            if t < tau:
                tau, block = t, i
        u = u + tau * p
        if block >= 0:
            u[block] = lo[block] if p[block] < 0 else hi[block]
            held[block] = True
            continue
        nu = H @ u + b
        # a held variable is released when moving it into the box lowers the objective
        wrong = np.where(held & (u == lo), -nu, 0.0) + np.where(held & (u == hi) & (u != lo), nu, 0.0)
        scale = np.sqrt(np.abs(np.diag(H))) + 1e-300
        j = int(np.argmax(wrong / scale)) if held.any() else -1
        if j < 0 or wrong[j] / scale[j] <= 1e-12 * (1.0 + np.max(np.abs(b) / scale)):
            return u, held, nu
        held[j] = False
    return u, held, H @ u + b


class Condensed:
    """The Gauss-Newton QP of one :class:`Linearisation`, condensed onto ``u = (dh, each trial's dZ_0)``.

    Parameters
    ----------
    lin : Linearisation

    Attributes
    ----------
    H : ndarray (n_u, n_u)
        Reduced Gauss-Newton matrix ``J_r^T J_r`` (priors included): the
        information matrix of ``u`` (the covariance is ``s^2 H^-1``).
    b : ndarray (n_u,)
        ``J_r^T r``, ``r`` the residuals with the defects' propagation ``c_k`` added.
    """

    def __init__(self, lin: Linearisation):
        self.lin = lin
        nh = lin.n_head
        self.n_head = nh
        self.cols = []       # each trial's columns of u: the head, then its first node
        k = nh
        for t in lin.trials:
            nx = t.A.shape[1] if t.A.size else t.E.shape[2]
            self.cols.append(np.r_[np.arange(nh), np.arange(k, k + nx)])
            k += nx
        self.n_u = k
        H = np.zeros((k, k))
        b = np.zeros(k)
        self.G = []
        for t, cols in zip(lin.trials, self.cols, strict=True):
            G = self._forward(t)
            # reduced rows of all the trial's residuals, with the right-hand side as a last column, in
            # blocks of nodes that stay in cache (whole-trial temporaries make the time grow faster than N)
            T: Any = 0.0  # then the Gram matrix of the blocks' rows
            for a in range(0, G.shape[0], _BLOCK):
                R = np.matmul(t.E[a:a + _BLOCK], G[a:a + _BLOCK])
                R[:, :, :nh] += t.D[a:a + _BLOCK]
                R[:, :, -1] += t.e[a:a + _BLOCK]
                R2 = R.reshape(-1, R.shape[2])
                T = T + R2.T @ R2
            H[np.ix_(cols, cols)] += T[:-1, :-1]
            b[cols] += T[:-1, -1]
            self.G.append(G)
        if lin.prior_r.size:
            H[:nh, :nh] += lin.prior_J.T @ lin.prior_J
            b[:nh] += lin.prior_J.T @ lin.prior_r
        self.H = 0.5 * (H + H.T)
        self.b = b

    def scores(self, j: int) -> np.ndarray:
        """Trial ``j``'s per-node score ``R_k^T e_k`` (N, its columns of ``u``): ``b`` is their sum.

        ``R_k = E_k G_k + D_k`` are node ``k``'s reduced rows; the series gives
        the covariance of ``b`` when the residuals are correlated in time (a
        sandwich covariance: :mod:`identification._shooting_covariance`).
        """
        t, G = self.lin.trials[j], self.G[j]
        nh, n = self.n_head, len(self.cols[j])
        out = np.zeros((G.shape[0], n))
        for a in range(0, G.shape[0], _BLOCK):
            R = np.matmul(t.E[a:a + _BLOCK], G[a:a + _BLOCK, :, :n])
            R[:, :, :nh] += t.D[a:a + _BLOCK]
            out[a:a + _BLOCK] = np.einsum("kmj,km->kj", R, t.e[a:a + _BLOCK])
        return out

    def _forward(self, t: TrialLinearisation) -> np.ndarray:
        """``[G_k | c_k]`` for every node: ``dZ_k = G_k u_trial + c_k`` (forward recursion)."""
        N, nx = t.E.shape[0], t.E.shape[2]
        nh = t.D.shape[2]
        L = nh + nx
        G0 = np.zeros((nx, L + 1))
        G0[:, nh:L] = np.eye(nx)
        add = np.zeros((N - 1, nx, L + 1))
        add[:, :, :nh] = t.B
        add[:, :, L] = t.g
        return linear_recursion(t.A, add, G0)

    def nodes(self, u: np.ndarray) -> list[np.ndarray]:
        """Each trial's node steps ``dZ`` (N, nx) for the free step ``u`` (the dependent nodes recovered)."""
        out = []
        for G, cols in zip(self.G, self.cols, strict=True):
            v = np.r_[u[cols], 1.0]
            out.append(G @ v)
        return out

    def predicted(self, u: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Linearised residuals after the step: per trial ``rho`` (N, m), and the priors'."""
        nh = self.n_head
        rho = []
        for t, G, cols in zip(self.lin.trials, self.G, self.cols, strict=True):
            v = np.r_[u[cols], 1.0]
            rho.append(np.einsum("kmi,ki->km", t.E, G @ v) + t.D @ v[:nh] + t.e)
        lin = self.lin
        rp = lin.prior_r + lin.prior_J @ u[:self.n_head] if lin.prior_r.size else lin.prior_r
        return rho, rp

    def multipliers(self, rho: list[np.ndarray]) -> list[np.ndarray]:
        """The continuity constraints' multipliers of the QP, per trial (N-1, nx), by the transposed recursion.

        Stationarity of ``1/2 |rho|^2 + lambda^T (g + A dV)`` in the dependent
        node ``dZ_k`` (``k >= 1``) gives ``lambda_{k-1} = A_k^T lambda_k + E_k^T
        rho_k`` with ``lambda_{N-1} = 0`` (IPOPT's sign convention, ``L = f + g^T lambda``).
        """
        out = []
        for t, r in zip(self.lin.trials, rho, strict=True):
            N = t.E.shape[0]
            v = np.einsum("kmi,km->ki", t.E, r)
            # backwards: mu_i = lambda_{N-2-i}, mu_0 = v_{N-1}, mu_{i+1} = A_{N-2-i}^T mu_i + v_{N-2-i}
            AT = t.A[1:][::-1].transpose(0, 2, 1)
            mu = linear_recursion(AT, v[1:N - 1][::-1, :, None], v[N - 1][:, None])
            out.append(mu[::-1, :, 0].copy())
        return out


@dataclass
class StageResult:
    """Outcome of :func:`solve_stage`.

    ``status`` is one of ``STATUS_CONVERGED``, ``STATUS_MAX_ITER``,
    ``STATUS_LINE_SEARCH``, ``STATUS_NON_FINITE`` (a
    :class:`~pendulum_rig.status.Status` of the solver ``"Gauss-Newton"``,
    named as IPOPT's statuses); ``success`` is ``status.success`` (a property).
    ``system`` is the condensed system at ``x`` (the last linearisation: at
    convergence the solution's, which the covariance reuses); ``held`` the
    head variables held on a bound there; ``damped`` how many iterations
    needed a Levenberg-Marquardt shift; ``history`` ``(cost, infeasibility,
    |J dV|)`` per iterate.
    """

    x: np.ndarray
    status: Status
    iterations: int
    cost: float
    infeasibility: float
    system: Condensed | None = None
    held: np.ndarray | None = None
    damped: int = 0
    history: list = field(default_factory=list)

    @property
    def success(self) -> bool:
        """The stage converged (``status.success``)."""
        return self.status.success


def solve_stage(x0: np.ndarray, *, linearise: Callable, evaluate: Callable, apply_step: Callable,
                lo: np.ndarray, hi: np.ndarray, max_iter: int, step_tol: float, constr_tol: float,
                report: Callable[[int, float, float, str], None] | None = None,
                acceptable: tuple[int, float, float] | None = None) -> StageResult:
    """Gauss-Newton SQP iterations with condensing, an active set on the head's bounds and an l1-merit line search.

    Parameters
    ----------
    x0 : ndarray
        Start (the head inside its bounds).
    linearise : callable
        ``linearise(x) -> Linearisation`` (or None when an evaluation is not finite).
    evaluate : callable
        ``evaluate(x) -> (cost, l1 norm of the defects, max |defect|)`` (None when not finite).
    apply_step : callable
        ``apply_step(x, u, dZ, alpha, held) -> x_new``: the iterate moved by
        ``alpha`` times the step (``u`` the free variables' step, ``dZ`` each
        trial's node steps, ``held`` the variables held on a bound).
    lo, hi : ndarray (n_head,)
        Bounds of the head (``-inf``/``inf`` where none).
    max_iter : int
        Steps allowed; the status is ``Maximum_Iterations_Exceeded`` when
        the test has not passed after that many.
    step_tol, constr_tol : float
        Convergence test (module docstring).
    acceptable : (int, float, float), optional, keyword-only
        ``(iterations, step_tol, constr_tol)``: after that many iterations an
        iterate that passes the looser test ends the stage, with the status
        ``Solved_To_Acceptable_Level`` (IPOPT's rule of the same name): a
        stage that converges only linearly stops where its remaining steps
        no longer move the fit.
    report : callable, optional
        ``report(iteration, cost, infeasibility, extra)`` once per iterate.
    """
    x = np.asarray(x0, dtype=float).copy()
    rho_pen = 0.0
    history: list[tuple[float, float, float]] = []
    lin = linearise(x)
    it = 0
    damped = 0
    alpha_text = ""
    while True:
        if lin is None:
            return StageResult(x, STATUS_NON_FINITE, it, float("nan"), float("nan"), history=history)
        cost, inf, l1 = lin.cost(), lin.infeasibility(), lin.l1()
        try:
            sysm, u, held, was_damped = _bounded_step(lin, x, lo, hi)
        except np.linalg.LinAlgError:
            return StageResult(x, STATUS_NON_FINITE, it, cost, inf, history=history)
        if was_damped:
            damped += 1
        rho, rp = sysm.predicted(u)
        decrement = _decrement(lin, rho, rp)
        history.append((cost, inf, decrement))
        if report is not None:
            report(it, cost, inf, f"step {decrement:9.2e}{alpha_text}")
        status = _stop_status(it, inf, decrement, max_iter=max_iter, step_tol=step_tol, constr_tol=constr_tol,
                              acceptable=acceptable)
        if status is not None:
            return StageResult(x, status, it, cost, inf, system=sysm, held=held, damped=damped, history=history)
        # the step descends on the l1 merit when rho_pen > |lambda|_inf (Nocedal and Wright, Thm. 18.2);
        # raised only when needed and never lowered within a stage, so the merit does not change under the
        # line search from one iteration to the next unless it must
        lam_max = _lam_max(sysm, rho)
        if rho_pen <= lam_max:
            rho_pen = 1.5 * lam_max + 1e-10
        step = _line_search(lin, sysm, x, u, held, rho, rp, cost, l1, rho_pen, apply_step, evaluate)
        if step is None:
            return StageResult(x, STATUS_LINE_SEARCH, it, cost, inf, system=sysm, held=held,
                               damped=damped, history=history)
        x, alpha = step
        it += 1
        alpha_text = "" if alpha == 1.0 else f"  alpha {alpha:.3g}"
        lin = linearise(x)


def _bounded_step(
    lin: Linearisation, x: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[Condensed, np.ndarray, np.ndarray, bool]:
    """The condensed system at `lin`, its step within the head's bounds, the variables held, whether LM-damped."""
    sysm = Condensed(lin)
    nh = lin.n_head
    lo_u = np.full(sysm.n_u, -np.inf)
    hi_u = np.full(sysm.n_u, np.inf)
    lo_u[:nh] = lo - x[:nh]
    hi_u[:nh] = hi - x[:nh]
    # an iterate on its bound: exactly zero room (no round-off that would read as room)
    lo_u[:nh][lo_u[:nh] > 0] = 0.0
    hi_u[:nh][hi_u[:nh] < 0] = 0.0
    u, held, _ = box_qp(sysm.H, sysm.b, lo_u, hi_u)
    return sysm, u, held, _spd_factor(sysm.H[np.ix_(~held, ~held)])[2] > 0


def _decrement(lin: Linearisation, rho: list, rp: np.ndarray) -> float:
    """The step's change of the fitted residuals, |J dV| (noise units)."""
    Jd2 = sum(float(np.sum((r - t.e) ** 2)) for r, t in zip(rho, lin.trials, strict=True))
    Jd2 += float(np.sum((rp - lin.prior_r) ** 2))
    return math.sqrt(Jd2)


def _stop_status(
    it: int, inf: float, decrement: float, *, max_iter: int, step_tol: float, constr_tol: float,
    acceptable: tuple[int, float, float] | None,
) -> Status | None:
    """The status that ends the stage at this iterate (converged, acceptable, out of steps), or None to go on."""
    if inf <= constr_tol and decrement <= step_tol:
        return STATUS_CONVERGED
    if acceptable is not None and it >= acceptable[0] and inf <= acceptable[2] and decrement <= acceptable[1]:
        return STATUS_ACCEPTABLE
    if it >= max_iter:
        return STATUS_MAX_ITER
    return None


def _line_search(
    lin: Linearisation, sysm: Condensed, x: np.ndarray, u: np.ndarray, held: np.ndarray, rho: list,
    rp: np.ndarray, cost: float, l1: float, rho_pen: float, apply_step: Callable, evaluate: Callable,
) -> tuple[np.ndarray, float] | None:
    """Backtracking on the l1 merit from the full step: the new iterate and its step length (None: none found)."""
    dZ = sysm.nodes(u)
    grad_d = sum(float(np.sum(t.e * (r - t.e))) for r, t in zip(rho, lin.trials, strict=True))
    grad_d += float(lin.prior_r @ (rp - lin.prior_r)) if lin.prior_r.size else 0.0
    slope = grad_d - rho_pen * l1
    phi0 = cost + rho_pen * l1
    alpha = 1.0
    while True:
        x_try = apply_step(x, u, dZ, alpha, held)
        val = evaluate(x_try)
        if val is not None:
            c_try, l1_try, _ = val
            phi = c_try + rho_pen * l1_try
            if phi <= phi0 + _ARMIJO * alpha * min(slope, 0.0) + _ROUNDOFF * abs(phi0):
                return x_try, alpha
        alpha *= 0.5
        if alpha < _ALPHA_MIN:
            return None


def _lam_max(sysm: Condensed, rho) -> float:
    lam = sysm.multipliers(rho)
    return max((float(np.max(np.abs(v))) for v in lam if v.size), default=0.0)
