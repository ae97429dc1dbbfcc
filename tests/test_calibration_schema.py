"""calibration.json's closed, versioned schema (issue 21): every key known, the covariance a covariance,
the process noise inside its search box, the file's size and nesting bounded.

Each bad file is made from the sample rig's real calibration (the session fixture
``sample_calibration_json``) by one edit, and must be refused with its one-line message, both by
``read_calibration`` and by ``pendulum-mhe estimate ... --calibration bad.json`` (exit 2, one stderr
line, nothing written). Files a person edits sensibly must still read and estimate as well as the
original; a seeded fuzz of random mutations must give either a refusal naming the file or a
calibration whose EKF estimate is finite.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from identification import read_calibration
from identification._calibration_schema import MAX_BYTES, MAX_DEPTH, SCHEMA, _depth
from identification.noise import Q_BOUNDS
from mhe import estimate
from mhe.cli import main
from mhe.estimate import reference_angle
from pendulum_rig import DataError, read_trial, write_c3d

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


@pytest.fixture(scope="module")
def doc(sample_calibration_json) -> dict:
    """The sample calibration as parsed (each test takes a deep copy)."""
    return json.loads(Path(sample_calibration_json).read_text())


@pytest.fixture(scope="module")
def holdout():
    return read_trial(SAMPLE / "coupled_holdout.c3d")


@pytest.fixture(scope="module")
def short_c3d(holdout, tmp_path_factory) -> Path:
    """One second of the held-out trial, for the command line."""
    path = tmp_path_factory.mktemp("schema_trial") / "short.c3d"
    write_c3d(holdout.select(stop_s=1.0), path)
    return path


def _write(path: Path, d) -> Path:
    path.write_text(json.dumps(d, indent=2))
    return path


def _cov(d: dict) -> np.ndarray:
    return np.array(d["covariance"]["matrix"])


def _set_cov(d: dict, C: np.ndarray) -> None:
    d["covariance"]["matrix"] = C.tolist()


def _i(d: dict, name: str) -> int:
    return d["covariance"]["names"].index(name)


def _scaled(C: np.ndarray, i: int, j: int, rho: float) -> np.ndarray:
    """C with the correlation of i and j set to ``rho`` (both sides)."""
    C = C.copy()
    C[i, j] = C[j, i] = rho * math.sqrt(C[i, i] * C[j, j])
    return C


def _with_smallest_eigenvalue(C: np.ndarray, rel: float) -> np.ndarray:
    """C with its correlation matrix's smallest eigenvalue set to ``rel`` times its largest (the
    parameters without a variance, on a bound, left out: their rows and columns stay zero)."""
    keep = np.flatnonzero(np.diag(C) > 0)
    s = np.sqrt(np.diag(C)[keep])
    w, V = np.linalg.eigh(C[np.ix_(keep, keep)] / np.outer(s, s))
    w[0] = rel * w[-1]
    out = np.zeros_like(C)
    out[np.ix_(keep, keep)] = np.outer(s, s) * ((V * w) @ V.T)
    return out


def _bad_nesting(d: dict) -> str:
    text = json.dumps(d)
    return text.replace('"warnings": []', '"warnings": ' + "[" * 200_000 + "]" * 200_000, 1)


def _twice(d: dict) -> str:
    return json.dumps(d).replace('"g": 9.81', '"g": 9.81, "g": 98.1', 1)


def _huge_int(d: dict) -> str:
    return json.dumps(d).replace('"iterations": ', '"iterations": ' + "1" * 5000 + ", \"x\": ", 1)


def _edit(fn):
    """An edit of the parsed document (returns None: the document is written as JSON)."""
    def run(d):
        fn(d)
        return d
    return run


# (id, edit(d) -> document or JSON text, the message after "<file>: " as a regex)
CASES = [
    # --- unknown keys: refused, naming the place and the closest known key ----------------------------
    ("top-level-case", _edit(lambda d: d.__setitem__("Encoder", d.pop("encoder"))),
     r"Encoder: expected one of the known keys \(did you mean 'encoder'\?\), found an unknown key"),
    ("nested-typo", _edit(lambda d: d["geometry"].__setitem__("yaw_rads", d["geometry"].pop("yaw_rad"))),
     r"geometry\.yaw_rads: expected one of the known keys of geometry \(did you mean 'yaw_rad'\?\), "
     r"found an unknown key"),
    ("misplaced", _edit(lambda d: d["geometry"].__setitem__("encoder", d.pop("encoder"))),
     r"geometry\.encoder: expected one of the known keys of geometry \('encoder' belongs at the top level\), "
     r"found an unknown key"),
    ("in-a-rod", _edit(lambda d: d["rods"]["slider_decay"].__setitem__("origin", [0, 0, 0])),
     r"rods\.slider_decay\.origin: expected one of the known keys of rods\.slider_decay \(did you mean "
     r"'origin_mm'\?\), found an unknown key"),
    ("noise-q", _edit(lambda d: d["noise"].__setitem__("q", [0.1, 0.01])),
     r"noise\.q: expected one of the known keys of noise: marker_sigma_mm, process_q, process_q_rule, "
     r"found an unknown key"),
    ("encoder-key", _edit(lambda d: d["encoder"].__setitem__("Offset", 0.1)),
     r"encoder\.Offset: expected one of the known keys of encoder \(did you mean 'offset_rad'\?\), "
     r"found an unknown key"),
    ("a-newline-in-a-key", _edit(lambda d: d["geometry"].__setitem__("yaw\nrad", 0.1)),
     r"geometry\.'yaw\\nrad': expected one of the known keys of geometry \(did you mean 'yaw_rad'\?\), "
     r"found an unknown key"),
    ("a-key-twice", _twice, r"g: expected each key once in its table, found it twice \(which one is meant\?\)"),
    # --- the schema version ---------------------------------------------------------------------------
    ("newer-version", _edit(lambda d: d.__setitem__("schema", "pendulum-mhe/calibration/2")),
     r"schema: expected 'pendulum-mhe/calibration/1' \(this pendulum-mhe reads calibration\.json up to version "
     r"1; a newer one wrote this file: upgrade pendulum-mhe\), found 'pendulum-mhe/calibration/2'"),
    ("version-as-number", _edit(lambda d: d.__setitem__("schema", 1)),
     r"schema: expected 'pendulum-mhe/calibration/1' \(or no schema key: a file written before it, "
     r"version 1\), found 1"),
    # --- the covariance ---------------------------------------------------------------------------------
    ("negated", _edit(lambda d: _set_cov(d, -_cov(d))),
     r"covariance\.matrix: expected variances >= 0 on the diagonal, found -[0-9.e-]+ for alpha"),
    ("negative-variance", _edit(lambda d: _set_cov(d, _cov(d) * np.where(np.eye(17)[_i(d, "omega_s")], -1, 1))),
     r"covariance\.matrix: expected variances >= 0 on the diagonal, found -9\.[0-9]+e-12 for omega_s"),
    ("not-symmetric", _edit(lambda d: d["covariance"]["matrix"][_i(d, "gamma")].__setitem__(
        _i(d, "L"), 2 * d["covariance"]["matrix"][_i(d, "gamma")][_i(d, "L")])),
     r"covariance\.matrix: expected a symmetric matrix \(to 1e-09 of sqrt\(C_ii C_jj\)\), found "
     r"C\[(gamma, L|L, gamma)\] = [-0-9.e]+ against C\[(L, gamma|gamma, L)\] = [-0-9.e]+"),
    ("not-psd", _edit(lambda d: _set_cov(d, _scaled(_cov(d), _i(d, "alpha"), _i(d, "mu"), 1.2))),
     r"covariance\.matrix: expected a positive semi-definite matrix \(every correlation C_ij / sqrt\(C_ii C_jj\) "
     r"in \[-1, 1\], to 1e-09\), found 1\.2 for alpha and mu"),
    ("a-correlation-of-1.000001", _edit(lambda d: _set_cov(d, _scaled(_cov(d), _i(d, "pivot_x_mm"),
                                                                      _i(d, "yaw_rad"), 1 + 1e-6))),
     r"covariance\.matrix: expected a positive semi-definite matrix \(every correlation C_ij / sqrt\(C_ii C_jj\) "
     r"in \[-1, 1\], to 1e-09\), found 1\.000001 for pivot_x_mm and yaw_rad"),
    ("a-correlation-overflowing", _edit(lambda d: _set_cov(d, _scaled(_cov(d), _i(d, "L"), _i(d, "gamma"), 1e300))),
     r"covariance\.matrix: expected a positive semi-definite matrix .*, found (inf|1e\+300) for (gamma and L|L and "
     r"gamma)"),
    ("not-psd-by-1e-8", _edit(lambda d: _set_cov(d, _with_smallest_eigenvalue(_cov(d), -1e-8))),
     r"covariance\.matrix: expected a positive semi-definite matrix .*, found an eigenvalue -[0-9.]+e-08 against "
     r"the largest [0-9.]+"),
    ("zero-variance-row", _edit(lambda d: _set_cov(d, _cov(d) * (1 - np.eye(17)[_i(d, "alpha")]))),
     r"covariance\.matrix: expected a zero row and column beside the zero variance of alpha \(a covariance "
     r"has \|C_ij\| <= sqrt\(C_ii C_jj\)\), found non-zero entries"),
    ("infinite", _edit(lambda d: d["covariance"]["matrix"][3].__setitem__(3, math.inf)),
     r"covariance\.matrix: expected finite numbers, found an infinite entry"),
    ("not-square", _edit(lambda d: d["covariance"]["matrix"].pop()),
     r"covariance\.matrix: expected 17 rows of 17 numbers \(one per name\), found 16 rows of 17"),
    ("ragged", _edit(lambda d: d["covariance"]["matrix"][5].pop()),
     r"covariance\.matrix: expected 17 rows of 17 numbers \(one per name\), found 17 rows of 16 or 17"),
    ("renamed", _edit(lambda d: d["covariance"]["names"].__setitem__(0, "Alpha")),
     r"covariance\.names: expected the parameter and geometry names \(alpha, .*, slider_out_of_plane_mm\), "
     r"each once, in any order, found missing alpha; unknown Alpha"),
    ("a-name-twice", _edit(lambda d: d["covariance"]["names"].__setitem__(1, "alpha")),
     r"covariance\.names: expected .*, found missing beta; twice alpha"),
    ("names-missing", _edit(lambda d: d["covariance"].pop("names")),
     r"covariance\.names: expected a list of the 17 parameter and geometry names, found missing"),
    ("std-disagrees", _edit(lambda d: d["std"].__setitem__("eta", 2 * d["std"]["eta"])),
     r"std\.eta: expected sqrt of its variance in covariance\.matrix, [0-9.e-]+ \(to a relative 1e-06; edit both "
     r"together\), found [0-9.e-]+"),
    ("scaled-without-std", _edit(lambda d: _set_cov(d, 2 * _cov(d))),
     r"std\.alpha: expected sqrt of its variance in covariance\.matrix, [0-9.e-]+ .*, found [0-9.e-]+"),
    ("negative-std", _edit(lambda d: d["std"].__setitem__("mu", -d["std"]["mu"])),
     r"std\.mu: expected a standard deviation >= 0 or null, found -[0-9.e-]+"),
    # --- the process noise: inside the search box -----------------------------------------------------
    ("q-999", _edit(lambda d: d["noise"].__setitem__("process_q", [999, d["noise"]["process_q"][1]])),
     r"noise\.process_q: expected two numbers \[q_theta, q_r\] within the process-noise search's box, q_theta in "
     r"\[0\.0001, 3\] rad s\^-1\.5 and q_r in \[1e-06, 0\.03\] m s\^-1\.5, found q_theta = 999"),
    ("q-below-the-floor", _edit(lambda d: d["noise"].__setitem__("process_q", [1e-4, 1e-8])),
     r"noise\.process_q: expected two numbers .*, found q_r = 1e-08"),
    ("q-rule-number", _edit(lambda d: d["noise"].__setitem__("process_q_rule", 3)),
     r"noise\.process_q_rule: expected a string, found 3 \(int\)"),
    # --- the other fields ---------------------------------------------------------------------------------
    ("plane-u-edited", _edit(lambda d: d["geometry"].__setitem__("plane_u", [1.0, 0.0, 0.0])),
     r"geometry\.plane_u: expected \[0\.8[0-9]+, 0\.5[0-9]+, 0\], as geometry\.yaw_rad gives \(written for the "
     r"reader: edit geometry\.yaw_rad, and change or drop this one\), found \[1\.0, 0\.0, 0\.0\]"),
    ("theta-offset-edited", _edit(lambda d: d["theta_convention"].__setitem__("offset_rad", 0.1)),
     r"theta_convention\.offset_rad: expected -?[0-9.e-]+, as encoder\.offset_rad gives \(written for the reader: "
     r"edit encoder\.offset_rad, and change or drop this one\), found 0\.1"),
    ("derived-string", _edit(lambda d: d["derived"].__setitem__("zeta_q", "0.0008")),
     r"derived\.zeta_q: expected a number, found '0\.0008' \(str\)"),
    ("correlation-above-1", _edit(lambda d: d["correlation"]["matrix"][0].__setitem__(1, 1.5)),
     r"correlation\.matrix: expected correlations in \[-1, 1\] or null, found 1\.5"),
    ("status-number", _edit(lambda d: d["parameter_status"].__setitem__("mu", 1)),
     r"parameter_status\.mu: expected a string, found 1 \(int\)"),
    ("interval-reversed", _edit(lambda d: d["interval_95"].__setitem__("mu", [0.6, 0.5])),
     r"interval_95\.mu: expected \[low, high\] with low <= high, found \[0\.6, 0\.5\]"),
    ("interval-one-number", _edit(lambda d: d["interval_95"].__setitem__("eta", 0.01)),
     r"interval_95\.eta: expected \[low, high\]: two finite numbers, or null, found 0\.01"),
    ("interval-unknown-name", _edit(lambda d: d["interval_95"].__setitem__("Mu", [0.0, 1.0])),
     r"interval_95\.Mu: expected one of the known keys of interval_95 \(did you mean 'mu'\?\), found an unknown key"),
    # --- the file: size and nesting bounded before json.loads --------------------------------------------
    ("200000-brackets", _bad_nesting,
     rf"file: expected JSON nested at most {MAX_DEPTH} levels deep \(calibration\.json's deepest is 6\), "
     r"found 200001 levels"),
    ("a-5000-digit-integer", _huge_int, r"file: expected valid JSON, found Exceeds the limit \(4300 digits\).*"),
    ("over-16-MiB", lambda d: json.dumps(d) + " " * MAX_BYTES,
     r"file: expected a calibration\.json of at most 16 MiB \(a calibration is a few KB\), found 16,7[0-9,]+ bytes"),
]


def _make(tmp_path: Path, doc: dict, build) -> Path:
    out = build(copy.deepcopy(doc))
    path = tmp_path / "bad.json"
    if isinstance(out, str):
        path.write_text(out)
    else:
        _write(path, out)
    return path


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_a_bad_calibration_is_refused_in_one_line(case, doc, tmp_path):
    _, build, message = case
    path = _make(tmp_path, doc, build)
    with pytest.raises(DataError) as info:
        read_calibration(path)
    text = str(info.value)
    assert info.value.file == str(path) and "\n" not in text
    assert re.fullmatch(re.escape(f"{path}: ") + message, text), text


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_the_command_line_exits_2_with_the_line_and_writes_nothing(case, doc, tmp_path, short_c3d, capsys):
    _, build, message = case
    path = _make(tmp_path, doc, build)
    before = sorted(os.listdir(tmp_path))
    code = main(["estimate", str(short_c3d), "--calibration", str(path), "--out", str(tmp_path / "e.csv")])
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert code == 2 and len(lines) == 1, err
    assert re.fullmatch(re.escape(f"pendulum-mhe: error: {path}: ") + message, lines[0]), lines[0]
    assert sorted(os.listdir(tmp_path)) == before


def test_the_process_noise_box_is_inclusive_and_the_search_result_reads(doc, tmp_path):
    # identify's own level is inside the box by construction (a bounded search); the corners read too
    for q in ([Q_BOUNDS[0][0], Q_BOUNDS[1][0]], [Q_BOUNDS[0][1], Q_BOUNDS[1][1]], doc["noise"]["process_q"]):
        d = copy.deepcopy(doc)
        d["noise"]["process_q"] = q
        assert read_calibration(_write(tmp_path / "q.json", d)).process_noise.q == tuple(q)


def _same(read, made) -> bool:
    """A calibration read back equals the one identify made, but for ``fit.details`` (the method's own
    figures, kept as JSON: tuples come back as lists, nan != nan); the files' bytes are compared too."""
    return (dataclasses.replace(read, fit=made.fit) == made and read.fit.status.outcome is made.fit.status.outcome
            and str(read.fit.status) == str(made.fit.status) and read.fit.trials == made.fit.trials
            and read.fit.iterations == made.fit.iterations and read.fit.cost == made.fit.cost)


