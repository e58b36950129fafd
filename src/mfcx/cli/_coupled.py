"""``mfcx coupled``: the coupled baseline, one L-BFGS over all agents."""

from __future__ import annotations

import argparse
import sys

from .. import cli as _cli  # the package: see "Patching" in its docstring
from ._common import (
    UsageError,
    _given_states,
    _mode,
    _out_dir,
    _print_summary,
    _write_figures,
    _write_history_log,
)


def cmd_coupled(args: argparse.Namespace) -> int:
    from .._config import apply_overrides
    from .._pipeline import resolve_config
    from .._presets import with_agents

    mode = _mode(args)
    if args.max_iterations < 1:
        raise UsageError(f"--max-iterations: expected an integer >= 1, got {args.max_iterations}")
    cfg = with_agents(apply_overrides(resolve_config(args.config), args.set or []), args.agents, args.seed)
    cfg = _given_states(cfg, args)
    _cli._check_features_file(cfg)
    out = _out_dir(args, f"coupled-{cfg.name}")
    _cli.configure_jax(cfg.solver.precision)
    from .._pipeline import coupled_solve, summarise, write_run
    from .._progress import Progress

    with Progress(args.max_iterations, cfg.solver.tol, mode=mode, label=f"coupled {cfg.name}") as progress:
        progress.note(
            f"mfcx coupled ({args.form}, pairs {args.pairs}): {cfg.name}, {cfg.problem.agents} agents, one L-BFGS over all"
        )
        problem, sol, target = coupled_solve(
            cfg, args.form, max_iterations=args.max_iterations, progress=progress, pairs=args.pairs
        )
        summary = summarise(problem, sol, target=target) | {
            "form": args.form,
            "pairs": args.pairs,
            "objective": sol.final["objective"],
            "grad_norm": sol.final["grad_norm"],
        }
        path = write_run(out, cfg, problem, sol, summary, force=args.force, command=["mfcx", *sys.argv[1:]])
        _write_history_log(path / "log.txt", sol.history)
        _write_figures(path, args, progress)
    _print_summary(summary, path)
    return 0
