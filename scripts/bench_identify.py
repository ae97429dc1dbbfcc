"""Benchmark the joint multiple-shooting fit: the condensed Gauss-Newton solver against IPOPT.

What it measures, on the sample rig (``data/sample/rig.toml``: 60 s locked,
5 s slider-on-rod, 60 s coupled decay at 100 Hz) and on a 200 Hz rig with
three 90 s trials (``--rig-200 PATH``, or generated in a temporary folder with
:func:`pendulum_rig.simulate_rig`, ``SynthOptions(rate_hz=200)``), for each
solver, in this one process:

* ``new``: the default, Bock's condensed Gauss-Newton iteration
  (:mod:`identification._condensed`) over compiled kernels;
* ``old``: the fit as it was before it (``--baseline REV``, default
  ``3b6803a``: IPOPT on the whole MX NLP with the ``J^T J`` Hessian, built
  eagerly with the MX Jacobians of its covariance): that revision's whole tree
  (``git archive``) in a temporary folder, the same timed steps run in a child
  process on its own packages (loading only its ``shooting.py`` into today's
  package broke with the renames since); without git or the revision, the
  in-tree ``ShootingOptions(solver="ipopt")`` stands in and the output says so;
* ``ipopt`` (``--with-ipopt``): the in-tree IPOPT path (``solver="ipopt"``:
  the same NLP, built lazily, the covariance from the condensed system);
* ``exact`` (``--with-exact``, sample rig only, one run): IPOPT with the exact
  Hessian of the Lagrangian (uncompiled: second derivatives through every
  RK4 step; minutes to build).

Per run, the steps of :func:`identification.identify` timed one by one:
start-up (geometric and classical calibration), ``build``
(:func:`identification.identify.build_problem`; for IPOPT its NLP too), ``solve``
(the eps continuation: per stage the iterations and seconds per iteration),
``bias`` (the bias correction: the non-smooth simulation and the refit),
``covariance`` (the solution's residuals and covariance) and ``total`` (the
whole ``identify``, start-up included). Each figure is the median over
``--repeat`` runs (``--repeat-old`` for the old solver, which is slow on the
200 Hz rig); ``ratio`` is old over new. The load average is printed with
every run: the machine may be shared.

``--scaling`` adds the 200 Hz rig with 45 s trials (new solver only): the
time per iteration against the number of samples.

``--hard`` (scripts/_bench_hard.py; the modes above are not run): a lab's
first run on hard randomised rigs, seeded, generated in a temporary folder:
three 200 Hz rigs with 90 s locked and coupled calibration trials and a 10 s
slider decay (the frequency ratio drawn over
:class:`pendulum_rig.random_rig.RigRanges`' 1.8-15, and one at the 2:1
internal resonance; why not a 90 s slider trial: scripts/_bench_hard.py),
three with heavy Coulomb friction (mu 0.08-0.15) at 60 Hz with 0.5 mm noise
and no encoder, two with a slow slider (frequency ratio 1.5-2.0, mu up to
0.15, 60 Hz), and the sample rig (``--hard-rigs`` picks some). Each is identified
in a child process exactly as the CLI does (``python -m mhe.cli identify RIG
--out cal.json``, the wall time measured around it) with an empty compile
cache (``PENDULUM_MHE_CACHE`` a fresh folder per rig); ``--warm`` adds a
second run on the cache it left. Printed per rig: every phase of the written
calibration's ``fit.details.phases_s`` (geometry, classical, build, the eps
continuation's fits, the bias correction, covariance, process noise),
"process start-up + rest" (the wall time less their sum), the total wall
time and the load average, beside the goals (every randomised rig under 60 s
on 2 cores, the sample under 10 s). About 10 minutes (twice that with
``--warm``); with ``--quick`` one rig of each family with 8-10 s trials (~30 s unloaded).

Run from the repository root, in the dev environment::

    python scripts/bench_identify.py                           # sample + generated 200 Hz rig
    python scripts/bench_identify.py --quick                   # new and old on a 10/2/6 s 100 Hz rig (~25 s)
    python scripts/bench_identify.py --rig-200 /path/rig.toml --repeat 5 --repeat-old 2
    python scripts/bench_identify.py --skip-old --scaling      # new solver only, with the 45 s rig
    python scripts/bench_identify.py --hard [--warm]          # hard randomised rigs, cold compile cache
    python scripts/bench_identify.py --hard --quick           # one rig of each family, short trials

Output is plain text on stdout; nothing is plotted.
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from identification import ShootingOptions
from identification.identify import build_problem
from identification.classical import classical_calibration
from identification.geometric import calibrate_geometry
from pendulum_rig import PARAMETER_NAMES, SynthOptions, TrialSpec, paper_preset, read_rig, simulate_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import add_quick, machine_info, require_positive, resolve_defaults  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
# the module (the package's ``identify`` attribute is the function of that name)
ident = importlib.import_module("identification.identify")
BASELINE_REV = "3b6803a"  # the commit before the condensed Gauss-Newton solver
SHORT_S = (10.0, 2.0, 6.0)   # --quick's rig in place of the sample: locked, slider, coupled trial lengths, s
#: the options that --quick changes: (default, with --quick)
QUICK = {"repeat": (3, 1), "skip_200": (False, True)}


_CHILD_FLAG = "--baseline-child"


def _baseline_tree(rev: str, folder: Path) -> tuple[Path | None, str]:
    """That revision's whole tree (``git archive``) in ``folder``, and ``""``; or None and why not."""
    try:
        proc = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev], capture_output=True,
                              timeout=120)
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"no git ({type(exc).__name__}: {exc})"
    if proc.returncode != 0:
        return None, f"git archive {rev}: " + (proc.stderr.decode(errors="replace").strip().splitlines()
                                               or ["failed"])[-1]
    tree = folder / f"tree_{rev}"
    with tarfile.open(fileobj=io.BytesIO(proc.stdout)) as tar:
        tar.extractall(tree, filter="data")
    return tree, ""


