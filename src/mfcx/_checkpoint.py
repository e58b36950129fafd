"""Checkpoints of the primal-dual loop: everything needed to continue a solve exactly where it stopped.

A checkpoint (a :class:`Snapshot` on disk) holds the loop state after ``iteration`` completed outer iterations:
the controls ``theta``, the prices ``a`` the next iteration sees, the leaves of the primal solver's state (for
L-BFGS the agents' curvature memory; agent axis first) and of the outer loop's state, whatever solver and loop
they are (their shapes are checked against templates from ``jax.eval_shape``), a digest of the initial states
``x0`` (drawn once from the seed, the only randomness of a solve: a resume draws them again and must find the
same), the history so far, and the fingerprints of the problem and of the solver settings. Resuming from it
feeds the same arrays to the same compiled step, so the iterates that follow are the ones an uninterrupted run
computes (bit for bit on the same machine).

Per shard. The per-agent arrays (controls, primal state, start and best controls) are not in the checkpoint
file itself but in one file per shard of agents, ``NAME.shards/itIIIIII-SSSS.npz``, each holding a contiguous
range of agents; the checkpoint file ``NAME.npz`` is the index: the global state (prices, outer state, history)
and, per shard, its file, its agent range and the SHA-256 of its bytes. Whoever holds a shard writes it (on the
Ray backend, the worker that holds it: no process gathers the swarm to checkpoint it; on a cluster the folder
must be on storage every worker can write to).

Files are written atomically (:func:`mfcx._io.write_npz`: temporary file, fsync, rename), the shards first and
the index last: a kill at any instant leaves the previous index with the shard files it names, or the new one
with its own; shard files that no index names any more are deleted after the index is replaced.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import _io
from . import _validate as v

CHECKPOINT_FORMAT = "mfcx.checkpoint"
SHARD_FORMAT = "mfcx.checkpoint-shard"
# 2: generic primal and outer state leaves; 3: the best iterate (and the start controls); 4: per-shard files
CHECKPOINT_VERSION = 4
SHARD_VERSION = 1


Leaves = tuple[tuple[tuple[int, ...], str], ...]  # (shape, dtype kind) of each leaf of a state pytree
# writes the per-agent arrays of a snapshot as shard files: (folder, file-name prefix) -> the index entries
AgentWriter = Callable[[Path, str], list[dict]]


@dataclass(frozen=True)
class Template:
    """The expected leaves of a snapshot's states: per agent (primal) and global (outer)."""

    primal: Leaves
    outer: Leaves
    start: bool = False  # the snapshot holds the controls the solve started from (an outer loop that restarts)


@dataclass(frozen=True)
class Snapshot:
    """The primal-dual loop after ``iteration`` outer iterations (numpy arrays, agent axis first).

    A snapshot that a solve hands to its checkpointer may leave the per-agent fields None and give
    ``write_agents`` instead: its backend then writes them, shard by shard, where they live. A snapshot read
    back (:func:`load`) has them all, joined in agent order.
    """

    iteration: int
    theta: np.ndarray | None  # (N, n, q)
    a: np.ndarray  # (n, r): the prices the next iteration sees
    primal: tuple[np.ndarray, ...]  # leaves of the primal solver's state, each (N, ...)
    outer: tuple[np.ndarray, ...]  # leaves of the outer loop's state
    x0_digest: str  # :func:`states_digest` of the initial states (N, d)
    history: list[dict] = field(default_factory=list)
    start: np.ndarray | None = None  # (N, n, q) the controls the solve started from, for a loop that restarts
    best_iteration: int = 0  # the iterate with the lowest J_r so far (0: none yet)
    best_theta: np.ndarray | None = None  # (N, n, q) its controls
    best_a: np.ndarray | None = None  # (n, r) the prices they answered
    n_agents: int = 0  # N (0: from theta)
    write_agents: AgentWriter | None = None  # the backend's writer of the per-agent arrays (None: from the fields)
    gather_agents: Callable[[], dict[str, np.ndarray]] | None = None  # ... and its gatherer (for :meth:`materialised`)

    def materialised(self) -> Snapshot:
        """This snapshot with its per-agent arrays on the host (gathered from the backend if it left them there)."""
        if self.theta is not None or self.gather_agents is None:
            return self
        arrays = self.gather_agents()
        primal = tuple(arrays[f"primal.{i}"] for i in range(sum(k.startswith("primal.") for k in arrays)))
        return replace(
            self,
            theta=arrays["theta"],
            primal=primal,
            start=arrays.get("start"),
            best_theta=arrays.get("best.theta"),
            write_agents=None,
            gather_agents=None,
        )

    def agent_arrays(self) -> dict[str, np.ndarray]:
        """The per-agent arrays by their names in the shard files."""
        out = {"theta": self.theta} | {f"primal.{i}": leaf for i, leaf in enumerate(self.primal)}
        if self.start is not None:
            out["start"] = self.start
        if self.best_iteration and self.best_theta is not None:
            out["best.theta"] = self.best_theta
        return {k: np.asarray(x) for k, x in out.items()}

    def matches(self, x0: np.ndarray) -> bool:
        """Whether ``x0`` are the initial states this snapshot was taken with."""
        return states_digest(x0) == self.x0_digest


