"""The commands on a user-model rig (issue 24, step D): ``simulate --model``, ``identify``, ``inspect``.

:mod:`mhe.cli` dispatches here when ``simulate`` gets ``--model FILE.py``, or
``identify`` / ``inspect`` a manifest with a ``[model]`` table
(:func:`pendulum_rig.manifest_kind`), and ``estimate`` a user calibration
(:func:`estimate_user_rig`: :func:`mhe.estimate_user`, the built-in rig's
``--report``, ``--estimate-params``, ``--marker``, ``--continue-on-mismatch``
refused with one line).

``simulate --model`` writes, to ``--out``: ``calibration.c3d`` and ``log.c3d``
(:func:`pendulum_rig.simulate_user` from a seeded start, the markers with
Gaussian noise), a copy of the model file, ``rig.toml`` (the calibration
trial and the log) and ``truth.json`` (the parameters used, the start of each
trial, the seed, the noise). Each trial starts at rest, every coordinate at
its ``initial`` value plus a seeded uniform draw within +-:data:`START_SCALES`
of its ``scale`` (a model at rest at its initial values would not move). A
model with known inputs is refused: the inputs would need a signal of their
own, written as a trial's column, which this command does not invent.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from pendulum_rig.errors import DataError, name_list

from mhe._console import say as _print

__all__ = ["add_simulate_arguments", "simulate_user_rig", "identify_user_rig", "describe_user_rig", "estimate_user_rig",
           "START_SCALES"]

#: The seeded start of a simulated trial: each coordinate within +-10 typical sizes of its initial value
#: (the wobbler's theta +-1 rad, its spring +-10 mm: a motion well above 0.2 mm of marker noise).
START_SCALES = 10.0
#: The simulated files in ``--out`` (the model file's copy keeps its name).
_FILES = ("calibration.c3d", "log.c3d", "rig.toml", "truth.json")


def _read_params(path: Path, names: tuple[str, ...]) -> dict[str, float]:
    """``--params``: a TOML or JSON table of parameter values (a simulate's ``truth.json`` too)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        raise DataError(path, "file", "a TOML or JSON table of parameter values", str(exc).splitlines()[0]) from None
    if isinstance(data, dict) and isinstance(data.get("parameters"), dict):
        data = data["parameters"]                   # a truth.json of `simulate --model`
    if not isinstance(data, dict):
        raise DataError(path, "file", "a table of parameter values", type(data).__name__)
    out = {}
    for k, v in data.items():
        if k not in names:
            raise DataError(path, k, f"a parameter of the model ({name_list(names)})", "an unknown name")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DataError(path, k, "a finite number", repr(v))
        out[k] = float(v)
    return out


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    """``simulate``'s options of a user model: ``--model``, ``--object``, ``--calibration-s``, ``--log-s``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The ``simulate`` command's parser.
    """
    user = p.add_argument_group("a user model (--model: a calibration trial and a log of it, rig.toml, truth.json; "
                                "--params then a TOML/JSON table of its parameters; --formats, --gaps, --simulator, "
                                "--normal-force, --encoder-ratio do not apply)")
    user.add_argument("--model", type=Path, default=None, help="a user model file (.py, pendulum_rig.UserModel)")
    user.add_argument("--object", default="MODEL", help="the model's name in the file (default MODEL)")
    user.add_argument("--calibration-s", type=float, default=10.0, help="the calibration trial's length (default 10 s)")
    user.add_argument("--log-s", type=float, default=10.0, help="the log's length (default 10 s)")


def _check_simulate(args: argparse.Namespace) -> None:
    for name, value in (("--rate-hz", args.rate_hz), ("--calibration-s", args.calibration_s), ("--log-s", args.log_s)):
        if not (math.isfinite(value) and value > 0):
            raise DataError(None, name, "a positive number", repr(value))
    if not (math.isfinite(args.noise_mm) and args.noise_mm >= 0):
        raise DataError(None, "--noise-mm", "a noise std >= 0 (mm)", repr(args.noise_mm))
    if args.plot:
        raise DataError(None, "--plot", "no --plot with --model (the plots are the built-in rig's)", "--plot")


def simulate_user_rig(args: argparse.Namespace) -> int:
    """``pendulum-mhe simulate --model FILE.py --out DIR``: a calibration trial, a log, rig.toml, truth.json.

    Parameters
    ----------
    args : argparse.Namespace
        The ``simulate`` command's arguments.

    Returns
    -------
    int
        0 (errors are raised as DataError).
    """
    from pendulum_rig import load_model, simulate_user, write_user_trial
    from pendulum_rig.atomic import make_dirs, write_bytes_atomic, write_text_atomic
    from pendulum_rig.paths import check_input_file, check_output_dir, remove_on_error
    from pendulum_rig.user_manifest import user_manifest_text

    args.noise_mm = 0.2 if args.noise_mm is None else args.noise_mm
    _check_simulate(args)
    model_path = check_input_file(args.model, what="--model", expected="a model file (.py)")
    model = load_model(model_path, name=args.object)
    if model.inputs:
        raise DataError(model_path, "inputs", "a model without known inputs (simulate does not invent an input "
                        "signal: simulate_user with inputs=, then write the trials and a rig.toml yourself)",
                        name_list(i.name for i in model.inputs))
    params = dict(zip(model.parameter_names, model.guess.tolist(), strict=True))
    if args.params is not None:
        check_input_file(args.params, what="--params", expected="a parameter file (.toml or .json)")
        params.update(_read_params(Path(args.params), model.parameter_names))
    out = Path(args.out)
    copy = model_path.name
    check_output_dir(out, inputs=[args.model, args.params], files=(*_FILES, copy), what="--out")
    rng = np.random.default_rng(args.seed)
    starts = {}
    t0 = time.perf_counter()
    with remove_on_error(out):
        make_dirs(out)
        for k, (label, duration) in enumerate((("calibration", args.calibration_s), ("log", args.log_s))):
            draw = rng.uniform(-START_SCALES, START_SCALES, model.n_dof)
            x0 = model.x_initial.copy()
            x0[0::2] += draw * model.x_scale[0::2]
            t = np.arange(0.0, duration, 1.0 / args.rate_hz)
            sim = simulate_user(model, t, x0=x0, parameters=params)
            write_user_trial(sim, model, params, out / f"{label}.c3d", noise_mm=args.noise_mm, seed=args.seed + 1 + k)
            starts[label] = dict(zip(model.state_names, x0.tolist(), strict=True))
        write_bytes_atomic(out / copy, model_path.read_bytes())
        write_text_atomic(out / "rig.toml", user_manifest_text(
            name=model.name, model_file=copy, model_object=args.object,
            trials=[("calibration.c3d", "calibration"), ("log.c3d", "log")]))
        truth = {"model": model.name, "model_file": copy, "parameters": params, "x0": starts, "seed": args.seed,
                 "noise_mm": args.noise_mm, "rate_hz": args.rate_hz,
                 "command": "pendulum-mhe " + " ".join(shlex.quote(a) for a in args.argv)}
        write_text_atomic(out / "truth.json", json.dumps(truth, indent=2) + "\n")
    if not args.quiet:
        _print(f"wrote {len(_FILES) + 1} files to {out} in {time.perf_counter() - t0:.1f} s: "
               f"{', '.join(_FILES)}, {copy}")
        _print("  truth: " + ", ".join(f"{k} = {v:.6g}" for k, v in params.items()))
    return 0


def _rig_only_options(args: argparse.Namespace) -> None:
    """The built-in rig's identify options a user-model rig does not take: refused when not at their defaults."""
    given = [("--method", args.method, "shooting"), ("--hessian", args.hessian, "gauss-newton"),
             ("--solver", args.solver, "gauss-newton"), ("--plots", args.plots, None)]
    for name, value, default in given:
        if value != default:
            raise DataError(None, name, f"{name} left out on a user-model rig (the joint fit of its model "
                            "is its one method)", repr(str(value)))


def identify_user_rig(args: argparse.Namespace, progress: bool | None) -> int:
    """``pendulum-mhe identify RIG.toml --out cal.json`` on a user-model rig.

    Parameters
    ----------
    args : argparse.Namespace
        The ``identify`` command's arguments.
    progress : bool or None
        :data:`pendulum_rig.progress.ProgressOption` of the fit.

    Returns
    -------
    int
        0, or 3 when the fit failed (one line with its status; nothing written).
    """
    from identification import UserCalibration, UserFitOptions, fit_user, user_process_noise, user_trials
    from pendulum_rig import read_user_rig
    from pendulum_rig.paths import check_output_file, remove_on_error

    _rig_only_options(args)
    check_output_file(args.out, suffixes=(".json",), inputs=[args.rig], what="--out")
    rig = read_user_rig(args.rig)
    check_output_file(args.out, suffixes=(".json",), what="--out",
                      inputs=[args.rig, rig.model_file, *(t.file for t in rig.trials)])
    trials = user_trials(rig)
    if not trials:
        raise DataError(rig.path, "[[trial]]", "at least one calibration trial (kind = \"calibration\")",
                        f"only {len(rig.logs)} log(s)")
    options = UserFitOptions(substeps="auto" if args.substeps is None else args.substeps)
    fit = fit_user(rig.model, trials, options=options, progress=progress)
    if not fit.status.success:
        print(f"pendulum-mhe: error: the fit of {rig.model.name} failed: {fit.status.message}; no calibration written",
              file=sys.stderr, flush=True)
        return 3
    cal = UserCalibration.from_fit(fit, rig, eps=options.eps_schedule[-1])
    if not rig.model.inputs:        # (the estimators take no known inputs yet: no level to choose for them)
        cal = user_process_noise(cal, rig, progress=progress)
    with remove_on_error(args.out):
        path = cal.write_json(args.out)
    if not args.quiet:
        _print(fit.to_frame().to_string(float_format=lambda v: f"{v:.6g}"))
        for w in fit.warnings:
            _print(f"warning: {w}")
        sigma = np.array(list(fit.marker_sigma_mm.values()))
        _print(f"fit_user: {fit.status}, {fit.iterations} iterations, {fit.wall_s:.1f} s, marker noise "
               f"{np.median(sigma):.3f} mm (median of {sigma.size} coordinates)")
        if cal.process_q is None:
            _print("process noise: none chosen (a model with known inputs: estimation of it is the next step)")
        else:
            _print("process noise (" + cal.process_q_rule + "): " + ", ".join(
                f"q_{c.name} = {cal.process_q[c.name]:.3g} {c.unit} s^-1.5" for c in rig.model.state_coordinates))
        _print(f"wrote {path}")
    return 0


def describe_user_rig(path: str | Path) -> str:
    """What ``pendulum-mhe inspect`` prints for a user-model rig: its model and its trials.

    Parameters
    ----------
    path : str or Path
        The manifest.

    Returns
    -------
    str
    """
    from pendulum_rig import read_user_rig
    from pendulum_rig.summary import describe_trial

    rig = read_user_rig(path)
    m = rig.model
    lines = [f"user-model rig {rig.name}: {rig.path}", f"  model {m.name!r}: {rig.model_file} ({rig.model_object})",
             "  coordinates (state order):"]
    lines += [f"    {c.name} [{c.unit}]" + (" rigid" if c.rigid else "") + f", initial {c.initial:g}, "
              f"scale {c.scale:g}" for c in m.state_coordinates]
    lines.append("  parameters (guess, bounds, fitted):")
    width = max(len(p.name) for p in m.parameters) if m.parameters else 0
    lines += [f"    {p.name:<{width}}  {p.guess:<10.6g} [{p.bounds[0]:g}, {p.bounds[1]:g}] {p.unit}"
              + ("" if p.fitted else "  (fixed)") for p in m.parameters]
    lines.append(f"  markers: {', '.join(m.markers)}")
    lines.append("  inputs: " + (", ".join(f"{i.name} [{i.unit}]" for i in m.inputs) if m.inputs else "none"))
    n_logs = len(rig.logs)
    lines.append(f"  trials: {len(rig.calibration_trials)} calibration, {n_logs} log{'' if n_logs == 1 else 's'}")
    for e in rig.trials:
        lines.append(describe_trial(e.trial.with_markers(m.markers), kind=e.kind, indent="  "))
        if e.inputs:
            mapped = (f"{k} <- {v} (x {e.input_scale[k]:g})" for k, v in e.inputs.items())
            lines.append("    inputs: " + ", ".join(mapped))
    return "\n".join(lines)


def _user_calibration_file(path: Path | None) -> bool:
    """Whether a JSON file says ``"kind": "user"`` (read only when small: the reader checks it fully)."""
    if path is None or not Path(path).is_file() or Path(path).stat().st_size > 16 * 2**20:
        return False
    try:
        d: Any = json.loads(Path(path).read_bytes().decode("utf-8-sig"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        return False
    return isinstance(d, dict) and d.get("kind") == "user"


#: ``estimate``'s options of the built-in rig only, and their defaults: refused on a user model when given.
_RIG_ESTIMATE_OPTIONS = (("--report", "report", None), ("--estimate-params", "estimate_params", ""),
                         ("--marker", "marker", None), ("--continue-on-mismatch", "continue_on_mismatch", False))


def _user_estimate_kind(args: argparse.Namespace) -> bool:
    """Whether ``estimate`` is on a user model; a user rig with a built-in calibration refused in one line."""
    from pendulum_rig import manifest_kind

    user_cal = _user_calibration_file(args.calibration)
    user_rig = args.rig is not None and Path(args.rig).is_file() and manifest_kind(args.rig) == "user"
    if user_rig and not user_cal:
        raise DataError(args.calibration, "kind", "a user model's calibration (`pendulum-mhe identify` on the "
                        "user-model rig) for a user-model rig", "a calibration of the built-in rig")
    if user_cal and args.rig is not None and not user_rig:
        raise DataError(args.rig, "[model]", "a user-model rig's manifest for a user calibration",
                        "a built-in rig's manifest")
    return user_cal


def _check_user_estimate(args: argparse.Namespace) -> None:
    from mhe.user_estimate import USER_METHODS

    for name, attr, default in _RIG_ESTIMATE_OPTIONS:
        if getattr(args, attr) != default:
            raise DataError(None, name, f"{name} left out on a user model (it is the built-in rig's)",
                            repr(getattr(args, attr)))
    if args.method not in USER_METHODS:
        raise DataError(None, "--method", f"one of {', '.join(USER_METHODS)} on a user model", repr(args.method))
    if Path(args.out).suffix.lower() != ".csv":
        raise DataError(args.out, "suffix", "'.csv' (a user model's estimate.csv)", repr(Path(args.out).suffix))


def estimate_user_rig(args: argparse.Namespace, progress: bool | None) -> int | None:
    """``pendulum-mhe estimate LOG --calibration user_cal.json [--rig RIG.toml] --out estimate.csv``.

    Parameters
    ----------
    args : argparse.Namespace
        The ``estimate`` command's arguments.
    progress : bool or None
        :data:`pendulum_rig.progress.ProgressOption` of the estimator.

    Returns
    -------
    int or None
        None when the calibration is not a user model's (the built-in rig's command goes on); 0, or 3
        when the estimator failed (one line; nothing written).
    """
    from mhe import MHEOptions, WindowOptions
    from mhe.user_estimate import estimate_user, write_user_estimate
    from pendulum_rig import read_user_rig
    from pendulum_rig.errors import EstimationError
    from pendulum_rig.paths import check_output_file, remove_on_error

    if not _user_estimate_kind(args):
        return None
    _check_user_estimate(args)
    rig = read_user_rig(args.rig) if args.rig is not None else None
    inputs = [args.trial, args.calibration, args.rig, *((rig.model_file, *(t.file for t in rig.trials)) if rig else ())]
    check_output_file(args.out, suffixes=(".csv",), inputs=inputs, what="--out")
    options = MHEOptions(horizon=args.horizon, window=WindowOptions(solver=args.solver, loss=args.loss),
                         engine=args.engine)
    t0 = time.perf_counter()
    with remove_on_error(args.out):
        try:
            res = estimate_user(args.trial, args.calibration, method=args.method, rig=rig, options=options,
                                progress=progress)
        except EstimationError as exc:
            print(f"pendulum-mhe: error: {str(exc).splitlines()[0]}; nothing written to {args.out}",
                  file=sys.stderr, flush=True)
            return 3
        path = write_user_estimate(res, args.out)
    if not args.quiet:
        _print(f"{args.method} on {args.trial} ({res.time_s.size} frames), model {res.info['model']}: "
               f"{time.perf_counter() - t0:.2f} s")
        _print(f"wrote {path}")
    return 0
