"""The primal stopping rule: the paper's norm of the agent-AVERAGED gradient against every agent's own.

The averaged criterion ``||grad_theta||/N`` of N agents each at gradient norm g is ``g / sqrt(N)``: a larger swarm
is stopped earlier. The ``"agents"`` rule (the default of a reuse) asks every agent (or a share ``quantile`` of
them) to be below ``tol`` on its own gradient. Truth: each agent's gradient recomputed outside the solver by
``jax.grad`` of its decoupled objective (:func:`mfcx._agent.agent_cost`) at the returned controls.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from mfcx._agent import agent_cost
from mfcx._config import from_dict
from mfcx._pipeline import build_problem, solver_for
from mfcx._presets import PRESETS, with_agents
from mfcx._primal_dual import AGENT_STOP
from mfcx.primal._protocol import HINT_MARGIN

N_AGENTS = 16
TOL = 0.5  # the paper's
MF_AGENTS, MF_SEED = 100, 3  # the mean-field pair's test (quad-100 of benchmarks/outer.py)


@pytest.fixture(scope="module")
def swarm():
    problem = build_problem(with_agents(PRESETS["quadrotor"], N_AGENTS, seed=5))
    x0 = np.asarray(problem.initial.sample(N_AGENTS, 5))
    # the prices of a short primal-dual solve: what a reuse is given
    a = mfcx.PrimalDual(max_outer=3).solve(problem, x0).a
    return problem, x0, a


def _agent_gradient_norms(problem, x0, theta, a) -> np.ndarray:
    grad = jax.vmap(jax.grad(lambda x, t: agent_cost(problem, x, t, jnp.asarray(a)), argnums=1))
    return np.linalg.norm(np.asarray(grad(jnp.asarray(x0), jnp.asarray(theta))).reshape(len(x0), -1), axis=1)


def _reuse(stop: str, quantile: float = 1.0, max_outer: int = 80):
    # the default primal solver (L-BFGS, 20 iterations a pass)
    return mfcx.PrimalDual(outer=mfcx.Reuse(), tol=TOL, max_outer=max_outer, stop=stop, quantile=quantile)


def test_the_averaged_criterion_stops_with_agents_above_tol_and_the_agents_rule_does_not(swarm):
    problem, x0, a = swarm
    tol = TOL
    averaged = _reuse("averaged").solve(problem, x0, a0=a)
    agents = _reuse("agents").solve(problem, x0, a0=a)
    assert averaged.converged and agents.converged  # the stall rule (solver.stall, on) stops neither of them
    g_avg = _agent_gradient_norms(problem, x0, averaged.theta, a)
    g_all = _agent_gradient_norms(problem, x0, agents.theta, a)
    # the paper's criterion is the averaged norm: sqrt(sum g_i^2) / N, below tol while agents are far above it
    np.testing.assert_allclose(averaged.final["primal_grad_norm"], np.linalg.norm(g_avg) / N_AGENTS, rtol=1e-6)
    assert g_avg.max() > tol, g_avg.max()
    # the agents' rule: every agent's own gradient, recomputed, is below tol; it took more passes
    assert g_all.max() <= tol, g_all.max()
    assert agents.final["unconverged_agents"] == 0
    np.testing.assert_allclose(agents.final["worst_agent_grad_norm"], g_all.max(), rtol=1e-6)
    assert agents.outer_iterations > averaged.outer_iterations


def test_a_quantile_lets_that_share_of_agents_stop_the_reuse(swarm):
    problem, x0, a = swarm
    tol, q = TOL, 0.75
    allowed = int((1 - q) * N_AGENTS)
    sol = _reuse("agents", quantile=q).solve(problem, x0, a0=a)
    g = _agent_gradient_norms(problem, x0, sol.theta, a)
    assert sol.converged and np.sum(g > tol) <= allowed
    # it stopped at the first pass that met it, before every agent had converged
    counts = [r["unconverged_agents"] for r in sol.history]
    assert counts[-1] <= allowed and all(c > allowed for c in counts[:-1]), counts
    assert np.sum(g > tol) == counts[-1] > 0


# iLQR's case (15-19 s on 2 cores) by `pytest -m slow`; by default iLQR's packed blocks run in the checkpointed
# reuse of test_checkpoint (the default reuse solver past its switch to iLQR, resumed to the uninterrupted bits)
# users_xla: the packed and the full blocks are two programs; with XLA's fusions (as users compile) they give each
# moving agent the same bits; without them (the tests' flags) other last bits, which the reuse's passes amplify
# (measured: controls 22 apart after 9 passes, an agent in another basin)
@pytest.mark.users_xla
@pytest.mark.parametrize(
    ("primal", "passes"),
    [(mfcx.LBFGS(), 9), pytest.param(mfcx.ILQR(), 6, marks=pytest.mark.slow)],
    ids=["lbfgs", "ilqr"],
)
def test_a_reuse_leaves_its_stopped_agents_out_of_the_blocks_with_the_same_result(swarm, monkeypatch, primal, passes):
    """Under the agents' rule the agents within the per-agent tol are packed out of the blocks (Packed); the
    result is that of every block running every agent (stopped agents are a fixed point of the solver's step),
    history and controls. In blocks of 4 agents, so that moving agents share blocks with stopped ones."""
    problem, x0, a = swarm
    reuse = replace(_reuse("agents", max_outer=passes), primal=primal, chunk=4)
    assert reuse.agents_primal().skips_stopped
    packed = reuse.solve(problem, x0, a0=a)
    monkeypatch.setattr(type(primal), "skips_stopped", property(lambda self: False))
    assert not reuse.agents_primal().skips_stopped
    every = reuse.solve(problem, x0, a0=a)
    counts = [r["unconverged_agents"] for r in packed.history]
    assert 0 < min(counts) < N_AGENTS and len(counts) > 2, counts  # it packed some passes
    np.testing.assert_allclose(packed.theta, every.theta, rtol=1e-12, atol=1e-12)
    for ours, theirs in zip(packed.history, every.history, strict=True):
        for key in ("objective_Jr", "primal_grad_norm", "worst_agent_grad_norm", "unconverged_agents"):
            np.testing.assert_allclose(ours[key], theirs[key], rtol=1e-12, err_msg=key)


def test_a_reuse_takes_its_moving_check_from_the_measures_of_the_pass_before(swarm, monkeypatch):
    """A reuse's prices never move, so an agent's gradient measured at the end of a pass is the one its next pass
    starts from: the packed step's moving check is read from it (PrimalSolver.moving_at), and no gradient of the
    protocol's own moving check is computed (it is made to fail here). The packed result equals that of every
    block running every agent: the test above."""

    def refuse(self, fun, theta, state):
        raise AssertionError("the moving check computed a gradient of its own")

    monkeypatch.setattr(mfcx.PrimalSolver, "moving", refuse)
    problem, x0, a = swarm
    sol = _reuse("agents").solve(problem, x0, a0=a)
    assert sol.converged and sol.outer_iterations > 2
    assert _agent_gradient_norms(problem, x0, sol.theta, a).max() <= TOL


def test_moving_at_says_moving_unless_the_measured_gradient_is_inside_tol_by_the_margin():
    """Against the protocol's moving check (a gradient of its own) on a quadratic whose gradient norm is chosen:
    the same answer outside the margin; inside it (and for a non-finite measure) moving, so that round-off between
    two computations of the gradient never leaves out an agent the step would move."""
    tol = 0.45
    solver = mfcx.LBFGS(tol=tol)
    direction = jnp.ones((3, 2)) / jnp.sqrt(6.0)
    for g in (0.0, 0.1, tol * (1 - 2 * HINT_MARGIN), tol * (1 - HINT_MARGIN / 2), tol, tol * 1.01, 3.0):
        theta = g * direction  # the gradient of |theta|^2 / 2 is theta
        own = bool(solver.moving(lambda t: 0.5 * jnp.sum(t**2), theta, solver.init(theta)))
        told = bool(solver.moving_at(jnp.asarray(g**2)))
        assert told == (own or g > tol * (1 - HINT_MARGIN)), (g, own, told)
    assert bool(solver.moving_at(jnp.asarray(jnp.nan))) and bool(solver.moving_at(jnp.asarray(jnp.inf)))
    # a switch is moving where either phase is; a solver with a moving check of its own is not told
    switch = mfcx.Switch(first=mfcx.LBFGS(tol=0.1), then=mfcx.ILQR(tol=tol))
    assert bool(switch.moving_at(jnp.asarray(0.2**2))) and not bool(switch.moving_at(jnp.asarray(0.05**2)))

    class OwnCheck(mfcx.LBFGS):
        def moving(self, fun, theta, state):
            return jnp.asarray(True)

    assert OwnCheck(tol=tol).moving_at(jnp.asarray(0.0)) is None
    assert switch.in_phase(1).moving_at(jnp.asarray(0.2**2)) is not None


def test_the_config_default_is_the_averaged_rule_for_a_solve_and_the_agents_rule_for_a_reuse():
    cfg = PRESETS["quadrotor"]
    assert cfg.solver.stop == "auto"
    assert solver_for(cfg).stop == "averaged" and solver_for(cfg, reuse=True).stop == "agents"
    chosen = from_dict({"solver": {"stop": "agents", "quantile": 0.9}}, cfg)
    assert solver_for(chosen).stop == "agents" and solver_for(chosen).quantile == 0.9
    assert solver_for(from_dict({"solver": {"stop": "averaged"}}, cfg), reuse=True).stop == "averaged"
    # under the agents' rule a reuse's agents each stop inside its tol (their prices are fixed), whatever tol the
    # solver is given; a solve's never do, nor a reuse's under the averaged rule
    reuse = solver_for(cfg, reuse=True)
    assert reuse.primal.first.tol == reuse.primal.then.tol == 0.0  # the solver as configured ...
    ran = reuse.agents_primal()  # ... and as its agents run it
    assert ran.first.tol == ran.then.tol == AGENT_STOP * cfg.solver.tol and 0 < AGENT_STOP < 1
    assert replace(reuse, tol=1e-9).agents_primal().then.tol == AGENT_STOP * 1e-9
    assert reuse.settings()["primal"] == ran.describe()  # a checkpoint made without the stop is refused
    assert solver_for(cfg).agents_primal().tol == 0.0
    assert solver_for(from_dict({"solver": {"stop": "averaged"}}, cfg), reuse=True).agents_primal().first.tol == 0.0
    ilqr = solver_for(from_dict({"solver": {"primal": "ilqr"}}, cfg), reuse=True)
    assert ilqr.agents_primal().tol == AGENT_STOP * 0.5
    assert replace(ilqr, primal=mfcx.ILQR(tol=0.1)).agents_primal().tol == 0.1  # a tol of its own is kept
    # and in smaller blocks (a block of stopped agents ends its loop early), a solve in the usual ones
    assert (solver_for(cfg, reuse=True).chunk, solver_for(cfg).chunk) == (cfg.solver.reuse_chunk, cfg.solver.chunk)
    assert cfg.solver.reuse_chunk < cfg.solver.chunk


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"stop": "every"}, "solver.stop"),
        ({"quantile": 0.0}, "solver.quantile"),
        ({"quantile": 1.5}, "solver.quantile"),
        ({"stall": -1}, "solver.stall"),
        ({"stall": 2.5}, "solver.stall"),
    ],
)
def test_a_bad_stopping_rule_is_refused_by_name(table, message):
    with pytest.raises(ValueError, match=message):
        from_dict({"solver": table}, PRESETS["quadrotor"])
    with pytest.raises(ValueError, match=message):
        mfcx.PrimalDual(**{k: v for k, v in table.items()})


def test_a_reuse_whose_agents_stop_improving_stops_as_stalled_with_the_iterate_of_that_pass():
    """Double integrators on the paper's box-gated obstacles, fixed prices: agents pressed on a box face keep a
    nonzero gradient, so the agents' rule is never met. The reuse stops ("stalled") at the first pass whose record,
    compared with the one ``stall`` passes before, has no fewer agents above tol and a primal criterion less than
    1 % lower: checked on the history itself, and the controls are those of a reuse without the rule stopped at
    that pass (the same bits). A converging reuse (the quadrotors above, with the default rule on) is not stopped
    by it."""
    cfg = mfcx.preset("double-integrator")
    cfg = replace(cfg, problem=replace(cfg.problem, n=12))
    problem = build_problem(cfg)
    x0 = np.asarray(problem.initial.sample(12, 2))
    a = mfcx.PrimalDual(primal=mfcx.ILQR(), max_outer=5).solve(problem, x0).a
    reuse = mfcx.PrimalDual(primal=mfcx.ILQR(), outer=mfcx.Reuse(), stop="agents", stall=3, max_outer=100)
    sol = reuse.solve(problem, x0, a0=a)
    marks = [(h["unconverged_agents"], h["primal_grad_norm"]) for h in sol.history]

    def flat(i: int) -> bool:  # pass i + 1 against pass i + 1 - 3
        return i >= 3 and marks[i][0] >= marks[i - 3][0] and marks[i][1] >= 0.99 * marks[i - 3][1]

    assert sol.stop_reason == "stalled" and not sol.converged, sol.final
    assert sol.outer_iterations < 100 and marks[-1][0] > 0
    assert flat(len(marks) - 1) and not any(flat(i) for i in range(len(marks) - 1)), marks
    budget = replace(reuse, stall=0, max_outer=sol.outer_iterations).solve(problem, x0, a0=a)
    untimed = [[{k: v for k, v in h.items() if k != "wall_time_s"} for h in x.history] for x in (budget, sol)]
    assert budget.stop_reason == "max_outer" and untimed[0] == untimed[1]
    np.testing.assert_array_equal(budget.theta, sol.theta)
    assert "stall" in reuse.settings() and "stall" not in replace(reuse, stall=10).settings()


def _lagrangian_gradient_norm(problem, x0, theta, a) -> float:
    """The paper's primal criterion recomputed: the norm of every agent's decoupled gradient at ``a``, over N."""
    return float(np.linalg.norm(_agent_gradient_norms(problem, x0, theta, a)) / len(x0))


@pytest.mark.slow  # about 2.5 minutes (float64, 100 agents, 2 x 20 updates); the LQ test is the default run's
def test_the_mean_field_pair_is_a_saddle_point_to_tol_recomputed_and_stops_before_the_iterate():
    """``solver.finish``: "mean_field" takes the paper's iterates (the default "iterate") until it stops, stops
    where the paper's pair had not met the criteria, and the pair it returns meets the three criteria recomputed
    from scratch: ``a`` is ``K_r c`` of the returned controls (features of their rollouts), the agents' averaged
    decoupled gradient at ``a`` equals the coupled objective's gradient (autodiff of J_r over all agents: the MFC
    criterion) and is below tol. (Measured in float32 on these 100 agents: 21 updates against 64.)"""
    problem = build_problem(with_agents(PRESETS["quadrotor"], MF_AGENTS, seed=MF_SEED))
    x0 = np.asarray(problem.initial.sample(MF_AGENTS, MF_SEED))
    ours = mfcx.PrimalDual(finish="mean_field").solve(problem, x0)
    assert ours.converged and ours.final["mean_field_prices"] == 1
    k = ours.outer_iterations
    paper = mfcx.PrimalDual(finish="iterate", max_outer=k).solve(problem, x0)
    assert not paper.converged  # the paper's pair met the criteria at none of the k iterations
    # the same iterates up to the stop (the last record is the returned pair's, not the iterate's)
    drop = ("wall_time_s",)
    for mine, theirs in zip(ours.history[: k - 1], paper.history[: k - 1], strict=True):
        assert {key: v for key, v in mine.items() if key not in drop} == {
            key: v for key, v in theirs.items() if key not in drop
        }
    assert ours.final["iterate_dual_residual"] == paper.history[k - 1]["dual_residual"] >= TOL
    assert ours.history[-1]["dual_residual"] < 1e-9 and ours.history[-1]["mean_field_prices"] == 1
    # the returned pair, recomputed: a = K_r c(theta)
    states = jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(jnp.asarray(x0), jnp.asarray(ours.theta))
    steps = jnp.arange(1, problem.n + 1)
    feats = jax.vmap(lambda s: jax.vmap(problem.expansion.zeta)(s[1:, :3], steps))(states)
    c = np.mean(np.asarray(feats), axis=0)
    np.testing.assert_allclose(ours.a, c @ np.asarray(problem.expansion.K_r), rtol=1e-10, atol=1e-10)
    # primal criterion at (theta, a) = the MFC criterion = |grad J_r| (J_r is an agent average)
    primal = _lagrangian_gradient_norm(problem, x0, ours.theta, ours.a)
    grad_jr = jax.grad(lambda th: mfcx.coupled_objective(problem, jnp.asarray(x0), th, "expanded"))
    mfc = float(jnp.linalg.norm(grad_jr(jnp.asarray(ours.theta))))
    np.testing.assert_allclose(primal, mfc, rtol=1e-8)
    np.testing.assert_allclose(primal, ours.final["primal_grad_norm"], rtol=1e-8)
    assert primal < TOL
