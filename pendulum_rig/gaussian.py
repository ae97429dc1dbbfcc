"""Gaussian measurement updates shared by the filters (:mod:`pendulum_rig.kalman`) and the MHE.

* :func:`joseph_update`: one Kalman update in Joseph form, missing channels
  dropped (the checked, user-facing form); :func:`joseph_step`: its core on
  the measured channels, with a gate on the normalised innovation.
* :func:`masked_update`, :func:`masked_nis`: the update and the normalised
  innovation squared of a frame's measured channels (the per-frame masks of
  :class:`pendulum_rig.kernels.Frames`).
* :func:`consider_update`, :func:`consider_predict`: the "consider"
  (Schmidt-Kalman) covariance of an estimator whose gain ignores the
  uncertainty of the model's parameters.
* :func:`logdet_chol`, :func:`as_matrix`: ``log det`` from a Cholesky factor,
  the matrix view of a compiled kernel's column-major storage.
* :data:`GROSS_Z`: the gate of a gross outlier, in std per coordinate.

Every update is in Joseph form, ``P+ = (I - K H) P (I - K H)^T + K R K^T``,
symmetrised, with one Cholesky factor of ``S`` (LAPACK) and no explicit
inverse: ``P`` stays symmetric positive definite in floating point.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf, dpotrs as _potrs

from .errors import DataError

__all__ = ["GROSS_Z", "LOG_2PI", "joseph_update", "joseph_step", "masked_update", "masked_nis", "consider_update",
           "consider_predict", "logdet_chol", "as_matrix"]

#: A frame whose innovation is beyond this many std per coordinate (``sqrt(nis / m)``) is a gross
#: outlier: treated as missing. A clean frame is beyond it with probability far below 1e-100.
GROSS_Z = 100.0

#: ``log(2 pi)``, of the Gaussian log-likelihood.
LOG_2PI = math.log(2.0 * math.pi)


def masked_update(x, P, y, y_pred, H, R, idx, eye, gate: float = math.inf):
    """:func:`joseph_step` on the channels ``idx`` measured in a frame.

    Parameters
    ----------
    x, P : ndarray (nx,), (nx, nx)
        The prior (predicted) mean and covariance.
    y, y_pred : ndarray (ny,)
        The frame's measurement (NaN = missing) and its prediction.
    H, R : ndarray (ny, nx), (ny, ny)
        Output Jacobian and measurement covariance, all channels.
    idx : True or ndarray
        The measured channels (:meth:`pendulum_rig.kernels.Frames.index`):
        ``True`` for all, else an index array (``None``, nothing measured, is
        the caller's to skip).
    eye : ndarray (nx, nx)
        The identity (passed in: no allocation per frame).
    gate : float, default inf
        A frame whose ``nis`` exceeds ``gate`` times its channel count (or is
        not finite) is not used: ``x`` and ``P`` come back unchanged (the
        caller tells by its ``nis``).

    Returns
    -------
    tuple
        ``(x+, P+, e, nis, logdet_S)`` with ``e`` the innovation on the measured channels.
    """
    if idx is True:
        e = y - y_pred
        out = joseph_step(x, P, e, H, R, eye, gate * e.size)
    else:
        e = y[idx] - y_pred[idx]
        out = joseph_step(x, P, e, H[idx], R[np.ix_(idx, idx)], eye, gate * e.size)
    return out[0], out[1], e, out[3], out[4]


def masked_nis(P, y, y_pred, H, R, idx) -> float:
    """The normalised innovation squared ``e^T (H P H^T + R)^-1 e`` of a frame's measured channels.

    Without an update; inf when ``S`` is not positive definite.

    Parameters
    ----------
    P, y, y_pred, H, R, idx
        As for :func:`masked_update`.
    """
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


def joseph_step(x, P, e, H, R, eye, gate: float = math.inf):
    """Joseph-form update on the measured channels only.

    One Cholesky factor of ``S`` (LAPACK ``dpotrf``: the positive-definiteness
    check and ``log det``) and one solve with it (``dpotrs``) for
    ``[K^T, S^-1 e]``; no explicit inverse. The raw LAPACK wrappers cost about
    1 us on these small matrices, against about 5-10 us for ``numpy.linalg``.

    Parameters
    ----------
    x, P : ndarray (nx,), (nx, nx)
        The prior mean and covariance.
    e : ndarray (m,)
        The innovation on the measured channels.
    H, R : ndarray (m, nx), (m, m)
        Their output Jacobian and measurement covariance.
    eye : ndarray (nx, nx)
        The identity.
    gate : float, default inf
        With ``nis > gate`` (or not finite) the update is skipped and ``x, P``
        are returned as given.

    Returns
    -------
    tuple
        ``(x+, P+, S, nis, logdet_S)``.

    Raises
    ------
    numpy.linalg.LinAlgError
        ``S`` is not positive definite.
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
        return x, P, S, float(e @ sol[:, nx]), logdet_chol(c)
    K = sol[:, :nx].T
    x = x + K @ e
    IKH = eye - K @ H
    P = IKH @ P @ IKH.T + (K @ R) @ K.T
    P = 0.5 * (P + P.T)
    nis = float(e @ sol[:, nx])
    return x, P, S, nis, logdet_chol(c)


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
        The measured channels (see :meth:`pendulum_rig.kernels.Frames.index`).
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
    """Prediction of :func:`consider_update`'s covariances: ``x+ = A x + F_p p + G w``.

    Parameters
    ----------
    A, Fp, G : ndarray (nx, nx), (nx, nc), (nx, nw)
        Jacobians of the step in the state, the considered parameters and the disturbance.
    Q : ndarray (nw,)
        The disturbance's variances over the interval.
    Pxx, Pxp, C
        As for :func:`consider_update`.

    Returns
    -------
    tuple
        The predicted ``(Pxx, Pxp)``.
    """
    APxp = A @ Pxp
    FpC = Fp @ C
    Pxx_new = A @ Pxx @ A.T + APxp @ Fp.T + Fp @ APxp.T + FpC @ Fp.T + (G * Q) @ G.T
    return 0.5 * (Pxx_new + Pxx_new.T), APxp + FpC


def logdet_chol(c) -> float:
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
    xn, Pn, S, _, _ = joseph_step(x, P, e, Hm, Rm, np.eye(nx))
    return xn, Pn, e, 0.5 * (S + S.T)


def as_matrix(raw: np.ndarray, n1: int, n2: int) -> np.ndarray:
    """The (n1, n2) matrix view of a kernel's column-major storage (no copy).

    Parameters
    ----------
    raw : ndarray
        A :class:`pendulum_rig.kernels.Kernel` buffer: shape ``(n1,)`` for a
        column vector, else ``(n2, n1)``.
    n1, n2 : int
        The matrix's shape.
    """
    if raw.ndim == 1:  # column vector storage (n1,) with n2 == 1
        return raw.reshape(n1, 1)
    return raw.T
