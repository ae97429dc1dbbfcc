"""The joint multiple-shooting fit of a user model (issue 24, step C): known answers from simulated trials
(noisy and noise-free), Coulomb friction with stick-slip, an unidentifiable pair, a parameter at its bound,
and one-line errors. Seeded throughout; each trial 5 s at 100 Hz."""

import casadi as ca
import numpy as np
import pytest

from identification import UserFit, UserFitOptions, UserTrial, fit_user
from pendulum_rig import Coordinate, Coulomb, DataError, Input, Parameter, Trial, UserModel, simulate_user

RATE_HZ = 100.0
NOISE_MM = 0.2


def wobbler(guess, *, fixed=("m", "g")):
    """tests/test_usermodel.py's 3-DOF wobbler (a pendulum carrying a mass on a 2-D spring) with damping, and a
    second marker on the pendulum itself (at 0.25 m): the mass's marker alone moves in a plane, two coordinates
    for three coordinates q, so theta is seen through the rod's."""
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

    return UserModel(
        name="wobbler",
        coordinates=(Coordinate("theta", unit="rad", rigid=True, scale=0.1),
                     Coordinate("a", unit="m", scale=1e-3), Coordinate("b", unit="m", scale=1e-3)),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3), fitted=n not in fixed)
                         for n, v in guess.items()),
        kinetic=kinetic, potential=potential, markers={"mass": position, "rod": lambda s: 250 * e_r(s)},
        dissipation=lambda s: 0.5 * s.c * (s.a_dot**2 + s.b_dot**2) + 0.5 * s.c_theta * s.theta_dot**2)


WOBBLER = dict(I=0.05, MRc=0.3, m=0.2, l=0.4, k=60.0, g=9.81, c=0.2, c_theta=0.01)
X0_WOBBLER = np.array([1.0, 0.0, 0.02, -0.2, -0.03, 0.3])


def simulated_trial(model, truth, x0, *, noise_mm=NOISE_MM, seed=0, duration_s=5.0, name="trial"):
    """A trial of `model` simulated by simulate_user at `truth`, its markers with Gaussian noise."""
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    sim = simulate_user(model, t, x0=x0, parameters=truth)
    p = np.array([truth.get(q.name, q.guess) for q in model.parameters])
    Y = np.asarray(model.marker_function().map(t.size)(sim.x.T, p), dtype=float).T
    Y = Y + np.random.default_rng(seed).normal(0.0, noise_mm, Y.shape) if noise_mm else Y
    return UserTrial(name=name, time_s=t, markers={m: Y[:, 3 * i:3 * i + 3] for i, m in enumerate(model.markers)}), sim


def off_guesses(truth, rng, fitted):
    """Guesses 10-30 % off the truth (either side) for the fitted parameters."""
    return {n: v * (1 + rng.choice([-1, 1]) * rng.uniform(0.1, 0.3)) if n in fitted else v for n, v in truth.items()}


def _wobbler_case(seed, *, noise_mm=NOISE_MM):
    """Seeded true parameters (the fitted ones 0.8-1.2 times WOBBLER's), guesses 10-30 % off them, one 5 s trial."""
    rng = np.random.default_rng(seed)
    fitted = [n for n in WOBBLER if n not in ("m", "g")]
    truth = {n: v * rng.uniform(0.8, 1.2) if n in fitted else v for n, v in WOBBLER.items()}
    model = wobbler(off_guesses(truth, rng, fitted))
    trial, _ = simulated_trial(model, truth, X0_WOBBLER, noise_mm=noise_mm, seed=100 + seed)
    return model, truth, fitted, trial


@pytest.fixture(scope="module")
def wobbler_fits():
    out = []
    for seed in (0, 1, 2):
        model, truth, fitted, trial = _wobbler_case(seed)
        out.append((truth, fitted, fit_user(model, [trial], progress=False)))
    return out


