"""A trial that does not fit its calibration is refused before the work (mhe.preflight) or stopped
during it (mhe._monitor), with the likeliest cause; gross outliers never reach a solver.

Known answers on the sample rig (each of the issue's cases: units, a moved rig, swapped columns,
times in ms, another rig), then the same on randomised rigs (pendulum_rig.random_rig: geometry,
yaw, rates, noise, dropouts from wide ranges, the non-smooth simulator) with their true
calibration, so that no identification is needed and every rig is checked in milliseconds.
"""

import dataclasses
import math

import numpy as np
import pytest

from mhe import MismatchError, estimate, preflight
from mhe.cli import main
from mhe._monitor import MISMATCH_Z, InnovationMonitor
from pendulum_rig import DataError, read_rig, read_trial, write_c3d

from conftest import drawn_rig


def _with_markers(trial, f):
    return dataclasses.replace(trial, markers={k: f(v) for k, v in trial.markers.items()})


def _message(trial, cal, marker="SLIDER"):
    with pytest.raises(DataError) as info:
        preflight(trial, cal, marker=marker)
    return str(info.value)


# --- the sample rig ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample(sample_calibration):
    cal = sample_calibration
    trial = read_trial("data/sample/coupled_holdout.c3d").select(stop_s=8.0)
    return cal, trial


def test_the_sample_log_passes_and_the_check_is_cheap(sample):
    cal, trial = sample
    rep = preflight(trial, cal, marker="SLIDER")
    # the slider stays within its travel and on the calibrated plane (the noise is 0.15 mm, the
    # plane's tolerance 10 std plus 1 % of the lever arm: 4.7 mm)
    assert rep.frames >= 500 and abs(rep.out_of_plane_mm - rep.expected_out_of_plane_mm) < 0.5
    assert rep.r_allowed_m[0] < rep.r_range_m[0] < rep.r_range_m[1] < rep.r_allowed_m[1]
    assert rep.rate_hz == pytest.approx(100.0) and rep.min_rate_hz < 25.0


@pytest.mark.parametrize("case, change, words", [
    ("metres read as mm", lambda Y: Y / 1000.0, "is the trial in metres?"),
    ("mm read as metres", lambda Y: Y * 1000.0, "in mm while it is read as metres?"),
    ("inches read as mm", lambda Y: Y / 25.4, "is the trial in inches?"),
    ("cm read as mm", lambda Y: Y / 10.0, "is the trial in cm?"),
    ("x and z swapped", lambda Y: Y[:, [2, 1, 0]], "read as (z, y, x)"),
    ("y and z swapped", lambda Y: Y[:, [0, 2, 1]], "read as (x, z, y)"),
    ("moved 500 mm", lambda Y: Y + [500.0, 0.0, 0.0], "was the rig moved since the calibration"),
    ("moved 100 mm up", lambda Y: Y + [0.0, 0.0, 100.0], "was the rig moved since the calibration"),
])
def test_the_sample_log_with_a_mistake_is_refused_with_its_cause(sample, case, change, words):
    cal, trial = sample
    msg = _message(_with_markers(trial, change), cal)
    assert msg.startswith(f"{trial.source}: marker 'SLIDER': ") and words in msg, (case, msg)
    assert "expected about 317 mm" in msg          # what the calibration expects, in the message


def test_times_in_ms_are_named(sample):
    cal, trial = sample
    msg = _message(dataclasses.replace(trial, time_s=trial.time_s * 1000.0), cal)
    assert "time_s" in msg and "are the times in ms?" in msg and "0.1 Hz" in msg


def test_a_calibration_of_another_rig_is_refused(sample):
    cal, trial = sample
    # the case: L 0.20 m instead of 0.316 m (other masses and springs)
    other = dataclasses.replace(cal, parameters=dataclasses.replace(cal.parameters, L=0.20))
    msg = _message(trial, other)
    assert "another rig" in msg and "r = 316 to 317 mm" in msg


def test_a_rig_moved_within_its_plane_is_stopped_by_the_monitor(sample):
    # 20 mm along the plane passes the pre-flight (a position the slider's travel allows) but no
    # motion of the model explains it: the innovations are ~45 std from the first second
    cal, trial = sample
    g = cal.geometry
    moved = _with_markers(trial, lambda Y: Y + 20.0 * g.plane_u)
    preflight(moved, cal, marker="SLIDER")
    for method in ("ekf", "mhe"):
        with pytest.raises(MismatchError) as info:
            estimate(moved, cal, method=method)
        assert info.value.start_s < 1.0 and info.value.median_z > MISMATCH_Z
        assert "was the rig moved" in str(info.value) and str(info.value).startswith(str(trial.source))


