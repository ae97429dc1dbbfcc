"""A do-mpc moving-horizon estimator on our model: the baseline for the MHE benchmark.

:func:`run_dompc_mhe` runs do-mpc's :class:`do_mpc.estimator.MHE` over a log
with the *same* discrete model (our RK4 step ``model.step`` and marker output
``model.output`` at the nominal parameters), horizon, noise weights, prior and
data as our own MHE, so that a benchmark can time and score both in one
process. Run as a script it prints the setup time, the per-step time and the
angle error on a synthetic log::

    python scripts/dompc_mhe.py --duration 10 --rate 100 --horizon 20
    python scripts/dompc_mhe.py --duration 1        # the smallest run (~10 s of CPU; each step ~15-140 ms)

do-mpc is the optional extra ``bench`` (``pip install '.[bench]'``); without it
the script says so in one line and exits with status 2.

How our problem maps onto do-mpc
--------------------------------
Our window cost (``mhe/window.py``) is::

    1/2 |P0^{-1/2} (x_0 - xbar)|^2 + 1/2 sum_k w_k^T diag(dt_k / q^2) w_k + 1/2 sum_k |(y_k - h(x_k)) / sigma|^2

subject to ``x_{k+1} = F(x_k, w_k, dt_k, p)``. do-mpc's default MHE objective
is ``|x_0 - x_prev|^2_{P_x} + sum_k (|w_k|^2_{P_w} + |v_k|^2_{P_v})`` without
the 1/2: twice ours, the same minimiser. The weights are therefore

* ``P_x = inv(P0)`` (fixed; see below),
* ``P_v = diag(1 / sigma^2)`` on the measurement noise ``v`` of
  ``model.set_meas("y", h(x), meas_noise=True)``,
* the disturbance weight ``diag(dt / q^2)`` with ``dt`` the *median* sample
  interval (do-mpc has one ``t_step``; the discrete model is built with that
  constant ``dt``).

The disturbance ``w`` acts on the accelerations *inside* the RK4 step, while
do-mpc's process noise (``set_rhs(..., process_noise=True)``) is additive on
the next state: ``x_{k+1} = f(x_k) + w_k``. Two mappings are offered:

``noise="input"`` (default, exact)
    ``w`` is declared as a do-mpc input ``_u`` (named ``"w"``, shape (nw, 1));
    the MHE optimises its inputs over the horizon, one per interval, held over
    the interval, so the rhs is exactly ``model.step(x, w, dt, p)``. do-mpc's
    stage cost cannot depend on ``_u``, so the penalty ``sum_k u_k^T diag(dt/q^2)
    u_k`` is added to ``mhe.nlp_obj`` between ``mhe.prepare_nlp()`` and
    ``mhe.create_nlp()`` (do-mpc's documented route for modifying the NLP).
    The model then has no do-mpc process noise and ``P_w`` is not passed.

``noise="state"`` (do-mpc's own process noise, approximate)
    The rhs is ``model.step(x, 0, dt, p)`` and process noise is declared on
    the two velocity states only (``theta_dot``, ``r_dot``): an acceleration
    ``a`` held over ``dt`` changes the velocity by ``dt a``, so the velocity
    noise has variance ``dt^2 q^2 / dt = q^2 dt`` and ``P_w = diag(1 / (q^2
    dt))``. This drops the ``dt^2/2 a`` position increment and the
    disturbance's coupling through the dynamics within the step (``O(dt)``
    relative errors).

Differences that do-mpc does not let us remove (listed in ``notes``)
--------------------------------------------------------------------
* Arrival cost: do-mpc's ``P_x`` is a fixed weight around ``x_prev`` (the
  previous window's estimate of the new first node); ours updates the prior
  covariance from window to window.
* Window layout: do-mpc's horizon ``N`` has ``N + 1`` state nodes, ``N``
  disturbances and ``N`` measurements on nodes ``1..N``; the first node
  carries only the arrival cost. Ours has ``N`` nodes, ``N - 1`` disturbances
  and a measurement on every node. Both windows hold ``N`` measurements and
  end at the newest frame; the estimate returned is the window's last node
  (the filtering estimate).
* Start-up: until ``N`` frames have been seen do-mpc fills the older window
  slots with copies of the oldest measurement (its default ``y_fun``), as if
  the system had been standing still; ours grows the window.
* Missing measurements cannot be masked: NaN entries of ``Y`` are replaced by
  linear interpolation in time per channel (held at the ends).
* Irregular timestamps: one constant ``dt`` (the median) for the step and the
  process-noise weight.
* Warm start: do-mpc reuses the previous solution *unshifted* (primal and
  dual) as the next initial guess; ours shifts it by one sample.
* No variable scaling (do-mpc's defaults, scaling 1); ours scales to O(1).

Settings: ``store_full_solution=False``, and also ``store_lagr_multiplier=False``
and ``store_solver_stats=[]`` so do-mpc's data object does not grow by the
multipliers every step; IPOPT quiet (``print_level 0``, ``sb yes``,
``print_time 0``) with ``record_time`` so that IPOPT's own share of each step
is reported. ``setup_s`` excludes ``import do_mpc`` (about 2 s: it pulls in
matplotlib and friends).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
import warnings

import casadi as ca
import numpy as np

__all__ = ["run_dompc_mhe", "import_do_mpc", "NOISE_MAPPINGS"]

NOISE_MAPPINGS = ("input", "state")

# quiet IPOPT; record_time only so that solver_stats carries IPOPT's own wall time (t_wall_total)
_IPOPT_QUIET = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "record_time": True}


def import_do_mpc():
    """Import do-mpc without its import-time warnings about optional features (ONNX, opcua, torch)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with contextlib.redirect_stdout(io.StringIO()):
            import do_mpc
    return do_mpc


