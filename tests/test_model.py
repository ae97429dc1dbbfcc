"""Tests of the rig's equations of motion (pendulum_rig.model) against the
hand-written MODEL.md equations and the non-smooth simulator
(pendulum_rig.nonsmooth).

Every tolerance is justified where it is used. Scales used throughout (paper
preset): omega_s = 4.79 rad/s, Omega_r = sqrt(k / m) = 61.4 rad/s, L = 0.316 m,
the slider's Coulomb dead band mu g / Omega_r^2 = 0.124 mm.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from pendulum_rig.errors import DataError
from pendulum_rig.model import (
    PHYSICAL_NAMES,
    ModelOptions,
    build_model,
    coupled_energy,
    coupled_nondimensional_ode,
    coupled_physical_ode,
)
from pendulum_rig.params import PhysicalParameters, paper_preset
from pendulum_rig.nonsmooth import (
    NONSMOOTH_COLUMNS,
    NonsmoothResult,
    coupled_accelerations,
    simulate_nonsmooth,
)

PAPER = paper_preset()
NORMAL_FORCES = ("physical", "paper")
SEED = 20240611


# --- helpers ------------------------------------------------------------------------
def pphys(phys: PhysicalParameters) -> np.ndarray:
    """The fourteen physical parameters in the CasADi functions' order."""
    return np.array([getattr(phys, n) for n in PHYSICAL_NAMES], dtype=float)


def undamped(phys: PhysicalParameters) -> PhysicalParameters:
    return phys.replace(c_theta=0.0, d=0.0, c_r=0.0, mu=0.0)


def random_rigs(rng: np.random.Generator, n: int) -> list[PhysicalParameters]:
    """Paper preset with every parameter scaled by an independent factor in [1/2, 2].

    Independent factors matter: the preset has k1 = k2, so a k1/k2 mix-up
    would pass on it alone.
    """
    base = PAPER.to_dict()
    rigs = []
    while len(rigs) < n:
        vals = {k: v * math.exp(rng.uniform(-math.log(2), math.log(2))) for k, v in base.items()}
        try:
            rigs.append(PhysicalParameters(**vals))
        except DataError:  # pragma: no cover - every draw is valid, kept as a guard
            continue
    return rigs


def random_states(rng: np.random.Generator, phys: PhysicalParameters, n: int, *,
                  min_qdot: float = 1e-3) -> np.ndarray:
    """Random states (n, 4) with slider speed |r_dot| >= min_qdot L omega_s."""
    L, ws = phys.L, phys.omega_s
    th = rng.uniform(-math.pi, math.pi, n)
    thd = rng.uniform(-3.0, 3.0, n) * ws
    r = L * (1.0 + rng.uniform(-0.3, 0.3, n))
    speed = 10.0 ** rng.uniform(math.log10(min_qdot), 0.0, n) if min_qdot > 0 else rng.uniform(0.0, 1.0, n)
    rd = rng.choice([-1.0, 1.0], n) * speed * L * ws
    return np.column_stack([th, thd, r, rd])


def eval_map(f: ca.Function, X: np.ndarray, p: np.ndarray, eps: float) -> np.ndarray:
    """Evaluate ``f(x, p, eps)`` at every row of X; returns (n, 4)."""
    n = X.shape[0]
    F = f.map(n)
    return np.asarray(F(X.T, np.tile(p[:, None], (1, n)), eps)).T


def accel_scale(phys: PhysicalParameters) -> float:
    """Largest acceleration term, m/s^2: the spring force k L per unit mass, plus g."""
    return phys.g + phys.k * phys.L / phys.m


def energy_along(X: np.ndarray, phys: PhysicalParameters) -> np.ndarray:
    KE, PE = coupled_energy().map(X.shape[0])(X.T, pphys(phys))
    return np.asarray(KE + PE).ravel()


def zero_crossing_omega(t: np.ndarray, y: np.ndarray) -> float:
    """Angular frequency from the first and last zero crossings (linear interpolation)."""
    neg = np.signbit(y)
    i = np.nonzero(neg[:-1] != neg[1:])[0]
    tc = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
    assert tc.size >= 10, "too few crossings to measure a frequency"
    return math.pi * (tc.size - 1) / (tc[-1] - tc[0])


