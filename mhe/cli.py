"""The ``pendulum-mhe`` command line.

Subcommands::

    pendulum-mhe inspect RIG.toml | TRIAL          # validate and summarise
    pendulum-mhe simulate --preset paper --out DIR [--plot]   # a synthetic rig with known parameters
    pendulum-mhe identify RIG.toml --out calibration.json [--method shooting|classical] [--plots DIR]

Bad input exits with status 2 and one line naming the file, the field, what
was expected and what was found; no traceback and no output file.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from pendulum_rig import DataError

__all__ = ["main", "build_parser"]


def _print(msg: str) -> None:
    print(msg, flush=True)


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
        print(f"pendulum-mhe: error: {exc}; no calibration written", file=sys.stderr)
        return 3
    path = cal.write_json(args.out)
    if not args.quiet:
        _print(cal.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
        for w in cal.warnings:
            _print(f"warning: {w}")
        _print(f"{cal.method}: {cal.fit.status}, {cal.fit.iterations} iterations, {cal.fit.wall_s:.1f} s, "
               f"marker noise {cal.marker_sigma_mm:.3f} mm")
        _print(f"wrote {path}" + (f" and plots in {args.plots}" if args.plots else ""))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pendulum-mhe", description=__doc__.split("\n\n")[0])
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
                   help="IPOPT Hessian (default gauss-newton)")
    p.add_argument("--substeps", type=int, default=4, help="RK4 sub-steps per sample (default 4)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_identify)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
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
