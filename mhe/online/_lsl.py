"""Marker streams on the Lab Streaming Layer (LSL): the convention, its reader, and trial replay.

The convention (what motion-capture vendors' LSL bridges publish, after the
XDF "MoCap" meta-data specification): a *marker stream* is one LSL stream of
``type`` ``"MoCap"``, ``channel_format`` float32 or double64, ``nominal_srate``
the camera rate (0: irregular), with

* three channels per marker, x, y, z, each described in
  ``<desc><channels><channel>`` by ``<label>`` (``SLIDER_X``), ``<marker>``
  (``SLIDER``), ``<type>`` (``PositionX``/``PositionY``/``PositionZ``) and
  ``<unit>`` (``millimeters``; ``mm``, ``centimeters``/``cm``,
  ``meters``/``m`` are read too, converted to mm; no unit: mm);
* for a channel with no ``<marker>`` and ``<type>``, the label read as
  ``<marker><sep><axis>``, the separator one of ``_ : . - space`` and the axis
  x, y or z in either case (``SLIDER_x``, ``SLIDER:X``, ``SLIDER.z``);
* optionally a channel labelled ``frame_time_s`` (type ``Time``, unit
  ``seconds``): the frame's own trial time. :func:`replay` adds it; real
  bridges usually do not, and a reader then takes the LSL timestamp;
* NaN in a marker's three channels where it was not tracked;
* any other channel (orientations, analog inputs, a frame counter) ignored.

:func:`marker_stream_info` writes this description; :func:`read_layout` reads
it (from the full info, ``inlet.info()``: a resolver's info has no ``<desc>``)
into a :class:`StreamLayout`; :func:`resolve_marker_stream` finds a stream by
name; :func:`replay` (``pendulum-mhe replay``) publishes a recorded trial as a
marker stream at its own frame times, to run an online consumer without a
camera system.

:func:`import_pylsl` loads pylsl and quiets liblsl's own log lines on stderr:
unless the user has an LSL configuration (the ``LSLAPICFG`` variable, or an
``lsl_api.cfg`` in the working folder, ``~/lsl_api/`` or ``/etc/lsl_api/``,
which liblsl reads in this order, and which then governs), liblsl gets
``[log] level = -3`` (loguru's verbosity: fatal errors only) before its
first use, by ``pylsl.set_config_content`` (liblsl 1.17.7 on), else through
``LSLAPICFG`` naming that one-section file in the temporary folder. Its
``INFO|`` lines ("Loaded default config") and ``ERR|`` lines ("Stream
transmission broke off ... re-connecting" when a replay ends) said what the
package says itself, in its own words and through :mod:`logging` (``stream``
names a silent stream and its return). With this module's logger enabled for
DEBUG (``pendulum-mhe stream -v``) liblsl keeps its INFO level (0), for a user
who wants its own account.
"""

from __future__ import annotations

import contextlib
import logging
import math
import numbers
import os
import re
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig.errors import DataError, name_list
from pendulum_rig.extras import require_extra
from pendulum_rig.progress import ProgressOption, check_progress, line_sink


log = logging.getLogger(__name__)

if TYPE_CHECKING:
    import threading

    from pendulum_rig.trial import Trial

__all__ = ["LINGER_S", "TIME_LABEL", "ReplayResult", "StreamLayout", "import_pylsl", "marker_stream_info",
           "read_layout", "replay", "resolve_marker_stream"]

#: Label of the optional channel carrying each frame's own trial time, s.
TIME_LABEL = "frame_time_s"
#: How long :func:`replay` keeps its outlet open after the last frame (less when every consumer has
#: gone), s: an outlet closed at once discards what it has not yet sent to its inlets.
LINGER_S = 1.0
_UNITS = {"millimeters": 1.0, "millimetres": 1.0, "mm": 1.0, "centimeters": 10.0, "centimetres": 10.0,
          "cm": 10.0, "meters": 1000.0, "metres": 1000.0, "m": 1000.0}
