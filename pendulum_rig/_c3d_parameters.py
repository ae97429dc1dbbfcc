"""The header block and the parameter section of a C3D file, read in pure Python.

As the C3D specification defines them (c3d.org, *The C3D File Format*:
"Header Section", "The Parameter Section"), in 512-byte blocks numbered from 1:

* the header, block 1: 16-bit words; byte 1 points to the first block of the
  parameter section, byte 2 is the key 0x50 (the words that repeat the
  parameters are checked by :func:`pendulum_rig._c3d_layout.check_c3d`);
* the parameter section: 4 bytes (two ignored, the number of blocks of the
  section, the processor type: 84 Intel, 85 DEC, 86 SGI/MIPS), then group and
  parameter records, each with a next-pointer to the next record, until a
  next-pointer of 0 or a name length of 0.

Every record is followed with every byte kept inside the section, and read
into a :class:`C3DParameter`; a record that does not fit is a
:class:`~pendulum_rig.errors.DataError` naming the file, the section and the
record (what ezc3d would otherwise trust, and crash on).

The processor type sets the number formats of the whole file: Intel is
little-endian with IEEE floats; DEC (VAX) is little-endian with VAX F
floats (the two 16-bit halves swapped and the exponent biased by 2 more: the
IEEE value of the swapped bytes divided by 4); SGI/MIPS is big-endian with
IEEE floats. All three are read here (:func:`decode_floats`,
:func:`encode_floats`); ezc3d 1.7.2 refuses MIPS files, so they are refused
with a message that says so.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from .errors import DataError

__all__ = ["C3DParameter", "PROCESSORS", "decode_floats", "encode_floats"]

#: Processor types of the parameter section's 4th byte.
PROCESSORS: dict[int, str] = {84: "Intel", 85: "DEC", 86: "SGI/MIPS"}
_EZC3D_READS = (84, 85)  # ezc3d 1.7.2: "MIPS processor type not supported yet"

_BLOCK = 512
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


def _bytes(n: int) -> str:
    return f"{n:,} byte" + ("" if n == 1 else "s")


def _looks_like_text(head: bytes) -> bool:
    sample = head[:64]
    return bool(sample) and all(32 <= c < 127 or c in (9, 10, 13) for c in sample)


def _read_parameter_section(p: Path, size: int | None) -> tuple[int, bytes, _Codec, dict, int, int]:
    """The header block and the parameter section of ``p``, read and walked.

    Returns ``(size, header, codec, parameters, parameter_start, parameter_end)``;
    raises :class:`DataError` as :func:`pendulum_rig._c3d_layout.check_c3d` documents
    for the header's key and pointer and the parameter section.
    """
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
    return size, head, codec, params, pstart, pend


def _check_key(p: Path, head: bytes) -> None:
    if _looks_like_text(head):
        text = head[:24].decode("ascii", "replace").splitlines()[0] if head[:24].strip() else ""
        raise DataError(p, "header", "a C3D file (byte 2 the key 0x50)", f"text ({text!r}...): not a C3D file")
    if head[1] != 0x50:
        raise DataError(p, "header", "a C3D file (byte 2 the key 0x50)", f"0x{head[1]:02X}: not a C3D file")
    if head[0] < 2:
        raise DataError(
            p, "header", "byte 1 pointing to the parameter section (block 2 or later)",
            f"{head[0]}: the file is damaged"
        )


def _walk(p: Path, sec: bytes, pstart: int, codec: _Codec) -> dict[str, dict[str, C3DParameter]]:
    """Follow the records of the parameter section; every byte stays inside it."""
    end = len(sec)
    pos = 4
    groups: dict[int, tuple[str, int]] = {}  # id -> (name, file offset)
    raw_params: list[tuple[int, str, int, tuple[int, ...], int, bytes, int]] = []
    while True:
        if pos + 2 > end:
            _fail(
                p, "", f"records ending with a next-pointer of 0 within its {end // _BLOCK} blocks",
                f"the records run to the section's end ({_at(pstart, end)})",
            )
        if struct.unpack_from("b", sec, pos)[0] == 0:  # a name length of 0 ends the section (ezc3d stops there too)
            break
        gid, name, offset, rec_end, what, (kind, dims, data_at, dlen_at) = _record(p, sec, pstart, codec, pos, groups)
        if gid < 0:
            _add_group(p, pstart, groups, gid, name, pos, what)
        else:
            raw_params.append((gid, name, kind, dims, pos, sec[data_at:dlen_at], data_at))
        if offset == 0:
            break
        pos = rec_end
    return _parameters(p, pstart, codec, groups, raw_params)


def _at(pstart: int, i: int) -> str:
    """Where byte `i` of the section is in the file, for the messages."""
    return f"byte {pstart + i:,}"


def _fail(p: Path, field: str, expected: str, found: str) -> NoReturn:
    """Raise the DataError of the parameter section, naming the record `field` (none: the section)."""
    raise DataError(p, f"{_SECTION}{': ' + field if field else ''}", expected, found)


def _record(
    p: Path, sec: bytes, pstart: int, codec: _Codec, pos: int, groups: dict[int, tuple[str, int]]
) -> tuple[int, str, int, int, str, tuple[int, tuple[int, ...], int, int]]:
    """The record at `pos`: group id, name, next-pointer, end, its name in messages, (type, dims, data range)."""
    dims: tuple[int, ...]
    gid, nlen, name, q, where = _record_name(p, sec, pstart, pos)
    offset = codec.i16(sec, q)
    kind, dims = 0, ()  # a group has neither
    if gid < 0:
        what = f"group {name} ({where})"
        dlen_at = q + 2
        data_at = dlen_at
        parts = f"name {nlen}"
    else:
        owner = groups[gid][0] + ":" if gid in groups else f"group id {gid}: "
        what = f"{owner}{name} ({where})"
        kind, dims, data_at, dlen_at, parts = _parameter_data(p, sec, pstart, q, nlen, what)
    rec_end = _record_end(p, sec, pstart, q, offset, dlen_at, what, parts)
    return gid, name, offset, rec_end, what, (kind, dims, data_at, dlen_at)


def _record_name(p: Path, sec: bytes, pstart: int, pos: int) -> tuple[int, int, str, int, str]:
    """A record's group id, name length, name, next-pointer offset and place, checked to fit the section."""
    end = len(sec)
    n = struct.unpack_from("b", sec, pos)[0]
    gid = struct.unpack_from("b", sec, pos + 1)[0]
    nlen = abs(n)
    where = f"record at {_at(pstart, pos)}"
    if nlen > 127:
        _fail(p, where, "a name of 1 to 127 characters", f"{nlen}")
    q = pos + 2 + nlen  # the next-pointer
    if q + 4 > end:
        _fail(p, where, "a record inside the section", f"its name runs past the section's end ({_at(pstart, end)})")
    raw_name = sec[pos + 2 : q]
    if not all(0x21 <= c < 0x7F for c in raw_name):
        _fail(p, where, "a name of printable ASCII characters", repr(raw_name.decode("latin-1")))
    name = raw_name.decode("ascii")
    if gid == 0:
        _fail(p, f"{name} ({where})", "a group id from -127 to -1 (a group) or 1 to 127 (a parameter)", "0")
    return gid, nlen, name, q, where


