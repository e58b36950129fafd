"""Every figure and the animation, drawn from small real runs (toy sizes), checked against the data they draw:
the artists of each returned matplotlib figure (line and scatter data, segments, image and mesh arrays) are read
back and compared with the run's own files (history.csv, solution.npz, dual.npz), recomputed independently where
they are derived (kd-tree pair minima, numpy distances and percentiles, the kernel and its expansion evaluated in
numpy from dual.npz), and the animation's frames with the trajectories. The files are checked too: written, of
the expected pixel size (PNG), well-formed (SVG), with the expected number of frames (GIF)."""

import atexit
import csv
import dataclasses
import functools
import json
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import mfcx.animation
from mfcx import plots
from mfcx._pipeline import coupled_solve, load_run, reuse, solve_config, summarise, write_run
from mfcx._presets import PRESETS, with_agents
from test_metrics import TARGET, brute_min_pair_per_step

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
        solver=dataclasses.replace(
            cfg.solver, max_outer=2, lbfgs=dataclasses.replace(cfg.solver.lbfgs, iterations=3, gd_iterations=2)
        ),
    )
    return with_agents(cfg, agents)


@functools.cache
def toy_runs() -> dict[str, Path]:
    """Three real toy run directories, made once per test process: primal-dual, coupled, and reuse of the first."""
    base = Path(tempfile.mkdtemp(prefix="mfcx-test-plots-"))
    atexit.register(shutil.rmtree, base, ignore_errors=True)  # a cached helper, not a fixture: removed at exit
    cfg = toy_config()
    problem, sol, summary = solve_config(cfg)
    pd = write_run(base / "pd", cfg, problem, sol, summary, force=False, command=["mfcx", "solve", "quadrotor"])
    problem, csol, _ = coupled_solve(cfg, "expanded", max_iterations=3)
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


# ---- reading the data back: the run's files (numpy / csv only) and the figures' artists ----


def read_rows(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def column(rows: list[dict], key: str) -> np.ndarray:
    """A column of history.csv; NaN where an iteration did not measure it (a reuse's MFC criterion: empty)."""
    return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])


def run_arrays(run: Path) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """(states, a) of solution.npz and every array of dual.npz (None without one), read with numpy alone."""
    with np.load(run / "solution.npz", allow_pickle=False) as z:
        states, a = z["states"], z["a"]
    if not (run / "dual.npz").is_file():
        return states, a, None
    with np.load(run / "dual.npz", allow_pickle=False) as z:
        dual = {k: z[k] for k in z.files}
    dual["meta"] = json.loads(str(dual.pop("__meta__")))
    return states, a, dual


@pytest.fixture
def drawn(monkeypatch):
    """Every figure handed to ``plots.save_all`` (by stem) and every animation frame's artists, as drawn."""
    figures: dict = {}
    frames: list[dict] = []
    save_all, write = plots.save_all, mfcx.animation._write

    def capture_figure(fig, directory, stem, formats=("png", "svg")):
        figures[stem] = fig
        return save_all(fig, directory, stem, formats)

    def capture_frames(fig, update, n_frames, path, writer, dpi):
        if path.suffix == ".gif":
            for k in range(n_frames):
                scat, *lines, head = update(k)
                frames.append(
                    {
                        "points": np.column_stack([np.asarray(c) for c in scat._offsets3d]),
                        "trails": [np.column_stack(line.get_data_3d()) for line in lines],
                        "title": head.get_text(),
                    }
                )
        return write(fig, update, n_frames, path, writer, dpi)

    monkeypatch.setattr(plots, "save_all", capture_figure)
    monkeypatch.setattr(mfcx.animation, "_write", capture_frames)
    return type("Drawn", (), {"figures": figures, "frames": frames})


