"""``pendulum-mhe replay`` and ``pendulum-mhe stream``: the command lines of
:func:`mhe.online.replay` and :func:`mhe.online.stream`.

Exit status: 0 when the trial was sent / the stream ended (``--duration``,
``--idle-timeout``); 2 for bad input (one line: a missing trial or
calibration, a bad option, a marker the stream or trial does not have, pylsl
not loadable, no stream or no consumer within --wait, a sustained mismatch
with the calibration); 130 on Ctrl-C, 143 on SIGTERM, 129 on SIGHUP, once the
outlet is closed and the CSV complete up to the last frame (the rows held back
written, the summary printed).
"""

from __future__ import annotations

import math
import sys
import threading
from pathlib import Path

from pendulum_rig.interrupt import describe, exit_status, stop_on_signals

from .._console import say as _say

__all__ = ["add_commands"]

_REPLAY = ("publish a recorded trial as an LSL marker stream, at its own frame times", """\
Publish a trial's markers (C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC) on
the Lab Streaming Layer as one marker stream named --lsl-out, in the
convention vendors' LSL bridges use (type MoCap, x, y, z channels per marker
in millimeters; see mhe/lsl.py), plus a channel frame_time_s with each
frame's own trial time. Frame k is sent when its time is due (--speed 2:
twice as fast; max: as fast as possible), with that due time as its LSL
timestamp; a marker's gaps are NaN. An LSL inlet receives only the samples
sent after it connects: the replay waits up to --wait seconds for one
before the first frame. --loop repeats the trial until Ctrl-C, its frame
times increasing across repetitions.""", """\
example:
  pendulum-mhe replay data/sample/coupled_holdout.c3d --lsl-out rig1-markers --speed 1""")


_STREAM = ("estimate theta live on an LSL marker stream, frame by frame, with its latency", """\
Resolve the LSL marker stream --lsl-in (type MoCap: x, y, z channels per
marker, as vendors' LSL bridges and `pendulum-mhe replay` publish; see
mhe/lsl.py; more than one of that name is refused, each named by its host and
source id, unless --lsl-source-id or --lsl-host picks one), estimate theta on every frame of its slider marker with the
moving-horizon estimator of --calibration (the offline `estimate`'s own,
frame by frame), and publish each estimate at once as the LSL stream
--lsl-out (theta_rad, theta_dot_rad_s, r_m, r_dot_m_s, theta_std_rad,
timestamped with the frame's LSL time) and/or append estimate.csv's rows to
--out (whole lines in batches, each row once its outlier and mismatch flags
are final, about a second behind; time_s is the frame's own time). A frame
that arrives while others wait behind it gets one Gauss-Newton step instead
of the converged solve, and with more than 50 ms waiting none (the
prediction): the queue never grows (--late off: always converge). Frames out
of order or twice are dropped and counted; a stall is bridged by prediction.
On exit (Ctrl-C, --duration, --idle-timeout) prints the latency from each
frame's arrival to its publication (median, p95, p99, p99.9, max) and the frames it
could not keep up with.""", """\
example:
  pendulum-mhe replay data/sample/coupled_holdout.c3d --lsl-out rig1-markers &
  pendulum-mhe stream --calibration out/calibration.json --lsl-in rig1-markers --lsl-out rig1-theta \\
      --out out/live.csv --idle-timeout 2""")


