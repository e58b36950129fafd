"""One agent's trajectory and costs (paper eqs. discretized_saddle_point and phi_a_def), in minimisation form.

For one agent with initial state ``x`` and controls ``theta`` of shape (n, q)::

    private(theta)  = h sum_{k=0}^{n-1} L(t_k, z_k, theta_k) + h sum_{k=1}^{n} V(t_k, z_k) + G(z_n)
    agent(theta; a) = private(theta) + h sum_{k=1}^{n} a_k^T zeta_k(p(z_k))

``agent`` is the negative of the paper's ``L_l(a, theta)`` up to the theta-independent term
``(h/2) sum_k a_k^T K_r^-1 a_k``, so minimising it over theta is the paper's primal update (which maximises).
Everything here is for ONE agent; callers batch with ``vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ._problem import Problem


def rollout(problem: Problem, x: Array, theta: Array) -> Array:
    """States ``z_0 .. z_n`` (shape (n+1, d)) from ``z_0 = x`` under controls ``theta`` (shape (n, q))."""
    grid, f = problem.grid, problem.dynamics
    times = jnp.arange(grid.n) * grid.h

    def step(z, tu):
        t, u = tu
        z_next = grid.step(f, t, z, u)
        return z_next, z_next

    _, zs = jax.lax.scan(step, x, (times.astype(x.dtype), theta))
    return jnp.concatenate([x[None], zs])


def positions(problem: Problem, states: Array) -> Array:
    """Positions ``p(z)`` of states with a trailing state axis."""
    return states[..., : problem.dynamics.position_dim]


def step_features(problem: Problem, states: Array) -> Array:
    """``zeta_k(p(z_k))`` for k = 1..n, from states ``z_0 .. z_n``: shape (n, r) (all steps at once:
    :meth:`mfcx.KernelExpansion.zeta_along`)."""
    return problem.expansion.zeta_along(positions(problem, states[1:]))


def step_interaction(problem: Problem, states: Array, a: Array) -> Array:
    """``sum_{k=1}^{n} a_k^T zeta_k(p(z_k))`` from states ``z_0 .. z_n``, by the priced features (one scalar field
    per step: see :meth:`mfcx.KernelExpansion.priced`)."""
    return jnp.sum(problem.expansion.priced(a).along(positions(problem, states[1:])))


def private_cost_from_states(problem: Problem, states: Array, theta: Array) -> Array:
    """The agent's own cost given its states ``z_0 .. z_n`` and controls."""
    h = problem.grid.h
    times = jnp.arange(problem.n + 1) * h
    run = jax.vmap(problem.running_cost)(times[:-1], states[:-1], theta)
    sc = jax.vmap(problem.state_cost)(times[1:], states[1:])
    return h * jnp.sum(run) + h * jnp.sum(sc) + problem.terminal_cost(states[-1])


def private_cost(problem: Problem, x: Array, theta: Array) -> Array:
    """``h sum L + h sum V + G`` for one agent (no interaction)."""
    return private_cost_from_states(problem, rollout(problem, x, theta), theta)


def step_anchors(problem: Problem, states: Array, kernel_distance: bool = False) -> Array:
    """What the descent loop's proximal term keeps of an agent's states ``z_0 .. z_n`` at steps 1..n
    (:meth:`mfcx.KernelExpansion.anchor_point`): its features (n, r), or (``kernel_distance``) its positions (n,
    dim)."""
    pos = positions(problem, states[1:])
    if not kernel_distance:
        return problem.expansion.zeta_along(pos)  # anchor_point's features, all steps at once
    ks = jnp.arange(1, problem.n + 1)
    return jax.vmap(lambda x, k: problem.expansion.anchor_point(x, k, kernel_distance))(pos, ks)


