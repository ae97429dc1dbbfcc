"""Kalman-type baselines on a :class:`~mhe.system.StateSpaceModel`: EKF, UKF and the RTS smoother.

All three work on the discrete model of :mod:`mhe.system`::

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
  symmetric positive definite in floating point.

Speed: the filters are per-step baselines, so the loop does no per-step
CasADi object creation. Each CasADi function is evaluated through its
``Function.buffer()`` on preallocated numpy arrays (about 1 us of call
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

import math
import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import pandas as pd
from scipy.linalg.lapack import dpotrf as _potrf, dpotrs as _potrs

from pendulum_rig import DataError
from pendulum_rig.progress import Progress

from .monitor import GROSS_Z

__all__ = ["FilterResult", "ekf", "ukf", "rts_smoother", "joseph_update"]

_LOG_2PI = math.log(2.0 * math.pi)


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
        Frames not used: a gross outlier (:data:`mhe.monitor.GROSS_Z`).
    """

    time_s: np.ndarray
    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    nis: np.ndarray
    loglik: float
    method: str
    state_names: tuple
    step_s: np.ndarray
    gated: np.ndarray | None = None

    @property
    def std(self) -> np.ndarray:
        """Standard deviations ``sqrt(diag P)``, shape (T, nx)."""
        return np.sqrt(np.clip(np.diagonal(self.P, axis1=1, axis2=2), 0.0, None))

    def to_frame(self) -> pd.DataFrame:
        """``time_s``, one column per state and one ``<state>_std`` per state."""
        data = {"time_s": self.time_s}
        std = self.std
        for i, name in enumerate(self.state_names):
            data[name] = self.x[:, i]
        for i, name in enumerate(self.state_names):
            data[f"{name}_std"] = std[:, i]
        return pd.DataFrame(data)


# --- zero-copy CasADi evaluation ---------------------------------------------------
class _Kernel:
    """A CasADi function evaluated in place on preallocated numpy arrays.

    ``raw_in[i]`` / ``raw_out[i]`` hold CasADi's column-major storage: shape
    ``(size1,)`` for a column vector, else ``(size2, size1)`` (the transpose of
    the matrix; for a mapped function each row is one evaluation). A sparse
    output is written to its nonzeros and scattered into a dense
    ``raw_out[i]`` after each call.
    """

    def __init__(self, f: ca.Function):
        self.f = f
        self._buf, self._eval = f.buffer()
        self.raw_in, self.raw_out, self._scatter = [], [], []
        for i in range(f.n_in()):
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{f.name()}: input {i} is not dense")
            a = self._storage(sp)
            self._buf.set_arg(i, memoryview(a))
            self.raw_in.append(a)
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            dense = self._storage(sp)
            if sp.is_dense():
                self._buf.set_res(i, memoryview(dense))
            else:
                nz = np.zeros(max(sp.nnz(), 1))
                self._buf.set_res(i, memoryview(nz))
                rows, cols = sp.get_triplet()
                # storage is (size2, size1) or (size1,): index accordingly
                idx = (np.asarray(rows),) if dense.ndim == 1 else (np.asarray(cols), np.asarray(rows))
                self._scatter.append((dense, idx, nz[:sp.nnz()]))
            self.raw_out.append(dense)

    @staticmethod
    def _storage(sp: ca.Sparsity) -> np.ndarray:
        if sp.size2() == 1:
            return np.zeros(sp.size1())
        return np.zeros((sp.size2(), sp.size1()))

    def __call__(self) -> None:
        self._eval()
        for dense, idx, nz in self._scatter:
            dense[idx] = nz


# --- input checks ----------------------------------------------------------------------
def _check_time(time_s) -> tuple[np.ndarray, np.ndarray]:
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


def _check_Y(model, Y, T: int) -> np.ndarray:
    Y = np.asarray(Y, dtype=float)
    if Y.shape != (T, model.ny):
        raise DataError(None, "Y", f"shape (T, ny) = ({T}, {model.ny})", f"shape {Y.shape}")
    if np.any(np.isinf(Y)):
        i, j = np.argwhere(np.isinf(Y))[0]
        raise DataError(None, "Y", "finite values or NaN for missing", f"Y[{i}, {j}] = {Y[i, j]!r}")
    return Y


def _check_prior(model, x0, P0) -> tuple[np.ndarray, np.ndarray]:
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


