"""The joint fit's start: each trial's states from its markers (inverse kinematics, smoothed differences).

Per frame, the coordinates ``q`` minimise ``|y(q, p_guess) - y_data|^2`` over
the frame's tracked marker coordinates by a few Gauss-Newton steps,
warm-started from the previous frame's ``q`` (the first frame's from the
coordinates' ``initial``): an angle is followed continuously through its
turns. A frame where the markers do not determine ``q`` (too few tracked
coordinates, or the IK Jacobian singular: its smallest singular value below
1e-8 of its largest) takes the previous frame's ``q``. The velocities are the
central differences (:func:`numpy.gradient`) of ``q`` smoothed lightly by a
Savitzky-Golay filter (cubic, a window of about 50 ms, at least 5 and at most
21 samples): the noise of a raw difference, ``sqrt(2) sigma / dt``, would
start the nodes far from any trajectory at a high rate.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.signal import savgol_filter

from pendulum_rig.usermodel import UserModel

__all__ = ["initial_states"]

_IK_ITER = 20          # Gauss-Newton steps per frame at most (a warm start needs 2-3)
_IK_TOL = 1e-10        # relative step size that ends a frame's iteration
_SINGULAR = 1e-8       # smallest/largest singular value of the IK Jacobian below which q is not determined


def _ik_function(model: UserModel) -> ca.Function:
    """``ik(q, p) -> (y, dy/dq)``: the markers of the coordinates at rest (state order)."""
    n = model.n_dof
    q = ca.SX.sym("q", n)
    p = ca.SX.sym("p", len(model.parameters))
    x = ca.vertcat(*[v for i in range(n) for v in (q[i], ca.SX(0))])
    y = model.marker_function()(x, p)
    return ca.Function("user_ik", [q, p], [y, ca.jacobian(y, q)])


def _frame(ik: ca.Function, q: np.ndarray, p: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    """One frame's ``q`` from the start `q`; None when the frame's markers do not determine it."""
    seen = np.isfinite(y)
    if seen.sum() < q.size:
        return None
    for _ in range(_IK_ITER):
        yv, J = (np.asarray(v, dtype=float) for v in ik(q, p))
        r, Js = (yv.ravel() - y)[seen], J[seen]
        U, s, Vt = np.linalg.svd(Js, full_matrices=False)
        if not (np.all(np.isfinite(s)) and s[-1] > _SINGULAR * s[0]):
            return None
        dq = -(Vt.T @ ((U.T @ r) / s))
        q = q + dq
        if np.linalg.norm(dq) <= _IK_TOL * (1.0 + np.linalg.norm(q)):
            break
    return q


def initial_states(model: UserModel, time_s: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """A trial's states (T, 2 n) from its markers `Y` (T, 3 n_markers) mm, NaN where missing (module docstring)."""
    ik = _ik_function(model)
    p = model.guess
    coords = model.state_coordinates
    q = np.array([c.initial for c in coords], dtype=float)
    Q = np.empty((time_s.size, q.size))
    for k in range(time_s.size):
        got = _frame(ik, q, p, Y[k])
        if got is not None and np.all(np.isfinite(got)):
            q = got
        Q[k] = q
    T = time_s.size
    dt = float(np.median(np.diff(time_s)))
    window = min(21, max(5, 2 * int(round(0.025 / dt)) + 1))
    if T > window:
        Qs = savgol_filter(Q, window, 3, axis=0)
    else:
        Qs = Q
    V = np.gradient(Qs, time_s, axis=0) if T > 1 else np.zeros_like(Q)
    X = np.empty((T, 2 * q.size))
    X[:, 0::2] = Q
    X[:, 1::2] = V
    return X
