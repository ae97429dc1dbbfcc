"""A user-model rig on disk (issue 24, step D): ``simulate --model`` -> ``inspect`` -> ``identify`` -> the user
calibration read back, through ``mhe.cli.main``; the manifest's and the calibration's one-line errors; the known
inputs of a trial from a CSV column. Seeded throughout (simulate --seed 0: 10 s at 100 Hz, 0.2 mm noise)."""

import json
import shutil
import textwrap

import numpy as np
import pytest

from identification import UserCalibration, read_calibration, read_user_calibration, user_trial
from mhe.cli import main
from pendulum_rig import DataError, Trial, manifest_kind, read_rig, read_user_rig, write_csv

#: tests/test_user_fit.py's 3-DOF wobbler (a pendulum carrying a mass on a 2-D spring, two markers) as a file.
WOBBLE = '''\
import casadi as ca
from pendulum_rig import Coordinate, Parameter, UserModel

GUESS = dict(I=0.05, MRc=0.3, m=0.2, l=0.4, k=60.0, g=9.81, c=0.2, c_theta=0.01)


def kinetic(s):
    return 0.5 * s.I * s.theta_dot**2 + 0.5 * s.m * ((s.a_dot - s.b * s.theta_dot)**2
                                                      + (s.b_dot + (s.l + s.a) * s.theta_dot)**2)


def potential(s):
    y = -(s.l + s.a) * ca.cos(s.theta) + s.b * ca.sin(s.theta)
    return -s.MRc * s.g * ca.cos(s.theta) + s.m * s.g * y + 0.5 * s.k * (s.a**2 + s.b**2)


def e_r(s):
    return ca.vertcat(ca.sin(s.theta), 0, -ca.cos(s.theta))


def position(s):
    return 1000 * ((s.l + s.a) * e_r(s) + s.b * ca.vertcat(ca.cos(s.theta), 0, ca.sin(s.theta)))


MODEL = UserModel(
    name="wobbler",
    coordinates=(Coordinate("theta", unit="rad", rigid=True, scale=0.1),
                 Coordinate("a", unit="m", scale=1e-3), Coordinate("b", unit="m", scale=1e-3)),
    parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3), fitted=n not in ("m", "g"))
                     for n, v in GUESS.items()),
    kinetic=kinetic, potential=potential, markers={"mass": position, "rod": lambda s: 250 * e_r(s)},
    dissipation=lambda s: 0.5 * s.c * (s.a_dot**2 + s.b_dot**2) + 0.5 * s.c_theta * s.theta_dot**2)
'''
#: The truth simulated: the fitted parameters 5-20 % off the model file's guesses (which the fit starts from).
TRUTH = dict(I=0.055, MRc=0.28, l=0.42, k=70.0, c=0.25, c_theta=0.012)
#: A mass on a spring and a damper to a base moved by a known input (a shaker), its marker along x.
SHAKEN = '''\
import casadi as ca
from pendulum_rig import Coordinate, Input, Parameter, UserModel

MODEL = UserModel(
    name="shaken",
    coordinates=(Coordinate("x", unit="m", rigid=True, scale=1e-2),),
    parameters=(Parameter("m", unit="kg", guess=1.0, bounds=(0.1, 10.0), fitted=False),
                Parameter("k", unit="N/m", guess=40.0, bounds=(1.0, 1e3)),
                Parameter("c", unit="N s/m", guess=0.5, bounds=(0.0, 10.0))),
    inputs=(Input("base", unit="m", column="shaker_mm"),),
    kinetic=lambda s: 0.5 * s.m * s.x_dot**2,
    potential=lambda s: 0.5 * s.k * (s.x - s.base)**2,
    dissipation=lambda s: 0.5 * s.c * (s.x_dot - s.base_dot)**2,
    markers={"bob": lambda s: ca.vertcat(1000 * s.x, 0, 0)})
'''


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    """simulate --model, then identify: the folder, the outputs of both."""
    root = tmp_path_factory.mktemp("user_rig")
    (root / "wobble.py").write_text(WOBBLE)
    (root / "truth.toml").write_text("".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
    out = root / "rig"
    assert main(["simulate", "--model", str(root / "wobble.py"), "--params", str(root / "truth.toml"),
                 "--out", str(out), "--seed", "0", "--quiet"]) == 0
    assert main(["identify", str(out / "rig.toml"), "--out", str(out / "calibration.json"), "--quiet"]) == 0
    return out


def test_simulate_writes_a_user_model_rig(rig_dir):
    assert sorted(p.name for p in rig_dir.iterdir()) == ["calibration.c3d", "calibration.json", "log.c3d",
                                                         "rig.toml", "truth.json", "wobble.py"]
    truth = json.loads((rig_dir / "truth.json").read_text())
    assert truth["parameters"] == dict(m=0.2, g=9.81, **TRUTH)
    assert truth["seed"] == 0 and truth["noise_mm"] == 0.2 and set(truth["x0"]) == {"calibration", "log"}
    assert manifest_kind(rig_dir / "rig.toml") == "user"
    rig = read_user_rig(rig_dir / "rig.toml")
    assert rig.name == "wobbler" and rig.model.name == "wobbler" and rig.model_file == rig_dir / "wobble.py"
    assert [e.kind for e in rig.trials] == ["calibration", "log"]
    assert rig.trials[0].trial.n_frames == 1000 and rig.trials[0].trial.rate_hz == pytest.approx(100.0)


def test_inspect_prints_the_model_and_its_trials(rig_dir, capsys):
    assert main(["inspect", str(rig_dir / "rig.toml")]) == 0
    out = capsys.readouterr().out
    for text in ("user-model rig wobbler", "theta [rad] rigid", "a [m]", "m        0.2", "(fixed)",
                 "markers: mass, rod", "inputs: none", "trials: 1 calibration, 1 log\n", "frames 1000 at 100 Hz"):
        assert text in out, text


def test_identify_finds_the_simulated_parameters(rig_dir):
    cal = read_user_calibration(rig_dir / "calibration.json")
    assert cal.fitted == tuple(TRUTH) and cal.model == "wobbler" and cal.status == "Solve_Succeeded"
    assert cal.warnings == ()
    z = {n: (cal.parameters[n] - TRUTH[n]) / cal.std[n] for n in TRUTH}
    # an unbiased fit (no Coulomb term to smooth, RK4 at the auto sub-steps ~1e-6 relative, far below the
    # noise's std): within 5 std, 5.7e-7 of chance per parameter. Measured z: I -0.47, MRc -0.45, l 0.21,
    # k -0.66, c 2.31, c_theta -0.67
    assert all(abs(v) < 5 for v in z.values()), z
    for n in TRUTH:
        low, high = cal.interval_95[n]
        assert low < cal.parameters[n] < high
    # the noise per coordinate from 1000 samples: relative sampling error 1 / sqrt(2000) = 2.2 %; bound 15 %
    # (measured 0.197-0.206 mm)
    assert all(abs(s - 0.2) < 0.03 for s in cal.marker_sigma_mm.values()), cal.marker_sigma_mm
    assert cal.model_file == rig_dir / "wobble.py"


def _fields(cal):
    return {k: getattr(cal, k) for k in UserCalibration.__dataclass_fields__ if k not in ("_", "covariance")}


def test_the_user_calibration_round_trips_exactly(rig_dir, tmp_path):
    path = rig_dir / "calibration.json"
    cal = read_user_calibration(path)
    again = tmp_path / "sub" / "cal.json"
    again.parent.mkdir()
    cal.write_json(again)
    back = read_user_calibration(again)
    assert _fields(back) == _fields(cal)                      # floats bit for bit (JSON's repr round trip)
    assert back.covariance[0] == cal.covariance[0]
    assert np.array_equal(back.covariance[1], cal.covariance[1])
    written = json.loads(again.read_text())["model_file"]          # relative to the JSON's folder
    assert not written.startswith("/") and (again.parent / written).resolve() == (rig_dir / "wobble.py").resolve()
    same = rig_dir / "again.json"                                # next to the original: the very same text
    try:
        cal.write_json(same)
        assert same.read_text() == path.read_text()
    finally:
        same.unlink()


def test_a_changed_model_file_is_refused(rig_dir, tmp_path):
    copy = tmp_path / "rig"
    shutil.copytree(rig_dir, copy)
    with open(copy / "wobble.py", "a") as f:
        f.write("# edited\n")
    with pytest.raises(DataError) as e:
        read_user_calibration(copy / "calibration.json")
    assert e.value.field == "model_sha256" and "changed since" in str(e.value) and "\n" not in str(e.value)
    assert read_user_calibration(copy / "calibration.json", check_model=False).parameters["k"] > 0
    (copy / "wobble.py").unlink()
    with pytest.raises(DataError, match="model_file"):
        read_user_calibration(copy / "calibration.json")


def test_each_calibration_and_manifest_kind_refuses_the_other(rig_dir, tmp_path):
    with pytest.raises(DataError) as e:
        read_rig(rig_dir / "rig.toml")
    assert e.value.field == "[model]" and "user-model rig" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DataError) as e:
        read_calibration(rig_dir / "calibration.json")
    assert e.value.field == "kind" and "read_user_calibration" in str(e.value) and "\n" not in str(e.value)
    rig_cal = tmp_path / "calibration.json"
    rig_cal.write_text(json.dumps({"schema": "pendulum-mhe/calibration/1", "rig": "bench", "method": "shooting"}))
    with pytest.raises(DataError) as e:
        read_user_calibration(rig_cal)
    assert e.value.field == "kind" and "read_calibration" in str(e.value) and "\n" not in str(e.value)


