"""One frame of the moving-horizon estimator: :class:`WindowStepper`.

The MHE's per-frame work (:mod:`mhe.horizon`'s module docstring says what
each part is), as a state machine fed one frame at a time, so that the
offline run over a log (:meth:`mhe.horizon.MovingHorizonEstimator.run`) and
the online estimator (:class:`mhe.online.OnlineEstimator`) are the same code:

1. the window slides (when it was full): the arrival cost is updated with
   the outgoing frame (an EKF step at the window's estimate of it), whose
   best-informed model output ``h`` is handed back for the outlier test;
2. the prediction from the previous frame over the interval just measured
   (the warm start's new last node, and the covariance's prediction);
3. the new frame's innovation against that prediction (``nis``); a gross
   outlier is blanked before any window sees it;
4. the window NLP is solved (converged, one real-time iteration, or not at all
   when the caller is late: ``mode``);
5. the covariance update of the filtering estimate along the MHE's estimates.

Everything that needs the interval to the *next* frame happens at the start
of the next step, when that interval is known (a live stream does not know
when its next frame comes). The model output ``h`` and its Jacobian do not
depend on the interval, so the numbers are those of an offline loop that
looks one frame ahead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

from pendulum_rig.gaussian import (
    consider_predict,
    consider_update,
    masked_nis,
    masked_update,
)
from pendulum_rig.kernels import Kernel, linearization_kernel
from pendulum_rig.status import Outcome, Status

from ._arrival import ArrivalCost, sqrt_information
from ._monitor import gross

__all__ = ["LATE_PREDICTED", "LATE_RTI", "MODES", "Mode", "StepRecord", "WindowStepper", "window_outputs"]

#: How a frame's window is solved: to convergence (the options' solver), by one Gauss-Newton step
#: (the real-time iteration), or not at all (the estimate is the prediction; the frame's data stay in
#: the window for the next solve).
Mode = Literal["converged", "rti", "predict"]
MODES = ("converged", "rti", "predict")
#: A late frame's status: one Gauss-Newton step instead of the converged solve (the online policy).
LATE_RTI = Status(Outcome.SUCCESS, solver="late", detail="rti step", fallback=True)
#: A frame skipped by a caller that was too late even for one step: its estimate is the prediction.
LATE_PREDICTED = Status(Outcome.ACCEPTABLE, solver="late", detail="predicted, not solved", fallback=True)


class Stepper(Protocol):
    """One log's MHE, frame by frame: what the frame loop (:mod:`mhe._loop`) calls.

    :class:`WindowStepper` (Python, every solver) and
    :class:`mhe._frame.CompiledStepper` (the frame as one compiled call)
    implement it; :meth:`mhe.horizon.MovingHorizonEstimator.stepper` returns one
    of them, checked against this protocol by the type checker. The compiled one
    also takes a log's frames in chunks (``steps``).
    """

    N: int

    @property
    def n_real(self) -> int:
        """Frames in the current window (fewer than N during start-up)."""
        ...

    @property
    def X(self) -> Any:
        """The current window's nodes ``(N, nx)``, None before the first frame."""
        ...

    def step(self, dt: float, y: Any, *, mode: Mode = "converged") -> StepRecord:
        """One frame: ``dt`` s after the last one, its measurement ``y`` (NaN: not measured)."""
        ...

    def window_outputs(self) -> tuple[int, np.ndarray]:
        """``(first, Y_hat)``: the measurement function at the window's estimate of its frames."""
        ...


def non_finite(status: Status) -> Status:
    """``status`` of a window whose solution was not finite: failed, ``(non-finite)`` appended."""
    return Status(Outcome.INVALID_NUMBER, solver=status.solver, detail=f"{status.detail} (non-finite)",
                  fallback=status.fallback)


def _index(fin: np.ndarray):
    """A frame's measured channels: ``True`` (all), ``None`` (none) or an index array."""
    c = int(np.count_nonzero(fin))
    if c == fin.size:
        return True
    if c == 0:
        return None
    return np.flatnonzero(fin)


