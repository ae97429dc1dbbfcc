"""Rigs unlike the sample: marker placements, yaw, encoder sign, heavy friction, rates (issue: any rig).

Every rig here is simulated by the non-smooth simulator (true
stick-slip) and written as C3D; seeds are fixed. The checks of a trial's kind
must accept any real marker placement and refuse a truly wrong label; theta
must come out in the encoder's convention at any yaw and either encoder sign;
the classical stage must degrade, not stop, on decays with few extrema.
"""

import json
import math

import numpy as np
import pandas as pd
import pytest

from identification import calibrate_geometry, classical_calibration, identify
from identification._kinds import CURVATURE_T, check_slider_trial, check_swing_trial, path_shape
from mhe import estimate
from mhe.cli import main
from pendulum_rig import (DataError, Geometry, SynthOptions, TrialSpec, paper_preset, read_rig, read_trial,
                          simulate_rig, write_c3d)
from pendulum_rig.manifest import manifest_text
from pendulum_rig.random_rig import random_rig

SHORT = (8.0, 3.0, 8.0, 4.0)


def _simulate(tmp, rr):
    simulate_rig(rr.params, tmp, options=rr.options)
    return read_rig(tmp / "rig.toml"), json.loads((tmp / "truth.json").read_text())


# --- the shape of a marker path --------------------------------------------------------------
def test_path_shape_tells_a_line_from_an_arc_and_from_a_still_marker():
    rng = np.random.default_rng(3)
    t = np.linspace(0, 4, 400)
    noise = lambda: rng.normal(0, 0.5, (t.size, 3))  # noqa: E731
    line = np.column_stack([30 * np.cos(9 * t) * np.exp(-t), 0 * t, 0 * t]) + noise()
    th = 0.3 * np.cos(5 * t)
    arc = np.column_stack([300 * np.sin(th), 0 * t, -300 * np.cos(th)]) + noise()
    still = np.zeros((t.size, 3)) + noise()
    # white noise gives |t| ~ N(0, 1) for a line; a 0.3 rad arc at 300 mm through 0.5 mm noise ~ 100s
    assert path_shape(line)["curvature_t"] < 4
    assert path_shape(arc)["curvature_t"] > 10 * CURVATURE_T
    # travel leaves out the extreme 1 % (4 frames of 400) at either end: noise alone gives 4.65 sigma,
    # under the 10 sigma threshold
    s = path_shape(still)
    assert s["travel_mm"] < 6 * s["noise_mm"]
    check_slider_trial("a.c3d", "S", line)
    check_swing_trial("b.c3d", "locked", "P", arc)
    with pytest.raises(DataError, match=r"b\.c3d: P: .*a straight path \(curvature"):
        check_swing_trial("b.c3d", "coupled", "P", line)
    with pytest.raises(DataError, match=r"a\.c3d: S: .*a curved path"):
        check_slider_trial("a.c3d", "S", arc)
    with pytest.raises(DataError, match=r"does not move: .* mm of travel .* nothing can be fitted"):
        check_slider_trial("a.c3d", "S", still)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_long_slider_trial_that_stops_within_a_second_moves_and_a_long_still_one_does_not(seed):
    # heavy friction stops the slider within its first second; a lab records 90 s at 200 Hz: the
    # motion is 1 % of the frames, which a 1st-99th percentile range left out (refused as still)
    rng = np.random.default_rng(seed)
    t = np.arange(0, 90, 1 / 200)
    amp = 12.0 * np.clip(1 - t / 0.8, 0, None)            # a Coulomb decay: linear envelope, stuck at 0.8 s
    moving = np.column_stack([amp * np.cos(40 * t), 0 * t, 0 * t]) + rng.normal(0, 0.5, (t.size, 3))
    # accepted: 10 frames left out at either end of 24 mm peak to peak still leave over 10 noise std
    assert check_slider_trial("long.c3d", "S", moving)["travel_mm"] > 10 * 0.5
    # noise alone over the same 18,000 frames, 10 left out at either end: 2 z(1 - 10/18000) = 6.5 sigma,
    # under the threshold 10 (a marker that never moves is still refused, however long the trial)
    with pytest.raises(DataError, match=r"does not move"):
        check_slider_trial("still.c3d", "S", rng.normal(0, 0.5, (t.size, 3)))