def test_the_file_carries_the_schema_and_a_file_without_it_reads_as_version_1(doc, sample_calibration, tmp_path):
    assert next(iter(doc)) == "schema" and doc["schema"] == SCHEMA == "pendulum-mhe/calibration/1"
    # a file written before the schema key: the writer's output without it (the writer at the commit
    # before added nothing else: checked when this was written, on the sample rig, byte for byte)
    legacy = {k: v for k, v in doc.items() if k != "schema"}
    back = read_calibration(_write(tmp_path / "legacy.json", legacy))
    assert _same(back, sample_calibration) and back.covariance == sample_calibration.covariance
    # and written again it carries the version
    assert json.loads(back.write_json(tmp_path / "again.json").read_text())["schema"] == SCHEMA


def test_a_hand_edit_saved_with_windows_line_ends_and_a_byte_order_mark_reads_the_same(
        sample_calibration, sample_calibration_json, tmp_path):
    text = Path(sample_calibration_json).read_text()
    edited = tmp_path / "notepad.json"
    edited.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    assert _same(read_calibration(edited), sample_calibration)


def test_write_read_write_is_byte_identical(sample_calibration, sample_calibration_json, tmp_path):
    first = Path(sample_calibration_json).read_text()
    back = read_calibration(sample_calibration_json)
    assert _same(back, sample_calibration)
    assert back.write_json(tmp_path / "again.json").read_text() == first


