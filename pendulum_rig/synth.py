"""Synthetic rigs with known parameters: the ``pendulum-mhe simulate`` job.

One call of :func:`simulate_rig` writes, into an output folder, every trial kind
a calibration needs (a locked-pendulum decay, the slider decaying on the
horizontal rod, coupled decays) as motion-capture files (C3D and/or tidy CSV,
millimetres, Vicon-like lab frame, Gaussian marker noise, dropout gaps, an
encoder channel), together with

* ``rig.toml``: the rig manifest listing the calibration trials (held-out
  trials are written but not listed: they are for estimation), the C3D ones
  when C3D is written, else the CSV ones; with both formats the CSV trials
  are listed in ``rig_csv.toml`` (:func:`manifest_name`, whatever the order);
* ``truth/<trial>_states.csv.gz``: the true states at every frame;
* ``truth.json``: physical and nondimensional parameters, geometry, noise,
  initial conditions, gap positions, the command that made it. It is written
  last, so a folder without it is an interrupted run.

The true motion comes from the non-smooth simulator
(:mod:`pendulum_rig.nonsmooth`, true stick-slip) by default, or from the smooth
CasADi model (``simulator="smooth"``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from typing import Any, Literal, cast
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ._textcells import exact_texts
from .atomic import atomic_file, make_dirs, write_text_atomic
from .errors import DataError
from .geometry import Geometry, RodGeometry
from .manifest import manifest_text
from .model import ModelOptions, build_model
from .params import PhysicalParameters
from .progress import ProgressOption, check_progress, line_sink
from .nonsmooth import simulate_nonsmooth
from .trc import write_trc
from .trial import Trial, write_c3d, write_csv

#: The formats :func:`simulate_rig` writes, in the order that picks ``rig.toml``'s (:func:`manifest_name`).
FORMATS = ("c3d", "csv", "trc")
_WRITERS = {"c3d": write_c3d, "csv": write_csv, "trc": write_trc}


log = logging.getLogger(__name__)

__all__ = ["TrialSpec", "SynthOptions", "SyntheticRig", "simulate_rig", "default_trials",
           "manifest_name", "output_files"]


@dataclass(frozen=True)
class TrialSpec:
    """One synthetic trial.

    Attributes
    ----------
    name : str
        File stem.
    kind : {"locked", "slider", "coupled"}
    duration_s : float
    theta0_rad : float
        Initial angle (locked and coupled), released from rest.
    r0_offset_mm : float
        Coupled: initial slider position relative to its equilibrium ``L``.
        Slider: initial displacement on the rod.
    in_manifest : bool
        Listed in ``rig.toml`` (a calibration trial) or held out.
    """

    name: str
    kind: str
    duration_s: float
    theta0_rad: float = 0.0
    r0_offset_mm: float = 0.0
    in_manifest: bool = True

    def __post_init__(self) -> None:
        if self.kind not in ("locked", "slider", "coupled"):
            raise DataError(None, f"trial {self.name!r} kind", "locked | slider | coupled", repr(self.kind))
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise DataError(None, f"trial {self.name!r} duration_s", "a positive duration", repr(self.duration_s))


def default_trials() -> tuple[TrialSpec, ...]:
    """The preset's trials: about 185 s of data in all.

    The slider decay is short because Coulomb friction stops it within about
    3 s (paper Fig. 3a: the decay is nearly linear); the coupled decay starts
    with the slider displaced so its own mode is excited (paper Fig. 5).
    """
    return (
        TrialSpec("locked_decay", "locked", 60.0, theta0_rad=0.5),
        TrialSpec("slider_decay", "slider", 5.0, r0_offset_mm=15.0),
        TrialSpec("coupled_decay", "coupled", 60.0, theta0_rad=0.5, r0_offset_mm=6.0),
        TrialSpec("coupled_holdout", "coupled", 60.0, theta0_rad=-0.4, r0_offset_mm=0.0, in_manifest=False),
    )


@dataclass(frozen=True)
class SynthOptions:
    """How the synthetic rig is recorded.

    Attributes
    ----------
    rate_hz : float
        Marker frame rate.
    noise_mm : float
        Standard deviation of the marker noise per coordinate, mm.
    gaps_per_marker : int
        Dropout gaps per marker per trial.
    gap_s : (float, float)
        Range of gap lengths, s.
    seed : int
        Seed of every random draw.
    formats : tuple of {"c3d", "csv", "trc"}
    geometry : Geometry
        Swing plane, pivot and marker offsets. The default follows the
        identification's convention: the pivot is the point of the rotation
        axis in the pendulum marker's plane (out-of-plane offset 0), since
        markers alone cannot place it anywhere else along the axis.
    rod : RodGeometry
        The horizontal rod of the slider trials.
    encoder_ratio : int
        Encoder (analog) samples per marker frame.
    encoder_counts : int
        Encoder counts per revolution (quantisation); 0 for an exact angle.
    encoder_sign : {1, -1}
        The encoder reads ``encoder_sign * theta + encoder_offset_rad``, with
        ``theta`` in this geometry's convention (positive towards ``u``): an
        encoder mounted the other way round, with its zero off the vertical.
    encoder_offset_rad : float
    simulator : {"nonsmooth", "smooth"}
        The non-smooth simulator (true stick-slip, :mod:`pendulum_rig.nonsmooth`)
        or the smooth CasADi model. ``"reference"``, its former name, is read
        as ``"nonsmooth"``.
    model : ModelOptions
        Friction form (and smoothing, for ``simulator="smooth"``).
    trials : tuple of TrialSpec
    markers : (str, str)
        Names of the pendulum and slider markers.
    encoder_channel : str
    """

    rate_hz: float = 100.0
    noise_mm: float = 0.15
    gaps_per_marker: int = 3
    gap_s: tuple[float, float] = (0.05, 0.4)
    seed: int = 0
    formats: tuple[str, ...] = ("c3d", "csv")
    geometry: Geometry = field(default_factory=lambda: Geometry(
        pivot_mm=(412.0, -233.0, 1187.0), yaw_rad=0.6, pendulum_along_mm=450.0,
        pendulum_out_of_plane_mm=0.0, slider_lateral_mm=18.0, slider_out_of_plane_mm=9.0))
    rod: RodGeometry = field(default_factory=lambda: RodGeometry(origin_mm=(650.0, 120.0, 880.0), yaw_rad=-0.3))
    encoder_ratio: int = 2
    encoder_counts: int = 65536
    encoder_sign: int = 1
    encoder_offset_rad: float = 0.0
    simulator: Literal["nonsmooth", "smooth"] = "nonsmooth"
    model: ModelOptions = ModelOptions()
    trials: tuple[TrialSpec, ...] = field(default_factory=default_trials)
    markers: tuple[str, str] = ("PEND", "SLIDER")
    encoder_channel: str = "ENCODER"

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise DataError(None, "rate_hz", "a positive frame rate", repr(self.rate_hz))
        if not (self.noise_mm >= 0 and math.isfinite(self.noise_mm)):
            raise DataError(None, "noise_mm", "a non-negative noise level (mm)", repr(self.noise_mm))
        if self.gaps_per_marker < 0:
            raise DataError(None, "gaps_per_marker", "a non-negative count", repr(self.gaps_per_marker))
        lo, hi = self.gap_s
        if not 0 < lo <= hi:
            raise DataError(None, "gap_s", "0 < shortest <= longest gap (s)", repr(self.gap_s))
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats or len(set(self.formats)) != len(self.formats):
            raise DataError(None, "formats", "one or more of c3d, csv, trc, each once", repr(self.formats))
        if cast(str, self.simulator) == "reference":              # the former name (scripts, shell histories)
            object.__setattr__(self, "simulator", "nonsmooth")
        if self.simulator not in ("nonsmooth", "smooth"):
            raise DataError(None, "simulator", "nonsmooth | smooth", repr(self.simulator))
        if not isinstance(self.encoder_ratio, int) or self.encoder_ratio < 1:
            raise DataError(None, "encoder_ratio", "a positive integer", repr(self.encoder_ratio))
        if self.encoder_sign not in (1, -1):
            raise DataError(None, "encoder_sign", "1 or -1", repr(self.encoder_sign))
        if not math.isfinite(self.encoder_offset_rad):
            raise DataError(None, "encoder_offset_rad", "a finite angle (rad)", repr(self.encoder_offset_rad))
        if self.encoder_counts < 0:
            raise DataError(None, "encoder_counts", "a non-negative count per revolution", repr(self.encoder_counts))
        names = [t.name for t in self.trials]
        if len(set(names)) != len(names) or not names:
            raise DataError(None, "trials", "one or more trials with distinct names", repr(names))
        if not any(t.in_manifest for t in self.trials):
            raise DataError(None, "trials", "at least one calibration trial (in_manifest)", "none")


@dataclass(frozen=True)
class SyntheticRig:
    """What :func:`simulate_rig` wrote."""

    out_dir: Path
    manifest: Path
    truth: Path
    files: tuple[Path, ...]
    states: dict[str, Any]  # trial name -> DataFrame of the true states


def _true_states(spec: TrialSpec, phys: PhysicalParameters, time_s: np.ndarray, opts: SynthOptions) -> pd.DataFrame:
    L = phys.L
    if spec.kind == "coupled":
        x0 = [spec.theta0_rad, 0.0, L + spec.r0_offset_mm / 1000.0, 0.0]
    elif spec.kind == "locked":
        x0 = [spec.theta0_rad, 0.0]
    else:
        x0 = [spec.r0_offset_mm / 1000.0, 0.0]
    model = build_model(spec.kind, opts.model)
    if opts.simulator == "nonsmooth":
        res = simulate_nonsmooth(spec.kind, x0, phys, time_s, normal_force=opts.model.normal_force)
        X = res.states
    else:
        X = model.simulate(x0, phys, time_s, substeps=8)
    frame = pd.DataFrame(X, columns=list(model.state_names))
    frame.insert(0, "time_s", time_s)
    if spec.kind == "locked":  # the clamped slider, for the markers and the plots
        frame["r_m"] = L
    return frame


def _gaps(rng: np.random.Generator, n_frames: int, opts: SynthOptions) -> list[tuple[int, int]]:
    """Frame ranges ``[start, stop)`` of dropouts, kept off the first and last second."""
    margin = int(round(opts.rate_hz))
    out = []
    for _ in range(opts.gaps_per_marker):
        length = int(round(rng.uniform(*opts.gap_s) * opts.rate_hz))
        lo, hi = margin, n_frames - margin - length
        if length < 1 or hi <= lo:
            continue
        start = int(rng.integers(lo, hi))
        out.append((start, start + length))
    return sorted(out)


def _record(spec: TrialSpec, states: pd.DataFrame, rng: np.random.Generator, opts: SynthOptions,
            phys: PhysicalParameters) -> tuple[Trial, dict[str, Any]]:
    t = states["time_s"].to_numpy()
    n = t.size
    pend_name, slider_name = opts.markers
    clean = {}
    if spec.kind == "slider":
        clean[slider_name] = opts.rod.marker(states["x_m"].to_numpy())
    else:
        th = states["theta_rad"].to_numpy()
        clean[pend_name] = opts.geometry.pendulum_marker(th)
        clean[slider_name] = opts.geometry.slider_marker(th, states["r_m"].to_numpy())
    markers, gaps = {}, {}
    for name, pos in clean.items():
        noisy = pos + rng.normal(0.0, opts.noise_mm, size=pos.shape) if opts.noise_mm > 0 else pos.copy()
        gaps[name] = _gaps(rng, n, opts)
        for a, b in gaps[name]:
            noisy[a:b] = np.nan
        markers[name] = noisy
    analogs, analog_t, analog_rate, units = {}, np.zeros(0), None, {}
    if spec.kind != "slider":
        # The encoder runs at an integer multiple of the frame rate (a C3D
        # requirement); between frames the true angle is interpolated with the
        # frames' velocities (cubic Hermite), far below the quantisation step.
        ratio = opts.encoder_ratio
        analog_rate = opts.rate_hz * ratio
        analog_t = t[0] + np.arange(n * ratio) / analog_rate  # C3D: ratio samples per frame
        from scipy.interpolate import CubicHermiteSpline
        theta = CubicHermiteSpline(t, states["theta_rad"].to_numpy(), states["theta_dot_rad_s"].to_numpy())(analog_t)
        theta = opts.encoder_sign * theta + opts.encoder_offset_rad
        if opts.encoder_counts:
            step = 2 * math.pi / opts.encoder_counts
            theta = np.round(theta / step) * step
        analogs[opts.encoder_channel] = theta
        units[opts.encoder_channel] = "rad"
    trial = Trial(time_s=t, markers=markers, analog_time_s=analog_t, analogs=analogs, rate_hz=opts.rate_hz,
                  analog_rate_hz=analog_rate, analog_units=units, source=None, name=spec.name)
    gap_s = {m: [[float(t[a]), float(t[b - 1])] for a, b in g] for m, g in gaps.items()}
    return trial, gap_s


def simulate_rig(params: PhysicalParameters, out_dir: str | Path, *, options: SynthOptions = SynthOptions(),
                 preset: str | None = None, command: str | None = None, plot: bool = False,
                 progress: ProgressOption = None) -> SyntheticRig:
    """Simulate and write a synthetic rig with known parameters.

    Parameters
    ----------
    params : PhysicalParameters
        The truth.
    out_dir : str or Path
        Output folder (created; an existing folder is reused: the files of the
        same names are replaced, atomically, and other files are left).
    options : SynthOptions, keyword-only
    preset : str, optional
        Name of the preset the parameters came from (recorded in ``truth.json``).
    command : str, optional
        The command line that made the rig (recorded).
    plot : bool
        Also write ``plots/<trial>.png`` (paper Figs. 2a-5a: theta and the slider elongation).
    progress : callable(str), bool or None, default None
        One line per trial, to logging (``pendulum_rig.synth``, INFO) and to a callable;
        ``False`` is silent (:data:`pendulum_rig.progress.ProgressOption`).

    Returns
    -------
    SyntheticRig
    """
    if not isinstance(params, PhysicalParameters):
        raise DataError(None, "params", "PhysicalParameters", type(params).__name__)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(out, "out_dir", "a folder (created if missing, reused if it exists)", "an existing file")
    make_dirs(out / "truth")
    say = line_sink(check_progress(progress), log)
    files, states_all, trial_info, manifest_trials = _simulate_trials(params, out, options, say)
    manifests = _write_manifests(params, out, options, preset, manifest_trials)
    files += manifests.values()
    if plot:
        from .plots import plot_truth

        files += plot_truth(states_all, {t["name"]: t["kind"] for t in trial_info}, params, out / "plots")

    truth = _truth(params, options, preset, command, manifests, trial_info)
    truth_path = out / "truth.json"
    write_text_atomic(truth_path, json.dumps(truth, indent=2) + "\n")
    files.append(truth_path)
    return SyntheticRig(out_dir=out, manifest=out / "rig.toml", truth=truth_path,
                        files=tuple(files), states=states_all)


def _simulate_trials(
    params: PhysicalParameters, out: Path, options: SynthOptions, say: Callable[[str], None]
) -> tuple[list[Path], dict[str, pd.DataFrame], list[dict[str, Any]], dict[str, list[tuple[str, str]]]]:
    """Simulate, record and write every trial: the files, the true states, truth.json's entries, the manifests'."""
    seeds = np.random.SeedSequence(options.seed).spawn(len(options.trials))
    files: list[Path] = []
    states_all: dict[str, pd.DataFrame] = {}
    trial_info: list[dict[str, Any]] = []
    manifest_trials: dict[str, list[tuple[str, str]]] = {f: [] for f in options.formats}
    for spec, seed in zip(options.trials, seeds, strict=True):
        n = int(math.floor(spec.duration_s * options.rate_hz + 1e-9)) + 1
        time_s = np.arange(n) / options.rate_hz
        states = _true_states(spec, params, time_s, options)
        trial, gaps = _record(spec, states, np.random.default_rng(seed), options, params)
        for fmt in options.formats:
            path = out / f"{spec.name}.{fmt}"
            _WRITERS[fmt](trial, path)
            files.append(path)
            if spec.in_manifest:
                manifest_trials[fmt].append((path.name, spec.kind))
        states_path = out / "truth" / f"{spec.name}_states.csv.gz"
        write_states(states, states_path)
        files.append(states_path)
        states_all[spec.name] = states
        trial_info.append({
            "name": spec.name, "kind": spec.kind, "in_manifest": spec.in_manifest,
            "files": {fmt: f"{spec.name}.{fmt}" for fmt in options.formats},
            "states": f"truth/{spec.name}_states.csv.gz", "duration_s": float(time_s[-1]),
            "frames": int(n), "initial": _initial(spec, params), "gaps_s": gaps,
        })
        say(f"simulated {spec.name} ({spec.kind}, {time_s[-1]:.1f} s, {n} frames)")
    return files, states_all, trial_info, manifest_trials


def _write_manifests(
    params: PhysicalParameters, out: Path, options: SynthOptions, preset: str | None,
    manifest_trials: dict[str, list[tuple[str, str]]],
) -> dict[str, Path]:
    """Write one manifest per file format, listing its trials; their paths by format."""
    pend_name, slider_name = options.markers
    manifests = {}
    for fmt in dict.fromkeys(options.formats):
        name = manifest_name(fmt, options.formats)
        text = manifest_text(name="synthetic-" + (preset or "rig"), pendulum_marker=pend_name,
                             slider_marker=slider_name,
                             # a TRC holds markers only: its manifest names no encoder channel
                             encoder_channel=options.encoder_channel if fmt != "trc" else None,
                             encoder_unit="rad", csv_length_unit="mm" if fmt == "csv" else None,
                             known={"g": params.g}, trials=manifest_trials[fmt])
        write_text_atomic(out / name, text)
        manifests[fmt] = out / name
    return manifests


def _truth(
    params: PhysicalParameters, options: SynthOptions, preset: str | None, command: str | None,
    manifests: dict[str, Path], trial_info: list[dict[str, Any]],
) -> dict[str, Any]:
    """The contents of truth.json: the parameters, the model, the recording's options, the files."""
    pend_name, slider_name = options.markers
    nd = params.to_nondimensional()
    return {
        "preset": preset, "command": command,
        "physical": params.to_dict(), "nondimensional": nd.to_dict(), "derived": nd.derived(),
        "It": params.It, "g": params.g,
        "model": {"normal_force": options.model.normal_force, "simulator": options.simulator,
                  "smoothing": options.model.smoothing, "eps": options.model.eps},
        "geometry": options.geometry.to_dict(), "rod": options.rod.to_dict(),
        "markers": {"pendulum": pend_name, "slider": slider_name},
        "encoder": {"channel": options.encoder_channel, "unit": "rad",
                    "rate_hz": options.rate_hz * options.encoder_ratio, "counts_per_rev": options.encoder_counts,
                    "sign": options.encoder_sign, "offset_rad": options.encoder_offset_rad},
        "noise": {"marker_sigma_mm": options.noise_mm}, "rate_hz": options.rate_hz, "seed": options.seed,
        "gaps_per_marker": options.gaps_per_marker, "gap_s": list(options.gap_s),
        "manifests": {fmt: p.name for fmt, p in manifests.items()},
        "trials": trial_info,
    }


