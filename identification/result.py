"""The calibration result: one type for the classical and the shooting method.

A :class:`Calibration` is what ``pendulum-mhe identify`` writes as
``calibration.json`` and what estimation reads back. Both methods fill the
same fields, so the two can be compared side by side
(:func:`compare_calibrations`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, cast
from pathlib import Path

import numpy as np
import pandas as pd

from pendulum_rig.params import DERIVED_NAMES
from pendulum_rig import PARAMETER_NAMES, DataError, Geometry, ModelOptions, NondimensionalParameters, RodGeometry
from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.params import check_parameter_value
from pendulum_rig.paths import input_file_problem
from pendulum_rig.status import Outcome, Status

from .geometric import EncoderAlignment
from .noise_level import ProcessNoise
from . import _calibration_schema as _schema

__all__ = ["FitInfo", "Calibration", "ProcessNoise", "EncoderAlignment", "read_calibration", "compare_calibrations",
           "DERIVED_NAMES"]



@dataclass(frozen=True)
class FitInfo:
    """How the calibration was obtained.

    Attributes
    ----------
    status : Status
        How the fit ended (:class:`pendulum_rig.status.Status`). ``str(status)``
        is the solver's own name, what ``calibration.json`` carries (for the
        shooting fit IPOPT's ``return_status`` names: ``Solve_Succeeded`` when
        the condensed Gauss-Newton iteration or IPOPT converged, ...). Read
        back, it is :meth:`Status.from_solver <pendulum_rig.status.Status.from_solver>`
        of that name, a converged one for a name of its own such as
        ``backbone fits done`` (the file says the fit succeeded); the solver
        is not stored.
    success : bool
    iterations : int
    wall_s : float
    trials : tuple of str
        Trial files used.
    cost : float
        Final cost (0.5 sum of squared normalised residuals), nan when not applicable.
    details : dict
        Method-specific figures (per-stage iterations, eps schedule, ...).
    """

    status: Status
    success: bool
    iterations: int
    wall_s: float
    trials: tuple[str, ...] = ()
    cost: float = float("nan")
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.status, Status):
            raise TypeError(f"FitInfo.status: expected a Status, found {self.status!r}")


def _clean(v: Any) -> Any:
    """JSON-safe floats: nan/inf become None; a Status is its solver's name."""
    if isinstance(v, Status):
        return str(v)
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    return v


# (field, allowed types, what was expected): checked when a Calibration is made
_TYPED_FIELDS = (
    ("parameters", NondimensionalParameters, "a pendulum_rig.NondimensionalParameters"),
    ("geometry", Geometry, "a pendulum_rig.Geometry"),
    ("fit", FitInfo, "an identification.FitInfo"),
    ("encoder", (EncoderAlignment, type(None)), "an identification.EncoderAlignment or None (no reference channel)"),
    ("model", (ModelOptions, type(None)), "a pendulum_rig.ModelOptions or None (no smoothed model)"),
    ("process_noise", (ProcessNoise, type(None)), "an identification.ProcessNoise or None (not chosen yet)"),
)


