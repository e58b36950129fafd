"""The commands that turn results into files, each checked against the data: ``mfcx animate`` (GIF; the MP4
through ffmpeg, here a fake one on the PATH that records what it is given), ``mfcx coupled`` (its summary against
``mfcx.coupled_objective`` recomputed in float64 on its solution.npz), ``mfcx fit-kernel`` (the reported
validation MSE against a numpy evaluation of the written features.npz on fresh pairs) and ``mfcx
interaction-timing`` (the exact interaction against a plain numpy sum). In-process (``mfcx.cli.main``) where the
test is not about the process; such a command sets the run's precision (float32), which the fixture ``cli``
puts back to the session's float64 afterwards."""

import itertools
import json
import os
import shutil
import stat
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image, ImageSequence
from scipy.spatial.distance import cdist

import mfcx
from helpers import TOY
from helpers import mfcx as mfcx_process
from mfcx._run_files import load_solution
from mfcx.cli import main
from test_metrics import check_summary_against_solution, read_csv

FRAME_PX = (400, 400)  # animation figure: 5 x 5 inches at 80 dpi


@pytest.fixture
def cli(capsys):
    """``mfcx.cli.main`` in-process: returns (exit status, stdout lines, stderr); float64 is restored after it."""

    def run(*argv: str) -> tuple[int, list[str], str]:
        try:
            rc = main(list(argv))
        finally:
            jax.config.update("jax_enable_x64", True)
        cap = capsys.readouterr()
        return rc, cap.out.splitlines(), cap.err

    yield run
    jax.config.update("jax_enable_x64", True)


