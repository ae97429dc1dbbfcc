"""Geometric calibration: the rig's geometry read straight off the markers.

Before any dynamics, the markers give (issue: "geometric calibration"):

* the swing plane: SVD of the pendulum marker's cloud (the marker moves in a
  plane parallel to the swing plane);
* the pivot: a circle fit of the pendulum marker in that plane (convention:
  the pivot is the point of the rotation axis in the pendulum marker's plane,
  see :mod:`pendulum_rig.geometry`);
* the slider marker's lateral and out-of-plane offsets and the slider
  equilibrium ``L``: the slider marker in the rod frame while it is clamped at
  ``r = L`` (locked trial), or its mean position along the rod (coupled);
* the marker noise: the scatter that no rigid motion explains (the pendulum
  marker's out-of-plane coordinate and its distance to the pivot are constant
  up to noise; the rod marker's distance to its line likewise);
* for the horizontal rod, its direction and the slider's rest position;
* when an encoder is present, its zero offset and sign against the markers'
  angle.

The same pieces give each trial's measured states (angle, elongation and
their rates) which initialise the shooting nodes of the joint fit.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, cast

import numpy as np
from scipy.signal import savgol_filter

from pendulum_rig import (DataError, Geometry, RodGeometry, Rig, Trial, fit_circle, fit_plane, plane_frame,
                          project_to_plane)
from pendulum_rig.gaps import fill_gaps
from pendulum_rig.geometry import slider_angle
from pendulum_rig.manifest import TrialEntry

from ._kinds import check_slider_on_rod, check_slider_trial, check_swing_trial

__all__ = ["GeometricCalibration", "EncoderAlignment", "calibrate_geometry", "measured_states", "flip_theta"]


@dataclass(frozen=True)
class EncoderAlignment:
    """The reference angle (encoder) against the markers: ``theta_ref = sign * theta_lab + offset_rad``.

    ``theta_lab`` is theta in the lab convention (:func:`pendulum_rig.fit_plane`);
    least squares over the swinging calibration trials. The calibrated
    geometry is turned to the reference's sign, so ``theta_ref = theta_model
    + offset_rad``: estimates add ``offset_rad`` to be in the reference's
    convention.

    Attributes
    ----------
    sign : {1, -1}
    offset_rad : float
        The reference's reading at the downward vertical, rad.
    rms_rad : float
        RMS of the reference against the aligned marker angle, rad (nan or
        None: not known).
    channel, unit : str
        The reference channel's name and unit in the rig manifest.

    Raises
    ------
    DataError
        A sign other than the integer 1 or -1, an offset that is not a finite
        number, a channel or unit that is not a string.
    """

    sign: int
    offset_rad: float
    rms_rad: float
    channel: str = ""
    unit: str = "rad"

    def __post_init__(self) -> None:
        # type(...) is int: a bool is an int, and True == 1
        if type(self.sign) is not int or self.sign not in (1, -1):
            raise DataError(None, "encoder.sign", "1 or -1", repr(self.sign))
        off = self.offset_rad
        if not (isinstance(off, numbers.Real) and not isinstance(off, bool) and math.isfinite(off)):
            raise DataError(None, "encoder.offset_rad", "a finite number (rad)", repr(off))
        for name in ("channel", "unit"):
            if not isinstance(getattr(self, name), str):
                raise DataError(None, f"encoder.{name}", "a string", repr(getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        return {"sign": self.sign, "offset_rad": self.offset_rad, "rms_rad": self.rms_rad,
                "channel": self.channel, "unit": self.unit}


@dataclass(frozen=True)
class GeometricCalibration:
    """What the markers alone say about the rig.

    Attributes
    ----------
    geometry : Geometry
        Pivot, swing plane and marker offsets (mm, rad).
    rods : dict of str to RodGeometry
        Per slider trial (by trial name): the horizontal rod.
    L_m : float
        Slider equilibrium distance from the pivot, m.
    marker_sigma_mm : float
        Marker noise per coordinate, mm.
    encoder : EncoderAlignment or None
    notes : tuple of str
        What could not be determined and what was assumed instead.
    """

    geometry: Geometry
    rods: dict[str, Any] = field(default_factory=dict)
    L_m: float = float("nan")
    marker_sigma_mm: float = float("nan")
    encoder: EncoderAlignment | None = None
    notes: tuple[str, ...] = ()


def _rate(time_s: np.ndarray) -> float:
    return 1.0 / float(np.median(np.diff(time_s)))


def _derivative(time_s: np.ndarray, y: np.ndarray, window_s: float = 0.07) -> np.ndarray:
    """Savitzky-Golay derivative (cubic): a smooth initial guess, not an estimate."""
    fs = _rate(time_s)
    win = max(5, int(round(window_s * fs)) | 1)
    if win >= y.size:
        return cast(np.ndarray, np.gradient(y, time_s))
    return cast(np.ndarray, savgol_filter(y, win, 3, deriv=1, delta=1.0 / fs, mode="interp"))


def _rod_frame(abc: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along-rod and lateral coordinates of in-plane points for angles ``theta``."""
    a, b = abc[:, 0], abc[:, 1]
    along = a * np.sin(theta) - b * np.cos(theta)
    lateral = a * np.cos(theta) + b * np.sin(theta)
    return along, lateral


