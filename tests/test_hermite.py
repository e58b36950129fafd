"""Hermite (Mercer) features of the Gaussian kernel (issue 12: "a separable or Hermite (Mercer) basis").

Independent truths: the Gaussian kernel in closed form (the 1-D series), Gauss-Hermite quadrature from NumPy (the
eigenfunctions' orthonormality in the measure, and the measure's integral operator, whose eigenvalues are computed
by a dense eigensolver), the exact O(N^2) interaction of the same agents, and the same map after a trip through
a run directory.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import (
    GaussianKernel,
    HermiteFeatures,
    InverseMultiquadricKernel,
    KernelExpansion,
    fit_hermite,
    fit_hermite_steps,
)
from mfcx._hermite import mercer_indices, mercer_rates
from mfcx._interaction import exact_interaction, expanded_interaction


def _features_1d(sigma: float, s: float, terms: int) -> HermiteFeatures:
    return HermiteFeatures(np.zeros(1), np.array([s]), np.arange(terms)[:, None], GaussianKernel(sigma=sigma, dim=1))


@pytest.mark.parametrize(("sigma", "s"), [(1.0, 1.0), (1.3, 0.8), (0.7, 2.5)])
def test_the_1d_series_is_the_gaussian_kernel(sigma, s):
    f = _features_1d(sigma, s, 160)  # q = 0.87 for the widest measure: 80 terms leave 3e-9
    x = np.linspace(-3 * s, 3 * s, 9)
    z = np.asarray(jax.vmap(f)(jnp.asarray(x[:, None])))
    exact = np.exp(-((x[:, None] - x[None]) ** 2) / (2 * sigma**2))
    np.testing.assert_allclose(z @ z.T, exact, atol=1e-10)


def test_the_eigenfunctions_are_orthonormal_and_the_eigenvalues_are_the_integral_operators():
    """Gauss-Hermite nodes of N(0, s^2): the features over sqrt(lambda) are orthonormal, and the eigenvalues of the
    quadrature's integral operator ``W^1/2 K W^1/2`` (NumPy's dense eigensolver) are the closed form's."""
    sigma, s = 1.0, 1.4
    nodes, weights = np.polynomial.hermite.hermgauss(120)
    x, w = np.sqrt(2.0) * s * nodes, weights / np.sqrt(np.pi)
    kernel = GaussianKernel(sigma=sigma, dim=1)
    lam0, q = mercer_rates(kernel, [s])
    lam = lam0[0] * q[0] ** np.arange(20)
    phi = np.asarray(jax.vmap(_features_1d(sigma, s, 20))(jnp.asarray(x[:, None]))) / np.sqrt(lam)
    np.testing.assert_allclose((phi * w[:, None]).T @ phi, np.eye(20), atol=1e-10)
    k = np.exp(-((x[:, None] - x[None]) ** 2) / (2 * sigma**2))
    op = np.sqrt(w)[:, None] * k * np.sqrt(w)[None]
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(op))[::-1][:12], lam[:12], rtol=1e-8, atol=1e-14)


def test_3d_features_are_the_products_of_the_axes_with_the_largest_eigenvalues():
    kernel = GaussianKernel(alpha=2.0, sigma=1.0)
    scale = np.array([0.8, 1.3, 2.0])
    lam0, q = mercer_rates(kernel, scale)
    idx = mercer_indices(q, 60)
    products = np.prod(lam0 * q**idx, axis=1)
    assert np.all(np.diff(products) <= 1e-15)  # largest first
    every = np.array(np.meshgrid(*[np.arange(12)] * 3, indexing="ij")).reshape(3, -1).T
    assert products[-1] >= np.sort(np.prod(lam0 * q**every, axis=1))[::-1][59] - 1e-15  # the 60 largest of all
    f = HermiteFeatures(np.zeros(3), scale, idx, kernel)
    x = np.random.default_rng(2).normal(size=(50, 3)) * 2
    axes = [np.asarray(jax.vmap(_features_1d(1.0, s, 12))(jnp.asarray(x[:, d : d + 1]))) for d, s in enumerate(scale)]
    product = np.sqrt(2.0) * np.prod([axes[d][:, idx[:, d]] for d in range(3)], axis=0)  # (50, 60)
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(jnp.asarray(x))), product, rtol=1e-12, atol=1e-15)