@dataclass(frozen=True)
class Calibration:
    """Identified parameters of a rig, with their uncertainty.

    Attributes
    ----------
    rig : str
        Rig name.
    method : {"shooting", "classical"}
    parameters : NondimensionalParameters
        ``omega_s`` in rad/s, ``L`` in m, the rest nondimensional (MODEL.md).
    std : dict of str to float or None
        Standard deviations; None for a parameter held fixed, on a bound, or not determined.
    derived, derived_std : dict
        ``zeta_theta, zeta_q, omega_q_over_omega_theta, Omega_r`` (rad/s) and their std.
    geometry : Geometry
    rods : dict of str to RodGeometry
        Horizontal rod of each slider trial.
    marker_sigma_mm : float
        Marker noise per coordinate, mm.
    fit : FitInfo
    g : float
        Gravity used, m/s^2.
    correlation : dict
        ``{"names": [...], "matrix": [[...]]}`` of the free parameters.
    status_of : dict of str to str
        Per parameter: "free", "fixed", "prior", "at lower bound", "at upper bound", "derived".
    warnings : tuple of str
    encoder : EncoderAlignment or None
        The reference channel's alignment (sign ``s``, ``offset_rad`` ``c``,
        ``rms_rad``, ``channel``, ``unit``): ``reference = s * theta_lab + c``.
        The geometry is already in the reference's sign, so estimates add
        ``c`` (:attr:`theta_offset_rad`). None without a reference channel.
    model : ModelOptions or None
        The smoothed model of the fit, which the estimators run: friction
        form, smoothing and the final ``eps``. None when the method fits no
        smoothed model (classical, written ``"model": {}``): the estimators
        then use ``ModelOptions()``.
    substeps : int or None
        RK4 sub-steps per sample of the fit's model (``model.substeps`` in
        ``calibration.json``); None when not recorded. The estimators choose
        their own (:func:`mhe.rig_model`).
    markers : dict
        ``{"pendulum": name, "slider": name}`` as in the rig manifest.
    process_noise : ProcessNoise or None
        The process-noise spectral density for estimation (``q`` in rad
        s^-1.5 and m s^-1.5, and its rule), filled by
        :func:`identification.process_noise`, run by :func:`identify` after
        the fit; None with ``process_noise=False``.
    covariance : dict
        ``{"names": [...], "matrix": [[...]]}``: the joint covariance of the
        nine parameters and the swing-plane geometry (:data:`PARAMETER_NAMES`
        then :data:`pendulum_rig.GEOMETRY_NAMES`), the noise's and, on the
        diagonal, the bias share counted in ``std``; what the estimators'
        ``theta_std`` carries of the calibration's uncertainty. Empty when
        not computed.
    trial_states : dict of str to ndarray (N, n_states)
        Fitted states per calibration trial (shooting only; not written to JSON).
    interval_95 : dict of str to (float, float) or None
        Every parameter's 95 % interval ``(low, high)`` in its units: the
        profile likelihood where the quadratic (Wald) approximation is poor and
        for a parameter at or near a bound (one-sided, ``(0, high)``, for a
        damping parameter fitted at zero), else ``value +- 1.96 std``
        (:mod:`identification._shooting_profile`); ``(value, value)`` for a
        fixed one; None where neither exists (no covariance). How each was
        found: ``fit.details["interval_method"]``.

    Raises
    ------
    DataError
        A typed field given a value of another type (``parameters``,
        ``geometry``, ``fit``, ``encoder``, ``model``, ``substeps``,
        ``process_noise``), naming the field.
    """

    rig: str
    method: str
    parameters: NondimensionalParameters
    std: dict[str, float | None]
    derived: dict[str, float]
    derived_std: dict[str, float | None]
    geometry: Geometry
    marker_sigma_mm: float
    fit: FitInfo
    g: float = 9.81
    rods: dict[str, RodGeometry] = field(default_factory=dict)
    correlation: dict[str, Any] = field(default_factory=dict)
    status_of: dict[str, str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    encoder: EncoderAlignment | None = None
    model: ModelOptions | None = None
    markers: dict[str, str | None] = field(default_factory=dict)
    process_noise: ProcessNoise | None = None
    covariance: dict[str, Any] = field(default_factory=dict)
    trial_states: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    substeps: int | None = None
    interval_95: dict[str, tuple[float, float] | None] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, types, words in _TYPED_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, types):
                raise DataError(None, name, words, f"{value!r} ({type(value).__name__})")
        # type(...) is int: True == 1
        if self.substeps is not None and (type(self.substeps) is not int or self.substeps < 1):
            raise DataError(None, "substeps", "None or a positive integer of RK4 sub-steps", repr(self.substeps))

    @property
    def theta_offset_rad(self) -> float:
        """Added to the model's theta in every output: the reference's zero offset (0 without one)."""
        return float(self.encoder.offset_rad) if self.encoder is not None else 0.0

    def theta_convention(self) -> dict[str, Any]:
        """How theta is defined in this calibration's outputs (written to ``calibration.json``)."""
        return theta_convention(self.geometry, self.encoder)

    def to_dict(self) -> dict[str, Any]:
        g = self.geometry
        return cast(dict[str, Any], _clean({
            "schema": _schema.SCHEMA,
            "rig": self.rig,
            "method": self.method,
            "parameters": self.parameters.to_dict(),
            "std": {k: self.std.get(k) for k in PARAMETER_NAMES},
            **({"interval_95": {k: (None if v is None else list(v)) for k, v in self.interval_95.items()}}
               if self.interval_95 else {}),
            "derived": {k: self.derived[k] for k in DERIVED_NAMES},
            "derived_std": {k: self.derived_std.get(k) for k in DERIVED_NAMES},
            "geometry": {"pivot_mm": list(g.pivot_mm), "plane_u": g.plane_u.tolist(),
                         "plane_normal": g.plane_normal.tolist(), "yaw_rad": g.yaw_rad,
                         "pendulum_along_mm": g.pendulum_along_mm,
                         "pendulum_out_of_plane_mm": g.pendulum_out_of_plane_mm,
                         "slider_lateral_mm": g.slider_lateral_mm,
                         "slider_out_of_plane_mm": g.slider_out_of_plane_mm},
            "rods": {k: r.to_dict() for k, r in self.rods.items()},
            "noise": {"marker_sigma_mm": self.marker_sigma_mm,
                      **({"process_q": list(self.process_noise.q), "process_q_rule": self.process_noise.rule}
                         if self.process_noise is not None else {})},
            "markers": self.markers,
            "g": self.g,
            "fit": {"status": str(self.fit.status), "success": self.fit.success, "iterations": self.fit.iterations,
                    "wall_s": self.fit.wall_s, "trials": list(self.fit.trials), "cost": self.fit.cost,
                    **({"details": self.fit.details} if self.fit.details else {})},
            "parameter_status": self.status_of,
            "correlation": self.correlation,
            "warnings": list(self.warnings),
            "encoder": None if self.encoder is None else self.encoder.to_dict(),
            "theta_convention": self.theta_convention(),
            "covariance": self.covariance,
            "model": self._model_table(),
        }))

    def _model_table(self) -> dict[str, Any]:
        """``calibration.json``'s ``model``: the model's options (none: ``{}``) and the fit's RK4 sub-steps."""
        m = self.model
        table = {} if m is None else {"normal_force": m.normal_force, "smoothing": m.smoothing, "eps": m.eps}
        return table if self.substeps is None else {**table, "substeps": self.substeps}

    def write_json(self, path: str | Path) -> Path:
        """Write ``calibration.json`` atomically (temp file, then rename)."""
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    def to_frame(self) -> pd.DataFrame:
        """One row per parameter and derived quantity: value, std, status, and the 95 % interval's ends."""
        none = (None, None)
        rows = [{"name": k, "value": getattr(self.parameters, k), "std": self.std.get(k),
                 "status": self.status_of.get(k, ""), "low_95": (self.interval_95.get(k) or none)[0],
                 "high_95": (self.interval_95.get(k) or none)[1]} for k in PARAMETER_NAMES]
        rows += [{"name": k, "value": self.derived[k], "std": self.derived_std.get(k), "status": "derived"}
                 for k in DERIVED_NAMES]
        return pd.DataFrame(rows).set_index("name")


