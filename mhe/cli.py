"""The ``pendulum-mhe`` command line.

Subcommands::

    pendulum-mhe inspect RIG.toml | TRIAL          # validate and summarise
    pendulum-mhe simulate --preset paper --out DIR [--plot]   # a synthetic rig with known parameters
    pendulum-mhe identify RIG.toml --out calibration.json [--method shooting|classical] [--plots DIR]
    pendulum-mhe estimate TRIAL --calibration calibration.json --out estimate.csv [--method mhe|...]
    pendulum-mhe demo [--out DIR]                  # identify the sample rig, estimate its held-out trial
    pendulum-mhe batch RIG.toml... --out DIR [--methods mhe,ekf] [--workers N | --scheduler ADDR]
    pendulum-mhe study --preset paper --vary noise_mm=0.1,0.3 --seeds 5 --out DIR

Exit status, the same rule for every command:

(``batch`` and ``study``: 0 when every task succeeded, 1 when some failed and the
others are written; see :mod:`mhe.batch._cli`.)

0
    The result is written. Frames whose window did not converge at the
    first attempt are named in estimate.csv's ``status`` column and counted
    on one summary line (a usable result with a few fallbacks is a result).
2
    Bad input, or an output the system refuses (a full disk, a quota, a
    file-size limit, a name too long, a read-only file system): one line
    naming the file, the field, what was expected and what was found;
    nothing written (the files a run replaced are put back).
3
    No usable result (the identification's fit failed, a filter diverged,
    theta not finite on tracked frames): one line naming the solver status;
    nothing written (``demo``: the failed method's estimate file is not
    written, the others are, and the demo exits 3 at the end).
130, 143, 129
    Interrupted: 128 + the signal's number. Ctrl-C (SIGINT, 130: one line
    ``interrupted``), SIGTERM (143: ``kill``, ``timeout``, SLURM, PBS,
    systemd; one line ``terminated (SIGTERM)``) and SIGHUP (129, the
    terminal closed: ``terminated (SIGHUP)``) are handled alike, also inside
    IPOPT: the files completed before it stay, the one being written is not
    left behind (no temporary file either). ``batch``/``study``: the same
    command resumes; ``stream``: the rows held back are written first. An
    ignored signal (``nohup``'s SIGHUP) stays ignored.

Every output path is checked before any work starts (its directory exists
and is writable, its suffix fits, it is none of the inputs): a bad one is a
bad input (2), found at once rather than after the run.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from pendulum_rig import DataError
from pendulum_rig.errors import MissingExtraError, one_line
from pendulum_rig.interrupt import describe, exit_status, interrupt_signal, terminate_as_interrupt

from mhe._cli_user import (add_simulate_arguments, describe_user_rig, identify_user_rig, estimate_user_rig,
                           simulate_user_rig)
from mhe._console import LOGGERS, PROG, console_logging, lost_stdout, reset_stdout, say as _print

__all__ = ["main", "build_parser", "LOGGERS"]

#: The files of an accuracy report (:meth:`mhe.AccuracyReport.write` and :func:`mhe.plot_accuracy`),
#: checked before a run that writes one.
REPORT_FILES = ("accuracy.csv", "accuracy.txt", "per_cycle.csv", "estimate_over_reference.png", "error.png",
                "error_per_cycle.png")
TRIAL_FORMATS = "C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC"


def _level(args: argparse.Namespace) -> int:
    if getattr(args, "verbose", False):
        return logging.DEBUG
    return logging.WARNING if getattr(args, "quiet", False) else logging.INFO


def _progress(args: argparse.Namespace) -> bool | None:
    """The library's ``progress`` for a command: silent with ``--quiet``, else its lines through
    logging and a bar when stderr is a terminal."""
    return False if getattr(args, "quiet", False) else None


def _error(msg: str) -> None:
    """The one line on stderr of a failed command."""
    print(f"pendulum-mhe: error: {one_line(msg)}", file=sys.stderr, flush=True)


def _cmd_inspect(args: argparse.Namespace) -> int:
    from pendulum_rig import manifest_kind
    from pendulum_rig.summary import inspect_path

    path = Path(args.path)
    user = path.suffix.lower() == ".toml" and path.is_file() and manifest_kind(path) == "user"
    _print(describe_user_rig(path) if user else inspect_path(args.path, length_unit=args.length_unit))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from pendulum_rig import PRESETS, ModelOptions, SynthOptions, load_parameters, simulate_rig
    from pendulum_rig.paths import check_input_file, check_output_dir, remove_on_error
    from pendulum_rig.synth import output_files

    if args.model is not None:     # a user model's rig (mhe._cli_user)
        return simulate_user_rig(args)
    args.noise_mm = 0.15 if args.noise_mm is None else args.noise_mm
    if args.params is not None:
        check_input_file(args.params, what="--params", expected="a parameter file (.json or .toml)")
        params, preset = load_parameters(args.params), None
    else:
        params, preset = PRESETS[args.preset](), args.preset
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    options = SynthOptions(rate_hz=args.rate_hz, noise_mm=args.noise_mm, seed=args.seed, formats=formats,
                           gaps_per_marker=args.gaps, simulator=args.simulator,
                           encoder_ratio=args.encoder_ratio,
                           model=ModelOptions(normal_force=args.normal_force))
    # an existing folder is reused (the files of the same names replaced); none of them may be --params
    check_output_dir(args.out, inputs=[args.params], files=output_files(options, plot=args.plot), what="--out")
    command = "pendulum-mhe " + " ".join(shlex.quote(a) for a in args.argv)
    t0 = time.perf_counter()
    with remove_on_error(args.out):
        rig = simulate_rig(params, args.out, options=options, preset=preset, command=command, plot=args.plot,
                           progress=_progress(args))
    if not args.quiet:
        nd = params.to_nondimensional()
        _print(f"wrote {len(rig.files)} files to {rig.out_dir} in {time.perf_counter() - t0:.1f} s")
        _print(f"  manifest {rig.manifest}, truth {rig.truth}")
        _print("  truth: " + ", ".join(f"{k} = {v:.6g}" for k, v in nd.to_dict().items()))
        if args.plot:
            _print(f"  plots in {Path(args.out) / 'plots'}")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from identification import ShootingOptions, identify
    from pendulum_rig.errors import SolverError
    from pendulum_rig import manifest_kind, read_rig
    from pendulum_rig.paths import check_input_file, remove_on_error

    check_input_file(args.rig, what="rig", expected="a rig manifest (.toml)")
    if manifest_kind(args.rig) == "user":     # a user model's rig (mhe._cli_user)
        return identify_user_rig(args, _progress(args))
    options = ShootingOptions(hessian=args.hessian, solver=args.solver, substeps=args.substeps)
    _check_identify_outputs(args, [args.rig])
    rig = read_rig(args.rig)
    # now that the manifest is read: the calibration must not replace one of its trials either
    _check_identify_outputs(args, [args.rig, *(t.file for t in rig.trials)])
    with remove_on_error(args.out, args.plots):
        try:
            cal = identify(rig, method=args.method, options=options, plots=args.plots, progress=_progress(args))
        except SolverError as exc:
            _error(f"{exc}; no calibration written")
            return 3
        path = cal.write_json(args.out)
    if not args.quiet:
        _print(cal.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
        for w in cal.warnings:
            _print(f"warning: {w}")
        _print(f"{cal.method}: {cal.fit.status}, {cal.fit.iterations} iterations, {cal.fit.wall_s:.1f} s, "
               f"marker noise {cal.marker_sigma_mm:.3f} mm")
        phases = cal.fit.details.get("phases_s", {})
        if phases:
            _print("phases: " + ", ".join(f"{k} {v:.2f} s" for k, v in phases.items()))
        _print(f"wrote {path}" + (f" and plots in {args.plots}" if args.plots else ""))
    return 0


def _check_identify_outputs(args, inputs):
    """``--out`` and ``--plots`` of `identify`, before any work (:mod:`pendulum_rig.paths`)."""
    from pendulum_rig.paths import check_output_dir, check_output_file

    check_output_file(args.out, suffixes=(".json",), inputs=inputs, what="--out")
    if args.plots is not None:
        check_output_dir(args.plots, inputs=[*inputs, args.out], what="--plots")


def _mhe_options(args, cal):
    from mhe import MHEOptions, parameter_prior_std
    from mhe.window import WindowOptions

    est = tuple(n.strip() for n in args.estimate_params.split(",") if n.strip()) if args.estimate_params else ()
    window = WindowOptions(solver=args.solver, loss=args.loss, estimate=est,
                                 prior_std=parameter_prior_std(cal, est))
    return MHEOptions(horizon=args.horizon, window=window, engine=args.engine)


def _report(trial, cal, rig, results, folder, say, slider, missing=()):
    """The accuracy table (and, with a folder, its files) of results already written: the reference is
    optional, so a trial without one, or with an empty one, is a warning line (logged by
    :func:`mhe.report_accuracy`), and a report that cannot be made one too, never a failure that would
    take the estimates away; but an output the system refuses (a full disk) is raised: the command
    ends as at any output, with nothing left behind."""
    from mhe import report_accuracy
    from pendulum_rig.errors import OutputError

    try:
        rep = report_accuracy(trial, cal, results, rig=rig, marker=slider, folder=folder, missing_markers=missing)
    except OutputError:
        raise
    except DataError as exc:
        logging.getLogger("mhe").warning(f"no accuracy report: {exc}")
        return None
    if rep is None:
        if folder is not None:
            say(f"wrote {Path(folder) / 'accuracy.txt'} (no accuracy report)")
        return None
    say(rep.to_text())
    if folder is not None:
        say(f"wrote the report (accuracy.csv, accuracy.txt, per_cycle.csv and the plots) to {folder}")
    return rep


def _cmd_estimate(args: argparse.Namespace) -> int:
    from identification import read_calibration
    from mhe import EstimationError, estimate, write_estimate
    from mhe.estimate import read_log_kept, slider_marker_name
    from pendulum_rig import read_rig
    from pendulum_rig.paths import check_input_file, remove_on_error

    say = (lambda m: None) if args.quiet else _print
    check_input_file(args.trial, what="trial", expected=f"a trial file ({TRIAL_FORMATS})")
    check_input_file(args.calibration, what="--calibration", expected="a calibration.json from `pendulum-mhe identify`")
    if args.rig is not None:
        check_input_file(args.rig, what="--rig", expected="a rig manifest (.toml)")
    code = estimate_user_rig(args, _progress(args))      # a user model's calibration: its own run
    if code is not None:
        return code
    inputs = [args.trial, args.calibration, args.rig]
    _check_estimate_outputs(args, inputs)
    rig = read_rig(args.rig) if args.rig else None
    if rig is not None:
        # an estimate must not replace one of the rig's (CSV) trials either
        _check_estimate_outputs(args, inputs + [t.file for t in rig.trials])
    cal = read_calibration(args.calibration)
    # a calibration without its process-noise level: estimate() takes it from the rig's coupled trials
    _check_process_noise(args, cal, rig)
    unit = rig.csv_length_unit if rig is not None and Path(args.trial).suffix.lower() == ".csv" else None
    # a CSV: the columns used; a marker but the slider's tracked in no frame left out (named in the report)
    trial, missing = read_log_kept(args.trial, cal, rig=rig, marker=args.marker, length_unit=unit)
    slider = slider_marker_name(trial, cal, rig, args.marker)
    options = _mhe_options(args, cal)
    t0 = time.perf_counter()
    say(f"{args.method} on {trial.source} ({trial.n_frames} frames, {trial.duration_s:.1f} s), "
        f"slider marker {slider!r}")
    with remove_on_error(args.out, args.report):
        try:
            res = estimate(trial, cal, method=args.method, rig=rig, marker=slider, options=options,
                           progress=_progress(args),
                           on_mismatch="continue" if args.continue_on_mismatch else "raise")
        except EstimationError as exc:
            _error(f"{exc}; nothing written to {args.out}")
            return 3
        wall = time.perf_counter() - t0
        med, p95 = res.step_ms()
        say(f"{args.method}: {wall:.2f} s"
            + (f", {med:.3f} ms/frame median, {p95:.3f} ms p95" if np.isfinite(med) else ""))
        path = write_estimate(res, args.out)
        # the estimate is written: from here on only a refused output takes it away (a report is
        # a warning at worst)
        say(res.summary())
        say(f"wrote {path}")
        if args.report is not None or rig is not None or cal.markers.get("pendulum"):
            _report(trial, cal, rig, {args.method: res}, args.report, say, slider, missing)
    return 0


def _check_process_noise(args, cal, rig) -> None:
    """Refuse, before any work, a calibration without its process-noise level for an estimator that
    needs one when no rig with a coupled trial (``--rig``) can choose it, naming the calibration."""
    if args.method in ("geometric", "naive", "lowpass") or cal.process_noise is not None:
        return
    if rig is not None and rig.trials_of_kind("coupled"):
        return
    where = ("none, and no --rig whose coupled trials would choose it" if rig is None else
             f"none, and --rig {rig.path} has no coupled trial to choose it from")
    raise DataError(args.calibration, "noise.process_q", f"a process-noise level for {args.method} "
                    "(`pendulum-mhe identify` chooses it on the rig's coupled trials)", where)


def _check_estimate_outputs(args, inputs):
    """``--out`` and ``--report`` of `estimate`, before any work (:mod:`pendulum_rig.paths`)."""
    from pendulum_rig.paths import check_output_dir, check_output_file

    # the raw recording, the calibration and the manifest are never replaced by an output
    check_output_file(args.out, suffixes=(".csv", ".mot"), inputs=inputs, what="--out")
    if args.report is not None:
        check_output_dir(args.report, inputs=[*inputs, args.out], files=REPORT_FILES, what="--report")


def _cmd_demo(args: argparse.Namespace) -> int:
    from mhe import METHODS, MHEOptions
    from mhe._reference import read_log
    from pendulum_rig import read_rig
    from pendulum_rig.paths import check_input_file, check_output_dir, remove_on_error

    say = _print
    out = args.out
    trial_path = args.trial
    # (IPOPT per window is in scripts/bench_mhe.py: about 3 ms a frame, too slow for a 2-minute demo)
    variants = [("mhe", "gauss-newton"), ("mhe", "rti")] + [(m, None) for m in METHODS if m != "mhe"]
    files = (["calibration.json"] + [f"estimates/{_demo_label(m, s)}.csv" for m, s in variants]
             + [f"report/{f}" for f in REPORT_FILES])
    # every input and output before the identification: a missing trial found after it left a
    # calibration and plots behind
    check_input_file(args.rig, what="--rig", expected="a rig manifest (.toml)")
    check_input_file(trial_path, what="--trial", expected=f"a trial file ({TRIAL_FORMATS})")
    check_output_dir(out, inputs=[args.rig, trial_path], files=files, what="--out")
    MHEOptions(horizon=args.horizon)  # raises for a bad --horizon now, not after the identification
    rig = read_rig(args.rig)
    unit = rig.csv_length_unit if Path(trial_path).suffix.lower() == ".csv" else None
    trial, args.missing_markers = read_log(trial_path, slider=rig.slider_marker, pendulum=rig.pendulum_marker,
                                           length_unit=unit)
    trial.marker(rig.slider_marker)  # what every estimator reads: raises naming the trial and the marker
    check_output_dir(out, inputs=[args.rig, trial_path, *(t.file for t in rig.trials)], files=files, what="--out")
    t_all = time.perf_counter()
    with remove_on_error(out):
        return _demo(args, rig, trial, variants, t_all, say)


def _demo_label(method, solver):
    """The demo's name of a method and solver: its ``estimates/<label>.csv`` and report row."""
    return method if solver in (None, "gauss-newton") else f"mhe-{solver}"


