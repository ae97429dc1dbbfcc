"""Benchmark the input checks and the resources of long logs: pre-flight cost, manifests, a 1-hour log.

What it measures.

1. The pre-flight check (:func:`mhe.preflight`) on the sample rig's held-out
   trial (60 s at 100 Hz): the median of ``--repeat`` runs, against reading
   the same trial (``read_trial``) and the MHE's median time of one frame,
   measured in the same process.
2. Reading rig manifests of 20, 200 and 2,000 distinct trial files
   (``--sizes``; copies of a 2 s tidy CSV), seconds per entry (linear: the
   same figure at every size), and a manifest of 20,000 entries naming one
   file (``--duplicates``), refused at its second entry.
3. A 1-hour log at 100 Hz (``--log-s``; 360,001 frames, the paper-preset rig
   simulated by the non-smooth simulator, a tidy CSV of 26 MB): read, estimated
   and written (``estimate.csv``) by each of ``--methods`` in a fresh process,
   its wall time and peak resident memory; the baseline is a fresh process that
   only imports the package and reads the calibration. A method whose process
   fails is listed as failed with its last error line.

Run from the repository root, in the dev environment::

    python scripts/bench_resources.py                       # identify the sample rig first; ~11 min on 2
                                                            #   shared cores (the 1-hour log: simulated 80 s,
                                                            #   the MHE 5 min, the EKF 2 min)
    python scripts/bench_resources.py --calibration /tmp/cal.json --methods ekf
    python scripts/bench_resources.py --skip-hour            # sections 1 and 2 only (~30 s)
    python scripts/bench_resources.py --quick --calibration /tmp/cal.json   # every section, smallest (~20 s)

Output is plain text on stdout; the temporary files are removed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import add_quick, machine_info, require_positive, resolve_defaults  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data" / "sample"
#: the options that --quick changes: (default, with --quick)
QUICK = {"repeat": (20, 3), "sizes": ([20, 200, 2000], [20]), "duplicates": (20000, 200), "log_s": (3600.0, 10.0),
         "methods": ("mhe,ekf", "mhe")}

_CHILD = r"""
import json, sys, time

def hwm_mb():
    # the peak resident memory of this process image (VmHWM; getrusage's ru_maxrss keeps the
    # parent's peak across fork + exec)
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024

t0 = time.perf_counter()
from identification import read_calibration
from mhe import estimate, write_estimate
from pendulum_rig import read_trial
cal = read_calibration(sys.argv[1])
method, log, out = sys.argv[2], sys.argv[3], sys.argv[4]
base = hwm_mb()
t1 = time.perf_counter()
if method != "baseline":
    trial = read_trial(log)
    t2 = time.perf_counter()
    res = estimate(trial, cal, method=method)
    t3 = time.perf_counter()
    write_estimate(res, out)
    t4 = time.perf_counter()
    med = res.step_ms()[0]
else:
    t2 = t3 = t4 = t1
    med = float("nan")
print(json.dumps({"import_mb": base, "peak_mb": hwm_mb(),
                  "read_s": t2 - t1, "estimate_s": t3 - t2, "write_s": t4 - t3, "ms_frame": med}))