def test_the_wobbler_s_parameters_are_found_within_their_uncertainty(wobbler_fits):
    outside = []
    for seed, (truth, fitted, fit) in enumerate(wobbler_fits):
        assert isinstance(fit, UserFit) and fit.status.success, fit.status.message
        assert fit.warnings == ()
        # the noise estimated per coordinate: 0.2 mm from 500 samples each, its relative sampling error
        # 1 / sqrt(2 * 500) = 3 %; bound 15 % (5 of those)
        for name, s in fit.marker_sigma_mm.items():
            assert abs(s - NOISE_MM) < 0.15 * NOISE_MM, (name, s)
        for n in fitted:
            err, std = fit.parameters[n] - truth[n], fit.std[n]
            # an unbiased fit (no Coulomb term to smooth; RK4's error at 2 sub-steps ~(h omega)^4 / 120 ~ 1e-6
            # relative, far below the noise's std) is within 5 std: 5.7e-7 of chance per parameter. Measured
            # |z| <= 2.43 over the 18 (seed, parameter) pairs
            assert abs(err) < 5 * std, (seed, n, truth[n], fit.parameters[n], std)
            low, high = fit.interval_95[n]
            if not low <= truth[n] <= high:
                outside.append((seed, n))
    # 18 pairs at 95 %: 0.9 outside expected, P(>= 2 outside) = 0.23 -- a seeded draw that is checked to be
    # at most 1 (the brief's criterion); measured 1 (seed 2, c_theta at z = -2.4)
    assert len(outside) <= 1, outside


def test_noise_free_data_give_the_parameters_to_the_fit_s_own_accuracy():
    model, truth, fitted, trial = _wobbler_case(3, noise_mm=0.0)
    fit = fit_user(model, [trial], options=UserFitOptions(substeps=16, loss="quadratic"), progress=False)
    assert fit.status.success, fit.status.message
    rel = {n: abs(fit.parameters[n] / truth[n] - 1) for n in fitted}
    # the only errors left: RK4 at 16 sub-steps (h omega = 0.011: (h omega)^4 / 120 = 1e-10 per step) and the
    # simulator's rtol 1e-10: measured 2.2e-9 relative at most (I), the residuals' RMS 1.0e-8 mm (at the
    # auto choice of 2 sub-steps, RK4's own error: 9e-6 and 4.6e-5 mm). Bounds 1e-7 and 1e-6 mm
    assert max(rel.values()) < 1e-7, rel
    assert max(fit.residual_rms_mm.values()) < 1e-6


def oscillator(guess, *, fixed=("m",)):
    """A mass on a spring and a damper, its marker 1000 x mm along x (offset from the origin). With ``k1`` and
    ``k2`` in the guesses the spring's stiffness is their product: they enter only as ``k1 k2``."""
    def stiffness(s):
        return s.k1 * s.k2 if "k1" in guess else s.k

    return UserModel(
        name="oscillator", coordinates=(Coordinate("x", unit="m", rigid=True, scale=1e-2),),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3), fitted=n not in fixed)
                         for n, v in guess.items()),
        kinetic=lambda s: 0.5 * s.m * s.x_dot**2, potential=lambda s: 0.5 * stiffness(s) * s.x**2,
        dissipation=lambda s: 0.5 * s.c * s.x_dot**2,
        markers={"bob": lambda s: ca.vertcat(100.0 + 1000 * s.x, 0.0, 50.0)})


