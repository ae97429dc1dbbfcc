"""Moving-horizon estimation on a :class:`~pendulum_rig.statespace.StateSpaceModel`.

MHE (:class:`MovingHorizonEstimator`, verb :func:`mhe`). At each frame ``k``
the window NLP (:mod:`mhe.window`) is solved over the last ``N`` samples
``k-N+1 .. k`` and the estimate of frame ``k`` is the window's last node (the
filtering estimate). Start-up: while fewer than ``N`` frames exist, the
window's first nodes are copies of frame 0 joined by intervals of zero length
(an RK4 step over ``dt = 0`` is the identity) with their measurements masked,
so the same NLP serves from frame 0 on and no frame is thrown away.

Arrival cost (:class:`mhe._arrival.ArrivalCost`). The prior on the window's
first node, ``1/2 |S (x_0 - xbar)|^2`` with ``S^T S = P^-1``, is updated every
time the window slides, by an EKF step linearised at the MHE's own solution
(the outgoing frame's measurement, then the prediction through ``F``). On a
linear model with Gaussian noise this arrival cost is exactly the Kalman
filter's prediction: the MHE then equals the Kalman filter at the window's
end (tested).

Uncertainty. ``theta_std`` is the square root of an EKF-style covariance run
along the MHE's own estimates, one prediction and one (masked) update per
frame: through a gap it grows by ``G Q G^T`` per frame, with no measurement to
shrink it. When the model carries the calibration's covariance
(:attr:`StateSpaceModel.p_cov`: the identified parameters and geometry), that
run is the "consider" covariance (:func:`pendulum_rig.gaussian.consider_update`): the
error covariance of the estimator as it is (its gain ignores the calibration's
uncertainty) when the parameters and the geometry are uncertain by ``p_cov``.
A damping error makes the amplitude drift, a pivot error shifts the angle:
on rigs calibrated from short or noisy trials these, not the marker noise,
limit theta, and a std without them covers the truth on far fewer than 95 %
of the frames.

Warm start: the previous window's nodes, disturbances and multipliers are
shifted by one frame, and the new last node is the model's prediction.

The full-log smoother (:func:`mhe.smoother.smooth`) is the same NLP over the
whole trial; :class:`~mhe.result.EstimateResult` is what both return.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pendulum_rig import DataError
from pendulum_rig.gaussian import as_matrix, consider_predict, consider_update, masked_nis, masked_update
from pendulum_rig.kernels import Frames, Kernel, Linearization, linearization_kernel
from pendulum_rig.progress import Progress
from pendulum_rig.statespace import StateSpaceModel
from pendulum_rig.status import Outcome, Status

from ._arrival import ArrivalCost, huber_inflation, sqrt_information
from ._monitor import InnovationMonitor, gross, noise_ratio
from .result import EstimateResult, residual_outliers
from .window import WindowOptions, WindowProblem, check_log

__all__ = ["MHEOptions", "MovingHorizonEstimator", "mhe", "DEFAULT_HORIZON", "MAX_HORIZON"]

#: Default window (samples). At 100 Hz, 20 samples are 0.2 s: two periods of
#: the slider's resonance (9.8 Hz on the paper's rig), so the window sees the
#: slider dynamics that carry the information about theta, while the arrival
#: cost carries the longer history; longer windows cost time per step and buy
#: little accuracy (see scripts/bench_mhe.py).
DEFAULT_HORIZON = 20

#: The longest window (samples). The window NLP's size, its build and compile time grow with the
#: horizon (about 0.1 s and a few MB per 20 samples for the Gauss-Newton kernel), while the
#: accuracy stops improving beyond a few slider periods (scripts/bench_mhe.py): 400 samples are
#: 4 s at 100 Hz, 20 times the default. A horizon longer than the log is cut to the log's length
#: (:func:`mhe.estimate.estimate`).
MAX_HORIZON = 400



@dataclass(frozen=True)
class MHEOptions:
    """Options of the moving-horizon estimator.

    Attributes
    ----------
    horizon : int, default :data:`DEFAULT_HORIZON`
        Samples per window ``N``.
    window : WindowOptions, default WindowOptions()
        The window NLP and its solver (:class:`mhe.window.WindowOptions`):
        ``solver``, ``loss`` (the robust ``huber`` by default: it costs no
        accuracy on clean logs and keeps ghost markers and swaps out of the
        estimate, ``scripts/bench_loss.py``), ``huber_delta`` (also the outlier
        test, :func:`~mhe.result.outlier_threshold`, for either loss), the
        iteration limits and tolerances, and the parameters re-estimated with
        the states (``estimate``, ``prior_std``: the arrival cost is then over
        ``(x_0, parameters)`` and its update the EKF step of the augmented
        state, so the information about a parameter accumulates from window to
        window, and a parameter the data cannot see stays at the calibration).
    warm_start : bool, default True
        Shift the previous solution (primal and dual); False starts every
        window cold, all its nodes at the model's prediction of the previous
        estimate and no disturbance.
    parameter_drift : tuple of float
        Random-walk std per sqrt(s) of each parameter re-estimated (``window.estimate``)
        in the arrival cost's update (default 0: constant parameters).
    """

    horizon: int = DEFAULT_HORIZON
    window: WindowOptions = WindowOptions()
    warm_start: bool = True
    parameter_drift: tuple = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, (int, np.integer)) and not isinstance(self.horizon, bool)
                and 2 <= self.horizon <= MAX_HORIZON):
            raise DataError(None, "horizon", f"an integer number of samples from 2 to {MAX_HORIZON} (MAX_HORIZON)",
                            repr(self.horizon))
        if not isinstance(self.window, WindowOptions):
            raise DataError(None, "window", "a WindowOptions", type(self.window).__name__)
        n_est = len(self.window.estimate)
        drift = tuple(float(v) for v in self.parameter_drift) or (0.0,) * n_est
        if len(drift) != n_est or any(not (v >= 0) for v in drift):
            raise DataError(None, "parameter_drift", f"{n_est} non-negative values "
                            "(one per re-estimated parameter)", repr(self.parameter_drift))
        object.__setattr__(self, "parameter_drift", drift)


def non_finite(status: Status) -> Status:
    """``status`` of a window whose solution was not finite: failed, ``(non-finite)`` appended."""
    return Status(Outcome.INVALID_NUMBER, solver=status.solver, detail=f"{status.detail} (non-finite)",
                  fallback=status.fallback)


# --- MHE --------------------------------------------------------------------------------
@dataclass
class _Views:
    """Views into the window NLP's parameter vector, filled in place frame by frame."""

    Y: np.ndarray
    M: np.ndarray
    DT: np.ndarray
    xnom: np.ndarray
    xsc: np.ndarray
    psc: np.ndarray
    p: np.ndarray
    xbar: np.ndarray
    ST: np.ndarray                                    # column-major storage of S: this view is S^T
    wsd: np.ndarray


