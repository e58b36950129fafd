"""The ``mfcx`` command line. It parses, configures JAX, dispatches to importable functions and prints.

User errors (bad values, unknown names, unusable files) end with exit status 2 and one line on stderr.

One module per command family: ``_solve`` (solve, resume, the checkpointed run), ``_reuse``, ``_coupled``,
``_presets``, ``_experiments`` (fit-kernel, interaction-timing, experiment), ``_report`` (report, animate, view),
and ``_common`` (what they share). This module builds the parser, dispatches, and keeps every name
``mfcx.cli.NAME`` that other code and the tests use.

Patching: the commands call ``configure_jax``, ``_run_checkpointed`` and ``_check_features_file`` through this
package (``_cli.NAME(...)``, looked up when called), so that ``mock.patch.object(mfcx.cli, NAME)`` still reaches
them (tests/helpers.py ``cli_in_process``, tests/test_cli.py, tests/test_config_fuzz.py).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from ._common import EXIT_FAULT as EXIT_FAULT
from ._common import EXIT_SIGNAL as EXIT_SIGNAL
from ._common import EXIT_USAGE as EXIT_USAGE
from ._common import UsageError as UsageError
from ._common import _can_draw as _can_draw
from ._common import _check_features_file as _check_features_file
from ._common import _check_run_flags as _check_run_flags
from ._common import _floats as _floats
from ._common import _given_states as _given_states
from ._common import _ints as _ints
from ._common import _mode as _mode
from ._common import _out_dir as _out_dir
from ._common import _Parser as _Parser
from ._common import _print_summary as _print_summary
from ._common import _require as _require
from ._common import _say_figures_skipped as _say_figures_skipped
from ._common import _write_figures as _write_figures
from ._common import _write_history_log as _write_history_log
from ._common import _write_meta as _write_meta
from ._coupled import cmd_coupled as cmd_coupled
from ._experiments import cmd_experiment as cmd_experiment
from ._experiments import cmd_fit_kernel as cmd_fit_kernel
from ._experiments import cmd_interaction_timing as cmd_interaction_timing
from ._presets import cmd_presets as cmd_presets
from ._report import _run_precision as _run_precision
from ._report import cmd_animate as cmd_animate
from ._report import cmd_report as cmd_report
from ._report import cmd_view as cmd_view
from ._reuse import cmd_reuse as cmd_reuse
from ._solve import _resume_config as _resume_config
from ._solve import _resume_dir as _resume_dir
from ._solve import _run_checkpointed as _run_checkpointed
from ._solve import cmd_solve as cmd_solve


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


def build_parser() -> argparse.ArgumentParser:
    from .._config import PAIRS  # numpy-free and JAX-free, like everything the parser needs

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
        sp.add_argument("--backend", choices=("local", "ray"), help="where the agents run (default: the config's)")
        sp.add_argument("--workers", type=int, metavar="K", help="ray: shards, each a Ray actor (default 2)")
        sp.add_argument(
            "--address", metavar="HOST:PORT", help="ray: join this cluster (`ray start --head`; auto: this machine's)"
        )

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
    s.add_argument(
        "--shard-agents",
        type=int,
        metavar="K",
        help="stream the reuse in shards of K agents, each solved, written and dropped (default beyond 50,000 "
        "agents: shards of 25,000)",
    )
    s.add_argument(
        "--sample", type=int, metavar="K", help="streamed: agents kept for pairwise metrics and figures (5,000)"
    )
    s.add_argument(
        "--checkpoint-seconds",
        type=float,
        metavar="S",
        help="streamed: a shard's checkpoint (every K passes, --checkpoint-every) waits for S seconds of its work "
        "since its start or its last checkpoint (60; 0: every K passes)",
    )
    s.add_argument(
        "--start",
        choices=("fitted", "source", "initial"),
        default=None,
        help="the fresh agents' first controls: fitted to the run's solved agents (an affine map of the initial "
        "state, the default; streamed, the shards after the first fitted to the first shard's solved agents), "
        "'source': the run's map for every shard, or the problem's start controls",
    )
    s.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help='override a solver.* or backend.* key of the run\'s config, e.g. solver.primal="ilqr" (the problem, '
        "kernel, features and expansion are the run's: a was computed for them)",
    )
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
    s.add_argument("--seeds", help="reuse: the seeds, e.g. 1,2,3,4 (the default)")
    s.add_argument(
        "--reuse-set",
        action="append",
        metavar="KEY=VALUE",
        help='reuse: a solver.* or backend.* key of the primal-only reuses, e.g. solver.primal="ilqr" or '
        "solver.precondition=\"none\" (each reuse's L-BFGS is preconditioned by its own estimate's solved agents by "
        "default; the estimates keep the preset's solver)",
    )
    s.add_argument(
        "--reuse-start",
        choices=("fitted", "initial"),
        default=None,
        help="reuse: the fresh agents' first controls, fitted to each estimate's solved agents (the default) or the "
        "problem's start controls",
    )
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
