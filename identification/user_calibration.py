"""A user model's calibration on disk (issue 24, step D): what ``pendulum-mhe identify`` writes for a user rig.

:class:`UserCalibration` holds what :func:`identification.fit_user` found for
a :class:`~pendulum_rig.user_manifest.UserRig` and the model it was found for
(the model file, its SHA-256, the model's name in it); :meth:`UserCalibration.write_json`
writes it atomically and :func:`read_user_calibration` reads it back, validated.

The file says ``"kind": "user"`` and ``"schema": "pendulum-mhe/user-calibration/1"``,
(the optional ``process_q`` and ``process_q_rule``, :func:`identification.user_process_noise`,
were added without a new version: a file without them reads as a calibration without a level),
so that the built-in rig's ``calibration.json`` (:func:`identification.read_calibration`)
and this one are never taken for each other: each reader refuses the other's
with one line naming the reader to use.

The model file is written relative to the JSON's folder (absolute when it is on
another drive) and its SHA-256 is checked on reading: **a different model file is
an error**, not a warning. The parameters mean something only for the equations
they were fitted in; an edited file (a spring's constant moved into the kinetic
energy, a marker moved) can keep every parameter name and silently change what
the values mean, and nothing downstream could tell. Re-running ``identify`` is
cheap; a wrong estimate is not. ``check_model=False`` reads the file without
the check (to look at an old calibration).

Example::

    rig = read_user_rig("wobble/rig.toml")
    fit = fit_user(rig.model, user_trials(rig))
    cal = UserCalibration.from_fit(fit, rig, eps=1e-3)
    cal.write_json("wobble/calibration.json")
    read_user_calibration("wobble/calibration.json").parameters["k"]
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.errors import DataError, name_list
from pendulum_rig.paths import input_file_problem
from pendulum_rig.user_manifest import UserRig, UserTrialEntry

from .user_fit import UserFit, UserTrial

__all__ = ["USER_SCHEMA", "UserCalibration", "read_user_calibration", "user_trial", "user_trials", "file_sha256"]

#: The version of the keys and their meaning that this code writes and reads.
USER_SCHEMA_VERSION = 1
USER_SCHEMA = f"pendulum-mhe/user-calibration/{USER_SCHEMA_VERSION}"
#: Largest file read, bytes (the rig calibration's bound: a user calibration is a few KB).
_MAX_BYTES = 16 * 1024 * 1024
_KEYS = ("schema", "kind", "rig", "model", "model_file", "model_sha256", "model_object", "parameters", "units",
         "fitted", "std", "interval_95", "covariance", "marker_sigma_mm", "status", "success", "warnings",
         "substeps", "eps", "trials")
#: Optional keys (a calibration written before the process-noise search has neither: no level, same schema).
_OPTIONAL = ("process_q", "process_q_rule")


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 (hex) of a file's bytes.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str
    """
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def user_trial(rig: UserRig, entry: UserTrialEntry) -> UserTrial:
    """One trial of a user-model rig as the fit takes it (its markers, its known inputs at the frames).

    Parameters
    ----------
    rig : UserRig
    entry : UserTrialEntry
        One of ``rig.trials``.

    Returns
    -------
    UserTrial
    """
    return UserTrial(**rig.user_trial_fields(entry))


def user_trials(rig: UserRig) -> list[UserTrial]:
    """The rig's calibration trials as the fit takes them (:func:`user_trial`).

    Parameters
    ----------
    rig : UserRig

    Returns
    -------
    list of UserTrial
    """
    return [user_trial(rig, e) for e in rig.calibration_trials]