def check_trajectories(fig, states: np.ndarray, idx: np.ndarray, boxes=()) -> None:
    """3-D lines, start and final clouds, target and boxes, and the same in the side (x-z) and top (x-y) views."""
    pos = states[idx, :, :3]
    ax3 = fig.axes[0]
    lines3, start3, final3, target3, *boxes3 = ax3.collections
    # mplot3d keeps the data it was given in _segments3d / _offsets3d (what it projects at every draw)
    np.testing.assert_array_equal(np.asarray(lines3._segments3d), pos)
    np.testing.assert_array_equal(np.column_stack(start3._offsets3d), pos[:, 0])
    np.testing.assert_array_equal(np.column_stack(final3._offsets3d), pos[:, -1])
    np.testing.assert_array_equal(np.column_stack(target3._offsets3d), TARGET[None])
    assert len(boxes3) == len(boxes)
    for ax, (i, j) in zip(fig.axes[1:3], ((0, 2), (0, 1)), strict=True):
        lines, start, final = ax.collections
        np.testing.assert_array_equal(np.asarray(lines.get_segments()), pos[:, :, [i, j]])
        np.testing.assert_array_equal(start.get_offsets(), pos[:, 0, [i, j]])
        np.testing.assert_array_equal(final.get_offsets(), pos[:, -1, [i, j]])
        np.testing.assert_array_equal(ax.lines[0].get_xydata(), TARGET[None, [i, j]])
        rects = [(p.get_xy(), p.get_width(), p.get_height()) for p in ax.patches]
        want = [((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j]) for lo, hi in boxes]
        np.testing.assert_allclose(
            np.array([[*xy, w, h] for xy, w, h in rects]).reshape(-1, 4),
            np.array([[*xy, w, h] for xy, w, h in want]).reshape(-1, 4),
            rtol=1e-15,
        )


def check_criteria(fig, rows: list[dict], tol: float) -> None:
    """Each criterion of history.csv against outer iteration (left) and cumulative wall time (right), ε dashed."""
    names = {
        "primal_grad_norm": "primal ‖∇θ L‖",
        "dual_residual": "dual max‖a − K_r c‖",
        "mfc_grad_norm": "MFC ‖∇θ J_r‖",
        "grad_norm": "coupled ‖∇θ J‖",
    }
    keys = [k for k in names if k in rows[0]]
    assert keys in (["primal_grad_norm", "dual_residual", "mfc_grad_norm"], ["grad_norm"]), keys
    for ax, x in zip(fig.axes[:2], (column(rows, "iteration"), column(rows, "wall_time_s")), strict=True):
        lines = {line.get_label(): line for line in ax.lines}
        assert set(lines) == {names[k] for k in keys} | {f"ε = {tol:g}"}, set(lines)
        for k in keys:
            np.testing.assert_array_equal(lines[names[k]].get_xdata(), x)
            np.testing.assert_array_equal(lines[names[k]].get_ydata(), column(rows, k))
        np.testing.assert_array_equal(lines[f"ε = {tol:g}"].get_ydata(), [tol, tol])


def check_distances(fig, states: np.ndarray, T: float) -> None:
    """Left: the pair minimum of steps 1..n (every pair, scipy pdist); right: mean, median, max and the 5-95 % band."""
    times = np.linspace(0.0, T, states.shape[1])
    (pair,) = fig.axes[0].lines
    np.testing.assert_allclose(pair.get_xdata(), times[1:], rtol=1e-15)
    # the minima equal every pair's to round-off (rtol 1e-6 leaves room for a float32 run's states)
    np.testing.assert_allclose(pair.get_ydata(), brute_min_pair_per_step(states[:, 1:, :3]), rtol=1e-6)
    d = np.linalg.norm(states[:, :, :3] - TARGET, axis=-1)  # (N, n + 1)
    lines = {line.get_label(): line for line in fig.axes[1].lines}
    for label, want in (("mean", d.mean(axis=0)), ("median", np.median(d, axis=0)), ("max", d.max(axis=0))):
        np.testing.assert_array_equal(lines[label].get_xdata(), times)
        np.testing.assert_allclose(lines[label].get_ydata(), want, rtol=1e-12, err_msg=label)
    (band,) = fig.axes[1].collections
    vertices = band.get_paths()[0].vertices
    for t, lo, hi in zip(times, *np.percentile(d, [5, 95], axis=0), strict=True):
        ys = vertices[vertices[:, 0] == t, 1]
        np.testing.assert_allclose([ys.min(), ys.max()], [lo, hi], rtol=1e-12)


def check_dual(fig, a: np.ndarray, T: float) -> None:
    """The heat map is a itself, row k at time t_k = k T / n (k = 1..n downwards), column j feature j."""
    (image,) = fig.axes[0].images
    np.testing.assert_array_equal(np.asarray(image.get_array()), a)
    n, r = a.shape
    np.testing.assert_allclose(image.get_extent(), [0.5, r + 0.5, T * (n + 0.5) / n, T * 0.5 / n], rtol=1e-15)


