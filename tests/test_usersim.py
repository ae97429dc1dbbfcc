"""Simulating user models (issue 24, step B): simulate_user against the rig's own non-smooth simulator,
closed forms, energy balances and hand-derived equations; the smoothed ode() converging to it; its
input errors as one line naming the item. Seeded throughout."""

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from test_usermodel import _cart_pendulum_by_hand, cart_pendulum, pendulum_slider, wobbler

from pendulum_rig import (Coordinate, Coulomb, DataError, Input, Parameter, SolverError, UserModel, UserSimResult,
                          paper_preset, simulate_nonsmooth, simulate_user)
from pendulum_rig.model import PHYSICAL_NAMES
from pendulum_rig.random_rig import random_rig


def _rig_values(params):
    return {n: getattr(params, n) for n in PHYSICAL_NAMES}


def _rig_start(params, theta=0.5):
    """Released at `theta` with the slider at rest half-way into its stick band (it starts stuck)."""
    k = params.k1 + params.k2
    return np.array([theta, 0.0, params.L + 0.5 * params.mu * params.m * params.g * np.sin(theta) / k, 0.0])


# --- the rig as a user model against pendulum_rig.nonsmooth ------------------------------------------
# seeds of random_rig whose slider sticks over 10 s from _rig_start (of seeds 0-9: 1, 7, 8, 9; the others'
# friction never holds the slider once released)
@pytest.mark.parametrize("seed", [None, 1, 8, 9], ids=lambda s: "paper" if s is None else f"rig{s}")
def test_the_rig_as_a_user_model_is_the_non_smooth_simulator(seed):
    params = paper_preset() if seed is None else random_rig(seed).params
    model = pendulum_slider(paper_preset())          # one model: the parameters are simulate_user's input
    t = np.linspace(0.0, 10.0, 2001)
    x0 = _rig_start(params)
    # both at rtol 1e-11: a grazing contact (a slack that barely rises through 0) is decided by the
    # integration error, and at rtol 1e-10 nonsmooth.py misses one on rig 8 that both see at 1e-11 (8e-6 apart)
    ref = simulate_nonsmooth("coupled", x0, params, t, rtol=1e-11, atol=1e-13)
    res = simulate_user(model, t, x0=x0, parameters=_rig_values(params), rtol=1e-11)
    assert isinstance(res, UserSimResult) and res.state_names == ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")
    assert res.coulomb_coordinates == ("r",)
    # stick-slip happened: stuck intervals (runs of stuck samples) and as many switches as nonsmooth.py's
    starts = np.sum(np.diff(res.stuck[:, 0].astype(int)) == 1)
    assert starts >= 3 and res.n_events == ref.n_events, (starts, res.n_events, ref.n_events)
    np.testing.assert_array_equal(res.stuck[:, 0], ref.stuck)
    assert np.all(res.x[res.stuck[:, 0], 3] == 0.0)   # a stuck slider's velocity exactly 0
    # the states against the rig's scales (1 rad, omega_s, L, L omega_s): two integrations of the same
    # equations (one typed in, one derived) at rtol 1e-11, measured <= 1.3e-10; bound 1e-8
    scale = np.array([1.0, params.omega_s, params.L, params.L * params.omega_s])
    err = np.max(np.abs(res.x - ref.states) / scale)
    print(f"rig {seed}: {starts} stuck intervals, {res.n_events} events, max error {err:.2e} of the scales")
    assert err < 1e-8, err


# --- a closed form: the block on a spring with Coulomb friction ----------------------------------------
def block(**values):
    v = dict(m=0.5, k=20.0, mu=0.2, g=9.81) | values
    return UserModel(
        name="block", coordinates=(Coordinate("x", unit="m", rigid=True, scale=0.01),),
        parameters=tuple(Parameter(n, unit="SI", guess=val) for n, val in v.items()),
        kinetic=lambda s: 0.5 * s.m * s.x_dot**2, potential=lambda s: 0.5 * s.k * s.x**2,
        coulomb=(Coulomb("x", coefficient=lambda s: s.mu, normal_force=lambda s: s.m * s.g, velocity_scale=1.0,
                         force_scale=lambda s: s.m * s.g),),
        markers={"block": lambda s: 1000 * ca.vertcat(s.x, 0, 0)})


