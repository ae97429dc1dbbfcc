"""An independent, non-smooth simulator of the rig (true stick-slip).

Why a second simulator
----------------------
:mod:`pendulum_rig.model` derives the equations of motion by Lagrange in
CasADi and smooths the Coulomb friction (``tanh`` or ``sqrt``, width ``eps``)
so that gradient-based solvers can use it. This module checks that model from
the outside: the dimensional equations of MODEL.md ("Equations of motion
(dimensional)", paper Eq. 5 with the ``r_dot`` restored in the Coriolis term,
Eq. 11 for the locked pendulum, Eq. 13 for the slider on a horizontal rod) are
typed in here by hand in plain numpy, share no code with the CasADi model
beyond :class:`~pendulum_rig.params.PhysicalParameters`, and friction is
treated as what it is, a set-valued force with stick and slip phases, rather
than a smooth approximation. ``tests/test_model.py`` checks the two against
each other, and the smooth model converging to this one as ``eps -> 0``.

Equations (MODEL.md, SI units)
------------------------------
``coupled``, ``x = [theta, theta_dot, r, r_dot]``::

    (I0 + m r^2) theta_ddot = -c_theta theta_dot - d |theta_dot| theta_dot
                              - 2 m r r_dot theta_dot - (M Rc + m r) g sin(theta)
    m r_ddot = m r theta_dot^2 + m g cos(theta) - k (r - l1) + k2 b - c_r r_dot + F_f

with the Coulomb force ``F_f`` along the rod

* ``physical`` (default): ``F_f = -mu N sgn(r_dot)``,
  ``N = |m g sin(theta) + m (r theta_ddot + 2 r_dot theta_dot)|``;
* ``paper`` (paper Eq. 4 as printed): ``F_f = -mu m g sin(theta) sgn(r_dot)``.

``locked`` (paper Eq. 11, slider clamped at ``r = L``), ``x = [theta, theta_dot]``::

    theta_ddot = -omega_s^2 sin(theta) - (c_theta / It) theta_dot - (d / It) |theta_dot| theta_dot

``slider`` (paper Eq. 13, horizontal rod, ``N = m g``), ``x = [x, x_dot]`` from rest::

    x_ddot = -(k / m) x - (c_r / m) x_dot - mu g sgn(x_dot)

Stick-slip
----------
The slider is in one of three modes: slipping forward (``sgn = +1``),
slipping backward (``sgn = -1``) or stuck. Within a mode the right-hand side
is smooth, so each mode is integrated as its own initial-value problem by
scipy's ``DOP853`` and ends at a terminal event:

* slip with sign ``s``: the slider velocity reaches 0 (crossing in the
  direction ``-s``). There the slider is held if the force needed to hold it,
  ``F`` (the non-friction forces along the rod with ``r_dot = r_ddot = 0``:
  centrifugal, gravity, springs), is within the friction bound ``mu N``
  (static = kinetic coefficient; ``N`` of the stuck state, ``mu |m g sin theta|``
  in the paper form), otherwise it slips on in the direction of ``F``;
* stuck (``r`` fixed, ``r_dot = 0``, the pendulum swinging with that ``r``):
  the slack ``|F| - mu N`` rises through 0, then the slider breaks away in the
  direction of ``F``;
* physical form only: the signed normal force crosses 0. That is where
  ``N = |.|`` has a kink; the integrator is restarted there so that every step
  sees a smooth right-hand side and the 8th-order method keeps its order.

Zeno guard. A segment that ends within ``1e-9 / omega_max`` of its start (a
degenerate event at ``t0``: a breakaway exactly at the friction limit, where
the slider's acceleration is 0 and the first step can lean the wrong way) makes
the next segment begin with an event-free nudge of that length, so every event
advances time; the total number of events is capped (``max_events``) and
exceeding it raises :class:`~pendulum_rig.errors.SolverError` rather than looping. Two more
guards keep event functions from sitting exactly at 0, which scipy reads as a
crossing at every step: the friction bound carries a floor of ``1e-12 m g``
(an exactly balanced rest, such as the static equilibrium or ``mu = 0`` with no
net force, is stuck with a strictly negative slack), and a slip segment that
starts with a normal force of exactly 0 gets no restart event.

Accuracy. Each segment starts from the exact switching state (the velocity
set to exactly 0 at a stop), the steps are capped at ``0.5 / omega`` of the
fastest mode in play (so no step can hold two velocity zeros), and samples come
from DOP853's 7th-order dense output. On the paper preset the states agree
with an ``rtol = 1e-13`` run to ~2e-11 of their scales, and the slider on a
horizontal rod matches the closed-form Coulomb decay to ~1e-9 of its amplitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import Any, Callable

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp

from .errors import DataError, SolverError
from .status import Outcome, Status
from .params import PhysicalParameters

__all__ = ["NONSMOOTH_KINDS", "NONSMOOTH_COLUMNS", "NonsmoothResult", "coupled_accelerations",
           "simulate_nonsmooth"]

NONSMOOTH_KINDS = ("coupled", "locked", "slider")
#: State columns per kind, names with units (the CasADi model's ``state_names``).
NONSMOOTH_COLUMNS = {
    "coupled": ("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s"),
    "locked": ("theta_rad", "theta_dot_rad_s"),
    "slider": ("x_m", "x_dot_m_s"),
}
_NORMAL_FORCES = ("physical", "paper")
# DOP853 (explicit Runge-Kutta 8(5,3), Hairer's DOP853 with a 7th-order dense
# output). The equations are not stiff: the slip-phase Jacobian has eigenvalues
# near +-i omega_s and +-i Omega_r, lightly damped, and no fast decaying mode,
# because friction is handled by events instead of a steep tanh. An explicit
# high-order method is then the cheapest way to reach rtol = 1e-10; Radau
# (implicit, order 5) only pays off for stiff problems such as the smoothed
# friction with a tiny eps, which this simulator avoids by construction.
_METHOD = "DOP853"
# Largest step, in units of 1 / omega of the fastest mode of the current
# phase (Omega_r while slipping, omega_s while stuck). Events are found only
# from sign changes between step ends, so a step must not hold two zeros of
# the slider velocity; zeros of a mode are pi / omega apart, six times this
# cap. At rtol = 1e-10 the cap binds (DOP853 would take omega h ~ 1) and also
# tightens the result: on the paper preset the r_dot error against a
# rtol = 1e-13 run drops from 3e-9 to 2e-11 (relative to L omega_s).
_MAX_STEP = 0.5
# Degenerate-event threshold and nudge, in units of 1 / omega_max.
_TINY = 1e-9
# Force floor added to the friction bound, in units of m g. An exactly balanced
# rest (the static equilibrium, or mu = 0 with no net force) then counts as
# stuck with a strictly negative slack. Without it the slack would be 0 at both
# ends of every step, which scipy treats as a crossing: an event at every step.
# 1e-12 m g is ~100 times the roundoff of the spring force (1e-16 k L =
# 1e-16 gamma m g, gamma ~ 120 on the paper preset) and far below anything
# physical (the paper's friction bound is ~1e-3 m g near theta = 0.1 rad).
_FORCE_FLOOR = 1e-12


@dataclass(frozen=True)
class NonsmoothResult:
    """Output of :func:`simulate_nonsmooth`.

    Attributes
    ----------
    kind : str
        ``coupled``, ``locked`` or ``slider``.
    time_s : ndarray, shape (T,)
        The requested sample times, s.
    states : ndarray, shape (T, n)
        States at ``time_s`` (columns :data:`NONSMOOTH_COLUMNS` of ``kind``).
    stuck : ndarray of bool, shape (T,)
        True where the slider is stuck (always False for ``locked``).
    n_events : int
        Stick/slip events handled: velocity zeros and breakaways (the restarts
        at the kink of the physical normal force are not counted).
    """

    kind: str
    time_s: np.ndarray
    states: np.ndarray
    stuck: np.ndarray
    n_events: int

    @property
    def columns(self) -> tuple[str, ...]:
        """State column names with units."""
        return NONSMOOTH_COLUMNS[self.kind]

    def to_frame(self) -> pd.DataFrame:
        """The samples as a table: ``time_s``, the state columns, ``stuck``."""
        frame = pd.DataFrame(self.states, columns=list(self.columns))
        frame.insert(0, "time_s", self.time_s)
        frame["stuck"] = self.stuck
        return frame


# --- the hand-written equations (MODEL.md) ------------------------------------------
@dataclass(frozen=True, slots=True)
class _Coeffs:
    """The lumped SI constants the equations use, computed once."""

    m: float
    g: float
    I0: float
    MRc: float
    k: float
    l1: float
    k2b: float
    c_theta: float
    d: float
    c_r: float
    mu: float
    It: float
    omega_s: float
    Omega_r: float

    @classmethod
    def of(cls, p: PhysicalParameters) -> "_Coeffs":
        return cls(m=p.m, g=p.g, I0=p.Jc + p.M * p.Rc**2 + p.Ic, MRc=p.M * p.Rc, k=p.k1 + p.k2, l1=p.l1,
                   k2b=p.k2 * p.b, c_theta=p.c_theta, d=p.d, c_r=p.c_r, mu=p.mu, It=p.It,
                   omega_s=p.omega_s, Omega_r=p.Omega_r)


# The helpers below take ``sin`` / ``cos`` as arguments so that one typed-in
# formula serves both numpy arrays (coupled_accelerations) and the fast scalar
# ``math`` versions the integrator calls thousands of times.
_Real = Any  # a float, or numpy arrays that broadcast
_Fn = Callable[[Any], Any]  # math.sin or np.sin
_State = np.ndarray | Sequence[float]
_Rhs = Callable[[float, np.ndarray], list[float]]
_Event = Callable[[float, np.ndarray], _Real]
def _theta_ddot(c: _Coeffs, th: _Real, thd: _Real, r: _Real, rd: _Real, sin: _Fn) -> _Real:
    # Paper Eq. (5), first row, with the Coriolis term 2 m r r_dot theta_dot
    # that the printed paper drops (MODEL.md). The mass matrix is diagonal,
    # so theta_ddot does not involve r_ddot or the friction force.
    drag = c.c_theta * thd + c.d * abs(thd) * thd
    return -(drag + 2.0 * c.m * r * rd * thd + (c.MRc + c.m * r) * c.g * sin(th)) / (c.I0 + c.m * r * r)


def _rod_force(c: _Coeffs, th: _Real, thd: _Real, r: _Real, cos: _Fn) -> _Real:
    # Forces on the slider along the rod other than damping and friction
    # (MODEL.md, second row of Eq. 5 moved to the right-hand side):
    # centrifugal m r theta_dot^2, gravity m g cos(theta), springs
    # -k1 (r - l1) + k2 (l1 + b - r) = -k (r - l1) + k2 b.
    return c.m * r * thd * thd + c.m * c.g * cos(th) - c.k * (r - c.l1) + c.k2b


def _normal_signed(c: _Coeffs, th: _Real, thd: _Real, r: _Real, rd: _Real, thdd: _Real, sin: _Fn) -> _Real:
    # Rod reaction normal to the rod, N: m (r theta_ddot + 2 r_dot theta_dot)
    # is the slider's transverse acceleration, -m g sin(theta) the transverse
    # gravity, so N = m g sin(theta) + m (r theta_ddot + 2 r_dot theta_dot).
    return c.m * (c.g * sin(th) + r * thdd + 2.0 * rd * thd)


def _friction(c: _Coeffs, th: _Real, thd: _Real, r: _Real, rd: _Real, thdd: _Real, s: _Real, physical: bool,
              sin: _Fn) -> _Real:
    if physical:
        return -c.mu * abs(_normal_signed(c, th, thd, r, rd, thdd, sin)) * s
    # paper Eq. (4) literally: N = m g sin(theta) with its sign
    return -c.mu * c.m * c.g * sin(th) * s


def _check_phys(phys: object) -> None:
    if not isinstance(phys, PhysicalParameters):
        raise DataError(None, "phys", "a PhysicalParameters", type(phys).__name__)


def _check_normal_force(normal_force: object) -> bool:
    if normal_force not in _NORMAL_FORCES:
        raise DataError(None, "normal_force", "'physical' or 'paper'", repr(normal_force))
    return normal_force == "physical"


def coupled_accelerations(x: ArrayLike, phys: PhysicalParameters, *, normal_force: str = "physical",
                          friction_sign: ArrayLike | None = None
                          ) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
    """Accelerations of the coupled rig while slipping, typed in from MODEL.md.

    The corrected paper Eq. (5) (the Coriolis term ``2 m r r_dot theta_dot``,
    with the ``r_dot`` the printed paper drops) with the Coulomb force of
    paper Eq. (4) in its physical or literal form (module docstring). No
    smoothing: ``sgn`` and ``|.|`` are exact.

    Parameters
    ----------
    x : array_like, shape (..., 4)
        ``[theta, theta_dot, r, r_dot]`` (rad, rad/s, m, m/s); leading axes broadcast.
    phys : PhysicalParameters
    normal_force : {"physical", "paper"}
        ``physical``: ``N = |m g sin(theta) + m (r theta_ddot + 2 r_dot theta_dot)|``;
        ``paper``: friction ``-mu m g sin(theta) sgn(r_dot)``.
    friction_sign : array_like of {-1, 0, 1}, optional
        The value of ``sgn(r_dot)`` to use (broadcast against ``x[..., 0]``);
        default ``sign(r_dot)``. A given sign is the slip direction of a
        slider whose velocity is (about) zero.

    Returns
    -------
    theta_ddot, r_ddot : float or ndarray, shape (...)
        rad/s^2 and m/s^2.

    Raises
    ------
    DataError
        ``x`` without a last axis of 4, an unknown ``normal_force``, a sign
        outside {-1, 0, 1}, or ``phys`` not a :class:`PhysicalParameters`.
    """
    _check_phys(phys)
    physical = _check_normal_force(normal_force)
    x = np.asarray(x, dtype=float)
    if x.ndim < 1 or x.shape[-1] != 4:
        raise DataError(None, "x", "a last axis of 4 values [theta, theta_dot, r, r_dot]", f"shape {x.shape}")
    th, thd, r, rd = (x[..., i] for i in range(4))
    if friction_sign is None:
        s = np.sign(rd)
    else:
        s = np.asarray(friction_sign, dtype=float)
        if not np.all(np.isin(s, (-1.0, 0.0, 1.0))):
            raise DataError(None, "friction_sign", "values in {-1, 0, 1}", repr(friction_sign))
    c = _Coeffs.of(phys)
    thdd = _theta_ddot(c, th, thd, r, rd, np.sin)
    rdd = (_rod_force(c, th, thd, r, np.cos) - c.c_r * rd
           + _friction(c, th, thd, r, rd, thdd, s, physical, np.sin)) / c.m
    if np.ndim(thdd) == 0 and np.ndim(rdd) == 0:
        return float(thdd), float(rdd)
    thdd, rdd = np.broadcast_arrays(thdd, rdd)
    return thdd, rdd


# --- the three rigs as mode systems for the stick-slip driver ---------------------------
def _sign(v: float) -> int:
    return 1 if v > 0 else -1


class _CoupledSystem:
    """The coupled rig: slip modes with a fixed sgn(r_dot) and the stuck mode."""

    n, iv, stuck_permanent = 4, 3, False

    def __init__(self, c: _Coeffs, physical: bool) -> None:
        self.c, self.physical = c, physical
        self.omega_max = max(c.omega_s, c.Omega_r)
        self.omega_stuck = c.omega_s  # a stuck slider leaves only the pendulum swinging
        self.kink_side = 0  # sign of the normal force in the current slip segment

    def _inner(self, y: _State) -> _Real:
        c = self.c
        th, thd, r, rd = y
        thdd = _theta_ddot(c, th, thd, r, rd, math.sin)
        return _normal_signed(c, th, thd, r, rd, thdd, math.sin)

    def hold(self, y: _State) -> tuple[float, float]:
        """Force needed to hold the slider at rest, and the friction bound mu N."""
        c = self.c
        th, thd, r = y[0], y[1], y[2]
        F = _rod_force(c, th, thd, r, math.cos)  # r_dot = 0: no viscous force
        if self.physical:
            thdd = _theta_ddot(c, th, thd, r, 0.0, math.sin)  # same in stick and slip (no r_ddot in it)
            bound = c.mu * abs(_normal_signed(c, th, thd, r, 0.0, thdd, math.sin))
        else:
            bound = c.mu * c.m * c.g * abs(math.sin(th))
        return F, bound + _FORCE_FLOOR * c.m * c.g

    def slip(self, s: int, y0: np.ndarray, restarted: bool) -> tuple[_Rhs, list[_Event]]:
        c, physical = self.c, self.physical
        sin, cos = math.sin, math.cos

        def rhs(t: float, y: np.ndarray) -> list[float]:
            th, thd, r, rd = y
            thdd = _theta_ddot(c, th, thd, r, rd, sin)
            rdd = (_rod_force(c, th, thd, r, cos) - c.c_r * rd
                   + _friction(c, th, thd, r, rd, thdd, s, physical, sin)) / c.m
            return [thd, thdd, rd, rdd]

        def velocity_zero(t: float, y: np.ndarray) -> _Real:
            return y[3]

        velocity_zero.terminal = True  # type: ignore[attr-defined]  # a solve_ivp event's attribute
        # leaving the slip direction; a start at 0 going the right way is no event
        velocity_zero.direction = -s  # type: ignore[attr-defined]  # a solve_ivp event's attribute
        events: list[_Event] = [velocity_zero]
        if physical:
            # After a restart at the kink the start value is ~0 with either
            # sign, so the side comes from the crossing just made, not from y0.
            if restarted and self.kink_side != 0:
                self.kink_side = -self.kink_side
            else:
                g0 = self._inner(y0)
                self.kink_side = 0 if g0 == 0 else _sign(g0)
            # A normal force exactly 0 at a fresh start (e.g. theta = theta_dot = 0,
            # where it can stay 0) gets no restart event: scipy would take the
            # zero at both ends of a step for a crossing. Error control alone
            # copes with the kink (restarts only tighten the result, ~1e-11).
            if self.kink_side != 0:
                def normal_zero(t: float, y: np.ndarray) -> _Real:
                    return self._inner(y)

                normal_zero.terminal = True  # type: ignore[attr-defined]  # a solve_ivp event's attribute
                normal_zero.direction = -self.kink_side  # type: ignore[attr-defined]  # leaving the current side
                events.append(normal_zero)
        return rhs, events

    def stuck(self, y0: np.ndarray) -> tuple[_Rhs, list[_Event], np.ndarray, Callable[[np.ndarray], np.ndarray]]:
        c = self.c
        rs = float(y0[2])
        sin = math.sin

        def rhs(t: float, z: np.ndarray) -> list[float]:
            return [z[1], _theta_ddot(c, z[0], z[1], rs, 0.0, sin)]

        def slack(t: float, z: np.ndarray) -> float:  # |needed force| - mu N (- floor): negative while the slider holds
            F, bound = self.hold((z[0], z[1], rs))
            return abs(F) - bound

        slack.terminal = True  # type: ignore[attr-defined]  # a solve_ivp event's attribute
        slack.direction = 1  # type: ignore[attr-defined]  # a solve_ivp event's attribute

        def expand(Z: np.ndarray) -> np.ndarray:
            Z = np.atleast_2d(Z)
            return np.column_stack([Z[:, 0], Z[:, 1], np.full(len(Z), rs), np.zeros(len(Z))])

        return rhs, [slack], np.array([y0[0], y0[1]], dtype=float), expand


class _SliderSystem:
    """The slider on a horizontal rod (paper Eq. 13); a stuck slider stays stuck."""

    n, iv, stuck_permanent = 2, 1, True

    def __init__(self, c: _Coeffs) -> None:
        self.c = c
        self.omega_max = self.omega_stuck = c.Omega_r

    def hold(self, y: _State) -> tuple[float, float]:
        # the spring alone acts on a resting slider; N = m g (gravity normal to the rod)
        c = self.c
        return -c.k * float(y[0]), (c.mu + _FORCE_FLOOR) * c.m * c.g

    def slip(self, s: int, y0: np.ndarray, restarted: bool) -> tuple[_Rhs, list[_Event]]:
        c = self.c
        wr2, zc, fg = c.k / c.m, c.c_r / c.m, c.mu * c.g * s

        def rhs(t: float, y: np.ndarray) -> list[float]:
            return [y[1], -wr2 * y[0] - zc * y[1] - fg]

        def velocity_zero(t: float, y: np.ndarray) -> _Real:
            return y[1]

        velocity_zero.terminal = True  # type: ignore[attr-defined]  # a solve_ivp event's attribute
        velocity_zero.direction = -s  # type: ignore[attr-defined]  # a solve_ivp event's attribute
        return rhs, [velocity_zero]


def _decide(system: _CoupledSystem | _SliderSystem, y: _State) -> int:
    """Mode at zero slider velocity: 0 stuck, +-1 slip direction."""
    F, bound = system.hold(y)
    if abs(F) <= bound:
        return 0
    return _sign(F)


def check_times(time_s: ArrayLike) -> np.ndarray:
    """``time_s`` as a float array: 1-D, at least one finite time, strictly increasing (DataError otherwise).

    Also the user-model simulator's check (:mod:`pendulum_rig.usersim`).
    """
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)):
        raise DataError(None, "time_s", "a 1-D array of at least one finite time", f"shape {t.shape}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        raise DataError(None, "time_s", "strictly increasing times", f"time_s[{i + 1}] <= time_s[{i}]")
    return t


def solve_mode(rhs: Callable[[float, np.ndarray], Any], t0: float, t1: float, y0: np.ndarray,
               events: list[_Event] | None, rtol: float, atol: float | np.ndarray, max_step: float, *,
               what: str = "non-smooth integration") -> Any:  # scipy's OdeResult
    """One smooth mode integrated by DOP853 with dense output up to its first terminal event.

    A failed integration is a SolverError, ``what`` naming it; ``rhs`` may return a list or an
    array. Also the user-model simulator's (:mod:`pendulum_rig._usersim_modes`).
    """
    sol = solve_ivp(rhs, (t0, t1), y0, method=_METHOD, events=events, dense_output=True,
                    rtol=rtol, atol=atol, max_step=max_step)
    if sol.status == -1:
        raise SolverError(f"{what} failed at t = {sol.t[-1]:.9g} s: {sol.message}",
                          Status(Outcome.FAILED, solver=_METHOD, detail=str(sol.message)))
    return sol


def _run_modes(system: _CoupledSystem | _SliderSystem, x0: np.ndarray, t: np.ndarray, rtol: float, atol: float,
               max_events: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Integrate mode by mode, switching at events; samples at ``t``."""
    T = t.size
    states = np.empty((T, system.n))
    stuck = np.zeros(T, dtype=bool)
    tiny = _TINY / system.omega_max
    t_end = float(t[-1])
    nxt = 0  # first sample not yet written

    def fill(sol_fun: Callable[[np.ndarray], np.ndarray], upto: float,
             expand: Callable[[np.ndarray], np.ndarray] | None, flag: bool) -> None:
        nonlocal nxt
        j = int(np.searchsorted(t, upto, side="right"))
        if j > nxt:
            Z = np.asarray(sol_fun(t[nxt:j])).T  # (samples, nz)
            states[nxt:j] = Z if expand is None else expand(Z)
            stuck[nxt:j] = flag
            nxt = j

    tc, y = float(t[0]), x0.copy()
    v = y[system.iv]
    mode = _decide(system, y) if v == 0 else _sign(v)
    if T == 1:
        states[0], stuck[0] = y, mode == 0
        return states, stuck, 0
    n_switch = n_terminal = 0
    nudge = restarted = False
    while nxt < T:
        if mode == 0:
            if system.stuck_permanent:  # nothing changes the forces on a resting slider
                states[nxt:] = y
                stuck[nxt:] = True
                break
            assert isinstance(system, _CoupledSystem)  # a slider that sticks stays stuck: the break above
            rhs, events, z0, expand = system.stuck(y)
        else:
            rhs, events = system.slip(mode, y, restarted)
            z0, expand = y, None
        max_step = _MAX_STEP / (system.omega_stuck if mode == 0 else system.omega_max)
        t_start = tc
        if nudge:
            # the previous segment ended where it began: step over the
            # degenerate start without events so that time advances
            t_n = min(tc + tiny, t_end)
            sol = solve_mode(rhs, tc, t_n, z0, None, rtol, atol, max_step)
            fill(sol.sol, t_n, expand, mode == 0)
            if t_n >= t_end:
                break
            tc, z0 = t_n, sol.y[:, -1]
        sol = solve_mode(rhs, tc, t_end, z0, events, rtol, atol, max_step)
        if sol.status != 1:  # reached the last sample
            fill(sol.sol, t_end, expand, mode == 0)
            break
        k = next(i for i, te in enumerate(sol.t_events) if len(te))
        t_e, z_e = float(sol.t_events[k][0]), np.array(sol.y_events[k][0], dtype=float)
        fill(sol.sol, t_e, expand, mode == 0)
        n_terminal += 1
        if n_terminal > max_events:
            raise SolverError(f"non-smooth simulation: more than {max_events} events by t = {t_e:.9g} s "
                              "(Zeno chattering?); raise max_events or check the parameters",
                              Status(Outcome.MAX_ITERATIONS, solver="events", detail=f"max_events = {max_events}"))
        nudge = (t_e - t_start) <= tiny
        y = z_e if expand is None else expand(z_e)[0]
        restarted = False
        if mode == 0:  # breakaway: slip towards the force that the friction no longer holds
            F, _ = system.hold(y)
            mode = _sign(F)
            n_switch += 1
        elif k == 0:  # slider velocity zero: stick or slip on
            y[system.iv] = 0.0
            mode = _decide(system, y)
            n_switch += 1
        else:  # kink of the physical normal force: same mode, fresh integrator
            restarted = True
        tc = t_e
    return states, stuck, n_switch


