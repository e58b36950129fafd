"""The primal solver, the dual step and the primal-dual loop against independent computations."""

import itertools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import mfcx
from catalogue import BACKENDS, PRIMAL_SOLVERS, pairs, slow_for, switch
from helpers import FUSED, Recorder
from mfcx._dual import dual_matrix
from mfcx.backends import BlockPlan


def _rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)


@pytest.mark.parametrize(
    "solver",
    [mfcx.LBFGS(iterations=200), mfcx.LBFGS(iterations=300, search="backtracking"), mfcx.ZoomLBFGS(iterations=200)],
    ids=["candidate", "backtracking", "zoom"],
)
def test_lbfgs_finds_scipy_minimum(solver):
    x0 = jnp.array([-1.2, 1.0, -0.5, 0.3])
    ours = np.asarray(solver.minimise(_rosenbrock, x0))
    ref = scipy.optimize.minimize(
        lambda x: float(_rosenbrock(jnp.asarray(x))),
        np.asarray(x0),
        jac=lambda x: np.asarray(jax.grad(_rosenbrock)(jnp.asarray(x))),
        method="L-BFGS-B",
        options={"gtol": 1e-12, "ftol": 1e-15},
    )
    np.testing.assert_allclose(ours, ref.x, atol=1e-5)


@pytest.mark.parametrize("search", ["parallel", "backtracking"])
def test_lbfgs_solves_a_quadratic_exactly(search):
    rng = np.random.default_rng(0)
    M = rng.normal(size=(12, 12))
    A = jnp.asarray(M @ M.T + 12 * np.eye(12))
    b = jnp.asarray(rng.normal(size=12))
    x = mfcx.LBFGS(iterations=60, search=search).minimise(lambda x: 0.5 * x @ A @ x - b @ x, jnp.zeros(12))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(np.asarray(A), np.asarray(b)), rtol=1e-8)


def test_lbfgs_memory_equals_the_dense_inverse_hessian_update_over_its_last_pairs():
    """The circular memory (``_remember``) and the two-loop recursion against the dense BFGS update
    ``H <- (I - rho s y^T) H (I - rho y s^T) + rho s s^T`` from ``gamma I``, applied to the pairs the memory should
    hold: the last ``m`` accepted pairs with positive curvature, oldest first. Seven pairs through a memory of
    three (it wraps twice), one refused for negative curvature and one not taken (a failed step)."""
    from mfcx.primal._lbfgs import CurvatureMemory, _remember, _two_loop

    rng = np.random.default_rng(3)
    dim, m = 6, 3
    mem = CurvatureMemory.empty(m, dim, jnp.float64)
    kept = []
    for i in range(7):
        s_vec = rng.normal(size=dim)
        y_vec = s_vec + 0.3 * rng.normal(size=dim)
        if i == 2:
            y_vec = -s_vec  # negative curvature: refused
        taken = i != 4  # a failed step: nothing stored
        S, Y, rho, valid, k, gamma = _remember(jnp.asarray(taken), jnp.asarray(s_vec), jnp.asarray(y_vec), *mem, m)
        mem = CurvatureMemory(S, Y, rho, valid, k, gamma)
        if taken and s_vec @ y_vec > 0:
            kept.append((s_vec, y_vec))
    assert int(mem.k) == len(kept) == 5
    last = kept[-m:]
    gamma = last[-1][0] @ last[-1][1] / (last[-1][1] @ last[-1][1])
    H = gamma * np.eye(dim)
    for s_vec, y_vec in last:
        r = 1.0 / (s_vec @ y_vec)
        V = np.eye(dim) - r * np.outer(y_vec, s_vec)
        H = V.T @ H @ V + r * np.outer(s_vec, s_vec)
    g = rng.normal(size=dim)
    ours = _two_loop(jnp.asarray(g), mem.S, mem.Y, mem.rho, mem.valid, (mem.k - 1) % m, mem.gamma)
    np.testing.assert_allclose(np.asarray(ours), H @ g, rtol=1e-12)


@pytest.mark.parametrize("search", ["parallel", "backtracking"])
def test_gradient_descent_phase_decreases_cost(search):
    x0 = jnp.array([-1.2, 1.0])
    x = mfcx.LBFGS(iterations=0, gd_iterations=500, gd_learning_rate=5e-3, search=search).minimise(_rosenbrock, x0)
    assert float(_rosenbrock(x)) < 0.05 * float(_rosenbrock(x0))


