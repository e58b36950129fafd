"""The expansion's error target (``expansion.tol``): measure along the solution, refit where the agents are, go on.

When a solve converges, and every ``expansion.check_every`` outer iterations during it (the solve's first check
already after ``expansion.first_check``), :func:`expansion_error`
compares the expansion with the exact kernel on the current trajectories (:func:`mfcx.kernel_relative_error`: the
per-step interaction ``F_r`` against the exact ``F`` of the same agents, and sampled same-step pairs). When the
worst step's relative error exceeds the target, :func:`refit_expansion` places Nystrom landmarks
(:mod:`mfcx._nystrom`) of every time step on the swarm's positions around that step, :func:`map_prices` carries
``a`` over to the new features (the agents then feel the same interaction forces), and the solve continues from
the current controls as a new stage; on target, the same stage goes on from its snapshot. :func:`solve_to_tolerance`
is that loop, :func:`stage_runner` runs one stage of a :class:`mfcx.PrimalDual` and :func:`coupled_stage_runner`
one of the coupled baseline's ``J_r`` form (:class:`mfcx.Coupled`), :func:`solve_with_target` is the Python entry
point for both. Agents stay independent given the broadcast prices: the refit and the map use the positions
the solve already gathers, between outer iterations.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._compile_clock import compile_seconds
from ._config import ExpansionConfig
from ._coupled import Coupled
from ._driver import RESULTS
from ._features import KernelExpansion
from ._hermite import HermiteFeatures, fit_hermite_steps
from ._interaction import kernel_relative_error, mean_features
from ._nystrom import fit_nystrom_steps
from ._primal_dual import Solution
from ._problem import Problem

#: agents whose positions k-means sees at each step when placing landmarks (a fixed random subsample beyond that)
MAX_FIT_AGENTS = 5_000
#: agents per step whose values and gradients the price map is fitted on
MAX_MAP_AGENTS = 500
#: the smallest singular value, relative to the largest, that the price map's float64 normal equations resolve
#: (their Gram's round-off is about rows x 1e-16 of its largest eigenvalue): a finer cut (float64 rows) takes the
#: SVD of each step's rows instead, as do fewer rows than prices
GRAM_FLOOR = 1e-6


def positions_of(problem: Problem, states: np.ndarray) -> np.ndarray:
    """The agents' positions at steps 1..n: ``states[:, 1:, :position_dim]``, shape (N, n, dim)."""
    return np.asarray(states)[:, 1:, : problem.dynamics.position_dim]


def expansion_error(problem: Problem, states: np.ndarray, *, seed: int = 0) -> dict[str, float] | None:
    """:func:`mfcx.kernel_relative_error` of the problem's expansion along trajectories ``states`` (N, n+1, d);
    None for a single agent (no pairs: there is no interaction to measure)."""
    if np.shape(states)[0] < 2:
        return None
    return kernel_relative_error(problem.kernel, problem.expansion, positions_of(problem, states), seed=seed)


def refit_expansion(problem: Problem, states: np.ndarray, r: int, *, seed: int = 0, follow: int = 0) -> Problem:
    """The problem with Nystrom features of ``r`` landmarks per time step, placed at the k-means centres of the
    agents' positions around that step along ``states`` (:func:`mfcx.fit_nystrom_steps`; at most
    :data:`MAX_FIT_AGENTS` agents, a fixed subsample; ``follow`` > 0: Lloyd iterations of each later step from the
    step before's landmarks): every step's landmarks cover the swarm where it is then, so no reference path is
    needed (any kernel). Its arrays are float32 values (:meth:`mfcx.NystromFeatures.from_landmarks`): the refit of
    a float64 run is the same map when a float32 session reuses it. Hermite features stay Hermite: ``r`` of them
    per step, for the Gaussian measure of the swarm around that step (:func:`mfcx.fit_hermite_steps`, float32
    values too)."""
    pos = positions_of(problem, states)
    if pos.shape[0] > MAX_FIT_AGENTS:
        pos = pos[np.sort(np.random.default_rng(seed).choice(pos.shape[0], MAX_FIT_AGENTS, replace=False))]
    if isinstance(problem.expansion.features, HermiteFeatures):
        features = fit_hermite_steps(problem.kernel, pos, r, float32_values=True)
    else:
        features = fit_nystrom_steps(problem.kernel, pos, r, seed, follow=follow, float32_values=True)
    return replace(problem, expansion=KernelExpansion(features))