def states_digest(x0: np.ndarray) -> str:
    """SHA-256 of initial states (as float64, C order, with their shape): what a checkpoint records of them."""
    x = np.ascontiguousarray(np.asarray(x0, dtype=np.float64))
    return hashlib.sha256(repr(x.shape).encode() + x.tobytes()).hexdigest()


def settings_fingerprint(solver_description: dict) -> str:
    """A hash of the settings that determine the iterates (solver type, budgets, gamma, tol, chunking)."""
    text = json.dumps(solver_description, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def shard_folder(path: str | Path) -> Path:
    """The folder of the shard files of the checkpoint ``path`` (``ck.npz`` -> ``ck.shards``)."""
    path = Path(path)
    return path.with_name(path.stem + ".shards")


def write_shard(folder: Path, name: str, arrays: Mapping[str, np.ndarray], agents: tuple[int, int]) -> dict:
    """Write one shard file (agents ``agents[0]`` to ``agents[1] - 1``) atomically; returns its index entry.

    Called by whoever holds the shard (a Ray worker on the backend's nodes, or the driver)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rows = agents[1] - agents[0]
    for key, x in arrays.items():
        if np.shape(x)[:1] != (rows,):
            raise ValueError(f"{key}: expected {rows} rows (agents {agents[0]}..{agents[1] - 1}), got {np.shape(x)}")
    _io.write_npz(
        folder / name, arrays, {"format": SHARD_FORMAT, "version": SHARD_VERSION, "agents": [int(a) for a in agents]}
    )
    digest = _io.file_digest(folder / name)
    return {"file": name, "agents": [int(agents[0]), int(agents[1])], "sha256": digest}


def read_shard_file(folder: Path, entry: dict, schema: dict | None = None, where: object = None) -> dict:
    """The arrays of a shard file that :func:`write_shard` wrote, checked against its index entry (``entry``: the
    file, its agents, its SHA-256 and, when ``schema`` is not given, ``"arrays"``: each entry's shape and dtype
    kind). ``where``: what the errors name as the file's owner (a checkpoint's path)."""
    file = Path(folder) / entry["file"]
    if schema is None:
        schema = {k: (tuple(shape), kind) for k, (shape, kind) in entry["arrays"].items()}
    if not file.is_file():
        raise ValueError(f"{where or folder}: shard file {file} is missing")
    if _io.file_digest(file) != entry.get("sha256"):
        raise ValueError(f"{file}: not the shard this checkpoint wrote (its SHA-256 differs from the index's)")
    arrays, meta = _io.read_npz(file, SHARD_FORMAT, schema, versions=(SHARD_VERSION,))
    if meta.get("agents") != entry["agents"]:
        raise ValueError(f"{file}: agents: expected {entry['agents']}, got {meta.get('agents')!r}")
    return arrays


def _host_writer(state: Snapshot, ranges: list[tuple[int, int]]) -> AgentWriter:
    """The writer of a snapshot whose per-agent arrays are on the host: one shard per agent range."""

    def write(folder: Path, prefix: str) -> list[dict]:
        arrays = state.agent_arrays()
        return [
            write_shard(folder, f"{prefix}-{i:04d}.npz", {k: x[a:b] for k, x in arrays.items()}, (a, b))
            for i, (a, b) in enumerate(ranges)
        ]

    return write


HOST_SHARD_AGENTS = 65_536  # agents per shard file when the host writes them (an API snapshot of numpy arrays)


def save(path: str | Path, state: Snapshot, *, problem_fingerprint: str, settings: str) -> None:
    """Write ``state`` to ``path`` (the index) and its shard folder, atomically (see the module docstring)."""
    path = Path(path)
    n_agents = state.n_agents or int(np.shape(state.theta)[0])
    writer = state.write_agents
    if writer is None:
        edges = [*range(0, n_agents, HOST_SHARD_AGENTS), n_agents]
        writer = _host_writer(state, list(itertools.pairwise(edges)))
    folder = shard_folder(path)
    entries = sorted(writer(folder, f"it{state.iteration:06d}"), key=lambda e: e["agents"][0])
    _check_cover(path, entries, n_agents)
    arrays = {"a": np.asarray(state.a)}
    if state.best_iteration:
        arrays["best.a"] = np.asarray(state.best_a)
    for i, leaf in enumerate(state.outer):
        arrays[f"outer.{i}"] = np.asarray(leaf)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "iteration": int(state.iteration),
        "fingerprint": problem_fingerprint,
        "settings": settings,
        "history": state.history,
        "best_iteration": int(state.best_iteration),
        "n_agents": n_agents,
        "x0_sha256": state.x0_digest,
        "shard_folder": folder.name,
        "shards": entries,
    }
    _io.write_npz(path, arrays, meta)
    named = {e["file"] for e in entries}
    for old in folder.glob("it*.npz"):  # the previous checkpoint's shards: no index names them now
        if old.name not in named:
            old.unlink(missing_ok=True)


def copy(src: str | Path, dst: str | Path) -> None:
    """Copy the checkpoint ``src`` (its index and shard files) to ``dst`` and ``dst``'s own shard folder: a
    checkpoint kept aside while the solve goes on replacing ``src``."""
    src, dst = Path(src), Path(dst)
    meta = _io.read_meta(src)
    folder = meta.get("shard_folder")
    if meta.get("format") != CHECKPOINT_FORMAT or not isinstance(folder, str) or not _FOLDER_NAME.fullmatch(folder):
        raise ValueError(f"{src}: not a checkpoint of this version (no shard folder named)")
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k != _io.META_KEY}
    target = shard_folder(dst)
    target.mkdir(parents=True, exist_ok=True)
    for entry in meta.get("shards", []):
        shutil.copyfile(src.parent / folder / entry["file"], target / entry["file"])
    _io.write_npz(dst, arrays, meta | {"shard_folder": target.name})


def remove(path: str | Path) -> None:
    """Delete a checkpoint: its index first (a kill in between leaves shard files that no index names, which
    the next write deletes), then its shard folder."""
    path = Path(path)
    path.unlink(missing_ok=True)
    folder = shard_folder(path)
    if folder.is_dir():
        for f in folder.iterdir():
            if f.is_file() and not f.is_symlink():
                f.unlink(missing_ok=True)
        try:
            folder.rmdir()
        except OSError:  # something else was put there: left alone
            pass


def _check_cover(path: Path, entries: list[dict], n_agents: int) -> None:
    """The shards' agent ranges, in order, must tile 0..N-1 exactly."""
    at = 0
    for e in entries:
        agents = e.get("agents") if isinstance(e, dict) else None
        if (
            not isinstance(agents, list)
            or len(agents) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in agents)
            or agents[0] != at
            or agents[1] <= at
        ):
            raise ValueError(f"{path}: shards: expected contiguous agent ranges from {at}, got {agents!r}")
        if not isinstance(e.get("file"), str) or not _SHARD_NAME.fullmatch(e["file"]):
            raise ValueError(f"{path}: shards: expected a shard file name itNNNNNN-SSSS.npz, got {e.get('file')!r}")
        at = agents[1]
    if at != n_agents:
        raise ValueError(f"{path}: shards: they cover agents 0..{at - 1}, expected 0..{n_agents - 1}")


