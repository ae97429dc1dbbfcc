"""Moving-horizon estimation: against the Kalman filter and RTS smoother on a linear model,
time alignment, and accuracy on a synthetic rig identified from its own calibration trials."""

import dataclasses
from pathlib import Path
import importlib

import casadi as ca
import numpy as np
import pandas as pd
import pytest
from scipy.linalg import expm

from identification import identify
import mhe as mhe_pkg
from mhe import (EstimationError, MHEOptions, MovingHorizonEstimator, StateSpaceModel, WindowOptions, corrupt_marker,
                 estimate, estimator_model, linear_model, smooth, write_estimate)
from mhe.estimate import CSV_COLUMNS
from mhe.result import OUTLIER_FALSE_ALARM, nis_outliers, outlier_threshold
from mhe.cli import main
from pendulum_rig import DataError, Status, SynthOptions, TrialSpec, paper_preset, read_rig, read_trial, simulate_rig

#: The MHE's window options without C compilation (the small test models)
_UNCOMPILED = WindowOptions(compile=False)


# --- the linear reference: a textbook Kalman filter and RTS smoother ------------------------
def _oscillator(dt=0.01):
    w0, z = 2 * np.pi, 0.05
    A = expm(np.array([[0.0, 1.0], [-w0**2, -2 * z * w0]]) * dt)
    G = np.array([[0.5 * dt**2], [dt]])
    H = np.array([[1.0, 0.0], [1.0, 0.2]])
    return A, G, H


def _textbook_kf(A, G, H, Q, R, x0, P0, Y):
    """Standard KF; returns filtered and predicted means/covariances (missing entries dropped)."""
    T, nx = Y.shape[0], A.shape[0]
    xf, Pf, xp, Pp = (np.empty((T, nx)), np.empty((T, nx, nx)), np.empty((T, nx)), np.empty((T, nx, nx)))
    x, P = x0, P0
    for k in range(T):
        if k:
            x, P = A @ x, A @ P @ A.T + G @ Q @ G.T
        xp[k], Pp[k] = x, P
        m = np.isfinite(Y[k])
        if m.any():
            Hm, Rm = H[m], R[np.ix_(m, m)]
            K = P @ Hm.T @ np.linalg.inv(Hm @ P @ Hm.T + Rm)
            x = x + K @ (Y[k, m] - Hm @ x)
            P = (np.eye(nx) - K @ Hm) @ P
        xf[k], Pf[k] = x, P
    return xf, Pf, xp, Pp


def _textbook_rts(A, xf, Pf, xp, Pp):
    xs, Ps = xf.copy(), Pf.copy()
    for k in range(len(xf) - 2, -1, -1):
        C = Pf[k] @ A.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
        Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
    return xs, Ps


@pytest.fixture(scope="module")
def linear_case():
    rng = np.random.default_rng(5)
    dt, T = 0.01, 300
    A, G, H = _oscillator(dt)
    q_std, sig = 0.5, np.array([0.01, 0.02])          # q: spectral density, per-step var q^2/dt
    x = np.zeros((T, 2))
    x[0] = [0.3, 0.0]
    for k in range(T - 1):
        x[k + 1] = A @ x[k] + G[:, 0] * rng.normal() * q_std / np.sqrt(dt)
    Y = x @ H.T + sig * rng.normal(size=(T, 2))
    Y[60:100] = np.nan        # a gap of 40 frames, longer than the window
    Y[150:170, 1] = np.nan    # one channel missing
    Y[200, 0] = np.nan
    t = np.arange(T) * dt
    x0, P0 = np.array([0.25, 0.1]), np.diag([0.1**2, 0.5**2])
    Q, R = np.array([[q_std**2 / dt]]), np.diag(sig**2)
    kf = _textbook_kf(A, G, H, Q, R, x0, P0, Y)
    model = linear_model(A, G, H, q=[q_std], sigma=sig)
    return model, t, Y, x0, P0, kf, A


@pytest.mark.parametrize("solver, engine, compiled", [
    ("gauss-newton", "python", False), ("ipopt", "python", False), ("rti", "python", False),
    ("gauss-newton", "compiled", True), ("gauss-newton", "compiled", False), ("rti", "compiled", True)])
def test_mhe_equals_the_kalman_filter_on_a_linear_model(linear_case, solver, engine, compiled):
    # engine "compiled": the whole frame in one generated function (C, or CasADi's VM without it)
    model, t, Y, x0, P0, (xf, Pf, _, _), _ = linear_case
    window = WindowOptions(solver=solver, loss="quadratic", compile=compiled)
    res = MovingHorizonEstimator(model, options=MHEOptions(horizon=10, window=window, engine=engine),
                                 x_scale=[0.1, 1.0]).run(t, Y, x0=x0, P0=P0)
    # The Gaussian (quadratic) loss, not the robust default. A linear-Gaussian window with the exact (KF) arrival
    # cost is the full-information estimate, equal to the KF's filtered mean. The window is a quadratic problem
    # with linear constraints: one Gauss-Newton (or IPOPT Newton) step solves it exactly; measured <= 1.5e-14
    # for all three solvers on O(0.3) states (the compiled engine, C or VM: <= 5.1e-15, std 1.2e-14
    # relative), bound 1e-10 (rounding through the 40-frame gap)
    np.testing.assert_allclose(res.x, xf, atol=1e-10, rtol=0)
    np.testing.assert_allclose(res.x_std, np.sqrt(np.einsum("kii->ki", Pf)), rtol=1e-10)
    assert res.success


