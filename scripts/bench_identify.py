"""Benchmark the joint multiple-shooting fit: the condensed Gauss-Newton solver against IPOPT.

What it measures, on the sample rig (``data/sample/rig.toml``: 60 s locked,
5 s slider-on-rod, 60 s coupled decay at 100 Hz) and on a 200 Hz rig with
three 90 s trials (``--rig-200 PATH``, or generated in a temporary folder with
:func:`pendulum_rig.simulate_rig`, ``SynthOptions(rate_hz=200)``), for each
solver, in this one process:

* ``new``: the default, Bock's condensed Gauss-Newton iteration
  (:mod:`identification._condensed`) over compiled kernels;
* ``old``: the fit as it was before it (``--baseline REV``, default
  ``3b6803a``: that revision's ``identification/shooting.py`` loaded from git;
  IPOPT on the whole MX NLP with the ``J^T J`` Hessian, built eagerly with
  the MX Jacobians of its covariance); without git, the in-tree
  ``ShootingOptions(solver="ipopt")`` stands in and the table says so;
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

Run from the repository root, in the dev environment::

    python scripts/bench_identify.py                           # sample + generated 200 Hz rig
    python scripts/bench_identify.py --rig-200 /path/rig.toml --repeat 5 --repeat-old 2
    python scripts/bench_identify.py --skip-old --scaling      # new solver only, with the 45 s rig

Output is plain text on stdout; nothing is plotted.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import statistics
import subprocess
import sys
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
from _bench import machine_info  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
# the module (the package's ``identify`` attribute is the function of that name)
ident = importlib.import_module("identification.identify")
BASELINE_REV = "3b6803a"  # the commit before the condensed Gauss-Newton solver


def _load_baseline(rev: str):
    """That revision's ShootingProblem class (its shooting.py from git as a module), or None."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:identification/shooting.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp(prefix="bench_identify_")) / f"shooting_{rev}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"shooting_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod        # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod.ShootingProblem


@contextlib.contextmanager
def _problem_class(cls):
    """build_problem makes a ``cls`` (the baseline's class) inside the block."""
    saved = ident.ShootingProblem
    ident.ShootingProblem = cls or saved
    try:
        yield
    finally:
        ident.ShootingProblem = saved


def _timed(obj, name: str, store: dict, key: str) -> None:
    """Wrap the bound method ``obj.name`` so its wall time accumulates in ``store[key]``."""
    fun = getattr(obj, name)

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


def one_run(rig, options: ShootingOptions, cls=None) -> dict:
    """The steps of ``identify(rig, options=options)``, each timed; never raises."""
    out = {"status": "", "stages": [], "load": _load()}
    try:
        t0 = time.perf_counter()
        geo = calibrate_geometry(rig)
        classical = classical_calibration(rig, geometric=geo)
        out["startup"] = time.perf_counter() - t0
        t = time.perf_counter()
        with _problem_class(cls):
            problem = build_problem(rig, options=options, initial=classical, geometric=geo)
        if cls is not None or not options.uses_gauss_newton:
            # IPOPT's NLP is part of its build (the baseline builds it eagerly anyway)
            if hasattr(problem, "_ipopt_solver"):
                problem._ipopt_solver()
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
        out["parameters"] = cal.parameters
        out["std"] = cal.std
        out["bias_values"] = dict(cal.fit.details.get("bias") or {})
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not crash
        out["status"] = f"{type(exc).__name__}: {exc}"
        traceback.print_exc(file=sys.stdout)
    return out


def _median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def _rig_200(folder: Path, seconds: float) -> Path:
    """A paper-preset rig at 200 Hz: locked, slider-on-rod and coupled decays of ``seconds`` each."""
    trials = (TrialSpec("locked_decay", "locked", seconds, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", seconds, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", seconds, theta0_rad=0.5, r0_offset_mm=6.0))
    simulate_rig(paper_preset(), folder, options=SynthOptions(trials=trials, rate_hz=200.0, formats=("c3d",),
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
    for name, opts, cls, n in choices:
        runs = []
        for k in range(n):
            r = one_run(rig, opts, cls)
            runs.append(r)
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
        a, b = getattr(old["parameters"], name), getattr(new["parameters"], name)
        s = old["std"].get(name)
        ma, mb = a + old["bias_values"].get(name, 0.0), b + new["bias_values"].get(name, 0.0)
        z = f"{(b - a) / s:+.2e}" if s else "n/a (no std)"
        zm = f"{(mb - ma) / s:+.2e}" if s else "n/a"
        print(f"{name} | {a:.8g} | {b:.8g} | {b - a:+.3e} | {z} | {zm}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", type=Path, default=ROOT / "data" / "sample" / "rig.toml", help="the sample rig")
    ap.add_argument("--rig-200", type=Path, default=None,
                    help="a 200 Hz rig with 3 x 90 s trials (default: generated in a temporary folder)")
    ap.add_argument("--skip-200", action="store_true", help="only the sample rig")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the new solver (median), default 3")
    ap.add_argument("--repeat-old", type=int, default=1, help="runs of the old solver (median), default 1")
    ap.add_argument("--skip-old", action="store_true", help="only the new solver")
    ap.add_argument("--with-ipopt", action="store_true", help="also the in-tree IPOPT path (solver='ipopt')")
    ap.add_argument("--with-exact", action="store_true",
                    help="also IPOPT with the exact Hessian on the sample rig (1 run, several minutes)")
    ap.add_argument("--baseline", default=BASELINE_REV, help=f"git revision of the old fit (default {BASELINE_REV})")
    ap.add_argument("--scaling", action="store_true", help="also a 200 Hz rig with 45 s trials (new solver)")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.repeat_old < 1:
        ap.error("--repeat and --repeat-old must be positive")

    print("bench_identify: joint multiple-shooting fit, condensed Gauss-Newton vs IPOPT")
    for line in machine_info():
        print("  " + line)
    choices = [("new", ShootingOptions(), None, args.repeat)]
    if not args.skip_old:
        cls = _load_baseline(args.baseline)
        if cls is None:
            print(f"  (git revision {args.baseline} not available: 'old' is the in-tree solver='ipopt')")
            choices.append(("old", ShootingOptions(solver="ipopt"), None, args.repeat_old))
        else:
            print(f"  old: identification/shooting.py of {args.baseline} (IPOPT, built eagerly)")
            choices.append(("old", ShootingOptions(), cls, args.repeat_old))
    if args.with_ipopt:
        choices.append(("ipopt", ShootingOptions(solver="ipopt"), None, args.repeat_old))

    results = {}
    labels = []
    print()
    exact = [("exact", ShootingOptions(hessian="exact"), None, 1)] if args.with_exact else []
    bench_rig("sample", args.rig, choices + exact, results)
    labels.append("sample")
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_200:
            path = args.rig_200
            if path is None:
                t = time.perf_counter()
                path = _rig_200(Path(tmp) / "rig200", 90.0)
                print(f"\n(generated the 200 Hz 3 x 90 s rig in {time.perf_counter() - t:.1f} s)")
            print()
            bench_rig("200 Hz 3x90 s", path, choices, results)
            labels.append("200 Hz 3x90 s")
        if args.scaling:
            path = _rig_200(Path(tmp) / "rig200_45", 45.0)
            print()
            bench_rig("200 Hz 3x45 s", path, choices[:1], results)
            labels.append("200 Hz 3x45 s")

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
    sys.exit(main())
