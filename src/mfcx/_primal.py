"""Primal solvers: each agent minimises its own decoupled cost (paper eq. primal_update).

A primal solver (:class:`PrimalSolver`) is an object with ``init(theta) -> state`` and ``step(fun, theta,
state) -> (theta, state)`` for ONE agent (one inner budget per call); the caller batches it with ``vmap`` so
that every agent carries its own optimiser state and line search and converges on its own (no L-BFGS over the stacked sum of all agents). Inner iteration counts are fixed, so a
vmapped batch costs the same whatever the agents do; an agent whose gradient norm is already at or below
``tol`` takes no further steps.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax import Array

from . import _validate as v
from ._config import LINE_SEARCH_STEPS


class PrimalSolver(eqx.Module):
    """The primal-solver protocol: ONE agent's approximate minimiser of a smooth scalar function of its controls.

    ``init(theta)`` makes the solver's state (a pytree; None when nothing is carried), and ``step(fun, theta,
    state)`` spends one inner budget (a fixed number of iterations, so that a vmapped batch costs the same for
    every agent) and returns the new controls and state. The primal-dual loop calls ``step`` once per dual update
    and carries the state from one to the next; the checkpoint stores its leaves. ``minimise`` is one ``step``
    from a fresh state.
    """

    @abc.abstractmethod
    def init(self, theta: Array) -> object:
        """The state carried from one inner budget to the next, for controls shaped like ``theta``."""

    @abc.abstractmethod
    def step(self, fun: Callable[[Array], Array], theta: Array, state: object) -> tuple[Array, object]:
        """One inner budget on ``fun`` from ``theta`` with ``state``: (new controls, new state)."""

    def minimise(self, fun: Callable[[Array], Array], theta0: Array) -> Array:
        """One inner budget from a fresh state; the new controls."""
        return self.step(fun, theta0, self.init(theta0))[0]

    def describe(self) -> dict:
        """The solver's type and EVERY field (generated, so that no setting can drop out of the checkpoint's
        settings fingerprint); tuples become lists (JSON)."""
        out: dict = {"type": type(self).__name__}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


def _guarded_loop(
    opt: optax.GradientTransformationExtraArgs,
    fun: Callable[[Array], Array],
    theta0: Array,
    iterations: int,
    tol: float,
) -> Array:
    """Run ``iterations`` steps of an optax line-search optimiser on ``fun``.

    Steps that would produce a non-finite value are rejected (the agent keeps its controls), and an agent
    whose gradient norm is at most ``tol`` stops moving.
    """
    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(_, carry):
        theta, state = carry
        value, grad = value_and_grad(theta, state=state)
        updates, new_state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=fun)
        new_theta = optax.apply_updates(theta, updates)
        gnorm = optax.tree.norm(grad)
        new_value = optax.tree.get(new_state, "value")
        ok = jnp.isfinite(new_value) & jnp.all(jnp.isfinite(new_theta)) & (gnorm > tol)
        theta = jnp.where(ok, new_theta, theta)
        state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state)
        return theta, state

    theta, _ = jax.lax.fori_loop(0, iterations, body, (theta0, opt.init(theta0)))
    return theta


DEFAULT_STEPS: tuple[float, ...] = LINE_SEARCH_STEPS


def _check_budget(solver) -> None:
    """The fields every L-BFGS + gradient-descent solver shares."""
    v.positive_int("primal.iterations", solver.iterations, minimum=0)
    v.positive_int("primal.memory", solver.memory)
    v.positive_int("primal.gd_iterations", solver.gd_iterations, minimum=0)
    v.positive("primal.gd_learning_rate", solver.gd_learning_rate)
    v.nonnegative("primal.tol", solver.tol)


def _two_loop(g: Array, S: Array, Y: Array, rho: Array, valid: Array, newest: Array, gamma: Array) -> Array:
    """L-BFGS two-loop recursion: ``H g`` from the (circular) memory ``S, Y`` of shape (m, dim)."""
    m = S.shape[0]
    order = (newest - jnp.arange(m)) % m  # newest first
    q = g
    alphas = []
    for j in range(m):
        i = order[j]
        a = jnp.where(valid[i], rho[i] * (S[i] @ q), 0.0)
        q = q - a * Y[i]
        alphas.append(a)
    r = gamma * q
    for j in reversed(range(m)):
        i = order[j]
        b = jnp.where(valid[i], rho[i] * (Y[i] @ r), 0.0)
        r = r + S[i] * (alphas[j] - b)
    return r


class CurvatureMemory(NamedTuple):
    """One agent's L-BFGS memory: ``m`` pairs ``(s, y)`` in a circular buffer, and the initial scaling."""

    S: Array  # (m, dim)
    Y: Array  # (m, dim)
    rho: Array  # (m,) 1 / (s^T y)
    valid: Array  # (m,) which slots hold a pair
    k: Array  # number of pairs stored so far
    gamma: Array  # H_0 = gamma I

    @staticmethod
    def empty(m: int, dim: int, dtype) -> CurvatureMemory:
        return CurvatureMemory(
            jnp.zeros((m, dim), dtype),
            jnp.zeros((m, dim), dtype),
            jnp.zeros(m, dtype),
            jnp.zeros(m, bool),
            jnp.asarray(0),
            jnp.asarray(1.0, dtype),
        )


