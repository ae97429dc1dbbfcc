"""Solving the joint fit of a user model: the eps continuation, the noise level, the covariance, the intervals.

:func:`run_fit` runs the continuation on the friction smoothing ``eps`` (each
stage warm-started from the last; one stage at the last ``eps`` for a model
without Coulomb terms, whose equations do not read it) at a first noise level,
estimates the noise per marker coordinate from the residuals (their RMS over
every trial), and refits once at the last ``eps`` with it, as the rig's fit
does. Each stage is the condensed Gauss-Newton iteration of
:func:`identification._condensed.solve_stage`. :func:`uncertainty` gives the
covariance, the identifiability warnings and the 95 % intervals
(:mod:`identification._user_fit_stats`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from pendulum_rig.status import Status

from ._condensed import StageResult, solve_stage
from ._user_fit_problem import UserProblem
from ._user_fit_stats import covariance, identifiability, inflation, information, profile_end

__all__ = ["run_fit", "uncertainty", "FitRun", "Uncertainty", "estimate_sigma"]

log = logging.getLogger(__name__)

#: The noise level of the first pass, mm (a quadratic loss's optimum does not depend on it).
SIGMA0_MM = 1.0
#: Smallest noise level, mm: noise-free data would make the residuals' units infinite.
_SIGMA_FLOOR_MM = 1e-6
#: Gauss-Newton iterations of one profile-likelihood refit (it starts at the optimum, one parameter moved).
_PROFILE_ITER = 8


@dataclass
class FitRun:
    """The outcome of :func:`run_fit`: the last iterate, its stage, the iterations and the stages' statuses."""

    x: np.ndarray
    last: StageResult
    iterations: int
    status: Status
    notes: list[str] = field(default_factory=list)


def estimate_sigma(problem: UserProblem, x: np.ndarray) -> np.ndarray:
    """The noise per marker coordinate (ny,) mm: the residuals' RMS over every trial (floored at 1e-6 mm)."""
    R = np.vstack(problem.residual_mm(x))
    n = np.sum(np.isfinite(R), axis=0)
    ms = np.nansum(R * R, axis=0) / np.maximum(n, 1)
    sigma = np.sqrt(ms)
    # a coordinate never tracked, or constant in the model (a planar model's y): the others' level
    fill = float(np.sqrt(np.nanmean(R * R))) if np.any(np.isfinite(R)) else SIGMA0_MM
    sigma = np.where((n > 0) & (sigma > 0), sigma, max(fill, _SIGMA_FLOOR_MM))
    return np.maximum(sigma, _SIGMA_FLOOR_MM)


def _stage(problem: UserProblem, x: np.ndarray, opts: Any, say: Callable[[str], None], label: str,
           lo: np.ndarray | None = None, hi: np.ndarray | None = None, max_iter: int | None = None) -> StageResult:
    lo = problem.lo if lo is None else lo
    hi = problem.hi if hi is None else hi

    def report(it: int, cost: float, inf: float, extra: str) -> None:
        say(f"  {label} iter {it:3d}  cost {cost:14.6e}  infeasibility {inf:9.2e}  {extra}")

    return solve_stage(x, linearise=problem.linearise, evaluate=problem.evaluate, apply_step=problem.stepper(lo, hi),
                       lo=lo, hi=hi, max_iter=opts.max_iter if max_iter is None else max_iter,
                       step_tol=opts.step_tol, constr_tol=opts.constr_tol,
                       report=report if max_iter is None else None,
                       acceptable=(15, 10.0 * opts.step_tol, 100.0 * opts.constr_tol))


def run_fit(problem: UserProblem, x0: np.ndarray, schedule: tuple[float, ...], opts: Any,
            steps: Any) -> FitRun:
    """The eps continuation at the first noise level, the noise estimated, the refit at the last eps."""
    problem.sigma = np.full(problem.ny, SIGMA0_MM)
    problem.delta = opts.huber_delta if opts.loss == "huber" else None
    x, total, notes = x0, 0, []
    res: StageResult | None = None
    for eps in schedule:
        label = f"eps {eps:g}"
        steps.step(label)
        problem.eps = eps
        res = solve_stage_logged(problem, x, opts, steps, label)
        total += res.iterations
        if not res.success:
            notes.append(f"the stage at eps = {eps:g} did not converge ({res.status})")
            return FitRun(res.x, res, total, res.status, notes)
        x = res.x
    steps.step("noise")
    problem.sigma = estimate_sigma(problem, x)
    steps.say("  noise " + ", ".join(f"{s:.3g}" for s in problem.sigma) + " mm")
    res = solve_stage_logged(problem, x, opts, steps, f"eps {schedule[-1]:g} (noise estimated)")
    total += res.iterations
    if not res.success:
        notes.append(f"the refit at the estimated noise did not converge ({res.status})")
    return FitRun(res.x, res, total, res.status, notes)