def _demo(args, rig, trial, variants, t_all, say) -> int:
    """The demo's work, once its inputs are read and its outputs checked: identify, estimate, report."""
    from identification import identify
    from pendulum_rig.atomic import make_dirs, remove_file
    from pendulum_rig.progress import watching
    from pendulum_rig.errors import SolverError
    from mhe import EstimationError, MHEOptions, estimate, write_estimate
    from mhe.window import WindowOptions

    out = args.out
    say(f"1/3 identify {rig.path} ({len(rig.calibration_rig().trials)} calibration trials)")
    t0 = time.perf_counter()
    make_dirs(out)
    try:
        cal = identify(rig, plots=out / "identify", progress=_progress(args))
    except SolverError as exc:
        _error(f"{exc}; no calibration and no estimates written")
        return 3
    cal.write_json(out / "calibration.json")
    t_identify = time.perf_counter() - t0
    say(cal.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
    q_level = None if cal.process_noise is None else list(cal.process_noise.q)   # printed as a list
    say(f"   identified in {t_identify:.1f} s; process noise q = {q_level}")
    make_dirs(out / "estimates")
    say(f"2/3 estimate theta on {trial.source} ({trial.duration_s:.0f} s at {trial.rate_hz:g} Hz) by every method")
    results = {}
    failed = {}
    for method, solver in variants:     # estimate() builds the rig model once for all of them
        label = _demo_label(method, solver)
        path = out / "estimates" / f"{label}.csv"
        t0 = time.perf_counter()
        options = (MHEOptions(horizon=args.horizon, window=WindowOptions(solver=solver))
                   if method == "mhe" else None)
        try:
            # a bar per method on a terminal; its lines would repeat the table row printed below
            res = estimate(trial, cal, method=method, rig=rig, options=options,
                           progress=not args.quiet and watching())
        except EstimationError as exc:
            # no usable result: no file for it (and none left from an earlier run), no report row
            failed[label] = exc.status
            remove_file(path)        # put back if the run then fails (a full disk)
            say(f"   {label:14s} FAILED: {exc.status}; {path.name} not written")
            continue
        wall = time.perf_counter() - t0
        results[label] = res
        write_estimate(res, path)
        med, p95 = res.step_ms()
        say(f"   {label:14s} {wall:6.2f} s" + (f"  {med:.3f} ms/frame (p95 {p95:.3f})" if np.isfinite(med) else "")
            + "  " + res.summary().split(": ", 1)[1])
    say("3/3 accuracy against the reference (the estimators saw only the slider marker)")
    slider = rig.slider_marker
    if results:
        _report(trial, cal, rig, results, out / "report", say, slider, args.missing_markers)
    if failed:
        _error(f"demo: {len(failed)} of {len(variants)} methods failed ("
               + "; ".join(f"{k}: {v}" for k, v in failed.items()) + f"); the others are in {out}")
        return 3
    say(f"demo done in {time.perf_counter() - t_all:.1f} s: calibration, estimates, report and plots in {out}")
    return 0


_DESCRIPTION = """\
Estimate the angle theta(t) of a pendulum from motion-capture markers on the
spring-loaded slider it carries. `identify` fits the rig's physical model to
its calibration trials (a locked-pendulum decay, the slider decaying on a
horizontal rod, coupled decays) and writes calibration.json; `estimate` runs
the moving-horizon estimator (or a Kalman filter, the full-log smoother, a
geometric baseline) on a trial's slider marker and writes theta(t);
`inspect` validates a rig manifest or a trial, `simulate` writes a synthetic
rig with known parameters, and `demo` does identify and estimate on the
sample rig; `batch` runs identify and estimate over many rigs and logs (on
Dask), and `study` is a simulation study of accuracy against the rig's and
cameras' settings. Trials are C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC files."""

_EPILOG = """\
exit status:
  0    the result is written (frames whose window did not converge are named
       in its status column)
  1    batch, study: some tasks failed (their rows say why; the others are written)
  2    bad input (a file, a field, an output path) or an output the system
       refuses (a full disk, a quota, a read-only file system): one line,
       nothing written
  3    no usable result (a failed fit, a diverged filter): one line, nothing written
  130  interrupted (Ctrl-C); 143 SIGTERM, 129 SIGHUP alike (128 + the signal):
       the files completed stay, the one being written is not left behind

Every output path is checked before the work starts: its directory exists
and is writable, its suffix fits, and it is none of the inputs.
See `pendulum-mhe COMMAND --help` for each command."""

_COMMANDS = {
    "inspect": ("validate a rig manifest or a trial and summarise it", """\
Read and validate a rig manifest (.toml: its keys, every trial it lists,
the markers and channel each trial's kind needs) or one trial (C3D, tidy
CSV or Vicon Nexus CSV), and print what a user checks first: rate, duration,
markers with their missing frames and gaps, analog channels.""", """\
example:
  pendulum-mhe inspect data/sample/rig.toml
  pendulum-mhe inspect data/sample/coupled_holdout.c3d"""),
    "simulate": ("write a synthetic rig with known parameters", """\
Simulate a rig with known parameters and write it as a lab would record it:
a locked-pendulum decay, the slider decaying on a horizontal rod, coupled
decays and a held-out coupled trial, as C3D, tidy CSV and/or OpenSim TRC
(mm, Z up, Gaussian marker noise, dropout gaps, an encoder channel except in
TRC), with rig.toml (the trials of the first of C3D, CSV, TRC written; each
other format's in rig_csv.toml or rig_trc.toml), truth.json and the true states. An
existing --out folder is reused: the files of the same names are replaced,
others are left.""", """\
example:
  pendulum-mhe simulate --preset paper --out out/rig --formats c3d --plot"""),
    "identify": ("identify a rig's parameters from its calibration trials", """\
Identify the rig's parameters from the calibration trials of its manifest:
the geometric calibration from the markers, the paper's backbone procedure,
then the joint multiple-shooting fit of all trials at once, and the process
noise for estimation. Writes calibration.json (parameters, their
covariance, geometry, noise levels, theta's convention). --out must end in
.json and may not be the manifest or one of its trials.""", """\
example:
  pendulum-mhe identify data/sample/rig.toml --out out/calibration.json --plots out/identify"""),
    "estimate": ("estimate theta(t) on a trial from its slider marker", f"""\
Estimate theta(t), theta_dot, r and r_dot on a trial ({TRIAL_FORMATS})
from its slider marker alone, by the method chosen, and write estimate.csv
(or an OpenSim .mot: angles in degrees, r_m and r_dot_m_s in metres). When
the trial has a reference angle (an encoder channel, or the pendulum
marker), print the accuracy table and, with --report, write it with the
plots. --out must end in .csv or .mot and may not be one of the inputs.""", """\
example:
  pendulum-mhe estimate data/sample/coupled_holdout.c3d --calibration out/calibration.json \\
      --rig data/sample/rig.toml --out out/estimate.csv --report out/report"""),
    "demo": ("identify the sample rig and estimate its held-out trial by every method", """\
Identify the rig (default the sample rig installed with the package: the
repository's data/sample), estimate theta on its held-out coupled trial by
the MHE and by every baseline, and print the accuracy and speed table
against the encoder. Writes calibration.json,
estimates/<method>.csv, report/ and identify/ plots to --out. The rig, the
trial and --out are checked before the identification starts.""", """\
example:
  pendulum-mhe demo --out out/demo                            # the sample rig, from any folder
  pendulum-mhe demo --rig data/sample/rig.toml --out out/demo"""),
}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``pendulum-mhe: error: CMD: MESSAGE (see pendulum-mhe CMD --help)``.

    argparse's own error prints the usage block and the message on separate
    lines; every other error of the command line is one line (exit 2), so
    this one is too, with a pointer to the help that has the usage.
    """

    commands: dict[str, argparse.ArgumentParser]   # each subcommand's parser (build_parser)

    def error(self, message: str):
        command = self.prog[len(PROG):].strip()
        where = f"{command}: " if command else ""
        text = " ".join(str(message).split())
        self.exit(2, f"{PROG}: error: {where}{text} (see {self.prog} --help)\n")


def _version() -> str:
    """The package's version (:mod:`pendulum_rig.version`, which the distribution's metadata is read from)."""
    from pendulum_rig.version import __version__

    return __version__


def _add_command(sub, name: str):
    help_, description, example = _COMMANDS[name]
    return _with_verbose(sub.add_parser(name, help=help_, description=description, epilog=example,
                                        formatter_class=argparse.RawDescriptionHelpFormatter))


def _with_verbose(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("-v", "--verbose", action="store_true",
                   help="also the debug lines (the progress lines a bar replaces, the solvers' details)")
    return p


def build_parser() -> _Parser:
    parser = _Parser(prog=PROG, description=_DESCRIPTION, epilog=_EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parser.commands = {}
    for name, add in (("inspect", _add_inspect), ("simulate", _add_simulate), ("identify", _add_identify),
                      ("estimate", _add_estimate), ("demo", _add_demo)):
        parser.commands[name] = add(sub)

    from mhe.batch._cli import add_commands as add_batch_commands
    from mhe.online._cli import add_commands as add_online_commands

    def make(name, help_, description, example):
        return _with_verbose(sub.add_parser(name, help=help_, description=description, epilog=example,
                                            formatter_class=argparse.RawDescriptionHelpFormatter))

    parser.commands.update(add_batch_commands(sub, make))
    parser.commands.update(add_online_commands(sub, make))
    return parser


def _add_inspect(sub) -> argparse.ArgumentParser:
    """Add the ``inspect`` command (validate a rig manifest or a trial and summarise it)."""
    p = _add_command(sub, "inspect")
    p.add_argument("path", help=f"rig manifest (.toml) or trial ({TRIAL_FORMATS}: .c3d or .csv)")
    p.add_argument("--length-unit", choices=("mm", "m"), default=None,
                   help="coordinate unit of a CSV trial (default mm)")
    p.set_defaults(func=_cmd_inspect)
    return p


def _add_simulate(sub) -> argparse.ArgumentParser:
    """Add the ``simulate`` command (write a synthetic rig with known parameters)."""
    p = _add_command(sub, "simulate")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=("paper",), default="paper", help="parameter preset (default paper)")
    src.add_argument("--params", type=Path, help="parameter file (.json or .toml, physical or nondimensional)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created, or reused if it exists)")
    p.add_argument("--plot", action="store_true", help="write PNGs of theta(t) and the slider elongation")
    p.add_argument("--rate-hz", type=float, default=100.0, help="marker frame rate (default 100)")
    p.add_argument("--noise-mm", type=float, default=None,
                   help="marker noise std per coordinate (default 0.15; 0.2 with --model)")
    p.add_argument("--gaps", type=int, default=3, help="dropout gaps per marker per trial (default 3)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--formats", default="c3d,csv",
                   help="comma-separated: c3d (C3D), csv (tidy CSV), trc (OpenSim TRC); default c3d,csv")
    p.add_argument("--simulator", choices=("nonsmooth", "smooth", "reference"), default="nonsmooth",
                   help="the non-smooth simulator with true stick-slip (default) or the smooth CasADi model "
                        "(reference: the non-smooth simulator's former name)")
    p.add_argument("--normal-force", choices=("physical", "paper"), default="physical",
                   help="Coulomb normal force form (default physical; paper = the printed Eq. 4)")
    p.add_argument("--encoder-ratio", type=int, default=2, help="encoder samples per frame (default 2)")
    add_simulate_arguments(p)      # --model FILE.py and its options (mhe._cli_user)
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_simulate)
    return p


def _add_identify(sub) -> argparse.ArgumentParser:
    """Add the ``identify`` command (a rig's parameters from its calibration trials)."""
    p = _add_command(sub, "identify")
    p.add_argument("rig", type=Path, help="rig manifest (.toml)")
    p.add_argument("--out", type=Path, required=True, help="calibration file to write (.json)")
    p.add_argument("--method", choices=("shooting", "classical"), default="shooting",
                   help="joint multiple-shooting fit (default) or the paper's backbone procedure")
    p.add_argument("--plots", type=Path, default=None, help="folder for the backbone, fit and residual plots")
    p.add_argument("--hessian", choices=("gauss-newton", "exact"), default="gauss-newton",
                   help="Hessian of the joint fit: gauss-newton (default; the condensed Gauss-Newton solver, IPOPT "
                        "as its fallback) or exact (IPOPT with the exact Hessian of the Lagrangian)")
    p.add_argument("--solver", choices=("gauss-newton", "ipopt"), default="gauss-newton",
                   help="algorithm of the Gauss-Newton fit: the condensed Gauss-Newton iteration (default) or IPOPT "
                        "on the whole problem (slower; for comparison)")
    p.add_argument("--substeps", type=int, default=None,
                   help="RK4 sub-steps per sample (default: chosen per rig from its slider frequency, friction "
                        "and rate)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_identify)
    return p


def _add_estimate(sub) -> argparse.ArgumentParser:
    """Add the ``estimate`` command (theta(t) on a trial from its slider marker)."""
    from mhe.horizon import DEFAULT_HORIZON, ENGINES
    from mhe.window import WindowOptions
    from mhe.estimate import METHODS
    from mhe.window import LOSSES, SOLVERS

    p = _add_command(sub, "estimate")
    p.add_argument("trial", type=Path, help=f"trial ({TRIAL_FORMATS}: .c3d or .csv)")
    p.add_argument("--calibration", type=Path, required=True,
                   help="calibration.json from `identify` (the built-in rig's, or a user model's: its states then)")
    p.add_argument("--rig", type=Path, default=None, help="rig manifest: marker names, encoder, CSV unit")
    p.add_argument("--out", type=Path, required=True,
                   help="estimate file: .csv, or .mot for OpenSim (angles in degrees, r_m and r_dot_m_s in metres)")
    p.add_argument("--method", choices=METHODS, default="mhe", help="estimator (default mhe)")
    p.add_argument("--horizon", type=int, default=None,
                   help=f"MHE window, samples (default: the rig's, at least {DEFAULT_HORIZON} and one slider period "
                        "at the log's rate)")
    p.add_argument("--solver", choices=SOLVERS, default="gauss-newton", help="MHE solver (default gauss-newton)")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="MHE frame: compiled (one generated C function a frame), python, or auto (default: "
                        "compiled for gauss-newton and rti without --estimate-params)")
    p.add_argument("--loss", choices=LOSSES, default=WindowOptions().loss,
                   help=f"measurement loss of the MHE and the smoother (default {WindowOptions().loss})")
    p.add_argument("--estimate-params", default="", metavar="NAMES",
                   help="comma-separated parameters estimated jointly with the states, e.g. delta1,mu")
    p.add_argument("--marker", default=None, help="slider marker label (default from the rig or calibration)")
    p.add_argument("--report", type=Path, default=None,
                   help="folder for the accuracy table and plots (created, or reused if it exists)")
    p.add_argument("--continue-on-mismatch", action="store_true",
                   help="on a sustained mismatch with the calibration (innovations beyond 10 noise std for a "
                        "second), go on and mark the frames (the mismatch column) instead of stopping")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=_cmd_estimate)
    return p