_TIME_UNITS = ("", "s", "seconds", "second", "sec")
_LABEL = re.compile(r"^(.+?)\s*[_:.\- ]\s*([xyz])$", re.IGNORECASE)
_QUIET = "[log]\nlevel = -3\n"            # loguru: 0 INFO, -1 WARNING, -2 ERROR, -3 FATAL
_VERBOSE = "[log]\nlevel = 0\n"
_USER_CONFIGS = ("lsl_api.cfg", "~/lsl_api/lsl_api.cfg", "/etc/lsl_api/lsl_api.cfg")
_FLUSH_EVERY = 64                          # speed=max: frames per network push (one per frame is slow)
_PROGRESS_S = 5.0
_pylsl: ModuleType | None = None


def _user_has_config() -> bool:
    return bool(os.environ.get("LSLAPICFG")) or any(os.access(os.path.expanduser(p), os.R_OK) for p in _USER_CONFIGS)


def import_pylsl() -> ModuleType:
    """Import and return the ``pylsl`` module, liblsl's own log lines quieted (see the module's notes).

    Raises :class:`~pendulum_rig.errors.MissingExtraError` when pylsl is not installed (the ``lsl``
    extra), :class:`~pendulum_rig.errors.DataError` (field ``pylsl``) when its liblsl cannot be
    loaded, with the reason in one line.
    """
    global _pylsl
    if _pylsl is not None:
        return _pylsl
    quiet = not _user_has_config()
    require_extra("lsl", what="online estimation over LSL")   # not installed: the pip install that adds it
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as exc:  # liblsl not found or not loadable
        text = str(exc).strip().splitlines()
        raise DataError(None, "pylsl", "the pylsl package and its liblsl library (pip install pylsl)",
                        f"{type(exc).__name__}: {text[0] if text else 'no message'}") from None
    if quiet:
        config = _VERBOSE if log.isEnabledFor(logging.DEBUG) else _QUIET
        try:
            pylsl.set_config_content(config)
        except (AttributeError, NotImplementedError):   # liblsl < 1.17.7: a config file (read on first use)
            path = Path(tempfile.gettempdir()) / f"pendulum-mhe-lsl_api{'-v' * (config is _VERBOSE)}.cfg"
            with contextlib.suppress(OSError):   # no writable temporary folder: the INFO lines stay
                if not (path.is_file() and path.read_text() == config):
                    (tmp := path.with_suffix(f".{os.getpid()}")).write_text(config)
                    os.replace(tmp, path)
                os.environ["LSLAPICFG"] = str(path)
    _pylsl = pylsl
    return cast(ModuleType, pylsl)


def marker_stream_info(name: str, markers: Sequence[str], rate_hz: float, *, source_id: str | None = None,
                       frame_time: bool = True, unit: str = "millimeters") -> Any:  # a pylsl.StreamInfo
    """The ``pylsl.StreamInfo`` of a marker stream (double64) in the module's convention.

    Parameters
    ----------
    name : str
        Stream name.
    markers : sequence of str
        Marker names: channels ``<M>_X``, ``<M>_Y``, ``<M>_Z`` of each, in order.
    rate_hz : float
        Nominal rate, Hz (0: irregular).
    source_id : str, optional
        LSL source id (an inlet reconnects to a restarted stream of the same
        id); default ``"pendulum-mhe:<name>"``.
    frame_time : bool, optional
        Add the :data:`TIME_LABEL` channel, last (default True).
    unit : str, optional
        The coordinates' ``<unit>``, one the reader knows (default millimeters).

    Returns
    -------
    pylsl.StreamInfo
        (:class:`~pendulum_rig.errors.DataError` for no markers, a repeated
        or empty name, an unknown unit, a bad rate.)
    """
    if not str(name).strip():
        raise DataError(None, "name", "a non-empty LSL stream name", repr(name))
    markers = [str(m) for m in markers]
    if not markers or any(not m.strip() for m in markers) or len(set(markers)) != len(markers):
        raise DataError(None, "markers", "one or more distinct, non-empty marker names", repr(markers))
    if unit.lower() not in _UNITS:
        raise DataError(None, "unit", f"one of {', '.join(_UNITS)}", repr(unit))
    if not (math.isfinite(rate_hz) and rate_hz >= 0):
        raise DataError(None, "rate_hz", "a rate >= 0 Hz (0: irregular)", repr(rate_hz))
    lsl = import_pylsl()
    info = lsl.StreamInfo(name, "MoCap", 3 * len(markers) + bool(frame_time), float(rate_hz), lsl.cf_double64,
                          f"pendulum-mhe:{name}" if source_id is None else source_id)
    channels = info.desc().append_child("channels")
    rows = [(f"{m}_{a}", m, f"Position{a}", unit) for m in markers for a in "XYZ"]
    for label, marker, kind, u in rows + ([(TIME_LABEL, None, "Time", "seconds")] if frame_time else []):
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        if marker is not None:
            ch.append_child_value("marker", marker)
        ch.append_child_value("type", kind)
        ch.append_child_value("unit", u)
    return info


