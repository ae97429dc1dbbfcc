"""The shipped user-model example, data/examples/wobble: a pendulum carrying a wobbling mass (3 DOF).

Its files are what ``pendulum-mhe simulate --model wobble.py --params truth.toml --seed 1`` writes
(checked byte for byte, so the example stays reproducible), and the commands a user runs on it
(``identify``, ``estimate``) recover the truth it was made from.
"""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from mhe.cli import main

EXAMPLE = Path(__file__).resolve().parents[1] / "data" / "examples" / "wobble"


def test_the_example_is_what_its_command_writes(tmp_path):
    for name in ("wobble.py", "truth.toml"):
        shutil.copy(EXAMPLE / name, tmp_path / name)
    truth = json.loads((EXAMPLE / "truth.json").read_text())
    args = truth["command"].split()[1:]
    assert args[:2] == ["simulate", "--model"]
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert main(args + ["--quiet"]) == 0
    finally:
        os.chdir(cwd)
    for name in ("calibration.c3d", "log.c3d", "rig.toml", "wobble.py"):
        assert (tmp_path / "wobble" / name).read_bytes() == (EXAMPLE / name).read_bytes(), name


def test_identify_and_estimate_on_the_example_recover_its_truth(tmp_path):
    from identification import read_user_calibration
    from pendulum_rig import load_model, simulate_user

    cal_path = tmp_path / "calibration.json"
    assert main(["identify", str(EXAMPLE / "rig.toml"), "--out", str(cal_path)]) == 0
    cal = read_user_calibration(cal_path)
    truth = json.loads((EXAMPLE / "truth.json").read_text())
    z = {n: (cal.parameters[n] - truth["parameters"][n]) / cal.std[n] for n in cal.std}
    # six fitted parameters from 10 s of 0.2 mm markers: measured |z| <= 1.8; 4 std has a 6e-5 chance each
    assert max(abs(v) for v in z.values()) < 4, z
    out = tmp_path / "estimate.csv"
    assert main(["estimate", str(EXAMPLE / "log.c3d"), "--calibration", str(cal_path), "--out", str(out)]) == 0
    est = pd.read_csv(out)
    model = load_model(EXAMPLE / "wobble.py")
    x0 = [truth["x0"]["log"][n] for n in model.state_names]
    sim = simulate_user(model, est["time_s"].to_numpy(), x0=x0, parameters=truth["parameters"])
    theta = sim.x[:, model.state_names.index("theta_rad")]
    after = est["time_s"].to_numpy() >= 1.0
    err = est["theta_rad"].to_numpy()[after] - theta[after]
    # theta within 3 of its reported std on at least 95 % of the frames after the first second (measured
    # 0.993), and its RMSE below 0.01 deg (measured 0.0063; the rod marker alone gives 0.046 deg a frame:
    # 0.2 mm at 250 mm; the shipped data are fixed, so the figure is deterministic but for the solver's rounding)
    within = np.mean(np.abs(err) <= 3 * est["theta_rad_std"].to_numpy()[after])
    rmse_deg = float(np.degrees(np.sqrt(np.mean(err**2))))
    assert within >= 0.95 and rmse_deg < 0.01, (within, rmse_deg)
