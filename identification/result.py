"""The calibration result: one type for the classical and the shooting method.

A :class:`Calibration` is what ``pendulum-mhe identify`` writes as
``calibration.json`` and what estimation reads back. Both methods fill the
same fields, so the two can be compared side by side
(:func:`compare_calibrations`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pendulum_rig import PARAMETER_NAMES, DataError, Geometry, NondimensionalParameters, RodGeometry
from pendulum_rig.atomic import write_text_atomic

__all__ = ["FitInfo", "Calibration", "read_calibration", "compare_calibrations", "DERIVED_NAMES"]

DERIVED_NAMES = ("zeta_theta", "zeta_q", "omega_q_over_omega_theta", "Omega_r")


@dataclass(frozen=True)
class FitInfo:
    """How the calibration was obtained.

    Attributes
    ----------
    status : str
        Readable solver status (for the shooting fit IPOPT's ``return_status``
        names: ``Solve_Succeeded`` when the condensed Gauss-Newton iteration
        or IPOPT converged, ...).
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

    status: str
    success: bool
    iterations: int
    wall_s: float
    trials: tuple = ()
    cost: float = float("nan")
    details: dict = field(default_factory=dict)


def _clean(v):
    """JSON-safe floats: nan/inf become None."""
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
    encoder : dict or None
        The reference channel's alignment (:class:`identification.geometric.EncoderAlignment`):
        ``{"sign": s, "offset_rad": c, "rms_rad": ..., "channel": ..., "unit": ...}``,
        ``reference = s * theta_lab + c``. The geometry is already in the
        reference's sign, so estimates add ``c`` (:attr:`theta_offset_rad`).
    model : dict
        The smoothed model the estimators run: friction form, smoothing,
        ``eps`` and RK4 sub-steps.
    markers : dict
        ``{"pendulum": name, "slider": name}`` as in the rig manifest.
    process_noise : dict
        ``{"q": [q_theta, q_r], "rule": "..."}``: the process-noise spectral
        density for estimation (rad s^-1.5, m s^-1.5), filled by
        :func:`mhe.noise.process_noise` after the fit; empty until then.
    covariance : dict
        ``{"names": [...], "matrix": [[...]]}``: the joint covariance of the
        nine parameters and the swing-plane geometry (:data:`PARAMETER_NAMES`
        then :data:`pendulum_rig.GEOMETRY_NAMES`), the noise's and, on the
        diagonal, the bias share counted in ``std``; what the estimators'
        ``theta_std`` carries of the calibration's uncertainty. Empty when
        not computed.
    trial_states : dict of str to ndarray (N, n_states)
        Fitted states per calibration trial (shooting only; not written to JSON).
    """

    rig: str
    method: str
    parameters: NondimensionalParameters
    std: dict
    derived: dict
    derived_std: dict
    geometry: Geometry
    marker_sigma_mm: float
    fit: FitInfo
    g: float = 9.81
    rods: dict = field(default_factory=dict)
    correlation: dict = field(default_factory=dict)
    status_of: dict = field(default_factory=dict)
    warnings: tuple = ()
    encoder: dict | None = None
    model: dict = field(default_factory=dict)
    markers: dict = field(default_factory=dict)
    process_noise: dict = field(default_factory=dict)
    covariance: dict = field(default_factory=dict)
    trial_states: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def theta_offset_rad(self) -> float:
        """Added to the model's theta in every output: the reference's zero offset (0 without one)."""
        return float(self.encoder["offset_rad"]) if self.encoder else 0.0

    def theta_convention(self) -> dict:
        """How theta is defined in this calibration's outputs (written to ``calibration.json``)."""
        return theta_convention(self.geometry, self.encoder)

    def to_dict(self) -> dict:
        g = self.geometry
        return _clean({
            "rig": self.rig,
            "method": self.method,
            "parameters": self.parameters.to_dict(),
            "std": {k: self.std.get(k) for k in PARAMETER_NAMES},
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
                      **({"process_q": list(self.process_noise["q"]),
                          "process_q_rule": self.process_noise.get("rule", "")} if self.process_noise else {})},
            "markers": self.markers,
            "g": self.g,
            "fit": {"status": self.fit.status, "success": self.fit.success, "iterations": self.fit.iterations,
                    "wall_s": self.fit.wall_s, "trials": list(self.fit.trials), "cost": self.fit.cost,
                    **({"details": self.fit.details} if self.fit.details else {})},
            "parameter_status": self.status_of,
            "correlation": self.correlation,
            "warnings": list(self.warnings),
            "encoder": self.encoder,
            "theta_convention": self.theta_convention(),
            "covariance": self.covariance,
            "model": self.model,
        })

    def write_json(self, path: str | Path) -> Path:
        """Write ``calibration.json`` atomically (temp file, then rename)."""
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    def to_frame(self) -> pd.DataFrame:
        """One row per parameter and derived quantity: value, std, status."""
        rows = [{"name": k, "value": getattr(self.parameters, k), "std": self.std.get(k),
                 "status": self.status_of.get(k, "")} for k in PARAMETER_NAMES]
        rows += [{"name": k, "value": self.derived[k], "std": self.derived_std.get(k), "status": "derived"}
                 for k in DERIVED_NAMES]
        return pd.DataFrame(rows).set_index("name")


