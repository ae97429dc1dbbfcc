"""The sample rig that ships with the package: a small synthetic rig with known parameters.

``data/sample`` of the repository (made by ``pendulum-mhe simulate --preset
paper --out data/sample --formats c3d``) is installed as the package data
``pendulum_rig/sample_data`` of the wheel, so ``pendulum-mhe demo`` runs from
any folder after ``pip install``. :func:`sample_path` finds it through
:mod:`importlib.resources` in an installed copy; in a source checkout (the
package imported from the repository, or installed in editable mode, where
setuptools does not map package data kept outside the package's folder) it is
the repository's ``data/sample``.

Examples
--------
>>> sample_path("rig.toml").name
'rig.toml'
>>> sorted(p.name for p in sample_dir().glob("*.c3d"))[:2]
['coupled_decay.c3d', 'coupled_holdout.c3d']
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from .errors import DataError

__all__ = ["sample_path", "sample_dir", "SAMPLE_FILES"]

#: What the sample holds: the manifest and its three calibration trials, the held-out
#: trial the demo estimates, and the truth (parameters and the true states).
SAMPLE_FILES = ("rig.toml", "locked_decay.c3d", "slider_decay.c3d", "coupled_decay.c3d", "coupled_holdout.c3d",
                "truth.json")


def _sample_dir() -> Path:
    try:
        root = importlib.resources.files("pendulum_rig.sample_data")
    except ModuleNotFoundError:   # a source checkout: the repository's data/sample
        return Path(__file__).resolve().parents[1] / "data" / "sample"
    # a folder of data without __init__.py is a namespace package: its root is a MultiplexedPath,
    # its files are files on disk
    manifest = root.joinpath("rig.toml")
    if not isinstance(manifest, Path):   # a zipped install: files that ezc3d cannot open by name
        raise DataError(str(root), "sample data", "the installed sample rig as files on disk",
                        f"a {type(manifest).__name__} (install the wheel unzipped, as pip does)")
    return manifest.parent


def sample_dir() -> Path:
    """The sample rig's folder (an existing folder on disk).

    Raises
    ------
    DataError
        The sample is not installed.
    """
    return sample_path("")


def sample_path(name: str) -> Path:
    """One file of the sample rig.

    Parameters
    ----------
    name : str
        A file of the sample (``"rig.toml"``, ``"coupled_holdout.c3d"``,
        ``"truth/coupled_holdout_states.csv.gz"``); ``""`` is the folder.

    Returns
    -------
    Path
        An existing file (or folder).

    Raises
    ------
    DataError
        The sample is not installed, or has no such file.
    """
    folder = _sample_dir()
    path = folder / name if name else folder
    if not path.exists():
        raise DataError(path, "sample data", f"a file of the sample rig ({', '.join(SAMPLE_FILES)})",
                        "no such file (is the package installed from a complete wheel?)")
    return path