def _fill_missing(time_s: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, int]:
    """NaN entries of ``Y`` (T, ny) replaced by linear interpolation in time per channel, held at the ends."""
    Y = np.array(Y, dtype=float, copy=True)
    missing = ~np.isfinite(Y)
    n_missing = int(missing.sum())
    if n_missing:
        for j in range(Y.shape[1]):
            bad = missing[:, j]
            if bad.all():
                raise ValueError(f"Y[:, {j}] has no finite measurement")
            if bad.any():
                Y[bad, j] = np.interp(time_s[bad], time_s[~bad], Y[~bad, j])
    return Y, n_missing


def _build_model(do_mpc, model, *, dt: float, noise: str):
    nx, nw = model.nx, model.nw
    p = ca.DM(model.p)
    m = do_mpc.model.Model("discrete", "SX")
    if noise == "input":
        x = m.set_variable("_x", "x", shape=(nx, 1))
        w = m.set_variable("_u", "w", shape=(nw, 1))
        m.set_rhs("x", model.step(x, w, dt, p))
    else:
        if nx != 2 * nw:
            raise ValueError("noise='state' needs a mechanical model: x = [q1, q1_dot, q2, q2_dot, ...]")
        names = list(model.state_names)
        xs = [m.set_variable("_x", n) for n in names]
        x = ca.vertcat(*xs)
        x_next = model.step(x, ca.DM.zeros(nw), dt, p)
        for i, n in enumerate(names):
            # velocity states (odd index) carry the acceleration disturbance
            m.set_rhs(n, x_next[i], process_noise=bool(i % 2))
    m.set_meas("y", model.output(x, p), meas_noise=True)
    m.setup()
    return m


