"""The paper's classical calibration (section 4.1), from the decoupled decays.

From the locked-pendulum decay (paper Eq. 11):

* ``omega_n = omega_s``: the softening frequency backbone
  ``omega(A) = omega_n (1 - A^2/16)`` extrapolated to zero amplitude;
* ``zeta_theta`` and ``hat_delta2``: the quadratic-drag line of the damping
  backbone, ``zeta(A) = zeta_theta + (4 / 3 pi) hat_delta2 A``; with MODEL.md's
  normalisation ``delta2 = hat_delta2`` and ``delta1 = 2 zeta_theta``. The log
  fit of the peaks (the paper's route to ``zeta_theta``) is reported beside it;

from the slider on the horizontal rod (paper Eq. 13):

* ``Omega_r``: its (amplitude-independent) frequency backbone;
* ``zeta_r`` and ``mu``: the Coulomb hyperbola of the damping backbone,
  ``zeta(A) = zeta_r + 2 mu g / (pi Omega_r^2 A)``;

then from the mass parameters: ``alpha`` from ``[known]`` (the decoupled decays
cannot see it; without a value the paper's 0.073 is assumed and said so),
``beta = g alpha / (omega_s^2 L)`` (``L`` from the markers),
``gamma = (Omega_r / omega_s)^2 alpha / beta = Omega_r^2 L / g`` and
``eta = 2 zeta_r Omega_r / omega_s``.

The result is a :class:`~identification.result.Calibration`, the same type as
the joint fit, with standard errors from the backbone fits propagated to first
order.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import PARAMETER_NAMES, DataError, NondimensionalParameters, Rig
from pendulum_rig.manifest import TrialEntry
from pendulum_rig.status import Outcome, Status

from .backbone import Backbone, decay_extrema, peak_backbone
from .damping import fit_coulomb_damping, fit_log_decrement, fit_quadratic_damping, fit_softening
from .geometric import GeometricCalibration, _trial_of, calibrate_geometry, measured_states
from .plots import plot_backbone
from .result import DERIVED_NAMES, Calibration, FitInfo

__all__ = ["classical_calibration", "DecayAnalysis", "LockedDecay", "SliderDecay", "analyse_decays"]

_DEFAULT_ALPHA = 0.073  # the paper's value, used only when [known] gives none

#: Systematic error bounds of the procedure itself, relative to the value:
#: harmonic balance is a first-order average and peak picking at ~10 samples
#: per slider cycle (100 Hz) biases the amplitudes. Measured on synthetic
#: decays with known damping (tests/test_backbone.py, tests/test_identification.py)
#: and folded into the reported standard deviations, so that "within 3 std" is
#: the procedure's own stated tolerance.
SYSTEMATIC = {"omega_s": 1e-4, "delta1": 0.02, "delta2": 0.05, "mu": 0.05, "gamma": 2e-3, "eta": 0.10}


@dataclass(frozen=True)
class LockedDecay:
    """What one locked-pendulum decay gave: ``omega_n``, the linear and quadratic damping.

    ``method`` is ``"backbone"`` (paper section 4.1) or a one-line account of
    the fallback used when the decay had too few extrema for the backbones.
    """

    name: str
    omega_n: float
    omega_n_se: float
    zeta1: float
    zeta1_se: float
    hat_delta2: float
    hat_delta2_se: float
    zeta_log: float
    extrema: int
    method: str = "backbone"
    backbone: Backbone | None = None
    fits: tuple[Any, ...] = ()


@dataclass(frozen=True)
class SliderDecay:
    """What one slider-on-rod decay gave: ``Omega_r``, ``zeta_r`` and ``mu`` (see :class:`LockedDecay`)."""

    name: str
    omega_r: float
    omega_r_se: float
    zeta1: float
    zeta1_se: float
    mu: float
    mu_se: float
    extrema: int
    method: str = "backbone"
    backbone: Backbone | None = None
    fits: tuple[Any, ...] = ()


class DecayAnalysis:
    """Backbones and fits of a rig's decoupled decays (kept for plots and reports)."""

    def __init__(self) -> None:
        self.locked: list[LockedDecay] = []
        self.slider: list[SliderDecay] = []

    @property
    def notes(self) -> list[str]:
        """One line per decay that needed a fallback."""
        return [d.method for d in self.locked + self.slider if d.method != "backbone"]


def _weighted(values: ArrayLike, ses: ArrayLike) -> tuple[float, float]:
    v = np.asarray(values, float)
    s = np.asarray(ses, float)
    if v.size == 1:
        return float(v[0]), float(s[0])
    w = 1.0 / np.maximum(s, 1e-300) ** 2
    return float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))


