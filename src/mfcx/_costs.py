"""Running, state and terminal costs of one agent (PROBLEMS.md, "Per-agent cost"; paper eq. lagrangian_double).

Discretised per-agent cost (minimised; the paper's saddle form maximises its negative)::

    h * sum_{k=0}^{n-1} L(t_k, z_k, theta_k)  +  h * sum_{k=1}^{n} V(t_k, z_k)  +  G(z_n)

``L`` is the control-dependent running cost (default ``||theta||^2``), ``V`` the state cost (default
``alpha2 * Q(p(z))`` with the box-gated Gaussian obstacles), ``G`` the terminal cost.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _validate as v
from ._identity import callable_identity, check_identity_name

OBSTACLE_VARIANTS: tuple[str, ...] = ("paper", "offset", "smooth")
INDICATOR_GATED: tuple[str, ...] = ("paper", "offset")  # a jump of the cost at each box face: zero gate derivative


class RunningCost(eqx.Module):
    """Abstract control-dependent running cost ``L(t, z, u)``, evaluated at ``k = 0 .. n-1``."""

    @abc.abstractmethod
    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        """The running cost of one agent at one time (a scalar)."""

    def describe(self) -> dict:
        return {"type": type(self).__name__}


class StateCost(eqx.Module):
    """Abstract state cost ``V(t, z)``, evaluated at ``k = 1 .. n``."""

    @abc.abstractmethod
    def __call__(self, t: Array, z: Array) -> Array:
        """The state cost of one agent at one time (a scalar)."""

    def describe(self) -> dict:
        return {"type": type(self).__name__}


class TerminalCost(eqx.Module):
    """Abstract terminal cost ``G(z_n)``."""

    @abc.abstractmethod
    def __call__(self, z: Array) -> Array:
        """The terminal cost of one agent (a scalar)."""

    def describe(self) -> dict:
        return {"type": type(self).__name__}


class ControlEnergy(RunningCost):
    """``L(t, z, u) = weight * ||u||^2`` (the paper's kinetic term, weight 1)."""

    weight: float = eqx.field(default=1.0, static=True)

    def __check_init__(self) -> None:
        v.nonnegative("running_cost.weight", self.weight)

    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        return self.weight * jnp.sum(u * u)

    def describe(self) -> dict:
        return super().describe() | {"weight": self.weight}


class ZeroStateCost(StateCost):
    """``V = 0`` (the quadrotor preset: alpha2 = 0)."""

    def __call__(self, t: Array, z: Array) -> Array:
        return jnp.zeros((), dtype=z.dtype)


class BoxGaussian(eqx.Module):
    """One obstacle: a Gaussian density ``N(mean, diag(variance))`` gated by the box ``[lower, upper]``."""

    lower: tuple[float, ...] = eqx.field(static=True)
    upper: tuple[float, ...] = eqx.field(static=True)
    mean: tuple[float, ...] = eqx.field(static=True)
    variance: tuple[float, ...] = eqx.field(static=True)

    def __check_init__(self) -> None:
        lo, _ = v.box("obstacle.box", self.lower, self.upper)
        v.finite_vector("obstacle.mean", self.mean, lo.shape[0])
        var = v.finite_vector("obstacle.variance", self.variance, lo.shape[0])
        if np.any(var <= 0):
            raise ValueError(f"obstacle.variance: expected positive variances, got {list(self.variance)}")

    def density(self, p: Array) -> Array:
        mean, var = jnp.asarray(self.mean), jnp.asarray(self.variance)
        norm = (2 * jnp.pi) ** (-len(self.mean) / 2) / jnp.sqrt(jnp.prod(var))
        return norm * jnp.exp(-0.5 * jnp.sum((p - mean) ** 2 / var))

    def inside(self, p: Array) -> Array:
        return jnp.all((p >= jnp.asarray(self.lower)) & (p <= jnp.asarray(self.upper)))

    def soft_inside(self, p: Array, sharpness: float) -> Array:
        lo, hi = jnp.asarray(self.lower), jnp.asarray(self.upper)
        return jnp.prod(jax.nn.sigmoid(sharpness * (p - lo)) * jax.nn.sigmoid(sharpness * (hi - p)))

    def describe(self) -> dict:
        return {
            "lower": list(self.lower),
            "upper": list(self.upper),
            "mean": list(self.mean),
            "variance": list(self.variance),
        }


class Obstacles(StateCost):
    """``V(t, z) = alpha2 * Q(p(z))`` with box-gated Gaussian obstacles (paper §V-B1, after Onken et al.).

    Variants of ``Q``:
      * ``"paper"``: ``sum_j N_j(p) 1_{B_j}(p)`` (default; discontinuous at the box faces);
      * ``"offset"``: ``(sum_j N_j(p) + 999) 1_{union B_j}(p)`` (the obstacle source's formula);
      * ``"smooth"``: ``sum_j N_j(p) s_j(p)`` with logistic box edges
        ``s_j(p) = prod_i sigmoid(k (p_i - lo_i)) sigmoid(k (hi_i - p_i))`` of sharpness ``k``.
    """

    alpha2: float = eqx.field(static=True)
    obstacles: tuple[BoxGaussian, ...] = eqx.field(static=True)
    variant: str = eqx.field(default="paper", static=True)
    sharpness: float = eqx.field(default=10.0, static=True)
    position_dim: int = eqx.field(default=3, static=True)

    def __check_init__(self) -> None:
        v.nonnegative("state_cost.alpha2", self.alpha2)
        v.positive("state_cost.sharpness", self.sharpness)
        if self.variant not in OBSTACLE_VARIANTS:
            raise ValueError(
                f"state_cost.variant: expected one of {', '.join(OBSTACLE_VARIANTS)}, got {self.variant!r}"
            )
        for i, ob in enumerate(self.obstacles):
            if len(ob.mean) != self.position_dim:
                raise ValueError(
                    f"state_cost.obstacles[{i}]: expected {self.position_dim}-D boxes (the position dimension), got {len(ob.mean)}-D"
                )

    def q(self, p: Array) -> Array:
        """The obstacle function ``Q(p)`` (without ``alpha2``)."""
        if not self.obstacles:
            return jnp.zeros((), dtype=p.dtype)
        dens = jnp.stack([ob.density(p) for ob in self.obstacles])
        if self.variant == "smooth":
            gates = jnp.stack([ob.soft_inside(p, self.sharpness) for ob in self.obstacles])
            return jnp.sum(dens * gates)
        inside = jnp.stack([ob.inside(p) for ob in self.obstacles])
        if self.variant == "offset":
            return jnp.where(jnp.any(inside), jnp.sum(dens) + 999.0, 0.0)
        return jnp.sum(jnp.where(inside, dens, 0.0))

    def boxes(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """The obstacle boxes as (lower, upper) corners (for figures and the viewer)."""
        return [(tuple(map(float, ob.lower)), tuple(map(float, ob.upper))) for ob in self.obstacles]

    def inside(self, p: Array) -> Array:
        """Whether position ``p`` lies in any obstacle box (for metrics)."""
        if not self.obstacles:
            return jnp.zeros((), dtype=bool)
        return jnp.any(jnp.stack([ob.inside(p) for ob in self.obstacles]))

    def __call__(self, t: Array, z: Array) -> Array:
        return self.alpha2 * self.q(z[: self.position_dim])

    def describe(self) -> dict:
        return super().describe() | {
            "alpha2": self.alpha2,
            "variant": self.variant,
            "sharpness": self.sharpness,
            "obstacles": [ob.describe() for ob in self.obstacles],
        }


class QuadraticTerminal(TerminalCost):
    """``G(z) = (alpha3 / 2) ||z - target||^2`` (paper eq. terminal_cost)."""

    alpha3: float = eqx.field(static=True)
    target: tuple[float, ...] = eqx.field(static=True)

    def __check_init__(self) -> None:
        v.nonnegative("terminal_cost.alpha3", self.alpha3)
        v.finite_vector("terminal_cost.target", self.target)

    def __call__(self, z: Array) -> Array:
        diff = z - jnp.asarray(self.target, dtype=z.dtype)
        return 0.5 * self.alpha3 * jnp.sum(diff * diff)

    def describe(self) -> dict:
        return super().describe() | {"alpha3": self.alpha3, "target": list(self.target)}


class CustomRunningCost(RunningCost):
    """User running cost: any JAX-traceable ``fn(t, z, u) -> scalar``."""

    fn: Callable[[Array, Array, Array], Array] = eqx.field(static=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"cost.fn: expected a callable, got {self.fn!r}")
        check_identity_name("cost.identity", self.identity)

    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        return self.fn(t, z, u)

    def describe(self) -> dict:
        return super().describe() | {"fn": callable_identity(self.fn, self.identity)}


class CustomStateCost(StateCost):
    """User state cost: any JAX-traceable ``fn(t, z) -> scalar``."""

    fn: Callable[[Array, Array], Array] = eqx.field(static=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"cost.fn: expected a callable, got {self.fn!r}")
        check_identity_name("cost.identity", self.identity)

    def __call__(self, t: Array, z: Array) -> Array:
        return self.fn(t, z)

    def describe(self) -> dict:
        return super().describe() | {"fn": callable_identity(self.fn, self.identity)}


class CustomTerminalCost(TerminalCost):
    """User terminal cost: any JAX-traceable ``fn(z) -> scalar``."""

    fn: Callable[[Array], Array] = eqx.field(static=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"cost.fn: expected a callable, got {self.fn!r}")
        check_identity_name("cost.identity", self.identity)

    def __call__(self, z: Array) -> Array:
        return self.fn(z)

    def describe(self) -> dict:
        return super().describe() | {"fn": callable_identity(self.fn, self.identity)}


def paper_obstacles() -> tuple[BoxGaussian, BoxGaussian]:
    """The two obstacles A and B of the double-integrator experiment (PROBLEMS.md)."""
    a = BoxGaussian(lower=(-2.0, -0.5, 0.0), upper=(2.0, 0.5, 7.0), mean=(0.0, 0.0, 2.0), variance=(9.0, 3.0, 9.0))
    b = BoxGaussian(lower=(2.0, -1.0, 0.0), upper=(4.0, 1.0, 4.0), mean=(2.5, 0.0, 2.0), variance=(9.0, 3.0, 3.0))
    return a, b
