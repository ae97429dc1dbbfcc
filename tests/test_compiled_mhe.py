"""The compiled frame (mhe._frame, mhe._riccati) against the Python MHE, on rigs unlike the sample.

Two implementations that must agree: the structured (Kalman / RTS) Gauss-Newton step against the
sparse QR of the window's KKT system; the whole frame in one compiled function against the
numpy/CasADi stepper; the whole-log kernel against frame-by-frame calls. The MHE = Kalman filter
identity for the compiled engine is in tests/test_mhe.py.
"""

import dataclasses

import numpy as np
import pytest

from mhe import (
    MHEOptions,
    MovingHorizonEstimator,
    WindowOptions,
    estimate,
    estimator_model,
    linear_model,
)
from mhe._riccati import gauss_newton_step
from pendulum_rig import DataError
from pendulum_rig.marker_states import initial_prior

from conftest import drawn_rig


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """Two drawn rigs (geometry, yaw, friction, rate, noise from wide ranges; the non-smooth
    simulator), their true calibration with its process noise, and a 4 s held-out log with dropouts."""
    out = []
    for seed in (51, 52):
        rr, cal, trial = drawn_rig(seed, tmp_path_factory.mktemp(f"compiled{seed}"), (2.0, 1.0, 4.0, 4.0))
        rng = np.random.default_rng(seed)
        Y = trial.marker("SLIDER").copy()
        g = int(rng.integers(60, trial.n_frames - 60))
        Y[g:g + 30] = np.nan                              # a gap longer than the window
        Y[rng.choice(trial.n_frames, 15, replace=False)] = np.nan
        Y[rng.choice(trial.n_frames, 3, replace=False), 1] = np.nan   # one coordinate missing
        ghost = int(np.flatnonzero(np.isfinite(Y[10:g]).all(axis=1))[0]) + 10
        Y[ghost] += 40.0                                  # a ghost marker 40 mm off: an outlier
        trial = dataclasses.replace(trial, markers={**trial.markers, "SLIDER": Y})
        out.append((rr, cal, trial, ghost))
    return out


def _estimator(cal, **kw):
    window = kw.pop("window", WindowOptions())
    return MovingHorizonEstimator(estimator_model(cal), options=MHEOptions(window=window, **kw))


@pytest.mark.parametrize("window", [WindowOptions(), WindowOptions(loss="quadratic"), WindowOptions(solver="rti")],
                         ids=["huber", "quadratic", "rti"])
