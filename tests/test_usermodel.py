"""Bring your own rig (issue 24, step A): a model by its Lagrangian, its derived equations against
hand-derived ones and the built-in rig's, energy, known inputs, the estimators on user models, and
every validation error as one line naming the file and the item. Seeded throughout."""

import textwrap
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from mhe import MHEOptions, MovingHorizonEstimator, WindowOptions
from pendulum_rig import (Coordinate, Coulomb, DataError, Input, Parameter, UserModel, ekf, load_model, paper_preset,
                          rig_model, user_state_space)
from pendulum_rig.geometry import marker_functions
from pendulum_rig.model import PHYSICAL_NAMES, coupled_physical_ode
from pendulum_rig.random_rig import random_rig


# --- the built-in rig written with the API -------------------------------------------------------
def _I0(s):
    return s.Jc + s.M * s.Rc**2 + s.Ic


def _L(s):
    return s.l1 + (s.k2 * s.b + s.m * s.g) / (s.k1 + s.k2)


def _L_omega_s(s):
    """The rig's velocity scale ``L omega_s`` (MODEL.md), from the physical parameters."""
    L = _L(s)
    return L * ca.sqrt(s.g * (s.M * s.Rc + s.m * L) / (_I0(s) + s.m * L**2))


def pendulum_slider(params, geometry=None):
    """The pendulum with its spring-loaded slider in the fourteen physical parameters; the slider
    marker through the rig's geometry (``geometry``: a Geometry) or a plain one."""
    slider = marker_functions()["slider"]
    g8 = None if geometry is None else ca.DM(geometry.to_vector())

    def marker(s):
        if g8 is None:
            return 1000 * ca.vertcat(s.r * ca.sin(s.theta), 0, -s.r * ca.cos(s.theta))
        return slider(s.theta, s.r, g8)

    return UserModel(
        name="pendulum-slider",
        # the slider declared first: the state still puts the rigid coordinate first
        coordinates=(Coordinate("r", unit="m", initial=params.L, scale=1e-3),
                     Coordinate("theta", unit="rad", rigid=True, scale=0.1)),
        parameters=tuple(Parameter(n, unit="SI", guess=getattr(params, n), bounds=(0.0, 1e3), fitted=n != "g")
                         for n in PHYSICAL_NAMES),
        kinetic=lambda s: 0.5 * (_I0(s) + s.m * s.r**2) * s.theta_dot**2 + 0.5 * s.m * s.r_dot**2,
        potential=lambda s: (-(s.M * s.Rc + s.m * s.r) * s.g * ca.cos(s.theta) + 0.5 * s.k1 * (s.r - s.l1)**2
                             + 0.5 * s.k2 * (s.l1 + s.b - s.r)**2),
        dissipation=lambda s: 0.5 * s.c_theta * s.theta_dot**2 + 0.5 * s.c_r * s.r_dot**2,
        forces=lambda s: {"theta": -s.d * ca.fabs(s.theta_dot) * s.theta_dot},
        coulomb=(Coulomb("r", coefficient=lambda s: s.mu,
                         normal_force=lambda s: s.m * (s.g * ca.sin(s.theta) + s.r * s.theta_ddot
                                                       + 2 * s.r_dot * s.theta_dot),
                         velocity_scale=_L_omega_s, force_scale=lambda s: s.m * s.g),),
        markers={"slider": marker})


def _random_states(rng, params, n):
    """``n`` states over the rig's whole range: any angle, up to 3 omega_s, the slider +-30 % of L at
    up to 2 L omega_s (so the friction's tanh is seen both saturated and in its ramp)."""
    L, ws = params.L, params.omega_s
    return np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n) * ws,
                            L * (1 + rng.uniform(-0.3, 0.3, n)), rng.uniform(-2, 2, n) * L * ws])


