"""The schema of ``calibration.json``: its version, its closed set of keys, and the checks across fields.

:func:`identification.read_calibration` reads a file through :func:`load`
(size, nesting, JSON, the schema version, every key known) and checks the
fields: one at a time in :mod:`identification.result`, across fields here
(the covariance against the standard deviations, the process noise against
the search box it came from, the fields written for the reader against what
they are computed from).

Version. A file says ``"schema": "pendulum-mhe/calibration/1"`` (:data:`SCHEMA`).
Files written before the version was (no ``schema`` key) hold exactly this
version's keys: they read as version 1. A file of another version is refused,
naming it (a newer pendulum-mhe wrote it: its keys may mean what this one
does not know). A later version bumps :data:`SCHEMA_VERSION` and reads the
older ones it can.

Every bound is stated where it is defined, with its reason.
"""

from __future__ import annotations

import difflib
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from pendulum_rig import GEOMETRY_NAMES, PARAMETER_NAMES, DataError
from pendulum_rig.params import DERIVED_NAMES

from .noise_level import Q_BOUNDS

__all__ = ["SCHEMA", "SCHEMA_VERSION", "KEYS", "MAX_BYTES", "MAX_DEPTH", "COVARIANCE_TOL", "STD_RTOL", "Q_RTOL",
           "RECOMPUTED_ATOL", "load", "key_text", "covariance", "process_q", "recomputed"]

#: The version of the keys and their meaning that this code writes and reads.
SCHEMA_VERSION = 1
#: What ``calibration.json``'s ``schema`` says (a file without it is version 1).
SCHEMA = f"pendulum-mhe/calibration/{SCHEMA_VERSION}"
_SCHEMA_RE = re.compile(r"pendulum-mhe/calibration/([0-9]+)")

#: Largest file read, bytes: 16 MiB. A calibration is a few KB (the sample rig's 17 KB: the 17 x 17
#: covariance and the fit's stages are most of it; it grows with the trials and the stages, a few KB
#: each), so a hundred-trial rig stays under 1 MB; 16 MiB is far beyond any calibration and still reads
#: in a fraction of a second. A larger file is something else (a trial or a log passed by mistake).
MAX_BYTES = 16 * 1024 * 1024
#: Deepest nesting of JSON arrays and objects: the writer's deepest is 6 (``fit.details.stages[i]
#: .parameters``), 32 leaves room for any method's details and stops well before Python's
#: recursion limit (1000), which ``json.loads`` reaches on ~1000 nested brackets with a traceback.
MAX_DEPTH = 32

#: Relative tolerance of the covariance's symmetry and positive semi-definiteness, in the correlation
#: scale (each entry over ``sqrt(C_ii C_jj)``, so that mm^2, rad^2 and the nondimensional groups, whose
#: variances are 8 decades apart on the sample rig, count alike). The writer writes ``(C + C^T) / 2`` with
#: 17 significant digits (exactly symmetric, read back bit for bit) and its correlation matrix's
#: eigenvalues are computed to ~n eps = 4e-15; 1e-9 is five orders above that rounding (a matrix
#: printed to 12 digits by another tool passes) and far below any edit that means something (a
#: correlation of 1 + 1e-6 is refused; a negated block gives eigenvalues of order -1).
COVARIANCE_TOL = 1e-9
#: Relative tolerance of a parameter's ``std`` against ``sqrt`` of the covariance's diagonal: the writer
#: computes both from the same variance by different float paths (a hypot, a sum of squares), equal to
#: ~1e-15; a std retyped to six digits or a covariance scaled without its std is refused.
STD_RTOL = 1e-6
#: Relative slack of the process-noise search box (:data:`identification.noise.Q_BOUNDS`): the search
#: runs in log q, and ``exp(log(b))`` may land an ulp outside a bound ``b``.
Q_RTOL = 1e-9
#: Absolute tolerance of the unit vectors and the offset written for the reader (``geometry.plane_u``,
#: ``plane_normal``, ``theta_convention``) against what they are computed from: the writer's are
#: bit-identical to the recomputed ones; 1e-9 (rad, or a unit vector's component) lets another tool's
#: 10-digit print pass.
RECOMPUTED_ATOL = 1e-9