def test_backtracking_shortens_a_failed_step_by_the_quadratic_model_and_never_raises_the_cost():
    """Against a hand computation on f(x) = x^4 from x0 = 3 with steps (100, 0.01): the memory is empty, so the
    direction is -g / |g| = -1 and the slope -108. Trial t = 100 fails (97^4 > 81); the quadratic model's step,
    108 t^2 / (2 (f(x0 - t) - 81 + 108 t)), clipped to [0.1 t, 0.5 t], gives t = 10 (fails: 7^4 > 81), then
    t = 108 * 100 / (2 * 3400) = 1.588..., inside [1, 5], which passes Armijo: the third iterate is 3 - 1.588...
    The parallel search whose only candidate is 100 never moves."""
    from mfcx.primal._lbfgs import _candidate_descent

    f = lambda x: jnp.sum(x**4)  # noqa: E731
    x0 = jnp.array([3.0], jnp.float64)

    # one program for every iteration count (a traced count: the fixed-count loop becomes a while loop)
    program = jax.jit(lambda k: _candidate_descent(f, x0, k, 10, (100.0, 0.01), 0.0, 1.0, None, "backtracking")[0])

    def run(iterations):
        return float(program(iterations)[0])

    assert run(1) == 3.0 and run(2) == 3.0
    np.testing.assert_allclose(run(3), 3.0 - 108 * 100 / (2 * 3400), rtol=1e-12)
    values = [run(i) ** 4 for i in range(1, 40)]
    assert all(b <= a for a, b in itertools.pairwise(values)) and values[-1] < 1e-4 * 81
    assert float(mfcx.LBFGS(iterations=40, steps=(100.0,)).minimise(f, x0)[0]) == 3.0


@pytest.mark.parametrize("h_a", [0.05, 0.7, 3.0])
def test_dual_step_is_the_argmin_of_its_quadratic(h_a):
    """a_new = argmin_a (h/2) a^T K^-1 a - h a^T c + ||a - a_k||^2 / (2 gamma), h_a = h gamma (paper eq. dual_update)."""
    rng = np.random.default_rng(1)
    r, h = 5, 0.02
    gamma = h_a / h
    M = rng.normal(size=(r, r))
    K = M @ M.T + 0.5 * np.eye(r)
    a_k, c = rng.normal(size=r), rng.normal(size=r)
    Kinv = np.linalg.inv(K)

    def obj(a):
        return 0.5 * h * a @ Kinv @ a - h * a @ c + (a - a_k) @ (a - a_k) / (2 * gamma)

    ref = scipy.optimize.minimize(obj, np.zeros(r), method="BFGS", options={"gtol": 1e-13}).x
    ours = np.asarray(mfcx.dual_update(jnp.asarray(a_k)[None], jnp.asarray(c)[None], jnp.asarray(K), h_a))[0]
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-8)
    # and the fixed point of the update is K c
    fixed = jnp.asarray(K @ c)[None]
    np.testing.assert_allclose(
        np.asarray(mfcx.dual_update(fixed, jnp.asarray(c)[None], jnp.asarray(K), h_a)), np.asarray(fixed), rtol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(dual_matrix(jnp.asarray(K), h_a)), np.linalg.inv(np.eye(r) + h_a * Kinv), rtol=1e-10
    )


def test_dual_residual_uses_K_r():
    K = jnp.diag(jnp.array([2.0, 3.0]))
    c = jnp.array([[1.0, 1.0]])
    assert float(mfcx.dual_residual(jnp.array([[2.0, 3.0]]), c, K)) == 0.0
    assert float(mfcx.dual_residual(c, c, K)) == pytest.approx(np.hypot(1.0, 2.0))


def _small_quadrotor(n_steps=10, r=16):
    cfg = mfcx.preset("quadrotor")
    from dataclasses import replace

    cfg = replace(
        cfg,
        problem=replace(cfg.problem, n=n_steps),
        kernel=replace(cfg.kernel, alpha1=2e3),
        features=replace(cfg.features, type="rff", r=r),
    )
    return mfcx.build_problem(cfg)


# every primal solver on every backend, but L-BFGS then iLQR (its two solvers: each tested here), optax's zoom
# L-BFGS (not a default anywhere) and the parallel line search on the first backend alone by default, on the
# others by `pytest -m slow`
BATCHED_CASES = pairs(
    slow_for(PRIMAL_SOLVERS, "switch"),
    BACKENDS,
    slow=lambda p, b: p.id in ("zoom-lbfgs", "lbfgs-parallel") and b.id != BACKENDS[0].id,
)


