"""The descent loop (mfcx.ProximalJacobi) and the default loop (mfcx.Fallback) against independent truth.

- The proximal-Jacobi bound is checked against J_r computed by the coupled objective (the N x N pair sum of
  ``mfcx.coupled_objective``, which shares nothing with the per-agent costs): the bound holds, is exact at the
  anchor, and its gap is the variance of the agents' feature changes, to round-off.
- With weight 1 the loop never increases J_r (the history, and its last value recomputed by the coupled
  objective).
- The fallback's iterates after its switch are those of the loop it switches to, started afresh (bit for bit).
- The small-swarm target: 20 quadrotors in float64 with the default solver, within 1 % of the coupled exact-kernel
  optimum from the same start.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from helpers import synthetic_measures
from mfcx._agent import agent_cost, rollout, step_anchors, step_features
from mfcx._pipeline import summarise
from mfcx._presets import PRESETS, build_problem, with_agents


def _quadrotors(
    n_agents: int, seed: int = 0, steps: int | None = None, features: str | None = None
) -> tuple[mfcx.Problem, np.ndarray]:
    cfg = with_agents(PRESETS["quadrotor"], n_agents, seed)
    if steps is not None:
        cfg = dataclasses.replace(cfg, problem=dataclasses.replace(cfg.problem, n=steps))
    if features is not None:
        cfg = dataclasses.replace(cfg, features=dataclasses.replace(cfg.features, type=features))
    problem = build_problem(cfg)
    return problem, np.asarray(problem.initial.sample(n_agents, seed))


@pytest.mark.parametrize("features, metric", [("neural", "features"), ("nystrom", "features"), ("nystrom", "kernel")])
def test_the_agents_proximal_costs_majorise_j_r(features, metric):
    """J_r(theta) <= J_r(theta0) + mean_i [A_i(theta_i) - A_i(theta0_i)], A_i the agent's cost at the prices
    K_r c(theta0) with the proximal term at theta0. The gap is (h/2) times mean_i sum_k d_ik - sum_k ||mean_i
    (zeta_ik - zeta^0_ik)||^2_{K_r}, exactly: Jensen's inequality. With the features' metric, d_ik is the K_r norm
    of the agent's feature change (the gap is their variance; measured: agreement to 2e-15 relative); with the
    kernel's (Nystrom features, K_r = I, a projection of the kernel's feature map) it is the kernel's own squared
    distance 2 (alpha - K(x_ik, x^0_ik)), computed here in closed form, and it bounds the feature change's."""
    problem, x0 = _quadrotors(6, features=features)
    h = problem.grid.h
    K_r = np.asarray(problem.expansion.K_r)
    rng = np.random.default_rng(0)
    theta0 = jnp.asarray(np.array([9.81, 0, 0, 0]) + 0.5 * rng.normal(size=(6, problem.n, 4)))
    x = jnp.asarray(x0)
    states0 = jax.vmap(lambda xx, th: rollout(problem, xx, th))(x, theta0)
    feats0 = jax.vmap(lambda z: step_features(problem, z))(states0)
    by_kernel = metric == "kernel"
    anchors = jax.vmap(lambda z: step_anchors(problem, z, by_kernel))(states0)
    a = jnp.mean(feats0, axis=0) @ K_r
    J_r = jax.jit(lambda th: mfcx.coupled_objective(problem, x, th, "expanded"))
    A = jax.jit(jax.vmap(lambda xx, th, anchor: agent_cost(problem, xx, th, a, anchor, 1.0, by_kernel)))
    kernel = problem.kernel
    for scale in (0.01, 0.3, 2.0):
        theta = theta0 + scale * jnp.asarray(rng.normal(size=theta0.shape))
        bound = float(J_r(theta0)) + float(jnp.mean(A(x, theta, anchors) - A(x, theta0, anchors)))
        exact = float(J_r(theta))
        states = jax.vmap(lambda xx, th: rollout(problem, xx, th))(x, theta)
        d = jax.vmap(lambda z: step_features(problem, z))(states) - feats0  # (N, n, r)
        feature_d = np.asarray(jnp.sum(d * (d @ K_r), axis=-1))  # (N, n)
        if not by_kernel:
            per_agent = feature_d
        else:
            dx = np.asarray(states[:, 1:, :3] - states0[:, 1:, :3])
            per_agent = 2 * kernel.alpha * (1 - np.exp(-np.sum(dx**2, axis=-1) / (2 * kernel.sigma**2)))
            assert np.all(per_agent >= feature_d - 1e-9 * kernel.alpha)
        mean_d = jnp.mean(d, axis=0)
        gap = float(np.mean(np.sum(per_agent, axis=1)) - jnp.sum(mean_d * (mean_d @ K_r)))
        assert gap > 0 and bound >= exact
        np.testing.assert_allclose(bound - exact, 0.5 * h * gap, rtol=1e-8, atol=1e-9 * abs(exact))


