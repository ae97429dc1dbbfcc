"""Identification on synthetic rigs with known parameters (seeded)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from identification import (ShootingOptions, FitError, calibrate_geometry, classical_calibration, identify,
                            read_calibration)
from pendulum_rig.errors import SolverError
from identification.identify import build_problem
from pendulum_rig import (
    DataError,
    ModelOptions,
    NondimensionalParameters,
    SynthOptions,
    TrialSpec,
    paper_preset,
    read_rig,
    simulate_rig,
)

PRESET_TRIALS = (  # the simulate preset's trial lengths (pendulum_rig.synth.default_trials)
    TrialSpec("locked_decay", "locked", 60.0, theta0_rad=0.5),
    TrialSpec("slider_decay", "slider", 5.0, r0_offset_mm=15.0),
    TrialSpec("coupled_decay", "coupled", 60.0, theta0_rad=0.5, r0_offset_mm=6.0),
)


def truth_of(rig_dir):
    t = json.loads((rig_dir / "truth.json").read_text())
    return NondimensionalParameters(**t["nondimensional"]), t


@pytest.fixture(scope="module")
def noisy_rig(tmp_path_factory):
    """0.15 mm noise, 100 Hz, 3 gaps per marker, the preset's lengths, true stick-slip (reference)."""
    out = tmp_path_factory.mktemp("noisy")
    simulate_rig(paper_preset(), out, options=SynthOptions(trials=PRESET_TRIALS, seed=11, formats=("c3d",)))
    return out


@pytest.fixture(scope="module")
def noisy_fit(noisy_rig):
    lines = []
    cal = identify(read_rig(noisy_rig / "rig.toml"), progress=lines.append)
    return cal, lines


def test_noisy_rig_recovers_the_parameters_within_3_std(noisy_rig, noisy_fit):
    cal, lines = noisy_fit
    nd, truth = truth_of(noisy_rig)
    p, d = cal.parameters, cal.derived
    assert cal.fit.success and cal.method == "shooting"
    # the tolerances (relative), and the truth within 3 reported standard deviations
    checks = [("omega_s", p.omega_s, nd.omega_s, 1e-3, cal.std["omega_s"]),
              ("ratio", d["omega_q_over_omega_theta"], nd.omega_q_over_omega_theta, 5e-3,
               cal.derived_std["omega_q_over_omega_theta"]),
              ("zeta_theta", d["zeta_theta"], nd.zeta_theta, 0.10, cal.derived_std["zeta_theta"]),
              ("delta2", p.delta2, nd.delta2, 0.25, cal.std["delta2"]),
              ("zeta_q", d["zeta_q"], nd.zeta_q, 0.25, cal.derived_std["zeta_q"]),
              ("mu", p.mu, nd.mu, 0.20, cal.std["mu"])]
    for name, got, true, rel, std in checks:
        assert abs(got / true - 1) < rel, name
        assert std is not None and abs(got - true) < 3 * std, (name, got, true, std)
    # geometry within 0.5 mm (L in m)
    g = truth["geometry"]
    assert abs(p.L - nd.L) * 1000 < 0.5 and abs(p.L - nd.L) < 3 * cal.std["L"]
    assert np.max(np.abs(np.array(cal.geometry.pivot_mm) - g["pivot_mm"])) < 0.5
    assert abs(cal.geometry.slider_lateral_mm - g["slider_lateral_mm"]) < 0.5
    assert abs(cal.geometry.slider_out_of_plane_mm - g["slider_out_of_plane_mm"]) < 0.5
    assert abs(cal.geometry.pendulum_along_mm - g["pendulum_along_mm"]) < 0.5
    # the noise level is found (0.15 mm; ~70k residuals make it good to well under 2 %)
    assert cal.marker_sigma_mm == pytest.approx(0.15, rel=0.02)
    # progress: one line per IPOPT iteration with cost and infeasibility, no banner
    iters = [ln for ln in lines if " iter " in ln]
    assert len(iters) >= cal.fit.iterations and all("cost" in ln and "infeasibility" in ln for ln in iters)
    assert not any("Ipopt" in ln or "*****" in ln for ln in lines)


