"""The interaction term, exact and expanded (paper eqs. mean_field_interaction and kernel_approximation).

For positions ``p_1 .. p_N`` at one time step:

* exact:    ``F = 1/2 (1/N^2) sum_i sum_j K(p_i, p_j)``;
* expanded: ``F_r = 1/2 c^T K_r c`` with ``c = (1/N) sum_i zeta(p_i)``.

Which pairs count is one explicit choice, ``pairs`` (:data:`PAIRS`), the same in every function that sums
pairs (here, :func:`mfcx.coupled_objective`, :func:`mfcx.exact_objective` and :class:`mfcx.Coupled`):

* ``"all"`` (default): ``1/2 (1/N^2) sum_{i,j}``, self-pairs included: the paper's objective and PROBLEMS.md,
  and what the expansion ``1/2 c^T K_r c`` computes;
* ``"distinct"``: ``1/2 (1/N^2) sum_{i != j}``: the paper's objective with the self-pairs removed (the same
  normaliser, so it differs from ``"all"`` by exactly ``1/(2N^2) sum_i K(p_i, p_i)``);
* ``"unbiased"``: ``1/2 (1/(N(N-1))) sum_{i != j}``: the U-statistic, an unbiased estimate of the mean-field
  interaction ``1/2 E K(x, y)`` for independent agents; it is ``N/(N-1)`` times ``"distinct"``.

The exact sum is evaluated in (block x block) tiles, rows by ``lax.map`` and columns by ``lax.scan``, so its
memory is O(N * dim + block^2) whatever N; its gradient ``dF/dp_i = (1/N^2) sum_j grad_1 K(p_i, p_j)`` (K is
symmetric) comes from the same pass and is wired in as a custom VJP, so ``jax.grad`` of anything built on
:func:`exact_interaction` never materialises an N x N array.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._config import PAIRS
from ._features import KernelExpansion
from ._kernels import Kernel

DEFAULT_BLOCK = 1024
Pairs = Literal["all", "distinct", "unbiased"]


def check_pairs(pairs: object, name: str = "pairs") -> str:
    """``pairs`` if it is one of :data:`PAIRS`, else a ValueError naming ``name``."""
    if not isinstance(pairs, str) or pairs not in PAIRS:
        raise ValueError(f"{name}: expected one of {', '.join(PAIRS)}, got {pairs!r}")
    return pairs


def pair_normaliser(n: int, pairs: str) -> float:
    """The factor in front of the pair sum: ``1/N^2`` for "all" and "distinct", ``1/(N(N-1))`` for "unbiased"."""
    check_pairs(pairs)
    return 1.0 / (n * max(n - 1, 1)) if pairs == "unbiased" else 1.0 / (n * n)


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


def exact_interaction_value_and_grad(
    kernel: Kernel, positions: Array, *, block: int = DEFAULT_BLOCK, pairs: Pairs = "all"
) -> tuple[Array, Array]:
    """``F`` and ``dF/dp`` (shape (N, dim)) of the exact interaction at one time step, in one tiled pass.

    ``pairs``: which pairs count and how they are normalised ("all", "distinct", "unbiased": module docstring).
    """
    positions = jnp.asarray(positions)
    n = positions.shape[0]
    s, g = _pair_sums(kernel, positions, block, include_self=check_pairs(pairs) == "all")
    c = pair_normaliser(n, pairs)
    return 0.5 * c * jnp.sum(s), c * g


def exact_interaction(kernel: Kernel, positions: Array, *, block: int = DEFAULT_BLOCK, pairs: Pairs = "all") -> Array:
    """The exact interaction ``F`` at one time step for positions of shape (N, dim); differentiable.

    ``pairs``: "all" (``1/(2N^2) sum_{i,j}``, the default and the paper's), "distinct" (``1/(2N^2) sum_{i!=j}``)
    or "unbiased" (``1/(2N(N-1)) sum_{i!=j}``). ``jax.grad`` through it uses the tiled gradient (custom VJP), so
    memory stays O(N * dim + block^2).
    """
    check_pairs(pairs)

    @jax.custom_vjp
    def f(p):
        return exact_interaction_value_and_grad(kernel, p, block=block, pairs=pairs)[0]

    def fwd(p):
        val, grad = exact_interaction_value_and_grad(kernel, p, block=block, pairs=pairs)
        return val, grad

    def bwd(grad, ct):
        return (ct * grad,)

    f.defvjp(fwd, bwd)
    return f(jnp.asarray(positions))


def mean_features(expansion: KernelExpansion, positions: Array, k: int | Array | None = None) -> Array:
    """``c = (1/N) sum_i zeta_k(p_i)`` for positions of shape (N, dim)."""
    return jnp.mean(jax.vmap(lambda x: expansion.zeta(x, k))(positions), axis=0)


def expanded_interaction(
    expansion: KernelExpansion, positions: Array, k: int | Array | None = None, *, pairs: Pairs = "all"
) -> Array:
    """The expanded interaction at time step ``k`` (O(N r)): ``F_r = 1/2 c^T K_r c`` for ``pairs="all"``."""
    feats = jax.vmap(lambda x: expansion.zeta(x, k))(jnp.asarray(positions))
    return expanded_pair_sum(feats, expansion.K_r, pairs)


def expanded_pair_sum(feats: Array, K_r: Array, pairs: Pairs = "all") -> Array:
    """``sum_k F_r,k`` from the features of N agents, shape (N, r) for one step or (N, n, r) for n steps.

    "all": ``1/2 c_k^T K_r c_k`` with ``c_k`` the mean features; "distinct" and "unbiased" first remove the
    self-pairs ``zeta_i^T K_r zeta_i`` from ``N^2 c_k^T K_r c_k`` (still O(N r)), with the normalisers of
    :func:`exact_interaction`.
    """
    check_pairs(pairs)
    n = feats.shape[0]
    c = jnp.mean(feats, axis=0)
    total = jnp.sum(c * (c @ K_r))  # sum over steps of (1/N^2) sum_{i,j} zeta_i^T K_r zeta_j
    if pairs == "all":
        return 0.5 * total
    self_sum = jnp.sum(feats * (feats @ K_r))  # sum over steps of sum_i zeta_i^T K_r zeta_i
    return 0.5 * pair_normaliser(n, pairs) * (n * n * total - self_sum)


def same_step_pairs(rng: np.random.Generator, n_agents: int, n_steps: int, n: int) -> tuple[np.ndarray, ...]:
    """``n`` index triples ``(i, j, k)`` drawn uniformly: two different agents ``i != j`` of ``n_agents`` at one
    step ``k`` of ``n_steps`` (the pairs the certificate measures, and :func:`mfcx.swarm_pairs` fits on)."""
    i = rng.integers(0, n_agents, n)
    j = (i + rng.integers(1, n_agents, n)) % n_agents
    return i, j, rng.integers(0, n_steps, n)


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
    i, j, k = same_step_pairs(rng, n_agents, n_steps, pairs)
    sub = None if n_agents <= max_agents_exact else np.sort(rng.choice(n_agents, max_agents_exact, replace=False))

    agents = positions if sub is None else positions[jnp.asarray(sub)]
    # the pairs by step, in slots padded to the busiest step's count: each step's features are then evaluated
    # with that step's maps gathered once (a per-step refit's W_k gathered per pair: 0.6-1.0 s for 20,000 pairs
    # at 20 agents, against 0.07-0.19 s now, measured on the 2-core CPU)
    counts = np.bincount(k, minlength=n_steps)
    width = max(int(counts.max()), 1)
    order = np.argsort(k, kind="stable")
    slot = np.arange(pairs) - np.repeat(np.cumsum(counts) - counts, counts)
    bucket = np.zeros((2, n_steps, width), np.int32)  # agent indices (fewer than 2**31 agents)
    bucket[0, k[order], slot], bucket[1, k[order], slot] = i[order], j[order]
    used = np.zeros((n_steps, width), bool)
    used[k[order], slot] = True
    got = _error_measures(kernel, expansion, positions, agents, jnp.asarray(bucket), jnp.asarray(used), block=block)
    pair_rel, max_abs, rel_mean, rel_max = np.asarray(got).tolist()
    return {
        "pair_rel_error": pair_rel,
        "pair_max_abs_error": max_abs / max(kernel.weight, 1e-300),
        "interaction_rel_error_mean": rel_mean,
        "interaction_rel_error_max": rel_max,
    }


# One program for every call (op by op, the same work took 2-4x longer: every primitive compiled and dispatched on
# its own). The expansion is an argument, not a constant of the program: a solve checks each expansion of the same
# shapes (its checks on target, a refit's landmarks of a second seed) with the program it compiled once, and a
# refit's per-step landmarks are not baked into the program as constants.
@eqx.filter_jit
def _error_measures(
    kernel: Kernel, expansion: KernelExpansion, positions: Array, agents: Array, bucket: Array, used: Array, *, block
) -> Array:
    """(pair relative error, largest pair error, mean and max per-step relative interaction error) of
    :func:`kernel_relative_error`: the pairs ``bucket[:, k]`` (agent indices, ``used`` where a slot holds one) of
    ``positions`` at each step k, and the per-step interaction of ``agents``."""

    def per_step(step):
        x, y = positions[bucket[0, step], step], positions[bucket[1, step], step]
        exact = jax.vmap(kernel)(x, y)
        diff = jnp.where(used[step], jax.vmap(lambda p, q: expansion.kernel(p, q, step + 1))(x, y) - exact, 0.0)
        p = agents[:, step]
        f_exact, f_r = exact_interaction(kernel, p, block=block), expanded_interaction(expansion, p, step + 1)
        return jnp.sum(jnp.where(used[step], exact, 0.0) ** 2), jnp.sum(diff**2), jnp.max(jnp.abs(diff)), f_exact, f_r

    exact2, diff2, max_abs, f_exact, f_r = jax.lax.map(per_step, jnp.arange(agents.shape[1]))
    rel = jnp.abs(f_r - f_exact) / jnp.maximum(jnp.abs(f_exact), 1e-300)
    pair_rel = jnp.sqrt(jnp.sum(diff2)) / jnp.maximum(jnp.sqrt(jnp.sum(exact2)), 1e-300)
    return jnp.stack([pair_rel, jnp.max(max_abs), jnp.mean(rel), jnp.max(rel)])