@dataclass(frozen=True, eq=False)
class UserCalibration:
    """A user model's calibration: the fit's values and uncertainty, and the model it is for.

    Parameters
    ----------
    rig : str, keyword-only
        The rig's name.
    model : str, keyword-only
        The model's name.
    model_file : Path, keyword-only
        The model file (absolute, or as the reader resolved it).
    model_sha256 : str, keyword-only
        Its bytes' SHA-256.
    model_object : str, keyword-only
        The model's name in its file.
    parameters : dict of str to float, keyword-only
        Every parameter (the fixed ones at their guesses).
    units : dict of str to str, keyword-only
    fitted : tuple of str, keyword-only
        The parameters the fit estimated.
    std, interval_95 : dict, keyword-only
        Of the fitted parameters (NaN where unknown).
    covariance : (tuple of str, ndarray), keyword-only
        The fitted parameters' names and covariance.
    marker_sigma_mm : dict of str to float, keyword-only
        Per output coordinate.
    status : str, keyword-only
        The fit's status line.
    warnings : tuple of str, keyword-only
    substeps : int, keyword-only
        RK4 sub-steps per sample of the fit.
    eps : float, keyword-only
        The friction smoothing of its last stage.
    trials : tuple of str, keyword-only
        The calibration trials' names.
    process_q : dict of str to float or None, default None, keyword-only
        The process-noise spectral density per coordinate (the coordinate's unit s^-1.5,
        :func:`identification.user_process_noise`); None: not chosen.
    process_q_rule : str, default "", keyword-only
        How it was chosen.
    """

    _: KW_ONLY
    rig: str
    model: str
    model_file: Path
    model_sha256: str
    model_object: str
    parameters: dict[str, float]
    units: dict[str, str]
    fitted: tuple[str, ...]
    std: dict[str, float]
    interval_95: dict[str, tuple[float, float]]
    covariance: tuple[tuple[str, ...], np.ndarray]
    marker_sigma_mm: dict[str, float]
    status: str
    warnings: tuple[str, ...]
    substeps: int
    eps: float
    trials: tuple[str, ...]
    process_q: dict[str, float] | None = None
    process_q_rule: str = ""

    @classmethod
    def from_fit(cls, fit: UserFit, rig: UserRig, *, eps: float) -> "UserCalibration":
        """The calibration of a successful :func:`identification.fit_user` on `rig`.

        Parameters
        ----------
        fit : UserFit
        rig : UserRig
            The rig the fit was over (its model file is hashed now).
        eps : float, keyword-only
            The smoothing of the fit's last stage (``UserFitOptions.eps_schedule[-1]``).

        Returns
        -------
        UserCalibration
        """
        names, cov = fit.covariance
        return cls(rig=rig.name, model=fit.model, model_file=Path(os.path.abspath(rig.model_file)),
                   model_sha256=file_sha256(rig.model_file), model_object=rig.model_object,
                   parameters=dict(fit.parameters), units=dict(fit.units), fitted=tuple(names), std=dict(fit.std),
                   interval_95=dict(fit.interval_95), covariance=(tuple(names), np.array(cov, dtype=float)),
                   marker_sigma_mm=dict(fit.marker_sigma_mm), status=str(fit.status), warnings=tuple(fit.warnings),
                   substeps=int(fit.substeps), eps=float(eps), trials=tuple(fit.trial_states))

    def to_dict(self, folder: str | os.PathLike[str] | None = None) -> dict[str, Any]:
        """The JSON object (NaN as null), the model file relative to `folder` when given and possible.

        Parameters
        ----------
        folder : str or Path, optional
            The JSON's folder.

        Returns
        -------
        dict
        """
        file = str(self.model_file)
        if folder is not None:
            try:
                file = os.path.relpath(os.path.abspath(self.model_file), os.path.abspath(folder))
            except ValueError:        # another drive (Windows): absolute
                file = os.path.abspath(self.model_file)
        names, cov = self.covariance
        return cast(dict[str, Any], _clean({
            "schema": USER_SCHEMA, "kind": "user", "rig": self.rig, "model": self.model, "model_file": file,
            "model_sha256": self.model_sha256, "model_object": self.model_object, "parameters": self.parameters,
            "units": self.units, "fitted": list(self.fitted), "std": self.std,
            "interval_95": {k: list(v) for k, v in self.interval_95.items()},
            "covariance": {"names": list(names), "matrix": np.asarray(cov, dtype=float).tolist()},
            "marker_sigma_mm": self.marker_sigma_mm, "status": self.status, "success": True,
            "warnings": list(self.warnings), "substeps": self.substeps, "eps": self.eps, "trials": list(self.trials),
            "process_q": self.process_q, "process_q_rule": self.process_q_rule}))

    def write_json(self, path: str | os.PathLike[str]) -> Path:
        """Write the calibration atomically (a temporary file, then renamed over `path`).

        Parameters
        ----------
        path : str or Path
            The JSON file; the model file is written relative to its folder.

        Returns
        -------
        Path
        """
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_dict(path.parent), indent=2, allow_nan=False) + "\n")
        return path


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _load(path: Path) -> dict[str, Any]:
    problem = input_file_problem(path)
    if problem is not None:
        raise DataError(path, "file", "an existing user calibration (.json)", problem)
    size = path.stat().st_size
    if size > _MAX_BYTES:
        raise DataError(path, "file", f"a calibration of at most {_MAX_BYTES // 2**20} MiB", f"{size:,} bytes")
    try:
        d = json.loads(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise DataError(path, "file", "UTF-8 text", str(exc).splitlines()[0]) from None
    except (ValueError, RecursionError) as exc:
        raise DataError(path, "file", "valid JSON", str(exc).splitlines()[0]) from None
    if not isinstance(d, dict):
        raise DataError(path, "file", "a JSON object of calibration fields", type(d).__name__)
    if d.get("kind") != "user":
        found = ("a calibration of the built-in rig (no 'kind': 'user'): read it with "
                 "identification.read_calibration" if "kind" not in d else repr(d.get("kind")))
        raise DataError(path, "kind", "'user' (a user model's calibration, `pendulum-mhe identify` on a user-model "
                        "rig)", found)
    if d.get("schema") != USER_SCHEMA:
        raise DataError(path, "schema", repr(USER_SCHEMA), repr(d.get("schema")))
    unknown = [k for k in d if k not in _KEYS + _OPTIONAL]
    if unknown:
        raise DataError(path, name_list(unknown), f"only the keys {name_list(_KEYS, limit=30)}", "unknown keys")
    missing = [k for k in _KEYS if k not in d]
    if missing:
        raise DataError(path, missing[0], "a user calibration field", "missing")
    return d


def _num(path: Path, x: Any, field: str, *, nullable: bool = False) -> float:
    if x is None and nullable:
        return math.nan
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise DataError(path, field, "a finite number" + (" or null" if nullable else ""), repr(x))
    return float(x)


def _table(path: Path, x: Any, field: str) -> dict[str, Any]:
    if not isinstance(x, dict):
        raise DataError(path, field, "a table", type(x).__name__)
    return x


def _text(path: Path, x: Any, field: str) -> str:
    if not isinstance(x, str):
        raise DataError(path, field, "a string", repr(x))
    return x


def _model_file(path: Path, d: dict[str, Any], check_model: bool) -> Path:
    file = Path(_text(path, d["model_file"], "model_file"))
    file = file if file.is_absolute() else Path(os.path.normpath(path.parent / file))   # "../x" resolved
    digest = _text(path, d["model_sha256"], "model_sha256")
    if check_model:
        problem = input_file_problem(file)
        if problem is not None:
            raise DataError(path, "model_file", "the model file the calibration was fitted for", f"{problem}: {file}")
        if file_sha256(file) != digest:
            raise DataError(path, "model_sha256", f"the model file as fitted (sha256 {digest[:12]}...)",
                            f"{file} changed since (sha256 {file_sha256(file)[:12]}...): run identify again")
    return file


def read_user_calibration(path: str | os.PathLike[str], *, check_model: bool = True) -> UserCalibration:
    """Read a user model's calibration JSON, validated.

    Parameters
    ----------
    path : str or Path
    check_model : bool, default True, keyword-only
        Check that the model file exists and has the SHA-256 it was fitted with (see the module's docstring).

    Returns
    -------
    UserCalibration
        ``model_file`` resolved against the JSON's folder.

    Raises
    ------
    DataError
        One line naming the file and the field: not a file, too large, not JSON, a calibration of the
        built-in rig (``kind``), another schema version, an unknown or missing key, a bad value, a failed
        fit, a model file missing or changed (with `check_model`).
    """
    path = Path(path)
    d = _load(path)
    if d["success"] is not True:
        raise DataError(path, "success", "a successful fit", repr(d["success"]))
    params = {k: _num(path, v, f"parameters.{k}") for k, v in _table(path, d["parameters"], "parameters").items()}
    fitted = tuple(_text(path, n, "fitted") for n in (d["fitted"] if isinstance(d["fitted"], list) else [None]))
    for n in fitted:
        if n not in params:
            raise DataError(path, "fitted", f"names of parameters ({name_list(params)})", repr(n))
    std = {k: _num(path, v, f"std.{k}", nullable=True) for k, v in _table(path, d["std"], "std").items()}
    iv = {}
    for k, v in _table(path, d["interval_95"], "interval_95").items():
        if not (isinstance(v, list) and len(v) == 2):
            raise DataError(path, f"interval_95.{k}", "[low, high]", repr(v))
        iv[k] = (_num(path, v[0], f"interval_95.{k}", nullable=True), _num(path, v[1], f"interval_95.{k}",
                                                                           nullable=True))
    for field, table in (("std", std), ("interval_95", iv)):
        if set(table) != set(fitted):
            raise DataError(path, field, f"one entry per fitted parameter ({name_list(fitted)})",
                            name_list(table) or "none")
    cov = _table(path, d["covariance"], "covariance")
    names = tuple(cov.get("names") or ())
    try:
        matrix = np.array([[np.nan if x is None else x for x in row] for row in cov.get("matrix", [])], dtype=float)
    except (TypeError, ValueError):
        raise DataError(path, "covariance.matrix", "a matrix of numbers", "other values") from None
    if names != fitted or matrix.shape != (len(fitted),) * 2 and not (len(fitted) == 0 and matrix.size == 0):
        raise DataError(path, "covariance", f"the fitted parameters' ({len(fitted)}) square matrix",
                        f"names {list(names)}, shape {matrix.shape}")
    matrix = matrix.reshape(len(fitted), len(fitted))
    matrix.flags.writeable = False
    substeps = d["substeps"]
    if type(substeps) is not int or substeps < 1:
        raise DataError(path, "substeps", "a positive integer", repr(substeps))
    process_q = None
    if d.get("process_q") is not None:
        process_q = {k: _num(path, v, f"process_q.{k}") for k, v in _table(path, d["process_q"], "process_q").items()}
        if any(v <= 0 for v in process_q.values()):
            raise DataError(path, "process_q", "positive spectral densities", repr(d["process_q"]))
    return UserCalibration(
        rig=_text(path, d["rig"], "rig"), model=_text(path, d["model"], "model"),
        model_file=_model_file(path, d, check_model), model_sha256=d["model_sha256"],
        model_object=_text(path, d["model_object"], "model_object"), parameters=params,
        units={k: _text(path, v, f"units.{k}") for k, v in _table(path, d["units"], "units").items()},
        fitted=fitted, std=std, interval_95=iv, covariance=(names, matrix),
        marker_sigma_mm={k: _num(path, v, f"marker_sigma_mm.{k}")
                         for k, v in _table(path, d["marker_sigma_mm"], "marker_sigma_mm").items()},
        status=_text(path, d["status"], "status"),
        warnings=tuple(_text(path, w, "warnings") for w in (d["warnings"] if isinstance(d["warnings"], list)
                                                            else [None])),
        substeps=substeps, eps=_num(path, d["eps"], "eps"),
        trials=tuple(_text(path, t, "trials") for t in (d["trials"] if isinstance(d["trials"], list) else [None])),
        process_q=process_q, process_q_rule=_text(path, d.get("process_q_rule", ""), "process_q_rule"))
