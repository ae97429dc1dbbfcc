"""The rig manifest: one TOML file naming a rig's markers, encoder, priors and trials.

Schema (exactly these keys; anything else is an error, so a typo never goes
unnoticed)::

    name = "bench-rig"
    [markers]
    pendulum = "PEND"      # marker fixed on the rigid pendulum
    slider = "SLIDER"      # marker on the slider
    [reference]            # optional independent angle (encoder)
    channel = "ENCODER"    # C3D analog label or CSV column
    unit = "rad"           # rad | deg
    [csv]                  # only needed for CSV trials
    length_unit = "mm"     # mm | m
    [known]                # optional: fixed values or priors, nondimensional or physical names
    g = 9.81
    alpha = { value = 0.073, std = 0.005 }
    [[trial]]
    file = "locked_decay.c3d"   # relative to the manifest
    kind = "locked"             # locked | slider | coupled | log

Which markers a trial needs follows from its kind: a ``locked`` decay needs the
pendulum marker, a ``slider`` decay (slider on the horizontal rod) and a
``coupled`` decay the slider marker. When ``[reference]`` is given, ``locked``
and ``coupled`` trials must carry that channel. A ``log`` is a recording to be
estimated, not a calibration trial: it needs the slider marker (what every
estimator reads), its encoder channel is optional, and identification leaves
it out (:meth:`Rig.calibration_rig`).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import math
import os
import tomllib
from collections.abc import Callable
from typing import Any, Literal, cast, get_args
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError
from .model import PHYSICAL_NAMES
from .params import PARAMETER_NAMES, check_parameter_value
from .paths import input_file_problem, resolved
from .trial import Trial, read_trial

__all__ = ["Known", "TrialEntry", "Rig", "read_rig", "manifest_text", "TRIAL_KINDS", "CALIBRATION_KINDS",
           "KNOWN_NAMES", "encoder_angle"]

#: The kinds of a ``[[trial]]``: the calibration trials' and ``log`` (a recording to estimate).
TrialKind = Literal["locked", "slider", "coupled", "log"]
TRIAL_KINDS: tuple[str, ...] = get_args(TrialKind)
#: The kinds identification uses.
CALIBRATION_KINDS: tuple[str, ...] = ("locked", "slider", "coupled")
#: Names a ``[known]`` entry may use: nondimensional, then physical.
KNOWN_NAMES = tuple(dict.fromkeys(PARAMETER_NAMES + PHYSICAL_NAMES))
_TOP_KEYS = {"name", "markers", "reference", "csv", "known", "trial"}
_SECTION_KEYS = {
    "markers": {"pendulum", "slider"},
    "reference": {"channel", "unit"},
    "csv": {"length_unit"},
}
_TRIAL_KEYS = {"file", "kind"}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}


@dataclass(frozen=True)
class Known:
    """A ``[known]`` entry: a fixed value (``std is None``) or a Gaussian prior."""

    value: float
    std: float | None = None

    @property
    def fixed(self) -> bool:
        return self.std is None


@dataclass(frozen=True)
class TrialEntry:
    """One ``[[trial]]`` of the manifest, with its trial read from disk (None: a log not read,
    :func:`read_rig` with ``read_logs=False``)."""

    file: Path
    kind: TrialKind
    trial: Trial | None


@dataclass(frozen=True)
class Rig:
    """A validated rig manifest and its trials.

    Attributes
    ----------
    path : Path
        The manifest file.
    name : str
    pendulum_marker, slider_marker : str or None
        Marker names (``slider_marker`` is always given).
    encoder_channel : str or None
        Encoder channel, if any; ``encoder_unit`` its unit ("rad" or "deg").
    csv_length_unit : str
        Unit of CSV trials' coordinates ("mm" or "m").
    known : dict of str to Known
    trials : tuple of TrialEntry
    """

    path: Path
    name: str
    pendulum_marker: str | None
    slider_marker: str
    encoder_channel: str | None
    encoder_unit: str | None
    csv_length_unit: str
    known: dict[str, Any]
    trials: tuple[TrialEntry, ...]

    def trials_of_kind(self, kind: str) -> list[TrialEntry]:
        if kind not in TRIAL_KINDS:
            raise DataError(self.path, "kind", f"one of {TRIAL_KINDS}", repr(kind))
        return [t for t in self.trials if t.kind == kind]

    @property
    def logs(self) -> list[TrialEntry]:
        """The ``log`` trials: recordings to estimate, not used by identification."""
        return self.trials_of_kind("log")

    def calibration_rig(self) -> "Rig":
        """This rig with its calibration trials only (what identification sees)."""
        return dataclasses.replace(self, trials=tuple(t for t in self.trials if t.kind in CALIBRATION_KINDS))

    def encoder_angle(self, trial: Trial) -> tuple[np.ndarray, np.ndarray] | None:
        """The encoder angle of a trial, ``(time_s (Ta,), theta_rad (Ta,))``, or None."""
        if self.encoder_channel is None:
            return None
        return encoder_angle(trial, self.encoder_channel, self.encoder_unit or "rad")


def encoder_angle(trial: Trial, channel: str, unit: str = "rad") -> tuple[np.ndarray, np.ndarray]:
    """An analog angle channel of ``trial`` in radians, ``(time_s, theta_rad)``."""
    if unit not in _ANGLE_UNITS:
        raise DataError(trial.source, "reference.unit", "rad or deg", repr(unit))
    values = trial.analog(channel)
    return np.asarray(trial.analog_time_s), np.asarray(values, dtype=float) * _ANGLE_UNITS[unit]


def _table(doc: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise DataError(path, f"[{key}]", "a table", type(value).__name__)
    unknown = set(value) - _SECTION_KEYS[key]
    if unknown:
        raise DataError(path, f"[{key}] {', '.join(sorted(unknown))}",
                        f"only the keys {sorted(_SECTION_KEYS[key])}", "unknown keys")
    return value


def _string(value: Any, path: Path, field: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str) or not value.strip():
        raise DataError(path, field, "a non-empty string", repr(value))
    if choices is not None and value not in choices:
        raise DataError(path, field, " | ".join(choices), repr(value))
    return value


def _known(doc: dict[str, Any], path: Path) -> dict[str, Known]:
    table = doc.get("known", {})
    if not isinstance(table, dict):
        raise DataError(path, "[known]", "a table", type(table).__name__)
    out = {}
    for name, entry in table.items():
        field = f"known.{name}"
        if name not in KNOWN_NAMES:
            raise DataError(path, field, f"a parameter name ({', '.join(KNOWN_NAMES)})", repr(name))
        if isinstance(entry, dict):
            unknown = set(entry) - {"value", "std"}
            if unknown or "value" not in entry:
                raise DataError(path, field, "{ value = ..., std = ... } (std optional)",
                                "keys " + ", ".join(sorted(entry)))
            value, std = entry["value"], entry.get("std")
        else:
            value, std = entry, None
        # a TOML number (the string "0.073" is an error, not a value), finite, in the parameter's
        # plausible range (omega_s = 1e300 is a typo, not a rig)
        value = check_parameter_value(name, value, file=path,
                                      field=f"{field}.value" if isinstance(entry, dict) else field)
        if std is not None and (isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std)):
            raise DataError(path, f"{field}.std", "a finite number", repr(std))
        if std is not None and std <= 0:
            raise DataError(path, f"{field}.std", "a positive standard deviation", repr(std))
        out[name] = Known(float(value), None if std is None else float(std))
    return out


def read_rig(path: str | os.PathLike[str], *, read_logs: bool = True) -> Rig:
    """Read and validate a rig manifest and every trial it lists.

    Parameters
    ----------
    path : str or Path
        The manifest (TOML).
    read_logs : bool, default True, keyword-only
        Read and check the ``log`` trials too. ``False`` lists them
        (``TrialEntry.trial`` is None, the file is not read: a batch reads each
        log in its own task, so that one bad log is one failed task rather
        than a rig that cannot be read); a log that is a readable file is
        still compared with the other entries (one listed twice is refused).

    Raises
    ------
    DataError
        Naming the manifest (or trial) file and the field at fault: a missing
        or unknown key, an unknown trial kind or unit, a trial file that does
        not exist or is not a readable regular file (a directory, a FIFO, a
        device, a symlink loop: named as such, never opened), a trial that
        lacks the marker or channel its kind needs, and one recording listed
        twice under any path (the same resolved file, a hard link, the same
        bytes), calibration trials and logs alike:
        ``trial[3] copy.c3d: expected each recording once, found the same data
        as trial[2] coupled_decay.c3d (identical content)``.
    """
    path = Path(path)
    problem = input_file_problem(path)
    if problem is not None:
        raise DataError(path, "file", "an existing rig manifest (TOML)", problem)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise DataError(path, "file", "valid TOML", str(exc)) from None
    except UnicodeDecodeError:
        raise DataError(path, "file", "a UTF-8 text file", "binary content") from None
    if "model" in doc:      # a user model's rig (pendulum_rig.user_manifest): not this schema at all
        raise DataError(path, "[model]", "a built-in rig's manifest ([markers], no [model]); read a user-model "
                        "rig with pendulum_rig.read_user_rig", "a user-model rig ([model]): the commands read it "
                        "as one")
    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise DataError(path, ", ".join(sorted(unknown)), f"only the keys {sorted(_TOP_KEYS)}", "unknown keys")
    name = _string(doc.get("name"), path, "name")
    markers = _table(doc, "markers", path)
    if "slider" not in markers:
        raise DataError(path, "markers.slider", "the slider marker's name", "missing")
    slider = _string(markers["slider"], path, "markers.slider")
    pendulum = _string(markers["pendulum"], path, "markers.pendulum") if "pendulum" in markers else None
    reference = _table(doc, "reference", path)
    channel = unit = None
    if reference:
        if "channel" not in reference:
            raise DataError(path, "reference.channel", "the encoder channel's name", "missing")
        channel = _string(reference["channel"], path, "reference.channel")
        unit = _string(reference.get("unit", "rad"), path, "reference.unit", tuple(_ANGLE_UNITS))
    csv = _table(doc, "csv", path)
    length_unit = _string(csv.get("length_unit", "mm"), path, "csv.length_unit", ("mm", "m"))
    known = _known(doc, path)

    entries = doc.get("trial")
    if not isinstance(entries, list) or not entries:
        raise DataError(path, "[[trial]]", "at least one [[trial]] table", "none")
    listed = [_entry(entry, i, path) for i, entry in enumerate(entries)]
    # each entry's problems (its file not a readable regular file, a recording listed twice, a
    # marker missing) are raised in the order of the entries: the first entry with one is named
    twice = _listed_twice(listed, path)
    needed_of: dict[str, list[tuple[str, str | None]]] = {
        "locked": [("markers.pendulum", pendulum)], "slider": [("markers.slider", slider)],
        "coupled": [("markers.slider", slider)], "log": [("markers.slider", slider)]}
    trials: list[TrialEntry] = []
    for item in listed:
        kind, file = item.kind, item.file
        if item.problem is not None and (kind != "log" or read_logs):
            raise DataError(path, f"trial[{item.index}].file", "an existing trial file (relative to the manifest)",
                            f"{item.problem}: {file}")
        if item.index in twice:
            raise twice[item.index]
        if kind == "log" and not read_logs:
            trials.append(TrialEntry(file=file, kind=kind, trial=None))
            continue
        trial = read_trial(file, length_unit=length_unit)
        for label, marker in needed_of[kind]:
            if marker is None:
                raise DataError(path, label, f"a marker name ({kind} trials need it)", "missing")
            trial.marker(marker)  # raises, naming the trial file and the marker
        if channel is not None and kind in ("locked", "coupled"):
            trial.analog(channel)
        trials.append(TrialEntry(file=file, kind=kind, trial=trial))
    return Rig(path=path, name=name, pendulum_marker=pendulum, slider_marker=slider,
               encoder_channel=channel, encoder_unit=unit, csv_length_unit=length_unit,
               known=known, trials=tuple(trials))


@dataclass(frozen=True)
class _Listed:
    """One ``[[trial]]`` as written (``text``: its ``file`` string) and where it points."""

    index: int
    text: str
    kind: TrialKind
    file: Path
    problem: str | None                # why it is not a readable regular file (input_file_problem)

    @property
    def readable(self) -> bool:
        return self.problem is None

    @property
    def label(self) -> str:
        return f"trial[{self.index}] {self.text}"


def _entry(entry: Any, i: int, path: Path) -> _Listed:
    """The ``[[trial]]`` table number `i`, its keys checked and its file looked at."""
    field = f"trial[{i}]"
    if not isinstance(entry, dict):
        raise DataError(path, field, "a table with file and kind", type(entry).__name__)
    unknown = set(entry) - _TRIAL_KEYS
    if unknown:
        raise DataError(path, f"{field}.{', '.join(sorted(unknown))}", f"only the keys {sorted(_TRIAL_KEYS)}",
                        "unknown keys")
    for key in sorted(_TRIAL_KEYS):
        if key not in entry:
            raise DataError(path, f"{field}.{key}", f"a trial {key}", "missing")
    kind = cast(TrialKind, _string(entry["kind"], path, f"{field}.kind", TRIAL_KINDS))
    text = _string(entry["file"], path, f"{field}.file")
    file = path.parent / text
    # looked at, never opened unless a regular file: a FIFO would block the reader, /dev/zero stream
    return _Listed(index=i, text=text, kind=kind, file=file, problem=input_file_problem(file))


#: Bytes hashed first when two listed files have the same size: recordings that differ
#: (a C3D file's size follows from its frame count alone) differ in their first frames.
_PREFIX_BYTES = 1 << 20


def _digest(file: Path, limit: int | None = None) -> str:
    """SHA-256 (hex) of a file's first `limit` bytes, or of all of them."""
    h = hashlib.sha256()
    with open(file, "rb") as f:
        if limit is not None:
            h.update(f.read(limit))
        else:
            while chunk := f.read(_PREFIX_BYTES):
                h.update(chunk)
    return h.hexdigest()


