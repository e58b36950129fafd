"""``--x0 FILE.npz``: given initial states for solve, coupled and reuse, checked like every array file (issue 13,
item 5). The truth: the solution.npz of each run holds exactly the states of the file (two solvers compared on
the same agents); bad files are refused in one line before JAX starts."""

import json
import pickle
import tomllib

import numpy as np
import pytest

from helpers import TOY, assert_one_line_refusal, cli_in_process, mfcx
from mfcx._run_files import load_solution


@pytest.fixture(scope="module")
def toy_x0(toy_quad_run):
    arrays, _ = load_solution(toy_quad_run / "solution.npz")
    return arrays["x0"]


def test_coupled_takes_the_agents_of_a_solve(tmp_path, toy_quad_run, toy_x0):
    """The coupled baseline on the very agents of a primal-dual run: its solution.npz as --x0."""
    out = tmp_path / "coupled"
    res = mfcx(
        "coupled", "quadrotor", "--x0", str(toy_quad_run / "solution.npz"), "--max-iterations", "2",
        "--out", str(out), "--quiet", "--no-plots", "--set", "problem.n=8",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    arrays, _ = load_solution(out / "solution.npz")
    np.testing.assert_array_equal(arrays["x0"], toy_x0)
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert cfg["problem"]["x0_file"] == str((toy_quad_run / "solution.npz").resolve())
    assert cfg["problem"]["agents"] == toy_x0.shape[0]
    assert json.loads((out / "summary.json").read_text())["pairs"] == "all"


def test_solve_and_reuse_take_a_plain_npz_and_agents_takes_the_first_n(tmp_path, toy_quad_run, toy_x0):
    states = toy_x0 + np.random.default_rng(0).normal(scale=0.1, size=toy_x0.shape)  # seed 0: other agents
    np.savez(tmp_path / "x0.npz", x0=states)
    out = tmp_path / "solve"
    res = mfcx("solve", "quadrotor", "--x0", str(tmp_path / "x0.npz"), "--agents", "4", "--out", str(out),
               "--quiet", "--no-plots", "--no-exact", *TOY)  # fmt: skip
    assert res.returncode == 0, res.stderr
    np.testing.assert_array_equal(load_solution(out / "solution.npz")[0]["x0"], states[:4])
    # the run's own config.toml reruns it on the same agents, from any folder
    again = tmp_path / "again"
    res = mfcx("solve", str(out / "config.toml"), "--out", str(again), "--quiet", "--no-plots", "--no-exact",
               cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    np.testing.assert_array_equal(load_solution(again / "solution.npz")[0]["theta"],
                                  load_solution(out / "solution.npz")[0]["theta"])  # fmt: skip
    # reuse of the toy run's a on the given agents
    reuse = tmp_path / "reuse"
    res = mfcx("reuse", str(toy_quad_run), "--x0", str(tmp_path / "x0.npz"), "--out", str(reuse), "--quiet",
               "--no-plots", "--no-exact")  # fmt: skip
    assert res.returncode == 0, res.stderr
    np.testing.assert_array_equal(load_solution(reuse / "solution.npz")[0]["x0"], states)


def _bad_files(tmp_path):
    good = np.zeros((3, 12))
    cases = {}
    np.savez(tmp_path / "wrong-d.npz", x0=np.zeros((3, 6)))
    cases["wrong-d"] = (tmp_path / "wrong-d.npz", "expected shape (N, 12)")
    np.savez(tmp_path / "nan.npz", x0=np.where(np.eye(3, 12) > 0, np.nan, good))
    cases["nan"] = (tmp_path / "nan.npz", "non-finite")
    np.savez(tmp_path / "other-name.npz", states=good)
    cases["other-name"] = (tmp_path / "other-name.npz", "expected an array named x0")
    np.savez(tmp_path / "pickled.npz", x0=np.array([{"a": 1}], dtype=object))
    cases["pickled"] = (tmp_path / "pickled.npz", "pickle")
    (tmp_path / "raw.pkl").write_bytes(pickle.dumps(good))
    cases["not-npz"] = (tmp_path / "raw.pkl", "corrupted")
    cases["missing"] = (tmp_path / "missing.npz", "no such file")
    np.savez(tmp_path / "empty.npz", x0=np.zeros((0, 12)))
    cases["no-agents"] = (tmp_path / "empty.npz", "expected shape (N, 12)")
    np.savez(tmp_path / "three.npz", x0=good)
    return cases


@pytest.mark.parametrize("command", ["solve", "coupled", "reuse"])
def test_bad_x0_files_are_refused_in_one_line_before_jax(tmp_path, toy_quad_run, command):
    target = str(toy_quad_run) if command == "reuse" else "quadrotor"
    for name, (path, fragment) in _bad_files(tmp_path).items():
        out = tmp_path / f"out-{name}"
        rc, err, _ = cli_in_process([command, target, "--x0", str(path), "--out", str(out)])
        assert_one_line_refusal(rc, err, "--x0", fragment)
        assert not out.exists(), name
    rc, err, _ = cli_in_process([command, target, "--x0", str(tmp_path / "three.npz"), "--agents", "4"])
    assert_one_line_refusal(rc, err, "--agents: expected at most 3")


def test_resume_refuses_x0(tmp_path, toy_quad_run):
    rc, err, _ = cli_in_process(["reuse", "--resume", str(toy_quad_run), "--x0", str(toy_quad_run / "solution.npz")])
    assert_one_line_refusal(rc, err, "--resume")