def _baseline_runs(tree: Path, rig_path: Path, n: int) -> list[dict]:
    """``n`` runs of :func:`one_run` with the baseline revision's own packages, in a child process
    (this script with ``--baseline-child``, the revision's tree first on the path)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, __file__, _CHILD_FLAG, str(rig_path), str(n)], capture_output=True,
                          text=True, env=env, cwd=tree, check=False)
    runs = [json.loads(line[len(_CHILD_FLAG):]) for line in proc.stdout.splitlines() if line.startswith(_CHILD_FLAG)]
    if proc.returncode != 0 or len(runs) != n:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        runs.append({"status": f"baseline failed (exit {proc.returncode}): {last}", "stages": [], "load": _load()})
    return runs


def _baseline_child(rig_path: str, n: int) -> None:
    """The child of :func:`_baseline_runs`: each run as one JSON line after ``--baseline-child``."""
    rig = read_rig(rig_path)
    for _ in range(n):
        print(_CHILD_FLAG + json.dumps(one_run(rig, ShootingOptions())), flush=True)


def _timed(obj, name: str, store: dict, key: str) -> None:
    """Wrap the bound method ``obj.name`` so its wall time accumulates in ``store[key]``."""
    fun = getattr(obj, name, None)
    if fun is None:               # not in this revision: its time stays in the solve
        return

    def wrapper(*a, **kw):
        t = time.perf_counter()
        try:
            return fun(*a, **kw)
        finally:
            store[key] = store.get(key, 0.0) + time.perf_counter() - t

    setattr(obj, name, wrapper)


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def one_run(rig, options: ShootingOptions) -> dict:
    """The steps of ``identify(rig, options=options)``, each timed (JSON-able: the baseline's child
    prints it); never raises. Also runs on the baseline revision's packages (``--baseline-child``)."""
    out = {"status": "", "stages": [], "load": _load()}
    try:
        t0 = time.perf_counter()
        geo = calibrate_geometry(rig)
        classical = classical_calibration(rig, geometric=geo)
        out["startup"] = time.perf_counter() - t0
        t = time.perf_counter()
        problem = build_problem(rig, options=options, initial=classical, geometric=geo)
        if not getattr(options, "uses_gauss_newton", False) and hasattr(problem, "_ipopt_solver"):
            problem._ipopt_solver()      # IPOPT's NLP is part of its build (the baseline builds it eagerly)
        out["build"] = time.perf_counter() - t
        out["size"] = (problem.nV, problem.ng, problem.n_residuals)
        parts = {}
        _timed(problem, "_bias", parts, "bias")
        _timed(problem, "_reference_motion", parts, "reference")
        _timed(problem, "_solution", parts, "covariance")
        t = time.perf_counter()
        sol = problem.solve()
        solve_all = time.perf_counter() - t
        cal = ident._calibration_from_solution(rig, sol, problem, geo, time.perf_counter() - t0)
        out["total"] = time.perf_counter() - t0
        out["bias"] = parts.get("bias", 0.0)
        out["reference"] = parts.get("reference", 0.0)
        out["covariance"] = parts.get("covariance", 0.0)
        out["solve"] = solve_all - out["bias"] - out["covariance"]
        out["stages"] = [(st["eps"], st["iterations"], st.get("wall_s", float("nan")), st.get("solver", "ipopt"))
                         for st in sol.stages if st.get("stage") != "bias"]
        out["bias_iterations"] = sum(st["iterations"] for st in sol.stages if st.get("stage") == "bias")
        out["iterations"] = sum(s[1] for s in out["stages"])
        out["status"] = str(sol.status)
        out["parameters"] = {n: float(getattr(cal.parameters, n)) for n in PARAMETER_NAMES}
        out["std"] = {k: float(v) for k, v in cal.std.items()}
        out["bias_values"] = {k: float(v) for k, v in (cal.fit.details.get("bias") or {}).items()}
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not crash
        out["status"] = f"{type(exc).__name__}: {exc}"
        traceback.print_exc(file=sys.stdout)
    return out


