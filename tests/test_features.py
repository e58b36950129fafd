"""Feature maps and kernel expansions.

Independent truths: the Gaussian kernel in closed form, the Monte-Carlo error law 1/sqrt(r) of random Fourier
features, numpy evaluation of the expansion formulas, a round trip through a file, and (for the shipped
weights) fresh held-out samples that the fit never saw.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfcx import CustomFeatures, GaussianKernel, KernelExpansion, NeuralFeatures, RandomFourierFeatures
from mfcx._presets import shipped_weights_path

# ---------------------------------------------------------------- random Fourier features


def _pairs(n, dim=3, seed=123, scale=1.0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, dim)) * scale, rng.normal(size=(n, dim)) * scale


@eqx.filter_jit
def _products(feat, x, y):
    return jnp.sum(jax.vmap(feat)(x) * jax.vmap(feat)(y), axis=1)


def _rff_products(feat, x, y):
    return np.asarray(_products(feat, jnp.asarray(x), jnp.asarray(y)))


def _gauss(x, y, alpha=1.0, sigma=1.0):
    return alpha * np.exp(-np.sum((x - y) ** 2, axis=-1) / (2 * sigma**2))


def test_rff_error_falls_like_inverse_sqrt_r():
    x, y = _pairs(300)  # fixed pairs; |x - y| ~ sqrt(6): kernel values spread over (0, 1]
    exact = _gauss(x, y)
    rs = (64, 256, 1024, 4096)
    seeds = range(6)
    rms = []
    for r in rs:
        mse = [
            np.mean((_rff_products(RandomFourierFeatures.sample(jax.random.PRNGKey(s), r), x, y) - exact) ** 2)
            for s in seeds
        ]
        rms.append(np.sqrt(np.mean(mse)))
    slope = np.polyfit(np.log(rs), np.log(rms), 1)[0]
    assert -0.65 <= slope <= -0.35, (slope, rms)
    # the absolute level: Var(cos(w.d)) <= 1/2, so the RMS error is at most sqrt(1/r) (m = r/2 frequencies)
    for r, e in zip(rs, rms, strict=True):
        assert e <= 1.0 / np.sqrt(r) * 1.2


def test_rff_is_the_cosine_estimator():
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(3), 64, alpha=2.0)
    w = np.asarray(feat.omega)
    assert w.shape == (32, 3) and feat.r == 64 and feat.dim == 3
    x, y = _pairs(10, seed=5)
    want = 2.0 / 32 * np.sum(np.cos((x - y) @ w.T), axis=1)
    np.testing.assert_allclose(_rff_products(feat, x, y), want, rtol=1e-12, atol=1e-13)
    # zeta(x).zeta(x) = alpha exactly (cos^2 + sin^2 = 1)
    np.testing.assert_allclose(_rff_products(feat, x, x), 2.0, rtol=1e-13)


@pytest.mark.parametrize("alpha,sigma", [(1.0, 1.0), (5e4, 1.0), (3.0, 0.5), (0.2, 2.0)])
def test_rff_alpha_sigma_scaling(alpha, sigma):
    key = jax.random.PRNGKey(11)
    r = 8192
    feat = RandomFourierFeatures.sample(key, r, alpha=alpha, sigma=sigma)
    # frequencies are N(0, sigma^-2 I)
    w = np.asarray(feat.omega)
    assert np.std(w * sigma) == pytest.approx(1.0, abs=0.03)
    # features scale with sqrt(alpha) for the same key
    base = RandomFourierFeatures.sample(key, r, alpha=1.0, sigma=sigma)
    xq = jnp.asarray([0.3, -0.2, 1.1])
    np.testing.assert_allclose(np.asarray(feat(xq)), np.sqrt(alpha) * np.asarray(base(xq)), rtol=1e-13)
    # and approximate alpha * exp(-|x-y|^2 / (2 sigma^2)): RMS error <= alpha * sqrt(1/r) * 1.5 (~4.5 sigma margin
    # on a single seed is not needed: 1/sqrt(r) is already an upper bound of the standard deviation)
    x, y = _pairs(200, seed=9, scale=sigma)
    err = _rff_products(feat, x, y) - _gauss(x, y, alpha, sigma)
    assert np.sqrt(np.mean(err**2)) <= alpha * 1.5 / np.sqrt(r)
    # a wrong sigma would be far off: the estimate does depend on sigma
    wrong = _gauss(x, y, alpha, 2 * sigma)
    assert np.sqrt(np.mean((_rff_products(feat, x, y) - wrong) ** 2)) > 10 * alpha / np.sqrt(r)


@pytest.mark.parametrize("r", [3, 0, 1])
def test_rff_rejects_bad_r(r):
    with pytest.raises(ValueError, match=re.escape("features.r")):
        RandomFourierFeatures.sample(jax.random.PRNGKey(0), r)


# ---------------------------------------------------------------- KernelExpansion


def _spd(r, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(r, r))
    return a @ a.T / r + 0.5 * np.eye(r)


def test_expansion_with_spd_K_r():
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(1), 16)
    K = _spd(16)
    exp = KernelExpansion(feat, K)
    rng = np.random.default_rng(2)
    for _ in range(4):
        x, y = rng.normal(size=3), rng.normal(size=3)
        zx, zy = np.asarray(feat(jnp.asarray(x))), np.asarray(feat(jnp.asarray(y)))
        want = sum(zx[i] * K[i, j] * zy[j] for i in range(16) for j in range(16))
        assert float(exp.kernel(jnp.asarray(x), jnp.asarray(y))) == pytest.approx(want, rel=1e-12)
    # default K_r is the identity
    ident = KernelExpansion(feat)
    np.testing.assert_array_equal(np.asarray(ident.K_r), np.eye(16))
    assert exp.r == 16 and exp.dim == 3


def test_expansion_centers():
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(4), 8)
    rng = np.random.default_rng(3)
    centers = rng.normal(size=(5, 3))
    exp = KernelExpansion(feat, centers=centers)
    x, y = rng.normal(size=3), rng.normal(size=3)
    for k in range(1, 6):  # 1-based time steps
        np.testing.assert_allclose(
            np.asarray(exp.zeta(jnp.asarray(x), k)), np.asarray(feat(jnp.asarray(x - centers[k - 1]))), rtol=1e-14
        )
        want = np.asarray(feat(jnp.asarray(x - centers[k - 1]))) @ np.asarray(feat(jnp.asarray(y - centers[k - 1])))
        assert float(exp.kernel(jnp.asarray(x), jnp.asarray(y), k)) == pytest.approx(want, rel=1e-12)
    # k = None: uncentred
    np.testing.assert_allclose(np.asarray(exp.zeta(jnp.asarray(x))), np.asarray(feat(jnp.asarray(x))), rtol=1e-14)
    # a traced k works too (as inside a scan)
    got = jax.jit(lambda kk: exp.zeta(jnp.asarray(x), kk))(jnp.asarray(3))
    np.testing.assert_allclose(np.asarray(got), np.asarray(feat(jnp.asarray(x - centers[2]))), rtol=1e-14)


@pytest.mark.parametrize(
    "bad",
    [
        np.diag([1.0, 1.0, -0.5, 1.0]),  # symmetric, indefinite
        np.zeros((4, 4)),  # singular
        np.eye(4) + np.triu(np.ones((4, 4)), 1) * 0.3,  # non-symmetric
        np.eye(3),  # wrong size
        np.eye(4) * np.nan,  # non-finite
    ],
    ids=["indefinite", "singular", "nonsymmetric", "wrong-size", "nan"],
)
def test_expansion_rejects_bad_K_r(bad):
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 4)
    with pytest.raises(ValueError, match="K_r"):
        KernelExpansion(feat, bad)


def test_expansion_rejects_bad_centers():
    feat = RandomFourierFeatures.sample(jax.random.PRNGKey(0), 4)
    with pytest.raises(ValueError, match="centers"):
        KernelExpansion(feat, centers=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="centers"):
        KernelExpansion(feat, centers=np.full((5, 3), np.inf))


# ---------------------------------------------------------------- NeuralFeatures


def test_neural_features_formula():
    nf = NeuralFeatures.init(jax.random.PRNGKey(0), dim=3, hidden=7, r=5)
    assert nf.r == 5 and nf.dim == 3 and nf.hidden == 7
    x = np.array([0.2, -0.4, 1.0])
    w1, b1, w2, b2 = (np.asarray(a) for a in (nf.w1, nf.b1, nf.w2, nf.b2))
    np.testing.assert_allclose(np.asarray(nf(jnp.asarray(x))), w2 @ np.tanh(w1 @ x + b1) + b2, rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(nf.with_scale(3.0)(jnp.asarray(x))), 3.0 * (w2 @ np.tanh(w1 @ x + b1) + b2), rtol=1e-13
    )


@pytest.mark.parametrize("activation", ["tanh", "softplus"])
def test_neural_features_save_load_round_trip(tmp_path, activation):
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    nf = NeuralFeatures.init(k1, dim=3, hidden=11, r=6, activation=activation)
    # non-zero biases so that they are exercised
    nf = NeuralFeatures(
        nf.w1,
        jax.random.normal(k2, (11,)),
        nf.w2,
        jnp.linspace(-1, 1, 6),
        activation=activation,
        lower=(-8.0, -8.0, -3.0),
        upper=(8.0, 8.0, 10.0),
    )
    path = tmp_path / "feat.npz"
    nf.save(path, report={"val_loss": 1e-3})
    back = NeuralFeatures.load(path)
    assert back.activation == activation
    assert back.lower == (-8.0, -8.0, -3.0) and back.upper == (8.0, 8.0, 10.0)
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(20, 3)) * 3)
    np.testing.assert_array_equal(np.asarray(jax.vmap(back)(xs)), np.asarray(jax.vmap(nf)(xs)))
    scaled = NeuralFeatures.load(path, scale=4.0)
    np.testing.assert_allclose(np.asarray(jax.vmap(scaled)(xs)), 4.0 * np.asarray(jax.vmap(nf)(xs)), rtol=1e-14)
    # the file stores the normalised network: saving a scaled one and loading it gives the unscaled outputs
    nf.with_scale(9.0).save(tmp_path / "scaled.npz")
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(NeuralFeatures.load(tmp_path / "scaled.npz"))(xs)), np.asarray(jax.vmap(nf)(xs))
    )


def test_neural_features_load_refuses_other_format(tmp_path):
    from mfcx import _io

    _io.write_npz(tmp_path / "x.npz", {"w1": np.zeros((2, 3))}, {"format": "something-else", "version": 1})
    with pytest.raises(ValueError, match="format"):
        NeuralFeatures.load(tmp_path / "x.npz")


def test_neural_features_bad_shapes():
    with pytest.raises(ValueError, match="features"):
        NeuralFeatures(jnp.zeros((4, 3)), jnp.zeros(5), jnp.zeros((2, 4)), jnp.zeros(2))
    with pytest.raises(ValueError, match=re.escape("features.activation")):
        NeuralFeatures(jnp.zeros((4, 3)), jnp.zeros(4), jnp.zeros((2, 4)), jnp.zeros(2), activation="relu6")


# ---------------------------------------------------------------- CustomFeatures


def test_custom_features():
    cf = CustomFeatures(fn=lambda x: jnp.concatenate([x, x**2]), n_features=6)
    assert cf.r == 6 and cf.dim == 3
    np.testing.assert_allclose(np.asarray(cf(jnp.asarray([1.0, 2.0, -3.0]))), [1, 2, -3, 1, 4, 9])
    cf2 = CustomFeatures(fn=lambda x: jnp.stack([x[0] * x[1]]), n_features=1, position_dim=2)
    assert cf2.dim == 2 and float(cf2(jnp.asarray([2.0, 3.0]))[0]) == 6.0


@pytest.mark.parametrize(
    "fn,r,pdim",
    [
        (lambda x: jnp.concatenate([x, x**2]), 5, 3),  # wrong r
        (lambda x: jnp.outer(x, x), 9, 3),  # 2-D output
        (lambda x: x[:4], 4, 3),  # truncated by slicing: shape (3,)
        (lambda x: x @ jnp.ones((4, 2)), 2, 3),  # fails to trace with dim 3
    ],
)
def test_custom_features_shape_check(fn, r, pdim):
    with pytest.raises(ValueError, match=re.escape("features.fn")):
        CustomFeatures(fn=fn, n_features=r, position_dim=pdim)


# ---------------------------------------------------------------- shipped weights


@pytest.mark.parametrize("centred", [True, False], ids=["centred", "workspace"])
def test_shipped_weights_fit_the_gaussian_kernel(centred):
    """The shipped network must fit exp(-|x-y|^2/2) on its fit box to the paper's validation loss (7.70e-3).

    Fails (does not skip) when the file is missing: the package must ship it.
    """
    path = shipped_weights_path(centred)
    assert path.is_file(), f"shipped weights missing: {path}"
    nf = NeuralFeatures.load(path)
    assert nf.dim == 3
    lo, hi = np.asarray(nf.lower, dtype=float), np.asarray(nf.upper, dtype=float)
    assert lo.shape == (3,) and hi.shape == (3,) and np.all(hi > lo), (nf.lower, nf.upper)
    rng = np.random.default_rng(20240917)  # fresh draw, not the fit's samples
    n = 20_000
    x = rng.uniform(lo, hi, size=(n, 3))
    y = rng.uniform(lo, hi, size=(n, 3))
    exact = _gauss(x, y)
    approx = np.asarray(jnp.sum(jax.vmap(nf)(jnp.asarray(x)) * jax.vmap(nf)(jnp.asarray(y)), axis=1))
    mse = float(np.mean((approx - exact) ** 2))
    baseline = float(np.mean(exact**2))  # the MSE of predicting zero everywhere
    assert mse <= 7.7e-3, mse
    assert mse < baseline, (mse, baseline)
    # also near the diagonal (pairs at distance <= 1), where the kernel is large and matters most
    y2 = np.clip(x + rng.normal(size=(n, 3)) * 0.5, lo, hi)
    approx2 = np.asarray(jnp.sum(jax.vmap(nf)(jnp.asarray(x)) * jax.vmap(nf)(jnp.asarray(y2)), axis=1))
    assert float(np.mean((approx2 - _gauss(x, y2)) ** 2)) < float(np.mean(_gauss(x, y2) ** 2))


def test_gaussian_kernel_normalised_is_the_fit_target():
    # the shipped weights are fitted to the normalised kernel; scale sqrt(alpha1) restores alpha1 K
    k = GaussianKernel(alpha=5e4)
    x, y = np.array([0.0, 1.0, 2.0]), np.array([0.5, 0.5, 0.5])
    assert float(k.normalised()(jnp.asarray(x), jnp.asarray(y))) == pytest.approx(_gauss(x, y), rel=1e-14)


def test_swarm_pairs_are_two_agents_of_one_step_about_its_centre():
    from mfcx import swarm_pairs

    agents, steps = 7, 5
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(steps, 3))
    # agent i at step k sits at centers[k] + (i, k, 0): a pair's offsets name its agents and its step
    pos = centers[None] + np.stack(
        [*np.meshgrid(np.arange(agents), np.arange(steps), indexing="ij"), np.zeros((agents, steps))], -1
    )
    x, y = swarm_pairs(pos, 4000, centers=centers, local_fraction=0.25, local_sigma=0.3, seed=1)
    n_local = 1000
    np.testing.assert_array_equal(x[:, 1], np.round(x[:, 1]))  # whole step numbers: the centre is taken off
    far = slice(n_local, None)
    assert np.all(x[far, 1] == y[far, 1]) and np.all(x[far, 0] != y[far, 0])  # same step, different agents
    assert set(np.unique(x[:, 1])) == set(range(steps)) and set(np.unique(y[far, 0])) == set(range(agents))
    d = y[:n_local] - x[:n_local]
    assert abs(d.std() - 0.3) < 0.02 and abs(d.mean()) < 0.03
    with pytest.raises(ValueError, match=r"positions: expected at least 2 agents"):
        swarm_pairs(pos[:1], 10)


def test_a_network_fitted_on_a_swarms_pairs_is_more_accurate_there_than_one_fitted_on_the_box():
    """The same short fit (the paper's loss) on the pairs of a compact cloud against the box's uniform pool:
    measured on fresh pairs of that cloud against the exact kernel."""
    from mfcx import FitConfig, fit_features, swarm_pairs

    kernel = GaussianKernel(alpha=4.0)
    rng = np.random.default_rng(2)
    cloud = rng.normal(size=(400, 3, 3)) * 0.6  # 400 agents, 3 steps, a kernel width across
    cfg = FitConfig(hidden=20, r=10, iterations=800, decay_every=300, samples=10_000, validation_pairs=200)
    box_net, _ = fit_features(kernel, cfg)
    swarm_net, _ = fit_features(kernel, cfg, pairs=swarm_pairs(cloud, 20_000, seed=3))
    x, y = swarm_pairs(cloud, 3000, local_fraction=0.0, seed=4)
    exact = np.asarray(jax.vmap(kernel)(jnp.asarray(x), jnp.asarray(y)))

    def rms(net):
        approx = np.sum(np.asarray(jax.vmap(net)(jnp.asarray(x)) * jax.vmap(net)(jnp.asarray(y))), axis=1)
        return np.sqrt(np.mean((approx - exact) ** 2))

    assert rms(swarm_net) < 0.5 * rms(box_net), (rms(swarm_net), rms(box_net))
    with pytest.raises(ValueError, match=r"fit.pairs"):
        fit_features(kernel, cfg, pairs=(np.zeros((5, 3)), np.zeros((4, 3))))


# ---------------------------------------------------------------- one agent's features along its path


def _maps_along():
    """Every feature map of mfcx, shared and per step, on a radial and a custom kernel."""
    from mfcx import CustomKernel, InverseMultiquadricKernel
    from mfcx._hermite import fit_hermite, fit_hermite_steps
    from mfcx._nystrom import fit_nystrom, fit_nystrom_steps

    rng = np.random.default_rng(5)
    n, gauss = 7, GaussianKernel(alpha=2.0, sigma=1.3)
    cloud = rng.normal(size=(40, n, 3)) * 2.0
    flat = cloud.reshape(-1, 3)
    custom = CustomKernel(fn=lambda x, y: jnp.exp(-jnp.sum(jnp.abs(x - y))), identity="laplace-l1")
    imq = InverseMultiquadricKernel(alpha=1.0, c=1.0, beta=0.5)
    return n, {
        "network": NeuralFeatures.init(jax.random.PRNGKey(0), hidden=16, r=9),
        "random Fourier": RandomFourierFeatures.sample(jax.random.PRNGKey(1), 12, alpha=2.0, sigma=1.3),
        "custom": CustomFeatures(fn=lambda x: jnp.concatenate([x, x**2]), n_features=6, identity="quad"),
        "Nystrom shared": fit_nystrom(gauss, flat, 15),
        "Nystrom per step": fit_nystrom_steps(gauss, cloud, 12),
        "Nystrom per step, inverse multiquadric": fit_nystrom_steps(imq, cloud, 12),
        "Nystrom per step, custom kernel": fit_nystrom_steps(custom, cloud, 10),
        "Nystrom shared, custom kernel": fit_nystrom(custom, flat, 10),
        "Hermite shared": fit_hermite(gauss, flat, 10),
        "Hermite per step": fit_hermite_steps(gauss, cloud, 10),
    }


@pytest.mark.parametrize("centred", [False, True])
def test_features_along_a_path_are_the_features_of_each_step(centred):
    """``zeta_along`` (all steps at once, the solver's path) against the map at each step on its own, float64,
    with and without the expansion's centres, and its vector-Jacobian product against that of the steps."""
    n, maps = _maps_along()
    rng = np.random.default_rng(6)
    xs = jnp.asarray(rng.normal(size=(n, 3)) * 2.0)
    cot = jnp.asarray(rng.normal(size=(n, 1)))
    for name, feats in maps.items():
        centers = jnp.asarray(rng.normal(size=(n, 3))) if centred else None
        ex = KernelExpansion(feats, centers=centers)
        steps = jnp.arange(1, n + 1)

        @jax.jit  # one program per map (op by op, the ten maps' autodiff took about 15 s)
        def both(p, c, ex=ex, steps=steps):
            along, back_along = jax.vjp(ex.zeta_along, p)
            one_by_one, back_steps = jax.vjp(lambda q: jax.vmap(ex.zeta)(q, steps), p)
            return along, one_by_one, back_along(c)[0], back_steps(c)[0]

        along, one_by_one, g_along, g_steps = both(xs, jnp.broadcast_to(cot, (n, ex.r)))
        assert along.shape == (n, ex.r), name
        np.testing.assert_allclose(along, one_by_one, rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(g_along, g_steps, rtol=1e-10, atol=1e-11, err_msg=name)


@pytest.mark.parametrize("centred", [False, True])
def test_a_swarms_feature_sum_from_its_summands_is_the_sum_of_its_features(centred):
    """``feature_sum`` of the agents' summed ``summand_along`` (what the reduction over agents adds) against the
    sum of each agent's own features, float64, for every map; the maps with a linear output layer (Nystrom's ``W``,
    the network's ``w2``, ``b2``: here with a nonzero bias, which the sum counts once per agent) leave it out of the
    summands, the others sum their features."""
    n, maps = _maps_along()
    net = maps["network"]
    maps["network"] = eqx.tree_at(lambda f: f.b2, net, jnp.asarray(np.random.default_rng(9).normal(size=net.r)))
    # the pipeline's networks keep their stored float32 weights in a float64 solve
    maps["network, float32 weights"] = jax.tree.map(lambda w: w.astype(jnp.float32), maps["network"])
    rng = np.random.default_rng(8)
    paths = jnp.asarray(rng.normal(size=(23, n, 3)) * 2.0)
    before_layer = {"network": 16, "network, float32 weights": 16} | {
        name: maps[name].m for name in maps if name.startswith("Nystrom")
    }
    for name, feats in maps.items():
        centers = jnp.asarray(rng.normal(size=(n, 3))) if centred else None
        ex = KernelExpansion(feats, centers=centers)
        each = np.stack([np.asarray(ex.zeta_along(p)) for p in paths])
        summands = jax.vmap(ex.summand_along)(paths)
        assert summands.shape == (len(paths), n, before_layer.get(name, ex.r)), name
        total = ex.feature_sum(jnp.sum(summands, axis=0), len(paths))
        np.testing.assert_allclose(total, each.sum(axis=0), rtol=1e-12, atol=1e-12, err_msg=name)