def _check_progress(progress):
    if progress is not None and not callable(progress):
        raise DataError(None, "progress", "a callable(str) or None", type(progress).__name__)
    return progress


# --- the measurement update --------------------------------------------------------------
def _masked_update(x, P, y, y_pred, H, R, idx, eye, gate: float = math.inf):
    """:func:`_joseph` on the channels ``idx`` measured in a frame (see :meth:`_Frames.index`).

    ``idx`` is ``True`` (all measured) or an index array (``None``, nothing
    measured, is the caller's to skip). Returns ``(x+, P+, e, nis, logdet_S)``
    with ``e`` the innovation on the measured channels. A frame whose
    ``nis`` exceeds ``gate`` times its channel count (or is not finite) is
    not used: ``x`` and ``P`` come back unchanged (the caller tells by
    :func:`mhe.monitor.gross`).
    """
    if idx is True:
        e = y - y_pred
        out = _joseph(x, P, e, H, R, eye, gate * e.size)
    else:
        e = y[idx] - y_pred[idx]
        out = _joseph(x, P, e, H[idx], R[np.ix_(idx, idx)], eye, gate * e.size)
    return out[0], out[1], e, out[3], out[4]


def _masked_nis(P, y, y_pred, H, R, idx) -> float:
    """The normalised innovation squared ``e^T (H P H^T + R)^-1 e`` of a frame's measured channels
    (``idx`` as for :func:`_masked_update`), without an update; inf when ``S`` is not positive definite."""
    if idx is True:
        e = y - y_pred
    else:
        e = y[idx] - y_pred[idx]
        H, R = H[idx], R[np.ix_(idx, idx)]
    S = H @ P @ H.T + R
    c, info = _potrf(S, lower=1, clean=0)
    if info != 0:
        return math.inf
    sol, _ = _potrs(c, e[:, None], lower=1)
    return float(e @ sol[:, 0])


def _joseph(x, P, e, H, R, eye, gate: float = math.inf):
    """Joseph-form update on the measured channels only.

    Returns ``(x+, P+, S, nis, logdet_S)``; with ``nis > gate`` (or not
    finite) the update is skipped and ``x, P`` are returned as given. One Cholesky factor of ``S``
    (LAPACK ``dpotrf``: the positive-definiteness check and ``log det``) and
    one solve with it (``dpotrs``) for ``[K^T, S^-1 e]``; no explicit
    inverse. The raw LAPACK wrappers cost about 1 us on these small
    matrices, against about 5-10 us for ``numpy.linalg``.
    """
    HP = H @ P
    S = HP @ H.T + R
    c, info = _potrf(S, lower=1, clean=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"innovation covariance not positive definite (dpotrf info {info})")
    m, nx = HP.shape
    rhs = np.empty((m, nx + 1))
    rhs[:, :nx] = HP
    rhs[:, nx] = e
    sol, _ = _potrs(c, rhs, lower=1)
    if not float(e @ sol[:, nx]) <= gate:          # a gross outlier (or NaN): not used
        return x, P, S, float(e @ sol[:, nx]), _logdet_chol(c)
    K = sol[:, :nx].T
    x = x + K @ e
    IKH = eye - K @ H
    P = IKH @ P @ IKH.T + (K @ R) @ K.T
    P = 0.5 * (P + P.T)
    nis = float(e @ sol[:, nx])
    return x, P, S, nis, _logdet_chol(c)


def consider_update(P, Pxx, Pxp, C, H, Hp, R, idx):
    """Error covariance of a Kalman-type update that ignores the uncertainty of ``p`` ("consider").

    The estimator's gain ``K = P H^T (H P H^T + R)^-1`` comes from its own
    covariance ``P`` (``p`` taken as exact); its actual error, with ``p``
    uncertain by ``C``, is ``e+ = (I - K H) e - K H_p e_p + K v``. Returned:
    that error's covariance ``Pxx+`` and its cross-covariance with ``p``,
    ``Pxp+`` (the Schmidt-Kalman bookkeeping with a gain that ignores ``p``).

    Parameters
    ----------
    P : ndarray (nx, nx)
        The estimator's own (predicted) covariance, which sets its gain.
    Pxx, Pxp : ndarray (nx, nx), (nx, nc)
        The (predicted) error covariance and cross-covariance with the considered parameters.
    C : ndarray (nc, nc)
        Their covariance.
    H, Hp : ndarray (ny, nx), (ny, nc)
        Output Jacobians in the state and in the considered parameters.
    R : ndarray (ny, ny)
    idx : True or ndarray
        The measured channels (see :meth:`_Frames.index`).
    """
    if idx is not True:
        H, Hp, R = H[idx], Hp[idx], R[np.ix_(idx, idx)]
    HP = H @ P
    S = HP @ H.T + R
    c, info = _potrf(S, lower=1, clean=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"innovation covariance not positive definite (dpotrf info {info})")
    K = _potrs(c, HP, lower=1)[0].T
    IKH = np.eye(P.shape[0]) - K @ H
    KHp = K @ Hp
    M = IKH @ Pxp - KHp @ C
    Pxx_new = IKH @ Pxx @ IKH.T - IKH @ Pxp @ KHp.T - KHp @ Pxp.T @ IKH.T + KHp @ C @ KHp.T + (K @ R) @ K.T
    return 0.5 * (Pxx_new + Pxx_new.T), M


