"""The plots of the base package, its one plotting module: a synthetic rig's true motion.

PNG files written atomically (:func:`pendulum_rig.atomic.save_png`); nothing is
shown on screen.
"""

from __future__ import annotations

from pathlib import Path

from .atomic import make_dirs, save_png
from .params import PhysicalParameters

__all__ = ["plot_truth"]


def plot_truth(states: dict, kinds: dict, params: PhysicalParameters, plot_dir: str | Path) -> list[Path]:
    """PNG per trial of the true motion: theta(t) and the slider elongation.

    Coupled trials get the paper's Fig. 4a (angle) over Fig. 5a (slider
    elongation ``r - L``, mm); the locked decay Fig. 2a; the slider on the rod
    Fig. 3a. Files are written atomically; nothing is shown on screen.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir = Path(plot_dir)
    make_dirs(plot_dir)
    written = []
    for name, frame in states.items():
        kind = kinds[name]
        t = frame["time_s"].to_numpy()
        panels = []
        if kind in ("locked", "coupled"):
            panels.append(("theta [rad]", frame["theta_rad"].to_numpy()))
        if kind == "coupled":
            panels.append(("r - L [mm]", 1000.0 * (frame["r_m"].to_numpy() - params.L)))
        if kind == "slider":
            panels.append(("x [mm]", 1000.0 * frame["x_m"].to_numpy()))
        fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.6 * len(panels) + 0.6), sharex=True, squeeze=False)
        for ax, (label, y) in zip(axes[:, 0], panels, strict=True):
            ax.plot(t, y, lw=0.7)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("time [s]")
        axes[0, 0].set_title(f"{name} ({kind}): true motion")
        path = save_png(fig, plot_dir / f"{name}.png", dpi=110)
        plt.close(fig)
        written.append(path)
    return written
