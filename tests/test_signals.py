"""Nothing lost on any signal (issue 21): SIGTERM and SIGHUP are handled like Ctrl-C by every command.

Each command runs as a real child process (``python -m mhe.cli``, its working folder a temporary
one) and gets the signal at a known moment of its run: while reading (inside the C3D reader's child
process), while estimating (inside the MHE's loop, inside IPOPT), while writing (a CSV half
written, a file written but not yet renamed into place). The moments are made deterministic by a
``sitecustomize`` in a temporary folder on the child's ``PYTHONPATH`` (:data:`HOOK`): at the moment
it announces itself in a file and holds the run there, in the real code path, until the signal
ends it; the test waits for the file, then sends the signal. After each: the exit status (128 + the
signal's number), the one line on stderr, and the output folder listed: only complete files, no
temporary file (``.<name>.<hex>.tmp<suffix>``), the file being written not there.

By default (about 90 s on a loaded machine, the children side by side): the handlers in this
process, and estimate (every moment), inspect (reading) and identify (writing). Slow: every signal
at every moment of estimate; simulate and demo, whose files completed before the signal stay;
stream and replay over LSL on the loopback (the rows held back written, the summary printed); batch
(SIGTERM to it, SIGHUP to its process group: the cluster's processes all gone, the same command
resumes, running only what was not stored) and study.

The rig is drawn (:func:`pendulum_rig.random_rig.random_rig`, seeded) with short trials, its
calibration the truth with a fixed process-noise level (no identification: the estimators' accuracy
is not what is tested here); the frame at which the MHE is held, the moment of a batch's signal and
the rows before a stream's are drawn from seeded generators.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest

from pendulum_rig import read_trial, simulate_rig, write_c3d
from pendulum_rig.interrupt import (
    Terminated,
    describe,
    exit_status,
    interrupt_signal,
    stop_on_signals,
    terminate_as_interrupt,
)
from pendulum_rig.random_rig import random_rig

ROOT = Path(__file__).resolve().parents[1]
TERM, HUP, INT = signal.SIGTERM, signal.SIGHUP, signal.SIGINT
LINE = {INT: "pendulum-mhe: interrupted", TERM: "pendulum-mhe: terminated (SIGTERM)",
        HUP: "pendulum-mhe: terminated (SIGHUP)"}
SEED = 2
#: (locked, slider, coupled, holdout) seconds: a holdout of about 1100 frames
DURATIONS = (2.0, 1.0, 4.0, 6.0)
LOG = '\n[[trial]]\nfile = "{file}"\nkind = "log"\n'

HOOK = r'''
"""Test hook (tests/test_signals.py): hold a `pendulum-mhe` child at one moment until a signal ends it.

SIGTEST_DIR: where to announce; SIGTEST_AT: the moment, one of
  read      inside the C3D reader's child process (the command waits for it)
  mhe:K     the MHE's loop, at frame K (its progress update)
  ipopt     inside IPOPT: the MHE window's first solve, its tolerances out of reach (it iterates on)
  csv:N     the N-th CSV written to a temporary file (atomic_path), half of its rows written
  write:N   the N-th atomic write of any file, written but not yet renamed into place
