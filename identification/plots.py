"""The plots of identification, the one plotting module of the package.

* :func:`plot_backbone`: the frequency and damping backbones of a free decay
  with the fitted curves overlaid (:mod:`identification.backbone`,
  :mod:`identification.damping`), like the paper's Figs. 2b-c and 3b-c;
* :func:`plot_fit`: each trial's joint fit over its data, and the residuals.

PNG files only, written atomically; nothing is shown on screen.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pendulum_rig import Rig
from pendulum_rig.atomic import make_dirs, save_png
from pendulum_rig.errors import DataError

from .backbone import Backbone, _check_backbone
from .damping import CoulombDampingFit, CoulombDecayFit, LogDecrementFit, QuadraticDampingFit, SofteningFit
from .geometric import _trial_of, measured_states
from .result import Calibration

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_Fit = SofteningFit | LogDecrementFit | QuadraticDampingFit | CoulombDampingFit | CoulombDecayFit

__all__ = ["plot_backbone", "plot_fit"]


def _figure(nrows: int) -> tuple[Figure, np.ndarray]:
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

    folder = make_dirs(folder)
    geo = GeometricCalibration(geometry=calibration.geometry, rods=calibration.rods,
                               L_m=calibration.parameters.L, marker_sigma_mm=calibration.marker_sigma_mm)
    written = []
    for entry in rig.trials:
        name = _trial_of(entry).name
        X = calibration.trial_states.get(name)
        if X is None:
            continue
        t = _trial_of(entry).time_s
        meas = measured_states(entry, geo, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        g = calibration.geometry
        channels = []
        if entry.kind == "slider":
            rod = calibration.rods[name]
            channels.append(("slider (rod)", _trial_of(entry).marker(rig.slider_marker), rod.marker(X[:, 0])))
            panels = [("x [mm]", 1000 * meas[:, 0], 1000 * X[:, 0])]
        else:
            r = X[:, 2] if entry.kind == "coupled" else np.full(t.size, calibration.parameters.L)
            if rig.pendulum_marker in _trial_of(entry).markers:
                channels.append(("pendulum", _trial_of(entry).markers[rig.pendulum_marker], g.pendulum_marker(X[:, 0])))
            if rig.slider_marker in _trial_of(entry).markers:
                channels.append(("slider", _trial_of(entry).markers[rig.slider_marker], g.slider_marker(X[:, 0], r)))
            panels = [("theta [rad]", meas[:, 0], X[:, 0])]
            if entry.kind == "coupled":
                L = calibration.parameters.L
                panels.append(("r - L [mm]", 1000 * (meas[:, 2] - L), 1000 * (X[:, 2] - L)))
        fig, axes = _figure(len(panels) + 1)
        for ax, (label, m, f) in zip(axes, panels, strict=False):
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


def plot_backbone(backbone: Backbone, path: str | Path, *, title: str | None = None, fits: _Fit | Sequence[_Fit] = (),
                  amplitude_label: str = "amplitude") -> Path:
    """Frequency and damping backbones as a PNG (paper Figs. 2b-c, 3b-c).

    Left: amplitude against frequency (Hz); right: amplitude against damping
    ratio. Maxima are drawn as up-triangles, minima as down-triangles,
    Hilbert samples as a line. Fitted curves are overlaid.

    Parameters
    ----------
    backbone : Backbone
    path : str or PathLike
        The PNG to write, atomically (:func:`pendulum_rig.atomic.save_png`).
    title : str, optional
    fits : fit result or sequence of them
        :class:`SofteningFit` (frequency panel), :class:`QuadraticDampingFit`,
        :class:`CoulombDampingFit`, :class:`CoulombDecayFit` (damping panel,
        as curves) and :class:`LogDecrementFit` (damping panel, a vertical line).
    amplitude_label : str, default "amplitude"
        Axis label, e.g. ``"amplitude (rad)"``.

    Returns
    -------
    Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    bb = _check_backbone(backbone)
    path = Path(path)
    if isinstance(fits, (SofteningFit, LogDecrementFit, QuadraticDampingFit, CoulombDampingFit, CoulombDecayFit)):
        fits = (fits,)
    fits = tuple(fits)
    for f in fits:
        if not isinstance(f, (SofteningFit, LogDecrementFit, QuadraticDampingFit, CoulombDampingFit,
                              CoulombDecayFit)):
            raise DataError(None, "fits", "fit results of this module", type(f).__name__)

    fig = Figure(figsize=(10.0, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax_f, ax_z = fig.subplots(1, 2, sharey=True)
    ok = np.isfinite(bb.amplitude)
    if bb.method == "peak":
        for s, marker, label in ((1, "^", "maxima"), (-1, "v", "minima")):
            sel = ok & (bb.side == s)
            ax_f.plot(bb.frequency_hz[sel], bb.amplitude[sel], marker, ms=4, ls="none", label=label)
            ax_z.plot(bb.zeta[sel], bb.amplitude[sel], marker, ms=4, ls="none", label=label)
    else:
        ax_f.plot(bb.frequency_hz[ok], bb.amplitude[ok], ".", ms=3, label="Hilbert")
        ax_z.plot(bb.zeta[ok], bb.amplitude[ok], ".", ms=3, label="Hilbert")
    a_max = float(np.nanmax(bb.amplitude)) if ok.any() else 1.0
    a_min = float(np.nanmin(bb.amplitude[ok])) if ok.any() else 0.0
    grid = np.linspace(max(a_min * 0.9, 1e-12), a_max * 1.05, 200)
    for f in fits:
        if isinstance(f, SofteningFit):
            g0 = np.linspace(0.0, a_max * 1.05, 200)
            ax_f.plot(f.omega(g0) / (2 * math.pi), g0, "k-",
                      label=f"omega_n (1 - A^2/16): {f.frequency_hz:.4f} Hz")
            if math.isfinite(f.omega_n_free):
                ax_f.plot(f.omega_n_free * (1 - f.curvature * g0**2) / (2 * math.pi), g0, "k--", lw=0.8,
                          label=f"free: c = {f.curvature:.4f}")
        elif isinstance(f, QuadraticDampingFit):
            ax_z.plot(f.zeta(grid), grid, "k-",
                      label=f"zeta1 = {f.zeta1:.4g}, hat_delta2 = {f.hat_delta2:.4g}")
        elif isinstance(f, CoulombDampingFit):
            ax_z.plot(f.zeta(grid), grid, "k-", label=f"zeta1 = {f.zeta1:.3g}, mu = {f.mu:.4g}")
        elif isinstance(f, CoulombDecayFit):
            ax_z.plot(f.zeta(grid), grid, "k:", label=f"linear decay: mu = {f.mu:.4g}")
        elif isinstance(f, LogDecrementFit):
            ax_z.axvline(f.zeta, color="0.4", ls="--", label=f"log fit: zeta = {f.zeta:.4g}")
    ax_f.set_xlabel("frequency (Hz)")
    ax_f.set_ylabel(amplitude_label)
    ax_f.set_title("frequency backbone")
    ax_z.set_xlabel("damping ratio zeta")
    ax_z.set_title("damping backbone")
    for ax in (ax_f, ax_z):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_png(fig, path)
    return path
