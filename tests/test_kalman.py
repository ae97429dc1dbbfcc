"""EKF, UKF and RTS smoother (pendulum_rig.kalman): textbook equivalence on a linear model, the rig (seeded)."""

import numpy as np
import pytest
from scipy.linalg import expm

from identification import Calibration
from identification.result import FitInfo
from pendulum_rig import DataError, Geometry, ModelOptions, Outcome, Status, build_model, paper_nondimensional
from pendulum_rig.gaussian import joseph_update
from pendulum_rig.kalman import FilterResult, ekf, rts_smoother, ukf
from pendulum_rig.statespace import linear_model, rig_model

DT = 0.01


# --- a linear model: discretised damped oscillator, 2 states, 1 noise channel, 2 outputs ---------
def oscillator(omega=2 * np.pi * 1.5, zeta=0.05, dt=DT):
    """Exact zero-order-hold discretisation: w is an acceleration held over the interval."""
    Ac = np.array([[0.0, 1.0], [-omega**2, -2 * zeta * omega]])
    Bc = np.array([[0.0], [1.0]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = Ac, Bc
    E = expm(M * dt)
    A, G = E[:2, :2], E[:2, 2:]
    H = np.array([[1.0, 0.0], [0.5, 0.1]])
    return A, G, H


Q_TRUE = 0.4  # spectral density of the acceleration noise (m s^-1.5): per-step std Q_TRUE / sqrt(DT)
SIGMA = np.array([0.01, 0.02])


def simulate_linear(A, G, H, q, sigma, T, seed):
    rng = np.random.default_rng(seed)
    x = np.zeros((T, 2))
    x[0] = [0.05, 0.0]
    w = rng.normal(0.0, q / np.sqrt(DT), size=T)
    for k in range(T - 1):
        x[k + 1] = A @ x[k] + G[:, 0] * w[k]
    Y = x @ H.T + rng.normal(0.0, 1.0, size=(T, 2)) * sigma
    return x, Y


def with_gaps(Y, seed):
    """About 10% of frames with one channel missing, and 30 frames with nothing."""
    Y = Y.copy()
    rng = np.random.default_rng(seed)
    one = rng.random(Y.shape[0]) < 0.1
    Y[one, rng.integers(0, 2, size=int(one.sum()))] = np.nan
    Y[100:130] = np.nan
    return Y


def textbook_kf(A, G, H, q, sigma, time_s, Y, x0, P0):
    """Plain Kalman filter, standard form P = (I - K H) P; returns x, P, x_pred, P_pred, nis, loglik."""
    T, nx = Y.shape[0], A.shape[0]
    R = np.diag(sigma**2)
    x, P = x0.copy(), P0.copy()
    X, PP, Xp, PPp, nis = (np.zeros((T, nx)), np.zeros((T, nx, nx)), np.zeros((T, nx)), np.zeros((T, nx, nx)),
                           np.full(T, np.nan))
    ll = 0.0
    for k in range(T):
        Xp[k], PPp[k] = x, P
        m = np.isfinite(Y[k])
        if m.any():
            Hm, Rm = H[m], R[np.ix_(m, m)]
            e = Y[k, m] - Hm @ x
            S = Hm @ P @ Hm.T + Rm
            K = P @ Hm.T @ np.linalg.inv(S)
            x = x + K @ e
            P = (np.eye(nx) - K @ Hm) @ P
            nis[k] = e @ np.linalg.inv(S) @ e
            ll += -0.5 * (m.sum() * np.log(2 * np.pi) + np.log(np.linalg.det(S)) + nis[k])
        X[k], PP[k] = x, P
        if k < T - 1:
            dt = time_s[k + 1] - time_s[k]
            Q = G @ np.diag(np.atleast_1d(q)**2 / dt) @ G.T
            x, P = A @ x, A @ P @ A.T + Q
    return X, PP, Xp, PPp, nis, ll


def textbook_rts(A, X, PP, Xp, PPp):
    Xs, Ps = X.copy(), PP.copy()
    for k in range(X.shape[0] - 2, -1, -1):
        C = PP[k] @ A.T @ np.linalg.inv(PPp[k + 1])
        Xs[k] = X[k] + C @ (Xs[k + 1] - Xp[k + 1])
        Ps[k] = PP[k] + C @ (Ps[k + 1] - PPp[k + 1]) @ C.T
    return Xs, Ps


def rel(a, b):
    """Largest difference relative to the largest reference entry."""
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b))


