"""The MHE's whole per-frame step as one compiled CasADi function.

:func:`frame_functions` generates, for one model, horizon and loss, the
function ``frame(s, y, f, dt, n_max, c) -> s_next`` that does everything
:meth:`mhe._stepper.WindowStepper.step` does for one frame, in the same order
and with the same formulas (so the two agree to rounding):

1. the window slides: the arrival cost is updated with the outgoing frame
   (an EKF step at the window's estimate of it, Huber-inflated ``R``), whose
   ``h`` is kept for the outlier test (``left``);
2. the prediction over ``dt`` (the warm start's new last node, the
   covariance's prediction and, with the calibration's covariance, the
   "consider" prediction);
3. the innovation against it (``nis``); a gross outlier is blanked;
4. the window's Gauss-Newton iterations, each solved by the Kalman / RTS
   recursion of :mod:`mhe._riccati` (no general sparse factorisation),
   stopped as soon as the step is below ``gn_tol`` (a CasADi conditional: the
   remaining iterations are not evaluated), at most ``n_max`` of them (0: the
   frame is predicted, 1: the real-time iteration);
5. the covariance update of the filtering estimate.

Every per-frame quantity lives in one flat state vector ``s`` (layout:
:class:`StateLayout`), so a call is one buffer in and one out, and a whole
log is the same function ``mapaccum``-ed over frames (:meth:`FrameKernels.chunk`,
:meth:`CompiledStepper.steps`: calls of :data:`LOG_CHUNK` frames). Every calibration-dependent
value (``p``, ``sigma``, ``q``, the consider covariance, the scaling floor, ``gn_tol``) is an input ``c``: one
compiled copy serves every calibration of a model and horizon.

A frame whose iterations did not converge is reported in ``s`` (``conv = 0``);
the caller then solves that window with IPOPT from ``s_mid`` (the state after
steps 1-3) and finishes it with ``post(s_mid, Z, V, c)`` (steps 5 on).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from pendulum_rig.compiled import compiled_together
from pendulum_rig.errors import DataError
from pendulum_rig.gaussian import GROSS_Z
from pendulum_rig.kernels import Kernel, linearization_kernel

from ._arrival import sqrt_information
from ._riccati import chol, chol_solve, gauss_newton_step, linearizations
from ._stepper import LATE_PREDICTED, LATE_RTI, StepRecord, non_finite, window_outputs
from .window import _RTI_NON_FINITE, GN_CONVERGED, RTI_STEP

__all__ = ["LOG_CHUNK", "CompiledStepper", "FrameFunctions", "FrameKernels", "StateLayout", "frame_functions"]

#: Frames per call of the whole-log kernel (16 blocks; a 60 s log at 100 Hz is 6 calls). CasADi's
#: mapaccum holds work memory in proportion to its length (measured: about 6 MB a block of 64
#: frames at N = 20: 100 MB for this chunk, 1.2 GB for 8,192 frames), so a log of any length runs
#: in calls of this size: memory flat in the log's length.
LOG_CHUNK = 1024
#: Frames per block of the whole-log kernel (a call is whole blocks; the last one padded with
#: predicted frames whose states are not used).
BLOCK = 64


class StateLayout:
    """Named blocks of a flat vector, as CasADi (column-major) matrices or numpy views.

    Parameters
    ----------
    blocks : list of (name, rows, cols)
    """

    def __init__(self, blocks):
        self.blocks = {}
        i = 0
        for name, r, c in blocks:
            self.blocks[name] = (slice(i, i + r * c), r, c)
            i += r * c
        self.size = i

    def split(self, s: ca.MX) -> dict:
        """The blocks of an MX vector, each as an (rows, cols) matrix."""
        return {n: ca.reshape(s[sl], r, c) for n, (sl, r, c) in self.blocks.items()}

    def join(self, parts: dict) -> ca.MX:
        """The flat vector of the blocks (all of them, by name)."""
        return ca.vertcat(*[ca.vec(parts[n]) for n in self.blocks])

    def view(self, buf: np.ndarray, name: str) -> np.ndarray:
        """A numpy view of a block: shape (cols, rows), i.e. the transpose (a node per row)."""
        sl, r, c = self.blocks[name]
        return buf[sl].reshape(c, r)


def _masked_joseph(x, P, e, H, R):
    """Joseph update with the unmeasured channels' rows of ``H`` and entries of ``e`` zero.

    Equal to the update on the measured channels only (their ``S`` block is ``R``, their
    gain column zero), as :func:`pendulum_rig.gaussian.masked_update`.
    """
    HP = H @ P
    S = HP @ H.T + R
    Kt = chol_solve(chol(S), HP)
    K = Kt.T
    IKH = ca.SX.eye(P.shape[0]) - K @ H
    Pn = IKH @ P @ IKH.T + (K @ R) @ K.T
    return x + K @ e, 0.5 * (Pn + Pn.T)


def _inflation(z, delta):
    """:func:`mhe._arrival.huber_inflation` of the normalised residual ``z`` (zeros where missing)."""
    return ca.sqrt(1.0 + ca.sumsqr(z) / (delta * delta))


@dataclass
class FrameFunctions:
    """The functions of :func:`frame_functions` (CasADi, before compilation) and their layouts."""

    full: ca.Function           # (s, y, f, dt, n_max, c) -> (s_next, s_mid)
    frame: ca.Function          # (s, y, f, dt, n_max, c) -> s_next
    post: ca.Function           # (s_mid, Z, V, c) -> s_next
    state: StateLayout
    consts: StateLayout
    N: int


def frame_functions(model, N: int, *, huber_delta: float | None, gn_max_iter: int, warm_start: bool,
                    consider: np.ndarray) -> FrameFunctions:
    """Build the frame functions of the module docstring (uncompiled CasADi functions).

    Parameters
    ----------
    model : StateSpaceModel
    N : int
        The horizon.
    huber_delta : float or None, keyword-only
        The pseudo-Huber threshold; None: the quadratic loss.
    gn_max_iter : int, keyword-only
        The most Gauss-Newton iterations per frame.
    warm_start : bool, keyword-only
    consider : ndarray of int, keyword-only
        Entries of ``p`` whose covariance the std counts (empty: none).
    """
    nx, nw, ny, npar, nc = model.nx, model.nw, model.ny, model.np, int(np.size(consider))
    state = StateLayout([("X", nx, N), ("V", nw, N - 1), ("Yw", ny, N), ("Fw", ny, N), ("dtw", 1, N - 1),
                         ("zbar", nx, 1), ("Pbar", nx, nx), ("Pend", nx, nx), ("Pxx", nx, nx), ("Pxp", nx, nc),
                         ("k", 1, 1), ("dt_last", 1, 1), ("nis", 1, 1), ("m", 1, 1), ("gated", 1, 1),
                         ("left", ny, 1), ("full", 1, 1), ("std", nx, 1), ("step", 1, 1), ("iters", 1, 1),
                         ("conv", 1, 1)])
    consts = StateLayout([("p", npar, 1), ("sigma", ny, 1), ("q2", nw, 1), ("C", nc, nc), ("floor", nx, 1),
                          ("tol", 1, 1)])
    stepjac, outjac = linearizations(model)
    x_, w_, dt_, p_ = (ca.SX.sym("x", nx), ca.SX.sym("w", nw), ca.SX.sym("dt"), ca.SX.sym("p", npar))
    # reverse mode (one sweep per state / output, not one per parameter), the considered columns;
    # the step's in the prediction, the output's in the update
    cols = list(consider)
    jp_step = ca.Function("mhe_pjac_step", [x_, w_, dt_, p_],
                          [ca.jtimes(model.step(x_, w_, dt_, p_), p_, ca.SX.eye(nx), True).T[:, cols]
                           if nc else ca.SX(nx, 0)], {"cse": True})
    jp_out = ca.Function("mhe_pjac_output", [x_, p_],
                         [ca.jtimes(model.output(x_, p_), p_, ca.SX.eye(ny), True).T[:, cols]
                          if nc else ca.SX(ny, 0)], {"cse": True})
    gn = gauss_newton_step(model, N, huber_delta=huber_delta, linearized=(stepjac, outjac))
    joseph = _joseph_function(nx, ny)                 # one copy in the code, for the arrival cost and the covariance
    pre = _pre(model, N, state, consts, stepjac, outjac, jp_step, joseph, huber_delta, warm_start, nc)
    iterate = _iterations(gn, state, consts, N, gn_max_iter)
    post = _post(model, N, state, consts, outjac, jp_out, joseph, huber_delta, nc)
    s = ca.MX.sym("s", state.size)
    y = ca.MX.sym("y", ny)
    f = ca.MX.sym("f", ny)
    dt = ca.MX.sym("dt")
    n_max = ca.MX.sym("n_max")
    c = ca.MX.sym("c", consts.size)
    s_mid = pre(s, y, f, dt, c)
    Z, V, step, iters, conv = iterate(s_mid, n_max, c)
    s_next = post(s_mid, Z, V, c)
    sd = state.split(s_next)
    sd["step"], sd["iters"], sd["conv"] = step, iters, conv
    s_next = state.join(sd)
    full = ca.Function("mhe_frame_full", [s, y, f, dt, n_max, c], [s_next, s_mid])
    frame = ca.Function("mhe_frame", [s, y, f, dt, n_max, c], [s_next])
    return FrameFunctions(full=full, frame=frame, post=post, state=state, consts=consts, N=N)


def _pre(model, N, state, consts, stepjac, outjac, jp_step, joseph, huber_delta, warm_start, nc) -> ca.Function:
    """Steps 1-3: slide (arrival cost), predict, innovation; the window's data in place."""
    nx, nw, ny = model.nx, model.nw, model.ny
    s = ca.MX.sym("s", state.size)
    y = ca.MX.sym("y", ny)
    f = ca.MX.sym("f", ny)
    dt = ca.MX.sym("dt")
    c = ca.MX.sym("c", consts.size)
    S, K = state.split(s), consts.split(c)
    p, sigma, q2 = K["p"], K["sigma"], K["q2"]
    R = ca.diag(sigma**2)
    k = S["k"]
    first = k < 0.5
    full = k > N - 0.5
    X, V = S["X"], S["V"]
    zero_w = ca.DM.zeros(nw)
    out = dict(S)
    # 1. the arrival cost of the frame leaving the window (z = x: no parameters re-estimated)
    x0 = X[:, 0]
    dt0 = S["dtw"][0]
    xa, Aa, Ga = stepjac(x0, zero_w, dt0, p)
    ya, Ha = outjac(x0, p)
    f0 = S["Fw"][:, 0]
    y0 = S["Yw"][:, 0]
    zbar, Pbar = S["zbar"], S["Pbar"]
    Ra = R if huber_delta is None else R * _inflation(f0 * (y0 - ya) / sigma, huber_delta)
    zf, Pf = joseph(zbar, Pbar, f0 * (y0 - (ya + Ha @ (zbar - x0))), ca.diag(f0) @ Ha, Ra)
    z_next = xa + Aa @ (zf - x0)
    P_next = Aa @ Pf @ Aa.T + (Ga * ca.repmat((q2 / dt0).T, nx, 1)) @ Ga.T
    out["zbar"] = ca.if_else(full, z_next, zbar)
    out["Pbar"] = ca.if_else(full, 0.5 * (P_next + P_next.T), Pbar)
    out["left"] = ya
    out["full"] = full
    # 2. the prediction from the previous frame
    xl = X[:, N - 1]
    xn, A, G = stepjac(xl, zero_w, dt, p)
    Qd = q2 / dt
    P_pred = A @ S["Pend"] @ A.T + (G * ca.repmat(Qd.T, nx, 1)) @ G.T
    out["Pend"] = ca.if_else(first, S["Pend"], P_pred)    # the first frame's P_pred is P0
    x_new = ca.if_else(first, xl, xn)
    if nc:
        Fp = jp_step(xl, zero_w, dt, p)
        Cc = K["C"]
        APxp = A @ S["Pxp"]
        FpC = Fp @ Cc
        Pxx = A @ S["Pxx"] @ A.T + APxp @ Fp.T + Fp @ APxp.T + FpC @ Fp.T + (G * ca.repmat(Qd.T, nx, 1)) @ G.T
        out["Pxx"] = ca.if_else(first, S["Pxx"], 0.5 * (Pxx + Pxx.T))
        out["Pxp"] = ca.if_else(first, S["Pxp"], APxp + FpC)
    if warm_start:
        out["X"] = ca.if_else(first, X, ca.horzcat(X[:, 1:], x_new))
        out["V"] = ca.if_else(first, V, ca.horzcat(V[:, 1:], ca.DM.zeros(nw, 1)))
    else:
        out["X"] = ca.repmat(x_new, 1, N)
        out["V"] = ca.DM.zeros(nw, N - 1)
    Yw = ca.if_else(first, S["Yw"], ca.horzcat(S["Yw"][:, 1:], ca.DM.zeros(ny, 1)))
    Fw = ca.if_else(first, S["Fw"], ca.horzcat(S["Fw"][:, 1:], ca.DM.zeros(ny, 1)))
    out["dtw"] = ca.if_else(first, S["dtw"], ca.horzcat(S["dtw"][:, 1:], dt))
    out["dt_last"] = ca.if_else(first, 0.0, dt)
    # 3. the innovation against the prediction; a gross outlier is blanked
    Pp = out["Pend"]
    yh, H = outjac(x_new, p)
    e = f * (y - yh)
    nis = _nis_function(nx, ny)(Pp, e, ca.diag(f) @ H, R)
    m = ca.sum1(f)
    gated = ca.logic_and(m > 0.5, ca.logic_not(nis <= GROSS_Z**2 * m))
    f_used = ca.if_else(gated, ca.DM.zeros(ny), f)
    out["Yw"] = ca.horzcat(Yw[:, :-1], f_used * y)
    out["Fw"] = ca.horzcat(Fw[:, :-1], f_used)
    out["nis"] = nis
    out["m"] = m
    out["gated"] = gated
    return ca.Function("mhe_pre", [s, y, f, dt, c], [state.join(out)])


