"""Kernel expansions ``K(x, y) ~ zeta(x)^T K_r zeta(y)`` (paper eq. kernel_expansion_framework).

A :class:`FeatureMap` is ``zeta: R^dim -> R^r`` for ONE position; a :class:`KernelExpansion` pairs it with
an SPD ``K_r`` (identity by default, as in the paper) and, optionally, a reference path ``m_k`` on which the
features are centred, ``zeta_k(x) = zeta(x - m_k)``. For a translation-invariant kernel the centred
expansion approximates the same kernel, ``K(x, y) = K(x - m_k, y - m_k)``, while the features only need to
be accurate near the swarm rather than over the whole workspace.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _io
from . import _validate as v
from ._identity import callable_identity, check_identity_name

if TYPE_CHECKING:
    from ._kernels import Kernel

FEATURES_FORMAT = "mfcx.neural-features"
ACTIVATIONS: dict[str, Callable[[Array], Array]] = {"tanh": jnp.tanh, "softplus": jax.nn.softplus, "gelu": jax.nn.gelu}


class FeatureMap(eqx.Module):
    """Abstract feature map ``zeta`` of one position (shape (dim,)) to r features (shape (r,))."""

    @property
    @abc.abstractmethod
    def r(self) -> int:
        """Number of features."""

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Dimension of the positions it maps."""

    @abc.abstractmethod
    def __call__(self, x: Array) -> Array:
        """``zeta(x)``."""

    def at(self, x: Array, k: Array | int) -> Array:
        """``zeta_k(x)``: the features at time step ``k`` (1..n). The same at every step unless a map has features
        of its own per step (:class:`mfcx.NystromFeatures` with per-step landmarks)."""
        return self(x)

    def along(self, xs: Array) -> Array:
        """``zeta_k(x_k)`` for positions ``xs`` (n, dim) at the steps k = 1..n: shape (n, r), one agent's features
        along its path. The maps of mfcx write it as matrix products over the steps (under ``vmap`` over agents one
        product for the whole swarm, where a ``vmap`` of :meth:`at` leaves XLA a matrix-vector product per agent
        and step: 2-3x slower for Nystrom features on this CPU); others take the ``vmap`` of :meth:`at`."""
        return jax.vmap(self.at)(xs, jnp.arange(1, xs.shape[0] + 1))

    def summand_along(self, xs: Array) -> Array:
        """What one agent at positions ``xs`` (n, dim) adds to a sum of features over agents: (n, s) values that
        :meth:`feature_sum` maps to the features' sum, ``sum_i along(xs_i) = feature_sum(sum_i summand_along(xs_i),
        N)``. A map with a linear output layer returns the values before it, so that a swarm's sum goes through
        that layer once instead of once per agent; the others (the default) :meth:`along` itself."""
        return self.along(xs)

    def feature_sum(self, total: Array, count: Array | int) -> Array:
        """The features summed over ``count`` agents, (n, r), from the sum ``total`` of their
        :meth:`summand_along` (the default: ``total`` itself)."""
        return total

    def priced(self, a: Array) -> PricedFeatures:
        """The interaction term of prices ``a`` (n, r) as one scalar field per step: ``(x, k) -> a_k^T zeta(x)``
        (``k`` 1-based). Maps with a linear output layer override it to fold ``a`` into that layer."""
        return DotPrices(self, a)

    @property
    def contracted_kernel(self) -> Kernel | None:
        """The kernel ``K`` whose feature map ``phi`` this map contracts (``zeta_k(x) = A_k phi(x)`` with ``||A_k||
        <= 1``, so ``||zeta_k(x) - zeta_k(y)|| <= ||phi(x) - phi(y)||``, the kernel's own distance), or None:
        :class:`mfcx.NystromFeatures` is one (its features project ``phi`` on the landmarks' span)."""
        return None

    def describe(self) -> dict:
        return {"type": type(self).__name__, "r": self.r, "dim": self.dim}


