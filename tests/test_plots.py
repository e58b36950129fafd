"""Every figure and the animation, drawn from small real runs (toy sizes), checked as files: written, non-empty,
of the expected pixel size (PNG), well-formed (SVG), with the expected number of frames (GIF)."""

import dataclasses
import functools
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mfcx import plots
from mfcx._presets import PRESETS, with_agents
from mfcx._run import coupled_solve, load_run, reuse, solve_config, summarise, write_run

N_STEPS = 8
AGENTS = 6
# figsize (inches) x plots.DPI of each run figure
EXPECTED_PX = {
    "trajectories": (1430, 495),
    "criteria": (1210, 440),
    "distances": (1210, 440),
    "dual": (770, 495),
    "kernel": (1430, 440),
}


def toy_config(preset: str = "quadrotor", agents: int = AGENTS):
    cfg = PRESETS[preset]
    cfg = dataclasses.replace(
        cfg,
        problem=dataclasses.replace(cfg.problem, n=N_STEPS),
        solver=dataclasses.replace(cfg.solver, max_outer=2, iterations=3, gd_iterations=2),
    )
    return with_agents(cfg, agents)


@functools.cache
def toy_runs() -> dict[str, Path]:
    """Three real toy run directories, made once per test process: primal-dual, coupled, and reuse of the first."""
    base = Path(tempfile.mkdtemp(prefix="mfcx-test-plots-"))
    cfg = toy_config()
    problem, sol, summary = solve_config(cfg)
    pd = write_run(base / "pd", cfg, problem, sol, summary, force=False, command=["mfcx", "solve", "quadrotor"])
    problem, csol = coupled_solve(cfg, "expanded", max_iterations=3)
    csummary = summarise(problem, csol) | {"form": "expanded", **csol.final}
    coupled = write_run(
        base / "coupled", cfg, problem, csol, csummary, force=False, command=["mfcx", "coupled", "quadrotor"]
    )
    rcfg, rproblem, a, _ = load_run(pd)
    rcfg = with_agents(rcfg, 5, 3)
    rsol = reuse(rproblem, a, rproblem.initial.sample(5, 3), rcfg)
    rsummary = summarise(rproblem, rsol, seed=3) | {"reused_from": str(pd)}
    re = write_run(
        base / "reuse",
        rcfg,
        rproblem,
        rsol,
        rsummary,
        force=False,
        command=["mfcx", "reuse", str(pd), "--agents", "5"],
        extra={"reused_from": str(pd)},
    )
    return {"pd": pd, "coupled": coupled, "reuse": re, "base": base}


def copy_run(name: str, dest: Path) -> Path:
    """A fresh copy of a toy run without figures (each test draws its own)."""
    out = dest / name
    shutil.copytree(toy_runs()[name], out, ignore=shutil.ignore_patterns("figures", "report.*"))
    return out


def check_png(path: Path, size: tuple[int, int] | None = None) -> None:
    assert path.is_file() and path.stat().st_size > 2000, path
    with Image.open(path) as im:
        assert im.format == "PNG"
        if size is not None:
            assert im.size == size, (path.name, im.size, size)