The announcement is the file <dir>/at (renamed into place: whole): "<moment> <pid>".
"""
import os
import threading
import time

_DIR, _AT = os.environ.get("SIGTEST_DIR"), os.environ.get("SIGTEST_AT", "")


def _announce(what):
    tmp = os.path.join(_DIR, f".at.{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(f"{what} {os.getpid()}")
    os.replace(tmp, os.path.join(_DIR, "at"))


def _hold():
    for _ in range(12000):       # 60 s at most: a signal ends it (time.sleep returns to run its handler)
        time.sleep(0.005)
    raise SystemExit("sigtest: no signal within 60 s")


def _temporary(name):
    return name.startswith(".") and ".tmp" in name


def _read():
    from pendulum_rig import _ezc3d_child

    read = _ezc3d_child.read

    def held(path):                # run in the reader's forked child
        _announce("read")
        _hold()
        return read(path)
    _ezc3d_child.read = held


def _mhe(k):
    from pendulum_rig.progress import Progress

    update = Progress.update

    def held(self, done, total, detail=None):
        update(self, done, total, detail)
        if done == k:
            _announce(f"mhe {done}")
            _hold()
    Progress.update = held


def _ipopt():
    from mhe.window import WindowProblem
    from pendulum_rig import interrupt

    nlpsol, solve = WindowProblem._nlpsol, WindowProblem._nlpsol_solve
    out_of_reach = {"ipopt.tol": 1e-300, "ipopt.acceptable_iter": 0, "ipopt.max_iter": 10**7,
                    "ipopt.dual_inf_tol": 1e-300, "ipopt.constr_viol_tol": 1e-300, "ipopt.compl_inf_tol": 1e-300}

    def endless(self, w, P, f, g, J, opts, name):
        return nlpsol(self, w, P, f, g, J, {**opts, **out_of_reach}, name)

    def held(self, P, w0, lam):
        # announced 0.2 s into the solve (IPOPT iterates for minutes): the signal lands inside it
        threading.Timer(0.2, _announce, ("ipopt",)).start()
        while True:
            solve(self, P, w0, lam)
    WindowProblem._nlpsol, WindowProblem._nlpsol_solve = endless, held
    write = interrupt._DropInterruptWarning.write

    def noted(self, text):         # CasADi's warning: IPOPT caught the signal's exception
        if interrupt._CASADI_WARNING in text:
            open(os.path.join(_DIR, "casadi-warned"), "w").close()
        return write(self, text)
    interrupt._DropInterruptWarning.write = noted


def _csv(n):
    # the n-th write into a temporary file (every writer's bytes pass through atomic._CountingWriter):
    # half of its bytes in the file, then held
    from pendulum_rig import atomic

    write, seen = atomic._CountingWriter.write, []

    def held(self, b):
        name = os.path.basename(str(getattr(self.raw, "name", "")))
        if _temporary(name):
            seen.append(name)
            if len(seen) == n:
                data = bytes(b)
                write(self, data[:len(data) // 2])
                self.flush()
                _announce(f"csv {name}")
                _hold()
        return write(self, b)
    atomic._CountingWriter.write = held


def _write(n):
    from pendulum_rig import atomic

    fsync, seen = atomic._fsync_file, []

    def held(path):
        fsync(path)
        seen.append(path.name)
        if len(seen) == n:
            _announce(f"write {path.name}")
            _hold()
    atomic._fsync_file = held


if _DIR and _AT:
    kind, _, arg = _AT.partition(":")
    {"read": _read, "ipopt": _ipopt}.get(kind, lambda: None)()
    if kind in ("mhe", "csv", "write"):
        {"mhe": _mhe, "csv": _csv, "write": _write}[kind](int(arg))
'''


# --- the rig, the hook, a held child ---------------------------------------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A drawn rig (short trials, C3D) with two logs in its manifest, and its calibration.json."""
    from identification.noise_level import ProcessNoise
    from mhe.synthetic import truth_calibration

    d = tmp_path_factory.mktemp("signals_rig")
    rr = random_rig(SEED, durations_s=DURATIONS)
    simulate_rig(rr.params, d / "rig", options=rr.options)
    manifest = d / "rig" / "rig.toml"
    # another recording (a byte copy would be one recording listed twice: refused), its first 3 s
    write_c3d(read_trial(d / "rig" / "coupled_holdout.c3d").select(stop_s=3.0), d / "rig" / "log_b.c3d")
    manifest.write_text(manifest.read_text() + "".join(LOG.format(file=f) for f in ("coupled_holdout.c3d",
                                                                                   "log_b.c3d")))
    # the truth and a generous process-noise level (identification.process_noise takes 10 s)
    cal = dataclasses.replace(truth_calibration(rr), process_noise=ProcessNoise(q=(2e-3, 1e-5), rule="test"))
    cal_json = cal.write_json(d / "calibration.json")
    return manifest, cal_json, d / "rig" / "coupled_holdout.c3d"


@pytest.fixture(scope="module")
def hook(tmp_path_factory):
    d = tmp_path_factory.mktemp("signals_hook")
    (d / "sitecustomize.py").write_text(HOOK)
    return d


def _defaults() -> None:
    """``preexec_fn``: SIGINT, SIGTERM and SIGHUP at their defaults and unblocked in the child (a
    background job inherits SIGINT ignored, ``nohup`` SIGHUP; a thread of this process may block them)."""
    for s in (INT, TERM, HUP):
        signal.signal(s, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {INT, TERM, HUP})


