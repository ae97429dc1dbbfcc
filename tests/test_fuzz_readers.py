"""Seeded fuzzing of the trial readers: damaged files give a DataError or a sound Trial, nothing else.

Each mutant is a copy of a short trial (3 s of the sample's coupled_holdout,
written here with write_c3d / write_csv / write_nexus_csv) with bytes
flipped, cut, deleted or repeated (512-byte blocks and random lengths), or,
for the CSV layouts, columns swapped, cells replaced by huge, NaN or text
numbers, and rows deleted or repeated. It is read with read_trial in a child
process with a time limit (pendulum_rig._isolated), so that a crash or a hang
is a test failure, not the end of the test run.

The property: read_trial raises DataError, its message starting with the
mutant's path, or returns a Trial whose arrays are finite or NaN, whose times
strictly increase and whose shapes agree.

For later steps (estimation on the accepted mutants with the pre-flight
checks): :func:`mutants` yields ``(description, bytes)`` for a kind and a
seed, :func:`read_mutant` reads one and returns None (refused) or a small
dict with the Trial.
"""

from __future__ import annotations

import functools
import re
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pendulum_rig._c3d_layout import check_c3d
from pendulum_rig.errors import DataError
from pendulum_rig._isolated import ChildFailed, run_in_child
from pendulum_rig.trial import Trial, read_trial, write_c3d, write_csv, write_nexus_csv

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample" / "coupled_holdout.c3d"
KINDS = {"c3d": ".c3d", "csv": ".csv", "nexus": ".csv"}
READ_TIMEOUT_S = 20.0  # one read of a 3 s trial takes ~20-50 ms; 20 s means stuck
BLOCK = 512


# ---------------------------------------------------------------------------
# the files to damage
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def base_trial() -> Trial:
    """The first 3 s of the sample's held-out coupled trial (301 frames, 2 markers, the encoder)."""
    return read_trial(SAMPLE).select(start_s=0.0, stop_s=3.0)


@functools.lru_cache(maxsize=None)
def base_bytes(kind: str) -> bytes:
    """`base_trial` written as `kind` ("c3d", "csv" tidy, "nexus" CSV export)."""
    writer = {"c3d": write_c3d, "csv": write_csv, "nexus": write_nexus_csv}[kind]
    with tempfile.TemporaryDirectory() as tmp:
        return writer(base_trial(), Path(tmp) / f"base{KINDS[kind]}").read_bytes()


# ---------------------------------------------------------------------------
# mutations
# ---------------------------------------------------------------------------


def _region(rng, data: bytes, kind: str) -> tuple[str, int, int]:
    """A part of the file to damage, each as likely: for C3D the header, the
    parameter section, the data section (so that the small first two are hit
    as often as the large last one); for text the header lines or the rows."""
    if kind == "c3d":
        # where the sections are in the undamaged file (an earlier mutation may have broken the pointers)
        layout = _base_layout()
        regions = [("header", 0, BLOCK), ("parameters", BLOCK, layout[0]), ("data", layout[0], len(data))]
    else:
        cut = data.find(b"\n", data.find(b"\n") + 1) + 1  # the first two lines
        regions = [("head", 0, cut), ("rows", cut, len(data))]
    name, lo, hi = regions[rng.integers(len(regions))]
    hi = min(hi, len(data))
    lo = min(lo, max(hi - 1, 0))
    return name, lo, max(hi, lo + 1)


@functools.lru_cache(maxsize=None)
def _base_layout() -> tuple[int]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "base.c3d"
        path.write_bytes(base_bytes("c3d"))
        return (check_c3d(path).data_start,)


