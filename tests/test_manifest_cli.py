"""Rig manifests, `inspect` and `simulate`: good input works, bad input gets one clear line."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from mhe.cli import main
from pendulum_rig import DataError, Geometry, paper_preset, read_rig, read_trial


def run_cli(*args):
    """Run the real console entry point in a subprocess (exit code, stdout, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "mhe.cli", *map(str, args)], capture_output=True, text=True)
    return proc.returncode, proc.stdout, proc.stderr


def test_synthetic_rig_reads_back_with_its_truth(short_rig):
    rig = read_rig(short_rig.manifest)
    assert [t.kind for t in rig.trials] == ["locked", "slider", "coupled"]
    assert rig.pendulum_marker == "PEND" and rig.slider_marker == "SLIDER" and rig.known["g"].value == 9.81
    truth = json.loads(short_rig.truth.read_text())
    geom = Geometry.from_dict(truth["geometry"])
    states = pd.read_csv(short_rig.out_dir / "truth" / "coupled_decay_states.csv.gz")
    trial = rig.trials[2].trial
    clean = geom.slider_marker(states["theta_rad"], states["r_m"])
    err = trial.marker("SLIDER") - clean
    ok = np.isfinite(err).all(axis=1)
    # the recorded marker is the forward model plus N(0, 0.15 mm) noise: the sample std of ~1800
    # values is 0.15 mm within 10 %, and the mean within 4 standard errors
    assert np.std(err[ok]) == pytest.approx(0.15, rel=0.1)
    assert abs(np.mean(err[ok])) < 4 * 0.15 / np.sqrt(err[ok].size)
    assert (~ok).sum() > 0  # dropout gaps are there
    gaps = truth["trials"][2]["gaps_s"]["SLIDER"]
    t = trial.time_s
    for a, b in gaps:
        assert np.isnan(trial.marker("SLIDER")[(t >= a) & (t <= b)]).all()
    # the encoder (2 samples per frame) is the true angle quantised to 2 pi / 65536: at the frame
    # times it is within half a count (plus float32 storage, 3e-8 rad at 0.4 rad)
    t_enc, th_enc = rig.encoder_angle(trial)
    np.testing.assert_allclose(t_enc[::2], states["time_s"], atol=1e-9)
    assert np.max(np.abs(th_enc[::2] - states["theta_rad"])) < 0.5 * 2 * np.pi / 65536 + 1e-7
    # the CSV copy holds the same numbers (written to 1e-4 mm)
    csv = read_trial(short_rig.out_dir / "coupled_decay.csv")
    np.testing.assert_allclose(csv.marker("SLIDER"), trial.marker("SLIDER"), atol=2e-3)  # float32 in C3D
    nd = paper_preset().to_nondimensional()
    assert truth["nondimensional"]["alpha"] == pytest.approx(nd.alpha)


def write_manifest(tmp_path, short_rig, text):
    for f in ("locked_decay.c3d", "slider_decay.c3d", "coupled_decay.c3d", "coupled_decay.csv"):
        if not (tmp_path / f).exists():
            shutil.copy(short_rig.out_dir / f, tmp_path / f)
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


GOOD = """name = "bench"
[markers]
pendulum = "PEND"
slider = "SLIDER"
[reference]
channel = "ENCODER"
unit = "rad"
[known]
g = 9.81
alpha = { value = 0.073, std = 0.005 }
[[trial]]
file = "locked_decay.c3d"
kind = "locked"
[[trial]]
file = "coupled_decay.csv"
kind = "coupled"
"""


def test_manifest_schema_and_known(tmp_path, short_rig):
    rig = read_rig(write_manifest(tmp_path, short_rig, GOOD))
    assert rig.known["alpha"].std == 0.005 and rig.known["g"].fixed
    assert rig.encoder_unit == "rad" and rig.csv_length_unit == "mm"


