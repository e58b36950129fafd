"""A decoupled majorise-minimise loop on J_r itself: the prices of the current iterate and, for every agent, a
proximal term on its own features (a proximal-Jacobi step).

Write ``J_r(theta) = (1/N) sum_i P_i(theta_i) + (h/2) sum_k c_k^T K_r c_k`` with ``c_k`` the mean of the agents'
features ``zeta_k(theta_i)``. At the current iterate ``theta^0`` (features ``zeta^0_i``, mean ``c^0``) the
interaction is, exactly,

    (h/2) ||c||^2 = (h/2) ||c^0||^2 + h (K_r c^0)^T (c - c^0) + (h/2) ||c - c^0||^2        (norms in K_r)

and by Jensen's inequality ``||c - c^0||^2 = ||(1/N) sum_i (zeta_i - zeta^0_i)||^2 <= (1/N) sum_i ||zeta_i - zeta^0_i||^2``.
So, up to a constant, ``J_r(theta) <= (1/N) sum_i [ P_i(theta_i) + h a^T zeta(theta_i) + (h/2) ||zeta(theta_i) -
zeta^0_i||^2 ]`` with ``a = K_r c^0``, with equality at ``theta^0``. The bound is a sum of one problem per agent,
each needing only the broadcast ``a`` and the agent's own ``zeta^0_i``: the agents stay independent. Every agent's
primal solver starts at ``theta^0_i`` and never increases its own objective, so **J_r never increases** from one
outer iterate to the next, with no step size, whatever N and however non-convex the agents' problems are. At a
fixed point the proximal term and its gradient vanish and the agent's stationarity is that of J_r (the MFC
criterion), with ``a = K_r c`` (the dual criterion).

``metric = "kernel"``: where the features contract the kernel's feature map ``phi`` (Nystrom features,
``K_r = I``: :attr:`mfcx.FeatureMap.contracted_kernel`), ``||zeta(x) - zeta(x^0)|| <= ||phi(x) - phi(x^0)||``,
and the agent's term may be the kernel's own squared distance ``K(x, x) - 2 K(x, x^0) + K(x^0, x^0)`` to its
previous positions instead: a larger bound, still exact with zero gradient at ``theta^0`` (the same fixed points),
at one kernel value per step instead of all r features (:meth:`mfcx.KernelExpansion.proximity`; an evaluation for
50 quadrotors with 100 landmarks: 1.3 ms against 4.8 ms, ``benchmarks/proximal.py``). The looser bound needs lower
weights, which the weight rule allowed only once a dual residual's growth below the tolerance stopped counting
(``quiet``, below): before, with ``restart`` = 1.2 the float64 20-quadrotor solve with the error target ran out
of 400 updates, and with ``restart`` = 2 100 quadrotors (seed 3) oscillated. With ``quiet`` it converges in about
as many updates as the features' term at half to a fifth of the cost per update, so ``metric = "auto"`` (the
default) takes it wherever the features allow (docs/solver.md, "The default outer loop").

With many agents the bound is loose (one agent's change moves ``c`` by 1/N of it, the bound charges it fully), so
the plain or accelerated dual loop is faster there; with few agents, where the dual loop can stall on a duality
gap, this loop still descends.

The weight adapts: the bound with weight 1 is safe but slow (its steps are short: quad-20 needed more than 200
updates), and with no proximal term the loop is the undamped ``a = K_r c``, which oscillates. So the loop starts
at ``weight`` and multiplies it by ``shrink`` after every iterate at which J_r fell and the dual residual did
not grow by more than ``restart`` times, and by ``grow`` (never above 1, where descent is guaranteed again) after
any other. Measured (three settings tried, on quad-20 and quad-50, float64): growing only when J_r rose took
52 and 77 updates, (shrink, grow) = (0.7, 2) took 78 and 117, the defaults (0.5, 4) with the dual-residual test
72 and 68, at the lowest exact J of the three. Its state (prices, weight, last J_r and dual
residual) is checkpointed like any loop's.

A dual residual that grows but stays below ``quiet`` (the solve's tolerance, ``solver.tol``, unless set) is not a
failed step. The residual measures how far the mean features moved (``||a - K_r c||`` with ``a = K_r c`` of the
previous iterate), so a lower weight makes it larger by design; while it is below the tolerance the stop needs,
that growth costs nothing, and counting it kept the weight between 1 and 0.5 for the whole tail of a small swarm's
solve (quad-50: the dual residual 0.04-0.6, the primal criterion falling by 0.02 per update). Measured with the
default solve (float32, both devices, this project's 2-core CPU, one run per cell), dual updates before -> with
the rule: quad-20 seeds 0/1/2: 123 -> 110, 122 -> 97, 200 (not converged) -> 150; quad-50 seeds 0/1/2:
116 -> 88, 110 -> 77, 159 -> 100; quad-100 seed 3: 152 -> 94; J_r within 0.1 % in each pair. Ignoring the
residual altogether (``restart`` = 1e6) was worse: quad-20 did not converge in 200 updates, quad-50 took 191.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .. import _validate as v
from .._problem import Problem
from ._protocol import Measures, OuterLoop

#: the proximal term's distance: the K_r norm of the feature change, or the kernel's own (see the module docstring);
#: "auto" is the kernel's where the features contract it (Nystrom, Hermite), the features' otherwise
METRICS = ("auto", "features", "kernel")


class JacobiState(NamedTuple):
    """The prices, the weight of the agents' proximal term, and J_r at the iterate they start from."""

    a: Array  # (n, r)
    weight: Array  # ()
    last: Array  # () J_r measured at the previous iterate (the largest float before the first)
    last_dual: Array  # () the dual residual measured there


