"""Kalman-type filters on a :class:`~pendulum_rig.statespace.StateSpaceModel`: EKF, UKF and the RTS smoother.

All three work on the discrete model of :mod:`pendulum_rig.statespace`::

    x[k+1] = F(x[k], w[k], dt[k], p)        w[k] ~ N(0, diag(q^2) / dt[k])
    y[k]   = h(x[k], p) + v[k]              v[k] ~ N(0, diag(sigma^2))

Conventions
-----------
* Time runs along axis 0: ``time_s`` (T,), ``Y`` (T, ny) with NaN for a
  missing value, results (T, nx) and (T, nx, nx).
* ``dt[k] = time_s[k+1] - time_s[k]``; irregular sampling is fine, the times
  must be finite and strictly increasing.
* ``x[0]`` is the update of the prior ``(x0, P0)`` with ``y[0]``; the stored
  one-step predictions start with the prior (``x_pred[0] = x0``).
* Missing channels are dropped per frame (only the finite entries of ``y``
  and the matching rows of ``H`` and rows/columns of ``R`` are used); a frame
  with nothing measured is a pure prediction.
* Every measurement update is in Joseph form,
  ``P+ = (I - K H) P (I - K H)^T + K R K^T``, symmetrised, so ``P`` stays
  symmetric positive definite in floating point (:mod:`pendulum_rig.gaussian`).
* A filter whose estimate becomes non-finite raises
  :class:`~pendulum_rig.errors.EstimationError` (status
  :attr:`~pendulum_rig.status.Outcome.DIVERGED`).

Speed: the filters are per-step baselines, so the loop does no per-step
CasADi object creation. Each CasADi function is evaluated through its
``Function.buffer()`` on preallocated numpy arrays (:mod:`pendulum_rig.kernels`) (about 1 us of call
overhead instead of about 50 us for an ordinary call that builds ``DM``
objects), and the linear algebra is small dense numpy.

The UKF (:func:`ukf`) augments the state with the process noise (sigma points
over ``[x; w]``, all propagated in one call of ``model.step`` mapped over the
points), redraws sigma points from the prediction for the measurement, and
updates with the statistical linearisation ``H = P_xy^T P^-1`` in Joseph form
(the linearisation error ``P_yy - H P H^T`` is added to ``R``, so the gain is
exactly the classical UKF gain ``P_xy (P_yy + R)^-1`` while ``P`` stays
positive definite).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import ArrayLike
import pandas as pd
from scipy.linalg.lapack import dpotrf as _potrf, dpotrs as _potrs

from .errors import DataError, EstimationError
from .gaussian import GROSS_Z, LOG_2PI, masked_update
from .kernels import Frames, Kernel, linearization_kernel
from .progress import Progress, ProgressOption, check_progress
from .status import Outcome, Status

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .statespace import StateSpaceModel

__all__ = ["FilterResult", "ekf", "ukf", "rts_smoother", "check_inputs"]


@dataclass(frozen=True, eq=False)
class FilterResult:
    """The output of a filter or smoother.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
    x : ndarray, shape (T, nx)
        Filtered (or smoothed) means.
    P : ndarray, shape (T, nx, nx)
        Their covariances.
    x_pred, P_pred : ndarray, shapes (T, nx) and (T, nx, nx)
        One-step predictions ``x[k | k-1]``; ``x_pred[0]`` and ``P_pred[0]``
        are the prior ``x0, P0``. (A smoothed result keeps the filter's.)
    nis : ndarray, shape (T,)
        Normalised innovation squared ``e^T S^-1 e`` over the measured
        channels of each frame; NaN where nothing was measured. (A smoothed
        result keeps the filter's, or, when ``rts_smoother`` was given ``Y``,
        holds the normalised squared smoothed residual ``r^T R^-1 r``.)
    loglik : float
        Gaussian log-likelihood of the innovations,
        ``-1/2 sum_k (m_k log 2 pi + log det S_k + nis_k)`` over frames with
        ``m_k > 0`` measured channels (the filter's value for a smoothed result).
    method : str
        ``"ekf"``, ``"ukf"``, or ``"<filter>+rts"``.
    state_names : tuple of str
    step_s : ndarray, shape (T,)
        Wall time spent on each frame, s.
    gated : ndarray of bool, shape (T,), optional
        Frames not used: a gross outlier (:data:`pendulum_rig.gaussian.GROSS_Z`).
    """

    time_s: np.ndarray
    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    nis: np.ndarray
    loglik: float
    method: str
    state_names: tuple[str, ...]
    step_s: np.ndarray
    gated: np.ndarray | None = None

    @property
    def std(self) -> np.ndarray:
        """Standard deviations ``sqrt(diag P)``, shape (T, nx)."""
        return cast(np.ndarray, np.sqrt(np.clip(np.diagonal(self.P, axis1=1, axis2=2), 0.0, None)))

    def to_frame(self) -> pd.DataFrame:
        """``time_s``, one column per state and one ``<state>_std`` per state."""
        data = {"time_s": self.time_s}
        std = self.std
        for i, name in enumerate(self.state_names):
            data[name] = self.x[:, i]
        for i, name in enumerate(self.state_names):
            data[f"{name}_std"] = std[:, i]
        return pd.DataFrame(data)


# --- input checks ----------------------------------------------------------------------
def _check_time(time_s: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1 or t.size < 1:
        raise DataError(None, "time_s", "a 1-D array of at least one sample time, shape (T,)", f"shape {t.shape}")
    if not np.all(np.isfinite(t)):
        i = int(np.argmin(np.isfinite(t)))
        raise DataError(None, "time_s", "finite sample times", f"time_s[{i}] = {t[i]!r}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise DataError(None, "time_s", "strictly increasing times",
                        f"time_s[{i + 1}] = {t[i + 1]!r} <= time_s[{i}] = {t[i]!r}")
    return t.copy(), dt


def _check_Y(model: StateSpaceModel, Y: ArrayLike, T: int) -> np.ndarray:
    Y = np.asarray(Y, dtype=float)
    if Y.shape != (T, model.ny):
        raise DataError(None, "Y", f"shape (T, ny) = ({T}, {model.ny})", f"shape {Y.shape}")
    if np.any(np.isinf(Y)):
        i, j = np.argwhere(np.isinf(Y))[0]
        raise DataError(None, "Y", "finite values or NaN for missing", f"Y[{i}, {j}] = {Y[i, j]!r}")
    return Y


def _check_prior(model: StateSpaceModel, x0: ArrayLike, P0: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    nx = model.nx
    x0 = np.asarray(x0, dtype=float)
    if x0.shape not in ((nx,), (nx, 1)):
        raise DataError(None, "x0", f"shape ({nx},) {model.state_names}", f"shape {x0.shape}")
    x0 = x0.ravel().copy()
    if not np.all(np.isfinite(x0)):
        raise DataError(None, "x0", "finite values", repr(x0))
    P0 = np.asarray(P0, dtype=float)
    if P0.shape != (nx, nx):
        raise DataError(None, "P0", f"shape ({nx}, {nx})", f"shape {P0.shape}")
    if not np.all(np.isfinite(P0)):
        raise DataError(None, "P0", "finite values", "non-finite entries")
    scale = max(float(np.max(np.abs(P0))), 1e-300)
    asym = float(np.max(np.abs(P0 - P0.T)))
    if asym > 1e-10 * scale:
        raise DataError(None, "P0", "a symmetric matrix", f"max |P0 - P0^T| = {asym:.3g}")
    P0 = 0.5 * (P0 + P0.T)
    try:
        np.linalg.cholesky(P0)
    except np.linalg.LinAlgError:
        ev = np.linalg.eigvalsh(P0)
        raise DataError(None, "P0", "a positive definite matrix", f"smallest eigenvalue {ev[0]:.3g}") from None
    return x0, P0


# --- the filters ---------------------------------------------------------------------------
def check_inputs(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, x0: ArrayLike, P0: ArrayLike
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The checked inputs of an estimator: times, measurements and the prior.

    Parameters
    ----------
    model : StateSpaceModel
    time_s : array_like, shape (T,)
        Finite, strictly increasing sample times, s.
    Y : array_like, shape (T, ny)
        Measurements; NaN = missing, no infinities.
    x0, P0 : array_like, shapes (nx,), (nx, nx)
        Finite prior mean and symmetric positive definite covariance.

    Returns
    -------
    tuple
        ``(t, dt, Y, x0, P0)`` as float arrays (``dt`` = ``diff(t)``, ``P0`` symmetrised).

    Raises
    ------
    DataError
        Naming the argument at fault.
    """
    t, dt = _check_time(time_s)
    Y = _check_Y(model, Y, t.size)
    x0, P0 = _check_prior(model, x0, P0)
    return t, dt, Y, x0, P0


def _alloc(T: int, nx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.empty((T, nx)), np.empty((T, nx, nx)), np.empty((T, nx)), np.empty((T, nx, nx)),
            np.full(T, np.nan), np.empty(T))


def _chol(P: np.ndarray, method: str, k: int) -> np.ndarray:
    """Lower Cholesky factor (upper triangle zeroed), or an error naming the frame."""
    c, info = _potrf(P, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"{method}: covariance not positive definite at frame {k} (dpotrf info {info})")
    return cast(np.ndarray, c)


def _diverged(method: str, k: int, t: float) -> EstimationError:
    return EstimationError(method, Status(Outcome.DIVERGED, solver=method,
                                          detail=f"the estimate became non-finite at frame {k} (t = {t:.6g} s)"))


def ekf(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, *, x0: ArrayLike, P0: ArrayLike,
        progress: ProgressOption = None, gate_z: float = GROSS_Z) -> FilterResult:
    """Extended Kalman filter.

    Parameters
    ----------
    model : StateSpaceModel
    time_s : array_like, shape (T,)
        Strictly increasing sample times, s.
    Y : array_like, shape (T, ny)
        Measurements; NaN = missing (per channel).
    x0 : array_like, shape (nx,)
        Prior mean of the state at ``time_s[0]``.
    P0 : array_like, shape (nx, nx)
        Prior covariance (symmetric positive definite).
    progress : callable(str), bool or None, default None
        Progress over the frames (:data:`pendulum_rig.progress.ProgressOption`): a line (share
        done, time left) at most every 5 s and at the last frame, to logging and to a callable;
        ``None`` adds a bar where a person watches, ``True`` always, ``False`` is silent.
    gate_z : float, default :data:`pendulum_rig.gaussian.GROSS_Z`
        A frame whose innovation is beyond this many std per coordinate
        (``nis > gate_z^2 m``) is not used (a gross outlier; ``gated``).

    Returns
    -------
    FilterResult
        ``method = "ekf"``. Prediction ``x+ = F(x, 0, dt)``,
        ``P+ = A P A^T + G diag(q^2 / dt) G^T`` with the exact Jacobians at
        the filtered estimate; update with ``h`` and ``H`` at the prediction.

    Raises
    ------
    EstimationError
        The estimate became non-finite (the status's outcome is
        :attr:`~pendulum_rig.status.Outcome.DIVERGED`, its detail names the frame).
    """
    t, dt, Y, x0, P0 = check_inputs(model, time_s, Y, x0, P0)
    progress = check_progress(progress)
    T, nx = t.size, model.nx
    L = linearization_kernel(model)
    lin, xin, dtin, xnext, yh, A, G, H = L.evaluate, L.x, L.dt, L.x_next, L.y, L.A, L.G, L.H
    q2 = model.q**2
    R = np.diag(model.sigma**2)
    eye = np.eye(nx)
    frames = Frames(Y)
    X, PP, Xp, PPp, nis, step_s = _alloc(T, nx)
    gated = np.zeros(T, dtype=bool)
    gate2 = float(gate_z) ** 2
    loglik = 0.0
    x, P = x0, P0
    Xp[0], PPp[0] = x0, P0
    dt_last = dt[-1] if dt.size else 1.0
    report = Progress.of(progress, "ekf", log)
    clock = time.perf_counter
    for k in range(T):
        t0 = clock()
        dtk = dt[k] if k < T - 1 else dt_last
        xin[:] = x
        dtin[0] = dtk
        lin()
        idx = frames.index(k)
        if idx is not None:
            x, P, e, nis_k, logdet = masked_update(x, P, Y[k], yh, H, R, idx, eye, gate2)
            nis[k] = nis_k
            if not nis_k <= gate2 * e.size:
                gated[k] = True
            else:
                loglik -= 0.5 * (e.size * LOG_2PI + logdet + nis_k)
            if k < T - 1 and not gated[k]:
                xin[:] = x
                lin()
        X[k] = x
        PP[k] = P
        if k < T - 1:
            x = xnext.copy()
            if not math.isfinite(x.sum()):
                raise _diverged("ekf", k + 1, t[k + 1])
            GQ = G * (q2 / dtk)
            P = A @ P @ A.T + GQ @ G.T
            P = 0.5 * (P + P.T)
            Xp[k + 1] = x
            PPp[k + 1] = P
        step_s[k] = clock() - t0
        if report is not None:
            report.update(k + 1, T)
    return FilterResult(t, X, PP, Xp, PPp, nis, float(loglik), "ekf", tuple(model.state_names), step_s, gated)


def _ukf_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    lam = alpha**2 * (n + kappa) - n
    c2 = n + lam
    if not c2 > 0:
        raise DataError(None, "alpha, kappa", "alpha^2 (n + kappa) > 0 (n = augmented state size)",
                        f"alpha = {alpha!r}, kappa = {kappa!r}, n = {n}")
    wm = np.full(2 * n + 1, 1.0 / (2.0 * c2))
    wc = wm.copy()
    wm[0] = lam / c2
    wc[0] = lam / c2 + (1.0 - alpha**2 + beta)
    return wm, wc, math.sqrt(c2)


def ukf(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, *, x0: ArrayLike, P0: ArrayLike, alpha: float = 1.0,
        beta: float = 2.0, kappa: float = 0.0, progress: ProgressOption = None,
        gate_z: float = GROSS_Z) -> FilterResult:
    """Unscented Kalman filter with the process noise in the sigma points.

    Prediction: sigma points over the augmented ``[x; w]`` with covariance
    ``blockdiag(P, diag(q^2 / dt))`` (``2 (nx + nw) + 1`` points), all
    propagated in one call of ``model.step`` mapped over the points.
    Update: ``2 nx + 1`` points redrawn from the prediction through
    ``model.output`` (mapped likewise); with ``H = P_xy^T P^-1`` (statistical
    linearisation) and ``R + (P_yy - H P H^T)`` the Joseph-form update gives
    the classical UKF gain ``P_xy (P_yy + R)^-1`` with a positive definite
    ``P``. Missing channels are dropped as in :func:`ekf`.

    Parameters
    ----------
    model, time_s, Y, x0, P0, progress, gate_z
        As for :func:`ekf`.
    alpha, beta, kappa : float
        Scaled unscented transform: ``lambda = alpha^2 (n + kappa) - n``,
        points at ``+-sqrt(n + lambda)`` standard deviations. The default
        ``alpha = 1, beta = 2, kappa = 0`` (points at ``sqrt(n)`` std, centre
        mean weight 0, covariance weights all non-negative) keeps every
        covariance a sum of positive terms; a small ``alpha`` (e.g. 1e-3)
        makes the centre weight about ``-1/alpha^2`` and loses about
        ``-2 log10(alpha)`` digits to cancellation.

    Returns
    -------
    FilterResult
        ``method = "ukf"``.

    Raises
    ------
    EstimationError
        As for :func:`ekf`.
    """
    t, dt, Y, x0, P0 = check_inputs(model, time_s, Y, x0, P0)
    progress = check_progress(progress)
    for name, v in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise DataError(None, name, "a finite number", repr(v))
    if not alpha > 0:
        raise DataError(None, "alpha", "a positive number", repr(alpha))
    T, nx = t.size, model.nx
    pts = _UkfPoints.of(model, alpha, beta, kappa)
    q2 = model.q**2
    R = np.diag(model.sigma**2)
    eye = np.eye(nx)
    frames = Frames(Y)
    X, PP, Xp, PPp, nis, step_s = _alloc(T, nx)
    gated = np.zeros(T, dtype=bool)
    gate2 = float(gate_z) ** 2
    loglik = 0.0
    x, P = x0, P0
    Xp[0], PPp[0] = x0, P0
    report = Progress.of(progress, "ukf", log)
    clock = time.perf_counter
    for k in range(T):
        t0 = clock()
        idx = frames.index(k)
        if idx is not None:
            x, P, e, nis_k, logdet = _ukf_update(pts, x, P, Y[k], idx, R, eye, gate2, k)
            nis[k] = nis_k
            if not nis_k <= gate2 * e.size:
                gated[k] = True
            else:
                loglik -= 0.5 * (e.size * LOG_2PI + logdet + nis_k)
        X[k] = x
        PP[k] = P
        if k < T - 1:
            x, P = _ukf_predict(pts, x, P, q2, dt[k], k, t[k + 1])
            Xp[k + 1] = x
            PPp[k + 1] = P
        step_s[k] = clock() - t0
        if report is not None:
            report.update(k + 1, T)
    return FilterResult(t, X, PP, Xp, PPp, nis, float(loglik), "ukf", tuple(model.state_names), step_s, gated)


@dataclass
class _UkfPoints:
    """The UKF's sigma-point weights and its mapped model functions with views of their buffers."""

    nx: int
    na: int
    wm_a: np.ndarray
    wc_a: np.ndarray
    c_a: float
    wm_x: np.ndarray
    wc_x: np.ndarray
    c_x: float
    step: Kernel
    out: Kernel
    Xa_in: np.ndarray
    Wa_in: np.ndarray
    dt_in: np.ndarray
    Xa_out: np.ndarray
    Xy_in: np.ndarray
    Yy_out: np.ndarray
    Wunit: np.ndarray

    @classmethod
    def of(cls, model: StateSpaceModel, alpha: float, beta: float, kappa: float) -> _UkfPoints:
        """The weights of both unscented transforms and the kernels mapped over their points."""
        nx, nw, ny = model.nx, model.nw, model.ny
        na = nx + nw
        wm_a, wc_a, c_a = _ukf_weights(na, alpha, beta, kappa)
        wm_x, wc_x, c_x = _ukf_weights(nx, alpha, beta, kappa)
        n_a, n_x = 2 * na + 1, 2 * nx + 1
        # the C-compiled copies when the model has them (same functions, ~2x faster mapped)
        step_fn = getattr(model, "fast_step", model.step)
        output_fn = getattr(model, "fast_output", model.output)
        step = Kernel(step_fn.map("ukf_step", "serial", n_a, [2, 3], []))  # dt and p shared by all points
        out = Kernel(output_fn.map("ukf_output", "serial", n_x, [1], []))
        Xa_in, Wa_in, dt_in, p_step = step.raw_in
        Xa_out = step.raw_out[0].reshape(n_a, nx)
        Xa_in = Xa_in.reshape(n_a, nx)
        Wa_in = Wa_in.reshape(n_a, nw)
        Xy_in, p_out = out.raw_in
        Xy_in = Xy_in.reshape(n_x, nx)
        Yy_out = out.raw_out[0].reshape(n_x, ny)
        p_step[:] = model.p
        p_out[:] = model.p
        # unit noise offsets of the augmented points: +-c_a at the w block, 0 elsewhere
        Wunit = np.zeros((n_a, nw))
        Wunit[1 + nx:1 + na] = c_a * np.eye(nw)
        Wunit[1 + na + nx:] = -c_a * np.eye(nw)
        return cls(nx, na, wm_a, wc_a, c_a, wm_x, wc_x, c_x, step, out, Xa_in, Wa_in, dt_in, Xa_out, Xy_in, Yy_out,
                   Wunit)


def _ukf_update(
    pts: _UkfPoints, x: np.ndarray, P: np.ndarray, y: np.ndarray, idx: np.ndarray | bool, R: np.ndarray,
    eye: np.ndarray,
    gate2: float, k: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The measurement update of frame k through ``2 nx + 1`` points: x, P, innovation, NIS, log det."""
    nx, Xy_in, Yy_out, wc_x = pts.nx, pts.Xy_in, pts.Yy_out, pts.wc_x
    Lp = _chol(P, "ukf", k)
    D = pts.c_x * Lp.T  # rows: the scaled square-root columns
    Xy_in[0] = x
    Xy_in[1:1 + nx] = x + D
    Xy_in[1 + nx:] = x - D
    pts.out()
    ym = pts.wm_x @ Yy_out
    dY = Yy_out - ym
    dX = Xy_in - x
    dYw = dY.T * wc_x
    Pyy = dYw @ dY
    Pxy = (dX.T * wc_x) @ dY
    Hs = _potrs(Lp, Pxy, lower=1)[0].T  # P_xy^T P^-1 (P symmetric)
    Reff = R + (Pyy - Hs @ Pxy)
    x, P, e, nis_k, logdet = masked_update(x, P, y, ym, Hs, Reff, idx, eye, gate2)
    return x, P, e, nis_k, logdet


def _ukf_predict(
    pts: _UkfPoints, x: np.ndarray, P: np.ndarray, q2: np.ndarray, dtk: float, k: int, t_next: float
) -> tuple[np.ndarray, np.ndarray]:
    """The prediction from frame k over dtk through the augmented ``2 (nx + nw) + 1`` points: x, P."""
    nx, na, Xa_in, Xa_out, wc_a = pts.nx, pts.na, pts.Xa_in, pts.Xa_out, pts.wc_a
    D = pts.c_a * _chol(P, "ukf", k).T
    Xa_in[:] = x
    Xa_in[1:1 + nx] += D
    Xa_in[1 + na:1 + na + nx] -= D
    np.multiply(pts.Wunit, np.sqrt(q2 / dtk), out=pts.Wa_in)
    pts.dt_in[0] = dtk
    pts.step()
    x = pts.wm_a @ Xa_out
    if not math.isfinite(x.sum()):
        raise _diverged("ukf", k + 1, t_next)
    d = Xa_out - x
    P = (d.T * wc_a) @ d
    P = 0.5 * (P + P.T)
    return x, P


def rts_smoother(model: StateSpaceModel, filtered: FilterResult, *, Y: ArrayLike | None = None) -> FilterResult:
    """Rauch-Tung-Striebel smoother, linearised at the filtered estimates.

    Backward pass with ``A_k, G_k`` the Jacobians of ``F`` at ``x[k | k]``
    (``w = 0``): ``x_p = F(x_k)``, ``P_p = A P_k A^T + G diag(q^2 / dt) G^T``,
    ``C = P_k A^T P_p^-1``, ``x_s[k] = x_k + C (x_s[k+1] - x_p)``,
    ``P_s[k] = P_k + C (P_s[k+1] - P_p) C^T``. For an EKF result these are
    the filter's own predictions; for a linear model the smoother is exact.

    Parameters
    ----------
    model : StateSpaceModel
        The model the filter ran on.
    filtered : FilterResult
        From :func:`ekf` or :func:`ukf`.
    Y : array_like, shape (T, ny), optional
        The measurements: when given, ``nis`` of the result holds the
        normalised squared smoothed residuals ``r^T R^-1 r``,
        ``r = y - h(x_s)`` over the measured channels (NaN where nothing was
        measured); otherwise the filter's NIS is kept.

    Returns
    -------
    FilterResult
        ``method = "<filter method>+rts"``; ``x_pred``, ``P_pred`` and
        ``loglik`` are the filter's.
    """
    if not isinstance(filtered, FilterResult):
        raise DataError(None, "filtered", "a FilterResult", type(filtered).__name__)
    t, dt = _check_time(filtered.time_s)
    T, nx = t.size, model.nx
    for name, arr, shape in (("filtered.x", filtered.x, (T, nx)), ("filtered.P", filtered.P, (T, nx, nx))):
        if np.shape(arr) != shape:
            raise DataError(None, name, f"shape {shape}", f"shape {np.shape(arr)}")
    if Y is not None:
        Y = _check_Y(model, Y, T)
    L = linearization_kernel(model)
    lin, xin, dtin, xnext, yh, A, G = L.evaluate, L.x, L.dt, L.x_next, L.y, L.A, L.G
    q2 = model.q**2
    Xf, Pf = np.asarray(filtered.x, float), np.asarray(filtered.P, float)
    Xs, Ps = Xf.copy(), Pf.copy()
    step_s = np.zeros(T)
    clock = time.perf_counter
    for k in range(T - 2, -1, -1):
        t0 = clock()
        xin[:] = Xf[k]
        dtin[0] = dt[k]
        lin()
        Pk = Pf[k]
        AP = A @ Pk
        Pp = AP @ A.T + (G * (q2 / dt[k])) @ G.T
        Pp = 0.5 * (Pp + Pp.T)
        try:
            Ct = np.linalg.solve(Pp, AP)  # C^T = P_p^-1 A P_k
        except np.linalg.LinAlgError:
            Ct = np.linalg.lstsq(Pp, AP, rcond=None)[0]
        C = Ct.T
        Xs[k] = Xf[k] + C @ (Xs[k + 1] - xnext)
        Pn = Pk + C @ (Ps[k + 1] - Pp) @ Ct
        Ps[k] = 0.5 * (Pn + Pn.T)
        step_s[k] = clock() - t0
    nis = np.array(filtered.nis, dtype=float, copy=True)
    if Y is not None:
        nis[:] = np.nan
        rinv = 1.0 / model.sigma**2
        dtin[0] = dt[-1] if dt.size else 1.0
        for k in range(T):
            m = np.isfinite(Y[k])
            if not m.any():
                continue
            xin[:] = Xs[k]
            lin()
            r = (Y[k] - yh)[m]
            nis[k] = float(r @ (rinv[m] * r))
    return FilterResult(t, Xs, Ps, np.asarray(filtered.x_pred).copy(), np.asarray(filtered.P_pred).copy(), nis,
                        float(filtered.loglik), f"{filtered.method}+rts", tuple(filtered.state_names), step_s)
