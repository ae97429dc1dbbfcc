"""Accuracy of estimated pendulum angles against a reference angle.

The reference is the angle the estimators never see: the encoder, or the
angle of the marker on the rigid pendulum. The estimators see only the
slider marker (the elastic appendage). :func:`accuracy_report` reduces each
method's estimate to a few figures (:class:`MethodAccuracy`), one row per
method, and a per-cycle table of the paper's Eq. (12) error;
:func:`mhe.plots.plot_accuracy` draws the paper's figures (Figs. 6a, 7a, 8:
estimate over the measured angle; Fig. 9: error at each minimal amplitude).

Paper Eq. (12), section 4.3 "Accuracy of the Estimated Response"::

    E% = 100 |theta_m - theta_e| / |theta_m|

"where theta_m, theta_e are the measured and estimated minimal angular
amplitudes, respectively". Here it is evaluated at every discrete local
extremum of the reference (minima, as in the paper, and maxima as well),
with ``theta_m`` the reference at that frame and ``theta_e`` the estimate at
the same frame; see :func:`find_extrema` for which extrema count.

All angles come in radians and leave in degrees (the report) so that the
figures read directly; time runs along axis 0 of every array.

Examples
--------
>>> import numpy as np
>>> t = np.arange(0, 10, 0.01)
>>> ref = 0.4 * np.exp(-t / 5) * np.cos(2 * np.pi * 0.763 * t)
>>> rep = accuracy_report(t, ref, {"scaled": {"theta_rad": 1.01 * ref}})
>>> round(rep.methods[0].eq12_min_pct, 6), round(rep.methods[0].eq12_max_pct, 6)
(1.0, 1.0)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
import pandas as pd

from pendulum_rig.atomic import make_dirs, write_text_atomic
from pendulum_rig.errors import DataError

from ._reference_signal import ESTIMATE_KEYS, as_vector, check_inputs, dominant_period, find_extrema, reference_rate

__all__ = [
    "ESTIMATE_KEYS",
    "MethodAccuracy",
    "AccuracyReport",
    "accuracy_report",
    "find_extrema",
    "dominant_period",
]

#: Default extremum threshold: extrema with ``|reference| < 1 %`` of the
#: largest ``|reference|`` are left out of Eq. (12).
MIN_EXTREMUM_FRAC = 0.01

_NAN = float("nan")
_PER_CYCLE_COLUMNS = ("method", "kind", "cycle", "frame", "time_s", "reference_deg", "estimate_deg",
                      "rel_error_pct", "eq12_pct", "estimate_peak_deg", "eq12_peak_pct")


@dataclass(frozen=True)
class MethodAccuracy:
    """The accuracy figures of one method against the reference.

    Every figure is taken over the *evaluated frames*: those at or after
    ``time_s[0] + skip_s`` where the reference is finite. Error figures use
    the frames among them where the estimate is finite too.

    Attributes
    ----------
    method : str
        The method's name (the key of the ``estimates`` dict).
    rmse_deg : float
        Root mean square of ``estimate - reference`` (deg).
    max_abs_deg : float
        Largest ``|estimate - reference|`` (deg).
    rmse_gap_deg, max_abs_gap_deg : float
        The same inside the dropout gaps (frames where ``gap_mask`` is true):
        the frames where the estimator ran on the model alone. ``nan`` when
        there are no gap frames or the estimate is not finite on any of them.
    n_gap_frames : int
        Evaluated frames inside gaps.
    n_gap_estimated : int
        Of those, the frames with a finite estimate.
    range_pct : float
        ``rmse_deg`` as a percentage of the reference's range (max - min over
        the evaluated frames).
    theta_dot_rmse_deg_s : float
        RMSE of the angular rate (deg/s); ``nan`` when the method gave no
        ``theta_dot_rad_s`` or the reference rate is nowhere finite.
    eq12_min_pct, eq12_max_pct : float
        Median over the reference's minimal (maximal) amplitudes of paper
        Eq. (12), ``100 |theta_m - theta_e| / |theta_m|`` (%); ``nan`` when
        there is no such extremum with a finite estimate.
    coverage : float
        Fraction of the evaluated frames with a finite estimate.
    n_frames : int
        Number of evaluated frames.
    step_ms_median, step_ms_p95 : float
        Optional speed figures passed through (ms per estimator step);
        ``nan`` when not given.
    eq12_min_worst_pct, eq12_max_worst_pct : float
        Largest Eq. (12) error over the minimal (maximal) amplitudes (%): the
        figure the paper quotes ("a maximum error of 1.2 %").
    within_2std : float
        Fraction of the frames with a finite estimate and ``theta_std_rad``
        where ``|error| <= 2 theta_std`` (about 0.95 for a consistent
        uncertainty); ``nan`` without ``theta_std_rad``.
    """

    method: str
    rmse_deg: float
    max_abs_deg: float
    rmse_gap_deg: float
    max_abs_gap_deg: float
    n_gap_frames: int
    n_gap_estimated: int
    range_pct: float
    theta_dot_rmse_deg_s: float
    eq12_min_pct: float
    eq12_max_pct: float
    coverage: float
    n_frames: int
    step_ms_median: float = _NAN
    step_ms_p95: float = _NAN
    eq12_min_worst_pct: float = _NAN
    eq12_max_worst_pct: float = _NAN
    within_2std: float = _NAN


@dataclass(frozen=True)
class AccuracyReport:
    """Accuracy of every method against one reference.

    Attributes
    ----------
    methods : tuple of MethodAccuracy
        One entry per method, in the order of the ``estimates`` dict.
    reference : str
        What the reference is, e.g. ``"encoder"`` or ``"pendulum marker"``.
    per_cycle : pandas.DataFrame
        One row per (method, reference extremum used by Eq. 12), columns:
        ``method``; ``kind`` ("min" or "max"); ``cycle`` (1, 2, ... per kind,
        in time order); ``frame`` (index into the input arrays); ``time_s``;
        ``reference_deg``; ``estimate_deg`` (the estimate at that frame);
        ``rel_error_pct`` (signed, ``100 (estimate - reference) / reference``);
        ``eq12_pct`` (paper Eq. 12, ``|rel_error_pct|``); ``estimate_peak_deg``
        (the estimate's own extremum of the same kind within a quarter of the
        dominant period of the frame) and ``eq12_peak_pct`` (Eq. 12 between
        the two amplitudes, insensitive to a small lag).
    skip_s : float
        Initial transient left out of every figure (s).
    n_frames : int
        Input frames (before the skip and the non-finite reference frames).
    reference_rate : str
        Where the reference rate came from ("given" or how it was computed).
    extremum_threshold_deg : float
        Extrema of the reference with a smaller ``|angle|`` are not used by
        Eq. (12).
    period_s : float
        Dominant period of the reference, from its zero crossings (``nan``
        when there are too few).
    """

    methods: tuple[MethodAccuracy, ...]
    reference: str
    per_cycle: pd.DataFrame = field(compare=False, hash=False, repr=False)
    skip_s: float = 0.0
    n_frames: int = 0
    reference_rate: str = "given"
    extremum_threshold_deg: float = _NAN
    period_s: float = _NAN

    def method(self, name: str) -> MethodAccuracy:
        """The figures of the method called `name` (KeyError if there is none)."""
        for m in self.methods:
            if m.method == name:
                return m
        raise KeyError(name)

    def to_frame(self) -> pd.DataFrame:
        """One row per method, one column per :class:`MethodAccuracy` field.

        Returns
        -------
        pandas.DataFrame
            Columns in the field order, ``method`` first; units in the names.
        """
        cols = [f.name for f in fields(MethodAccuracy)]
        return pd.DataFrame([asdict(m) for m in self.methods], columns=cols)

    def to_text(self) -> str:
        """An aligned table for the terminal, with the rules behind the figures.

        Returns
        -------
        str
            A header naming the reference, the frames used, the skipped
            transient (if any) and the Eq. (12) rule, then one line per method.
        """
        used = self.methods[0].n_frames if self.methods else 0
        lines = [f"accuracy against the {self.reference}: {used} of {self.n_frames} frames"]
        if self.skip_s > 0:
            lines.append(f"  first {self.skip_s:g} s skipped (initial transient): not in any figure")
        period = f"{self.period_s:.3f} s" if math.isfinite(self.period_s) else "unknown"
        lines.append(f"  dominant period {period}; reference rate: {self.reference_rate}")
        lines.append(f"  Eq. 12 = 100 |ref - est| / |ref| at each reference extremum with |ref| >= "
                     f"{self.extremum_threshold_deg:.3g} deg; median (worst) over the extrema")
        header = ["method", "RMSE deg", "max deg", "gap RMSE", "gap max", "gap est/frames", "RMSE/range %",
                  "rate RMSE deg/s", "Eq12 min %", "Eq12 max %", "in 2std", "coverage", "step ms med/p95"]
        rows = []
        for m in self.methods:
            rows.append([
                m.method, _fmt(m.rmse_deg), _fmt(m.max_abs_deg), _fmt(m.rmse_gap_deg), _fmt(m.max_abs_gap_deg),
                f"{m.n_gap_estimated}/{m.n_gap_frames}", _fmt(m.range_pct, 3), _fmt(m.theta_dot_rmse_deg_s),
                f"{_fmt(m.eq12_min_pct, 3)} ({_fmt(m.eq12_min_worst_pct, 3)})",
                f"{_fmt(m.eq12_max_pct, 3)} ({_fmt(m.eq12_max_worst_pct, 3)})",
                _fmt(m.within_2std, 3), f"{m.coverage:.3f}",
                "-" if not math.isfinite(m.step_ms_median) else f"{m.step_ms_median:.3g}/{_fmt(m.step_ms_p95, 3)}",
            ])
        widths = [max(len(r[j]) for r in [header] + rows) for j in range(len(header))]

        def line(r: list[str]) -> str:
            return "  ".join(c.ljust(w) if j == 0 else c.rjust(w)
                             for j, (c, w) in enumerate(zip(r, widths, strict=True)))

        lines.append(line(header))
        lines.append("  ".join("-" * w for w in widths))
        lines.extend(line(r) for r in rows)
        return "\n".join(lines) + "\n"

    def write(self, folder: str | Path) -> list[Path]:
        """Write ``accuracy.csv``, ``accuracy.txt`` and ``per_cycle.csv``, each atomically.

        Parameters
        ----------
        folder : str or Path
            Output folder; created if missing.

        Returns
        -------
        list of Path
            The three files, in that order.
        """
        folder = Path(folder)
        make_dirs(folder)
        return [
            write_text_atomic(folder / "accuracy.csv", self.to_frame().to_csv(index=False)),
            write_text_atomic(folder / "accuracy.txt", self.to_text()),
            write_text_atomic(folder / "per_cycle.csv", self.per_cycle.to_csv(index=False)),
        ]


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e * e))) if e.size else _NAN


def _maxabs(e: np.ndarray) -> float:
    return float(np.max(np.abs(e))) if e.size else _NAN


def _median(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else _NAN


def _worst(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else _NAN


# ------------------------------------------------------------------ report


def accuracy_report(time_s: ArrayLike, reference_theta_rad: ArrayLike, estimates: Mapping[str, Mapping[str, Any]], *,
                    gap_mask: ArrayLike | None = None, reference_theta_dot_rad_s: ArrayLike | None = None,
                    reference: str = "encoder", skip_s: float = 0.0,
                    speed: Mapping[str, tuple[float, float]] | None = None,
                    min_extremum_frac: float = MIN_EXTREMUM_FRAC) -> AccuracyReport:
    """Accuracy of each method's angle (and rate) against the reference angle.

    Parameters
    ----------
    time_s : array_like, shape (T,)
        Frame times (s), finite and strictly increasing.
    reference_theta_rad : array_like, shape (T,)
        Reference angle (rad), e.g. the encoder; NaN where it is missing
        (such frames are left out of every figure). At least one finite.
    estimates : dict of str -> dict
        Method name -> ``{"theta_rad": (T,) rad, "theta_dot_rad_s": (T,) rad/s
        (optional), "theta_std_rad": (T,) rad (optional)}``; NaN where a
        method gave no estimate; a ``None`` value counts as absent. No other
        keys. Angles are compared as they
        are (no wrapping to +-pi).
    gap_mask : array_like of bool, shape (T,), optional
        True on the frames where the slider marker was missing (dropouts).
    reference_theta_dot_rad_s : array_like, shape (T,), optional
        Reference rate (rad/s). If None it is computed from the reference
        angle: a cubic Savitzky-Golay derivative (a smoothed central
        difference) over about 1/20 of the dominant period, at least 5
        samples; ``numpy.gradient`` on irregular timestamps. Frames whose
        window touches a missing reference sample get no rate.
    reference : str, default "encoder"
        What the reference is, for the text ("encoder", "pendulum marker").
    skip_s : float, default 0
        Leave the first `skip_s` seconds (from ``time_s[0]``) out of every
        figure, e.g. an estimator's initial transient. Nothing is left out
        by default; when used, the text says so.
    speed : dict of str -> (float, float), optional
        Method name -> (median, 95th percentile) of the time per estimator
        step (ms), passed through to the report.
    min_extremum_frac : float, default 0.01
        Eq. (12) uses the reference extrema with ``|reference|`` of at least
        this fraction of the largest ``|reference|`` over the evaluated frames.

    Returns
    -------
    AccuracyReport

    Raises
    ------
    DataError
        Arrays of the wrong shape or length, a reference with no finite
        sample, an estimate without ``theta_rad`` or with unknown keys, a
        negative ``skip_s`` or one that leaves fewer than 3 frames, a speed
        entry for an unknown method.

    Notes
    -----
    Eq. (12) (paper section 4.3): ``E% = 100 |theta_m - theta_e| / |theta_m|``
    with ``theta_m`` the measured (reference) and ``theta_e`` the estimated
    minimal angular amplitudes. It is evaluated at every discrete extremum of
    the reference (:func:`find_extrema`, minimum distance half the dominant
    period), with ``theta_e`` the estimate at the reference's extremum frame;
    the per-cycle table also gives the amplitude-to-amplitude variant.
    """
    t, ref, est, gap = check_inputs(time_s, reference_theta_rad, estimates, gap_mask)
    skip_s, use, speed = _checked_options(t, ref, est, skip_s, speed, min_extremum_frac)
    ev = _evaluation(t, ref, use, gap, reference_theta_dot_rad_s, min_extremum_frac)
    rows = []
    methods = []
    for name, arrays in est.items():
        accuracy, method_rows = _method_accuracy(name, arrays, ev, speed)
        rows.extend(method_rows)
        methods.append(accuracy)
    per_cycle = pd.DataFrame(rows, columns=list(_PER_CYCLE_COLUMNS))
    deg = math.degrees(1.0)
    return AccuracyReport(methods=tuple(methods), reference=str(reference), per_cycle=per_cycle, skip_s=skip_s,
                          n_frames=t.size, reference_rate=ev.rate_source, extremum_threshold_deg=ev.threshold * deg,
                          period_s=ev.period)


def _checked_options(t: np.ndarray, ref: np.ndarray, est: Mapping[str, Any], skip_s: float,
                     speed: Mapping[str, tuple[float, float]] | None,
                     min_extremum_frac: float) -> tuple[float, np.ndarray, dict[str, tuple[float, float]]]:
    """Check the report's options: ``(skip_s, use, speed)``, ``use`` the evaluated frames."""
    skip_s = float(skip_s)
    if not (math.isfinite(skip_s) and skip_s >= 0):
        raise DataError(None, "skip_s", "a finite number of seconds >= 0", f"{skip_s}")
    if not (0 < min_extremum_frac < 1):
        raise DataError(None, "min_extremum_frac", "a fraction in (0, 1)", f"{min_extremum_frac}")
    after = t >= t[0] + skip_s - 1e-9 * max(1.0, abs(t[0]))
    use = after & np.isfinite(ref)
    if use.sum() < 3:
        raise DataError(None, "skip_s", "to leave at least 3 frames with a finite reference",
                        f"{int(use.sum())} after skipping {skip_s:g} s")
    speed = {} if speed is None else dict(speed)
    for name, v in speed.items():
        if name not in est:
            raise DataError(None, "speed", f"method names among {sorted(est)}", repr(name))
        try:
            med, p95 = (float(x) for x in v)
        except (TypeError, ValueError):
            raise DataError(None, f"speed[{name!r}]", "a pair (median_ms, p95_ms)", repr(v)) from None
        speed[name] = (med, p95)
    return skip_s, use, speed


