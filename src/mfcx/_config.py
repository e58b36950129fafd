"""Typed, immutable run configurations, their TOML form and ``--set key=value`` overrides.

A :class:`RunConfig` has five sections, ``problem``, ``kernel``, ``features``, ``expansion`` and ``solver``; each field has
a docstring-style comment and is validated on construction, so an invalid value is refused before any work
starts, with the dotted key, the value and what was expected. ``solver.primal`` and ``solver.outer`` name the
primal solver and the outer loop (:data:`PRIMALS`, :data:`OUTERS`); each has its settings in a table of its own
(``[solver.lbfgs]``, ``[solver.proximal]``: ``--set solver.lbfgs.iterations=3``).

No JAX here (the command line reads configs before configuring JAX): the solvers are imported when built.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import numbers
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, get_origin

import tomli_w

DYNAMICS = ("double-integrator", "quadrotor")
OBSTACLES = ("none", "paper", "offset", "smooth")
KERNEL_TYPES = ("gaussian", "imq")
FEATURE_TYPES = ("nystrom", "neural", "rff", "hermite")
MAX_HERMITE = 10_000  # Hermite features: 3-D multi-indices of degree < 40 on every axis hold 64,000
PRECISIONS = ("float32", "float64")
PAIRS: tuple[str, ...] = ("all", "distinct", "unbiased")  # which pairs an interaction sums (mfcx._interaction)
LINE_SEARCH_STEPS: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05, 0.01)  # multiples of the quasi-Newton step
ILQR_STEPS: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)  # iLQR's forward-pass step lengths, tried at once
LINE_SEARCHES: tuple[str, ...] = ("backtracking", "parallel")  # L-BFGS's line searches, the default first
LBFGS_MEMORY = 20  # L-BFGS curvature pairs per agent (10 in earlier releases: docs/solver.md, "L-BFGS memory")
AGENT_CHUNK = 128  # agents per block at most, in a solve (256 unbalanced before: docs/solver.md, "Blocks of agents")
# a reuse (fixed prices) stops, unconverged, after this many passes in a row that lowered neither the count of agents
# above tol nor the primal criterion by more than 1 % (agents stuck on a box face): mfcx.PrimalDual.stall
STALL_PASSES = 10


MAX_CONFIG_BYTES = 1024**2  # a config file larger than this is refused unread
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}")  # run names become folder names under runs/
MAX_SEED = 2**31 - 1  # seeds fit a 32-bit integer (JAX keys without x64)


def _show(value: object, limit: int = 120) -> str:
    """``repr(value)`` on one line, shortened when long."""
    text = repr(tuple(value) if isinstance(value, list) else value)
    text = text.replace("\n", "\\n").replace("\r", "\\r")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _choice(key: str, value: object, options: tuple[str, ...]) -> None:
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{key}: expected one of {', '.join(options)}, got {_show(value)}")


def _int(key: str, value: object, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ValueError(f"{key}: expected an integer from {lo} to {hi}, got {_show(value)}")


def _number(
    key: str, value: object, *, minimum: float = 0.0, strict: bool = True, maximum: float | None = None
) -> None:
    """A finite number above ``minimum`` (``>= minimum`` unless ``strict``) and at most ``maximum`` (if given)."""
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    if ok and (value > minimum if strict else value >= minimum) and (maximum is None or value <= maximum):
        return
    bound = f"{'>' if strict else '>='} {minimum:g}" + ("" if maximum is None else f" and <= {maximum:g}")
    raise ValueError(f"{key}: expected a finite number {bound}, got {_show(value)}")


def _vector(key: str, value: object, length: int | None, what: str = "") -> tuple[float, ...]:
    """A vector of finite numbers (of ``length`` entries, ``what`` saying why)."""
    if not isinstance(value, (tuple, list)) or any(
        isinstance(x, bool) or not isinstance(x, (int, float)) for x in value
    ):
        raise ValueError(f"{key}: expected a list of numbers, got {_show(value)}")
    if length is not None and len(value) != length:
        raise ValueError(f"{key}: expected {length} numbers{what}, got {len(value)}: {_show(value)}")
    if not all(math.isfinite(x) for x in value):
        raise ValueError(f"{key}: expected finite numbers, got {_show(value)}")
    return tuple(float(x) for x in value)


@dataclass(frozen=True)
class ProblemConfig:
    dynamics: str = "quadrotor"  # "double-integrator" or "quadrotor"
    mass: float = 1.0  # quadrotor mass m
    gravity: float = 9.81  # quadrotor gravity g
    T: float = 1.0  # horizon
    n: int = 50  # time steps
    scheme: str = "euler"  # "euler" or "rk4"
    alpha2: float = 0.0  # obstacle weight
    alpha3: float = 2e3  # terminal weight
    obstacles: str = "none"  # "none", "paper", "offset" (+999 variant) or "smooth"
    sharpness: float = 10.0  # logistic edge sharpness of the "smooth" obstacles
    x_mean: tuple[float, ...] = (0.0, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # mean of rho_0
    cov: float = 0.8  # covariance of rho_0 (times I)
    target: tuple[float, ...] = (0.0, 0.0, 7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # terminal target
    agents: int = 1000  # N
    seed: int = 0  # seed of the initial states
    x0_file: str = ""  # .npz with given initial states x0 (N, d), e.g. a run's solution.npz; "" = draw from rho_0

    def __post_init__(self) -> None:
        _choice("problem.dynamics", self.dynamics, DYNAMICS)
        _choice("problem.scheme", self.scheme, ("euler", "rk4"))
        _choice("problem.obstacles", self.obstacles, OBSTACLES)
        _number("problem.mass", self.mass)
        _number("problem.gravity", self.gravity, strict=False)
        _number("problem.T", self.T)
        _int("problem.n", self.n, 1, 100_000)
        _number("problem.alpha2", self.alpha2, strict=False)
        _number("problem.alpha3", self.alpha3, strict=False)
        _number("problem.sharpness", self.sharpness)
        _number("problem.cov", self.cov)
        _int("problem.agents", self.agents, 1, 100_000_000)
        _int("problem.seed", self.seed, 0, MAX_SEED)
        if not isinstance(self.x0_file, str) or "\0" in self.x0_file or len(self.x0_file) > 4096:
            raise ValueError(f"problem.x0_file: expected a file path (a string), got {_show(self.x0_file)}")
        d = self.state_dim
        why = f" (the state dimension of problem.dynamics = {self.dynamics!r})"
        object.__setattr__(self, "x_mean", _vector("problem.x_mean", self.x_mean, d, why))
        object.__setattr__(self, "target", _vector("problem.target", self.target, d, why))
        if self.obstacles == "none" and self.alpha2 != 0:
            raise ValueError(
                f'problem.alpha2: expected 0 with problem.obstacles = "none" (no obstacles to weigh), '
                f"got {_show(self.alpha2)}"
            )

    @property
    def state_dim(self) -> int:
        return 6 if self.dynamics == "double-integrator" else 12


@dataclass(frozen=True)
class KernelConfig:
    type: str = "gaussian"  # "gaussian" or "imq" (inverse multiquadric)
    alpha1: float = 5e4  # interaction weight
    sigma: float = 1.0  # Gaussian width
    c: float = 1.0  # inverse multiquadric scale
    beta: float = 0.5  # inverse multiquadric exponent

    def __post_init__(self) -> None:
        _choice("kernel.type", self.type, KERNEL_TYPES)
        _number("kernel.alpha1", self.alpha1, strict=False)
        _number("kernel.sigma", self.sigma)
        _number("kernel.c", self.c)
        _number("kernel.beta", self.beta)


@dataclass(frozen=True)
class FeaturesConfig:
    # "nystrom" (the kernel at landmarks placed on the swarm), "neural" (the paper's fitted network), "rff"
    # (random Fourier features) or "hermite" (the kernel's Mercer eigenfunctions for a Gaussian measure on the
    # swarm); the last two for the Gaussian kernel only
    type: str = "nystrom"
    file: str = ""  # weights file of neural features; "" = the shipped weights for the Gaussian kernel
    r: int = 100  # number of Nystrom landmarks, random Fourier or Hermite features (neural: the file's)
    centred: bool = True  # centre the features on the straight path from the start mean to the target
    # Nystrom (Hermite) before any solve: landmarks on (the measure of) the initial cloud, centred on its mean and
    # scaled by this factor, which anticipates the spreading of the swarm by the repulsion; a refinement
    # ([expansion]) replaces them
    spread: float = 1.5
    seed: int = 0  # seed of the random Fourier features and of the Nystrom landmarks

    def __post_init__(self) -> None:
        _choice("features.type", self.type, FEATURE_TYPES)
        if not isinstance(self.file, str) or "\0" in self.file or len(self.file) > 4096:
            raise ValueError(f"features.file: expected a file path (a string), got {_show(self.file)}")
        _int("features.r", self.r, 2, 100_000)
        if not isinstance(self.centred, bool):
            raise ValueError(f"features.centred: expected true or false, got {_show(self.centred)}")
        _number("features.spread", self.spread)
        _int("features.seed", self.seed, 0, MAX_SEED)
        if self.type == "hermite" and self.r > MAX_HERMITE:
            raise ValueError(f"features.r: expected at most {MAX_HERMITE} Hermite features, got {self.r}")
        if self.type == "rff" and self.r % 2:
            raise ValueError(f"features.r: expected an even number for random Fourier features, got {self.r}")
        if self.type != "neural" and self.file:
            raise ValueError(
                f'features.file: a weights file is read by features.type = "neural", got features.type = "{self.type}"'
                + (" (the default)" if self.type == "nystrom" else "")
                + ': set features.type = "neural" to use it'
            )


@dataclass(frozen=True)
class ExpansionConfig:
    """``[expansion]``: the error target of the kernel expansion along the solution (:mod:`mfcx._refine`)."""

    # target for the worst time step's relative interaction error |F_r - F| / |F| along the solution; when a solve
    # ends above it, Nystrom landmarks are refitted on the swarm and the solve continues (0: no target)
    tol: float = 0.05
    refinements: int = 2  # refits at most per solve
    # check the expansion every this many outer iterations during a stage too (the stage then goes on where it
    # stopped, the same iterates, when the target is met), not only when it converges (0: only then)
    check_every: int = 25
    # the first check of a solve after this many outer iterations, when that is before check_every (0: at
    # check_every): early, so that a refit of the prior comes before the dual loop has spent much of its patience
    # (measured on 20-5,000 quadrotors, docs/expansions.md, "The error target")
    first_check: int = 10
    # the coupled solver (`mfcx coupled`, form expanded): check every this many L-BFGS iterations too, not only when
    # it converges (0, the default: only then); the run goes on from its controls after a check, with L-BFGS's
    # memory afresh (measured on 10 double integrators that never converge: 1000 gave a worse exact J,
    # docs/expansions.md)
    coupled_check_every: int = 0
    growth: float = 1.5  # landmarks x this at each refit after the first (the first only moves them)
    max_r: int = 400  # the most landmarks a refit may use
    # a refit's landmarks at every step after the first: this many Lloyd iterations from the step before's (0, the
    # default: each step its own k-means++ start and 30 iterations; mfcx.fit_nystrom_steps). 10 made quad-1k's
    # k-means 2-3x faster and as accurate, but 50-agent solves took 50 % more updates (docs/expansions.md, "The
    # error target")
    follow: int = 0

    def __post_init__(self) -> None:
        _number("expansion.tol", self.tol, strict=False)
        _int("expansion.refinements", self.refinements, 0, 100)
        _int("expansion.check_every", self.check_every, 0, 1_000_000)
        _int("expansion.first_check", self.first_check, 0, 1_000_000)
        _int("expansion.coupled_check_every", self.coupled_check_every, 0, 100_000_000)
        _number("expansion.growth", self.growth, minimum=1.0, strict=False)
        _int("expansion.max_r", self.max_r, 2, 100_000)
        _int("expansion.follow", self.follow, 0, 1000)


def _budget(key: str, c: LBFGSConfig | ZoomLBFGSConfig) -> None:
    """The fields both L-BFGS tables share."""
    _int(f"{key}.iterations", c.iterations, 0, 1_000_000)
    _int(f"{key}.memory", c.memory, 1, 1000)
    _int(f"{key}.gd_iterations", c.gd_iterations, 0, 10_000_000)
    _number(f"{key}.gd_learning_rate", c.gd_learning_rate)


def _at_least_one_iteration(key: str, c: LBFGSConfig | ZoomLBFGSConfig) -> None:
    """An inner budget of at least one iteration, L-BFGS or gradient descent."""
    if c.iterations + c.gd_iterations == 0:
        raise ValueError(
            f"{key}.iterations: expected at least one primal iteration ({key}.iterations + "
            f"{key}.gd_iterations >= 1), got 0 and 0"
        )


@dataclass(frozen=True)
class LBFGSConfig:
    """``[solver.lbfgs]``: :class:`mfcx.primal.LBFGS` (per-agent L-BFGS, parallel candidate line search)."""

    KEY: ClassVar[str] = "solver.lbfgs"
    iterations: int = 20  # L-BFGS iterations per dual update
    memory: int = LBFGS_MEMORY  # L-BFGS memory (stored curvature pairs)
    steps: tuple[float, ...] = LINE_SEARCH_STEPS  # candidate step lengths tried at once by the line search
    gd_iterations: int = 0  # gradient-descent iterations after L-BFGS, per dual update
    gd_learning_rate: float = 1e-2  # base step of gradient descent (scaled by the candidate steps)
    # the line search: "backtracking" (the default) one value+gradient per iteration, shorter after a failed trial;
    # "parallel" every step at once (values only), the earlier releases' search
    search: str = LINE_SEARCHES[0]

    def __post_init__(self) -> None:
        key = self.KEY
        _budget(key, self)
        _choice(f"{key}.search", self.search, LINE_SEARCHES)
        steps = _vector(f"{key}.steps", self.steps, None)
        if not 1 <= len(steps) <= 64 or any(x <= 0 for x in steps):
            raise ValueError(f"{key}.steps: expected a list of 1 to 64 positive step lengths, got {_show(self.steps)}")
        object.__setattr__(self, "steps", steps)
        _at_least_one_iteration(key, self)


@dataclass(frozen=True)
class ZoomLBFGSConfig:
    """``[solver.zoom_lbfgs]``: :class:`mfcx.primal.ZoomLBFGS` (optax's L-BFGS, zoom line search)."""

    KEY: ClassVar[str] = "solver.zoom_lbfgs"
    iterations: int = 20  # L-BFGS iterations per dual update
    memory: int = 10  # L-BFGS memory (stored curvature pairs)
    linesearch_steps: int = 20  # maximum zoom (strong Wolfe) line-search steps per L-BFGS iteration
    gd_iterations: int = 0  # gradient-descent iterations after L-BFGS, per dual update
    gd_learning_rate: float = 1e-2  # initial step of each gradient-descent (backtracking) line search

    def __post_init__(self) -> None:
        key = self.KEY
        _budget(key, self)
        _int(f"{key}.linesearch_steps", self.linesearch_steps, 1, 1000)
        _at_least_one_iteration(key, self)


@dataclass(frozen=True)
class ILQRConfig:
    """``[solver.ilqr]``: :class:`mfcx.primal.ILQR` (per-agent iLQR, parallel line search, adaptive regularisation)."""

    KEY: ClassVar[str] = "solver.ilqr"
    iterations: int = 5  # iLQR iterations per dual update
    steps: tuple[float, ...] = ILQR_STEPS  # forward-pass step lengths tried at once by the line search
    mu_min: float = 1e-6  # smallest non-zero Levenberg-Marquardt term (below it: the pure Gauss-Newton step)
    mu_max: float = 1e8  # largest Levenberg-Marquardt term
    mu_factor: float = 10.0  # growth of the term after a rejected step (and shrinking after an accepted one)
    ladder: int = 4  # Levenberg-Marquardt terms tried at once by each backward pass: mu, mu f, ..., mu f^(ladder-1)

    def __post_init__(self) -> None:
        key = self.KEY
        _int(f"{key}.iterations", self.iterations, 1, 1_000_000)
        _int(f"{key}.ladder", self.ladder, 1, 8)
        steps = _vector(f"{key}.steps", self.steps, None)
        if not 1 <= len(steps) <= 64 or any(x <= 0 for x in steps):
            raise ValueError(f"{key}.steps: expected a list of 1 to 64 positive step lengths, got {_show(self.steps)}")
        object.__setattr__(self, "steps", steps)
        _number(f"{key}.mu_min", self.mu_min)
        _number(f"{key}.mu_max", self.mu_max)
        if self.mu_max < self.mu_min:
            raise ValueError(
                f"{key}.mu_max: expected at least {key}.mu_min = {self.mu_min!r}, got {_show(self.mu_max)}"
            )
        _number(f"{key}.mu_factor", self.mu_factor, minimum=1.0)  # > 1: one message for every value refused


@dataclass(frozen=True)
class SwitchConfig:
    """``[solver.switch]``: :class:`mfcx.primal.Switch`: the primal solver ``first`` for the first ``after`` dual
    updates of a solve, then ``then`` from the controls it reached (each with the settings of its own table)."""

    KEY: ClassVar[str] = "solver.switch"
    first: str = "lbfgs"  # the primal solver of the first dual updates
    then: str = "ilqr"  # the primal solver after them
    after: int = 10  # dual updates of `first` (0: `then` from the start)

    def __post_init__(self) -> None:
        key = self.KEY
        solvers = tuple(name for name in PRIMALS if name != "switch")
        _choice(f"{key}.first", self.first, solvers)
        _choice(f"{key}.then", self.then, solvers)
        _int(f"{key}.after", self.after, 0, 10_000_000)


@dataclass(frozen=True)
class ProximalConfig:
    """``[solver.proximal]``: :class:`mfcx.outer.ProximalDual` (the paper's proximal dual step)."""

    KEY: ClassVar[str] = "solver.proximal"
    gamma: float = 10.0  # dual proximal parameter (h_a = h gamma; 10 gives h_a = 0.2 at h = 0.02)

    def __post_init__(self) -> None:
        _number(f"{self.KEY}.gamma", self.gamma)


@dataclass(frozen=True)
class AndersonConfig:
    """``[solver.anderson]``: :class:`mfcx.outer.AndersonDual` (the proximal step, Anderson-accelerated)."""

    KEY: ClassVar[str] = "solver.anderson"
    gamma: float = 10.0  # proximal parameter of the plain step it accelerates (h_a = h gamma)
    memory: int = 5  # pairs (a, T(a)) kept for the secant model
    restart: float = 1.2  # clear the memory when the fixed-point residual grows above this multiple of the previous
    regularisation: float = 1e-8  # Tikhonov term of the weights' least squares (relative)

    def __post_init__(self) -> None:
        key = self.KEY
        _number(f"{key}.gamma", self.gamma)
        _int(f"{key}.memory", self.memory, 1, 100)
        _number(f"{key}.restart", self.restart, minimum=1.0, strict=False)
        _number(f"{key}.regularisation", self.regularisation)


@dataclass(frozen=True)
class NewtonConfig:
    """``[solver.newton]``: :class:`mfcx.outer.NewtonDual` (a damped Newton step on the dual function, from the
    agents' own L-BFGS curvature pairs; needs solver.primal = "lbfgs")."""

    KEY: ClassVar[str] = "solver.newton"
    damping: float = 0.5  # the first share of the Newton step taken
    grow: float = 1.5  # the share's factor after a step that went as its model predicted (at most 1)
    min_damping: float = 0.1  # the smallest share a halving leaves (or damping, if smaller): halved after a rise
    cg: int = 4  # conjugate-gradient iterations per update (each one pass over the swarm)
    gamma: float = 10.0  # the proximal step's parameter where there is no finite Newton direction

    def __post_init__(self) -> None:
        key = self.KEY
        _number(f"{key}.damping", self.damping, maximum=1.0)
        _number(f"{key}.grow", self.grow, minimum=1.0, strict=False)
        _number(f"{key}.min_damping", self.min_damping, maximum=1.0)
        _int(f"{key}.cg", self.cg, 1, 1000)
        _number(f"{key}.gamma", self.gamma)


@dataclass(frozen=True)
class JacobiConfig:
    """``[solver.jacobi]``: :class:`mfcx.outer.ProximalJacobi` (descent on J_r: the current prices and a proximal
    term on each agent's own features)."""

    KEY: ClassVar[str] = "solver.jacobi"
    weight: float = 1.0  # first weight of the agents' proximal term (1: the majorisation bound, J_r never rises)
    shrink: float = 0.5  # weight factor after a step at which J_r fell and the dual residual did not jump
    grow: float = 4.0  # weight factor (up to 1) after any other step
    restart: float = 1.2  # dual-residual growth that counts as a failed step (one below solver.tol never does)
    min_weight: float = 1e-3  # the smallest weight
    # the proximal term: "features" (the K_r norm of each agent's feature change), "kernel" (the kernel's distance
    # to its previous positions: Nystrom or Hermite features; 2-5x cheaper per update, a looser bound;
    # docs/solver.md) or "auto" ("kernel" where the features allow it, "features" otherwise)
    metric: str = "auto"

    def __post_init__(self) -> None:
        key = self.KEY
        _number(f"{key}.weight", self.weight)
        _number(f"{key}.shrink", self.shrink, maximum=1.0)
        _number(f"{key}.grow", self.grow, minimum=1.0, strict=False)
        _number(f"{key}.restart", self.restart, minimum=1.0, strict=False)
        _number(f"{key}.min_weight", self.min_weight)
        _choice(f"{key}.metric", self.metric, ("auto", "features", "kernel"))


@dataclass(frozen=True)
class FallbackConfig:
    """``[solver.fallback]``: :class:`mfcx.outer.Fallback`: the loop ``first`` until its dual residual stalls, then
    ``then`` (each with the settings of its own table)."""

    KEY: ClassVar[str] = "solver.fallback"
    first: str = "anderson"  # the loop to start with
    then: str = "jacobi"  # the loop to finish with after a stall
    patience: int = 10  # dual updates without progress before the switch
    progress: float = 0.7  # progress: the best dual residual falls below this multiple of its mark
    restart: bool = True  # at a switch far from a fixed point, the agents go back to their start controls
    restart_above: float = 0.01  # "far": the best dual residual is above this fraction of the first

    def __post_init__(self) -> None:
        key = self.KEY
        loops = tuple(name for name in OUTERS if name != "fallback")
        _choice(f"{key}.first", self.first, loops)
        _choice(f"{key}.then", self.then, loops)
        _int(f"{key}.patience", self.patience, 1, 1_000_000)
        _number(f"{key}.progress", self.progress, maximum=1.0)
        _number(f"{key}.restart_above", self.restart_above, maximum=1.0)
        if not isinstance(self.restart, bool):
            raise ValueError(f"{key}.restart: expected true or false, got {_show(self.restart)}")


@dataclass(frozen=True)
class Builder:
    """The class ``name`` of the mfcx module ``module``, imported when first used (this module imports no JAX)."""

    module: str  # relative to the mfcx package, e.g. ".primal"
    name: str

    def target(self) -> type:
        return getattr(importlib.import_module(self.module, __package__), self.name)

    def __call__(self, settings: object, solver: SolverConfig | None = None) -> object:
        """The object a table describes: every field of the table, by name (the class's other fields keep their
        defaults)."""
        return self.target()(**{f.name: getattr(settings, f.name) for f in fields(settings)})


@dataclass(frozen=True)
class NestedBuilder(Builder):
    """A loop (or a primal solver: ``primal``) whose fields ``nested`` name other outer loops (primal solvers): each
    built from its own table of the solver config."""

    nested: tuple[str, ...] = ()
    primal: bool = False

    def __call__(self, settings: object, solver: SolverConfig | None = None) -> object:
        solver = SolverConfig() if solver is None else solver
        kwargs = {f.name: getattr(settings, f.name) for f in fields(settings)}
        for name in self.nested:
            kwargs[name] = (PRIMALS if self.primal else OUTERS)[kwargs[name]].build(
                getattr(solver, kwargs[name]), solver
            )
        return self.target()(**kwargs)


class Choice(NamedTuple):
    """A primal solver or outer loop that ``solver.primal`` / ``solver.outer`` may name."""

    config: type  # its settings: the table [solver.NAME], a field NAME of SolverConfig
    build: Builder  # settings -> the object


# Adding a primal solver or an outer loop: its settings class above, an entry here and its table in SolverConfig
# (checked below). The outer loop Reuse is not here: `mfcx reuse` builds it from a stored run.
PRIMALS: dict[str, Choice] = {
    "lbfgs": Choice(LBFGSConfig, Builder(".primal", "LBFGS")),
    "zoom_lbfgs": Choice(ZoomLBFGSConfig, Builder(".primal", "ZoomLBFGS")),
    "ilqr": Choice(ILQRConfig, Builder(".primal", "ILQR")),
    "switch": Choice(SwitchConfig, NestedBuilder(".primal", "Switch", nested=("first", "then"), primal=True)),
}
OUTERS: dict[str, Choice] = {
    "fallback": Choice(FallbackConfig, NestedBuilder(".outer", "Fallback", nested=("first", "then"))),
    "anderson": Choice(AndersonConfig, Builder(".outer", "AndersonDual")),
    "jacobi": Choice(JacobiConfig, Builder(".outer", "ProximalJacobi")),
    "proximal": Choice(ProximalConfig, Builder(".outer", "ProximalDual")),
    "newton": Choice(NewtonConfig, Builder(".outer", "NewtonDual")),
}

# keys of the flat [solver] section before each solver had its own table: refused, naming where each went
MOVED = {
    "solver.iterations": "solver.lbfgs.iterations",
    "solver.memory": "solver.lbfgs.memory",
    "solver.steps": "solver.lbfgs.steps",
    "solver.gd_iterations": "solver.lbfgs.gd_iterations",
    "solver.gd_learning_rate": "solver.lbfgs.gd_learning_rate",
    "solver.gamma": "solver.proximal.gamma",
}


STOPS = ("auto", "averaged", "agents")
# solver.primal = "auto": the paper's L-BFGS for a solve; for a reuse, whose rule asks every agent to converge, L-BFGS
# then iLQR (measured on 1,000 fresh quadrotors: L-BFGS alone used its 200 passes unconverged, iLQR alone met the
# rule but in other local minima, 1.1 % higher J_r; docs/solver.md, "Both primal solvers")
AUTO_PRIMAL = {"solve": "lbfgs", "reuse": "switch"}
FINISHES = ("iterate", "mean_field")
PRECONDITIONS = ("auto", "none")


@dataclass(frozen=True)
class SolverConfig:
    """``[solver]``: the primal solver and outer loop by name (their settings in the tables of those names), the
    stopping rule and the batching."""

    primal: str = "auto"  # "auto" (lbfgs for a solve, switch for a reuse), "lbfgs" (per-agent L-BFGS, parallel candidate line search; the paper's), "zoom_lbfgs" (optax L-BFGS, zoom line search), "ilqr" (per-agent iLQR) or "switch" (one of them for the first dual updates, another after them); settings in [solver.NAME]
    outer: str = "fallback"  # "fallback" (anderson, then jacobi if its dual residual stalls), "anderson" (the proximal step, Anderson-accelerated), "jacobi" (descent on J_r, a proximal term on each agent's features), "proximal" (the paper's fixed proximal step) or "newton" (a damped dual Newton step from the agents' L-BFGS curvature); settings in [solver.NAME]
    tol: float = 0.5  # absolute tolerance of the three stopping criteria (the paper's 0.5)
    rtol: float = 0.0  # relative tolerance: the dual residual is also allowed rtol * max_k |a_k|, each gradient criterion rtol * its first value
    max_outer: int = 200  # maximum number of dual updates
    stall: int = STALL_PASSES  # a reuse: passes without progress before it stops, unconverged (0: never)
    stop: str = "auto"  # primal criterion: "averaged" (the paper's norm of the agent-averaged gradient), "agents" (a share `quantile` of the agents each with its own gradient norm <= tol) or "auto" (averaged for a solve, agents for a reuse)
    quantile: float = 0.99  # share of agents the "agents" rule asks to be converged (1: every agent; 0.99 lets go the 1 % that a reuse's budget leaves far above tol: docs/solver.md, "Stopping rule")
    finish: str = "iterate"  # pairs (theta, a) the stop rule tests: "iterate" (the paper's: the controls with the prices they answered) or "mean_field" (also the controls with the prices K_r c of their own mean features, where the dual residual is 0 and the primal criterion is the MFC one; returned when it meets them: fewer updates, but with the averaged criteria it stops further from the minimum the larger N is)
    # agents per block at most (blocks as equal as possible, at least two when N >= 2): the unit of batching and of the reduction order
    chunk: int = AGENT_CHUNK
    reuse_chunk: int = 32  # the same in a reuse: smaller, because there the moving agents are packed into full blocks and a block stops once its agents have all met the tolerance (timed on quadrotor and double-integrator reuses: docs/solver.md, "Each agent stops on its own")
    precision: str = "float32"  # "float32" or "float64"
    # L-BFGS's initial inverse-Hessian model: "auto" (a reuse: the mean Hessian of its source run's solved agents at
    # the source a, eigenvalues floored at precondition_floor times the largest, inverted, one matrix for every
    # agent; a solve: none) or "none" (gamma I, the paper's); docs/reuse-and-scale.md, "A reuse preconditions
    # its L-BFGS"
    precondition: str = "auto"
    precondition_floor: float = 1e-2  # that floor, relative to the largest eigenvalue (in (0, 1])
    lbfgs: LBFGSConfig = field(default_factory=LBFGSConfig)  # settings of primal = "lbfgs"
    zoom_lbfgs: ZoomLBFGSConfig = field(default_factory=ZoomLBFGSConfig)  # settings of primal = "zoom_lbfgs"
    ilqr: ILQRConfig = field(default_factory=ILQRConfig)  # settings of primal = "ilqr"
    switch: SwitchConfig = field(default_factory=SwitchConfig)  # settings of primal = "switch"
    fallback: FallbackConfig = field(default_factory=FallbackConfig)  # settings of outer = "fallback"
    anderson: AndersonConfig = field(default_factory=AndersonConfig)  # settings of outer = "anderson"
    jacobi: JacobiConfig = field(default_factory=JacobiConfig)  # settings of outer = "jacobi"
    proximal: ProximalConfig = field(default_factory=ProximalConfig)  # settings of outer = "proximal"
    newton: NewtonConfig = field(default_factory=NewtonConfig)  # settings of outer = "newton"

    def __post_init__(self) -> None:
        _choice("solver.primal", self.primal, ("auto", *PRIMALS))
        _choice("solver.outer", self.outer, tuple(OUTERS))
        _number("solver.tol", self.tol)
        _number("solver.rtol", self.rtol, strict=False)
        _int("solver.max_outer", self.max_outer, 1, 10_000_000)
        _int("solver.stall", self.stall, 0, 10_000_000)
        _choice("solver.stop", self.stop, STOPS)
        _number("solver.quantile", self.quantile, maximum=1.0)
        _choice("solver.finish", self.finish, FINISHES)
        _int("solver.chunk", self.chunk, 1, 10_000_000)
        _int("solver.reuse_chunk", self.reuse_chunk, 1, 10_000_000)
        _choice("solver.precision", self.precision, PRECISIONS)
        _choice("solver.precondition", self.precondition, PRECONDITIONS)
        _number("solver.precondition_floor", self.precondition_floor, maximum=1.0)
        for name, choice in (PRIMALS | OUTERS).items():
            if not isinstance(getattr(self, name), choice.config):
                raise ValueError(
                    f"solver.{name}: expected a {choice.config.__name__}, got {_show(getattr(self, name))}"
                )

    def primal_name(self, reuse: bool = False) -> str:
        """The primal solver a solve (``reuse``: a reuse) runs: ``primal``, with ``"auto"`` resolved
        (:data:`AUTO_PRIMAL`)."""
        return AUTO_PRIMAL["reuse" if reuse else "solve"] if self.primal == "auto" else self.primal

    @property
    def primal_settings(self) -> LBFGSConfig | ZoomLBFGSConfig | ILQRConfig | SwitchConfig:
        """The table of the primal solver a solve runs."""
        return getattr(self, self.primal_name())

    @property
    def outer_settings(self) -> FallbackConfig | AndersonConfig | JacobiConfig | ProximalConfig | NewtonConfig:
        """The table of the chosen outer loop."""
        return getattr(self, self.outer)


def _table(f: dataclasses.Field) -> type | None:
    """The settings class of a field that is a table of its own (``[solver.lbfgs]``), else None."""
    factory = f.default_factory
    return factory if isinstance(factory, type) and dataclasses.is_dataclass(factory) else None


def _check_registry() -> None:
    """Each registered name has its table in SolverConfig, of its settings class, which knows its own key."""
    tables = {f.name: _table(f) for f in fields(SolverConfig) if _table(f)}
    registered = {name: c.config for name, c in (PRIMALS | OUTERS).items()}
    if tables != registered or any(cls.KEY != f"solver.{name}" for name, cls in tables.items()):
        raise TypeError(f"SolverConfig's tables {tables} are not the registered ones {registered}")


_check_registry()


BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class BackendConfig:
    """``[backend]``: where the agents run (it never changes the iterates: not part of a checkpoint's settings)."""

    type: str = "local"  # "local" (this process's devices) or "ray" (shards in Ray actors: pip install 'mfcx[ray]')
    workers: int = 2  # ray: shards, each a Ray actor (at most one per block of agents)
    address: str = ""  # ray: an existing cluster ("auto", or HOST:PORT from `ray start --head`); "" starts a local one
    cpus_per_worker: float = 1.0  # ray: the CPUs each actor asks for

    def __post_init__(self) -> None:
        _choice("backend.type", self.type, BACKENDS)
        _int("backend.workers", self.workers, 1, 100_000)
        if not isinstance(self.address, str) or any(ch.isspace() or ch == "\0" for ch in self.address):
            raise ValueError(
                f"backend.address: expected a Ray address such as 10.0.0.1:6379 or auto, got {_show(self.address)}"
            )
        _number("backend.cpus_per_worker", self.cpus_per_worker)


@dataclass(frozen=True)
class RunConfig:
    name: str = "quadrotor"
    problem: ProblemConfig = field(default_factory=ProblemConfig)
    kernel: KernelConfig = field(default_factory=KernelConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    expansion: ExpansionConfig = field(default_factory=ExpansionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_PATTERN.fullmatch(self.name):
            raise ValueError(
                "name: expected 1 to 100 letters, digits or _.+- (starting with a letter or digit), "
                f"got {_show(self.name)}"
            )
        for key, cls in SECTIONS.items():
            if not isinstance(getattr(self, key), cls):
                raise ValueError(f"{key}: expected a {cls.__name__}, got {_show(getattr(self, key))}")
        k, f = self.kernel, self.features
        if f.type in ("rff", "hermite") and k.type != "gaussian":
            what = "random Fourier features" if f.type == "rff" else "the Gaussian kernel's Mercer eigenfunctions"
            raise ValueError(
                f'features.type: "{f.type}" ({what}) needs kernel.type = "gaussian", got kernel.type = {k.type!r}'
            )
        if f.type == "neural" and not f.file and not (k.type == "gaussian" and k.sigma == 1.0):
            raise ValueError(
                "features.file: expected a weights file (from `mfcx fit-kernel`) for this kernel: the shipped weights fit "
                f'the Gaussian kernel with sigma = 1, got "" with kernel.type = {k.type!r}, kernel.sigma = {k.sigma!r}'
            )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return tomli_w.dumps(_tomlable(self.to_dict()))


SECTIONS = {
    "problem": ProblemConfig,
    "kernel": KernelConfig,
    "features": FeaturesConfig,
    "expansion": ExpansionConfig,
    "solver": SolverConfig,
    "backend": BackendConfig,
}


def _tomlable(d: dict) -> dict:
    return {k: (_tomlable(x) if isinstance(x, dict) else list(x) if isinstance(x, tuple) else x) for k, x in d.items()}


def _coerce(key: str, typ: Any, value: object) -> object:
    """Check ``value`` against the annotated type ``typ`` (no silent conversion except int -> float)."""
    if typ in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{key}: expected a number, got {_show(value)}")
        if not math.isfinite(float(value)):
            raise ValueError(f"{key}: expected a finite number, got {_show(value)}")
        return float(value)
    if typ in (int, "int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{key}: expected an integer, got {_show(value)}")
        return value
    if typ in (str, "str"):
        if not isinstance(value, str):
            raise ValueError(f"{key}: expected a string, got {_show(value)}")
        return value
    if typ in (bool, "bool"):
        if not isinstance(value, bool):
            raise ValueError(f"{key}: expected true or false, got {_show(value)}")
        return value
    if get_origin(typ) is tuple or (isinstance(typ, str) and typ.startswith("tuple")):
        if not isinstance(value, (list, tuple)) or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) for x in value
        ):
            raise ValueError(f"{key}: expected a list of numbers, got {_show(value)}")
        return tuple(float(x) for x in value)
    raise ValueError(f"{key}: unsupported type {typ!r}")


def _table_values(key: str, cls: type, data: object, base: dict) -> dict:
    """``base`` (a table's values, ``dataclasses.asdict`` form) updated by the type-checked values of ``data``, a
    parsed table; a sub-table updates its own values the same way, so keys not given keep ``base``'s. Unknown
    keys are refused listing the known ones, and keys that moved name where they went."""
    if not isinstance(data, dict):
        raise ValueError(f"{key}: expected a table of keys ([{key}] in TOML), got {_show(data)}")
    known = {f.name: f for f in fields(cls)}
    for name in data:
        if name not in known:
            if isinstance(name, str) and f"{key}.{name}" in MOVED:
                raise ValueError(
                    f"{key}.{name}: moved to {MOVED[f'{key}.{name}']} (each primal solver and outer loop has its "
                    "own table)"
                )
            raise ValueError(f"{key}.{_name(name)}: unknown key (expected one of {', '.join(known)})")
    out = dict(base)
    for name, val in data.items():
        sub = _table(known[name])
        dotted = f"{key}.{name}"
        out[name] = _table_values(dotted, sub, val, base[name]) if sub else _coerce(dotted, known[name].type, val)
    return out


def _construct(cls: type, values: dict) -> object:
    """``cls`` from its values, its sub-tables first (each validated on construction)."""
    kw = {}
    for f in fields(cls):
        sub = _table(f)
        kw[f.name] = _construct(sub, values[f.name]) if sub else values[f.name]
    return cls(**kw)


def _name(key: object) -> str:
    """A key for a message: as written when it is a plain word, else quoted."""
    return key if isinstance(key, str) and re.fullmatch(r"[A-Za-z0-9_.-]{1,60}", key) else _show(key, 60)


def from_dict(data: dict, base: RunConfig | None = None) -> RunConfig:
    """Build a config from a nested dict (a parsed TOML file); keys not given keep ``base``'s values.

    Every key is checked for its type first, then the whole config is built at once, so that fields that
    depend on each other (e.g. ``problem.dynamics`` and the length of ``problem.target``) may change together.
    """
    base = base or RunConfig()
    if not isinstance(data, dict):
        raise ValueError(f"config: expected a table of sections, got {_show(data)}")
    name = base.name
    values = {key: dataclasses.asdict(getattr(base, key)) for key in SECTIONS}
    for key, val in data.items():
        if key == "name":
            name = _coerce("name", str, val)
        elif key == "preset":
            if not isinstance(val, str):
                raise ValueError(f"preset: expected a preset name (a string), got {_show(val)}")
        elif key in SECTIONS:
            values[key] = _table_values(key, SECTIONS[key], val, values[key])
        else:
            raise ValueError(f"{_name(key)}: unknown key (expected one of preset, name, {', '.join(SECTIONS)})")
    sections = {key: _construct(cls, values[key]) for key, cls in SECTIONS.items()}
    return RunConfig(name=name, **sections)


def load_toml(path: str | Path, presets: dict[str, RunConfig]) -> RunConfig:
    """Read a TOML config; an optional top-level ``preset = "NAME"`` picks the base it overrides.

    Nothing in the file is evaluated: it is parsed as TOML data and checked key by key.
    """
    return _from_data(_read_toml(Path(path)), presets)


# Settings whose default changed after runs were written with the previous one: a run's stored config.toml that
# has the table but not the key was written before the change, and its run goes on with the value it ran with.
EARLIER_DEFAULTS: dict[tuple[str, str], dict[str, object]] = {("solver", "lbfgs"): {"search": "parallel"}}


def load_run_config(path: str | Path, presets: dict[str, RunConfig]) -> RunConfig:
    """A run directory's own ``config.toml`` (``mfcx solve --resume``, ``mfcx reuse``): as :func:`load_toml`, but a
    key of :data:`EARLIER_DEFAULTS` missing from its table takes the value of the release that wrote the file, so
    that a checkpoint resumes with the settings it was written with."""
    data = _read_toml(Path(path))
    for (section, table), earlier in EARLIER_DEFAULTS.items():
        stored = data.get(section, {}).get(table) if isinstance(data.get(section), dict) else None
        if isinstance(stored, dict):
            data[section][table] = {**earlier, **stored}
    return _from_data(data, presets)


def _read_toml(path: Path) -> dict:
    try:
        if not path.exists():
            raise ValueError(f"{path}: no such config file")
        if not path.is_file():
            raise ValueError(f"{path}: not a config file (a directory or a special file)")
        if path.stat().st_size > MAX_CONFIG_BYTES:
            raise ValueError(f"{path}: config file larger than {MAX_CONFIG_BYTES} bytes, refused")
        with path.open("rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ValueError(f"{path}: config file larger than {MAX_CONFIG_BYTES} bytes, refused")
        data = tomllib.loads(raw.decode("utf-8"))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config file ({exc.strerror or type(exc).__name__})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not valid TOML (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({_one_line(exc)})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid TOML (nested too deeply)") from None
    return data


def _from_data(data: dict, presets: dict[str, RunConfig]) -> RunConfig:
    base_name = data.get("preset", None)
    if base_name is None:
        base = RunConfig()
    elif not isinstance(base_name, str) or base_name not in presets:
        raise ValueError(f"preset: unknown preset {_show(base_name)} (expected one of {', '.join(presets)})")
    else:
        base = presets[base_name]
    return from_dict(data, base)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:200]


def parse_value(text: str) -> object:
    """Parse the value of ``--set key=value`` as one TOML value, falling back to a bare string."""
    if "\n" in text or "\r" in text:
        return text
    try:
        parsed = tomllib.loads(f"v = {text}")
    except (tomllib.TOMLDecodeError, RecursionError):
        return text
    return parsed["v"] if set(parsed) == {"v"} else text


def apply_overrides(cfg: RunConfig, items: list[str]) -> RunConfig:
    """Apply ``section.key=value``, ``section.table.key=value`` (``solver.lbfgs.iterations=3``) or ``name=value``
    overrides, all at once (the last of a repeated key wins)."""
    data: dict[str, object] = {}
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"--set: expected key=value, got {_show(item)}")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if key == "name":
            data["name"] = parse_value(text.strip())
            continue
        if len(parts) not in (2, 3) or parts[0] not in SECTIONS:
            raise ValueError(
                f"--set {_name(key)}: unknown key (expected name, section.key or section.table.key with section one "
                f"of {', '.join(SECTIONS)})"
            )
        table = data
        for part in parts[:-1]:  # a later key of a table replaces an earlier value that is not one
            if not isinstance(table.get(part), dict):
                table[part] = {}
            table = table[part]
        table[parts[-1]] = parse_value(text.strip())
    return from_dict(data, cfg) if data else cfg


def config_keys() -> list[tuple[str, str]]:
    """Every key a config may set, dotted (a table's keys under its table: ``solver.lbfgs.iterations``), with its
    help: ``mfcx presets --keys``."""
    out: list[tuple[str, str]] = []

    def walk(prefix: str, cls: type) -> None:
        docs = field_help(cls)
        for f in fields(cls):
            sub = _table(f)
            if sub:
                walk(f"{prefix}.{f.name}", sub)
            else:
                out.append((f"{prefix}.{f.name}", docs.get(f.name, "")))

    for section, cls in SECTIONS.items():
        walk(section, cls)
    return out


def field_help(cls: type) -> dict[str, str]:
    """Each field's comment in this file, used for ``mfcx presets --keys``: the one after the field on its line,
    else the block of comment lines just above it."""
    import inspect

    names = {f.name for f in fields(cls)}
    out: dict[str, str] = {}
    above: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        s = line.strip()
        if s.startswith("#"):
            above.append(s.lstrip("#").strip())
            continue
        name = s.split(":", 1)[0].strip() if ":" in s else ""
        if name in names:
            inline = s.split("#", 1)[1].strip() if "#" in s else ""
            out[name] = inline or " ".join(above)
        above = []
    return out
