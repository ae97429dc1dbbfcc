"""The joint fit's uncertainty: the Gauss-Newton covariance, identifiability, the 95 % intervals.

* The covariance of the fitted parameters is ``s^2 F^+``, ``F`` the
  Gauss-Newton information of the head with the nodes eliminated (the Schur
  complement of the condensed system's ``H``: the trials' initial states are
  estimated too), ``s^2`` the residual variance per degree of freedom (the
  residuals are in units of the estimated noise, so ``s^2`` is near 1);
  ``F^+`` its pseudo-inverse on the directions the data determine. A
  direction of the normalised information ``D^-1/2 F D^-1/2`` (``D`` its
  diagonal: unit diagonal, eigenvalues in ``[0, n]``) with an eigenvalue
  below 1e-10 of the largest is not determined at all: the parameters with
  weight in it get a NaN std.
* The sandwich's inflation (:func:`inflation`, the rig's: ``s^2 H^-1``
  assumes residuals independent in time; where the model differs from the
  data -- a stick phase against the smoothed friction -- neighbouring
  residuals move together and the information is smaller than ``H`` counts):
  each variance grows by the ratio of the sandwich ``H^-1 S H^-1`` to
  ``s^2 H^-1`` where that ratio exceeds 1, ``S`` the covariance of the score
  by overlapping batch means (``ceil(sqrt(N))`` nodes per window); the
  profile's statistic is divided by the same ratio.
* Identifiability: every eigenvalue below 1e-6 of the largest (parameters
  correlated beyond ``|rho| ~ 1 - 1e-6``) is a warning naming the parameters
  of its eigenvector with the largest weights.
* Intervals (:func:`profile_end`): Wald ``value +- 1.96 std``, or for a
  parameter at or within 2 std of a bound the ends where the profile
  likelihood-ratio statistic ``2 (cost(held) - cost) / s^2`` reaches 3.84
  (chi-square, one degree of freedom, 95 %), the bound itself when the
  statistic stays below 3.84 up to it.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from ._shooting_covariance import score_covariance

__all__ = ["information", "covariance", "identifiability", "profile_end", "inflation", "LR_95"]

#: The 95 % point of chi-square with one degree of freedom.
LR_95 = 3.841458820694124
_SINGULAR = 1e-10     # relative eigenvalue of a direction the data do not determine at all (std NaN)
_NEAR_NULL = 1e-6     # relative eigenvalue of a direction the data hardly determine (a warning)
_WEIGHT = 0.3         # eigenvector weight of a parameter named in the warning
_PROFILE_STEPS = 6    # refits per profile end at most
_LR_TOL = 0.15        # |LR - 3.84| that ends the search (about 2 % of the half-width)


def information(H: np.ndarray, nh: int) -> np.ndarray:
    """The head's information ``H_hh - H_hz H_zz^+ H_zh`` (nh, nh) from the condensed ``H``."""
    Hhh, Hhz, Hzz = H[:nh, :nh], H[:nh, nh:], H[nh:, nh:]
    if Hzz.size == 0:
        return Hhh.copy()
    F = Hhh - Hhz @ np.linalg.lstsq(Hzz, Hhz.T, rcond=None)[0]
    return 0.5 * (F + F.T)


def _normalised(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = np.sqrt(np.abs(np.diag(F)))
    d[~(d > 0)] = 1.0
    lam, V = np.linalg.eigh(F / d[:, None] / d[None, :])
    return d, lam, V


def covariance(F: np.ndarray, s2: float) -> tuple[np.ndarray, np.ndarray]:
    """The head's covariance ``s2 F^+`` and which entries are undetermined (bool, NaN std), module docstring."""
    nh = F.shape[0]
    if nh == 0:
        return np.zeros((0, 0)), np.zeros(0, dtype=bool)
    d, lam, V = _normalised(F)
    top = max(float(lam.max()), 0.0)
    ok = lam > _SINGULAR * top if top > 0 else np.zeros(nh, dtype=bool)
    Cn = (V[:, ok] / lam[ok]) @ V[:, ok].T
    C = s2 * Cn / d[:, None] / d[None, :]
    undetermined = np.any(np.abs(V[:, ~ok]) > 1e-3, axis=1) if (~ok).any() else np.zeros(nh, dtype=bool)
    return 0.5 * (C + C.T), undetermined


def inflation(system: Any, s2: float, nh: int) -> np.ndarray:
    """Per head variable, the sandwich variance over the Gauss-Newton one, at least 1 (module docstring)."""
    H = system.H
    d = np.sqrt(np.abs(np.diag(H)))
    d[~(d > 0)] = 1.0
    Hinv = np.linalg.pinv(H / d[:, None] / d[None, :], rcond=1e-12, hermitian=True) / d[:, None] / d[None, :]
    S = score_covariance(system)           # the rig's fit's batch means (identification._shooting_covariance)
    V = Hinv[:nh] @ S @ Hinv[:, :nh]
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.diag(V) / (s2 * np.diag(Hinv)[:nh])
    return np.where(np.isfinite(r), np.maximum(r, 1.0), 1.0)


def identifiability(F: np.ndarray, names: list[str]) -> list[str]:
    """One warning per near-null direction of the normalised information, naming its heaviest parameters."""
    if F.shape[0] < 1:
        return []
    _, lam, V = _normalised(F)
    top = max(float(lam.max()), 1e-300)
    out = []
    for j in np.flatnonzero(lam < _NEAR_NULL * top):
        v = V[:, j]
        order = np.argsort(-np.abs(v))
        heavy = [i for i in order if abs(v[i]) >= _WEIGHT] or list(order[:2])
        if len(heavy) < 2 and order.size > 1:
            heavy = list(order[:2])
        words = ", ".join(f"{names[i]} {v[i]:+.2f}" for i in heavy)
        out.append(f"the trials cannot separate {' and '.join(names[i] for i in heavy)}: a near-null direction "
                   f"of the normalised Fisher information (eigenvalue {lam[j] / top:.1e} of the largest; "
                   f"weights {words})")
    return out


def profile_end(lr: Callable[[float], float | None], value: float, std: float, direction: float,
                bound: float) -> float:
    """Where the profile likelihood ratio ``lr(v)`` reaches 3.84 from `value` towards `direction` (+1 or -1).

    The statistic grows about quadratically, so ``sqrt(lr)`` about linearly
    in ``v``: each refit's ``v`` is the secant of ``sqrt(lr)`` through the
    optimum (Wald's end first). The search stops at `bound` when the
    statistic is below 3.84 there, and returns the Wald end when a refit fails.
    """
    wald = value + direction * 1.96 * std
    if not math.isfinite(std) or std <= 0:
        return bound if math.isfinite(bound) else wald
    v = wald
    inside, outside = value, math.nan          # lr < 3.84 at inside, >= 3.84 at outside
    for _ in range(_PROFILE_STEPS):
        if math.isfinite(bound) and direction * (v - bound) >= 0:
            v = bound
        stat = lr(v)
        if stat is None or not math.isfinite(stat):
            return wald
        if abs(stat - LR_95) <= _LR_TOL:
            return v
        if stat < LR_95:
            if v == bound:
                return bound
            inside = v
        else:
            outside = v
        guess = value + (v - value) * math.sqrt(LR_95 / max(stat, 1e-12))
        if math.isfinite(outside) and not (min(inside, outside) < guess < max(inside, outside)):
            guess = 0.5 * (inside + outside)    # the secant left the bracket: bisect
        v = guess
    return v