def write_states(states: pd.DataFrame, path: str | Path) -> Path:
    """Write a trial's true states as a gzip-compressed CSV (``truth/<trial>_states.csv.gz``), atomically.

    Parameters
    ----------
    states : pandas.DataFrame
        One row per frame (time in s, angles in rad, lengths in m).
    path : str or Path
        The ``.csv.gz`` file; its directory must exist.
    """
    if "time_s" in states:   # the times exactly, as every writer (_textcells.exact_texts)
        states = states.assign(time_s=exact_texts(states["time_s"].to_numpy(dtype=float)))
    with atomic_file(path) as f:
        states.to_csv(f, mode="wb", index=False, float_format="%.10g", compression="gzip")
    return Path(path)


def manifest_name(fmt: str, formats: tuple[str, ...]) -> str:
    """The manifest file that lists the trials of format `fmt`, whatever the order of `formats`.

    ``rig.toml`` lists the trials of the first of C3D, CSV, TRC that is
    written; each other format's trials are in ``rig_<format>.toml``
    (``rig_csv.toml``, ``rig_trc.toml``). So ``--formats csv,c3d`` and
    ``--formats c3d,csv`` write the same files.
    """
    if fmt not in FORMATS:
        raise DataError(None, "formats", "c3d, csv or trc", repr(fmt))
    first = next(f for f in FORMATS if f in formats or f == fmt)
    return "rig.toml" if fmt == first else f"rig_{fmt}.toml"


def output_files(options: SynthOptions, *, plot: bool = False) -> list[str]:
    """The files :func:`simulate_rig` writes, relative to its folder (for checks before it runs)."""
    files = ["truth.json"] + sorted({manifest_name(f, options.formats) for f in options.formats})
    for spec in options.trials:
        files += [f"{spec.name}.{fmt}" for fmt in dict.fromkeys(options.formats)]
        files.append(f"truth/{spec.name}_states.csv.gz")
        if plot:
            files.append(f"plots/{spec.name}.png")
    return files


def _initial(spec: TrialSpec, phys: PhysicalParameters) -> dict[str, Any]:
    if spec.kind == "slider":
        return {"x_m": spec.r0_offset_mm / 1000.0, "x_dot_m_s": 0.0}
    out = {"theta_rad": spec.theta0_rad, "theta_dot_rad_s": 0.0}
    if spec.kind == "coupled":
        out.update({"r_m": phys.L + spec.r0_offset_mm / 1000.0, "r_dot_m_s": 0.0})
    return out
