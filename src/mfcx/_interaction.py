"""The interaction term, exact and expanded (paper eqs. mean_field_interaction and kernel_approximation).

For positions ``p_1 .. p_N`` at one time step:

* exact:    ``F = 1/2 (1/N^2) sum_i sum_j K(p_i, p_j)`` (self-pairs included, PROBLEMS.md), or with
  ``include_self=False`` the unbiased ``1/2 (1/(N(N-1))) sum_{i != j} K(p_i, p_j)``;
* expanded: ``F_r = 1/2 c^T K_r c`` with ``c = (1/N) sum_i zeta(p_i)``.

The exact sum is evaluated in (block x block) tiles, rows by ``lax.map`` and columns by ``lax.scan``, so its
memory is O(N * dim + block^2) whatever N; its gradient ``dF/dp_i = (1/N^2) sum_j grad_1 K(p_i, p_j)`` (K is
symmetric) comes from the same pass and is wired in as a custom VJP, so ``jax.grad`` of anything built on
:func:`exact_interaction` never materialises an N x N array.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._features import KernelExpansion
from ._kernels import Kernel

DEFAULT_BLOCK = 1024


def _pair_sums(
    kernel: Callable[[Array, Array], Array], p: Array, block: int, include_self: bool
) -> tuple[Array, Array]:
    """Row sums ``s_i = sum_j K(p_i, p_j)`` and ``g_i = sum_j grad_1 K(p_i, p_j)``, tiled.

    Pairs with ``i == j`` are skipped when ``include_self`` is False.
    """
    n, dim = p.shape
    block = max(1, min(block, n))
    nb = -(-n // block)
    pad = nb * block - n
    pp = jnp.concatenate([p, jnp.zeros((pad, dim), p.dtype)]).reshape(nb, block, dim)
    valid = (jnp.arange(nb * block) < n).reshape(nb, block)
    index = jnp.arange(nb * block).reshape(nb, block)

    def row_block(args):
        rows, row_idx = args

        def col_block(carry, cols):
            s, g = carry
            cp, cvalid, cidx = cols
            mask = jnp.broadcast_to(cvalid[None, :], (block, block))
            if not include_self:
                mask = mask & (row_idx[:, None] != cidx[None, :])
            ds, dg = kernel.block_sums(rows, cp, mask)
            return (s + ds, g + dg), None

        init = (jnp.zeros(block, p.dtype), jnp.zeros((block, dim), p.dtype))
        (s, g), _ = jax.lax.scan(col_block, init, (pp, valid, index))
        return s, g

    s, g = jax.lax.map(row_block, (pp, index))
    return s.reshape(-1)[:n], g.reshape(-1, dim)[:n]


def _normaliser(n: int, include_self: bool) -> float:
    return 1.0 / (n * n) if include_self else 1.0 / (n * max(n - 1, 1))


def exact_interaction_value_and_grad(
    kernel: Kernel, positions: Array, *, block: int = DEFAULT_BLOCK, include_self: bool = True
) -> tuple[Array, Array]:
    """``F`` and ``dF/dp`` (shape (N, dim)) of the exact interaction at one time step, in one tiled pass."""
    positions = jnp.asarray(positions)
    n = positions.shape[0]
    s, g = _pair_sums(kernel, positions, block, include_self)
    c = _normaliser(n, include_self)
    return 0.5 * c * jnp.sum(s), c * g


def exact_interaction(
    kernel: Kernel, positions: Array, *, block: int = DEFAULT_BLOCK, include_self: bool = True
) -> Array:
    """The exact interaction ``F`` at one time step for positions of shape (N, dim); differentiable.

    ``jax.grad`` through it uses the tiled gradient (custom VJP), so memory stays O(N * dim + block^2).
    """

    @jax.custom_vjp
    def f(p):
        return exact_interaction_value_and_grad(kernel, p, block=block, include_self=include_self)[0]

    def fwd(p):
        val, grad = exact_interaction_value_and_grad(kernel, p, block=block, include_self=include_self)
        return val, grad

    def bwd(grad, ct):
        return (ct * grad,)

    f.defvjp(fwd, bwd)
    return f(jnp.asarray(positions))


def mean_features(expansion: KernelExpansion, positions: Array, k: int | Array | None = None) -> Array:
    """``c = (1/N) sum_i zeta_k(p_i)`` for positions of shape (N, dim)."""
    return jnp.mean(jax.vmap(lambda x: expansion.zeta(x, k))(positions), axis=0)


def expanded_interaction(expansion: KernelExpansion, positions: Array, k: int | Array | None = None) -> Array:
    """The expanded interaction ``F_r = 1/2 c^T K_r c`` at time step ``k`` (O(N r))."""
    c = mean_features(expansion, positions, k)
    return 0.5 * c @ (expansion.K_r @ c)


def kernel_relative_error(
    kernel: Kernel,
    expansion: KernelExpansion,
    positions: Array,
    *,
    pairs: int = 20_000,
    seed: int = 0,
    max_agents_exact: int = 2_000,
    block: int = DEFAULT_BLOCK,
) -> dict[str, float]:
    """How well ``K_r`` matches ``K`` along trajectories.

    Args:
        positions: (N, n, dim) positions of N agents at time steps 1..n (step k uses centre ``m_k``).
        pairs: number of (i, j, k) triples sampled uniformly, i != j, both agents at the same step k.
        max_agents_exact: the per-step interaction error uses at most this many agents (a fixed subsample).
    Returns:
        ``pair_rel_error``: ||K_r - K|| / ||K|| over the sampled pairs (Euclidean norms);
        ``pair_max_abs_error``: the largest |K_r - K| over them, relative to the kernel's weight;
        ``interaction_rel_error_mean`` / ``_max``: |F_r - F| / |F| per time step, mean and max over steps.
    """
    positions = jnp.asarray(positions)
    n_agents, n_steps, _ = positions.shape
    if n_agents < 2:
        raise ValueError(f"positions: expected at least 2 agents, got {n_agents}")
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n_agents, pairs)
    j = (i + rng.integers(1, n_agents, pairs)) % n_agents
    k = rng.integers(0, n_steps, pairs)
    x, y = positions[i, k], positions[j, k]
    exact = jax.vmap(kernel)(x, y)
    approx = jax.vmap(expansion.kernel)(x, y, jnp.asarray(k) + 1)
    diff = approx - exact
    sub = (
        positions
        if n_agents <= max_agents_exact
        else positions[np.sort(rng.choice(n_agents, max_agents_exact, replace=False))]
    )

    def per_step(step):
        p = sub[:, step]
        return exact_interaction(kernel, p, block=block), expanded_interaction(expansion, p, step + 1)

    f_exact, f_r = jax.lax.map(per_step, jnp.arange(n_steps))
    rel = jnp.abs(f_r - f_exact) / jnp.maximum(jnp.abs(f_exact), 1e-300)
    return {
        "pair_rel_error": float(jnp.linalg.norm(diff) / jnp.maximum(jnp.linalg.norm(exact), 1e-300)),
        "pair_max_abs_error": float(jnp.max(jnp.abs(diff)) / max(kernel.weight, 1e-300)),
        "interaction_rel_error_mean": float(jnp.mean(rel)),
        "interaction_rel_error_max": float(jnp.max(rel)),
    }
