"""Anderson acceleration of the proximal dual step, safeguarded: the same fixed point, in fewer dual updates.

The paper's outer loop is the fixed-point iteration ``a <- T(a)`` with ``T(a) = (I + h_a K_r^-1)^-1 (a + h_a c(a))``
(:class:`mfcx.ProximalDual`), where ``c(a)`` is the agents' mean features after their primal step against ``a``.
Its fixed points are those of the plain loop (``a = K_r c``), and near one it contracts by a fixed factor (0.83
per update on quad-1k). Anderson acceleration (type II, Walker & Ni 2011) keeps the last ``memory`` pairs
``(a_j, T(a_j))`` and steps to ``sum_j alpha_j T(a_j)`` with the weights (summing to 1) that minimise the norm of
``sum_j alpha_j (T(a_j) - a_j)``: a secant model of the map, built from what the loop measures, with no step size
to tune beyond the plain step's own ``gamma``.

Safeguard: when the fixed-point residual ``||T(a) - a||`` grows above ``restart`` times the previous one,
the memory is cleared and the plain step ``T(a)`` taken (the accelerated model was wrong: the agents' best
responses jumped). The whole memory is the loop's state, so a checkpoint resumes it bit for bit.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .. import _validate as v
from .._problem import Problem
from ._protocol import Measures, OuterLoop
from ._proximal import ProximalDual


class AndersonState(NamedTuple):
    """The prices, the last ``memory`` iterates and their images under the plain step, and the safeguard's record."""

    a: Array  # (n, r) the prices the agents see next
    xs: Array  # (m, n * r) past prices a_j
    gs: Array  # (m, n * r) their plain steps T(a_j)
    valid: Array  # (m,) which slots hold a pair
    k: Array  # pairs stored so far (the next slot is k mod m)
    best: Array  # the previous fixed-point residual norm


class AndersonDual(OuterLoop):
    """The proximal dual step of :class:`mfcx.ProximalDual`, Anderson-accelerated with a restart safeguard.

    Attributes:
        gamma: the plain step's proximal parameter (``h_a = h gamma``), as in :class:`mfcx.ProximalDual`.
        memory: pairs kept (the secant model's size).
        restart: clear the memory when the residual exceeds this multiple of the previous one.
        regularisation: Tikhonov term of the weights' least squares, relative to the largest squared residual.
    """

    gamma: float = eqx.field(default=10.0, static=True)
    memory: int = eqx.field(default=5, static=True)
    restart: float = eqx.field(default=1.2, static=True)
    regularisation: float = eqx.field(default=1e-8, static=True)

    def __check_init__(self) -> None:
        v.positive("outer.gamma", self.gamma)
        v.positive_int("outer.memory", self.memory)
        if not self.restart >= 1:
            raise ValueError(f"outer.restart: expected a number of at least 1, got {self.restart!r}")
        v.positive("outer.regularisation", self.regularisation)

    def init(self, problem: Problem, a0: Array) -> AndersonState:
        m, size = self.memory, a0.size
        return AndersonState(
            a=a0,
            xs=jnp.zeros((m, size), a0.dtype),
            gs=jnp.zeros((m, size), a0.dtype),
            valid=jnp.zeros(m, bool),
            k=jnp.zeros((), jnp.int32),
            best=jnp.asarray(jnp.finfo(a0.dtype).max, a0.dtype),  # finite: checkpoints hold finite numbers only
        )

    def prices(self, state: AndersonState) -> Array:
        return state.a

    def step(self, problem: Problem, state: AndersonState, measures: Measures) -> AndersonState:
        a = state.a
        g = ProximalDual(gamma=self.gamma).step(problem, a, measures)  # the plain step T(a)
        res = jnp.linalg.norm(g - a)
        restart = res > self.restart * state.best
        valid = jnp.where(restart, jnp.zeros_like(state.valid), state.valid)
        slot = state.k % self.memory
        xs = state.xs.at[slot].set(a.ravel())
        gs = state.gs.at[slot].set(g.ravel())
        valid = valid.at[slot].set(True)
        F = jnp.where(valid[:, None], gs - xs, 0.0)  # residuals, one row per stored pair
        gram = F @ F.T
        lam = self.regularisation * jnp.maximum(jnp.max(jnp.diag(gram)), jnp.finfo(a.dtype).tiny)
        pair = valid[:, None] & valid[None, :]
        gram = jnp.where(pair, gram, 0.0) + jnp.diag(jnp.where(valid, lam, 1.0))
        w = jnp.linalg.solve(gram, valid.astype(a.dtype))
        alpha = jnp.where(valid, w, 0.0) / jnp.sum(jnp.where(valid, w, 0.0))
        accelerated = (alpha @ gs).reshape(a.shape)
        ok = jnp.all(jnp.isfinite(accelerated))
        return AndersonState(
            a=jnp.where(ok, accelerated, g),
            xs=xs,
            gs=gs,
            valid=valid,
            k=state.k + 1,
            best=res,
        )