# --- 1. Lagrange-derived equations = hand-written MODEL.md equations ------------------------
@pytest.mark.parametrize("normal_force", NORMAL_FORCES)
def test_lagrange_equations_equal_hand_written(normal_force):
    rng = np.random.default_rng(SEED)
    opts = ModelOptions(normal_force=normal_force)
    f_phys = coupled_physical_ode(opts)
    model = build_model("coupled", opts)
    # eps = 1e-9 with |q'| = |r_dot| / (L omega_s) >= 1e-3: tanh(q'/eps) = tanh(1e6) is
    # exactly +-1 in double precision, and sqrt(n^2 + eps^2) differs from |n| by at
    # most eps = 1e-9 (in units of m g), i.e. a friction error <= mu g 1e-9 ~ 5e-10 m/s^2.
    eps = 1e-9
    for phys in [PAPER] + random_rigs(rng, 15):
        X = random_states(rng, phys, 40)
        thdd, rdd = coupled_accelerations(X, phys, normal_force=normal_force)
        ref = np.column_stack([X[:, 1], thdd, X[:, 3], rdd])
        got_phys = eval_map(f_phys, X, pphys(phys), eps)
        p_nd = phys.to_nondimensional().to_vector()
        got_model = np.asarray(model.ode.map(X.shape[0])(X.T, np.zeros((2, X.shape[0])),
                                                          np.tile(p_nd[:, None], (1, X.shape[0])), eps)).T
        # Tolerance 1e-10 of the largest acceleration term (k L / m + g ~ 1200 m/s^2):
        # roundoff is ~1e-16 per operation, amplified by the cancellation between the
        # spring force k (r - l1) and k2 b + m g (a factor gamma ~ 120) -> ~1e-13; the
        # nondimensional route adds a few more roundings; the smoothing error above is
        # ~5e-10 m/s^2 << 1.2e-7 m/s^2. A real slip is 1e5 times larger: e.g. 2 r_dot
        # theta_dot -> r_dot theta_dot in N moves r_ddot by mu |r_dot theta_dot|, median
        # 1e-2 m/s^2 over these states.
        tol = 1e-10 * accel_scale(phys)
        np.testing.assert_allclose(got_phys, ref, rtol=0, atol=tol)
        np.testing.assert_allclose(got_model, ref, rtol=0, atol=tol)
        # an imposed slip direction (the slider at rest about to move) is the same physics
        s = rng.choice([-1.0, 1.0], X.shape[0])
        X0 = X.copy()
        X0[:, 3] = 0.0
        thdd0, rdd0 = coupled_accelerations(X0, phys, normal_force=normal_force, friction_sign=s)
        X_eps = X0.copy()
        X_eps[:, 3] = s * 1e-9 * phys.L * phys.omega_s  # q' = 1e-9 = 1000 eps_tiny: tanh is +-1
        got = eval_map(f_phys, X_eps, pphys(phys), 1e-12)
        # r_dot = 1e-9 L omega_s moves the terms linear in r_dot (Coriolis 2 m r r_dot
        # theta_dot, viscous c_r r_dot, 2 r_dot theta_dot in N) by 1e-9 of their size at
        # r_dot = L omega_s, i.e. by < 1e-9 of the scale; sqrt(n^2 + 1e-24) is |n| to 1e-12.
        np.testing.assert_allclose(got[:, 1], thdd0, rtol=0, atol=1e-9 * accel_scale(phys))
        np.testing.assert_allclose(got[:, 3], rdd0, rtol=0, atol=1e-9 * accel_scale(phys))


@pytest.mark.parametrize("normal_force", NORMAL_FORCES)
def test_nondimensional_form_equals_physical_form(normal_force):
    rng = np.random.default_rng(SEED + 1)
    opts = ModelOptions(normal_force=normal_force)
    f_phys = coupled_physical_ode(opts)
    f_nd = coupled_nondimensional_ode(opts)
    # eps = 1e-3 and slider speeds down to 0: eps acts on q' = r_dot / (L omega_s) and
    # n = N / (m g) in both forms, so the smoothed models must agree too, not only
    # the sign-exact limit.
    eps = 1e-3
    for phys in [PAPER] + random_rigs(rng, 15):
        X = random_states(rng, phys, 40, min_qdot=0.0)
        nd = phys.to_nondimensional()
        L, ws = nd.L, nd.omega_s
        Z = np.column_stack([X[:, 0], X[:, 1] / ws, (X[:, 2] - L) / L, X[:, 3] / (L * ws)])
        zdot = eval_map(f_nd, Z, nd.to_vector()[:7], eps)
        xdot = eval_map(f_phys, X, pphys(phys), eps)
        scaled = np.column_stack([ws * zdot[:, 0], ws**2 * zdot[:, 1], L * ws * zdot[:, 2], L * ws**2 * zdot[:, 3]])
        # same 1e-10-of-scale argument as above; here there is no smoothing difference at all
        tol = 1e-10 * accel_scale(phys)
        np.testing.assert_allclose(scaled, xdot, rtol=0, atol=tol)


