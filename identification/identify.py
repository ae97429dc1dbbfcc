"""``identify``: one verb from a rig manifest to a calibration.

    calibration = identify(read_rig("rig.toml"), method="shooting")

The shooting method starts from the classical backbone calibration and the
geometric calibration, then fits all trials jointly (:mod:`.shooting`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from pendulum_rig import GEOMETRY_NAMES, PARAMETER_NAMES, DataError, NondimensionalParameters, Rig, read_rig
from pendulum_rig.errors import SolverError
from pendulum_rig.manifest import Known
from pendulum_rig.progress import ProgressOption, Steps, check_progress

from .classical import classical_calibration
from .geometric import EncoderAlignment, GeometricCalibration, _trial_of, calibrate_geometry, measured_states
from ._shooting_profile import Z95, shifted
from .noise import NO_COUPLED_TRIAL, process_noise as fit_process_noise, warm_kernels
from .result import DERIVED_NAMES, Calibration, FitInfo
from .shooting import ParameterSpec, ShootingOptions, ShootingProblem, ShootingSolution, TrialData

log = logging.getLogger(__name__)

__all__ = ["identify", "parameter_spec", "build_problem", "METHODS", "needed_kinds", "check_trial_kinds"]

#: The identification methods (``identify(method=...)``).
Method = Literal["shooting", "classical"]
METHODS: tuple[str, ...] = get_args(Method)
_MASS_NAMES = ("M", "Rc", "Jc", "m", "Ic")
# a pair is "not separated" when nearly collinear AND one of them is loose: a
# correlation alone also flags well-determined pairs (delta1-delta2 reach -0.997
# on the sample rig with both known to under 1 %)
_CORRELATION_WARN = 0.995
_LOOSE_REL_STD = 0.05
#: Which trial kinds carry the information about each parameter (MODEL.md): what a
#: poorly determined parameter's warning points at.
_INFORMED_BY = {
    "alpha": ("coupled",), "beta": ("coupled",), "gamma": ("slider", "coupled"),
    "delta1": ("locked", "coupled"), "delta2": ("locked", "coupled"),
    "eta": ("slider", "coupled"), "mu": ("slider", "coupled"),
    "omega_s": ("locked", "coupled"), "L": ("locked", "coupled"),
}


def _which_trials(rig: Rig, name: str, sigma_mm: float) -> str:
    kinds = _INFORMED_BY.get(name, ())
    entries = [e for e in rig.trials if e.kind in kinds]
    if not entries:
        return f"no {' or '.join(kinds)} trial in the rig informs it"
    parts = [f"{_trial_of(e).name} ({e.kind}, {_trial_of(e).duration_s:.1f} s)" for e in entries]
    return (f"it is identified by {', '.join(parts)} at {sigma_mm:.2f} mm marker noise: "
            f"a longer or less noisy {' or '.join(kinds)} trial would determine it")


def _nondim_from_masses(v: dict[str, Any], L: float) -> dict[str, float]:
    I0 = v["Jc"] + v["M"] * v["Rc"] ** 2 + v["Ic"]
    It = I0 + v["m"] * L**2
    return {"alpha": v["m"] * L**2 / It, "beta": v["m"] * L / (v["M"] * v["Rc"] + v["m"] * L)}


def parameter_spec(known: dict[str, Known], initial: NondimensionalParameters) -> ParameterSpec:
    """Turn a manifest's ``[known]`` table into the fit's fixed values and priors.

    Nondimensional names and ``g`` are used as given. Physical mass names
    enter through ``alpha`` and ``beta``: all five of ``M, Rc, Jc, m, Ic``
    are needed (at the initial ``L``; standard deviations propagated to first
    order). Other physical names need more scales than the fit has and are
    refused with a clear error.

    Parameters
    ----------
    known : dict of str to Known
        The manifest's ``[known]`` entries (fixed values or priors).
    initial : NondimensionalParameters
        The starting values of the free parameters.
    """
    fixed: dict[str, float] = {}
    priors: dict[str, Any] = {}  # name -> (mean, std), as ParameterSpec.priors
    g: float | None = 9.81
    physical = {k: v for k, v in known.items() if k not in PARAMETER_NAMES and k != "g"}
    for name, entry in known.items():
        if name == "g":
            if entry.fixed:
                g = entry.value
            else:
                g = None
                priors["g"] = (entry.value, entry.std)
        elif name in PARAMETER_NAMES:
            if entry.fixed:
                fixed[name] = entry.value
            else:
                priors[name] = (entry.value, entry.std)
    if physical:
        unusable = sorted(set(physical) - set(_MASS_NAMES))
        if unusable:
            raise DataError(None, "known." + ", known.".join(unusable),
                            "nondimensional names, g, or the mass set M, Rc, Jc, m, Ic",
                            "physical names the fit cannot map without more scales")
        missing = sorted(set(_MASS_NAMES) - set(physical))
        if missing:
            raise DataError(None, "known", "all five mass names M, Rc, Jc, m, Ic (they set alpha and beta)",
                            "missing " + ", ".join(missing))
        values = {k: physical[k].value for k in _MASS_NAMES}
        nd = _nondim_from_masses(values, initial.L)
        var = {"alpha": 0.0, "beta": 0.0}
        for k in _MASS_NAMES:
            std_k = physical[k].std
            if std_k is None:  # fixed
                continue
            h = 1e-6 * max(abs(values[k]), 1e-9)
            bumped = _nondim_from_masses({**values, k: values[k] + h}, initial.L)
            for n in var:
                var[n] += ((bumped[n] - nd[n]) / h * std_k) ** 2
        for n in ("alpha", "beta"):
            if n in fixed or n in priors:
                raise DataError(None, f"known.{n}", f"{n} either directly or through the masses", "both given")
            if var[n] == 0.0:
                fixed[n] = nd[n]
            else:
                priors[n] = (nd[n], math.sqrt(var[n]))
    init = initial.to_dict()
    init.update(fixed)
    for n, (mean, _) in priors.items():
        if n != "g":
            init[n] = mean
    return ParameterSpec(initial=NondimensionalParameters(**init), fixed=fixed, priors=priors, g=g)


def _trial_data(rig: Rig, geo: GeometricCalibration) -> list[TrialData]:
    out = []
    for entry in rig.trials:
        tr = _trial_of(entry)
        markers = {}
        if entry.kind == "slider":
            markers["rod"] = tr.marker(rig.slider_marker)
        else:
            if rig.pendulum_marker and rig.pendulum_marker in tr.markers:
                markers["pendulum"] = tr.markers[rig.pendulum_marker]
            if rig.slider_marker in tr.markers:
                markers["slider"] = tr.markers[rig.slider_marker]
        X0 = measured_states(entry, geo, pendulum_marker=rig.pendulum_marker, slider_marker=rig.slider_marker)
        out.append(TrialData(name=tr.name, kind=entry.kind, time_s=tr.time_s, markers=markers, initial_states=X0))
    names = [t.name for t in out]
    if len(set(names)) != len(names):
        raise DataError(rig.path, "trial", "trial files with distinct names", f"names {names}")
    return out


def build_problem(rig: Rig, *, options: ShootingOptions = ShootingOptions(),
                  initial: Calibration | None = None,
                  geometric: GeometricCalibration | None = None) -> ShootingProblem:
    """The joint NLP of a rig, initialised from the classical and geometric calibrations.

    Parameters
    ----------
    rig : Rig
        The rig with its calibration trials.
    options : ShootingOptions, keyword-only
    initial : Calibration, optional, keyword-only
        Starting parameters (default: the classical calibration's).
    geometric : GeometricCalibration, optional, keyword-only
        The geometric stage's result, if already computed.
    """
    rig = rig.calibration_rig()
    geo = geometric or calibrate_geometry(rig)
    start = initial or classical_calibration(rig, geometric=geo)
    p0 = start.parameters
    if math.isfinite(geo.L_m):
        # L from the markers is direct; the backbones only see it through g
        p0 = p0.replace(L=geo.L_m)
    try:
        spec = parameter_spec(rig.known, p0)
    except DataError as exc:
        # parameter_spec sees only the [known] table: name the manifest it came from
        if exc.file is not None:
            raise
        raise DataError(rig.path, exc.field, exc.expected, exc.found) from None
    if spec.g is not None and spec.derived_name() == "beta":
        init = spec.initial
        beta = spec.g * init.alpha / (init.omega_s**2 * init.L)
        if not 0 < beta < 1:
            raise DataError(rig.path, "known", "a consistent initial guess (0 < beta < 1 from g, alpha, omega_s, L)",
                            f"beta = {beta:.4g}")
        spec = ParameterSpec(initial=init.replace(beta=beta), fixed=spec.fixed, priors=spec.priors, g=spec.g)
    trials = _trial_data(rig, geo)
    rods = geo.rods
    slider = [t for t in trials if t.kind == "slider"]
    if slider and any(t.kind != "slider" for t in trials):
        spec, rods = _slider_prefit(slider, spec, rods, geo.marker_sigma_mm, options)
    return ShootingProblem(trials, spec, geo.geometry if any(t.kind != "slider" for t in trials) else None,
                           rods, geo.marker_sigma_mm, options=options)


#: What the slider on the horizontal rod sees (paper Eq. 13): its frequency (gamma, with the
#: others held), its linear damping and its Coulomb friction.
_SLIDER_FREE = ("gamma", "eta", "mu")


def _slider_prefit(slider: list[TrialData], spec: ParameterSpec, rods: dict[str, Any], sigma_mm: float,
                   options: ShootingOptions) -> tuple[ParameterSpec, dict[str, Any]]:
    """The joint fit's start refined by a fit of the slider-on-rod trials alone.

    The backbone's Coulomb hyperbola separates viscous and Coulomb damping
    poorly from a few extrema (on a heavy-friction rig it gave ``mu`` -68 %
    and ``eta`` x 3.9, from which the joint fit diverged); the same multiple
    shooting on the slider trials alone (a few seconds of data, two states:
    a second's work) fixes ``gamma``, ``eta``, ``mu`` and the rods first.
    The parameters it cannot see are held; a failed pre-fit leaves the start
    as it was.
    """
    held = {n: v for n, v in spec.initial.to_dict().items() if n not in _SLIDER_FREE}
    held.update({n: v for n, v in spec.fixed.items()})
    sub = ParameterSpec(initial=spec.initial, fixed=held,
                        priors={n: v for n, v in spec.priors.items() if n in _SLIDER_FREE}, g=None)
    opts = dataclasses.replace(options, bias_correction=False, hessian="gauss-newton")
    try:
        # a start for the joint fit, not a step of its own: silent
        sol = ShootingProblem(slider, sub, None, rods, sigma_mm, options=opts).solve(raise_on_failure=False,
                                                                                   uncertainty=False, progress=False)
    except (SolverError, DataError):
        return spec, rods
    if not sol.success:
        return spec, rods
    start = spec.initial.replace(**{n: getattr(sol.parameters, n) for n in _SLIDER_FREE if n not in spec.fixed})
    return dataclasses.replace(spec, initial=start), {**rods, **sol.rods}


def _fit_phases(sol: ShootingSolution, before: dict[str, float]) -> dict[str, float]:
    """The wall time of every phase of a shooting identification, s, in the order they ran.

    ``before``: the phases ahead of the fit (geometry, classical, build: the
    NLP's construction with the slider pre-fit and any kernel compilation);
    then each eps stage of the fit (``fit eps=1e-02``; an IPOPT stage's NLP
    build included), the bias correction's non-smooth reference simulation and
    its refit, and the covariance. The process noise is added after it has run.
    """
    phases = dict(before)
    for st in sol.stages:
        if st.get("stage") == "bias":
            phases["bias reference simulation"] = float(st.get("reference_s", 0.0))
            phases["bias refit"] = float(st["wall_s"])
        else:
            phases[f"fit eps={st['eps']:.0e}"] = float(st["wall_s"])
    timings = dict(getattr(sol, "timings", {}))
    for key in ("covariance", "intervals"):
        if key in timings:
            phases[key] = float(timings[key])
    return phases


def _calibration_from_solution(rig: Rig, sol: ShootingSolution, problem: ShootingProblem,
                               geo: GeometricCalibration, wall_s: float,
                               phases: dict[str, float] | None = None) -> Calibration:
    p = sol.parameters
    spec = problem.spec
    share = problem.options.bias_std_fraction
    bias = dict(zip(PARAMETER_NAMES, sol.bias, strict=True)) if sol.bias is not None else {}
    std: dict[str, float | None] = {}
    status_of: dict[str, str] = {}
    warnings: list[str] = []
    for i, name in enumerate(PARAMETER_NAMES):
        if name in spec.fixed:
            status_of[name], std[name] = "fixed", None
        elif name in sol.at_bounds:
            status_of[name], std[name] = sol.at_bounds[name], None
        else:
            status_of[name] = ("derived" if name == problem.derived else
                               "prior" if name in spec.priors else "free")
            if sol.cov_params is None:
                std[name] = None
            else:
                # the noise's share and a share of the model's bias (what the correction may have missed)
                std[name] = float(math.hypot(math.sqrt(max(sol.cov_params[i, i], 0.0)), share * bias.get(name, 0.0)))
    derived = p.derived()
    d_bias = {}
    if sol.model_parameters is not None and sol.bias is not None:
        d_model = sol.model_parameters.derived()
        d_bias = {k: derived[k] - d_model[k] for k in DERIVED_NAMES}
    derived_std = {k: (None if sol.cov_derived is None else
                       float(math.hypot(math.sqrt(max(sol.cov_derived[j, j], 0.0)), share * d_bias.get(k, 0.0))))
                   for j, k in enumerate(DERIVED_NAMES)}
    corr = {}
    if sol.correlation is not None:
        names = list(sol.free_names)
        corr = {"names": names, "matrix": np.round(sol.correlation, 4).tolist()}
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                c = sol.correlation[a, b]
                loose = [n for n in (names[a], names[b])
                         if std.get(n) is not None and std[n] > _LOOSE_REL_STD * abs(getattr(p, n))]
                if abs(c) > _CORRELATION_WARN and loose:
                    warnings.append(f"{names[a]} and {names[b]} cannot be separated by these data (correlation "
                                    f"{c:+.3f}); add a prior for one of them under [known]")
    elif sol.success:
        warnings.append("the parameter covariance could not be computed (singular: some parameter is not "
                        "determined by these data)")
    for name, s in std.items():
        v = getattr(p, name)
        if s is not None and v != 0 and s > 0.5 * abs(v):
            warnings.append(f"{name} is poorly determined: std {s:.3g} against value {v:.3g}; "
                            + _which_trials(rig, name, sol.sigma_mm))
    interval_95, interval_method = _intervals_95(p, std, status_of, sol, share * np.asarray(
        sol.bias if sol.bias is not None else np.zeros(len(PARAMETER_NAMES))))
    for name, where in sol.at_bounds.items():
        iv = interval_95.get(name)
        warnings.append(f"{name} ended {where}: no std; its 95 % interval is [{iv[0]:.3g}, {iv[1]:.3g}] "
                        f"({interval_method[name]})" if iv is not None else
                        f"{name} ended {where} (reported without a variance or an interval)")
    if problem.options.bias_correction and sol.bias is None and sol.success:
        warnings.append(f"the smoothed model's bias was not corrected ({sol.bias_status}): the parameters are the "
                        "smoothed model's fit and their std leave its bias out")
    if sol.note:
        warnings.append(sol.note)
    warnings += list(geo.notes)
    encoder = _encoder_from_fit(rig, sol, geo)
    fit = FitInfo(status=sol.status, success=sol.success, iterations=sol.iterations, wall_s=wall_s,
                  trials=tuple(str(e.file) for e in rig.trials), cost=sol.cost,
                  details={"stages": list(sol.stages), "residual_rms_mm": sol.residual_rms_mm,
                           "observations": sol.n_observations, "hessian": problem.options.hessian,
                           "substeps": problem.substeps, "bias": bias, "bias_status": sol.bias_status,
                           "bias_std_fraction": share, "timings": dict(getattr(sol, "timings", {})),
                           "phases_s": _fit_phases(sol, phases or {}), "interval_method": interval_method})
    covariance = {}
    if sol.cov_model is not None:
        # the noise's covariance and, on the diagonal, the share of the model's bias (as in std)
        extra = np.zeros(len(PARAMETER_NAMES) + len(GEOMETRY_NAMES))
        if sol.bias is not None:
            extra[:len(PARAMETER_NAMES)] = share * np.asarray(sol.bias)
            extra[len(PARAMETER_NAMES):] = share * np.asarray(sol.geometry_bias)
        C = sol.cov_model + np.diag(extra**2)
        covariance = {"names": list(PARAMETER_NAMES + GEOMETRY_NAMES), "matrix": (0.5 * (C + C.T)).tolist()}
    model = dataclasses.replace(problem.options.model, eps=sol.eps)   # the smoothing the fit ended at
    return Calibration(rig=rig.name,
                       markers={"pendulum": rig.pendulum_marker, "slider": rig.slider_marker},
                       method="shooting", parameters=p, std=std, derived=derived,
                       derived_std=derived_std, geometry=sol.geometry or geo.geometry, marker_sigma_mm=sol.sigma_mm,
                       fit=fit, g=spec.g if spec.g is not None else p.g_implied, rods=sol.rods, correlation=corr,
                       status_of=status_of, warnings=tuple(warnings), encoder=encoder, model=model,
                       substeps=problem.substeps, covariance=covariance, trial_states=sol.states,
                       interval_95=interval_95)


def _intervals_95(p: NondimensionalParameters, std: dict[str, float | None], status_of: dict[str, str],
                  sol: ShootingSolution | None, bias_share: np.ndarray | None = None
                  ) -> tuple[dict[str, tuple[float, float] | None], dict[str, str]]:
    """Every parameter's reported 95 % interval and how it was found.

    The fit's own (:mod:`identification._shooting_profile`: profile or Wald, of
    the fitted model) moved to the bias-corrected value and widened by the bias
    share (``bias_share``, the std's); else ``value +- 1.96 std`` (the derived
    parameter, the classical method); ``(value, value)`` for a fixed one. Every
    parameter is positive (``alpha`` and ``beta`` below 1): the ends are kept there.
    """
    fitted = sol.model_parameters if sol is not None and sol.model_parameters is not None else p
    out: dict[str, tuple[float, float] | None] = {}
    how: dict[str, str] = {}
    for i, name in enumerate(PARAMETER_NAMES):
        v = float(getattr(p, name))
        iv = sol.intervals.get(name) if sol is not None else None
        if status_of.get(name) == "fixed":
            out[name], how[name] = (v, v), "fixed"
        elif iv is not None:
            b = float(bias_share[i]) if bias_share is not None else 0.0
            out[name], how[name] = shifted(iv, float(getattr(fitted, name)), v, b, 0.0), iv.method
        elif std.get(name) is not None:
            s = float(std[name])  # type: ignore[arg-type]  # (not None: checked)
            out[name], how[name] = (max(v - Z95 * s, 0.0), v + Z95 * s), "wald"
        else:
            out[name], how[name] = None, "none (no covariance)"
        if out[name] is not None and name in ("alpha", "beta"):
            lo, hi = out[name]  # type: ignore[misc]
            out[name] = (lo, min(hi, 1.0))
    return out, how


def _encoder_from_fit(rig: Rig, sol: ShootingSolution, geo: GeometricCalibration) -> EncoderAlignment | None:
    """The reference channel's zero offset against the joint fit's angles.

    The geometric calibration aligns the reference with each frame's marker
    angle, whose noise (marker noise over the marker's radius) leaves the
    offset uncertain by ~1e-4 rad on a noisy rig with a short pendulum; the
    fitted angles carry the whole model's information, so the offset is taken
    again against them (the sign is the geometric calibration's: the fit's
    geometry is already in the reference's sign).
    """
    if geo.encoder is None:
        return None
    diffs = []
    for entry in rig.trials:
        states = sol.states.get(_trial_of(entry).name)
        if entry.kind not in ("locked", "coupled") or states is None:
            continue
        angle = rig.encoder_angle(_trial_of(entry))
        assert angle is not None  # geo.encoder: the rig has a reference channel
        t_ref, theta_ref = angle
        ref = np.interp(_trial_of(entry).time_s, t_ref, theta_ref)
        diffs.append(ref - states[:, 0])
    if not diffs:
        return geo.encoder
    d = np.concatenate(diffs)
    d = d[np.isfinite(d)]
    offset = float(np.mean(d))
    return dataclasses.replace(geo.encoder, offset_rad=offset, rms_rad=float(np.sqrt(np.mean((d - offset) ** 2))))


def identify(rig: Rig | str | os.PathLike[str], *, method: Method = "shooting",
             options: ShootingOptions = ShootingOptions(), process_noise: bool = True,
             plots: str | Path | None = None, progress: ProgressOption = None) -> Calibration:
    """Identify a rig's parameters from its calibration trials.

    Parameters
    ----------
    rig : Rig, str or path-like
        A validated rig (:func:`pendulum_rig.read_rig`), or the path of its
        manifest (``rig.toml``), read here.
    method : {"shooting", "classical"}, keyword-only
        The joint multiple-shooting fit, or the paper's backbone procedure alone.
    options : ShootingOptions, keyword-only
    process_noise : bool, default True, keyword-only
        After the fit, choose the estimators' process-noise level on the
        coupled trials (:func:`identification.process_noise`: maximum EKF
        innovation likelihood), so that the calibration is complete for
        :func:`mhe.estimate`. ``False`` skips it (a calibration for its
        parameters only; a few seconds less). The level needs a coupled trial:
        without one the rig is refused (:func:`check_trial_kinds`).
    plots : str or Path, optional
        Folder for PNGs: the backbones, each trial's fit over its data and its residuals.
    progress : callable(str), bool or None, default None, keyword-only
        One line per step and per solver iteration (cost and infeasibility), to
        logging (the ``identification`` loggers, INFO) and to a callable; ``None``
        adds a bar over the steps where a person watches (a terminal, a notebook),
        ``True`` always, ``False`` is silent (:data:`pendulum_rig.progress.ProgressOption`).

    Returns
    -------
    Calibration

    Raises
    ------
    DataError
        Bad manifest or trials, or trials that cannot identify what is asked:
        a rig without the trial kinds the method needs (:func:`needed_kinds`:
        locked and slider for both; coupled for the shooting fit's alpha
        unless ``[known]`` gives it, and for the process noise), named.
    TypeError
        `rig` is neither a :class:`~pendulum_rig.Rig` nor a path.
    SolverError
        The joint fit did not converge (status and the last iterate's figures).
    """
    rig = _as_rig(rig)
    if method not in METHODS:
        raise DataError(rig.path, "method", " | ".join(METHODS), repr(method))
    rig = rig.calibration_rig()              # the manifest's logs are for estimation, not identification
    check_trial_kinds(rig, method, process_noise=process_noise)
    noise = process_noise and bool(rig.trials_of_kind("coupled"))
    steps = ["geometry", "classical"] + (["joint fit"] if method == "shooting" else []) + (["process noise"] * noise)
    with Steps(check_progress(progress), "identify", steps, logger=log) as st:
        return _identify(rig, method, options, process_noise, plots, st)


#: What each calibration trial kind gives the identification (the README's table).
TRIAL_KIND_GIVES = {"locked": "omega_s, delta1, delta2", "slider": "gamma, eta, mu",
                    "coupled": "alpha and beta, the coupling, unless [known] gives alpha",
                    "process noise": "the estimators' process noise"}


def needed_kinds(rig: Rig, method: Method, *, process_noise: bool = True) -> dict[str, str]:
    """The calibration trial kinds `method` needs on `rig`, each with what it gives.

    Both methods start from the backbones of the decoupled decays: a ``locked``
    trial (``omega_s``, ``delta1``, ``delta2``) and a ``slider`` trial
    (``gamma``, ``eta``, ``mu``). The joint fit (``shooting``) needs a
    ``coupled`` trial for ``alpha`` (with ``g``, ``beta``): the decoupled
    decays do not see the coupling, and without one ``alpha`` runs to its
    bound; only an ``alpha`` in ``[known]`` (a value or a prior) makes it
    optional. The classical method takes ``alpha`` from ``[known]`` or the
    paper's value. The process noise (``process_noise=True``) is chosen on the
    coupled trials, whatever the method.
    """
    need = {"locked": TRIAL_KIND_GIVES["locked"], "slider": TRIAL_KIND_GIVES["slider"]}
    gives = []
    if method == "shooting" and "alpha" not in rig.known:
        gives.append(TRIAL_KIND_GIVES["coupled"])
    if process_noise:
        gives.append(TRIAL_KIND_GIVES["process noise"])
    if gives:
        need["coupled"] = "; ".join(gives)
    return need


def check_trial_kinds(rig: Rig, method: Method, *, process_noise: bool = True) -> None:
    """Refuse a rig without the calibration trial kinds `method` needs (:func:`needed_kinds`), naming them.

    Raises
    ------
    DataError
        Naming the manifest: ``[[trial]]: expected the trial kinds the shooting
        identification needs: ..., found no coupled trial (kinds: locked, slider)``.
    """
    need = needed_kinds(rig, method, process_noise=process_noise)
    have = {e.kind for e in rig.trials}
    missing = [k for k in need if k not in have]
    if not missing:
        return
    listed = ", ".join(f"{k} ({v})" for k, v in need.items())
    raise DataError(rig.path, "[[trial]]", f"the trial kinds the {method} identification needs: {listed}",
                    f"no {' and no '.join(missing)} trial (kinds: {', '.join(sorted(have)) or 'none'})")


def _as_rig(rig: object) -> Rig:
    if isinstance(rig, Rig):
        return rig
    if isinstance(rig, (str, os.PathLike)):
        return read_rig(rig)
    raise TypeError(f"identify: rig: expected a pendulum_rig.Rig or the path of a rig manifest (.toml), "
                    f"found {type(rig).__name__}")


def _identify(rig: Rig, method: Method, options: ShootingOptions, process_noise: bool, plots: str | Path | None,
              st: Steps) -> Calibration:
    say = st.say
    t0 = time.perf_counter()
    st.step("geometry")
    geo = calibrate_geometry(rig)
    phases = {"geometry": time.perf_counter() - t0}
    say(f"geometric calibration: pivot {np.round(geo.geometry.pivot_mm, 2).tolist()} mm, "
        f"L {1000 * geo.L_m:.2f} mm, marker noise {geo.marker_sigma_mm:.3f} mm")
    st.step("classical")
    t1 = time.perf_counter()
    classical = classical_calibration(rig, geometric=geo, plots=plots)
    phases["classical"] = time.perf_counter() - t1
    say("classical calibration: " + ", ".join(f"{k} = {v:.5g}" for k, v in classical.parameters.to_dict().items()))
    for kind in ("locked", "slider"):
        for d in classical.fit.details.get(kind, ()):
            if d["method"] != "backbone":
                say("  " + d["method"])
    if method == "classical":
        interval_95, how = _intervals_95(classical.parameters, classical.std, classical.status_of, None)
        classical = _with_phases(dataclasses.replace(classical, interval_95=interval_95), phases)
        classical = dataclasses.replace(classical, fit=dataclasses.replace(
            classical.fit, details={**classical.fit.details, "interval_method": how}))
        return _with_process_noise(classical, rig, process_noise, st)
    st.step("joint fit")
    t1 = time.perf_counter()
    problem = build_problem(rig, options=options, initial=classical, geometric=geo)
    phases["build"] = time.perf_counter() - t1
    say(f"joint fit: {problem.nV} variables, {problem.ng} constraints, {problem.n_residuals} residuals, "
        f"Hessian {options.hessian}")
    # the process-noise search's kernels compiled on the other core while the fit runs (1.4 s on a first run)
    warm = (warm_kernels(dataclasses.replace(classical, model=options.model))
            if process_noise and rig.trials_of_kind("coupled") else None)
    sol = problem.solve(progress=st.relay)     # the fit logs its iterations itself
    calibration = _calibration_from_solution(rig, sol, problem, geo, time.perf_counter() - t0, phases)
    if plots is not None:
        from .plots import plot_fit

        plot_fit(rig, calibration, plots)
    if warm is not None:
        warm.join()
    return _with_process_noise(calibration, rig, process_noise, st)


def _with_process_noise(calibration: Calibration, rig: Rig, wanted: bool, st: Steps) -> Calibration:
    """The calibration with its process-noise level (the coupled trials' maximum likelihood)."""
    if not wanted:
        return calibration
    if not rig.trials_of_kind("coupled"):
        st.say(f"note: {NO_COUPLED_TRIAL}")
        return calibration
    st.step("process noise")
    t0 = time.perf_counter()
    out = fit_process_noise(calibration, rig, progress=st.relay)   # its lines logged by identification.noise
    phases = dict(calibration.fit.details.get("phases_s", {}))
    phases["process noise"] = time.perf_counter() - t0
    return _with_phases(out, phases)


def _with_phases(calibration: Calibration, phases: dict[str, float]) -> Calibration:
    """The calibration with ``fit.details["phases_s"]`` set (a copy: the types are frozen)."""
    fit = dataclasses.replace(calibration.fit, details={**calibration.fit.details, "phases_s": dict(phases)})
    return dataclasses.replace(calibration, fit=fit)
