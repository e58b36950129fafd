"""Figures and a report from a finished run directory (``mfcx report RUN_DIR``).

:func:`write_figures` reads only the run's own files (``config.toml``, ``meta.json``, ``summary.json``,
``history.csv``, ``solution.npz``, ``dual.npz``) and writes every figure that applies into
``RUN_DIR/figures/``; :func:`write_report` writes ``RUN_DIR/report.html`` (or ``report.md``) with the summary
metrics as a table, the figures, the exact command, the config and the versions/device. Works for primal-dual,
reuse (``meta.json`` has ``reused_from``) and coupled runs (history has ``grad_norm`` instead of the criteria).

Figures (``STEM.png`` + ``STEM.svg`` by default):

* ``trajectories`` — 3-D trajectories with side and top views (at most ``plots.MAX_TRAJECTORIES`` agents drawn);
* ``criteria`` — stopping criteria against outer iteration and cumulative wall time, ε drawn;
* ``dual`` — the dual coefficients a as a time × feature heat map;
* ``distances`` — minimum pairwise distance and distance to the target over time. The pairwise minimum is the
  summary's ``min_pair_distance_per_step`` when present (exact over every agent of the run's ``solution.npz``,
  see ``mfcx._metrics``; a streamed reuse's is its sample's, and older runs' beyond 20,000 agents a subsample's,
  said in the panel title), otherwise computed here, exactly, from the states;
* ``kernel`` — K and the run's own expansion K_r on an x-y slice through the middle of the reference path
  (the time step ``n // 2`` of a centred expansion) and their difference;
* ``animation.gif`` — the swarm over time (``animation.mp4`` too when ffmpeg is available).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from . import _io

FIGURE_STEMS = ("trajectories", "criteria", "distances", "dual", "kernel")
CAPTIONS = {
    "trajectories": "Trajectories of the swarm: 3-D, side and top views (start green, final red, target X).",
    "criteria": "Stopping criteria against outer iteration and cumulative wall time; the dashed line is ε.",
    "distances": "Minimum pairwise distance and distance to the target over time.",
    "dual": "Dual coefficients a: time step × feature.",
    "kernel": "The kernel K, the run's expansion K_r and their difference on a slice.",
    "animation": "The swarm over time (points, with short trails for a subsample).",
}


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def read_history(path: Path) -> list[dict]:
    """``history.csv`` as a list of dicts of floats (empty when the file is missing or empty)."""
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            out = {}
            for k, v in row.items():
                try:
                    out[k] = float(v)
                except (TypeError, ValueError):
                    out[k] = v
            rows.append(out)
    return rows


def check_run_dir(run_dir: str | Path) -> Path:
    """The run directory, refused (``ValueError``, one line) when missing or not a run."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir}: no such run directory")
    if not (run_dir / "config.toml").is_file():
        raise ValueError(f"{run_dir}: not a run directory (no config.toml)")
    if not any((run_dir / name).is_file() for name in ("summary.json", "solution.npz", "dual.npz")):
        raise ValueError(f"{run_dir}: not a finished run (no summary.json, solution.npz or dual.npz)")
    return run_dir


def load_for_figures(run_dir: Path):
    """(config, problem, a, states or None, whether the problem carries the run's own stored expansion).

    With ``dual.npz`` the problem is :func:`mfcx._pipeline.load_run`'s (fingerprint checked); without it (a run
    stopped by a numerical fault keeps no ``dual.npz``) the problem is rebuilt from the config alone and ``a``
    comes from ``solution.npz``.
    """
    from . import _run_files as rd
    from ._config import load_toml
    from ._pipeline import load_run
    from ._presets import PRESETS, build_problem

    solution = rd.load_solution(run_dir / "solution.npz")[0] if (run_dir / "solution.npz").is_file() else None
    states = None if solution is None else solution["states"]
    if (run_dir / "dual.npz").is_file():
        cfg, problem, a, _ = load_run(run_dir)
        return cfg, problem, a, states, True
    cfg = load_toml(run_dir / "config.toml", PRESETS)
    try:
        problem = build_problem(cfg)
    except (OSError, ValueError):
        problem = None
    return cfg, problem, None if solution is None else solution["a"], states, False


def _kind(meta: dict, summary: dict, history: list[dict]) -> str:
    if meta.get("reused_from") or summary.get("reused_from"):
        return "reuse"
    if "form" in summary or (history and "grad_norm" in history[0] and "mfc_grad_norm" not in history[0]):
        return "coupled"
    return "primal-dual"


