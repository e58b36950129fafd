"""The swarm metrics of ``summary.json`` against independent computations: scipy's kd-tree for the minimum pair
distance of every step, plain numpy for the distances to the target, the share within 0.5 and the agent-steps
inside the paper's obstacle boxes (PROBLEMS.md), and the exact objective recomputed in float64.

``check_summary_against_solution`` is shared by the command and experiment tests (each run's own summary)."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import pdist

import mfcx
from mfcx import _metrics
from mfcx._run_files import load_solution

TARGET = np.array([0.0, 0.0, 7.0])
# PROBLEMS.md, double-integrator: A = [-2,2]x[-0.5,0.5]x[0,7], B = [2,4]x[-1,1]x[0,4] (closed boxes)
PAPER_BOXES = [((-2.0, -0.5, 0.0), (2.0, 0.5, 7.0)), ((2.0, -1.0, 0.0), (4.0, 1.0, 4.0))]


def brute_min_pair_per_step(positions: np.ndarray) -> np.ndarray:
    """(N, steps, 3) -> (steps,): the smallest distance between two distinct agents, by every pair (the
    implementation uses a k-d tree)."""
    return np.array([pdist(p).min() for p in np.swapaxes(np.asarray(positions, np.float64), 0, 1)])


def inside_paper_boxes(positions: np.ndarray) -> np.ndarray:
    """(..., 3) -> (...): whether each position lies in one of the closed boxes of PROBLEMS.md."""
    p = np.asarray(positions)
    return np.any([np.all((p >= lo) & (p <= hi), axis=-1) for lo, hi in PAPER_BOXES], axis=0)


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def check_summary_against_solution(summary: dict, states: np.ndarray, *, obstacles: bool = False) -> None:
    """A run's summary metrics against the trajectories of its solution.npz, each computed here independently.

    Pair minima: a float32 run's minima agree with the float64 kd-tree to 7e-8 relative (measured on the toy
    quadrotor run): rtol 1e-6. Distances to the target and the counts are computed by the package in float64
    numpy from the same stored numbers: equal up to summation order (rtol 1e-12), the counts exactly.
    """
    n_agents = states.shape[0]
    pos = states[:, 1:, :3]  # steps 1..n: the time-0 term is constant and left out
    assert summary["agents"] == n_agents
    np.testing.assert_allclose(summary["min_pair_distance_per_step"], brute_min_pair_per_step(pos), rtol=1e-6)
    assert summary["min_pair_distance"] == min(summary["min_pair_distance_per_step"])
    final = np.linalg.norm(states[:, -1, :3] - TARGET, axis=1)
    np.testing.assert_allclose(summary["mean_final_distance"], final.mean(), rtol=1e-12)
    np.testing.assert_allclose(summary["max_final_distance"], final.max(), rtol=1e-12)
    assert summary["fraction_within_0_5"] == np.count_nonzero(final <= 0.5) / n_agents
    if obstacles:
        inside = inside_paper_boxes(pos)
        assert summary["agent_steps_in_obstacles"] == np.count_nonzero(inside)
        assert summary["agents_ever_in_obstacles"] == np.count_nonzero(inside.any(axis=1))
        np.testing.assert_allclose(summary["fraction_agent_steps_in_obstacles"], inside.mean(), rtol=1e-12)
    else:
        assert "agent_steps_in_obstacles" not in summary


def check_summary_against_history(summary: dict, history: list[dict]) -> None:
    """A primal-dual run's final criteria are its last history.csv row (csv keeps every digit of a float)."""
    assert summary["outer_iterations"] == len(history)
    assert [int(h["iteration"]) for h in history] == list(range(1, len(history) + 1))
    last = history[-1]
    for key in ("primal_grad_norm", "dual_residual", "mfc_grad_norm", "worst_agent_grad_norm", "objective_Jr"):
        assert summary[key] == float(last[key]), key
    assert summary["unconverged_agents"] == int(last["unconverged_agents"])
    assert summary["wall_time_s"] == float(last["wall_time_s"])


def test_toy_run_summary_matches_its_solution_and_history(toy_quad_run):
    summary = json.loads((toy_quad_run / "summary.json").read_text())
    arrays = load_solution(toy_quad_run / "solution.npz")[0]
    check_summary_against_solution(summary, arrays["states"])
    check_summary_against_history(summary, read_csv(toy_quad_run / "history.csv"))
    # the exact objective of the final controls, recomputed in float64 (the float32 run's agrees to 8e-8)
    _, problem, _, _ = mfcx.load_run(toy_quad_run)
    J = float(mfcx.coupled_objective(problem, arrays["x0"], arrays["theta"], "exact"))
    np.testing.assert_allclose(summary["objective_J_exact"], J, rtol=1e-6)


