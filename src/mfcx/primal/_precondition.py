"""One preconditioner for every agent's L-BFGS: the mean curvature of agents already solved against the same ``a``.

Why: an agent's controls act on its cost through the dynamics, integrated over the horizon, so the Hessian of its
cost in the controls is badly conditioned (quadrotor: eigenvalues from 0.04 to 520 at a solved agent), and
L-BFGS from ``H_0 = gamma I`` spends most of its iterations learning that shape, agent by agent. The agents of one
problem share most of it (the same dynamics, control cost and terminal cost; only their states and the priced
interaction differ), so one matrix, the mean Hessian of solved agents, can stand for all of them:

    H_bar = (1/m) sum_i  d^2 J_i / d theta^2 (theta_i)         (the m solved agents i, their own x0 and a)
    P     = (H_bar, its eigenvalues clipped below at floor * the largest)^-1

and each agent's L-BFGS starts its two-loop recursion from ``H_0 = gamma P`` (:class:`mfcx.LBFGS`,
``precondition``). ``P`` is a broadcast quantity, computed once from the source run (never from the agents being
solved), so the agents stay independent given it; a reuse stores it beside its start (``precondition.npz``) so that
a resume or a later shard uses the same one.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace

import numpy as np

MAX_DIM = 4096  # controls per agent above which no dense preconditioner is formed (dim^2 floats per matrix)
DEFAULT_FLOOR = 1e-2  # the eigenvalue floor, relative to the largest: a condition number of at most 100
DEFAULT_SAMPLE = 100  # solved agents whose Hessians are averaged, at most


@dataclass(frozen=True, eq=False)
class Preconditioner:
    """The initial inverse-Hessian model ``P`` (dim, dim) of every agent's L-BFGS (see the module).

    Equal (and hashed) by the matrix's bytes, so that it can be a static setting of a jitted solver.

    Attributes:
        matrix: symmetric positive definite, float64.
        agents: how many solved agents' Hessians it averages.
        floor: the eigenvalue floor relative to the largest eigenvalue of their mean.
        clipped: how many eigenvalues the floor raised.
        seconds: the time its Hessians took (0 when read from a file).
    """

    matrix: np.ndarray
    agents: int = 0
    floor: float = DEFAULT_FLOOR
    clipped: int = 0
    seconds: float = 0.0
    digest: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64)
        if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
            raise ValueError(f"precondition: expected a square matrix, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("precondition: expected finite values")
        if not np.allclose(m, m.T, rtol=1e-10, atol=1e-12 * np.abs(m).max()):
            raise ValueError("precondition: expected a symmetric matrix")
        try:
            np.linalg.cholesky(m)
        except np.linalg.LinAlgError:
            raise ValueError("precondition: expected a positive definite matrix") from None
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "_factors", [])  # factors(): its eigen-decomposition, once
        object.__setattr__(self, "digest", hashlib.sha256(m.tobytes()).hexdigest())

    def __hash__(self) -> int:
        return hash(self.digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Preconditioner) and other.digest == self.digest

    @property
    def dim(self) -> int:
        return int(self.matrix.shape[0])

    def for_size(self, size: int) -> np.ndarray:
        """The matrix, for controls of ``size`` entries (refused for another size: another problem's)."""
        if size != self.dim:
            raise ValueError(f"precondition: fitted to controls of {self.dim} entries, got {size}")
        return self.matrix

    def factors(self, size: int) -> tuple:
        """How L-BFGS applies it to controls of ``size`` entries: ``("lowrank", c, U, d)`` with ``P = c I + U^T
        diag(d) U`` where ``c`` is its largest eigenvalue and the k rows of ``U`` the eigenvectors of the others,
        when k is at most a quarter of dim (the floor of :meth:`from_hessians` levels most eigenvalues: 10 of 200
        are left at the quadrotor), else ``("dense", P)``."""
        m = self.for_size(size)
        if not self._factors:
            self._factors.append(self._split(m))
        return self._factors[0]

    def _split(self, m: np.ndarray) -> tuple:
        w, v = np.linalg.eigh(m)
        c = w[-1]
        own = np.abs(w - c) > 1e-9 * c
        if own.sum() > self.dim // 4:
            return ("dense", m)
        return ("lowrank", float(c), v[:, own].T, w[own] - c)

    def describe(self) -> dict:
        """What it is, for the summary and a solver's settings fingerprint (its matrix by digest; not its time)."""
        return {
            "kind": "solved agents' mean Hessian",
            "agents": self.agents,
            "floor": self.floor,
            "clipped_eigenvalues": self.clipped,
            "dim": self.dim,
            "sha256": self.digest,
        }

    @staticmethod
    def from_hessians(hessians: np.ndarray, floor: float = DEFAULT_FLOOR) -> Preconditioner:
        """``P`` from the Hessians (m, dim, dim) of m solved agents: their mean, symmetrised, its eigenvalues
        clipped below at ``floor`` times the largest, inverted."""
        if not 0 < floor <= 1:
            raise ValueError(f"precondition.floor: expected a number in (0, 1], got {floor!r}")
        h = np.asarray(hessians, dtype=np.float64)
        if h.ndim != 3 or h.shape[1] != h.shape[2] or h.shape[0] == 0:
            raise ValueError(f"precondition: expected Hessians of shape (m, dim, dim), got {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("precondition: the solved agents' Hessians are not all finite")
        mean = h.mean(axis=0)
        w, v = np.linalg.eigh(0.5 * (mean + mean.T))
        if not w[-1] > 0:
            raise ValueError("precondition: the solved agents' mean Hessian has no positive eigenvalue")
        low = floor * w[-1]
        clipped = np.maximum(w, low)
        matrix = (v / clipped) @ v.T
        return Preconditioner(0.5 * (matrix + matrix.T), agents=h.shape[0], floor=floor, clipped=int(np.sum(w < low)))


def mean_curvature(
    problem, x0, theta, a, floor: float = DEFAULT_FLOOR, sample: int = DEFAULT_SAMPLE
) -> Preconditioner | None:
    """The :class:`Preconditioner` of agents solved against prices ``a``: the first ``sample`` of the states
    ``x0`` (m, d) with their controls ``theta`` (m, n, q); None where the controls are too many for a dense matrix
    (more than :data:`MAX_DIM` entries)."""
    import jax
    import jax.numpy as jnp

    from .._agent import agent_cost

    theta = np.asarray(theta)
    shape = theta.shape[1:]
    dim = int(np.prod(shape))
    if dim > MAX_DIM:
        return None
    dtype = jnp.result_type(float)
    xs = jnp.asarray(np.asarray(x0)[:sample], dtype)
    ths = jnp.asarray(theta[:sample].reshape(-1, dim), dtype)
    prices = jnp.asarray(a, dtype)

    def hessian(x, t):
        return jax.hessian(lambda u: agent_cost(problem, x, u.reshape(shape), prices))(t)

    t = time.perf_counter()
    hs = np.asarray(jax.lax.map(lambda xt: hessian(*xt), (xs, ths)))  # one agent at a time: dim^2 floats each
    return replace(Preconditioner.from_hessians(hs, floor), seconds=time.perf_counter() - t)


def with_preconditioner(primal, precondition: Preconditioner | None):
    """``primal`` with every L-BFGS in it (itself, or a :class:`mfcx.primal.Switch`'s phases) preconditioned by
    ``precondition``; the other solvers unchanged."""
    from ._lbfgs import LBFGS
    from ._switch import Switch

    if precondition is None:
        return primal
    if isinstance(primal, LBFGS):
        return replace(primal, precondition=precondition)
    if isinstance(primal, Switch):
        return replace(
            primal,
            first=with_preconditioner(primal.first, precondition),
            then=with_preconditioner(primal.then, precondition),
        )
    return primal


def takes_preconditioner(primal) -> bool:
    """Whether ``primal`` runs an L-BFGS that :func:`with_preconditioner` would precondition."""
    from ._lbfgs import LBFGS
    from ._switch import Switch

    if isinstance(primal, Switch):
        return takes_preconditioner(primal.first) or takes_preconditioner(primal.then)
    return isinstance(primal, LBFGS)
