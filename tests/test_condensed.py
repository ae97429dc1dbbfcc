"""The condensed Gauss-Newton solver of the joint fit (identification._condensed) against the full KKT system
and IPOPT."""

import itertools

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import identification._shooting_solve as shooting_solve
from identification import ShootingOptions
from pendulum_rig.errors import SolverError
from identification.identify import build_problem
from identification._condensed import STATUS_LINE_SEARCH, StageResult, box_qp, linear_recursion
from pendulum_rig import (
    PARAMETER_NAMES,
    DataError,
    ModelOptions,
    Outcome,
    SynthOptions,
    TrialSpec,
    paper_preset,
    read_rig,
    simulate_rig,
)

TINY_TRIALS = (TrialSpec("locked_decay", "locked", 2.0, theta0_rad=0.4),
               TrialSpec("slider_decay", "slider", 1.0, r0_offset_mm=10.0),
               TrialSpec("coupled_decay", "coupled", 2.0, theta0_rad=0.4, r0_offset_mm=5.0))


def _to_scipy(m: ca.DM) -> sp.csc_matrix:
    rows, cols = m.sparsity().get_triplet()
    return sp.csc_matrix((np.asarray(m.nonzeros()), (rows, cols)), shape=m.shape)


@pytest.fixture(scope="module")
def tiny_rig(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    simulate_rig(paper_preset(), out, options=SynthOptions(trials=TINY_TRIALS, seed=3, formats=("c3d",)))
    return read_rig(out / "rig.toml")


def test_the_condensed_step_is_the_kkt_solve_of_the_full_gauss_newton_qp(tiny_rig):
    # priors too: they are residuals of the head
    problem = build_problem(tiny_rig, options=ShootingOptions(eps_schedule=(1e-2,)))
    x = problem._initial_vector()
    x[:problem._n_s] += 0.05          # off the bounds (the damping starts on its bound) and off the guess
    # the nodes at the measured states: far from continuity, so the defects' propagation counts
    eps = 1e-2
    data = problem._data(eps)
    system = problem.linearise(x, eps)
    u = -np.linalg.solve(system.H, system.b)
    dZ = system.nodes(u)
    d_cond = np.concatenate([u[:problem.n_head]] + [z.ravel() for z in dZ])
    rho, _ = system.predicted(u)
    lam_cond = np.concatenate([v.ravel() for v in system.multipliers(rho)])

    # the full QP from the MX NLP (IPOPT's): [J^T J  A^T; A  0] [d; lambda] = [-J^T e; -g]
    nlp = problem._nlp()
    f = ca.Function("f", [nlp["x"], nlp["p"]], [ca.jacobian(nlp["e"], nlp["x"]), ca.jacobian(nlp["g"], nlp["x"]),
                                                nlp["e"], nlp["g"]])
    J, A, e, g = f(x, problem._data_vector(data))
    J, A = _to_scipy(J), _to_scipy(A)
    e, g = np.asarray(e).ravel(), np.asarray(g).ravel()
    assert g.size == problem.ng and np.max(np.abs(g)) > 0.1
    K = sp.bmat([[J.T @ J, A.T], [A, None]], format="csc")
    sol = spla.spsolve(K, -np.concatenate([J.T @ e, g]))
    d_full, lam_full = sol[:problem.nV], sol[problem.nV:]
    assert np.max(np.abs(d_cond - d_full)) < 1e-8 * np.max(np.abs(d_full))
    assert np.max(np.abs(lam_cond - lam_full)) < 1e-8 * np.max(np.abs(lam_full))
    # and the linearisation is the NLP's: same cost and defects
    assert system.lin.cost() == pytest.approx(0.5 * e @ e, rel=1e-12)
    assert np.max(np.abs(np.concatenate([t.g.ravel() for t in system.lin.trials]) - g)) < 1e-12


@pytest.fixture(scope="module")
def clean_tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean_tiny")
    # (with 0.5 rad swings IPOPT stops at its stage cap on eps = 3e-3 here, 0.026 off in eta;
    # Gauss-Newton converges in 3 steps a stage: the comparison needs a rig IPOPT solves)
    trials = (TrialSpec("locked_decay", "locked", 6.0, theta0_rad=0.3),
              TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", 6.0, theta0_rad=0.3, r0_offset_mm=6.0))
    opts = SynthOptions(trials=trials, noise_mm=0.0, gaps_per_marker=0, simulator="smooth",
                        model=ModelOptions(eps=1e-3), formats=("c3d",), encoder_counts=0)
    simulate_rig(paper_preset(), out, options=opts)
    return read_rig(out / "rig.toml")


def test_gauss_newton_and_ipopt_reach_the_same_fit_on_a_noise_free_rig(clean_tiny):
    fits = {}
    for solver in ("gauss-newton", "ipopt"):
        opts = ShootingOptions(solver=solver, substeps=8, bias_correction=False)
        fits[solver] = build_problem(clean_tiny, options=opts).solve()
    gn, ip = fits["gauss-newton"], fits["ipopt"]
    assert all(st["solver"] == "gauss-newton" for st in gn.stages)
    assert all(st["solver"] == "ipopt" for st in ip.stages)
    for name, v in gn.parameters.to_dict().items():
        assert v == pytest.approx(getattr(ip.parameters, name), rel=1e-6), name
    assert np.allclose(gn.geometry.to_vector(), ip.geometry.to_vector(), rtol=0, atol=1e-5)
    assert gn.cost == pytest.approx(ip.cost, rel=1e-6, abs=1e-9)
    # the covariance comes from the same condensed system either way
    assert np.allclose(gn.cov_params, ip.cov_params, rtol=1e-4, atol=0)


def test_a_parameter_driven_to_its_bound_ends_exactly_there(tmp_path):
    # no linear slider damping, and noise whose unconstrained fit of eta is negative (seed 3)
    phys = paper_preset().replace(c_r=0.0)
    trials = (TrialSpec("locked_decay", "locked", 6.0, theta0_rad=0.4),
              TrialSpec("slider_decay", "slider", 2.0, r0_offset_mm=15.0),
              TrialSpec("coupled_decay", "coupled", 6.0, theta0_rad=0.4, r0_offset_mm=5.0))
    simulate_rig(phys, tmp_path, options=SynthOptions(trials=trials, noise_mm=0.15, gaps_per_marker=0,
                                                      simulator="smooth", formats=("c3d",), seed=3))
    problem = build_problem(read_rig(tmp_path / "rig.toml"), options=ShootingOptions(bias_correction=False))
    sol = problem.solve()
    assert all(st["solver"] == "gauss-newton" for st in sol.stages)
    assert sol.model_parameters.eta == 0.0 and sol.at_bounds == {"eta": "at lower bound"}
    # the bound is active: at the solution the cost grows into the box (a positive multiplier)
    i = list(problem.free).index("eta")
    system = problem.linearise(problem._cache[0], sol.eps)
    assert system.b[i] > 0
    # held: no variance, the others keep theirs
    names = list(PARAMETER_NAMES)
    assert sol.cov_params is not None and np.all(sol.cov_params[:, names.index("eta")] == 0.0)
    assert all(sol.cov_params[names.index(n), names.index(n)] > 0 for n in problem.free if n != "eta")


def _box_brute(H, b, lo, hi):
    """The box QP's minimiser by trying every assignment of the variables to free / lower / upper."""
    n = b.size
    best, best_u = np.inf, None
    for assign in itertools.product((0, 1, 2), repeat=n):
        u = np.zeros(n)
        fixed = np.array([a != 0 for a in assign])
        u[[i for i in range(n) if assign[i] == 1]] = lo[[i for i in range(n) if assign[i] == 1]]
        u[[i for i in range(n) if assign[i] == 2]] = hi[[i for i in range(n) if assign[i] == 2]]
        if not np.all(np.isfinite(u)):
            continue
        free = ~fixed
        if free.any():
            u[free] = np.linalg.solve(H[np.ix_(free, free)], -(b[free] + H[np.ix_(free, fixed)] @ u[fixed]))
        if np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12):
            val = 0.5 * u @ H @ u + b @ u
            if val < best:
                best, best_u = val, u
    return best_u


@pytest.mark.parametrize("n", [0, 1, 63, 64, 65, 1000, 1021])
def test_the_chunked_recursion_is_the_plain_one(n):
    rng = np.random.default_rng(n)
    nx, q = 4, 7
    # near-rotations, like an RK4 sample of a lightly damped oscillator
    A = np.eye(nx) + 0.05 * rng.normal(size=(n, nx, nx))
    P = rng.normal(size=(n, nx, q))
    X0 = rng.normal(size=(nx, q))
    X = [X0]
    for k in range(n):
        X.append(A[k] @ X[-1] + P[k])
    got = linear_recursion(A, P, X0)
    assert got.shape == (n + 1, nx, q)
    assert np.max(np.abs(got - np.array(X))) <= 1e-12 * max(1.0, np.max(np.abs(X)))


def test_the_box_qp_finds_the_constrained_minimiser():
    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(1, 6))
        M = rng.normal(size=(n + 3, n))
        H = M.T @ M + 1e-3 * np.eye(n)
        b = rng.normal(size=n) * 3
        lo = np.where(rng.random(n) < 0.7, -rng.random(n), -np.inf)
        lo[rng.random(n) < 0.3] = 0.0                      # a variable on its lower bound
        hi = np.where(rng.random(n) < 0.5, rng.random(n), np.inf)
        u, held, nu = box_qp(H, b, lo, hi)
        ref = _box_brute(H, b, lo, hi)
        assert np.allclose(u, ref, atol=1e-9)
        assert np.all(u >= lo) and np.all(u <= hi)
        # held variables sit exactly on their bound, with multipliers of the right sign
        assert np.all((u[held] == lo[held]) | (u[held] == hi[held]))
        assert np.all(nu[held & (u == lo)] >= -1e-9) and np.all(nu[held & (u == hi) & (u != lo)] <= 1e-9)
        assert np.allclose(nu[~held], 0, atol=1e-8 * (1 + np.abs(b).max()))


