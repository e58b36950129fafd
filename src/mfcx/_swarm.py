"""The agent axis: packing agents into chunks and device lanes, batched per-agent work, and THE reduction.

Agents are independent given ``a``, so all per-agent work is ``vmap`` over a lane axis of ``M = D * B``
agents (B per device, D devices), scanned (``lax.map``) over ``C`` chunks so that memory stays bounded for
any N. Packed arrays have shape (C, M, ...); the lane axis is sharded over the devices when there are
several (``jax_num_cpu_devices`` on a CPU, or several GPUs). Padding lanes hold copies of agent 0 and are
masked out of every reduction. The only cross-agent quantity is the mean over agents,
:meth:`AgentLayout.mean`: this is where a multi-host backend would all-reduce.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import NamedSharding, PartitionSpec

from . import _validate as v


@dataclass(frozen=True)
class AgentLayout:
    """How N agents are laid out as (chunks, lanes): ``lanes = devices * chunk_per_device``."""

    n_agents: int
    chunks: int
    lanes: int
    devices: int

    @staticmethod
    def plan(n_agents: int, chunk: int = 256, devices: int | None = None) -> AgentLayout:
        """Choose a layout: at most ``chunk`` agents per device per chunk, all local devices by default."""
        n_agents = v.positive_int("agents", n_agents)
        chunk = v.positive_int("chunk", chunk)
        d = len(jax.devices()) if devices is None else devices
        d = max(1, min(d, n_agents))
        per_device = min(chunk, -(-n_agents // d))
        lanes = d * per_device
        return AgentLayout(n_agents=n_agents, chunks=-(-n_agents // lanes), lanes=lanes, devices=d)

    @property
    def padded(self) -> int:
        return self.chunks * self.lanes

    def sharding(self) -> NamedSharding | None:
        if self.devices == 1:
            return None
        mesh = jax.make_mesh(
            (self.devices,),
            ("agents",),
            axis_types=(jax.sharding.AxisType.Auto,),
            devices=jax.devices()[: self.devices],
        )
        return NamedSharding(mesh, PartitionSpec(None, "agents"))

    def pack(self, arr: np.ndarray | Array, dtype=None) -> Array:
        """(N, ...) -> (C, M, ...), padded with copies of agent 0, placed on the devices."""
        arr = np.asarray(arr)
        if arr.shape[0] != self.n_agents:
            raise ValueError(f"agents: expected {self.n_agents} rows, got {arr.shape[0]}")
        pad = self.padded - self.n_agents
        if pad:
            arr = np.concatenate([arr, np.repeat(arr[:1], pad, axis=0)])
        out = jnp.asarray(arr.reshape(self.chunks, self.lanes, *arr.shape[1:]), dtype=dtype)
        sh = self.sharding()
        return out if sh is None else jax.device_put(out, sh)

    def unpack(self, arr: Array) -> np.ndarray:
        """(C, M, ...) -> (N, ...) as a numpy array."""
        arr = np.asarray(arr)
        return arr.reshape(self.padded, *arr.shape[2:])[: self.n_agents]

    def mask(self) -> Array:
        """(C, M) booleans: True on real agents."""
        m = (np.arange(self.padded) < self.n_agents).reshape(self.chunks, self.lanes)
        out = jnp.asarray(m)
        sh = self.sharding()
        return out if sh is None else jax.device_put(out, sh)

    def mean(self, values: Array, mask: Array) -> Array:
        """The mean over real agents of per-agent ``values`` of shape (C, M, ...): the one reduction over agents."""
        w = mask.astype(values.dtype).reshape(mask.shape + (1,) * (values.ndim - 2))
        return jnp.sum(values * w, axis=(0, 1)) / self.n_agents

    def sum(self, values: Array, mask: Array) -> Array:
        w = mask.astype(values.dtype).reshape(mask.shape + (1,) * (values.ndim - 2))
        return jnp.sum(values * w, axis=(0, 1))

    def max(self, values: Array, mask: Array) -> Array:
        return jnp.max(jnp.where(mask.reshape(mask.shape + (1,) * (values.ndim - 2)), values, -jnp.inf))


def per_agent(fn: Callable, *packed: Array, shared: tuple = ()) -> object:
    """Apply ``fn(*agent_args, *shared)`` to every agent: ``vmap`` over lanes, ``lax.map`` over chunks."""

    def chunk(args):
        return jax.vmap(lambda *a: fn(*a, *shared))(*args)

    return jax.lax.map(chunk, packed)