def consider_predict(A, Fp, G, Q, Pxx, Pxp, C):
    """Prediction of :func:`consider_update`'s covariances: ``x+ = A x + F_p p + G w``."""
    APxp = A @ Pxp
    FpC = Fp @ C
    Pxx_new = A @ Pxx @ A.T + APxp @ Fp.T + Fp @ APxp.T + FpC @ Fp.T + (G * Q) @ G.T
    return 0.5 * (Pxx_new + Pxx_new.T), APxp + FpC


def _logdet_chol(c) -> float:
    """``log det`` of ``c c^T`` from its Cholesky factor."""
    d = c.diagonal()
    pr = float(np.prod(d))
    if 1e-290 < pr < 1e290:
        return 2.0 * math.log(pr)
    return 2.0 * float(np.sum(np.log(d)))


def joseph_update(x, P, y, y_pred, H, R):
    """One Kalman measurement update in Joseph form.

    ``K = P H^T S^-1`` with ``S = H P H^T + R``, ``x+ = x + K (y - y_pred)``,
    ``P+ = (I - K H) P (I - K H)^T + K R K^T`` (symmetrised): valid for any
    gain and positive definite in floating point, which is why the MHE's
    arrival-cost update uses it too.

    Parameters
    ----------
    x : array_like, shape (nx,)
    P : array_like, shape (nx, nx)
    y : array_like, shape (ny,)
        Measurement; NaN entries are missing and dropped (with the matching
        entries of ``y_pred``, rows of ``H`` and rows/columns of ``R``).
    y_pred : array_like, shape (ny,)
        Predicted measurement ``h(x)``.
    H : array_like, shape (ny, nx)
    R : array_like, shape (ny, ny), or (ny,) for a diagonal of variances

    Returns
    -------
    x : ndarray (nx,)
    P : ndarray (nx, nx)
    innovation : ndarray (m,)
        ``y - y_pred`` on the ``m`` measured channels.
    S : ndarray (m, m)
        Its covariance. With nothing measured ``x`` and ``P`` come back
        unchanged (copies), with empty ``innovation`` and ``S``.
    """
    x = np.asarray(x, dtype=float).ravel()
    nx = x.size
    P = np.asarray(P, dtype=float)
    if P.shape != (nx, nx):
        raise DataError(None, "P", f"shape ({nx}, {nx})", f"shape {P.shape}")
    y = np.asarray(y, dtype=float).ravel()
    ny = y.size
    y_pred = np.asarray(y_pred, dtype=float).ravel()
    if y_pred.size != ny:
        raise DataError(None, "y_pred", f"{ny} values (as y)", f"{y_pred.size} values")
    H = np.asarray(H, dtype=float)
    if H.shape != (ny, nx):
        raise DataError(None, "H", f"shape ({ny}, {nx})", f"shape {H.shape}")
    R = np.asarray(R, dtype=float)
    if R.ndim == 1:
        if R.size != ny:
            raise DataError(None, "R", f"shape ({ny}, {ny}) or ({ny},)", f"shape {R.shape}")
        R = np.diag(R)
    elif R.shape != (ny, ny):
        raise DataError(None, "R", f"shape ({ny}, {ny}) or ({ny},)", f"shape {R.shape}")
    m = np.isfinite(y)
    if not m.any():
        return x.copy(), P.copy(), np.zeros(0), np.zeros((0, 0))
    e = y[m] - y_pred[m]
    Hm, Rm = H[m], R[np.ix_(m, m)]
    xn, Pn, S, _, _ = _joseph(x, P, e, Hm, Rm, np.eye(nx))
    return xn, Pn, e, 0.5 * (S + S.T)


