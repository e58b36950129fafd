"""Run directories: everything needed to trace, reproduce and reuse a solve.

A run directory holds ``config.toml`` (the resolved config), ``meta.json`` (package and dependency versions,
device, seed, command, problem fingerprint), ``summary.json``, ``history.csv``, ``solution.npz`` (initial
states, controls, trajectories, a) and ``dual.npz`` (a, K_r and the feature map's own arrays, with the problem
fingerprint), so that ``a`` can be reused on any machine without the original weights file.
Checkpointed runs (``mfcx solve``, ``mfcx reuse``: :func:`mfcx._pipeline.solve_in_dir`) write into the directory as
they go, every file atomically, with ``summary.json`` last, so a directory without it is a run in progress or a
killed one (resume it from its ``checkpoint.npz``). Other runs (:class:`RunWriter`: coupled, kernel fits) are
written into a temporary sibling folder and renamed into place at the end: a crash leaves nothing half-written
under the final name.
"""

from __future__ import annotations

import csv
import io
import platform
import shutil
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import jax
import numpy as np

from . import _io
from ._features import FeatureMap, KernelExpansion, NeuralFeatures, RandomFourierFeatures
from ._hermite import HermiteFeatures
from ._kernels import Kernel, kernel_from_description
from ._nystrom import NystromFeatures
from ._problem import Problem
from ._warm import FittedStart
from .primal._precondition import Preconditioner

DUAL_FORMAT = "mfcx.dual"
START_FORMAT = "mfcx.start"
PRECONDITION_FORMAT = "mfcx.precondition"
SOLUTION_FORMAT = "mfcx.solution"
RUN_MARKERS = ("summary.json", "config.toml", "dual.npz")


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("mfcx", "jax", "jaxlib", "optax", "equinox", "numpy", "tomli-w", "rich", "matplotlib", "plotly"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def device_info() -> dict:
    devs = jax.devices()
    return {"platform": devs[0].platform, "count": len(devs), "kind": devs[0].device_kind}


def check_out_dir(out: Path, force: bool) -> None:
    """Refuse an output folder that already holds a run, unless ``force``."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any((out / m).exists() for m in RUN_MARKERS) and not force:
        raise ValueError(f"--out {out}: already holds a run (use --force to replace it)")
    if out.is_dir() and not force and any(out.iterdir()):
        raise ValueError(f"--out {out}: directory is not empty (use --force to replace it)")


class RunWriter:
    """Collects a run's files in a temporary folder; :meth:`commit` moves it to ``out`` atomically."""

    def __init__(self, out: Path, force: bool = False):
        self.out = Path(out)
        check_out_dir(self.out, force)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(dir=self.out.parent, prefix=f".{self.out.name}.tmp-"))

    def path(self, name: str) -> Path:
        p = self.tmp / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def json(self, name: str, data: object) -> None:
        _io.write_json(self.path(name), data)

    def text(self, name: str, text: str) -> None:
        self.path(name).write_text(text)

    def commit(self) -> Path:
        if self.out.exists():
            shutil.rmtree(self.out)
        self.tmp.rename(self.out)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def history_csv(history: list[dict]) -> str:
    if not history:
        return ""
    buf = io.StringIO()
    keys = list(history[0])
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow(row)
    return buf.getvalue()


def feature_arrays(features: FeatureMap) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and metadata that rebuild a feature map (neural or random Fourier)."""
    if isinstance(features, NeuralFeatures):
        arrays = {k: np.asarray(getattr(features, k), dtype=np.float64) for k in ("w1", "b1", "w2", "b2")}
        meta = {
            "type": "neural",
            "scale": features.scale,
            "activation": features.activation,
            "lower": list(features.lower),
            "upper": list(features.upper),
        }
        return arrays, meta
    if isinstance(features, RandomFourierFeatures):
        return {"omega": np.asarray(features.omega, dtype=np.float64)}, {"type": "rff", "alpha": features.alpha}
    if isinstance(features, NystromFeatures):
        arrays = {"landmarks": np.asarray(features.landmarks, np.float64), "W": np.asarray(features.W, np.float64)}
        return arrays, {"type": "nystrom", "per_step": features.stepwise, "kernel": features.kernel.describe()}
    if isinstance(features, HermiteFeatures):
        arrays = {
            "centre": np.asarray(features.centre, np.float64),
            "scale": np.asarray(features.scale, np.float64),
            "index": np.asarray(features.index, np.int64),
        }
        return arrays, {"type": "hermite", "per_step": features.stepwise, "kernel": features.kernel.describe()}
    raise ValueError(
        f"features: a {type(features).__name__} cannot be stored in a run directory "
        "(nystrom, neural, rff or hermite only)"
    )


def expansion_arrays(expansion: KernelExpansion) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays (``features.*``, ``K_r`` and, when centred, ``centers``) and metadata that rebuild an expansion."""
    arrays, fmeta = feature_arrays(expansion.features)
    arrays = {f"features.{k}": v for k, v in arrays.items()}
    arrays["K_r"] = np.asarray(expansion.K_r, dtype=np.float64)
    if expansion.centers is not None:
        arrays["centers"] = np.asarray(expansion.centers, dtype=np.float64)
    return arrays, fmeta