@pytest.mark.parametrize("change,field", [
    (lambda s: s.replace('kind = "coupled"', 'kind = "swing"'), "trial[1].kind"),
    (lambda s: s + 'colour = "red"\n', "colour"),
    (lambda s: s.replace("[markers]", "[markers]\nthird = 'X'"), "[markers] third"),
    (lambda s: s.replace("locked_decay.c3d", "nothere.c3d"), "trial[0].file"),
    (lambda s: s.replace('slider = "SLIDER"', 'slider = "SLYDER"'), "SLYDER"),
    (lambda s: s.replace('channel = "ENCODER"', 'channel = "ENC"'), "ENC"),
    (lambda s: s.replace('unit = "rad"', 'unit = "grad"'), "reference.unit"),
    (lambda s: s.replace("g = 9.81", "gravity = 9.81"), "known.gravity"),
    (lambda s: s.replace("std = 0.005", "std = -1"), "known.alpha.std"),
    (lambda s: s.replace('[[trial]]\nfile = "locked_decay.c3d"\n', '[[trial]]\n'), "trial[0].file"),
    (lambda s: s.replace('name = "bench"', ""), "name"),
    (lambda s: s.replace("[[trial]]", "[[trial]]\nweight = 2", 1), "trial[0].weight"),
    (lambda s: s + "[[", "file"),
])
def test_bad_manifest_names_file_and_field(tmp_path, short_rig, change, field):
    path = write_manifest(tmp_path, short_rig, change(GOOD))
    with pytest.raises(DataError) as err:
        read_rig(path)
    assert field in str(err.value)
    assert str(tmp_path) in str(err.value)  # the file is named (the manifest or the trial)


def test_inspect_prints_the_summary(short_rig, capsys):
    assert main(["inspect", str(short_rig.manifest)]) == 0
    out = capsys.readouterr().out
    for text in ("locked_decay (locked)", "slider_decay (slider)", "PEND", "SLIDER", "ENCODER", "100 Hz",
                 "longest", "gaps"):
        assert text in out
    assert main(["inspect", str(short_rig.out_dir / "coupled_holdout.csv")]) == 0
    assert "coupled_holdout" in capsys.readouterr().out


def test_a_rig_summary_names_the_logs_it_did_not_read(tmp_path, short_rig):
    # found by typing (issue 20): describe_rig took every trial for read, and a rig read with
    # read_logs=False (a batch's) has None for its logs
    from pendulum_rig.summary import describe_rig

    shutil.copy(short_rig.out_dir / "coupled_holdout.csv", tmp_path / "coupled_holdout.csv")
    path = write_manifest(tmp_path, short_rig, GOOD + '[[trial]]\nfile = "coupled_holdout.csv"\nkind = "log"\n')
    text = describe_rig(read_rig(path, read_logs=False))
    assert "trial coupled_holdout (log): " in text and text.rstrip().endswith("(not read)")
    assert "trial locked_decay (locked)" in text


@pytest.mark.parametrize("name,text,field", [
    ("missing.c3d", None, "no such file"),
    ("empty.csv", "", "empty.csv"),
    ("t.csv", "time_s,A_x,A_y,A_z\n0,1,2,3\n0,1,2,3\n", "time_s"),
    ("u.txt", "x", "u.txt"),
    ("allnan.csv", "time_s,A_x,A_y,A_z\n0,,,\n0.01,,,\n", "A"),
])
def test_cli_bad_input_is_one_line_exit_2(tmp_path, name, text, field):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    code, out, err = run_cli("inspect", path)
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err and field in err
    assert err.startswith("pendulum-mhe: error: ")


def test_cli_simulate_writes_rig_and_plots(tmp_path):
    out = tmp_path / "rig"
    code, stdout, stderr = run_cli("simulate", "--preset", "paper", "--out", out, "--plot", "--formats", "c3d",
                                   "--seed", "3", "--noise-mm", "0.1", "--gaps", "2", "--simulator", "smooth")
    assert code == 0, stderr
    assert (out / "truth.json").is_file() and (out / "rig.toml").is_file()
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert pngs == ["coupled_decay.png", "coupled_holdout.png", "locked_decay.png", "slider_decay.png"]
    assert all((out / "plots" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    truth = json.loads((out / "truth.json").read_text())
    assert truth["noise"]["marker_sigma_mm"] == 0.1 and truth["seed"] == 3
    assert "simulate" in truth["command"]
    assert read_rig(out / "rig.toml").name == "synthetic-paper"


def test_cli_simulate_bad_params_writes_nothing(tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text(json.dumps({**paper_preset().to_dict(), "M": -1.0}))
    out = tmp_path / "never"
    code, _, err = run_cli("simulate", "--params", bad, "--out", out)
    assert code == 2 and "p.json: M" in err and "Traceback" not in err
    assert not out.exists()


def test_unknown_options_raise():
    with pytest.raises(SystemExit):
        main(["simulate", "--out", "x", "--frobnicate"])
    from pendulum_rig import SynthOptions
    with pytest.raises(TypeError):
        SynthOptions(rate=100)