def _half_period_omega(times: np.ndarray, file: str | Path | None, field: str) -> tuple[float, float]:
    """Angular frequency from the spacing of alternating extrema (half periods), and its standard error."""
    half = np.diff(times)
    if half.size == 0:
        raise DataError(file, field, "a decay with at least two extrema (one half period) to read a frequency "
                        "from", "fewer: nothing can be fitted from this trial")
    med = float(np.median(half))
    keep = half[(half > 0.6 * med) & (half < 1.6 * med)]  # a lost extremum doubles a spacing
    omega = math.pi / float(np.mean(keep))
    spread = float(np.std(keep)) / math.sqrt(keep.size) if keep.size > 1 else 0.05 * float(np.mean(keep))
    return omega, omega * spread / float(np.mean(keep))


def _locked_fallback(entry: TrialEntry, t: np.ndarray, theta: np.ndarray, why: str) -> LockedDecay:
    """``omega_n`` from the extrema's spacing, ``zeta`` from their log decrement; ``delta2`` left to the fit."""
    times, values, sides, _ = decay_extrema(t, theta)
    omega, omega_se = _half_period_omega(times, entry.file, "theta")
    rest = float(np.median(values)) if values.size >= 2 else 0.0
    amp = sides * (values - rest)
    ok = amp > 0
    # the pendulum softens: omega(A) = omega_n (1 - A^2 / 16) at the extrema's median amplitude
    a_med = float(np.median(amp[ok])) if ok.any() else 0.0
    omega_n = omega / (1.0 - a_med**2 / 16.0)
    zeta, zeta_se = 0.002, 0.002
    if ok.sum() >= 2 and np.ptp(times[ok]) > 0:
        slope = np.polyfit(times[ok], np.log(amp[ok]), 1)[0]
        zeta = max(-slope / omega_n, 0.0)
        zeta_se = max(zeta, 1e-4)  # two or three points: an order of magnitude, not a measurement
        how = f"zeta_theta from the log decrement of {int(ok.sum())} amplitudes"
    else:
        how = "zeta_theta assumed 0.002"
    method = (f"{entry.file.name}: {why}; fell back to omega_n from the spacing of {times.size} extrema, {how}, "
              "delta2 left to the joint fit")
    return LockedDecay(name=_trial_of(entry).name, omega_n=omega_n, omega_n_se=max(omega_se, 1e-3 * omega_n),
                       zeta1=zeta, zeta1_se=zeta_se, hat_delta2=0.0, hat_delta2_se=1e-3, zeta_log=zeta,
                       extrema=int(times.size), method=method)