def _coulomb_decay(t, A0, m, k, mu, g):
    """From rest at A0: half cycles about the centres +-delta (delta = mu m g / k), each ending at rest
    2 delta closer to 0 (4 delta per cycle), until a stop inside the dead band |x| <= delta."""
    delta, w = mu * m * g / k, np.sqrt(k / m)
    x, v = np.empty_like(t), np.empty_like(t)
    ts, xs = 0.0, A0
    while True:
        sel = t >= ts
        if abs(xs) <= delta:                         # stuck for good
            x[sel], v[sel] = xs, 0.0
            return x, v, xs
        c = np.sign(xs) * delta
        te = ts + np.pi / w
        part = sel & (t < te)
        x[part] = c + (xs - c) * np.cos(w * (t[part] - ts))
        v[part] = -(xs - c) * w * np.sin(w * (t[part] - ts))
        ts, xs = te, 2 * c - xs


def test_a_block_on_a_spring_decays_as_the_closed_form():
    model = block()
    m, k, mu, g = model.guess
    delta = mu * m * g / k
    A0 = 10.3 * delta                                 # five half cycles, then a stop at -0.3 delta (inside the band)
    t = np.linspace(0.0, 3.0, 3001)
    res = simulate_user(model, t, x0=[A0, 0.0])
    x, v, rest = _coulomb_decay(t, A0, m, k, mu, g)
    assert abs(rest) < delta and res.n_events == 5     # four stops that slip back, the fifth sticks
    assert res.stuck[-1, 0] and res.x[-1, 0] == pytest.approx(rest, abs=1e-9 * A0)
    # DOP853 at rtol 1e-10 with each half cycle started at its exact stop: measured 1.9e-10 of A0 (position)
    # and 1.6e-10 of A0 omega (velocity), the stop times found by the event root finder; bound 1e-9
    w = np.sqrt(k / m)
    ex, ev = np.max(np.abs(res.x[:, 0] - x)) / A0, np.max(np.abs(res.x[:, 1] - v)) / (A0 * w)
    print(f"closed form: position {ex:.2e}, velocity {ev:.2e}")
    assert ex < 1e-9 and ev < 1e-9, (ex, ev)
    # the friction force: -mu m g sgn(v) while slipping, the spring's pull held while stuck
    np.testing.assert_allclose(res.coulomb_force[~res.stuck[:, 0], 0],
                               -mu * m * g * res.modes[~res.stuck[:, 0], 0], rtol=1e-12)
    held = res.stuck[:, 0]
    np.testing.assert_allclose(res.coulomb_force[held, 0], k * res.x[held, 0], rtol=1e-12)


# --- two Coulomb coordinates: a block on a block (non-diagonal mass matrix), energy balance --------------
def stacked():
    """Block 1 (m1) on the floor on a spring k1 and damper c1 to a wall; block 2 (m2) on top of it, on a spring
    k2 and damper c2 to block 1; x1 block 1's position, s block 2's position on block 1. Friction on the
    floor (N = (m1 + m2) g) and between the blocks (N = m2 g, on the relative coordinate)."""
    values = dict(m1=1.0, m2=0.4, k1=60.0, k2=25.0, c1=0.3, c2=0.1, mu1=0.08, mu2=0.1, g=9.81)
    return UserModel(
        name="stacked",
        coordinates=(Coordinate("x1", unit="m", rigid=True, scale=0.01), Coordinate("s", unit="m", scale=0.01)),
        parameters=tuple(Parameter(n, unit="SI", guess=v) for n, v in values.items()),
        kinetic=lambda s: 0.5 * s.m1 * s.x1_dot**2 + 0.5 * s.m2 * (s.x1_dot + s.s_dot)**2,
        potential=lambda s: 0.5 * s.k1 * s.x1**2 + 0.5 * s.k2 * s.s**2,
        dissipation=lambda s: 0.5 * s.c1 * s.x1_dot**2 + 0.5 * s.c2 * s.s_dot**2,
        coulomb=(Coulomb("x1", coefficient=lambda s: s.mu1, normal_force=lambda s: (s.m1 + s.m2) * s.g,
                         velocity_scale=1.0, force_scale=lambda s: (s.m1 + s.m2) * s.g),
                 Coulomb("s", coefficient=lambda s: s.mu2, normal_force=lambda s: s.m2 * s.g,
                         velocity_scale=1.0, force_scale=lambda s: s.m2 * s.g)),
        markers={"top": lambda s: 1000 * ca.vertcat(s.x1 + s.s, 0, 0)})


