"""Batch studies (issue 10) with real Dask, no mocks: serial and a 2-worker LocalCluster agree, a
scheduler and workers started as separate processes agree, failures are rows, a killed run resumes.

The rigs are randomised (:func:`pendulum_rig.random_rig.random_rig`: geometry, yaw, friction,
rate, noise, dropouts, encoder sign), simulated by the non-smooth simulator, with short trials
and the classical identification so that the whole module stays near a minute.
"""

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from identification import identify, read_calibration
from mhe import estimate
from mhe.batch import COLUMNS, BatchOptions, batch
from mhe.cli import main
from pendulum_rig import DataError, read_rig, read_trial, simulate_rig, write_c3d
from pendulum_rig.random_rig import random_rig
from conftest import sigint_default

LOG = '\n[[trial]]\nfile = "{file}"\nkind = "log"\n'
DURATIONS = (8.0, 2.5, 8.0, 4.0)
OPTIONS = BatchOptions(methods=("mhe", "ekf", "geometric"), identify_method="classical")
#: Columns that are measured times, not results: everything else must agree between runs.
TIMES = ("wall_s", "step_ms_median")


def _rig(seed: int, folder: Path, *, corrupt_log: bool = False) -> Path:
    rr = random_rig(seed, durations_s=DURATIONS)
    simulate_rig(rr.params, folder, options=rr.options)
    # a second log of the rig: another recording (a byte copy would be one recording listed twice)
    write_c3d(read_trial(folder / "coupled_holdout.c3d").select(stop_s=3.0), folder / "log_b.c3d")
    logs = ["coupled_holdout.c3d", "log_b.c3d"]
    if corrupt_log:
        (folder / "broken.c3d").write_bytes(b"this is not a C3D file" * 40)
        logs.append("broken.c3d")
    manifest = folder / "rig.toml"
    manifest.write_text(manifest.read_text() + "".join(LOG.format(file=f) for f in logs))
    return manifest


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_rigs")
    good = [_rig(3, root / "rig3", corrupt_log=True), _rig(4, root / "rig4")]
    # a rig whose calibration trial is missing: its row and its logs' rows are errors
    shutil.copytree(root / "rig4", root / "nocal")
    (root / "nocal" / "locked_decay.c3d").unlink()
    return good + [root / "nocal" / "rig.toml"]