# --- public driver ---------------------------------------------------------------------------
def simulate_nonsmooth(kind: str, x0: ArrayLike, phys: PhysicalParameters, time_s: ArrayLike, *,
                       normal_force: str = "physical",
                       rtol: float = 1e-10, atol: float = 1e-12, max_events: int = 100_000) -> NonsmoothResult:
    """Simulate one rig with exact (non-smooth) Coulomb friction and true stick-slip.

    Parameters
    ----------
    kind : {"coupled", "locked", "slider"}
        ``coupled``: paper Eq. (5) corrected (MODEL.md), ``x = [theta,
        theta_dot, r, r_dot]``. ``locked``: paper Eq. (11), slider clamped at
        ``r = L``, ``x = [theta, theta_dot]``. ``slider``: paper Eq. (13),
        horizontal rod, ``x = [x, x_dot]`` measured from the rest position.
    x0 : array_like, shape (n,)
        State at ``time_s[0]`` (SI).
    phys : PhysicalParameters
    time_s : array_like, shape (T,)
        Strictly increasing sample times, s.
    normal_force : {"physical", "paper"}
        Friction form of the coupled rig (ignored by the other kinds).
    rtol, atol : float
        ``solve_ivp`` tolerances (on every state component, SI units).
    max_events : int
        Cap on the number of terminal events (Zeno guard).

    Returns
    -------
    NonsmoothResult
        States sampled exactly at ``time_s`` from each segment's dense output.

    Raises
    ------
    DataError
        Unknown ``kind`` or ``normal_force``, ``x0`` of the wrong length or not
        finite, ``time_s`` empty, not finite or not strictly increasing, bad
        tolerances.
    SolverError
        More than ``max_events`` events (status ``MAX_ITERATIONS``), or the
        integrator failed (``FAILED``, DOP853's message as the detail).

    Notes
    -----
    Algorithm in the module docstring. A ``coupled`` or ``slider`` start with
    zero slider velocity begins stuck or slipping by the same rule as at an
    event.
    """
    if kind not in NONSMOOTH_KINDS:
        raise DataError(None, "kind", f"one of {NONSMOOTH_KINDS}", repr(kind))
    _check_phys(phys)
    physical = _check_normal_force(normal_force)
    n = len(NONSMOOTH_COLUMNS[kind])
    x0 = np.asarray(x0, dtype=float).ravel()
    if x0.size != n:
        raise DataError(None, "x0", f"{n} values {NONSMOOTH_COLUMNS[kind]}", f"{x0.size} values")
    if not np.all(np.isfinite(x0)):
        raise DataError(None, "x0", "finite values", repr(x0.tolist()))
    t = check_times(time_s)
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise DataError(None, name, "a positive finite tolerance", repr(tol))
    if not (isinstance(max_events, int) and max_events >= 1):
        raise DataError(None, "max_events", "a positive integer", repr(max_events))

    c = _Coeffs.of(phys)
    if kind == "locked":
        # Paper Eq. (11): omega_n = omega_s (MODEL.md), hat_delta1 = c_theta / It,
        # hat_delta2 = d / It. Smooth (the drag |theta_dot| theta_dot is C^1), no events.
        w2, h1, h2 = c.omega_s**2, c.c_theta / c.It, c.d / c.It

        def rhs(t_: float, y: np.ndarray) -> list[float]:
            return [y[1], -w2 * math.sin(y[0]) - h1 * y[1] - h2 * abs(y[1]) * y[1]]

        if t.size == 1:
            states = x0[None, :].copy()
        else:
            sol = solve_mode(rhs, float(t[0]), float(t[-1]), x0, None, rtol, atol, _MAX_STEP / c.omega_s)
            states = np.asarray(sol.sol(t)).T
            states[0] = x0
        return NonsmoothResult(kind, t.copy(), states, np.zeros(t.size, dtype=bool), 0)

    system = _CoupledSystem(c, physical) if kind == "coupled" else _SliderSystem(c)
    states, stuck, n_events = _run_modes(system, x0, t, rtol, atol, max_events)
    return NonsmoothResult(kind, t.copy(), states, stuck, n_events)
