"""The accuracy report (mhe.report) on a synthetic decaying sine with errors of known size.

The reference is ``0.4 exp(-t / 2.5) sin(2 pi 0.763 t)`` rad at 100 Hz for
12 s (the paper's locked-pendulum frequency and Vicon rate); every estimate is
the reference plus an error we chose, so each figure has an exact expected
value. Where the figure is a deterministic function of the drawn error it is
compared to that function to float round-off (rtol 1e-12); where it is
compared with a population value the tolerance is derived from the sample
size and stated next to it.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from pendulum_rig import DataError
from mhe.report import (
    AccuracyReport,
    MethodAccuracy,
    accuracy_report,
    dominant_period,
    find_extrema,
)
from mhe.plots import plot_accuracy

FS = 100.0
F0 = 0.763
W = 2 * math.pi * F0
TAU = 2.5
A0 = 0.4
DEG = math.degrees(1.0)


def signal(duration_s: float = 12.0, tau: float = TAU):
    t = np.arange(0.0, duration_s, 1.0 / FS)
    env = A0 * np.exp(-t / tau)
    theta = env * np.sin(W * t)
    theta_dot = env * (W * np.cos(W * t) - np.sin(W * t) / tau)
    return t, theta, theta_dot


def brute_extrema(y: np.ndarray, min_abs: float):
    """Strict discrete local extrema of a noise-free signal, above the threshold."""
    mid = y[1:-1]
    imax = np.flatnonzero((mid > y[:-2]) & (mid > y[2:])) + 1
    imin = np.flatnonzero((mid < y[:-2]) & (mid < y[2:])) + 1
    return imax[np.abs(y[imax]) >= min_abs], imin[np.abs(y[imin]) >= min_abs]


@pytest.fixture(scope="module")
def sine():
    return signal()


def test_rmse_max_and_range_of_a_known_error(sine):
    t, ref, _ = sine
    rng = np.random.default_rng(11)
    offset, sigma = 0.01, 0.005  # rad
    err = offset + sigma * rng.standard_normal(t.size)
    rep = accuracy_report(t, ref, {"noisy": {"theta_rad": ref + err}})
    m = rep.method("noisy")
    # the figures are functions of the drawn error: exact to round-off
    assert m.rmse_deg == pytest.approx(np.sqrt(np.mean(err**2)) * DEG, rel=1e-12)
    assert m.max_abs_deg == pytest.approx(np.max(np.abs(err)) * DEG, rel=1e-12)
    assert m.range_pct == pytest.approx(100 * np.sqrt(np.mean(err**2)) / (ref.max() - ref.min()), rel=1e-12)
    # and against the population value sqrt(offset^2 + sigma^2): the sample
    # mean of e^2 has std sqrt(2 sigma^4 + 4 offset^2 sigma^2 / N); 5 of them
    ms = offset**2 + sigma**2
    tol_ms = 5 * math.sqrt((2 * sigma**4 + 4 * offset**2 * sigma**2) / t.size)
    assert abs((m.rmse_deg / DEG) ** 2 - ms) < tol_ms
    assert m.coverage == 1.0 and m.n_frames == t.size
    assert m.n_gap_frames == 0 and math.isnan(m.rmse_gap_deg) and math.isnan(m.max_abs_gap_deg)
    assert math.isnan(m.theta_dot_rmse_deg_s) and math.isnan(m.within_2std)
    assert math.isnan(m.step_ms_median)


def test_constant_offset_is_exact(sine):
    t, ref, _ = sine
    rep = accuracy_report(t, ref, {"off": {"theta_rad": ref - 0.002}})
    m = rep.methods[0]
    assert m.rmse_deg == pytest.approx(0.002 * DEG, rel=1e-9)
    assert m.max_abs_deg == pytest.approx(0.002 * DEG, rel=1e-9)


def test_gap_figures_on_a_known_mask(sine):
    t, ref, _ = sine
    gap = np.zeros(t.size, bool)
    gap[300:350] = True  # 0.5 s dropout
    gap[800:810] = True
    inside, outside = 0.02, 0.005
    est = {
        "model_only": {"theta_rad": ref + np.where(gap, inside, outside)},
        "no_output": {"theta_rad": np.where(gap, np.nan, ref + outside)},
    }
    rep = accuracy_report(t, ref, est, gap_mask=gap)
    a, b = rep.method("model_only"), rep.method("no_output")
    assert a.n_gap_frames == 60 and a.n_gap_estimated == 60
    assert a.rmse_gap_deg == pytest.approx(inside * DEG, rel=1e-9)
    assert a.max_abs_gap_deg == pytest.approx(inside * DEG, rel=1e-9)
    n = t.size
    assert a.rmse_deg == pytest.approx(math.sqrt((60 * inside**2 + (n - 60) * outside**2) / n) * DEG, rel=1e-9)
    assert b.n_gap_frames == 60 and b.n_gap_estimated == 0
    assert math.isnan(b.rmse_gap_deg) and math.isnan(b.max_abs_gap_deg)
    assert b.coverage == pytest.approx((n - 60) / n, rel=1e-12)
    assert b.rmse_deg == pytest.approx(outside * DEG, rel=1e-9)  # NaN frames are not in the RMSE


def test_eq12_on_a_constant_scale_error(sine):
    t, ref, _ = sine
    rep = accuracy_report(t, ref, {"scaled": {"theta_rad": 1.01 * ref}})
    m = rep.methods[0]
    # |1.01 r - r| / |r| = 1 % at every extremum, whatever its size
    assert m.eq12_min_pct == pytest.approx(1.0, rel=1e-9)
    assert m.eq12_max_pct == pytest.approx(1.0, rel=1e-9)
    assert m.eq12_min_worst_pct == pytest.approx(1.0, rel=1e-9)
    pc = rep.per_cycle
    assert set(pc["kind"]) == {"min", "max"}
    np.testing.assert_allclose(pc["eq12_pct"], 1.0, rtol=1e-9)
    np.testing.assert_allclose(pc["rel_error_pct"], 1.0, rtol=1e-9)  # signed: the estimate is larger
    np.testing.assert_allclose(pc["eq12_peak_pct"], 1.0, rtol=1e-9)
    # the extrema are exactly the discrete extrema above 1 % of max |ref|
    imax, imin = brute_extrema(ref, 0.01 * np.abs(ref).max())
    np.testing.assert_array_equal(pc.loc[pc["kind"] == "max", "frame"], imax)
    np.testing.assert_array_equal(pc.loc[pc["kind"] == "min", "frame"], imin)
    assert (pc.loc[pc["kind"] == "min", "reference_deg"] < 0).all()
    assert pc["time_s"].is_monotonic_increasing
    assert list(pc.loc[pc["kind"] == "max", "cycle"]) == list(range(1, imax.size + 1))


def test_eq12_threshold_drops_small_extrema():
    # 12 s at tau = 1.5 s: the envelope falls to 3e-4 of its start, so the
    # late extrema are below 1 % of max |ref| and must not be used
    t, ref, _ = signal(tau=1.5)
    rep = accuracy_report(t, ref, {"e": {"theta_rad": ref + 1e-4}})
    pc = rep.per_cycle
    thr = 0.01 * np.abs(ref).max()
    assert rep.extremum_threshold_deg == pytest.approx(thr * DEG)
    assert (np.abs(pc["reference_deg"]) >= thr * DEG).all()
    all_max, all_min = brute_extrema(ref, 0.0)
    kept_max, kept_min = brute_extrema(ref, thr)
    assert kept_max.size < all_max.size and kept_min.size < all_min.size
    assert len(pc) == kept_max.size + kept_min.size


def test_extrema_robust_to_noise(sine):
    t, ref, _ = sine
    rng = np.random.default_rng(3)
    noisy = ref + 1e-4 * rng.standard_normal(t.size)  # 0.006 deg, like a fine encoder
    assert dominant_period(t, noisy) == pytest.approx(1 / F0, rel=0.02)  # crossings to one sample (0.01 s)
    # the smallest extremum here (4.1e-3 rad at 11.45 s) is above the
    # threshold (3.5e-3 rad) by 6 sigma: no extremum is at the border
    thr = 0.01 * np.abs(ref).max()
    imax, imin = find_extrema(t, noisy, min_abs=thr)
    emax, emin = brute_extrema(ref, thr)
    assert imax.size == emax.size and imin.size == emin.size  # no split or spurious peak
    # noise moves a discrete extremum along its cap: the cap is within
    # 4 sigma of the peak for |dt| <= sqrt(8 sigma / A) / omega (1 frame at
    # A = 0.3 rad, 10 at 4e-3 rad); one frame more for the sampling
    for found, exact in ((imax, emax), (imin, emin)):
        bound = np.ceil(FS * np.sqrt(8e-4 / np.abs(ref[exact])) / W) + 1
        assert (np.abs(found - exact) <= bound).all()


def test_theta_dot_rmse_given_and_computed(sine):
    t, ref, ref_dot = sine
    est = {"rate": {"theta_rad": ref, "theta_dot_rad_s": ref_dot + 0.1}}
    rep = accuracy_report(t, ref, est, reference_theta_dot_rad_s=ref_dot)
    assert rep.methods[0].theta_dot_rmse_deg_s == pytest.approx(0.1 * DEG, rel=1e-9)
    assert rep.reference_rate == "given"
    # computed by Savitzky-Golay: against the exact rate the error is the
    # derivative filter's bias; measured 3.4e-4 deg/s of a 110 deg/s peak
    # (3e-6 relative), checked at 1e-4 relative
    rep = accuracy_report(t, ref, {"exact": {"theta_rad": ref, "theta_dot_rad_s": ref_dot}})
    assert rep.methods[0].theta_dot_rmse_deg_s < 1e-4 * np.abs(ref_dot).max() * DEG
    assert "computed" in rep.reference_rate


def test_skip_and_speed_and_std(sine):
    t, ref, _ = sine
    err = np.where(t < 1.0, 0.5, 0.001)  # a large start-up transient
    std = np.full(t.size, 0.001)
    est = {"mhe": {"theta_rad": ref + err, "theta_std_rad": std}}
    rep = accuracy_report(t, ref, est, skip_s=1.0, speed={"mhe": (2.5, 4.0)}, reference="pendulum marker")
    m = rep.methods[0]
    assert m.n_frames == np.sum(t >= 1.0)
    assert m.rmse_deg == pytest.approx(0.001 * DEG, rel=1e-9)
    assert m.within_2std == 1.0
    assert (m.step_ms_median, m.step_ms_p95) == (2.5, 4.0)
    assert (rep.per_cycle["time_s"] >= 1.0).all()
    text = rep.to_text()
    assert "skipped" in text and "pendulum marker" in text and "mhe" in text
    assert "skipped" not in accuracy_report(t, ref, est).to_text()  # nothing dropped by default


def test_nan_reference_frames_are_left_out(sine):
    t, ref, _ = sine
    r = ref.copy()
    r[100:120] = np.nan
    rep = accuracy_report(t, r, {"e": {"theta_rad": ref + 0.003}})
    m = rep.methods[0]
    assert m.n_frames == t.size - 20 and m.coverage == 1.0
    assert m.rmse_deg == pytest.approx(0.003 * DEG, rel=1e-9)
    assert not rep.per_cycle["frame"].between(99, 120).any()


def test_report_types_frame_and_write(sine, tmp_path):
    t, ref, ref_dot = sine
    gap = np.zeros(t.size, bool)
    gap[400:450] = True
    est = {"a": {"theta_rad": 1.01 * ref, "theta_dot_rad_s": ref_dot, "theta_std_rad": np.full(t.size, 0.01)},
           "b": {"theta_rad": np.where(gap, np.nan, ref + 0.002)}}
    rep = accuracy_report(t, ref, est, gap_mask=gap, speed={"a": (1.0, 2.0)})
    assert isinstance(rep, AccuracyReport) and all(isinstance(m, MethodAccuracy) for m in rep.methods)
    with pytest.raises(AttributeError):
        rep.methods[0].rmse_deg = 0.0  # frozen
    frame = rep.to_frame()
    assert list(frame["method"]) == ["a", "b"] and "eq12_min_pct" in frame.columns
    paths = rep.write(tmp_path / "out")
    assert [p.name for p in paths] == ["accuracy.csv", "accuracy.txt", "per_cycle.csv"]
    back = pd.read_csv(paths[0])
    np.testing.assert_allclose(back["rmse_deg"], frame["rmse_deg"], rtol=1e-12)
    assert paths[1].read_text() == rep.to_text()
    assert len(pd.read_csv(paths[2])) == len(rep.per_cycle)
    pngs = plot_accuracy(t, ref, est, rep, tmp_path / "out", gap_mask=gap)
    assert [p.name for p in pngs] == ["estimate_over_reference.png", "error.png", "error_per_cycle.png"]
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no temp files left


@pytest.mark.parametrize("bad, field", [
    (dict(time_s=np.arange(10.0)), "reference_theta_rad"),  # length mismatch
    (dict(reference_theta_rad=np.full(1200, np.nan)), "reference_theta_rad"),
    (dict(estimates={"a": {"theta_rad": np.zeros(1200), "theta_ddot": np.zeros(1200)}}), "estimates['a']"),
    (dict(estimates={"a": {"theta_dot_rad_s": np.zeros(1200)}}), "estimates['a']"),
    (dict(estimates={"a": {"theta_rad": np.zeros(1199)}}), "estimates['a']['theta_rad']"),
    (dict(estimates={}), "estimates"),
    (dict(gap_mask=np.zeros(5, bool)), "gap_mask"),
    (dict(skip_s=-1.0), "skip_s"),
    (dict(skip_s=100.0), "skip_s"),
    (dict(speed={"zz": (1.0, 2.0)}), "speed"),
    (dict(reference_theta_dot_rad_s=np.zeros(3)), "reference_theta_dot_rad_s"),
])
def test_bad_input_raises_data_error(sine, bad, field):
    t, ref, _ = sine
    args = dict(time_s=t, reference_theta_rad=ref, estimates={"a": {"theta_rad": ref}})
    kw = {k: bad.pop(k) for k in list(bad) if k not in args}
    args.update(bad)
    with pytest.raises(DataError) as info:
        accuracy_report(args["time_s"], args["reference_theta_rad"], args["estimates"], **kw)
    assert info.value.field == field and info.value.file is None


def test_unknown_keyword_is_a_type_error(sine):
    t, ref, _ = sine
    with pytest.raises(TypeError):
        accuracy_report(t, ref, {"a": {"theta_rad": ref}}, gaps=None)
