"""Blocks of agents and THE reduction over agents: the one place where agents meet.

Agents are independent given the broadcast quantities (``a``, ``K_r c``), so all per-agent work is a function of
ONE agent, batched with ``vmap`` over a block of ``B`` agents. A swarm of N agents is ``C = ceil(N / B)`` blocks;
the last is padded with copies of agent 0, masked out of every reduction. The plan depends on N and the block
size only, never on the machine, so that any backend (one device, several, several processes or hosts) computes
the same blocks.

A reduction is two steps, both defined here and nowhere else:
  1. :func:`block_partials`: inside a block, the masked sum (and max) over its B agents;
  2. :func:`combine`: across blocks, on the host, over the C partials in block order.
Each block's partial is the same computation wherever it runs, and the host sums them in one fixed order, so
a solve gives the same history to the last bit whatever the backend and however it distributes the blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import _validate as v
from .._config import AGENT_CHUNK

MIN_BLOCKS = 2  # a small swarm still makes two blocks, so that two devices (the 2-core default) share it


@dataclass(frozen=True)
class BlockPlan:
    """N agents as ``blocks`` blocks of ``block`` agents (the last one padded).

    Attributes:
        n_agents: N.
        block: agents per block B = ``ceil(N / max(MIN_BLOCKS, ceil(N / chunk)))``: as few blocks as ``chunk``
            allows, and at least :data:`MIN_BLOCKS`, as equal as they can be (1,000 agents with chunk 128: 8
            blocks of 125, where blocks of 128 padded the last with 24 copies).
        blocks: C = ceil(N / B).
    """

    n_agents: int
    block: int
    blocks: int

    @staticmethod
    def plan(n_agents: int, chunk: int = AGENT_CHUNK) -> BlockPlan:
        """Blocks of at most ``chunk`` agents, at least :data:`MIN_BLOCKS` of them when N allows, equal but for
        the last (which may hold fewer real agents than the others)."""
        n_agents = v.positive_int("agents", n_agents)
        chunk = v.positive_int("chunk", chunk)
        count = max(min(MIN_BLOCKS, n_agents), -(-n_agents // chunk))
        block = -(-n_agents // count)
        return BlockPlan(n_agents=n_agents, block=block, blocks=-(-n_agents // block))

    @property
    def padded(self) -> int:
        return self.blocks * self.block

    def split(self, arr: np.ndarray | Array) -> np.ndarray:
        """(N, ...) -> (C, B, ...) numpy, padded with copies of agent 0."""
        arr = np.asarray(arr)
        if arr.shape[0] != self.n_agents:
            raise ValueError(f"agents: expected {self.n_agents} rows, got {arr.shape[0]}")
        pad = self.padded - self.n_agents
        if pad:
            arr = np.concatenate([arr, np.repeat(arr[:1], pad, axis=0)])
        return arr.reshape(self.blocks, self.block, *arr.shape[1:])

    def join(self, arr: np.ndarray | Array) -> np.ndarray:
        """(C, B, ...) -> (N, ...) numpy (padding dropped)."""
        arr = np.asarray(arr)
        return arr.reshape(self.padded, *arr.shape[2:])[: self.n_agents]

    def agents(self, start: int, stop: int) -> tuple[int, int]:
        """The real agents ``(first, last + 1)`` of blocks ``start`` to ``stop - 1``."""
        return start * self.block, min(stop * self.block, self.n_agents)

    def rows(self, blocks: np.ndarray, start: int) -> np.ndarray:
        """Consecutive blocks ``(k, B, ...)`` from block ``start`` -> their real agents' rows (padding dropped)."""
        first, last = self.agents(start, start + blocks.shape[0])
        return np.asarray(blocks).reshape(-1, *blocks.shape[2:])[: last - first]

    def mask(self) -> np.ndarray:
        """(C, B) booleans: True on real agents."""
        return (np.arange(self.padded) < self.n_agents).reshape(self.blocks, self.block)


def block_partials(summed: dict[str, Array], maxed: dict[str, Array], mask: Array) -> dict[str, Array]:
    """Step 1 of the reduction: per-agent values of ONE block (leading axis B) -> the block's masked sums and maxes.

    Keys of ``summed`` become ``"sum:KEY"``, of ``maxed`` ``"max:KEY"``.
    """
    out = {}
    for key, x in summed.items():
        w = mask.astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
        out[f"sum:{key}"] = jnp.sum(x * w, axis=0)
    for key, x in maxed.items():
        m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
        out[f"max:{key}"] = jnp.max(jnp.where(m, x, jnp.asarray(-jnp.inf, x.dtype)), axis=0)
    return out


def combine(partials: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Step 2 of the reduction: the (C, ...) partials of all blocks, in block order -> totals over the swarm.

    ``"sum:KEY"`` -> ``KEY`` summed over agents, ``"max:KEY"`` -> ``max_KEY``. Done on the host by numpy in one
    fixed order, so the result depends on the partials only, not on where they were computed.
    """
    out = {}
    for key, x in partials.items():
        kind, name = key.split(":", 1)
        x = np.asarray(x)
        out[name if kind == "sum" else f"max_{name}"] = np.sum(x, axis=0) if kind == "sum" else np.max(x, axis=0)
    return out
