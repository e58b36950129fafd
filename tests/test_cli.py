"""The command line end to end: every preset at toy size, reuse, and refusals (exit 2, one line).

Solves run as real subprocesses (as a user runs them); refusals run ``mfcx.cli.main`` in this process (a
subprocess costs a JAX start-up for one line of output), with one real subprocess refusal as a canary.
"""

import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path
from unittest import mock

import jax
import numpy as np
import pytest

from helpers import TOY, JaxReached, assert_one_line_refusal, cli_in_process, mfcx
from mfcx import cli
from mfcx._presets import PRESETS


def assert_usage_error(res: subprocess.CompletedProcess, *fragments: str) -> None:
    assert_one_line_refusal(res.returncode, res.stderr, *fragments)


def assert_refused_in_process(argv: list[str], *fragments: str, jax_mode: str = "refuse") -> str:
    """``mfcx ARGV`` in this process: exit 2, one line with every fragment, nothing on stdout.

    ``jax_mode="refuse"``: refused before JAX is configured; ``"allow"``: a refusal that needs the problem built
    (the fingerprint of a reused run) comes after, and the run is still never solved."""
    rc, err, out = cli_in_process(argv, jax=jax_mode)
    line = assert_one_line_refusal(rc, err, *fragments)
    assert out == "", out
    assert jax.config.jax_enable_x64, "the process's float64 setting was changed"
    return line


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
    rc, err, out = cli_in_process(["presets", "--keys"])
    assert rc == 0 and err == "", err
    assert "quadrotor" in out and "double-integrator" in out and "solver.proximal.gamma" in out
    # every key is described: by the comment on its field's line in mfcx/_config.py, or the comment block above it
    from mfcx._config import config_keys

    keys = config_keys()
    assert [k for k, text in keys if not text] == []
    for key, text in keys:
        assert f"  {key}" in out and text in out, key
    described = dict(keys)
    assert described["expansion.tol"].startswith("target for the worst time step's relative interaction error")
    assert described["expansion.refinements"] == "refits at most per solve"  # on its line


@pytest.mark.parametrize("preset", ["quadrotor", "double-integrator"])
def test_solve_every_preset_writes_a_run(tmp_path, preset, quad_run):
    if preset == "quadrotor":  # the session's toy run is this very command (with figures): not solved twice
        out = quad_run
    else:
        out = tmp_path / preset
        res = mfcx("solve", preset, "--agents", "6", "--out", str(out), "--quiet", "--no-plots", *TOY)
        assert res.returncode == 0, res.stderr
        assert not (out / "figures").exists()  # --no-plots
        # out of outer iterations: one line saying what is above tol, how to go on, and, with the paper's box-gated
        # obstacles, why the gradient criteria may never be met
        said = [line for line in res.stderr.splitlines() if line.startswith("mfcx: not converged in 2 outer")]
        assert len(said) == 1, res.stderr
        assert f"continue with: mfcx solve --resume {out} --set solver.max_outer=4" in said[0]
        assert "primal_grad_norm" in said[0] and "box-gated obstacles" in said[0]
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
    assert summary["stopped"] == "max_outer" and 0 <= summary["unconverged_agents"] <= 6


