"""``replay`` -> ``stream`` over real LSL on the loopback (no mocks), on a randomised rig.

Known answers: the streamed CSV is the offline ``estimate`` of the same file row for row (with
``--late off``: every frame converged, as offline), the LSL output carries the same numbers, and
frames sent out of order, twice or after a stall are counted and bridged as the online estimator
does offline. A solver slowed on purpose must not build a queue.
"""

import csv as _csv
import errno
import io
import os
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
import pytest

from identification import read_calibration
from mhe import OnlineEstimator, estimate
from mhe.estimate import csv_frame
from mhe.online import import_pylsl, marker_stream_info, replay
from mhe.online import NEVER_LATE, LatePolicy, stream
from pendulum_rig import read_trial

from test_online import _with_gaps
from conftest import drawn_rig, sigint_default

#: Real-time tests (latencies, a 4x replay that must keep up): run by themselves, after the parallel run
#: of the rest (the README's test command), on a machine no other test is using.
pytestmark = pytest.mark.serial


def _name(tag):
    return f"pmhe-test-{tag}-{uuid.uuid4().hex[:10]}"


def _done(p, timeout=60):
    """A command's exit status, stdout and stderr (its pipes closed)."""
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def _cli(*args, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-m", "mhe.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A drawn rig (seed 43: geometry, yaw, friction, rate, noise from wide ranges; the non-smooth
    simulator), its true calibration with process noise, and a 4 s log with dropouts as a C3D."""
    from pendulum_rig import write_c3d

    folder = tmp_path_factory.mktemp("stream43")
    rr, cal, trial = drawn_rig(43, folder, (2.0, 1.0, 4.0, 4.0))
    trial = _with_gaps(trial, 43)
    path = folder / "log.c3d"
    write_c3d(trial, path)
    trial = read_trial(path)
    cal_json = cal.write_json(folder / "calibration.json")
    # the calibration as the command reads it (calibration.json keeps 12 digits)
    return rr, read_calibration(cal_json), cal_json, trial, path


def _pull_all(inlet, n_max, idle_s=3.0):
    """Every sample of an inlet until it is quiet for ``idle_s``."""
    rows, stamps = [], []
    last = time.monotonic()
    while time.monotonic() - last < idle_s and len(rows) < n_max:
        s, ts = inlet.pull_sample(timeout=0.1)
        if s is not None:
            rows.append(s)
            stamps.append(ts)
            last = time.monotonic()
    return np.array(rows), np.array(stamps)


def test_replay_to_stream_is_the_offline_estimate_row_for_row(rig, tmp_path):
    rr, cal, cal_json, trial, path = rig
    lsl = import_pylsl()
    src, dst = _name("in"), _name("out")
    csv = tmp_path / "live.csv"
    rp = _cli("replay", path, "--lsl-out", src, "--speed", "2", "--wait", "60")
    st = _cli("stream", "--calibration", cal_json, "--lsl-in", src, "--lsl-out", dst, "--out", csv,
              "--idle-timeout", "2", "--wait", "60", "--wait-consumer", "60", "--late", "off")
    # the test listens on the output stream before any frame is sent (--wait-consumer)
    found = lsl.resolve_byprop("name", dst, 1, 60.0)
    assert found, _done(st)[2] if st.poll() is not None else "no output stream"
    out_inlet = lsl.StreamInlet(found[0], max_buflen=60)
    out_inlet.open_stream(timeout=10.0)
    got, stamps = _pull_all(out_inlet, trial.n_frames + 10)
    rc, _, err = _done(rp)
    assert rc == 0, err
    rc, summary, err = _done(st)
    assert rc == 0, err
    assert f"stream: {trial.n_frames} frames" in summary and "could not keep up with 0 frames" in summary
    assert "p99" in summary
    # the CSV: the offline estimate of the same file, same frames, same gaps, same flags; theta to
    # 1e-9 rad (both are the same MHE on the same numbers: the CSV's 10 digits are the only loss)
    offline = estimate(trial, cal, check=False)
    ref, live = csv_frame(offline), pd.read_csv(csv)
    assert len(live) == len(ref) == trial.n_frames
    np.testing.assert_array_equal(live["time_s"].to_numpy(), pd.read_csv(_written(ref, tmp_path))["time_s"])
    _assert_rows_equal(live, ref)
    assert np.isnan(live["theta_rad"][:7]).all()          # the log's leading gap: no estimate there
    # the LSL output: one sample per frame, the estimate's five channels exactly (double64)
    assert got.shape == (trial.n_frames, 5)
    x = np.column_stack([offline.x, offline.std("theta_rad")])
    assert np.array_equal(np.isnan(got), np.isnan(x))
    assert np.nanmax(np.abs(got - x)) <= 1e-12
    assert np.all(np.diff(stamps) > 0)                    # stamped with the frames' own LSL times


def _written(frame, tmp_path):
    """The offline table as estimate.csv writes it (time_s exact, the rest to 10 digits)."""
    from mhe.estimate import _csv_text

    p = tmp_path / "offline.csv"
    p.write_text(_csv_text(frame, header=True), encoding="utf-8")
    return p


def test_a_missing_stream_is_one_line_and_exit_2(rig, tmp_path):
    _, _, cal_json, _, _ = rig
    name = _name("missing")
    p = _cli("stream", "--calibration", cal_json, "--lsl-in", name, "--out", tmp_path / "x.csv", "--wait", "0.5")
    rc, _, err = _done(p)
    assert rc == 2
    err = err.strip().splitlines()
    assert len(err) == 1 and name in err[0] and "none within 0.5 s" in err[0], err
    assert not (tmp_path / "x.csv").exists()


def _serve(name, trial, frames, stop_after=None):
    """Publish ``frames`` (a list of (trial frame index, frame time)) on a marker stream at 100 Hz."""
    lsl = import_pylsl()
    outlet = lsl.StreamOutlet(marker_stream_info(name, ["SLIDER"], trial.rate_hz))
    assert outlet.wait_for_consumers(30.0)
    Y = trial.marker("SLIDER")
    t0 = lsl.local_clock()
    for j, (k, t) in enumerate(frames):
        due = t0 + j / trial.rate_hz
        while lsl.local_clock() < due:
            time.sleep(0.0005)
        outlet.push_sample([*Y[k], t], due)
    time.sleep(1.0)


def test_out_of_order_duplicate_and_stalled_frames_over_lsl(rig):
    rr, cal, _, trial, _ = rig
    t = trial.time_s
    n = trial.n_frames
    order = list(range(n))
    stall = [k for k in order if 1.0 < t[k] - t[0] <= 1.6]            # 0.6 s of frames never sent
    frames = [(k, t[k]) for k in order if k not in stall]
    frames.insert(100, (80, t[80]))                                   # an old frame, out of order
    frames.insert(200, frames[199])                                    # the same frame twice
    name = _name("rejects")
    th = threading.Thread(target=_serve, args=(name, trial, frames))
    th.start()
    lines = []
    res = stream(cal, name, idle_s=1.5, wait_s=30.0, late=NEVER_LATE, say=lines.append)
    th.join()
    assert len([ln for ln in lines if "not after the last one" in ln]) == 1     # one line, then counted
    assert res.frames == len(frames)
    assert res.rejected == {"out_of_order": 1, "duplicate": 1}
    assert res.estimated == n - len(stall)
    assert res.bridged == len(stall)                                 # the stall bridged at the frame rate
    # the same as the online estimator offline on the frames that were sent
    keep = np.setdiff1d(np.arange(n), stall)
    offline = OnlineEstimator(cal, rate_hz=trial.rate_hz).run(t[keep], trial.marker("SLIDER")[keep])
    assert offline.info["bridged_frames"] == len(stall)


class _SlowOnline(OnlineEstimator):
    """The online MHE with its converged solve slowed by 25 ms (2.5 frame intervals at 100 Hz)."""

    def push(self, time_s, slider_mm, *, mode="converged"):
        if mode == "converged":
            time.sleep(0.025)
        return super().push(time_s, slider_mm, mode=mode)


def test_a_slow_solver_never_builds_a_queue(rig):
    rr, cal, _, trial, _ = rig
    name = _name("slow")
    th = threading.Thread(target=lambda: replay(trial, name, speed=1.0, wait_s=30.0))
    th.start()
    slow = _SlowOnline(cal, rate_hz=trial.rate_hz, source=name)
    res = stream(cal, name, idle_s=1.5, wait_s=30.0, estimator=slow, late=LatePolicy())
    th.join()
    assert res.frames == res.estimated == trial.n_frames
    # without the policy every frame would add 25 ms - 1/rate of queue: the last frame would be
    # n * that late (seconds). With it the late frames take one step (not slowed) and the queue
    # drains: no frame waits more than a slow solve plus a few frames (0.2 s is 8 slow solves)
    queue_s = trial.n_frames * (0.025 - 1.0 / trial.rate_hz)
    assert queue_s > 1.0
    assert res.age_ms["max"] < 200.0, res.summary()
    assert res.late["rti"] > 0.2 * trial.n_frames and res.behind < trial.n_frames
    assert "could not keep up with" in res.summary()


def test_ctrl_c_ends_the_stream_with_the_csv_complete_to_the_last_frame(rig, tmp_path):
    rr, cal, cal_json, trial, _ = rig
    name, stop = _name("ctrlc"), threading.Event()
    csv = tmp_path / "live.csv"
    th = threading.Thread(target=lambda: replay(trial, name, speed=1.0, loop=True, wait_s=60.0, stop=stop))
    th.start()
    try:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "MPLBACKEND": "Agg"}
        p = subprocess.Popen([sys.executable, "-m", "mhe.cli", "stream", "--calibration", str(cal_json),
                              "--lsl-in", name, "--out", str(csv), "--wait", "60", "--late", "off"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                             preexec_fn=sigint_default)
        # the CSV trails the stream by about a second: wait for its first rows, then interrupt
        for _ in range(600):
            if csv.exists() and csv.stat().st_size > 20000:
                break
            time.sleep(0.1)
        p.send_signal(signal.SIGINT)
        rc, out, err = _done(p)
    finally:
        stop.set()
        th.join()
    assert rc == 130 and "interrupted" in err, err
    frames = int(re.search(r"stream: (\d+) frames", out).group(1))
    live = pd.read_csv(csv)                                  # every line whole
    assert len(live) == frames > 100 and f"wrote {frames} rows" in out
    # its first frames are the offline estimate's (the same MHE on the same frames, converged)
    ref = csv_frame(estimate(trial, cal, check=False))
    n = min(len(live), trial.n_frames) - 30                   # the offline last rows' flags see the log's end
    a, b = live["theta_rad"].to_numpy()[:n], ref["theta_rad"].to_numpy()[:n]
    assert np.array_equal(np.isnan(a), np.isnan(b)) and np.nanmax(np.abs(a - b)) < 1e-9


def test_a_stream_that_disappears_is_waited_for_and_named(rig):
    rr, cal, _, trial, _ = rig
    lsl = import_pylsl()
    name = _name("gone")
    Y, t = trial.marker("SLIDER"), trial.time_s
    half = trial.n_frames // 2

    def serve():
        # the first half of the log, then the outlet closes for 3 s (the source's machine gone), then a
        # new outlet of the same source (same name and source_id) sends the second half
        for part in (range(half), range(half, trial.n_frames)):
            outlet = lsl.StreamOutlet(marker_stream_info(name, ["SLIDER"], trial.rate_hz))
            assert outlet.wait_for_consumers(30.0)
            for k in part:
                outlet.push_sample([*Y[k], t[k]])
                time.sleep(1.0 / trial.rate_hz)
            time.sleep(0.5)
            del outlet
            time.sleep(3.0)

    lines = []
    th = threading.Thread(target=serve)
    th.start()
    res = stream(cal, name, idle_s=6.0, wait_s=30.0, late=NEVER_LATE, say=lines.append)
    th.join()
    gone = [ln for ln in lines if "sent nothing" in ln]
    back = [ln for ln in lines if "is back" in ln]
    assert len(gone) >= 1 and name in gone[0] and f"after {half} frames" in gone[0], lines
    assert len(back) == 1 and name in back[0], lines
    assert res.frames == res.estimated == trial.n_frames and res.lost >= 1
    assert "went silent" in res.summary()


def test_a_log_from_another_rig_stops_with_one_line_and_the_rows_so_far(rig, sample_calibration_json, tmp_path):
    # the sample rig's calibration on this drawn rig's frames: another geometry and other dynamics, so
    # the innovation monitor stops the stream (no pre-flight check on a stream); exit 2, one line
    # naming the stream, and the CSV holds whole rows up to the stop
    rr, cal, _, trial, path = rig
    src = _name("wrongcal")
    csv = tmp_path / "live.csv"
    rp = _cli("replay", path, "--lsl-out", src, "--speed", "2", "--wait", "60", "--markers", "SLIDER")
    st = _cli("stream", "--calibration", sample_calibration_json, "--lsl-in", src, "--marker", "SLIDER",
              "--out", csv, "--wait", "60", "--late", "off")
    rc, out, err = _done(st, timeout=120)
    _done(rp, timeout=120)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and src in lines[0] and "mismatch" in lines[0].lower(), err
    live = pd.read_csv(csv)
    assert 0 < len(live) < trial.n_frames


# --------------------------------------------------------------------------- the estimating thread never waits

#: The machine is busy when more than this many cores' worth of CPU time was taken over the last
#: half second (/proc/stat; elsewhere the 1-minute load average): the 4x test below measures that the
#: stream keeps up, which a machine whose cores are taken by other work cannot show. Sampled now, not
#: the load average's last minute, which still counts a test run that has just ended.
BUSY_CORES = 1.0


def _busy_cores(interval_s: float = 0.5) -> float:
    """Cores' worth of CPU time in use over `interval_s` (Linux), else the 1-minute load average."""
    def sample():
        with open("/proc/stat") as f:
            v = [float(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + (v[4] if len(v) > 4 else 0.0)   # total, idle + iowait

    try:
        t0, i0 = sample()
        time.sleep(interval_s)
        t1, i1 = sample()
    except OSError:
        return os.getloadavg()[0]
    return (1.0 - (i1 - i0) / max(t1 - t0, 1e-9)) * (os.cpu_count() or 1)


def _skip_when_busy():
    """Skip a test of keeping up (no frame late) on a busy machine, naming how busy it is."""
    busy, cores = _busy_cores(), os.cpu_count() or 1
    if busy > BUSY_CORES:
        pytest.skip(f"machine busy: {busy:.2f} of {cores} cores in use over the last 0.5 s (over "
                    f"{BUSY_CORES:g}): no frame late cannot be shown")


def test_a_4x_replay_of_the_sample_log_is_never_late_and_is_the_offline_estimate(sample_calibration, tmp_path):
    # 10 s of the sample's held-out log (100 Hz) replayed at 4x (400 frames/s) by `pendulum-mhe replay`
    # in its own process, into stream() with its CSV and the default late policy: the compiled frame
    # costs 0.2-0.3 ms of the 2.5 ms between frames, so with the CSV written off the estimating thread
    # no frame finds another waiting: none late, and the CSV is the offline estimate row for row.
    # A test of keeping up: skipped on a busy machine (_skip_when_busy, before anything runs).
    from pendulum_rig import Trial, write_c3d

    _skip_when_busy()
    cal = sample_calibration
    full = read_trial(Path(__file__).resolve().parents[1] / "data" / "sample" / "coupled_holdout.c3d")
    n = 1000                                                # 10 s at 100 Hz
    cut = Trial(time_s=full.time_s[:n].copy(), markers={m: np.asarray(full.marker(m))[:n].copy()
                                                        for m in full.markers},
                rate_hz=full.rate_hz, source=full.source, name=full.name)
    path = tmp_path / "log10s.c3d"
    write_c3d(cut, path)
    trial = read_trial(path)                                # the numbers the replay sends
    offline = estimate(trial, cal, check=False)             # also builds the MHE before the stream
    src, csv = _name("fast"), tmp_path / "live.csv"
    rp = _cli("replay", path, "--lsl-out", src, "--speed", "4", "--wait", "60")
    try:
        res = stream(cal, src, out=csv, idle_s=2.0, wait_s=60.0)
    finally:
        rc, _, err = _done(rp)
    assert rc == 0, err
    assert res.frames == res.estimated == trial.n_frames, res.summary()
    assert res.late == {"rti": 0, "predicted": 0}, res.summary()
    live, ref = pd.read_csv(csv), csv_frame(offline)
    assert len(live) == len(ref) == trial.n_frames
    _assert_rows_equal(live, ref)


def _assert_rows_equal(live, ref):
    """The stream's CSV is the offline table: the same flags and status text, the numbers to 1e-9
    relative (the same MHE on the same numbers: the CSV's 10 significant digits are the only loss)."""
    assert list(live.columns) == list(ref.columns)
    for c in ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s", "theta_std_rad", "nis"):
        a, b = live[c].to_numpy(), ref[c].to_numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)), c
        assert np.nanmax(np.abs(a - b) / np.maximum(1.0, np.abs(b))) < 1e-9, c
    for c in ("status", "outlier", "mismatch"):
        assert (live[c].astype(str).to_numpy() == ref[c].astype(str).to_numpy()).all(), c


class _Refusing(io.FileIO):
    """A raw file that takes ``left`` bytes (the last write short, as the kernel does), then ENOSPC."""

    def __init__(self, path, left):
        super().__init__(path, "w")
        self.left = left

    def write(self, b):
        if self.left <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = memoryview(b).cast("B")[:self.left]
        self.left -= len(view)
        return super().write(view)


def test_a_write_refused_on_the_writer_thread_ends_the_stream_with_whole_lines(rig, tmp_path, monkeypatch):
    import mhe.online._writer as writer_module
    from pendulum_rig.errors import OutputError

    rr, cal, _, trial, _ = rig
    csv, name, stop = tmp_path / "live.csv", _name("enospc"), threading.Event()
    # the file takes 8,000 bytes (a few batches of rows at 4x), then the disk is full
    monkeypatch.setattr(writer_module, "open", lambda p, mode: io.BufferedWriter(_Refusing(p, 8000)),
                        raising=False)
    th = threading.Thread(target=lambda: replay(trial, name, speed=4.0, loop=True, wait_s=60.0, stop=stop))
    th.start()
    try:
        # a looping replay, no duration or idle end: only the refused write can end this stream
        with pytest.raises(OutputError) as info:
            stream(cal, name, out=csv, wait_s=30.0)
    finally:
        stop.set()
        th.join()
    assert str(csv) in str(info.value) and "ENOSPC" in str(info.value)
    assert not [t for t in threading.enumerate() if t.name.startswith("pendulum-mhe csv")]   # joined
    # cut back to its last whole batch: the header once, every row whole
    text = csv.read_text()
    assert 0 < len(text.encode()) < 8000 and text.endswith("\n")
    lines = list(_csv.reader(io.StringIO(text)))
    assert lines[0][:2] == ["time_s", "theta_rad"] and all(len(row) == len(lines[0]) for row in lines)
    assert all(row[0] != "time_s" for row in lines[1:])
    times = np.array([float(row[0]) for row in lines[1:]])
    assert len(times) > 0 and np.all(np.diff(times) > 0)


def test_the_writer_thread_s_text_is_estimate_csv_s_byte_for_byte(rig):
    # the known answer: the rows' table through pandas, as estimate.csv is written (_csv_text of
    # csv_frame); the rows from the online MHE on the log with dropouts, late modes drawn (seed 22:
    # rti steps and predictions, whose status text has a comma, so its quoting), a pause bridged
    from mhe.online._writer import RowText
    from mhe.estimate import _csv_text

    rr, cal, _, trial, _ = rig
    rng = np.random.default_rng(22)
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz, on_mismatch="continue")
    t, Y = trial.time_s, trial.marker("SLIDER")
    modes = rng.choice(["converged", "rti", "predict"], size=t.size, p=[0.8, 0.1, 0.1])
    rows = []
    for k in range(t.size):
        if 100 <= k < 110:
            continue                                             # 0.1 s never sent: bridged
        online.push(float(t[k]), Y[k], mode=str(modes[k]))
        rows += online.pop_settled_rows()
    rows += online.finish_rows()
    assert len(rows) == t.size - 10
    text = RowText.of(online)
    ref = _csv_text(csv_frame(online._loop.rows_result(rows, info=online._info())), header=True)
    assert text.text(rows, header=True) == ref
    assert '"late fallback: predicted, not solved"' in ref       # the quoting was tested
    half = len(rows) // 2                                         # two batches: one header
    assert text.text(rows[:half], header=True) + text.text(rows[half:], header=False) == ref


