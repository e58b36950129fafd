"""One agent's trajectory and costs (paper eqs. discretized_saddle_point and phi_a_def), in minimisation form.

For one agent with initial state ``x`` and controls ``theta`` of shape (n, q)::

    private(theta)  = h sum_{k=0}^{n-1} L(t_k, z_k, theta_k) + h sum_{k=1}^{n} V(t_k, z_k) + G(z_n)
    agent(theta; a) = private(theta) + h sum_{k=1}^{n} a_k^T zeta_k(p(z_k))

``agent`` is the negative of the paper's ``L_l(a, theta)`` up to the theta-independent term
``(h/2) sum_k a_k^T K_r^-1 a_k``, so minimising it over theta is the paper's primal update (which maximises).
Everything here is for ONE agent; callers batch with ``vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ._problem import Problem


def rollout(problem: Problem, x: Array, theta: Array) -> Array:
    """States ``z_0 .. z_n`` (shape (n+1, d)) from ``z_0 = x`` under controls ``theta`` (shape (n, q))."""
    grid, f = problem.grid, problem.dynamics
    times = jnp.arange(grid.n) * grid.h

    def step(z, tu):
        t, u = tu
        z_next = grid.step(f, t, z, u)
        return z_next, z_next

    _, zs = jax.lax.scan(step, x, (times.astype(x.dtype), theta))
    return jnp.concatenate([x[None], zs])


def positions(problem: Problem, states: Array) -> Array:
    """Positions ``p(z)`` of states with a trailing state axis."""
    return states[..., : problem.dynamics.position_dim]


def step_features(problem: Problem, states: Array) -> Array:
    """``zeta_k(p(z_k))`` for k = 1..n, from states ``z_0 .. z_n``: shape (n, r)."""
    ks = jnp.arange(1, problem.n + 1)
    return jax.vmap(problem.expansion.zeta)(positions(problem, states[1:]), ks)


def private_cost_from_states(problem: Problem, states: Array, theta: Array) -> Array:
    """The agent's own cost given its states ``z_0 .. z_n`` and controls."""
    h = problem.grid.h
    times = jnp.arange(problem.n + 1) * h
    run = jax.vmap(problem.running_cost)(times[:-1], states[:-1], theta)
    sc = jax.vmap(problem.state_cost)(times[1:], states[1:])
    return h * jnp.sum(run) + h * jnp.sum(sc) + problem.terminal_cost(states[-1])


def private_cost(problem: Problem, x: Array, theta: Array) -> Array:
    """``h sum L + h sum V + G`` for one agent (no interaction)."""
    return private_cost_from_states(problem, rollout(problem, x, theta), theta)


def agent_cost(problem: Problem, x: Array, theta: Array, a: Array) -> Array:
    """The decoupled primal objective of one agent for dual variables ``a`` (shape (n, r))."""
    states = rollout(problem, x, theta)
    inter = problem.grid.h * jnp.sum(a * step_features(problem, states))
    return private_cost_from_states(problem, states, theta) + inter


def agent_cost_and_features(problem: Problem, x: Array, theta: Array, a: Array) -> tuple[Array, tuple[Array, Array]]:
    """``agent_cost`` and, as auxiliary output, the features ``zeta_k(p(z_k))`` (n, r) of the same rollout and
    whether all its states are finite (for the numerical-fault report)."""
    states = rollout(problem, x, theta)
    feats = step_features(problem, states)
    cost = private_cost_from_states(problem, states, theta) + problem.grid.h * jnp.sum(a * feats)
    return cost, (feats, jnp.all(jnp.isfinite(states)))