def _joseph_function(nx, ny) -> ca.Function:
    x = ca.SX.sym("x", nx)
    P = ca.SX.sym("P", nx, nx)
    e = ca.SX.sym("e", ny)
    H = ca.SX.sym("H", ny, nx)
    R = ca.SX.sym("R", ny, ny)
    return ca.Function("mhe_joseph", [x, P, e, H, R], list(_masked_joseph(x, P, e, H, R)))


def _nis_function(nx, ny) -> ca.Function:
    P = ca.SX.sym("P", nx, nx)
    e = ca.SX.sym("e", ny)
    H = ca.SX.sym("H", ny, nx)
    R = ca.SX.sym("R", ny, ny)
    sol = chol_solve(chol(H @ P @ H.T + R), e)
    return ca.Function("mhe_nis", [P, e, H, R], [ca.dot(e, sol)])


def _window_data(S, K):
    """The window NLP's data from the state after steps 1-3 (as :meth:`WindowStepper.step` fills it)."""
    dtw = S["dtw"]
    q2 = K["q2"]
    wsd = ca.if_else(ca.repmat(dtw, q2.numel(), 1) > 0, ca.sqrt(q2 @ (1.0 / ca.fmax(dtw, 1e-300))), 1.0)
    xsc = ca.fmax(ca.sqrt(ca.diag(S["Pbar"])), K["floor"])
    return {"Y": S["Yw"], "M": S["Fw"], "DT": dtw, "xnom": S["X"], "xsc": xsc, "xbar": S["zbar"], "Pbar": S["Pbar"],
            "p": K["p"], "wsd": wsd, "sigma": K["sigma"]}


