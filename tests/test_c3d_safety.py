"""Damaged C3D files: a DataError naming the file and the section, never a crash or garbage.

Every damaged file is made here from the sample's coupled_holdout.c3d (60 s,
2 points, an encoder channel at 2 samples per frame, Intel floats), so no
test file is committed. The DEC and 16-bit integer versions are converted
here with the parameter positions that check_c3d reports.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from mhe.cli import main
from pendulum_rig import _ezc3d_child
from pendulum_rig import c3d as trial_module   # read_c3d and the check it calls live in pendulum_rig.c3d
from pendulum_rig._c3d_layout import check_c3d
from pendulum_rig._c3d_parameters import decode_floats, encode_floats
from pendulum_rig.errors import DataError
from pendulum_rig._isolated import ChildFailed, run_in_child
from conftest import sigint_default
from pendulum_rig.trial import read_c3d, read_trial

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample" / "coupled_holdout.c3d"
BLOCK = 512
DATA_START = 3 * BLOCK  # the sample: header, 2 parameter blocks, then the data


@pytest.fixture(scope="module")
def sample_bytes() -> bytes:
    return SAMPLE.read_bytes()


@pytest.fixture(scope="module")
def sample_trial():
    return read_trial(SAMPLE)


def put(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(bytes(data))
    return path


def refused(path: Path, *fields: str) -> str:
    """The DataError message for `path`, which must start with the path and name every field."""
    with pytest.raises(DataError) as e:
        read_trial(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    for f in fields:
        assert f in msg, msg
    return msg


def set_param(data: bytes, tmp_path: Path, label: str, raw: bytes) -> bytes:
    """`data` with the first bytes of parameter GROUP:NAME's data replaced by `raw`."""
    layout = check_c3d(put(tmp_path, "_layout.c3d", data))
    group, name = label.split(":")
    prm = layout.parameters[group][name]
    b = bytearray(data)
    b[prm.data_at : prm.data_at + len(raw)] = raw
    return bytes(b)


def f32(v: float) -> bytes:
    return np.array([v], dtype="<f4").tobytes()


# ---------------------------------------------------------------------------
# the cases of the issue
# ---------------------------------------------------------------------------


def test_two_bytes_in_the_parameter_section_crash_ezc3d_not_us(sample_bytes, tmp_path):
    b = bytearray(sample_bytes)
    b[1006:1008] = b"\xff\xff"  # ROTATION:DATA_START's high byte and its description length
    bad = put(tmp_path, "coupled_holdout.c3d", b)
    msg = refused(bad, "parameter section", "ROTATION:DATA_START", "description")
    assert "255" in msg
    # the case is real: ezc3d on its own dies on this file (in a child, so that this test survives)
    with pytest.raises(ChildFailed) as e:
        run_in_child(_ezc3d_child.read, str(bad), timeout_s=120)
    assert e.value.signal_name is not None, e.value


@pytest.mark.parametrize(
    "edit, how",
    [
        ("delete", "one 512-byte block short"),
        ("repeat", "one 512-byte block too long"),
    ],
)
@pytest.mark.parametrize("block", [4, 100, 471])  # the first, a middle and the last block of the data
def test_a_data_block_lost_or_repeated(sample_bytes, tmp_path, edit, how, block):
    lo = (block - 1) * BLOCK
    if edit == "delete":
        b = sample_bytes[:lo] + sample_bytes[lo + BLOCK :]
    else:
        b = sample_bytes[: lo + BLOCK] + sample_bytes[lo:]
    bad = put(tmp_path, "coupled_holdout.c3d", b)
    msg = refused(bad, "data section", how, "6001 frames x 2 points x 4 words and 1 analog channel x 2 samples (float)")
    assert "expected 240,040 bytes" in msg
    # without the check ezc3d reads such a file without a word: 11 frames fewer, or the right
    # count of frames shifted by a block
    got = run_in_child(_ezc3d_child.read, str(bad), timeout_s=120)
    assert got["points"].shape[2] in (5990, 6001)


def test_a_few_bytes_lost_or_added_at_the_end(sample_bytes, tmp_path):
    refused(put(tmp_path, "short.c3d", sample_bytes[:-200]), "data section",
            "112 bytes short")  # the data end 88 bytes before the file
    refused(put(tmp_path, "long.c3d", sample_bytes + b"\0" * 100), "data section", "100 bytes too long")
    # the zeros that fill the last block are part of the file: the file ends anywhere in it
    layout = check_c3d(SAMPLE)
    end = layout.data_start + layout.data_bytes
    assert end < len(sample_bytes) and read_trial(put(tmp_path, "trim.c3d", sample_bytes[:end])).n_frames == 6001


