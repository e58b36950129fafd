"""Interaction kernels ``K(x, y)`` on positions (paper eq. mean_field_interaction and eq. exp_kernel).

A kernel is symmetric, ``K(x, y) = K(y, x)``; the exact interaction and its gradient rely on that.
``translation_invariant`` kernels satisfy ``K(x, y) = K(x - m, y - m)`` for every shift ``m``, which is what
lets a kernel expansion be centred on a reference path.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from . import _validate as v
from ._identity import callable_identity, check_identity_name


class Kernel(eqx.Module):
    """Abstract symmetric kernel on ``dim``-dimensional positions."""

    # Concrete kernels define a static field ``dim`` (the position dimension).

    @property
    def translation_invariant(self) -> bool:
        """Whether ``K(x, y) = K(x - m, y - m)`` for every shift ``m``."""
        return False

    @abc.abstractmethod
    def __call__(self, x: Array, y: Array) -> Array:
        """``K(x, y)`` for two positions of shape (dim,)."""

    def normalised(self) -> Kernel:
        """The kernel divided by its weight (the shape that features are fitted to)."""
        return self

    def block_sums(self, x: Array, y: Array, mask: Array) -> tuple[Array, Array]:
        """Row sums over a tile: ``s_i = sum_j m_ij K(x_i, y_j)`` and ``g_i = sum_j m_ij grad_1 K(x_i, y_j)``.

        ``x`` (B, dim), ``y`` (C, dim), ``mask`` (B, C). The default differentiates the kernel pair by pair;
        radial kernels override it with matrix products.
        """
        vg = jax.vmap(jax.vmap(jax.value_and_grad(self), in_axes=(None, 0)), in_axes=(0, None))
        val, grad = vg(x, y)
        val = jnp.where(mask, val, 0.0)
        grad = jnp.where(mask[..., None], grad, 0.0)
        return val.sum(1), grad.sum(1)

    @property
    def weight(self) -> float:
        """The overall weight (alpha1) of the kernel; 1 for kernels without one."""
        return 1.0

    @property
    def length_scale(self) -> float:
        """The distance over which the kernel changes (what sampling and landmark spreads scale with); 1 here."""
        return 1.0

    def describe(self) -> dict:
        return {"type": type(self).__name__, "dim": self.dim}


class RadialKernel(Kernel):
    """Abstract kernel ``K(x, y) = phi(||x - y||^2)``: tiles are evaluated with matrix products."""

    @abc.abstractmethod
    def profile(self, d2: Array) -> Array:
        """``phi(d2)``, elementwise."""

    def __call__(self, x: Array, y: Array) -> Array:
        d = x - y
        return self.profile(jnp.sum(d * d))

    @property
    def translation_invariant(self) -> bool:
        return True

    def block_sums(self, x: Array, y: Array, mask: Array) -> tuple[Array, Array]:
        # ||x - y||^2 = |x|^2 + |y|^2 - 2 x.y (clamped at 0 against round-off); grad_1 K = 2 phi'(d2) (x - y)
        d2 = jnp.maximum(jnp.sum(x * x, 1)[:, None] + jnp.sum(y * y, 1)[None, :] - 2.0 * x @ y.T, 0.0)
        phi, dphi = jax.jvp(self.profile, (d2,), (jnp.ones_like(d2),))
        phi = jnp.where(mask, phi, 0.0)
        dphi = jnp.where(mask, dphi, 0.0)
        g = 2.0 * (jnp.sum(dphi, 1)[:, None] * x - dphi @ y)
        return jnp.sum(phi, 1), g


class GaussianKernel(RadialKernel):
    """``K(x, y) = alpha * exp(-||x - y||^2 / (2 sigma^2))`` (paper eq. exp_kernel: sigma = 1)."""

    alpha: float = eqx.field(default=1.0, static=True)
    sigma: float = eqx.field(default=1.0, static=True)
    dim: int = eqx.field(default=3, static=True)

    def __check_init__(self) -> None:
        v.nonnegative("kernel.alpha1", self.alpha)
        v.positive("kernel.sigma", self.sigma)
        v.positive_int("kernel.dim", self.dim)

    def profile(self, d2: Array) -> Array:
        return self.alpha * jnp.exp(-d2 / (2.0 * self.sigma**2))

    def normalised(self) -> GaussianKernel:
        return GaussianKernel(alpha=1.0, sigma=self.sigma, dim=self.dim)

    @property
    def length_scale(self) -> float:
        return float(self.sigma)

    @property
    def weight(self) -> float:
        return self.alpha

    def describe(self) -> dict:
        return super().describe() | {"alpha": self.alpha, "sigma": self.sigma}


class InverseMultiquadricKernel(RadialKernel):
    """``K(x, y) = alpha * (1 + ||x - y||^2 / c^2)^(-beta)``, positive definite for ``beta > 0``.

    With ``beta = 1/2`` it is a regularised inverse distance: ``alpha c / sqrt(c^2 + ||x - y||^2)``.
    """

    alpha: float = eqx.field(default=1.0, static=True)
    c: float = eqx.field(default=1.0, static=True)
    beta: float = eqx.field(default=0.5, static=True)
    dim: int = eqx.field(default=3, static=True)

    def __check_init__(self) -> None:
        v.nonnegative("kernel.alpha1", self.alpha)
        v.positive("kernel.c", self.c)
        v.positive("kernel.beta", self.beta)
        v.positive_int("kernel.dim", self.dim)

    def profile(self, d2: Array) -> Array:
        return self.alpha * (1.0 + d2 / self.c**2) ** (-self.beta)

    def normalised(self) -> InverseMultiquadricKernel:
        return InverseMultiquadricKernel(alpha=1.0, c=self.c, beta=self.beta, dim=self.dim)

    @property
    def length_scale(self) -> float:
        return float(self.c)

    @property
    def weight(self) -> float:
        return self.alpha

    def describe(self) -> dict:
        return super().describe() | {"alpha": self.alpha, "c": self.c, "beta": self.beta}


class CustomKernel(Kernel):
    """User kernel: a JAX-traceable symmetric ``fn(x, y) -> scalar`` on ``dim``-dimensional positions."""

    fn: Callable[[Array, Array], Array] = eqx.field(static=True, kw_only=True)
    dim: int = eqx.field(default=3, static=True)
    invariant: bool = eqx.field(default=False, static=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"kernel.fn: expected a callable K(x, y), got {self.fn!r}")
        check_identity_name("kernel.identity", self.identity)
        v.positive_int("kernel.dim", self.dim)

    @property
    def translation_invariant(self) -> bool:
        return self.invariant

    def __call__(self, x: Array, y: Array) -> Array:
        return self.fn(x, y)

    def describe(self) -> dict:
        return super().describe() | {"fn": callable_identity(self.fn, self.identity)}


KERNELS: dict[str, type[Kernel]] = {"gaussian": GaussianKernel, "imq": InverseMultiquadricKernel}


def kernel_from_description(d: object) -> Kernel:
    """The built-in kernel that ``describe()`` gave ``d`` (what a stored Nystrom map records of its kernel)."""
    classes = {
        "GaussianKernel": (GaussianKernel, ("alpha", "sigma")),
        "InverseMultiquadricKernel": (InverseMultiquadricKernel, ("alpha", "c", "beta")),
    }
    if not isinstance(d, dict) or d.get("type") not in classes:
        raise ValueError(f"kernel: expected the description of a built-in kernel (Gaussian or IMQ), got {d!r:.120}")
    cls, names = classes[d["type"]]
    return cls(**{k: float(d[k]) for k in names}, dim=int(d["dim"]))