# --- marker placements are parameters, not reasons to refuse ----------------------------------
@pytest.mark.parametrize("offsets", [(40.0, -30.0, 18.0), (0.0, 57.0, -95.0), (-100.0, 100.0, 100.0)],
                         ids=["other-face-70mm", "57mm", "100mm-either-side"])
def test_any_marker_placement_is_accepted_and_measured(tmp_path, offsets):
    pend_out, slider_out, lateral = offsets
    geom = Geometry(pivot_mm=(-300.0, 640.0, 1500.0), yaw_rad=2.4, pendulum_along_mm=380.0,
                    pendulum_out_of_plane_mm=pend_out, slider_lateral_mm=lateral, slider_out_of_plane_mm=slider_out)
    rr = random_rig(21, durations_s=SHORT, geometry=geom, noise_mm=0.3, rate_hz=100.0)
    rig, truth = _simulate(tmp_path, rr)
    g = calibrate_geometry(rig).geometry
    # straight off the markers, 8 s at 0.3 mm: the slider's offsets within 0.5 mm (as lab vectors:
    # the identification puts the pivot in the pendulum marker's plane, and theta's sign may flip)
    n_t = rr.options.geometry.plane_normal
    out_t = (slider_out - pend_out) * n_t
    out_c = g.slider_out_of_plane_mm * g.plane_normal
    assert np.max(np.abs(out_c - out_t)) < 0.5
    assert np.max(np.abs(g.slider_lateral_mm * g.plane_u - lateral * rr.options.geometry.plane_u)) < 0.5


# --- and a truly wrong kind is still refused --------------------------------------------------
@pytest.fixture(scope="module")
def short_random_rig(tmp_path_factory):
    out = tmp_path_factory.mktemp("wrong_kinds")
    rr = random_rig(22, durations_s=SHORT, noise_mm=0.4, rate_hz=100.0)
    rig, _ = _simulate(out, rr)
    return out, rr


def _relabelled(folder, tmp_path, trials):
    for f, _ in trials:
        src = folder / f.replace("_copy", "_decay")
        if "_copy" in f:          # another recording of that trial (a byte copy would be one listed twice)
            write_c3d(read_trial(src).select(start_s=0.05), tmp_path / f)
        elif src.exists():
            (tmp_path / f).write_bytes(src.read_bytes())
    path = tmp_path / "rig.toml"
    path.write_text(manifest_text(name="r", pendulum_marker="PEND", slider_marker="SLIDER", trials=trials))
    return read_rig(path)


@pytest.mark.parametrize("trials, message", [
    ([("locked_decay.c3d", "locked"), ("slider_decay.c3d", "slider"), ("locked_copy.c3d", "coupled")],
     r"locked_copy\.c3d: SLIDER: expected a slider moving along the swinging rod .* a clamped slider"),
    ([("coupled_decay.c3d", "locked"), ("slider_decay.c3d", "slider")],
     r"coupled_decay\.c3d: SLIDER: expected a slider clamped on the rod .* a moving slider"),
    ([("locked_decay.c3d", "locked"), ("slider_decay.c3d", "coupled")],
     r"slider_decay\.c3d: SLIDER: expected a marker swinging about the pivot on an arc .* a straight path"),
    ([("locked_decay.c3d", "locked"), ("coupled_decay.c3d", "slider")],
     r"coupled_decay\.c3d: SLIDER: expected a slider moving along a straight rod .* a curved path"),
], ids=["locked-as-coupled", "coupled-as-locked", "slider-as-coupled", "coupled-as-slider"])
def test_a_wrong_kind_is_refused_with_its_figures(short_random_rig, tmp_path, trials, message):
    folder, _ = short_random_rig
    rig = _relabelled(folder, tmp_path, trials)
    with pytest.raises(DataError, match=message):
        calibrate_geometry(rig)


