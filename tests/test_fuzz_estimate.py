"""Fuzzing through to the estimate: every damaged trial the readers accept is estimated as well as
the undamaged one, or flagged by the pre-flight check or the innovation monitor.

The mutants are those of tests/test_fuzz_readers.py (seeded byte flips, cuts, deleted and repeated
chunks, swapped columns, huge / NaN / text numbers, deleted rows) of 3 s of the sample's held-out
trial. Each one the reader accepts is estimated (the EKF for every mutant, the MHE for the first
few: the same model, monitor and pre-flight check) with the sample's calibration, and scored
against the undamaged trial's encoder at the mutant's own frame times. Flagged means: refused
with a DataError (the pre-flight check, a sustained mismatch), or frames marked as outliers, or
the summary's warning that the innovations are larger than calibrated.
"""

from __future__ import annotations

import numpy as np
import pytest

from mhe import estimate, reference_angle
from pendulum_rig import DataError

from test_fuzz_readers import KINDS, base_trial, mutants, read_mutant

#: A mutant that is not flagged must be this close to the undamaged trial's accuracy: twice its
#: RMSE plus 0.003 deg (a deleted row or a repeated one is a frame less or a frame more of
#: information; measured undamaged RMSE after the start-up: 0.004 deg).
RMSE_FACTOR, RMSE_SLACK_DEG = 2.0, 0.003


#: Scored after this start-up from the first tracked frame (for the undamaged trial too): a mutant
#: whose first 2 s lost the marker starts its estimator 2 s late, mid-swing, and a start-up
#: transient is not a loss of accuracy (measured: 0.02-0.04 deg in the first 0.2 s, up to 0.013
#: deg until 1 s for the EKF); the randomised-rig criterion leaves out the same first second.
STARTUP_S = 1.0


def _score(trial, res, ref_t, ref):
    theta_ref = np.interp(trial.time_s, ref_t, ref)
    err = res["theta_rad"] - theta_ref
    tracked = np.flatnonzero(np.isfinite(trial.marker("SLIDER")).all(axis=1))
    start = trial.time_s[tracked[0]] + STARTUP_S if tracked.size else np.inf
    # on the tracked frames: a mutant's lost frames are gaps, bridged by prediction, whose accuracy
    # the report scores apart (a 1.7 s gap costs 0.026 deg at its middle, as it would on any log)
    seen = np.zeros(trial.n_frames, dtype=bool)
    seen[tracked] = True
    ok = seen & np.isfinite(err) & (trial.time_s >= max(ref_t[0], start)) & (trial.time_s <= ref_t[-1])
    return float(np.degrees(np.sqrt(np.mean(err[ok] ** 2)))) if ok.any() else float("nan")


def _flagged(res) -> bool:
    ratio = res.info.get("innovation_ratio")
    return bool(res.outlier.any() or res.mismatch.any() or (ratio is not None and ratio > 2.0))


def _fuzz_estimate(kind, seed, n, n_mhe, cal, tmp_path):
    base = base_trial()
    ref = reference_angle(base, cal)
    ref_t = base.time_s
    base_rmse = {m: _score(base, estimate(base, cal, method=m), ref_t, ref[0]) for m in ("ekf", "mhe")}
    late: dict = {}

    def base_from(t0, method):
        # a mutant whose marker appears late is compared with the undamaged trial from that moment
        # (the same data to start from: a start mid-swing converges more slowly than at rest)
        key = (round(t0, 3), method)
        if key not in late:
            cut = base.select(start_s=t0)
            late[key] = _score(cut, estimate(cut, cal, method=method), ref_t, ref[0])
        return late[key]

    counts = {"read refused": 0, "estimate refused": 0, "flagged": 0, "accurate": 0, "too short to score": 0}
    failures, mhe_runs = [], 0
    for i, (desc, data) in enumerate(mutants(kind, seed, n)):
        path = tmp_path / f"e{seed}_{i}{KINDS[kind]}"
        path.write_bytes(data)
        got = read_mutant(path)
        if got is None:
            counts["read refused"] += 1
            continue
        trial = got["trial"]
        methods = ["ekf"] + (["mhe"] if mhe_runs < n_mhe else [])
        mhe_runs += "mhe" in methods
        for method in methods:
            try:
                res = estimate(trial, cal, method=method)
            except DataError as exc:
                # the pre-flight check or the monitor: one line naming the file
                if not str(exc).startswith(str(path)):
                    failures.append(f"{desc}: {method}: DataError not naming the file: {exc}")
                counts["estimate refused"] += 1
                continue
            except Exception as exc:                       # anything else is a failure of the property
                failures.append(f"{desc}: {method}: {type(exc).__name__}: {exc}")
                continue
            if _flagged(res):
                counts["flagged"] += 1
                continue
            rmse = _score(trial, res, ref_t, ref[0])
            if not np.isfinite(rmse):                      # nothing tracked after the start-up
                counts["too short to score"] += 1
                continue
            tracked = np.flatnonzero(np.isfinite(trial.marker("SLIDER")).all(axis=1))
            t0 = trial.time_s[tracked[0]]
            undamaged = base_rmse[method] if t0 <= base.time_s[0] + 0.05 else base_from(t0, method)
            limit = RMSE_FACTOR * undamaged + RMSE_SLACK_DEG
            if not rmse <= limit:
                failures.append(f"{desc}: {method}: theta RMSE {rmse:.4g} deg, not flagged (limit {limit:.4g}, "
                                f"undamaged {undamaged:.4g})")
            else:
                counts["accurate"] += 1
        path.unlink()
    assert not failures, f"{len(failures)} mutants break the property:\n" + "\n".join(failures[:15])
    return counts


@pytest.mark.parametrize("kind, n, n_mhe", [("c3d", 80, 8), ("csv", 80, 8)])
def test_accepted_mutants_estimate_well_or_are_flagged(kind, n, n_mhe, sample_calibration, tmp_path):
    counts = _fuzz_estimate(kind, seed=7, n=n, n_mhe=n_mhe, cal=sample_calibration, tmp_path=tmp_path)
    print(kind, counts)
    # the mutations do reach the estimators: some are read and estimated
    assert counts["accurate"] + counts["flagged"] + counts["estimate refused"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["c3d", "csv", "nexus"])
def test_accepted_mutants_estimate_well_or_are_flagged_long(kind, sample_calibration, tmp_path):
    counts = _fuzz_estimate(kind, seed=11, n=1000, n_mhe=60, cal=sample_calibration, tmp_path=tmp_path)
    print(kind, counts)
