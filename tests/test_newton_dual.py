"""The dual Newton step (mfcx.NewtonDual) against independent truth.

- One agent's curvature pass (``J H^-1 J^T v`` as a feature summand) equals the dense product of its features'
  Jacobian (``jax.jacfwd``), the dense matrix of its L-BFGS inverse-Hessian model and the Jacobian's transpose.
- That model is the one the agent's next L-BFGS direction uses: ``-H^-1 g``.
- The step's share adapts as documented, and a missing or non-finite direction falls back to the proximal step.
- A primal solver without a curvature model is refused before any work, naming the setting.
(The linear-quadratic optimum and the bit-exact resume run it through tests/catalogue.py.)
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from helpers import synthetic_measures
from mfcx._agent import AgentProblem, curvature_summand, positions, rollout
from mfcx._config import SolverConfig
from mfcx._presets import PRESETS, build_problem, build_solver, with_agents
from mfcx.outer._newton import conjugate_gradients
from mfcx.primal._lbfgs import _direction


def _small_quadrotors(n_agents: int = 3, steps: int = 6):
    cfg = with_agents(PRESETS["quadrotor"], n_agents, 0)
    cfg = dataclasses.replace(cfg, problem=dataclasses.replace(cfg.problem, n=steps))
    problem = build_problem(cfg)
    return problem, jnp.asarray(problem.initial.sample(n_agents, 0))


SOLVER = mfcx.LBFGS(iterations=6)


def _agent_after_lbfgs(problem, x, a):
    theta0 = jnp.broadcast_to(jnp.asarray([9.81, 0.0, 0.0, 0.0]), (problem.n, 4))
    theta, mem = jax.jit(lambda x, a: SOLVER.step(AgentProblem(problem, x, a), theta0, SOLVER.init(theta0)))(x, a)
    return SOLVER, theta, mem


def test_the_curvature_pass_is_the_dense_product_of_the_jacobians_and_the_model():
    problem, x0 = _small_quadrotors()
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)))
    v = jnp.asarray(rng.normal(size=(problem.n, problem.r)))

    @jax.jit
    def curvature_pass(x, th, mem, v):
        return curvature_summand(problem, x, th, v, lambda g: SOLVER.inverse_hessian(mem, g))

    @jax.jit
    def dense(x, th, mem):  # the features' Jacobian (n r, n q) and the model's matrix, column by column
        def feats(t):
            return problem.expansion.zeta_along(positions(problem, rollout(problem, x, t)[1:]))

        J = jax.jacfwd(feats)(th).reshape(problem.n * problem.r, -1)
        Hinv = jax.vmap(lambda e: SOLVER.inverse_hessian(mem, e.reshape(th.shape)).ravel())(jnp.eye(th.size))
        return J, Hinv  # Hinv's row j: H^-1 e_j

    for x in x0:
        _, theta, mem = _agent_after_lbfgs(problem, x, a)
        assert int(mem.k) >= 3  # the model holds pairs, not only its first scaling
        got = np.asarray(problem.expansion.feature_sum(curvature_pass(x, theta, mem, v), 0))
        J, Hinv = (np.asarray(m) for m in dense(x, theta, mem))
        want = (J @ Hinv.T @ J.T @ np.asarray(v).ravel()).reshape(problem.n, problem.r)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        np.testing.assert_allclose(Hinv, Hinv.T, rtol=1e-8, atol=1e-10 * np.abs(Hinv).max())  # a BFGS model
        assert np.linalg.eigvalsh(0.5 * (Hinv + Hinv.T))[0] > 0


def test_the_model_is_the_one_the_next_lbfgs_direction_uses():
    problem, x0 = _small_quadrotors(1)
    a = jnp.asarray(np.random.default_rng(1).normal(size=(problem.n, problem.r)))
    solver, theta, mem = _agent_after_lbfgs(problem, x0[0], a)
    g = jax.grad(AgentProblem(problem, x0[0], a))(theta)
    d, _, _ = _direction(g.reshape(-1), *mem, solver.memory, 1.0)
    np.testing.assert_allclose(np.asarray(d), -np.asarray(solver.inverse_hessian(mem, g)).ravel(), rtol=1e-12)


def test_conjugate_gradients_solve_a_positive_definite_system():
    rng = np.random.default_rng(2)
    B = rng.normal(size=(12, 12))
    A = jnp.asarray(B @ B.T + 12 * np.eye(12))
    b = jnp.asarray(rng.normal(size=(3, 4)))
    d = conjugate_gradients(lambda p: (A @ p.ravel()).reshape(3, 4), b, 12)
    np.testing.assert_allclose(np.asarray(A @ d.ravel()), np.asarray(b).ravel(), rtol=1e-8, atol=1e-10)
    assert float(jnp.abs(conjugate_gradients(lambda p: p, jnp.zeros((2, 2)), 5)).max()) == 0.0  # b = 0: no step


def _measures(problem, dual: float, newton=None) -> mfcx.outer.Measures:
    return synthetic_measures(problem, dual=dual, c=jnp.ones((problem.n, problem.r)), newton=newton)


def test_the_share_adapts_to_what_the_last_step_did():
    problem, _ = _small_quadrotors(1)
    loop = mfcx.NewtonDual(damping=0.5, grow=1.5, min_damping=0.1)
    a0 = jnp.zeros((problem.n, problem.r))
    d = jnp.full((problem.n, problem.r), 2.0)
    s = loop.init(problem, a0)
    s = loop.step(problem, s, _measures(problem, 100.0, d))  # the first: no step before it to judge
    assert float(s.damping) == 0.5 and float(s.last) == 100.0
    np.testing.assert_allclose(np.asarray(s.a), 1.0)  # half the direction
    s = loop.step(problem, s, _measures(problem, 70.0, d))  # above (1 - 0.5 / 2) 100 = 75? no: 70 < 75, went well
    assert float(s.damping) == 0.75
    s = loop.step(problem, s, _measures(problem, 65.0, d))  # fell, but not halfway to (1 - 0.75) 70: kept
    assert float(s.damping) == 0.75
    s = loop.step(problem, s, _measures(problem, 80.0, d))  # rose: halved
    assert float(s.damping) == 0.375
    for _ in range(5):
        s = loop.step(problem, s, _measures(problem, 10.0 * float(s.last), d))
    assert float(s.damping) == 0.1  # never below min_damping
    for dual in (1.0, 0.1, 0.01, 0.001, 1e-4, 1e-5):
        s = loop.step(problem, s, _measures(problem, dual, d))
    assert float(s.damping) == 1.0  # never above a full step
    before = s.a
    K_r = problem.expansion.K_r
    want = mfcx._dual.dual_update(before, jnp.ones_like(before), K_r, problem.grid.h * loop.gamma)
    for direction in (None, jnp.full_like(d, jnp.nan)):
        out = loop.step(problem, s, _measures(problem, 1e-6, direction))
        np.testing.assert_allclose(np.asarray(out.a), np.asarray(want))  # the proximal step


def test_a_primal_solver_without_a_curvature_model_is_refused_before_any_work():
    problem, x0 = _small_quadrotors(2)
    for outer in (mfcx.NewtonDual(), mfcx.Fallback(first=mfcx.NewtonDual())):
        solver = mfcx.PrimalDual(primal=mfcx.ILQR(iterations=2), outer=outer, max_outer=2)
        with pytest.raises(ValueError, match=re.escape('solver.primal = "lbfgs"')):
            solver.solve(problem, np.asarray(x0), callback=lambda *_: pytest.fail("an update ran"))


def test_the_config_builds_the_loop_and_checks_its_table():
    loop = build_solver(SolverConfig(outer="newton", newton=dataclasses.replace(SolverConfig().newton, cg=7))).outer
    assert isinstance(loop, mfcx.NewtonDual) and loop.cg == 7 and loop.damping == 0.5
    with pytest.raises(ValueError, match=r"solver\.newton\.damping"):
        dataclasses.replace(SolverConfig().newton, damping=1.5)
    with pytest.raises(ValueError, match=r"solver\.newton\.cg"):
        dataclasses.replace(SolverConfig().newton, cg=0)
