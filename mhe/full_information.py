"""The full-information estimate: the best an estimator that sees only past frames can do.

An online estimator (the MHE, the EKF) gives at frame ``k`` an estimate from
frames ``0..k`` only; the smoother (``method="smoother"``) uses the whole
log, later frames included, and is therefore more accurate everywhere but at
the log's end. Between the two lies the **full-information estimate** (Rao,
Rawlings & Mayne 2003): the maximum a-posteriori trajectory of frames
``0..k`` given those frames, evaluated at ``k``. With the same model, noise
levels and prior it is what the MHE approximates (the MHE keeps the last ``N``
frames exactly and summarises the older ones in its arrival cost), and no
estimator that uses only past frames can do better on average.

:func:`full_information` computes it at chosen frames by running the
smoother on the log cut at each of them and keeping the last state. It answers
"is my MHE as good as an online estimate can be?": when the MHE's error is
the full-information estimate's, the gap to the smoother is the information
of the frames still to come, not a defect of the estimator (on lightly damped
rigs with little process noise, the pendulum's amplitude and phase are pinned
down by tens of seconds of data, so the gap is large until enough frames have
been seen). ``scripts/coverage_study.py`` reports both ratios per rig.
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError, Trial
from pendulum_rig.progress import Progress, ProgressOption

from .result import EstimateResult

if TYPE_CHECKING:
    from identification import Calibration
    from pendulum_rig import Rig

log = logging.getLogger(__name__)

__all__ = ["full_information"]


def _frames(frames: ArrayLike, n_frames: int, where: str | None) -> np.ndarray:
    """The frame indices as sorted unique ints, each a frame of the log (DataError otherwise)."""
    k = np.asarray(frames)
    if k.ndim != 1 or k.size == 0 or not np.issubdtype(k.dtype, np.integer):
        raise DataError(where, "frames", "a non-empty 1-D array of frame indices (integers)",
                        f"shape {k.shape}, dtype {k.dtype}")
    if k.min() < 1 or k.max() >= n_frames:
        raise DataError(where, "frames", f"indices in 1..{n_frames - 1} (the log has {n_frames} frames)",
                        f"{int(k.min())}..{int(k.max())}")
    return np.unique(k)


def full_information(trial: Trial | str | os.PathLike[str], calibration: Calibration | str | os.PathLike[str],
                     frames: ArrayLike, *, rig: Rig | str | os.PathLike[str] | None = None,
                     marker: str | None = None, progress: ProgressOption = None) -> EstimateResult:
    """The full-information (causal) estimate of the states at some frames of a log.

    At each frame ``k`` of ``frames``: the smoother's estimate at the last
    frame of the log cut after ``k`` (frames ``0..k``), i.e. the maximum
    a-posteriori state at ``k`` given the frames up to ``k``, with the
    calibration's model, noise levels and the estimators' prior. It costs one
    smoother run per frame (a 20 s log at 60 Hz: about 0.2 s each), so pick a
    few tens of frames, not all of them.

    Parameters
    ----------
    trial : Trial, str or path-like
        The log (as :func:`mhe.estimate` takes it).
    calibration : identification.Calibration, str or path-like
    frames : array_like of int, shape (K,)
        Frame indices, each in ``1..T-1`` (sorted and made unique).
    rig, marker : optional, keyword-only
        As :func:`mhe.estimate` (the slider marker's label; the process noise from the rig's
        coupled trials when the calibration has none).
    progress : callable(str), bool or None, default None, keyword-only
        A rate-limited line over the frames (:data:`pendulum_rig.progress.ProgressOption`).

    Returns
    -------
    EstimateResult
        ``K`` rows: ``time_s`` of each frame, the states and their std as the smoother gives
        them at its last frame, ``method="full-information"``, ``info["frames"]`` the indices.

    Raises
    ------
    DataError
        ``frames`` not frame indices of the log; the log or calibration refused by
        :func:`mhe.estimate` (its pre-flight check runs once, on the whole log: the
        cuts are the same data).
    """
    from .estimate import _inputs, estimate, slider_marker_name
    from .preflight import preflight

    log_trial, cal, rig_obj = _inputs(trial, calibration, rig, marker)   # paths read once, not per cut
    k = _frames(frames, log_trial.n_frames, log_trial.source)
    # the pre-flight check on the whole log once (a short first cut would be judged on a few frames);
    # the cuts are the same data
    preflight(log_trial, cal, marker=slider_marker_name(log_trial, cal, rig_obj, marker))
    bar = Progress.of(progress, "full-information", log, unit="frames")
    rows: list[np.ndarray] = []
    stds: list[np.ndarray] = []
    names: tuple[str, ...] = ()
    t = log_trial.time_s
    for i, kk in enumerate(k):
        cut = log_trial.select(stop_s=float(t[kk]))
        res = estimate(cut, cal, method="smoother", rig=rig_obj, marker=marker, progress=False, check=False)
        rows.append(res.x[-1])
        stds.append(res.x_std[-1])
        names = res.state_names
        if bar is not None:
            bar.update(i + 1, k.size)
    return EstimateResult(time_s=t[k].copy(), x=np.array(rows), x_std=np.array(stds), state_names=names,
                          method="full-information", step_s=np.full(k.size, np.nan),
                          iterations=np.zeros(k.size, dtype=int), info={"frames": k})
