"""Batch studies: identify many rigs and estimate all their logs, on this machine or a Dask cluster.

:func:`batch` is ``pendulum-mhe batch``: for each rig manifest, one
identification task (its calibration trials) and one estimation task per
``(log, method)`` (its ``log`` trials), each estimation depending on its rig's
identification; then one plot task per log. Tasks run in this process one
after the other (``workers=1``), on a :class:`~distributed.LocalCluster` of
worker processes, or on an existing Dask cluster (``scheduler=``).

Outputs in ``out``:

``<rig>/calibration.json``, ``<rig>/<log>.<method>.csv``
    The calibration (as ``pendulum-mhe identify`` writes it) and each
    estimate (``estimate.csv``'s columns).
``results.parquet``, ``results.csv``
    One row per ``(rig, log, method)`` and one per rig (``log`` empty: the
    identified parameters and their std): :data:`COLUMNS`.
``report.html``
    Self-contained: summary, parameters per rig, the accuracy table, each
    log's plots (``<rig>/plots/<log>_*.png``).
``.tasks/``
    The task store (:mod:`mhe.batch._store`): a rerun skips every task whose inputs
    (content hashes), options and package version are unchanged.

Inputs are read by the workers from their paths (a cluster needs them on a
filesystem its workers share); outputs are written by this process, the
client, atomically and in the order task results arrive. An output the system
refuses (:class:`~pendulum_rig.errors.OutputError`) is the run's failure, not
a task's: the run stops and ``out`` is put back as it was.
"""

from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import pandas as pd

from pendulum_rig import PARAMETER_NAMES, DataError, Rig, read_rig
from pendulum_rig.params import DERIVED_NAMES
from pendulum_rig.atomic import atomic_file, make_dirs, write_bytes_atomic
from pendulum_rig.errors import OutputError
from pendulum_rig.paths import check_output_dir, remove_on_error
from pendulum_rig.extras import require_extra
from pendulum_rig.paths import check_input_file

from pendulum_rig.version import __version__
from ._runner import DaskRunner, SerialRunner, TaskProgress
from ._store import TaskStore, file_digest, task_key
from ._tasks import ACCURACY_COLUMNS, LOG_PLOTS, estimate_task, identify_task, plot_task
from ..estimate import METHODS, write_estimate
from ..horizon import MHEOptions

if TYPE_CHECKING:
    from identification import Calibration, ShootingOptions
    from pendulum_rig import PhysicalParameters, SynthOptions

    from ._study import StudyRig

_Charts = Callable[[pd.DataFrame], Sequence[tuple[str, str | Path]]]


__all__ = ["batch", "study", "BatchOptions", "BatchResult", "COLUMNS", "PARAMETER_COLUMNS"]

#: The identified parameters and derived groups of a rig row (``N`` and ``N_std`` each).
PARAMETER_COLUMNS = PARAMETER_NAMES + DERIVED_NAMES
#: The results table's columns (a study adds its settings and ``seed`` after ``method``).
COLUMNS = (("rig", "log", "method", "status", "message", "frames", "duration_s", "wall_s", "step_ms_median",
            "reference") + tuple(ACCURACY_COLUMNS) + ("warnings",)
           + tuple(c for n in PARAMETER_COLUMNS for c in (n, f"{n}_std")))


#: The table's text columns (the others are numbers).
TEXT_COLUMNS = ("rig", "log", "method", "status", "message", "reference", "warnings")