class Held:
    """``pendulum-mhe ARGS`` in `cwd`, held by :data:`HOOK` at moment `at` (None: not held).

    stdout and stderr go to files (a full pipe would stop the child before its moment).
    """

    def __init__(self, args, cwd: Path, hook: Path, at: str | None, **popen):
        self.cwd = cwd
        self.marks = cwd.parent / f"marks-{uuid.uuid4().hex[:8]}"
        self.marks.mkdir()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), str(ROOT)]), "MPLBACKEND": "Agg",
               "PYTHONUNBUFFERED": "1", "SIGTEST_DIR": str(self.marks), "SIGTEST_AT": at or ""}
        self.out, self.err = open(self.marks / "stdout", "w"), open(self.marks / "stderr", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "mhe.cli", *map(str, args)], cwd=cwd, env=env,
                                     stdout=self.out, stderr=self.err, preexec_fn=_defaults, **popen)

    def wait_at(self, timeout_s: float = 180.0) -> str:
        """Wait for the announcement; returns it (``"<moment> <pid>"``)."""
        at = self.marks / "at"
        deadline = time.monotonic() + timeout_s
        while not at.exists():
            assert self.proc.poll() is None, f"ended before its moment: {self.proc.returncode}, {self.stderr()}"
            assert time.monotonic() < deadline, "no moment within the timeout"
            time.sleep(0.02)
        return at.read_text()

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def finish(self, timeout_s: float = 120.0) -> int:
        rc = self.proc.wait(timeout=timeout_s)
        self.out.close()
        self.err.close()
        return rc

    def stderr(self) -> str:
        return (self.marks / "stderr").read_text()

    def stdout(self) -> str:
        return (self.marks / "stdout").read_text()

    def noted(self, name: str) -> bool:
        return (self.marks / name).exists()


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _temporary(folder: Path) -> list[str]:
    return [n for n in _files(folder) if Path(n).name.startswith(".") and ".tmp" in Path(n).name]


def _signalled(runs: list[tuple[Held, int]]) -> list[tuple[int, str]]:
    """Signal each run once it is at its moment (they run side by side); their statuses and stderr."""
    pending = list(runs)
    t0 = time.monotonic()
    while pending:
        for run, signum in list(pending):
            if (run.marks / "at").exists():
                print(f"{run.proc.args[3:5]} at {(run.marks / 'at').read_text()} after {time.monotonic() - t0:.1f} s")
                run.signal(signum)
                pending.remove((run, signum))
            else:
                assert run.proc.poll() is None, f"ended before its moment: {run.proc.returncode}, {run.stderr()}"
        time.sleep(0.02)
    return [(run.finish(), run.stderr()) for run, _ in runs]