def test_two_coulomb_coordinates_lose_the_friction_and_viscous_work():
    model = stacked()
    dt = 1e-4
    t = np.arange(0.0, 4.0 + dt / 2, dt)
    res = simulate_user(model, t, x0=[0.12, 0.0, -0.05, 0.0])
    stuck = res.stuck
    # each term sticks and slips, and at times one is stuck while the other slips
    assert stuck[:, 0].any() and stuck[:, 1].any() and (stuck[:, 0] != stuck[:, 1]).any()
    assert (~stuck).any(axis=0).all() and res.n_events >= 8
    E = np.array([sum(float(e) for e in model.energy()(x, [], model.guess)) for x in res.x])
    c1, c2 = model.guess[4], model.guess[5]
    v = res.x[:, 1::2]
    P = -(res.coulomb_force * v).sum(axis=1) + c1 * v[:, 0]**2 + c2 * v[:, 1]**2   # dissipated power, W
    assert np.all(P >= -1e-12)                        # friction and dampers only take energy
    lost = np.concatenate([[0.0], np.cumsum(0.5 * dt * (P[1:] + P[:-1]))])   # trapezoid
    # the trapezoid's error: O(dt^2) on the smooth pieces, and at each stop, where the friction's power has a kink
    # (mu N |v|), about mu N |a| dt^2; 4 s at dt = 1e-4 s: measured 3.9e-8 relative to the 0.46 J lost; bound 1e-6
    rel = np.max(np.abs((E[0] - E) - lost)) / (E[0] - E[-1])
    print(f"two Coulomb terms: {res.n_events} events, energy balance {rel:.2e} of {E[0] - E[-1]:.4f} J lost")
    assert rel < 1e-6, rel


# --- no Coulomb terms -----------------------------------------------------------------------------------
def test_without_coulomb_terms_energy_is_conserved():
    model = wobbler()
    x0 = np.array([1.2, 0.0, 0.05, -0.3, -0.04, 0.2])
    t = np.linspace(0.0, 4.0, 401)
    res = simulate_user(model, t, x0=x0)
    assert res.modes.shape == (401, 0) and res.n_events == 0
    assert np.ptp(res.x[:, 0]) > 2.0 and np.ptp(res.x[:, 2]) > 0.05   # a large swing, the mass wobbling
    E = np.array([sum(float(e) for e in model.energy()(x, [], model.guess)) for x in res.x])
    # DOP853 at rtol 1e-10 (atol 1e-12 of the states' scales) over 11 periods of the spring: measured 1.1e-10
    # relative drift of T + V; bound 1e-9
    drift = np.max(np.abs(E - E[0])) / np.max(np.abs(E))
    print(f"wobbler: energy drift {drift:.2e}")
    assert drift < 1e-9, drift


def _drive(t):
    """The cart-pendulum's inputs: the base u and the length change e, smooth, with their derivatives."""
    w1, w2 = 7.0, 3.0
    return np.array([0.03 * np.sin(w1 * t), 0.03 * w1 * np.cos(w1 * t), -0.03 * w1**2 * np.sin(w1 * t),
                     0.05 * np.sin(w2 * t), 0.05 * w2 * np.cos(w2 * t), -0.05 * w2**2 * np.sin(w2 * t)])