def check_kernel(fig, dual: dict, n: int = N_STEPS, alpha1: float = 5e4) -> None:
    """K, K_r and K_r - K on the x-y square m ± 3 through m, evaluated here in numpy from dual.npz.

    Centred features: m = m_{n/2}, the straight reference path from the start mean (0, -0.5, 0) to the target
    (0, 0, 7) (docs/expansions.md, "The paper's network"), and K_r(x, m) = zeta(x - m)^T K_r zeta(0). The
    stored map is the network (s^2 zeta~ with its scale s) or Nystrom features, ``zeta(x) = W k(Z, x)`` with the
    Gaussian kernel;
    Nystrom features with per-step landmarks are uncentred and the square is through the mean of step n/2's
    landmarks. Measured: the figure's arrays equal these to 7e-16 of max K.
    """
    k = n // 2
    fmeta = dual["meta"]["features"]
    per_step = fmeta["type"] == "nystrom" and fmeta["per_step"]
    if per_step:
        m = dual["features.landmarks"][k - 1].mean(axis=0)
    else:
        m = np.array([0.0, -0.5, 0.0]) + k / n * (TARGET - np.array([0.0, -0.5, 0.0]))
    X, Y = np.meshgrid(np.linspace(m[0] - 3, m[0] + 3, 120), np.linspace(m[1] - 3, m[1] + 3, 120))
    K = alpha1 * np.exp(-((X - m[0]) ** 2 + (Y - m[1]) ** 2) / 2)

    def zeta(x):
        if fmeta["type"] == "neural":
            hidden = np.tanh(x @ dual["features.w1"].T + dual["features.b1"])
            return fmeta["scale"] * (hidden @ dual["features.w2"].T + dual["features.b2"])
        z = dual["features.landmarks"][k - 1] if per_step else dual["features.landmarks"]
        w = dual["features.W"][k - 1] if per_step else dual["features.W"]
        return alpha1 * np.exp(-np.sum((x[..., None, :] - z) ** 2, axis=-1) / 2) @ w.T

    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, m[2])], axis=1)
    y0 = m if per_step else np.zeros(3)
    Kr = (zeta(pts if per_step else pts - m) @ dual["K_r"] @ zeta(y0)).reshape(X.shape)
    for ax, want in zip(fig.axes[:3], (K, Kr, Kr - K), strict=True):
        (mesh,) = ax.collections
        np.testing.assert_allclose(
            np.asarray(mesh.get_array()), want, rtol=0, atol=1e-13 * alpha1, err_msg=ax.get_title()
        )
    rel = np.linalg.norm(Kr - K) / np.linalg.norm(K)
    title = fig._suptitle.get_text()
    assert f"step {k}" in title and f"relative L2 difference {rel:.3g}" in title, title


def check_animation(frames: list[dict], states: np.ndarray, steps, points, trails, T: float, trail: int = 5) -> None:
    """Frame f shows agents ``points`` at step steps[f] and, for agents ``trails``, their last ``trail`` steps."""
    assert len(frames) == len(steps)
    n = states.shape[1] - 1
    for frame, k in zip(frames, steps, strict=True):
        np.testing.assert_array_equal(frame["points"], states[points, k, :3])
        assert len(frame["trails"]) == len(trails)
        for seg, i in zip(frame["trails"], trails, strict=True):
            np.testing.assert_array_equal(seg, states[i, max(0, k - trail) : k + 1, :3])
        assert f"t = {k * T / n:.2f}" in frame["title"], frame["title"]


# ---- the figures of a run directory (mfcx.report.write_figures) ----


def test_write_figures_primal_dual_run(tmp_path, drawn):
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

    states, a, dual = run_arrays(run)
    np.testing.assert_array_equal(dual["a"], a)
    figs = drawn.figures
    assert sorted(figs) == sorted(EXPECTED_PX)
    check_trajectories(figs["trajectories"], states, np.arange(AGENTS))
    check_criteria(figs["criteria"], read_rows(run / "history.csv"), tol=0.5)
    check_distances(figs["distances"], states, T=1.0)
    check_dual(figs["dual"], a, T=1.0)
    check_kernel(figs["kernel"], dual)
    every = np.arange(AGENTS)  # 6 agents: all drawn as points (<= 2,000) and with trails (<= 60)
    check_animation(drawn.frames, states, np.arange(N_STEPS + 1), every, every, T=1.0)