@pytest.mark.parametrize("seed", [None, 0, 1, 2, 3, 4], ids=lambda s: "paper" if s is None else f"rig{s}")
def test_the_rig_written_as_a_user_model_is_coupled_physical_ode(seed):
    params = paper_preset() if seed is None else random_rig(seed).params
    model = pendulum_slider(paper_preset())          # one model: the parameters are the ode's input
    assert model.state_names == ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")
    ode, ref = model.ode(), coupled_physical_ode()
    p = np.array([getattr(params, n) for n in PHYSICAL_NAMES])
    rng = np.random.default_rng(10 if seed is None else seed)
    X = _random_states(rng, params, 300)
    for eps in (1e-3, 0.1):
        got = np.vstack([np.asarray(ode(x, [], p, eps)).ravel() for x in X])
        want = np.vstack([np.asarray(ref(x, p, eps)).ravel() for x in X])
        # the same terms in another order (N / (m g) vs sin + (...) / g, casadi.solve of the diagonal mass
        # matrix vs a division): rounding only, measured <= 3e-16 of the largest value (1-2 ulp). Bound 1e-12 of each
        # component's largest value over the sample (an acceleration passing near 0 has no relative precision)
        scale = np.max(np.abs(want), axis=0)
        assert np.all(np.abs(got - want) <= 1e-12 * scale), np.max(np.abs(got - want) / scale)


# --- energy: a 3-DOF pendulum carrying a mass on a 2-D spring (non-diagonal mass matrix) ----------
def wobbler(*, damping=False):
    """A pendulum (inertia I, first moment MRc) carrying a point mass m on a 2-D spring k at distance l,
    displaced (a, b) along and across the pendulum: T couples theta_dot with a_dot and b_dot."""
    def kinetic(s):
        return 0.5 * s.I * s.theta_dot**2 + 0.5 * s.m * ((s.a_dot - s.b * s.theta_dot)**2
                                                          + (s.b_dot + (s.l + s.a) * s.theta_dot)**2)

    def potential(s):
        y = -(s.l + s.a) * ca.cos(s.theta) + s.b * ca.sin(s.theta)     # the mass's height
        return -s.MRc * s.g * ca.cos(s.theta) + s.m * s.g * y + 0.5 * s.k * (s.a**2 + s.b**2)

    def position(s):
        e_r = ca.vertcat(ca.sin(s.theta), 0, -ca.cos(s.theta))
        e_t = ca.vertcat(ca.cos(s.theta), 0, ca.sin(s.theta))
        return 1000 * ((s.l + s.a) * e_r + s.b * e_t)

    values = dict(I=0.05, MRc=0.3, m=0.2, l=0.4, k=60.0, g=9.81, c=0.4, c_theta=0.01)
    return UserModel(
        name="wobbler",
        coordinates=(Coordinate("theta", unit="rad", rigid=True), Coordinate("a", unit="m"), Coordinate("b", unit="m")),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3)) for n, v in values.items()),
        kinetic=kinetic, potential=potential, markers={"mass": position},
        dissipation=(lambda s: 0.5 * s.c * (s.a_dot**2 + s.b_dot**2) + 0.5 * s.c_theta * s.theta_dot**2)
        if damping else None)


def _energy_run(model, x0, dt=0.01, n=400, substeps=8):
    ss = user_state_space(model, q=np.ones(3), sigma_mm=1.0, substeps=substeps)
    E = model.energy()
    X = [np.asarray(x0, dtype=float)]
    for _ in range(n):
        X.append(np.asarray(ss.step(X[-1], np.zeros(3), dt, ss.p)).ravel())
    X = np.array(X)
    TV = np.array([[float(v) for v in E(x, [], model.guess)] for x in X])
    return X, TV.sum(axis=1)


def test_energy_is_conserved_without_dissipation_and_decreases_with_it():
    x0 = np.array([1.2, 0.0, 0.05, -0.3, -0.04, 0.2])   # theta, theta_dot, a, a_dot, b, b_dot
    # the mass matrix at x0 is not diagonal: the derivation solves the full system
    X, E = _energy_run(wobbler(), x0)
    assert np.ptp(X[:, 0]) > 2.0 and np.ptp(X[:, 2]) > 0.05   # a large swing, the mass wobbling
    # RK4 at h = 1.25 ms over 4 s, the spring's period 0.36 s: its global error ~h^4, measured 1.1e-8 relative
    # drift of T + V (a sign error in any coupling term of d/dt dT/dq_dot shows as O(1) changes). Bound 1e-6
    drift = np.max(np.abs(E - E[0])) / np.max(np.abs(E))
    assert drift < 1e-6, drift
    model = wobbler(damping=True)
    X, E = _energy_run(model, x0)
    assert np.all(np.diff(E) < 0)                     # dE/dt = -2 D < 0 away from rest: every sample
    # the known answer: the energy lost is the integral of 2 D (Simpson on the samples, O(dt^4));
    # measured 1.2e-6 relative (of 1.44 J lost), bound 1e-5
    c, ct = model.guess[6], model.guess[7]
    two_D = c * (X[:, 3]**2 + X[:, 5]**2) + ct * X[:, 1]**2
    lost = 0.01 / 3 * (two_D[0] + two_D[-1] + 4 * two_D[1:-1:2].sum() + 2 * two_D[2:-1:2].sum())
    np.testing.assert_allclose(E[0] - E[-1], lost, rtol=1e-5)