@pytest.mark.parametrize(("make_primal", "backend"), BATCHED_CASES)
def test_batched_primal_equals_each_agent_alone(make_primal, backend):
    """The vmapped, blocked primal step on any backend gives each agent what solving it alone gives."""
    problem = _small_quadrotor()
    n_agents = 7
    x0 = problem.initial.sample(n_agents, seed=4)
    a = jnp.asarray(np.random.default_rng(5).normal(size=(problem.n, problem.r)))
    theta0 = np.broadcast_to(np.array([9.81, 0, 0, 0]), (n_agents, problem.n, 4)).copy()
    solver = make_primal(iterations=15)
    plan = BlockPlan.plan(n_agents, chunk=2)
    assert (plan.blocks, plan.block, plan.padded) == (4, 2, 8)  # 4 blocks of 2, one padding lane
    be = backend()

    def one(x, th, aa):
        return solver.minimise(mfcx.AgentProblem(problem, x, aa), th), {}, {}

    xs, ths = be.place(plan, x0), be.place(plan, theta0)
    batched = be.gather(plan, be.prepare(plan, one, (xs, ths), (a,))((xs, ths), (a,))[0])
    # one agent alone, compiled once for all agents (its x0 and controls are arguments); measured: equal to
    # 1e-13 in controls of magnitude 69 (L-BFGS; 1.1e-12 with XLA's backend optimisation off, 3.3e-11 also without
    # its fusion emitters, as the test suite compiles: tests/helpers.py), 5e-12 (iLQR: its Cholesky solves and
    # Hessians batched)
    alone = jax.jit(lambda x, th, aa: solver.minimise(mfcx.AgentProblem(problem, x, aa), th))
    for i in range(n_agents):
        theta_i = np.asarray(alone(jnp.asarray(x0[i]), jnp.asarray(theta0[i]), a))
        np.testing.assert_allclose(
            batched[i],
            theta_i,
            rtol=0,
            atol=(5e-11 if make_primal in (mfcx.ILQR, switch) else 1e-11) if FUSED else 1e-10,
        )


def _small_double_integrator(n_steps=10, r=16, alpha1=1e3):
    from dataclasses import replace

    cfg = mfcx.preset("double-integrator")
    cfg = replace(
        cfg,
        problem=replace(cfg.problem, n=n_steps, obstacles="none", alpha2=0.0, alpha3=1e3),
        kernel=replace(cfg.kernel, alpha1=alpha1),
        features=replace(cfg.features, type="rff", r=r),
    )
    return mfcx.build_problem(cfg)


STALLS = pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="issue 9: the fixed dual step (gamma = 10, h_a = 1 here) stalls at alpha1 = 2e3: the dual residual "
    "hovers near 22 for all 300 outer iterations (measured) while the coupled L-BFGS converges",
)


@pytest.mark.parametrize("alpha1", [1e3, pytest.param(2e3, marks=(STALLS, pytest.mark.slow))])  # the stall: -m slow
def test_primal_dual_and_coupled_agree_at_small_N(alpha1):
    """Same stationary point from both methods (the double integrator: convex private costs, mild interaction).

    Measured at alpha1 = 1e3: objectives agree to 7.7e-13 (relative), controls to 1.1e-6 and a to 8.9e-7
    (relative norms: both stop at their tolerances, tol 1e-4 and 1e-5); at alpha1 = 2e3 the primal-dual loop
    does not converge.
    """
    problem = _small_double_integrator(alpha1=alpha1)
    x0 = problem.initial.sample(5, seed=6)
    pd = mfcx.PrimalDual(
        primal=mfcx.LBFGS(iterations=40), outer=mfcx.ProximalDual(gamma=10.0), tol=1e-4, max_outer=300
    ).solve(problem, x0)
    assert pd.converged, pd.final
    co = mfcx.Coupled(form="expanded", tol=1e-5, max_iterations=3000).solve(problem, x0)
    assert co.converged, co.final
    j_pd, j_co = pd.final["objective_Jr"], co.final["objective"]
    assert abs(j_pd - j_co) <= 1e-11 * abs(j_co), (j_pd, j_co)
    rel_theta = np.linalg.norm(pd.theta - co.theta) / np.linalg.norm(co.theta)
    assert rel_theta <= 1e-5, rel_theta
    rel_a = np.linalg.norm(pd.a - co.a) / np.linalg.norm(co.a)  # the coupled a: K_r c of its controls
    assert rel_a <= 1e-5, rel_a
    # the coupled objective evaluated independently at the primal-dual controls (measured: no difference)
    j_check = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(pd.theta), "expanded"))
    assert j_check == pytest.approx(j_pd, rel=2e-15)


def test_mfc_criterion_is_the_gradient_of_J_r():
    """The reported MFC norm equals ||grad J_r|| from autodiff of the coupled objective, in every iteration."""
    problem = _small_quadrotor()
    x0 = problem.initial.sample(6, seed=7)
    rec = Recorder()
    sol = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=5), max_outer=2).solve(problem, x0, checkpoint=rec)
    assert len(sol.history) == 2 and [s.iteration for s in rec.states] == [1, 2]
    grad = jax.jit(jax.grad(lambda th: mfcx.coupled_objective(problem, jnp.asarray(x0), th, "expanded")))
    for h, state in zip(sol.history, rec.states, strict=True):  # history[k] is measured at theta_{k+1}
        g = grad(jnp.asarray(state.theta))
        # measured: equal to 5e-16 (relative), norms ~1e3
        assert h["mfc_grad_norm"] == pytest.approx(float(jnp.linalg.norm(g)), rel=5e-15)


