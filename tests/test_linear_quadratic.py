"""Primal-dual against the exact optimum of a linear-quadratic problem (independent linear solve).

Linear dynamics (double integrator), quadratic costs and an affine feature map zeta(x) = A x + b with an SPD
K_r, and the kernel K(x, y) = zeta(x)^T K_r zeta(y), so the expansion is exact and the whole objective
J(theta) is a convex quadratic in the N x n x q controls. Its minimiser solves H theta = -g(0), with H and
g(0) from autodiff of the coupled objective: a computation that shares nothing with the primal-dual loop.
J is quadratic jointly in (x0, theta), so H does not depend on the initial states: it is built once.

N = 5 agents: every block plan of 5 agents but one of 1-agent blocks has a padding lane. The same plan on one
device, on the test session's two and on in-process shards gives the same iterates to the last bit.
"""

import functools
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from catalogue import OUTER_LOOPS, PRIMAL_SOLVERS, outer_loop, pairs
from helpers import Recorder
from mfcx._agent import agent_cost
from mfcx.backends import BlockPlan

N, STEPS, R = 5, 8, 4

# gamma = 50 and 60 inner iterations were chosen by a sweep on this problem so that the loop reaches tol 1e-6
# (in 181 outer iterations, measured; 125 with solver.finish = "mean_field"); the shipped gamma = 10 does not (test_default_settings_reach_the_lq_optimum)
SWEPT = {"primal": mfcx.LBFGS(iterations=60), "outer": mfcx.ProximalDual(gamma=50.0), "tol": 1e-6, "max_outer": 400}


def _lq_problem(scale: float = 30.0) -> mfcx.Problem:
    rng = np.random.default_rng(3)
    A = jnp.asarray(rng.normal(size=(R, 3)))
    b = jnp.asarray(rng.normal(size=R))
    M = rng.normal(size=(R, R))
    K_r = scale * (M @ M.T / R + np.eye(R))

    def zeta(x):
        return A @ x + b

    kernel = mfcx.CustomKernel(fn=lambda x, y: zeta(x) @ (jnp.asarray(K_r) @ zeta(y)))
    features = mfcx.CustomFeatures(fn=zeta, n_features=R)
    return mfcx.Problem(
        dynamics=mfcx.DoubleIntegrator(),
        kernel=kernel,
        expansion=mfcx.KernelExpansion(features, K_r),
        terminal_cost=mfcx.QuadraticTerminal(alpha3=50.0, target=(0.0, 0.0, 2.0, 0.0, 0.0, 0.0)),
        initial=mfcx.GaussianInitial(np.zeros(6), 0.5),
        grid=mfcx.TimeGrid(T=1.0, n=STEPS),
        name="lq",
    )


def _objective(problem: mfcx.Problem):
    shape = (N, STEPS, problem.dynamics.control_dim)
    return shape, lambda x, flat: mfcx.coupled_objective(problem, x, flat.reshape(shape), "exact")


@functools.cache
def _hessian() -> np.ndarray:
    """H of J (exact kernel) in the flattened controls, once per session (compiled: eager autodiff takes 14 s)."""
    problem = _lq_problem()
    shape, f = _objective(problem)
    x = jnp.zeros((N, problem.dynamics.state_dim))  # any x0: H does not depend on it
    return np.asarray(jax.jit(jax.hessian(f, argnums=1))(x, jnp.zeros(int(np.prod(shape)))))


def _exact_optimum(problem: mfcx.Problem, x0: np.ndarray) -> np.ndarray:
    shape, f = _objective(problem)
    x, zero = jnp.asarray(x0), jnp.zeros(int(np.prod(shape)))
    grad = jax.jit(jax.grad(f, argnums=1))
    g0 = np.asarray(grad(x, zero))
    theta = np.linalg.solve(_hessian(), -g0)
    # the linear solve is the minimiser: the gradient vanishes there (measured 2.9e-16 of |g(0)|)
    assert np.linalg.norm(np.asarray(grad(x, jnp.asarray(theta)))) <= 3e-15 * np.linalg.norm(g0)
    return theta.reshape(shape)