"""


def _calibration(path: str | None, tmp: Path) -> Path:
    if path:
        return Path(path)
    from identification import identify
    from pendulum_rig import read_rig

    rig = read_rig(SAMPLE / "rig.toml")
    cal = identify(rig)
    return cal.write_json(tmp / "calibration.json")


def _preflight(cal_path: Path, repeat: int) -> None:
    from identification import read_calibration
    from mhe import MovingHorizonEstimator, MHEOptions, estimate, estimator_model, preflight
    from pendulum_rig import read_trial

    cal = read_calibration(cal_path)
    path = SAMPLE / "coupled_holdout.c3d"
    reads, checks = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        trial = read_trial(path)
        t1 = time.perf_counter()
        preflight(trial, cal, marker="SLIDER")
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        checks.append(t2 - t1)
    est = MovingHorizonEstimator(estimator_model(cal), options=MHEOptions())
    mhe_ms = estimate(trial.select(stop_s=10.0), cal, method=est).step_ms()[0]
    pf, rd = statistics.median(checks) * 1e3, statistics.median(reads) * 1e3
    print(f"\n1. pre-flight check, {trial.source} ({trial.n_frames} frames), median of {repeat}")
    print(f"   {'step':34s} {'ms':>9s} {'ratio':>8s}")
    print(f"   {'read_trial (baseline)':34s} {rd:9.2f} {1.0:8.2f}")
    print(f"   {'preflight':34s} {pf:9.2f} {pf / rd:8.2f}")
    print(f"   {'one MHE frame (median)':34s} {mhe_ms:9.3f} {mhe_ms / rd:8.3f}")
    print(f"   the check costs {pf / mhe_ms:.1f} MHE frames (goal: under 50 ms)")


def _distinct(csv: bytes, i: int) -> bytes:
    """`csv` with its first data row's second cell given trailing digits: another recording by content
    (the value moves by under 1e-6 of its unit), the same trial to read."""
    lines = csv.split(b"\n")
    cells = lines[1].split(b",")
    cells[1] += (b"" if b"." in cells[1] else b".") + f"{i:07d}".encode()
    lines[1] = b",".join(cells)
    return b"\n".join(lines)


def _manifests(tmp: Path, sizes: list[int], duplicates: int) -> None:
    from pendulum_rig import DataError, SynthOptions, TrialSpec, paper_preset, read_rig, read_trial, simulate_rig
    from pendulum_rig.manifest import manifest_text

    src = tmp / "src"
    simulate_rig(paper_preset(), src, options=SynthOptions(
        trials=(TrialSpec("coupled_decay", "coupled", 2.0, theta0_rad=0.3),), formats=("csv",), seed=0))
    one = (src / "coupled_decay.csv").read_bytes()
    print("\n2. rig manifests (distinct 2 s CSV trials)")
    print(f"   {'entries':>8s} {'read_rig s':>11s} {'ms per entry':>13s}")
    for n in sizes:
        folder = tmp / f"m{n}"
        folder.mkdir()
        for i in range(n):       # each its own recording (a byte copy is one listed twice: refused)
            (folder / f"t{i}.csv").write_bytes(_distinct(one, i))
        (folder / "rig.toml").write_text(manifest_text(name="bench", slider_marker="SLIDER", pendulum_marker="PEND",
                                                      trials=[(f"t{i}.csv", "coupled") for i in range(n)]))
        t0 = time.perf_counter()
        read_rig(folder / "rig.toml")
        wall = time.perf_counter() - t0
        print(f"   {n:8d} {wall:11.2f} {1e3 * wall / n:13.2f}")
    folder = tmp / "dup"
    folder.mkdir()
    (folder / "t.csv").write_bytes(one)
    (folder / "rig.toml").write_text(manifest_text(name="bench", slider_marker="SLIDER", pendulum_marker="PEND",
                                                  trials=[("t.csv", "coupled")] * duplicates))
    t0 = time.perf_counter()
    try:
        read_rig(folder / "rig.toml")
        verdict = "read (unexpected)"
    except DataError as exc:
        verdict = str(exc).split(": ", 1)[1]
    print(f"   {duplicates:,} entries of one file: {time.perf_counter() - t0:.2f} s, {verdict}")
    del read_trial


def _hour(cal_path: Path, tmp: Path, methods: list[str], seconds: float) -> None:
    from pendulum_rig import SynthOptions, TrialSpec, paper_preset, simulate_rig

    t0 = time.perf_counter()
    simulate_rig(paper_preset(), tmp / "hour", options=SynthOptions(
        trials=(TrialSpec("hour", "coupled", seconds, theta0_rad=0.4, r0_offset_mm=5.0),), formats=("csv",), seed=1))
    log = tmp / "hour" / "hour.csv"
    print(f"\n3. a {seconds:g} s log at 100 Hz ({log.stat().st_size / 1e6:.3g} MB CSV, simulated in "
          f"{time.perf_counter() - t0:.0f} s), each method in a fresh process")
    print(f"   {'method':10s} {'read s':>7s} {'estimate s':>11s} {'write s':>8s} {'ms/frame':>9s} {'peak MB':>8s} "
          f"{'over baseline':>14s}")
    base = None
    for method in ["baseline"] + methods:
        out = subprocess.run([sys.executable, "-c", _CHILD, str(cal_path), method, str(log), str(tmp / "est.csv")],
                             capture_output=True, text=True, check=False)
        if out.returncode != 0:
            last = (out.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"   {method:10s} failed (exit {out.returncode}): {last}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        base = r["peak_mb"] if base is None else base
        print(f"   {method:10s} {r['read_s']:7.2f} {r['estimate_s']:11.1f} {r['write_s']:8.2f} {r['ms_frame']:9.3f} "
              f"{r['peak_mb']:8.0f} {r['peak_mb'] - base:14.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration", default=None, help="calibration.json of the sample rig (default: identify it)")
    ap.add_argument("--repeat", type=int, default=None, help="runs of the pre-flight check (default 20; --quick 3)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="manifest sizes, entries (default 20 200 2000; --quick 20)")
    ap.add_argument("--duplicates", type=int, default=None,
                    help="entries of the manifest naming one file (default 20000; --quick 200)")
    ap.add_argument("--methods", default=None, help="methods run on the long log (default mhe,ekf; --quick mhe)")
    ap.add_argument("--log-s", type=float, default=None, help="the long log's length, s (default 3600; --quick 10)")
    ap.add_argument("--skip-hour", action="store_true", help="leave out the long log")
    add_quick(ap, "--repeat 3 --sizes 20 --duplicates 200 --log-s 10 --methods mhe; with --calibration it runs "
              "in seconds, without it the identification dominates")
    args = ap.parse_args(argv)
    resolve_defaults(args, **QUICK)
    require_positive(ap, args, "repeat", "sizes", "log_s")
    if args.duplicates < 2:
        ap.error(f"--duplicates must be at least 2, found {args.duplicates}")
    for line in machine_info():
        print(line)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cal = _calibration(args.calibration, tmp)
        _preflight(cal, args.repeat)
        _manifests(tmp, args.sizes, args.duplicates)
        if not args.skip_hour:
            _hour(cal, tmp, [m.strip() for m in args.methods.split(",") if m.strip()], args.log_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