def test_classical_lands_within_its_tolerances_and_agrees_with_shooting(noisy_rig, noisy_fit):
    nd, _ = truth_of(noisy_rig)
    rig = read_rig(noisy_rig / "rig.toml")
    cl = classical_calibration(rig)
    sh, _ = noisy_fit
    assert cl.method == "classical" and any("alpha" in w for w in cl.warnings)  # alpha is assumed
    # The procedure's own stated tolerance is 3 of its reported std (statistical errors of the
    # backbone fits plus its systematic bounds, identification.classical.SYSTEMATIC).
    for name in ("omega_s", "delta1", "delta2", "mu", "gamma"):
        got, std = getattr(cl.parameters, name), cl.std[name]
        assert abs(got - getattr(nd, name)) < 3 * std, (name, got, getattr(nd, name), std)
        # and the joint fit, far tighter, lands inside the same band
        assert abs(got - getattr(sh.parameters, name)) < 3 * std, name
    assert abs(cl.derived["Omega_r"] - nd.Omega_r) < 3 * cl.derived_std["Omega_r"]
    # the tolerances are not vacuous: omega_s to 1e-3, delta2 and mu to 40 %
    assert cl.std["omega_s"] < 1e-3 * nd.omega_s and cl.std["delta2"] < 0.13 * nd.delta2
    assert cl.std["mu"] < 0.13 * nd.mu