def _rmse_deg(res, ref) -> float:
    e = res["theta_rad"] - ref
    return float(np.degrees(np.sqrt(np.nanmean(e**2))))


def _hand_edited(doc: dict) -> dict:
    """What a person does to a calibration that must still pass: reorder every table's keys, change a
    parameter or two within their std, drop what is optional, scale the covariance by 2 (its std by sqrt 2)."""
    def reorder(x):
        return {k: reorder(x[k]) for k in reversed(list(x))} if isinstance(x, dict) else x

    d = reorder(copy.deepcopy(doc))
    d["parameters"]["mu"] = round(d["parameters"]["mu"], 3)          # 0.04778 -> 0.048: about 1 std
    d["parameters"]["alpha"] = round(d["parameters"]["alpha"], 4)    # 0.07365 -> 0.0737: 0.1 std
    for key in ("schema", "derived", "derived_std", "correlation", "parameter_status", "warnings",
                "theta_convention", "rods", "g"):
        d.pop(key)
    for key in ("plane_u", "plane_normal"):
        d["geometry"].pop(key)
    for key in ("details", "wall_s", "cost", "trials", "iterations"):
        d["fit"].pop(key)
    d["encoder"].pop("rms_rad")
    d["noise"].pop("process_q_rule")
    d["covariance"]["matrix"] = (2 * _cov(d)).tolist()
    d["std"] = {k: None if s is None else s * math.sqrt(2) for k, s in d["std"].items()}
    return d