def theta_convention(geometry: Geometry, encoder: EncoderAlignment | None) -> dict[str, Any]:
    """Theta's zero and sign in words and as a lab vector.

    The model's theta is 0 at the downward vertical and positive for a
    right-hand rotation about ``axis_lab = u x Z`` (``u`` the swing plane's
    horizontal axis, ``geometry.plane_u``): the pendulum swings toward ``+u``
    as theta grows. Without a reference, ``u`` follows the lab convention
    (positive lab-X component); with one, the geometry is in the reference's
    sign and outputs add the reference's zero offset.
    """
    u = geometry.plane_u
    axis = np.cross(u, [0.0, 0.0, 1.0])
    out = {"zero": "downward vertical", "positive": "right-hand rotation about axis_lab (toward plane_u)",
           "axis_lab": [float(a) for a in axis], "plane_u": [float(a) for a in u], "offset_rad": 0.0,
           "convention": "lab: plane_u has a positive lab-X component (+Y when the plane is the Y-Z plane)"}
    if encoder is not None:
        off = float(encoder.offset_rad)
        out.update(offset_rad=off, zero=f"the reference's zero (the downward vertical reads {off:.6g} rad)",
                   convention=f"the reference channel {encoder.channel!r}: theta = theta_model + offset_rad, "
                              f"sign {int(encoder.sign):+d} against the lab convention")
    return out