def test_write_figures_coupled_and_reuse_runs(tmp_path, drawn):
    from mfcx.report import write_figures

    for name, agents in (("coupled", AGENTS), ("reuse", 5)):
        drawn.figures.clear()
        run = copy_run(name, tmp_path)
        write_figures(run, formats=("png",), animation=False)
        for stem, px in EXPECTED_PX.items():
            check_png(run / "figures" / f"{stem}.png", px)
        assert not (run / "figures" / "animation.gif").exists()
        states, a, dual = run_arrays(run)
        assert states.shape == (agents, N_STEPS + 1, 12)
        np.testing.assert_array_equal(dual["a"], a)
        figs = drawn.figures
        check_trajectories(figs["trajectories"], states, np.arange(agents))
        rows = read_rows(run / "history.csv")
        assert ("grad_norm" in rows[0]) == (name == "coupled")
        check_criteria(figs["criteria"], rows, tol=0.5)
        check_distances(figs["distances"], states, T=1.0)
        check_dual(figs["dual"], dual["a"], T=1.0)
        check_kernel(figs["kernel"], dual)
        assert f"{agents}" in figs["trajectories"]._suptitle.get_text()
    assert "reuse" in figs["trajectories"]._suptitle.get_text()


def test_figures_without_dual_file(tmp_path, drawn):
    """A run stopped by a numerical fault keeps no dual.npz: every figure but the kernel's is still drawn, the
    dual one from solution.npz's a."""
    from mfcx.report import write_figures

    run = copy_run("pd", tmp_path)
    (run / "dual.npz").unlink()
    write_figures(run, formats=("png",), animation=False)
    for stem in ("trajectories", "criteria", "distances", "dual"):
        check_png(run / "figures" / f"{stem}.png", EXPECTED_PX[stem])
    assert not (run / "figures" / "kernel.png").exists() and "kernel" not in drawn.figures
    states, a, _ = run_arrays(run)
    check_dual(drawn.figures["dual"], a, T=1.0)
    check_trajectories(drawn.figures["trajectories"], states, np.arange(AGENTS))


def test_pdf_format_and_bad_format(tmp_path):
    from mfcx._run_files import load_solution

    states = load_solution(toy_runs()["pd"] / "solution.npz")[0]["states"]
    out = plots.save_all(plots.trajectories(states, (0, 0, 7)), tmp_path, "t", ("pdf",))
    assert out[0].read_bytes().startswith(b"%PDF") and out[0].stat().st_size > 2000
    with pytest.raises(ValueError, match="formats"):
        plots.save_all(plots.dual_heatmap(np.ones((3, 2))), tmp_path, "d", ("jpeg",))


# ---- the figure functions (arrays in, figure out) ----


def test_trajectory_subsample_is_documented_and_boxes_drawn(tmp_path):
    """Beyond max_agents the fixed subsample (numpy default_rng(0), sorted) is drawn and the title says so;
    obstacle boxes are drawn in every view."""
    from mfcx._costs import paper_obstacles

    states, _, _ = run_arrays(toy_runs()["pd"])
    boxes = [(ob.lower, ob.upper) for ob in paper_obstacles()]
    fig = plots.trajectories(states, (0, 0, 7), boxes, max_agents=4, title="toy")
    assert "4 of 6 agents drawn" in fig._suptitle.get_text()
    check_trajectories(fig, states, np.sort(np.random.default_rng(0).choice(AGENTS, 4, replace=False)), boxes)
    check_png(plots.save(fig, tmp_path / "sub.png"), EXPECTED_PX["trajectories"])
    full = plots.trajectories(states, (0, 0, 7))
    assert "drawn" not in full._suptitle.get_text()
    check_trajectories(full, states, np.arange(AGENTS))
    plots.save(full, tmp_path / "full.png")


def test_gradient_vs_time_coupled_and_primal_dual_on_one_axis(tmp_path):
    from mfcx.report import read_history

    runs = toy_runs()
    curves = {name: read_history(runs[name] / "history.csv") for name in ("pd", "coupled")}
    fig = plots.gradient_vs_time(curves, 0.5, title="toy")
    assert len(fig.axes) == 1
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    assert set(lines) == {"pd", "coupled", "ε = 0.5"}  # two methods + epsilon
    for name, key in (("pd", "mfc_grad_norm"), ("coupled", "grad_norm")):  # each method's gradient of J_r
        rows = read_rows(runs[name] / "history.csv")
        np.testing.assert_array_equal(lines[name].get_xdata(), column(rows, "wall_time_s"))
        np.testing.assert_array_equal(lines[name].get_ydata(), column(rows, key))
    check_png(plots.save(fig, tmp_path / "g.png"), (660, 440))