def _iterations(gn, state, consts, N, gn_max_iter) -> ca.Function:
    """Step 4: up to ``n_max`` Gauss-Newton iterations from ``Z = 0``, stopped at the first step below ``tol``."""
    s = ca.MX.sym("s", state.size)
    n_max = ca.MX.sym("n_max")
    c = ca.MX.sym("c", consts.size)
    S, K = state.split(s), consts.split(c)
    d = _window_data(S, K)
    nz, nv = S["X"].numel(), S["V"].numel()
    nx, nw = S["X"].shape[0], S["V"].shape[0]
    args = [d[n] for n in ("Y", "M", "DT", "xnom", "xsc", "xbar", "Pbar", "p", "wsd", "sigma")]
    # iteration j: (z, v, it) -> packed (z, v, step, iterations, converged); nested so that a
    # converged window evaluates no further iteration (short-circuit conditionals)
    zs = ca.MX.sym("z", nz)
    vs = ca.MX.sym("v", nv)
    ps = ca.MX.sym("P", sum(a.numel() for a in args))
    nm = ca.MX.sym("n_max")
    tol = ca.MX.sym("tol")
    shapes = [a.shape for a in args]
    parts, i = [], 0
    for r, cc in shapes:
        parts.append(ca.reshape(ps[i:i + r * cc], r, cc))
        i += r * cc
    n_pack = nz + nv + 3
    pk = ca.MX.sym("packed", n_pack)
    keep = ca.Function("mhe_gn_done", [pk, zs, vs, ps, nm, tol], [pk])
    level = None
    for j in range(gn_max_iter, 0, -1):
        Zn, Vn, st = gn(ca.reshape(zs, nx, N), ca.reshape(vs, nw, N - 1), *parts)
        finite = st < 1e300                                     # NaN compares False
        zk = ca.if_else(finite, ca.vec(Zn), zs)
        vk = ca.if_else(finite, ca.vec(Vn), vs)
        conv = ca.logic_and(finite, st < tol)
        here = ca.vertcat(zk, vk, st, j, conv)
        if level is not None:
            # a Switch between explicit functions of explicit inputs (MX if_else's short circuit
            # would re-evaluate this iteration inside each branch, from the symbolic primitives)
            done = ca.logic_or(ca.logic_or(conv, ca.logic_not(finite)), nm <= j)
            more = ca.Function(f"mhe_gn_more_{j}", [pk, zs, vs, ps, nm, tol],
                               [level(pk[:nz], pk[nz:nz + nv], ps, nm, tol)])
            here = ca.Function.if_else(f"mhe_gn_switch_{j}", keep, more)(done, here, zk, vk, ps, nm, tol)
        level = ca.Function(f"mhe_gn_from_{j}", [zs, vs, ps, nm, tol], [here])
    packed = ca.vertcat(*[ca.vec(a) for a in args])
    z0 = ca.DM.zeros(nz)
    v0 = ca.vec(S["V"])
    none = ca.Function("mhe_gn_none", [zs, vs, ps, nm, tol], [ca.vertcat(zs, vs, 0.0, 0.0, 0.0)])
    if level is None:  # (it crashed inside CasADi before: found by typing)
        raise DataError(None, "gn_max_iter", "at least one Gauss-Newton step for the compiled engine "
                        "(engine='python' runs IPOPT alone at 0)", repr(gn_max_iter))
    res = ca.Function.if_else("mhe_gn_start", level, none)(n_max > 0.5, z0, v0, packed, n_max, K["tol"])
    Z = ca.reshape(res[:nz], nx, N)
    V = ca.reshape(res[nz:nz + nv], nw, N - 1)
    return ca.Function("mhe_iterate", [s, n_max, c],
                       [Z, V, res[nz + nv], res[nz + nv + 1], res[nz + nv + 2]])


