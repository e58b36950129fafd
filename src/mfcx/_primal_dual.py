"""The primal-dual method (paper §III-B, eqs. primal_update and dual_update) and its stopping rules.

Each outer iteration k:
  1. primal: every agent, on its own, approximately minimises ``agent_cost(theta; a^k)`` (warm start);
  2. criteria at ``(theta^{k+1}, a^k)``: primal ``||grad_theta Lagrangian||``, dual ``max_k ||a_k - K_r c_k||``,
     MFC ``||grad_theta J_r||``, and the worst per-agent gradient (PROBLEMS.md, "Stopping");
  3. dual: ``a^{k+1} = (I + h_a K_r^-1)^-1 (a^k + h_a c)`` with ``h_a = h gamma``.
It stops when all three criteria are below ``tol`` and returns ``(theta^{k+1}, a^k)``: the controls are then
optimal for the returned ``a``, so reusing ``a`` reproduces them.

Norms follow the paper: the Lagrangian and ``J_r`` are agent AVERAGES, so their gradients with respect to
all N x n x q controls are ``(1/N)`` times the per-agent gradients, and their norms shrink like 1/sqrt(N);
``worst_agent_grad_norm`` is the largest per-agent gradient norm, which does not.

``J_r`` is minimised here; the paper maximises its negative in the saddle form.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _validate as v
from ._agent import agent_cost, agent_cost_and_features, rollout
from ._dual import dual_residual, dual_update
from ._primal import LBFGS, PrimalSolver
from ._problem import Problem
from ._swarm import AgentLayout, per_agent


@dataclass(frozen=True)
class Solution:
    """The result of a solve. Arrays are numpy; ``history`` has one dict per outer iteration."""

    theta: np.ndarray  # (N, n, q) controls
    a: np.ndarray  # (n, r) dual variables (global interaction coefficients)
    states: np.ndarray  # (N, n+1, d) trajectories
    x0: np.ndarray  # (N, d) initial states
    history: list[dict]
    converged: bool
    stop_reason: str
    wall_time_s: float
    compile_time_s: float
    final: dict = field(default_factory=dict)

    @property
    def outer_iterations(self) -> int:
        return len(self.history)


def initial_controls(problem: Problem, n_agents: int) -> np.ndarray:
    """Every agent starts from ``problem.initial_control`` (default 0) at every step."""
    q = problem.dynamics.control_dim
    u0 = np.zeros(q) if problem.initial_control is None else np.asarray(problem.initial_control, dtype=np.float64)
    return np.broadcast_to(u0, (n_agents, problem.n, q)).copy()


class Evaluation(eqx.Module):
    """Per-iteration quantities computed over the whole swarm."""

    c: Array  # (n, r) mean features
    primal: Array
    dual: Array
    mfc: Array
    worst_agent: Array
    objective_Jr: Array
    lagrangian: Array
    nonfinite_agents: Array


def _evaluate(problem: Problem, layout: AgentLayout, x0: Array, theta: Array, a: Array, mask: Array) -> Evaluation:
    """All criteria at ``(theta, a)``: two batched value-and-gradient passes over the agents."""
    h, K_r = problem.grid.h, problem.expansion.K_r

    def cost_grad_feats(x, th, aa):
        (cost, feats), g = jax.value_and_grad(lambda t: agent_cost_and_features(problem, x, t, aa), has_aux=True)(th)
        return cost, g, feats

    cost, grad, feats = per_agent(cost_grad_feats, x0, theta, shared=(a,))
    c = layout.mean(feats, mask)
    kc = c @ K_r
    _, grad_mfc, _ = per_agent(cost_grad_feats, x0, theta, shared=(kc,))
    sq = jnp.sum(grad**2, axis=(2, 3))
    sq_mfc = jnp.sum(grad_mfc**2, axis=(2, 3))
    n = layout.n_agents
    private = cost - h * jnp.sum(a * feats, axis=(2, 3))
    objective = layout.mean(private, mask) + h * 0.5 * jnp.sum(c * kc)
    lagr = layout.mean(cost, mask) - 0.5 * h * jnp.sum(a * jnp.linalg.solve(K_r, a.T).T)
    bad = ~(jnp.isfinite(cost) & jnp.all(jnp.isfinite(grad), axis=(2, 3)))
    return Evaluation(
        c=c,
        primal=jnp.sqrt(layout.sum(sq, mask)) / n,
        dual=dual_residual(a, c, K_r),
        mfc=jnp.sqrt(layout.sum(sq_mfc, mask)) / n,
        worst_agent=jnp.sqrt(layout.max(sq, mask)),
        objective_Jr=objective,
        lagrangian=lagr,
        nonfinite_agents=layout.sum(bad.astype(jnp.int32), mask),
    )


@dataclass(frozen=True)
class PrimalDual:
    """The primal-dual solver.

    Attributes:
        solver: the per-agent primal solver (paper: L-BFGS, 20 iterations per dual update for the quadrotor).
        gamma: proximal parameter of the dual step; ``h_a = h * gamma``. With ``K_r = I`` the step moves ``a``
            a fraction ``h_a / (1 + h_a)`` of the way to ``K_r c``. The default 10 (``h_a = 0.2`` at h = 0.02)
            was chosen by a sweep on the quadrotor: ``h_a = 1`` oscillates (the dual residual stalls near 100),
            ``h_a = 0.04`` converges steadily but five times slower (README, "Choosing gamma").
        tol: tolerance of all three stopping criteria (paper: 0.5).
        max_outer: maximum number of outer (dual) iterations.
        chunk: agents per device per vmapped batch.
    """

    solver: PrimalSolver = field(default_factory=LBFGS)
    gamma: float = 10.0
    tol: float = 0.5
    max_outer: int = 200
    chunk: int = 256

    def __post_init__(self) -> None:
        v.positive("solver.gamma", self.gamma)
        v.positive("solver.tol", self.tol)
        v.positive_int("solver.max_outer", self.max_outer)
        v.positive_int("solver.chunk", self.chunk)

    def h_a(self, problem: Problem) -> float:
        return problem.grid.h * self.gamma

    def solve(
        self,
        problem: Problem,
        x0: np.ndarray,
        *,
        theta0: np.ndarray | None = None,
        a0: np.ndarray | None = None,
        fixed_dual: bool = False,
        callback: Callable[[dict], None] | None = None,
    ) -> Solution:
        """Run the primal-dual iterations from initial states ``x0`` (N, d).

        Args:
            theta0: initial controls (N, n, q); default ``initial_controls(problem, N)``.
            a0: initial dual variables (n, r); default ``K_r c`` of the initial rollout.
            fixed_dual: keep ``a = a0`` (the reuse of a saved ``a``): primal iterations only, stopping on the
                primal criterion alone.
            callback: called with each iteration's record (for progress display and checkpoints).
        """
        x0 = np.asarray(x0, dtype=np.float64)
        n_agents = x0.shape[0]
        if x0.ndim != 2 or x0.shape[1] != problem.dynamics.state_dim:
            raise ValueError(f"initial.states: expected shape (N, {problem.dynamics.state_dim}), got {x0.shape}")
        if fixed_dual and a0 is None:
            raise ValueError("a: a fixed-dual (reuse) solve needs the dual variables a")
        dtype = jnp.result_type(float)
        layout = AgentLayout.plan(n_agents, self.chunk)
        mask = layout.mask()
        xs = layout.pack(x0, dtype)
        theta = layout.pack(initial_controls(problem, n_agents) if theta0 is None else np.asarray(theta0), dtype)
        h_a = self.h_a(problem)
        K_r = problem.expansion.K_r.astype(dtype)
        solver = self.solver

        def primal(xs, theta, memory, a):
            def one(x, th, mem, aa):
                return solver.minimise_with_state(lambda t: agent_cost(problem, x, t, aa), th, mem)

            return per_agent(one, xs, theta, memory, shared=(a,))

        def step(xs, theta, memory, a, mask):
            theta, memory = primal(xs, theta, memory, a)
            ev = _evaluate(problem, layout, xs, theta, a, mask)
            a_next = a if fixed_dual else dual_update(a, ev.c, K_r, h_a)
            return theta, memory, a_next, ev

        evaluate = jax.jit(lambda xs, theta, a, mask: _evaluate(problem, layout, xs, theta, a, mask))
        t_compile = time.perf_counter()
        if a0 is None:
            zero = jnp.zeros((problem.n, problem.r), dtype)
            a = evaluate(xs, theta, zero, mask).c @ K_r
        else:
            a = jnp.asarray(v.finite_array("a", a0, (problem.n, problem.r)), dtype)
        memory = jax.jit(lambda th: per_agent(solver.init_state, th))(theta)
        step_c = jax.jit(step, donate_argnums=(2,)).lower(xs, theta, memory, a, mask).compile()
        compile_time = time.perf_counter() - t_compile

        history: list[dict] = []
        converged, reason = False, "max_outer"
        t0 = time.perf_counter()
        for it in range(1, self.max_outer + 1):
            new_theta, memory, a_next, ev = step_c(xs, theta, memory, a, mask)
            rec = {
                "iteration": it,
                "primal_grad_norm": float(ev.primal),
                "dual_residual": float(ev.dual),
                "mfc_grad_norm": float(ev.mfc),
                "worst_agent_grad_norm": float(ev.worst_agent),
                "objective_Jr": float(ev.objective_Jr),
                "lagrangian": float(ev.lagrangian),
                "nonfinite_agents": int(ev.nonfinite_agents),
                "wall_time_s": time.perf_counter() - t0,
            }
            history.append(rec)
            if callback is not None:
                callback(rec)
            if rec["nonfinite_agents"] or not all(
                np.isfinite(rec[k]) for k in ("primal_grad_norm", "dual_residual", "mfc_grad_norm")
            ):
                reason = "nonfinite"
                break
            theta = new_theta
            done = rec["primal_grad_norm"] <= self.tol
            if not fixed_dual:
                done = done and rec["dual_residual"] < self.tol and rec["mfc_grad_norm"] < self.tol
            if done:
                converged, reason = True, "tolerance"
                break
            a = a_next
        wall = time.perf_counter() - t0
        states = jax.jit(lambda xs, th: per_agent(lambda x, t: rollout(problem, x, t), xs, th))(xs, theta)
        return Solution(
            theta=layout.unpack(theta),
            a=np.asarray(a),
            states=layout.unpack(states),
            x0=x0,
            history=history,
            converged=converged,
            stop_reason=reason,
            wall_time_s=wall,
            compile_time_s=compile_time,
            final=history[-1] if history else {},
        )