class PricedFeatures(eqx.Module):
    """``(x, k) -> a_k^T zeta(x)``: what one agent's cost needs of the features, given the broadcast prices ``a``.

    The primal solvers evaluate the features only through this scalar, so it is computed from what ``a`` and the
    map share before any agent is evaluated (see :meth:`NeuralFeatures.priced`)."""

    @abc.abstractmethod
    def __call__(self, x: Array, k: Array | int) -> Array:
        """``a_k^T zeta(x)`` at step ``k`` (1..n)."""

    def along(self, xs: Array) -> Array:
        """``a_k^T zeta(x_k)`` for positions ``xs`` (n, dim) at the steps k = 1..n: shape (n,)."""
        return jax.vmap(self)(xs, jnp.arange(1, xs.shape[0] + 1))

    def derivatives(self, x: Array, k: Array | int) -> tuple[Array, Array]:
        """Gradient (dim,) and Hessian (dim, dim) of the field at ``x``, step ``k``: what iLQR's model needs. By
        automatic differentiation here; fields with a closed form (:class:`NetworkPrices`, and
        :class:`mfcx._nystrom.LandmarkPrices` of a radial kernel) override it."""
        return jax.grad(self)(x, k), jax.hessian(self)(x, k)


class DotPrices(PricedFeatures):
    """The plain form: the r features, then their dot product with ``a_k``."""

    features: FeatureMap
    a: Array

    def __call__(self, x: Array, k: Array | int) -> Array:
        return jnp.dot(self.a[k - 1], self.features.at(x, k))


class NetworkPrices(PricedFeatures):
    """``a_k^T scale (W2 act(W1 x + b1) + b2) = v_k^T act(W1 x + b1) + c_k`` with ``v = scale a W2`` (n, hidden) and
    ``c = scale a b2``: the output layer (hidden x r multiply-adds per position, forward and backward) is applied
    once to the prices instead of to every agent's positions."""

    w1: Array
    b1: Array
    v: Array
    c: Array
    activation: str = eqx.field(static=True)

    def __call__(self, x: Array, k: Array | int) -> Array:
        hidden = ACTIVATIONS[self.activation](self.w1 @ x + self.b1)
        return jnp.dot(self.v[k - 1], hidden) + self.c[k - 1]

    def along(self, xs: Array) -> Array:
        # the steps' rows of v line up with the positions: an elementwise product, no gather of v per step
        hidden = ACTIVATIONS[self.activation](xs @ self.w1.T + self.b1)
        return jnp.sum(hidden * self.v, axis=-1) + self.c

    def derivatives(self, x: Array, k: Array | int) -> tuple[Array, Array]:
        """In closed form: ``grad = W1^T (v_k * act'(s))`` and ``hess = W1^T diag(v_k * act''(s)) W1`` with
        ``s = W1 x + b1`` (act' and act'' by forward differentiation, elementwise)."""
        s = self.w1 @ x + self.b1
        ones = jnp.ones_like(s)
        act = ACTIVATIONS[self.activation]
        d1, d2 = jax.jvp(lambda t: jax.jvp(act, (t,), (ones,))[1], (s,), (ones,))
        return self.w1.T @ (self.v[k - 1] * d1), (self.w1.T * (self.v[k - 1] * d2)) @ self.w1