@pytest.fixture(scope="module")
def linear_case():
    A, G, H = oscillator()
    T = 400
    time_s = np.arange(T) * DT
    _, Y = simulate_linear(A, G, H, Q_TRUE, SIGMA, T, seed=1)
    Y = with_gaps(Y, seed=2)
    model = linear_model(A, G, H, q=[Q_TRUE], sigma=SIGMA)
    x0, P0 = np.array([0.0, 0.1]), np.diag([0.1**2, 0.5**2])
    ref = textbook_kf(A, G, H, Q_TRUE, SIGMA, time_s, Y, x0, P0)
    return model, A, time_s, Y, x0, P0, ref


@pytest.mark.parametrize("filt", [ekf, ukf])
def test_filters_equal_the_textbook_kalman_filter_on_a_linear_model(linear_case, filt):
    model, A, time_s, Y, x0, P0, (X, PP, Xp, PPp, nis, ll) = linear_case
    assert np.isnan(Y[100:130]).all() and (np.isnan(Y).sum(axis=1) == 1).sum() > 20
    res = filt(model, time_s, Y, x0=x0, P0=P0)
    assert isinstance(res, FilterResult) and res.method == filt.__name__
    # Same arithmetic up to rounding in a different (Joseph) form: about 1e-15 is
    # seen on this well-conditioned case, so 1e-9 only catches real differences.
    assert rel(res.x, X) < 1e-9
    assert rel(res.P, PP) < 1e-9
    assert rel(res.x_pred, Xp) < 1e-9
    assert rel(res.P_pred, PPp) < 1e-9
    np.testing.assert_array_equal(np.isnan(res.nis), np.isnan(nis))
    assert rel(res.nis[~np.isnan(nis)], nis[~np.isnan(nis)]) < 1e-9
    assert abs(res.loglik - ll) < 1e-9 * abs(ll)
    assert res.step_s.shape == (len(time_s),) and np.all(res.step_s > 0)
    df = res.to_frame()
    assert list(df.columns) == ["time_s", "x0", "x1", "x0_std", "x1_std"]
    np.testing.assert_allclose(df["x1_std"], np.sqrt(PP[:, 1, 1]), rtol=1e-9)


def test_rts_smoother_equals_the_textbook_smoother(linear_case):
    model, A, time_s, Y, x0, P0, (X, PP, Xp, PPp, nis, ll) = linear_case
    Xs, Ps = textbook_rts(A, X, PP, Xp, PPp)
    for filt in (ekf, ukf):
        res = filt(model, time_s, Y, x0=x0, P0=P0)
        sm = rts_smoother(model, res)
        assert sm.method == f"{filt.__name__}+rts"
        assert rel(sm.x, Xs) < 1e-9
        assert rel(sm.P, Ps) < 1e-9
        np.testing.assert_array_equal(sm.x[-1], res.x[-1])  # the last frame is the filtered one
    # smoothing only adds information: trace never above the filter's
    assert np.all(np.trace(sm.P, axis1=1, axis2=2) <= np.trace(PP, axis1=1, axis2=2) * (1 + 1e-12))
    # with Y the nis column is the normalised squared smoothed residual (NaN in the gap)
    sm_y = rts_smoother(model, ekf(model, time_s, Y, x0=x0, P0=P0), Y=Y)
    assert np.isnan(sm_y.nis[100:130]).all() and np.all(np.isfinite(sm_y.nis[:100]))


def test_covariance_grows_through_an_all_missing_gap(linear_case):
    model, A, time_s, Y, x0, P0, _ = linear_case
    for filt in (ekf, ukf):
        res = filt(model, time_s, Y, x0=x0, P0=P0)
        tr = np.trace(res.P, axis1=1, axis2=2)
        assert np.all(np.diff(tr[99:130]) > 0)  # from the last measured frame through the gap
        assert tr[130] < tr[129]  # and the first measurement after it shrinks it again
        assert np.all(np.isnan(res.nis[100:130]))


