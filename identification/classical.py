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
from pathlib import Path

import numpy as np

from pendulum_rig import PARAMETER_NAMES, DataError, NondimensionalParameters, Rig

from .backbone import (
    fit_coulomb_damping,
    fit_log_decrement,
    fit_quadratic_damping,
    fit_softening,
    peak_backbone,
    plot_backbone,
)
from .geometric import GeometricCalibration, calibrate_geometry, measured_states
from .result import DERIVED_NAMES, Calibration, FitInfo

__all__ = ["classical_calibration", "DecayAnalysis", "analyse_decays"]

_DEFAULT_ALPHA = 0.073  # the paper's value, used only when [known] gives none

#: Systematic error bounds of the procedure itself, relative to the value:
#: harmonic balance is a first-order average and peak picking at ~10 samples
#: per slider cycle (100 Hz) biases the amplitudes. Measured on synthetic
#: decays with known damping (tests/test_backbone.py, tests/test_identification.py)
#: and folded into the reported standard deviations, so that "within 3 std" is
#: the procedure's own stated tolerance.
SYSTEMATIC = {"omega_s": 1e-4, "delta1": 0.02, "delta2": 0.05, "mu": 0.05, "gamma": 2e-3, "eta": 0.10}


class DecayAnalysis:
    """Backbones and fits of a rig's decoupled decays (kept for plots and reports)."""

    def __init__(self):
        self.locked = []  # (trial name, backbone, softening, quadratic, log)
        self.slider = []  # (trial name, backbone, coulomb)


def _weighted(values, ses):
    v = np.asarray(values, float)
    s = np.asarray(ses, float)
    if v.size == 1:
        return float(v[0]), float(s[0])
    w = 1.0 / np.maximum(s, 1e-300) ** 2
    return float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))


def analyse_decays(rig: Rig, geometric: GeometricCalibration) -> DecayAnalysis:
    """Backbone curves and their fits for every locked and slider trial."""
    out = DecayAnalysis()
    for entry in rig.trials_of_kind("locked"):
        X = measured_states(entry, geometric, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        theta = X[:, 0].copy()
        theta[~np.isfinite(entry.trial.marker(rig.pendulum_marker)).all(axis=1)] = np.nan
        try:
            bb = peak_backbone(entry.trial.time_s, theta)
            soft = fit_softening(bb)
            quad = fit_quadratic_damping(bb, soft.omega_n)
            log = fit_log_decrement(bb, omega=soft.omega_n)
        except DataError as exc:
            raise DataError(entry.file, exc.field, f"a locked decay long and clean enough for its backbone "
                            f"({exc.expected})", exc.found) from None
        out.locked.append((entry.trial.name, bb, soft, quad, log))
    for entry in rig.trials_of_kind("slider"):
        X = measured_states(entry, geometric, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        x = X[:, 0].copy()
        x[~np.isfinite(entry.trial.marker(rig.slider_marker)).all(axis=1)] = np.nan
        try:
            bb = peak_backbone(entry.trial.time_s, x)
            omega_r = 2 * math.pi * float(np.median(bb.frequency_hz[np.isfinite(bb.frequency_hz)]))
            coul = fit_coulomb_damping(bb, omega_r, _gravity(rig))
        except DataError as exc:
            raise DataError(entry.file, exc.field, f"a slider decay long and clean enough for its backbone "
                            f"({exc.expected})", exc.found) from None
        out.slider.append((entry.trial.name, bb, omega_r, coul))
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
        When the rig has no locked or no slider trial, or a decay is too short
        or noisy for its backbone (naming the trial file).
    """
    t0 = time.perf_counter()
    geo = geometric or calibrate_geometry(rig)
    if not rig.trials_of_kind("locked"):
        raise DataError(rig.path, "[[trial]]", "a locked trial (omega_s, zeta_theta, delta2 come from it)", "none")
    if not rig.trials_of_kind("slider"):
        raise DataError(rig.path, "[[trial]]", "a slider trial (Omega_r, zeta_r, mu come from it)", "none")
    dec = analyse_decays(rig, geo)
    g = _gravity(rig)
    omega_s, omega_s_se = _weighted([f[2].omega_n for f in dec.locked], [f[2].omega_n_se for f in dec.locked])
    zeta1, zeta1_se = _weighted([f[3].zeta1 for f in dec.locked], [f[3].zeta1_se for f in dec.locked])
    d2, d2_se = _weighted([f[3].hat_delta2 for f in dec.locked], [f[3].hat_delta2_se for f in dec.locked])
    omega_r = float(np.mean([s[2] for s in dec.slider]))
    # the backbone frequencies scatter; the standard error of their median stands for that of Omega_r
    freqs = np.concatenate([2 * math.pi * s[1].frequency_hz[np.isfinite(s[1].frequency_hz)] for s in dec.slider])
    omega_r_se = 1.2533 * float(np.std(freqs)) / math.sqrt(max(freqs.size, 1))
    zr, zr_se = _weighted([s[3].zeta1 for s in dec.slider], [s[3].zeta1_se for s in dec.slider])
    mu, mu_se = _weighted([s[3].mu for s in dec.slider], [s[3].mu_se for s in dec.slider])
    warnings = list(geo.notes)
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
        "locked": [{"trial": n, "omega_n": s.omega_n, "zeta_theta_line": q.zeta1, "hat_delta2": q.hat_delta2,
                    "zeta_theta_log_fit": lg.zeta, "extrema": int(bb.time_s.size)} for n, bb, s, q, lg in dec.locked],
        "slider": [{"trial": n, "Omega_r": w, "zeta_r": c.zeta1, "mu": c.mu, "extrema": int(bb.time_s.size)}
                   for n, bb, w, c in dec.slider],
    }
    encoder = None
    if geo.encoder is not None:
        encoder = {"sign": geo.encoder.sign, "offset_rad": geo.encoder.offset_rad, "rms_rad": geo.encoder.rms_rad}
    used = [e for e in rig.trials if e.kind in ("locked", "slider")]
    fit = FitInfo(status="backbone fits done", success=True, iterations=0, wall_s=time.perf_counter() - t0,
                  trials=tuple(str(e.file) for e in used), details=details)
    return Calibration(rig=rig.name,
                       markers={"pendulum": rig.pendulum_marker, "slider": rig.slider_marker},
                       method="classical", parameters=params, std=std, derived=derived,
                       derived_std={k: derived_std[k] for k in DERIVED_NAMES}, geometry=geo.geometry,
                       marker_sigma_mm=geo.marker_sigma_mm, fit=fit, g=g, rods=geo.rods, status_of=status,
                       warnings=tuple(warnings), encoder=encoder, model={})


def plot_decays(dec: DecayAnalysis, folder: str | Path) -> list[Path]:
    """Backbone PNGs: ``backbone_<trial>.png`` (paper Figs. 2b-c and 3b-c)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, bb, soft, quad, log in dec.locked:
        out.append(plot_backbone(bb, folder / f"backbone_{name}.png", title=f"{name}: locked pendulum",
                                 fits=(soft, quad, log), amplitude_label="amplitude (rad)"))
    for name, bb, _, coul in dec.slider:
        out.append(plot_backbone(bb, folder / f"backbone_{name}.png", title=f"{name}: slider on the horizontal rod",
                                 fits=(coul,), amplitude_label="amplitude (m)"))
    return out
