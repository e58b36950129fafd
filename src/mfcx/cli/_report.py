"""``mfcx report``, ``mfcx animate`` and ``mfcx view``: what is drawn from a run directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import cli as _cli  # the package: see "Patching" in its docstring
from ._common import _require


def _run_precision(run_dir: str) -> Path:
    """Check RUN_DIR (exit 2 when it is not a run) and configure JAX with the run's precision."""
    from .._config import load_toml
    from .._presets import PRESETS
    from ..report import check_run_dir

    run = check_run_dir(run_dir)
    _cli.configure_jax(load_toml(run / "config.toml", PRESETS).solver.precision)
    return run


def cmd_report(args: argparse.Namespace) -> int:
    from .._optional import FIGURES

    _require(FIGURES, "report")
    run = _run_precision(args.run_dir)
    from ..report import write_figures, write_report

    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if args.refresh:
        write_figures(run, formats=formats, quiet=args.quiet)
    path = write_report(run, fmt=args.format, embed=args.embed, quiet=args.quiet)
    print(f"report                   {path}")
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from .._optional import FIGURES

    _require(FIGURES, "animate")
    run = _run_precision(args.run_dir)
    from ..report import write_animation

    res = write_animation(run, args.out, fps=args.fps, mp4=not args.no_mp4)
    print(f"gif                      {res.gif} ({res.frames} frames)")
    if res.mp4 is not None:
        print(f"mp4                      {res.mp4}")
    elif res.message:
        print(res.message)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from .._optional import VIEWER

    _require(VIEWER, "view")
    from ..viewer import write_viewer

    path = write_viewer(args.run_dir, args.out, color=args.color, max_agents=args.max_agents, trails=args.trails)
    print(f"viewer                   {path}")
    return 0
