"""The expansion's error target in the coupled baseline's J_r form: checked when L-BFGS converges and every
``expansion.coupled_check_every`` iterations of a run that has not, refitted on the swarm, solved on from the same
controls.

Truths: automatic differentiation of the whole objective (``mfcx.coupled_objective``) at the controls a stage
started from and ended at, the exact-kernel certificate recomputed on the returned trajectories, a refit made
here from the first stage's own trajectories, and the coupled exact-kernel solve from the same start.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import numpy as np
import pytest

import mfcx
from mfcx._config import from_dict
from mfcx._pipeline import coupled_solve
from mfcx._presets import PRESETS, build_problem
from mfcx._refine import (
    consistent_prices,
    coupled_stage_runner,
    expansion_error,
    positions_of,
    refit_expansion,
    solve_to_tolerance,
)

# 6 quadrotors, 8 steps, float64; the prior (Nystrom on the reference path) misses any target below 0.4 along
# the coupled solution here
CONFIG = {"problem": {"agents": 6, "n": 8}, "solver": {"precision": "float64"}}


def _grad_norm(problem, x0, theta) -> tuple[float, float]:
    value, grad = jax.jit(jax.value_and_grad(lambda th: mfcx.coupled_objective(problem, x0, th, "expanded")))(theta)
    return float(value), float(np.linalg.norm(np.asarray(grad)))


def test_a_converged_coupled_solve_above_its_target_refits_and_goes_on_from_its_controls():
    cfg = from_dict(CONFIG, PRESETS["quadrotor"])
    problem = build_problem(cfg)
    x0 = problem.initial.sample(6, 0)
    # out of reach: exactly one refit, when L-BFGS converges (no check during the run)
    target = replace(cfg.expansion, tol=1e-9, refinements=1, check_every=0)
    seen: list[tuple] = []
    solver = mfcx.Coupled(form="expanded", tol=1.0, max_iterations=2000)
    last, sol, report = solve_to_tolerance(
        problem,
        target,
        solver.max_iterations,
        coupled_stage_runner(solver, x0),
        on_refine=lambda new, theta0, a0, steps, done: seen.append((new, np.asarray(theta0), done)),
        carry_prices=False,
    )
    assert len(seen) == 1 and report["expansion"]["refinements"] == 1 and report["expansion"]["met"] is False
    new, theta0, done = seen[0]
    first = done[0].outer_iterations
    assert report["expansion_stage_iterations"] == [first, sol.outer_iterations - first]
    assert [h["iteration"] for h in sol.history] == list(range(1, sol.outer_iterations + 1))
    assert [h["expansion_stage"] for h in sol.history] == [0] * first + [1] * (sol.outer_iterations - first)
    # the second stage starts from the first stage's converged controls (stationary for the prior's J_r) ...
    assert _grad_norm(problem, x0, theta0)[1] < solver.tol
    # ... with features refitted on those controls' trajectories, its first record measured there
    states0 = np.asarray(jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(x0, theta0))
    again = refit_expansion(problem, states0, problem.r, seed=0)
    np.testing.assert_array_equal(
        np.asarray(new.expansion.features.landmarks), np.asarray(again.expansion.features.landmarks)
    )
    assert new.fingerprint() == last.fingerprint() == again.fingerprint()
    value0, grad0 = _grad_norm(new, x0, theta0)
    rec = sol.history[first]
    assert rec["objective"] == pytest.approx(value0, rel=1e-12) and rec["grad_norm"] == pytest.approx(grad0, rel=1e-9)
    # the returned controls are stationary for the refitted J_r, and the error reported is the certificate's
    assert sol.converged and sol.final["grad_norm"] == pytest.approx(_grad_norm(last, x0, sol.theta)[1], rel=1e-9)
    assert sol.final["grad_norm"] < solver.tol
    final = expansion_error(last, sol.states)
    assert report["kernel_rel_error"] == pytest.approx(final, rel=1e-12)
    # the refit is accurate where it was fitted (the first stage's trajectories: 0.020 against the prior's 0.41,
    # measured); the second stage's controls moved the agents off those landmarks, where 6 agents' worst step is
    # again 0.40, so the target stays missed: the summary says so
    before = report["expansion_refinements"][0]["error_before_max"]
    assert (
        expansion_error(new, states0)["interaction_rel_error_max"] < 0.1 * before < final["interaction_rel_error_max"]
    )
    # the coupled solution's a is the prices of its own mean features under the refitted expansion
    kc = consistent_prices(last.expansion, positions_of(last, sol.states))
    np.testing.assert_allclose(sol.a, kc, rtol=1e-10, atol=1e-12)


def test_an_unconverged_coupled_run_is_checked_on_its_way_and_goes_on_from_the_checked_controls():
    """A run that cannot converge (tol 1e-9) in its 50 iterations, checked every 20: a met target (tol 10) lets it
    go on from the controls of each check, its records numbered and timed on; a missed one (1e-9, one refit)
    refits at iteration 20 on the trajectories of the controls reached there and solves the rest from them."""
    cfg = from_dict(CONFIG, PRESETS["quadrotor"])
    problem = build_problem(cfg)
    x0 = problem.initial.sample(6, 0)
    solver = mfcx.Coupled(form="expanded", tol=1e-9, max_iterations=50)
    met = replace(cfg.expansion, tol=10.0, refinements=1, coupled_check_every=20)
    _, sol, report = mfcx.solve_with_target(solver, problem, x0, met)
    assert report["expansion"]["met"] and report["expansion"]["refinements"] == 0
    assert report["expansion_stage_iterations"] == [50] and not sol.converged
    assert [h["iteration"] for h in sol.history] == list(range(1, 51))
    walls = [h["wall_time_s"] for h in sol.history]
    assert walls == sorted(walls)  # the clock goes on across the checks
    # each segment goes on from the controls the one before returned: its first record is measured there (the
    # segment's best iterate; L-BFGS may have accepted an increase after it)
    one = replace(solver, max_iterations=20).solve(problem, x0)
    value, grad = _grad_norm(problem, x0, one.theta)
    assert sol.history[20]["objective"] == pytest.approx(value, rel=1e-12)
    assert sol.history[20]["grad_norm"] == pytest.approx(grad, rel=1e-9)
    assert [h["objective"] for h in sol.history[:20]] == [h["objective"] for h in one.history]
    # a missed target: one refit at the first check, on the trajectories of its controls (the runner that
    # solve_with_target used above, called here with a hook on the refit)
    missed = replace(met, tol=1e-9)
    seen: list[tuple] = []
    runner = coupled_stage_runner(solver, x0)
    last, sol, report = solve_to_tolerance(
        problem,
        replace(missed, check_every=missed.coupled_check_every, first_check=0),  # as solve_with_target does
        solver.max_iterations,
        runner,
        on_refine=lambda new, theta0, a0, steps, done: seen.append((np.asarray(theta0), a0)),
        carry_prices=False,
    )
    assert report["expansion_stage_iterations"] == [20, 30] and report["expansion"]["refinements"] == 1
    assert len(seen) == 1 and seen[0][1] is None  # no prices: the coupled objective has none
    np.testing.assert_array_equal(seen[0][0], one.theta)
    states0 = np.asarray(jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(x0, one.theta))
    again = refit_expansion(problem, states0, problem.r, seed=0)
    np.testing.assert_array_equal(
        np.asarray(last.expansion.features.landmarks), np.asarray(again.expansion.features.landmarks)
    )
    assert sol.history[20]["objective"] == pytest.approx(_grad_norm(last, x0, one.theta)[0], rel=1e-12)


@pytest.mark.slow  # 16 s; the refit's mechanics stay in the default run, benchmarks/expansions.py --coupled-only
def test_the_target_brings_the_coupled_J_r_solution_toward_the_exact_kernel_one():
    """The pipeline's coupled solve with a target the prior misses against the same solve with no target, both
    scored by the exact-kernel objective and compared with the coupled exact-kernel solve from the same start
    (measured here: exact J 10333.2 without a target, 10179.1 with it, 10023.2 for the exact solve; controls
    0.43 and 0.24 away from its, relative)."""
    cfg = from_dict(CONFIG | {"solver": {"precision": "float64", "tol": 1e-2}}, PRESETS["quadrotor"])
    cfg = replace(cfg, expansion=replace(cfg.expansion, tol=0.05, refinements=1))
    _, plain, plain_report = coupled_solve(
        replace(cfg, expansion=replace(cfg.expansion, tol=0.0)), "expanded", max_iterations=4000
    )
    _, sol, report = coupled_solve(cfg, "expanded", max_iterations=4000)
    exact_problem, exact, exact_report = coupled_solve(cfg, "exact", max_iterations=4000)
    assert plain_report["expansion"]["refinements"] == 0 and report["expansion"]["refinements"] == 1
    assert exact_report == {} and "expansion_stage" not in exact.history[-1]
    assert plain.converged and sol.converged and exact.converged
    np.testing.assert_array_equal(plain.x0, exact.x0)
    j = {
        name: mfcx.exact_objective(exact_problem, s.x0, s.theta)
        for name, s in (("plain", plain), ("target", sol), ("exact", exact))
    }
    assert j["exact"] < j["target"] < j["plain"], j
    dist = {name: np.linalg.norm(s.theta - exact.theta) for name, s in (("plain", plain), ("target", sol))}
    assert dist["target"] < 0.7 * dist["plain"], dist