def _post(model, N, state, consts, outjac, jp_out, joseph, huber_delta, nc) -> ca.Function:
    """Step 5: the window's solution into the state; the covariance update of the filtering estimate."""
    nx, nw, ny = model.nx, model.nw, model.ny
    s = ca.MX.sym("s", state.size)
    Z = ca.MX.sym("Z", nx, N)
    V = ca.MX.sym("V", nw, N - 1)
    c = ca.MX.sym("c", consts.size)
    S, K = state.split(s), consts.split(c)
    d = _window_data(S, K)
    p, sigma = K["p"], K["sigma"]
    R = ca.diag(sigma**2)
    X = S["X"] + ca.repmat(d["xsc"], 1, N) * Z
    out = dict(S)
    out["X"], out["V"] = X, V
    xe = X[:, N - 1]
    y = S["Yw"][:, N - 1]
    f = S["Fw"][:, N - 1]
    yh, H = outjac(xe, p)
    any_f = ca.sum1(f) > 0.5
    Rk = R if huber_delta is None else R * _inflation(f * (y - yh) / sigma, huber_delta)
    Pp = S["Pend"]
    _, Pn = joseph(xe, Pp, f * (y - yh), ca.diag(f) @ H, Rk)
    out["Pend"] = ca.if_else(any_f, Pn, Pp)
    if nc:
        Hp = jp_out(xe, p)
        Pxx, Pxp = _consider_function(nx, ny, nc)(Pp, S["Pxx"], S["Pxp"], K["C"], ca.diag(f) @ H, ca.diag(f) @ Hp, Rk)
        out["Pxx"] = ca.if_else(any_f, Pxx, S["Pxx"])
        out["Pxp"] = ca.if_else(any_f, Pxp, S["Pxp"])
        P_std = out["Pxx"]
    else:
        P_std = out["Pend"]
    out["std"] = ca.sqrt(ca.fmax(ca.diag(P_std), 0.0))
    out["k"] = S["k"] + 1
    return ca.Function("mhe_post", [s, Z, V, c], [state.join(out)])