def test_two_parameters_seen_only_as_their_product_are_named_in_a_warning():
    truth = dict(m=1.0, k1=5.0, k2=8.0, c=0.5)
    model = oscillator(dict(m=1.0, k1=6.0, k2=7.5, c=0.4))
    trial, _ = simulated_trial(model, truth, [0.05, 0.0], seed=7)
    fit = fit_user(model, [trial], progress=False)          # no exception
    assert fit.status.success, fit.status.message
    near_null = [w for w in fit.warnings if "cannot separate" in w]
    assert len(near_null) == 1 and "k1" in near_null[0] and "k2" in near_null[0], fit.warnings
    assert near_null[0].split(":")[0].endswith("separate k1 and k2")        # c is not in it
    # the Jacobian's columns of k1 and k2 are parallel to round-off: the direction's eigenvalue ~1e-16 of the
    # largest, below the 1e-10 that makes a std NaN
    for n in ("k1", "k2"):
        assert np.isnan(fit.std[n]) or fit.std[n] > 0.1 * fit.parameters[n], (n, fit.std[n])
    # the product is what the data fix: the frequency from 5 s of a 1 Hz decay (std of k ~ 1e-3 relative);
    # bound 1 %
    assert abs(fit.parameters["k1"] * fit.parameters["k2"] / 40.0 - 1) < 0.01
    assert np.isfinite(fit.std["c"]) and abs(fit.parameters["c"] - 0.5) < 5 * fit.std["c"]


def test_a_damping_whose_truth_is_zero_gets_a_one_sided_interval_holding_it():
    truth = dict(m=1.0, k=40.0, c=0.0)
    model = oscillator(dict(m=1.0, k=34.0, c=0.05))
    trial, _ = simulated_trial(model, truth, [0.05, 0.0], seed=8)
    fit = fit_user(model, [trial], progress=False)
    assert fit.status.success, fit.status.message
    low, high = fit.interval_95["c"]
    # one-sided: the profile's low end is the bound (the statistic is below 3.84 there, or the fit sits on it)
    assert low == 0.0 and high > 0.0, (low, high)
    assert low <= truth["c"] <= high
    # the high end: where 2 (cost(c) - cost) / s^2 = 3.84 within the search's 0.15 (the statistic is
    # quadratic near the optimum, so the end is ~ c_hat + 1.96 std); measured c_hat = 1.1e-4, std 3.9e-4,
    # high 8.7e-4 = c_hat + 1.96 std. Bounds 1 and 3 std (a profile gone astray lands outside)
    c_hat, std = fit.parameters["c"], fit.std["c"]
    assert c_hat + 1.0 * std < high < c_hat + 3.0 * std, (c_hat, std, high)
    # k's interval is Wald's (far from its bounds) and holds the truth
    assert fit.interval_95["k"][0] < 40.0 < fit.interval_95["k"][1]


def _error(fn, *args, **kw) -> str:
    with pytest.raises(DataError) as info:
        fn(*args, **kw)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_bad_input_is_a_one_line_error_naming_the_item():
    model = oscillator(dict(m=1.0, k=40.0, c=0.1))
    t = np.arange(0.0, 1.0, 0.01)
    good = {"bob": np.zeros((t.size, 3))}
    # a trial without the model's marker: by UserTrial.from_trial and by fit_user
    text = _error(UserTrial.from_trial, Trial(time_s=t, markers={"other": np.zeros((t.size, 3))}, name="t1"), model)
    assert "t1" in text and "'bob'" in text
    text = _error(fit_user, model, [UserTrial(name="t2", time_s=t, markers={"other": np.zeros((t.size, 3))})])
    assert "t2" in text and "'bob'" in text
    # mismatched shapes and times
    assert "marker 'bob'" in _error(UserTrial, name="t3", time_s=t, markers={"bob": np.zeros((t.size - 1, 3))})
    assert "t4" in _error(UserTrial, name="t4", time_s=t[::-1], markers=good)
    assert "time_s" in _error(UserTrial, name="t5", time_s=np.r_[t[:-1], np.nan], markers=good)
    assert "inputs" in _error(UserTrial, name="t6", time_s=t, markers=good, inputs=np.zeros((3, 3)))
    assert "inputs" in _error(fit_user, model, [UserTrial(name="t7", time_s=t, markers=good,
                                                          inputs=np.zeros((t.size, 3)))])
    assert "used twice" in _error(fit_user, model, [UserTrial(name="a", time_s=t, markers=good)] * 2)
    # bad options, each naming its field
    for kw, field in ((dict(loss="l1"), "loss"), (dict(eps_schedule=(1e-3, 1e-2)), "eps_schedule"),
                      (dict(huber_delta=-1.0), "huber_delta"), (dict(substeps=0), "substeps"),
                      (dict(substeps="many"), "substeps"), (dict(max_iter=2.5), "max_iter"),
                      (dict(profile="yes"), "profile")):
        assert field in _error(UserFitOptions, **kw), kw
    with pytest.raises(TypeError):
        UserFitOptions((1e-2,))                              # the options are keyword-only
    # NaN at the start: the trial named (a marker never tracked leaves the coordinates undetermined, and
    # a non-finite guess cannot occur; a model whose dynamics are NaN at the start can)
    nan_model = UserModel(
        name="nan", coordinates=(Coordinate("x", unit="m", rigid=True),),
        parameters=(Parameter("k", unit="SI", guess=1.0),),
        kinetic=lambda s: 0.5 * s.x_dot**2, potential=lambda s: s.k * ca.sqrt(s.x - 10.0),
        markers={"bob": lambda s: ca.vertcat(1000 * s.x, 0, 0)})
    y = np.column_stack([np.linspace(0, 50, t.size), np.zeros(t.size), np.zeros(t.size)])
    text = _error(fit_user, nan_model, [UserTrial(name="t8", time_s=t, markers={"bob": y})])
    assert "t8" in text and "NaN" in text


