"""The backend protocol: where the agents' blocks live and run.

A backend places per-agent arrays (agent axis first) as blocks of a :class:`BlockPlan`, runs a per-agent function
over every block, and returns, besides the per-agent results it keeps resident, the per-block partial sums of
:func:`mfcx.backends.block_partials`, gathered to the host in block order; :func:`mfcx.backends.combine` turns
them into totals. A per-agent function is ``fn(*agent_args, *shared) -> (kept, summed, maxed)``: ``kept`` a
pytree of per-agent outputs (or None), ``summed`` and ``maxed`` dicts of per-agent values to reduce. Agents meet
nowhere else, which is what lets a backend run blocks on other devices, processes or hosts.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ._blocks import BlockPlan

PerAgent = Callable[..., tuple[object, dict, dict]]
Run = Callable[[tuple, tuple], tuple[object, dict[str, np.ndarray]]]


class WorkerLost(RuntimeError):
    """A worker holding a shard of the agents died and could not be replaced (resume from the last checkpoint)."""


class BackendUnavailable(ValueError):
    """A backend's engine is not installed, or its cluster cannot be reached (a user error: the CLI exits with 2)."""


class Backend(abc.ABC):
    """Places agents, maps a per-agent function over them, returns partial sums, gathers results."""

    #: whether a prepared run may be kept and run again by a later solve of the same shapes, on arrays placed
    #: after it was prepared (``PrimalDual.solve``'s ``programs`` cache: a streamed reuse's shards, a refit's stages)
    programs_outlive_solve: bool = False

    @abc.abstractmethod
    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        """A pytree of per-agent arrays (leaves (N, ...)) -> the backend's resident blocks of it."""

    @abc.abstractmethod
    def gather(self, plan: BlockPlan, placed: object) -> object:
        """Resident blocks -> the pytree of (N, ...) numpy arrays (padding dropped)."""

    @abc.abstractmethod
    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        """Compile ``fn`` over the swarm for resident ``args`` and broadcast ``shared`` shaped like these.

        Returns ``run(args, shared) -> (kept, partials)``: ``kept`` resident like ``args``, ``partials`` the
        per-block partial sums as numpy arrays (C, ...) in block order. ``donate``: indices of ``args`` whose
        buffers the run may reuse (the caller does not read them afterwards).
        """

    def write_blocks(self, plan: BlockPlan, named: dict[str, object], folder: Path, prefix: str) -> list[dict]:
        """Write resident per-agent arrays (``named``: file entry name -> resident array) as shard files
        ``folder/PREFIX-SSSS.npz`` (:func:`mfcx._checkpoint.write_shard`), each by whoever holds that shard;
        returns their index entries. The default gathers one shard at a time on the host."""
        from .._checkpoint import write_shard

        return [
            write_shard(folder, f"{prefix}-{i:04d}.npz", arrays, plan.agents(a, b))
            for i, ((a, b), arrays) in enumerate(self.shard_arrays(plan, named))
        ]

    def shard_arrays(self, plan: BlockPlan, named: dict[str, object]):
        """``((first block, stop block), {name: rows})`` of each shard in turn, on the host (for
        :meth:`write_blocks`); the default: the whole swarm as one shard."""
        gathered = self.gather(plan, named)
        yield (0, plan.blocks), gathered