def theta_convention(geometry: Geometry, encoder: dict | None) -> dict:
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
    if encoder:
        off = float(encoder["offset_rad"])
        out.update(offset_rad=off, zero=f"the reference's zero (the downward vertical reads {off:.6g} rad)",
                   convention=f"the reference channel {encoder.get('channel', '')!r}: theta = theta_model + offset_rad, "
                              f"sign {int(encoder['sign']):+d} against the lab convention")
    return out


def read_calibration(path: str | Path) -> Calibration:
    """Read a ``calibration.json`` (validated: clear errors for a missing or bad field)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file", "an existing calibration.json", "no such file")
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(path, "file", "valid JSON", str(exc).splitlines()[0]) from None
    for key in ("rig", "method", "parameters", "geometry", "noise", "fit"):
        if key not in d:
            raise DataError(path, key, "a calibration field", "missing")
    fit = d["fit"]
    if not fit.get("success", False):
        raise DataError(path, "fit.status", "a successful calibration", repr(fit.get("status")))
    try:
        params = NondimensionalParameters(**{k: float(d["parameters"][k]) for k in PARAMETER_NAMES})
    except KeyError as exc:
        raise DataError(path, f"parameters.{exc.args[0]}", "a parameter value", "missing") from None
    except DataError as exc:
        raise DataError(path, f"parameters.{exc.field}", exc.expected, exc.found) from None
    except (TypeError, ValueError) as exc:
        raise DataError(path, "parameters", "numbers", str(exc)) from None
    try:
        geometry = Geometry.from_dict(d["geometry"])
    except DataError as exc:
        raise DataError(path, f"geometry.{exc.field}", exc.expected, exc.found) from None
    sigma = d["noise"].get("marker_sigma_mm")
    if not isinstance(sigma, (int, float)) or not sigma > 0:
        raise DataError(path, "noise.marker_sigma_mm", "a positive noise level (mm)", repr(sigma))
    rods = {k: RodGeometry(origin_mm=tuple(v["origin_mm"]), yaw_rad=v["yaw_rad"])
            for k, v in d.get("rods", {}).items()}
    encoder = d.get("encoder")
    if encoder is not None:
        if (not isinstance(encoder, dict) or encoder.get("sign") not in (1, -1)
                or not isinstance(encoder.get("offset_rad"), (int, float))
                or not math.isfinite(encoder["offset_rad"])):
            raise DataError(path, "encoder", "null or {sign: 1 | -1, offset_rad: a finite number, ...}",
                            repr(encoder))
    nan = float("nan")
    cal = Calibration(
        rig=d["rig"], method=d["method"], parameters=params,
        std={k: d.get("std", {}).get(k) for k in PARAMETER_NAMES},
        derived=params.derived(), derived_std=d.get("derived_std", {}), geometry=geometry,
        marker_sigma_mm=float(sigma),
        fit=FitInfo(status=fit.get("status", ""), success=True, iterations=int(fit.get("iterations", 0)),
                    wall_s=float(fit.get("wall_s", nan) or nan), trials=tuple(fit.get("trials", ())),
                    cost=float(fit.get("cost") or nan), details=fit.get("details", {})),
        g=float(d.get("g", params.g_implied)), rods=rods, correlation=d.get("correlation", {}),
        status_of=d.get("parameter_status", {}), warnings=tuple(d.get("warnings", ())),
        encoder=encoder, model=d.get("model", {}), markers=d.get("markers", {}),
        process_noise=_process_noise(path, d["noise"]),
        covariance=_covariance(path, d.get("covariance") or {}),
    )
    return cal


def _covariance(path: Path, cov: dict) -> dict:
    if not cov:
        return {}
    names, matrix = cov.get("names"), cov.get("matrix")
    n = len(names) if isinstance(names, list) else -1
    try:
        m = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError):
        m = np.zeros((0, 0))
    if n < 1 or m.shape != (n, n) or not np.all(np.isfinite(m)):
        raise DataError(path, "covariance", "{names: [n names], matrix: n x n finite numbers}",
                        f"{n} names and a matrix of shape {m.shape}")
    return {"names": [str(x) for x in names], "matrix": m.tolist()}


def _process_noise(path: Path, noise: dict) -> dict:
    q = noise.get("process_q")
    if q is None:
        return {}
    if (not isinstance(q, list) or len(q) != 2
            or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in q)):
        raise DataError(path, "noise.process_q", "two positive numbers [q_theta, q_r]", repr(q))
    return {"q": [float(v) for v in q], "rule": str(noise.get("process_q_rule", ""))}


def compare_calibrations(a: Calibration, b: Calibration) -> pd.DataFrame:
    """Side-by-side table of two calibrations: values, std, and the difference in std units."""
    fa, fb = a.to_frame(), b.to_frame()
    out = pd.DataFrame({f"{a.method}": fa["value"], f"{a.method}_std": fa["std"],
                        f"{b.method}": fb["value"], f"{b.method}_std": fb["std"]})
    sa = pd.to_numeric(fa["std"], errors="coerce")
    sb = pd.to_numeric(fb["std"], errors="coerce")
    out["difference"] = fb["value"] - fa["value"]
    out["z"] = out["difference"] / np.sqrt(sa.fillna(0) ** 2 + sb.fillna(0) ** 2).replace(0, np.nan)
    return out
