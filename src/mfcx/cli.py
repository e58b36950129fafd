"""The ``mfcx`` command line. It parses, configures JAX, dispatches to importable functions and prints.

User errors (bad values, unknown names, unusable files) end with exit status 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(f"{self.prog}: {message}")


def configure_jax(precision: str = "float32") -> None:
    """Set JAX options that must precede the first array: precision and one CPU device per core."""
    import jax

    jax.config.update("jax_enable_x64", precision == "float64")
    if not os.environ.get("JAX_PLATFORMS") or "cpu" in os.environ.get("JAX_PLATFORMS", ""):
        try:
            jax.config.update("jax_num_cpu_devices", max(1, min(os.cpu_count() or 1, 8)))
        except Exception:  # backend already initialised (e.g. in-process use): keep its devices
            pass
    cache = os.environ.get("MFCX_COMPILATION_CACHE", str(Path.home() / ".cache" / "mfcx" / "jax"))
    if cache != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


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
    from ._rundir import check_out_dir

    out = Path(args.out) if args.out else Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"
    check_out_dir(out, args.force)
    return out


def _print_summary(summary: dict, path: Path) -> None:
    from ._run import SUMMARY_KEYS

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


def cmd_presets(args: argparse.Namespace) -> int:
    from ._config import SECTIONS, field_help
    from ._presets import PRESET_NOTES, PRESETS

    print(f"{'preset':20s} description")
    for name in PRESETS:
        print(f"{name:20s} {PRESET_NOTES.get(name, '')}")
    if args.keys:
        print("\nconfig keys (TOML sections or --set section.key=value):")
        for section, cls in SECTIONS.items():
            for key, doc in field_help(cls).items():
                print(f"  {section}.{key:18s} {doc}")
    return 0


EXIT_FAULT = 3
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}


def _mode(args: argparse.Namespace) -> str:
    if getattr(args, "quiet", False) and getattr(args, "verbose", False):
        raise UsageError("--quiet and --verbose: expected at most one of them")
    return "quiet" if args.quiet else "verbose" if getattr(args, "verbose", False) else "normal"


def _resume_dir(path: str) -> Path:
    """The run directory of ``--resume``: a config, a checkpoint, and not already converged."""
    import json

    from ._run import CHECKPOINT_FILE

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

    from ._config import apply_overrides, load_toml
    from ._presets import PRESETS, with_agents
    from ._run import resolve_config

    run = _resume_dir(args.resume)
    stored = load_toml(run / "config.toml", PRESETS)
    if args.config is not None:
        cfg = with_agents(apply_overrides(resolve_config(args.config), args.set or []), args.agents, args.seed)
        what = "the config given differs from the run's config.toml"
    else:
        cfg = with_agents(apply_overrides(stored, args.set or []), args.agents, args.seed)
        what = "--set/--agents/--seed would change the run's config"
    if replace(cfg, solver=replace(cfg.solver, max_outer=stored.solver.max_outer)) != stored:
        raise ValueError(f"--resume {run}: {what} (only solver.max_outer may change on resume)")
    return cfg, run


def _write_figures(path: Path, args: argparse.Namespace, progress) -> None:
    """The run's figures (``figures/``) unless ``--no-plots``. A missing drawing package is one line on stderr
    (and in the log) naming the command that adds it, not an error: the results are written and the exit is 0."""
    from ._optional import FIGURES, missing

    if getattr(args, "no_plots", False):
        return
    absent = missing(FIGURES)
    if not absent:
        try:
            from .report import write_figures

            files = write_figures(path)
        except ImportError as exc:  # a part of a drawing package that is broken or trimmed away
            absent = [exc.name or str(exc)]
        else:
            progress.note(f"figures: {len(files)} files in {path / 'figures'}", verbose_only=True)
            return
    _say_figures_skipped(absent, str(path), progress.log)


def _say_figures_skipped(absent: list[str], run: str, log=None) -> None:
    """THE one line (stderr, and the run's log) that says figures were skipped and how to add them."""
    from ._optional import install_hint

    line = f"mfcx: figures skipped: {install_hint(absent)} (then: mfcx report {run} --refresh)"
    if log is not None:
        log.write(line)
    print(line, file=sys.stderr, flush=True)


def _can_draw() -> bool:
    """Whether the drawing packages are here; if not, the one line that says figures are skipped."""
    from ._optional import FIGURES, missing

    absent = missing(FIGURES)
    if absent:
        _say_figures_skipped(absent, "RUN_DIR")
    return not absent


def _require(modules: dict[str, str], what: str) -> None:
    """Refuse (exit 2, one line) a command that only draws when a package it needs is missing."""
    from ._optional import install_hint, missing

    absent = missing(modules)
    if absent:
        raise UsageError(f"{what} needs {install_hint(absent)}")


def _run_checkpointed(args: argparse.Namespace, cfg, out: Path, verb: str, *, exact: bool, **kw) -> int:
    """A checkpointed solve or reuse into ``out`` with progress, log, graceful stops, figures and exit status.

    Exit status: 0 when it ran to the end (converged or out of outer iterations: see ``converged``),
    130/143 after SIGINT/SIGTERM (checkpoint and summary written), 3 after a numerical fault.
    """
    from ._interrupt import GracefulStop
    from ._progress import Progress, RunLog
    from ._run import LOG_FILE, solve_in_dir

    log = RunLog(out / LOG_FILE)
    criteria = ("primal_grad_norm",) if kw.get("reuse_a") is not None else None  # a reuse stops on the primal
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
            _, sol, summary = solve_in_dir(
                cfg,
                out,
                resume=bool(args.resume),
                force=args.force,
                checkpoint_every=args.checkpoint_every,
                progress=progress,
                should_stop=stop,
                on_checkpoint=lambda it: progress.note(f"checkpoint written after iteration {it}", verbose_only=True),
                on_start=lambda: progress.note(head),
                exact=exact,
                command=["mfcx", *sys.argv[1:]],
                **kw,
            )
        progress.note(
            f"stopped: {summary['stopped']} after {sol.outer_iterations} outer iterations; compile "
            f"{sol.compile_time_s:.1f} s, iterations {sol.wall_time_s:.1f} s this session",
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
    if sol.stop_reason == "nonfinite":
        kept = f"iteration {sol.checkpoint_iteration}" if sol.checkpoint_iteration else "none written yet"
        print(f"mfcx: error: {sol.fault} (last good checkpoint: {kept})", file=sys.stderr)
        return EXIT_FAULT
    if sol.stop_reason == "interrupted":
        return EXIT_SIGNAL.get(stop.name or "", 130)
    return 0


def _write_meta(out: Path, seed: int | None) -> None:
    """``meta.json`` (versions, device, seed, command) in a results folder that has none of its own."""
    from . import _io
    from ._rundir import run_meta

    if out.is_dir() and not (out / "meta.json").exists():
        _io.write_json(out / "meta.json", run_meta(None, seed, ["mfcx", *sys.argv[1:]]))


def _write_history_log(path: Path, history: list[dict]) -> None:
    """``log.txt`` of a run that is not checkpointed (coupled, kernel fit): its iterations, written when it ends."""
    from ._progress import RunLog, describe_record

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

    from ._io import read_states
    from ._presets import build_initial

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


def cmd_solve(args: argparse.Namespace) -> int:
    from ._config import apply_overrides
    from ._run import resolve_config

    _check_run_flags(args)
    if args.resume:
        cfg, out = _resume_config(args)
    else:
        if args.config is None:
            raise UsageError("solve: expected a preset name or a .toml config (or --resume RUN_DIR)")
        cfg = apply_overrides(resolve_config(args.config), args.set or [])
        from ._presets import with_agents

        cfg = _given_states(with_agents(cfg, args.agents, args.seed), args)
        _check_features_file(cfg)
        out = _out_dir(args, cfg.name)
    configure_jax(cfg.solver.precision)
    return _run_checkpointed(args, cfg, out, "resuming" if args.resume else "solving", exact=not args.no_exact)


def cmd_reuse(args: argparse.Namespace) -> int:
    from ._config import load_toml
    from ._presets import PRESETS, with_agents

    _check_run_flags(args)
    if args.resume:
        if args.run_dir is not None or args.agents is not None or args.seed is not None or args.x0 is not None:
            raise UsageError("--resume: the run directory holds the reuse's source a, agents and seed; give none")
        run = _resume_dir(args.resume)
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
        cfg = replace(cfg, problem=replace(cfg.problem, x0_file=""))
        cfg = _given_states(with_agents(cfg, args.agents, args.seed), args)
        out = _out_dir(args, "reuse")
    else:
        out = run
        _given_states(cfg)
    from ._rundir import read_dual

    if not (run / "dual.npz").is_file():
        raise ValueError(f"{run}: not a run directory (no dual.npz)")
    read_dual(run / "dual.npz")  # damaged or hostile files are refused before JAX starts
    configure_jax(cfg.solver.precision)
    from ._run import load_run

    _, problem, a, _ = load_run(run)
    meta = None if args.resume else {"reused_from": str(run)}
    exact = not args.no_exact and cfg.problem.agents <= 20_000  # the exact O(N^2) objective: affordable only so far
    verb = "resuming reuse of a in" if args.resume else f"reusing a of {run} (primal only) for"
    return _run_checkpointed(args, cfg, out, verb, exact=exact, problem=problem, reuse_a=a, meta=meta)


def cmd_coupled(args: argparse.Namespace) -> int:
    from ._config import apply_overrides
    from ._presets import with_agents
    from ._run import resolve_config

    mode = _mode(args)
    if args.max_iterations < 1:
        raise UsageError(f"--max-iterations: expected an integer >= 1, got {args.max_iterations}")
    cfg = with_agents(apply_overrides(resolve_config(args.config), args.set or []), args.agents, args.seed)
    cfg = _given_states(cfg, args)
    _check_features_file(cfg)
    out = _out_dir(args, f"coupled-{cfg.name}")
    configure_jax(cfg.solver.precision)
    from ._progress import Progress
    from ._run import coupled_solve, summarise, write_run

    with Progress(args.max_iterations, cfg.solver.tol, mode=mode, label=f"coupled {cfg.name}") as progress:
        progress.note(
            f"mfcx coupled ({args.form}, pairs {args.pairs}): {cfg.name}, {cfg.problem.agents} agents, one L-BFGS over all"
        )
        problem, sol = coupled_solve(
            cfg, args.form, max_iterations=args.max_iterations, progress=progress, pairs=args.pairs
        )
        summary = summarise(problem, sol) | {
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


def cmd_fit_kernel(args: argparse.Namespace) -> int:
    from . import _validate as v

    mode = _mode(args)
    for name, val in (("--sigma", args.sigma), ("--c", args.c), ("--beta", args.beta)):
        v.positive(name, val)
    v.positive_int("--iterations", args.iterations)
    v.positive_int("--seed", args.seed, minimum=0)
    lower = _floats(args.lower, "--lower", 3) if args.lower else None
    upper = _floats(args.upper, "--upper", 3) if args.upper else None
    out = _out_dir(args, "kernel-fit")
    plots = not args.no_plots and _can_draw()
    configure_jax("float32")
    from ._experiments import run_kernel_fit
    from ._progress import Progress

    with Progress(args.iterations, 0.0, mode=mode, label="fit-kernel") as progress:
        progress.note(f"mfcx fit-kernel: {args.kernel} kernel, {args.iterations} iterations, writing {out}")
        report = run_kernel_fit(
            out,
            kernel=args.kernel,
            sigma=args.sigma,
            c=args.c,
            beta=args.beta,
            lower=lower,
            upper=upper,
            iterations=args.iterations,
            seed=args.seed,
            force=args.force,
            quiet=True,
            progress=lambda i, loss: progress({"iteration": i, "loss": loss}),
            plots=plots,
        )
    _write_history_log(out / "log.txt", progress.history)
    _write_meta(out, args.seed)
    for k in (
        "validation_mse",
        "validation_rel_mse",
        "validation_mse_local",
        "validation_rel_mse_local",
        "gradient_rel_error",
        "fit_time_s",
    ):
        if k in report:
            print(f"{k:28s} {report[k]:.4g}")
    print(f"weights                      {out / 'features.npz'}")
    return 0


def cmd_interaction_timing(args: argparse.Namespace) -> int:
    sizes = _ints(args.sizes, "--sizes")
    out = _out_dir(args, "interaction-timing")
    plots = not args.no_plots and _can_draw()
    configure_jax("float32")
    from ._experiments import run_interaction_timing

    rows = run_interaction_timing(out, sizes=sizes, force=args.force, plots=plots)
    _write_meta(out, None)
    print(f"{'N':>8s} {'exact (s)':>11s} {'expanded (s)':>13s} {'ratio':>9s} {'rel. error':>11s}")
    for r in rows:
        print(f"{r['N']:8d} {r['exact_s']:11.4g} {r['expanded_s']:13.4g} {r['ratio']:9.3g} {r['rel_error']:11.3g}")
    print(f"results                      {out}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from ._experiments import EXPERIMENTS, run_experiment

    if args.name not in EXPERIMENTS:
        raise ValueError(f"experiment: unknown experiment {args.name!r} (expected one of {', '.join(EXPERIMENTS)})")
    out = _out_dir(args, args.name)
    plots = not args.no_plots and _can_draw()
    configure_jax("float32")
    result = run_experiment(args.name, out, quick=args.quick, force=args.force, quiet=args.quiet, plots=plots)
    _write_meta(out, None)
    for k, val in result.items():
        if isinstance(val, (int, float, str, bool)):
            print(f"{k:32s} {val}")
    print(f"results                          {out}")
    return 0


def _run_precision(run_dir: str) -> Path:
    """Check RUN_DIR (exit 2 when it is not a run) and configure JAX with the run's precision."""
    from ._config import load_toml
    from ._presets import PRESETS
    from .report import check_run_dir

    run = check_run_dir(run_dir)
    configure_jax(load_toml(run / "config.toml", PRESETS).solver.precision)
    return run


def cmd_report(args: argparse.Namespace) -> int:
    from ._optional import FIGURES

    _require(FIGURES, "report")
    run = _run_precision(args.run_dir)
    from .report import write_figures, write_report

    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if args.refresh:
        write_figures(run, formats=formats, quiet=args.quiet)
    path = write_report(run, fmt=args.format, embed=args.embed, quiet=args.quiet)
    print(f"report                   {path}")
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from ._optional import FIGURES

    _require(FIGURES, "animate")
    run = _run_precision(args.run_dir)
    from .report import write_animation

    res = write_animation(run, args.out, fps=args.fps, mp4=not args.no_mp4)
    print(f"gif                      {res.gif} ({res.frames} frames)")
    if res.mp4 is not None:
        print(f"mp4                      {res.mp4}")
    elif res.message:
        print(res.message)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from ._optional import VIEWER

    _require(VIEWER, "view")
    from .viewer import write_viewer

    path = write_viewer(args.run_dir, args.out, color=args.color, max_agents=args.max_agents, trails=args.trails)
    print(f"viewer                   {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from ._config import PAIRS  # numpy-free and JAX-free, like everything the parser needs

    p = _Parser(prog="mfcx", description="Mean-field control of swarms with kernel expansions (primal-dual).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("presets", help="list the built-in problems")
    s.add_argument("--keys", action="store_true", help="also list every config key")
    s.set_defaults(func=cmd_presets)

    def common_out(sp):
        sp.add_argument("--out", help="output directory (default: runs/NAME-TIMESTAMP)")
        sp.add_argument("--force", action="store_true", help="replace an existing run in --out")
        sp.add_argument("--quiet", action="store_true", help="no progress display")

    def x0_flag(sp):
        sp.add_argument(
            "--x0",
            metavar="FILE.npz",
            help="given initial states: an .npz with an array x0 (N, d), e.g. a run's solution.npz",
        )

    def run_flags(sp):
        sp.add_argument(
            "--resume", metavar="RUN_DIR", help="continue the interrupted run in RUN_DIR from its checkpoint"
        )
        sp.add_argument(
            "--checkpoint-every", type=int, default=5, metavar="K", help="write a checkpoint every K iterations (5)"
        )
        sp.add_argument("--verbose", action="store_true", help="also report checkpoints and timings")
        sp.add_argument("--no-plots", action="store_true", help="do not draw the run's figures")

    s = sub.add_parser("solve", help="primal-dual solve of a preset or a TOML config")
    s.add_argument("config", nargs="?", help="preset name (see `mfcx presets`) or path to a .toml config")
    s.add_argument("--agents", type=int, help="number of agents N")
    s.add_argument("--seed", type=int, help="seed of the initial states")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. solver.tol=0.5")
    s.add_argument("--no-exact", action="store_true", help="skip the exact O(N^2) objective in the summary")
    x0_flag(s)
    run_flags(s)
    common_out(s)
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("reuse", help="solve the primal alone for fresh agents with a saved a")
    s.add_argument("run_dir", nargs="?", help="run directory whose a is reused")
    s.add_argument("--agents", type=int, help="number of fresh agents N")
    s.add_argument("--seed", type=int, default=None, help="seed of their initial states")
    s.add_argument("--no-exact", action="store_true", help="skip the exact O(N^2) objective (always beyond 20,000)")
    x0_flag(s)
    run_flags(s)
    common_out(s)
    s.set_defaults(func=cmd_reuse)

    s = sub.add_parser("coupled", help="coupled baseline: one L-BFGS over all agents")
    s.add_argument("config")
    s.add_argument("--agents", type=int)
    s.add_argument("--seed", type=int)
    s.add_argument("--form", choices=("exact", "expanded"), default="expanded")
    s.add_argument(
        "--pairs",
        choices=PAIRS,
        default="all",
        help="which pairs the interaction sums: all (the paper's, 1/N^2 sum_ij), distinct (1/N^2 sum_i!=j), "
        "unbiased (1/(N(N-1)) sum_i!=j)",
    )
    x0_flag(s)
    s.add_argument("--max-iterations", type=int, default=5000)
    s.add_argument("--set", action="append", metavar="KEY=VALUE")
    s.add_argument("--verbose", action="store_true", help="also report timings")
    s.add_argument("--no-plots", action="store_true", help="do not draw the run's figures")
    common_out(s)
    s.set_defaults(func=cmd_coupled)

    s = sub.add_parser("fit-kernel", help="fit neural features to a kernel and write weights + report")
    s.add_argument("--kernel", choices=("gaussian", "imq"), default="gaussian")
    s.add_argument("--sigma", type=float, default=1.0)
    s.add_argument("--c", type=float, default=1.0)
    s.add_argument("--beta", type=float, default=0.5)
    s.add_argument("--lower", help="fit box lower corner x,y,z")
    s.add_argument("--upper", help="fit box upper corner x,y,z")
    s.add_argument("--iterations", type=int, default=50_000)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-plots", action="store_true")
    common_out(s)
    s.set_defaults(func=cmd_fit_kernel)

    s = sub.add_parser("interaction-timing", help="time one exact vs expanded interaction evaluation")
    s.add_argument("--sizes", default="100,1000,10000,100000")
    s.add_argument("--no-plots", action="store_true")
    common_out(s)
    s.set_defaults(func=cmd_interaction_timing)

    s = sub.add_parser("experiment", help="run one of the paper's experiments")
    s.add_argument("name", help="di-1k, quad-1k, quad-5k, coupled-vs-pd, reuse, interaction-timing, kernel-fit")
    s.add_argument("--quick", action="store_true", help="toy size (smoke test)")
    s.add_argument("--no-plots", action="store_true")
    common_out(s)
    s.set_defaults(func=cmd_experiment)

    s = sub.add_parser("report", help="write RUN_DIR/report.html: metrics, figures, command and config")
    s.add_argument("run_dir")
    s.add_argument("--format", choices=("html", "md"), default="html", help="report.html (default) or report.md")
    s.add_argument("--embed", action="store_true", help="inline the images (base64) in report.html")
    s.add_argument("--refresh", action="store_true", help="redraw every figure even when figures/ exists")
    s.add_argument("--formats", default="png,svg", help="figure formats for --refresh (png, svg, pdf)")
    s.add_argument("--quiet", action="store_true", help="no progress display")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("animate", help="animate a run's swarm: GIF, and MP4 when ffmpeg is available")
    s.add_argument("run_dir")
    s.add_argument("--out", help="the .gif to write (default RUN_DIR/figures/animation.gif)")
    s.add_argument("--fps", type=int, default=10)
    s.add_argument("--no-mp4", action="store_true", help="GIF only")
    s.set_defaults(func=cmd_animate)

    s = sub.add_parser("view", help="write RUN_DIR/viewer.html: the swarm in 3-D, self-contained and interactive")
    s.add_argument("run_dir")
    s.add_argument("--out", help="the .html to write (default RUN_DIR/viewer.html)")
    s.add_argument(
        "--color", default="distance", help="initial colour metric: distance (to target) or nn (nearest neighbour)"
    )
    s.add_argument(
        "--max-agents", type=int, default=10_000, help="show at most this many agents (evenly spaced subset)"
    )
    s.add_argument("--trails", type=int, default=50, help="draw the trajectories of this many agents (0: none)")
    s.set_defaults(func=cmd_view)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except (UsageError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"mfcx: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("mfcx: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