def test_a_slider_trial_labelled_locked_is_refused(short_random_rig, tmp_path):
    # a lab records every marker in every trial: the pendulum hangs still while the slider
    # runs on the horizontal rod
    folder, rr = short_random_rig
    tr = read_trial(folder / "slider_decay.c3d")
    rng = np.random.default_rng(5)
    still = np.asarray(rr.options.geometry.pendulum_marker([0.0]))[0] + rng.normal(0, 0.4, (tr.n_frames, 3))
    from pendulum_rig import Trial

    both = Trial(time_s=tr.time_s, markers={**tr.markers, "PEND": still}, rate_hz=tr.rate_hz, name=tr.name)
    write_c3d(both, tmp_path / "slider_decay.c3d")
    for f in ("locked_decay.c3d", "coupled_decay.c3d"):
        (tmp_path / f).write_bytes((folder / f).read_bytes())
    path = tmp_path / "rig.toml"
    path.write_text(manifest_text(name="r", pendulum_marker="PEND", slider_marker="SLIDER",
                                  trials=[("locked_decay.c3d", "locked"), ("slider_decay.c3d", "locked")]))
    with pytest.raises(DataError, match=r"slider_decay\.c3d: PEND: expected a marker swinging .* does not move"):
        calibrate_geometry(read_rig(path))


def test_a_slider_that_never_moves_is_the_one_error(tmp_path):
    # nothing can be fitted from a slider trial whose slider stays at rest
    trials = (TrialSpec("locked_decay", "locked", 6.0, theta0_rad=0.4),
              TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=0.0),
              TrialSpec("coupled_decay", "coupled", 6.0, theta0_rad=0.4, r0_offset_mm=3.0))
    simulate_rig(paper_preset(), tmp_path, options=SynthOptions(trials=trials, formats=("c3d",), seed=1))
    with pytest.raises(DataError, match=r"slider_decay\.c3d: SLIDER: .*does not move.*nothing can be fitted"):
        calibrate_geometry(read_rig(tmp_path / "rig.toml"))


# --- theta's sign and zero: the encoder's, at any yaw ----------------------------------------
@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 140.0, 250.0])
@pytest.mark.parametrize("encoder_sign", [1, -1])
def test_theta_follows_the_encoder_at_any_yaw(tmp_path, yaw_deg, encoder_sign):
    rr = random_rig(30 + int(yaw_deg), durations_s=SHORT, encoder_sign=encoder_sign, encoder_offset_rad=0.03,
                    geometry=Geometry(pivot_mm=(100.0, -50.0, 1300.0), yaw_rad=math.radians(yaw_deg),
                                      pendulum_along_mm=400.0, slider_lateral_mm=25.0, slider_out_of_plane_mm=-40.0),
                    noise_mm=0.2, rate_hz=100.0)
    rig, truth = _simulate(tmp_path, rr)
    cal = classical_calibration(rig)      # the geometric calibration inside: sign and offset
    states = pd.read_csv(tmp_path / "truth" / "coupled_holdout_states.csv.gz")
    encoder_convention = encoder_sign * states["theta_rad"].to_numpy() + 0.03
    res = estimate(read_trial(tmp_path / "coupled_holdout.c3d"), cal, method="geometric", rig=rig)
    err = np.degrees(res["theta_rad"] - encoder_convention)
    # the geometric angle through 0.2 mm noise at ~0.4 m: ~0.03 deg RMS; a wrong sign is ~30 deg
    assert np.sqrt(np.nanmean(err**2)) < 0.1
    # and the convention is written down: theta grows by a right-hand rotation about axis_lab
    axis_true = np.cross(rr.options.geometry.plane_u, [0, 0, 1])
    conv = cal.theta_convention()
    assert np.allclose(conv["axis_lab"], encoder_sign * axis_true, atol=1e-3)
    assert conv["offset_rad"] == pytest.approx(0.03, abs=2e-4)
    assert cal.to_dict()["theta_convention"]["axis_lab"] == conv["axis_lab"]


