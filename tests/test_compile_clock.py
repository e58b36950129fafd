"""The compile clock against the wall clock: a program's first call is mostly its preparation, which the clock
counts; its later calls, and plain Python, add nothing."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from mfcx._compile_clock import compile_seconds


def test_the_clock_counts_a_programs_first_call_and_nothing_else():
    def chain(x):  # many small operations: a program that takes far longer to prepare than to run
        for i in range(60):
            x = jnp.sin(x) * (1.0 + i) + jnp.cos(x @ x.T)[:, :1]
        return x

    program = jax.jit(chain)
    x = jnp.ones((8, 3))
    c, t = compile_seconds(), time.perf_counter()
    jax.block_until_ready(program(x))
    first, wall = compile_seconds() - c, time.perf_counter() - t
    assert 0.5 * wall < first <= wall, (first, wall)
    c = compile_seconds()
    jax.block_until_ready(program(x))
    time.sleep(0.05)
    assert compile_seconds() == c