def test_a_reuse_measures_the_mfc_criterion_for_the_iterate_it_returns_only_and_it_is_the_gradient_of_J_r():
    """A reuse stops on the primal criterion alone (its prices never move), so the MFC criterion's pass over the
    swarm (at K_r c) runs only for the iterate it returns: in the iteration that converges, or after the loop (the
    budget's end: the lowest J_r seen); the other records hold None (not measured). Against ||grad J_r|| from
    autodiff of the coupled objective at the returned controls."""
    problem = _small_quadrotor()
    x0 = problem.initial.sample(6, seed=7)
    a = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=5), max_outer=2).solve(problem, x0).a
    grad = jax.grad(lambda th: mfcx.coupled_objective(problem, jnp.asarray(x0), th, "expanded"))
    reuse = mfcx.PrimalDual(outer=mfcx.Reuse(), stop="agents")
    for tol, budget, converges in ((1e-6, 3, False), (0.5, 50, True)):
        sol = replace(reuse, tol=tol, max_outer=budget).solve(problem, x0, a0=a)
        assert sol.converged == converges and len(sol.history) > 1
        measured = [h["mfc_grad_norm"] is not None for h in sol.history]
        assert measured == [False] * (len(measured) - 1) + [converges], measured
        expected = float(jnp.linalg.norm(grad(jnp.asarray(sol.theta))))
        assert sol.final["mfc_grad_norm"] == pytest.approx(expected, rel=5e-15)
        if converges:
            assert sol.history[-1]["mfc_grad_norm"] == sol.final["mfc_grad_norm"]


# 21 s on 2 cores, by `pytest -m slow`: the default run's reuse truths are the LQ optimum's prices answered with the
# optimum (tests/test_linear_quadratic.py) and the CLI reuse resumed to the uninterrupted result (test_checkpoint)
@pytest.mark.slow
def test_reuse_reproduces_controls_of_a_converged_solve():
    """A reuse of the converged a, from the solve's own start (zero controls), reproduces its controls.

    With iLQR as the primal. Cold-start L-BFGS (40 iterations a pass) does not, on one CPU of two: agent 2's
    problem is non-convex and its L-BFGS path from zero ends in another, worse, local minimum (cost 9614 against
    7002 at the solve's controls; measured), which the primal-dual path, seeing other a on its way, avoided.
    Both primal solvers keep the solve's controls when started from them (a stationary point of every agent)."""
    problem = _small_quadrotor()
    x0 = problem.initial.sample(5, seed=8)
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=40), tol=1e-3, max_outer=300)
    sol = solver.solve(problem, x0)
    assert sol.converged
    again = replace(solver, primal=mfcx.ILQR(), outer=mfcx.Reuse()).solve(problem, x0, a0=sol.a)
    assert again.converged
    rel = np.linalg.norm(again.theta - sol.theta) / np.linalg.norm(sol.theta)
    assert rel < 1e-4, rel
    for primal in (mfcx.LBFGS(iterations=40), mfcx.ILQR()):
        warm = replace(solver, primal=primal, outer=mfcx.Reuse()).solve(problem, x0, a0=sol.a, theta0=sol.theta)
        assert warm.converged and len(warm.history) == 1
        assert np.linalg.norm(warm.theta - sol.theta) <= 1e-4 * np.linalg.norm(sol.theta)


def test_an_unconverged_coupled_solve_returns_the_best_iterate_it_saw():
    """Issue 9 item 3. On four double integrators with the paper's box-gated obstacles, 300 joint L-BFGS
    iterations accept increases of the objective (38, measured; the last value 30,422 against a best of 29,373):
    the returned controls are those of the lowest recorded objective, recomputed independently."""
    cfg = mfcx.preset("double-integrator")
    # the paper's network features: the situation (increases accepted at the end) was measured with them
    cfg = replace(cfg, problem=replace(cfg.problem, n=12), features=replace(cfg.features, type="neural"))
    problem = mfcx.build_problem(cfg)
    x0 = problem.initial.sample(4, 0)
    sol = mfcx.Coupled(form="expanded", max_iterations=300).solve(problem, x0)
    objective = np.array([h["objective"] for h in sol.history])
    assert not sol.converged and np.sum(np.diff(objective) > 0) > 0  # the situation this test is about
    assert objective[-1] > objective.min()
    best = int(np.argmin(objective))
    assert sol.final["best_iteration"] == sol.history[best]["iteration"]
    again = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(sol.theta), "expanded"))
    assert again == pytest.approx(objective.min(), rel=1e-12)
    assert sol.final["objective"] == pytest.approx(objective.min(), rel=1e-12)