def test_a_hand_edited_calibration_that_passes_estimates_as_well(doc, holdout, tmp_path):
    original = read_calibration(_write(tmp_path / "original.json", doc))
    edited = read_calibration(_write(tmp_path / "edited.json", _hand_edited(doc)))
    assert edited.parameters.mu == 0.048 and edited.process_noise.q == original.process_noise.q
    assert edited.encoder.offset_rad == original.encoder.offset_rad   # the offset is kept: theta in its zero
    log = holdout.select(stop_s=20.0)
    ref, what = reference_angle(log, original)
    assert what == "encoder"
    a = estimate(log, original, method="ekf", progress=False)
    b = estimate(log, edited, method="ekf", progress=False)
    # the sample's EKF is 0.0027 deg RMS off the encoder (0.0032 over these 20 s); the edits move mu by
    # about one std and alpha by 0.1 std, whose effect on theta is below the marker noise's: 1.5 times the
    # original's error bounds it with room
    assert _rmse_deg(a, ref) < 0.005
    assert _rmse_deg(b, ref) < 1.5 * _rmse_deg(a, ref)
    assert np.all(np.isfinite(b.std("theta_rad")))


def test_the_doubled_covariance_is_what_the_mhe_counts(doc, holdout, tmp_path):
    # the MHE's theta_std counts the calibration's covariance (the "consider" covariance): doubled, it
    # grows everywhere and by less than sqrt(2) (the noise's share is unchanged)
    d = copy.deepcopy(doc)
    d["covariance"]["matrix"] = (2 * _cov(d)).tolist()
    d["std"] = {k: None if s is None else s * math.sqrt(2) for k, s in d["std"].items()}
    log = holdout.select(stop_s=2.0)
    a = estimate(log, read_calibration(_write(tmp_path / "a.json", doc)), progress=False)
    b = estimate(log, read_calibration(_write(tmp_path / "b.json", d)), progress=False)
    ratio = b.std("theta_rad") / a.std("theta_rad")
    assert np.all(ratio >= 1 - 1e-9) and np.all(ratio <= math.sqrt(2)) and np.median(ratio) > 1.001