def test_a_move_during_the_log_stops_the_run_when_it_happens_or_is_marked(sample):
    cal, trial = sample
    g = cal.geometry
    Y = trial.marker("SLIDER").copy()
    k = int(np.searchsorted(trial.time_s, 5.0))
    Y[k:] += 20.0 * g.plane_u                        # the marker re-attached 20 mm away at t = 5 s
    moved = dataclasses.replace(trial, markers={**trial.markers, "SLIDER": Y})
    with pytest.raises(MismatchError) as info:
        estimate(moved, cal, method="mhe")
    # the run starts at the first frame beyond the limit: within a frame or two of the move
    assert 4.95 <= info.value.start_s <= 5.1
    res = estimate(moved, cal, method="ekf", on_mismatch="continue")
    # marked from the move on (the median needs half a second of large innovations to tip: the
    # whole run after it is marked once it does), none before
    assert not res.mismatch[:k].any() and res.mismatch[k + 60:].all()
    assert f"{int(res.mismatch.sum())} frames in a mismatch" in res.summary()
    df = res.to_frame()
    assert df["mismatch"].sum() == res.mismatch.sum() and np.isfinite(df["nis"]).sum() > 0.9 * len(df)


def test_larger_noise_than_calibrated_is_a_warning_not_an_error(sample):
    cal, trial = sample
    rng = np.random.default_rng(3)
    noisy = _with_markers(trial, lambda Y: Y + rng.normal(0.0, 0.45, Y.shape))   # 0.47 mm in all
    res = estimate(noisy, cal, method="ekf")
    # innovations ~3.2x their calibrated size: warned (above NOISE_WARN_RATIO = 2), not stopped
    assert 2.5 < res.info["innovation_ratio"] < 4.0 and "warning: the innovations are" in res.summary()
    clean = estimate(trial, cal, method="ekf")
    assert 0.8 < clean.info["innovation_ratio"] < 1.3 and "warning" not in clean.summary()