# --- 2. conservative limit: energy, equilibrium, linear frequencies -----------------------
def test_energy_conserved_without_damping():
    phys = undamped(PAPER)
    model = build_model("coupled")
    t = np.linspace(0.0, 20.0, 2001)  # 20 s at 100 Hz
    substeps = 4
    x0 = [0.5, 0.0, 1.01 * phys.L, 0.0]  # large swing, slider 1 % off its rest
    X = model.simulate(x0, phys, t, substeps=substeps)
    E = energy_along(X, phys)
    E_star = energy_along(np.array([[0.0, 0.0, phys.L, 0.0]]), phys)[0]
    drift = (E - E[0]) / (E[0] - E_star)
    # RK4 on a linear oscillator multiplies the mode's energy by
    # |R(i y)|^2 = 1 - y^6 / 72 + y^8 / 576 per step, y = omega h. The slider mode
    # (Omega_r h = 61.4 * 0.0025 = 0.15) loses y^6/72 = 1.8e-7 of its energy per step, over
    # 8000 steps 1.4e-3 of E_r = 1/2 k (0.01 L)^2; the pendulum mode (omega_s h = 0.012)
    # loses 4e-14 per step, nothing. Factor 2: the swinging pendulum also feeds the slider
    # mode (quasi-static response, parametric exchange); measured drift / estimate = 1.2.
    h = (t[1] - t[0]) / substeps
    n_steps = (t.size - 1) * substeps
    E_r = 0.5 * phys.k * (0.01 * phys.L) ** 2
    bound = 2.0 * n_steps * (phys.Omega_r * h) ** 6 / 72.0 * E_r / (E[0] - E_star)
    assert np.max(np.abs(drift)) < bound
    # RK4's error here is dissipative, never a gain: the energy stays below its start
    # (up to 1e-3 of the bound, a margin for the nonlinear, non-modal part of the error)
    assert drift.max() <= 1e-3 * bound
    # and the drift is RK4's, not a missing or extra term: with eight times the
    # substeps (y^6 / 72 drops by 8^5 per unit time) it must shrink by > 1000
    X8 = model.simulate(x0, phys, t, substeps=8 * substeps)
    drift8 = (energy_along(X8, phys) - E[0]) / (E[0] - E_star)
    assert np.max(np.abs(drift8)) < np.max(np.abs(drift)) / 1000.0


def test_static_equilibrium_is_r_equal_L():
    rng = np.random.default_rng(SEED + 2)
    xs = ca.SX.sym("x", 4)
    for phys in [PAPER] + random_rigs(rng, 10):
        x_star = np.array([0.0, 0.0, phys.L, 0.0])
        scale = accel_scale(phys)
        # a fixed point of both Lagrange-derived forms (with damping and friction on:
        # at rest every dissipative force vanishes; tanh(0) = 0 for any eps)
        for opts in (ModelOptions(normal_force="physical"), ModelOptions(normal_force="paper")):
            xdot = np.asarray(coupled_physical_ode(opts)(x_star, pphys(phys), 1e-3)).ravel()
            p_nd = phys.to_nondimensional().to_vector()
            xdot_m = np.asarray(build_model("coupled", opts).ode(x_star, [0.0, 0.0], p_nd, 1e-3)).ravel()
            # roundoff only: r_ddot = (m g - k (L - l1) + k2 b) / m cancels terms of size
            # k L / m to ~1e-16 relative; 1e-12 of the scale leaves a 1e4 margin, while an
            # error of 1 um in L would give k 1e-6 / m ~ 4e-3 m/s^2 (3e-6 of the scale).
            assert np.all(np.abs(xdot) < 1e-12 * scale), xdot
            assert np.all(np.abs(xdot_m) < 1e-12 * scale), xdot_m
        # the potential is stationary there and its curvature gives the linear frequencies
        KE, PE = coupled_energy()(xs, pphys(phys))
        grad = np.asarray(ca.Function("g", [xs], [ca.gradient(PE, xs)])(x_star)).ravel()
        H = np.asarray(ca.Function("h", [xs], [ca.hessian(PE, xs)[0]])(x_star))
        M = np.asarray(ca.Function("m", [xs], [ca.hessian(KE, xs)[0]])(x_star))
        # gradient: dPE/dr = m g - k (L - l1) + k2 b, terms of size k L ~ 135 N; 1e-12 of that
        assert np.all(np.abs(grad) < 1e-12 * phys.k * phys.L), grad
        # curvature diag((M Rc + m L) g, k) and mass diag(It, m) (to roundoff, 1e-12
        # relative): omega_s^2 = H_thth / It and Omega_r^2 = k / m as params defines them
        np.testing.assert_allclose(H[0, 0] / M[1, 1], phys.omega_s**2, rtol=1e-12)
        np.testing.assert_allclose(H[2, 2] / M[3, 3], phys.Omega_r**2, rtol=1e-12)
        assert abs(H[0, 2]) < 1e-12 * H[0, 0]  # m g sin(0) = 0: modes decoupled at linear order
        assert np.all(np.linalg.eigvalsh(H[np.ix_([0, 2], [0, 2])]) > 0)  # a stable minimum


