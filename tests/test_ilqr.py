"""iLQR against independent truth (issue 10): the closed-form LQ minimiser, a dense Newton step of the
Gauss-Newton model, a tight L-BFGS solve of the same agent, and a cost that never increases."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from catalogue import pairs
from mfcx._agent import rollout as mfcx_rollout
from mfcx._agent import step_anchors
from mfcx.primal._ilqr import _rollout, backward, linearise
from test_linear_quadratic import _lq_problem


def _lq_agent(seed: int = 0) -> mfcx.AgentProblem:
    problem = _lq_problem()
    rng = np.random.default_rng(seed)
    x0 = jnp.asarray(problem.initial.sample(1, seed=seed)[0])
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 10)
    return mfcx.AgentProblem(problem, x0, a)


def _small_quadrotor(n_steps: int = 10, **problem) -> mfcx.Problem:
    cfg = mfcx.preset("quadrotor")
    cfg = replace(cfg, problem=replace(cfg.problem, n=n_steps, **problem))
    return mfcx.build_problem(cfg)


def _quad_agent(seed: int = 0, n_steps: int = 10, scale: float = 30.0) -> tuple[mfcx.AgentProblem, jnp.ndarray]:
    problem = _small_quadrotor(n_steps)
    rng = np.random.default_rng(seed)
    x0 = jnp.asarray(problem.initial.sample(1, seed=seed)[0])
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * scale)
    theta0 = jnp.broadcast_to(jnp.asarray([9.81, 0.0, 0.0, 0.0]), (problem.n, 4))
    return mfcx.AgentProblem(problem, x0, a), theta0


def test_ilqr_is_exact_in_one_iteration_on_the_lq_agent():
    """Linear dynamics, quadratic costs, affine features: one full Gauss-Newton step is the minimiser, which a
    dense linear solve of the 24 x 24 Hessian gives independently (theta to 1e-9)."""
    agent = _lq_agent()
    shape = (agent.problem.n, agent.problem.dynamics.control_dim)
    zero = jnp.zeros(shape)
    flat = lambda th: agent(th.reshape(shape))  # noqa: E731
    H = np.asarray(jax.hessian(flat)(zero.ravel()))
    g = np.asarray(jax.grad(flat)(zero.ravel()))
    theta_star = np.linalg.solve(H, -g).reshape(shape)
    got = jax.jit(lambda: mfcx.ILQR(iterations=1).minimise(agent, zero))()
    np.testing.assert_allclose(np.asarray(got), theta_star, rtol=0, atol=1e-9 * np.abs(theta_star).max())


# every anchor on both presets; the quadrotor's "features" and "kernel" anchors (each metric is also checked on
# the double integrator here, by default) by `pytest -m slow`
MODEL_CASES = pairs(
    [pytest.param(p, id=p) for p in ("quadrotor", "double-integrator")],
    [pytest.param(a, id=str(a)) for a in (False, "features", "kernel", "neural")],
    slow=lambda p, a: p.id == "quadrotor" and a.id in ("features", "kernel"),
)


@pytest.mark.parametrize(("preset", "anchored"), MODEL_CASES)
def test_the_model_differentiates_the_features_in_positions_to_the_full_hessian(preset, anchored):
    """``linearise`` takes the features' derivatives in the position coordinates alone
    (:meth:`mfcx.AgentProblem.stage_derivatives`): its gradients and Hessians equal ``jax.grad``/``jax.hessian`` of
    the whole stage and terminal costs in all of (z, u), with the interaction, the anchor's proximal term (the
    K_r norm to anchored features, or the kernel distance to anchored positions with Nystrom features) and (the
    double integrator) the obstacles' state cost."""
    cfg = mfcx.preset(preset)
    cfg = replace(cfg, problem=replace(cfg.problem, n=6))
    if anchored == "neural":
        cfg = replace(cfg, features=replace(cfg.features, type="neural"))
    problem = mfcx.build_problem(cfg)
    rng = np.random.default_rng(3)
    x0 = jnp.asarray(problem.initial.sample(1, seed=2)[0])
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 30)
    q = problem.dynamics.control_dim
    # the anchors of another trajectory: positions (n, dim) for the kernel distance, else features (n, r)
    other = jnp.asarray(rng.normal(size=(problem.n, q)) * 2.0)
    by_kernel = anchored == "kernel"
    anchor = step_anchors(problem, mfcx_rollout(problem, x0, other), by_kernel) if anchored else None
    if anchored:
        assert anchor.shape == (problem.n, problem.dynamics.position_dim if by_kernel else problem.r)
    agent = mfcx.AgentProblem(problem, x0, a, anchor, 0.7, by_kernel)
    theta = jnp.asarray(rng.normal(size=(problem.n, q)) * 2.0)

    @jax.jit  # one program for the model and its automatic-differentiation truth (eager dispatch: 2-3x slower)
    def model_and_truth(agent, theta):
        zs = _rollout(agent.dynamics, agent.x0, theta)
        m = linearise(agent, zs, theta)
        ks = jnp.arange(problem.n)
        gz, gu = jax.vmap(jax.grad(agent.stage_cost, argnums=(0, 1)))(zs[:-1], theta, ks)
        (hzz, _), (huz, huu) = jax.vmap(jax.hessian(agent.stage_cost, argnums=(0, 1)))(zs[:-1], theta, ks)
        return [
            (m.lz, gz),
            (m.lu, gu),
            (m.lzz, hzz),
            (m.luz, huz),
            (m.luu, huu),
            (m.vz, jax.grad(agent.terminal_cost)(zs[-1])),
            (m.vzz, jax.hessian(agent.terminal_cost)(zs[-1])),
        ]

    pairs = model_and_truth(agent, theta)
    hzz = pairs[2][1]
    assert float(jnp.max(jnp.abs(hzz[1:, :3, :3]))) > 0  # the position block carries the interaction
    for got, want in pairs:
        np.testing.assert_allclose(
            np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(want)))
        )