def pendulum_slider(guess):
    """The pendulum-slider in physical parameters (pendulum_rig.usermodel's example): a rod swinging, a slider on
    it held by a spring k at rest length l0, with a viscous c_r and Coulomb friction mu against the rod's normal
    force. m, d (air drag) and g are fixed."""
    def normal_force(s):
        return s.m * (s.g * ca.sin(s.theta) + s.r * s.theta_ddot + 2 * s.r_dot * s.theta_dot)

    return UserModel(
        name="pendulum-slider",
        coordinates=(Coordinate("theta", unit="rad", rigid=True, scale=0.1),
                     Coordinate("r", unit="m", initial=0.3, scale=1e-3)),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3), fitted=n not in ("m", "d", "g"))
                         for n, v in guess.items()),
        kinetic=lambda s: 0.5 * (s.I0 + s.m * s.r**2) * s.theta_dot**2 + 0.5 * s.m * s.r_dot**2,
        potential=lambda s: -(s.MRc + s.m * s.r) * s.g * ca.cos(s.theta) + 0.5 * s.k * (s.r - s.l0)**2,
        dissipation=lambda s: 0.5 * s.c_r * s.r_dot**2,
        forces=lambda s: {"theta": -s.d * ca.fabs(s.theta_dot) * s.theta_dot},
        coulomb=(Coulomb("r", coefficient=lambda s: s.mu, normal_force=normal_force,
                         velocity_scale=0.5, force_scale=lambda s: s.m * s.g),),
        markers={"SLIDER": lambda s: 1000 * ca.vertcat(s.r * ca.sin(s.theta), 0.0, -s.r * ca.cos(s.theta))})


SLIDER = dict(I0=0.05, MRc=0.3, m=0.2, k=60.0, l0=0.27, c_r=0.05, d=1e-3, mu=0.1, g=9.81)