@pytest.mark.parametrize("case", ["locked", "coupled_theta", "slider", "coupled_r"])
def test_small_amplitude_frequencies(case):
    phys = undamped(PAPER)
    t = np.linspace(0.0, 20.0, 2001)  # 20 s at 100 Hz, RK4 with 4 substeps (h = 2.5 ms)
    if case == "locked":
        X = build_model("locked").simulate([0.01, 0.0], phys, t, substeps=4)
        y, omega = X[:, 0], phys.omega_s
    elif case == "slider":
        X = build_model("slider").simulate([1e-3, 0.0], phys, t, substeps=4)
        y, omega = X[:, 0], phys.Omega_r
    else:
        # both modes excited at once; they decouple at linear order (MODEL.md)
        X = build_model("coupled").simulate([0.01, 0.0, phys.L * (1 + 1e-3), 0.0], phys, t, substeps=4)
        y, omega = (X[:, 0], phys.omega_s) if case == "coupled_theta" else (X[:, 2] - phys.L, phys.Omega_r)
    measured = zero_crossing_omega(t, y)
    # 0.5 % is the spec. What the measurement itself can miss is far smaller:
    # amplitude softening A^2 / 16 = 6e-6 (A = 0.01 rad); RK4's phase error
    # (omega h)^4 / 120 <= 5e-6; linear interpolation of a crossing errs by at most
    # ~(omega dt)^2 dt / 24 ~ 1.5e-4 s at 10 samples per slider period, over a 20 s span
    # <= 2e-5 relative; the other mode's second-order imprint (q ~ theta^2 / (2 gamma)
    # ~ 4e-7 vs 1e-3) shifts crossings by ~1e-4 of a period.
    assert measured == pytest.approx(omega, rel=5e-3)
    # so hold it to that budget too (measured 6e-6 to 1e-5): a 1 % slip in a stiffness
    # or an inertia (0.5 % in frequency) would pass the spec check above but not this
    assert measured == pytest.approx(omega, rel=1e-4)


# --- 3. RK4 is 4th order -------------------------------------------------------------------
def test_rk4_is_fourth_order():
    phys = PAPER.replace(mu=0.0)  # smooth right-hand side (no Coulomb term); damping kept
    t = np.linspace(0.0, 2.0, 201)
    x0 = [0.5, 0.0, 1.01 * phys.L, 0.0]
    # the fine reference: the independent DOP853 simulator at rtol 1e-12, whose error
    # (~1e-11 of the scales) is 1e5 below the finest RK4 error below (~5e-6)
    ref = simulate_nonsmooth("coupled", x0, phys, t, rtol=1e-12, atol=1e-14).states
    scale = np.array([1.0, phys.omega_s, phys.L, phys.L * phys.omega_s])
    model = build_model("coupled")
    errs = []
    for substeps in (2, 4, 8):  # h = 5, 2.5, 1.25 ms: Omega_r h = 0.31, 0.15, 0.077
        X = model.simulate(x0, phys, t, substeps=substeps)
        errs.append(np.max(np.abs(X - ref) / scale))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # global error C h^4 (1 + O(Omega_r h)): with Omega_r h <= 0.31 the next term moves
    # the observed order by at most ~0.3 (measured 3.99 and 4.01); an order-3 or
    # order-5 scheme would fall outside [3.7, 4.3].
    assert np.all((orders > 3.7) & (orders < 4.3)), (errs, orders)


