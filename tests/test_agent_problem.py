"""The per-agent problem object: its stages add up to the agent's objective (issue 14, item 1).

The truth is :func:`mfcx.agent_cost`, written independently as one rollout and vectorised cost sums: the stage
decomposition must give the same value, the same gradient and the same trajectory, for both presets (the
double integrator with its obstacle state cost), Euler and RK4, and batched over agents with vmap.
"""

import itertools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx


def _problem(name: str, scheme: str) -> mfcx.Problem:
    cfg = mfcx.preset(name)
    cfg = replace(cfg, problem=replace(cfg.problem, n=7, scheme=scheme))
    return mfcx.build_problem(cfg)


@pytest.mark.parametrize("scheme", ["euler", "rk4"])
@pytest.mark.parametrize("name", ["quadrotor", "double-integrator"])
def test_stages_add_up_to_the_agent_cost(name, scheme):
    problem = _problem(name, scheme)
    rng = np.random.default_rng(1)
    x0 = jnp.asarray(problem.initial.sample(3, seed=2))
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 50)
    theta = jnp.asarray(rng.normal(size=(3, problem.n, problem.dynamics.control_dim)))
    if name == "quadrotor":
        theta = theta + jnp.asarray([9.81, 0, 0, 0])

    @jax.jit
    def stagewise(x0, theta, a):  # a batch of agents: vmap over x0, a shared
        agents = jax.vmap(lambda x: mfcx.AgentProblem(problem, x, a))(x0)
        value, grad = jax.vmap(lambda ag, th: jax.value_and_grad(ag.objective)(th))(agents, theta)
        return value, grad, jax.vmap(lambda ag, th: ag.rollout(th))(agents, theta)

    @jax.jit
    def reference(x0, theta, a):
        value, grad = jax.vmap(jax.value_and_grad(lambda th, x: mfcx.agent_cost(problem, x, th, a)))(theta, x0)
        return value, grad, jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(x0, theta)

    (got, g, z), (want, g_ref, z_ref) = stagewise(x0, theta, a), reference(x0, theta, a)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(z), np.asarray(z_ref), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-10, atol=1e-10)
    if name == "double-integrator":  # the obstacle term is really in the stages
        assert float(jnp.abs(mfcx.private_cost(problem, x0[0], theta[0]))) > 0


def test_stage_zero_has_no_state_term_and_the_terminal_holds_step_n():
    """Stage 0 is only the running cost (z_0 is given); the terminal cost holds G and step n's state terms."""
    problem = _problem("double-integrator", "euler")
    x0 = jnp.asarray(problem.initial.sample(1, seed=0)[0])
    a = jnp.asarray(np.random.default_rng(3).normal(size=(problem.n, problem.r)))
    agent = mfcx.AgentProblem(problem, x0, a)
    u = jnp.asarray([0.3, -0.2, 1.0])
    h = problem.grid.h
    assert float(agent.stage_cost(x0, u, 0)) == pytest.approx(h * float(problem.running_cost(0.0, x0, u)), rel=1e-14)
    z = x0 + 0.1
    n = problem.n
    feats = problem.expansion.zeta(z[:3], n)
    want = float(problem.terminal_cost(z) + h * problem.state_cost(n * h, z) + h * jnp.dot(a[n - 1], feats))
    assert float(agent.terminal_cost(z)) == pytest.approx(want, rel=1e-13)


@pytest.mark.parametrize("solver", [mfcx.LBFGS(steps=(1.0, 0.3), tol=0.1), mfcx.ZoomLBFGS(linesearch_steps=7)])
def test_primal_describe_lists_every_field(solver):
    """describe() is generated from the fields: every setting reaches the checkpoint's settings fingerprint."""
    import dataclasses

    desc = solver.describe()
    names = [f.name for f in dataclasses.fields(solver)]
    assert desc["type"] == type(solver).__name__ and set(desc) == {"type", *names}
    changed = dataclasses.replace(solver, iterations=solver.iterations + 1)
    assert changed.describe() != desc


PRIMAL_SOLVERS = [mfcx.LBFGS(iterations=4, memory=3), mfcx.ZoomLBFGS(iterations=4, memory=3)]


@pytest.mark.parametrize("solver", PRIMAL_SOLVERS, ids=lambda s: type(s).__name__)
def test_primal_protocol_init_and_step(solver):
    """One entry point carrying its state: minimise is one step from init; steps chained with their state go on
    decreasing a strictly convex quadratic, and end at its minimiser (a linear solve, numpy)."""
    rng = np.random.default_rng(4)
    M = rng.normal(size=(6, 6))
    A, b = M @ M.T + 6 * np.eye(6), rng.normal(size=6)
    fun = lambda x: 0.5 * x @ jnp.asarray(A) @ x - jnp.asarray(b) @ x  # noqa: E731
    x0 = jnp.zeros(6)
    step = jax.jit(solver.step, static_argnums=0)  # the state is a pytree: it goes in and out of jit
    x1, state = step(fun, x0, solver.init(x0))
    np.testing.assert_array_equal(np.asarray(x1), np.asarray(jax.jit(solver.minimise, static_argnums=0)(fun, x0)))
    values = [float(fun(x0)), float(fun(x1))]
    x = x1
    for _ in range(5):
        x, state = step(fun, x, state)
        values.append(float(fun(x)))
    assert all(later <= earlier + 1e-12 for earlier, later in itertools.pairwise(values)), values
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)