def test_animation_frames_subsample_and_mp4_message(tmp_path, drawn, monkeypatch):
    """At most max_frames steps (first and last kept), max_points points (default_rng(0)) and max_trails
    trails (default_rng(1)); without ffmpeg on the PATH no MP4 and a note (the MP4 branch: test_commands)."""
    from mfcx.animation import animate, frame_steps

    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))  # no ffmpeg to be found
    states, _, _ = run_arrays(toy_runs()["pd"])
    res = animate(states, tmp_path / "a.gif", target=(0, 0, 7), max_frames=5, max_points=3, max_trails=2, dpi=40)
    assert res.frames == 5 and gif_frames(res.gif) == (5, (200, 200))
    assert res.mp4 is None and "ffmpeg is not available" in res.message and not (tmp_path / "a.mp4").exists()
    points = np.sort(np.random.default_rng(0).choice(AGENTS, 3, replace=False))
    trails = np.sort(np.random.default_rng(1).choice(AGENTS, 2, replace=False))
    check_animation(drawn.frames, states, [0, 2, 4, 6, 8], points, trails, T=1.0)
    assert list(frame_steps(51)) == list(range(51)) and len(frame_steps(101)) == 51
    assert frame_steps(101)[0] == 0 and frame_steps(101)[-1] == 100
    np.testing.assert_array_equal(frame_steps(101), np.arange(0, 101, 2))


def test_timing_figure_from_the_experiment(tmp_path, drawn):
    """Paper Fig. 2 as the interaction-timing experiment writes it (tiny sizes, in-process): the figure's lines
    are the rows of its timing.json."""
    from mfcx._experiments import run_interaction_timing

    run_interaction_timing(tmp_path / "timing", sizes=(20, 60))
    check_png(tmp_path / "timing" / "timing.png", (605, 440))
    check_svg(tmp_path / "timing" / "timing.svg")
    rows = json.loads((tmp_path / "timing" / "timing.json").read_text())["rows"]
    lines = {line.get_label(): line for line in drawn.figures["timing"].axes[0].lines}
    for label, key in (("exact O(N²)", "exact_s"), ("expansion O(N r)", "expanded_s")):
        np.testing.assert_array_equal(lines[label].get_xdata(), [20, 60])
        np.testing.assert_array_equal(lines[label].get_ydata(), [r[key] for r in rows])


def test_reuse_figures_from_real_estimates(tmp_path):
    """Paper Fig. 6, 8: the same fresh agents solved primal-only with two real a* (the toy primal-dual run's and
    the toy coupled run's), as the reuse experiment draws them (``run_reuse`` itself: test_experiments)."""
    from mfcx._run_files import load_solution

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
    fig = plots.reuse_summary(list(trajs), rel_traj, rel_a)
    for ax, ys in zip(fig.axes, (rel_traj, rel_a), strict=True):
        np.testing.assert_array_equal(ax.lines[0].get_xydata(), np.column_stack([[6, 60], ys]))
    check_png(plots.save(fig, tmp_path / "reuse.png"), (1100, 440))
    fig = plots.reuse_trajectories(trajs, (0, 0, 7), max_agents=3)
    idx = np.sort(np.random.default_rng(0).choice(len(x0), 3, replace=False))  # the same agents in every panel
    assert "3 of 5 agents drawn" in fig._suptitle.get_text()
    for ax, n in zip(fig.axes, trajs, strict=True):
        lines, final = ax.collections
        pos = trajs[n][idx][:, :, [0, 2]]  # side view x-z
        np.testing.assert_array_equal(np.asarray(lines.get_segments()), pos)
        np.testing.assert_array_equal(final.get_offsets(), pos[:, -1])
        assert ax.get_title() == f"a* from N = {n}"
    out = plots.save_all(fig, tmp_path, "reuse-traj")
    check_png(out[0], (825, 396))  # (3.5 * 2 + 0.5) x 3.6 inches
    check_svg(out[1])


def test_numerics_never_import_plotting():
    import subprocess
    import sys

    code = (
        "import sys, mfcx, mfcx._pipeline, mfcx._experiments, mfcx.cli; "
        "bad = [m for m in ('matplotlib', 'mfcx.plots', 'mfcx.animation', 'mfcx.report') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
