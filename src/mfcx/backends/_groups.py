"""Backends that hold the blocks in contiguous groups, each group compiled and run as ONE single-device program.

Every group runs the same program (``lax.map`` over its blocks, ``vmap`` over a block's agents) on one device,
whatever the number of groups and devices, so the per-block results, and with them the partial sums, are the
same bits on any of these backends. Groups on different devices run at the same time (JAX dispatches
asynchronously; all groups are dispatched before any result is read).
"""

from __future__ import annotations

import abc
import itertools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._blocks import BlockPlan, block_partials
from ._protocol import Backend, PerAgent, Run


@dataclass(frozen=True)
class Parts:
    """One resident array: its part in each group (a leaf of the pytrees these backends hand out)."""

    parts: tuple


def even_ranges(blocks: int, groups: int) -> list[tuple[int, int]]:
    """``blocks`` blocks in at most ``groups`` contiguous ranges as even as possible (none empty)."""
    edges = np.linspace(0, blocks, min(groups, blocks) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]


def _group(tree: object, i: int) -> object:
    return jax.tree.map(lambda p: p.parts[i], tree, is_leaf=lambda x: isinstance(x, Parts))


def block_program(fn: PerAgent, n_args: int) -> Callable:
    """``program(count, mask, *agent_args, *shared)``: the first ``count`` blocks of (c, B, ...) arrays, one after
    another, each ``vmap``-ed over its agents; per block the kept outputs and the partial sums. The SAME program
    for every backend: the block count is a runtime argument, so that no compiler simplifies a loop of one
    block, and every block runs the same loop body whatever the number of blocks around it."""

    def program(count, mask, *rest):
        agent_args, shared_args = rest[:n_args], rest[n_args:]

        def block(i):
            m = jax.lax.dynamic_index_in_dim(mask, i, keepdims=False)
            one = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False), agent_args)
            kept, summed, maxed = jax.vmap(lambda *ag: fn(*ag, *shared_args))(*one)
            return kept, block_partials(summed, maxed, m)

        def body(i, out):
            return jax.tree.map(lambda o, r: jax.lax.dynamic_update_index_in_dim(o, r, i, 0), out, block(i))

        blank = jax.tree.map(lambda s: jnp.zeros((mask.shape[0], *s.shape), s.dtype), jax.eval_shape(block, 0))
        return jax.lax.fori_loop(0, count, body, blank)

    return program


class GroupedBackend(Backend):
    """The blocks in the groups of :meth:`ranges`, group ``i`` on :meth:`device` ``i``."""

    @abc.abstractmethod
    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        """The (start, stop) block range of each group."""

    @abc.abstractmethod
    def device(self, group: int) -> jax.Device:
        """The device that holds and runs group ``group``."""

    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        ranges = self.ranges(plan)

        def put(x):
            blocks = plan.split(x)
            kind = dtype if blocks.dtype.kind == "f" else None
            return Parts(
                tuple(jax.device_put(jnp.asarray(blocks[a:b], kind), self.device(i)) for i, (a, b) in enumerate(ranges))
            )

        return jax.tree.map(put, tree)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        return jax.tree.map(
            lambda p: plan.join(np.concatenate([np.asarray(x) for x in p.parts])),
            placed,
            is_leaf=lambda x: isinstance(x, Parts),
        )

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        ranges = self.ranges(plan)
        n_args = len(args)

        program = block_program(fn, n_args)
        jitted = jax.jit(program, donate_argnums=tuple(2 + i for i in donate))
        masks = [jax.device_put(plan.mask()[a:b], self.device(i)) for i, (a, b) in enumerate(ranges)]
        counts = [jax.device_put(np.int32(b - a), self.device(i)) for i, (a, b) in enumerate(ranges)]

        def on(i: int, tree: tuple) -> tuple:
            return tuple(jax.device_put(x, self.device(i)) for x in tree)

        def compile_group(i: int):
            return jitted.lower(counts[i], masks[i], *_group(args, i), *on(i, shared)).compile()

        with ThreadPoolExecutor(max_workers=len(ranges)) as pool:  # XLA compiles outside the GIL
            compiled = list(pool.map(compile_group, range(len(ranges))))

        def run(args: tuple, shared: tuple):
            outs = [
                c(counts[i], masks[i], *_group(args, i), *on(i, shared)) for i, c in enumerate(compiled)
            ]  # all dispatched
            kept = jax.tree.map(lambda *xs: Parts(xs), *[o[0] for o in outs])
            partials = {k: np.concatenate([np.asarray(o[1][k]) for o in outs]) for k in outs[0][1]}
            return kept, partials

        return run
