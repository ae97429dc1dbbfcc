"""Coverage study: do the reported uncertainties cover the truth on rigs unlike the sample?

For each seed, a rig is drawn (:func:`pendulum_rig.random_rig.random_rig`) from
the ranges of its family (``--family``, :data:`FAMILIES`):

* ``default``: the wide ranges of :class:`pendulum_rig.random_rig.RigRanges`
  (frequency ratio 1.8-15, Coulomb 0-0.12, damping ratios 5e-4-1e-2, marker
  offsets +-100 mm either side, plane yaw 0-360 deg, 60-250 Hz, 0.05-0.8 mm
  noise, dropouts, encoder of either sign);
* ``heavy-friction``: those with Coulomb mu 0.08-0.15, at 60 Hz with 0.5 mm noise;
* ``slow-slider``: those with the frequency ratio 1.5-2.0 (about the 2:1
  internal resonance and below) and mu 0-0.15, at 60 Hz;
* ``all``: the three mixed over the seeds (seed % 3: 0 default, 1
  heavy-friction, 2 slow-slider).

Each rig is simulated by the non-smooth simulator, written as C3D,
identified, and its held-out log estimated by the MHE from the slider marker
alone and by the full-log smoother (:func:`mhe.synthetic.run_synthetic`). Printed:

* per rig: its family, what was drawn, the identification time, the largest
  |z| (error in reported std), the tolerances missed, theta RMSE against the
  truth in the reference's convention, the share of frames within 2
  theta_std, the ratio MHE / smoother of the theta RMSE after the first
  second, and at ``--bound-frames`` frames drawn after the first second the
  ratios MHE / full-information estimate (:func:`mhe.full_information`: the
  best an estimator that sees only past frames can do; about 1 when the MHE
  is as good as an online estimate can be) and full-information / smoother
  (what the frames still to come add, which no online estimator has);
* over all (rig, parameter) pairs: the share within 2 and within 3 reported
  std (the goal: about 95 % and at least 99 %), and within the tolerances;
* per family and over all, over the (rig, parameter) pairs of the identified
  parameters (:data:`IDENTIFIED`): the share whose truth lies inside the
  calibration's ``interval_95`` (goal >= 0.93; NaN while calibrations have
  none) and the share within 3 std where a std is given (goal >= 0.99); the
  median and max of the ratio MHE / smoother (goal <= 1.5 on heavy-friction
  rigs) and of the two ratios at the drawn frames;
* theta: RMSE median / max, coverage median.

``--out FILE.csv`` writes every (rig, parameter) row (with its family and the
interval columns ``low``, ``high``, ``inside``). Rigs run in ``--workers``
processes (default 2).

    python scripts/coverage_study.py --seeds 0-19
    python scripts/coverage_study.py --family all --seeds 0-39 --workers 2 --out out/coverage.csv
    python scripts/coverage_study.py --family all --seeds 0-5 --durations 30,4,30,20
    python scripts/coverage_study.py --seeds 0 --durations 2,1,4,6 --workers 1   # the smallest run (~20 s CPU)
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from mhe.synthetic import run_synthetic
from pendulum_rig.atomic import write_text_atomic
from pendulum_rig.random_rig import RandomRig, RigRanges, random_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine_info  # noqa: E402

#: Quantities whose coverage is counted (the identified parameters and the derived ratios).
COVERED = ("alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L", "zeta_theta", "zeta_q",
           "omega_q_over_omega_theta")
#: The identified parameters: those whose interval_95 and 3 std coverage the family summaries count.
IDENTIFIED = ("alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L")


@dataclass(frozen=True)
class Family:
    """A family of randomised rigs: what makes it hard, its ranges and the recording it fixes.

    Attributes
    ----------
    what : str
        One line for the tables.
    ranges : RigRanges
    overrides : dict
        :class:`pendulum_rig.SynthOptions` fields set instead of drawn (``rate_hz`` in Hz,
        ``noise_mm`` in mm).
    """

    what: str
    ranges: RigRanges = RigRanges()
    overrides: dict = field(default_factory=dict)

    def rig(self, seed: int, durations_s: tuple, **more) -> RandomRig:
        """The seed's rig of this family (``more``: further SynthOptions overrides)."""
        return random_rig(seed, ranges=self.ranges, durations_s=durations_s, **{**self.overrides, **more})


