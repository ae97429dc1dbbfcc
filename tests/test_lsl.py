"""The LSL marker-stream convention and ``pendulum-mhe replay`` (issue 11), on real LSL over the loopback.

No mocks: every stream is a real liblsl outlet, every consumer a real inlet in the test. Each test
names its streams with a uuid4, so that runs in parallel (or other LSL programs on the network)
never collide.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from mhe.cli import main
from mhe.online import (
    TIME_LABEL,
    import_pylsl,
    marker_stream_info,
    read_layout,
    replay,
    resolve_marker_stream,
)
from pendulum_rig import DataError, Trial, read_trial

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_TRIAL = ROOT / "data" / "sample" / "coupled_holdout.c3d"
pylsl = import_pylsl()   # before any StreamInfo: liblsl's INFO lines stay quiet in this process too


def _name(tag: str) -> str:
    return f"test-{tag}-{uuid.uuid4().hex[:12]}"


def _info(channels, *, name="hand-made", fmt="double64", rate=200.0, count=None):
    """A hand-made StreamInfo: `channels` a list of dicts of <channel> children (label, marker, type, unit)."""
    info = pylsl.StreamInfo(name, "MoCap", len(channels) if count is None else count, rate, fmt, "test-src")
    parent = info.desc().append_child("channels")
    for ch in channels:
        node = parent.append_child("channel")
        for key, value in ch.items():
            node.append_child_value(key, value)
    return info


def _xyz(marker, unit="millimeters", label="{m}_{a}", typed=True):
    return [{"label": label.format(m=marker, a=a), **({"marker": marker, "type": f"Position{a}"} if typed else {}),
             **({"unit": unit} if unit is not None else {})} for a in "XYZ"]


# --- read_layout -------------------------------------------------------------------------------
def test_read_layout_marker_and_type_form_with_ignored_channels_and_the_frame_time():
    channels = (_xyz("PEND") + [{"label": "PEND_qx", "marker": "PEND", "type": "OrientationA"}]
                + _xyz("SLIDER") + [{"label": "ENCODER", "type": "Analog", "unit": "rad"},
                                    {"label": TIME_LABEL, "type": "Time", "unit": "seconds"}])
    layout = read_layout(_info(channels, rate=150.0), stream_name="bench")
    assert layout.name == "bench" and layout.channel_count == 9 and layout.rate_hz == 150.0
    assert layout.markers == {"PEND": (0, 1, 2), "SLIDER": (4, 5, 6)}
    assert layout.to_mm == {"PEND": 1.0, "SLIDER": 1.0} and layout.time_channel == 8
    sample = np.arange(9.0)
    np.testing.assert_array_equal(layout.marker_mm(sample, "SLIDER"), [4.0, 5.0, 6.0])
    assert layout.frame_time_s(sample, 123.0) == 8.0
    # what marker_stream_info writes reads back, from the info and from its XML
    info = marker_stream_info(_name("layout"), ["A", "B"], 100.0)
    for source in (info, info.as_xml()):
        lay = read_layout(source)
        assert lay.markers == {"A": (0, 1, 2), "B": (3, 4, 5)} and lay.time_channel == 6 and lay.rate_hz == 100.0


@pytest.mark.parametrize("sep", ["_", ":", ".", " ", "-"])
def test_read_layout_from_labels_alone(sep):
    # no <marker>, no <type>: "<marker><sep><axis>", the axis in either case; other labels ignored
    channels = ([{"label": f"PEND{sep}{a}"} for a in "xyz"] + [{"label": "Frame"}]
                + [{"label": f"Rig 2{sep}{a}", "unit": "m"} for a in "XYZ"])
    layout = read_layout(_info(channels, name="labels"))
    assert layout.markers == {"PEND": (0, 1, 2), "Rig 2": (4, 5, 6)}
    assert layout.to_mm == {"PEND": 1.0, "Rig 2": 1000.0} and layout.time_channel is None
    assert layout.frame_time_s(np.zeros(7), 42.5) == 42.5   # no frame_time_s channel: the LSL timestamp


def test_read_layout_units_convert_to_mm():
    channels = _xyz("M", unit="m") + _xyz("C", unit="cm") + _xyz("MM", unit="mm") + _xyz("N", unit=None)
    layout = read_layout(_info(channels))
    assert layout.to_mm == {"M": 1000.0, "C": 10.0, "MM": 1.0, "N": 1.0}
    sample = np.array([0.1, -0.2, 1.5, 1.0, 2.0, 3.0, 7.0, 8.0, 9.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(layout.marker_mm(sample, "M"), [100.0, -200.0, 1500.0], rtol=1e-15)
    np.testing.assert_array_equal(layout.marker_mm(sample, "C"), [10.0, 20.0, 30.0])
    np.testing.assert_array_equal(layout.marker_mm([np.nan] * 12, "MM"), [np.nan] * 3)   # a gap stays NaN


@pytest.mark.parametrize("channels, field, words", [
    (_xyz("SLIDER")[:2], "marker 'SLIDER'", ["x, y and z", "only X (channel 0) and Y (channel 1)"]),
    (_xyz("PEND") + _xyz("SLIDER", unit="inches"), "channel 3 unit", ["'inches'", "SLIDER_X"]),
    ([{"label": "ENCODER"}, {"label": "Frame"}], "channels", ["at least one marker", "ENCODER, Frame"]),
    (_xyz("P") + [_xyz("P")[0]], "marker 'P'", ["one channel per axis", "two X channels (0 and 3)"]),
    (_xyz("P", unit="m")[:2] + _xyz("P", unit="mm")[2:], "marker 'P' unit", ["one unit"]),
    ([{"label": "WAND", "type": "PositionX"}], "channel 0 marker", ["<marker>"]),
    (_xyz("P") + [{"label": TIME_LABEL, "unit": "ms"}], "channel 3 unit", ["seconds", "'ms'"]),
], ids=["missing-axis", "unknown-unit", "no-markers", "axis-twice", "mixed-units", "no-marker-name",
        "time-unit"])
def test_read_layout_errors_name_the_stream_and_the_channel(channels, field, words):
    with pytest.raises(DataError) as caught:
        read_layout(_info(channels, name="vendor-bridge"))
    exc = caught.value
    assert exc.file == "LSL stream 'vendor-bridge'" and exc.field == field, str(exc)
    assert "\n" not in str(exc) and all(w in str(exc) for w in words), str(exc)


def test_read_layout_refuses_a_string_stream_and_too_many_channel_descriptions():
    with pytest.raises(DataError, match="channel_format: expected float32 or double64"):
        read_layout(_info(_xyz("P"), fmt="string"))
    with pytest.raises(DataError, match="desc/channels: expected at most 2 <channel>"):
        read_layout(_info(_xyz("P"), count=2))


def test_resolve_a_missing_stream_is_one_line():
    name = _name("missing")
    with pytest.raises(DataError) as caught:
        resolve_marker_stream(name, timeout_s=0.3)
    assert str(caught.value) == (f"LSL stream {name!r}: stream: expected a stream of that name on the network "
                                 "(LSL), found none within 0.3 s")


# --- replay -> a real inlet ---------------------------------------------------------------------
def _trial(n=600, rate=200.0, t0=0.25, seed=3) -> Trial:
    """A few seconds of a rig-like trial at 200 Hz: a swinging pendulum marker, a slider, dropouts."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    th = 0.4 * np.exp(-0.05 * t) * np.cos(2 * np.pi * 0.9 * t)
    pend = np.column_stack([600 * np.sin(th), rng.normal(0, 0.2, n), 1500 - 600 * np.cos(th)])
    r = 350 + 4 * np.sin(2 * np.pi * 5.3 * t)
    slider = np.column_stack([r * np.sin(th), 40 + rng.normal(0, 0.2, n), 1500 - r * np.cos(th)])
    pend[[7, n // 2, n // 2 + 1, n // 2 + 2]] = np.nan   # dropouts: a single frame and a short gap
    slider[n // 5:n // 5 + n // 12] = np.nan            # a longer gap (a quarter second at 600 frames)
    slider[n - 2] = np.nan
    return Trial(time_s=t, markers={"PEND": pend, "SLIDER": slider}, rate_hz=rate, source="synthetic.c3d")


def _consume(name, n, *, timeout_s=20.0, max_buflen=360, then_s=0.0):
    """Connect an inlet to stream `name`, pull `n` samples, then any more for `then_s`: (layout, samples
    (n, C), stamps, receipt times)."""
    inlet = pylsl.StreamInlet(resolve_marker_stream(name, timeout_s=10.0), max_buflen=max_buflen)
    layout = read_layout(inlet.info(timeout=5.0))   # the full info: it carries the <desc>
    inlet.open_stream(timeout=5.0)
    samples, stamps, receipts = [], [], []
    deadline = time.monotonic() + timeout_s
    after = -math.inf
    while (len(samples) < n and time.monotonic() < deadline) or (len(samples) >= n and time.monotonic() < after):
        sample, stamp = inlet.pull_sample(timeout=0.05)
        if sample is not None:
            receipts.append(pylsl.local_clock())
            samples.append(sample)
            stamps.append(stamp)
            if len(samples) == n:
                after = time.monotonic() + then_s
    inlet.close_stream()   # the replay's outlet sees no consumer left and closes
    del inlet
    return layout, np.array(samples, dtype=float), np.array(stamps), np.array(receipts)


def test_replay_sends_every_frame_once_in_order_at_its_own_time():
    trial, speed, name = _trial(), 2.0, _name("replay")
    n = len(trial.time_s)
    with ThreadPoolExecutor(1) as pool:
        job = pool.submit(replay, trial, name, speed=speed, wait_s=10.0)
        layout, got, stamps, receipts = _consume(name, n, timeout_s=8.0, then_s=0.3)   # and nothing more comes
        res = job.result(timeout=10)
    assert got.shape == (n, 7) and res.frames_sent == n and res.repetitions == 1 and res.name == name
    assert layout.markers == {"PEND": (0, 1, 2), "SLIDER": (3, 4, 5)} and layout.time_channel == 6
    assert layout.rate_hz == 200.0   # the camera's rate, whatever the speed (frame_time_s is trial time)
    # every frame once, in order, its frame time the trial's exactly, the markers exactly (NaN gaps kept)
    assert np.array_equal(got[:, 6], trial.time_s)
    for m in ("PEND", "SLIDER"):
        mm = np.array([layout.marker_mm(s, m) for s in got])
        assert np.array_equal(mm, trial.markers[m], equal_nan=True), m
    # The timestamps are the schedule start + (t_k - t_0) / speed, set by the replay (not measured),
    # so their spacing is dt / speed up to the rounding of doubles near local_clock()'s value (about
    # 1e5 s here: 1e-11 s); 1e-9 s leaves room for that, not for any drift.
    np.testing.assert_allclose(np.diff(stamps), np.diff(trial.time_s) / speed, rtol=0, atol=1e-9)
    np.testing.assert_allclose(stamps - stamps[0], (trial.time_s - trial.time_s[0]) / speed, rtol=0, atol=1e-9)
    # and each frame really went out when due: never before (it sleeps until then), and on time. The
    # latency bounds are loose for a loaded 2-core machine; on an idle one it is about 0.1 ms.
    lag = receipts - stamps
    assert lag.min() >= 0 and np.median(lag) < 0.05 and lag.max() < 1.0, (lag.min(), np.median(lag), lag.max())
    assert res.rate_hz == pytest.approx(trial.rate_hz * speed, rel=0.05) and res.wall_s < 2.0


def test_replay_as_fast_as_possible_in_a_loop_until_stopped():
    trial, name, stop = _trial(n=50, rate=100.0, t0=1.0), _name("loop"), threading.Event()
    n, period = 50, 0.5   # (t_49 - t_0) + dt
    with ThreadPoolExecutor(1) as pool:
        job = pool.submit(replay, trial, name, speed=math.inf, loop=True, wait_s=10.0, stop=stop)
        # the inlet buffers max_buflen s at the nominal 100 Hz: far more than come before the stop
        layout, got, stamps, _ = _consume(name, 2 * n + 10, max_buflen=3600)
        stop.set()
        res = job.result(timeout=10)
    assert layout.rate_hz == 100.0 and len(got) == 2 * n + 10
    assert res.repetitions >= 3 and res.frames_sent >= 2 * n + 10 and res.rate_hz > 0
    frame_time = got[:, 6]
    assert np.all(np.diff(frame_time) > 0)   # strictly increasing, across the repetition boundaries too
    rep = np.arange(len(got)) // n
    k = np.arange(len(got)) % n
    np.testing.assert_allclose(frame_time, trial.time_s[k] + rep * period, rtol=0, atol=1e-12)
    assert np.array_equal(frame_time[:n], trial.time_s)   # the first repetition: the trial's own times
    for m in ("PEND", "SLIDER"):
        assert np.array_equal(got[:, list(layout.markers[m])], trial.markers[m][k], equal_nan=True)
    assert np.all(np.diff(stamps) >= 0)   # local_clock() at each push


def test_replay_refuses_bad_options_before_publishing():
    trial = _trial(n=20)
    with pytest.raises(DataError, match=r"synthetic\.c3d: markers: .*\(PEND, SLIDER\), found 'NOPE' not in"):
        replay(trial, _name("bad"), markers=["PEND", "NOPE"])
    for speed in (0, -1.0, math.nan, "fast"):
        with pytest.raises(DataError, match="speed: expected a replay speed > 0"):
            replay(trial, _name("bad"), speed=speed)
    with pytest.raises(DataError, match="wait_s"):
        replay(trial, _name("bad"), wait_s=-1)
    with pytest.raises(DataError, match="name: expected a non-empty LSL stream name"):
        replay(trial, " ")


def test_liblsl_info_lines_are_quiet_unless_the_user_configured_lsl(tmp_path):
    if any(Path(p).is_file() for p in ("/etc/lsl_api/lsl_api.cfg",)):
        pytest.skip("this machine has its own /etc/lsl_api/lsl_api.cfg")
    # the stream's source goes away while the inlet reads (a replay that ends): liblsl's own
    # "ERR| Stream transmission broke off ... re-connecting" line, which stream says in its words
    script = textwrap.dedent("""
        import logging, sys, time
        if len(sys.argv) > 2:
            logging.basicConfig(level=logging.DEBUG)    # pendulum-mhe -v: liblsl's own lines too
        from mhe.online._lsl import import_pylsl, marker_stream_info, resolve_marker_stream
        pylsl = import_pylsl()
        outlet = pylsl.StreamOutlet(marker_stream_info(sys.argv[1], ["A"], 100.0))
        inlet = pylsl.StreamInlet(resolve_marker_stream(sys.argv[1], timeout_s=5.0))
        inlet.open_stream(5.0)
        outlet.push_sample([1.0, 2.0, 3.0, 0.5])
        print(inlet.pull_sample(5.0)[0])
        del outlet
        inlet.pull_sample(2.0)
        inlet.close_stream()
        del inlet
    """)
    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"} | {"HOME": str(tmp_path)}
    def run(e, *a):
        return subprocess.run([sys.executable, "-c", script, _name("quiet"), *a], cwd=tmp_path, env=e,
                              capture_output=True, text=True, timeout=60, check=False)

    quiet = run(env)
    assert quiet.returncode == 0 and quiet.stdout.strip() == "[1.0, 2.0, 3.0, 0.5]", quiet.stderr
    # liblsl's "Loaded default config" and "git:..." INFO lines and its ERR| line are gone
    assert quiet.stderr == ""
    verbose = run(env, "-v")
    assert verbose.returncode == 0 and "INFO|" in verbose.stderr, verbose.stderr
    cfg = tmp_path / "mine.cfg"
    cfg.write_text("[log]\nlevel = 0\n")   # the user's own configuration governs: INFO lines wanted
    loud = run(env | {"LSLAPICFG": str(cfg)})
    assert loud.returncode == 0 and "INFO|" in loud.stderr and str(cfg) in loud.stderr, loud.stderr
    assert "ERR|" in loud.stderr and "transmission broke off" in loud.stderr, loud.stderr


# --- the command line ---------------------------------------------------------------------------
def _run(argv, capsys):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("pendulum-mhe: error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("extra, words", [
    (["--speed", "0"], ["--speed", "'0'"]),
    (["--speed", "fast"], ["--speed", "'fast'"]),
    (["--markers", "PEND,WAND"], ["coupled_holdout.c3d", "markers", "'WAND'", "PEND, SLIDER"]),
    (["--wait", "-1"], ["--wait"]),
    (["--length-unit", "km"], ["--length-unit"]),
], ids=["speed-0", "speed-word", "unknown-marker", "negative-wait", "length-unit"])
def test_cli_bad_options_exit_2_with_one_line(extra, words, capsys):
    code, out, err = _run(["replay", SAMPLE_TRIAL, "--lsl-out", _name("cli"), *extra], capsys)
    line = _one_error_line(err)
    assert code == 2 and out == "" and all(w in line for w in words), line


def test_cli_missing_trial_and_pylsl_not_loadable_exit_2(tmp_path, capsys, monkeypatch):
    code, _, err = _run(["replay", tmp_path / "nope.c3d", "--lsl-out", _name("cli")], capsys)
    assert code == 2 and "nope.c3d: trial: " in _one_error_line(err) and "no such file" in err
    import mhe.online._lsl

    monkeypatch.setattr(mhe.online._lsl, "_pylsl", None)
    monkeypatch.setitem(sys.modules, "pylsl", None)   # what Python does when a package cannot be imported
    code, _, err = _run(["replay", SAMPLE_TRIAL, "--lsl-out", _name("cli")], capsys)
    # the extra named with the pip install that adds it, before the trial is read
    assert code == 2 and _one_error_line(err) == ('pendulum-mhe: error: pendulum-mhe replay needs the optional '
                                                 'package pylsl, not installed: pip install "pendulum-mhe[lsl]"')


def test_cli_no_consumer_within_wait_exits_2_naming_the_stream(capsys):
    name = _name("lonely")
    t0 = time.monotonic()
    code, out, err = _run(["replay", SAMPLE_TRIAL, "--lsl-out", name, "--wait", "0.5"], capsys)
    assert code == 2 and 0.5 <= time.monotonic() - t0 < 5.0
    assert _one_error_line(err) == (f"pendulum-mhe: error: LSL stream {name!r}: consumer: expected an LSL inlet "
                                    "connecting within 0.5 s (LSL sends only the samples pushed after an inlet "
                                    "connects), found none")
    assert f"LSL stream {name!r}" in out and "waiting up to 0.5 s for a consumer" in out


def test_cli_replays_a_c3d_trial_frame_for_frame(capsys):
    trial, name = read_trial(SAMPLE_TRIAL), _name("cli")
    n = len(trial.time_s)
    with ThreadPoolExecutor(1) as pool:   # main() in a thread (it leaves SIGINT alone there), the inlet here
        job = pool.submit(main, ["replay", str(SAMPLE_TRIAL), "--lsl-out", name, "--speed", "max", "--wait", "10",
                                 "--markers", "SLIDER"])
        layout, got, _, _ = _consume(name, n)
        assert job.result(timeout=10) == 0
    out, err = capsys.readouterr()
    assert layout.markers == {"SLIDER": (0, 1, 2)} and got.shape == (n, 4)
    assert np.array_equal(got[:, 3], trial.time_s)
    assert np.array_equal(got[:, :3], trial.markers["SLIDER"], equal_nan=True) and np.isnan(got[:, 0]).sum() > 0
    lines = out.splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"replay: LSL stream {name!r}: SLIDER (+ frame_time_s), "
                                                   f"{n} frames at 100 Hz (60.0 s), as fast as possible")
    assert lines[1].startswith(f"sent {n} frames (1 repetition) in ") and err == ""


def test_cli_ctrl_c_closes_the_stream_and_exits_130():
    name = _name("ctrl-c")
    # Python's own SIGINT handler in the child: a shell may start this run with SIGINT ignored, which
    # the child would inherit, and Ctrl-C would never arrive
    child = ("import signal, runpy, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "sys.argv[0] = 'pendulum-mhe'; runpy.run_module('mhe.cli', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-u", "-c", child, "replay", str(SAMPLE_TRIAL), "--lsl-out", name,
                             "--wait", "0", "--loop"], cwd=ROOT, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    assert first.startswith(f"replay: LSL stream {name!r}: PEND, SLIDER"), first
    time.sleep(0.5)   # 50 frames at 100 Hz
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"pendulum-mhe: interrupted: LSL stream {name!r} closed after ")
    assert int(lines[0].split(" after ")[1].split()[0]) > 10
    with pytest.raises(DataError, match="none within"):   # the stream is gone
        resolve_marker_stream(name, timeout_s=0.5)
