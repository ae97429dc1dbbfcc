"""95 % intervals of the joint fit's parameters: Wald where it holds, the profile likelihood where not.

The part of :class:`identification.shooting.ShootingProblem` that gives every
free parameter an interval (:class:`_ShootingProfile`, a mixin). The Gauss-Newton
covariance gives the Wald interval ``value +- 1.96 std``; it is exact for a
model linear in its parameters and poor where the cost is not quadratic over
the interval: a damping parameter whose interval reaches its bound at zero, or
one the data determine loosely (relative std above :data:`PROFILE_REL_STD`).
For those, the profile likelihood: the parameter is held at a value ``c`` (its
scaled variable's lower and upper bounds both at ``c``), every other variable
is fitted again (the condensed Gauss-Newton iteration, warm-started from the
solution) and the likelihood-ratio statistic ``LR(c) = 2 (cost(c) - cost) /
s^2`` (``s^2`` the residual variance factor of the covariance, times the
parameter's sandwich inflation where the residuals are correlated in time:
:func:`identification._shooting_covariance._inflation`) is compared with
``chi2_1(0.95) = 3.84``; each end is found by secant steps on ``sqrt(LR)``,
which is linear in ``c`` for a quadratic cost (so a Wald end that holds is
accepted at the first evaluation). A parameter on its bound gets the one-sided
interval ``[bound, high]``; an end the statistic does not reach before the
bound is the bound.

The intervals are of the fitted (smoothed) model; the reported value is
corrected for its bias (:mod:`identification._shooting_solve`), so each
interval is moved with it and each half-width is combined in quadrature with
1.96 times the bias share that the std also carries: where the Wald
approximation holds the interval is ``value +- 1.96 std`` exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pendulum_rig import PARAMETER_NAMES

from ._shooting_covariance import _inflation
from ._shooting_nlp import _ShootingNLP

#: 95 % two-sided normal quantile and the chi-square(1) quantile it squares to.
Z95 = 1.959963984540054
CHI2_95 = Z95**2
#: Profile a parameter whose relative std is above this (looser ones may be non-quadratic over their interval).
PROFILE_REL_STD = 0.05
#: A Wald end is accepted when sqrt(LR) there is within this share of 1.96 (LR within about +-20 %).
_WALD_OK = 0.10
_MAX_EVALUATIONS = 4          # profile refits per end


@dataclass(frozen=True)
class Interval:
    """One parameter's 95 % interval (fitted model, before the bias shift) and how it was found."""

    low: float
    high: float
    method: str               # "profile", "profile (one-sided)", "wald (profile failed)"


