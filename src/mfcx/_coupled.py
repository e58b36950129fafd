"""The coupled baseline: all agents' controls optimised jointly by one L-BFGS (paper §V-D, Fig. 7).

Its iterations run in the same host driver as the primal-dual solver (:func:`mfcx._driver.drive`).

Two objectives, both agent averages over controls of shape (N, n, q):

* ``"exact"``: ``J = (1/N) sum_l private_l + h sum_{k=1}^n F_k`` with the exact O(N^2) interaction
  (tiled, see :mod:`mfcx._interaction`): the original problem;
* ``"expanded"``: ``J_r``, the same with ``F_k`` replaced by ``1/2 c_k^T K_r c_k``.

``pairs`` chooses which pairs the interaction sums and how it is normalised, in both forms alike: "all" (the
paper's ``1/(2N^2) sum_{i,j}``, the default), "distinct" (``1/(2N^2) sum_{i != j}``) or "unbiased"
(``1/(2N(N-1)) sum_{i != j}``); see :mod:`mfcx._interaction`. The primal-dual method solves the "all" form.

The gradient norm of the optimised objective is recorded against cumulative wall time after every
iteration, in the same norm as the primal-dual MFC criterion, and the run stops when it drops below ``tol``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from . import _validate as v
from ._agent import positions, private_cost_from_states, rollout, step_features
from ._driver import RESULTS, Outcome, drive
from ._interaction import Pairs, check_pairs, exact_interaction, expanded_pair_sum
from ._primal_dual import Solution, initial_controls
from ._problem import Problem

Form = Literal["exact", "expanded"]


def coupled_objective(
    problem: Problem, x0: Array, theta: Array, form: Form = "expanded", block: int = 1024, *, pairs: Pairs = "all"
) -> Array:
    """``J`` (``form="exact"``: the exact kernel) or ``J_r`` (``"expanded"``) of all agents, differentiable.

    ``J = (1/N) sum_l private_l + h sum_{k=1}^n F_k`` for x0 (N, d) and theta (N, n, q); ``pairs`` as in
    :func:`mfcx.exact_interaction` ("all", the paper's, by default).
    """
    check_pairs(pairs)
    if form not in ("exact", "expanded"):
        raise ValueError(f"form: expected 'exact' or 'expanded', got {form!r}")
    h = problem.grid.h
    states = jax.vmap(lambda x, th: rollout(problem, x, th))(x0, theta)
    private = jnp.mean(jax.vmap(lambda z, th: private_cost_from_states(problem, z, th))(states, theta))
    if form == "expanded":
        feats = jax.vmap(lambda z: step_features(problem, z))(states)  # (N, n, r)
        inter = expanded_pair_sum(feats, problem.expansion.K_r, pairs)
    else:
        pos = jnp.swapaxes(positions(problem, states[:, 1:]), 0, 1)  # (n, N, dim)
        inter = jnp.sum(jax.lax.map(lambda p: exact_interaction(problem.kernel, p, block=block, pairs=pairs), pos))
    return private + h * inter


def exact_objective(
    problem: Problem, x0: np.ndarray, theta: np.ndarray, block: int = 1024, *, pairs: Pairs = "all"
) -> float:
    """``J`` of the original problem (the exact kernel, no expansion) for given initial states and controls.

    Scores any controls, from mfcx or from another solver: x0 (N, d), theta (N, n, q) with the problem's grid.
    The interaction is tiled (memory O(N * block)), so it works for tens of thousands of agents at O(N^2) cost.
    ``pairs`` as in :func:`mfcx.exact_interaction` ("all", the paper's objective, by default).
    """
    check_pairs(pairs)
    x0, theta = jnp.asarray(x0), jnp.asarray(theta)
    d, q, n = problem.dynamics.state_dim, problem.dynamics.control_dim, problem.n
    if x0.ndim != 2 or x0.shape[1] != d:
        raise ValueError(f"x0: expected shape (N, {d}) (agents x state dimension), got {tuple(x0.shape)}")
    if theta.shape != (x0.shape[0], n, q):
        raise ValueError(
            f"theta: expected shape ({x0.shape[0]}, {n}, {q}) (agents x steps x controls), got {tuple(theta.shape)}"
        )
    f = jax.jit(lambda x, th: coupled_objective(problem, x, th, "exact", block, pairs=pairs))
    return float(f(x0, theta))


@dataclass(frozen=True)
class Coupled:
    """Joint L-BFGS over all agents' controls.

    L-BFGS may accept increases of a non-convex objective (the paper's obstacle cost); a solve that does not reach
    ``tol`` returns the iterate with the lowest objective it saw (``final["best_iteration"]`` says which, when it
    is not the last).

    Attributes:
        form: ``"exact"`` (original problem, O(N^2) per evaluation) or ``"expanded"`` (``J_r``).
        tol: stop when the gradient norm of the objective is below this (paper: 0.5).
        max_iterations: iteration cap.
        memory: L-BFGS memory.
        pairs: which pairs the interaction sums: "all" (the paper's, default), "distinct" or "unbiased"
            (see :func:`mfcx.exact_interaction`).
    """

    form: Form = "expanded"
    tol: float = 0.5
    max_iterations: int = 5000
    memory: int = 10
    pairs: Pairs = "all"

    def __post_init__(self) -> None:
        if self.form not in ("exact", "expanded"):
            raise ValueError(f"coupled.form: expected 'exact' or 'expanded', got {self.form!r}")
        v.positive("coupled.tol", self.tol)
        v.positive_int("coupled.max_iterations", self.max_iterations)
        v.positive_int("coupled.memory", self.memory)
        check_pairs(self.pairs, "coupled.pairs")

    def solve(
        self,
        problem: Problem,
        x0: np.ndarray,
        *,
        theta0: np.ndarray | None = None,
        callback: Callable[[dict], None] | None = None,
        history: list[dict] | None = None,
    ) -> Solution:
        """Minimise from ``theta0`` (None: the start controls). ``history``: the records of iterations already
        done by an earlier run of this solve, which this one goes on from (``theta0``, its controls): its
        iterations count towards ``max_iterations``, and the count and the clock go on from them (L-BFGS's memory
        starts afresh)."""
        dtype = jnp.result_type(float)
        x = jnp.asarray(x0, dtype)
        n_agents = x.shape[0]
        theta = jnp.asarray(initial_controls(problem, n_agents) if theta0 is None else theta0, dtype)
        fun = lambda th: coupled_objective(problem, x, th, self.form, pairs=self.pairs)  # noqa: E731
        opt = optax.lbfgs(memory_size=self.memory)
        vg = optax.value_and_grad_from_state(fun)

        def step(th, state):
            value, grad = vg(th, state=state)
            updates, state = opt.update(grad, state, th, value=value, grad=grad, value_fn=fun)
            return optax.apply_updates(th, updates), state, value, optax.tree.norm(grad)

        t_compile = time.perf_counter()
        state = opt.init(theta)
        step_c = jax.jit(step).lower(theta, state).compile()
        value_grad = jax.jit(jax.value_and_grad(fun)).lower(theta).compile()
        compile_time = time.perf_counter() - t_compile

        def iterate(carry, it: int) -> Outcome:
            (theta, opt_state), best = carry
            new_theta, new_state, value, gnorm = step_c(theta, opt_state)
            value, gnorm = float(value), float(gnorm)
            # the value and norm are measured at theta (before the step): on convergence theta is kept, else the
            # step taken; the best iterate seen (lowest objective) is kept aside
            fault = None if np.isfinite(gnorm) else f"numerical fault at iteration {it}: non-finite gradient norm"
            converged = fault is None and gnorm < self.tol
            if np.isfinite(value) and value < best[1]:
                best = (theta, value, it)
            nxt = (theta, opt_state) if converged else (new_theta, new_state)
            return Outcome({"objective": value, "grad_norm": gnorm}, (nxt, best), fault, converged)

        driven = drive(
            iterate,
            ((theta, state), (theta, np.inf, 0)),
            max_steps=self.max_iterations,
            exhausted=RESULTS.max_iterations,
            history=history,
            callback=callback,
        )
        (theta, _), (best_theta, best_value, best_it) = driven.state
        value, grad = value_grad(theta)
        returned_best = driven.result != RESULTS.converged and best_it > 0 and best_value < float(value)
        if returned_best:
            # L-BFGS may accept increases of a non-convex objective: an unconverged solve returns the best iterate
            theta = best_theta
            value, grad = value_grad(theta)
        states = jax.vmap(lambda xx, th: rollout(problem, xx, th))(x, theta)
        c = jnp.mean(jax.vmap(lambda z: step_features(problem, z))(states), axis=0)
        return Solution(
            theta=np.asarray(theta),
            a=np.asarray(c @ problem.expansion.K_r),
            states=np.asarray(states),
            x0=np.asarray(x0),
            history=driven.history,
            converged=driven.result == RESULTS.converged,
            stop_reason=driven.result,
            wall_time_s=driven.wall_time_s,
            compile_time_s=compile_time,
            final={"objective": float(value), "grad_norm": float(optax.tree.norm(grad))}
            | ({"best_iteration": best_it} if returned_best else {}),
            fault=driven.fault,
        )
