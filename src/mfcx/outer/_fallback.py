"""One loop until it stalls, then another: the fast dual loop where it converges, a descent loop where it cannot.

The accelerated dual loop (:class:`mfcx.AndersonDual`) is the fastest at large N, where the agents' best responses
are smooth in ``a``; with few agents they jump, the dual function has a gap, and its residual stops falling
(quad-20: near 28 for 200 updates). :class:`mfcx.ProximalJacobi` descends J_r at any N but its steps are
shorter and each costs more (every evaluation needs all r features). ``Fallback`` runs ``first`` and watches its
dual residual: when the best residual seen has not fallen below ``progress`` times its value ``patience`` updates
earlier, it hands over to ``then`` for the rest of the solve.

Where ``then`` starts: a dual loop that stalled FAR from a fixed point (its best residual still above
``restart_above`` = 1 % of its first) has usually led a small swarm's agents into a worse basin with its early
price jumps, so the agents go back to the controls the solve started from and ``then`` starts from the first
prices (quad-20, float64: the best residual was 4.5 % of the first; continuing from there converged 5.6 % above
the coupled optimum in exact J, restarting 0.8 %). A loop that stalled NEAR one continues from the current
controls with the prices ``K_r c`` of the current iterate (quad-50: 0.7 %; 55 updates and 1.3 % above the
coupled optimum, against 157 updates and 0.8 % with a restart; quad-5k, whose Anderson loop stalled near its
end: a restart took 54 updates against 35 for the plain step). The criteria are the same in both stages; the
whole state (both loops', the stage and the watch) is checkpointed.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import _validate as v
from .._problem import Problem
from ._anderson import AndersonDual
from ._jacobi import ProximalJacobi
from ._protocol import Measures, OuterLoop


class FallbackState(NamedTuple):
    """Both loops' states, which one runs, and the stall watch."""

    first: object
    then: object
    switched: Array  # () bool: ``then`` runs
    best: Array  # () the lowest dual residual seen
    mark: Array  # () the best residual when the watch last saw progress
    since: Array  # () updates since then
    initial: Array  # () the first dual residual (the largest float before the first update)
    restarted: Array  # () bool: the switch sent the agents back to their start controls


class Fallback(OuterLoop):
    """``first`` until its dual residual stalls, then ``then`` (see the module docstring).

    Attributes:
        first: the loop to start with (default the accelerated dual).
        then: the loop to finish with (default the proximal-Jacobi descent on J_r).
        patience: updates without progress before the switch.
        progress: what counts as progress: the best dual residual falls below this multiple of the mark (0.5
            switched a slowly converging Anderson loop on a linear-quadratic problem at tol 1e-8, measured).
        restart: at the switch, send the agents back to their start controls if the dual loop stalled far from a
            fixed point: its best residual still above ``restart_above`` times its first (see the module
            docstring); otherwise ``then`` continues from the current iterate.
        restart_above: see ``restart``.
    """

    may_restart: ClassVar[bool] = True

    first: OuterLoop = eqx.field(default_factory=AndersonDual, static=True)
    then: OuterLoop = eqx.field(default_factory=ProximalJacobi, static=True)
    patience: int = eqx.field(default=10, static=True)
    progress: float = eqx.field(default=0.7, static=True)
    restart: bool = eqx.field(default=True, static=True)
    restart_above: float = eqx.field(default=0.01, static=True)

    def __check_init__(self) -> None:
        for name in ("first", "then"):
            loop = getattr(self, name)
            if not isinstance(loop, OuterLoop) or loop.needs_prices:
                raise ValueError(f"outer.{name}: expected an outer loop that moves the prices, got {loop!r}")
        v.positive_int("outer.patience", self.patience)
        if not 0 < self.restart_above <= 1:
            raise ValueError(f"outer.restart_above: expected a number in (0, 1], got {self.restart_above!r}")
        if not 0 < self.progress <= 1:
            raise ValueError(f"outer.progress: expected a number in (0, 1], got {self.progress!r}")

    def init(self, problem: Problem, a0: Array) -> FallbackState:
        huge = jnp.asarray(jnp.finfo(a0.dtype).max, a0.dtype)  # finite: checkpoints refuse infinities
        # ``then``'s state stays its init from a0 until the switch: what a restart starts from
        return FallbackState(
            self.first.init(problem, a0),
            self.then.init(problem, a0),
            jnp.asarray(False),
            huge,
            huge,
            jnp.zeros((), jnp.int32),
            huge,
            jnp.asarray(False),
        )

    def prices(self, state: FallbackState) -> Array:
        return jnp.where(state.switched, self.then.prices(state.then), self.first.prices(state.first))

    def anchor_weight(self, state: FallbackState) -> Array | None:
        # read on the host: the primal program with or without the agents' proximal term is chosen per stage
        if bool(state.switched):
            return self.then.anchor_weight(state.then)
        return self.first.anchor_weight(state.first)

    @property
    def kernel_distance(self) -> bool:
        return self.first.kernel_distance or self.then.kernel_distance

    def curvature(self, state: FallbackState) -> int:
        switched = bool(np.asarray(state.switched))
        return self.then.curvature(state.then) if switched else self.first.curvature(state.first)

    def stage(self, state: FallbackState) -> int:
        """1 while ``first`` runs, 2 after the switch."""
        return 2 if bool(state.switched) else 1

    def settled(self, problem: Problem, tol: float) -> Fallback:
        """Both loops settled for the solve (:meth:`OuterLoop.settled`)."""
        return dataclasses.replace(self, first=self.first.settled(problem, tol), then=self.then.settled(problem, tol))

    def continued(self, stage: int) -> OuterLoop:
        """After a refit of the expansion (:mod:`mfcx._refine`) in stage 2, ``then`` goes on alone: the dual loop
        stalled on this swarm, and new features do not change its agents' best responses (quad-20 with the error
        target: each stage's dual loop stalled again for 25 updates before the switch)."""
        return self.then if stage == 2 else self

    def restarts(self, before: FallbackState, after: FallbackState) -> bool:
        return bool(after.restarted) and not bool(before.restarted)

    def step(self, problem: Problem, state: FallbackState, measures: Measures) -> FallbackState:
        best = jnp.minimum(state.best, measures.dual.astype(state.best.dtype))
        moved = best < self.progress * state.mark
        mark = jnp.where(moved, best, state.mark)
        since = jnp.where(moved, 0, state.since + 1)
        stall = ~state.switched & (since >= self.patience)
        first_update = state.initial == jnp.finfo(state.initial.dtype).max
        initial = jnp.where(first_update, measures.dual.astype(state.best.dtype), state.initial)
        # far from a fixed point (the best residual still above restart_above of the first): start afresh
        restart = stall & self.restart & (best > self.restart_above * initial)

        def running_first(_):
            return self.first.step(problem, state.first, measures), state.then

        def running_then(_):
            current = self.then.init(problem, measures.c @ problem.expansion.K_r.astype(measures.c.dtype))
            fresh = jax.tree.map(lambda kept, new: jnp.where(restart, kept, new), state.then, current)
            then = jax.tree.map(
                lambda new, old: jnp.where(stall, new, old), fresh, self.then.step(problem, state.then, measures)
            )
            return state.first, then

        first, then = jax.lax.cond(state.switched | stall, running_then, running_first, None)
        switched = state.switched | stall
        restarted = state.restarted | restart
        return FallbackState(first, then, switched, best, mark, since, initial, restarted)
