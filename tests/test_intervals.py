"""The 95 % intervals of the joint fit (``interval_95``): Wald where it holds, the profile likelihood where not.

Known answers: (1) for a well-determined parameter the cost is quadratic over its interval, so
the profile likelihood's ends are the Wald ends ``value +- 1.96 std``; (2) a damping parameter
fitted at its bound (zero) gets the one-sided interval ``[0, high]`` whose ``high`` is where the
likelihood-ratio statistic reaches chi2_1(0.95) = 3.84, checked by an independent fit with the
parameter fixed there through the manifest's ``[known]`` table (not the profile's held bound);
(3) on seeded randomised rigs the truth lies inside the intervals.
"""

import json
import math

import numpy as np
import pytest

import identification._shooting_profile as profile
from identification import ShootingOptions, identify, read_calibration
from identification.identify import build_problem
from identification.shooting import ParameterSpec, ShootingProblem
from pendulum_rig import PARAMETER_NAMES, SynthOptions, TrialSpec, paper_preset, read_rig, simulate_rig
from pendulum_rig.random_rig import random_rig

TRIALS = (TrialSpec("locked_decay", "locked", 6.0, theta0_rad=0.4),
          TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=15.0),
          TrialSpec("coupled_decay", "coupled", 6.0, theta0_rad=0.4, r0_offset_mm=5.0))


@pytest.fixture(scope="module")
def eta_at_zero(tmp_path_factory):
    """No linear slider damping, and noise whose unconstrained fit of eta is negative (seed 3):
    eta ends at its bound (tests/test_condensed.py)."""
    out = tmp_path_factory.mktemp("eta_at_zero")
    simulate_rig(paper_preset().replace(c_r=0.0), out,
                 options=SynthOptions(trials=TRIALS, noise_mm=0.15, gaps_per_marker=0, simulator="smooth",
                                      formats=("c3d",), seed=3))
    return read_rig(out / "rig.toml")


def test_the_profile_of_a_well_determined_parameter_is_its_wald_interval(short_rig, monkeypatch):
    monkeypatch.setattr(profile, "PROFILE_REL_STD", 0.0)     # profile every parameter
    problem = build_problem(read_rig(short_rig.manifest), options=ShootingOptions(bias_correction=False))
    sol = problem.solve(progress=False)
    names = list(PARAMETER_NAMES)
    checked = 0
    for name in ("omega_s", "delta1", "gamma", "L"):
        iv = sol.intervals[name]
        assert iv.method == "profile", name
        value = getattr(sol.parameters, name)
        sd = math.sqrt(sol.cov_params[names.index(name), names.index(name)])
        # these are determined to under 1 %: the cost is quadratic over +-2 std, so the profile's ends
        # are the Wald ends; 10 % of the half-width covers the secant's stopping rule (sqrt(LR) within
        # 10 % of 1.96, then one secant step) and the log scaling of omega_s, gamma and L
        assert value - iv.low == pytest.approx(1.96 * sd, rel=0.10), name
        assert iv.high - value == pytest.approx(1.96 * sd, rel=0.10), name
        checked += 1
    assert checked == 4


def test_a_damping_parameter_at_zero_gets_a_one_sided_interval_where_the_statistic_is_3_84(eta_at_zero):
    problem = build_problem(eta_at_zero, options=ShootingOptions(bias_correction=False))
    sol = problem.solve(progress=False)
    assert sol.at_bounds == {"eta": "at lower bound"}
    iv = sol.intervals["eta"]
    assert iv.method == "profile (one-sided)" and iv.low == 0.0 and iv.high > 0.0
    # the independent check: the same problem with eta fixed at the interval's end through the spec
    s2 = (sol.sigma_mm / problem.sigma0) ** 2
    spec = problem.spec
    fixed = ParameterSpec(initial=sol.parameters.replace(eta=iv.high), fixed={**spec.fixed, "eta": iv.high},
                          priors=spec.priors, g=spec.g)
    other = ShootingProblem(problem.trials, fixed, sol.geometry, sol.rods, problem.sigma0,
                            options=problem.options)
    held = other.solve(progress=False, uncertainty=False)
    lr = 2.0 * (held.cost - sol.cost) / s2
    # chi2_1(0.95) = 3.84 at the end; 25 %: the end is found to sqrt(LR) within 10 % of 1.96 (LR within
    # 21 %) and refined by a secant step; the two fits stop at their own tolerances
    assert lr == pytest.approx(3.84, rel=0.25)


def test_the_calibration_writes_every_parameter_s_interval_and_reads_it_back(eta_at_zero, tmp_path):
    cal = identify(eta_at_zero, process_noise=False, progress=False)
    assert set(cal.interval_95) == set(PARAMETER_NAMES)
    for name in PARAMETER_NAMES:
        lo, hi = cal.interval_95[name]
        v = getattr(cal.parameters, name)
        assert lo <= v <= hi, name
        s = cal.std.get(name)
        if cal.fit.details["interval_method"][name] == "wald" and s is not None:
            # Wald: exactly value +- 1.96 std (the bias share included in both), kept above zero
            assert hi == pytest.approx(v + 1.96 * s, rel=1e-3) and lo == pytest.approx(max(v - 1.96 * s, 0), rel=1e-3)
    assert cal.interval_95["eta"][0] == 0.0 and cal.std["eta"] is None
    assert any("eta ended at lower bound: no std; its 95 % interval is [0, " in w for w in cal.warnings)
    path = cal.write_json(tmp_path / "calibration.json")
    doc = json.loads(path.read_text())
    assert set(doc["interval_95"]) == set(PARAMETER_NAMES)
    back = read_calibration(path)
    assert back.interval_95 == {k: pytest.approx(v) for k, v in cal.interval_95.items()}
    frame = back.to_frame()
    assert frame.loc["eta", "low_95"] == 0.0


@pytest.mark.parametrize("seed", [11, 12])
def test_on_randomised_rigs_the_truth_is_inside_the_intervals(seed, tmp_path):
    rr = random_rig(seed, durations_s=(8.0, 3.0, 8.0, 2.0))
    simulate_rig(rr.params, tmp_path, options=rr.options, progress=False)
    cal = identify(read_rig(tmp_path / "rig.toml"), process_noise=False, progress=False)
    truth = rr.nondimensional
    outside = [n for n in PARAMETER_NAMES
               if not cal.interval_95[n][0] <= getattr(truth, n) <= cal.interval_95[n][1]]
    # 9 parameters at 95 % each: P(2 or more outside by chance) ~ 7 %, so at most one may miss
    assert len(outside) <= 1, (outside, {n: (cal.interval_95[n], getattr(truth, n)) for n in outside})
    assert all(np.isfinite(cal.interval_95[n]).all() for n in PARAMETER_NAMES)
