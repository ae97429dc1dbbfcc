"""A user-model rig on disk (issue 24, step D): a manifest naming a model file and its trials.

A rig manifest (TOML) with a ``[model]`` table is a user-model rig: its
mechanical system is a :class:`~pendulum_rig.usermodel.UserModel` in a Python
file (:func:`~pendulum_rig.usermodel.load_model`), its trials are recordings of
the model's markers. Schema (exactly these keys; anything else is an error)::

    name = "wobble"
    [model]
    file = "wobble.py"        # relative to the manifest
    object = "MODEL"          # the model's name in the file (default MODEL)
    [[trial]]
    file = "calibration_1.c3d"
    kind = "calibration"      # calibration (any motion: the joint fit) | log (to estimate)
    [[trial]]
    file = "drive.csv"
    kind = "calibration"
    inputs = { base = "shaker_mm" }   # model input -> a CSV column or a C3D analog channel of the trial
    input_scale = { base = 0.001 }    # optional factor to the model's unit (default 1)

Every trial must carry every marker of the model; a model with known inputs
needs, in every calibration trial, a mapping of each input to a channel of
that trial (a log may leave them out: the estimators do not take inputs yet).
:func:`user_trial` turns an entry into the :class:`UserTrial`'s pieces the fit
takes: the markers and the known inputs ``[u, u_dot, u_ddot]`` at the marker
frames (:func:`input_signals`). :func:`manifest_kind` tells the two kinds of
manifest apart, for the commands.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
from scipy.signal import savgol_filter

from .errors import DataError, name_list
from .paths import input_file_problem
from .trial import Trial, read_trial
from .usermodel import UserModel, load_model

__all__ = ["USER_TRIAL_KINDS", "UserTrialEntry", "UserRig", "read_user_rig", "manifest_kind", "input_signals",
           "user_manifest_text", "SAVGOL_WINDOW", "SAVGOL_ORDER"]

#: The kinds of a user-model rig's ``[[trial]]``: any motion for the joint fit, or a recording to estimate.
USER_TRIAL_KINDS: tuple[str, ...] = ("calibration", "log")
_TOP_KEYS = {"name", "model", "trial"}
_MODEL_KEYS = {"file", "object"}
_TRIAL_KEYS = {"file", "kind", "inputs", "input_scale"}
#: The Savitzky-Golay derivative of a known input: a polynomial of degree 4 over 11 samples. Degree 4
#: keeps u_dot and u_ddot exact for any input polynomial up to degree 4 (5 in the window's interior: the
#: window is symmetric), where degree 2, the least a second derivative needs, would already bias a sine's
#: u_ddot by a few % at 2 Hz; 11 samples (0.1 s at 100 Hz) is 2 x 4 + 3, the narrowest odd window that
#: leaves two degrees of freedom to average the channel's noise (whose u_ddot grows as 1 / dt^2: a wider
#: window averages more of it at a bias that grows as its width^4). Measured on a sine of w rad/s sampled
#: at dt: u_ddot within about (w dt)^4 relative in the interior (2 Hz at 100 Hz: 2.3e-4; u_dot 3.9e-4),
#: within 2.2 % in the 5 samples at either end (the polynomial extrapolated; tests/test_user_rig.py).
SAVGOL_WINDOW = 11
SAVGOL_ORDER = 4


@dataclass(frozen=True)
class UserTrialEntry:
    """One ``[[trial]]`` of a user-model rig.

    Parameters
    ----------
    file : Path
        The trial file (the manifest's folder joined with what it says).
    kind : {"calibration", "log"}
    trial : Trial
        As read (markers in mm).
    inputs : mapping of str to str
        Model input -> the trial's channel (a CSV column or an analog channel).
    input_scale : mapping of str to float
        Model input -> the factor from the channel's unit to the model's (1 where not given).
    """

    file: Path
    kind: Literal["calibration", "log"]
    trial: Trial
    inputs: Mapping[str, str]
    input_scale: Mapping[str, float]


@dataclass(frozen=True, eq=False)
class UserRig:
    """A validated user-model rig: its manifest, its model and its trials.

    Parameters
    ----------
    path : Path
        The manifest.
    name : str
    model : UserModel
        The loaded model (:func:`~pendulum_rig.usermodel.load_model`).
    model_file : Path
        The model file (the manifest's folder joined with ``[model] file``).
    model_object : str
        The model's name in its file.
    trials : tuple of UserTrialEntry
    """

    path: Path
    name: str
    model: UserModel
    model_file: Path
    model_object: str
    trials: tuple[UserTrialEntry, ...]

    @property
    def calibration_trials(self) -> tuple[UserTrialEntry, ...]:
        """The ``calibration`` trials (what :func:`identification.fit_user` fits)."""
        return tuple(t for t in self.trials if t.kind == "calibration")

    @property
    def logs(self) -> tuple[UserTrialEntry, ...]:
        """The ``log`` trials."""
        return tuple(t for t in self.trials if t.kind == "log")

    def user_trial_fields(self, entry: UserTrialEntry) -> dict[str, Any]:
        """The pieces of an :class:`identification.UserTrial` for one entry.

        Parameters
        ----------
        entry : UserTrialEntry
            One of :attr:`trials`.

        Returns
        -------
        dict
            ``name``, ``time_s``, ``markers`` (the model's, mm) and ``inputs`` (``(T, 3 m)``,
            :func:`input_signals`; None for a model without inputs), the keywords of ``UserTrial``.
        """
        t = entry.trial
        inputs = input_signals(self.model, entry) if self.model.inputs else None
        return {"name": t.name, "time_s": t.time_s, "markers": {m: t.marker(m) for m in self.model.markers},
                "inputs": inputs}


def _read_toml(path: Path) -> dict[str, Any]:
    problem = input_file_problem(path)
    if problem is not None:
        raise DataError(path, "file", "an existing rig manifest (TOML)", problem)
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise DataError(path, "file", "valid TOML", str(exc)) from None
    except UnicodeDecodeError:
        raise DataError(path, "file", "a UTF-8 text file", "binary content") from None


def manifest_kind(path: str | os.PathLike[str]) -> Literal["rig", "user"]:
    """Which kind of rig a manifest describes: the built-in pendulum-slider rig or a user model.

    Parameters
    ----------
    path : str or Path
        A rig manifest (TOML).

    Returns
    -------
    {"rig", "user"}
        ``"user"`` when it has a ``[model]`` table (:func:`read_user_rig` reads it), else ``"rig"``
        (:func:`pendulum_rig.read_rig`).

    Raises
    ------
    DataError
        The file missing, not readable, not TOML.
    """
    return "user" if "model" in _read_toml(Path(path)) else "rig"


def _string(value: Any, path: Path, field: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise DataError(path, field, "a non-empty string", repr(value))
    return value


def _unknown(table: dict[str, Any], keys: set[str], path: Path, where: str) -> None:
    extra = sorted(set(table) - keys)
    if extra:
        raise DataError(path, f"{where}{', '.join(extra)}", f"only the keys {sorted(keys)}", "unknown keys")


def _model(doc: dict[str, Any], path: Path) -> tuple[UserModel, Path, str]:
    table = doc["model"]
    if not isinstance(table, dict):
        raise DataError(path, "[model]", "a table with file (and object)", type(table).__name__)
    _unknown(table, _MODEL_KEYS, path, "model.")
    if "file" not in table:
        raise DataError(path, "model.file", "the model file (Python, relative to the manifest)", "missing")
    file = path.parent / _string(table["file"], path, "model.file")
    obj = _string(table.get("object", "MODEL"), path, "model.object")
    problem = input_file_problem(file)
    if problem is not None:
        raise DataError(path, "model.file", "an existing model file (relative to the manifest)",
                        f"{problem}: {file}")
    return load_model(file, name=obj), file, obj    # its own errors name the model file


def _mapping(entry: dict[str, Any], key: str, path: Path, field: str, model: UserModel) -> dict[str, Any]:
    table = entry.get(key, {})
    if not isinstance(table, dict):
        raise DataError(path, f"{field}.{key}", "a table { input = ... }", type(table).__name__)
    names = [i.name for i in model.inputs]
    for name, value in table.items():
        if name not in names:
            raise DataError(path, f"{field}.{key}.{name}", "one of the model's inputs "
                            f"({name_list(names) if names else 'it has none'})", repr(name))
        if key == "inputs":
            _string(value, path, f"{field}.{key}.{name}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value == 0:
            raise DataError(path, f"{field}.{key}.{name}", "a finite non-zero factor", repr(value))
    return dict(table)


def _trial(entry: Any, i: int, path: Path, model: UserModel) -> UserTrialEntry:
    field = f"trial[{i}]"
    if not isinstance(entry, dict):
        raise DataError(path, field, "a table with file and kind", type(entry).__name__)
    _unknown(entry, _TRIAL_KEYS, path, f"{field}.")
    for key in ("file", "kind"):
        if key not in entry:
            raise DataError(path, f"{field}.{key}", f"a trial {key}", "missing")
    kind = _string(entry["kind"], path, f"{field}.kind")
    if kind not in USER_TRIAL_KINDS:
        raise DataError(path, f"{field}.kind", " | ".join(USER_TRIAL_KINDS), repr(kind))
    file = path.parent / _string(entry["file"], path, f"{field}.file")
    problem = input_file_problem(file)
    if problem is not None:
        raise DataError(path, f"{field}.file", "an existing trial file (relative to the manifest)",
                        f"{problem}: {file}")
    inputs = _mapping(entry, "inputs", path, field, model)
    scale = _mapping(entry, "input_scale", path, field, model)
    for name in scale:
        if name not in inputs:
            raise DataError(path, f"{field}.input_scale.{name}", "a factor of an input mapped in inputs", "no mapping")
    if kind == "calibration":
        unmapped = [i.name for i in model.inputs if i.name not in inputs]
        if unmapped:
            raise DataError(path, f"{field}.inputs.{unmapped[0]}", "a channel of the trial for each model input "
                            "(a calibration trial needs its known inputs)", "no mapping")
    trial = read_trial(file)
    missing = [m for m in model.markers if m not in trial.markers]
    if missing:
        raise DataError(file, f"marker {missing[0]!r}", f"the model's markers ({name_list(model.markers)})",
                        f"only {name_list(trial.markers)}")
    for channel in inputs.values():
        trial.analog(channel)          # raises naming the trial file and the channel
    return UserTrialEntry(file=file, kind=kind, trial=trial,  # type: ignore[arg-type]
                          inputs=MappingProxyType(inputs),
                          input_scale=MappingProxyType({n: float(scale.get(n, 1.0)) for n in inputs}))


def read_user_rig(path: str | os.PathLike[str]) -> UserRig:
    """Read and validate a user-model rig manifest, its model file and every trial it lists.

    Parameters
    ----------
    path : str or Path
        The manifest (TOML) with a ``[model]`` table.

    Returns
    -------
    UserRig

    Raises
    ------
    DataError
        One line naming the manifest (or the model or trial file) and the field: no ``[model]`` table or
        its ``file`` missing, the model file's own errors (:func:`~pendulum_rig.usermodel.load_model`),
        an unknown key, no trials, an unknown kind, a trial file missing, a trial without one of the
        model's markers (naming the trial file), an input the model does not have, a channel missing from
        the trial, a model input without a mapping in a calibration trial.
    """
    path = Path(path)
    doc = _read_toml(path)
    _unknown(doc, _TOP_KEYS, path, "")
    if "model" not in doc:
        raise DataError(path, "[model]", "a [model] table (a user-model rig)", "missing")
    name = _string(doc.get("name"), path, "name")
    model, file, obj = _model(doc, path)
    entries = doc.get("trial")
    if not isinstance(entries, list) or not entries:
        raise DataError(path, "[[trial]]", "at least one [[trial]] table", "none")
    trials = tuple(_trial(e, i, path, model) for i, e in enumerate(entries))
    return UserRig(path=path, name=name, model=model, model_file=file, model_object=obj, trials=trials)


def input_signals(model: UserModel, entry: UserTrialEntry) -> np.ndarray:
    """A trial's known inputs at its marker frames: ``[u, u_dot, u_ddot]`` per model input.

    Each input is its channel (a CSV column: at the frames already; a C3D analog channel: linearly
    resampled onto the frames by :meth:`Trial.resample_analogs`) times its ``input_scale``; its two
    derivatives are Savitzky-Golay's (:data:`SAVGOL_ORDER` over :data:`SAVGOL_WINDOW` samples, the
    polynomial fitted at the ends, on the trial's median frame interval).

    Parameters
    ----------
    model : UserModel
    entry : UserTrialEntry
        Mapping every model input.

    Returns
    -------
    ndarray, shape (T, 3 m)
        :attr:`UserModel.input_names` order, the model's units.

    Raises
    ------
    DataError
        Naming the trial file and the input: no mapping, a channel missing, a sample missing (NaN) at a
        frame, fewer frames than the derivative's window.
    """
    trial = entry.trial
    T = trial.time_s.size
    resampled = trial.resample_analogs()
    dt = float(np.median(np.diff(trial.time_s)))
    columns = []
    for inp in model.inputs:
        if inp.name not in entry.inputs:
            raise DataError(entry.file, f"input {inp.name!r}", "a channel mapped in the manifest's inputs", "none")
        channel = entry.inputs[inp.name]
        trial.analog(channel)
        u = np.asarray(resampled[channel], dtype=float) * entry.input_scale.get(inp.name, 1.0)
        bad = ~np.isfinite(u)
        if bad.any():
            raise DataError(entry.file, f"input {inp.name!r} ({channel})", "a sample at every marker frame",
                            f"{int(bad.sum())} frames without one (first at t = {trial.time_s[bad][0]:.6g} s)")
        if T < SAVGOL_WINDOW:
            raise DataError(entry.file, f"input {inp.name!r} ({channel})",
                            f"at least {SAVGOL_WINDOW} frames (the derivative's window)", f"{T}")
        du = savgol_filter(u, SAVGOL_WINDOW, SAVGOL_ORDER, deriv=1, delta=dt, mode="interp")
        ddu = savgol_filter(u, SAVGOL_WINDOW, SAVGOL_ORDER, deriv=2, delta=dt, mode="interp")
        columns += [u, du, ddu]
    return np.column_stack(columns) if columns else np.zeros((T, 0))


def _toml(v: str) -> str:
    return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'


def user_manifest_text(*, name: str, model_file: str, trials: list[tuple[str, str]], model_object: str = "MODEL",
                       inputs: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """The TOML text of a user-model rig manifest in the schema :func:`read_user_rig` reads.

    Parameters
    ----------
    name : str, keyword-only
    model_file : str, keyword-only
        Relative to the manifest.
    trials : list of (str, str), keyword-only
        ``(file, kind)``, files relative to the manifest.
    model_object : str, default "MODEL", keyword-only
    inputs : mapping, optional, keyword-only
        Trial file -> {model input: channel}.

    Returns
    -------
    str
    """
    lines = [f"name = {_toml(name)}", "", "[model]", f"file = {_toml(model_file)}",
             f"object = {_toml(model_object)}", ""]
    for file, kind in trials:
        if kind not in USER_TRIAL_KINDS:
            raise DataError(None, "kind", " | ".join(USER_TRIAL_KINDS), repr(kind))
        lines += ["[[trial]]", f"file = {_toml(file)}", f"kind = {_toml(kind)}"]
        mapped = (inputs or {}).get(file)
        if mapped:
            lines.append("inputs = { " + ", ".join(f"{k} = {_toml(v)}" for k, v in mapped.items()) + " }")
        lines.append("")
    return "\n".join(lines)
