"""The MHE's frame loop around :class:`mhe._stepper.WindowStepper`: a log's frames one at a time.

:class:`FrameLoop` is what the offline run over a log
(:meth:`mhe.horizon.MovingHorizonEstimator.run`, :func:`mhe.estimate.estimate`)
and the online estimator (:class:`mhe.online.OnlineEstimator`) both are: the
offline run pushes every frame of the log and then :meth:`FrameLoop.finish`,
so the two give the same numbers by construction. It adds to the stepper:

*the start* (``prior=None``)
    Frames before the first one with the slider marker have no estimate
    (their rows are NaN). From that frame on, frames are held until
    ``prior_frames`` of them have the marker; the prior is the straight line
    through them (:func:`pendulum_rig.marker_states.initial_prior`), and the
    held frames are then estimated at once. A stream's first few frames wait
    ``prior_frames - 1`` frame intervals, once.
*rejected frames*
    A frame whose time is not after the last accepted one (out of order, or
    the same frame twice) is dropped and counted, never reordered.
*pauses* (``rate_hz``)
    An interval longer than 1.5 frame intervals (a stream that stalled, a
    log with a hole in its time column) is bridged by frames with no
    measurement at the frame rate, estimated like a gap (the prediction, its
    covariance growing); they give no rows. A pause longer than
    ``restart_after_s`` starts the estimator again from the next frames (a
    prediction over that long carries nothing).
*rows that are final*
    A frame's outlier flag needs its best-informed residual (when it leaves
    the window, N - 1 frames later), and its mismatch flag the monitor's
    second of frames after it (:meth:`mhe._monitor.InnovationMonitor.oldest`).
    :meth:`FrameLoop.pop_settled` hands over the rows that are final, in
    order; the estimate of every frame is available at once from
    :meth:`FrameLoop.push`.
*a log at once* (:meth:`FrameLoop.run` with the compiled engine)
    The steps are queued and taken in calls of the whole-log kernel
    (:meth:`mhe._frame.CompiledStepper.steps`), up to
    :data:`~mhe._frame.LOG_CHUNK` frames a call; the rows are the same.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np

from pendulum_rig import DataError
from pendulum_rig.marker_states import initial_prior

from ._frame import LOG_CHUNK
from ._monitor import InnovationMonitor, noise_ratio
from ._stepper import Mode, Stepper
from .result import NO_SOLVER, EstimateResult, residual_outliers

if TYPE_CHECKING:
    from pendulum_rig.geometry import Geometry

    from pendulum_rig.progress import Progress
    from pendulum_rig.statespace import StateSpaceModel
    from pendulum_rig.status import Status

    from .window import WindowOptions, WindowProblem

__all__ = ["BRIDGE_FACTOR", "RESTART_AFTER_S", "Estimator", "FrameLoop", "Row", "innovation_z"]

#: An interval longer than this many frame intervals is a pause: it is bridged at the frame rate.
BRIDGE_FACTOR = 1.5
#: A pause longer than this (s) restarts the estimator from the next frames instead (10 s of
#: prediction, 1,000 bridging frames at 100 Hz: longer than any transient of the rig, and about a
#: second of work to bridge).
RESTART_AFTER_S = 10.0


def _median_ms(step_s: np.ndarray) -> str:
    done = step_s[np.isfinite(step_s)]
    return f"median {1e3 * np.median(done):.2f} ms/frame" if done.size else "started"


def innovation_z(nis, m) -> np.ndarray:
    """``sqrt(nis / m)`` per frame as the monitor takes it (NaN where nothing was measured)."""
    nis = np.asarray(nis, dtype=float)
    m = np.asarray(m)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(np.isfinite(nis) & (nis >= 0), np.sqrt(np.abs(nis) / np.maximum(m, 1)), np.inf)
    return np.where(m > 0, z, np.nan)


@dataclass(eq=False)
class Row:
    """One frame's row: its estimate at once, its outlier and mismatch flags once final."""

    k: int                                            # the frame's number (pushed and accepted)
    time_s: float
    x: np.ndarray                                     # (nx,), theta in the output convention
    std: np.ndarray
    p: np.ndarray | None
    step_s: float
    iterations: int
    status: Status
    nis: float
    m: int                                            # measured channels (before the outlier tests)
    gated: bool                                       # a gross outlier (innovation) or absurd coordinate
    y: np.ndarray | None = None                       # the measurement as used (for the residual)
    y_hat: np.ndarray | None = None                   # h at the best-informed estimate (once known)
    step: int = -1                                    # the stepper's index (-1: no estimate)
    outlier: bool = False
    mismatch: bool = False