def test_min_pair_distances_equal_every_pair():
    seed = 20250101
    print(f"seed {seed}")
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(37, 5, 3)) * 2.0
    X[3, 1] = X[17, 1]  # two agents at the same place: minimum 0
    X[:, 2] = np.round(X[:, 2], 1)  # a step full of ties
    X[:, 4] = X[:, 4] * 1e-3 + 40.0  # a tight cluster far from the origin
    ref = brute_min_pair_per_step(X)
    assert ref[1] == 0.0
    got = _metrics.min_pair_distances(X)
    # float64: the k-d tree's distances against pdist's; rtol 1e-12 leaves room for another summation order
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    two = _metrics.min_pair_distances(X[:2])  # two agents: their distance at every step
    np.testing.assert_allclose(two, np.linalg.norm(X[0] - X[1], axis=-1), rtol=1e-12)
    bad = X.copy()
    bad[5, 3, 0] = np.nan  # a non-finite position: that step's minimum is NaN, the others are kept
    got = _metrics.min_pair_distances(bad)
    assert np.isnan(got[3]) and np.allclose(np.delete(got, 3), np.delete(ref, 3), rtol=1e-12)
    with pytest.raises(ValueError, match="positions"):
        _metrics.min_pair_distances(X[:1])


def _swarm(problem, final_offsets: np.ndarray, n: int = 4, seed: int = 5) -> tuple[np.ndarray, ...]:
    """Made-up trajectories whose final positions are the target plus ``final_offsets`` (no solve)."""
    rng = np.random.default_rng(seed)
    N, d, q = len(final_offsets), problem.dynamics.state_dim, problem.dynamics.control_dim
    states = rng.normal(size=(N, n + 1, d))
    states[:, -1, :3] = TARGET + final_offsets
    return states[:, 0], np.zeros((N, n, q)), states


def test_swarm_metrics_distances_and_the_pairwise_subsample(toy_quad_run, monkeypatch):
    _, problem, _, _ = mfcx.load_run(toy_quad_run)
    # final distances 0, 0.25, 0.5 (on the bound: counted), 0.5 + 1e-9, 1, 2, 3
    offsets = np.array([[0, 0, 0], [0.25, 0, 0], [0, -0.5, 0], [0, 0, 0.5 + 1e-9], [1, 0, 0], [0, 2, 0], [0, 0, -3]])
    x0, theta, states = _swarm(problem, offsets.astype(float), n=problem.n)
    out = _metrics.swarm_metrics(problem, x0, theta, states, exact=False)
    assert out["fraction_within_0_5"] == 3 / 7
    assert out["mean_final_distance"] == pytest.approx((0.25 + 0.5 + 0.5 + 1e-9 + 1 + 2 + 3) / 7, rel=1e-12)
    assert out["max_final_distance"] == pytest.approx(3.0, rel=1e-12)
    np.testing.assert_allclose(
        out["min_pair_distance_per_step"], brute_min_pair_per_step(states[:, 1:, :3]), rtol=1e-12
    )
    assert "pairwise_subsample" not in out and out["min_pair_distance_agents"] == 7

    monkeypatch.setattr(_metrics, "MAX_AGENTS_PAIRWISE", 4)
    seed = 11
    sub = np.sort(np.random.default_rng(seed).choice(7, 4, replace=False))  # the documented fixed subsample
    out = _metrics.swarm_metrics(problem, x0, theta, states, exact=False, seed=seed)
    assert out["pairwise_subsample"] == 4 and out["agents"] == 7
    # the minimum distance stays exact over all 7 agents (a k-d tree: no subsample needed)
    ref = brute_min_pair_per_step(states[:, 1:, :3])
    np.testing.assert_allclose(out["min_pair_distance_per_step"], ref, rtol=1e-12)
    assert out["min_pair_distance_agents"] == 7
    # the kernel error is the subsample's: the same as measured on those 4 agents alone
    alone = mfcx.kernel_relative_error(problem.kernel, problem.expansion, states[sub, 1:, :3], seed=seed)
    assert out["kernel_rel_error"] == alone
    assert out["fraction_within_0_5"] == 3 / 7  # the target distances still use every agent


def test_obstacle_counts_are_the_paper_boxes():
    problem = mfcx.build_problem(mfcx.preset("double-integrator"))
    seed = 3
    print(f"seed {seed}")
    x0, theta, states = _swarm(problem, np.zeros((6, 3)), n=problem.n, seed=seed)
    pos = states[:, 1:, :3]
    pos[0, 0] = (2.0, 0.5, 7.0)  # a corner of A: inside (closed box)
    pos[1, 2] = (4.0, -1.0, 0.0)  # a corner of B: inside
    pos[2, 3] = (4.0 + 1e-9, 0.0, 1.0)  # just outside B
    pos[3] = (3.0, 0.0, 2.0)  # agent 3 in B at every step
    states[:, 1:, :3] = pos
    out = _metrics.swarm_metrics(problem, x0, theta, states, exact=False)
    inside = inside_paper_boxes(pos)
    assert inside[0, 0] and inside[1, 2] and not inside[2, 3] and inside[3].all()
    assert out["agent_steps_in_obstacles"] == np.count_nonzero(inside)
    assert out["agents_ever_in_obstacles"] == np.count_nonzero(inside.any(axis=1))
    assert out["fraction_agent_steps_in_obstacles"] == pytest.approx(inside.mean(), rel=1e-12)
