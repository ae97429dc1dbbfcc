"""The event-driven stick-slip integration of a user model (internal to :mod:`pendulum_rig.usersim`).

It generalises :mod:`pendulum_rig.nonsmooth` (read its module docstring first) from the rig's one
slider to a general mass matrix and any number of Coulomb terms, one per coordinate. Each term
``j`` (on coordinate ``i = index[j]``) is in a mode ``s_j``: +1 or -1 (slipping, the force
``f_j = -mu_j |N_j| s_j``) or 0 (stuck: ``q_dot_i = 0`` held, ``q_ddot_i = 0``, ``f_j`` the force
that keeps it there). In every mode set the accelerations and forces solve one linear system::

    M q_ddot - sum_j e_i f_j = Q_free
    f_j + mu_j s_j sigma_j (N_j(q_ddot))  = 0      slipping j (sigma_j = sgn N_j on the segment)
    q_ddot_i                              = 0      stuck j

A normal force is the reaction of a contact, affine in the accelerations (Newton's law), so this
is exact in one solve: ``N_j(q_ddot) = N_j(0) + dN_j/dq_ddot q_ddot`` (a fixed point, as the smoothed
``ode()`` uses, would leave an error ``b^2`` of the friction's change of the accelerations and
diverge for ``|b| >= 1``). A normal force not affine in the accelerations (the model's
``Pieces.affine`` False) is solved by Newton's method on the same system, to the rounding.

Events (terminal, scipy ``DOP853``, one integration per segment of constant modes):

* slipping ``j``: its velocity reaches 0 (crossing in the direction ``-s_j``); there the modes are
  re-decided (:meth:`_System.settle`): ``j`` stuck if its holding force is within ``mu_j |N_j|``
  (static = kinetic coefficient), else slipping in the direction of the force it would need;
* stuck ``j``: the slack ``|f_j| - mu_j |N_j|`` (minus a floor) rises through 0: it breaks away in
  the direction of the force that the friction no longer holds, ``-sgn f_j``;
* slipping ``j``: its signed normal force crosses 0 (the kink of ``|N_j|``): the integrator is
  restarted in the same modes so that every step sees a smooth right-hand side.

After any switch every stuck term is re-checked (a term's stick or release changes the others'
holding forces): the one whose slack is most positive breaks away, and so on until every stuck
slack is negative. The guards are nonsmooth.py's: a friction floor of ``1e-12`` of the term's
``force_scale`` (a balanced rest is stuck with a strictly negative slack), no kink event on a
segment that starts with a normal force of exactly 0, a step cap of ``0.5 / omega`` (the model's
fastest linearised frequency at the start and at its coordinates' ``initial`` values, so no step holds
two velocity zeros; known inputs faster than that need ``simulate_user``'s ``max_step``), an event-free nudge of
``1e-9 / omega`` after a segment that ends where it began (Zeno guard), and at most
``max_events`` events (then :class:`~pendulum_rig.errors.SolverError`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._usermodel_derive import Pieces
from .errors import SolverError
from .kernels import Kernel
from .nonsmooth import solve_mode
from .status import Outcome, Status

__all__ = ["Segments", "run_modes", "step_frequency"]

#: How a failed integration is named (:func:`pendulum_rig.nonsmooth.solve_mode`).
_WHAT = "user simulation: the integration"
# Largest step, in units of 1 / omega (nonsmooth.py's _MAX_STEP): a velocity's zeros are pi / omega
# apart, six steps, so that an event is never hidden between two step ends.
_MAX_STEP = 0.5
# Degenerate-event threshold and nudge, in units of 1 / omega (nonsmooth.py's _TINY).
_TINY = 1e-9
# The friction bound's floor, in units of the term's force_scale (nonsmooth.py's _FORCE_FLOOR: 1e-12 m g).
_FORCE_FLOOR = 1e-12
# Newton's method on a normal force not affine in the accelerations: at most this many passes, until the
# accelerations change by less than this (relative): the rounding of the linear solve.
_NEWTON_PASSES, _NEWTON_TOL = 50, 1e-14

_Event = Callable[[float, np.ndarray], float]


@dataclass(frozen=True)
class _Eval:
    """The accelerations (n,), the Coulomb forces (k,), the signed normal forces (k,), the bounds
    ``mu |N| + floor`` (k,) at one state in one mode set."""

    qdd: np.ndarray
    f: np.ndarray
    N: np.ndarray
    bound: np.ndarray


@dataclass(frozen=True)
class Segments:
    """What :func:`run_modes` returns: the states (T, 2n) at the samples, the modes (T, k) int8 of
    each sample's segment, the Coulomb forces (T, k) there, and the number of stick/slip switches."""

    x: np.ndarray
    modes: np.ndarray
    force: np.ndarray
    n_events: int