def _fit_rod(trial: Trial, marker: str) -> tuple[RodGeometry, float]:
    """Line through the rod marker: direction by SVD, origin at the final rest."""
    pts = trial.marker(marker)
    ok = np.all(np.isfinite(pts), axis=1)
    P = pts[ok]
    c = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - c, full_matrices=False)
    d = vt[0]
    if abs(d[2]) > 0.2:
        raise DataError(trial.source, marker, "a slider moving along a horizontal rod",
                        f"motion direction {np.round(d, 3)} (vertical component {d[2]:.2f})")
    yaw = math.atan2(d[1], d[0])
    e = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    # The slider ends at rest (Coulomb friction stops it inside its dead band):
    # the last fifth of the trial marks the origin to within that band.
    tail = P[int(0.8 * len(P)):]
    origin = tail.mean(axis=0)
    perp = (P - origin) - np.outer((P - origin) @ e, e)
    sigma = float(np.sqrt(np.mean(np.sum(perp**2, axis=1)) / 2.0))
    return RodGeometry(origin_mm=tuple(origin), yaw_rad=yaw), sigma


#: The slider's distance from the pivot over the pendulum's equivalent length ``g / omega^2``
#: (``L / L_eq = alpha / beta``, 0.5-1.25 on the randomised rigs, 0.74 on the paper's) outside
#: this range is refused only when a unit factor brings it inside ``_SCALE_TYPICAL``: the
#: length unit is then the likelier explanation than an unusual rig.
_SCALE_PLAUSIBLE = (0.1, 10.0)
_SCALE_TYPICAL = (0.3, 3.0)
_SCALE_UNITS = ((1e3, "in metres"), (25.4, "in inches"), (10.0, "in cm"), (1e-3, "in mm while it is read as metres"))


def _swing_frequency(time_s: np.ndarray, theta: np.ndarray) -> float:
    """The swing's angular frequency, rad/s, from its zero crossings (NaN with fewer than two).

    A crossing is counted with hysteresis, from below -h to above +h or back (h a fifth of the
    largest |theta| about the median), so that noise around zero cannot count one crossing
    several times; two crossings (half a period) are enough, for trials of a few seconds.
    """
    ok = np.isfinite(theta)
    t, th = time_s[ok], theta[ok] - np.median(theta[ok])
    h = 0.2 * float(np.max(np.abs(th))) if th.size else 0.0
    side = np.where(th > h, 1, np.where(th < -h, -1, 0))
    idx = np.flatnonzero(side)
    flips = np.flatnonzero(side[idx][1:] != side[idx][:-1])
    if flips.size < 2:
        return float("nan")
    t_cross = 0.5 * (t[idx[flips]] + t[idx[flips + 1]])
    return float(math.pi * (t_cross.size - 1) / (t_cross[-1] - t_cross[0]))


def _check_length_scale(rig: Rig, swing: list[TrialEntry], theta_of: Callable[[TrialEntry], np.ndarray],
                        L_m: float) -> None:
    """Refuse a rig whose lengths are off by a unit factor (metres, inches, cm read as mm).

    The swing's frequency gives a length in metres that does not depend on the
    files' unit: the equivalent pendulum length ``g / omega^2``; the markers
    give the slider's distance ``L`` in the files' unit. A ratio far outside
    what a pendulum carrying a slider can have, which a unit factor brings to
    a typical one, is a unit mistake, named as such.
    """
    g = rig.known["g"].value if "g" in rig.known else 9.81
    # the locked trials first (their frequency is omega_s itself), then the coupled ones (within a
    # few % of it): a trial too short for two zero crossings gives no frequency and the next decides
    entries = [e for e in swing if e.kind == "locked"] + [e for e in swing if e.kind != "locked"]
    for entry in entries:
        omega = _swing_frequency(_trial_of(entry).time_s, theta_of(entry))
        if not math.isfinite(omega) or omega <= 0:
            continue
        ratio = L_m * omega**2 / g
        if _SCALE_PLAUSIBLE[0] <= ratio <= _SCALE_PLAUSIBLE[1]:
            return
        for factor, words in _SCALE_UNITS:
            if _SCALE_TYPICAL[0] <= ratio * factor <= _SCALE_TYPICAL[1]:
                unit = "" if not str(entry.file).lower().endswith(".csv") else " ([csv] length_unit in the manifest)"
                raise DataError(entry.file, f"marker {rig.slider_marker!r}",
                                "lengths in the manifest's unit (the slider's distance from the pivot comparable "
                                "to the pendulum's equivalent length g / omega^2)",
                                f"the slider {1000 * L_m:,.4g} mm from the pivot, the swing at "
                                f"{omega / (2 * math.pi):.3g} Hz (equivalent length {1000 * g / omega**2:,.0f} mm): "
                                f"is the trial {words}?{unit}")
        return


