"""Issue 21, items 6, 8 and 9: times written to the microsecond at a Unix epoch, what listens where
(the Dask dashboard, LSL sources of one name), and wide CSV inputs read by their header first."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import socket
import subprocess
import sys
import textwrap
import urllib.request
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from pendulum_rig import DataError, Trial, read_trial
from pendulum_rig.errors import MAX_PART_CHARS, name_list

from conftest import stream_rows

ROOT = Path(__file__).resolve().parents[1]
EPOCH_S = 1.7e9          # a Unix-epoch time of 2023: a double's step there is 2.4e-7 s
MICRO_S = 1e-6           # the resolution every written time must keep (issue 21, item 6)


# ---------------------------------------------------------------- a short random rig, at an epoch

@pytest.fixture(scope="module")
def epoch_rig(tmp_path_factory):
    """A randomised rig (seed 5, short trials: 1.4 s to simulate), its true calibration and its
    held-out trial shifted to a Unix-epoch time (1.7e9 s plus a seeded offset of whole microseconds)."""
    from identification import ProcessNoise
    from mhe.synthetic import truth_calibration
    from pendulum_rig.random_rig import random_rig
    from pendulum_rig.synth import simulate_rig

    folder = tmp_path_factory.mktemp("epoch_rig")
    rr = random_rig(5, durations_s=(1.0, 0.5, 1.0, 2.0))
    simulate_rig(rr.params, folder, options=rr.options)
    cal = dataclasses.replace(truth_calibration(rr), process_noise=ProcessNoise(q=(1e-4, 1e-6)))
    holdout = read_trial(folder / "coupled_holdout.c3d")
    return SimpleNamespace(cal=cal, trial=holdout, folder=folder)


def _shifted(trial: Trial, t0: float) -> Trial:
    analog_t = trial.analog_time_s + t0 if trial.analog_time_s.size else trial.analog_time_s
    return dataclasses.replace(trial, time_s=trial.time_s + t0, analog_time_s=analog_t)


def _offsets(seed: int) -> list[float]:
    """1.7e9 s, and a seeded epoch between 1e9 and 2e9 s in whole microseconds."""
    rng = np.random.default_rng(seed)
    return [EPOCH_S, float(rng.integers(10**15, 2 * 10**15)) * MICRO_S]


# ---------------------------------------------------------------- item 6: precise time

@pytest.mark.parametrize("t0", _offsets(61))
def test_estimate_csv_and_mot_keep_every_microsecond(epoch_rig, tmp_path, t0):
    from mhe.estimate import estimate, write_estimate
    from pendulum_rig.mot import read_mot

    trial = _shifted(epoch_rig.trial, t0)
    result = estimate(trial, epoch_rig.cal, method="geometric")
    csv = write_estimate(result, tmp_path / "estimate.csv")
    mot = write_estimate(result, tmp_path / "estimate.mot")
    back_csv = pd.read_csv(csv)["time_s"].to_numpy()        # pandas' default parser, as a user reads it
    back_mot = np.asarray(read_mot(mot).index, dtype=float)
    for back in (back_csv, back_mot):
        # 1 us is the requirement; the text is the double's shortest exact form, so a reader is
        # off by at most a rounding step of its parser (2.4e-7 s at 1.7e9 s)
        assert np.abs(back - trial.time_s).max() <= MICRO_S
        assert len(np.unique(back)) == len(trial.time_s)    # %.10g had 61 distinct times in 6,001
    assert result.time_s[0] == trial.time_s[0]


def test_stream_csv_rows_keep_every_microsecond(epoch_rig, tmp_path):
    from mhe.online._writer import CsvWriter, RowText
    from mhe.estimate import estimate

    trial = _shifted(epoch_rig.trial, EPOCH_S)
    result = estimate(trial, epoch_rig.cal, method="geometric")
    writer = CsvWriter(tmp_path / "live.csv", RowText(result.state_names))   # what `stream --out` appends
    writer.put(stream_rows(result))
    writer.put(stream_rows(result))               # a second batch: no header again
    writer.close()
    back = pd.read_csv(tmp_path / "live.csv")["time_s"].to_numpy()
    # 1 us, the requirement (the text is the double's shortest exact form: Python reads it back exactly)
    assert np.abs(back - np.concatenate([trial.time_s, trial.time_s])).max() <= MICRO_S
    assert [float(line.split(",", 1)[0]) for line in (tmp_path / "live.csv").read_text().splitlines()[1:]] \
        == [*trial.time_s.tolist(), *trial.time_s.tolist()]


@pytest.mark.parametrize("t0", _offsets(62))
def test_trial_writers_keep_every_microsecond_and_the_rate(epoch_rig, tmp_path, t0):
    from pendulum_rig.csvfiles import write_csv
    from pendulum_rig.trc import write_trc

    trial = _shifted(epoch_rig.trial, t0)
    for path in (write_csv(trial, tmp_path / "t.csv"), write_trc(trial, tmp_path / "t.trc")):
        back = read_trial(path)
        assert np.abs(back.time_s - trial.time_s).max() <= MICRO_S      # 1 us: the requirement
        assert len(np.unique(back.time_s)) == len(trial.time_s)
        # the rate from the times: the intervals at 1.7e9 s differ by a double's step (2.4e-7 s),
        # the reader averages those near the median: the file's 99 Hz to 9 digits
        assert back.rate_hz == pytest.approx(epoch_rig.trial.rate_hz, rel=1e-8)


def test_mot_times_round_trip_exactly_at_microsecond_steps(tmp_path):
    """Known answer: 1 us steps at 1.7e9 s are 1.7e9 + k * 1e-6, each kept (%.9g wrote them all as 1.7e9)."""
    from pendulum_rig.mot import read_mot, write_mot

    t = EPOCH_S + np.arange(7) * MICRO_S
    write_mot(pd.DataFrame({"x": np.arange(7.0)}, index=t), tmp_path / "m.mot", in_degrees=False)
    back = np.asarray(read_mot(tmp_path / "m.mot").index, dtype=float)
    assert len(np.unique(back)) == 7
    assert np.abs(back - t).max() <= 0.25 * MICRO_S      # a quarter step: each read as its own microsecond


def test_true_states_gz_keeps_every_microsecond(tmp_path):
    """simulate's truth/<trial>_states.csv.gz: the times exactly too (%.10g kept 0.1 s at 1.7e9 s)."""
    from pendulum_rig.synth import write_states

    t = EPOCH_S + np.arange(7) * MICRO_S
    write_states(pd.DataFrame({"time_s": t, "theta_rad": np.linspace(0, 1, 7)}), tmp_path / "s.csv.gz")
    back = pd.read_csv(tmp_path / "s.csv.gz")["time_s"].to_numpy()
    assert len(np.unique(back)) == 7 and np.abs(back - t).max() <= 0.25 * MICRO_S   # as the .mot above