def _recorded_solve(chunk: int, seed: int = 1, backend: mfcx.Backend | None = None) -> dict[str, np.ndarray]:
    """The swept-gamma solve of the LQ problem with its every iterate, on whatever devices JAX has (or on
    ``backend``)."""
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=seed)
    rec = Recorder()
    solver = mfcx.PrimalDual(**SWEPT, chunk=chunk, backend=backend or mfcx.LocalBackend())
    sol = solver.solve(problem, x0, checkpoint=rec)
    plan = BlockPlan.plan(N, chunk)
    return {
        "x0": x0,
        "theta": sol.theta,
        "a": sol.a,
        "converged": np.array(sol.converged),
        "objective": np.array([h["objective_Jr"] for h in sol.history]),
        "thetas": np.stack([s.theta for s in rec.states]),  # iterations 1 .. K-1 (K: the converged one)
        "as": np.stack([s.a for s in rec.states]),
        "layout": np.array([mfcx.LocalBackend().device_count(plan.blocks), plan.blocks, plan.block]),
    }


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    """The solve on the session's 2 devices in 2 blocks of 3 agents (one per device, 1 padding lane)."""
    out = _recorded_solve(chunk=N)
    assert out["layout"].tolist() == [2, 2, 3]
    return out


def test_expansion_is_exact_for_the_lq_kernel():
    problem = _lq_problem()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(N, 3)))
    exact = mfcx.exact_interaction(problem.kernel, x)
    expanded = mfcx.expanded_interaction(problem.expansion, x)
    assert float(jnp.abs(exact - expanded)) <= 1e-12 * float(jnp.abs(exact))


def _assert_at_optimum(problem: mfcx.Problem, x0: np.ndarray, theta: np.ndarray, theta_star: np.ndarray) -> None:
    """``theta`` is within ``|grad J(theta)| / lambda_min(H)`` of the minimiser, its gradient (autodiff of the exact
    objective) is below the solve's tol, and it is within 1e-6 relative of the closed form (issue 9)."""
    _, f = _objective(problem)
    grad = np.linalg.norm(np.asarray(jax.grad(f, argnums=1)(jnp.asarray(x0), jnp.asarray(theta).ravel())))
    assert grad <= SWEPT["tol"], grad
    err = np.linalg.norm(theta - theta_star)
    assert err <= grad / np.linalg.eigvalsh(_hessian())[0] * (1 + 1e-6), err
    assert err <= 1e-6 * np.linalg.norm(theta_star), err


def test_primal_dual_matches_linear_solve(reference):
    """With the swept gamma (SWEPT) the loop converges to the exact optimum: J is a quadratic with Hessian H, so
    ``|theta - theta*| <= |grad J(theta)| / lambda_min(H)``, and the stop rule bounds ``|grad J|`` (the MFC
    criterion) by tol. Both are checked on the exact objective by autodiff (measured: |grad J| 6.5e-9, relative
    error 2.0e-9 against the bound 4.3e-9; with solver.finish = "mean_field" 9.2e-7, 2.0e-7 and 6.2e-7)."""
    problem = _lq_problem()
    x0 = reference["x0"]
    theta_star = _exact_optimum(problem, x0)
    assert reference["converged"]
    _assert_at_optimum(problem, x0, reference["theta"], theta_star)
    # the returned a is the fixed point K_r c of the returned controls, to the dual criterion's tol 1e-6
    # (measured: 7.5e-7 at most)
    theta = jnp.asarray(reference["theta"])
    states = np.asarray(jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(jnp.asarray(x0), theta))
    c = np.mean(np.asarray(jax.vmap(jax.vmap(problem.expansion.features))(jnp.asarray(states[:, 1:, :3]))), axis=0)
    np.testing.assert_allclose(reference["a"], c @ np.asarray(problem.expansion.K_r), rtol=1e-6, atol=1e-8)