@dataclass
class _Consider:
    """What the "consider" covariance needs: the parameter Jacobians' kernel, the considered entries."""

    kernel: Kernel
    index: np.ndarray                                 # entries of p considered (not re-estimated)
    C: np.ndarray                                     # their covariance
    F_p: np.ndarray                                   # (nx, np) view of dF/dp
    H_p: np.ndarray                                   # (ny, np) view of dh/dp


@dataclass
class _Outputs:
    """The per-frame outputs of a run."""

    x: np.ndarray
    std: np.ndarray
    p: np.ndarray | None
    step_s: np.ndarray
    iterations: np.ndarray
    frame_status: np.ndarray
    Y_hat: np.ndarray                                 # h at each frame's best-informed estimate
    nis: np.ndarray
    gated: np.ndarray
    codes: dict = field(default_factory=dict)         # Status -> its code in frame_status

    @classmethod
    def empty(cls, T: int, nx: int, ny: int, ne: int) -> "_Outputs":
        return cls(x=np.full((T, nx), np.nan), std=np.full((T, nx), np.nan),
                   p=np.full((T, ne), np.nan) if ne else None, step_s=np.full(T, np.nan),
                   iterations=np.zeros(T, dtype=int), frame_status=np.zeros(T, dtype=np.int16),
                   Y_hat=np.full((T, ny), np.nan), nis=np.full(T, np.nan), gated=np.zeros(T, dtype=bool))


