"""The part of :func:`pendulum_rig.trial.read_c3d` that runs ezc3d, in a child process.

It imports only numpy and ezc3d (never the package around it), so that where
the child is a new interpreter (``"spawn"``, see :mod:`pendulum_rig._isolated`)
starting it costs an interpreter start-up and those two imports, not the
package's (CasADi, about 1.5 s). It returns plain numbers, strings and arrays:
what the parent needs from the file, nothing of ezc3d's objects.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_GROUPS = ("POINT", "ANALOG")


def read(path: str) -> dict[str, Any]:
    """Read a C3D file with ezc3d.

    Parameters
    ----------
    path : str

    Returns
    -------
    dict
        ``points`` (4, n_points, n_frames), ``residuals`` (1, n_points,
        n_frames), ``analogs`` (1, n_channels, n_samples), ``first_frame``
        (zero-based), ``frame_rate`` and ``analog_frame_rate`` (header, Hz),
        ``parameters`` (the POINT and ANALOG groups as ``{name: {"value": ...}}``);
        or ``error`` (a message) and ``stage`` (``"read"`` when ezc3d refused
        the file, ``"structure"`` when what it returned lacks a part).
    """
    import ezc3d

    try:
        c = ezc3d.c3d(path)
    except Exception as e:  # ezc3d raises OSError, RuntimeError, ValueError... for bad files
        return {"error": f"{type(e).__name__}: {e}".strip(), "stage": "read"}
    try:
        params = c["parameters"]
        groups = {
            g: {k: {"value": v["value"]} for k, v in params[g].items() if isinstance(v, dict) and "value" in v}
            for g in _GROUPS
            if g in params
        }
        return {
            "points": np.asarray(c["data"]["points"], dtype=float),
            "residuals": np.asarray(c["data"]["meta_points"]["residuals"], dtype=float),
            "analogs": np.asarray(c["data"]["analogs"], dtype=float),
            "first_frame": int(c["header"]["points"]["first_frame"]),
            "frame_rate": float(c["header"]["points"]["frame_rate"]),
            "analog_frame_rate": float(c["header"]["analogs"]["frame_rate"]),
            "parameters": groups,
        }
    except (KeyError, IndexError, TypeError, ValueError) as e:
        return {"error": f"{type(e).__name__}: {e}", "stage": "structure"}
