"""The outer-loop protocol: how the prices ``a`` that every agent sees move from one outer iteration to the next.

Each outer iteration k of :class:`mfcx.PrimalDual`: the agents take one primal step against the prices
``prices(state)``; the swarm's one reduction gives :class:`Measures` at the new controls; the solver's stopping
rule (:meth:`mfcx.PrimalDual.converged`, on the loop's :attr:`OuterLoop.criteria`) says whether it has converged; if not, ``step`` makes the next state. The state is a pytree (its leaves are
checkpointed like any other), so a loop with momentum, a step size or a penalty resumes bit for bit.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
from jax import Array

from .._identity import settings_of
from .._problem import Problem


class Measures(eqx.Module):
    """What one reduction over the swarm gives at ``(theta^{k+1}, a^k)`` (agent averages; norms as in the paper)."""

    c: Array  # (n, r) mean features
    primal: Array  # ||grad_theta Lagrangian||
    dual: Array  # max_k ||a_k - K_r c_k||
    mfc: Array  # ||grad_theta J_r||
    worst_agent: Array  # the largest per-agent gradient norm
    objective_Jr: Array
    lagrangian: Array  # the dual function's value at a^k when every agent is at its best response
    unconverged_agents: Array  # agents whose own gradient norm exceeds tol
    nonfinite: Array  # (len(FAULT_QUANTITIES),) agents with non-finite values, per quantity
    nonfinite_agents: Array  # agents with any non-finite per-agent quantity
    # the dual Newton direction (n, r) where the loop asked for one (OuterLoop.curvature), else None
    newton: Array | None = None


class OuterLoop(eqx.Module):
    """An outer loop: ``init`` (its state from the first prices), ``prices`` (the ``a`` agents see), ``step``
    (the next state from the measures); ``criteria`` (which record entries the stopping rule checks).

    ``criteria`` names the record entries that must all be below their thresholds; the progress display's time
    estimate uses the same tuple.
    """

    criteria: ClassVar[tuple[str, ...]] = ("primal_grad_norm", "dual_residual", "mfc_grad_norm")
    needs_prices: ClassVar[bool] = False  # True: the solve must be given the prices a0
    may_restart: ClassVar[bool] = False  # True: ``restarts`` may send the agents back to their start controls
    # True: ``prices`` never changes and there is no anchor (a reuse): an agent's measures at the end of a pass are
    # those its next pass starts from, which a solve then takes for the next pass's moving check
    fixed_prices: ClassVar[bool] = False

    @abc.abstractmethod
    def init(self, problem: Problem, a0: Array) -> object:
        """The state from the first prices ``a0`` (n, r): given, or ``K_r c`` of the initial rollout."""

    @abc.abstractmethod
    def prices(self, state: object) -> Array:
        """The prices ``a`` (n, r) the agents see in the next primal step."""

    @abc.abstractmethod
    def step(self, problem: Problem, state: object, measures: Measures) -> object:
        """The next state, from the measures at the agents' new controls."""

    def curvature(self, state: object) -> int:
        """How many conjugate-gradient iterations of the dual Newton system the next :meth:`step` wants solved
        (:class:`mfcx.outer.NewtonDual`; the direction arrives in :attr:`Measures.newton`), 0 for none (the default).
        Read on the host, before each step."""
        return 0

    def anchor_weight(self, state: object) -> Array | None:
        """None, or the weight (a scalar array, broadcast to the agents with the prices) of the term that holds each agent near its own features at the previous iterate
        (:class:`mfcx.ProximalJacobi`): the solver then gives every agent its features at the controls it starts
        its primal step from (:class:`mfcx.AgentProblem`'s ``anchor``)."""
        return None

    @property
    def kernel_distance(self) -> bool:
        """True: the agents' proximal term is the kernel's distance to their previous positions instead of the
        K_r norm of their feature change (:class:`mfcx.ProximalJacobi`'s ``metric = "kernel"``)."""
        return False

    def stage(self, state: object) -> int:
        """Which stage of the loop produced the prices of ``state`` (1 for a loop of one stage; recorded)."""
        return 1

    def settled(self, problem: Problem, tol: float) -> OuterLoop:
        """The loop a solve of ``problem`` with absolute tolerance ``tol`` runs: itself by default; a loop whose
        settings depend on them (:class:`mfcx.ProximalJacobi`'s ``quiet`` and ``metric = "auto"``) takes them where
        they were left unset."""
        return self

    def continued(self, stage: int) -> OuterLoop:
        """The loop that goes on with a solve whose expansion was refitted while this loop was in ``stage``
        (:mod:`mfcx._refine`): itself by default; a loop of several stages may go on with the one it had reached."""
        return self

    def restarts(self, before: object, after: object) -> bool:
        """True: the step from ``before`` to ``after`` sends every agent back to the controls the solve started
        from (with a fresh primal state). Read on the host; only loops with :attr:`may_restart` do."""
        return False

    def describe(self) -> dict:
        """The loop's type and every field (:func:`mfcx._identity.settings_of`)."""
        return settings_of(self)