class _System:
    """The model's pieces evaluated numerically at one parameter vector and input function."""

    def __init__(self, pieces: Pieces, n: int, p: np.ndarray, inputs: Callable[[float], np.ndarray] | None) -> None:
        self.pc, self.n, self.inputs = pieces, n, inputs
        self.idx = np.array(pieces.index, dtype=int)
        self.k = k = len(pieces.index)
        # evaluated in place (about 1 us a call instead of ~80 us through DM objects: the integrator
        # calls it tens of thousands of times)
        self._kernel = Kernel(pieces.dynamics)
        self._x, self._qdd, self._u, p_in = self._kernel.raw_in
        p_in[:] = p
        v = self._kernel.raw_out[0]
        cuts = np.cumsum([0, n * n, n, k, k, k * n, k])
        parts = (v[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True))
        self._M, self._Q, self._mu, self._N, self._J, self._fs = parts
        self._last: tuple[Any, _Eval] | None = None

    def u(self, t: float) -> np.ndarray:
        return np.zeros(0) if self.inputs is None else self.inputs(t)

    def _dynamics(self, y: np.ndarray, qdd: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """``M, Q_free, mu, N(qdd), dN/dqdd, force_scale`` at one state (copies: the kernel's output is reused)."""
        n, k = self.n, self.k
        self._x[:], self._qdd[:], self._u[:] = y, qdd, u
        self._kernel()
        return (self._M.reshape(n, n, order="F").copy(), self._Q.copy(), self._mu.copy(), self._N.copy(),
                self._J.reshape(k, n, order="F").copy(), self._fs.copy())

    def evaluate(self, t: float, y: np.ndarray, modes: tuple[int, ...], sigma: tuple[int, ...]) -> _Eval:
        """The consistent accelerations and forces (module docstring), the last one cached (scipy asks
        the right-hand side and then every event function at the same state)."""
        key = (t, y.tobytes(), modes, sigma)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        n, k, idx = self.n, self.k, self.idx
        u = self.u(t)
        qdd = np.zeros(n)
        sig = np.array([s if s else 1 for s in sigma], dtype=float)
        for _ in range(1 if self.pc.affine else _NEWTON_PASSES):
            M, Q, mu, N_at, J, fs = self._dynamics(y, qdd, u)
            for _ in range(k + 1):       # the normal forces' signs made consistent with the solve
                z = self._solve(M, Q, mu, N_at - J @ qdd, J, modes, sig)
                N = N_at + J @ (z[:n] - qdd)
                wrong = [j for j in range(k) if modes[j] and sig[j] * N[j] < 0]
                if not wrong:
                    break
                sig[wrong] = -sig[wrong]
            change = np.max(np.abs(z[:n] - qdd), initial=0.0)
            qdd = z[:n]
            if self.pc.affine or change <= _NEWTON_TOL * (1.0 + np.max(np.abs(qdd), initial=0.0)):
                break
        else:
            raise SolverError(f"user simulation: the normal forces' Newton iteration did not converge at t = {t:.9g} s",
                              Status(Outcome.MAX_ITERATIONS, solver="newton", detail="normal force"))
        stuck = [idx[j] for j in range(k) if modes[j] == 0]
        qdd[stuck] = 0.0                 # exactly: a stuck coordinate stays where it is
        out = _Eval(qdd=qdd, f=z[n:], N=N, bound=mu * np.abs(N) + _FORCE_FLOOR * np.abs(fs))
        self._last = (key, out)
        return out

    def _solve(self, M: np.ndarray, Q: np.ndarray, mu: np.ndarray, N0: np.ndarray, J: np.ndarray,
               modes: tuple[int, ...], sig: np.ndarray) -> np.ndarray:
        """``[q_ddot, f]`` of the linear system of the module docstring, ``N = N0 + J q_ddot``."""
        n, k = self.n, self.k
        A = np.zeros((n + k, n + k))
        b = np.zeros(n + k)
        A[:n, :n], b[:n] = M, Q
        for j in range(k):
            i = self.idx[j]
            A[i, n + j] = -1.0
            if modes[j]:
                c = mu[j] * modes[j] * sig[j]
                A[n + j, n + j], A[n + j, :n], b[n + j] = 1.0, c * J[j], -c * N0[j]
            else:
                A[n + j, i] = 1.0
        return np.asarray(np.linalg.solve(A, b))

    def rhs(self, modes: tuple[int, ...], sigma: tuple[int, ...]) -> Callable[[float, np.ndarray], np.ndarray]:
        def f(t: float, y: np.ndarray) -> np.ndarray:
            out = np.empty_like(y)
            out[0::2] = y[1::2]
            out[1::2] = self.evaluate(t, y, modes, sigma).qdd
            for j in range(self.k):
                if modes[j] == 0:
                    out[2 * self.idx[j]] = 0.0
            return out
        return f

    def events(self, modes: tuple[int, ...], sigma: tuple[int, ...]) -> tuple[list[_Event], list[tuple[str, int]]]:
        """The segment's terminal events and what each is: ``("velocity" | "normal" | "slack", j)``."""
        funcs: list[_Event] = []
        kinds: list[tuple[str, int]] = []

        def add(fn: _Event, direction: float, kind: str, j: int) -> None:
            fn.terminal = True  # type: ignore[attr-defined]  # a solve_ivp event's attribute
            fn.direction = direction  # type: ignore[attr-defined]  # a solve_ivp event's attribute
            funcs.append(fn)
            kinds.append((kind, j))

        for j in range(self.k):
            iv = 2 * int(self.idx[j]) + 1
            if modes[j]:
                def velocity(t: float, y: np.ndarray, iv: int = iv) -> float:
                    return float(y[iv])

                add(velocity, -modes[j], "velocity", j)   # leaving the slip direction
                if sigma[j]:             # none when the normal force starts at exactly 0 (it may stay there)
                    def normal(t: float, y: np.ndarray, j: int = j) -> float:
                        return float(self.evaluate(t, y, modes, sigma).N[j])

                    add(normal, -sigma[j], "normal", j)
            else:
                def slack(t: float, y: np.ndarray, j: int = j) -> float:
                    e = self.evaluate(t, y, modes, sigma)
                    return float(abs(e.f[j]) - e.bound[j])
                add(slack, 1.0, "slack", j)
        return funcs, kinds

    def settle(self, t: float, y: np.ndarray, modes: list[int]) -> tuple[int, ...]:
        """Release stuck terms whose holding force exceeds the friction bound, the largest excess
        first, until every stuck term holds."""
        for _ in range(self.k + 1):
            m = tuple(modes)
            e = self.evaluate(t, y, m, self.signs(t, y, m))
            excess = [(abs(e.f[j]) - e.bound[j], j) for j in range(self.k) if modes[j] == 0]
            worst = max(excess, default=(0.0, -1))
            if worst[0] <= 0:
                break
            modes[worst[1]] = 1 if e.f[worst[1]] < 0 else -1
        return tuple(modes)

    def signs(self, t: float, y: np.ndarray, modes: tuple[int, ...], keep: tuple[int, ...] | None = None,
              flipped: int = -1) -> tuple[int, ...]:
        """The normal forces' signs at a segment's start: consistent with the solve, but for `flipped`,
        restarted at its kink (its value there is ~0 of either sign: the side is the one it crossed to)."""
        guess = keep if keep is not None else (1,) * self.k
        N = self.evaluate(t, y, modes, guess).N
        out = [int(np.sign(N[j])) for j in range(self.k)]
        if keep is not None and 0 <= flipped:
            out[flipped] = -keep[flipped] if keep[flipped] else 0
        return tuple(out)


def step_frequency(pieces: Pieces, states: list[np.ndarray], u: np.ndarray, p: np.ndarray) -> float:
    """The fastest frequency (rad/s) of the model linearised at `states`: ``sqrt |eig(M^-1 K)|`` and the
    damping rates ``|eig(M^-1 C)|``; 0 for a model with neither."""
    omega = 0.0
    for x in states:
        M, K, C = (np.asarray(a, dtype=float) for a in pieces.linear(x, u, p))
        for A, root in ((K, True), (C, False)):
            lam = np.abs(np.linalg.eigvals(np.linalg.solve(M, A)))
            top = float(np.max(lam, initial=0.0))
            omega = max(omega, np.sqrt(top) if root else top)
    return omega if np.isfinite(omega) else 0.0


def _initial_modes(system: _System, t0: float, y: np.ndarray) -> tuple[int, ...]:
    """Slipping the way a moving coordinate moves; a resting one stuck unless its holding force exceeds the bound."""
    modes = [int(np.sign(y[2 * i + 1])) for i in system.idx]
    return system.settle(t0, y, modes)


def run_modes(pieces: Pieces, n: int, p: np.ndarray, inputs: Callable[[float], np.ndarray] | None, x0: np.ndarray,
              t: np.ndarray, *, rtol: float, atol: np.ndarray, max_events: int, omega: float,
              max_step: float | None = None) -> Segments:
    """Integrate mode set by mode set, switching at events (module docstring); samples at `t`. `max_step`
    (s), when given, caps the steps further than ``0.5 / omega``."""
    system = _System(pieces, n, p, inputs)
    T, k = t.size, system.k
    X, modes_out, force = np.empty((T, 2 * n)), np.zeros((T, k), dtype=np.int8), np.zeros((T, k))
    t_end = float(t[-1])
    tiny = _TINY / omega if omega > 0 else _TINY * max(t_end - float(t[0]), 1.0)
    max_step = min(_MAX_STEP / omega if omega > 0 else np.inf, np.inf if max_step is None else max_step)
    nxt = 0                               # the first sample not yet written

    def fill(sol_fun: Callable[[np.ndarray], np.ndarray], upto: float, modes: tuple[int, ...],
             sigma: tuple[int, ...], held: np.ndarray) -> None:
        nonlocal nxt
        j = int(np.searchsorted(t, upto, side="right"))
        if j > nxt:
            Z = np.asarray(sol_fun(t[nxt:j])).T
            stuck = [2 * int(system.idx[i]) for i in range(k) if modes[i] == 0]
            Z[:, stuck], Z[:, [s + 1 for s in stuck]] = held[stuck], 0.0   # exactly (the dense output rounds)
            X[nxt:j], modes_out[nxt:j] = Z, modes
            for r in range(nxt, j):
                force[r] = system.evaluate(float(t[r]), X[r], modes, sigma).f if k else force[r]
            nxt = j

    tc, y = float(t[0]), x0.copy()
    modes = _initial_modes(system, tc, y)
    sigma = system.signs(tc, y, modes)
    if T == 1:
        fill(lambda s: y[:, None] * np.ones(len(s)), tc, modes, sigma, y)
        return Segments(X, modes_out, force, 0)
    n_switch = n_terminal = 0
    nudge = False
    while nxt < T:
        rhs = system.rhs(modes, sigma)
        events, kinds = system.events(modes, sigma)
        t_start, y_start = tc, y.copy()
        if nudge:                         # the last segment ended where it began: step over it without events
            t_n = min(tc + tiny, t_end)
            sol = solve_mode(rhs, tc, t_n, y, None, rtol, atol, max_step, what=_WHAT)
            fill(sol.sol, t_n, modes, sigma, y_start)
            if t_n >= t_end:
                break
            tc, y = t_n, sol.y[:, -1].copy()
        sol = solve_mode(rhs, tc, t_end, y, events or None, rtol, atol, max_step, what=_WHAT)
        if sol.status != 1:               # reached the last sample
            fill(sol.sol, t_end, modes, sigma, y_start)
            break
        e = next(i for i, te in enumerate(sol.t_events) if len(te))
        t_e, y = float(sol.t_events[e][0]), np.array(sol.y_events[e][0], dtype=float)
        fill(sol.sol, t_e, modes, sigma, y_start)
        for j in range(k):                # the stuck coordinates exactly where they were held
            if modes[j] == 0:
                i = 2 * int(system.idx[j])
                y[i], y[i + 1] = y_start[i], 0.0
        n_terminal += 1
        if n_terminal > max_events:
            raise SolverError(f"user simulation: more than {max_events} events by t = {t_e:.9g} s (Zeno chattering?); "
                              "raise max_events or check the parameters",
                              Status(Outcome.MAX_ITERATIONS, solver="events", detail=f"max_events = {max_events}"))
        nudge = (t_e - t_start) <= tiny
        kind, j = kinds[e]
        if kind == "normal":              # the kink of |N_j|: the same modes, a fresh integrator
            sigma = system.signs(t_e, y, modes, keep=sigma, flipped=j)
        else:
            new = list(modes)
            if kind == "velocity":        # slip ended: stick, or slip on (settle decides)
                y[2 * int(system.idx[j]) + 1] = 0.0
                new[j] = 0
            else:                         # breakaway, towards the force the friction no longer holds
                f = system.evaluate(t_e, y, modes, sigma).f[j]
                new[j] = 1 if f < 0 else -1
            modes = system.settle(t_e, y, new)
            sigma = system.signs(t_e, y, modes)
            n_switch += 1
        tc = t_e
    return Segments(X, modes_out, force, n_switch)
