"""Backends: where the agents' blocks live and run; the one reduction over agents (:mod:`._blocks`)."""

from ._blocks import MIN_BLOCKS as MIN_BLOCKS
from ._blocks import BlockPlan as BlockPlan
from ._blocks import block_partials as block_partials
from ._blocks import combine as combine
from ._local import LocalBackend as LocalBackend
from ._program import Packed as Packed
from ._protocol import Backend as Backend
from ._protocol import BackendUnavailable as BackendUnavailable
from ._protocol import WorkerLost as WorkerLost
from ._ray import RayBackend as RayBackend
from ._shards import InProcessShards as InProcessShards
