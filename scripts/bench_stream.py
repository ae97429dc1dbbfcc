"""Benchmark the online estimator over the Lab Streaming Layer (issue 11): latency, identity, sustained rate.

What it measures, in one process, on the sample rig's held-out trial
(``data/sample/coupled_holdout.c3d``, 60 s at 100 Hz; ``--seconds`` cuts it
to its first S s). The trial is published by :func:`mhe.online._lsl.replay` in a
thread and estimated by :func:`mhe.online._stream.stream` in the main thread, each
run on its own LSL stream name (uuid4); the calibration is identified from
``data/sample/rig.toml`` (30-70 s) or read from ``--calibration``.

1. Real time (``speed=1``), the default MHE (Gauss-Newton to convergence):
   the latency from a frame's arrival to the publication of its estimate
   (median, p95, p99, max, ms), its age (LSL timestamp to publication), the
   frames not solved to convergence ("behind": late rti steps / predictions),
   and the stream's CSV against the offline ``mhe.estimate(trial, cal)``
   (both at the CSV's 10 significant digits): max |theta_stream -
   theta_offline| over all rows, and whether the rows are equal (same count,
   same status text). Once with the default :class:`~mhe.online._stream.LatePolicy`,
   once with a policy that never goes late (identity expected: max diff 0).
   Goals: p99 latency <= 2 ms at 100 Hz; identical at 1x.
1b. Faster than real time, the default policy, the CSV written: ``speed=4``
   (400 frames/s) with the default MHE: frames converged / late rti /
   predicted, max |theta_stream - theta_offline| (goal 1e-9 rad: every frame
   converged, as offline) and the CSV's rows equal; ``speed=10`` (1,000
   frames/s) with the real-time iteration: every frame one rti step (goal:
   none predicted); latency median, p99, p99.9, max.
2. Sustained rate: the replay as fast as possible (``speed=inf``), with the
   default MHE and with the real-time iteration (``WindowOptions(solver="rti")``),
   each with the default and the never-late policy. The rate is frames
   estimated / wall time from the first frame's push into the estimator to
   the end of the last one's (``StreamResult.rate_hz``, frames received per
   second from the first's arrival to the stream's end, is shown too; a run
   is stopped at the trial's last frame, so the two agree closely). For
   reference, the estimator alone (no LSL: :meth:`OnlineEstimator.push` in a
   loop over the trial); the difference per frame against the never-late
   stream is LSL's own cost. Also the max |theta_stream - theta_offline|
   against the offline estimate with the same solver (0 when every frame was
   solved as offline; the late frames' cost otherwise) and the rows the
   mismatch monitor marked (the runs go on: ``on_mismatch="continue"``).
   Goal: sustained >= 1,000 frames/s with the real-time iteration.

Every figure is the median over ``--repeats`` runs (the max diff: the
largest; rows equal: in how many runs). Run from the repository root, in the
dev environment::

    python scripts/bench_stream.py                      # 60 s trial, 3 repeats (about 11 min)
    python scripts/bench_stream.py --quick              # 3 s, 1 repeat (the identification dominates)
    python scripts/bench_stream.py --quick --calibration cal.json       # about 20 s
    python scripts/bench_stream.py --calibration cal.json --seconds 30 --repeats 5

Output is markdown tables on stdout; nothing is written (except ``--save-calibration``).
"""

from __future__ import annotations

import argparse
import io
import math
import shlex
import statistics
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import add_quick, machine_info, require_positive, resolve_defaults  # noqa: E402

GN = "gauss-newton (default)"
IDLE_S = 2.0   # a backstop: a run ends at the trial's last frame (its stop event), or this long after any frame
#: the options that --quick changes: (default, with --quick)
QUICK = {"repeats": (3, 1), "seconds": (None, 3.0)}


def table(head: list[str], rows: list[list]) -> None:
    """Print a markdown table (floats as given: format them before)."""
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" if i == 0 else "---:" for i in range(len(head))) + "|")
    for r in rows:
        print("| " + " | ".join(str(c) for c in r) + " |")
    print()


