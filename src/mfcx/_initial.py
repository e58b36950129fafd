"""Initial agent states: sampled from ``rho_0 = N(mean, cov)`` or given as an array.

Samples are drawn with numpy's ``Generator`` (not a JAX key) so that a seed gives the same agents in float32
and float64 runs.
"""

from __future__ import annotations

import abc

import numpy as np

from . import _validate as v


class InitialDistribution(abc.ABC):
    """Where the agents start: ``sample(N, seed)`` returns an (N, d) float64 array."""

    state_dim: int

    @abc.abstractmethod
    def sample(self, n_agents: int, seed: int) -> np.ndarray:
        """N initial states."""

    @abc.abstractmethod
    def describe(self) -> dict:
        """A JSON-able description."""


class GaussianInitial(InitialDistribution):
    """``N(mean, cov)`` with ``cov`` a variance (scalar times I), a diagonal of variances, or a full matrix.

    The paper's ``N(x_mean, 0.8 I)`` reads 0.8 as the covariance (standard deviation sqrt(0.8) ~ 0.894).
    """

    def __init__(self, mean: object, cov: object = 0.8):
        self.mean = v.finite_vector("initial.mean", mean)
        self.state_dim = self.mean.shape[0]
        c = np.asarray(cov, dtype=np.float64) if not isinstance(cov, bool) else None
        if c is None or c.ndim > 2:
            raise ValueError(f"initial.cov: expected a variance, a diagonal or a matrix, got {cov!r}")
        if c.ndim == 0:
            c = np.eye(self.state_dim) * v.positive("initial.cov", float(c))
        elif c.ndim == 1:
            diag = v.finite_vector("initial.cov", c, self.state_dim)
            if np.any(diag <= 0):
                raise ValueError(f"initial.cov: expected positive variances, got {diag.tolist()}")
            c = np.diag(diag)
        self.cov = v.spd_matrix("initial.cov", c, self.state_dim)
        self._chol = np.linalg.cholesky(self.cov)

    def sample(self, n_agents: int, seed: int) -> np.ndarray:
        n_agents = v.positive_int("agents", n_agents)
        rng = np.random.default_rng(seed)
        return self.mean + rng.standard_normal((n_agents, self.state_dim)) @ self._chol.T

    def describe(self) -> dict:
        return {"type": "gaussian", "mean": self.mean.tolist(), "cov": self.cov.tolist()}


class GivenStates(InitialDistribution):
    """Fixed initial states (an (N, d) array); ``sample(N, seed)`` returns the first N of them."""

    def __init__(self, states: object):
        arr = np.asarray(states, dtype=np.float64) if not isinstance(states, np.ndarray) else states.astype(np.float64)
        if arr.ndim != 2:
            raise ValueError(f"initial.states: expected an (N, d) array, got shape {arr.shape}")
        self.states = v.finite_array("initial.states", arr, (None, None))
        self.state_dim = arr.shape[1]

    def sample(self, n_agents: int, seed: int) -> np.ndarray:
        n_agents = v.positive_int("agents", n_agents)
        if n_agents > self.states.shape[0]:
            raise ValueError(
                f"agents: expected at most {self.states.shape[0]} (the number of given initial states), got {n_agents}"
            )
        return self.states[:n_agents].copy()

    def describe(self) -> dict:
        import hashlib

        return {
            "type": "given",
            "n": int(self.states.shape[0]),
            "sha256": hashlib.sha256(self.states.tobytes()).hexdigest()[:16],
        }