def test_a_normal_force_of_the_friction_s_own_acceleration_is_two_fixed_point_passes():
    # a block pushed by F on a surface whose normal force grows with its own acceleration, N = m (g + kappa x_ddot):
    # exactly m x_ddot = F - mu m (g + kappa x_ddot) sgn(x_dot), so x* = (F / m - mu g s) / (1 + b), b = mu kappa s.
    # The passes x0 = F / m, x(k+1) = F / m - mu (g + kappa x(k)) s have the error e(k+1) = -b e(k): after two, b^2 e0
    values = dict(m=2.0, F=5.0, mu=0.3, kappa=0.4, g=9.81)
    model = UserModel(
        name="block", coordinates=(Coordinate("x", unit="m", rigid=True),),
        parameters=tuple(Parameter(n, unit="SI", guess=v) for n, v in values.items()),
        kinetic=lambda s: 0.5 * s.m * s.x_dot**2, potential=lambda s: -s.F * s.x,
        coulomb=(Coulomb("x", coefficient=lambda s: s.mu, normal_force=lambda s: s.m * (s.g + s.kappa * s.x_ddot),
                         velocity_scale=1.0, force_scale=lambda s: s.m * s.g),),
        markers={"block": lambda s: 1000 * ca.vertcat(s.x, 0, 0)})
    m, F, mu, kappa, g = values.values()
    for v in (1.0, -1.0):                 # sliding either way: tanh(v / eps) = s exactly, abs_eps off by eps^2 / 2
        s = np.sign(v)
        b = mu * kappa * s
        exact = (F / m - mu * g * s) / (1 + b)
        got = float(model.ode()([0.0, v], [], model.guess, 1e-9)[1])
        # the known error of the two passes (b^2 = 0.0144 of the first pass's 2.9-3.7 m/s^2): 0.04-0.05 m/s^2, to
        # the rounding and the eps^2 of abs_eps: measured 2.5e-14 relative; bound 1e-9 (4e-11 m/s^2)
        np.testing.assert_allclose(got - exact, b**2 * (F / m - exact), rtol=1e-9, atol=0)

# --- known inputs: a base-driven cart-pendulum whose pendulum length is driven too ----------------
def cart_pendulum():
    """A cart (mc) on a spring k and damper c to a base moved by u(t), a pendulum (point mass mp) of
    length l0 + e(t) on it; s the cart's displacement from the base, theta the pendulum."""
    def kinetic(s):
        X_dot = s.u_dot + s.s_dot
        ell = s.l0 + s.e
        return (0.5 * (s.mc + s.mp) * X_dot**2
                + 0.5 * s.mp * (s.e_dot**2 + ell**2 * s.theta_dot**2 + 2 * X_dot * s.e_dot * ca.sin(s.theta)
                                + 2 * X_dot * ell * ca.cos(s.theta) * s.theta_dot))

    values = dict(mc=1.5, mp=0.4, l0=0.5, k=80.0, c=2.0, g=9.81)
    return UserModel(
        name="cart-pendulum",
        coordinates=(Coordinate("s", unit="m"), Coordinate("theta", unit="rad", rigid=True)),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3)) for n, v in values.items()),
        inputs=(Input("u", unit="m", column="base_m"), Input("e", unit="m", column="winch_m")),
        kinetic=kinetic,
        potential=lambda s: 0.5 * s.k * s.s**2 - s.mp * s.g * (s.l0 + s.e) * ca.cos(s.theta),
        dissipation=lambda s: 0.5 * s.c * s.s_dot**2,
        # a marker at l0 on the pendulum, in the cart's frame (markers are of the coordinates, not the inputs)
        markers={"bob": lambda s: 1000 * s.l0 * ca.vertcat(ca.sin(s.theta), 0, -ca.cos(s.theta))})