class NeuralFeatures(FeatureMap):
    """One-hidden-layer network ``zeta(x) = scale * (W2 act(W1 x + b1) + b2)`` (paper §V-A: 3 -> 100 -> 50).

    ``scale = sqrt(alpha1)`` turns features fitted to the normalised kernel into features of ``alpha1 K``.
    ``lower``/``upper`` record the box the network was fitted on (its domain of validity).
    """

    w1: Array
    b1: Array
    w2: Array
    b2: Array
    scale: float = eqx.field(default=1.0, static=True)
    activation: str = eqx.field(default="tanh", static=True)
    lower: tuple[float, ...] = eqx.field(default=(), static=True)
    upper: tuple[float, ...] = eqx.field(default=(), static=True)

    def __check_init__(self) -> None:
        v.nonnegative("features.scale", self.scale)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"features.activation: expected one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        hidden, _dim = self.w1.shape
        if self.b1.shape != (hidden,) or self.w2.shape[1:] != (hidden,) or self.b2.shape != self.w2.shape[:1]:
            raise ValueError(
                f"features: inconsistent weight shapes w1={self.w1.shape} b1={self.b1.shape} w2={self.w2.shape} b2={self.b2.shape}"
            )

    @property
    def r(self) -> int:
        return int(self.w2.shape[0])

    @property
    def dim(self) -> int:
        return int(self.w1.shape[1])

    @property
    def hidden(self) -> int:
        return int(self.w1.shape[0])

    def __call__(self, x: Array) -> Array:
        act = ACTIVATIONS[self.activation]
        return self.scale * (self.w2 @ act(self.w1 @ x + self.b1) + self.b2)

    def along(self, xs: Array) -> Array:
        """The hidden layer of all n steps at once, then the output layer (:meth:`feature_sum` of one agent)."""
        return self.feature_sum(self.summand_along(xs), 1)

    def summand_along(self, xs: Array) -> Array:
        """The hidden layer's activations (n, hidden): the output layer is linear."""
        return ACTIVATIONS[self.activation](xs @ self.w1.T + self.b1)

    def feature_sum(self, total: Array, count: Array | int) -> Array:
        # the bias times the count in the sum's precision (stored float32 weights in a float64 solve round it)
        return self.scale * (total @ self.w2.T + jnp.asarray(count, total.dtype) * self.b2.astype(total.dtype))

    def priced(self, a: Array) -> NetworkPrices:
        a = jnp.asarray(a)
        return NetworkPrices(
            self.w1, self.b1, self.scale * (a @ self.w2), self.scale * (a @ self.b2), activation=self.activation
        )

    def with_scale(self, scale: float) -> NeuralFeatures:
        """The same network with another output scale (e.g. ``sqrt(alpha1)``)."""
        return NeuralFeatures(
            self.w1,
            self.b1,
            self.w2,
            self.b2,
            scale=float(scale),
            activation=self.activation,
            lower=self.lower,
            upper=self.upper,
        )

    @staticmethod
    def init(key: Array, dim: int = 3, hidden: int = 100, r: int = 50, activation: str = "tanh") -> NeuralFeatures:
        """Glorot-style random initialisation."""
        k1, k2 = jax.random.split(key)
        w1 = jax.random.normal(k1, (hidden, dim)) * jnp.sqrt(1.0 / dim)
        w2 = jax.random.normal(k2, (r, hidden)) * jnp.sqrt(1.0 / hidden)
        return NeuralFeatures(w1, jnp.zeros(hidden), w2, jnp.zeros(r), activation=activation)

    def describe(self) -> dict:
        digest = _array_digest(self.w1, self.b1, self.w2, self.b2)
        return super().describe() | {
            "hidden": self.hidden,
            "activation": self.activation,
            "scale": self.scale,
            "lower": list(self.lower),
            "upper": list(self.upper),
            "weights_sha256": digest,
        }

    def save(self, path: str | Path, report: dict | None = None) -> None:
        """Write the network (normalised: without ``scale``) to a pickle-free ``.npz``."""
        arrays = {k: np.asarray(getattr(self, k)) for k in ("w1", "b1", "w2", "b2")}
        meta = {
            "format": FEATURES_FORMAT,
            "version": 1,
            "activation": self.activation,
            "lower": list(self.lower),
            "upper": list(self.upper),
            "report": report or {},
        }
        _io.write_npz(path, arrays, meta)

    @staticmethod
    def load(path: str | Path, scale: float = 1.0) -> NeuralFeatures:
        """Read a network written by :meth:`save`, checking its schema."""
        schema = {
            "w1": (("hidden", "dim"), "f"),
            "b1": (("hidden",), "f"),
            "w2": (("r", "hidden"), "f"),
            "b2": (("r",), "f"),
        }
        arrays, meta = _io.read_npz(path, FEATURES_FORMAT, schema)
        act = meta.get("activation")
        if act not in ACTIVATIONS:
            raise ValueError(f"{path}: activation: expected one of {', '.join(ACTIVATIONS)}, got {act!r}")
        lower, upper = tuple(meta.get("lower", ())), tuple(meta.get("upper", ()))
        return NeuralFeatures(
            *(jnp.asarray(arrays[k]) for k in ("w1", "b1", "w2", "b2")),
            scale=scale,
            activation=act,
            lower=tuple(float(x) for x in lower),
            upper=tuple(float(x) for x in upper),
        )