def test_the_riccati_step_is_the_newton_step_of_the_gauss_newton_model():
    """For one small quadrotor agent: the backward pass's step, applied to the LINEARISED dynamics, equals
    -H^-1 g of the Gauss-Newton quadratic model assembled densely (its controls-to-states map G from A and B,
    the cost Hessians in block form); and its gradient is jax.grad of the agent's cost."""
    agent, theta = _quad_agent(n_steps=6, scale=3.0)
    theta = theta + jnp.asarray(np.random.default_rng(1).normal(size=theta.shape)) * 0.3
    zs = _rollout(agent.dynamics, agent.x0, theta)
    m = linearise(agent, zs, theta)
    k, K, expected, grad, ok = backward(m, jnp.asarray(0.0))
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(jax.grad(agent)(theta)), rtol=1e-9, atol=1e-9)
    n, d, q = theta.shape[0], agent.x0.shape[0], theta.shape[1]
    A, B = np.asarray(m.A), np.asarray(m.B)
    # delta z_{k} (k = 1..n) = sum_{j<k} Phi(k, j+1) B_j delta u_j: G is (n d) x (n q)
    G = np.zeros((n * d, n * q))
    for j in range(n):
        blk = B[j]
        for kk in range(j + 1, n + 1):
            G[(kk - 1) * d : kk * d, j * q : (j + 1) * q] = blk
            if kk < n:
                blk = A[kk] @ blk
    # the model: stage k (0..n-1) sees z_k (z_0 fixed) and u_k; the terminal sees z_n
    Lzz = np.zeros((n * d, n * d))
    Luz = np.zeros((n * q, n * d))
    Luu = np.zeros((n * q, n * q))
    gz = np.zeros(n * d)
    gu = np.asarray(m.lu).reshape(-1)
    for kk in range(n):
        Luu[kk * q : (kk + 1) * q, kk * q : (kk + 1) * q] = np.asarray(m.luu[kk])
        if kk >= 1:  # z_kk is the (kk-1)-th block of delta z
            Lzz[(kk - 1) * d : kk * d, (kk - 1) * d : kk * d] = np.asarray(m.lzz[kk])
            Luz[kk * q : (kk + 1) * q, (kk - 1) * d : kk * d] = np.asarray(m.luz[kk])
            gz[(kk - 1) * d : kk * d] = np.asarray(m.lz[kk])
    Lzz[(n - 1) * d :, (n - 1) * d :] += np.asarray(m.vzz)
    gz[(n - 1) * d :] += np.asarray(m.vz)
    H = G.T @ Lzz @ G + Luz @ G + G.T @ Luz.T + Luu
    g = G.T @ gz + gu
    np.testing.assert_allclose(g, np.asarray(grad).reshape(-1), rtol=1e-9, atol=1e-9)
    newton = np.linalg.solve(H, -g)
    # the iLQR step on the linearised system: delta u_k = k_k + K_k delta z_k
    dz, du = np.zeros(d), []
    for kk in range(n):
        u = np.asarray(k[kk]) + np.asarray(K[kk]) @ dz
        du.append(u)
        dz = A[kk] @ dz + B[kk] @ u
    np.testing.assert_allclose(np.concatenate(du), newton, rtol=1e-7, atol=1e-9 * np.abs(newton).max())
    assert float(expected) == pytest.approx(float(g @ newton), rel=1e-8)