@pytest.mark.parametrize(
    "name, data, fields",
    [
        ("empty.c3d", b"", ("file", "empty")),
        ("head.c3d", "header300", ("header", "512-byte header", "300 bytes", "truncated")),
        ("params.c3d", "params900", ("parameter section", "2 blocks", "ends at byte 900", "truncated")),
        ("nodata.c3d", "params1536", ("data section", "found 0")),
        ("text.c3d", b"time_s,PEND_x,PEND_y,PEND_z\n0.0,1.0,2.0,3.0\n" * 20, ("header", "text", "not a C3D file")),
        ("zeros.c3d", b"\0" * 4096, ("header", "0x00", "not a C3D file")),
    ],
)
def test_truncated_empty_and_other_files(sample_bytes, tmp_path, name, data, fields):
    if isinstance(data, str):
        data = sample_bytes[: int(data.lstrip("headrpams"))]  # noqa: B005  (the prefix head/params)
    refused(put(tmp_path, name, data), *fields)


def test_a_parameter_block_lost_or_repeated(sample_bytes, tmp_path):
    gone = sample_bytes[:1024] + sample_bytes[1536:]  # the second block of the parameter section
    refused(put(tmp_path, "gone.c3d", gone), "parameter section")
    twice = sample_bytes[:1536] + sample_bytes[1024:]
    refused(put(tmp_path, "twice.c3d", twice), "data section", "one 512-byte block too long")
    refused(put(tmp_path, "nohead.c3d", sample_bytes[512:]), "header", "byte 1")


# ---------------------------------------------------------------------------
# processor types and storage formats
# ---------------------------------------------------------------------------