def test_without_an_encoder_theta_follows_the_stated_lab_convention(tmp_path):
    rr = random_rig(31, durations_s=SHORT, noise_mm=0.2, rate_hz=100.0,
                    geometry=Geometry(pivot_mm=(0.0, 0.0, 1300.0), yaw_rad=math.radians(140.0),
                                      pendulum_along_mm=400.0, slider_lateral_mm=20.0))
    simulate_rig(rr.params, tmp_path, options=rr.options)
    text = (tmp_path / "rig.toml").read_text()
    (tmp_path / "rig.toml").write_text(text.replace('[reference]\nchannel = "ENCODER"\nunit = "rad"\n', ""))
    rig = read_rig(tmp_path / "rig.toml")
    assert rig.encoder_channel is None
    cal = classical_calibration(rig)
    conv = cal.theta_convention()
    u = np.asarray(conv["plane_u"])
    assert u[0] > 0 and conv["offset_rad"] == 0.0          # the lab convention: plane_u along +X
    states = pd.read_csv(tmp_path / "truth" / "coupled_holdout_states.csv.gz")
    res = estimate(read_trial(tmp_path / "coupled_holdout.c3d"), cal, method="geometric", rig=rig)
    # the same physical rotation: theta times its axis, either way round
    axis_true = np.cross(rr.options.geometry.plane_u, [0, 0, 1])
    flip = float(np.dot(conv["axis_lab"], axis_true))
    assert abs(abs(flip) - 1) < 1e-3 and flip < 0           # yaw 140: the lab convention turns theta round
    err = np.degrees(res["theta_rad"] - flip * states["theta_rad"].to_numpy())
    assert np.sqrt(np.nanmean(err**2)) < 0.1


def test_estimate_applies_the_encoder_convention_without_the_rig_or_the_channel(tmp_path):
    rr = random_rig(32, durations_s=SHORT, encoder_sign=-1, encoder_offset_rad=-0.02, noise_mm=0.2, rate_hz=100.0,
                    geometry=Geometry(pivot_mm=(0.0, 0.0, 1300.0), yaw_rad=0.3, pendulum_along_mm=400.0))
    rig, _ = _simulate(tmp_path, rr)
    cal_path = classical_calibration(rig).write_json(tmp_path / "calibration.json")
    log = read_trial(tmp_path / "coupled_holdout.c3d").select(analogs=[])   # a log without the encoder
    write_c3d(log, tmp_path / "log.c3d")
    out = tmp_path / "estimate.csv"
    assert main(["estimate", str(tmp_path / "log.c3d"), "--calibration", str(cal_path), "--out", str(out),
                 "--method", "geometric", "--quiet"]) == 0
    states = pd.read_csv(tmp_path / "truth" / "coupled_holdout_states.csv.gz")
    est = pd.read_csv(out)
    err = np.degrees(est["theta_rad"].to_numpy() - (-states["theta_rad"].to_numpy() - 0.02))
    assert np.sqrt(np.nanmean(err**2)) < 0.1