@dataclass(frozen=True)
class BatchOptions:
    """What a batch computes (all part of the tasks' keys: a change recomputes what it touches).

    Attributes
    ----------
    methods : tuple of str
        Estimation methods, each of :data:`mhe.METHODS`.
    identify_method : {"shooting", "classical"}
    shooting : identification.ShootingOptions, optional
        The joint fit's options (default ``ShootingOptions()``).
    mhe : MHEOptions
        The MHE's options (and the smoother's loss).
    report : bool
        Write ``report.html`` and the per-log plots.
    """

    methods: tuple[str, ...] = ("mhe",)
    identify_method: str = "shooting"
    shooting: ShootingOptions | None = None
    mhe: MHEOptions = field(default_factory=MHEOptions)
    report: bool = True

    def __post_init__(self) -> None:
        from identification import ShootingOptions

        methods = tuple(self.methods)
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods or len(set(methods)) != len(methods):
            raise DataError(None, "methods", f"one or more of {', '.join(METHODS)}, each once", repr(self.methods))
        object.__setattr__(self, "methods", methods)
        if self.identify_method not in ("shooting", "classical"):
            raise DataError(None, "identify_method", "shooting | classical", repr(self.identify_method))
        if self.shooting is None:
            object.__setattr__(self, "shooting", ShootingOptions())
        elif not isinstance(self.shooting, ShootingOptions):
            raise DataError(None, "shooting", "ShootingOptions", type(self.shooting).__name__)
        if not isinstance(self.mhe, MHEOptions):
            raise DataError(None, "mhe", "MHEOptions", type(self.mhe).__name__)


@dataclass(frozen=True)
class BatchResult:
    """What a batch did.

    Attributes
    ----------
    table : pandas.DataFrame
        The results table (:data:`COLUMNS`), as written to ``results.parquet``.
    out : Path
    tasks, computed, cached, failed : int
        Tasks planned; run now; skipped as done before; failed (error rows).
    wall_s : float
    workers : int
    files : tuple of Path
        The results table, CSV and report written.
    """

    table: pd.DataFrame
    out: Path
    tasks: int
    computed: int
    cached: int
    failed: int
    wall_s: float
    workers: int
    files: tuple[Path, ...] = ()

    def to_frame(self) -> pd.DataFrame:
        """The results table."""
        return self.table

    def summary(self) -> str:
        """One line: tasks, computed, cached, failed, wall time."""
        return (f"{self.tasks} tasks: {self.computed} computed, {self.cached} cached, {self.failed} failed, "
                f"{self.wall_s:.1f} s on {self.workers} worker{'s' if self.workers != 1 else ''}")


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    name = type(exc).__name__
    if name == "KilledWorker":
        return "the worker running it died (Dask KilledWorker, after retries on other workers)"
    return f"{name}: {lines[-1] if name in ('RuntimeError', 'SolverError') and lines else (lines or [''])[0]}"


def _unique(names: list[str], alternatives: list[str]) -> list[str]:
    """``names``, each duplicate replaced by its alternative (then numbered if still not unique)."""
    out, seen = [], set()
    counts = {n: names.count(n) for n in names}
    for n, alt in zip(names, alternatives, strict=True):
        name = n if counts[n] == 1 else alt
        base, k = name, 2
        while name in seen:
            name, k = f"{base}-{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def _safe(name: str) -> str:
    return "".join(c if (c.isalnum() or c in "-_.=") else "_" for c in name).strip(".") or "rig"


@dataclass
class _Log:
    name: str
    path: Path
    digest: str | None = None
    error: str | None = None
    keys: dict[str, Any] = field(default_factory=dict)       # method -> estimation key
    pending: set[str] = field(default_factory=set)      # methods not finished
    done: dict[str, Any] = field(default_factory=dict)       # method -> result (a task's, or arrays from its CSV)


@dataclass
class _Rig:
    name: str
    manifest: Path
    settings: dict[str, Any]
    truth: bool
    rig: Rig | None = None
    error: str | None = None
    cal_key: str | None = None
    calibrated: object = None                      # the identification's handle or its cached result
    logs: list[Any] = field(default_factory=list)