def _boxes(problem) -> list:
    from ._costs import Obstacles

    return problem.state_cost.boxes() if isinstance(problem.state_cost, Obstacles) else []


def _kernel_figure(cfg, problem):
    from . import plots

    exp = problem.expansion
    step = max(1, problem.n // 2)
    if getattr(exp.features, "stepwise", False):  # landmarks (a measure) per step: the slice through their middle
        if hasattr(exp.features, "landmarks"):
            center, what = np.asarray(exp.features.landmarks[step - 1]).mean(axis=0), "landmarks"
        else:
            center, what = np.asarray(exp.features.centre[step - 1]), "measure"
        if exp.centers is not None:
            center = center + np.asarray(exp.centers[step - 1])
        title = f"{cfg.name}, {what} of step {step}"
        return plots.kernel_slice(problem.kernel, exp, center=center, step=step, title=title)
    if exp.centers is not None:
        center = np.asarray(exp.centers[step - 1])
        return plots.kernel_slice(problem.kernel, exp, center=center, step=step, title=f"{cfg.name}, centred")
    lo = getattr(exp.features, "lower", ())
    hi = getattr(exp.features, "upper", ())
    if len(lo) == 3 and len(hi) == 3:
        return plots.kernel_slice(problem.kernel, exp, lo, hi, title=f"{cfg.name}, fit box")
    mid = (np.asarray(cfg.problem.x_mean[:3]) + np.asarray(cfg.problem.target[:3])) / 2
    return plots.kernel_slice(problem.kernel, exp, center=mid, title=cfg.name)


def _pair_minimum(states: np.ndarray, summary: dict, n: int) -> tuple[np.ndarray | None, str]:
    per_step = summary.get("min_pair_distance_per_step")
    if isinstance(per_step, list) and len(per_step) == n and all(isinstance(x, (int, float)) for x in per_step):
        # before this release the minimum beyond 20,000 agents was a subsample's
        older = summary.get("pairwise_subsample") and "min_pair_distance_agents" not in summary
        note = f" ({summary['pairwise_subsample']} agents)" if older else ""
        return np.asarray(per_step, dtype=float), note
    if states.shape[0] < 2:
        return None, ""
    from ._metrics import min_pair_distances

    return min_pair_distances(states[:, 1:, :3]), ""


def write_figures(
    run_dir: Path, *, formats=("png", "svg"), quiet: bool = True, animation: bool = True, mp4: bool = True
) -> list[Path]:
    """Write every figure that applies to the finished run ``run_dir`` into ``run_dir/figures/``.

    Reads only the run's files (the problem is rebuilt by :func:`mfcx._pipeline.load_run`, which checks the
    fingerprint). Each file is written under a temporary name and renamed. Returns the written paths; a
    skipped MP4 (no ffmpeg) is said on stderr unless ``quiet``.
    """
    from . import plots

    run_dir = check_run_dir(run_dir)
    cfg, problem, a, states, own_expansion = load_for_figures(run_dir)
    meta = _read_json(run_dir / "meta.json")
    summary = _read_json(run_dir / "summary.json")
    history = read_history(run_dir / "history.csv")
    kind = _kind(meta, summary, history)
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    written: list[Path] = []
    label = {"reuse": "reuse (primal only, saved a)", "coupled": f"coupled ({summary.get('form', '')})"}.get(kind, "")
    name = f"{cfg.name}{', ' + label if label else ''}"
    T, n = cfg.problem.T, cfg.problem.n
    target = cfg.problem.target[:3]
    boxes = _boxes(problem) if problem is not None else []

    def step(stem: str, make) -> None:
        t0 = time.perf_counter()
        written.extend(plots.save_all(make(), out, stem, formats))
        _log(quiet, f"  figure {stem:13s} {time.perf_counter() - t0:6.2f} s")

    if states is not None:
        n_agents = states.shape[0]
        step("trajectories", lambda: plots.trajectories(states, target, boxes, title=f"{name}, N = {n_agents}"))
    if history:
        step("criteria", lambda: plots.criteria(history, cfg.solver.tol, title=name))
    if states is not None:

        def dist_fig():
            mins, note = _pair_minimum(states, summary, n)
            times = np.linspace(0.0, T, states.shape[1])
            return plots.distances(
                times,
                mins,
                plots.target_distances(states, target),
                pair_times=times[1:] if mins is not None else None,
                pair_note=note,
                title=f"{name}, N = {states.shape[0]}",
            )

        step("distances", dist_fig)
    if a is not None:
        step(
            "dual",
            lambda: plots.dual_heatmap(a, T=T, title=f"{name}: dual coefficients a ({a.shape[0]} × {a.shape[1]})"),
        )
    if own_expansion:
        step("kernel", lambda: _kernel_figure(cfg, problem))
    if animation and states is not None:
        from .animation import animate

        t0 = time.perf_counter()
        res = animate(states, out / "animation.gif", target=target, boxes=boxes, T=T, mp4=mp4, title=name)
        written.append(res.gif)
        if res.mp4 is not None:
            written.append(res.mp4)
        _log(quiet, f"  figure {'animation':13s} {time.perf_counter() - t0:6.2f} s ({res.frames} frames)")
        if res.message:
            _log(quiet, f"  {res.message}")
    return written


def write_animation(run_dir: str | Path, path: str | Path | None = None, *, fps: int = 10, mp4: bool = True):
    """The swarm animation of a run (default ``RUN_DIR/figures/animation.gif``); returns an ``AnimationResult``."""
    from .animation import animate

    run_dir = check_run_dir(run_dir)
    if not (run_dir / "solution.npz").is_file():
        raise ValueError(f"{run_dir}: no solution.npz to animate")
    cfg, problem, _, states, _ = load_for_figures(run_dir)
    path = Path(path) if path is not None else run_dir / "figures" / "animation.gif"
    if path.suffix.lower() not in (".gif", ""):
        raise ValueError(f"--out {path}: expected a .gif path (the .mp4 is written beside it)")
    boxes = _boxes(problem) if problem is not None else []
    return animate(
        states, path, target=cfg.problem.target[:3], boxes=boxes, T=cfg.problem.T, fps=fps, mp4=mp4, title=cfg.name
    )


def _figures_missing(run_dir: Path) -> bool:
    fig = run_dir / "figures"
    need = ["kernel"] if (run_dir / "dual.npz").is_file() else []
    if (run_dir / "solution.npz").is_file():
        need += ["trajectories", "distances", "animation", "dual"]
    if (run_dir / "history.csv").is_file() and read_history(run_dir / "history.csv"):
        need.append("criteria")
    return any(not (fig / (f"{s}.gif" if s == "animation" else f"{s}.png")).is_file() for s in need)


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def summary_rows(summary: dict) -> list[tuple[str, str]]:
    """summary.json as (key, value) rows: the standard keys first, nested dicts flattened, long lists summarised."""
    from ._pipeline import SUMMARY_KEYS

    keys = [k for k in SUMMARY_KEYS if k in summary] + [k for k in summary if k not in SUMMARY_KEYS]
    rows: list[tuple[str, str]] = []
    for k in keys:
        v = summary[k]
        if isinstance(v, dict):
            rows += [(f"{k}.{kk}", _fmt(vv)) for kk, vv in v.items()]
        elif isinstance(v, list):
            nums = [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
            if len(nums) == len(v) and v:
                rows.append((k, f"{len(v)} values, min {min(nums):.4g}, max {max(nums):.4g}"))
            else:
                rows.append((k, _fmt(v)))
        else:
            rows.append((k, _fmt(v)))
    return rows


def _figure_entries(run_dir: Path) -> list[tuple[str, str, list[str]]]:
    """(stem, image file relative to run_dir, other files) for every figure present."""
    fig = run_dir / "figures"
    out = []
    for stem in FIGURE_STEMS:
        if (fig / f"{stem}.png").is_file():
            extra = [f"figures/{stem}.{e}" for e in ("svg", "pdf") if (fig / f"{stem}.{e}").is_file()]
            out.append((stem, f"figures/{stem}.png", extra))
    if (fig / "animation.gif").is_file():
        extra = ["figures/animation.mp4"] if (fig / "animation.mp4").is_file() else []
        out.append(("animation", "figures/animation.gif", extra))
    return out


def write_report(
    run_dir: str | Path, *, fmt: str = "html", embed: bool = False, figures: bool = True, quiet: bool = True
) -> Path:
    """Write ``run_dir/report.html`` (``fmt="md"``: ``report.md``) and return its path.

    The report holds the summary metrics as a table, every figure in ``figures/`` (written first by
    :func:`write_figures` when some are missing and ``figures``), the exact command, ``config.toml`` and the
    versions/device from ``meta.json``. Images are referenced relatively (``figures/…``); ``embed=True``
    (HTML only) inlines the PNGs and the GIF as base64 so the one file stands alone.
    """
    if fmt not in ("html", "md"):
        raise ValueError(f"format: expected html or md, got {fmt!r}")
    run_dir = check_run_dir(run_dir)
    if figures and _figures_missing(run_dir):
        write_figures(run_dir, quiet=quiet)
    meta = _read_json(run_dir / "meta.json")
    summary = _read_json(run_dir / "summary.json")
    history = read_history(run_dir / "history.csv")
    config = (run_dir / "config.toml").read_text()
    command = meta.get("command")
    command_text = shlex.join(str(c) for c in command) if isinstance(command, list) else str(command or "unknown")
    kind = _kind(meta, summary, history)
    context = [("run directory", str(run_dir)), ("kind", kind)]
    if meta.get("reused_from") or summary.get("reused_from"):
        context.append(("reused from", str(meta.get("reused_from") or summary.get("reused_from"))))
    for k in ("created", "seed", "x64", "fingerprint"):
        if k in meta:
            context.append((k, _fmt(meta[k])))
    for k, v in (meta.get("device") or {}).items():
        context.append((f"device.{k}", _fmt(v)))
    for k, v in (meta.get("versions") or {}).items():
        context.append((f"version.{k}", _fmt(v)))
    files = sorted(p.name for p in run_dir.iterdir() if p.is_file() and not p.name.startswith("."))
    context.append(("files", ", ".join(files)))
    entries = _figure_entries(run_dir)
    title = f"mfcx run: {run_dir.name}"
    if fmt == "md":
        text = _markdown(title, summary_rows(summary), context, command_text, config, entries)
        path = run_dir / "report.md"
    else:
        text = _html(title, summary_rows(summary), context, command_text, config, entries, run_dir, embed)
        path = run_dir / "report.html"
    _io.write_text(path, text)
    return path


def _md_table(rows) -> str:
    def cell(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")

    return "| key | value |\n|---|---|\n" + "".join(f"| {cell(k)} | {cell(v)} |\n" for k, v in rows)


def _markdown(title, rows, context, command, config, entries) -> str:
    parts = [f"# {title}\n", "## Summary\n", _md_table(rows), "## Command\n", f"```\n{command}\n```\n"]
    parts += ["## Figures\n"]
    for stem, img, extra in entries:
        links = ", ".join(f"[{Path(e).suffix.lstrip('.')}]({e})" for e in extra)
        parts.append(f"### {stem}\n\n{CAPTIONS.get(stem, '')}{' ' + links if links else ''}\n\n![{stem}]({img})\n")
    parts += ["## Config (config.toml)\n", f"```toml\n{config.rstrip()}\n```\n", "## Run\n", _md_table(context)]
    return "\n".join(parts)


def _html_table(rows) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>\n" for k, v in rows)
    return f"<table>\n{body}</table>\n"


def _html(title, rows, context, command, config, entries, run_dir: Path, embed: bool) -> str:
    figs = []
    for stem, img, extra in entries:
        src = img
        if embed:
            mime = "image/gif" if img.endswith(".gif") else "image/png"
            src = f"data:{mime};base64," + base64.b64encode((run_dir / img).read_bytes()).decode()
        links = " ".join(f'<a href="{html.escape(e)}">{html.escape(Path(e).suffix.lstrip("."))}</a>' for e in extra)
        figs.append(
            f'<figure id="fig-{stem}"><img src="{html.escape(src)}" alt="{stem}">'
            f"<figcaption><b>{stem}</b>: {html.escape(CAPTIONS.get(stem, ''))} {links}</figcaption></figure>\n"
        )
    style = (
        "body{font-family:sans-serif;max-width:1400px;margin:1em auto;padding:0 1em}"
        "table{border-collapse:collapse}th,td{border:1px solid #ccc;padding:2px 8px;text-align:left;"
        "font-family:monospace}th{background:#f4f4f4}pre{background:#f6f6f6;padding:8px;overflow-x:auto}"
        "img{max-width:100%}figure{margin:1em 0}"
    )
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{style}</style></head>\n<body>\n<h1>{html.escape(title)}</h1>\n"
        f'<h2>Summary</h2>\n<div id="summary">{_html_table(rows)}</div>\n'
        f'<h2>Command</h2>\n<pre id="command">{html.escape(command)}</pre>\n'
        f"<h2>Figures</h2>\n{''.join(figs) or '<p>No figures.</p>'}\n"
        f'<h2>Config (config.toml)</h2>\n<pre id="config">{html.escape(config)}</pre>\n'
        f'<h2>Run</h2>\n<div id="run">{_html_table(context)}</div>\n</body></html>\n'
    )
