"""A test double of a distributed backend: the blocks split into several groups ("shards") in this process.

Each shard holds a contiguous range of blocks and runs it on its own, as a worker of a cluster would, all on the
first local device; the partial sums come back shard by shard in block order. A solve gives the same history on
it, to the last bit, as on the local backend: the check that nothing but the per-block partial sums passes
between agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax

from ._blocks import BlockPlan
from ._groups import GroupedBackend, even_ranges


@dataclass(frozen=True)
class InProcessShards(GroupedBackend):
    """The blocks in ``shards`` contiguous groups (at most one per block), each run separately."""

    shards: int = 3

    def __post_init__(self) -> None:
        if isinstance(self.shards, bool) or not isinstance(self.shards, int) or self.shards < 1:
            raise ValueError(f"backend.shards: expected a positive integer, got {self.shards!r}")

    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        return even_ranges(plan.blocks, self.shards)

    def device(self, group: int) -> jax.Device:
        return jax.devices()[0]