def _candidate_descent(
    fun: Callable[[Array], Array],
    x0: Array,
    iterations: int,
    memory: int,
    steps: tuple[float, ...],
    tol: float,
    lr: float,
    mem: CurvatureMemory | None = None,
) -> tuple[Array, CurvatureMemory]:
    """Quasi-Newton (``memory > 0``) or gradient (``memory == 0``) descent with a parallel candidate line search.

    Each iteration evaluates the objective (values only) at ``x + s d`` for every step ``s`` in ``steps`` at
    once and moves to the best candidate if it decreases the objective (Armijo, c1 = 1e-4); otherwise the agent
    stays. The cost per iteration is fixed (len(steps) forward passes and one gradient), which is what makes a
    vmapped batch of agents efficient: no agent waits for another's line search.
    """
    shape = x0.shape
    f = lambda x: fun(x.reshape(shape))  # noqa: E731
    vg = jax.value_and_grad(f)
    x = x0.reshape(-1)
    dim = x.shape[0]
    m = max(memory, 1)
    dtype = x.dtype
    alphas = jnp.asarray(steps, dtype)
    val, g = vg(x)
    mem = CurvatureMemory.empty(m, dim, dtype) if mem is None else mem
    carry = (x, val, g, *mem)

    def body(_, carry):
        x, val, g, S, Y, rho, valid, k, gamma = carry
        gnorm = jnp.linalg.norm(g)
        if memory > 0:
            first = ~jnp.any(valid)
            d = -_two_loop(g, S, Y, rho, valid, (k - 1) % m, gamma)
            d = jnp.where(first, -g / jnp.maximum(gnorm, 1.0), d)
        else:
            d = -lr * g
        slope = g @ d
        d = jnp.where(slope < 0, d, -g / jnp.maximum(gnorm, 1.0))
        slope = g @ d
        trial = jax.vmap(lambda s: f(x + s * d))(alphas)
        trial = jnp.where(jnp.isfinite(trial), trial, jnp.inf)
        best = jnp.argmin(trial)
        # Armijo with a round-off allowance (as in Hager & Zhang's approximate Wolfe test), so that the search
        # keeps making progress when the decrease is below the resolution of the objective's value
        slack = 16 * jnp.finfo(dtype).eps * jnp.abs(val)
        ok = (trial[best] <= val + 1e-4 * alphas[best] * slope + slack) & (trial[best] < val + slack) & (gnorm > tol)
        x_new = jnp.where(ok, x + alphas[best] * d, x)
        val_new, g_new = vg(x_new)
        s_vec, y_vec = x_new - x, g_new - g
        sy = s_vec @ y_vec
        store = ok & (sy > 1e-10 * jnp.linalg.norm(s_vec) * jnp.linalg.norm(y_vec)) & (memory > 0)
        slot = k % m
        S = jnp.where(store, S.at[slot].set(s_vec), S)
        Y = jnp.where(store, Y.at[slot].set(y_vec), Y)
        rho = jnp.where(store, rho.at[slot].set(1.0 / jnp.where(sy > 0, sy, 1.0)), rho)
        valid = jnp.where(store, valid.at[slot].set(True), valid & ok)  # a failed search restarts from steepest descent
        gamma = jnp.where(store, sy / jnp.maximum(y_vec @ y_vec, 1e-300), gamma)
        k = k + store.astype(k.dtype)
        return x_new, jnp.where(ok, val_new, val), jnp.where(ok, g_new, g), S, Y, rho, valid, k, gamma

    out = jax.lax.fori_loop(0, iterations, body, carry)
    return out[0].reshape(shape), CurvatureMemory(*out[3:])


