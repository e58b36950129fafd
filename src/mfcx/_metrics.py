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


def min_pair_distances(pos: np.ndarray, block: int = 256) -> np.ndarray:
    """Minimum distance between two distinct agents at each step: pos (N, n, dim) -> (n,), tiled by rows."""
    p = jnp.asarray(pos)
    n_agents = p.shape[0]
    block = max(1, min(block, n_agents))
    nb = -(-n_agents // block)
    cols = jnp.arange(n_agents)

    def per_step(pk):
        padded = jnp.concatenate([pk, jnp.zeros((nb * block - n_agents, pk.shape[1]), pk.dtype)])

        def row(b):
            rows = jax.lax.dynamic_slice_in_dim(padded, b * block, block)
            ri = b * block + jnp.arange(block)
            d2 = jnp.sum((rows[:, None, :] - pk[None, :, :]) ** 2, axis=-1)
            d2 = jnp.where((ri[:, None] == cols[None, :]) | (ri[:, None] >= n_agents), jnp.inf, d2)
            return jnp.min(d2)

        return jnp.sqrt(jnp.min(jax.lax.map(row, jnp.arange(nb))))

    return np.asarray(jax.jit(lambda q: jax.lax.map(per_step, jnp.swapaxes(q, 0, 1)))(p))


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

    Pairwise quantities (minimum distance, exact objective, kernel error) use at most
    ``MAX_AGENTS_PAIRWISE`` agents (a fixed random subsample beyond that; the summary says so).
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
        mins = min_pair_distances(pos[sub])
        out["min_pair_distance"] = float(mins.min())
        out["min_pair_distance_per_step"] = mins.tolist()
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