# --- 4. smooth model -> non-smooth reference as eps -> 0 -------------------------------------
def test_smooth_coupled_converges_to_reference():
    phys = PAPER
    t = np.linspace(0.0, 10.0, 1001)
    x0 = [0.4, 0.0, phys.L, 0.0]
    ref = simulate_nonsmooth("coupled", x0, phys, t)
    assert ref.stuck.any()  # the slider does stick at times: a real stick-slip test
    model = build_model("coupled")
    e_th, e_r = [], []
    # substeps keep RK4 stable on the stiff friction slope mu (beta/alpha) n / eps:
    # at eps = 1e-4 it is ~300 1/s, h = 0.625 ms, h lambda ~ 0.2 (RK4 limit 2.8)
    for eps, substeps in ((1e-1, 8), (1e-2, 8), (1e-3, 8), (1e-4, 16)):
        X = model.simulate(x0, phys, t, substeps=substeps, eps=eps)
        e_th.append(np.max(np.abs(X[:, 0] - ref.states[:, 0])))
        e_r.append(np.max(np.abs(X[:, 2] - ref.states[:, 2])))
    assert np.all(np.diff(e_th) < 0), e_th
    assert np.all(np.diff(e_r) < 0), e_r
    # Where the reference sticks, the smooth slider creeps (tanh is a steep viscous law
    # near r_dot = 0), so the r error is a fraction of the stuck offset, itself of the
    # order of the dead band mu m g / k = 0.124 mm. At eps = 1e-4 it must be below a
    # tenth of that (measured 4.9 um = 0.04) and theta, driven through the alpha / beta
    # coupling, below 3e-6 rad (measured 1.0e-6; 3.5e-5 at eps = 0.1).
    dead_band = phys.mu * phys.m * phys.g / phys.k
    assert e_r[-1] < 0.1 * dead_band, e_r
    assert e_th[-1] < 3e-6, e_th


def test_smooth_slider_converges_to_reference():
    phys = PAPER
    w_r, D = phys.Omega_r, phys.mu * phys.g / phys.Omega_r**2  # D: Coulomb dead band, m
    t = np.linspace(0.0, 1.0, 1001)  # 1 kHz: ~100 samples per slider period
    x0 = [10.3 * D, 0.0]
    ref = simulate_nonsmooth("slider", x0, phys, t)
    # the slider visibly sticks: stuck samples, and it rests inside the dead band
    assert ref.stuck.any() and ref.stuck[-1]
    assert abs(ref.states[-1, 0]) <= D and ref.states[-1, 1] == 0.0
    t_stick = t[np.argmax(ref.stuck)]
    model = build_model("slider")
    errs = []
    # substeps: the friction slope mu g / (eps L omega_s) = 0.31 / eps 1/s; h lambda <= 2
    for eps, substeps in ((1e-1, 4), (1e-2, 4), (1e-3, 4), (1e-4, 8), (1e-5, 32)):
        X = model.simulate(x0, phys, t, substeps=substeps, eps=eps)
        errs.append(np.max(np.abs(X[:, 0] - ref.states[:, 0])))
    assert np.all(np.diff(errs) < 0), np.array(errs) / D
    # Creep law: once stuck at x_s the smooth slider obeys k x = -mu m g tanh(x_dot / (eps
    # L omega_s)) ~ -(mu m g / (eps L omega_s)) x_dot, so it relaxes to 0 at the rate
    # lambda = Omega_r^2 eps L omega_s / (mu g) (0.12 1/s at eps = 1e-5). Its error
    # at the end is |x_s| (1 - exp(-lambda (t_end - t_stick))) (0.021 D predicted and
    # measured); bound 1.5 times that, covering the slip-phase error (~1e-3 D).
    lam = w_r**2 * 1e-5 * phys.L * phys.omega_s / (phys.mu * phys.g)
    creep = abs(ref.states[-1, 0]) * (1.0 - math.exp(-lam * (t[-1] - t_stick)))
    assert errs[-1] < 1.5 * creep, (errs[-1] / D, creep / D)
    assert errs[-1] < 0.05 * D