# --- the filters ---------------------------------------------------------------------------
class _Frames:
    """Per-frame measurement masks, precomputed: 'all', 'none' or an index array."""

    def __init__(self, Y: np.ndarray):
        fin = np.isfinite(Y)
        self.count = fin.sum(axis=1)
        self.ny = Y.shape[1]
        self.fin = fin

    def index(self, k: int):
        c = self.count[k]
        if c == self.ny:
            return True
        if c == 0:
            return None
        return np.flatnonzero(self.fin[k])


def _setup(model, time_s, Y, x0, P0, progress):
    t, dt = _check_time(time_s)
    Y = _check_Y(model, Y, t.size)
    x0, P0 = _check_prior(model, x0, P0)
    return t, dt, Y, x0, P0, _check_progress(progress)


def _alloc(T, nx):
    return (np.empty((T, nx)), np.empty((T, nx, nx)), np.empty((T, nx)), np.empty((T, nx, nx)),
            np.full(T, np.nan), np.empty(T))


def _chol(P, method, k):
    """Lower Cholesky factor (upper triangle zeroed), or an error naming the frame."""
    c, info = _potrf(P, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"{method}: covariance not positive definite at frame {k} (dpotrf info {info})")
    return c


def _diverged(method, k, t):
    return RuntimeError(f"{method}: the estimate became non-finite at frame {k} (t = {t:.6g} s)")


def ekf(model, time_s, Y, *, x0, P0, progress: Callable[[str], None] | None = None,
        gate_z: float = GROSS_Z) -> FilterResult:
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
    progress : callable(str), optional
        Called with a progress line (share done, time left) at most every 5 s and with the
        last frame (:class:`pendulum_rig.progress.Progress`).
    gate_z : float, default :data:`mhe.monitor.GROSS_Z`
        A frame whose innovation is beyond this many std per coordinate
        (``nis > gate_z^2 m``) is not used (a gross outlier; ``gated``).

    Returns
    -------
    FilterResult
        ``method = "ekf"``. Prediction ``x+ = F(x, 0, dt)``,
        ``P+ = A P A^T + G diag(q^2 / dt) G^T`` with the exact Jacobians at
        the filtered estimate; update with ``h`` and ``H`` at the prediction.
    """
    t, dt, Y, x0, P0, progress = _setup(model, time_s, Y, x0, P0, progress)
    T, nx = t.size, model.nx
    lin = _Kernel(model.linearization)
    xin, win, dtin, pin = lin.raw_in
    xnext, At, Gt, yh, Ht = lin.raw_out
    A = _as_matrix(At, nx, nx)
    G = _as_matrix(Gt, nx, model.nw)
    H = _as_matrix(Ht, model.ny, nx)
    pin[:] = model.p
    win[:] = 0.0
    q2 = model.q**2
    R = np.diag(model.sigma**2)
    eye = np.eye(nx)
    frames = _Frames(Y)
    X, PP, Xp, PPp, nis, step_s = _alloc(T, nx)
    gated = np.zeros(T, dtype=bool)
    gate2 = float(gate_z) ** 2
    loglik = 0.0
    x, P = x0, P0
    Xp[0], PPp[0] = x0, P0
    dt_last = dt[-1] if dt.size else 1.0
    report = Progress(progress, "ekf") if progress is not None else None
    clock = time.perf_counter
    for k in range(T):
        t0 = clock()
        dtk = dt[k] if k < T - 1 else dt_last
        xin[:] = x
        dtin[0] = dtk
        lin()
        idx = frames.index(k)
        if idx is not None:
            x, P, e, nis_k, logdet = _masked_update(x, P, Y[k], yh, H, R, idx, eye, gate2)
            nis[k] = nis_k
            if not nis_k <= gate2 * e.size:
                gated[k] = True
            else:
                loglik -= 0.5 * (e.size * _LOG_2PI + logdet + nis_k)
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


def _as_matrix(raw: np.ndarray, n1: int, n2: int) -> np.ndarray:
    """The (n1, n2) matrix view of a kernel's column-major storage."""
    if raw.ndim == 1:  # column vector storage (n1,) with n2 == 1
        return raw.reshape(n1, 1)
    return raw.T