def test_power_bounds_every_pair_and_the_error_falls_with_r():
    rng = np.random.default_rng(3)
    kernel = GaussianKernel(alpha=1.5, sigma=1.0)
    cloud = rng.normal(size=(3000, 3)) * np.array([1.5, 1.0, 2.0]) + np.array([0.5, -1.0, 3.0])
    x, y = jnp.asarray(cloud[:500]), jnp.asarray(cloud[500:1000])
    errors = []
    for r in (10, 35, 120):
        f = fit_hermite(kernel, cloud, r)
        err = np.abs(np.asarray(jax.vmap(kernel)(x, y) - jnp.sum(jax.vmap(f)(x) * jax.vmap(f)(y), axis=1)))
        px, py = np.asarray(jax.vmap(f.power)(x)), np.asarray(jax.vmap(f.power)(y))
        assert px.min() > -1e-10 and py.min() > -1e-10
        assert np.all(err <= np.sqrt(np.maximum(px, 0) * np.maximum(py, 0)) + 1e-10)
        errors.append(np.sqrt(np.mean(err**2)))
    assert errors[0] > errors[1] > errors[2]
    assert errors[0] > 1e-2  # the bound is exercised


def test_on_a_swarm_a_kernel_width_wide_the_interaction_is_that_of_the_exact_kernel():
    """400 agents of N(m, 1.2^2 I): the expanded interaction against the exact O(N^2) one, within 1 %."""
    rng = np.random.default_rng(4)
    kernel = GaussianKernel(alpha=5.0, sigma=1.0)
    pos = jnp.asarray(rng.normal(size=(400, 3)) * 1.2 + np.array([2.0, 0.0, -1.0]))
    exact = float(exact_interaction(kernel, pos))
    for r, tol in ((20, 0.2), (100, 0.01)):
        approx = float(expanded_interaction(KernelExpansion(fit_hermite(kernel, np.asarray(pos), r)), pos, 1))
        assert abs(approx - exact) <= tol * exact, (r, approx, exact)


def test_the_features_distance_is_bounded_by_the_kernels():
    rng = np.random.default_rng(5)
    kernel = GaussianKernel(alpha=2.0, sigma=0.9)
    f = fit_hermite(kernel, rng.normal(size=(500, 3)), 40)
    assert f.contracted_kernel is kernel
    x, y = jnp.asarray(rng.normal(size=(300, 3)) * 2), jnp.asarray(rng.normal(size=(300, 3)) * 2)
    d_feat = np.sum(np.asarray(jax.vmap(f)(x) - jax.vmap(f)(y)) ** 2, axis=1)
    d_kernel = np.asarray(jax.vmap(kernel)(x, x) - 2 * jax.vmap(kernel)(x, y) + jax.vmap(kernel)(y, y))
    assert np.all(d_feat <= d_kernel + 1e-10)
    assert np.max(d_kernel - d_feat) > 1e-3


def test_per_step_measures_are_each_steps_window():
    rng = np.random.default_rng(6)
    kernel = GaussianKernel()
    pos = rng.normal(size=(50, 6, 3)) * np.linspace(0.5, 2.0, 6)[None, :, None] + np.arange(6)[None, :, None]
    f = fit_hermite_steps(kernel, pos, 30, window=1)
    assert f.stepwise and f.steps == 6 and f.r == 30
    x = jnp.asarray(rng.normal(size=3))
    for k in (1, 4, 6):
        alone = fit_hermite(kernel, pos[:, max(0, k - 2) : k + 1].reshape(-1, 3), 30)
        np.testing.assert_allclose(np.asarray(f.at(x, k)), np.asarray(alone(x)), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match=r"need the time step"):
        f(x)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_far_from_the_measure_the_features_vanish_instead_of_overflowing(dtype):
    f = fit_hermite(GaussianKernel(), np.random.default_rng(7).normal(size=(200, 3)), 120)
    for far in (30.0, 1e3, 1e30):
        z = np.asarray(f(jnp.full(3, far, dtype)))
        assert np.all(np.isfinite(z)) and np.max(np.abs(z)) < 1e-12


