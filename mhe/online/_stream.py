"""Theta live from a Lab Streaming Layer marker stream: :func:`stream` (``pendulum-mhe stream``).

The loop: pull a frame from the marker stream (:mod:`mhe.online`'s convention),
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
stream, a mismatch) writes the rest. The text is made and written by a
thread of its own (:mod:`mhe.online._writer`): the estimating thread takes
each frame's settled rows from the estimator (a few microseconds) and hands
them over every ``flush_s``, so no frame waits for the file. A write the
system refuses (a full disk, a quota) ends the stream at the next frame in an
:class:`~pendulum_rig.errors.OutputError` naming the file, the file cut back
to its last whole batch; the writer thread is joined however the run ends.

*Before the first frame* the estimator's compiled frame is built
(:meth:`~mhe.online.OnlineEstimator.prepare`, about 0.2 s), so the first
solve does not keep a queue of frames waiting.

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

import gc
import logging
import math
import threading
import time
from array import array
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable, Literal, cast

import numpy as np

from pendulum_rig import DataError
from pendulum_rig.errors import MismatchError, name_list
from pendulum_rig.progress import line_sink

from ..horizon import MHEOptions
from ._lsl import _linger, import_pylsl, read_layout, resolve_marker_stream
from ._estimator import OUTPUT_CHANNELS, OnlineEstimator
from .._stepper import Mode
from ._writer import CsvWriter, RowText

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
    rti_after_s : float, default 0.02
        The same in seconds of the rate the frames are sent at (the camera's,
        or faster: a replay at 4x sends a 100 Hz log at 400 frames/s, measured
        from the LSL timestamps of the last :data:`SEND_RATE_FRAMES` frames);
        the larger of the two counts.
        At 100 Hz two frames, at 400 Hz eight: a scheduler's pause or an IPOPT
        fallback (5 ms, 10-12 ms on its first call in a process) holds a few
        frames of a fast camera, which the converged solve (0.3 ms a frame)
        catches up at once, so they need not be solved short; a frame waits at
        most this long more before the estimator gives up converging.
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
    rti_after_s: float = 0.02
    predict_after_s: float = 0.05
    max_predicted: int = 4

    def __post_init__(self) -> None:
        if not (isinstance(self.rti_after_frames, int) and self.rti_after_frames >= 1):
            raise DataError(None, "rti_after_frames", "an integer >= 1", repr(self.rti_after_frames))
        if not (self.rti_after_s >= 0):
            raise DataError(None, "rti_after_s", "seconds >= 0", repr(self.rti_after_s))
        if not (self.predict_after_s >= 0):
            raise DataError(None, "predict_after_s", "seconds >= 0", repr(self.predict_after_s))
        if not (isinstance(self.max_predicted, int) and self.max_predicted >= 0):
            raise DataError(None, "max_predicted", "an integer >= 0", repr(self.max_predicted))

    def mode(self, waiting: int, rate_hz: float, predicted: int = 0) -> Mode:
        """The solve of a frame with ``waiting`` frames behind it, after ``predicted`` frames predicted in a row."""
        # (1e-9: 0.02 s at 100 Hz is two frames, not three by round-off)
        rti = max(self.rti_after_frames, math.ceil(self.rti_after_s * rate_hz - 1e-9))
        if (waiting >= max(2, math.ceil(self.predict_after_s * rate_hz), rti + 1)
                and predicted < self.max_predicted):
            return "predict"
        return "rti" if waiting >= rti else "converged"


#: Frames over which the rate the frames are sent at is measured (their LSL timestamps' span): the
#: late policy's seconds are seconds of that rate, never below the stream's nominal rate.
SEND_RATE_FRAMES = 32


#: A policy that never solves a frame short of convergence (a queue may then grow: for comparisons).
NEVER_LATE = LatePolicy(rti_after_frames=2**62)


def _send_rate(sent: deque[float], ts: float, nominal_hz: float) -> float:
    """Frames per second the source sends at, `ts` appended to `sent` (the last frames' LSL
    timestamps, ``maxlen`` :data:`SEND_RATE_FRAMES` + 1): the nominal rate, or faster over those
    frames (a replay at speed > 1). Timestamp differences: an offset between machines' clocks does
    not count; a pause in the stream only lowers the measure, which the nominal rate bounds."""
    sent.append(ts)
    span = sent[-1] - sent[0]
    if len(sent) <= SEND_RATE_FRAMES or not span > 0:
        return nominal_hz
    return max(nominal_hz, SEND_RATE_FRAMES / span)


def _percentiles(values: array[float]) -> dict[str, Any]:
    a = np.frombuffer(values, dtype=float) if len(values) else np.array([np.nan])
    return {"median": float(np.median(a)) * 1e3, "p95": float(np.percentile(a, 95)) * 1e3,
            "p99": float(np.percentile(a, 99)) * 1e3, "p999": float(np.percentile(a, 99.9)) * 1e3,
            "max": float(np.max(a)) * 1e3}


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
        ``median``, ``p95``, ``p99``, ``p999`` (99.9th percentile), ``max``, ms: arrival to
        publication, and the frame's LSL timestamp to publication.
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
                 f"p99 {lat['p99']:.3f} ms, p99.9 {lat['p999']:.3f} ms, max {lat['max']:.3f} ms",
                 f"age frame timestamp -> publication: median {age['median']:.3f} ms, p95 {age['p95']:.3f} ms, "
                 f"p99 {age['p99']:.3f} ms, p99.9 {age['p999']:.3f} ms, max {age['max']:.3f} ms",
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
    """The LSL stream of the estimates: type ``Estimate``, :data:`~mhe.online.OUTPUT_CHANNELS` (double64).

    Parameters
    ----------
    name : str
        The stream's name (its source id ``pendulum-mhe:<name>``).
    rate_hz : float
        Its nominal rate: the camera's, Hz.
    pylsl : module, optional, keyword-only
        The ``pylsl`` module to use (default: :func:`~mhe.online.import_pylsl`).

    Returns
    -------
    pylsl.StreamInfo
        One channel per estimate, each with its label and unit.
    """
    lsl = import_pylsl() if pylsl is None else pylsl
    info = lsl.StreamInfo(name, "Estimate", len(OUTPUT_CHANNELS), float(rate_hz), lsl.cf_double64,
                          f"pendulum-mhe:{name}")
    channels = info.desc().append_child("channels")
    for c in OUTPUT_CHANNELS:
        ch = channels.append_child("channel")
        ch.append_child_value("label", c)
        ch.append_child_value("unit", _UNITS[c])
    return info


@dataclass(frozen=True)
class _StreamOptions:
    """:func:`stream`'s settings (its keyword arguments, as documented there)."""

    marker: str | None = None
    lsl_out: str | None = None
    out: Path | None = None
    duration_s: float | None = None
    idle_s: float | None = None
    wait_s: float = 10.0
    consumer_wait_s: float = 0.0
    rate_hz: float | None = None
    options: MHEOptions | None = None
    on_mismatch: Literal["raise", "continue"] = "raise"
    late: LatePolicy = LatePolicy()
    flush_s: float = 0.25
    source_id: str | None = None
    host: str | None = None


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
        Write the rows to this CSV (estimate.csv's columns), from a thread of its own
        (:mod:`mhe.online._writer`: the estimating thread never waits for the file).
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
        (``mhe.online._stream``, INFO).
    source_id, host : str, optional, keyword-only
        Pick the stream named `lsl_in` by its source id or host when more than one has that name
        (:func:`mhe.online.resolve_marker_stream`; without them, more than one is a DataError).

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
    OutputError
        The CSV refused (a full disk, a quota): the file holds the whole batches before it.
    """
    opts = _StreamOptions(marker=marker, lsl_out=lsl_out, out=Path(out) if out is not None else None,
                          duration_s=duration_s, idle_s=idle_s, wait_s=wait_s, consumer_wait_s=consumer_wait_s,
                          rate_hz=rate_hz, options=options, on_mismatch=on_mismatch, late=late, flush_s=flush_s,
                          source_id=source_id, host=host)
    session = _Session(calibration, lsl_in, opts, estimator=estimator, stop=stop or threading.Event(),
                       say=line_sink(say, log))    # logged (mhe.online._stream, INFO), and to the callable
    try:
        session.open()
        session.loop()
        session.end()
    finally:
        session.close()
    res = session.result()
    if session.outlet is not None:
        _linger(session.outlet, session.lsl.local_clock, None)   # until its consumers have the last samples
    if session.mismatch is not None:
        raise session.mismatch
    return res


class _Session:
    """One :func:`stream` run: :meth:`open` (the stream, the estimator, the outputs), :meth:`loop`
    (frame by frame until the end), :meth:`end` (the last frames and rows), :meth:`close` (always:
    the writer thread joined, the inlet closed), :meth:`result`."""

    def __init__(self, calibration: Calibration, lsl_in: str, opts: _StreamOptions, *,
                 estimator: OnlineEstimator | None, stop: threading.Event, say: Callable[[str], None]):
        self.calibration, self.opts, self.stop, self.say = calibration, opts, stop, say
        self.lsl = import_pylsl()
        self.where = f"LSL stream {lsl_in!r}"
        self.lsl_in = lsl_in
        self.estimator = estimator
        self.inlet: Any = None                         # pylsl.StreamInlet, once open
        self.outlet: Any = None                        # pylsl.StreamOutlet of the estimates (lsl_out)
        self.writer: CsvWriter | None = None
        self._subscribed = False
        self._frozen = False                    # gc.freeze() at open, undone at close
        self.latency, self.age = array("d"), array("d")
        self.waiting: dict[int, tuple[float, float]] = {}   # frame -> (LSL timestamp, arrival), until estimated
        self.sent_ts: deque[float] = deque(maxlen=SEND_RATE_FRAMES + 1)   # the last frames' LSL timestamps
        self.n_frames = self.estimated = self.lost = self.n_rejected = self.predicted = 0
        self.n_late = {"rti": 0, "predicted": 0}
        self.t_first: float | None = None
        self.t_last_frame: float | None = None
        self.t_start = self.t_flush = time.monotonic()
        self.ended = "stopped"
        self.mismatch: MismatchError | None = None
        self.silent = False                            # the stream has sent nothing for quiet_s
        self.settled: list[Any] = []                   # rows with final flags, for the writer's next batch

    # --- open --------------------------------------------------------------------------------
    def open(self) -> None:
        """Find the stream, read its layout, make the estimator (built before the first frame) and
        the outputs; subscribe (the first frame is sent after this)."""
        lsl, o, where = self.lsl, self.opts, self.where
        info = resolve_marker_stream(self.lsl_in, timeout_s=o.wait_s, pylsl=lsl, source_id=o.source_id, host=o.host)
        # recover: liblsl reconnects to a stream that comes back, and the frames already received are
        # still delivered after their outlet has closed (a replay that ended)
        self.inlet = lsl.StreamInlet(info, max_buflen=360, recover=True)
        try:
            # the full info (the layout) does not subscribe: no frame is sent before open_stream below
            layout = read_layout(self.inlet.info(timeout=max(o.wait_s, 1.0)), stream_name=self.lsl_in)
        except _lsl_errors(lsl).TimeoutError as exc:
            raise DataError(where, "stream", "a stream that answers (LSL)",
                            f"no answer within {o.wait_s:g} s") from exc
        name = self._marker(layout)
        rate = float(o.rate_hz) if o.rate_hz is not None else layout.rate_hz
        if not (rate > 0 and math.isfinite(rate)):
            raise DataError(where, "nominal_srate", "the camera's frame rate (or pass rate_hz / --rate-hz)",
                            f"{layout.rate_hz:g} (an irregular stream)")
        self.rate, self.quiet_s = rate, max(2.0, 10.0 / rate)   # silence worth a line: 2 s, or 10 frames
        if self.estimator is None:
            self.estimator = OnlineEstimator(self.calibration, options=o.options, rate_hz=rate,
                                             on_mismatch=o.on_mismatch, source=where, field=f"marker {name!r}")
        self.estimator.prepare()      # the compiled frame built now: the first frame's solve keeps none waiting
        self.ix = list(layout.markers[name])
        self.scale = layout.to_mm[name] if isinstance(layout.to_mm, dict) else layout.to_mm
        self.tchan = layout.time_channel
        self.clock = lsl.local_clock
        if o.lsl_out:
            self.outlet = lsl.StreamOutlet(output_stream_info(o.lsl_out, rate, pylsl=lsl))
            if o.consumer_wait_s > 0 and not self.outlet.wait_for_consumers(o.consumer_wait_s):
                raise DataError(f"LSL stream {o.lsl_out!r}", "consumer", "an inlet on the estimates (LSL)",
                                f"none within {o.consumer_wait_s:g} s")
        try:
            self.inlet.open_stream(timeout=max(o.wait_s, 1.0))
        except _lsl_errors(lsl).TimeoutError as exc:
            raise DataError(where, "stream", "a stream that answers (LSL)",
                            f"no answer within {o.wait_s:g} s") from exc
        self._subscribed = True
        if o.out is not None:
            self.writer = CsvWriter(o.out, RowText.of(self.estimator))
        # what exists now (the estimator, the caller's whole process) out of the garbage collector's
        # sweeps until the end: a full collection over a large process (a notebook, a test run) holds
        # the estimating thread 10 ms and more, four frames of a 400 Hz camera
        gc.freeze()
        self._frozen = True
        self.say(f"stream: {where}: marker {name!r} of {len(layout.markers)}, {rate:g} Hz"
                 + (f"; estimates on LSL stream {o.lsl_out!r}" if o.lsl_out else "")
                 + (f"; rows to {o.out}" if o.out is not None else ""))

    def _marker(self, layout: Any) -> str:
        """The slider marker's name in the layout (``marker``, the calibration's, else the only one)."""
        name = self.opts.marker or self.calibration.markers.get("slider")
        if name is None and len(layout.markers) == 1:
            name = next(iter(layout.markers))
        if name not in layout.markers:
            raise DataError(self.where, "marker" if name is None else f"marker {name!r}",
                            "the slider marker (--marker or calibration.json)",
                            f"markers [{name_list(layout.markers, quote=True)}]")
        return cast(str, name)

    # --- loop --------------------------------------------------------------------------------
    def loop(self) -> None:
        """Frames until the stop event, ``duration_s``, ``idle_s`` or a mismatch (:attr:`ended`)."""
        duration_s, pull = self.opts.duration_s, self.inlet.pull_sample
        while not self.stop.is_set():
            now = time.monotonic()
            if duration_s is not None and self.t_first is not None and now - self.t_first >= duration_s:
                self.ended = "duration"
                return
            sample, ts = pull(timeout=0.1)
            if sample is None:
                if self._idle(now):
                    return
            elif not self._frame(sample, ts):
                return

    def _idle(self, now: float) -> bool:
        """No frame within the pull's timeout: the lines of a silent stream, the rows; True: ``idle_s`` is up."""
        since = now - (self.t_last_frame if self.t_last_frame is not None else self.t_start)
        if self.opts.idle_s is not None and self.t_last_frame is not None and since >= self.opts.idle_s:
            self.ended = "idle"
            return True
        if not self.silent and since >= self.quiet_s:
            self.silent = True
            self.lost += 1
            self.say(f"{self.where} sent nothing for {since:.0f} s (lost or paused) after {self.n_frames} frames: "
                     "waiting for it (Ctrl-C to end)")
        self._rows(now)
        return False

    def _frame(self, sample: list[float], ts: float) -> bool:
        """One frame: estimated, published, its rows handed on; False: a mismatch ends the stream."""
        if self.silent:
            self.silent = False
            self.say(f"{self.where} is back after {time.monotonic() - (self.t_last_frame or self.t_start):.1f} s")
        arrival = self.clock()
        self.t_last_frame = t_mono = time.monotonic()
        if self.t_first is None:
            self.t_first = t_mono
        self.n_frames += 1
        rate = _send_rate(self.sent_ts, ts, self.rate)
        mode = self.opts.late.mode(self.inlet.samples_available(), rate, self.predicted)
        self.predicted = self.predicted + 1 if mode == "predict" else 0
        xyz = np.asarray(sample, dtype=float)[self.ix] * self.scale
        t_frame = float(sample[self.tchan]) if self.tchan is not None else float(ts)
        est = cast(OnlineEstimator, self.estimator)
        k = est.frames
        try:
            estimates = est.push(t_frame, xyz, mode=mode)
        except MismatchError as exc:
            self.mismatch, self.ended = exc, "mismatch"
            return False
        if est.frames == k:                           # dropped: not after the last frame
            self.n_rejected += 1
            if self.n_rejected == 1:
                self.say(f"{self.where}: a frame at {t_frame:.6g} s is not after the last one (out of order or "
                         "sent twice): dropped, not reordered (the count is in the summary)")
        else:
            self.waiting[k] = (ts, arrival)
            if mode != "converged":
                self.n_late["rti" if mode == "rti" else "predicted"] += 1
        outlet, clock = self.outlet, self.clock
        for e in estimates:
            ts_e, arr_e = self.waiting.pop(e.frame)
            if outlet is not None:
                outlet.push_sample(e.values(), ts_e)
            done = clock()
            self.latency.append(done - arr_e)
            self.age.append(done - ts_e)
            self.estimated += 1
        self._rows(t_mono)
        return True

    def _rows(self, now: float) -> None:
        """The rows settled since the last frame (a few, a few us each: every frame, so no frame pays
        for a batch), to the writer every ``flush_s`` (handed over even without a CSV: none piles up);
        the writer's failure raised here, at the frame after it."""
        self.settled.extend(cast(OnlineEstimator, self.estimator).pop_settled_rows())
        if self.writer is not None:
            self.writer.check()
        if now - self.t_flush >= self.opts.flush_s:
            self._hand_over()
            self.t_flush = now

    def _hand_over(self) -> None:
        """The rows settled so far to the writer as one batch (one write of whole lines)."""
        if self.writer is not None:
            self.writer.put(self.settled)
        self.settled = []

    # --- end ---------------------------------------------------------------------------------
    def end(self) -> None:
        """The frames still held for the prior estimated and published (not after a mismatch: nothing
        more is estimated then), and the last rows, all final, to the writer."""
        est = cast(OnlineEstimator, self.estimator)
        if self.mismatch is None:
            for e in est.flush():
                ts_e, _ = self.waiting.pop(e.frame)
                if self.outlet is not None:
                    self.outlet.push_sample(e.values(), ts_e)
                self.estimated += 1
        self.settled.extend(est.finish_rows(check=self.mismatch is None))
        self._hand_over()

    def close(self) -> None:
        """Every batch handed over written and the writer thread joined (whatever ended the run),
        the inlet closed; the writer's failure raised when nothing else was."""
        try:
            if self.writer is not None:
                self.writer.close()
        finally:
            if self._frozen:
                gc.unfreeze()
                self._frozen = False
            if self._subscribed:
                self.inlet.close_stream()

    def result(self) -> StreamResult:
        """What the run did (after :meth:`close`: the rows written are counted then)."""
        t_first, t_last = self.t_first, self.t_last_frame
        wall = (cast(float, t_last) - t_first) if t_first is not None else 0.0   # (set together)
        est = cast(OnlineEstimator, self.estimator)
        return StreamResult(frames=self.n_frames, estimated=self.estimated, late=self.n_late,
                            rejected=est.rejected, bridged=est.bridged, latency_ms=_percentiles(self.latency),
                            age_ms=_percentiles(self.age), wall_s=wall,
                            rate_hz=self.n_frames / wall if wall > 0 else 0.0,
                            rows_written=self.writer.rows if self.writer is not None else 0, ended=self.ended,
                            lost=self.lost)


def _lsl_errors(lsl: ModuleType) -> ModuleType:
    """pylsl's error classes (in ``pylsl.util`` since 1.16, at the top level before)."""
    import importlib

    try:
        return importlib.import_module(lsl.__name__ + ".util")
    except ImportError:
        return lsl
