"""The MHE's default window: at least one period of the slider's resonance (:func:`mhe.horizon.horizon_for`).

Known answers from the formula (the sample rig keeps its 20 samples; a slow
slider at 60 Hz gets one period), and on a seeded slow-slider rig (frequency
ratio 1.5-2.0 at 60 Hz, the coverage study's family where 20 samples are half
a slider period) the default window is the period's, is what the online
estimator chooses at the same rate, and is closer to the full-information
estimate than 20 samples.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mhe import MHEOptions, MovingHorizonEstimator, OnlineEstimator, estimate, estimator_model, full_information
from mhe.horizon import DEFAULT_HORIZON, MAX_HORIZON, horizon_for, with_rig_horizon
from pendulum_rig import DataError


def _cal(slider_hz):
    return SimpleNamespace(parameters=SimpleNamespace(Omega_r=2 * math.pi * slider_hz))


@pytest.mark.parametrize("slider_hz, rate_hz, expected", [
    (9.8, 100.0, DEFAULT_HORIZON),     # the sample: 10.2 samples a period, the floor of 20 holds
    (1.4623, 60.0, 42),                # slow-slider seed 35: 41.03 samples a period
    (2.0, 60.0, 30),                   # exactly 30 samples a period: 30, not 31
    (0.5, 500.0, MAX_HORIZON),         # 1,000 samples a period: the cap
])
def test_one_slider_period_floored_and_capped(slider_hz, rate_hz, expected):
    assert horizon_for(_cal(slider_hz), rate_hz) == expected


def test_a_given_horizon_is_kept_and_a_bad_rate_refused():
    assert with_rig_horizon(MHEOptions(horizon=12), _cal(1.0), 60.0).horizon == 12
    assert with_rig_horizon(MHEOptions(), _cal(1.0), 60.0).horizon == 60
    for bad in (0.0, -5.0, math.nan, "60"):
        with pytest.raises(DataError, match="rate_hz"):
            horizon_for(_cal(1.0), bad)


@pytest.fixture(scope="module")
def slow_rig(tmp_path_factory):
    """A seeded slow-slider rig at 60 Hz (true calibration, process noise from its trials) and its log."""
    from identification import process_noise
    from mhe.synthetic import truth_calibration
    from pendulum_rig import read_rig, read_trial, simulate_rig
    from pendulum_rig.random_rig import RigRanges, random_rig

    folder = tmp_path_factory.mktemp("slow_rig")
    rr = random_rig(35, ranges=RigRanges(frequency_ratio=(1.5, 2.0), mu=(0.0, 0.15)), durations_s=(2.0, 1.0, 6.0, 12.0),
                    rate_hz=60.0)
    simulate_rig(rr.params, folder, options=rr.options)
    cal = process_noise(truth_calibration(rr), read_rig(folder / "rig.toml"))
    return cal, read_trial(folder / "coupled_holdout.c3d")


def test_on_a_slow_slider_the_window_is_a_period_and_nearer_the_full_information_estimate(slow_rig):
    cal, log = slow_rig
    n = horizon_for(cal, 60.0)
    assert n > DEFAULT_HORIZON                     # the draw is a slow slider: more than 20 samples a period
    auto = estimate(log, cal, progress=False)
    assert auto.info["horizon"] == n
    # the online estimator at the camera's rate chooses the same window, so offline = online still holds
    assert OnlineEstimator(cal, rate_hz=60.0).estimator.problem.N == n
    # a MovingHorizonEstimator built on its own has no rate to choose by: the default window
    alone = MovingHorizonEstimator(estimator_model(cal), options=MHEOptions())
    assert alone.options.horizon == DEFAULT_HORIZON and alone.problem.N == DEFAULT_HORIZON
    short = estimate(log, cal, options=MHEOptions(horizon=DEFAULT_HORIZON), progress=False)
    frames = np.linspace(2 * n, log.n_frames - 1, 12).astype(int)
    fie = full_information(log, cal, frames, progress=False)["theta_rad"]
    gap = {k: float(np.sqrt(np.mean((r["theta_rad"][frames] - fie) ** 2)))
           for k, r in (("auto", auto), ("short", short))}
    # measured on this draw (42 samples a period): the MHE 9.7e-6 rad RMS from the full-information estimate
    # with one period against 1.8e-5 with 20 samples (0.53x); 0.75x leaves room for the solver's rounding and
    # still fails a window that gains nothing (on the coverage study's 20 s log: 1.29x the full-information
    # error with 20 samples)
    assert gap["auto"] < 0.75 * gap["short"], gap