def check_svg(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 2000, path
    root = ET.parse(path).getroot()
    assert root.tag.endswith("svg"), root.tag
    assert float(root.attrib["width"].removesuffix("pt")) > 100


def gif_frames(path: Path) -> tuple[int, tuple[int, int]]:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return im.n_frames, im.size


def test_write_figures_primal_dual_run(tmp_path):
    from mfcx.report import write_figures

    run = copy_run("pd", tmp_path)
    files = write_figures(run)
    fig = run / "figures"
    assert sorted(files) == sorted({*fig.glob("*.png"), *fig.glob("*.svg"), *fig.glob("*.gif")})
    for stem, px in EXPECTED_PX.items():
        check_png(fig / f"{stem}.png", px)
        check_svg(fig / f"{stem}.svg")
    frames, size = gif_frames(fig / "animation.gif")
    assert frames == N_STEPS + 1 and size == (400, 400)
    assert not list(fig.glob(".*")), "temporary files left behind"


def test_write_figures_coupled_and_reuse_runs(tmp_path):
    from mfcx.report import write_figures

    for name in ("coupled", "reuse"):
        run = copy_run(name, tmp_path)
        write_figures(run, formats=("png",), animation=False)
        for stem, px in EXPECTED_PX.items():
            check_png(run / "figures" / f"{stem}.png", px)
        assert not (run / "figures" / "animation.gif").exists()


def test_figures_without_dual_file(tmp_path):
    """A run stopped by a numerical fault keeps no dual.npz: every figure but the kernel's is still drawn."""
    from mfcx.report import write_figures

    run = copy_run("pd", tmp_path)
    (run / "dual.npz").unlink()
    write_figures(run, formats=("png",), animation=False)
    for stem in ("trajectories", "criteria", "distances", "dual"):
        check_png(run / "figures" / f"{stem}.png", EXPECTED_PX[stem])
    assert not (run / "figures" / "kernel.png").exists()


def test_pdf_format_and_bad_format(tmp_path):
    from mfcx._rundir import load_solution

    states = load_solution(toy_runs()["pd"] / "solution.npz")[0]["states"]
    out = plots.save_all(plots.trajectories(states, (0, 0, 7)), tmp_path, "t", ("pdf",))
    assert out[0].read_bytes().startswith(b"%PDF") and out[0].stat().st_size > 2000
    with pytest.raises(ValueError, match="formats"):
        plots.save_all(plots.dual_heatmap(np.ones((3, 2))), tmp_path, "d", ("jpeg",))


def test_trajectory_subsample_is_documented_and_boxes_drawn(tmp_path):
    """Beyond max_agents a fixed subsample is drawn and the title says so; obstacle boxes are drawn."""
    from mfcx._costs import paper_obstacles
    from mfcx._rundir import load_solution

    states = load_solution(toy_runs()["pd"] / "solution.npz")[0]["states"]
    boxes = [(ob.lower, ob.upper) for ob in paper_obstacles()]
    fig = plots.trajectories(states, (0, 0, 7), boxes, max_agents=4, title="toy")
    assert "4 of 6 agents drawn" in fig._suptitle.get_text()
    assert len(fig.axes[1].patches) == len(boxes)
    check_png(plots.save(fig, tmp_path / "sub.png"), EXPECTED_PX["trajectories"])
    full = plots.trajectories(states, (0, 0, 7))
    assert "drawn" not in full._suptitle.get_text()
    plots.save(full, tmp_path / "full.png")


def test_gradient_vs_time_coupled_and_primal_dual_on_one_axis(tmp_path):
    from mfcx.report import read_history

    runs = toy_runs()
    curves = {name: read_history(runs[name] / "history.csv") for name in ("pd", "coupled")}
    assert "grad_norm" in curves["coupled"][0] and "mfc_grad_norm" in curves["pd"][0]
    fig = plots.gradient_vs_time(curves, 0.5, title="toy")
    assert len(fig.axes) == 1 and len(fig.axes[0].get_lines()) == 3  # two methods + epsilon
    check_png(plots.save(fig, tmp_path / "g.png"), (660, 440))


def test_animation_frames_subsample_and_mp4_message(tmp_path):
    from mfcx._rundir import load_solution
    from mfcx.animation import animate, ffmpeg_available, frame_steps

    states = load_solution(toy_runs()["pd"] / "solution.npz")[0]["states"]
    res = animate(states, tmp_path / "a.gif", target=(0, 0, 7), max_frames=5, max_points=3, max_trails=2, dpi=40)
    assert res.frames == 5 and gif_frames(res.gif) == (5, (200, 200))
    if ffmpeg_available():
        assert res.mp4 is not None and res.mp4.stat().st_size > 0
    else:
        assert res.mp4 is None and "ffmpeg is not available" in res.message
    assert list(frame_steps(51)) == list(range(51)) and len(frame_steps(101)) == 51
    assert frame_steps(101)[0] == 0 and frame_steps(101)[-1] == 100


def test_timing_figure_from_the_experiment(tmp_path):
    """Paper Fig. 2 as the interaction-timing experiment writes it (tiny sizes, in-process)."""
    from mfcx._experiments import run_interaction_timing

    run_interaction_timing(tmp_path / "timing", sizes=(20, 60))
    check_png(tmp_path / "timing" / "timing.png", (605, 440))
    check_svg(tmp_path / "timing" / "timing.svg")


def test_reuse_figures_from_real_estimates(tmp_path):
    """Paper Fig. 6, 8: the same fresh agents solved primal-only with two real a* (the toy primal-dual run's and
    the toy coupled run's), as the reuse experiment draws them (``run_reuse`` itself is smoke-tested by test_cli)."""
    from mfcx._rundir import load_solution

    runs = toy_runs()
    cfg, problem, a_pd, _ = load_run(runs["pd"])
    _, _, a_c, _ = load_run(runs["coupled"])
    x0 = load_solution(runs["reuse"] / "solution.npz")[0]["x0"]
    trajs = {
        6: load_solution(runs["reuse"] / "solution.npz")[0]["states"],  # reuse of a_pd, same x0
        60: reuse(problem, a_c, x0, with_agents(cfg, len(x0), 3)).states,
    }
    ref_z, ref_a = trajs[60], a_c
    rel_traj = [float(np.linalg.norm(trajs[n] - ref_z) / np.linalg.norm(ref_z)) for n in trajs]
    rel_a = [float(np.linalg.norm(a - ref_a) / np.linalg.norm(ref_a)) for a in (a_pd, a_c)]
    assert rel_traj[-1] == 0.0 and rel_a[-1] == 0.0 and rel_traj[0] > 0
    check_png(plots.save(plots.reuse_summary(list(trajs), rel_traj, rel_a), tmp_path / "reuse.png"), (1100, 440))
    out = plots.save_all(plots.reuse_trajectories(trajs, (0, 0, 7), max_agents=3), tmp_path, "reuse-traj")
    check_png(out[0], (825, 396))  # (3.5 * 2 + 0.5) x 3.6 inches
    check_svg(out[1])


def test_numerics_never_import_plotting():
    import subprocess
    import sys

    code = (
        "import sys, mfcx, mfcx._run, mfcx._experiments, mfcx.cli; "
        "bad = [m for m in ('matplotlib', 'mfcx.plots', 'mfcx.animation', 'mfcx.report') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
