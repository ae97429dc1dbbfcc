"""Estimation on a user-model rig (issue 24, step E): the process-noise levels ``identify`` chooses,
``mhe.estimate_user`` against the simulated truth (MHE, smoother, EKF, UKF), ``pendulum-mhe estimate`` on a user
calibration end to end, and the one-line errors. The wobbler of tests/test_user_rig.py through ``simulate --model
--seed 0`` (10 s at 100 Hz, 0.2 mm marker noise, no process noise) and ``identify``."""

import contextlib
import dataclasses
import io
import json
import math

import numpy as np
import pandas as pd
import pytest

from identification import read_user_calibration
from identification.user_calibration import file_sha256
from identification.user_noise import USER_Q_BOUNDS, USER_RULE
from mhe import estimate_user
from mhe.cli import main
from pendulum_rig import DataError, load_model, read_trial, simulate_user, write_csv

from test_user_rig import SHAKEN, TRUTH, WOBBLE

#: Frames of the first second, left out of the accuracy (the prior's transient).
SKIP = 100


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """simulate --model, identify (its printed lines kept), the log's truth re-simulated exactly as simulate did."""
    root = tmp_path_factory.mktemp("user_estimate")
    (root / "wobble.py").write_text(WOBBLE)
    (root / "truth.toml").write_text("".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
    out = root / "rig"
    assert main(["simulate", "--model", str(root / "wobble.py"), "--params", str(root / "truth.toml"),
                 "--out", str(out), "--seed", "0", "--quiet"]) == 0
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["identify", str(out / "rig.toml"), "--out", str(out / "calibration.json")]) == 0
    truth = json.loads((out / "truth.json").read_text())
    model = load_model(out / "wobble.py")
    t = np.arange(0.0, 10.0, 1.0 / truth["rate_hz"])
    x0 = np.array([truth["x0"]["log"][n] for n in model.state_names])
    X = simulate_user(model, t, x0=x0, parameters=truth["parameters"]).x
    return out, read_user_calibration(out / "calibration.json"), model, X, printed.getvalue()


def _rmse(res, X, i=0):
    return float(np.sqrt(np.mean((res.x[SKIP:, i] - X[SKIP:, i]) ** 2)))


def test_identify_chooses_a_process_noise_level_per_coordinate(case):
    out, cal, model, _, printed = case
    assert cal.process_q_rule == USER_RULE and set(cal.process_q) == {"theta", "a", "b"}
    for c in model.state_coordinates:
        q = cal.process_q[c.name]
        lo, hi = USER_Q_BOUNDS[0] * c.scale, USER_Q_BOUNDS[1] * c.scale
        assert math.isfinite(q) and lo * (1 - 1e-9) <= q <= hi * (1 + 1e-9), (c.name, q)
    print("process_q", cal.process_q)
    assert "process noise (" in printed and "q_theta = " in printed and "rad s^-1.5" in printed


@pytest.fixture(scope="module")
def runs(case):
    out, cal, _, _, _ = case
    return {m: estimate_user(out / "log.c3d", cal, method=m, progress=False) for m in ("mhe", "smoother", "ekf", "ukf")}


def test_the_mhe_tracks_the_truth_as_well_as_the_smoother(case, runs):
    _, _, model, X, _ = case
    mhe, sm = runs["mhe"], runs["smoother"]
    assert mhe.state_names == model.state_names == ("theta_rad", "theta_dot_rad_s", "a_m", "a_dot_m_s", "b_m",
                                                    "b_dot_m_s")
    r_mhe, r_sm = _rmse(mhe, X), _rmse(sm, X)
    z = (mhe.x[SKIP:, 0] - X[SKIP:, 0]) / mhe.x_std[SKIP:, 0]
    cover = float(np.mean(np.abs(z) < 3))
    print("rmse mhe", r_mhe, "smoother", r_sm, "ratio", r_mhe / r_sm, "cover", cover)
    # the MHE filters (the estimate at each window's end), the smoother uses the whole log: theta's RMSE after
    # the first second measured 5.30e-5 rad against 3.80e-5 rad (1.39x), bound 1.5x; its std honest: within 3
    # std on 100 % of those frames (Gaussian 99.7 %), bound 95 %
    assert r_mhe <= 1.5 * r_sm
    assert cover >= 0.95


def test_the_ekf_and_the_ukf_track_the_truth(case, runs):
    _, _, _, X, _ = case
    r = {m: _rmse(runs[m], X) for m in runs}
    ekf, ukf = runs["ekf"], runs["ukf"]
    gap = float(np.max(np.abs(ekf.x[SKIP:] - ukf.x[SKIP:]) / ekf.x_std[SKIP:]))
    cover = {m: float(np.mean(np.abs((runs[m].x[SKIP:, 0] - X[SKIP:, 0]) / runs[m].x_std[SKIP:, 0]) < 3))
             for m in ("ekf", "ukf")}
    print("rmse", r, "ekf-ukf", gap, "cover", cover)
    # filters all three, on the same model and noise: the EKF and the UKF within 1.25x the MHE's theta RMSE
    # (measured 1.065x, 1.067x: the MHE's window relinearises, the filters do not), within 3 std on >= 95 %
    # of frames (measured 100 %); the EKF and the UKF one another's to 0.5 std after the first second
    # (a mildly nonlinear model at a 1e-4 rad error: measured 0.107 std)
    assert r["ekf"] <= 1.25 * r["mhe"] and r["ukf"] <= 1.25 * r["mhe"]
    assert min(cover.values()) >= 0.95
    assert gap < 0.5