def load(path: str | Path, *, problem_fingerprint: str, settings: str, template: Template) -> Snapshot:
    """Read a checkpoint and its shard files, refusing one written for another problem or other solver settings.

    Args:
        template: the expected leaves of the primal state (per agent) and the outer state
            (:meth:`mfcx.PrimalDual.snapshot_template`); every entry is checked against it, and every shard
            file against its digest in the index (a shard of another checkpoint, or a damaged one, is refused).
    """
    path = Path(path)
    schema: dict = {"a": (("n", "r"), "f"), "best.a": (("n", "r"), "f")}  # written after at least one iterate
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
    n_agents = meta.get("n_agents")
    if not isinstance(n_agents, int) or isinstance(n_agents, bool) or n_agents < 1:
        raise ValueError(f"{path}: n_agents: expected a positive integer, got {n_agents!r}")
    if not isinstance(meta.get("x0_sha256"), str):
        raise ValueError(f"{path}: x0_sha256: expected the digest of the initial states")
    entries = meta.get("shards")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: shards: expected a list of shard files")
    _check_cover(path, entries, n_agents)
    folder = meta.get("shard_folder")
    if not isinstance(folder, str) or not _FOLDER_NAME.fullmatch(folder):
        raise ValueError(f"{path}: shard_folder: expected a folder name NAME.shards beside it, got {folder!r}")
    parts = [_read_shard(path, path.parent / folder, e, template) for e in entries]
    joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return Snapshot(
        iteration=iteration,
        theta=joined["theta"],
        a=arrays["a"],
        primal=tuple(joined[f"primal.{i}"] for i in range(len(template.primal))),
        outer=tuple(arrays[f"outer.{i}"] for i in range(len(template.outer))),
        x0_digest=meta["x0_sha256"],
        history=history,
        start=joined.get("start"),
        best_iteration=best,
        best_theta=joined["best.theta"],
        best_a=arrays["best.a"],
        n_agents=n_agents,
    )