@dataclass(frozen=True)
class StreamLayout:
    """Where each marker's coordinates are in a marker stream's samples (:func:`read_layout`).

    `name`: the stream's; `markers`: each marker's channel indices of x, y, z, in channel order;
    `to_mm`: the factor from the stream's unit to millimetres, per marker (or one float for all);
    `time_channel`: the :data:`TIME_LABEL` channel's index, None when there is none (take the LSL
    timestamp); `rate_hz`: the nominal rate (0: irregular); `channel_count`: channels per sample.
    """

    name: str
    markers: dict[str, tuple[int, int, int]]
    to_mm: dict[str, float] | float
    time_channel: int | None
    rate_hz: float
    channel_count: int

    def marker_mm(self, sample: ArrayLike, marker: str) -> np.ndarray:
        """One marker's x, y, z in a sample (array_like, shape (channel_count,)), mm: an array (3,), NaN in a gap."""
        if marker not in self.markers:
            raise DataError(f"LSL stream {self.name!r}", "marker", f"one of {name_list(self.markers)}", repr(marker))
        scale = self.to_mm[marker] if isinstance(self.to_mm, dict) else self.to_mm
        return cast(np.ndarray, np.asarray(sample, dtype=float)[list(self.markers[marker])] * scale)

    def frame_time_s(self, sample: Any, timestamp: float) -> float:  # sample: a sequence of floats
        """A sample's frame time, s: its :data:`TIME_LABEL` channel, else its LSL `timestamp`."""
        return float(timestamp if self.time_channel is None else sample[self.time_channel])


def _coordinate(i: int, ch: ET.Element, where: str) -> tuple[str, str, float] | Literal["time"] | None:
    """Channel `i`'s (marker, axis, factor to mm); ``"time"`` for :data:`TIME_LABEL`; None: not a coordinate."""
    d = {c.tag.lower(): (c.text or "").strip() for c in ch}
    label, kind, marker, unit = (d.get(k, "") for k in ("label", "type", "marker", "unit"))
    if label.lower() == TIME_LABEL:
        if unit.lower() not in _TIME_UNITS:
            raise DataError(where, f"channel {i} unit", f"seconds ({TIME_LABEL})", repr(unit))
        return "time"
    match = _LABEL.match(label)
    if kind:
        if kind.lower() not in ("positionx", "positiony", "positionz"):
            return None   # an orientation, an analog channel, ...
        axis = kind[-1].lower()
        if not marker and match is None:
            raise DataError(where, f"channel {i} marker", "a <marker> element or a label such as SLIDER_X",
                            f"label {label!r} and no <marker>")
    elif match is None:
        return None
    else:
        axis = match.group(2).lower()
    if unit and unit.lower() not in _UNITS:
        raise DataError(where, f"channel {i} unit", f"a length unit ({', '.join(_UNITS)})",
                        f"{unit!r} (label {label!r})")
    if not marker:
        assert match is not None  # (no <marker>: the label names it, or the error above)
        marker = match.group(1)
    return marker, axis, _UNITS[unit.lower()] if unit else 1.0