# the outer-loop settings this problem was swept for (a loop not named here runs with its defaults)
SWEPT_OUTER = {mfcx.ProximalDual: {"gamma": 50.0}}


# every primal solver with every outer loop; L-BFGS then iLQR (two solvers each run here with every loop), optax's
# zoom L-BFGS (not a default anywhere) and L-BFGS's parallel line search with the default loop alone by default,
# the others by `pytest -m slow`;
# so is iLQR with the paper's plain step (17 s on 2 cores; L-BFGS runs that loop, iLQR the three others, by default)
LQ_CASES = pairs(
    PRIMAL_SOLVERS,
    OUTER_LOOPS,
    slow=lambda p, o: (
        (p.id in ("switch", "zoom-lbfgs", "lbfgs-parallel") and o.values[0] is not mfcx.Fallback)
        or (p.id == "ilqr" and o.id == "proximal")
    ),
)


@pytest.mark.parametrize(("primal", "outer"), LQ_CASES)
def test_every_primal_solver_and_outer_loop_reaches_the_lq_optimum(primal, outer):
    """Each primal solver of the catalogue (60 inner iterations: the agents' problems are 24-dimensional convex
    quadratics) with each outer loop reaches the independent linear solve's optimum to 1e-6 (relative)."""
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    solver = mfcx.PrimalDual(
        primal=primal(iterations=60), outer=outer_loop(outer, SWEPT_OUTER), tol=1e-6, max_outer=400
    )
    sol = solver.solve(problem, x0)
    assert sol.converged, sol.final
    theta_star = _exact_optimum(problem, x0)
    assert np.linalg.norm(sol.theta - theta_star) <= 1e-6 * np.linalg.norm(theta_star)


def test_the_switch_runs_its_first_solver_then_the_other_by_dual_update():
    """``Switch(LBFGS, ILQR, after=3)``: dual updates 1-3 are L-BFGS's (the same records as an L-BFGS solve, to
    round-off: the program differs only in the carried iLQR state), and update 4 is iLQR's, which is exact in one
    iteration on this LQ problem: every agent's own gradient at the prices it answered falls from the L-BFGS
    updates' size to round-off (measured at their first, with 2 L-BFGS iterations per update: far above it)."""
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    lbfgs = mfcx.LBFGS(iterations=2)
    switch = mfcx.Switch(first=lbfgs, then=mfcx.ILQR(iterations=1), after=3)
    sol = mfcx.PrimalDual(primal=switch, tol=1e-300, max_outer=4).solve(problem, x0)
    alone = mfcx.PrimalDual(primal=lbfgs, tol=1e-300, max_outer=3).solve(problem, x0)
    for key in ("objective_Jr", "worst_agent_grad_norm", "dual_residual"):
        np.testing.assert_allclose(
            [h[key] for h in sol.history[:3]], [h[key] for h in alone.history], rtol=1e-12, err_msg=key
        )
    worst = [h["worst_agent_grad_norm"] for h in sol.history]
    assert min(worst[:3]) > 1e-3 * worst[0], worst  # L-BFGS's two iterations leave the agents far from stationary
    assert worst[3] <= 1e-9 * worst[0], worst  # iLQR's one Gauss-Newton iteration solves each LQ agent exactly


