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
from ._checkpoint import Checkpointer, SolverState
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
    fault: str | None = None  # the numerical-fault report when stop_reason == "nonfinite"
    checkpoint_iteration: int | None = None  # iteration of the last checkpoint written (None: not checkpointed)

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
    unconverged_agents: Array  # agents whose own gradient norm exceeds tol
    nonfinite: Array  # (len(FAULT_QUANTITIES),) agents with non-finite values, per quantity
    nonfinite_agents: Array  # agents with any non-finite per-agent quantity


FAULT_QUANTITIES = ("states", "cost", "gradient", "features")


def _evaluate(
    problem: Problem, layout: AgentLayout, x0: Array, theta: Array, a: Array, mask: Array, tol: float
) -> Evaluation:
    """All criteria at ``(theta, a)``: two batched value-and-gradient passes over the agents."""
    h, K_r = problem.grid.h, problem.expansion.K_r

    def cost_grad_feats(x, th, aa):
        (cost, (feats, states_ok)), g = jax.value_and_grad(
            lambda t: agent_cost_and_features(problem, x, t, aa), has_aux=True
        )(th)
        return cost, g, feats, states_ok

    cost, grad, feats, states_ok = per_agent(cost_grad_feats, x0, theta, shared=(a,))
    c = layout.mean(feats, mask)
    kc = c @ K_r
    _, grad_mfc, _, _ = per_agent(cost_grad_feats, x0, theta, shared=(kc,))
    sq = jnp.sum(grad**2, axis=(2, 3))
    sq_mfc = jnp.sum(grad_mfc**2, axis=(2, 3))
    n = layout.n_agents
    private = cost - h * jnp.sum(a * feats, axis=(2, 3))
    objective = layout.mean(private, mask) + h * 0.5 * jnp.sum(c * kc)
    lagr = layout.mean(cost, mask) - 0.5 * h * jnp.sum(a * jnp.linalg.solve(K_r, a.T).T)
    bad = jnp.stack(
        [
            ~states_ok,
            ~jnp.isfinite(cost),
            ~jnp.all(jnp.isfinite(grad), axis=(2, 3)),
            ~jnp.all(jnp.isfinite(feats), axis=(2, 3)),
        ],
        axis=-1,
    )
    count = lambda b: layout.sum(b.astype(jnp.int32), mask)  # noqa: E731
    return Evaluation(
        c=c,
        primal=jnp.sqrt(layout.sum(sq, mask)) / n,
        dual=dual_residual(a, c, K_r),
        mfc=jnp.sqrt(layout.sum(sq_mfc, mask)) / n,
        worst_agent=jnp.sqrt(layout.max(sq, mask)),
        objective_Jr=objective,
        lagrangian=lagr,
        unconverged_agents=count(~(sq <= tol**2)),
        nonfinite=count(bad),
        nonfinite_agents=count(jnp.any(bad, axis=-1)),
    )