def test_estimate_on_a_user_calibration_writes_the_models_states(case, runs, tmp_path, capsys):
    out, _, model, _, _ = case
    csv = tmp_path / "estimate.csv"
    assert main(["estimate", str(out / "log.c3d"), "--calibration", str(out / "calibration.json"),
                 "--rig", str(out / "rig.toml"), "--out", str(csv), "--method", "mhe"]) == 0
    assert f"wrote {csv}" in capsys.readouterr().out
    df = pd.read_csv(csv)
    assert list(df.columns) == ["time_s", *model.state_names, *(f"{n}_std" for n in model.state_names), "status"]
    assert len(df) == 1000 and df["status"].notna().all()
    print("status", df["status"].value_counts().to_dict())
    # the command is the library call (the MHE deterministic; written with 17 digits): to 1e-12
    np.testing.assert_allclose(df["theta_rad"], runs["mhe"].x[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(df["theta_rad_std"], runs["mhe"].x_std[:, 0], rtol=1e-12)
    # the EKF through the command too, without --rig, a horizon ignored by it
    assert main(["estimate", str(out / "log.c3d"), "--calibration", str(out / "calibration.json"),
                 "--out", str(tmp_path / "ekf.csv"), "--method", "ekf", "--quiet"]) == 0
    np.testing.assert_allclose(pd.read_csv(tmp_path / "ekf.csv")["theta_rad"], runs["ekf"].x[:, 0], atol=1e-12)


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("pendulum-mhe: error:") and "\n" not in err, err
    return err


def test_estimate_refuses_what_does_not_apply_in_one_line(case, tmp_path, capsys):
    out, cal, model, _, _ = case
    base = ["estimate", str(out / "log.c3d"), "--calibration", str(out / "calibration.json")]
    for extra, said in ((["--marker", "mass"], "--marker"), (["--report", str(tmp_path / "rep")], "--report"),
                        (["--estimate-params", "k"], "--estimate-params"), (["--method", "geometric"], "--method")):
        assert main([*base, "--out", str(tmp_path / "e.csv"), *extra]) == 2, extra
        assert said in _one_line(capsys)
    assert main([*base, "--out", str(tmp_path / "e.mot")]) == 2
    assert "'.csv'" in _one_line(capsys)
    assert not any(tmp_path.iterdir())
    # a user calibration without a process-noise level (and no --rig to choose one)
    noq = out / "noq.json"
    dataclasses.replace(cal, process_q=None, process_q_rule="").write_json(noq)
    assert read_user_calibration(noq).process_q is None
    assert main(["estimate", str(out / "log.c3d"), "--calibration", str(noq), "--out", str(tmp_path / "e.csv")]) == 2
    assert "process_q" in _one_line(capsys)
    with pytest.raises(DataError, match="process_q"):
        estimate_user(out / "log.c3d", noq, method="ekf")
    # a log without one of the model's markers: the file and the marker named
    log = read_trial(out / "log.c3d")
    short = write_csv(log.with_markers(["mass"]), tmp_path / "short.csv")
    with pytest.raises(DataError) as e:
        estimate_user(short, cal, method="ekf")
    assert "short.csv" in str(e.value) and "'rod'" in str(e.value) and "\n" not in str(e.value)
    assert main([*base[:1], str(short), *base[2:], "--out", str(tmp_path / "e.csv")]) == 2
    assert "'rod'" in _one_line(capsys)
    assert not (tmp_path / "e.csv").exists()


def test_a_model_with_known_inputs_is_refused(case, tmp_path):
    _, cal, _, _, _ = case
    (tmp_path / "shaken.py").write_text(SHAKEN)
    shaken = dataclasses.replace(cal, model_file=tmp_path / "shaken.py", model="shaken",
                                 model_sha256=file_sha256(tmp_path / "shaken.py"))
    with pytest.raises(DataError, match="known inputs: next step") as e:
        estimate_user(tmp_path / "log.c3d", shaken, method="ekf")
    assert "\n" not in str(e.value)


def test_the_process_noise_is_read_back_and_an_older_file_without_it_reads(case, tmp_path):
    out, cal, _, _, _ = case
    d = json.loads((out / "calibration.json").read_text())
    assert d["schema"] == "pendulum-mhe/user-calibration/1" and d["process_q"] == cal.process_q
    old = {k: v for k, v in d.items() if k not in ("process_q", "process_q_rule")}
    old["model_file"] = str(out / d["model_file"])
    (tmp_path / "old.json").write_text(json.dumps(old))
    got = read_user_calibration(tmp_path / "old.json")
    assert got.process_q is None and got.process_q_rule == "" and got.parameters == cal.parameters
    (tmp_path / "bad.json").write_text(json.dumps({**old, "process_q": {"theta": -1.0, "a": 1e-3, "b": 1e-3}}))
    with pytest.raises(DataError, match="process_q") as e:
        read_user_calibration(tmp_path / "bad.json")
    assert "\n" not in str(e.value)
    # without a level, a rig's calibration trials choose it: the same search as identify's, the same levels
    res = estimate_user(out / "log.c3d", tmp_path / "old.json", method="ekf", rig=out / "rig.toml", progress=False)
    np.testing.assert_allclose(res.info["q"], [cal.process_q[n] for n in ("theta", "a", "b")], rtol=1e-12)
