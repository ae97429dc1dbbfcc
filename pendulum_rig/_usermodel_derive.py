"""The equations of a :class:`pendulum_rig.usermodel.UserModel`, derived (Lagrange) and checked.

Internal to :mod:`pendulum_rig.usermodel` (it takes the model as it is, duck-typed: importing
the module that imports this one would be a circle). Every expression of the user's file is
evaluated once on CasADi SX symbols; what it returns is checked (a scalar, or 3x1 for a marker;
no acceleration outside a Coulomb normal force) and any exception it raises becomes a one-line
:class:`~pendulum_rig.errors.DataError` naming the file and the expression.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .errors import DataError, name_list
from .model import ModelOptions

__all__ = ["Derived", "Pieces", "Symbols", "derive", "derive_pieces"]


@dataclass(frozen=True)
class Derived:
    """A user model's functions (built once per model).

    Attributes
    ----------
    ode : casadi.Function
        ``(x, u, p, eps) -> x_dot``.
    ode_w : casadi.Function
        ``(x, w, u, p, eps) -> x_dot``, ``w`` (n_dof,) added to the accelerations.
    markers : casadi.Function
        ``(x, p) -> y`` (3 per marker, mm).
    energy : casadi.Function
        ``(x, u, p) -> (T, V)``.
    """

    ode: ca.Function
    ode_w: ca.Function
    markers: ca.Function
    energy: ca.Function


@dataclass(frozen=True)
class Pieces:
    """A user model's unsmoothed pieces, for the event-driven simulator (built once per model).

    Lagrange's equations are ``M q_ddot = Q_free + sum_j e_{index[j]} f_j`` with ``f_j`` the
    Coulomb force of term ``j`` (``-mu_j |N_j| sgn(q_dot)`` while slipping), coordinates in state order.

    Attributes
    ----------
    dynamics : casadi.Function
        ``(x (2n,), qdd (n,), u (3m,), p (np,)) -> v``, one packed column (one conversion per
        call, the simulator calls it thousands of times): ``M`` (n x n, column-major), ``Q_free``
        (n), then per Coulomb term ``mu`` (k), the signed normal force ``N`` at `qdd` (k),
        ``dN/dqdd`` (k x n, column-major) and the force scale (k).
    linear : casadi.Function
        ``(x, u, p) -> (M, K, C)``: ``K = -dQ_free/dq``, ``C = -dQ_free/dq_dot`` (the step cap's frequencies).
    index : tuple of int
        Per Coulomb term, its coordinate's place in ``q`` (state order).
    affine : bool
        Every normal force affine in the accelerations (then one linear solve is exact).
    """

    dynamics: ca.Function
    linear: ca.Function
    index: tuple[int, ...]
    affine: bool


class Symbols:
    """The namespace ``s`` an expression is evaluated on: the model's symbols as attributes, read-only.

    Parameters
    ----------
    table : dict of str to casadi.SX
        Name -> scalar symbol.
    source : str or None
        The model's file (for the error of an unknown name).
    item : str
        The expression being evaluated (for the same error).
    """

    __slots__ = ("_table", "_source", "_item")

    def __init__(self, table: dict[str, ca.SX], source: str | None, item: str):
        object.__setattr__(self, "_table", table)
        object.__setattr__(self, "_source", source)
        object.__setattr__(self, "_item", item)

    def __getattr__(self, name: str) -> ca.SX:
        if name.startswith("__"):                # copy, pickle and friends probe dunders: not symbols
            raise AttributeError(name)
        table = object.__getattribute__(self, "_table")
        if name in table:
            return table[name]
        raise DataError(object.__getattribute__(self, "_source"), object.__getattribute__(self, "_item"),
                        f"a symbol of the model ({name_list(table)})", f"s.{name}")

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("the model's symbols are read-only")

    def __dir__(self) -> list[str]:
        return sorted(object.__getattribute__(self, "_table"))


@dataclass(frozen=True)
class _Sym:
    """The SX symbols of one derivation, coordinates in state order (rigid first)."""

    q: ca.SX          # (n,)
    qd: ca.SX         # (n,)
    qdd: ca.SX        # (n,)
    ui: ca.SX         # (m,) the inputs, their rates and their accelerations
    udi: ca.SX
    uddi: ca.SX
    u: ca.SX          # (3 m,) [u, u_dot, u_ddot] per input: the functions' input
    p: ca.SX          # (np,)
    eps: ca.SX
    x: ca.SX          # (2 n,) [q, q_dot] per coordinate
    table: dict[str, ca.SX]
    index: dict[str, int]   # coordinate name -> its place in q


def _symbols(model: Any) -> _Sym:
    table: dict[str, ca.SX] = {}
    qs: list[ca.SX] = []
    qds: list[ca.SX] = []
    qdds: list[ca.SX] = []
    xs: list[ca.SX] = []
    for c in model.state_coordinates:
        q, qd, qdd = ca.SX.sym(c.name), ca.SX.sym(f"{c.name}_dot"), ca.SX.sym(f"{c.name}_ddot")
        table.update({c.name: q, f"{c.name}_dot": qd, f"{c.name}_ddot": qdd})
        qs.append(q)
        qds.append(qd)
        qdds.append(qdd)
        xs += [q, qd]
    ps = [ca.SX.sym(p.name) for p in model.parameters]
    table.update({p.name: s for p, s in zip(model.parameters, ps, strict=True)})
    us: list[ca.SX] = []
    uds: list[ca.SX] = []
    udds: list[ca.SX] = []
    for i in model.inputs:
        trio = (ca.SX.sym(i.name), ca.SX.sym(f"{i.name}_dot"), ca.SX.sym(f"{i.name}_ddot"))
        table.update({i.name: trio[0], f"{i.name}_dot": trio[1], f"{i.name}_ddot": trio[2]})
        us.append(trio[0])
        uds.append(trio[1])
        udds.append(trio[2])
    u = [e for trio in zip(us, uds, udds, strict=True) for e in trio]

    def vec(items: list[ca.SX], name: str) -> ca.SX:
        return ca.vertcat(*items) if items else ca.SX.sym(name, 0)

    return _Sym(q=vec(qs, "q"), qd=vec(qds, "qd"), qdd=vec(qdds, "qdd"), ui=vec(us, "ui"), udi=vec(uds, "udi"),
                uddi=vec(udds, "uddi"), u=vec(u, "u"), p=vec(ps, "p"), eps=ca.SX.sym("eps"), x=vec(xs, "x"),
                table=table, index={c.name: k for k, c in enumerate(model.state_coordinates)})


def _call(model: Any, item: str, fn: Any, sym: _Sym) -> Any:
    """``fn(s)`` (a constant as it is); an exception of the user's code as a one-line DataError."""
    if not callable(fn):
        return fn
    try:
        return fn(Symbols(sym.table, model.source, item))
    except DataError:
        raise
    except Exception as e:                        # the user's code: its exception named on one line
        first = (str(e).strip().splitlines() or [""])[0]
        raise DataError(model.source, item, "an expression of the symbols s", f"{type(e).__name__}: {first}") from None


def _expression(model: Any, item: str, value: Any, sym: _Sym, *, shape: tuple[int, int] = (1, 1),
                accelerations: bool = False) -> ca.SX:
    """`value` as an SX of `shape`, free of the coordinates' accelerations unless `accelerations`."""
    what = "a scalar expression" if shape == (1, 1) else f"a {shape[0]}x{shape[1]} expression"
    try:
        e = ca.vertcat(*value) if isinstance(value, (list, tuple)) else ca.SX(value)
        e = ca.SX(e)
    except Exception:                             # an MX, a string, None: not an SX expression
        raise DataError(model.source, item, f"{what} (casadi SX of the symbols s)", type(value).__name__) from None
    if e.shape != shape:
        raise DataError(model.source, item, what, f"shape {e.shape[0]}x{e.shape[1]}")
    if not accelerations and sym.qdd.numel() and ca.depends_on(e, sym.qdd):
        raise DataError(model.source, item, "no acceleration (s.<name>_ddot only in a Coulomb normal force)",
                        "an acceleration")
    return e


def _term(model: Any, item: str, fn: Any, sym: _Sym, **kw: Any) -> ca.SX:
    return _expression(model, item, _call(model, item, fn, sym), sym, **kw)


def _applied_forces(model: Any, sym: _Sym) -> ca.SX:
    """``Q = -dD/dq_dot + forces``, shape (n,)."""
    n = sym.q.numel()
    Q = ca.SX.zeros(n)
    if model.dissipation is not None:
        D = _term(model, "dissipation", model.dissipation, sym)
        Q = Q - ca.gradient(D, sym.qd)
    if model.forces is not None:
        forces = _call(model, "forces", model.forces, sym)
        if not hasattr(forces, "items"):
            raise DataError(model.source, "forces", "a mapping {coordinate: expression}", type(forces).__name__)
        for name, value in forces.items():
            if name not in sym.index:
                raise DataError(model.source, "forces", f"coordinates' names ({name_list(sym.index)})", repr(name))
            Q[sym.index[name]] += _expression(model, f"forces[{name!r}]", value, sym)
    return Q


def _coulomb_forces(model: Any, sym: _Sym) -> tuple[ca.SX, list[tuple[str, ca.SX]]]:
    """The Coulomb generalised forces, shape (n,) (may depend on the accelerations), and their scales (to check
    positive at the guesses)."""
    opts = ModelOptions(smoothing=model.smoothing)
    C = ca.SX.zeros(sym.q.numel())
    scales: list[tuple[str, ca.SX]] = []
    for k, cf in enumerate(model.coulomb):
        i = sym.index[cf.coordinate]
        item = f"coulomb[{k}] ({cf.coordinate})"
        mu = _term(model, f"{item}: coefficient", cf.coefficient, sym)
        N = _term(model, f"{item}: normal_force", cf.normal_force, sym, accelerations=True)
        vs = _term(model, f"{item}: velocity_scale", cf.velocity_scale, sym)
        fs = _term(model, f"{item}: force_scale", cf.force_scale, sym)
        scales += [(f"{item}: velocity_scale", vs), (f"{item}: force_scale", fs)]
        C[i] += -mu * fs * opts.abs(N / fs, sym.eps) * opts.sgn(sym.qd[i] / vs, sym.eps)
    return C, scales


def _lagrange(model: Any, sym: _Sym) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """``T``, ``V``, the mass matrix ``M`` and the right-hand side without Coulomb friction, ``Q_free``:
    Lagrange's equations are ``M q_ddot = Q_free + (the Coulomb forces)``."""
    T = _term(model, "kinetic", model.kinetic, sym)
    V = _term(model, "potential", model.potential, sym)
    L = T - V
    pL = ca.gradient(L, sym.qd)                   # the generalised momenta
    if sym.uddi.numel() and ca.depends_on(pL, sym.uddi):
        # d/dt of the momenta would need the inputs' third derivatives
        raise DataError(model.source, "kinetic", "momenta free of the inputs' accelerations (s.<input>_ddot)",
                        "a dependence on them")
    M = ca.jacobian(pL, sym.qd)
    # everything of d/dt(dL/dq_dot) except M q_ddot, minus dL/dq
    bias = ca.jacobian(pL, sym.q) @ sym.qd - ca.gradient(L, sym.q)
    if sym.ui.numel():
        bias += ca.jacobian(pL, sym.ui) @ sym.udi + ca.jacobian(pL, sym.udi) @ sym.uddi
    return T, V, M, _applied_forces(model, sym) - bias


def _accelerations(model: Any, sym: _Sym) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, list[tuple[str, ca.SX]]]:
    """``q_ddot`` by Lagrange (general mass matrix), with T, V, M and the Coulomb scales."""
    T, V, M, rhs = _lagrange(model, sym)
    C, scales = _coulomb_forces(model, sym)
    if not model.coulomb:
        return ca.solve(M, rhs), T, V, M, scales
    if not ca.depends_on(C, sym.qdd):
        return ca.solve(M, rhs + C), T, V, M, scales
    # a normal force of the accelerations: without friction, then two fixed-point passes (exact when
    # the accelerations it needs are not changed by the friction it sets, UserModel's docstring)
    qdd = ca.solve(M, rhs)
    for _ in range(2):
        qdd = ca.solve(M, rhs + ca.substitute(C, sym.qdd, qdd))
    return qdd, T, V, M, scales