@dataclass(frozen=True)
class _Evaluation:
    """The reference side of a report: the evaluated frames, the reference's rate and extrema."""

    t: np.ndarray
    ref: np.ndarray
    use: np.ndarray
    gap: np.ndarray
    ref_rate: np.ndarray
    rate_source: str
    period: float
    threshold: float
    imax: np.ndarray
    imin: np.ndarray
    half_window: int
    span: float


def _evaluation(t: np.ndarray, ref: np.ndarray, use: np.ndarray, gap: np.ndarray,
                reference_theta_dot_rad_s: ArrayLike | None, min_extremum_frac: float) -> _Evaluation:
    """Reduce the reference over the evaluated frames: its period, rate, extrema and range."""
    ref_use = np.where(use, ref, np.nan)
    period = dominant_period(t, ref_use)
    if reference_theta_dot_rad_s is None:
        ref_rate = reference_rate(t, ref, period)
        rate_source = "computed (cubic Savitzky-Golay derivative of the reference angle)"
    else:
        ref_rate = as_vector(reference_theta_dot_rad_s, "reference_theta_dot_rad_s", t.size)
        rate_source = "given"

    amax = float(np.nanmax(np.abs(ref_use)))
    threshold = min_extremum_frac * amax
    imax, imin = find_extrema(t, ref_use, min_abs=threshold, period_s=period)
    dt = float(np.median(np.diff(t)))
    half_window = int(round(0.25 * period / dt)) if np.isfinite(period) else 0
    span = float(np.nanmax(ref_use) - np.nanmin(ref_use))
    return _Evaluation(t=t, ref=ref, use=use, gap=gap, ref_rate=ref_rate, rate_source=rate_source, period=period,
                       threshold=threshold, imax=imax, imin=imin, half_window=half_window, span=span)