def test_weight_one_never_increases_j_r():
    """ProximalJacobi with the fixed weight 1 (the majorisation bound) on 5 quadrotors with the paper's features:
    J_r falls at every update (up to the line search's round-off allowance) and the last recorded J_r is the
    coupled objective of the returned controls."""
    problem, x0 = _quadrotors(5, seed=1, steps=20)
    solver = mfcx.PrimalDual(
        primal=mfcx.LBFGS(iterations=5), outer=mfcx.ProximalJacobi(shrink=1.0), tol=1e-300, max_outer=12
    )
    sol = solver.solve(problem, x0)
    jr = np.array([r["objective_Jr"] for r in sol.history])
    assert len(jr) == 12 and jr[-1] < 0.5 * jr[0]
    assert np.all(np.diff(jr) <= 1e-12 * np.abs(jr[1:])), np.diff(jr)
    assert {r["anchor_weight"] for r in sol.history} == {1.0}
    recomputed = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(sol.theta), "expanded"))
    np.testing.assert_allclose(jr[-1], recomputed, rtol=1e-12)


def test_fallback_after_its_switch_is_the_second_loop_from_the_start():
    """A fallback that switches after 3 updates (every update counts as no progress) then runs exactly the
    iterates of ProximalJacobi started afresh: the same bits, in the same order."""
    problem, x0 = _quadrotors(4, seed=2, steps=10)
    base = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-300, max_outer=11)
    fallback = dataclasses.replace(base, outer=mfcx.Fallback(patience=3, progress=1e-9)).solve(problem, x0)
    alone = dataclasses.replace(base, outer=mfcx.ProximalJacobi(), max_outer=7).solve(problem, x0)
    stages = [r["outer_stage"] for r in fallback.history]
    assert stages == [1] * 4 + [2] * 7
    assert [r["anchor_weight"] for r in fallback.history[:4]] == [0.0] * 4
    after = [
        {k: v for k, v in r.items() if k not in ("iteration", "wall_time_s", "outer_stage")}
        for r in fallback.history[4:]
    ]
    ref = [{k: v for k, v in r.items() if k not in ("iteration", "wall_time_s", "outer_stage")} for r in alone.history]
    assert after == ref
    np.testing.assert_array_equal(fallback.theta, alone.theta)
    np.testing.assert_array_equal(fallback.a, alone.a)


def test_fallback_without_restart_continues_from_the_current_iterate():
    """``restart=False``: the second loop starts from the current controls, with the prices K_r c and the anchors
    of the iterate the switch measured, and its first weight is 1: the majorisation bound, so J_r cannot rise
    across the switch (it can with the restart, which goes back to the start controls)."""
    problem, x0 = _quadrotors(4, seed=2, steps=10)
    base = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-300, max_outer=6)
    on = dataclasses.replace(base, outer=mfcx.Fallback(patience=3, progress=1e-9)).solve(problem, x0)
    off = dataclasses.replace(base, outer=mfcx.Fallback(patience=3, progress=1e-9, restart=False)).solve(problem, x0)
    jr_on = [r["objective_Jr"] for r in on.history]
    jr_off = [r["objective_Jr"] for r in off.history]
    assert jr_on[:4] == jr_off[:4]  # the same first stage
    assert [r["outer_stage"] for r in off.history] == [1] * 4 + [2] * 2
    assert off.history[4]["anchor_weight"] == 1.0
    assert jr_off[4] <= jr_off[3] * (1 + 1e-12)
    assert jr_on[4] != jr_off[4]


