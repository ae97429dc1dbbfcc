"""A log's reference angle as the accuracy report uses it, and a log read without its untracked markers.

The reference (the encoder channel, else the pendulum marker) is optional:
a log without one is estimated all the same. :func:`find_reference` says
which reference a log has, on how many of its frames, and, when the
reference the rig or the calibration names is there but empty (an encoder
column with no finite sample, a pendulum marker tracked in no frame) or
partly empty, the one warning line that says so::

    coupled_holdout.c3d: ENCODER: no finite sample: no accuracy against it

so that the estimate is written and the accuracy left out, never the work
thrown away at the end. :func:`read_log` reads a log whose pendulum marker
(or any marker but the slider's) is tracked in no frame: the estimators read
the slider marker alone, so such a marker is left out rather than the log
refused.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pendulum_rig import DataError, Rig, Trial, angle_in_plane, read_trial
from pendulum_rig.manifest import encoder_angle

if TYPE_CHECKING:
    from identification.result import Calibration

__all__ = ["Reference", "find_reference", "read_log", "NO_REFERENCE"]

#: What the report says when a trial has no reference at all.
NO_REFERENCE = "no reference angle (encoder or pendulum marker) in the trial"

_MARKER_FIELD = re.compile(r"^marker '(.+)'$")


@dataclass(frozen=True)
class Reference:
    """A trial's reference angle and how much of it there is.

    Attributes
    ----------
    theta_rad : ndarray, shape (T,), or None
        The reference on the trial's frames (rad, the outputs' convention),
        NaN where it is missing; None when there is none with a finite sample.
    kind : str
        ``"encoder"``, ``"pendulum marker"``, or ``""`` (none).
    name : str
        The channel's or the marker's label (``""``: none).
    n_frames, n_finite : int
        The trial's frames and those with a finite reference.
    note : str or None
        The warning line when the reference named by the rig or the
        calibration is empty or partly empty (``"<file>: ENCODER: no finite
        sample: no accuracy against it"``); None otherwise.
    """

    theta_rad: np.ndarray | None
    kind: str
    name: str
    n_frames: int
    n_finite: int
    note: str | None = None

    @property
    def usable(self) -> bool:
        """A reference with at least one finite frame (what an accuracy report needs)."""
        return self.theta_rad is not None and self.n_finite > 0

    @property
    def reason(self) -> str:
        """Why there is no accuracy, in words (the note, or that the trial has no reference)."""
        return self.note if self.note is not None and not self.usable else NO_REFERENCE


def _source(trial: Trial) -> str:
    return str(trial.source) if trial.source else trial.name


def _pendulum(trial: Trial, calibration: Calibration, pend: str) -> np.ndarray:
    g = calibration.geometry
    theta = angle_in_plane(trial.marker(pend), np.asarray(g.pivot_mm), g.plane_normal)
    return np.asarray(theta + calibration.theta_offset_rad, dtype=float)


def find_reference(trial: Trial, calibration: Calibration, *, rig: Rig | None = None,
                   missing_markers: Sequence[str] = ()) -> Reference:
    """The independent angle of a trial on its frames, in the outputs' convention, and how much of it there is.

    The reference channel (the rig manifest's ``[reference]``, else the one
    recorded in the calibration) as it reads, since every estimate is in its
    convention; else (or when that channel has no finite sample) the angle of
    the pendulum marker about the calibrated pivot, shifted by the
    calibration's theta offset.

    Parameters
    ----------
    trial : Trial
    calibration : identification.Calibration
    rig : Rig, optional, keyword-only
        For the reference channel's name and unit, and the pendulum marker's label.
    missing_markers : sequence of str, optional, keyword-only
        Markers the trial was read without, tracked in no frame
        (:func:`read_log`): the pendulum marker among them is named in the note.

    Returns
    -------
    Reference
        ``usable`` False (and a ``note`` naming the file and the channel or
        marker) when the named reference is empty.
    """
    n = trial.n_frames
    src = _source(trial)
    channel, unit = None, "rad"
    if rig is not None and rig.encoder_channel:
        channel, unit = rig.encoder_channel, rig.encoder_unit or "rad"
    elif calibration.encoder is not None and calibration.encoder.channel:
        channel, unit = calibration.encoder.channel, calibration.encoder.unit
    pend = calibration.markers.get("pendulum") or (rig.pendulum_marker if rig is not None else None)
    empty_channel = None
    if channel is not None and channel in trial.analog_names:
        t_enc, enc = encoder_angle(trial, channel, unit)
        ok = np.isfinite(enc)
        # interpolated onto the frames: a frame next to a missing sample is missing too
        theta = np.interp(trial.time_s, t_enc, enc) if ok.any() else np.full(n, np.nan)
        k = int(np.isfinite(theta).sum())
        if k == n:
            return Reference(theta, "encoder", channel, n, k)
        if k > 0:
            return Reference(theta, "encoder", channel, n, k,
                             note=f"{src}: {channel}: {n - k} of {n} frames without a finite sample: the accuracy "
                                  f"is over the {k} it has")
        empty_channel = channel
    if pend and pend in trial.marker_names:
        theta = _pendulum(trial, calibration, pend)
        note = None if empty_channel is None else (f"{src}: {empty_channel}: no finite sample: no accuracy against "
                                                   f"it (the accuracy is against the pendulum marker {pend!r})")
        return Reference(theta, "pendulum marker", pend, n, int(np.isfinite(theta).sum()), note=note)
    if empty_channel is not None:
        nor = f" (nor against the pendulum marker {pend!r}: tracked in no frame)" if pend in missing_markers else ""
        return Reference(None, "encoder", empty_channel, n, 0,
                         note=f"{src}: {empty_channel}: no finite sample: no accuracy against it{nor}")
    if pend and pend in missing_markers:
        return Reference(None, "pendulum marker", pend, n, 0,
                         note=f"{src}: {pend}: tracked in no frame: no accuracy against it")
    return Reference(None, "", "", n, 0)


def _untracked_marker(exc: DataError) -> tuple[str, bool] | None:
    """``(marker, untracked)`` when `exc` refuses a marker tracked in no frame (True) or not in the file (False)."""
    m = _MARKER_FIELD.match(exc.field)
    if m is None:
        return None
    if exc.found.endswith("frames missing"):
        return m.group(1), True
    if exc.found == "no such marker":
        return m.group(1), False
    return None


def read_log(path: str | Path, *, slider: str | None, pendulum: str | None = None,
             length_unit: str | None = None, markers: Sequence[str] | None = None,
             analogs: Sequence[str] | None = None) -> tuple[Trial, tuple[str, ...]]:
    """Read a log to estimate; a marker other than the slider's that no frame tracks is left out.

    :class:`~pendulum_rig.Trial` refuses a marker missing in every frame;
    the estimators read the slider marker alone (and the report the
    pendulum marker, when it is the reference), so such a marker costs the
    log nothing but, when it is the pendulum marker, its reference.

    Parameters
    ----------
    path : str or Path
    slider : str or None, keyword-only
        The slider marker's label (None: not known yet; then nothing is left out).
    pendulum : str, optional, keyword-only
        The pendulum marker's label (kept when it is tracked).
    length_unit : str, optional, keyword-only
        As :func:`pendulum_rig.read_trial`.
    markers, analogs : sequence of str, optional, keyword-only
        The columns to read, as :func:`pendulum_rig.read_trial` (default all;
        :func:`mhe.estimate.read_log` names the few a wide CSV's estimate uses).

    Returns
    -------
    (Trial, tuple of str)
        The trial and the markers left out because no frame tracks them.

    Raises
    ------
    DataError
        As :func:`pendulum_rig.read_trial` (the slider marker untracked included).
    """
    picked = None if markers is None else list(markers)
    untracked: list[str] = []
    while True:
        try:
            return (read_trial(path, length_unit=length_unit, markers=picked,
                               analogs=None if analogs is None else list(analogs)), tuple(untracked))
        except DataError as exc:
            found = _untracked_marker(exc)
            if slider is None or found is None or found[0] == slider or picked == [slider]:
                raise
            name, no_frame = found
            if no_frame:
                untracked.append(name)
            elif picked is None:        # not in the file at all: a reader never says so unasked
                raise
            # first the slider and the pendulum marker, then (the pendulum marker refused too) the slider alone
            picked = [slider] + ([pendulum] if picked is None and pendulum and pendulum != name else [])
