"""``mfcx solve`` (with ``--resume``), and the checkpointed run it shares with ``mfcx reuse``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import cli as _cli  # the package: see "Patching" in its docstring
from ._common import (
    EXIT_FAULT,
    EXIT_SIGNAL,
    UsageError,
    _check_run_flags,
    _given_states,
    _mode,
    _out_dir,
    _print_summary,
    _worker_lost,
    _write_figures,
    more_passes,
    stall_off,
)


def _resume_dir(path: str) -> Path:
    """The run directory of ``--resume``: a config, a checkpoint, and not already converged."""
    import json

    from .._pipeline import CHECKPOINT_FILE

    run = Path(path)
    if not (run / "config.toml").is_file():
        raise ValueError(f"--resume {run}: not a run directory (no config.toml)")
    if not (run / CHECKPOINT_FILE).is_file():
        raise ValueError(f"--resume {run}: no {CHECKPOINT_FILE} to resume from")
    try:
        converged = json.loads((run / "summary.json").read_text()).get("converged") is True
    except (OSError, ValueError, AttributeError):
        converged = False
    if converged:
        raise ValueError(f"--resume {run}: the run has already converged")
    return run


def _resume_config(args: argparse.Namespace):
    """The config of ``--resume RUN_DIR``: the run's own. A config or overrides given too may change only
    ``solver.max_outer`` (to continue a run that ran out of outer iterations); anything else is refused."""
    from dataclasses import replace

    from .._config import apply_overrides, load_run_config
    from .._pipeline import resolve_config
    from .._presets import PRESETS, with_agents

    run = _resume_dir(args.resume)
    stored = load_run_config(run / "config.toml", PRESETS)
    if args.config is not None:
        cfg = with_agents(apply_overrides(resolve_config(args.config), args.set or []), args.agents, args.seed)
        what = "the config given differs from the run's config.toml"
    else:
        cfg = with_agents(apply_overrides(stored, args.set or []), args.agents, args.seed)
        what = "--set/--agents/--seed would change the run's config"
    if replace(cfg, solver=replace(cfg.solver, max_outer=stored.solver.max_outer), backend=stored.backend) != stored:
        raise ValueError(f"--resume {run}: {what} (only solver.max_outer and [backend] may change on resume)")
    return cfg, run


def _with_backend(cfg, args: argparse.Namespace):
    """The config with ``--backend``/``--workers``/``--address`` applied (the backend never changes the iterates,
    so a resume may change it too)."""
    from dataclasses import replace

    kind, workers, address = (getattr(args, k, None) for k in ("backend", "workers", "address"))
    if kind is None and workers is None and address is None:
        return cfg
    b = cfg.backend
    kind = kind or b.type
    if kind != "ray" and (workers is not None or address is not None):
        raise UsageError('--workers/--address: only with --backend ray (or backend.type = "ray" in the config)')
    return replace(
        cfg,
        backend=replace(
            b,
            type=kind,
            workers=b.workers if workers is None else workers,
            address=b.address if address is None else address,
        ),
    )


def _run_checkpointed(args: argparse.Namespace, cfg, out: Path, verb: str, *, exact: bool, **kw) -> int:
    """A checkpointed solve or reuse into ``out`` with progress, log, graceful stops, figures and exit status.

    Exit status: 0 when it ran to the end (converged or out of outer iterations: see ``converged``),
    130/143 after SIGINT/SIGTERM (checkpoint and summary written), 3 after a numerical fault, 4 after a Ray worker
    was lost for good (resume from the checkpoint).
    """
    from .._interrupt import GracefulStop
    from .._pipeline import LOG_FILE, solve_in_dir, solver_for
    from .._presets import build_backend
    from .._progress import Progress, RunLog
    from ..backends import WorkerLost

    cfg = _with_backend(cfg, args)
    if cfg.backend.type == "ray":  # no Ray, or a bad address: one line and status 2 before anything is written
        build_backend(cfg.backend).connect()
    log = RunLog(out / LOG_FILE)
    solver = solver_for(cfg, reuse=kw.get("reuse_a") is not None)
    criteria = solver.outer.criteria  # a reuse: the primal alone
    with Progress(
        cfg.solver.max_outer, cfg.solver.tol, mode=_mode(args), log=log, label=cfg.name, criteria=criteria
    ) as progress:
        head = (
            f"mfcx: {verb} {cfg.name}: {cfg.problem.agents} agents, seed {cfg.problem.seed}, "
            f"{cfg.solver.precision}, run directory {out}"
        )
        stop = GracefulStop(
            on_signal=lambda name: progress.note(f"{name}: stopping after the current iteration (again to abort)")
        )
        with stop:
            try:
                _, sol, summary = solve_in_dir(
                    cfg,
                    out,
                    resume=bool(args.resume),
                    force=args.force,
                    checkpoint_every=args.checkpoint_every,
                    progress=progress,
                    should_stop=stop,
                    on_checkpoint=lambda it: progress.note(
                        f"checkpoint written after iteration {it}", verbose_only=True
                    ),
                    on_start=lambda: progress.note(head),
                    exact=exact,
                    command=["mfcx", *sys.argv[1:]],
                    **kw,
                )
            except WorkerLost as exc:  # a shard's worker lost for good: one line, the resume command
                return _worker_lost(log, exc, args.command, out)
        progress.note(
            f"stopped: {summary['stopped']} after {sol.outer_iterations} outer iterations; compile "
            f"{sol.compile_time_s:.1f} s, iterations {sol.wall_time_s:.1f} s this session; expansion checks and "
            f"refits {sol.expansion_time_s:.1f} s, compilation apart (with those of the stages a resume read back)",
            verbose_only=True,
        )
        if sol.stop_reason == "interrupted":
            progress.note(
                f"interrupted by {stop.name}: checkpoint after iteration {sol.checkpoint_iteration}; "
                f"continue with: mfcx {args.command} --resume {out}"
            )
        elif sol.stop_reason == "nonfinite":
            log.write(f"error: {sol.fault}; last good checkpoint: iteration {sol.checkpoint_iteration}")
        else:
            _write_figures(out, args, progress)
    log.close()
    _print_summary(summary, out)
    if sol.stop_reason in ("max_outer", "stalled"):
        _say_unconverged(cfg, solver, sol, summary, out, args.command)
    if sol.stop_reason == "nonfinite":
        kept = f"iteration {sol.checkpoint_iteration}" if sol.checkpoint_iteration else "none written yet"
        print(f"mfcx: error: {sol.fault} (last good checkpoint: {kept})", file=sys.stderr)
        return EXIT_FAULT
    if sol.stop_reason == "interrupted":
        return EXIT_SIGNAL.get(stop.name or "", 130)
    return 0


def _say_unconverged(cfg, solver, sol, summary: dict, out: Path, command: str) -> None:
    """One line on stderr for a run that spent its outer iterations: which of the solver's stop criteria the
    returned iterate still misses (:meth:`mfcx.PrimalDual.thresholds`, relative tolerances included), how to
    continue it, and, with the paper's box-gated obstacles, why the gradient criteria may never be met."""
    from .._costs import INDICATOR_GATED
    from .._primal_dual import STALL_FALL

    tol = cfg.solver.tol
    limits = solver.thresholds(sol.history[0], sol.a, summary["agents"])
    missed = [k for k in solver.criteria() if isinstance(summary.get(k), (int, float)) and summary[k] >= limits[k]]
    above = [k for k in missed if k != "unconverged_agents"]
    if summary.get("unconverged_agents"):
        n = summary["unconverged_agents"]
        above.append(f"{n} agent's own gradient norm" if n == 1 else f"{n} agents' own gradient norms")
    stalled = sol.stop_reason == "stalled"
    line = (
        f"mfcx: stalled after {summary['outer_iterations']} passes, not converged"
        if stalled
        else f"mfcx: not converged in {summary['outer_iterations']} outer iterations"
    ) + (
        f" ({', '.join(above)} above tol {tol:g}{f' + rtol {solver.rtol:g} x scale' if solver.rtol else ''})"
        if above
        else ""
    )
    more = 2 * cfg.solver.max_outer
    if stalled:  # more passes would not help: say what stopped it and how to spend the budget anyway
        line += (
            f"; its last {solver.stall} passes lowered neither the count of agents above tol nor the primal"
            f" criterion by {STALL_FALL:.0%} ({stall_off(command)})"
        )
    elif command == "solve":  # a solve's resume may raise max_outer; a reuse's resume takes no --set
        line += f"; continue with: mfcx solve --resume {out} --set solver.max_outer={more}"
    else:
        line += f"; {more_passes(command, cfg.solver.max_outer)}"
    if cfg.problem.obstacles in INDICATOR_GATED and ("primal_grad_norm" in above or "unconverged_agents" in missed):
        line += (
            "; the paper's box-gated obstacles: an agent on a box face has a cost jump and a nonzero gradient, so"
            ' the gradient criteria may stay above tol whatever the budget (README "Known limits")'
        )
    print(line, file=sys.stderr, flush=True)


def cmd_solve(args: argparse.Namespace) -> int:
    from .._config import apply_overrides
    from .._pipeline import resolve_config

    _check_run_flags(args)
    if args.resume:
        cfg, out = _resume_config(args)
    else:
        if args.config is None:
            raise UsageError("solve: expected a preset name or a .toml config (or --resume RUN_DIR)")
        cfg = apply_overrides(resolve_config(args.config), args.set or [])
        from .._presets import with_agents

        cfg = _given_states(with_agents(cfg, args.agents, args.seed), args)
        _cli._check_features_file(cfg)
        out = _out_dir(args, cfg.name)
    _cli.configure_jax(cfg.solver.precision)
    return _cli._run_checkpointed(args, cfg, out, "resuming" if args.resume else "solving", exact=not args.no_exact)
