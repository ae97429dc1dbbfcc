"""What the trial file formats share: length units, the input file's checks, marker picks, and
the frame grid and analog layout of the formats that store frame numbers (C3D, Nexus CSV).

The readers and writers (:mod:`pendulum_rig.c3d`, :mod:`pendulum_rig.csvfiles`,
:mod:`pendulum_rig.nexus`, :mod:`pendulum_rig.trc`, :mod:`pendulum_rig._textcells`) import these;
this module imports no reader (:mod:`pendulum_rig.trial` re-exports :data:`LENGTH_UNITS` and
:data:`GRID_TOLERANCE`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ._trial_type import Trial, _fmt_s
from .errors import DataError, name_list
from .paths import input_file_problem

__all__ = ["LENGTH_UNITS", "GRID_TOLERANCE"]

#: Length units understood in files and in ``length_unit`` arguments, with the
#: factor that converts them to millimetres.
LENGTH_UNITS: dict[str, float] = {"mm": 1.0, "m": 1000.0}

#: How far (in sample periods) a time may be off the uniform grid
#: ``first/rate + k/rate`` and still be written to a format that stores frame
#: numbers instead of times (C3D, Nexus CSV). Large enough to accept times that
#: were printed with 4 decimals at 200 Hz (an error of 1 % of a period), small
#: enough that a genuinely irregular time base is refused, not silently snapped.
GRID_TOLERANCE = 0.05

_NEXUS_SECTIONS = ("Trajectories", "Devices")
_C3D_MAX_FRAME = 65535  # frame numbers are 16-bit unsigned in the C3D header


def _check_length_unit(length_unit: str | None, file: Path | str | None, *, allow_none: bool = True) -> None:
    if length_unit is None and allow_none:
        return
    if length_unit not in LENGTH_UNITS:
        raise DataError(file, "length_unit", _unit_choices(), repr(length_unit))


def _unit_choices() -> str:
    return " or ".join(repr(u) for u in LENGTH_UNITS)


def _strip_subject(label: str) -> str:
    """``"Subject:PEND"`` -> ``"PEND"`` (Vicon prefixes markers with the subject)."""
    return label.rpartition(":")[2].strip()


def _check_readable(p: Path) -> int:
    """Raise DataError unless `p` is an existing, readable, non-empty regular file (a FIFO or a
    device is named, never opened: :func:`~pendulum_rig.paths.input_file_problem`); return its size."""
    problem = input_file_problem(p)
    if problem is not None:
        raise DataError(p, "file", "an existing file" if problem == "no such file" else "a readable file", problem)
    st = p.stat()
    if st.st_size == 0:
        raise DataError(p, "file", "a non-empty file", "an empty file (0 bytes)")
    return st.st_size


_V = TypeVar("_V")


def _pick_markers(
    found: dict[str, _V], wanted: Sequence[str] | None, file: Path
) -> dict[str, _V]:
    if wanted is None:
        return found
    if isinstance(wanted, str):  # a lone name is a sequence of characters; help the caller
        wanted = [wanted]
    out: dict[str, _V] = {}
    for key in wanted:
        if key not in found:
            raise DataError(file, f"marker {key!r}", f"one of the markers {name_list(found)}", "no such marker")
        out[key] = found[key]
    return out


def _add_unique(store: dict[str, Any], key: str, value: Any, file: Path, kind: str, original: str) -> None:
    if key in store:
        raise DataError(file, f"{kind} {key!r}", f"unique {kind} names", f"{original!r} repeats the name {key!r}")
    store[key] = value

# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def _frame_grid(trial: Trial, p: Path, fmt: str) -> int:
    """The zero-based frame number of ``time_s[0]``; DataError off the grid.

    Formats that store frame numbers (C3D, Nexus) can only hold
    ``time_s = (first + k) / rate_hz``.
    """
    rate, t = trial.rate_hz, trial.time_s
    f = t[0] * rate
    first = int(round(f))
    if first < 0 or abs(f - first) > GRID_TOLERANCE:
        raise DataError(
            p,
            "time_s",
            f"time_s[0] a non-negative multiple of 1/rate_hz = {1 / rate:.6g} s ({fmt} stores frame numbers, "
            "not times)",
            _fmt_s(t[0]),
        )
    off = np.abs(t * rate - (first + np.arange(t.size)))
    i = int(np.argmax(off))
    if off[i] > GRID_TOLERANCE:
        raise DataError(
            p,
            "time_s",
            f"uniform sampling at rate_hz = {rate:g} Hz ({fmt} has one frame rate)",
            f"frame {i} at {_fmt_s(t[i])}, {off[i]:.3g} frame periods off the grid",
        )
    return first


def _analog_layout(trial: Trial, p: Path, fmt: str) -> int:
    """Analog samples per marker frame; DataError unless the layout fits `fmt`.

    C3D and Nexus store a whole number of analog samples in every marker
    frame, starting with the frame.
    """
    rate, arate = trial.rate_hz, trial.analog_rate_hz
    if arate is None:  # Trial fills it in when there are analogs; kept for direct callers
        raise DataError(p, "analog_rate_hz", "a rate for the analog channels", "none")
    ratio = arate / rate
    per = int(round(ratio))
    if per < 1 or abs(ratio - per) > 1e-6 * ratio:
        raise DataError(
            p,
            "analog_rate_hz",
            f"an integer multiple of the marker rate {rate:g} Hz ({fmt} stores a whole number of analog samples "
            "per frame)",
            f"{arate:g} Hz ({ratio:.6g} times the marker rate)",
        )
    n = trial.n_frames * per
    if trial.analog_time_s.size != n:
        raise DataError(
            p, "analog_time_s", f"{n} samples ({per} per frame x {trial.n_frames} frames)",
            f"{trial.analog_time_s.size}"
        )
    off = np.abs((trial.analog_time_s - trial.time_s[0]) * arate - np.arange(n))
    i = int(np.argmax(off))
    if off[i] > GRID_TOLERANCE:
        raise DataError(
            p,
            "analog_time_s",
            f"samples every 1/{arate:g} s from the first marker frame",
            f"sample {i} at {_fmt_s(trial.analog_time_s[i])}",
        )
    return per