def _listed_twice(listed: list[_Listed], path: Path) -> dict[int, DataError]:
    """The entries that list a recording listed before them: index -> the error naming both
    entries. Listed twice, a recording would count twice in the fit (every std too small) or be
    estimated twice, or a log would be scored on a trial the calibration was fitted to.

    The same data under any path: the same resolved path (a symlink to it included), the same
    file (``st_dev``, ``st_ino``: a hard link), or the same bytes (SHA-256; only files of equal
    size are read, their first MiB first). Logs a batch does not read here that are not readable
    files are left to their own task.
    """
    first: dict[Any, _Listed] = {}
    found: dict[int, DataError] = {}

    def seen(key: Any, e: _Listed, why: str) -> None:
        other = first.setdefault(key, e)
        if other is not e:
            found.setdefault(e.index, DataError(path, e.label, "each recording once",   # its likeliest why
                                                f"the same data as {other.label} ({why})"))

    for e in listed:
        other = first.get(("path", resolved(e.file)))
        same = other is not None and os.path.abspath(other.file) == os.path.abspath(e.file)
        seen(("path", resolved(e.file)), e, "the same file" if same else "the same file by another path")

    def read(e: _Listed, fn: Callable[[Path], Any]) -> Any:
        try:
            return fn(e.file)
        except OSError as exc:      # gone or unreadable since it was looked at
            raise DataError(path, e.label, "a readable trial file", exc.strerror or type(exc).__name__) from None

    files = [e for e in listed if e.readable]
    stats = {e.index: read(e, os.stat) for e in files}
    for e in files:
        seen(("inode", stats[e.index].st_dev, stats[e.index].st_ino), e, "a hard link to the same file")
    sizes = collections.Counter(st.st_size for st in stats.values())
    twins = [e for e in files if sizes[stats[e.index].st_size] > 1]
    prefixes = {e.index: (stats[e.index].st_size, read(e, lambda f: _digest(f, _PREFIX_BYTES))) for e in twins}
    clash = collections.Counter(prefixes.values())
    for e in twins:
        size, prefix = prefixes[e.index]
        if clash[(size, prefix)] > 1:
            seen(("content", size, prefix if size <= _PREFIX_BYTES else read(e, _digest)), e, "identical content")
    return found


