"""Interaction kernels: values vs closed forms, symmetry, gradients vs finite differences, invariance flags."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import CustomKernel, GaussianKernel, InverseMultiquadricKernel


def _gauss_np(x, y, alpha, sigma):
    return alpha * np.exp(-np.sum((x - y) ** 2) / (2 * sigma**2))


def _imq_np(x, y, alpha, c, beta):
    return alpha * (1 + np.sum((x - y) ** 2) / c**2) ** (-beta)


def _kernels():
    return [
        ("gauss-paper", GaussianKernel(alpha=2e5), lambda x, y: _gauss_np(x, y, 2e5, 1.0)),
        ("gauss-s0.7", GaussianKernel(alpha=1.5, sigma=0.7), lambda x, y: _gauss_np(x, y, 1.5, 0.7)),
        ("gauss-2d", GaussianKernel(alpha=1.0, sigma=2.0, dim=2), lambda x, y: _gauss_np(x, y, 1.0, 2.0)),
        ("imq-half", InverseMultiquadricKernel(alpha=3.0, c=0.5), lambda x, y: _imq_np(x, y, 3.0, 0.5, 0.5)),
        ("imq-b2", InverseMultiquadricKernel(alpha=1.0, c=2.0, beta=2.0), lambda x, y: _imq_np(x, y, 1.0, 2.0, 2.0)),
        (
            "custom-poly",
            CustomKernel(fn=lambda x, y: (1.0 + x @ y) ** 2, dim=3),
            lambda x, y: (1.0 + x @ y) ** 2,
        ),
    ]


IDS = [k[0] for k in _kernels()]


@pytest.mark.parametrize("name,kernel,ref", _kernels(), ids=IDS)
def test_values_and_symmetry(name, kernel, ref):
    rng = np.random.default_rng(0)
    for _ in range(6):
        x, y = rng.normal(size=kernel.dim) * 1.5, rng.normal(size=kernel.dim) * 1.5
        kxy = float(kernel(jnp.asarray(x), jnp.asarray(y)))
        kyx = float(kernel(jnp.asarray(y), jnp.asarray(x)))
        assert kxy == pytest.approx(ref(x, y), rel=1e-13, abs=1e-300)
        assert kxy == pytest.approx(kyx, rel=1e-14, abs=1e-300)


@pytest.mark.parametrize(
    "kernel,peak",
    [(GaussianKernel(alpha=7.0), 7.0), (InverseMultiquadricKernel(alpha=0.3, c=4.0, beta=1.5), 0.3)],
)
def test_value_at_zero_distance_is_weight(kernel, peak):
    x = jnp.asarray([0.3, -1.0, 2.0])
    assert float(kernel(x, x)) == pytest.approx(peak, rel=1e-15)
    assert kernel.weight == peak
    assert float(kernel.normalised()(x, x)) == pytest.approx(1.0, rel=1e-15)
    assert kernel.normalised().weight == 1.0


def test_imq_half_is_regularised_inverse_distance():
    k = InverseMultiquadricKernel(alpha=2.0, c=0.3, beta=0.5)
    x, y = np.array([1.0, 2.0, 0.0]), np.array([-0.5, 0.1, 0.4])
    r2 = np.sum((x - y) ** 2)
    assert float(k(jnp.asarray(x), jnp.asarray(y))) == pytest.approx(2.0 * 0.3 / np.sqrt(0.09 + r2), rel=1e-13)


@pytest.mark.parametrize("name,kernel,ref", _kernels(), ids=IDS)
def test_gradient_vs_finite_differences(name, kernel, ref):
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=kernel.dim), rng.normal(size=kernel.dim)
    gx, gy = jax.grad(kernel, argnums=(0, 1))(jnp.asarray(x), jnp.asarray(y))
    eps = 1e-6
    fdx, fdy = np.zeros_like(x), np.zeros_like(y)
    for i in range(kernel.dim):
        e = np.zeros_like(x)
        e[i] = eps
        fdx[i] = (ref(x + e, y) - ref(x - e, y)) / (2 * eps)
        fdy[i] = (ref(x, y + e) - ref(x, y - e)) / (2 * eps)
    scale = max(1.0, abs(ref(x, y)))
    np.testing.assert_allclose(np.asarray(gx), fdx, rtol=1e-6, atol=1e-8 * scale)
    np.testing.assert_allclose(np.asarray(gy), fdy, rtol=1e-6, atol=1e-8 * scale)


def test_gaussian_gradient_closed_form():
    k = GaussianKernel(alpha=3.0, sigma=0.8)
    x, y = np.array([0.1, 0.4, -0.3]), np.array([1.0, -0.2, 0.5])
    g = np.asarray(jax.grad(k)(jnp.asarray(x), jnp.asarray(y)))
    np.testing.assert_allclose(g, -(x - y) / 0.64 * _gauss_np(x, y, 3.0, 0.8), rtol=1e-13)


@pytest.mark.parametrize(
    "kernel,invariant",
    [
        (GaussianKernel(), True),
        (InverseMultiquadricKernel(), True),
        (CustomKernel(fn=lambda x, y: jnp.exp(-jnp.sum(jnp.abs(x - y))), invariant=True), True),
        (CustomKernel(fn=lambda x, y: (1.0 + x @ y) ** 2), False),
    ],
)
def test_translation_invariance_flag_is_truthful(kernel, invariant):
    assert kernel.translation_invariant is invariant
    rng = np.random.default_rng(2)
    x, y, m = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3) * 3
    k0 = float(kernel(jnp.asarray(x), jnp.asarray(y)))
    k1 = float(kernel(jnp.asarray(x - m), jnp.asarray(y - m)))
    if invariant:
        assert k1 == pytest.approx(k0, rel=1e-12)
    else:
        assert abs(k1 - k0) > 1e-3 * abs(k0)


def test_custom_kernel_describe_distinguishes_functions():
    a = CustomKernel(fn=lambda x, y: x @ y)
    b = CustomKernel(fn=lambda x, y: 2.0 * (x @ y))
    assert a.describe()["dim"] == 3
    assert a.describe() != b.describe()
    assert a.weight == 1.0