def test_the_pendulum_slider_with_coulomb_friction_is_fitted_through_the_eps_schedule():
    rng = np.random.default_rng(5)
    truth = dict(SLIDER, mu=1.0)        # friction that holds the slider over half the samples (below)
    fitted = [n for n in truth if n not in ("m", "d", "g")]
    model = pendulum_slider(off_guesses(truth, rng, fitted))
    trial, sim = simulated_trial(model, truth, [0.3, 0.0, 0.33, 0.0], seed=9)
    assert sim.stuck.mean() > 0.3 and sim.n_events > 10      # true stick-slip: measured 59 % stuck, 28 events
    fit = fit_user(model, [trial], progress=False)
    assert fit.status.success, fit.status.message
    assert fit.substeps == 32      # the smoothed friction's stiffness on a stuck slider at eps = 1e-3
    rel = {n: fit.parameters[n] / truth[n] - 1 for n in fitted}
    # The smoothed model (eps = 1e-3 of 0.5 m/s) lets a stuck slider creep, and the stick phases are what it
    # cannot follow: the residuals along the rod's length (z here) are 0.39 mm against the noise's 0.2, and the
    # estimates carry that bias (the rig's fit removes it by its bias correction, not done here). Measured:
    # mu -0.20 %, k -0.33 %, l0 +0.10 %, I0 +2.6 % and MRc +2.3 % (the pendulum's inertia and moment absorb the
    # missing stick forces), c_r -11 % (a viscous force on a slider stuck half the time is weakly seen). mu is
    # not the worst here: the smoothing's bias lands on I0 and MRc. Bounds about twice those: the smoothing's
    # bias, not the noise, sets them
    bounds = dict(mu=0.01, k=0.01, l0=0.003, I0=0.06, MRc=0.06, c_r=0.3)
    for n, b in bounds.items():
        assert abs(rel[n]) < b, (n, rel[n])
    # the residuals correlated in time (the misfit of the stick phases): the sandwich's inflation widens the std
    # (k's z from -1.7 to -0.7, l0's from 3.6 to 1.5); measured |z| <= 3.3 (I0, MRc), bound 5
    for n in fitted:
        assert abs(fit.parameters[n] - truth[n]) < 5 * fit.std[n], (n, fit.parameters[n], fit.std[n])


def cart_pendulum(guess):
    """tests/test_usermodel.py's cart-pendulum: a cart (mc) on a spring k and damper c to a base moved by the
    known input u(t), a pendulum (point mass mp) of length l0 + e(t) on it, e a second known input; markers
    on the cart (its displacement s from the base) and the bob at l0, in the cart's frame. mc and g fixed."""
    def kinetic(s):
        X_dot = s.u_dot + s.s_dot
        ell = s.l0 + s.e
        return (0.5 * (s.mc + s.mp) * X_dot**2
                + 0.5 * s.mp * (s.e_dot**2 + ell**2 * s.theta_dot**2 + 2 * X_dot * s.e_dot * ca.sin(s.theta)
                                + 2 * X_dot * ell * ca.cos(s.theta) * s.theta_dot))

    return UserModel(
        name="cart-pendulum",
        coordinates=(Coordinate("s", unit="m", scale=1e-2), Coordinate("theta", unit="rad", rigid=True, scale=0.1)),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3), fitted=n not in ("mc", "g"))
                         for n, v in guess.items()),
        inputs=(Input("u", unit="m", column="base_m"), Input("e", unit="m", column="winch_m")),
        kinetic=kinetic,
        potential=lambda s: 0.5 * s.k * s.s**2 - s.mp * s.g * (s.l0 + s.e) * ca.cos(s.theta),
        dissipation=lambda s: 0.5 * s.c * s.s_dot**2,
        markers={"bob": lambda s: 1000 * s.l0 * ca.vertcat(ca.sin(s.theta), 0, -ca.cos(s.theta)),
                 "cart": lambda s: ca.vertcat(1000 * s.s, 0, 0)})


def _drive(amplitude, omega):
    """The known inputs: the base ``A sin(w t)``, the winch ``0.05 sin(1.3 t)``, each with its two derivatives."""
    def inputs(t):
        return np.array([amplitude * np.sin(omega * t), amplitude * omega * np.cos(omega * t),
                         -amplitude * omega**2 * np.sin(omega * t),
                         0.05 * np.sin(1.3 * t), 0.065 * np.cos(1.3 * t), -0.0845 * np.sin(1.3 * t)])
    return inputs


