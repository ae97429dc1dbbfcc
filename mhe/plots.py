"""The plots of the mhe package: the paper's accuracy figures (Figs. 6a, 7a, 8 and 9).

:func:`plot_accuracy` draws, from the inputs and the :class:`~mhe.report.AccuracyReport`
of :func:`mhe.accuracy_report`, each estimate over the reference angle, the
error over time and paper Eq. (12) at each extremum, as PNG files written
atomically (:func:`pendulum_rig.atomic.save_png`). Matplotlib is imported
only when a figure is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike
import pandas as pd

from pendulum_rig.atomic import make_dirs, save_png
from pendulum_rig.errors import DataError

from ._reference_signal import check_inputs
from .report import AccuracyReport, _fmt

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_accuracy"]


def _figure(nrows: int, height: float = 2.6) -> tuple[Figure, np.ndarray]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, height * nrows + 0.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, squeeze=False)[:, 0]
    return fig, axes


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges [a, b) where `mask` is true."""
    m = np.r_[False, mask.astype(bool), False]
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _shade(ax: Axes, t: np.ndarray, gap: np.ndarray, skip_end: float | None, *, label: bool) -> None:
    dt = float(np.median(np.diff(t)))
    for k, (a, b) in enumerate(_runs(gap)):
        ax.axvspan(t[a] - dt / 2, t[b - 1] + dt / 2, color="tab:red", alpha=0.12, lw=0,
                   label="slider marker missing" if (label and k == 0) else None)
    if skip_end is not None:
        ax.axvspan(t[0], skip_end, color="0.6", alpha=0.2, lw=0, label="skipped" if label else None)


def plot_accuracy(time_s: ArrayLike, reference_theta_rad: ArrayLike, estimates: Mapping[str, Mapping[str, Any]],
                  report: AccuracyReport, folder: str | Path, *, gap_mask: ArrayLike | None = None) -> list[Path]:
    """The paper's accuracy figures, as PNG files written atomically.

    Parameters
    ----------
    time_s, reference_theta_rad, estimates, gap_mask
        As given to :func:`accuracy_report` (same shapes and units).
    report : AccuracyReport
        The report of those inputs (its methods must be the keys of
        `estimates`); gives the per-cycle errors and the skipped transient.
    folder : str or Path
        Output folder; created if missing.

    Returns
    -------
    list of Path
        ``estimate_over_reference.png`` (paper Figs. 6a, 7a, 8: each estimate
        over the reference, whole record and a zoom of three dominant periods
        around the longest dropout, or at the start), ``error.png``
        (``estimate - reference`` per method, with ``+-2 theta_std`` when
        given) and ``error_per_cycle.png`` (paper Fig. 9: Eq. 12 at each
        minimal and maximal amplitude vs cycle number). Dropout gaps are
        shaded red, a skipped transient grey. Angles in degrees.
    """
    t, ref, est, gap = check_inputs(time_s, reference_theta_rad, estimates, gap_mask)
    names = [m.method for m in report.methods]
    if names != list(est):
        raise DataError(None, "report", f"the report of these estimates ({list(est)})", f"methods {names}")
    folder = make_dirs(folder)
    skip_end = t[0] + report.skip_s if report.skip_s > 0 else None
    colors = [f"C{k + 1}" for k in range(len(est))]
    return [
        save_png(_over_reference(t, ref, est, report, gap, skip_end, colors), folder / "estimate_over_reference.png"),
        save_png(_errors(t, ref, est, report, gap, skip_end, colors), folder / "error.png"),
        save_png(_per_cycle(est, report, colors), folder / "error_per_cycle.png"),
    ]


def _zoom(t: np.ndarray, gap: np.ndarray, report: AccuracyReport, skip_end: float | None) -> tuple[float, float]:
    """The zoom's time range: three dominant periods around the longest dropout, or at the start."""
    period = report.period_s if math.isfinite(report.period_s) else 0.1 * (t[-1] - t[0])
    runs = _runs(gap)
    if runs:
        a, b = max(runs, key=lambda r: r[1] - r[0])
        centre = 0.5 * (t[a] + t[b - 1])
    else:
        centre = (skip_end if skip_end is not None else t[0]) + 1.5 * period
    lo = max(t[0], centre - 1.5 * period)
    hi = min(t[-1], lo + 3.0 * period)
    lo = max(t[0], hi - 3.0 * period)
    return lo, hi