def run_dompc_mhe(model, time_s, Y, *, horizon: int, x0, P0, progress=None, noise: str = "input",
                  nlpsol_opts: dict | None = None) -> dict:
    """Run do-mpc's MHE over a log; see the module docstring for the mapping.

    Parameters
    ----------
    model : pendulum_rig.statespace.StateSpaceModel
        With SX Functions (``rig_model(..., compile=False)``): ``step`` and
        ``output`` are called on do-mpc's SX symbols.
    time_s : array_like, shape (T,)
        Frame times, s (the median interval is used throughout).
    Y : array_like, shape (T, ny)
        Measurements; NaN entries are interpolated (do-mpc cannot mask).
    horizon : int
        do-mpc ``n_horizon``: measurements per window.
    x0 : array_like, shape (nx,)
        Prior mean: the initial guess of every node and the first arrival state.
    P0 : array_like, shape (nx, nx) or (nx,)
        Prior covariance (a vector is its diagonal); do-mpc's ``P_x = inv(P0)`` for every window.
    progress : callable(str), optional
        Called about every 500 steps.
    noise : {"input", "state"}
        How the acceleration disturbance is mapped (module docstring).
    nlpsol_opts : dict, optional
        Extra ``nlpsol`` options merged over the quiet IPOPT defaults.

    Returns
    -------
    dict
        ``x`` (T, nx) filtering estimates (the window's last node after each
        ``make_step``), ``w`` (T, nw) the newest disturbance of each window,
        ``step_s`` (T,) wall time of each ``mhe.make_step``, ``solver_s`` (T,)
        IPOPT's own wall time (``t_wall_total``) within it, ``setup_s``
        (model, MHE set-up and initial guess), ``success`` (T,) bool and
        ``iterations`` (T,) int from IPOPT, ``dt`` the interval used,
        ``version`` (``do_mpc.__version__``), ``notes`` (str).
    """
    if noise not in NOISE_MAPPINGS:
        raise ValueError(f"noise must be one of {NOISE_MAPPINGS}, got {noise!r}")
    do_mpc = import_do_mpc()
    nx, nw, ny = model.nx, model.nw, model.ny
    t = np.asarray(time_s, dtype=float).ravel()
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2 or Y.shape != (t.size, ny):
        raise ValueError(f"Y must have shape ({t.size}, {ny}), got {Y.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("time_s must be strictly increasing with at least two frames")
    horizon = int(horizon)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    x0 = np.asarray(x0, dtype=float).ravel()
    if x0.size != nx:
        raise ValueError(f"x0 must have {nx} entries, got {x0.size}")
    P0 = np.asarray(P0, dtype=float)
    P0 = np.diag(P0) if P0.ndim == 1 else P0
    if P0.shape != (nx, nx):
        raise ValueError(f"P0 must be ({nx}, {nx}) or ({nx},), got {P0.shape}")

    dts = np.diff(t)
    dt = float(np.median(dts))
    Yf, n_missing = _fill_missing(t, Y)
    P_x = np.linalg.inv(P0)
    P_x = 0.5 * (P_x + P_x.T)
    P_v = np.diag(1.0 / model.sigma**2)
    R_w = np.diag(dt / model.q**2)             # our per-interval weight on the acceleration disturbance
    opts = dict(_IPOPT_QUIET)
    opts.update(nlpsol_opts or {})

    sink = io.StringIO()
    t_setup = time.perf_counter()
    with contextlib.redirect_stdout(sink), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = _build_model(do_mpc, model, dt=dt, noise=noise)
        mhe = do_mpc.estimator.MHE(m, [])
        s = mhe.settings
        s.n_horizon = horizon
        s.t_step = dt
        s.store_full_solution = False
        s.store_lagr_multiplier = False
        s.store_solver_stats = []
        s.meas_from_data = True
        s.nlpsol_opts = opts
        if noise == "input":
            mhe.set_default_objective(P_x=P_x, P_v=P_v)
            mhe.prepare_nlp()
            Rw = ca.DM(R_w)
            for k in range(horizon):
                u = mhe.opt_x_unscaled["_u", k, "w"]
                mhe.nlp_obj += ca.bilin(Rw, u, u)
            mhe.create_nlp()
        else:
            P_w = np.diag(1.0 / (model.q**2 * dt))   # velocity increment dt*a, variance q^2 dt
            mhe.set_default_objective(P_x=P_x, P_v=P_v, P_w=P_w)
            mhe.setup()
        mhe.x0 = x0
        mhe.set_initial_guess()
    setup_s = time.perf_counter() - t_setup

    T = t.size
    X = np.full((T, nx), np.nan)
    W = np.full((T, nw), np.nan)
    step_s = np.empty(T)
    solver_s = np.full(T, np.nan)
    success = np.zeros(T, dtype=bool)
    iterations = np.zeros(T, dtype=int)
    for i in range(T):
        y = Yf[i].reshape(ny, 1)
        with contextlib.redirect_stdout(sink):
            t0 = time.perf_counter()
            xi = mhe.make_step(y)
            step_s[i] = time.perf_counter() - t0
        X[i] = np.asarray(xi, dtype=float).ravel()   # make_step returns x_next.full()
        stats = mhe.solver_stats
        success[i] = bool(stats.get("success", False))
        iterations[i] = int(stats.get("iter_count", -1))
        solver_s[i] = float(stats.get("t_wall_total", np.nan))
        if noise == "input":   # no input scaling is set, so opt_x_num holds the physical values
            W[i] = ca.DM(mhe.opt_x_num["_u", -1, "w"]).full().ravel()
        else:                  # velocity increments -> accelerations
            W[i] = ca.DM(mhe.opt_x_num["_w", -1]).full().ravel() / dt
        if progress is not None and ((i + 1) % 500 == 0 or i + 1 == T):
            progress(f"do-mpc MHE: {i + 1}/{T} steps, median step {1e3 * np.median(step_s[:i + 1]):.2f} ms, "
                     f"{int((~success[:i + 1]).sum())} unsuccessful")
        sink.seek(0)
        sink.truncate()

    irregular = float(dts.max() - dts.min()) > 1e-9 * dt
    notes = [
        f"do-mpc {do_mpc.__version__} MHE, discrete model, n_horizon={horizon} (N+1 state nodes, N measurements "
        "on nodes 1..N, N disturbances; the returned estimate is node N, the newest frame).",
        f"dt = median interval = {dt:.6g} s used for the RK4 step and the noise weight"
        + (f" (intervals range {dts.min():.6g}..{dts.max():.6g} s: irregular timing is NOT modelled)."
           if irregular else " (uniform log)."),
        "Objective (twice ours, same minimiser): |x0 - x_prev|^2_{inv(P0)} + sum |v|^2_{diag(1/sigma^2)} + "
        + ("sum u^T diag(dt/q^2) u with the acceleration disturbance w declared as do-mpc input _u "
           "(exact model; penalty added to mhe.nlp_obj between prepare_nlp and create_nlp)."
           if noise == "input" else
           "sum |w|^2_{diag(1/(q^2 dt))} with do-mpc process noise additive on theta_dot, r_dot after a "
           "noise-free step (approximation: no dt^2/2 position increment, no coupling within the step)."),
        "Arrival cost weight fixed at inv(P0) around the previous window's estimate of the first node "
        "(ours updates the prior covariance).",
        "Start-up: the first N windows are padded with copies of the oldest measurement (do-mpc default y_fun).",
        "Warm start: previous solution reused unshifted (do-mpc default); no variable scaling; "
        "store_full_solution, store_lagr_multiplier off, no solver stats stored in mhe.data.",
        f"{n_missing} missing measurement entries linearly interpolated (held at the ends)"
        if n_missing else "no missing measurements.",
        f"IPOPT: {int((~success).sum())} of {T} steps unsuccessful, median {int(np.median(iterations))} iterations.",
    ]
    return {"x": X, "w": W, "step_s": step_s, "setup_s": float(setup_s), "solver_s": solver_s,
            "success": success,
            "iterations": iterations, "dt": dt, "version": do_mpc.__version__, "notes": "\n".join(notes)}


# --- a synthetic log for the command line --------------------------------------------------------------

def synthetic_case(duration_s: float = 10.0, rate_hz: float = 100.0, *, noise_mm: float = 0.15, seed: int = 1,
                   theta0: float = 0.3, r0_offset_m: float = 0.003, q=(0.05, 0.05)):
    """The paper rig with known parameters: (model, time_s, Y, X_true); the model has SX functions."""
    import identification
    import pendulum_rig
    from pendulum_rig.statespace import rig_model

    params = pendulum_rig.paper_nondimensional()
    geometry = pendulum_rig.Geometry(pivot_mm=(100, 200, 1500), yaw_rad=0.3, slider_lateral_mm=8,
                                     slider_out_of_plane_mm=12)
    cal = identification.Calibration(
        rig="synthetic", method="shooting", parameters=params, std={}, derived=params.derived(), derived_std={},
        geometry=geometry, marker_sigma_mm=noise_mm,
        fit=identification.FitInfo(status=pendulum_rig.Status(pendulum_rig.Outcome.SUCCESS, detail="ok"), success=True,
                                   iterations=0, wall_s=0),
        model=pendulum_rig.ModelOptions(normal_force="physical", smoothing="tanh", eps=1e-3))
    model = rig_model(cal, q=q, compile=False)
    time_s = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    X = pendulum_rig.build_model("coupled").simulate(x0=[theta0, 0.0, params.L + r0_offset_m, 0.0],
                                                     params=params, time_s=time_s)
    rng = np.random.default_rng(seed)
    Y = geometry.slider_marker(X[:, 0], X[:, 2]) + noise_mm * rng.standard_normal((time_s.size, 3))
    return model, time_s, Y, X


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="log length, s")
    ap.add_argument("--rate", type=float, default=100.0, help="frame rate, Hz")
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--noise", choices=NOISE_MAPPINGS, default="input")
    ap.add_argument("--q", type=float, nargs=2, default=(0.05, 0.05), help="process noise density (rad, m) s^-1.5")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        import_do_mpc()
    except ImportError as exc:
        print(f"dompc_mhe: do-mpc is not importable ({type(exc).__name__}: {exc}); it is the optional extra "
              "'bench': pip install '.[bench]'", file=sys.stderr)
        return 2

    model, t, Y, Xt = synthetic_case(args.duration, args.rate, seed=args.seed, q=args.q)
    x0 = Xt[0] + np.array([0.01, 0.0, 0.0005, 0.0])   # a slightly wrong prior
    P0 = np.diag([0.02, 0.2, 2e-3, 0.05]) ** 2
    res = run_dompc_mhe(model, t, Y, horizon=args.horizon, x0=x0, P0=P0, noise=args.noise,
                        progress=lambda s: print(s, file=sys.stderr, flush=True))
    k1 = t >= 1.0
    err = res["x"][k1] - Xt[k1]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    st = res["step_s"]
    print(f"do-mpc {res['version']}, noise mapping {args.noise!r}, horizon {args.horizon}, "
          f"{t.size} frames at {args.rate:g} Hz")
    print(f"setup {res['setup_s']:.2f} s; step median {1e3 * np.median(st):.2f} ms, p95 "
          f"{1e3 * np.percentile(st, 95):.2f} ms, max {1e3 * st.max():.1f} ms, total {st.sum():.2f} s; "
          f"IPOPT's own share median {1e3 * np.nanmedian(res['solver_s']):.2f} ms")
    print(f"RMSE after 1 s: theta {rmse[0]:.3e} rad ({rmse[0] / (0.15 / (1e3 * 0.316)):.2f} x noise-equivalent "
          f"angle), theta_dot {rmse[1]:.3e} rad/s, r {1e3 * rmse[2]:.4f} mm, r_dot {1e3 * rmse[3]:.3f} mm/s")
    print(res["notes"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
