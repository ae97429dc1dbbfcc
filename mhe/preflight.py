"""The pre-flight check: does this trial fit this calibration, before any estimation work?

A trial recorded in metres while the manifest says millimetres, a rig moved
since its calibration, the x and z columns swapped, timestamps in ms, the
calibration of another rig: each of these gives the estimators data they
cannot explain, and they would spend minutes producing a confident, wrong
theta. :func:`preflight` looks at the first seconds of tracked slider frames
(a few milliseconds of work) and refuses such a trial with one line that says
what it measured, what the calibration expects and the likeliest cause.

What is compared (the slider marker model of :mod:`pendulum_rig.geometry`:
``marker = P + 1000 r e_rod + s_l e_perp + s_o n``):

* **distance from the swing plane**: the marker's coordinate along the
  calibrated plane normal ``n`` must be the calibrated ``s_o`` (the slider
  moves in the plane) within ``10`` noise std (a false alarm probability
  far below 1e-9 per frame for the median of many frames) plus 1 % of the
  lever arm (the calibrated plane's yaw carries an uncertainty of that
  order times the distance, and real rods wobble a little);
* **distance from the pivot**: the in-plane distance ``rho`` gives the
  slider's position ``r = sqrt(rho^2 - s_l^2) / 1000``, which must lie in the
  slider's possible travel about its equilibrium ``L``: the spring's static
  deflection under gravity is ``L / gamma``, and gravity plus the centrifugal
  load of any swing below the upright (``theta_dot^2 <= 4 omega_s^2``) with a
  dynamic overshoot of two gives at most ``12 L / gamma``; the 2nd and 98th
  percentiles of ``r`` (so a few ghost frames do not decide) must be inside
  ``L (1 +- 12 / gamma)`` widened by the same plane tolerance;
* **motion across the plane**: the robust std of that coordinate must be
  within the same tolerance (the slider swings in the plane; a rig turned
  since the calibration, or the axes in another order, move it across);
* **the lateral offset**: a marker closer to the rod axis than its calibrated
  lateral offset ``s_l`` cannot be this rig's slider marker (``rho < |s_l|``);
* **the frame rate**: it must resolve the fastest oscillation of the model
  (the slider's, ``max(Omega_r, omega_q omega_s)``): at least twice its
  frequency (Nyquist), else the slider's motion is aliased and theta cannot
  be separated from it.

When a check fails, the likeliest cause is found by trying the usual
mistakes on the same frames and keeping the one that passes: the slider and
pendulum labels swapped (the frames move as the calibrated pendulum marker
does: at its calibrated distance from the pivot and from the swing plane,
both constant, within the plane tolerance below), a unit factor
(1000: metres read as mm or mm as metres; 25.4: inches; 10: cm), a different
column order of x, y, z, or (for the rate) times in ms. When none passes the
message asks whether the rig was moved or the trial is of another rig.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, TYPE_CHECKING

import numpy as np

from pendulum_rig import DataError, Trial, project_to_plane

if TYPE_CHECKING:
    from identification.result import Calibration

__all__ = ["PreflightReport", "preflight", "PREFLIGHT_SECONDS"]

#: Seconds of tracked frames the check looks at (from the first tracked frame).
PREFLIGHT_SECONDS = 5.0
_MIN_FRAMES = 20            # fewer tracked frames than this in the window: take the first this many
_PLANE_SIGMAS = 10.0        # the plane-distance tolerance, in marker noise std
_LEVER_FRACTION = 0.01      # ... plus this fraction of the marker's distance from the pivot
_TRAVEL_GAMMAS = 12.0       # the slider's possible travel about L, in units of L / gamma
_UNIT_FACTORS = ((1e3, "in metres"), (1e-3, "in mm while it is read as metres"),
                 (25.4, "in inches"), (10.0, "in cm"))   # data * factor = the data in mm


@dataclass(frozen=True)
class PreflightReport:
    """What the pre-flight check measured on a trial, and what the calibration expects.

    Attributes
    ----------
    frames : int
        Tracked slider frames looked at.
    out_of_plane_mm, expected_out_of_plane_mm, plane_tolerance_mm : float
        Median distance of the marker from the calibrated swing plane (along
        its normal), the calibrated ``s_o`` and the tolerance, mm.
    r_range_m : tuple of 2 float
        The 2nd and 98th percentiles of the slider position ``r`` seen, m.
    r_allowed_m : tuple of 2 float
        The slider's possible travel, m.
    rate_hz, min_rate_hz : float
        The trial's frame rate (median interval) and the lowest rate that
        resolves the model's fastest oscillation.
    """

    frames: int
    out_of_plane_mm: float
    expected_out_of_plane_mm: float
    plane_tolerance_mm: float
    r_range_m: tuple[float, float]
    r_allowed_m: tuple[float, float]
    rate_hz: float
    min_rate_hz: float

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def _first_tracked(time_s: np.ndarray, Y: np.ndarray, seconds: float) -> np.ndarray:
    """The tracked frames of the first ``seconds`` from the first tracked one (at least _MIN_FRAMES)."""
    idx = np.flatnonzero(np.isfinite(Y).all(axis=1))
    if idx.size == 0:
        return idx
    inside = idx[time_s[idx] <= time_s[idx[0]] + seconds]
    return inside if inside.size >= _MIN_FRAMES else idx[:_MIN_FRAMES]


def _measure(Y: np.ndarray, calibration: Calibration) -> tuple[float, float, float, np.ndarray, np.ndarray]:
    """(median out-of-plane mm, its robust spread mm, tolerance mm, r of each frame m, rho mm)
    of frames Y (K, 3)."""
    g = calibration.geometry
    abc = project_to_plane(Y, np.asarray(g.pivot_mm), g.plane_normal)
    rho = np.hypot(abc[:, 0], abc[:, 1])
    r = np.sqrt(np.maximum(rho**2 - g.slider_lateral_mm**2, 0.0)) / 1000.0
    c = float(np.median(abc[:, 2]))
    spread = 1.4826 * float(np.median(np.abs(abc[:, 2] - c)))     # the std, robust to a few ghosts
    lever = math.hypot(1000.0 * calibration.parameters.L, g.slider_lateral_mm)
    tol = _PLANE_SIGMAS * calibration.marker_sigma_mm + _LEVER_FRACTION * lever
    return c, spread, tol, r, rho


def _fails(Y: np.ndarray, calibration: Calibration, allowed: tuple[float, float],
           measured: tuple[float, float, float, np.ndarray, np.ndarray] | None = None) -> str | None:
    """What is wrong with frames Y (K, 3) against the calibration, in words, or None
    (``measured``: :func:`_measure` of ``Y`` when the caller has it)."""
    g = calibration.geometry
    c, spread, tol, r, rho = _measure(Y, calibration) if measured is None else measured
    dist = float(np.median(np.linalg.norm(Y - np.asarray(g.pivot_mm), axis=1)))
    L_mm = 1000.0 * calibration.parameters.L
    expected_dist = math.sqrt(L_mm**2 + g.slider_lateral_mm**2 + g.slider_out_of_plane_mm**2)
    lo, hi = np.percentile(r, [2.0, 98.0])
    tol_m = tol / 1000.0
    if abs(c - g.slider_out_of_plane_mm) > tol:
        return (f"slider marker {dist:,.0f} mm from the calibrated pivot and {c - g.slider_out_of_plane_mm:+,.1f} mm "
                f"out of the calibrated swing plane (median of {len(Y)} tracked frames), expected about "
                f"{expected_dist:,.0f} mm and within {tol:.1f} mm of the plane")
    if spread > tol:
        # the slider swings in the calibrated plane: motion across it is another plane (a rig
        # turned, the axes in another order), not a translated one
        return (f"slider marker moving {spread:,.1f} mm across the calibrated swing plane (robust std over "
                f"{len(Y)} tracked frames), expected to swing in it (within {tol:.1f} mm)")
    if lo < allowed[0] - tol_m or hi > allowed[1] + tol_m:
        return (f"slider marker {dist:,.0f} mm from the calibrated pivot (the slider at r = {1e3 * lo:,.0f} to "
                f"{1e3 * hi:,.0f} mm along the rod over {len(Y)} tracked frames), expected about "
                f"{expected_dist:,.0f} mm (r within {1e3 * allowed[0]:,.0f} to {1e3 * allowed[1]:,.0f} mm, the "
                f"slider's possible travel)")
    if abs(g.slider_lateral_mm) > tol and float(np.percentile(rho, 2.0)) < abs(g.slider_lateral_mm) - tol:
        return (f"slider marker {np.percentile(rho, 2.0):,.1f} mm from the pendulum's axis in the swing plane, "
                f"expected at least its calibrated lateral offset {abs(g.slider_lateral_mm):.1f} mm")
    return None


def _pendulum_fit(Y: np.ndarray, calibration: Calibration) -> tuple[bool, float, float]:
    """Does the calibrated pendulum marker's geometry explain frames Y (K, 3)? ``(fits, distance from
    the pivot mm, distance from the swing plane mm)`` (medians).

    The pendulum marker is rigid: its in-plane distance from the pivot is the calibrated
    ``pendulum_along_mm`` and its distance from the plane ``pendulum_out_of_plane_mm`` in every frame.
    Both medians must be within the plane tolerance of :func:`_measure` (10 noise std plus 1 % of the
    marker's distance from the pivot) of the calibrated values, and their robust spreads within it too
    (the marker's distance from the pivot does not change: a slider's does, by its travel).
    """
    g = calibration.geometry
    abc = project_to_plane(Y, np.asarray(g.pivot_mm), g.plane_normal)
    rho = np.hypot(abc[:, 0], abc[:, 1])
    tol = _PLANE_SIGMAS * calibration.marker_sigma_mm + _LEVER_FRACTION * abs(g.pendulum_along_mm)
    d, c = float(np.median(rho)), float(np.median(abc[:, 2]))
    spread = [1.4826 * float(np.median(np.abs(x - np.median(x)))) for x in (rho, abc[:, 2])]
    fits = (abs(d - g.pendulum_along_mm) <= tol and abs(c - g.pendulum_out_of_plane_mm) <= tol
            and max(spread) <= tol)
    return fits, d, c


def _swapped(Y: np.ndarray, calibration: Calibration, marker: str, trial: Trial, rows: np.ndarray,
             allowed: tuple[float, float]) -> str | None:
    """The hint when the slider marker's frames move as the calibrated pendulum marker does (and
    the slider's geometry, already found not to explain them, does not): labels swapped."""
    pend = calibration.markers.get("pendulum")
    if not pend or pend == marker or calibration.geometry.pendulum_along_mm <= 0:
        return None
    fits, d, c = _pendulum_fit(Y, calibration)
    if not fits:
        return None
    also = ""
    if pend in trial.marker_names:
        P = np.asarray(trial.marker(pend), dtype=float)[rows]
        P = P[np.isfinite(P).all(axis=1)]
        if len(P) >= _MIN_FRAMES and _fails(P, calibration, allowed) is None:
            also = f", and {pend!r} as the slider does"
    return (f"marker {marker!r} moves as the calibrated pendulum marker {pend!r} does ({d:,.1f} mm from the pivot, "
            f"{c - calibration.geometry.pendulum_out_of_plane_mm:+.1f} mm from its plane, calibrated "
            f"{calibration.geometry.pendulum_along_mm:,.1f} mm){also}: are the labels swapped?")


def _likely_cause(Y: np.ndarray, calibration: Calibration, allowed: tuple[float, float], unit_hint: str) -> str:
    for factor, words in _UNIT_FACTORS:
        if _fails(Y * factor, calibration, allowed) is None:
            return f"is the trial {words}?{unit_hint}"
    for perm in itertools.permutations(range(3)):
        if perm != (0, 1, 2) and _fails(Y[:, perm], calibration, allowed) is None:
            names = ", ".join("xyz"[i] for i in perm)
            return f"are the trial's columns in another order? it fits the calibration read as ({names})"
    return "was the rig moved since the calibration, or is the trial of another rig?"


def preflight(trial: Trial, calibration: Calibration, *, marker: str,
              seconds: float = PREFLIGHT_SECONDS) -> PreflightReport:
    """Check that a trial fits a calibration before estimating; raise :class:`DataError` if not.

    Parameters
    ----------
    trial : Trial
        The log (only its slider marker and frame times are read).
    calibration : identification.Calibration
        Geometry, parameters (``L``, ``gamma``, the frequencies) and marker noise.
    marker : str
        The slider marker's label.
    seconds : float, default :data:`PREFLIGHT_SECONDS`
        How much of the trial is looked at (from its first tracked frame).

    Returns
    -------
    PreflightReport

    Raises
    ------
    DataError
        Naming the trial and ``marker <name>`` (or ``time_s``): what was
        measured, what the calibration expects, and the likeliest cause.
    """
    t = np.asarray(trial.time_s, dtype=float)
    Y = np.asarray(trial.marker(marker), dtype=float)
    p = calibration.parameters
    field = f"marker {marker!r}"
    # the rate: the model's fastest oscillation must be resolved (Nyquist)
    d = p.derived()
    f_max = max(d["Omega_r"], d["omega_q_over_omega_theta"] * p.omega_s) / (2.0 * math.pi)
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else float("nan")
    min_rate = 2.0 * f_max
    if t.size > 1 and not rate >= min_rate:
        hint = ""
        for factor, words in ((1e3, "in ms"), (1e6, "in microseconds")):
            if rate * factor >= min_rate:
                hint = f": are the times {words}? (at {rate * factor:g} Hz the trial would fit)"
                break
        raise DataError(trial.source, "time_s", f"a frame rate of at least {min_rate:.1f} Hz (twice the "
                        f"calibrated slider's {f_max:.2f} Hz oscillation)",
                        f"{rate:.4g} Hz (median frame interval {1.0 / rate:.4g} s){hint}")
    rows = _first_tracked(t, Y, seconds)
    if rows.size == 0:
        raise DataError(trial.source, field, "tracked frames of the slider marker", "none (every frame missing)")
    Yk = Y[rows]
    travel = _TRAVEL_GAMMAS * p.L / p.gamma
    allowed = (max(p.L - travel, 0.0), p.L + travel)
    measured = _measure(Yk, calibration)
    problem = _fails(Yk, calibration, allowed, measured)
    if problem is not None:
        unit_hint = " (--rig sets csv.length_unit)" if str(trial.source).lower().endswith(".csv") else ""
        cause = (_swapped(Yk, calibration, marker, trial, rows, allowed)
                 or _likely_cause(Yk, calibration, allowed, unit_hint))
        raise DataError(trial.source, field, "the calibrated rig's slider", f"{problem}: {cause}")
    c, _, tol, r, _ = measured
    lo, hi = np.percentile(r, [2.0, 98.0])
    return PreflightReport(frames=int(rows.size), out_of_plane_mm=c,
                           expected_out_of_plane_mm=calibration.geometry.slider_out_of_plane_mm,
                           plane_tolerance_mm=tol, r_range_m=(float(lo), float(hi)), r_allowed_m=allowed,
                           rate_hz=rate, min_rate_hz=min_rate)