def feature_proximity(problem: Problem, states: Array, anchor: Array, kernel_distance: bool = False) -> Array:
    """``(h/2) sum_k d_k`` for an agent's states ``z_0 .. z_n`` and the :func:`step_anchors` ``anchor`` of its
    previous outer iterate (:class:`mfcx.ProximalJacobi`): ``d_k`` bounds ``(zeta_k - zeta^0_k)^T K_r (zeta_k -
    zeta^0_k)`` and is it unless ``kernel_distance`` (:meth:`mfcx.KernelExpansion.proximity`)."""
    pos = positions(problem, states[1:])
    if kernel_distance:
        ks = jnp.arange(1, problem.n + 1)
        d = jax.vmap(lambda x, an, k: problem.expansion.proximity(x, an, k, kernel_distance))(pos, anchor, ks)
    else:  # proximity's K_r norm of the feature change, the features of all steps at once
        d = problem.expansion.sq_norm(problem.expansion.zeta_along(pos) - anchor)
    return 0.5 * problem.grid.h * jnp.sum(d)


def curvature_summand(problem: Problem, x: Array, theta: Array, v: Array, inverse_hessian) -> Array:
    """ONE agent's share of ``M v = mean_i J_i H_i^-1 J_i^T v`` (:class:`mfcx.outer.NewtonDual`), as a summand of
    the swarm's feature sum (:meth:`mfcx.KernelExpansion.summand_along`; ``feature_sum(total, 0)`` maps the total to
    features): ``J^T v`` is the gradient of ``v``'s priced features along the rollout in the controls, ``H^-1`` the
    agent's own curvature model (``inverse_hessian``, a function of ``J^T v``), and ``J`` applied by a forward-mode
    product of the summands. Shape (n, s)."""
    along = lambda th: positions(problem, rollout(problem, x, th)[1:])  # noqa: E731
    w = jax.grad(lambda th: jnp.sum(problem.expansion.priced(v).along(along(th))))(theta)
    direction = inverse_hessian(w)
    return jax.jvp(lambda th: problem.expansion.summand_along(along(th)), (theta,), (direction,))[1]


def agent_cost(
    problem: Problem,
    x: Array,
    theta: Array,
    a: Array,
    anchor: Array | None = None,
    weight: float = 1.0,
    kernel_distance: bool = False,
) -> Array:
    """The decoupled primal objective of one agent for dual variables ``a`` (shape (n, r)); with an ``anchor``
    (:func:`step_anchors`), plus ``weight`` times :func:`feature_proximity` to it."""
    states = rollout(problem, x, theta)
    inter = problem.grid.h * step_interaction(problem, states, a)
    cost = private_cost_from_states(problem, states, theta) + inter
    if anchor is None:
        return cost
    return cost + weight * feature_proximity(problem, states, anchor, kernel_distance)


def agent_cost_and_summands(
    problem: Problem, x: Array, theta: Array, a: Array
) -> tuple[Array, tuple[Array, Array, Array]]:
    """``agent_cost`` and, as auxiliary output, the agent's share of the swarm's feature sum along the same
    rollout (:meth:`mfcx.KernelExpansion.summand_along`, (n, s): the features ``zeta_k(p(z_k))`` before a linear
    output layer, which :meth:`~mfcx.KernelExpansion.feature_sum` applies once to the swarm's sum), whether all its
    states are finite (for the numerical-fault report) and the private cost. The cost (and so its gradient) goes
    through the priced features, as in :func:`agent_cost`; the summands are an output only."""
    states = rollout(problem, x, theta)
    feats = problem.expansion.summand_along(positions(problem, states[1:]))
    private = private_cost_from_states(problem, states, theta)
    cost = private + problem.grid.h * step_interaction(problem, states, a)
    return cost, (feats, jnp.all(jnp.isfinite(states)), private)


