"""The warm start of a reuse (``mfcx.FittedStart``): an affine map from initial states to controls, fitted to
solved agents.

Truth: a known affine law (the map must recover it); on the linear-quadratic problem with affine features, each
agent's best response to a fixed ``a`` is exactly affine in its initial state, so a map fitted to the exact best
responses of some agents (a dense linear solve of each agent's own quadratic, independent of every solver of mfcx)
must give fresh agents their exact best responses. The command line: the reuse writes its start beside its ``a``,
says which start it used, and a resume keeps it.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from helpers import assert_one_line_refusal, cli_in_process
from helpers import mfcx as run_mfcx
from mfcx import _run_files as rd
from mfcx._agent import agent_cost
from test_linear_quadratic import STEPS, _lq_problem


def test_the_map_recovers_an_affine_law_and_the_ridge_only_shrinks_its_slopes():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5)) * [1.0, 2.0, 0.5, 3.0, 1.0] + [0.0, 1.0, -2.0, 0.0, 5.0]
    c, B = rng.normal(size=(6, 2)), rng.normal(size=(5, 6, 2))
    theta = c + np.einsum("nd,dkq->nkq", x, B)
    fresh = rng.normal(size=(7, 5)) * 2.0
    exact = c + np.einsum("nd,dkq->nkq", fresh, B)
    start = mfcx.FittedStart.fit(x, theta, ridge=0.0)
    np.testing.assert_allclose(start(fresh), exact, rtol=0, atol=1e-11 * np.abs(exact).max())
    assert start.agents == 40 and start.controls == (6, 2)
    ridged = mfcx.FittedStart.fit(x, theta)  # the default ridge: the mean kept, the slopes shrunk
    np.testing.assert_allclose(ridged(x.mean(0, keepdims=True))[0], theta.mean(0), atol=1e-12)
    # in the eigenbasis of the standardised states' covariance C each slope direction shrinks by lam / (lam + 1e-2)
    lam = np.linalg.eigvalsh(np.cov((x - x.mean(0)) / x.std(0), rowvar=False, bias=True))
    ratio = np.linalg.norm(ridged.coef[1:]) / np.linalg.norm(start.coef[1:])
    assert lam.min() / (lam.min() + 1e-2) - 1e-12 <= ratio <= lam.max() / (lam.max() + 1e-2) + 1e-12


def test_a_state_that_does_not_vary_and_fewer_agents_than_states_give_a_finite_map():
    x = np.zeros((3, 4))
    x[:, 0] = [0.0, 1.0, 2.0]
    theta = np.arange(3.0)[:, None, None] * np.ones((3, 2, 1))
    start = mfcx.FittedStart.fit(x, theta)
    assert np.all(np.isfinite(start.coef)) and np.all(start.scale[1:] == 1.0)
    guess = start(np.array([[1.0, 5.0, 5.0, 5.0]]))  # the constant states have no slope: only x[0] moves it
    np.testing.assert_allclose(guess[0], 1.0, atol=1e-12)


@pytest.mark.parametrize(
    ("x0", "theta", "fragment"),
    [
        (np.zeros((3, 2)), np.zeros((4, 2, 1)), "start.theta: expected shape (3, *, *)"),
        (np.full((3, 2), np.nan), np.zeros((3, 2, 1)), "start.x0: expected finite values"),
        (np.zeros(3), np.zeros((3, 2, 1)), "start.x0: expected shape (*, *)"),
    ],
)
def test_bad_solved_agents_are_refused_by_name(x0, theta, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)").replace("*", r"\*")):
        mfcx.FittedStart.fit(x0, theta)


def _best_responses(problem: mfcx.Problem, x0: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Each agent's exact minimiser of its own quadratic cost given ``a``: one dense Newton step from 0."""
    q = problem.dynamics.control_dim

    def cost(x, flat):
        return agent_cost(problem, x, flat.reshape(STEPS, q), jnp.asarray(a))

    hess = jax.jit(jax.hessian(cost, argnums=1))
    grad = jax.jit(jax.grad(cost, argnums=1))
    zero = jnp.zeros(STEPS * q)
    out = [np.linalg.solve(np.asarray(hess(x, zero)), -np.asarray(grad(x, zero))) for x in jnp.asarray(x0)]
    return np.stack(out).reshape(len(x0), STEPS, q)