def test_smoother_equals_rts_on_a_linear_model(linear_case):
    model, t, Y, x0, P0, kf, A = linear_case
    xs, Ps = _textbook_rts(A, *kf)
    res = smooth(model, t, Y, x0=x0, P0=P0, x_scale=[0.1, 1.0], loss="quadratic")
    # one quadratic program solved by IPOPT to tol 1e-8 (scaled): 1e-8 absolute on O(0.3) states
    np.testing.assert_allclose(res.x, xs, atol=1e-8, rtol=0)
    np.testing.assert_allclose(res.x_std, np.sqrt(np.einsum("kii->ki", Ps)), rtol=1e-8)


def test_uncertainty_grows_through_a_gap(linear_case):
    model, t, Y, x0, P0, _, _ = linear_case
    res = MovingHorizonEstimator(model, options=MHEOptions(horizon=10, window=_UNCOMPILED),
                                 x_scale=[0.1, 1.0]).run(t, Y, x0=x0, P0=P0)
    sd = res.std("x0")[60:100]
    assert np.all(np.diff(sd) > 0)  # no measurement in the gap: the covariance only grows
    assert res.std("x0")[100] < sd[-1]  # and the first measurement after it shrinks it


def _ramp_model(sigma=1e-3):
    # x = [position, velocity]; the step uses dt, so a misaligned interval shows at once
    x = ca.SX.sym("x", 2)
    w = ca.SX.sym("w", 1)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", 1)
    xn = ca.vertcat(x[0] + dt * x[1] + 0.5 * dt**2 * w, x[1] + dt * w)
    step = ca.Function("ramp_step", [x, w, dt, p], [xn])
    out = ca.Function("ramp_out", [x, p], [x[0]])
    return StateSpaceModel(step=step, output=out, p=[0.0], q=[1e-3], sigma=[sigma],
                           state_names=("pos_m", "vel_m_s"), output_names=("pos_m",))


def test_time_alignment_with_irregular_timestamps():
    rng = np.random.default_rng(2)
    t = np.cumsum(np.r_[0.0, 0.01 + 0.01 * rng.random(199)])   # 10-20 ms intervals
    pos = 0.3 + 2.0 * t
    Y = pos[:, None].copy()
    res = MovingHorizonEstimator(_ramp_model(), options=MHEOptions(horizon=8, window=_UNCOMPILED),
                                 x_scale=[0.1, 1.0]).run(t, Y, x0=[0.3, 2.0], P0=np.diag([1e-4, 1e-2]))
    # exact data of a constant-velocity motion: frame k's estimate is the position at t_k.
    # Pairing the measurement with the neighbouring node would be off by 2 m/s * 10-20 ms = 20-40 mm,
    # a wrong interval would bend the velocity by ~50 %.
    np.testing.assert_allclose(res["pos_m"], pos, atol=1e-5)
    np.testing.assert_allclose(res["vel_m_s"], 2.0, atol=1e-3)


def test_bad_input_and_unknown_options():
    model = _ramp_model()
    with pytest.raises(TypeError):
        MHEOptions(horizn=10)
    with pytest.raises(DataError, match="horizon"):
        MHEOptions(horizon=1)
    with pytest.raises(TypeError):
        MHEOptions(solver="rti")                         # a window option: MHEOptions(window=...)
    with pytest.raises(DataError, match="solver"):
        WindowOptions(solver="newton")
    with pytest.raises(DataError, match="loss"):
        WindowOptions(loss="l1")
    with pytest.raises(DataError, match="window"):
        MHEOptions(window={"solver": "rti"})
    with pytest.raises(DataError, match="parameter_drift"):
        MHEOptions(parameter_drift=(0.1,))               # no parameter re-estimated
    # one default: the MHE's window is WindowOptions() (IPOPT's tol 1e-6; the smoother asks 1e-8)
    assert MHEOptions().window == WindowOptions() and WindowOptions().tol == 1e-6
    with pytest.raises(DataError, match="estimate"):
        window = dataclasses.replace(_UNCOMPILED, estimate=("mu",), prior_std=(0.1,))
        MovingHorizonEstimator(model, options=MHEOptions(window=window))
    est = MovingHorizonEstimator(model, options=MHEOptions(horizon=5, window=_UNCOMPILED), x_scale=[0.1, 1.0])
    t = np.arange(20) * 0.01
    with pytest.raises(DataError, match="Y"):
        est.run(t, np.zeros((20, 2)), x0=[0, 0], P0=np.eye(2))
    with pytest.raises(DataError, match="time_s"):
        est.run(t[::-1], np.zeros((20, 1)), x0=[0, 0], P0=np.eye(2))
    with pytest.raises(DataError, match="P0"):
        est.run(t, np.zeros((20, 1)), x0=[0, 0], P0=-np.eye(2))