def _over_reference(t: np.ndarray, ref: np.ndarray, est: Mapping[str, Mapping[str, Any]], report: AccuracyReport,
                    gap: np.ndarray, skip_end: float | None, colors: list[str]) -> Figure:
    """The figure of each estimate over the reference: the whole record and a zoom (paper Figs. 6a, 7a, 8)."""
    deg = math.degrees(1.0)
    fig, (ax_all, ax_zoom) = _figure(2)
    lo, hi = _zoom(t, gap, report, skip_end)
    for ax in (ax_all, ax_zoom):
        ax.plot(t, ref * deg, color="k", lw=1.6, label=report.reference)
        for (name, arrays), c in zip(est.items(), colors, strict=True):
            ax.plot(t, arrays["theta_rad"] * deg, color=c, lw=0.9, label=name)
        ax.set_ylabel("theta [deg]")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    _shade(ax_all, t, gap, skip_end, label=True)
    _shade(ax_zoom, t, gap, skip_end, label=False)
    ax_all.axvspan(lo, hi, color="tab:blue", alpha=0.06, lw=0, label="zoom")
    ax_all.set_title(f"pendulum angle: estimates over the {report.reference}")
    ax_all.legend(loc="upper right", fontsize=8, ncol=2)
    ax_zoom.set_xlim(lo, hi)
    sel = (t >= lo) & (t <= hi)
    vals = [ref[sel]] + [a["theta_rad"][sel] for a in est.values()]
    vals = np.concatenate(vals) * deg
    vals = vals[np.isfinite(vals)]
    if vals.size:
        pad = 0.05 * (vals.max() - vals.min() + 1e-12)
        ax_zoom.set_ylim(vals.min() - pad, vals.max() + pad)
    ax_zoom.set_title("zoom")
    return fig


def _errors(t: np.ndarray, ref: np.ndarray, est: Mapping[str, Mapping[str, Any]], report: AccuracyReport,
            gap: np.ndarray, skip_end: float | None, colors: list[str]) -> Figure:
    """The figure of each method's error over time, with its +-2 std band when given."""
    deg = math.degrees(1.0)
    fig, axes = _figure(len(est), height=2.0)
    for ax, (name, arrays), c, m in zip(axes, est.items(), colors, report.methods, strict=False):
        e = (arrays["theta_rad"] - ref) * deg
        std = arrays.get("theta_std_rad")
        if std is not None:
            ax.fill_between(t, -2 * std * deg, 2 * std * deg, color=c, alpha=0.2, lw=0, label="+-2 std")
        ax.plot(t, e, color=c, lw=0.8, label=f"{name}: RMSE {_fmt(m.rmse_deg, 3)} deg")
        ax.axhline(0.0, color="k", lw=0.5)
        _shade(ax, t, gap, skip_end, label=True)
        ax.set_ylabel("error [deg]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"estimate - {report.reference}")
    axes[-1].set_xlabel("time [s]")
    return fig


def _per_cycle(est: Mapping[str, Mapping[str, Any]], report: AccuracyReport, colors: list[str]) -> Figure:
    """The figure of Eq. 12 at each minimal and maximal amplitude vs cycle number (paper Fig. 9)."""
    fig, axes = _figure(2, height=2.4)
    pc = report.per_cycle
    for ax, kind, what in zip(axes, ("min", "max"), ("minimal", "maximal"), strict=True):
        for name, c in zip(est, colors, strict=True):
            rows = pc[(pc["method"] == name) & (pc["kind"] == kind)] if len(pc) else pc
            ax.plot(rows["cycle"], rows["eq12_pct"], "o-", color=c, ms=3, lw=0.8, label=name)
        ax.set_ylabel("Eq. 12 error [%]")
        ax.set_title(f"relative error at each {what} amplitude (|ref| >= {report.extremum_threshold_deg:.2g} deg)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper left", fontsize=8, ncol=2)
        # methods differ by orders of magnitude (naive ~20 %, MHE ~0.01 %): a log axis shows them all
        pct = pd.to_numeric(pc["eq12_pct"], errors="coerce") if len(pc) else pd.Series(dtype=float)
        if (pct > 0).any():
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
    axes[-1].set_xlabel("cycle")
    return fig