def test_fitted_to_exact_best_responses_it_starts_fresh_lq_agents_at_theirs():
    """LQ with affine features: an agent's best response to a fixed ``a`` is affine in its initial state, so 10
    solved agents (more than the 6 states) determine it, and fresh agents start at their exact best responses; the
    reuse from there has nothing left to do (its first pass already meets the rule at tol 1e-8)."""
    problem = _lq_problem()
    a = np.random.default_rng(5).normal(size=(STEPS, problem.r))
    solved = problem.initial.sample(10, seed=11)
    start = mfcx.FittedStart.fit(solved, _best_responses(problem, solved, a), ridge=0.0)
    fresh = problem.initial.sample(4, seed=12)
    exact = _best_responses(problem, fresh, a)
    np.testing.assert_allclose(start(fresh), exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    solver = mfcx.PrimalDual(outer=mfcx.Reuse(), primal=mfcx.LBFGS(iterations=1), tol=1e-8, max_outer=3)
    warm = solver.solve(problem, fresh, a0=a, theta0=start(fresh))
    cold = solver.solve(problem, fresh, a0=a)
    assert warm.converged and warm.outer_iterations == 1, warm.final
    assert not cold.converged  # one L-BFGS iteration a pass does not solve them from the start controls in 3
    np.testing.assert_allclose(warm.theta, exact, rtol=0, atol=1e-8 * np.abs(exact).max())


def test_the_start_file_round_trips_and_a_foreign_file_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    start = mfcx.FittedStart.fit(rng.normal(size=(9, 3)), rng.normal(size=(9, 4, 2)))
    rd.save_start(tmp_path / "start.npz", start)
    back = rd.load_start(tmp_path / "start.npz")
    x = rng.normal(size=(5, 3))
    np.testing.assert_array_equal(back(x), start(x))
    assert back.describe() == start.describe()
    with pytest.raises(ValueError, match="start: fitted to agents of state size 3"):
        back.check_for(12, 4, 2)
    from mfcx import _io

    _io.write_npz(tmp_path / "other.npz", {"mean": np.zeros(3)}, {"format": "mfcx.solution", "version": 1})
    with pytest.raises(ValueError, match=r"mfcx\.start"):
        rd.load_start(tmp_path / "other.npz")


def test_a_reuse_starts_from_the_runs_solved_agents_and_says_so(tmp_path, toy_quad_run):
    """The command line's default: the map fitted to the run's solution (its 6 agents), written as ``start.npz``
    beside the reused ``a`` and recorded in the summary (``--start initial``: tests/test_cli.py)."""
    out = tmp_path / "fitted"
    args = ["reuse", str(toy_quad_run), "--agents", "5", "--seed", "9", "--out", str(out), "--quiet"]
    res = run_mfcx(*args, "--set", "solver.max_outer=1")
    assert res.returncode in (0, 1), res.stderr
    assert json.loads((out / "summary.json").read_text())["start"] == {
        "kind": "fitted",
        "agents": 6,
        "ridge": 0.01,
        "controls": [8, 4],
    }
    solved, _ = rd.load_solution(toy_quad_run / "solution.npz")
    expected = mfcx.FittedStart.fit(solved["x0"], solved["theta"])
    kept = rd.load_start(out / "start.npz")
    np.testing.assert_array_equal(kept.coef, expected.coef)


def test_resume_refuses_a_start_flag(tmp_path):
    rc, err, _ = cli_in_process(["reuse", "--resume", str(tmp_path), "--start", "fitted"])
    assert_one_line_refusal(rc, err, "--resume: the reuse directory holds its agents' start")


def test_a_run_without_solved_agents_falls_back_and_a_damaged_one_is_refused(tmp_path, toy_quad_run):
    """No ``solution.npz`` (a directory assembled from a saved ``a``): a note, and the problem's start controls;
    a damaged one: one line and exit status 2, before JAX starts."""
    import shutil

    from helpers import JaxReached

    run = tmp_path / "run"
    shutil.copytree(toy_quad_run, run)
    (run / "solution.npz").unlink()
    rc, err, _ = cli_in_process(["reuse", str(run), "--agents", "3", "--out", str(tmp_path / "a")], jax="accept")
    assert isinstance(rc, JaxReached), err
    assert "has no solution.npz: the agents start from the problem's start controls" in err
    shutil.copy(toy_quad_run / "solution.npz", run / "solution.npz")
    blob = (run / "solution.npz").read_bytes()
    (run / "solution.npz").write_bytes(blob[: len(blob) // 2])
    rc, err, _ = cli_in_process(["reuse", str(run), "--agents", "3", "--out", str(tmp_path / "b")])
    assert_one_line_refusal(rc, err, "solution.npz")
    rc, err, _ = cli_in_process(  # --start initial does not read it
        ["reuse", str(run), "--agents", "3", "--start", "initial", "--out", str(tmp_path / "c")], jax="accept"
    )
    assert isinstance(rc, JaxReached) and err == "", err
