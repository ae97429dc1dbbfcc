"""One verb from a trial and a calibration to the estimated pendulum angle.

:func:`estimate` runs one method on the slider marker of a trial:

``mhe`` (default)
    Moving-horizon estimation (:class:`mhe.horizon.MovingHorizonEstimator`).
``smoother``
    The full-log smoother (the same NLP over the whole trial): the accuracy
    reference, not causal.
``ekf``, ``ukf``
    Kalman filters on the same model and noise levels.
``geometric``, ``naive``, ``lowpass``
    Frame-by-frame geometry (:func:`pendulum_rig.slider_states`): corrected, naive, and the
    corrected angle low-pass filtered without phase lag.

The estimators read the slider marker and nothing else. The pendulum marker
and the encoder, when the trial has them, only feed :func:`reference_angle`
for the accuracy report.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pandas as pd

from identification import Calibration, read_calibration
from pendulum_rig import DataError, Rig, Trial, read_rig
from pendulum_rig.errors import EstimationError, name_list
from pendulum_rig.csvfiles import csv_header, exact_texts
from pendulum_rig.atomic import atomic_file
from pendulum_rig.mot import write_mot

from pendulum_rig.progress import ProgressOption, check_progress, line_sink

from ._built import _BUILT, _fingerprint, built_estimator, estimator_model
from .horizon import MHEOptions, MovingHorizonEstimator
from .result import CSV_COLUMNS
from ._methods import METHOD_CLASSES, EstimationMethod, Job, MHEMethod
from ._monitor import ABSURD_MM
from .preflight import preflight
from ._reference import find_reference, read_log as _read_kept
from .result import EstimateResult, status_label

log = logging.getLogger(__name__)

__all__ = ["estimate", "METHODS", "reference_angle", "slider_marker_name", "write_estimate", "CSV_COLUMNS",
           "estimator_model", "in_output_convention", "csv_frame", "built_estimator", "read_log", "read_log_kept"]

#: The estimation methods (see the module docstring).
Method = Literal["mhe", "smoother", "ekf", "ukf", "geometric", "naive", "lowpass"]
METHODS: tuple[str, ...] = get_args(Method)   # each a class of mhe._methods.METHOD_CLASSES (tests/test_methods.py)


def slider_marker_name(trial: Trial, calibration: Calibration, rig: Rig | None = None,
                       marker: str | None = None) -> str:
    """The slider marker's label: ``marker``, else the rig's, else the calibration's, else the only marker."""
    name = marker or (rig.slider_marker if rig is not None else None) or calibration.markers.get("slider")
    if name is None:
        if len(trial.marker_names) == 1:
            return trial.marker_names[0]
        raise DataError(trial.source, "markers", "a slider marker name (--marker, --rig or calibration.json)",
                        f"markers [{name_list(trial.marker_names, quote=True)}]")
    if name not in trial.marker_names:
        raise DataError(trial.source, f"marker {name!r}", "the slider marker in the trial",
                        f"markers [{name_list(trial.marker_names, quote=True)}]")
    return name


def read_log(path: str | os.PathLike[str], calibration: Calibration | None = None, *, rig: Rig | None = None,
             marker: str | None = None, length_unit: str | None = None) -> Trial:
    """A log as estimation reads it: of a tidy CSV only the columns estimation and its accuracy
    report use, found in the header before any data row is parsed.

    A marker other than the slider's that no frame tracks (an untracked
    pendulum marker) is left out rather than the log refused
    (:func:`mhe._reference.read_log`): the estimators read the slider marker alone.

    Parameters
    ----------
    path : str or path-like
        The log (C3D, tidy CSV, Vicon Nexus CSV or TRC: those other than a tidy CSV are read whole,
        :func:`pendulum_rig.read_trial`).
    calibration : identification.Calibration, optional
        For the marker names and the reference channel (after the rig's).
    rig : Rig, optional, keyword-only
        For the marker names, the reference channel and the CSV length unit.
    marker : str, optional, keyword-only
        The slider marker's label, overriding both.
    length_unit : {"mm", "m"}, optional, keyword-only
        A CSV's unit (default the rig's ``csv_length_unit``, else mm).

    Returns
    -------
    Trial
        Of a tidy CSV: the slider marker, and the pendulum marker and the
        reference channel when the file has them (a million-column CSV is
        read in about a second).

    Raises
    ------
    DataError
        The slider marker not in the header (naming the first markers there
        and counting the others), or what :func:`pendulum_rig.read_trial` finds.
    """
    return read_log_kept(path, calibration, rig=rig, marker=marker, length_unit=length_unit)[0]