def calibrate_geometry(rig: Rig) -> GeometricCalibration:
    """Pivot, swing plane, marker offsets, ``L``, noise and encoder alignment of a rig.

    Each trial is first checked to move as its kind says (:mod:`identification._kinds`:
    checks of the motion against the noise, never of the rig's dimensions).

    The sign of theta: the markers alone fix it by the lab convention of
    :func:`pendulum_rig.fit_plane` (the swing plane's horizontal axis ``u``
    has a positive lab-X component, theta > 0 swings toward ``+u``). With a
    reference channel (an encoder), the geometry is turned to the reference's
    sign (yaw + pi, lateral and out-of-plane offsets negated, which describes
    the same marker positions), so every estimate comes out in the
    reference's sign; :class:`EncoderAlignment` records that sign against the
    lab convention and the reference's zero offset.

    Parameters
    ----------
    rig : Rig
        A validated rig (:func:`pendulum_rig.read_rig`).

    Returns
    -------
    GeometricCalibration

    Raises
    ------
    DataError
        A trial whose motion contradicts its kind (naming the trial, the marker and the figures).
    """
    notes = []
    swing = [t for t in rig.trials if t.kind in ("locked", "coupled")]
    pend, slid = rig.pendulum_marker, rig.slider_marker
    rods, rod_sigmas = _fit_rods(rig, slid)
    if not swing:
        notes.append("no locked or coupled trial: swing-plane geometry not determined")
        geom = Geometry(pivot_mm=(0.0, 0.0, 0.0), yaw_rad=0.0)
        sigma = float(np.mean(rod_sigmas)) if rod_sigmas else float("nan")
        return GeometricCalibration(geometry=geom, rods=rods, marker_sigma_mm=sigma, notes=tuple(notes))

    plane, sigmas = _swing_plane(swing, pend, slid, notes)
    lateral, out, L_m = _slider_offsets(swing, plane, notes)
    if not plane.use_pend:
        lateral = 0.0
        L_m = plane.radius / 1000.0
    else:
        _check_sliders_on_rod(swing, plane, lateral)
    if math.isfinite(L_m):
        _check_length_scale(rig, swing, plane.theta, L_m)
    geom = Geometry(pivot_mm=tuple(plane.pivot), yaw_rad=plane.yaw,
                    pendulum_along_mm=plane.radius if plane.use_pend else 0.0,
                    pendulum_out_of_plane_mm=0.0, slider_lateral_mm=lateral, slider_out_of_plane_mm=out)
    sigma = float(np.sqrt(np.mean(np.square(sigmas + rod_sigmas))))

    encoder = None
    if rig.encoder_channel is not None:
        encoder = _encoder_alignment(rig, rig.encoder_channel, swing, plane)
        if encoder.sign < 0:
            geom = flip_theta(geom)
            notes.append(f"theta follows the reference {rig.encoder_channel!r}: its sign is opposite to the lab "
                         "convention, so the swing plane's axis was turned (yaw + 180 degrees)")
    return GeometricCalibration(geometry=geom, rods=rods, L_m=L_m, marker_sigma_mm=sigma, encoder=encoder,
                                notes=tuple(notes))


def _cloud(entries: list[TrialEntry], name: str) -> np.ndarray:
    """All samples of marker `name` over the trials that have it, stacked (0 x 3 when none has)."""
    parts = [_trial_of(t).markers[name] for t in entries if name in _trial_of(t).markers]
    return np.vstack(parts) if parts else np.zeros((0, 3))


def _fit_rods(rig: Rig, slid: str) -> tuple[dict[str, RodGeometry], list[float]]:
    """The rod of each slider trial, by trial name, and the marker noise each fit leaves."""
    rods, rod_sigmas = {}, []
    for t in rig.trials_of_kind("slider"):
        check_slider_trial(t.file, slid, _trial_of(t).marker(slid))
        rod, s = _fit_rod(_trial_of(t), slid)
        rods[_trial_of(t).name] = rod
        rod_sigmas.append(s)
    return rods, rod_sigmas