def test_the_default_reuse_solver_answers_the_optimums_prices_with_the_optimum():
    """A reuse's default primal solver (``solver.primal = "auto"``: L-BFGS for 10 passes, then iLQR), given the
    prices of the closed-form optimum (``K_r c`` of its own features), gives every agent its optimal controls: at
    the saddle point each agent's best response to ``a*`` is its part of ``theta*``."""
    from mfcx._presets import build_solver

    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    theta_star = _exact_optimum(problem, x0)
    states = jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(jnp.asarray(x0), jnp.asarray(theta_star))
    c = np.mean(np.asarray(jax.vmap(jax.vmap(problem.expansion.features))(states[:, 1:, :3])), axis=0)
    a_star = c @ np.asarray(problem.expansion.K_r)
    cfg = mfcx.preset("quadrotor")
    solver = build_solver(cfg.solver, reuse=True)
    assert isinstance(solver.primal, mfcx.Switch) and solver.stop == "agents"
    assert solver.primal.first == mfcx.LBFGS(iterations=20) and solver.primal.then == mfcx.ILQR()
    # with the preset's 20 L-BFGS iterations one pass solves these 24-dimensional quadratics; with 1 per pass the
    # L-BFGS phase does not, and iLQR's first pass (exact on LQ) finishes them
    for iterations, passes in ((20, 1), (1, solver.primal.after + 1)):
        cfg_i = replace(cfg.solver, lbfgs=replace(cfg.solver.lbfgs, iterations=iterations))
        solver = replace(build_solver(cfg_i, reuse=True), outer=mfcx.Reuse(), tol=1e-9)
        sol = solver.solve(problem, x0, a0=a_star)
        assert sol.converged and sol.final["unconverged_agents"] == 0, sol.final
        assert sol.outer_iterations == passes
        np.testing.assert_allclose(sol.theta, theta_star, rtol=0, atol=1e-8 * np.abs(theta_star).max())


def test_default_settings_reach_the_lq_optimum():
    """The DEFAULT PrimalDual (outer loop, primal solver, max_outer: nothing swept) reaches the optimum; only tol
    is ours, set to what a 1e-6 accuracy needs. Measured: the default Anderson-accelerated loop converges in 66
    outer iterations to 1.3e-9 (relative); the paper's fixed step (mfcx.ProximalDual, gamma = 10) contracts the
    dual residual by only 2.5 % per iteration here and is still 6.7e-4 from the optimum after 200."""
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    sol = mfcx.PrimalDual(tol=1e-6).solve(problem, x0)
    assert sol.converged, sol.final
    theta_star = _exact_optimum(problem, x0)
    assert np.linalg.norm(sol.theta - theta_star) <= 1e-6 * np.linalg.norm(theta_star)


def test_the_mean_field_pair_stops_earlier_at_the_optimum(reference):
    """``solver.finish = "mean_field"``: the same iterates as the paper's rule (the reference) until it stops,
    earlier (measured: 125 updates against 181), at a pair that is a saddle point to tol, recomputed: ``a`` is
    ``K_r c`` of the returned controls, the agents' averaged decoupled gradient at ``a`` is the gradient of the
    exact objective J (autodiff over all agents) and below tol, and theta is at the closed-form optimum."""
    problem = _lq_problem()
    x0 = reference["x0"]
    sol = mfcx.PrimalDual(**SWEPT, chunk=N, finish="mean_field").solve(problem, x0)
    k = sol.outer_iterations
    assert sol.converged and sol.final["mean_field_prices"] == 1
    assert k - 1 < len(reference["objective"]) - 1  # stopped before the paper's rule did
    np.testing.assert_array_equal([h["objective_Jr"] for h in sol.history], reference["objective"][:k])
    theta = jnp.asarray(sol.theta)
    states = jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(jnp.asarray(x0), theta)
    c = np.mean(np.asarray(jax.vmap(jax.vmap(problem.expansion.features))(states[:, 1:, :3])), axis=0)
    np.testing.assert_allclose(sol.a, c @ np.asarray(problem.expansion.K_r), rtol=1e-12, atol=1e-12)
    agent = jax.vmap(jax.grad(lambda x, t: agent_cost(problem, x, t, jnp.asarray(sol.a)), argnums=1))
    primal = float(jnp.linalg.norm(agent(jnp.asarray(x0), theta))) / N
    _, f = _objective(problem)
    grad_J = float(jnp.linalg.norm(jax.grad(f, argnums=1)(jnp.asarray(x0), theta.ravel())))
    np.testing.assert_allclose(primal, grad_J, rtol=1e-8)
    np.testing.assert_allclose(primal, sol.final["primal_grad_norm"], rtol=1e-8)
    assert sol.final["dual_residual"] < 1e-12 and sol.final["iterate_dual_residual"] >= SWEPT["tol"]
    _assert_at_optimum(problem, x0, sol.theta, _exact_optimum(problem, x0))


