"""Marker geometry: from the rig's states to 3-D marker positions, and back.

The lab frame is Vicon-like: Z up, millimetres. The swing plane is vertical
at any yaw ``psi`` and the pivot is at an unknown point ``P``. The swing-plane
frame (unit vectors, lab coordinates):

    u = ( cos psi, sin psi, 0)     in-plane horizontal; theta > 0 swings toward +u
    v = ( 0,       0,       1)     in-plane vertical (up)
    n = (-sin psi, cos psi, 0)     plane normal (n = v x u, u = n x v)

The rod points along ``e_rod(theta) = sin(theta) u - cos(theta) v`` (``theta``
from the downward vertical) and ``e_perp(theta) = cos(theta) u + sin(theta) v``
is its in-plane normal (the direction of increasing ``theta``).

Markers (paper Fig. 1: one on the rigid pendulum, one on the slider):

    pendulum marker = P + a_p e_rod + o_p n                (a_p along the rod, o_p out of plane)
    slider marker   = P + 1000 r e_rod + s_l e_perp + s_o n (r in m; s_l lateral, s_o out of plane, mm)

For the slider on a horizontal rod (calibration, paper Eq. 13) the rod is fixed
in the lab: ``marker = O + 1000 x (cos psi_r, sin psi_r, 0)``, any fixed
marker offset folded into the origin ``O``.

Only the rotation axis is physical: any point on it is "the pivot". Markers
alone fix the pivot's position along ``n`` only together with a marker's
out-of-plane offset, so identification uses the convention that the pivot is
the point of the axis in the pendulum marker's plane
(``pendulum_out_of_plane_mm = 0``); the slider marker's ``s_o`` is then
relative to that plane.

The forward maps exist once, as CasADi ``Function`` s taking the geometry as a
vector (:data:`GEOMETRY_NAMES`) so identification can make it an unknown;
:class:`Geometry` and :class:`RodGeometry` wrap them for numpy. The inverse
pieces (:func:`fit_plane`, :func:`plane_frame`, :func:`project_to_plane`,
:func:`fit_circle`, :func:`angle_in_plane`) and the slider marker's inverse
(:func:`slider_angle`, :func:`slider_states`: the states read off the marker
frame by frame) are plain numpy.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, cast

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .errors import DataError

__all__ = [
    "Geometry",
    "RodGeometry",
    "GEOMETRY_NAMES",
    "ROD_GEOMETRY_NAMES",
    "marker_functions",
    "fit_plane",
    "plane_frame",
    "project_to_plane",
    "fit_circle",
    "angle_in_plane",
    "slider_angle",
    "slider_states",
]

#: Order of the swing-plane geometry vector (mm and rad).
GEOMETRY_NAMES = ("pivot_x_mm", "pivot_y_mm", "pivot_z_mm", "yaw_rad",
                  "pendulum_along_mm", "pendulum_out_of_plane_mm",
                  "slider_lateral_mm", "slider_out_of_plane_mm")
#: Order of the horizontal-rod geometry vector (mm and rad).
ROD_GEOMETRY_NAMES = ("origin_x_mm", "origin_y_mm", "origin_z_mm", "yaw_rad")


@functools.lru_cache(maxsize=None)
def marker_functions() -> dict[str, ca.Function]:
    """The forward marker maps as CasADi functions (built once).

    Returns
    -------
    dict
        ``"pendulum"``: ``f(theta, g) -> (3,)`` mm; ``"slider"``: ``f(theta, r_m, g) -> (3,)``
        mm; ``"rod"``: ``f(x_m, g_rod) -> (3,)`` mm, with ``g`` in :data:`GEOMETRY_NAMES`
        order and ``g_rod`` in :data:`ROD_GEOMETRY_NAMES` order.
    """
    th = ca.SX.sym("theta")
    r = ca.SX.sym("r_m")
    g = ca.SX.sym("g", len(GEOMETRY_NAMES))
    P = g[0:3]
    psi = g[3]
    u = ca.vertcat(ca.cos(psi), ca.sin(psi), 0)
    v = ca.vertcat(0, 0, 1)
    n = ca.vertcat(-ca.sin(psi), ca.cos(psi), 0)
    e_rod = ca.sin(th) * u - ca.cos(th) * v
    e_perp = ca.cos(th) * u + ca.sin(th) * v
    pend = P + g[4] * e_rod + g[5] * n
    slid = P + 1000.0 * r * e_rod + g[6] * e_perp + g[7] * n
    x = ca.SX.sym("x_m")
    gr = ca.SX.sym("g_rod", len(ROD_GEOMETRY_NAMES))
    rod = gr[0:3] + 1000.0 * x * ca.vertcat(ca.cos(gr[3]), ca.sin(gr[3]), 0)
    return {
        "pendulum": ca.Function("pendulum_marker", [th, g], [pend], ["theta", "g"], ["pos_mm"]),
        "slider": ca.Function("slider_marker", [th, r, g], [slid], ["theta", "r_m", "g"], ["pos_mm"]),
        "rod": ca.Function("rod_marker", [x, gr], [rod], ["x_m", "g_rod"], ["pos_mm"]),
    }


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=float).ravel()
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise DataError(None, name, "three finite coordinates (mm)", repr(value))
    return (float(a[0]), float(a[1]), float(a[2]))


def _finite(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise DataError(None, name, "a real number", repr(value)) from None
    if not math.isfinite(v):
        raise DataError(None, name, "a finite number", repr(value))
    return v


@dataclass(frozen=True)
class Geometry:
    """Where the swing plane, the pivot and the two markers are.

    Attributes
    ----------
    pivot_mm : tuple of 3 float
        Pivot in the lab frame, mm.
    yaw_rad : float
        Azimuth of the in-plane horizontal axis ``u`` from lab X, rad.
    pendulum_along_mm, pendulum_out_of_plane_mm : float
        Pendulum marker: distance from the pivot along the rod, offset along ``n``, mm.
    slider_lateral_mm, slider_out_of_plane_mm : float
        Slider marker: offset from the rod axis along ``e_perp`` and along ``n``, mm.
    """

    pivot_mm: tuple[float, float, float]
    yaw_rad: float
    pendulum_along_mm: float = 0.0
    pendulum_out_of_plane_mm: float = 0.0
    slider_lateral_mm: float = 0.0
    slider_out_of_plane_mm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pivot_mm", _vec3("pivot_mm", self.pivot_mm))
        for name in ("yaw_rad", "pendulum_along_mm", "pendulum_out_of_plane_mm",
                     "slider_lateral_mm", "slider_out_of_plane_mm"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))

    @property
    def plane_u(self) -> np.ndarray:
        """In-plane horizontal unit vector, shape (3,)."""
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])

    @property
    def plane_normal(self) -> np.ndarray:
        """Unit normal of the swing plane, shape (3,)."""
        return np.array([-math.sin(self.yaw_rad), math.cos(self.yaw_rad), 0.0])

    def to_vector(self) -> np.ndarray:
        """Shape (8,), in :data:`GEOMETRY_NAMES` order."""
        return np.array([*self.pivot_mm, self.yaw_rad, self.pendulum_along_mm,
                         self.pendulum_out_of_plane_mm, self.slider_lateral_mm,
                         self.slider_out_of_plane_mm])

    @classmethod
    def from_vector(cls, g: ArrayLike) -> "Geometry":
        g = np.asarray(g, dtype=float).ravel()
        if g.size != len(GEOMETRY_NAMES):
            raise DataError(None, "g", f"{len(GEOMETRY_NAMES)} values {GEOMETRY_NAMES}", f"{g.size} values")
        return cls(tuple(g[:3]), *g[3:])

    def to_dict(self) -> dict[str, Any]:
        return {"pivot_mm": list(self.pivot_mm), "yaw_rad": self.yaw_rad,
                "plane_u": self.plane_u.tolist(), "plane_normal": self.plane_normal.tolist(),
                "pendulum_along_mm": self.pendulum_along_mm,
                "pendulum_out_of_plane_mm": self.pendulum_out_of_plane_mm,
                "slider_lateral_mm": self.slider_lateral_mm,
                "slider_out_of_plane_mm": self.slider_out_of_plane_mm}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Geometry":
        keys = ("pivot_mm", "yaw_rad", "pendulum_along_mm", "pendulum_out_of_plane_mm",
                "slider_lateral_mm", "slider_out_of_plane_mm")
        missing = [k for k in keys[:2] if k not in d]
        if missing:
            raise DataError(None, ", ".join(missing), "geometry keys " + ", ".join(keys), "missing")
        return cls(**{k: d[k] for k in keys if k in d})

    def pendulum_marker(self, theta_rad: ArrayLike) -> np.ndarray:
        """Pendulum marker positions, shape (T, 3) mm, for angles of shape (T,)."""
        th = np.atleast_1d(np.asarray(theta_rad, dtype=float))
        f = marker_functions()["pendulum"].map(th.size)
        return np.asarray(f(th[None, :], self.to_vector())).T

    def slider_marker(self, theta_rad: ArrayLike, r_m: ArrayLike) -> np.ndarray:
        """Slider marker positions, shape (T, 3) mm, for ``theta`` (rad) and ``r`` (m), shape (T,)."""
        th = np.atleast_1d(np.asarray(theta_rad, dtype=float))
        r = np.broadcast_to(np.asarray(r_m, dtype=float), th.shape)
        f = marker_functions()["slider"].map(th.size)
        return np.asarray(f(th[None, :], r[None, :], self.to_vector())).T


@dataclass(frozen=True)
class RodGeometry:
    """The horizontal calibration rod: slider marker = origin + 1000 x (cos yaw, sin yaw, 0).

    Attributes
    ----------
    origin_mm : tuple of 3 float
        Marker position with the slider at rest, mm.
    yaw_rad : float
        Azimuth of the rod from lab X, rad.
    """

    origin_mm: tuple[float, float, float]
    yaw_rad: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_mm", _vec3("origin_mm", self.origin_mm))
        object.__setattr__(self, "yaw_rad", _finite("yaw_rad", self.yaw_rad))

    def to_vector(self) -> np.ndarray:
        return np.array([*self.origin_mm, self.yaw_rad])

    def to_dict(self) -> dict[str, Any]:
        return {"origin_mm": list(self.origin_mm), "yaw_rad": self.yaw_rad}

    def marker(self, x_m: ArrayLike) -> np.ndarray:
        """Slider marker positions, shape (T, 3) mm, for displacements of shape (T,) m."""
        x = np.atleast_1d(np.asarray(x_m, dtype=float))
        f = marker_functions()["rod"].map(x.size)
        return np.asarray(f(x[None, :], self.to_vector())).T


# --- inverse pieces ---------------------------------------------------------------------
def _points(points: ArrayLike, name: str = "points", min_rows: int = 3) -> np.ndarray:
    a = np.asarray(points, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise DataError(None, name, "an array of shape (T, 3)", f"shape {a.shape}")
    a = a[np.all(np.isfinite(a), axis=1)]
    if a.shape[0] < min_rows:
        raise DataError(None, name, f"at least {min_rows} tracked frames", f"{a.shape[0]}")
    return cast(np.ndarray, a)


def fit_plane(points: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane through a marker cloud (SVD; NaN rows ignored).

    Parameters
    ----------
    points : array_like, shape (T, 3)
        Marker positions, mm.

    Returns
    -------
    centroid : ndarray, shape (3,)
    normal : ndarray, shape (3,)
        Unit normal, the singular vector of the smallest singular value. Its
        sign is fixed by convention so that ``u = n x z`` has a positive X
        component (positive Y when X is zero): the markers alone cannot tell
        which way ``theta`` is positive; an encoder can (identification).
    """
    a = _points(points)
    c = a.mean(axis=0)
    _, s, vt = np.linalg.svd(a - c, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise DataError(None, "points", "a cloud spanning a plane", "collinear points")
    n = vt[2]
    u = np.cross(n, [0.0, 0.0, 1.0])
    if u[0] < -1e-12 or (abs(u[0]) <= 1e-12 and u[1] < 0):
        n = -n
    return c, n / np.linalg.norm(n)


def plane_frame(normal: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal swing-plane frame ``(u, v, n)`` from a plane normal.

    ``v`` is lab Z projected into the plane (exactly Z for a vertical plane),
    ``u = n x v``. Raises :class:`DataError` for a (near) horizontal plane.
    """
    n = np.asarray(normal, dtype=float).ravel()
    if n.size != 3 or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise DataError(None, "normal", "a finite nonzero 3-vector", repr(normal))
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v = z - n * (n @ z)
    if np.linalg.norm(v) < 1e-3:
        raise DataError(None, "normal", "a near-vertical swing plane (normal not along Z)", f"normal {n.round(4)}")
    v /= np.linalg.norm(v)
    u = np.cross(n, v)
    return u, v, n


def project_to_plane(points: ArrayLike, origin: ArrayLike, normal: ArrayLike) -> np.ndarray:
    """Coordinates of points in the swing-plane frame.

    Parameters
    ----------
    points : array_like, shape (T, 3)
        Positions, mm (NaN rows stay NaN).
    origin : array_like, shape (3,)
        Frame origin (e.g. the pivot), mm.
    normal : array_like, shape (3,)
        Plane normal.

    Returns
    -------
    ndarray, shape (T, 3)
        Columns ``(a, b, c)`` along ``u``, ``v`` (up) and ``n``, mm.
    """
    u, v, n = plane_frame(normal)
    d = np.asarray(points, dtype=float) - np.asarray(origin, dtype=float).ravel()
    return np.stack([d @ u, d @ v, d @ n], axis=1)


def angle_in_plane(points: ArrayLike, pivot: ArrayLike, normal: ArrayLike) -> np.ndarray:
    """Angle from the downward vertical of the pivot-to-point line, rad, shape (T,).

    ``theta = atan2(a, -b)`` of the in-plane coordinates: the plain geometric
    angle of a marker about the pivot (no offset correction).

    Parameters
    ----------
    points : array_like, shape (T, 3)
        Marker positions, mm (NaN rows give NaN).
    pivot : array_like, shape (3,)
        The pivot, mm.
    normal : array_like, shape (3,)
        The swing plane's normal.
    """
    abc = project_to_plane(points, pivot, normal)
    return cast(np.ndarray, np.arctan2(abc[:, 0], -abc[:, 1]))


def fit_circle(points2d: ArrayLike) -> tuple[np.ndarray, float]:
    """Circle through in-plane points: algebraic (Kasa) fit, refined by Gauss-Newton.

    Parameters
    ----------
    points2d : array_like, shape (T, 2)
        In-plane coordinates, mm (NaN rows ignored).

    Returns
    -------
    center : ndarray, shape (2,)
    radius : float
    """
    a = np.asarray(points2d, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise DataError(None, "points2d", "an array of shape (T, 2)", f"shape {a.shape}")
    a = a[np.all(np.isfinite(a), axis=1)]
    if a.shape[0] < 3:
        raise DataError(None, "points2d", "at least 3 tracked frames", f"{a.shape[0]}")
    x, y = a[:, 0], a[:, 1]
    A = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, x**2 + y**2, rcond=None)
    c = np.array([sol[0] / 2, sol[1] / 2])
    rad = math.sqrt(max(sol[2] + c @ c, 0.0))
    # The algebraic fit is biased on a short arc with noise; a few geometric
    # Gauss-Newton steps on the distances remove that bias.
    for _ in range(20):
        d = a - c
        dist = np.linalg.norm(d, axis=1)
        if np.any(dist == 0):
            break
        J = np.column_stack([-d / dist[:, None], -np.ones_like(dist)])
        res = dist - rad
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c = c + step[:2]
        rad = rad + step[2]
        if np.linalg.norm(step) < 1e-10 * max(rad, 1.0):
            break
    return c, float(rad)


def slider_angle(points: ArrayLike, geometry: Geometry, *, corrected: bool = True) -> np.ndarray:
    """The pendulum angle from the slider marker alone, rad, shape (T,).

    The inverse of the slider marker's forward map (module docstring):
    ``corrected=False`` is the naive angle of the marker about the pivot;
    ``corrected=True`` removes the marker's lateral offset:
    ``theta = phi - atan2(s_l, rho)`` with ``rho`` the marker's in-plane
    distance along the rod.

    Parameters
    ----------
    points : array_like, shape (T, 3)
        Slider marker positions, mm (NaN rows give NaN).
    geometry : Geometry
    corrected : bool, default True, keyword-only
        Remove the marker's lateral offset (else the plain angle about the pivot).
    """
    abc = project_to_plane(points, geometry.pivot_mm, geometry.plane_normal)
    phi = np.arctan2(abc[:, 0], -abc[:, 1])
    if not corrected:
        return cast(np.ndarray, phi)
    rho2 = abc[:, 0] ** 2 + abc[:, 1] ** 2 - geometry.slider_lateral_mm**2
    rho = np.sqrt(np.maximum(rho2, 1e-12))
    return cast(np.ndarray, phi - np.arctan2(geometry.slider_lateral_mm, rho))


def _rates(time_s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Central differences (one-sided at the ends), NaN next to a gap."""
    out = np.full_like(y, np.nan)
    t = time_s
    ok = np.isfinite(y)
    mid = ok[:-2] & ok[2:]
    out[1:-1][mid] = (y[2:][mid] - y[:-2][mid]) / (t[2:][mid] - t[:-2][mid])
    if ok[0] and ok[1]:
        out[0] = (y[1] - y[0]) / (t[1] - t[0])
    if ok[-1] and ok[-2]:
        out[-1] = (y[-1] - y[-2]) / (t[-1] - t[-2])
    return out


def slider_states(time_s: ArrayLike, slider_mm: ArrayLike, geometry: Geometry, *, corrected: bool = True) -> np.ndarray:
    """States read off the slider marker alone, shape (T, 4): theta, theta_dot, r, r_dot (SI).

    The marker inverted frame by frame with no dynamics (the ``geometric``
    and ``naive`` estimates); rates by central differences, NaN next to a gap.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Sample times, s.
    slider_mm : array_like, shape (T, 3)
        Slider marker, mm, NaN where missing.
    geometry : Geometry
        The calibrated geometry (pivot, plane, marker offsets).
    corrected : bool, default True, keyword-only
        Remove the marker's lateral offset (``False``: the naive angle and
        the marker's distance from the pivot).
    """
    t = np.asarray(time_s, dtype=float).ravel()
    pts = np.asarray(slider_mm, dtype=float)
    if pts.shape != (t.size, 3):
        raise DataError(None, "slider_mm", f"shape ({t.size}, 3)", f"shape {pts.shape}")
    theta = slider_angle(pts, geometry, corrected=corrected)
    u, v, _ = plane_frame(geometry.plane_normal)
    d = pts - np.asarray(geometry.pivot_mm)
    a, b = d @ u, d @ v
    rho2 = a**2 + b**2
    if corrected:
        rho2 = rho2 - geometry.slider_lateral_mm**2
    r = np.sqrt(np.maximum(rho2, 0.0)) / 1000.0
    return np.column_stack([theta, _rates(t, theta), r, _rates(t, r)])