def _field_rows(expansion: KernelExpansion, x: Array, k: Array, scale: float) -> tuple[Array, Array]:
    """Per position: the features and ``scale`` times their Jacobian, stacked as (1 + dim) rows of r."""
    zeta = expansion.zeta(x, k)
    jac = jax.jacfwd(lambda p: expansion.zeta(p, k))(x)  # (r, dim)
    return zeta, scale * jac.T


def consistent_prices(expansion: KernelExpansion, positions: np.ndarray) -> np.ndarray:
    """``K_r c``: the prices of the mean features of agents at ``positions`` (N, n, dim) under ``expansion``,
    (n, r): the fixed point of every outer loop's dual step (its dual residual is 0)."""
    c = _step_means(expansion, jnp.asarray(positions))
    return np.asarray(c @ expansion.K_r.astype(c.dtype), dtype=np.float64)


@eqx.filter_jit  # one program per shape, the map's arrays its arguments: a later refit of the same shape reuses it
def _step_means(expansion: KernelExpansion, pos: Array) -> Array:
    """The mean features ``c_k`` (n, r) of positions (N, n, dim), one step at a time: a step's features of all
    agents, (N, r), are the largest array."""
    steps = jnp.arange(1, pos.shape[1] + 1)
    return jax.lax.map(lambda xk: mean_features(expansion, xk[0], xk[1]), (jnp.swapaxes(pos, 0, 1), steps))


@eqx.filter_jit  # one program, the maps' arrays its arguments (op by op, quad-1k's rows took 4 s, most of it compiling)
def _price_rows(
    old: KernelExpansion, new: KernelExpansion, pos: Array, a: Array, length_scale: float
) -> tuple[Array, Array]:
    """Per step: the rows of :func:`map_prices`' least squares (the new features and ``length_scale`` times their
    Jacobian at each position) and their targets (the old field ``a_k^T zeta_k`` and its scaled gradient)."""
    priced = old.priced(a)

    def one_step(xs: Array, k: Array) -> tuple[Array, Array]:
        target_v, target_g = jax.vmap(jax.value_and_grad(lambda p: priced(p, k)))(xs)
        phi, jac = jax.vmap(lambda p: _field_rows(new, p, k, length_scale))(xs)
        return (
            jnp.concatenate([phi, jac.reshape(-1, phi.shape[1])]),
            jnp.concatenate([target_v, length_scale * target_g.reshape(-1)]),
        )

    return jax.vmap(one_step, in_axes=(1, 0))(pos, jnp.arange(1, pos.shape[1] + 1))