def test_calibration_json_has_the_schema_and_reads_back(noisy_fit, tmp_path):
    cal, _ = noisy_fit
    path = cal.write_json(tmp_path / "calibration.json")
    d = json.loads(path.read_text())
    for key in ("rig", "method", "parameters", "std", "derived", "geometry", "noise", "fit"):
        assert key in d
    assert set(d["parameters"]) == {"alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L"}
    assert set(d["derived"]) == {"zeta_theta", "zeta_q", "omega_q_over_omega_theta", "Omega_r"}
    for key in ("pivot_mm", "plane_u", "plane_normal", "slider_lateral_mm", "slider_out_of_plane_mm"):
        assert key in d["geometry"]
    assert d["fit"]["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and d["fit"]["success"]
    assert d["fit"]["iterations"] > 0 and d["fit"]["wall_s"] > 0
    back = read_calibration(path)
    assert back.parameters == cal.parameters and back.geometry == cal.geometry
    # the fit's Status is written as the solver's own name and read back to the same outcome
    assert str(cal.fit.status) == d["fit"]["status"] and cal.fit.status.success
    assert back.fit.status.outcome is cal.fit.status.outcome and str(back.fit.status) == d["fit"]["status"]
    assert back.write_json(tmp_path / "again.json").read_text() == path.read_text()
    frame = cal.to_frame()
    assert frame.loc["mu", "value"] == cal.parameters.mu


@pytest.fixture(scope="module")
def clean_rig(tmp_path_factory):
    """Noise-free, gap-free data from the smooth model at the fit's final eps."""
    out = tmp_path_factory.mktemp("clean")
    trials = (TrialSpec("locked_decay", "locked", 20.0, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", 3.0, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", 20.0, theta0_rad=0.5, r0_offset_mm=6.0))
    opts = SynthOptions(trials=trials, noise_mm=0.0, gaps_per_marker=0, simulator="smooth",
                        model=ModelOptions(eps=1e-3), formats=("c3d",), encoder_counts=0)
    simulate_rig(paper_preset(), out, options=opts)
    return out


def test_noise_free_rig_recovers_every_parameter_to_1e4(clean_rig):
    nd, truth = truth_of(clean_rig)
    # Data from the fit's own model: eps 1e-3 and RK4 with 8 sub-steps (synth's smooth simulator).
    # What is left is the C3D's float32 storage (~4e-5 mm rms at 1.2 m), which moves even the
    # weakest parameter (alpha) by ~1e-6. With the default 4 sub-steps the RK4 mismatch alone
    # moves alpha by 2.6e-4 and eta by 6.5e-4 (measured), hence substeps=8 here. The data come from
    # the smoothed model itself, so there is no smoothing bias to correct: the correction (which
    # refits the non-smooth simulator's motion) is off.
    cal = identify(read_rig(clean_rig / "rig.toml"), options=ShootingOptions(substeps=8, bias_correction=False),
                   process_noise=False)
    for name, true in nd.to_dict().items():
        assert getattr(cal.parameters, name) == pytest.approx(true, rel=1e-4), name
    assert np.max(np.abs(np.array(cal.geometry.pivot_mm) - truth["geometry"]["pivot_mm"])) < 1e-2


def test_priors_and_fixed_values_from_the_manifest(clean_rig, tmp_path):
    text = (clean_rig / "rig.toml").read_text().replace("[known]\ng = 9.81",
                                                        "[known]\ng = 9.81\nalpha = 0.073\n"
                                                        "mu = { value = 0.04, std = 1e-6 }")
    path = clean_rig / "rig_known.toml"
    path.write_text(text)
    problem = build_problem(read_rig(path), options=ShootingOptions(eps_schedule=(1e-2,)))
    assert "alpha" not in problem.free and problem.derived == "beta"
    assert problem.spec.fixed["alpha"] == 0.073 and problem.spec.priors["mu"] == (0.04, 1e-6)
    sol = problem.solve()
    assert sol.parameters.alpha == 0.073
    # a prior 1e-6 wide pins the fit's mu against the data (which say 0.0477); the bias correction
    # then moves the reported value by what the smoothing costs (~3e-5 here), not back to the data
    assert sol.model_parameters.mu == pytest.approx(0.04, abs=2e-5)


def test_parameter_on_its_bound_is_reported_without_a_variance(tmp_path):
    phys = paper_preset().replace(c_r=0.0)  # no linear slider damping: eta's truth is its bound
    trials = (TrialSpec("locked_decay", "locked", 10.0, theta0_rad=0.4),
              TrialSpec("slider_decay", "slider", 3.0, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", 10.0, theta0_rad=0.4, r0_offset_mm=5.0))
    simulate_rig(phys, tmp_path, options=SynthOptions(trials=trials, noise_mm=0.0, gaps_per_marker=0,
                                                      simulator="smooth", formats=("c3d",)))
    cal = identify(read_rig(tmp_path / "rig.toml"), process_noise=False)
    assert cal.status_of["eta"] == "at lower bound" and cal.std["eta"] is None
    assert cal.parameters.eta < 1e-6
    assert any("eta ended at lower bound" in w for w in cal.warnings)


def test_a_diverging_fit_raises_with_its_status(short_rig):
    rig = read_rig(short_rig.manifest)
    problem = build_problem(rig, options=ShootingOptions(max_iter=2))
    with pytest.raises(SolverError) as err:
        problem.solve()
    assert str(err.value.status) == "Maximum_Iterations_Exceeded" and err.value.iterations == 2
    assert "IPOPT status Maximum_Iterations_Exceeded" in str(err.value)


def test_cli_identify_solver_failure_exits_3_and_writes_nothing(short_rig, tmp_path, capsys, monkeypatch):
    import identification
    from mhe.cli import main

    def no_fit(*a, **kw):
        raise FitError("Maximum_Iterations_Exceeded", 2, 1.0, 0.1, stage="eps = 0.01")

    monkeypatch.setattr(identification, "identify", no_fit)
    out = tmp_path / "calibration.json"
    assert main(["identify", str(short_rig.manifest), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "IPOPT status Maximum_Iterations_Exceeded" in err[0] and "no calibration" in err[0]
    assert not out.exists()


def test_cli_identify_failure_writes_no_calibration(short_rig, tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text((short_rig.manifest).read_text().replace('kind = "slider"', 'kind = "coupled"'))
    for f in ("locked_decay.c3d", "slider_decay.c3d", "coupled_decay.c3d"):
        (tmp_path / f).write_bytes((short_rig.out_dir / f).read_bytes())
    out = tmp_path / "calibration.json"
    proc = subprocess.run([sys.executable, "-m", "mhe.cli", "identify", str(bad), "--out", str(out)],
                          capture_output=True, text=True)
    # a slider-on-rod trial declared as coupled: its marker never swings, so the pendulum
    # marker is missing from it and the manifest check names the trial and the marker
    assert proc.returncode == 2, proc.stderr
    assert "slider_decay.c3d" in proc.stderr and "PEND" not in proc.stdout
    assert not out.exists()


def test_wrong_kind_and_missing_trials_are_clear_errors(short_rig, tmp_path):
    from pendulum_rig.manifest import manifest_text

    for f in ("locked_decay.c3d", "coupled_decay.c3d"):
        (tmp_path / f).write_bytes((short_rig.out_dir / f).read_bytes())
    path = tmp_path / "rig.toml"
    path.write_text(manifest_text(name="r", pendulum_marker="PEND", slider_marker="SLIDER",
                                  trials=[("locked_decay.c3d", "locked"), ("coupled_decay.c3d", "coupled")]))
    with pytest.raises(DataError, match="rig.toml: \\[\\[trial\\]\\]: expected a slider trial"):
        classical_calibration(read_rig(path))
    # the coupled decay declared "locked": its slider is not clamped
    path.write_text(manifest_text(name="r", pendulum_marker="PEND", slider_marker="SLIDER",
                                  trials=[("locked_decay.c3d", "locked"), ("coupled_decay.c3d", "locked")]))
    with pytest.raises(DataError, match="coupled_decay.c3d: SLIDER: expected a slider clamped"):
        calibrate_geometry(read_rig(path))
    with pytest.raises(DataError, match="method"):
        identify(read_rig(path), method="bayes")
    with pytest.raises(TypeError):
        ShootingOptions(hesian="exact")
    with pytest.raises(DataError, match="hessian"):
        ShootingOptions(hessian="bfgs")


def test_geometric_calibration_reads_the_rig(short_rig):
    rig = read_rig(short_rig.manifest)
    truth = json.loads(short_rig.truth.read_text())
    geo = calibrate_geometry(rig)
    g = truth["geometry"]
    # straight off the markers (6 s of 0.15 mm noise): pivot within 0.3 mm, offsets 0.2 mm, L 0.1 mm
    assert np.max(np.abs(np.array(geo.geometry.pivot_mm) - g["pivot_mm"])) < 0.3
    assert abs(geo.geometry.slider_lateral_mm - g["slider_lateral_mm"]) < 0.2
    assert abs(geo.L_m - truth["nondimensional"]["L"]) * 1000 < 0.1
    assert geo.marker_sigma_mm == pytest.approx(0.15, rel=0.1)
    assert geo.encoder.sign == 1 and abs(geo.encoder.offset_rad) < 1e-4


def test_a_trial_too_short_and_noisy_says_which(tmp_path):
    # 3 s of coupled decay at 0.8 mm noise cannot separate the slider's mass ratio:
    # the warning names the parameter and the trial that would have to be longer or cleaner
    trials = (TrialSpec("locked_decay", "locked", 10.0, theta0_rad=0.4),
              TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=10.0),
              TrialSpec("coupled_decay", "coupled", 3.0, theta0_rad=0.4, r0_offset_mm=2.0))
    simulate_rig(paper_preset(), tmp_path, options=SynthOptions(trials=trials, seed=2, noise_mm=0.8,
                                                                formats=("c3d",)))
    cal = identify(read_rig(tmp_path / "rig.toml"), process_noise=False)
    hits = [w for w in cal.warnings if w.startswith("alpha is poorly determined")]
    assert hits and "coupled_decay (coupled, 3.0 s)" in hits[0] and "0.80 mm" in hits[0]


def test_the_fit_s_eps_is_set_in_one_place():
    # eps_schedule sets the joint fit's smoothing; the model options carry its final width, and a
    # model eps of its own (which the fit would ignore) is refused naming both
    assert ShootingOptions().model.eps == ShootingOptions().eps_schedule[-1] == 1e-3
    assert ShootingOptions(eps_schedule=(1e-2, 3e-3)).model.eps == 3e-3
    assert ShootingOptions(model=ModelOptions(smoothing="sqrt"), eps_schedule=(5e-3,)).model == \
        ModelOptions(smoothing="sqrt", eps=5e-3)
    with pytest.raises(DataError, match="model.eps.*eps_schedule"):
        ShootingOptions(model=ModelOptions(eps=1e-4))