def add_commands(sub, make_parser) -> dict:
    """Add ``replay`` and ``stream`` to the subparsers ``sub``; ``make_parser(name, help, description, epilog)``."""
    p = make_parser("replay", *_REPLAY)
    p.add_argument("trial", type=Path, help="trial (C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC)")
    p.add_argument("--lsl-out", required=True, metavar="NAME", help="name of the LSL stream to publish")
    p.add_argument("--speed", default="1", help="replay speed, > 0 (default 1: real time), or max")
    p.add_argument("--loop", action="store_true", help="repeat the trial until Ctrl-C")
    p.add_argument("--markers", default=None, metavar="A,B", help="comma-separated markers (default all)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S",
                   help="seconds to wait for a consumer before the first frame (default 30; 0: start at once)")
    p.add_argument("--length-unit", choices=("mm", "m"), default=None,
                   help="coordinate unit of a CSV trial (default mm)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_replay)
    q = make_parser("stream", *_STREAM)
    q.add_argument("--calibration", type=Path, required=True, help="calibration.json from `identify`")
    q.add_argument("--lsl-in", required=True, metavar="NAME", help="name of the LSL marker stream to read")
    q.add_argument("--lsl-source-id", default=None, metavar="ID",
                   help="the --lsl-in stream of this source id (when more than one has its name)")
    q.add_argument("--lsl-host", default=None, metavar="HOST",
                   help="the --lsl-in stream from this host name (when more than one has its name)")
    q.add_argument("--marker", default=None, help="slider marker label (default the calibration's, else the only one)")
    q.add_argument("--lsl-out", default=None, metavar="NAME",
                   help="publish the estimates as an LSL stream of this name")
    q.add_argument("--out", type=Path, default=None, help="CSV of estimate.csv's rows, written as the stream goes")
    q.add_argument("--duration", type=float, default=None, metavar="S", help="end S seconds after the first frame")
    q.add_argument("--idle-timeout", type=float, default=None, metavar="S",
                   help="end after S seconds with no frame (default: wait for the stream)")
    q.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="seconds to look for the stream at the start (default 10)")
    q.add_argument("--wait-consumer", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a consumer of --lsl-out before reading the first frame (default 0)")
    q.add_argument("--rate-hz", type=float, default=None,
                   help="camera frame rate (default the stream's nominal rate; needed when it has none)")
    q.add_argument("--late", choices=("rti", "off"), default="rti",
                   help="a frame that arrives late: one Gauss-Newton step, or none with 50 ms waiting "
                        "(rti, default); off: always the converged solve (a queue may grow)")
    q.add_argument("--continue-on-mismatch", action="store_true",
                   help="on a sustained mismatch with the calibration, go on and mark the rows instead of stopping")
    q.add_argument("--quiet", action="store_true", help="print nothing but errors and the summary")
    q.set_defaults(func=_cmd_stream)
    return {"replay": p, "stream": q}


def _speed(text: str) -> float:
    from pendulum_rig import DataError

    if text.strip().lower() == "max":
        return math.inf
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise DataError(None, "--speed", "a replay speed > 0, or max", repr(text))
    return value


def _cmd_replay(args) -> int:
    from pendulum_rig import DataError, read_trial
    from pendulum_rig.paths import check_input_file

    from pendulum_rig.extras import require_extra

    from ._lsl import _replay_markers, import_pylsl, replay

    require_extra("lsl", what="pendulum-mhe replay")   # one line now, before any input is read
    check_input_file(args.trial, what="trial", expected="a trial file (C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC)")
    speed = _speed(args.speed)
    if not (args.wait >= 0):
        raise DataError(None, "--wait", "seconds >= 0", repr(args.wait))
    markers = None if args.markers is None else [m.strip() for m in args.markers.split(",") if m.strip()]
    import_pylsl()   # not loadable: one line now, before the trial is read
    trial = read_trial(args.trial, length_unit=args.length_unit)
    names = _replay_markers(trial, markers)   # an unknown marker: one line, before anything is printed
    say = (lambda line: None) if args.quiet else _say
    pace = "as fast as possible" if math.isinf(speed) else f"speed {speed:g}x"
    wait = f"; waiting up to {args.wait:g} s for a consumer" if args.wait > 0 else ""
    say(f"replay: LSL stream {args.lsl_out!r}: {', '.join(names)} (+ frame_time_s), {len(trial.time_s)} frames "
        f"at {trial.rate_hz:g} Hz ({trial.duration_s:.1f} s), {pace}{' in a loop' if args.loop else ''}{wait}")
    # Ctrl-C, SIGTERM or SIGHUP sets `stop`: the replay ends between two frames and closes its outlet;
    # a second one raises
    stop = threading.Event()
    with stop_on_signals(stop) as came:
        res = replay(trial, args.lsl_out, speed=speed, loop=args.loop, markers=names, wait_s=args.wait,
                     stop=stop, progress=False if args.quiet else None)
    if came:
        return _stopped(came[0], f"LSL stream {args.lsl_out!r} closed after {res.frames_sent} frames")
    say(f"sent {res.frames_sent} frames ({res.repetitions} repetition{'s' * (res.repetitions != 1)}) in "
        f"{res.wall_s:.2f} s: {res.rate_hz:.1f} Hz achieved")
    return 0


def _cmd_stream(args) -> int:
    from identification import read_calibration
    from pendulum_rig import DataError
    from pendulum_rig.paths import check_input_file, check_output_file

    from ._lsl import import_pylsl
    from ._stream import NEVER_LATE, LatePolicy, stream
    from pendulum_rig.extras import require_extra

    require_extra("lsl", what="pendulum-mhe stream")
    check_input_file(args.calibration, what="--calibration", expected="a calibration.json from `pendulum-mhe identify`")
    if args.out is not None:
        check_output_file(args.out, suffixes=(".csv",), inputs=[args.calibration], what="--out")
    for name, value, low in (("--duration", args.duration, 0.0), ("--idle-timeout", args.idle_timeout, 0.0),
                             ("--rate-hz", args.rate_hz, 0.0)):
        if value is not None and not (value > low and math.isfinite(value)):
            raise DataError(None, name, "a positive number", repr(value))
    for name, value in (("--wait", args.wait), ("--wait-consumer", args.wait_consumer)):
        if not (value >= 0 and math.isfinite(value)):
            raise DataError(None, name, "seconds >= 0", repr(value))
    if not args.lsl_out and args.out is None:
        raise DataError(None, "--lsl-out / --out", "somewhere to put the estimates (one or both)", "neither")
    import_pylsl()
    cal = read_calibration(args.calibration)
    stop = threading.Event()
    # Ctrl-C, SIGTERM or SIGHUP sets `stop`: the loop ends at the next frame boundary, the rows held
    # back are written; a second one raises
    with stop_on_signals(stop) as came:
        res = stream(cal, args.lsl_in, marker=args.marker, lsl_out=args.lsl_out, out=args.out,
                     duration_s=args.duration, idle_s=args.idle_timeout, wait_s=args.wait,
                     consumer_wait_s=args.wait_consumer, rate_hz=args.rate_hz,
                     on_mismatch="continue" if args.continue_on_mismatch else "raise",
                     late=NEVER_LATE if args.late == "off" else LatePolicy(), stop=stop,
                     source_id=args.lsl_source_id, host=args.lsl_host)
        _say(res.summary())
        if args.out is not None:
            _say(f"wrote {res.rows_written} rows to {args.out}")
    if came:
        return _stopped(came[0], "the stream ended at the last frame (the CSV is complete up to it)")
    return 0


def _stopped(signum: int, what: str) -> int:
    """The one line of a replay or stream a signal ended; 128 + its number (130, 143, 129)."""
    try:
        print(f"pendulum-mhe: {describe(signum)}: {what}", file=sys.stderr, flush=True)
    except (OSError, ValueError):   # stderr gone (SIGHUP: the terminal closed)
        pass
    return exit_status(signum)