def _markers(model: Any, sym: _Sym) -> ca.SX:
    ys = []
    others = ca.vertcat(sym.qd, sym.u)
    for name, fn in model.markers.items():
        item = f"markers[{name!r}]"
        y = _term(model, item, fn, sym, shape=(3, 1))
        if not ca.depends_on(y, sym.q):
            raise DataError(model.source, item, "a position that depends on a coordinate", "none of them")
        if others.numel() and ca.depends_on(y, others):
            raise DataError(model.source, item, "an expression of the coordinates and parameters",
                            "a velocity or an input")
        ys.append(y)
    return ca.vertcat(*ys)


def _check_at_guesses(model: Any, sym: _Sym, M: ca.SX, scales: list[tuple[str, ca.SX]]) -> None:
    """The mass matrix positive definite, the Coulomb scales positive, at the guesses, the coordinates'
    ``initial`` values, at rest, the inputs 0."""
    f = ca.Function("at_guesses", [sym.x, sym.u, sym.p], [M] + [s for _, s in scales])
    args = [model.x_initial, np.zeros(sym.u.numel()), model.guess]
    out = f(*args)
    Mn = np.asarray(out[0] if scales else out, dtype=float).reshape(M.shape)
    where = "at the guesses and the coordinates' initial values"
    if not np.all(np.isfinite(Mn)):
        raise DataError(model.source, "kinetic", f"a finite mass matrix d2T/dq_dot^2 {where}", repr(Mn.tolist()))
    if np.max(np.abs(Mn - Mn.T)) > 1e-9 * max(np.max(np.abs(Mn)), 1e-300):
        raise DataError(model.source, "kinetic", f"a symmetric mass matrix {where}", repr(Mn.tolist()))
    eig = np.linalg.eigvalsh(0.5 * (Mn + Mn.T))
    # relative to the largest: a mass matrix this ill-conditioned is singular in double precision
    if not eig[0] > 1e-12 * max(eig[-1], 0.0):
        raise DataError(model.source, "kinetic", f"a positive definite (non-singular) mass matrix {where}",
                        f"eigenvalues {name_list(f'{e:.3g}' for e in eig)}")
    for (item, _), value in zip(scales, out[1:] if scales else [], strict=True):
        v = float(value)
        if not v > 0:
            raise DataError(model.source, item, f"a positive scale {where}", f"{v:g}")