def test_opensim_reads_the_epoch_times_of_a_mot_and_a_trc(epoch_rig, tmp_path):
    """OpenSim's readers (Storage, TimeSeriesTable, TimeSeriesTableVec3) on the exact-time files, in
    its own process (tests/test_opensim.py: it cannot share one with CasADi)."""
    if importlib.util.find_spec("opensim") is None:
        pytest.skip("opensim is not installed (pip install opensim)")
    from test_opensim import OpenSim   # (tests/ is on the path: pytest's rootdir conftest)

    from mhe.estimate import estimate, write_estimate
    from pendulum_rig.trc import write_trc

    trial = _shifted(epoch_rig.trial, EPOCH_S)
    mot = str(write_estimate(estimate(trial, epoch_rig.cal, method="geometric"), tmp_path / "e.mot"))
    trc = str(write_trc(trial, tmp_path / "t.trc"))
    osim = OpenSim(tmp_path / "child.log")
    try:
        times = [osim("storage", path=mot)["time"], osim("table", path=mot)["time"], osim("vec3", path=trc)["time"]]
    finally:
        osim.close()
    for t in times:    # OpenSim parses the exact text: within 1 us (the requirement), each time its own
        assert np.abs(np.asarray(t) - trial.time_s).max() <= MICRO_S and len(np.unique(t)) == len(t)


# ---------------------------------------------------------------- item 8: what listens where

