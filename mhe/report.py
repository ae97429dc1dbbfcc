"""Accuracy of estimated pendulum angles against a reference angle.

The reference is the angle the estimators never see: the encoder, or the
angle of the marker on the rigid pendulum. The estimators see only the
slider marker (the elastic appendage). :func:`accuracy_report` reduces each
method's estimate to a few figures (:class:`MethodAccuracy`), one row per
method, and a per-cycle table of the paper's Eq. (12) error;
:func:`plot_accuracy` draws the paper's figures (Figs. 6a, 7a, 8: estimate
over the measured angle; Fig. 9: error at each minimal amplitude).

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

import numpy as np
import pandas as pd
from scipy.signal import find_peaks, savgol_filter

from pendulum_rig.atomic import save_png, write_text_atomic
from pendulum_rig.errors import DataError

__all__ = [
    "ESTIMATE_KEYS",
    "MethodAccuracy",
    "AccuracyReport",
    "accuracy_report",
    "find_extrema",
    "dominant_period",
    "plot_accuracy",
]

#: The keys an estimate dict may hold (``theta_rad`` is required).
ESTIMATE_KEYS = ("theta_rad", "theta_dot_rad_s", "theta_std_rad")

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

        def line(r):
            return "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths)))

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
        folder.mkdir(parents=True, exist_ok=True)
        return [
            write_text_atomic(folder / "accuracy.csv", self.to_frame().to_csv(index=False)),
            write_text_atomic(folder / "accuracy.txt", self.to_text()),
            write_text_atomic(folder / "per_cycle.csv", self.per_cycle.to_csv(index=False)),
        ]


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


# --------------------------------------------------------------------- inputs


def _vector(x, name: str, n: int | None) -> np.ndarray:
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise DataError(None, name, "an array of numbers", f"{type(x).__name__}") from None
    if v.ndim != 1:
        raise DataError(None, name, "a 1-D array (time along axis 0)", f"shape {v.shape}")
    if n is not None and v.size != n:
        raise DataError(None, name, f"{n} samples (one per time_s)", f"{v.size}")
    return v


def _check_inputs(time_s, reference_theta_rad, estimates, gap_mask):
    t = _vector(time_s, "time_s", None)
    n = t.size
    if n < 3:
        raise DataError(None, "time_s", "at least 3 samples", f"{n}")
    if not np.isfinite(t).all():
        raise DataError(None, "time_s", "finite times", f"{int((~np.isfinite(t)).sum())} non-finite")
    if not (np.diff(t) > 0).all():
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise DataError(None, "time_s", "strictly increasing", f"sample {k + 1} at {t[k + 1]:g} s after {t[k]:g} s")
    ref = _vector(reference_theta_rad, "reference_theta_rad", n)
    if not np.isfinite(ref).any():
        raise DataError(None, "reference_theta_rad", "at least one finite angle", "no finite sample")
    if not isinstance(estimates, Mapping) or not estimates:
        raise DataError(None, "estimates", "a non-empty dict: method name -> dict of arrays",
                        "empty" if isinstance(estimates, Mapping) else type(estimates).__name__)
    est = {}
    for name, d in estimates.items():
        if not isinstance(name, str) or not name:
            raise DataError(None, "estimates", "method names that are non-empty strings", repr(name))
        if not isinstance(d, Mapping):
            raise DataError(None, f"estimates[{name!r}]", f"a dict with keys {', '.join(ESTIMATE_KEYS)}",
                            type(d).__name__)
        unknown = [k for k in d if k not in ESTIMATE_KEYS]
        if unknown:
            raise DataError(None, f"estimates[{name!r}]", f"only the keys {', '.join(ESTIMATE_KEYS)}",
                            f"unknown key(s) {', '.join(map(repr, unknown))}")
        if "theta_rad" not in d:
            raise DataError(None, f"estimates[{name!r}]", "the key 'theta_rad'", f"keys {sorted(d)}")
        arrays = {k: _vector(v, f"estimates[{name!r}][{k!r}]", n) for k, v in d.items() if v is not None}
        std = arrays.get("theta_std_rad")
        if std is not None and (std[np.isfinite(std)] < 0).any():
            raise DataError(None, f"estimates[{name!r}]['theta_std_rad']", "standard deviations >= 0",
                            "negative values")
        est[name] = arrays
    if gap_mask is None:
        gap = np.zeros(n, dtype=bool)
    else:
        g = np.asarray(gap_mask)
        if g.ndim != 1 or g.size != n:
            raise DataError(None, "gap_mask", f"a 1-D bool array of {n} samples", f"shape {g.shape}")
        if g.dtype != bool:
            if not np.isin(g, (0, 1)).all():
                raise DataError(None, "gap_mask", "bool values", f"dtype {g.dtype} with values other than 0/1")
            g = g.astype(bool)
        gap = g
    return t, ref, est, gap


# ------------------------------------------------------------------ signal


def dominant_period(time_s: np.ndarray, y: np.ndarray, *, hysteresis: float | None = None) -> float:
    """Dominant period of an oscillation from its crossings of its median (s).

    A crossing counts only once the signal has gone from below
    ``median - hysteresis`` to above ``median + hysteresis`` or back (a
    Schmitt trigger), so that noise near the crossing does not add crossings.
    The period is twice the median interval between successive crossings.

    Parameters
    ----------
    time_s : ndarray, shape (T,)
        Increasing times (s).
    y : ndarray, shape (T,)
        The signal; non-finite samples are skipped.
    hysteresis : float, optional
        Half-width of the dead band (units of `y`). Default: 1 % of the
        largest ``|y - median|``.

    Returns
    -------
    float
        The period (s), ``nan`` with fewer than three crossings.
    """
    ok = np.isfinite(y)
    t, v = time_s[ok], y[ok]
    if v.size < 3:
        return _NAN
    v = v - np.median(v)
    h = 0.01 * float(np.max(np.abs(v))) if hysteresis is None else float(hysteresis)
    if h <= 0:
        return _NAN
    state = 0
    crossings = []
    for ti, vi in zip(t.tolist(), v.tolist()):
        s = 1 if vi > h else (-1 if vi < -h else 0)
        if s and s != state:
            if state:
                crossings.append(ti)
            state = s
    if len(crossings) < 3:
        return _NAN
    return 2.0 * float(np.median(np.diff(crossings)))


def find_extrema(time_s: np.ndarray, y: np.ndarray, *, min_abs: float,
                 period_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Discrete local extrema of a (noisy) oscillation: frames of the maxima and minima.

    ``scipy.signal.find_peaks`` on ``+y`` and ``-y`` with a minimum distance
    of half the dominant period (so noise cannot split one peak in two) and a
    prominence of at least `min_abs`. An extremum is then kept only if
    ``|y| >= min_abs`` (a relative error against a near-zero angle means
    nothing) and its frame and both neighbours are finite (an extremum next to
    a dropout of `y` may be an artefact of the dropout). No sub-sample
    refinement: the frames are samples of `y`.

    Parameters
    ----------
    time_s : ndarray, shape (T,)
        Increasing times (s).
    y : ndarray, shape (T,)
        The signal; non-finite samples are bridged linearly for the search.
    min_abs : float
        Smallest ``|y|`` and prominence of an extremum (units of `y`).
    period_s : float, optional
        Dominant period (s); default :func:`dominant_period`. Without one
        (``nan``) there is no minimum distance.

    Returns
    -------
    imax, imin : ndarray of int
        Frames of the maxima and of the minima, increasing.
    """
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return np.array([], dtype=int), np.array([], dtype=int)
    filled = y if ok.all() else np.interp(time_s, time_s[ok], y[ok])
    if period_s is None:
        period_s = dominant_period(time_s, y)
    dt = float(np.median(np.diff(time_s)))
    distance = max(1, int(0.5 * period_s / dt)) if np.isfinite(period_s) else 1
    prominence = min_abs if min_abs > 0 else None
    near_ok = ok & np.r_[True, ok[:-1]] & np.r_[ok[1:], True]
    out = []
    for sign in (1.0, -1.0):
        idx, _ = find_peaks(sign * filled, distance=distance, prominence=prominence)
        idx = idx[near_ok[idx] & (np.abs(filled[idx]) >= min_abs)]
        out.append(idx.astype(int))
    return out[0], out[1]