class _Each:
    """A table keyed by names (trials, figures), each value checked against ``spec`` (None: anything)."""

    def __init__(self, spec: dict[str, Any] | None):
        self.spec = spec


_GEOMETRY_KEYS = ("pivot_mm", "plane_u", "plane_normal", "yaw_rad", "pendulum_along_mm",
                  "pendulum_out_of_plane_mm", "slider_lateral_mm", "slider_out_of_plane_mm")
#: The known keys of every table: a dict is a closed table (its keys, each with the spec of its value:
#: None for a value that is not a table), an ``_Each`` a table keyed by names.
KEYS: dict[str, Any] = {
    "schema": None, "rig": None, "method": None,
    "parameters": dict.fromkeys(PARAMETER_NAMES),
    "std": dict.fromkeys(PARAMETER_NAMES),
    "interval_95": dict.fromkeys(PARAMETER_NAMES),
    "derived": dict.fromkeys(DERIVED_NAMES),
    "derived_std": dict.fromkeys(DERIVED_NAMES),
    "geometry": dict.fromkeys(_GEOMETRY_KEYS),
    "rods": _Each(dict.fromkeys(("origin_mm", "yaw_rad"))),
    "noise": dict.fromkeys(("marker_sigma_mm", "process_q", "process_q_rule")),
    "markers": dict.fromkeys(("pendulum", "slider")),
    "g": None,
    # fit.details: the method's own figures (stages, timings, residuals): kept as written, not read
    "fit": {**dict.fromkeys(("status", "success", "iterations", "wall_s", "trials", "cost")), "details": _Each(None)},
    "parameter_status": dict.fromkeys(PARAMETER_NAMES),
    "correlation": dict.fromkeys(("names", "matrix")),
    "warnings": None,
    "encoder": dict.fromkeys(("sign", "offset_rad", "rms_rad", "channel", "unit")),
    "theta_convention": dict.fromkeys(("zero", "positive", "axis_lab", "plane_u", "offset_rad", "convention")),
    "covariance": dict.fromkeys(("names", "matrix")),
    "model": dict.fromkeys(("normal_force", "smoothing", "eps", "substeps")),
}

# a JSON string (its escapes included): the brackets inside do not nest
_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
# +1 for an opening bracket, -1 for a closing one, 0 for any other byte
_BRACKET = np.zeros(256, dtype=np.int8)
_BRACKET[[ord("["), ord("{")]], _BRACKET[[ord("]"), ord("}")]] = 1, -1


def load(path: Path) -> dict[str, Any]:
    """The JSON object of a ``calibration.json``: size and nesting bounded, its version and every key known.

    Parameters
    ----------
    path : Path
        An existing file.

    Returns
    -------
    dict
        As parsed; the fields are not checked yet (:func:`identification.read_calibration` does).

    Raises
    ------
    DataError
        Over :data:`MAX_BYTES`, nested deeper than :data:`MAX_DEPTH`, not JSON, not UTF-8, a key twice in
        a table, not an object, another schema version, an unknown key (naming the closest known one).
    """
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise DataError(path, "file", f"a calibration.json of at most {MAX_BYTES // 2**20} MiB (a calibration "
                        "is a few KB)", f"{size:,} bytes")
    raw = path.read_bytes()
    depth = _depth(raw)
    if depth > MAX_DEPTH:
        raise DataError(path, "file", f"JSON nested at most {MAX_DEPTH} levels deep (calibration.json's "
                        "deepest is 6)", f"{depth} levels")
    try:
        # utf-8-sig: a byte-order mark (Windows editors add one on save) is not part of the JSON
        d = json.loads(raw.decode("utf-8-sig"), object_pairs_hook=lambda pairs: _unique(path, pairs))
    except UnicodeDecodeError as exc:
        raise DataError(path, "file", "UTF-8 text", str(exc).splitlines()[0]) from None
    except DataError:
        raise
    except ValueError as exc:  # json.JSONDecodeError, an integer of more than 4300 digits
        raise DataError(path, "file", "valid JSON", str(exc).splitlines()[0]) from None
    if not isinstance(d, dict):
        raise DataError(path, "file", "a JSON object of calibration fields", type(d).__name__)
    if "kind" in d:     # a user model's calibration (identification.user_calibration): another schema
        raise DataError(path, "kind", "a calibration of the built-in rig (no 'kind')",
                        f"{_shown_kind(d['kind'])}: read it with identification.read_user_calibration")
    _version(path, d.get("schema", SCHEMA))
    _known_keys(path, d, KEYS, "")
    return d