def _listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every listening TCP socket of the process and its children."""
    psutil = pytest.importorskip("psutil")
    proc = psutil.Process(pid)
    out = []
    for p in [proc, *proc.children(recursive=True)]:
        try:
            conns = p.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        out += [(c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN]
    return out


@pytest.mark.parametrize("address, bad", [
    ("127.0.0.1:0", False), ("0.0.0.0:8787", False), ("[::1]:8787", False), ("localhost:65535", False),
    (":0", True), ("127.0.0.1", True), ("127.0.0.1:http", True), ("127.0.0.1:65536", True), ("a b:1", True),
])
def test_dashboard_address_is_host_and_port(address, bad):
    from mhe.batch._runner import dashboard_address

    if bad:
        with pytest.raises(DataError, match="--dashboard-address: expected HOST:PORT"):
            dashboard_address(address)
    else:
        assert dashboard_address(address) == address


def _cluster_listeners(dashboard: bool | str) -> tuple[list[tuple[str, int]], str, dict]:
    from mhe.batch._runner import DaskRunner

    runner = DaskRunner(workers=1, dashboard=dashboard)
    try:
        listening = _listening(__import__("os").getpid())
        link = str(runner.dashboard_link)
        port = int(link.split("://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
        host = link.split("://", 1)[1].split("/", 1)[0].rsplit(":", 1)[0]
        with urllib.request.urlopen(f"http://{host}:{port}/json/identity.json", timeout=20) as r:
            identity = json.loads(r.read())
    finally:
        runner.close()
    return listening, link, identity


def test_local_cluster_listens_on_loopback_only():
    listening, link, identity = _cluster_listeners(True)
    assert identity["type"] == "Scheduler"
    assert link.startswith("http://127.0.0.1:")
    # the scheduler, the worker, its nanny and the dashboard: each on 127.0.0.1 (was 0.0.0.0:<port>)
    assert listening and {ip for ip, _ in listening} == {"127.0.0.1"}


def test_dashboard_address_picks_the_dashboards_host():
    """Seeded: the dashboard on a drawn loopback address (127.x.y.z answers on Linux's lo)."""
    rng = np.random.default_rng(81)
    host = "127." + ".".join(str(int(v)) for v in rng.integers(1, 255, size=3))
    listening, link, _ = _cluster_listeners(f"{host}:0")
    assert link.startswith(f"http://{host}:")
    port = int(link.rsplit(":", 1)[1].split("/", 1)[0])
    assert (host, port) in listening                   # the dashboard there, the rest on 127.0.0.1
    assert {ip for ip, _ in listening} == {"127.0.0.1", host}


def test_batch_cli_passes_the_dashboard_address(tmp_path, monkeypatch, capsys):
    from mhe.cli import main

    batch_module = importlib.import_module("mhe.batch._run")   # the module that runs the batch
    seen: dict = {}

    def fake_batch(rigs, out, **kw):
        seen.update(kw)
        return SimpleNamespace(summary=lambda: "0 tasks", out=Path(out), files=[], failed=0)

    monkeypatch.setattr(batch_module, "batch", fake_batch)
    rig = str(ROOT / "data" / "sample" / "rig.toml")
    assert main(["batch", rig, "--out", str(tmp_path / "b"), "--dashboard-address", "127.0.0.1:0"]) == 0
    assert seen["dashboard"] == "127.0.0.1:0"
    assert main(["batch", rig, "--out", str(tmp_path / "b")]) == 0
    assert seen["dashboard"] is True                       # the default: 127.0.0.1, a free port
    seen.clear()
    capsys.readouterr()
    assert main(["batch", rig, "--out", str(tmp_path / "b"), "--dashboard-address", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--dashboard-address: expected HOST:PORT" in err
    assert not seen                                        # refused before any work


def _outlets(name: str, source_ids: list[str]) -> list:
    from mhe.online import import_pylsl, marker_stream_info

    lsl = import_pylsl()
    return [lsl.StreamOutlet(marker_stream_info(name, ["SLIDER"], 100.0, source_id=s)) for s in source_ids]


@pytest.mark.parametrize("seed", [None, 91])
def test_lsl_sources_of_one_name_are_refused_unless_one_is_picked(seed):
    from mhe.online import resolve_marker_stream

    if seed is None:
        ids = ["rig-a", "rig-b"]
    else:   # seeded: 2 to 4 sources of one name, drawn ids
        rng = np.random.default_rng(seed)
        ids = [f"src-{int(v)}" for v in rng.choice(10**6, size=int(rng.integers(2, 5)), replace=False)]
    name = f"wide-test-{uuid.uuid4().hex[:8]}"
    outlets = _outlets(name, ids)
    host = socket.gethostname()
    try:
        with pytest.raises(DataError) as e:
            resolve_marker_stream(name, timeout_s=10.0)
        msg = str(e.value)
        assert f"{len(ids)} streams" in msg and "--lsl-source-id" in msg and "\n" not in msg
        for s in ids:
            assert f"(host {host!r}, source_id {s!r})" in msg
        pick = ids[-1]
        assert resolve_marker_stream(name, timeout_s=10.0, source_id=pick).source_id() == pick
        assert resolve_marker_stream(name, timeout_s=10.0, source_id=pick, host=host).hostname() == host
        with pytest.raises(DataError, match=f"{len(ids)} streams with host"):   # one host: still ambiguous
            resolve_marker_stream(name, timeout_s=10.0, host=host)
        with pytest.raises(DataError, match="with source_id 'nope'.*found only"):
            resolve_marker_stream(name, timeout_s=10.0, source_id="nope")
    finally:
        del outlets


def test_stream_cli_refuses_two_sources_and_passes_the_pick(epoch_rig, tmp_path, monkeypatch, capsys):
    from mhe.cli import main

    cal_json = epoch_rig.cal.write_json(tmp_path / "calibration.json")
    name = f"wide-test-{uuid.uuid4().hex[:8]}"
    outlets = _outlets(name, ["cam-1", "cam-2"])
    try:
        argv = ["stream", "--calibration", str(cal_json), "--lsl-in", name, "--out", str(tmp_path / "live.csv"),
                "--wait", "10"]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("pendulum-mhe: error: LSL stream")
        assert "source_id 'cam-1'" in err and "source_id 'cam-2'" in err
        assert not (tmp_path / "live.csv").exists()
    finally:
        del outlets
    seen: dict = {}

    def fake_stream(cal, lsl_in, **kw):
        seen.update(kw)
        return SimpleNamespace(summary=lambda: "0 frames", rows_written=0)

    monkeypatch.setattr(importlib.import_module("mhe.online._stream"), "stream", fake_stream)   # the module's
    assert main([*argv, "--lsl-source-id", "cam-2", "--lsl-host", "rig-pc"]) == 0
    assert (seen["source_id"], seen["host"]) == ("cam-2", "rig-pc")


# ---------------------------------------------------------------- item 9: bounded wide inputs

def test_name_list_shows_the_first_names_and_counts_the_others():
    assert name_list(["A", "B"]) == "A, B"
    assert name_list([f"M{i}" for i in range(1000)], limit=3) == "M0, M1, M2 ... and 997 more"
    assert name_list(["A"], quote=True, total=1_000_000) == "'A' ... and 999,999 more"
    long = name_list([f"marker_with_a_long_name_{i:04d}" for i in range(100)])
    assert len(long) < 200 and long.endswith("more")
    e = DataError("f.csv", "x" * 10_000, "y", "z" * 10**6)
    assert len(str(e)) < 3 * MAX_PART_CHARS and "more characters" in str(e)


def _wide_trial(seed: int, n_markers: int) -> Trial:
    rng = np.random.default_rng(seed)
    t = np.arange(5) * 0.01
    markers = {f"M{i}": rng.normal(0.0, 100.0, size=(5, 3)) for i in range(n_markers)}
    return Trial(time_s=t, markers=markers, analog_time_s=t,
                 analogs={"ENCODER": rng.normal(size=5), "FORCE": rng.normal(size=5)})


def _write_tidy(trial: Trial, path: Path) -> Path:
    """A tidy CSV of a trial whose channels are on its marker times, by numpy (pandas' ``to_csv``,
    which :func:`write_csv` uses, takes a minute on 10,000 columns), mm with 6 decimals."""
    names = ["time_s", *(f"{m}_{a}" for m in trial.markers for a in "xyz"), *trial.analogs]
    data = np.column_stack([trial.time_s, *trial.markers.values(), *trial.analogs.values()])
    np.savetxt(path, data, fmt="%.6f", delimiter=",", header=",".join(names), comments="")
    return path


def test_wide_csv_reads_the_columns_named_as_a_narrow_one(tmp_path):
    """Seeded: 3,400 markers (10,203 columns, more than MAX_COLUMNS), a drawn choice read by name."""
    from pendulum_rig.csvfiles import MAX_COLUMNS

    trial = _wide_trial(93, 3400)
    path = _write_tidy(trial, tmp_path / "wide.csv")
    rng = np.random.default_rng(94)
    names = [f"M{int(i)}" for i in rng.choice(3400, size=3, replace=False)]
    back = read_trial(path, markers=names, analogs=["FORCE"])
    assert list(back.markers) == names and list(back.analogs) == ["FORCE"]
    for n in names:   # written with 6 decimals: half a last digit
        np.testing.assert_allclose(back.marker(n), trial.marker(n), atol=5e-7)
    np.testing.assert_allclose(back.analog("FORCE"), trial.analog("FORCE"), atol=5e-7)
    with pytest.raises(DataError) as e:                # the whole file: refused, one short line
        read_trial(path)
    assert f"at most {MAX_COLUMNS:,} columns" in str(e.value) and len(str(e.value)) < 600
    with pytest.raises(DataError) as e:
        read_trial(path, markers=["NOPE"], analogs=[])
    assert str(e.value).endswith("one of the markers M0, M1, M2, M3, M4, M5, M6, M7, M8, M9 ... and 3,390 more, "
                                 "found no such marker")


def test_wide_csv_header_is_checked_before_the_rows(tmp_path):
    """Known answer: a missing marker is named even when a data row is broken (the rows are not parsed)."""
    path = _write_tidy(_wide_trial(95, 3400), tmp_path / "wide.csv")
    text = path.read_text().splitlines()
    cells = text[3].split(",")
    cells[5] = "oops"                                     # line 4, column M1_y
    text[3] = ",".join(cells)
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match=r"marker 'NOPE'"):
        read_trial(path, markers=["NOPE"], analogs=[])
    with pytest.raises(DataError, match=r"line 4"):       # the rows, once the header is right
        read_trial(path, markers=["M1"], analogs=[])


def test_estimate_reads_only_the_columns_it_needs(epoch_rig, tmp_path):
    """Seeded random rig: its log with 3,400 extra markers (a 10,000+-column CSV) estimates as the log."""
    from mhe.estimate import estimate, read_log
    from pendulum_rig import read_rig

    rig = read_rig(epoch_rig.folder / "rig.toml")
    log = epoch_rig.trial
    extra = _wide_trial(96, 3400).markers
    channel = {"ENCODER": np.interp(log.time_s, log.analog_time_s, log.analog("ENCODER"))}
    wide = Trial(time_s=log.time_s, markers={**{k: np.tile(v[:1], (len(log.time_s), 1)) for k, v in extra.items()},
                                             **log.markers}, analog_time_s=log.time_s, analogs=channel)
    path = _write_tidy(wide, tmp_path / "log.csv")
    read = read_log(path, epoch_rig.cal, rig=rig)
    assert set(read.markers) == {"SLIDER", "PEND"} and list(read.analogs) == ["ENCODER"]
    assert set(read_log(path, epoch_rig.cal).markers) == {"SLIDER", "PEND"}   # no rig: no channel named
    narrow = Trial(time_s=log.time_s, markers=dict(log.markers), analog_time_s=log.time_s, analogs=channel)
    a = estimate(path, epoch_rig.cal, rig=rig, method="geometric")
    b = estimate(_write_tidy(narrow, tmp_path / "narrow.csv"), epoch_rig.cal, rig=rig, method="geometric")
    np.testing.assert_array_equal(a.x, b.x)   # the same cells read: the same numbers


def test_estimate_command_on_a_wide_epoch_log(epoch_rig, tmp_path, capsys):
    """The command line: a 10,000+-column log stamped at 1.7e9 s; estimate.csv keeps each microsecond."""
    from mhe.cli import main

    log = _shifted(epoch_rig.trial, EPOCH_S)
    extra = {k: np.tile(v[:1], (len(log.time_s), 1)) for k, v in _wide_trial(97, 3400).markers.items()}
    path = _write_tidy(Trial(time_s=log.time_s, markers={**extra, **log.markers}), tmp_path / "log.csv")
    cal_json = epoch_rig.cal.write_json(tmp_path / "calibration.json")
    out = tmp_path / "estimate.csv"
    assert main(["estimate", str(path), "--calibration", str(cal_json), "--out", str(out), "--method", "geometric",
                 "--quiet"]) == 0
    back = pd.read_csv(out)["time_s"].to_numpy()
    # the log's times in %.6f (1 us steps: within half of one), estimate.csv's exact
    assert np.abs(back - log.time_s).max() <= MICRO_S and len(np.unique(back)) == len(back)


@pytest.mark.parametrize("seed", [None, 98])
def test_a_trc_wider_than_max_columns_is_refused_before_its_cells(tmp_path, seed):
    """Known answer (10,001 cells on line 4) and a seeded width and line."""
    from pendulum_rig.csvfiles import MAX_COLUMNS

    rng = np.random.default_rng(seed)
    width = MAX_COLUMNS + 1 if seed is None else int(rng.integers(MAX_COLUMNS + 1, 5 * MAX_COLUMNS))
    at = 4 if seed is None else int(rng.integers(1, 7))
    lines = ["PathFileType\t4\t(X/Y/Z)\tm.trc", "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits",
             "100\t100\t2\t1\tmm", "Frame#\tTime\tA", "\t\tX1\tY1\tZ1", "1\t0\t1\t2\t3", "2\t0.01\t1\t2\t3"]
    lines[at - 1] = "\t".join(["1"] * width)
    path = tmp_path / "wide.trc"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as e:
        read_trial(path)
    assert str(e.value) == (f"{path}: line {at}: expected at most {MAX_COLUMNS:,} cells in a line (a TRC file is "
                            f"read whole), found {width:,} cells")


_MEASURE = textwrap.dedent("""
    import json, resource, sys, time
    from pendulum_rig import DataError, read_trial
    path, out = sys.argv[1], {}
    t = time.perf_counter()
    try:
        read_trial(path)
    except DataError as e:
        out["whole"] = str(e)
    out["whole_s"] = time.perf_counter() - t
    t = time.perf_counter()
    trial = read_trial(path, markers=["M7", "M333333"], analogs=[])
    out["chosen_s"] = time.perf_counter() - t
    out["chosen"] = trial.marker("M333333").tolist()
    # VmHWM, this process's own peak: ru_maxrss keeps the high-water mark of the (large) pytest
    # process it was spawned from, across the exec
    with open("/proc/self/status") as f:
        hwm = [line.split()[1] for line in f if line.startswith("VmHWM:")]
    out["peak_mb"] = int(hwm[0]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))
""")

_CHILD_PEAK = textwrap.dedent("""
    import resource, subprocess, sys
    r = subprocess.run([sys.executable, "-m", "mhe.cli", "inspect", sys.argv[1]], capture_output=True, text=True)
    sys.stderr.write(r.stderr)
    print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)
""")


_CELL = "-1234.5678901234567890123"


@pytest.fixture(scope="module")
def million_columns(tmp_path_factory) -> Path:
    """A tidy CSV of 1,000,003 columns (time_s and 333,334 markers) and 2 rows: 54 MB."""
    path = tmp_path_factory.mktemp("million") / "wide.csv"
    n = 333_334
    header = "time_s," + ",".join(f"M{i}_{a}" for i in range(n) for a in "xyz")
    row = ",".join([_CELL] * (3 * n))
    path.write_text(f"{header}\n0.0,{row}\n0.01,{row}\n")
    return path


def test_million_column_csv_is_read_by_name_in_seconds(million_columns):
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", _MEASURE, str(million_columns)], capture_output=True, text=True,
                       env=env, timeout=300, check=True)
    out = json.loads(r.stdout)
    assert million_columns.stat().st_size > 50e6
    # the bounds (today 148 s and 4.9 GB); 1 s and 270 MB measured on a loaded 2-core machine
    assert out["whole_s"] < 5 and out["chosen_s"] < 5 and out["peak_mb"] < 500
    assert "1,000,003 columns" in out["whole"] and len(out["whole"]) < 600
    np.testing.assert_array_equal(out["chosen"], [[float(_CELL)] * 3] * 2)


def test_inspect_refuses_a_million_columns_in_one_short_line(million_columns):
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", _CHILD_PEAK, str(million_columns)], capture_output=True,
                       text=True, env=env, timeout=300)
    status, peak_mb = r.stdout.split()
    assert int(status) == 2 and float(peak_mb) < 500      # was 4.9 GB
    assert r.stderr.count("\n") == 1 and len(r.stderr) < 600            # was a 10.9 MB line
    assert r.stderr.startswith("pendulum-mhe: error: ") and "333,334 markers" in r.stderr
