"""The scaling sections of scripts/bench_mhe.py: horizon, camera rate, and a 1-hour log.

* :func:`horizon_sweep` - the default MHE (compiled engine) at several horizons ``N`` on one log:
  time per frame and per window node (the structured solve is linear in ``N``: the per-node
  time stays flat while the model's Jacobians dominate).
* :func:`rate_sweep` - the sample rig simulated (non-smooth simulator) at several camera rates,
  the default MHE and the EKF on each, in the same process.
* :func:`hour_log` - a 1-hour 100 Hz log (360,000 frames) from the estimator's own model with
  its process and marker noise and dropouts, estimated in a child process (``--hour-child``)
  that reports its wall time and peak memory; a 6-minute log the same way, so that the
  difference shows how memory grows with the log's length (the output arrays only).

Run through ``python scripts/bench_mhe.py --scaling`` / ``--hour``.
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _timed(make, run, repeat: int) -> dict:
    est = make()
    meds, p95s, res = [], [], None
    for _ in range(repeat):
        res = run(est)
        med, p95 = res.step_ms()
        meds.append(med)
        p95s.append(p95)
    return {"med": statistics.median(meds), "p95": statistics.median(p95s), "res": res}


def horizon_sweep(cal, trial, horizons, repeat: int) -> list[dict]:
    """The default MHE at each horizon on ``trial``; prints a table, returns its rows."""
    import mhe
    from mhe import MHEOptions, MovingHorizonEstimator
    ekf = _timed(lambda: None, lambda _: mhe.estimate(trial, cal, method="ekf"), repeat)
    rows = []
    for N in horizons:
        for engine in ("compiled", "python"):
            r = _timed(lambda N=N, engine=engine: MovingHorizonEstimator(
                mhe.estimator_model(cal), options=MHEOptions(horizon=N, engine=engine)),
                lambda est: mhe.estimate(trial, cal, method=est), repeat)
            r.update(N=N, engine=engine, iters=float(np.mean(r["res"].iterations)))
            rows.append(r)
            print(f"  N={N:>3} {engine:8s}: median {r['med']:.3f} ms, p95 {r['p95']:.3f} ms, "
                  f"{r['iters']:.2f} iterations/frame", flush=True)
    base = next(r for r in rows if r["engine"] == "compiled" and r["N"] == horizons[0])
    print(f"\nhorizon sweep on {trial.n_frames} frames at {trial.rate_hz:g} Hz (median of {repeat} runs; "
          f"EKF median {ekf['med']:.3f} ms/frame in the same run)")
    head = (f"{'N':>4} {'engine':>9} {'med ms':>8} {'p95 ms':>8} {'us/node':>8} {'x EKF':>6} "
            f"{'iters':>6} {'per node vs N=' + str(horizons[0]):>18}")
    print(head)
    print("-" * len(head))
    for r in rows:
        per_node = 1e3 * r["med"] / r["N"]
        rel = per_node / (1e3 * base["med"] / base["N"]) if r["engine"] == "compiled" else float("nan")
        print(f"{r['N']:>4} {r['engine']:>9} {r['med']:>8.3f} {r['p95']:>8.3f} {per_node:>8.2f} "
              f"{r['med'] / ekf['med']:>6.2f} {r['iters']:>6.2f} {rel:>18.2f}")
    return rows


def rate_trials(rates, seconds: float, root: Path) -> dict:
    """The sample rig's held-out trial (the paper preset, default recording) at each camera rate."""
    from pendulum_rig import (
        SynthOptions,
        TrialSpec,
        paper_preset,
        read_trial,
        simulate_rig,
    )
    out = {}
    for rate in rates:
        # listed in the manifest: a rig needs one calibration trial
        spec = TrialSpec("coupled_holdout", "coupled", float(seconds), theta0_rad=-0.4, r0_offset_mm=0.0)
        folder = root / f"rate_{rate:g}"
        tic = time.perf_counter()
        simulate_rig(paper_preset(), folder, options=SynthOptions(rate_hz=float(rate), formats=("csv",),
                                                                  trials=(spec,)))
        out[rate] = read_trial(folder / "coupled_holdout.csv")
        print(f"  simulated {seconds:g} s at {rate:g} Hz ({out[rate].n_frames} frames) in "
              f"{time.perf_counter() - tic:.1f} s", flush=True)
    return out


def rate_sweep(cal, rates, seconds: float, repeat: int, horizon: int = 20) -> list[dict]:
    """The default MHE and the EKF on the sample rig recorded at each rate; prints a table."""
    import mhe
    from mhe import MHEOptions, MovingHorizonEstimator
    with tempfile.TemporaryDirectory() as tmp:
        trials = rate_trials(rates, seconds, Path(tmp))
    rows = []
    for rate, trial in trials.items():
        ekf = _timed(lambda: None, lambda _, trial=trial: mhe.estimate(trial, cal, method="ekf"), repeat)
        r = _timed(lambda: MovingHorizonEstimator(mhe.estimator_model(cal), options=MHEOptions(horizon=horizon)),
                   lambda est, trial=trial: mhe.estimate(trial, cal, method=est), repeat)
        r.update(rate=rate, ekf=ekf["med"], frames=trial.n_frames, iters=float(np.mean(r["res"].iterations)),
                 rtf=1e3 / rate / r["med"])
        rows.append(r)
    print(f"\ncamera rates (the paper preset simulated for {seconds:g} s at each rate, N = {horizon}, "
          f"median of {repeat} runs)")
    head = (f"{'rate Hz':>8} {'frames':>7} {'med ms':>8} {'p95 ms':>8} {'EKF ms':>8} {'x EKF':>6} {'iters':>6} "
            f"{'RTF':>6}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['rate']:>8g} {r['frames']:>7} {r['med']:>8.3f} {r['p95']:>8.3f} {r['ekf']:>8.3f} "
              f"{r['med'] / r['ekf']:>6.2f} {r['iters']:>6.2f} {r['rtf']:>6.2f}")
    return rows