# --- the rig ----------------------------------------------------------------------------------
RIG_TRIALS = (TrialSpec("locked_decay", "locked", 20.0, theta0_rad=0.5),
              TrialSpec("slider_decay", "slider", 3.0, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", 20.0, theta0_rad=0.5, r0_offset_mm=6.0),
              TrialSpec("coupled_holdout", "coupled", 20.0, theta0_rad=-0.4, in_manifest=False))


@pytest.fixture(scope="module")
def rig_case(tmp_path_factory):
    """0.15 mm noise, 100 Hz, dropout gaps, true stick-slip; identified from its own calibration trials."""
    out = tmp_path_factory.mktemp("mhe_rig")
    simulate_rig(paper_preset(), out, options=SynthOptions(trials=RIG_TRIALS, seed=3, formats=("c3d",)))
    rig = read_rig(out / "rig.toml")
    cal = identify(rig)
    trial = read_trial(out / "coupled_holdout.c3d")
    truth = pd.read_csv(out / "truth" / "coupled_holdout_states.csv.gz")
    return out, rig, cal, trial, truth["theta_rad"].to_numpy()


def _rmse_deg(a, b, mask=None):
    e = a - b
    ok = np.isfinite(e) if mask is None else (np.isfinite(e) & mask)
    return float(np.degrees(np.sqrt(np.mean(e[ok] ** 2))))


def _with_slider(trial, values):
    # a trial with the slider marker only: no pendulum marker, no encoder
    return dataclasses.replace(trial.select(markers=["SLIDER"], analogs=[]), markers={"SLIDER": values})


def test_mhe_beats_the_geometric_angle_and_matches_the_ekf(rig_case):
    _, rig, cal, trial, theta = rig_case
    # the estimators read the slider marker only: give them a trial that has nothing else
    only_slider = _with_slider(trial, trial.marker("SLIDER"))
    r_mhe = estimate(only_slider, cal, method="mhe", rig=rig)
    r_ekf = estimate(only_slider, cal, method="ekf", rig=rig)
    r_geo = estimate(only_slider, cal, method="geometric", rig=rig)
    mhe, ekf, geo = (_rmse_deg(r["theta_rad"], theta) for r in (r_mhe, r_ekf, r_geo))
    assert mhe < 0.01          # the target (measured about 0.003 deg)
    assert mhe < geo           # the corrected geometric angle: about 0.028 deg (0.15 mm / 316 mm)
    # same model and noise levels: on clean data the two agree closely; 5 % allows the
    # window's re-linearisation to differ from the EKF's one-step linearisation
    assert mhe <= 1.05 * ekf
    assert r_mhe.success
    df = r_mhe.to_frame()
    assert tuple(df.columns) == CSV_COLUMNS and len(df) == trial.n_frames


def test_mhe_bridges_a_gap_longer_than_the_window(rig_case):
    _, rig, cal, trial, theta = rig_case
    Y = trial.marker("SLIDER").copy()
    Y[700:760] = np.nan                      # 0.6 s: three windows of 20 frames
    res = estimate(_with_slider(trial, Y), cal, method="mhe", rig=rig)
    gap = np.zeros(len(Y), bool)
    gap[700:760] = True
    geo = estimate(_with_slider(trial, Y), cal, method="geometric", rig=rig)
    assert np.all(np.isnan(geo["theta_rad"][gap]))          # the geometric angle has nothing
    # the model carries the estimate across; measured max error ~0.003 deg: bound 0.01 deg
    err = np.degrees(np.abs(res["theta_rad"][gap] - theta[gap]))
    assert err.max() < 0.01
    sd = res.std("theta_rad")
    # the reported uncertainty grows across the gap (measured x1.12 with the identified, small
    # process noise; frame to frame theta's std also breathes with the swing phase) and the
    # first frames after the gap shrink it again
    assert sd[759] > 1.05 * sd[699]
    assert sd[770] < sd[759]


def test_huber_loss_bounds_the_error_of_outlier_frames(rig_case):
    _, rig, cal, trial, theta = rig_case
    Y = trial.marker("SLIDER").copy()
    bad = np.array([300, 301, 302, 900, 1400, 1401])
    # marker swaps of 17.5 mm, ~117 noise std (0.15 mm) in 3-D, ~67 per coordinate: below the gross
    # gate (mhe._monitor.GROSS_Z = 100 per coordinate), so the loss, not the gate, has to handle them
    Y[bad] += np.array([12.0, -8.0, 10.0])
    after = np.zeros(len(Y), bool)
    for i in bad:
        after[i:i + 100] = True
    tr = _with_slider(trial, Y)
    r_quad = estimate(tr, cal, rig=rig, options=MHEOptions(window=WindowOptions(loss="quadratic")))
    quad = _rmse_deg(r_quad["theta_rad"], theta, after)
    hub = _rmse_deg(estimate(tr, cal, rig=rig, options=MHEOptions())["theta_rad"], theta, after)   # huber
    # measured: quadratic ~0.022 deg after 25 mm swaps, Huber ~0.0023 deg (clean data: ~0.0016)
    assert quad > 0.008
    assert hub < 0.005
    # the quadratic MHE does not down-weight the swaps but marks them, by the same residual
    # test; the EKF by its NIS (the frames after a swap may be marked too: the filter was pulled)
    r_ekf = estimate(tr, cal, rig=rig, method="ekf")
    for res in (r_quad, r_ekf):
        assert res.outlier[bad].all()


def test_the_default_loss_survives_corrupted_markers_and_marks_them(rig_case):
    _, rig, cal, trial, theta = rig_case
    Y = trial.marker("SLIDER")
    # 12 seeded events in 19 s: ghost markers (1 frame), swaps (2-5), jumps (5-10 frames), 20-50 mm
    bad = corrupt_marker(trial.time_s, Y, seed=4, n_events=12)
    est = MovingHorizonEstimator(estimator_model(cal), options=MHEOptions())   # the defaults
    assert est.options.window.loss == "huber"
    clean = estimate(_with_slider(trial, Y), cal, rig=rig, method=est)
    dirty = estimate(_with_slider(trial, bad.marker_mm), cal, rig=rig, method=est)
    # 1.5x: the robust loss keeps the estimate near its clean accuracy (measured here 0.0038
    # against 0.0030 deg, 1.25x: an event every 1.6 s, the first in the second second; 1.0x on
    # the sample rig's 60 s, scripts/bench_loss.py); the quadratic MHE is 23x worse on this log
    assert _rmse_deg(dirty["theta_rad"], theta) < 1.5 * _rmse_deg(clean["theta_rad"], theta)
    # every frame moved by more than 20 mm (over 130 noise std) is marked (measured: all 30)
    big = bad.displacement_mm > 20.0
    assert big.sum() >= 12 and (dirty.outlier & big).sum() >= 0.9 * big.sum()
    # and almost no clean frame: P(chi2_3 > 27) = 6e-6 per frame; 0.1 % (2 of 2001 frames)
    # leaves room for a frame right next to an event only (measured: none, on either log; the
    # quadratic MHE, pulled by the events, marks 129 untouched frames after them)
    n = trial.n_frames
    assert clean.n_outliers < 0.001 * n
    assert (dirty.outlier & ~bad.injected).sum() < 0.001 * n
    assert dirty.to_frame()["outlier"].sum() == dirty.n_outliers and "outlier frames" in dirty.summary()


def test_huber_steps_reach_ipopts_estimate_as_fast_as_the_quadratic_loss(rig_case):
    _, rig, cal, trial, _ = rig_case
    short = trial.select(stop_s=4.0)
    # a jump, a swap, a ghost, 8-12 mm: below the gross gate (mhe._monitor.GROSS_Z), so the loss handles them
    bad = corrupt_marker(short.time_s, short.marker("SLIDER"), seed=2, n_events=3, distance_mm=(8.0, 12.0))
    tr = _with_slider(short, bad.marker_mm)
    gn, quad, ip = (estimate(tr, cal, rig=rig,
                             options=MHEOptions(window=WindowOptions(solver=s, loss=loss)))
                    for s, loss in (("gauss-newton", "huber"), ("gauss-newton", "quadratic"), ("ipopt", "huber")))
    # the generalised Gauss-Newton steps minimise the same objective as IPOPT: measured 5e-8 rad
    # apart (IPOPT stops at its acceptable level, 1e-4 on the scaled problem); 1e-6 rad is 50x
    # below the estimate's own error (~5e-5 rad) and far below the 6e-4 rad (measured) that separate
    # the Huber and the quadratic estimates on this log: 2e-4 keeps the two tolerances 200x apart
    np.testing.assert_allclose(gn["theta_rad"], ip["theta_rad"], atol=1e-6, rtol=0)
    assert np.abs(gn["theta_rad"] - quad["theta_rad"]).max() > 2e-4
    # with the loss's exact curvature as few steps as the quadratic loss (measured 3.01 against
    # 3.18 a window here; the plain Gauss-Newton step of the Huber residual takes 4.52)
    assert gn.iterations.mean() < 1.1 * quad.iterations.mean()


def test_gross_outliers_never_reach_a_solver(rig_case):
    # a 1e9 mm spike and a 1 m one: beyond GROSS_Z = 100 std per coordinate, so every method leaves
    # them out (treated as missing, flagged) and theta is as on the clean log; before the gate the
    # 1e9 spike made CasADi print 118 warning lines and the 1 m spike pulled theta by 0.8 degrees
    _, rig, cal, trial, theta = rig_case
    short = trial.select(stop_s=6.0)
    Y = short.marker("SLIDER")
    clean = {m: estimate(short, cal, rig=rig, method=m) for m in ("mhe", "ekf")}
    Ys = Y.copy()
    Ys[200] += 1e9
    Ys[350] += np.array([1000.0, 0.0, 0.0])
    tr = _with_slider(short, Ys)
    for m in ("mhe", "ekf", "ukf", "smoother"):
        res = estimate(tr, cal, rig=rig, method=m)
        assert res.outlier[[200, 350]].all() and res.info["gross_outliers"] == 2
        assert "2 beyond 100 std, not used" in res.summary()
        if m in clean:
            # a missing frame instead of a measured one: 1e-4 rad is 30x the MHE's error (~3e-6 rad
            # rms here is 0.002 deg), so a spike that leaked in (0.8 deg = 1.4e-2 rad) fails it
            np.testing.assert_allclose(res["theta_rad"], clean[m]["theta_rad"], atol=1e-4, rtol=0)
        # the 1 m spike by its innovation (~6,700 std); the 1e9 mm one, beyond ABSURD_MM = 10 km, before
        # any arithmetic (no innovation computed for it)
        assert res.nis[350] > 1e6 and np.isnan(res.nis[200])


def test_outlier_tests_share_one_false_alarm_rate():
    # the MHE's test: pseudo-Huber weight 1/sqrt(1 + |e|^2/delta^2) < 0.5, i.e. |e|^2 > 3 delta^2
    assert outlier_threshold(3.0) == pytest.approx(27.0)
    assert OUTLIER_FALSE_ALARM == pytest.approx(5.89e-6, rel=1e-2)
    # the filters': NIS beyond the chi-square quantile of that rate, per measured channel count
    Y = np.zeros((6, 3))
    Y[3:, 1:] = np.nan                                  # one channel measured: quantile 20.5
    nis = np.array([26.9, 27.1, np.nan, 20.4, 20.6, np.nan])
    np.testing.assert_array_equal(nis_outliers(nis, Y), [False, True, False, False, True, False])
    # seeded clean frames (chi-square, 3 dof): 2e5 of them give 1.2 false alarms on average;
    # 8 or more has probability 1e-5
    rng = np.random.default_rng(0)
    assert nis_outliers(rng.chisquare(3, 200_000), np.zeros((200_000, 3))).sum() < 8


def test_frames_whose_window_did_not_converge_are_named(rig_case):
    _, rig, cal, trial, _ = rig_case
    short = trial.select(stop_s=1.0)
    # one Gauss-Newton step, then one IPOPT iteration: (nearly) no window converges
    res = estimate(short, cal, rig=rig, options=MHEOptions(window=WindowOptions(gn_max_iter=1,
                                                                                       max_iter=1)))
    df = res.to_frame()
    assert tuple(df.columns) == CSV_COLUMNS
    named = df["status"] != "ok"
    assert named.sum() > 0.5 * len(df)
    np.testing.assert_array_equal(named.to_numpy(), ~res.converged)
    assert set(df.loc[named, "status"]) <= {"ipopt fallback: Solved_To_Acceptable_Level",
                                            "ipopt fallback: Solve_Succeeded",
                                            "failed: ipopt fallback: Maximum_Iterations_Exceeded"}
    n_fail = int((df["status"] == "failed: ipopt fallback: Maximum_Iterations_Exceeded").sum())
    assert (f"mhe: {len(df)} frames, {len(df) - named.sum()} converged, {named.sum()} fell back to IPOPT "
            f"({n_fail} did not converge: Maximum_Iterations_Exceeded) -- see the status column") in res.summary()
    assert np.isfinite(res["theta_rad"]).all()          # a result all the same: it is returned


def _failing_solver(monkeypatch, frames):
    """Make the window solves of the given frames report a non-converged status (either engine, frame
    by frame or a whole log at once: every step's record passes through FrameLoop._take)."""
    from mhe._loop import FrameLoop

    original = FrameLoop._take

    def take(self, rec, row):
        if rec.index in frames:
            rec.status = frames[rec.index]
        return original(self, rec, row)

    monkeypatch.setattr(FrameLoop, "_take", take)


def test_estimate_command_names_unconverged_frames_and_exits_0(rig_case, tmp_path, capsys, monkeypatch):
    out, rig, cal, trial, _ = rig_case
    cal_path = cal.write_json(tmp_path / "calibration.json")
    failed = Status.from_solver("Maximum_Iterations_Exceeded", solver="IPOPT", fallback=True)
    _failing_solver(monkeypatch, {100: failed, 101: failed,
                                  500: Status.from_solver("Solve_Succeeded", solver="IPOPT", fallback=True)})
    csv = tmp_path / "estimate.csv"
    rc = main(["estimate", str(out / "coupled_holdout.c3d"), "--calibration", str(cal_path), "--out", str(csv)])
    assert rc == 0
    df = pd.read_csv(csv, keep_default_na=False)
    assert df.loc[[100, 101], "status"].tolist() == ["failed: ipopt fallback: Maximum_Iterations_Exceeded"] * 2
    assert df.loc[500, "status"] == "ipopt fallback: Solve_Succeeded"
    # the sample log's own fallbacks (0-2 windows) are named too; everything else is ok
    others = df.drop(index=[100, 101, 500])["status"]
    assert (others != "ok").sum() <= 3
    n = len(df)
    n_ok = int((df["status"] == "ok").sum())
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("mhe: ") and "frames" in ln]
    assert len(lines) == 1
    assert lines[0].startswith(f"mhe: {n} frames, {n_ok} converged, {n - n_ok} fell back to IPOPT (2 did not "
                               "converge: Maximum_Iterations_Exceeded) -- see the status column; ")


