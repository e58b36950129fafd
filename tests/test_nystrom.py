"""Nystrom features and the expansion's error target (issue 12).

Independent truths: the Nystrom formula ``k(x, Z) K_ZZ^{-1} k(Z, y)`` by a float64 linear solve in numpy, the
Gaussian kernel in closed form, the exact O(N^2) interaction of the same agents (for the certificate), and
expansions that can represent each other exactly (for the map of ``a`` across a change of features).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import GaussianKernel, InverseMultiquadricKernel, KernelExpansion, RandomFourierFeatures
from mfcx._interaction import exact_interaction, expanded_interaction
from mfcx._nystrom import NystromFeatures, fit_nystrom, kmeans_landmarks
from mfcx._refine import consistent_prices, expansion_error, map_prices, refit_expansion


def _gauss(x, y, alpha=1.0, sigma=1.0):
    return alpha * np.exp(-np.sum((x[:, None] - y[None]) ** 2, axis=-1) / (2 * sigma**2))


def test_nystrom_is_the_projection_formula_and_exact_at_the_landmarks():
    rng = np.random.default_rng(0)
    kernel = GaussianKernel(alpha=3.0, sigma=0.8)
    z = rng.normal(size=(12, 3))
    feats = NystromFeatures.from_landmarks(kernel, z)
    x, y = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    got = np.asarray(jax.vmap(feats)(jnp.asarray(x)) @ jax.vmap(feats)(jnp.asarray(y)).T)
    kzz, kxz, kyz = _gauss(z, z, 3.0, 0.8), _gauss(x, z, 3.0, 0.8), _gauss(y, z, 3.0, 0.8)
    np.testing.assert_allclose(got, kxz @ np.linalg.solve(kzz, kyz.T), rtol=1e-8, atol=1e-10)
    at_landmarks = np.asarray(jax.vmap(feats)(jnp.asarray(z)))
    np.testing.assert_allclose(at_landmarks @ at_landmarks.T, kzz, atol=1e-9)


@pytest.mark.parametrize("kernel", [GaussianKernel(alpha=2.0, sigma=1.0), InverseMultiquadricKernel(c=1.5, beta=0.5)])
def test_power_function_bounds_the_error_of_every_pair(kernel):
    """|K(x, y) - zeta(x).zeta(y)| <= sqrt(P(x) P(y)), P = K(x, x) - |zeta(x)|^2 >= 0 (Cauchy-Schwarz in the RKHS)."""
    rng = np.random.default_rng(1)
    feats = NystromFeatures.from_landmarks(kernel, rng.normal(size=(15, 3)) * 1.5)
    x, y = jnp.asarray(rng.normal(size=(400, 3)) * 2), jnp.asarray(rng.normal(size=(400, 3)) * 2)
    err = np.abs(np.asarray(jax.vmap(kernel)(x, y) - jnp.sum(jax.vmap(feats)(x) * jax.vmap(feats)(y), axis=1)))
    px, py = np.asarray(jax.vmap(feats.power)(x)), np.asarray(jax.vmap(feats.power)(y))
    assert px.min() > -1e-10 and py.min() > -1e-10
    assert np.all(err <= np.sqrt(np.maximum(px, 0) * np.maximum(py, 0)) + 1e-10)
    assert err.max() > 1e-3  # the bound is exercised: 15 landmarks do not reproduce the kernel


def test_priced_form_equals_the_dot_product_with_its_gradient():
    rng = np.random.default_rng(2)
    feats = NystromFeatures.from_landmarks(GaussianKernel(alpha=5.0), rng.normal(size=(9, 3)))
    a = jnp.asarray(rng.normal(size=(4, 9)))
    xs = jnp.asarray(rng.normal(size=(4, 3)))
    priced = feats.priced(a)
    ks = jnp.arange(1, 5)
    dot = jax.vmap(lambda x, k: a[k - 1] @ feats(x))
    np.testing.assert_allclose(priced.along(xs), dot(xs, ks), rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(priced)(xs, ks), dot(xs, ks), rtol=1e-12)
    g_priced = jax.vmap(jax.grad(priced))(xs, ks)
    g_dot = jax.vmap(jax.grad(lambda x, k: a[k - 1] @ feats(x)))(xs, ks)
    np.testing.assert_allclose(g_priced, g_dot, rtol=1e-10, atol=1e-12)


def test_kmeans_landmarks_cover_the_cloud_and_the_error_falls_with_r():
    rng = np.random.default_rng(3)
    cloud = rng.normal(size=(3000, 3)) * 1.4
    kernel = GaussianKernel()
    z = kmeans_landmarks(cloud, 40, seed=0)
    assert z.shape == (40, 3) and np.all(np.isfinite(z))
    # the centres sit in the cloud: their mean radius is that of the cloud's points (within 30 %)
    assert abs(np.linalg.norm(z, axis=1).mean() / np.linalg.norm(cloud, axis=1).mean() - 1) < 0.3
    x, y = cloud[:500], cloud[500:1000] * 0.5 + cloud[:500] * 0.5  # near and far pairs of the cloud
    exact = np.exp(-np.sum((x - y) ** 2, axis=1) / 2)
    errs = []
    for r in (20, 60, 150):
        f = fit_nystrom(kernel, cloud, r, seed=0)
        approx = np.sum(np.asarray(jax.vmap(f)(jnp.asarray(x)) * jax.vmap(f)(jnp.asarray(y))), axis=1)
        errs.append(np.linalg.norm(approx - exact) / np.linalg.norm(exact))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.05, errs


@pytest.mark.parametrize("size, m, scale", [(3000, 40, 1.4), (400, 100, 0.05), (120, 120, 30.0)])
def test_kmeans_landmarks_are_scipys_kmeans_plus_plus_centres(size, m, scale):
    """The incremental seeding draws what SciPy's ``kmeans2(minit="++")`` draws, so the centres are SciPy's to the
    last bit (one centre per point included: every point then seeds one)."""
    import warnings

    from scipy.cluster.vq import kmeans2

    cloud = np.random.default_rng(size).normal(size=(size, 3)) * scale
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        centres, labels = kmeans2(cloud, m, iter=30, minit="++", seed=np.random.default_rng(5))
    np.testing.assert_array_equal(kmeans_landmarks(cloud, m, seed=5), centres[np.unique(labels)])


def test_later_steps_landmarks_follow_the_step_before_as_well_as_their_own_kmeans():
    """Each later step's landmarks start from the step before's (``follow`` Lloyd iterations): against every step's
    own k-means++ start and 30 iterations (``follow = 0``) they place the centres as well (the k-means distortion of
    each step's positions within 10 %, the worst step's and the mean) and the expansion is as accurate along the
    swarm (the exact O(N^2) interaction, every step; the sampled pairs)."""
    from scipy.cluster.vq import vq

    from mfcx import fit_nystrom_steps, kernel_relative_error

    kernel = GaussianKernel(alpha=10.0)
    pos = _swarm(300, 16, seed=7)
    own = fit_nystrom_steps(kernel, pos, 40, seed=3)
    followed = fit_nystrom_steps(kernel, pos, 40, seed=3, follow=10)
    np.testing.assert_array_equal(followed.landmarks[0], own.landmarks[0])  # the first step: its own k-means++
    assert not np.array_equal(followed.landmarks[1], own.landmarks[1])

    def distortion(z, k):  # the mean squared distance of steps k-2..k+2's positions to their nearest landmark
        pts = pos[:, max(0, k - 2) : k + 3].reshape(-1, 3)
        return np.mean(vq(pts, np.asarray(z, np.float64))[1] ** 2)

    ratio = np.array([distortion(followed.landmarks[k], k) / distortion(own.landmarks[k], k) for k in range(16)])
    assert ratio.max() < 1.1 and ratio.mean() < 1.03, ratio
    err_own = kernel_relative_error(kernel, KernelExpansion(own), pos, seed=0)
    err_followed = kernel_relative_error(kernel, KernelExpansion(followed), pos, seed=0)
    for key in ("interaction_rel_error_max", "interaction_rel_error_mean", "pair_rel_error"):
        assert err_followed[key] < 1.25 * err_own[key] + 1e-3, (key, err_followed, err_own)
    with pytest.raises(ValueError, match="follow: expected an integer >= 0"):
        fit_nystrom_steps(kernel, pos, 40, follow=-1)


def test_a_step_whose_followed_clusters_end_empty_gets_its_own_kmeans():
    """A swarm that jumps 20 kernel widths a step (each step's cloud alone, ``window = 0``) leaves the step before's
    centres far from every point but the nearest few: those clusters end empty, and the step's landmarks are its
    own k-means++ ones, as with ``follow = 0``, not the followed centres refilled at random."""
    from mfcx import fit_nystrom_steps

    kernel = GaussianKernel(alpha=10.0)
    pos = _swarm(40, 5, seed=8) + np.arange(5)[None, :, None] * np.array([20.0, 0.0, 0.0])
    own = fit_nystrom_steps(kernel, pos, 30, seed=2, window=0)
    followed = fit_nystrom_steps(kernel, pos, 30, seed=2, window=0, follow=10)
    np.testing.assert_array_equal(followed.landmarks, own.landmarks)
    # the step's own centres sit among its own points (within 3 kernel widths of one), every step
    for k in range(5):
        d = np.linalg.norm(np.asarray(followed.landmarks[k])[:, None] - pos[None, :, k], axis=-1).min(axis=1)
        assert d.max() < 3.0


def _swarm(n_agents=60, n_steps=6, seed=4):
    """Positions of a swarm that drifts along z and spreads: (N, n, 3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, n_steps + 1) / n_steps
    base = rng.normal(size=(n_agents, 1, 3)) * (1.0 + 0.3 * t[None, :, None])
    return base + np.array([0.0, 0.0, 5.0]) * t[None, :, None]


class _Positions3:
    position_dim = 3  # the state's first three coordinates are the position


@dataclasses.dataclass(frozen=True)
class _Problem:
    """What the error target needs of a problem: its kernel, expansion and the dynamics' position dimension."""

    kernel: object
    expansion: KernelExpansion
    dynamics: object = _Positions3()

    @property
    def r(self) -> int:
        return self.expansion.r


def test_certificate_catches_a_bad_expansion_and_the_refit_fixes_it():
    pos = _swarm()
    states = np.concatenate([np.zeros((pos.shape[0], 1, 3)), pos], axis=1)  # step 0, then steps 1..n
    kernel = GaussianKernel(alpha=10.0)
    bad = KernelExpansion(RandomFourierFeatures.sample(jax.random.PRNGKey(0), 4, alpha=10.0))
    err_bad = expansion_error(_Problem(kernel, bad), states)
    # the measure is the exact O(N^2) one: recompute one step by hand
    k = 3
    exact = 0.5 * _gauss(pos[:, k], pos[:, k], 10.0).mean()
    assert float(exact_interaction(kernel, jnp.asarray(pos[:, k]))) == pytest.approx(exact, rel=1e-10)
    approx = float(expanded_interaction(bad, jnp.asarray(pos[:, k]), k + 1))
    assert err_bad["interaction_rel_error_max"] >= abs(approx - exact) / exact - 1e-12
    assert err_bad["interaction_rel_error_max"] > 0.2
    refined = refit_expansion(_Problem(kernel, bad), states, 60)
    feats = refined.expansion.features
    assert isinstance(feats, NystromFeatures) and feats.stepwise and refined.expansion.centers is None
    assert feats.landmarks.shape == (pos.shape[1], 60, 3)  # r = 60 at every step
    err_good = expansion_error(refined, states)
    assert err_good["interaction_rel_error_max"] < 0.02 and err_good["pair_rel_error"] < 0.05, err_good


def test_mapped_prices_give_the_same_forces_across_a_change_of_features():
    """New landmarks that contain the old ones (shifted with the centres) span the old field exactly: the mapped
    a gives the same field and forces at positions the map never saw."""
    rng = np.random.default_rng(5)
    kernel = GaussianKernel(alpha=7.0)
    pos = _swarm(80, 5)
    old_centres = pos.mean(axis=0) + rng.normal(size=(5, 3)) * 0.3
    delta = np.array([0.4, -0.2, 0.1])
    z_old = kmeans_landmarks((pos - old_centres).reshape(-1, 3), 25, seed=1)
    z_new = np.concatenate([z_old - delta, rng.normal(size=(15, 3)) * 2])
    old = KernelExpansion(NystromFeatures.from_landmarks(kernel, z_old), None, old_centres)
    new = KernelExpansion(NystromFeatures.from_landmarks(kernel, z_new), None, old_centres + delta)
    a = rng.normal(size=(5, 25))
    a_new = map_prices(old, new, a, pos[:40])
    assert a_new.shape == (5, 40)
    assert_same_forces(old, a, new, a_new, pos[40:])


def assert_same_forces(old, a, new, a_new, held, rtol=1e-6):
    """The priced fields ``old`` with ``a`` and ``new`` with ``a_new`` and their gradients (the forces) agree at the
    positions ``held`` (N, n, dim), every step."""
    ks = jnp.arange(1, held.shape[1] + 1)

    def field_and_force(exp, prices):
        priced = exp.priced(jnp.asarray(prices))
        return jax.vmap(lambda xs: jax.vmap(jax.value_and_grad(priced))(xs, ks))(jnp.asarray(held))

    (f_old, g_old), (f_new, g_new) = field_and_force(old, a), field_and_force(new, a_new)
    np.testing.assert_allclose(f_new, f_old, rtol=rtol, atol=0.1 * rtol * np.abs(f_old).max())
    np.testing.assert_allclose(g_new, g_old, rtol=rtol, atol=0.1 * rtol * np.abs(g_old).max())


def _float32(module):
    return jax.tree.map(lambda x: x.astype(jnp.float32) if eqx.is_inexact_array(x) else x, module)


def _few_agents_many_landmarks():
    """A refit's situation at small N: 20 agents, 100 landmarks per step on their own positions (so fewer field
    rows than prices at every step, and nearly coincident landmarks), old prices ``K_r c`` of a prior expansion."""
    kernel = GaussianKernel(alpha=7.0)
    pos = _swarm(20, 6)
    old = KernelExpansion(fit_nystrom(kernel, _swarm(400, 1).reshape(-1, 3), 60, 0, float32_values=True))
    states = np.concatenate([np.zeros((20, 1, 3)), pos], axis=1)
    new = refit_expansion(_Problem(kernel, old), states, 100).expansion
    return pos, old, new, consistent_prices(old, pos)


def _field(expansion, prices, pos):
    priced = expansion.priced(jnp.asarray(prices, expansion.features.W.dtype))
    ks = jnp.arange(1, pos.shape[1] + 1)
    x = jnp.asarray(pos, expansion.features.W.dtype)
    return jax.vmap(lambda xs: jax.vmap(jax.value_and_grad(priced))(xs, ks))(x)


def test_mapped_prices_in_float32_are_those_of_float64():
    """The map's rows in float32 (a CLI session) give the prices of the same map in float64: the float32 normal
    equations it used to solve made the field's free directions noise (norm 203 against 1.09 here; quad-20's first
    refit: a dual residual of 1.1e5)."""
    pos, old, new, a = _few_agents_many_landmarks()
    want = map_prices(old, new, a, pos)
    old32, new32 = _float32(old), _float32(new)
    got = map_prices(old32, new32, a.astype(np.float32), pos.astype(np.float32))
    assert np.linalg.norm(got) == pytest.approx(np.linalg.norm(want), rel=0.05)
    (f_old, g_old), (f_new, g_new) = _field(old32, a, pos), _field(new32, got, pos)
    np.testing.assert_allclose(f_new, f_old, atol=1e-5 * np.abs(f_old).max())
    np.testing.assert_allclose(g_new, g_old, atol=1e-5 * np.abs(g_old).max())


@pytest.mark.parametrize("twins", [False, True])
def test_the_maps_normal_equations_are_the_truncated_svd_of_each_step(twins, monkeypatch):
    """float32 rows, more rows than prices: the map's eigen-decomposition of every step's Gram at once keeps what
    LAPACK's truncated SVD of each step's rows keeps (the same cut), with rows of full rank (60 agents: 240 rows,
    100 prices) and without (40 agents in 20 pairs at the same positions: 160 rows of rank 80 at most)."""
    import mfcx._refine as refine

    kernel = GaussianKernel(alpha=7.0)
    pos = _swarm(20 if twins else 60, 6)
    pos = np.concatenate([pos, pos]) if twins else pos
    pos = pos.astype(np.float32)
    agents = pos.shape[0]
    old = _float32(KernelExpansion(fit_nystrom(kernel, _swarm(400, 1).reshape(-1, 3), 60, 0, float32_values=True)))
    states = np.concatenate([np.zeros((agents, 1, 3)), pos], axis=1)
    new = _float32(refit_expansion(_Problem(kernel, old), states, 100).expansion)
    a, prior = consistent_prices(old, pos) * 1.3, consistent_prices(new, pos)
    got = map_prices(old, new, a, pos, prior=prior)
    monkeypatch.setattr(refine, "GRAM_FLOOR", 1.0)  # every cut below it: each step's own least squares
    want = map_prices(old, new, a, pos, prior=prior)
    # to the round-off of the normal equations, which square the kept directions' condition (1e-8 of the largest
    # price here; a wrong cut, noise directions kept or real ones dropped, moves prices by their own size)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-7 * np.abs(want).max())
    assert np.abs(got - prior).max() > 1e-3 * np.abs(want).max()  # the rows moved the prices


def test_the_directions_the_field_leaves_free_keep_the_prior():
    """Fewer rows than prices: the mapped prices reproduce the old field and forces at the agents, and their
    change from the prior lies in the rows' span, so moving the prior along a direction the agents cannot feel
    moves the prices by exactly that direction."""
    pos, old, new, a = _few_agents_many_landmarks()
    prior = consistent_prices(new, pos)
    got = map_prices(old, new, a, pos, prior=prior)
    (f_old, g_old), (f_new, g_new) = _field(old, a, pos), _field(new, got, pos)
    np.testing.assert_allclose(f_new, f_old, atol=1e-9 * np.abs(f_old).max())
    np.testing.assert_allclose(g_new, g_old, atol=1e-9 * np.abs(g_old).max())
    # a direction no agent feels at step 1: orthogonal to its features and their Jacobians there
    rows = np.concatenate(
        [
            np.concatenate([new.zeta(p, 1)[None], np.asarray(jax.jacfwd(lambda q: new.zeta(q, 1))(p)).T])
            for p in pos[:, 0]
        ]
    )
    free = np.linalg.svd(rows)[2][-1]
    assert np.abs(rows @ free).max() < 1e-10
    moved = map_prices(old, new, a, pos, prior=prior + np.outer(np.eye(pos.shape[1])[0], free))
    np.testing.assert_allclose(moved - got, np.outer(np.eye(pos.shape[1])[0], free), atol=1e-9)


def test_per_step_landmarks_use_each_steps_own_set():
    """Step k's features are the Nystrom map of step k's landmarks, in the expansion, its priced form and its
    power function."""
    rng = np.random.default_rng(6)
    kernel = GaussianKernel(alpha=2.0)
    z = rng.normal(size=(3, 7, 3)) + np.array([0.0, 0.0, 2.0]) * np.arange(3)[:, None, None]
    feats = NystromFeatures.from_landmarks(kernel, z)
    assert feats.stepwise and feats.steps == 3 and feats.m == 7
    exp = KernelExpansion(feats)
    x, y = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
    a = jnp.asarray(rng.normal(size=(3, 7)))
    for k in (1, 2, 3):
        one = NystromFeatures.from_landmarks(kernel, z[k - 1])
        np.testing.assert_allclose(exp.zeta(x, k), one(x), rtol=1e-12)
        np.testing.assert_allclose(exp.kernel(x, y, k), one(x) @ one(y), rtol=1e-12)
        np.testing.assert_allclose(exp.priced(a)(x, k), a[k - 1] @ one(x), rtol=1e-12)
        np.testing.assert_allclose(feats.power(x, k), one.power(x), rtol=1e-10, atol=1e-14)
    xs = jnp.asarray(rng.normal(size=(3, 3)))
    np.testing.assert_allclose(exp.priced(a).along(xs), [a[k] @ exp.zeta(xs[k], k + 1) for k in range(3)], rtol=1e-12)
    with pytest.raises(ValueError, match="need the time step"):
        feats(x)


def test_nystrom_refuses_bad_landmarks():
    kernel = GaussianKernel()
    with pytest.raises(ValueError, match=r"features\.landmarks"):
        NystromFeatures.from_landmarks(kernel, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"features\.landmarks"):
        NystromFeatures.from_landmarks(kernel, np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match=r"features\.r: expected at most 5"):
        kmeans_landmarks(np.zeros((5, 3)), 8)
    with pytest.raises(ValueError, match=r"features\.W"):
        NystromFeatures(jnp.zeros((4, 3)), jnp.zeros((4, 5)), kernel)


def _priced_fields():
    """Every priced field with derivatives of its own (and the autodiff default, for a non-radial kernel and
    random Fourier features): (name, field, number of steps)."""
    from mfcx import CustomKernel, NeuralFeatures

    rng = np.random.default_rng(11)
    n = 4
    gauss = GaussianKernel(alpha=40.0, sigma=0.9)
    imq = InverseMultiquadricKernel(c=1.5, beta=0.5)
    shared = NystromFeatures.from_landmarks(gauss, rng.normal(size=(9, 3)))
    per_step = NystromFeatures.from_landmarks(gauss, rng.normal(size=(n, 9, 3)))
    custom = CustomKernel(fn=lambda x, y: jnp.exp(-jnp.sum(jnp.abs(x - y) ** 1.5)) * (1 + x @ y / 9))
    net = NeuralFeatures.init(jax.random.PRNGKey(3), dim=3, hidden=7, r=5)
    net = NeuralFeatures(net.w1, jnp.asarray(rng.normal(size=7)), net.w2, net.b2, activation="softplus")
    rff = RandomFourierFeatures.sample(jax.random.PRNGKey(4), r=16, dim=3, sigma=1.0, alpha=3.0)
    centres = jnp.asarray(rng.normal(size=(n, 3)))
    fields = [
        ("nystrom-gauss", shared),
        ("nystrom-per-step", per_step),
        ("nystrom-imq", NystromFeatures.from_landmarks(imq, rng.normal(size=(8, 3)))),
        ("nystrom-custom-kernel", NystromFeatures.from_landmarks(custom, rng.normal(size=(6, 3)))),
        ("network", net),
        ("network-tanh", NeuralFeatures.init(jax.random.PRNGKey(5), dim=3, hidden=6, r=4)),
        ("rff", rff),
    ]
    out = []
    for name, feats in fields:
        a = jnp.asarray(rng.normal(size=(n, feats.r)) * 5)
        out.append((name, feats.priced(a)))
        if name in ("nystrom-gauss", "network"):  # on a reference path: CentredPrices forwards the shift
            out.append((f"{name}-centred", KernelExpansion(feats, centers=centres).priced(a)))
    return out, n


@pytest.mark.parametrize("index", range(9))
def test_priced_derivatives_equal_automatic_differentiation(index):
    """The closed-form gradient and Hessian of a priced field (what iLQR's model takes) equal jax.grad and
    jax.hessian of the same field, at every step, far from and near its landmarks."""
    fields, n = _priced_fields()
    assert len(fields) == 9
    name, priced = fields[index]
    rng = np.random.default_rng(index)
    # one program for both (op by op, each primitive compiled and dispatched on its own: several times slower)
    both = jax.jit(lambda x, k: (*priced.derivatives(x, k), jax.grad(priced)(x, k), jax.hessian(priced)(x, k)))
    for k in range(1, n + 1):
        for x in rng.normal(size=(5, 3)) * 1.5:
            g, H, g_ref, H_ref = both(jnp.asarray(x), jnp.asarray(k))
            scale = float(jnp.max(jnp.abs(H_ref))) + float(jnp.max(jnp.abs(g_ref)))
            np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-11, atol=1e-13 * scale, err_msg=name)
            np.testing.assert_allclose(np.asarray(H), np.asarray(H_ref), rtol=1e-11, atol=1e-13 * scale, err_msg=name)
            np.testing.assert_allclose(np.asarray(H), np.asarray(H).T, rtol=0, atol=1e-13 * scale, err_msg=name)
