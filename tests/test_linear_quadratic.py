"""Primal-dual against the exact optimum of a linear-quadratic problem (independent linear solve).

Linear dynamics (double integrator), quadratic costs and an affine feature map zeta(x) = A x + b with an SPD
K_r, and the kernel K(x, y) = zeta(x)^T K_r zeta(y), so the expansion is exact and the whole objective
J(theta) is a convex quadratic in the N x n x q controls. Its minimiser solves H theta = -g(0), with H and
g(0) from autodiff of the coupled objective: a computation that shares nothing with the primal-dual loop.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx

N, STEPS, R = 4, 8, 4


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


def _exact_optimum(problem: mfcx.Problem, x0: np.ndarray) -> np.ndarray:
    x = jnp.asarray(x0)
    shape = (N, STEPS, problem.dynamics.control_dim)
    f = lambda flat: mfcx.coupled_objective(problem, x, flat.reshape(shape), "exact")  # noqa: E731
    zero = jnp.zeros(int(np.prod(shape)))
    g0 = jax.grad(f)(zero)
    H = jax.hessian(f)(zero)
    return np.asarray(jnp.linalg.solve(H, -g0)).reshape(shape)


def test_expansion_is_exact_for_the_lq_kernel():
    problem = _lq_problem()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(N, 3)))
    exact = mfcx.exact_interaction(problem.kernel, x)
    expanded = mfcx.expanded_interaction(problem.expansion, x)
    assert float(jnp.abs(exact - expanded)) <= 1e-12 * float(jnp.abs(exact))


def test_primal_dual_matches_linear_solve():
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=1)
    theta_star = _exact_optimum(problem, x0)
    solver = mfcx.PrimalDual(solver=mfcx.LBFGS(iterations=60), gamma=50.0, tol=1e-6, max_outer=400, chunk=3)
    sol = solver.solve(problem, x0)
    assert sol.converged, sol.history[-1]
    rel = np.linalg.norm(sol.theta - theta_star) / np.linalg.norm(theta_star)
    assert rel <= 1e-6, rel
    # the returned a is the fixed point K_r c of the returned controls
    states = np.asarray(jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(jnp.asarray(x0), jnp.asarray(sol.theta)))
    c = np.mean(np.asarray(jax.vmap(jax.vmap(problem.expansion.features))(jnp.asarray(states[:, 1:, :3]))), axis=0)
    np.testing.assert_allclose(sol.a, c @ np.asarray(problem.expansion.K_r), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(
    "chunk", [pytest.param(1, marks=pytest.mark.slow), 3, pytest.param(16, marks=pytest.mark.slow)]
)
def test_agent_layout_does_not_change_the_solution(chunk):
    """Chunking and sharding the agent axis change nothing but reduction order (agents are independent given a).

    One outer iteration agrees to round-off. Later iterates may drift apart by more, because a line search
    that fails at the round-off level resets that agent's curvature memory, but both layouts reach the same
    optimum.
    """
    problem = _lq_problem()
    x0 = problem.initial.sample(N, seed=2)
    ref = mfcx.PrimalDual(solver=mfcx.LBFGS(iterations=10), max_outer=1, chunk=N).solve(problem, x0)
    sol = mfcx.PrimalDual(solver=mfcx.LBFGS(iterations=10), max_outer=1, chunk=chunk).solve(problem, x0)
    np.testing.assert_allclose(sol.theta, ref.theta, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(sol.a, ref.a, rtol=1e-8, atol=1e-9)
    solver = mfcx.PrimalDual(solver=mfcx.LBFGS(iterations=30), gamma=50.0, tol=1e-6, max_outer=400, chunk=chunk)
    full = solver.solve(problem, x0)
    theta_star = _exact_optimum(problem, x0)
    assert full.converged
    assert np.linalg.norm(full.theta - theta_star) <= 1e-6 * np.linalg.norm(theta_star)