# --- a seeded fuzz: random mutations of the sample calibration ----------------------------------------
# (hypothesis is not in the environment: seeded numpy mutations instead, each reproducible by its index)

_POOL = (None, True, False, 0, -1, 1, 2.5, -1e-9, 1e308, -1e308, math.nan, math.inf, "", "x", "0.0737",
         [], {}, [0, 0, 0], [0.1, 0.01], {"a": 1}, [[1, 2], [3]])


def _paths(x, here=()):
    """Every place in a parsed document: tuples of keys and indices (the root is ())."""
    yield here
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*here, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, (*here, i))


def _mutate(d: dict, rng: np.random.Generator):
    """One random edit of ``d`` (in place) or of its text; returns the document or the JSON text."""
    paths = [p for p in _paths(d) if p]
    # the covariance's 289 entries and fit.details would take most draws: pick a table first, then a place in it
    top = list(d)[int(rng.integers(len(d)))]
    inside = [p for p in paths if p[0] == top]
    path = inside[int(rng.integers(len(inside)))]
    *head, last = path
    parent = d
    for k in head:
        parent = parent[k]
    kind = int(rng.integers(8))
    if kind == 0:                                             # drop the key or the element
        del parent[last]
    elif kind == 1 and isinstance(last, str):                 # rename: a case, a typo, a suffix
        new = rng.choice([last.upper(), last.capitalize(), last[:-1], last + "s", last.replace("_", "")])
        parent[str(new)] = parent.pop(last)
    elif kind == 2:                                           # any JSON value of another kind
        parent[last] = copy.deepcopy(_POOL[int(rng.integers(len(_POOL)))])
    elif kind == 3 and _is_num(parent[last]):                 # a number scaled by 1e-3..1e3, or negated
        parent[last] = parent[last] * float(10 ** rng.uniform(-3, 3)) * (-1 if rng.random() < 0.3 else 1)
    elif kind == 4 and _is_num(parent[last]):                 # a number nudged: mostly still in range
        parent[last] = parent[last] * (1 + 0.05 * float(rng.standard_normal()))
    elif kind == 5 and isinstance(parent[last], list) and parent[last]:   # a list one longer
        parent[last].append(copy.deepcopy(parent[last][-1]))
    else:                                                     # the text: cut, a byte changed, brackets
        text = json.dumps(d, indent=1)
        at = int(rng.integers(len(text)))
        how = int(rng.integers(3))
        return (text[:at] if how == 0 else text[:at] + str(rng.choice(list('{}[],:"0e-\\x'))) + text[at + 1:]
                if how == 1 else text[:at] + "[" * int(rng.integers(1, 100)) + text[at:])
    return d


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _read_or_refusal(path: Path):
    """``(calibration, None)`` or ``(None, the DataError)``: any other exception propagates (and fails)."""
    try:
        return read_calibration(path), None
    except DataError as exc:
        return None, exc


