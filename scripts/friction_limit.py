"""How much does the friction smoothing itself limit the joint fit?

The joint multiple-shooting fit models Coulomb friction with a smooth
``sgn(v) ~ tanh(v / eps)`` (and ``|x| ~ sqrt(x^2 + eps^2)``) and integrates it
with RK4. Real friction sticks. This script isolates that model error from
everything else:

1. it writes a noise-free, gap-free synthetic rig (paper preset) with the
   non-smooth simulator (true stick-slip, ``simulator="nonsmooth"``),
   as CSV (1e-4 mm resolution) with an exact encoder (``encoder_counts=0``);
   the trials are shorter than the preset's (see ``--locked-s`` etc.) to keep
   the run to a few minutes;
2. it fits that rig with :func:`identification.identify` for eps schedules
   ending at 1e-2, 1e-3 and 1e-4 (``(1e-2,)``, ``(1e-2, 1e-3)``,
   ``(1e-2, 1e-3, 1e-4)``, each stage warm-started from the last) and RK4
   sub-steps 4 and 8;
3. it prints the relative error ``(fit - truth) / truth`` of each
   nondimensional parameter per setting, for the smoothed model's own fit and
   (column ``+c``) for the reported values corrected for its bias by the
   refit of the non-smooth simulator's motion (and of the classical backbone
   calibration the fit starts from), with the iterations, wall time, final
   status and the largest marker residual RMS.

With no noise and no model error the fit recovers every parameter to ~1e-4
or better (``tests/test_identification.py``, smooth data at the fit's own
eps); anything much larger here is the smoothing (falls with eps) or the RK4
discretisation (falls with the sub-steps). A setting that does not converge is
reported with its IPOPT status.

Noise-free data make the geometric calibration's marker-noise estimate ~0; the
fit floors its residual normalisation at 0.02 mm (``ShootingProblem.sigma0``),
and the script prints both.

Run from the repository root, in the dev environment::

    python scripts/friction_limit.py                 # ~2-3 min on 2 cores
    python scripts/friction_limit.py --locked-s 60 --coupled-s 60 --eps 1e-2 1e-3
    python scripts/friction_limit.py --out /tmp/frictionrig   # keep the synthetic rig

Output is plain text on stdout; nothing is plotted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca

from identification import ShootingOptions, identify
from pendulum_rig.errors import SolverError
from identification.geometric import calibrate_geometry
from pendulum_rig import PARAMETER_NAMES, SynthOptions, TrialSpec, paper_preset, read_rig, simulate_rig


def _schedule(final: float) -> tuple[float, ...]:
    """The continuation from 1e-2 down to ``final`` by decades."""
    out, e = [], 1e-2
    while e > final * (1 + 1e-9):
        out.append(e)
        e /= 10.0
    out.append(final)
    return tuple(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the synthetic rig (default: a temp folder)")
    ap.add_argument("--locked-s", type=float, default=30.0, help="locked decay length, s (preset: 60)")
    ap.add_argument("--slider-s", type=float, default=5.0, help="horizontal-slider decay length, s (preset: 5)")
    ap.add_argument("--coupled-s", type=float, default=30.0, help="coupled decay length, s (preset: 60)")
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4], help="final eps of each schedule")
    ap.add_argument("--substeps", type=int, nargs="+", default=[4, 8], help="RK4 sub-steps per sample")
    ap.add_argument("--max-iter", type=int, default=ShootingOptions().max_iter, help="iterations of the first stage")
    args = ap.parse_args(argv)

    phys = paper_preset()
    truth = phys.to_nondimensional()
    trials = (TrialSpec("locked_decay", "locked", args.locked_s, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", args.slider_s, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", args.coupled_s, theta0_rad=0.5, r0_offset_mm=6.0))
    synth = SynthOptions(noise_mm=0.0, gaps_per_marker=0, formats=("csv",), encoder_counts=0,
                         simulator="nonsmooth", trials=trials)
    print("friction_limit: smoothing-limited accuracy of the joint fit on noise-free stick-slip data")
    print(f"casadi {ca.__version__}")
    print("synthetic rig: paper preset, non-smooth simulator (true stick-slip), normal force "
          f"'{synth.model.normal_force}', noise 0 mm, no gaps, {synth.rate_hz:g} Hz, CSV, exact encoder")
    for t in trials:
        extra = (f"theta0 {t.theta0_rad} rad" if t.kind != "slider" else "") + \
                (f", r0 offset {t.r0_offset_mm} mm" if t.kind == "coupled" else "") + \
                (f"x0 {t.r0_offset_mm} mm" if t.kind == "slider" else "")
        print(f"  {t.name:14s} {t.kind:8s} {t.duration_s:5.1f} s  {extra}")

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="friction_limit_")
        out = Path(tmp.name)
    else:
        out = args.out
    t0 = time.perf_counter()
    made = simulate_rig(phys, out, options=synth, preset="paper", command="scripts/friction_limit.py")
    print(f"simulated in {time.perf_counter() - t0:.1f} s into {out}")
    stored = json.loads(made.truth.read_text())["nondimensional"]
    mismatch = {k: v for k, v in stored.items() if not math.isclose(v, getattr(truth, k), rel_tol=1e-12)}
    if mismatch:
        print(f"WARNING: truth.json differs from the preset: {mismatch}")

    rig = read_rig(made.manifest)
    geo = calibrate_geometry(rig)
    print(f"geometric calibration on noise-free data: marker noise estimate {geo.marker_sigma_mm:.3g} mm "
          f"(the fit normalises by max(estimate, 0.02 mm))")

    columns = []  # (label, {name: rel err}, info)
    t0 = time.perf_counter()
    classical = identify(rig, method="classical")
    columns.append(("classical", {n: getattr(classical.parameters, n) for n in PARAMETER_NAMES},
                    {"status": "backbone start", "iterations": "-", "wall": time.perf_counter() - t0, "res": None,
                     "sigma": None}))
    for sub in args.substeps:
        for final in args.eps:
            sched = _schedule(final)
            label = f"eps{final:.0e} s{sub}".replace("e-0", "e-")
            opts = ShootingOptions(substeps=sub, eps_schedule=sched, max_iter=args.max_iter)
            t0 = time.perf_counter()
            print(f"fitting {label}: eps schedule {sched}, substeps {sub} ...", flush=True)
            try:
                cal = identify(rig, options=opts)
            except SolverError as err:
                columns.append((label, None, {"status": f"FAILED {err.status} ({err})", "iterations": err.iterations,
                                              "wall": time.perf_counter() - t0, "res": None, "sigma": None}))
                print(f"  failed: {err}")
                continue
            wall = time.perf_counter() - t0
            st = cal.fit.details["stages"]
            res = cal.fit.details["residual_rms_mm"]
            info = {"status": str(cal.fit.status), "iterations": "+".join(str(s["iterations"]) for s in st),
                    "wall": wall, "res": max(res.values()), "sigma": cal.marker_sigma_mm,
                    "bounds": {k: v for k, v in cal.status_of.items() if v.startswith("at ")}}
            bias = cal.fit.details.get("bias") or {}
            # the smoothed model's own fit (corrected + bias), then the reported, corrected values
            columns.append((label, {n: getattr(cal.parameters, n) + bias.get(n, 0.0) for n in PARAMETER_NAMES},
                            info))
            if bias:
                columns.append((label + "+c", {n: getattr(cal.parameters, n) for n in PARAMETER_NAMES},
                                {**info,
                                 "status": info["status"] + f", bias correction: {cal.fit.details['bias_status']}"}))
            print(f"  {cal.fit.status}, {cal.fit.iterations} iterations, {wall:.1f} s", flush=True)

    w = 12
    print("\nrelative error (fit - truth) / truth of each nondimensional parameter")
    print(f"{'parameter':<9} {'truth':>11}  " + " ".join(f"{c[0]:>{w}}" for c in columns))
    print("-" * (22 + (w + 1) * len(columns)))
    for n in PARAMETER_NAMES:
        true = getattr(truth, n)
        cells = []
        for _, values, _ in columns:
            if values is None:
                cells.append(f"{'failed':>{w}}")
            else:
                cells.append(f"{(values[n] - true) / true:>+{w}.2e}")
        print(f"{n:<9} {true:>11.5g}  " + " ".join(cells))
    print("-" * (22 + (w + 1) * len(columns)))
    print(f"{'iter':<22} " + " ".join(f"{str(c[2]['iterations']):>{w}}" for c in columns))
    print(f"{'wall_s':<22} " + " ".join(f"{c[2]['wall']:>{w}.1f}" for c in columns))
    print(f"{'max res rms mm':<22} " + " ".join(
        f"{c[2]['res']:>{w}.2e}" if c[2]['res'] is not None else f"{'-':>{w}}" for c in columns))
    print(f"{'sigma est mm':<22} " + " ".join(
        f"{c[2]['sigma']:>{w}.2e}" if c[2]['sigma'] is not None else f"{'-':>{w}}" for c in columns))
    print("\nstatus per setting:")
    for label, _, info in columns:
        bounds = info.get("bounds")
        print(f"  {label:<14} {info['status']}" + (f"; on a bound: {bounds}" if bounds else ""))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