@dataclass(frozen=True)
class _SwingPlane:
    """The swing plane and pivot the swinging trials' marker fixes, and theta measured in it."""

    pend: str | None
    slid: str
    use_pend: bool  # plane and pivot from the pendulum marker (else from the slider marker)
    pivot: np.ndarray
    normal: np.ndarray
    yaw: float
    radius: float

    def theta(self, entry: TrialEntry) -> np.ndarray:
        """The trial's angle from the marker that fixed the plane (the slider's, uncorrected, without it)."""
        tr = _trial_of(entry)
        if self.use_pend and self.pend in tr.markers:
            pts = tr.markers[self.pend]
            q = project_to_plane(pts, self.pivot, self.normal)
            return cast(np.ndarray, np.arctan2(q[:, 0], -q[:, 1]))
        g0 = Geometry(pivot_mm=tuple(self.pivot), yaw_rad=self.yaw)
        return slider_angle(tr.markers[self.slid], g0, corrected=False)


def _swing_plane(
    swing: list[TrialEntry], pend: str | None, slid: str, notes: list[str]
) -> tuple[_SwingPlane, list[float]]:
    """The plane and circle fitted to the swinging marker (each trial checked to swing), and the noise they leave."""
    P = _cloud(swing, pend) if pend else np.zeros((0, 3))
    use_pend = np.isfinite(P).all(axis=1).sum() >= 10
    for entry in swing:
        name = pend if use_pend and pend in _trial_of(entry).markers else slid
        check_swing_trial(entry.file, entry.kind, name, _trial_of(entry).marker(name))
    if not use_pend:
        notes.append("no pendulum marker: plane and pivot from the slider marker (lateral offset folded in)")
        P = _cloud(swing, slid)
    centroid, normal = fit_plane(P)
    frame = plane_frame(normal)
    abc = project_to_plane(P, centroid, normal)
    center, radius = fit_circle(abc[:, :2])
    u, v, n = frame
    # the pivot sits in the (pendulum) marker's plane: n-coordinate of the centroid
    pivot = centroid + center[0] * u + center[1] * v
    yaw = math.atan2(-normal[0], normal[1])
    ok = np.isfinite(abc).all(axis=1)
    radial = np.hypot(abc[ok, 0] - center[0], abc[ok, 1] - center[1]) - radius
    # out-of-plane scatter and radial scatter are both pure noise for a rigid marker
    sigmas = [float(np.std(abc[ok, 2])), float(np.std(radial))]
    return _SwingPlane(pend, slid, use_pend, pivot, normal, yaw, radius), sigmas


def _slider_offsets(swing: list[TrialEntry], plane: _SwingPlane, notes: list[str]) -> tuple[float, float, float]:
    """The slider marker's lateral and out-of-plane offsets (mm) and L (m), from the clamped slider if any."""
    slid, pivot, normal = plane.slid, plane.pivot, plane.normal
    # slider offsets: clamped slider (locked) first, else the coupled trials' means
    along_all, lat_all, out_all = [], [], []
    sources = [t for t in swing if t.kind == "locked" and slid in _trial_of(t).markers] or \
              [t for t in swing if slid in _trial_of(t).markers]
    for entry in sources:
        th = plane.theta(entry)
        q = project_to_plane(_trial_of(entry).markers[slid], pivot, normal)
        along, lat = _rod_frame(q, th)
        good = np.isfinite(along) & np.isfinite(lat)
        along_all.append(along[good])
        lat_all.append(lat[good])
        out_all.append(q[good, 2])
    if along_all:
        along = np.concatenate(along_all)
        lateral = float(np.mean(np.concatenate(lat_all)))
        out = float(np.mean(np.concatenate(out_all)))
        L_m = float(np.median(along)) / 1000.0
        if sources[0].kind != "locked":
            notes.append("no locked trial with the slider marker: L from the coupled trials' median elongation")
    else:
        lateral = out = 0.0
        L_m = float("nan")
        notes.append("no slider marker on a swinging trial: slider offsets and L not determined")
    return lateral, out, L_m