@pytest.mark.parametrize("failure", ["diverged", "not finite"])
def test_estimate_command_without_a_usable_result_exits_3_and_writes_nothing(rig_case, tmp_path, capsys,
                                                                            monkeypatch, failure):
    out, rig, cal, trial, _ = rig_case
    cal_path = cal.write_json(tmp_path / "calibration.json")
    real_ekf = mhe_pkg.ekf

    def ekf(*args, **kw):
        if failure == "diverged":
            raise RuntimeError("ekf: the estimate became non-finite at frame 7 (t = 0.07 s)")
        fr = real_ekf(*args, **kw)
        fr.x[300:310, 0] = np.nan                     # tracked frames (the first gap is later)
        return fr

    assert np.isfinite(trial.marker("SLIDER")[300:310]).all()
    monkeypatch.setattr(importlib.import_module("mhe._methods").EKFMethod, "filter", staticmethod(ekf))
    csv = tmp_path / "estimate.csv"
    rc = main(["estimate", str(out / "coupled_holdout.c3d"), "--calibration", str(cal_path), "--out", str(csv),
               "--method", "ekf", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and len(err) == 1 and not csv.exists()
    expected = "became non-finite at frame 7" if failure == "diverged" else "theta is not finite on 10 tracked frames"
    assert expected in err[0] and "nothing written" in err[0]
    with pytest.raises(EstimationError, match="ekf: "):
        estimate(trial.select(stop_s=5.0), cal, method="ekf", rig=rig)


def test_warm_start_cuts_the_iterations(rig_case):
    _, rig, cal, trial, _ = rig_case
    short = trial.select(stop_s=5.0)
    warm = estimate(short, cal, rig=rig, options=MHEOptions(warm_start=True))
    cold = estimate(short, cal, rig=rig, options=MHEOptions(warm_start=False))
    # measured: ~2 Gauss-Newton steps per frame warm, ~6 cold
    assert warm.iterations.mean() < 0.6 * cold.iterations.mean()


def test_re_estimated_parameter_recovers_a_wrong_calibration(rig_case):
    _, rig, cal, trial, theta = rig_case
    truth = 0.004                                   # delta1 of the paper preset
    wrong = dataclasses.replace(cal, parameters=cal.parameters.replace(delta1=1.2 * cal.parameters.delta1))
    short = trial.select(stop_s=10.0)
    fixed = estimate(short, wrong, rig=rig)
    window = WindowOptions(estimate=("delta1",), prior_std=(0.5 * cal.parameters.delta1,))
    joint = estimate(short, wrong, rig=rig, options=MHEOptions(window=window))
    assert joint.parameters.shape == (short.n_frames, 1)
    # joint estimation pulls the 20 % error back: measured 0.00400 after 10 s (identified: 0.00402)
    assert abs(joint.parameters[-1, 0] - truth) < 0.02 * truth
    # and the angle with it: measured 0.098 deg with the wrong damping fixed, 0.004 deg re-estimated
    n = short.n_frames
    assert _rmse_deg(fixed["theta_rad"], theta[:n]) > 0.05
    assert _rmse_deg(joint["theta_rad"], theta[:n]) < 0.01


def test_estimate_command_writes_the_csv_and_the_report(rig_case, tmp_path, capsys):
    out, rig, cal, trial, _ = rig_case
    cal_path = cal.write_json(tmp_path / "calibration.json")
    csv = tmp_path / "estimate.csv"
    rc = main(["estimate", str(out / "coupled_holdout.c3d"), "--calibration", str(cal_path), "--rig",
               str(out / "rig.toml"), "--out", str(csv), "--method", "ekf", "--report", str(tmp_path / "rep"),
               "--quiet"])
    assert rc == 0
    df = pd.read_csv(csv)
    assert tuple(df.columns) == CSV_COLUMNS and len(df) == trial.n_frames
    assert CSV_COLUMNS[:6] == ("time_s", "theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s", "theta_std_rad")
    assert (df["status"] == "ok").all()          # the EKF has no solver to fail
    assert (tmp_path / "rep" / "accuracy.csv").is_file()
    mot = tmp_path / "estimate.mot"
    assert main(["estimate", str(out / "coupled_holdout.c3d"), "--calibration", str(cal_path), "--rig",
                 str(out / "rig.toml"), "--out", str(mot), "--method", "geometric", "--quiet"]) == 0
    head = mot.read_text().splitlines()[:10]
    assert "inDegrees=yes" in head and "endheader" in head and "status_0=ok" in head


def test_estimate_command_bad_input_is_one_line(rig_case, tmp_path, capsys):
    out, _, _, _, _ = rig_case
    rc = main(["estimate", str(out / "coupled_holdout.c3d"), "--calibration", str(tmp_path / "none.json"),
               "--out", str(tmp_path / "e.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "none.json" in err[0]
    assert not (tmp_path / "e.csv").exists()


def test_estimate_command_engine(rig_case, tmp_path, capsys):
    from pendulum_rig import write_c3d

    """--engine python runs the previous per-frame path (the same CSV to rounding); --engine compiled
    with a solver it does not cover is one line naming the option, exit 2, nothing written."""
    out, rig, cal, trial, _ = rig_case
    cal_path = cal.write_json(tmp_path / "calibration.json")
    short = tmp_path / "short.c3d"
    write_c3d(trial.select(stop_s=3.0), short)
    tables = {}
    for engine in ("python", "compiled"):
        csv = tmp_path / f"{engine}.csv"
        assert main(["estimate", str(short), "--calibration", str(cal_path), "--out", str(csv),
                     "--engine", engine]) == 0
        tables[engine] = pd.read_csv(csv)
    # the two engines agree to rounding (tests/test_compiled_mhe.py); the CSV keeps 10 digits
    np.testing.assert_allclose(tables["compiled"]["theta_rad"], tables["python"]["theta_rad"], atol=1e-9)
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    rc = main(["estimate", str(short), "--calibration", str(cal_path), "--out", str(bad), "--engine", "compiled",
               "--solver", "ipopt"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "engine" in err[0] and not bad.exists()


def test_write_estimate_rejects_an_unknown_suffix(rig_case, tmp_path):
    _, rig, cal, trial, _ = rig_case
    res = estimate(trial.select(stop_s=1.0), cal, method="naive", rig=rig)
    # no residual, no outlier test: the column is there, all 0
    assert res.n_outliers == 0 and set(res.to_frame()["outlier"]) == {0}
    with pytest.raises(DataError, match="suffix"):
        write_estimate(res, tmp_path / "e.txt")
    with pytest.raises(TypeError):
        estimate(trial, cal, methd="mhe")


def test_demo_without_a_usable_result_exits_3(rig_case, tmp_path, capsys, monkeypatch):
    import identification
    from identification import FitError

    out, rig, cal, _, _ = rig_case
    args = ["demo", "--rig", str(out / "rig.toml"), "--trial", str(out / "coupled_holdout.c3d"), "--out",
            str(tmp_path), "--quiet"]
    # the identification fails: nothing written
    def no_fit(*a, **kw):
        raise FitError("Maximum_Iterations_Exceeded", 2, 1.0, 0.1)

    monkeypatch.setattr(identification, "identify", no_fit)
    assert main(args) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Maximum_Iterations_Exceeded" in err[0]
    assert not (tmp_path / "calibration.json").exists() and not (tmp_path / "estimates").exists()
    # one method diverges: its file is not written (a stale one from an earlier run goes), the
    # others and the report are, and the demo exits 3 naming it
    monkeypatch.setattr(identification, "identify", lambda *a, **kw: cal)

    def ukf(*a, **kw):
        raise RuntimeError("ukf: the estimate became non-finite at frame 9 (t = 0.09 s)")

    monkeypatch.setattr(importlib.import_module("mhe._methods").UKFMethod, "filter", staticmethod(ukf))
    (tmp_path / "estimates").mkdir()
    (tmp_path / "estimates" / "ukf.csv").write_text("stale")
    assert main(args) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ukf: the estimate became non-finite at frame 9" in err[0]
    assert not (tmp_path / "estimates" / "ukf.csv").exists()
    for label in ("mhe", "mhe-rti", "ekf", "smoother", "geometric"):
        assert (tmp_path / "estimates" / f"{label}.csv").is_file()
    acc = pd.read_csv(tmp_path / "report" / "accuracy.csv").set_index("method")
    assert "ukf" not in acc.index and "mhe" in acc.index


def test_demo_runs_end_to_end_on_the_sample_rig(tmp_path, capsys):
    # the README's first command, on the embedded sample rig (about 40 s on 2 cores)
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert main(["demo", "--rig", str(root / "data" / "sample" / "rig.toml"), "--out", str(tmp_path), "--quiet"]) == 0
    acc = pd.read_csv(tmp_path / "report" / "accuracy.csv").set_index("method")
    # against the encoder (itself 0.0016 deg RMS from the truth): measured 0.0027 deg
    assert acc.loc["mhe", "rmse_deg"] < 0.01
    assert acc.loc["mhe", "rmse_deg"] < acc.loc["geometric", "rmse_deg"]
    for name in ("calibration.json", "estimates/mhe.csv", "report/estimate_over_reference.png",
                 "report/error_per_cycle.png"):
        assert (tmp_path / name).is_file()
    out = capsys.readouterr().out
    assert "accuracy against the encoder" in out


def test_frame_statuses_are_status_objects_written_as_estimate_csv_names_them():
    from mhe import EstimateResult
    from mhe.result import NO_SOLVER
    from mhe.horizon import non_finite
    from mhe.window import GN_CONVERGED, RTI_STEP

    ipopt = dict(solver="IPOPT", fallback=True)
    names = (GN_CONVERGED, Status.from_solver("Solved_To_Acceptable_Level", **ipopt),
             Status.from_solver("Maximum_Iterations_Exceeded", **ipopt), non_finite(RTI_STEP), RTI_STEP,
             Status.from_solver("Solve_Succeeded", solver="sqpmethod"), non_finite(GN_CONVERGED))
    T = 9

    def result(method, **kw):
        return EstimateResult(time_s=np.arange(T) * 0.01, x=np.zeros((T, 1)), x_std=np.zeros((T, 1)),
                              state_names=("x0",), method=method, step_s=np.zeros(T),
                              iterations=np.zeros(T, dtype=int), **kw)

    res = result("mhe", frame_status=np.array([0, 0, 1, 2, 2, 3, 4, 5, 6]), status_names=names)
    # the texts of the string statuses before (estimate.csv's status column, the summary line)
    fell = "failed: ipopt fallback: Maximum_Iterations_Exceeded"
    assert list(res.status_text()) == ["ok", "ok", "ipopt fallback: Solved_To_Acceptable_Level", fell, fell,
                                       "failed: rti step (non-finite)", "ok", "ok", "failed: converged (non-finite)"]
    assert res.converged.tolist() == [True, True, False, False, False, False, True, True, False]
    assert not res.success and res.status_names[2].outcome.value == "the iteration limit was reached"
    assert res.status == {"converged": 2, "ipopt fallback: Solved_To_Acceptable_Level": 1, fell: 2,
                          "failed: rti step (non-finite)": 1, "rti step": 1, "Solve_Succeeded": 1,
                          "failed: converged (non-finite)": 1}
    assert res.summary() == ("mhe: 9 frames, 4 converged, 3 fell back to IPOPT (2 did not converge: "
                             "Maximum_Iterations_Exceeded), 2 did not converge: rti step (non-finite) 1, "
                             "converged (non-finite) 1 -- see the status column; 0 outlier frames")
    ekf = result("ekf")
    assert ekf.status_names == (NO_SOLVER,) and ekf.status == {"ok": T} and ekf.success
    assert ekf.summary() == "ekf: 9 frames; 0 outlier frames"
    with pytest.raises(DataError, match="status_names"):
        result("mhe", status_names=("ok",))


def test_estimate_builds_each_model_and_mhe_once_for_equal_calibrations(sample_calibration, tmp_path):
    # rockit's rule: a loop of estimate() over logs builds the rig model and the MHE's NLP once.
    # The key is the calibration's content: a copy read back from calibration.json hits the same
    # build, a changed noise level does not (it would be a different model)
    import dataclasses as dc

    from identification import read_calibration
    from mhe import estimate
    from mhe._built import _BUILT
    from pendulum_rig import read_trial

    _BUILT.clear()
    log = read_trial(Path(__file__).parents[1] / "data" / "sample" / "coupled_holdout.c3d").select(stop_s=1.0)
    first = estimate(log, sample_calibration)
    assert len(_BUILT._items) == 2                       # the model and the MHE
    again = estimate(log, read_calibration(sample_calibration.write_json(tmp_path / "c.json")))
    assert len(_BUILT._items) == 2
    np.testing.assert_array_equal(first["theta_rad"], again["theta_rad"])   # the same solves
    estimate(log, dc.replace(sample_calibration, marker_sigma_mm=2 * sample_calibration.marker_sigma_mm))
    assert len(_BUILT._items) == 4
    # a built MHE is passed as the method; options beside it would be ignored, so they are refused
    est = MovingHorizonEstimator(estimator_model(sample_calibration), options=MHEOptions(horizon=10))
    assert estimate(log, sample_calibration, method=est).info["horizon"] == 10
    with pytest.raises(DataError, match="options"):
        estimate(log, sample_calibration, method=est, options=MHEOptions(horizon=20))
