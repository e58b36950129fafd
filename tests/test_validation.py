"""Bad input is refused with a ValueError whose message names the offending field.

Each group first builds the valid object (so a test cannot pass merely because construction always fails),
then the broken variants.
"""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import (
    BoxGaussian,
    ControlEnergy,
    CustomDynamics,
    CustomFeatures,
    CustomKernel,
    DoubleIntegrator,
    GaussianInitial,
    GaussianKernel,
    GivenStates,
    InverseMultiquadricKernel,
    KernelExpansion,
    Obstacles,
    Problem,
    QuadraticTerminal,
    Quadrotor,
    RandomFourierFeatures,
    TimeGrid,
    paper_obstacles,
)
from mfcx._presets import PRESETS, preset

# ---------------------------------------------------------------- weights and scalar parameters


def test_valid_scalars_accepted():
    GaussianKernel(alpha=0.0)
    GaussianKernel(alpha=2e5, sigma=0.5)
    InverseMultiquadricKernel(alpha=1.0, c=2.0, beta=1.0)
    Obstacles(alpha2=0.0, obstacles=paper_obstacles())
    QuadraticTerminal(alpha3=0.0, target=(0.0, 0.0))
    ControlEnergy(weight=0.0)
    Quadrotor(mass=2.0, gravity=0.0)


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: GaussianKernel(alpha=-1.0), "alpha"),
        (lambda: GaussianKernel(alpha=math.nan), "alpha"),
        (lambda: GaussianKernel(alpha=math.inf), "alpha"),
        (lambda: GaussianKernel(alpha="1"), "alpha"),
        (lambda: GaussianKernel(alpha=True), "alpha"),
        (lambda: GaussianKernel(sigma=0.0), "kernel.sigma"),
        (lambda: GaussianKernel(sigma=-2.0), "kernel.sigma"),
        (lambda: GaussianKernel(dim=0), "kernel.dim"),
        (lambda: InverseMultiquadricKernel(alpha=-3.0), "alpha"),
        (lambda: InverseMultiquadricKernel(c=0.0), "kernel.c"),
        (lambda: InverseMultiquadricKernel(beta=-0.5), "kernel.beta"),
        (lambda: InverseMultiquadricKernel(beta=math.nan), "kernel.beta"),
        (lambda: Obstacles(alpha2=-1.0, obstacles=paper_obstacles()), "alpha2"),
        (lambda: Obstacles(alpha2=math.nan, obstacles=paper_obstacles()), "alpha2"),
        (lambda: Obstacles(alpha2=1.0, obstacles=paper_obstacles(), sharpness=0.0), "sharpness"),
        (lambda: Obstacles(alpha2=1.0, obstacles=paper_obstacles(), variant="soft"), "variant"),
        (lambda: Obstacles(alpha2=1.0, obstacles=paper_obstacles(), position_dim=2), "obstacles"),
        (lambda: QuadraticTerminal(alpha3=math.inf, target=(0.0,)), "alpha3"),
        (lambda: QuadraticTerminal(alpha3=-1.0, target=(0.0,)), "alpha3"),
        (lambda: QuadraticTerminal(alpha3=1.0, target=(0.0, math.nan)), "target"),
        (lambda: ControlEnergy(weight=-1.0), "weight"),
        (lambda: Quadrotor(mass=0.0), "mass"),
        (lambda: Quadrotor(mass=math.nan), "mass"),
        (lambda: Quadrotor(gravity=-9.81), "gravity"),
        (lambda: BoxGaussian(lower=(0, 0, 0), upper=(1, 1, 0), mean=(0, 0, 0), variance=(1, 1, 1)), "obstacle.box"),
        (lambda: BoxGaussian(lower=(0, 0, 0), upper=(1, 1, 1), mean=(0, 0), variance=(1, 1, 1)), "obstacle.mean"),
        (
            lambda: BoxGaussian(lower=(0, 0, 0), upper=(1, 1, 1), mean=(0, 0, 0), variance=(1, 0, 1)),
            "obstacle.variance",
        ),
        (
            lambda: BoxGaussian(lower=(0, 0, 0), upper=(1, 1, math.inf), mean=(0, 0, 0), variance=(1, 1, 1)),
            "obstacle.box",
        ),
    ],
)
def test_bad_scalars_rejected(make, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        make()


# ---------------------------------------------------------------- matrices, features


@pytest.mark.parametrize(
    "K_r",
    [
        -np.eye(4),
        np.diag([1.0, 2.0, 0.0, 1.0]),
        np.array([[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),  # symmetric, eigenvalue -1
        np.eye(4) + 0.1 * np.eye(4, k=1),  # not symmetric
        np.ones((4, 3)),
        np.full((4, 4), np.inf),
    ],
)
def test_non_spd_K_r_rejected(K_r):
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 4)
    KernelExpansion(feat, 2.0 * np.eye(4))  # valid
    with pytest.raises(ValueError, match="K_r"):
        KernelExpansion(feat, K_r)


def test_custom_features_bad():
    CustomFeatures(fn=lambda x: x, n_features=3)
    with pytest.raises(ValueError, match=re.escape("features.fn")):
        CustomFeatures(fn=lambda x: x, n_features=4)
    with pytest.raises(ValueError, match=re.escape("features.fn")):
        CustomFeatures(fn="not callable", n_features=3)
    with pytest.raises(ValueError, match=re.escape("features.r")):
        CustomFeatures(fn=lambda x: x, n_features=0)


def test_custom_kernel_bad():
    CustomKernel(fn=lambda x, y: x @ y)
    with pytest.raises(ValueError, match=re.escape("kernel.fn")):
        CustomKernel(fn=3.0)
    with pytest.raises(ValueError, match=re.escape("kernel.dim")):
        CustomKernel(fn=lambda x, y: x @ y, dim=0)


# ---------------------------------------------------------------- dynamics


def _fn4(t, z, u):
    return jnp.concatenate([z[2:], u])


def test_custom_dynamics_bad():
    CustomDynamics(fn=_fn4, d=4, q=2, position_dim=2)  # valid
    with pytest.raises(ValueError, match=re.escape("dynamics.fn")):
        CustomDynamics(fn=lambda t, z, u: z[:3], d=4, q=2, position_dim=2)  # wrong output shape
    with pytest.raises(ValueError, match=re.escape("dynamics.fn")):
        CustomDynamics(fn=lambda t, z, u: jnp.concatenate([z, u]), d=4, q=2, position_dim=2)  # (6,) not (4,)
    with pytest.raises(ValueError, match=re.escape("dynamics.fn")):
        CustomDynamics(fn=lambda t, z, u: z @ jnp.ones((3, 4)), d=4, q=2, position_dim=2)  # fails to trace
    with pytest.raises(ValueError, match=re.escape("dynamics.fn")):
        CustomDynamics(fn=None, d=4, q=2)
    with pytest.raises(ValueError, match="position_dim"):
        CustomDynamics(fn=_fn4, d=4, q=2, position_dim=5)
    with pytest.raises(ValueError, match="state_dim"):
        CustomDynamics(fn=_fn4, d=0, q=2, position_dim=2)
    with pytest.raises(ValueError, match="control_dim"):
        CustomDynamics(fn=_fn4, d=4, q=-1, position_dim=2)


# ---------------------------------------------------------------- grid and presets


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"n": 0}, "grid.n"),
        ({"n": -3}, "grid.n"),
        ({"n": 2.5}, "grid.n"),
        ({"n": True}, "grid.n"),
        ({"T": 0.0}, "grid.T"),
        ({"T": math.nan}, "grid.T"),
        ({"scheme": "rk5"}, "scheme"),
        ({"scheme": "Euler"}, "scheme"),
    ],
)
def test_bad_grid(kwargs, field):
    TimeGrid(T=1.0, n=1, scheme="rk4")  # valid
    with pytest.raises(ValueError, match=re.escape(field)):
        TimeGrid(**kwargs)


