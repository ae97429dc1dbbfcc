"""The joint fit of a user model: its variables, scaling, compiled kernels, objective and linearisation.

The problem :func:`identification.user_fit.fit_user` hands to the condensed
Gauss-Newton iteration (:func:`identification._condensed.solve_stage`), built
as the rig's (:mod:`identification._shooting_nlp`):

* the variables ``V = (h, Z_1, Z_2, ...)``: the head ``h``, one entry per
  fitted parameter, ``p_i = guess_i + scale_i h_i`` (``scale_i = |guess_i|``,
  or 1e-2 for a zero guess: a damping guessed at 0 still moves), so that the
  head is O(1) and its bounds stay linear; each trial's nodes ``Z_k = X_k /
  x_scale`` (one per sample, :attr:`UserModel.x_scale`);
* per trial, kernels mapped over its samples: one RK4 sub-step (chained
  ``substeps`` times at run time, the Jacobians by the product rule, as the
  rig's ``_Substeps``) with the known inputs interpolated linearly between
  the samples, and the markers, each with its Jacobians;
* the residuals: each marker coordinate minus the data over its noise
  ``sigma`` (missing samples masked), under the quadratic loss or Huber's
  (as a least-squares residual ``sign(r) sqrt(2 rho(r))``, so that the
  Gauss-Newton iteration minimises the sum of ``rho`` itself).
"""

from __future__ import annotations

import math
import re

import casadi as ca
import numpy as np

from pendulum_rig.compiled import compiled_together
from pendulum_rig.usermodel import UserModel

from ._condensed import Linearisation, TrialLinearisation
from ._shooting_nlp import _jac_t, _Mapped

__all__ = ["UserProblem", "choose_user_substeps", "SUBSTEP_CHOICES"]

#: Candidate RK4 sub-step counts (the rig's).
SUBSTEP_CHOICES = (2, 4, 8, 16, 32)
#: Largest ``h |lambda|`` of an oscillatory mode (RK4's relative frequency error ``(h omega)^4 / 120``:
#: 7e-5) and of a real one (the smoothed friction's stiffness on a stuck coordinate): the rig's bounds.
_H_OMEGA, _H_LAMBDA = 0.3, 0.5


def choose_user_substeps(model: UserModel, states: np.ndarray, rate_hz: float, eps: float) -> int:
    """RK4 sub-steps per sample: the step resolves the fastest mode of the model at the guesses.

    The modes are the eigenvalues of ``d ode / dx`` at `states` (rows, the
    model's state order; with Coulomb terms also at the same states with
    their coordinates at rest, where the smoothed friction is stiffest) at the
    smallest smoothing `eps`; each oscillatory one
    must keep ``h |lambda| <= 0.3`` and each real one (a smoothed friction on a
    stuck coordinate) ``h |lambda| <= 0.5``, ``h = 1 / (rate_hz substeps)``;
    the smallest count of ``(2, 4, 8, 16, 32)`` that does is used.
    """
    nx, m3 = len(model.state_names), len(model.input_names)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", m3)
    jac = ca.Function("user_ode_jac", [x, u], [ca.jacobian(model.ode()(x, u, model.guess, eps), x)])
    h_max = math.inf
    rows = np.atleast_2d(np.asarray(states, dtype=float))
    # the smoothed friction is stiffest where its coordinate is at rest (tanh'(0)): the rows again with
    # every Coulomb coordinate's velocity at 0 (a stuck slider, as the rig's formula assumes)
    order = [c.name for c in model.state_coordinates]
    vel = [2 * order.index(c.coordinate) + 1 for c in model.coulomb]
    if vel:
        still = rows.copy()
        still[:, vel] = 0.0
        rows = np.vstack([rows, still])
    for row in rows:
        J = np.asarray(jac(row, np.zeros(m3)), dtype=float)
        if not np.all(np.isfinite(J)):
            continue                # a state where the model is not finite: the fit's start refuses it
        lam = np.linalg.eigvals(J)
        for v in lam[np.isfinite(lam)]:
            mag = abs(v)
            if mag > 0:
                h_max = min(h_max, (_H_OMEGA if abs(v.imag) > 0.1 * mag else _H_LAMBDA) / mag)
    for n in SUBSTEP_CHOICES:
        if 1.0 / (rate_hz * n) <= h_max:
            return n
    return SUBSTEP_CHOICES[-1]