# --- the handlers themselves, in this process -----------------------------------------------------
@pytest.fixture
def dispositions():
    """SIGINT at Python's handler, SIGTERM and SIGHUP at their defaults, all unblocked; put back after."""
    saved = {s: signal.getsignal(s) for s in (INT, TERM, HUP)}
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {INT, TERM, HUP})
    signal.signal(INT, signal.default_int_handler)
    signal.signal(TERM, signal.SIG_DFL)
    signal.signal(HUP, signal.SIG_DFL)
    yield
    for s, old in saved.items():
        signal.signal(s, old if old is not None else signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _deliver(signum: int, wait_s: float = 5.0) -> None:
    """Send `signum` to this process and give its handler the time to run (it runs between bytecodes)."""
    os.kill(os.getpid(), signum)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        time.sleep(0.001)


def test_sigterm_and_sighup_raise_terminated_where_ctrl_c_raises(dispositions):
    order = np.random.default_rng(SEED).permutation([TERM, HUP, TERM, HUP])   # a seeded sequence of signals
    for s in order:
        s = signal.Signals(int(s))
        with pytest.raises(Terminated) as caught:
            with terminate_as_interrupt():
                assert callable(signal.getsignal(s))
                _deliver(s)
        exc = caught.value
        assert isinstance(exc, KeyboardInterrupt) and exc.signum == s and interrupt_signal(exc) == s
        assert str(exc) == describe(s) == LINE[s].removeprefix("pendulum-mhe: ")
        assert exit_status(s) == 128 + s and signal.getsignal(s) == signal.SIG_DFL   # put back
        again = pickle.loads(pickle.dumps(exc))              # as a forked reader hands it back
        assert type(again) is Terminated and again.signum == s
    assert (describe(INT), interrupt_signal(KeyboardInterrupt()), exit_status(INT)) == ("interrupted", INT, 130)
    assert (exit_status(TERM), exit_status(HUP)) == (143, 129)


def test_an_ignored_sighup_stays_ignored_and_a_signal_during_the_clean_up_does_not_cut_it(dispositions):
    signal.signal(HUP, signal.SIG_IGN)                       # nohup
    with terminate_as_interrupt():
        assert signal.getsignal(HUP) == signal.SIG_IGN
        _deliver(HUP, 0.05)                                  # nothing happens
    assert signal.getsignal(HUP) == signal.SIG_IGN
    signal.signal(HUP, signal.SIG_DFL)
    cleaned = []
    with pytest.raises(Terminated) as caught:
        with terminate_as_interrupt():
            try:
                _deliver(TERM)
            except KeyboardInterrupt:                        # the clean-up, e.g. atomic_path's unlink
                _deliver(HUP, 0.05)                          # a second signal: not raised in here
                cleaned.append(True)
                raise
    assert cleaned == [True] and caught.value.signum == TERM


def test_stream_handler_sets_its_event_first_then_a_second_signal_raises(dispositions):
    for first, second in ((HUP, TERM), (TERM, HUP), (INT, TERM)):
        stop = threading.Event()
        with pytest.raises(Terminated) as caught:
            with terminate_as_interrupt():
                with stop_on_signals(stop) as came:
                    _deliver(first, 0.05)
                    assert stop.is_set() and came == [first]
                    _deliver(second)                          # the handler before it: raises
        assert caught.value.signum == second


# --- estimate: every moment, every signal -------------------------------------------------------
#: (moment, signal): each signal at each moment of a run, a few by default, the rest slow
ALL_CASES = [(at, s) for at in ("read", "mhe", "ipopt", "csv", "write") for s in (TERM, HUP, INT)]
ESTIMATE_CASES = [("read", TERM), ("mhe", HUP), ("ipopt", TERM), ("ipopt", INT), ("csv", HUP), ("write", TERM)]
SLOW_CASES = [c for c in ALL_CASES if c not in ESTIMATE_CASES]


def _estimate_runs(cases, rig, hook, tmp_path):
    _, cal_json, holdout = rig
    n = read_trial(holdout).n_frames
    frames = np.random.default_rng(SEED).integers(20, n - 20, size=len(cases))   # where the MHE is held
    runs = []
    for (at, signum), k in zip(cases, frames, strict=True):
        work = tmp_path / f"{at}-{signal.Signals(signum).name}"
        (work / "out").mkdir(parents=True)
        args = ["estimate", holdout, "--calibration", cal_json, "--out", "out/estimate.csv"]
        moment = {"mhe": f"mhe:{k}", "csv": "csv:1", "write": "write:1"}.get(at, at)
        runs.append((Held(args + (["--solver", "ipopt"] if at == "ipopt" else []), work, hook, moment), signum))
    return runs


def _check_estimates(cases, runs, results):
    for (at, signum), (run, _), (rc, err) in zip(cases, runs, results, strict=True):
        case = f"{at}, {signal.Signals(signum).name}"
        assert rc == 128 + signum, (case, rc, err)
        assert err.splitlines() == [LINE[signum]], (case, err)          # no traceback, no CasADi warning
        assert _files(run.cwd / "out") == [], (case, _files(run.cwd))   # no estimate, no temporary file
        moment = (run.marks / "at").read_text().split()
        if at == "read":       # the reader's child is killed with the command, not left running
            assert not psutil.pid_exists(int(moment[1])), case
        if at == "ipopt":      # the signal landed inside IPOPT, which caught it: given back all the same
            assert run.noted("casadi-warned"), case
        if at in ("csv", "write"):   # it was being written (half of it), or written and not yet renamed
            assert re.fullmatch(r"\.estimate\.csv\.[0-9a-f]{12}\.tmp\.csv", moment[1]), moment


def _other_runs(rig, hook, tmp_path):
    """inspect held in its reader, identify held as it writes its calibration."""
    manifest, _, holdout = rig
    runs = []
    for name, args, at, signum in (("inspect", ["inspect", holdout], "read", HUP),
                                   ("identify", ["identify", manifest, "--method", "classical",
                                                 "--out", "out/calibration.json"], "write:1", TERM)):
        work = tmp_path / name
        (work / "out").mkdir(parents=True)
        runs.append((Held(args, work, hook, at), signum))
    return runs


def test_estimate_inspect_identify_on_sigterm_and_sighup_leave_nothing(rig, hook, tmp_path):
    # the estimate cases and two other commands side by side (one wait for all of them)
    runs = _estimate_runs(ESTIMATE_CASES, rig, hook, tmp_path)
    others = _other_runs(rig, hook, tmp_path)
    results = _signalled(runs + others)
    _check_estimates(ESTIMATE_CASES, runs, results[:len(runs)])
    for (run, signum), (rc, err) in zip(others, results[len(runs):], strict=True):
        assert (rc, err.splitlines()) == (128 + signum, [LINE[signum]]), (run.proc.args, rc, err)
        assert _files(run.cwd) == [], _files(run.cwd)                 # nothing, no temporary file
    # identify was held with its calibration written to the temporary file, not yet renamed
    assert re.fullmatch(r"write \.calibration\.json\.[0-9a-f]{12}\.tmp\.json \d+",
                        (others[1][0].marks / "at").read_text())


@pytest.mark.slow
def test_estimate_every_signal_at_every_moment_leaves_nothing(rig, hook, tmp_path):
    runs = _estimate_runs(SLOW_CASES, rig, hook, tmp_path)
    _check_estimates(SLOW_CASES, runs, _signalled(runs))


# --- commands that write several files: those completed stay ------------------------------------
@pytest.mark.slow
def test_simulate_and_demo_keep_the_files_completed_before_the_signal(rig, hook, tmp_path):
    manifest, _, holdout = rig
    (tmp_path / "sim").mkdir()
    (tmp_path / "demo").mkdir()
    sim = Held(["simulate", "--out", "out", "--formats", "c3d", "--seed", SEED, "--quiet"], tmp_path / "sim",
               hook, "write:2")
    # demo: the 6th file is the second method's estimate (3 fit plots, calibration.json, mhe.csv before it)
    demo = Held(["demo", "--rig", manifest, "--trial", holdout, "--out", "out", "--quiet"], tmp_path / "demo",
                hook, "write:6")
    (rc_sim, err_sim), (rc_demo, err_demo) = _signalled([(sim, TERM), (demo, HUP)])
    assert (rc_sim, err_sim.splitlines()) == (143, [LINE[TERM]]), err_sim
    kept = _files(sim.cwd / "out")
    assert len(kept) == 1 and kept[0].endswith(".c3d"), kept           # the first trial, whole
    assert read_trial(sim.cwd / "out" / kept[0]).n_frames > 100
    assert (rc_demo, err_demo.splitlines()[-1]) == (129, LINE[HUP]), err_demo
    assert "Traceback" not in err_demo
    held = (demo.marks / "at").read_text().split()[1]
    assert re.fullmatch(r"\.mhe-rti\.csv\.[0-9a-f]{12}\.tmp\.csv", held), held
    out = demo.cwd / "out"
    assert _files(out) == ["calibration.json", "estimates/mhe.csv", "identify/fit_coupled_decay.png",
                           "identify/fit_locked_decay.png", "identify/fit_slider_decay.png"], _files(out)
    assert len(pd.read_csv(out / "estimates" / "mhe.csv")) == read_trial(holdout).n_frames
    assert json.loads((out / "calibration.json").read_text())


# --- stream and replay over LSL on the loopback ---------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("to_stream, to_replay", [(TERM, HUP), (HUP, TERM)])
def test_stream_and_replay_end_on_sigterm_and_sighup_with_the_rows_held_back_written(rig, hook, tmp_path, to_stream,
                                                                                   to_replay):
    pytest.importorskip("pylsl")
    _, cal_json, holdout = rig
    name = f"pmhe-signals-{uuid.uuid4().hex[:10]}"
    rows_at = int(np.random.default_rng(SEED + to_stream).integers(150, 400))   # how many rows before the signal
    play = Held(["replay", holdout, "--lsl-out", name, "--loop", "--wait", "60", "--quiet"], tmp_path, hook, None)
    live = tmp_path / "live.csv"
    st = Held(["stream", "--calibration", cal_json, "--lsl-in", name, "--out", live, "--wait", "60",
               "--late", "off"], tmp_path, hook, None)
    try:
        deadline = time.monotonic() + 180
        while not (live.exists() and live.read_text().count("\n") > rows_at):
            assert st.proc.poll() is None and play.proc.poll() is None, (st.stderr(), play.stderr())
            assert time.monotonic() < deadline, "no rows within 180 s"
            time.sleep(0.05)
        st.signal(to_stream)
        rc = st.finish()
        play.signal(to_replay)
        rc_play = play.finish()
    finally:
        for run in (st, play):
            if run.proc.poll() is None:
                run.proc.kill()
    line = f"{LINE[to_stream]}: the stream ended at the last frame (the CSV is complete up to it)"
    assert (rc, st.stderr().splitlines()) == (128 + to_stream, [line]), st.stderr()
    frames = int(re.search(r"stream: (\d+) frames", st.stdout()).group(1))
    table = pd.read_csv(live)                                    # every line whole
    assert len(table) == frames > rows_at and f"wrote {frames} rows to" in st.stdout()
    assert table["time_s"].is_monotonic_increasing
    assert rc_play == 128 + to_replay, play.stderr()
    assert re.fullmatch(rf"{re.escape(LINE[to_replay])}: LSL stream '{name}' closed after \d+ frames\n", play.stderr())
    assert _temporary(tmp_path) == []


# --- batch: the cluster shut down, the same command resumes ---------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("signum, group", [(TERM, False), (HUP, True)])
def test_batch_on_a_signal_shuts_its_cluster_down_and_resumes(rig, hook, tmp_path, signum, group):
    """SIGTERM to the command alone (``kill``, ``timeout``), SIGHUP to its process group (the terminal
    closed: the cluster's worker processes get it too)."""
    pytest.importorskip("distributed")
    from mhe.batch import BatchOptions, batch

    manifest, _, holdout = rig
    methods = ("mhe", "ekf", "geometric")
    out = tmp_path / "out"
    run = Held(["batch", manifest, "--out", out, "--workers", "2", "--identify-method", "classical",
                "--methods", ",".join(methods), "--quiet", "--no-report"], tmp_path, hook, None,
               start_new_session=group)
    tasks = out / ".tasks"
    deadline = time.monotonic() + 300
    # the signal once the identification and a first estimate are stored, the other estimates running
    while not (list(tasks.glob("identify-*.json")) and list(tasks.glob("estimate-*.json"))):
        assert run.proc.poll() is None, run.stderr()
        assert time.monotonic() < deadline, "no identification and estimate within 300 s"
        time.sleep(0.02)
    time.sleep(float(np.random.default_rng(SEED + signum).uniform(0.0, 0.3)))
    family = psutil.Process(run.proc.pid).children(recursive=True)
    assert len(family) >= 2, family                                # the cluster's processes
    if group:
        os.killpg(run.proc.pid, signum)
    else:
        run.signal(signum)
    rc = run.finish(timeout_s=180)
    _, alive = psutil.wait_procs(family, timeout=30)
    assert alive == [], alive                                      # no orphan worker
    err = run.stderr().splitlines()
    assert rc == 128 + signum, run.stderr()
    assert err == [f"{LINE[signum]}; the tasks that finished are stored in {tasks}: the same command resumes"], err
    assert _temporary(out) == []
    done = len(list(tasks.glob("estimate-*.json")))
    frames = {name: read_trial(holdout.parent / name).n_frames for name in ("coupled_holdout.c3d", "log_b.c3d")}
    for p in tasks.glob("estimate-*.json"):                        # every stored task's output whole
        written = out / json.loads(p.read_text())["outputs"][0]
        assert len(pd.read_csv(written)) == frames[written.name.split(".")[0] + ".c3d"]
    total = 2 * len(methods)                                       # two logs
    print(f"{signal.Signals(signum).name}: {done} of {total} estimates stored")
    assert 1 <= done < total
    res = batch([manifest], out, options=BatchOptions(methods=methods, identify_method="classical", report=False),
                workers=1)
    assert (res.computed, res.cached, res.failed) == (total - done, 1 + done, 0)


@pytest.mark.slow
def test_study_on_sigterm_while_writing_a_simulated_rig_leaves_no_record_and_no_temporary_file(hook, tmp_path):
    pytest.importorskip("distributed")
    n = int(np.random.default_rng(SEED).integers(1, 4))            # held at the n-th file it writes
    out = tmp_path / "out"
    run = Held(["study", "--vary", "noise_mm=0.2,0.4", "--seeds", "1", "--out", out, "--workers", "1",
                "--identify-method", "classical", "--no-report", "--quiet"], tmp_path, hook, f"write:{n}")
    (rc, err), = _signalled([(run, TERM)])
    assert (rc, err.splitlines()) == (143, [f"{LINE[TERM]}; the tasks that finished are stored in {out / '.tasks'}: "
                                            "the same command resumes"]), err
    assert _temporary(out) == [] and not list(out.glob(".tasks/*.json"))   # the rig's simulation not stored
    held = re.fullmatch(r"\.(.+)\.[0-9a-f]{12}\.tmp\.\w+", (run.marks / "at").read_text().split()[1])
    assert held and not any(Path(f).name == held.group(1) for f in _files(out))   # the one being written
    assert len([f for f in _files(out) if f.startswith("rigs/")]) == n - 1   # the files written before it
