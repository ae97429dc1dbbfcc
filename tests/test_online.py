"""The online estimator (mhe.online): frame by frame it is the offline MHE, on rigs unlike the sample.

Known answers: ``estimate()`` with the default method *is* ``OnlineEstimator.run``; pushing the
frames one at a time (rows handed over at random moments) must give the same table to the last
bit; rejected frames change nothing; a stall is bridged and the estimate recovers to the
uninterrupted one.
"""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from mhe import OnlineEstimator, estimate
from mhe.estimate import csv_frame
from pendulum_rig import DataError

from conftest import drawn_rig


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """Two drawn rigs (geometry, yaw, friction, rate, noise, dropouts from wide ranges; the
    non-smooth simulator): their true calibration with its process noise and a 6 s held-out log."""
    out = []
    for seed in (41, 42):
        rr, cal, trial = drawn_rig(seed, tmp_path_factory.mktemp(f"online{seed}"))
        out.append((rr, cal, _with_gaps(trial, seed)))
    return out


def _with_gaps(trial, seed):
    """The log with dropouts of the slider marker: its first 7 frames (the estimate starts at the
    first tracked frame), a 25-frame gap and 20 scattered frames."""
    rng = np.random.default_rng(seed)
    Y = trial.marker("SLIDER").copy()
    Y[:7] = np.nan
    g = int(rng.integers(60, trial.n_frames - 60))
    Y[g:g + 25] = np.nan
    Y[rng.choice(trial.n_frames, 20, replace=False)] = np.nan
    return dataclasses.replace(trial, markers={**trial.markers, "SLIDER": Y})


def _online_table(cal, trial, *, rng, inject=()):
    """The trial pushed frame by frame (plus the ``inject`` (after_frame, time) frames), the rows
    taken at random moments; returns the CSV table and the pushed estimates."""
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz)
    Y = trial.marker("SLIDER")
    extra = dict(inject)
    chunks, pushed = [], []
    for k in range(trial.n_frames):
        pushed += online.push(trial.time_s[k], Y[k])
        if k in extra:
            assert online.push(extra[k], Y[k] + 5.0) == ()     # rejected: nothing estimated
        if rng.random() < 0.05:
            part = online.pop_settled()
            if part is not None:
                chunks.append(csv_frame(part))
    pushed += online.flush()
    chunks.append(csv_frame(online.finish()))
    return pd.concat(chunks, ignore_index=True), pushed, online


def _assert_same_table(a: pd.DataFrame, b: pd.DataFrame, tol: float) -> None:
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(np.isnan(x), np.isnan(y)), c
            ok = ~np.isnan(x)
            assert np.max(np.abs(x[ok] - y[ok]), initial=0.0) <= tol, c
        else:
            assert (x == y).all(), c


@pytest.mark.parametrize("i", [0, 1])
def test_frame_by_frame_is_the_offline_estimate(rigs, i):
    rr, cal, trial = rigs[i]
    offline = estimate(trial, cal)
    # the time column and the gaps are the trial's; everything else the offline MHE's to 1e-12
    # (the same code on the same numbers: the only freedom is when the rows are handed over)
    table, pushed, online = _online_table(cal, trial, rng=np.random.default_rng(i))
    _assert_same_table(table, csv_frame(offline), 1e-12)
    assert offline.info["first_tracked_frame"] == 7 and np.isnan(table["theta_rad"][:7]).all()
    # each frame's estimate at push time is the row's (the estimate is final at once)
    assert [e.frame for e in pushed] == list(range(trial.n_frames))
    theta = np.array([e.theta_rad for e in pushed])
    assert np.array_equal(np.isnan(theta), np.isnan(offline["theta_rad"]))
    assert np.nanmax(np.abs(theta - offline["theta_rad"])) <= 1e-12
    assert online.rejected == {"out_of_order": 0, "duplicate": 0} and online.bridged == 0


