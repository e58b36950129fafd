"""THE per-device program of every backend: a loop over a group of blocks, each block ``vmap``-ed over its agents.

Every backend runs its blocks through :func:`block_program`, so a block's outputs and partial sums are computed by
the same loop body whatever backend, device or group holds it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.extend
import jax.numpy as jnp

from ._blocks import block_partials
from ._protocol import PerAgent


def block_program(fn: PerAgent, n_args: int) -> Callable:
    """``program(count, mask, *agent_args, *shared)``: the first ``count`` blocks of (c, B, ...) arrays, one after
    another, each ``vmap``-ed over its agents; per block the kept outputs and the partial sums. The SAME program
    for every backend: the block count is a runtime argument, so that no compiler simplifies a loop of one
    block, and every block runs the same loop body whatever the number of blocks around it."""

    def program(count, mask, *rest):
        agent_args, shared_args = rest[:n_args], rest[n_args:]

        def block(i, mask, agent_args, shared_args):
            m = jax.lax.dynamic_index_in_dim(mask, i, keepdims=False)
            one = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), agent_args)
            kept, summed, maxed = jax.vmap(lambda *ag: fn(*ag, *shared_args))(*one)
            return kept, block_partials(summed, maxed, m)

        # The block is traced ONCE, for its output shapes and its body together, and the loop runs that jaxpr: a
        # block traced again inside the loop (after an eval_shape for the shapes) doubled every solve's tracing.
        inputs = (jax.ShapeDtypeStruct((), jnp.result_type(count)), mask, agent_args, shared_args)  # i: count's type
        traced, shapes = jax.make_jaxpr(block, return_shape=True)(*inputs)
        run_block = jax.extend.core.jaxpr_as_fun(traced)
        out_def = jax.tree.structure(shapes)

        def body(i, out):
            one = jax.tree.unflatten(out_def, run_block(*jax.tree.leaves((i, mask, agent_args, shared_args))))
            return jax.tree.map(lambda o, r: jax.lax.dynamic_update_index_in_dim(o, r, i, 0), out, one)

        blank = jax.tree.map(lambda s: jnp.zeros((mask.shape[0], *s.shape), s.dtype), shapes)
        return jax.lax.fori_loop(0, count, body, blank)

    return program
