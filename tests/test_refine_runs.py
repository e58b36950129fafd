"""The expansion's error target in a real run directory: refits, their files, a crash between stages, reuse.

Truths: the exact O(N^2) interaction (the certificate), Nystrom's exactness at its landmarks (a refit on the
positions of at most r agents reproduces their interaction), and an uninterrupted run of the same config (a
resumed run must end on the same iterates, float64, to 1e-12).
"""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx._agent import rollout
from mfcx._config import from_dict
from mfcx._nystrom import NystromFeatures
from mfcx._pipeline import EXPANSION_FILE, load_run, reuse, solve_in_dir
from mfcx._presets import PRESETS, build_problem
from mfcx._refine import consistent_prices, expansion_error, positions_of, refit_expansion
from mfcx._run_files import load_refined, load_solution

# 8 agents, 8 steps; every stage converges at its first update (tol 1e6), and the target (1e-9) is out of reach,
# so the run refits twice: three stages of one update each
CONFIG = {
    "problem": {"agents": 8, "n": 8},
    "solver": {"precision": "float64", "max_outer": 10, "tol": 1e6, "lbfgs": {"iterations": 3}},
    "expansion": {"tol": 1e-9, "refinements": 2},
}


def _cfg():
    return from_dict(CONFIG, PRESETS["quadrotor"])


@pytest.fixture(scope="module")
def refined_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("refined") / "run"
    problem, sol, summary = solve_in_dir(_cfg(), out, exact=False)
    return out, problem, sol, summary


def test_a_run_above_its_target_refits_and_says_what_it_did(refined_run):
    out, problem, sol, summary = refined_run
    report = summary["expansion"]
    assert summary["expansion_stage_iterations"] == [1, 1, 1] and report["refinements"] == 2
    assert report["met"] is False and report["tol"] == 1e-9 and report["per_step_landmarks"] is True
    assert [h["expansion_stage"] for h in sol.history] == [0, 1, 2]
    assert [h["iteration"] for h in sol.history] == [1, 2, 3]
    feats = problem.expansion.features
    # per-step landmarks: r = 100 at most, and at most the smallest cloud (step 1: steps 1-3 x 8 agents x 4)
    assert isinstance(feats, NystromFeatures) and feats.stepwise and feats.m == 96
    # the reported error is the exact-kernel certificate of the final expansion along the final trajectories
    final = expansion_error(problem, sol.states)
    assert summary["kernel_rel_error"] == pytest.approx(final, rel=1e-12)
    assert report["interaction_rel_error_max"] == pytest.approx(final["interaction_rel_error_max"], rel=1e-12)
    # a refit on the final positions themselves is far more accurate than the prior was (its worst step 0.96
    # measured; the refit's 0.006 with the backtracking line search's trajectories, 0.0007 with the parallel one's)
    fit = expansion_error(refit_expansion(problem, sol.states, 100), sol.states)
    steps = summary["expansion_refinements"]
    assert fit["interaction_rel_error_max"] < 1e-2 * steps[0]["error_before_max"], (fit, steps)
    assert fit["interaction_rel_error_max"] < 1e-2 and fit["pair_rel_error"] < 1e-2, fit
    assert [s["at_stage_iteration"] for s in steps] == [1, 1] and [s["landmarks"] for s in steps] == [96, 96]
    assert final["interaction_rel_error_max"] < steps[0]["error_before_max"]
    assert json.loads((out / "summary.json").read_text())["expansion_refinements"] == steps
    assert (out / EXPANSION_FILE).is_file()


def test_the_refined_expansion_is_what_a_reuse_loads(refined_run):
    out, problem, sol, _ = refined_run
    cfg, loaded, a, _ = load_run(out)
    assert loaded.fingerprint() == problem.fingerprint() and loaded.expansion.centers is None
    np.testing.assert_array_equal(np.asarray(loaded.expansion.features.landmarks), problem.expansion.features.landmarks)
    np.testing.assert_allclose(a, sol.a, rtol=0, atol=0)
    again = reuse(loaded, a, sol.x0, cfg)
    assert again.a.shape == (8, 96) and np.all(np.isfinite(again.states))