def _assert_same_iterates(sol: dict, ref: dict) -> None:
    """Two layouts of the same solve: the same iterates up to reduction order, in every iteration.

    Measured against the reference (3 other layouts, 181 iterations each): iteration 1 agrees to 1.1e-13
    (theta, of magnitude 37) and 3.2e-14 (a, of magnitude 107). Iteration 2 drifts to 3.6e-9 (theta) and 1.1e-9
    (a): a round-off difference decides one line-search comparison differently there. The drift then contracts,
    and the converged iterates agree to 4.4e-14 (theta) and 1.4e-13 (a), reached in the same iteration; the
    objectives of all iterations to 1.3e-11 (relative).
    """
    np.testing.assert_allclose(sol["thetas"][0], ref["thetas"][0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sol["as"][0], ref["as"][0], rtol=0, atol=3e-13)
    assert sol["thetas"].shape == ref["thetas"].shape  # converged in the same iteration
    np.testing.assert_allclose(sol["thetas"], ref["thetas"], rtol=0, atol=4e-8)
    np.testing.assert_allclose(sol["as"], ref["as"], rtol=0, atol=1e-8)
    # the converged iterates: within round-off of each other; measured 4.4e-14 on one CPU, 1.5e-12 on another
    # (an AVX2 machine whose XLA kernels round differently); theta is of magnitude 37
    np.testing.assert_allclose(sol["theta"], ref["theta"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol["a"], ref["a"], rtol=0, atol=1e-10)  # of magnitude 107
    np.testing.assert_allclose(sol["objective"], ref["objective"], rtol=1.5e-10)
    assert sol["converged"]


@pytest.mark.parametrize(
    ("chunk", "layout"),
    [(1, [2, 5, 1]), pytest.param(2, [2, 3, 2], marks=pytest.mark.slow)],
    ids=["5x1-agents", "3x2-agents"],
)
def test_agent_layout_does_not_change_the_solution(reference, chunk, layout):
    """Blocking and padding the agent axis change nothing but reduction order (agents are independent given a).

    Against the reference's 2 blocks of 3 agents (1 padding lane): 5 blocks of 1 agent (no padding) and, slow,
    3 blocks of 2 agents (1 padding lane); both reach the exact optimum.
    """
    sol = _recorded_solve(chunk)
    assert sol["layout"].tolist() == layout  # [devices, blocks, agents per block]: really another layout
    _assert_same_iterates(sol, reference)
    _assert_at_optimum(_lq_problem(), sol["x0"], sol["theta"], _exact_optimum(_lq_problem(), sol["x0"]))


ONE_DEVICE = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 1)
sys.path.insert(0, sys.argv[1])
import numpy as np
import test_linear_quadratic as t
assert len(jax.devices()) == 1
np.savez(sys.argv[2], **t._recorded_solve(chunk=t.N))
"""


def test_one_device_and_two_devices_give_the_same_iterates(reference, tmp_path):
    """The same solve in a process with ONE CPU device (both blocks on it) and in this session's two (a block on
    each): the same history and iterates to the last bit."""
    out = tmp_path / "one-device.npz"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    res = subprocess.run(
        [sys.executable, "-c", ONE_DEVICE, str(Path(__file__).parent), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    with np.load(out, allow_pickle=False) as f:
        one = dict(f)
    assert one["layout"].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(one["x0"], reference["x0"])
    _assert_same_iterates(one, reference)
    for key in reference:
        if key != "layout":
            np.testing.assert_array_equal(one[key], reference[key], err_msg=key)


def test_in_process_shards_give_the_same_iterates_to_the_last_bit(reference):
    """The blocks run as separate shards (the test double of a distributed backend): bit for bit the same."""
    sol = _recorded_solve(chunk=N, backend=mfcx.InProcessShards(shards=2))
    for key in reference:
        np.testing.assert_array_equal(sol[key], reference[key], err_msg=key)


def test_relative_tolerance_stops_where_its_thresholds_say():
    """rtol (issue 9 item 4): with a small absolute tol, the solve stops at the first iteration whose dual
    residual is below tol + rtol * max_k |a_k| and whose gradient criteria are below tol + rtol times their first
    values, recomputed here from the history and the returned a; and it is then near the closed-form optimum.

    The absolute part is not negligible for the primal criterion: iLQR is exact on this problem, so its first
    value is already ~4e-9 and its relative threshold ~4e-16, below round-off; tol = 1e-9 is the floor that
    float64 reaches on every machine (measured on two CPUs: the primal criterion wanders between 1e-12 and 6e-11
    in the last 50 iterations)."""
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    tol, rtol = 1e-9, 1e-7
    sol = mfcx.PrimalDual(tol=tol, rtol=rtol).solve(problem, x0)
    assert sol.converged, sol.final
    first, last = sol.history[0], sol.history[-1]
    scale_a = float(np.max(np.linalg.norm(sol.a, axis=-1)))  # the returned a is the one measured last
    assert scale_a > 10 and tol < 1e-3 * rtol * scale_a  # the relative part decides the dual residual here
    assert last["dual_residual"] < tol + rtol * scale_a
    for key in ("primal_grad_norm", "mfc_grad_norm"):
        assert last[key] < tol + rtol * first[key]
    before = sol.history[-2]
    assert not (
        before["dual_residual"] < tol + rtol * scale_a * 1.01
        and all(before[k] < tol + rtol * first[k] for k in ("primal_grad_norm", "mfc_grad_norm"))
    )
    theta_star = _exact_optimum(problem, x0)
    assert np.linalg.norm(sol.theta - theta_star) <= 1e-5 * np.linalg.norm(theta_star)


def test_the_dual_function_and_its_gradient_against_finite_differences():
    """Issue 9's dual function D(a) = (1/N) sum_l min_theta agent_cost_l(theta; a) - (h/2) sum_k a_k^T K_r^-1 a_k
    on the LQ problem, where one iLQR iteration is each agent's exact best response: its gradient by Danskin,
    h (c_k - K_r^-1 a_k), agrees with central finite differences; and the loop's recorded "lagrangian" at exact
    best responses is D(a)."""
    problem = _lq_problem()
    x0 = jnp.asarray(problem.initial.sample(N, seed=1))
    h, K_r = problem.grid.h, jnp.asarray(problem.expansion.K_r)
    zero = jnp.zeros((problem.n, problem.dynamics.control_dim))
    best = mfcx.ILQR(iterations=1)

    @jax.jit
    def dual(a):
        def one(x):
            agent = mfcx.AgentProblem(problem, x, a)
            theta = best.minimise(agent, zero)
            feats = jax.vmap(problem.expansion.zeta)(
                mfcx.rollout(problem, x, theta)[1:, :3], jnp.arange(1, problem.n + 1)
            )
            return agent(theta), feats

        costs, feats = jax.vmap(one)(x0)
        value = jnp.mean(costs) - 0.5 * h * jnp.sum(a * jnp.linalg.solve(K_r, a.T).T)
        return value, h * (jnp.mean(feats, axis=0) - jnp.linalg.solve(K_r, a.T).T)

    rng = np.random.default_rng(4)
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 20)
    value, grad = dual(a)
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=a.shape))
        eps = 1e-4
        fd = (dual(a + eps * v)[0] - dual(a - eps * v)[0]) / (2 * eps)
        assert float(fd) == pytest.approx(float(jnp.sum(grad * v)), rel=1e-7, abs=1e-9)
    sol = mfcx.PrimalDual(primal=best, outer=mfcx.Reuse(), max_outer=1).solve(problem, np.asarray(x0), a0=np.asarray(a))
    assert sol.history[0]["lagrangian"] == pytest.approx(float(value), rel=1e-12)