def test_loglik_is_largest_near_the_true_q():
    A, G, H = oscillator()
    T = 3000
    time_s = np.arange(T) * DT
    _, Y = simulate_linear(A, G, H, Q_TRUE, SIGMA, T, seed=5)
    x0, P0 = np.zeros(2), np.diag([0.1**2, 0.5**2])
    ll = []
    for f in (0.3, 1.0, 3.0):
        m = linear_model(A, G, H, q=[f * Q_TRUE], sigma=SIGMA)
        ll.append(ekf(m, time_s, Y, x0=x0, P0=P0).loglik)
    # A factor 3 in q is a factor 9 in the process variance: the expected loss in
    # log-likelihood is a KL divergence that grows linearly in T (here several
    # hundred nats), while its sampling spread grows like sqrt(T) (tens of nats).
    # A margin of 20 nats is therefore far from both the noise and the signal.
    assert ll[1] > ll[0] + 20 and ll[1] > ll[2] + 20
    # the NIS of the true model averages the number of channels (2), within a few %
    res = ekf(linear_model(A, G, H, q=[Q_TRUE], sigma=SIGMA), time_s, Y, x0=x0, P0=P0)
    assert abs(np.mean(res.nis[50:]) - 2.0) < 0.15  # std of the mean ~ sqrt(2*2/3000) = 0.04


def test_joseph_update_drops_missing_channels():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(3, 3))
    P = B @ B.T + np.eye(3)
    H = rng.normal(size=(2, 3))
    R = np.diag([0.5, 0.2])
    x, y_pred = rng.normal(size=3), rng.normal(size=2)
    y = np.array([np.nan, 0.7])
    xn, Pn, e, S = joseph_update(x, P, y, y_pred, H, R)
    h = H[1:]
    K = P @ h.T / (h @ P @ h.T + 0.2)
    np.testing.assert_allclose(xn, x + K[:, 0] * (0.7 - y_pred[1]), rtol=1e-12)
    np.testing.assert_allclose(Pn, P - K @ h @ P, rtol=1e-12, atol=1e-12)
    assert e.shape == (1,) and S.shape == (1, 1)
    xs, Ps, e0, S0 = joseph_update(x, P, [np.nan, np.nan], y_pred, H, [0.5, 0.2])
    np.testing.assert_array_equal(xs, x)
    np.testing.assert_array_equal(Ps, P)
    assert e0.shape == (0,) and S0.shape == (0, 0)


def test_bad_inputs_raise_data_error(linear_case):
    model, A, time_s, Y, x0, P0, _ = linear_case
    for filt in (ekf, ukf):
        with pytest.raises(DataError, match=r"Y: expected shape \(T, ny\) = \(400, 2\), found shape \(400, 3\)"):
            filt(model, time_s, np.zeros((400, 3)), x0=x0, P0=P0)
        with pytest.raises(DataError, match="Y: expected shape"):
            filt(model, time_s[:-1], Y, x0=x0, P0=P0)
        with pytest.raises(DataError, match="x0: expected shape"):
            filt(model, time_s, Y, x0=np.zeros(3), P0=P0)
        with pytest.raises(DataError, match="P0: expected shape"):
            filt(model, time_s, Y, x0=x0, P0=np.eye(3))
        with pytest.raises(DataError, match="P0: expected a symmetric"):
            filt(model, time_s, Y, x0=x0, P0=np.array([[1.0, 0.5], [0.0, 1.0]]))
        with pytest.raises(DataError, match="P0: expected a positive definite"):
            filt(model, time_s, Y, x0=x0, P0=np.diag([1.0, -1e-3]))
        t_bad = time_s.copy()
        t_bad[10] = t_bad[9]
        with pytest.raises(DataError, match="time_s: expected strictly increasing"):
            filt(model, t_bad, Y, x0=x0, P0=P0)
        t_bad[10] = np.nan
        with pytest.raises(DataError, match="time_s: expected finite"):
            filt(model, t_bad, Y, x0=x0, P0=P0)
        Y_bad = Y.copy()
        Y_bad[3, 1] = np.inf
        with pytest.raises(DataError, match="Y: expected finite values or NaN"):
            filt(model, time_s, Y_bad, x0=x0, P0=P0)
    with pytest.raises(DataError, match="alpha"):
        ukf(model, time_s, Y, x0=x0, P0=P0, alpha=0.0)


def test_ukf_small_alpha_agrees_but_loses_digits(linear_case):
    model, A, time_s, Y, x0, P0, (X, PP, *_) = linear_case
    res = ukf(model, time_s, Y, x0=x0, P0=P0, alpha=1e-3)
    # alpha = 1e-3 puts a weight of about -1/alpha^2 = -1e6 on the centre point:
    # about 6 of the 16 digits cancel, hence 1e-6 rather than 1e-9 here.
    assert rel(res.x, X) < 1e-6 and rel(res.P, PP) < 1e-6


