"""``pendulum-mhe batch`` and ``pendulum-mhe study``: the command lines of :mod:`mhe.batch`.

Exit status: 0 when every task succeeded; 1 when some failed (their rows say
why, the others are written; the count is printed); 2 for bad input found
before any task (a manifest path, an option) or an output the system refuses
(a full disk, a quota, a read-only folder: one line, --out left as it was);
130 on Ctrl-C, 143 on SIGTERM, 129 on SIGHUP (the cluster is shut down, what
finished is stored: the same command resumes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .._console import say as _console_say

__all__ = ["add_commands"]

_BATCH = ("identify many rigs and estimate all their logs (a Dask cluster or this machine), resumably", """\
For each rig manifest: identify the rig from its calibration trials, then
estimate theta on every `log` trial it lists by every --methods method.
Tasks run on a local Dask cluster of --workers processes (default the number
of cores), in this process with --workers 1, or on an existing Dask cluster
with --scheduler tcp://HOST:PORT (workers started with `dask scheduler` and
`dask worker`; they read the inputs from their paths, so these must be on a
filesystem the workers share; the outputs are written by this command).
A local cluster listens on 127.0.0.1 only: its scheduler, its workers and its
dashboard (a free port; --dashboard-address HOST:PORT to serve it elsewhere).
Writes to --out: <rig>/calibration.json, <rig>/<log>.<method>.csv,
results.parquet and results.csv (a row per rig, log and method, and per rig
its parameters) and report.html (self-contained). Each finished task is
stored under a hash of its inputs, options and the package version: a rerun
skips what is done and recomputes only what changed (--force: all). A task
that fails is an error row; the others finish; the exit status is then 1.
An output the system refuses (a full disk, a quota) stops the run: one line,
exit 2, --out as it was before it.""", """\
example:
  pendulum-mhe batch lab/rig1/rig.toml lab/rig2/rig.toml --out out/batch --methods mhe,ekf,geometric""")

_STUDY = ("a simulation study: accuracy of theta against the settings of a rig and its cameras", """\
For every combination of the --vary values and every seed, simulate a rig
(calibration trials and a held-out log), identify it, estimate theta on the
log and score it against the simulated truth. Any parameter of the preset
(alpha, ..., mu, L) or of the measurement (rate_hz, noise_mm,
gaps_per_marker, gap_max_s, marker offsets such as slider_lateral_mm,
log_duration_s, ...) may be varied. Writes the rigs to --out/rigs, then what
`batch` writes, and charts/rmse_vs_<setting>.png: theta RMSE against each
varied setting (the planning chart). Runs and resumes as `batch`.""", """\
example:
  pendulum-mhe study --preset paper --vary noise_mm=0.1,0.3,1.0 rate_hz=60,100,200 --seeds 5 --out out/study""")


def _common(p: argparse.ArgumentParser) -> None:
    from ..estimate import METHODS
    from ..horizon import DEFAULT_HORIZON

    p.add_argument("--out", type=Path, required=True, help="output folder (created; reused to resume)")
    p.add_argument("--methods", default="mhe",
                   help=f"comma-separated estimation methods, of {', '.join(METHODS)} (default mhe)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="an existing Dask scheduler, tcp://HOST:PORT (default: a local cluster)")
    where.add_argument("--workers", type=int, default=None,
                       help="local worker processes (default the number of cores; 1: in this process, no Dask)")
    p.add_argument("--dashboard-address", default=None, metavar="HOST:PORT",
                   help="where the local cluster's Dask dashboard listens (default 127.0.0.1:0: this machine "
                        "only, a free port; 0.0.0.0:8787 would serve it to the network)")
    p.add_argument("--force", action="store_true", help="recompute every task (ignore the stored results)")
    p.add_argument("--horizon", type=int, default=None,
                   help=f"MHE window, samples (default: each rig's, at least {DEFAULT_HORIZON} and one slider period "
                        "at the log's rate)")
    p.add_argument("--identify-method", choices=("shooting", "classical"), default="shooting",
                   help="identification method (default shooting)")
    p.add_argument("--no-report", action="store_true", help="no report.html and no per-log plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_commands(sub, make_parser) -> dict:
    """Add ``batch`` and ``study`` to the subparsers ``sub``; ``make_parser(name, help, description, epilog)``."""
    p = make_parser("batch", *_BATCH)
    p.add_argument("rigs", type=Path, nargs="+", metavar="RIG.toml", help="rig manifests")
    _common(p)
    p.set_defaults(func=_cmd_batch)
    q = make_parser("study", *_STUDY)
    q.add_argument("--preset", choices=("paper",), default="paper", help="parameter preset (default paper)")
    q.add_argument("--vary", nargs="+", default=[], metavar="KEY=V1,V2,...",
                   help="settings to vary and their values, e.g. noise_mm=0.1,0.3,1.0 rate_hz=60,100,200")
    q.add_argument("--seeds", type=int, default=1, help="seeds per combination (default 1)")
    _common(q)
    q.set_defaults(func=_cmd_study)
    return {"batch": p, "study": q}


def _options(args):
    from pendulum_rig import DataError

    from ._run import BatchOptions
    from ..horizon import MHEOptions

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if args.workers is not None and args.workers < 1:
        raise DataError(None, "--workers", "a positive number of worker processes", repr(args.workers))
    if args.dashboard_address is not None:
        from ._runner import dashboard_address

        dashboard_address(args.dashboard_address)     # a bad address: exit 2 before any work
    return BatchOptions(methods=methods, identify_method=args.identify_method, mhe=MHEOptions(horizon=args.horizon),
                        report=not args.no_report)


def _finish(result, say) -> int:
    say(result.summary())
    say(f"results: {result.out / 'results.parquet'} (and .csv)"
        + (f", report: {result.out / 'report.html'}" if (result.out / "report.html") in result.files else ""))
    if result.failed:
        rows = result.table[result.table["status"] == "error"]
        for _, r in rows.head(10).iterrows():
            say(f"  error: {r['rig']}{'/' + r['log'] if r['log'] else ''} {r['method']}: {r['message']}")
        if len(rows) > 10:
            say(f"  ... and {len(rows) - 10} more (results.csv)")
        import sys

        print(f"pendulum-mhe: {result.failed} of {result.tasks} tasks failed", file=sys.stderr, flush=True)
        return 1
    return 0


def _say(line: str) -> None:
    _console_say(line)


def _interrupted(out: Path, exc: KeyboardInterrupt) -> int:
    """Ctrl-C, SIGTERM or SIGHUP (:mod:`pendulum_rig.interrupt`): one line, 128 + the signal's number."""
    import sys

    from pendulum_rig.interrupt import describe, exit_status, interrupt_signal

    signum = interrupt_signal(exc)
    try:
        print(f"pendulum-mhe: {describe(signum)}; the tasks that finished are stored in {out / '.tasks'}: "
              "the same command resumes", file=sys.stderr, flush=True)
    except (OSError, ValueError):   # stderr gone (SIGHUP: the terminal closed)
        pass
    return exit_status(signum)


def _cmd_batch(args) -> int:
    from pendulum_rig.extras import require_extra

    require_extra("batch", what="pendulum-mhe batch")   # one line now, before any input is read
    from ._run import batch

    options = _options(args)
    try:
        res = batch(args.rigs, args.out, options=options, scheduler=args.scheduler, workers=args.workers,
                    force=args.force, progress=not args.quiet,
                    dashboard=args.dashboard_address or True)
    except KeyboardInterrupt as exc:   # SIGTERM and SIGHUP too (mhe.cli.main)
        return _interrupted(args.out, exc)
    return _finish(res, _say)


def _cmd_study(args) -> int:
    from pendulum_rig.extras import require_extra

    require_extra("batch", what="pendulum-mhe study")
    from ._run import study
    from ._study import parse_vary

    options = _options(args)
    vary = parse_vary(args.vary)
    try:
        res = study(args.preset, vary, args.seeds, args.out, options=options, scheduler=args.scheduler,
                    workers=args.workers, force=args.force, progress=not args.quiet,
                    dashboard=args.dashboard_address or True)
    except KeyboardInterrupt as exc:   # SIGTERM and SIGHUP too (mhe.cli.main)
        return _interrupted(args.out, exc)
    return _finish(res, _say)
