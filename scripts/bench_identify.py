"""Benchmark the joint multiple-shooting fit: Gauss-Newton against the exact Hessian.

What it measures, on one rig (default: the sample rig ``data/sample/rig.toml``,
a locked decay of 60 s, a horizontal-slider decay of 5 s and a coupled decay
of 60 s at 100 Hz), for each Hessian choice of :class:`ShootingOptions`:

* ``gauss-newton``: the generalised Gauss-Newton Hessian with the RK4 samples
  run as compiled C kernels (the default);
* ``exact``: IPOPT with the exact Hessian of the Lagrangian (always
  uncompiled: the compiled kernels carry no second derivatives);

per run:

* ``build_s``: NLP construction, :func:`identification.build_problem` given the
  geometric and classical calibrations (those are computed once beforehand,
  timed separately as "start-up", and are the same for both choices);
* ``solve_s``: wall time of :meth:`ShootingProblem.solve` (the whole eps
  continuation, without the covariance: ``uncertainty=False``);
* IPOPT iterations (summed over the eps stages; per stage in brackets) and
  seconds per iteration.

Each figure is the median over ``--repeat`` runs (``--repeat-exact`` for the
exact Hessian, which is much slower); the table says how many runs each median
is over. ``ratio`` is the exact Hessian's median solve time over Gauss-Newton's,
both measured in this process. Finally one full ``identify(rig)`` call with the
default options is timed (geometric + classical calibration, build, solve and
covariance).

``--gn-uncompiled`` adds Gauss-Newton with ``compile=False`` (one run), which
separates the Hessian's effect from the compiled kernels'.

A run that fails (IPOPT not converged, ``--max-iter`` or ``--max-time-exact``
hit, an exception) is reported with its status, not raised.

Run from the repository root, in the dev environment::

    python scripts/bench_identify.py                      # 3 Gauss-Newton runs, 1 exact
    python scripts/bench_identify.py --repeat 5 --repeat-exact 2
    python scripts/bench_identify.py --skip-exact
    python scripts/bench_identify.py --max-iter 50 --max-time-exact 300   # cap the exact Hessian
    python scripts/bench_identify.py --skip-exact --gn-uncompiled          # GN with and without C kernels

Output is plain text on stdout; nothing is plotted.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from identification import ShootingOptions, build_problem, identify
from identification.classical import classical_calibration
from identification.geometric import calibrate_geometry
from pendulum_rig import read_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine_info  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _one_run(rig, options: ShootingOptions, geo, classical) -> dict:
    """Build and solve once; never raises (failures come back as a status)."""
    out = {"build_s": float("nan"), "solve_s": float("nan"), "iterations": None, "stages": "",
           "status": "", "success": False}
    try:
        t0 = time.perf_counter()
        problem = build_problem(rig, options=options, initial=classical, geometric=geo)
        out["build_s"] = time.perf_counter() - t0
        out["size"] = (problem.nV, problem.ng, problem.n_residuals)
        t0 = time.perf_counter()
        sol = problem.solve(raise_on_failure=False, uncertainty=False)
        out["solve_s"] = time.perf_counter() - t0
        out["iterations"] = sol.iterations
        out["stages"] = "+".join(str(s["iterations"]) for s in sol.stages)
        out["status"] = sol.status
        out["success"] = sol.success
        out["last_eps"] = sol.stages[-1]["eps"] if sol.stages else None
        out["cost"] = sol.cost
        out["mu"] = sol.parameters.mu
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not crash
        out["status"] = f"{type(exc).__name__}: {exc}"
        traceback.print_exc(file=sys.stdout)
    return out


def _median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", type=Path, default=ROOT / "data" / "sample" / "rig.toml", help="rig manifest")
    ap.add_argument("--repeat", type=int, default=3, help="Gauss-Newton runs (median), default 3")
    ap.add_argument("--repeat-exact", type=int, default=1, help="exact-Hessian runs (median), default 1")
    ap.add_argument("--skip-exact", action="store_true", help="only Gauss-Newton")
    ap.add_argument("--max-iter", type=int, default=None,
                    help="IPOPT iterations per eps stage for the exact Hessian (default: the library's, "
                         f"{ShootingOptions().max_iter})")
    ap.add_argument("--max-time-exact", type=float, default=600.0,
                    help="IPOPT wall-time limit per eps stage for the exact Hessian, s (default 600)")
    ap.add_argument("--gn-uncompiled", action="store_true",
                    help="also time Gauss-Newton with compile=False (1 run): separates the Hessian's effect "
                         "from the compiled kernels' (the exact Hessian always runs uncompiled)")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.repeat_exact < 1:
        ap.error("--repeat and --repeat-exact must be positive")

    print("bench_identify: joint multiple-shooting fit, Gauss-Newton vs exact Hessian")
    for line in machine_info():
        print("  " + line)
    rig = read_rig(args.rig)
    print(f"rig: {args.rig}")
    for e in rig.trials:
        t = e.trial
        print(f"  {t.name:16s} {e.kind:8s} {t.time_s[-1] - t.time_s[0]:6.1f} s  {t.time_s.size:5d} frames  "
              f"{t.rate_hz:g} Hz")

    t0 = time.perf_counter()
    geo = calibrate_geometry(rig)
    classical = classical_calibration(rig, geometric=geo)
    startup = time.perf_counter() - t0
    print(f"start-up (geometric + classical calibration, once, shared): {startup:.2f} s")

    choices = [("gauss-newton", ShootingOptions(), args.repeat)]
    if args.gn_uncompiled:
        choices.append(("gn-uncompiled", ShootingOptions(compile=False), 1))
    if not args.skip_exact:
        exact_opts = ShootingOptions(hessian="exact",
                                     max_iter=args.max_iter or ShootingOptions().max_iter,
                                     ipopt={"ipopt.max_wall_time": float(args.max_time_exact)})
        choices.append(("exact", exact_opts, args.repeat_exact))

    rows = []
    for name, opts, n in choices:
        print(f"\n{name}: {n} run(s), eps schedule {opts.eps_schedule}, substeps {opts.substeps}, "
              f"max_iter {opts.max_iter}/stage, compiled kernels "
              f"{'yes' if opts.compile and opts.hessian == 'gauss-newton' else 'no'}"
              + (f", IPOPT max_wall_time {opts.ipopt['ipopt.max_wall_time']:g} s/stage" if opts.ipopt else ""))
        runs = []
        for k in range(n):
            r = _one_run(rig, opts, geo, classical)
            runs.append(r)
            size = r.get("size")
            print(f"  run {k + 1}: build {r['build_s']:.2f} s, solve {r['solve_s']:.2f} s, "
                  f"iterations {r['iterations']} [{r['stages']}], status {r['status']}"
                  + (f", NLP {size[0]} vars / {size[1]} constraints / {size[2]} residuals" if size and k == 0 else ""))
            sys.stdout.flush()
        rows.append((name, runs))

    gn_solve = _median([r["solve_s"] for r in rows[0][1]])
    print("\nmedians (solve = the eps continuation without the covariance; ratio = solve_s / Gauss-Newton's)")
    header = (f"{'hessian':<13} {'runs':>4} {'build_s':>8} {'solve_s':>9} {'iterations':>14} "
              f"{'s/iteration':>11} {'ratio':>7}  status")
    print(header)
    print("-" * len(header))
    for name, runs in rows:
        build = _median([r["build_s"] for r in runs])
        solve = _median([r["solve_s"] for r in runs])
        iters = _median([r["iterations"] for r in runs])
        stages = runs[len(runs) // 2]["stages"] if len({r["stages"] for r in runs}) == 1 else "varies"
        per = solve / iters if iters and np.isfinite(iters) else float("nan")
        ratio = solve / gn_solve if np.isfinite(gn_solve) and gn_solve > 0 else float("nan")
        statuses = sorted({r["status"] for r in runs})
        it_text = f"{iters:g} [{stages}]" if np.isfinite(iters) else "n/a"
        print(f"{name:<13} {len(runs):>4} {build:>8.2f} {solve:>9.2f} {it_text:>14} {per:>11.3f} {ratio:>7.2f}  "
              + "; ".join(statuses))

    print("\nfull identify(rig) with the default options (1 run: geometric + classical + build + solve + covariance)")
    t0 = time.perf_counter()
    try:
        cal = identify(rig)
        wall = time.perf_counter() - t0
        print(f"  identify: {wall:.2f} s wall, {cal.fit.iterations} iterations, status {cal.fit.status} "
              f"(Calibration.fit.wall_s {cal.fit.wall_s:.2f} s)")
    except Exception as exc:  # noqa: BLE001
        print(f"  identify failed after {time.perf_counter() - t0:.2f} s: {type(exc).__name__}: {exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