class AgentProblem(eqx.Module):
    """ONE agent's optimal control problem given the broadcast prices ``a``: its stages, for stage-wise solvers.

    The agent's objective :func:`agent_cost` written as ``sum_{k=0}^{n-1} stage_cost(z_k, u_k, k) +
    terminal_cost(z_n)`` with ``z_{k+1} = dynamics(z_k, u_k, k)`` and ``z_0 = x0`` (trajax's shape of a problem):

        stage_cost(z_k, u_k, k) = h L(t_k, z_k, u_k) + [k >= 1] h (V(t_k, z_k) + a_k^T zeta_k(p(z_k)))
        terminal_cost(z_n)      = G(z_n) + h V(t_n, z_n) + h a_n^T zeta_n(p(z_n))

    (``a`` has one row per step 1..n: ``a_k`` is ``a[k - 1]``). It is a pytree of ``x0`` and ``a``, so a batch of
    agents is a ``vmap`` over ``x0`` with ``a`` shared.

    With an ``anchor`` (:func:`step_anchors` of the agent's previous outer iterate: its features, or its positions),
    every state term also holds ``weight (h/2) d_k``, ``d_k`` the squared distance of
    :meth:`mfcx.KernelExpansion.proximity` (:class:`mfcx.ProximalJacobi`).
    """

    problem: Problem = eqx.field(static=True)
    x0: Array  # (d,) initial state
    a: Array  # (n, r) prices: the dual variables the agent sees
    anchor: Array | None = None  # (n, r) or (n, dim): step_anchors of the agent's previous iterate, or None
    weight: Array | float = 1.0  # the anchor term's weight (broadcast, like a)
    # the anchor is positions and the term the kernel's distance (solver.jacobi.metric = "kernel")
    kernel_distance: bool = eqx.field(default=False, static=True)

    def dynamics(self, z: Array, u: Array, k: Array | int) -> Array:
        """The discrete step ``z_{k+1}`` from ``z_k`` under control ``u`` held on ``[t_k, t_{k+1})``."""
        grid = self.problem.grid
        return grid.step(self.problem.dynamics, jnp.asarray(k, z.dtype) * grid.h, z, u)

    def _position_terms(self, pos: Array, k: Array | int) -> Array:
        """The terms of step k in 1..n that depend on the position alone: ``h a_k^T zeta_k(pos)`` and the anchor's
        proximal term (everything the features enter)."""
        terms = self.problem.grid.h * self.problem.expansion.priced(self.a)(pos, k)
        return terms if self.anchor is None else terms + self._proximal(pos, k)

    def _proximal(self, pos: Array, k: Array | int) -> Array:
        """The anchor's term ``weight (h/2) d_k`` (:meth:`mfcx.KernelExpansion.proximity`; needs an anchor)."""
        p, h = self.problem, self.problem.grid.h
        return self.weight * 0.5 * h * p.expansion.proximity(pos, self.anchor[k - 1], k, self.kernel_distance)

    def _state_terms(self, z: Array, k: Array | int) -> Array:
        """``h (V(t_k, z_k) + a_k^T zeta_k(p(z_k)))`` (and the anchor's term) for k in 1..n."""
        p, h = self.problem, self.problem.grid.h
        t = jnp.asarray(k, z.dtype) * h
        return h * p.state_cost(t, z) + self._position_terms(z[: p.dynamics.position_dim], k)

    def _private_stage(self, z: Array, u: Array, k: Array | int) -> Array:
        """Stage k's terms other than the position terms: ``h L(t_k, z_k, u_k) + [k >= 1] h V(t_k, z_k)``."""
        p, h = self.problem, self.problem.grid.h
        t = jnp.asarray(k, z.dtype) * h
        state = h * p.state_cost(jnp.asarray(jnp.maximum(k, 1), z.dtype) * h, z)
        return h * p.running_cost(t, z, u) + jnp.where(k >= 1, state, 0.0)

    def stage_cost(self, z: Array, u: Array, k: Array | int) -> Array:
        """The cost of stage k = 0..n-1 (see the class docstring)."""
        p, h = self.problem, self.problem.grid.h
        t = jnp.asarray(k, z.dtype) * h
        running = h * p.running_cost(t, z, u)
        k_state = jnp.maximum(k, 1)  # stage 0 has no state term: z_0 is given
        return running + jnp.where(k >= 1, self._state_terms(z, k_state), 0.0)

    def terminal_cost(self, z: Array) -> Array:
        """``G(z_n)`` plus the state terms of step n."""
        return self.problem.terminal_cost(z) + self._state_terms(z, self.problem.n)

    def _position_derivatives(self, z: Array, k: Array | int) -> tuple[Array, Array]:
        """Gradient and Hessian in ``z`` of the position terms of step k (1..n): nonzero only in the position
        block, so they are taken in the ``position_dim`` coordinates alone (3 directions, not ``d + q``), the
        interaction's by the priced field's own :meth:`~mfcx.PricedFeatures.derivatives`."""
        p, h = self.problem, self.problem.grid.h
        pd = p.dynamics.position_dim
        pos = z[:pd]
        g, H = p.expansion.priced(self.a).derivatives(pos, k)
        g, H = h * g, h * H
        if self.anchor is not None:
            g, H = g + jax.grad(self._proximal)(pos, k), H + jax.hessian(self._proximal)(pos, k)
        d = z.shape[0]
        return jnp.zeros(d, z.dtype).at[:pd].set(g), jnp.zeros((d, d), z.dtype).at[:pd, :pd].set(H)

    def stage_derivatives(self, z: Array, u: Array, k: Array | int) -> tuple[Array, Array, Array, Array, Array]:
        """``(l_z, l_u, l_zz, l_uz, l_uu)`` of :meth:`stage_cost` at ``(z, u)``: what iLQR's model needs.

        Equal to ``jax.grad``/``jax.hessian`` of ``stage_cost`` (tested), but the features are differentiated in
        the position coordinates alone: the interaction's Hessian in all ``d + q`` coordinates cost 16 directions
        through the features at the quadrotor (most of an iLQR iteration), where 3 carry it."""
        gz, gu = jax.grad(self._private_stage, argnums=(0, 1))(z, u, k)
        (hzz, _), (huz, huu) = jax.hessian(self._private_stage, argnums=(0, 1))(z, u, k)
        pz, pzz = self._position_derivatives(z, jnp.maximum(k, 1))
        on = k >= 1
        return gz + jnp.where(on, pz, 0.0), gu, hzz + jnp.where(on, pzz, 0.0), huz, huu

    def terminal_derivatives(self, z: Array) -> tuple[Array, Array]:
        """Gradient and Hessian of :meth:`terminal_cost` at ``z`` (the position terms as in
        :meth:`stage_derivatives`)."""
        n, h = self.problem.n, self.problem.grid.h
        t = jnp.asarray(n, z.dtype) * h

        def rest(zz: Array) -> Array:
            return self.problem.terminal_cost(zz) + h * self.problem.state_cost(t, zz)

        pz, pzz = self._position_derivatives(z, n)
        return jax.grad(rest)(z) + pz, jax.hessian(rest)(z) + pzz

    def rollout(self, theta: Array) -> Array:
        """States ``z_0 .. z_n`` (n+1, d) under controls ``theta`` (n, q), by :meth:`dynamics`."""

        def step(z, ku):
            k, u = ku
            z_next = self.dynamics(z, u, k)
            return z_next, z_next

        ks = jnp.arange(self.problem.n)
        _, zs = jax.lax.scan(step, self.x0, (ks, theta))
        return jnp.concatenate([self.x0[None], zs])

    def __call__(self, theta: Array) -> Array:
        """The agent's objective :func:`agent_cost` (one fused rollout): what objective-only solvers minimise."""
        return agent_cost(self.problem, self.x0, theta, self.a, self.anchor, self.weight, self.kernel_distance)

    def objective(self, theta: Array) -> Array:
        """The sum of the stage costs along the rollout and the terminal cost: equals :func:`agent_cost`."""
        states = self.rollout(theta)
        ks = jnp.arange(self.problem.n)
        stages = jax.vmap(self.stage_cost)(states[:-1], theta, ks)
        return jnp.sum(stages) + self.terminal_cost(states[-1])