@pytest.mark.parametrize("name", ["weight", "shrink", "grow", "restart", "min_weight"])
def test_jacobi_settings_are_checked(name):
    bad = {"weight": 0.0, "shrink": 1.5, "grow": 0.5, "restart": 0.9, "min_weight": -1.0}[name]
    with pytest.raises(ValueError, match=rf"outer\.{name}"):
        mfcx.ProximalJacobi(**{name: bad})


def test_fallback_refuses_a_loop_that_does_not_move_the_prices():
    with pytest.raises(ValueError, match=r"outer\.then"):
        mfcx.Fallback(then=mfcx.Reuse())
    with pytest.raises(ValueError, match=r"outer\.patience"):
        mfcx.Fallback(patience=0)


@pytest.mark.slow  # about 1-3 minutes (float64, up to 200 outer iterations): `pytest -m slow` runs it
def test_twenty_quadrotors_reach_the_coupled_optimum_with_the_defaults():
    """The issue's small-swarm target, float64, with the default solver, budget and expansion target: the
    primal-dual solve converges and its exact J (the exact kernel, no expansion) is within 1 % of the coupled
    exact-kernel L-BFGS solve from the same start. Measured (this release): stages of 10, 50 and 88 updates (148
    of the 200), exact J 0.37 % BELOW the coupled solve's (its L-BFGS stops in a worse local minimum); earlier
    releases needed a budget of 400 here (stages of 25, 75 and 17; of 25, 25 and 104)."""
    problem, x0 = _quadrotors(20)
    problem, sol, report = mfcx.solve_with_target(mfcx.PrimalDual(), problem, x0)
    assert sol.converged, sol.final
    coupled = mfcx.Coupled(form="exact").solve(problem, x0)
    assert coupled.converged
    J_pd = mfcx.exact_objective(problem, x0, sol.theta)
    J_c = mfcx.exact_objective(problem, x0, coupled.theta)
    assert J_pd <= 1.01 * J_c, (J_pd, J_c, report)


def test_an_unconverged_solve_returns_its_best_iterate():
    """Out of budget, the primal-dual returns the iterate with the lowest J_r: the plain step with a too large
    gamma makes J_r go up and down (measured with the paper's network: the lowest at update 3 of 10). The returned controls are that
    iterate's: the same bits as a solve stopped there, and their J_r recomputed by the coupled objective is the
    lowest recorded."""
    problem, x0 = _quadrotors(6, seed=4, steps=10, features="neural")  # the situation measured with the network
    solver = mfcx.PrimalDual(  # 10 curvature pairs, as measured (with the default 20 the last update is the lowest)
        primal=mfcx.LBFGS(iterations=20, memory=10),
        outer=mfcx.ProximalDual(gamma=1000.0),
        tol=1e-300,
        max_outer=10,
    )
    sol = solver.solve(problem, x0)
    jr = [r["objective_Jr"] for r in sol.history]
    best = int(np.argmin(jr)) + 1
    assert sol.stop_reason == "max_outer" and len(jr) == 10 and best < 10, jr
    assert sol.final["best_iteration"] == best and sol.final["objective_Jr"] == min(jr)
    recomputed = float(mfcx.coupled_objective(problem, jnp.asarray(x0), jnp.asarray(sol.theta), "expanded"))
    np.testing.assert_allclose(recomputed, min(jr), rtol=1e-12)
    stopped = dataclasses.replace(solver, max_outer=best).solve(problem, x0)
    np.testing.assert_array_equal(sol.theta, stopped.theta)
    # the prices are those the best iterate answered (a stopped solve returns the next ones: K_r c moved on)
    assert "best_iteration" not in stopped.final
    # summary.json: the returned iterate's criteria and number, and the whole run's time (it was the best's)
    summary = summarise(problem, sol, exact=False)
    assert summary["best_iteration"] == best and summary["objective_Jr"] == min(jr)
    assert summary["wall_time_s"] == sol.history[-1]["wall_time_s"] > sol.history[best - 1]["wall_time_s"]
    assert "best_iteration" not in summarise(problem, stopped, exact=False)
    # the sums over agents it returns (a streamed shard's partial sums) are those of the returned controls: the
    # best iterate's (measured again) and the last one's (its own iteration's), against each agent's own rollout
    for result in (sol, stopped):
        _assert_totals_are_the_agents_sums(problem, x0, result)