def _shown_kind(kind: Any) -> str:
    return "a user model's calibration ('kind': 'user')" if kind == "user" else f"'kind': {kind!r}"


def _depth(raw: bytes) -> int:
    """The deepest nesting of arrays and objects in JSON text, strings left out (no parsing, no recursion)."""
    step = _BRACKET[np.frombuffer(_STRING.sub(b'""', raw), dtype=np.uint8)]
    return int(np.cumsum(step, dtype=np.int32).max(initial=0)) if step.size else 0


def _unique(path: Path, pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's pairs as a dict, each key once (``json`` would keep the last of two silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DataError(path, key_text(key), "each key once in its table", "it twice (which one is meant?)")
        out[key] = value
    return out


def _version(path: Path, schema: Any) -> None:
    if schema == SCHEMA:
        return
    m = _SCHEMA_RE.fullmatch(schema) if isinstance(schema, str) else None
    if m is not None and int(m.group(1)) > SCHEMA_VERSION:
        raise DataError(path, "schema", f"{SCHEMA!r} (this pendulum-mhe reads calibration.json up to version "
                        f"{SCHEMA_VERSION}; a newer one wrote this file: upgrade pendulum-mhe)", repr(schema))
    raise DataError(path, "schema", f"{SCHEMA!r} (or no schema key: a file written before it, version 1)",
                    repr(schema))


def _known_keys(path: Path, table: dict[str, Any], spec: dict[str, Any], where: str) -> None:
    """Refuse a key ``spec`` does not know, in ``table`` and every table below it (``where``: its place)."""
    for key, value in table.items():
        if key not in spec:
            raise DataError(path, f"{where}{key_text(key)}", _known_words(key, spec, where), "an unknown key")
        sub = spec[key]
        if isinstance(sub, dict) and isinstance(value, dict):
            _known_keys(path, value, sub, f"{where}{key}.")
        elif isinstance(sub, _Each) and sub.spec is not None and isinstance(value, dict):
            for name, item in value.items():
                if isinstance(item, dict):
                    _known_keys(path, item, sub.spec, f"{where}{key}.{key_text(name)}.")


def key_text(key: str) -> str:
    """A key as a message shows it: as written, or quoted with escapes if it holds a control character
    (a newline in a key would break the one-line message)."""
    return key if key.isprintable() else repr(key)


def _known_words(key: str, spec: dict[str, Any], where: str) -> str:
    """"one of the known keys [of TABLE] (did you mean 'x'?)", else the known keys or where the key belongs."""
    of = f" of {where[:-1]}" if where else ""
    by_case = [k for k in spec if k.lower() == key.lower()]
    close = by_case or difflib.get_close_matches(key, list(spec), n=1)
    if close:
        return f"one of the known keys{of} (did you mean {close[0]!r}?)"
    home = _home(key, KEYS, "")
    if home is not None and home != where:
        return f"one of the known keys{of} ({key!r} belongs {'at the top level' if not home else 'in ' + home[:-1]})"
    return f"one of the known keys{of}: " + ", ".join(spec)


def _home(key: str, spec: dict[str, Any], where: str) -> str | None:
    """The first table (``"a.b."``, ``""`` the top level) whose known keys hold ``key``."""
    if key in spec:
        return where
    for name, sub in spec.items():
        inner = sub if isinstance(sub, dict) else sub.spec if isinstance(sub, _Each) else None
        if inner is not None:
            found = _home(key, inner, f"{where}{name}." if isinstance(sub, dict) else f"{where}{name}.<name>.")
            if found is not None:
                return found
    return None


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def covariance(path: Path, cov: Any, std: dict[str, float | None]) -> dict[str, Any]:
    """The ``covariance`` table checked: ``{}`` or ``{names, matrix}`` of a covariance of the file's parameters.

    Parameters
    ----------
    path : Path
        The file, for the errors.
    cov : object
        The table as parsed (``{}`` or null: none).
    std : dict of str to float or None
        The file's ``std`` of the parameters, which must agree with the diagonal.

    Returns
    -------
    dict
        ``{}`` or ``{"names": [...], "matrix": [[float]]}`` as written.

    Raises
    ------
    DataError
        One line naming ``covariance.names`` or ``covariance.matrix`` (or ``std.<name>``): names not
        exactly :data:`~pendulum_rig.PARAMETER_NAMES` and :data:`~pendulum_rig.GEOMETRY_NAMES` (in any
        order: the estimators place each entry by name), a matrix that is not square n x n finite JSON
        numbers, not symmetric, with a negative variance, a zero variance with a non-zero row, not positive
        semi-definite (:data:`COVARIANCE_TOL`), a std that disagrees with its variance (:data:`STD_RTOL`).
    """
    if cov is None or cov == {}:
        return {}
    if not isinstance(cov, dict):
        raise DataError(path, "covariance", "a JSON object {names, matrix} (or {} for none)",
                        f"{cov!r:.60} ({type(cov).__name__})")
    names = _covariance_names(path, cov.get("names"))
    C = _square(path, cov.get("matrix"), len(names))
    var = np.diag(C)
    for k in np.flatnonzero(var < 0):
        raise DataError(path, "covariance.matrix", "variances >= 0 on the diagonal", f"{var[k]:g} for {names[k]}")
    for k in np.flatnonzero(var == 0):
        if np.any(C[k] != 0) or np.any(C[:, k] != 0):
            raise DataError(path, "covariance.matrix", f"a zero row and column beside the zero variance of "
                            f"{names[k]} (a covariance has |C_ij| <= sqrt(C_ii C_jj))", "non-zero entries")
    keep = np.flatnonzero(var > 0)
    s = np.sqrt(var[keep])
    with np.errstate(over="ignore"):               # the correlation scale: units out (COVARIANCE_TOL);
        R = C[np.ix_(keep, keep)] / s[:, None] / s[None, :]   # one factor at a time: no underflow to 0 / 0
    asym = np.abs(R - R.T)
    if asym.size and asym.max() > COVARIANCE_TOL:
        a, b = np.unravel_index(int(np.argmax(asym)), asym.shape)
        raise DataError(path, "covariance.matrix", f"a symmetric matrix (to {COVARIANCE_TOL:g} of sqrt(C_ii C_jj))",
                        f"C[{names[keep[a]]}, {names[keep[b]]}] = {C[keep[a], keep[b]]:.6g} against "
                        f"C[{names[keep[b]]}, {names[keep[a]]}] = {C[keep[b], keep[a]]:.6g}")
    beyond = ~(np.abs(R) <= 1 + COVARIANCE_TOL)     # (an overflow to inf too): a 2 x 2 minor negative
    if beyond.any():
        a, b = np.argwhere(beyond)[0]
        raise DataError(path, "covariance.matrix", "a positive semi-definite matrix (every correlation "
                        f"C_ij / sqrt(C_ii C_jj) in [-1, 1], to {COVARIANCE_TOL:g})",
                        f"{R[a, b]:.10g} for {names[keep[a]]} and {names[keep[b]]}")
    if R.size:
        ev = np.linalg.eigvalsh(0.5 * (R + R.T))
        if ev[0] < -COVARIANCE_TOL * ev[-1]:
            raise DataError(path, "covariance.matrix", "a positive semi-definite matrix (the smallest eigenvalue "
                            f"of its correlation matrix >= -{COVARIANCE_TOL:g} times the largest)",
                            f"an eigenvalue {ev[0]:.3g} against the largest {ev[-1]:.3g}")
    for i, name in enumerate(names):
        sd = std.get(name)
        if sd is not None and abs(sd - math.sqrt(var[i])) > STD_RTOL * max(sd, math.sqrt(var[i])):
            raise DataError(path, f"std.{name}", f"sqrt of its variance in covariance.matrix, "
                            f"{math.sqrt(var[i]):.6g} (to a relative {STD_RTOL:g}; edit both together)", f"{sd:.6g}")
    return {"names": names, "matrix": C.tolist()}


def _covariance_names(path: Path, names: Any) -> list[str]:
    expected = list(PARAMETER_NAMES + GEOMETRY_NAMES)
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DataError(path, "covariance.names", f"a list of the {len(expected)} parameter and geometry names",
                        "missing" if names is None else f"{names!r:.60} ({type(names).__name__})")
    twice = sorted({n for n in names if names.count(n) > 1})
    missing = [n for n in expected if n not in names]
    extra = [n for n in names if n not in expected]
    if twice or missing or extra:
        found = "; ".join(f"{what} {', '.join(ns)}" for what, ns in
                          (("missing", missing), ("unknown", extra), ("twice", twice)) if ns)
        raise DataError(path, "covariance.names", "the parameter and geometry names "
                        f"({', '.join(PARAMETER_NAMES)} and {', '.join(GEOMETRY_NAMES)}), each once, in any order",
                        f"{found[:200]}")
    return list(names)


def _square(path: Path, matrix: Any, n: int) -> np.ndarray:
    """``matrix`` as an n x n array of finite JSON numbers."""
    if not isinstance(matrix, list) or not all(isinstance(r, list) for r in matrix):
        raise DataError(path, "covariance.matrix", f"{n} rows of {n} numbers",
                        "missing" if matrix is None else f"{type(matrix).__name__}")
    # JSON numbers only: numpy would read the string "1e-6" as a number
    if not all(_is_number(x) for r in matrix for x in r):
        raise DataError(path, "covariance.matrix", "rows of JSON numbers", "an entry that is not a number")
    shape = (len(matrix), *sorted({len(r) for r in matrix}))
    if shape != (n, n):
        raise DataError(path, "covariance.matrix", f"{n} rows of {n} numbers (one per name)",
                        f"{len(matrix)} rows of " + " or ".join(str(k) for k in shape[1:] or (0,)))
    C = np.asarray(matrix, dtype=float)
    if not np.all(np.isfinite(C)):
        raise DataError(path, "covariance.matrix", "finite numbers", "an infinite entry")
    return C


def process_q(path: Path, q: Any) -> tuple[float, float]:
    """``noise.process_q`` checked: two numbers inside the process-noise search's box.

    The box is the one :func:`identification.process_noise` searches
    (:data:`identification.noise.Q_BOUNDS`, the same constant): a level
    ``identify`` writes is always inside it, so the check cannot refuse a
    rig's own result; widening the search widens the check. Outside, on the
    sample rig's held-out trial (EKF, measured): ten times below the floor
    ``theta_std`` is overconfident (37 % of the frames beyond 3 std, 2 % at
    the floor), ten times above the top theta is 7.4 deg off at worst, and a
    ``q_theta`` of 999 makes the estimate non-finite after 1.27 s; at the
    box's corners it stays finite with an honest std (the top: 1.9 deg off at
    worst, 0.3 % beyond 3 std, the model nearly ignored).

    Parameters
    ----------
    path : Path
        The file, for the error.
    q : object
        As parsed.

    Returns
    -------
    tuple of float
        ``(q_theta, q_r)``, rad s^-1.5 and m s^-1.5.

    Raises
    ------
    DataError
        Not two finite JSON numbers, or one outside its bounds (:data:`Q_RTOL` of slack).
    """
    words = (f"two numbers [q_theta, q_r] within the process-noise search's box, q_theta in "
             f"[{Q_BOUNDS[0][0]:g}, {Q_BOUNDS[0][1]:g}] rad s^-1.5 and q_r in [{Q_BOUNDS[1][0]:g}, "
             f"{Q_BOUNDS[1][1]:g}] m s^-1.5")
    if not isinstance(q, list) or len(q) != 2 or not all(_is_number(v) and math.isfinite(v) for v in q):
        raise DataError(path, "noise.process_q", words, f"{q!r:.80}")
    for v, (lo, hi), name in zip(q, Q_BOUNDS, ("q_theta", "q_r"), strict=True):
        if not lo * (1 - Q_RTOL) <= v <= hi * (1 + Q_RTOL):
            raise DataError(path, "noise.process_q", words, f"{name} = {v:g}")
    return float(q[0]), float(q[1])


def recomputed(path: Path, d: dict[str, Any], plane_u: np.ndarray, plane_normal: np.ndarray,
               convention: dict[str, Any]) -> None:
    """The fields written for the reader agree with what they are computed from (when the file has them).

    ``geometry.plane_u`` and ``plane_normal`` follow from ``geometry.yaw_rad``,
    ``theta_convention`` from the geometry and the encoder: the reader
    recomputes them, so an edit of one of them alone would change nothing.
    Each may be left out. ``derived`` follows from the parameters too, but
    is not compared: a parameter edited within its range leaves it stale,
    harmlessly (it is rewritten from the parameters).

    Parameters
    ----------
    path : Path
        The file, for the error.
    d : dict
        The file as parsed.
    plane_u, plane_normal : ndarray (3,)
        From the file's ``yaw_rad``.
    convention : dict
        :func:`identification.result.theta_convention` of the file's geometry and encoder.

    Raises
    ------
    DataError
        A vector that is not three finite numbers or differs by more than
        :data:`RECOMPUTED_ATOL`, an offset that differs, a text field that is not a string.
    """
    geometry = d.get("geometry") or {}
    for key, want, source in (("plane_u", plane_u, "geometry.yaw_rad"), ("plane_normal", plane_normal,
                                                                         "geometry.yaw_rad")):
        if key in geometry:
            _agrees(path, f"geometry.{key}", geometry[key], want, source)
    tc = d.get("theta_convention")
    if tc is None:
        return
    if not isinstance(tc, dict):
        raise DataError(path, "theta_convention", "a JSON object (written for the reader)",
                        f"{tc!r:.60} ({type(tc).__name__})")
    for key in ("zero", "positive", "convention"):
        if key in tc and not isinstance(tc[key], str):
            raise DataError(path, f"theta_convention.{key}", "a string", f"{tc[key]!r:.60}")
    for key, source in (("axis_lab", "geometry.yaw_rad"), ("plane_u", "geometry.yaw_rad"),
                        ("offset_rad", "encoder.offset_rad")):
        if key in tc:
            _agrees(path, f"theta_convention.{key}", tc[key], np.atleast_1d(convention[key]), source)


def _agrees(path: Path, field: str, value: Any, want: np.ndarray, source: str) -> None:
    scalar = want.size == 1
    ok = (_is_number(value) and math.isfinite(value)) if scalar else (
        isinstance(value, list) and len(value) == want.size and all(_is_number(v) and math.isfinite(v) for v in value))
    shown = f"{want[0]:.10g}" if scalar else "[" + ", ".join(f"{w:.10g}" for w in want) + "]"
    if not ok or np.max(np.abs(np.atleast_1d(np.asarray(value, dtype=float)) - want)) > RECOMPUTED_ATOL:
        raise DataError(path, field, f"{shown}, as {source} gives (written for the reader: edit {source}, "
                        "and change or drop this one)", f"{value!r:.80}")