def derive(model: Any) -> Derived:
    """The model's ODE, markers and energies as CasADi Functions, every expression checked.

    Parameters
    ----------
    model : pendulum_rig.usermodel.UserModel

    Returns
    -------
    Derived
    """
    sym = _symbols(model)
    qdd, T, V, M, scales = _accelerations(model, sym)
    y = _markers(model, sym)
    _check_at_guesses(model, sym, M, scales)
    n = sym.q.numel()
    w = ca.SX.sym("w", n)
    xdot = ca.vertcat(*[e for i in range(n) for e in (sym.qd[i], qdd[i])])
    xdot_w = ca.vertcat(*[e for i in range(n) for e in (sym.qd[i], qdd[i] + w[i])])
    return Derived(
        ode=ca.Function("user_ode", [sym.x, sym.u, sym.p, sym.eps], [xdot], ["x", "u", "p", "eps"], ["x_dot"]),
        ode_w=ca.Function("user_ode_w", [sym.x, w, sym.u, sym.p, sym.eps], [xdot_w],
                          ["x", "w", "u", "p", "eps"], ["x_dot"]),
        markers=ca.Function("user_markers", [sym.x, sym.p], [y], ["x", "p"], ["y"]),
        energy=ca.Function("user_energy", [sym.x, sym.u, sym.p], [T, V], ["x", "u", "p"], ["T", "V"]))


