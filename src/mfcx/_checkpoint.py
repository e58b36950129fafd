"""Checkpoints of the primal-dual loop: everything needed to continue a solve exactly where it stopped.

A checkpoint (a :class:`Snapshot` on disk) holds the loop state after ``iteration`` completed outer iterations:
the controls ``theta``, the prices ``a`` the next iteration sees, the leaves of the primal solver's state (for
L-BFGS the agents' curvature memory; agent axis first) and of the outer loop's state, whatever solver and loop
they are (their shapes are checked against templates from ``jax.eval_shape``), the initial states ``x0`` (drawn
once from the seed: the only randomness of a solve), the history so far, and the fingerprints of the problem
and of the solver settings. Resuming from it
feeds the same arrays to the same compiled step, so the iterates that follow are the ones an uninterrupted run
computes (bit for bit on the same machine).

Files are written atomically (:func:`mfcx._io.write_npz`: temporary file, fsync, rename): a kill at any
instant leaves the previous checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _io
from . import _validate as v

CHECKPOINT_FORMAT = "mfcx.checkpoint"
CHECKPOINT_VERSION = 3  # 2: generic primal and outer state leaves; 3: the best iterate (and the start controls)


Leaves = tuple[tuple[tuple[int, ...], str], ...]  # (shape, dtype kind) of each leaf of a state pytree


@dataclass(frozen=True)
class Template:
    """The expected leaves of a snapshot's states: per agent (primal) and global (outer)."""

    primal: Leaves
    outer: Leaves
    start: bool = False  # the snapshot holds the controls the solve started from (an outer loop that restarts)


@dataclass(frozen=True)
class Snapshot:
    """The primal-dual loop after ``iteration`` outer iterations (numpy arrays, agent axis first)."""

    iteration: int
    theta: np.ndarray  # (N, n, q)
    a: np.ndarray  # (n, r): the prices the next iteration sees
    primal: tuple[np.ndarray, ...]  # leaves of the primal solver's state, each (N, ...)
    outer: tuple[np.ndarray, ...]  # leaves of the outer loop's state
    x0: np.ndarray  # (N, d)
    history: list[dict] = field(default_factory=list)
    start: np.ndarray | None = None  # (N, n, q) the controls the solve started from, for a loop that restarts
    best_iteration: int = 0  # the iterate with the lowest J_r so far (0: none yet)
    best_theta: np.ndarray | None = None  # (N, n, q) its controls
    best_a: np.ndarray | None = None  # (n, r) the prices they answered


def settings_fingerprint(solver_description: dict) -> str:
    """A hash of the settings that determine the iterates (solver type, budgets, gamma, tol, chunking)."""
    text = json.dumps(solver_description, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def save(path: str | Path, state: Snapshot, *, problem_fingerprint: str, settings: str) -> None:
    """Write ``state`` to ``path`` atomically."""
    arrays = {
        "theta": np.asarray(state.theta),
        "a": np.asarray(state.a),
        "x0": np.asarray(state.x0),
    }
    if state.start is not None:
        arrays["start"] = np.asarray(state.start)
    if state.best_iteration:
        arrays["best.theta"] = np.asarray(state.best_theta)
        arrays["best.a"] = np.asarray(state.best_a)
    for part in ("primal", "outer"):
        for i, leaf in enumerate(getattr(state, part)):
            arrays[f"{part}.{i}"] = np.asarray(leaf)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "iteration": int(state.iteration),
        "fingerprint": problem_fingerprint,
        "settings": settings,
        "history": state.history,
        "best_iteration": int(state.best_iteration),
    }
    _io.write_npz(path, arrays, meta)