def test_irregular_time_and_progress():
    A, G, H = oscillator()
    # the linear model's step ignores dt, but the process noise uses it: q^2 / dt
    rng = np.random.default_rng(9)
    T = 2100
    time_s = np.cumsum(rng.uniform(0.005, 0.015, size=T))
    Y = rng.normal(size=(T, 2)) * SIGMA
    model = linear_model(A, G, H, q=[Q_TRUE], sigma=SIGMA)
    x0, P0 = np.zeros(2), np.eye(2)
    ref = textbook_kf(A, G, H, Q_TRUE, SIGMA, time_s, Y, x0, P0)
    lines = []
    res = ukf(model, time_s, Y, x0=x0, P0=P0, progress=lines.append)
    assert rel(res.x, ref[0]) < 1e-9 and rel(res.P, ref[1]) < 1e-9
    # the run takes well under the reporter's 5 s: only the last line, the frames with thousands separators
    assert len(lines) == 1 and lines[0].startswith("ukf: 100 % (2,100 of 2,100 frames) in ")


# --- the rig ---------------------------------------------------------------------------------
SIGMA_MM = 0.15


@pytest.fixture(scope="module")
def rig_case():
    nd = paper_nondimensional()
    geo = Geometry(pivot_mm=(100, 200, 1500), yaw_rad=0.3, slider_lateral_mm=8, slider_out_of_plane_mm=12)
    cal = Calibration(rig="test", method="shooting", parameters=nd, std={}, derived=nd.derived(), derived_std={},
                      geometry=geo, marker_sigma_mm=SIGMA_MM,
                      fit=FitInfo(Status(Outcome.SUCCESS, detail="truth"), True, 0, 0.0),
                      model=ModelOptions(normal_force="physical", smoothing="tanh", eps=1e-3))
    time_s = np.arange(2001) * 0.01  # 20 s at 100 Hz
    x_true = build_model("coupled").simulate([0.3, 0.0, nd.L + 0.003, 0.0], nd, time_s)
    rng = np.random.default_rng(21)
    Y = geo.slider_marker(x_true[:, 0], x_true[:, 2]) + rng.normal(0.0, SIGMA_MM, size=(time_s.size, 3))
    Y[500:520] = np.nan  # a 0.2 s occlusion
    model = rig_model(cal, q=RIG_Q, compile=False)
    x0 = x_true[0] + np.array([0.005, 0.02, 0.0005, 0.0])
    P0 = np.diag([0.01, 0.05, 0.002, 0.02]) ** 2
    return nd, model, time_s, x_true, Y, x0, P0


RIG_Q = (0.02, 0.05)


def test_ekf_and_ukf_track_the_rig_angle(rig_case):
    nd, model, time_s, x_true, Y, x0, P0 = rig_case
    after = time_s >= 1.0
    noise_angle = SIGMA_MM / (1000 * nd.L)  # one marker coordinate's noise, as an angle at r = L
    rmse = {}
    for filt in (ekf, ukf):
        res = filt(model, time_s, Y, x0=x0, P0=P0)
        err = res.x[after, 0] - x_true[after, 0]
        rmse[filt.__name__] = float(np.sqrt(np.mean(err**2)))
        # the filter's own 1-sigma band covers the error most of the time
        z = err / res.std[after, 0]
        assert np.mean(np.abs(z) < 3) > 0.95
    assert rmse["ekf"] < noise_angle and rmse["ukf"] < noise_angle, rmse
    assert abs(rmse["ekf"] - rmse["ukf"]) < 0.25 * max(rmse.values()), rmse
    sm = rts_smoother(model, ekf(model, time_s, Y, x0=x0, P0=P0))
    err_s = sm.x[after, 0] - x_true[after, 0]
    assert np.sqrt(np.mean(err_s**2)) < rmse["ekf"]


def test_a_diverging_filter_raises_an_estimation_error_with_its_status():
    from pendulum_rig import EstimationError, Outcome

    model = linear_model([[1e200]], [[1.0]], [[1.0]], q=[1.0], sigma=[1.0])
    with pytest.raises(EstimationError) as err:
        ekf(model, [0.0, 0.01, 0.02], np.full((3, 1), np.nan), x0=[1e200], P0=[[1.0]])
    assert err.value.status.outcome is Outcome.DIVERGED and err.value.method == "ekf"
    assert str(err.value) == "ekf: the estimate became non-finite at frame 1 (t = 0.01 s)"