def head_scale(model: UserModel) -> np.ndarray:
    """The fitted parameters' scales (``|guess|``, 1e-2 for a zero guess), shape (n_fitted,)."""
    g = model.guess[model.fitted]
    return np.where(g != 0.0, np.abs(g), 1e-2)


class _Chain:
    """One sample as ``n`` chained sub-steps of a mapped sub-step kernel, inputs interpolated linearly."""

    def __init__(self, kernel: _Mapped, n: int):
        self.kernel, self.n = kernel, n

    def __call__(self, x, u0, u1, p, dt, eps) -> list[np.ndarray]:
        h = np.asarray(dt, dtype=float) / self.n
        du = (u1 - u0) / self.n
        out = self.kernel(x, u0, u0 + du, p, h, eps)
        if len(out) == 1:
            for s in range(1, self.n):
                out = self.kernel(out[0], u0 + s * du, u0 + (s + 1) * du, p, h, eps)
            return [out[0].copy()]
        A, B = out[1].copy(), out[2].copy()
        for s in range(1, self.n):
            out = self.kernel(out[0], u0 + s * du, u0 + (s + 1) * du, p, h, eps)
            B = np.matmul(out[1], B) + out[2]
            A = np.matmul(out[1], A)
        return [out[0].copy(), A, B]


def _kernels(model: UserModel, compile_c: bool) -> list[ca.Function]:
    """``step_jac, step, markers_jac, markers`` of one RK4 sub-step and the markers (SX, maybe compiled).

    The sub-step takes the inputs at its start and end (``ua``, ``ub``: the
    midpoint stages see their mean, the linear interpolation); a model without
    inputs gets one unused input entry (a mapped kernel needs a column).
    """
    nx, npar, m3 = len(model.state_names), len(model.parameters), len(model.input_names)
    x, p, h, eps = ca.SX.sym("x", nx), ca.SX.sym("p", npar), ca.SX.sym("h"), ca.SX.sym("eps")
    ua, ub = ca.SX.sym("ua", max(m3, 1)), ca.SX.sym("ub", max(m3, 1))
    f = model.ode()
    ua_, ub_ = ua[:m3], ub[:m3]
    um = 0.5 * (ua_ + ub_)
    k1 = f(x, ua_, p, eps)
    k2 = f(x + h / 2 * k1, um, p, eps)
    k3 = f(x + h / 2 * k2, um, p, eps)
    k4 = f(x + h * k3, ub_, p, eps)
    xn = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y = model.marker_function()(x, p)
    tag = re.sub(r"\W", "_", model.name)
    funs = [ca.Function(f"uf_substep_jac_{tag}", [x, ua, ub, p, h, eps], [xn, _jac_t(xn, x), _jac_t(xn, p)]),
            ca.Function(f"uf_substep_{tag}", [x, ua, ub, p, h, eps], [xn]),
            ca.Function(f"uf_markers_jac_{tag}", [x, p], [y, _jac_t(y, x), _jac_t(y, p)]),
            ca.Function(f"uf_markers_{tag}", [x, p], [y])]
    return compiled_together(funs) if compile_c else funs


