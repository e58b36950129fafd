"""The coupled baseline: all agents' controls optimised jointly by one L-BFGS (paper §V-D, Fig. 7).

Two objectives, both agent averages over controls of shape (N, n, q):

* ``"exact"``: ``J = (1/N) sum_l private_l + h sum_{k=1}^n F_k`` with the exact O(N^2) interaction
  (tiled, see :mod:`mfcx._interaction`): the original problem;
* ``"expanded"``: ``J_r``, the same with ``F_k`` replaced by ``1/2 c_k^T K_r c_k``.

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
from ._interaction import exact_interaction
from ._primal_dual import Solution, initial_controls
from ._problem import Problem

Form = Literal["exact", "expanded"]


def coupled_objective(problem: Problem, x0: Array, theta: Array, form: Form = "expanded", block: int = 1024) -> Array:
    """``J`` (exact kernel) or ``J_r`` (expansion) of all agents: x0 (N, d), theta (N, n, q)."""
    h = problem.grid.h
    states = jax.vmap(lambda x, th: rollout(problem, x, th))(x0, theta)
    private = jnp.mean(jax.vmap(lambda z, th: private_cost_from_states(problem, z, th))(states, theta))
    if form == "expanded":
        c = jnp.mean(jax.vmap(lambda z: step_features(problem, z))(states), axis=0)  # (n, r)
        inter = 0.5 * jnp.sum(c * (c @ problem.expansion.K_r))
    else:
        pos = jnp.swapaxes(positions(problem, states[:, 1:]), 0, 1)  # (n, N, dim)
        inter = jnp.sum(jax.lax.map(lambda p: exact_interaction(problem.kernel, p, block=block), pos))
    return private + h * inter


def exact_objective(problem: Problem, x0: np.ndarray, theta: np.ndarray, block: int = 1024) -> float:
    """``J`` with the exact kernel for given controls (tiled: works for thousands of agents)."""
    f = jax.jit(lambda x, th: coupled_objective(problem, x, th, "exact", block))
    return float(f(jnp.asarray(x0), jnp.asarray(theta)))


@dataclass(frozen=True)
class Coupled:
    """Joint L-BFGS over all agents' controls.

    Attributes:
        form: ``"exact"`` (original problem, O(N^2) per evaluation) or ``"expanded"`` (``J_r``).
        tol: stop when the gradient norm of the objective is below this (paper: 0.5).
        max_iterations: iteration cap.
        memory: L-BFGS memory.
    """

    form: Form = "expanded"
    tol: float = 0.5
    max_iterations: int = 5000
    memory: int = 10

    def __post_init__(self) -> None:
        if self.form not in ("exact", "expanded"):
            raise ValueError(f"coupled.form: expected 'exact' or 'expanded', got {self.form!r}")
        v.positive("coupled.tol", self.tol)
        v.positive_int("coupled.max_iterations", self.max_iterations)
        v.positive_int("coupled.memory", self.memory)

    def solve(
        self,
        problem: Problem,
        x0: np.ndarray,
        *,
        theta0: np.ndarray | None = None,
        callback: Callable[[dict], None] | None = None,
    ) -> Solution:
        dtype = jnp.result_type(float)
        x = jnp.asarray(x0, dtype)
        n_agents = x.shape[0]
        theta = jnp.asarray(initial_controls(problem, n_agents) if theta0 is None else theta0, dtype)
        fun = lambda th: coupled_objective(problem, x, th, self.form)  # noqa: E731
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

        history: list[dict] = []
        converged, reason = False, "max_iterations"
        t0 = time.perf_counter()
        for it in range(1, self.max_iterations + 1):
            new_theta, new_state, value, gnorm = step_c(theta, state)
            gnorm = float(gnorm)
            # the norm is measured at theta (before the step): record it, then stop or take the step
            rec = {
                "iteration": it,
                "objective": float(value),
                "grad_norm": gnorm,
                "wall_time_s": time.perf_counter() - t0,
            }
            history.append(rec)
            if callback is not None:
                callback(rec)
            if not np.isfinite(gnorm):
                reason = "nonfinite"
                break
            if gnorm < self.tol:
                converged, reason = True, "tolerance"
                break
            theta, state = new_theta, new_state
        wall = time.perf_counter() - t0
        value, grad = value_grad(theta)
        states = jax.vmap(lambda xx, th: rollout(problem, xx, th))(x, theta)
        c = jnp.mean(jax.vmap(lambda z: step_features(problem, z))(states), axis=0)
        return Solution(
            theta=np.asarray(theta),
            a=np.asarray(c @ problem.expansion.K_r),
            states=np.asarray(states),
            x0=np.asarray(x0),
            history=history,
            converged=converged,
            stop_reason=reason,
            wall_time_s=wall,
            compile_time_s=compile_time,
            final={"objective": float(value), "grad_norm": float(optax.tree.norm(grad))},
        )
