"""``mfcx reuse``: the primal alone for fresh agents with a saved a (with ``--resume``)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .. import cli as _cli  # the package: see "Patching" in its docstring
from ._common import UsageError, _check_run_flags, _given_states, _out_dir
from ._solve import _resume_dir

STREAM_ABOVE = 50_000  # a reuse of more agents is streamed shard by shard (mfcx._stream) unless told otherwise
REUSE_SECTIONS = ("solver", "backend")  # what --set may change in a reuse: how the agents are solved, not their problem


def _reuse_overrides(cfg, items: list[str]):
    """The run's config with ``--set`` items applied; an item outside ``solver.*`` and ``backend.*`` is refused
    (the problem, kernel, features and expansion are those the reused a was computed for)."""
    from .._config import apply_overrides

    check_reuse_keys(items)
    return apply_overrides(cfg, items)


def check_reuse_keys(items: list[str], flag: str = "--set") -> None:
    """Refuses an item outside ``solver.*`` and ``backend.*`` (a reuse solves the agents of the problem its a was
    computed for)."""
    for item in items:
        key = item.split("=", 1)[0].strip()
        if key.split(".")[0] not in REUSE_SECTIONS:
            raise UsageError(
                f"{flag} {key}: a reuse may change only solver.* and backend.* keys (the problem, kernel, features "
                "and expansion are those of the run whose a is reused)"
            )


def _streamed_meta(run: Path) -> dict | None:
    """The ``streamed`` settings a streamed reuse recorded in its ``meta.json`` (None: not a streamed reuse)."""
    import json

    try:
        meta = json.loads((run / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    got = meta.get("streamed") if isinstance(meta, dict) else None
    return got if isinstance(got, dict) else None


def cmd_reuse(args: argparse.Namespace) -> int:
    from .._config import load_toml
    from .._presets import PRESETS, with_agents

    _check_run_flags(args)
    for flag in ("shard_agents", "sample"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UsageError(f"--{flag.replace('_', '-')}: expected a positive integer, got {value}")
    seconds = args.checkpoint_seconds
    if seconds is not None and not (math.isfinite(seconds) and seconds >= 0):
        raise UsageError(f"--checkpoint-seconds: expected a number of seconds >= 0, got {seconds}")
    streamed = None
    if args.resume:
        if args.run_dir is not None or args.agents is not None or args.seed is not None or args.x0 is not None:
            raise UsageError("--resume: the run directory holds the reuse's source a, agents and seed; give none")
        if args.shard_agents is not None or args.sample is not None:
            raise UsageError("--resume: the run directory holds the shard size and the sample; give neither")
        if args.set:
            raise UsageError("--resume: the reuse directory holds its config; give no --set")
        if args.start is not None:
            raise UsageError("--resume: the reuse directory holds its agents' start; give no --start")
        streamed = _streamed_meta(Path(args.resume))
        run = Path(args.resume) if streamed is not None else _resume_dir(args.resume)
    else:
        if args.run_dir is None or (args.agents is None and args.x0 is None):
            raise UsageError("reuse: expected RUN_DIR and --agents N or --x0 FILE.npz (or --resume REUSE_DIR)")
        run = Path(args.run_dir)
    if not (run / "config.toml").is_file():
        raise ValueError(f"{run}: not a run directory (no config.toml)")
    cfg = load_toml(run / "config.toml", PRESETS)
    if not args.resume:
        from dataclasses import replace

        # fresh agents: drawn from rho_0 (not the source run's own given states), or the states of --x0
        cfg = _reuse_overrides(replace(cfg, problem=replace(cfg.problem, x0_file="")), args.set or [])
        cfg = _given_states(with_agents(cfg, args.agents, args.seed), args)
        out = _out_dir(args, "reuse")
    else:
        out = run
        _given_states(cfg)
    from .. import _run_files as rd

    if not (run / "dual.npz").is_file():
        raise ValueError(f"{run}: not a run directory (no dual.npz)")
    rd.read_dual(run / "dual.npz")  # damaged or hostile files are refused before JAX starts
    start = None  # the fresh agents' first controls: fitted to the run's solved agents (a resume has its own)
    if not args.resume and args.start != "initial":
        start = rd.start_from_run(run)
        if start is None:
            print(
                f"mfcx: note: {run} has no solution.npz: the agents start from the problem's start controls",
                file=sys.stderr,
            )
    _cli.configure_jax(cfg.solver.precision)
    from .._pipeline import load_run, source_preconditioner

    _, problem, a, _ = load_run(run)
    # every agent's L-BFGS starts from the source run's solved agents' mean curvature (a resume reads its own)
    precondition = None if args.resume else source_preconditioner(cfg, run, problem, a)
    meta = None if args.resume else {"reused_from": str(run)}
    if not args.resume and (args.shard_agents is not None or cfg.problem.agents > STREAM_ABOVE):
        from .._stream import DEFAULT_SAMPLE, DEFAULT_SHARD_AGENTS

        streamed = {
            "shard_agents": args.shard_agents or DEFAULT_SHARD_AGENTS,
            "sample": args.sample or DEFAULT_SAMPLE,
            # the shards after the first start from the map fitted to the first one's solved agents
            "learn_start": start is not None and args.start != "source",
        }
    elif args.sample is not None and not args.resume:
        raise UsageError(f"--sample: only for a streamed reuse (--shard-agents, or more than {STREAM_ABOVE} agents)")
    if streamed is None and seconds is not None:
        raise UsageError(
            f"--checkpoint-seconds: only for a streamed reuse (--shard-agents, or more than {STREAM_ABOVE} agents)"
        )
    if streamed is not None:
        from ._stream import run_streamed

        return run_streamed(args, cfg, out, problem, a, streamed, meta, start, precondition)
    exact = not args.no_exact and cfg.problem.agents <= 20_000  # the exact O(N^2) objective: affordable only so far
    verb = "resuming reuse of a in" if args.resume else f"reusing a of {run} (primal only) for"
    return _cli._run_checkpointed(
        args,
        cfg,
        out,
        verb,
        exact=exact,
        problem=problem,
        reuse_a=a,
        reuse_start=start,
        reuse_precondition=precondition,
        meta=meta,
    )
