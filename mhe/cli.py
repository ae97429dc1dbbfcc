"""The ``pendulum-mhe`` command line.

Subcommands::

    pendulum-mhe inspect RIG.toml | TRIAL          # validate and summarise
    pendulum-mhe simulate --preset paper --out DIR [--plot]   # a synthetic rig with known parameters
    pendulum-mhe identify RIG.toml --out calibration.json [--method shooting|classical] [--plots DIR]
    pendulum-mhe estimate TRIAL --calibration calibration.json --out estimate.csv [--method mhe|...]
    pendulum-mhe demo [--out DIR]                  # identify the sample rig, estimate its held-out trial

Exit status, the same rule for every command:

0
    The result is written. Frames whose window did not converge at the
    first attempt are named in estimate.csv's ``status`` column and counted
    on one summary line (a usable result with a few fallbacks is a result).
2
    Bad input: one line naming the file, the field, what was expected and
    what was found; nothing written.
3
    No usable result (the identification's fit failed, a filter diverged,
    theta not finite on tracked frames): one line naming the solver status;
    nothing written (``demo``: the failed method's estimate file is not
    written, the others are, and the demo exits 3 at the end).
130
    Interrupted; every file is written atomically, so none is left half-written.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from pendulum_rig import DataError

__all__ = ["main", "build_parser"]


def _print(msg: str) -> None:
    print(msg, flush=True)


def _error(msg: str) -> None:
    """The one line on stderr of a failed command."""
    print(f"pendulum-mhe: error: {msg}", file=sys.stderr, flush=True)


def _cmd_inspect(args: argparse.Namespace) -> int:
    from pendulum_rig.summary import inspect_path

    _print(inspect_path(args.path, length_unit=args.length_unit))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from pendulum_rig import PRESETS, ModelOptions, SynthOptions, load_parameters, simulate_rig

    if args.params is not None:
        params, preset = load_parameters(args.params), None
    else:
        params, preset = PRESETS[args.preset](), args.preset
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    options = SynthOptions(rate_hz=args.rate_hz, noise_mm=args.noise_mm, seed=args.seed, formats=formats,
                           gaps_per_marker=args.gaps, simulator=args.simulator,
                           encoder_ratio=args.encoder_ratio,
                           model=ModelOptions(normal_force=args.normal_force))
    command = "pendulum-mhe " + " ".join(shlex.quote(a) for a in args.argv)
    t0 = time.perf_counter()
    rig = simulate_rig(params, args.out, options=options, preset=preset, command=command, plot=args.plot,
                       progress=None if args.quiet else _print)
    if not args.quiet:
        nd = params.to_nondimensional()
        _print(f"wrote {len(rig.files)} files to {rig.out_dir} in {time.perf_counter() - t0:.1f} s")
        _print(f"  manifest {rig.manifest}, truth {rig.truth}")
        _print("  truth: " + ", ".join(f"{k} = {v:.6g}" for k, v in nd.to_dict().items()))
        if args.plot:
            _print(f"  plots in {Path(args.out) / 'plots'}")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from identification import ShootingOptions, SolverError, identify
    from pendulum_rig import read_rig

    rig = read_rig(args.rig)
    say = None if args.quiet else _print
    options = ShootingOptions(hessian=args.hessian, substeps=args.substeps)
    try:
        cal = identify(rig, method=args.method, options=options, plots=args.plots, progress=say)
    except SolverError as exc:
        _error(f"{exc}; no calibration written")
        return 3
    cal = _with_process_noise(cal, rig, say)
    path = cal.write_json(args.out)
    if not args.quiet:
        _print(cal.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
        for w in cal.warnings:
            _print(f"warning: {w}")
        _print(f"{cal.method}: {cal.fit.status}, {cal.fit.iterations} iterations, {cal.fit.wall_s:.1f} s, "
               f"marker noise {cal.marker_sigma_mm:.3f} mm")
        _print(f"wrote {path}" + (f" and plots in {args.plots}" if args.plots else ""))
    return 0


def _with_process_noise(cal, rig, say):
    """The calibration with its process-noise level (when the rig has a coupled trial)."""
    from mhe.noise import process_noise

    if not rig.trials_of_kind("coupled"):
        if say:
            say("note: no coupled trial: no process-noise level (estimate will need --rig with one, or q)")
        return cal
    return process_noise(cal, rig, progress=say)


def _mhe_options(args, cal):
    from mhe import MHEOptions

    est = tuple(n.strip() for n in args.estimate_params.split(",") if n.strip()) if args.estimate_params else ()
    return MHEOptions(horizon=args.horizon, solver=args.solver, loss=args.loss, estimate=est,
                      prior_std=tuple(_prior_std(cal, n) for n in est))


def _prior_std(cal, name):
    # the calibration's std of that parameter, floored at 5 % of its value: a prior, not a constraint
    v = getattr(cal.parameters, name, None)
    if v is None:
        raise DataError(None, "--estimate-params", "identified parameter names (alpha, ..., mu, omega_s, L)",
                        repr(name))
    sd = cal.std.get(name) or 0.0
    return max(float(sd), 0.05 * abs(v), 1e-6)


def _estimates_dict(results):
    out = {}
    for label, res in results.items():
        out[label] = {"theta_rad": res["theta_rad"], "theta_dot_rad_s": res["theta_dot_rad_s"]}
        std = res.std("theta_rad")
        if np.isfinite(std).any():
            out[label]["theta_std_rad"] = std
    return out


def _report(trial, cal, rig, results, folder, say, slider):
    from mhe import accuracy_report, plot_accuracy, reference_angle

    ref = reference_angle(trial, cal, rig)
    if ref is None:
        say("no reference angle (encoder or pendulum marker) in the trial: no accuracy report")
        return None
    theta_ref, kind = ref
    gap = ~np.isfinite(trial.marker(slider)).all(axis=1)
    est = _estimates_dict(results)
    speed = {k: r.step_ms() for k, r in results.items() if np.isfinite(r.step_s).any()}
    rep = accuracy_report(trial.time_s, theta_ref, est, gap_mask=gap, reference=kind, speed=speed)
    say(rep.to_text())
    if folder is not None:
        files = rep.write(folder)
        files += plot_accuracy(trial.time_s, theta_ref, est, rep, folder, gap_mask=gap)
        say(f"wrote the report ({len(files)} files) to {folder}")
    return rep


def _cmd_estimate(args: argparse.Namespace) -> int:
    from identification import read_calibration
    from mhe import EstimationError, estimate, write_estimate
    from mhe.estimate import slider_marker_name
    from pendulum_rig import read_rig, read_trial

    say = (lambda m: None) if args.quiet else _print
    rig = read_rig(args.rig) if args.rig else None
    cal = read_calibration(args.calibration)
    if not cal.process_noise and rig is not None:
        say("calibration has no process-noise level: choosing it from the rig's coupled trials")
        cal = _with_process_noise(cal, rig, say)
    unit = rig.csv_length_unit if rig is not None and Path(args.trial).suffix.lower() == ".csv" else None
    trial = read_trial(args.trial, length_unit=unit)
    slider = slider_marker_name(trial, cal, rig, args.marker)
    options = _mhe_options(args, cal)
    if args.out.suffix.lower() not in (".csv", ".mot"):
        raise DataError(args.out, "suffix", "'.csv' or '.mot'", repr(args.out.suffix))
    t0 = time.perf_counter()
    say(f"{args.method} on {trial.source} ({trial.n_frames} frames, {trial.duration_s:.1f} s), "
        f"slider marker {slider!r}")
    try:
        res = estimate(trial, cal, method=args.method, rig=rig, marker=slider, options=options, progress=say,
                       on_mismatch="continue" if args.continue_on_mismatch else "raise")
    except EstimationError as exc:
        _error(f"{exc}; nothing written to {args.out}")
        return 3
    wall = time.perf_counter() - t0
    med, p95 = res.step_ms()
    say(f"{args.method}: {wall:.2f} s" + (f", {med:.3f} ms/frame median, {p95:.3f} ms p95" if np.isfinite(med) else ""))
    path = write_estimate(res, args.out)
    say(res.summary())
    say(f"wrote {path}")
    if args.report is not None or rig is not None or cal.markers.get("pendulum"):
        _report(trial, cal, rig, {args.method: res}, args.report, say, slider)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from identification import SolverError, identify
    from mhe import METHODS, EstimationError, MHEOptions, estimate, estimator_model, write_estimate
    from pendulum_rig import read_rig, read_trial

    say = _print
    out = args.out
    rig = read_rig(args.rig)
    trial_path = args.trial
    t_all = time.perf_counter()
    say(f"1/3 identify {rig.path} ({len(rig.trials)} calibration trials)")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    try:
        cal = identify(rig, plots=out / "identify", progress=None if args.quiet else say)
    except SolverError as exc:
        _error(f"{exc}; no calibration and no estimates written")
        return 3
    cal = _with_process_noise(cal, rig, say)
    cal.write_json(out / "calibration.json")
    t_identify = time.perf_counter() - t0
    say(cal.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
    say(f"   identified in {t_identify:.1f} s; process noise q = {cal.process_noise.get('q')}")
    trial = read_trial(trial_path)
    (out / "estimates").mkdir(parents=True, exist_ok=True)
    say(f"2/3 estimate theta on {trial.source} ({trial.duration_s:.0f} s at {trial.rate_hz:g} Hz) by every method")
    results = {}
    failed = {}
    # (IPOPT per window is in scripts/bench_mhe.py: about 3 ms a frame, too slow for a 2-minute demo)
    variants = [("mhe", "gauss-newton"), ("mhe", "rti")] + [(m, None) for m in METHODS if m != "mhe"]
    model = estimator_model(cal)
    for method, solver in variants:
        label = method if solver in (None, "gauss-newton") else f"mhe-{solver}"
        path = out / "estimates" / f"{label}.csv"
        t0 = time.perf_counter()
        options = MHEOptions(horizon=args.horizon, solver=solver) if method == "mhe" else None
        try:
            res = estimate(trial, cal, method=method, rig=rig, model=model, options=options)
        except EstimationError as exc:
            # no usable result: no file for it (and none left from an earlier run), no report row
            failed[label] = exc.status
            path.unlink(missing_ok=True)
            say(f"   {label:14s} FAILED: {exc.status}; {path.name} not written")
            continue
        wall = time.perf_counter() - t0
        results[label] = res
        write_estimate(res, path)
        med, p95 = res.step_ms()
        say(f"   {label:14s} {wall:6.2f} s" + (f"  {med:.3f} ms/frame (p95 {p95:.3f})" if np.isfinite(med) else "")
            + "  " + res.summary().split(": ", 1)[1])
    say("3/3 accuracy against the encoder (the estimators saw only the slider marker)")
    slider = rig.slider_marker
    if results:
        _report(trial, cal, rig, results, out / "report", say, slider)
    if failed:
        _error(f"demo: {len(failed)} of {len(variants)} methods failed ("
               + "; ".join(f"{k}: {v}" for k, v in failed.items()) + f"); the others are in {out}")
        return 3
    say(f"demo done in {time.perf_counter() - t_all:.1f} s: calibration, estimates, report and plots in {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pendulum-mhe", description=__doc__.split("\n\n")[0],
        epilog="exit status: 0 the result is written (frames whose window did not converge are named in "
               "its status column); 2 bad input, nothing written; 3 no usable result, nothing written; "
               "130 interrupted")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("inspect", help="validate a rig manifest or a trial and summarise it")
    p.add_argument("path", help="rig manifest (.toml) or trial (.c3d, .csv)")
    p.add_argument("--length-unit", choices=("mm", "m"), default=None,
                   help="coordinate unit of a CSV trial (default mm)")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("simulate", help="write a synthetic rig with known parameters")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=("paper",), default="paper", help="parameter preset (default paper)")
    src.add_argument("--params", type=Path, help="parameter file (.json or .toml, physical or nondimensional)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--plot", action="store_true", help="write PNGs of theta(t) and the slider elongation")
    p.add_argument("--rate-hz", type=float, default=100.0, help="marker frame rate (default 100)")
    p.add_argument("--noise-mm", type=float, default=0.15, help="marker noise std per coordinate (default 0.15)")
    p.add_argument("--gaps", type=int, default=3, help="dropout gaps per marker per trial (default 3)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--formats", default="c3d,csv", help="comma-separated: c3d, csv (default both)")
    p.add_argument("--simulator", choices=("reference", "smooth"), default="reference",
                   help="non-smooth reference with true stick-slip (default) or the smooth CasADi model")
    p.add_argument("--normal-force", choices=("physical", "paper"), default="physical",
                   help="Coulomb normal force form (default physical; paper = the printed Eq. 4)")
    p.add_argument("--encoder-ratio", type=int, default=2, help="encoder samples per frame (default 2)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("identify", help="identify a rig's parameters from its calibration trials")
    p.add_argument("rig", type=Path, help="rig manifest (.toml)")
    p.add_argument("--out", type=Path, required=True, help="calibration.json to write")
    p.add_argument("--method", choices=("shooting", "classical"), default="shooting",
                   help="joint multiple-shooting fit (default) or the paper's backbone procedure")
    p.add_argument("--plots", type=Path, default=None, help="folder for the backbone, fit and residual plots")
    p.add_argument("--hessian", choices=("gauss-newton", "exact"), default="gauss-newton",
                   help="Hessian of the joint fit: gauss-newton (default; the condensed Gauss-Newton solver, IPOPT as its "
                        "fallback) or exact (IPOPT with the exact Hessian of the Lagrangian)")
    p.add_argument("--substeps", type=int, default=None,
                   help="RK4 sub-steps per sample (default: chosen per rig from its slider frequency, friction and rate)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_identify)

    from mhe.estimator import DEFAULT_HORIZON, MHEOptions
    from mhe.estimate import METHODS
    from mhe.window import LOSSES, SOLVERS

    p = sub.add_parser("estimate", help="estimate theta(t) on a trial from its slider marker")
    p.add_argument("trial", type=Path, help="trial (.c3d or .csv)")
    p.add_argument("--calibration", type=Path, required=True, help="calibration.json from `identify`")
    p.add_argument("--rig", type=Path, default=None, help="rig manifest: marker names, encoder, CSV unit")
    p.add_argument("--out", type=Path, required=True, help="estimate.csv (or .mot for OpenSim, degrees)")
    p.add_argument("--method", choices=METHODS, default="mhe", help="estimator (default mhe)")
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON, help=f"MHE window, samples (default {DEFAULT_HORIZON})")
    p.add_argument("--solver", choices=SOLVERS, default="gauss-newton", help="MHE solver (default gauss-newton)")
    p.add_argument("--loss", choices=LOSSES, default=MHEOptions().loss,
                   help=f"measurement loss of the MHE and the smoother (default {MHEOptions().loss})")
    p.add_argument("--estimate-params", default="", metavar="NAMES",
                   help="comma-separated parameters estimated jointly with the states, e.g. delta1,mu")
    p.add_argument("--marker", default=None, help="slider marker label (default from the rig or calibration)")
    p.add_argument("--report", type=Path, default=None, help="folder for the accuracy table and plots")
    p.add_argument("--continue-on-mismatch", action="store_true",
                   help="on a sustained mismatch with the calibration (innovations beyond 10 noise std for a "
                        "second), go on and mark the frames (the mismatch column) instead of stopping")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_estimate)

    here = Path(__file__).resolve().parent.parent / "data" / "sample"
    p = sub.add_parser("demo", help="identify the sample rig and estimate its held-out trial by every method")
    p.add_argument("--rig", type=Path, default=Path("data/sample/rig.toml") if Path("data/sample/rig.toml").is_file()
                   else here / "rig.toml", help="rig manifest (default the sample rig)")
    p.add_argument("--trial", type=Path, default=None, help="trial to estimate (default the rig's coupled_holdout.c3d)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON, help=f"MHE window (default {DEFAULT_HORIZON})")
    p.add_argument("--quiet", action="store_true", help="less progress output")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
    if args.command == "demo" and args.trial is None:
        args.trial = Path(args.rig).parent / "coupled_holdout.c3d"
    try:
        return args.func(args)
    except DataError as exc:
        print(f"pendulum-mhe: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pendulum-mhe: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
