"""Randomised synthetic rigs: geometry, yaw, friction, rates, noise and dropouts from wide ranges.

The sample rig (``data/sample``) is one point of a wide space. Every capability
that claims to work "on any rig" is tested on rigs drawn from here
(:func:`random_rig`), simulated by the non-smooth simulator
(:mod:`pendulum_rig.nonsmooth`, true stick-slip) and written as C3D by
:func:`pendulum_rig.simulate_rig`, the way a lab would record them.

What is drawn (:class:`RigRanges`, uniform unless said otherwise):

* the mechanics, nondimensionally: the slider's equilibrium ``L``, the
  equivalent pendulum length ``g / omega_s^2`` relative to ``L`` (so
  ``beta / alpha``), ``alpha``, the frequency ratio ``omega_q / omega_theta``
  (which sets ``gamma``; ratios near 2 put the rig at the 2:1 internal
  resonance), the damping ratios ``zeta_theta`` and ``zeta_q`` (log-uniform),
  the quadratic drag ``delta2`` and the Coulomb coefficient ``mu``;
* the geometry: pivot anywhere in a 2 m x 2 m x 0.8 m volume, the swing
  plane's yaw anywhere in 0-360 degrees, the pendulum marker along the rod and
  out of the plane, the slider marker's lateral and out-of-plane offsets on
  either side of the rod, the horizontal rod's place and yaw;
* the recording: frame rate, marker noise, dropout gaps, the encoder's sign
  and zero offset;
* the trials' initial conditions (release angles of either sign, the
  slider's initial displacement: on the horizontal rod a few millimetres
  plus 3-8 Coulomb dead bands ``mu g / Omega_r^2``, so that even a heavily
  damped slider swings a few half cycles, as a lab would set it up).

Physical parameters follow from the nondimensional ones with a mass scale
(the total inertia ``It``) and a split of the pendulum's first moment
(``Rc``), neither of which changes the motion
(:meth:`NondimensionalParameters.to_physical`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import DataError
from .geometry import Geometry, RodGeometry
from .params import NondimensionalParameters, PhysicalParameters
from .synth import SynthOptions, TrialSpec

__all__ = ["RigRanges", "RandomRig", "random_rig"]

_G = 9.81


@dataclass(frozen=True)
class RigRanges:
    """Ranges of the randomised rigs (each a ``(low, high)`` pair).

    Attributes
    ----------
    L_m : slider equilibrium distance from the pivot, m.
    length_ratio : equivalent pendulum length ``g / omega_s^2`` over ``L`` (``= beta / alpha``).
    alpha : ``m L^2 / It``.
    frequency_ratio : ``omega_q / omega_theta``.
    zeta_theta, zeta_q : linear damping ratios (drawn log-uniformly).
    delta2 : quadratic air drag ``d / It``.
    mu : Coulomb coefficient.
    inertia_kg_m2 : total inertia ``It`` (a scale only).
    rate_hz : marker frame rate.
    noise_mm : marker noise std per coordinate.
    gaps_per_marker : dropout gaps per marker per trial (integers, inclusive).
    marker_offset_mm : slider marker's lateral and out-of-plane offsets and the
        pendulum marker's out-of-plane offset, either sign.
    pendulum_along_frac : pendulum marker's distance along the rod over ``L``.
    theta0_rad : release angle magnitude (sign drawn separately).
    slider_offset_mm : initial slider displacement magnitude (sign drawn separately).
    encoder_offset_rad : encoder zero offset (either sign).
    """

    L_m: tuple = (0.20, 0.60)
    length_ratio: tuple = (0.8, 2.0)
    alpha: tuple = (0.03, 0.25)
    frequency_ratio: tuple = (1.8, 15.0)
    zeta_theta: tuple = (5e-4, 1e-2)
    zeta_q: tuple = (5e-4, 1e-2)
    delta2: tuple = (5e-4, 3e-3)
    mu: tuple = (0.0, 0.12)
    inertia_kg_m2: tuple = (0.05, 0.4)
    rate_hz: tuple = (60.0, 250.0)
    noise_mm: tuple = (0.05, 0.8)
    gaps_per_marker: tuple = (0, 4)
    marker_offset_mm: tuple = (-100.0, 100.0)
    pendulum_along_frac: tuple = (0.5, 1.4)
    theta0_rad: tuple = (0.25, 0.6)
    slider_offset_mm: tuple = (4.0, 15.0)
    encoder_offset_rad: tuple = (-0.05, 0.05)

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            lo, hi = getattr(self, f)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise DataError(None, f"RigRanges.{f}", "a finite (low, high) pair with low <= high",
                                repr(getattr(self, f)))


@dataclass(frozen=True)
class RandomRig:
    """One drawn rig: the truth and how it is recorded.

    Attributes
    ----------
    seed : int
    params : PhysicalParameters
    options : SynthOptions
        Recording (rate, noise, gaps, geometry, rod, encoder sign and offset,
        trials); pass both to :func:`pendulum_rig.simulate_rig`.
    """

    seed: int
    params: PhysicalParameters
    options: SynthOptions = field(repr=False)

    @property
    def nondimensional(self) -> NondimensionalParameters:
        return self.params.to_nondimensional()


def _uniform(rng: np.random.Generator, pair) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def _log_uniform(rng: np.random.Generator, pair) -> float:
    return float(math.exp(rng.uniform(math.log(pair[0]), math.log(pair[1]))))


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def random_rig(seed: int, *, ranges: RigRanges = RigRanges(), durations_s: tuple = (30.0, 4.0, 30.0, 20.0),
               formats: tuple = ("c3d",), **overrides) -> RandomRig:
    """Draw one rig from ``ranges`` (seeded), with a locked, a slider, a coupled and a held-out trial.

    Parameters
    ----------
    seed : int
        Every draw comes from ``numpy.random.default_rng(seed)``.
    ranges : RigRanges, keyword-only
    durations_s : (float, float, float, float), keyword-only
        Lengths of the locked decay, the slider decay on the horizontal rod,
        the coupled decay (calibration trials) and the held-out coupled log.
    formats : tuple of {"c3d", "csv"}
    **overrides
        Fields of :class:`SynthOptions` to set instead of drawing them (e.g.
        ``rate_hz=100.0``, ``geometry=...``).

    Returns
    -------
    RandomRig
    """
    if len(durations_s) != 4 or any(not (d > 0) for d in durations_s):
        raise DataError(None, "durations_s", "four positive durations (locked, slider, coupled, held out)",
                        repr(durations_s))
    rng = np.random.default_rng(seed)
    L = _uniform(rng, ranges.L_m)
    ratio_len = _uniform(rng, ranges.length_ratio)
    omega_s = math.sqrt(_G / (ratio_len * L))
    # beta = alpha * ratio_len < 1: draw alpha inside what keeps beta physical
    hi_alpha = min(ranges.alpha[1], 0.9 / ratio_len)
    alpha = _uniform(rng, (min(ranges.alpha[0], hi_alpha), hi_alpha))
    beta = alpha * ratio_len
    fr = _uniform(rng, ranges.frequency_ratio)
    gamma = fr**2 * alpha / beta
    nd = NondimensionalParameters(alpha=alpha, beta=beta, gamma=gamma,
                                  delta1=2 * _log_uniform(rng, ranges.zeta_theta),
                                  delta2=_uniform(rng, ranges.delta2),
                                  eta=2 * _log_uniform(rng, ranges.zeta_q) * fr,
                                  mu=_uniform(rng, ranges.mu), omega_s=omega_s, L=L)
    It = _uniform(rng, ranges.inertia_kg_m2)
    m = alpha * It / L**2
    m_rc = m * L / beta - m * L              # the pendulum's first moment M Rc
    # Rc splits M Rc into M and Rc; half of what keeps Jc >= 0 (the split does not change the motion)
    rc = 0.5 * (It - m * L**2) / m_rc
    params = nd.to_physical(m=m, Rc=rc, Ic=0.0, k2_fraction=0.5, b=0.0)

    off = ranges.marker_offset_mm
    geometry = Geometry(
        pivot_mm=(_uniform(rng, (-1000, 1000)), _uniform(rng, (-1000, 1000)), _uniform(rng, (1000, 1800))),
        yaw_rad=_uniform(rng, (0.0, 2 * math.pi)),
        pendulum_along_mm=1000.0 * L * _uniform(rng, ranges.pendulum_along_frac),
        pendulum_out_of_plane_mm=_uniform(rng, off), slider_lateral_mm=_uniform(rng, off),
        slider_out_of_plane_mm=_uniform(rng, off))
    rod = RodGeometry(origin_mm=(_uniform(rng, (-1000, 1000)), _uniform(rng, (-1000, 1000)),
                                 _uniform(rng, (700, 1200))), yaw_rad=_uniform(rng, (-math.pi, math.pi)))
    th = ranges.theta0_rad
    so = ranges.slider_offset_mm
    # Coulomb friction holds the slider on the horizontal rod anywhere within mu g / Omega_r^2 of its
    # rest position: a lab displaces it several such dead bands, or the decay is a single half cycle
    dead_band_mm = 1000.0 * nd.mu * _G / nd.Omega_r**2
    d_locked, d_slider, d_coupled, d_hold = durations_s
    trials = (
        TrialSpec("locked_decay", "locked", d_locked, theta0_rad=_sign(rng) * _uniform(rng, th)),
        TrialSpec("slider_decay", "slider", d_slider,
                  r0_offset_mm=_sign(rng) * (_uniform(rng, so) + dead_band_mm * _uniform(rng, (3.0, 8.0)))),
        TrialSpec("coupled_decay", "coupled", d_coupled, theta0_rad=_sign(rng) * _uniform(rng, th),
                  r0_offset_mm=_sign(rng) * _uniform(rng, so) / 2),
        TrialSpec("coupled_holdout", "coupled", d_hold, theta0_rad=_sign(rng) * _uniform(rng, th),
                  r0_offset_mm=_sign(rng) * _uniform(rng, so) / 3, in_manifest=False),
    )
    drawn: dict[str, Any] = dict(rate_hz=round(_uniform(rng, ranges.rate_hz)), noise_mm=_uniform(rng, ranges.noise_mm),
                 gaps_per_marker=int(rng.integers(ranges.gaps_per_marker[0], ranges.gaps_per_marker[1] + 1)),
                 geometry=geometry, rod=rod, encoder_sign=int(_sign(rng)),
                 encoder_offset_rad=_uniform(rng, ranges.encoder_offset_rad), seed=seed, trials=trials,
                 formats=tuple(formats))
    unknown = set(overrides) - set(SynthOptions.__dataclass_fields__)
    if unknown:
        raise DataError(None, ", ".join(sorted(unknown)), "fields of SynthOptions", "unknown names")
    drawn.update(overrides)
    return RandomRig(seed=seed, params=params, options=SynthOptions(**drawn))
