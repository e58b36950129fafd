"""``mfcx reuse`` streamed shard by shard (:mod:`mfcx._stream`): a swarm of any size, memory bounded by the shard."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._common import (
    EXIT_FAULT,
    EXIT_SIGNAL,
    _mode,
    _print_summary,
    _worker_lost,
    _write_figures,
    more_passes,
    stall_off,
)
from ._solve import _with_backend


def run_streamed(
    args: argparse.Namespace,
    cfg,
    out: Path,
    problem,
    a,
    streamed: dict,
    meta: dict | None,
    start=None,
    precondition=None,
) -> int:
    """The streamed reuse of ``a`` into ``out`` (or its continuation, ``--resume``): one log line per shard,
    a graceful stop between shards, figures of the sample, exit status as for a checkpointed solve."""
    from .. import _io
    from .. import _run_files as rd
    from .._interrupt import GracefulStop
    from .._pipeline import (
        LOG_FILE,
        PRECONDITION_FILE,
        START_FILE,
        _jsonable,
        finish_run_dir,
        precondition_label,
        resumed_preconditioner,
        solver_for,
        start_label,
        start_run_dir,
        stop_rule,
    )
    from .._presets import build_backend
    from .._progress import Progress, RunLog
    from .._stream import SHARD_CHECKPOINT_SECONDS, stream_reuse
    from ..backends import WorkerLost

    cfg = _with_backend(cfg, args)
    if cfg.backend.type == "ray":  # no Ray, or a bad address: one line and status 2 before anything is written
        build_backend(cfg.backend).connect()
    if args.resume:  # the preconditioner the reuse began with (or none)
        precondition = resumed_preconditioner(out)
    solver = solver_for(cfg, reuse=True, precondition=precondition)
    if not args.resume:
        start_run_dir(
            out,
            cfg,
            problem,
            force=args.force,
            command=["mfcx", *sys.argv[1:]],
            meta=(meta or {}) | {"streamed": streamed},
        )
        rd.save_dual(out / "dual.npz", problem, a)
        if start is not None:
            rd.save_start(out / START_FILE, start)
        if precondition is not None:
            rd.save_preconditioner(out / PRECONDITION_FILE, precondition)
    else:
        _io.write_text(out / "config.toml", cfg.to_toml())  # [backend] may have changed
        start = rd.load_start(out / START_FILE) if (out / START_FILE).is_file() else None
    n_agents, shard = cfg.problem.agents, int(streamed["shard_agents"])
    shards = -(-n_agents // shard)
    log = RunLog(out / LOG_FILE)
    with Progress(1, cfg.solver.tol, mode=_mode(args), log=log, label=cfg.name, criteria=()) as progress:
        progress.note(
            f"mfcx: {'resuming streamed reuse in' if args.resume else 'streamed reuse (primal only) of a for'} "
            f"{cfg.name}: {n_agents} agents in {shards} shards of {shard}, seed {cfg.problem.seed}, "
            f"{cfg.solver.precision}, run directory {out}"
        )

        def on_shard(entry: dict) -> None:
            first, last = entry["agents"]
            k = first // shard
            progress.note(
                f"shard {k + 1}/{shards} (agents {first}..{last - 1}): {entry['passes']} passes, "
                f"{'converged' if entry['converged'] else entry['stop_reason']}, "
                f"{entry['unconverged_agents']} agents above tol, {entry['wall_time_s']:.1f} s"
            )

        stop = GracefulStop(
            on_signal=lambda name: progress.note(f"{name}: stopping after the current pass (again to abort)")
        )
        shard_checkpoint_s = SHARD_CHECKPOINT_SECONDS if args.checkpoint_seconds is None else args.checkpoint_seconds
        with stop:
            try:
                sol, whole = stream_reuse(
                    problem,
                    a,
                    solver,
                    problem.initial,
                    n_agents,
                    cfg.problem.seed,
                    out,
                    shard_agents=shard,
                    sample=int(streamed["sample"]),
                    on_shard=on_shard,
                    should_stop=stop,
                    checkpoint_every=args.checkpoint_every,
                    checkpoint_seconds=shard_checkpoint_s,
                    start=start,
                    learn_start=bool(streamed.get("learn_start", False)),  # a reuse of an earlier release: False
                )
            except WorkerLost as exc:
                return _worker_lost(log, exc, "reuse", out)
            except FloatingPointError as exc:
                log.write(f"error: {exc}")
                log.close()
                print(f"mfcx: error: {exc}; the finished shards are kept in {out / 'agents'}", file=sys.stderr)
                return EXIT_FAULT
        if sol is None:  # stopped inside the first shard: its checkpoint is kept, nothing to summarise yet
            progress.note(f"interrupted by {stop.name} in shard 1; continue with: mfcx reuse --resume {out}")
            log.close()
            return EXIT_SIGNAL.get(stop.name or "", 130)
        summary = (
            whole
            | stop_rule(solver)
            | {"start": start_label(start), "precondition": precondition_label(precondition)}
            | {"reused_from": (meta or {}).get("reused_from")}
        )
        summary = {k: x for k, x in summary.items() if x is not None}
        if args.resume:
            summary.pop("reused_from", None)
        resumed = {"resumed_streamed": True} if args.resume else None
        finish_run_dir(out, problem, sol, _jsonable(summary), extra=resumed)
        if sol.stop_reason == "interrupted":
            progress.note(
                f"interrupted by {stop.name}: {whole['streamed']['shards']} of {shards} shards done; "
                f"continue with: mfcx reuse --resume {out}"
            )
        else:
            _write_figures(out, args, progress)
    log.close()
    _print_summary(summary, out)
    if sol.stop_reason in ("max_outer", "stalled"):
        say_stream_unconverged(summary, cfg.solver, out)
    if sol.stop_reason == "interrupted":
        return EXIT_SIGNAL.get(stop.name or "", 130)
    return 0


def say_stream_unconverged(summary: dict, solver_cfg, out: Path) -> None:
    """One line on stderr for a streamed reuse whose shards did not all meet the rule: how many agents are left
    above tol, why their shards stopped (out of passes, or stalled: :attr:`mfcx.PrimalDual.stall`), and where each
    shard's own account is (the index)."""
    from .._stream import AGENTS_DIR, INDEX_FILE

    streamed = summary["streamed"]
    n = streamed["unconverged_agents"]
    why = (
        f"a shard ran out of its {solver_cfg.max_outer} passes ({more_passes('reuse', solver_cfg.max_outer)})"
        if summary["stopped"] == "max_outer"
        else f"its shards stalled: {solver_cfg.stall} passes in a row without progress ({stall_off('reuse')})"
    )
    print(
        f"mfcx: not converged: {n} agent{'' if n == 1 else 's'} of {streamed['agents_done']} above tol"
        f" {solver_cfg.tol:g} on their own gradient over {streamed['shards']} shards; {why}; each shard's passes"
        f" and stop are in {out / AGENTS_DIR / INDEX_FILE}",
        file=sys.stderr,
        flush=True,
    )