#: The families of ``--family`` (the module docstring's ranges).
FAMILIES = {
    "default": Family("RigRanges' wide ranges"),
    "heavy-friction": Family("Coulomb mu 0.08-0.15, 60 Hz, 0.5 mm noise", RigRanges(mu=(0.08, 0.15)),
                             {"rate_hz": 60.0, "noise_mm": 0.5}),
    "slow-slider": Family("frequency ratio 1.5-2.0, mu 0-0.15, 60 Hz",
                          RigRanges(frequency_ratio=(1.5, 2.0), mu=(0.0, 0.15)), {"rate_hz": 60.0}),
}
#: ``--family all``: seed % 3 picks the family.
MIXED = ("default", "heavy-friction", "slow-slider")


def family_of(family: str, seed: int) -> str:
    """The family of ``seed`` under ``--family family`` (``all``: :data:`MIXED` by ``seed % 3``)."""
    return MIXED[seed % 3] if family == "all" else family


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
    seed, durations, family, bound_frames = args
    with tempfile.TemporaryDirectory(prefix=f"coverage_{seed}_") as tmp:
        return run_synthetic(FAMILIES[family].rig(seed, durations), tmp, bound_frames=bound_frames)


def _share(flags) -> tuple[float, int]:
    """The share of True among ``flags`` (None and NaN left out) and how many were counted."""
    kept = [bool(f) for f in flags if f is not None and not (isinstance(f, float) and math.isnan(f))]
    return (float(np.mean(kept)) if kept else math.nan), len(kept)


def _median_max(values) -> tuple[float, float]:
    r = np.asarray([x for x in values if math.isfinite(x)])
    return (float(np.median(r)), float(np.max(r))) if r.size else (math.nan, math.nan)