def test_hermite_features_refuse_what_they_cannot_represent():
    with pytest.raises(ValueError, match=r"features.type: Hermite features are the Gaussian kernel's"):
        fit_hermite(InverseMultiquadricKernel(), np.zeros((5, 3)), 4)
    with pytest.raises(ValueError, match=r"features.index: expected an \(r, 3\)"):
        HermiteFeatures(np.zeros(3), np.ones(3), np.zeros((4, 2), int), GaussianKernel())
    with pytest.raises(ValueError, match=r"features.index: expected non-negative integer"):
        HermiteFeatures(np.zeros(3), np.ones(3), -np.ones((4, 3), int), GaussianKernel())
    with pytest.raises(ValueError, match=r"features.scale: expected positive"):
        HermiteFeatures(np.zeros(3), np.array([1.0, 0.0, 1.0]), np.zeros((4, 3), int), GaussianKernel())
    with pytest.raises(ValueError, match=r"features.centre, features.scale: expected shape \(5, 3\)"):
        HermiteFeatures(np.zeros((4, 3)), np.ones((4, 3)), np.zeros((5, 4, 3), int), GaussianKernel())
    with pytest.raises(ValueError, match=r"features.r: at most 40 Hermite features in 1-D, got 50"):
        mercer_indices(np.array([0.5]), 50)


# 29 s on 2 cores, by `pytest -m slow`: Hermite features are an option; their refit, folded field, certificate and
# mapped prices are tested by default (below and above), the run directory's refit and reuse with the default
# features (tests/test_refine_runs.py)
@pytest.mark.slow
def test_a_hermite_run_refits_hermite_on_the_swarm_and_reuses_from_its_directory(tmp_path):
    """``features.type = "hermite"``: the prior is the initial cloud's measure on the reference path; a refit (a
    target no expansion meets) gives per-step measures; the run directory stores them and the reuse reads back the
    same map (same arrays, same fingerprint) and solves with it."""
    from mfcx._config import ExpansionConfig
    from mfcx._pipeline import load_run, reuse, solve_config, write_run
    from mfcx._presets import PRESETS, build_problem, with_agents

    cfg = PRESETS["quadrotor"]
    cfg = dataclasses.replace(
        cfg,
        problem=dataclasses.replace(cfg.problem, n=8),
        features=dataclasses.replace(cfg.features, type="hermite", r=20),
        expansion=ExpansionConfig(tol=1e-9, refinements=1, check_every=1),
        solver=dataclasses.replace(
            cfg.solver, max_outer=3, lbfgs=dataclasses.replace(cfg.solver.lbfgs, iterations=3, gd_iterations=2)
        ),
    )
    cfg = with_agents(cfg, 6)
    prior = build_problem(cfg).expansion
    assert isinstance(prior.features, HermiteFeatures) and not prior.features.stepwise and prior.centers is not None
    problem, sol, summary = solve_config(cfg)
    feats = problem.expansion.features
    assert isinstance(feats, HermiteFeatures) and feats.stepwise and feats.steps == 8 and feats.r == 20
    assert summary["expansion"]["refinements"] == 1 and summary["expansion"]["features"] == "HermiteFeatures"
    run = write_run(tmp_path / "run", cfg, problem, sol, summary, force=False, command=["mfcx", "solve"])
    rcfg, rproblem, a, _ = load_run(run)
    got = rproblem.expansion.features
    assert isinstance(got, HermiteFeatures)
    for name in ("centre", "scale", "index"):
        np.testing.assert_array_equal(np.asarray(getattr(got, name)), np.asarray(getattr(feats, name)))
    assert rproblem.expansion.describe() == problem.expansion.describe()
    np.testing.assert_array_equal(a, np.asarray(sol.a))
    rcfg = with_agents(rcfg, 4, 3)
    rsol = reuse(rproblem, a, rproblem.initial.sample(4, 3), rcfg)
    assert np.all(np.isfinite(np.asarray(rsol.states))) and rsol.history