def cut(trial, name: str, seconds: float | None):
    """The trial's slider marker alone, its first ``seconds`` s (all of it for None)."""
    from pendulum_rig import Trial

    t = np.asarray(trial.time_s, dtype=float)
    n = t.size if seconds is None else int(np.searchsorted(t, t[0] + seconds - 1e-9))
    return Trial(time_s=t[:n].copy(), markers={name: np.asarray(trial.marker(name))[:n].copy()},
                 rate_hz=trial.rate_hz, source=trial.source, name=trial.name)


def timed_estimator(cal, options, rate_hz: float, n_frames: int):
    """An OnlineEstimator that keeps the wall clock of its first push's start and last push's end, each
    frame's theta as published, and the rows marked by the mismatch monitor (it goes on: "continue")."""
    from mhe.online import OnlineEstimator

    class Timed(OnlineEstimator):
        t0 = t1 = None

        def push(self, time_s, slider_mm, *, mode="converged"):
            now = time.perf_counter()
            out = super().push(time_s, slider_mm, mode=mode)
            self.t0 = now if self.t0 is None else self.t0
            self.t1 = time.perf_counter()
            self.theta.update((e.frame, e.theta_rad) for e in out)
            if self.frames >= self.last:
                self.done.set()            # the trial's last frame: the stream ends now (no idle wait)
            return out

        def flush(self):
            out = super().flush()
            self.theta.update((e.frame, e.theta_rad) for e in out)
            return out

        def _count(self, rows):
            self.mismatched += sum(r.mismatch for r in rows)
            return rows

        # the rows as stream() takes them (the writer thread makes their text)
        def pop_settled_rows(self):
            return self._count(super().pop_settled_rows())

        def finish_rows(self, *, check=True):
            return self._count(super().finish_rows(check=check))

    est = Timed(cal, options=options, rate_hz=rate_hz, on_mismatch="continue")
    est.theta, est.mismatched, est.last, est.done = {}, 0, n_frames, threading.Event()
    return est


def stream_run(trial, cal, options, late, speed: float, offline: np.ndarray, out: Path | None = None) -> dict:
    """One replay (thread) -> stream (here) run on fresh uuid4 stream names; its figures."""
    import mhe.online._lsl
    from mhe.online import stream

    name = f"bench-stream-{uuid.uuid4().hex[:12]}"
    est = timed_estimator(cal, options, float(trial.rate_hz), trial.n_frames)
    box: dict = {}

    def publish():
        try:
            box["replay"] = mhe.online._lsl.replay(trial, name, speed=speed, wait_s=30.0)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            box["error"] = exc

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    res = stream(cal, name, out=out, estimator=est, rate_hz=float(trial.rate_hz), idle_s=IDLE_S, late=late,
                 wait_s=10.0, stop=est.done)
    th.join(30.0)
    if "error" in box:
        raise box["error"]
    span = (est.t1 - est.t0) if est.t0 is not None else float("nan")
    sent = box["replay"].frames_sent if "replay" in box else -1
    theta = np.array([est.theta.get(k, np.nan) for k in range(offline.size)])
    d = np.abs(theta - offline)[~(np.isnan(theta) & np.isnan(offline))]
    return {"sent": sent, "frames": res.frames, "estimated": res.estimated, "rti": res.late["rti"],
            "predicted": res.late["predicted"], "behind": res.behind,
            **{f"lat_{k}": v for k, v in res.latency_ms.items()}, **{f"age_{k}": v for k, v in res.age_ms.items()},
            "rate": res.estimated / span if span > 0 else float("nan"), "rate_hz": res.rate_hz,
            "dtheta": float(np.nan_to_num(d, nan=np.inf).max(initial=0.0)), "mismatched": est.mismatched}


def csv_table(text_or_path) -> pd.DataFrame:
    return pd.read_csv(text_or_path, keep_default_na=False, na_values=["", "nan", "NaN"])


