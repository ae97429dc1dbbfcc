"""Benchmark the MHE's measurement loss: quadratic against pseudo-Huber, on clean and corrupted logs.

What it measures. The sample rig's held-out trial (default
``data/sample/coupled_holdout.c3d``, 60 s at 100 Hz, slider marker only) is
estimated as recorded ("clean") and with seeded, realistic corruption injected
into a copy of the slider marker (:func:`mhe.corrupt_marker`: ``--events``
events per log, the kinds in turn: ghost markers 20-50 mm away for one frame,
marker swaps of 2-5 frames, jumps of 5-10 frames drifting back), one corrupted
log per ``--seeds`` entry. Each loss's MHE (``N = 20``, Gauss-Newton, the rest
default) is built once and run on every log; the EKF (same model and noise
levels) is the filter reference, and ``--smoother`` adds the full-log smoother
with each loss.

Scored against the true states (``data/sample/truth/coupled_holdout_states.csv.gz``):
theta RMSE and max |error| over the whole log, RMSE over the second after
each event's start ("after ev."), and the outlier marks (:data:`mhe.result.OUTLIER_WEIGHT`):
frames marked, recall of the injected frames displaced by more than 20 mm,
false marks among the untouched frames.

Timing: ``--repeat`` runs of each MHE on each log (the median over runs of each
run's median ms/frame, and of the p95); the ratios are against the quadratic
MHE on the clean log, measured in the same process. The corrupted rows are the
median over the seeds (each seed's figures are printed above the table).

Run from the repository root, in the dev environment::

    python scripts/bench_loss.py                                  # identify the rig first (~20 s)
    python scripts/bench_loss.py --calibration /tmp/cal.json --smoother
    python scripts/bench_loss.py --seeds 0 1 2 3 4 --repeat 5

Output is plain text on stdout; nothing is written (except ``--save-calibration``).
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent

import mhe  # noqa: E402
from mhe import MHEOptions, MovingHorizonEstimator, corrupt_marker  # noqa: E402
from mhe.window import WindowOptions  # noqa: E402
from mhe.estimate import slider_marker_name  # noqa: E402
from pendulum_rig import read_rig, read_trial  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine_info  # noqa: E402

LOSSES = ("quadratic", "huber")
AFTER_S = 1.0          # "after ev.": the second after each event's start
RECALL_MM = 20.0       # recall over the injected frames displaced by more than this


def _rmse(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _median(v) -> float:
    v = [float(x) for x in v if np.isfinite(x)]
    return statistics.median(v) if v else float("nan")


def _score(res, theta_true, after, corruption) -> dict:
    e = np.degrees(res["theta_rad"] - theta_true)
    out = {"rmse": _rmse(e), "max": float(np.nanmax(np.abs(e))), "after": _rmse(e[after]) if after.any() else np.nan,
           "marked": res.n_outliers, "recall": np.nan, "false": int(res.n_outliers), "fallbacks": 0}
    if corruption is not None:
        big = corruption.displacement_mm > RECALL_MM
        out["recall"] = float((res.outlier & big).sum() / big.sum())
        out["false"] = int((res.outlier & ~corruption.injected).sum())
    out["fallbacks"] = int((~res.converged).sum())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=Path, default=ROOT / "data" / "sample" / "rig.toml")
    ap.add_argument("--trial", type=Path, default=ROOT / "data" / "sample" / "coupled_holdout.c3d")
    ap.add_argument("--truth", type=Path, default=ROOT / "data" / "sample" / "truth" / "coupled_holdout_states.csv.gz")
    ap.add_argument("--calibration", type=Path, default=None, help="calibration.json (default: identify the rig)")
    ap.add_argument("--save-calibration", type=Path, default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="one corrupted log per seed")
    ap.add_argument("--events", type=int, default=12, help="corruption events per log (default 12)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each MHE on each log (median), default 3")
    ap.add_argument("--horizon", type=int, default=mhe.horizon.DEFAULT_HORIZON)
    ap.add_argument("--smoother", action="store_true", help="also the full-log smoother with each loss (1 run)")
    args = ap.parse_args(argv)

    print("bench_loss: quadratic vs pseudo-Huber MHE on clean and corrupted logs")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    for line in machine_info():
        print("  " + line)
    rig = read_rig(args.rig)
    trial = read_trial(args.trial)
    truth = pd.read_csv(args.truth)["theta_rad"].to_numpy(float)
    if args.calibration is not None:
        from identification import read_calibration
        cal = read_calibration(args.calibration)
    else:
        from identification import identify
        tic = time.perf_counter()
        cal = identify(rig)
        print(f"calibration: identify(rig) {time.perf_counter() - tic:.1f} s")
    if cal.process_noise is None:
        from identification import process_noise
        cal = process_noise(cal, rig)
    if args.save_calibration is not None:
        cal.write_json(args.save_calibration)
    name = slider_marker_name(trial, cal, rig)
    t = trial.time_s
    Y = trial.marker(name)
    base = trial.select(markers=[name], analogs=[])
    logs = [("clean", None, base)]
    for seed in args.seeds:
        c = corrupt_marker(t, Y, seed=seed, n_events=args.events)
        logs.append((f"seed {seed}", c, dataclasses.replace(base, markers={name: c.marker_mm})))
        kinds = {k: sum(1 for e in c.events if e[0] == k) for k in mhe.corrupt.CORRUPTION_KINDS}
        print(f"  corrupted log, seed {seed}: {len(c.events)} events {kinds}, {int(c.injected.sum())} frames "
              f"moved, {int((c.displacement_mm > RECALL_MM).sum())} by more than {RECALL_MM:g} mm")
    print(f"trial {args.trial.name}: {t.size} frames, {t[-1] - t[0]:.1f} s; sigma {cal.marker_sigma_mm:.3f} mm, "
          f"outlier test: IRLS weight < {mhe.result.OUTLIER_WEIGHT} "
          f"(|e|^2 > {mhe.result.outlier_threshold(3.0):g} at delta 3)")

    def after_mask(c):
        m = np.zeros(t.size, bool)
        if c is not None:
            for _, k, _, _ in c.events:
                m[(t >= t[k]) & (t < t[k] + AFTER_S)] = True
        return m

    model = mhe.estimator_model(cal)
    rows = []   # (method, loss, log, score, med_ms, p95_ms)
    for loss in LOSSES:
        opts = MHEOptions(horizon=args.horizon, window=WindowOptions(loss=loss))
        est = MovingHorizonEstimator(model, options=opts)
        for label, c, tr in logs:
            meds, p95s = [], []
            for _ in range(args.repeat):
                res = mhe.estimate(tr, cal, rig=rig, method=est)
                m, p = res.step_ms()
                meds.append(m)
                p95s.append(p)
            sc = _score(res, truth, after_mask(c), c)
            rows.append(("mhe", loss, label, sc, _median(meds), _median(p95s)))
            print(f"  mhe {loss:9s} {label:7s}: {_median(meds):.3f} ms/frame, RMSE {sc['rmse']:.5f} deg, "
                  f"{res.summary()}")
            sys.stdout.flush()
    for label, c, tr in logs:
        res = mhe.estimate(tr, cal, rig=rig, method="ekf")
        sc = _score(res, truth, after_mask(c), c)
        rows.append(("ekf", "quadratic", label, sc, res.step_ms()[0], res.step_ms()[1]))
        print(f"  ekf {'':9s} {label:7s}: RMSE {sc['rmse']:.5f} deg, {res.summary()}")
    if args.smoother:
        for loss in LOSSES:
            for label, c, tr in logs:
                tic = time.perf_counter()
                res = mhe.estimate(tr, cal, rig=rig, method="smoother",
                                  options=MHEOptions(window=WindowOptions(loss=loss)))
                wall = time.perf_counter() - tic
                sc = _score(res, truth, after_mask(c), c)
                rows.append(("smoother", loss, label, sc, np.nan, np.nan))
                print(f"  smoother {loss:9s} {label:7s}: {wall:.1f} s, RMSE {sc['rmse']:.5f} deg, "
                      f"{res.info.get('iterations')} IPOPT iterations, {res.summary()}")
                sys.stdout.flush()

    # --- table: clean, and the median over the corrupted logs ---------------------------
    base_row = next(r for r in rows if r[:3] == ("mhe", "quadratic", "clean"))
    b_rmse, b_ms = base_row[3]["rmse"], base_row[4]
    print(f"\nresults: theta vs the truth; corrupted = median over {len(args.seeds)} logs of {args.events} events; "
          "ratios vs the quadratic MHE on the clean log")
    head = (f"{'method':9s} {'loss':10s} {'log':10s} {'med ms':>7s} {'p95 ms':>7s} {'x ms':>5s} {'θ RMSE°':>9s} "
            f"{'x RMSE':>7s} {'max|e|°':>8s} {'after ev.°':>10s} {'marked':>6s} {'recall':>6s} {'false':>5s} "
            f"{'not conv.':>9s}")
    print(head)
    print("-" * len(head))
    for method in ("mhe", "ekf", "smoother"):
        for loss in LOSSES:
            for kind in ("clean", "corrupted"):
                sel = [r for r in rows if r[0] == method and r[1] == loss
                       and ((r[2] == "clean") == (kind == "clean"))]
                if not sel:
                    continue
                agg = {k: _median([r[3][k] for r in sel]) for k in sel[0][3]}
                med, p95 = _median([r[4] for r in sel]), _median([r[5] for r in sel])

                def f(v, spec):
                    return format(v, spec) if np.isfinite(v) else "—"
                print(f"{method:9s} {loss:10s} {kind:10s} {f(med, '.3f'):>7s} {f(p95, '.3f'):>7s} "
                      f"{f(med / b_ms, '.2f'):>5s} {agg['rmse']:9.5f} {agg['rmse'] / b_rmse:7.2f} {agg['max']:8.4f} "
                      f"{f(agg['after'], '.5f'):>10s} {agg['marked']:6.0f} {f(agg['recall'], '.2f'):>6s} "
                      f"{agg['false']:5.0f} {agg['fallbacks']:9.0f}")
    print(f"after ev.: θ RMSE over the {AFTER_S:g} s after each event's start. marked: frames marked as outliers; "
          f"recall: of the injected frames moved by more than {RECALL_MM:g} mm; false: marked untouched frames.")
    print("not conv.: frames whose window did not converge at the first attempt (status column). x ms, x RMSE: "
          "ratio to the quadratic MHE on the clean log. EKF outliers: NIS beyond the same false-alarm rate.")

    def pick(loss, kind):
        sel = [r for r in rows if r[0] == "mhe" and r[1] == loss and ((r[2] == "clean") == (kind == "clean"))]
        return _median([r[3]["rmse"] for r in sel])

    q_c, h_c, h_o = pick("quadratic", "clean"), pick("huber", "clean"), pick("huber", "corrupted")
    print(f"\nhuber on clean logs: RMSE {h_c:.5f} vs quadratic {q_c:.5f} deg (ratio {h_c / q_c:.3f}) -> "
          + ("no accuracy cost" if h_c <= 1.01 * q_c else "COSTS ACCURACY"))
    print(f"huber on corrupted logs: {h_o:.5f} deg, {h_o / h_c:.2f}x its clean RMSE; quadratic "
          f"{pick('quadratic', 'corrupted'):.5f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
