"""Typed, immutable run configurations, their TOML form and ``--set key=value`` overrides.

A :class:`RunConfig` has four sections, ``problem``, ``kernel``, ``features`` and ``solver``; each field has
a docstring-style comment and is validated on construction, so an invalid value is refused before any work
starts, with the dotted key, the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, get_origin

import tomli_w

from . import _validate as v

DYNAMICS = ("double-integrator", "quadrotor")
OBSTACLES = ("none", "paper", "offset", "smooth")
KERNEL_TYPES = ("gaussian", "imq")
FEATURE_TYPES = ("neural", "rff")
PRECISIONS = ("float32", "float64")
LINE_SEARCH_STEPS: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05, 0.01)  # multiples of the quasi-Newton step


def _choice(key: str, value: object, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ValueError(f"{key}: expected one of {', '.join(options)}, got {value!r}")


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

    def __post_init__(self) -> None:
        _choice("problem.dynamics", self.dynamics, DYNAMICS)
        _choice("problem.scheme", self.scheme, ("euler", "rk4"))
        _choice("problem.obstacles", self.obstacles, OBSTACLES)
        v.positive("problem.mass", self.mass)
        v.nonnegative("problem.gravity", self.gravity)
        v.positive("problem.T", self.T)
        v.positive_int("problem.n", self.n)
        v.nonnegative("problem.alpha2", self.alpha2)
        v.nonnegative("problem.alpha3", self.alpha3)
        v.positive("problem.sharpness", self.sharpness)
        v.positive("problem.cov", self.cov)
        v.positive_int("problem.agents", self.agents)
        v.positive_int("problem.seed", self.seed, minimum=0)
        d = self.state_dim
        v.finite_vector("problem.x_mean", self.x_mean, d)
        v.finite_vector("problem.target", self.target, d)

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
        v.nonnegative("kernel.alpha1", self.alpha1)
        v.positive("kernel.sigma", self.sigma)
        v.positive("kernel.c", self.c)
        v.positive("kernel.beta", self.beta)


@dataclass(frozen=True)
class FeaturesConfig:
    type: str = "neural"  # "neural" (fitted network) or "rff" (random Fourier features, Gaussian kernel only)
    file: str = ""  # weights file of neural features; "" = the shipped weights for the Gaussian kernel
    r: int = 50  # number of random Fourier features
    centred: bool = True  # centre the features on the straight path from the start mean to the target
    seed: int = 0  # seed of the random Fourier features

    def __post_init__(self) -> None:
        _choice("features.type", self.type, FEATURE_TYPES)
        v.positive_int("features.r", self.r, minimum=2)
        v.positive_int("features.seed", self.seed, minimum=0)
        if self.type == "rff" and self.r % 2:
            raise ValueError(f"features.r: expected an even number for random Fourier features, got {self.r}")


@dataclass(frozen=True)
class SolverConfig:
    iterations: int = 20  # L-BFGS iterations per dual update
    memory: int = 10  # L-BFGS memory
    steps: tuple[float, ...] = LINE_SEARCH_STEPS  # candidate step lengths tried at once by the line search
    gd_iterations: int = 0  # gradient-descent iterations after L-BFGS, per dual update
    gd_learning_rate: float = 1e-2  # initial step of the gradient-descent line search
    gamma: float = 10.0  # dual proximal parameter (h_a = h gamma; 10 gives h_a = 0.2 at h = 0.02)
    tol: float = 0.5  # tolerance of the three stopping criteria
    max_outer: int = 200  # maximum number of dual updates
    chunk: int = 256  # agents per device per vmapped batch
    precision: str = "float32"  # "float32" or "float64"

    def __post_init__(self) -> None:
        v.positive_int("solver.iterations", self.iterations, minimum=0)
        v.positive_int("solver.memory", self.memory)
        if not self.steps or any(x <= 0 for x in v.finite_vector("solver.steps", self.steps)):
            raise ValueError(
                f"solver.steps: expected a non-empty list of positive step lengths, got {list(self.steps)}"
            )
        v.positive_int("solver.gd_iterations", self.gd_iterations, minimum=0)
        v.positive("solver.gd_learning_rate", self.gd_learning_rate)
        v.positive("solver.gamma", self.gamma)
        v.positive("solver.tol", self.tol)
        v.positive_int("solver.max_outer", self.max_outer)
        v.positive_int("solver.chunk", self.chunk)
        _choice("solver.precision", self.precision, PRECISIONS)
        if self.iterations + self.gd_iterations == 0:
            raise ValueError(
                "solver.iterations: expected at least one primal iteration (iterations + gd_iterations >= 1)"
            )


@dataclass(frozen=True)
class RunConfig:
    name: str = "quadrotor"
    problem: ProblemConfig = field(default_factory=ProblemConfig)
    kernel: KernelConfig = field(default_factory=KernelConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        return tomli_w.dumps(_tomlable(self.to_dict()))


SECTIONS = {"problem": ProblemConfig, "kernel": KernelConfig, "features": FeaturesConfig, "solver": SolverConfig}


def _tomlable(d: dict) -> dict:
    return {k: (_tomlable(x) if isinstance(x, dict) else list(x) if isinstance(x, tuple) else x) for k, x in d.items()}


def _coerce(key: str, typ: Any, value: object) -> object:
    """Check ``value`` against the annotated type ``typ`` (no silent conversion except int -> float)."""
    if typ in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if typ in (int, "int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{key}: expected an integer, got {value!r}")
        return value
    if typ in (str, "str"):
        if not isinstance(value, str):
            raise ValueError(f"{key}: expected a string, got {value!r}")
        return value
    if typ in (bool, "bool"):
        if not isinstance(value, bool):
            raise ValueError(f"{key}: expected true or false, got {value!r}")
        return value
    if get_origin(typ) is tuple or (isinstance(typ, str) and typ.startswith("tuple")):
        if not isinstance(value, (list, tuple)) or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) for x in value
        ):
            raise ValueError(f"{key}: expected a list of numbers, got {value!r}")
        return tuple(float(x) for x in value)
    raise ValueError(f"{key}: unsupported type {typ!r}")


def _section(key: str, cls: type, data: object) -> object:
    if not isinstance(data, dict):
        raise ValueError(f"{key}: expected a table, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    for name in data:
        if name not in known:
            raise ValueError(f"{key}.{name}: unknown key (expected one of {', '.join(known)})")
    kwargs = {name: _coerce(f"{key}.{name}", known[name].type, val) for name, val in data.items()}
    return cls(**kwargs)


def from_dict(data: dict, base: RunConfig | None = None) -> RunConfig:
    """Build a config from a nested dict (a parsed TOML file); keys not given keep ``base``'s values."""
    base = base or RunConfig()
    if not isinstance(data, dict):
        raise ValueError("config: expected a table")
    out = base
    for name, val in data.items():
        if name == "name":
            out = replace(out, name=_coerce("name", str, val))
        elif name == "preset":
            continue
        elif name in SECTIONS:
            merged = dataclasses.asdict(getattr(out, name)) | (val if isinstance(val, dict) else {"": val})
            out = replace(out, **{name: _section(name, SECTIONS[name], merged)})
        else:
            raise ValueError(f"{name}: unknown key (expected one of preset, name, {', '.join(SECTIONS)})")
    return out


