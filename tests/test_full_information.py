"""The full-information estimate (:func:`mhe.full_information`) and the MHE against it.

Two implementations that must agree: the MHE keeps the last N frames and
summarises the older ones in its arrival cost (the EKF's linearised update);
the full-information estimate keeps every past frame (the smoother on the log
cut at the frame). On seeded randomised rigs (the non-smooth simulator: stick-
slip friction, dropouts, random geometry and rate) the two agree to a small
fraction of the reported theta std, which is what makes the full-information
estimate the yardstick of the MHE (``scripts/coverage_study.py``).
"""

import numpy as np
import pytest

from conftest import drawn_rig
from mhe import estimate, full_information
from pendulum_rig import DataError


@pytest.fixture(scope="module", params=[3, 4])
def rig(request, tmp_path_factory):
    """A drawn rig's true calibration (with its identified process noise) and held-out log."""
    _, cal, log = drawn_rig(request.param, tmp_path_factory.mktemp(f"fie_{request.param}"))
    return cal, log


def test_the_mhe_is_the_full_information_estimate_on_drawn_rigs(rig):
    cal, log = rig
    mhe = estimate(log, cal, method="mhe", progress=False)
    frames = np.linspace(30, log.n_frames - 1, 8).astype(int)   # after the first window (20 frames) has filled
    fie = full_information(log, cal, frames, progress=False)
    std = mhe.std("theta_rad")[frames]
    z = (mhe["theta_rad"][frames] - fie["theta_rad"]) / std
    # measured within 0.05 std on seeds 3, 4, 5 (the arrival cost's linearisation is all that differs);
    # 0.15 std leaves room for another rig and is 10x below what seeing later frames moves the estimate
    # (the whole-log smoother: 1.6 and 2.0 std off here; the EKF, linearised at every frame: 0.13-0.16)
    assert np.max(np.abs(z)) < 0.15, np.round(z, 3)
    np.testing.assert_array_equal(fie.time_s, log.time_s[frames])
    assert fie.method == "full-information" and fie.info["frames"].tolist() == sorted(set(frames.tolist()))


def test_at_the_last_frame_it_is_the_smoother_on_the_whole_log(rig):
    cal, log = rig
    last = log.n_frames - 1
    fie = full_information(log, cal, [last], progress=False)
    whole = estimate(log, cal, method="smoother", progress=False)
    # the same NLP on the same frames: equal to the solver's tolerance (1e-8 on the scaled problem)
    np.testing.assert_allclose(fie.x[0], whole.x[-1], atol=1e-8)
    np.testing.assert_allclose(fie.x_std[0], whole.x_std[-1], rtol=1e-6)


@pytest.mark.parametrize("frames, found", [([], "shape (0,)"), ([0.5, 2.0], "dtype float64"),
                                           ([[1, 2]], "shape (1, 2)"), ([0, 5], "0..5"), ([5, 10 ** 6], "5..")])
def test_frames_that_are_not_frames_of_the_log_are_refused(rig, frames, found):
    cal, log = rig
    with pytest.raises(DataError, match="frames") as info:
        full_information(log, cal, np.asarray(frames), progress=False)
    assert found in str(info.value)
