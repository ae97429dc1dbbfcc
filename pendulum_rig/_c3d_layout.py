"""The layout of a C3D file checked against its size, in pure Python.

ezc3d (the C3D reader the package uses) trusts every count and pointer in a
file. A damaged parameter record can make it allocate gigabytes and crash the
interpreter (a description length of 255 where the record has none: a
segmentation fault), and a data section that lost or gained a 512-byte block
is read without a word, as garbage. :func:`check_c3d` therefore reads the
header and the parameter section itself (:mod:`pendulum_rig._c3d_parameters`),
as the C3D specification defines them (c3d.org, *The C3D File Format*:
"Header Section", "The Parameter Section", "The 3D Point Data Section"), and
refuses, with a :class:`~pendulum_rig.errors.DataError` naming the file, the
section and the field, any file that ezc3d could not read as the file means
it. Only the header and the parameter section are read (at most 128 kB); the
data section is checked by its size.

This module owns what the data section depends on: the parameters that size
it (POINT, ANALOG, ROTATION), the header words that must repeat them (word 2
the number of points, word 3 the analog samples per frame (all channels),
words 4-5 the first and last frame, words 7-8 the point scale (float;
negative: the data are floats), word 9 the first block of the data section,
word 10 the analog samples per channel per frame, words 11-12 the frame
rate), and the data section itself: per frame, each point as 4 words (x, y,
z, residual and camera mask), then the analog samples; words are 16-bit
integers when POINT:SCALE > 0 and 32-bit floats when it is negative. The
result is a :class:`C3DLayout`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, overload

from ._c3d_parameters import _BLOCK, _SECTION, _TYPE_NAMES, C3DParameter, _Codec, _read_parameter_section
from .errors import DataError

__all__ = ["C3DLayout", "check_c3d"]

_MAX_FRAMES = 65535  # POINT:FRAMES is 16-bit; longer files use vendor parameters (below)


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
# reading
# ---------------------------------------------------------------------------


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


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
    size, head, codec, params, pstart, pend = _read_parameter_section(p, size)
    return _layout(p, size, head, codec, params, pstart, pend)


# ---------------------------------------------------------------------------
# the parameters the data section depends on
# ---------------------------------------------------------------------------


@overload
def _get(p: Path, params: dict, group: str, name: str, kinds: tuple[int, ...], *, required: Literal[True] = True,
         n: int = 1) -> C3DParameter: ...
@overload
def _get(p: Path, params: dict, group: str, name: str, kinds: tuple[int, ...], *, required: bool,
         n: int = 1) -> C3DParameter | None: ...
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
            p, field, f"a {' or '.join(_TYPE_NAMES[k] for k in kinds)} parameter",
            f"a {_TYPE_NAMES[prm.type]} parameter"
        )
    if len(prm.value) < n:
        raise DataError(p, field, f"at least {n} value" + ("" if n == 1 else "s"),
                        f"{len(prm.value)} (dimensions {list(prm.dims)})")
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
    """The file's layout from its header and parameters, every count checked against the others and the size."""
    # the checks run in this order (POINT, ANALOG, header, data section): the first failure is the one reported
    n_points, scale, is_float, rate, n_frames, ds_p, data_block, labels = _point_parameters(p, params)
    n_analog, per_frame, arate, alabels = _analog_parameters(p, params, rate)
    first = _check_header(p, head, codec, n_points, data_block, n_analog, per_frame, scale, is_float, rate, n_frames)
    data_start, data_bytes = _data_section(
        p, size, params, pend, ds_p, data_block, is_float, n_points, n_analog, per_frame, n_frames, rate
    )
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


def _field(prm: C3DParameter) -> str:
    """The error field naming a parameter: ``parameter section: GROUP:NAME``."""
    return f"{_SECTION}: {prm.label}"


def _point_parameters(
    p: Path, params: dict
) -> tuple[int, float, bool, float, int, C3DParameter, int, list[str]]:
    """POINT:USED, SCALE, RATE, FRAMES, DATA_START and LABELS, checked."""
    if "POINT" not in params:
        raise DataError(p, _SECTION, "a POINT group", f"the groups {', '.join(params) or 'none'}")

    used_p = _get(p, params, "POINT", "USED", (1, 2))
    n_points = int(used_p.count())
    if n_points > 32767:
        raise DataError(p, _field(used_p), "a number of points up to 32767", f"{n_points}")

    scale_p = _get(p, params, "POINT", "SCALE", (4,))
    scale = scale_p.value[0]
    if not math.isfinite(scale) or scale == 0:
        raise DataError(p, _field(scale_p), "a non-zero finite scale (negative: float data)", repr(scale))
    is_float = scale < 0

    rate_p = _get(p, params, "POINT", "RATE", (4,))
    rate = rate_p.value[0]
    if not (math.isfinite(rate) and rate > 0):
        raise DataError(p, _field(rate_p), "a positive frame rate in Hz", repr(rate))

    n_frames = _point_frames(p, params)

    ds_p = _get(p, params, "POINT", "DATA_START", (1, 2))
    data_block = int(ds_p.count())

    labels, labels_field = _strings(p, params, "POINT", "LABELS")
    if len(labels) != n_points:
        extra = ""
        if len(labels) > n_points:
            extra = (f": {', '.join(repr(s) for s in labels[n_points:][:3])}"
                     f"{'...' if len(labels) - n_points > 3 else ''} without data")
        raise DataError(
            p, f"{_SECTION}: {labels_field}", f"{_count(n_points, 'label')}, one per point (POINT:USED = {n_points})",
            f"{len(labels)}{extra}",
        )
    return n_points, scale, is_float, rate, n_frames, ds_p, data_block, labels