@pytest.mark.slow
def test_smooth_paper_friction_converges_only_for_tiny_eps():
    # The literal paper friction -mu m g sin(theta) tanh(q'/eps) is an anti-damper near
    # r_dot = 0 whenever theta < 0, so the smooth model needs far smaller eps than the
    # physical form (its error is flat, ~0.9 mm, from eps = 0.1 to 1e-4). Substeps keep
    # h |lambda| < 1.2 on the slope 0.064 |sin theta| / eps per unit tau.
    phys = PAPER
    t = np.linspace(0.0, 10.0, 1001)
    x0 = [0.4, 0.0, phys.L, 0.0]
    ref = simulate_nonsmooth("coupled", x0, phys, t, normal_force="paper")
    model = build_model("coupled", ModelOptions(normal_force="paper"))
    e_r = []
    for eps, substeps in ((1e-4, 16), (1e-5, 128), (1e-6, 1024)):
        X = model.simulate(x0, phys, t, substeps=substeps, eps=eps)
        e_r.append(np.max(np.abs(X[:, 2] - ref.states[:, 2])))
    dead_band = phys.mu * phys.m * phys.g / phys.k
    # error ~ linear in eps once small: >= 5x per decade (measured 7.0x, 11.6x), and at
    # eps = 1e-6 below a quarter of the dead band (measured 10.7 um = 0.09)
    assert e_r[0] / e_r[1] > 5 and e_r[1] / e_r[2] > 5, e_r
    assert e_r[-1] < 0.25 * dead_band, e_r


# --- 5. friction power: the paper form injects energy, the physical form never ----------------
def friction_power(X: np.ndarray, phys: PhysicalParameters, normal_force: str, eps: float) -> np.ndarray:
    """r_dot times the Coulomb force, from the CasADi model (mu on minus mu off).

    theta_ddot does not involve the friction, so m (r_ddot(mu) - r_ddot(0)) is the
    friction force exactly."""
    f = coupled_physical_ode(ModelOptions(normal_force=normal_force))
    on = eval_map(f, X, pphys(phys), eps)
    off = eval_map(f, X, pphys(phys.replace(mu=0.0)), eps)
    return X[:, 3] * phys.m * (on[:, 3] - off[:, 3])


def test_friction_power_at_random_states():
    rng = np.random.default_rng(SEED + 3)
    for phys in [PAPER] + random_rigs(rng, 5):
        X = random_states(rng, phys, 400)
        sin_th = np.sin(X[:, 0])
        # model, both smoothing widths; the hand-written form as a cross-check
        for eps in (1e-9, 1e-2):
            P_phys = friction_power(X, phys, "physical", eps)
            P_paper = friction_power(X, phys, "paper", eps)
            # physical: -mu N |r_dot| with N >= 0, exactly <= 0 for any eps; the
            # subtraction on - off leaves roundoff ~1e-16 of the r_ddot scale
            # times |r_dot|, so allow 1e-12 of (scale * m * |r_dot|)
            slack = 1e-12 * accel_scale(phys) * phys.m * np.abs(X[:, 3])
            assert np.all(P_phys <= slack)
            # paper: -mu m g sin(theta) sgn(r_dot) r_dot > 0 exactly where sin(theta) < 0
            # (the states keep |r_dot| >= 1e-3 L omega_s, |sin theta| > roundoff)
            big = np.abs(sin_th) > 1e-6
            assert np.all(P_paper[big & (sin_th < 0)] > slack[big & (sin_th < 0)])
            assert np.all(P_paper[big & (sin_th > 0)] < -slack[big & (sin_th > 0)])
        for nf in NORMAL_FORCES:
            _, r_on = coupled_accelerations(X, phys, normal_force=nf)
            _, r_off = coupled_accelerations(X, phys.replace(mu=0.0), normal_force=nf)
            P = X[:, 3] * phys.m * (r_on - r_off)
            if nf == "physical":
                assert np.all(P <= slack)
            else:
                assert np.all(P[sin_th < -1e-6] > 0) and np.all(P[sin_th > 1e-6] < 0)