@pytest.fixture(scope="module")
def serial(rigs, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch_serial")
    return batch(rigs, out, options=OPTIONS, workers=1)


def _same_table(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns)
    text = [c for c in a.columns if not pd.api.types.is_numeric_dtype(a[c])]
    assert a[text].astype(str).equals(b[text].astype(str)), "rows, statuses or messages differ"
    num = [c for c in a.columns if c not in text and c not in TIMES]
    # the same deterministic computations in other processes: equal to rounding (1e-9)
    np.testing.assert_allclose(a[num].to_numpy(float), b[num].to_numpy(float), rtol=1e-9, atol=1e-12)


def _same_estimates(out_a: Path, out_b: Path) -> int:
    files = sorted(p.relative_to(out_a) for p in out_a.glob("*/*.csv"))
    assert files
    for rel in files:
        a, b = pd.read_csv(out_a / rel), pd.read_csv(out_b / rel)
        np.testing.assert_allclose(a["theta_rad"], b["theta_rad"], rtol=0, atol=1e-9, equal_nan=True)
    return len(files)


def test_the_serial_batch_gives_one_row_per_task_with_the_failures_as_rows(serial, rigs):
    t = serial.table
    assert tuple(c for c in t.columns) == COLUMNS
    # 3 rigs; rig3: 3 logs, rig4 and nocal: 2 logs; 3 methods each
    assert len(t) == 3 + (3 + 2 + 2) * 3 and serial.tasks == len(t)
    ok = t[t["status"] == "ok"]
    bad = t[t["status"] == "error"]
    assert len(ok) == 2 + 4 * 3 and serial.failed == len(bad) == 1 + 3 + 2 * 3
    # the corrupt log: its three rows name the file; the missing calibration trial: the rig's row
    # names the file, its logs' rows point to it
    assert bad[bad["log"] == "broken"]["message"].str.contains("broken.c3d").all()
    nocal = bad[bad["rig"] == "nocal"]
    assert nocal[nocal["log"] == ""]["message"].str.contains("locked_decay.c3d").all()
    assert nocal[nocal["log"] != ""]["message"].str.startswith("not estimated").all()
    # the model-based estimators on these rigs: well under the geometric baseline's error and
    # under 0.5 deg (noise <= 0.5 mm on a >= 150 mm lever is < 0.2 deg per frame, filtered)
    est = ok[ok["log"] != ""]
    assert (est[est["method"] != "geometric"]["theta_rmse_deg"] < 0.5).all()
    assert (est["reference"] == "encoder").all() and (est["frames"] > 0).all()
    # the parameters and their std (the classical procedure assumes alpha and takes L from the
    # markers: no std for either)
    rig_rows = ok[ok["log"] == ""]
    for name in ("mu", "gamma", "omega_s", "delta1", "eta"):
        assert np.isfinite(rig_rows[[name, f"{name}_std"]].to_numpy(float)).all()
    assert rig_rows["alpha_std"].isna().all() and rig_rows["warnings"].str.contains("alpha").all()


def test_the_batch_outputs_are_what_identify_and_estimate_give(serial, rigs):
    # the known answer: the calibration and an estimate by the library calls, in this process
    rig = read_rig(rigs[0], read_logs=False)     # its corrupt log is not read
    direct = identify(rig, method="classical")
    stored = read_calibration(serial.out / "rig3" / "calibration.json")
    assert stored.parameters == direct.parameters
    log = read_trial(rig.path.parent / "log_b.c3d")
    res = estimate(log, direct, method="mhe", rig=rig)
    csv = pd.read_csv(serial.out / "rig3" / "log_b.mhe.csv")
    np.testing.assert_allclose(csv["theta_rad"], res["theta_rad"], rtol=0, atol=1e-9, equal_nan=True)
    # written: the table in both formats, equal; the estimates; the report
    assert pd.read_parquet(serial.out / "results.parquet").equals(serial.table)
    again = pd.read_csv(serial.out / "results.csv", keep_default_na=False, na_values=[""])
    np.testing.assert_allclose(again["theta_rmse_deg"].to_numpy(float), serial.table["theta_rmse_deg"].to_numpy(float),
                               rtol=1e-9, equal_nan=True)
    # the model is built once per worker process: the tasks after a rig's first build nothing
    records = [json.loads(p.read_text()) for p in (serial.out / ".tasks").glob("estimate-*.json")]
    assert sum(r["builds"] for r in records) == 2 * 2    # 2 rigs: the model and the MHE each


def test_a_rerun_skips_every_done_task_and_the_command_exits_1_naming_the_failures(serial, rigs, capsys):
    # the failed tasks run again (they are not stored); the others are skipped
    code = main(["batch", *map(str, rigs), "--out", str(serial.out), "--workers", "1", "--identify-method",
                 "classical", "--methods", "mhe,ekf,geometric", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 1
    assert f"{serial.failed} of {serial.tasks} tasks failed" in err
    # the corrupt log's 3 tasks run again (and fail); the rig that cannot be read fails before any task
    assert f"3 computed, {serial.tasks - serial.failed} cached, {serial.failed} failed" in out
    _same_table(pd.read_parquet(serial.out / "results.parquet"), serial.table)
    # without --quiet: one progress bar over the tasks, with its counts
    main(["batch", *map(str, rigs), "--out", str(serial.out), "--workers", "1", "--identify-method",
          "classical", "--methods", "mhe,ekf,geometric"])
    err = capsys.readouterr().err
    assert "batch:" in err and "failed=" in err and "running=" in err and "cached=" in err


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.rows, self.images, self.text = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "data-rig" in a:
            self.rows.append((a["data-rig"], a["data-log"], a["data-method"]))
        if tag == "img":
            self.images.append(a["src"])

    def handle_data(self, data):
        self.text.append(data)


def test_the_report_parses_names_every_rig_and_log_and_its_images_decode(serial):
    import matplotlib.image

    page = _Page()
    page.feed((serial.out / "report.html").read_text())
    est = serial.table[serial.table["log"] != ""]
    assert sorted(page.rows) == sorted(zip(est["rig"], est["log"], est["method"], strict=True))
    text = " ".join(page.text)
    for name in set(serial.table["rig"]) | set(est["log"]):
        assert name in text
    # 4 good logs x 2 plots, each embedded and decodable
    assert len(page.images) == 8
    for src in page.images:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        img = matplotlib.image.imread(io.BytesIO(base64.b64decode(data)))
        assert img.ndim == 3 and img.shape[0] > 100


def test_a_two_worker_local_cluster_gives_the_serial_numbers(serial, rigs, tmp_path):
    lines = []
    res = batch(rigs, tmp_path, options=OPTIONS, workers=2, say=lines.append)
    assert res.workers == 2 and res.computed == serial.computed
    assert any(line.startswith("Dask dashboard: http://") for line in lines)
    _same_table(res.table, serial.table)
    assert _same_estimates(serial.out, tmp_path) == 12
    records = [json.loads(p.read_text()) for p in (tmp_path / ".tasks").glob("estimate-*.json")]
    # the tasks ran in the workers, and each worker built a rig's model and MHE at most once
    assert os.getpid() not in {r["worker"] for r in records}
    assert sum(r["builds"] for r in records) <= 2 * 2 * 2


def test_a_scheduler_and_workers_started_as_separate_processes_give_the_same_table(serial, rigs, tmp_path):
    dask = Path(sys.executable).with_name("dask")
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(300):
            if sched_file.is_file() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      env=env))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        # one rig and the one that cannot be read (the two-rig run is the LocalCluster test's)
        res = batch(rigs[1:], tmp_path / "out", options=OPTIONS, scheduler=address)
        assert res.workers == 2
        _same_table(res.table, serial.table[serial.table["rig"] != "rig3"].reset_index(drop=True))
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def _records(out: Path, kind: str) -> int:
    return len(list((out / ".tasks").glob(f"{kind}-*.json")))


def _wait_for(proc, out: Path, kind: str, n: int) -> None:
    for _ in range(1200):
        if _records(out, kind) >= n:
            return
        assert proc.poll() is None, "the batch ended before it could be interrupted"
        time.sleep(0.05)
    raise AssertionError(f"no {kind} record after a minute")


def test_ctrl_c_stops_cleanly_a_killed_run_resumes_and_only_unfinished_tasks_run(serial, rigs, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mhe.cli", "batch", str(rigs[1]), "--out", str(out), "--workers", "1",
           "--identify-method", "classical", "--methods", "mhe,ekf,geometric", "--quiet", "--no-report"]
    # Ctrl-C once the identification is stored: exit 130, one line saying how to resume
    # (SIGINT to its default and unblocked in the child: a job started in the background inherits
    # it ignored, a thread of the test process may have it blocked)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    _wait_for(proc, out, "identify", 1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in err and "resumes" in err, (proc.returncode, err[-3000:])
    # the rerun skips the identification; killed (SIGKILL: no clean-up at all) after an estimate
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(proc, out, "estimate", 1)
    proc.kill()
    proc.wait()
    done = _records(out, "estimate")
    assert 1 <= done < 6
    # every stored task's output is complete; no temporary file has a final name
    for p in (out / ".tasks").glob("estimate-*.json"):
        rel = json.loads(p.read_text())["outputs"][0]
        log = Path(rel).name.split(".")[0]             # <rig>/<log>.<method>.csv
        assert len(pd.read_csv(out / rel)) == read_trial(rigs[1].parent / f"{log}.c3d").n_frames
    res = batch([rigs[1]], out, options=dataclasses_replace(OPTIONS, report=False), workers=1)
    assert (res.computed, res.cached, res.failed) == (6 - done, 1 + done, 0)
    want = serial.table[serial.table["rig"] == "rig4"].reset_index(drop=True)
    _same_table(res.table, want)
    # an output replaced by hand (another rig's calibration) is not taken for the task's own: the
    # identification runs again and writes this rig's calibration back; its estimates are still valid
    shutil.copy(serial.out / "rig3" / "calibration.json", out / "rig4" / "calibration.json")
    res = batch([rigs[1]], out, options=dataclasses_replace(OPTIONS, report=False), workers=1)
    assert (res.computed, res.cached) == (1, 6)
    assert read_calibration(out / "rig4" / "calibration.json").parameters == \
        read_calibration(serial.out / "rig4" / "calibration.json").parameters
    _same_table(res.table, want)


def dataclasses_replace(obj, **changes):
    import dataclasses

    return dataclasses.replace(obj, **changes)


SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "rig.toml"


@pytest.mark.parametrize("args, words", [
    (["batch", "nope.toml"], ["nope.toml", "no such file"]),
    (["batch", str(SAMPLE), "--workers", "0"], ["--workers", "positive", "0"]),
    (["batch", str(SAMPLE), "--methods", "mhe,magic"], ["methods", "magic"]),
    (["study", "--vary", "noise_mm=abc"], ["--vary", "noise_mm=abc"]),
    (["study", "--vary", "bogus=1"], ["bogus", "noise_mm"]),
    (["study", "--seeds", "0"], ["seeds", "0"]),
])
def test_bad_input_is_one_line_and_exit_2_before_any_task(args, words, tmp_path, capsys):
    code = main([*args, "--out", str(tmp_path / "out"), "--quiet"])
    _, err = capsys.readouterr()
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("pendulum-mhe: error: ")
    for w in words:
        assert w in err
    assert not (tmp_path / "out" / ".tasks").exists()


def test_an_output_folder_that_is_a_file_and_a_damaged_task_record_are_named(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["batch", str(SAMPLE), "--out", str(tmp_path / "file"), "--quiet"]) == 2
    assert "an existing file" in capsys.readouterr().err
    from mhe.batch._store import TaskStore

    store = TaskStore(tmp_path / "out")
    (tmp_path / "out" / "x.csv").write_text("theta_rad\n0.1\n")
    store.put("estimate-abc", {"outputs": ["x.csv"], "row": {}})
    assert store.get("estimate-abc")["outputs"] == ["x.csv"]
    (tmp_path / "out" / "x.csv").write_text("theta_rad\n0.2\n")            # replaced by hand: not done
    assert store.get("estimate-abc") is None
    (tmp_path / "out" / "x.csv").unlink()                                   # gone: not done
    assert store.get("estimate-abc") is None
    (tmp_path / "out" / ".tasks" / "estimate-abc.json").write_text("{half a rec")
    with pytest.raises(DataError, match=r"estimate-abc\.json: task record"):
        store.get("estimate-abc")


def test_a_task_whose_worker_dies_is_an_error_row_message_and_the_cluster_goes_on():
    import dask

    from mhe.batch._runner import DaskRunner
    from mhe.batch._run import _one_line

    def die():
        os._exit(3)                 # the worker process ends mid-task, as a native crash would

    def fine(x):
        return x + 1

    # Dask retries a task whose worker died on another worker: once here (the default is 3)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        runner = DaskRunner(workers=1, dashboard=False)
        try:
            # the next task only once the dying one has failed: a task queued on the dying worker
            # beside it would be killed with it (and, at one allowed failure, fail too)
            runner.submit(die, key="die")
            results = {}
            for h in runner.completed():
                try:
                    results[h.key] = runner.result(h)
                except Exception as exc:                 # the task's failure, as the batch sees it
                    results[h.key] = _one_line(exc)
                if h.key == "die":
                    runner.submit(fine, 41, key="fine")
        finally:
            runner.close()
    assert results == {"fine": 42, "die": "the worker running it died (Dask KilledWorker, after retries on "
                                          "other workers)"}


def test_a_study_scores_against_the_truth_and_charts_rmse_against_each_setting(tmp_path):
    from mhe.batch import study
    from pendulum_rig.synth import SynthOptions, TrialSpec

    base = SynthOptions(formats=("c3d",), trials=(
        TrialSpec("locked_decay", "locked", 8.0, theta0_rad=0.5),
        TrialSpec("slider_decay", "slider", 2.5, r0_offset_mm=15.0),
        TrialSpec("coupled_decay", "coupled", 8.0, theta0_rad=0.5, r0_offset_mm=6.0),
        TrialSpec("coupled_holdout", "coupled", 4.0, theta0_rad=-0.4, in_manifest=False)))
    opts = BatchOptions(methods=("ekf", "geometric"), identify_method="classical")
    res = study("paper", {"noise_mm": (0.1, 1.0)}, 1, tmp_path, options=opts, base=base, workers=1)
    t = res.table
    assert list(t.columns[:5]) == ["rig", "log", "method", "noise_mm", "seed"] and res.failed == 0
    est = t[t["log"] != ""].set_index(["method", "noise_mm"])
    assert (est["reference"] == "truth").all()
    # the known answer: the geometric angle is the marker's own, its error is the marker noise
    # seen through the geometry: 10x the noise, 10x the error (5-20x: one 4 s log, one seed)
    ratio = est.loc[("geometric", 1.0), "theta_rmse_deg"] / est.loc[("geometric", 0.1), "theta_rmse_deg"]
    assert 5 < ratio < 20
    # the filter's error grows too (on 8 s calibration trials and a 4 s log it is dominated by the
    # rough classical parameters and the start-up, not by the noise: only its direction is known)
    assert est.loc[("ekf", 1.0), "theta_rmse_deg"] > est.loc[("ekf", 0.1), "theta_rmse_deg"]
    charts = sorted(p.name for p in (tmp_path / "charts").glob("*.png"))
    assert charts == ["rmse_vs_noise_mm.png", "rmse_vs_seed.png"]
    page = _Page()
    page.feed((tmp_path / "report.html").read_text())
    assert len(page.images) == 2 + 2 * 2        # the charts, and 2 plots for each of the 2 logs
    again = study("paper", {"noise_mm": (0.1, 1.0)}, 1, tmp_path, options=opts, base=base, workers=1)
    assert (again.computed, again.cached) == (0, res.tasks)