def solve_stage_logged(problem: UserProblem, x: np.ndarray, opts: Any, steps: Any, label: str) -> StageResult:
    """One stage, its iterations through `steps`, its end logged."""
    res = _stage(problem, x, opts, steps.say, label)
    steps.say(f"  {label}: {res.status.message} after {res.iterations} iterations, cost {res.cost:.6e}")
    return res


@dataclass
class Uncertainty:
    """The fitted parameters' covariance (model units), std, 95 % intervals and warnings (fitted order);
    ``inflation`` the sandwich's variance ratio per parameter."""

    cov: np.ndarray
    std: np.ndarray
    low: np.ndarray
    high: np.ndarray
    warnings: list[str]
    s2: float
    inflation: np.ndarray


def _residual_variance(problem: UserProblem, x: np.ndarray) -> float:
    """``s^2``: the squared residuals in noise units per degree of freedom (data less head and first nodes)."""
    R = np.vstack(problem.residual_mm(x)) / problem.sigma
    dof = problem.n_obs - problem.nh - problem.nx * len(problem.layout)
    return float(np.nansum(R * R)) / max(dof, 1)


def uncertainty(problem: UserProblem, run: FitRun, opts: Any, steps: Any) -> Uncertainty:
    """Covariance, identifiability and at-bound warnings, Wald or profile intervals (module docstring)."""
    nh, x = problem.nh, run.x
    names = [problem.model.parameters[i].name for i in problem.fitted]
    s2 = _residual_variance(problem, x)
    nan = np.full(nh, np.nan)
    if run.last.system is None:
        return Uncertainty(np.full((nh, nh), np.nan), nan, nan.copy(), nan.copy(), [], s2, np.ones(nh))
    F = information(run.last.system.H, nh)
    C_h, undetermined = covariance(F, s2)
    S = problem.scale
    f = inflation(run.last.system, s2, nh)
    steps.say("  covariance: s^2 " + f"{s2:.3g}, the sandwich's variance ratio "
              + ", ".join(f"{n} {v:.2f}" for n, v in zip(names, f, strict=True)))
    cov = C_h * S[:, None] * S[None, :] * np.sqrt(np.outer(f, f))
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std[undetermined] = np.nan
    cov[undetermined, :] = np.nan
    cov[:, undetermined] = np.nan
    warnings = identifiability(F, names)
    p = problem.parameters(x)[problem.fitted]
    lo, hi = (b[problem.fitted] for b in problem.model.bounds)
    held = run.last.held[:nh] if run.last.held is not None else np.zeros(nh, dtype=bool)
    at_lo = held & (np.abs(x[:nh] - problem.lo) <= np.abs(x[:nh] - problem.hi)) | (p <= lo)
    at_hi = (held & ~at_lo) | (p >= hi)
    for j in np.flatnonzero(at_lo | at_hi):
        side, b = ("lower", lo[j]) if at_lo[j] else ("upper", hi[j])
        warnings.append(f"{names[j]} is at its {side} bound {b:g}")
    low, high = np.clip(p - 1.96 * std, lo, hi), np.clip(p + 1.96 * std, lo, hi)
    if opts.profile and run.status.success:
        steps.step("intervals")
        for i in range(nh):
            near = np.isfinite(std[i]) and (p[i] - lo[i] <= 2 * std[i] or hi[i] - p[i] <= 2 * std[i])
            if not (near or at_lo[i] or at_hi[i]):
                continue
            lr = _profile_statistic(problem, run, opts, i, s2 * f[i])
            low[i] = lo[i] if at_lo[i] else profile_end(lr, p[i], std[i], -1.0, lo[i])
            high[i] = hi[i] if at_hi[i] else profile_end(lr, p[i], std[i], +1.0, hi[i])
            steps.say(f"  profile {names[i]}: [{low[i]:.6g}, {high[i]:.6g}]")
    return Uncertainty(cov, std, low, high, warnings, s2, f)


def _profile_statistic(problem: UserProblem, run: FitRun, opts: Any, i: int,
                       s2: float) -> Callable[[float], float | None]:
    """``lr(v)``: the likelihood-ratio statistic of the fit with fitted parameter `i` held at `v` (model units)."""
    x_opt, cost_opt = run.x, run.last.cost

    def lr(v: float) -> float | None:
        hv = (v - problem.p0[problem.fitted[i]]) / problem.scale[i]
        lo, hi = problem.lo.copy(), problem.hi.copy()
        lo[i] = hi[i] = hv
        x = x_opt.copy()
        x[i] = hv
        res = _stage(problem, x, opts, log.debug, "profile", lo=lo, hi=hi, max_iter=_PROFILE_ITER)
        if not math.isfinite(res.cost):
            return None
        # a refit stopped short sits above its profile: the statistic errs on the wide side of 3.84 -> narrower
        return max(2.0 * (res.cost - cost_opt) / s2, 0.0)

    return lr