def _binary_mutation(rng, data: bytes, kind: str) -> tuple[str, bytes]:
    b = bytearray(data)
    name, lo, hi = _region(rng, data, kind)
    op = rng.integers(9)
    if op == 0:  # a few random bytes
        k = int(rng.integers(1, 5))
        at = sorted(int(i) for i in rng.integers(lo, hi, k))
        for i in at:
            b[i] = int(rng.integers(256))
        return f"{k} random byte(s) in the {name} at {at}", bytes(b)
    if op == 1:  # one bit
        i, bit = int(rng.integers(lo, hi)), int(rng.integers(8))
        b[i] ^= 1 << bit
        return f"bit {bit} of byte {i} ({name}) flipped", bytes(b)
    if op == 2:  # truncated
        n = int(rng.integers(0, len(data)))
        return f"truncated to {n} bytes", bytes(b[:n])
    if op == 3:  # a whole block deleted
        k = int(rng.integers(0, max(1, len(data) // BLOCK)))
        return f"block {k + 1} deleted", bytes(b[: k * BLOCK] + b[(k + 1) * BLOCK :])
    if op == 4:  # a whole block repeated
        k = int(rng.integers(0, max(1, len(data) // BLOCK)))
        return f"block {k + 1} repeated", bytes(b[: (k + 1) * BLOCK] + b[k * BLOCK :])
    if op == 5:  # a random chunk deleted
        i, n = int(rng.integers(lo, hi)), int(rng.integers(1, 2 * BLOCK))
        return f"{n} bytes deleted at {i} ({name})", bytes(b[:i] + b[i + n :])
    if op == 6:  # a random chunk repeated
        i, n = int(rng.integers(lo, hi)), int(rng.integers(1, 2 * BLOCK))
        return f"{n} bytes at {i} ({name}) repeated", bytes(b[: i + n] + b[i:])
    if op == 7:  # a 16-bit word set to an extreme
        i = int(rng.integers(lo, max(lo + 1, hi - 1)))
        v = [b"\x00\x00", b"\xff\xff", b"\x00\x80", b"\xff\x7f", b"\x01\x00"][rng.integers(5)]
        b[i : i + 2] = v
        return f"bytes {i}-{i + 1} ({name}) set to {v.hex()}", bytes(b[: len(data)])
    # a 32-bit word set to a special float (NaN, inf, huge, tiny) at a word boundary
    i = lo + 4 * int(rng.integers(0, max(1, (hi - lo) // 4)))
    v = np.array([np.nan, np.inf, -np.inf, 3e38, 1e-40, -1.0][rng.integers(6)], dtype="<f4").tobytes()
    b[i : i + 4] = v
    return f"float at byte {i} ({name}) set to {np.frombuffer(v, '<f4')[0]!r}", bytes(b[: len(data)])


_CELLS = ["1e308", "-1e308", "1e400", "nan", "NaN", "inf", "-inf", "abc", "", "1,5", "0x10", "1e-400", " ", "--1",
          "99999999999999999999", "1.0.0", "TRUE", "\u00b0", '"3"', "\x00"]


def _text_mutation(rng, data: bytes, kind: str) -> tuple[str, bytes]:
    # latin-1 maps every byte to one character and back: earlier byte damage survives
    lines = data.decode("latin-1").split("\n")
    n = len(lines)
    sep = ","
    head = 5 if kind == "nexus" else 1  # lines before the data rows (Nexus: after the Devices section too)
    op = rng.integers(9)
    if op == 0:  # a cell replaced
        i = int(rng.integers(0, n))
        cells = lines[i].split(sep)
        j = int(rng.integers(len(cells)))
        v = _CELLS[rng.integers(len(_CELLS))]
        cells[j] = v
        lines[i] = sep.join(cells)
        return f"line {i + 1} cell {j + 1} set to {v!r}", "\n".join(lines).encode("latin-1")
    if op == 1:  # two columns swapped on every line
        width = len(lines[head].split(sep)) if n > head else 1
        j, k = (int(x) for x in rng.choice(max(width, 2), 2, replace=False))
        out = []
        for ln in lines:
            cells = ln.split(sep)
            if max(j, k) < len(cells):
                cells[j], cells[k] = cells[k], cells[j]
            out.append(sep.join(cells))
        return f"columns {j + 1} and {k + 1} swapped", "\n".join(out).encode("latin-1")
    if op == 2:  # rows deleted
        k = int(rng.integers(1, 4))
        gone = sorted(int(i) for i in rng.choice(n, min(k, n), replace=False))
        return (f"lines {[g + 1 for g in gone]} deleted",
                "\n".join(ln for i, ln in enumerate(lines) if i not in gone).encode("latin-1"))
    if op == 3:  # a row repeated
        i = int(rng.integers(0, n))
        return f"line {i + 1} repeated", "\n".join(lines[: i + 1] + lines[i:]).encode("latin-1")
    if op == 4:  # two rows swapped
        i, j = (int(x) for x in rng.choice(n, 2, replace=False))
        lines[i], lines[j] = lines[j], lines[i]
        return f"lines {i + 1} and {j + 1} swapped", "\n".join(lines).encode("latin-1")
    if op == 5:  # a header name replaced
        cells = lines[0].split(sep)
        j = int(rng.integers(len(cells)))
        v = ["time_s", "PEND_x", "SLIDER_z", "", "X", "time", "PEND"][rng.integers(7)]
        cells[j] = v
        lines[0] = sep.join(cells)
        return f"header cell {j + 1} set to {v!r}", "\n".join(lines).encode("latin-1")
    if op == 6:  # a number's digits scrambled (stays a number most of the time)
        i = int(rng.integers(head, n)) if n > head else 0
        cells = lines[i].split(sep)
        j = int(rng.integers(len(cells)))
        digits = list(cells[j])
        rng.shuffle(digits)
        cells[j] = "".join(digits)
        lines[i] = sep.join(cells)
        return f"line {i + 1} cell {j + 1} scrambled to {cells[j]!r}", "\n".join(lines).encode("latin-1")
    # byte-level damage: flips, NULs, truncation, deleted and repeated chunks
    return _binary_mutation(rng, data, kind)


def mutants(kind: str, seed: int, n: int) -> Iterator[tuple[str, bytes]]:
    """Damaged copies of the short trial.

    Parameters
    ----------
    kind : {"c3d", "csv", "nexus"}
        The file format (tidy CSV, or a Vicon Nexus CSV export).
    seed : int
        Seed of ``numpy.random.default_rng``: the same seed gives the same mutants.
    n : int
        How many.

    Yields
    ------
    description : str
        What was done, e.g. ``"block 5 deleted"``.
    data : bytes
        The damaged file.
    """
    rng = np.random.default_rng(seed)
    data = base_bytes(kind)
    for _ in range(n):
        k = int(rng.integers(1, 3))  # one or two mutations on top of each other
        desc, out = [], data
        for _ in range(k):
            if len(out) < 16:
                break
            d, out = (_binary_mutation if kind == "c3d" else _text_mutation)(rng, out, kind)
            desc.append(d)
        yield "; ".join(desc), out


# ---------------------------------------------------------------------------
# the property
# ---------------------------------------------------------------------------


def _finite_or_nan(a: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(a) | np.isnan(a)))


def trial_problems(trial: Trial, path: Path) -> list[str]:
    """What is wrong with a Trial a reader returned (empty: nothing)."""
    out = []
    t = trial.time_s
    if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        out.append("time_s not finite and strictly increasing")
    for name, a in trial.markers.items():
        if a.shape != (t.size, 3) or not _finite_or_nan(a):
            out.append(f"marker {name}: shape {a.shape} or values not finite-or-NaN")
    ta = trial.analog_time_s
    if ta.size and (not np.all(np.isfinite(ta)) or not np.all(np.diff(ta) > 0)):
        out.append("analog_time_s not finite and strictly increasing")
    for name, a in trial.analogs.items():
        if a.shape != ta.shape or not _finite_or_nan(a):
            out.append(f"analog {name}: shape {a.shape} or values not finite-or-NaN")
    if not (np.isfinite(trial.rate_hz) and trial.rate_hz > 0):
        out.append(f"rate_hz {trial.rate_hz}")
    if trial.source != str(path):
        out.append(f"source {trial.source!r}")
    return out


def read_mutant(path: Path, *, timeout_s: float = READ_TIMEOUT_S, reasons: Counter | None = None) -> dict | None:
    """Read one damaged file as the property demands.

    Parameters
    ----------
    path : Path
    timeout_s : float
        Time allowed to the read.
    reasons : Counter, optional
        Counts the refusals by the section the DataError names (``header``,
        ``parameter section``, ``data section``, ``time_s``...), and ezc3d
        crashes that the child process contained (``ezc3d crashed``: damage
        the checks before reading missed).

    Returns
    -------
    dict or None
        None when read_trial refused it with a DataError starting with the
        path. Else ``trial`` (the Trial), ``n_frames``, ``markers``,
        ``analogs``, ``missing`` (fraction of missing frames per marker),
        ready for a later step to estimate on.

    Raises
    ------
    AssertionError
        Any other exception, a crash or a hang of the reader, a DataError not
        naming the file first, or a Trial with problems.
    """
    try:
        trial = run_in_child(read_trial, path, timeout_s=timeout_s)
    except DataError as e:
        if not str(e).startswith(f"{path}: "):
            raise AssertionError(f"DataError not starting with the path: {e}") from None
        if reasons is not None:
            # by section, not by line or column: "line 12" -> "line N", "column 'PEND_x'" -> "column '...'"
            field = re.sub(r"'[^']*'", "'...'", re.sub(r"\d+", "N", e.field.split(":")[0]))
            reasons["ezc3d crashed" if "the reader crashed" in str(e) else field] += 1
        return None
    except ChildFailed as e:
        raise AssertionError(f"the reader {e}") from None
    except Exception as e:
        raise AssertionError(f"{type(e).__name__} instead of a DataError: {e}") from e
    problems = trial_problems(trial, path)
    if problems:
        raise AssertionError("; ".join(problems))
    return {
        "trial": trial,
        "n_frames": trial.n_frames,
        "markers": trial.marker_names,
        "analogs": tuple(trial.analogs),
        "missing": {k: float(np.isnan(a[:, 0]).mean()) for k, a in trial.markers.items()},
    }


def fuzz(kind: str, seed: int, n: int, tmp_path: Path) -> dict:
    """Read `n` mutants; fail with every mutant that breaks the property, else return counts."""
    failures, counts, reasons = [], Counter(), Counter()
    accepted = []
    t0 = time.perf_counter()
    for i, (desc, data) in enumerate(mutants(kind, seed, n)):
        path = tmp_path / f"m{seed}_{i}{KINDS[kind]}"
        path.write_bytes(data)
        try:
            got = read_mutant(path, reasons=reasons)
        except AssertionError as e:
            failures.append(f"{kind} seed {seed} mutant {i} ({desc}): {e}")
            continue
        finally:
            path.unlink()
        if got is None:
            counts["refused"] += 1
        else:
            counts["accepted"] += 1
            accepted.append({"description": desc, **got})
    counts["seconds"] = round(time.perf_counter() - t0, 1)
    assert not failures, f"{len(failures)} of {n} mutants break the property:\n" + "\n".join(failures[:20])
    return {"counts": dict(counts), "accepted": accepted, "reasons": dict(reasons.most_common())}


# ---------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------


def test_the_base_files_read_back(tmp_path):
    base = base_trial()
    assert 2.9 < base.duration_s <= 3.0 and base.marker_names == ("PEND", "SLIDER") and "ENCODER" in base.analogs
    for kind in KINDS:
        path = tmp_path / f"base{KINDS[kind]}"
        path.write_bytes(base_bytes(kind))
        got = read_mutant(path)
        assert got is not None and got["n_frames"] == base.n_frames, kind
    # the C3D one is the layout the mutations aim at: header, 2 parameter blocks, data
    c3d = tmp_path / "base.c3d"
    layout = check_c3d(c3d)
    assert layout.parameter_start == BLOCK and layout.data_start == 3 * BLOCK


def test_mutants_are_reproducible():
    a = list(mutants("c3d", 5, 20))
    assert a == list(mutants("c3d", 5, 20))
    assert len({d for d, _ in a}) > 10  # and varied
    assert [d for d, _ in mutants("csv", 5, 5)] != [d for d, _ in mutants("csv", 6, 5)]


@pytest.mark.parametrize("kind, n", [("c3d", 300), ("csv", 200), ("nexus", 100)])
def test_fuzz_readers(kind, n, tmp_path):
    out = fuzz(kind, seed=2024, n=n, tmp_path=tmp_path)
    c = out["counts"]
    print(f"{kind}: {n} mutants, {c.get('refused', 0)} refused, {c.get('accepted', 0)} accepted, {c['seconds']} s;",
          "refused for:", out["reasons"])
    assert c.get("refused", 0) > n // 5  # the mutations do damage


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fuzz_readers_long(kind, seed, tmp_path):
    out = fuzz(kind, seed=seed, n=1500, tmp_path=tmp_path)
    print(kind, seed, out["counts"], out["reasons"])
