"""End-to-end runs: config -> problem -> solve -> run directory, and reuse of a saved ``a``.

These are the functions the CLI calls; they are importable and return their results, so experiments and
tests use them directly.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import _checkpoint
from . import _run_files as rd
from ._checkpoint import Checkpointer
from ._config import RunConfig, load_run_config, load_toml
from ._coupled import Coupled
from ._metrics import swarm_metrics
from ._presets import FROM_CONFIG, PRESETS, build_backend, build_initial, build_kernel, build_problem, build_solver
from ._primal_dual import PrimalDual, Solution
from ._problem import Problem
from ._refine import Stage, continued_solver, solve_to_tolerance, solve_with_target, stage_runner
from ._warm import FittedStart
from .outer import Reuse
from .primal import Switch
from .primal._precondition import Preconditioner, mean_curvature, takes_preconditioner, with_preconditioner

SUMMARY_KEYS = (
    "converged",
    "outer_iterations",
    "primal_grad_norm",
    "dual_residual",
    "mfc_grad_norm",
    "worst_agent_grad_norm",
    "objective_Jr",
    "objective_J_exact",
    "wall_time_s",
    "compile_time_s",
    "expansion_time_s",
    "agents",
    "mean_final_distance",
    "max_final_distance",
    "fraction_within_0_5",
    "min_pair_distance",
    "kernel_rel_error",
    "stopped",
    "best_iteration",
    "unconverged_agents",
)
CHECKPOINT_FILE = "checkpoint.npz"
START_FILE = "start.npz"  # a reuse's warm start (mfcx._warm)
PRECONDITION_FILE = "precondition.npz"  # a reuse's L-BFGS preconditioner (mfcx.primal._precondition)
EXPANSION_FILE = "expansion.npz"  # a refined expansion (mfcx._refine), written when a solve refits its features
LOG_FILE = "log.txt"
STOPPED = {
    "tolerance": "converged",
    "max_outer": "max_outer",
    "stalled": "stalled",
    "interrupted": "interrupted",
    "nonfinite": "numerical_fault",
}


def resolve_config(spec: str) -> RunConfig:
    """A preset name or the path of a TOML config."""
    if spec in PRESETS:
        return PRESETS[spec]
    if spec.endswith(".toml") or Path(spec).exists():
        return load_toml(spec, PRESETS)
    raise ValueError(f"preset: unknown preset or config file {spec!r} (presets: {', '.join(PRESETS)})")


def solver_for(cfg: RunConfig, *, reuse: bool = False, precondition: Preconditioner | None = None) -> PrimalDual:
    """The solver of a config's solve, or (``reuse``) of a reuse of a saved ``a``: the same with :class:`mfcx.Reuse`;
    its L-BFGS preconditioned by ``precondition`` (:func:`source_preconditioner`) when one is given."""
    solver = replace(build_solver(cfg.solver, reuse=reuse), backend=build_backend(cfg.backend))
    solver = replace(solver, primal=with_preconditioner(solver.primal, precondition))
    return replace(solver, outer=Reuse()) if reuse else solver


def source_preconditioner(cfg: RunConfig, run: Path, problem: Problem, a: np.ndarray) -> Preconditioner | None:
    """A reuse's L-BFGS preconditioner from the source run's solved agents (``solution.npz``) at its ``a``
    (:func:`curvature_preconditioner`); None for a run without ``solution.npz``."""
    path = Path(run) / "solution.npz"
    if not path.is_file() or not wants_preconditioner(cfg):
        return None
    arrays, _ = rd.load_solution(path)
    return curvature_preconditioner(cfg, problem, arrays["x0"], arrays["theta"], a)


def wants_preconditioner(cfg: RunConfig) -> bool:
    """Whether a reuse of ``cfg`` is preconditioned: ``solver.precondition = "auto"`` and its primal solver runs
    L-BFGS."""
    return cfg.solver.precondition != "none" and takes_preconditioner(build_solver(cfg.solver, reuse=True).primal)


def curvature_preconditioner(
    cfg: RunConfig, problem: Problem, x0: np.ndarray, theta: np.ndarray, a: np.ndarray
) -> Preconditioner | None:
    """A reuse's L-BFGS preconditioner (``solver.precondition = "auto"``): the mean curvature of solved agents
    (initial states ``x0``, controls ``theta``: the first :data:`mfcx.primal._precondition.DEFAULT_SAMPLE` are used)
    at the prices ``a`` they were solved against (:func:`mfcx.mean_curvature`); None with ``"none"``, for a primal
    solver without L-BFGS or controls too many for a dense matrix."""
    if not wants_preconditioner(cfg):
        return None
    return mean_curvature(problem, x0, theta, a, floor=cfg.solver.precondition_floor)


def resumed_preconditioner(out: Path) -> Preconditioner | None:
    """The preconditioner a reuse in ``out`` began with (``precondition.npz``), or None (none, or a reuse of an
    earlier release): what its resume runs with."""
    path = Path(out) / PRECONDITION_FILE
    return rd.load_preconditioner(path) if path.is_file() else None


def precondition_label(precondition: Preconditioner | None, *, timed: bool = True) -> dict:
    """The summary's record of a reuse's L-BFGS preconditioner (``timed``: with the seconds its Hessians took, when
    computed here; without, a record that compares equal across runs)."""
    if precondition is None:
        return {"kind": "none"}
    return precondition.describe() | ({"seconds": precondition.seconds} if timed and precondition.seconds else {})


def stop_rule(solver: PrimalDual) -> dict:
    """The summary's record of the primal solver that ran (``primal_solver``: ``solver.primal = "auto"`` is a
    solve's L-BFGS or a reuse's L-BFGS then iLQR) and of the stopping rule (``stop``: ``"averaged"`` or
    ``"agents"``, with its ``quantile``): which criterion ``converged`` refers to (both are always reported:
    ``primal_grad_norm`` and ``unconverged_agents`` / ``worst_agent_grad_norm``)."""
    return (
        {"primal_solver": primal_label(solver.primal), "stop": solver.stop}
        | ({"stop_quantile": solver.quantile} if solver.stop == "agents" else {})
        | ({"finish": solver.finish} if not solver.outer.needs_prices else {})
    )


def primal_label(primal) -> str:
    """A primal solver in a few words for the summary: its class, and a switch's two solvers and turn."""
    if isinstance(primal, Switch):
        return f"{primal_label(primal.first)} for {primal.after} updates, then {primal_label(primal.then)}"
    return type(primal).__name__


