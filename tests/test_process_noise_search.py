"""The process-noise search (:func:`identification.process_noise`) on log-likelihoods of known shape.

The filter runs are replaced by a made-up log-likelihood of ``log q`` whose
maximum is known (inside the search box, or at its lower corner as on clean
synthetic rigs), so the test checks the search itself: that it finds the
maximum to its tolerance, and how many filter runs it spends (each is a whole
EKF pass over the coupled trials: 0.1-0.2 s on the sample rig).
"""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

import identification.noise as noise
from identification.noise_level import Q_BOUNDS


def _search(monkeypatch, loglik):
    """Run process_noise with ``loglik(log_q_theta, log_q_r)`` in place of the EKF runs: (q, runs)."""
    runs = []

    def likelihood(model, logs, q):
        runs.append(tuple(q))
        lq = np.log(np.asarray(q, dtype=float))
        return float(loglik(lq[0], lq[1]))

    monkeypatch.setattr(noise, "_coupled_logs", lambda calibration, rig, max_s: [])
    monkeypatch.setattr(noise, "rig_model", lambda calibration, q: SimpleNamespace(linearization=None))
    monkeypatch.setattr(noise, "likelihood", likelihood)

    @dataclasses.dataclass(frozen=True)
    class Cal:
        process_noise: object = None

    out = noise.process_noise(Cal(), rig=None, progress=False)
    return out.process_noise.q, runs


def test_an_interior_maximum_is_found_to_the_tolerance(monkeypatch):
    target = (math.log(0.02), math.log(3e-4))
    # a smooth valley in log q with a coupling term (the two levels trade off, as the filter's do)
    q, runs = _search(monkeypatch, lambda a, b: -((a - target[0]) ** 2 + 2 * (b - target[1]) ** 2
                                                   + 0.5 * (a - target[0]) * (b - target[1])))
    # xatol = 0.1 in log q (10 % in q); the coupling leaves the coordinate search within 2 xatol of it
    assert abs(math.log(q[0]) - target[0]) < 0.2 and abs(math.log(q[1]) - target[1]) < 0.2
    assert all(Q_BOUNDS[j][0] <= q[j] <= Q_BOUNDS[j][1] for j in range(2))


def test_a_maximum_at_the_lower_corner_costs_eight_filter_runs(monkeypatch):
    # rising towards small q in both (a clean synthetic rig: the data tell nothing below the box)
    q, runs = _search(monkeypatch, lambda a, b: -(a + b))
    assert q == pytest.approx((Q_BOUNDS[0][0], Q_BOUNDS[1][0]), rel=1e-12)
    # first sweep: each level's end, the end plus 3 xatol and the box's middle (3 + 3 runs); second sweep:
    # q_theta again, q_r having moved (2 new runs); q_r's problem is then the one already solved at the
    # box's end (q_theta did not move), so it is not searched again (it was 10 runs before)
    assert len(set(runs)) == len(runs) == 8


def test_a_level_at_the_end_is_searched_again_when_the_other_moved(monkeypatch):
    # q_r's maximum at 3e-4 whatever q_theta is; q_theta's depends on q_r: below the box's floor at the
    # starting q_r = 1e-3 (the first sweep leaves it at the floor), inside the box at q_r = 3e-4
    lo = math.log(Q_BOUNDS[0][0])

    def a_best(b):
        return lo - 0.5 - 1.5 * (b - math.log(1e-3))

    # q_r's term weighs 100x q_theta's, so its maximum stays at 3e-4 to 0.04 in log q whatever q_theta is
    q, runs = _search(monkeypatch, lambda a, b: -100 * (b - math.log(3e-4)) ** 2 - (a - a_best(b)) ** 2)
    a, b = math.log(q[0]), math.log(q[1])
    assert abs(b - math.log(3e-4)) < 0.1                       # xatol
    # off the floor: searched again once q_r had moved (a_best = floor + 1.3 there); within 0.5 of its
    # maximum (q_theta was searched given the first sweep's q_r, 3 xatol = 0.3 off, times the slope 1.5)
    assert a > lo + 0.5 and abs(a - a_best(b)) < 0.5


def test_the_warmed_filter_library_is_the_one_the_search_loads(sample_calibration, tmp_path, monkeypatch):
    """identify() compiles the search's EKF kernels on a thread during the fit (noise.warm_kernels): the
    library it leaves in the cache is the one the search's model then loads, nothing compiled twice."""
    from pendulum_rig.statespace import rig_model

    monkeypatch.setenv("PENDULUM_MHE_CACHE", str(tmp_path))
    thread = noise.warm_kernels(sample_calibration)
    if thread is None:
        pytest.skip("no C compiler here: nothing is compiled, so nothing is warmed")
    thread.join(timeout=300)
    assert not thread.is_alive()
    libs = sorted(tmp_path.glob("*.so"))
    assert [p.name.split("_")[0] for p in libs] == ["linearization"]
    stamp = libs[0].stat().st_mtime_ns
    model = rig_model(sample_calibration, q=[1e-2, 1e-3])
    model.linearization  # noqa: B018
    assert sorted(tmp_path.glob("*.so")) == libs and libs[0].stat().st_mtime_ns == stamp
    assert not list(tmp_path.glob(".*.tmp"))            # no partial library left behind