def _slider_fallback(entry: TrialEntry, t: np.ndarray, x: np.ndarray, g: float, why: str) -> SliderDecay:
    """``Omega_r`` from the extrema's spacing, ``mu`` from the linear (Coulomb) decrement; ``zeta_r`` left to the fit.

    Coulomb friction takes ``2 mu g / Omega_r^2`` off the amplitude every half
    cycle (paper Eq. 13): the alternating extrema ``v_k = e + s_k (A_0 - 2 k D)``
    are linear in the rest value ``e``, the first amplitude ``A_0`` and
    ``D = mu g / Omega_r^2``. With two extrema the rest value is taken as
    where the slider ended.
    """
    times, values, sides, _ = decay_extrema(t, x)
    omega, omega_se = _half_period_omega(times, entry.file, "x")
    k = np.arange(values.size)
    if values.size >= 3:
        J = np.column_stack([np.ones(values.size), sides, -2.0 * sides * k])
        (rest, _, D), *_ = np.linalg.lstsq(J, values, rcond=None)
    else:
        ok = np.isfinite(x)
        rest = float(np.mean(x[ok][-max(3, ok.sum() // 10):]))
        D = 0.5 * (abs(values[0] - rest) - abs(values[-1] - rest))
    mu = max(float(D) * omega**2 / g, 0.0)
    method = (f"{entry.file.name}: {why}; fell back to Omega_r from the spacing of {values.size} extrema, mu from "
              "their linear decrement, zeta_r left to the joint fit")
    return SliderDecay(name=_trial_of(entry).name, omega_r=omega, omega_r_se=max(omega_se, 1e-3 * omega), zeta1=1e-3,
                       zeta1_se=1e-3, mu=mu, mu_se=max(0.5 * mu, 1e-3), extrema=int(values.size), method=method)


def analyse_decays(rig: Rig, geometric: GeometricCalibration) -> DecayAnalysis:
    """Backbone curves and their fits for every locked and slider trial.

    A decay with too few extrema for the backbones (heavy friction, a short
    trial, a low frame rate) falls back to what its extrema still give
    (:class:`LockedDecay`, :class:`SliderDecay` ``method``); the joint fit
    does the real work. Only a decay with fewer than two extrema is an error.
    """
    out = DecayAnalysis()
    g = _gravity(rig)
    for entry in rig.trials_of_kind("locked"):
        assert rig.pendulum_marker is not None  # read_rig: a locked trial needs the pendulum marker
        X = measured_states(entry, geometric, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        theta = X[:, 0].copy()
        theta[~np.isfinite(_trial_of(entry).marker(rig.pendulum_marker)).all(axis=1)] = np.nan
        try:
            bb = peak_backbone(_trial_of(entry).time_s, theta)
            soft = fit_softening(bb)
            quad = fit_quadratic_damping(bb, soft.omega_n)
            log = fit_log_decrement(bb, omega=soft.omega_n)
            out.locked.append(LockedDecay(name=_trial_of(entry).name, omega_n=soft.omega_n, omega_n_se=soft.omega_n_se,
                                          zeta1=quad.zeta1, zeta1_se=quad.zeta1_se, hat_delta2=quad.hat_delta2,
                                          hat_delta2_se=quad.hat_delta2_se, zeta_log=log.zeta,
                                          extrema=int(bb.time_s.size), backbone=bb, fits=(soft, quad, log)))
        except DataError as exc:
            out.locked.append(_locked_fallback(entry, _trial_of(entry).time_s, theta,
                                               f"too few extrema for the backbone ({exc.expected}, found {exc.found})"))
    for entry in rig.trials_of_kind("slider"):
        X = measured_states(entry, geometric, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        x = X[:, 0].copy()
        x[~np.isfinite(_trial_of(entry).marker(rig.slider_marker)).all(axis=1)] = np.nan
        try:
            bb = peak_backbone(_trial_of(entry).time_s, x)
            freqs = 2 * math.pi * bb.frequency_hz[np.isfinite(bb.frequency_hz)]
            omega_r = float(np.median(freqs))
            coul = fit_coulomb_damping(bb, omega_r, g=g)
            # the backbone frequencies scatter; the standard error of their median stands for that of Omega_r
            omega_r_se = 1.2533 * float(np.std(freqs)) / math.sqrt(max(freqs.size, 1))
            out.slider.append(SliderDecay(name=_trial_of(entry).name, omega_r=omega_r, omega_r_se=omega_r_se,
                                          zeta1=coul.zeta1, zeta1_se=coul.zeta1_se, mu=coul.mu, mu_se=coul.mu_se,
                                          extrema=int(bb.time_s.size), backbone=bb, fits=(coul,)))
        except DataError as exc:
            out.slider.append(_slider_fallback(entry, _trial_of(entry).time_s, x, g,
                                               f"too few extrema for the backbone ({exc.expected}, found {exc.found})"))
    return out


def _gravity(rig: Rig) -> float:
    g = rig.known.get("g")
    return 9.81 if g is None else g.value


def classical_calibration(rig: Rig, *, geometric: GeometricCalibration | None = None,
                          plots: str | Path | None = None) -> Calibration:
    """The paper's section 4.1 procedure on a rig's locked and slider decays.

    Parameters
    ----------
    rig : Rig
    geometric : GeometricCalibration, optional
        Computed when not given.
    plots : str or Path, optional
        Folder for the backbone plots (paper Figs. 2b-c and 3b-c).

    Raises
    ------
    DataError
        When the rig has no locked or no slider trial, or a decay has fewer
        than two extrema (naming the trial file). A decay with too few
        extrema for its backbone falls back (:func:`analyse_decays`) and says
        so in ``warnings``.
    """
    t0 = time.perf_counter()
    geo = geometric or calibrate_geometry(rig)
    if not rig.trials_of_kind("locked"):
        raise DataError(rig.path, "[[trial]]", "a locked trial (omega_s, zeta_theta, delta2 come from it)", "none")
    if not rig.trials_of_kind("slider"):
        raise DataError(rig.path, "[[trial]]", "a slider trial (Omega_r, zeta_r, mu come from it)", "none")
    dec = analyse_decays(rig, geo)
    g = _gravity(rig)
    omega_s, omega_s_se = _weighted([d.omega_n for d in dec.locked], [d.omega_n_se for d in dec.locked])
    zeta1, zeta1_se = _weighted([d.zeta1 for d in dec.locked], [d.zeta1_se for d in dec.locked])
    d2, d2_se = _weighted([d.hat_delta2 for d in dec.locked], [d.hat_delta2_se for d in dec.locked])
    omega_r, omega_r_se = _weighted([d.omega_r for d in dec.slider], [d.omega_r_se for d in dec.slider])
    zr, zr_se = _weighted([d.zeta1 for d in dec.slider], [d.zeta1_se for d in dec.slider])
    mu, mu_se = _weighted([d.mu for d in dec.slider], [d.mu_se for d in dec.slider])
    warnings = list(geo.notes) + dec.notes
    known = rig.known
    if "alpha" in known:
        alpha, alpha_std = known["alpha"].value, known["alpha"].std
        alpha_status = "fixed" if known["alpha"].fixed else "prior"
    else:
        alpha, alpha_std, alpha_status = _DEFAULT_ALPHA, None, "assumed"
        warnings.append(f"alpha is not seen by the decoupled decays and [known] gives none: assumed {alpha} "
                        "(the paper's value); beta, gamma follow from it")
    L = geo.L_m
    if not math.isfinite(L):
        raise DataError(rig.path, "markers", "the slider marker on a locked or coupled trial (L comes from it)",
                        "none")
    beta = g * alpha / (omega_s**2 * L)
    ratio = omega_r / omega_s
    gamma = omega_r**2 * L / g  # = ratio^2 alpha / beta: independent of the assumed alpha
    eta = 2 * zr * ratio
    zeta1 = max(zeta1, 0.0)
    d2 = max(d2, 0.0)
    mu = max(mu, 0.0)
    zr = max(zr, 0.0)
    try:
        params = NondimensionalParameters(alpha=alpha, beta=beta, gamma=gamma, delta1=2 * zeta1, delta2=d2,
                                          eta=max(eta, 0.0), mu=mu, omega_s=omega_s, L=L)
    except DataError as exc:
        raise DataError(rig.path, exc.field, f"{exc.expected} from the decoupled decays", exc.found) from None
    rel_ratio_se = math.hypot(omega_r_se / omega_r, omega_s_se / omega_s)
    std = {"alpha": alpha_std, "beta": None if alpha_std is None else beta * alpha_std / alpha,
           "gamma": gamma * 2 * omega_r_se / omega_r,
           "delta1": 2 * zeta1_se, "delta2": d2_se, "eta": 2 * math.hypot(zr_se * ratio, zr * ratio * rel_ratio_se),
           "mu": mu_se, "omega_s": omega_s_se, "L": None}
    for name, rel in SYSTEMATIC.items():
        if std.get(name) is not None:
            std[name] = math.hypot(std[name], rel * abs(getattr(params, name)))
    status = {n: "free" for n in PARAMETER_NAMES}
    status.update(alpha=alpha_status, beta="derived", gamma="derived", eta="derived", L="markers")
    zq_se = zr_se
    derived = params.derived()
    derived_std = {"zeta_theta": std["delta1"] / 2, "zeta_q": math.hypot(zq_se, SYSTEMATIC["eta"] * zr),
                   "omega_q_over_omega_theta": ratio * rel_ratio_se * math.sqrt(2), "Omega_r": omega_r_se}
    if plots is not None:
        plot_decays(dec, plots)
    details = {
        "locked": [{"trial": d.name, "omega_n": d.omega_n, "zeta_theta_line": d.zeta1, "hat_delta2": d.hat_delta2,
                    "zeta_theta_log_fit": d.zeta_log, "extrema": d.extrema, "method": d.method} for d in dec.locked],
        "slider": [{"trial": d.name, "Omega_r": d.omega_r, "zeta_r": d.zeta1, "mu": d.mu, "extrema": d.extrema,
                    "method": d.method} for d in dec.slider],
    }
    used = [e for e in rig.trials if e.kind in ("locked", "slider")]
    fit = FitInfo(status=Status(Outcome.SUCCESS, solver="backbone", detail="backbone fits done"), success=True,
                  iterations=0, wall_s=time.perf_counter() - t0, trials=tuple(str(e.file) for e in used),
                  details=details)
    return Calibration(rig=rig.name,
                       markers={"pendulum": rig.pendulum_marker, "slider": rig.slider_marker},
                       method="classical", parameters=params, std=std, derived=derived,
                       derived_std={k: derived_std[k] for k in DERIVED_NAMES}, geometry=geo.geometry,
                       marker_sigma_mm=geo.marker_sigma_mm, fit=fit, g=g, rods=geo.rods, status_of=status,
                       warnings=tuple(warnings), encoder=geo.encoder)


def plot_decays(dec: DecayAnalysis, folder: str | Path) -> list[Path]:
    """Backbone PNGs: ``backbone_<trial>.png`` (paper Figs. 2b-c and 3b-c)."""
    from pendulum_rig.atomic import make_dirs

    folder = make_dirs(folder)
    out = []
    d: LockedDecay | SliderDecay
    for d in dec.locked:
        if d.backbone is not None:
            out.append(plot_backbone(d.backbone, folder / f"backbone_{d.name}.png", title=f"{d.name}: locked pendulum",
                                     fits=d.fits, amplitude_label="amplitude (rad)"))
    for d in dec.slider:
        if d.backbone is not None:
            out.append(plot_backbone(d.backbone, folder / f"backbone_{d.name}.png",
                                     title=f"{d.name}: slider on the horizontal rod", fits=d.fits,
                                     amplitude_label="amplitude (m)"))
    return out
