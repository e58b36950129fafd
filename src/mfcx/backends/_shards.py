"""A test double of a distributed backend: the blocks split into several groups ("shards") in this process.

Each shard holds a contiguous range of blocks and runs them on its own (a :class:`LocalBackend` on one device,
compiled for that shard's shapes), as a worker of a cluster would; the partial sums come back shard by shard in
block order. A solve gives the same history on it, to the last bit, as on the local backend: the check that
nothing but the per-block partial sums crosses between agents.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import jax
import numpy as np

from ._blocks import BlockPlan
from ._local import LocalBackend
from ._protocol import Backend, PerAgent, Run


@dataclass(frozen=True)
class InProcessShards(Backend):
    """The blocks in ``shards`` contiguous groups, each run separately (at most one group per block)."""

    shards: int = 3
    worker: LocalBackend = field(default_factory=lambda: LocalBackend(devices=1))

    def __post_init__(self) -> None:
        if isinstance(self.shards, bool) or not isinstance(self.shards, int) or self.shards < 1:
            raise ValueError(f"backend.shards: expected a positive integer, got {self.shards!r}")

    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        """The (start, stop) block range of each shard, as even as possible."""
        s = min(self.shards, plan.blocks)
        edges = np.linspace(0, plan.blocks, s + 1).round().astype(int)
        return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        ranges = self.ranges(plan)

        def put(x):
            blocks = plan.split(x)
            return Parts(tuple(self.worker.place_blocks(b - a, blocks[a:b], dtype) for a, b in ranges))

        return jax.tree.map(put, tree)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        sizes = [b - a for a, b in self.ranges(plan)]
        return jax.tree.map(
            lambda p: plan.join(np.concatenate([np.asarray(x)[:n] for x, n in zip(p.parts, sizes, strict=True)])),
            placed,
        )

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        mask = plan.mask()
        ranges = self.ranges(plan)
        runs = [
            self.worker.prepare_blocks(b - a, mask[a:b], fn, _shard(args, i), shared, donate)
            for i, (a, b) in enumerate(ranges)
        ]

        def run(args: tuple, shared: tuple):
            outs = [r(_shard(args, i), shared) for i, r in enumerate(runs)]
            kept = jax.tree.map(lambda *xs: Parts(xs), *[o[0] for o in outs])
            partials = {k: np.concatenate([o[1][k] for o in outs]) for k in outs[0][1]}
            return kept, partials

        return run


@dataclass(frozen=True)
class Parts:
    """One resident array of the shards: its part on each shard (a leaf of the pytrees the backend hands out)."""

    parts: tuple


def _shard(tree: object, i: int) -> object:
    """Shard ``i``'s view of a pytree of resident arrays."""
    return jax.tree.map(lambda p: p.parts[i], tree, is_leaf=lambda x: isinstance(x, Parts))
