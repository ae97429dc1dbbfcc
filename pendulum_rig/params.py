"""Parameters of the pendulum-slider rig, physical and nondimensional.

Two frozen dataclasses hold the two descriptions of the same rig
(MODEL.md, "System" and "Nondimensional form"; paper Eqs. 3-7):

* :class:`PhysicalParameters`: the fourteen SI quantities of paper Eq. (3)-(4),
  ``M, Rc, Jc, m, Ic, k1, k2, l1, b, c_theta, d, c_r, mu, g``.
* :class:`NondimensionalParameters`: the seven governing groups of paper
  Eq. (7), ``alpha, beta, gamma, delta1, delta2, eta, mu``, plus the two
  scales ``omega_s`` (rad/s) and ``L`` (m).

Physical to nondimensional is a plain map. The way back needs what the
nondimensional set does not hold: a mass scale ``m`` and how the lumped
quantities split (``Rc`` splits ``M Rc`` into ``M`` and ``Rc``, ``Ic`` splits
the rigid inertia, ``k2_fraction`` splits ``k`` into ``k1, k2``, ``b`` sets
``l1``). None of those split choices changes the motion. Gravity is not free
either: ``omega_s^2 = g alpha / (beta L)`` follows from the definitions, so the
nondimensional set implies ``g`` (:attr:`NondimensionalParameters.g_implied`).

Where the printed paper differs (MODEL.md is right):

* ``delta2 = d / It`` (the paper prints ``d / m L^2``), which makes ``delta2``
  equal to the locked pendulum's ``hat_delta2``; the paper's conversion
  ``delta2 = hat_delta2 It / m L^2 = 0.0014`` is a normalisation slip.
* The locked pendulum's natural frequency is ``omega_n = omega_s`` (the paper
  prints ``omega_n^2 = (m + M) g Rc / It`` under Eq. 11).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataError
from .paths import input_file_problem

__all__ = [
    "PhysicalParameters",
    "NondimensionalParameters",
    "PARAMETER_NAMES",
    "paper_preset",
    "paper_nondimensional",
    "load_parameters",
    "PRESETS",
    "DERIVED_NAMES",
    "PARAMETER_RANGES",
    "check_parameter_value",
]

#: Names of the identified parameter vector, in order (MODEL.md units:
#: ``omega_s`` in rad/s, ``L`` in m, the rest nondimensional).
PARAMETER_NAMES = ("alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L")
#: The derived groups a calibration reports beside the parameters (:meth:`NondimensionalParameters.derived`).
DERIVED_NAMES = ("zeta_theta", "zeta_q", "omega_q_over_omega_theta", "Omega_r")


#: Plausible ranges of the parameters a file may give (a rig manifest's ``[known]``,
#: ``calibration.json``, a ``--params`` file): ``name -> (low, high, low_included, meaning)``, the
#: high end excluded. They are wide (every rig this package simulates or the paper describes is
#: well inside) and only catch what cannot be a rig: a unit slip (a length in mm given as m), a
#: typo (``1e300``), a damping ratio of 1 or more, a friction coefficient above 1. The dataclasses
#: themselves only require what the equations need (finite, positive where they divide).
PARAMETER_RANGES = {
    # nondimensional groups and scales (MODEL.md)
    "alpha": (0.0, 1.0, False, "m L^2 / It"),
    "beta": (0.0, 1.0, False, "m L / (M Rc + m L)"),
    "gamma": (1.0, 1e6, False, "k L / (m g)"),
    "delta1": (0.0, 2.0, True, "2 zeta_theta, a damping ratio below 1"),
    "delta2": (0.0, 1.0, True, "quadratic drag d / It"),
    "eta": (0.0, 1e4, True, "c_r / (m omega_s)"),
    "mu": (0.0, 1.0, True, "Coulomb coefficient"),
    "omega_s": (0.0, 1e3, False, "rad/s"),
    "L": (0.0, 10.0, False, "m"),
    # physical parameters (SI) and the split scales of a nondimensional parameter file
    "M": (0.0, 1e4, False, "kg"),
    "m": (0.0, 1e4, False, "kg"),
    "Rc": (0.0, 10.0, False, "m"),
    "Jc": (0.0, 1e4, True, "kg m^2"),
    "Ic": (0.0, 1e4, True, "kg m^2"),
    "k1": (0.0, 1e9, True, "N/m"),
    "k2": (0.0, 1e9, True, "N/m"),
    "l1": (0.0, 10.0, True, "m"),
    "b": (0.0, 10.0, True, "m"),
    "c_theta": (0.0, 1e6, True, "N m s/rad"),
    "d": (0.0, 1e6, True, "N m s^2/rad^2"),
    "c_r": (0.0, 1e6, True, "N s/m"),
    "g": (0.0, 100.0, False, "m/s^2"),
}


def check_parameter_value(name: str, value: Any, *, file: str | Path | None = None,
                          field: str | None = None) -> float:
    """A parameter value read from a file: a real number (not a string or a boolean), finite, in its range.

    Parameters
    ----------
    name : str
        A key of :data:`PARAMETER_RANGES`.
    value : object
        As read (JSON or TOML).
    file : str or Path, optional, keyword-only
        The file, for the error.
    field : str, optional, keyword-only
        The field as the file names it (``"parameters.omega_s"``); default `name`.

    Returns
    -------
    float

    Raises
    ------
    DataError
        ``"0.0737"`` (a string), ``true``, ``nan``, ``1e300``: naming the file and the field.
    """
    field = field or name
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise DataError(file, field, "a number", f"{value!r} ({type(value).__name__})")
    v = float(value)
    lo, hi, lo_in, meaning = PARAMETER_RANGES[name]
    if not math.isfinite(v):
        raise DataError(file, field, "a finite number", repr(value))
    if not ((v >= lo if lo_in else v > lo) and v < hi):
        raise DataError(file, field, f"a value in {'[' if lo_in else '('}{lo:g}, {hi:g}) ({meaning})", f"{v:g}")
    return v


def _check_finite(values: dict[str, float], source: str | None) -> None:
    for name, value in values.items():
        if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool):
            raise DataError(source, name, "a real number", f"{value!r} ({type(value).__name__})")
        if not math.isfinite(float(value)):
            raise DataError(source, name, "a finite number", repr(value))


def _check_range(name: str, value: float, lo: float, hi: float, source: str | None,
                 lo_open: bool = True, hi_open: bool = True) -> None:
    ok_lo = value > lo if lo_open else value >= lo
    ok_hi = value < hi if hi_open else value <= hi
    if not (ok_lo and ok_hi):
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        hi_s = "inf" if math.isinf(hi) else f"{hi:g}"
        raise DataError(source, name, f"a value in {left}{lo:g}, {hi_s}{right}", f"{value:g}")


@dataclass(frozen=True)
class PhysicalParameters:
    """The rig in SI units (paper Eqs. 3-4, MODEL.md "System").

    Attributes
    ----------
    M : float
        Pendulum mass, kg.
    Rc : float
        Pivot to the pendulum's centre of mass, m.
    Jc : float
        Pendulum inertia about its centre of mass, kg m^2.
    m : float
        Slider mass, kg.
    Ic : float
        Slider inertia about its own centre, kg m^2.
    k1, k2 : float
        Spring stiffnesses, N/m (``k = k1 + k2``).
    l1 : float
        Free length of spring 1, m.
    b : float
        Slider length, m.
    c_theta : float
        Linear rotational damping, N m s/rad.
    d : float
        Quadratic air-drag coefficient, N m s^2/rad^2.
    c_r : float
        Linear (viscoelastic) slider damping, N s/m.
    mu : float
        Coulomb friction coefficient between slider and rod, 1.
    g : float
        Gravity, m/s^2.
    """

    M: float
    Rc: float
    Jc: float
    m: float
    Ic: float
    k1: float
    k2: float
    l1: float
    b: float
    c_theta: float
    d: float
    c_r: float
    mu: float
    g: float = 9.81

    def __post_init__(self) -> None:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        _check_finite(values, None)
        for name in ("M", "Rc", "m", "g"):
            _check_range(name, values[name], 0.0, math.inf, None)
        for name in ("Jc", "Ic", "k1", "k2", "b", "c_theta", "d", "c_r", "mu"):
            _check_range(name, values[name], 0.0, math.inf, None, lo_open=False)
        if self.k <= 0:
            raise DataError(None, "k1 + k2", "a positive total stiffness", f"{self.k:g} N/m")
        if self.L <= 0:
            raise DataError(None, "L = l1 + (k2 b + m g) / k", "a positive slider equilibrium", f"{self.L:g} m")

    # --- derived quantities (MODEL.md) ---------------------------------------
    @property
    def k(self) -> float:
        """Total stiffness ``k1 + k2``, N/m."""
        return self.k1 + self.k2

    @property
    def I0(self) -> float:
        """Rigid inertia about the pivot ``Jc + M Rc^2 + Ic``, kg m^2."""
        return self.Jc + self.M * self.Rc**2 + self.Ic

    @property
    def L(self) -> float:
        """Slider static equilibrium ``r* = l1 + (k2 b + m g) / k``, m."""
        return self.l1 + (self.k2 * self.b + self.m * self.g) / self.k

    @property
    def It(self) -> float:
        """Total inertia at equilibrium ``I0 + m L^2``, kg m^2."""
        return self.I0 + self.m * self.L**2

    @property
    def omega_s(self) -> float:
        """Scaling (and locked-pendulum natural) frequency, rad/s."""
        return math.sqrt(self.g * (self.M * self.Rc + self.m * self.L) / self.It)

    @property
    def Omega_r(self) -> float:
        """Slider natural frequency ``sqrt(k / m)``, rad/s (paper Eq. 8)."""
        return math.sqrt(self.k / self.m)

    def to_nondimensional(self) -> "NondimensionalParameters":
        """The paper's Eq. (7) groups (with MODEL.md's ``delta2 = d / It``)."""
        It, L, ws = self.It, self.L, self.omega_s
        return NondimensionalParameters(
            alpha=self.m * L**2 / It,
            beta=self.m * L / (self.M * self.Rc + self.m * L),
            gamma=self.k * L / (self.m * self.g),
            delta1=self.c_theta / (It * ws),
            delta2=self.d / It,
            eta=self.c_r / (self.m * ws),
            mu=self.mu,
            omega_s=ws,
            L=L,
        )

    def replace(self, **changes: float) -> "PhysicalParameters":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class NondimensionalParameters:
    """The governing groups of paper Eq. (7) and the two scales.

    Attributes
    ----------
    alpha : float
        ``m L^2 / It``, in (0, 1).
    beta : float
        ``m L / (M Rc + m L)``, in (0, 1).
    gamma : float
        ``k L / (m g)``, greater than 1.
    delta1 : float
        ``c_theta / (It omega_s) = 2 zeta_theta``, >= 0.
    delta2 : float
        ``d / It`` (MODEL.md; equals the locked pendulum's ``hat_delta2``), >= 0.
    eta : float
        ``c_r / (m omega_s) = 2 zeta_q sqrt(beta gamma / alpha)``, >= 0.
    mu : float
        Coulomb coefficient, >= 0.
    omega_s : float
        Time scale ``sqrt(g (M Rc + m L) / It)``, rad/s.
    L : float
        Length scale, the slider's static equilibrium, m.
    """

    alpha: float
    beta: float
    gamma: float
    delta1: float
    delta2: float
    eta: float
    mu: float
    omega_s: float
    L: float

    def __post_init__(self) -> None:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        _check_finite(values, None)
        _check_range("alpha", self.alpha, 0.0, 1.0, None)
        _check_range("beta", self.beta, 0.0, 1.0, None)
        _check_range("gamma", self.gamma, 1.0, math.inf, None)
        for name in ("delta1", "delta2", "eta", "mu"):
            _check_range(name, values[name], 0.0, math.inf, None, lo_open=False)
        _check_range("omega_s", self.omega_s, 0.0, math.inf, None)
        _check_range("L", self.L, 0.0, math.inf, None)

    # --- derived quantities (MODEL.md) ---------------------------------------
    @property
    def omega_q_over_omega_theta(self) -> float:
        """Linearised frequency ratio ``sqrt(beta gamma / alpha)``."""
        return math.sqrt(self.beta * self.gamma / self.alpha)

    @property
    def zeta_theta(self) -> float:
        """Linear rotational damping ratio ``delta1 / 2``."""
        return self.delta1 / 2.0

    @property
    def zeta_q(self) -> float:
        """Linear slider damping ratio ``eta / (2 sqrt(beta gamma / alpha))``."""
        return self.eta / (2.0 * self.omega_q_over_omega_theta)

    @property
    def Omega_r(self) -> float:
        """Slider natural frequency ``omega_q omega_s = sqrt(k / m)``, rad/s."""
        return self.omega_q_over_omega_theta * self.omega_s

    @property
    def g_implied(self) -> float:
        """Gravity implied by the set: ``omega_s^2 beta L / alpha``, m/s^2."""
        return self.omega_s**2 * self.beta * self.L / self.alpha

    def derived(self) -> dict[str, float]:
        """The derived quantities ``calibration.json`` reports (:data:`DERIVED_NAMES`)."""
        return {name: getattr(self, name) for name in DERIVED_NAMES}

    def to_vector(self) -> np.ndarray:
        """The parameters as a float array in :data:`PARAMETER_NAMES` order, shape (9,)."""
        return np.array([getattr(self, n) for n in PARAMETER_NAMES], dtype=float)

    @classmethod
    def from_vector(cls, p: Any) -> "NondimensionalParameters":
        """Inverse of :meth:`to_vector`."""
        p = np.asarray(p, dtype=float).ravel()
        if p.size != len(PARAMETER_NAMES):
            raise DataError(None, "p", f"{len(PARAMETER_NAMES)} values {PARAMETER_NAMES}", f"{p.size} values")
        return cls(**{n: float(v) for n, v in zip(PARAMETER_NAMES, p, strict=True)})

    def to_physical(self, *, m: float, Rc: float, Ic: float = 0.0, k2_fraction: float = 0.5,
                    b: float = 0.0) -> PhysicalParameters:
        """Physical parameters with the same motion.

        Parameters
        ----------
        m : float
            Slider mass, kg: the mass scale the nondimensional set lacks.
        Rc : float
            Pivot to pendulum centre of mass, m: splits ``M Rc`` into ``M`` and ``Rc``.
        Ic : float, default 0
            Slider inertia, kg m^2: splits the rigid inertia into ``Jc`` and ``Ic``.
        k2_fraction : float, default 0.5
            ``k2 / k``: splits the stiffness.
        b : float, default 0
            Slider length, m: with ``k2`` it sets ``l1`` so that ``r* = L``.

        Gravity is :attr:`g_implied`. Raises :class:`DataError` when the
        split is impossible (e.g. ``Jc`` would be negative).
        """
        L, ws = self.L, self.omega_s
        It = m * L**2 / self.alpha
        g = self.g_implied
        MRc = m * L / self.beta - m * L
        M = MRc / Rc
        k = self.gamma * m * g / L
        if not 0.0 <= k2_fraction <= 1.0:
            raise DataError(None, "k2_fraction", "a value in [0, 1]", f"{k2_fraction:g}")
        k2 = k2_fraction * k
        k1 = k - k2
        l1 = L - (k2 * b + m * g) / k
        Jc = It - m * L**2 - M * Rc**2 - Ic
        if Jc < 0:
            raise DataError(None, "Rc, Ic", "a split with Jc = It - m L^2 - M Rc^2 - Ic >= 0",
                            f"Jc = {Jc:g} kg m^2 (Rc = {Rc:g} m, Ic = {Ic:g} kg m^2)")
        return PhysicalParameters(
            M=M, Rc=Rc, Jc=Jc, m=m, Ic=Ic, k1=k1, k2=k2, l1=l1, b=b,
            c_theta=self.delta1 * It * ws, d=self.delta2 * It, c_r=self.eta * m * ws,
            mu=self.mu, g=g,
        )

    def replace(self, **changes: float) -> "NondimensionalParameters":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in PARAMETER_NAMES}


# --- the paper's values ------------------------------------------------------------
# Table of MODEL.md. The paper's 0.763 Hz (locked pendulum) fixes omega_s; its
# alpha, beta and gamma (from omega_q / omega_theta = 12.8) fix the mass and
# stiffness groups; g = 9.81 then fixes L = g alpha / (beta omega_s^2) = 0.316 m,
# and It = 0.1554 kg m^2 fixes the slider mass m = alpha It / L^2. The split
# choices (Rc, Ic, k2 / k, b) are ours: the paper gives none and they do not
# change the motion. The paper's 4.63 Hz slider frequency is inconsistent with
# its ratio 12.8 (MODEL.md); this preset follows the ratio (Omega_r = 9.77 Hz).
_PAPER_G = 9.81
_PAPER_IT = 0.1554
_PAPER_SPLIT = {"Rc": 0.25, "Ic": 2.0e-5, "k2_fraction": 0.5, "b": 0.03}


def paper_nondimensional() -> NondimensionalParameters:
    """The paper's identified set (model 1: mu = 0.0477, zeta_q = 0.0008)."""
    alpha, beta = 0.073, 0.0985
    ratio = 12.8
    omega_s = 2.0 * math.pi * 0.763
    return NondimensionalParameters(
        alpha=alpha,
        beta=beta,
        gamma=ratio**2 * alpha / beta,  # 121.76 in the paper
        delta1=2 * 0.002,
        delta2=0.001,
        eta=2 * 0.0008 * ratio,
        mu=0.0477,
        omega_s=omega_s,
        L=_PAPER_G * alpha / (beta * omega_s**2),
    )


def paper_preset() -> PhysicalParameters:
    """Physical parameters reproducing :func:`paper_nondimensional` with g = 9.81."""
    nd = paper_nondimensional()
    m = nd.alpha * _PAPER_IT / nd.L**2
    return nd.to_physical(m=m, **_PAPER_SPLIT)


PRESETS = {"paper": paper_preset}

_PHYSICAL_NAMES = tuple(f.name for f in fields(PhysicalParameters))
_SPLIT_NAMES = ("m", "Rc", "Ic", "k2_fraction", "b")


def load_parameters(path: str | Path) -> PhysicalParameters:
    """Read a parameter file (JSON or TOML) into physical parameters.

    The file holds either every physical name (``M, Rc, Jc, m, Ic, k1, k2, l1,
    b, c_theta, d, c_r, mu`` and optionally ``g``), or every nondimensional
    name (``alpha, beta, gamma, delta1, delta2, eta, mu, omega_s, L``) plus the
    split scales ``m`` and ``Rc`` (optionally ``Ic``, ``k2_fraction``, ``b``).
    A ``truth.json`` written by ``pendulum-mhe simulate`` also works: its
    ``physical`` table is read.
    """
    path = Path(path)
    problem = input_file_problem(path)      # a FIFO or a device is named, never opened
    if problem is not None:
        raise DataError(path, "file", "an existing parameter file", problem)
    try:
        text = path.read_text()
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise DataError(path, "file", "a .json or .toml parameter file", f"suffix {path.suffix!r}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(path, "file", "valid JSON or TOML", str(exc).splitlines()[0]) from None
    if isinstance(data, dict) and isinstance(data.get("physical"), dict):
        data = data["physical"]
    if not isinstance(data, dict) or not data:
        raise DataError(path, "file", "a table of parameter names and values", "an empty or non-table document")
    keys = set(data)
    try:
        if set(_PHYSICAL_NAMES) - {"g"} <= keys:
            unknown = keys - set(_PHYSICAL_NAMES)
            if unknown:
                raise DataError(path, ", ".join(sorted(unknown)), f"only the names {_PHYSICAL_NAMES}", "unknown keys")
            _check_finite(data, str(path))
            for k, v in data.items():
                check_parameter_value(k, v, file=path)
            return PhysicalParameters(**{k: float(v) for k, v in data.items()})
        if set(PARAMETER_NAMES) <= keys:
            unknown = keys - set(PARAMETER_NAMES) - set(_SPLIT_NAMES)
            if unknown:
                raise DataError(path, ", ".join(sorted(unknown)),
                                f"only the names {PARAMETER_NAMES + _SPLIT_NAMES}", "unknown keys")
            missing = {"m", "Rc"} - keys
            if missing:
                raise DataError(path, ", ".join(sorted(missing)),
                                "the mass scale m (kg) and Rc (m) beside a nondimensional set", "missing")
            _check_finite(data, str(path))
            for k, v in data.items():
                if k in PARAMETER_RANGES:  # k2_fraction: to_physical checks it is in [0, 1]
                    check_parameter_value(k, v, file=path)
            nd = NondimensionalParameters(**{k: float(data[k]) for k in PARAMETER_NAMES})
            return nd.to_physical(**{k: float(data[k]) for k in _SPLIT_NAMES if k in data})
    except DataError as exc:
        if exc.file is None:
            raise DataError(path, exc.field, exc.expected, exc.found) from None
        raise
    missing_phys = sorted(set(_PHYSICAL_NAMES) - {"g"} - keys)
    missing_nd = sorted(set(PARAMETER_NAMES) - keys)
    raise DataError(path, "parameters", "a complete physical or nondimensional set",
                    f"missing physical {missing_phys} / nondimensional {missing_nd}")