_SHARD_NAME = re.compile(r"it\d{6}-\d{4}\.npz")
_FOLDER_NAME = re.compile(r"[\w.-]+\.shards")


def _read_shard(path: Path, folder: Path, entry: dict, template: Template) -> dict[str, np.ndarray]:
    """One shard file of the checkpoint ``path``, checked against its index entry and the template."""
    rows = entry["agents"][1] - entry["agents"][0]
    schema: dict = {"theta": ((rows, "n", "q"), "f"), "best.theta": ((rows, "n", "q"), "f")}
    if template.start:
        schema["start"] = ((rows, "n", "q"), "f")
    for i, (shape, kind) in enumerate(template.primal):
        schema[f"primal.{i}"] = ((rows, *shape), kind)
    return read_shard_file(folder, entry, schema, where=path)


@dataclass(frozen=True)
class Checkpointer:
    """Where and how often a solve writes its checkpoint.

    Attributes:
        path: the checkpoint file (replaced atomically each time).
        every: write after every ``every``-th outer iteration (and always when the solve stops early).
        problem_fingerprint, settings: recorded in the file and checked on resume.
        on_write: called with the iteration after each write (progress and logs).
        min_seconds: an ``every``-th iteration writes only once at least this many seconds (of ``clock``) have
            passed since the checkpointer was made or last wrote (0: always). A stop, and the budget's last
            iteration, write regardless. A streamed reuse's shards use it: their checkpoint is the solver state
            of every agent (32 KB a quadrotor; writing it took 7 % of a 25,000-agent shard that ends sooner).
        clock: the time source of ``min_seconds`` (monotonic seconds).
    """

    path: Path
    every: int = 5
    problem_fingerprint: str = ""
    settings: str = ""
    on_write: Callable[[int], None] | None = None
    identity_gaps: tuple[str, ...] = ()
    min_seconds: float = 0.0
    clock: Callable[[], float] = time.monotonic
    _last_write: list[float] = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v.positive_int("checkpoint_every", self.every)
        v.nonnegative("checkpoint_seconds", self.min_seconds)
        self._last_write.append(self.clock())

    @classmethod
    def for_solve(
        cls, path: str | Path, problem, solver, every: int = 5, on_write=None, min_seconds: float = 0.0
    ) -> Checkpointer:
        """The checkpointer of ``solver.solve(problem, ...)`` (a :class:`mfcx.PrimalDual`): fingerprints filled in."""
        return cls(
            Path(path),
            every=every,
            problem_fingerprint=problem.fingerprint(),
            settings=settings_fingerprint(solver.settings()),
            on_write=on_write,
            identity_gaps=tuple(problem.identity_gaps()),
            min_seconds=min_seconds,
        )

    def due(self, iteration: int) -> bool:
        return iteration % self.every == 0 and self.clock() - self._last_write[0] >= self.min_seconds

    def write(self, state: Snapshot) -> None:
        save(self.path, state, problem_fingerprint=self.problem_fingerprint, settings=self.settings)
        self._last_write[0] = self.clock()
        if self.on_write is not None:
            self.on_write(state.iteration)

    def load(self, template: Template) -> Snapshot:
        if self.identity_gaps:  # the fingerprint could not tell this problem from another: no blind resume
            raise ValueError(
                f"{self.path}: cannot resume: the problem's identity cannot be established ({self.identity_gaps[0]}); "
                'name the callable with identity="..."'
            )
        return load(self.path, problem_fingerprint=self.problem_fingerprint, settings=self.settings, template=template)