def test_out_of_order_and_duplicate_frames_are_counted_and_change_nothing(rigs):
    rr, cal, trial = rigs[0]
    t = trial.time_s
    inject = [(50, t[50]), (51, t[40]), (200, t[200]), (300, t[10]), (301, float("nan"))]
    table, _, online = _online_table(cal, trial, rng=np.random.default_rng(5), inject=inject)
    assert online.rejected == {"out_of_order": 3, "duplicate": 2}
    _assert_same_table(table, csv_frame(estimate(trial, cal)), 1e-12)


def _cut(trial, keep):
    return dataclasses.replace(trial, time_s=trial.time_s[keep],
                               markers={k: v[keep] for k, v in trial.markers.items()},
                               analog_time_s=np.empty(0), analogs={}, analog_units={})


def test_a_stalled_stream_is_bridged_and_recovers(rigs):
    rr, cal, trial = rigs[1]
    full = estimate(trial, cal)
    # 0.8 s of frames never arrive (a stall, not a gap of NaN frames: the times jump)
    t = trial.time_s
    stall = (t > 2.0) & (t <= 2.8)
    keep = ~stall
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz)
    cut = _cut(trial, keep)
    res = online.run(cut.time_s, cut.marker("SLIDER"))
    # bridged at the frame rate: one predicted frame per missing one
    assert online.bridged == int(stall.sum())
    assert res.info["bridged_frames"] == int(stall.sum())
    # recovered: 1 s after the stall the estimate is the uninterrupted one's within 0.05 deg (the
    # uninterrupted MHE is at the noise floor, thousandths of a degree; the window of N frames
    # and the arrival cost, whose covariance grew through the stall, re-converge within a few
    # slider periods)
    th_full = full["theta_rad"][keep]
    late = cut.time_s > 3.8
    ok = late & np.isfinite(th_full)
    assert np.degrees(np.max(np.abs(res["theta_rad"][ok] - th_full[ok]))) < 0.05
    # through the stall the prediction's std grew by 0.8 s of process noise, which one frame's
    # measurement does not take back: the first frame after it is less certain than the same frame
    # of the uninterrupted run (measured 1.45x on this rig)
    k_after = int(np.argmax(cut.time_s > 2.8))
    assert res.std("theta_rad")[k_after] > 1.2 * full.std("theta_rad")[keep][k_after]


def test_a_long_pause_restarts_the_estimator(rigs):
    rr, cal, trial = rigs[0]
    t = trial.time_s
    keep = ~((t > 1.5) & (t <= 3.0))
    cut = _cut(trial, keep)
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz, restart_after_s=1.0)
    res = online.run(cut.time_s, cut.marker("SLIDER"))
    assert online.restarts == 1 and online.bridged == 0
    full = estimate(trial, cal)["theta_rad"][keep]
    late = cut.time_s > 4.0
    ok = late & np.isfinite(full)
    # restarted from the straight-line prior of 5 frames: within 0.05 deg of the uninterrupted run
    # after a second (as after a stall)
    assert np.degrees(np.max(np.abs(res["theta_rad"][ok] - full[ok]))) < 0.05


def test_late_frames_take_one_step_or_the_prediction_and_say_so(rigs):
    rr, cal, trial = rigs[0]
    Y = trial.marker("SLIDER")
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz)
    converged = estimate(trial, cal)
    modes = ["converged"] * trial.n_frames
    for k in range(100, 110):
        modes[k] = "rti"
    for k in range(200, 203):
        modes[k] = "predict"
    est = []
    for k in range(trial.n_frames):
        est += online.push(trial.time_s[k], Y[k], mode=modes[k])
    status = {e.frame: e.status for e in est}
    assert {status[k] for k in range(100, 110)} == {"late fallback: rti step"}
    assert {status[k] for k in range(200, 203)} == {"late fallback: predicted, not solved"}
    theta = np.array([e.theta_rad for e in est])
    ref = converged["theta_rad"]
    # one warm-started Gauss-Newton step is all but converged (the window moved by one frame):
    # within 1e-4 deg; three frames of prediction drift by at most the model's 30 ms prediction
    # error, within 0.05 deg; both are back on the converged run 1 s later (to 1e-3 deg)
    assert np.degrees(np.max(np.abs(theta[100:110] - ref[100:110]))) < 1e-4
    assert np.degrees(np.max(np.abs(theta[200:203] - ref[200:203]))) < 0.05
    assert np.degrees(np.nanmax(np.abs(theta[320:] - ref[320:]))) < 1e-3