def derive_pieces(model: Any) -> Pieces:
    """The unsmoothed mass matrix, right-hand side and Coulomb terms of a model (already :func:`derive`-d:
    every expression was checked there).

    Parameters
    ----------
    model : pendulum_rig.usermodel.UserModel

    Returns
    -------
    Pieces
    """
    sym = _symbols(model)
    _, _, M, Q = _lagrange(model, sym)
    n, k = sym.q.numel(), len(model.coulomb)
    mus, Ns, fss = [], [], []
    for j, cf in enumerate(model.coulomb):
        item = f"coulomb[{j}] ({cf.coordinate})"
        mus.append(_term(model, f"{item}: coefficient", cf.coefficient, sym))
        Ns.append(_term(model, f"{item}: normal_force", cf.normal_force, sym, accelerations=True))
        fss.append(_term(model, f"{item}: force_scale", cf.force_scale, sym))

    def col(items: list[ca.SX]) -> ca.SX:
        return ca.vertcat(*items) if items else ca.SX(0, 1)

    N = col(Ns)
    JN = ca.jacobian(N, sym.qdd) if k else ca.SX(0, n)
    packed = ca.densify(ca.vertcat(ca.vec(M), Q, col(mus), N, ca.vec(JN), col(fss)))
    dynamics = ca.Function("user_pieces", [sym.x, sym.qdd, sym.u, sym.p], [packed], ["x", "qdd", "u", "p"], ["v"])
    linear = ca.Function("user_linear", [sym.x, sym.u, sym.p],
                         [M, -ca.jacobian(Q, sym.q), -ca.jacobian(Q, sym.qd)], ["x", "u", "p"], ["M", "K", "C"])
    affine = not (k and ca.depends_on(JN, sym.qdd))
    return Pieces(dynamics=dynamics, linear=linear, index=tuple(sym.index[cf.coordinate] for cf in model.coulomb),
                  affine=bool(affine))