def _cart_pendulum_by_hand(x, u, p):
    """Lagrange's equations of :func:`cart_pendulum` derived on paper (X = u + s, ell = l0 + e)::

        (mc + mp) s'' + mp ell cos(th) th'' = -(mc + mp) u'' - mp (e'' sin th + 2 e' cos(th) th' - ell sin(th) th'^2)
                                              - k s - c s'
        cos(th) s'' + ell th''              = -2 e' th' - u'' cos th - g sin th
    """
    th, thd, s, sd = x
    u_, ud, udd, e, ed, edd = u
    mc, mp, l0, k, c, g = p
    ell = l0 + e
    A = np.array([[mc + mp, mp * ell * np.cos(th)], [np.cos(th), ell]])
    b = np.array([-(mc + mp) * udd - mp * (edd * np.sin(th) + 2 * ed * np.cos(th) * thd - ell * np.sin(th) * thd**2)
                  - k * s - c * sd,
                  -2 * ed * thd - udd * np.cos(th) - g * np.sin(th)])
    sdd, thdd = np.linalg.solve(A, b)
    return np.array([thd, thdd, sd, sdd])


def test_known_inputs_enter_as_the_hand_derived_equations():
    model = cart_pendulum()
    assert model.state_names == ("theta_rad", "theta_dot_rad_s", "s_m", "s_dot_m_s")
    assert model.input_names == ("u", "u_dot", "u_ddot", "e", "e_dot", "e_ddot")
    ode = model.ode()
    rng = np.random.default_rng(3)
    got, want = [], []
    for _ in range(300):
        x = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-6, 6), rng.uniform(-0.2, 0.2), rng.uniform(-2, 2)])
        u = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-1, 1), rng.uniform(-20, 20),
                      rng.uniform(-0.2, 0.2), rng.uniform(-1, 1), rng.uniform(-10, 10)])
        got.append(np.asarray(ode(x, u, model.guess, 1e-3)).ravel())
        want.append(_cart_pendulum_by_hand(x, u, model.guess))
    got, want = np.array(got), np.array(want)
    # the u_dot, e_dot (d2T/dq_dot du) and u_ddot, e_ddot (d2T/dq_dot du_dot) terms of d/dt dT/dq_dot are each
    # O(1-10) here: a missing one is an O(1) error. Rounding of a 2x2 solve: measured 6e-16 of each
    # component's largest value, bound 1e-12
    scale = np.max(np.abs(want), axis=0)
    assert np.all(np.abs(got - want) <= 1e-12 * scale), np.max(np.abs(got - want) / scale)
    with pytest.raises(DataError, match="inputs.*do not take known inputs yet"):
        user_state_space(model, q=[1.0, 1.0], sigma_mm=0.2)


# --- the estimators on user models -----------------------------------------------------------------
def two_masses():
    """Two masses on springs and dampers in a chain (wall - k1, c1 - m1 - k2, c2 - m2), two markers linear in q."""
    values = dict(m1=1.0, m2=0.5, k1=40.0, k2=25.0, c1=0.6, c2=0.3)
    return UserModel(
        name="two-masses",
        coordinates=(Coordinate("x1", unit="m", rigid=True, scale=0.01), Coordinate("x2", unit="m", scale=0.01)),
        parameters=tuple(Parameter(n, unit="SI", guess=v, bounds=(0.0, 1e3)) for n, v in values.items()),
        kinetic=lambda s: 0.5 * s.m1 * s.x1_dot**2 + 0.5 * s.m2 * s.x2_dot**2,
        potential=lambda s: 0.5 * s.k1 * s.x1**2 + 0.5 * s.k2 * (s.x2 - s.x1)**2,
        dissipation=lambda s: 0.5 * s.c1 * s.x1_dot**2 + 0.5 * s.c2 * (s.x2_dot - s.x1_dot)**2,
        markers={"A": lambda s: 1000 * ca.vertcat(s.x1, 0.2 * s.x2, 0),
                 "B": lambda s: 1000 * ca.vertcat(s.x2, s.x1 - s.x2, 0.1 * s.x1)})


def _textbook_kf(A, G, H, Q, R, x0, P0, Y):
    """The Kalman filter as in tests/test_mhe.py (missing channels dropped), the covariance in Joseph form:
    filtered means and covariances."""
    T, nx = Y.shape[0], A.shape[0]
    xf, Pf = np.empty((T, nx)), np.empty((T, nx, nx))
    x, P = x0, P0
    for k in range(T):
        if k:
            x, P = A @ x, A @ P @ A.T + G @ Q @ G.T
        m = np.isfinite(Y[k])
        if m.any():
            Hm, Rm = H[m], R[np.ix_(m, m)]
            K = P @ Hm.T @ np.linalg.inv(Hm @ P @ Hm.T + Rm)
            x = x + K @ (Y[k, m] - Hm @ x)
            IKH = np.eye(nx) - K @ Hm
            P = IKH @ P @ IKH.T + K @ Rm @ K.T
        xf[k], Pf[k] = x, P
    return xf, Pf