def _median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def _rig(folder: Path, seconds, rate_hz: float = 200.0) -> Path:
    """A paper-preset rig: locked, slider-on-rod and coupled decays of ``seconds`` (one length, or one each)."""
    locked, slider, coupled = (seconds,) * 3 if np.ndim(seconds) == 0 else seconds
    trials = (TrialSpec("locked_decay", "locked", locked, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", slider, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", coupled, theta0_rad=0.5, r0_offset_mm=6.0))
    simulate_rig(paper_preset(), folder, options=SynthOptions(trials=trials, rate_hz=rate_hz, formats=("c3d",),
                                                              seed=3))
    return folder / "rig.toml"


def describe(path: Path):
    rig = read_rig(path)
    n = 0
    print(f"rig: {path}")
    for e in rig.trials:
        t = e.trial
        n += t.time_s.size
        print(f"  {t.name:16s} {e.kind:8s} {t.time_s[-1] - t.time_s[0]:6.1f} s  {t.time_s.size:6d} frames  "
              f"{t.rate_hz:g} Hz")
    return rig, n


def bench_rig(label: str, path: Path, choices, results: dict) -> None:
    rig, n_samples = describe(path)
    for name, opts, n in choices:
        runs = _baseline_runs(opts, path, n) if isinstance(opts, Path) else [one_run(rig, opts) for _ in range(n)]
        for k, r in enumerate(runs):
            st = " + ".join(f"{it}" for _, it, _, _ in r["stages"])
            size = r.get("size")
            print(f"  {name:6s} run {k + 1}/{n} (load {r['load']}): startup {r.get('startup', np.nan):.2f} s, "
                  f"build {r.get('build', np.nan):.2f} s, solve {r.get('solve', np.nan):.2f} s [{st}], "
                  f"bias {r.get('bias', np.nan):.2f} s (reference {r.get('reference', np.nan):.2f} s, "
                  f"{r.get('bias_iterations', 0)} it), covariance {r.get('covariance', np.nan):.2f} s, "
                  f"total {r.get('total', np.nan):.2f} s; {r['status']}"
                  + (f"; {size[0]} variables, {size[2]} residuals" if size and k == 0 else ""))
            sys.stdout.flush()
        results[(label, name)] = (runs, n_samples)