FEATURE_SCHEMAS: dict[str, dict] = {
    "neural": {
        "features.w1": (("hidden", "dim"), "f"),
        "features.b1": (("hidden",), "f"),
        "features.w2": (("r", "hidden"), "f"),
        "features.b2": (("r",), "f"),
    },
    "rff": {"features.omega": (("half_r", "dim"), "f")},
    "nystrom": {"features.landmarks": (("landmarks", "dim"), "f"), "features.W": (("r", "landmarks"), "f")},
    "nystrom-steps": {
        "features.landmarks": (("n", "landmarks", "dim"), "f"),
        "features.W": (("n", "r", "landmarks"), "f"),
    },
    "hermite": {
        "features.centre": (("dim",), "f"),
        "features.scale": (("dim",), "f"),
        "features.index": (("r", "dim"), "i"),
    },
    "hermite-steps": {
        "features.centre": (("n", "dim"), "f"),
        "features.scale": (("n", "dim"), "f"),
        "features.index": (("n", "r", "dim"), "i"),
    },
}


def expansion_schema(path: Path) -> dict:
    """The entries an expansion's file must hold, by the feature type its entries show (``centers`` optional)."""
    names = _io.entry_names(path)
    kind = (
        "neural"
        if "features.w1" in names
        else "nystrom"
        if "features.landmarks" in names
        else "hermite"
        if "features.index" in names
        else "rff"
    )
    if kind in ("nystrom", "hermite") and _io.read_meta(path).get("features", {}).get("per_step"):
        kind = f"{kind}-steps"
    schema = dict(FEATURE_SCHEMAS[kind]) | {"K_r": (("r", "r"), "f")}
    if "centers" in names:
        schema["centers"] = ((None, "dim"), "f")
    return schema