def _ukf_weights(n: int, alpha: float, beta: float, kappa: float):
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


def ukf(model, time_s, Y, *, x0, P0, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
        progress: Callable[[str], None] | None = None, gate_z: float = GROSS_Z) -> FilterResult:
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
    """
    t, dt, Y, x0, P0, progress = _setup(model, time_s, Y, x0, P0, progress)
    for name, v in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise DataError(None, name, "a finite number", repr(v))
    if not alpha > 0:
        raise DataError(None, "alpha", "a positive number", repr(alpha))
    T, nx, nw, ny = t.size, model.nx, model.nw, model.ny
    na = nx + nw
    wm_a, wc_a, c_a = _ukf_weights(na, alpha, beta, kappa)
    wm_x, wc_x, c_x = _ukf_weights(nx, alpha, beta, kappa)
    n_a, n_x = 2 * na + 1, 2 * nx + 1
    # the C-compiled copies when the model has them (same functions, ~2x faster mapped)
    step_fn = getattr(model, "fast_step", model.step)
    output_fn = getattr(model, "fast_output", model.output)
    step = _Kernel(step_fn.map("ukf_step", "serial", n_a, [2, 3], []))  # dt and p shared by all points
    out = _Kernel(output_fn.map("ukf_output", "serial", n_x, [1], []))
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
    q2 = model.q**2
    R = np.diag(model.sigma**2)
    eye = np.eye(nx)
    frames = _Frames(Y)
    X, PP, Xp, PPp, nis, step_s = _alloc(T, nx)
    gated = np.zeros(T, dtype=bool)
    gate2 = float(gate_z) ** 2
    loglik = 0.0
    x, P = x0, P0
    Xp[0], PPp[0] = x0, P0
    report = Progress(progress, "ukf") if progress is not None else None
    clock = time.perf_counter
    sl_p, sl_m = slice(1, 1 + nx), slice(1 + na, 1 + na + nx)
    for k in range(T):
        t0 = clock()
        idx = frames.index(k)
        if idx is not None:
            Lp = _chol(P, "ukf", k)
            D = c_x * Lp.T  # rows: the scaled square-root columns
            Xy_in[0] = x
            Xy_in[1:1 + nx] = x + D
            Xy_in[1 + nx:] = x - D
            out()
            ym = wm_x @ Yy_out
            dY = Yy_out - ym
            dX = Xy_in - x
            dYw = dY.T * wc_x
            Pyy = dYw @ dY
            Pxy = (dX.T * wc_x) @ dY
            Hs = _potrs(Lp, Pxy, lower=1)[0].T  # P_xy^T P^-1 (P symmetric)
            Reff = R + (Pyy - Hs @ Pxy)
            x, P, e, nis_k, logdet = _masked_update(x, P, Y[k], ym, Hs, Reff, idx, eye, gate2)
            nis[k] = nis_k
            if not nis_k <= gate2 * e.size:
                gated[k] = True
            else:
                loglik -= 0.5 * (e.size * _LOG_2PI + logdet + nis_k)
        X[k] = x
        PP[k] = P
        if k < T - 1:
            dtk = dt[k]
            D = c_a * _chol(P, "ukf", k).T
            Xa_in[:] = x
            Xa_in[sl_p] += D
            Xa_in[sl_m] -= D
            np.multiply(Wunit, np.sqrt(q2 / dtk), out=Wa_in)
            dt_in[0] = dtk
            step()
            x = wm_a @ Xa_out
            if not math.isfinite(x.sum()):
                raise _diverged("ukf", k + 1, t[k + 1])
            d = Xa_out - x
            P = (d.T * wc_a) @ d
            P = 0.5 * (P + P.T)
            Xp[k + 1] = x
            PPp[k + 1] = P
        step_s[k] = clock() - t0
        if report is not None:
            report.update(k + 1, T)
    return FilterResult(t, X, PP, Xp, PPp, nis, float(loglik), "ukf", tuple(model.state_names), step_s, gated)


def rts_smoother(model, filtered: FilterResult, Y=None) -> FilterResult:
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
    lin = _Kernel(model.linearization)
    xin, win, dtin, pin = lin.raw_in
    xnext, At, Gt, yh, _ = lin.raw_out
    A = _as_matrix(At, nx, nx)
    G = _as_matrix(Gt, nx, model.nw)
    pin[:] = model.p
    win[:] = 0.0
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
