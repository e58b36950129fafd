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


def _progress(quiet: bool):
    if quiet:
        return None
    t0 = time.perf_counter()

    def show(rec: dict) -> None:
        if "primal_grad_norm" in rec:
            print(
                f"  iter {rec['iteration']:4d}  primal {rec['primal_grad_norm']:.3e}  dual {rec['dual_residual']:.3e}  "
                f"mfc {rec['mfc_grad_norm']:.3e}  worst agent {rec['worst_agent_grad_norm']:.2e}  "
                f"J_r {rec['objective_Jr']:.5g}  {time.perf_counter() - t0:7.1f} s",
                file=sys.stderr,
                flush=True,
            )
        else:
            print(
                f"  iter {rec['iteration']:5d}  grad {rec['grad_norm']:.3e}  J {rec['objective']:.6g}  {time.perf_counter() - t0:7.1f} s",
                file=sys.stderr,
                flush=True,
            )

    return show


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


def cmd_solve(args: argparse.Namespace) -> int:
    from ._config import apply_overrides
    from ._run import resolve_config

    cfg = apply_overrides(resolve_config(args.config), args.set or [])
    from ._presets import with_agents

    cfg = with_agents(cfg, args.agents, args.seed)
    out = _out_dir(args, cfg.name)
    configure_jax(cfg.solver.precision)
    from ._run import solve_config, write_run

    if not args.quiet:
        print(
            f"mfcx solve {cfg.name}: {cfg.problem.agents} agents, seed {cfg.problem.seed}, {cfg.solver.precision}",
            file=sys.stderr,
        )
    problem, sol, summary = solve_config(cfg, progress=_progress(args.quiet), exact=not args.no_exact)
    path = write_run(out, cfg, problem, sol, summary, force=args.force, command=["mfcx", *sys.argv[1:]])
    _print_summary(summary, path)
    return 0


def cmd_reuse(args: argparse.Namespace) -> int:

    out = _out_dir(args, "reuse")
    from ._config import load_toml
    from ._presets import PRESETS, with_agents

    run = Path(args.run_dir)
    if not (run / "config.toml").is_file():
        raise ValueError(f"{run}: not a run directory (no config.toml)")
    precision = load_toml(run / "config.toml", PRESETS).solver.precision
    configure_jax(precision)
    from ._run import load_run, reuse, summarise, write_run

    cfg, problem, a, _ = load_run(run)
    cfg = with_agents(cfg, args.agents, args.seed)
    x0 = problem.initial.sample(cfg.problem.agents, cfg.problem.seed)
    if not args.quiet:
        print(
            f"mfcx reuse {run}: {cfg.problem.agents} fresh agents, seed {cfg.problem.seed}, primal only",
            file=sys.stderr,
        )
    sol = reuse(problem, a, x0, cfg, progress=_progress(args.quiet))
    summary = summarise(
        problem, sol, exact=not args.no_exact and cfg.problem.agents <= 20_000, seed=cfg.problem.seed
    ) | {"reused_from": str(run)}
    path = write_run(
        out,
        cfg,
        problem,
        sol,
        summary,
        force=args.force,
        command=["mfcx", *sys.argv[1:]],
        extra={"reused_from": str(run)},
    )
    _print_summary(summary, path)
    return 0


def cmd_coupled(args: argparse.Namespace) -> int:
    from ._config import apply_overrides
    from ._presets import with_agents
    from ._run import resolve_config

    cfg = with_agents(apply_overrides(resolve_config(args.config), args.set or []), args.agents, args.seed)
    out = _out_dir(args, f"coupled-{cfg.name}")
    configure_jax(cfg.solver.precision)
    from ._run import coupled_solve, summarise, write_run

    problem, sol = coupled_solve(cfg, args.form, max_iterations=args.max_iterations, progress=_progress(args.quiet))
    summary = summarise(problem, sol) | {
        "form": args.form,
        "objective": sol.final["objective"],
        "grad_norm": sol.final["grad_norm"],
    }
    path = write_run(out, cfg, problem, sol, summary, force=args.force, command=["mfcx", *sys.argv[1:]])
    _print_summary(summary, path)
    return 0


def cmd_fit_kernel(args: argparse.Namespace) -> int:

    out = _out_dir(args, "kernel-fit")
    configure_jax("float32")
    from ._experiments import run_kernel_fit

    report = run_kernel_fit(
        out,
        kernel=args.kernel,
        sigma=args.sigma,
        c=args.c,
        beta=args.beta,
        lower=_floats(args.lower, "--lower", 3) if args.lower else None,
        upper=_floats(args.upper, "--upper", 3) if args.upper else None,
        iterations=args.iterations,
        seed=args.seed,
        force=args.force,
        quiet=args.quiet,
        plots=not args.no_plots,
    )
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
    configure_jax("float32")
    from ._experiments import run_interaction_timing

    out = _out_dir(args, "interaction-timing")
    rows = run_interaction_timing(out, sizes=_ints(args.sizes, "--sizes"), force=args.force, plots=not args.no_plots)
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
    configure_jax("float32")
    result = run_experiment(
        args.name, out, quick=args.quick, force=args.force, quiet=args.quiet, plots=not args.no_plots
    )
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
    run = _run_precision(args.run_dir)
    from .report import write_figures, write_report

    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if args.refresh:
        write_figures(run, formats=formats, quiet=args.quiet)
    path = write_report(run, fmt=args.format, embed=args.embed, quiet=args.quiet)
    print(f"report                   {path}")
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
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
    from .viewer import write_viewer

    path = write_viewer(args.run_dir, args.out, color=args.color, max_agents=args.max_agents, trails=args.trails)
    print(f"viewer                   {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mfcx", description="Mean-field control of swarms with kernel expansions (primal-dual).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("presets", help="list the built-in problems")
    s.add_argument("--keys", action="store_true", help="also list every config key")
    s.set_defaults(func=cmd_presets)

    def common_out(sp):
        sp.add_argument("--out", help="output directory (default: runs/NAME-TIMESTAMP)")
        sp.add_argument("--force", action="store_true", help="replace an existing run in --out")
        sp.add_argument("--quiet", action="store_true", help="no progress display")

    s = sub.add_parser("solve", help="primal-dual solve of a preset or a TOML config")
    s.add_argument("config", help="preset name (see `mfcx presets`) or path to a .toml config")
    s.add_argument("--agents", type=int, help="number of agents N")
    s.add_argument("--seed", type=int, help="seed of the initial states")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. solver.tol=0.5")
    s.add_argument("--no-exact", action="store_true", help="skip the exact O(N^2) objective in the summary")
    common_out(s)
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("reuse", help="solve the primal alone for fresh agents with a saved a")
    s.add_argument("run_dir")
    s.add_argument("--agents", type=int, required=True)
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--no-exact", action="store_true")
    common_out(s)
    s.set_defaults(func=cmd_reuse)

    s = sub.add_parser("coupled", help="coupled baseline: one L-BFGS over all agents")
    s.add_argument("config")
    s.add_argument("--agents", type=int)
    s.add_argument("--seed", type=int)
    s.add_argument("--form", choices=("exact", "expanded"), default="expanded")
    s.add_argument("--max-iterations", type=int, default=5000)
    s.add_argument("--set", action="append", metavar="KEY=VALUE")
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
