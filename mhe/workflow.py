"""The whole job as library calls: what ``pendulum-mhe identify`` and ``estimate`` do, from Python.

The command line is parse -> these calls -> print; a notebook makes the same
calls and gets the same numbers::

    from pendulum_rig import read_rig, read_trial
    from identification import identify
    from mhe import estimate, report_accuracy

    rig = read_rig("data/sample/rig.toml")
    cal = identify(rig)                               # what `identify` writes to calibration.json
    res = estimate(read_trial("data/sample/coupled_holdout.c3d"), cal, rig=rig)
    rep = report_accuracy(read_trial("data/sample/coupled_holdout.c3d"), cal, {"mhe": res}, rig=rig)

:func:`identification.identify` includes the process-noise level;
:func:`mhe.estimate` takes it from the rig on its own when a calibration has
none (``identify(rig, process_noise=False)``, an older calibration.json) and a
rig is given. Here: the MHE's parameter prior (:func:`parameter_prior_std`)
and the accuracy report (:func:`report_accuracy`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np

from pendulum_rig import DataError, Rig, Trial
from pendulum_rig.atomic import write_text_atomic

from ._reference import NO_REFERENCE, find_reference

if TYPE_CHECKING:
    from identification.result import Calibration

    from .report import AccuracyReport
    from .result import EstimateResult

__all__ = ["parameter_prior_std", "report_accuracy", "REPORT_FILES"]

log = logging.getLogger(__name__)


def parameter_prior_std(calibration: Calibration, names: Sequence[str]) -> tuple[float, ...]:
    """The prior std of parameters re-estimated with the states (``WindowOptions.prior_std`` of ``MHEOptions.window``).

    The calibration's std of each parameter, floored at 5 % of its value (and
    1e-6): a prior that lets the data move the parameter, not a constraint.

    Parameters
    ----------
    calibration : identification.Calibration
    names : sequence of str
        Parameters re-estimated with the states.

    Raises
    ------
    DataError
        A name that is not an identified parameter.
    """
    out = []
    for name in names:
        v = getattr(calibration.parameters, name, None)
        if v is None:
            raise DataError(None, "--estimate-params", "identified parameter names (alpha, ..., mu, omega_s, L)",
                            repr(name))
        sd = calibration.std.get(name) or 0.0
        out.append(max(float(sd), 0.05 * abs(v), 1e-6))
    return tuple(out)


def _estimates_dict(results: Mapping[str, EstimateResult]) -> dict[str, Any]:
    out = {}
    for label, res in results.items():
        out[label] = {"theta_rad": res["theta_rad"], "theta_dot_rad_s": res["theta_dot_rad_s"]}
        std = res.std("theta_rad")
        if np.isfinite(std).any():
            out[label]["theta_std_rad"] = std
    return out


#: The files :func:`report_accuracy` writes into its folder (the table, then the plots).
REPORT_FILES = ("accuracy.csv", "accuracy.txt", "per_cycle.csv", "estimate_over_reference.png", "error.png",
                "error_per_cycle.png")


def _no_report(folder: str | Path, reason: str) -> None:
    """A report folder without a reference: ``accuracy.txt`` says why; the files of an earlier report,
    which would pass for this trial's, are removed."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in REPORT_FILES:
        if name != "accuracy.txt":
            (folder / name).unlink(missing_ok=True)
    write_text_atomic(folder / "accuracy.txt", f"no accuracy report: {reason}\n")


def report_accuracy(trial: Trial, calibration: Calibration, results: Mapping[str, EstimateResult], *,
                    rig: Rig | None = None, marker: str | None = None,
                    folder: str | Path | None = None, missing_markers: Sequence[str] = ()) -> AccuracyReport | None:
    """Accuracy of estimates against the trial's reference angle (paper Eq. 12, Figs. 6-9).

    The reference is optional: a trial without one, or whose reference
    channel (or pendulum marker) is empty, gets no report, and a warning line
    naming the file and the channel is logged (``mhe.workflow``, WARNING:
    ``coupled_holdout.c3d: ENCODER: no finite sample: no accuracy against it``);
    a partly empty one gets the accuracy over the frames it has, and the
    warning says how many.

    Parameters
    ----------
    trial : Trial
        The log the estimates are of (its encoder, or its pendulum marker, is the reference).
    calibration : identification.Calibration
    results : dict of str to EstimateResult
        One entry per method (the label is the table's row).
    rig : Rig, optional, keyword-only
        For the reference channel and the slider marker's label.
    marker : str, optional, keyword-only
        The slider marker (its gaps are scored apart); default as :func:`mhe.estimate` chooses it.
    folder : str or Path, optional, keyword-only
        Write the table (CSV, text) and the plots (PNG) there (:data:`REPORT_FILES`);
        without a reference, ``accuracy.txt`` says why and the other files of an
        earlier report there are removed.
    missing_markers : sequence of str, optional, keyword-only
        Markers the trial was read without because no frame tracks them
        (:func:`mhe._reference.read_log`), named when one is the reference.

    Returns
    -------
    AccuracyReport or None
        None when the trial has no usable reference angle. ``.to_text()``,
        ``.to_frame()``.
    """
    from .estimate import slider_marker_name
    from .plots import plot_accuracy
    from .report import accuracy_report

    ref = find_reference(trial, calibration, rig=rig, missing_markers=missing_markers)
    if ref.note is not None:
        log.warning(ref.note)
    if not ref.usable or ref.theta_rad is None:
        if ref.note is None:
            log.info(f"{trial.source or trial.name}: {NO_REFERENCE}: no accuracy report")
        if folder is not None:
            _no_report(folder, ref.reason)
        return None
    theta_ref, kind = ref.theta_rad, ref.kind
    slider = slider_marker_name(trial, calibration, rig, marker)
    gap = ~np.isfinite(trial.marker(slider)).all(axis=1)
    est = _estimates_dict(results)
    speed = {k: r.step_ms() for k, r in results.items() if np.isfinite(r.step_s).any()}
    rep = accuracy_report(trial.time_s, theta_ref, est, gap_mask=gap, reference=kind, speed=speed)
    if folder is not None:
        rep.write(folder)
        plot_accuracy(trial.time_s, theta_ref, est, rep, folder, gap_mask=gap)
    return rep