def summarise(
    problem: Problem, sol: Solution, *, exact: bool = True, seed: int = 0, target: dict | None = None
) -> dict:
    """``summary.json`` of a primal-dual solution; ``target``: the error target's entries
    (:func:`mfcx._refine.report`), whose measured error is the summary's ``kernel_rel_error``."""
    last = sol.final
    out = {
        "converged": bool(sol.converged),
        "outer_iterations": sol.outer_iterations,
        "primal_grad_norm": last.get("primal_grad_norm"),
        "dual_residual": last.get("dual_residual"),
        "mfc_grad_norm": last.get("mfc_grad_norm"),
        "worst_agent_grad_norm": last.get("worst_agent_grad_norm"),
        "objective_Jr": last.get("objective_Jr"),
        # the whole run's (its last record's: cumulative over a resume), not the returned iterate's, which is an
        # earlier one (best_iteration) when the budget ran out first
        "wall_time_s": sol.history[-1].get("wall_time_s", sol.wall_time_s) if sol.history else sol.wall_time_s,
        "compile_time_s": sol.compile_time_s,
        # the error target's checks and refits (this session's, and those of the stages a resume read back)
        "expansion_time_s": sol.expansion_time_s,
        "stopped": STOPPED.get(sol.stop_reason, sol.stop_reason),
        "unconverged_agents": last.get("unconverged_agents"),
    }
    if "best_iteration" in last:  # out of budget: the criteria and J_r above are this iteration's
        out["best_iteration"] = last["best_iteration"]
    if sol.fault is not None:
        out["fault"] = sol.fault
    if sol.checkpoint_iteration is not None:
        out["checkpoint_iteration"] = sol.checkpoint_iteration
    target = dict(target or {})
    error = target.pop("kernel_rel_error", None)
    out |= swarm_metrics(problem, sol.x0, sol.theta, sol.states, exact=exact, seed=seed, kernel_error=error)
    return out | target


def write_run(
    out: Path,
    cfg: RunConfig,
    problem: Problem,
    sol: Solution,
    summary: dict,
    *,
    force: bool,
    command: list[str] | None,
    extra: dict | None = None,
) -> Path:
    """Write a complete run directory atomically (a temporary folder renamed into place)."""
    with rd.RunWriter(out, force) as w:
        w.text("config.toml", cfg.to_toml())
        w.json("meta.json", rd.run_meta(problem, cfg.problem.seed, command) | (extra or {}))
        _write_results(w.tmp, problem, sol, summary)
        return w.commit()


