"""Exact and expanded interaction terms.

Independent truths: a direct numpy double loop, autodiff of a dense jnp formula, central finite differences,
the hand-written quadratic form 1/2 c^T K_r c, and a finite feature map that represents a polynomial kernel
exactly (so expansion and exact interaction must coincide).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import (
    CustomFeatures,
    CustomKernel,
    GaussianKernel,
    InverseMultiquadricKernel,
    KernelExpansion,
    RandomFourierFeatures,
    exact_interaction,
    exact_interaction_value_and_grad,
    expanded_interaction,
    kernel_relative_error,
    mean_features,
)


def _gauss_np(x, y, alpha=1.0, sigma=1.0):
    return alpha * np.exp(-np.sum((x - y) ** 2) / (2 * sigma**2))


def _imq_np(x, y, alpha=1.0, c=1.0, beta=0.5):
    return alpha * (1 + np.sum((x - y) ** 2) / c**2) ** (-beta)


KERNELS = [
    ("gauss", GaussianKernel(alpha=2.0, sigma=0.9), lambda x, y: _gauss_np(x, y, 2.0, 0.9)),
    ("imq", InverseMultiquadricKernel(alpha=1.5, c=0.7, beta=0.5), lambda x, y: _imq_np(x, y, 1.5, 0.7, 0.5)),
]
KIDS = [k[0] for k in KERNELS]


PAIRS = ["all", "distinct", "unbiased"]


def _double_loop(ref, p, pairs):
    """The pair sum written out: "all" 1/(2N^2) sum_{i,j}; "distinct" 1/(2N^2) sum_{i!=j}; "unbiased" 1/(2N(N-1)) sum_{i!=j}."""
    n = p.shape[0]
    total = 0.0
    for i in range(n):
        for j in range(n):
            if i == j and pairs != "all":
                continue
            total += ref(p[i], p[j])
    norm = n * (n - 1) if pairs == "unbiased" else n * n
    return 0.5 * total / norm


def _dense(kernel, p, pairs):
    n = p.shape[0]
    K = jax.vmap(lambda x: jax.vmap(lambda y: kernel(x, y))(p))(p)
    if pairs == "all":
        return 0.5 * jnp.sum(K) / n**2
    return 0.5 * (jnp.sum(K) - jnp.sum(jnp.diag(K))) / (n * (n - 1) if pairs == "unbiased" else n * n)


def _points(n, dim=3, seed=0):
    return np.random.default_rng(seed).normal(size=(n, dim))


@pytest.mark.parametrize("name,kernel,ref", KERNELS, ids=KIDS)
@pytest.mark.parametrize("pairs", PAIRS)
@pytest.mark.parametrize("n", [2, 5, 9])
def test_exact_vs_double_loop(name, kernel, ref, pairs, n):
    p = _points(n, seed=n)
    got = float(exact_interaction(kernel, jnp.asarray(p), pairs=pairs))
    assert got == pytest.approx(_double_loop(ref, p, pairs), rel=1e-13)


def test_self_pairs_bias_is_alpha_over_2N():
    # every self-pair is K(p, p) = alpha, so "all" - "distinct" = N alpha / (2 N^2) = alpha / (2N) exactly, and
    # "unbiased" = "distinct" * N / (N - 1)
    k = GaussianKernel(alpha=3.0)
    n = 6
    p = jnp.asarray(_points(n, seed=1))
    f_all = float(exact_interaction(k, p))
    f_distinct = float(exact_interaction(k, p, pairs="distinct"))
    f_unbiased = float(exact_interaction(k, p, pairs="unbiased"))
    assert f_all - f_distinct == pytest.approx(3.0 / (2 * n), rel=1e-13)
    assert f_unbiased == pytest.approx(f_distinct * n / (n - 1), rel=1e-14)


def test_pairs_is_checked():
    with pytest.raises(ValueError, match="pairs: expected one of all, distinct, unbiased, got 'none'"):
        exact_interaction(GaussianKernel(), jnp.zeros((3, 3)), pairs="none")


@pytest.mark.parametrize("pairs", PAIRS)
@pytest.mark.parametrize("block", [3, 7, 11, 64])
def test_blocked_equals_unblocked(pairs, block):
    n = 11  # not a multiple of 3 or 7
    k = GaussianKernel(alpha=1.3)
    p = jnp.asarray(_points(n, seed=2) * 1.5)
    ref_v, ref_g = exact_interaction_value_and_grad(k, p, block=1024, pairs=pairs)
    v, g = exact_interaction_value_and_grad(k, p, block=block, pairs=pairs)
    np.testing.assert_allclose(float(v), float(ref_v), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref_g), rtol=1e-12, atol=1e-14)
    gb = jax.grad(lambda q: exact_interaction(k, q, block=block, pairs=pairs))(p)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(ref_g), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("name,kernel,ref", KERNELS, ids=KIDS)
@pytest.mark.parametrize("pairs", PAIRS)
@pytest.mark.parametrize("block", [2, 1024])
def test_grad_vs_dense_autodiff_and_finite_differences(name, kernel, ref, pairs, block):
    n = 7
    p = _points(n, seed=3)
    g = np.asarray(jax.grad(lambda q: exact_interaction(kernel, q, block=block, pairs=pairs))(jnp.asarray(p)))
    g_dense = np.asarray(jax.grad(lambda q: _dense(kernel, q, pairs))(jnp.asarray(p)))
    np.testing.assert_allclose(g, g_dense, rtol=1e-12, atol=1e-15)
    eps = 1e-6
    fd = np.zeros_like(p)
    for i in range(n):
        for d in range(3):
            e = np.zeros_like(p)
            e[i, d] = eps
            fd[i, d] = (_double_loop(ref, p + e, pairs) - _double_loop(ref, p - e, pairs)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)


def test_custom_vjp_composes_with_outer_functions():
    # the cotangent must multiply the stored gradient: d/dp [3 F^2 + sin F] = (6F + cos F) dF/dp
    k = GaussianKernel(alpha=2.0)
    p = jnp.asarray(_points(6, seed=4))

    def outer(fun):
        return lambda q: 3.0 * fun(q) ** 2 + jnp.sin(fun(q))

    g = jax.grad(outer(lambda q: exact_interaction(k, q, block=4)))(p)
    g_dense = jax.grad(outer(lambda q: _dense(k, q, "all")))(p)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_dense), rtol=1e-12, atol=1e-15)
    # and inside jit + vmap over time steps (several position sets)
    ps = jnp.asarray(np.random.default_rng(5).normal(size=(3, 6, 3)))
    weights = jnp.asarray([1.0, -2.0, 0.5])
    total = lambda qs: jnp.sum(weights * jax.vmap(lambda q: exact_interaction(k, q, block=4))(qs))  # noqa: E731
    total_dense = lambda qs: jnp.sum(weights * jax.vmap(lambda q: _dense(k, q, "all"))(qs))  # noqa: E731
    np.testing.assert_allclose(
        np.asarray(jax.jit(jax.grad(total))(ps)), np.asarray(jax.grad(total_dense)(ps)), rtol=1e-12, atol=1e-15
    )


@pytest.mark.parametrize("pairs", PAIRS)
def test_value_and_grad_consistent(pairs):
    k = InverseMultiquadricKernel(alpha=0.8, c=1.2, beta=1.0)
    p = jnp.asarray(_points(8, seed=6))
    v, g = exact_interaction_value_and_grad(k, p, block=3, pairs=pairs)
    v2, g2 = jax.value_and_grad(lambda q: _dense(k, q, pairs))(p)
    assert float(v) == pytest.approx(float(v2), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g2), rtol=1e-12, atol=1e-15)
    assert float(exact_interaction(k, p, block=3, pairs=pairs)) == pytest.approx(float(v), rel=1e-14)


def test_single_agent():
    k = GaussianKernel(alpha=4.0)
    p = jnp.asarray([[0.1, 0.2, 0.3]])
    assert float(exact_interaction(k, p)) == pytest.approx(2.0, rel=1e-15)  # 1/2 * K(p, p)


# ---------------------------------------------------------------- expansion


def _spd(r, seed=0):
    a = np.random.default_rng(seed).normal(size=(r, r))
    return a @ a.T / r + 0.3 * np.eye(r)


@pytest.mark.parametrize("with_centers", [False, True])
def test_expanded_is_half_cKc(with_centers):
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(2), 12, alpha=2.0)
    K = _spd(12)
    rng = np.random.default_rng(7)
    centers = rng.normal(size=(4, 3)) if with_centers else None
    exp = KernelExpansion(feat, K, centers=centers)
    p = rng.normal(size=(9, 3))
    for k in (1, 3) if with_centers else (None,):
        shift = centers[k - 1] if with_centers else 0.0
        zs = np.stack([np.asarray(feat(jnp.asarray(x - shift))) for x in p])
        c = zs.sum(axis=0) / 9
        want = 0.5 * sum(c[a] * K[a, b] * c[b] for a in range(12) for b in range(12))
        np.testing.assert_allclose(np.asarray(mean_features(exp, jnp.asarray(p), k)), c, rtol=1e-12, atol=1e-15)
        assert float(expanded_interaction(exp, jnp.asarray(p), k)) == pytest.approx(want, rel=1e-12)


def _poly_setup():
    # zeta(x) = [1, x, vec(x x^T)], K_r = diag(2, 3 I_3, I_9)  =>  zeta(x)^T K_r zeta(y) = 2 + 3 x.y + (x.y)^2
    def zeta(x):
        return jnp.concatenate([jnp.ones(1), x, jnp.outer(x, x).reshape(-1)])

    feats = CustomFeatures(fn=zeta, n_features=13)
    K_r = np.diag([2.0] + [3.0] * 3 + [1.0] * 9)
    kernel = CustomKernel(fn=lambda x, y: 2.0 + 3.0 * (x @ y) + (x @ y) ** 2)
    return feats, K_r, kernel


@pytest.mark.parametrize("pairs", PAIRS)
def test_exact_feature_map_reproduces_exact_interaction(pairs):
    feats, K_r, kernel = _poly_setup()
    exp = KernelExpansion(feats, K_r)
    p = _points(10, seed=8)
    # the expansion represents the kernel pointwise ...
    x, y = p[0], p[1]
    assert float(exp.kernel(jnp.asarray(x), jnp.asarray(y))) == pytest.approx(2 + 3 * x @ y + (x @ y) ** 2, rel=1e-13)
    # ... so the interactions coincide, under each pairs convention (the expanded form removes the self-pairs
    # zeta_i^T K_r zeta_i itself)
    fe = float(exact_interaction(kernel, jnp.asarray(p), block=4, pairs=pairs))
    fr = float(expanded_interaction(exp, jnp.asarray(p), pairs=pairs))
    assert fr == pytest.approx(fe, rel=1e-12)
    assert fe == pytest.approx(_double_loop(lambda a, b: 2 + 3 * a @ b + (a @ b) ** 2, p, pairs), rel=1e-13)
    # and so do their gradients
    ge = jax.grad(lambda q: exact_interaction(kernel, q, block=4, pairs=pairs))(jnp.asarray(p))
    gr = jax.grad(lambda q: expanded_interaction(exp, q, pairs=pairs))(jnp.asarray(p))
    np.testing.assert_allclose(np.asarray(gr), np.asarray(ge), rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("pairs", PAIRS)
def test_coupled_objective_forms_agree_on_an_exact_expansion(pairs):
    """coupled_objective's "exact" and "expanded" forms, and exact_objective, take the same pairs convention: on a
    problem whose expansion is exact they agree, and they equal a direct sum over the rolled-out positions."""
    import mfcx

    feats, K_r, kernel = _poly_setup()
    problem = mfcx.Problem(
        dynamics=mfcx.DoubleIntegrator(),
        kernel=kernel,
        expansion=KernelExpansion(feats, K_r),
        terminal_cost=mfcx.QuadraticTerminal(alpha3=5.0, target=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)),
        initial=mfcx.GaussianInitial(np.zeros(6), 0.3),
        grid=mfcx.TimeGrid(T=1.0, n=4),
    )
    rng = np.random.default_rng(11)
    x0, theta = jnp.asarray(rng.normal(size=(6, 6))), jnp.asarray(rng.normal(size=(6, 4, 3)))
    j_exact = float(mfcx.coupled_objective(problem, x0, theta, "exact", pairs=pairs))
    j_expanded = float(mfcx.coupled_objective(problem, x0, theta, "expanded", pairs=pairs))
    assert j_expanded == pytest.approx(j_exact, rel=1e-12)
    assert mfcx.exact_objective(problem, x0, theta, pairs=pairs) == pytest.approx(j_exact, rel=1e-14)
    states = np.asarray(jax.vmap(lambda x, th: mfcx.rollout(problem, x, th))(x0, theta))
    private = np.mean([float(mfcx.private_cost(problem, x0[i], theta[i])) for i in range(6)])
    ref = lambda a, b: 2 + 3 * a @ b + (a @ b) ** 2  # noqa: E731
    inter = sum(_double_loop(ref, states[:, k, :3], pairs) for k in range(1, 5))
    assert j_exact == pytest.approx(private + problem.grid.h * inter, rel=1e-12)


def test_kernel_relative_error_zero_for_exact_expansion():
    feats, K_r, kernel = _poly_setup()
    exp = KernelExpansion(feats, K_r)
    pos = np.random.default_rng(9).normal(size=(12, 4, 3))
    out = kernel_relative_error(kernel, exp, jnp.asarray(pos), pairs=500)
    assert set(out) == {
        "pair_rel_error",
        "pair_max_abs_error",
        "interaction_rel_error_mean",
        "interaction_rel_error_max",
    }
    for key, val in out.items():
        assert 0.0 <= val < 1e-12, (key, val)


def _numpy_interaction_rel_errors(pos, feat, alpha):
    rels = []
    for k in range(pos.shape[1]):
        p = pos[:, k]
        d2 = np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1)
        fe = 0.5 * np.mean(alpha * np.exp(-d2 / 2))  # broadcast double sum, self-pairs included
        c = np.mean(np.asarray(jax.vmap(feat)(jnp.asarray(p))), axis=0)
        rels.append(abs(0.5 * c @ c - fe) / abs(fe))
    return np.mean(rels), np.max(rels)


def test_kernel_relative_error_rff_sensible():
    alpha = 5.0
    kernel = GaussianKernel(alpha=alpha)
    pos = np.random.default_rng(10).normal(size=(15, 3, 3))
    errs = {}
    for r in (32, 2048):
        feat = RandomFourierFeatures.sample(jax.random.PRNGKey(r), r, alpha=alpha)
        out = kernel_relative_error(kernel, KernelExpansion(feat), jnp.asarray(pos), pairs=3000, seed=1)
        errs[r] = out
        # per-step interaction errors against a numpy double sum with the same features (N <= max_agents_exact)
        mean, mx = _numpy_interaction_rel_errors(pos, feat, alpha)
        assert out["interaction_rel_error_mean"] == pytest.approx(mean, rel=1e-8)
        assert out["interaction_rel_error_max"] == pytest.approx(mx, rel=1e-8)
        # pairwise errors: the RFF estimator's absolute error is ~ alpha / sqrt(r) (max over 3000 pairs < 6 sd)
        assert 0.0 < out["pair_max_abs_error"] < 6.0 / np.sqrt(r)
        assert 0.0 < out["pair_rel_error"] < 1.0
    # 64x more features: errors about 8x smaller; demand at least 3x
    assert errs[2048]["pair_rel_error"] < errs[32]["pair_rel_error"] / 3
    # zeta(x - m) . zeta(y - m) = alpha/m sum cos(w.(x - y)): centring an RFF expansion changes nothing
    centers = np.random.default_rng(12).normal(size=(3, 3)) * 4
    centred = kernel_relative_error(
        kernel, KernelExpansion(feat, centers=centers), jnp.asarray(pos), pairs=3000, seed=1
    )
    for key in errs[2048]:
        assert centred[key] == pytest.approx(errs[2048][key], rel=1e-8, abs=1e-13)


def test_kernel_relative_error_pairs_against_numpy_with_per_step_features():
    """The pair errors over the sampled (i, j, k) triples against numpy on the same triples, with features of
    their own at every step (a pair measured with another step's map would change them) and more agents than
    the per-step interaction's subsample; the per-step errors against the numpy double sum of that subsample."""
    from mfcx import fit_nystrom_steps
    from mfcx._interaction import same_step_pairs

    alpha, n_agents, n_steps, n_pairs = 3.0, 40, 5, 700
    kernel = GaussianKernel(alpha=alpha)
    rng = np.random.default_rng(21)
    pos = rng.normal(size=(n_agents, n_steps, 3)) + np.arange(n_steps)[None, :, None]  # steps apart in space
    exp = KernelExpansion(fit_nystrom_steps(kernel, pos, 6, seed=0))
    out = kernel_relative_error(kernel, exp, jnp.asarray(pos), pairs=n_pairs, seed=4, max_agents_exact=25)

    gen = np.random.default_rng(4)  # the function's own draws, in its order: the pairs, then the subsample
    i, j, k = same_step_pairs(gen, n_agents, n_steps, n_pairs)
    sub = np.sort(gen.choice(n_agents, 25, replace=False))
    feat = [np.asarray(jax.vmap(lambda x, s=s: exp.zeta(x, s + 1))(jnp.asarray(pos[:, s]))) for s in range(n_steps)]
    approx = np.array([feat[s][a] @ feat[s][b] for a, b, s in zip(i, j, k, strict=True)])
    exact = np.array([_gauss_np(pos[a, s], pos[b, s], alpha) for a, b, s in zip(i, j, k, strict=True)])
    assert out["pair_rel_error"] == pytest.approx(np.linalg.norm(approx - exact) / np.linalg.norm(exact), rel=1e-8)
    assert out["pair_max_abs_error"] == pytest.approx(np.max(np.abs(approx - exact)) / alpha, rel=1e-8)
    assert out["pair_rel_error"] > 1e-3  # six landmarks per step: a measurable error, not a vacuous 0 = 0

    rels = []
    for s in range(n_steps):
        p = pos[sub, s]
        fe = 0.5 * np.mean(alpha * np.exp(-np.sum((p[:, None] - p[None]) ** 2, axis=-1) / 2))
        c = feat[s][sub].mean(axis=0)
        rels.append(abs(0.5 * c @ c - fe) / fe)
    assert out["interaction_rel_error_mean"] == pytest.approx(np.mean(rels), rel=1e-8)
    assert out["interaction_rel_error_max"] == pytest.approx(np.max(rels), rel=1e-8)


def test_kernel_relative_error_needs_two_agents():
    feats, K_r, kernel = _poly_setup()
    with pytest.raises(ValueError, match="positions"):
        kernel_relative_error(kernel, KernelExpansion(feats, K_r), jnp.zeros((1, 2, 3)))