def test_compiled_engine_equals_the_python_engine_on_random_rigs(rigs, window):
    for rr, cal, trial, ghost in rigs:
        py = estimate(trial, cal, method=_estimator(cal, window=window, engine="python"))
        co = estimate(trial, cal, method=_estimator(cal, window=window, engine="compiled"))
        # the same QP solved two ways (QR of the KKT system, Kalman/RTS recursion), the same
        # arrival cost and covariance formulas in C: measured <= 1e-13 rad on the sample rig;
        # 1e-9 leaves room for a Gauss-Newton iteration count that differs at the tolerance
        # (a step of 1e-6 of the arrival std), while a wrong term moves theta by > 1e-6
        np.testing.assert_allclose(co.x, py.x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(co.x_std, py.x_std, rtol=1e-7, atol=1e-15)
        np.testing.assert_allclose(co.nis, py.nis, rtol=1e-7, atol=1e-9)
        assert (co.outlier == py.outlier).all() and co.outlier[ghost]
        assert co.status == py.status, (rr.seed, co.status, py.status)


@pytest.mark.parametrize("loss", ["huber", "quadratic"])
def test_structured_step_equals_the_kkt_solve(rigs, loss):
    """One Gauss-Newton step from a perturbed window, start-up padding included: Kalman/RTS = sparse QR."""
    _, cal, trial, _ = rigs[0]
    est = _estimator(cal, window=WindowOptions(loss=loss), engine="python")
    m, prob = est.model, est.problem
    N, nx, nw, ny = prob.N, m.nx, m.nw, m.ny
    gn = gauss_newton_step(m, N, huber_delta=3.0 if loss == "huber" else None)
    t, Y = trial.time_s, trial.marker("SLIDER")
    x0, P0 = initial_prior(t[:5], Y[:5], cal.geometry)
    rng = np.random.default_rng(7)
    for n_frames in (4, 3 * N):                           # a padded start-up window, a full one
        st = est.stepper(x0, P0)
        for k in range(n_frames):
            st.step(t[k] - t[k - 1] if k else 0.0, Y[k])
        w, P = prob.buffers()
        sl = prob.parameter_slices()
        w0 = w.copy() + rng.normal(0.0, 0.3, w.size)     # far from the solution: a real step
        w[:] = w0
        prob._kernel()
        ref = prob._kernel.raw_out[0].copy()
        g = {k: P[v] for k, v in sl.items()}
        out = gn(w0[:nx * N].reshape(N, nx).T, w0[nx * N:].reshape(N - 1, nw).T, g["Y"].reshape(N, ny).T,
                 g["M"].reshape(N, ny).T, g["DT"].reshape(1, N - 1), g["xnom"].reshape(N, nx).T, g["xsc"],
                 g["xbar"], st.arrival.P, g["p"], g["wsd"].reshape(N - 1, nw).T, m.sigma)
        mine = np.concatenate([np.asarray(out[0]).T.ravel(), np.asarray(out[1]).T.ravel()])
        # the exact solution of the same linear system (no approximation in the recursion):
        # measured <= 3e-13 on O(1) steps; a wrong stage term is O(1e-2) or more
        np.testing.assert_allclose(mine, ref, atol=1e-10, rtol=0)
        assert abs(float(out[2]) - np.max(np.abs(ref - w0))) < 1e-10


def test_whole_log_kernel_equals_frame_by_frame_with_ipopt_fallbacks(rigs):
    """The log in calls of the whole-log kernel = one call per frame, including windows handed to
    IPOPT (one Gauss-Newton step allowed: many frames fall back) and the chunks restarted after them."""
    _, cal, trial, _ = rigs[1]
    est = _estimator(cal, window=WindowOptions(gn_max_iter=1))
    t, Y = trial.time_s, trial.marker("SLIDER")
    x0, P0 = initial_prior(t[:5], Y[:5], cal.geometry)
    dts = np.concatenate([[0.0], np.diff(t)])
    one = est.stepper(x0, P0)
    a = [one.step(dts[k], Y[k]) for k in range(t.size)]
    many = est.stepper(x0, P0)
    b = many.steps(dts, Y, ["converged"] * t.size)
    assert len(a) == len(b) == t.size
    fell_back = sum(r.status.fallback for r in a)
    assert fell_back >= 5                              # the path under test was taken
    for r, q in zip(a, b, strict=True):
        # the same compiled frame function, called alone or inside the mapaccum: bit for bit but
        # for IPOPT's own rounding on the fallback windows
        np.testing.assert_allclose(q.x, r.x, atol=1e-12, rtol=0)
        np.testing.assert_allclose(q.std, r.std, rtol=1e-12)
        assert q.status == r.status and q.iterations == r.iterations and q.index == r.index
        assert (q.left is None) == (r.left is None)


def test_late_modes_are_the_same_in_both_engines(rigs):
    _, cal, trial, _ = rigs[0]
    t, Y = trial.time_s, trial.marker("SLIDER")
    x0, P0 = initial_prior(t[:5], Y[:5], cal.geometry)
    modes = ["converged"] * 40 + ["rti", "rti", "predict", "predict", "predict"] + ["converged"] * 40
    runs = []
    for engine in ("python", "compiled"):
        st = _estimator(cal, engine=engine).stepper(x0, P0)
        runs.append([st.step(t[k] - t[k - 1] if k else 0.0, Y[k], mode=md) for k, md in enumerate(modes)])
    for r, q in zip(*runs, strict=True):
        # tolerance as for the whole-log comparison above (the same arithmetic, rounding only)
        np.testing.assert_allclose(q.x, r.x, atol=1e-9, rtol=0)
        assert q.status == r.status and q.iterations == r.iterations


def test_engine_option_is_checked():
    with pytest.raises(DataError, match="engine"):
        MHEOptions(engine="fortran")
    with pytest.raises(DataError, match="engine"):
        MHEOptions(engine="compiled", window=WindowOptions(solver="ipopt"))
    with pytest.raises(DataError, match="engine"):
        MHEOptions(engine="compiled", window=WindowOptions(estimate=("delta1",), prior_std=(0.1,)))
    with pytest.raises(TypeError):
        MHEOptions(engin="compiled")                   # a misspelt keyword is not ignored
    assert MHEOptions().uses_compiled and not MHEOptions(window=WindowOptions(solver="ipopt")).uses_compiled


def test_no_gauss_newton_step_is_a_data_error_for_the_compiled_engine():
    # found by typing (issue 20): gn_max_iter=0 built no iteration, and the frame function failed
    # inside CasADi (the Python engine runs IPOPT alone then)
    model = linear_model([[1.0, 0.01], [0.0, 1.0]], [[0.0], [0.01]], [[1.0, 0.0]], q=[0.1], sigma=[0.01])
    options = MHEOptions(horizon=5, engine="compiled", window=WindowOptions(gn_max_iter=0))
    t = np.arange(20) * 0.01
    with pytest.raises(DataError, match="gn_max_iter"):
        MovingHorizonEstimator(model, options=options).run(t, np.sin(t)[:, None], x0=[0.0, 1.0], P0=np.eye(2))


def test_without_a_c_compiler_the_compiled_engine_still_runs(rigs, monkeypatch):
    """No C compiler: a warning, the frame function in CasADi's virtual machine, the same numbers."""
    import pendulum_rig.compiled as comp
    _, cal, trial, _ = rigs[0]
    short = dataclasses.replace(trial, time_s=trial.time_s[:150],
                                markers={k: v[:150] for k, v in trial.markers.items()}, analogs={},
                                analog_time_s=np.empty(0), analog_rate_hz=None, analog_units={})
    ref = estimate(short, cal, method=_estimator(cal))
    monkeypatch.setattr(comp, "_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):      # model kernels and frame functions
        res = estimate(short, cal, method=_estimator(cal))
    # the same expression graph evaluated by the VM instead of the C code: rounding only
    np.testing.assert_allclose(res.x, ref.x, atol=1e-9, rtol=0)
