"""Gaps in marker tracks: the one gap filler and the one gap-keeping resampler.

Motion-capture markers drop out; a gap is a NaN row. Two operations exist and
each is written once:

* :func:`fill_gaps`: linear interpolation in time across the gaps (ends held),
  for the code that needs a complete signal -- initial guesses of the shooting
  nodes, a zero-phase filter, a backbone's analytic signal. Never an estimate:
  the estimators see the gaps as gaps.
* :func:`resample_keeping_gaps`: a signal onto other sample times (an analog
  channel onto the camera frames) without bridging a gap or extrapolating.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .errors import DataError

__all__ = ["fill_gaps", "resample_keeping_gaps"]


def fill_gaps(time_s: ArrayLike, values: ArrayLike, *, missing: ArrayLike | None = None) -> np.ndarray:
    """Linear interpolation in time across missing rows, per column; ends held.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Increasing sample times, s (any increasing abscissa: a sample index too).
    values : array_like, shape (T, ...)
        The signal; NaN rows (per column) are missing.
    missing : array_like of bool, shape (T,), optional, keyword-only
        Rows to replace besides the NaN ones (e.g. samples flagged as
        outliers).

    Returns
    -------
    ndarray, shape of ``values``
        A copy with every missing entry interpolated.

    Raises
    ------
    DataError
        When a column has no sample at all.
    """
    t = np.asarray(time_s, dtype=float).ravel()
    v = np.array(values, dtype=float, copy=True)
    if v.shape[:1] != t.shape:
        raise DataError(None, "values", f"{t.size} rows (one per time)", f"shape {v.shape}")
    extra = None if missing is None else np.asarray(missing, dtype=bool).ravel()
    if extra is not None and extra.shape != t.shape:
        raise DataError(None, "missing", f"shape ({t.size},)", f"shape {extra.shape}")
    flat = v.reshape(v.shape[0], -1)
    for j in range(flat.shape[1]):
        ok = np.isfinite(flat[:, j])
        if extra is not None:
            ok &= ~extra
        if not ok.any():
            raise DataError(None, "values", "at least one tracked frame", "all frames missing")
        if not ok.all():
            flat[~ok, j] = np.interp(t[~ok], t[ok], flat[ok, j])
    return flat.reshape(v.shape)


def resample_keeping_gaps(x: ArrayLike, xp: ArrayLike, fp: ArrayLike) -> np.ndarray:
    """Linear interpolation onto ``x`` that keeps gaps as gaps.

    Unlike :func:`numpy.interp` this gives NaN outside ``[xp[0], xp[-1]]`` (no
    extrapolation) and where either neighbouring sample is NaN; a target time
    that coincides with a sample (to 1e-9 of the interval, so that times
    computed two ways still match) takes that sample as is.

    Parameters
    ----------
    x : ndarray, shape (N,)
        Target times, s.
    xp : ndarray, shape (M,)
        Increasing sample times, s.
    fp : ndarray, shape (M,)
        Samples (NaN where missing).

    Returns
    -------
    ndarray, shape (N,)
    """
    x, xp, fp = np.asarray(x, dtype=float), np.asarray(xp, dtype=float), np.asarray(fp)
    out = np.full(x.shape, np.nan)
    if xp.size == 0:
        return out
    inside = (x >= xp[0]) & (x <= xp[-1])
    xi = x[inside]
    j = np.clip(np.searchsorted(xp, xi, side="right") - 1, 0, xp.size - 1)
    res = fp[j].astype(float)
    nxt = j < xp.size - 1
    jj = j[nxt]
    w = (xi[nxt] - xp[jj]) / (xp[jj + 1] - xp[jj])
    blend = fp[jj] * (1.0 - w) + fp[jj + 1] * w
    blend = np.where(w < 1e-9, fp[jj], np.where(w > 1.0 - 1e-9, fp[jj + 1], blend))
    res[nxt] = blend
    out[inside] = res
    return out