def test_the_command_line_refuses_a_log_in_metres_in_one_line(sample, tmp_path, capsys):
    cal, trial = sample
    cal_path = cal.write_json(tmp_path / "calibration.json")
    bad = write_c3d(_with_markers(trial.select(stop_s=3.0), lambda Y: Y / 1000.0), tmp_path / "metres.c3d")
    out = tmp_path / "estimate.csv"
    code = main(["estimate", str(bad), "--calibration", str(cal_path), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is the trial in metres?" in err[0] and not out.exists()


def test_the_monitor_refuses_a_wrong_policy():
    with pytest.raises(DataError, match="on_mismatch"):
        InnovationMonitor(np.arange(10.0), on_mismatch="ignore")


# --- randomised rigs ------------------------------------------------------------------------------
SEEDS = range(8)


@pytest.fixture(scope="module")
def random_rigs(tmp_path_factory):
    """Eight drawn rigs: their true calibration (with its process noise) and a 6 s held-out log."""
    rigs = []
    for seed in SEEDS:
        rigs.append(drawn_rig(seed, tmp_path_factory.mktemp(f"rig{seed}")))
    return rigs


def test_every_random_rig_passes_its_own_calibration_and_no_other(random_rigs):
    for i, (rr, cal, log) in enumerate(random_rigs):
        rep = preflight(log, cal, marker="SLIDER")
        assert rep.r_allowed_m[0] <= rep.r_range_m[0] <= rep.r_range_m[1] <= rep.r_allowed_m[1], rr.seed
        # the next rig's calibration: pivots anywhere in 2 m x 2 m x 0.8 m, any yaw
        _, other, _ = random_rigs[(i + 1) % len(random_rigs)]
        msg = _message(log, other)
        assert "slider marker" in msg and "another rig" in msg, (rr.seed, msg)


@pytest.mark.parametrize("change, words", [
    (lambda Y: Y / 1000.0, "in metres"), (lambda Y: Y * 1000.0, "read as metres"),
    (lambda Y: Y / 25.4, "in inches"), (lambda Y: Y[:, [2, 1, 0]], "(z, y, x)"),
])
def test_every_random_rig_names_the_mistake(random_rigs, change, words):
    for rr, cal, log in random_rigs:
        assert words in _message(_with_markers(log, change), cal), rr.seed


def test_every_random_rig_names_a_move_and_ms_times(random_rigs):
    rng = np.random.default_rng(11)
    for rr, cal, log in random_rigs:
        d = rng.normal(size=3)
        moved = _with_markers(log, lambda Y, d=d: Y + 300.0 * d / np.linalg.norm(d))   # 300 mm, any direction
        assert "was the rig moved" in _message(moved, cal), rr.seed
        msg = _message(dataclasses.replace(log, time_s=log.time_s * 1000.0), cal)
        assert "are the times in ms?" in msg, rr.seed


def test_random_rigs_have_no_false_alarm_and_stop_on_a_move(random_rigs):
    for rr, cal, log in random_rigs:
        res = estimate(log, cal, method="ekf")
        # a clean log of the true rig: no gross outlier, no mismatch, the innovations about their
        # calibrated size (the smoothed model against true stick-slip adds a little: < 2x)
        assert res.info["gross_outliers"] == 0 and not res.mismatch.any(), rr.seed
        assert res.info["innovation_ratio"] < 2.0, (rr.seed, res.info["innovation_ratio"])
        # the marker re-attached 30 noise std + 10 mm away at t = 3 s: stopped within a second
        Y = log.marker("SLIDER").copy()
        k = int(np.searchsorted(log.time_s, 3.0))
        d = cal.geometry.plane_u if rr.seed % 2 else cal.geometry.plane_normal
        Y[k:] += (10.0 + 30.0 * rr.options.noise_mm) * d
        moved = dataclasses.replace(log, markers={**log.markers, "SLIDER": Y})
        with pytest.raises(MismatchError) as info:
            estimate(moved, cal, method="ekf", check=False)
        assert 2.9 <= info.value.start_s <= 4.0, (rr.seed, info.value.start_s)


def test_the_mhe_on_two_random_rigs_leaves_gross_outliers_out(random_rigs):
    for rr, cal, log in random_rigs[:2]:
        Y = log.marker("SLIDER").copy()
        tracked = np.flatnonzero(np.isfinite(Y).all(axis=1))
        k = tracked[len(tracked) // 2]
        clean = estimate(log, cal, method="mhe")
        Y[k] += 1e6                                    # a 1 km ghost
        res = estimate(dataclasses.replace(log, markers={**log.markers, "SLIDER": Y}), cal, method="mhe")
        assert res.outlier[k] and res.info["gross_outliers"] == 1, rr.seed
        # one frame fewer of information: theta within a small fraction of the noise-floor error
        # (~1e-4 rad on these rigs; 2e-4 rad would be a degree-sized pull diluted 100x)
        assert np.nanmax(np.abs(res["theta_rad"] - clean["theta_rad"])) < 2e-4, rr.seed
        assert math.isfinite(res.info["innovation_ratio"])


# --- identify: a rig in the wrong length unit -------------------------------------------------------
@pytest.mark.parametrize("factor, words", [(1e-3, "is the trial in metres?"), (1 / 25.4, "is the trial in inches?"),
                                           (1e3, "in mm while it is read as metres?")])
def test_identify_names_the_unit_of_a_rig_off_by_a_unit_factor(tmp_path, factor, words):
    import shutil

    from identification import identify

    shutil.copy("data/sample/rig.toml", tmp_path / "rig.toml")
    for name in ("locked_decay", "slider_decay", "coupled_decay"):
        tr = read_trial(f"data/sample/{name}.c3d")
        write_c3d(_with_markers(tr, lambda Y: Y * factor), tmp_path / f"{name}.c3d")
    with pytest.raises(DataError) as info:
        identify(read_rig(tmp_path / "rig.toml"))
    msg = str(info.value)
    # L / (g / omega^2) is 0.74 on the sample rig; read in the wrong unit it is 1000 or 25.4 times off
    assert msg.startswith(str(tmp_path / "locked_decay.c3d")) and words in msg, msg
    # the equivalent length from the zero crossings, the same in any unit (it is what tells the unit):
    # 427 mm in the small-angle limit, 1 + theta0^2 / 8 = 2 % longer at the 0.4 rad release: 436 mm
    import re

    eq = float(re.search(r"equivalent length ([\d,]+) mm", msg).group(1).replace(",", ""))
    assert 430.0 <= eq <= 442.0, msg


def test_identify_checks_the_length_unit_on_every_random_rig(random_rigs, tmp_path):
    # the check itself (the geometric stage, from the trials' swing frequency) on each drawn rig
    # (L / L_eq 0.5-1.25, any geometry, 60-250 Hz): its own files pass; read as if in metres
    # (every coordinate / 1000) they are named as such
    import shutil
    from pathlib import Path

    from identification.geometric import calibrate_geometry

    for rr, _, log in random_rigs:
        folder = Path(log.source).parent
        rig = read_rig(folder / "rig.toml")
        calibrate_geometry(rig)
        scaled = tmp_path / f"rig{rr.seed}"
        scaled.mkdir()
        shutil.copy(folder / "rig.toml", scaled / "rig.toml")
        for entry in rig.trials:
            write_c3d(_with_markers(entry.trial, lambda Y: Y / 1000.0), scaled / entry.file.name)
        with pytest.raises(DataError, match=r"is the trial in metres\?"):
            calibrate_geometry(read_rig(scaled / "rig.toml"))
            pytest.fail(f"seed {rr.seed}: not refused")


def test_the_build_once_cache_gives_each_random_rig_its_own_model(random_rigs):
    # drawn rigs (geometry, yaw, friction, rates, noise, dropouts; the non-smooth simulator): a
    # cached model must be the one a fresh build gives for that calibration, never another rig's.
    # The same deterministic EKF on the same inputs: equal to the last bit
    from mhe._built import _BUILT

    runs = []
    for _rr, cal, log in random_rigs[:3]:
        _BUILT.clear()
        fresh = estimate(log, cal, method="ekf")["theta_rad"]
        runs.append((cal, log, fresh))
    for cal, log, fresh in runs + runs:          # all three in the cache together, twice over
        np.testing.assert_array_equal(estimate(log, cal, method="ekf")["theta_rad"], fresh)
