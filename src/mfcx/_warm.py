"""A first guess of fresh agents' controls from solved agents: the warm start of a reuse.

Given ``a`` the agents are independent, and an agent's optimal controls depend on its initial state alone. A
reuse's fresh agents start, by default, from the controls fitted to the solved agents of the run whose ``a`` is
reused: ``theta(x) = c + B (x - mu) / sigma``, the ridge least-squares affine map from the solved agents' initial
states (standardised) to their controls (n x q numbers each). It is a broadcast quantity (like ``a``): every agent's
guess is its own initial state times the same map, so the agents stay independent given it, and a shard, a worker
or a million agents get it alike. The solver then solves each agent's own problem from there; the map changes
where the agents start, not what they solve.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from . import _validate as v

DEFAULT_RIDGE = 1e-2  # per agent, on standardised states: the map of 100 agents' 12 states is well posed


@dataclass(frozen=True)
class FittedStart:
    """The affine map ``theta(x) = coef[0] + ((x - mean) / scale) @ coef[1:]`` (reshaped to (n, q) per agent).

    ``mean``, ``scale``: (d,) of the solved agents' initial states (a state component that does not vary has scale
    1); ``coef``: (d + 1, n q); ``controls``: (n, q); ``agents``: how many solved agents it was fitted to.
    """

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    controls: tuple[int, int]
    agents: int
    ridge: float = DEFAULT_RIDGE

    @classmethod
    def fit(cls, x0: object, theta: object, ridge: float = DEFAULT_RIDGE) -> FittedStart:
        """Fit to solved agents: ``x0`` (N, d) initial states, ``theta`` (N, n, q) their controls. ``ridge``
        (>= 0) times N is added to the normal equations of the slopes (not the intercept)."""
        x = v.finite_array("start.x0", np.asarray(x0, dtype=np.float64), (None, None))
        th = v.finite_array("start.theta", np.asarray(theta, dtype=np.float64), (x.shape[0], None, None))
        ridge = float(ridge)
        if not np.isfinite(ridge) or ridge < 0:
            raise ValueError(f"start.ridge: expected a finite number >= 0, got {ridge!r}")
        n_agents, d = x.shape
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        scale = np.where(std > 1e-12 * max(1.0, float(np.abs(mean).max(initial=0.0))), std, 1.0)
        design = np.hstack([np.ones((n_agents, 1)), (x - mean) / scale])
        penalty = np.diag(np.r_[0.0, np.full(d, ridge * n_agents)])
        if ridge == 0:  # least squares, minimum norm where the states do not determine every slope
            coef = np.linalg.lstsq(design, th.reshape(n_agents, -1), rcond=None)[0]
        else:
            coef = np.linalg.solve(design.T @ design + penalty, design.T @ th.reshape(n_agents, -1))
        return cls(mean, scale, coef, (th.shape[1], th.shape[2]), n_agents, ridge)

    @classmethod
    def from_arrays(cls, arrays: dict, info: dict) -> FittedStart:
        """From :meth:`arrays` and :meth:`describe` (a file's), checked."""
        coef = v.finite_array("start.coef", np.asarray(arrays["coef"], np.float64), (None, None))
        d = coef.shape[0] - 1
        mean = v.finite_array("start.mean", np.asarray(arrays["mean"], np.float64), (d,))
        scale = v.finite_array("start.scale", np.asarray(arrays["scale"], np.float64), (d,))
        n, q = (int(k) for k in info["controls"])
        if n * q != coef.shape[1] or np.any(scale <= 0):
            raise ValueError(f"start: coef {coef.shape} or scale do not fit controls ({n}, {q})")
        return cls(mean, scale, coef, (n, q), int(info["agents"]), float(info["ridge"]))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "scale": self.scale, "coef": self.coef}

    def digest(self) -> str:
        """SHA-256 of the map's numbers (what a streamed reuse's index records of its start)."""
        h = hashlib.sha256()
        for arr in self.arrays().values():
            h.update(np.ascontiguousarray(arr, np.float64).tobytes())
        return h.hexdigest()

    def describe(self) -> dict:
        """A JSON-able description (the summary's ``start``)."""
        return {"kind": "fitted", "agents": self.agents, "ridge": self.ridge, "controls": list(self.controls)}

    def __call__(self, x0: object) -> np.ndarray:
        """The guessed controls (N, n, q) of agents starting at ``x0`` (N, d)."""
        x = np.asarray(x0, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"x0: expected shape (N, {self.mean.shape[0]}), got {x.shape}")
        guess = self.coef[0] + ((x - self.mean) / self.scale) @ self.coef[1:]
        return guess.reshape(x.shape[0], *self.controls)

    def check_for(self, state_dim: int, n: int, control_dim: int) -> None:
        """Refuses a map fitted to agents of another state or control size or another horizon."""
        if self.mean.shape[0] != state_dim or self.controls != (n, control_dim):
            raise ValueError(
                f"start: fitted to agents of state size {self.mean.shape[0]} and controls {self.controls}, "
                f"expected state size {state_dim} and controls ({n}, {control_dim})"
            )
