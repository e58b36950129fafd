"""A damped Newton step on the dual function, from every agent's own curvature model (conjugate gradients).

The dual function ``D(a) = mean_i min_theta phi_i(theta; a) - (h/2) sum_k a_k^T K_r^-1 a_k`` has the gradient
``h (c - a K_r^-1)`` (``c`` the mean features at the agents' best responses) and, since an agent's best response
moves with ``a`` by ``d theta_i / d a = -H_i^-1 h J_i^T`` (``H_i`` the Hessian of its objective, ``J_i`` the
Jacobian of its features along its path in its controls), the Hessian ``-h (K_r^-1 + h M)`` with the mean
``M = mean_i J_i H_i^-1 J_i^T``, positive semidefinite where the agents' problems are convex near their controls.
The Newton step solves ``(K_r^-1 + h M) d = c - a K_r^-1`` by a few conjugate-gradient iterations. ``M v`` is one
pass over the swarm (:meth:`mfcx.PrimalDual.solve`): each agent takes the gradient of ``v``'s priced features in
its controls, applies its primal solver's inverse Hessian model (:meth:`mfcx.PrimalSolver.inverse_hessian`, the
L-BFGS pairs it keeps anyway) and pushes the result forward through its features; the swarm's one reduction sums
them. The proximal step with ``K_r = I`` moves ``a`` by ``h_a / (1 + h_a) (c - a)`` in every direction; the
Newton step divides each direction by its own ``1 + h lambda`` instead, where ``lambda`` is ``M``'s eigenvalue.

Measured (docs/solver.md, "The dual Newton step (an option)"; the loops alone, no error target): 9-11 updates on the
LQ problems against the default loop's 57-71; quad-100 37 against 67; quad-1k 18 (13 with 40 L-BFGS iterations per
update) against 26, in about the same time; quad-5k 11 with 30 iterations against 22; at 20 and 50 agents, where the
best responses jump, it does not converge. So it is not the default; ``solver.fallback.first = "newton"`` hands a
stalled Newton loop to the descent loop.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .. import _validate as v
from .._dual import dual_update
from .._problem import Problem
from ._protocol import Measures, OuterLoop


class NewtonState(NamedTuple):
    """The prices, the share of the Newton step taken next, and the dual residual the last step started from."""

    a: Array
    damping: Array
    last: Array  # the dual residual at the previous update (inf before the first)


class NewtonDual(OuterLoop):
    """``a^{k+1} = a^k + damping_k d``, ``d`` the conjugate-gradient solution of ``(K_r^-1 + h M) d = c - a K_r^-1``.

    The solve gives the step the direction in :attr:`Measures.newton`; where it is missing or not finite, the step
    is the proximal one of ``gamma``. The share taken adapts to what the last step achieved: a Newton step whose
    model is right takes the dual residual from ``r`` to ``(1 - damping) r``; when it fell at least halfway to that
    (below ``(1 - damping / 2) r``) the next share is ``grow`` times larger (at most 1), when it rose the share is
    halved (at least ``min_damping``, or ``damping`` if smaller), otherwise it stays.

    Attributes:
        damping: the first share of the Newton step (0.5: full steps from the start oscillated on quad-1k at 40
            L-BFGS iterations per update, whose best responses follow ``a`` more closely than the agents' curvature
            models predict far from the solution).
        grow: the share's factor after a step that went as predicted.
        min_damping: the smallest share a halving leaves (``damping`` itself where that is smaller).
        cg: conjugate-gradient iterations per update, each one pass over the swarm.
        gamma: the proximal step's parameter, for an update without a finite direction.
    """

    damping: float = eqx.field(default=0.5, static=True)
    grow: float = eqx.field(default=1.5, static=True)
    min_damping: float = eqx.field(default=0.1, static=True)
    cg: int = eqx.field(default=4, static=True)
    gamma: float = eqx.field(default=10.0, static=True)

    def __check_init__(self) -> None:
        for name in ("damping", "min_damping"):  # shares of the step: in (0, 1]
            if v.positive(f"outer.{name}", getattr(self, name)) > 1.0:
                raise ValueError(f"outer.{name}: expected a share of at most 1, got {getattr(self, name)}")
        if v.finite_scalar("outer.grow", self.grow) < 1.0:
            raise ValueError(f"outer.grow: expected a factor of at least 1, got {self.grow}")
        v.positive_int("outer.cg", self.cg)
        v.positive("outer.gamma", self.gamma)

    def curvature(self, state: NewtonState) -> int:
        return self.cg

    def init(self, problem: Problem, a0: Array) -> NewtonState:
        return NewtonState(a0, jnp.asarray(self.damping, a0.dtype), jnp.asarray(jnp.inf, a0.dtype))

    def prices(self, state: NewtonState) -> Array:
        return state.a

    def step(self, problem: Problem, state: NewtonState, measures: Measures) -> NewtonState:
        a, share, dtype = state.a, state.damping, state.a.dtype
        K_r = problem.expansion.K_r.astype(dtype)
        proximal = dual_update(a, measures.c, K_r, problem.grid.h * self.gamma)
        dual = measures.dual.astype(dtype)
        went_well = jnp.isfinite(state.last) & (dual < (1.0 - 0.5 * share) * state.last)
        rose = dual > state.last
        share = jnp.where(went_well, jnp.minimum(1.0, self.grow * share), share)
        share = jnp.where(rose, jnp.maximum(min(self.min_damping, self.damping), 0.5 * share), share)
        if measures.newton is None:
            return NewtonState(proximal, share, dual)
        d = measures.newton.astype(dtype)
        return NewtonState(jnp.where(jnp.all(jnp.isfinite(d)), a + share * d, proximal), share, dual)


def conjugate_gradients(apply, b: Array, iterations: int) -> Array:
    """``iterations`` conjugate-gradient steps on ``apply(d) = b`` from 0 (``apply`` symmetric positive definite; its
    arrays of any shape, the inner product over all entries). Stops early at a zero residual or where a
    direction's curvature is not positive (the iterate so far is returned)."""
    d = jnp.zeros_like(b)
    res, rs = b, jnp.sum(b * b)
    p = res
    for _ in range(iterations):
        if not float(rs) > 0.0:
            break
        Ap = apply(p)
        curv = jnp.sum(p * Ap)
        if not float(curv) > 0.0:
            break
        alpha = rs / curv
        d, res = d + alpha * p, res - alpha * Ap
        rs_new = jnp.sum(res * res)
        p, rs = res + (rs_new / rs) * p, rs_new
    return d
