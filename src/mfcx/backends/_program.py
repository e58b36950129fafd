"""THE per-device program of every backend: a loop over a group of blocks, each block ``vmap``-ed over its agents.

Every backend runs its blocks through :func:`block_program`, so a block's outputs and partial sums are computed by
the same loop body whatever backend, device or group holds it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.extend
import jax.numpy as jnp

from ._blocks import block_partials
from ._protocol import PerAgent


@dataclass(frozen=True)
class Packed:
    """A per-agent function many of whose agents are idle: ``moving(*agent_args, *shared)`` (a boolean) says
    whether ``fn`` may change an agent, and an idle agent's kept outputs are ``idle(*agent_args, *shared)`` (what
    ``fn`` returns for it, bit for bit: an agent within its solver's tol, :attr:`mfcx.PrimalSolver.skips_stopped`).

    :func:`block_program` runs it packed: in each group of blocks, the moving agents are gathered into the first
    blocks (in agent order), ``fn`` runs on those blocks only, and every agent's kept outputs go back to its own
    place. A block of idle agents then costs one ``moving`` per agent instead of ``fn`` on the slowest of them,
    and the result does not depend on which agents share a block (each agent's ``fn`` depends on the agent alone).
    Its run returns no partial sums: measure the agents in a pass of their own, over the unpacked blocks, so the
    reduction keeps its one order.
    """

    fn: PerAgent
    moving: Callable[..., object]
    idle: Callable[..., object]

    def __call__(self, *args):
        return self.fn(*args)


def _packed_program(fn: Packed, n_args: int) -> Callable:
    """The program of a :class:`Packed` function: ``(count, mask, *agent_args, *shared) -> (kept, {})``."""

    def program(count, mask, *rest):
        agent_args, shared_args = rest[:n_args], rest[n_args:]
        slots, size = mask.shape
        at = lambda tree, i: jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), tree)  # noqa: E731

        def flag(i, flags):  # block by block: the memory of one block's gradients, not the group's
            moving = jax.vmap(lambda *ag: fn.moving(*ag, *shared_args))(*at(agent_args, i))
            return jax.lax.dynamic_update_index_in_dim(flags, moving & at(mask, i), i, 0)

        flags = jax.lax.fori_loop(0, count, flag, jnp.zeros((slots, size), bool)).reshape(-1)
        order = jnp.argsort(~flags, stable=True)  # the moving agents first, each set in agent order
        back = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
        regroup = lambda x, idx: x.reshape(slots * size, *x.shape[2:])[idx].reshape(x.shape)  # noqa: E731
        packed = jax.tree.map(lambda x: regroup(x, order), agent_args)
        kept = jax.vmap(jax.vmap(lambda *ag: fn.idle(*ag, *shared_args)))(*packed)
        busy = (jnp.sum(flags, dtype=jnp.int32) + size - 1) // size  # blocks holding a moving agent, once packed

        def body(i, out):
            done = jax.vmap(lambda *ag: fn.fn(*ag, *shared_args)[0])(*at(packed, i))
            return jax.tree.map(lambda o, r: jax.lax.dynamic_update_index_in_dim(o, r, i, 0), out, done)

        kept = jax.lax.fori_loop(0, busy, body, kept)
        return jax.tree.map(lambda x: regroup(x, back), kept), {}

    return program


def block_program(fn: PerAgent, n_args: int) -> Callable:
    """``program(count, mask, *agent_args, *shared)``: the first ``count`` blocks of (c, B, ...) arrays, one after
    another, each ``vmap``-ed over its agents; per block the kept outputs and the partial sums. The SAME program
    for every backend: the block count is a runtime argument, so that no compiler simplifies a loop of one
    block, and every block runs the same loop body whatever the number of blocks around it. A :class:`Packed`
    function runs packed (see there)."""
    if isinstance(fn, Packed):
        return _packed_program(fn, n_args)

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