def to_dec(data: bytes, tmp_path: Path) -> bytes:
    """An Intel float C3D converted to the DEC format: every float re-encoded, integers as they are."""
    layout = check_c3d(put(tmp_path, "_intel.c3d", data))
    assert layout.is_float and layout.processor == 84
    b = bytearray(data)

    def recode(lo: int, n: int) -> None:
        b[lo : lo + 4 * n] = encode_floats(decode_floats(bytes(b[lo : lo + 4 * n]), 84), 85)

    recode(12, 1)  # header words 7-8, the scale
    recode(20, 1)  # words 11-12, the frame rate
    recode(2 * 152, 18)  # words 153-188, the event times
    b[layout.parameter_start + 3] = 85
    for group in layout.parameters.values():
        for prm in group.values():
            if prm.type == 4:
                recode(prm.data_at, len(prm.value))
    # in float files every data word is a float, the residual-and-mask word too
    recode(layout.data_start, layout.data_bytes // 4)
    return bytes(b)


def to_integer(data: bytes, tmp_path: Path, scale: float = 0.05, analog_scale: float = 2e-5) -> bytes:
    """An Intel float C3D converted to 16-bit integers: coordinates / scale, analogs / ANALOG:SCALE."""
    layout = check_c3d(put(tmp_path, "_float.c3d", data))
    b = bytearray(data)
    b[12:16] = f32(scale)
    for label, value in (("POINT:SCALE", scale), ("ANALOG:SCALE", analog_scale)):
        group, name = label.split(":")
        at = layout.parameters[group][name].data_at
        b[at : at + 4] = f32(value)
    n, per, ch = layout.n_points, layout.analog_per_frame, layout.n_analog
    words = decode_floats(data[layout.data_start : layout.data_start + layout.data_bytes], 84)
    frames = words.reshape(layout.n_frames, 4 * n + per * ch)
    pts = frames[:, : 4 * n].reshape(-1, n, 4)
    out = np.zeros((layout.n_frames, 4 * n + per * ch), dtype="<i2")
    xyz = out[:, : 4 * n].reshape(-1, n, 4)
    missing = pts[:, :, 3] < 0  # the residual word read as a float: -1 marks an invalid point
    xyz[:, :, :3] = np.round(pts[:, :, :3] / scale).astype("<i2")
    xyz[:, :, 3] = np.where(missing, -1, 0)  # residual byte -1, camera mask 0: invalid; else 0, 0
    xyz[missing, :3] = 0
    out[:, 4 * n :] = np.round(frames[:, 4 * n :] / analog_scale).astype("<i2")
    body = out.tobytes()
    end = layout.data_start + len(body)
    padded = -(-end // BLOCK) * BLOCK
    return bytes(b[: layout.data_start]) + body + b"\0" * (padded - end)


def test_dec_file_reads_as_the_intel_one(sample_bytes, sample_trial, tmp_path):
    dec = put(tmp_path, "dec.c3d", to_dec(sample_bytes, tmp_path))
    layout = check_c3d(dec)
    assert layout.processor == 85 and layout.rate_hz == 100.0 and layout.parameters["POINT"]["SCALE"].value == (-1.0,)
    got = read_trial(dec)
    for name in ("PEND", "SLIDER"):
        # DEC floats hold the same 24-bit mantissas: the same numbers exactly
        np.testing.assert_array_equal(got.marker(name), sample_trial.marker(name))
    np.testing.assert_array_equal(got.analog("ENCODER"), sample_trial.analog("ENCODER"))
    np.testing.assert_array_equal(got.time_s, sample_trial.time_s)
    # the block check is the same in DEC
    b = dec.read_bytes()
    refused(put(tmp_path, "dec_cut.c3d", b[: 50 * BLOCK] + b[51 * BLOCK :]), "data section", "one 512-byte block short")


def test_float_codecs_round_trip():
    v = np.array([0.0, 1.0, -1.0, 100.0, -0.15625, 1234.5678, 3.0e-30, -2.5e30])
    for processor in (84, 85, 86):
        back = decode_floats(encode_floats(v, processor), processor)
        np.testing.assert_array_equal(back, v.astype(np.float32).astype(float), err_msg=str(processor))
    # DEC 1.0: 0x4080 0x0000 (exponent 129, the mantissa's hidden bit at 0.5)
    assert encode_floats([1.0], 85) == bytes([0x80, 0x40, 0x00, 0x00])


def test_integer_file_reads_to_its_resolution(sample_bytes, sample_trial, tmp_path):
    scale = 0.05
    path = put(tmp_path, "int.c3d", to_integer(sample_bytes, tmp_path, scale=scale))
    layout = check_c3d(path)
    assert not layout.is_float and layout.data_bytes == 6001 * (2 * 4 + 2) * 2
    got = read_trial(path)
    for name in ("PEND", "SLIDER"):
        a, b = got.marker(name), sample_trial.marker(name)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a, b, atol=scale / 2 + 1e-4, equal_nan=True)  # rounded to the scale
    # the encoder (+-0.4 rad) in steps of 2e-5 rad: within half a step
    np.testing.assert_allclose(got.analog("ENCODER"), sample_trial.analog("ENCODER"), atol=1e-5 + 1e-9, equal_nan=True)
    b = path.read_bytes()
    msg = refused(put(tmp_path, "int_cut.c3d", b[: 20 * BLOCK] + b[21 * BLOCK :]), "data section", "(16-bit integers)")
    assert "one 512-byte block short" in msg


def test_mips_and_unknown_processors_are_refused(sample_bytes, tmp_path):
    b = bytearray(sample_bytes)
    b[BLOCK + 3] = 86
    refused(put(tmp_path, "mips.c3d", b), "parameter section", "processor type", "SGI/MIPS")
    b[BLOCK + 3] = 83
    refused(put(tmp_path, "p83.c3d", b), "parameter section", "processor type", "83")


# ---------------------------------------------------------------------------
# parameters and header fields
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "label, raw, fields",
    [
        ("POINT:USED", (1).to_bytes(2, "little"),
         ("POINT:LABELS", "1 label, one per point", "found 2", "'SLIDER' without data")),
        ("POINT:USED", (3).to_bytes(2, "little"), ("POINT:LABELS", "3 labels", "found 2")),
        ("ANALOG:USED", (2).to_bytes(2, "little"), ("ANALOG:LABELS", "2 labels", "found 1")),
        ("POINT:RATE", f32(0.0), ("POINT:RATE", "a positive frame rate", "0.0")),
        ("POINT:RATE", f32(-100.0), ("POINT:RATE", "a positive frame rate", "-100.0")),
        ("POINT:RATE", f32(math.nan), ("POINT:RATE", "a positive frame rate", "nan")),
        ("POINT:RATE", f32(math.inf), ("POINT:RATE", "a positive frame rate", "inf")),
        ("ANALOG:RATE", f32(150.0), ("ANALOG:RATE", "a whole multiple of POINT:RATE = 100 Hz", "150.0")),
        ("ANALOG:RATE", f32(0.0), ("ANALOG:RATE", "a whole multiple", "0.0")),
        ("POINT:FRAMES", (0).to_bytes(2, "little"), ("POINT:FRAMES", "at least one frame", "0 frames")),
        ("POINT:FRAMES", (6000).to_bytes(2, "little"), ("header words 4-5", "6000 frames", "frames 1 to 6001")),
        ("POINT:SCALE", f32(0.0), ("POINT:SCALE", "non-zero")),
        ("POINT:SCALE", f32(0.1), ("header words 7-8", "integer data")),
        ("POINT:DATA_START", (2).to_bytes(2, "little"), ("header word 9", "2, a copy of POINT:DATA_START", "found 4")),
    ],
)
def test_parameters_the_data_depend_on(sample_bytes, tmp_path, label, raw, fields):
    bad = put(tmp_path, "p.c3d", set_param(sample_bytes, tmp_path, label, raw))
    refused(bad, *fields)