class LBFGS(PrimalSolver):
    """Per-agent L-BFGS with a parallel candidate line search, optionally followed by gradient descent.

    The paper uses 20 L-BFGS iterations per dual update for the quadrotor, and 250 L-BFGS then 750
    gradient-descent iterations for the double integrator. Every agent has its own curvature memory and its
    own step; the line search tries all ``steps`` at once (see :func:`_candidate_descent`), so the cost of an
    iteration is the same for every agent. ``ZoomLBFGS`` is the same method with optax's strong-Wolfe search.

    Attributes:
        iterations: L-BFGS iterations per call.
        memory: number of stored curvature pairs.
        steps: the candidate step lengths of the line search (multiples of the quasi-Newton step).
        gd_iterations: gradient-descent iterations after the L-BFGS ones.
        gd_learning_rate: base step of gradient descent (scaled by the candidate steps).
        tol: per-agent gradient norm at which the agent stops moving.
    """

    iterations: int = eqx.field(default=20, static=True)
    memory: int = eqx.field(default=10, static=True)
    steps: tuple[float, ...] = eqx.field(default=DEFAULT_STEPS, static=True)
    gd_iterations: int = eqx.field(default=0, static=True)
    gd_learning_rate: float = eqx.field(default=1e-2, static=True)
    tol: float = eqx.field(default=0.0, static=True)

    def __check_init__(self) -> None:
        _check_budget(self)
        if not self.steps or any(not (isinstance(s, (int, float)) and s > 0) for s in self.steps):
            raise ValueError(f"primal.steps: expected positive step lengths, got {self.steps!r}")

    def init(self, theta: Array) -> CurvatureMemory:
        return CurvatureMemory.empty(self.memory, theta.size, theta.dtype)

    def step(self, fun: Callable[[Array], Array], theta0: Array, state: object) -> tuple[Array, object]:
        """Minimise from ``theta0`` starting with the curvature pairs ``state`` of the previous dual iteration.

        The objective changes with ``a`` between calls, but only through the interaction term, so the stored
        pairs remain a good model of the curvature: keeping them is what makes a few iterations per dual
        update enough.
        """
        theta, mem = theta0, state
        if self.iterations:
            theta, mem = _candidate_descent(fun, theta, self.iterations, self.memory, self.steps, self.tol, 1.0, mem)
        if self.gd_iterations:
            theta, _ = _candidate_descent(
                fun, theta, self.gd_iterations, 0, self.steps, self.tol, self.gd_learning_rate
            )
        return theta, mem


class ZoomLBFGS(PrimalSolver):
    """optax's L-BFGS with its zoom (strong Wolfe) line search, optionally followed by gradient descent.

    The paper uses 20 L-BFGS iterations per dual update for the quadrotor, and 250 L-BFGS then 750
    gradient-descent iterations for the double integrator. Gradient descent here uses a backtracking
    (Armijo) line search starting from ``gd_learning_rate``.

    Attributes:
        iterations: L-BFGS iterations per call.
        memory: number of stored curvature pairs.
        linesearch_steps: maximum zoom line-search steps per iteration.
        gd_iterations: gradient-descent iterations after the L-BFGS ones.
        gd_learning_rate: initial step of each gradient-descent line search.
        tol: per-agent gradient norm at which the agent stops moving.
    """

    iterations: int = eqx.field(default=20, static=True)
    memory: int = eqx.field(default=10, static=True)
    linesearch_steps: int = eqx.field(default=20, static=True)
    gd_iterations: int = eqx.field(default=0, static=True)
    gd_learning_rate: float = eqx.field(default=1e-2, static=True)
    tol: float = eqx.field(default=0.0, static=True)

    def __check_init__(self) -> None:
        _check_budget(self)
        v.positive_int("primal.linesearch_steps", self.linesearch_steps)

    def init(self, theta: Array) -> None:
        """Nothing is carried: optax's L-BFGS state starts afresh at every inner budget."""
        return None

    def step(self, fun: Callable[[Array], Array], theta0: Array, state: object) -> tuple[Array, None]:
        theta = theta0
        if self.iterations:
            opt = optax.lbfgs(
                memory_size=self.memory,
                linesearch=optax.scale_by_zoom_linesearch(
                    max_linesearch_steps=self.linesearch_steps, initial_guess_strategy="one", verbose=False
                ),
            )
            theta = _guarded_loop(opt, fun, theta, self.iterations, self.tol)
        if self.gd_iterations:
            gd = optax.chain(
                optax.sgd(learning_rate=self.gd_learning_rate),
                optax.scale_by_backtracking_linesearch(
                    max_backtracking_steps=30, decrease_factor=0.5, increase_factor=2.0, store_grad=True
                ),
            )
            theta = _guarded_loop(gd, fun, theta, self.gd_iterations, self.tol)
        return theta, None