def load(path: str | Path, *, problem_fingerprint: str, settings: str, template: Template) -> Snapshot:
    """Read a checkpoint, refusing one written for another problem or other solver settings.

    Args:
        template: the expected leaves of the primal state (per agent) and the outer state
            (:meth:`mfcx.PrimalDual.snapshot_template`); every entry is checked against it.
    """
    path = Path(path)
    schema: dict = {
        "theta": (("N", "n", "q"), "f"),
        "a": (("n", "r"), "f"),
        "x0": (("N", "d"), "f"),
    }
    if template.start:
        schema["start"] = (("N", "n", "q"), "f")
    schema["best.theta"] = (("N", "n", "q"), "f")  # every checkpoint is written after at least one iterate
    schema["best.a"] = (("n", "r"), "f")
    for i, (shape, kind) in enumerate(template.primal):
        schema[f"primal.{i}"] = (("N", *shape), kind)
    for i, (shape, kind) in enumerate(template.outer):
        schema[f"outer.{i}"] = (shape, kind)
    arrays, meta = _io.read_npz(path, CHECKPOINT_FORMAT, schema, versions=(CHECKPOINT_VERSION,))
    if meta.get("fingerprint") != problem_fingerprint:
        raise ValueError(
            f"{path}: checkpoint of another problem (fingerprint {str(meta.get('fingerprint'))[:12]}, "
            f"this config gives {problem_fingerprint[:12]})"
        )
    if meta.get("settings") != settings:
        raise ValueError(f"{path}: checkpoint written with other solver settings; resume with the run's own config")
    iteration = meta.get("iteration")
    if not isinstance(iteration, int) or isinstance(iteration, bool) or iteration < 0:
        raise ValueError(f"{path}: iteration: expected a non-negative integer, got {iteration!r}")
    history = meta.get("history")
    if not isinstance(history, list) or len(history) != iteration or not all(isinstance(h, dict) for h in history):
        raise ValueError(f"{path}: history: expected {iteration} records")
    best = meta.get("best_iteration")
    if not isinstance(best, int) or isinstance(best, bool) or not 1 <= best <= iteration:
        raise ValueError(f"{path}: best_iteration: expected an integer from 1 to {iteration}, got {best!r}")
    return Snapshot(
        iteration=iteration,
        theta=arrays["theta"],
        a=arrays["a"],
        primal=tuple(arrays[f"primal.{i}"] for i in range(len(template.primal))),
        outer=tuple(arrays[f"outer.{i}"] for i in range(len(template.outer))),
        x0=arrays["x0"],
        history=history,
        start=arrays.get("start"),
        best_iteration=best,
        best_theta=arrays["best.theta"],
        best_a=arrays["best.a"],
    )


@dataclass(frozen=True)
class Checkpointer:
    """Where and how often a solve writes its checkpoint.

    Attributes:
        path: the checkpoint file (replaced atomically each time).
        every: write after every ``every``-th outer iteration (and always when the solve stops early).
        problem_fingerprint, settings: recorded in the file and checked on resume.
        on_write: called with the iteration after each write (progress and logs).
    """

    path: Path
    every: int = 5
    problem_fingerprint: str = ""
    settings: str = ""
    on_write: Callable[[int], None] | None = None
    identity_gaps: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        v.positive_int("checkpoint_every", self.every)

    @classmethod
    def for_solve(cls, path: str | Path, problem, solver, every: int = 5, on_write=None) -> Checkpointer:
        """The checkpointer of ``solver.solve(problem, ...)`` (a :class:`mfcx.PrimalDual`): fingerprints filled in."""
        return cls(
            Path(path),
            every=every,
            problem_fingerprint=problem.fingerprint(),
            settings=settings_fingerprint(solver.settings()),
            on_write=on_write,
            identity_gaps=tuple(problem.identity_gaps()),
        )

    def due(self, iteration: int) -> bool:
        return iteration % self.every == 0

    def write(self, state: Snapshot) -> None:
        save(self.path, state, problem_fingerprint=self.problem_fingerprint, settings=self.settings)
        if self.on_write is not None:
            self.on_write(state.iteration)

    def load(self, template: Template) -> Snapshot:
        if self.identity_gaps:  # the fingerprint could not tell this problem from another: no blind resume
            raise ValueError(
                f"{self.path}: cannot resume: the problem's identity cannot be established ({self.identity_gaps[0]}); "
                'name the callable with identity="..."'
            )
        return load(self.path, problem_fingerprint=self.problem_fingerprint, settings=self.settings, template=template)
