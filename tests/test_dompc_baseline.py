"""The do-mpc MHE baseline (scripts/dompc_mhe.py) on a synthetic rig with known truth."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("do_mpc")

import identification  # noqa: E402
import pendulum_rig  # noqa: E402
from pendulum_rig.statespace import rig_model  # noqa: E402

_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "dompc_mhe.py"

NOISE_MM = 0.15
RATE_HZ = 100.0


def _load_script():
    spec = importlib.util.spec_from_file_location("dompc_mhe", _SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def dompc():
    return _load_script()


@pytest.fixture(scope="module")
def truth_case():
    """Paper rig, calibration = truth, 5 s at 100 Hz from theta = 0.3 rad, slider 3 mm out."""
    params = pendulum_rig.paper_nondimensional()
    geometry = pendulum_rig.Geometry(pivot_mm=(100, 200, 1500), yaw_rad=0.3, slider_lateral_mm=8,
                                     slider_out_of_plane_mm=12)
    cal = identification.Calibration(
        rig="synthetic", method="shooting", parameters=params, std={}, derived=params.derived(),
        derived_std={}, geometry=geometry, marker_sigma_mm=NOISE_MM,
        fit=identification.FitInfo(status=pendulum_rig.Status(pendulum_rig.Outcome.SUCCESS, detail="ok"), success=True,
                                   iterations=0, wall_s=0),
        model=pendulum_rig.ModelOptions(normal_force="physical", smoothing="tanh", eps=1e-3))
    model = rig_model(cal, q=(0.05, 0.05), compile=False)
    time_s = np.arange(int(5.0 * RATE_HZ) + 1) / RATE_HZ
    X = pendulum_rig.build_model("coupled").simulate(x0=[0.3, 0.0, params.L + 0.003, 0.0], params=params,
                                                     time_s=time_s)
    rng = np.random.default_rng(20240611)
    Y = geometry.slider_marker(X[:, 0], X[:, 2]) + NOISE_MM * rng.standard_normal((time_s.size, 3))
    return model, time_s, Y, X, params


def _prior(X):
    x0 = X[0] + np.array([0.01, 0.0, 0.0005, 0.0])   # a slightly wrong prior mean
    P0 = np.diag([0.02, 0.2, 2e-3, 0.05]) ** 2
    return x0, P0


def test_dompc_mhe_tracks_theta(dompc, truth_case):
    model, time_s, Y, X, params = truth_case
    x0, P0 = _prior(X)
    calls = []
    res = dompc.run_dompc_mhe(model, time_s, Y, horizon=10, x0=x0, P0=P0, progress=calls.append)

    T = time_s.size
    assert res["x"].shape == (T, 4)
    assert res["step_s"].shape == (T,)
    assert np.all(res["step_s"] > 0)
    assert isinstance(res["setup_s"], float) and res["setup_s"] > 0
    assert isinstance(res["version"], str) and res["version"]
    assert isinstance(res["notes"], str) and "inv(P0)" in res["notes"]
    assert np.all(np.isfinite(res["x"]))
    assert res["success"].all()
    assert calls and "501/501" in calls[-1]

    # The slider marker is about L = 316 mm from the pivot, so one frame's 0.15 mm of tangential
    # noise is an angle of 0.15 / 316 rad: the RMSE of a frame-by-frame geometric angle. An
    # estimator that also uses the dynamics over a 10-frame window must do at least that well;
    # the factor 2 leaves room for do-mpc's fixed arrival weight and start-up padding (the first
    # second is left out). Observed: about 0.6 x the noise-equivalent angle.
    noise_angle = NOISE_MM / (1e3 * params.L)
    after = time_s >= 1.0
    rmse = np.sqrt(np.mean((res["x"][after, 0] - X[after, 0]) ** 2))
    assert rmse < 2 * noise_angle, f"theta RMSE {rmse:.3e} rad, noise-equivalent angle {noise_angle:.3e} rad"


def test_dompc_mhe_fills_missing_frames(dompc, truth_case):
    model, time_s, Y, X, params = truth_case
    n = 151                                   # 1.5 s is enough here
    t, Yg = time_s[:n], Y[:n].copy()
    Yg[[0, 40, 41, 42, 100]] = np.nan         # a gap at the start, a 3-frame gap, a single frame
    Yg[70, 1] = np.nan                        # one coordinate only
    x0, P0 = _prior(X)
    res = dompc.run_dompc_mhe(model, t, Yg, horizon=10, x0=x0, P0=P0)
    assert res["x"].shape == (n, 4) and np.all(np.isfinite(res["x"]))
    assert "16 missing measurement entries linearly interpolated" in res["notes"]
    err = np.abs(res["x"][50:, 0] - X[50:n, 0])
    assert err.max() < 5 * NOISE_MM / (1e3 * params.L)


def test_dompc_mhe_rejects_bad_shapes(dompc, truth_case):
    model, time_s, Y, X, _ = truth_case
    x0, P0 = _prior(X)
    with pytest.raises(ValueError, match="Y must have shape"):
        dompc.run_dompc_mhe(model, time_s, Y[:, :2], horizon=10, x0=x0, P0=P0)
    with pytest.raises(ValueError, match="P0"):
        dompc.run_dompc_mhe(model, time_s, Y, horizon=10, x0=x0, P0=np.eye(3))