def test_reuse_solves_fresh_agents(tmp_path, quad_run):
    """A reuse with the run's a, with solver settings of its own (``--set solver.*``: here iLQR for one pass,
    where the run had L-BFGS for 2), from the problem's start controls (``--start initial``; the default fitted
    start: tests/test_warm.py)."""
    out = tmp_path / "reuse"
    sets = ["--set", 'solver.primal="ilqr"', "--set", "solver.ilqr.iterations=2", "--set", "solver.max_outer=1"]
    res = mfcx(
        "reuse",
        str(quad_run),
        "--agents",
        "6",
        "--seed",
        "3",
        *sets,
        "--start",
        "initial",
        "--out",
        str(out),
        "--quiet",
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"] == 6 and summary["primal_solver"] == "ILQR"
    assert summary["start"] == {"kind": "initial"} and not (out / "start.npz").exists()
    # one pass does not meet the per-agent rule: the one line says so, and how to give a reuse more passes (its
    # resume takes no --set)
    said = [line for line in res.stderr.splitlines() if line.startswith("mfcx: not converged in 1 outer")]
    assert summary["stopped"] == "max_outer" and len(said) == 1, res.stderr
    assert "agents' own gradient norms above tol 0.5" in said[0] and "reuse with --set solver.max_outer=2" in said[0]
    stored = (out / "config.toml").read_text()
    assert (
        'primal = "ilqr"' in stored
        and "max_outer = 1\n" in stored
        and 'primal = "auto"' in (quad_run / "config.toml").read_text()
    )
    assert len((out / "history.csv").read_text().strip().splitlines()) == 2  # the header and the one pass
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
    assert_refused_in_process(
        ["reuse", str(other), "--agents", "4", "--out", str(tmp_path / "x")], "another problem", jax_mode="allow"
    )
    assert not (tmp_path / "x").exists()


def test_reuse_refuses_other_grid(tmp_path, quad_run):
    other = tmp_path / "grid"
    shutil.copytree(quad_run, other)
    (other / "config.toml").write_text((other / "config.toml").read_text().replace("n = 8\n", "n = 9\n"))
    assert_refused_in_process(
        ["reuse", str(other), "--agents", "4", "--out", str(tmp_path / "y")], "another problem", jax_mode="allow"
    )
    assert not (tmp_path / "y").exists()


@pytest.mark.parametrize(
    "item,fragment",
    [
        ("problem.n=9", "--set problem.n: a reuse may change only solver.* and backend.* keys"),
        ("kernel.alpha1=1", "--set kernel.alpha1: a reuse may change only"),
        ("solver.tol=-1", "solver.tol"),
    ],
)
def test_reuse_refuses_a_set_of_the_problem_or_a_bad_value(tmp_path, quad_run, item, fragment):
    assert_refused_in_process(
        ["reuse", str(quad_run), "--agents", "4", "--set", item, "--out", str(tmp_path / "s")], fragment
    )
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    "corrupt,fragment",
    [("truncate", "corrupted or truncated"), ("garbage", "not a zip file"), ("missing", "(no dual.npz)")],
)
def test_reuse_refuses_damaged_dual(tmp_path, quad_run, corrupt, fragment):
    run = tmp_path / "damaged"
    shutil.copytree(quad_run, run, ignore=shutil.ignore_patterns("figures"))
    data = (run / "dual.npz").read_bytes()
    if corrupt == "truncate":
        (run / "dual.npz").write_bytes(data[: len(data) // 2])
    elif corrupt == "garbage":
        (run / "dual.npz").write_bytes(b"not a zip file at all" * 10)
    else:
        (run / "dual.npz").unlink()
    assert_refused_in_process(["reuse", str(run), "--agents", "4", "--out", str(tmp_path / "z")], fragment)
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
    assert_refused_in_process(
        [*args, "--out", str(out)] if args[0] in ("solve", "reuse", "experiment") else args, fragment
    )
    assert not out.exists()


def test_bad_input_real_subprocess_canary(tmp_path):
    """The same refusal from a real ``python -m mfcx.cli``: exit status 2, one line, no traceback, no output."""
    out = tmp_path / "never"
    res = mfcx("solve", "quadrotor", "--set", "solver.tol=-1", "--out", str(out))
    assert_usage_error(res, "solver.tol: expected a finite number > 0")
    assert res.stdout == "" and not out.exists()


def test_out_dir_holding_a_run_is_refused_unless_forced(quad_run, tmp_path):
    assert_refused_in_process(
        ["solve", "quadrotor", "--agents", "6", "--out", str(quad_run), *TOY], "already holds a run"
    )
    out = tmp_path / "again"
    shutil.copytree(quad_run, out)  # a run already there (the session's, with its figures)
    base = ["solve", "quadrotor", "--agents", "6", "--out", str(out), "--quiet", "--no-plots", "--no-exact", *TOY]
    assert_refused_in_process([*base, "--seed", "4"], "already holds a run")
    assert json.loads((out / "meta.json").read_text())["seed"] == 0  # untouched by the refusal
    res = mfcx(*base, "--seed", "4", "--force")
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "meta.json").read_text())["seed"] == 4
    assert not (out / "figures").exists()  # the old run replaced as a whole (and --no-plots drew none)