def _write_results(out: Path, problem: Problem, sol: Solution, summary: dict) -> None:
    """A solve's results, each file atomically and ``summary.json`` last (its presence marks a finished run).

    After a numerical fault no ``dual.npz`` is written (the run's ``a`` must not be reused); the last good
    iterate is still in ``solution.npz`` (and in the checkpoint of a checkpointed run).
    """
    from . import _io

    _io.write_text(out / "history.csv", rd.history_csv(sol.history))
    rd.save_solution(out / "solution.npz", problem, sol.x0, sol.theta, sol.states, sol.a)
    if sol.stop_reason != "nonfinite":
        rd.save_dual(out / "dual.npz", problem, sol.a)
    else:
        (out / "dual.npz").unlink(missing_ok=True)
    _io.write_json(out / "summary.json", _jsonable(summary))


def start_run_dir(
    out: Path, cfg: RunConfig, problem: Problem, *, force: bool, command: list[str] | None, meta: dict | None = None
) -> Path:
    """Create the run directory of a checkpointed solve: ``config.toml`` and ``meta.json`` at once.

    The directory then holds a run in progress (no ``summary.json`` yet): its checkpoint and log are written
    as it goes, so a killed run can be resumed from it.
    """
    rd.check_out_dir(out, force)
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    from . import _io

    _io.write_text(out / "config.toml", cfg.to_toml())
    _io.write_json(out / "meta.json", rd.run_meta(problem, cfg.problem.seed, command) | (meta or {}))
    return out


def finish_run_dir(out: Path, problem: Problem, sol: Solution, summary: dict, *, extra: dict | None = None) -> Path:
    """Write the results of a (possibly interrupted) checkpointed solve into its run directory."""
    from . import _io

    if extra:
        _io.write_json(out / "meta.json", _read_meta(out) | extra)
    _write_results(out, problem, sol, summary)
    return out