def map_prices(
    old: KernelExpansion,
    new: KernelExpansion,
    a: np.ndarray,
    positions: np.ndarray,
    *,
    length_scale: float = 1.0,
    prior: np.ndarray | None = None,
) -> np.ndarray:
    """Prices for the ``new`` features under which the agents feel what they felt under ``old`` with ``a``.

    Per step ``k``: least squares on the interaction field ``a_k^T zeta_k(x)`` and its gradient (the force, scaled
    by the kernel's ``length_scale`` so that both are in the field's units) at the agents' positions
    ``positions`` (N, n, dim) (at most :data:`MAX_MAP_AGENTS` of them). The rows are evaluated in the session's
    precision and solved in float64 by a truncated SVD (singular values below ``max(rows, r)`` times the rows'
    machine epsilon of the largest are noise; from the rows' Gram, every step at once, where that cut is above
    :data:`GRAM_FLOOR` and the rows are at least as many as the prices); the directions of the new prices that
    the field does not determine (20 agents, 100 landmarks per step) keep the value of ``prior`` (n, r_new;
    default 0): with :func:`consistent_prices`, the dual step's own fixed point. Normal equations in float32 made
    those directions noise of any size: quad-20's first refit put the dual residual at 1.1e5. Returns (n, r_new).
    """
    pos = jnp.asarray(positions)
    if pos.shape[0] > MAX_MAP_AGENTS:
        pos = pos[np.linspace(0, pos.shape[0] - 1, MAX_MAP_AGENTS).round().astype(int)]

    rows, targets = _price_rows(old, new, pos, jnp.asarray(a), length_scale)
    rcond = max(rows.shape[1:]) * float(jnp.finfo(rows.dtype).eps)
    rows, targets = np.asarray(rows, np.float64), np.asarray(targets, np.float64)
    out = np.zeros((rows.shape[0], new.r)) if prior is None else np.array(prior, np.float64)
    rhs = targets - np.einsum("kij,kj->ki", rows, out)  # the change from the prior, in the rows' span only
    if rcond < GRAM_FLOOR or rows.shape[1] < rows.shape[2]:  # a finer cut, or fewer rows than prices (a small
        for k in range(rows.shape[0]):  # swarm's: each step's SVD is then the smaller problem)
            out[k] += np.linalg.lstsq(rows[k], rhs[k], rcond=rcond)[0]
        return out
    # the same truncated SVD from the rows' Gram, every step at once: its eigenvalues are the squared singular
    # values (7x faster than a LAPACK least squares per step at quad-1k's 50 steps of 2,000 rows and 100 prices)
    lam, vec = np.linalg.eigh(np.matmul(rows.transpose(0, 2, 1), rows))
    keep = lam > rcond**2 * lam[:, -1:]
    proj = np.einsum("kji,kj->ki", vec, np.einsum("kij,ki->kj", rows, rhs))
    return out + np.einsum("kij,kj->ki", vec, np.where(keep, proj / np.where(keep, lam, 1.0), 0.0))


def next_landmarks(problem: Problem, config: ExpansionConfig, done: int) -> int:
    """Landmarks of refinement ``done + 1``: the current r first, then ``growth`` times more (at most ``max_r``)."""
    r = problem.r if done == 0 else int(np.ceil(problem.r * config.growth))
    return max(1, min(r, config.max_r))


def refine(
    problem: Problem, sol: Solution, config: ExpansionConfig, done: int, *, mapped: bool = True, prices: bool = True
) -> tuple[Problem, np.ndarray | None]:
    """Refinement ``done + 1`` after the solution ``sol``: (the problem with refitted features, the first prices
    of the next stage): ``mapped``, the solution's ``a`` carried over (:func:`map_prices`, held at the current
    swarm's :func:`consistent_prices` where the agents' field leaves it free); otherwise those prices alone (the
    start of a loop that prices the current iterate, :class:`mfcx.ProximalJacobi`); ``prices=False``: none (a
    solver without prices, the coupled baseline)."""
    new = refit_expansion(problem, sol.states, next_landmarks(problem, config, done), seed=done, follow=config.follow)
    if not prices:
        return new, None
    pos = positions_of(problem, sol.states)
    a_kc = consistent_prices(new.expansion, pos)
    if not mapped:
        return new, a_kc
    scale = problem.kernel.length_scale
    return new, map_prices(problem.expansion, new.expansion, sol.a, pos, length_scale=scale, prior=a_kc)


def needs_refinement(error: dict | None, config: ExpansionConfig, done: int, budget_left: int) -> bool:
    """Whether to refit: the target is set and missed (measured), and refits and outer iterations are left."""
    return (
        error is not None
        and config.tol > 0
        and error["interaction_rel_error_max"] > config.tol
        and done < config.refinements
        and budget_left > 0
    )


class KeepLast:
    """What the driver writes checkpoints to during a stage: the last snapshot is kept in memory (a check's
    continuation resumes from it) and passed on to ``inner`` (a :class:`mfcx.Checkpointer`, or None)."""

    def __init__(self, inner=None):
        self.inner, self.last = inner, None

    def due(self, iteration: int) -> bool:
        return self.inner is not None and self.inner.due(iteration)

    def write(self, snapshot) -> None:
        self.last = snapshot
        if self.inner is not None:
            self.inner.write(snapshot)


StageRun = tuple[Solution, object, bool]  # (solution, last snapshot or None, stopped for a check)