def build_feature_map(path: Path, arrays: dict[str, np.ndarray], fmeta: object, kernel: Kernel | None) -> FeatureMap:
    """The feature map of a file's ``features.*`` entries and metadata (``kernel``: the run's, for Nystrom)."""
    import jax.numpy as jnp

    if not isinstance(fmeta, dict) or fmeta.get("type") not in ("nystrom", "neural", "rff", "hermite"):
        raise ValueError(f"{path}: features: expected type 'nystrom', 'neural', 'rff' or 'hermite'")
    try:
        if fmeta["type"] == "neural":
            return NeuralFeatures(
                *(jnp.asarray(arrays[f"features.{k}"]) for k in ("w1", "b1", "w2", "b2")),
                scale=float(fmeta["scale"]),
                activation=str(fmeta["activation"]),
                lower=tuple(float(x) for x in fmeta.get("lower", ())),
                upper=tuple(float(x) for x in fmeta.get("upper", ())),
            )
        if fmeta["type"] in ("nystrom", "hermite"):
            if kernel is None:  # the built-in kernel it records (a custom kernel must be given)
                kernel = kernel_from_description(fmeta.get("kernel"))
            if fmeta.get("kernel") != kernel.describe():
                what = "landmarks were placed" if fmeta["type"] == "nystrom" else "eigenfunctions are"
                raise ValueError(f"the {what} for the kernel {fmeta.get('kernel')}, not {kernel.describe()}")
            if fmeta["type"] == "hermite":
                return HermiteFeatures(
                    arrays["features.centre"], arrays["features.scale"], arrays["features.index"], kernel
                )
            return NystromFeatures(jnp.asarray(arrays["features.landmarks"]), jnp.asarray(arrays["features.W"]), kernel)
        return RandomFourierFeatures(omega=jnp.asarray(arrays["features.omega"]), alpha=float(fmeta["alpha"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: features: invalid metadata ({exc})") from None


def save_dual(path: Path, problem: Problem, a: np.ndarray) -> None:
    """Write ``a`` with the feature map and the problem fingerprint."""
    arrays, fmeta = expansion_arrays(problem.expansion)
    arrays["a"] = np.asarray(a, dtype=np.float64)
    meta = {
        "format": DUAL_FORMAT,
        "version": 1,
        "fingerprint": problem.fingerprint(),
        "identity_complete": not problem.identity_gaps(),
        "n": problem.n,
        "r": problem.r,
        "features": fmeta,
        "centers_stored": True,  # "centers" is there exactly when the expansion is centred
    }
    _io.write_npz(path, arrays, meta)


def check_same_problem(path: Path, fingerprint: str, problem: Problem) -> None:
    """Refuse (one line) a stored result whose problem fingerprint is not ``problem``'s."""
    if problem.fingerprint() != fingerprint:
        raise ValueError(
            f"{path}: a was computed for another problem (fingerprint {fingerprint[:12]}, "
            f"this problem gives {problem.fingerprint()[:12]})"
        )


def _check_fingerprint(path: Path, meta: dict) -> None:
    fp = meta.get("fingerprint")
    if not isinstance(fp, str) or len(fp) != 64 or any(ch not in "0123456789abcdef" for ch in fp):
        raise ValueError(f"{path}: no problem fingerprint (expected 64 hex digits, got {str(fp)[:70]!r})")


def read_dual(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The checked arrays and metadata of ``dual.npz`` (numpy only: usable before JAX is configured)."""
    schema: dict = {"a": (("n", "r"), "f")} | expansion_schema(path)
    if "centers" in schema:
        schema["centers"] = (("n", "dim"), "f")
    arrays, meta = _io.read_npz(path, DUAL_FORMAT, schema)
    if meta.get("n") != arrays["a"].shape[0] or meta.get("r") != arrays["a"].shape[1]:
        raise ValueError(
            f"{path}: a: shape {arrays['a'].shape} disagrees with the recorded n={meta.get('n')}, r={meta.get('r')}"
        )
    _check_fingerprint(path, meta)
    return arrays, meta


def load_dual(
    path: Path, problem: Problem | None = None, *, kernel: Kernel | None = None
) -> tuple[np.ndarray, FeatureMap, np.ndarray, dict]:
    """Read ``dual.npz``: (a, feature map, K_r, metadata), every entry checked; ``metadata["centers"]`` is the
    expansion's stored reference path (n, dim), or None when the file has none (then the config's is used).

    With ``problem``, the ``a`` must be that problem's: its identity must be established (see
    :meth:`mfcx.Problem.require_identity`) and its fingerprint equal the file's, else one ValueError line.
    ``kernel`` (the run's) is needed to rebuild Nystrom features (``problem``'s is taken when given).
    """
    if problem is not None:
        problem.require_identity(f"reuse the a of {path}")
        kernel = problem.kernel if kernel is None else kernel
    arrays, meta = read_dual(path)
    if problem is not None:
        if meta.get("identity_complete") is False:
            raise ValueError(
                f"{path}: cannot reuse this a: the problem it was computed for had no established identity "
                "(a callable without identity=...), so it cannot be matched to this one"
            )
        check_same_problem(path, meta["fingerprint"], problem)
    features = build_feature_map(path, arrays, meta.get("features", {}), kernel)
    if features.r != arrays["a"].shape[1]:
        raise ValueError(
            f"{path}: a: expected {features.r} columns (the number of features), got {arrays['a'].shape[1]}"
        )
    return arrays["a"], features, arrays["K_r"], meta | {"centers": arrays.get("centers")}


def save_solution(
    path: Path, problem: Problem, x0: np.ndarray, theta: np.ndarray, states: np.ndarray, a: np.ndarray
) -> None:
    arrays = {"x0": x0, "theta": theta, "states": states, "a": a}
    _io.write_npz(
        path,
        {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()},
        {"format": SOLUTION_FORMAT, "version": 1, "fingerprint": problem.fingerprint()},
    )


def load_solution(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    schema = {
        "x0": (("N", "d"), "f"),
        "theta": (("N", "n", "q"), "f"),
        "states": (("N", "n1", "d"), "f"),
        "a": (("n", "r"), "f"),
    }
    arrays, meta = _io.read_npz(path, SOLUTION_FORMAT, schema)
    sizes = meta["sizes"]
    if sizes["n1"] != sizes["n"] + 1 or arrays["a"].shape[0] != sizes["n"]:
        raise ValueError(
            f"{path}: states: expected n + 1 = {sizes['n'] + 1} time points for {sizes['n']} steps, got {sizes['n1']}"
        )
    _check_fingerprint(path, meta)
    return arrays, meta


def save_start(path: Path, start: FittedStart) -> None:
    """A reuse's warm start (:class:`mfcx.FittedStart`), so that the reuse directory alone suffices to resume it."""
    _io.write_npz(path, start.arrays(), {"format": START_FORMAT, "version": 1} | start.describe())


def load_start(path: Path) -> FittedStart:
    schema = {"mean": (("d",), "f"), "scale": (("d",), "f"), "coef": (("d1", "nq"), "f")}
    arrays, meta = _io.read_npz(path, START_FORMAT, schema)
    try:
        return FittedStart.from_arrays(arrays, meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a warm start of mfcx ({exc})") from None


def save_preconditioner(path: Path, precondition: Preconditioner) -> None:
    """A reuse's L-BFGS preconditioner (:class:`mfcx.Preconditioner`), so that a resume or a later shard uses the
    same matrix."""
    meta = {"format": PRECONDITION_FORMAT, "version": 1, "agents": precondition.agents, "floor": precondition.floor}
    _io.write_npz(path, {"matrix": precondition.matrix}, meta | {"clipped": precondition.clipped})


def load_preconditioner(path: Path) -> Preconditioner:
    arrays, meta = _io.read_npz(path, PRECONDITION_FORMAT, {"matrix": (("dim", "dim"), "f")})
    try:
        return Preconditioner(
            arrays["matrix"], agents=int(meta["agents"]), floor=float(meta["floor"]), clipped=int(meta["clipped"])
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not an L-BFGS preconditioner of mfcx ({exc})") from None


def start_from_run(run: Path) -> FittedStart | None:
    """The warm start fitted to a run's solved agents (its ``solution.npz``); None when it has none."""
    path = run / "solution.npz"
    if not path.is_file():
        return None
    arrays, _ = load_solution(path)
    return FittedStart.fit(arrays["x0"], arrays["theta"])


def run_meta(problem: Problem | None, seed: int | None, command: list[str] | None) -> dict:
    """``meta.json``: versions, device, seed, command, problem fingerprint (None for results of no one problem)."""
    return {
        "versions": versions(),
        "device": device_info(),
        "seed": seed,
        "command": command if command is not None else sys.argv,
        "fingerprint": None if problem is None else problem.fingerprint(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "x64": bool(jax.config.jax_enable_x64),
    }


EXPANSION_FORMAT = "mfcx.refined-expansion"


def save_refined(
    path: Path,
    problem: Problem,
    theta0: np.ndarray,
    a0: np.ndarray,
    refinements: list[dict],
    stages: list[dict],
) -> None:
    """A refined expansion and the start of the stage that uses it (controls, mapped ``a``), with the refinements
    and the finished stages' records: what a resume of a refined solve needs (``expansion.npz``)."""
    arrays, fmeta = expansion_arrays(problem.expansion)
    arrays |= {"theta0": np.asarray(theta0, np.float64), "a0": np.asarray(a0, np.float64)}
    meta = {
        "format": EXPANSION_FORMAT,
        "version": 1,
        "fingerprint": problem.fingerprint(),
        "features": fmeta,
        "refinements": refinements,
        "stages": stages,
    }
    _io.write_npz(path, arrays, meta)


def load_refined(path: Path, base: Problem) -> tuple[Problem, np.ndarray, np.ndarray, list[dict], list[dict]]:
    """Read ``expansion.npz`` for ``base`` (the config's problem): (the refined problem, theta0, a0, refinements,
    finished stages), its fingerprint checked against the problem it rebuilds."""
    from dataclasses import replace

    schema = expansion_schema(path) | {"theta0": (("agents", "n", "q"), "f"), "a0": (("n", "r"), "f")}
    if "centers" in schema:
        schema["centers"] = (("n", "dim"), "f")
    arrays, meta = _io.read_npz(path, EXPANSION_FORMAT, schema)
    features = build_feature_map(path, arrays, meta.get("features", {}), base.kernel)
    expansion = KernelExpansion(features, arrays["K_r"], arrays.get("centers"))
    problem = replace(base, expansion=expansion)
    _check_fingerprint(path, meta)
    check_same_problem(path, meta["fingerprint"], problem)
    refinements, stages = meta.get("refinements"), meta.get("stages")
    if not isinstance(refinements, list) or not isinstance(stages, list):
        raise ValueError(f"{path}: expected the lists 'refinements' and 'stages' in its metadata")
    return problem, arrays["theta0"], arrays["a0"], refinements, stages