def read_log_kept(path: str | os.PathLike[str], calibration: Calibration | None = None, *, rig: Rig | None = None,
                  marker: str | None = None, length_unit: str | None = None) -> tuple[Trial, tuple[str, ...]]:
    """:func:`read_log`, and the markers it left out because no frame tracks them (for the report's note)."""
    p = Path(path)
    csv = p.suffix.lower() == ".csv"
    unit = length_unit or (rig.csv_length_unit if rig is not None and csv else None)
    cal_markers = calibration.markers if calibration is not None else {}
    name = marker or (rig.slider_marker if rig is not None else None) or cal_markers.get("slider")
    pend = cal_markers.get("pendulum") or (rig.pendulum_marker if rig is not None else None)
    header = csv_header(p) if csv else None
    if header is None:                                  # C3D, TRC, a Nexus export: whole
        return _read_kept(p, slider=name, pendulum=pend, length_unit=unit)
    if name is None and header.n_markers == 1 and header.first_markers:
        name = header.first_markers[0]                 # the only marker
    if name is None or not header.has_marker(name):
        markers = f"markers [{name_list(header.first_markers, quote=True, total=header.n_markers)}]"
        raise DataError(p, "markers" if name is None else f"marker {name!r}",
                        "a slider marker name (--marker, --rig or calibration.json)" if name is None
                        else "the slider marker in the trial", markers)
    channel = ((rig.encoder_channel if rig is not None else None)
               or (calibration.encoder.channel if calibration is not None and calibration.encoder else None))
    return _read_kept(p, slider=name, pendulum=pend, length_unit=unit,
                      markers=[name] + ([pend] if pend and pend != name and header.has_marker(pend) else []),
                      analogs=[channel] if channel and header.has_analog(channel) else [])