def stage_runner(
    solver,
    x0: np.ndarray,
    *,
    callback: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    checkpointer: Callable[[Problem, int], object] | None = None,
    a_default: np.ndarray | None = None,
) -> Callable[..., StageRun]:
    """The ``solve_stage`` of :func:`solve_to_tolerance` for a :class:`mfcx.PrimalDual`: ``run(problem, theta0, a0,
    budget, resume, stop_at)`` solves at most ``budget`` outer iterations (``resume``: a snapshot of this stage to
    continue from), stopping after iteration ``stop_at`` for a check of the expansion; the callback sees iterations
    and times counted on from ``offset`` (the stages before: their iterations, their seconds and their count, the
    records' ``expansion_stage``). ``checkpointer(problem,
    before)`` makes the stage's checkpointer (``before``: the outer iterations of the stages before it, so that what
    it reports is numbered on); ``a_default`` is the ``a0`` when none is given (a reuse's fixed prices)."""
    programs: dict = {}  # the compiled per-agent programs of the current problem (PrimalDual.solve's cache)

    def run(
        problem: Problem,
        theta0,
        a0,
        budget: int,
        resume=None,
        stop_at: int | None = None,
        offset: tuple[int, float, int] = (0, 0.0, 0),
        loop_stage: int = 1,
    ) -> StageRun:
        keep = KeepLast(None if checkpointer is None else checkpointer(problem, offset[0]))
        seen = [0 if resume is None else resume.iteration]
        check = [False]
        stage_solver = continued_solver(solver, loop_stage, offset[0])
        relabel = stage_solver.outer is not solver.outer

        def on_record(rec: dict) -> None:
            seen[0] = rec["iteration"]
            if relabel:
                rec = rec | {"outer_stage": loop_stage}
            if callback is not None:  # numbered and timed on from the stages before
                callback(_counted_on(rec, offset))

        def stop() -> bool:
            if should_stop is not None and should_stop():
                return True
            check[0] = stop_at is not None and seen[0] >= stop_at
            return check[0]

        sol = replace(stage_solver, max_outer=max(budget, 0)).solve(
            problem,
            x0,
            theta0=theta0,
            a0=a_default if a0 is None else a0,
            callback=on_record,
            resume=resume,
            checkpoint=keep,
            should_stop=stop,
            programs=programs,  # a stage that goes on after a check compiles nothing again
        )
        if relabel:  # the stage numbers of the loop it continues
            sol = replace(sol, history=[rec | {"outer_stage": loop_stage} for rec in sol.history])
            sol = replace(sol, final=sol.final | {"outer_stage": loop_stage})
        return sol, keep.last, check[0] and sol.stop_reason == "interrupted"

    return run


def _counted_on(rec: dict, offset: tuple[int, float, int]) -> dict:
    """A stage's record numbered and timed on from ``offset`` (the iterations and seconds of the stages before, and
    the stage's index: the merged history's ``expansion_stage``)."""
    counted = {"iteration": offset[0] + rec["iteration"], "wall_time_s": offset[1] + rec["wall_time_s"]}
    return rec | counted | {"expansion_stage": offset[2]}


@dataclass(frozen=True)
class CoupledSegment:
    """Where a coupled stage stopped for a check: its controls and the records of its iterations so far."""

    theta: np.ndarray
    history: list[dict]


def coupled_stage_runner(
    solver: Coupled, x0: np.ndarray, *, callback: Callable[[dict], None] | None = None
) -> Callable[..., StageRun]:
    """The ``solve_stage`` of :func:`solve_to_tolerance` for the coupled baseline: one L-BFGS over all agents'
    controls from ``theta0`` (None: the start controls) with the iterations left of the shared budget, on the
    stage's problem (``J_r`` with its expansion), stopping after iteration ``stop_at`` of the stage for a check of
    the expansion. ``resume``: the :class:`CoupledSegment` of such a stop, which the stage goes on from (its
    controls, its records; L-BFGS's memory starts afresh, so a checked run takes other iterates than an unchecked
    one). ``a0`` is not used: the coupled objective has no prices. Records are numbered and timed on from
    ``offset``, as in :func:`stage_runner`."""
    if solver.form != "expanded":
        raise ValueError(f"coupled.form: an error target needs the expanded form (J_r), got {solver.form!r}")

    def run(problem: Problem, theta0, a0, budget: int, resume=None, stop_at=None, offset=(0, 0.0, 0), loop_stage=1):
        on_record = None if callback is None else lambda rec: callback(_counted_on(rec, offset))
        start, history = (theta0, None) if resume is None else (resume.theta, resume.history)
        cap = budget if stop_at is None else min(budget, stop_at)
        sol = replace(solver, max_iterations=max(cap, 1)).solve(
            problem, x0, theta0=start, history=history, callback=on_record
        )
        checked = sol.stop_reason == RESULTS.max_iterations and sol.fault is None and cap < budget
        return sol, (CoupledSegment(sol.theta, sol.history) if checked else None), checked

    return run