def _assert_totals_are_the_agents_sums(problem, x0, sol):
    from mfcx._agent import private_cost

    states = jax.vmap(lambda x, th: rollout(problem, x, th))(jnp.asarray(x0), jnp.asarray(sol.theta))
    feats = np.sum(jax.vmap(lambda z: step_features(problem, z))(states), axis=0)
    private = np.sum(jax.vmap(lambda x, th: private_cost(problem, x, th))(jnp.asarray(x0), jnp.asarray(sol.theta)))
    np.testing.assert_allclose(sol.totals["feats"], feats, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(sol.totals["private"], private, rtol=1e-12)
    assert sol.totals["nonfinite_agents"] == 0


@pytest.mark.slow  # an option, not a default (23 s on 2 cores)
def test_the_kernel_metric_needs_features_that_contract_the_kernel():
    """``metric = "kernel"`` with the paper's network: a clear error naming the setting, before any work; with
    Nystrom features a short solve runs, with the same first update as the features' metric (the loop's first
    stage is the dual loop, no proximal term yet) and a descent stage whose evaluations use the kernel distance."""
    problem, x0 = _quadrotors(4, seed=2, steps=10, features="neural")
    kernel_loop = mfcx.Fallback(patience=2, progress=1e-9, then=mfcx.ProximalJacobi(metric="kernel"))
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), outer=kernel_loop, tol=1e-300, max_outer=5)
    with pytest.raises(ValueError, match=r"solver\.jacobi\.metric.*NeuralFeatures"):
        solver.solve(problem, x0)
    with pytest.raises(ValueError, match=r"outer\.metric"):
        mfcx.ProximalJacobi(metric="euclid")
    problem, x0 = _quadrotors(4, seed=2, steps=10)
    by_kernel = solver.solve(problem, x0)
    by_features = dataclasses.replace(
        solver, outer=mfcx.Fallback(patience=2, progress=1e-9, then=mfcx.ProximalJacobi(metric="features"))
    ).solve(problem, x0)
    assert [r["outer_stage"] for r in by_kernel.history] == [1, 1, 1, 2, 2]
    assert by_kernel.history[:3] == [
        r | {"wall_time_s": k["wall_time_s"]}
        for r, k in zip(by_features.history[:3], by_kernel.history[:3], strict=True)
    ]
    assert by_kernel.history[3]["objective_Jr"] != by_features.history[3]["objective_Jr"]
    assert np.all(np.isfinite(by_kernel.theta))


def _measures(problem: mfcx.Problem, jr: float, dual: float) -> mfcx.outer.Measures:
    """Measures with the given J_r and dual residual (the weight rule reads nothing else but ``c``)."""
    return synthetic_measures(problem, dual=dual, jr=jr)


