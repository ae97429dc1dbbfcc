"""A pendulum carrying a wobbling mass on a 2-D spring (3 degrees of freedom).

A rigid rod swings about a pivot (theta, the rigid body's motion); a mass m
sits on it at distance l from the pivot, held by a spring of stiffness k in
both directions of the swing plane, and wobbles by a along the rod and b
across it: the soft tissue of the bench rig. Markers: one on the rod (250 mm
from the pivot, moving with theta alone) and one on the wobbling mass. Read by
``pendulum-mhe`` through ``[model] file = "wobble.py"`` in ``rig.toml``.
"""

import casadi as ca

from pendulum_rig import Coordinate, Parameter, UserModel


def along(s):
    """The unit vector along the rod (down at theta = 0), lab frame: x to the side, z up."""
    return ca.vertcat(ca.sin(s.theta), 0, -ca.cos(s.theta))


def across(s):
    """The unit vector across the rod, in the swing plane."""
    return ca.vertcat(ca.cos(s.theta), 0, ca.sin(s.theta))


def kinetic(s):
    # the rod about its pivot, the mass at (l + a) along and b across the turning rod
    return (0.5 * s.I * s.theta_dot**2
            + 0.5 * s.m * ((s.a_dot - s.b * s.theta_dot)**2 + (s.b_dot + (s.l + s.a) * s.theta_dot)**2))


def potential(s):
    height = -(s.l + s.a) * ca.cos(s.theta) + s.b * ca.sin(s.theta)
    return -s.MRc * s.g * ca.cos(s.theta) + s.m * s.g * height + 0.5 * s.k * (s.a**2 + s.b**2)


MODEL = UserModel(
    name="wobbler",
    coordinates=(Coordinate("theta", unit="rad", rigid=True, scale=0.1),
                 Coordinate("a", unit="m", scale=1e-3), Coordinate("b", unit="m", scale=1e-3)),
    parameters=(Parameter("I", unit="kg m^2", guess=0.05, bounds=(1e-3, 1.0)),
                Parameter("MRc", unit="kg m", guess=0.3, bounds=(1e-3, 5.0)),
                Parameter("m", unit="kg", guess=0.2, bounds=(1e-3, 10.0), fitted=False),
                Parameter("l", unit="m", guess=0.4, bounds=(0.05, 1.0)),
                Parameter("k", unit="N/m", guess=60.0, bounds=(1.0, 1e4)),
                Parameter("g", unit="m/s^2", guess=9.81, bounds=(9.7, 9.9), fitted=False),
                Parameter("c", unit="N s/m", guess=0.2, bounds=(0.0, 10.0)),
                Parameter("c_theta", unit="N m s", guess=0.01, bounds=(0.0, 1.0))),
    kinetic=kinetic, potential=potential,
    dissipation=lambda s: 0.5 * s.c * (s.a_dot**2 + s.b_dot**2) + 0.5 * s.c_theta * s.theta_dot**2,
    markers={"mass": lambda s: 1000 * ((s.l + s.a) * along(s) + s.b * across(s)),
             "rod": lambda s: 250 * along(s)},
)
