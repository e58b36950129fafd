"""The local backend: the blocks on this process's devices (one CPU, ``jax_num_cpu_devices`` CPUs, or GPUs).

Blocks are spread over ``D`` devices (``jax.shard_map`` over a one-axis mesh; the block count padded to a
multiple of D with fully masked blocks); each device runs its blocks one after another (``lax.map``), each block
``vmap``-ed over its agents. With one device it is the same program on a mesh of one.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._blocks import BlockPlan, block_partials
from ._protocol import Backend, PerAgent, Run

AGENTS = "agents"


@dataclass(frozen=True)
class LocalBackend(Backend):
    """Blocks on the local devices.

    Attributes:
        devices: how many local devices to use (default: all of them, at most one per block).
    """

    devices: int | None = None

    def __post_init__(self) -> None:
        if self.devices is not None and (
            isinstance(self.devices, bool) or not isinstance(self.devices, int) or self.devices < 1
        ):
            raise ValueError(f"backend.devices: expected a positive integer or None, got {self.devices!r}")

    def device_count(self, blocks: int) -> int:
        d = len(jax.devices()) if self.devices is None else min(self.devices, len(jax.devices()))
        return max(1, min(d, blocks))

    # the block-level methods, shared with backends that hold several groups of blocks
    def place_blocks(self, blocks: int, tree: object, dtype=None) -> object:
        """A pytree of (c, B, ...) numpy blocks -> device arrays (c padded to a multiple of the device count)."""
        d = self.device_count(blocks)
        sharding = NamedSharding(self._mesh(d), PartitionSpec(AGENTS))
        pad = -blocks % d

        def put(x):
            x = np.asarray(x)
            if pad:
                x = np.concatenate([x, np.repeat(x[:1], pad, axis=0)])
            return jax.device_put(jnp.asarray(x, dtype=dtype if np.asarray(x).dtype.kind == "f" else None), sharding)

        return jax.tree.map(put, tree)

    def prepare_blocks(
        self, blocks: int, mask: np.ndarray, fn: PerAgent, args: tuple, shared: tuple, donate: tuple[int, ...] = ()
    ) -> Run:
        d = self.device_count(blocks)
        mesh = self._mesh(d)
        # padding blocks (copies of block 0 in the arguments) are masked out entirely
        placed_mask = jax.device_put(_pad_mask(mask, -blocks % d), NamedSharding(mesh, PartitionSpec(AGENTS)))
        replicated = NamedSharding(mesh, PartitionSpec())

        def local(mask, *rest):
            agent_args, shared_args = rest[: len(args)], rest[len(args) :]

            def block(xs):
                m, *a = xs
                kept, summed, maxed = jax.vmap(lambda *ag: fn(*ag, *shared_args))(*a)
                return kept, block_partials(summed, maxed, m)

            return jax.lax.map(block, (mask, *agent_args))

        specs = (PartitionSpec(AGENTS),) * (1 + len(args)) + (PartitionSpec(),) * len(shared)
        mapped = jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(AGENTS), check_vma=False)
        shared = tuple(jax.device_put(s, replicated) for s in shared)
        compiled = (
            jax.jit(mapped, donate_argnums=tuple(1 + i for i in donate)).lower(placed_mask, *args, *shared).compile()
        )

        def run(args: tuple, shared: tuple):
            shared = tuple(jax.device_put(s, replicated) for s in shared)
            kept, partials = compiled(placed_mask, *args, *shared)
            return kept, {k: np.asarray(x)[:blocks] for k, x in partials.items()}

        return run

    # the Backend protocol
    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        return self.place_blocks(plan.blocks, jax.tree.map(plan.split, tree), dtype)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        return jax.tree.map(lambda x: plan.join(np.asarray(x)[: plan.blocks]), placed)

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        return self.prepare_blocks(plan.blocks, plan.mask(), fn, args, shared, donate)

    @staticmethod
    def _mesh(d: int) -> jax.sharding.Mesh:
        return jax.make_mesh((d,), (AGENTS,), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:d])


def _pad_mask(mask: np.ndarray, pad: int) -> np.ndarray:
    return np.concatenate([mask, np.zeros((pad, *mask.shape[1:]), bool)])