def test_known_inputs_over_two_trials_give_the_cart_pendulum_s_parameters():
    truth = dict(mc=1.5, mp=0.4, l0=0.5, k=80.0, c=2.0, g=9.81)
    model = cart_pendulum(dict(truth, mp=0.47, l0=0.42, k=95.0, c=1.6))
    t = np.arange(0.0, 5.0, 1.0 / RATE_HZ)
    trials = []
    drives = [(0.02, 9.0, [0.0, 0.0, 0.3, 0.0]), (0.03, 5.0, [0.01, 0.0, -0.2, 0.5])]   # x0: theta, s (state order)
    for j, (amplitude, omega, x0) in enumerate(drives):
        drive = _drive(amplitude, omega)
        sim = simulate_user(model, t, x0=x0, parameters=truth, inputs=drive)
        p = np.array([truth[q.name] for q in model.parameters])
        Y = np.asarray(model.marker_function().map(t.size)(sim.x.T, p), dtype=float).T
        Y = Y + np.random.default_rng(20 + j).normal(0.0, NOISE_MM, Y.shape)
        U = np.array([drive(v) for v in t])
        trials.append(UserTrial(name=f"drive{j}", time_s=t, markers={"bob": Y[:, :3], "cart": Y[:, 3:]}, inputs=U))
    fit = fit_user(model, trials, progress=False)
    assert fit.status.success, fit.status.message
    assert set(fit.trial_states) == {"drive0", "drive1"} and fit.trial_states["drive0"].shape == (t.size, 4)
    for n in ("mp", "l0", "k", "c"):
        # the inputs interpolated linearly between the samples: a drive at w is seen with the gain
        # 1 - (w dt)^2 / 8 (1e-3 at 9 rad/s), a bias that the fit's std (3e-4 to 1e-4 relative) can just see:
        # measured z = -1.2, 0.3, -1.0, -2.8 (c, 0.03 % of it). Bound 5 std
        assert abs(fit.parameters[n] - truth[n]) < 5 * fit.std[n], (n, fit.parameters[n], fit.std[n])


def test_a_fit_that_does_not_converge_says_so():
    model, truth, fitted, trial = _wobbler_case(0)
    fit = fit_user(model, [trial], options=UserFitOptions(max_iter=1), progress=False)
    assert not fit.status.success and "iteration limit" in fit.status.message
    assert any("did not converge" in w for w in fit.warnings)


def test_a_trial_file_written_by_write_user_trial_becomes_a_user_trial(tmp_path):
    from pendulum_rig import read_trial, write_user_trial

    model = oscillator(dict(m=1.0, k=40.0, c=0.1))
    t = np.arange(0.0, 1.0, 0.01)
    sim = simulate_user(model, t, x0=[0.05, 0.0])
    path = write_user_trial(sim, model, None, tmp_path / "osc.csv", noise_mm=0.2, seed=3)
    trial = UserTrial.from_trial(read_trial(path), model)
    assert trial.name == "osc" and list(trial.markers) == ["bob"] and trial.markers["bob"].shape == (t.size, 3)
    np.testing.assert_allclose(trial.time_s, t, atol=1e-9)
    assert not trial.markers["bob"].flags.writeable                # frozen, arrays too


def test_frames_whose_markers_do_not_fix_the_coordinates_are_bridged_and_masked():
    model, truth, fitted, trial = _wobbler_case(0)
    rod, mass = np.array(trial.markers["rod"]), np.array(trial.markers["mass"])
    rod[100:130] = np.nan            # 0.3 s without the rod: the mass's planar marker alone cannot fix 3 coordinates
    mass[300:310] = np.nan           # and 0.1 s without any marker
    gappy = UserTrial(name="gaps", time_s=trial.time_s, markers={"rod": rod, "mass": mass})
    fit = fit_user(model, [gappy], progress=False)
    assert fit.status.success, fit.status.message
    X = fit.trial_states["gaps"]
    assert np.all(np.isfinite(X))
    for n in fitted:
        # the same data less 40 frames of 500: as the known-answer test, within 5 std
        assert abs(fit.parameters[n] - truth[n]) < 5 * fit.std[n], (n, fit.parameters[n], fit.std[n])