@pytest.fixture(scope="module")
def linear_user_case():
    model = user_state_space(two_masses(), q=[0.5, 0.3], sigma_mm=np.array([0.2, 0.3, 0.2, 0.2, 0.4, 0.3]))
    dt, T = 0.01, 250
    lin = model.linearization(np.zeros(4), np.zeros(2), dt, model.p)
    A, G, H = (np.asarray(lin[i]) for i in (1, 2, 4))
    rng = np.random.default_rng(11)
    # RK4 of a linear ODE is linear: the step is A x + G w exactly (rounding)
    for _ in range(5):
        x, w = rng.normal(size=4) * 0.01, rng.normal(size=2)
        np.testing.assert_allclose(np.asarray(model.step(x, w, dt, model.p)).ravel(), A @ x + G @ w,
                                   rtol=0, atol=1e-15)
    X = np.zeros((T, 4))
    X[0] = [0.01, 0.0, -0.008, 0.05]
    for k in range(T - 1):
        X[k + 1] = A @ X[k] + G @ (rng.normal(size=2) * model.q / np.sqrt(dt))
    Y = X @ H.T + model.sigma * rng.normal(size=(T, 6))
    Y[80:110] = np.nan                                 # a gap longer than the window
    Y[150:160, :3] = np.nan                            # one marker missing
    t = np.arange(T) * dt
    x0, P0 = np.array([0.008, 0.01, -0.006, 0.03]), np.diag([0.005, 0.05, 0.005, 0.05]) ** 2
    kf = _textbook_kf(A, G, H, np.diag(model.q**2 / dt), np.diag(model.sigma**2), x0, P0, Y)
    return model, t, Y, x0, P0, kf


def test_the_mhe_and_the_ekf_are_the_kalman_filter_on_a_linear_user_model(linear_user_case):
    model, t, Y, x0, P0, (xf, Pf) = linear_user_case
    assert model.info["kind"] == "user" and model.info["compile"] is False
    assert model.p_names == ("m1", "m2", "k1", "k2", "c1", "c2", "eps")
    window = WindowOptions(solver="gauss-newton", loss="quadratic", compile=False)
    res = MovingHorizonEstimator(model, options=MHEOptions(horizon=10, window=window, engine="python")).run(
        t, Y, x0=x0, P0=P0)
    # a linear-Gaussian window with the exact (KF) arrival cost is the full-information estimate, the KF's
    # filtered mean; one Gauss-Newton step solves the quadratic window exactly (tests/test_mhe.py). States up to
    # 0.1 m and 0.8 m/s: measured 7.5e-13 absolute (4e-11 of the KF's std, the textbook filter's own rounding:
    # the EKF is as far from it and as close to the MHE), bound 1e-10; the std measured 3e-15 relative
    sd = np.sqrt(np.einsum("kii->ki", Pf))
    np.testing.assert_allclose(res.x, xf, atol=1e-10, rtol=0)
    np.testing.assert_allclose(res.x_std, sd, rtol=1e-10)
    f = ekf(model, t, Y, x0=x0, P0=P0)
    # the EKF's linearisation of a linear model is the model: the Kalman filter (measured 7.3e-13), same bounds
    np.testing.assert_allclose(f.x, xf, atol=1e-10, rtol=0)
    np.testing.assert_allclose(f.std, sd, rtol=1e-10)


@pytest.fixture(scope="module")
def rig_case():
    """The paper rig twice, as the built-in rig_model and as a user model with the same slider marker
    (the rig's geometry), and 4 s of its motion simulated at 100 Hz with process and marker noise."""
    drawn = random_rig(2)
    params, geometry = paper_preset(), drawn.options.geometry
    cal = SimpleNamespace(model=None, parameters=params.to_nondimensional(), geometry=geometry, marker_sigma_mm=0.2)
    q = np.array([0.05, 0.02])
    rig = rig_model(cal, q=q, compile=False)
    user = user_state_space(pendulum_slider(params, geometry), q=q, sigma_mm=0.2)
    rng = np.random.default_rng(21)
    dt, T = 0.01, 400
    X = np.zeros((T, 4))
    X[0] = [0.6, 0.0, params.L + 0.004, 0.0]
    for k in range(T - 1):
        X[k + 1] = np.asarray(user.step(X[k], rng.normal(size=2) * q / np.sqrt(dt), dt, user.p)).ravel()
    Y = np.vstack([np.asarray(user.output(x, user.p)).ravel() for x in X]) + 0.2 * rng.normal(size=(T, 3))
    t = np.arange(T) * dt
    x0, P0 = X[0] + np.array([0.02, 0.05, 0.001, 0.01]), np.diag([0.05, 0.2, 0.003, 0.03]) ** 2
    return rig, user, t, X, Y, x0, P0


