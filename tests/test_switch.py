"""mfcx.Switch without a solve: its phases, its continuation after a refit, its state and its refusals (its
solves: tests/test_linear_quadratic.py, the LQ optimum and the phase by dual update; tests/test_checkpoint.py,
a resume across the switch)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from mfcx._refine import continued_solver


def test_the_phase_is_the_dual_updates_and_each_phase_steps_its_own_solver():
    switch = mfcx.Switch(first=mfcx.LBFGS(iterations=3), then=mfcx.LBFGS(iterations=7), after=2)
    assert [switch.phase(it) for it in (1, 2, 3, 10)] == [0, 0, 1, 1]
    assert mfcx.LBFGS().phase(5) == 0 and mfcx.LBFGS().in_phase(0) == mfcx.LBFGS()

    # a strictly convex quadratic: each phase advances only its own solver's state, and does what that solver does
    rng = np.random.default_rng(0)
    M = rng.normal(size=(5, 5))
    A, b = jnp.asarray(M @ M.T + 5 * np.eye(5)), jnp.asarray(rng.normal(size=5))
    fun = lambda x: 0.5 * x @ A @ x - b @ x  # noqa: E731
    x0 = jnp.zeros(5)
    state = switch.init(x0)
    x1, s1 = switch.in_phase(0).step(fun, x0, state)
    want, _ = switch.first.step(fun, x0, switch.first.init(x0))
    np.testing.assert_array_equal(x1, want)
    assert all(
        bool(jnp.all(u == v)) for u, v in zip(jax.tree.leaves(s1.then), jax.tree.leaves(state.then), strict=True)
    )
    x2, s2 = switch.in_phase(1).step(fun, x1, s1)
    want, _ = switch.then.step(fun, x1, switch.then.init(x0))
    np.testing.assert_array_equal(x2, want)
    assert all(bool(jnp.all(u == v)) for u, v in zip(jax.tree.leaves(s2.first), jax.tree.leaves(s1.first), strict=True))
    # standalone, one budget of each in turn: 3 iterations of the first do not reach the minimiser (a linear
    # solve), 30 of the second after them do
    star = np.linalg.solve(np.asarray(A), np.asarray(b))
    assert np.linalg.norm(x1 - star) > 1e-3 * np.linalg.norm(star)
    long = mfcx.Switch(first=switch.first, then=mfcx.LBFGS(iterations=30), after=2)
    np.testing.assert_allclose(long.minimise(fun, x0), star, rtol=0, atol=1e-10)


def test_a_stage_after_a_refit_switches_as_many_updates_earlier():
    solver = mfcx.PrimalDual(primal=mfcx.Switch(after=10))
    assert continued_solver(solver, 1, 0) is solver
    assert continued_solver(solver, 1, 4).primal.after == 6
    assert continued_solver(solver, 1, 4).outer is solver.outer  # the loop is not continued: its stages are its own
    assert continued_solver(solver, 1, 25).primal.after == 0
    assert continued_solver(solver, 2, 25).outer is solver.outer.then  # the fallback's second loop goes on alone
    plain = mfcx.PrimalDual()
    assert continued_solver(plain, 1, 25) is plain


def test_the_settings_name_both_solvers_and_bad_ones_are_refused():
    settings = mfcx.Switch().describe()
    assert settings["type"] == "Switch" and settings["after"] == 10
    assert settings["first"]["type"] == "LBFGS" and settings["then"]["type"] == "ILQR"
    with pytest.raises(ValueError, match=re.escape("primal.after: expected an integer >= 0, got -1")):
        mfcx.Switch(after=-1)
    with pytest.raises(ValueError, match=re.escape("primal.first: expected a primal solver, got str")):
        mfcx.Switch(first="lbfgs")
