"""Moving-horizon estimation on a :class:`~pendulum_rig.statespace.StateSpaceModel`.

MHE (:class:`MovingHorizonEstimator`, verb :func:`mhe`). At each frame ``k``
the window NLP (:mod:`mhe.window`) is solved over the last ``N`` samples
``k-N+1 .. k`` and the estimate of frame ``k`` is the window's last node (the
filtering estimate). Start-up: while fewer than ``N`` frames exist, the
window's first nodes are copies of frame 0 joined by intervals of zero length
(an RK4 step over ``dt = 0`` is the identity) with their measurements masked,
so the same NLP serves from frame 0 on and no frame is thrown away.

Arrival cost (:class:`mhe._arrival.ArrivalCost`). The prior on the window's
first node, ``1/2 |S (x_0 - xbar)|^2`` with ``S^T S = P^-1``, is updated every
time the window slides, by an EKF step linearised at the MHE's own solution
(the outgoing frame's measurement, then the prediction through ``F``). On a
linear model with Gaussian noise this arrival cost is exactly the Kalman
filter's prediction: the MHE then equals the Kalman filter at the window's
end (tested).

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

The frame loop is :mod:`mhe._stepper` (one frame's steps) inside
:mod:`mhe._loop` (the frames of a log or a stream): a run over a log is the
online estimator (:class:`mhe.online.OnlineEstimator`) fed its frames. With
the compiled engine (:attr:`MHEOptions.engine`, the default for the
Gauss-Newton solvers) the frame is :mod:`mhe._frame`'s one generated
function, the window's QP solved by :mod:`mhe._riccati`'s Kalman/RTS
recursion; the numbers agree with the Python stepper to rounding.

The full-log smoother (:func:`mhe.smoother.smooth`) is the same NLP over the
whole trial; :class:`~mhe.result.EstimateResult` is what both return.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import TYPE_CHECKING, cast
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError
from pendulum_rig.gaussian import as_matrix
from pendulum_rig.kernels import Kernel
from pendulum_rig.progress import Progress, ProgressOption
from pendulum_rig.statespace import StateSpaceModel

from ._arrival import huber_inflation
from ._loop import FrameLoop
from ._monitor import InnovationMonitor
from ._frame import CompiledStepper, FrameKernels
from ._stepper import Stepper, WindowStepper, non_finite  # noqa: F401  (non_finite: the MHE's status of a non-finite window)
from .result import EstimateResult
from .window import WindowOptions, WindowProblem, check_log

if TYPE_CHECKING:
    from identification import Calibration

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_HORIZON", "MAX_HORIZON", "MHEOptions", "MovingHorizonEstimator", "mhe", "horizon_for",
           "with_rig_horizon"]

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

#: How a frame is computed (:attr:`MHEOptions.engine`).
ENGINES = ("auto", "compiled", "python")



@dataclass(frozen=True)
class MHEOptions:
    """Options of the moving-horizon estimator.

    Attributes
    ----------
    horizon : int or None, default None
        Samples per window ``N``. None: the rig's window, :func:`horizon_for`
        (at least :data:`DEFAULT_HORIZON` samples and one period of the
        slider's resonance at the log's rate), chosen where the rate is known
        (:func:`mhe.estimate`, :class:`mhe.OnlineEstimator`, and so every
        command); a :class:`MovingHorizonEstimator` built directly takes
        :data:`DEFAULT_HORIZON` for None (a model alone has no rate).
    window : WindowOptions, default WindowOptions()
        The window NLP and its solver (:class:`mhe.window.WindowOptions`):
        ``solver``, ``loss`` (the robust ``huber`` by default: it costs no
        accuracy on clean logs and keeps ghost markers and swaps out of the
        estimate, ``scripts/bench_loss.py``), ``huber_delta`` (also the outlier
        test, :func:`~mhe.result.outlier_threshold`, for either loss), the
        iteration limits and tolerances, and the parameters re-estimated with
        the states (``estimate``, ``prior_std``: the arrival cost is then over
        ``(x_0, parameters)`` and its update the EKF step of the augmented
        state, so the information about a parameter accumulates from window to
        window, and a parameter the data cannot see stays at the calibration).
    warm_start : bool, default True
        Shift the previous solution (primal and dual); False starts every
        window cold, all its nodes at the model's prediction of the previous
        estimate and no disturbance.
    parameter_drift : tuple of float
        Random-walk std per sqrt(s) of each parameter re-estimated (``window.estimate``)
        in the arrival cost's update (default 0: constant parameters).
    engine : {"auto", "compiled", "python"}, default "auto"
        How a frame is computed: ``compiled``, the whole frame (slide, arrival cost,
        prediction, Gauss-Newton iterations by the structured Kalman/RTS solve, covariance)
        in one generated C function per frame (:mod:`mhe._frame`), for the ``gauss-newton``
        and ``rti`` solvers without re-estimated parameters; ``python``, the same steps as
        numpy and CasADi calls around the window's sparse-QR Gauss-Newton kernel
        (:mod:`mhe._stepper`; every solver and option). ``auto``: compiled where it applies.
        The two agree to rounding (tested).
    """

    horizon: int | None = None
    window: WindowOptions = WindowOptions()
    warm_start: bool = True
    parameter_drift: tuple[float, ...] = ()
    engine: str = "auto"

    def __post_init__(self) -> None:
        n = self.horizon
        whole = isinstance(n, (int, np.integer)) and not isinstance(n, bool)
        if n is not None and not (whole and 2 <= n <= MAX_HORIZON):
            raise DataError(None, "horizon", f"an integer number of samples from 2 to {MAX_HORIZON} (MAX_HORIZON), "
                            "or None (the rig's: horizon_for)", repr(self.horizon))
        if not isinstance(self.window, WindowOptions):
            raise DataError(None, "window", "a WindowOptions", type(self.window).__name__)
        n_est = len(self.window.estimate)
        drift = tuple(float(v) for v in self.parameter_drift) or (0.0,) * n_est
        if len(drift) != n_est or any(not (v >= 0) for v in drift):
            raise DataError(None, "parameter_drift", f"{n_est} non-negative values "
                            "(one per re-estimated parameter)", repr(self.parameter_drift))
        object.__setattr__(self, "parameter_drift", drift)
        if self.engine not in ENGINES:
            raise DataError(None, "engine", f"one of {ENGINES}", repr(self.engine))
        if self.engine == "compiled" and not self.compiled_applies:
            raise DataError(None, "engine", "'compiled' with the gauss-newton or rti solver and no re-estimated "
                            "parameters (else 'auto' or 'python')",
                            f"solver {self.window.solver!r}, estimate {list(self.window.estimate)}")

    @property
    def compiled_applies(self) -> bool:
        """Whether the compiled frame step covers these options (the solver and no re-estimated parameters)."""
        return self.window.solver in ("gauss-newton", "rti") and not self.window.estimate

    @property
    def uses_compiled(self) -> bool:
        """Whether frames run as the compiled step (``engine`` and :attr:`compiled_applies`)."""
        return self.engine != "python" and self.compiled_applies


# --- MHE --------------------------------------------------------------------------------
@dataclass
class _Views:
    """Views into the window NLP's parameter vector, filled in place frame by frame."""

    Y: np.ndarray
    M: np.ndarray
    DT: np.ndarray
    xnom: np.ndarray
    xsc: np.ndarray
    psc: np.ndarray
    p: np.ndarray
    xbar: np.ndarray
    ST: np.ndarray                                    # column-major storage of S: this view is S^T
    wsd: np.ndarray


