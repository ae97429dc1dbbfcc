"""Randomised rigs end to end: drawn from wide ranges, simulated with true stick-slip, identified
from C3D, estimated from the slider marker alone, scored against the truth (mhe.synthetic).

The ranges (pendulum_rig.random_rig.RigRanges): omega_q/omega_theta 1.8-15, Coulomb 0-0.12,
damping ratios 5e-4-1e-2 (log-uniform), marker offsets +-100 mm either side of the rod and of the
pendulum marker's plane, plane yaw 0-360 deg, 60-250 Hz, 0.05-0.8 mm noise, 0-4 dropouts per
marker per trial, an encoder of either sign with its zero off the vertical. The calibration
trials have the simulate preset's lengths (60 s locked, 5 s slider, 60 s coupled); the held-out
log is 20 s. CI runs two rigs; the full study (20 rigs, the coverage of the reported std) is
marked slow.
"""

import numpy as np
import pytest

from mhe.synthetic import GEOMETRY_TOLERANCE_MM, run_synthetic
from pendulum_rig.random_rig import random_rig

DURATIONS = (60.0, 5.0, 60.0, 20.0)
#: Quantities whose std coverage is counted.
COVERED = ("alpha", "beta", "gamma", "delta1", "delta2", "eta", "mu", "omega_s", "L", "zeta_theta", "zeta_q",
           "omega_q_over_omega_theta")


def _check_rig(run):
    """What every rig must give (the issue's randomised-rig criteria)."""
    assert run.ok, run.error
    table = run.parameters
    # every parameter in the identification's tolerances, or loose by the calibration's own account
    # (its std above the tolerance and the truth within 3 std; or held at its bound of zero with a
    # warning that says so: a slider damping the Coulomb friction hides)
    missed = table[table["within"] == False]  # noqa: E712 (None: no tolerance)
    for row in missed.itertuples():
        at_bound = row.status == "at lower bound" or (row.name == "zeta_q" and "eta ended at lower bound" in
                                                     " ".join(run.warnings))
        assert at_bound and any("lower bound" in w for w in run.warnings), (run.seed, row.name, row.value,
                                                                            row.truth, row.std)
    for name, err in run.geometry_mm.items():
        assert err < GEOMETRY_TOLERANCE_MM, (run.seed, name, err)
    # theta from the slider marker alone, in the encoder's convention, after the start-up second:
    # 0.01 deg, or twice what the true calibration gives where the marker noise alone allows no better
    assert run.theta_tracked_rmse_deg <= max(0.01, 2.0 * run.theta_oracle_rmse_deg), (
        run.seed, run.theta_tracked_rmse_deg, run.theta_oracle_rmse_deg)
    # and the whole log, start-up included, within a factor 2 of that
    assert run.theta_rmse_deg <= 2.0 * max(0.01, 2.0 * run.theta_oracle_rmse_deg), (run.seed, run.theta_rmse_deg)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_random_rig_end_to_end(tmp_path, seed):
    run = run_synthetic(random_rig(seed, durations_s=DURATIONS), tmp_path)
    _check_rig(run)
    # theta_std carries the calibration's uncertainty (measured: 0.999 and 1.000 of the frames)
    assert run.theta_within_2std > 0.9, (run.seed, run.theta_within_2std)


@pytest.mark.slow
def test_randomised_rigs_and_the_coverage_of_the_reported_std(tmp_path):
    # the first 20 seeds (scripts/coverage_study.py runs the same rigs, 2 at a time, with a table)
    runs = [run_synthetic(random_rig(seed, durations_s=DURATIONS), tmp_path / f"rig{seed}") for seed in range(20)]
    for run in runs:
        _check_rig(run)
    rows = [r.parameters[r.parameters["name"].isin(COVERED)] for r in runs]
    z = np.abs(np.concatenate([r["z"].to_numpy(dtype=float) for r in rows]))
    z = z[np.isfinite(z)]
    # about 95 % within 2 std and at least 99 % within 3 std: over ~230 pairs the share within
    # 2 std of a calibrated std is 0.95 +- 0.015, so 0.92-0.98; a std that is far too large fails too
    assert 0.92 <= np.mean(z <= 2) <= 0.98 and np.mean(z <= 3) >= 0.99, (np.mean(z <= 2), np.mean(z <= 3))
    assert np.median([r.theta_within_2std for r in runs]) > 0.9