def _fit_status(name: object) -> Status:
    """The fit status of a calibration.json, whose ``fit.success`` is true (checked before)."""
    status = Status.from_solver(str(name))
    if not status.success:  # a name of its own ("backbone fits done"): the file says the fit succeeded
        status = Status(Outcome.SUCCESS, detail=status.detail)
    return status


def read_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read a ``calibration.json``, validated.

    The file is bounded (:data:`identification._calibration_schema.MAX_BYTES`,
    ``MAX_DEPTH``), carries this schema's version (``"schema":
    "pendulum-mhe/calibration/1"``; a file without it, written before it, is
    version 1) and only known keys, at every level: an unknown key is refused,
    naming the closest known one (``Encoder`` for ``encoder`` would otherwise
    drop the encoder's offset). Every field is checked: its JSON type (a number
    is a JSON number, not the string ``"0.0737"``), finite, and in its range (the
    parameters in :data:`pendulum_rig.params.PARAMETER_RANGES`, both damping
    ratios below 1, the marker noise and the geometry of plausible size, the
    process noise inside the search box of :data:`identification.noise.Q_BOUNDS`),
    the covariance a symmetric positive semi-definite matrix of the parameters
    and the geometry that agrees with ``std``, and the fields written for the
    reader (``plane_u``, ``theta_convention``) with what they follow from.

    Parameters
    ----------
    path : str or path-like
        The ``calibration.json``.

    Returns
    -------
    Calibration

    Raises
    ------
    DataError
        One line naming the file and the field: a missing, unknown or malformed
        field, a value out of range, a failed fit, a path that does not exist or
        is a directory, a file too large or nested too deep, another schema version.
    """
    path = Path(path)
    problem = input_file_problem(path)      # a FIFO or a device is named, never opened
    if problem is not None:
        raise DataError(path, "file", "an existing calibration.json" if problem == "no such file" else
                        "a calibration.json file", problem)
    d = _schema.load(path)
    for key in ("rig", "method", "parameters", "geometry", "noise", "fit"):
        if key not in d:
            raise DataError(path, key, "a calibration field", "missing")
    v = _Validator(path)
    fit = v.table(d["fit"], "fit")
    if fit.get("success") is not True:
        raise DataError(path, "fit.status", "a successful calibration", _shown(fit.get("status")))
    params = v.parameters(v.table(d["parameters"], "parameters"))
    geometry = v.geometry(v.table(d["geometry"], "geometry"))
    noise = v.table(d["noise"], "noise")
    encoder = v.encoder(d.get("encoder"))
    std_given = v.stds(d.get("std"), "std", PARAMETER_NAMES)
    std = {k: std_given.get(k) for k in PARAMETER_NAMES}
    derived_std = v.stds(d.get("derived_std"), "derived_std", DERIVED_NAMES)
    v.stds(d.get("derived"), "derived", DERIVED_NAMES, signed=True)  # informational: recomputed below
    _schema.recomputed(path, d, geometry.plane_u, geometry.plane_normal, theta_convention(geometry, encoder))
    g = v.number(d["g"], "g", 0.0, 100.0, "gravity in (0, 100) m/s^2") if "g" in d else params.g_implied
    return Calibration(
        rig=v.string(d["rig"], "rig"), method=v.string(d["method"], "method"), parameters=params, std=std,
        derived=params.derived(), derived_std=derived_std, geometry=geometry,
        marker_sigma_mm=v.number(noise.get("marker_sigma_mm"), "noise.marker_sigma_mm", 0.0, 100.0,
                                 "a marker noise level in (0, 100) mm"),
        fit=v.fit(fit), g=g, rods=v.rods(d.get("rods", {})), correlation=v.correlation(d.get("correlation")),
        status_of=v.strings(d.get("parameter_status"), "parameter_status"), warnings=v.warnings(d.get("warnings", [])),
        encoder=encoder, **v.model(v.table(d.get("model") or {}, "model")),
        markers=v.markers(v.table(d.get("markers") or {}, "markers")),
        process_noise=_process_noise(path, noise),
        covariance=_schema.covariance(path, d.get("covariance"), std),
        interval_95=v.intervals(d.get("interval_95")),
    )


def _shown(x: object) -> str:
    """``repr(x)`` for a message, cut at 80 characters (a field may hold a whole table)."""
    text = repr(x)
    return text if len(text) <= 80 else text[:77] + "..."


def _is_number(x: object) -> bool:
    """A JSON number: int or float, not a string, not a boolean (``true`` is an int in Python)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


