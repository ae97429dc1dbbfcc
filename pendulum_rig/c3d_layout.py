"""The structure of a C3D file, read and checked in pure Python.

ezc3d (the C3D reader the package uses) trusts every count and pointer in a
file. A damaged parameter record can make it allocate gigabytes and crash the
interpreter (a description length of 255 where the record has none: a
segmentation fault), and a data section that lost or gained a 512-byte block
is read without a word, as garbage. :func:`check_c3d` therefore reads the
header and the parameter section itself, as the C3D specification defines
them (c3d.org, *The C3D File Format*: "Header Section", "The Parameter
Section", "The 3D Point Data Section"), and refuses, with a
:class:`~pendulum_rig.errors.DataError` naming the file, the section and the
field, any file that ezc3d could not read as the file means it. Only the
header and the parameter section are read (at most 128 kB); the data section
is checked by its size.

Layout of a C3D file (512-byte blocks, numbered from 1):

* the header, block 1: 16-bit words; byte 1 points to the first block of the
  parameter section, byte 2 is the key 0x50; word 2 the number of points,
  word 3 the analog samples per frame (all channels), words 4-5 the first and
  last frame, words 7-8 the point scale (float; negative: the data are
  floats), word 9 the first block of the data section, word 10 the analog
  samples per channel per frame, words 11-12 the frame rate (float);
* the parameter section: 4 bytes (two ignored, the number of blocks of the
  section, the processor type: 84 Intel, 85 DEC, 86 SGI/MIPS), then group and
  parameter records, each with a next-pointer to the next record, until a
  next-pointer of 0 or a name length of 0;
* the data section: per frame, each point as 4 words (x, y, z, residual and
  camera mask), then the analog samples; words are 16-bit integers when
  POINT:SCALE > 0 and 32-bit floats when it is negative.

The processor type sets the number formats of the whole file: Intel is
little-endian with IEEE floats; DEC (VAX) is little-endian with VAX F
floats (the two 16-bit halves swapped and the exponent biased by 2 more: the
IEEE value of the swapped bytes divided by 4); SGI/MIPS is big-endian with
IEEE floats. All three are read here; ezc3d 1.7.2 refuses MIPS files, so they
are refused with a message that says so.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataError

__all__ = ["C3DParameter", "C3DLayout", "check_c3d", "PROCESSORS", "decode_floats", "encode_floats"]

#: Processor types of the parameter section's 4th byte.
PROCESSORS: dict[int, str] = {84: "Intel", 85: "DEC", 86: "SGI/MIPS"}
_EZC3D_READS = (84, 85)  # ezc3d 1.7.2: "MIPS processor type not supported yet"

_BLOCK = 512
_MAX_FRAMES = 65535  # POINT:FRAMES is 16-bit; longer files use vendor parameters (below)
_TYPE_NAMES = {-1: "character", 1: "byte", 2: "16-bit integer", 4: "float"}
_SECTION = "parameter section"


@dataclass(frozen=True)
class C3DParameter:
    """One parameter record of the parameter section.

    Attributes
    ----------
    group, name : str
        Group and parameter names as stored (upper case by convention).
    type : int
        -1 character, 1 byte, 2 16-bit integer, 4 float.
    dims : tuple of int
        Dimensions (Fortran order; for characters the first is the length of
        each string). Empty for a scalar.
    record_at, data_at : int
        Byte offsets in the file of the record and of its data.
    value : tuple
        The data: strings (trailing blanks removed) for character
        parameters, else the numbers in storage order (integers as stored,
        signed; see :meth:`count`).
    """

    group: str
    name: str
    type: int
    dims: tuple[int, ...]
    record_at: int
    data_at: int
    value: tuple

    @property
    def label(self) -> str:
        """``GROUP:NAME``, as error messages name the parameter."""
        return f"{self.group}:{self.name}"

    def count(self, i: int = 0) -> int | float:
        """Element `i` read as a count: unsigned for integers (the C3D rule
        for values that cannot be negative), as is for floats."""
        v = self.value[i]
        if self.type == 2:
            return int(v) & 0xFFFF
        if self.type == 1:
            return int(v) & 0xFF
        return v


@dataclass(frozen=True)
class C3DLayout:
    """What :func:`check_c3d` found: the file's structure, all checked.

    Attributes
    ----------
    file_size : int
    processor : int
        84 Intel, 85 DEC, 86 SGI/MIPS.
    parameter_start, parameter_end : int
        Byte range of the parameter section.
    parameters : dict of str to dict of str to C3DParameter
        Group name to parameter name to record.
    n_points, n_frames : int
        POINT:USED and the frame count (POINT:FRAMES, the header's range).
    first_frame : int
        Header word 4 as stored (1-based by the specification, 0 in some files).
    rate_hz : float
        POINT:RATE.
    is_float : bool
        Data stored as floats (POINT:SCALE < 0), else as 16-bit integers.
    n_analog, analog_per_frame : int
        ANALOG:USED and the samples of each channel per frame (0, 0 without
        analog channels).
    analog_rate_hz : float or None
        ANALOG:RATE when there are analog channels.
    data_start, data_bytes : int
        Byte offset of the data section and its size.
    labels, analog_labels : tuple of str
        POINT:LABELS (with LABELS2, ...) and ANALOG:LABELS, one per point or channel.
    """

    file_size: int
    processor: int
    parameter_start: int
    parameter_end: int
    parameters: dict[str, dict[str, C3DParameter]]
    n_points: int
    n_frames: int
    first_frame: int
    rate_hz: float
    is_float: bool
    n_analog: int
    analog_per_frame: int
    analog_rate_hz: float | None
    data_start: int
    data_bytes: int
    labels: tuple[str, ...]
    analog_labels: tuple[str, ...]

    @property
    def word_bytes(self) -> int:
        """Bytes per data word: 4 (float) or 2 (16-bit integer)."""
        return 4 if self.is_float else 2


# ---------------------------------------------------------------------------
# numbers in the three processor formats
# ---------------------------------------------------------------------------


def decode_floats(raw: bytes, processor: int) -> np.ndarray:
    """32-bit floats stored in `processor`'s format, as float64.

    Parameters
    ----------
    raw : bytes
        A multiple of 4 bytes.
    processor : int
        84 Intel (IEEE little-endian), 85 DEC (VAX F), 86 SGI/MIPS (IEEE big-endian).

    Returns
    -------
    ndarray of float64

    Notes
    -----
    A VAX F float holds the same bits as an IEEE single once its two 16-bit
    halves are swapped, with an exponent bias of 128 on a mantissa in
    [0.5, 1) instead of 127 on [1, 2): the IEEE reading of the swapped bytes
    is 4 times the VAX value.
    """
    if processor == 86:
        return np.frombuffer(raw, dtype=">f4").astype(float)
    if processor == 85:
        b = np.frombuffer(raw, dtype=np.uint8).reshape(-1, 4)[:, [2, 3, 0, 1]]
        return np.ascontiguousarray(b).view("<f4").ravel().astype(float) / 4.0
    return np.frombuffer(raw, dtype="<f4").astype(float)


def encode_floats(values: Any, processor: int) -> bytes:
    """The inverse of :func:`decode_floats`: floats as 32-bit words in `processor`'s format.

    Values beyond the VAX range (4 times below the IEEE maximum) become
    infinite in the DEC format's IEEE-shaped bits; this is for writing test
    files, not for archiving.
    """
    a = np.asarray(values, dtype=float).ravel()
    if processor == 86:
        return a.astype(">f4").tobytes()
    if processor == 85:
        with np.errstate(over="ignore"):
            b = np.frombuffer((a * 4.0).astype("<f4").tobytes(), dtype=np.uint8).reshape(-1, 4)
        return np.ascontiguousarray(b[:, [2, 3, 0, 1]]).tobytes()
    return a.astype("<f4").tobytes()


class _Codec:
    """Integers and floats of one processor format, read from a buffer."""

    def __init__(self, processor: int):
        self.processor = processor
        self.order = ">" if processor == 86 else "<"

    def i16(self, buf: bytes, at: int) -> int:
        return struct.unpack_from(self.order + "h", buf, at)[0]

    def u16(self, buf: bytes, at: int) -> int:
        return struct.unpack_from(self.order + "H", buf, at)[0]

    def f32(self, buf: bytes, at: int) -> float:
        return float(decode_floats(buf[at : at + 4], self.processor)[0])

    def values(self, kind: int, raw: bytes) -> tuple:
        if kind == 1:
            return tuple(int(v) for v in np.frombuffer(raw, dtype=np.int8))
        if kind == 2:
            return tuple(int(v) for v in np.frombuffer(raw, dtype=self.order + "i2"))
        return tuple(float(v) for v in decode_floats(raw, self.processor))


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def _bytes(n: int) -> str:
    return f"{n:,} byte" + ("" if n == 1 else "s")


def _looks_like_text(head: bytes) -> bool:
    sample = head[:64]
    return bool(sample) and all(32 <= c < 127 or c in (9, 10, 13) for c in sample)


def _blocks_word(k: int) -> str:
    words = {1: "one", 2: "two", 3: "three"}
    return f"{words.get(k, str(k))} 512-byte block" + ("" if k == 1 else "s")


def check_c3d(path: str | Path, size: int | None = None) -> C3DLayout:
    """Read and check the header and parameter section of a C3D file.

    Parameters
    ----------
    path : str or Path
        The file.
    size : int, optional
        Its size in bytes, if already known.

    Returns
    -------
    C3DLayout

    Raises
    ------
    DataError
        Naming the file and the section (``header``, ``parameter section``,
        ``parameter section: GROUP:NAME``, ``data section``) and what is wrong:

        - header: shorter than 512 bytes; byte 1 not a block after the
          header; byte 2 not the key 0x50; words 2, 3, 4-5, 7-8, 9, 10, 11-12
          not the copies of the parameters they must repeat;
        - parameter section: past the end of the file; processor type not 84,
          85 or 86 (86 is refused: ezc3d cannot read it); a record whose name
          length, group id, next-pointer, data type (-1, 1, 2, 4), dimensions
          (0 to 7) or description does not fit the section, or whose
          next-pointer does not point where the record ends; a parameter of a
          group that is not there; repeated names; a required parameter
          (POINT:USED, SCALE, RATE, DATA_START, FRAMES, LABELS; ANALOG:USED
          and, with analog channels, ANALOG:RATE, LABELS, SCALE, OFFSET)
          missing, of the wrong type or empty; POINT:RATE not a positive
          number; no frames; a LABELS count that differs from USED; an analog
          rate that is not a whole multiple of the frame rate;
        - data section: the file too short or too long for the frames,
          points and analog samples the parameters announce (a block lost or
          repeated), or starting inside the parameter section.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            if size is None:
                size = f.seek(0, 2)
                f.seek(0)
            head = f.read(_BLOCK)
            if len(head) < _BLOCK:
                what = "an empty file" if not head else f"{_bytes(len(head))}: the file is truncated"
                if head and (head[1:2] != b"\x50" or _looks_like_text(head)):
                    what = f"{_bytes(len(head))}: not a C3D file"
                raise DataError(p, "header", "a C3D file starting with a 512-byte header", what)
            _check_key(p, head)
            pblock = head[0]
            pstart = (pblock - 1) * _BLOCK
            f.seek(pstart)
            phead = f.read(4)
            if len(phead) < 4:
                raise DataError(
                    p, _SECTION, f"a parameter section at block {pblock} (byte {pstart:,}) as header byte 1 says",
                    f"the file ends at byte {size:,} (truncated)",
                )
            nblocks, processor = phead[2], phead[3]
            if processor not in PROCESSORS:
                raise DataError(
                    p, f"{_SECTION}: processor type (byte 4)",
                    "84 (Intel), 85 (DEC) or 86 (SGI/MIPS)", f"{processor}: the file is damaged",
                )
            if nblocks < 1:
                raise DataError(p, f"{_SECTION}: block count (byte 3)", "at least 1 block", "0")
            pend = pstart + nblocks * _BLOCK
            f.seek(pstart)
            section = f.read(nblocks * _BLOCK)
    except OSError as e:
        raise DataError(p, "file", "a readable file", e.strerror or type(e).__name__) from None
    if len(section) < nblocks * _BLOCK:
        raise DataError(
            p, _SECTION, f"{nblocks} blocks of 512 bytes from block {pblock} (bytes {pstart:,} to {pend:,})",
            f"the file ends at byte {size:,} (truncated)",
        )
    if processor not in _EZC3D_READS:
        raise DataError(
            p, f"{_SECTION}: processor type (byte 4)",
            "84 (Intel) or 85 (DEC), the formats ezc3d reads",
            f"{processor} (SGI/MIPS): convert the file to the Intel format",
        )
    codec = _Codec(processor)
    params = _walk(p, section, pstart, codec)
    return _layout(p, size, head, codec, params, pstart, pend)


def _check_key(p: Path, head: bytes) -> None:
    if _looks_like_text(head):
        text = head[:24].decode("ascii", "replace").splitlines()[0] if head[:24].strip() else ""
        raise DataError(p, "header", "a C3D file (byte 2 the key 0x50)", f"text ({text!r}...): not a C3D file")
    if head[1] != 0x50:
        raise DataError(p, "header", "a C3D file (byte 2 the key 0x50)", f"0x{head[1]:02X}: not a C3D file")
    if head[0] < 2:
        raise DataError(
            p, "header", "byte 1 pointing to the parameter section (block 2 or later)", f"{head[0]}: the file is damaged"
        )


def _walk(p: Path, sec: bytes, pstart: int, codec: _Codec) -> dict[str, dict[str, C3DParameter]]:
    """Follow the records of the parameter section; every byte stays inside it."""
    end = len(sec)
    pos = 4
    groups: dict[int, tuple[str, int]] = {}  # id -> (name, file offset)
    raw_params: list[tuple[int, str, int, tuple[int, ...], int, bytes, int]] = []

    def at(i: int) -> str:
        return f"byte {pstart + i:,}"

    def fail(field: str, expected: str, found: str) -> None:
        raise DataError(p, f"{_SECTION}{': ' + field if field else ''}", expected, found)

    while True:
        if pos + 2 > end:
            fail(
                "", f"records ending with a next-pointer of 0 within its {end // _BLOCK} blocks",
                f"the records run to the section's end ({at(end)})",
            )
        n = struct.unpack_from("b", sec, pos)[0]
        if n == 0:  # a name length of 0 ends the section (ezc3d stops there too)
            break
        gid = struct.unpack_from("b", sec, pos + 1)[0]
        nlen = abs(n)
        where = f"record at {at(pos)}"
        if nlen > 127:
            fail(where, "a name of 1 to 127 characters", f"{nlen}")
        q = pos + 2 + nlen  # the next-pointer
        if q + 4 > end:
            fail(where, "a record inside the section", f"its name runs past the section's end ({at(end)})")
        raw_name = sec[pos + 2 : q]
        if not all(0x21 <= c < 0x7F for c in raw_name):
            fail(where, "a name of printable ASCII characters", repr(raw_name.decode("latin-1")))
        name = raw_name.decode("ascii")
        if gid == 0:
            fail(f"{name} ({where})", "a group id from -127 to -1 (a group) or 1 to 127 (a parameter)", "0")
        offset = codec.i16(sec, q)
        if gid < 0:
            what = f"group {name} ({where})"
            dlen_at = q + 2
            parts = f"name {nlen}"
        else:
            owner = groups[gid][0] + ":" if gid in groups else f"group id {gid}: "
            what = f"{owner}{name} ({where})"
            kind = struct.unpack_from("b", sec, q + 2)[0]
            if kind not in _TYPE_NAMES:
                fail(what, "a data type of -1 (character), 1 (byte), 2 (integer) or 4 (float)", f"{kind}")
            nd = sec[q + 3]
            if nd > 7:
                fail(what, "0 to 7 dimensions", f"{nd}")
            if q + 4 + nd > end:
                fail(what, "a record inside the section", f"its dimensions run past the section's end ({at(end)})")
            dims = tuple(sec[q + 4 : q + 4 + nd])
            if kind == -1 and nd == 0:
                # ezc3d 1.7.2 reads a character scalar out of an empty list of dimensions
                fail(what, "a character parameter with at least one dimension (its length)", "none")
            data_at = q + 4 + nd
            nbytes = abs(kind) * math.prod(dims)
            dlen_at = data_at + nbytes
            parts = f"name {nlen} + {nd} dimensions {list(dims)} + {_bytes(nbytes)} of data"
            if dlen_at >= end:
                fail(what, "data inside the section", f"{parts} run past the section's end ({at(end)})")
        dlen = sec[dlen_at]
        rec_end = dlen_at + 1 + dlen
        if dlen > 127:
            # ezc3d reads this byte signed: 128..255 would be a negative length (a crash)
            fail(what, "a description of 0 to 127 characters", f"a description length of {dlen}")
        if rec_end > end:
            fail(what, "a record inside the section", f"{parts} + a {dlen}-character description run past its end ({at(end)})")
        if offset < 0:
            fail(what, "a next-pointer of 0 (the last record) or pointing forward", f"{offset} (backward)")
        if offset != 0 and q + offset != rec_end:
            fail(
                what,
                f"the record to end where its next-pointer says ({at(q + offset)})",
                f"it ends at {at(rec_end)} ({parts} + a {dlen}-character description)",
            )
        if gid < 0:
            if -gid in groups:
                fail(what, f"one group with id {gid}", f"also group {groups[-gid][0]} ({'record at ' + at(groups[-gid][1])})")
            if any(g == name for g, _ in groups.values()):
                fail(what, f"one group named {name}", "two")
            groups[-gid] = (name, pos)
        else:
            raw_params.append((gid, name, kind, dims, pos, sec[data_at:dlen_at], data_at))
        if offset == 0:
            break
        pos = rec_end

    out: dict[str, dict[str, C3DParameter]] = {g: {} for g, _ in groups.values()}
    for gid, name, kind, dims, pos, raw, data_at in raw_params:
        if gid not in groups:
            have = ", ".join(f"{g} ({-i})" for i, (g, _) in sorted(groups.items())) or "none"
            fail(f"parameter {name} (record at {at(pos)})", f"the group id of a group in the file ({have})", f"group id {gid}")
        gname = groups[gid][0]
        if name in out[gname]:
            fail(f"{gname}:{name} (record at {at(pos)})", f"one parameter {name} in group {gname}", "two")
        if kind == -1:
            width = dims[0]
            count = math.prod(dims[1:]) if len(dims) > 1 else 1
            value: tuple = tuple(
                raw[i * width : (i + 1) * width].decode("latin-1").rstrip(" \x00") for i in range(count)
            )
        else:
            value = codec.values(kind, raw)
        out[gname][name] = C3DParameter(gname, name, kind, dims, pstart + pos, pstart + data_at, value)
    return out


# ---------------------------------------------------------------------------
# the parameters the data section depends on
# ---------------------------------------------------------------------------


def _get(
    p: Path, params: dict, group: str, name: str, kinds: tuple[int, ...], *, required: bool = True, n: int = 1
) -> C3DParameter | None:
    """A parameter of one of the data types `kinds` with at least `n` values, or DataError."""
    field = f"{_SECTION}: {group}:{name}"
    prm = params.get(group, {}).get(name)
    if prm is None:
        if required:
            raise DataError(p, field, f"a {' or '.join(_TYPE_NAMES[k] for k in kinds)} parameter", "none in the file")
        return None
    if prm.type not in kinds:
        raise DataError(
            p, field, f"a {' or '.join(_TYPE_NAMES[k] for k in kinds)} parameter", f"a {_TYPE_NAMES[prm.type]} parameter"
        )
    if len(prm.value) < n:
        raise DataError(p, field, f"at least {n} value" + ("" if n == 1 else "s"), f"{len(prm.value)} (dimensions {list(prm.dims)})")
    return prm


def _strings(p: Path, params: dict, group: str, name: str) -> tuple[list[str], str]:
    """A character parameter and its continuations (LABELS, LABELS2, ...)."""
    first = _get(p, params, group, name, (-1,), required=False)
    if first is None:
        return [], f"{group}:{name}"
    values = list(first.value)
    used = [name]
    k = 2
    while f"{name}{k}" in params.get(group, {}):
        more = _get(p, params, group, f"{name}{k}", (-1,))
        values.extend(more.value)
        used.append(f"{name}{k}")
        k += 1
    return values, f"{group}:" + ", ".join(used)


def _numbers(p: Path, params: dict, group: str, name: str, kinds: tuple[int, ...]) -> list:
    first = _get(p, params, group, name, kinds, required=False, n=0)
    if first is None:
        return []
    values = list(first.value)
    k = 2
    while f"{name}{k}" in params.get(group, {}):
        values.extend(_get(p, params, group, f"{name}{k}", kinds, n=0).value)
        k += 1
    return values


def _layout(p: Path, size: int, head: bytes, codec: _Codec, params: dict, pstart: int, pend: int) -> C3DLayout:
    def hw(k: int) -> int:  # header word k (1-based), unsigned
        return codec.u16(head, 2 * (k - 1))

    def field(prm: C3DParameter) -> str:
        return f"{_SECTION}: {prm.label}"

    if "POINT" not in params:
        raise DataError(p, _SECTION, "a POINT group", f"the groups {', '.join(params) or 'none'}")

    used_p = _get(p, params, "POINT", "USED", (1, 2))
    n_points = int(used_p.count())
    if n_points > 32767:
        raise DataError(p, field(used_p), "a number of points up to 32767", f"{n_points}")

    scale_p = _get(p, params, "POINT", "SCALE", (4,))
    scale = scale_p.value[0]
    if not math.isfinite(scale) or scale == 0:
        raise DataError(p, field(scale_p), "a non-zero finite scale (negative: float data)", repr(scale))
    is_float = scale < 0

    rate_p = _get(p, params, "POINT", "RATE", (4,))
    rate = rate_p.value[0]
    if not (math.isfinite(rate) and rate > 0):
        raise DataError(p, field(rate_p), "a positive frame rate in Hz", repr(rate))

    frames_p = _get(p, params, "POINT", "FRAMES", (1, 2, 4))
    n_frames = frames_p.count()
    if frames_p.type == 4 and not (math.isfinite(n_frames) and n_frames == int(n_frames) and 0 <= n_frames):
        raise DataError(p, field(frames_p), "a whole number of frames", repr(n_frames))
    n_frames = int(n_frames)
    if n_frames == 0:
        raise DataError(p, field(frames_p), "at least one frame", "0 frames")
    longer = "LONG_FRAMES" in params["POINT"] or "ACTUAL_END_FIELD" in params.get("TRIAL", {})
    if n_frames >= _MAX_FRAMES and longer:
        raise DataError(
            p, field(frames_p), f"at most {_MAX_FRAMES - 1} frames (ezc3d reads no more than POINT:FRAMES)",
            f"{_MAX_FRAMES} with POINT:LONG_FRAMES or TRIAL:ACTUAL_END_FIELD: a longer recording; split it",
        )

    ds_p = _get(p, params, "POINT", "DATA_START", (1, 2))
    data_block = int(ds_p.count())

    labels, labels_field = _strings(p, params, "POINT", "LABELS")
    if len(labels) != n_points:
        extra = ""
        if len(labels) > n_points:
            extra = f": {', '.join(repr(s) for s in labels[n_points:][:3])}{'...' if len(labels) - n_points > 3 else ''} without data"
        raise DataError(
            p, f"{_SECTION}: {labels_field}", f"{_count(n_points, 'label')}, one per point (POINT:USED = {n_points})",
            f"{len(labels)}{extra}",
        )

    # -- analog channels --------------------------------------------------------
    n_analog, per_frame, arate = 0, 0, None
    alabels: list[str] = []
    if "ANALOG" in params:
        aused_p = _get(p, params, "ANALOG", "USED", (1, 2))
        n_analog = int(aused_p.count())
        if n_analog > 32767:
            raise DataError(p, field(aused_p), "a number of analog channels up to 32767", f"{n_analog}")
        # ezc3d reads these (index 0) whether or not there are channels: none may be empty
        for name in ("RATE", "GEN_SCALE"):
            _get(p, params, "ANALOG", name, (4,), required=n_analog > 0 and name == "RATE")
    if n_analog:
        arate_p = params["ANALOG"]["RATE"]
        arate = arate_p.value[0]
        ratio = arate / rate if math.isfinite(arate) else math.nan
        per_frame = int(round(ratio)) if math.isfinite(ratio) else 0
        if per_frame < 1 or abs(ratio - per_frame) > 1e-6 * ratio:
            raise DataError(
                p, field(arate_p), f"a whole multiple of POINT:RATE = {rate:g} Hz (analog samples per frame)",
                f"{arate!r} Hz",
            )
        alabels, alabels_field = _strings(p, params, "ANALOG", "LABELS")
        if len(alabels) != n_analog:
            raise DataError(
                p, f"{_SECTION}: {alabels_field}", f"{_count(n_analog, 'label')}, one per channel (ANALOG:USED = {n_analog})",
                f"{len(alabels)}",
            )
        # ezc3d scales channel k with SCALE[k] and OFFSET[k], unchecked: both must cover every channel
        for name, kinds in (("SCALE", (4,)), ("OFFSET", (1, 2))):
            values = _numbers(p, params, "ANALOG", name, kinds)
            if len(values) < n_analog:
                raise DataError(
                    p, f"{_SECTION}: ANALOG:{name}", f"{_count(n_analog, 'value')}, one per channel", f"{len(values)}"
                )
            if name == "SCALE" and not all(math.isfinite(v) for v in values):
                raise DataError(p, f"{_SECTION}: ANALOG:SCALE", "finite scales", repr([v for v in values if not math.isfinite(v)][0]))

    # -- the header repeats the parameters ------------------------------------------
    def header_mismatch(words: str, expected: str, found: str) -> None:
        raise DataError(p, f"header {words}", expected, found)

    if hw(2) != n_points:
        header_mismatch("word 2 (points)", f"{n_points}, a copy of POINT:USED", f"{hw(2)}")
    if hw(9) != data_block:
        header_mismatch("word 9 (data start block)", f"{data_block}, a copy of POINT:DATA_START", f"{hw(9)}")
    # without channels only word 3 (all samples) must be 0: word 10 is then meaningless
    if hw(3) != per_frame * n_analog or (n_analog and hw(10) != per_frame):
        header_mismatch(
            "words 3 and 10 (analog samples per frame)",
            f"{per_frame * n_analog} and {per_frame} ({n_analog} channels of ANALOG:USED x {per_frame} samples per frame "
            f"from ANALOG:RATE / POINT:RATE)",
            f"{hw(3)} and {hw(10)}",
        )
    hscale = codec.f32(head, 12)
    if not (math.isfinite(hscale) and hscale != 0 and (hscale < 0) == is_float):
        header_mismatch(
            "words 7-8 (scale)", f"a scale of the sign of POINT:SCALE = {scale:g} ({'float' if is_float else 'integer'} data)",
            f"{hscale!r}",
        )
    hrate = codec.f32(head, 20)
    if not (math.isfinite(hrate) and abs(hrate - rate) <= 1e-6 * rate):
        header_mismatch("words 11-12 (frame rate)", f"{rate:g} Hz, a copy of POINT:RATE", f"{hrate!r}")
    first, last = hw(4), hw(5)
    if last < first or last - first + 1 != n_frames:
        header_mismatch(
            "words 4-5 (first and last frame)", f"a range of {n_frames} frames as POINT:FRAMES says",
            f"frames {first} to {last}",
        )

    # -- the data section ---------------------------------------------------------
    data_start = (data_block - 1) * _BLOCK
    if data_block < 1 or data_start < pend:
        raise DataError(
            p, field(ds_p), f"a block after the parameter section (block {pend // _BLOCK + 1} or later)", f"block {data_block}"
        )
    word = 4 if is_float else 2
    frame_bytes = word * (4 * n_points + n_analog * per_frame)
    data_bytes = n_frames * frame_bytes
    data_end = data_start + data_bytes
    end, rotations = data_end, False
    rot = _rotation_block(p, params, n_frames, rate, data_end)
    if rot is not None:
        end, rotations = max(end, rot[0]), rot[1]
    _check_size(p, size, data_start, data_bytes, end, rotations, n_frames, n_points, n_analog, per_frame, is_float)

    return C3DLayout(
        file_size=size,
        processor=codec.processor,
        parameter_start=pstart,
        parameter_end=pend,
        parameters=params,
        n_points=n_points,
        n_frames=n_frames,
        first_frame=first,
        rate_hz=rate,
        is_float=is_float,
        n_analog=n_analog,
        analog_per_frame=per_frame,
        analog_rate_hz=arate,
        data_start=data_start,
        data_bytes=data_bytes,
        labels=tuple(labels),
        analog_labels=tuple(alabels),
    )


def _rotation_block(p: Path, params: dict, n_frames: int, rate: float, data_end: int) -> tuple[int, bool] | None:
    """Where the file must end when it has a ROTATION group, and whether rotations are stored; None without one.

    Rotations are an ezc3d/Vicon extension. ezc3d reads the ROTATION group
    whenever it is there and needs DATA_START, USED and RATIO or RATE in it.
    Rotations in use are 4x4 matrices and a reliability, 17 floats, RATIO
    times per frame, in their own blocks from ROTATION:DATA_START. ezc3d
    writes the group with USED = 0 into every file and starts the (empty)
    rotation blocks after the point data, one whole block later when the
    point data end on a block boundary: that block of zeros belongs to the
    file.
    """
    if "ROTATION" not in params:
        return None
    used = int(_get(p, params, "ROTATION", "USED", (1, 2)).count())
    start_p = _get(p, params, "ROTATION", "DATA_START", (1, 2))
    ratio_p = _get(p, params, "ROTATION", "RATIO", (1, 2), required=False)
    if ratio_p is None:
        rrate_p = _get(p, params, "ROTATION", "RATE", (4,))
        ratio = rrate_p.value[0] / rate
        if not (math.isfinite(ratio) and ratio == int(ratio) and ratio >= 0):
            raise DataError(p, f"{_SECTION}: ROTATION:RATE", f"a whole multiple of POINT:RATE = {rate:g} Hz", repr(rrate_p.value[0]))
        ratio = int(ratio)
    else:
        ratio = int(ratio_p.count())
    start = (int(start_p.count()) - 1) * _BLOCK
    if used == 0 or ratio == 0:
        # nothing is read there; only ezc3d's own empty block after data that end on a block boundary counts
        padded = -(-data_end // _BLOCK) * _BLOCK
        return (start, False) if start == padded + _BLOCK and padded == data_end else None
    if start < data_end:
        raise DataError(
            p, f"{_SECTION}: ROTATION:DATA_START", f"a block after the point data (which ends at byte {data_end:,})",
            f"block {start_p.count()}",
        )
    return start + n_frames * used * ratio * 17 * 4, True


def _check_size(
    p: Path, size: int, data_start: int, data_bytes: int, end: int, rotations: bool, n_frames: int, n_points: int,
    n_analog: int, per_frame: int, is_float: bool,
) -> None:
    """The file must end in the last block of the data: not before, not a block after."""
    padded = -(-end // _BLOCK) * _BLOCK  # writers fill the last block
    if end <= size <= padded:
        return
    what = f"{data_bytes:,} bytes for {_count(n_frames, 'frame')} x {_count(n_points, 'point')} x 4 words"
    if n_analog:
        what += f" and {_count(n_analog, 'analog channel')} x {_count(per_frame, 'sample')}"
    what += " (float)" if is_float else " (16-bit integers)"
    if rotations:
        what += f", then rotations to byte {end:,}"
    elif end > data_start + data_bytes:
        what += f", then the empty block ezc3d writes before ROTATION:DATA_START, to byte {end:,}"
    found = max(size - data_start, 0)
    if size < end:
        short = padded - size
        how = f"{_blocks_word(short // _BLOCK)} short" if short % _BLOCK == 0 else f"{end - size:,} bytes short"
        raise DataError(p, "data section", what, f"{found:,} ({how}): is the file truncated or edited?")
    extra = size - padded
    how = f"{_blocks_word(extra // _BLOCK)} too long" if extra % _BLOCK == 0 else f"{extra:,} bytes too long"
    raise DataError(p, "data section", what, f"{found:,} ({how}): was a block repeated or data appended?")