def _parameter_data(
    p: Path, sec: bytes, pstart: int, q: int, nlen: int, what: str
) -> tuple[int, tuple[int, ...], int, int, str]:
    """A parameter record's data type, dimensions and data range, checked to fit the section (and ezc3d)."""
    end = len(sec)
    kind = struct.unpack_from("b", sec, q + 2)[0]
    if kind not in _TYPE_NAMES:
        _fail(p, what, "a data type of -1 (character), 1 (byte), 2 (integer) or 4 (float)", f"{kind}")
    nd = sec[q + 3]
    if nd > 7:
        _fail(p, what, "0 to 7 dimensions", f"{nd}")
    if q + 4 + nd > end:
        _fail(p, what, "a record inside the section",
              f"its dimensions run past the section's end ({_at(pstart, end)})")
    dims = tuple(sec[q + 4 : q + 4 + nd])
    if kind == -1 and nd == 0:
        # ezc3d 1.7.2 reads a character scalar out of an empty list of dimensions
        _fail(p, what, "a character parameter with at least one dimension (its length)", "none")
    data_at = q + 4 + nd
    nbytes = abs(kind) * math.prod(dims)
    dlen_at = data_at + nbytes
    parts = f"name {nlen} + {nd} dimensions {list(dims)} + {_bytes(nbytes)} of data"
    if dlen_at >= end:
        _fail(p, what, "data inside the section", f"{parts} run past the section's end ({_at(pstart, end)})")
    return kind, dims, data_at, dlen_at, parts


def _record_end(
    p: Path, sec: bytes, pstart: int, q: int, offset: int, dlen_at: int, what: str, parts: str
) -> int:
    """Where the record ends after its description, checked against the section's end and its next-pointer."""
    end = len(sec)
    dlen = sec[dlen_at]
    rec_end = dlen_at + 1 + dlen
    if dlen > 127:
        # ezc3d reads this byte signed: 128..255 would be a negative length (a crash)
        _fail(p, what, "a description of 0 to 127 characters", f"a description length of {dlen}")
    if rec_end > end:
        _fail(p, what, "a record inside the section",
              f"{parts} + a {dlen}-character description run past its end ({_at(pstart, end)})")
    if offset < 0:
        _fail(p, what, "a next-pointer of 0 (the last record) or pointing forward", f"{offset} (backward)")
    if offset != 0 and q + offset != rec_end:
        _fail(
            p, what,
            f"the record to end where its next-pointer says ({_at(pstart, q + offset)})",
            f"it ends at {_at(pstart, rec_end)} ({parts} + a {dlen}-character description)",
        )
    return rec_end


def _add_group(
    p: Path, pstart: int, groups: dict[int, tuple[str, int]], gid: int, name: str, pos: int, what: str
) -> None:
    """Register a group record; its id and its name must be the only ones."""
    if -gid in groups:
        _fail(p, what, f"one group with id {gid}",
              f"also group {groups[-gid][0]} ({'record at ' + _at(pstart, groups[-gid][1])})")
    if any(g == name for g, _ in groups.values()):
        _fail(p, what, f"one group named {name}", "two")
    groups[-gid] = (name, pos)


def _parameters(
    p: Path, pstart: int, codec: _Codec, groups: dict[int, tuple[str, int]],
    raw_params: list[tuple[int, str, int, tuple[int, ...], int, bytes, int]],
) -> dict[str, dict[str, C3DParameter]]:
    """The parameter records decoded, by group name and name: each in a group of the file, each name once."""
    out: dict[str, dict[str, C3DParameter]] = {g: {} for g, _ in groups.values()}
    for gid, name, kind, dims, pos, raw, data_at in raw_params:
        if gid not in groups:
            have = ", ".join(f"{g} ({-i})" for i, (g, _) in sorted(groups.items())) or "none"
            _fail(p, f"parameter {name} (record at {_at(pstart, pos)})",
                  f"the group id of a group in the file ({have})", f"group id {gid}")
        gname = groups[gid][0]
        if name in out[gname]:
            _fail(p, f"{gname}:{name} (record at {_at(pstart, pos)})", f"one parameter {name} in group {gname}", "two")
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
