"""Moving-horizon estimation and the full-log smoother on a :class:`StateSpaceModel`.

MHE (:class:`MovingHorizonEstimator`, verb :func:`mhe`). At each frame ``k``
the window NLP (:mod:`mhe.window`) is solved over the last ``N`` samples
``k-N+1 .. k`` and the estimate of frame ``k`` is the window's last node (the
filtering estimate). Start-up: while fewer than ``N`` frames exist, the
window's first nodes are copies of frame 0 joined by intervals of zero length
(an RK4 step over ``dt = 0`` is the identity) with their measurements masked,
so the same NLP serves from frame 0 on and no frame is thrown away.

Arrival cost. The prior on the window's first node, ``1/2 |S (x_0 - xbar)|^2``
with ``S^T S = P^-1``, is updated every time the window slides, by an
EKF step linearised at the MHE's own solution ("smoothed" linearisation
point, Rao, Rawlings & Lee 2001; Kuehl et al. 2011): the prior ``(xbar, P)``
of the outgoing frame is updated with that frame's measurement (Joseph form,
:func:`pendulum_rig.gaussian.joseph_update`) with ``h`` linearised at the window's
estimate ``x_hat_0``, then propagated through ``F`` linearised at
``(x_hat_0, w = 0)``: ``P <- A P_f A^T + G Q G^T``. On a linear model with
Gaussian noise the linearisation point does not matter, and this arrival
cost is exactly the Kalman filter's prediction: the MHE then equals the
Kalman filter at the window's end (tested).

Uncertainty. ``theta_std`` is the square root of an EKF-style covariance run
along the MHE's own estimates, one prediction and one (masked) update per
frame: through a gap it grows by ``G Q G^T`` per frame, with no measurement to
shrink it. When the model carries the calibration's covariance
(:attr:`StateSpaceModel.p_cov`: the identified parameters and geometry), that
run is the "consider" covariance (:func:`pendulum_rig.gaussian.consider_update`): the
error covariance of the estimator as it is (its gain ignores the calibration's
uncertainty) when the parameters and the geometry are uncertain by ``p_cov``.
A damping error makes the amplitude drift, a pivot error shifts the angle:
on rigs calibrated from short or noisy trials these, not the marker noise,
limit theta, and a std without them covers the truth on far fewer than 95 %
of the frames.

Warm start: the previous window's nodes, disturbances and multipliers are
shifted by one frame, and the new last node is the model's prediction.

The full-log smoother (:func:`smooth`) is the same NLP over the whole trial
(one window, ``N = T``), solved by IPOPT with the Gauss-Newton Hessian; its
covariance comes from a Rauch-Tung-Striebel pass linearised at the smoothed
trajectory.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd
from scipy.linalg.lapack import dpotrf as _potrf, dtrtri as _trtri
from scipy.stats import chi2

from pendulum_rig import DataError
from pendulum_rig.errors import EstimationError
from pendulum_rig.progress import Progress

from pendulum_rig.gaussian import GROSS_Z, as_matrix, consider_predict, consider_update, masked_nis, masked_update
from pendulum_rig.kalman import FilterResult, check_inputs, rts_smoother
from pendulum_rig.kernels import Frames, Kernel, linearization_kernel
from pendulum_rig.statespace import StateSpaceModel

from .monitor import NOISE_WARN_RATIO, InnovationMonitor, gross, noise_ratio
from .window import LOSSES, SOLVERS, WindowOptions, WindowProblem

__all__ = ["MHEOptions", "MovingHorizonEstimator", "EstimateResult", "EstimationError", "mhe", "smooth",
           "DEFAULT_HORIZON", "MAX_HORIZON", "CONVERGED", "OUTLIER_WEIGHT", "OUTLIER_FALSE_ALARM", "outlier_threshold",
           "nis_outliers"]

#: Default window (samples). At 100 Hz, 20 samples are 0.2 s: two periods of
#: the slider's resonance (9.8 Hz on the paper's rig), so the window sees the
#: slider dynamics that carry the information about theta, while the arrival
#: cost carries the longer history; longer windows cost time per step and buy
#: little accuracy (see scripts/bench_mhe.py).
DEFAULT_HORIZON = 20

#: The longest window (samples). The window NLP's size, its build and compile time grow with the
#: horizon (about 0.1 s and a few MB per 20 samples for the Gauss-Newton kernel), while the
#: accuracy stops improving beyond a few slider periods (scripts/bench_mhe.py): 400 samples are
#: 4 s at 100 Hz, 20 times the default. A horizon longer than the log is cut to the log's length
#: (:func:`mhe.estimate.estimate`).
MAX_HORIZON = 400

#: Solver statuses of a frame whose window converged at the first attempt (written ``ok`` in
#: estimate.csv): the Gauss-Newton iteration's ``converged``, IPOPT's and sqpmethod's
#: ``Solve_Succeeded``, IPOPT's ``Solved_To_Acceptable_Level`` (the window and smoother IPOPT
#: are set to stop at the first acceptable iterate: their normal end), the real-time
#: iteration's single step (by design), and the methods without a solver. Anything else
#: (``ipopt fallback: ...``: the Gauss-Newton iteration did not converge; ``failed: ...``) is
#: named per frame.
CONVERGED = frozenset({"converged", "Solve_Succeeded", "Solved_To_Acceptable_Level", "rti step", "ok"})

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


def _residual_outliers(Y: np.ndarray, Y_hat: np.ndarray, sigma: np.ndarray, delta: float) -> np.ndarray:
    """Frames whose normalised residual ``(y - y_hat) / sigma`` is beyond :func:`outlier_threshold`.

    ``Y``, ``Y_hat`` (T, ny); NaN (missing channel, or no estimate) counts as no residual.
    """
    z = (Y - Y_hat) / sigma
    n2 = np.sum(np.where(np.isfinite(z), z * z, 0.0), axis=1)
    return n2 > outlier_threshold(delta)


def nis_outliers(nis, Y) -> np.ndarray:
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
    return np.isfinite(nis) & (nis > limit)


@dataclass(frozen=True)
class MHEOptions:
    """Options of the moving-horizon estimator.

    Attributes
    ----------
    horizon : int, default :data:`DEFAULT_HORIZON`
        Samples per window ``N``.
    solver : {"gauss-newton", "ipopt", "sqpmethod", "rti"}
        See :mod:`mhe.window`.
    loss : {"huber", "quadratic"}, default "huber"
        Measurement loss (see :class:`mhe.window.WindowOptions`). The robust
        loss is the default because it costs no accuracy on clean logs and
        keeps ghost markers and swaps out of the estimate (the benchmark in
        ``scripts/bench_loss.py``); ``quadratic`` is the Kalman-equivalent one.
    huber_delta : float, default 3.0
        Huber threshold, in marker-noise std; also sets the outlier test
        (:func:`outlier_threshold`) for either loss.
    warm_start : bool, default True
        Shift the previous solution (primal and dual); False starts every
        window cold, all its nodes at the model's prediction of the previous
        estimate and no disturbance.
    estimate : tuple of str
        Model parameters re-estimated in every window (names of ``model.p_names``).
    prior_std : tuple of float
        Their std around the calibration's value at the start (units of
        ``p``). The parameters are estimated jointly with the states: the
        arrival cost is over ``(x_0, parameters)`` and its update is the
        EKF step of the augmented state, so the information about a
        parameter accumulates from window to window (and a parameter the
        data cannot see stays at the calibration, its std unchanged).
    parameter_drift : tuple of float
        Random-walk std of each re-estimated parameter per sqrt(s) (default
        0: constant parameters).
    max_iter, tol, gn_max_iter, gn_tol, compile, solver_options
        Passed to :class:`mhe.window.WindowOptions`.
    """

    horizon: int = DEFAULT_HORIZON
    solver: str = "gauss-newton"
    loss: str = "huber"
    huber_delta: float = 3.0
    warm_start: bool = True
    estimate: tuple = ()
    prior_std: tuple = ()
    parameter_drift: tuple = ()
    max_iter: int = 30
    tol: float = 1e-6
    gn_max_iter: int = 6
    gn_tol: float = 1e-6
    compile: bool = True
    solver_options: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, (int, np.integer)) and not isinstance(self.horizon, bool)
                and 2 <= self.horizon <= MAX_HORIZON):
            raise DataError(None, "horizon", f"an integer number of samples from 2 to {MAX_HORIZON} (MAX_HORIZON)",
                            repr(self.horizon))
        if self.solver not in SOLVERS:
            raise DataError(None, "solver", f"one of {SOLVERS}", repr(self.solver))
        if self.loss not in LOSSES:
            raise DataError(None, "loss", f"one of {LOSSES}", repr(self.loss))
        drift = tuple(float(v) for v in self.parameter_drift) or (0.0,) * len(tuple(self.estimate))
        if len(drift) != len(tuple(self.estimate)) or any(not (v >= 0) for v in drift):
            raise DataError(None, "parameter_drift", f"{len(tuple(self.estimate))} non-negative values "
                            "(one per re-estimated parameter)", repr(self.parameter_drift))
        object.__setattr__(self, "parameter_drift", drift)

    def window_options(self) -> WindowOptions:
        return WindowOptions(solver=self.solver, loss=self.loss, huber_delta=self.huber_delta,
                             max_iter=self.max_iter, tol=self.tol, gn_max_iter=self.gn_max_iter,
                             gn_tol=self.gn_tol, estimate=self.estimate, prior_std=self.prior_std,
                             compile=self.compile, solver_options=self.solver_options)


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
    status_names : tuple of str
        The statuses' legend (e.g. ``("converged", "ipopt fallback:
        Maximum_Iterations_Exceeded")``; ``failed: ...`` when the solve did
        not succeed). Default ``("ok",)``.
    outlier : ndarray of bool, shape (T,), optional
        Frames whose measurement is an outlier (see :data:`OUTLIER_WEIGHT`;
        default none).
    info : dict
        Method details (horizon, solver, noise levels, parameters re-estimated...).
    parameters : ndarray, shape (T, n_est) or None
        Re-estimated parameters per frame.
    nis : ndarray, shape (T,), optional
        Each frame's normalised innovation squared against the prediction
        from the frames before it (:mod:`mhe.monitor`; NaN where nothing was
        measured or the method predicts nothing).
    mismatch : ndarray of bool, shape (T,), optional
        Frames inside a sustained mismatch with the calibration (marked when
        the run was told to continue, ``on_mismatch="continue"``).
    """

    time_s: np.ndarray
    x: np.ndarray
    x_std: np.ndarray
    state_names: tuple
    method: str
    step_s: np.ndarray
    iterations: np.ndarray
    frame_status: np.ndarray | None = None
    status_names: tuple = ("ok",)
    outlier: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    parameters: np.ndarray | None = None
    nis: np.ndarray | None = None
    mismatch: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = len(self.time_s)
        names = tuple(str(n) for n in self.status_names)
        if not names:
            raise DataError(None, "status_names", "at least one status", "()")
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

    @property
    def status(self) -> dict:
        """Solver statuses and how many frames ended in each (those that occur)."""
        counts = np.bincount(self.frame_status, minlength=len(self.status_names))
        return {n: int(c) for n, c in zip(self.status_names, counts) if c}

    @property
    def success(self) -> bool:
        """True when every frame's solve succeeded (possibly after a fallback)."""
        return not any(k.startswith("failed") for k in self.status)

    @property
    def converged(self) -> np.ndarray:
        """Frames whose window converged at the first attempt (status in :data:`CONVERGED`), shape (T,)."""
        ok = np.array([n in CONVERGED for n in self.status_names])
        return ok[self.frame_status]

    @property
    def n_outliers(self) -> int:
        """How many frames are marked as outliers."""
        return int(np.count_nonzero(self.outlier))

    def status_text(self) -> np.ndarray:
        """Each frame's status as written in estimate.csv: ``ok`` when converged at the first
        attempt, else the solver's status (e.g. ``ipopt fallback: Maximum_Iterations_Exceeded``)."""
        names = np.array(["ok" if n in CONVERGED else n for n in self.status_names], dtype=object)
        return names[self.frame_status]

    def summary(self) -> str:
        """One line: frames, how many converged (methods with a solver), which did not, outliers;
        e.g. ``mhe: 6001 frames, 5998 converged, 3 fell back to IPOPT (1 did not converge:
        Maximum_Iterations_Exceeded) -- see the status column; 12 outlier frames``."""
        T = len(self.time_s)
        counts = self.status
        n_ok = sum(c for n, c in counts.items() if n in CONVERGED)
        parts = [f"{self.method}: {T} frames"]
        if set(counts) != {"ok"}:                     # a method with a solver
            parts.append(f"{n_ok} converged")
        fallback = {n: c for n, c in counts.items() if n.removeprefix("failed: ").startswith("ipopt fallback: ")}
        if fallback:
            bad = {n.split("ipopt fallback: ", 1)[1]: c for n, c in fallback.items() if n.startswith("failed: ")}
            text = f"{sum(fallback.values())} fell back to IPOPT"
            if bad:
                text += f" ({sum(bad.values())} did not converge: " + _counted(bad) + ")"
            parts.append(text)
        failed = {n.removeprefix("failed: "): c for n, c in counts.items()
                  if n.startswith("failed: ") and n not in fallback}
        if failed:
            parts.append(f"{sum(failed.values())} did not converge: " + _counted(failed))
        other = {n: c for n, c in counts.items() if n not in CONVERGED and n not in fallback
                 and not n.startswith("failed: ")}
        if other:
            parts.append(f"{sum(other.values())} stopped short of convergence: " + _counted(other))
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


