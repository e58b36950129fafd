"""benchmarks/flops.py: XLA's FLOP count with each loop body counted as often as the loop runs, checked against the
same computation written without a loop (XLA's own count of it is exact there) and against XLA's count of one
body times the trip count."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location("bench_flops", Path(__file__).parents[1] / "benchmarks" / "flops.py")
flops = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = flops  # a dataclass looks its module up there
_spec.loader.exec_module(flops)

A = jnp.asarray(np.random.default_rng(0).normal(size=(24, 24)), jnp.float32)
X = jnp.asarray(np.random.default_rng(1).normal(size=(24, 24)), jnp.float32)


def _step(c):
    return jnp.tanh(A @ c) + 0.5 * c


def _xla(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def test_a_scan_counts_as_its_loop_free_twin():
    def looped(x):
        return jax.lax.scan(lambda c, _: (_step(c), None), x, None, length=12)[0]

    def written_out(x):  # the same 12 steps with no loop: XLA's count is complete here
        for _ in range(12):
            x = _step(x)
        return x

    got, _ = flops.count(looped, X)
    assert got.xla_flops < got.flops / 10  # XLA's own count of the loop: one body
    assert got.flops == pytest.approx(_xla(written_out, X), rel=1e-3)
    assert got.while_loops == 0


def test_nested_loops_fori_and_vmap_multiply():
    body = _xla(_step, X)

    def nested(x):
        inner = lambda c: jax.lax.fori_loop(0, 5, lambda i, cc: _step(cc), c)  # noqa: E731
        return jax.lax.scan(lambda c, _: (inner(c), None), x, None, length=3)[0]

    got, _ = flops.count(nested, X)
    assert got.flops == pytest.approx(15 * body, rel=1e-2)
    batched, _ = flops.count(jax.vmap(nested), jnp.stack([X, X]))
    assert batched.flops == pytest.approx(2 * got.flops, rel=1e-2)


def test_a_while_loop_is_counted_once_and_reported():
    def until(x):  # 9 steps, a count the compiler cannot see
        stop = 9 + jnp.floor(jnp.sum(x) * 0)
        return jax.lax.while_loop(lambda ic: ic[0] < stop, lambda ic: (ic[0] + 1, _step(ic[1])), (0.0, x))[1]

    got, compiled = flops.count(until, X)
    assert got.while_loops == 1
    assert got.flops == pytest.approx(got.xla_flops)
    np.testing.assert_allclose(compiled(X), jax.jit(until)(X))