def _point_frames(p: Path, params: dict) -> int:
    """POINT:FRAMES, a whole number from 1, and short enough for ezc3d to read the whole recording."""
    frames_p = _get(p, params, "POINT", "FRAMES", (1, 2, 4))
    n_frames = frames_p.count()
    if frames_p.type == 4 and not (math.isfinite(n_frames) and n_frames == int(n_frames) and 0 <= n_frames):
        raise DataError(p, _field(frames_p), "a whole number of frames", repr(n_frames))
    n_frames = int(n_frames)
    if n_frames == 0:
        raise DataError(p, _field(frames_p), "at least one frame", "0 frames")
    longer = "LONG_FRAMES" in params["POINT"] or "ACTUAL_END_FIELD" in params.get("TRIAL", {})
    if n_frames >= _MAX_FRAMES and longer:
        raise DataError(
            p, _field(frames_p), f"at most {_MAX_FRAMES - 1} frames (ezc3d reads no more than POINT:FRAMES)",
            f"{_MAX_FRAMES} with POINT:LONG_FRAMES or TRIAL:ACTUAL_END_FIELD: a longer recording; split it",
        )
    return n_frames


def _analog_parameters(p: Path, params: dict, rate: float) -> tuple[int, int, float | None, list[str]]:
    """ANALOG:USED, RATE, LABELS, SCALE and OFFSET, checked: channels, samples per frame, rate, labels."""
    n_analog, per_frame, arate = 0, 0, None
    alabels: list[str] = []
    if "ANALOG" in params:
        aused_p = _get(p, params, "ANALOG", "USED", (1, 2))
        n_analog = int(aused_p.count())
        if n_analog > 32767:
            raise DataError(p, _field(aused_p), "a number of analog channels up to 32767", f"{n_analog}")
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
                p, _field(arate_p), f"a whole multiple of POINT:RATE = {rate:g} Hz (analog samples per frame)",
                f"{arate!r} Hz",
            )
        alabels, alabels_field = _strings(p, params, "ANALOG", "LABELS")
        if len(alabels) != n_analog:
            raise DataError(
                p, f"{_SECTION}: {alabels_field}",
                f"{_count(n_analog, 'label')}, one per channel (ANALOG:USED = {n_analog})",
                f"{len(alabels)}",
            )
        _check_analog_scaling(p, params, n_analog)
    return n_analog, per_frame, arate, alabels


def _check_analog_scaling(p: Path, params: dict, n_analog: int) -> None:
    """ANALOG:SCALE (finite) and ANALOG:OFFSET (with their continuations) have a value for every channel."""
    # ezc3d scales channel k with SCALE[k] and OFFSET[k], unchecked: both must cover every channel
    for name, kinds in (("SCALE", (4,)), ("OFFSET", (1, 2))):
        values = _numbers(p, params, "ANALOG", name, kinds)
        if len(values) < n_analog:
            raise DataError(
                p, f"{_SECTION}: ANALOG:{name}", f"{_count(n_analog, 'value')}, one per channel", f"{len(values)}"
            )
        if name == "SCALE" and not all(math.isfinite(v) for v in values):
            raise DataError(p, f"{_SECTION}: ANALOG:SCALE", "finite scales",
                            repr([v for v in values if not math.isfinite(v)][0]))


def _check_header(
    p: Path, head: bytes, codec: _Codec, n_points: int, data_block: int, n_analog: int, per_frame: int,
    scale: float, is_float: bool, rate: float, n_frames: int,
) -> int:
    """The header words that repeat the parameters must agree with them; returns the first frame (word 4)."""
    def hw(k: int) -> int:  # header word k (1-based), unsigned
        return codec.u16(head, 2 * (k - 1))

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
            f"{per_frame * n_analog} and {per_frame} ({n_analog} channels of ANALOG:USED x {per_frame} samples per "
            f"frame from ANALOG:RATE / POINT:RATE)",
            f"{hw(3)} and {hw(10)}",
        )
    hscale = codec.f32(head, 12)
    if not (math.isfinite(hscale) and hscale != 0 and (hscale < 0) == is_float):
        header_mismatch(
            "words 7-8 (scale)",
            f"a scale of the sign of POINT:SCALE = {scale:g} ({'float' if is_float else 'integer'} data)",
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
    return first


def _data_section(
    p: Path, size: int, params: dict, pend: int, ds_p: C3DParameter, data_block: int, is_float: bool,
    n_points: int, n_analog: int, per_frame: int, n_frames: int, rate: float,
) -> tuple[int, int]:
    """Where the data section starts and its size in bytes, checked against the parameter section and the file size."""
    data_start = (data_block - 1) * _BLOCK
    if data_block < 1 or data_start < pend:
        raise DataError(
            p, _field(ds_p), f"a block after the parameter section (block {pend // _BLOCK + 1} or later)",
            f"block {data_block}"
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
    return data_start, data_bytes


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
            raise DataError(p, f"{_SECTION}: ROTATION:RATE", f"a whole multiple of POINT:RATE = {rate:g} Hz",
                            repr(rrate_p.value[0]))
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