def _counted(counts: dict) -> str:
    """``"A"`` for one status, ``"A 2, B 1"`` for several."""
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{n} {c}" for n, c in sorted(counts.items(), key=lambda kv: -kv[1]))


# --- input checks -----------------------------------------------------------------------
def _check_inputs(model: StateSpaceModel, time_s, Y, x0, P0):
    """The filters' checks (:func:`pendulum_rig.kalman.check_inputs`), plus at least two frames."""
    t, dt, Y, x0, P0 = check_inputs(model, time_s, Y, x0, P0)
    if t.size < 2:
        raise DataError(None, "time_s", "at least 2 sample times (s)", f"{t.size}")
    return t, dt, Y, x0, P0


def _huber_inflation(e: np.ndarray, sigma: np.ndarray, delta: float) -> float:
    """Factor on ``R`` that gives a quadratic update the pseudo-Huber loss's weight.

    The IRLS weight of ``rho(e) = d^2 (sqrt(1 + |e|^2/d^2) - 1)`` is
    ``rho'(|e|)/|e| = 1 / sqrt(1 + |e|^2/d^2)`` for the frame's normalised
    residual norm ``|e|``: the arrival-cost and covariance updates use
    ``R / weight``, so an outlier frame cannot pull the prior either.
    """
    z = e / sigma
    n2 = float(z @ z)
    if not math.isfinite(n2):                 # a missing channel (rare): drop it (3 us against 1 us)
        z = z[np.isfinite(z)]
        n2 = float(z @ z)
    return math.sqrt(1.0 + n2 / (delta * delta))


