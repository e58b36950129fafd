"""Per-agent iLQR (Gauss-Newton DDP) on the agent's problem in stages, with an adaptive Levenberg-Marquardt term.

One iteration for ONE agent (:class:`mfcx.AgentProblem`: ``z_{k+1} = f_k(z_k, u_k)``, cost
``sum_k l_k(z_k, u_k) + l_n(z_n)``), trajax's and Tassa et al.'s shape:

1. roll out ``z_0 .. z_n`` under the controls ``u``;
2. linearise the dynamics, ``A_k = df_k/dz``, ``B_k = df_k/du`` (``jacfwd``: any user dynamics), and quadratise
   every stage cost: gradients ``l_z, l_u`` and the full Hessians ``l_zz, l_uz, l_uu`` (running, state,
   obstacle and interaction terms ``a_k^T zeta_k(p(z))`` included; the dynamics' second derivatives are left
   out: Gauss-Newton);
3. the Riccati backward pass from ``V_z = l_{n,z}``, ``V_zz = l_{n,zz}``::

       Q_u = l_u + B^T V_z'     Q_uu = l_uu + B^T V_zz' B + mu I     Q_uz = l_uz + B^T V_zz' A
       k = -Q_uu^-1 Q_u         K = -Q_uu^-1 Q_uz

   where ``mu >= 0`` is the agent's own Levenberg-Marquardt term; the interaction and obstacle terms can make the
   model indefinite. The pass runs for a ladder of terms at once (``mu, mu f, mu f^2, mu f^3``, or ``0, mu_min,
   ...`` when ``mu`` is 0) and the smallest for which every ``Q_uu`` has a Cholesky factor is used;
4. the forward pass ``u_k = u_k + alpha k_k + K_k (z_k' - z_k)`` for every candidate ``alpha`` of ``steps`` AT
   ONCE (no agent waits for another's line search), keeping the lowest cost among the candidates that pass an
   Armijo test against the model's first-order decrease ``alpha sum_k k_k^T Q_u`` (negative whenever every
   ``Q_uu`` is positive definite). If none passes, the agent keeps its controls and ``mu`` grows; after a success
   it shrinks. The agent's cost therefore never increases.

The exact gradient of the cost with respect to the controls (``l_u + B^T lambda'`` with the costate
``lambda = l_z + A^T lambda'``) is computed in the same backward pass: an agent whose gradient norm is at most
``tol`` takes no step and stops (with ``tol`` > 0 it is checked before the first iteration too). The budget is a
fixed iteration count, the same for every agent; a vmapped batch runs until its last agent has stopped or spent
it (with ``tol`` > 0 a while loop; with 0, the default, the fixed count of a scan), and a stopped agent is left as
it was, so each agent's result does not depend on the agents beside it. On a linear-quadratic agent (linear
dynamics, quadratic costs, affine features) with ``mu = 0`` the first full step is the exact minimiser.

At a face of the paper's box-gated obstacles (an indicator times a Gaussian), the gate's derivative is zero:
iLQR sees the Gaussian's gradient and Hessian inside the box and nothing outside it, and the cost jumps at the
face. The line search compares true costs, so a step across a face is taken only if it lowers the cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .. import _validate as v
from .._config import ILQR_STEPS
from ._protocol import PrimalSolver

ARMIJO = 1e-4
LADDER = 4  # regularisation terms tried at once in one backward pass: mu, mu f, mu f^2, mu f^3


class ILQRState(NamedTuple):
    """One agent's carried state: its Levenberg-Marquardt term."""

    mu: Array  # () >= 0


def _stages(agent) -> tuple[Callable, Callable, Callable]:
    if not all(hasattr(agent, name) for name in ("dynamics", "stage_cost", "terminal_cost", "x0")):
        raise ValueError(
            "primal: ILQR needs the agent's problem in stages (an mfcx.AgentProblem with dynamics, stage_cost and "
            f"terminal_cost), got {type(agent).__name__}"
        )
    return agent.dynamics, agent.stage_cost, agent.terminal_cost