def test_a_dual_residual_that_grows_below_the_tolerance_is_not_a_failed_step():
    """The weight rule, case by case from its definition: after an update at which J_r fell, the weight halves
    unless the dual residual grew more than ``restart`` times AND is at least ``quiet`` (then it grows 4x, up to
    1); a rise of J_r always grows it. ``quiet`` left unset is the solve's tolerance (``settled``, which the
    default loop passes on to its descent stage); 0 counts every growth (the rule before the setting)."""
    problem, _ = _quadrotors(4, seed=2, steps=10)
    loop = mfcx.ProximalJacobi().settled(problem, 0.5)
    assert loop.quiet == 0.5 and mfcx.ProximalJacobi(quiet=0.2).settled(problem, 0.5).quiet == 0.2
    state = loop.init(problem, jnp.zeros((problem.grid.n, problem.expansion.K_r.shape[0])))
    state = state._replace(weight=jnp.asarray(0.25), last=jnp.asarray(100.0), last_dual=jnp.asarray(0.2))
    cases = [  # (quiet, J_r, dual residual) -> the next weight
        (0.5, 99.0, 0.4, 0.125),  # grew 2x, below quiet: J_r fell, so the weight halves
        (0.0, 99.0, 0.4, 1.0),  # quiet 0: the growth counts, 4 x 0.25
        (0.5, 99.0, 0.6, 1.0),  # grew 3x and above quiet: a failed step
        (0.5, 99.0, 0.22, 0.125),  # grew 1.1x only
        (0.5, 101.0, 0.1, 1.0),  # J_r rose
    ]
    for quiet, jr, dual, expected in cases:
        new = mfcx.ProximalJacobi(quiet=quiet).step(problem, state, _measures(problem, jr, dual))
        assert float(new.weight) == expected, (quiet, jr, dual, float(new.weight))
    fallback = mfcx.Fallback().settled(problem, 1e-3)
    assert fallback.then.quiet == 1e-3 and fallback.first == mfcx.Fallback().first
    assert "quiet" not in mfcx.ProximalJacobi().describe() and mfcx.ProximalJacobi(quiet=0.1).describe()["quiet"] == 0.1
    with pytest.raises(ValueError, match=r"outer\.quiet"):
        mfcx.ProximalJacobi(quiet=-1.0)


def test_a_solve_gives_the_descent_loop_its_tolerance():
    """A solve with ``tol`` runs ProximalJacobi() as ProximalJacobi(quiet=tol): the same iterates, bit for bit,
    and not those of ``quiet = 0``. The tolerance 50 is above some of this toy's dual residuals (16-67) and below
    its gradient criteria (500-4,500), so the rule matters and the solve runs its 8 updates."""
    problem, x0 = _quadrotors(4, seed=2, steps=10)
    base = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=50.0, max_outer=8)
    unset, given, zero = (
        dataclasses.replace(base, outer=mfcx.ProximalJacobi(quiet=q, metric="features")).solve(problem, x0)
        for q in (None, 50.0, 0.0)
    )
    strip = lambda h: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in h]  # noqa: E731
    assert len(unset.history) == 8 and strip(unset.history) == strip(given.history)
    np.testing.assert_array_equal(unset.theta, given.theta)
    weights = lambda sol: [r["anchor_weight"] for r in sol.history]  # noqa: E731
    assert weights(unset) != weights(zero)


def test_the_auto_metric_is_the_kernel_distance_where_the_features_contract_the_kernel():
    """``metric = "auto"`` (the default) settles on the kernel's distance with Nystrom features (K_r = I) and on the
    features' K_r norm with the paper's network, and a solve with it runs exactly what the settled metric runs."""
    nystrom, x0 = _quadrotors(4, seed=2, steps=10)
    neural, _ = _quadrotors(4, seed=2, steps=10, features="neural")
    assert mfcx.ProximalJacobi().settled(nystrom, 0.5).metric == "kernel"
    assert mfcx.ProximalJacobi().settled(neural, 0.5).metric == "features"
    assert mfcx.ProximalJacobi(metric="features").settled(nystrom, 0.5).metric == "features"
    assert mfcx.Fallback().settled(nystrom, 0.5).then.kernel_distance
    base = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-300, max_outer=5)
    strip = lambda h: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in h]  # noqa: E731
    for problem, metric in ((nystrom, "kernel"), (neural, "features")):
        auto = dataclasses.replace(base, outer=mfcx.ProximalJacobi()).solve(problem, x0)
        named = dataclasses.replace(base, outer=mfcx.ProximalJacobi(metric=metric)).solve(problem, x0)
        assert strip(auto.history) == strip(named.history), metric
        np.testing.assert_array_equal(auto.theta, named.theta)