class MovingHorizonEstimator:
    """The MHE of one model, its window NLP built once (call :meth:`run` on any number of logs).

    Parameters
    ----------
    model : StateSpaceModel
    options : MHEOptions, keyword-only
    x_scale : array_like, shape (nx,), optional, keyword-only
        Reference state scale (each window is scaled by the arrival cost's
        std, floored at 1e-6 of this); default ``model.info["x_scale"]`` or ones.
    """

    def __init__(self, model: StateSpaceModel, *, options: MHEOptions = MHEOptions(), x_scale=None):
        self.model = model
        self.options = options
        if x_scale is None:
            x_scale = model.info.get("x_scale", np.ones(model.nx))
        self.problem = WindowProblem(model, options.horizon, x_scale, options=options.window)

    def run(self, time_s, Y, *, x0, P0, progress: Callable[[str], None] | None = None,
            method: str = "mhe", monitor: InnovationMonitor | None = None) -> EstimateResult:
        """Estimate the states at every frame of a log.

        Parameters
        ----------
        time_s : array_like, shape (T,)
            Frame times, s, strictly increasing (irregular spacing allowed).
        Y : array_like, shape (T, ny)
            Measurements (model output units); NaN = missing, per channel.
        x0 : array_like, shape (nx,)
            Prior mean of the state at ``time_s[0]``.
        P0 : array_like, shape (nx, nx)
            Its covariance.
        progress : callable, optional
            Called with a progress line (share done, time left) at most every
            5 s, and with the last frame (:class:`pendulum_rig.progress.Progress`).
        method : str, default "mhe"
            The method named in the result and the progress lines.
        monitor : InnovationMonitor, optional
            Watches each frame's innovation for a sustained mismatch with the
            model (:mod:`mhe._monitor`); default one that raises
            :class:`~mhe._monitor.MismatchError` at the first.

        Returns
        -------
        EstimateResult
            With ``nis`` (each frame's innovation against the prediction
            from the frames before it) and ``mismatch``. Gross outliers
            (:data:`~pendulum_rig.gaussian.GROSS_Z`) are treated as missing and flagged
            in ``outlier``.
        """
        m = self.model
        t, dt_all, Y, x0, P0 = check_log(m, time_s, Y, x0, P0)
        Y = np.array(Y, dtype=float)                  # gross outliers are blanked in this copy
        m_all = np.isfinite(Y).sum(axis=1).astype(np.int8)   # measured channels per frame, before that
        if monitor is None:
            monitor = InnovationMonitor(t)
        elif monitor.z.shape != (t.size,):
            raise DataError(None, "monitor", f"an InnovationMonitor of this log's {t.size} frames",
                            f"one of {monitor.z.size} frames")
        out = _Outputs.empty(t.size, m.nx, m.ny, self.problem.est_index.size)
        lin = linearization_kernel(m)
        # indented, as before: a sub-line of the command's own "mhe on ..." and summary lines
        report = Progress(progress, f"  {method}") if progress is not None else None
        X, n_real = self._frames(t, dt_all, Y, x0, P0, lin, out, monitor, report)
        monitor.finish()
        self._final_window_residuals(lin, X, n_real, out.Y_hat)
        return self._result(t, Y, out, monitor, m_all, method)

    # --- the steps of a run ---------------------------------------------------------------
    def _views(self) -> _Views:
        """The NLP's parameter vector cleared, ``p`` at the model's, and views of its blocks."""
        m, prob = self.model, self.problem
        N, nx, nw, ny = prob.N, m.nx, m.nw, m.ny
        na = nx + prob.est_index.size
        sl = prob.parameter_slices()
        _, Pbuf = prob.buffers()
        Pbuf[:] = 0.0
        Pbuf[sl["p"]] = m.p
        return _Views(Y=Pbuf[sl["Y"]].reshape(N, ny), M=Pbuf[sl["M"]].reshape(N, ny), DT=Pbuf[sl["DT"]],
                      xnom=Pbuf[sl["xnom"]].reshape(N, nx), xsc=Pbuf[sl["xsc"]], psc=Pbuf[sl["psc"]],
                      p=Pbuf[sl["p"]], xbar=Pbuf[sl["xbar"]], ST=Pbuf[sl["S"]].reshape(na, na),
                      wsd=Pbuf[sl["wsd"]].reshape(N - 1, nw))

    def _consider(self, jac_p: Kernel | None) -> _Consider | None:
        """theta_std counts the calibration's uncertainty (model.p_cov) without changing the estimate:
        the "consider" covariance of the estimator's error (parameters re-estimated are not considered)."""
        m = self.model
        ci = np.setdiff1d(m.consider_index(), self.problem.est_index)
        if not ci.size:
            return None
        kernel = jac_p if jac_p is not None else Kernel(m.parameter_jacobians)
        return _Consider(kernel=kernel, index=ci, C=m.p_cov[np.ix_(ci, ci)],
                         F_p=as_matrix(kernel.raw_out[0], m.nx, m.np), H_p=as_matrix(kernel.raw_out[1], m.ny, m.np))

    def _frames(self, t, dt_all, Y, x0, P0, lin: Linearization, out: _Outputs, monitor: InnovationMonitor,
                report: Progress | None) -> tuple[np.ndarray, int]:
        """The per-frame loop: predict, monitor, solve the window, covariance, slide.

        Returns the last window's nodes and how many of them are real frames.
        """
        m, prob, o, w = self.model, self.problem, self.options, self.options.window
        T, N, nx, nw, ny = t.size, prob.N, m.nx, m.nw, m.ny
        est = prob.est_index
        ne = est.size
        R = np.diag(m.sigma**2)
        q2 = m.q**2
        eye = np.eye(nx)
        sc_floor = 1e-6 * prob.x_scale                # keeps the scaling finite if a covariance collapses
        fin = np.isfinite(Y)
        frames = Frames(Y)
        dt_ext = np.append(dt_all, dt_all[-1])        # the last frame's "next interval", for its covariance

        # per-interval process-noise density and the window's disturbance scale, computed per frame
        # (two (T, nw) arrays would grow with the log: memory flat in its length)
        def Qd(i):
            return q2 / dt_all[i]

        # the NLP's parameter and variable vectors, filled in place
        v = self._views()
        Yv, Mv, DTv, Xnomv, xscv, pscv, pv, xbv, STv, wsdv = (v.Y, v.M, v.DT, v.xnom, v.xsc, v.psc, v.p, v.xbar,
                                                              v.ST, v.wsd)
        wbuf, _ = prob.buffers()
        nz, nv = nx * N, nw * (N - 1)
        lin_eval, lx, ldt, lp, l_xn, l_y = lin.evaluate, lin.x, lin.dt, lin.p, lin.x_next, lin.y
        A_v, G_v, H_v = lin.A, lin.G, lin.H
        jac_p = Kernel(m.parameter_jacobians) if ne else None
        consider = self._consider(jac_p)
        nc = 0 if consider is None else consider.index.size
        if nc:
            jac_c, ci, Cc, Fp_all, Hp_all = consider.kernel, consider.index, consider.C, consider.F_p, consider.H_p
            jc_x, jc_w, jc_dt, jc_p = jac_c.raw_in
            Pxx, Pxp = P0.copy(), np.zeros((nx, nc))
            Fp_prev = None
        # arrival prior of the window's first frame, over (x, re-estimated parameters)
        arrival = ArrivalCost(m, lin, est, jac_p, x0, P0, w.prior_std, o.parameter_drift,
                              w.huber_delta if w.loss == "huber" else None)
        zbar, Pbar = arrival.z, arrival.P
        p_hat = m.p.copy()
        Xg = np.tile(x0, (N, 1))                      # the warm start (the nominal trajectory)
        wbuf[:] = 0.0
        lam = None
        out_x, out_std, out_p, step_s, iters = out.x, out.std, out.p, out.step_s, out.iterations
        frame_status, Y_hat, nis_out, gated, codes = out.frame_status, out.Y_hat, out.nis, out.gated, out.codes
        P_end = P0
        A_prev = G_prev = None
        x_new = x0
        st_last, c_last = None, 0
        clock = time.perf_counter
        for k in range(T):
            tic = clock()
            # the prediction of frame k from the frames before it (the filtering covariance along
            # the MHE's estimates): its innovation feeds the monitor, and a gross outlier is blanked
            # before any window sees it
            P_pred = P0 if k == 0 else A_prev @ P_end @ A_prev.T + (G_prev * Qd(k - 1)) @ G_prev.T
            idx = frames.index(k)
            if idx is not None:
                lx[:] = x_new
                ldt[0] = dt_ext[k]
                lin_eval()
                nis_k = masked_nis(P_pred, Y[k], l_y, H_v, R, idx)
                m_k = ny if idx is True else idx.size
                nis_out[k] = nis_k
                if gross(nis_k, m_k):
                    gated[k] = True
                    Y[k] = np.nan
                    fin[k] = False
                    frames.fin[k] = False
                    frames.count[k] = 0
                    idx = None
                monitor.push(k, nis_k, m_k)
            n_real = min(k + 1, N)
            pad = N - n_real
            first = k - n_real + 1
            # window data; in start-up the first nodes are copies of frame 0 (dt = 0, masked)
            Yv[:pad] = 0.0
            Mv[:pad] = 0.0
            DTv[:pad] = 0.0
            wsdv[:pad] = 1.0
            np.copyto(Yv[pad:], Y[first:k + 1])
            Yv[pad:][~fin[first:k + 1]] = 0.0            # missing channels: masked, any finite value
            Mv[pad:] = fin[first:k + 1]
            DTv[pad:] = dt_all[first:k]
            wsdv[pad:] = np.sqrt(q2[None, :] / dt_all[first:k, None])
            xbv[:] = zbar[:nx]
            STv[:] = sqrt_information(Pbar).T
            # the variables are corrections to the warm start in units of the arrival std
            sd = np.sqrt(np.diag(Pbar))
            if lam is not None:
                lam = lam * np.tile(np.maximum(sd[:nx], sc_floor) / xscv, N - 1)
            Xnomv[:] = Xg
            xscv[:] = np.maximum(sd[:nx], sc_floor)
            wbuf[:nz] = 0.0
            if ne:
                pscv[:] = np.maximum(sd[nx:], 1e-12 * np.abs(zbar[nx:]) + 1e-300)
                pv[est] = zbar[nx:]
                wbuf[nz + nv:] = 0.0
            lam_new, st, it = prob.solve_in_place(lam if o.warm_start else None)
            if o.warm_start and lam_new is not None:
                lam = np.concatenate([lam_new[nx:], np.zeros(nx)])
            if not np.all(np.isfinite(wbuf)):
                st = non_finite(st)
                wbuf[:] = 0.0                          # keep the warm start
                lam = None
            if st is not st_last:                      # mostly the same status object as the last frame's
                c_last = codes.get(st)
                if c_last is None:
                    c_last = codes[st] = len(codes)
                st_last = st
            frame_status[k] = c_last
            iters[k] = it
            X = Xnomv + xscv * wbuf[:nz].reshape(N, nx)
            out_x[k] = X[-1]
            if ne:
                p_hat[est] = zbar[nx:] + pscv * wbuf[nz + nv:]
                out_p[k] = p_hat[est]
                lp[:] = p_hat                          # linearise at the estimated parameters
            # covariance of the filtering estimate, along the MHE's estimates (P_pred: above)
            if nc and k > 0:
                Pxx, Pxp = consider_predict(A_prev, Fp_prev, G_prev, Qd(k - 1), Pxx, Pxp, Cc)
            lx[:] = X[-1]
            ldt[0] = dt_ext[k]
            lin_eval()
            x_new = l_xn.copy()
            A_prev, G_prev = A_v.copy(), G_v.copy()
            if nc:
                jc_x[:] = X[-1]
                jc_w[:] = 0.0
                jc_dt[0] = dt_ext[k]
                jc_p[:] = p_hat
                jac_c()
                Fp_prev = Fp_all[:, ci].copy()
            if idx is None:
                P_end = P_pred
            else:
                Rk = self._R(R, Y[k], l_y)
                if nc:
                    Pxx, Pxp = consider_update(P_pred, Pxx, Pxp, Cc, H_v, Hp_all[:, ci], Rk, idx)
                _, P_end, _, _, _ = masked_update(X[-1], P_pred, Y[k], l_y, H_v, Rk, idx, eye)
            out_std[k] = np.sqrt(np.maximum(np.diag(Pxx if nc else P_end), 0.0))
            if k + 1 < T:
                if pad == 0:
                    # slide: the arrival cost of the next window's first frame
                    zbar, Pbar = arrival.update(Y[first], frames.index(first), X[0], p_hat, dt_all[first],
                                                Qd(first), Y_hat[first])
                # warm start of the next window: shift by one frame (same intervals, so the
                # scaled disturbances shift unchanged); the new last node is the prediction
                if o.warm_start:
                    Xg[:-1] = X[1:]
                    Xg[-1] = x_new
                    V = wbuf[nz:nz + nv].reshape(N - 1, nw)
                    V[:-1] = V[1:].copy()
                    V[-1] = 0.0
                else:  # cold start: every node at the prediction, no disturbance
                    Xg[:] = x_new
                    wbuf[nz:] = 0.0
            step_s[k] = clock() - tic
            if report is not None:
                report.update(k + 1, T, lambda: f"median {1e3 * np.nanmedian(step_s[:k + 1]):.2f} ms/frame")
        return X, n_real

    def _final_window_residuals(self, lin: Linearization, X: np.ndarray, n_real: int, Y_hat: np.ndarray) -> None:
        """``h`` at the final window's estimate of the frames still in it, into ``Y_hat``.

        Outliers are judged on each frame's best-informed residual: at the window's estimate of
        the frame as it left the window (recorded by the arrival update: the frame had N - 1 later
        frames' data behind it), and, for the frames still in the final window, at that window's
        estimate. The same test for either loss: with the quadratic loss the frames were not
        down-weighted, but the user sees them.
        """
        N, T = self.problem.N, Y_hat.shape[0]
        for j in range(n_real):
            lin.x[:] = X[N - n_real + j]
            lin.evaluate()
            Y_hat[T - n_real + j] = lin.y

    def _result(self, t, Y, out: _Outputs, monitor: InnovationMonitor, m_all, method: str) -> EstimateResult:
        m, o, w = self.model, self.options, self.options.window
        outlier = residual_outliers(Y, out.Y_hat, m.sigma, w.huber_delta) | out.gated
        info = {"horizon": self.problem.N, "solver": w.solver, "loss": w.loss, "q": m.q.tolist(),
                "sigma": m.sigma.tolist(), "warm_start": o.warm_start, "estimate": list(w.estimate),
                "huber_delta": w.huber_delta, "gross_outliers": int(out.gated.sum()),
                "innovation_ratio": noise_ratio(monitor.z, m_all), "sigma_mm": float(np.median(m.sigma))}
        return EstimateResult(time_s=t, x=out.x, x_std=out.std, state_names=m.state_names, method=method,
                              step_s=out.step_s, iterations=out.iterations, frame_status=out.frame_status,
                              status_names=tuple(out.codes), outlier=outlier, info=info, parameters=out.p,
                              nis=out.nis, mismatch=monitor.mismatch)

    def _R(self, R, y, y_hat):
        """The measurement covariance of a frame: with the Huber loss, inflated by its IRLS weight."""
        w = self.options.window
        if w.loss != "huber":
            return R
        return R * huber_inflation(y - y_hat, self.model.sigma, w.huber_delta)


def mhe(model: StateSpaceModel, time_s, Y, *, x0, P0, options: MHEOptions = MHEOptions(), x_scale=None,
        progress: Callable[[str], None] | None = None) -> EstimateResult:
    """Moving-horizon estimation of a log (builds a :class:`MovingHorizonEstimator` and runs it once).

    Parameters
    ----------
    model : StateSpaceModel
    time_s : array_like, shape (T,)
    Y : array_like, shape (T, ny)
    x0, P0 : array_like, shapes (nx,), (nx, nx), keyword-only
        The prior of the first frame's state.
    options : MHEOptions, keyword-only
    x_scale : array_like, shape (nx,), optional, keyword-only
    progress : callable, optional, keyword-only
        As for :meth:`MovingHorizonEstimator.run`.
    """
    return MovingHorizonEstimator(model, options=options, x_scale=x_scale).run(time_s, Y, x0=x0, P0=P0,
                                                                                progress=progress)

