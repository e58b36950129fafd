"""The shipped presets with their DEFAULT solver settings (neural features, the presets' alphas, n = 50), solved
in float32 as the command line does: the quadrotor converges, the double integrator is known not to.

The independent check of a converged solve: its three criteria recomputed in float64 from the returned
controls and ``a`` alone, by autodiff of the coupled objective J_r (MFC), of each agent's cost (primal) and by
a rollout of the mean features (dual), with a problem rebuilt in float64.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from mfcx._agent import agent_cost, step_features


def _solve_preset_float32(name: str, agents: int) -> tuple[mfcx.PrimalDual, mfcx.Solution]:
    cfg = mfcx.preset(name)
    assert cfg.solver.precision == "float32"
    with jax.enable_x64(False):
        problem = mfcx.build_problem(cfg)
        solver = mfcx.build_solver(cfg.solver)
        x0 = problem.initial.sample(agents, cfg.problem.seed)
        t0 = time.perf_counter()
        sol = solver.solve(problem, x0)
    print(
        f"{name}, {agents} agents, float32: {sol.stop_reason} after {sol.outer_iterations} outer iterations, "
        f"{time.perf_counter() - t0:.1f} s; final {sol.final}"
    )
    assert sol.theta.dtype == np.float32
    return solver, sol


def _criteria_float64(name: str, sol: mfcx.Solution) -> dict[str, float]:
    """The primal, dual and MFC criteria of (theta, a) in float64 (PROBLEMS.md, "Stopping")."""
    problem = mfcx.build_problem(mfcx.preset(name))
    x0, theta, a = jnp.asarray(sol.x0), jnp.asarray(sol.theta, jnp.float64), jnp.asarray(sol.a, jnp.float64)
    n_agents = x0.shape[0]
    j_r = jax.jit(jax.value_and_grad(lambda th: mfcx.coupled_objective(problem, x0, th, "expanded")))
    objective, g_mfc = j_r(theta)
    per_agent = jax.jit(jax.vmap(jax.grad(lambda th, x: agent_cost(problem, x, th, a))))(theta, x0)
    states = jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(x0, theta)
    c = jnp.mean(jax.vmap(lambda z: step_features(problem, z))(states), axis=0)  # (n, r), centred features
    return {
        "primal_grad_norm": float(jnp.linalg.norm(per_agent)) / n_agents,
        "dual_residual": float(mfcx.dual_residual(a, c, problem.expansion.K_r)),
        "mfc_grad_norm": float(jnp.linalg.norm(g_mfc)),
        "objective_Jr": float(objective),
    }


@pytest.mark.slow  # 45 s on 2 busy cores (float32)
def test_quadrotor_preset_converges_with_its_default_settings():
    """The paper's quadrotor problem with the shipped solver settings, 200 agents (measured: the default loop's
    Anderson stage stalls and its descent stage converges at update 35; with 0.1.0's plain step, 43 updates)."""
    solver, sol = _solve_preset_float32("quadrotor", 200)
    assert sol.converged and sol.stop_reason == "tolerance", sol.final
    ours = _criteria_float64("quadrotor", sol)
    print("float64 recomputation:", ours)
    # the float32 loop's own values against float64, measured relative differences: primal 1.4e-4 and MFC 1.2e-4
    # (float32 gradients), objective 2e-7; the dual residual ||a - K_r c|| is a difference of nearly equal (n, r)
    # arrays of size ~1e2, so its float32 round-off is absolute: 9e-6 measured (4e-5 of a residual of 0.24)
    rel = {"primal_grad_norm": 5e-3, "mfc_grad_norm": 5e-3, "dual_residual": 2e-6, "objective_Jr": 1e-6}
    for key, tol in rel.items():
        absolute = 1e-4 if key == "dual_residual" else 0.0
        assert ours[key] == pytest.approx(sol.final[key], rel=tol, abs=absolute), key
    for key in ("primal_grad_norm", "dual_residual", "mfc_grad_norm"):
        assert ours[key] < solver.tol, (key, ours[key])


@pytest.mark.slow  # 28 s on 2 cores: 200 dual updates of 5 iLQR iterations (the paper's L-BFGS + GD: 5.5-7 min)
@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="issues 9 and 10: the double-integrator preset with its default solver settings does not converge. "
    "Measured with the paper's plain dual step and L-BFGS + GD budget, 10 agents: the primal criterion stalls "
    "between 125 and 145 from the 10th to the 200th dual update, the dual residual between 13 and 120; it still "
    "fails with the Anderson-accelerated default loop, and with the preset's iLQR (primal 44.6, dual 3.3 after "
    "200 updates). Agents whose best path runs along a box face of the paper's indicator-gated obstacles sit on a "
    "jump of their cost, where the gradient cannot vanish (README, known limits)",
)
def test_double_integrator_preset_converges_with_its_default_settings():
    solver, sol = _solve_preset_float32("double-integrator", 10)
    assert sol.converged, sol.final
    ours = _criteria_float64("double-integrator", sol)
    for key in ("primal_grad_norm", "dual_residual", "mfc_grad_norm"):
        assert ours[key] < solver.tol, (key, ours[key])


@pytest.mark.slow  # about 1 minute on 2 cores: 200 dual updates of iLQR, then 5,000 coupled L-BFGS iterations
def test_ten_double_integrators_end_within_five_percent_of_the_coupled_exact_solve():
    """Issue 9's small-swarm target for the double integrator: the preset with its DEFAULT settings (iLQR, the
    error target), as the command line runs it (float32), 10 agents. It does not meet the gradient criteria (the
    box faces, the strict expected failure above), but the exact J of what it returns is within 5 % of the coupled
    exact-kernel L-BFGS solve's from the same start (the issue measured 23 % above with the paper's fixed step).
    Measured here: 24,481.0 against 24,542.8 (0.25 % below); the command lines (`mfcx solve` / `mfcx coupled --form
    exact`): 24,498.7 against 24,347.4 (0.6 % above; the paper's L-BFGS budget 25,171.8, 3.4 %), and with the smooth
    obstacles 24,774.5 against 23,904.1 (3.6 %; the paper's L-BFGS budget 5.3 %)."""
    cfg = mfcx.preset("double-integrator")
    with jax.enable_x64(False):
        problem = mfcx.build_problem(cfg)
        x0 = problem.initial.sample(10, cfg.problem.seed)
        _, sol, _ = mfcx.solve_with_target(mfcx.build_solver(cfg.solver), problem, x0, cfg.expansion)
        coupled = mfcx.Coupled(form="exact").solve(problem, x0)
        J_pd = float(mfcx.exact_objective(problem, x0, sol.theta))
        J_c = float(mfcx.exact_objective(problem, x0, coupled.theta))
    print(f"primal-dual {sol.stop_reason} after {sol.outer_iterations}: exact J {J_pd:.1f}; coupled {J_c:.1f}")
    assert J_pd <= 1.05 * J_c, (J_pd, J_c)
