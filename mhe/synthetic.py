"""One synthetic rig end to end, scored against its truth: simulate, identify, estimate.

:func:`run_synthetic` takes a drawn rig (:func:`pendulum_rig.random_rig.random_rig`),
writes it as a lab would (C3D from the non-smooth simulator, marker
noise, dropouts, an encoder channel), identifies it from its calibration
trials exactly as ``pendulum-mhe identify`` does, estimates theta on its
held-out log from the slider marker alone and compares everything with the
truth:

* every identified parameter against the true one, in units of its reported
  standard deviation (the coverage of the uncertainty) and against the
  identification tolerances (:data:`TOLERANCES`);
* the geometry (pivot, marker offsets, ``L``) in millimetres, compared in the
  identification's convention (the pivot in the pendulum marker's plane, the
  slider's out-of-plane offset relative to that plane; offsets as lab vectors,
  so the sign of theta does not matter);
* theta against the truth expressed in the reference's convention (the
  encoder's sign and zero, which every output follows), its RMSE and the
  share of frames within two reported standard deviations.

The randomised-rig tests and ``scripts/coverage_study.py`` are built on it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import pandas as pd

from pendulum_rig import DataError, NondimensionalParameters, read_rig, read_trial, simulate_rig
from pendulum_rig.random_rig import RandomRig

if TYPE_CHECKING:
    from .estimate import Method

__all__ = ["TOLERANCES", "SyntheticRun", "run_synthetic", "truth_calibration"]

#: Identification tolerances (relative, of the quantity named) and the geometry's (mm): the
#: identification issue's, for the noisy sample-like rig. ``zeta_theta`` and ``zeta_q`` are
#: ``delta1 / 2`` and ``eta / (2 omega_q)``.
TOLERANCES = {"omega_s": 1e-3, "omega_q_over_omega_theta": 5e-3, "zeta_theta": 0.10, "delta2": 0.25,
              "zeta_q": 0.25, "mu": 0.20}
GEOMETRY_TOLERANCE_MM = 0.5
#: Absolute floors of the relative tolerances where the truth is near zero (mu = 0 is in the ranges).
_ABS_FLOOR = {"mu": 2e-3, "delta2": 1e-4, "zeta_q": 1e-4, "zeta_theta": 1e-5}


@dataclass(frozen=True)
class SyntheticRun:
    """Everything one synthetic rig gave, scored against its truth.

    Attributes
    ----------
    seed : int
    rig : dict
        What was drawn: frequency ratio, mu, damping ratios, L, rate, noise, yaw,
        marker offsets, encoder sign.
    error : str
        Empty when every step ran; else the step and its one-line error.
    parameters : pandas.DataFrame
        One row per parameter and derived quantity: ``truth``, ``value``,
        ``std``, ``z`` (error in std), ``rel_error``, ``tolerance``, ``within``
        (the tolerance, or a loose parameter the calibration says is loose:
        its std above the tolerance and the truth within 3 std), ``status``, and
        the calibration's 95 % interval ``low``, ``high`` with ``inside`` (the truth
        within ``[low, high]``): NaN, NaN and None where the calibration gives none
        (its ``interval_95`` covers the identified parameters only).
    geometry_mm : dict
        Errors of the pivot, offsets and ``L`` (mm).
    theta_rmse_deg, theta_max_deg : float
        MHE's theta against the truth in the reference's convention.
    theta_within_2std : float
        Share of frames with ``|error| <= 2 theta_std``.
    theta_rms_z : float
        RMS of ``error / theta_std`` (about 1 for a consistent std).
    theta_tracked_rmse_deg : float
        Theta RMSE after the first second (the start-up from the first frames' geometric angle).
    theta_oracle_rmse_deg : float
        The same with the true calibration (:func:`true_calibration`): the marker noise's floor.
    theta_smoother_rmse_deg : float
        The same with the identified calibration and ``method="smoother"`` (the full-log
        smoother, the best the calibration allows offline), deg; NaN if the smoother failed.
    causal_bound : dict
        With ``bound_frames`` > 0: at that many frames drawn after the first second (seeded by the
        rig's seed), the theta RMSE (deg) of the MHE (``"mhe_deg"``), of the full-information
        estimate (``"fie_deg"``, :func:`mhe.full_information`: the best an estimator of past frames
        can do with the identified calibration) and of the smoother (``"smoother_deg"``), and
        ``"frames"``; empty otherwise or when the smoother failed.
    wall_s : dict
        Seconds per step (simulate, identify, process noise, estimate, smoother, causal_bound).
    warnings : tuple of str
        The calibration's warnings (and ``"smoother: ..."`` if the smoother failed).
    """

    seed: int
    rig: dict
    error: str = ""
    parameters: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)
    geometry_mm: dict = field(default_factory=dict)
    theta_rmse_deg: float = float("nan")
    theta_max_deg: float = float("nan")
    theta_within_2std: float = float("nan")
    theta_rms_z: float = float("nan")
    theta_tracked_rmse_deg: float = float("nan")
    theta_oracle_rmse_deg: float = float("nan")
    theta_smoother_rmse_deg: float = float("nan")
    causal_bound: dict = field(default_factory=dict)
    wall_s: dict = field(default_factory=dict)
    warnings: tuple = ()

    @property
    def ok(self) -> bool:
        return not self.error

    def to_frame(self) -> pd.DataFrame:
        """The parameter table with the seed and the rig's description on every row."""
        df = self.parameters.copy()
        df.insert(0, "seed", self.seed)
        for k, v in self.rig.items():
            df[k] = v
        return df


def _describe(rr: RandomRig) -> dict:
    nd, o, g = rr.nondimensional, rr.options, rr.options.geometry
    return {"ratio": nd.omega_q_over_omega_theta, "mu_true": nd.mu, "zeta_theta_true": nd.zeta_theta,
            "zeta_q_true": nd.zeta_q, "L_m": nd.L, "rate_hz": o.rate_hz, "noise_mm": o.noise_mm,
            "yaw_deg": math.degrees(g.yaw_rad) % 360, "lateral_mm": g.slider_lateral_mm,
            "slider_out_mm": g.slider_out_of_plane_mm, "pendulum_out_mm": g.pendulum_out_of_plane_mm,
            "encoder_sign": o.encoder_sign, "gaps": o.gaps_per_marker}


def _interval_columns(intervals: dict, name: str, truth: float) -> dict:
    """``low``, ``high`` and ``inside`` of one row: the calibration's 95 % interval of ``name`` and
    whether ``truth`` lies in it (closed); NaN, NaN and None where it gives none."""
    pair = intervals.get(name)
    if pair is None:
        return {"low": float("nan"), "high": float("nan"), "inside": None}
    low, high = float(pair[0]), float(pair[1])
    return {"low": low, "high": high, "inside": bool(low <= truth <= high)}


def _parameter_table(cal, truth: NondimensionalParameters) -> pd.DataFrame:
    """One row per parameter and derived quantity of ``truth``: see :attr:`SyntheticRun.parameters`.

    ``cal`` is a calibration (or any object with its ``parameters``, ``derived``, ``std``,
    ``derived_std``, ``fit.details``, ``status_of`` and, optionally, ``interval_95``).
    """
    rows = []
    intervals = getattr(cal, "interval_95", None) or {}
    values = {**cal.parameters.to_dict(), **cal.derived}
    stds = {**cal.std, **cal.derived_std}
    true = {**truth.to_dict(), **truth.derived()}
    bias = cal.fit.details.get("bias") or {}
    share = float(cal.fit.details.get("bias_std_fraction", 0.0))
    for name, tv in true.items():
        v, s = values[name], stds.get(name)
        s = float(s) if s is not None else float("nan")
        b = float(bias.get(name, float("nan")))
        # the noise's share of the std (the std less the bias share): for studying the bias share
        s_noise = math.sqrt(max(s**2 - (share * b) ** 2, 0.0)) if math.isfinite(b) else s
        err = v - tv
        tol = TOLERANCES.get(name)
        rel = err / tv if tv else float("nan")
        within = None
        if tol is not None:
            band = max(tol * abs(tv), _ABS_FLOOR.get(name, 0.0))
            within = bool(abs(err) <= band)
            if not within and math.isfinite(s) and s > band:
                # loose by the calibration's own account: honest if the truth is within its 3 std
                within = bool(abs(err) <= 3 * s)
        rows.append({"name": name, "truth": tv, "value": v, "std": s, "z": err / s if s > 0 else float("nan"),
                     "bias": b, "z_noise": err / s_noise if s_noise > 0 else float("nan"),
                     "rel_error": rel, "tolerance": tol, "within": within,
                     "status": cal.status_of.get(name, "derived"), **_interval_columns(intervals, name, tv)})
    return pd.DataFrame(rows)


def _geometry_errors(cal, rr: RandomRig) -> dict:
    gt, gc = rr.options.geometry, cal.geometry
    n_t = gt.plane_normal
    # the identification's convention: the pivot in the pendulum marker's plane
    pivot_t = np.asarray(gt.pivot_mm) + gt.pendulum_out_of_plane_mm * n_t
    out_t = (gt.slider_out_of_plane_mm - gt.pendulum_out_of_plane_mm) * n_t
    out_c = (gc.slider_out_of_plane_mm - gc.pendulum_out_of_plane_mm) * gc.plane_normal
    return {"pivot_mm": float(np.max(np.abs(np.asarray(gc.pivot_mm) - pivot_t))),
            "slider_lateral_mm": float(np.max(np.abs(gc.slider_lateral_mm * gc.plane_u
                                                     - gt.slider_lateral_mm * gt.plane_u))),
            "slider_out_of_plane_mm": float(np.max(np.abs(out_c - out_t))),
            "pendulum_along_mm": abs(gc.pendulum_along_mm - gt.pendulum_along_mm),
            "L_mm": 1000.0 * abs(cal.parameters.L - rr.nondimensional.L)}


def truth_calibration(rr: RandomRig):
    """A drawn rig's truth as a calibration, with no identification: its parameters, its geometry in
    the identification's convention (the pivot in the pendulum marker's plane), the marker noise as
    simulated, markers ``PEND`` and ``SLIDER``; no process-noise level
    (:func:`identification.process_noise` chooses it from the rig's coupled trials).

    Parameters
    ----------
    rr : RandomRig
    """
    from identification.result import Calibration, FitInfo
    from pendulum_rig import Geometry, Outcome, Status

    gt = rr.options.geometry
    g = Geometry(pivot_mm=tuple(np.asarray(gt.pivot_mm) + gt.pendulum_out_of_plane_mm * gt.plane_normal),
                 yaw_rad=gt.yaw_rad, pendulum_along_mm=gt.pendulum_along_mm,
                 slider_lateral_mm=gt.slider_lateral_mm,
                 slider_out_of_plane_mm=gt.slider_out_of_plane_mm - gt.pendulum_out_of_plane_mm)
    nd = rr.nondimensional
    return Calibration(rig=f"random-{rr.seed}", method="shooting", parameters=nd, std={}, derived=nd.derived(),
                       derived_std={}, geometry=g, marker_sigma_mm=rr.options.noise_mm,
                       fit=FitInfo(status=Status(Outcome.SUCCESS, detail="truth"), success=True, iterations=0,
                                   wall_s=0.0),
                       markers={"pendulum": "PEND", "slider": "SLIDER"})


def true_calibration(cal, rr: RandomRig, truth: dict):
    """``cal`` with the truth in place of what was identified: parameters, geometry, encoder offset.

    The geometry in the identification's convention (the pivot in the
    pendulum marker's plane) and in the calibration's sign of theta; the
    estimators run on it give the accuracy a perfect calibration would allow
    (the marker noise's floor), against which the identified one is judged.
    """
    import dataclasses

    from identification.geometric import flip_theta
    from pendulum_rig import Geometry

    gt = rr.options.geometry
    g = Geometry(pivot_mm=tuple(np.asarray(gt.pivot_mm) + gt.pendulum_out_of_plane_mm * gt.plane_normal),
                 yaw_rad=gt.yaw_rad, pendulum_along_mm=gt.pendulum_along_mm,
                 slider_lateral_mm=gt.slider_lateral_mm,
                 slider_out_of_plane_mm=gt.slider_out_of_plane_mm - gt.pendulum_out_of_plane_mm)
    if float(np.dot(g.plane_u, cal.geometry.plane_u)) < 0:
        g = flip_theta(g)
    encoder = (None if cal.encoder is None
               else dataclasses.replace(cal.encoder, offset_rad=truth["encoder"]["offset_rad"]))
    return dataclasses.replace(cal, parameters=rr.nondimensional, geometry=g, encoder=encoder, covariance={})


def _causal_bound(log, cal, rig, theta_ref: np.ndarray, err: np.ndarray, err_s: np.ndarray, tracked: np.ndarray,
                  n: int, seed: int) -> dict:
    """:attr:`SyntheticRun.causal_bound` at ``n`` frames drawn among the ``tracked`` ones."""
    from .full_information import full_information

    pool = np.flatnonzero(tracked & np.isfinite(err_s))
    k = np.sort(np.random.default_rng(seed).choice(pool, size=min(n, pool.size), replace=False))
    fie = full_information(log, cal, k, rig=rig, progress=False)
    deg = lambda e: float(np.degrees(np.sqrt(np.mean(e ** 2))))  # noqa: E731
    return {"frames": int(k.size), "mhe_deg": deg(err[k]), "fie_deg": deg(fie["theta_rad"] - theta_ref[k]),
            "smoother_deg": deg(err_s[k])}


def run_synthetic(rr: RandomRig, folder: str | Path, *, estimate_method: Method = "mhe",
                  identify_options=None, bound_frames: int = 0,
                  progress: Callable[[str], None] | None = None) -> SyntheticRun:
    """Simulate, identify and estimate one drawn rig, and score it against its truth.

    Parameters
    ----------
    rr : RandomRig
        The rig (:func:`pendulum_rig.random_rig.random_rig`); its options must
        hold a held-out trial named ``coupled_holdout``.
    folder : str or Path
        Where the rig's files are written.
    estimate_method : str, default "mhe"
        Method of :func:`mhe.estimate` run on the held-out log.
    identify_options : identification.ShootingOptions, optional
    bound_frames : int, default 0
        Frames at which the full-information estimate is computed (:attr:`SyntheticRun.causal_bound`;
        one smoother run each); 0: none.
    progress : callable, optional
        One line per step.

    Returns
    -------
    SyntheticRun
        Never raises for a failed step: its error is in ``error``.
    """
    from identification import ShootingOptions, identify
    from pendulum_rig.errors import SolverError

    from .estimate import estimate
    from identification import process_noise

    say = progress or (lambda line: None)
    folder = Path(folder)
    desc = _describe(rr)
    walls = {}
    t0 = time.perf_counter()
    simulate_rig(rr.params, folder, options=rr.options, progress=False)
    walls["simulate"] = time.perf_counter() - t0
    step = "identify"
    try:
        rig = read_rig(folder / "rig.toml")
        t0 = time.perf_counter()
        cal = identify(rig, options=identify_options or ShootingOptions(), process_noise=False, progress=False)
        walls["identify"] = time.perf_counter() - t0
        step = "process noise"
        t0 = time.perf_counter()
        cal = process_noise(cal, rig, progress=False)
        walls["process_noise"] = time.perf_counter() - t0
        say(f"seed {rr.seed}: identified in {walls['identify']:.1f} s")
        step = "estimate"
        t0 = time.perf_counter()
        log = read_trial(folder / "coupled_holdout.c3d")
        res = estimate(log, cal, method=estimate_method, rig=rig, progress=False)
        walls["estimate"] = time.perf_counter() - t0
    except (DataError, SolverError, RuntimeError) as exc:
        return SyntheticRun(seed=rr.seed, rig=desc, error=f"{step}: {str(exc).splitlines()[0]}", wall_s=walls)
    truth = json.loads((folder / "truth.json").read_text())
    states = pd.read_csv(folder / "truth" / "coupled_holdout_states.csv.gz")
    sign, offset = truth["encoder"]["sign"], truth["encoder"]["offset_rad"]
    theta_ref = sign * states["theta_rad"].to_numpy() + offset
    err = res["theta_rad"] - theta_ref
    std = res.std("theta_rad")
    ok = np.isfinite(err)
    both = ok & np.isfinite(std) & (std > 0)
    within = np.abs(err[both]) <= 2 * std[both]
    tracked = ok & (log.time_s >= log.time_s[0] + 1.0)
    oracle = estimate(log, true_calibration(cal, rr, truth), method=estimate_method, rig=rig, progress=False)
    err_o = oracle["theta_rad"] - theta_ref
    tracked_o = tracked & np.isfinite(err_o)
    smoother_rmse, notes, bound = float("nan"), tuple(cal.warnings), {}
    t0 = time.perf_counter()
    try:
        err_s = estimate(log, cal, method="smoother", rig=rig, progress=False)["theta_rad"] - theta_ref
        tracked_s = tracked & np.isfinite(err_s)
        smoother_rmse = float(np.degrees(np.sqrt(np.mean(err_s[tracked_s] ** 2))))
        walls["smoother"] = time.perf_counter() - t0
        if bound_frames > 0:
            t0 = time.perf_counter()
            bound = _causal_bound(log, cal, rig, theta_ref, err, err_s, tracked & ok, bound_frames, rr.seed)
            walls["causal_bound"] = time.perf_counter() - t0
    except (DataError, SolverError, RuntimeError) as exc:    # the run's other figures stand without it
        notes += (f"smoother: {str(exc).splitlines()[0]}",)
    return SyntheticRun(seed=rr.seed, rig=desc, parameters=_parameter_table(cal, rr.nondimensional),
                        geometry_mm=_geometry_errors(cal, rr),
                        theta_rmse_deg=float(np.degrees(np.sqrt(np.mean(err[ok] ** 2)))),
                        theta_max_deg=float(np.degrees(np.max(np.abs(err[ok])))),
                        theta_within_2std=float(np.mean(within)) if within.size else float("nan"),
                        theta_rms_z=(float(np.sqrt(np.mean((err[both] / std[both]) ** 2))) if both.any()
                                     else float("nan")),
                        theta_tracked_rmse_deg=float(np.degrees(np.sqrt(np.mean(err[tracked] ** 2)))),
                        theta_oracle_rmse_deg=float(np.degrees(np.sqrt(np.mean(err_o[tracked_o] ** 2)))),
                        theta_smoother_rmse_deg=smoother_rmse, causal_bound=bound, wall_s=walls, warnings=notes)