@dataclass
class StepRecord:
    """What one step returns: the frame's estimate and what the outlier test needs later.

    Attributes
    ----------
    x, std : ndarray (nx,)
        The filtering estimate of the frame and its std.
    p : ndarray (n_est,) or None
        The re-estimated parameters.
    y : ndarray (ny,)
        The frame's measurement as used (a gross outlier blanked).
    nis : float
        Its normalised innovation squared (NaN: nothing measured).
    m : int
        Channels measured (before the gross-outlier test).
    gated : bool
        Blanked as a gross outlier.
    status : Status
    iterations : int
    step_s : float
        Wall time of the step.
    left : ndarray (ny,) or None
        ``h`` at the window's estimate of the frame that left the window in
        this step (frame ``index - N``), when one did.
    index : int
        The step's count (0 for the first).
    """

    x: np.ndarray
    std: np.ndarray
    p: np.ndarray | None
    y: np.ndarray
    nis: float
    m: int
    gated: bool
    status: Status
    iterations: int
    step_s: float
    left: np.ndarray | None
    index: int


class WindowStepper:
    """The MHE of one log, one frame per :meth:`step` (its window NLP is the estimator's, built once).

    Parameters
    ----------
    estimator : MovingHorizonEstimator
        The model, the window problem and the options.
    x0, P0 : ndarray (nx,), (nx, nx)
        The prior of the first frame's state.
    """

    def __init__(self, estimator, x0, P0):
        m, prob, o, w = estimator.model, estimator.problem, estimator.options, estimator.options.window
        self.model, self.problem, self.options = m, prob, o
        self._R_of = estimator._R
        N, nx, nw, ny = prob.N, m.nx, m.nw, m.ny
        self.N, self.nx, self.nw, self.ny = N, nx, nw, ny
        self.est = est = prob.est_index
        self.ne = est.size
        self.R = np.diag(m.sigma**2)
        self.q2 = m.q**2
        self.eye = np.eye(nx)
        self.sc_floor = 1e-6 * prob.x_scale          # keeps the scaling finite if a covariance collapses
        self.v = estimator._views()
        self.wbuf, _ = prob.buffers()
        self.nz, self.nv = nx * N, nw * (N - 1)
        self.lin = lin = linearization_kernel(m)
        self.jac_p = Kernel(m.parameter_jacobians) if self.ne else None
        self.consider = estimator._consider(self.jac_p)
        self.nc = 0 if self.consider is None else self.consider.index.size
        if self.nc:
            self.Pxx, self.Pxp = P0.copy(), np.zeros((nx, self.nc))
            self.Fp_prev = None
        # arrival prior of the window's first frame, over (x, re-estimated parameters)
        self.arrival = ArrivalCost(m, lin, est, self.jac_p, x0, P0, w.prior_std, o.parameter_drift,
                                   w.huber_delta if w.loss == "huber" else None)
        self.P0 = P0
        self.p_hat = m.p.copy()
        self.Xg = np.tile(x0, (N, 1))                 # the warm start (the nominal trajectory)
        self.wbuf[:] = 0.0
        self.lam = None
        self.P_end = P0
        self.x_new = np.asarray(x0, dtype=float)
        self.X: Any = None                            # the window's estimate, (N, nx) once stepped
        # the window's data: the last N frames (oldest first) and the N - 1 intervals between them
        self.Yw = np.zeros((N, ny))
        self.Fw = np.zeros((N, ny), dtype=bool)
        self.dtw = np.zeros(N - 1)
        self.k = 0                                    # frames stepped
        self.dt_last = 0.0

    @property
    def n_real(self) -> int:
        """Frames in the current window (fewer than N during start-up)."""
        return min(self.k, self.N)

    def step(self, dt: float, y, *, mode: Mode = "converged") -> StepRecord:
        """Estimate the next frame.

        Parameters
        ----------
        dt : float
            Interval from the previous frame, s (> 0; ignored for the first frame).
        y : ndarray (ny,)
            The frame's measurement (model output units), NaN = missing.
        mode : {"converged", "rti", "predict"}, keyword-only
            How the window is solved (:data:`MODES`).
        """
        tic = time.perf_counter()
        k = self.k
        if k == 0:
            P_pred, left = self.P0, None
        else:
            P_pred, left = self._slide(dt)
        y, idx, nis, m_k, gated = self._innovation(y, P_pred)
        self._window_data(k)
        st, it = self._solve(mode, self._scaling())
        X, p_out = self._window_estimate()
        self._covariance(X[-1], y, idx, P_pred)
        std = np.sqrt(np.maximum(np.diag(self.Pxx if self.nc else self.P_end), 0.0))
        self.k = k + 1
        return StepRecord(x=X[-1].copy(), std=std, p=p_out, y=y, nis=nis, m=m_k, gated=gated, status=st,
                          iterations=it, step_s=time.perf_counter() - tic, left=left, index=k)

    def _slide(self, dt: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Slide the window by one frame: arrival cost, prediction, warm start; ``(P_pred, left)``."""
        N, nw, nz, nv = self.N, self.nw, self.nz, self.nv
        lin, wbuf, q2, X = self.lin, self.wbuf, self.q2, self.X
        left = None
        if self.k >= N:
            # the window slides: the arrival cost of the frame leaving it
            left = np.empty(self.ny)
            self.arrival.update(self.Yw[0], _index(self.Fw[0]), X[0], self.p_hat, self.dtw[0],
                                q2 / self.dtw[0], left)
        # the prediction from the previous frame, linearised at its estimate
        lin.x[:] = X[-1]
        lin.dt[0] = dt
        lin.evaluate()
        self.x_new = lin.x_next.copy()
        A_prev, G_prev = lin.A.copy(), lin.G.copy()
        Qd = q2 / dt
        if self.nc:
            self._consider_jacobian(X[-1], dt)
            Fp_prev = self.consider.F_p[:, self.consider.index].copy()
            self.Pxx, self.Pxp = consider_predict(A_prev, Fp_prev, G_prev, Qd, self.Pxx, self.Pxp,
                                                  self.consider.C)
        # warm start: the previous solution shifted by one frame (same intervals, so the scaled
        # disturbances shift unchanged); the new last node is the prediction
        if self.options.warm_start:
            self.Xg[:-1] = X[1:]
            self.Xg[-1] = self.x_new
            V = wbuf[nz:nz + nv].reshape(N - 1, nw)
            V[:-1] = V[1:].copy()
            V[-1] = 0.0
        else:  # cold start: every node at the prediction, no disturbance
            self.Xg[:] = self.x_new
            wbuf[nz:] = 0.0
        P_pred = A_prev @ self.P_end @ A_prev.T + (G_prev * Qd) @ G_prev.T
        self.Yw[:-1] = self.Yw[1:]
        self.Fw[:-1] = self.Fw[1:]
        self.dtw[:-1] = self.dtw[1:]
        self.dtw[-1] = dt
        self.dt_last = dt
        return P_pred, left

    def _consider_jacobian(self, x: np.ndarray, dt: float) -> None:
        """Evaluate the parameter Jacobians (``consider.F_p``, ``consider.H_p``) at ``x``, ``dt``, no disturbance."""
        jac = self.consider.kernel
        jx, jw, jdt, jp = jac.raw_in
        jx[:] = x
        jw[:] = 0.0
        jdt[0] = dt
        jp[:] = self.p_hat
        jac()

    def _innovation(self, y, P_pred: np.ndarray) -> tuple[np.ndarray, Any, float, int, bool]:
        """Take the new frame into the window: ``(y, idx, nis, m, gated)``, a gross outlier blanked."""
        # the frame's innovation against the prediction from the frames before it; a gross outlier
        # is blanked before any window sees it
        y = np.array(y, dtype=float)
        fin = np.isfinite(y)
        idx = _index(fin)
        nis, m_k, gated = float("nan"), int(np.count_nonzero(fin)), False
        if idx is not None:
            lin = self.lin
            lin.x[:] = self.x_new
            lin.dt[0] = self.dt_last
            lin.evaluate()
            nis = masked_nis(P_pred, y, lin.y, lin.H, self.R, idx)
            if gross(nis, m_k):
                gated = True
                y[:] = np.nan
                fin[:] = False
                idx = None
        self.Yw[-1] = y
        self.Fw[-1] = fin
        return y, idx, nis, m_k, gated

    def _window_data(self, k: int) -> None:
        """Fill the window NLP's data (measurements, mask, intervals, disturbance std) for step ``k``."""
        # in start-up the first nodes are copies of frame 0 (dt = 0, masked)
        N, v = self.N, self.v
        pad = N - min(k + 1, N)
        Yv, Mv, DTv, wsdv = v.Y, v.M, v.DT, v.wsd
        Yv[:pad] = 0.0
        Mv[:pad] = 0.0
        DTv[:pad] = 0.0
        wsdv[:pad] = 1.0
        Fr = self.Fw[pad:]
        np.copyto(Yv[pad:], self.Yw[pad:])
        Yv[pad:][~Fr] = 0.0                            # missing channels: masked, any finite value
        Mv[pad:] = Fr
        DTv[pad:] = self.dtw[pad:]
        wsdv[pad:] = np.sqrt(self.q2[None, :] / self.dtw[pad:, None])

    def _scaling(self) -> np.ndarray | None:
        """Set the arrival prior and the variables' scaling; the multipliers rescaled to it (or None)."""
        N, nx, nz, nv, v, wbuf = self.N, self.nx, self.nz, self.nv, self.v, self.wbuf
        zbar, Pbar = self.arrival.z, self.arrival.P
        v.xbar[:] = zbar[:nx]
        v.ST[:] = sqrt_information(Pbar).T
        # the variables are corrections to the warm start in units of the arrival std
        sd = np.sqrt(np.diag(Pbar))
        lam = self.lam
        if lam is not None:
            lam = lam * np.tile(np.maximum(sd[:nx], self.sc_floor) / v.xsc, N - 1)
        v.xnom[:] = self.Xg
        v.xsc[:] = np.maximum(sd[:nx], self.sc_floor)
        wbuf[:nz] = 0.0
        if self.ne:
            v.psc[:] = np.maximum(sd[nx:], 1e-12 * np.abs(zbar[nx:]) + 1e-300)
            v.p[self.est] = zbar[nx:]
            wbuf[nz + nv:] = 0.0
        return lam

    def _solve(self, mode: Mode, lam: np.ndarray | None) -> tuple[Status, int]:
        """Solve the window as ``mode`` says (the solution in ``wbuf``, the multipliers kept); ``(status, it)``."""
        o, nx, wbuf = self.options, self.nx, self.wbuf
        if mode == "predict":
            st, it = LATE_PREDICTED, 0
        else:
            prob = self.problem
            one = mode == "rti" and o.window.solver == "gauss-newton"
            lam0 = lam if o.warm_start else None
            lam_new, st, it = prob.solve_in_place(lam0, max_iter=1) if one else prob.solve_in_place(lam0)
            if one and st.success:
                st = LATE_RTI
            if o.warm_start and lam_new is not None:
                lam = np.concatenate([lam_new[nx:], np.zeros(nx)])
        if not np.all(np.isfinite(wbuf)):
            st = non_finite(st)
            wbuf[:] = 0.0                              # keep the warm start
            lam = None
        self.lam = lam
        return st, it

    def _window_estimate(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The window's estimate from the solution: ``(X, p)``, the parameters re-estimated (or None)."""
        N, nx, nz, nv, v, wbuf = self.N, self.nx, self.nz, self.nv, self.v, self.wbuf
        X = v.xnom + v.xsc * wbuf[:nz].reshape(N, nx)
        self.X = X
        p_out = None
        if self.ne:
            self.p_hat[self.est] = self.arrival.z[nx:] + v.psc * wbuf[nz + nv:]
            p_out = self.p_hat[self.est].copy()
            self.lin.p[:] = self.p_hat                 # linearise at the estimated parameters
        return X, p_out

    def _covariance(self, x: np.ndarray, y: np.ndarray, idx, P_pred: np.ndarray) -> None:
        """Update the filtering covariance (``P_end``; the consider one) at the frame's estimate ``x``."""
        # along the MHE's estimates (P_pred: the prediction from the previous frame's)
        lin = self.lin
        lin.x[:] = x
        lin.dt[0] = self.dt_last
        lin.evaluate()
        if idx is None:
            self.P_end = P_pred
            return
        Rk = self._R_of(self.R, y, lin.y)
        if self.nc:
            self._consider_jacobian(x, self.dt_last)
            self.Pxx, self.Pxp = consider_update(P_pred, self.Pxx, self.Pxp, self.consider.C, lin.H,
                                                 self.consider.H_p[:, self.consider.index], Rk, idx)
        _, self.P_end, _, _, _ = masked_update(x, P_pred, y, lin.y, lin.H, Rk, idx, self.eye)

    def window_outputs(self) -> tuple[int, np.ndarray]:
        """``h`` at the current window's estimate of the frames still in it.

        Returns ``(first, Y_hat)``: the step index of the window's first real
        frame and ``Y_hat`` (n_real, ny). Outliers are judged on each frame's
        best-informed residual: as it left the window (``StepRecord.left``),
        and for the frames still in the last window, at its estimate.
        """
        return window_outputs(self.lin, self.X, self.n_real, self.k)


def window_outputs(lin, X: np.ndarray, n_real: int, k: int) -> tuple[int, np.ndarray]:
    """``(first, Y_hat)`` of a window's last ``n_real`` nodes ``X[-n_real:]`` after ``k`` steps
    (:meth:`WindowStepper.window_outputs`; ``lin`` a model's linearisation kernel)."""
    out = np.empty((n_real, lin.y.size))
    for j, x in enumerate(X[X.shape[0] - n_real:]):
        lin.x[:] = x
        lin.evaluate()
        out[j] = lin.y
    return k - n_real, out