class FakeFFmpeg:
    """An executable ``ffmpeg`` first on the PATH: it records its arguments and the bytes piped to it (the raw
    frames), and writes its last argument (the output file)."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir()
        script = folder / "ffmpeg"
        script.write_text(
            f"#!{sys.executable}\n"
            "import json, os, sys\n"
            "here = os.path.dirname(os.path.abspath(__file__))\n"
            "data = sys.stdin.buffer.read()\n"
            "open(os.path.join(here, 'frames.raw'), 'wb').write(data)\n"
            "with open(os.path.join(here, 'calls.jsonl'), 'a') as fh:\n"
            "    fh.write(json.dumps({'argv': sys.argv[1:], 'stdin_bytes': len(data)}) + '\\n')\n"
            "open(sys.argv[-1], 'wb').write(b'fake mp4 from ' + str(len(data)).encode())\n"
        )
        script.chmod(script.stat().st_mode | stat.S_IXUSR)

    def calls(self) -> list[dict]:
        log = self.folder / "calls.jsonl"
        return [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []

    def frames(self, size: tuple[int, int]) -> np.ndarray:
        """The raw RGBA frames it was piped, as (frames, height, width, 3)."""
        raw = np.frombuffer((self.folder / "frames.raw").read_bytes(), np.uint8)
        return raw.reshape(-1, size[1], size[0], 4)[..., :3]


@pytest.fixture
def fake_ffmpeg(tmp_path, monkeypatch) -> FakeFFmpeg:
    fake = FakeFFmpeg(tmp_path / "fake-bin")
    monkeypatch.setenv("PATH", f"{fake.folder}{os.pathsep}{os.environ.get('PATH', '')}")
    return fake


def run_copy(src: Path, dest: Path) -> Path:
    """A copy of a run without its figures, report or viewer (a test draws its own)."""
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("figures", "report.*", "viewer.html"))
    return dest


def gif_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return np.stack([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]).astype(float)


def words(lines: list[str]) -> list[list[str]]:
    return [line.split() for line in lines]


# ---- mfcx animate ----


def test_animate_no_mp4_writes_the_gif_only(tmp_path, toy_quad_run, fake_ffmpeg, cli):
    run = run_copy(toy_quad_run, tmp_path / "run")
    rc, out, _ = cli("animate", str(run), "--no-mp4")
    gif = run / "figures" / "animation.gif"
    assert rc == 0 and words(out) == [["gif", str(gif), "(9", "frames)"]]
    assert fake_ffmpeg.calls() == []  # on the PATH, yet not asked
    frames = gif_rgb(gif)
    assert frames.shape == (9, FRAME_PX[1], FRAME_PX[0], 3)  # one frame per time step 0..8
    assert sorted(p.name for p in (run / "figures").iterdir()) == ["animation.gif"]


def test_animate_writes_the_mp4_through_ffmpeg(tmp_path, toy_quad_run, fake_ffmpeg, cli):
    """The MP4 branch: ffmpeg gets every frame as raw RGBA on stdin with their size and the frame rate, writes
    a temporary file beside the GIF, and the package renames it into place."""
    run = run_copy(toy_quad_run, tmp_path / "run")
    gif = tmp_path / "movie" / "swarm.gif"
    rc, out, _ = cli("animate", str(run), "--out", str(gif), "--fps", "7")
    mp4 = gif.with_suffix(".mp4")
    assert rc == 0 and words(out) == [["gif", str(gif), "(9", "frames)"], ["mp4", str(mp4)]]
    (call,) = fake_ffmpeg.calls()
    argv = call["argv"]

    def arg(flag: str) -> str:
        return argv[argv.index(flag) + 1]

    assert (arg("-f"), arg("-s"), arg("-pix_fmt"), arg("-framerate"), arg("-i")) == (
        "rawvideo",
        f"{FRAME_PX[0]}x{FRAME_PX[1]}",
        "rgba",
        "7",
        "pipe:",
    )
    assert argv[-2] == "-y"
    tmp_out = Path(argv[-1])
    assert tmp_out.parent == gif.parent and tmp_out.name.startswith(".swarm.") and tmp_out.suffix == ".mp4"
    assert call["stdin_bytes"] == 9 * FRAME_PX[0] * FRAME_PX[1] * 4  # 9 RGBA frames
    assert mp4.read_bytes() == f"fake mp4 from {call['stdin_bytes']}".encode()  # ffmpeg's file, renamed
    assert sorted(p.name for p in gif.parent.iterdir()) == ["swarm.gif", "swarm.mp4"]  # no temporary left

    # the frames piped to ffmpeg are the GIF's, in order: measured, each raw frame differs from its GIF frame
    # by at most 0.016 (mean over pixels and channels, of 255: the GIF's palette), and from any other by >= 0.13
    raw = fake_ffmpeg.frames(FRAME_PX).astype(float)
    frames = gif_rgb(gif)
    diff = np.abs(frames[:, None] - raw[None]).mean(axis=(2, 3, 4))  # (gif frame, raw frame)
    assert np.all(np.diag(diff) < 0.08), np.diag(diff)
    assert list(diff.argmin(axis=1)) == list(range(9)), diff


def test_animate_refusals(tmp_path, toy_quad_run, cli):
    rc, out, err = cli("animate", str(tmp_path / "missing"))
    assert rc == 2 and out == [] and "no such run directory" in err and len(err.splitlines()) == 1
    rc, out, err = cli("animate", str(toy_quad_run), "--out", str(tmp_path / "swarm.png"))
    assert rc == 2 and "expected a .gif path" in err and not list(tmp_path.iterdir())


# ---- mfcx coupled ----


def test_coupled_command_line(tmp_path, cli):
    """``mfcx coupled quadrotor --agents 4`` at toy size (float32): its summary against the objective, its
    gradient and the exact objective recomputed in float64 on its solution.npz, and the swarm metrics."""
    out = tmp_path / "coupled"
    rc, lines, _ = cli(
        "coupled", "quadrotor", "--agents", "4", "--max-iterations", "3", "--set", "problem.n=8",
        "--out", str(out), "--quiet", "--no-plots",
    )  # fmt: skip
    assert rc == 0 and words(lines)[-1] == ["run", "directory", str(out)]
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["form"], summary["agents"], summary["converged"], summary["stopped"]) == (
        "expanded",
        4,
        False,
        "max_iterations",
    )
    z = load_solution(out / "solution.npz")[0]
    assert z["theta"].shape == (4, 8, 4) and z["states"].shape == (4, 9, 12)
    _, problem, _, _ = mfcx.load_run(out)
    np.testing.assert_array_equal(z["x0"], problem.initial.sample(4, 0))  # the config's agents and seed

    J_r = jax.jit(jax.value_and_grad(lambda th: mfcx.coupled_objective(problem, z["x0"], th, "expanded")))
    value, grad = J_r(z["theta"])
    # float32 run against float64 here: measured 1.0e-7 (objective), 7.8e-8 (gradient), 9.3e-8 (exact J)
    np.testing.assert_allclose(summary["objective"], float(value), rtol=1e-6)
    np.testing.assert_allclose(summary["grad_norm"], float(np.linalg.norm(np.asarray(grad))), rtol=1e-6)
    J = float(mfcx.coupled_objective(problem, z["x0"], z["theta"], "exact"))
    np.testing.assert_allclose(summary["objective_J_exact"], J, rtol=1e-6)
    states = jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(z["x0"], z["theta"])
    np.testing.assert_allclose(z["states"], np.asarray(states), rtol=0, atol=1e-6 * np.abs(z["states"]).max())
    check_summary_against_solution(summary, z["states"])

    rows = read_csv(out / "history.csv")
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3] and list(rows[0]) == [
        "iteration",
        "objective",
        "grad_norm",
        "wall_time_s",
        "expansion_stage",
    ]
    # the error target (the default 0.05) is checked when L-BFGS converges: 3 iterations do not, so nothing was
    # refitted, and the error reported is the prior's along this solution
    assert {int(r["expansion_stage"]) for r in rows} == {0} and summary["expansion"]["refinements"] == 0
    assert summary["kernel_rel_error"] == pytest.approx(mfcx.expansion_error(problem, z["states"]), rel=1e-4)
    # each row is measured before its step: the first at the start controls (the preset's initial control, the
    # same for every agent and step), and the final value is below the last row's
    from mfcx._primal_dual import initial_controls

    theta0 = initial_controls(problem, 4)
    assert np.all(theta0 == theta0[0, 0])
    np.testing.assert_allclose(float(rows[0]["objective"]), float(J_r(theta0)[0]), rtol=1e-6)
    assert summary["objective"] < float(rows[-1]["objective"])
    assert len((out / "log.txt").read_text().splitlines()) == 3


# ---- mfcx fit-kernel, mfcx interaction-timing ----


def check_fit_report(out: Path, iterations: int, *, seed: int = 7) -> dict:
    """report.json of a kernel fit against features.npz evaluated here in numpy on the normalised Gaussian.

    Fresh pairs (uniform in the fit box, and local: y = x + N(0, I), clipped, as the report's) give MSEs within
    4% of the reported ones over seeds 0-5 (Monte Carlo, 20,000 pairs): rtol 0.15. On the fit's own held-out
    pairs the numpy MSEs equal the reported ones to 2e-8 relative (float32 fit): rtol 2e-7.
    """
    from mfcx._fit import FitConfig, validation_pairs

    report = json.loads((out / "report.json").read_text())
    with np.load(out / "features.npz", allow_pickle=False) as f:
        w1, b1, w2, b2 = (f[k].astype(np.float64) for k in ("w1", "b1", "w2", "b2"))
        meta = json.loads(str(f["__meta__"]))
    assert meta["report"]["validation_mse"] == report["validation_mse"] and meta["activation"] == "tanh"
    cfg = report["config"]
    assert cfg["iterations"] == iterations and w1.shape == (cfg["hidden"], 3) and w2.shape == (cfg["r"], cfg["hidden"])
    lo, hi = np.asarray(cfg["lower"]), np.asarray(cfg["upper"])

    def mse(x, y):
        def zeta(p):
            return np.tanh(p @ w1.T + b1) @ w2.T + b2

        K = np.exp(-np.sum((x - y) ** 2, axis=1) / 2)
        err = np.sum(zeta(x) * zeta(y), axis=1) - K
        return float(np.mean(err**2)), float(np.mean(err**2) / np.mean(K**2))

    print(f"fresh validation pairs: seed {seed}")
    rng = np.random.default_rng(seed)
    n = 20_000
    x, y = rng.uniform(lo, hi, (n, 3)), rng.uniform(lo, hi, (n, 3))
    y_local = np.clip(x + rng.standard_normal((n, 3)), lo, hi)
    uni, uni_rel = mse(x, y)
    loc, loc_rel = mse(x, y_local)
    np.testing.assert_allclose(report["validation_mse"], uni, rtol=0.15)
    np.testing.assert_allclose(report["validation_mse_local"], loc, rtol=0.15)
    np.testing.assert_allclose(report["validation_rel_mse"], uni_rel, rtol=0.15)
    np.testing.assert_allclose(report["validation_rel_mse_local"], loc_rel, rtol=0.15)

    fit = FitConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    vx, vy, n_local = validation_pairs(mfcx.GaussianKernel(sigma=1.0), fit)
    np.testing.assert_allclose(report["validation_mse"], mse(vx[n_local:], vy[n_local:])[0], rtol=2e-7)
    np.testing.assert_allclose(report["validation_mse_local"], mse(vx[:n_local], vy[:n_local])[0], rtol=2e-7)

    # better than predicting zero (relative MSE 1): measured after 200-300 iterations 0.62-0.64 on uniform
    # pairs, 0.18-0.21 on local pairs, where the interaction acts
    assert uni_rel < 0.8 and loc_rel < 0.42, (uni_rel, loc_rel)
    return report


def check_timing(path: Path, sizes: list[int]) -> None:
    """timing.json: one row per size; F_exact against a plain numpy O(N^2) sum over the same positions (the
    start cloud drawn from numpy's default_rng(0) in order of size), F_expanded against the preset's features (the
    Nystrom map, ``zeta(x) = W k(Z, x)``) evaluated in numpy, the derived columns recomputed from the row.
    Measured (float32 run, N = 100, 300): F_exact to 1.3e-7 relative: rtol 2e-6."""
    from mfcx._presets import PRESETS, build_problem

    timing = json.loads(path.read_text())
    rows = timing["rows"]
    assert [r["N"] for r in rows] == sizes
    features = build_problem(PRESETS["quadrotor"]).expansion.features
    Z, W = (np.asarray(x, dtype=np.float64) for x in (features.landmarks, features.W))
    alpha1 = 5e4  # the quadrotor preset's kernel weight (PROBLEMS.md)
    rng = np.random.default_rng(0)
    for r in rows:
        n = r["N"]
        p = rng.normal(size=(n, 3)) * np.sqrt(0.8) + np.array([0.0, -0.5, 0.0])
        F = alpha1 * np.exp(-cdist(p, p, "sqeuclidean") / 2).sum() / (2 * n * n)  # F = 1/(2N^2) sum_ij K
        np.testing.assert_allclose(r["F_exact"], F, rtol=2e-6)
        c = (alpha1 * np.exp(-cdist(p, Z, "sqeuclidean") / 2) @ W.T).mean(axis=0)  # K_r = I
        np.testing.assert_allclose(r["F_expanded"], 0.5 * c @ c, rtol=2e-6)
        assert r["rel_error"] == pytest.approx(abs(r["F_expanded"] - r["F_exact"]) / abs(r["F_exact"]), rel=1e-12)
        assert r["ratio"] == pytest.approx(r["exact_s"] / r["expanded_s"], rel=1e-12)
    for key in ("exact_s", "expanded_s"):
        want = [np.log(b[key] / a[key]) / np.log(b["N"] / a["N"]) for a, b in itertools.pairwise(rows)]
        np.testing.assert_allclose(timing[f"exponents_{key.removesuffix('_s')}"], want, rtol=1e-12)


def test_fit_kernel_and_interaction_timing_commands(tmp_path, cli):
    out = tmp_path / "fit"
    rc, lines, _ = cli("fit-kernel", "--iterations", "300", "--out", str(out), "--quiet", "--no-plots")
    assert rc == 0
    report = check_fit_report(out, 300)
    printed = dict(line.split(maxsplit=1) for line in lines)
    assert float(printed["validation_mse"]) == pytest.approx(report["validation_mse"], rel=1e-3)  # 4 digits
    assert "fit iteration    300  loss" in (out / "log.txt").read_text()
    assert json.loads((out / "meta.json").read_text())["seed"] == 0
    assert not (out / "kernel.png").exists()  # --no-plots

    # a solve with the fitted weights (a process, as a user runs it) carries exactly those weights in dual.npz
    res = mfcx_process(
        "solve", "quadrotor", "--no-plots", "--agents", "6", "--set", 'features.type="neural"',
        "--set", f'features.file="{out / "features.npz"}"',
        "--out", str(tmp_path / "s"), "--quiet", *TOY,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    with (
        np.load(tmp_path / "s" / "dual.npz", allow_pickle=False) as dual,
        np.load(out / "features.npz", allow_pickle=False) as feats,
    ):
        for k in ("w1", "b1", "w2", "b2"):
            np.testing.assert_array_equal(dual[f"features.{k}"], feats[k].astype(np.float64), err_msg=k)
        assert json.loads(str(dual["__meta__"]))["features"]["scale"] == pytest.approx(np.sqrt(5e4), rel=1e-12)

    rc, lines, _ = cli("interaction-timing", "--sizes", "50,200", "--out", str(tmp_path / "t"), "--no-plots")
    assert rc == 0
    check_timing(tmp_path / "t" / "timing.json", [50, 200])
    head = next(i for i, line in enumerate(lines) if line.split()[:1] == ["N"])
    table = [line.split() for line in lines[head + 1 : head + 3]]
    rows = json.loads((tmp_path / "t" / "timing.json").read_text())["rows"]
    assert [int(t[0]) for t in table] == [50, 200]
    assert [float(t[4]) for t in table] == pytest.approx([r["rel_error"] for r in rows], rel=1e-2)  # 3 digits