def huber(r: np.ndarray, delta: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Huber's loss as a least-squares residual: ``(e, de/dr)`` with ``e^2 / 2 = rho(r)`` (None: quadratic)."""
    if delta is None:
        return r, np.ones_like(r)
    a = np.abs(r)
    big = a > delta
    e = r.copy()
    d = np.ones_like(r)
    root = np.sqrt(2.0 * delta * a[big] - delta**2)
    e[big] = np.sign(r[big]) * root
    d[big] = delta / root
    return e, d


class UserProblem:
    """The multiple-shooting problem of one user model over its trials (module docstring).

    Parameters
    ----------
    model : UserModel
    trials : sequence of UserTrial
        Validated against the model (its markers, its inputs).
    substeps : int
        RK4 sub-steps per sample.
    compile_c : bool
        C-compile the kernels (:func:`pendulum_rig.compiled.compiled_together`).

    Attributes ``sigma`` (ny,) mm, ``delta`` (Huber's threshold in noise
    units, None: quadratic) and ``eps`` are the stage's and may be changed
    between stages.
    """

    def __init__(self, model: UserModel, trials, *, substeps: int, compile_c: bool):
        self.model = model
        self.substeps = substeps
        self.fitted = np.flatnonzero(model.fitted)
        self.p0 = model.guess
        self.scale = head_scale(model)
        self.nh = nh = self.fitted.size
        lo, hi = model.bounds
        self.lo = (lo[self.fitted] - self.p0[self.fitted]) / self.scale
        self.hi = (hi[self.fitted] - self.p0[self.fitted]) / self.scale
        self.x_scale = model.x_scale
        self.nx = nx = len(model.state_names)
        self.ny = len(model.output_names)
        step_jac, step, mark_jac, mark = _kernels(model, compile_c)
        self.layout: list[dict] = []
        k = nh
        for t in trials:
            N = t.time_s.size
            Y = np.column_stack([np.asarray(t.markers[m], dtype=float) for m in model.markers])
            M = np.isfinite(Y)
            U = np.zeros((N, 1)) if t.inputs is None else np.asarray(t.inputs, dtype=float)
            self.layout.append({
                "name": t.name, "N": N, "k0": k, "dt": np.diff(t.time_s), "Y": np.where(M, Y, 0.0),
                "M": M.astype(float), "U0": U[:-1].copy(), "U1": U[1:].copy(),
                "step_jac": _Chain(_Mapped(step_jac, N - 1), substeps), "step": _Chain(_Mapped(step, N - 1), substeps),
                "markers_jac": _Mapped(mark_jac, N), "markers": _Mapped(mark, N)})
            k += nx * N
        self.nV = k
        self.n_obs = int(sum(lay["M"].sum() for lay in self.layout))
        self.sigma = np.ones(self.ny)
        self.delta: float | None = None
        self.eps = 1e-2

    # --- the variables -----------------------------------------------------------------------
    def parameters(self, x: np.ndarray) -> np.ndarray:
        """All the parameters (the model's order) of the iterate `x` (or its head), shape (np,)."""
        p = self.p0.copy()
        p[self.fitted] = self.p0[self.fitted] + self.scale * np.asarray(x, dtype=float)[:self.nh]
        return p

    def head_of(self, p: np.ndarray) -> np.ndarray:
        """The head of the parameters `p` (the model's order), shape (n_fitted,)."""
        return (np.asarray(p, dtype=float)[self.fitted] - self.p0[self.fitted]) / self.scale

    def nodes(self, x: np.ndarray, lay: dict) -> np.ndarray:
        """A trial's states ``X`` (N, nx) of `x`."""
        k0, N = lay["k0"], lay["N"]
        return self.x_scale * x[k0:k0 + self.nx * N].reshape(N, self.nx)

    def vector(self, head: np.ndarray, states: list[np.ndarray]) -> np.ndarray:
        """The iterate of a head and each trial's states (N, nx)."""
        return np.concatenate([np.asarray(head, dtype=float)]
                              + [(np.asarray(X, dtype=float) / self.x_scale).ravel() for X in states])

    # --- residuals, evaluation and linearisation ---------------------------------------------
    def residual_mm(self, x: np.ndarray) -> list[np.ndarray]:
        """Each trial's marker residuals ``model - data`` (N, ny) mm, NaN where the data are missing."""
        p = self.parameters(x)
        out = []
        for lay in self.layout:
            (pos,) = lay["markers"](self.nodes(x, lay), p)
            out.append(np.where(lay["M"] > 0, pos - lay["Y"], np.nan))
        return out

    def _terms(self, x: np.ndarray, p: np.ndarray, lay: dict) -> tuple[float, float, float]:
        """One trial's ``(cost, |g|_1, max |g|)``."""
        X = self.nodes(x, lay)
        (Xn,) = lay["step"](X[:-1], lay["U0"], lay["U1"], p, lay["dt"], self.eps)
        g = np.abs(Xn - X[1:]) / self.x_scale
        (pos,) = lay["markers"](X, p)
        e, _ = huber(lay["M"] * (pos - lay["Y"]) / self.sigma, self.delta)
        return 0.5 * float(np.sum(e * e)), float(g.sum()), float(g.max()) if g.size else 0.0

    def evaluate(self, x: np.ndarray):
        """``(cost, |g|_1, max |g|)`` at `x` (no derivatives); None when something is not finite."""
        p = self.parameters(x)
        cost, l1, inf = 0.0, 0.0, 0.0
        for lay in self.layout:
            c, a, b = self._terms(x, p, lay)
            cost, l1, inf = cost + c, l1 + a, max(inf, b)
        if not (math.isfinite(cost) and math.isfinite(l1)):
            return None
        return cost, l1, inf

    def bad_trial(self, x: np.ndarray) -> str | None:
        """The first trial whose residuals or defects are not finite at `x` (None: all are)."""
        p = self.parameters(x)
        for lay in self.layout:
            c, a, b = self._terms(x, p, lay)
            if not (math.isfinite(c) and math.isfinite(a) and math.isfinite(b)):
                return str(lay["name"])
        return None

    def linearise(self, x: np.ndarray) -> Linearisation | None:
        """The Gauss-Newton linearisation at `x` (:class:`identification._condensed.Linearisation`)."""
        p = self.parameters(x)
        sc, fit, ps = self.x_scale, self.fitted, self.scale
        trials = []
        for lay in self.layout:
            X = self.nodes(x, lay)
            Xn, A, Bp = lay["step_jac"](X[:-1], lay["U0"], lay["U1"], p, lay["dt"], self.eps)
            g = (Xn - X[1:]) / sc
            # scaled nodes and head: dZ_{k+1} = S^-1 A S dZ_k + S^-1 B P dh
            A = A * (sc[None, None, :] / sc[None, :, None])
            B = Bp[:, :, fit] * ps[None, None, :] / sc[None, :, None]
            pos, Px, Pp = (a.copy() for a in lay["markers_jac"](X, p))
            e, d = huber(lay["M"] * (pos - lay["Y"]) / self.sigma, self.delta)
            W = lay["M"] * d / self.sigma
            E = W[:, :, None] * Px * sc[None, None, :]
            D = W[:, :, None] * Pp[:, :, fit] * ps[None, None, :]
            trials.append(TrialLinearisation(A=A, B=B, g=g, E=E, D=D, e=e))
        lin = Linearisation(trials=trials, prior_r=np.zeros(0), prior_J=np.zeros((0, self.nh)), n_head=self.nh)
        if not (math.isfinite(lin.cost()) and all(np.all(np.isfinite(t.A)) and np.all(np.isfinite(t.B))
                                                  and np.all(np.isfinite(t.E)) and np.all(np.isfinite(t.D))
                                                  for t in trials)):
            return None
        return lin

    def stepper(self, lo: np.ndarray, hi: np.ndarray):
        """``apply_step(x, u, dZ, alpha, held)`` of :func:`~identification._condensed.solve_stage` in `lo`, `hi`."""
        nh = self.nh

        def apply_step(x, u, dZ, alpha, held):
            xn = x.copy()
            xn[:nh] = np.clip(x[:nh] + alpha * u[:nh], lo, hi)
            if alpha == 1.0:
                # a variable held on its bound lands exactly on it (no round-off off the bound)
                for i in np.flatnonzero(held[:nh]):
                    target = x[i] + u[i]
                    xn[i] = lo[i] if abs(target - lo[i]) <= abs(target - hi[i]) else hi[i]
            for lay, dz in zip(self.layout, dZ, strict=True):
                k0, n = lay["k0"], self.nx * lay["N"]
                xn[k0:k0 + n] += alpha * dz.ravel()
            return xn

        return apply_step