def _method_accuracy(name: str, arrays: Mapping[str, Any], ev: _Evaluation,
                     speed: Mapping[str, tuple[float, float]]) -> tuple[MethodAccuracy, list[tuple[Any, ...]]]:
    """One method's figures, and its per-cycle rows in time order."""
    deg = math.degrees(1.0)
    use, ref = ev.use, ev.ref
    theta = arrays["theta_rad"]
    err = theta - ref
    have = use & np.isfinite(theta)
    e = err[have] * deg
    in_gap = use & ev.gap
    e_gap = err[in_gap & np.isfinite(theta)] * deg
    rmse = _rmse(e)
    rate = arrays.get("theta_dot_rad_s")
    if rate is not None:
        ok = use & np.isfinite(rate) & np.isfinite(ev.ref_rate)
        rate_rmse = _rmse((rate[ok] - ev.ref_rate[ok]) * deg)
    else:
        rate_rmse = _NAN
    std = arrays.get("theta_std_rad")
    if std is not None:
        ok = have & np.isfinite(std)
        within = float(np.mean(np.abs(err[ok]) <= 2.0 * std[ok])) if ok.any() else _NAN
    else:
        within = _NAN
    method_rows, eq12 = _eq12_rows(name, theta, ev)
    med, p95 = speed.get(name, (_NAN, _NAN))
    span = ev.span
    accuracy = MethodAccuracy(
        method=name,
        rmse_deg=rmse,
        max_abs_deg=_maxabs(e),
        rmse_gap_deg=_rmse(e_gap),
        max_abs_gap_deg=_maxabs(e_gap),
        n_gap_frames=int(in_gap.sum()),
        n_gap_estimated=int(e_gap.size),
        range_pct=100.0 * rmse / (span * deg) if span > 0 else _NAN,
        theta_dot_rmse_deg_s=rate_rmse,
        eq12_min_pct=_median(eq12["min"]),
        eq12_max_pct=_median(eq12["max"]),
        coverage=float(have.sum() / use.sum()),
        n_frames=int(use.sum()),
        step_ms_median=med,
        step_ms_p95=p95,
        eq12_min_worst_pct=_worst(eq12["min"]),
        eq12_max_worst_pct=_worst(eq12["max"]),
        within_2std=within,
    )
    return accuracy, sorted(method_rows, key=lambda r: r[3])  # in time order


def _eq12_rows(name: str, theta: np.ndarray, ev: _Evaluation) -> tuple[list[tuple[Any, ...]], dict[str, np.ndarray]]:
    """Eq. (12) at each reference extremum: the per-cycle rows and ``|E%|`` by kind ("max", "min")."""
    deg = math.degrees(1.0)
    ref, t, half_window = ev.ref, ev.t, ev.half_window
    eq12 = {}
    method_rows = []
    for kind, idx in (("max", ev.imax), ("min", ev.imin)):
        r = ref[idx]
        th = theta[idx]
        rel = 100.0 * (th - r) / r
        peak = np.full(idx.size, np.nan)
        if half_window > 0:
            for j, i in enumerate(idx.tolist()):
                w = theta[max(0, i - half_window):i + half_window + 1]
                w = w[np.isfinite(w)]
                if w.size:
                    peak[j] = w.max() if kind == "max" else w.min()
        for j, i in enumerate(idx.tolist()):
            method_rows.append((name, kind, j + 1, i, t[i], r[j] * deg, th[j] * deg, rel[j], abs(rel[j]),
                                peak[j] * deg, 100.0 * abs(peak[j] - r[j]) / abs(r[j])))
        eq12[kind] = np.abs(rel)
    return method_rows, eq12
