"""The L-BFGS preconditioner of a reuse (``mfcx.Preconditioner``, ``mfcx.mean_curvature``): the mean Hessian of
solved agents, its eigenvalues floored, inverted, the initial inverse-Hessian model of every agent's L-BFGS.

Truth: the linear-quadratic problem with affine features, where every agent's cost is one quadratic in its controls
with the same Hessian (a dense Hessian of the cost, independent of the preconditioner's code), so the preconditioner
of any solved agents is that Hessian's inverse, and one preconditioned L-BFGS iteration (the full first step, the
Newton step) is each agent's exact best response; eigen-decompositions of known matrices for the floor; the command
line writes it beside the start, records it, and a resume keeps it (tests/test_checkpoint.py resumes a reuse across
its switch to iLQR with it).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from helpers import mfcx as run_mfcx
from mfcx import _run_files as rd
from mfcx._agent import agent_cost
from test_linear_quadratic import STEPS, _lq_problem
from test_warm import _best_responses


def _hessian(problem, x, a) -> np.ndarray:
    q = problem.dynamics.control_dim
    cost = lambda flat: agent_cost(problem, jnp.asarray(x), flat.reshape(STEPS, q), jnp.asarray(a))  # noqa: E731
    return np.asarray(jax.jit(jax.hessian(cost))(jnp.zeros(STEPS * q)))


def test_on_lq_agents_it_is_the_inverse_hessian_and_one_preconditioned_iteration_is_the_best_response():
    problem = _lq_problem()
    a = np.random.default_rng(5).normal(size=(STEPS, problem.r))
    solved = problem.initial.sample(6, seed=11)
    theta = _best_responses(problem, solved, a)
    P = mfcx.mean_curvature(problem, solved, theta, a, floor=1e-12)
    H = _hessian(problem, solved[0], a)
    assert P.agents == 6 and P.clipped == 0 and P.dim == STEPS * problem.dynamics.control_dim
    np.testing.assert_allclose(P.matrix @ H, np.eye(P.dim), atol=1e-8)
    fresh = problem.initial.sample(4, seed=12)
    exact = _best_responses(problem, fresh, a)
    one = mfcx.PrimalDual(outer=mfcx.Reuse(), primal=mfcx.LBFGS(iterations=1, precondition=P), tol=1e-8, max_outer=1)
    sol = one.solve(problem, fresh, a0=a)
    np.testing.assert_allclose(sol.theta, exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    assert sol.converged
    plain = mfcx.PrimalDual(outer=mfcx.Reuse(), primal=mfcx.LBFGS(iterations=1), tol=1e-8, max_outer=1)
    assert not plain.solve(problem, fresh, a0=a).converged  # gamma I: one iteration is a short gradient step


def test_the_floor_raises_the_small_eigenvalues_of_the_mean_and_the_matrix_inverts_the_result():
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    w = np.array([100.0, 10.0, 1.0, 0.1, -3.0])  # the mean: one negative curvature direction
    mean = (Q * w) @ Q.T
    spread = rng.normal(size=(5, 5))
    hs = np.stack([mean + (spread + spread.T), mean - (spread + spread.T)])  # two agents around that mean
    P = mfcx.Preconditioner.from_hessians(hs, floor=0.05)  # floor: 5 = 0.05 * 100
    floored = (Q * np.maximum(w, 5.0)) @ Q.T
    np.testing.assert_allclose(P.matrix @ floored, np.eye(5), atol=1e-10)
    assert P.clipped == 3 and P.agents == 2 and P.floor == 0.05
    assert np.all(np.linalg.eigvalsh(P.matrix) > 0)


@pytest.mark.parametrize(
    ("hessians", "floor", "fragment"),
    [
        (np.full((2, 3, 3), np.nan), 0.01, "not all finite"),
        (-np.eye(3)[None], 0.01, "no positive eigenvalue"),
        (np.eye(3)[None], 0.0, r"precondition.floor: expected a number in \(0, 1\]"),
        (np.eye(3), 0.01, r"expected Hessians of shape \(m, dim, dim\)"),
    ],
)
def test_bad_hessians_or_floor_are_refused_by_name(hessians, floor, fragment):
    with pytest.raises(ValueError, match=fragment):
        mfcx.Preconditioner.from_hessians(hessians, floor)


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")
def test_equal_matrices_are_one_setting_and_the_file_round_trips(tmp_path):
    m = np.diag([1.0, 2.0, 3.0])
    one, two = mfcx.Preconditioner(m, agents=4), mfcx.Preconditioner(m.copy(), agents=4)
    assert one == two and hash(one) == hash(two) and one != mfcx.Preconditioner(2 * m)
    assert mfcx.LBFGS(precondition=one) == mfcx.LBFGS(precondition=two)  # a jitted solver's static setting
    rd.save_preconditioner(tmp_path / "p.npz", one)
    back = rd.load_preconditioner(tmp_path / "p.npz")
    assert back == one and back.describe() == one.describe()
    with pytest.raises(ValueError, match="symmetric"):
        mfcx.Preconditioner(np.array([[1.0, 2.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="positive definite"):
        mfcx.Preconditioner(np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="precondition: fitted to controls of 3 entries, got 4"):
        one.for_size(4)
    with pytest.raises(ValueError, match=r"primal\.precondition: expected None or an mfcx\.primal\.Preconditioner"):
        mfcx.LBFGS(precondition=m)


def test_a_reuse_preconditions_by_its_runs_solved_agents_and_says_so(tmp_path, toy_quad_run):
    """The command line's default (``solver.precondition = "auto"``): the mean curvature of the run's 6 solved agents
    at its a, written as ``precondition.npz`` and recorded in the summary; ``"none"`` writes none."""
    out = tmp_path / "pre"
    args = ["reuse", str(toy_quad_run), "--agents", "5", "--seed", "9", "--quiet", "--no-plots"]
    res = run_mfcx(*args, "--out", str(out), "--set", "solver.max_outer=2")
    assert res.returncode in (0, 1), res.stderr
    said = json.loads((out / "summary.json").read_text())["precondition"]
    solved, _ = rd.load_solution(toy_quad_run / "solution.npz")
    _, problem, a, _ = mfcx.load_run(toy_quad_run)
    expected = mfcx.mean_curvature(problem, solved["x0"], solved["theta"], a)  # float64 here, float32 there
    kept = rd.load_preconditioner(out / "precondition.npz")
    np.testing.assert_allclose(kept.matrix, expected.matrix, rtol=0, atol=1e-3 * np.abs(expected.matrix).max())
    assert said["agents"] == 6 and said["dim"] == 8 * 4 and said["floor"] == 0.01 and said["sha256"] == kept.digest
    none = tmp_path / "none"
    res = run_mfcx(*args, "--out", str(none), "--set", "solver.max_outer=1", "--set", 'solver.precondition="none"')
    assert res.returncode in (0, 1), res.stderr
    assert json.loads((none / "summary.json").read_text())["precondition"] == {"kind": "none"}
    assert not (none / "precondition.npz").exists()


def test_a_floored_preconditioner_is_applied_as_a_level_and_its_few_own_directions():
    """The floor levels most eigenvalues (190 of 200 at the quadrotor): L-BFGS then applies ``P = c I + U^T diag(d)
    U`` with the k directions of their own (2 k dim multiplications instead of dim^2), the same matrix."""
    from mfcx.primal._lbfgs import _applier

    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    w = np.concatenate([[500.0, 200.0, 90.0, 30.0], rng.uniform(0.01, 0.9, size=36)])
    P = mfcx.Preconditioner.from_hessians(((Q * w) @ Q.T)[None], floor=0.01)  # floor 5: 36 levelled
    kind, c, U, d = P.factors(40)
    assert kind == "lowrank" and U.shape == (4, 40) and P.clipped == 36
    np.testing.assert_allclose(c * np.eye(40) + U.T @ np.diag(d) @ U, P.matrix, atol=1e-12 * c)
    v = rng.normal(size=40)
    np.testing.assert_allclose(
        np.asarray(_applier(P.factors(40), jnp.float64)(jnp.asarray(v))), P.matrix @ v, rtol=1e-12
    )
    dense = mfcx.Preconditioner(np.diag(np.arange(1.0, 41.0)))  # every eigenvalue its own: the matrix itself
    assert dense.factors(40)[0] == "dense"
