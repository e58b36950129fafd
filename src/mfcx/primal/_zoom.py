"""optax's L-BFGS with its zoom (strong Wolfe) line search, per agent: a second primal solver on the same protocol."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax import Array

from .. import _validate as v
from ._protocol import PrimalSolver, check_budget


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
        check_budget(self)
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