def _toml_value(v: str | Known | float) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, Known):
        return f"{v.value!r}" if v.fixed else f"{{ value = {v.value!r}, std = {v.std!r} }}"
    return repr(float(v))


def manifest_text(*, name: str, slider_marker: str, trials: list[tuple[str, str]],
                  pendulum_marker: str | None = None, encoder_channel: str | None = None,
                  encoder_unit: str = "rad", csv_length_unit: str | None = None,
                  known: dict[str, Known | float] | None = None) -> str:
    """The TOML text of a rig manifest in the schema :func:`read_rig` reads.

    ``trials`` is a list of ``(file, kind)`` with files relative to the manifest.
    """
    lines = [f"name = {_toml_value(name)}", "", "[markers]"]
    if pendulum_marker is not None:
        lines.append(f"pendulum = {_toml_value(pendulum_marker)}")
    lines += [f"slider = {_toml_value(slider_marker)}", ""]
    if encoder_channel is not None:
        lines += ["[reference]", f"channel = {_toml_value(encoder_channel)}",
                  f"unit = {_toml_value(encoder_unit)}", ""]
    if csv_length_unit is not None:
        lines += ["[csv]", f"length_unit = {_toml_value(csv_length_unit)}", ""]
    if known:
        lines.append("[known]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in known.items()]
        lines.append("")
    for file, kind in trials:
        if kind not in TRIAL_KINDS:
            raise DataError(None, "kind", f"one of {TRIAL_KINDS}", repr(kind))
        lines += ["[[trial]]", f"file = {_toml_value(file)}", f"kind = {_toml_value(kind)}", ""]
    return "\n".join(lines)
