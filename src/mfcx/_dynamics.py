"""Agent dynamics ``dz/dt = f(t, z, u)``, written for ONE agent at ONE time (batch with ``vmap``).

Every model declares its state dimension ``d``, control dimension ``q`` and which state components are the
position ``p(z)`` on which the interaction kernel and the obstacles act (the first three by default).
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


class Dynamics(eqx.Module):
    """Abstract base: ``__call__(t, z, u) -> dz/dt`` with ``z`` of shape (d,) and ``u`` of shape (q,)."""

    # Concrete models define a static field ``position_dim``.

    @property
    @abc.abstractmethod
    def state_dim(self) -> int:
        """The state dimension d."""

    @property
    @abc.abstractmethod
    def control_dim(self) -> int:
        """The control dimension q."""

    @abc.abstractmethod
    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        """The time derivative ``f(t, z, u)`` of one agent's state."""

    def position(self, z: Array) -> Array:
        """The position ``p(z)``: the first ``position_dim`` state components."""
        return z[..., : self.position_dim]

    def describe(self) -> dict:
        """A JSON-able description used for the problem fingerprint."""
        return {"type": type(self).__name__, "state_dim": self.state_dim, "control_dim": self.control_dim}


class DoubleIntegrator(Dynamics):
    """Point mass in R^3: ``z = (p, v)``, ``u = acceleration``, ``f = (v, u)`` (paper §V-B1; d = 6, q = 3)."""

    position_dim: int = eqx.field(default=3, static=True)

    @property
    def state_dim(self) -> int:
        return 6

    @property
    def control_dim(self) -> int:
        return 3

    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        return jnp.concatenate([z[3:6], u])


class Quadrotor(Dynamics):
    """Quadrotor of the paper (§V-B2; d = 12, q = 4).

    State ``(x, y, z, psi, theta, phi, v_x, v_y, v_z, v_psi, v_theta, v_phi)``, control
    ``(u, tau_psi, tau_theta, tau_phi)``: thrust ``u`` along the body axis and the three angular accelerations.
    """

    mass: float = eqx.field(default=1.0, static=True)
    gravity: float = eqx.field(default=9.81, static=True)
    position_dim: int = eqx.field(default=3, static=True)

    def __check_init__(self) -> None:
        v.positive("dynamics.mass", self.mass)
        v.nonnegative("dynamics.gravity", self.gravity)

    @property
    def state_dim(self) -> int:
        return 12

    @property
    def control_dim(self) -> int:
        return 4

    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        psi, theta, phi = z[3], z[4], z[5]
        thrust = u[0] / self.mass
        sps, cps = jnp.sin(psi), jnp.cos(psi)
        sth, cth = jnp.sin(theta), jnp.cos(theta)
        sph, cph = jnp.sin(phi), jnp.cos(phi)
        ax = thrust * (sph * sps + cph * cps * sth)
        ay = thrust * (-cps * sph + cph * sth * sps)
        az = thrust * cth * cph - self.gravity
        return jnp.concatenate([z[6:12], jnp.stack([ax, ay, az]), u[1:4]])

    def describe(self) -> dict:
        return super().describe() | {"mass": self.mass, "gravity": self.gravity}


class CustomDynamics(Dynamics):
    """User dynamics: any JAX-traceable ``fn(t, z, u) -> dz/dt`` with declared dimensions.

    The output shape is checked once at construction (by abstract evaluation, no FLOPs spent). The problem's
    fingerprint hashes ``fn`` with everything it closes over and reads (:mod:`mfcx._identity`); where that cannot
    be established (``fn`` uses an object of unknown kind), ``identity="my-dynamics-v1"`` names it instead.
    """

    fn: Callable[[Array, Array, Array], Array] = eqx.field(static=True, kw_only=True)
    d: int = eqx.field(static=True, kw_only=True)
    q: int = eqx.field(static=True, kw_only=True)
    position_dim: int = eqx.field(default=3, static=True)
    name: str = eqx.field(default="custom", static=True)
    identity: str | None = eqx.field(default=None, static=True, kw_only=True)

    def __check_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"dynamics.fn: expected a callable f(t, z, u), got {self.fn!r}")
        check_identity_name("dynamics.identity", self.identity)
        v.positive_int("dynamics.state_dim", self.d)
        v.positive_int("dynamics.control_dim", self.q)
        v.positive_int("dynamics.position_dim", self.position_dim)
        if self.position_dim > self.d:
            raise ValueError(f"dynamics.position_dim: expected at most state_dim={self.d}, got {self.position_dim}")
        try:
            out = jax.eval_shape(
                self.fn,
                jax.ShapeDtypeStruct((), jnp.result_type(float)),
                jax.ShapeDtypeStruct((self.d,), jnp.result_type(float)),
                jax.ShapeDtypeStruct((self.q,), jnp.result_type(float)),
            )
        except Exception as exc:  # the user's function failed to trace: report it as a config error
            raise ValueError(
                f"dynamics.fn: calling it with z of shape ({self.d},) and u of shape ({self.q},) failed: {exc}"
            ) from None
        if getattr(out, "shape", None) != (self.d,):
            raise ValueError(
                f"dynamics.fn: expected an output of shape ({self.d},) (state_dim), got {getattr(out, 'shape', out)}"
            )

    @property
    def state_dim(self) -> int:
        return self.d

    @property
    def control_dim(self) -> int:
        return self.q

    def __call__(self, t: Array, z: Array, u: Array) -> Array:
        return self.fn(t, z, u)

    def describe(self) -> dict:
        return super().describe() | {"name": self.name, "fn": callable_identity(self.fn, self.identity)}
