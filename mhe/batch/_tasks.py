"""The batch's tasks: what a worker runs (:mod:`mhe.batch` schedules them).

Each task is a module-level function of plain, picklable arguments (paths,
frozen option dataclasses, a calibration, earlier tasks' results) that reads
its inputs from their paths, and returns a plain dict; it raises on failure
(the scheduler turns the exception into the task's error row). Nothing is
written here: the client writes every output, so only the inputs need be on
a filesystem the workers see.

Built CasADi functions and compiled kernels are kept per worker process by
:func:`mhe.estimate`'s build-once cache: the tasks of one rig on one worker
build the rig's model and the MHE's window NLP once (``builds`` in each
estimation's result counts the builds it did: 0 after the first).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pendulum_rig import read_rig

from .._reference import find_reference, read_log
from .._built import _BUILT
from ..estimate import estimate
from ..horizon import MHEOptions

if TYPE_CHECKING:
    from identification.identify import Method as IdentifyMethod

    from ..estimate import Method

__all__ = ["identify_task", "estimate_task", "plot_task", "simulate_task", "ACCURACY_COLUMNS"]

#: The results table's accuracy figures, from :class:`mhe.report.MethodAccuracy`'s attributes.
ACCURACY_COLUMNS = {"theta_rmse_deg": "rmse_deg", "theta_max_abs_deg": "max_abs_deg",
                    "theta_rmse_gap_deg": "rmse_gap_deg", "theta_max_abs_gap_deg": "max_abs_gap_deg",
                    "eq12_max_pct": "eq12_max_pct", "eq12_min_pct": "eq12_min_pct"}
#: The plots of a log, from :func:`mhe.plot_accuracy`'s files: (caption, file).
LOG_PLOTS = (("estimate over reference", "estimate_over_reference.png"), ("error", "error.png"))


def identify_task(manifest: str, method: IdentifyMethod, options) -> dict:
    """Identify a rig from its manifest's calibration trials (the logs are not read).

    Returns ``{"calibration": Calibration, "wall_s": float, "worker": pid}``.
    """
    from identification import identify

    t0, start = time.perf_counter(), time.time()
    rig = read_rig(manifest, read_logs=False)
    cal = identify(rig, method=method, options=options, progress=False)   # a worker: the batch's bar tells
    return {"calibration": cal, "wall_s": time.perf_counter() - t0, "worker": os.getpid(), "span": (start, time.time())}


def _read_log(log: str, slider: str, csv_unit: str, pendulum: str | None = None):
    """The log and the markers left out of it (tracked in no frame: :func:`mhe._reference.read_log`)."""
    unit = csv_unit if Path(log).suffix.lower() == ".csv" else None
    trial, missing = read_log(log, slider=slider, pendulum=pendulum, length_unit=unit)
    trial.marker(slider)                 # raises, naming the log and the marker
    return trial, missing


def _reference(trial, calibration, truth, missing=()):
    """The reference angle on the log's frames, what it is and the warning about it: the truth of a
    simulated log, else the encoder (or the pendulum marker) as :func:`mhe._reference.find_reference`
    finds it; ``(None, "", note)`` when there is none (or it is empty)."""
    if truth is not None:
        from ._study import truth_angle

        t, theta = truth_angle(*truth)
        return np.interp(trial.time_s, t, theta), "truth", None
    ref = find_reference(trial, calibration, missing_markers=missing)
    if not ref.usable:
        return None, "", ref.note
    return ref.theta_rad, ref.kind, ref.note


def _estimates(results: dict) -> dict:
    out = {}
    for label, res in results.items():
        arrays = res if isinstance(res, dict) else {"theta_rad": res["theta_rad"],
                                                     "theta_dot_rad_s": res["theta_dot_rad_s"],
                                                     "theta_std_rad": res.std("theta_rad")}
        out[label] = {k: np.asarray(v, dtype=float) for k, v in arrays.items()
                      if v is not None and np.isfinite(np.asarray(v, dtype=float)).any()}
    return out


def _accuracy(trial, calibration, slider, results, truth, speed=None, missing=()):
    """(AccuracyReport or None, reference, the inputs of its plots, the warning about the reference or None)."""
    from ..report import accuracy_report

    theta_ref, kind, note = _reference(trial, calibration, truth, missing)
    if theta_ref is None:
        return None, "", None, note
    gap = ~np.isfinite(trial.marker(slider)).all(axis=1)
    est = _estimates(results)
    rep = accuracy_report(trial.time_s, theta_ref, est, gap_mask=gap, reference=kind, speed=speed)
    return rep, kind, (trial.time_s, theta_ref, est, gap), note


def estimate_task(calibrated: dict, log: str, method: Method, options: MHEOptions | None, slider: str,
                  csv_unit: str, truth: tuple | None = None) -> dict:
    """Estimate theta on one log by one method, and score it against the log's reference.

    Parameters
    ----------
    calibrated : dict
        The rig's :func:`identify_task` result (a Dask dependency: this task
        starts when it is done).
    log : str
        The log's path (read here, on the worker).
    method : str
    options : MHEOptions or None
    slider : str
        The slider marker's label (the rig's).
    csv_unit : str
        The unit of a CSV log's coordinates (the rig's ``[csv] length_unit``).
    truth : (folder, log name), optional
        A simulated log: score against its true angle (:func:`mhe.batch.truth_angle`).

    Returns
    -------
    dict
        ``result`` (EstimateResult), ``accuracy`` (the table's accuracy
        columns, NaN without a reference), ``reference`` (``""``: none),
        ``warnings`` (an empty reference named, or ``""``), ``frames``, ``duration_s``, ``wall_s``,
        ``step_ms_median``, ``builds`` (models and MHEs built by this task),
        ``worker`` (its pid), ``span`` (its start and end, Unix time).
    """
    cal = calibrated["calibration"]
    t0, start = time.perf_counter(), time.time()
    builds = _BUILT.builds
    trial, missing = _read_log(log, slider, csv_unit, cal.markers.get("pendulum"))
    res = estimate(trial, cal, method=method, options=options if method in ("mhe", "smoother") else None,
                   marker=slider, progress=False)
    wall = time.perf_counter() - t0
    med = res.step_ms()[0]
    # the reference is optional: without one (or with an empty one) a row without accuracy, not an error
    rep, kind, _, note = _accuracy(trial, cal, slider, {method: res}, truth, missing=missing)
    acc = {col: float("nan") for col in ACCURACY_COLUMNS}
    if rep is not None:
        m = rep.methods[0]
        acc = {col: float(getattr(m, attr)) for col, attr in ACCURACY_COLUMNS.items()}
    return {"result": res, "accuracy": acc, "reference": kind, "warnings": note or "", "frames": int(trial.n_frames),
            "duration_s": float(trial.duration_s), "wall_s": wall, "step_ms_median": med,
            "builds": _BUILT.builds - builds, "worker": os.getpid(), "span": (start, time.time())}


def plot_task(calibrated: dict, log: str, slider: str, csv_unit: str, truth: tuple | None, methods: list,
              *estimates) -> dict:
    """The plots of one log: every method's estimate over the reference, and the errors (PNG bytes).

    ``estimates``, one per name in ``methods`` (Dask dependencies): an
    :func:`estimate_task` result, or the arrays ``{"theta_rad",
    "theta_dot_rad_s", "theta_std_rad"}`` of an estimate read back from its
    CSV (a task done in an earlier run). Returns ``{file name: bytes}``
    (:data:`LOG_PLOTS`), empty when the log has no reference angle.
    """
    from ..plots import plot_accuracy

    cal = calibrated["calibration"]
    trial, missing = _read_log(log, slider, csv_unit, cal.markers.get("pendulum"))
    results = {m: (e["result"] if "result" in e else e) for m, e in zip(methods, estimates, strict=True)}
    rep, _, inputs, _ = _accuracy(trial, cal, slider, results, truth, missing=missing)
    if rep is None:
        return {}
    t, ref, est, gap = inputs
    with tempfile.TemporaryDirectory(prefix="pendulum-mhe-plots-") as tmp:
        plot_accuracy(t, ref, est, rep, tmp, gap_mask=gap)
        return {name: (Path(tmp) / name).read_bytes() for _, name in LOG_PLOTS}


def simulate_task(study_rig, folder: str) -> dict:
    """Simulate one rig of a study into ``folder`` (:func:`mhe.batch.simulate_study_rig`).

    Unlike the other tasks this one writes, since the rig's tasks read its
    files: ``folder`` must be on a filesystem the workers share.
    """
    from ._study import simulate_study_rig

    t0 = time.perf_counter()
    manifest = simulate_study_rig(study_rig, folder)
    return {"manifest": str(manifest), "wall_s": time.perf_counter() - t0, "worker": os.getpid()}