def test_estimate_refuses_a_user_model_rig_with_a_built_in_calibration(rig_dir, tmp_path, capsys):
    # (estimate on a user calibration: tests/test_user_estimate.py); refused on the file's kind, before reading it
    rig_cal = tmp_path / "calibration.json"
    rig_cal.write_text(json.dumps({"schema": "pendulum-mhe/calibration/1", "rig": "bench", "method": "shooting"}))
    assert main(["estimate", str(rig_dir / "log.c3d"), "--calibration", str(rig_cal),
                 "--rig", str(rig_dir / "rig.toml"), "--out", str(tmp_path / "e.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "a user model's calibration" in err and "\n" not in err and not (tmp_path / "e.csv").exists()


def test_simulate_refuses_a_model_with_inputs(tmp_path, capsys):
    (tmp_path / "shaken.py").write_text(SHAKEN)
    assert main(["simulate", "--model", str(tmp_path / "shaken.py"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "inputs" in err and "base" in err and "\n" not in err and not (tmp_path / "out").exists()


def _shaken_rig(tmp_path, *, amplitude_mm=5.0, freq_hz=2.0):
    """A rig of the shaken model: one CSV trial (the marker bob and the column shaker_mm, the base in mm)."""
    (tmp_path / "shaken.py").write_text(SHAKEN)
    t = np.arange(0.0, 2.0, 0.01)
    w = 2 * np.pi * freq_hz
    base = amplitude_mm * np.sin(w * t)
    bob = np.column_stack([base + 1.0, np.zeros_like(t), np.zeros_like(t)])
    write_csv(Trial(time_s=t, markers={"bob": bob}, analog_time_s=t, analogs={"shaker_mm": base}),
              tmp_path / "drive.csv")
    return t, w


def _manifest(tmp_path, text):
    path = tmp_path / "rig.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_known_inputs_come_from_a_trial_column_with_savitzky_golay_derivatives(tmp_path):
    t, w = _shaken_rig(tmp_path)
    path = _manifest(tmp_path, """\
        name = "shaker"
        [model]
        file = "shaken.py"
        [[trial]]
        file = "drive.csv"
        kind = "calibration"
        inputs = { base = "shaker_mm" }
        input_scale = { base = 0.001 }
        """)
    rig = read_user_rig(path)
    ut = user_trial(rig, rig.trials[0])
    U = ut.inputs
    A = 5e-3
    exact = np.column_stack([A * np.sin(w * t), A * w * np.cos(w * t), -A * w**2 * np.sin(w * t)])
    assert U.shape == (t.size, 3)
    np.testing.assert_allclose(U[:, 0], exact[:, 0], rtol=0, atol=1e-12)
    inner = slice(5, -5)
    for j in (1, 2):
        scale = A * w**j
        # SG degree 4 over 11 samples (pendulum_rig.user_manifest.SAVGOL_WINDOW): ~(w dt)^4 in the interior,
        # measured 3.9e-4 (u_dot) and 2.3e-4 (u_ddot) of the amplitude at 2 Hz, 100 Hz; bound 1e-3. The five
        # samples at either end (the polynomial extrapolated): measured 2.2 % (u_ddot); bound 5 %
        assert np.max(np.abs(U[inner, j] - exact[inner, j])) < 1e-3 * scale, j
        assert np.max(np.abs(U[:, j] - exact[:, j])) < 5e-2 * scale, j


WOBBLE_TRIAL = """\
    [[trial]]
    file = "calibration.c3d"
    kind = "calibration"
"""


@pytest.mark.parametrize("text, file, field", [
    ('name = "w"\n[model]\nobject = "MODEL"\n' + WOBBLE_TRIAL, "rig.toml", "model.file"),
    ('name = "w"\n[model]\nfile = "nope.py"\n' + WOBBLE_TRIAL, "rig.toml", "model.file"),
    ('name = "w"\n[model]\nfile = "broken.py"\n' + WOBBLE_TRIAL, "broken.py", "import"),
    ('name = "w"\n[model]\nfile = "wobble.py"\nobject = "NOPE"\n' + WOBBLE_TRIAL, "wobble.py", "NOPE"),
    ('name = "w"\n[model]\nfile = "wobble.py"\n[[trial]]\nfile = "calibration.c3d"\nkind = "locked"\n',
     "rig.toml", "trial[0].kind"),
    ('name = "w"\n[model]\nfile = "wobble.py"\n[[trial]]\nfile = "mass_only.csv"\nkind = "calibration"\n',
     "mass_only.csv", "marker 'rod'"),
    ('name = "w"\n[model]\nfile = "wobble.py"\n' + WOBBLE_TRIAL + 'inputs = { base = "x" }\n',
     "rig.toml", "trial[0].inputs.base"),
    ('name = "w"\ncolour = "red"\n[model]\nfile = "wobble.py"\n' + WOBBLE_TRIAL, "rig.toml", "colour"),
    ('name = "w"\n[model]\nfile = "wobble.py"\nfle = "x"\n' + WOBBLE_TRIAL, "rig.toml", "model.fle"),
    ('name = "w"\n[model]\nfile = "wobble.py"\n' + WOBBLE_TRIAL + 'knd = "log"\n', "rig.toml", "trial[0].knd"),
    ('name = "w"\n[model]\nfile = "wobble.py"\n', "rig.toml", "[[trial]]"),
])
def test_a_bad_manifest_is_a_one_line_error_naming_the_file_and_field(rig_dir, tmp_path, text, file, field):
    for name in ("wobble.py", "calibration.c3d"):
        shutil.copy(rig_dir / name, tmp_path / name)
    (tmp_path / "broken.py").write_text("import nothing_of_that_name\n")
    t = np.arange(0.0, 1.0, 0.01)
    write_csv(Trial(time_s=t, markers={"mass": np.ones((t.size, 3))}), tmp_path / "mass_only.csv")
    path = _manifest(tmp_path, text)
    with pytest.raises(DataError) as e:
        read_user_rig(path)
    msg = str(e.value)
    assert e.value.file == str(tmp_path / file) and e.value.field == field, msg
    assert "\n" not in msg and msg.startswith(str(tmp_path / file))


@pytest.mark.parametrize("trial_lines, file, field", [
    ('inputs = { base = "shaker_mm" }\ninput_scale = { base = 0.001 }\n', None, None),       # fine
    ("", "rig.toml", "trial[0].inputs.base"),                        # a calibration trial needs its inputs
    ('inputs = { base = "no_such_column" }\n', "drive.csv", "analog 'no_such_column'"),
    ('inputs = { shake = "shaker_mm" }\n', "rig.toml", "trial[0].inputs.shake"),
    ('inputs = { base = "shaker_mm" }\ninput_scale = { base = "x" }\n', "rig.toml", "trial[0].input_scale.base"),
])
def test_the_inputs_of_a_trial_are_checked_against_the_model_and_the_trial(tmp_path, trial_lines, file, field):
    _shaken_rig(tmp_path)
    path = _manifest(tmp_path, 'name = "s"\n[model]\nfile = "shaken.py"\n[[trial]]\nfile = "drive.csv"\n'
                     'kind = "calibration"\n' + trial_lines)
    if file is None:
        assert read_user_rig(path).trials[0].inputs == {"base": "shaker_mm"}
        return
    with pytest.raises(DataError) as e:
        read_user_rig(path)
    assert e.value.file == str(tmp_path / file) and e.value.field == field, str(e.value)
    assert "\n" not in str(e.value)


def test_a_log_may_leave_the_inputs_out(tmp_path):
    _shaken_rig(tmp_path)
    path = _manifest(tmp_path, 'name = "s"\n[model]\nfile = "shaken.py"\n[[trial]]\nfile = "drive.csv"\nkind = "log"\n')
    rig = read_user_rig(path)
    assert rig.logs[0].inputs == {} and rig.calibration_trials == ()


def test_a_failed_fit_exits_3_with_its_status_and_writes_nothing(rig_dir, tmp_path, monkeypatch, capsys):
    import identification

    real = identification.UserFitOptions
    monkeypatch.setattr(identification, "UserFitOptions", lambda **kw: real(max_iter=1, **kw))   # cannot converge
    out = tmp_path / "cal.json"
    assert main(["identify", str(rig_dir / "rig.toml"), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "iteration limit" in err[0] and "no calibration written" in err[0], err
    assert not out.exists()


def test_identify_fits_a_model_with_a_known_input_read_from_a_column(tmp_path):
    from pendulum_rig import load_model, simulate_user

    (tmp_path / "shaken.py").write_text(SHAKEN)
    model = load_model(tmp_path / "shaken.py")
    truth = dict(m=1.0, k=50.0, c=0.4)
    A, w = 0.01, 2 * np.pi * 1.0                     # the base: 10 mm at 1 Hz, the spring's own mode at 1.1 Hz

    def drive(t):
        return np.array([A * np.sin(w * t), A * w * np.cos(w * t), -A * w**2 * np.sin(w * t)])

    t = np.arange(0.0, 10.0, 0.01)
    sim = simulate_user(model, t, x0=[0.02, 0.0], parameters=truth, inputs=drive)
    bob = np.column_stack([1000 * sim.x[:, 0], np.zeros_like(t), np.zeros_like(t)])
    bob = bob + np.random.default_rng(7).normal(0.0, 0.2, bob.shape)
    write_csv(Trial(time_s=t, markers={"bob": bob}, analog_time_s=t, analogs={"shaker_mm": 1000 * A * np.sin(w * t)}),
              tmp_path / "drive.csv")
    _manifest(tmp_path, 'name = "s"\n[model]\nfile = "shaken.py"\n[[trial]]\nfile = "drive.csv"\n'
              'kind = "calibration"\ninputs = { base = "shaker_mm" }\ninput_scale = { base = 0.001 }\n')
    assert main(["identify", str(tmp_path / "rig.toml"), "--out", str(tmp_path / "cal.json"), "--quiet"]) == 0
    cal = read_user_calibration(tmp_path / "cal.json")
    z = {n: (cal.parameters[n] - truth[n]) / cal.std[n] for n in ("k", "c")}
    # the input's derivatives by Savitzky-Golay (at 1 Hz and 100 Hz measured 2.5e-5 (u_dot) and 1.5e-5
    # (u_ddot) of their amplitudes in the interior, 3.1e-3 (u_ddot) in the 5 samples at either end) and
    # interpolated linearly between the samples by the fit (a gain 1 - (w dt)^2 / 8 = 5e-5): biases far
    # below the std (k 3.7e-5, c 6.3e-4 relative). Bound 5 std; measured z: k -0.96, c -0.95
    assert all(abs(v) < 5 for v in z.values()), (z, cal.parameters, cal.std)


def test_identify_prints_the_parameter_table(rig_dir, tmp_path, capsys):
    assert main(["identify", str(rig_dir / "rig.toml"), "--out", str(tmp_path / "cal.json")]) == 0
    out = capsys.readouterr().out
    assert "value" in out and "std" in out and "low" in out and "high" in out and "c_theta" in out
    assert "fit_user: Solve_Succeeded" in out and f"wrote {tmp_path / 'cal.json'}" in out
    with pytest.raises(SystemExit):     # the built-in rig's options are refused on a user-model rig
        main(["identify", str(rig_dir / "rig.toml"), "--out", str(tmp_path / "x.json"), "--method", "nope"])
    assert main(["identify", str(rig_dir / "rig.toml"), "--out", str(tmp_path / "x.json"),
                 "--method", "classical"]) == 2
    assert "--method" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d.update(schema="pendulum-mhe/user-calibration/2"), "schema"),
    (lambda d: d.update(success=False), "success"),
    (lambda d: d["parameters"].update(k="70"), "parameters.k"),
    (lambda d: d.pop("eps"), "eps"),
    (lambda d: d.update(substeps=0), "substeps"),
    (lambda d: d["covariance"].update(names=["k"]), "covariance"),
    (lambda d: d["std"].pop("k"), "std"),
    (lambda d: d["fitted"].append("nope"), "fitted"),
])
def test_a_bad_user_calibration_is_a_one_line_error_naming_the_field(rig_dir, tmp_path, edit, field):
    d = json.loads((rig_dir / "calibration.json").read_text())
    d["model_file"] = str(rig_dir / "wobble.py")
    edit(d)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(d))
    with pytest.raises(DataError) as e:
        read_user_calibration(path)
    assert e.value.file == str(path) and e.value.field == field and "\n" not in str(e.value), str(e.value)
