"""The dual step (paper eq. dual_update) and the dual optimality criterion (PROBLEMS.md, stopping rule 2).

The proximal step ``a^{k+1} = argmin_a (h/2) sum_k a_k^T K_r^-1 a_k - h sum_k a_k^T c_k + ||a - a^k||^2 / (2 gamma)``
has the closed form ``a_k <- (I + h_a K_r^-1)^-1 (a_k + h_a c_k)`` with ``h_a = h gamma``. Since
``(I + h_a K_r^-1)^-1 = K_r (K_r + h_a I)^-1``, no inverse of ``K_r`` is formed. Its fixed point is
``a_k = K_r c_k``, which is what the dual criterion measures.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def dual_matrix(K_r: Array, h_a: float) -> Array:
    """``M = (I + h_a K_r^-1)^-1 = K_r (K_r + h_a I)^-1`` (symmetric: K_r and its resolvent commute)."""
    r = K_r.shape[0]
    m = jnp.linalg.solve(K_r + h_a * jnp.eye(r, dtype=K_r.dtype), K_r).T
    return 0.5 * (m + m.T)


def dual_update(a: Array, c: Array, K_r: Array, h_a: float) -> Array:
    """One proximal dual step for all time steps at once: ``a`` and ``c`` are (n, r)."""
    return (a + h_a * c) @ dual_matrix(K_r, h_a)


def dual_residual(a: Array, c: Array, K_r: Array) -> Array:
    """``max_k ||a_k - K_r c_k||`` (the paper's ``||a_k - c_k||`` when ``K_r = I``)."""
    return jnp.max(jnp.linalg.norm(a - c @ K_r, axis=-1))
