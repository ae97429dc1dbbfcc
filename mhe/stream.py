"""Theta live from a Lab Streaming Layer marker stream: :func:`stream` (``pendulum-mhe stream``).

The loop: pull a frame from the marker stream (:mod:`mhe.lsl`'s convention),
push its slider marker to an :class:`~mhe.online.OnlineEstimator`, publish
the estimate at once on an LSL stream (channels :data:`mhe.online.OUTPUT_CHANNELS`,
timestamped with the frame's own LSL timestamp) and append the rows whose
flags are final to a CSV (estimate.csv's columns; ``time_s`` the frame's own
time: the ``frame_time_s`` channel when the stream has one, as
``pendulum-mhe replay`` sends, else its LSL timestamp).

*Latency* is measured per frame from its arrival (the pull returned it) to
the publication of its estimate (the outlet took it), and the *age* from the
frame's own LSL timestamp to the same moment (adds the time it waited in the
inlet's queue and the transport). The first ``prior_frames - 1`` frames of a
run wait for the prior (:mod:`mhe._loop`): they show in the maximum.

*Falling behind* (:class:`LatePolicy`). When frames are waiting in the inlet
behind the one just pulled, the estimator is behind the cameras; it must
never build a queue that grows. The frame's window is then solved by one
Gauss-Newton step (the real-time iteration, ``late fallback: rti step`` in
the status column) instead of iterating to convergence; with more than
``predict_after_s`` of frames waiting, not at all (``late fallback:
predicted, not solved``: the estimate is the model's prediction, and the
frame's marker still enters the next window's solve), but never more than
``max_predicted`` frames in a row (the next one's step takes their markers
in). A prediction skips the window's solve, so the queue drains, and the
converged solve returns once it has. Every frame is estimated and published; the ones not solved to
convergence are counted (``could not keep up``).

*The CSV* is valid at any moment: the rows are written in batches of whole
lines (one write and a flush per batch, every ``flush_s``). A frame's row is
written once its outlier flag (its residual as it leaves the window) and its
mismatch flag (a second of frames after it) are final, so the file trails
the stream by about a second; the end (Ctrl-C, ``duration_s``, an idle
stream) writes the rest.

A stream that disappears (its outlet closed, its machine gone) is waited
for: one line when it has sent nothing for 2 s (10 frame intervals at
rates below 5 Hz) and one when it is back
(liblsl reconnects to the same source; the frames received before it went
are all estimated; the estimator bridges the pause). ``idle_s`` ends the
run instead after that long with no frame.

The stream is not given the pre-flight check of an offline estimate (that
needs the whole log): a trial that does not fit the calibration is caught by
the innovation monitor (a second of frames beyond 10 noise std:
:class:`~pendulum_rig.errors.MismatchError`, the rows so far written).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable, Literal, cast

import numpy as np

from pendulum_rig import DataError
from pendulum_rig.errors import MismatchError, OutputError, name_list
from pendulum_rig.progress import line_sink

from .estimate import _csv_text, csv_frame
from .horizon import MHEOptions
from .lsl import _linger, import_pylsl, read_layout, resolve_marker_stream
from .online import OUTPUT_CHANNELS, OnlineEstimator
from ._stepper import Mode
from .result import EstimateResult

if TYPE_CHECKING:
    from identification.result import Calibration

log = logging.getLogger(__name__)

__all__ = ["stream", "StreamResult", "LatePolicy", "NEVER_LATE", "output_stream_info"]

_UNITS = {"theta_rad": "radians", "theta_dot_rad_s": "radians/second", "r_m": "meters",
          "r_dot_m_s": "meters/second", "theta_std_rad": "radians"}


@dataclass(frozen=True)
class LatePolicy:
    """What :func:`stream` does with a frame that arrives while others wait behind it.

    Attributes
    ----------
    rti_after_frames : int, default 1
        Frames waiting in the inlet from which a frame gets one Gauss-Newton
        step instead of the converged solve (:data:`NEVER_LATE`: every frame
        converged, whatever waits).
    predict_after_s : float, default 0.05
        Frames waiting (in seconds of the stream's rate, at least 2 frames)
        from which a frame is not solved at all: its estimate is the prediction.
    max_predicted : int, default 4
        At most this many frames predicted in a row: the next gets its
        Gauss-Newton step (its window holds the predicted frames' markers), so
        an estimator that cannot keep up at all still follows the data, a
        step every ``max_predicted + 1`` frames, instead of drifting on the
        model alone.
    """

    rti_after_frames: int = 1
    predict_after_s: float = 0.05
    max_predicted: int = 4

    def __post_init__(self) -> None:
        if not (isinstance(self.rti_after_frames, int) and self.rti_after_frames >= 1):
            raise DataError(None, "rti_after_frames", "an integer >= 1", repr(self.rti_after_frames))
        if not (self.predict_after_s >= 0):
            raise DataError(None, "predict_after_s", "seconds >= 0", repr(self.predict_after_s))
        if not (isinstance(self.max_predicted, int) and self.max_predicted >= 0):
            raise DataError(None, "max_predicted", "an integer >= 0", repr(self.max_predicted))

    def mode(self, waiting: int, rate_hz: float, predicted: int = 0) -> Mode:
        """The solve of a frame with ``waiting`` frames behind it, after ``predicted`` frames predicted in a row."""
        if (waiting >= max(2, math.ceil(self.predict_after_s * rate_hz), self.rti_after_frames + 1)
                and predicted < self.max_predicted):
            return "predict"
        return "rti" if waiting >= self.rti_after_frames else "converged"


#: A policy that never solves a frame short of convergence (a queue may then grow: for comparisons).
NEVER_LATE = LatePolicy(rti_after_frames=2**62)


def _percentiles(values: array[float]) -> dict[str, Any]:
    a = np.frombuffer(values, dtype=float) if len(values) else np.array([np.nan])
    return {"median": float(np.median(a)) * 1e3, "p95": float(np.percentile(a, 95)) * 1e3,
            "p99": float(np.percentile(a, 99)) * 1e3, "max": float(np.max(a)) * 1e3}


@dataclass(frozen=True)
class StreamResult:
    """What a :func:`stream` run did.

    Attributes
    ----------
    frames : int
        Frames received.
    estimated : int
        Frames estimated and published.
    late : dict
        Frames not solved to convergence because the estimator was behind:
        ``{"rti": n, "predicted": n}``.
    rejected : dict
        Frames dropped: ``{"out_of_order": n, "duplicate": n}``.
    bridged : int
        Frames of prediction inserted to bridge pauses of the stream.
    latency_ms, age_ms : dict
        ``median``, ``p95``, ``p99``, ``max``, ms: arrival to publication, and the
        frame's LSL timestamp to publication.
    wall_s : float
        From the first frame's arrival to the last's.
    rate_hz : float
        Frames received per second of that (the sustained rate when the stream sends as fast as it can).
    rows_written : int
        Rows in the CSV (0 without one).
    ended : str
        Why it ended: ``duration``, ``idle``, ``stopped`` (Ctrl-C, the stop event) or ``mismatch``.
    """

    frames: int
    estimated: int
    late: dict[str, Any]
    rejected: dict[str, Any]
    bridged: int
    latency_ms: dict[str, Any]
    age_ms: dict[str, Any]
    wall_s: float
    rate_hz: float
    rows_written: int
    ended: str
    lost: int = 0
    messages: tuple[str, ...] = field(default=())

    @property
    def behind(self) -> int:
        """Frames it could not keep up with (not solved to convergence)."""
        return int(sum(self.late.values()))

    def summary(self) -> str:
        """Lines for the end of ``pendulum-mhe stream``."""
        lat, age = self.latency_ms, self.age_ms
        lines = [f"stream: {self.frames} frames in {self.wall_s:.1f} s ({self.rate_hz:.1f} Hz), {self.estimated} "
                 f"estimated, ended: {self.ended}",
                 f"latency arrival -> publication: median {lat['median']:.3f} ms, p95 {lat['p95']:.3f} ms, "
                 f"p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms",
                 f"age frame timestamp -> publication: median {age['median']:.3f} ms, p95 {age['p95']:.3f} ms, "
                 f"p99 {age['p99']:.3f} ms, max {age['max']:.3f} ms",
                 f"could not keep up with {self.behind} frames ({self.late['rti']} by one rti step, "
                 f"{self.late['predicted']} predicted)"]
        if any(self.rejected.values()):
            lines.append(f"rejected {self.rejected['out_of_order']} out-of-order and {self.rejected['duplicate']} "
                         "duplicate frames")
        if self.bridged:
            lines.append(f"bridged pauses with {self.bridged} predicted frames")
        if self.lost:
            lines.append(f"the stream went silent (lost or paused) {self.lost} time{'s' * (self.lost != 1)}")
        return "\n".join(lines)


def output_stream_info(name: str, rate_hz: float, *, pylsl: ModuleType | None = None) -> Any:  # pylsl.StreamInfo
    """The LSL stream of the estimates: type ``Estimate``, :data:`~mhe.online.OUTPUT_CHANNELS` (double64)."""
    lsl = import_pylsl() if pylsl is None else pylsl
    info = lsl.StreamInfo(name, "Estimate", len(OUTPUT_CHANNELS), float(rate_hz), lsl.cf_double64,
                          f"pendulum-mhe:{name}")
    channels = info.desc().append_child("channels")
    for c in OUTPUT_CHANNELS:
        ch = channels.append_child("channel")
        ch.append_child_value("label", c)
        ch.append_child_value("unit", _UNITS[c])
    return info


class _CsvRows:
    """estimate.csv's rows appended in batches of whole lines (one write and a flush each).

    A batch the system refuses (a full disk, a quota, a file-size limit) ends
    the stream in an :class:`~pendulum_rig.errors.OutputError` naming the file;
    the file is cut back to its last whole batch (whole rows only).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.f = open(path, "wb")
        except OSError as exc:
            raise OutputError.from_os_error(path, exc) from None
        self.rows = 0
        self.size = 0                  # bytes of the whole batches written, B
        self.failed = False

    def write(self, result: EstimateResult | None) -> None:
        if result is None:
            return
        data = _csv_text(csv_frame(result), header=(self.rows == 0)).encode()
        try:
            self.f.write(data)
            self.f.flush()
        except OSError as exc:
            self.failed = True
            raise OutputError.from_os_error(self.path, exc) from None
        self.size += len(data)
        self.rows += len(result.time_s)

    def close(self) -> None:
        try:
            self.f.close()
        except OSError as exc:
            if not self.failed:        # its buffer met the disk at the end
                self.failed = True
                self._cut()
                raise OutputError.from_os_error(self.path, exc) from None
        if self.failed:
            self._cut()

    def _cut(self) -> None:
        try:
            os.truncate(self.path, self.size)
        except OSError:
            pass


def stream(calibration: Calibration, lsl_in: str, *, marker: str | None = None, lsl_out: str | None = None,
           out: str | Path | None = None, duration_s: float | None = None, idle_s: float | None = None,
           wait_s: float = 10.0, consumer_wait_s: float = 0.0, rate_hz: float | None = None,
           options: MHEOptions | None = None, estimator: OnlineEstimator | None = None,
           on_mismatch: Literal["raise", "continue"] = "raise", late: LatePolicy = LatePolicy(),
           flush_s: float = 0.25, stop: threading.Event | None = None,
           say: Callable[[str], None] | None = None, source_id: str | None = None,
           host: str | None = None) -> StreamResult:
    """Estimate theta on every frame of an LSL marker stream as it arrives (see the module docstring).

    Parameters
    ----------
    calibration : identification.Calibration
    lsl_in : str
        The marker stream's name.
    marker : str, optional, keyword-only
        The slider marker's name in the stream (default the calibration's, else the only marker).
    lsl_out : str, optional, keyword-only
        Publish the estimates as an LSL stream of this name.
    out : str or Path, optional, keyword-only
        Write the rows to this CSV (estimate.csv's columns).
    duration_s : float, optional, keyword-only
        End after this long (wall time from the first frame).
    idle_s : float, optional, keyword-only
        End after this long with no frame (default: wait for the stream).
    wait_s : float, default 10, keyword-only
        How long to look for the stream at the start.
    consumer_wait_s : float, default 0, keyword-only
        Wait up to this long for a consumer of ``lsl_out`` before reading
        the first frame (a recorder started after this one misses nothing).
    rate_hz : float, optional, keyword-only
        The camera's frame rate (default the stream's nominal rate; needed when it has none).
    options : MHEOptions, optional, keyword-only
    estimator : OnlineEstimator, optional, keyword-only
        One made already (default made from ``calibration`` and ``options`` at the stream's rate).
    on_mismatch : {"raise", "continue"}, keyword-only
    late : LatePolicy, keyword-only
    flush_s : float, default 0.25, keyword-only
        The CSV's batch interval, s.
    stop : threading.Event, optional, keyword-only
        Ends the run at the next frame boundary (Ctrl-C in the command line).
    say : callable, optional, keyword-only
        Receives one-line messages (the stream found, lost, back); they are logged too
        (``mhe.stream``, INFO).
    source_id, host : str, optional, keyword-only
        Pick the stream named `lsl_in` by its source id or host when more than one has that name
        (:func:`mhe.lsl.resolve_marker_stream`; without them, more than one is a DataError).

    Returns
    -------
    StreamResult

    Raises
    ------
    DataError
        No stream of that name within ``wait_s``, or more than one; a layout without the marker;
        pylsl not loadable.
    MismatchError
        A sustained mismatch with the calibration (after the rows so far are written).
    """
    lsl = import_pylsl()
    say = line_sink(say, log)   # logged (mhe.stream, INFO), and to the callable
    stop = stop or threading.Event()
    where = f"LSL stream {lsl_in!r}"
    info = resolve_marker_stream(lsl_in, timeout_s=wait_s, pylsl=lsl, source_id=source_id, host=host)
    # recover: liblsl reconnects to a stream that comes back, and the frames already received are
    # still delivered after their outlet has closed (a replay that ended)
    inlet = lsl.StreamInlet(info, max_buflen=360, recover=True)
    try:
        # the full info (the layout) does not subscribe: no frame is sent before open_stream below
        layout = read_layout(inlet.info(timeout=max(wait_s, 1.0)), stream_name=lsl_in)
    except _lsl_errors(lsl).TimeoutError as exc:
        raise DataError(where, "stream", "a stream that answers (LSL)", f"no answer within {wait_s:g} s") from exc
    name = marker or calibration.markers.get("slider")
    if name is None and len(layout.markers) == 1:
        name = next(iter(layout.markers))
    if name not in layout.markers:
        raise DataError(where, "marker" if name is None else f"marker {name!r}",
                        "the slider marker (--marker or calibration.json)",
                        f"markers [{name_list(layout.markers, quote=True)}]")
    rate = float(rate_hz) if rate_hz is not None else layout.rate_hz
    if not (rate > 0 and math.isfinite(rate)):
        raise DataError(where, "nominal_srate", "the camera's frame rate (or pass rate_hz / --rate-hz)",
                        f"{layout.rate_hz:g} (an irregular stream)")
    if estimator is None:
        estimator = OnlineEstimator(calibration, options=options, rate_hz=rate, on_mismatch=on_mismatch,
                                    source=where, field=f"marker {name!r}")
    outlet = lsl.StreamOutlet(output_stream_info(lsl_out, rate, pylsl=lsl)) if lsl_out else None
    if outlet is not None and consumer_wait_s > 0 and not outlet.wait_for_consumers(consumer_wait_s):
        raise DataError(f"LSL stream {lsl_out!r}", "consumer", "an inlet on the estimates (LSL)",
                        f"none within {consumer_wait_s:g} s")
    try:
        inlet.open_stream(timeout=max(wait_s, 1.0))
    except _lsl_errors(lsl).TimeoutError as exc:
        raise DataError(where, "stream", "a stream that answers (LSL)", f"no answer within {wait_s:g} s") from exc
    csv = _CsvRows(Path(out)) if out is not None else None
    say(f"stream: {where}: marker {name!r} of {len(layout.markers)}, {rate:g} Hz"
        + (f"; estimates on LSL stream {lsl_out!r}" if lsl_out else "") + (f"; rows to {out}" if out else ""))
    ix = list(layout.markers[name])
    scale = layout.to_mm[name] if isinstance(layout.to_mm, dict) else layout.to_mm
    tchan = layout.time_channel
    clock = lsl.local_clock
    latency, age = array("d"), array("d")
    waiting: dict[int, tuple[float, float]] = {}     # frame -> (LSL timestamp, arrival), until estimated
    n_frames = estimated = lost = rejected = 0
    n_late = {"rti": 0, "predicted": 0}
    t_first: float | None = None
    t_last_frame: float | None = None
    t_flush = time.monotonic()
    ended = "stopped"
    mismatch = None
    silent = False                                     # the stream has sent nothing for quiet_s
    quiet_s = max(2.0, 10.0 / rate)                    # silence worth a line: 2 s, or 10 frames of a slow camera
    t_start = time.monotonic()
    predicted = 0
    try:
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and t_first is not None and now - t_first >= duration_s:
                ended = "duration"
                break
            sample, ts = inlet.pull_sample(timeout=0.1)
            if sample is None:
                since = now - (t_last_frame if t_last_frame is not None else t_start)
                if idle_s is not None and t_last_frame is not None and since >= idle_s:
                    ended = "idle"
                    break
                if not silent and since >= quiet_s:
                    silent = True
                    lost += 1
                    say(f"{where} sent nothing for {since:.0f} s (lost or paused) after {n_frames} frames: "
                        "waiting for it (Ctrl-C to end)")
                if now - t_flush >= flush_s:
                    _rows(csv, estimator.pop_settled())
                    t_flush = now
                continue
            if silent:
                silent = False
                say(f"{where} is back after {time.monotonic() - (t_last_frame or t_start):.1f} s")
            arrival = clock()
            t_last_frame = time.monotonic()
            if t_first is None:
                t_first = t_last_frame
            n_frames += 1
            behind = inlet.samples_available()
            mode = late.mode(behind, rate, predicted)
            predicted = predicted + 1 if mode == "predict" else 0
            xyz = np.asarray(sample, dtype=float)[ix] * scale
            t_frame = float(sample[tchan]) if tchan is not None else float(ts)
            k = estimator.frames
            try:
                estimates = estimator.push(t_frame, xyz, mode=mode)
            except MismatchError as exc:
                mismatch, ended = exc, "mismatch"
                break
            if estimator.frames == k:                 # dropped: not after the last frame
                rejected += 1
                if rejected == 1:
                    say(f"{where}: a frame at {t_frame:.6g} s is not after the last one (out of order or sent "
                        "twice): dropped, not reordered (the count is in the summary)")
            else:
                waiting[k] = (ts, arrival)
                if mode == "rti":
                    n_late["rti"] += 1
                elif mode == "predict":
                    n_late["predicted"] += 1
            for e in estimates:
                ts_e, arr_e = waiting.pop(e.frame)
                if outlet is not None:
                    outlet.push_sample(e.values(), ts_e)
                done = clock()
                latency.append(done - arr_e)
                age.append(done - ts_e)
                estimated += 1
            if t_last_frame - t_flush >= flush_s:
                # rows whose flags are final (handed over even without a CSV: none piles up)
                _rows(csv, estimator.pop_settled())
                t_flush = t_last_frame
        # the end: the frames still held for the prior estimated and published (not after a mismatch:
        # nothing more is estimated then), the last rows
        if mismatch is None:
            for e in estimator.flush():
                ts_e, _ = waiting.pop(e.frame)
                if outlet is not None:
                    outlet.push_sample(e.values(), ts_e)
                estimated += 1
        _rows(csv, estimator.finish(check=mismatch is None))
    finally:
        if csv is not None:
            csv.close()
        if inlet is not None:
            inlet.close_stream()
    wall = (cast(float, t_last_frame) - t_first) if t_first is not None else 0.0  # (set together)
    res = StreamResult(frames=n_frames, estimated=estimated, late=n_late, rejected=estimator.rejected,
                       bridged=estimator.bridged, latency_ms=_percentiles(latency), age_ms=_percentiles(age),
                       wall_s=wall, rate_hz=n_frames / wall if wall > 0 else 0.0,
                       rows_written=csv.rows if csv is not None else 0, ended=ended, lost=lost)
    if outlet is not None:
        _linger(outlet, lsl.local_clock, None)   # until its consumers have the last samples
    if mismatch is not None:
        raise mismatch
    return res


def _lsl_errors(lsl: ModuleType) -> ModuleType:
    """pylsl's error classes (in ``pylsl.util`` since 1.16, at the top level before)."""
    import importlib

    try:
        return importlib.import_module(lsl.__name__ + ".util")
    except ImportError:
        return lsl


def _rows(csv: _CsvRows | None, result: EstimateResult | None) -> None:
    if csv is not None:
        csv.write(result)