@pytest.mark.parametrize("simulator", ["smooth", "nonsmooth"])
def test_energy_with_friction_only(simulator):
    phys = PAPER.replace(c_theta=0.0, d=0.0, c_r=0.0)  # friction is the only non-conservative force
    t = np.linspace(0.0, 10.0, 1001)
    x0 = [0.4, 0.0, 1.02 * phys.L, 0.0]  # slider excited so that it slides a lot
    E_star = energy_along(np.array([[0.0, 0.0, phys.L, 0.0]]), phys)[0]
    steps = {}
    for nf in NORMAL_FORCES:
        if simulator == "smooth":
            X = build_model("coupled", ModelOptions(normal_force=nf)).simulate(x0, phys, t, substeps=8, eps=1e-3)
        else:
            X = simulate_nonsmooth("coupled", x0, phys, t, normal_force=nf).states
        E = energy_along(X, phys) - E_star
        steps[nf] = np.diff(E) / E[0]
    # Tolerance 1e-9 of the energy per 10 ms sample: the smooth run's RK4 error (8
    # substeps) is ~1e-10 per sample and dissipative (energy test above); the reference's
    # is set by rtol = 1e-10 (+4e-11 at worst on other runs). Measured here: every
    # physical step loses >= 7e-7. The paper form must gain energy by 1e4 times the
    # tolerance in some sample (measured 2.8e-4), and it even ends above its start
    # (+0.12 % after 10 s, against -2.7 % for the physical form).
    assert steps["physical"].max() < 1e-9
    assert steps["paper"].max() > 1e-5
    assert steps["physical"].sum() < 0
    assert steps["paper"].sum() > steps["physical"].sum()


# --- 6. the non-smooth simulator itself ------------------------------------------------------------
def coulomb_closed_form(t: np.ndarray, X0: float, w: float, D: float):
    """Undamped Coulomb oscillator from rest at X0: piecewise cosines about -+D."""
    x = np.empty_like(t)
    v = np.empty_like(t)
    stuck = np.zeros(t.size, dtype=bool)
    xn, tn, n = X0, 0.0, 0
    while abs(xn) > D:
        xc = math.copysign(D, xn)  # moving towards -sgn(xn): friction centre at +D sgn(xn)
        te = tn + math.pi / w
        m = (t >= tn) & (t <= te)
        x[m] = xc + (xn - xc) * np.cos(w * (t[m] - tn))
        v[m] = -(xn - xc) * w * np.sin(w * (t[m] - tn))
        xn, tn, n = 2 * xc - xn, te, n + 1
    m = t > tn
    x[m], v[m], stuck[m] = xn, 0.0, True
    return x, v, stuck, xn, tn, n


def test_reference_slider_matches_closed_form_coulomb_decay():
    phys = PAPER.replace(c_r=0.0)
    w, D = phys.Omega_r, phys.mu * phys.g / phys.Omega_r**2
    X0 = 10.3 * D
    half = math.pi / w
    # a 1 kHz grid plus the exact extremum times n pi / w
    t = np.unique(np.concatenate([np.linspace(0.0, 0.6, 601), half * np.arange(6)]))
    res = simulate_nonsmooth("slider", [X0, 0.0], phys, t)
    x, v, stuck, x_rest, t_rest, n_half = coulomb_closed_form(t, X0, w, D)
    assert n_half == 5 and res.n_events == 5  # 10.3 -> 8.3 -> ... -> 0.3 D: five half cycles
    # rtol = 1e-10: step ends are that accurate, the 7th-order dense output between them
    # ~10x less (measured 1.1e-9 X0 at worst); 1e-8 X0 is a 10x margin, while a wrong
    # dead band or a missed or extra event is off by ~D = 0.1 X0
    np.testing.assert_allclose(res.states[:, 0], x, rtol=0, atol=1e-8 * X0)
    np.testing.assert_allclose(res.states[:, 1], v, rtol=0, atol=1e-8 * X0 * w)
    # amplitude drops by 4 mu g / w^2 per full cycle (2 per half cycle)
    ext = np.array([res.states[np.argmin(np.abs(t - k * half)), 0] for k in range(6)])
    np.testing.assert_allclose(np.abs(ext[:-2]) - np.abs(ext[2:]), 4 * D, rtol=1e-8)
    # rest inside the dead band, stuck exactly from the fifth extremum on
    assert abs(res.states[-1, 0]) <= D
    assert res.states[-1, 0] == pytest.approx(x_rest, abs=1e-8 * X0)  # -0.3 D
    after = t > t_rest + 1e-9
    assert np.all(res.stuck[after]) and not np.any(res.stuck[t < t_rest - 1e-9])