def _sqrt_information(P: np.ndarray) -> np.ndarray:
    """``S = L^-1`` with ``P = L L^T``, so that ``S^T S = P^-1`` (LAPACK: ~2 us on 4 x 4)."""
    c, info = _potrf(P, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"arrival covariance not positive definite (dpotrf info {info})")
    S, info = _trtri(c, lower=1)
    return S


# --- MHE --------------------------------------------------------------------------------
class MovingHorizonEstimator:
    """The MHE of one model, its window NLP built once (call :meth:`run` on any number of logs).

    Parameters
    ----------
    model : StateSpaceModel
    options : MHEOptions, keyword-only
    x_scale : array_like, shape (nx,), optional, keyword-only
        Reference state scale (each window is scaled by the arrival cost's
        std, floored at 1e-6 of this); default ``model.info["x_scale"]`` or ones.
    """

    def __init__(self, model: StateSpaceModel, *, options: MHEOptions = MHEOptions(), x_scale=None):
        self.model = model
        self.options = options
        if x_scale is None:
            x_scale = model.info.get("x_scale", np.ones(model.nx))
        self.problem = WindowProblem(model, options.horizon, x_scale, options=options.window_options())

    def run(self, time_s, Y, *, x0, P0, progress: Callable[[str], None] | None = None,
            method: str = "mhe", monitor: InnovationMonitor | None = None) -> EstimateResult:
        """Estimate the states at every frame of a log.

        Parameters
        ----------
        time_s : array_like, shape (T,)
            Frame times, s, strictly increasing (irregular spacing allowed).
        Y : array_like, shape (T, ny)
            Measurements (model output units); NaN = missing, per channel.
        x0 : array_like, shape (nx,)
            Prior mean of the state at ``time_s[0]``.
        P0 : array_like, shape (nx, nx)
            Its covariance.
        progress : callable, optional
            Called with a progress line (share done, time left) at most every
            5 s, and with the last frame (:class:`pendulum_rig.progress.Progress`).
        monitor : InnovationMonitor, optional
            Watches each frame's innovation for a sustained mismatch with the
            model (:mod:`mhe.monitor`); default one that raises
            :class:`~mhe.monitor.MismatchError` at the first.

        Returns
        -------
        EstimateResult
            With ``nis`` (each frame's innovation against the prediction
            from the frames before it) and ``mismatch``. Gross outliers
            (:data:`~mhe.monitor.GROSS_Z`) are treated as missing and flagged
            in ``outlier``.
        """
        m, prob, o = self.model, self.problem, self.options
        t, dt_all, Y, x0, P0 = _check_inputs(m, time_s, Y, x0, P0)
        Y = np.array(Y, dtype=float)                  # gross outliers are blanked in this copy
        m_all = np.isfinite(Y).sum(axis=1).astype(np.int8)   # measured channels per frame, before that
        if monitor is None:
            monitor = InnovationMonitor(t)
        elif monitor.z.shape != (t.size,):
            raise DataError(None, "monitor", f"an InnovationMonitor of this log's {t.size} frames",
                            f"one of {monitor.z.size} frames")
        T, N, nx, nw, ny = t.size, prob.N, m.nx, m.nw, m.ny
        est = prob.est_index
        ne = est.size
        na = nx + ne                                  # the arrival cost's size: x_0 and the parameters
        R = np.diag(m.sigma**2)
        q2 = m.q**2
        eye, eye_a = np.eye(nx), np.eye(na)
        sc_floor = 1e-6 * prob.x_scale                # keeps the scaling finite if a covariance collapses
        fin = np.isfinite(Y)
        frames = Frames(Y)
        dt_ext = np.append(dt_all, dt_all[-1])        # the last frame's "next interval", for its covariance
        # per-interval process-noise density and the window's disturbance scale, computed per frame
        # (two (T, nw) arrays would grow with the log: memory flat in its length)
        def Qd(i):
            return q2 / dt_all[i]
        Qa = np.zeros((na, na))                       # process noise of the augmented state, per interval
        drift2 = np.asarray(o.parameter_drift) ** 2

        # the NLP's parameter and variable vectors, filled in place
        sl = prob.parameter_slices()
        wbuf, Pbuf = prob.buffers()
        Pbuf[:] = 0.0
        Pbuf[sl["p"]] = m.p
        Yv = Pbuf[sl["Y"]].reshape(N, ny)
        Mv = Pbuf[sl["M"]].reshape(N, ny)
        DTv = Pbuf[sl["DT"]]
        Xrefv = Pbuf[sl["xref"]].reshape(N, nx)
        xscv = Pbuf[sl["xsc"]]
        pscv = Pbuf[sl["psc"]]
        pv = Pbuf[sl["p"]]
        xbv = Pbuf[sl["xbar"]]
        STv = Pbuf[sl["S"]].reshape(na, na)            # column-major storage: this view is S^T
        wsdv = Pbuf[sl["wsd"]].reshape(N - 1, nw)
        nz, nv = nx * N, nw * (N - 1)

        L = linearization_kernel(m)
        lin, lx, ldt, lp, l_xn, l_y = L.evaluate, L.x, L.dt, L.p, L.x_next, L.y
        A_v, G_v, H_v = L.A, L.G, L.H
        jac_p = Kernel(m.parameter_jacobians) if ne else None
        # theta_std counts the calibration's uncertainty (model.p_cov) without changing the estimate:
        # the "consider" covariance of the estimator's error (parameters re-estimated are not considered)
        ci = np.setdiff1d(m.consider_index(), est)
        nc = ci.size
        if nc:
            jac_c = jac_p if jac_p is not None else Kernel(m.parameter_jacobians)
            jc_x, jc_w, jc_dt, jc_p = jac_c.raw_in
            Fp_all = as_matrix(jac_c.raw_out[0], nx, m.np)
            Hp_all = as_matrix(jac_c.raw_out[1], ny, m.np)
            Cc = m.p_cov[np.ix_(ci, ci)]
            Pxx, Pxp = P0.copy(), np.zeros((nx, nc))
            Fp_prev = None

        # arrival prior of the window's first frame, over (x, re-estimated parameters)
        zbar = np.concatenate([x0, m.p[est]])
        Pbar = np.zeros((na, na))
        Pbar[:nx, :nx] = P0
        Pbar[nx:, nx:] = np.diag(np.asarray(o.prior_std) ** 2)
        p_hat = m.p.copy()
        Xg = np.tile(x0, (N, 1))                      # the warm start (reference trajectory)
        wbuf[:] = 0.0
        lam = None
        out_x = np.full((T, nx), np.nan)
        out_std = np.full((T, nx), np.nan)
        out_p = np.full((T, ne), np.nan) if ne else None
        step_s = np.full(T, np.nan)
        iters = np.zeros(T, dtype=int)
        codes: dict[str, int] = {}                    # status -> its code in frame_status
        frame_status = np.zeros(T, dtype=np.int16)
        Y_hat = np.full((T, ny), np.nan)              # h at each frame's best-informed estimate
        P_end = P0
        A_prev = G_prev = None
        x_new = x0
        nis_out = np.full(T, np.nan)
        gated = np.zeros(T, dtype=bool)
        clock = time.perf_counter
        # indented, as before: a sub-line of the command's own "mhe on ..." and summary lines
        report = Progress(progress, f"  {method}") if progress is not None else None
        for k in range(T):
            tic = clock()
            # the prediction of frame k from the frames before it (the filtering covariance along
            # the MHE's estimates): its innovation feeds the monitor, and a gross outlier is blanked
            # before any window sees it
            P_pred = P0 if k == 0 else A_prev @ P_end @ A_prev.T + (G_prev * Qd(k - 1)) @ G_prev.T
            idx = frames.index(k)
            if idx is not None:
                lx[:] = x_new
                ldt[0] = dt_ext[k]
                lin()
                nis_k = masked_nis(P_pred, Y[k], l_y, H_v, R, idx)
                m_k = ny if idx is True else idx.size
                nis_out[k] = nis_k
                if gross(nis_k, m_k):
                    gated[k] = True
                    Y[k] = np.nan
                    fin[k] = False
                    frames.fin[k] = False
                    frames.count[k] = 0
                    idx = None
                monitor.push(k, nis_k, m_k)
            n_real = min(k + 1, N)
            pad = N - n_real
            first = k - n_real + 1
            # window data; in start-up the first nodes are copies of frame 0 (dt = 0, masked)
            Yv[:pad] = 0.0
            Mv[:pad] = 0.0
            DTv[:pad] = 0.0
            wsdv[:pad] = 1.0
            np.copyto(Yv[pad:], Y[first:k + 1])
            Yv[pad:][~fin[first:k + 1]] = 0.0            # missing channels: masked, any finite value
            Mv[pad:] = fin[first:k + 1]
            DTv[pad:] = dt_all[first:k]
            wsdv[pad:] = np.sqrt(q2[None, :] / dt_all[first:k, None])
            xbv[:] = zbar[:nx]
            STv[:] = _sqrt_information(Pbar).T
            # the variables are corrections to the warm start in units of the arrival std
            sd = np.sqrt(np.diag(Pbar))
            if lam is not None:
                lam = lam * np.tile(np.maximum(sd[:nx], sc_floor) / xscv, N - 1)
            Xrefv[:] = Xg
            xscv[:] = np.maximum(sd[:nx], sc_floor)
            wbuf[:nz] = 0.0
            if ne:
                pscv[:] = np.maximum(sd[nx:], 1e-12 * np.abs(zbar[nx:]) + 1e-300)
                pv[est] = zbar[nx:]
                wbuf[nz + nv:] = 0.0
            lam_new, st, ok, it = prob.solve_in_place(lam if o.warm_start else None)
            if o.warm_start and lam_new is not None:
                lam = np.concatenate([lam_new[nx:], np.zeros(nx)])
            if not np.all(np.isfinite(wbuf)):
                ok, st = False, st + " (non-finite)"
                wbuf[:] = 0.0                          # keep the warm start
                lam = None
            key = st if ok else f"failed: {st}"
            c = codes.get(key)
            if c is None:
                c = codes[key] = len(codes)
            frame_status[k] = c
            iters[k] = it
            X = Xrefv + xscv * wbuf[:nz].reshape(N, nx)
            out_x[k] = X[-1]
            if ne:
                p_hat[est] = zbar[nx:] + pscv * wbuf[nz + nv:]
                out_p[k] = p_hat[est]
                lp[:] = p_hat                          # linearise at the estimated parameters
            # covariance of the filtering estimate, along the MHE's estimates (P_pred: above)
            if nc and k > 0:
                Pxx, Pxp = consider_predict(A_prev, Fp_prev, G_prev, Qd(k - 1), Pxx, Pxp, Cc)
            lx[:] = X[-1]
            ldt[0] = dt_ext[k]
            lin()
            x_new = l_xn.copy()
            A_prev, G_prev = A_v.copy(), G_v.copy()
            if nc:
                jc_x[:] = X[-1]
                jc_w[:] = 0.0
                jc_dt[0] = dt_ext[k]
                jc_p[:] = p_hat
                jac_c()
                Fp_prev = Fp_all[:, ci].copy()
            if idx is None:
                P_end = P_pred
            else:
                Rk = self._R(R, Y[k], l_y)
                if nc:
                    Pxx, Pxp = consider_update(P_pred, Pxx, Pxp, Cc, H_v, Hp_all[:, ci], Rk, idx)
                _, P_end, _, _, _ = masked_update(X[-1], P_pred, Y[k], l_y, H_v, Rk, idx, eye)
            out_std[k] = np.sqrt(np.maximum(np.diag(Pxx if nc else P_end), 0.0))
            if k + 1 < T:
                if pad == 0:
                    # slide: the arrival cost of the next window's first frame
                    zbar, Pbar = self._arrival(Y[first], frames.index(first), zbar, Pbar, X[0], p_hat,
                                               dt_all[first], Qd(first), L, jac_p, R, eye_a, Qa, drift2,
                                               Y_hat[first])
                # warm start of the next window: shift by one frame (same intervals, so the
                # scaled disturbances shift unchanged); the new last node is the prediction
                if o.warm_start:
                    Xg[:-1] = X[1:]
                    Xg[-1] = x_new
                    V = wbuf[nz:nz + nv].reshape(N - 1, nw)
                    V[:-1] = V[1:].copy()
                    V[-1] = 0.0
                else:  # cold start: every node at the prediction, no disturbance
                    Xg[:] = x_new
                    wbuf[nz:] = 0.0
            step_s[k] = clock() - tic
            if report is not None:
                report.update(k + 1, T, lambda: f"median {1e3 * np.nanmedian(step_s[:k + 1]):.2f} ms/frame")
        monitor.finish()
        # Outliers, judged on each frame's best-informed residual: at the window's estimate of the
        # frame as it left the window (recorded by the arrival update: the frame had N - 1 later
        # frames' data behind it), and, for the frames still in the final window, at that window's
        # estimate (X and n_real from the last iteration). The same test for either loss: with the
        # quadratic loss the frames were not down-weighted, but the user sees them.
        for j in range(n_real):
            lx[:] = X[N - n_real + j]
            lin()
            Y_hat[T - n_real + j] = l_y
        outlier = _residual_outliers(Y, Y_hat, m.sigma, o.huber_delta) | gated
        info = {"horizon": N, "solver": o.solver, "loss": o.loss, "q": m.q.tolist(), "sigma": m.sigma.tolist(),
                "warm_start": o.warm_start, "estimate": list(o.estimate), "huber_delta": o.huber_delta,
                "gross_outliers": int(gated.sum()),
                "innovation_ratio": noise_ratio(monitor.z, m_all), "sigma_mm": float(np.median(m.sigma))}
        return EstimateResult(time_s=t, x=out_x, x_std=out_std, state_names=m.state_names, method=method,
                              step_s=step_s, iterations=iters, frame_status=frame_status,
                              status_names=tuple(codes), outlier=outlier, info=info, parameters=out_p,
                              nis=nis_out, mismatch=monitor.mismatch)

    def _R(self, R, y, y_hat):
        """The measurement covariance of a frame: with the Huber loss, inflated by its IRLS weight."""
        if self.options.loss != "huber":
            return R
        return R * _huber_inflation(y - y_hat, self.model.sigma, self.options.huber_delta)

    def _arrival(self, y, idx, zbar, Pbar, x_hat, p_hat, dt, Qd, lin, jac_p, R, eye_a, Qa, drift2, y_hat_out):
        """The arrival-cost update: one EKF step of ``z = (x, parameters)`` linearised at the MHE's estimate.

        Measurement update of the prior ``(zbar, Pbar)`` with the outgoing
        frame ``y`` (Joseph form, ``h`` linearised at ``(x_hat, p_hat)``), then
        the prediction through ``F`` linearised at ``(x_hat, w = 0)``. With no
        re-estimated parameters ``z = x``. ``h(x_hat)`` is copied into
        ``y_hat_out`` (ny,) for the outlier test.
        """
        nx = x_hat.size
        est = self.problem.est_index
        lin.x[:] = x_hat
        lin.dt[0] = dt
        lin.evaluate()
        x_next, A, G, y_hat, H = lin.x_next, lin.A, lin.G, lin.y, lin.H
        y_hat_out[:] = y_hat
        F_a = eye_a.copy()
        F_a[:nx, :nx] = A
        H_a = H
        if est.size:
            jx, jw, jdt, jp = jac_p.raw_in
            jx[:] = x_hat
            jw[:] = 0.0
            jdt[0] = dt
            jp[:] = p_hat
            jac_p()
            F_a[:nx, nx:] = as_matrix(jac_p.raw_out[0], nx, self.model.np)[:, est]
            H_a = np.hstack([H, as_matrix(jac_p.raw_out[1], self.model.ny, self.model.np)[:, est]])
        z_hat = np.concatenate([x_hat, p_hat[est]])
        if idx is None:
            z_f, P_f = zbar, Pbar
        else:
            y_lin = y_hat + H_a @ (zbar - z_hat)
            z_f, P_f, _, _, _ = masked_update(zbar, Pbar, y, y_lin, H_a, self._R(R, y, y_hat), idx, eye_a)
        z_next = np.concatenate([x_next + F_a[:nx] @ (z_f - z_hat), z_f[nx:]])
        Qa[:nx, :nx] = (G * Qd) @ G.T
        Qa[nx:, nx:] = np.diag(drift2 * dt)
        P_next = F_a @ P_f @ F_a.T + Qa
        return z_next, 0.5 * (P_next + P_next.T)


