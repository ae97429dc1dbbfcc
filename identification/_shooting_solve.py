"""Solving the joint fit: the eps continuation, the IPOPT fallback and the bias correction.

The part of :class:`identification.shooting.ShootingProblem` that solves it
(:class:`_ShootingSolve`, a mixin): :meth:`~_ShootingSolve.solve` runs the
continuation on the friction smoothing ``eps`` (smooth first, then sharper,
each stage warm-started from the last; a later stage that fails degrades the
fit to the last one that converged), each stage by the condensed Gauss-Newton
iteration (:func:`identification._condensed.solve_stage`) or by IPOPT (when
asked for, or as the fallback of a stage the iteration did not solve), then
estimates the smoothed model's bias by refitting the non-smooth reference
simulator's motion at the fitted parameters (:meth:`~_ShootingSolve._bias`).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from pendulum_rig import (
    DataError,
    Geometry,
    NondimensionalParameters,
    PhysicalParameters,
    RodGeometry,
    simulate_nonsmooth,
)
from pendulum_rig.errors import FitError
from pendulum_rig.interrupt import solver_interrupts
from pendulum_rig.progress import ProgressOption, check_progress, line_sink
from pendulum_rig.status import Outcome, Status

from ._shooting_types import ShootingSolution
from ._condensed import StageResult, solve_stage
from ._shooting_covariance import _ShootingCovariance
from ._shooting_profile import _ShootingProfile

log = logging.getLogger(__name__)


def _physical(p: NondimensionalParameters) -> PhysicalParameters:
    """Some physical parameters with the motion of ``p`` (a unit slider mass; the split is free)."""
    m = 1.0
    It = m * p.L**2 / p.alpha
    m_rc = m * p.L / p.beta - m * p.L
    return p.to_physical(m=m, Rc=0.5 * (It - m * p.L**2) / m_rc)


#: Gauss-Newton iterations of one profile-likelihood refit (:mod:`identification._shooting_profile`).
_PROFILE_ITER = 6


class _ShootingSolve(_ShootingProfile, _ShootingCovariance):  # (bases for the type checker: see ShootingProblem)
    """The eps continuation, the fallback and the bias correction of
    :class:`~identification.shooting.ShootingProblem`."""

    # --- solve --------------------------------------------------------------------------
    def solve(self, *, progress: ProgressOption = None, raise_on_failure: bool = True,
              uncertainty: bool = True) -> ShootingSolution:
        """Run the eps continuation, then the bias correction, and return the solution with its uncertainty.

        Each stage is solved by the condensed Gauss-Newton iteration
        (:func:`identification._condensed.solve_stage`), or by IPOPT when the
        options ask for it or when the iteration fails the stage
        (``options.fallback``; the stage's record says so).

        Bias correction (``options.bias_correction``): the smoothed friction
        and the RK4 steps make the model differ from the rig; on a stuck
        slider the smoothed force lets it creep. The non-smooth reference
        simulator (:func:`pendulum_rig.simulate_nonsmooth`, true stick-slip)
        is run at the fitted parameters from each trial's fitted initial
        state, its markers (through the fitted geometry, with the data's
        missing samples) are fitted by the same problem at the last ``eps`` (warm
        started from the fit, its nodes at the simulated states), and the
        difference between that fit and the parameters simulated is the
        model's bias ``b``: the reported parameters are ``p - b``. A failed
        correction is reported in ``bias_status`` and leaves the fit as it is.

        Each stage's iterations are logged (``identification._shooting_solve``, INFO) and handed
        to `progress` when it is a callable; ``progress=False`` is silent.

        Raises
        ------
        FitError
            When the first stage ends without convergence (``raise_on_failure``; a later
            stage that fails degrades the fit to the last one that converged).
        """
        lbx, ubx = self._bounds()
        t0 = time.perf_counter()
        self._report = line_sink(check_progress(progress), log)
        run = self._continuation(self._initial_vector(), self.options.eps_schedule, None, lbx, ubx)
        stages = run["stages"]
        done = [st for st in stages if "parameters" in st]
        status, success, cost, x = run["status"], run["success"], run["cost"], run["x"]
        note = ""
        if not success and done:
            # degrade: keep the last stage that converged (x and the status are its own)
            failed = stages[len(done)]
            last = done[-1]
            note = (f"eps = {failed['eps']:g} did not converge ({failed['status']}): the fit stays at eps = "
                    f"{last['eps']:g}")
            status, success, cost = last["status"], True, last["cost"]
        if not success and raise_on_failure:
            last = stages[-1]
            raise FitError(status, last["iterations"], run["last"][0], run["last"][1],
                              stage=f"eps = {last['eps']:g}", solver=last["solver_name"], note=last.get("note", ""))
        eps = done[-1]["eps"] if done else self.options.eps_schedule[0]
        total_iter = run["iterations"]
        timings = {"fit": time.perf_counter() - t0}
        bias = None
        bias_status = Status(Outcome.NOT_RUN, solver="bias correction")
        if success and self.options.bias_correction:
            t_bias = time.perf_counter()
            bias, bias_status, it, bstages, t_ref = self._bias(x, lbx, ubx, eps)
            total_iter += it
            timings.update(bias=time.perf_counter() - t_bias, bias_reference=t_ref)
            stages.append({"eps": eps, "status": bias_status, "iterations": it, "stage": "bias",
                           "solver": "+".join(st["solver"] for st in bstages) or "none",
                           "wall_s": timings["bias"] - t_ref, "reference_s": t_ref})
        t_sol = time.perf_counter()
        sol = self._solution(x, self._data(eps), lbx, ubx, status, success, total_iter, cost, 0.0, stages,
                             uncertainty, bias, bias_status)
        timings["covariance"] = time.perf_counter() - t_sol
        if uncertainty and success:
            t_int = time.perf_counter()
            data = self._data(eps)

            def refit(x0, lo, hi, _data=data):
                # a few iterations: the statistic is needed to ~0.1 (of 3.84); a refit stopped at its cap
                # but feasible gives an upper bound of the profile's cost (a slightly narrower end)
                res = self._gauss_newton(x0, _data, _PROFILE_ITER, lo, hi, "interval")
                return res.success or res.infeasibility < 1e-6, res.cost

            s2 = (sol.sigma_mm / self.sigma0) ** 2
            sol = dataclasses.replace(sol, intervals=self._intervals(x, eps, lbx, ubx, s2, sol.at_bounds, refit))
            timings["intervals"] = time.perf_counter() - t_int
        timings.update({k: v for st in stages for k, v in (("ipopt_build", st.get("ipopt_build_s")),) if v})
        return dataclasses.replace(sol, eps=eps, note=note, wall_s=time.perf_counter() - t0, timings=timings)

    def _continuation(self, x, schedule, markers, lbx, ubx, label="eps") -> dict:
        """Solve at each ``eps`` of ``schedule`` in turn, warm-starting each from the last.

        Returns a dict: ``x`` (the last converged stage's solution, else the
        start), ``stages`` (one record per stage: eps, status, iterations,
        cost, wall_s, solver, and the parameters when it converged), ``status``,
        ``success``, ``iterations`` (all solvers' iterations), ``cost`` and
        ``last`` (cost and infeasibility of the last iterate).
        """
        stages, total_iter = [], 0
        status, success, cost, last = Status(Outcome.NOT_RUN), False, float("nan"), (float("nan"), float("nan"))
        x = np.clip(x, lbx, ubx)
        for n, eps in enumerate(schedule):
            data = self._data(eps, markers)
            # the first stage of the fit gets max_iter; warm-started stages and the bias refit the stage cap
            first = n == 0 and markers is None
            limit = self.options.max_iter if first else self.options.stage_max_iter
            tag = f"{label}={eps:.0e}"
            t_stage = time.perf_counter()
            rec = {"eps": eps}
            if self.options.uses_gauss_newton:
                res = self._gauss_newton(x, data, limit, lbx, ubx, tag)
                total_iter += res.iterations
                rec.update(status=res.status, iterations=res.iterations, cost=res.cost, solver="gauss-newton",
                           solver_name="Gauss-Newton")
                last = (res.cost, res.infeasibility)
                ok, x_new = res.success, res.x
                if not ok and self.options.fallback:
                    gn = {"status": res.status, "iterations": res.iterations}
                    self._say(f"  {tag}: Gauss-Newton {res.status} after {res.iterations} iterations; "
                              "the stage goes to IPOPT")
                    ok, x_new, st, it, cost_i, last = self._ipopt_stage(x, data, limit, lbx, ubx, tag)
                    total_iter += it
                    st = dataclasses.replace(st, fallback=True)
                    rec.update(status=st, iterations=it, cost=cost_i, solver="ipopt (fallback)", solver_name="IPOPT",
                               gauss_newton=gn,
                               note=f"Gauss-Newton first: {gn['status']} after {gn['iterations']} iterations")
            else:
                ok, x_new, st, it, cost_i, last = self._ipopt_stage(x, data, limit, lbx, ubx, tag)
                total_iter += it
                rec.update(status=st, iterations=it, cost=cost_i, solver="ipopt", solver_name="IPOPT")
            rec["wall_s"] = time.perf_counter() - t_stage
            if self._ipopt_build_s is not None:
                rec["ipopt_build_s"] = self._ipopt_build_s    # included in wall_s
                self._ipopt_build_s = None
            stages.append(rec)
            status, success, cost = rec["status"], ok, rec["cost"]
            if not ok:
                break
            x = x_new
            rec["parameters"] = self._unpack(x)[0]
        return {"x": x, "stages": stages, "status": status, "success": success, "iterations": total_iter,
                "cost": cost, "last": last}

    def _say(self, line: str) -> None:
        if self._report is not None:   # None: a stage solved outside solve()
            self._report(line)

    def _gauss_newton(self, x, data, limit, lbx, ubx, tag) -> StageResult:
        """One stage by the condensed Gauss-Newton iteration; caches the linearisation at its solution."""
        nh = self.n_head
        o = self.options

        def report(it, cost, inf, extra):
            self._say(f"  {tag} iter {it:4d}  cost {cost:14.6e}  infeasibility {inf:9.2e}  {extra}")

        res = solve_stage(x, linearise=lambda v: self._linearise(v, data), evaluate=lambda v: self._evaluate(v, data),
                          apply_step=lambda v, u, dZ, a, held: self._apply_step(v, u, dZ, a, held, lbx, ubx),
                          lo=lbx[:nh], hi=ubx[:nh], max_iter=limit, step_tol=self.options.step_tol,
                          constr_tol=self.options.constr_tol, report=report,
                          acceptable=(o.acceptable_iter, o.acceptable_step_tol, o.acceptable_constr_tol))
        if res.success and data["key"][1]:  # the fit's own data (not the bias refit's): kept for the covariance
            self._cache = (res.x.copy(), data["key"], res.system)
        return res

    def _ipopt_stage(self, x, data, limit, lbx, ubx, tag):
        """One stage by IPOPT from ``x``: ``(ok, x, status, iterations, cost, (last cost, infeasibility))``.

        The first call builds IPOPT's NLP; its wall time is left in ``self._ipopt_build_s``.
        """
        built = self._ipopt is not None
        # IPOPT catches Ctrl-C and returns a failed status: solver_interrupts turns it back into
        # KeyboardInterrupt (an interrupted fit is not a failed one); the build is covered too
        with solver_interrupts():
            t = time.perf_counter()
            solver = self._ipopt_solver()
            if not built:
                self._ipopt_build_s = time.perf_counter() - t
            self._progress.report = self._say
            self._progress.iteration = 0
            self._progress.stage = tag
            # IPOPT's own max_iter is the first stage's; the callback stops a capped stage earlier
            self._progress.limit = limit if limit < self.options.max_iter else None
            sol = solver(x0=x, p=self._data_vector(data), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        st = solver.stats()
        name = st["return_status"]
        if name == "User_Requested_Stop":  # our own iteration cap of a warm-started stage
            name = f"Maximum_Iterations_Exceeded (stage cap {self._progress.limit})"
        status = Status.from_solver(name, solver="IPOPT")
        ok = bool(st["success"]) or status.outcome is Outcome.ACCEPTABLE
        x_new = np.clip(np.asarray(sol["x"]).ravel(), lbx, ubx)
        return ok, x_new, status, int(st["iter_count"]), float(sol["f"]), self._progress.last

    def _reference_motion(self, x: np.ndarray) -> tuple[dict, dict]:
        """The non-smooth simulator's states and markers at the fitted parameters and initial states."""
        out = self._unpack(x)
        p = NondimensionalParameters.from_vector(out[0])
        phys = _physical(p)
        geometry = Geometry.from_vector(out[1])
        rods = {name: RodGeometry(origin_mm=tuple(v[:3]), yaw_rad=float(v[3])) for name, v in zip(self._rod_names,
                                                                                                 out[2:], strict=True)}
        states, markers = {}, {}
        for lay in self.layout:
            t = lay["trial"]
            x0 = self._nodes(x, lay)[0]
            X = simulate_nonsmooth(t.kind, x0, phys, t.time_s, normal_force=self.options.model.normal_force).states
            states[t.name] = X
            for key in lay["channels"]:
                if key == "pendulum":
                    pos = geometry.pendulum_marker(X[:, 0])
                elif key == "slider":
                    pos = geometry.slider_marker(X[:, 0], X[:, 2] if t.kind == "coupled" else p.L)
                else:
                    pos = rods[t.name].marker(X[:, 0])
                pos[~np.all(np.isfinite(np.asarray(t.markers[key], dtype=float)), axis=1)] = np.nan
                markers[(t.name, key)] = pos
        return states, markers

    def _bias(self, x: np.ndarray, lbx, ubx, eps: float) -> tuple[list | None, Status, int, list, float]:
        """The smoothed model's bias at the fit ``x`` (see :meth:`solve`).

        Returns ``(b, status, iterations, stages, reference_s)``, the last the
        non-smooth simulation's wall time.

        ``b`` is a list like :meth:`_unpack`'s outputs: the parameters' bias
        (:data:`PARAMETER_NAMES` order), the swing-plane geometry's
        (:data:`GEOMETRY_NAMES` order) and each rod's.
        """
        x = np.clip(x, lbx, ubx)
        nh = self.n_head
        h_fit = x[:nh].copy()
        h = h_fit.copy()
        total = 0
        status = Status(Outcome.NOT_RUN)
        stages: list[dict] = []
        t_ref = 0.0
        for _ in range(self.options.bias_iterations):
            # indirect inference: the head h whose non-smooth motion the smoothed model fits as h_fit
            xk = x.copy()
            xk[:nh] = h
            t = time.perf_counter()
            try:
                states, markers = self._reference_motion(xk)
            except (RuntimeError, DataError) as exc:
                failed = Status(Outcome.FAILED, solver="bias correction",
                                detail=f"non-smooth simulation failed: {str(exc).splitlines()[0]}")
                return None, failed, total, stages, t_ref
            t_ref += time.perf_counter() - t
            start = self._initial_vector(head=h, states=states)
            run = self._continuation(start, (eps,), markers, lbx, ubx, label="bias eps")
            total += run["iterations"]
            stages += run["stages"]
            status = run["status"]
            if not run["success"]:
                failed = dataclasses.replace(status, detail=f"refit of the non-smooth motion: {status}")
                return None, failed, total, stages, t_ref
            h = np.clip(h + (h_fit - run["x"][:nh]), lbx[:nh], ubx[:nh])
        xk = x.copy()
        xk[:nh] = h
        fit = self._unpack(x)
        true = self._unpack(xk)
        return [a - b for a, b in zip(fit, true, strict=True)], status, total, stages, t_ref
