"""Per-agent L-BFGS with a parallel candidate line search (the paper's primal solver), and gradient descent."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .._config import LBFGS_MEMORY, LINE_SEARCH_STEPS, LINE_SEARCHES
from ._precondition import Preconditioner
from ._protocol import PrimalSolver, check_budget

DEFAULT_STEPS: tuple[float, ...] = LINE_SEARCH_STEPS


def _two_loop(
    g: Array,
    S: Array,
    Y: Array,
    rho: Array,
    valid: Array,
    newest: Array,
    gamma: Array,
    P: Callable[[Array], Array] | None = None,
) -> Array:
    """L-BFGS two-loop recursion: ``H g`` from the (circular) memory ``S, Y`` of shape (m, dim), from the initial
    matrix ``H_0 = gamma I`` (or ``gamma P`` with a preconditioner ``P``)."""
    m = S.shape[0]
    order = (newest - jnp.arange(m)) % m  # newest first
    q = g
    alphas = []
    for j in range(m):
        i = order[j]
        a = jnp.where(valid[i], rho[i] * (S[i] @ q), 0.0)
        q = q - a * Y[i]
        alphas.append(a)
    r = gamma * (q if P is None else P(q))
    for j in reversed(range(m)):
        i = order[j]
        b = jnp.where(valid[i], rho[i] * (Y[i] @ r), 0.0)
        r = r + S[i] * (alphas[j] - b)
    return r


def _applier(factors: tuple, dtype) -> Callable[[Array], Array]:
    """``v -> P v`` from :meth:`mfcx.primal.Preconditioner.factors`: the dense matrix, or ``c v + U^T (d * (U v))``
    (a level ``c`` and k directions of their own: 2 k dim multiplications instead of dim^2)."""
    if factors[0] == "dense":
        M = jnp.asarray(factors[1], dtype)
        return lambda v: M @ v
    _, c, U, d = factors
    U, d = jnp.asarray(U, dtype), jnp.asarray(d, dtype)
    return lambda v: c * v + (d * (U @ v)) @ U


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


def _direction(
    g: Array, S, Y, rho, valid, k, gamma, memory: int, lr: float, P: Callable[[Array], Array] | None = None
) -> tuple[Array, Array, Array]:
    """The search direction (quasi-Newton from the memory, or scaled steepest descent), its slope ``g @ d`` and
    ``|g|``; a direction that does not descend is replaced by steepest descent of length at most 1. With a
    preconditioner ``P`` (an inverse Hessian model) the first direction, before any pair is stored, is ``-P g``."""
    m = S.shape[0]
    gnorm = jnp.linalg.norm(g)
    if memory > 0:
        first = ~jnp.any(valid)
        d = -_two_loop(g, S, Y, rho, valid, (k - 1) % m, gamma, P)
        # before any pair is stored the recursion is -gamma H_0 g: with P, -P g is that divided by gamma (no second
        # application of P in the per-agent loop); with I, steepest descent of length at most 1
        d = jnp.where(first, -g / jnp.maximum(gnorm, 1.0) if P is None else d / gamma, d)
    else:
        d = -lr * g
    d = jnp.where(g @ d < 0, d, -g / jnp.maximum(gnorm, 1.0))
    return d, g @ d, gnorm


def _remember(ok, s_vec, y_vec, S, Y, rho, valid, k, gamma, memory: int, P: Callable[[Array], Array] | None = None):
    """The memory after a step ``s_vec`` whose gradient changed by ``y_vec``: the pair is stored when the step was
    taken (``ok``) and its curvature ``s @ y`` is positive; ``gamma`` scales ``H_0`` (``I``, or the preconditioner
    ``P``) to the pair: ``s^T y / y^T H_0 y``."""
    m = S.shape[0]
    sy = s_vec @ y_vec
    store = ok & (sy > 1e-10 * jnp.linalg.norm(s_vec) * jnp.linalg.norm(y_vec)) & (memory > 0)
    slot = k % m
    # the slot's row is rewritten (with itself when nothing is stored): an update in place, where a choice between
    # the whole new and old buffers copied both every iteration
    S = S.at[slot].set(jnp.where(store, s_vec, S[slot]))
    Y = Y.at[slot].set(jnp.where(store, y_vec, Y[slot]))
    rho = rho.at[slot].set(jnp.where(store, 1.0 / jnp.where(sy > 0, sy, 1.0), rho[slot]))
    yhy = y_vec @ y_vec if P is None else y_vec @ P(y_vec)
    gamma = jnp.where(store, sy / jnp.maximum(yhy, 1e-300), gamma)
    return S, Y, rho, valid.at[slot].set(valid[slot] | store), k + store.astype(k.dtype), gamma


def _armijo(trial: Array, val: Array, step: Array, slope: Array, gnorm: Array, tol: float) -> Array:
    """Sufficient decrease (c1 = 1e-4) with a round-off allowance (as in Hager & Zhang's approximate Wolfe test),
    so that the search keeps making progress when the decrease is below the resolution of the objective's value;
    never for an agent already within ``tol``."""
    slack = 16 * jnp.finfo(val.dtype).eps * jnp.abs(val)
    return (trial <= val + 1e-4 * step * slope + slack) & (trial < val + slack) & (gnorm > tol)


def _candidate_descent(
    fun: Callable[[Array], Array],
    x0: Array,
    iterations: int,
    memory: int,
    steps: tuple[float, ...],
    tol: float,
    lr: float,
    mem: CurvatureMemory | None = None,
    search: str = LINE_SEARCHES[0],
    precondition: tuple | None = None,
) -> tuple[Array, CurvatureMemory]:
    """Quasi-Newton (``memory > 0``) or gradient (``memory == 0``) descent with a line search of fixed cost.

    ``search = "parallel"``: each iteration evaluates the objective (values only) at ``x + s d`` for every step
    ``s`` in ``steps`` at once and moves to the best candidate if it decreases the objective (Armijo, c1 = 1e-4);
    otherwise the agent stays and its memory is cleared. The cost per iteration is fixed (len(steps) forward passes
    and one gradient), which is what makes a vmapped batch of agents efficient: no agent waits for another's line
    search.

    ``search = "backtracking"``: each iteration evaluates the value and gradient at ONE trial point ``x + t d``
    (``t = steps[0]`` after a step taken); if Armijo holds the agent moves there, otherwise it stays and its next
    iteration tries a shorter step along the same direction (the minimiser of the quadratic through the value,
    the slope and the trial value, kept within [0.1 t, 0.5 t]), its memory kept; after a trial below
    ``steps[-1]`` times the first the memory is cleared. One value and gradient per iteration, the same for
    every agent: about a third of the parallel search's cost, an iteration lost where the first trial fails.

    ``precondition``: the factors (:meth:`mfcx.primal.Preconditioner.factors`) of a symmetric positive definite
    ``P``, the initial inverse-Hessian model ``H_0 = gamma P`` instead of ``gamma I``; the memory and the stopping
    test are unchanged.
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
    first_step = alphas[0]
    P = None if precondition is None else _applier(precondition, dtype)

    def parallel(_, carry):
        x, val, g, S, Y, rho, valid, k, gamma, t = carry
        d, slope, gnorm = _direction(g, S, Y, rho, valid, k, gamma, memory, lr, P)
        trial = jax.vmap(lambda s: f(x + s * d))(alphas)
        trial = jnp.where(jnp.isfinite(trial), trial, jnp.inf)
        best = jnp.argmin(trial)
        ok = _armijo(trial[best], val, alphas[best], slope, gnorm, tol)
        x_new = jnp.where(ok, x + alphas[best] * d, x)
        val_new, g_new = vg(x_new)
        S, Y, rho, valid, k, gamma = _remember(ok, x_new - x, g_new - g, S, Y, rho, valid, k, gamma, memory, P)
        valid = valid & ok  # a failed search restarts from steepest descent
        return x_new, jnp.where(ok, val_new, val), jnp.where(ok, g_new, g), S, Y, rho, valid, k, gamma, t

    def backtracking(_, carry):
        x, val, g, S, Y, rho, valid, k, gamma, t = carry
        d, slope, gnorm = _direction(g, S, Y, rho, valid, k, gamma, memory, lr, P)
        x_try = x + t * d
        v_try, g_try = vg(x_try)
        finite = jnp.isfinite(v_try) & jnp.all(jnp.isfinite(g_try))
        ok = finite & _armijo(v_try, val, t, slope, gnorm, tol)
        S, Y, rho, valid, k, gamma = _remember(ok, x_try - x, g_try - g, S, Y, rho, valid, k, gamma, memory, P)
        # the quadratic model's minimiser along d, safeguarded; a non-finite trial shrinks by 10
        curv = v_try - val - slope * t
        t_quad = -slope * t * t / (2 * jnp.where(curv > 0, curv, 1.0))
        t_short = jnp.where(finite & (curv > 0), jnp.clip(t_quad, 0.1 * t, 0.5 * t), 0.1 * t)
        exhausted = ~ok & (t_short < alphas[-1] * first_step)
        valid = jnp.where(exhausted, jnp.zeros_like(valid), valid)  # restart from steepest descent
        t_next = jnp.where(ok | exhausted, first_step, t_short)
        x_new = jnp.where(ok, x_try, x)
        return x_new, jnp.where(ok, v_try, val), jnp.where(ok, g_try, g), S, Y, rho, valid, k, gamma, t_next

    body = parallel if search == "parallel" else backtracking
    carry = (x, val, g, *mem, first_step)
    if tol <= 0:  # every agent spends the budget: a fixed count
        out = jax.lax.fori_loop(0, iterations, body, carry)
    else:
        # A while loop: an agent whose gradient norm is within ``tol`` stops (its state, memory included, is kept
        # for the next call). Under vmap the loop runs until every agent of the block has stopped or spent the
        # budget, and a stopped agent's state is left as it was, so each agent's result is that of its own loop
        # whatever the agents beside it, and a block whose agents have all stopped ends early.
        _, out = jax.lax.while_loop(
            lambda ic: (ic[0] < iterations) & ~(jnp.linalg.norm(ic[1][2]) <= tol),
            lambda ic: (ic[0] + 1, body(ic[0], ic[1])),
            (0, carry),
        )
    return out[0].reshape(shape), CurvatureMemory(*out[3:9])


class LBFGS(PrimalSolver):
    """Per-agent L-BFGS with a parallel candidate line search, optionally followed by gradient descent.

    The paper uses 20 L-BFGS iterations per dual update for the quadrotor, and 250 L-BFGS then 750
    gradient-descent iterations for the double integrator. Every agent has its own curvature memory and its
    own step; the line search tries all ``steps`` at once (see :func:`_candidate_descent`), so the cost of an
    iteration is the same for every agent. ``ZoomLBFGS`` is the same method with optax's strong-Wolfe search.

    Attributes:
        iterations: L-BFGS iterations per call.
        memory: number of stored curvature pairs (20 by default: at the quadrotor, whose terminal cost weighs all 12
            state coordinates, 1,000 agents met the criteria in 37 dual updates with 10 pairs and in 22 with 20;
            docs/solver.md, "L-BFGS memory").
        steps: the candidate step lengths of the line search (multiples of the quasi-Newton step).
        gd_iterations: gradient-descent iterations after the L-BFGS ones.
        gd_learning_rate: base step of gradient descent (scaled by the candidate steps).
        tol: per-agent gradient norm at which the agent stops moving.
        search: ``"parallel"`` (every step of ``steps`` tried at once, values only) or ``"backtracking"`` (one
            value and gradient per iteration at ``steps[0]``, shorter after a failed trial): see
            :func:`_candidate_descent`.
        precondition: None (``H_0 = gamma I``, the paper's) or a :class:`mfcx.primal.Preconditioner`, the same for
            every agent (a broadcast quantity: a reuse takes the mean curvature of its source run's solved agents),
            whose matrix is the initial inverse-Hessian model ``H_0 = gamma P`` of every L-BFGS iteration.
    """

    iterations: int = eqx.field(default=20, static=True)
    memory: int = eqx.field(default=LBFGS_MEMORY, static=True)
    steps: tuple[float, ...] = eqx.field(default=DEFAULT_STEPS, static=True)
    gd_iterations: int = eqx.field(default=0, static=True)
    gd_learning_rate: float = eqx.field(default=1e-2, static=True)
    tol: float = eqx.field(default=0.0, static=True)
    search: str = eqx.field(default=LINE_SEARCHES[0], static=True)
    precondition: Preconditioner | None = eqx.field(default=None, static=True)

    def __check_init__(self) -> None:
        check_budget(self)
        if self.search not in LINE_SEARCHES:
            raise ValueError(f"primal.search: expected one of {', '.join(LINE_SEARCHES)}, got {self.search!r}")
        if not self.steps or any(not (isinstance(s, (int, float)) and s > 0) for s in self.steps):
            raise ValueError(f"primal.steps: expected positive step lengths, got {self.steps!r}")
        if self.precondition is not None and not isinstance(self.precondition, Preconditioner):
            raise ValueError(
                f"primal.precondition: expected None or an mfcx.primal.Preconditioner, got {type(self.precondition).__name__}"
            )

    @property
    def skips_stopped(self) -> bool:
        return self.tol > 0  # an agent within tol takes no iteration: its controls and memory are kept

    def init(self, theta: Array) -> CurvatureMemory:
        return CurvatureMemory.empty(self.memory, theta.size, theta.dtype)

    def inverse_hessian(self, state: CurvatureMemory, g: Array) -> Array:
        """The two-loop recursion of the agent's curvature pairs (with the preconditioner, if any): the inverse
        Hessian model its next direction would use (before any pair is stored, ``gamma I`` or ``gamma P``)."""
        mem = state
        P = None if self.precondition is None else _applier(self.precondition.factors(g.size), g.dtype)
        m = mem.S.shape[0]
        return _two_loop(g.reshape(-1), mem.S, mem.Y, mem.rho, mem.valid, (mem.k - 1) % m, mem.gamma, P).reshape(
            g.shape
        )

    def step(self, fun: Callable[[Array], Array], theta0: Array, state: object) -> tuple[Array, object]:
        """Minimise from ``theta0`` starting with the curvature pairs ``state`` of the previous dual iteration.

        The objective changes with ``a`` between calls, but only through the interaction term, so the stored
        pairs remain a good model of the curvature: keeping them is what makes a few iterations per dual
        update enough.
        """
        theta, mem = theta0, state
        if self.iterations:
            P = None if self.precondition is None else self.precondition.factors(theta.size)
            theta, mem = _candidate_descent(
                fun, theta, self.iterations, self.memory, self.steps, self.tol, 1.0, mem, self.search, P
            )
        if self.gd_iterations:
            theta, _ = _candidate_descent(
                fun, theta, self.gd_iterations, 0, self.steps, self.tol, self.gd_learning_rate, None, self.search
            )
        return theta, mem