def test_a_crash_between_stages_resumes_to_the_uninterrupted_result(refined_run, tmp_path):
    ref_out = refined_run[0]
    out = tmp_path / "run"
    calls = []

    def crash_in_stage_1(record):
        calls.append(record)
        if len(calls) == 2:  # the first update of stage 1, before any checkpoint of it
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError, match="crash"):
        solve_in_dir(_cfg(), out, exact=False, progress=crash_in_stage_1, checkpoint_every=1)
    assert (out / EXPANSION_FILE).is_file() and not (out / "checkpoint.npz").exists()
    summary = solve_in_dir(_cfg(), out, resume=True, exact=False)[2]
    assert summary["expansion_stage_iterations"] == [1, 1, 1]
    got, _ = load_solution(out / "solution.npz")
    want, _ = load_solution(ref_out / "solution.npz")
    for key in ("theta", "a", "states"):
        np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-12)


def test_checkpoints_are_reported_numbered_on_across_the_stages(tmp_path):
    """The log's "checkpoint written after iteration K" and the summary's ``checkpoint_iteration`` count the outer
    iterations of the whole run, as the records do, not those of the stage (they said 1, 2, 1, 2, 1, 2 here)."""
    # no stage converges (tol 1e-12): the target is checked every 2 updates, so the stages are updates 1-2, 3-4, 5-6
    cfg = from_dict(CONFIG | {"solver": CONFIG["solver"] | {"tol": 1e-12, "max_outer": 6}}, PRESETS["quadrotor"])
    cfg = replace(cfg, expansion=replace(cfg.expansion, check_every=2, first_check=0))
    written: list[int] = []
    _, sol, summary = solve_in_dir(cfg, tmp_path / "run", exact=False, checkpoint_every=1, on_checkpoint=written.append)
    assert [h["iteration"] for h in sol.history] == [1, 2, 3, 4, 5, 6]
    assert [h["expansion_stage"] for h in sol.history] == [0, 0, 1, 1, 2, 2]
    assert written == [1, 2, 3, 4, 5, 6], written
    assert summary["checkpoint_iteration"] == sol.checkpoint_iteration == 6


def test_the_checks_and_refits_are_timed_apart_and_a_resume_keeps_the_earlier_stages_time(tmp_path, monkeypatch):
    """``expansion_time_s`` is the time of every check and refit of the error target (each made to take 0.2 s
    more here, and timed by the test as well) less the compilation of their programs' first calls (JAX's own
    count, reported in ``compile_time_s`` as the solver's programs are): no more, no less; and a run resumed after
    a crash in stage 1 adds the time of its first stage's check and refit, read back from the run directory, to
    this session's."""
    import time

    import mfcx._refine as refine_module
    from mfcx._compile_clock import compile_seconds

    spent: list[float] = []
    compiling: list[float] = []

    def slowed(fn):
        def slow(*args, **kwargs):
            t, c = time.perf_counter(), compile_seconds()
            time.sleep(0.2)
            out = fn(*args, **kwargs)
            spent.append(time.perf_counter() - t)
            compiling.append(compile_seconds() - c)
            return out

        return slow

    monkeypatch.setattr(refine_module, "expansion_error", slowed(refine_module.expansion_error))
    monkeypatch.setattr(refine_module, "refine", slowed(refine_module.refine))
    whole = solve_in_dir(_cfg(), tmp_path / "whole", exact=False)[1]
    assert len(spent) == 5  # a check per stage and two refits
    assert 0 <= sum(compiling) <= sum(spent) - 5 * 0.2  # the sleeps are no compilation
    assert whole.expansion_time_s == pytest.approx(sum(spent) - sum(compiling), abs=0.05)
    assert json.loads((tmp_path / "whole" / "summary.json").read_text())["expansion_time_s"] == whole.expansion_time_s

    calls = []

    def crash_in_stage_1(record):
        calls.append(record)
        if len(calls) == 2:
            raise RuntimeError("crash")

    out = tmp_path / "resumed"
    with pytest.raises(RuntimeError, match="crash"):
        solve_in_dir(_cfg(), out, exact=False, progress=crash_in_stage_1, checkpoint_every=1)
    stages = load_refined(out / EXPANSION_FILE, build_problem(_cfg()))[4]
    first = sum(spent[5:]) - sum(compiling[5:])
    assert len(stages) == 1 and stages[0]["expansion_time_s"] == pytest.approx(first, abs=0.05)
    spent.clear()
    compiling.clear()
    resumed = solve_in_dir(_cfg(), out, resume=True, exact=False)[1]
    assert len(spent) == 3  # this session: the checks of stages 1 and 2 and the second refit
    now = sum(spent) - sum(compiling)
    assert resumed.expansion_time_s == pytest.approx(stages[0]["expansion_time_s"] + now, abs=0.05)


