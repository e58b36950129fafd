"""The local backend: the blocks on this process's devices (one CPU, ``jax_num_cpu_devices`` CPUs, or GPUs).

The blocks are split into D contiguous groups of ``m = ceil(C / D)`` slots, one group per device, and run as ONE
program over a one-axis mesh (``jax.shard_map``: XLA runs the devices' parts at the same time, which separately
dispatched single-device programs on a CPU do not). Each device runs :func:`block_program` over its slots, with
its own count of real blocks (the slots past the last block are never computed), so every block is computed by
the same loop body as on one device, and the partial sums, and with them the iterates, are the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._blocks import BlockPlan
from ._program import block_program
from ._protocol import Backend, PerAgent, Run

AGENTS = "agents"


@dataclass(frozen=True)
class LocalBackend(Backend):
    """Blocks on the local devices.

    Attributes:
        devices: how many local devices to use (default: all of them, at most one per block).
    """

    devices: int | None = None
    programs_outlive_solve = True  # a run is a compiled program over the devices' blocks, holding no state

    def __post_init__(self) -> None:
        d = self.devices
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or d < 1):
            raise ValueError(f"backend.devices: expected a positive integer or None, got {d!r}")

    def device_count(self, blocks: int) -> int:
        """The number of devices a swarm of ``blocks`` blocks runs on."""
        d = len(jax.devices()) if self.devices is None else min(self.devices, len(jax.devices()))
        return max(1, min(d, blocks))

    def _layout(self, plan: BlockPlan) -> tuple[int, int, NamedSharding]:
        """(devices D, slots per device m, the sharding of the slot axis)."""
        d = self.device_count(plan.blocks)
        mesh = jax.make_mesh((d,), (AGENTS,), axis_types=(jax.sharding.AxisType.Explicit,), devices=jax.devices()[:d])
        return d, -(-plan.blocks // d), NamedSharding(mesh, PartitionSpec(AGENTS))

    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        d, m, sharding = self._layout(plan)
        pad = d * m - plan.blocks

        def put(x):
            blocks = plan.split(x)
            if pad:  # slots past the last block: never computed (copies of block 0, to keep the arrays valid)
                blocks = np.concatenate([blocks, np.repeat(blocks[:1], pad, axis=0)])
            return jax.device_put(jnp.asarray(blocks, dtype if blocks.dtype.kind == "f" else None), sharding)

        return jax.tree.map(put, tree)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        return jax.tree.map(lambda x: plan.join(np.asarray(x)[: plan.blocks]), placed)

    def shard_arrays(self, plan: BlockPlan, named: dict[str, object]):
        """One shard per device: its real blocks, copied from that device alone."""
        _, m, _ = self._layout(plan)

        def on_device(x, start: int) -> np.ndarray:
            part = next(s for s in x.addressable_shards if (s.index[0].start or 0) == start)
            return np.asarray(part.data)

        for start in range(0, plan.blocks, m):
            stop = min(start + m, plan.blocks)
            yield (start, stop), {k: plan.rows(on_device(x, start)[: stop - start], start) for k, x in named.items()}

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        d, m, sharding = self._layout(plan)
        mask = np.zeros((d * m, plan.block), bool)
        mask[: plan.blocks] = plan.mask()
        mask = jax.device_put(mask, sharding)
        counts = jax.device_put(np.clip(plan.blocks - m * np.arange(d), 0, m).astype(np.int32), sharding)
        replicated = NamedSharding(sharding.mesh, PartitionSpec())
        program = block_program(fn, len(args))

        def local(count, mask, *rest):
            return program(count[0], mask, *rest)

        specs = (PartitionSpec(AGENTS),) * (2 + len(args)) + (PartitionSpec(),) * len(shared)
        mapped = jax.shard_map(
            local, mesh=sharding.mesh, in_specs=specs, out_specs=PartitionSpec(AGENTS), check_vma=False
        )
        on_all = lambda tree: tuple(jax.device_put(x, replicated) for x in tree)  # noqa: E731
        jitted = jax.jit(mapped, donate_argnums=tuple(2 + i for i in donate))
        compiled = jitted.lower(counts, mask, *args, *on_all(shared)).compile()

        def run(args: tuple, shared: tuple):
            kept, partials = compiled(counts, mask, *args, *on_all(shared))
            return kept, {k: np.asarray(x)[: plan.blocks] for k, x in partials.items()}

        return run