def estimate(trial: Trial | str | os.PathLike[str], calibration: Calibration | str | os.PathLike[str], *,
             method: Method | MovingHorizonEstimator = "mhe", options: MHEOptions | None = None,
             rig: Rig | str | os.PathLike[str] | None = None, marker: str | None = None,
             progress: ProgressOption = None, on_mismatch: Literal["raise", "continue"] = "raise",
             check: bool = True) -> EstimateResult:
    """Estimate theta(t) (and theta_dot, r, r_dot) on a trial from its slider marker.

    Parameters
    ----------
    trial : Trial, str or path-like
        The log: only its slider marker is read. A path is read here
        (:func:`read_log`: of a tidy CSV only the slider marker's, the pendulum marker's and the
        reference channel's columns; a CSV in the rig's ``csv_length_unit``).
    calibration : identification.Calibration, str or path-like
        Parameters, geometry and noise levels, or the path of a
        ``calibration.json`` (:func:`identification.read_calibration`).
    method : str or MovingHorizonEstimator, default "mhe", keyword-only
        One of :data:`METHODS`, or an MHE built once
        (``MovingHorizonEstimator(estimator_model(calibration), options=...)``)
        to run as it is. Built models and MHEs are kept for the next call
        with the same calibration and options (the last few), so a loop over
        logs builds each once.
    options : MHEOptions, optional, keyword-only
        MHE options (the horizon; the window's solver, loss, re-estimated parameters in
        ``options.window``; the smoother takes its loss from there too).
    rig : Rig, str or path-like, optional, keyword-only
        A rig or its manifest's path. For the slider marker's label (else the calibration's), and, when
        the calibration has no process-noise level (``identify()`` alone),
        its coupled trials choose it (:func:`identification.process_noise`).
    marker : str, optional, keyword-only
        The slider marker's label, overriding both.
    progress : callable(str), bool or None, default None, keyword-only
        Progress over the frames (:data:`pendulum_rig.progress.ProgressOption`): a line at most
        every 5 s and at the end, to logging (``mhe.estimate``, ``pendulum_rig.kalman``; INFO) and
        to a callable; ``None`` adds a bar where a person watches (a terminal, a notebook),
        ``True`` always, ``False`` is silent.
    on_mismatch : {"raise", "continue"}, default "raise"
        What a sustained mismatch between the trial and the calibration does
        (:mod:`mhe._monitor`: a second of innovations beyond 10 noise std):
        stop with :class:`~mhe._monitor.MismatchError`, or go on and mark the
        frames in ``mismatch``.
    check : bool, default True
        Run the pre-flight check (:func:`mhe.preflight.preflight`) first: a
        trial that does not fit the calibration (units, a moved rig, another
        rig, the frame rate) is refused before any work.

    Returns
    -------
    EstimateResult
        One row per frame, gaps included; time along axis 0. Theta is in the
        calibration's output convention (:func:`in_output_convention`: the
        reference channel's sign and zero when the calibration has one).
        Frames whose window did not converge at the first attempt are named
        in ``frame_status`` (the result is still returned).

    Raises
    ------
    EstimationError
        No usable result: a filter diverged (its status), or theta is not
        finite on a frame where the slider marker is tracked.
    DataError
        Bad input: the pre-flight check's findings, a sustained mismatch
        (:class:`~mhe._monitor.MismatchError`, naming the trial).
    TypeError
        `trial`, `calibration` or `rig` is neither its type nor a path.
    """
    trial, calibration, rig = _inputs(trial, calibration, rig, marker)
    progress = check_progress(progress)
    estimator, method_name = _method_of(method, options)
    name = slider_marker_name(trial, calibration, rig, marker)
    Y_raw = trial.marker(name)
    trial, Y_all, absurd = _without_absurd(trial, name, Y_raw)
    pre = preflight(trial, calibration, marker=name) if check else None
    calibration = _with_process_noise(calibration, method_name, estimator, rig, progress)
    res, k0 = _estimated(method_name, estimator, trial, Y_raw, Y_all, calibration, options, name, progress,
                         on_mismatch)
    res.info["marker"] = name
    if pre is not None:
        res.info["preflight"] = pre.to_dict()
    if method_name == "mhe":                           # the online estimator did the rest
        _check_usable(res, Y_all, res.outlier)
        return res
    if k0:
        res = _pad_front(res, trial.time_s, k0)
    if absurd.any():
        res = dataclasses.replace(res, outlier=res.outlier | absurd,
                                  info={**res.info, "gross_outliers": int(res.info.get("gross_outliers", 0))
                                        + int(absurd.sum())})
    _check_usable(res, Y_all, res.outlier)
    return in_output_convention(res, calibration, copy=False)


def _method_of(method: Method | MovingHorizonEstimator,
               options: MHEOptions | None) -> tuple[MovingHorizonEstimator | None, str]:
    """Check estimate()'s method: ``(estimator, method)``, an MHE built already and ``"mhe"``, or None and the name."""
    if isinstance(method, MovingHorizonEstimator):
        if options is not None and options != method.options:
            raise DataError(None, "options", "no options with a built estimator (it has its own)",
                            repr(options))
        return method, "mhe"
    if method not in METHODS:
        raise DataError(None, "method", f"one of {METHODS} or a MovingHorizonEstimator", repr(method))
    return None, method


def _without_absurd(trial: Trial, name: str, Y_all: np.ndarray) -> tuple[Trial, np.ndarray, np.ndarray]:
    """Blank the slider marker's absurd frames: ``(trial, Y_all, absurd)``, the trial with them NaN."""
    # coordinates no camera volume can report (beyond ABSURD_MM): gross outliers, left out before
    # any arithmetic sees them
    absurd = (np.abs(np.nan_to_num(Y_all, nan=0.0)) > ABSURD_MM).any(axis=1)
    if absurd.any():
        Y_all = np.where(absurd[:, None], np.nan, Y_all)
        trial = dataclasses.replace(trial, markers={**trial.markers, name: Y_all})
    return trial, Y_all, absurd


