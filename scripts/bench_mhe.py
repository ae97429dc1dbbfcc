"""Benchmark the moving-horizon estimator against the baselines and do-mpc's MHE, on one log.

What it measures. One held-out trial (default: the sample rig's
``data/sample/coupled_holdout.c3d``, 60 s at 100 Hz, slider marker ``SLIDER``
with a few dropout gaps) is estimated from its slider marker alone by

* our MHE (:class:`mhe.MovingHorizonEstimator`) at ``N = 20`` with each window
  solver: ``gauss-newton`` (the default), ``rti``, ``ipopt``, ``sqpmethod``
  (a solver that fails is reported with its status, not raised); ``mhe`` is the
  default compiled engine (the whole frame in one generated C function,
  :mod:`mhe._frame`; ``gauss-newton`` and ``rti``), ``mhe-py`` the Python engine
  (numpy and CasADi calls per frame around the window's sparse-QR kernel: the
  default before it, and the only one for ``ipopt``/``sqpmethod``, listed as ``mhe``);
  offline, the compiled engine runs the log in calls of its whole-log kernel (a
  frame's time is its call's time per frame: no per-frame spread), so
  ``mhe-frame`` is the same engine called once per frame through
  :class:`mhe.OnlineEstimator` (its p95 is the per-frame one);
* the Kalman filters on the same model and noise levels (``ekf``, ``ukf``);
* the frame-by-frame geometric baselines (``geometric``, ``naive``,
  ``lowpass``) and the full-log ``smoother`` (batch, non-causal);
* do-mpc's :class:`do_mpc.estimator.MHE` on the same discrete model, horizon,
  noise weights, prior and data, in the same process
  (``scripts/dompc_mhe.py``, noise mapping ``"input"``, the exact one);

and scored against the true states of the simulation
(``data/sample/truth/coupled_holdout_states.csv.gz``) and against the encoder
(what a user has: :func:`mhe.reference_angle`).

Timing. The MHE's NLP is built once per solver (:class:`MovingHorizonEstimator`,
build time reported separately) and the built estimator is run ``--repeat``
times over the whole log; every run gives the median and 95th percentile of the
wall time per frame (``EstimateResult.step_s``: window data, solve, arrival
cost update, covariance), and the table shows the median over runs of each.
The filters are timed the same way. The batch methods (geometric baselines,
smoother) have no per-frame time: their total wall time is shown, and their
real-time factor and speed ratio use total / frames. do-mpc is timed by its
``make_step`` per frame (one run; its set-up is reported separately).

Columns: per-step median and p95 (ms); real-time factor = frame interval /
median step (batch: log duration / total wall time); theta RMSE and max |error|
(deg) against the truth over the whole log; RMSE inside the slider marker's
gaps (deg; "—" where a method gives no estimate there); "tracked" RMSE (deg:
after the first second and outside the gaps, i.e. without the start-up and the
gaps, where do-mpc differs most: it pads its first windows with the oldest
measurement and cannot mask missing data); theta_dot RMSE (deg/s);
median solver iterations per frame; "x do-mpc" = do-mpc's median step / this
method's (do-mpc = 1, larger is faster); RMSE against the encoder (deg). A
method with no estimate on some frames (the geometric ones, in the gaps) is
scored on the frames it has ("cover" column).

Targets (default MHE, gauss-newton at N = 20), each PASS/FAIL from the numbers
measured here: median < 1 ms per frame; real-time factor > 10; at least 8 x
faster than do-mpc per frame, with a theta RMSE against the truth equal (within
1 %) or better than do-mpc's on the same frames.

Targets of the compiled frame, against the EKF in the same run (MET / NOT MET):
the default MHE's median per frame <= 4x the EKF's median, its p95 <= 6x the
EKF's median, the rti's median <= 2x; the theta RMSE equal to the Python
engine's (today's default) within 1e-6 deg.

Horizon sweep (``--sweep``, on by default): the default MHE at N = 10, 20, 40,
median and p95 ms per frame and the RMSE.

Scaling (``--scaling``, scripts/_bench_scale.py): the compiled and the Python
engine at N = 10, 20, 40, 80 on this log (time per frame and per window node),
and the sample rig simulated at 100, 250 and 1,000 Hz (``--rates``,
``--rate-seconds``) with the EKF on each. Long logs (``--hour``): a 6-minute
and a 1-hour 100 Hz log from the estimator's own model, each estimated in a
child process that reports its wall time and peak memory.

The calibration is identified in-process from the rig's calibration trials
(``identification.identify``, which includes the process-noise level; wall time printed), or
read with ``--calibration calibration.json``; ``--save-calibration PATH``
writes the one used. The machine is shared: read the medians.

Run from the repository root, in the dev environment::

    python scripts/bench_mhe.py                               # everything; do-mpc on the whole log (~90 s)
    python scripts/bench_mhe.py --dompc-seconds 20            # do-mpc on the first 20 s only
    python scripts/bench_mhe.py --skip-dompc --no-sweep --repeat 5
    python scripts/bench_mhe.py --solvers gauss-newton --skip-dompc --skip-smoother --no-sweep \
        --repeat 5 --calibration /tmp/cal.json                # the default MHE only (and the filters)
    python scripts/bench_mhe.py --loss quadratic ...          # the MHE with the quadratic loss
    python scripts/bench_mhe.py --save-calibration /tmp/cal.json
    python scripts/bench_mhe.py --calibration /tmp/cal.json   # skip the identification
    python scripts/bench_mhe.py --solvers gauss-newton rti --skip-dompc --skip-smoother --no-sweep \
        --scaling --hour --calibration /tmp/cal.json          # the compiled frame's tables (issue 12)

Output is plain text on stdout; nothing is plotted or written (except
``--save-calibration``).
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = Path(__file__).resolve().parent

import mhe  # noqa: E402
from mhe import MHEOptions, MovingHorizonEstimator  # noqa: E402
from mhe.window import WindowOptions  # noqa: E402
from mhe.estimate import slider_marker_name  # noqa: E402
from pendulum_rig.marker_states import initial_prior  # noqa: E402
from pendulum_rig import read_rig, read_trial  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import machine_info  # noqa: E402

DASH = "—"
MHE_SOLVERS = ("gauss-newton", "rti", "ipopt", "sqpmethod")
SLOW_SOLVERS = ("ipopt", "sqpmethod")
BATCH = ("geometric", "naive", "lowpass", "smoother")
TARGET_MS = 1.0
TARGET_RTF = 10.0
TARGET_SPEEDUP = 8.0
TARGET_EKF_MEDIAN = 4.0   # the compiled default MHE: median per frame <= 4x the EKF's (same run)
TARGET_EKF_P95 = 6.0      # ... and its p95 <= 6x the EKF's median
TARGET_RTI = 2.0          # the compiled rti: median <= 2x the EKF's
RMSE_TOL = 1.01   # "equal or better": within 1 % of do-mpc's RMSE, or below
STEADY_S = 1.0    # the "tracked" RMSE leaves out the first second (start-up) and the gaps


# --- helpers ----------------------------------------------------------------------------
def _machine_info() -> list[str]:
    try:
        sys.path.insert(0, str(SCRIPTS))
        from dompc_mhe import import_do_mpc
        dompc_version = import_do_mpc().__version__
    except Exception as exc:  # noqa: BLE001
        dompc_version = f"not importable ({type(exc).__name__}: {exc})"
    return machine_info(f"do-mpc {dompc_version}")


def _git_state() -> str:
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "n/a"
    if not head:
        return "n/a"
    return f"{ROOT} at {head}" + (" (tracked files modified)" if dirty else "")


def _median(values) -> float:
    values = [float(v) for v in values if v is not None and np.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def _rmse(err: np.ndarray) -> float:
    e = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _fmt(v, spec: str, missing: str = DASH) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return missing
    return format(v, spec)


def _fmt_big(v) -> str:
    """Ratios and real-time factors: 3 significant digits, no exponent."""
    if v is None or not np.isfinite(v):
        return DASH
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _status_text(status: dict) -> str:
    total = sum(status.values())
    failed = sum(n for k, n in status.items() if k.startswith("failed"))
    if not status:
        return "?"
    if failed == 0:
        return "ok"
    return f"{failed}/{total} failed"


def _frame_by_frame(trial, cal, est, Y):
    """The log pushed into an :class:`mhe.OnlineEstimator` one frame at a time (one compiled call per frame)."""
    online = mhe.OnlineEstimator(cal, rate_hz=trial.rate_hz, estimator=est)
    for k in range(trial.n_frames):
        online.push(trial.time_s[k], Y[k])
    online.flush()
    return online.finish()


class Scorer:
    """Errors of one estimate against the truth and the encoder."""

    def __init__(self, time_s, truth: np.ndarray, gaps: np.ndarray, theta_ref: np.ndarray | None):
        self.t = time_s
        self.truth = truth
        self.gaps = gaps
        self.theta_ref = theta_ref

    def score(self, x: np.ndarray, n: int | None = None) -> dict:
        """Scores of ``x`` (n, 4) on the first ``n`` frames (default all)."""
        n = x.shape[0] if n is None else n
        x = x[:n]
        tr = self.truth[:n]
        gaps = self.gaps[:n]
        e_th = np.degrees(x[:, 0] - tr[:, 0])
        e_thd = np.degrees(x[:, 1] - tr[:, 1])
        fin = np.isfinite(e_th)
        gap_fin = fin & gaps
        steady = ~gaps & (self.t[:n] >= self.t[0] + STEADY_S)
        out = {
            "rmse": _rmse(e_th),
            "steady": _rmse(e_th[steady]),
            "max": float(np.nanmax(np.abs(e_th))) if fin.any() else float("nan"),
            # no estimate in (part of) the gaps: no gap RMSE
            "gap": _rmse(e_th[gaps]) if gaps.any() and gap_fin.sum() == gaps.sum() else float("nan"),
            "thd": _rmse(e_thd),
            "cover": 100.0 * fin.mean(),
            "enc": float("nan"),
        }
        if self.theta_ref is not None:
            out["enc"] = _rmse(np.degrees(x[:, 0] - self.theta_ref[:n]))
        return out


def _row(method, solver="", horizon=None, **kw) -> dict:
    r = {"method": method, "solver": solver, "horizon": horizon, "med_ms": float("nan"), "p95_ms": float("nan"),
         "total_s": float("nan"), "iters": float("nan"), "build_s": float("nan"), "status": "", "runs": 0,
         "batch": method in BATCH, "error": None, "score": None, "frames": None, "note": ""}
    r.update(kw)
    return r


# --- runs -------------------------------------------------------------------------------
def run_online(label, solver, horizon, make, run, repeat, scorer, T) -> dict:
    """Build once with ``make()`` (timed), then ``run(obj)`` ``repeat`` times; never raises."""
    row = _row(label, solver, horizon)
    try:
        tic = time.perf_counter()
        obj = make()
        row["build_s"] = time.perf_counter() - tic
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not crash
        row["error"] = f"build: {type(exc).__name__}: {exc}"
        row["status"] = "build failed"
        print(f"  {label} [{solver}] build FAILED:")
        traceback.print_exc(file=sys.stdout)
        return row
    meds, p95s, totals, iters = [], [], [], []
    res = None
    for k in range(repeat):
        try:
            res = run(obj)
        except Exception as exc:  # noqa: BLE001
            row["error"] = f"run {k + 1}: {type(exc).__name__}: {exc}"
            row["status"] = "run failed"
            print(f"  {label} [{solver}] run {k + 1} FAILED:")
            traceback.print_exc(file=sys.stdout)
            break
        med, p95 = res.step_ms()
        meds.append(med)
        p95s.append(p95)
        totals.append(float(np.nansum(res.step_s)))
        iters.append(float(np.median(res.iterations)))
        n_text = f"N={horizon:>3}" if horizon is not None else " " * 5
        print(f"  {label:10s} {solver:13s} {n_text} run {k + 1}/{repeat}: median {med:.3f} ms, "
              f"p95 {p95:.3f} ms, total {totals[-1]:.2f} s, status {res.status}")
        sys.stdout.flush()
    if res is None:
        return row
    row.update(med_ms=_median(meds), p95_ms=_median(p95s), total_s=_median(totals), iters=_median(iters),
               runs=len(meds), score=scorer.score(res.x), frames=T, result=res)
    if not row["status"]:
        row["status"] = _status_text(res.status)
    row["status_detail"] = res.status
    return row


def run_batch(method, run, repeat, scorer, T) -> dict:
    row = _row(method, "ipopt" if method == "smoother" else "")
    totals = []
    res = None
    for k in range(repeat):
        try:
            tic = time.perf_counter()
            res = run()
            totals.append(time.perf_counter() - tic)
        except Exception as exc:  # noqa: BLE001
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["status"] = "failed"
            print(f"  {method} run {k + 1} FAILED:")
            traceback.print_exc(file=sys.stdout)
            break
        print(f"  {method:10s} run {k + 1}/{repeat}: total {totals[-1]:.3f} s, status {res.status}")
        sys.stdout.flush()
    if res is None:
        return row
    row.update(total_s=_median(totals), runs=len(totals), score=scorer.score(res.x), frames=T, result=res,
               status=_status_text(res.status), status_detail=res.status)
    if method == "smoother":
        row["iters"] = float(res.info.get("iterations", np.nan))
        row["build_s"] = float(res.info.get("build_s", np.nan))
        row["note"] = f"IPOPT iterations over the whole log; build {row['build_s']:.2f} s inside the total"
    return row


def run_dompc(cal, trial, Y, horizon, seconds, scorer) -> dict:
    row = _row("do-mpc", "ipopt", horizon)
    try:
        sys.path.insert(0, str(SCRIPTS))
        from dompc_mhe import run_dompc_mhe
        from dompc_mhe import import_do_mpc
        import_do_mpc()
    except Exception as exc:  # noqa: BLE001
        print(f"  do-mpc not importable ({type(exc).__name__}: {exc}): skipped")
        row["status"] = "not importable"
        row["error"] = str(exc)
        return row
    t = trial.time_s
    n = t.size if seconds is None else int(min(t.size, np.searchsorted(t, t[0] + seconds, side="right")))
    x0, P0 = initial_prior(t, Y, cal.geometry)   # the prior from the whole log's first frames, as ours
    try:
        model = mhe.rig_model(cal, q=cal.process_noise.q, compile=False)
        print(f"  do-mpc: {n} frames ({t[n - 1] - t[0]:.2f} s of {t[-1] - t[0]:.2f} s), horizon {horizon}")
        sys.stdout.flush()
        res = run_dompc_mhe(model, t[:n], Y[:n], horizon=horizon, x0=x0, P0=P0,
                            progress=lambda s: print("    " + s, flush=True))
    except Exception as exc:  # noqa: BLE001
        row["status"] = "failed"
        row["error"] = f"{type(exc).__name__}: {exc}"
        print("  do-mpc FAILED:")
        traceback.print_exc(file=sys.stdout)
        return row
    st = res["step_s"]
    ok = res["success"]
    row.update(med_ms=float(np.median(st) * 1e3), p95_ms=float(np.percentile(st, 95) * 1e3),
               total_s=float(st.sum()), iters=float(np.median(res["iterations"])), build_s=res["setup_s"],
               runs=1, score=scorer.score(res["x"], n), frames=n,
               status="ok" if ok.all() else f"{int((~ok).sum())}/{ok.size} failed", dompc=res)
    row["status_detail"] = {"success": int(ok.sum()), "unsuccessful": int((~ok).sum())}
    print(f"  do-mpc: setup {res['setup_s']:.2f} s, median {row['med_ms']:.3f} ms, p95 {row['p95_ms']:.3f} ms, "
          f"total {row['total_s']:.1f} s, IPOPT's own share median {1e3 * np.nanmedian(res['solver_s']):.3f} ms")
    return row


# --- table ------------------------------------------------------------------------------
COLS = [("method", "<10"), ("solver", "<13"), ("N", ">3"), ("med ms", ">8"), ("p95 ms", ">8"), ("total s", ">8"),
        ("RTF", ">8"), ("θ RMSE°", ">8"), ("max|e|°", ">8"), ("gap RMSE°", ">9"), ("tracked°", ">8"),
        ("θ' RMSE°/s", ">10"),
        ("iters", ">5"), ("x do-mpc", ">8"), ("enc RMSE°", ">9"), ("cover", ">6"), ("build s", ">7"),
        ("runs", ">4"), ("status", "<0")]


def _cells(r: dict, dt: float, dompc_ms: float) -> list[str]:
    s = r["score"] or {}
    batch = r["batch"]
    if batch:
        per_frame_ms = 1e3 * r["total_s"] / r["frames"] if r["frames"] else float("nan")
        med, p95 = DASH, DASH
    else:
        per_frame_ms = r["med_ms"]
        med, p95 = _fmt(r["med_ms"], ".3f"), _fmt(r["p95_ms"], ".3f")
    rtf = 1e3 * dt / per_frame_ms if per_frame_ms and np.isfinite(per_frame_ms) else float("nan")
    ratio = dompc_ms / per_frame_ms if np.isfinite(dompc_ms) and per_frame_ms and np.isfinite(per_frame_ms) \
        else float("nan")
    star = "*" if r["method"] == "do-mpc" and r.get("partial") else ""
    rtf_s = _fmt_big(rtf) + ("†" if batch and np.isfinite(rtf) else "")
    ratio_s = _fmt_big(ratio) + ("†" if batch and np.isfinite(ratio) else "")
    return [r["method"], r["solver"], "" if r["horizon"] is None else str(r["horizon"]), med, p95,
            _fmt(r["total_s"], ".3f"), rtf_s, _fmt(s.get("rmse"), ".4g") + star, _fmt(s.get("max"), ".4g") + star,
            _fmt(s.get("gap"), ".4g") + star, _fmt(s.get("steady"), ".4g") + star, _fmt(s.get("thd"), ".4g") + star,
            _fmt(r["iters"], "g"), ratio_s, _fmt(s.get("enc"), ".4g") + star,
            _fmt(s.get("cover"), ".1f") + ("%" if s else ""), _fmt(r["build_s"], ".2f"), str(r["runs"]),
            r["status"] or DASH]


def print_table(rows: list[dict], dt: float, dompc_ms: float) -> None:
    widths = []
    cells = [_cells(r, dt, dompc_ms) for r in rows]
    for j, (name, _spec) in enumerate(COLS):
        w = max([len(name)] + [len(c[j]) for c in cells])
        widths.append(w)
    def line(values):
        out = []
        for (_name, spec), w, v in zip(COLS, widths, values, strict=True):
            out.append(v.ljust(w) if spec.startswith("<") else v.rjust(w))
        return "  ".join(out).rstrip()
    head = line([c[0] for c in COLS])
    print(head)
    print("-" * len(head))
    for c in cells:
        print(line(c))


# --- main -------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=Path, default=ROOT / "data" / "sample" / "rig.toml", help="rig manifest")
    ap.add_argument("--trial", type=Path, default=ROOT / "data" / "sample" / "coupled_holdout.c3d",
                    help="the held-out log")
    ap.add_argument("--truth", type=Path, default=ROOT / "data" / "sample" / "truth" / "coupled_holdout_states.csv.gz",
                    help="its true states (theta_rad, theta_dot_rad_s, r_m, r_dot_m_s per frame)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="calibration.json to use (default: identify it from the rig, timed)")
    ap.add_argument("--save-calibration", type=Path, default=None, help="write the calibration used here")
    ap.add_argument("--horizon", type=int, default=mhe.horizon.DEFAULT_HORIZON,
                    help="MHE / do-mpc horizon (default 20)")
    ap.add_argument("--loss", choices=mhe.window.LOSSES, default=WindowOptions().loss,
                    help=f"MHE measurement loss (default {WindowOptions().loss}; do-mpc's is quadratic)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each online method (median), default 3")
    ap.add_argument("--repeat-slow", type=int, default=1,
                    help="runs of the ipopt and sqpmethod MHE and of the smoother (median), default 1")
    ap.add_argument("--solvers", nargs="+", choices=MHE_SOLVERS, default=list(MHE_SOLVERS),
                    help="MHE window solvers to run (default all)")
    ap.add_argument("--dompc-seconds", type=float, default=None,
                    help="run do-mpc on the first S seconds only (default: the whole log, ~15 ms/frame)")
    ap.add_argument("--skip-dompc", action="store_true", help="do not run do-mpc")
    ap.add_argument("--skip-smoother", action="store_true", help="do not run the full-log smoother")
    ap.add_argument("--sweep", dest="sweep", action="store_true", default=True,
                    help="horizon sweep of the default MHE (default on)")
    ap.add_argument("--no-sweep", dest="sweep", action="store_false")
    ap.add_argument("--sweep-horizons", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--scaling", action="store_true",
                    help="the compiled MHE at several horizons and camera rates (simulated), with the EKF")
    ap.add_argument("--scaling-horizons", type=int, nargs="+", default=[10, 20, 40, 80])
    ap.add_argument("--rates", type=float, nargs="+", default=[100.0, 250.0, 1000.0])
    ap.add_argument("--rate-seconds", type=float, default=10.0, help="length of each simulated rate log, s")
    ap.add_argument("--hour", action="store_true",
                    help="a 6-minute and a 1-hour 100 Hz log in child processes: wall time and peak memory")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.repeat_slow < 1:
        ap.error("--repeat and --repeat-slow must be positive")

    print("bench_mhe: moving-horizon estimation of theta from the slider marker, vs baselines and do-mpc")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    print(f"repository: {_git_state()}")
    for line in _machine_info():
        print("  " + line)

    # --- data --------------------------------------------------------------------------
    rig = read_rig(args.rig)
    trial = read_trial(args.trial)
    t = trial.time_s
    T = t.size
    dt = float(np.median(np.diff(t)))
    truth_df = pd.read_csv(args.truth)
    if len(truth_df) != T:
        print(f"ERROR: truth has {len(truth_df)} rows, the trial {T} frames")
        return 2
    if "time_s" in truth_df and not np.allclose(truth_df["time_s"].to_numpy(), t - t[0] + truth_df["time_s"][0],
                                                atol=1e-6):
        print("WARNING: truth time_s does not match the trial's frame times")
    truth = truth_df[["theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s"]].to_numpy(float)
    print(f"rig: {args.rig}")
    print(f"trial: {args.trial} ({T} frames, {t[-1] - t[0]:.2f} s at {trial.rate_hz:g} Hz; markers "
          f"{list(trial.marker_names)}, analogs {list(trial.analog_names)})")

    # --- calibration -------------------------------------------------------------------
    if args.calibration is not None:
        from identification import read_calibration
        cal = read_calibration(args.calibration)
        print(f"calibration: read {args.calibration}")
    else:
        from identification import identify
        tic = time.perf_counter()
        cal = identify(rig)
        print(f"calibration: identify(rig) {time.perf_counter() - tic:.2f} s wall, status {cal.fit.status}, "
              f"{cal.fit.iterations} iterations")
    if cal.process_noise is None:
        tic = time.perf_counter()
        from identification import process_noise
        cal = process_noise(cal, rig)
        print(f"  process_noise(cal, rig): {time.perf_counter() - tic:.2f} s wall")
    q = cal.process_noise.q
    print(f"  process noise q = [{q[0]:.4g} rad s^-1.5, {q[1]:.4g} m s^-1.5] ({cal.process_noise.rule}); "
          f"marker sigma {cal.marker_sigma_mm:.4g} mm")
    if args.save_calibration is not None:
        cal.write_json(args.save_calibration)
        print(f"  written to {args.save_calibration}")

    Y = trial.marker(slider_marker_name(trial, cal, rig))
    gaps = ~np.all(np.isfinite(Y), axis=1)
    runs_of_gaps = np.flatnonzero(np.diff(np.concatenate([[0], gaps.astype(int), [0]])))
    spans = list(zip(runs_of_gaps[::2], runs_of_gaps[1::2], strict=True))
    print(f"  slider marker gaps: {gaps.sum()} frames in {len(spans)} gaps "
          f"({', '.join(f'{t[a]:.2f}-{t[b - 1]:.2f} s' for a, b in spans)})")
    ref = mhe.reference_angle(trial, cal, rig=rig)
    theta_ref, ref_kind = (ref if ref is not None else (None, "none"))
    print(f"  reference angle for the user-side RMSE: {ref_kind}")
    if theta_ref is not None:
        print(f"  {ref_kind} vs truth: RMSE {np.degrees(_rmse(theta_ref - truth[:, 0])):.4g} deg")
    scorer = Scorer(t, truth, gaps, theta_ref)

    rows: list[dict] = []
    H = args.horizon

    # --- our MHE -----------------------------------------------------------------------
    print(f"\nMHE, {args.loss} loss (built once per solver, then {args.repeat} runs; ipopt/sqpmethod "
          f"{args.repeat_slow})")
    for solver in args.solvers:
        for engine in ("compiled", "python"):
            opts = MHEOptions(horizon=H, window=WindowOptions(solver=solver, loss=args.loss), engine=engine)
            if engine == "compiled" and not opts.compiled_applies:
                continue
            n = args.repeat_slow if solver in SLOW_SOLVERS else args.repeat
            label = "mhe" if engine == "compiled" or not opts.compiled_applies else "mhe-py"
            rows.append(run_online(
                label, solver, H,
                make=lambda opts=opts: MovingHorizonEstimator(mhe.estimator_model(cal), options=opts),
                run=lambda est: mhe.estimate(trial, cal, rig=rig, method=est),
                repeat=n, scorer=scorer, T=T))
            if label == "mhe" and opts.uses_compiled:
                # the same compiled frame called once per frame (as online): its per-frame p95
                rows.append(run_online(
                    "mhe-frame", solver, H,
                    make=lambda opts=opts: MovingHorizonEstimator(mhe.estimator_model(cal), options=opts),
                    run=lambda est: _frame_by_frame(trial, cal, est, Y), repeat=n, scorer=scorer, T=T))

    # --- filters -----------------------------------------------------------------------
    print(f"\nKalman filters ({args.repeat} runs; the model's compiled kernels come from the disk cache)")
    for method in ("ekf", "ukf"):
        rows.append(run_online(
            method, "", None, make=lambda: None,
            run=lambda _o, method=method: mhe.estimate(trial, cal, method=method, rig=rig),
            repeat=args.repeat, scorer=scorer, T=T))
        rows[-1]["build_s"] = float("nan")

    # --- batch -------------------------------------------------------------------------
    print(f"\nbatch methods (geometric baselines {args.repeat} runs, smoother {args.repeat_slow})")
    for method in ("geometric", "naive", "lowpass"):
        rows.append(run_batch(method, lambda method=method: mhe.estimate(trial, cal, method=method, rig=rig),
                              args.repeat, scorer, T))
    if not args.skip_smoother:
        rows.append(run_batch("smoother", lambda: mhe.estimate(trial, cal, method="smoother", rig=rig),
                              args.repeat_slow, scorer, T))

    # --- do-mpc ------------------------------------------------------------------------
    dompc = None
    if args.skip_dompc:
        print("\ndo-mpc: skipped (--skip-dompc)")
    else:
        span = "the whole log" if args.dompc_seconds is None else f"the first {args.dompc_seconds:g} s"
        print(f"\ndo-mpc MHE on {span} (1 run)")
        dompc = run_dompc(cal, trial, Y, H, args.dompc_seconds, scorer)
        dompc["partial"] = dompc["frames"] is not None and dompc["frames"] < T
        if dompc["score"] is None:
            print(f"  do-mpc: no result ({dompc['status']})")
        rows.append(dompc)
    dompc_ms = dompc["med_ms"] if dompc is not None else float("nan")

    # --- table -------------------------------------------------------------------------
    print(f"\nresults on {T} frames ({t[-1] - t[0]:.2f} s, frame interval {1e3 * dt:g} ms), horizon N = {H}")
    print_table(rows, dt, dompc_ms)
    print("med/p95 ms: per-frame wall time, median over runs of each run's median / 95th percentile.")
    print("RTF: real-time factor = frame interval / median step. x do-mpc: do-mpc's median step / this one's.")
    print("† batch method: no per-frame time; RTF = log duration / total wall time, x do-mpc on total / frames.")
    print("θ errors vs the true states; gap RMSE inside the slider marker's gaps (— = no estimate there); "
          f"enc RMSE vs the {ref_kind}; cover = frames with an estimate (errors over those).")
    print(f"tracked°: θ RMSE after the first {STEADY_S:g} s and outside the gaps (start-up and gaps left out).")
    print("iters: median solver iterations per frame (gauss-newton: GN steps, + IPOPT's on a fallback; "
          "smoother: IPOPT's for the whole log).")
    if dompc is not None and dompc.get("partial"):
        print(f"* do-mpc scored on its {dompc['frames']} frames only ({t[dompc['frames'] - 1] - t[0]:.2f} s); "
              "the targets compare the MHE on the same frames.")
    print("\nstatus per method (frames per solver status):")
    for r in rows:
        if r.get("status_detail") is not None or r.get("error"):
            print(f"  {r['method']:10s} {r['solver']:13s} {r.get('status_detail', '')}"
                  + (f"  ERROR {r['error']}" if r.get("error") else ""))
    if dompc is not None and dompc.get("dompc") is not None:
        print("\ndo-mpc notes:")
        for line in dompc["dompc"]["notes"].splitlines():
            print("  " + line)

    # --- targets -----------------------------------------------------------------------
    default = next((r for r in rows if r["method"] == "mhe" and r["solver"] == "gauss-newton"), None)
    print(f"\ntargets (default MHE: gauss-newton, N = {H})")
    if default is None or default["score"] is None:
        print("  default MHE not run or failed: all targets FAIL")
    else:
        med = default["med_ms"]
        rtf = 1e3 * dt / med
        def verdict(ok):
            return "PASS" if ok else "FAIL"
        print(f"  median step < {TARGET_MS:g} ms: {med:.3f} ms -> {verdict(med < TARGET_MS)}")
        print(f"  real-time factor > {TARGET_RTF:g}: {rtf:.1f} -> {verdict(rtf > TARGET_RTF)}")
        if dompc is None or dompc["score"] is None:
            print("  >= 8x faster than do-mpc with equal or better RMSE: not measured (do-mpc "
                  + ("skipped" if dompc is None else dompc["status"]) + ") -> FAIL")
        else:
            speed = dompc_ms / med
            n = dompc["frames"]
            ours = scorer.score(default["result"].x, n)
            theirs = dompc["score"]
            span = "the whole log" if n == T else f"the first {n} frames"
            ok_rmse = ours["rmse"] <= RMSE_TOL * theirs["rmse"]
            print(f"  >= {TARGET_SPEEDUP:g}x faster than do-mpc per frame: {dompc_ms:.3f} / {med:.3f} ms = "
                  f"{speed:.1f}x -> {verdict(speed >= TARGET_SPEEDUP)}")
            print(f"  theta RMSE vs truth <= do-mpc's (within 1 %), on {span}: {ours['rmse']:.4g} vs "
                  f"{theirs['rmse']:.4g} deg (ratio {ours['rmse'] / theirs['rmse']:.3f}) -> {verdict(ok_rmse)}")
            print(f"    (vs the {ref_kind} on the same frames: {ours['enc']:.4g} vs {theirs['enc']:.4g} deg; "
                  f"in the gaps {_fmt(ours['gap'], '.4g')} vs {_fmt(theirs['gap'], '.4g')} deg; "
                  f"max |error| {ours['max']:.4g} vs {theirs['max']:.4g} deg; tracked (after {STEADY_S:g} s, "
                  f"outside the gaps) {ours['steady']:.4g} vs {theirs['steady']:.4g} deg)")
            print(f"  combined (>= {TARGET_SPEEDUP:g}x faster AND RMSE equal or better): "
                  f"{verdict(speed >= TARGET_SPEEDUP and ok_rmse)}")

    # --- the compiled frame against the EKF ----------------------------------------------
    ekf = next((r for r in rows if r["method"] == "ekf"), None)
    py = next((r for r in rows if r["method"] == "mhe-py" and r["solver"] == "gauss-newton"), None)
    rti = next((r for r in rows if r["method"] == "mhe" and r["solver"] == "rti"), None)
    print("\ntargets (the compiled frame, measured against the EKF in this run)")
    if ekf is None or default is None or default["score"] is None:
        print("  EKF or default MHE missing: not measured")
    else:
        e = ekf["med_ms"]
        def verdict(ok):
            return "MET" if ok else "NOT MET"
        print(f"  default MHE median <= {TARGET_EKF_MEDIAN:g}x EKF: {default['med_ms']:.3f} / {e:.3f} ms = "
              f"{default['med_ms'] / e:.2f}x -> {verdict(default['med_ms'] <= TARGET_EKF_MEDIAN * e)}")
        fr = next((r for r in rows if r["method"] == "mhe-frame" and r["solver"] == "gauss-newton"), None)
        if fr is not None and fr["score"] is not None:
            print(f"  ... frame by frame (one call per frame, online): median {fr['med_ms']:.3f} ms = "
                  f"{fr['med_ms'] / e:.2f}x EKF -> {verdict(fr['med_ms'] <= TARGET_EKF_MEDIAN * e)}")
        p95 = fr if fr is not None and fr["score"] is not None else default
        print(f"  default MHE p95 <= {TARGET_EKF_P95:g}x EKF median ({p95['method']}): "
              f"{p95['p95_ms']:.3f} / {e:.3f} ms = "
              f"{p95['p95_ms'] / e:.2f}x -> {verdict(p95['p95_ms'] <= TARGET_EKF_P95 * e)}")
        if rti is not None and rti["score"] is not None:
            print(f"  rti median <= {TARGET_RTI:g}x EKF: {rti['med_ms']:.3f} / {e:.3f} ms = {rti['med_ms'] / e:.2f}x "
                  f"-> {verdict(rti['med_ms'] <= TARGET_RTI * e)}")
        if py is not None and py["score"] is not None:
            d = abs(default["score"]["rmse"] - py["score"]["rmse"])
            dx = float(np.nanmax(np.abs(np.degrees(default["result"].x[:, 0] - py["result"].x[:, 0]))))
            print(f"  theta RMSE equal to the Python engine's (today's default) within 1e-6 deg: "
                  f"{default['score']['rmse']:.7f} vs {py['score']['rmse']:.7f} deg (max |difference| per frame "
                  f"{dx:.2g} deg) -> {verdict(d <= 1e-6)}")
            print(f"  speed-up over the Python engine: {py['med_ms'] / default['med_ms']:.2f}x (median per frame)")

    # --- horizon sweep -----------------------------------------------------------------
    if args.scaling:
        from _bench_scale import horizon_sweep, rate_sweep
        print(f"\nscaling: horizons {args.scaling_horizons} on this log, then camera rates {args.rates}")
        horizon_sweep(cal, trial, args.scaling_horizons, args.repeat)
        rate_sweep(cal, args.rates, args.rate_seconds, args.repeat, horizon=H)
    if args.hour:
        from _bench_scale import hour_log
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "calibration.json"
            cal.write_json(path)
            print("\nlong logs (a child process each)")
            hour_log(path)
    if args.sweep:
        print(f"\nhorizon sweep, default MHE (gauss-newton), {args.repeat} run(s) each")
        sweep = []
        for N in args.sweep_horizons:
            opts = MHEOptions(horizon=N, window=WindowOptions(loss=args.loss))
            sweep.append(run_online(
                "mhe", "gauss-newton", N,
                make=lambda opts=opts: MovingHorizonEstimator(mhe.estimator_model(cal), options=opts),
                run=lambda est: mhe.estimate(trial, cal, rig=rig, method=est),
                repeat=args.repeat, scorer=scorer, T=T))
        head = (f"{'N':>4} {'med ms':>8} {'p95 ms':>8} {'RTF':>7} {'θ RMSE°':>9} {'gap RMSE°':>10} "
                f"{'enc RMSE°':>10} {'iters':>5} {'build s':>8}  status")
        print(head)
        print("-" * len(head))
        for r in sweep:
            s = r["score"] or {}
            print(f"{r['horizon']:>4} {_fmt(r['med_ms'], '.3f'):>8} {_fmt(r['p95_ms'], '.3f'):>8} "
                  f"{_fmt(1e3 * dt / r['med_ms'] if r['med_ms'] else float('nan'), '.1f'):>7} "
                  f"{_fmt(s.get('rmse'), '.4g'):>9} {_fmt(s.get('gap'), '.4g'):>10} {_fmt(s.get('enc'), '.4g'):>10} "
                  f"{_fmt(r['iters'], 'g'):>5} {_fmt(r['build_s'], '.2f'):>8}  {r['status']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