def test_bad_input_is_refused_with_its_field(rigs):
    rr, cal, trial = rigs[0]
    with pytest.raises(DataError, match="rate_hz"):
        OnlineEstimator(cal, rate_hz=0.0)
    online = OnlineEstimator(cal, rate_hz=100.0)
    with pytest.raises(DataError, match="slider_mm: expected 3 coordinates"):
        online.push(0.0, [1.0, 2.0])
    with pytest.raises(DataError, match="mode"):
        online.push(0.0, [1.0, 2.0, 3.0], mode="fast")
    with pytest.raises(TypeError):
        OnlineEstimator(cal, rate_hz=100.0, horizon=10)          # a misspelt option is an error


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_chaotic_stream_loses_no_frame_and_is_its_own_offline_run(rigs, seed):
    # seeded chaos on a drawn rig's log: frames dropped, sent twice, sent late (out of order), with
    # timing jitter kept increasing, pauses of 0.1-2 s, NaN and absurd coordinates, rows taken at
    # random moments. Known answers: every accepted frame gets exactly one row, in order; the pushed
    # estimates are the rows'; the rejected count is what was injected; and the whole run equals
    # the online estimator's offline run over the accepted frames (the same numbers to 1e-12)
    rng = np.random.default_rng(seed)
    rr, cal, trial = rigs[seed % 2]
    Y = trial.marker("SLIDER").copy()
    t = trial.time_s.copy()
    keep = rng.random(t.size) > 0.05                                  # 5 % of the frames never sent
    for start in rng.choice(t.size - 40, 2, replace=False):          # two pauses of 0.1-2 s
        t[start:] += rng.uniform(0.1, 2.0)
    t += rng.uniform(0, 0.2, t.size) / trial.rate_hz                 # jitter, still increasing
    bad = rng.random(t.size) < 0.01
    Y[bad] = np.where(rng.random((int(bad.sum()), 1)) < 0.5, np.nan, 1e9)
    sent, injected = [], 0
    for k in np.flatnonzero(keep):
        sent.append((t[k], Y[k]))
        if rng.random() < 0.02 and len(sent) > 3:
            sent.append(sent[-1 - int(rng.integers(0, 3))])          # the same frame or an older one
            injected += 1
    online = OnlineEstimator(cal, rate_hz=trial.rate_hz, on_mismatch="continue")
    pushed, chunks = [], []
    for ts, y in sent:
        pushed += online.push(ts, y)
        if rng.random() < 0.05:
            chunks.append(online.pop_settled())
    pushed += online.flush()
    chunks.append(online.finish())
    table = pd.concat([csv_frame(c) for c in chunks if c is not None], ignore_index=True)
    accepted = online.frames
    assert sum(online.rejected.values()) == injected and online.bridged > 0      # the chaos happened
    assert len(table) == accepted == len(sent) - injected
    assert np.all(np.diff(table["time_s"].to_numpy()) > 0)
    assert [e.frame for e in pushed] == sorted({e.frame for e in pushed})
    est = {e.frame: e.theta_rad for e in pushed}
    theta = table["theta_rad"].to_numpy()
    assert all(np.isnan(theta[k]) if np.isnan(v) else theta[k] == v for k, v in est.items())
    # the same frames in one offline run: identical
    times = np.array([ts for ts, _ in sent])
    first = np.r_[True, times[1:] > np.maximum.accumulate(times)[:-1]]
    offline = OnlineEstimator(cal, rate_hz=trial.rate_hz, on_mismatch="continue").run(
        times[first], np.array([y for _, y in sent])[first])
    _assert_same_table(table, csv_frame(offline), 1e-12)
    # and every frame with the marker has a finite theta once the estimator has started
    tracked = np.isfinite(np.array([y for _, y in sent])[first]).all(axis=1) & (np.abs(
        np.nan_to_num(np.array([y for _, y in sent])[first])) < 1e7).all(axis=1)
    started = np.arange(accepted) >= int(np.argmax(tracked))
    assert np.isfinite(theta[tracked & started]).all()
