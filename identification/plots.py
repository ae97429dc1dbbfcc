"""Plots of a joint fit: each trial's fit over its data, and the residuals.

PNG files only, written atomically; nothing is shown on screen.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pendulum_rig import Rig
from pendulum_rig.atomic import save_png

from .geometric import measured_states
from .result import Calibration

__all__ = ["plot_fit"]


def _figure(nrows: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 2.4 * nrows + 0.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def plot_fit(rig: Rig, calibration: Calibration, folder: str | Path) -> list[Path]:
    """``fit_<trial>.png`` per trial: the fitted states over the states read off
    the markers, and the marker residuals (mm) of every channel."""
    from .geometric import GeometricCalibration

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    geo = GeometricCalibration(geometry=calibration.geometry, rods=calibration.rods,
                               L_m=calibration.parameters.L, marker_sigma_mm=calibration.marker_sigma_mm)
    written = []
    for entry in rig.trials:
        name = entry.trial.name
        X = calibration.trial_states.get(name)
        if X is None:
            continue
        t = entry.trial.time_s
        meas = measured_states(entry, geo, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        g = calibration.geometry
        channels = []
        if entry.kind == "slider":
            rod = calibration.rods[name]
            channels.append(("slider (rod)", entry.trial.marker(rig.slider_marker), rod.marker(X[:, 0])))
            panels = [("x [mm]", 1000 * meas[:, 0], 1000 * X[:, 0])]
        else:
            r = X[:, 2] if entry.kind == "coupled" else np.full(t.size, calibration.parameters.L)
            if rig.pendulum_marker in entry.trial.markers:
                channels.append(("pendulum", entry.trial.markers[rig.pendulum_marker], g.pendulum_marker(X[:, 0])))
            if rig.slider_marker in entry.trial.markers:
                channels.append(("slider", entry.trial.markers[rig.slider_marker], g.slider_marker(X[:, 0], r)))
            panels = [("theta [rad]", meas[:, 0], X[:, 0])]
            if entry.kind == "coupled":
                L = calibration.parameters.L
                panels.append(("r - L [mm]", 1000 * (meas[:, 2] - L), 1000 * (X[:, 2] - L)))
        fig, axes = _figure(len(panels) + 1)
        for ax, (label, m, f) in zip(axes, panels):
            ax.plot(t, m, ".", ms=1.5, color="0.6", label="from markers")
            ax.plot(t, f, lw=0.8, color="C0", label="fit")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        ax = axes[-1]
        for k, (label, data, model) in enumerate(channels):
            res = np.linalg.norm(data - model, axis=1)
            ax.plot(t, res, lw=0.5, color=f"C{k + 1}", label=f"{label}: RMS {np.sqrt(np.nanmean(res**2)):.3f} mm")
        ax.set_ylabel("|residual| [mm]")
        ax.set_xlabel("time [s]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        axes[0].set_title(f"{name} ({entry.kind}): {calibration.method} fit")
        written.append(save_png(fig, folder / f"fit_{name}.png"))
    return written
