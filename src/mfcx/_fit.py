"""Fitting neural features to a kernel (paper §V-A, eq. net_training).

``zeta~`` is fitted so that ``zeta~(x)^T zeta~(y) ~ K~(x, y)``, ``K~`` the kernel divided by its weight, by
Adam on the mean squared error of kernel values plus a penalty on the mismatch of ``grad_x`` (paper: lr 1e-3,
x0.1 every 1e4 iterations, 5e4 iterations, 1e5 samples uniform in the fit box). Each iteration draws a
mini-batch from the fixed sample pool. Pairs are half independent-uniform (the paper's sampling, dominated by
far-apart pairs where K ~ 0) and half "local" (``y = x + sigma * N(0, I)``), so that the near-diagonal region
where the interaction acts is fitted too. Validation is on held-out pairs drawn the same two ways.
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
from ._features import NeuralFeatures
from ._kernels import Kernel


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_features` (defaults: the paper's, except the fit box and the local pairs).

    Attributes:
        lower, upper: corners of the fit box (default: the benchmark workspace, see presets).
        hidden, r, activation: network shape (paper: 100 hidden units, r = 50).
        samples: size of the training pool of pairs (paper: 1e5).
        iterations: Adam iterations (paper: 5e4).
        batch: pairs per iteration.
        learning_rate, decay_every, decay: the step-decay schedule (paper: 1e-3, 1e4, 0.1).
        grad_weight: weight of the gradient-mismatch penalty.
        local_fraction: share of pairs drawn near the diagonal, ``y = x + local_scale * sigma * N(0, I)``.
        local_scale: spread of the local pairs in units of the kernel width.
        validation_pairs: held-out pairs of each kind for the report.
        seed: PRNG seed.
    """

    lower: tuple[float, ...] = (-4.0, -4.5, -4.0)
    upper: tuple[float, ...] = (5.0, 3.5, 8.5)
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
    local_fraction: float = 0.5
    local_scale: float = 1.0
    validation_pairs: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = v.box("fit.box", self.lower, self.upper)
        object.__setattr__(self, "lower", tuple(float(x) for x in lo))
        object.__setattr__(self, "upper", tuple(float(x) for x in hi))
        for name in ("hidden", "r", "samples", "iterations", "batch", "decay_every", "validation_pairs"):
            v.positive_int(f"fit.{name}", getattr(self, name))
        v.positive("fit.learning_rate", self.learning_rate)
        v.positive("fit.decay", self.decay)
        v.nonnegative("fit.grad_weight", self.grad_weight)
        v.positive("fit.local_scale", self.local_scale)
        frac = v.nonnegative("fit.local_fraction", self.local_fraction)
        if frac > 1:
            raise ValueError(f"fit.local_fraction: expected a number in [0, 1], got {self.local_fraction!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"fit.seed: expected an integer, got {self.seed!r}")


@dataclass(frozen=True)
class FitReport:
    """What a fit achieved, on held-out pairs of the normalised kernel."""

    validation_mse: float
    validation_mse_local: float
    validation_max_abs_error: float
    gradient_rel_error: float
    train_loss: float
    fit_time_s: float
    config: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def sample_pairs(rng: np.random.Generator, n: int, lower: np.ndarray, upper: np.ndarray, local_fraction: float, local_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs in the box: a share independent-uniform, the rest ``y = x + local_sigma N(0, I)`` (clipped)."""
    dim = lower.shape[0]
    x = rng.uniform(lower, upper, size=(n, dim))
    y = rng.uniform(lower, upper, size=(n, dim))
    n_local = int(round(local_fraction * n))
    if n_local:
        y[:n_local] = np.clip(x[:n_local] + local_sigma * rng.standard_normal((n_local, dim)), lower, upper)
    return x, y


def _pair_losses(net: NeuralFeatures, kernel: Callable[[Array, Array], Array], x: Array, y: Array) -> tuple[Array, Array]:
    """Per-pair squared kernel error and squared gradient mismatch (with respect to x)."""

    def approx(xx, yy):
        return net(xx) @ net(yy)

    def one(xx, yy):
        a, ga = jax.value_and_grad(approx)(xx, yy)
        k, gk = jax.value_and_grad(kernel)(xx, yy)
        return (a - k) ** 2, jnp.sum((ga - gk) ** 2), jnp.sum(gk**2)

    e, g, _ = jax.vmap(one)(x, y)
    return e, g


def evaluate_fit(net: NeuralFeatures, kernel: Kernel, x: np.ndarray, y: np.ndarray, n_local: int) -> dict:
    """Validation metrics of ``net`` against the normalised ``kernel`` on the pairs ``(x, y)``.

    The first ``n_local`` pairs are local ones; the rest are independent-uniform (the paper's validation).
    """
    kn = kernel.normalised()
    net = net.with_scale(1.0)

    @jax.jit
    def metrics(xb, yb):
        def one(xx, yy):
            a, ga = jax.value_and_grad(lambda p, q: net(p) @ net(q))(xx, yy)
            k, gk = jax.value_and_grad(kn)(xx, yy)
            return a - k, jnp.sum((ga - gk) ** 2), jnp.sum(gk**2)

        return jax.vmap(one)(xb, yb)

    err, gerr, gnorm = (np.asarray(t) for t in metrics(jnp.asarray(x), jnp.asarray(y)))
    uni = slice(n_local, None)
    loc = slice(0, n_local)
    return {
        "validation_mse": float(np.mean(err[uni] ** 2)) if err[uni].size else float("nan"),
        "validation_mse_local": float(np.mean(err[loc] ** 2)) if n_local else float("nan"),
        "validation_max_abs_error": float(np.max(np.abs(err))),
        "gradient_rel_error": float(np.sqrt(np.sum(gerr) / max(np.sum(gnorm), 1e-300))),
    }


def fit_features(
    kernel: Kernel,
    config: FitConfig = FitConfig(),
    *,
    progress: Callable[[int, float], None] | None = None,
    report_every: int = 1000,
) -> tuple[NeuralFeatures, FitReport]:
    """Fit neural features to ``kernel`` (normalised by its weight); return them scaled by ``sqrt(weight)``.

    Args:
        kernel: the interaction kernel; features are fitted to ``kernel.normalised()``.
        config: fit settings.
        progress: called as ``progress(iteration, loss)`` every ``report_every`` iterations.
    Returns:
        (features with ``scale = sqrt(kernel.weight)``, report on held-out pairs).
    """
    lower, upper = np.asarray(config.lower), np.asarray(config.upper)
    if lower.shape[0] != kernel.dim:
        raise ValueError(f"fit.box: expected {kernel.dim}-D corners (the kernel's dimension), got {lower.shape[0]}-D")
    sigma = float(getattr(kernel, "sigma", getattr(kernel, "c", 1.0)))
    rng = np.random.default_rng(config.seed)
    px, py = sample_pairs(rng, config.samples, lower, upper, config.local_fraction, config.local_scale * sigma)
    n_val_local = int(round(config.local_fraction * config.validation_pairs))
    vx_loc, vy_loc = sample_pairs(rng, n_val_local, lower, upper, 1.0, config.local_scale * sigma)
    vx_uni, vy_uni = sample_pairs(rng, config.validation_pairs, lower, upper, 0.0, 1.0)
    vx, vy = np.concatenate([vx_loc, vx_uni]), np.concatenate([vy_loc, vy_uni])

    dtype = jnp.result_type(float)
    px, py = jnp.asarray(px, dtype), jnp.asarray(py, dtype)
    kn = kernel.normalised()
    key = jax.random.PRNGKey(config.seed)
    key, init_key = jax.random.split(key)
    net = NeuralFeatures.init(init_key, dim=kernel.dim, hidden=config.hidden, r=config.r, activation=config.activation)
    schedule = optax.exponential_decay(config.learning_rate, config.decay_every, config.decay, staircase=True)
    opt = optax.adam(schedule)
    state = opt.init(net)

    def loss_fn(model, xb, yb):
        e, g = _pair_losses(model, kn, xb, yb)
        return jnp.mean(e) + config.grad_weight * jnp.mean(g)

    def step(carry, k):
        model, st = carry
        idx = jax.random.randint(k, (config.batch,), 0, config.samples)
        loss, grads = jax.value_and_grad(loss_fn)(model, px[idx], py[idx])
        updates, st = opt.update(grads, st, model)
        return (optax.apply_updates(model, updates), st), loss

    @jax.jit
    def run_chunk(model, st, k):
        keys = jax.random.split(k, report_every)
        (model, st), losses = jax.lax.scan(step, (model, st), keys)
        return model, st, jnp.mean(losses)

    t0 = time.perf_counter()
    done, loss = 0, float("nan")
    while done < config.iterations:
        key, sub = jax.random.split(key)
        net, state, chunk_loss = run_chunk(net, state, sub)
        done += report_every
        loss = float(chunk_loss)
        if progress is not None:
            progress(min(done, config.iterations), loss)
    fit_time = time.perf_counter() - t0
    net = NeuralFeatures(net.w1, net.b1, net.w2, net.b2, scale=1.0, activation=config.activation, lower=config.lower, upper=config.upper)
    metrics = evaluate_fit(net, kernel, vx, vy, n_val_local)
    report = FitReport(train_loss=loss, fit_time_s=fit_time, config=asdict(config), **metrics)
    return net.with_scale(float(np.sqrt(kernel.weight))), report
