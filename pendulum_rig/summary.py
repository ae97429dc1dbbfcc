"""What ``pendulum-mhe inspect`` prints: the things a user checks first."""

from __future__ import annotations

from pathlib import Path

from .errors import DataError
from .manifest import Rig, read_rig
from .paths import input_file_problem
from .trial import Trial, read_trial

__all__ = ["describe_trial", "describe_rig", "inspect_path"]


def describe_trial(trial: Trial, *, kind: str | None = None, indent: str = "") -> str:
    """A plain-text summary: rate, duration, units, analog channels, missing frames per marker."""
    lines = [f"{indent}trial {trial.name}" + (f" ({kind})" if kind else "")
             + (f": {trial.source}" if trial.source else "")]
    n = trial.time_s.size
    lines.append(f"{indent}  frames {n} at {trial.rate_hz:g} Hz, {trial.duration_s:.3f} s "
                 f"(t = {trial.time_s[0]:.3f} .. {trial.time_s[-1]:.3f} s), positions in mm")
    if trial.analogs:
        lines.append(f"{indent}  analog channels at {trial.analog_rate_hz:g} Hz, {trial.analog_time_s.size} samples:")
        for name in trial.analogs:
            unit = trial.analog_units.get(name, "") if trial.analog_units else ""
            lines.append(f"{indent}    {name}" + (f" [{unit}]" if unit else ""))
    else:
        lines.append(f"{indent}  analog channels: none")
    lines.append(f"{indent}  markers (missing frames, gaps, longest gap):")
    summary = trial.missing_summary()
    width = max(len(m) for m in summary)
    for name, s in summary.items():
        pct = 100.0 * s["frames_missing"] / n
        lines.append(f"{indent}    {name:<{width}}  {s['frames_missing']:6d} ({pct:5.1f} %)  "
                     f"{s['n_gaps']:3d} gaps  longest {s['longest_gap_frames']} frames "
                     f"({s['longest_gap_s']:.3f} s)")
    return "\n".join(lines)


def describe_rig(rig: Rig) -> str:
    """A summary of a validated rig manifest and each of its trials."""
    lines = [f"rig {rig.name}: {rig.path}",
             f"  markers: pendulum = {rig.pendulum_marker or '-'}, slider = {rig.slider_marker}",
             "  reference: " + (f"{rig.encoder_channel} [{rig.encoder_unit}]" if rig.encoder_channel else "none"),
             f"  CSV length unit: {rig.csv_length_unit}"]
    if rig.known:
        known = ", ".join(f"{k} = {v.value:g}" + ("" if v.fixed else f" +- {v.std:g}") for k, v in rig.known.items())
        lines.append(f"  known: {known}")
    n_logs = len(rig.logs)
    lines.append(f"  trials: {len(rig.trials) - n_logs} calibration" + (f", {n_logs} logs" if n_logs else ""))
    for entry in rig.trials:
        if entry.trial is None:                       # a log read_rig(read_logs=False) did not read
            lines.append(f"  trial {entry.file.stem} ({entry.kind}): {entry.file} (not read)")
            continue
        lines.append(describe_trial(entry.trial, kind=entry.kind, indent="  "))
    return "\n".join(lines)


def inspect_path(path: str | Path, *, length_unit: str | None = None) -> str:
    """Load and validate a rig manifest (``.toml``) or one trial, and describe it."""
    path = Path(path)
    problem = input_file_problem(path)      # a FIFO or a device is named, never opened
    if problem is not None:
        raise DataError(path, "file",
                        "a rig manifest (.toml) or a trial file (C3D, tidy CSV, Vicon Nexus CSV or OpenSim TRC)"
                        if problem != "no such file" else
                        "an existing rig manifest (.toml) or trial (.c3d, .csv, .trc)", problem)
    if path.suffix.lower() == ".toml":
        return describe_rig(read_rig(path))
    return describe_trial(read_trial(path, length_unit=length_unit))