def test_the_user_rig_is_the_built_in_rig_to_the_estimators(rig_case):
    rig, user, t, X, Y, x0, P0 = rig_case
    assert user.state_names == rig.state_names and user.nw == rig.nw == 2
    x, w = X[123], np.array([0.3, -0.1])
    # nondimensional (rig) vs physical (user) form of the same equations, through 4 RK4 sub-steps: measured
    # 2e-15 relative on the step, 0 on the marker (the same geometry function), bounds 1e-12
    np.testing.assert_allclose(np.asarray(user.step(x, w, 0.01, user.p)).ravel(),
                               np.asarray(rig.step(x, w, 0.01, rig.p)).ravel(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(user.output(x, user.p)).ravel(),
                               np.asarray(rig.output(x, rig.p)).ravel(), rtol=1e-12, atol=1e-9)
    fu, fr = ekf(user, t, Y, x0=x0, P0=P0), ekf(rig, t, Y, x0=x0, P0=P0)
    # the same filter on two parameterisations: measured 3.4e-12 of the std apart (the std 1e-13 relative),
    # bound 1e-6 of the std
    assert np.max(np.abs(fu.x - fr.x) / fr.std) < 1e-6
    np.testing.assert_allclose(fu.std, fr.std, rtol=1e-6)
    # and it tracks the simulated truth: after 0.5 s, every state's error within 3 std on 99 % of the frames
    # (Gaussian: 99.7 %; measured 99.7-100 %), its RMS within [0.5, 1.5] std (measured 0.79-1.00)
    z = (fu.x[50:] - X[50:]) / fu.std[50:]
    assert np.all(np.mean(np.abs(z) < 3, axis=0) >= 0.99), np.mean(np.abs(z) < 3, axis=0)
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((rms > 0.5) & (rms < 1.5)), rms
    window = WindowOptions(solver="gauss-newton", loss="quadratic", compile=False)
    opts = MHEOptions(horizon=8, window=window, engine="python")
    mu = MovingHorizonEstimator(user, options=opts).run(t[:120], Y[:120], x0=x0, P0=P0)
    mr = MovingHorizonEstimator(rig, options=opts).run(t[:120], Y[:120], x0=x0, P0=P0)
    # the MHE likewise, 1.2 s (measured 3e-12 of the std apart; bound 1e-6: Gauss-Newton stops at its tolerance,
    # and two parameterisations may stop one iteration apart)
    assert mu.success and mr.success
    assert np.max(np.abs(mu.x - mr.x) / mr.x_std) < 1e-6


# --- model files and their errors ------------------------------------------------------------------
GOOD = textwrap.dedent('''\
    import casadi as ca
    from pendulum_rig import Coordinate, Coulomb, Input, Parameter, UserModel

    COORDINATES = (Coordinate("theta", unit="rad", rigid=True), Coordinate("r", unit="m", initial=0.3))
    PARAMETERS = (Parameter("m", unit="kg", guess=0.2, bounds=(1e-3, 10.0)),
                  Parameter("k", unit="N/m", guess=50.0, bounds=(1.0, 1e3)),
                  Parameter("I0", unit="kg m^2", guess=0.05, bounds=(1e-4, 1.0)),
                  Parameter("g", unit="m/s^2", guess=9.81, bounds=(9.0, 10.0), fitted=False))


    def kinetic(s):
        return 0.5 * (s.I0 + s.m * s.r**2) * s.theta_dot**2 + 0.5 * s.m * s.r_dot**2


    def potential(s):
        return -s.m * s.g * s.r * ca.cos(s.theta) + 0.5 * s.k * (s.r - 0.3)**2


    def forces(s):
        return {"theta": -0.01 * s.theta_dot}


    def normal(s):
        return s.m * (s.g * ca.sin(s.theta) + s.r * s.theta_ddot + 2 * s.r_dot * s.theta_dot)


    def marker(s):
        return 1000 * ca.vertcat(s.r * ca.sin(s.theta), 0, -s.r * ca.cos(s.theta))


    MODEL = UserModel(name="good", coordinates=COORDINATES, parameters=PARAMETERS, kinetic=kinetic,
                      potential=potential, dissipation=lambda s: 0.05 * s.r_dot**2, forces=forces,
                      coulomb=(Coulomb("r", coefficient=0.1, normal_force=normal, velocity_scale=1.0,
                                       force_scale=lambda s: s.m * s.g),),
                      markers={"SLIDER": marker})
    ''')


def _write(tmp_path, text, name="model.py"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_model_file_loads(tmp_path):
    path = _write(tmp_path, GOOD)
    model = load_model(path)
    assert isinstance(model, UserModel) and model.source == str(path) and model.name == "good"
    assert model.state_names == ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")
    assert model.output_names == ("SLIDER_x_mm", "SLIDER_y_mm", "SLIDER_z_mm")
    assert model.parameter_names == ("m", "k", "I0", "g") and model.fitted.tolist() == [True, True, True, False]
    np.testing.assert_array_equal(model.bounds[0], [1e-3, 1.0, 1e-4, 9.0])
    # at rest at the spring's equilibrium (hanging, theta = 0, the spring stretched by m g / k): x_dot = 0 but for
    # the rounding of k (r - 0.3) - m g (1.96 N) over m = 0.2 kg: measured 2.2e-15 m/s^2, bound 1e-13
    x = np.array([0.0, 0.0, 0.3 + 0.2 * 9.81 / 50.0, 0.0])
    np.testing.assert_allclose(np.asarray(model.ode()(x, [], model.guess, 1e-3)).ravel(), 0.0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(model.marker_function()(x, model.guess)).ravel(),
                               [0.0, 0.0, -1000 * x[2]], atol=1e-12)
    assert model.ode() is model.ode()                          # derived once
    again = load_model(_write(tmp_path, GOOD.replace('name="good"', 'name="other"'), "other.py"))
    assert again.name == "other" and model.name == "good"      # each file its own module


def _error(path, **kw):
    with pytest.raises(DataError) as info:
        load_model(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return info.value


def test_model_file_errors_are_one_line(tmp_path):
    e = _error(tmp_path / "missing.py")
    assert "no such file" in str(e)
    e = _error(_write(tmp_path, "import casadi\nraise RuntimeError('boom\\nsecond line')\n", "raises.py"))
    assert e.field == "import" and "RuntimeError: boom" in e.found and "second" not in str(e)
    e = _error(_write(tmp_path, GOOD, "good.py"), name="OTHER")
    assert e.field == "OTHER" and "no such name" in e.found
    e = _error(_write(tmp_path, GOOD + "\nMODEL = 3\n", "wrong.py"))
    assert e.field == "MODEL" and e.found == "int"


#: (what is changed in GOOD, the item the error names, words of the message)
BAD = {
    "name twice": ([('Parameter("k"', 'Parameter("r"')], "name 'r'", "used twice"),
    "name twice with _dot": ([('Parameter("k"', 'Parameter("theta_dot"')], "name 'theta_dot'", "used twice"),
    "coordinate not an identifier": ([('Coordinate("r"', 'Coordinate("r-1"')], "coordinate", "identifier"),
    "parameter not an identifier": ([('Parameter("k"', 'Parameter("2k"')], "parameter", "identifier"),
    "unit": ([('unit="m", initial', 'unit="m/s", initial')], "coordinate 'r': unit", "letters and digits"),
    "guess outside the bounds": ([("guess=50.0", "guess=5e3")], "parameter 'k': guess", "within the bounds"),
    "bounds reversed": ([("bounds=(1.0, 1e3)", "bounds=(1e3, 1.0)")], "parameter 'k': bounds", "low < high"),
    "eps reserved": ([('Parameter("k"', 'Parameter("eps"')], "parameter 'eps'", "friction smoothing"),
    "no rigid coordinate": ([("rigid=True", "rigid=False")], "coordinates", "rigid"),
    "kinetic not scalar": ([("return 0.5 * (s.I0", "return ca.vertcat(1, 2) * 0.5 * (s.I0")], "kinetic",
                           "scalar"),
    "force not scalar": ([("-0.01 * s.theta_dot}", "ca.vertcat(1, s.theta_dot)}")], "forces['theta']", "scalar"),
    "normal force not scalar": ([("return s.m * (s.g", "return ca.vertcat(1, 1) * s.m * (s.g")],
                                "coulomb[0] (r): normal_force", "scalar"),
    "marker not 3x1": ([("ca.vertcat(s.r * ca.sin(s.theta), 0, ", "ca.vertcat(s.r * ca.sin(s.theta), ")],
                       "markers['SLIDER']", "3x1"),
    "acceleration in the potential": ([("(s.r - 0.3)**2", "(s.r - 0.3)**2 + s.r_ddot")], "potential",
                                      "acceleration"),
    "acceleration in a force": ([("-0.01 * s.theta_dot}", "-0.01 * s.theta_ddot}")], "forces['theta']",
                                "acceleration"),
    "marker of no coordinate": ([("1000 * ca.vertcat(s.r * ca.sin(s.theta), 0, -s.r * ca.cos(s.theta))",
                                  "ca.vertcat(s.m, 0, 0)")], "markers['SLIDER']", "depends on a coordinate"),
    "marker of a velocity": ([("0, -s.r * ca.cos", "s.r_dot, -s.r * ca.cos")], "markers['SLIDER']",
                             "coordinates and parameters"),
    "force on an unknown coordinate": ([('{"theta":', '{"phi":')], "forces", "'phi'"),
    "coulomb on an unknown coordinate": ([('Coulomb("r"', 'Coulomb("x"')], "coulomb[0]", "'x'"),
    "mass matrix singular": ([(" + 0.5 * s.m * s.r_dot**2", "")], "kinetic", "positive definite"),
    "mass matrix not positive definite": ([(" + 0.5 * s.m * s.r_dot**2", " - 0.5 * s.m * s.r_dot**2")], "kinetic",
                                          "positive definite"),
    "coulomb scale not positive": ([("velocity_scale=1.0", "velocity_scale=-1.0")], "coulomb[0] (r): velocity_scale",
                                   "positive"),
    "unknown symbol": ([("0.5 * s.k * ", "0.5 * s.kk * ")], "potential", "s.kk"),
    "expression raising": ([("return -s.m * s.g", "1 / 0\n    return -s.m * s.g")], "potential",
                           "ZeroDivisionError"),
    "not an expression": ([("return {", "return 'theta'\n    return {")], "forces", "mapping"),
    "no return": ([("return -s.m * s.g * s.r", "-s.m * s.g * s.r")], "potential", "NoneType"),
    "momenta of input accelerations": ([('markers={"SLIDER": marker}',
                                         'markers={"SLIDER": marker}, inputs=(Input("u", unit="m", column="u_m"),)'),
                                        ("0.5 * s.m * s.r_dot**2", "0.5 * s.m * (s.r_dot + s.u_ddot)**2")],
                                       "kinetic", "inputs' accelerations"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_each_model_error_names_the_file_and_the_item(tmp_path, case):
    changes, item, words = BAD[case]
    text = GOOD
    for old, new in changes:
        assert old in text, old                           # the case still changes what it means to
        text = text.replace(old, new)
    e = _error(_write(tmp_path, text))
    assert e.field.startswith(item), str(e)
    assert words in str(e), str(e)


def test_the_docstring_s_example_file_loads_and_runs(tmp_path):
    import pendulum_rig.usermodel as um

    doc = um.__doc__
    code = textwrap.dedent(doc.split("a model file (``pendulum_slider.py``", 1)[1].split("::\n", 1)[1]
                           .split("\nand its use::", 1)[0])
    model = load_model(_write(tmp_path, code, "pendulum_slider.py"))
    assert model.state_names == ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s")
    ss = user_state_space(model, q=[0.05, 0.02], sigma_mm=0.2, parameters={"mu": 0.2})
    assert ss.p[model.parameter_names.index("mu")] == 0.2 and ss.p[-1] == 1e-3
    np.testing.assert_array_equal(ss.info["x_scale"], [0.1, 1.0, 1e-3, 1e-2])
    x = np.asarray(ss.step([0.5, 0.0, 0.3, 0.0], [0.0, 0.0], 0.01, ss.p)).ravel()
    assert x[1] < 0                                   # released at 0.5 rad, it swings back
    with pytest.raises(DataError, match="parameters.*'mass'"):
        user_state_space(model, q=[0.05, 0.02], sigma_mm=0.2, parameters={"mass": 0.2})
    with pytest.raises(DataError, match="substeps"):
        user_state_space(model, q=[0.05, 0.02], sigma_mm=0.2, substeps=0)