class _Options(Protocol):
    """What the loop reads of :class:`mhe.horizon.MHEOptions`."""

    @property
    def window(self) -> WindowOptions: ...
    @property
    def warm_start(self) -> bool: ...
    @property
    def uses_compiled(self) -> bool: ...


class Estimator(Protocol):
    """What the loop needs of the MHE: :class:`mhe.horizon.MovingHorizonEstimator` is one (a protocol,
    not an import of it: :mod:`mhe.horizon` imports this module, for its offline run)."""

    @property
    def model(self) -> StateSpaceModel: ...
    @property
    def problem(self) -> WindowProblem: ...
    @property
    def options(self) -> _Options: ...
    def stepper(self, x0: np.ndarray, P0: np.ndarray) -> Stepper: ...


class FrameLoop:
    """Frames pushed one at a time through the MHE (see the module docstring).

    Parameters
    ----------
    estimator : Estimator
        A :class:`mhe.horizon.MovingHorizonEstimator`.
    prior : tuple (x0, P0), optional, keyword-only
        The prior of the first frame's state; default from the first
        tracked frames (needs ``geometry``).
    geometry : Geometry, optional, keyword-only
        For that prior.
    rate_hz : float, optional, keyword-only
        The frame rate: pauses are bridged at it (default: none are).
    monitor : InnovationMonitor, optional, keyword-only
        Default one that raises at a sustained mismatch.
    theta_offset : float, default 0, keyword-only
        Added to theta in every row (the calibration's output convention).
    absurd : float, optional, keyword-only
        Coordinates beyond this are gross outliers before any arithmetic.
    restart_after_s : float, keyword-only
    prior_frames : int, default 5, keyword-only
    """

    def __init__(self, estimator: Estimator, *, prior: tuple[np.ndarray, np.ndarray] | None = None,
                 geometry: Geometry | None = None, rate_hz: float | None = None,
                 monitor: InnovationMonitor | None = None, theta_offset: float = 0.0, absurd: float | None = None,
                 restart_after_s: float | None = RESTART_AFTER_S, prior_frames: int = 5):
        if prior is None and geometry is None:
            raise DataError(None, "prior", "a prior (x0, P0) or the geometry to make one from", "neither")
        self.estimator = estimator
        self.model = estimator.model
        self.prior = prior
        self.geometry = geometry
        self.rate_hz = rate_hz
        self.monitor = monitor if monitor is not None else InnovationMonitor(rate_hz=rate_hz)
        names = self.model.state_names
        self.i_theta = names.index("theta_rad") if "theta_rad" in names and theta_offset else None
        self.theta_offset = float(theta_offset)
        self.absurd = absurd
        self.restart_after_s = restart_after_s
        self.prior_frames = prior_frames
        self.codes: dict = {}                         # Status -> code, for the whole run
        self.k = 0                                    # frames accepted
        self.t_last = -math.inf
        self.rejected = {"out_of_order": 0, "duplicate": 0}
        self.bridged = 0                              # frames inserted to bridge pauses
        self.restarts = 0
        self.gross = 0
        self._stepper: Any = None                     # a Stepper: WindowStepper or CompiledStepper (steps())
        self._queue: list | None = None               # a log's steps waiting for one compiled call (run)
        self._held: list = []                         # start-up: (row, y) until the prior's frames are in
        self._n_held_tracked = 0
        self._pending: collections.deque[Row] = collections.deque()
        self._awaiting: dict[int, Row] = {}          # stepper index -> row still in the window
        self._t_step: float | None = None             # time of the stepper's last frame
        self.first_tracked: int | None = None
        self._nx = self.model.nx
        self._ne = estimator.problem.est_index.size
        self._delta = estimator.options.window.huber_delta
        self._sigma = self.model.sigma

    # --- frames in ------------------------------------------------------------------------
    def push(self, time_s: float, y: np.ndarray, *, mode: Mode = "converged") -> list[Row]:
        """One frame: its row (and those of held frames estimated now); [] when it was rejected.

        Parameters
        ----------
        time_s : float
            The frame's time, s.
        y : array_like (ny,)
            Its measurement, NaN = missing.
        mode : {"converged", "rti", "predict"}, keyword-only
            How its window is solved (and those of the frames bridging a pause before it).
        """
        t = float(time_s)
        if not t > self.t_last:
            if t == self.t_last:
                self.rejected["duplicate"] += 1
            else:
                self.rejected["out_of_order"] += 1   # NaN times too: not after the last one
            return []
        y = np.array(y, dtype=float).reshape(-1)
        absurd = False
        if self.absurd is not None and (np.abs(y) > self.absurd).any():      # NaN compares False
            y[:] = np.nan
            absurd = True
        k = self.k
        self.k += 1
        self.t_last = t
        tracked = bool(np.isfinite(y).all()) and y.size > 0
        if (self._stepper is not None and self.restart_after_s is not None
                and t - cast(float, self._t_step) > self.restart_after_s):
            self._close_stepper()
            self.restarts += 1
        row = Row(k=k, time_s=t, x=np.full(self._nx, np.nan), std=np.full(self._nx, np.nan),
                  p=None if not self._ne else np.full(self._ne, np.nan), step_s=math.nan, iterations=0,
                  status=NO_SOLVER, nis=math.nan, m=int(np.isfinite(y).sum()), gated=absurd)
        self._pending.append(row)
        if self._stepper is None and self.prior is None:
            if not self._held and not tracked:
                self._code(NO_SOLVER)
                row.m = 0                             # nothing predicted: no innovation
                return [row]                          # before the first tracked frame: no estimate
            if self.first_tracked is None:
                self.first_tracked = k
            self._held.append((row, y))
            self._n_held_tracked += tracked
            if self._n_held_tracked < self.prior_frames:
                return []
            return self._start(mode)
        if self._stepper is None:
            assert self.prior is not None  # (else held above until the prior's frames are in)
            self._stepper = self.estimator.stepper(*self.prior)
            self._t_step = None
        self._step(row, y, mode)
        return [row]

    def _start(self, mode: Mode) -> list[Row]:
        """The prior from the held frames, then the held frames estimated."""
        rows = [r for r, _ in self._held]
        ts = np.array([r.time_s for r in rows])
        Y = np.array([y for _, y in self._held])
        assert self.geometry is not None  # no prior given: the geometry makes it (__init__)
        x0, P0 = initial_prior(ts, Y, self.geometry)
        self._stepper = self.estimator.stepper(x0, P0)
        self._t_step = None
        held, self._held, self._n_held_tracked = self._held, [], 0
        for r, y in held:
            self._step(r, y, mode)
        return rows

    def _step(self, row: Row, y: np.ndarray, mode: Mode) -> None:
        st = self._stepper
        if self._t_step is None:
            dt = 0.0
        else:
            dt = row.time_s - self._t_step
            if self.rate_hz is not None and dt * self.rate_hz > BRIDGE_FACTOR:
                n = max(2, round(dt * self.rate_hz))
                h = dt / n
                blank = np.full(y.size, np.nan)
                for _ in range(n - 1):
                    self._run(st, h, blank, mode, None)
                self.bridged += n - 1
                dt = h
        self._run(st, dt, y, mode, row)
        self._t_step = row.time_s

    def _run(self, st, dt: float, y: np.ndarray, mode: Mode, row: Row | None) -> None:
        """One step now, or queued for the whole-log kernel (:meth:`run` with the compiled engine)."""
        if self._queue is None:
            self._take(st.step(dt, y, mode=mode), row)
            return
        self._queue.append((dt, y, mode, row))
        if len(self._queue) >= LOG_CHUNK:
            self._drain()

    def _drain(self) -> None:
        """The queued steps in calls of the whole-log kernel, their records taken in order."""
        q = self._queue
        if not q:
            return
        self._queue = []
        recs = self._stepper.steps([d for d, _, _, _ in q], np.array([y for _, y, _, _ in q]), [m for _, _, m, _ in q])
        for rec, (_, _, _, row) in zip(recs, q, strict=True):
            self._take(rec, row)

    def _take(self, rec, row: Row | None) -> None:
        """A step's record into its row (None: a bridging frame) and the left frame's residual."""
        if rec.left is not None:
            r = self._awaiting.pop(rec.index - self._stepper.N, None)
            if r is not None:
                r.y_hat = rec.left
        if row is None:
            return
        x = rec.x
        if self.i_theta is not None:
            x = x.copy()
            x[self.i_theta] += self.theta_offset
        row.x, row.std, row.p, row.step_s, row.iterations = x, rec.std, rec.p, rec.step_s, rec.iterations
        row.status, row.nis, row.y, row.step = rec.status, rec.nis, rec.y, rec.index
        row.gated = row.gated or rec.gated
        self.gross += rec.gated
        self._code(rec.status)
        self._awaiting[rec.index] = row
        self.monitor.push(row.k, rec.nis, rec.m, row.time_s)

    def _code(self, status) -> None:
        if status not in self.codes:
            self.codes[status] = len(self.codes)

    def _close_stepper(self) -> None:
        """The last window's residuals into its rows; the next frames start afresh."""
        self._drain()
        st = self._stepper
        if st is not None and st.X is not None:
            first, Y_hat = st.window_outputs()
            for j in range(Y_hat.shape[0]):
                r = self._awaiting.pop(first + j, None)
                if r is not None:
                    r.y_hat = Y_hat[j]
        self._awaiting.clear()
        self._stepper = None

    # --- rows out -------------------------------------------------------------------------
    def pop_settled(self) -> list[Row]:
        """The rows whose flags are final, in frame order (each is handed over once)."""
        self._drain()
        oldest = self.monitor.oldest()
        out = []
        pend = self._pending
        while pend:
            r = pend[0]
            if r.step >= 0 and r.y_hat is None:
                break
            if r.step < 0 and self._held and r is self._held[0][0]:
                break                                 # held for the prior
            if oldest is not None and r.k >= oldest:
                break
            pend.popleft()
            self._settle(r)
            out.append(r)
        if out:
            self.monitor.forget(out[-1].k + 1)
        return out

    def _settle(self, r: Row) -> None:
        if r.y is not None and r.y_hat is not None:
            r.outlier = bool(residual_outliers(r.y[None, :], r.y_hat[None, :], self._sigma, self._delta)[0])
        r.outlier = r.outlier or r.gated
        r.mismatch = self.monitor.flagged(r.k)

    def flush(self, *, strict: bool = False) -> list[Row]:
        """The frames held for the prior estimated now, with the tracked frames there are (the end
        of the frames). ``strict``: too few tracked frames for a prior is a :class:`DataError` (a
        log), rather than rows with no estimate (a stream that ended early)."""
        if strict and self.prior is None and self.first_tracked is None:
            raise DataError(None, "slider marker", "at least 2 tracked frames", "0")
        if not self._held:
            return []
        if self._n_held_tracked >= 2 or strict:
            return self._start("converged")
        for r, _ in self._held:                        # a stream that ended during its start
            r.m = 0
        self._code(NO_SOLVER)
        self._held, self._n_held_tracked = [], 0
        return []

    def finish(self, *, strict: bool = False, check: bool = True) -> list[Row]:
        """End of the frames: :meth:`flush`, the last window's residuals, every row final.

        ``check``: the mismatch monitor's last check (False after it has raised: the monitor then
        marks instead of raising, for the rows still to be made final).
        """
        if not check:
            self.monitor.on_mismatch = "continue"
        self.flush(strict=strict)
        self._close_stepper()
        if check:
            self.monitor.finish()
        out = []
        while self._pending:
            r = self._pending.popleft()
            self._settle(r)
            out.append(r)
        return out

    # --- rows as a result -----------------------------------------------------------------
    def _arrays(self, T: int) -> dict:
        nx, ne = self._nx, self._ne
        return {"t": np.full(T, np.nan), "x": np.full((T, nx), np.nan), "std": np.full((T, nx), np.nan),
                "step_s": np.full(T, np.nan), "it": np.zeros(T, dtype=int), "st": [None] * T,
                "nis": np.full(T, np.nan), "m": np.zeros(T, dtype=int), "gated": np.zeros(T, dtype=bool),
                "outlier": np.zeros(T, dtype=bool), "mismatch": np.zeros(T, dtype=bool),
                "p": np.full((T, ne), np.nan) if ne else None}

    def _fill(self, out: dict, rows: list[Row], k0: int) -> None:
        ne = self._ne
        for r in rows:
            j = r.k - k0
            out["t"][j], out["x"][j], out["std"][j], out["step_s"][j] = r.time_s, r.x, r.std, r.step_s
            out["it"][j], out["st"][j], out["nis"][j], out["m"][j] = r.iterations, r.status, r.nis, r.m
            out["gated"][j], out["outlier"][j], out["mismatch"][j] = r.gated, r.outlier, r.mismatch
            if ne:
                out["p"][j] = r.p

    def _result(self, out: dict, method: str, info: dict | None) -> EstimateResult:
        codes = self.codes or {NO_SOLVER: 0}
        o, w = self.estimator.options, self.estimator.options.window
        full = {"horizon": self.estimator.problem.N, "solver": w.solver, "loss": w.loss, "q": self.model.q.tolist(),
                "sigma": self.model.sigma.tolist(), "warm_start": o.warm_start, "estimate": list(w.estimate),
                "huber_delta": w.huber_delta, "gross_outliers": int(out["gated"].sum()),
                "innovation_ratio": noise_ratio(innovation_z(out["nis"], out["m"]), out["m"]),
                "sigma_mm": float(np.median(self.model.sigma))}
        if self.bridged:
            full["bridged_frames"] = self.bridged
        if self.restarts:
            full["restarts"] = self.restarts
        return EstimateResult(
            time_s=out["t"], x=out["x"], x_std=out["std"], state_names=self.model.state_names,
            method=method, step_s=out["step_s"], iterations=out["it"],
            frame_status=np.array([codes[s] for s in out["st"]], dtype=np.int16), status_names=tuple(codes),
            outlier=out["outlier"], info={**full, **(info or {})}, parameters=out["p"], nis=out["nis"],
            mismatch=out["mismatch"])

    def rows_result(self, rows: list[Row], *, method: str = "mhe", info: dict | None = None) -> EstimateResult:
        """Rows handed over (consecutive, in order) as an :class:`EstimateResult`."""
        out = self._arrays(len(rows))
        self._fill(out, rows, rows[0].k if rows else 0)
        return self._result(out, method, info)

    # --- a log ----------------------------------------------------------------------------
    def run(self, time_s: np.ndarray, Y: np.ndarray, *, method: str = "mhe", progress: Progress | None = None,
            info: dict | None = None) -> EstimateResult:
        """Push every frame of a log, then :meth:`finish`: the log's :class:`EstimateResult`.

        Parameters
        ----------
        time_s : ndarray (T,)
            Strictly increasing (the caller checks).
        Y : ndarray (T, ny)
        method : str, keyword-only
        progress : pendulum_rig.progress.Progress, optional, keyword-only
        info : dict, optional, keyword-only
            Added to the result's info.
        """
        T = len(time_s)
        # the rows go into arrays as they become final: a long log holds no row objects
        out = self._arrays(T)
        k0 = self.k
        # the compiled engine takes the log's steps in calls of the whole-log kernel
        batch = self.estimator.options.uses_compiled
        self._queue = [] if batch else None
        every = LOG_CHUNK if batch else 64
        for k in range(T):
            self.push(time_s[k], Y[k])
            if k % every == every - 1 or (batch and k == T - 1):
                self._fill(out, self.pop_settled(), k0)
            if progress is not None:  # (mypy cannot infer a lambda with a default: type: ignore)
                progress.update(k + 1, T, lambda k=k: _median_ms(out["step_s"][:k + 1]))  # type: ignore[misc]
        self._fill(out, self.finish(strict=True), k0)
        self._queue = None
        out["t"] = np.asarray(time_s, dtype=float)
        return self._result(out, method, info)