@pytest.mark.parametrize("per_step", [False, True])
def test_the_folded_priced_field_is_the_dot_product_of_the_prices_and_the_features(per_step):
    rng = np.random.default_rng(8)
    kernel = GaussianKernel(alpha=3.0, sigma=1.1)
    pos = rng.normal(size=(300, 4, 3)) * np.array([1.0, 1.5, 0.7]) + np.arange(4)[None, :, None]
    f = fit_hermite_steps(kernel, pos, 35) if per_step else fit_hermite(kernel, pos.reshape(-1, 3), 35)
    a = jnp.asarray(rng.normal(size=(4, 35)))
    priced = f.priced(a)
    xs = jnp.asarray(rng.normal(size=(4, 3)) + 1.0)
    ks = jnp.arange(1, 5)
    plain = jax.jit(jax.vmap(lambda x, k: jnp.dot(a[k - 1], f.at(x, k))))
    np.testing.assert_allclose(np.asarray(priced.along(xs)), np.asarray(plain(xs, ks)), rtol=1e-11, atol=1e-13)
    g_priced = jax.jit(jax.vmap(jax.grad(priced)))(xs, ks)
    g_plain = jax.jit(jax.vmap(jax.grad(lambda x, k: jnp.dot(a[k - 1], f.at(x, k)))))(xs, ks)
    np.testing.assert_allclose(np.asarray(g_priced), np.asarray(g_plain), rtol=1e-10, atol=1e-13)
    # the closed-form derivatives (iLQR's model) against automatic differentiation, in one program (op by op,
    # each primitive compiled on its own: several times slower)
    closed_and_plain = jax.jit(
        lambda x, k: (*priced.derivatives(x, k), jax.hessian(lambda p: jnp.dot(a[k - 1], f.at(p, k)))(x))
    )
    for k in (1, 3):
        grad, hess, plain_hess = closed_and_plain(xs[k - 1], jnp.asarray(k))
        np.testing.assert_allclose(np.asarray(grad), np.asarray(g_plain[k - 1]), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(np.asarray(hess), np.asarray(plain_hess), rtol=1e-10, atol=1e-12)


def test_the_certificate_catches_a_misplaced_measure_and_the_hermite_refit_fixes_it():
    """A Hermite map whose measure sits far from a drifting swarm: the error against the exact O(N^2) interaction is
    large; the refit (per-step measures of the swarm, still Hermite) brings it under the target."""
    from mfcx._refine import expansion_error, refit_expansion
    from test_nystrom import _Problem, _swarm

    kernel = GaussianKernel(alpha=10.0)
    pos = _swarm(80, 6)  # drifts 5 kernel widths along z
    states = np.concatenate([np.zeros((80, 1, 3)), pos], axis=1)
    bad = KernelExpansion(fit_hermite(kernel, np.random.default_rng(0).normal(size=(500, 3)) * 0.5 - [0, 0, 2], 40))
    err_bad = expansion_error(_Problem(kernel, bad), states)
    assert err_bad["interaction_rel_error_max"] > 0.5, err_bad
    refined = refit_expansion(_Problem(kernel, bad), states, 60)
    feats = refined.expansion.features
    assert isinstance(feats, HermiteFeatures) and feats.stepwise and feats.steps == 6 and feats.r == 60
    err_good = expansion_error(refined, states)
    assert err_good["interaction_rel_error_max"] < 0.05 and err_good["pair_rel_error"] < 0.05, err_good


def test_mapped_prices_give_the_same_forces_when_more_eigenfunctions_are_kept():
    """The same measure with more terms keeps the old terms (the largest products first), so it spans the old
    field: the mapped ``a`` gives the same field and forces at positions the map never saw."""
    from mfcx._refine import map_prices
    from test_nystrom import _swarm, assert_same_forces

    rng = np.random.default_rng(9)
    kernel = GaussianKernel(alpha=7.0)
    pos = _swarm(80, 5)
    old = KernelExpansion(fit_hermite_steps(kernel, pos, 20))
    new = KernelExpansion(fit_hermite_steps(kernel, pos, 35))
    for k in range(5):  # the new index sets begin with the old ones
        np.testing.assert_array_equal(np.asarray(new.features.index[k, :20]), np.asarray(old.features.index[k]))
    a = rng.normal(size=(5, 20))
    assert_same_forces(old, a, new, map_prices(old, new, a, pos[:40]), pos[40:])