def test_config_file_with_preset_base(tmp_path):
    cfg = tmp_path / "my.toml"
    cfg.write_text(
        'preset = "double-integrator"\nname = "mine"\n[problem]\nagents = 6\nn = 8\n[solver]\nmax_outer = 2\n[solver.lbfgs]\niterations = 3\ngd_iterations = 2\n'
    )
    # accepted, resolved onto the preset (in this process, stopped where JAX would start: the same solve from a
    # preset is test_solve_every_preset_writes_a_run[double-integrator])
    out = tmp_path / "mine"
    resolved = []
    check = cli._check_features_file
    with mock.patch.object(cli, "_check_features_file", side_effect=lambda c: (resolved.append(c), check(c))):
        rc, err, stdout = cli_in_process(["solve", str(cfg), "--out", str(out), "--quiet", "--no-plots"], jax="accept")
    assert isinstance(rc, JaxReached) and err == "" and stdout == "", (rc, err)
    di = PRESETS["double-integrator"]
    assert resolved == [
        replace(
            di,
            name="mine",
            problem=replace(di.problem, agents=6, n=8),
            solver=replace(di.solver, max_outer=2, lbfgs=replace(di.solver.lbfgs, iterations=3, gd_iterations=2)),
        )
    ]
    assert 'dynamics = "double-integrator"' in resolved[0].to_toml() and not out.exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("[problem]\nagents = -3\n")
    assert_refused_in_process(["solve", str(bad), "--out", str(tmp_path / "b")], "problem.agents")
    broken = tmp_path / "broken.toml"
    broken.write_text("[problem\n")
    assert_refused_in_process(["solve", str(broken), "--out", str(tmp_path / "c")], "not valid TOML")
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_the_out_of_budget_line_names_the_criteria_its_solver_misses(capsys, tmp_path):
    """The line reads the solver's own stop rule (``PrimalDual.criteria`` and ``thresholds``): with a relative
    tolerance a criterion above ``tol`` but below ``tol + rtol * scale`` is met and not named; under a reuse's
    agents' rule the averaged primal criterion is not one of its criteria and is not named either."""
    from types import SimpleNamespace

    from mfcx._config import apply_overrides
    from mfcx._pipeline import solver_for
    from mfcx._presets import PRESETS
    from mfcx.cli._solve import _say_unconverged

    cfg = apply_overrides(PRESETS["quadrotor"], ["solver.rtol=0.1"])
    first = {"primal_grad_norm": 100.0, "mfc_grad_norm": 100.0, "dual_residual": 50.0}
    sol = SimpleNamespace(history=[first], a=np.full((cfg.problem.n, 2), 3.0), stop_reason="max_outer")  # |a| 3 sqrt 2
    # thresholds: 0.5 + 0.1 * 100 = 10.5 for both gradients, 0.5 + 0.1 * 4.24 = 0.92 for the dual residual
    summary = {"primal_grad_norm": 9.0, "mfc_grad_norm": 11.0, "dual_residual": 0.9, "unconverged_agents": 0}
    summary |= {"agents": 6, "outer_iterations": 7}
    _say_unconverged(cfg, solver_for(cfg), sol, summary, tmp_path, "solve")
    line = capsys.readouterr().err.strip()
    assert line.startswith("mfcx: not converged in 7 outer iterations (mfc_grad_norm above tol 0.5 + rtol 0.1"), line
    assert "primal_grad_norm" not in line and "dual_residual" not in line
    reuse = SimpleNamespace(history=[first], a=sol.a, stop_reason="max_outer")
    _say_unconverged(cfg, solver_for(cfg, reuse=True), reuse, summary | {"unconverged_agents": 3}, tmp_path, "reuse")
    line = capsys.readouterr().err.strip()
    assert "(3 agents' own gradient norms above tol" in line, line
    assert "primal_grad_norm" not in line and "mfc_grad_norm" not in line, line
    # a stalled reuse: what stopped it, and that more passes are not the remedy
    stalled = SimpleNamespace(history=[first], a=sol.a, stop_reason="stalled")
    _say_unconverged(cfg, solver_for(cfg, reuse=True), stalled, summary | {"unconverged_agents": 3}, tmp_path, "reuse")
    line = capsys.readouterr().err.strip()
    assert line.startswith("mfcx: stalled after 7 passes, not converged (3 agents' own gradient norms above"), line
    assert "its last 10 passes lowered neither" in line and "--set solver.stall=0" in line, line
    assert "max_outer" not in line, line
