"""The arrival cost of the MHE's window: the prior of its first node, updated as the window slides.

The prior on the window's first node, ``1/2 |S (z_0 - zbar)|^2`` with
``S^T S = P^-1`` over ``z = (x, re-estimated parameters)``, is updated every
time the window slides by one EKF step of ``z`` linearised at the MHE's own
solution ("smoothed" linearisation point, Rao, Rawlings & Lee 2001; Kuehl et
al. 2011): the prior ``(zbar, P)`` of the outgoing frame is updated with that
frame's measurement (Joseph form, :func:`pendulum_rig.gaussian.masked_update`)
with ``h`` linearised at the window's estimate, then propagated through ``F``
linearised at ``(x_hat_0, w = 0)``: ``P <- F_a P_f F_a^T + Q_a``. On a linear
model with Gaussian noise the linearisation point does not matter, and this
arrival cost is exactly the Kalman filter's prediction.

With the Huber loss each update's ``R`` is inflated by the frame's IRLS
weight (:func:`huber_inflation`), so an outlier frame cannot pull the prior
either; :func:`sqrt_information` gives the window its ``S``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf, dtrtri as _trtri

from pendulum_rig.gaussian import as_matrix, masked_update
from pendulum_rig.kernels import Kernel, Linearization
from pendulum_rig.statespace import StateSpaceModel

__all__ = ["ArrivalCost", "huber_inflation", "sqrt_information"]


def huber_inflation(e: np.ndarray, sigma: np.ndarray, delta: float) -> float:
    """Factor on ``R`` that gives a quadratic update the pseudo-Huber loss's weight.

    The IRLS weight of ``rho(e) = d^2 (sqrt(1 + |e|^2/d^2) - 1)`` is
    ``rho'(|e|)/|e| = 1 / sqrt(1 + |e|^2/d^2)`` for the frame's normalised
    residual norm ``|e|``: the arrival-cost and covariance updates use
    ``R / weight``, so an outlier frame cannot pull the prior either.

    Parameters
    ----------
    e : ndarray (ny,)
        The frame's residual (NaN: a missing channel, left out).
    sigma : ndarray (ny,)
        The measurement noise std.
    delta : float
        The Huber threshold, in noise std.
    """
    z = e / sigma
    n2 = float(z @ z)
    if not math.isfinite(n2):                 # a missing channel (rare): drop it (3 us against 1 us)
        z = z[np.isfinite(z)]
        n2 = float(z @ z)
    return math.sqrt(1.0 + n2 / (delta * delta))


def sqrt_information(P: np.ndarray) -> np.ndarray:
    """``S = L^-1`` with ``P = L L^T``, so that ``S^T S = P^-1`` (LAPACK: ~2 us on 4 x 4)."""
    c, info = _potrf(P, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"arrival covariance not positive definite (dpotrf info {info})")
    S, info = _trtri(c, lower=1)
    return S


class ArrivalCost:
    """The prior ``(z, P)`` of the window's first node and its update as the window slides.

    Parameters
    ----------
    model : StateSpaceModel
    lin : Linearization
        The model's linearisation kernel (:func:`pendulum_rig.kernels.linearization_kernel`),
        shared with the estimator: :meth:`update` evaluates it at the outgoing frame.
    est : ndarray of int
        Entries of ``model.p`` re-estimated with the states (``z = (x, p[est])``).
    jac_p : Kernel or None
        ``model.parameter_jacobians`` (needed when ``est`` is not empty).
    x0, P0 : ndarray (nx,), (nx, nx)
        The prior of the first frame's state.
    prior_std, drift : sequence of float
        Per re-estimated parameter: its prior std around ``model.p`` and its
        random-walk std per sqrt(s).
    huber_delta : float or None
        The Huber threshold (noise std) of the loss; None for the quadratic loss.

    Attributes
    ----------
    z : ndarray (nx + ne,)
        The prior mean of the current window's first node (and parameters).
    P : ndarray (nx + ne, nx + ne)
        Its covariance.
    """

    def __init__(self, model: StateSpaceModel, lin: Linearization, est: np.ndarray, jac_p: Kernel | None, x0, P0,
                 prior_std=(), drift=(), huber_delta: float | None = None):
        nx, ne = model.nx, est.size
        na = nx + ne
        self.model, self.lin, self.est, self.jac_p = model, lin, est, jac_p
        self.z = np.concatenate([x0, model.p[est]])
        self.P = np.zeros((na, na))
        self.P[:nx, :nx] = P0
        self.P[nx:, nx:] = np.diag(np.asarray(prior_std) ** 2)
        self.R = np.diag(model.sigma**2)
        self.huber_delta = huber_delta
        self.eye = np.eye(na)
        self.Q = np.zeros((na, na))                   # process noise of the augmented state, per interval
        self.drift2 = np.asarray(drift, dtype=float) ** 2

    def update(self, y, idx, x_hat, p_hat, dt: float, Qd, y_hat_out) -> tuple[np.ndarray, np.ndarray]:
        """Slide by one frame: one EKF step of ``z = (x, parameters)`` linearised at the MHE's estimate.

        Measurement update of the prior with the outgoing frame ``y`` (Joseph
        form, ``h`` linearised at ``(x_hat, p_hat)``), then the prediction
        through ``F`` linearised at ``(x_hat, w = 0)``. With no re-estimated
        parameters ``z = x``.

        Parameters
        ----------
        y : ndarray (ny,)
            The outgoing frame's measurement (NaN = missing).
        idx : True, ndarray or None
            Its measured channels (:meth:`pendulum_rig.kernels.Frames.index`).
        x_hat, p_hat : ndarray (nx,), (np,)
            The window's estimate of the outgoing frame and the parameters.
        dt : float
            The interval to the next frame, s.
        Qd : ndarray (nw,)
            The disturbance's variances over it.
        y_hat_out : ndarray (ny,)
            Receives ``h(x_hat)`` (for the outlier test).

        Returns
        -------
        tuple
            The new ``(z, P)`` (also kept in :attr:`z`, :attr:`P`).
        """
        lin, est, zbar, Pbar = self.lin, self.est, self.z, self.P
        nx = x_hat.size
        lin.x[:] = x_hat
        lin.dt[0] = dt
        lin.evaluate()
        x_next, A, G, y_hat, H = lin.x_next, lin.A, lin.G, lin.y, lin.H
        y_hat_out[:] = y_hat
        F_a = self.eye.copy()
        F_a[:nx, :nx] = A
        H_a = H
        if est.size:
            m, jac_p = self.model, self.jac_p
            assert jac_p is not None  # (made when parameters are re-estimated)
            jx, jw, jdt, jp = jac_p.raw_in
            jx[:] = x_hat
            jw[:] = 0.0
            jdt[0] = dt
            jp[:] = p_hat
            jac_p()
            F_a[:nx, nx:] = as_matrix(jac_p.raw_out[0], nx, m.np)[:, est]
            H_a = np.hstack([H, as_matrix(jac_p.raw_out[1], m.ny, m.np)[:, est]])
        z_hat = np.concatenate([x_hat, p_hat[est]])
        if idx is None:
            z_f, P_f = zbar, Pbar
        else:
            y_lin = y_hat + H_a @ (zbar - z_hat)
            R = self.R
            if self.huber_delta is not None:
                R = R * huber_inflation(y - y_hat, self.model.sigma, self.huber_delta)
            z_f, P_f, _, _, _ = masked_update(zbar, Pbar, y, y_lin, H_a, R, idx, self.eye)
        z_next = np.concatenate([x_next + F_a[:nx] @ (z_f - z_hat), z_f[nx:]])
        Qa = self.Q
        Qa[:nx, :nx] = (G * Qd) @ G.T
        Qa[nx:, nx:] = np.diag(self.drift2 * dt)
        P_next = F_a @ P_f @ F_a.T + Qa
        self.z, self.P = z_next, 0.5 * (P_next + P_next.T)
        return self.z, self.P
