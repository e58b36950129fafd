"""What the commands share: the user error and its parser, argument parsing, the output directory, the summary,
figures (or the one line that says they were skipped), logs and meta, and the checks made before JAX starts."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

EXIT_USAGE = 2
EXIT_FAULT = 3
EXIT_WORKER_LOST = 4  # a Ray worker died and could not be replaced (resume from the checkpoint)
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def _floats(text: str, name: str, length: int | None = None) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if length is not None and len(out) != length:
        raise UsageError(f"{name}: expected {length} numbers, got {len(out)}")
    return out


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        out = tuple(int(float(x)) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{name}: expected comma-separated integers, got {text!r}") from None
    if any(x < 2 for x in out):
        raise UsageError(f"{name}: expected integers >= 2, got {text!r}")
    return out


def _out_dir(args: argparse.Namespace, kind: str) -> Path:
    """``--out``, or ``runs/KIND-TIMESTAMP``; refused (before any work) if it already holds a run."""
    from .._run_files import check_out_dir

    out = Path(args.out) if args.out else Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"
    check_out_dir(out, args.force)
    return out


def more_passes(command: str, max_outer: int) -> str:
    """What gives an unconverged reuse (or other fixed-price run: no resume with --set) more passes."""
    return f"a {command} with --set solver.max_outer={2 * max_outer} has more passes"


def stall_off(command: str) -> str:
    """How to run a stalled one to its budget anyway (:attr:`mfcx.PrimalDual.stall`)."""
    return f"a {command} with --set solver.stall=0 runs to its budget"


def _print_summary(summary: dict, path: Path) -> None:
    from .._pipeline import SUMMARY_KEYS

    keys = [k for k in SUMMARY_KEYS if k != "kernel_rel_error"]
    for k in keys:
        if k in summary:
            val = summary[k]
            print(f"{k:24s} {val:.6g}" if isinstance(val, float) else f"{k:24s} {val}")
    if isinstance(summary.get("kernel_rel_error"), dict):
        print(
            f"{'kernel_rel_error':24s} pairs {summary['kernel_rel_error']['pair_rel_error']:.3g}, interaction (mean over steps) {summary['kernel_rel_error']['interaction_rel_error_mean']:.3g}"
        )
    print(f"run directory            {path}")


def _mode(args: argparse.Namespace) -> str:
    if getattr(args, "quiet", False) and getattr(args, "verbose", False):
        raise UsageError("--quiet and --verbose: expected at most one of them")
    return "quiet" if args.quiet else "verbose" if getattr(args, "verbose", False) else "normal"


def _write_figures(path: Path, args: argparse.Namespace, progress) -> None:
    """The run's figures (``figures/``) unless ``--no-plots``. A missing drawing package is one line on stderr
    (and in the log) naming the command that adds it, not an error: the results are written and the exit is 0."""
    from .._optional import FIGURES, missing

    if getattr(args, "no_plots", False):
        return
    absent = missing(FIGURES)
    if not absent:
        try:
            from ..report import write_figures

            files = write_figures(path)
        except ImportError as exc:  # a part of a drawing package that is broken or trimmed away
            absent = [exc.name or str(exc)]
        else:
            progress.note(f"figures: {len(files)} files in {path / 'figures'}", verbose_only=True)
            return
    _say_figures_skipped(absent, str(path), progress.log)


def _say_figures_skipped(absent: list[str], run: str, log=None) -> None:
    """THE one line (stderr, and the run's log) that says figures were skipped and how to add them."""
    from .._optional import install_hint

    line = f"mfcx: figures skipped: {install_hint(absent)} (then: mfcx report {run} --refresh)"
    if log is not None:
        log.write(line)
    print(line, file=sys.stderr, flush=True)


def _can_draw() -> bool:
    """Whether the drawing packages are here; if not, the one line that says figures are skipped."""
    from .._optional import FIGURES, missing

    absent = missing(FIGURES)
    if absent:
        _say_figures_skipped(absent, "RUN_DIR")
    return not absent


def _require(modules: dict[str, str], what: str) -> None:
    """Refuse (exit 2, one line) a command that only draws when a package it needs is missing."""
    from .._optional import install_hint, missing

    absent = missing(modules)
    if absent:
        raise UsageError(f"{what} needs {install_hint(absent)}")


def _worker_lost(log, exc: Exception, command: str, out: Path) -> int:
    """A Ray worker lost for good: the log line, one line on stderr with the resume command, exit status 4."""
    log.write(f"error: {exc}")
    log.close()
    print(f"mfcx: error: {exc}; continue with: mfcx {command} --resume {out}", file=sys.stderr)
    return EXIT_WORKER_LOST


def _write_meta(out: Path, seed: int | None) -> None:
    """``meta.json`` (versions, device, seed, command) in a results folder that has none of its own."""
    from .. import _io
    from .._run_files import run_meta

    if out.is_dir() and not (out / "meta.json").exists():
        _io.write_json(out / "meta.json", run_meta(None, seed, ["mfcx", *sys.argv[1:]]))


def _write_history_log(path: Path, history: list[dict]) -> None:
    """``log.txt`` of a run that is not checkpointed (coupled, kernel fit): its iterations, written when it ends."""
    from .._progress import RunLog, describe_record

    log = RunLog(path)
    for rec in history:
        elapsed = f"  elapsed {rec['wall_time_s']:.1f} s" if "wall_time_s" in rec else ""
        log.write(describe_record(rec) + elapsed)
    log.close()


def _given_states(cfg, args: argparse.Namespace | None = None):
    """The config's given initial states, checked before JAX starts (one read of the file).

    ``--x0 FILE.npz`` sets ``problem.x0_file`` (an absolute path, so that the run's config.toml works from any
    folder) and, unless ``--agents`` says fewer, as many agents as the file holds; a ``problem.x0_file`` from a
    config is checked the same way (first ``agents`` of its states).
    """
    from dataclasses import replace

    from .._io import read_states
    from .._presets import build_initial

    x0 = getattr(args, "x0", None)
    if x0 is None:
        if cfg.problem.x0_file:
            build_initial(cfg.problem)
        return cfg
    path = Path(x0)
    states = read_states(path, cfg.problem.state_dim, "--x0")
    agents = states.shape[0] if args.agents is None else args.agents
    if agents > states.shape[0]:
        raise UsageError(f"--agents: expected at most {states.shape[0]} (the initial states in {path}), got {agents}")
    return replace(cfg, problem=replace(cfg.problem, x0_file=str(path.resolve()), agents=agents))


def _check_features_file(cfg) -> None:
    """A configured weights file must exist before any work (its contents are checked when it is read)."""
    if cfg.features.type == "neural" and cfg.features.file and not Path(cfg.features.file).is_file():
        raise ValueError(f"features.file: no such weights file {cfg.features.file!r}")


def _check_run_flags(args: argparse.Namespace) -> None:
    _mode(args)
    if args.checkpoint_every < 1:
        raise UsageError(f"--checkpoint-every: expected an integer >= 1, got {args.checkpoint_every}")
    if args.resume and (args.out or args.force):
        raise UsageError("--resume: continues in RUN_DIR itself; --out and --force do not apply")
