"""The README's two commands and .ci/run stay in step."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## The two commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", section, flags=re.S)


def test_readme_has_two_commands_and_ci_runs_the_test_one():
    commands = readme_commands()
    assert len(commands) == 2
    run_main, run_tests = commands
    assert "pip install ." in run_main and "data/sample" in run_main
    assert "pytest" in run_tests
    ci = (ROOT / ".ci" / "run").read_text()
    assert run_tests.strip() in ci.splitlines()


def test_sample_rig_is_small_and_complete():
    sample = ROOT / "data" / "sample"
    total = sum(p.stat().st_size for p in sample.rglob("*") if p.is_file())
    assert total < 2_000_000
    assert (sample / "rig.toml").is_file() and (sample / "truth.json").is_file()


def test_the_from_python_snippet_runs_and_gives_the_commands_numbers(tmp_path, capsys, monkeypatch):
    # the README's notebook flow, verbatim, on the sample rig: the MHE's RMSE against the encoder
    # is the command's (0.0027 deg in the README's figures; 0.005 leaves room for the machine,
    # and the sample's noise floor is 0.0016 deg of encoder error plus 0.0022 of estimation)
    text = (ROOT / "README.md").read_text()
    section = text.split("## From Python", 1)[1].split("\n## ", 1)[0]
    (snippet,) = re.findall(r"```python\n(.+?)\n```", section, flags=re.S)
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(snippet, "README.md (From Python)", "exec"), scope)
    res, table = scope["res"], scope["table"]
    assert "6001 frames" in res.summary() and list(table["method"]) == ["mhe"]
    assert 0.0015 < float(table["rmse_deg"].iloc[0]) < 0.005
    assert list(scope["frame"].columns[:8]) == ["time_s", "theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s",
                                                "theta_std_rad", "status", "outlier"]
    # and the command's numbers: estimate on the same calibration through the CLI, the same theta
    from mhe.cli import main

    cal = scope["cal"].write_json(tmp_path / "calibration.json")
    out = tmp_path / "estimate.csv"
    assert main(["estimate", "data/sample/coupled_holdout.c3d", "--calibration", str(cal), "--rig",
                 "data/sample/rig.toml", "--out", str(out), "--quiet"]) == 0
    import numpy as np
    import pandas as pd

    cli = pd.read_csv(out)
    # written with 10 significant digits: the same estimate to 1e-9 rad
    np.testing.assert_allclose(cli["theta_rad"], res["theta_rad"], atol=1e-9, rtol=0)
    # `pendulum-mhe identify` is the same call: the same parameters and process-noise level (the
    # same deterministic solves in the same process; JSON keeps 17 digits, 1e-12 leaves rounding)
    from identification import read_calibration

    assert main(["identify", "data/sample/rig.toml", "--out", str(tmp_path / "cli.json"), "--quiet"]) == 0
    by_cli = read_calibration(tmp_path / "cli.json")
    for name, value in scope["cal"].parameters.to_dict().items():
        assert abs(getattr(by_cli.parameters, name) - value) <= 1e-12 * max(1.0, abs(value)), name
    np.testing.assert_allclose(by_cli.process_noise.q, scope["cal"].process_noise.q, rtol=1e-12)


def test_estimate_takes_the_process_noise_from_the_rig_when_the_calibration_has_none(sample_calibration):
    # the five-line notebook flow of identify() + estimate(..., rig=rig): the level is chosen as
    # `identify` chooses it (the same maximum-likelihood search on the same coupled trial)
    import dataclasses

    from mhe import estimate
    from pendulum_rig import read_rig, read_trial

    rig = read_rig(ROOT / "data" / "sample" / "rig.toml")
    bare = dataclasses.replace(sample_calibration, process_noise=None)
    log = read_trial(ROOT / "data" / "sample" / "coupled_holdout.c3d").select(stop_s=3.0)
    res = estimate(log, bare, method="ekf", rig=rig)
    assert res.info["q"] == list(sample_calibration.process_noise.q)