@pytest.mark.parametrize("seed", [3, pytest.param(4, marks=pytest.mark.slow)])  # seed 4: -m slow
def test_ilqr_matches_a_tight_lbfgs_solve_of_the_same_quadrotor_agent(seed):
    """The per-agent minimum: iLQR's cost within 1e-8 (relative) of 2,000 L-BFGS iterations from the same start,
    and a gradient near zero (measured: costs equal to 1e-14, gradient norms 2e-6 and 1e-12 after 60 iterations).
    The prices are random but of moderate size (x3); with x30 the agent's problem has several minima and the
    two methods may end in different ones (seen with seed 3: 1,638 against 921)."""
    agent, theta0 = _quad_agent(seed=seed, scale=3.0)
    ilqr = jax.jit(lambda th: mfcx.ILQR(iterations=60).minimise(agent, th))(theta0)
    tight = jax.jit(lambda th: mfcx.LBFGS(iterations=2000).minimise(agent, th))(theta0)
    c_ilqr, c_tight = float(agent(ilqr)), float(agent(tight))
    assert c_ilqr == pytest.approx(c_tight, rel=1e-8), (c_ilqr, c_tight)
    assert float(jnp.linalg.norm(jax.grad(agent)(ilqr))) < 1e-5 * max(1.0, abs(c_ilqr))


@pytest.mark.parametrize(("obstacles", "ladder"), [("paper", 4), ("smooth", 4), ("paper", 1)])
def test_the_line_search_never_increases_an_agents_cost(obstacles, ladder):
    """Double-integrator agents with the paper's box-gated obstacles (zero derivative of the gate) and the smooth
    ones, strong random prices (an indefinite model): after every single iLQR iteration the cost is at most what
    it was, and over 20 iterations it falls; also with one regularisation term per backward pass (``ladder = 1``:
    an indefinite model then rejects the iteration and raises the term)."""
    cfg = mfcx.preset("double-integrator")
    cfg = replace(cfg, problem=replace(cfg.problem, n=12, obstacles=obstacles))
    problem = mfcx.build_problem(cfg)
    rng = np.random.default_rng(7)
    x0 = jnp.asarray(problem.initial.sample(6, seed=1))
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 200)
    one = mfcx.ILQR(iterations=1, ladder=ladder)

    @jax.jit
    def run(x0):
        agent = mfcx.AgentProblem(problem, x0, a)

        def body(carry, _):
            th, st = carry
            th, st = one.step(agent, th, st)
            return (th, st), agent(th)

        th0 = jnp.zeros((problem.n, 3))
        _, costs = jax.lax.scan(body, (th0, one.init(th0)), None, length=20)
        return jnp.concatenate([agent(th0)[None], costs])

    costs = np.asarray(jax.vmap(run)(x0))
    steps = np.diff(costs, axis=1)
    assert np.all(steps <= 1e-12 * np.abs(costs[:, :-1])), steps.max()
    assert np.all(costs[:, -1] < costs[:, 0])