@pytest.mark.parametrize(
    "at, raw, fields",
    [
        (2, (3).to_bytes(2, "little"), ("header word 2 (points)", "2, a copy of POINT:USED", "found 3")),
        (4, (4).to_bytes(2, "little"), ("header words 3 and 10", "found 4 and 2")),
        (6, (5).to_bytes(2, "little"), ("header words 4-5", "6001 frames", "frames 5 to 6001")),
        (16, (5).to_bytes(2, "little"), ("header word 9", "found 5")),
        (12, f32(1.0), ("header words 7-8", "float data")),
        (20, f32(120.0), ("header words 11-12 (frame rate)", "100 Hz", "120.0")),
        (1, b"\x51", ("header", "0x51", "not a C3D file")),
    ],
)
def test_header_fields_must_copy_the_parameters(sample_bytes, tmp_path, at, raw, fields):
    b = bytearray(sample_bytes)
    b[at : at + len(raw)] = raw
    refused(put(tmp_path, "h.c3d", b), *fields)


@pytest.mark.parametrize(
    "offset, raw, fields",
    [
        (0, b"\x00", ("POINT:USED", "none in the file")),  # a name length of 0 ends the section there
        (1, b"\x00", ("USED (record at byte 526)", "group id", "found 0")),
        (1, b"\x09", ("USED (record at byte 526)", "the group id of a group in the file", "group id 9")),
        (2, b"\x01", ("record at byte 526", "printable ASCII", "SED")),
    ],
)
def test_parameter_records(sample_bytes, tmp_path, offset, raw, fields):
    """Damage in the record of POINT:USED (at byte 526)."""
    b = bytearray(sample_bytes)
    b[526 + offset : 526 + offset + len(raw)] = raw
    refused(put(tmp_path, "r.c3d", b), "parameter section", *fields)


@pytest.mark.parametrize(
    "where, raw, fields",
    [
        # POINT:LABELS (record at 539: name length 6, id 1, name, next-pointer at 547, type at 549)
        (549, b"\x03", ("POINT:LABELS (record at byte 539)", "a data type of -1")),
        (550, b"\x09", ("POINT:LABELS", "0 to 7 dimensions", "9")),
        (551, b"\x07", ("POINT:LABELS", "the record to end where its next-pointer says (byte 566)")),
        (547, (200).to_bytes(2, "little"), ("POINT:LABELS", "next-pointer says (byte 747)", "it ends at byte 566")),
        (547, (0xFFF0).to_bytes(2, "little"), ("POINT:LABELS", "backward")),
        (548, b"\x7f", ("POINT:LABELS", "next-pointer says")),
        (565, b"\xff", ("POINT:LABELS", "a description of 0 to 127 characters", "255")),
    ],
)
def test_parameter_record_fields(sample_bytes, tmp_path, where, raw, fields):
    b = bytearray(sample_bytes)
    b[where : where + len(raw)] = raw
    refused(put(tmp_path, "f.c3d", b), "parameter section", *fields)


def test_infinite_and_nan_data(sample_bytes, sample_trial, tmp_path):
    frame_bytes = 40  # 2 points x 4 float words + 1 channel x 2 samples
    at = DATA_START + 17 * frame_bytes + 16  # SLIDER's x in frame 17
    b = bytearray(sample_bytes)
    b[at : at + 4] = f32(math.inf)
    refused(put(tmp_path, "inf.c3d", b), "data section: point 'SLIDER'", "infinite coordinate at frame 17")
    b[at : at + 4] = f32(math.nan)  # a NaN coordinate is a missing sample
    got = read_trial(put(tmp_path, "nan.c3d", b))
    assert np.isnan(got.marker("SLIDER")[17]).all() and not np.isnan(sample_trial.marker("SLIDER")[17]).any()
    b = bytearray(sample_bytes)
    b[DATA_START + 9 * frame_bytes + 36 : DATA_START + 9 * frame_bytes + 40] = f32(-math.inf)  # 2nd sample of frame 9
    refused(put(tmp_path, "ainf.c3d", b), "data section: analog 'ENCODER'", "infinite sample at sample 19")