def _hour_child(cal_path: str, seconds: float) -> None:
    """Simulate ``seconds`` of 100 Hz log from the estimator's model and estimate it; print JSON."""
    import mhe
    from identification import read_calibration
    from mhe import MovingHorizonEstimator
    from pendulum_rig.kernels import Kernel
    cal = read_calibration(cal_path)
    m = mhe.estimator_model(cal)
    rng = np.random.default_rng(3)
    dt, T = 0.01, int(round(seconds * 100))
    step, out = Kernel(m.fast_step), Kernel(m.fast_output)
    step.raw_in[2][0] = dt
    step.raw_in[3][:] = m.p
    out.raw_in[1][:] = m.p
    import pandas as pd
    truth = pd.read_csv(ROOT / "data" / "sample" / "truth" / "coupled_holdout_states.csv.gz", nrows=1)
    x = truth[["theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s"]].to_numpy(float)[0]   # the sample's start
    x0 = x.copy()
    Y = np.empty((T, m.ny))
    W = rng.normal(size=(T, m.nw)) * m.q / np.sqrt(dt)
    noise = rng.normal(size=(T, m.ny)) * m.sigma
    for k in range(T):
        out.raw_in[0][:] = x
        out()
        Y[k] = out.raw_out[0] + noise[k]
        step.raw_in[0][:] = x
        step.raw_in[1][:] = W[k]
        step()
        x = step.raw_out[0].copy()
    for g in rng.choice(T - 40, size=max(1, T // 2000), replace=False):   # a dropout every 20 s
        Y[g:g + int(rng.integers(5, 40))] = np.nan
    t = np.arange(T) * dt
    est = MovingHorizonEstimator(m)
    est.stepper(x0, np.eye(4) * 1e-6)                  # build (and load) the compiled kernels first
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tic = time.perf_counter()
    res = est.run(t, Y, x0=x0, P0=np.diag([1e-4, 1e-4, 1e-8, 1e-6]))
    wall = time.perf_counter() - tic
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outputs = sum(a.nbytes for a in (res.time_s, res.x, res.x_std, res.step_s, res.iterations, res.frame_status,
                                     res.outlier, res.nis, res.mismatch) if a is not None)
    print(json.dumps({"frames": T, "wall_s": wall, "rss_before_mb": rss0 / 1024, "rss_peak_mb": rss1 / 1024,
                      "outputs_mb": outputs / 2**20, "input_mb": (Y.nbytes + t.nbytes) / 2**20,
                      "median_ms": float(np.nanmedian(res.step_s) * 1e3), "status": res.status}))


def hour_log(cal_path: Path, seconds=(360.0, 3600.0)) -> list[dict]:
    """Run :func:`_hour_child` for each length in a fresh process; print wall time and peak memory."""
    rows = []
    for s in seconds:
        proc = subprocess.run([sys.executable, __file__, "--hour-child", str(cal_path), str(s)], capture_output=True,
                              text=True, cwd=ROOT, check=False)
        if proc.returncode != 0:
            print(f"  {s:g} s log: FAILED\n{proc.stderr[-2000:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["seconds"] = s
        rows.append(r)
        print(f"  {s:g} s log: {r['frames']} frames in {r['wall_s']:.1f} s, peak RSS {r['rss_peak_mb']:.0f} MB",
              flush=True)
    if rows:
        print("\nlong logs at 100 Hz (default MHE, compiled engine, one process each)")
        head = (f"{'log':>8} {'frames':>8} {'wall s':>8} {'frames/s':>9} {'med ms':>7} {'RSS before MB':>13} "
                f"{'peak MB':>8} {'growth MB':>9} {'outputs MB':>10}")
        print(head)
        print("-" * len(head))
        for r in rows:
            print(f"{r['seconds'] / 60:>6.0f} min {r['frames']:>8} {r['wall_s']:>8.1f} "
                  f"{r['frames'] / r['wall_s']:>9.0f} "
                  f"{r['median_ms']:>7.3f} {r['rss_before_mb']:>13.0f} {r['rss_peak_mb']:>8.0f} "
                  f"{r['rss_peak_mb'] - r['rss_before_mb']:>9.0f} {r['outputs_mb'] + r['input_mb']:>10.1f}")
        print("growth: peak RSS during the run minus before it; outputs: the result's arrays and the input log.")
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--hour-child":
        _hour_child(sys.argv[2], float(sys.argv[3]))
    else:
        print(__doc__)
