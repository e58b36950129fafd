"""Two primal solvers in turn: ``first`` for the first dual updates of a solve, then ``then`` from where it got.

Why: L-BFGS (small steps, the paper's) and iLQR (full Gauss-Newton steps over the whole horizon) end the agents in
different local minima of their own non-convex problems. iLQR from the start controls reaches its per-agent
tolerance in far fewer passes but ends some agents in higher minima (quad-1k: J_r 2.4 % above L-BFGS); L-BFGS
finds the lower basins early but then creeps, leaving agents above their own tolerance at the end. ``Switch``
lets ``first`` choose the basins and ``then`` converge in them.

The turn is taken by the dual update's number (:meth:`Switch.phase`), the same for every agent: the primal-dual
loop compiles one program per phase (:meth:`Switch.in_phase`), so that no vmapped agent runs both solvers (a
batched ``lax.cond`` would run both branches for every agent). Both solvers' states are carried from the start
(and checkpointed), each advanced only in its own phase.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import equinox as eqx
from jax import Array

from .. import _validate as v
from ._ilqr import ILQR
from ._lbfgs import LBFGS
from ._protocol import PrimalSolver


class SwitchState(NamedTuple):
    """The states of both solvers (each advanced only in its own phase)."""

    first: object
    then: object


class Switch(PrimalSolver):
    """``first`` for the first ``after`` dual updates of a solve, then ``then`` (see the module).

    Attributes:
        first: the primal solver of dual updates 1, ..., ``after``.
        then: the primal solver of the dual updates after those, from the controls ``first`` reached.
        after: how many dual updates ``first`` runs (0: ``then`` from the start).

    :meth:`step` alone (as a standalone :meth:`minimise` calls it) spends one inner budget of each, in turn; the
    primal-dual loop steps :meth:`in_phase`'s solver of the update's :meth:`phase` instead.
    """

    first: PrimalSolver = eqx.field(default_factory=LBFGS)
    then: PrimalSolver = eqx.field(default_factory=ILQR)
    after: int = eqx.field(default=10, static=True)

    def __check_init__(self) -> None:
        for name in ("first", "then"):
            if not isinstance(getattr(self, name), PrimalSolver):
                raise ValueError(f"primal.{name}: expected a primal solver, got {type(getattr(self, name)).__name__}")
        v.positive_int("primal.after", self.after, minimum=0)

    def init(self, theta: Array) -> SwitchState:
        return SwitchState(self.first.init(theta), self.then.init(theta))

    def phase(self, iteration: int) -> int:
        """0 (``first``) for dual updates 1, ..., ``after``; 1 (``then``) after them."""
        return 0 if iteration <= self.after else 1

    def in_phase(self, phase: int) -> PrimalSolver:
        return _Phase(self, phase)

    def continued(self, done: int) -> Switch:
        """After ``done`` dual updates the switch comes ``done`` updates earlier (at once if they were more)."""
        return self if done == 0 else replace(self, after=max(self.after - done, 0))

    def stopping_at(self, tol: float) -> Switch:
        return replace(self, first=self.first.stopping_at(tol), then=self.then.stopping_at(tol))

    @property
    def skips_stopped(self) -> bool:
        return self.first.skips_stopped and self.then.skips_stopped

    def moving(self, fun, theta: Array, state: SwitchState) -> Array:
        return self.first.moving(fun, theta, state.first) | self.then.moving(fun, theta, state.then)

    def moving_at(self, sq: Array) -> Array | None:
        first, then = self.first.moving_at(sq), self.then.moving_at(sq)
        return None if first is None or then is None else first | then

    def step(self, fun, theta: Array, state: SwitchState) -> tuple[Array, SwitchState]:
        theta, state = _Phase(self, 0).step(fun, theta, state)
        return _Phase(self, 1).step(fun, theta, state)


class _Phase(PrimalSolver):
    """One phase of a :class:`Switch`: its solver stepped on its own part of the switch's state."""

    switch: Switch
    index: int = eqx.field(static=True)

    def init(self, theta: Array) -> SwitchState:
        return self.switch.init(theta)

    def _solver(self) -> PrimalSolver:
        return self.switch.first if self.index == 0 else self.switch.then

    @property
    def skips_stopped(self) -> bool:
        return self._solver().skips_stopped

    def moving(self, fun, theta: Array, state: SwitchState) -> Array:
        return self._solver().moving(fun, theta, state.first if self.index == 0 else state.then)

    def moving_at(self, sq: Array) -> Array | None:
        return self._solver().moving_at(sq)

    def step(self, fun, theta: Array, state: SwitchState) -> tuple[Array, SwitchState]:
        if self.index == 0:
            theta, first = self.switch.first.step(fun, theta, state.first)
            return theta, state._replace(first=first)
        theta, then = self.switch.then.step(fun, theta, state.then)
        return theta, state._replace(then=then)