def read_layout(info: Any, *, stream_name: str | None = None) -> StreamLayout:
    """Read a marker stream's layout from its description.

    Parameters
    ----------
    info : pylsl.StreamInfo or str
        The stream's full info (``inlet.info()``: a resolver's has no
        ``<desc>``), or its XML (``info.as_xml()``).
    stream_name : str, optional
        The name errors and the layout use; default the info's own.

    Returns
    -------
    StreamLayout

    Raises
    ------
    DataError
        Naming ``LSL stream '<name>'`` and the channel or field at fault: a
        non-numeric channel format, more channel descriptions than channels,
        an unknown unit, a marker without all of x, y and z (or with an axis
        twice, or its axes in different units), no marker at all.
    """
    xml = info if isinstance(info, str) else info.as_xml()
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise DataError(f"LSL stream {stream_name!r}", "info", "the stream's XML description",
                        f"unparsable XML ({exc})") from None
    name = stream_name if stream_name is not None else (root.findtext("name") or "").strip()
    where = f"LSL stream {name!r}"
    fmt = (root.findtext("channel_format") or "").strip()
    if fmt not in ("float32", "double64"):
        raise DataError(where, "channel_format", "float32 or double64 (a marker stream)", repr(fmt))
    count = int(root.findtext("channel_count") or 0)
    channels = root.findall("./desc/channels/channel")
    if len(channels) > count:
        raise DataError(where, "desc/channels", f"at most {count} <channel> elements (channel_count)",
                        f"{len(channels)}")
    axes: dict[str, dict[str, tuple[int, float]]] = {}
    time_channel = None
    for i, ch in enumerate(channels):
        c = _coordinate(i, ch, where)
        if c == "time":
            time_channel = i
        elif c is not None:
            marker, axis, scale = c
            seen = axes.setdefault(marker, {})
            if axis in seen:
                raise DataError(where, f"marker {marker!r}", "one channel per axis",
                                f"two {axis.upper()} channels ({seen[axis][0]} and {i})")
            seen[axis] = (i, scale)
    if not axes:
        labels = [ch.findtext("label") or "?" for ch in channels[:8]] + ["..."] * (len(channels) > 8)
        raise DataError(where, "channels", "the x, y, z channels of at least one marker (<marker> and <type> "
                        "PositionX/Y/Z, or labels such as SLIDER_X)", f"{count} channels, none a marker coordinate"
                        + (f" (labels {', '.join(labels)})" if labels else " (no channel descriptions)"))
    for marker, seen in axes.items():
        if len(seen) < 3:
            have = " and ".join(f"{a.upper()} (channel {j})" for a, (j, _) in sorted(seen.items()))
            raise DataError(where, f"marker {marker!r}", "x, y and z channels (PositionX, PositionY, PositionZ)",
                            f"only {have}")
        if len({f for _, f in seen.values()}) > 1:
            raise DataError(where, f"marker {marker!r} unit", "one unit for x, y and z",
                            ", ".join(f"{a.upper()} x{f:g} to mm" for a, (_, f) in sorted(seen.items())))
    return StreamLayout(name=name, markers={m: (s["x"][0], s["y"][0], s["z"][0]) for m, s in axes.items()},
                        to_mm={m: s["x"][1] for m, s in axes.items()}, time_channel=time_channel,
                        rate_hz=float(root.findtext("nominal_srate") or 0.0), channel_count=count)


#: More sources than a resolution returns (pylsl's buffer: 1024): wait the whole time, collecting all.
_ALL = 1024


def resolve_marker_stream(name: str, *, timeout_s: float, pylsl: ModuleType | None = None,
                          source_id: str | None = None, host: str | None = None) -> Any:
    """Find an LSL stream by name on this machine or the network: exactly one.

    Parameters
    ----------
    name : str
        Stream name.
    timeout_s : float
        How long to look, s (once one is found, 1 s more for others of that name).
    pylsl : module, optional
        The pylsl module (default :func:`import_pylsl`).
    source_id : str, optional, keyword-only
        Only the stream of this source id (``--lsl-source-id``).
    host : str, optional, keyword-only
        Only a stream from this host name (``--lsl-host``).

    Returns
    -------
    pylsl.StreamInfo
        The one stream of that name (and source id, host). It has no
        ``<desc>``: read the layout from ``pylsl.StreamInlet(info).info()``.

    Raises
    ------
    DataError
        None found within `timeout_s`; or more than one (anyone on the
        network can publish a stream of the same name), each named by its
        (host, source_id): pick one with `source_id` or `host`.
    """
    lsl = import_pylsl() if pylsl is None else pylsl
    where = f"LSL stream {name!r}"
    found = list(lsl.resolve_byprop("name", name, 1, float(timeout_s)))
    if found:   # every other source of the name answers within a moment: collect for that long
        found = list(lsl.resolve_byprop("name", name, _ALL, min(float(timeout_s), 1.0))) or found
    unique = {info.uid(): info for info in found}
    picked = [info for info in unique.values()
              if (source_id is None or info.source_id() == source_id) and (host is None or info.hostname() == host)]
    if len(picked) == 1:
        return picked[0]
    seen = name_list(sorted(f"(host {i.hostname()!r}, source_id {i.source_id()!r})" for i in unique.values()))
    if not unique:
        raise DataError(where, "stream", "a stream of that name on the network (LSL)",
                        f"none within {timeout_s:g} s")
    asked = ", ".join(f"{k} {v!r}" for k, v in (("source_id", source_id), ("host", host)) if v is not None)
    if not picked:
        raise DataError(where, "stream", f"a stream of that name with {asked}", f"only {seen}")
    raise DataError(where, "stream", "one stream of that name (pick one: --lsl-source-id ID or --lsl-host HOST)",
                    f"{len(picked)} streams{' with ' + asked if asked else ''}: {seen}")


