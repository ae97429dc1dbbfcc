"""One recorded trial of the rig: marker trajectories and analog channels.

A :class:`Trial` holds what the camera system recorded: marker positions in
millimetres (NaN where a marker was not tracked) on the marker frame times, and
any analog channels (an encoder, a load cell) on their own sample times. It is
immutable and validated on construction, so that code downstream can rely on
strictly increasing times and ``(T, 3)`` marker arrays without checking again.

Files
-----
:func:`read_trial` chooses the reader by suffix:

``.c3d``
    Read with ezc3d, in a child process, after a check of the file's
    structure (:func:`read_c3d`, :mod:`pendulum_rig._c3d_layout`).
``.csv``
    Either the *tidy* layout this package writes, or a *Vicon Nexus* CSV
    export; told apart by the first line (:func:`read_csv`).

The tidy CSV layout is one header line and one row per marker frame::

    time_s,PEND_x,PEND_y,PEND_z,SLIDER_x,SLIDER_y,SLIDER_z,ENCODER
    0.0,12.3456,-4.5,1002.25,,,,0.013
    0.01,12.4011,-4.5,1002.19,100.5,3.25,998.0,0.014

``time_s`` first (seconds), then ``<MARKER>_x``, ``<MARKER>_y``,
``<MARKER>_z`` for each marker (in the length unit of the file, millimetres
unless told otherwise: the layout has no unit line), then any other column is an
analog channel sampled at the marker times. An empty cell is a missing sample.

Writers (:func:`write_c3d`, :func:`write_csv`, :func:`write_nexus_csv`) write
atomically (:mod:`pendulum_rig.atomic`): a failed or interrupted write leaves
no file, or the previous file untouched, at the target path.

The :class:`Trial` type is :mod:`pendulum_rig._trial_type`'s, the helpers the formats share
:mod:`pendulum_rig._formats`'s; this module, above the readers, re-exports them with every
reader and writer.

All bad input raises :class:`~pendulum_rig.errors.DataError` naming the file,
the field (column, marker, parameter or line) and what was expected.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from ._formats import GRID_TOLERANCE as GRID_TOLERANCE  # (re-exported: the formats' grid tolerance)
from ._formats import LENGTH_UNITS, _check_length_unit
from ._trial_type import Trial
from .c3d import read_c3d, write_c3d
from .csvfiles import read_csv, write_csv
from .errors import DataError
from .nexus import write_nexus_csv
from .trc import read_trc

__all__ = ["LENGTH_UNITS", "Trial", "read_trial", "read_c3d", "read_csv", "write_c3d", "write_csv", "write_nexus_csv"]

# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def read_trial(
    path: str | os.PathLike[str],
    *,
    length_unit: str | None = None,
    markers: Sequence[str] | None = None,
    analogs: Sequence[str] | None = None,
) -> Trial:
    """Read a trial from a C3D, CSV or TRC file, chosen by suffix.

    Parameters
    ----------
    path : str or PathLike
        A ``.c3d`` file (:func:`read_c3d`), a ``.csv`` file, tidy or Vicon
        Nexus export (:func:`read_csv`), or an OpenSim ``.trc`` marker file
        (:func:`pendulum_rig.trc.read_trc`). The suffix is case-insensitive.
    length_unit : {"mm", "m"}, optional
        The length unit of the file when the file does not say: tidy CSV
        (default ``"mm"``), or a C3D file without ``POINT:UNITS``. When the
        file does say (C3D ``POINT:UNITS``, the Nexus units line), the file
        decides and a different `length_unit` is an error.
    markers : sequence of str, optional
        Read only these markers (after removing ``Subject:`` prefixes). Real
        C3D files often carry labels that are never tracked in a trial; those
        would otherwise fail validation (a marker missing in every frame).
    analogs : sequence of str, optional
        Read only these analog channels (``()``: none). A tidy CSV wider than
        :data:`pendulum_rig.csvfiles.MAX_COLUMNS` is read only so, by name.

    Returns
    -------
    Trial
        Markers in millimetres.

    Raises
    ------
    DataError
        Missing, empty, truncated or malformed file; unknown suffix or unit.
    """
    p = Path(path)
    _check_length_unit(length_unit, p)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return read_csv(p, length_unit=length_unit, markers=markers, analogs=analogs)
    if suffix == ".c3d":
        trial = read_c3d(p, length_unit=length_unit, markers=markers)
    elif suffix == ".trc":
        trial = read_trc(p, length_unit=length_unit, markers=markers)
    else:
        raise DataError(p, "file suffix", "'.c3d', '.csv' or '.trc'", repr(p.suffix) if p.suffix else "no suffix")
    return trial if analogs is None else trial.select(analogs=analogs)
