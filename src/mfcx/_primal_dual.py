"""The primal-dual method (paper §III-B, eqs. primal_update and dual_update) and its stopping rules.

Each outer iteration k, with the prices ``a^k`` of the outer loop (:mod:`mfcx.outer`):
  1. primal: every agent, on its own, approximately minimises ``agent_cost(theta; a^k)`` (warm start) with the
     primal solver (:mod:`mfcx.primal`);
  2. criteria at ``(theta^{k+1}, a^k)`` from the swarm's one reduction (:mod:`mfcx.backends`): primal
     ``||grad_theta Lagrangian||``, dual ``max_k ||a_k - K_r c_k||``, MFC ``||grad_theta J_r||``, and the worst
     per-agent gradient (PROBLEMS.md, "Stopping");
  3. the outer loop stops (its criteria below ``tol``) or steps: for :class:`mfcx.ProximalDual`, the paper's
     ``a^{k+1} = (I + h_a K_r^-1)^-1 (a^k + h_a c)`` with ``h_a = h gamma``.
The host loop around this is :func:`mfcx._driver.drive`, shared with the coupled solver.

Norms follow the paper: the Lagrangian and ``J_r`` are agent AVERAGES, so their gradients with respect to
all N x n x q controls are ``(1/N)`` times the per-agent gradients, and their norms shrink like 1/sqrt(N);
``worst_agent_grad_norm`` is the largest per-agent gradient norm, which does not.

``J_r`` is minimised here; the paper maximises its negative in the saddle form.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _validate as v
from ._agent import AgentProblem, agent_cost_and_summands, curvature_summand, rollout, step_anchors
from ._checkpoint import Checkpointer, Snapshot, Template, states_digest
from ._compile_clock import compile_seconds
from ._config import AGENT_CHUNK, STALL_PASSES
from ._driver import RESULTS, Outcome, drive
from ._dual import dual_residual
from ._problem import Problem
from .backends import Backend, BlockPlan, LocalBackend, Packed, combine
from .outer import Fallback, Measures, NewtonDual, OuterLoop
from .outer._newton import conjugate_gradients
from .primal import LBFGS, PrimalSolver


@dataclass(frozen=True)
class Solution:
    """The result of a solve. Arrays are numpy; ``history`` has one dict per outer iteration."""

    theta: np.ndarray  # (N, n, q) controls
    a: np.ndarray  # (n, r) dual variables (global interaction coefficients)
    states: np.ndarray  # (N, n+1, d) trajectories
    x0: np.ndarray  # (N, d) initial states
    history: list[dict]
    converged: bool
    stop_reason: RESULTS
    wall_time_s: float  # the iterations, without compilation (the records' cumulative times include a late stage's)
    compile_time_s: float
    final: dict = field(default_factory=dict)
    fault: str | None = None  # the numerical-fault report when stop_reason == "nonfinite"
    checkpoint_iteration: int | None = None  # iteration of the last checkpoint written (None: not checkpointed)
    # sums over the agents at the returned pair (theta, a), from the solver's own reduction: "feats" (n, r) the
    # features' sum, "private" the private costs', "nonfinite_agents" (None where a fault ended the solve)
    totals: dict | None = None
    # the expansion's error target (mfcx._refine): its checks along the solution and its refits, in seconds; part
    # of the time to a solution, neither the iterations' nor compilation (its programs' compilation is in
    # compile_time_s; 0 without a target)
    expansion_time_s: float = 0.0

    @property
    def outer_iterations(self) -> int:
        return len(self.history)

    @property
    def time_to_tolerance_s(self) -> float:
        """The iterations and the expansion's checks and refits: the solve's time, compilation apart."""
        return self.wall_time_s + self.expansion_time_s


def initial_controls(problem: Problem, n_agents: int) -> np.ndarray:
    """Every agent starts from ``problem.initial_control`` (default 0) at every step."""
    q = problem.dynamics.control_dim
    u0 = np.zeros(q) if problem.initial_control is None else np.asarray(problem.initial_control, dtype=np.float64)
    return np.broadcast_to(u0, (n_agents, problem.n, q)).copy()


FAULT_QUANTITIES = ("states", "cost", "gradient", "features")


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
        if rec[key] is not None and not np.isfinite(rec[key]):
            return f"numerical fault at outer iteration {rec['iteration']}: non-finite {name}"
    return None


def _agent_measures(problem: Problem, x: Array, theta: Array, a: Array, tol: float) -> tuple[dict, dict]:
    """ONE agent's contributions to the swarm's criteria at (theta, a): values to sum and values to max. Its
    features enter as its share of their sum (``"feats"``: :meth:`mfcx.KernelExpansion.summand_along`, mapped to
    the swarm's feature sum by ``feature_sum`` after the reduction)."""
    (cost, (feats, states_ok, private)), g = jax.value_and_grad(
        lambda t: agent_cost_and_summands(problem, x, t, a), has_aux=True
    )(theta)
    sq = jnp.sum(g**2)
    bad = jnp.stack([~states_ok, ~jnp.isfinite(cost), ~jnp.all(jnp.isfinite(g)), ~jnp.all(jnp.isfinite(feats))])
    summed = {
        "feats": feats,
        "cost": cost,
        "private": private,
        "sq": sq,
        "unconverged": (~(sq <= tol**2)).astype(jnp.int32),
        "nonfinite": bad.astype(jnp.int32),
        "nonfinite_agents": jnp.any(bad).astype(jnp.int32),
    }
    return summed, {"sq": sq}


def _hashable(obj: object) -> object:
    """``obj`` itself as part of a cache key when it hashes (a frozen dataclass of settings: equal settings, one
    key), else its identity."""
    try:
        hash(obj)
    except TypeError:
        return ("id", id(obj))
    return obj


def _measures(problem: Problem, n_agents: int, tot: dict, sq_mfc: Array, a: Array, c: Array, kc: Array) -> Measures:
    """The criteria from the swarm's totals (:func:`mfcx.backends.combine`); norms as in the paper."""
    h, K_r = problem.grid.h, problem.expansion.K_r.astype(a.dtype)
    return Measures(
        c=c,
        primal=jnp.sqrt(tot["sq"]) / n_agents,
        dual=dual_residual(a, c, K_r),
        mfc=jnp.sqrt(sq_mfc) / n_agents,
        worst_agent=jnp.sqrt(tot["max_sq"]),
        objective_Jr=tot["private"] / n_agents + h * 0.5 * jnp.sum(c * kc),
        lagrangian=tot["cost"] / n_agents - 0.5 * h * jnp.sum(a * jnp.linalg.solve(K_r, a.T).T),
        unconverged_agents=tot["unconverged"],
        nonfinite=tot["nonfinite"],
        nonfinite_agents=tot["nonfinite_agents"],
    )


STOP_RULES = ("averaged", "agents")  # the primal criterion of :class:`PrimalDual` (its ``stop``)
AGENT_STOP = 0.9  # a reuse's per-agent primal tol under the agents' rule, as a share of tol (PrimalDual.agents_primal)
# which pairs (theta, a) :class:`PrimalDual` tests and returns (its ``finish``)
FINISH_RULES = ("iterate", "mean_field")
# a loop with fixed prices (a reuse) stops as stalled after STALL_PASSES passes in a row in which neither the count
# of agents above tol fell nor the primal criterion by more than this share (PrimalDual.stall)
STALL_FALL = 0.01


@dataclass(frozen=True)
class PrimalDual:
    """The primal-dual solver: a primal solver for every agent, an outer loop for the prices, a backend for where
    the agents run.

    Attributes:
        primal: the per-agent primal solver (paper: L-BFGS, 20 iterations per dual update for the quadrotor).
        outer: the outer loop (default :class:`mfcx.Fallback`: :class:`mfcx.AndersonDual`, the paper's proximal
            dual step Anderson-accelerated, and :class:`mfcx.ProximalJacobi` from the start controls if its dual
            residual stalls; :class:`mfcx.ProximalDual` is the paper's plain step; :class:`mfcx.Reuse` keeps given
            prices fixed).
        tol: absolute tolerance of the stopping criteria (paper: 0.5).
        rtol: relative tolerance (default 0: the paper's absolute criteria): the dual residual is also allowed
            ``rtol * max_k ||a_k||`` and each gradient criterion ``rtol`` times its value at the first iteration
            (see :meth:`thresholds`), so that a problem whose ``a`` is of size 1e3 can ask for 1e-6 relative.
        max_outer: maximum number of outer (dual) iterations.
        chunk: agents per block (:class:`mfcx.backends.BlockPlan`); blocks are the unit of work and of the
            reduction order, so the iterates depend on it (and on nothing about the machine).
        backend: where the blocks run (default the local devices); it never changes the iterates.
        stop: the primal criterion: ``"averaged"`` (the paper's: the norm of the agent-averaged gradient,
            ``||grad||/N``, which shrinks like ``1/sqrt(N)`` for a swarm of agents each as far from its optimum)
            or ``"agents"`` (a share ``quantile`` of the agents each have their own gradient norm <= ``tol``:
            a larger swarm is not stopped earlier). The dual and MFC criteria are the same under both.
        quantile: the share of agents the ``"agents"`` rule asks to be converged (1: every agent; the default 0.99
            lets go the 1 % that a reuse's budget leaves far above tol: a 1,000-quadrotor reuse ended with 10, the
            worst at 445; before a reuse's agents stopped on their own, agents near tol also went above it again).
        finish: which pairs the stopping rule tests. ``"iterate"`` (the paper's, the default):
            ``(theta^{k+1}, a^k)``, the controls with the prices they answered. ``"mean_field"`` also tests
            ``(theta^{k+1}, K_r c^{k+1})``, the controls with the prices their own mean features give (the dual
            step with ``h_a`` infinite): there the dual residual is zero and the primal criterion equals the MFC
            criterion (an agent's Lagrangian gradient at ``a = K_r c`` is its ``J_r`` gradient), so the pair is a
            saddle point to tolerance as soon as ``theta`` is stationary for ``J_r``, and the solve stops there and
            returns that pair (its record has ``mean_field_prices = 1``). A loop that keeps given prices
            (:class:`mfcx.Reuse`) tests its iterate only. Not the default: with the paper's averaged criteria a
            ``J_r``-stationary pair is met earlier the larger the swarm (the averaged gradient of N agents each at
            gradient g is g/sqrt(N)), and the solve then stops further from the minimum (docs/solver.md, "Which pair the
            stop rule tests").
        stall: a loop that keeps given prices (:class:`mfcx.Reuse`) stops, unconverged (``stop_reason``
            ``"stalled"``), once ``stall`` passes in a row have neither lowered the count of agents above ``tol``
            nor the primal criterion by more than :data:`STALL_FALL` (1 %): the agents left cannot get below
            ``tol`` (double integrators pressed on a box face of the paper's obstacles: 180 of 300 fresh agents
            unchanged from pass 6 to pass 200). 0: never; the prices' loops do not use it.
    """

    primal: PrimalSolver = field(default_factory=LBFGS)
    outer: OuterLoop = field(default_factory=Fallback)
    tol: float = 0.5
    rtol: float = 0.0
    max_outer: int = 200
    chunk: int = AGENT_CHUNK
    backend: Backend = field(default_factory=LocalBackend)
    stop: str = "averaged"
    quantile: float = 0.99
    finish: str = "iterate"
    stall: int = STALL_PASSES

    def __post_init__(self) -> None:
        if not isinstance(self.primal, PrimalSolver):
            raise ValueError(f"solver.primal: expected a primal solver (e.g. mfcx.LBFGS()), got {self.primal!r}")
        if not isinstance(self.outer, OuterLoop):
            raise ValueError(f"solver.outer: expected an outer loop (e.g. mfcx.ProximalDual()), got {self.outer!r}")
        if not isinstance(self.backend, Backend):
            raise ValueError(f"solver.backend: expected a backend (e.g. mfcx.LocalBackend()), got {self.backend!r}")
        v.positive("solver.tol", self.tol)
        v.nonnegative("solver.rtol", self.rtol)
        v.positive_int("solver.max_outer", self.max_outer)
        v.positive_int("solver.chunk", self.chunk)
        if self.stop not in STOP_RULES:
            raise ValueError(f"solver.stop: expected one of {', '.join(STOP_RULES)}, got {self.stop!r}")
        if isinstance(self.quantile, bool) or not isinstance(self.quantile, int | float) or not 0 < self.quantile <= 1:
            raise ValueError(f"solver.quantile: expected a number in (0, 1], got {self.quantile!r}")
        if self.finish not in FINISH_RULES:
            raise ValueError(f"solver.finish: expected one of {', '.join(FINISH_RULES)}, got {self.finish!r}")
        v.positive_int("solver.stall", self.stall, minimum=0)

    def agents_primal(self) -> PrimalSolver:
        """The primal solver the agents run: :attr:`primal`, except in a reuse (the prices fixed) under the agents'
        rule, where every agent stops once its own gradient norm is at most :data:`AGENT_STOP` times ``tol``
        (:meth:`mfcx.primal.PrimalSolver.stopping_at`; a solver given a ``tol`` of its own keeps it). Such an agent
        meets the rule, and further steps would only refine it inside the tolerance; a little inside it, so that
        round-off between the solver's gradient and the measured one cannot leave an agent stopped just outside.
        In a solve the prices move and every agent spends its budget (measured no faster with a per-agent tol)."""
        if self.outer.needs_prices and self.stop == "agents":
            return self.primal.stopping_at(AGENT_STOP * self.tol)
        return self.primal

    def settings(self) -> dict:
        """The settings that determine the iterates (recorded in, and checked against, checkpoints): the backend
        is not one of them."""
        return (
            {
                "primal": self.agents_primal().describe(),
                "outer": self.outer.describe(),
                "tol": self.tol,
                "rtol": self.rtol,
                "chunk": self.chunk,
            }
            | ({"stop": self.stop, "quantile": self.quantile} if self.stop != "averaged" else {})
            | ({"finish": self.finish} if self.finish != "iterate" and not self.outer.needs_prices else {})
            | ({"stall": self.stall} if self.stall != STALL_PASSES and self.outer.fixed_prices else {})
        )

    def criteria(self) -> tuple[str, ...]:
        """The record entries that must all be below their :meth:`thresholds` to stop: the outer loop's
        (:attr:`mfcx.OuterLoop.criteria`), with the primal criterion ``"unconverged_agents"`` under the
        ``"agents"`` rule."""
        swap = {"primal_grad_norm": "unconverged_agents"} if self.stop == "agents" else {}
        return tuple(swap.get(key, key) for key in self.outer.criteria)

    def thresholds(self, first: dict, prices, n_agents: int = 1) -> dict[str, float]:
        """What each criterion must fall below: ``tol + rtol * scale``, the scale of the dual residual being
        ``max_k ||a_k||`` of the measured iterate's ``prices`` (n, r) and that of each gradient criterion its value
        in the first iteration's record ``first``; for the ``"agents"`` rule, the count of agents above ``tol`` on
        their own gradient must be at most ``(1 - quantile) * n_agents`` (rounded down)."""
        prices_norm = float(jnp.max(jnp.linalg.norm(jnp.asarray(prices), axis=-1))) if self.rtol else 0.0
        allowed = np.floor((1.0 - self.quantile) * n_agents + 1e-9)
        return {
            "primal_grad_norm": self.tol + self.rtol * first["primal_grad_norm"],
            "mfc_grad_norm": self.tol + self.rtol * (first["mfc_grad_norm"] or 0.0),
            "dual_residual": self.tol + self.rtol * prices_norm,
            "unconverged_agents": float(allowed) + 0.5,
        }

    def converged(self, record: dict, thresholds: dict[str, float]) -> bool:
        """Whether every one of :meth:`criteria` of the iteration's record is below its threshold."""
        return all(record[key] < thresholds[key] for key in self.criteria())

    def snapshot_template(self, problem: Problem) -> Template:
        """The leaves (shape, dtype kind) of the primal state (per agent) and of the outer state, from
        ``jax.eval_shape``: what a checkpoint of this solver must hold."""
        dtype = jnp.result_type(float)
        theta = jax.ShapeDtypeStruct((problem.n, problem.dynamics.control_dim), dtype)
        a = jax.ShapeDtypeStruct((problem.n, problem.r), dtype)

        def leaves(tree) -> tuple:
            return tuple((tuple(x.shape), np.dtype(x.dtype).kind) for x in jax.tree.leaves(tree))

        return Template(
            primal=leaves(jax.eval_shape(self.primal.init, theta)),
            outer=leaves(jax.eval_shape(lambda a: self.outer.init(problem, a), a)),
            start=self.outer.may_restart,
        )

    def solve(
        self,
        problem: Problem,
        x0: np.ndarray,
        *,
        theta0: np.ndarray | None = None,
        a0: np.ndarray | None = None,
        callback: Callable[[dict], None] | None = None,
        resume: Snapshot | None = None,
        checkpoint: Checkpointer | None = None,
        should_stop: Callable[[], bool] | None = None,
        programs: dict | None = None,
    ) -> Solution:
        """Run the primal-dual iterations from initial states ``x0`` (N, d).

        Args:
            theta0: initial controls (N, n, q); default ``initial_controls(problem, N)``.
            a0: initial prices (n, r); default ``K_r c`` of the initial rollout. Required by :class:`mfcx.Reuse`.
            callback: called with each iteration's record (for progress display and logs).
            resume: continue from this checkpointed state (``x0`` must be the state's own initial states);
                the iterates that follow are those of the uninterrupted run.
            checkpoint: write the loop state every ``checkpoint.every`` iterations and when stopping early.
            should_stop: polled after each iteration; True stops the solve there (``stop_reason``
                ``"interrupted"``) after a final checkpoint.
            programs: a cache of the per-agent programs (a dict, empty at first) that later solves of the SAME
                problem object, swarm size and primal settings take instead of tracing and compiling them again
                (a stage that goes on after a check of the expansion, a streamed reuse's next shard); used with the
                backends whose runs outlive a solve (``Backend.programs_outlive_solve``: local and Ray), emptied when
                another problem comes.

        A solve that reaches ``max_outer`` unconverged returns the iterate with the lowest J_r it saw, with the
        prices that iterate answered (``final`` is that iterate's record plus ``"best_iteration"``, when it is not
        the last); the history keeps every iterate.

        A non-finite state, cost, gradient or feature of any agent, or a non-finite criterion, stops the solve
        in the iteration it appears (``stop_reason`` ``"nonfinite"``, the report in ``Solution.fault``); the
        returned iterate and the checkpoint are the last good ones.
        """
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != problem.dynamics.state_dim:
            raise ValueError(f"initial.states: expected shape (N, {problem.dynamics.state_dim}), got {x0.shape}")
        n_agents = x0.shape[0]
        outer, primal, be, tol = self.outer.settled(problem, self.tol), self.agents_primal(), self.backend, self.tol
        loops = (outer, getattr(outer, "first", None), getattr(outer, "then", None))  # a fallback's too
        if any(isinstance(loop, NewtonDual) for loop in loops):  # before any work: it needs the solver's curvature
            for phase in sorted({primal.phase(1), primal.phase(10**9)}):  # the first phase and the last
                if type(primal.in_phase(phase)).inverse_hessian is PrimalSolver.inverse_hessian:
                    primal.in_phase(phase).inverse_hessian(None, None)  # its ValueError names the setting
        if outer.needs_prices and a0 is None:
            raise ValueError(f"a: the outer loop {type(outer).__name__} (a reuse) needs the prices a")
        if resume is not None:
            resume = resume.materialised()
            if not resume.matches(x0):
                raise ValueError("resume: the checkpoint's initial states differ from x0")
            theta0 = resume.theta
        dtype = jnp.result_type(float)
        plan = BlockPlan.plan(n_agents, self.chunk)
        K_r = problem.expansion.K_r.astype(dtype)
        xs = be.place(plan, x0, dtype)
        theta = be.place(plan, initial_controls(problem, n_agents) if theta0 is None else np.asarray(theta0), dtype)

        kernel_distance = outer.kernel_distance
        if kernel_distance:
            problem.expansion.distance_kernel()  # a ValueError naming solver.jacobi.metric where there is none

        # the prices never move (a reuse): the measures that end a pass give the next pass's moving check
        fixed = outer.fixed_prices

        def hinted(solver) -> bool:  # whether the solver's packed step takes its moving check from those measures
            return fixed and solver.skips_stopped and solver.moving_at(jnp.zeros((), dtype)) is not None

        def primal_step_of(solver):  # the primal step of one of the solver's phases
            def agent_of(x, th, a, weight):
                anchor = None if weight is None else step_anchors(problem, rollout(problem, x, th), kernel_distance)
                return AgentProblem(problem, x, a, anchor, 1.0 if weight is None else weight, kernel_distance)

            def primal_step(x, th, mem, a, weight):
                th, mem = solver.step(agent_of(x, th, a, weight), th, mem)
                return (th, mem), *_agent_measures(problem, x, th, a, tol)

            if not solver.skips_stopped:
                return primal_step
            # the agents within the solver's tol are left out of its blocks (their measures: a pass of their own)
            if hinted(solver):  # ... told by each agent's squared gradient norm at the end of the previous pass
                return Packed(
                    lambda x, th, mem, sq, a, weight: primal_step(x, th, mem, a, weight),
                    moving=lambda x, th, mem, sq, a, weight: solver.moving_at(sq),
                    idle=lambda x, th, mem, sq, a, weight: (th, mem),
                )
            return Packed(
                primal_step,
                moving=lambda x, th, mem, a, weight: solver.moving(agent_of(x, th, a, weight), th, mem),
                idle=lambda x, th, mem, a, weight: (th, mem),
            )

        def measure_pass(x, th, prices):  # every agent's measures at given prices: K_r c (the MFC pass), 0 (a0), a
            summed, maxed = _agent_measures(problem, x, th, prices, tol)
            return summed["sq"], summed, maxed  # its squared gradient norm kept: the next pass's moving check

        # the swarm's sum of feature summands -> its features' sum, and (c, K_r c): the features' linear layer once,
        # not once per agent
        feature_total = jax.jit(lambda summands: problem.expansion.feature_sum(summands, n_agents))

        def feature_mean(summands):
            c = feature_total(summands) / n_agents
            return c, c @ K_r

        feature_mean = jax.jit(feature_mean)
        measures = jax.jit(lambda tot, sq_mfc, a, c, kc: _measures(problem, n_agents, tot, sq_mfc, a, c, kc))
        outer_step = jax.jit(lambda state, m: outer.step(problem, state, m))

        t_compile = time.perf_counter()
        zero = jnp.zeros((problem.n, problem.r), dtype)
        if outer.may_restart and resume is not None and resume.start is None:
            raise ValueError("resume: the checkpoint lacks the start controls that this outer loop restarts from")
        start = None
        if outer.may_restart:  # the controls a restart goes back to (theta itself is never donated)
            start = theta if resume is None else be.place(plan, np.asarray(resume.start), dtype)
        reuse_programs = programs is not None and be.programs_outlive_solve
        if reuse_programs and programs.get("problem") is not problem:
            programs.clear()  # the compiled programs of another problem (e.g. before a refit) are let go
            programs["problem"] = problem

        def prepare(name, fn, args: tuple, shared_args: tuple, donate: tuple[int, ...] = ()) -> Callable:
            """``be.prepare``, or the same program compiled by an earlier solve of this problem (``programs``): every
            program closes over the problem, the primal solver, tol and the loop's metric, and has the plan's
            shapes, all in the key."""
            if not reuse_programs:
                return be.prepare(plan, fn, args, shared_args, donate=donate)
            key = (name, plan, str(dtype), tol, kernel_distance, _hashable(primal), _hashable(be), donate)
            if key not in programs:
                programs[key] = be.prepare(plan, fn, args, shared_args, donate=donate)
            return programs[key]

        init_memory = prepare("init", lambda th: (primal.init(th), {}, {}), (theta,), ())
        # one program for both passes over the swarm at given prices (a program fewer to trace and compile)
        run_measures = prepare("measures", measure_pass, (xs, theta), (zero,))
        if resume is None:
            memory = init_memory((theta,), ())[0]
            if a0 is None:
                a0 = np.asarray(feature_mean(combine(run_measures((xs, theta), (zero,))[1])["feats"])[1])
            a0 = jnp.asarray(v.finite_array("a", a0, (problem.n, problem.r)), dtype)
            ostate = outer.init(problem, a0)
        else:
            unit = jax.ShapeDtypeStruct((problem.n, problem.dynamics.control_dim), dtype)
            mem_def = jax.tree.structure(jax.eval_shape(primal.init, unit))
            memory = be.place(plan, jax.tree.unflatten(mem_def, list(resume.primal)), dtype)
            out_def = jax.tree.structure(jax.eval_shape(lambda a: outer.init(problem, a), zero))
            ostate = jax.tree.unflatten(
                out_def, [jnp.asarray(x, dtype if x.dtype.kind == "f" else None) for x in resume.outer]
            )
        shared = lambda ostate: (outer.prices(ostate), outer.anchor_weight(ostate))  # noqa: E731
        # one per (the agents' proximal term on or off (ProximalJacobi), the primal solver's phase (Switch))
        primal_programs: dict[tuple[bool, int], tuple[Callable, bool]] = {}
        # Compilation during the iterations is reported apart from their wall time: JAX's own count of it
        # (compile_seconds: the helpers jitted on first call, a later phase's program when the phase starts), and
        # of the time a later phase's program took to prepare, what that count does not see (a Ray worker's)
        late_compile = [0.0]

        # the dual Newton step's passes (OuterLoop.curvature): M v for a direction v, with each agent's curvature
        # model from the primal solver of the update's phase; one program per phase, compiled when first needed
        curvature_programs: dict[int, Callable] = {}
        feature_change = jax.jit(lambda summands: problem.expansion.feature_sum(summands, 0) / n_agents)
        K_solve = jax.jit(lambda v: jnp.linalg.solve(K_r, v.T).T)  # v K_r^-1 (K_r symmetric)

        def newton_direction(theta, memory, a, c, iterations: int, it: int) -> Array:
            phase = primal.phase(it)
            if phase not in curvature_programs:
                t, cs = time.perf_counter(), compile_seconds()
                solver = primal.in_phase(phase)

                def curvature_pass(x, th, mem, v):
                    inv = lambda g: solver.inverse_hessian(mem, g)  # noqa: E731
                    return jnp.zeros((), th.dtype), {"dfeats": curvature_summand(problem, x, th, v, inv)}, {}

                curvature_programs[phase] = prepare(("curvature", phase), curvature_pass, (xs, theta, memory), (zero,))
                late_compile[0] += max(0.0, time.perf_counter() - t - (compile_seconds() - cs))
            run = curvature_programs[phase]
            h = problem.grid.h

            def apply(v):  # (K_r^-1 + h M) v
                return K_solve(v) + h * feature_change(combine(run((xs, theta, memory), (v,))[1])["dfeats"])

            return conjugate_gradients(apply, c - K_solve(a), iterations)

        def primal_program(args: tuple, shared_args: tuple, it: int) -> tuple[Callable, bool]:
            """The primal step of update ``it`` and whether it takes the agents' squared gradient norms (``sq``) as
            a fourth per-agent argument (:func:`hinted`)."""
            key = (shared_args[1] is not None, primal.phase(it))
            if key not in primal_programs:
                t, c = time.perf_counter(), compile_seconds()
                solver = primal.in_phase(key[1])
                step, takes_sq = primal_step_of(solver), hinted(solver)
                if takes_sq:
                    args = (*args, be.place(plan, np.zeros(n_agents), dtype))
                program = prepare(("primal", *key, takes_sq), step, args, shared_args, donate=(2,))
                primal_programs[key] = (program, takes_sq)
                late_compile[0] += max(0.0, time.perf_counter() - t - (compile_seconds() - c))
            return primal_programs[key]

        primal_program((xs, theta, memory), shared(ostate), 1 if resume is None else len(resume.history) + 1)
        late_compile[0] = 0.0  # that one is part of compile_time below
        compile_time = time.perf_counter() - t_compile

        history0 = [] if resume is None else resume.history[:1]  # the first record: the relative criteria's scale
        # fixed prices: each record's (agents above tol, primal criterion), for the stall rule (a resume's too)
        marks = [] if resume is None else [(h["unconverged_agents"], h["primal_grad_norm"]) for h in resume.history]
        watch_stall = outer.fixed_prices and self.stall > 0
        # the iterate with the lowest J_r (returned if the budget runs out first): its controls, prices, iteration
        best: dict = {"theta": None, "a": None, "iteration": 0, "value": np.inf}
        mean_field = self.finish == "mean_field" and not outer.needs_prices
        finished: dict = {"a": None}  # the prices K_r c of the pair the solve stopped at, when it was that pair
        if resume is not None and resume.best_iteration:
            best = {
                "theta": be.place(plan, np.asarray(resume.best_theta), dtype),
                "a": jnp.asarray(resume.best_a, dtype),
                "iteration": resume.best_iteration,
                "value": resume.history[resume.best_iteration - 1]["objective_Jr"],
            }

        # each agent's squared gradient norm at the end of the last pass, where a hinted step takes its moving check
        # from it (the prices fixed); measured before the first pass of this process (a resume's too)
        hint: dict = {"sq": None}
        # The MFC criterion needs a pass over the swarm of its own (at K_r c); a loop that does not stop on it (a
        # reuse) measures it where it converges and for the iterate it returns otherwise; other records hold None.
        mfc_every = "mfc_grad_norm" in self.criteria() or mean_field

        def mfc_at(theta, kc=None) -> float:  # the MFC criterion of controls theta (their K_r c measured if not given)
            if kc is None:
                kc = feature_mean(combine(run_measures((xs, theta), (zero,))[1])["feats"])[1]
            return float(jnp.sqrt(combine(run_measures((xs, theta), (kc,))[1])["sq"]) / n_agents)

        latest: dict = {"theta": None, "tot": None}  # the last measured controls and their sums over agents

        def iterate(state, it: int) -> Outcome:
            theta, memory, ostate = state
            a, weight = shared(ostate)
            args = (xs, theta, memory)
            program, takes_sq = primal_program(args, (a, weight), it)
            if takes_sq:
                if hint["sq"] is None:
                    hint["sq"] = run_measures((xs, theta), (a,))[0]
                args = (*args, hint["sq"])
            (theta, memory), parts = program(args, (a, weight))
            if not parts:  # a packed primal step (Packed): the agents' measures at a, over the unpacked blocks
                hint["sq"], parts = run_measures((xs, theta), (a,))
            tot = combine(parts)
            latest.update(theta=theta, tot=tot)  # the sums at these controls (and a), should they be returned
            c, kc = feature_mean(tot["feats"])
            at_kc = combine(run_measures((xs, theta), (kc,))[1]) if mfc_every else None
            m = measures(tot, tot["sq"] if at_kc is None else at_kc["sq"], a, c, kc)
            rec = {
                "primal_grad_norm": float(m.primal),
                "dual_residual": float(m.dual),
                "mfc_grad_norm": float(m.mfc) if mfc_every else None,
                "worst_agent_grad_norm": float(m.worst_agent),
                "objective_Jr": float(m.objective_Jr),
                "lagrangian": float(m.lagrangian),
                "unconverged_agents": int(m.unconverged_agents),
                "anchor_weight": 0.0 if weight is None else float(weight),
                "outer_stage": outer.stage(ostate),
                "nonfinite_agents": int(m.nonfinite_agents),
                "mean_field_prices": 0,
            }
            counts = dict(zip(FAULT_QUANTITIES, np.asarray(m.nonfinite).tolist(), strict=True))
            fault = fault_message({"iteration": it, **rec}, counts, n_agents)
            first = rec if it == 1 else history0[0]
            converged = fault is None and self.converged(rec, self.thresholds(first, a, n_agents))
            if fault is None and not mfc_every and converged:
                rec["mfc_grad_norm"] = mfc_at(theta, kc)
                fault = fault_message({"iteration": it, **rec}, counts, n_agents)
                converged = fault is None
            if it == 1:
                history0.append(rec)
            if mean_field and fault is None and not converged:
                # the same controls with the prices of their own mean features: dual residual 0, primal = MFC
                pair = rec | {
                    "primal_grad_norm": rec["mfc_grad_norm"],
                    "dual_residual": float(dual_residual(kc, c, K_r)),
                    "worst_agent_grad_norm": float(np.sqrt(at_kc["max_sq"])),
                    "lagrangian": rec["objective_Jr"],
                    "unconverged_agents": int(at_kc["unconverged"]),
                    "mean_field_prices": 1,
                }
                if self.converged(pair, self.thresholds(first, kc, n_agents)):
                    rec, converged, finished["a"] = pair | {"iterate_dual_residual": rec["dual_residual"]}, True, kc
            if fault is None and rec["objective_Jr"] < best["value"]:  # theta is never donated: no copy needed
                best.update(theta=theta, a=a, iteration=it, value=rec["objective_Jr"])
            if fault is None and not converged:
                wants = outer.curvature(ostate)
                if wants:
                    m = replace(m, newton=newton_direction(theta, memory, a, m.c, wants, it))
                before, ostate = ostate, outer_step(ostate, m)
                if outer.restarts(before, ostate):  # back to the start controls, with a fresh primal state
                    theta, memory = start, init_memory((start,), ())[0]
            stalled = False
            if watch_stall and fault is None:
                marks.append((rec["unconverged_agents"], rec["primal_grad_norm"]))
                if not converged and len(marks) > self.stall:
                    count, primal = marks[-1 - self.stall]
                    stalled = marks[-1][0] >= count and marks[-1][1] >= (1.0 - STALL_FALL) * primal
            return Outcome(rec, (theta, memory, ostate), fault, converged, stalled)

        x0_digest = states_digest(x0)

        def snapshot(it: int, state, history: list[dict]) -> Snapshot:
            theta, memory, ostate = state
            named = {"theta": theta} | {f"primal.{i}": leaf for i, leaf in enumerate(jax.tree.leaves(memory))}
            if start is not None:
                named["start"] = start
            if best["theta"] is not None:
                named["best.theta"] = best["theta"]
            return Snapshot(  # the per-agent arrays: written shard by shard where they live
                iteration=it,
                theta=None,
                a=np.asarray(outer.prices(ostate)),
                primal=(),
                outer=tuple(np.asarray(x) for x in jax.tree.leaves(ostate)),
                x0_digest=x0_digest,
                history=list(history),
                best_iteration=best["iteration"],
                best_a=None if best["a"] is None else np.asarray(best["a"]),
                n_agents=n_agents,
                write_agents=lambda folder, prefix: be.write_blocks(plan, named, folder, prefix),
                gather_agents=lambda: be.gather(plan, named),
            )

        driven = drive(
            iterate,
            (theta, memory, ostate),
            max_steps=self.max_outer,
            history=None if resume is None else resume.history,
            callback=callback,
            should_stop=should_stop,
            checkpoint=checkpoint,
            snapshot=snapshot,
            uncounted=lambda: compile_seconds() + late_compile[0],
        )
        theta, _, ostate = driven.state
        a = outer.prices(ostate)
        if driven.result == RESULTS.converged and finished["a"] is not None:
            a = finished["a"]  # the pair (theta^{k+1}, K_r c^{k+1}) met the criteria
        history = driven.history
        final = history[-1] if history else {}
        if driven.result == RESULTS.max_outer and 0 < best["iteration"] < len(history):
            # out of budget: the iterate with the lowest J_r, with the prices it answered
            theta, a = best["theta"], best["a"]
            final = history[best["iteration"] - 1] | {"best_iteration": best["iteration"]}
        totals = None
        if driven.result != RESULTS.nonfinite:
            # the returned controls' sums: their own iteration's where they are its controls, else a pass of their own
            tot = latest["tot"] if theta is latest["theta"] else combine(run_measures((xs, theta), (a,))[1])
            sums = np.asarray(feature_total(tot["feats"]), np.float64)
            totals = {"feats": sums, "private": float(tot["private"]), "nonfinite_agents": int(tot["nonfinite_agents"])}
            if final.get("mfc_grad_norm", 0.0) is None:
                # the returned iterate's MFC criterion, where its iteration did not measure it (a reuse), at the
                # prices K_r c of the features just summed (their summands do not depend on the prices measured at)
                final = final | {"mfc_grad_norm": mfc_at(theta, feature_mean(tot["feats"])[1])}
        states = prepare("states", lambda x, th: (rollout(problem, x, th), {}, {}), (xs, theta), ())((xs, theta), ())[0]
        return Solution(
            theta=be.gather(plan, theta),
            a=np.asarray(a),
            states=be.gather(plan, states),
            x0=x0,
            history=history,
            converged=driven.result == RESULTS.converged,
            stop_reason=driven.result,
            wall_time_s=driven.wall_time_s,
            compile_time_s=compile_time + driven.uncounted_s,
            final=final,
            fault=driven.fault,
            checkpoint_iteration=driven.checkpoint_iteration,
            totals=totals,
        )