class _Validator:
    """Type and range checks of one calibration file's fields, each error naming the file and the field."""

    def __init__(self, path: Path):
        self.path = path

    def table(self, x: Any, field: str) -> dict[str, Any]:
        if not isinstance(x, dict):
            raise DataError(self.path, field, "a JSON object", f"{_shown(x)} ({type(x).__name__})")
        return x

    def string(self, x: Any, field: str) -> str:
        if not isinstance(x, str):
            raise DataError(self.path, field, "a string", f"{_shown(x)} ({type(x).__name__})")
        return x

    def number(self, x: Any, field: str, lo: float, hi: float, words: str) -> float:
        """A JSON number in the open interval (lo, hi)."""
        if not _is_number(x):
            raise DataError(self.path, field, "a number",
                            "missing" if x is None else f"{_shown(x)} ({type(x).__name__})")
        if not math.isfinite(x):
            raise DataError(self.path, field, "a finite number", _shown(x))
        if not lo < x < hi:
            raise DataError(self.path, field, words, f"{x:g}")
        return float(x)

    def optional_number(self, x: Any, field: str) -> float | None:
        """null (not determined) or a finite JSON number."""
        if x is None:
            return None
        return self.number(x, field, -math.inf, math.inf, "a finite number or null")

    def vector(self, x: Any, field: str) -> tuple[float, float, float]:
        if not isinstance(x, list) or len(x) != 3:
            raise DataError(self.path, field, "three coordinates [x, y, z] (mm)", _shown(x))
        # 100 m from the lab origin: beyond any capture volume (a unit slip, m read as mm, lands there)
        return cast(tuple[float, float, float],    # (three: checked above)
                    tuple(self.number(c, f"{field}[{i}]", -1e5, 1e5, "a coordinate within 100 m (in mm)")
                          for i, c in enumerate(x)))

    def parameters(self, table: dict[str, Any]) -> NondimensionalParameters:
        values = {}
        for k in PARAMETER_NAMES:
            if k not in table:
                raise DataError(self.path, f"parameters.{k}", "a parameter value", "missing")
            values[k] = check_parameter_value(k, table[k], file=self.path, field=f"parameters.{k}")
        try:
            params = NondimensionalParameters(**values)
        except DataError as exc:
            raise DataError(self.path, f"parameters.{exc.field}", exc.expected, exc.found) from None
        # the slider's damping ratio: eta alone has no scale (it is 2 zeta_q omega_q / omega_theta)
        if not params.zeta_q < 1.0:
            raise DataError(self.path, "parameters.eta", "a slider damping ratio zeta_q = eta / (2 sqrt(beta gamma "
                            "/ alpha)) below 1", f"eta = {params.eta:g}, zeta_q = {params.zeta_q:g}")
        return params

    def geometry(self, table: dict[str, Any]) -> Geometry:
        for key in ("pivot_mm", "yaw_rad"):
            if key not in table:
                raise DataError(self.path, f"geometry.{key}", "a geometry field", "missing")
        kw: dict[str, Any] = {"pivot_mm": self.vector(table["pivot_mm"], "geometry.pivot_mm"),
              "yaw_rad": self.number(table["yaw_rad"], "geometry.yaw_rad", -100.0, 100.0, "an azimuth in rad")}
        for key in ("pendulum_along_mm", "pendulum_out_of_plane_mm", "slider_lateral_mm", "slider_out_of_plane_mm"):
            if key in table:
                # 10 m: longer than any pendulum (an offset in m written as mm is 1000 times off)
                kw[key] = self.number(table[key], f"geometry.{key}", -1e4, 1e4, "an offset within 10 m (in mm)")
        try:
            return Geometry(**kw)
        except DataError as exc:
            raise DataError(self.path, f"geometry.{exc.field}", exc.expected, exc.found) from None

    def model(self, table: dict[str, Any]) -> dict[str, Any]:
        """``{"model": ModelOptions or None, "substeps": int or None}`` from the ``model`` table.

        None when the table names none of the options (the classical
        method's ``{}``); an option left out takes ``ModelOptions``' default.
        """
        choices = {"normal_force": ("physical", "paper"), "smoothing": ("tanh", "sqrt")}
        for key, allowed in choices.items():
            if key in table and table[key] not in allowed:
                raise DataError(self.path, f"model.{key}", " | ".join(allowed), _shown(table[key]))
        if "eps" in table:
            self.number(table["eps"], "model.eps", 0.0, 1.0, "a friction smoothing width in (0, 1)")
        substeps = table.get("substeps")
        if "substeps" in table:
            if type(substeps) is not int or not 1 <= substeps <= 1000:
                raise DataError(self.path, "model.substeps", "an integer number of RK4 sub-steps in [1, 1000]",
                                _shown(substeps))
        options = {k: table[k] for k in ("normal_force", "smoothing", "eps") if k in table}
        return {"model": ModelOptions(**options) if options else None, "substeps": substeps}

    def encoder(self, x: Any) -> EncoderAlignment | None:
        """The ``encoder`` table (null: no reference channel); ``rms_rad``, ``channel``, ``unit`` may be left out."""
        if x is None:
            return None
        words = "null or {sign: 1 | -1, offset_rad: a finite number, ...}"
        # type(...) is int: JSON true is an int in Python, and true == 1
        if (not isinstance(x, dict) or type(x.get("sign")) is not int or x["sign"] not in (1, -1)
                or not _is_number(x.get("offset_rad")) or not math.isfinite(x["offset_rad"])):
            raise DataError(self.path, "encoder", words, _shown(x))
        rms = self.optional_number(x.get("rms_rad"), "encoder.rms_rad")
        for key in ("channel", "unit"):
            if key in x and not isinstance(x[key], str):
                raise DataError(self.path, f"encoder.{key}", "a string", _shown(x[key]))
        return EncoderAlignment(sign=x["sign"], offset_rad=x["offset_rad"],
                                rms_rad=float("nan") if rms is None else x["rms_rad"],
                                channel=x.get("channel", ""), unit=x.get("unit", "rad"))

    def stds(self, x: Any, field: str, names: tuple[str, ...], signed: bool = False) -> dict[str, float | None]:
        """A table of ``names`` (null or {}: none given) of null or finite numbers, >= 0 unless ``signed``."""
        out: dict[str, float | None] = {}
        for k, value in self.table(x if x is not None else {}, field).items():
            if k not in names:   # (the schema's key check refuses it first)
                raise DataError(self.path, f"{field}.{k}", "one of " + ", ".join(names), "an unknown key")
            out[k] = self.optional_number(value, f"{field}.{k}")
            if not signed and out[k] is not None and cast(float, out[k]) < 0:
                raise DataError(self.path, f"{field}.{k}", "a standard deviation >= 0 or null", f"{value:g}")
        return out

    def intervals(self, x: Any) -> dict[str, tuple[float, float] | None]:
        """``interval_95``: per parameter null or ``[low, high]``, finite, ``low <= high``."""
        out: dict[str, tuple[float, float] | None] = {}
        for k, value in self.table(x if x is not None else {}, "interval_95").items():
            field = f"interval_95.{k}"
            if value is None:
                out[k] = None
                continue
            if not (isinstance(value, list) and len(value) == 2
                    and all(_is_number(e) and math.isfinite(e) for e in value)):
                raise DataError(self.path, field, "[low, high]: two finite numbers, or null", _shown(value))
            lo, hi = float(value[0]), float(value[1])
            # not checked against the value: a hand-edited parameter keeps the interval it was identified with
            # (the estimators do not read it), as a hand-edited std keeps its correlations
            if not lo <= hi:
                raise DataError(self.path, field, "[low, high] with low <= high", f"[{lo:g}, {hi:g}]")
            out[k] = (lo, hi)
        return out

    def strings(self, x: Any, field: str) -> dict[str, str]:
        table = self.table(x if x is not None else {}, field)
        for k, value in table.items():
            self.string(value, f"{field}.{k}")
        return table

    def warnings(self, x: Any) -> tuple[str, ...]:
        if not isinstance(x, list) or not all(isinstance(w, str) for w in x):
            raise DataError(self.path, "warnings", "a list of strings", f"{_shown(x)}")
        return tuple(x)

    def fit(self, fit: dict[str, Any]) -> FitInfo:
        """The ``fit`` table (``success`` is true: checked before)."""
        iterations = fit.get("iterations", 0)
        if type(iterations) is not int or iterations < 0:
            raise DataError(self.path, "fit.iterations", "a non-negative integer", _shown(iterations))
        trials = fit.get("trials", [])
        if not isinstance(trials, list) or not all(isinstance(t, str) for t in trials):
            raise DataError(self.path, "fit.trials", "a list of trial files", f"{_shown(trials)}")
        status = self.string(fit.get("status", ""), "fit.status")
        nan = float("nan")
        wall_s = self.optional_number(fit.get("wall_s"), "fit.wall_s")
        cost = self.optional_number(fit.get("cost"), "fit.cost")
        return FitInfo(status=_fit_status(status), success=True, iterations=iterations,
                       wall_s=nan if wall_s is None else wall_s, trials=tuple(trials),
                       cost=nan if cost is None else cost, details=self.table(fit.get("details", {}), "fit.details"))

    def rods(self, x: Any) -> dict[str, RodGeometry]:
        rods = {}
        for name, rod in self.table(x, "rods").items():
            field = f"rods.{_schema.key_text(name)}"
            rod = self.table(rod, field)
            rods[name] = RodGeometry(origin_mm=self.vector(rod.get("origin_mm"), f"{field}.origin_mm"),
                                     yaw_rad=self.number(rod.get("yaw_rad"), f"{field}.yaw_rad", -100.0, 100.0,
                                                         "an azimuth in rad"))
        return rods

    def correlation(self, x: Any) -> dict[str, Any]:
        """``{}`` or ``{names, matrix}``: the free parameters' correlations (null where not determined)."""
        corr = self.table(x if x is not None else {}, "correlation")
        if not corr:
            return corr
        names, matrix = corr.get("names"), corr.get("matrix")
        if (not isinstance(names, list) or not all(isinstance(n, str) and n in PARAMETER_NAMES for n in names)
                or len(set(names)) != len(names)):
            raise DataError(self.path, "correlation.names", "distinct parameter names", f"{_shown(names)}")
        n = len(names)
        if (not isinstance(matrix, list) or len(matrix) != n
                or not all(isinstance(r, list) and len(r) == n for r in matrix)):
            raise DataError(self.path, "correlation.matrix", f"{n} rows of {n} entries (one per name)",
                            f"{_shown(matrix)}")
        for r in matrix:
            for c in r:
                if c is not None and not (_is_number(c) and -1.0 <= c <= 1.0):
                    raise DataError(self.path, "correlation.matrix", "correlations in [-1, 1] or null",
                                    f"{_shown(c)}")
        return corr

    def markers(self, table: dict[str, Any]) -> dict[str, Any]:
        for key, name in table.items():
            if name is not None and not isinstance(name, str):
                raise DataError(self.path, f"markers.{key}", "a marker name or null", _shown(name))
        return table


