"""The compile clock against the wall clock: a program's first call is mostly its preparation, which the clock
counts; its later calls, and plain Python, add nothing. And the solver's iterations leave out what it counts."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from mfcx._compile_clock import compile_seconds
from mfcx._driver import Outcome, drive


def chain(x):  # many small operations: a program that takes far longer to prepare than to run
    for i in range(60):
        x = jnp.sin(x) * (1.0 + i) + jnp.cos(x @ x.T)[:, :1]
    return x


def test_the_clock_counts_a_programs_first_call_and_nothing_else():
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


def test_the_drivers_clock_leaves_out_what_it_is_told_to():
    left_out = [0.0]

    def step(state, it):
        time.sleep(0.05)
        if it == 2:
            time.sleep(0.3)
            left_out[0] += 0.3  # as if these 0.3 s had been compilation
        return Outcome({}, state)

    driven = drive(step, None, max_steps=3, uncounted=lambda: left_out[0] + 7.0)
    walls = [h["wall_time_s"] for h in driven.history]
    assert driven.uncounted_s == pytest.approx(0.3, abs=1e-12)
    # each step is its 0.05 s sleep (a loaded machine may oversleep): iteration 2 without its 0.3 s left out
    assert 0.05 <= walls[0] and 0.05 <= walls[1] - walls[0] < 0.3 and 0.05 <= walls[2] - walls[1] < 0.3, walls
    assert driven.wall_time_s == pytest.approx(walls[2], abs=0.05)


def test_a_solves_iterations_leave_out_the_programs_compiled_on_the_way():
    """A program compiled between two iterations (here by the callback: a fresh program's first call; in a solve,
    the helpers jitted on first call and a later phase's program) is compilation, reported in ``compile_time_s``,
    and not in the iterations' wall time: the records' clock runs on by the wall clock less JAX's count of it."""
    x0 = np.random.default_rng(0).normal(size=(6, 6)) * 0.1
    problem = mfcx.Problem(
        dynamics=mfcx.CustomDynamics(fn=lambda t, z, u: jnp.concatenate([z[3:], u]), d=6, q=3),
        kernel=mfcx.GaussianKernel(alpha=50.0),
        expansion=mfcx.KernelExpansion(mfcx.RandomFourierFeatures.sample(jax.random.PRNGKey(0), r=16, alpha=50.0)),
        terminal_cost=mfcx.QuadraticTerminal(alpha3=200.0, target=(0.0, 0.0, 3.0, 0.0, 0.0, 0.0)),
        initial=mfcx.GaussianInitial(mean=np.zeros(6), cov=0.01),
        grid=mfcx.TimeGrid(T=1.0, n=8),
    )
    starts, compiled = {}, []

    def callback(rec):
        starts[rec["iteration"]] = time.perf_counter()
        if rec["iteration"] == 2:
            c = compile_seconds()
            jax.block_until_ready(jax.jit(lambda x: chain(x) + 1.0)(jnp.ones((8, 3))))  # a fresh program
            compiled.append(compile_seconds() - c)

    sol = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-300, max_outer=3).solve(
        problem, x0, callback=callback
    )
    walls = [h["wall_time_s"] for h in sol.history]
    assert compiled[0] > 0.2, compiled  # the program's preparation took that long
    # between the callbacks of iterations 2 and 3 the records' clock ran that much less than the wall clock
    assert (walls[2] - walls[1]) == pytest.approx(starts[3] - starts[2] - compiled[0], abs=0.05), (walls, compiled)
    assert sol.compile_time_s >= compiled[0]
