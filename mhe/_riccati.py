"""One Gauss-Newton step of the window NLP solved by its structure: a Kalman / RTS recursion over the window.

The Gauss-Newton QP of the window (:mod:`mhe.window`, in its scaled variables
``x_k = xnom_k + xsc z_k``, ``w_k = wsd_k v_k``) is

    min  1/2 |S (x_0 - xbar) + S D dz_0|^2 + 1/2 sum_k |v_k + dv_k|^2
         + sum_k [1/2 dz_k' C_k' W_k C_k dz_k + (C_k' wt_k e_k)' dz_k]
    s.t. dz_{k+1} = At_k dz_k + Bt_k dv_k + g_k

with ``D = diag(xsc)``, ``At_k = D^-1 A_k D``, ``Bt_k = D^-1 G_k diag(wsd_k)``,
the defects ``g_k``, the measurement residuals ``e_k = M_k (y_k - h(x_k)) / sigma``
and their Jacobian ``C_k = -diag(M_k / sigma) H_k D``. ``W_k`` and ``wt_k`` are
the loss's curvature and weight (quadratic: ``I`` and 1; pseudo-Huber: the
generalised Gauss-Newton curvature of :meth:`mhe.window.WindowProblem._huber_gauss_newton`).

This is a linear-Gaussian smoothing problem: ``dz_0 ~ N(-D^-1 (x_0 - xbar),
D^-1 Pbar D^-1)`` (``S^T S = Pbar^-1``), ``dv_k ~ N(-v_k, I)``, and at each node a
pseudo-measurement ``C_k dz_k = yt_k`` with noise covariance ``W_k^-1``, where
``yt_k = -W_k^-1 wt_k e_k`` (so that its information and gradient are the QP's).
Its solution is exactly the QP's (no approximation): a Kalman filter forward
over the window, then the Rauch-Tung-Striebel smoother backward, with the
disturbances' smoothed means ``dv_k = -v_k + Bt_k' Pp_{k+1}^-1 (ms_{k+1} - mp_{k+1})``.
The cost is linear in the window length (``N`` stages of 4 x 4 algebra)
instead of the general sparse QR of the whole KKT system, and the stages are
one CasADi function each, ``mapaccum``-ed over the window, so the generated
code does not grow with ``N``.

For the pseudo-Huber loss, with ``n2 = |e|^2``, ``sq = sqrt(1 + n2/d^2)``,
``wt = 1/sq`` and ``W = wt (I - gam e e')^2`` (``gam`` as in the window's
Hessian, 0 beyond ``1.5 d``): ``W^-1 = sq (I + (2c + c^2 n2) e e')`` and
``yt = -(1 + c n2)^2 e`` with ``c = gam / wt = 1 / (d^2 (1 + sq))`` (0 beyond
``1.5 d``), from ``gam n2 = 1 - wt``.
"""

from __future__ import annotations

import casadi as ca

__all__ = ["chol", "chol_solve", "gauss_newton_step", "linearizations"]


def chol(A: ca.SX) -> ca.SX:
    """Lower Cholesky factor of a small symmetric positive definite SX matrix (unrolled)."""
    n = A.shape[0]
    L = [[ca.SX(0)] * n for _ in range(n)]
    for j in range(n):
        s = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        L[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / L[j][j]
    return ca.blockcat([[L[i][j] for j in range(n)] for i in range(n)])


def chol_solve(L: ca.SX, B: ca.SX) -> ca.SX:
    """``(L L')^-1 B`` by forward and back substitution (L from :func:`chol`)."""
    n, m = L.shape[0], B.shape[1]
    cols = []
    for c in range(m):
        y = [None] * n
        for i in range(n):
            y[i] = (B[i, c] - sum((L[i, k] * y[k] for k in range(i)), ca.SX(0))) / L[i, i]
        x = [None] * n
        for i in reversed(range(n)):
            x[i] = (y[i] - sum((L[k, i] * x[k] for k in range(i + 1, n)), ca.SX(0))) / L[i, i]
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols)


def _measurement(ny: int, nx: int, huber_delta: float | None) -> ca.Function:
    """Per node: ``(e, H, M, xsc, sigma) -> (C, W^-1, yt)``: the pseudo-measurement of the module docstring."""
    e = ca.SX.sym("e", ny)
    H = ca.SX.sym("H", ny, nx)
    M = ca.SX.sym("M", ny)
    xsc = ca.SX.sym("xsc", nx)
    sigma = ca.SX.sym("sigma", ny)
    C = -((M / sigma) @ xsc.T) * H
    if huber_delta is None:
        Winv, yt = ca.SX.eye(ny), -e
    else:
        d2 = huber_delta**2
        n2 = ca.sumsqr(e)
        sq = ca.sqrt(1.0 + n2 / d2)
        c = ca.if_else(n2 <= (1.5**2) * d2, 1.0 / (d2 * (1.0 + sq)), 0.0)
        Winv = sq * (ca.SX.eye(ny) + (2.0 * c + c * c * n2) * (e @ e.T))
        yt = -((1.0 + c * n2) ** 2) * e
    return ca.Function("mhe_meas", [e, H, M, xsc, sigma], [C, Winv, yt])