def test_a_single_agent_solve_has_no_pairs_to_measure_and_says_so(tmp_path):
    # one agent: no interaction pairs, so the target can be neither met nor missed (no refit, no crash)
    cfg = from_dict({**CONFIG, "problem": {"agents": 1, "n": 8}}, PRESETS["quadrotor"])
    problem, sol, summary = solve_in_dir(cfg, tmp_path / "one", exact=False)
    assert sol.states.shape[0] == 1 and np.isfinite(sol.states).all()
    assert summary["expansion"]["met"] is None and summary["expansion"]["interaction_rel_error_max"] is None
    assert summary["expansion"]["refinements"] == 0 and "kernel_rel_error" not in summary
    assert expansion_error(problem, sol.states) is None


# the fallback switches to its descent loop at its third update (patience 1), the check at update 3 misses the
# target and refits: the next stage runs the descent loop alone, from the prices of its own first iterate
SWITCHED = {
    "problem": {"agents": 8, "n": 8},
    "solver": {
        "precision": "float64",
        "max_outer": 8,
        "tol": 1e-9,
        "lbfgs": {"iterations": 3},
        "fallback": {"patience": 1, "progress": 0.01},
    },
    "expansion": {"tol": 1e-9, "refinements": 1, "check_every": 3},
}


@pytest.mark.slow  # 90 s on 2 cores; the refit's resume by default: test_a_crash_between_stages_resumes_...
def test_a_refit_after_the_switch_goes_on_with_the_descent_loop_and_resumes_bit_for_bit(tmp_path):
    cfg = from_dict(SWITCHED, PRESETS["quadrotor"])
    problem, sol, summary = solve_in_dir(cfg, tmp_path / "ref", exact=False)
    assert summary["expansion_stage_iterations"] == [3, 5]
    assert [s["loop_stage"] for s in summary["expansion_refinements"]] == [2]
    stage0 = [h for h in sol.history if h["expansion_stage"] == 0]
    stage1 = [h for h in sol.history if h["expansion_stage"] == 1]
    assert stage0[-1]["outer_stage"] == 2  # the switch came before the check (the test's premise)
    # the descent loop from the stage's first update: its proximal term on, no dual-loop stage before it
    assert all(h["outer_stage"] == 2 and h["anchor_weight"] > 0 for h in stage1)
    assert stage1[0]["anchor_weight"] == 1.0
    # its first prices are K_r c of the refitted features along the stage's first controls (computed here anew)
    _, theta0, a0, _, _ = load_refined(tmp_path / "ref" / EXPANSION_FILE, build_problem(cfg))
    states = jax.vmap(lambda x, th: rollout(problem, x, th))(jnp.asarray(sol.x0), jnp.asarray(theta0))
    np.testing.assert_allclose(a0, consistent_prices(problem.expansion, positions_of(problem, states)), atol=1e-12)
    # a crash in that stage, after a checkpoint of it, resumes to the uninterrupted iterates
    calls = []

    def crash_in_stage_1(record):
        calls.append(record)
        if len(calls) == 6:  # the third update of stage 1
            raise RuntimeError("crash")

    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="crash"):
        solve_in_dir(cfg, out, exact=False, progress=crash_in_stage_1, checkpoint_every=1)
    assert (out / "checkpoint.npz").exists()
    again = solve_in_dir(cfg, out, resume=True, exact=False)[1]
    assert [h["outer_stage"] for h in again.history] == [h["outer_stage"] for h in sol.history]
    for key in ("theta", "a", "states"):
        np.testing.assert_allclose(getattr(again, key), getattr(sol, key), rtol=0, atol=1e-12)


