"""What every estimator returns: :class:`EstimateResult`, and the outlier tests of its frames.

* :class:`EstimateResult`: the states at every frame with their std, each
  frame's solver status, outlier and mismatch flags; ``to_frame()`` is the
  table of estimate.csv, ``summary()`` its one-line account.
* :func:`outlier_threshold`, :func:`residual_outliers` (the MHE and the
  smoother: the residual at the estimate against the pseudo-Huber weight
  :data:`OUTLIER_WEIGHT`), :func:`nis_outliers` (the filters: their
  normalised innovation at the same false-alarm rate).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, cast

import numpy as np
from numpy.typing import ArrayLike
import pandas as pd
from scipy.stats import chi2

from pendulum_rig import DataError
from pendulum_rig.gaussian import GROSS_Z
from pendulum_rig.status import Outcome, Status

from ._monitor import NOISE_WARN_RATIO

__all__ = ["CSV_COLUMNS", "STATE_NAMES",
           "EstimateResult", "NO_SOLVER", "status_label", "first_attempt", "OUTLIER_WEIGHT", "OUTLIER_FALSE_ALARM",
           "outlier_threshold", "residual_outliers", "nis_outliers"]

#: Columns of estimate.csv (then a ``<name>_estimate`` column per parameter estimated with the
#: states). ``status``: ``ok`` where the frame's window converged at the first attempt, else the
#: solver's status; ``outlier``: 1 where the frame's measurement is an outlier
#: (:data:`mhe.result.OUTLIER_WEIGHT`; for the geometric methods only coordinates beyond
#: :data:`mhe._monitor.ABSURD_MM`).
#: ``nis``: the frame's normalised innovation squared against the prediction from the frames
#: before it (:mod:`mhe._monitor`; empty for the geometric methods and where nothing was measured);
#: ``mismatch``: 1 inside a sustained mismatch with the calibration (``--continue-on-mismatch``).
CSV_COLUMNS = ("time_s", "theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s", "theta_std_rad", "status", "outlier",
               "nis", "mismatch")
STATE_NAMES = ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")

#: The status of a method without a solver (the filters, the geometric methods): written ``ok``.
NO_SOLVER = Status(Outcome.SUCCESS, detail="ok")


def status_label(status: Status) -> str:
    """A status as estimate.csv names it when it is not ``ok``.

    The solver's own name (:class:`~pendulum_rig.status.Status`'s ``str``), after
    ``ipopt fallback:`` when the Gauss-Newton iteration handed the window to IPOPT, and after
    ``failed:`` when the solve did not succeed: ``converged``, ``Solve_Succeeded``,
    ``ipopt fallback: Solved_To_Acceptable_Level``,
    ``failed: ipopt fallback: Maximum_Iterations_Exceeded``, ``failed: rti step (non-finite)``.

    Parameters
    ----------
    status : Status
    """
    text = f"{status.solver.lower()} fallback: {status}" if status.fallback else str(status)
    return text if status.success else f"failed: {text}"


def first_attempt(status: Status) -> bool:
    """Whether a status is a convergence at the first attempt (written ``ok`` in estimate.csv).

    Success without a fallback: the Gauss-Newton iteration's ``converged``, IPOPT's and
    sqpmethod's ``Solve_Succeeded``, IPOPT's ``Solved_To_Acceptable_Level`` (the window and
    smoother IPOPT are set to stop at the first acceptable iterate: their normal end), the
    real-time iteration's single step (by design), and the methods without a solver.

    Parameters
    ----------
    status : Status
    """
    return status.success and not status.fallback


#: A frame is an outlier when the pseudo-Huber IRLS weight of its normalised residual norm,
#: ``1 / sqrt(1 + |e|^2 / delta^2)``, is below this: the robust loss then trusts it less than
#: half as much as a clean frame. That is ``|e|^2 > 3 delta^2`` (27 at the default delta = 3,
#: ``|e| > 5.2``): a clean frame's ``|e|^2`` is chi-square with 3 degrees of freedom (3 marker
#: coordinates, Gaussian noise), beyond 27 with probability 5.9e-6, about one false alarm in
#: 170,000 frames (half an hour at 100 Hz), while a ghost marker 20 mm away at 0.15 mm noise is
#: at ``|e| ~ 130``. The residual at the MHE's estimate is smaller than the noise itself (the
#: estimate follows the data a little), so the real false-alarm rate is lower still.
OUTLIER_WEIGHT = 0.5
#: The false-alarm rate of that test on a clean 3-D frame at the default delta = 3, used to set
#: the equivalent threshold on the filters' normalised innovation squared (:func:`nis_outliers`).
OUTLIER_FALSE_ALARM = float(chi2.sf(3.0**2 * (1.0 / OUTLIER_WEIGHT**2 - 1.0), 3))


def outlier_threshold(delta: float) -> float:
    """The squared normalised residual norm ``|e|^2`` beyond which a frame is an outlier.

    ``weight(e) = 1 / sqrt(1 + |e|^2 / delta^2) < OUTLIER_WEIGHT`` is
    ``|e|^2 > delta^2 (1 / OUTLIER_WEIGHT^2 - 1) = 3 delta^2``; ``delta`` in marker-noise std.
    """
    return float(delta) ** 2 * (1.0 / OUTLIER_WEIGHT**2 - 1.0)


def residual_outliers(Y: np.ndarray, Y_hat: np.ndarray, sigma: np.ndarray, delta: float) -> np.ndarray:
    """Frames whose normalised residual ``(y - y_hat) / sigma`` is beyond :func:`outlier_threshold`.

    ``Y``, ``Y_hat`` (T, ny); NaN (missing channel, or no estimate) counts as no residual.
    """
    z = (Y - Y_hat) / sigma
    n2 = np.sum(np.where(np.isfinite(z), z * z, 0.0), axis=1)
    return cast(np.ndarray, n2 > outlier_threshold(delta))


def nis_outliers(nis: ArrayLike, Y: ArrayLike) -> np.ndarray:
    """Outlier frames of a Kalman filter: its normalised innovation squared beyond the chi-square
    quantile of the MHE's false-alarm rate.

    Parameters
    ----------
    nis : array_like, shape (T,)
        ``FilterResult.nis`` (NaN where nothing was measured).
    Y : array_like, shape (T, ny)
        The measurements (NaN = missing): frame ``k``'s NIS has ``m_k`` degrees of freedom, its
        measured channels.

    Returns
    -------
    ndarray of bool, shape (T,)
        ``nis_k > chi2.isf(OUTLIER_FALSE_ALARM, m_k)`` (27.0 for 3 channels). The filters do not
        down-weight these frames; the flag shows them.
    """
    nis = np.asarray(nis, dtype=float)
    m = np.isfinite(np.asarray(Y, dtype=float)).sum(axis=1)
    limit = np.full(nis.shape, np.inf)
    for dof in np.unique(m[m > 0]):
        limit[m == dof] = chi2.isf(OUTLIER_FALSE_ALARM, dof)
    return cast(np.ndarray, np.isfinite(nis) & (nis > limit))


@dataclass(frozen=True)
class EstimateResult:
    """States estimated at every frame.

    Attributes
    ----------
    time_s : ndarray, shape (T,)
    x : ndarray, shape (T, nx)
        Estimates (NaN where a method has none, e.g. the geometric angle in a gap).
    x_std : ndarray, shape (T, nx)
        Their std (NaN when the method gives none).
    state_names : tuple of str
    method : str
    step_s : ndarray, shape (T,)
        Wall time spent on each frame (NaN for batch methods).
    iterations : ndarray, shape (T,)
        Solver iterations per frame (0 for methods without).
    frame_status : ndarray of int, shape (T,), optional
        Each frame's solver status, an index into ``status_names`` (default:
        every frame ``status_names[0]``).
    status_names : tuple of Status
        The statuses' legend (:class:`pendulum_rig.status.Status`: the
        Gauss-Newton iteration's ``converged``, IPOPT's
        ``Maximum_Iterations_Exceeded`` after a fallback, ...; ``success``
        false when the solve did not succeed; :func:`status_label` names each
        as estimate.csv does). Default ``(NO_SOLVER,)``.
    outlier : ndarray of bool, shape (T,), optional
        Frames whose measurement is an outlier (see :data:`OUTLIER_WEIGHT`;
        default none).
    info : dict
        Method details (horizon, solver, noise levels, parameters re-estimated...).
    parameters : ndarray, shape (T, n_est) or None
        Re-estimated parameters per frame.
    nis : ndarray, shape (T,), optional
        Each frame's normalised innovation squared against the prediction
        from the frames before it (:mod:`mhe._monitor`; NaN where nothing was
        measured or the method predicts nothing).
    mismatch : ndarray of bool, shape (T,), optional
        Frames inside a sustained mismatch with the calibration (marked when
        the run was told to continue, ``on_mismatch="continue"``).
    """

    time_s: np.ndarray
    x: np.ndarray
    x_std: np.ndarray
    state_names: tuple[str, ...]
    method: str
    step_s: np.ndarray
    iterations: np.ndarray
    frame_status: np.ndarray = None  # type: ignore[assignment]  # None: the default; an array once built
    status_names: tuple[Status, ...] = (NO_SOLVER,)
    outlier: np.ndarray = None  # type: ignore[assignment]  # None: the default; an array once built
    info: dict[str, Any] = field(default_factory=dict)
    parameters: np.ndarray | None = None
    nis: np.ndarray = None  # type: ignore[assignment]  # None: the default; an array once built
    mismatch: np.ndarray = None  # type: ignore[assignment]  # None: the default; an array once built

    def __post_init__(self) -> None:
        T = len(self.time_s)
        names = tuple(self.status_names)
        if not names:
            raise DataError(None, "status_names", "at least one status", "()")
        for n in names:
            if not isinstance(n, Status):
                raise DataError(None, "status_names", "pendulum_rig.status.Status values", repr(n))
        fs = np.zeros(T, dtype=np.int16) if self.frame_status is None else np.asarray(self.frame_status)
        if fs.shape != (T,) or not np.issubdtype(fs.dtype, np.integer) or (T and (fs.min() < 0 or
                                                                                  fs.max() >= len(names))):
            raise DataError(None, "frame_status", f"({T},) integer codes into {len(names)} status_names",
                            f"shape {fs.shape}, dtype {fs.dtype}")
        out = np.zeros(T, dtype=bool) if self.outlier is None else np.asarray(self.outlier, dtype=bool)
        if out.shape != (T,):
            raise DataError(None, "outlier", f"shape ({T},)", f"shape {out.shape}")
        nis = np.full(T, np.nan) if self.nis is None else np.asarray(self.nis, dtype=float)
        mis = np.zeros(T, dtype=bool) if self.mismatch is None else np.asarray(self.mismatch, dtype=bool)
        for name, a in (("nis", nis), ("mismatch", mis)):
            if a.shape != (T,):
                raise DataError(None, name, f"shape ({T},)", f"shape {a.shape}")
        object.__setattr__(self, "status_names", names)
        object.__setattr__(self, "frame_status", fs)
        object.__setattr__(self, "outlier", out)
        object.__setattr__(self, "nis", nis)
        object.__setattr__(self, "mismatch", mis)

    def __getitem__(self, name: str) -> np.ndarray:
        """A state's estimate by name, e.g. ``res["theta_rad"]``."""
        if name not in self.state_names:
            raise KeyError(f"{name!r}: states are {self.state_names}")
        return self.x[:, self.state_names.index(name)]

    def std(self, name: str) -> np.ndarray:
        return self.x_std[:, self.state_names.index(name)]

    def _counts(self) -> list[tuple[Status, int]]:
        """The statuses that occur, with their number of frames."""
        counts = np.bincount(self.frame_status, minlength=len(self.status_names))
        return [(s, int(c)) for s, c in zip(self.status_names, counts, strict=True) if c]

    @property
    def status(self) -> dict[str, Any]:
        """Solver statuses by :func:`status_label` and how many frames ended in each (those that occur)."""
        return _tally((status_label(s), c) for s, c in self._counts())

    @property
    def success(self) -> bool:
        """True when every frame's solve succeeded (possibly after a fallback)."""
        return all(s.success for s, _ in self._counts())

    @property
    def converged(self) -> np.ndarray:
        """Frames whose window converged at the first attempt (:func:`first_attempt`), shape (T,)."""
        ok = np.array([first_attempt(s) for s in self.status_names])
        return cast(np.ndarray, ok[self.frame_status])

    @property
    def n_outliers(self) -> int:
        """How many frames are marked as outliers."""
        return int(np.count_nonzero(self.outlier))

    def status_text(self) -> np.ndarray:
        """Each frame's status as written in estimate.csv: ``ok`` when converged at the first
        attempt, else the solver's status (e.g. ``ipopt fallback: Maximum_Iterations_Exceeded``)."""
        names = np.array(["ok" if first_attempt(s) else status_label(s) for s in self.status_names], dtype=object)
        return cast(np.ndarray, names[self.frame_status])

    def summary(self) -> str:
        """One line: frames, how many converged (methods with a solver), which did not, outliers;
        e.g. ``mhe: 6001 frames, 5998 converged, 3 fell back to IPOPT (1 did not converge:
        Maximum_Iterations_Exceeded) -- see the status column; 12 outlier frames``."""
        T = len(self.time_s)
        counts = self._counts()
        n_ok = sum(c for s, c in counts if first_attempt(s))
        parts = [f"{self.method}: {T} frames"]
        if any(s.solver for s, _ in counts):          # a method with a solver
            parts.append(f"{n_ok} converged")
        fallback = [(s, c) for s, c in counts if s.fallback]
        if fallback:
            bad = _tally((str(s), c) for s, c in fallback if not s.success)
            text = f"{sum(c for _, c in fallback)} fell back to IPOPT"
            if bad:
                text += f" ({sum(bad.values())} did not converge: " + _counted(bad) + ")"
            parts.append(text)
        failed = _tally((str(s), c) for s, c in counts if not s.success and not s.fallback)
        if failed:
            parts.append(f"{sum(failed.values())} did not converge: " + _counted(failed))
        line = ", ".join(parts)
        if n_ok < T:
            line += " -- see the status column"
        if self.info.get("outlier_test", True) is False:
            return line + "; no residual, no outlier test"
        line += f"; {self.n_outliers} outlier frame{'' if self.n_outliers == 1 else 's'}"
        n_gross = int(self.info.get("gross_outliers", 0))
        if n_gross:
            line += f" ({n_gross} beyond {GROSS_Z:g} std, not used)"
        n_mis = int(np.count_nonzero(self.mismatch))
        if n_mis:
            line += f"; {n_mis} frames in a mismatch with the calibration (the mismatch column)"
        ratio = self.info.get("innovation_ratio")
        if ratio is not None and ratio > NOISE_WARN_RATIO:
            line += (f"; warning: the innovations are {ratio:.1f} times their calibrated size (marker noise "
                     f"above the calibration's {self.info.get('sigma_mm', float('nan')):.3g} mm?)")
        return line

    def to_frame(self, rows: slice | None = None) -> pd.DataFrame:
        """``time_s``, the states, ``theta_std_rad`` (the rig) or ``<state>_std`` columns, ``status``
        (:meth:`status_text`), ``outlier`` (0/1), ``nis``, ``mismatch`` (0/1), and a
        ``<name>_estimate`` column per parameter estimated with the states; ``rows``: only those
        frames (a writer's chunk)."""
        r = slice(None) if rows is None else rows
        d = {"time_s": self.time_s[r]}
        for i, n in enumerate(self.state_names):
            d[n] = self.x[r, i]
        if "theta_rad" in self.state_names:
            d["theta_std_rad"] = self.std("theta_rad")[r]
        else:
            for i, n in enumerate(self.state_names):
                d[f"{n}_std"] = self.x_std[r, i]
        d["status"] = self.status_text()[r]
        d["outlier"] = self.outlier[r].astype(np.int8)
        d["nis"] = self.nis[r]
        d["mismatch"] = self.mismatch[r].astype(np.int8)
        if self.parameters is not None:
            for j, n in enumerate(self.info.get("estimate", ())):
                d[f"{n}_estimate"] = self.parameters[r, j]
        return pd.DataFrame(d)

    def step_ms(self) -> tuple[float, float]:
        """Median and 95th percentile of the wall time per frame, ms."""
        s = self.step_s[np.isfinite(self.step_s)]
        if s.size == 0:
            return float("nan"), float("nan")
        return float(np.median(s) * 1e3), float(np.percentile(s, 95) * 1e3)


def _tally(pairs: Iterable[tuple[str, int]]) -> dict[str, Any]:
    """``{name: count}`` from ``(name, count)`` pairs, a name's counts added, in first-seen order."""
    out: dict[str, Any] = {}
    for n, c in pairs:
        out[n] = out.get(n, 0) + c
    return out


def _counted(counts: dict[str, int]) -> str:
    """``"A"`` for one status, ``"A 2, B 1"`` for several."""
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{n} {c}" for n, c in sorted(counts.items(), key=lambda kv: -kv[1]))