class _Batch:
    """The client: plans tasks, skips done ones, submits the rest, writes what arrives."""

    def __init__(self, out: Path, options: BatchOptions, runner: SerialRunner | DaskRunner, store: TaskStore,
                 progress: TaskProgress) -> None:
        self.out, self.options, self.runner, self.store = out, options, runner, store
        self.progress = progress
        self.rows: dict[tuple[str, str, str], dict[str, Any]] = {}    # (rig, log, method) -> row
        self.rigs: list[_Rig] = []
        self.handlers: dict[str, Any] = {}
        self.computed = self.cached = 0
        self.plots: dict[tuple[str, str], list[str]] = {}             # (rig, log) -> plot files
        self.order: list[str] = []                 # rig names in the table's order (default: as added)

    # ---- planning
    def add_rig(self, manifest: Path, name: str, *, settings: dict[str, Any] | None = None,
                truth: bool = False) -> None:
        r = _Rig(name=name, manifest=Path(manifest), settings=dict(settings or {}), truth=truth)
        self.rigs.append(r)
        make_dirs(self.out / name)
        try:
            r.rig = read_rig(r.manifest, read_logs=False)
            files = [e.file for e in r.rig.logs]
            r.cal_key = self._identify_key(r.rig, name)
        except (DataError, OSError) as exc:
            r.error = _one_line(exc)
            files = _listed_logs(r.manifest)
        # a log is named by its stem; two of one stem by their paths in the rig's folder and formats
        rel = [f.relative_to(r.manifest.parent) if f.is_relative_to(r.manifest.parent) else Path(f.name)
               for f in files]
        names = _unique([_safe(f.stem) for f in files],
                        [_safe("_".join(p.with_suffix("").parts) + f"_{p.suffix[1:]}") for p in rel])
        r.logs = [_Log(name=n, path=f) for n, f in zip(names, files, strict=True)]
        self._row(r, "", self.options.identify_method)
        for log in r.logs:
            for m in self.options.methods:
                self._row(r, log.name, m)
        if r.error is not None:
            self._fail(r, "", self.options.identify_method, r.error)
            for log in r.logs:
                for m in self.options.methods:
                    self._fail(r, log.name, m, "not estimated: the rig could not be read (see its row)")
            return
        self._plan_identify(r)
        for log in r.logs:
            self._plan_log(r, log)

    def add_failed_rig(self, name: str, message: str, *, settings: dict[str, Any]) -> None:
        """A rig that could not be made (a study's simulation that failed): its error row."""
        r = _Rig(name=name, manifest=Path(), settings=dict(settings), truth=True, error=message)
        self.rigs.append(r)
        self._row(r, "", self.options.identify_method)
        self._fail(r, "", self.options.identify_method, message)

    def _identify_key(self, rig: Rig, name: str) -> str:
        o = self.options
        trials = [[e.kind, file_digest(e.file)] for e in rig.calibration_rig().trials]
        # what identification reads of the manifest (not its logs: adding one keeps the calibration)
        inputs = {"markers": [rig.pendulum_marker, rig.slider_marker],
                  "reference": [rig.encoder_channel, rig.encoder_unit], "csv": rig.csv_length_unit,
                  "known": {k: repr(v) for k, v in rig.known.items()}, "name": rig.name, "output": name,
                  "trials": trials, "method": o.identify_method, "options": repr(o.shooting)}
        return task_key("identify", inputs, version=__version__)

    def _row(self, r: _Rig, log: str, method: str) -> None:
        self.rows.setdefault((r.name, log, method), {"rig": r.name, "log": log, "method": method, **r.settings,
                                                     "status": "", "message": ""})

    def _plan_identify(self, r: _Rig) -> None:
        assert r.cal_key is not None  # (the rig was read)
        rec = self.store.get(r.cal_key)
        if rec is not None:
            from identification import read_calibration

            r.calibrated = {"calibration": read_calibration(self.out / r.name / "calibration.json"),
                            "wall_s": rec["row"].get("wall_s")}
            self.rows[(r.name, "", self.options.identify_method)].update(rec["row"])
            self._cached()
            return
        r.calibrated = self._submit(identify_task, str(r.manifest), self.options.identify_method,
                                    self.options.shooting, key=f"identify-{r.name}-{r.cal_key[-8:]}",
                                    then=lambda h: self._identified(r, h))

    def _plan_log(self, r: _Rig, log: _Log) -> None:
        rig, o = r.rig, self.options
        assert rig is not None  # (a rig that could not be read plans no log)
        try:     # a FIFO or a device is named, never opened (reading one would block or never end)
            log.digest = file_digest(check_input_file(log.path, what="log", expected="a readable trial file"))
        except DataError as exc:
            log.error = str(exc)
        except OSError as exc:
            log.error = f"cannot read the log {log.path}: {exc.strerror or exc}"
        for m in o.methods:
            if log.error is not None:
                self._fail(r, log.name, m, log.error)
                continue
            # the output's place is part of the key: two logs of the same bytes are two tasks
            inputs = {"output": f"{r.name}/{log.name}", "identify": r.cal_key, "log": log.digest, "method": m,
                      "slider": rig.slider_marker, "csv": rig.csv_length_unit, "truth": r.truth,
                      "options": repr(o.mhe) if m in ("mhe", "smoother") else None}
            key = log.keys[m] = task_key("estimate", inputs, version=__version__)
            rec = self.store.get(key)
            if rec is not None:
                self.rows[(r.name, log.name, m)].update(rec["row"])
                log.done[m] = None                      # read back from its CSV if a plot needs it
                self._cached()
                continue
            log.pending.add(m)
            self._submit(estimate_task, r.calibrated, str(log.path), m, o.mhe, rig.slider_marker,
                         rig.csv_length_unit, self._truth(r, log),
                         key=f"estimate-{r.name}-{log.name}-{m}-{key[-8:]}",  # (mypy: no lambda with a default)
                         then=lambda h, m=m: self._estimated(r, log, m, h))  # type: ignore[misc]
        self._maybe_plot(r, log)

    def _truth(self, r: _Rig, log: _Log) -> tuple[str, str] | None:
        return (str(r.manifest.parent), log.path.stem) if r.truth else None

    def _submit(self, fn: Callable[..., Any], *args: Any, key: str, then: Callable[[Any], None]) -> Any:
        h = self.runner.submit(fn, *args, key=key)
        self.handlers[h.key] = then
        self.progress.plan()
        return h

    # ---- results
    def run(self) -> None:
        for h in self.runner.completed():
            self.handlers.pop(h.key)(h)
            self.progress.finish(self.runner.in_flight())

    def _cached(self) -> None:
        """A task done in an earlier run."""
        self.cached += 1
        self.progress.plan()
        self.progress.finish(self.runner.in_flight(), cached=True)

    def _fail(self, r: _Rig, log: str, method: str, message: str) -> None:
        self.rows[(r.name, log, method)].update(status="error", message=message)
        self.progress.failed += 1
        self.progress.say(f"failed: {r.name}{'/' + log if log else ''} {method}: {message}")

    def _result(self, h: Any) -> tuple[Any, Exception | None]:
        try:
            return self.runner.result(h), None
        except OutputError:            # a full disk, a quota, a read-only folder: the run's, not the task's
            raise
        except Exception as exc:       # the task's own failure, or its dependency's, or its worker's death
            return None, exc

    def _identified(self, r: _Rig, h: Any) -> None:
        value, exc = self._result(h)
        self.computed += 1
        method = self.options.identify_method
        if exc is not None:
            r.error = _one_line(exc)
            self._fail(r, "", method, r.error)
            return
        assert r.cal_key is not None
        cal = value["calibration"]
        cal.write_json(self.out / r.name / "calibration.json")
        row = _rig_row(cal, value["wall_s"])
        self.rows[(r.name, "", method)].update(row)
        self.store.put(r.cal_key, {"row": row, "outputs": [f"{r.name}/calibration.json"]})

    def _estimated(self, r: _Rig, log: _Log, method: str, h: Any) -> None:
        value, exc = self._result(h)
        self.computed += 1
        log.pending.discard(method)
        if exc is not None:
            # a failed identification fails its estimations too (Dask may report them first)
            cal_failed = r.error is not None or (not isinstance(r.calibrated, dict)
                                                 and self._result(r.calibrated)[1] is not None)
            msg = "not estimated: the rig's identification failed (see its row)" if cal_failed else _one_line(exc)
            self._fail(r, log.name, method, msg)
        else:
            rel = f"{r.name}/{log.name}.{method}.csv"
            write_estimate(value["result"], self.out / rel)
            row = {"status": "ok", "message": "", "frames": value["frames"], "duration_s": value["duration_s"],
                   "wall_s": value["wall_s"], "step_ms_median": value["step_ms_median"],
                   "reference": value["reference"], "warnings": value.get("warnings", ""), **value["accuracy"]}
            self.rows[(r.name, log.name, method)].update(row)
            self.store.put(log.keys[method], {"row": row, "outputs": [rel], "builds": value["builds"],
                                              "worker": value["worker"], "span": value["span"]})
            log.done[method] = h
        self._maybe_plot(r, log)

    # ---- plots
    def _plot_files(self, r: _Rig, log: _Log) -> list[str]:
        return [f"{r.name}/plots/{log.name}_{name}" for _, name in LOG_PLOTS]

    def _maybe_plot(self, r: _Rig, log: _Log) -> None:
        if not self.options.report or log.pending or not log.done:
            return
        methods = [m for m in self.options.methods if m in log.done]
        key = task_key("plot", {"output": f"{r.name}/{log.name}", **{m: log.keys[m] for m in methods}},
                       version=__version__)
        if self.store.get(key) is not None:
            self.plots[(r.name, log.name)] = self._plot_files(r, log)
            return
        ests = [log.done[m] if log.done[m] is not None else _read_estimate(self.out / f"{r.name}/{log.name}.{m}.csv")
                for m in methods]
        assert r.rig is not None
        self._submit(plot_task, r.calibrated, str(log.path), r.rig.slider_marker, r.rig.csv_length_unit,
                     self._truth(r, log), methods, *ests, key=f"plot-{r.name}-{log.name}-{key[-8:]}",
                     then=lambda h: self._plotted(r, log, key, h))

    def _plotted(self, r: _Rig, log: _Log, key: str, h: Any) -> None:
        value, exc = self._result(h)
        if exc is not None:
            self.progress.say(f"no plots for {r.name}/{log.name}: {_one_line(exc)}")
        if exc is not None or not value:
            return                       # a log without a reference angle has no plots
        make_dirs(self.out / r.name / "plots")
        files = self._plot_files(r, log)
        for (_, name), rel in zip(LOG_PLOTS, files, strict=True):
            write_bytes_atomic(self.out / rel, value[name])
        self.store.put(key, {"outputs": files})
        self.plots[(r.name, log.name)] = files

    # ---- the table
    def table(self) -> pd.DataFrame:
        settings = list(dict.fromkeys(k for r in self.rigs for k in r.settings))
        cols = list(COLUMNS[:3]) + settings + list(COLUMNS[3:])
        order = {n: i for i, n in enumerate(dict.fromkeys(self.order + [r.name for r in self.rigs]))}
        keys = sorted(self.rows, key=lambda k: order[k[0]])       # stable: each rig's rows as planned
        table = pd.DataFrame([self.rows[k] for k in keys], columns=cols)
        # typed columns: text is text ("" where none), the rest numbers (NaN where none), whatever
        # rows happen to be first; the same table from Parquet, CSV or memory
        for c in cols:
            # (as objects first: a text column no row has, all NaN, is float until then)
            table[c] = table[c].astype(object).fillna("").astype(str) if c in TEXT_COLUMNS else table[c].astype(float)
        return table


