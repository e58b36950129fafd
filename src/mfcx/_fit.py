"""Fitting neural features to a kernel (paper §V-A, eq. net_training).

``zeta~`` is fitted so that ``zeta~(x)^T zeta~(y) ~ K~(x, y)``, ``K~`` the kernel divided by its weight, by
Adam on the mean squared error of kernel values plus a penalty on the mismatch of ``grad_x`` (paper: lr 1e-3,
x0.1 every 1e4 iterations, 5e4 iterations, 1e5 samples uniform in the fit box). Each iteration draws a
mini-batch from the fixed sample pool. Pairs are partly independent-uniform (the paper's sampling, dominated
by far-apart pairs where K ~ 0) and partly "local" (``y = x + sigma * N(0, I)``), so that the near-diagonal
region where the interaction acts is fitted too. Validation is on held-out pairs drawn both ways, and each
MSE is also reported relative to the mean squared kernel value over the same pairs (the MSE of predicting
zero), so that a relative MSE well below 1 means the fit carries information.

What makes the fit work (measured, see ``weights/*.json`` for the shipped fits):

* Box-aware initialisation (:func:`init_network`). The former generic start was poor: the inputs are not
  centred (z reaches 8.5) so most ``tanh`` units started saturated, and with ``r = 50`` outputs of unit
  size ``zeta.zeta ~ 25`` where the kernel is at most 1, so Adam spent its large-learning-rate phase
  shrinking the output and the fit ended worse than predicting zero. Now each hidden unit is a ridge
  ``act(w.(x - c))`` with a random direction, slope ``|w| ~ 1 / sigma`` (the kernel's length scale) and a
  centre ``c`` uniform in the fit box, so the units' transitions tile the box at the kernel's resolution,
  and the output weights are scaled so that ``zeta(x).zeta(x) ~ 1 = K(x, x)`` at the start.
* Local pairs (default 20%) and the gradient penalty (weight 1) trade accuracy on far pairs, where
  ``K ~ 0``, for accuracy near the diagonal. With 50 features the box's volume is the real limit: the
  best rank-50 approximation (Mercer truncation) has relative MSE 0.26 on uniform pairs of the benchmark
  workspace box but 0.07 on ``[-3.5, 3.5]^3``; on the workspace box the defaults fit local pairs well but
  far pairs no better than zero, so a workspace fit needs fewer local pairs and a weaker penalty
  (e.g. ``local_fraction=0.1, grad_weight=0.1``), at the cost of the near-diagonal and gradient accuracy.
  Features centred on a reference path (``KernelExpansion(centers=...)``) only need the smaller box.
* The paper's schedule (lr 1e-3, x0.1 every 1e4 iterations, 5e4 iterations) with mini-batches of 1024
  pairs; float32, ``jit`` and ``lax.scan`` over chunks of iterations keep a full fit to about 4 CPU minutes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from . import _validate as v
from ._features import ACTIVATIONS, NeuralFeatures
from ._interaction import same_step_pairs
from ._kernels import Kernel


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_features` (defaults: the paper's, except the fit box and the local pairs).

    Attributes:
        lower, upper: corners of the fit box (default [-3.5, 3.5]^3: the shipped centred fit; the shipped
            workspace fit used (-4, -4.5, -4) to (5, 3.5, 8.5)).
        hidden, r, activation: network shape (paper: 100 hidden units, r = 50).
        samples: size of the training pool of pairs (paper: 1e5).
        iterations: Adam iterations (paper: 5e4).
        batch: pairs per iteration.
        learning_rate, decay_every, decay: the step-decay schedule (paper: 1e-3, 1e4, 0.1).
        grad_weight: weight of the gradient-mismatch penalty.
        local_fraction: share of pairs drawn near the diagonal, ``y = x + local_scale * sigma * N(0, I)``.
        local_scale: spread of the local pairs in units of the kernel width.
        init_slope: slope of the hidden units at the start, in units of ``1 / sigma`` (see :func:`init_network`).
        init_gain: initial ``zeta(x).zeta(x)`` (the kernel's diagonal is 1).
        validation_pairs: held-out pairs of each kind (uniform, local) for the report.
        seed: PRNG seed.
    """

    lower: tuple[float, ...] = (-3.5, -3.5, -3.5)
    upper: tuple[float, ...] = (3.5, 3.5, 3.5)
    hidden: int = 100
    r: int = 50
    activation: str = "tanh"
    samples: int = 100_000
    iterations: int = 50_000
    batch: int = 1024
    learning_rate: float = 1e-3
    decay_every: int = 10_000
    decay: float = 0.1
    grad_weight: float = 1.0
    local_fraction: float = 0.2
    local_scale: float = 1.0
    init_slope: float = 1.0
    init_gain: float = 1.0
    validation_pairs: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = v.box("fit.box", self.lower, self.upper)
        object.__setattr__(self, "lower", tuple(float(x) for x in lo))
        object.__setattr__(self, "upper", tuple(float(x) for x in hi))
        for name in ("hidden", "r", "samples", "iterations", "batch", "decay_every", "validation_pairs"):
            v.positive_int(f"fit.{name}", getattr(self, name))
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"fit.activation: expected one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        v.positive("fit.learning_rate", self.learning_rate)
        v.positive("fit.decay", self.decay)
        v.nonnegative("fit.grad_weight", self.grad_weight)
        v.positive("fit.local_scale", self.local_scale)
        v.positive("fit.init_slope", self.init_slope)
        v.positive("fit.init_gain", self.init_gain)
        frac = v.nonnegative("fit.local_fraction", self.local_fraction)
        if frac > 1:
            raise ValueError(f"fit.local_fraction: expected a number in [0, 1], got {self.local_fraction!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"fit.seed: expected an integer, got {self.seed!r}")


@dataclass(frozen=True)
class FitReport:
    """What a fit achieved, on held-out pairs of the normalised kernel.

    Attributes:
        validation_mse: MSE of kernel values on independent-uniform pairs of the fit box (the paper's).
        validation_mse_local: MSE on local pairs ``y = x + local_scale * sigma * N(0, I)``.
        validation_rel_mse, validation_rel_mse_local: those MSEs divided by the mean squared kernel value
            over the same pairs, i.e. relative to predicting zero (1 = no better than zero).
        validation_max_abs_error: largest kernel error over all validation pairs.
        gradient_rel_error: ``||grad_x K_r - grad_x K|| / ||grad_x K||`` over all validation pairs.
        train_loss: mean training loss over the last chunk of iterations.
        fit_time_s: wall time of the optimisation (without compilation of the evaluation).
        config: the :class:`FitConfig` as a dict.
    """

    validation_mse: float
    validation_mse_local: float
    validation_max_abs_error: float
    gradient_rel_error: float
    train_loss: float
    fit_time_s: float
    validation_rel_mse: float = float("nan")
    validation_rel_mse_local: float = float("nan")
    config: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def sample_pairs(
    rng: np.random.Generator, n: int, lower: np.ndarray, upper: np.ndarray, local_fraction: float, local_sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs in the box: a share independent-uniform, the rest ``y = x + local_sigma N(0, I)`` (clipped)."""
    dim = lower.shape[0]
    x = rng.uniform(lower, upper, size=(n, dim))
    y = rng.uniform(lower, upper, size=(n, dim))
    n_local = round(local_fraction * n)
    if n_local:
        y[:n_local] = np.clip(x[:n_local] + local_sigma * rng.standard_normal((n_local, dim)), lower, upper)
    return x, y


def init_network(key: Array, config: FitConfig, dim: int, sigma: float = 1.0) -> NeuralFeatures:
    """A start adapted to the fit box and the kernel's length scale ``sigma`` (float32).

    Hidden unit ``j`` is ``act(w_j . (x - c_j))``: ``w_j`` a Gaussian direction of norm about
    ``init_slope / sigma``, ``c_j`` uniform in the box (so ``b_j = -w_j . c_j``). The output weights are
    Gaussian, scaled so that the mean of ``zeta(x).zeta(x)`` over the box is ``init_gain``.
    """
    k1, k2, k3 = jax.random.split(key, 3)
    lower, upper = jnp.asarray(config.lower, jnp.float32), jnp.asarray(config.upper, jnp.float32)
    w1 = jax.random.normal(k1, (config.hidden, dim), jnp.float32) * (config.init_slope / (sigma * np.sqrt(dim)))
    centres = jax.random.uniform(k2, (config.hidden, dim), jnp.float32, lower, upper)
    b1 = -jnp.sum(w1 * centres, axis=1)
    w2 = jax.random.normal(k3, (config.r, config.hidden), jnp.float32)
    net = NeuralFeatures(w1, b1, w2, jnp.zeros(config.r, jnp.float32), activation=config.activation)
    probe = jax.random.uniform(jax.random.fold_in(key, 1), (4096, dim), jnp.float32, lower, upper)
    gain = jnp.mean(jnp.sum(jax.vmap(net)(probe) ** 2, axis=1))
    return NeuralFeatures(w1, b1, w2 * jnp.sqrt(config.init_gain / gain), net.b2, activation=config.activation)


def _pair_losses(
    net: NeuralFeatures, kernel: Callable[[Array, Array], Array], x: Array, y: Array
) -> tuple[Array, Array]:
    """Per-pair squared kernel error and squared gradient mismatch (with respect to x)."""

    def approx(xx, yy):
        return net(xx) @ net(yy)

    def one(xx, yy):
        a, ga = jax.value_and_grad(approx)(xx, yy)
        k, gk = jax.value_and_grad(kernel)(xx, yy)
        return (a - k) ** 2, jnp.sum((ga - gk) ** 2)

    return jax.vmap(one)(x, y)


def evaluate_fit(net: NeuralFeatures, kernel: Kernel, x: np.ndarray, y: np.ndarray, n_local: int) -> dict:
    """Validation metrics of ``net`` against the normalised ``kernel`` on the pairs ``(x, y)``.

    The first ``n_local`` pairs are local ones; the rest are independent-uniform (the paper's validation).
    Returns the fields of :class:`FitReport` that describe accuracy.
    """
    kn = kernel.normalised()
    net = net.with_scale(1.0)

    @jax.jit
    def metrics(xb, yb):
        def one(xx, yy):
            a, ga = jax.value_and_grad(lambda p, q: net(p) @ net(q))(xx, yy)
            k, gk = jax.value_and_grad(kn)(xx, yy)
            return a - k, k, jnp.sum((ga - gk) ** 2), jnp.sum(gk**2)

        return jax.vmap(one)(xb, yb)

    err, k, gerr, gnorm = (np.asarray(t, dtype=np.float64) for t in metrics(jnp.asarray(x), jnp.asarray(y)))

    def mse(part: slice) -> tuple[float, float]:
        if not err[part].size:
            return float("nan"), float("nan")
        m = float(np.mean(err[part] ** 2))
        return m, m / max(float(np.mean(k[part] ** 2)), 1e-300)

    uni, uni_rel = mse(slice(n_local, None))
    loc, loc_rel = mse(slice(0, n_local))
    return {
        "validation_mse": uni,
        "validation_mse_local": loc,
        "validation_rel_mse": uni_rel,
        "validation_rel_mse_local": loc_rel,
        "validation_max_abs_error": float(np.max(np.abs(err))),
        "gradient_rel_error": float(np.sqrt(np.sum(gerr) / max(np.sum(gnorm), 1e-300))),
    }


def validation_pairs(kernel: Kernel, config: FitConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """The held-out pairs of a fit: ``(x, y, n_local)``, local pairs first (reproducible from the config)."""
    lower, upper = np.asarray(config.lower), np.asarray(config.upper)
    sigma = kernel.length_scale
    rng = np.random.default_rng([config.seed, 1])
    n = config.validation_pairs
    x_loc, y_loc = sample_pairs(rng, n, lower, upper, 1.0, config.local_scale * sigma)
    x_uni, y_uni = sample_pairs(rng, n, lower, upper, 0.0, 1.0)
    return np.concatenate([x_loc, x_uni]), np.concatenate([y_loc, y_uni]), n


def swarm_pairs(
    positions: object,
    n: int,
    *,
    centers: object = None,
    local_fraction: float = 0.2,
    local_sigma: float = 1.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs where a swarm flies: two different agents of ``positions`` (N, steps, dim) at the same step
    (minus that step's ``centers`` row, (steps, dim), when given), a ``local_fraction`` of them replaced by
    ``y = x + local_sigma N(0, I)`` as :func:`sample_pairs` does. The training pool of
    :func:`fit_features` (``pairs=``) for features fitted on the swarm's own distribution."""
    pos = np.asarray(v.finite_array("positions", positions, (None, None, None)), dtype=np.float64)
    agents, steps, dim = pos.shape
    if agents < 2:
        raise ValueError(f"positions: expected at least 2 agents, got {agents}")
    if centers is not None:
        pos = pos - np.asarray(v.finite_array("centers", centers, (steps, dim)), dtype=np.float64)[None]
    n = v.positive_int("fit.samples", n)
    rng = np.random.default_rng(seed)
    i, j, k = same_step_pairs(rng, agents, steps, n)
    x, y = pos[i, k], pos[j, k]
    n_local = round(v.nonnegative("fit.local_fraction", local_fraction) * n)
    y[:n_local] = x[:n_local] + local_sigma * rng.standard_normal((n_local, dim))
    return x, y


def fit_features(
    kernel: Kernel,
    config: FitConfig = FitConfig(),
    *,
    pairs: tuple[object, object] | None = None,
    progress: Callable[[int, float], None] | None = None,
    report_every: int = 1000,
) -> tuple[NeuralFeatures, FitReport]:
    """Fit neural features to ``kernel`` (normalised by its weight); return them scaled by ``sqrt(weight)``.

    Training runs in float32 whatever the global JAX precision.

    Args:
        kernel: the interaction kernel; features are fitted to ``kernel.normalised()``.
        config: fit settings.
        pairs: the training pool ``(x, y)``, two (M, dim) arrays (e.g. :func:`swarm_pairs`), instead of
            ``config.samples`` pairs of the fit box; the box still sets the network's start and the validation.
        progress: called as ``progress(iteration, loss)`` every ``report_every`` iterations.
        report_every: iterations per compiled chunk (``lax.scan``); the last chunk is shortened to end
            at ``config.iterations``.
    Returns:
        (features with ``scale = sqrt(kernel.weight)``, report on held-out pairs).
    """
    lower, upper = np.asarray(config.lower), np.asarray(config.upper)
    if lower.shape[0] != kernel.dim:
        raise ValueError(f"fit.box: expected {kernel.dim}-D corners (the kernel's dimension), got {lower.shape[0]}-D")
    report_every = v.positive_int("report_every", report_every)
    sigma = kernel.length_scale
    rng = np.random.default_rng(config.seed)
    if pairs is None:
        px, py = sample_pairs(rng, config.samples, lower, upper, config.local_fraction, config.local_scale * sigma)
    else:
        px = v.finite_array("fit.pairs", pairs[0], (None, kernel.dim))
        py = v.finite_array("fit.pairs", pairs[1], (px.shape[0], kernel.dim))
    pool = int(px.shape[0])
    px, py = jnp.asarray(px, jnp.float32), jnp.asarray(py, jnp.float32)
    kn = kernel.normalised()
    key = jax.random.PRNGKey(config.seed)
    key, init_key = jax.random.split(key)
    net = init_network(init_key, config, kernel.dim, sigma)
    schedule = optax.exponential_decay(config.learning_rate, config.decay_every, config.decay, staircase=True)
    opt = optax.adam(schedule)
    state = opt.init(net)

    def loss_fn(model, xb, yb):
        e, g = _pair_losses(model, kn, xb, yb)
        return jnp.mean(e) + config.grad_weight * jnp.mean(g)

    def step(carry, k):
        model, st = carry
        idx = jax.random.randint(k, (config.batch,), 0, pool)
        loss, grads = jax.value_and_grad(loss_fn)(model, px[idx], py[idx])
        updates, st = opt.update(grads, st, model)
        return (optax.apply_updates(model, updates), st), loss

    @jax.jit
    def run_chunk(model, st, keys):
        (model, st), losses = jax.lax.scan(step, (model, st), keys)
        return model, st, jnp.mean(losses)

    t0 = time.perf_counter()
    done, loss = 0, float("nan")
    while done < config.iterations:
        n = min(report_every, config.iterations - done)
        key, sub = jax.random.split(key)
        net, state, chunk_loss = run_chunk(net, state, jax.random.split(sub, n))
        done += n
        loss = float(chunk_loss)
        if progress is not None:
            progress(done, loss)
    fit_time = time.perf_counter() - t0
    net = NeuralFeatures(
        net.w1, net.b1, net.w2, net.b2, scale=1.0, activation=config.activation, lower=config.lower, upper=config.upper
    )
    vx, vy, n_val_local = validation_pairs(kernel, config)
    metrics = evaluate_fit(net, kernel, vx, vy, n_val_local)
    report = FitReport(train_loss=loss, fit_time_s=fit_time, config=asdict(config), **metrics)
    return net.with_scale(float(np.sqrt(kernel.weight))), report