def _reference_rate(t: np.ndarray, ref: np.ndarray, period_s: float) -> np.ndarray:
    """Rate of the reference: cubic Savitzky-Golay derivative over ~1/20 period (NaN near gaps)."""
    ok = np.isfinite(ref)
    filled = ref if ok.all() else np.interp(t, t[ok], ref[ok])
    dt = np.diff(t)
    h = float(np.median(dt))
    window_s = period_s / 20.0 if np.isfinite(period_s) else 0.05
    win = max(5, int(round(window_s / h)) | 1)
    uniform = np.max(np.abs(dt - h)) <= 1e-3 * h
    if uniform and win < t.size:
        rate = savgol_filter(filled, win, 3, deriv=1, delta=h, mode="interp")
        half = win // 2
    else:
        rate = np.gradient(filled, t)
        half = 1
    if not ok.all():  # interpolated samples, and those whose window reaches them, carry no rate
        bad = np.convolve(~ok, np.ones(2 * half + 1), mode="same") > 0
        rate = np.where(bad, np.nan, rate)
    return rate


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


def accuracy_report(time_s, reference_theta_rad, estimates: Mapping[str, Mapping], *, gap_mask=None,
                    reference_theta_dot_rad_s=None, reference: str = "encoder", skip_s: float = 0.0,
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
    t, ref, est, gap = _check_inputs(time_s, reference_theta_rad, estimates, gap_mask)
    n = t.size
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

    ref_use = np.where(use, ref, np.nan)
    period = dominant_period(t, ref_use)
    if reference_theta_dot_rad_s is None:
        ref_rate = _reference_rate(t, ref, period)
        rate_source = "computed (cubic Savitzky-Golay derivative of the reference angle)"
    else:
        ref_rate = _vector(reference_theta_dot_rad_s, "reference_theta_dot_rad_s", n)
        rate_source = "given"

    amax = float(np.nanmax(np.abs(ref_use)))
    threshold = min_extremum_frac * amax
    imax, imin = find_extrema(t, ref_use, min_abs=threshold, period_s=period)
    dt = float(np.median(np.diff(t)))
    half_window = int(round(0.25 * period / dt)) if np.isfinite(period) else 0
    span = float(np.nanmax(ref_use) - np.nanmin(ref_use))
    deg = math.degrees(1.0)

    rows = []
    methods = []
    for name, arrays in est.items():
        theta = arrays["theta_rad"]
        err = theta - ref
        have = use & np.isfinite(theta)
        e = err[have] * deg
        in_gap = use & gap
        e_gap = err[in_gap & np.isfinite(theta)] * deg
        rmse = _rmse(e)
        rate = arrays.get("theta_dot_rad_s")
        if rate is not None:
            ok = use & np.isfinite(rate) & np.isfinite(ref_rate)
            rate_rmse = _rmse((rate[ok] - ref_rate[ok]) * deg)
        else:
            rate_rmse = _NAN
        std = arrays.get("theta_std_rad")
        if std is not None:
            ok = have & np.isfinite(std)
            within = float(np.mean(np.abs(err[ok]) <= 2.0 * std[ok])) if ok.any() else _NAN
        else:
            within = _NAN
        eq12 = {}
        method_rows = []
        for kind, idx in (("max", imax), ("min", imin)):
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
        rows.extend(sorted(method_rows, key=lambda r: r[3]))  # in time order
        med, p95 = speed.get(name, (_NAN, _NAN))
        methods.append(MethodAccuracy(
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
        ))
    per_cycle = pd.DataFrame(rows, columns=list(_PER_CYCLE_COLUMNS))
    return AccuracyReport(methods=tuple(methods), reference=str(reference), per_cycle=per_cycle, skip_s=skip_s,
                          n_frames=n, reference_rate=rate_source, extremum_threshold_deg=threshold * deg,
                          period_s=period)


# ------------------------------------------------------------------- plots


def _figure(nrows: int, height: float = 2.6):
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
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _shade(ax, t: np.ndarray, gap: np.ndarray, skip_end: float | None, *, label: bool) -> None:
    dt = float(np.median(np.diff(t)))
    for k, (a, b) in enumerate(_runs(gap)):
        ax.axvspan(t[a] - dt / 2, t[b - 1] + dt / 2, color="tab:red", alpha=0.12, lw=0,
                   label="slider marker missing" if (label and k == 0) else None)
    if skip_end is not None:
        ax.axvspan(t[0], skip_end, color="0.6", alpha=0.2, lw=0, label="skipped" if label else None)


def plot_accuracy(time_s, reference_theta_rad, estimates: Mapping[str, Mapping], report: AccuracyReport,
                  folder: str | Path, *, gap_mask=None) -> list[Path]:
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
    t, ref, est, gap = _check_inputs(time_s, reference_theta_rad, estimates, gap_mask)
    names = [m.method for m in report.methods]
    if names != list(est):
        raise DataError(None, "report", f"the report of these estimates ({list(est)})", f"methods {names}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    deg = math.degrees(1.0)
    skip_end = t[0] + report.skip_s if report.skip_s > 0 else None
    colors = [f"C{k + 1}" for k in range(len(est))]
    out = []

    # estimate over reference: whole record and a zoom
    fig, (ax_all, ax_zoom) = _figure(2)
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
    for ax in (ax_all, ax_zoom):
        ax.plot(t, ref * deg, color="k", lw=1.6, label=report.reference)
        for (name, arrays), c in zip(est.items(), colors):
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
    out.append(save_png(fig, folder / "estimate_over_reference.png"))

    # error vs time per method
    fig, axes = _figure(len(est), height=2.0)
    for ax, (name, arrays), c, m in zip(axes, est.items(), colors, report.methods):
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
    out.append(save_png(fig, folder / "error.png"))

    # Eq. 12 per cycle, minimal and maximal amplitudes
    fig, axes = _figure(2, height=2.4)
    pc = report.per_cycle
    for ax, kind, what in zip(axes, ("min", "max"), ("minimal", "maximal")):
        for name, c in zip(est, colors):
            rows = pc[(pc["method"] == name) & (pc["kind"] == kind)] if len(pc) else pc
            ax.plot(rows["cycle"], rows["eq12_pct"], "o-", color=c, ms=3, lw=0.8, label=name)
        ax.set_ylabel("Eq. 12 error [%]")
        ax.set_title(f"relative error at each {what} amplitude (|ref| >= {report.extremum_threshold_deg:.2g} deg)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper left", fontsize=8, ncol=2)
        # methods differ by orders of magnitude (naive ~20 %, MHE ~0.01 %): a log axis shows them all
        vals = pd.to_numeric(pc["eq12_pct"], errors="coerce") if len(pc) else pd.Series(dtype=float)
        if (vals > 0).any():
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
    axes[-1].set_xlabel("cycle")
    out.append(save_png(fig, folder / "error_per_cycle.png"))
    return out
