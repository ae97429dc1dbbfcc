"""Noise levels for estimation, from the data.

Measurement noise: the calibration's marker noise ``marker_sigma_mm`` (the
RMS residual of the joint fit, per coordinate).

Process noise: the spectral density ``q = [q_theta, q_r]`` of the
acceleration disturbances (:mod:`pendulum_rig.statespace`) is chosen by **maximum
likelihood on the calibration's coupled trials**: the extended Kalman
filter's innovation log-likelihood (the prediction-error decomposition of
the Gaussian likelihood) is maximised over ``log q`` by a coordinate-wise
bounded Brent search. This is the standard way to tune a filter's noise from
data (Mehra 1972; Shumway & Stoffer): too small a ``q`` makes the
innovations too large for their predicted covariance (model mismatch is
ignored), too large a ``q`` throws away the model and inflates the
predicted covariance; the likelihood balances the two. On clean synthetic
data from a well-identified model it drives ``q`` down to the floor of the
search (``Q_BOUNDS``), which is what a perfect model deserves; on real data
it settles where the model's mismatch is.

:func:`identification.identify` runs it after the fit (``process_noise=True``,
the default), so a calibration is ready for every estimator; a rig without a
coupled trial gets none (``progress`` is told so), and :func:`mhe.estimate` then needs
the level from another rig or ``q``.

The EKF is used rather than the MHE because it costs about 40 us a frame, so
the search over a few tens of candidate levels takes seconds, and because
with the same noise levels both give nearly the same answer on clean data.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize_scalar

from .noise_level import Q_BOUNDS, ProcessNoise
from pendulum_rig import DataError, Rig
from pendulum_rig.kalman import ekf
from pendulum_rig.marker_states import initial_prior
from pendulum_rig.progress import ProgressOption, check_progress, line_sink
from pendulum_rig.statespace import StateSpaceModel, rig_model

if TYPE_CHECKING:
    from .result import Calibration

log = logging.getLogger(__name__)

__all__ = ["process_noise", "likelihood", "warm_kernels", "Q_BOUNDS", "RULE", "NO_COUPLED_TRIAL"]

#: The note of a calibration whose rig has no coupled trial to set the level from.
NO_COUPLED_TRIAL = "no coupled trial: no process-noise level (estimate needs one from a rig with a coupled trial, or q)"
#: The rule as written into calibration.json.
RULE = "maximum EKF innovation likelihood on the coupled calibration trials"


def _coupled_logs(calibration: Calibration, rig: Rig, max_s: float) -> list[tuple[np.ndarray, ...]]:
    """``(time_s, slider_mm, x0, P0)`` of each coupled trial (the prior computed once)."""
    logs: list[tuple[np.ndarray, ...]] = []
    for entry in rig.trials_of_kind("coupled"):
        tr = entry.trial
        assert tr is not None  # calibration trials are always read
        t = tr.time_s
        keep = t <= t[0] + max_s
        # and at most MAX_FRAMES: 30 s of a 200 Hz camera are 6,000 frames, twice the filter runs' cost
        # for a level the likelihood is flat about
        keep &= np.arange(t.size) < MAX_FRAMES
        Y = tr.marker(rig.slider_marker)[keep]
        logs.append((t[keep], Y, *initial_prior(t[keep], Y, calibration.geometry)))
    if not logs:
        raise DataError(rig.path, "trial", "at least one coupled trial to set the process noise from",
                        "none (kinds: " + ", ".join(sorted({e.kind for e in rig.trials})) + ")")
    return logs


def likelihood(model: StateSpaceModel, logs: list[tuple[np.ndarray, ...]], q: ArrayLike) -> float:
    """Sum of the EKF innovation log-likelihoods of ``logs`` (``(time_s, Y, x0, P0)`` each) at ``q``."""
    m = model.replace(q=np.asarray(q, dtype=float))
    total = 0.0
    for t, Y, x0, P0 in logs:
        try:
            total += ekf(m, t, Y, x0=x0, P0=P0, progress=False).loglik   # dozens of runs: silent
        except RuntimeError:  # diverged: this q is not a candidate
            return -math.inf
    return total


def warm_kernels(calibration: Calibration) -> threading.Thread | None:
    """Start compiling the search's filter kernels on a thread; join it before :func:`process_noise`.

    The EKF's linearisation is a C library compiled once per model form and
    cached on disk (:func:`pendulum_rig.compiled.compiled`): about 1.4 s of gcc
    on a first run, 98 % of it in the compiler's own process. Its source
    depends on the model's form only (sub-steps, normal force, smoothing), not
    on the parameter values, so it can be compiled from any calibration of the
    rig (the classical one) while the joint fit runs on the other core; the
    search then loads the library from the cache.

    Parameters
    ----------
    calibration : identification.Calibration
        Any calibration of the rig whose ``model`` is the final one's form.

    Returns
    -------
    threading.Thread or None
        The running thread (a daemon), or None without a C compiler (nothing to warm).
    """
    from pendulum_rig.compiled import compiler_available

    if not compiler_available():
        return None

    def build() -> None:
        try:
            rig_model(calibration, q=[1e-2, 1e-3]).linearization  # noqa: B018
        except Exception:       # best effort: the search builds it again and reports what failed
            log.debug("warming the filter kernels failed", exc_info=True)

    thread = threading.Thread(target=build, name="warm-filter-kernels", daemon=True)
    thread.start()
    return thread


#: Frames of each coupled trial the search uses at most (30 s at 100 Hz).
MAX_FRAMES = 3000
#: Half-width (in log q) of the bracket of the sweeps after the first.
_RESWEEP = 1.0


def _edge_minimum(f: Callable[[float], float], box: tuple[float, float], tol: float) -> float | None:
    """The box's lower end when ``f`` rises from it within ``tol`` and is higher at the box's middle, else None.

    On every rig tried the likelihood is largest at the search box's lower
    end (the trials tell nothing below it); a bounded Brent search creeps to an
    end in a dozen filter runs, this finds it in two.
    """
    lo = box[0]
    if box[1] - lo <= 2 * tol:
        return None
    f_lo = f(lo)
    # a filter that diverges there (the 1e300 of a bad candidate) is no minimum; the box's middle guards
    # against a second, lower valley further in
    if not f_lo < 1e299 or f_lo > f(lo + tol) or f_lo > f(0.5 * (lo + box[1])):
        return None
    return lo


def process_noise(calibration: Calibration, rig: Rig, *, max_s: float = 30.0, sweeps: int = 2, xatol: float = 0.1,
                  progress: ProgressOption = None) -> Calibration:
    """Choose the process-noise level by maximum likelihood and return the calibration with it.

    Parameters
    ----------
    calibration : identification.Calibration
    rig : pendulum_rig.Rig
        The rig whose ``coupled`` trials set the level.
    max_s : float, default 30
        Seconds of each coupled trial used (the likelihood is flat well before), and at most
        :data:`MAX_FRAMES` frames.
    sweeps : int
        Coordinate sweeps.
    xatol : float, default 0.1
        Tolerance of each line search in ``log q`` (10 % in ``q``; the
        likelihood is flat on that scale).
    progress : callable(str), bool or None, default None
        A line per sweep, to logging and a callable
        (:data:`pendulum_rig.progress.ProgressOption`; ``False``: silent).

    Returns
    -------
    identification.Calibration
        A copy with ``process_noise = ProcessNoise(q=(q_theta, q_r),
        rule=RULE, loglik=...)`` (:class:`identification.ProcessNoise`).
    """
    say = line_sink(check_progress(progress), log)
    logs = _coupled_logs(calibration, rig, max_s)
    model = rig_model(calibration, q=[1e-2, 1e-3])
    # build once: every candidate q reuses it (the EKF needs only the linearisation: compiling the step
    # with its Jacobian too cost a first run 4 s)
    model.linearization  # noqa: B018
    logq = np.log([1e-2, 1e-3])
    bounds = np.log(np.array(Q_BOUNDS))
    cache: dict[tuple[Any, ...], float] = {}

    def ll(lq: np.ndarray) -> float:
        key = tuple(np.round(lq, 6))
        if key not in cache:
            cache[key] = likelihood(model, logs, np.exp(lq))
        return cache[key]

    # per coordinate: the other's log q when it was last searched, and whether it was found at the box's end
    last: list[tuple[float, bool] | None] = [None, None]
    for sweep in range(sweeps):
        for j in range(2):
            if last[j] is not None and last[j] == (logq[1 - j], True):
                # the same 1-D problem as last time, whose minimum was at the box's end: exact there (a later
                # sweep only refines an interior minimum), so no new filter runs (two saved on the sample)
                continue

            def neg_ll(v: float, j: int = j) -> float:
                lq = logq.copy()
                lq[j] = v
                return min(-ll(lq), 1e300)  # a diverged filter (-inf) is just a very bad candidate
            box = tuple(bounds[j])
            if sweep > 0:
                # the first sweep found each level within a factor of ~2 given the other; later sweeps move
                # it within a factor e (half the filter runs of a search over the whole box; an end of the
                # bracket that is reached widens it again)
                box = (max(box[0], logq[j] - _RESWEEP), min(box[1], logq[j] + _RESWEEP))
            # the first sweep to 3 xatol (it only brackets the next), the later ones to xatol
            tol = 3 * xatol if sweep == 0 and sweeps > 1 else xatol
            v = _edge_minimum(neg_ll, box, tol)
            if v is None:
                v = minimize_scalar(neg_ll, bounds=box, method="bounded", options={"xatol": tol}).x
            lo_edge = v - box[0] < xatol and box[0] > bounds[j][0]
            hi_edge = box[1] - v < xatol and box[1] < bounds[j][1]
            if lo_edge or hi_edge:
                v = minimize_scalar(neg_ll, bounds=tuple(bounds[j]), method="bounded", options={"xatol": xatol}).x
            logq[j] = v
            last[j] = (float(logq[1 - j]), bool(v in (bounds[j][0], bounds[j][1])))
        say(f"  process noise: sweep {sweep + 1}/{sweeps}: q_theta = {math.exp(logq[0]):.3g} rad s^-1.5, "
            f"q_r = {math.exp(logq[1]):.3g} m s^-1.5, loglik = {ll(logq):.1f}")
    q = np.exp(logq)
    return dataclasses.replace(calibration, process_noise=ProcessNoise(q=(float(q[0]), float(q[1])), rule=RULE,
                                                                       loglik=float(ll(logq))))
