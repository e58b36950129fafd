"""A test double of a distributed backend: the blocks split into several groups ("shards") in this process.

Each shard holds a contiguous range of blocks and runs it on its own, compiled as a single-device program (the
same :func:`block_program` loop body as the local backend), as a worker of a cluster would; the partial sums come
back shard by shard in block order. The shards run one after another, all on the first local device. A solve
gives the same history on it, to the last bit, as on one local device: the check that nothing but the per-block
partial sums passes between agents.
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._blocks import BlockPlan
from ._program import block_program
from ._protocol import Backend, PerAgent, Run


@dataclass(frozen=True)
class Parts:
    """One resident array: its part in each shard (a leaf of the pytrees this backend hands out)."""

    parts: tuple


def _shard(tree: object, i: int) -> object:
    """Shard ``i``'s view of a pytree of resident arrays."""
    return jax.tree.map(lambda p: p.parts[i], tree, is_leaf=lambda x: isinstance(x, Parts))


@dataclass(frozen=True)
class InProcessShards(Backend):
    """The blocks in ``shards`` contiguous groups (at most one per block), each run separately."""

    shards: int = 3

    def __post_init__(self) -> None:
        if isinstance(self.shards, bool) or not isinstance(self.shards, int) or self.shards < 1:
            raise ValueError(f"backend.shards: expected a positive integer, got {self.shards!r}")

    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        """The (start, stop) block range of each shard, as even as possible (none empty)."""
        edges = np.linspace(0, plan.blocks, min(self.shards, plan.blocks) + 1).round().astype(int)
        return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        ranges = self.ranges(plan)

        def put(x):
            blocks = plan.split(x)
            kind = dtype if blocks.dtype.kind == "f" else None
            return Parts(
                tuple(
                    jax.device_put(jnp.asarray(blocks[a:b], kind), jax.devices()[0]) for i, (a, b) in enumerate(ranges)
                )
            )

        return jax.tree.map(put, tree)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        return jax.tree.map(
            lambda p: plan.join(np.concatenate([np.asarray(x) for x in p.parts])),
            placed,
            is_leaf=lambda x: isinstance(x, Parts),
        )

    def shard_arrays(self, plan: BlockPlan, named: dict[str, object]):
        for i, (a, b) in enumerate(self.ranges(plan)):
            yield (a, b), {k: plan.rows(np.asarray(p.parts[i]), a) for k, p in named.items()}

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        ranges = self.ranges(plan)
        n_args = len(args)

        program = block_program(fn, n_args)
        jitted = jax.jit(program, donate_argnums=tuple(2 + i for i in donate))
        masks = [jax.device_put(plan.mask()[a:b], jax.devices()[0]) for i, (a, b) in enumerate(ranges)]
        counts = [jax.device_put(np.int32(b - a), jax.devices()[0]) for i, (a, b) in enumerate(ranges)]

        def on(i: int, tree: tuple) -> tuple:
            return tuple(jax.device_put(x, jax.devices()[0]) for x in tree)

        def compile_shard(i: int):
            return jitted.lower(counts[i], masks[i], *_shard(args, i), *on(i, shared)).compile()

        with ThreadPoolExecutor(max_workers=len(ranges)) as pool:  # XLA compiles outside the GIL
            compiled = list(pool.map(compile_shard, range(len(ranges))))

        def run(args: tuple, shared: tuple):
            outs = [c(counts[i], masks[i], *_shard(args, i), *on(i, shared)) for i, c in enumerate(compiled)]
            kept = jax.tree.map(lambda *xs: Parts(xs), *[o[0] for o in outs])
            partials = {k: np.concatenate([np.asarray(o[1][k]) for o in outs]) for k in outs[0][1]}
            return kept, partials

        return run