def mhe(model: StateSpaceModel, time_s, Y, *, x0, P0, options: MHEOptions = MHEOptions(), x_scale=None,
        progress: Callable[[str], None] | None = None) -> EstimateResult:
    """Moving-horizon estimation of a log (builds a :class:`MovingHorizonEstimator` and runs it once).

    Parameters
    ----------
    model : StateSpaceModel
    time_s : array_like, shape (T,)
    Y : array_like, shape (T, ny)
    x0, P0 : array_like, shapes (nx,), (nx, nx), keyword-only
        The prior of the first frame's state.
    options : MHEOptions, keyword-only
    x_scale : array_like, shape (nx,), optional, keyword-only
    progress : callable, optional, keyword-only
        As for :meth:`MovingHorizonEstimator.run`.
    """
    return MovingHorizonEstimator(model, options=options, x_scale=x_scale).run(time_s, Y, x0=x0, P0=P0,
                                                                                progress=progress)


# --- full-log smoother ------------------------------------------------------------------
def smooth(model: StateSpaceModel, time_s, Y, *, x0, P0, initial=None, loss: str = "huber",
           huber_delta: float = 3.0, max_iter: int = 100, x_scale=None,
           progress: Callable[[str], None] | None = None) -> EstimateResult:
    """The full-log smoother: the window NLP over the whole trial, solved by IPOPT.

    Parameters
    ----------
    model : StateSpaceModel
    time_s, Y, x0, P0
        As :meth:`MovingHorizonEstimator.run`; the prior is on ``time_s[0]``.
    initial : array_like, shape (T, nx), optional
        Initial guess of the trajectory (e.g. an EKF run); default ``x0``
        propagated by the model.
    loss, huber_delta
        Measurement loss (see :class:`mhe.window.WindowOptions`); the robust
        one by default, as the MHE's (the same accuracy on clean logs, and a
        ghost marker cannot bend the whole smoothed trajectory).

    Returns
    -------
    EstimateResult
        ``x_std`` from an RTS pass linearised at the smoothed trajectory
        (with the Huber loss, each frame's ``R`` inflated by its IRLS weight).
        A failed solve is not raised: every frame's status is ``failed: ...``.
    """
    m = model
    t, dt, Y, x0, P0 = _check_inputs(m, time_s, Y, x0, P0)
    T, nx, nw = t.size, m.nx, m.nw
    if x_scale is None:
        x_scale = m.info.get("x_scale", np.ones(nx))
    tic = time.perf_counter()
    prob = WindowProblem(m, T, x_scale, options=WindowOptions(solver="ipopt", loss=loss, huber_delta=huber_delta,
                                                             max_iter=max_iter, tol=1e-8))
    build_s = time.perf_counter() - tic
    q2 = m.q**2
    wsd = np.sqrt(q2[None, :] / dt[:, None])
    mask = np.isfinite(Y)
    if initial is None:
        X0 = np.empty((T, nx))
        X0[0] = x0
        for k in range(T - 1):
            X0[k + 1] = np.asarray(m.fast_step(X0[k], np.zeros(nw), dt[k], m.p)).ravel()
    else:
        X0 = np.asarray(initial, dtype=float)
        if X0.shape != (T, nx):
            raise DataError(None, "initial", f"shape ({T}, {nx})", f"shape {X0.shape}")
        X0 = np.where(np.isfinite(X0), X0, x0)
    xsc = np.asarray(x_scale, dtype=float)
    Pv = prob.pack_parameters(np.where(mask, Y, 0.0), mask.astype(float), dt, X0, xsc, x0, _sqrt_information(P0),
                              m.p, wsd)
    if progress is not None:
        progress(f"  smoother: {T} frames, {prob.nV} variables, solving with IPOPT")
    w, _, st, ok, it = prob.solve(Pv, np.zeros(prob.nV))   # z = 0: start at the initial trajectory
    X, W, _ = prob.unpack_variables(w, X0, xsc, wsd)
    solve_s = time.perf_counter() - tic - build_s
    x_std, Y_hat = _rts_std(m, t, dt, X, Y, P0, huber_delta if loss == "huber" else None)
    if progress is not None:
        progress(f"  smoother: {st}, {it} iterations, {solve_s:.1f} s")
    # one solve for the whole log: every frame carries its status; outliers by the MHE's test,
    # on the residual at the smoothed estimate (the best-informed one there is)
    return EstimateResult(time_s=t, x=X, x_std=x_std, state_names=m.state_names, method="smoother",
                          step_s=np.full(T, np.nan), iterations=np.zeros(T, dtype=int),
                          status_names=(st if ok else f"failed: {st}",),
                          outlier=_residual_outliers(Y, Y_hat, m.sigma, huber_delta),
                          info={"iterations": it, "build_s": build_s, "solve_s": solve_s, "q": m.q.tolist(),
                                "sigma": m.sigma.tolist(), "loss": loss, "huber_delta": huber_delta, "W": W})