def _listed_logs(manifest: Path) -> list[Path]:
    """The ``log`` files a manifest lists, read leniently (for the error rows of a rig that cannot be read)."""
    try:
        doc = tomllib.loads(manifest.read_text())
        return [manifest.parent / e["file"] for e in doc.get("trial", [])
                if isinstance(e, dict) and e.get("kind") == "log" and isinstance(e.get("file"), str)]
    except (OSError, ValueError, UnicodeDecodeError):
        return []


def _rig_row(cal: Calibration, wall_s: float) -> dict[str, Any]:
    frame = cal.to_frame()
    row = {"status": "ok", "message": str(cal.fit.status), "wall_s": wall_s,
           "warnings": " | ".join(cal.warnings)}
    v: Any                                       # a float (pandas-stubs: any scalar)
    s: Any
    for n in PARAMETER_COLUMNS:
        if n in frame.index:
            v, s = frame.loc[n, "value"], frame.loc[n, "std"]
            row[n] = float(v)
            row[f"{n}_std"] = float("nan") if s is None else float(s)
    return row


def _read_estimate(path: Path) -> dict[str, Any]:
    df = pd.read_csv(path)
    return {c: df[c].to_numpy(dtype=float) for c in ("theta_rad", "theta_dot_rad_s", "theta_std_rad") if c in df}