def test_a_stage_that_goes_on_after_a_met_check_has_the_uninterrupted_iterates_and_compiles_nothing_again(
    monkeypatch,
):
    """A target that every expansion meets (tol 10), checked every 2 updates: the stage stops after updates 2 and 4
    for the check and goes on from its own snapshot. Truth: the same solve with no check in between, to the last
    bit (float64). The continued stages take the per-agent programs the first one compiled
    (``PrimalDual.solve(programs=...)``): the backend prepares each of them once."""
    from helpers import record_prepares
    from mfcx._pipeline import solve_config

    prepared = record_prepares(monkeypatch)
    settings = {"precision": "float64", "max_outer": 6, "tol": 1e-9, "lbfgs": {"iterations": 3}}
    base = {"problem": {"agents": 8, "n": 8}, "solver": settings}
    checked = from_dict(base | {"expansion": {"tol": 10.0, "check_every": 2}}, PRESETS["quadrotor"])
    _, sol, summary = solve_config(checked, exact=False)
    with_checks = len(prepared)
    assert summary["expansion_stage_iterations"] == [6] and summary["expansion"]["refinements"] == 0
    prepared.clear()
    plain = from_dict(base | {"expansion": {"tol": 10.0, "check_every": 0}}, PRESETS["quadrotor"])
    _, ref, _ = solve_config(plain, exact=False)
    assert len(sol.history) == len(ref.history) == 6
    for got, want in zip(sol.history, ref.history, strict=True):
        for key in ("primal_grad_norm", "dual_residual", "objective_Jr"):
            assert got[key] == want[key], key
    np.testing.assert_array_equal(sol.theta, ref.theta)
    np.testing.assert_array_equal(sol.a, ref.a)
    assert with_checks == len(prepared)  # three segments of the stage, the programs of one


def test_the_first_check_comes_at_first_check_and_the_next_every_check_every(monkeypatch):
    """``expansion.first_check``: the solve's first stage stops for its first check after that many outer
    iterations, then every ``check_every`` (counted from the stage's start), as the stage runner is told."""
    import mfcx._refine as rf
    from mfcx._pipeline import solve_config

    asked = []
    original = rf.stage_runner

    def recording(*args, **kwargs):
        run = original(*args, **kwargs)

        def wrapped(problem, theta0, a0, budget, resume=None, stop_at=None, *rest):
            asked.append(stop_at)
            return run(problem, theta0, a0, budget, resume, stop_at, *rest)

        return wrapped

    monkeypatch.setattr(rf, "stage_runner", recording)
    settings = {"precision": "float64", "max_outer": 12, "tol": 1e-9, "lbfgs": {"iterations": 3}}
    expansion = {"tol": 10.0, "check_every": 5, "first_check": 3}  # always on target: no refit, one stage
    cfg = from_dict(
        {"problem": {"agents": 8, "n": 8}, "solver": settings, "expansion": expansion}, PRESETS["quadrotor"]
    )
    _, sol, summary = solve_config(cfg, exact=False)
    assert summary["expansion_stage_iterations"] == [12] and len(sol.history) == 12
    assert asked == [3, 5, 10, 15]  # the last segment ends at the budget (12), before its check at 15
    asked.clear()
    plain = {"problem": {"agents": 8, "n": 8}, "solver": settings, "expansion": expansion | {"first_check": 0}}
    solve_config(from_dict(plain, PRESETS["quadrotor"]), exact=False)
    assert asked == [5, 10, 15]