def test_the_late_policy_counts_waiting_frames_in_seconds_at_fast_cameras():
    from mhe.online import LatePolicy
    from pendulum_rig import DataError

    p = LatePolicy()
    # 100 Hz: two frames waiting (20 ms) are late
    assert p.mode(1, 100.0) == "converged" and p.mode(2, 100.0) == "rti" and p.mode(5, 100.0) == "predict"
    assert LatePolicy(rti_after_s=0.0).mode(1, 100.0) == "rti"       # frames alone, as before rti_after_s
    # 400 Hz: an IPOPT fallback's 12 ms holds five frames, converged (0.3 ms each catches up); 20 ms is late
    assert p.mode(7, 400.0) == "converged" and p.mode(8, 400.0) == "rti"
    assert p.mode(19, 400.0) == "rti" and p.mode(20, 400.0) == "predict"
    # 1,000 Hz: twenty frames; never late stays never late
    assert p.mode(19, 1000.0) == "converged" and p.mode(20, 1000.0) == "rti"
    assert LatePolicy(rti_after_frames=2**62).mode(10**6, 1000.0) == "converged"
    with pytest.raises(DataError, match="rti_after_s"):
        LatePolicy(rti_after_s=-1.0)


def test_the_late_policy_counts_seconds_at_the_rate_the_frames_are_sent_at():
    # a 100 Hz log replayed at 4x sends a frame every 2.5 ms: the policy's 20 ms are eight frames
    # there, not the two of the camera's nominal rate (a 5 ms pause would then be "late")
    from collections import deque

    from mhe.online._stream import SEND_RATE_FRAMES, _send_rate

    sent: deque[float] = deque(maxlen=SEND_RATE_FRAMES + 1)
    rates = [_send_rate(sent, 7.0 + 0.0025 * k, 100.0) for k in range(SEND_RATE_FRAMES + 8)]
    assert rates[:SEND_RATE_FRAMES] == [100.0] * SEND_RATE_FRAMES     # too few frames yet: nominal
    assert rates[-1] == pytest.approx(400.0, rel=1e-9)
    assert LatePolicy().mode(7, rates[-1]) == "converged" and LatePolicy().mode(8, rates[-1]) == "rti"
    # real time (jittered by 0.1 ms, seeded), a pause of a second, a burst with one timestamp:
    # never below the nominal rate (the pause), never a division by a zero span (the burst)
    rng = np.random.default_rng(3)
    for ts in (np.arange(80) * 0.01 + rng.normal(0, 1e-4, 80),
               np.r_[np.arange(20) * 0.01, 1.2 + np.arange(20) * 0.01],
               np.full(40, 5.0)):
        sent.clear()
        r = [_send_rate(sent, float(t), 100.0) for t in ts]
        assert min(r) == 100.0 and max(r) < 101.0, r