def test_every_random_mutation_reads_or_is_refused_in_one_line(doc, holdout, tmp_path):
    rng = np.random.default_rng(2112)
    log = holdout.select(stop_s=1.0)
    read, refused, estimated = 0, 0, 0
    for k in range(400):
        path = _make(tmp_path, doc, lambda d: _mutate(d, rng))
        cal, refusal = _read_or_refusal(path)
        if refusal is not None:
            text = str(refusal)
            assert refusal.file == str(path) and text.startswith(f"{path}: ") and "\n" not in text, (k, text)
            refused += 1
            continue
        read += 1
        if estimated < 10:              # an accepted file estimates: theta finite (the EKF, 1 s)
            theta = estimate(log, cal, method="ekf", progress=False)["theta_rad"]
            assert np.all(np.isfinite(theta)), k
            estimated += 1
    # both sides exercised (93 read and 307 refused with this seed; the split is not the point)
    assert read > 20 and refused > 100, (read, refused)


def test_a_covariance_within_the_tolerance_reads(doc, tmp_path):
    # the tolerance's two sides: the writer's rounding (~1e-15) and another tool's 12-digit print pass,
    # a smallest eigenvalue of -1e-12 of the largest passes (a singular matrix rounded), -1e-8 does not
    # (CASES); 1e-9 is between, with three decades of room on each side
    for edit in (lambda C: _with_smallest_eigenvalue(C, -1e-12), lambda C: _with_smallest_eigenvalue(C, 0.0),
                 lambda C: np.array([[float(f"{x:.12g}") for x in row] for row in C])):
        d = copy.deepcopy(doc)
        _set_cov(d, edit(_cov(d)))
        for name in d["std"]:          # the diagonal moved by the smallest eigenvalue's share: std with it
            if d["std"][name] is not None:
                d["std"][name] = math.sqrt(_cov(d)[_i(d, name), _i(d, name)])
        back = read_calibration(_write(tmp_path / "c.json", d))
        np.testing.assert_allclose(back.covariance["matrix"], _cov(d), rtol=0, atol=0)