def compare(stream_csv: Path, offline: pd.DataFrame) -> tuple[float, bool, int]:
    """max |theta diff| (rad; inf where only one is NaN), rows equal (count and status), rows whose status differs."""
    a = csv_table(stream_csv)
    if len(a) != len(offline):
        return math.inf, False, abs(len(a) - len(offline))
    x, y = a["theta_rad"].to_numpy(float), offline["theta_rad"].to_numpy(float)
    d = np.abs(x - y)[~(np.isnan(x) & np.isnan(y))]
    diff = float(np.nan_to_num(d, nan=np.inf).max(initial=0.0))
    differ = int((a["status"].astype(str).to_numpy() != offline["status"].astype(str).to_numpy()).sum())
    return diff, differ == 0, differ


def alone(trial, name: str, cal, options) -> float:
    """Frames/s of the estimator alone: OnlineEstimator.push over the trial (no LSL), then finish()."""
    from mhe.online import OnlineEstimator

    t, Y = trial.time_s, np.asarray(trial.marker(name), dtype=float)
    online = OnlineEstimator(cal, options=options, rate_hz=float(trial.rate_hz))
    tic = time.perf_counter()
    for k in range(t.size):
        online.push(float(t[k]), Y[k])
    online.finish()
    return t.size / (time.perf_counter() - tic)


def faster(trial, cal, solvers: dict, theta_off: dict, offline: pd.DataFrame, repeats: int) -> None:
    """Section 1b: the replay at 4x (default MHE, with its CSV) and 10x (rti), the default late policy."""
    from mhe.online import LatePolicy

    runs: dict[tuple[float, str], list[dict]] = {(4.0, GN): [], (10.0, "rti"): []}
    with tempfile.TemporaryDirectory(prefix="bench_stream_") as work:
        for i in range(repeats):
            for speed, s in runs:
                out = Path(work) / f"x{speed:g}_{i}.csv"
                r = stream_run(trial, cal, solvers[s], LatePolicy(), speed, theta_off[s], out=out)
                if s == GN:
                    r["diff"], r["equal"], r["differ"] = compare(out, offline)
                runs[(speed, s)].append(r)
    print(f"## 1b. Faster than real time: replay at 4x and 10x ({4 * trial.rate_hz:g} and "
          f"{10 * trial.rate_hz:g} frames/s), default late policy, CSV written")
    print()
    rows = []
    for (speed, s), r in runs.items():
        conv = med(r, "estimated") - med(r, "rti") - med(r, "predicted")
        each = "/".join(f"{x['rti']}" for x in r)
        rows.append([f"{speed:g}x, {s}", f"{med(r, 'frames'):.0f}", f"{conv:.0f}", f"{med(r, 'rti'):.0f} ({each})",
                     f"{med(r, 'predicted'):.0f} ({'/'.join(str(x['predicted']) for x in r)})",
                     f"{max(x['dtheta'] for x in r):.3g}",
                     f"{sum(x['equal'] for x in r)}/{len(r)}" if s == GN else "-",
                     f"{med(r, 'lat_median'):.3f}", f"{med(r, 'lat_p99'):.3f}", f"{med(r, 'lat_p999'):.3f}",
                     f"{med(r, 'lat_max'):.3f}", f"{med(r, 'age_p99'):.3f}"])
    table(["replay", "frames", "not late", "late rti (each run)", "predicted (each run)",
           "max abs dtheta rad vs offline (published)",
           "CSV rows equal", "latency median ms", "p99", "p99.9", "max", "age p99 ms"], rows)
    gn, rti = runs[(4.0, GN)], runs[(10.0, "rti")]
    ok4 = all(x["rti"] == x["predicted"] == 0 and x["dtheta"] <= 1e-9 and x["equal"] for x in gn)
    ok10 = all(x["predicted"] == 0 for x in rti)
    print(f"goal: at 4x every frame converged and equal to the offline estimate (max |dtheta| <= 1e-9 rad, "
          f"CSV rows equal): {'MET' if ok4 else 'NOT MET'}")
    print(f"goal: at 10x with the rti solver every frame one rti step (none predicted): "
          f"{'MET' if ok10 else 'NOT MET'}")
    print()