def _with_process_noise(calibration: Calibration, method: str, estimator: MovingHorizonEstimator | None,
                        rig: Rig | None, progress: ProgressOption) -> Calibration:
    """The calibration with a process-noise level where the method needs one (chosen on the rig), else an error."""
    if (method not in ("geometric", "naive", "lowpass") and calibration.process_noise is None
            and estimator is None and rig is not None and rig.trials_of_kind("coupled")):
        # what `pendulum-mhe estimate --rig` does: the level from the rig's coupled trials
        from identification import process_noise

        line_sink(progress, log)("calibration has no process-noise level: choosing it from the rig's coupled "
                                 "trials")
        # a loop over logs with the same calibration and rig searches once (seconds of EKF runs)
        coupled = tuple((str(e.file), e.file.stat().st_mtime_ns) for e in rig.trials_of_kind("coupled"))
        calibration = _BUILT.get(("process noise", _fingerprint(calibration), coupled),
                                 lambda: process_noise(calibration, rig, progress=progress))
    if method not in ("geometric", "naive", "lowpass") and calibration.process_noise is None and estimator is None:
        where = ("none, and no rig (--rig) whose coupled trials would choose it" if rig is None else
                 f"none, and {rig.path} has no coupled trial to choose it from")
        raise DataError(None, "calibration noise.process_q", "a process-noise level (`pendulum-mhe identify` "
                        "chooses it on the rig's coupled trials)", where)
    return calibration


def _estimated(method: str, estimator: MovingHorizonEstimator | None, trial: Trial, Y_raw: np.ndarray,
               Y_all: np.ndarray, calibration: Calibration, options: MHEOptions | None, name: str,
               progress: ProgressOption, on_mismatch: Literal["raise", "continue"]) -> tuple[EstimateResult, int]:
    """Run the method on the trial: ``(result, k0)``, the result from frame ``k0`` on (the MHE's: from 0)."""
    runner: EstimationMethod = MHEMethod(estimator) if estimator is not None else METHOD_CLASSES[method]()
    job = Job(trial=trial, slider_raw_mm=Y_raw, slider_mm=Y_all, calibration=calibration, options=options,
              field=f"marker {name!r}", progress=progress, on_mismatch=on_mismatch)
    try:
        return runner.run(job)
    except EstimationError:
        raise                                          # a filter that diverged: its own status
    except (RuntimeError, np.linalg.LinAlgError) as exc:
        # a covariance that lost definiteness, a solver error: nothing usable. One line (a CasADi
        # error is a traceback of lines, its last one says what)
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
        raise EstimationError(method, lines[-1].removeprefix(f"{method}: ")) from exc


def _inputs(trial: object, calibration: object, rig: object, marker: str | None) -> tuple[Trial, Calibration,
                                                                                           Rig | None]:
    """estimate()'s data, read where they are paths; any other type a TypeError naming the argument."""
    def wrong(name: str, expected: str, value: object) -> TypeError:
        return TypeError(f"estimate: {name}: expected {expected}, found {type(value).__name__}")

    paths = (str, os.PathLike)
    if isinstance(rig, paths):
        rig = read_rig(rig)
    elif rig is not None and not isinstance(rig, Rig):
        raise wrong("rig", "a pendulum_rig.Rig, the path of a rig manifest (.toml) or None", rig)
    if isinstance(calibration, paths):
        calibration = read_calibration(calibration)
    elif not isinstance(calibration, Calibration):
        raise wrong("calibration", "an identification.Calibration or the path of a calibration.json", calibration)
    if isinstance(trial, paths):
        trial = read_log(trial, calibration, rig=rig, marker=marker)   # a CSV: only the columns used
    elif not isinstance(trial, Trial):
        raise wrong("trial", "a pendulum_rig.Trial or the path of a trial file", trial)
    return trial, calibration, rig