def _process_noise(path: Path, noise: dict[str, Any]) -> ProcessNoise | None:
    q = noise.get("process_q")
    if q is None:
        return None
    rule = noise.get("process_q_rule", "")
    if not isinstance(rule, str):
        raise DataError(path, "noise.process_q_rule", "a string", f"{_shown(rule)} ({type(rule).__name__})")
    return ProcessNoise(q=_schema.process_q(path, q), rule=rule)


def compare_calibrations(a: Calibration, b: Calibration) -> pd.DataFrame:
    """Side-by-side table of two calibrations: values, std, and the difference in std units.

    Parameters
    ----------
    a, b : Calibration
        The two calibrations (e.g. classical and shooting).
    """
    fa, fb = a.to_frame(), b.to_frame()
    out = pd.DataFrame({f"{a.method}": fa["value"], f"{a.method}_std": fa["std"],
                        f"{b.method}": fb["value"], f"{b.method}_std": fb["std"]})
    sa = pd.to_numeric(fa["std"], errors="coerce")
    sb = pd.to_numeric(fb["std"], errors="coerce")
    out["difference"] = fb["value"] - fa["value"]
    out["z"] = out["difference"] / np.sqrt(sa.fillna(0) ** 2 + sb.fillna(0) ** 2).replace(0, np.nan)
    return out