class RandomFourierFeatures(FeatureMap):
    """Random Fourier features of the Gaussian kernel ``alpha exp(-||x - y||^2 / (2 sigma^2))`` (Rahimi & Recht).

    ``zeta(x) = sqrt(alpha / m) [cos(W x), sin(W x)]`` with the m = r/2 rows of ``W`` drawn from
    ``N(0, sigma^-2 I)``, so that ``zeta(x)^T zeta(y) = (alpha / m) sum_j cos(w_j^T (x - y))``, an unbiased
    estimate of the kernel whose error falls like ``1 / sqrt(r)``.
    """

    omega: Array
    alpha: float = eqx.field(default=1.0, static=True)

    def __check_init__(self) -> None:
        v.nonnegative("features.alpha", self.alpha)
        if getattr(self.omega, "ndim", 0) != 2:
            raise ValueError(
                f"features.omega: expected a (r/2, dim) array, got shape {getattr(self.omega, 'shape', None)}"
            )
        if not isinstance(self.omega, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(self.omega))):
            raise ValueError("features.omega: expected finite frequencies")

    @staticmethod
    def sample(key: Array, r: int, alpha: float = 1.0, sigma: float = 1.0, dim: int = 3) -> RandomFourierFeatures:
        r = v.positive_int("features.r", r, minimum=2)
        if r % 2:
            raise ValueError(f"features.r: expected an even number of random Fourier features (cos/sin pairs), got {r}")
        v.nonnegative("kernel.alpha1", alpha)
        v.positive("kernel.sigma", sigma)
        omega = jax.random.normal(key, (r // 2, dim)) / sigma
        return RandomFourierFeatures(omega=omega, alpha=float(alpha))

    @property
    def r(self) -> int:
        return 2 * int(self.omega.shape[0])

    @property
    def dim(self) -> int:
        return int(self.omega.shape[1])

    def __call__(self, x: Array) -> Array:
        proj = self.omega @ x
        m = self.omega.shape[0]
        return jnp.sqrt(self.alpha / m) * jnp.concatenate([jnp.cos(proj), jnp.sin(proj)])

    def along(self, xs: Array) -> Array:
        proj = xs @ self.omega.T
        m = self.omega.shape[0]
        return jnp.sqrt(self.alpha / m) * jnp.concatenate([jnp.cos(proj), jnp.sin(proj)], axis=-1)

    def describe(self) -> dict:
        return super().describe() | {"alpha": self.alpha, "omega_sha256": _array_digest(self.omega)}


class CustomFeatures(FeatureMap):
    """User feature map: a JAX-traceable ``fn(x) -> (r,)`` with declared ``r`` and ``dim`` (checked once).

    The fingerprint hashes ``fn`` with what it closes over (e.g. a matrix ``S`` in ``lambda x: S @ x``); name it
    with ``identity="..."`` when that cannot be established (see :class:`mfcx.CustomDynamics`).
    """

    fn: Callable[[Array], Array] = eqx.field(static=True, kw_only=True)
    n_features: int = eqx.field(static=True, kw_only=True)
    position_dim: int = eqx.field(default=3, static=True, kw_only=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"features.fn: expected a callable zeta(x), got {self.fn!r}")
        check_identity_name("features.identity", self.identity)
        v.positive_int("features.r", self.n_features)
        v.positive_int("features.dim", self.position_dim)
        try:
            out = jax.eval_shape(self.fn, jax.ShapeDtypeStruct((self.position_dim,), jnp.result_type(float)))
        except Exception as exc:
            raise ValueError(f"features.fn: calling it with x of shape ({self.position_dim},) failed: {exc}") from None
        if getattr(out, "shape", None) != (self.n_features,):
            raise ValueError(
                f"features.fn: expected an output of shape ({self.n_features},) (r), got {getattr(out, 'shape', out)}"
            )

    @property
    def r(self) -> int:
        return self.n_features

    @property
    def dim(self) -> int:
        return self.position_dim

    def __call__(self, x: Array) -> Array:
        return self.fn(x)

    def describe(self) -> dict:
        return super().describe() | {"fn": callable_identity(self.fn, self.identity)}


class KernelExpansion(eqx.Module):
    """``K_r(x, y) = zeta(x)^T K_r zeta(y)``, optionally centred on a reference path.

    Attributes:
        features: the feature map ``zeta``.
        K_r: (r, r) symmetric positive-definite matrix (the paper uses the identity).
        centers: None, or an (n, dim) array ``m_1 .. m_n``: at time step k the features are
            ``zeta(x - m_k)``. Only valid for translation-invariant kernels.
    """

    features: FeatureMap
    K_r: Array
    centers: Array | None = None
    # K_r is the identity (read once, from its values): what the kernel distance of ``proximity`` needs
    unit_metric: bool = eqx.field(default=False, static=True)

    def __init__(self, features: FeatureMap, K_r: object = None, centers: object = None):
        self.features = features
        r = features.r
        self.K_r = jnp.eye(r) if K_r is None else jnp.asarray(v.spd_matrix("expansion.K_r", K_r, r))
        concrete = not isinstance(self.K_r, jax.core.Tracer)
        self.unit_metric = K_r is None or (concrete and bool(np.array_equal(np.asarray(self.K_r), np.eye(r))))
        self.centers = (
            None if centers is None else jnp.asarray(v.finite_array("expansion.centers", centers, (None, features.dim)))
        )

    @property
    def r(self) -> int:
        return self.features.r

    @property
    def dim(self) -> int:
        return self.features.dim

    def zeta(self, x: Array, k: Array | int | None = None) -> Array:
        """Features of position ``x`` at time step ``k`` (1-based, 1..n; ``None``: a map that is the same at every
        step, uncentred)."""
        if k is None:
            return self.features(x)
        return self.features.at(x if self.centers is None else x - self.centers[k - 1], k)

    def zeta_along(self, xs: Array) -> Array:
        """``zeta_k(x_k)`` for one agent's positions ``xs`` (n, dim) at the steps k = 1..n, centres included:
        (n, r), by :meth:`FeatureMap.along` (equal to a ``vmap`` of :meth:`zeta` over the steps, tested)."""
        return self.features.along(xs if self.centers is None else xs - self.centers)

    def summand_along(self, xs: Array) -> Array:
        """One agent's share of a sum of features over agents (centres included): :meth:`FeatureMap.summand_along`,
        mapped to the sum by :meth:`feature_sum`."""
        return self.features.summand_along(xs if self.centers is None else xs - self.centers)

    def feature_sum(self, total: Array, count: Array | int) -> Array:
        """``sum_i zeta_k(x_{i,k})`` (n, r) over ``count`` agents from the sum ``total`` of their
        :meth:`summand_along` (a swarm's mean features: ``feature_sum(total, N) / N``)."""
        return self.features.feature_sum(total, count)

    def priced(self, a: Array) -> PricedFeatures:
        """``(x, k) -> a_k^T zeta_k(x)`` for prices ``a`` (n, r), centres included (see :meth:`FeatureMap.priced`)."""
        inner = self.features.priced(a)
        return inner if self.centers is None else CentredPrices(inner, self.centers)

    def anchor_point(self, x: Array, k: Array | int, kernel_distance: bool = False) -> Array:
        """What a proximal term on the features at step ``k`` keeps of position ``x``: the features ``zeta_k(x)``
        (r,), or (``kernel_distance``) the position itself, shifted by the step's centre as the features see it."""
        if not kernel_distance:
            return self.zeta(x, k)
        return x if self.centers is None else x - self.centers[k - 1]

    def proximity(self, x: Array, anchor: Array, k: Array | int, kernel_distance: bool = False) -> Array:
        """A squared distance at step ``k`` between position ``x`` and an :meth:`anchor_point` of ``x0``, at least
        ``||zeta_k(x) - zeta_k(x0)||^2_{K_r}``, 0 with zero gradient at ``x0``: that norm itself, or
        (``kernel_distance``, where the features contract the kernel's feature map:
        :attr:`FeatureMap.contracted_kernel`, K_r = I) the kernel's ``K(x, x) - 2 K(x, x0) + K(x0, x0)``: one
        kernel value instead of all r features (1.3 against 4.8 ms for 50 quadrotors with 100 landmarks,
        ``benchmarks/proximal.py``), a looser bound."""
        if not kernel_distance:
            return self.sq_norm(self.zeta(x, k) - anchor)
        kernel = self.distance_kernel()
        y = x if self.centers is None else x - self.centers[k - 1]
        return kernel(y, y) - 2.0 * kernel(y, anchor) + kernel(anchor, anchor)

    @property
    def has_distance_kernel(self) -> bool:
        """Whether :meth:`distance_kernel` has a kernel to give (``solver.jacobi.metric = "auto"`` reads it)."""
        return self.unit_metric and self.features.contracted_kernel is not None

    def distance_kernel(self) -> Kernel:
        """The kernel whose distance bounds the features' (:attr:`FeatureMap.contracted_kernel`, K_r = I); a
        ValueError naming ``solver.jacobi.metric`` when there is none."""
        if not self.has_distance_kernel:
            raise ValueError(
                "solver.jacobi.metric: 'kernel' needs features that contract the kernel's feature map with K_r = I "
                f"(Nystrom features), got {type(self.features).__name__}"
                + ("" if self.unit_metric else " with a K_r other than the identity")
                + "; use 'features'"
            )
        return self.features.contracted_kernel

    def sq_norm(self, d: Array) -> Array:
        """``d^T K_r d`` over the last axis of feature differences ``d`` (..., r)."""
        return jnp.sum(d * (d @ self.K_r.astype(d.dtype)), axis=-1)

    def kernel(self, x: Array, y: Array, k: Array | int | None = None) -> Array:
        """``zeta_k(x)^T K_r zeta_k(y)``."""
        return self.zeta(x, k) @ (self.K_r @ self.zeta(y, k))

    def describe(self) -> dict:
        return {
            "features": self.features.describe(),
            "K_r_sha256": _array_digest(self.K_r),
            "centers_sha256": None if self.centers is None else _array_digest(self.centers),
        }


class CentredPrices(PricedFeatures):
    """``a_k^T zeta(x - m_k)``: priced features on a reference path ``m``."""

    inner: PricedFeatures
    centers: Array

    def __call__(self, x: Array, k: Array | int) -> Array:
        return self.inner(x - self.centers[k - 1], k)

    def along(self, xs: Array) -> Array:
        return self.inner.along(xs - self.centers)

    def derivatives(self, x: Array, k: Array | int) -> tuple[Array, Array]:
        return self.inner.derivatives(x - self.centers[k - 1], k)


def _array_digest(*arrays: Array) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in arrays:
        arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()[:16]