def load_toml(path: str | Path, presets: dict[str, RunConfig]) -> RunConfig:
    """Read a TOML config; an optional top-level ``preset = "NAME"`` picks the base it overrides."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    base_name = data.get("preset", None)
    if base_name is None:
        base = RunConfig()
    elif base_name not in presets:
        raise ValueError(f"preset: unknown preset {base_name!r} (expected one of {', '.join(presets)})")
    else:
        base = presets[base_name]
    return from_dict(data, base)


def parse_value(text: str) -> object:
    """Parse the value of ``--set key=value`` as a TOML value, falling back to a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(cfg: RunConfig, items: list[str]) -> RunConfig:
    """Apply ``section.key=value`` overrides."""
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set: expected key=value, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if len(parts) != 2 or parts[0] not in SECTIONS:
            raise ValueError(
                f"--set {key}: unknown key (expected section.key with section one of {', '.join(SECTIONS)})"
            )
        cfg = from_dict({parts[0]: {parts[1]: parse_value(text.strip())}}, cfg)
    return cfg


def field_help(cls: type) -> dict[str, str]:
    """The comment after each field in this file, used for ``mfcx presets --keys``."""
    import inspect

    src = inspect.getsource(cls).splitlines()
    out = {}
    for line in src:
        s = line.strip()
        if ":" in s and "#" in s and not s.startswith(("#", "def", "class", "@")):
            name = s.split(":", 1)[0].strip()
            out[name] = s.split("#", 1)[1].strip()
    return out