def test_a_known_input_is_the_hand_derived_equations_integrated():
    model = cart_pendulum()
    t = np.linspace(0.0, 5.0, 501)
    x0 = np.array([0.4, 0.0, 0.02, 0.0])
    res = simulate_user(model, t, x0=x0, inputs=_drive)
    ref = solve_ivp(lambda tt, x: _cart_pendulum_by_hand(x, _drive(tt), model.guess), (0.0, 5.0), x0,
                    method="DOP853", t_eval=t, rtol=1e-12, atol=1e-14)
    # the same equations (derived vs typed in) by the same method, at rtol 1e-10 against 1e-12: measured 5.7e-10
    # of each state's largest value; bound 1e-8
    scale = np.max(np.abs(ref.y.T), axis=0)
    err = np.max(np.abs(res.x - ref.y.T) / scale)
    print(f"cart-pendulum: {err:.2e} of the states' ranges")
    assert err < 1e-8, err
    # a smaller step cap: the same solution (measured 5.7e-10 apart; bound 1e-8)
    capped = simulate_user(model, t, x0=x0, inputs=_drive, max_step=0.005)
    assert np.max(np.abs(capped.x - res.x) / scale) < 1e-8


# --- the smooth model converges to the non-smooth one ------------------------------------------------
def test_the_smoothed_ode_converges_to_the_non_smooth_simulation_as_eps_shrinks():
    params = random_rig(1).params
    model = pendulum_slider(paper_preset())
    p = np.array([getattr(params, n) for n in PHYSICAL_NAMES])
    t = np.linspace(0.0, 2.0, 201)
    x0 = _rig_start(params)
    exact = simulate_user(model, t, x0=x0, parameters=_rig_values(params)).x
    assert exact[:, 3].any() and (exact[:, 3] == 0).any()       # it sticks and slips within the 2 s
    x, e = ca.SX.sym("x", 4), ca.SX.sym("eps")
    xdot = model.ode()(x, ca.SX(0, 1), p, e)
    f = ca.Function("f", [x, e], [xdot, ca.jacobian(xdot, x)])
    scale = np.array([1.0, params.omega_s, params.L, params.L * params.omega_s])
    errs = []
    for eps in (1e-2, 1e-3, 1e-4):
        sol = solve_ivp(lambda tt, y, eps=eps: np.asarray(f(y, eps)[0]).ravel(), (0.0, 2.0), x0, method="Radau",
                        t_eval=t, rtol=1e-9, atol=1e-12 * scale,
                        jac=lambda tt, y, eps=eps: np.asarray(f(y, eps)[1]))
        errs.append(np.max(np.abs(sol.y.T - exact) / scale))
    print("smooth vs non-smooth, eps 1e-2, 1e-3, 1e-4:", ", ".join(f"{v:.2e}" for v in errs))
    # a tanh of width eps (of L omega_s) lets the stuck slider creep at speeds ~eps: the error shrinks with eps
    # (of the scales, measured 4.0e-3, 1.1e-3, 1.8e-4: 3.5x and 6.4x a decade); each decade at least 2x, the last
    # below 1e-3
    assert errs[0] > 2 * errs[1] > 4 * errs[2] and errs[2] < 1e-3, errs


# --- guards and bad input -------------------------------------------------------------------------------
def test_max_events_is_a_solver_error():
    with pytest.raises(SolverError, match="more than 3 events"):
        simulate_user(block(), np.linspace(0.0, 3.0, 31), x0=[0.5, 0.0], max_events=3)


def test_the_frame_and_a_start_at_rest():
    model = block()
    res = simulate_user(model, np.linspace(0.0, 1.0, 11))           # x_initial: at rest at 0, stuck for good
    assert np.all(res.x == 0.0) and res.stuck.all() and res.n_events == 0
    frame = res.to_frame()
    assert list(frame.columns) == ["time_s", "x_m", "x_dot_m_s", "mode_x"]
    one = simulate_user(model, [0.5], x0=[0.3, 0.0])                 # one sample: the start
    assert one.x.tolist() == [[0.3, 0.0]] and one.modes.tolist() == [[-1]]