def _add_demo(sub) -> argparse.ArgumentParser:
    """Add the ``demo`` command (identify the sample rig and estimate its held-out trial)."""
    from mhe.horizon import DEFAULT_HORIZON

    p = _add_command(sub, "demo")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig manifest (default the sample rig installed with the package)")
    p.add_argument("--trial", type=Path, default=None,
                   help=f"trial to estimate ({TRIAL_FORMATS}; default the rig's coupled_holdout.c3d)")
    p.add_argument("--out", type=Path, default=Path("out/demo"),
                   help="output folder (default out/demo; created, or reused if it exists)")
    p.add_argument("--horizon", type=int, default=None,
                   help=f"MHE window, samples (default: the rig's, at least {DEFAULT_HORIZON} and one slider period "
                        "at the stream's rate)")
    p.add_argument("--quiet", action="store_true", help="less progress output")
    p.set_defaults(func=_cmd_demo)
    return p


def _demo_defaults(args: argparse.Namespace) -> None:
    """The demo's rig and trial when not given: the sample rig installed with the package."""
    if args.rig is None:
        from pendulum_rig.sample import sample_path

        args.rig = sample_path("rig.toml")
    if args.trial is None:
        args.trial = Path(args.rig).parent / "coupled_holdout.c3d"


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 2, 3, or 128 + a signal's number: 130, 143,
    129; see the module docstring)."""
    # SIGTERM and SIGHUP raise a KeyboardInterrupt (Terminated) where Ctrl-C would: every clean-up
    # of an interruption (the atomic writers, the solvers', the batch's cluster) runs for them too
    reset_stdout()
    with terminate_as_interrupt():
        try:
            try:
                status = _run(argv)
            except (DataError, MissingExtraError) as exc:
                _error(str(exc))
                return 2
            if lost_stdout() is not None:   # a full disk under `> job.log`: the files are written all the same
                _last_line(str(lost_stdout()))
            return status
        except KeyboardInterrupt as exc:
            signum = interrupt_signal(exc)
            _last_line(f"{PROG}: {describe(signum)}")
            return exit_status(signum)


def _run(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # the subcommand's parser names itself in the error: `estimate: unrecognized arguments ...`
        parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    args.argv = argv
    if args.command == "demo":
        _demo_defaults(args)
    with console_logging(_level(args)):
        return int(args.func(args))


def _last_line(msg: str) -> None:
    """The interrupted command's line on stderr; none when stderr is gone (SIGHUP: the terminal closed)."""
    try:
        print(msg, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