def solve_in_dir(
    cfg: RunConfig,
    out: Path,
    *,
    resume: bool = False,
    force: bool = False,
    checkpoint_every: int = 5,
    progress: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
    on_start: Callable[[], None] | None = None,
    exact: bool = True,
    command: list[str] | None = None,
    problem: Problem | None = None,
    reuse_a: np.ndarray | None = None,
    reuse_start: FittedStart | None = None,
    reuse_precondition: Preconditioner | None = None,
    meta: dict | None = None,
) -> tuple[Problem, Solution, dict]:
    """A checkpointed solve into the run directory ``out``, or (``resume``) the continuation of one.

    With ``reuse_a`` it is a reuse run (primal only, ``a`` fixed, paper §V-E): ``problem`` must then be the
    problem rebuilt with the stored features (:func:`load_run`), and ``dual.npz`` with that ``a`` is written
    into ``out`` at the start, so that the run directory alone suffices to resume it; so is its warm start
    ``reuse_start`` (``start.npz``: the agents' first controls, :class:`mfcx.FittedStart`) and its L-BFGS
    preconditioner ``reuse_precondition`` (``precondition.npz``, :class:`mfcx.Preconditioner`). ``meta`` is added to
    ``meta.json``. Resuming reads ``out/checkpoint.npz`` (checked against the problem and solver settings of ``cfg``) and
    continues with the same iterates as an uninterrupted run; the initial states are drawn again from the
    seed and must equal the checkpoint's. ``on_start`` is called once everything is checked, before solving.
    """
    # the agents are the config's: a problem given by the caller (a reuse's, rebuilt from the source run) still
    # takes the states of this config's problem.x0_file when it has one
    initial = None if problem is None or not cfg.problem.x0_file else build_initial(cfg.problem)
    problem = build_problem(cfg) if problem is None else problem
    initial = problem.initial if initial is None else initial
    x0 = initial.sample(cfg.problem.agents, cfg.problem.seed)
    if reuse_a is not None and resume:  # a resumed reuse keeps the preconditioner it began with (or none)
        reuse_precondition = resumed_preconditioner(out)
    solver = solver_for(cfg, reuse=reuse_a is not None, precondition=reuse_precondition)
    target = cfg.expansion if reuse_a is None else replace(cfg.expansion, tol=0.0)  # a reuse keeps its a's features
    state, extra, start = None, None, None
    done: list[Stage] = []
    refinements: list[dict] = []
    if resume:
        from . import _io

        _io.remove_stale_temporaries(out)  # what a kill mid-write left: the resume owns the folder now
        if _checkpoint.shard_folder(out / CHECKPOINT_FILE).is_dir():
            _io.remove_stale_temporaries(_checkpoint.shard_folder(out / CHECKPOINT_FILE))
        if (out / EXPANSION_FILE).is_file():  # a refined stage: its expansion, start and the stages before it
            problem, theta0, a0, refinements, stage_dicts = rd.load_refined(out / EXPANSION_FILE, problem)
            done, start = [Stage.from_dict(d) for d in stage_dicts], (theta0, a0)
        ck = _checkpointer(out, problem, solver, checkpoint_every, on_checkpoint)
        if start is None or _checkpoint_is_for(out / CHECKPOINT_FILE, problem):
            # a stage after a refit may run the loop its predecessor had reached (OuterLoop.continued)
            stage_solver = continued_solver(solver, int(refinements[-1].get("loop_stage", 1)) if refinements else 1)
            state = ck.load(stage_solver.snapshot_template(problem))
            if not state.matches(x0):
                raise ValueError(f"{ck.path}: the checkpoint's initial states differ from those of the config's seed")
        _io.write_text(out / "config.toml", cfg.to_toml())  # solver.max_outer may have changed
        resumed = _read_meta(out).get("resumed", [])
        iteration = sum(d.outer_iterations for d in done) + (state.iteration if state is not None else 0)
        extra = {"resumed": [*resumed, {"from_iteration": iteration, "command": command}]}
    else:
        start_run_dir(out, cfg, problem, force=force, command=command, meta=meta)
        if reuse_a is not None:
            rd.save_dual(out / "dual.npz", problem, reuse_a)
        if reuse_start is not None:
            rd.save_start(out / START_FILE, reuse_start)
        if reuse_a is not None and reuse_precondition is not None:
            rd.save_preconditioner(out / PRECONDITION_FILE, reuse_precondition)
    if reuse_a is not None and resume and (out / START_FILE).is_file():
        reuse_start = rd.load_start(out / START_FILE)
    if reuse_a is not None and start is None and state is None:  # a reuse's first controls (a resume has its own)
        warm = warm_controls(problem, reuse_start, x0)
        start = None if warm is None else (warm, None)
    if on_start is not None:
        on_start()

    def numbered_on(before: int) -> Callable[[int], None] | None:  # a stage's checkpoints, numbered on as the log is
        return None if on_checkpoint is None else lambda it: on_checkpoint(before + it)

    run = stage_runner(
        solver,
        x0,
        callback=progress,
        should_stop=should_stop,
        checkpointer=lambda prob, before: _checkpointer(out, prob, solver, checkpoint_every, numbered_on(before)),
        a_default=reuse_a,
    )

    def on_refine(prob: Problem, theta0, a0, steps: list[dict], finished: list[Stage]) -> None:
        rd.save_refined(out / EXPANSION_FILE, prob, theta0, a0, _jsonable(steps), [s.to_dict() for s in finished])
        _checkpoint.remove(out / CHECKPOINT_FILE)  # the previous stage's: a resume starts this stage afresh

    problem, sol, report = solve_to_tolerance(
        problem,
        target,
        cfg.solver.max_outer,
        run,
        on_refine=on_refine,
        done=done,
        refinements=refinements,
        start=start,
        resume=state,
    )
    summary = summarise(problem, sol, exact=exact, seed=cfg.problem.seed, target=report) | stop_rule(solver)
    if reuse_a is not None:
        summary["start"] = start_label(reuse_start)
        summary["precondition"] = precondition_label(reuse_precondition)
    summary |= meta or {}
    finish_run_dir(out, problem, sol, summary, extra=extra)
    return problem, sol, summary


def _checkpointer(out: Path, problem: Problem, solver: PrimalDual, every: int, on_write) -> Checkpointer:
    return Checkpointer.for_solve(out / CHECKPOINT_FILE, problem, solver, every=every, on_write=on_write)


def _checkpoint_is_for(path: Path, problem: Problem) -> bool:
    """Whether the checkpoint at ``path`` exists and is of ``problem`` (a refinement removes the previous stage's
    checkpoint after writing the refined expansion; a kill in between leaves the old one, which is not resumed)."""
    from . import _io

    if not path.is_file():
        return False
    return _io.read_meta(path).get("fingerprint") == problem.fingerprint()


def solve_config(
    cfg: RunConfig, *, progress: Callable[[dict], None] | None = None, exact: bool = True
) -> tuple[Problem, Solution, dict]:
    """Solve the problem a config describes with its own agents and seed."""
    problem = build_problem(cfg)
    x0 = problem.initial.sample(cfg.problem.agents, cfg.problem.seed)
    solver = replace(build_solver(cfg.solver), backend=build_backend(cfg.backend))
    problem, sol, report = solve_with_target(solver, problem, x0, cfg.expansion, callback=progress)
    return problem, sol, summarise(problem, sol, exact=exact, seed=cfg.problem.seed, target=report) | stop_rule(solver)