def test_ilqr_refuses_an_objective_without_stages():
    with pytest.raises(ValueError, match="ILQR needs the agent's problem in stages"):
        mfcx.ILQR().minimise(lambda th: jnp.sum(th**2), jnp.zeros((3, 2)))


@pytest.mark.parametrize("solver", [mfcx.LBFGS(iterations=24), mfcx.ILQR(iterations=8)], ids=lambda s: type(s).__name__)
def test_a_per_agent_tol_stops_each_agent_on_its_own_whatever_its_batch(solver):
    """``tol`` > 0 (what a reuse runs with): three quadrotor agents in one vmapped batch. The first starts at its
    own minimiser (within tol): it takes no step and keeps its solver state, bit for bit. Each agent ends where it
    ends alone (the batch's loop runs on until its last agent stops; a stopped agent is left as it was), and the
    agent that stops mid-budget ends within tol at another point than the full budget would have taken it to."""
    problem = _small_quadrotor(10)
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(problem.n, problem.r)) * 3.0)
    x0 = jnp.asarray(problem.initial.sample(3, seed=2))
    hover = jnp.broadcast_to(jnp.asarray([9.81, 0.0, 0.0, 0.0]), (problem.n, 4))
    agent = lambda x: mfcx.AgentProblem(problem, x, a)  # noqa: E731
    norm = jax.jit(lambda x, th: jnp.linalg.norm(jax.grad(agent(x))(th)))
    grad_norm = lambda x, th: float(norm(x, th))  # noqa: E731

    def step(s, x, th, st):
        return s.step(agent(x), th, st)

    full = replace(solver, tol=0.0)
    minimiser = jax.jit(lambda th: mfcx.ILQR(iterations=40).minimise(agent(x0[0]), th))(hover)
    # tol: a little above what agent 1 reaches after a third of the budget without a tol (so that it stops
    # mid-budget, and not on a knife edge that the batch's round-off could decide otherwise)
    third = jax.jit(lambda th: replace(full, iterations=solver.iterations // 3).minimise(agent(x0[1]), th))(hover)
    tol = max(grad_norm(x0[1], third) * (1 + 1e-6), 2 * grad_norm(x0[0], minimiser))
    solver = replace(solver, tol=tol)
    starts = jnp.stack([minimiser, hover, hover])
    states = jax.vmap(solver.init)(starts)
    batched, batched_states = jax.jit(jax.vmap(lambda x, th, st: step(solver, x, th, st)))(x0, starts, states)
    step_alone = jax.jit(lambda x, th, st: step(solver, x, th, st))  # one program for the three agents
    for i in range(3):
        one = jax.tree.map(lambda leaf, i=i: leaf[i], states)
        alone, alone_state = step_alone(x0[i], starts[i], one)
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(alone), rtol=1e-9, atol=1e-9)
        for got, want in zip(jax.tree.leaves(batched_states), jax.tree.leaves(alone_state), strict=True):
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(batched[0]), np.asarray(minimiser))  # no step: the start, bit for bit
    for got, want in zip(jax.tree.leaves(batched_states), jax.tree.leaves(states), strict=True):
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    assert grad_norm(x0[1], batched[1]) <= tol * (1 + 1e-9)
    budget, _ = jax.jit(lambda th, st: step(full, x0[1], th, st))(hover, solver.init(hover))
    assert float(jnp.max(jnp.abs(budget - batched[1]))) > 1e-6  # it did stop: the full budget goes further
    assert float(agent(x0[1])(batched[1])) < float(agent(x0[1])(hover))