def _rollout(f: Callable, x0: Array, us: Array) -> Array:
    ks = jnp.arange(us.shape[0])

    def step(z, ku):
        k, u = ku
        z_next = f(z, u, k)
        return z_next, z_next

    _, zs = jax.lax.scan(step, x0, (ks, us))
    return jnp.concatenate([x0[None], zs])


def _total(cost_k: Callable, cost_n: Callable, zs: Array, us: Array) -> Array:
    ks = jnp.arange(us.shape[0])
    return jnp.sum(jax.vmap(cost_k)(zs[:-1], us, ks)) + cost_n(zs[-1])


class _Model(NamedTuple):
    """The linear-quadratic model of one agent's problem along a rollout."""

    A: Array  # (n, d, d)
    B: Array  # (n, d, q)
    lz: Array  # (n, d)
    lu: Array  # (n, q)
    lzz: Array  # (n, d, d)
    luz: Array  # (n, q, d)
    luu: Array  # (n, q, q)
    vz: Array  # (d,) terminal gradient
    vzz: Array  # (d, d) terminal Hessian


def linearise(agent, zs: Array, us: Array) -> _Model:
    """Dynamics Jacobians and cost gradients and Hessians at every stage of the rollout ``zs`` under ``us``.

    An agent that gives its own ``stage_derivatives(z, u, k)`` and ``terminal_derivatives(z)`` (as
    :class:`mfcx.AgentProblem` does, differentiating the features in the position coordinates alone) is quadratised
    by them; any other by ``jax.grad`` and ``jax.hessian`` of its stage and terminal costs."""
    f, cost_k, cost_n = _stages(agent)
    ks = jnp.arange(us.shape[0])
    A, B = jax.vmap(jax.jacfwd(f, argnums=(0, 1)))(zs[:-1], us, ks)
    if hasattr(agent, "stage_derivatives") and hasattr(agent, "terminal_derivatives"):
        lz, lu, lzz, luz, luu = jax.vmap(agent.stage_derivatives)(zs[:-1], us, ks)
        vz, vzz = agent.terminal_derivatives(zs[-1])
        return _Model(A, B, lz, lu, lzz, luz, luu, vz, vzz)
    grads = jax.vmap(jax.grad(cost_k, argnums=(0, 1)))(zs[:-1], us, ks)
    (lzz, lzu), (luz, luu) = jax.vmap(jax.hessian(cost_k, argnums=(0, 1)))(zs[:-1], us, ks)
    del lzu
    return _Model(A, B, grads[0], grads[1], lzz, luz, luu, jax.grad(cost_n)(zs[-1]), jax.hessian(cost_n)(zs[-1]))


UNROLL_Q = 12  # controls up to this size: Cholesky written out (elementwise, vectorised over agents); else LAPACK


def _cholesky_solver(a: Array) -> tuple[Callable[[Array], Array], Array]:
    """``solve(rhs) = a^-1 rhs`` by a Cholesky factor of the symmetric ``a`` (q, q), and whether ``a`` is positive
    definite. For small q the factorisation is written out as elementwise arithmetic, which ``vmap`` turns into
    array operations across agents (LAPACK's batched calls cost a call per agent and stage on a CPU)."""
    q = a.shape[-1]
    if q > UNROLL_Q:
        chol = jnp.linalg.cholesky(a)
        ok = jnp.all(jnp.isfinite(chol))
        return (lambda rhs: jax.scipy.linalg.cho_solve((chol, True), rhs)), ok
    L = [[None] * q for _ in range(q)]
    ok = jnp.asarray(True)
    for j in range(q):
        s = a[j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros((), a.dtype))
        ok = ok & (s > 0)
        d = jnp.sqrt(jnp.where(s > 0, s, 1.0))
        L[j][j] = d
        for i in range(j + 1, q):
            L[i][j] = (a[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), a.dtype))) / d

    def solve(rhs: Array) -> Array:
        y = []
        for i in range(q):  # L y = rhs
            y.append((rhs[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(rhs[i]))) / L[i][i])
        x = [None] * q
        for i in reversed(range(q)):  # L^T x = y
            x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, q)), jnp.zeros_like(rhs[i]))) / L[i][i]
        return jnp.stack(x)

    return solve, ok & jnp.all(jnp.isfinite(a))