def linearizations(model) -> tuple[ca.Function, ca.Function]:
    """``stepjac(x, w, dt, p) -> (x_next, A, G)`` and ``outjac(x, p) -> (y, H)`` of the model, SX.

    The Jacobians are taken in reverse mode (one sweep per state: 4 against 6 forward
    sweeps over the RK4 step; measured 2.9 against 6.2 us per node compiled on the rig model).
    """
    nx, nw, npar = model.nx, model.nw, model.np
    x = ca.SX.sym("x", nx)
    w = ca.SX.sym("w", nw)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", npar)
    xn = model.step(x, w, dt, p)
    J = ca.jtimes(xn, ca.vertcat(x, w), ca.SX.eye(nx), True).T
    y = model.output(x, p)
    Jy = ca.jtimes(y, x, ca.SX.eye(model.ny), True).T
    # common subexpressions eliminated: 4 % fewer instructions
    return (ca.Function("mhe_stepjac", [x, w, dt, p], [xn, J[:, :nx], J[:, nx:]], {"cse": True}),
            ca.Function("mhe_outjac", [x, p], [y, Jy], {"cse": True}))


def _update(m, P, C, Winv, yt):
    """Kalman update of ``N(m, P)`` with ``C z = yt + N(0, W^-1)``."""
    CP = C @ P
    S = CP @ C.T + Winv
    L = chol(S)
    Kt = chol_solve(L, CP)                          # K' = S^-1 C P
    m_new = m + Kt.T @ (yt - C @ m)
    P_new = P - CP.T @ Kt
    return m_new, 0.5 * (P_new + P_new.T)


def _first(nx: int, ny: int) -> ca.Function:
    """Node 0: the prior of ``dz_0`` updated with its measurement."""
    m = ca.SX.sym("m", nx)
    P = ca.SX.sym("P", nx, nx)
    C = ca.SX.sym("C", ny, nx)
    Winv = ca.SX.sym("Winv", ny, ny)
    yt = ca.SX.sym("yt", ny)
    return ca.Function("mhe_first", [m, P, C, Winv, yt], list(_update(m, P, C, Winv, yt)))


def _forward(nx: int, nw: int, ny: int) -> ca.Function:
    """Stage k -> k+1 of the forward (Kalman) pass: predict through the linearised defect, update."""
    mf = ca.SX.sym("mf", nx)
    Pf = ca.SX.sym("Pf", nx, nx)
    A = ca.SX.sym("A", nx, nx)
    G = ca.SX.sym("G", nx, nw)
    wsd = ca.SX.sym("wsd", nw)
    xsc = ca.SX.sym("xsc", nx)
    g = ca.SX.sym("g", nx)
    v = ca.SX.sym("v", nw)
    C = ca.SX.sym("C", ny, nx)
    Winv = ca.SX.sym("Winv", ny, ny)
    yt = ca.SX.sym("yt", ny)
    At = A * ((1.0 / xsc) @ xsc.T)
    Bt = G * ((1.0 / xsc) @ wsd.T)
    mp = At @ mf - Bt @ v + g
    Pp = At @ Pf @ At.T + Bt @ Bt.T
    Pp = 0.5 * (Pp + Pp.T)
    m_new, P_new = _update(mp, Pp, C, Winv, yt)
    return ca.Function("mhe_fwd", [mf, Pf, A, G, wsd, xsc, g, v, C, Winv, yt], [m_new, P_new, mp, Pp, At, Bt])


def _backward(nx: int, nw: int) -> ca.Function:
    """Stage k+1 -> k of the backward (RTS) pass, with the smoothed disturbance of stage k."""
    ms = ca.SX.sym("ms", nx)
    mf = ca.SX.sym("mf", nx)
    Pf = ca.SX.sym("Pf", nx, nx)
    At = ca.SX.sym("At", nx, nx)
    Bt = ca.SX.sym("Bt", nx, nw)
    v = ca.SX.sym("v", nw)
    mp = ca.SX.sym("mp", nx)
    Pp = ca.SX.sym("Pp", nx, nx)
    r = chol_solve(chol(Pp), ms - mp)
    return ca.Function("mhe_bwd", [ms, mf, Pf, At, Bt, v, mp, Pp], [mf + Pf @ (At.T @ r), -v + Bt.T @ r])


def _blocks_reversed(X: ca.MX, n_blocks: int, width: int) -> ca.MX:
    cols = [j for k in reversed(range(n_blocks)) for j in range(k * width, (k + 1) * width)]
    return X[:, cols]