def _pad_front(res: EstimateResult, time_s: np.ndarray, k0: int) -> EstimateResult:
    """``res`` (frames ``k0:``) with the ``k0`` frames before the first tracked one put back: no estimate."""
    def pad(a: np.ndarray | None, fill: float) -> Any:  # (an array, or None for None)
        if a is None:
            return None
        a = np.asarray(a)
        return np.concatenate([np.full((k0,) + a.shape[1:], fill, dtype=a.dtype), a])

    return dataclasses.replace(
        res, time_s=np.asarray(time_s), x=pad(res.x, np.nan), x_std=pad(res.x_std, np.nan),
        step_s=pad(res.step_s, np.nan), iterations=pad(res.iterations, 0), frame_status=pad(res.frame_status, 0),
        outlier=pad(res.outlier, False), parameters=pad(res.parameters, np.nan), nis=pad(res.nis, np.nan),
        mismatch=pad(res.mismatch, False), info={**res.info, "first_tracked_frame": k0})


def _check_usable(res: EstimateResult, Y: np.ndarray, outlier: np.ndarray) -> None:
    """Raise :class:`EstimationError` when theta is not finite on a frame where the marker is tracked
    (and not an outlier: the geometric methods have no angle on a frame whose marker is absurd)."""
    tracked = np.isfinite(Y).all(axis=1) & ~outlier
    bad = tracked & ~np.isfinite(res["theta_rad"])
    if bad.any():
        k = int(np.argmax(bad))
        raise EstimationError(res.method, f"theta is not finite on {int(bad.sum())} tracked frames (first at "
                              f"t = {res.time_s[k]:.6g} s, solver status there: "
                              f"{status_label(res.status_names[res.frame_status[k]])})")


def reference_angle(trial: Trial, calibration: Calibration, *, rig: Rig | None = None) -> tuple[np.ndarray, str] | None:
    """The independent angle of a trial on its frames, rad, in the outputs' convention, and what it is.

    The reference channel (the rig manifest's ``[reference]``, else the one
    recorded in the calibration) as it reads, since every estimate is in its
    convention; else (or when that channel has no finite sample) the angle of
    the pendulum marker about the calibrated pivot, shifted by the
    calibration's theta offset; else None (:func:`mhe._reference.find_reference`
    says why, and how many frames a partly empty one has).

    Parameters
    ----------
    trial : Trial
    calibration : identification.Calibration
    rig : Rig, optional
        For the reference channel's name and unit.
    """
    ref = find_reference(trial, calibration, rig=rig)
    return (ref.theta_rad, ref.kind) if ref.usable and ref.theta_rad is not None else None


def in_output_convention(result: EstimateResult, calibration: Calibration, *, copy: bool = True) -> EstimateResult:
    """``result`` with theta shifted by the calibration's theta offset (the reference's zero).

    The model's theta is 0 at the downward vertical (gravity needs it so);
    with a reference channel in the calibration every output is in the
    reference's convention, whose sign the calibrated geometry already carries.
    """
    off = calibration.theta_offset_rad
    if off == 0.0 or "theta_rad" not in result.state_names:
        return result
    x = result.x.copy() if copy else result.x     # estimate() shifts its own fresh result in place
    x[:, result.state_names.index("theta_rad")] += off
    return dataclasses.replace(result, x=x, info={**result.info, "theta_offset_rad": off})


