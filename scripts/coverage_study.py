"""Coverage study: do the reported standard deviations cover the truth on rigs unlike the sample?

For each seed, a rig is drawn from the wide ranges of
:class:`pendulum_rig.random_rig.RigRanges` (frequency ratio 1.8-15, Coulomb
0-0.12, damping ratios 5e-4-1e-2, marker offsets +-100 mm either side, plane
yaw 0-360 deg, 60-250 Hz, 0.05-0.8 mm noise, dropouts, encoder of either
sign), simulated by the non-smooth simulator, written as C3D,
identified, and its held-out log estimated by the MHE from the slider marker
alone (:func:`mhe.synthetic.run_synthetic`). Printed:

* per rig: what was drawn, the identification time, the largest |z| (error
  in reported std), the tolerances missed, theta RMSE against the truth in
  the reference's convention and the share of frames within 2 theta_std;
* over all (rig, parameter) pairs: the share within 2 and within 3 reported
  std (the goal: about 95 % and at least 99 %), and within the tolerances;
* theta: RMSE median / max, coverage median.

``--out FILE.csv`` writes every (rig, parameter) row. Rigs run in
``--workers`` processes (default 2).

    python scripts/coverage_study.py --seeds 0-19
    python scripts/coverage_study.py --seeds 0-39 --workers 2 --out out/coverage.csv
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

from mhe.synthetic import run_synthetic
from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.random_rig import random_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine_info  # noqa: E402

#: Quantities whose coverage is counted (the identified parameters and the derived ratios).
COVERED = ("alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L", "zeta_theta", "zeta_q",
           "omega_q_over_omega_theta")


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def _one(args):
    seed, durations = args
    with tempfile.TemporaryDirectory(prefix=f"coverage_{seed}_") as tmp:
        return run_synthetic(random_rig(seed, durations_s=durations), tmp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 or 3,5,8 (default 0-19)")
    ap.add_argument("--durations", default="30,4,30,20",
                    help="locked, slider, coupled and held-out trial lengths, s (default 30,4,30,20)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="CSV of every (rig, parameter) row")
    args = ap.parse_args(argv)
    durations = tuple(float(x) for x in args.durations.split(","))
    seeds = _seeds(args.seeds)
    for line in machine_info():
        print(line)
    t0 = time.perf_counter()
    jobs = [(s, durations) for s in seeds]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            runs = list(pool.map(_one, jobs))
    else:
        runs = [_one(j) for j in jobs]
    print(f"\n{len(runs)} rigs in {time.perf_counter() - t0:.0f} s ({args.workers} workers)\n")
    head = (f"{'seed':>4} {'ratio':>5} {'mu':>5} {'zq':>6} {'Hz':>4} {'noise':>5} {'yaw':>4} {'enc':>3} "
            f"{'id s':>5} {'max|z|':>6} {'missed tolerances':30s} {'theta deg':>9} {'>1 s':>8} {'oracle':>8} "
            f"{'in 2sd':>6} "
            f"{'rms z':>5}")
    print(head)
    print("-" * len(head))
    frames, thetas = [], []
    for r in runs:
        d = r.rig
        prefix = (f"{r.seed:4d} {d['ratio']:5.2f} {d['mu_true']:5.3f} {d['zeta_q_true']:6.4f} {d['rate_hz']:4.0f} "
                  f"{d['noise_mm']:5.2f} {d['yaw_deg']:4.0f} {d['encoder_sign']:+3d}")
        if not r.ok:
            print(f"{prefix} FAILED {r.error}")
            continue
        df = r.to_frame()
        frames.append(df)
        cov = df[df["name"].isin(COVERED)]
        zmax = np.nanmax(np.abs(cov["z"].to_numpy(dtype=float)))
        missed = ",".join(df.loc[df["within"] == False, "name"])  # noqa: E712 (None = no tolerance)
        thetas.append((r.theta_rmse_deg, r.theta_within_2std, r.theta_tracked_rmse_deg, r.theta_rms_z,
                       r.theta_oracle_rmse_deg))
        print(f"{prefix} {r.wall_s.get('identify', math.nan):5.1f} {zmax:6.2f} {missed or '-':30s} "
              f"{r.theta_rmse_deg:9.5f} {r.theta_tracked_rmse_deg:8.5f} {r.theta_oracle_rmse_deg:8.5f} "
              f"{r.theta_within_2std:6.3f} "
              f"{r.theta_rms_z:5.2f}")
    if not frames:
        return 1
    all_rows = pd.concat(frames, ignore_index=True)
    cov = all_rows[all_rows["name"].isin(COVERED) & np.isfinite(all_rows["z"].astype(float))]
    z = np.abs(cov["z"].astype(float).to_numpy())
    tol = all_rows[all_rows["within"].notna()]
    th = np.array(thetas)
    print(f"\ncoverage over {len(z)} (rig, parameter) pairs with a std: within 2 std {np.mean(z <= 2):.3f}, "
          f"within 3 std {np.mean(z <= 3):.3f}  (goals: about 0.95 and at least 0.99)")
    zn = np.abs(cov["z_noise"].astype(float).to_numpy())
    zn = zn[np.isfinite(zn)]
    print(f"  with the noise's share of the std alone (no bias share): within 2 std {np.mean(zn <= 2):.3f}, "
          f"within 3 std {np.mean(zn <= 3):.3f}, RMS z {np.sqrt(np.mean(zn**2)):.2f}; with it: RMS z "
          f"{np.sqrt(np.mean(z**2)):.2f}")
    worst = cov.assign(absz=z).sort_values("absz", ascending=False).head(5)
    print("largest |z|: " + ", ".join(f"seed {int(w.seed)} {w.name} {w.z:+.2f}" for w in worst.itertuples()))
    print(f"within the identification tolerances: {tol['within'].astype(bool).mean():.3f} of {len(tol)} "
          f"(rig, quantity) pairs; failed rigs: {sum(not r.ok for r in runs)} of {len(runs)}")
    print(f"theta RMSE (deg) median {np.median(th[:, 0]):.5f}, max {np.max(th[:, 0]):.5f}; after the first "
          f"second: median {np.median(th[:, 2]):.5f}, max {np.max(th[:, 2]):.5f}; frames within 2 theta_std: "
          f"median {np.median(th[:, 1]):.3f}, min {np.min(th[:, 1]):.3f}; RMS z median {np.median(th[:, 3]):.2f}")
    print(f"theta after the first second <= 0.01 deg on {np.mean(th[:, 2] <= 0.01):.3f} of the rigs; <= max(0.01 deg, "
          f"2 x the true calibration's) on {np.mean(th[:, 2] <= np.maximum(0.01, 2 * th[:, 4])):.3f}; true "
          f"calibration: median {np.median(th[:, 4]):.5f}, max {np.max(th[:, 4]):.5f} deg")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out, all_rows.to_csv(index=False))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
