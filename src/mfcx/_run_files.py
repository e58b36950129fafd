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
from ._features import FeatureMap, NeuralFeatures, RandomFourierFeatures
from ._problem import Problem

DUAL_FORMAT = "mfcx.dual"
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
    raise ValueError(f"features: a {type(features).__name__} cannot be stored in a run directory (neural or rff only)")


def save_dual(path: Path, problem: Problem, a: np.ndarray) -> None:
    """Write ``a`` with the feature map and the problem fingerprint."""
    arrays, fmeta = feature_arrays(problem.expansion.features)
    arrays = {f"features.{k}": v for k, v in arrays.items()}
    arrays["a"] = np.asarray(a, dtype=np.float64)
    arrays["K_r"] = np.asarray(problem.expansion.K_r, dtype=np.float64)
    meta = {
        "format": DUAL_FORMAT,
        "version": 1,
        "fingerprint": problem.fingerprint(),
        "identity_complete": not problem.identity_gaps(),
        "n": problem.n,
        "r": problem.r,
        "features": fmeta,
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
    schema: dict = {"a": (("n", "r"), "f"), "K_r": (("r", "r"), "f")}
    if "features.w1" in _io.entry_names(path):
        schema |= {
            "features.w1": (("hidden", "dim"), "f"),
            "features.b1": (("hidden",), "f"),
            "features.w2": (("r", "hidden"), "f"),
            "features.b2": (("r",), "f"),
        }
    else:
        schema |= {"features.omega": (("half_r", "dim"), "f")}
    arrays, meta = _io.read_npz(path, DUAL_FORMAT, schema)
    if meta.get("n") != arrays["a"].shape[0] or meta.get("r") != arrays["a"].shape[1]:
        raise ValueError(
            f"{path}: a: shape {arrays['a'].shape} disagrees with the recorded n={meta.get('n')}, r={meta.get('r')}"
        )
    _check_fingerprint(path, meta)
    return arrays, meta


def load_dual(path: Path, problem: Problem | None = None) -> tuple[np.ndarray, FeatureMap, np.ndarray, dict]:
    """Read ``dual.npz``: (a, feature map, K_r, metadata), every entry checked.

    With ``problem``, the ``a`` must be that problem's: its identity must be established (see
    :meth:`mfcx.Problem.require_identity`) and its fingerprint equal the file's, else one ValueError line.
    """
    import jax.numpy as jnp

    if problem is not None:
        problem.require_identity(f"reuse the a of {path}")
    arrays, meta = read_dual(path)
    if problem is not None:
        if meta.get("identity_complete") is False:
            raise ValueError(
                f"{path}: cannot reuse this a: the problem it was computed for had no established identity "
                "(a callable without identity=...), so it cannot be matched to this one"
            )
        check_same_problem(path, meta["fingerprint"], problem)
    fmeta = meta.get("features", {})
    if not isinstance(fmeta, dict) or fmeta.get("type") not in ("neural", "rff"):
        raise ValueError(f"{path}: features: expected type 'neural' or 'rff'")
    try:
        if fmeta["type"] == "neural":
            features: FeatureMap = NeuralFeatures(
                *(jnp.asarray(arrays[f"features.{k}"]) for k in ("w1", "b1", "w2", "b2")),
                scale=float(fmeta["scale"]),
                activation=str(fmeta["activation"]),
                lower=tuple(float(x) for x in fmeta.get("lower", ())),
                upper=tuple(float(x) for x in fmeta.get("upper", ())),
            )
        else:
            features = RandomFourierFeatures(omega=jnp.asarray(arrays["features.omega"]), alpha=float(fmeta["alpha"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: features: invalid metadata ({exc})") from None
    if features.r != arrays["a"].shape[1]:
        raise ValueError(
            f"{path}: a: expected {features.r} columns (the number of features), got {arrays['a'].shape[1]}"
        )
    return arrays["a"], features, arrays["K_r"], meta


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