def _rts_std(m: StateSpaceModel, t, dt, X, Y, P0, huber_delta=None) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed state std: a forward covariance pass and the RTS backward pass, both linearised at ``X``.

    With ``huber_delta`` (the Huber loss) each frame's ``R`` is inflated by its IRLS weight at
    ``X``, as in the MHE. Returns the std (T, nx) and ``h(X)`` (T, ny).
    """
    T, nx = X.shape
    L = linearization_kernel(m)
    lin, lx, ldt, y_lin, A, G, H = L.evaluate, L.x, L.dt, L.y, L.A, L.G, L.H
    R = np.diag(m.sigma**2)
    frames = Frames(Y)
    eye = np.eye(nx)
    q2 = m.q**2
    Pf = np.empty((T, nx, nx))
    Y_hat = np.empty((T, m.ny))
    P = P0
    for k in range(T):
        lx[:] = X[k]
        ldt[0] = dt[k] if k < T - 1 else 0.0
        lin()                                       # h, H at X[k]; A, G over the next interval
        Y_hat[k] = y_lin
        idx = frames.index(k)
        if idx is not None:
            Rk = R if huber_delta is None else R * _huber_inflation(Y[k] - Y_hat[k], m.sigma, huber_delta)
            _, P, _, _, _ = masked_update(X[k], P, Y[k], y_lin, H, Rk, idx, eye)
        Pf[k] = P
        if k < T - 1:
            P = A @ P @ A.T + (G * (q2 / dt[k])) @ G.T
    smoothed = rts_smoother(m, FilterResult(time_s=t, x=X, P=Pf, x_pred=X, P_pred=Pf, nis=np.full(T, np.nan),
                                            loglik=float("nan"), method="smoother", state_names=m.state_names,
                                            step_s=np.zeros(T)))
    return np.sqrt(np.maximum(np.einsum("kii->ki", smoothed.P), 0.0)), Y_hat