def _consider_function(nx, ny, nc) -> ca.Function:
    """:func:`pendulum_rig.gaussian.consider_update` with masked rows (zero) instead of dropped ones."""
    P = ca.SX.sym("P", nx, nx)
    Pxx = ca.SX.sym("Pxx", nx, nx)
    Pxp = ca.SX.sym("Pxp", nx, nc)
    C = ca.SX.sym("C", nc, nc)
    H = ca.SX.sym("H", ny, nx)
    Hp = ca.SX.sym("Hp", ny, nc)
    R = ca.SX.sym("R", ny, ny)
    HP = H @ P
    S = HP @ H.T + R
    K = chol_solve(chol(S), HP).T
    IKH = ca.SX.eye(nx) - K @ H
    KHp = K @ Hp
    M = IKH @ Pxp - KHp @ C
    Pn = IKH @ Pxx @ IKH.T - IKH @ Pxp @ KHp.T - KHp @ Pxp.T @ IKH.T + KHp @ C @ KHp.T + (K @ R) @ K.T
    return ca.Function("mhe_consider", [P, Pxx, Pxp, C, H, Hp, R], [0.5 * (Pn + Pn.T), M])


class CompiledStepper:
    """:class:`mhe._stepper.WindowStepper` with the frame in one compiled call (same interface).

    Parameters
    ----------
    estimator : MovingHorizonEstimator
        Its compiled frame kernels (:meth:`MovingHorizonEstimator._frame_kernels`).
    x0, P0 : ndarray (nx,), (nx, nx)
        The prior of the first frame's state.
    """

    def __init__(self, estimator, x0, P0):
        self.model, self.problem, self.options = estimator.model, estimator.problem, estimator.options
        self.kernels = kern = estimator._frame_kernels()
        m = self.model
        self.N, self.nx, self.nw, self.ny = kern.N, m.nx, m.nw, m.ny
        self.lay = lay = kern.state
        self._full, self._post = kern.full_kernel, kern.post_kernel
        # the stepper's own state (copied into the shared kernel per call: steppers may interleave)
        self.s = np.zeros(lay.size)
        x0 = np.asarray(x0, dtype=float)
        lay.view(self.s, "X")[:] = x0
        for name in ("Pbar", "Pend", "Pxx"):
            lay.view(self.s, name)[:] = P0
        lay.view(self.s, "zbar")[:] = x0
        self.c = kern.consts_for(estimator)
        self.k = 0
        w = self.options.window
        self._n_converged = float(w.gn_max_iter if w.solver == "gauss-newton" else 1)
        self._solver = w.solver
        self._names = {n: lay.blocks[n][0] for n in lay.blocks}
        self._lin = None

    @property
    def n_real(self) -> int:
        """Frames in the current window (fewer than N during start-up)."""
        return min(self.k, self.N)

    @property
    def X(self):
        """The current window's nodes (N, nx), None before the first frame."""
        return None if self.k == 0 else self.lay.view(self.s, "X").copy()

    def _n_max(self, mode: str) -> float:
        return 0.0 if mode == "predict" else (1.0 if mode == "rti" else self._n_converged)

    def _status(self, mode: str, s_out: np.ndarray):
        """The frame's status and iterations from its state; None: the window goes to IPOPT."""
        nm = self._names
        it = int(s_out[nm["iters"]][0])
        finite = bool(np.isfinite(s_out[nm["step"]][0]))
        if mode == "predict":
            return LATE_PREDICTED, it
        if self._solver == "rti" or mode == "rti":
            return ((RTI_STEP if self._solver == "rti" else LATE_RTI) if finite else _RTI_NON_FINITE), it
        if s_out[nm["conv"]][0] > 0.5:
            return GN_CONVERGED, it
        return None

    def _record(self, s, y, fin, st, it, step_s) -> StepRecord:
        """The frame's :class:`StepRecord` from its state ``s`` (the step's count is ``self.k``)."""
        nm = self._names
        gated = bool(s[nm["gated"]][0] > 0.5)
        m_k = int(np.count_nonzero(fin))
        y = np.array(y, dtype=float)
        if gated:
            y[:] = np.nan
        X = self.lay.view(s, "X")
        rec = StepRecord(x=X[-1].copy(), std=s[nm["std"]].copy(), p=None, y=y,
                         nis=float(s[nm["nis"]][0]) if m_k else float("nan"), m=m_k, gated=gated, status=st,
                         iterations=it, step_s=step_s, left=s[nm["left"]].copy() if s[nm["full"]][0] > 0.5 else None,
                         index=self.k)
        self.k += 1
        return rec

    def step(self, dt: float, y, *, mode: str = "converged") -> StepRecord:
        """As :meth:`mhe._stepper.WindowStepper.step`."""
        tic = time.perf_counter()
        full = self._full
        s_in, y_in, f_in, dt_in, n_in, c_in = full.raw_in
        np.copyto(s_in, self.s)
        np.copyto(c_in, self.c)
        y = np.asarray(y, dtype=float)
        fin = np.isfinite(y)
        np.copyto(y_in, y)
        y_in[~fin] = 0.0
        f_in[:] = fin
        dt_in[0] = dt if self.k else 0.0
        n_in[0] = self._n_max(mode)
        full()
        s_out = full.raw_out[0]
        got = self._status(mode, s_out)
        st, it = got if got is not None else self._fallback(full.raw_out[1], s_out)
        np.copyto(self.s, s_out)
        return self._record(self.s, y, fin, st, it, time.perf_counter() - tic)

    def steps(self, dts, Y, modes) -> list[StepRecord]:
        """:meth:`step` over many frames, in calls of the whole-log kernel (:meth:`FrameKernels.chunk`).

        The numbers are :meth:`step`'s; a frame whose window goes to IPOPT is redone by
        :meth:`step` from the state before it, and the chunks after it start small again (the
        frames computed after it are thrown away). Each frame's ``step_s`` is its chunk's wall
        time per frame.

        Parameters
        ----------
        dts : sequence of float (n,)
        Y : ndarray (n, ny)
        modes : sequence of str (n,)
        """
        n = len(dts)
        Y = np.asarray(Y, dtype=float).reshape(n, self.ny)
        fin = np.isfinite(Y)
        nmax = np.array([self._n_max(md) for md in modes])
        dts = np.asarray(dts, dtype=float)
        out: list[StepRecord] = []
        i, size = 0, LOG_CHUNK
        conv, ipopt_mode = self._names["conv"].start, self._solver == "gauss-newton"
        while i < n:
            cnt = min(n - i, size)
            if cnt < 2:
                out.append(self.step(dts[i], Y[i], mode=modes[i]))
                i += 1
                continue
            nb = -(-cnt // BLOCK)
            K = self.kernels.chunk(nb)
            tic = time.perf_counter()
            s_in, Yi, Fi, DTi, NMi, ci = K.raw_in
            np.copyto(s_in, self.s)
            np.copyto(ci, self.c)
            # padding: predicted frames with nothing measured, at the last interval
            Yi[:] = 0.0
            Fi[:] = 0.0
            Yi[:cnt] = np.where(fin[i:i + cnt], Y[i:i + cnt], 0.0)
            Fi[:cnt] = fin[i:i + cnt]
            dt_in, nm_in = DTi.reshape(-1), NMi.reshape(-1)
            dt_in[:cnt] = dts[i:i + cnt]
            dt_in[cnt:] = dts[i + cnt - 1]                        # > 0: a real interval (cnt >= 2)
            if self.k == 0:
                dt_in[0] = 0.0
            nm_in[:] = 0.0
            nm_in[:cnt] = nmax[i:i + cnt]
            K()
            S = K.raw_out[1]                                       # (frames, state): after each frame
            per = (time.perf_counter() - tic) / cnt
            bad: np.ndarray | list[int]
            bad = np.flatnonzero((nmax[i:i + cnt] == self._n_converged) & (S[:cnt, conv] < 0.5)) if ipopt_mode else []
            take = int(bad[0]) if len(bad) else cnt
            for r in range(take):
                st, it = self._status(modes[i + r], S[r])
                out.append(self._record(S[r], Y[i + r], fin[i + r], st, it, per))
            if take:
                np.copyto(self.s, S[take - 1])
            i += take
            if take < cnt:                                        # IPOPT for that window, then small chunks
                out.append(self.step(dts[i], Y[i], mode=modes[i]))
                i += 1
                size = 4 * BLOCK
            else:
                size = min(2 * size, LOG_CHUNK)
        return out

    def _fallback(self, s_mid: np.ndarray, s_out: np.ndarray):
        """IPOPT on the window that Gauss-Newton did not solve, from the same start (as the Python path)."""
        lay, prob, N, nx = self.lay, self.problem, self.N, self.nx
        v = {n: lay.view(s_mid, n) for n in lay.blocks}
        c = self.c
        kv = {n: self.kernels.consts.view(c, n) for n in self.kernels.consts.blocks}
        Pbar = v["Pbar"]
        xsc = np.maximum(np.sqrt(np.diag(Pbar)), kv["floor"].ravel())
        dtw = v["dtw"].ravel()
        q2 = kv["q2"].ravel()
        with np.errstate(divide="ignore"):
            wsd = np.where(dtw[:, None] > 0, np.sqrt(q2[None, :] / np.where(dtw > 0, dtw, 1.0)[:, None]), 1.0)
        Pvec = prob.pack_parameters(v["Yw"], v["Fw"], dtw, v["X"], xsc, v["zbar"].ravel(), sqrt_information(Pbar),
                                    kv["p"].ravel(), wsd)
        w_start = np.concatenate([np.zeros(nx * N), v["V"].ravel()])
        w, _, status, iters = prob._nlpsol_solve(Pvec, w_start, None)
        st = dataclasses.replace(status, fallback=True)
        if not np.all(np.isfinite(w)):
            st = non_finite(st)
            w = np.zeros_like(w)
        post = self._post
        np.copyto(post.raw_in[3], c)
        post.raw_in[0][:] = s_mid
        post.raw_in[1].reshape(-1)[:] = w[:nx * N]
        post.raw_in[2].reshape(-1)[:] = w[nx * N:nx * N + v["V"].size]
        post()
        np.copyto(s_out, post.raw_out[0])
        return st, self.options.window.gn_max_iter + iters

    def window_outputs(self) -> tuple[int, np.ndarray]:
        """As :meth:`mhe._stepper.WindowStepper.window_outputs`."""
        if self._lin is None:
            self._lin = linearization_kernel(self.model)
        return window_outputs(self._lin, self.lay.view(self.s, "X"), self.n_real, self.k)


class FrameKernels:
    """The compiled frame functions of one estimator (built once: :meth:`MovingHorizonEstimator._frame_kernels`).

    ``full``, ``frame`` and ``post`` are generated into one C file (their common code once),
    compiled and cached on disk like the model's kernels; without a C compiler they run in
    CasADi's virtual machine. :meth:`chunk` is ``frame`` ``mapaccum``-ed over blocks of
    :data:`BLOCK` frames (loops in CasADi around the compiled frame: nothing more to compile).

    Parameters
    ----------
    estimator : MovingHorizonEstimator
    """

    def __init__(self, estimator):
        m, o = estimator.model, estimator.options
        w = o.window
        self.consider = estimator._consider_index()
        fn = frame_functions(m, estimator.problem.N, huber_delta=w.huber_delta if w.loss == "huber" else None,
                             gn_max_iter=w.gn_max_iter if w.solver == "gauss-newton" else 1,
                             warm_start=o.warm_start, consider=self.consider)
        self.N, self.state, self.consts = fn.N, fn.state, fn.consts
        funs = [fn.full, fn.frame, fn.post]
        if w.compile:
            funs = compiled_together(funs)
        self.full_kernel, self.post_kernel = Kernel(funs[0]), Kernel(funs[2])
        self._frame = funs[1]
        self._block: ca.Function | None = None
        self._chunks: dict[int, Kernel] = {}

    def chunk(self, n_blocks: int) -> Kernel:
        """The whole-log kernel over ``n_blocks`` blocks of :data:`BLOCK` frames.

        ``(s, Y, F, DT, NMAX, c) -> (S_last, S)``: ``Y, F`` (ny, n) the frames' data and masks,
        ``DT, NMAX`` (1, n) their intervals and iteration caps (``n = n_blocks * BLOCK``), ``S``
        (state, n) the state after each frame. Two nested ``mapaccum`` (frames in a block, blocks
        in the call): building it costs ``BLOCK + n_blocks`` nodes, not one per frame.
        """
        if n_blocks not in self._chunks:
            if len(self._chunks) > 2:
                self._chunks.clear()                   # a few sizes: a long log's chunk and its rest
            if self._block is None:
                self._block = self._mapped(self._frame, BLOCK, "mhe_block")
            self._chunks[n_blocks] = Kernel(self._mapped(self._block, n_blocks, f"mhe_blocks_{n_blocks}"))
        return self._chunks[n_blocks]

    @staticmethod
    def _mapped(f: ca.Function, n: int, name: str) -> ca.Function:
        """``f`` (one frame, or one block) ``mapaccum``-ed ``n`` times: ``(s, Y, F, DT, NM, c) -> (S_last, S)``."""
        acc = f.mapaccum(name + "_acc", n, 1, {})
        s, c = ca.MX.sym("s", f.size1_in(0)), ca.MX.sym("c", f.size1_in(5))
        Y = ca.MX.sym("Y", f.size1_in(1), n * f.size2_in(1))
        F = ca.MX.sym("F", f.size1_in(2), n * f.size2_in(2))
        DT, NM = ca.MX.sym("DT", 1, n * f.size2_in(3)), ca.MX.sym("NM", 1, n * f.size2_in(4))
        # the constants are the same for every frame (mapaccum maps every input but the first)
        res = acc.call([s, Y, F, DT, NM, ca.repmat(c, 1, n)])
        S = res[0] if f.n_out() == 1 else res[1]
        last = res[0][:, -1]
        return ca.Function(name, [s, Y, F, DT, NM, c], [last, S])

    def consts_for(self, estimator) -> np.ndarray:
        """The calibration-dependent inputs ``c`` of the frame functions."""
        m, w = estimator.model, estimator.options.window
        c = np.zeros(self.consts.size)
        ci = self.consider
        for name, value in (("p", m.p), ("sigma", m.sigma), ("q2", m.q**2), ("floor", 1e-6 * estimator.problem.x_scale),
                            ("tol", [w.gn_tol])):
            self.consts.view(c, name)[:] = np.asarray(value, dtype=float).reshape(1, -1)
        if ci.size:
            self.consts.view(c, "C")[:] = m.p_cov[np.ix_(ci, ci)]
        return c