class _ShootingProfile(_ShootingNLP):  # (a base for the type checker; the MRO is ShootingProblem's)
    """The 95 % intervals of :class:`~identification.shooting.ShootingProblem`'s free parameters."""

    def _intervals(self, x: np.ndarray, eps: float, lbx: np.ndarray, ubx: np.ndarray, s2: float,
                   at_bounds: dict, refit: Callable) -> dict[str, Interval]:
        """The profiled parameters' intervals in their fitted values (``x`` the solution, ``s2`` the variance
        factor); a parameter where Wald holds has none here (its interval is ``value +- 1.96 std``).

        ``refit(x0, lbx, ubx) -> (ok, cost)``: the fit again from ``x0`` within the bounds given.
        """
        data = self._data(eps)
        base = self._evaluate(x, data)
        # the condensed system at the solution: the covariance's, when it was kept (else built now)
        cache = self._cache
        system = (cache[2] if cache is not None and cache[1] == data["key"] and np.array_equal(cache[0], x)
                  else self.linearise(x, eps))
        if base is None or system is None:
            return {}
        cost0 = base[0]
        H = system.H
        held = [i for i, n in enumerate(self.free) if n in at_bounds]
        inflation = _inflation(system, s2, held)
        out: dict[str, Interval] = {}
        for i, name in enumerate(self.free):
            if name == self.derived:
                continue
            others = [j for j in held if j != i]
            # the residuals' correlation in time (the sandwich's inflation) scales the statistic too
            f = (_inflation(system, s2, others) if i in held else inflation)
            s2_i = s2 * (float(f[i]) if f is not None else 1.0)
            var_s = _marginal_variance(H, s2_i, i, others)
            value = self._p_of_s(x, i)
            sd_p = math.sqrt(var_s) * abs(self._p_of_s(x, i, 1e-6) - value) / 1e-6 if math.isfinite(var_s) else math.nan
            near = math.isfinite(var_s) and x[i] - Z95 * math.sqrt(var_s) < lbx[i]
            loose = math.isfinite(sd_p) and value != 0 and sd_p > PROFILE_REL_STD * abs(value)
            if name not in at_bounds and not near and not loose and math.isfinite(sd_p):
                continue           # Wald holds: value +- 1.96 std, from the covariance (identify's)
            step = math.sqrt(var_s) if math.isfinite(var_s) and var_s > 0 else 0.1
            ends = []
            for side in (-1.0, 1.0):
                ends.append(self._profile_end(x, i, side, step, cost0, s2_i, lbx, ubx, refit))
            if any(e is None for e in ends):
                if not math.isfinite(sd_p):
                    continue
                lo_s = ends[0] if ends[0] is not None else x[i] - Z95 * math.sqrt(var_s)
                hi_s = ends[1] if ends[1] is not None else x[i] + Z95 * math.sqrt(var_s)
                method = "wald (profile failed)"
            else:
                lo_s, hi_s = ends[0], ends[1]
                method = "profile (one-sided)" if lo_s <= lbx[i] or name in at_bounds else "profile"
            out[name] = Interval(self._p_of_s(x, i, lo_s - x[i]), self._p_of_s(x, i, hi_s - x[i]), method)
        return out

    def _p_of_s(self, x: np.ndarray, i: int, ds: float = 0.0) -> float:
        """Parameter ``free[i]``'s value with its scaled variable moved by ``ds``."""
        h = np.array(x[:self.n_head], dtype=float)
        h[i] += ds
        p = self._head(h)[0].full().ravel()
        return float(p[PARAMETER_NAMES.index(self.free[i])])

    def _profile_end(self, x, i, side, step, cost0, s2, lbx, ubx, refit) -> float | None:
        """The scaled variable's end on `side` where ``sqrt(LR) = 1.96``; the bound if not reached; None: failed."""
        bound = lbx[i] if side < 0 else ubx[i]
        s_hat = x[i]
        if side < 0 and s_hat - lbx[i] < 1e-6:
            return float(lbx[i])                     # on its bound: the interval is one-sided
        pts = [(s_hat, 0.0)]                         # (s, sqrt(LR)) of the evaluations
        s = s_hat + side * Z95 * step
        for _ in range(_MAX_EVALUATIONS):
            at_bound = math.isfinite(bound) and (s - bound) * side >= 0
            if at_bound:
                s = float(bound)
            root_lr = self._root_lr(x, i, s, cost0, s2, lbx, ubx, refit)
            if root_lr is None:
                return None
            if at_bound and root_lr < Z95:
                return s                             # the statistic stays below 3.84 up to the bound
            pts.append((s, root_lr))
            if abs(root_lr - Z95) <= _WALD_OK * Z95:
                break
            s_next = _secant(pts)
            if (s_next - s_hat) * side <= 0:         # a non-monotone profile: stop at the last evaluation
                return s
            s = s_next
        # a last secant step (exact for a quadratic cost: a Wald end that holds is refined, not moved)
        end = _secant(pts)
        return float(min(end, bound) if side > 0 else max(end, bound)) if math.isfinite(bound) else end

    def _root_lr(self, x, i, s, cost0, s2, lbx, ubx, refit) -> float | None:
        """``sqrt(LR)`` with the scaled variable ``i`` held at ``s`` (None: the refit failed)."""
        lo, hi = lbx.copy(), ubx.copy()
        lo[i] = hi[i] = s
        x0 = x.copy()
        x0[i] = s
        ok, cost = refit(x0, lo, hi)
        if not ok or not math.isfinite(cost):
            return None
        return math.sqrt(max(2.0 * (cost - cost0) / s2, 0.0))


def _secant(pts: list[tuple[float, float]]) -> float:
    """The next ``s`` where ``sqrt(LR) = 1.96``, from the two evaluations nearest to it."""
    (sa, ra), (sb, rb) = sorted(pts, key=lambda q: abs(q[1] - Z95))[:2]
    if rb == ra:
        return sa
    return sa + (Z95 - ra) * (sb - sa) / (rb - ra)


def _marginal_variance(H: np.ndarray, s2: float, i: int, held: list[int]) -> float:
    """Variance of the head variable ``i`` from the information ``H`` (the other variables on a bound held)."""
    keep = [j for j in range(H.shape[0]) if j not in set(held)]
    try:
        cov = np.linalg.inv(H[np.ix_(keep, keep)]) * s2
    except np.linalg.LinAlgError:
        return math.nan
    v = float(cov[keep.index(i), keep.index(i)])
    return v if math.isfinite(v) and v > 0 else math.nan


def shifted(interval: Interval, fitted: float, reported: float, bias_share: float,
            lower: float | None) -> tuple[float, float]:
    """The interval about the reported (bias-corrected) value, each half-width widened by ``1.96 bias_share``.

    ``lower``: the parameter's physical lower bound (0 for the damping), or None.
    """
    extra = Z95 * abs(bias_share)
    lo = reported - math.hypot(fitted - interval.low, extra)
    hi = reported + math.hypot(interval.high - fitted, extra)
    if lower is not None:
        lo = max(lo, lower)
    return lo, hi