def _drawn_edit(d: dict, rng: np.random.Generator) -> dict:
    """A hand edit within bounds, drawn: each parameter retyped to 4 significant digits, the geometry to
    0.01 mm and 1e-6 rad (the fields computed from it, written for the reader, dropped), the process
    noise moved by a factor in [1/2, 2] (kept in the box), a covariance added (a random positive
    semi-definite matrix of rank 12 of the 17, its names shuffled) with its std, the top-level keys shuffled."""
    d = copy.deepcopy(d)
    d["parameters"] = {k: float(f"{x:.4g}") for k, x in d["parameters"].items()}
    geo = d["geometry"]
    for key in ("plane_u", "plane_normal"):
        del geo[key]
    del d["theta_convention"]
    geo["pivot_mm"] = [round(x, 2) for x in geo["pivot_mm"]]
    geo["yaw_rad"] = round(geo["yaw_rad"], 6)
    for key in ("pendulum_along_mm", "pendulum_out_of_plane_mm", "slider_lateral_mm", "slider_out_of_plane_mm"):
        geo[key] = round(geo[key], 2)
    d["noise"]["process_q"] = [float(np.clip(q * 2 ** rng.uniform(-1, 1), lo, hi))
                               for q, (lo, hi) in zip(d["noise"]["process_q"], Q_BOUNDS, strict=True)]
    names = [str(n) for n in rng.permutation([*d["parameters"], "pivot_x_mm", "pivot_y_mm", "pivot_z_mm", "yaw_rad",
                                               "pendulum_along_mm", "pendulum_out_of_plane_mm",
                                               "slider_lateral_mm", "slider_out_of_plane_mm"])]
    scale = np.array([1e-3 * abs(d["parameters"].get(n, 1.0)) for n in names])
    W = rng.standard_normal((17, 12)) * scale[:, None]
    C = W @ W.T
    d["covariance"] = {"names": names, "matrix": C.tolist()}
    d["std"] = {n: math.sqrt(C[i, i]) for i, n in enumerate(names) if n in d["parameters"]}
    return {k: d[k] for k in rng.permutation(list(d))}