def backward(m: _Model, mu: Array) -> tuple[Array, Array, Array, Array, Array]:
    """The Riccati pass with the Levenberg-Marquardt term ``mu``.

    Returns ``(k, K, expected, gradient, ok)``: feedforward (n, q), gains (n, q, d), the model's first-order
    decrease ``sum_k k_k^T Q_u`` at ``alpha = 1``, the exact gradient of the cost with respect to the controls
    (n, q), and whether every ``Q_uu`` was positive definite.
    """
    q = m.B.shape[-1]
    eye = jnp.eye(q, dtype=m.lu.dtype)

    def step(carry, s):
        vz, vzz, lam = carry
        A, B, lz, lu, lzz, luz, luu = s
        qz = lz + A.T @ vz
        qu = lu + B.T @ vz
        qzz = lzz + A.T @ vzz @ A
        quz = luz + B.T @ vzz @ A
        quu = luu + B.T @ vzz @ B
        quu = 0.5 * (quu + quu.T) + mu * eye
        solve, ok = _cholesky_solver(quu)
        kff = -solve(qu)
        K = -solve(quz)
        vz_new = qz + K.T @ quu @ kff + K.T @ qu + quz.T @ kff
        vzz_new = qzz + K.T @ quu @ K + K.T @ quz + quz.T @ K
        vzz_new = 0.5 * (vzz_new + vzz_new.T)
        grad_u = lu + B.T @ lam
        lam_new = lz + A.T @ lam
        return (vz_new, vzz_new, lam_new), (kff, K, kff @ qu, grad_u, ok)

    init = (m.vz, m.vzz, m.vz)
    _, (k, K, dec, grad, ok) = jax.lax.scan(step, init, (m.A, m.B, m.lz, m.lu, m.lzz, m.luz, m.luu), reverse=True)
    return k, K, jnp.sum(dec), grad, jnp.all(ok)


def forward(agent, zs: Array, us: Array, k: Array, K: Array, alpha: Array) -> tuple[Array, Array]:
    """Controls and cost of the closed-loop forward pass with step ``alpha``."""
    f, cost_k, cost_n = _stages(agent)
    ks = jnp.arange(us.shape[0])

    def step(z, s):
        kk, z_ref, u_ref, kff, gain = s
        u = u_ref + alpha * kff + gain @ (z - z_ref)
        return f(z, u, kk), (u, cost_k(z, u, kk))

    z_n, (u_new, costs) = jax.lax.scan(step, zs[0], (ks, zs[:-1], us, k, K))
    return u_new, jnp.sum(costs) + cost_n(z_n)


