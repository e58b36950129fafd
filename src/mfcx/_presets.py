"""The benchmark problems of PROBLEMS.md as named presets, and building a :class:`Problem` from a config."""

from __future__ import annotations

from dataclasses import replace
from importlib import resources
from pathlib import Path

import jax
import numpy as np

from . import _io
from ._config import (
    OUTERS,
    PRIMALS,
    BackendConfig,
    FeaturesConfig,
    KernelConfig,
    LBFGSConfig,
    ProblemConfig,
    RunConfig,
    SolverConfig,
)
from ._costs import ControlEnergy, Obstacles, QuadraticTerminal, ZeroStateCost, paper_obstacles
from ._dynamics import DoubleIntegrator, Quadrotor
from ._features import FeatureMap, KernelExpansion, NeuralFeatures, RandomFourierFeatures
from ._grid import TimeGrid
from ._hermite import fit_hermite
from ._initial import GaussianInitial, GivenStates, InitialDistribution
from ._kernels import GaussianKernel, InverseMultiquadricKernel, Kernel
from ._nystrom import fit_nystrom
from ._primal_dual import PrimalDual
from ._problem import Problem
from .backends import Backend, LocalBackend

FROM_CONFIG = object()  # build_problem's centres: the config's (the reference path when features.centred)
PRIOR_POINTS = 2000  # initial states the Nystrom prior places its landmarks on
SHIPPED_WEIGHTS = {True: "gaussian-centred.npz", False: "gaussian-workspace.npz"}

PRESETS: dict[str, RunConfig] = {
    "quadrotor": RunConfig(
        name="quadrotor",
        problem=ProblemConfig(),
        kernel=KernelConfig(alpha1=5e4),
        features=FeaturesConfig(),
        solver=SolverConfig(lbfgs=LBFGSConfig(iterations=20)),
    ),
    "double-integrator": RunConfig(
        name="double-integrator",
        problem=ProblemConfig(
            dynamics="double-integrator",
            alpha2=1e7,
            alpha3=1e4,
            obstacles="paper",
            x_mean=(0.0, -0.5, 0.0, 0.0, 0.0, 0.0),
            target=(0.0, 0.0, 7.0, 0.0, 0.0, 0.0),
        ),
        kernel=KernelConfig(alpha1=2e5),
        features=FeaturesConfig(),
        # iLQR: the paper's L-BFGS budget (the [solver.lbfgs] table kept, `solver.primal = "lbfgs"`) took 1.3-5x
        # as long per dual update and ended further from the criteria at 10 and 1,000 agents (README, "Presets")
        solver=SolverConfig(primal="ilqr", lbfgs=LBFGSConfig(iterations=250, gd_iterations=750)),
    ),
}

PRESET_NOTES = {
    "quadrotor": "quadrotor (d=12, q=4, m=1, g=9.81), alpha1=5e4, alpha2=0, alpha3=2e3, 20 L-BFGS its per dual step",
    "double-integrator": "double integrator (d=6, q=3), alpha1=2e5, alpha2=1e7 (two box-gated Gaussian obstacles), alpha3=1e4, iLQR (5 its per dual step; the paper's 250 L-BFGS + 750 GD its: --set solver.primal=lbfgs)",
}


