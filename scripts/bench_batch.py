"""Benchmark ``pendulum-mhe batch``: serial against a 2-worker LocalCluster, Dask's per-task
overhead, and a rerun with everything cached.

What it measures, in one process, on one study: ``--rigs`` randomised rigs
(:func:`pendulum_rig.random_rig.random_rig`, seeds 1, 2, ...; the non-smooth
simulator; the calibration trials 30 s locked, 4 s slider, 30 s coupled,
``--trials``) with ``--logs`` held-out coupled logs each of ``--log-s``
seconds, listed as ``kind = "log"``; identified by the joint shooting fit
(``--identify``) and estimated by the MHE (and ``--methods``).

1. The whole batch serially (``workers=1``: every task in this process, no Dask).
2. The same batch on a 2-worker ``LocalCluster`` (a fresh output folder: all
   recomputed; the cluster's start-up counted in its wall time). The speed-up
   is (1) / (2), and the tables must agree (checked: theta RMSE to 1e-9).
3. The serial batch rerun on its own output: every task cached. Its wall over (1).
4. The machine's ceiling: one log's task (the first of ``--methods``) alone, then two at once, in two
   plain worker processes (no Dask); 2 x alone / together is the most any
   2-worker run can gain here (2.0 on two free cores; less where the cores
   share a physical core or memory bandwidth).
5. Dask's per-task overhead: one log's task (the same) run ``--repeat`` times as a
   direct call in this process and as ``client.submit(...).result()`` on a
   warm 1-worker LocalCluster (its model built by a first call on each side);
   the two interleaved; the overhead is the median of the pairs' differences,
   shown as a share of the direct call (a ``--log-s`` log's estimation), and
   the part that is scheduling and transfer (submit-to-result minus the
   task's own wall inside the worker).

Also printed: the estimation throughput per worker (logs of ``--log-s`` s per
hour, from the tasks' own wall times) and what that gives for N workers.

Usage::

    python scripts/bench_batch.py [--rigs 2] [--logs 8] [--log-s 60] [--repeat 7] [--out DIR]   # ~18 min
    python scripts/bench_batch.py --quick     # 1 rig of 10/2/6 s trials (classical), 2 logs of 4 s (EKF), 1 pair
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import add_quick, machine_info, require_positive, resolve_defaults  # noqa: E402

LOG = '\n[[trial]]\nfile = "{file}"\nkind = "log"\n'
#: the options that --quick changes: (default, with --quick)
QUICK = {"rigs": (2, 1), "logs": (8, 2), "log_s": (60.0, 4.0), "repeat": (7, 1), "trials": ("30,4,30", "10,2,6"),
         "identify": ("shooting", "classical"), "methods": ("mhe", "ekf"), "report": (True, False)}


def make_rig(seed: int, folder: Path, n_logs: int, log_s: float, trials_s=(30.0, 4.0, 30.0)) -> Path:
    """A randomised rig with its calibration trials and ``n_logs`` held-out logs, as ``rig.toml``."""
    import dataclasses

    from pendulum_rig import simulate_rig
    from pendulum_rig.random_rig import random_rig
    from pendulum_rig.synth import TrialSpec

    rr = random_rig(seed, durations_s=(*trials_s, log_s))
    cal = [t for t in rr.options.trials if t.in_manifest]
    hold = next(t for t in rr.options.trials if not t.in_manifest)
    rng = np.random.default_rng(seed)
    logs = [TrialSpec(f"log_{k:02d}", "coupled", log_s, theta0_rad=float(rng.choice([-1, 1]) * rng.uniform(0.2, 0.6)),
                      r0_offset_mm=hold.r0_offset_mm, in_manifest=False) for k in range(n_logs)]
    opts = dataclasses.replace(rr.options, trials=tuple(cal + logs), rate_hz=100.0)
    simulate_rig(rr.params, folder, options=opts)
    manifest = folder / "rig.toml"
    manifest.write_text(manifest.read_text() + "".join(LOG.format(file=f"{t.name}.c3d") for t in logs))
    return manifest


def overhead(manifest: Path, out: Path, repeat: int, method: str = "mhe") -> dict:
    """One log's ``method`` task as a direct call in this process and through a warm 1-worker LocalCluster.

    The two are interleaved (direct, Dask, direct, ...) so that a drift of the
    machine's speed falls on both. Returns the medians (s): ``direct``,
    ``dask`` (submit to result), ``in_task`` (the task's own wall inside the
    worker) and ``pairs`` (the median of the per-pair differences Dask - direct).
    """
    from distributed import Client, LocalCluster
    from identification import read_calibration
    from mhe.batch._runner import LOCAL_CONFIG
    from mhe.batch._tasks import estimate_task
    from mhe.horizon import MHEOptions
    from pendulum_rig import read_rig

    import dask

    rig = read_rig(manifest, read_logs=False)
    cal = {"calibration": read_calibration(out / manifest.parent.name / "calibration.json")}
    log = str(rig.logs[0].file)
    args = (cal, log, method, MHEOptions(), rig.slider_marker, rig.csv_length_unit, None)
    estimate_task(*args)                                  # build the model here once
    direct, through, inside = [], [], []
    with dask.config.set(LOCAL_CONFIG), LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                                     dashboard_address=None) as cluster, Client(cluster) as client:
        client.submit(estimate_task, *args, pure=False).result()   # and in the worker
        for _ in range(repeat):
            t0 = time.perf_counter()
            estimate_task(*args)
            direct.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            value = client.submit(estimate_task, *args, pure=False).result()
            through.append(time.perf_counter() - t0)
            inside.append(value["wall_s"])
    med = statistics.median
    return {"direct": med(direct), "dask": med(through), "in_task": med(inside),
            "pairs": med([b - a for a, b in zip(direct, through, strict=True)]),
            "transfer": med([b - c for b, c in zip(through, inside, strict=True)])}


def ceiling(manifest: Path, out: Path, repeat: int, method: str = "mhe") -> float:
    """The machine's own limit: one log's ``method`` task alone, then two at once, in two plain processes
    (``concurrent.futures``, no Dask): ``2 x alone / together`` is the best speed-up 2 workers can give."""
    from concurrent.futures import ProcessPoolExecutor

    from identification import read_calibration
    from mhe.batch._tasks import estimate_task
    from mhe.horizon import MHEOptions
    from pendulum_rig import read_rig

    rig = read_rig(manifest, read_logs=False)
    cal = {"calibration": read_calibration(out / manifest.parent.name / "calibration.json")}
    args = (cal, str(rig.logs[0].file), method, MHEOptions(), rig.slider_marker, rig.csv_length_unit, None)
    alone, together = [], []
    with ProcessPoolExecutor(max_workers=2) as pool:
        list(pool.map(estimate_task, *zip(args, args, strict=True)))   # both processes build the model
        for _ in range(repeat):
            t0 = time.perf_counter()
            pool.submit(estimate_task, *args).result()
            alone.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            list(pool.map(estimate_task, *zip(args, args, strict=True)))
            together.append(time.perf_counter() - t0)
    return 2 * statistics.median(alone) / statistics.median(together)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=None, help="randomised rigs (default 2; --quick 1)")
    ap.add_argument("--logs", type=int, default=None, help="held-out logs per rig (default 8; --quick 2)")
    ap.add_argument("--log-s", type=float, default=None, help="each log's length, s (default 60; --quick 4)")
    ap.add_argument("--trials", default=None,
                    help="the locked, slider and coupled calibration trials' lengths, s (default 30,4,30; "
                    "--quick 10,2,6)")
    ap.add_argument("--identify", choices=("shooting", "classical"), default=None,
                    help="identification method (default shooting; --quick classical)")
    ap.add_argument("--methods", default=None,
                    help="estimation methods, comma-separated; the first is the one timed alone (default mhe; "
                    "--quick ekf)")
    ap.add_argument("--repeat", type=int, default=None,
                    help="pairs of runs of the overhead measurement (median; default 7; --quick 1)")
    ap.add_argument("--report", action=argparse.BooleanOptionalAction, default=None,
                    help="the batch writes its HTML report and plots (default yes; --quick no)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default a temporary one, removed)")
    add_quick(ap, "--rigs 1 --logs 2 --log-s 4 --trials 10,2,6 --identify classical --methods ekf --no-report "
              "--repeat 1, the ceiling measured once")
    args = ap.parse_args(argv)
    resolve_defaults(args, **QUICK)
    try:
        trials_s = tuple(float(x) for x in args.trials.split(","))
    except ValueError:
        trials_s = ()
    if len(trials_s) != 3 or min(trials_s) <= 0:
        ap.error(f"--trials: three positive lengths, s (locked,slider,coupled), found {args.trials!r}")
    require_positive(ap, args, "rigs", "logs", "repeat", "log_s")

    from mhe.batch import BatchOptions, batch

    print("\n".join(machine_info()), flush=True)
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        manifests = [make_rig(s + 1, work / f"rig{s + 1}", args.logs, args.log_s, trials_s)
                     for s in range(args.rigs)]
        t_sim = time.perf_counter() - t0
        opts = BatchOptions(methods=tuple(args.methods.split(",")), identify_method=args.identify,
                            report=args.report)
        serial = batch(manifests, work / "serial", options=opts, workers=1)
        local = batch(manifests, work / "local2", options=opts, workers=2, dashboard=False)
        again = batch(manifests, work / "serial", options=opts, workers=1)
        a, b = serial.table, local.table
        same = np.allclose(a["theta_rmse_deg"].to_numpy(float), b["theta_rmse_deg"].to_numpy(float), rtol=1e-9,
                           equal_nan=True) and a["status"].equals(b["status"])
        ov = overhead(manifests[0], work / "serial", args.repeat, opts.methods[0])
        top = ceiling(manifests[0], work / "serial", 1 if args.quick else max(3, args.repeat // 2), opts.methods[0])
        est = a[(a["log"] != "") & (a["status"] == "ok")]
        per_log_s = float(est["wall_s"].mean())
        ident = a[(a["log"] == "") & (a["status"] == "ok")]["wall_s"]
        n_tasks = serial.tasks
        print(f"study: {args.rigs} rigs x {args.logs} logs of {args.log_s:g} s at 100 Hz, methods {args.methods}, "
              f"calibration trials {args.trials} s identified by {args.identify}, report {args.report}; "
              f"{n_tasks} tasks ({serial.failed} failed); simulated in {t_sim:.0f} s")
        print()
        print(f"{'run':40s} {'wall s':>9s} {'ratio':>9s}")
        print(f"{'serial (--workers 1, no Dask)':40s} {serial.wall_s:9.1f} {1.0:9.2f}")
        print(f"{'LocalCluster, 2 workers':40s} {local.wall_s:9.1f} {serial.wall_s / local.wall_s:9.2f}x faster")
        print(f"{'  the machine: 2 plain processes at once':40s} {'':9s} {top:9.2f}x (ceiling: 2 x one alone / "
              "two together, no Dask)")
        print(f"{'rerun, everything cached':40s} {again.wall_s:9.2f} {100 * again.wall_s / serial.wall_s:8.2f} %")
        print(f"  tables of serial and LocalCluster equal (theta RMSE to 1e-9): {same}; "
              f"rerun: {again.computed} computed, {again.cached} cached")
        print()
        d = ov["direct"]
        print(f"per-task overhead of Dask (one {args.log_s:g} s log's {opts.methods[0]} task, {args.repeat} "
              "interleaved pairs, "
              "medians):")
        print(f"  direct call {d:.3f} s; through a warm 1-worker LocalCluster {ov['dask']:.3f} s "
              f"(the task itself {ov['in_task']:.3f} s in the worker)")
        print(f"  overhead per task {ov['pairs']:+.3f} s = {100 * ov['pairs'] / d:+.2f} % of the direct call; "
              f"of which scheduling and transfer (submit to result minus the task's own time) "
              f"{ov['transfer']:.3f} s = {100 * ov['transfer'] / d:.2f} %")
        print()
        print(f"identification per rig: {ident.mean():.1f} s (mean); estimation per {args.log_s:g} s log: "
              f"{per_log_s:.2f} s (mean task wall, {args.methods})")
        rate = 3600.0 / per_log_s
        print(f"throughput per worker: {rate:.0f} logs of {args.log_s:g} s per hour "
              f"({rate * args.log_s / 3600:.0f} h of recording per hour); N workers on N cores: N x that")
        return 0 if same else 1
    finally:
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
