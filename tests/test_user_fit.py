"""The joint multiple-shooting fit of a user model (issue 24, step C): known answers from simulated trials
(noisy and noise-free), Coulomb friction with stick-slip, an unidentifiable pair, a parameter at its bound,
and one-line errors. Seeded throughout; each trial 5 s at 100 Hz."""

import casadi as ca
import numpy as np
import pytest

from identification import UserFit, UserFitOptions, UserTrial, fit_user
from pendulum_rig import Coordinate, Coulomb, DataError, Parameter, Trial, UserModel, simulate_user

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