def fault_message(rec: dict, counts: dict[str, int], n_agents: int) -> str | None:
    """The numerical-fault report of an iteration record, or None when everything is finite.

    ``counts``: agents with non-finite values per quantity of :data:`FAULT_QUANTITIES`.
    """
    first = next((q for q in FAULT_QUANTITIES if counts.get(q)), None)
    if first is not None:
        others = [f"{q} ({counts[q]})" for q in FAULT_QUANTITIES if counts.get(q) and q != first]
        also = f"; also non-finite: {', '.join(others)}" if others else ""
        return (
            f"numerical fault at outer iteration {rec['iteration']}: {rec['nonfinite_agents']} of {n_agents} "
            f"agents have non-finite values, first offending quantity: {first}{also}"
        )
    for key, name in (
        ("dual_residual", "dual residual (mean features or a)"),
        ("primal_grad_norm", "primal criterion"),
        ("mfc_grad_norm", "MFC criterion"),
        ("objective_Jr", "objective J_r"),
    ):
        if not np.isfinite(rec[key]):
            return f"numerical fault at outer iteration {rec['iteration']}: non-finite {name}"
    return None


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

    def settings(self) -> dict:
        """The settings that determine the iterates (recorded in, and checked against, checkpoints)."""
        return {"primal": self.solver.describe(), "gamma": self.gamma, "tol": self.tol, "chunk": self.chunk}

    def memory_template(self, problem: Problem) -> tuple[tuple[tuple[int, ...], str], ...]:
        """Per-agent (shape, dtype kind) of each leaf of the primal solver's carried state."""
        theta = jax.ShapeDtypeStruct((problem.n, problem.dynamics.control_dim), jnp.result_type(float))
        leaves = jax.tree.leaves(jax.eval_shape(self.solver.init, theta))
        return tuple((tuple(leaf.shape), np.dtype(leaf.dtype).kind) for leaf in leaves)

    def solve(
        self,
        problem: Problem,
        x0: np.ndarray,
        *,
        theta0: np.ndarray | None = None,
        a0: np.ndarray | None = None,
        fixed_dual: bool = False,
        callback: Callable[[dict], None] | None = None,
        resume: SolverState | None = None,
        checkpoint: Checkpointer | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> Solution:
        """Run the primal-dual iterations from initial states ``x0`` (N, d).

        Args:
            theta0: initial controls (N, n, q); default ``initial_controls(problem, N)``.
            a0: initial dual variables (n, r); default ``K_r c`` of the initial rollout.
            fixed_dual: keep ``a = a0`` (the reuse of a saved ``a``): primal iterations only, stopping on the
                primal criterion alone.
            callback: called with each iteration's record (for progress display and logs).
            resume: continue from this checkpointed state (``x0`` must be the state's own initial states);
                the iterates that follow are those of the uninterrupted run.
            checkpoint: write the loop state every ``checkpoint.every`` iterations and when stopping early.
            should_stop: polled after each iteration; True stops the solve there (``stop_reason``
                ``"interrupted"``) after a final checkpoint.

        A non-finite state, cost, gradient or feature of any agent, or a non-finite criterion, stops the solve
        in the iteration it appears (``stop_reason`` ``"nonfinite"``, the report in ``Solution.fault``); the
        returned iterate and the checkpoint are the last good ones.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        n_agents = x0.shape[0]
        if x0.ndim != 2 or x0.shape[1] != problem.dynamics.state_dim:
            raise ValueError(f"initial.states: expected shape (N, {problem.dynamics.state_dim}), got {x0.shape}")
        if fixed_dual and a0 is None:
            raise ValueError("a: a fixed-dual (reuse) solve needs the dual variables a")
        if resume is not None:
            if resume.x0.shape != x0.shape or not np.array_equal(resume.x0, x0):
                raise ValueError("resume: the checkpoint's initial states differ from x0")
            theta0 = resume.theta
            if not fixed_dual:
                a0 = resume.a  # a reuse keeps its fixed a
        dtype = jnp.result_type(float)
        layout = AgentLayout.plan(n_agents, self.chunk)
        mask = layout.mask()
        xs = layout.pack(x0, dtype)
        theta = layout.pack(initial_controls(problem, n_agents) if theta0 is None else np.asarray(theta0), dtype)
        h_a = self.h_a(problem)
        K_r = problem.expansion.K_r.astype(dtype)
        solver = self.solver
        tol = self.tol

        def primal(xs, theta, memory, a):
            def one(x, th, mem, aa):
                return solver.step(lambda t: agent_cost(problem, x, t, aa), th, mem)

            return per_agent(one, xs, theta, memory, shared=(a,))

        def step(xs, theta, memory, a, mask):
            theta, memory = primal(xs, theta, memory, a)
            ev = _evaluate(problem, layout, xs, theta, a, mask, tol)
            a_next = a if fixed_dual else dual_update(a, ev.c, K_r, h_a)
            return theta, memory, a_next, ev

        evaluate = jax.jit(lambda xs, theta, a, mask: _evaluate(problem, layout, xs, theta, a, mask, tol))
        t_compile = time.perf_counter()
        if a0 is None:
            zero = jnp.zeros((problem.n, problem.r), dtype)
            a = evaluate(xs, theta, zero, mask).c @ K_r
        else:
            a = jnp.asarray(v.finite_array("a", a0, (problem.n, problem.r)), dtype)
        if resume is None:
            memory = jax.jit(lambda th: per_agent(solver.init, th))(theta)
        else:
            treedef = jax.tree.structure(jax.eval_shape(lambda th: per_agent(solver.init, th), theta))
            memory = jax.tree.unflatten(treedef, [layout.pack(leaf) for leaf in resume.memory])
        step_c = jax.jit(step, donate_argnums=(2,)).lower(xs, theta, memory, a, mask).compile()
        compile_time = time.perf_counter() - t_compile

        def state(it, theta, memory, a, history) -> SolverState:
            return SolverState(
                iteration=it,
                theta=layout.unpack(theta),
                a=np.asarray(a),
                memory=tuple(layout.unpack(leaf) for leaf in jax.tree.leaves(memory)),
                x0=x0,
                history=list(history),
            )

        history: list[dict] = [] if resume is None else [dict(h) for h in resume.history]
        start = len(history)
        t_offset = history[-1]["wall_time_s"] if history else 0.0
        converged, reason, fault = False, "max_outer", None
        last_saved = start
        t0 = time.perf_counter()
        for it in range(start + 1, self.max_outer + 1):
            new_theta, new_memory, a_next, ev = step_c(xs, theta, memory, a, mask)
            rec = {
                "iteration": it,
                "primal_grad_norm": float(ev.primal),
                "dual_residual": float(ev.dual),
                "mfc_grad_norm": float(ev.mfc),
                "worst_agent_grad_norm": float(ev.worst_agent),
                "objective_Jr": float(ev.objective_Jr),
                "lagrangian": float(ev.lagrangian),
                "unconverged_agents": int(ev.unconverged_agents),
                "nonfinite_agents": int(ev.nonfinite_agents),
                "wall_time_s": t_offset + time.perf_counter() - t0,
            }
            counts = dict(zip(FAULT_QUANTITIES, np.asarray(ev.nonfinite).tolist(), strict=True))
            fault = fault_message(rec, counts, n_agents)
            history.append(rec)
            if callback is not None:
                callback(rec)
            if fault is not None:
                # the step that produced the fault is dropped; theta, a and the last checkpoint are the last
                # good ones (the donated memory is not: a resume starts from the checkpoint)
                reason = "nonfinite"
                break
            theta, memory = new_theta, new_memory
            done = rec["primal_grad_norm"] <= self.tol
            if not fixed_dual:
                done = done and rec["dual_residual"] < self.tol and rec["mfc_grad_norm"] < self.tol
            if done:
                converged, reason = True, "tolerance"
                break
            a = a_next
            stop = should_stop is not None and should_stop()
            if checkpoint is not None and (stop or checkpoint.due(it) or it == self.max_outer):
                checkpoint.write(state(it, theta, memory, a, history))
                last_saved = it
            if stop:
                reason = "interrupted"
                break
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
            fault=fault,
            checkpoint_iteration=last_saved if checkpoint is not None else None,
        )