@pytest.mark.parametrize("seed", [71, 72])
def test_a_drawn_rig_edited_within_bounds_reads_and_estimates(seed, tmp_path):
    from conftest import drawn_rig

    rr, cal, holdout = drawn_rig(seed, tmp_path / "rig", durations_s=(2.0, 1.0, 4.0, 3.0))
    path = cal.write_json(tmp_path / "calibration.json")
    # the writer's file reads back and is written again byte for byte
    assert read_calibration(path).write_json(tmp_path / "again.json").read_text() == path.read_text()
    rng = np.random.default_rng(seed)
    edited = read_calibration(_write(tmp_path / "edited.json", _drawn_edit(json.loads(path.read_text()), rng)))
    ref, _ = reference_angle(holdout, cal)
    a = estimate(holdout, cal, method="ekf", progress=False)
    b = estimate(holdout, edited, method="ekf", progress=False)
    assert np.all(np.isfinite(b["theta_rad"])) and np.all(np.isfinite(b.std("theta_rad")))
    # the truth's EKF error is the floor (0.105 and 0.0086 deg RMS on seeds 71, 72); the edit's, measured,
    # 1.0004 and 1.03 times it: retyping to 4 digits (<= 5e-4 relative), the process noise within 2x and
    # the covariance (not used by the EKF) change little. A relative error of 1e-3 in omega_s alone
    # takes seed 72 to 0.053 deg (6x), a lost encoder offset to degrees: twice the floor plus 0.02 deg
    # has room for the rounding and still catches an edit the reader got wrong
    assert _rmse_deg(b, ref) < 2 * _rmse_deg(a, ref) + 0.02, (_rmse_deg(a, ref), _rmse_deg(b, ref))


def test_the_nesting_bound_counts_brackets_outside_strings(sample_calibration_json, doc, tmp_path):
    assert _depth(Path(sample_calibration_json).read_bytes()) == 6      # fit.details.stages[i].parameters
    assert _depth(b'{"a": "[[[[{{{{", "b": [[1]], "c": "\\"[["}') == 3    # brackets in strings do not nest
    # at the bound the file is read (fit.details keeps anything); one more level is refused
    def nested(levels: int) -> Path:
        d = copy.deepcopy(doc)
        d["fit"]["details"] = {"deep": "placeholder"}
        text = json.dumps(d).replace('"placeholder"', "[" * levels + "]" * levels)
        path = tmp_path / f"deep{levels}.json"
        path.write_text(text)
        return path

    at_bound = nested(MAX_DEPTH - 3)                # the top table, fit, fit.details: 3 levels above
    assert _depth(at_bound.read_bytes()) == MAX_DEPTH
    assert read_calibration(at_bound).fit.details["deep"] is not None
    with pytest.raises(DataError, match=rf"file: expected JSON nested at most {MAX_DEPTH} levels deep .*, "
                                        rf"found {MAX_DEPTH + 1} levels$"):
        read_calibration(nested(MAX_DEPTH - 2))


@pytest.mark.parametrize("seed", [None, 73])
def test_the_classical_method_s_file_reads_back_byte_for_byte(seed, short_rig, tmp_path):
    # the other writer (identify --method classical: no covariance, its own fit.details): inside the
    # schema too, on the short rig and on a drawn one
    from identification import classical_calibration
    from pendulum_rig import read_rig

    from conftest import drawn_rig

    if seed is None:
        manifest = short_rig.manifest
    else:
        drawn_rig(seed, tmp_path / "rig", durations_s=(2.0, 1.0, 4.0, 3.0))
        manifest = tmp_path / "rig" / "rig.toml"
    path = classical_calibration(read_rig(manifest)).write_json(tmp_path / "classical.json")
    assert json.loads(path.read_text())["schema"] == SCHEMA
    assert read_calibration(path).write_json(tmp_path / "again.json").read_text() == path.read_text()
