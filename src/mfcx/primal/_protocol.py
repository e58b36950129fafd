"""Primal solvers: each agent minimises its own decoupled cost (paper eq. primal_update).

A primal solver (:class:`PrimalSolver`) is an object with ``init(theta) -> state`` and ``step(fun, theta,
state) -> (theta, state)`` for ONE agent (one inner budget per call); the caller batches it with ``vmap`` so
that every agent carries its own optimiser state and line search and converges on its own (no L-BFGS over the
stacked sum of all agents). Inner budgets are fixed iteration counts; an agent whose gradient norm is at or below
``tol`` stops. With :class:`LBFGS` and :class:`ILQR` a vmapped batch (a block of agents) ends as soon as all its
agents have stopped or spent the budget (:class:`ZoomLBFGS` runs its count out): with ``tol`` 0 (a solve's
default) every agent spends it, with a reuse's ``tol`` (inside its stopping rule's) a block of converged agents
costs little, and the primal-dual loop packs the agents still moving into full blocks (:attr:`skips_stopped`,
:class:`mfcx.backends.Packed`).
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from .. import _validate as v
from .._identity import settings_of

# :meth:`PrimalSolver.moving_at`: a measured gradient norm within ``tol`` by less than this share counts as moving.
# The two computations of a quadrotor agent's gradient gave the same bits for 5,000 agents in float32 (measured).
HINT_MARGIN = 1e-3


class PrimalSolver(eqx.Module):
    """The primal-solver protocol: ONE agent's approximate minimiser of a smooth scalar function of its controls.

    ``init(theta)`` makes the solver's state (a pytree; None when nothing is carried), and ``step(fun, theta,
    state)`` spends one inner budget (a fixed number of iterations, fewer for an agent that stops at ``tol``) and
    returns the new controls and state. The primal-dual loop calls ``step`` once per dual update and carries the
    state from one to the next; the checkpoint stores its leaves. ``minimise`` is one ``step`` from a fresh state.

    ``fun`` is the agent's objective, a callable of its controls (n, q). In a solve it is an
    :class:`mfcx.AgentProblem`, which is also that agent's problem in stages (``dynamics``, ``stage_cost``,
    ``terminal_cost``): objective-only solvers call it, stage-wise solvers (iLQR) use its stages.
    """

    @abc.abstractmethod
    def init(self, theta: Array) -> object:
        """The state carried from one inner budget to the next, for controls shaped like ``theta``."""

    @abc.abstractmethod
    def step(self, fun: Callable[[Array], Array], theta: Array, state: object) -> tuple[Array, object]:
        """One inner budget on ``fun`` from ``theta`` with ``state``: (new controls, new state)."""

    def phase(self, iteration: int) -> int:
        """Which of the solver's phases runs dual update ``iteration`` (1, 2, ...): 0 for a solver of one phase.
        The primal-dual loop compiles one program per phase (:class:`mfcx.primal.Switch` has two)."""
        return 0

    def in_phase(self, phase: int) -> PrimalSolver:
        """The solver whose ``step`` runs in ``phase`` (itself for a solver of one phase), with this one's state."""
        return self

    def continued(self, done: int) -> PrimalSolver:
        """The solver of a stage that starts after ``done`` dual updates of the same solve (after a refit of the
        expansion, :mod:`mfcx._refine`, whose stage counts its updates from 1 again): itself by default."""
        return self

    def stopping_at(self, tol: float) -> PrimalSolver:
        """The same solver with every agent stopping once its own gradient norm is at most ``tol`` (a reuse under
        the agents' rule: :meth:`mfcx.PrimalDual.agents_primal`). A solver with a ``tol`` of its own (> 0), or
        without the field, is returned as it is."""
        if getattr(self, "tol", None) != 0:
            return self
        return dataclasses.replace(self, tol=tol)

    def inverse_hessian(self, state: object, g: Array) -> Array:
        """``H^-1 g`` for one agent, ``H`` the solver's model of the Hessian of its objective at its controls, from
        its ``state`` (``g`` shaped like the controls): what a dual Newton step (:class:`mfcx.outer.NewtonDual`)
        takes of every agent's curvature. A solver without such a model raises ValueError."""
        raise ValueError(
            f"solver.outer: the dual Newton step needs the primal solver's curvature model, which "
            f'{type(self).__name__} does not keep: use solver.primal = "lbfgs"'
        )

    @property
    def skips_stopped(self) -> bool:
        """True when :meth:`step` leaves an agent whose gradient norm is at most ``tol`` (> 0) exactly as it is,
        controls and state: a batch may then leave such agents out (:class:`mfcx.backends.Packed`). False by
        default (a solver that says nothing runs every agent)."""
        return False

    def moving(self, fun: Callable[[Array], Array], theta: Array, state: object) -> Array:
        """Whether :meth:`step` may change this agent (a boolean scalar): its gradient norm not within ``tol`` (a
        non-finite one counts as moving), at the cost of one value and gradient. Only meaningful where
        :attr:`skips_stopped` holds."""
        return ~(jnp.linalg.norm(jax.grad(fun)(theta)) <= self.tol)

    def moving_at(self, sq: Array) -> Array | None:
        """:meth:`moving` from the squared gradient norm ``sq`` of the same agent at the same controls and prices,
        measured by another computation of the same function (a reuse's measures of the pass before: its prices
        never move), or None where that does not say it (a solver whose :meth:`moving` is its own). An agent is
        idle only when ``sq`` is inside ``tol`` by :data:`HINT_MARGIN`, so that round-off between the two
        computations never leaves out an agent that :meth:`step` would move; one inside the margin is moving and
        its step leaves it as it is (:attr:`skips_stopped`), so the result is the same either way."""
        tol = getattr(self, "tol", None)
        if type(self).moving is not PrimalSolver.moving or tol is None:
            return None
        return ~(sq <= (tol * (1.0 - HINT_MARGIN)) ** 2)

    def minimise(self, fun: Callable[[Array], Array], theta0: Array) -> Array:
        """One inner budget from a fresh state; the new controls."""
        return self.step(fun, theta0, self.init(theta0))[0]

    def describe(self) -> dict:
        """The solver's type and every field (:func:`mfcx._identity.settings_of`)."""
        return settings_of(self)


def check_budget(solver) -> None:
    """The fields every L-BFGS + gradient-descent solver shares."""
    v.positive_int("primal.iterations", solver.iterations, minimum=0)
    v.positive_int("primal.memory", solver.memory)
    v.positive_int("primal.gd_iterations", solver.gd_iterations, minimum=0)
    v.positive("primal.gd_learning_rate", solver.gd_learning_rate)
    v.nonnegative("primal.tol", solver.tol)