# ---------------------------------------------------------------------------
# the child process
# ---------------------------------------------------------------------------


def test_a_reader_crash_becomes_a_data_error(sample_bytes, tmp_path, monkeypatch):
    """With the checks switched off, the file of the issue still only gives a DataError."""
    b = bytearray(sample_bytes)
    b[1006:1008] = b"\xff\xff"
    bad = put(tmp_path, "coupled_holdout.c3d", b)
    intact = check_c3d(SAMPLE)
    monkeypatch.setattr(trial_module, "check_c3d", lambda path, size: intact)
    refused(bad, "file", "a C3D file ezc3d can read", "the reader crashed (signal SIG")


def test_a_reader_that_hangs_is_stopped(tmp_path, monkeypatch):
    def stuck(path):
        time.sleep(60)

    monkeypatch.setattr(_ezc3d_child, "read", stuck)
    t0 = time.perf_counter()
    with pytest.raises(DataError) as e:
        read_c3d(SAMPLE, timeout_s=0.5)
    assert time.perf_counter() - t0 < 10
    assert str(e.value).startswith(f"{SAMPLE}: file: ") and "did not finish within 0.5 s" in str(e.value)


def _segfault():
    os.kill(os.getpid(), signal.SIGSEGV)


def _fail(x):
    raise DataError("f.c3d", "field", "this", f"that {x}")


def test_run_in_child_results_errors_and_deaths():
    assert run_in_child(sum, [1, 2, 3], timeout_s=10) == 6
    with pytest.raises(DataError) as e:
        run_in_child(_fail, 7, timeout_s=10)
    assert str(e.value) == "f.c3d: field: expected this, found that 7"  # the exception itself, re-raised
    with pytest.raises(ChildFailed) as e:
        run_in_child(_segfault, timeout_s=10)
    assert e.value.signal_name == "SIGSEGV" and "crashed" in str(e.value)
    with pytest.raises(ChildFailed) as e:
        run_in_child(time.sleep, 30, timeout_s=0.3)
    assert e.value.timed_out


def test_spawned_child_reads_the_same(sample_trial):
    """The path for systems without a safe fork (macOS, Windows): a new interpreter runs the reader module alone."""
    got = run_in_child(_ezc3d_child.read, str(SAMPLE), timeout_s=120, method="spawn", standalone=True)
    assert got["points"].shape == (4, 2, 6001)
    x = got["points"][:3, 1].T
    np.testing.assert_allclose(x, sample_trial.marker("SLIDER"), equal_nan=True)
    with pytest.raises(ChildFailed) as e:
        run_in_child(os.abort, timeout_s=60, method="spawn")  # importable in a new interpreter, unlike _segfault
    assert e.value.signal_name == "SIGABRT"


# ---------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["crash", "deleted", "repeated", "text", "empty", "header"])
def test_inspect_prints_one_line_and_exits_2(sample_bytes, tmp_path, capsys, case):
    b = bytearray(sample_bytes)
    if case == "crash":
        b[1006:1008] = b"\xff\xff"
    elif case == "deleted":
        del b[50 * BLOCK : 51 * BLOCK]
    elif case == "repeated":
        b[50 * BLOCK : 50 * BLOCK] = sample_bytes[50 * BLOCK : 51 * BLOCK]
    elif case == "text":
        b = bytearray(b"time_s,PEND_x\n0,1\n")
    elif case == "empty":
        b = bytearray()
    else:
        b = b[:100]
    bad = put(tmp_path, f"{case}.c3d", b)
    assert main(["inspect", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"pendulum-mhe: error: {bad}: ") and "Traceback" not in err


_FORK_SIGINT = """
import os, signal, sys
from pendulum_rig._isolated import run_in_child
# a Ctrl-C that arrives while the process forks: raised from inside an at-fork callback, where
# Python prints a KeyboardInterrupt and drops it (the interrupt was lost: a batch ran to its end)
os.register_at_fork(after_in_parent=lambda: os.kill(os.getpid(), signal.SIGINT))
try:
    run_in_child(abs, (-3,), timeout_s=30, method="fork")
except KeyboardInterrupt:
    print("interrupted")
    sys.exit(0)
print("not interrupted")
"""


def test_a_ctrl_c_during_the_readers_fork_is_not_lost():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _FORK_SIGINT], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, preexec_fn=sigint_default)
    assert p.stdout.strip() == "interrupted", (p.stdout, p.stderr)
    assert "Exception ignored" not in p.stderr


