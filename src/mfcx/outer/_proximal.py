"""The paper's outer loop: a proximal step on the dual variables (paper eq. dual_update), with a fixed step."""

from __future__ import annotations

import equinox as eqx
from jax import Array

from .. import _validate as v
from .._dual import dual_update
from .._problem import Problem
from ._protocol import Measures, OuterLoop


class ProximalDual(OuterLoop):
    """``a^{k+1} = (I + h_a K_r^-1)^-1 (a^k + h_a c^k)`` with ``h_a = h gamma`` (see :mod:`mfcx._dual`).

    Its state is ``a`` itself. It stops when the primal, dual and MFC criteria are all below the tolerance, and
    then returns ``(theta^{k+1}, a^k)``: the controls are optimal for the returned ``a``, so reusing ``a``
    reproduces them.

    Attributes:
        gamma: proximal parameter; ``h_a = h * gamma``. With ``K_r = I`` the step moves ``a`` a fraction
            ``h_a / (1 + h_a)`` of the way to ``K_r c``. The default 10 (``h_a = 0.2`` at h = 0.02) was chosen by
            a sweep on the quadrotor: ``h_a = 1`` oscillates (the dual residual stalls near 100), ``h_a = 0.04``
            converges steadily but five times slower (README, "Choosing γ").
    """

    gamma: float = eqx.field(default=10.0, static=True)

    def __check_init__(self) -> None:
        v.positive("outer.gamma", self.gamma)

    def h_a(self, problem: Problem) -> float:
        return problem.grid.h * self.gamma

    def init(self, problem: Problem, a0: Array) -> Array:
        return a0

    def prices(self, state: Array) -> Array:
        return state

    def step(self, problem: Problem, state: Array, measures: Measures) -> Array:
        return dual_update(state, measures.c, problem.expansion.K_r.astype(state.dtype), self.h_a(problem))