# --- the classical stage degrades, the joint fit does the work --------------------------------
def test_heavy_friction_at_60_hz_identifies_with_a_fallback(tmp_path):
    # the case: Coulomb 0.10, 60 Hz, 0.5 mm: the slider on the horizontal rod sticks after
    # a few swings, too few extrema for its backbone
    phys = paper_preset().replace(mu=0.10)
    trials = (TrialSpec("locked_decay", "locked", 20.0, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", 3.0, r0_offset_mm=6.0),
              TrialSpec("coupled_decay", "coupled", 20.0, theta0_rad=0.5, r0_offset_mm=6.0))
    simulate_rig(phys, tmp_path, options=SynthOptions(trials=trials, rate_hz=60.0, noise_mm=0.5, seed=4,
                                                       formats=("c3d",)))
    rig = read_rig(tmp_path / "rig.toml")
    lines = []
    cal = identify(rig, progress=lines.append, process_noise=False)
    notes = [ln for ln in lines if "fell back" in ln]
    assert len(notes) == 1 and "slider_decay.c3d" in notes[0] and "mu from their linear decrement" in notes[0]
    nd = phys.to_nondimensional()
    # the identification issue's tolerances, and the truth within 3 reported std
    for name, rel in (("mu", 0.20), ("omega_s", 1e-3), ("delta2", 0.25)):
        got, true = getattr(cal.parameters, name), getattr(nd, name)
        assert abs(got / true - 1) < rel, name
        assert abs(got - true) < 3 * cal.std[name], name


@pytest.mark.parametrize("rate_hz, noise_mm, locked_s", [(50.0, 1.0, 4.0), (500.0, 0.3, 3.0)],
                         ids=["50Hz-1mm", "500Hz-short-locked"])
def test_the_classical_stage_degrades_at_extreme_rates_noise_and_lengths(tmp_path, rate_hz, noise_mm, locked_s):
    trials = (TrialSpec("locked_decay", "locked", locked_s, theta0_rad=0.4),
              TrialSpec("slider_decay", "slider", 1.5, r0_offset_mm=8.0),
              TrialSpec("coupled_decay", "coupled", 4.0, theta0_rad=0.4, r0_offset_mm=4.0))
    simulate_rig(paper_preset(), tmp_path, options=SynthOptions(trials=trials, rate_hz=rate_hz, noise_mm=noise_mm,
                                                                 seed=6, formats=("c3d",)))
    cal = classical_calibration(read_rig(tmp_path / "rig.toml"))
    nd = paper_preset().to_nondimensional()
    # a starting point for the joint fit, not a result: omega_s within 1 %, Omega_r within 5 %
    assert abs(cal.parameters.omega_s / nd.omega_s - 1) < 0.01
    assert abs(cal.derived["Omega_r"] / nd.Omega_r - 1) < 0.05


# --- the smoothed model's bias, estimated by refitting the non-smooth simulator ----------------
def test_the_bias_correction_removes_most_of_the_smoothing_bias(tmp_path):
    # noise-free, gap-free stick-slip data (the non-smooth simulator) of a heavy-friction rig: what
    # remains of the error is the smoothed model's bias, which the correction estimates by fitting
    # the same NLP to the non-smooth simulator's motion at the fitted parameters
    phys = paper_preset().replace(mu=0.10)
    trials = (TrialSpec("locked_decay", "locked", 10.0, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", 3.0, r0_offset_mm=12.0),
              TrialSpec("coupled_decay", "coupled", 15.0, theta0_rad=0.5, r0_offset_mm=6.0))
    simulate_rig(phys, tmp_path, options=SynthOptions(trials=trials, noise_mm=0.0, gaps_per_marker=0,
                                                       encoder_counts=0, formats=("c3d",)))
    cal = identify(read_rig(tmp_path / "rig.toml"), process_noise=False)
    nd = phys.to_nondimensional()
    bias = cal.fit.details["bias"]
    for name in ("alpha", "delta1", "delta2", "eta", "mu"):
        corrected, true = getattr(cal.parameters, name), getattr(nd, name)
        smoothed = corrected + bias[name]        # the smoothed model's own fit
        # measured: the smoothed fit is off by 1.8e-3 (mu, delta1) to 1.8e-2 (delta2) relative,
        # the corrected values by 1e-5 to 6e-4: a factor 20 to 500 closer
        assert abs(corrected - true) < 0.1 * abs(smoothed - true), (name, corrected, smoothed, true)
        # and the std counts what may be left (half the bias)
        assert abs(corrected - true) < 3 * cal.std[name], name