def _runner(scheduler: str | None, workers: int | None, dashboard: bool | str) -> SerialRunner | DaskRunner:
    if scheduler is None and workers == 1:
        return SerialRunner()
    if workers is not None and (type(workers) is not int or workers < 1):
        raise DataError(None, "workers", "a positive number of worker processes", repr(workers))
    if scheduler is not None and workers is not None:
        raise DataError(None, "workers", "no worker count with a scheduler (its workers are its own)",
                        repr(workers))
    return DaskRunner(scheduler=scheduler, workers=workers, dashboard=dashboard)


#: The names a batch writes in its folder, checked against NAME_MAX before any task (a rig's own names: 64 bytes).
_OUT_FILES = ("results.parquet", "results.csv", "report.html", ".tasks/" + "-" * 64, "-" * 64 + "/" + "-" * 64)


def _check_out(out: str | Path) -> Path:
    """The batch's folder, before any task: not a file, its names within NAME_MAX, room for a byte."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(out, "--out", "a folder (created if missing, reused to resume)", "an existing file")
    check_output_dir(out, files=_OUT_FILES, what="--out")
    return out


def batch(manifests: Iterable[str | Path], out: str | Path, *, options: BatchOptions = BatchOptions(),
          scheduler: str | None = None, workers: int | None = None, force: bool = False, progress: bool = False,
          say: Callable[[str], None] | None = None, dashboard: bool | str = True) -> BatchResult:
    """Identify every rig and estimate all its logs by every method, resumably.

    Parameters
    ----------
    manifests : sequence of str or Path
        Rig manifests (``.toml``); each one's ``log`` trials are estimated.
    out : str or Path
        Output folder (created; reused to resume: tasks done before are skipped).
    options : BatchOptions, keyword-only
        Methods and solver options.
    scheduler : str, optional, keyword-only
        An existing Dask scheduler (``tcp://HOST:PORT``); default a local cluster.
    workers : int, optional, keyword-only
        Local worker processes (default the number of cores); ``1`` runs
        every task in this process, without Dask.
    force : bool, default False, keyword-only
        Recompute every task.
    progress : bool, default False, keyword-only
        Show a progress bar over the tasks (done, failed, running).
    say : callable, optional, keyword-only
        ``say(line)``: the dashboard link, each failure, the summary (logged too: ``mhe.batch``, INFO).
    dashboard : bool or str, default True, keyword-only
        Serve the local cluster's Dask dashboard: True on 127.0.0.1 (this machine only) on a free
        port, ``"HOST:PORT"`` there (``--dashboard-address``), False not at all.

    Returns
    -------
    BatchResult
        Its ``table`` has a row per (rig, log, method) and per rig;
        ``failed`` counts the error rows. Written: ``results.parquet``,
        ``results.csv``, ``report.html`` in ``out``.

    Raises
    ------
    DataError
        A manifest path that does not exist, a bad option, ``out`` a file.
    OutputError
        An output the system refused (a full disk, a quota, a read-only
        folder), here or in a study's simulation task: ``out`` is left as it
        was before the call (what the run wrote removed, what it replaced put
        back).
    """
    paths = [Path(m) for m in manifests]
    if not paths:
        raise DataError(None, "manifests", "one or more rig manifests (.toml)", "none")
    for p in paths:                              # before any cluster starts
        check_input_file(p, what="manifest", expected="an existing rig manifest (.toml)")
    names = _unique([_safe(p.resolve().parent.name) for p in paths],
                    [_safe(f"{p.resolve().parent.name}-{p.stem}") for p in paths])

    def plan(b: _Batch) -> None:
        for p, name in zip(paths, names, strict=True):
            b.add_rig(p, name)

    return _execute(out, options, scheduler, workers, force, progress, say, dashboard, plan)


def _execute(out: str | Path, options: BatchOptions, scheduler: str | None, workers: int | None, force: bool,
             progress: bool, say: Callable[[str], None] | None, dashboard: bool | str,
             plan: Callable[[_Batch], None], *,
             charts: _Charts | None = None, settings: Sequence[str] = ()) -> BatchResult:
    require_extra("batch", what="a batch")   # Parquet and the report even in one process; Dask for workers
    if not isinstance(options, BatchOptions):
        raise DataError(None, "options", "BatchOptions", type(options).__name__)
    out = _check_out(out)
    # a full disk (or any other refused output) leaves the folder as it was: what the run created is
    # removed, what it replaced put back, the task store included (an interruption keeps what finished)
    with remove_on_error(out):
        make_dirs(out)
        return _run(out, options, scheduler, workers, force, progress, say, dashboard, plan, charts, settings)


def _run(out: Path, options: BatchOptions, scheduler: str | None, workers: int | None, force: bool,
         progress: bool, say: Callable[[str], None] | None, dashboard: bool | str, plan: Callable[[_Batch], None],
         charts: _Charts | None, settings: Sequence[str]) -> BatchResult:
    t0 = time.perf_counter()
    runner = _runner(scheduler, workers, dashboard)
    bar = TaskProgress(progress, say)
    b = _Batch(out, options, runner, TaskStore(out, force=force), bar)
    try:
        if runner.dashboard_link:
            bar.say(f"Dask dashboard: {runner.dashboard_link} ({runner.workers} workers)")
        plan(b)
        b.run()
    finally:
        bar.close()
        runner.close()               # on Ctrl-C too: the cluster stops, the store keeps what finished
    table = b.table()
    files = _write_table(table, out)
    if options.report:
        files.append(_write_report(b, table, out, charts(table) if charts else (), settings))
    rows = table[table["status"] != ""]
    return BatchResult(table=table, out=out, tasks=len(rows), computed=b.computed, cached=b.cached,
                       failed=int((table["status"] == "error").sum()), wall_s=time.perf_counter() - t0,
                       workers=runner.workers, files=tuple(files))


def _write_table(table: pd.DataFrame, out: Path) -> list[Path]:
    with atomic_file(out / "results.parquet") as f:
        table.to_parquet(f, engine="pyarrow", index=False)
    with atomic_file(out / "results.csv", "w") as f:
        table.to_csv(f, index=False, float_format="%.10g")
    return [out / "results.parquet", out / "results.csv"]


def _write_report(b: _Batch, table: pd.DataFrame, out: Path, charts: Sequence[tuple[str, str | Path]],
                  settings: Sequence[str]) -> Path:
    from ._report import write_batch_report

    plots = {k: [(cap, out / rel) for (cap, _), rel in zip(LOG_PLOTS, files, strict=True)]
             for k, files in b.plots.items()}
    notes = [f"{len(b.rigs)} rigs; methods {', '.join(b.options.methods)}; package version {__version__}"]
    return write_batch_report(out / "report.html", table, plots=plots, charts=list(charts), settings=settings,
                              notes=notes)


def study(preset: str | PhysicalParameters, vary: Mapping[str, Sequence[Any]], seeds: int, out: str | Path, *,
          options: BatchOptions = BatchOptions(), base: SynthOptions | None = None, scheduler: str | None = None,
          workers: int | None = None, force: bool = False, progress: bool = False,
          say: Callable[[str], None] | None = None, dashboard: bool | str = True) -> BatchResult:
    """A simulation study: every combination of the varied settings x seeds, simulated, identified,
    estimated and scored against the truth.

    Parameters
    ----------
    preset : str or PhysicalParameters
        The parameters every rig starts from (``"paper"``).
    vary : dict of str to sequence
        Setting -> values (:data:`mhe.batch.VARY_KEYS`; :func:`mhe.batch.parse_vary` reads ``--vary``).
    seeds : int
        Seeds per combination (the marker noise and the gaps).
    out : str or Path
        Output folder: the simulated rigs in ``rigs/<name>/``, then as :func:`batch`
        (``<name>/calibration.json``, the estimates, ``results.parquet``, ``report.html``),
        and the planning charts ``charts/rmse_vs_<setting>.png``.
    options, scheduler, workers, force, progress, say, dashboard
        As :func:`batch`.
    base : SynthOptions, optional, keyword-only
        How every rig is recorded before the varied settings (default C3D only).

    Returns
    -------
    BatchResult
        Its table has a column per varied setting and ``seed``; the accuracy
        columns are against the simulated truth (``reference`` is ``truth``).
    """
    from ._study import study_rigs

    rigs = study_rigs(preset, vary, seeds, base=base)
    names = list(vary) + ["seed"]

    def plan(b: _Batch) -> None:
        make_dirs(b.out / "rigs")
        b.order = [sr.name for sr in rigs]       # the table's order, whatever order the simulations end in
        for sr in rigs:
            _plan_simulation(b, sr)

    def charts(table: pd.DataFrame) -> list[tuple[str, str | Path]]:
        from ._study import plot_planning

        make_dirs(out_dir / "charts")
        return [(f"theta RMSE against {Path(p).stem.removeprefix('rmse_vs_')}", p)
                for p in plot_planning(table, names, out_dir / "charts")]

    out_dir = Path(out)                          # checked (and made) by _execute before the charts need it
    return _execute(out_dir, options, scheduler, workers, force, progress, say, dashboard, plan, charts=charts,
                    settings=names)


def _plan_simulation(b: _Batch, sr: StudyRig) -> None:
    from ._tasks import simulate_task
    from ._study import STUDY_MANIFEST

    settings = {**sr.settings, "seed": sr.seed}
    folder = b.out / "rigs" / sr.name
    rel = [f"rigs/{sr.name}/{STUDY_MANIFEST}", f"rigs/{sr.name}/truth.json"]
    key = task_key("simulate", {"rig": repr(sr), "output": rel[0]}, version=__version__)
    if b.store.get(key) is not None:
        b.add_rig(folder / STUDY_MANIFEST, sr.name, settings=settings, truth=True)
        return

    def simulated(h: Any) -> None:
        value, exc = b._result(h)
        if exc is not None:
            b.add_failed_rig(sr.name, f"not simulated: {_one_line(exc)}", settings=settings)
            return
        b.store.put(key, {"outputs": rel})
        b.add_rig(Path(value["manifest"]), sr.name, settings=settings, truth=True)

    make_dirs(folder)
    b._submit(simulate_task, sr, str(folder), key=f"simulate-{sr.name}-{key[-8:]}", then=simulated)