class ILQR(PrimalSolver):
    """Per-agent iLQR with a parallel line search and an adaptive Levenberg-Marquardt term (see the module).

    Attributes:
        iterations: iLQR iterations per call (per dual update).
        steps: the candidate step lengths of the forward pass, tried at once.
        mu_min: the smallest non-zero Levenberg-Marquardt term (below it, ``mu`` is 0: the pure Gauss-Newton step).
        mu_max: the largest.
        mu_factor: how ``mu`` grows after a rejected step (and shrinks after an accepted one).
        tol: per-agent gradient norm at which the agent stops moving.
        ladder: the Levenberg-Marquardt terms tried at once by each backward pass (``mu, mu f, ...``): each costs
            one Riccati pass.
    """

    iterations: int = eqx.field(default=5, static=True)
    steps: tuple[float, ...] = eqx.field(default=ILQR_STEPS, static=True)
    mu_min: float = eqx.field(default=1e-6, static=True)
    mu_max: float = eqx.field(default=1e8, static=True)
    mu_factor: float = eqx.field(default=10.0, static=True)
    tol: float = eqx.field(default=0.0, static=True)
    ladder: int = eqx.field(default=LADDER, static=True)

    def __check_init__(self) -> None:
        v.positive_int("primal.iterations", self.iterations)
        if not self.steps or any(not (isinstance(s, (int, float)) and s > 0) for s in self.steps):
            raise ValueError(f"primal.steps: expected positive step lengths, got {self.steps!r}")
        v.positive("primal.mu_min", self.mu_min)
        v.positive("primal.mu_max", self.mu_max)
        if self.mu_max < self.mu_min:
            raise ValueError(f"primal.mu_max: expected at least primal.mu_min = {self.mu_min}, got {self.mu_max}")
        if not self.mu_factor > 1:
            raise ValueError(f"primal.mu_factor: expected a number above 1, got {self.mu_factor!r}")
        v.nonnegative("primal.tol", self.tol)
        v.positive_int("primal.ladder", self.ladder)

    @property
    def skips_stopped(self) -> bool:
        return self.tol > 0  # an agent within tol takes no iteration: its controls and mu are kept

    def init(self, theta: Array) -> ILQRState:
        return ILQRState(mu=jnp.zeros((), theta.dtype))

    def step(self, fun, theta: Array, state: ILQRState) -> tuple[Array, ILQRState]:
        """``iterations`` iLQR iterations on the agent ``fun`` (an :class:`mfcx.AgentProblem`) from ``theta``."""
        f, cost_k, cost_n = _stages(fun)
        alphas = jnp.asarray(self.steps, theta.dtype)

        ladder = self.mu_factor ** jnp.arange(self.ladder, dtype=theta.dtype)

        def iteration(carry):
            us, mu = carry
            zs = _rollout(f, fun.x0, us)
            cost = _total(cost_k, cost_n, zs, us)
            model = linearise(fun, zs, us)
            # the backward pass for a ladder of terms at once (0 first when mu is 0); the smallest that makes
            # every Q_uu positive definite is used
            mus = jnp.minimum(
                jnp.where(mu > 0, mu * ladder, jnp.concatenate([jnp.zeros(1, mu.dtype), self.mu_min * ladder[:-1]])),
                self.mu_max,
            )
            ks, Ks, exps, grads, oks = jax.vmap(lambda m: backward(model, m))(mus)
            pick = jnp.argmax(oks)
            k, K, expected, grad, pd, mu = ks[pick], Ks[pick], exps[pick], grads[0], oks[pick], mus[pick]
            u_try, c_try = jax.vmap(lambda al: forward(fun, zs, us, k, K, al))(alphas)
            c_try = jnp.where(jnp.isfinite(c_try) & jnp.all(jnp.isfinite(u_try), axis=(1, 2)), c_try, jnp.inf)
            slack = 16 * jnp.finfo(us.dtype).eps * jnp.abs(cost)
            armijo = c_try <= cost + ARMIJO * alphas * expected + slack
            passed = armijo & (c_try < cost + slack) & pd & (expected < 0)
            best = jnp.argmin(jnp.where(passed, c_try, jnp.inf))
            moving = jnp.linalg.norm(grad) > self.tol
            ok = passed[best] & moving & jnp.isfinite(cost)
            us_new = jnp.where(ok, u_try[best], us)
            shrunk = jnp.where(mu / self.mu_factor < self.mu_min, 0.0, mu / self.mu_factor)
            grown = jnp.clip(jnp.maximum(mu * self.mu_factor, self.mu_min), 0.0, self.mu_max)
            mu_new = jnp.where(ok, shrunk, jnp.where(moving, grown, mu))
            return us_new, mu_new.astype(mu.dtype), ~moving

        if self.tol <= 0:  # every agent spends the budget: a fixed count
            (theta, mu), _ = jax.lax.scan(
                lambda c, _: (iteration(c)[:2], None), (theta, state.mu), None, self.iterations
            )
        else:
            # A while loop: an agent whose gradient is within tol takes no step and keeps its mu, a fixed point to
            # the last bit, so it has stopped; under vmap the loop runs until every agent of the block has stopped
            # (or the budget is spent), and the result is that of the full budget.
            _, theta, mu, _ = jax.lax.while_loop(
                lambda c: (c[0] < self.iterations) & ~c[3],
                lambda c: (c[0] + 1, *iteration(c[1:3])),
                (0, theta, state.mu, ~self.moving(fun, theta, state)),  # within tol: no iteration at all
            )
        return theta, ILQRState(mu=mu)