def test_a_failed_gauss_newton_stage_is_handed_to_ipopt(short_rig, monkeypatch):
    rig = read_rig(short_rig.manifest)
    problem = build_problem(rig, options=ShootingOptions(eps_schedule=(1e-2, 3e-3), bias_correction=False))
    real = shooting_solve.solve_stage
    calls = []

    def failing_second_stage(x0, **kw):
        calls.append(1)
        if len(calls) == 2:
            return StageResult(x0, STATUS_LINE_SEARCH, 3, 1.0, 0.1)
        return real(x0, **kw)

    monkeypatch.setattr(shooting_solve, "solve_stage", failing_second_stage)
    lines = []
    sol = problem.solve(progress=lines.append)
    first, second = sol.stages
    assert first["solver"] == "gauss-newton" and first["status"].outcome is Outcome.SUCCESS
    assert str(first["status"]) == "Solve_Succeeded" and first["status"].solver == "Gauss-Newton"
    assert second["solver"] == "ipopt (fallback)" and second["gauss_newton"] == {"status": STATUS_LINE_SEARCH,
                                                                                 "iterations": 3}
    assert second["status"].success and second["status"].fallback and "parameters" in second
    assert second["status"].solver == "IPOPT" and sol.status == second["status"]
    assert sol.success and sol.eps == 3e-3 and sol.iterations == first["iterations"] + 3 + second["iterations"]
    assert any("Gauss-Newton Line_Search_Failed after 3 iterations; the stage goes to IPOPT" in ln for ln in lines)
    # IPOPT's iterations are reported like the Gauss-Newton ones
    assert any("eps=3e-03 iter" in ln and "cost" in ln and "infeasibility" in ln for ln in lines)


def test_without_the_fallback_an_exhausted_stage_is_the_gauss_newton_status(short_rig):
    problem = build_problem(read_rig(short_rig.manifest), options=ShootingOptions(max_iter=2, fallback=False))
    with pytest.raises(SolverError) as err:
        problem.solve()
    assert str(err.value.status) == "Maximum_Iterations_Exceeded" and err.value.iterations == 2
    assert err.value.solver == "Gauss-Newton" and "Gauss-Newton status Maximum_Iterations_Exceeded" in str(err.value)
    assert problem._ipopt is None       # never built


@pytest.mark.parametrize("field, value", [("solver", "newton"), ("step_tol", 0.0), ("constr_tol", -1.0),
                                          ("stage_max_iter", 0), ("bias_iterations", 0)])
def test_new_options_are_validated(field, value):
    with pytest.raises(DataError, match=field):
        ShootingOptions(**{field: value})