def continued_solver(solver, loop_stage: int, done: int = 0):
    """The solver of a stage after a refit made while the outer loop was in ``loop_stage``, ``done`` dual updates
    into the solve: the same solver with :meth:`mfcx.OuterLoop.continued`'s loop and
    :meth:`mfcx.PrimalSolver.continued`'s primal solver (each itself unless it says otherwise; a continued primal
    solver keeps its state's shape, so that the stage's checkpoints have the same template)."""
    outer, primal = solver.outer.continued(loop_stage), solver.primal.continued(done)
    if outer is solver.outer and primal is solver.primal:
        return solver
    return replace(solver, outer=outer, primal=primal)


def loop_stage_of(sol: Solution) -> int:
    """The outer loop's stage at the last iterate of ``sol`` (1 when nothing was recorded)."""
    return int(sol.history[-1].get("outer_stage", 1)) if sol.history else 1


@dataclass(frozen=True)
class Stage:
    """What the merged solution keeps of a finished stage (also stored with a refined expansion, for a resume)."""

    history: list[dict]
    wall_time_s: float
    compile_time_s: float
    expansion_time_s: float = 0.0  # its checks of the expansion and the refit that ended it

    @property
    def outer_iterations(self) -> int:
        return len(self.history)

    @staticmethod
    def of(sol: Solution) -> Stage:
        times = (sol.wall_time_s, sol.compile_time_s, sol.expansion_time_s)
        return Stage([dict(h) for h in sol.history], *(float(t) for t in times))

    def to_dict(self) -> dict:
        return {
            "history": self.history,
            "wall_time_s": self.wall_time_s,
            "compile_time_s": self.compile_time_s,
            "expansion_time_s": self.expansion_time_s,
        }

    @staticmethod
    def from_dict(d: dict) -> Stage:  # a run of an earlier release stored no expansion time: 0
        times = (d["wall_time_s"], d["compile_time_s"], d.get("expansion_time_s", 0.0))
        return Stage(list(d["history"]), *(float(t) for t in times))


def merge_stages(done: list[Stage], last: Solution) -> Solution:
    """One :class:`mfcx.Solution` of consecutive stages: the last stage's iterate, every stage's records in one
    history (iterations numbered on, ``expansion_stage`` added, times cumulative), times summed."""
    history: list[dict] = []
    t_offset = 0.0
    for index, stage in enumerate([*done, Stage.of(last)]):
        for rec in stage.history:
            wall = t_offset + float(rec.get("wall_time_s", 0.0))
            history.append(rec | {"iteration": len(history) + 1, "expansion_stage": index, "wall_time_s": wall})
        t_offset = history[-1]["wall_time_s"] if history else t_offset
    before = sum(s.outer_iterations for s in done)
    final = dict(last.final)
    if history:  # the final record's iteration and time are the merged history's
        final |= {"iteration": len(history), "wall_time_s": history[-1]["wall_time_s"], "expansion_stage": len(done)}
    if "best_iteration" in final:
        best = final["best_iteration"] + before
        final |= {"best_iteration": best, "iteration": best, "wall_time_s": history[best - 1]["wall_time_s"]}
    return replace(
        last,
        history=history,
        final=final,
        # numbered on, as the records are (a stage's checkpoint counts its own iterations)
        checkpoint_iteration=None if last.checkpoint_iteration is None else before + last.checkpoint_iteration,
        wall_time_s=sum(s.wall_time_s for s in done) + last.wall_time_s,
        compile_time_s=sum(s.compile_time_s for s in done) + last.compile_time_s,
        expansion_time_s=sum(s.expansion_time_s for s in done) + last.expansion_time_s,
    )