@dataclass(frozen=True)
class ReplayResult:
    """What :func:`replay` sent: `frames_sent`; `repetitions`, the passes over the trial begun (the
    last one cut short when stopped); `wall_s`, from the first frame's push to the last's; `rate_hz`
    achieved, ``(frames_sent - 1) / wall_s`` (0 below two frames); the stream's `name`."""

    frames_sent: int
    repetitions: int
    wall_s: float
    rate_hz: float
    name: str


def _replay_markers(trial: Trial, markers: Sequence[str] | None) -> list[str]:
    names = list(trial.markers) if markers is None else [str(m) for m in markers]
    unknown = [m for m in names if m not in trial.markers]
    if unknown or not names or len(set(names)) != len(names):
        found = (f"{name_list(unknown, quote=True)} not in the trial" if unknown else
                 "no marker names" if not names else f"a repeated name in [{name_list(names, quote=True)}]")
        raise DataError(trial.source, "markers", f"marker names of the trial ({name_list(trial.markers)})", found)
    return names


def _sleep_until(clock: Callable[[], float], due: float, stop: threading.Event | None) -> bool:
    """Sleep until ``clock() >= due`` (in slices, so that `stop` and Ctrl-C are seen); False when stopped."""
    while (left := due - clock()) > 0:
        if stop is not None and stop.is_set():
            return False
        time.sleep(min(left, 0.1))
    return True


def _wait_for_consumer(outlet: Any, name: str, wait_s: float, stop: threading.Event | None,
                       clock: Callable[[], float]) -> bool:
    deadline = clock() + wait_s
    while not outlet.wait_for_consumers(max(0.0, min(0.1, deadline - clock()))):
        if stop is not None and stop.is_set():
            return False
        if clock() >= deadline:
            raise DataError(f"LSL stream {name!r}", "consumer", f"an LSL inlet connecting within {wait_s:g} s "
                            "(LSL sends only the samples pushed after an inlet connects)", "none")
    return True