def gauss_newton_step(model, N: int, *, huber_delta: float | None, linearized=None) -> ca.Function:
    """One structured Gauss-Newton step of the window NLP (see the module docstring).

    Parameters
    ----------
    model : StateSpaceModel
        Its SX ``step`` and ``output`` are inlined (the generated code is one file).
    N : int
        Nodes in the window.
    huber_delta : float or None, keyword-only
        The pseudo-Huber threshold (noise std); None for the quadratic loss.
    linearized : tuple, optional, keyword-only
        :func:`linearizations` of the model, when the caller has them (one copy in the code).

    Returns
    -------
    casadi.Function
        ``gn(Z, V, Y, M, DT, xnom, xsc, xbar, Pbar, p, wsd, sigma) -> (Z_next, V_next, step_inf)``;
        shapes ``Z, xnom`` (nx, N), ``V, wsd`` (nw, N-1), ``Y, M`` (ny, N), ``DT`` (1, N-1),
        ``xsc, xbar`` (nx,), ``Pbar`` (nx, nx) the arrival covariance, ``p`` (np,), ``sigma`` (ny,)
        the marker noise (every calibration-dependent value is an input: one compiled copy serves
        every calibration of a model). ``step_inf``
        is the largest step of the scaled variables (the window's convergence test).
    """
    nx, nw, ny, npar = model.nx, model.nw, model.ny, model.np
    stepjac, outjac = linearized if linearized is not None else linearizations(model)
    meas = _measurement(ny, nx, huber_delta)
    fwd, bwd = _forward(nx, nw, ny), _backward(nx, nw)

    Z = ca.MX.sym("Z", nx, N)
    V = ca.MX.sym("V", nw, N - 1)
    Y = ca.MX.sym("Y", ny, N)
    M = ca.MX.sym("M", ny, N)
    DT = ca.MX.sym("DT", 1, N - 1)
    xnom = ca.MX.sym("xnom", nx, N)
    xsc = ca.MX.sym("xsc", nx)
    xbar = ca.MX.sym("xbar", nx)
    Pbar = ca.MX.sym("Pbar", nx, nx)
    pp = ca.MX.sym("p", npar)
    wsd = ca.MX.sym("wsd", nw, N - 1)
    sigma = ca.MX.sym("sigma", ny)
    X = xnom + ca.repmat(xsc, 1, N) * Z
    Xn, A, G = stepjac.map(N - 1)(X[:, :-1], wsd * V, DT, pp)
    Hy, H = outjac.map(N)(X, pp)
    g = (Xn - X[:, 1:]) / ca.repmat(xsc, 1, N - 1)
    E = M * (Y - Hy) / ca.repmat(sigma, 1, N)
    C, Winv, yt = meas.map(N)(E, H, M, xsc, sigma)
    # the prior of dz_0, then its measurement
    m0 = -(X[:, 0] - xbar) / xsc
    P0 = Pbar * ((1.0 / xsc) @ (1.0 / xsc).T)
    mf0, Pf0 = _first(nx, ny)(m0, P0, C[:, :nx], Winv[:, :ny], yt[:, 0])
    mf, Pf, mp, Pp, At, Bt = fwd.mapaccum("mhe_forward", N - 1, 2, {})(
        mf0, Pf0, A, G, wsd, ca.repmat(xsc, 1, N - 1), g, V, C[:, nx:], Winv[:, ny:], yt[:, 1:])
    mf_all = ca.horzcat(mf0, mf)                      # (nx, N)
    Pf_prev = ca.horzcat(Pf0, Pf[:, : nx * (N - 2)])  # Pf_0 .. Pf_{N-2}
    n1 = N - 1
    ms, dVr = bwd.mapaccum("mhe_backward", n1, 1, {})(mf[:, -1], _blocks_reversed(mf_all[:, :-1], n1, 1),
                               _blocks_reversed(Pf_prev, n1, nx), _blocks_reversed(At, n1, nx),
                               _blocks_reversed(Bt, n1, nw), _blocks_reversed(V, n1, 1),
                               _blocks_reversed(mp, n1, 1), _blocks_reversed(Pp, n1, nx))
    dZ = ca.horzcat(_blocks_reversed(ms, n1, 1), mf[:, -1])
    dV = _blocks_reversed(dVr, n1, 1)
    step = ca.fmax(ca.norm_inf(dZ), ca.norm_inf(dV))
    return ca.Function("mhe_gn", [Z, V, Y, M, DT, xnom, xsc, xbar, Pbar, pp, wsd, sigma], [Z + dZ, V + dV, step],
                       ["Z", "V", "Y", "M", "DT", "xnom", "xsc", "xbar", "Pbar", "p", "wsd", "sigma"],
                       ["Z_next", "V_next", "step_inf"])
