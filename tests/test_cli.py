"""The command line end to end: every preset at toy size, reuse, and refusals (exit 2, one line)."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from helpers import TOY, mfcx


def assert_usage_error(res: subprocess.CompletedProcess, *fragments: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    for f in fragments:
        assert f in lines[0], lines[0]


@pytest.fixture(scope="module")
def quad_run(toy_quad_run) -> Path:
    return toy_quad_run


def test_solve_writes_its_figures_and_log_by_default(quad_run):
    figures = sorted(p.name for p in (quad_run / "figures").iterdir())
    assert any(n.startswith("trajectories") and n.endswith(".png") for n in figures), figures
    assert any(n.endswith(".svg") for n in figures), figures
    log = (quad_run / "log.txt").read_text().splitlines()
    assert len([ln for ln in log if " iter " in ln]) == 2  # one line per outer iteration (TOY: 2)


def test_presets_lists_both():
    res = mfcx("presets", "--keys")
    assert res.returncode == 0
    assert "quadrotor" in res.stdout and "double-integrator" in res.stdout and "solver.gamma" in res.stdout


@pytest.mark.parametrize("preset", ["quadrotor", "double-integrator"])
def test_solve_every_preset_writes_a_run(tmp_path, preset):
    out = tmp_path / preset
    res = mfcx("solve", preset, "--agents", "6", "--out", str(out), "--quiet", "--no-plots", *TOY)
    assert res.returncode == 0, res.stderr
    for name in ("config.toml", "meta.json", "summary.json", "history.csv", "solution.npz", "dual.npz"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "converged",
        "outer_iterations",
        "primal_grad_norm",
        "dual_residual",
        "mfc_grad_norm",
        "worst_agent_grad_norm",
        "objective_Jr",
        "objective_J_exact",
        "wall_time_s",
        "compile_time_s",
        "agents",
        "mean_final_distance",
        "max_final_distance",
        "fraction_within_0_5",
        "min_pair_distance",
        "kernel_rel_error",
    ):
        assert key in summary, key
    assert summary["agents"] == 6 and summary["outer_iterations"] == 2
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 0 and "jax" in meta["versions"] and len(meta["fingerprint"]) == 64
    assert len((out / "history.csv").read_text().strip().splitlines()) == 3
    assert not (out / "figures").exists()  # --no-plots
    assert summary["stopped"] == "max_outer" and 0 <= summary["unconverged_agents"] <= 6


def test_reuse_solves_fresh_agents(tmp_path, quad_run):
    out = tmp_path / "reuse"
    res = mfcx("reuse", str(quad_run), "--agents", "6", "--seed", "3", "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"] == 6
    with (
        np.load(out / "dual.npz", allow_pickle=False) as new,
        np.load(quad_run / "dual.npz", allow_pickle=False) as old,
    ):
        np.testing.assert_array_equal(new["a"], old["a"])  # a is reused, not re-estimated


def test_reuse_refuses_another_problem(tmp_path, quad_run):
    other = tmp_path / "other"
    shutil.copytree(quad_run, other)
    cfg = (other / "config.toml").read_text().replace("alpha3 = 2000.0", "alpha3 = 2500.0")
    assert "2500.0" in cfg
    (other / "config.toml").write_text(cfg)
    res = mfcx("reuse", str(other), "--agents", "4", "--out", str(tmp_path / "x"))
    assert_usage_error(res, "another problem")
    assert not (tmp_path / "x").exists()


def test_reuse_refuses_other_grid(tmp_path, quad_run):
    other = tmp_path / "grid"
    shutil.copytree(quad_run, other)
    (other / "config.toml").write_text((other / "config.toml").read_text().replace("n = 8\n", "n = 9\n"))
    res = mfcx("reuse", str(other), "--agents", "4", "--out", str(tmp_path / "y"))
    assert_usage_error(res)
    assert not (tmp_path / "y").exists()


@pytest.mark.parametrize(
    "corrupt",
    ["truncate", "garbage", "missing"],
)
def test_reuse_refuses_damaged_dual(tmp_path, quad_run, corrupt):
    run = tmp_path / "damaged"
    shutil.copytree(quad_run, run)
    data = (run / "dual.npz").read_bytes()
    if corrupt == "truncate":
        (run / "dual.npz").write_bytes(data[: len(data) // 2])
    elif corrupt == "garbage":
        (run / "dual.npz").write_bytes(b"not a zip file at all" * 10)
    else:
        (run / "dual.npz").unlink()
    res = mfcx("reuse", str(run), "--agents", "4", "--out", str(tmp_path / "z"))
    assert_usage_error(res)
    assert not (tmp_path / "z").exists()


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["solve", "nope"], "unknown preset"),
        (["solve", "quadrotor", "--set", "solver.tol=-1"], "solver.tol"),
        (["solve", "quadrotor", "--set", "solver.unknown=1"], "solver.unknown"),
        (["solve", "quadrotor", "--set", "problem.agents=2.5"], "problem.agents"),
        (["solve", "quadrotor", "--set", "kernel.alpha1=nan"], "kernel.alpha1"),
        (["solve", "quadrotor", "--set", "problem.target=[0, 0, 7]"], "problem.target"),
        (["solve", "quadrotor", "--set", 'features.type="splines"'], "features.type"),
        (["solve", "quadrotor", "--agents", "0"], "agents"),
        (["solve", "quadrotor", "--agents", "x"], "--agents"),
        (["reuse", "/nonexistent/run", "--agents", "3"], "/nonexistent/run"),
        (["experiment", "nope"], "experiment"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, args, fragment):
    out = tmp_path / "never"
    res = mfcx(*args, "--out", str(out)) if args[0] in ("solve", "reuse", "experiment") else mfcx(*args)
    assert_usage_error(res, fragment)
    assert not out.exists()


def test_out_dir_holding_a_run_is_refused_unless_forced(quad_run, tmp_path):
    res = mfcx("solve", "quadrotor", "--agents", "6", "--out", str(quad_run), *TOY)
    assert_usage_error(res, "already holds a run")
    out = tmp_path / "again"
    base = ["solve", "quadrotor", "--agents", "6", "--out", str(out), "--quiet", "--no-plots", "--no-exact", *TOY]
    assert mfcx(*base).returncode == 0
    assert_usage_error(mfcx(*base, "--seed", "4"), "already holds a run")
    assert mfcx(*base, "--seed", "4", "--force").returncode == 0
    assert json.loads((out / "meta.json").read_text())["seed"] == 4


def test_config_file_with_preset_base(tmp_path):
    cfg = tmp_path / "my.toml"
    cfg.write_text(
        'preset = "double-integrator"\nname = "mine"\n[problem]\nagents = 6\nn = 8\n[solver]\nmax_outer = 2\niterations = 3\ngd_iterations = 2\n'
    )
    out = tmp_path / "mine"
    res = mfcx("solve", str(cfg), "--out", str(out), "--quiet", "--no-plots")
    assert res.returncode == 0, res.stderr
    assert 'dynamics = "double-integrator"' in (out / "config.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text("[problem]\nagents = -3\n")
    assert_usage_error(mfcx("solve", str(bad), "--out", str(tmp_path / "b")), "problem.agents")
    broken = tmp_path / "broken.toml"
    broken.write_text("[problem\n")
    assert_usage_error(mfcx("solve", str(broken), "--out", str(tmp_path / "c")), "not valid TOML")