def report(config: ExpansionConfig, error: dict, refinements: list[dict], stages: list[int], problem) -> dict:
    """What the summary shows of the error target: ``expansion`` (the target, whether the error along the
    solution meets it, the refits, the final map), ``expansion_stage_iterations`` (outer iterations per stage) and
    ``expansion_refinements`` (per refit: where it happened, the error that triggered it, the landmarks placed,
    the outer loop's stage the next stage went on in)
    and ``kernel_rel_error`` (the error reached, ``error``: the summary's, not measured a second time)."""
    feats = problem.expansion.features
    worst = None if error is None else error["interaction_rel_error_max"]
    return {
        "kernel_rel_error": error,
        "expansion": {
            "tol": config.tol,
            # one agent: nothing to measure, so the target is neither met nor missed
            "met": None if worst is None else bool(config.tol == 0 or worst <= config.tol),
            "interaction_rel_error_max": worst,
            "refinements": len(refinements),
            "features": feats.describe()["type"],
            "r": problem.r,
            "per_step_landmarks": bool(getattr(feats, "stepwise", False)),
        },
        "expansion_stage_iterations": stages,
        "expansion_refinements": [
            {
                "at_stage_iteration": step["at_stage_iteration"],
                "error_before_max": step["error_before"]["interaction_rel_error_max"],
                "error_before_mean": step["error_before"]["interaction_rel_error_mean"],
                "landmarks": step["landmarks"],
                "loop_stage": int(step.get("loop_stage", 1)),
            }
            for step in refinements
        ],
    }