def load_run(run_dir: str | Path) -> tuple[RunConfig, Problem, np.ndarray, dict]:
    """Read a run directory for reuse: (config, problem rebuilt with the stored features, a, dual metadata).

    Refuses a missing or corrupted directory, and a stored ``a`` whose problem fingerprint differs from the
    problem that the stored config and features describe.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir}: no such run directory")
    for name in ("config.toml", "dual.npz"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: not a run directory (no {name})")
    cfg = load_run_config(run_dir / "config.toml", PRESETS)
    a, features, K_r, meta = rd.load_dual(run_dir / "dual.npz", kernel=build_kernel(cfg.kernel))
    if meta.get("n") != cfg.problem.n:  # before the stored expansion is fitted to the config's grid
        raise ValueError(
            f"{run_dir / 'dual.npz'}: a was computed for another problem (n = {meta.get('n')} time steps, "
            f"its config.toml gives {cfg.problem.n})"
        )
    centers = meta["centers"] if meta.get("centers_stored") else FROM_CONFIG  # older files: the config's path
    problem = build_problem(cfg, features=features, K_r=K_r, centers=centers)
    problem.require_identity(f"reuse the a of {run_dir}")
    rd.check_same_problem(run_dir / "dual.npz", meta["fingerprint"], problem)
    if a.shape != (problem.n, problem.r):
        raise ValueError(f"{run_dir / 'dual.npz'}: a: expected shape ({problem.n}, {problem.r}), got {a.shape}")
    return cfg, problem, a, meta


def reuse(
    problem: Problem,
    a: np.ndarray,
    x0: np.ndarray,
    cfg: RunConfig,
    progress: Callable[[dict], None] | None = None,
    start: FittedStart | None = None,
    programs: dict | None = None,
    precondition: Preconditioner | None = None,
) -> Solution:
    """Solve the primal alone, agents independent given the fixed ``a`` (paper §V-E); ``start``: the agents' first
    controls fitted to solved agents (:class:`mfcx.FittedStart`; None: the problem's start controls).
    ``programs``: the compiled per-agent programs of earlier reuses of the same problem object and swarm size
    (``PrimalDual.solve``'s cache: ``a`` and the start are arguments of those programs, not constants).
    ``precondition``: the agents' L-BFGS preconditioner (:func:`source_preconditioner`; None: ``gamma I``)."""
    solver = solver_for(cfg, reuse=True, precondition=precondition)
    if a.shape != (problem.n, problem.r):
        raise ValueError(f"a: expected shape ({problem.n}, {problem.r}) (time steps x features), got {a.shape}")
    theta0 = warm_controls(problem, start, x0)
    return solver.solve(problem, x0, a0=a, theta0=theta0, callback=progress, programs=programs)


def start_label(start: FittedStart | None) -> dict:
    """The summary's record of where a reuse's agents started."""
    return {"kind": "initial"} if start is None else start.describe()


def warm_controls(problem: Problem, start: FittedStart | None, x0: np.ndarray) -> np.ndarray | None:
    """The first controls of agents starting at ``x0`` given a warm start (None: the problem's start controls)."""
    if start is None:
        return None
    start.check_for(problem.dynamics.state_dim, problem.n, problem.dynamics.control_dim)
    return start(x0)


def coupled_solve(
    cfg: RunConfig,
    form: str,
    *,
    tol: float | None = None,
    max_iterations: int = 5000,
    progress=None,
    pairs: str = "all",
) -> tuple[Problem, Solution, dict]:
    """The coupled baseline on the problem a config describes, with its own agents and seed: (the last problem,
    the solution, the error target's summary entries). The expanded form (``J_r``) keeps the config's error target
    (``[expansion]``: checked when L-BFGS converges, refitted and solved on from the current controls when missed,
    :func:`mfcx._refine.solve_with_target`); the exact form has no expansion (its entries are empty)."""
    problem = build_problem(cfg)
    x0 = problem.initial.sample(cfg.problem.agents, cfg.problem.seed)
    solver = Coupled(
        form=form,  # type: ignore[arg-type]
        tol=cfg.solver.tol if tol is None else tol,
        max_iterations=max_iterations,
        pairs=pairs,  # type: ignore[arg-type]
    )
    return solve_with_target(solver, problem, x0, cfg.expansion, callback=progress)


def _read_meta(out: Path) -> dict:
    """``meta.json`` of a run directory as a dict ({} when missing or unreadable: it is informational only)."""
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(x) for k, x in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(x) for x in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if np.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