@dataclass
class _Consider:
    """What the "consider" covariance needs: the parameter Jacobians' kernel, the considered entries."""

    kernel: Kernel
    index: np.ndarray                                 # entries of p considered (not re-estimated)
    C: np.ndarray                                     # their covariance
    F_p: np.ndarray                                   # (nx, np) view of dF/dp
    H_p: np.ndarray                                   # (ny, np) view of dh/dp


def horizon_for(calibration: Calibration, rate_hz: float) -> int:
    """The rig's MHE window at a frame rate: at least one period of the slider's resonance.

    The information about theta is carried by the slider's motion (the
    module docstring), so a window should hold at least one of its periods:
    ``N = ceil(rate_hz * 2 pi / Omega_r)`` samples (``Omega_r`` the slider's
    natural frequency, rad/s, :attr:`pendulum_rig.NondimensionalParameters.Omega_r`),
    and never fewer than :data:`DEFAULT_HORIZON` nor more than :data:`MAX_HORIZON`.
    On the sample rig (a 9.8 Hz slider at 100 Hz) that is 20; on a slow
    slider at 60 Hz (1.46 Hz: 41 samples a period) 42, where 20 samples, half a
    period, left the MHE at 1.50x the smoother's error against 1.10x with 40
    (README, "Why the MHE is behind the smoother").

    Parameters
    ----------
    calibration : identification.Calibration
        The rig's parameters (``Omega_r``).
    rate_hz : float
        The log's frame rate, Hz.

    Returns
    -------
    int
        The window, samples.

    Raises
    ------
    DataError
        ``rate_hz`` not a positive finite number.
    """
    if not (isinstance(rate_hz, (int, float, np.floating)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise DataError(None, "rate_hz", "a positive frame rate in Hz", repr(rate_hz))
    omega = float(calibration.parameters.Omega_r)
    if not (math.isfinite(omega) and omega > 0):
        return DEFAULT_HORIZON
    period = math.ceil(float(rate_hz) * 2.0 * math.pi / omega - 1e-9)   # (a whole number of samples stays one)
    return int(min(MAX_HORIZON, max(DEFAULT_HORIZON, period)))


def with_rig_horizon(options: MHEOptions, calibration: Calibration, rate_hz: float) -> MHEOptions:
    """``options`` with the rig's window (:func:`horizon_for`) where its horizon is None, else as they are."""
    if options.horizon is not None:
        return options
    return dataclasses.replace(options, horizon=horizon_for(calibration, rate_hz))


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

    def __init__(self, model: StateSpaceModel, *, options: MHEOptions = MHEOptions(),
                 x_scale: ArrayLike | None = None):
        self.model = model
        if options.horizon is None:    # no rate here to choose the rig's window by (see MHEOptions.horizon)
            options = dataclasses.replace(options, horizon=DEFAULT_HORIZON)
        self.options = options
        if x_scale is None:
            x_scale = model.info.get("x_scale", np.ones(model.nx))
        self.problem = WindowProblem(model, cast(int, options.horizon), x_scale, options=options.window)
        self._frames: FrameKernels | None = None

    def stepper(self, x0: np.ndarray, P0: np.ndarray) -> Stepper:
        """A fresh per-frame MHE of one log from the prior ``(x0, P0)``: compiled or Python (``engine``)."""
        if self.options.uses_compiled:
            compiled: Stepper = CompiledStepper(self, x0, P0)   # (the type checker holds both to Stepper)
            return compiled
        python: Stepper = WindowStepper(self, x0, P0)
        return python

    def _frame_kernels(self) -> FrameKernels:
        """The compiled frame functions, built (and C-compiled, cached on disk) at first use."""
        if self._frames is None:
            self._frames = FrameKernels(self)
        return self._frames

    def run(self, time_s: ArrayLike, Y: ArrayLike, *, x0: ArrayLike, P0: ArrayLike,
            progress: ProgressOption = None, method: str = "mhe",
            monitor: InnovationMonitor | None = None) -> EstimateResult:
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
        progress : callable(str), bool or None, default None
            A progress line (share done, time left) at most every 5 s and at the
            last frame, to logging (``mhe.horizon``, INFO) and to a callable;
            ``None`` adds a bar where a person watches, ``True`` always, ``False``
            is silent (:data:`pendulum_rig.progress.ProgressOption`).
        method : str, default "mhe"
            The method named in the result and the progress lines.
        monitor : InnovationMonitor, optional
            Watches each frame's innovation for a sustained mismatch with the
            model (:mod:`mhe._monitor`); default one that raises
            :class:`~mhe._monitor.MismatchError` at the first.

        Returns
        -------
        EstimateResult
            With ``nis`` (each frame's innovation against the prediction
            from the frames before it) and ``mismatch``. Gross outliers
            (:data:`~pendulum_rig.gaussian.GROSS_Z`) are treated as missing and flagged
            in ``outlier``.
        """
        t, _, Y, x0, P0 = check_log(self.model, time_s, Y, x0, P0)
        if monitor is None:
            monitor = InnovationMonitor(t)
        elif monitor.z is None or monitor.z.shape != (t.size,):
            raise DataError(None, "monitor", f"an InnovationMonitor of this log's {t.size} frames",
                            "one of another length" if monitor.z is not None else "a stream's monitor")
        # indented, as before: a sub-line of the command's own "mhe on ..." and summary lines
        report = Progress.of(progress, f"  {method}", log)
        loop = FrameLoop(self, prior=(x0, P0), monitor=monitor, restart_after_s=None)
        return loop.run(t, Y, method=method, progress=report)

    # --- the steps of a run ---------------------------------------------------------------
    def _views(self) -> _Views:
        """The NLP's parameter vector cleared, ``p`` at the model's, and views of its blocks."""
        m, prob = self.model, self.problem
        N, nx, nw, ny = prob.N, m.nx, m.nw, m.ny
        na = nx + prob.est_index.size
        sl = prob.parameter_slices()
        _, Pbuf = prob.buffers()
        Pbuf[:] = 0.0
        Pbuf[sl["p"]] = m.p
        return _Views(Y=Pbuf[sl["Y"]].reshape(N, ny), M=Pbuf[sl["M"]].reshape(N, ny), DT=Pbuf[sl["DT"]],
                      xnom=Pbuf[sl["xnom"]].reshape(N, nx), xsc=Pbuf[sl["xsc"]], psc=Pbuf[sl["psc"]],
                      p=Pbuf[sl["p"]], xbar=Pbuf[sl["xbar"]], ST=Pbuf[sl["S"]].reshape(na, na),
                      wsd=Pbuf[sl["wsd"]].reshape(N - 1, nw))

    def _consider(self, jac_p: Kernel | None) -> _Consider | None:
        """theta_std counts the calibration's uncertainty (model.p_cov) without changing the estimate:
        the "consider" covariance of the estimator's error (parameters re-estimated are not considered)."""
        m = self.model
        ci = self._consider_index()
        if not ci.size:
            return None
        assert m.p_cov is not None  # (ci: the entries with a covariance)
        kernel = jac_p if jac_p is not None else Kernel(m.parameter_jacobians)
        return _Consider(kernel=kernel, index=ci, C=m.p_cov[np.ix_(ci, ci)],
                         F_p=as_matrix(kernel.raw_out[0], m.nx, m.np), H_p=as_matrix(kernel.raw_out[1], m.ny, m.np))

    def _consider_index(self) -> np.ndarray:
        """Entries of ``p`` the std counts: those with a calibration covariance, not re-estimated."""
        return np.setdiff1d(self.model.consider_index(), self.problem.est_index)

    def _R(self, R: np.ndarray, y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
        """The measurement covariance of a frame: with the Huber loss, inflated by its IRLS weight."""
        w = self.options.window
        if w.loss != "huber":
            return R
        return cast(np.ndarray, R * huber_inflation(y - y_hat, self.model.sigma, w.huber_delta))


def mhe(model: StateSpaceModel, time_s: ArrayLike, Y: ArrayLike, *, x0: ArrayLike, P0: ArrayLike,
        options: MHEOptions = MHEOptions(), x_scale: ArrayLike | None = None,
        progress: ProgressOption = None) -> EstimateResult:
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

