"""Uniform time grid and one-step integrators (PROBLEMS.md, "Common discretisation").

States live on ``t_0 = 0 < t_1 < ... < t_n = T`` with ``h = T / n``; controls are piecewise constant,
``theta_k`` acting on ``[t_k, t_{k+1})``. Forward Euler is the default, classical RK4 an option.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import jax.numpy as jnp
from jax import Array

from . import _validate as v

Scheme = Literal["euler", "rk4"]
SCHEMES: tuple[str, ...] = ("euler", "rk4")


@dataclass(frozen=True)
class TimeGrid:
    """A uniform time grid with ``n`` steps on ``[0, T]``.

    Attributes:
        T: horizon (> 0).
        n: number of steps (>= 1); there are ``n`` controls and ``n + 1`` states.
        scheme: ``"euler"`` (forward Euler, the paper's direct transcription) or ``"rk4"``.
    """

    T: float = 1.0
    n: int = 50
    scheme: Scheme = "euler"

    def __post_init__(self) -> None:
        object.__setattr__(self, "T", v.positive("grid.T", self.T))
        object.__setattr__(self, "n", v.positive_int("grid.n", self.n))
        if self.scheme not in SCHEMES:
            raise ValueError(f"grid.scheme: expected one of {', '.join(SCHEMES)}, got {self.scheme!r}")

    @property
    def h(self) -> float:
        """The step ``T / n``."""
        return self.T / self.n

    def times(self) -> Array:
        """All ``n + 1`` grid times ``t_0 .. t_n``."""
        return jnp.arange(self.n + 1) * self.h

    def step(self, f: Callable[[Array, Array, Array], Array], t: Array, z: Array, u: Array) -> Array:
        """One step ``z_k -> z_{k+1}`` of ``dz/dt = f(t, z, u)`` with ``u`` held constant."""
        h = self.h
        if self.scheme == "euler":
            return z + h * f(t, z, u)
        k1 = f(t, z, u)
        k2 = f(t + h / 2, z + (h / 2) * k1, u)
        k3 = f(t + h / 2, z + (h / 2) * k2, u)
        k4 = f(t + h, z + h * k3, u)
        return z + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