def test_reference_locked_matches_model():
    phys = PAPER
    t = np.linspace(0.0, 10.0, 1001)
    ref = simulate_nonsmooth("locked", [0.5, 0.0], phys, t)
    X = build_model("locked").simulate([0.5, 0.0], phys, t, substeps=4)
    # RK4 global error ~ (omega_s h)^4 omega_s T / 120 * A ~ 1e-9 rad (omega_s h = 0.012);
    # 1e-7 rad leaves a margin of 100, while a wrong hat_delta1 = 2 zeta omega (e.g. the
    # paper's omega_n^2) would differ by > 1e-3 rad within 10 s
    err = np.abs(X - ref.states)
    assert err[:, 0].max() < 1e-7 and err[:, 1].max() < 1e-7 * phys.omega_s, err.max(0)
    assert not ref.stuck.any() and ref.n_events == 0


def test_reference_rest_and_frame():
    phys = PAPER
    t = np.linspace(0.0, 1.0, 11)
    res = simulate_nonsmooth("coupled", [0.0, 0.0, phys.L, 0.0], phys, t)
    # at the static equilibrium nothing moves and the slider is held (no event storm)
    assert isinstance(res, NonsmoothResult) and res.n_events == 0 and res.stuck.all()
    np.testing.assert_allclose(res.states, np.tile([0.0, 0.0, phys.L, 0.0], (t.size, 1)), atol=1e-15)
    frame = res.to_frame()
    assert list(frame.columns) == ["time_s", *NONSMOOTH_COLUMNS["coupled"], "stuck"]
    assert list(frame.columns) == ["time_s", *build_model("coupled").state_names, "stuck"]
    assert frame["stuck"].dtype == bool and frame.shape == (t.size, 6)
    s = simulate_nonsmooth("slider", [0.0, 0.0], phys, t).to_frame()
    assert list(s.columns) == ["time_s", "x_m", "x_dot_m_s", "stuck"]


@pytest.mark.parametrize("kwargs, field", [
    (dict(kind="pendulum"), "kind"),
    (dict(x0=[0.1, 0.0]), "x0"),
    (dict(time_s=[0.0, 0.2, 0.1]), "time_s"),
    (dict(time_s=[0.0, 0.1, 0.1]), "time_s"),
    (dict(time_s=[]), "time_s"),
    (dict(normal_force="normal"), "normal_force"),
    (dict(x0=[0.1, 0.0, np.nan, 0.0]), "x0"),
])
def test_reference_bad_arguments(kwargs, field):
    args = dict(kind="coupled", x0=[0.1, 0.0, PAPER.L, 0.0], phys=PAPER, time_s=[0.0, 0.1, 0.2])
    args.update(kwargs)
    with pytest.raises(DataError) as info:
        simulate_nonsmooth(args.pop("kind"), args.pop("x0"), args.pop("phys"), args.pop("time_s"), **args)
    assert info.value.field == field
    with pytest.raises(DataError):
        coupled_accelerations([0.1, 0.0, PAPER.L], PAPER)
    with pytest.raises(DataError):
        coupled_accelerations([0.1, 0.0, PAPER.L, 0.0], PAPER, friction_sign=0.5)


def test_equivalent_pendulum_follows_the_coupled_rig_quasi_statically():
    # Paper Eqs. (9)-(10): with the slider undamped and started at its quasi-static
    # position, the equivalent pendulum's q_bar(theta, theta') tracks the coupled slider.
    # The slider is 12.8x faster than the swing, so the neglected slider inertia is
    # O((omega_theta/omega_q)^2) ~ 0.6 %: measured 2.3 % of the elongation's range (7 um of
    # 0.30 mm), bound 5 %; r = L (the locked pendulum's assumption) misses it by ~40 %.
    from pendulum_rig import build_model, paper_nondimensional

    p = paper_nondimensional().replace(eta=0.0, mu=0.0)
    eq, co = build_model("equivalent"), build_model("coupled")
    t = np.arange(0.0, 5.0, 0.005)
    th0 = 0.3
    r0 = float(eq.outputs([th0, 0.0], p.to_vector()))
    xe = eq.simulate([th0, 0.0], p, t)
    xc = co.simulate([th0, 0.0, r0, 0.0], p, t)
    r_eq = np.array([float(eq.outputs(x, p.to_vector())) for x in xe])
    span = np.ptp(xc[:, 2])
    assert np.abs(r_eq - xc[:, 2]).max() < 0.05 * span
    assert np.abs(p.L - xc[:, 2]).max() > 0.3 * span
    assert np.abs(xe[:, 0] - xc[:, 0]).max() < 5e-4  # rad, on a 0.3 rad swing over 4 cycles