def solve_to_tolerance(
    problem: Problem,
    config: ExpansionConfig,
    max_outer: int,
    solve_stage: Callable[..., StageRun],
    *,
    on_refine: Callable[[Problem, np.ndarray, np.ndarray, list[dict], list[Stage]], None] | None = None,
    done: list[Stage] | None = None,
    refinements: list[dict] | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
    resume=None,
    carry_prices: bool = True,
) -> tuple[Problem, Solution, dict]:
    """Solve, measure the expansion along the solution, refine and continue until it meets ``config.tol``.

    The expansion is checked when a stage converges and, during a stage, every ``config.check_every`` outer
    iterations (the stage stops there, and continues from its own snapshot, the same iterates as without the
    stop, when the target is met). A check that misses the target, with refits and budget left, refits
    (:func:`refine`) and starts a new stage from the current controls and the mapped ``a``; the stages share
    ``max_outer``. ``solve_stage``: :func:`stage_runner`'s ``run``. ``on_refine(problem, theta0, a0, refinements,
    done)`` is called with each refined problem and its stage's start before that stage is solved (a run directory
    stores them). ``done``/``refinements``/``start``/``resume``: the finished stages, the refinements, the current
    stage's start and its snapshot, of an interrupted run (a resume of the given, refined, ``problem``).
    ``carry_prices=False``: a solver without prices (the coupled baseline) gets no prices at a refit (neither the map
    of ``a`` nor ``K_r c``).
    Returns (the last problem, the merged solution (:func:`merge_stages`), the summary's entries (:func:`report`)).
    """
    done = list(done or [])
    steps = list(refinements or [])
    theta0, a0 = start if start is not None else (None, None)
    every = config.check_every if config.tol > 0 and config.refinements > len(steps) else 0

    def left() -> int:
        return max_outer - sum(s.outer_iterations for s in done)

    def next_check(iteration: int) -> int | None:
        if every == 0:
            return None
        regular = (iteration // every + 1) * every
        if not steps and iteration < config.first_check:  # the solve's first stage: its first check may come early
            return min(config.first_check, regular)
        return regular

    # wall, compile and expansion time of the earlier segments of a stage continued after a check, and of its checks
    carried = [0.0, 0.0, 0.0]

    def timed(fn, *args, **kwargs):  # a check or refit of the expansion, its seconds carried by the current stage
        t, c = time.perf_counter(), compile_seconds()
        out = fn(*args, **kwargs)
        compiling = compile_seconds() - c  # its programs' first calls: compilation, reported apart as the solver's
        carried[1] += compiling
        carried[2] += time.perf_counter() - t - compiling
        return out

    def with_carried(sol: Solution) -> Solution:
        return replace(
            sol,
            wall_time_s=sol.wall_time_s + carried[0],
            compile_time_s=sol.compile_time_s + carried[1],
            expansion_time_s=sol.expansion_time_s + carried[2],
        )

    def offset() -> tuple[int, float, int]:  # the stages before the current one: iterations, seconds, count
        seconds = sum(float(s.history[-1]["wall_time_s"]) for s in done if s.history)
        return max_outer - left(), seconds, len(done)

    loop_stage = int(steps[-1].get("loop_stage", 1)) if steps else 1  # where the current stage's loop began
    sol, snap, checked = solve_stage(
        problem, theta0, a0, left(), resume, next_check(resume.iteration if resume else 0), offset(), loop_stage
    )
    error = None
    while sol.converged or checked:
        error = timed(expansion_error, problem, sol.states)
        if needs_refinement(error, config, len(steps), left() - sol.outer_iterations):
            # the next stage's loop goes on where this one was (OuterLoop.continued); a later stage of the loop
            # starts from the current iterate's own prices, the first from the mapped ones
            loop_stage = loop_stage_of(sol)
            new, a0 = timed(refine, problem, sol, config, len(steps), mapped=loop_stage == 1, prices=carry_prices)
            steps.append(
                {
                    "error_before": error,
                    "landmarks": new.r,
                    "at_stage_iteration": sol.outer_iterations,
                    "loop_stage": loop_stage,
                }
            )
            done.append(Stage.of(with_carried(sol)))
            carried = [0.0, 0.0, 0.0]
            if on_refine is not None:
                on_refine(new, sol.theta, a0, steps, done)
            problem, error = new, None
            every = every if config.refinements > len(steps) else 0
            sol, snap, checked = solve_stage(problem, sol.theta, a0, left(), None, next_check(0), offset(), loop_stage)
        elif checked:  # on target: the same stage goes on from where it stopped
            carried[:2] = [carried[0] + sol.wall_time_s, carried[1] + sol.compile_time_s]
            sol, snap, checked = solve_stage(
                problem, None, None, left(), snap, next_check(sol.outer_iterations), offset(), loop_stage
            )
            error = None
        else:
            break
    if error is None:
        error = timed(expansion_error, problem, sol.states)
    sol = with_carried(sol)
    stages = [s.outer_iterations for s in done] + [sol.outer_iterations]
    return problem, merge_stages(done, sol), report(config, error, steps, stages, problem)


def solve_with_target(
    solver, problem: Problem, x0: np.ndarray, target: ExpansionConfig | None = None, *, callback=None
) -> tuple[Problem, Solution, dict]:
    """``solver.solve(problem, x0)`` with the expansion's error target ``target`` (default
    :class:`ExpansionConfig`'s): checks, refits and continues as :func:`solve_to_tolerance` says. A
    :class:`mfcx.PrimalDual`'s stages share ``solver.max_outer``; a :class:`mfcx.Coupled` of the expanded form
    (``J_r``) is checked when it converges and every ``target.coupled_check_every`` L-BFGS iterations (0: only
    then), its stages sharing ``solver.max_iterations`` (the exact form has no expansion to check: it is solved
    once, and the target's entries are empty). Returns (the last problem, its merged solution, the summary's entries
    of the target (:func:`report`))."""
    target = target or ExpansionConfig()
    if isinstance(solver, Coupled):
        if solver.form == "exact":
            return problem, solver.solve(problem, x0, callback=callback), {}
        run = coupled_stage_runner(solver, x0, callback=callback)
        in_iterations = replace(target, check_every=target.coupled_check_every, first_check=0)  # L-BFGS iterations
        return solve_to_tolerance(problem, in_iterations, solver.max_iterations, run, carry_prices=False)
    run = stage_runner(solver, x0, callback=callback)
    return solve_to_tolerance(problem, target, solver.max_outer, run)
