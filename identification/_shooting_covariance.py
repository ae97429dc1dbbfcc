"""The joint fit's solution and its uncertainty.

The part of :class:`identification.shooting.ShootingProblem` that turns the
solved variables into a :class:`~identification._shooting_types.ShootingSolution`
(:class:`_ShootingCovariance`, a mixin): the bias correction applied (the
damping kept at or above zero), the residual RMS per channel, the parameters
on a bound, and the covariance. At the solution, the condensed system is the
Gauss-Newton information matrix of the parameters, the geometry and each
trial's initial state (the shooting nodes eliminated through the continuity
constraints); its inverse is scaled by the residual variance. Parameters on a
bound are held there and reported as such, with no variance. The derived
quantities' covariance follows by the delta method.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from pendulum_rig import GEOMETRY_NAMES, PARAMETER_NAMES, DataError, Geometry, NondimensionalParameters, RodGeometry
from pendulum_rig.errors import FitError
from pendulum_rig.status import Outcome, Status

from ._shooting_types import ShootingSolution
from ._condensed import STATUS_NON_FINITE
from ._shooting_nlp import _ShootingNLP


class _ShootingCovariance(_ShootingNLP):  # (a base for the type checker; the MRO is ShootingProblem's)
    """The solution and its covariance of :class:`~identification.shooting.ShootingProblem`."""

    def _solution(self, x, data, lbx, ubx, status, success, iters, cost, wall, stages, uncertainty,
                  bias=None, bias_status: Status = Status(Outcome.NOT_RUN, solver="bias correction")):
        x = np.clip(x, lbx, ubx)
        n_obs = data["n_obs"]
        out = self._unpack(x)
        p_fit = out[0]
        p = model_p = NondimensionalParameters.from_vector(p_fit)
        g_fit = out[1]
        rod_fit = out[2:]
        if bias is not None:
            try:
                p = NondimensionalParameters.from_vector(_corrected(p_fit, bias[0], self.free))
                # the geometry is kinematics, not model: its corrected value is what the estimators use
                g_fit = g_fit - bias[1]
                rod_fit = [r - b for r, b in zip(rod_fit, bias[2:], strict=True)]
            except DataError as exc:
                bias = None
                bias_status = Status(Outcome.FAILED, solver="bias correction",
                                     detail=f"correction left the valid range ({exc.field}): not applied")
        geometry = Geometry.from_vector(g_fit) if any(lay["trial"].kind != "slider" for lay in self.layout) else None
        rods = {name: RodGeometry(origin_mm=tuple(v[:3]), yaw_rad=float(v[3])) for name, v in zip(self._rod_names,
                                                                                                 rod_fit, strict=True)}
        states = {lay["trial"].name: self._nodes(x, lay) for lay in self.layout}
        # the condensed system at the solution: the last stage's own when it was solved there, else built now
        if self._cache is not None and self._cache[1] == data["key"] and np.array_equal(self._cache[0], x):
            system = self._cache[2]
        else:
            system = self.linearise(x, data["eps"])
        if system is None:
            raise FitError(STATUS_NON_FINITE, iters, cost, float("nan"), stage="covariance",
                              solver="Gauss-Newton")
        lin = system.lin
        e2 = sum(float(np.sum(t.e * t.e)) for t in lin.trials)
        dof = max(n_obs - (self.nV - self.ng), 1)
        s2 = e2 / dof
        sigma_mm = self.sigma0 * math.sqrt(s2)
        # per-trial, per-channel residual RMS (mm)
        res_rms = {}
        for lay, t, d in zip(self.layout, lin.trials, data["trials"], strict=True):
            for c, key in enumerate(lay["channels"]):
                seg = t.e[:, 3 * c:3 * c + 3] * self.sigma0
                m = d["M"][3 * c:3 * c + 3].T > 0
                res_rms[f"{lay['trial'].name}.{key}"] = float(np.sqrt(np.mean(seg[m] ** 2)))
        at_bounds = {}
        for i, name in enumerate(self.free):
            if np.isfinite(lbx[i]) and x[i] - lbx[i] < 1e-6:
                at_bounds[name] = "at lower bound"
            elif np.isfinite(ubx[i]) and ubx[i] - x[i] < 1e-6:
                at_bounds[name] = "at upper bound"
        cov_p = cov_d = corr = cov_pg = None
        if uncertainty and success:
            held = [i for i, n in enumerate(self.free) if n in at_bounds]
            cov_h = self._covariance(system.H, s2, held, _inflation(system, s2, held))
            if cov_h is not None:
                T = self._head(x[:self.n_head])[1].full()[:, :self._n_s]
                # (parameters, geometry) from their scaled variables: p = p(s), g = g_ref + g_scale sg
                n_s = self._n_s
                Jh = np.zeros((len(PARAMETER_NAMES) + len(GEOMETRY_NAMES), cov_h.shape[0]))
                Jh[:len(PARAMETER_NAMES), :n_s] = T
                for j, i in enumerate(self.g_free):
                    Jh[len(PARAMETER_NAMES) + i, n_s + j] = self.g_scale[i]
                cov_pg = Jh @ cov_h @ Jh.T
                cov_s = cov_h[:n_s, :n_s]
                cov_p = T @ cov_s @ T.T
                sd = np.sqrt(np.maximum(np.diag(cov_s), 0))
                with np.errstate(invalid="ignore", divide="ignore"):
                    corr = cov_s / np.outer(sd, sd)
                cov_d = _derived_covariance(p, cov_p)
        return ShootingSolution(parameters=p, geometry=geometry, rods=rods, states=states, status=status,
                                success=success, iterations=iters, cost=cost, wall_s=wall, stages=tuple(stages),
                                cov_params=cov_p, cov_derived=cov_d, free_names=self.free, correlation=corr,
                                cov_model=cov_pg,
                                sigma_mm=sigma_mm, at_bounds=at_bounds, residual_rms_mm=res_rms,
                                n_observations=n_obs, model_parameters=model_p,
                                bias=None if bias is None else bias[0],
                                geometry_bias=None if bias is None else bias[1], bias_status=bias_status)

    def _covariance(self, H: np.ndarray, s2: float, held: list[int],
                    inflation: np.ndarray | None = None) -> np.ndarray | None:
        """Covariance of the free parameters' and the geometry's variables from the condensed system.

        ``H`` (:attr:`identification._condensed.Condensed.H`) is the
        Gauss-Newton information of ``theta`` = the head and each trial's
        initial state, the other nodes eliminated through the continuity
        constraints (``dX_dep / dtheta = -A_dep^{-1} A_free``): ``H = J_r^T
        J_r`` with ``J_r = J_free + J_dep dX_dep/dtheta``, so the covariance
        is ``s^2 H^-1``. Parameters on a bound are held (dropped from
        ``theta``) and get no variance.
        """
        keep = [i for i in range(H.shape[0]) if i not in set(held)]
        try:
            cov_all = np.linalg.inv(H[np.ix_(keep, keep)]) * s2
        except np.linalg.LinAlgError:
            return None
        if inflation is not None:
            # the variances of the sandwich where they are larger, the correlations kept
            f = np.sqrt(inflation[keep])
            cov_all = cov_all * np.outer(f, f)
        if not np.all(np.isfinite(cov_all)):
            return None
        n = self._n_s + len(self.g_free)   # the parameters' and the swing-plane geometry's variables
        cov = np.zeros((n, n))
        rows = [keep.index(i) if i in keep else None for i in range(n)]
        for a, ra in enumerate(rows):
            for b, rb in enumerate(rows):
                if ra is not None and rb is not None:
                    cov[a, b] = cov_all[ra, rb]
        return 0.5 * (cov + cov.T)


def score_covariance(system) -> np.ndarray:
    """``S``, the covariance of the condensed system's score by overlapping batch means (:func:`_inflation`).

    Per trial (``system.cols[j]`` its columns of ``u``, ``system.scores(j)`` its per-node scores,
    shape (N, len(cols))) the score summed over every run of ``w = ceil(sqrt(N))`` nodes, scaled to N
    nodes; shape of ``system.H``. Also the user-model fit's (:mod:`identification._user_fit_stats`).
    """
    S = np.zeros_like(system.H)
    for j, cols in enumerate(system.cols):
        sc = system.scores(j)
        n = sc.shape[0]
        w = max(1, min(math.ceil(math.sqrt(n)), n))
        c = np.vstack([np.zeros((1, sc.shape[1])), np.cumsum(sc, axis=0)])
        windows = c[w:] - c[:-w]                       # the score summed over each run of w nodes
        S[np.ix_(cols, cols)] += windows.T @ windows * (n / (w * windows.shape[0]))
    return S


def _inflation(system, s2: float, held: list[int]) -> np.ndarray | None:
    """Per variable of ``u``, how much the sandwich variance exceeds the Gauss-Newton one (>= 1).

    ``s^2 H^-1`` assumes residuals independent in time. Where the model
    differs from the rig (stick-slip against the smoothed friction, an
    unmodelled mode), they are not: the residuals of neighbouring frames move
    together, the information is smaller than ``H`` counts and the
    parameters it informs are overconfident (on a heavy-friction rig ``mu`` 7.8
    std off). The sandwich ``H^-1 S H^-1`` takes ``S``, the covariance of the
    score ``b = sum_k R_k^T e_k``, from the scores themselves by overlapping
    batch means (window ``ceil(sqrt(N))`` nodes per trial, the priors' part as
    it is): it equals ``s^2 H^-1`` for independent residuals and grows with
    their correlation. None when ``H`` is singular.
    """
    H = system.H
    keep = [i for i in range(H.shape[0]) if i not in set(held)]
    try:
        Hinv = np.linalg.inv(H[np.ix_(keep, keep)])
    except np.linalg.LinAlgError:
        return None
    S = score_covariance(system)
    lin = system.lin
    if lin.prior_r.size:
        S[:lin.n_head, :lin.n_head] += s2 * (lin.prior_J.T @ lin.prior_J)
    V = Hinv @ S[np.ix_(keep, keep)] @ Hinv
    ratio = np.ones(H.shape[0])
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.diag(V) / (s2 * np.diag(Hinv))
    ratio[keep] = np.where(np.isfinite(r), np.maximum(r, 1.0), 1.0)
    return ratio


def _corrected(p_fit: np.ndarray, bias: np.ndarray, free) -> np.ndarray:
    """``p_fit - bias``, the damping parameters kept at or above zero (their physical bound)."""
    out = p_fit - bias
    for name in ("delta1", "delta2", "eta", "mu"):
        i = PARAMETER_NAMES.index(name)
        out[i] = max(out[i], 0.0)
    return out


def _derived_covariance(p: NondimensionalParameters, cov_p: np.ndarray) -> np.ndarray:
    """Delta-method covariance of (zeta_theta, zeta_q, omega_q/omega_theta, Omega_r)."""
    v = ca.SX.sym("v", len(PARAMETER_NAMES))
    P = {n: v[i] for i, n in enumerate(PARAMETER_NAMES)}
    ratio = ca.sqrt(P["beta"] * P["gamma"] / P["alpha"])
    d = ca.vertcat(P["delta1"] / 2, P["eta"] / (2 * ratio), ratio, ratio * P["omega_s"])
    D = np.asarray(ca.Function("d", [v], [ca.jacobian(d, v)])(p.to_vector()))
    return D @ cov_p @ D.T