def table(results: dict, labels, names) -> None:
    cols = ("rig", "solver", "runs", "build s", "solve s", "iterations", "s/iter", "bias s", "cov s",
            "total s", "total ratio")
    print("\n" + " | ".join(cols))
    print(" | ".join("---" for _ in cols))
    for label in labels:
        base = None
        rows = []
        for name in names:
            if (label, name) not in results:
                continue
            runs, _ = results[(label, name)]
            ok = [r for r in runs if "total" in r]
            med = {k: _median([r.get(k) for r in ok]) for k in ("build", "solve", "bias", "covariance", "total",
                                                             "iterations")}
            stages = ok[len(ok) // 2]["stages"] if ok else []
            it_text = f"{med['iterations']:g} ({' + '.join(str(s[1]) for s in stages)})" if ok else "n/a"
            per = [s[2] / s[1] for r in ok for s in r["stages"] if s[1]]
            rows.append((name, len(runs), med, it_text, _median(per)))
            if name == "new":
                base = med["total"]
        for name, n, med, it_text, per in rows:
            ratio = med["total"] / base if base else float("nan")
            print(f"{label} | {name} | {n} | {med['build']:.2f} | {med['solve']:.2f} | {it_text} | {per:.3f} | "
                  f"{med['bias']:.2f} | {med['covariance']:.2f} | {med['total']:.1f} | {ratio:.2f}")


def compare_parameters(results: dict, label: str) -> None:
    """Old vs new: the reported (bias-corrected) parameters and the smoothed model's own fit, in old std."""
    if (label, "new") not in results or (label, "old") not in results:
        return
    new = next((r for r in results[(label, "new")][0] if "parameters" in r), None)
    old = next((r for r in results[(label, "old")][0] if "parameters" in r), None)
    if new is None or old is None:
        return
    print(f"\n{label}: identified parameters, old vs new (differences in units of the old fit's std; "
          "'model fit' = before the bias correction, which goes through the non-smooth simulator)")
    print("parameter | old | new | new - old | (new - old) / std | model fit: (new - old) / std")
    print("--- | --- | --- | --- | --- | ---")
    for name in PARAMETER_NAMES:
        a, b = old["parameters"][name], new["parameters"][name]
        s = old["std"].get(name)
        ma, mb = a + old["bias_values"].get(name, 0.0), b + new["bias_values"].get(name, 0.0)
        z = f"{(b - a) / s:+.2e}" if s else "n/a (no std)"
        zm = f"{(mb - ma) / s:+.2e}" if s else "n/a"
        print(f"{name} | {a:.8g} | {b:.8g} | {b - a:+.3e} | {z} | {zm}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", type=Path, default=None,
                    help="the first rig (default the sample rig; --quick: a generated 100 Hz rig of "
                    f"{'/'.join(f'{x:g}' for x in SHORT_S)} s trials)")
    ap.add_argument("--rig-200", type=Path, default=None,
                    help="a 200 Hz rig with 3 x 90 s trials (default: generated in a temporary folder)")
    ap.add_argument("--trial-s-200", type=float, default=90.0,
                    help="the generated 200 Hz rig's trial length, s (default 90)")
    ap.add_argument("--skip-200", action="store_true", default=None,
                    help="only the first rig (--quick: skipped, the same steps as the first rig)")
    ap.add_argument("--repeat", type=int, default=None, help="runs of the new solver (median), default 3; --quick 1")
    ap.add_argument("--repeat-old", type=int, default=1, help="runs of the old solver (median), default 1")
    ap.add_argument("--skip-old", action="store_true", help="only the new solver")
    ap.add_argument("--with-ipopt", action="store_true", help="also the in-tree IPOPT path (solver='ipopt')")
    ap.add_argument("--with-exact", action="store_true",
                    help="also IPOPT with the exact Hessian on the sample rig (1 run, several minutes)")
    ap.add_argument("--baseline", default=BASELINE_REV, help=f"git revision of the old fit (default {BASELINE_REV})")
    ap.add_argument("--scaling", action="store_true",
                    help="also a 200 Hz rig with trials half as long (45 s; new solver)")
    ap.add_argument("--hard", action="store_true",
                    help="only the hard randomised rigs and the sample, each identified by the CLI in a child "
                    "process with an empty compile cache (scripts/_bench_hard.py)")
    ap.add_argument("--warm", action="store_true", help="--hard: also a second run on the cache the first left")
    ap.add_argument("--hard-rigs", default="",
                    help="--hard: only these rigs, comma-separated labels (e.g. 200hz-s0,heavy-s1,sample)")
    add_quick(ap, "--repeat 1, a generated 100 Hz rig of short trials in place of the sample (unless --rig), "
              "--skip-200; with --hard: one rig of each family, 8-10 s trials, no sample")
    args = ap.parse_args(argv)
    resolve_defaults(args, **QUICK)
    require_positive(ap, args, "trial_s_200", "repeat", "repeat_old")
    if (args.warm or args.hard_rigs) and not args.hard:
        ap.error("--warm and --hard-rigs go with --hard")
    if args.hard:
        from _bench_hard import run_hard

        print("bench_identify --hard: identification of hard randomised rigs, as a lab's first run")
        for line in machine_info():
            print("  " + line)
        return run_hard(quick=args.quick, warm=args.warm,
                        only=tuple(x.strip() for x in args.hard_rigs.split(",") if x.strip()))

    print("bench_identify: joint multiple-shooting fit, condensed Gauss-Newton vs IPOPT")
    for line in machine_info():
        print("  " + line)
    choices = [("new", ShootingOptions(), args.repeat)]
    results = {}
    labels = []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_old:
            tree, why = _baseline_tree(args.baseline, Path(tmp))
            if tree is None:
                print(f"  (git revision {args.baseline} not available: {why}; 'old' is the in-tree solver='ipopt')")
                choices.append(("old", ShootingOptions(solver="ipopt"), args.repeat_old))
            else:
                print(f"  old: revision {args.baseline} (IPOPT, built eagerly), its own packages in a child process")
                choices.append(("old", tree, args.repeat_old))
        if args.with_ipopt:
            choices.append(("ipopt", ShootingOptions(solver="ipopt"), args.repeat_old))
        print()
        exact = [("exact", ShootingOptions(hessian="exact"), 1)] if args.with_exact else []
        first, label = args.rig, "sample"
        if first is None and args.quick:
            first, label = _rig(Path(tmp) / "short", SHORT_S, rate_hz=100.0), "short 100 Hz"
        elif first is None:
            first = ROOT / "data" / "sample" / "rig.toml"
        else:
            label = first.parent.name or "rig"
        bench_rig(label, first, choices + exact, results)
        labels.append(label)
        s200 = args.trial_s_200
        if not args.skip_200:
            path = args.rig_200
            label = f"200 Hz 3x{s200:g} s" if path is None else f"200 Hz {path.parent.name}"
            if path is None:
                t = time.perf_counter()
                path = _rig(Path(tmp) / "rig200", s200)
                print(f"\n(generated the 200 Hz 3 x {s200:g} s rig in {time.perf_counter() - t:.1f} s)")
            print()
            bench_rig(label, path, choices, results)
            labels.append(label)
        if args.scaling:
            path = _rig(Path(tmp) / "rig200_half", s200 / 2)
            label = f"200 Hz 3x{s200 / 2:g} s"
            print()
            bench_rig(label, path, choices[:1], results)
            labels.append(label)

    print("\nmedians (s; solve = the eps continuation, bias = non-smooth simulation + refit, "
          "cov = residuals + covariance, total = the whole identify(); ratio = total / new's)")
    table(results, labels, ["new", "old", "ipopt", "exact"])
    print("\ntime per iteration against the data (new solver)")
    for label in labels:
        if (label, "new") in results:
            runs, n = results[(label, "new")]
            per = _median([s[2] / s[1] for r in runs for s in r["stages"] if s[1]])
            print(f"  {label:14s} {n:7d} samples  {per:.3f} s/iteration  {1e6 * per / n:.2f} us/iteration/sample")
    for label in labels:
        compare_parameters(results, label)
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == _CHILD_FLAG:
        _baseline_child(sys.argv[2], int(sys.argv[3]))
    else:
        sys.exit(main())
