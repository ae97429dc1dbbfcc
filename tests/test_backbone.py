"""Backbone curves (paper Eqs. 1-2, Feldman's FREEVIB) on synthetic decays with known damping.

The decays come from the rig's own models: the locked pendulum (paper Eq. 11,
``pendulum_rig.model`` kind ``locked``: smooth, no friction) and the slider on
a horizontal rod (paper Eq. 13) from the non-smooth stick-slip
simulator when it is available, else from the smooth model with a small
friction width. Every tolerance is stated next to the value measured when the
test was written, so a regression of a few times that shows up.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from pendulum_rig.errors import DataError
from pendulum_rig.model import build_model
from pendulum_rig.params import paper_nondimensional, paper_preset

from identification.backbone import Backbone, hilbert_backbone, peak_backbone, three_period_frequency
from identification.damping import (
    CoulombDampingFit,
    fit_coulomb_damping,
    fit_coulomb_decay,
    fit_log_decrement,
    fit_quadratic_damping,
    fit_softening,
)
from identification.plots import plot_backbone

METHODS = {"peak": peak_backbone, "hilbert": hilbert_backbone}
ND = paper_nondimensional()
OMEGA_S = ND.omega_s  # 2 pi 0.763 Hz
FS_VICON = 100.0  # Hz
# paper: 0.15 mm marker noise on a 450 mm lever arm, as an angle
ANGLE_NOISE = 0.15e-3 / 0.45


# --- synthetic decays ---------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _locked_cached(theta0: float, delta1: float, delta2: float, duration: float, fs: float):
    t = np.arange(0.0, duration, 1.0 / fs)
    # 8 RK4 sub-steps at 100 Hz: omega h = 0.006, integration error far below every tolerance here
    x = build_model("locked").simulate([theta0, 0.0], ND.replace(delta1=delta1, delta2=delta2), t, substeps=8)
    return t, x[:, 0]


def locked(theta0, delta1, delta2, duration, fs=FS_VICON):
    t, y = _locked_cached(theta0, delta1, delta2, duration, fs)
    return t.copy(), y.copy()


SLIDER_MU = 0.05
SLIDER_X0 = 0.015  # m


@functools.lru_cache(maxsize=None)
def _slider_cached(fs: float):
    phys = paper_preset().replace(mu=SLIDER_MU)  # Omega_r = 61.4 rad/s, zeta_q = 0.0008, g = 9.81
    t = np.arange(0.0, 3.5, 1.0 / fs)  # the slider sticks after ~2.8 s
    try:
        from pendulum_rig.nonsmooth import simulate_nonsmooth

        x = simulate_nonsmooth("slider", [SLIDER_X0, 0.0], phys, t).states[:, 0]
    except ImportError:
        x = build_model("slider").simulate([SLIDER_X0, 0.0], phys, t, substeps=8, eps=1e-4)[:, 0]
    return t, x, phys


def slider(fs):
    t, x, phys = _slider_cached(fs)
    return t.copy(), x.copy(), phys


def exact_period_ratio(amplitude):
    """omega / omega_n of the undamped pendulum: pi / (2 K(sin^2(A/2)))."""
    from scipy.special import ellipk

    return math.pi / (2.0 * ellipk(np.sin(np.asarray(amplitude) / 2.0) ** 2))


# --- linear damping, small amplitude --------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_linear_damping_small_amplitude(method):
    delta1 = 0.004  # zeta_theta = 0.002, the paper's value
    t, y = locked(0.05, delta1, 0.0, 60.0)
    bb = METHODS[method](t, y)
    v = bb.valid
    assert v.sum() >= 40  # 46 cycles: 85 peak points, 79 Hilbert points (measured)
    zeta_rel = bb.zeta[v] / (delta1 / 2) - 1
    # Feldman's h / omega of a pendulum with linear damping is zeta (1 + O(A^2 / 24)) = zeta (1 + 1e-4)
    # at 0.05 rad. Measured per point: peak |err| <= 0.09 %; Hilbert <= 1.6 % (its worst points sit
    # just inside the 3-period end trim, where the transform's end effect decays), median 0.01 %.
    if method == "peak":
        assert np.max(np.abs(zeta_rel)) < 5e-3
    else:
        assert np.max(np.abs(zeta_rel)) < 4e-2
        assert abs(np.median(zeta_rel)) < 2e-3
    # frequency backbone: omega = omega_s (1 - A^2/16); the neglected 11 A^4 / 3072 is 2e-8 and the
    # damped-frequency factor sqrt(1 - zeta^2) 2e-6 here. Measured max error 2.6e-5 (peak), 4.0e-5
    # (Hilbert, smoothing of a decaying amplitude); 1e-4 allows 2.5x.
    A, w = bb.amplitude[v], bb.omega_rad_s[v]
    assert np.max(np.abs(w / (OMEGA_S * (1 - A**2 / 16)) - 1)) < 1e-4
    # the log fit of the amplitudes is exact for linear damping: measured +0.018 %
    ld = fit_log_decrement(bb)
    assert ld.zeta == pytest.approx(delta1 / 2, rel=2e-3)
    assert ld.n_points >= 40 and ld.zeta_se < 1e-5


@pytest.mark.parametrize("method", METHODS)
def test_softening_backbone_recovers_omega_s(method):
    # 0.5 rad, zeta = 0.01: 60 s spans 0.44 -> 0.03 rad
    t, y = locked(0.5, 0.02, 0.0, 60.0)
    bb = METHODS[method](t, y)
    fit = fit_softening(bb)
    # the fixed 1/16 curvature leaves the exact pendulum's + 11 A^4 / 3072 (<= 1.4e-4 here) and
    # zeta^2 / 2 = 5e-5 of damped-frequency shift: measured -5.8e-5 (peak), -5.1e-5 (Hilbert);
    # the brief asks for < 0.05 %.
    assert abs(fit.omega_n / OMEGA_S - 1) < 5e-4
    # the free fit finds the pendulum's curvature: 1/16 plus the A^4 term read as A^2 (measured
    # 0.0627 peak, 0.0624 Hilbert); 2 % is 6x that.
    assert fit.curvature == pytest.approx(1 / 16, rel=2e-2)
    assert fit.omega_n_se < 1e-4 * fit.omega_n and fit.n_points > 30
    # the whole backbone follows the exact elliptic-integral frequency pi / (2 K): measured max
    # deviation 1.1e-4 (peak), 2.0e-4 (Hilbert); 5e-4 allows 2.5x
    v = bb.valid
    ratio = bb.omega_rad_s[v] / (OMEGA_S * exact_period_ratio(bb.amplitude[v]))
    assert np.max(np.abs(ratio - 1)) < 5e-4


@pytest.mark.parametrize("method", METHODS)
def test_quadratic_drag(method):
    delta1, delta2 = 0.004, 0.02
    t, y = locked(0.6, delta1, delta2, 120.0)  # 0.55 -> 0.07 rad
    bb = METHODS[method](t, y)
    omega_n = fit_softening(bb).omega_n
    fit = fit_quadratic_damping(bb, omega_n)
    # Harmonic balance is approximate: it ignores the waveform's odd harmonics (~A^2 / 192) and the
    # amplitude dependence of the linear term's equivalent damping (zeta (1 + ~A^2 / 24), 1.5 % at
    # 0.6 rad), which the line partly reads as quadratic drag. Measured: zeta1 -0.6 % (peak), -0.5 %
    # (Hilbert); hat_delta2 +1.7 % (peak), +1.1 % (Hilbert). Tolerances 5 % and 10 % (the brief's).
    assert fit.zeta1 == pytest.approx(delta1 / 2, rel=5e-2)
    assert fit.hat_delta2 == pytest.approx(delta2, rel=1e-1)
    assert fit.delta1 == pytest.approx(2 * fit.zeta1)
    assert fit.hat_delta1 == pytest.approx(2 * fit.zeta1 * omega_n)
    # the backbone is a line: residual RMS measured 8e-6 (peak), 5e-6 (Hilbert) on zeta ~ 0.005
    assert fit.rms < 5e-5


def test_quadratic_fit_finds_no_drag_in_a_linear_decay():
    # the converse: a purely linear decay (zeta = 0.01) must not produce a large hat_delta2.
    # Measured hat_delta2 = 4.7e-4 (the A^2 / 24 effect above, read as a line); the drag of the
    # previous test is 0.02, so 0.002 separates "none" from "some" with margin.
    t, y = locked(0.5, 0.02, 0.0, 60.0)
    bb = peak_backbone(t, y)
    fit = fit_quadratic_damping(bb, OMEGA_S)
    assert abs(fit.hat_delta2) < 2e-3
    assert fit.zeta1 == pytest.approx(0.01, rel=2e-2)  # measured +0.3 %


@pytest.mark.parametrize("fs", [100.0, 1000.0])
@pytest.mark.parametrize("method", METHODS)
def test_feldman_formula_with_a_changing_frequency(method, fs):
    # x'' + 2 h x' + omega(t)^2 x = 0 with slowly rising stiffness has the WKB solution
    # x = exp(-h t) / sqrt(omega) cos(phase): its amplitude falls faster than exp(-h t) by
    # omega_dot / (2 omega), which Feldman's formula must put back. Here omega_dot / (2 omega) is
    # 17 % of h, so a formula without that term fails by 17 %.
    f0, c, h = 1.0, 0.05, 0.1  # 1 -> 2 Hz in 20 s; zeta = h / omega = 0.016 -> 0.008
    t = np.arange(0.0, 20.0, 1.0 / fs)
    omega = 2 * np.pi * (f0 + c * t)
    y = np.exp(-h * t) / np.sqrt(omega) * np.cos(2 * np.pi * (f0 * t + 0.5 * c * t**2))
    bb = METHODS[method](t, y)
    v = bb.valid
    assert v.sum() >= 40  # measured 53 (peak), 50-51 (Hilbert)
    err = bb.zeta[v] / (h / bb.omega_rad_s[v]) - 1
    if method == "peak":
        # the local quadratic in A over 7 same-side extrema reads an exponential's slope high by
        # 1.17 (2 pi zeta)^2: 1.2 % at zeta = 0.016, 0.3 % at 0.008. Measured max 1.8 %, median 0.76 %.
        assert np.max(np.abs(err)) < 3e-2
        assert abs(np.median(err)) < 1.5e-2
    else:
        # smoothed central differences are unbiased here; the end effects inside the trim
        # leave a max of 2.8-3.0 %, median 2e-5 (measured)
        assert np.max(np.abs(err)) < 5e-2
        assert abs(np.median(err)) < 5e-3
    # frequency: the instantaneous f0 + c t, measured within 5e-4 (peak), 6.8e-4 (Hilbert)
    np.testing.assert_allclose(bb.frequency_hz[v], f0 + c * bb.time_s[v], rtol=2e-3)


# --- Coulomb friction on the slider ------------------------------------------------------------
@pytest.mark.parametrize("fs", [100.0, 1000.0])
@pytest.mark.parametrize("method", METHODS)
def test_coulomb_slider(method, fs):
    t, x, phys = slider(fs)
    zeta_q = phys.to_nondimensional().zeta_q  # 0.0008
    omega_r, g = phys.Omega_r, phys.g
    bb = METHODS[method](t, x)
    assert bb.valid.sum() >= 30  # ~27 cycles: 47 peak points, 41-42 Hilbert points (measured)
    # friction does not change the half-period: frequency = Omega_r sqrt(1 - zeta_q^2). Measured
    # median error -1.5e-4 (peak, 100 Hz), -2.1e-4 (Hilbert); 1e-3 allows ~5x.
    assert np.median(bb.omega_rad_s[bb.valid]) == pytest.approx(omega_r, rel=1e-3)
    fit = fit_coulomb_damping(bb, omega_r, g=g)
    assert isinstance(fit, CoulombDampingFit)
    # Harmonic balance of Coulomb friction is exact for the extremum envelope (a loss of 4 mu g /
    # omega^2 per cycle). Measured mu error: peak -0.2 % (100 Hz), +0.05 % (1000 Hz); Hilbert
    # +1.1 % / +0.9 %. 5 % is half the brief's 10 % and still ~5x the worst measured.
    assert fit.mu == pytest.approx(SLIDER_MU, rel=5e-2)
    # zeta1 is the small intercept of the hyperbola (the Coulomb term is 7-80x larger over
    # 14 -> 1 mm). Measured 0.00081 / 0.00079 (peak), 0.00068 / 0.00071 (Hilbert) for 0.0008;
    # +-3e-4 is 2.5x the worst.
    assert fit.zeta1 == pytest.approx(zeta_q, abs=3e-4)
    assert fit.mu_se < 0.02 * fit.mu


@pytest.mark.parametrize("fs", [100.0, 1000.0])
def test_coulomb_linear_decay_cross_check(fs):
    t, x, phys = slider(fs)
    omega_r, g = phys.Omega_r, phys.g
    zeta_q = phys.to_nondimensional().zeta_q
    bb = peak_backbone(t, x)
    hyper = fit_coulomb_damping(bb, omega_r, g=g)
    # "the almost linear decay rate": reading the whole slope as friction over-estimates mu by the
    # linear damping's share zeta_q omega_r mean(A) / B, B = 2 mu g / (pi omega_r).
    plain = fit_coulomb_decay(bb, omega_r, g=g)
    B = 2 * SLIDER_MU * g / (math.pi * omega_r)
    predicted_bias = zeta_q * omega_r * np.mean(bb.amplitude) / B  # 7.0 %
    # measured +6.8 % (100 Hz), +6.9 % (1000 Hz): the first-order prediction agrees within 0.2 points
    assert plain.mu / SLIDER_MU - 1 == pytest.approx(predicted_bias, abs=0.02)
    assert plain.drop_per_cycle_m == pytest.approx(4 * plain.mu * g / omega_r**2)
    # with the hyperbola's zeta1 the exact envelope A_dot = -zeta1 omega A - B recovers mu:
    # measured -0.24 % (100 Hz), +0.02 % (1000 Hz); it agrees with the hyperbola (measured 0.03 %)
    corrected = fit_coulomb_decay(bb, omega_r, g=g, zeta1=hyper.zeta1)
    assert corrected.mu == pytest.approx(SLIDER_MU, rel=2e-2)
    assert corrected.mu == pytest.approx(hyper.mu, rel=2e-2)
    # 4 mu g / omega^2 = 0.52 mm per cycle: the measured drop per cycle
    assert corrected.drop_per_cycle_m == pytest.approx(4 * SLIDER_MU * g / omega_r**2, rel=2e-2)


# --- noise --------------------------------------------------------------------------------------
def test_noise_robustness_locked():
    rng = np.random.default_rng(20240611)
    sigma = ANGLE_NOISE  # 3.3e-4 rad
    t, y = locked(0.05, 0.004, 0.0, 60.0)
    y_noisy = y + rng.normal(0.0, sigma, y.size)
    tq, yq = locked(0.6, 0.004, 0.02, 120.0)
    yq_noisy = yq + rng.normal(0.0, sigma, yq.size)
    # Over 8 seeds (written with seeds 0-7) the worst errors were: log fit 0.4 % (peak) / 0.3 %
    # (Hilbert); median per-point zeta 0.75 % / 2.7 %; per-point frequency 0.15 % / 0.08 %;
    # omega_n < 5e-5; quadratic fit zeta1 0.9 %, hat_delta2 1.7 %. The tolerances are ~3-4x those
    # worst cases, wider than the noise-free ones.
    for method, fn in METHODS.items():
        bb = fn(t, y_noisy)
        v = bb.valid
        # the noise estimate (sixth differences) is unbiased for white noise: measured within 4 %
        assert bb.noise_std == pytest.approx(sigma, rel=0.2)
        assert fit_log_decrement(bb).zeta == pytest.approx(0.002, rel=2e-2), method
        assert np.median(bb.zeta[v]) == pytest.approx(0.002, rel=0.03 if method == "peak" else 0.08), method
        A, w = bb.amplitude[v], bb.omega_rad_s[v]
        assert np.max(np.abs(w / (OMEGA_S * (1 - A**2 / 16)) - 1)) < 5e-3, method
        bq = fn(tq, yq_noisy)
        soft = fit_softening(bq)
        assert soft.omega_n == pytest.approx(OMEGA_S, rel=5e-4), method
        q = fit_quadratic_damping(bq, soft.omega_n)
        assert q.zeta1 == pytest.approx(0.002, rel=0.1), method
        assert q.hat_delta2 == pytest.approx(0.02, rel=0.15), method


# --- NaN gaps -------------------------------------------------------------------------------------
GAPS = ((10.0, 10.4), (25.3, 25.45), (40.0, 41.7))  # s: 0.3, 0.1 and 1.3 periods


def gappy_decay(seed=7):
    t, y = locked(0.05, 0.004, 0.0, 60.0)
    for a, b in GAPS:
        y[(t >= a) & (t < b)] = np.nan
    rng = np.random.default_rng(seed)
    y[rng.choice(y.size, 30, replace=False)] = np.nan  # isolated lost samples
    return t, y


def test_nan_gaps_peak():
    t, y = gappy_decay()
    full = peak_backbone(*locked(0.05, 0.004, 0.0, 60.0))
    bb = peak_backbone(t, y)
    v = bb.valid
    assert 0 < v.sum() < full.valid.sum()  # measured 53 of 85
    # every extremum kept has finite samples around it (its 3-point neighbourhood touches no NaN)
    for tk in bb.time_s:
        i = int(np.argmin(np.abs(t - tk)))
        assert np.all(np.isfinite(y[i - 1:i + 2]))
    # no period spans a lost extremum: a doubled period would put F off by ~30 %. Same tolerances as
    # the gap-free test (measured max zeta error 0.11 %, frequency 2.6e-5).
    A, w = bb.amplitude[v], bb.omega_rad_s[v]
    assert np.max(np.abs(w / (OMEGA_S * (1 - A**2 / 16)) - 1)) < 1e-4
    assert np.max(np.abs(bb.zeta[v] / 0.002 - 1)) < 5e-3
    # the three long gaps each break period pairing
    for a, b in GAPS:
        for seg in np.unique(bb.segment):
            ts = bb.time_s[bb.segment == seg]
            assert not (ts.min() < a and ts.max() > b), (a, b)
    # strict mode: every gap, even one lost sample, breaks pairing
    strict = peak_backbone(t, y, max_gap_s=0.0)
    nan_t = t[np.isnan(y)]
    for seg in np.unique(strict.segment):
        ts = strict.time_s[strict.segment == seg]
        assert not np.any((nan_t > ts.min()) & (nan_t < ts.max()))
    assert np.unique(strict.segment).size > np.unique(bb.segment).size


def test_nan_gaps_hilbert():
    t, y = gappy_decay()
    bb = hilbert_backbone(t, y)
    period = 2 * math.pi / OMEGA_S
    # nothing within the default trim (3 periods) of a gap longer than a tenth of a period ...
    for a, b in GAPS:
        if b - a > 0.1 * period:
            near = (bb.time_s > a - 3 * period) & (bb.time_s < b + 3 * period)
            assert not near.any(), (a, b)
    # ... but the isolated lost samples only cost themselves (cubic fill): measured 39 points
    assert len(bb) > 30
    # same tolerances as the gap-free Hilbert test (measured max zeta error 1.6 %, frequency 1.2e-4)
    assert np.max(np.abs(bb.zeta / 0.002 - 1)) < 4e-2
    assert np.max(np.abs(bb.omega_rad_s / (OMEGA_S * (1 - bb.amplitude**2 / 16)) - 1)) < 3e-4


# --- bad input ----------------------------------------------------------------------------------
def _short_decay():
    return locked(0.05, 0.004, 0.0, 2.0)  # 1.5 cycles: 3 extrema


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("case,field", [
    ("too_few_extrema", "y"),
    ("y_2d", "y"),
    ("y_length", "y"),
    ("y_inf", "y"),
    ("time_not_increasing", "time_s"),
    ("time_nan", "time_s"),
    ("time_2d", "time_s"),
    ("offset", "offset"),
])
def test_bad_input_raises_data_error(method, case, field):
    t, y = locked(0.05, 0.004, 0.0, 20.0)
    kwargs = {}
    if case == "too_few_extrema":
        t, y = _short_decay()
    elif case == "y_2d":
        y = np.column_stack([y, y])
    elif case == "y_length":
        y = y[:-1]
    elif case == "y_inf":
        y[5] = np.inf
    elif case == "time_not_increasing":
        t[100], t[101] = t[101], t[100]
    elif case == "time_nan":
        t[3] = np.nan
    elif case == "time_2d":
        t = t[:, None]
    elif case == "offset":
        kwargs["offset"] = "median"
    with pytest.raises(DataError) as info:
        METHODS[method](t, y, **kwargs)
    assert info.value.field == field
    assert field in str(info.value)


def test_fit_input_errors():
    bb = peak_backbone(*locked(0.05, 0.004, 0.0, 20.0))
    with pytest.raises(DataError) as info:
        fit_quadratic_damping(bb, -1.0)
    assert info.value.field == "omega_n"
    with pytest.raises(DataError) as info:
        fit_coulomb_damping(bb, OMEGA_S, g=0.0)
    assert info.value.field == "g"
    with pytest.raises(DataError) as info:
        fit_softening({"amplitude": [0.1]})
    assert info.value.field == "backbone"
    with pytest.raises(DataError) as info:
        fit_softening(bb, amplitude_range=(1.0, 2.0))  # no point that large
    assert info.value.field == "backbone"
    with pytest.raises(DataError) as info:
        three_period_frequency([0.0, 1.0, 0.5, 2.0, 3.0])
    assert info.value.field == "times_s"


# --- paper Eq. (1), literally ---------------------------------------------------------------------
def literal_eq1(times):
    """F_i = (1/T_{i-1} + 1/T_i + 1/T_{i+1}) / 3 with T_k = t_{k+1} - t_{k-1}, by a plain loop."""
    n = len(times)
    T = {k: times[k + 1] - times[k - 1] for k in range(1, n - 1)}
    F = [math.nan] * n
    for i in range(2, n - 2):
        F[i] = (1 / T[i - 1] + 1 / T[i] + 1 / T[i + 1]) / 3
    return np.array(F)


def test_three_period_mean_by_hand():
    times = [0.0, 0.5, 1.0, 1.6, 2.2, 2.9, 3.6]
    F = three_period_frequency(times)
    # F_2: T_1 = 1.0 - 0.0, T_2 = 1.6 - 0.5, T_3 = 2.2 - 1.0
    assert F[2] == pytest.approx((1 / 1.0 + 1 / 1.1 + 1 / 1.2) / 3, rel=1e-14)
    # F_4: T_3 = 1.2, T_4 = 2.9 - 1.6, T_5 = 3.6 - 2.2
    assert F[4] == pytest.approx((1 / 1.2 + 1 / 1.3 + 1 / 1.4) / 3, rel=1e-14)
    assert np.isnan(F[[0, 1, 5, 6]]).all()
    np.testing.assert_allclose(F, literal_eq1(times), rtol=1e-14)


def test_three_period_mean_on_a_chirp():
    # cos(phi(t)) with phi = 2 pi (f0 t + c t^2 / 2): its extrema are exactly where phi = k pi,
    # t_k = (sqrt(f0^2 + c k) - f0) / c, a known, steadily shortening period sequence (1 -> 2 Hz).
    f0, c = 1.0, 0.05
    t = np.arange(0.0, 20.0, 1e-3)
    y = np.cos(2 * np.pi * (f0 * t + 0.5 * c * t**2))
    k = np.arange(1, 100)
    tk = (np.sqrt(f0**2 + c * k) - f0) / c
    tk = tk[tk < t[-1] - 0.01]
    bb = peak_backbone(t, y, half_window=1, trim=0)
    assert len(bb) == tk.size
    # 3-point parabola at 1000 samples per second: vertex time error ~ (omega dt)^2 dt / 12 and the
    # chirp's asymmetry: measured 2.3e-8 s; 1e-6 s still resolves Eq. (1) far below the
    # period changes (at least 1.3 % from one extremum to the next).
    np.testing.assert_allclose(bb.time_s, tk, atol=1e-6)
    expected = literal_eq1(tk)
    assert np.array_equal(np.isnan(bb.frequency_hz), np.isnan(expected))
    # measured 1.0e-8 relative
    np.testing.assert_allclose(bb.frequency_hz, expected, rtol=1e-6)
    # and not something else: the single centred period 1 / T_i differs by up to 1.6e-4 relative
    # (the chirp's curvature of 1/T), so Eq. (1) is checked ~100x finer than the alternatives differ
    one_period = np.full(tk.size, np.nan)
    one_period[1:-1] = 1.0 / (tk[2:] - tk[:-2])
    sel = np.isfinite(expected)
    assert np.max(np.abs(one_period[sel] / expected[sel] - 1)) > 1e-6


# --- results, plot ------------------------------------------------------------------------------
def test_results_are_frozen_and_tabulate():
    bb = peak_backbone(*locked(0.05, 0.004, 0.0, 20.0))
    frame = bb.to_frame()
    assert list(frame.columns) == ["time_s", "amplitude", "frequency_hz", "omega_rad_s", "zeta", "side",
                                   "segment"]
    assert len(frame) == len(bb) and frame.attrs["method"] == "peak"
    assert set(np.unique(bb.side)) == {-1, 1}
    with pytest.raises(ValueError):
        bb.zeta[0] = 1.0  # read-only arrays
    with pytest.raises(dataclasses.FrozenInstanceError):
        bb.offset = 1.0  # frozen dataclass
    assert isinstance(bb.subset(bb.valid), Backbone) and bb.subset(bb.valid).valid.all()
    fit = fit_quadratic_damping(bb, OMEGA_S)
    table = fit.to_frame()
    assert {"zeta1", "hat_delta2", "hat_delta1", "delta1"} <= set(table.index)
    assert table.loc["zeta1", "estimate"] == fit.zeta1 and table.loc["zeta1", "std_error"] == fit.zeta1_se
    assert table.attrs["n_points"] == fit.n_points


@pytest.mark.parametrize("method", METHODS)
def test_plot_backbone_writes_png(tmp_path, method):
    t, y = locked(0.6, 0.004, 0.02, 60.0)
    bb = METHODS[method](t, y)
    soft = fit_softening(bb)
    fits = [soft, fit_quadratic_damping(bb, soft.omega_n), fit_log_decrement(bb)]
    out = tmp_path / "backbone.png"
    assert plot_backbone(bb, out, title="locked pendulum", fits=fits, amplitude_label="amplitude (rad)") == out
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["backbone.png"]  # no temporary file left behind
    # the slider with both Coulomb fits
    ts, xs, phys = slider(1000.0)
    sb = peak_backbone(ts, xs)
    hyper = fit_coulomb_damping(sb, phys.Omega_r, g=phys.g)
    plot_backbone(sb, tmp_path / "slider.png", fits=(hyper, fit_coulomb_decay(sb, phys.Omega_r, g=phys.g,
                                                                               zeta1=hyper.zeta1)))
    assert (tmp_path / "slider.png").read_bytes()[:4] == b"\x89PNG"
