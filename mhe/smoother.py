"""The full-log smoother: the MHE's window NLP over the whole trial.

:func:`smooth` solves the window NLP (:mod:`mhe.window`) with one window of
``N = T`` nodes by IPOPT with the Gauss-Newton Hessian: the accuracy
reference, not causal. Its covariance comes from a Rauch-Tung-Striebel pass
linearised at the smoothed trajectory (:func:`pendulum_rig.kalman.rts_smoother`).
"""

from __future__ import annotations

import logging
import time
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError
from pendulum_rig.gaussian import masked_update
from pendulum_rig.kalman import FilterResult, rts_smoother
from pendulum_rig.kernels import Frames, linearization_kernel
from pendulum_rig.progress import ProgressOption, check_progress, line_sink
from pendulum_rig.statespace import StateSpaceModel

from ._arrival import huber_inflation, sqrt_information
from .result import EstimateResult, residual_outliers
from .window import WindowOptions, WindowProblem, check_log

log = logging.getLogger(__name__)

__all__ = ["smooth"]


def smooth(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, *, x0: ArrayLike, P0: ArrayLike,
           initial: ArrayLike | None = None, loss: Literal["quadratic", "huber"] = "huber",
           huber_delta: float = 3.0, max_iter: int = 100, x_scale: ArrayLike | None = None,
           progress: ProgressOption = None) -> EstimateResult:
    """The full-log smoother: the window NLP over the whole trial, solved by IPOPT.

    Parameters
    ----------
    model : StateSpaceModel
    time_s, Y, x0, P0
        As :meth:`MovingHorizonEstimator.run`; the prior is on ``time_s[0]``.
    initial : array_like, shape (T, nx), optional
        Initial guess of the trajectory (e.g. an EKF run); default ``x0``
        propagated by the model.
    loss, huber_delta
        Measurement loss (see :class:`mhe.window.WindowOptions`); the robust
        one by default, as the MHE's (the same accuracy on clean logs, and a
        ghost marker cannot bend the whole smoothed trajectory).
    progress : callable(str), bool or None, default None
        A line before and after the solve, to logging (``mhe.smoother``, INFO) and to a callable;
        ``False`` is silent (:data:`pendulum_rig.progress.ProgressOption`; one solve: no bar).

    Returns
    -------
    EstimateResult
        ``x_std`` from an RTS pass linearised at the smoothed trajectory
        (with the Huber loss, each frame's ``R`` inflated by its IRLS weight).
        A failed solve is not raised: every frame's status is ``failed: ...``.
    """
    say = line_sink(check_progress(progress), log)
    m = model
    t, dt, Y, x0, P0 = check_log(m, time_s, Y, x0, P0)
    T, nx, nw = t.size, m.nx, m.nw
    if x_scale is None:
        x_scale = m.info.get("x_scale", np.ones(nx))
    tic = time.perf_counter()
    prob = WindowProblem(m, T, x_scale, options=WindowOptions(solver="ipopt", loss=loss, huber_delta=huber_delta,
                                                             max_iter=max_iter, tol=1e-8))
    build_s = time.perf_counter() - tic
    q2 = m.q**2
    wsd = np.sqrt(q2[None, :] / dt[:, None])
    mask = np.isfinite(Y)
    if initial is None:
        X0 = np.empty((T, nx))
        X0[0] = x0
        for k in range(T - 1):
            X0[k + 1] = np.asarray(m.fast_step(X0[k], np.zeros(nw), dt[k], m.p)).ravel()
    else:
        X0 = np.asarray(initial, dtype=float)
        if X0.shape != (T, nx):
            raise DataError(None, "initial", f"shape ({T}, {nx})", f"shape {X0.shape}")
        X0 = np.where(np.isfinite(X0), X0, x0)
    xsc = np.asarray(x_scale, dtype=float)
    Pv = prob.pack_parameters(np.where(mask, Y, 0.0), mask.astype(float), dt, X0, xsc, x0, sqrt_information(P0),
                              m.p, wsd)
    say(f"  smoother: {T} frames, {prob.nV} variables, solving with IPOPT")
    w, _, st, it = prob.solve(Pv, np.zeros(prob.nV))   # z = 0: start at the initial trajectory
    X, W, _ = prob.unpack_variables(w, X0, xsc, wsd)
    solve_s = time.perf_counter() - tic - build_s
    x_std, Y_hat = _rts_std(m, t, dt, X, Y, P0, huber_delta if loss == "huber" else None)
    say(f"  smoother: {st}, {it} iterations, {solve_s:.1f} s")
    # one solve for the whole log: every frame carries its status; outliers by the MHE's test,
    # on the residual at the smoothed estimate (the best-informed one there is)
    return EstimateResult(time_s=t, x=X, x_std=x_std, state_names=m.state_names, method="smoother",
                          step_s=np.full(T, np.nan), iterations=np.zeros(T, dtype=int),
                          status_names=(st,),
                          outlier=residual_outliers(Y, Y_hat, m.sigma, huber_delta),
                          info={"iterations": it, "build_s": build_s, "solve_s": solve_s, "q": m.q.tolist(),
                                "sigma": m.sigma.tolist(), "loss": loss, "huber_delta": huber_delta, "W": W})


def _rts_std(m: StateSpaceModel, t: np.ndarray, dt: np.ndarray, X: np.ndarray, Y: np.ndarray, P0: np.ndarray,
             huber_delta: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed state std: a forward covariance pass and the RTS backward pass, both linearised at ``X``.

    With ``huber_delta`` (the Huber loss) each frame's ``R`` is inflated by its IRLS weight at
    ``X``, as in the MHE. Returns the std (T, nx) and ``h(X)`` (T, ny).
    """
    T, nx = X.shape
    L = linearization_kernel(m)
    lin, lx, ldt, y_lin, A, G, H = L.evaluate, L.x, L.dt, L.y, L.A, L.G, L.H
    R = np.diag(m.sigma**2)
    frames = Frames(Y)
    eye = np.eye(nx)
    q2 = m.q**2
    Pf = np.empty((T, nx, nx))
    Y_hat = np.empty((T, m.ny))
    P = P0
    for k in range(T):
        lx[:] = X[k]
        ldt[0] = dt[k] if k < T - 1 else 0.0
        lin()                                       # h, H at X[k]; A, G over the next interval
        Y_hat[k] = y_lin
        idx = frames.index(k)
        if idx is not None:
            Rk = R if huber_delta is None else R * huber_inflation(Y[k] - Y_hat[k], m.sigma, huber_delta)
            _, P, _, _, _ = masked_update(X[k], P, Y[k], y_lin, H, Rk, idx, eye)
        Pf[k] = P
        if k < T - 1:
            P = A @ P @ A.T + (G * (q2 / dt[k])) @ G.T
    smoothed = rts_smoother(m, FilterResult(time_s=t, x=X, P=Pf, x_pred=X, P_pred=Pf, nis=np.full(T, np.nan),
                                            loglik=float("nan"), method="smoother", state_names=m.state_names,
                                            step_s=np.zeros(T)))
    return np.sqrt(np.maximum(np.einsum("kii->ki", smoothed.P), 0.0)), Y_hat