class ProximalJacobi(OuterLoop):
    """Prices ``a = K_r c`` of the current iterate, and for every agent ``w (h/2) ||zeta_i - zeta^0_i||^2_{K_r}``
    (see the module docstring: with ``w = 1`` J_r never increases).

    It stops on the paper's three criteria, as the other loops do.

    Attributes:
        weight: the first weight ``w`` (1: the majorisation bound).
        shrink: ``w`` is multiplied by this after an iterate at which J_r fell and the dual residual did not
            grow by more than ``restart`` times (1: a fixed weight).
        grow: ``w`` is multiplied by this, up to 1, after any other iterate.
        restart: the dual residual's growth factor that counts as a failed step.
        quiet: a dual residual below this is never a failed step, however it grew (None: the solve's absolute
            tolerance, ``solver.tol``; 0: every growth counts, as before this setting).
        min_weight: the smallest ``w`` (with no proximal term the loop is the undamped ``a = K_r c``).
        metric: ``"features"`` (the K_r norm of the agent's feature change), ``"kernel"`` (the kernel's distance
            to its previous positions: Nystrom or Hermite features, cheaper per evaluation, a looser bound) or
            ``"auto"`` (the default: ``"kernel"`` where the problem's features allow it, else ``"features"``;
            settled when a solve starts, :meth:`settled`).
    """

    weight: float = eqx.field(default=1.0, static=True)
    shrink: float = eqx.field(default=0.5, static=True)
    grow: float = eqx.field(default=4.0, static=True)
    restart: float = eqx.field(default=1.2, static=True)
    min_weight: float = eqx.field(default=1e-3, static=True)
    metric: str = eqx.field(default="auto", static=True)
    quiet: float | None = eqx.field(default=None, static=True)

    def __check_init__(self) -> None:
        v.positive("outer.weight", self.weight)
        v.positive("outer.min_weight", self.min_weight)
        if not 0 < self.shrink <= 1:
            raise ValueError(f"outer.shrink: expected a number in (0, 1], got {self.shrink!r}")
        if not self.grow >= 1:
            raise ValueError(f"outer.grow: expected a number of at least 1, got {self.grow!r}")
        if not self.restart >= 1:
            raise ValueError(f"outer.restart: expected a number of at least 1, got {self.restart!r}")
        if self.quiet is not None:
            v.nonnegative("outer.quiet", self.quiet)
        if self.metric not in METRICS:
            raise ValueError(f"outer.metric: expected one of {METRICS}, got {self.metric!r}")

    @property
    def kernel_distance(self) -> bool:
        return self.metric == "kernel"

    def describe(self) -> dict:
        """Every field, ``metric`` only when it is not the default ``"auto"`` and ``quiet`` only when set
        (checkpoints of the default keep their form)."""
        out = super().describe()
        if self.metric == "auto":
            del out["metric"]
        if self.quiet is None:
            del out["quiet"]
        return out

    def settled(self, problem: Problem, tol: float) -> ProximalJacobi:
        """This loop with ``quiet`` set to the solve's tolerance where it was left unset, and ``metric = "auto"``
        settled: the kernel's distance where the problem's features contract the kernel with ``K_r = I``
        (:meth:`mfcx.KernelExpansion.distance_kernel`), the features' otherwise."""
        metric = self.metric
        if metric == "auto":
            metric = "kernel" if problem.expansion.has_distance_kernel else "features"
        quiet = float(tol) if self.quiet is None else self.quiet
        return dataclasses.replace(self, quiet=quiet, metric=metric)

    def anchor_weight(self, state: JacobiState) -> Array:
        return state.weight

    def init(self, problem: Problem, a0: Array) -> JacobiState:
        huge = jnp.asarray(jnp.finfo(a0.dtype).max, a0.dtype)  # finite: checkpoints refuse infinities
        return JacobiState(a0, jnp.asarray(self.weight, a0.dtype), huge, huge)

    def prices(self, state: JacobiState) -> Array:
        return state.a

    def step(self, problem: Problem, state: JacobiState, measures: Measures) -> JacobiState:
        jr = measures.objective_Jr.astype(state.a.dtype)
        dual = measures.dual.astype(state.a.dtype)
        quiet = 0.0 if self.quiet is None else self.quiet
        rose = (jr > state.last) | ((dual > self.restart * state.last_dual) & (dual >= quiet))
        ceiling = max(1.0, self.weight)  # 1: descent is guaranteed again
        weight = jnp.where(
            rose,
            jnp.minimum(state.weight * self.grow, ceiling),
            jnp.maximum(state.weight * self.shrink, self.min_weight),
        )
        return JacobiState(measures.c @ problem.expansion.K_r.astype(state.a.dtype), weight, jr, dual)