def _check_sliders_on_rod(swing: list[TrialEntry], plane: _SwingPlane, lateral: float) -> None:
    """Each swinging trial with both markers must have its slider on the pendulum's rod."""
    slid, pend, pivot, normal = plane.slid, plane.pend, plane.pivot, plane.normal
    for entry in swing:
        tr = _trial_of(entry)
        if slid not in tr.markers or pend not in tr.markers:
            continue
        q = project_to_plane(tr.markers[slid], pivot, normal)
        along, _ = _rod_frame(q, plane.theta(entry))
        q_pend = project_to_plane(tr.markers[pend], pivot, normal)
        check_slider_on_rod(entry.file, entry.kind, slid, along, q, q_pend, lateral, plane.radius)


def _encoder_alignment(rig: Rig, channel: str, swing: list[TrialEntry], plane: _SwingPlane) -> EncoderAlignment:
    """The reference channel's sign and offset against the markers' theta, and the rms between them."""
    pairs = []
    for entry in swing:
        angle = rig.encoder_angle(_trial_of(entry))
        assert angle is not None  # the rig has a reference channel
        t_enc, th_enc = angle
        th_m = plane.theta(entry)
        ok = np.isfinite(th_m)
        pairs.append((np.interp(_trial_of(entry).time_s[ok], t_enc, th_enc), th_m[ok]))
    enc = np.concatenate([p[0] for p in pairs])
    mk = np.concatenate([p[1] for p in pairs])
    sign = 1 if np.corrcoef(enc, mk)[0, 1] >= 0 else -1
    offset = float(np.mean(enc - sign * mk))
    rms = float(np.sqrt(np.mean((enc - sign * mk - offset) ** 2)))
    return EncoderAlignment(sign=sign, offset_rad=offset, rms_rad=rms, channel=channel,
                            unit=rig.encoder_unit or "rad")


def flip_theta(geometry: Geometry) -> Geometry:
    """The same marker positions with theta's sign reversed: ``u -> -u``, ``n -> -n``.

    ``e_rod(-theta)`` with ``-u`` is ``e_rod(theta)`` with ``u``, and
    ``e_perp`` and ``n`` change sign, so the lateral and out-of-plane offsets do.
    """
    yaw = math.remainder(geometry.yaw_rad + math.pi, 2 * math.pi)
    return Geometry(pivot_mm=geometry.pivot_mm, yaw_rad=yaw, pendulum_along_mm=geometry.pendulum_along_mm,
                    pendulum_out_of_plane_mm=-geometry.pendulum_out_of_plane_mm,
                    slider_lateral_mm=-geometry.slider_lateral_mm,
                    slider_out_of_plane_mm=-geometry.slider_out_of_plane_mm)


def _trial_of(entry: TrialEntry) -> Trial:
    """The entry's trial: :func:`~pendulum_rig.read_rig` reads every calibration trial (None: a log not read)."""
    if entry.trial is None:
        raise DataError(entry.file, "trial", "a trial read from its file", "a log read_rig did not read")
    return entry.trial


def measured_states(entry: TrialEntry, calib: GeometricCalibration, *, pendulum_marker: str | None,
                    slider_marker: str) -> np.ndarray:
    """States read off the markers (gaps interpolated), shape (T, n_states).

    ``locked``: ``[theta, theta_dot]``; ``slider``: ``[x, x_dot]``;
    ``coupled``: ``[theta, theta_dot, r, r_dot]`` (SI). Rates by a
    Savitzky-Golay derivative. Used to initialise shooting nodes.

    Parameters
    ----------
    entry : TrialEntry
        A calibration trial.
    calib : GeometricCalibration
    pendulum_marker : str or None, keyword-only
    slider_marker : str, keyword-only
    """
    tr = _trial_of(entry)
    t = tr.time_s
    g = calib.geometry
    pivot = np.asarray(g.pivot_mm)
    if entry.kind == "slider":
        rod = calib.rods[tr.name]
        e = np.array([math.cos(rod.yaw_rad), math.sin(rod.yaw_rad), 0.0])
        x = (tr.marker(slider_marker) - np.asarray(rod.origin_mm)) @ e / 1000.0
        x = fill_gaps(t, x)
        return np.column_stack([x, _derivative(t, x)])
    if pendulum_marker and pendulum_marker in tr.markers:
        q = project_to_plane(tr.markers[pendulum_marker], pivot, g.plane_normal)
        theta = np.arctan2(q[:, 0], -q[:, 1])
    else:
        theta = slider_angle(tr.marker(slider_marker), g, corrected=True)
    theta = fill_gaps(t, theta)
    theta_dot = _derivative(t, theta)
    if entry.kind == "locked":
        return np.column_stack([theta, theta_dot])
    q = project_to_plane(tr.marker(slider_marker), pivot, g.plane_normal)
    along, _ = _rod_frame(q, theta)
    r = fill_gaps(t, along / 1000.0)
    return np.column_stack([theta, theta_dot, r, _derivative(t, r)])