def med(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=Path, default=ROOT / "data" / "sample" / "rig.toml")
    ap.add_argument("--trial", type=Path, default=ROOT / "data" / "sample" / "coupled_holdout.c3d")
    ap.add_argument("--calibration", type=Path, default=None, help="calibration.json (default: identify the rig)")
    ap.add_argument("--save-calibration", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=None,
                    help="runs of each measurement (median), default 3; --quick 1")
    ap.add_argument("--seconds", type=float, default=None,
                    help="the trial's first S s (default all of it; --quick 3)")
    add_quick(ap, "--seconds 3 --repeats 1; with --calibration it runs in seconds, without it the "
              "identification dominates")
    args = ap.parse_args(argv)
    resolve_defaults(args, **QUICK)
    require_positive(ap, args, "repeats", "seconds")
    repeats, seconds = args.repeats, args.seconds

    import mhe
    from mhe.estimate import csv_frame, slider_marker_name
    from mhe.online import NEVER_LATE, LatePolicy
    from pendulum_rig import read_rig, read_trial

    policies = {"default": LatePolicy(), "never late": NEVER_LATE}
    solvers = {GN: mhe.MHEOptions(),
               "rti": mhe.MHEOptions(window=mhe.WindowOptions(solver="rti"))}

    print("bench_stream: the online estimator over LSL (replay -> stream, one process)")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    for line in machine_info():
        print("  " + line)
    tic = time.perf_counter()
    if args.calibration is not None:
        from identification import read_calibration
        cal = read_calibration(args.calibration)
        how = f"read {args.calibration}"
    else:
        from identification import identify
        cal = identify(read_rig(args.rig))
        how = "identify(rig)"
    if cal.process_noise is None:
        from identification import process_noise
        cal = process_noise(cal, read_rig(args.rig))
    print(f"  calibration: {how} {time.perf_counter() - tic:.1f} s")
    if args.save_calibration is not None:
        cal.write_json(args.save_calibration)
    full = read_trial(args.trial)
    name = slider_marker_name(full, cal)
    trial = cut(full, name, seconds)
    print(f"  trial: {args.trial.name}, {trial.n_frames} frames ({trial.n_frames / trial.rate_hz:g} s at "
          f"{trial.rate_hz:g} Hz), marker {name!r}; {repeats} repeat(s)")
    # the offline references (and every window NLP built once, before any timing): theta as computed,
    # and the default's through the same CSV text as the stream's (float_format %.10g)
    refs = {s: csv_frame(mhe.estimate(trial, cal, options=opts, check=False)) for s, opts in solvers.items()}
    theta_off = {s: ref["theta_rad"].to_numpy(float) for s, ref in refs.items()}
    offline = csv_table(io.StringIO(refs[GN].to_csv(index=False, float_format="%.10g")))
    print()

    # --- 1. real time ------------------------------------------------------------------
    rt: dict[str, list[dict]] = {p: [] for p in policies}
    with tempfile.TemporaryDirectory(prefix="bench_stream_") as work:
        for i in range(repeats):
            for p, late in policies.items():
                out = Path(work) / f"rt_{i}_{p.replace(' ', '_')}.csv"
                r = stream_run(trial, cal, solvers[GN], late, 1.0, theta_off[GN], out=out)
                r["diff"], r["equal"], r["differ"] = compare(out, offline)
                rt[p].append(r)
    print(f"## 1. Real time (speed 1, {trial.rate_hz:g} Hz), default MHE: latency and identity with the "
          "offline estimate")
    print()
    table(["late policy", "frames", "behind (rti/pred)", "latency median ms", "p95", "p99", "p99.9", "max",
           "age median ms", "age p99", "max abs dtheta rad (CSV)", "rows equal", "status rows differing",
           "mismatch rows"],
          [[p, f"{med(r, 'frames'):.0f}", f"{med(r, 'behind'):.0f} ({med(r, 'rti'):.0f}/{med(r, 'predicted'):.0f})",
            f"{med(r, 'lat_median'):.3f}", f"{med(r, 'lat_p95'):.3f}", f"{med(r, 'lat_p99'):.3f}",
            f"{med(r, 'lat_p999'):.3f}", f"{med(r, 'lat_max'):.3f}", f"{med(r, 'age_median'):.3f}",
            f"{med(r, 'age_p99'):.3f}",
            f"{max(x['diff'] for x in r):.3g}", f"{sum(x['equal'] for x in r)}/{len(r)}",
            f"{med(r, 'differ'):.0f}", f"{med(r, 'mismatched'):.0f}"] for p, r in rt.items()])
    print("(latency max: the first 4 frames wait for the prior, up to 4 frame intervals, by design)")
    print()
    p99 = med(rt["default"], "lat_p99")
    same = all(x["equal"] and x["diff"] == 0 for x in rt["never late"])
    same_default = all(x["equal"] and x["diff"] == 0 for x in rt["default"])
    print(f"goal: p99 latency <= 2 ms at 100 Hz (default policy): {p99:.3f} ms -> "
          f"{'MET' if p99 <= 2.0 else 'NOT MET'}")
    print(f"goal: identical to the offline estimate at 1x: never-late policy {'MET' if same else 'NOT MET'}; "
          f"default policy {'MET' if same_default else 'NOT MET'}")
    print()

    faster(trial, cal, solvers, theta_off, offline, repeats)

    # --- 2. sustained rate ---------------------------------------------------------------
    fast: dict[tuple[str, str], list[dict]] = {(s, p): [] for s in solvers for p in policies}
    base: dict[str, list[float]] = {s: [] for s in solvers}
    for _ in range(repeats):
        for s, opts in solvers.items():
            base[s].append(alone(trial, name, cal, opts))
            for p, late in policies.items():
                fast[(s, p)].append(stream_run(trial, cal, opts, late, math.inf, theta_off[s]))
    print("## 2. Sustained rate: replay as fast as possible (speed inf)")
    print()
    rows = []
    for s in solvers:
        a = statistics.median(base[s])
        rows.append([f"{s}, estimator alone (no LSL)", trial.n_frames, trial.n_frames, "-", "-", "-",
                     f"{a:,.0f}", f"{1e3 / a:.3f}", "-", "-", "-", "-"])
        for p in policies:
            r = fast[(s, p)]
            rate = med(r, "rate")
            conv = med(r, "estimated") - med(r, "rti") - med(r, "predicted")
            rows.append([f"{s}, stream, {p} policy", f"{med(r, 'sent'):.0f}", f"{med(r, 'estimated'):.0f}",
                         f"{conv:.0f}", f"{med(r, 'rti'):.0f}", f"{med(r, 'predicted'):.0f}", f"{rate:,.0f}",
                         f"{1e3 / rate:.3f}", f"{med(r, 'rate_hz'):,.0f}",
                         f"{1e6 / rate - 1e6 / a:+.0f}" if p == "never late" else "-",
                         f"{max(x['dtheta'] for x in r):.3g}", f"{med(r, 'mismatched'):.0f}"])
    table(["run", "frames sent", "estimated", "converged", "late rti", "predicted", "frames/s (first->last)",
           "ms/frame", "StreamResult.rate_hz", "LSL cost us/frame", "max abs dtheta rad vs offline (same solver)",
           "mismatch rows"], rows)
    lost = [r for rs in fast.values() for r in rs if r["frames"] != r["sent"]]
    if lost:
        print(f"note: {len(lost)} run(s) received fewer frames than sent "
              f"({', '.join(str(r['frames']) + '/' + str(r['sent']) for r in lost)})")
    rti_def, rti_never = med(fast[("rti", "default")], "rate"), med(fast[("rti", "never late")], "rate")
    print(f"goal: sustained >= 1,000 frames/s with the real-time iteration: every frame one rti step "
          f"(never late) {rti_never:,.0f} frames/s -> {'MET' if rti_never >= 1000 else 'NOT MET'}; "
          f"default policy {rti_def:,.0f} frames/s -> {'MET' if rti_def >= 1000 else 'NOT MET'} "
          f"(of which {med(fast[('rti', 'default')], 'predicted'):.0f} predicted, not solved)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