def replay(trial: Trial, name: str, *, speed: float = 1.0, loop: bool = False, markers: Sequence[str] | None = None,
           wait_s: float = 30.0, stop: threading.Event | None = None,
           progress: ProgressOption = None) -> ReplayResult:
    """Publish a trial's markers as an LSL marker stream at the trial's own frame times.

    Frame k is pushed when ``start + (t_k - t_0) / speed`` is due on
    ``pylsl.local_clock()`` (scheduled from the start: no drift), with that
    due time as its LSL timestamp and ``t_k`` in its :data:`TIME_LABEL`
    channel; coordinates in mm (double64: the trial's exactly), NaN in a gap.
    The nominal rate is the trial's own (the camera's, whatever the speed: a
    consumer bridges pauses in the frames' own times). After the last frame the outlet stays
    open :data:`LINGER_S` (less once every consumer has gone) for the inlets
    to receive the tail; it is closed on any exit (an error, `stop`, Ctrl-C).

    Parameters
    ----------
    trial : pendulum_rig.Trial
    name : str
        Stream name.
    speed : float, optional
        Replay speed, > 0 (default 1: real time); ``math.inf``: as fast as
        possible, timestamps ``local_clock()`` at the push.
    loop : bool, optional
        Repeat the trial until `stop` (or Ctrl-C). Repetition j carries frame
        times ``t_k + j * (t_{T-1} - t_0 + dt)``, dt the median frame
        interval: the frame time keeps increasing across repetitions.
    markers : sequence of str, optional
        The markers to publish, in this order (default all of the trial's).
    wait_s : float, optional
        Before the first frame, wait up to this long for a consumer: an LSL
        inlet receives only the samples pushed after it connected (default
        30 s; 0: start at once; ``math.inf``: wait for ever).
    stop : threading.Event, optional
        Checked between frames and while waiting: set, the replay ends.
    progress : callable(str), bool or None, default None
        A line at most every 5 s, to logging (``mhe.online._lsl``, INFO) and to a callable; ``False`` is
        silent (:data:`pendulum_rig.progress.ProgressOption`).

    Returns
    -------
    ReplayResult
        (:class:`~pendulum_rig.errors.DataError` for a marker the trial does
        not have, a speed not > 0, a negative `wait_s`, pylsl not loadable,
        no consumer within `wait_s`.)
    """
    say = line_sink(check_progress(progress), log)
    names = _replay_markers(trial, markers)
    if not (isinstance(speed, numbers.Real) and speed > 0):   # NaN fails too
        raise DataError(None, "speed", "a replay speed > 0 (math.inf: as fast as possible)", repr(speed))
    if not (isinstance(wait_s, numbers.Real) and wait_s >= 0):
        raise DataError(None, "wait_s", "a wait >= 0 s", repr(wait_s))
    lsl = import_pylsl()
    clock, t = lsl.local_clock, np.asarray(trial.time_s, dtype=float)
    n = len(t)
    data = np.column_stack([np.asarray(trial.markers[m], dtype=float) for m in names] + [t])
    period = float(t[-1] - t[0]) + float(np.median(np.diff(t)))
    fast = math.isinf(speed)
    # the camera's rate, whatever the speed: the frames carry their own trial times (frame_time_s),
    # and a consumer bridges pauses and sizes its windows in those
    outlet = lsl.StreamOutlet(marker_stream_info(name, names, float(trial.rate_hz)))
    sent, first, last = 0, 0.0, 0.0
    try:
        if wait_s > 0 and not _wait_for_consumer(outlet, name, float(wait_s), stop, clock):
            return ReplayResult(0, 0, 0.0, 0.0, name)
        start = said = clock()
        while True:
            if stop is not None and stop.is_set():
                break
            k, offset = sent % n, (sent // n) * period
            row = data[k].tolist()
            row[-1] = float(t[k] + offset) if offset else float(t[k])
            if fast:
                # one network push per _FLUSH_EVERY frames and at the end: per frame, liblsl sends
                # about 30 000 samples/s and an inlet falls behind a burst
                outlet.push_sample(row, clock(), (sent + 1) % _FLUSH_EVERY == 0 or (k == n - 1 and not loop))
            else:
                due = start + (row[-1] - t[0]) / speed
                if not _sleep_until(clock, due, stop):
                    break
                outlet.push_sample(row, due)
            last = clock()
            first, sent = (last if sent == 0 else first), sent + 1
            if last - said >= _PROGRESS_S:
                said = last
                say(f"  replay {name!r}: {sent} frames sent ({-(-sent // n)} repetitions begun), "
                         f"{(sent - 1) / max(last - first, 1e-9):.1f} Hz")
            if sent == n and not loop:
                _linger(outlet, clock, stop)
                break
    finally:
        del outlet   # closed now, even while a traceback holds this frame
    wall = last - first
    return ReplayResult(sent, -(-sent // n), wall, (sent - 1) / wall if sent > 1 and wall > 0 else 0.0, name)


def _linger(outlet: Any, clock: Callable[[], float], stop: threading.Event | None) -> None:
    """Keep the outlet open :data:`LINGER_S` after the last frame, or until no consumer or `stop` is left."""
    end = clock() + LINGER_S
    while clock() < end and outlet.have_consumers() and not (stop is not None and stop.is_set()):
        time.sleep(0.02)