def test_unknown_preset():
    for name in PRESETS:
        assert preset(name) is PRESETS[name]
    with pytest.raises(ValueError, match=r"preset.*nope"):
        preset("nope")


# ---------------------------------------------------------------- initial distributions


def test_bad_initial():
    GaussianInitial(np.zeros(3), 0.8)
    GivenStates(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=re.escape("initial.cov")):
        GaussianInitial(np.zeros(3), -0.8)
    with pytest.raises(ValueError, match=re.escape("initial.cov")):
        GaussianInitial(np.zeros(3), [1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=re.escape("initial.cov")):
        GaussianInitial(np.zeros(2), [[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match=re.escape("initial.mean")):
        GaussianInitial([0.0, np.nan], 1.0)
    with pytest.raises(ValueError, match=re.escape("initial.states")):
        GivenStates(np.zeros(5))
    with pytest.raises(ValueError, match=re.escape("initial.states")):
        GivenStates(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="agents"):
        GivenStates(np.zeros((4, 3))).sample(5, 0)


# ---------------------------------------------------------------- Problem: pieces that do not fit


def _problem(**over):
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 8)
    parts = dict(
        dynamics=DoubleIntegrator(),
        kernel=GaussianKernel(alpha=2.0),
        expansion=KernelExpansion(feat),
        terminal_cost=QuadraticTerminal(alpha3=1.0, target=(0.0,) * 6),
        initial=GaussianInitial(np.zeros(6), 0.8),
        grid=TimeGrid(n=4),
    )
    parts.update(over)
    return Problem(**parts)


def test_valid_problem():
    prob = _problem()
    assert prob.n == 4 and prob.r == 8
    _problem(initial=GivenStates(np.zeros((3, 6))))
    _problem(
        expansion=KernelExpansion(RandomFourierFeatures.sample(jax.random.PRNGKey(0), 8), centers=np.zeros((4, 3)))
    )
    _problem(initial_control=(0.0, 0.0, 1.0))


def test_problem_kernel_dim_vs_position_dim():
    dyn2 = CustomDynamics(fn=_fn4, d=4, q=2, position_dim=2)
    feat2 = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 8, dim=2)
    common = dict(
        dynamics=dyn2,
        terminal_cost=QuadraticTerminal(alpha3=1.0, target=(0.0,) * 4),
        initial=GaussianInitial(np.zeros(4), 0.8),
    )
    _problem(kernel=GaussianKernel(dim=2), expansion=KernelExpansion(feat2), **common)  # valid
    with pytest.raises(ValueError, match=re.escape("kernel.dim")):
        _problem(kernel=GaussianKernel(dim=3), expansion=KernelExpansion(feat2), **common)
    with pytest.raises(ValueError, match=re.escape("features.dim")):
        _problem(
            kernel=GaussianKernel(dim=2),
            expansion=KernelExpansion(RandomFourierFeatures.sample(jax.random.PRNGKey(0), 8)),
            **common,
        )


def test_problem_given_states_wrong_width():
    with pytest.raises(ValueError, match=re.escape("initial.states")):
        _problem(initial=GivenStates(np.zeros((3, 12))))
    with pytest.raises(ValueError, match="initial"):
        _problem(initial=GaussianInitial(np.zeros(5), 0.8))


def test_problem_other_mismatches():
    with pytest.raises(ValueError, match=re.escape("terminal_cost.target")):
        _problem(terminal_cost=QuadraticTerminal(alpha3=1.0, target=(0.0,) * 12))
    with pytest.raises(ValueError, match=re.escape("state_cost.position_dim")):
        _problem(state_cost=Obstacles(alpha2=1.0, obstacles=(), position_dim=2))
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 8)
    with pytest.raises(ValueError, match=re.escape("expansion.centers")):
        _problem(expansion=KernelExpansion(feat, centers=np.zeros((5, 3))))  # n = 4 steps
    with pytest.raises(ValueError, match=re.escape("expansion.centers")):
        _problem(
            kernel=CustomKernel(fn=lambda x, y: (1 + x @ y) ** 2),  # not translation invariant
            expansion=KernelExpansion(feat, centers=np.zeros((4, 3))),
        )
    with pytest.raises(ValueError, match="initial_control"):
        _problem(initial_control=(0.0, 0.0))
    with pytest.raises(ValueError, match="initial_control"):
        _problem(initial_control=(0.0, math.inf, 0.0))


@pytest.mark.parametrize("alpha", [-1.0, math.nan, math.inf])
def test_rff_direct_construction_checks_alpha(alpha):
    # RandomFourierFeatures.sample checks alpha, but the class itself (used when reloading a stored run's
    # features) has no __check_init__: a negative alpha gives sqrt(alpha/m) = NaN features silently.
    RandomFourierFeatures(omega=jnp.ones((2, 3)), alpha=2.0)  # valid
    with pytest.raises(ValueError, match="alpha"):
        RandomFourierFeatures(omega=jnp.ones((2, 3)), alpha=alpha)


@pytest.mark.parametrize("alpha", [-1.0, math.nan])
def test_rff_sample_checks_alpha(alpha):
    with pytest.raises(ValueError, match="alpha"):
        RandomFourierFeatures.sample(jax.random.PRNGKey(0), 4, alpha=alpha)
