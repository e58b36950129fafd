"""The mean-field control problem: one agent's model plus the interaction (PROBLEMS.md, paper §II-III).

A :class:`Problem` bundles the time grid, the dynamics ``f(t, z, u)``, the running cost ``L``, the state cost
``V``, the terminal cost ``G``, the exact kernel ``K``, its expansion ``zeta^T K_r zeta`` and the initial
distribution. Construction checks that the pieces fit together (dimensions, centring) and names the field.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from ._costs import ControlEnergy, QuadraticTerminal, RunningCost, StateCost, TerminalCost, ZeroStateCost
from ._dynamics import Dynamics
from ._features import KernelExpansion
from ._grid import TimeGrid
from ._identity import describe_unknown, digest
from ._initial import InitialDistribution
from ._kernels import Kernel

IDENTITY_VERSION = 2  # 1: descriptions only (blind to a custom callable's closure); 2: digests of every part


@dataclass(frozen=True, eq=False)
class Problem:
    """A mean-field control problem with a non-local interaction.

    Attributes:
        dynamics: one agent's dynamics (state dimension d, control dimension q).
        kernel: the exact interaction kernel K on positions.
        expansion: the kernel expansion used by the primal-dual method.
        terminal_cost: G(z_n).
        initial: the initial distribution rho_0 (or given states).
        grid: the time grid.
        running_cost: L(t, z, u) at k = 0..n-1 (default ||u||^2).
        state_cost: V(t, z) at k = 1..n (default 0).
        initial_control: (q,) control used to initialise every agent's controls (default 0).
        name: a label.
    """

    dynamics: Dynamics
    kernel: Kernel
    expansion: KernelExpansion
    terminal_cost: TerminalCost
    initial: InitialDistribution
    grid: TimeGrid = field(default_factory=TimeGrid)
    running_cost: RunningCost = field(default_factory=ControlEnergy)
    state_cost: StateCost = field(default_factory=ZeroStateCost)
    initial_control: tuple[float, ...] | None = None
    name: str = "custom"

    def __post_init__(self) -> None:
        d, q, pdim = self.dynamics.state_dim, self.dynamics.control_dim, self.dynamics.position_dim
        if self.kernel.dim != pdim:
            raise ValueError(f"kernel.dim: expected {pdim} (the dynamics' position dimension), got {self.kernel.dim}")
        if self.expansion.dim != pdim:
            raise ValueError(
                f"features.dim: expected {pdim} (the dynamics' position dimension), got {self.expansion.dim}"
            )
        if self.initial.state_dim != d:
            raise ValueError(f"initial.states: expected width {d} (the state dimension), got {self.initial.state_dim}")
        if isinstance(self.terminal_cost, QuadraticTerminal) and len(self.terminal_cost.target) != d:
            raise ValueError(
                f"terminal_cost.target: expected length {d} (the state dimension), got {len(self.terminal_cost.target)}"
            )
        pos_dim = getattr(self.state_cost, "position_dim", None)
        if pos_dim is not None and pos_dim != pdim:
            raise ValueError(f"state_cost.position_dim: expected {pdim}, got {pos_dim}")
        steps = getattr(self.expansion.features, "steps", None)
        if steps is not None and steps != self.grid.n:
            what = "landmarks" if hasattr(self.expansion.features, "landmarks") else "measures"
            raise ValueError(
                f"features.{what}: expected {what} for {self.grid.n} time steps (the grid's n), got {steps}"
            )
        if self.expansion.centers is not None:
            if self.expansion.centers.shape != (self.grid.n, pdim):
                raise ValueError(
                    f"expansion.centers: expected shape ({self.grid.n}, {pdim}) (one centre per time step 1..n), got {self.expansion.centers.shape}"
                )
            if not self.kernel.translation_invariant:
                raise ValueError("expansion.centers: centred features need a translation-invariant kernel")
        if self.initial_control is not None:
            u0 = np.asarray(self.initial_control, dtype=np.float64)
            if u0.shape != (q,) or not np.all(np.isfinite(u0)):
                raise ValueError(
                    f"initial_control: expected {q} finite numbers (the control dimension), got {self.initial_control!r}"
                )

    @property
    def n(self) -> int:
        return self.grid.n

    @property
    def r(self) -> int:
        return self.expansion.r

    def _parts(self) -> dict[str, object]:
        """The parts that define the problem (not the agents: ``initial`` is not one of them)."""
        return {
            "grid": self.grid,
            "dynamics": self.dynamics,
            "running_cost": self.running_cost,
            "state_cost": self.state_cost,
            "terminal_cost": self.terminal_cost,
            "kernel": self.kernel,
            "expansion": self.expansion,
        }

    def describe(self) -> dict:
        """A JSON-able description of everything that defines the problem (not the agents).

        Besides each part's readable description, ``identity`` holds a digest of each part's every array,
        constant and callable (:mod:`mfcx._identity`), or None where that cannot be established.
        """
        return {
            "name": self.name,
            "grid": {"T": self.grid.T, "n": self.grid.n, "scheme": self.grid.scheme},
            "dynamics": self.dynamics.describe(),
            "running_cost": self.running_cost.describe(),
            "state_cost": self.state_cost.describe(),
            "terminal_cost": self.terminal_cost.describe(),
            "kernel": self.kernel.describe(),
            "expansion": self.expansion.describe(),
            "identity": {"version": IDENTITY_VERSION} | {k: digest(part) for k, part in self._parts().items()},
        }

    def fingerprint(self) -> str:
        """SHA-256 of :meth:`describe`: two problems with the same fingerprint share a dual variable ``a``.

        It covers every array, constant and callable the problem computes with; where one cannot be identified
        (see :meth:`identity_gaps`) the fingerprint cannot tell such problems apart, and :meth:`require_identity`
        refuses to reuse or resume with it.
        """
        blob = json.dumps(self.describe(), sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()

    def identity_gaps(self) -> list[str]:
        """One line for each part whose identity cannot be established (empty when the fingerprint is complete)."""
        return [describe_unknown(part, k) for k, part in self._parts().items() if digest(part) is None]

    def require_identity(self, action: str) -> None:
        """Refuse ``action`` (e.g. "reuse a saved a") when the fingerprint cannot identify the problem."""
        gaps = self.identity_gaps()
        if gaps:
            raise ValueError(
                f"cannot {action}: the problem's identity cannot be established ({gaps[0]}); name the callable "
                'with identity="..." (e.g. CustomFeatures(fn=..., identity="my-features-v1")), promising that the '
                "same name means the same function"
            )