def family_summary(label: str, rows: pd.DataFrame, ratios, bounds=()) -> list[str]:
    """The summary lines of one family (or of all): interval and 3 std coverage over the
    identified parameters' (rig, parameter) pairs, the MHE / smoother theta RMSE ratio, and with
    ``bounds`` (the runs' :attr:`~mhe.synthetic.SyntheticRun.causal_bound` dicts) the MHE / full-information
    and full-information / smoother ratios at the drawn frames."""
    ident = rows[rows["name"].isin(IDENTIFIED)]
    inside, n_in = _share(ident["inside"] if "inside" in ident else [])
    z = np.abs(ident["z"].to_numpy(dtype=float))
    in3, n3 = _share(list(z[np.isfinite(z)] <= 3))
    n = sum(math.isfinite(x) for x in ratios)
    med, big = _median_max(ratios)
    goal = " (goal <= 1.5)" if label == "heavy-friction" else ""
    lines = [f"{label}: inside interval_95 {inside:.3f} of {n_in} pairs (goal >= 0.93); within 3 std "
             f"{in3:.3f} of {n3} (goal >= 0.99); MHE / smoother theta RMSE after 1 s: median {med:.2f}, "
             f"max {big:.2f} over {n} rigs{goal}"]
    bounds = [b for b in bounds if b]
    if bounds:
        m_f = _median_max([b["mhe_deg"] / b["fie_deg"] for b in bounds])
        f_s = _median_max([b["fie_deg"] / b["smoother_deg"] for b in bounds])
        lines.append(f"{' ' * len(label)}  at {bounds[0]['frames']} frames per rig: MHE / full-information median "
                     f"{m_f[0]:.2f}, max {m_f[1]:.2f}; full-information / smoother (the future frames' share) "
                     f"median {f_s[0]:.2f}, max {f_s[1]:.2f} over {len(bounds)} rigs")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 or 3,5,8 (default 0-19)")
    ap.add_argument("--family", choices=[*FAMILIES, "all"], default="default",
                    help="the rigs' ranges (default: default; all: the three by seed %% 3)")
    ap.add_argument("--durations", default="30,4,30,20",
                    help="locked, slider, coupled and held-out trial lengths, s (default 30,4,30,20)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--bound-frames", type=int, default=40,
                    help="frames per rig at which the full-information estimate (the best of an estimator of "
                         "past frames) is computed, one smoother run each; 0: none (default 40)")
    ap.add_argument("--out", type=Path, default=None, help="CSV of every (rig, parameter) row")
    args = ap.parse_args(argv)
    try:
        seeds = _seeds(args.seeds)
    except ValueError:
        ap.error(f"--seeds: e.g. 0-19 or 3,5,8, found {args.seeds!r}")
    try:
        durations = tuple(float(x) for x in args.durations.split(","))
    except ValueError:
        ap.error(f"--durations: four lengths, s, e.g. 30,4,30,20, found {args.durations!r}")
    if len(durations) != 4 or min(durations) <= 0 or not seeds or args.workers < 1 or args.bound_frames < 0:
        ap.error("--durations: four positive lengths, s; --seeds: at least one; --workers: at least 1; "
                 "--bound-frames: 0 or more")
    for line in machine_info():
        print(line)
    t0 = time.perf_counter()
    jobs = [(s, durations, family_of(args.family, s), args.bound_frames) for s in seeds]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            runs = list(pool.map(_one, jobs))
    else:
        runs = [_one(j) for j in jobs]
    print(f"\n{len(runs)} rigs in {time.perf_counter() - t0:.0f} s ({args.workers} workers)\n")
    head = (f"{'seed':>4} {'family':14s} {'ratio':>5} {'mu':>5} {'zq':>6} {'Hz':>4} {'noise':>5} {'yaw':>4} {'enc':>3} "
            f"{'id s':>5} {'max|z|':>6} {'missed tolerances':30s} {'theta deg':>9} {'>1 s':>8} {'oracle':>8} "
            f"{'in 2sd':>6} {'rms z':>5} {'smoother':>8} {'mhe/sm':>6} {'mhe/fie':>7} {'fie/sm':>6}")
    print(head)
    print("-" * len(head))
    frames, thetas, ratios, bounds = [], [], {}, {}
    for r, (_, _, fam, _) in zip(runs, jobs, strict=True):
        d = r.rig
        prefix = (f"{r.seed:4d} {fam:14s} {d['ratio']:5.2f} {d['mu_true']:5.3f} {d['zeta_q_true']:6.4f} "
                  f"{d['rate_hz']:4.0f} {d['noise_mm']:5.2f} {d['yaw_deg']:4.0f} {d['encoder_sign']:+3d}")
        if not r.ok:
            print(f"{prefix} FAILED {r.error}")
            continue
        df = r.to_frame()
        df.insert(1, "family", fam)
        frames.append(df)
        ratio = r.theta_tracked_rmse_deg / r.theta_smoother_rmse_deg if r.theta_smoother_rmse_deg > 0 else math.nan
        ratios.setdefault(fam, []).append(ratio)
        b = r.causal_bound
        bounds.setdefault(fam, []).append(b)
        m_f, f_s = (b["mhe_deg"] / b["fie_deg"], b["fie_deg"] / b["smoother_deg"]) if b else (math.nan, math.nan)
        cov = df[df["name"].isin(COVERED)]
        zmax = np.nanmax(np.abs(cov["z"].to_numpy(dtype=float)))
        missed = ",".join(df.loc[df["within"] == False, "name"])  # noqa: E712 (None = no tolerance)
        thetas.append((r.theta_rmse_deg, r.theta_within_2std, r.theta_tracked_rmse_deg, r.theta_rms_z,
                       r.theta_oracle_rmse_deg))
        print(f"{prefix} {r.wall_s.get('identify', math.nan):5.1f} {zmax:6.2f} {missed or '-':30s} "
              f"{r.theta_rmse_deg:9.5f} {r.theta_tracked_rmse_deg:8.5f} {r.theta_oracle_rmse_deg:8.5f} "
              f"{r.theta_within_2std:6.3f} {r.theta_rms_z:5.2f} {r.theta_smoother_rmse_deg:8.5f} {ratio:6.2f} "
              f"{m_f:7.2f} {f_s:6.2f}")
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
    print("\nper family, over the identified parameters (" + ", ".join(IDENTIFIED) + ")")
    for fam in [f for f in FAMILIES if f in ratios]:
        for line in family_summary(fam, all_rows[all_rows["family"] == fam], ratios[fam], bounds[fam]):
            print("  " + line)
    for line in family_summary("all", all_rows, [x for v in ratios.values() for x in v],
                               [b for v in bounds.values() for b in v]):
        print("  " + line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out, all_rows.to_csv(index=False))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