def preset(name: str) -> RunConfig:
    """The named preset's config (``ValueError`` naming the presets when unknown)."""
    if name not in PRESETS:
        raise ValueError(f"preset: unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
    return PRESETS[name]


def shipped_weights_path(centred: bool = False) -> Path:
    """The shipped Gaussian (sigma = 1) weights: fitted on [-3.5, 3.5]^3 for centred features, else on the workspace."""
    return Path(str(resources.files("mfcx") / "weights" / SHIPPED_WEIGHTS[centred]))


def reference_path(cfg: RunConfig) -> np.ndarray:
    """Centres ``m_1 .. m_n``: the straight line from the start mean's position to the target's, uniform in time."""
    p0 = np.asarray(cfg.problem.x_mean[:3])
    p1 = np.asarray(cfg.problem.target[:3])
    s = np.arange(1, cfg.problem.n + 1) / cfg.problem.n
    return p0 + s[:, None] * (p1 - p0)


def build_kernel(cfg: KernelConfig) -> Kernel:
    if cfg.type == "gaussian":
        return GaussianKernel(alpha=cfg.alpha1, sigma=cfg.sigma)
    return InverseMultiquadricKernel(alpha=cfg.alpha1, c=cfg.c, beta=cfg.beta)


def build_features(cfg: FeaturesConfig, kernel: Kernel) -> FeatureMap:
    scale = float(np.sqrt(kernel.weight))
    if cfg.type == "rff":
        if not isinstance(kernel, GaussianKernel):
            raise ValueError(
                'features.type: random Fourier features are implemented for the Gaussian kernel only (use "neural")'
            )
        return RandomFourierFeatures.sample(
            jax.random.PRNGKey(cfg.seed), cfg.r, alpha=kernel.alpha, sigma=kernel.sigma, dim=kernel.dim
        )
    if cfg.file:
        return NeuralFeatures.load(cfg.file, scale=scale)
    if not (isinstance(kernel, GaussianKernel) and kernel.sigma == 1.0):
        raise ValueError(
            "features.file: the shipped weights fit the Gaussian kernel with sigma = 1; fit features for this kernel with "
            '`mfcx fit-kernel` and pass the file, or use features.type = "rff"'
        )
    return NeuralFeatures.load(shipped_weights_path(cfg.centred), scale=scale)


def build_initial(p: ProblemConfig) -> InitialDistribution:
    """rho_0 of a config: the Gaussian (x_mean, cov), or the states of ``problem.x0_file`` (first ``agents``)."""
    if not p.x0_file:
        return GaussianInitial(p.x_mean, p.cov)
    states = _io.read_states(p.x0_file, p.state_dim, "problem.x0_file")
    if p.agents > states.shape[0]:
        raise ValueError(
            f"problem.agents: expected at most {states.shape[0]} (the initial states in {p.x0_file}), got {p.agents}"
        )
    return GivenStates(states)


def prior_points(initial: InitialDistribution, position_dim: int, spread: float, seed: int) -> np.ndarray:
    """Where the swarm is expected before any solve, relative to its path: the initial cloud's positions (up to
    :data:`PRIOR_POINTS` of them, drawn with ``seed``) about their mean, scaled by ``spread``."""
    if isinstance(initial, GivenStates):
        states = initial.states[:PRIOR_POINTS]
    else:
        states = initial.sample(PRIOR_POINTS, seed)
    pos = np.asarray(states, dtype=np.float64)[:, :position_dim]
    return spread * (pos - pos.mean(axis=0))


def build_problem(
    cfg: RunConfig, *, features: FeatureMap | None = None, K_r: object = None, centers: object = FROM_CONFIG
) -> Problem:
    """The :class:`Problem` a config describes (``features``/``K_r``/``centers``: stored ones, when reusing a run;
    ``centers`` None for none, :data:`FROM_CONFIG` (the default) for the config's reference path or none)."""
    p = cfg.problem
    dynamics = DoubleIntegrator() if p.dynamics == "double-integrator" else Quadrotor(mass=p.mass, gravity=p.gravity)
    kernel = build_kernel(cfg.kernel)
    initial = build_initial(p)
    if features is None and cfg.features.type in ("nystrom", "hermite"):
        f = cfg.features
        pts = prior_points(initial, dynamics.position_dim, f.spread, f.seed)
        if not f.centred or not kernel.translation_invariant:
            pts = pts + np.asarray(p.x_mean[: dynamics.position_dim])  # uncentred: the cloud where it starts
        if f.type == "hermite":  # the measure of the same scaled cloud (float32 values: as the Nystrom prior)
            features = fit_hermite(kernel, pts, f.r, float32_values=True)
        else:
            features = fit_nystrom(kernel, pts, min(f.r, pts.shape[0]), f.seed, float32_values=True)
    elif features is None:
        features = build_features(cfg.features, kernel)
    if centers is FROM_CONFIG:
        centers = reference_path(cfg) if cfg.features.centred else None
    state_cost = (
        ZeroStateCost()
        if p.obstacles == "none" or p.alpha2 == 0
        else Obstacles(alpha2=p.alpha2, obstacles=paper_obstacles(), variant=p.obstacles, sharpness=p.sharpness)
    )
    hover = None
    if p.dynamics == "quadrotor":
        hover = (p.mass * p.gravity, 0.0, 0.0, 0.0)
    return Problem(
        dynamics=dynamics,
        kernel=kernel,
        expansion=KernelExpansion(features, K_r, centers),
        terminal_cost=QuadraticTerminal(alpha3=p.alpha3, target=tuple(p.target)),
        initial=initial,
        grid=TimeGrid(T=p.T, n=p.n, scheme=p.scheme),
        running_cost=ControlEnergy(),
        state_cost=state_cost,
        initial_control=hover,
        name=cfg.name,
    )


def build_solver(cfg: SolverConfig, *, reuse: bool = False) -> PrimalDual:
    """The :class:`PrimalDual` solver a config describes: the primal solver and the outer loop it names
    (:data:`mfcx._config.PRIMALS`, :data:`mfcx._config.OUTERS`), each from its own table; the tables of the
    names not chosen play no part. ``reuse``: the stopping rule ``"auto"`` is that of a reuse (every agent's own
    gradient) instead of a solve's (the paper's averaged gradient), and the primal solver ``"auto"`` a reuse's
    (L-BFGS, then iLQR: ``switch``) instead of a solve's (the paper's L-BFGS).
    A reuse runs in blocks of ``reuse_chunk`` agents (its agents each stop on their own:
    :meth:`mfcx.PrimalDual.agents_primal`).
    """
    name = cfg.primal_name(reuse)
    primal = PRIMALS[name].build(getattr(cfg, name), cfg)
    outer = OUTERS[cfg.outer].build(cfg.outer_settings, cfg)
    stop = cfg.stop if cfg.stop != "auto" else ("agents" if reuse else "averaged")
    return PrimalDual(
        primal=primal,
        outer=outer,
        tol=cfg.tol,
        rtol=cfg.rtol,
        max_outer=cfg.max_outer,
        stall=cfg.stall,
        chunk=cfg.reuse_chunk if reuse else cfg.chunk,
        stop=stop,
        quantile=cfg.quantile,
        finish=cfg.finish,
    )


def build_backend(cfg: BackendConfig) -> Backend:
    """The backend a config's ``[backend]`` names: the local devices, or Ray actors (imported only then)."""
    if cfg.type == "local":
        return LocalBackend()
    from .backends._ray import RayBackend

    return RayBackend(workers=cfg.workers, address=cfg.address or None, cpus_per_worker=cfg.cpus_per_worker)


def with_agents(cfg: RunConfig, agents: int | None = None, seed: int | None = None) -> RunConfig:
    p = cfg.problem
    return replace(
        cfg, problem=replace(p, agents=p.agents if agents is None else agents, seed=p.seed if seed is None else seed)
    )
