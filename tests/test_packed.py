"""A packed per-agent function (:class:`mfcx.backends.Packed`): the moving agents gathered into the first blocks.

Truth: the same function applied agent by agent with numpy (each agent's result in its own place, the idle ones
unchanged), and a count of the agents the function ran on (a host callback) against B ceil(moving / B) against ceil(moving / B).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx.backends import BlockPlan, InProcessShards, LocalBackend, Packed


def _step(x, w, s):  # moves an agent with x > 0 (w is a second per-agent argument), leaves the others as they are
    return (jnp.where(x[0] > 0, x * s + w, x), w), {}, {}


@pytest.mark.parametrize(
    "backend", [LocalBackend(devices=1), LocalBackend(), InProcessShards(shards=3)], ids=["1 device", "2", "shards"]
)
@pytest.mark.parametrize("share", [0.0, 0.1, 0.5, 1.0])
def test_a_packed_function_runs_only_the_blocks_of_moving_agents_and_puts_each_agent_back(backend, share):
    n, block = 37, 4
    plan = BlockPlan.plan(n, block)
    rng = np.random.default_rng(7)
    x = np.abs(rng.normal(size=(n, 3))) + 0.1
    x[rng.permutation(n)[: round((1 - share) * n)], 0] *= -1  # the idle agents
    w = rng.normal(size=(n, 3))
    ran = []

    def counted(x, w, s):
        jax.debug.callback(lambda v: ran.append(1), x[0])  # under vmap: once per agent of each block it runs on
        return _step(x, w, s)

    fn = Packed(counted, moving=lambda x, w, s: x[0] > 0, idle=lambda x, w, s: (x, w))
    args = backend.place(plan, (x, w), jnp.float64)
    run = backend.prepare(plan, fn, args, (jnp.float64(2.0),))
    kept, partials = run(args, (jnp.float64(2.0),))
    jax.effects_barrier()
    out, w_out = backend.gather(plan, kept)
    moving = x[:, 0] > 0
    np.testing.assert_array_equal(out, np.where(moving[:, None], 2.0 * x + w, x))
    np.testing.assert_array_equal(w_out, w)
    assert partials == {}
    # each group of blocks (a device, a shard) packs its own moving agents: ceil(moving / B) blocks each
    if isinstance(backend, InProcessShards):
        groups = backend.ranges(plan)
    else:
        per = -(-plan.blocks // backend.device_count(plan.blocks))
        groups = [(a, min(a + per, plan.blocks)) for a in range(0, plan.blocks, per)]
    expected = sum(-(-int(moving[slice(*plan.agents(a, b))].sum()) // plan.block) for a, b in groups)
    assert len(ran) == expected * plan.block, (len(ran), expected, plan.block)


def test_the_block_plan_is_as_few_blocks_as_the_chunk_allows_each_nearly_full():
    """Blocks of at most ``chunk`` agents, at least two, padded by less than one lane per block (blocks of exactly
    ``chunk`` agents padded 1,000 agents to 1,024 with chunk 128; these make 8 blocks of 125)."""
    for chunk in (1, 2, 3, 7, 32, 128, 256):
        for n in range(1, 1200):
            plan = BlockPlan.plan(n, chunk)
            fewest = max(min(2, n), -(-n // chunk))
            assert plan.block <= chunk, (n, chunk, plan)
            assert -(-n // chunk) <= plan.blocks <= fewest, (n, chunk, plan)
            assert plan.blocks * plan.block >= n > (plan.blocks - 1) * plan.block, (n, chunk, plan)
            assert plan.padded - n < plan.blocks, (n, chunk, plan)
            assert plan.mask().sum() == n and plan.join(plan.split(np.arange(n))).tolist() == list(range(n))
    assert (BlockPlan.plan(1000, 128).blocks, BlockPlan.plan(1000, 128).block) == (8, 125)
    assert (BlockPlan.plan(7, 2).blocks, BlockPlan.plan(7, 2).block) == (4, 2)  # one padding lane
