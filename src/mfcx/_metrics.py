"""Swarm metrics of a solution: target reach, separation, obstacles, exact objective and kernel error."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._costs import Obstacles
from ._coupled import exact_objective
from ._interaction import kernel_relative_error
from ._problem import Problem

MAX_AGENTS_PAIRWISE = 20_000


def distance_to_target(positions: np.ndarray, target) -> np.ndarray:
    """Distance of every position to the target's: (..., k) positions, target's first k entries -> (...)."""
    positions = np.asarray(positions, np.float64)
    k = positions.shape[-1]
    return np.linalg.norm(positions - np.asarray(target, np.float64)[:k], axis=-1)


def nearest_neighbour_distances(pos: np.ndarray) -> np.ndarray:
    """Distance of each agent to its nearest other agent at each step: pos (N, n, dim) -> (N, n), exact.

    Per step, a k-d tree of the positions (SciPy's ``cKDTree``): the second nearest point of each agent's query is
    its nearest other agent (the first is itself; two agents at one place give 0). O(N log N) per step, so it costs
    seconds for any swarm that fits in memory (an O(N^2) sweep of 20,000 agents took minutes). A step with a
    non-finite position gives NaN for every agent; one agent gives zeros.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(pos, dtype=np.float64)
    if p.ndim != 3:
        raise ValueError(f"positions: expected shape (N, steps, dim), got {p.shape}")
    out = np.zeros(p.shape[:2])
    if p.shape[0] < 2:
        return out
    for k in range(p.shape[1]):
        pk = p[:, k]
        out[:, k] = cKDTree(pk).query(pk, k=2)[0][:, 1] if np.all(np.isfinite(pk)) else np.nan
    return out


def min_pair_distances(pos: np.ndarray) -> np.ndarray:
    """Minimum distance between two distinct agents at each step: pos (N >= 2, n, dim) -> (n,), exact (the
    smallest of :func:`nearest_neighbour_distances`; NaN at a step with a non-finite position)."""
    p = np.asarray(pos)
    if p.ndim != 3 or p.shape[0] < 2:
        raise ValueError(f"positions: expected shape (N >= 2, steps, dim), got {p.shape}")
    return nearest_neighbour_distances(p).min(axis=0)


def swarm_metrics(
    problem: Problem,
    x0: np.ndarray,
    theta: np.ndarray,
    states: np.ndarray,
    *,
    exact: bool = True,
    seed: int = 0,
    kernel_error: dict | None = None,
) -> dict:
    """Metrics of a swarm solution (PROBLEMS.md, "Useful metrics for every solve").

    The minimum distance between two agents is exact over every agent (:func:`min_pair_distances`,
    ``min_pair_distance_agents`` says how many); the exact objective and the kernel error use at most
    ``MAX_AGENTS_PAIRWISE`` agents (a fixed random subsample beyond that, ``pairwise_subsample``).
    ``kernel_error``: the expansion's error along ``states`` when the caller has measured it already
    (:func:`mfcx.expansion_error`, the error target's check); otherwise it is measured here.
    """
    pdim = problem.dynamics.position_dim
    pos = states[:, 1:, :pdim]
    n_agents = states.shape[0]
    out: dict = {"agents": int(n_agents)}
    target = getattr(problem.terminal_cost, "target", None)
    if target is not None:
        dist = distance_to_target(states[:, -1, :pdim], target)
        out |= {
            "mean_final_distance": float(dist.mean()),
            "max_final_distance": float(dist.max()),
            "fraction_within_0_5": float(np.mean(dist <= 0.5)),
        }
    sub = np.arange(n_agents)
    if n_agents > MAX_AGENTS_PAIRWISE:
        sub = np.sort(np.random.default_rng(seed).choice(n_agents, MAX_AGENTS_PAIRWISE, replace=False))
        out["pairwise_subsample"] = MAX_AGENTS_PAIRWISE
    if n_agents >= 2:
        mins = min_pair_distances(pos)
        out["min_pair_distance"] = float(mins.min())
        out["min_pair_distance_per_step"] = mins.tolist()
        out["min_pair_distance_agents"] = int(n_agents)
        out["kernel_rel_error"] = (
            kernel_error
            if kernel_error is not None
            else kernel_relative_error(problem.kernel, problem.expansion, pos[sub], seed=seed)
        )
    if exact:
        out["objective_J_exact"] = exact_objective(problem, x0[sub], theta[sub])
    if isinstance(problem.state_cost, Obstacles) and problem.state_cost.obstacles:
        inside = np.asarray(jax.vmap(jax.vmap(problem.state_cost.inside))(jnp.asarray(pos)))
        out["agent_steps_in_obstacles"] = int(inside.sum())
        out["fraction_agent_steps_in_obstacles"] = float(inside.mean())
        out["agents_ever_in_obstacles"] = int(inside.any(axis=1).sum())
    return out