BAD = {
    "x0 wrong length": (dict(x0=[0.1, 0.0, 0.0]), "x0", "2 values"),
    "x0 not finite": (dict(x0=[np.nan, 0.0]), "x0", "finite"),
    "time_s not increasing": (dict(time_s=[0.0, 0.2, 0.1]), "time_s", "time_s[2] <= time_s[1]"),
    "time_s empty": (dict(time_s=[]), "time_s", "at least one"),
    "unknown parameter": (dict(parameters={"mass": 1.0}), "parameters", "'mass'"),
    "inputs to a model without": (dict(inputs=lambda t: np.zeros(3)), "inputs", "no known inputs"),
    "rtol": (dict(rtol=0.0), "rtol", "positive"),
    "atol": (dict(atol=[1e-12]), "atol", "one per state"),
    "max_events": (dict(max_events=0), "max_events", "positive integer"),
    "max_step": (dict(max_step=-1.0), "max_step", "positive"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_naming_the_item(case):
    kw, item, words = BAD[case]
    kw = dict(kw)
    t = kw.pop("time_s", np.linspace(0.0, 1.0, 11))
    with pytest.raises(DataError) as info:
        simulate_user(block(), t, **kw)
    msg = str(info.value)
    assert "\n" not in msg and info.value.field == item and words in msg, msg


def test_inputs_missing_or_wrong_for_a_model_that_has_them():
    model = cart_pendulum()
    t = np.linspace(0.0, 1.0, 11)
    for inputs, words in ((None, "u, u_dot, u_ddot"), (lambda tt: np.zeros(4), "4 values at t = 0 s")):
        with pytest.raises(DataError) as info:
            simulate_user(model, t, inputs=inputs)
        msg = str(info.value)
        assert "\n" not in msg and info.value.field == "inputs" and words in msg, msg
    with pytest.raises(DataError, match="model.*UserModel"):
        simulate_user("pendulum", t)


# --- a normal force of the accelerations: solved exactly, not by fixed-point passes ------------------
@pytest.mark.parametrize("power", [1, 3], ids=["affine", "cubic"])
def test_a_normal_force_of_the_block_s_own_acceleration_is_solved_exactly(power):
    # a block pushed by F while sliding forward, on a surface whose normal force reads its own acceleration:
    # N = m (g + kappa a0 (x_ddot / a0)^power). Affine (power 1): the one linear solve; cubic: Newton's method on it.
    # Either way the acceleration is the root of m a = F - mu N(a), constant while it slides: x = v0 t + a t^2 / 2
    values = dict(m=2.0, F=5.0, mu=0.3, kappa=0.4, g=9.81, a0=2.0)
    model = UserModel(
        name="block", coordinates=(Coordinate("x", unit="m", rigid=True),),
        parameters=tuple(Parameter(n, unit="SI", guess=v) for n, v in values.items()),
        kinetic=lambda s: 0.5 * s.m * s.x_dot**2, potential=lambda s: -s.F * s.x,
        coulomb=(Coulomb("x", coefficient=lambda s: s.mu,
                         normal_force=lambda s: s.m * (s.g + s.kappa * s.a0 * (s.x_ddot / s.a0)**power),
                         velocity_scale=1.0, force_scale=lambda s: s.m * s.g),),
        markers={"block": lambda s: 1000 * ca.vertcat(s.x, 0, 0)})
    assert model._pieces.affine is (power == 1)
    m, F, mu, kappa, g, a0 = values.values()
    # the root by bisection on [-10, 10] m/s^2 (the residual is monotonic there)
    lo, hi = -10.0, 10.0
    for _ in range(200):
        a = 0.5 * (lo + hi)
        lo, hi = (a, hi) if m * a - F + mu * m * (g + kappa * a0 * (a / a0)**power) < 0 else (lo, a)
    t = np.linspace(0.0, 1.0, 11)
    res = simulate_user(model, t, x0=[0.0, 3.0])
    assert np.all(res.modes == 1)                 # still sliding forward at 1 s (a ~ -0.9 m/s^2)
    # a constant acceleration: DOP853 is exact on a quadratic but for rounding (measured 2.2e-15 m; the force
    # 1.5e-15 relative), bounds 1e-12 m and 1e-12;
    # two fixed-point passes (the smoothed ode()) would be off by b^2 e0 ~ 0.04 m/s^2, 0.02 m at 1 s
    np.testing.assert_allclose(res.x[:, 0], 3.0 * t + 0.5 * a * t**2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.coulomb_force[:, 0], m * a - F, rtol=1e-12)


# --- simulated trials on disk -----------------------------------------------------------------------------
def test_a_simulated_trial_written_reads_back(tmp_path):
    from pendulum_rig import read_trial, write_user_trial

    params = paper_preset()
    model = pendulum_slider(params)
    t = np.arange(0, 301) / 100.0                    # 100 Hz, 3 s
    res = simulate_user(model, t, x0=_rig_start(params, theta=0.8))
    clean = np.asarray(model.marker_function().map(t.size)(res.x.T, model.guess)).T
    for suffix in (".c3d", ".csv", ".trc"):
        path = write_user_trial(res, model, None, tmp_path / f"sim{suffix}")
        trial = read_trial(path)
        assert list(trial.markers) == ["slider"] and trial.rate_hz == pytest.approx(100.0)
        np.testing.assert_allclose(trial.time_s, t, rtol=0, atol=1e-9)
        # C3D stores float32 mm (~2e-5 mm at 300 mm: measured 1.5e-5), the text formats 4 decimals of mm
        # (5e-5 mm); bound 1e-4 mm
        np.testing.assert_allclose(trial.markers["slider"], clean, rtol=0, atol=1e-4)
    noisy = read_trial(write_user_trial(res, model, None, tmp_path / "noisy.c3d", noise_mm=0.5, seed=3))
    resid = noisy.markers["slider"] - clean
    # 903 Gaussian samples of std 0.5 mm: their std within 10 % (5 sigma of its sampling error, 2.4 %)
    assert abs(resid.std() / 0.5 - 1) < 0.1 and abs(resid.mean()) < 0.1
    with pytest.raises(DataError, match="file suffix"):
        write_user_trial(res, model, None, tmp_path / "sim.txt")
    with pytest.raises(DataError, match="result"):
        write_user_trial(simulate_user(block(), t[:3]), model, None, tmp_path / "x.c3d")


def test_a_block_on_a_shaking_table_sticks_while_friction_can_carry_it():
    # the block's position s on a table moved by u(t) = A sin(w t) (a known input): m s'' = -m u'' + f, f the
    # friction (N = m g). Stuck exactly while |u''| <= mu g, held by f = m u''; slipping, s' = -u' - mu g sgn t + c
    A, w, m, mu, g = 0.02, 12.0, 0.5, 0.2, 9.81         # peak table acceleration 2.88 m/s^2 > mu g = 1.96
    model = UserModel(
        name="table", coordinates=(Coordinate("s", unit="m", rigid=True, scale=0.01),),
        parameters=tuple(Parameter(n, unit="SI", guess=v) for n, v in dict(m=m, mu=mu, g=g).items()),
        inputs=(Input("u", unit="m", column="table_m"),),
        kinetic=lambda s: 0.5 * s.m * (s.u_dot + s.s_dot)**2, potential=lambda s: 0.0 * s.s,
        coulomb=(Coulomb("s", coefficient=lambda s: s.mu, normal_force=lambda s: s.m * s.g, velocity_scale=1.0,
                         force_scale=lambda s: s.m * s.g),),
        markers={"block": lambda s: 1000 * ca.vertcat(s.s, 0, 0)})

    def table(t):
        return np.array([A * np.sin(w * t), A * w * np.cos(w * t), -A * w**2 * np.sin(w * t)])

    t = np.linspace(0.0, 3.0, 3001)
    res = simulate_user(model, t, x0=[0.0, 0.0], inputs=table)
    U = np.array([table(tt) for tt in t])
    held, mode = res.stuck[:, 0], res.modes[:, 0]
    assert held.any() and (~held).any() and res.n_events >= 10
    # stuck: the friction carries the block, exactly the table's pull, within mu m g (the floor 1e-12 m g)
    np.testing.assert_allclose(res.coulomb_force[held, 0], m * U[held, 2], rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(U[held, 2]) <= mu * g * (1 + 1e-9))
    # slipping: between two samples of one slip, s' + u' changes by -mu g sgn(s') dt, exactly (a constant force);
    # measured 2.3e-13 m/s; bound 1e-9 m/s (rtol 1e-10 of the ~0.3 m/s velocities is 3e-11, with margin)
    same = (mode[1:] == mode[:-1]) & (mode[1:] != 0)
    vel = res.x[:, 1] + U[:, 1]
    step = vel[1:] - vel[:-1] + mu * g * mode[1:] * np.diff(t)
    print(f"shaking table: {res.n_events} events, slip velocity error {np.max(np.abs(step[same])):.2e} m/s")
    assert np.max(np.abs(step[same])) < 1e-9
