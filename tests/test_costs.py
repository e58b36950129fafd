"""Running, state and terminal costs.

Independent truths: scipy.stats.multivariate_normal densities with the PROBLEMS.md diagonals and boxes written
out here (not read from the package), hand-evaluated quadratic forms, central finite differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from mfcx import (
    ControlEnergy,
    CustomRunningCost,
    CustomStateCost,
    CustomTerminalCost,
    Obstacles,
    QuadraticTerminal,
    ZeroStateCost,
    paper_obstacles,
)

# PROBLEMS.md, double-integrator: boxes and Gaussian densities (diagonals are variances).
BOX_A = (np.array([-2.0, -0.5, 0.0]), np.array([2.0, 0.5, 7.0]))
BOX_B = (np.array([2.0, -1.0, 0.0]), np.array([4.0, 1.0, 4.0]))
N_A = multivariate_normal(mean=[0.0, 0.0, 2.0], cov=np.diag([9.0, 3.0, 9.0]))
N_B = multivariate_normal(mean=[2.5, 0.0, 2.0], cov=np.diag([9.0, 3.0, 3.0]))


def _in(box, p):
    lo, hi = box
    return bool(np.all(p >= lo) and np.all(p <= hi))


def _q_reference(p, variant):
    p = np.asarray(p, dtype=np.float64)
    ia, ib = _in(BOX_A, p), _in(BOX_B, p)
    if variant == "paper":
        return N_A.pdf(p) * ia + N_B.pdf(p) * ib
    if variant == "offset":
        return (N_A.pdf(p) + N_B.pdf(p) + 999.0) if (ia or ib) else 0.0
    raise AssertionError(variant)


def _smooth_reference(p, k):
    def gate(box):
        lo, hi = box
        s = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
        return np.prod(s(k * (p - lo)) * s(k * (hi - p)))

    return N_A.pdf(p) * gate(BOX_A) + N_B.pdf(p) * gate(BOX_B)


# Points labelled by where they are; each is at least 0.2 away from every box face.
POINTS = {
    "in_A_only": np.array([0.0, 0.0, 5.0]),
    "in_A_only_2": np.array([-1.5, 0.2, 1.0]),
    "in_B_only": np.array([3.0, 0.7, 2.0]),
    "in_B_only_2": np.array([3.5, -0.6, 3.5]),
    "in_both": np.array([2.0, 0.0, 2.0]),  # on the shared face x=2 of A and B
    "outside_y": np.array([0.0, 1.5, 2.0]),
    "outside_z": np.array([0.0, 0.0, -1.0]),
    "outside_x": np.array([5.0, 0.0, 2.0]),
    "above_B": np.array([3.0, 0.0, 5.0]),
}
AWAY_FROM_FACES = [k for k in POINTS if k != "in_both"]


def _state(p, d=6, rng=None):
    z = np.zeros(d)
    z[:3] = p
    if rng is not None:
        z[3:] = rng.normal(size=d - 3)
    return jnp.asarray(z)


def test_paper_obstacles_are_the_problems_md_ones():
    a, b = paper_obstacles()
    np.testing.assert_array_equal(a.lower, BOX_A[0])
    np.testing.assert_array_equal(a.upper, BOX_A[1])
    np.testing.assert_array_equal(b.lower, BOX_B[0])
    np.testing.assert_array_equal(b.upper, BOX_B[1])
    np.testing.assert_allclose(a.variance, [9.0, 3.0, 9.0])
    np.testing.assert_allclose(b.variance, [9.0, 3.0, 3.0])


@pytest.mark.parametrize("variant", ["paper", "offset"])
@pytest.mark.parametrize("where", list(POINTS))
def test_obstacle_values_against_scipy(variant, where):
    p = POINTS[where]
    alpha2 = 1e7
    cost = Obstacles(alpha2=alpha2, obstacles=paper_obstacles(), variant=variant)
    rng = np.random.default_rng(0)
    got = float(cost(jnp.asarray(0.3), _state(p, rng=rng)))
    want = alpha2 * _q_reference(p, variant)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-300)
    assert float(cost.q(jnp.asarray(p))) == pytest.approx(want / alpha2, rel=1e-12, abs=1e-300)


def test_obstacle_gating_cases():
    cost = Obstacles(alpha2=1.0, obstacles=paper_obstacles(), variant="paper")
    q = lambda p: float(cost.q(jnp.asarray(p)))  # noqa: E731
    # outside: exactly zero
    for k in ("outside_y", "outside_z", "outside_x", "above_B"):
        assert q(POINTS[k]) == 0.0
        assert not bool(cost.inside(jnp.asarray(POINTS[k])))
    # only A: N_A alone (N_B not added)
    p = POINTS["in_A_only"]
    assert q(p) == pytest.approx(N_A.pdf(p), rel=1e-12)
    # only B: N_B alone
    p = POINTS["in_B_only"]
    assert q(p) == pytest.approx(N_B.pdf(p), rel=1e-12)
    # the shared face x = 2, |y| <= 0.5, 0 <= z <= 4 lies in both closed boxes: both densities count
    p = POINTS["in_both"]
    assert q(p) == pytest.approx(N_A.pdf(p) + N_B.pdf(p), rel=1e-12)
    assert bool(cost.inside(jnp.asarray(p)))


def test_offset_variant_counts_union_once():
    cost = Obstacles(alpha2=2.0, obstacles=paper_obstacles(), variant="offset")
    p = POINTS["in_both"]
    assert float(cost(0.0, _state(p))) == pytest.approx(2.0 * (N_A.pdf(p) + N_B.pdf(p) + 999.0), rel=1e-12)


@pytest.mark.parametrize("sharpness", [1.0, 10.0, 40.0])
@pytest.mark.parametrize("where", list(POINTS))
def test_smooth_variant_formula(sharpness, where):
    p = POINTS[where]
    cost = Obstacles(alpha2=3.0, obstacles=paper_obstacles(), variant="smooth", sharpness=sharpness)
    assert float(cost(0.0, _state(p))) == pytest.approx(3.0 * _smooth_reference(p, sharpness), rel=1e-11, abs=1e-300)


@pytest.mark.parametrize("where", AWAY_FROM_FACES)
def test_smooth_approaches_paper(where):
    p = POINTS[where]
    paper = _q_reference(p, "paper")
    errs = []
    for k in (10.0, 50.0, 200.0):
        cost = Obstacles(alpha2=1.0, obstacles=paper_obstacles(), variant="smooth", sharpness=k)
        errs.append(abs(float(cost.q(jnp.asarray(p))) - paper))
    # points are >= 0.2 from every face: the error is O(exp(-0.2 k)), so it falls fast and is tiny at k=200
    assert errs[-1] <= 1e-12 * max(paper, 1e-3) + 1e-15
    assert errs[1] <= errs[0] + 1e-300
    assert errs[0] > 0 or paper == 0.0


def _fd_grad(fun, x, eps=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        g[i] = (fun(x + e) - fun(x - e)) / (2 * eps)
    return g


@pytest.mark.parametrize("variant", ["paper", "offset", "smooth"])
@pytest.mark.parametrize("where", AWAY_FROM_FACES)
def test_obstacle_gradient_vs_finite_differences(variant, where):
    cost = Obstacles(alpha2=1e3, obstacles=paper_obstacles(), variant=variant, sharpness=5.0)
    rng = np.random.default_rng(1)
    z = np.asarray(_state(POINTS[where], rng=rng))
    fun = lambda zz: float(cost(0.0, jnp.asarray(zz)))  # noqa: E731
    g = np.asarray(jax.grad(lambda zz: cost(0.0, zz))(jnp.asarray(z)))
    # the offset variant's value is ~alpha2 * 999, so rounding needs a larger step (truncation ~eps^2 |Q'''|)
    fd = _fd_grad(fun, z, eps=1e-3 if variant == "offset" else 1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    # velocity components never enter the obstacle cost
    np.testing.assert_array_equal(g[3:], 0.0)


def test_obstacles_empty_and_zero_state_cost():
    z = jnp.asarray(np.arange(6.0))
    assert float(Obstacles(alpha2=5.0, obstacles=()).q(z[:3])) == 0.0
    assert float(ZeroStateCost()(0.0, z)) == 0.0


@pytest.mark.parametrize("weight", [1.0, 0.0, 2.5])
def test_control_energy(weight):
    rng = np.random.default_rng(2)
    u = rng.normal(size=4)
    z = rng.normal(size=12)
    cost = ControlEnergy(weight=weight)
    assert float(cost(0.0, jnp.asarray(z), jnp.asarray(u))) == pytest.approx(
        weight * sum(x * x for x in u), rel=1e-14, abs=0
    )
    g = np.asarray(jax.grad(lambda uu: cost(0.0, jnp.asarray(z), uu))(jnp.asarray(u)))
    np.testing.assert_allclose(
        g, _fd_grad(lambda uu: float(cost(0.0, jnp.asarray(z), jnp.asarray(uu))), u), rtol=1e-7, atol=1e-9
    )


@pytest.mark.parametrize("alpha3,d", [(1e4, 6), (2e3, 12), (0.0, 3)])
def test_quadratic_terminal(alpha3, d):
    rng = np.random.default_rng(d)
    target = tuple(float(x) for x in rng.normal(size=d))
    z = rng.normal(size=d)
    cost = QuadraticTerminal(alpha3=alpha3, target=target)
    want = 0.5 * alpha3 * sum((zi - ti) ** 2 for zi, ti in zip(z, target, strict=True))
    assert float(cost(jnp.asarray(z))) == pytest.approx(want, rel=1e-13, abs=1e-300)
    g = np.asarray(jax.grad(cost)(jnp.asarray(z)))
    np.testing.assert_allclose(g, alpha3 * (z - np.array(target)), rtol=1e-13, atol=1e-12)
    fd = _fd_grad(lambda zz: float(cost(jnp.asarray(zz))), z, eps=1e-5)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * max(alpha3, 1.0))


def test_custom_costs_wrap_user_functions():
    rng = np.random.default_rng(5)
    z, u, t = rng.normal(size=6), rng.normal(size=3), 0.4
    run = CustomRunningCost(lambda t, z, u: jnp.sum(jnp.abs(u) ** 3) + t * z[0])
    state = CustomStateCost(lambda t, z: jnp.cos(z[1]) * (1 + t))
    term = CustomTerminalCost(lambda z: jnp.sum(z**4))
    assert float(run(t, jnp.asarray(z), jnp.asarray(u))) == pytest.approx(np.sum(np.abs(u) ** 3) + t * z[0], rel=1e-13)
    assert float(state(t, jnp.asarray(z))) == pytest.approx(np.cos(z[1]) * (1 + t), rel=1e-13)
    assert float(term(jnp.asarray(z))) == pytest.approx(np.sum(z**4), rel=1e-13)
    g = np.asarray(jax.grad(term)(jnp.asarray(z)))
    np.testing.assert_allclose(g, 4 * z**3, rtol=1e-13)
    # describe() identifies the function: two different functions give different descriptions
    other = CustomTerminalCost(lambda z: jnp.sum(z**2))
    assert term.describe() != other.describe()