def _mot_table(df: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, str], list[str]]:
    """estimate.csv's table as the .mot holds it: the table (indexed by time), the status legend
    (``status_<code>`` metadata) and the header's notes (:func:`pendulum_rig.mot.write_mot`)."""
    # OpenSim's convention: inDegrees=yes says the angles are in degrees; it applies to the
    # rotational columns only (theta, theta_dot, theta_std here). The slider's columns stay in
    # metres and carry their unit in their names (r_m, r_dot_m_s), so neither a reader nor OpenSim
    # can take them for degrees; the parameter columns (<name>_estimate) are as in calibration.json.
    cols = {"theta_rad": "theta", "theta_dot_rad_s": "theta_dot", "theta_std_rad": "theta_std"}
    out = pd.DataFrame({cols.get(c, c): df[c].to_numpy() for c in df.columns if c != "time_s"},
                       index=pd.Index(df["time_s"].to_numpy(dtype=float), name="time_s"))
    for c in ("theta", "theta_dot", "theta_std"):
        out[c] = np.degrees(out[c])
    # a .mot holds numbers only: the status as a code, named by status_<code>=<status> lines
    # (key=value: OpenSim keeps them as metadata; a status's own '=' would split it elsewhere)
    legend = ["ok"] + sorted(set(out["status"]) - {"ok"})
    out["status"] = out["status"].map({n: i for i, n in enumerate(legend)}).astype(int)
    names = {f"status_{i}": " ".join(str(n).replace("=", ":").split()) for i, n in enumerate(legend)}
    params = [c for c in out.columns if c.endswith("_estimate")]
    # free text: no '=', as OpenSim would split such a line into a key and a value
    notes = ["Columns in degrees (inDegrees applies to these only): theta (deg), theta_dot (deg/s), theta_std "
             "(deg); in metres: r_m (m), r_dot_m_s (m/s); time in s"
             + (f"; {', '.join(params)}: parameters estimated with the states, as in calibration.json"
                if params else ""),
             "Column status: the frame's solver status, a code named by the status_<code> lines (0: ok); "
             "outlier: 1 where the frame's measurement is an outlier; nis: the normalised innovation squared "
             "(no unit; nan where nothing was measured); mismatch: 1 inside a sustained mismatch with the "
             "calibration"]
    return out, names, notes


def csv_frame(result: EstimateResult, rows: slice | None = None) -> pd.DataFrame:
    """estimate.csv's table of ``result`` (or of its ``rows``): :data:`CSV_COLUMNS`, then ``<name>_estimate``."""
    full = result.to_frame(rows)
    cols = list(CSV_COLUMNS) + [c for c in full.columns if c.endswith("_estimate")]
    return full if list(full.columns) == cols else full[cols]


def write_estimate(result: EstimateResult, path: str | Path) -> Path:
    """Write ``estimate.csv`` (columns :data:`CSV_COLUMNS`, then ``<name>_estimate`` for parameters
    estimated with the states) or an OpenSim ``.mot`` (degrees; ``status`` as a code with its
    legend in the header), atomically.

    The ``.mot`` is :func:`pendulum_rig.mot.write_mot`'s version-3 file: OpenSim 4.6
    (``Storage``, ``TimeSeriesTable``) reads every row and column of it, NaN where nothing was
    estimated; the status legend is metadata ``status_<code>=<status>``;
    :func:`pendulum_rig.read_mot` reads it back.

    Parameters
    ----------
    result : EstimateResult
    path : str or Path
        ``.csv`` or ``.mot``; its directory must exist.
    """
    path = Path(path)
    if path.suffix.lower() not in (".csv", ".mot"):
        raise DataError(path, "suffix", "'.csv' or '.mot'", repr(path.suffix))
    if path.suffix.lower() == ".mot":
        table, legend, notes = _mot_table(csv_frame(result))
        write_mot(table, path, in_degrees=True, metadata=legend, notes=notes)
    else:
        # frame by chunk: a 1-hour log's table (35 MB at 100 Hz) and its CSV text (45 MB) are
        # never held whole
        T, step = len(result.time_s), 20000
        with atomic_file(path, "w") as f:
            for i in range(0, max(T, 1), step):
                f.write(_csv_text(csv_frame(result, slice(i, i + step)), header=(i == 0)))
    return path


def _csv_text(frame: pd.DataFrame, *, header: bool) -> str:
    """estimate.csv's lines of a :func:`csv_frame` table: ``time_s`` exactly (the shortest text that
    reads back as the same double: a Unix-epoch time, 1.7e9 s, keeps its microseconds, where
    ``%.10g`` kept a tenth of a second), the other numbers to 10 significant digits."""
    text = frame.assign(time_s=exact_texts(frame["time_s"].to_numpy(dtype=float)))
    return text.to_csv(index=False, header=header, float_format="%.10g")
