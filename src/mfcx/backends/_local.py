"""The local backend: the blocks on this process's devices (one CPU, ``jax_num_cpu_devices`` CPUs, or GPUs).

The blocks are split into one contiguous group per device (at most one device per block); each device runs its
group as the same single-device program (:mod:`._groups`), all devices at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax

from ._blocks import BlockPlan
from ._groups import GroupedBackend, even_ranges


@dataclass(frozen=True)
class LocalBackend(GroupedBackend):
    """Blocks on the local devices.

    Attributes:
        devices: how many local devices to use (default: all of them, at most one per block).
    """

    devices: int | None = None

    def __post_init__(self) -> None:
        d = self.devices
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or d < 1):
            raise ValueError(f"backend.devices: expected a positive integer or None, got {d!r}")

    def device_count(self, blocks: int) -> int:
        """The number of devices a swarm of ``blocks`` blocks runs on."""
        d = len(jax.devices()) if self.devices is None else min(self.devices, len(jax.devices()))
        return max(1, min(d, blocks))

    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        return even_ranges(plan.blocks, self.device_count(plan.blocks))

    def device(self, group: int) -> jax.Device:
        return jax.devices()[group]
