"""Bring your own rig: a small mechanical system described by its Lagrangian (issue 24, step A).

A user writes one Python file that builds a :class:`UserModel` from its
coordinates, parameters, known inputs, kinetic and potential energies,
Rayleigh dissipation, other generalised forces, smoothed Coulomb friction and
markers; the project derives the equations of motion (Lagrange, a general
symmetric mass matrix) and a :class:`~pendulum_rig.statespace.StateSpaceModel`
for the estimators (:func:`user_state_space`). :func:`load_model` imports such
a file. Every expression is a function of one argument ``s``, the model's
symbols by name (attributes)::

    s.<coordinate>, s.<coordinate>_dot     the coordinates and their velocities
    s.<coordinate>_ddot                    accelerations: only in a Coulomb normal force
    s.<parameter>                          the parameters
    s.<input>, s.<input>_dot, s.<input>_ddot   a known input u(t) and its derivatives

Example: a model file (``pendulum_slider.py``; ``tests/test_usermodel.py`` loads this very text)::

    import casadi as ca
    from pendulum_rig import Coordinate, Coulomb, Parameter, UserModel


    def kinetic(s):
        return 0.5 * (s.I0 + s.m * s.r**2) * s.theta_dot**2 + 0.5 * s.m * s.r_dot**2


    def potential(s):
        return -(s.MRc + s.m * s.r) * s.g * ca.cos(s.theta) + 0.5 * s.k * (s.r - s.l0)**2


    def normal_force(s):  # the rod pushing on the slider: it needs theta's acceleration
        return s.m * (s.g * ca.sin(s.theta) + s.r * s.theta_ddot + 2 * s.r_dot * s.theta_dot)


    MODEL = UserModel(
        name="pendulum-slider",
        coordinates=(Coordinate("theta", unit="rad", rigid=True, scale=0.1),
                     Coordinate("r", unit="m", initial=0.3, scale=1e-3)),
        parameters=(Parameter("I0", unit="kg m^2", guess=0.05, bounds=(1e-4, 1.0)),
                    Parameter("MRc", unit="kg m", guess=0.3, bounds=(1e-3, 10.0)),
                    Parameter("m", unit="kg", guess=0.2, bounds=(1e-3, 10.0), fitted=False),
                    Parameter("k", unit="N/m", guess=60.0, bounds=(1.0, 1e4)),
                    Parameter("l0", unit="m", guess=0.27, bounds=(0.0, 1.0)),
                    Parameter("c_r", unit="N s/m", guess=0.05, bounds=(0.0, 10.0)),
                    Parameter("d", unit="N m s^2", guess=1e-3, bounds=(0.0, 1.0)),
                    Parameter("mu", unit="1", guess=0.1, bounds=(0.0, 1.0)),
                    Parameter("g", unit="m/s^2", guess=9.81, bounds=(9.7, 9.9), fitted=False)),
        kinetic=kinetic,
        potential=potential,
        dissipation=lambda s: 0.5 * s.c_r * s.r_dot**2,                            # Rayleigh
        forces=lambda s: {"theta": -s.d * ca.fabs(s.theta_dot) * s.theta_dot},    # air drag
        coulomb=(Coulomb("r", coefficient=lambda s: s.mu, normal_force=normal_force,
                         velocity_scale=0.5, force_scale=lambda s: s.m * s.g),),
        markers={"SLIDER": lambda s: 1000 * ca.vertcat(s.r * ca.sin(s.theta), 0.0, -s.r * ca.cos(s.theta))},
    )

and its use::

    model = load_model("pendulum_slider.py")          # -> x = [theta, theta_dot, r, r_dot]
    ss = user_state_space(model, q=[0.05, 0.02], sigma_mm=0.2)
    result = pendulum_rig.ekf(ss, time_s, Y, x0=..., P0=...)
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import itertools
import keyword
import math
import re
import sys
import types
from collections.abc import Callable, Mapping
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ._usermodel_derive import Derived, Pieces, derive, derive_pieces
from .errors import DataError, name_list
from .statespace import StateSpaceModel

__all__ = ["Coordinate", "Parameter", "Input", "Coulomb", "UserModel", "load_model", "user_state_space"]

#: An expression of the model's symbols: ``f(s) -> casadi.SX`` (or a float).
Expression = Callable[[Any], Any]
#: A unit as it appears in a state's name (``rad``, ``m``, ``mm``, ``deg``).
_UNIT = re.compile(r"^[A-Za-z0-9]+$")
#: The friction smoothing width: the last entry of every user model's ``p`` (not a parameter's name).
_RESERVED = ("eps",)
#: Modules a loaded model file was imported as (a unique name each, so two files never share one).
_LOADED = itertools.count()


def _check_name(item: str, name: object) -> None:
    if not (isinstance(name, str) and name.isidentifier() and not keyword.iskeyword(name)):
        raise DataError(None, item, "a Python identifier (letters, digits, _)", repr(name))


def _check_finite(item: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataError(None, item, "a finite number", repr(value))
    return float(value)


@dataclass(frozen=True)
class Coordinate:
    """One generalised coordinate ``q`` of the model.

    Parameters
    ----------
    name : str
        A Python identifier; the symbols ``s.<name>``, ``s.<name>_dot`` and
        ``s.<name>_ddot`` (the acceleration, only in a Coulomb normal force).
    unit : str, keyword-only
        Letters and digits (``rad``, ``m``); the states are named
        ``f"{name}_{unit}"`` and ``f"{name}_dot_{unit}_s"`` (``theta_rad``, ``theta_dot_rad_s``).
    rigid : bool, default False, keyword-only
        Part of the rigid body's motion: listed first in the state vector and
        the outputs (at least one coordinate of a model is).
    initial : float, default 0.0, keyword-only
        A typical value (unit of the coordinate): where the mass matrix is checked.
    scale : float, default 1.0, keyword-only
        The coordinate's typical size (unit of the coordinate), the estimators'
        scaling of the state; its velocity's is ``10 * scale`` per second (the
        built-in rig's ratio: 0.1 rad and 1 rad/s, 1 mm and 10 mm/s).
    """

    name: str
    _: KW_ONLY
    unit: str
    rigid: bool = False
    initial: float = 0.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        _check_name("coordinate", self.name)
        if not (isinstance(self.unit, str) and _UNIT.match(self.unit)):
            raise DataError(None, f"coordinate {self.name!r}: unit", "letters and digits (rad, m)", repr(self.unit))
        object.__setattr__(self, "initial", _check_finite(f"coordinate {self.name!r}: initial", self.initial))
        scale = _check_finite(f"coordinate {self.name!r}: scale", self.scale)
        if scale <= 0:
            raise DataError(None, f"coordinate {self.name!r}: scale", "a positive typical size", repr(self.scale))
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "rigid", bool(self.rigid))

    @property
    def state_names(self) -> tuple[str, str]:
        """``(f"{name}_{unit}", f"{name}_dot_{unit}_s")``."""
        return f"{self.name}_{self.unit}", f"{self.name}_dot_{self.unit}_s"


@dataclass(frozen=True)
class Parameter:
    """One parameter of the model (a constant of its equations).

    Parameters
    ----------
    name : str
        A Python identifier, the symbol ``s.<name>`` (``eps`` is reserved: the friction smoothing).
    unit : str, keyword-only
        Its unit, in words (``kg``, ``N/m``): documentation.
    guess : float, keyword-only
        The nominal value (the default of :func:`user_state_space`), within `bounds`.
    bounds : (float, float), default (-inf, inf), keyword-only
        ``low < high``; infinite ends allowed.
    fitted : bool, default True, keyword-only
        Whether an identification fits it (False: a known constant such as ``g``).
    """

    name: str
    _: KW_ONLY
    unit: str
    guess: float
    bounds: tuple[float, float] = (-math.inf, math.inf)
    fitted: bool = True

    def __post_init__(self) -> None:
        _check_name("parameter", self.name)
        where = f"parameter {self.name!r}"
        if self.name in _RESERVED:
            raise DataError(None, where, "a name other than 'eps' (the friction smoothing width)", repr(self.name))
        guess = _check_finite(f"{where}: guess", self.guess)
        b = tuple(self.bounds) if isinstance(self.bounds, (tuple, list)) else ()
        if len(b) != 2 or any(isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) for v in b):
            raise DataError(None, f"{where}: bounds", "(low, high), two numbers", repr(self.bounds))
        low, high = float(b[0]), float(b[1])
        if not low < high:
            raise DataError(None, f"{where}: bounds", "low < high", repr(self.bounds))
        if not low <= guess <= high:
            raise DataError(None, f"{where}: guess", f"a value within the bounds [{low:g}, {high:g}]", f"{guess:g}")
        object.__setattr__(self, "guess", guess)
        object.__setattr__(self, "bounds", (low, high))
        object.__setattr__(self, "fitted", bool(self.fitted))


@dataclass(frozen=True)
class Input:
    """A known input ``u(t)`` (a shaker's base displacement, a driven length), read from a trial's column.

    Parameters
    ----------
    name : str
        A Python identifier; the symbols ``s.<name>``, ``s.<name>_dot``, ``s.<name>_ddot``.
    unit : str, keyword-only
        Its unit (documentation).
    column : str, keyword-only
        The trials' column that holds it (read by a later step: the estimators do not take inputs yet).
    """

    name: str
    _: KW_ONLY
    unit: str
    column: str

    def __post_init__(self) -> None:
        _check_name("input", self.name)
        if not (isinstance(self.column, str) and self.column):
            raise DataError(None, f"input {self.name!r}: column", "a column's name", repr(self.column))


@dataclass(frozen=True)
class Coulomb:
    """Smoothed Coulomb friction on one coordinate.

    The generalised force on `coordinate` is

        -coefficient * force_scale * abs_eps(normal_force / force_scale) * sgn_eps(q_dot / velocity_scale)

    with the project's smoothing (:class:`~pendulum_rig.model.ModelOptions`:
    ``sgn_eps`` = ``tanh(v / eps)`` or ``v / sqrt(v^2 + eps^2)``, ``abs_eps(x) =
    sqrt(x^2 + eps^2)``), so that ``eps`` acts on a nondimensional velocity and
    normal force as in the built-in rig.

    Parameters
    ----------
    coordinate : str
        The coordinate's name.
    coefficient : callable or float, keyword-only
        ``f(s)``: the friction coefficient (1).
    normal_force : callable or float, keyword-only
        ``f(s)``: the normal force (N); the only expression that may use the
        coordinates' accelerations ``s.<name>_ddot`` (see :meth:`UserModel.ode`).
    velocity_scale : callable or float, keyword-only
        ``f(s)`` or a constant: the velocity (unit of the coordinate per s) that
        makes ``q_dot`` nondimensional (the rig: ``L omega_s``). Positive.
    force_scale : callable or float, keyword-only
        ``f(s)`` or a constant: the force (N) that makes the normal force
        nondimensional (the rig: ``m g``). Positive.
    """

    coordinate: str
    _: KW_ONLY
    coefficient: Expression | float
    normal_force: Expression | float
    velocity_scale: Expression | float
    force_scale: Expression | float


@dataclass(frozen=True, eq=False)
class UserModel:
    """A small mechanical system by its Lagrangian: the equations of motion derived, built once.

    The accelerations solve Lagrange's equations with ``L = T - V``
    (``q`` the coordinates, ``u`` the known inputs)::

        M q_ddot = Q - (d2L/dq_dot dq) q_dot - (d2L/dq_dot du) u_dot - (d2L/dq_dot du_dot) u_ddot + dL/dq
        M = d2L / dq_dot^2 (symmetric, solved with casadi.solve)
        Q = -dD/dq_dot + forces + Coulomb

    (with a potential free of velocities ``M = d2T/dq_dot^2``). A Coulomb
    normal force may depend on the accelerations: they are evaluated without
    the Coulomb terms, then with the Coulomb terms at those accelerations, then
    once more at the result (a fixed point, two passes). That is exact when the
    accelerations the normal force needs are not changed by the friction it
    sets (the built-in rig: a diagonal mass matrix, ``theta_ddot`` free of the
    slider's friction); otherwise the error is that of two fixed-point passes,
    ``b^2`` times the friction's first change of the accelerations, with ``b``
    the change of the friction's acceleration per unit change of the accelerations
    the normal force reads (small: a friction coefficient times a mass ratio).
    The process noise of :func:`user_state_space` is added to the
    accelerations after this (the normal force does not see it, as in the
    built-in rig).

    Parameters
    ----------
    name : str, keyword-only
        The model's name.
    coordinates : tuple of Coordinate, keyword-only
        At least one ``rigid``. The state is the rigid coordinates, then the
        others (declared order in each), each as ``(q, q_dot)``.
    parameters : tuple of Parameter, keyword-only
    kinetic, potential : callable, keyword-only
        ``f(s) -> scalar``: the kinetic energy ``T`` (J; may depend on the
        inputs and their first derivatives) and the potential energy ``V`` (J).
    markers : mapping of str to callable, keyword-only
        ``name -> f(s)``: a marker's lab-frame position, a 3x1 expression of the
        coordinates and parameters (mm); the outputs ``f"{name}_x_mm"``, ``_y_mm``, ``_z_mm``.
    inputs : tuple of Input, default (), keyword-only
    dissipation : callable, optional, keyword-only
        ``f(s) -> scalar``: the Rayleigh dissipation function ``D`` (W / 2).
    forces : callable, optional, keyword-only
        ``f(s) -> {coordinate: expression}``: other generalised forces (N or N m).
    coulomb : tuple of Coulomb, default (), keyword-only
    smoothing : {"tanh", "sqrt"}, default "tanh", keyword-only
        The form of the smoothed sign (:class:`~pendulum_rig.model.ModelOptions`).
    source : str, optional, keyword-only
        The file the model came from (set by :func:`load_model`; named in errors).
    """

    _: KW_ONLY
    name: str
    coordinates: tuple[Coordinate, ...]
    parameters: tuple[Parameter, ...]
    kinetic: Expression
    potential: Expression
    markers: Mapping[str, Expression]
    inputs: tuple[Input, ...] = ()
    dissipation: Expression | None = None
    forces: Callable[[Any], Mapping[str, Any]] | None = None
    coulomb: tuple[Coulomb, ...] = ()
    smoothing: Literal["tanh", "sqrt"] = "tanh"
    source: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        for name in ("coordinates", "parameters", "inputs", "coulomb"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not isinstance(self.markers, Mapping):
            raise DataError(self.source, "markers", "a mapping of names to expressions", type(self.markers).__name__)
        object.__setattr__(self, "markers", types.MappingProxyType(dict(self.markers)))
        _validate(self)

    # --- names and vectors ------------------------------------------------------------
    @property
    def state_coordinates(self) -> tuple[Coordinate, ...]:
        """The coordinates in state order: the rigid ones first."""
        return (tuple(c for c in self.coordinates if c.rigid)
                + tuple(c for c in self.coordinates if not c.rigid))

    @property
    def n_dof(self) -> int:
        """Number of coordinates (the size of the process noise ``w``)."""
        return len(self.coordinates)

    @property
    def state_names(self) -> tuple[str, ...]:
        """``x``'s names: ``(q, q_dot)`` per coordinate, rigid coordinates first."""
        return tuple(n for c in self.state_coordinates for n in c.state_names)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """``p``'s names (declared order)."""
        return tuple(p.name for p in self.parameters)

    @property
    def input_names(self) -> tuple[str, ...]:
        """``u``'s names: ``(u, u_dot, u_ddot)`` per input."""
        return tuple(n for i in self.inputs for n in (i.name, f"{i.name}_dot", f"{i.name}_ddot"))

    @property
    def output_names(self) -> tuple[str, ...]:
        """``y``'s names: ``f"{marker}_x_mm"``, ``_y_mm``, ``_z_mm`` per marker."""
        return tuple(f"{m}_{a}_mm" for m in self.markers for a in "xyz")

    @property
    def guess(self) -> np.ndarray:
        """The parameters' guesses, shape (np,)."""
        return np.array([p.guess for p in self.parameters], dtype=float)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The parameters' ``(low, high)`` bounds, two arrays of shape (np,)."""
        return (np.array([p.bounds[0] for p in self.parameters], dtype=float),
                np.array([p.bounds[1] for p in self.parameters], dtype=float))

    @property
    def fitted(self) -> np.ndarray:
        """Which parameters an identification fits, bool array of shape (np,)."""
        return np.array([p.fitted for p in self.parameters], dtype=bool)

    @property
    def x_initial(self) -> np.ndarray:
        """The coordinates' ``initial`` values at rest, shape (nx,) in state order."""
        return np.array([v for c in self.state_coordinates for v in (c.initial, 0.0)], dtype=float)

    @property
    def x_scale(self) -> np.ndarray:
        """The states' typical sizes (``scale``, ``10 * scale`` per coordinate), shape (nx,)."""
        return np.array([v for c in self.state_coordinates for v in (c.scale, 10.0 * c.scale)], dtype=float)

    # --- the derived functions (built once, on first use) -----------------------------
    @functools.cached_property
    def _derived(self) -> Derived:
        return derive(self)

    @functools.cached_property
    def _pieces(self) -> Pieces:
        # the unsmoothed pieces of the event-driven simulator (pendulum_rig.usersim); derived after the
        # equations, so that every error of the model is the one ode() raises
        _ = self._derived
        return derive_pieces(self)

    def ode(self) -> ca.Function:
        """The equations of motion: ``ode(x, u, p, eps) -> x_dot``.

        Returns
        -------
        casadi.Function
            Shapes (nx,), (3 n_inputs,) in :attr:`input_names` order (empty
            without inputs), (np,), scalar -> (nx,); SI time, the states' units.
        """
        return self._derived.ode

    def disturbed_ode(self) -> ca.Function:
        """``ode(x, w, u, p, eps) -> x_dot`` with ``w`` (n_dof,) added to the accelerations (coordinate order
        of the state).

        Returns
        -------
        casadi.Function
        """
        return self._derived.ode_w

    def marker_function(self) -> ca.Function:
        """The markers: ``h(x, p) -> y``, shape (3 n_markers,) mm in :attr:`output_names` order.

        Returns
        -------
        casadi.Function
        """
        return self._derived.markers

    def energy(self) -> ca.Function:
        """``E(x, u, p) -> (T, V)``: the kinetic and potential energies (J).

        Returns
        -------
        casadi.Function
        """
        return self._derived.energy


def _validate(model: UserModel) -> None:
    """What construction can check (the expressions are checked when first derived)."""
    src = model.source
    for group in ("coordinates", "parameters", "inputs", "coulomb"):
        kind = {"coordinates": Coordinate, "parameters": Parameter, "inputs": Input, "coulomb": Coulomb}[group]
        for item in getattr(model, group):
            if not isinstance(item, kind):
                raise DataError(src, group, f"{kind.__name__} entries", type(item).__name__)
    if not model.coordinates:
        raise DataError(src, "coordinates", "at least one Coordinate", "none")
    if not any(c.rigid for c in model.coordinates):
        raise DataError(src, "coordinates", "at least one rigid=True coordinate (the rigid body's motion)",
                        f"none of {name_list(c.name for c in model.coordinates)}")
    symbols: list[str] = []
    for c in model.coordinates:
        symbols += [c.name, f"{c.name}_dot", f"{c.name}_ddot"]
    symbols += [p.name for p in model.parameters]
    for i in model.inputs:
        symbols += [i.name, f"{i.name}_dot", f"{i.name}_ddot"]
    twice = sorted({n for n in symbols if symbols.count(n) > 1})
    if twice:
        raise DataError(src, f"name {twice[0]!r}", "each name (and its _dot, _ddot) used once", "used twice")
    names = {c.name for c in model.coordinates}
    for k, cf in enumerate(model.coulomb):
        if cf.coordinate not in names:
            raise DataError(src, f"coulomb[{k}]", f"a coordinate ({name_list(sorted(names))})", repr(cf.coordinate))
    if not model.markers:
        raise DataError(src, "markers", "at least one marker", "none")
    for m in model.markers:
        _check_name("marker", m)
    for what in ("kinetic", "potential"):
        if not callable(getattr(model, what)):
            raise DataError(src, what, "a function of the symbols s", type(getattr(model, what)).__name__)
    if not (isinstance(model.name, str) and model.name):
        raise DataError(src, "name", "the model's name", repr(model.name))
    if model.smoothing not in ("tanh", "sqrt"):
        raise DataError(src, "smoothing", "'tanh' or 'sqrt'", repr(model.smoothing))


def load_model(path: str | Path, *, name: str = "MODEL") -> UserModel:
    """Import a model file and return its :class:`UserModel`, derived and checked.

    Parameters
    ----------
    path : str or Path
        The Python file.
    name : str, default "MODEL", keyword-only
        The module-level name of the model in it.

    Returns
    -------
    UserModel
        With ``source`` the file (named in its errors); its equations already derived.

    Raises
    ------
    DataError
        The file missing, raising while imported (the exception's type and the
        first line of its message), without an object `name`, or that object
        not a UserModel; any error of the model itself, naming the file.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(p, "file", "a model file (Python)", "no such file")
    module_name = f"_pendulum_rig_user_model_{next(_LOADED)}"
    spec = importlib.util.spec_from_file_location(module_name, p)
    if spec is None or spec.loader is None:
        raise DataError(p, "file", "a Python file (.py)", "not importable")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module           # dataclasses and pickling look the module up by its name
    try:
        spec.loader.exec_module(module)
    except DataError as e:                       # the model's own check (a Parameter's bounds): name the file
        raise (e if e.file is not None else DataError(p, e.field, e.expected, e.found)) from None
    except Exception as e:                       # any exception of the user's code: one line naming it
        first = (str(e).strip().splitlines() or [""])[0]
        raise DataError(p, "import", "a file that imports", f"{type(e).__name__}: {first}") from None
    finally:
        sys.modules.pop(module_name, None)
    if not hasattr(module, name):
        raise DataError(p, name, "a UserModel named so in the file", "no such name")
    model = getattr(module, name)
    if not isinstance(model, UserModel):
        raise DataError(p, name, "a UserModel", type(model).__name__)
    model = dataclasses.replace(model, source=str(p))
    model.ode()                                  # derive and check now: every error names the file
    return model


def user_state_space(model: UserModel, *, q: ArrayLike, sigma_mm: ArrayLike,
                     parameters: Mapping[str, float] | None = None, substeps: int = 4,
                     eps: float = 1e-3) -> StateSpaceModel:
    """A :class:`UserModel` as the estimators' :class:`~pendulum_rig.statespace.StateSpaceModel`.

    ``F(x, w, dt, p)`` is one sample of classical RK4 with `substeps` equal
    sub-steps; ``w`` (one acceleration disturbance per coordinate, in state
    order, held over the interval) is added to the accelerations; ``h(x, p)``
    the markers.

    Parameters
    ----------
    model : UserModel
        Without inputs (the estimators do not take known inputs yet).
    q : array_like, shape (n_dof,), keyword-only
        Process-noise spectral density per coordinate (the coordinate's unit s^-1.5).
    sigma_mm : float or array_like (ny,), keyword-only
        Marker noise std, mm.
    parameters : mapping of str to float, optional, keyword-only
        Values of some parameters; the others at their guesses.
    substeps : int, default 4, keyword-only
        RK4 sub-steps per sample.
    eps : float, default 1e-3, keyword-only
        The friction smoothing width (the last entry of ``p``).

    Returns
    -------
    StateSpaceModel
        ``x`` in :attr:`UserModel.state_names` order, ``p = parameters + [eps]``
        (``p_names`` the parameters' names and ``"eps"``), ``info`` with
        ``kind = "user"``, ``compile = False``, ``substeps``, ``x_scale`` and ``model`` (the name).
    """
    if not isinstance(model, UserModel):
        raise DataError(None, "model", "a UserModel", type(model).__name__)
    if model.inputs:
        raise DataError(model.source, "inputs", "a model without known inputs (the estimators do not take "
                        "known inputs yet)", name_list(i.name for i in model.inputs))
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise DataError(model.source, "substeps", "a positive integer", repr(substeps))
    if not (isinstance(eps, (int, float)) and eps > 0 and math.isfinite(eps)):
        raise DataError(model.source, "eps", "a positive finite smoothing width", repr(eps))
    p = _parameter_vector(model, parameters)
    step, output = _user_functions(model, substeps)
    sigma = np.asarray(sigma_mm, dtype=float)
    if sigma.ndim == 0:                          # one std for every marker coordinate
        sigma = np.full(len(model.output_names), float(sigma))
    return StateSpaceModel(step=step, output=output, p=np.r_[p, float(eps)], q=np.asarray(q, dtype=float),
                           sigma=sigma, state_names=model.state_names,
                           output_names=model.output_names, p_names=model.parameter_names + ("eps",),
                           info={"compile": False, "substeps": int(substeps), "kind": "user",
                                 "x_scale": model.x_scale, "model": model.name})


def _parameter_vector(model: UserModel, values: Mapping[str, float] | None) -> np.ndarray:
    p = model.guess
    if values is None:
        return p
    if not isinstance(values, Mapping):
        raise DataError(model.source, "parameters", "a mapping of parameter names to values", type(values).__name__)
    names = model.parameter_names
    unknown = [n for n in values if n not in names]
    if unknown:
        raise DataError(model.source, "parameters", f"the model's parameters ({name_list(names)})",
                        name_list(unknown, quote=True))
    for n, v in values.items():
        p[names.index(n)] = _check_finite(f"parameters[{n!r}]", v)
    return p


def _user_functions(model: UserModel, substeps: int) -> tuple[ca.Function, ca.Function]:
    """The step ``F(x, w, dt, p)`` (RK4, `substeps` chained steps of one RK4 Function) and the output."""
    ode = model.disturbed_ode()
    nx, nw, npar = len(model.state_names), model.n_dof, len(model.parameters)
    x, w, h = ca.SX.sym("x", nx), ca.SX.sym("w", nw), ca.SX.sym("h")
    p, eps, u = ca.SX.sym("p", npar), ca.SX.sym("eps"), ca.SX.sym("u", 0)
    k1 = ode(x, w, u, p, eps)
    k2 = ode(x + h / 2 * k1, w, u, p, eps)
    k3 = ode(x + h / 2 * k2, w, u, p, eps)
    k4 = ode(x + h * k3, w, u, p, eps)
    rk4 = ca.Function("user_rk4", [x, w, p, eps, h], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    dt, pe = ca.SX.sym("dt"), ca.SX.sym("p", npar + 1)
    xk = x
    for _ in range(substeps):
        xk = rk4(xk, w, pe[:npar], pe[npar], dt / substeps)
    tag = re.sub(r"\W", "_", model.name)       # a casadi Function's name is an identifier
    step = ca.Function(f"user_step_{tag}", [x, w, dt, pe], [xk], ["x", "w", "dt", "p"], ["x_next"])
    output = ca.Function(f"user_output_{tag}", [x, pe], [model.marker_function()(x, pe[:npar])],
                         ["x", "p"], ["y"])
    return step, output
