"""Logs in the rig manifest (issue 10, step 1): ``kind = "log"`` trials are recordings to estimate;
identification leaves them out, ``inspect`` lists them, and they are checked like any trial."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from identification import calibrate_geometry, identify
from identification.identify import build_problem
from mhe.cli import main
from pendulum_rig import DataError, read_rig, read_trial, simulate_rig
from pendulum_rig.random_rig import random_rig

ROOT = Path(__file__).resolve().parents[1]
LOG = '\n[[trial]]\nfile = "{file}"\nkind = "log"\n'


def _with_logs(folder: Path, *files: str) -> Path:
    manifest = folder / "rig.toml"
    manifest.write_text(manifest.read_text() + "".join(LOG.format(file=f) for f in files))
    return manifest


@pytest.fixture(scope="module")
def sample_with_a_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sample_log")
    shutil.copytree(ROOT / "data" / "sample", folder, dirs_exist_ok=True)
    return _with_logs(folder, "coupled_holdout.c3d")


def test_a_log_is_read_listed_and_left_out_of_identification(sample_with_a_log, capsys):
    rig = read_rig(sample_with_a_log)
    plain = read_rig(ROOT / "data" / "sample" / "rig.toml")
    assert [e.file.name for e in rig.logs] == ["coupled_holdout.c3d"]
    assert [e.file.name for e in rig.calibration_rig().trials] == [e.file.name for e in plain.trials]
    # identification sees the calibration trials only: the joint fit's problem is the same size
    # and its trials the same (the known answer: the rig without its log)
    with_log, without = build_problem(rig), build_problem(plain)
    assert (with_log.nV, with_log.ng, with_log.n_residuals) == (without.nV, without.ng, without.n_residuals)
    assert main(["inspect", str(sample_with_a_log)]) == 0
    out = capsys.readouterr().out
    assert "trials: 3 calibration, 1 logs" in out and "coupled_holdout (log)" in out


def test_identify_of_a_rig_with_logs_is_the_identify_of_the_rig_without(sample_with_a_log):
    # the same deterministic solves on the same trials: equal to the last digit
    a = identify(read_rig(sample_with_a_log), method="classical", process_noise=False)
    b = identify(read_rig(ROOT / "data" / "sample" / "rig.toml"), method="classical", process_noise=False)
    assert a.parameters == b.parameters and "coupled_holdout.c3d" not in " ".join(a.fit.trials)


def test_a_log_needs_the_slider_marker_and_is_checked_like_any_trial(tmp_path):
    shutil.copytree(ROOT / "data" / "sample", tmp_path, dirs_exist_ok=True)
    manifest = _with_logs(tmp_path, "missing.c3d")
    with pytest.raises(DataError, match=r"trial\[3\]\.file.*no such file"):
        read_rig(manifest)
    manifest.write_text(manifest.read_text().replace('slider = "SLIDER"', 'slider = "NOPE"'))
    with pytest.raises(DataError, match="NOPE"):
        read_rig(manifest)


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_randomised_rigs_with_logs_calibrate_as_without(seed, tmp_path):
    # drawn geometry, yaw, friction, rates, noise and dropouts (the non-smooth simulator): the
    # held-out log listed as a log changes nothing identification reads, and it keeps its frames
    rr = random_rig(seed, durations_s=(2.0, 1.0, 4.0, 6.0))
    simulate_rig(rr.params, tmp_path, options=rr.options)
    plain = read_rig(tmp_path / "rig.toml")
    rig = read_rig(_with_logs(tmp_path, "coupled_holdout.c3d"))
    (log,) = rig.logs
    alone = read_trial(tmp_path / "coupled_holdout.c3d")
    np.testing.assert_array_equal(log.trial.marker(rig.slider_marker), alone.marker(rig.slider_marker))
    # the geometric calibration (a public verb) leaves the log out by itself, encoder alignment too
    a, b = calibrate_geometry(rig), calibrate_geometry(plain)
    assert a.geometry == b.geometry and a.L_m == b.L_m and a.marker_sigma_mm == b.marker_sigma_mm
    assert a.encoder == b.encoder
