"""A reuse streamed shard by shard: a swarm of any size, with memory bounded by the shard, not by N.

Given the prices ``a`` the agents are independent (paper §V-E), so a reuse of N agents is ``ceil(N / S)`` reuses
of S agents each, one after another: shard ``k`` (agents ``k S`` to ``min((k + 1) S, N) - 1``) is drawn, solved
to the agents' stopping rule (:class:`mfcx.PrimalDual` with :class:`mfcx.Reuse`, on whatever backend the solver
names: the local devices or Ray workers), measured, written to ``agents/shard-KKKKK.npz`` and dropped. What the
whole swarm's metrics need is summed shard by shard (:func:`shard_partials`): the mean features (and with them
the swarm's ``J_r``), the private costs, the distances to the target, the steps in obstacles, the agents above
the tolerance. Pairwise quantities (the minimum distance between two agents, the kernel's error) are measured on
a uniform random sample of the agents (``sample``, said so in the summary), whose rows also form the run's
``solution.npz`` for the figures and the viewer.

``agents/index.json`` lists the finished shards (file, agent range, SHA-256, partial sums, passes) and is
replaced atomically after each one: a run killed at any moment resumes at the first unfinished shard, losing at
most that shard's work. Shard ``k``'s initial states are drawn from rho_0 with their own seed
(``SeedSequence(seed).spawn``): the same N, seed and shard size give the same agents (another shard size draws
others); given states (``problem.x0_file``) are sliced instead.

Where the agents start from a map fitted to solved agents (:class:`mfcx.FittedStart`, the source run's), the shards
after the first start, by default, from the same kind of map fitted to the first shard's own solved agents
(``learn_start``): thousands of agents solved against this ``a`` by this solver, where the source run's are a
hundred solved by the primal-dual. A broadcast quantity like ``a`` (the agents stay independent given it), read
again from the first shard's file on a resume.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from . import _validate as v
from ._checkpoint import Checkpointer, Snapshot, settings_fingerprint
from ._checkpoint import remove as remove_checkpoint
from ._costs import Obstacles
from ._driver import RESULTS
from ._initial import GivenStates, InitialDistribution
from ._metrics import distance_to_target, swarm_metrics
from ._primal_dual import PrimalDual, Solution
from ._problem import Problem
from ._warm import FittedStart

AGENTS_DIR = "agents"
INDEX_FILE = "index.json"
CURRENT = "current.npz"  # the checkpoint of the shard in progress
SHARD_FORMAT = "mfcx.agents-shard"
INDEX_FORMAT = "mfcx.agents-index"
DEFAULT_SHARD_AGENTS = 25_000  # ~0.3 GB of solver state for the quadrotor in float32
DEFAULT_SAMPLE = 5_000  # agents kept for the pairwise metrics, the figures and the viewer
# a shard's checkpoint (every K passes) waits for this much of its work: it holds every agent's solver state
# (25,000 quadrotors: 800 MB, about 2.4 s to write and remove, 7 % of a shard), and a shard that ends sooner loses
# no more than this on a crash (the finished shards are in the index)
SHARD_CHECKPOINT_SECONDS = 60.0


@dataclass(frozen=True)
class StreamPlan:
    """N agents in shards of at most ``shard`` agents."""

    n_agents: int
    shard: int

    def __post_init__(self) -> None:
        v.positive_int("agents", self.n_agents)
        v.positive_int("reuse.shard_agents", self.shard)

    @property
    def shards(self) -> int:
        return -(-self.n_agents // self.shard)

    def range(self, k: int) -> tuple[int, int]:
        return k * self.shard, min((k + 1) * self.shard, self.n_agents)


def shard_states(initial: InitialDistribution, plan: StreamPlan, seed: int, k: int) -> np.ndarray:
    """Shard ``k``'s initial states: drawn with the shard's own seed, or rows of given states."""
    first, last = plan.range(k)
    if isinstance(initial, GivenStates):
        return initial.sample(last, seed)[first:]
    child = np.random.SeedSequence(seed).spawn(plan.shards)[k]
    return initial.sample(last - first, int(child.generate_state(1, np.uint64)[0]))


def sample_indices(n_agents: int, size: int, seed: int) -> np.ndarray:
    """The sorted indices of the uniform sample of ``min(size, N)`` agents kept for pairwise metrics and figures."""
    if size >= n_agents:
        return np.arange(n_agents)
    return np.sort(np.random.default_rng([seed, 7]).choice(n_agents, size, replace=False))


def _has_obstacles(problem: Problem) -> bool:
    """Whether a shard's steps inside obstacles are counted (the paper's obstacle cost with obstacles)."""
    return isinstance(problem.state_cost, Obstacles) and bool(problem.state_cost.obstacles)


def shard_partials(problem: Problem, sol: Solution) -> dict:
    """One shard's sums over its agents (JSON-able) at its solve's returned controls: the features' and private
    costs' sums from the solver's own reduction over agents (:attr:`Solution.totals`), the distances to the target
    and the steps inside obstacles from its trajectories."""
    if sol.totals is None:
        raise ValueError("shard_partials: the shard's solve ended without its sums (a numerical fault)")
    pdim = problem.dynamics.position_dim
    target = getattr(problem.terminal_cost, "target", None)
    states = np.asarray(sol.states)
    n = states.shape[0]
    tot = sol.totals
    out: dict = {
        "agents": n,
        "feats": np.asarray(tot["feats"], np.float64).tolist(),
        "private": float(tot["private"]),
        "nonfinite_agents": int(tot["nonfinite_agents"]),
    }
    if target is not None:
        dist = distance_to_target(states[:, -1, :pdim], target)
        out |= {"dist_sum": float(dist.sum()), "dist_max": float(dist.max()), "within_0_5": int((dist <= 0.5).sum())}
    if _has_obstacles(problem):
        inside = np.asarray(_inside(problem, jnp.asarray(states[:, 1:, :pdim])))
        out |= {"steps_in_obstacles": int(inside.sum()), "agents_in_obstacles": int(inside.any(axis=1).sum())}
    return out


@eqx.filter_jit
def _inside(problem: Problem, positions: jax.Array) -> jax.Array:
    """Whether each agent's position at each step lies inside an obstacle: (N, n) booleans."""
    return jax.vmap(jax.vmap(problem.state_cost.inside))(positions)


def combine_partials(problem: Problem, parts: list[dict]) -> dict:
    """The whole swarm's metrics from its shards' partial sums (in shard order)."""
    n_agents = sum(p["agents"] for p in parts)
    c = np.sum([np.asarray(p["feats"]) for p in parts], axis=0) / n_agents
    K_r = np.asarray(problem.expansion.K_r, np.float64)
    j_r = sum(p["private"] for p in parts) / n_agents + problem.grid.h * 0.5 * float(np.sum(c * (c @ K_r)))
    out: dict = {"agents": n_agents, "objective_Jr": j_r, "nonfinite_agents": sum(p["nonfinite_agents"] for p in parts)}
    if "dist_sum" in parts[0]:
        out |= {
            "mean_final_distance": sum(p["dist_sum"] for p in parts) / n_agents,
            "max_final_distance": max(p["dist_max"] for p in parts),
            "fraction_within_0_5": sum(p["within_0_5"] for p in parts) / n_agents,
        }
    if "steps_in_obstacles" in parts[0]:
        steps = sum(p["steps_in_obstacles"] for p in parts)
        out |= {
            "agent_steps_in_obstacles": steps,
            "fraction_agent_steps_in_obstacles": steps / (n_agents * problem.n),
            "agents_ever_in_obstacles": sum(p["agents_in_obstacles"] for p in parts),
        }
    return out


def stream_settings(
    problem: Problem,
    a: np.ndarray,
    solver: PrimalDual,
    plan: StreamPlan,
    seed: int,
    start: FittedStart | None = None,
    learn_start: bool = False,
) -> dict:
    """What determines a streamed reuse's shards (recorded in the index, checked on resume)."""
    a = np.ascontiguousarray(np.asarray(a, np.float64))
    warm = {} if start is None else {"start_sha256": start.digest()}
    if learn_start:  # only with a start to learn from (stream_reuse)
        warm["start_learned_from_shard"] = 0
    return warm | {
        "problem": problem.fingerprint(),
        "solver": settings_fingerprint(solver.settings()),
        "a_sha256": hashlib.sha256(a.tobytes()).hexdigest(),
        "agents": plan.n_agents,
        "shard_agents": plan.shard,
        "seed": seed,
    }


def read_index(folder: Path, settings: dict) -> list[dict]:
    """The finished shards of a streamed reuse in ``folder`` (none when it has no index yet), each checked."""
    path = folder / INDEX_FILE
    if not path.is_file():
        return []
    try:
        index = json.loads(path.read_text())
    except ValueError:
        raise ValueError(f"{path}: not a shard index (unreadable JSON)") from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT or index.get("version") != 1:
        raise ValueError(f"{path}: expected format {INDEX_FORMAT!r} version 1")
    if index.get("settings") != settings:
        raise ValueError(f"{path}: shards of another reuse (problem, a, solver, agents, shard size or seed differ)")
    shards = index.get("shards")
    if not isinstance(shards, list):
        raise ValueError(f"{path}: shards: expected a list")
    for k, entry in enumerate(shards):
        if not isinstance(entry, dict) or entry.get("file") != f"shard-{k:05d}.npz":
            raise ValueError(f"{path}: shards[{k}]: expected the entry of shard-{k:05d}.npz")
        file = folder / entry["file"]
        if not file.is_file() or _io.file_digest(file) != entry.get("sha256"):
            raise ValueError(f"{file}: missing, or not the file the index names (SHA-256 differs)")
    return shards


def read_shard(folder: Path, entry: dict, dims: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """A shard file's arrays (x0, theta, states), checked against its index entry."""
    d, n, q = dims
    rows = entry["agents"][1] - entry["agents"][0]
    schema = {"x0": ((rows, d), "f"), "theta": ((rows, n, q), "f"), "states": ((rows, n + 1, d), "f")}
    arrays, _ = _io.read_npz(folder / entry["file"], SHARD_FORMAT, schema)
    return arrays


def _shard_resume(ck: Checkpointer, solver: PrimalDual, problem: Problem, x0: np.ndarray) -> Snapshot | None:
    """The checkpoint of the shard in progress when it is this shard's (its initial states), else None."""
    if not ck.path.is_file():
        return None
    state = ck.load(solver.snapshot_template(problem))
    if not state.matches(x0):  # a shard that was finished and indexed after its checkpoint was last written
        remove_checkpoint(ck.path)
        return None
    return state


def stream_reuse(
    problem: Problem,
    a: np.ndarray,
    solver: PrimalDual,
    initial: InitialDistribution,
    n_agents: int,
    seed: int,
    out: Path,
    *,
    shard_agents: int = DEFAULT_SHARD_AGENTS,
    sample: int = DEFAULT_SAMPLE,
    on_shard: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    callback: Callable[[dict], None] | None = None,
    checkpoint_every: int = 5,
    checkpoint_seconds: float = SHARD_CHECKPOINT_SECONDS,
    start: FittedStart | None = None,
    learn_start: bool = True,
) -> tuple[Solution | None, dict]:
    """Reuse ``a`` for ``n_agents`` agents shard by shard into ``out/agents/`` (resuming at the first unfinished
    shard); returns the sample's :class:`Solution` and the whole swarm's summary entries (None and a summary that
    says ``"interrupted"`` when it was stopped before its first shard was done).

    ``on_shard`` gets each finished shard's index entry; ``should_stop`` is polled after every pass and between
    shards (True: stop there, the summary says ``"interrupted"``); the shard in progress is checkpointed every
    ``checkpoint_every`` passes once ``checkpoint_seconds`` of its work have passed since its start or its last
    checkpoint (``agents/current.npz``, per shard like every checkpoint; a stop always writes it), so a kill in the
    middle of a shard loses about the longer of that many passes and that many seconds of its work. ``callback``
    gets every pass's record of a shard.
    ``start``: the agents' first controls fitted to solved agents (:class:`mfcx.FittedStart`; None: the problem's
    start controls); with ``learn_start`` the shards after the first start from the map of the same kind (and
    ridge) fitted to the first shard's solved agents, else every shard from ``start``.
    """
    plan = StreamPlan(n_agents, shard_agents)
    v.positive_int("reuse.sample", sample)
    folder = out / AGENTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    _io.remove_stale_temporaries(folder)
    learn_start = learn_start and start is not None and plan.shards > 1
    settings = stream_settings(problem, a, solver, plan, seed, start, learn_start)
    shards = read_index(folder, settings)
    for stale in folder.glob("shard-*.npz"):  # written by a killed run after its index's last entry
        if stale.name not in {e["file"] for e in shards}:
            stale.unlink(missing_ok=True)
    dims = (problem.dynamics.state_dim, problem.n, problem.dynamics.control_dim)
    if start is not None:
        start.check_for(*dims)
    stopped = False
    programs: dict = {}  # the shards of one size share their compiled per-agent programs (PrimalDual.solve's cache)
    learned: list[FittedStart] = []  # the map fitted to the first shard's solved agents, once it is done

    def start_of(k: int) -> FittedStart | None:
        if not learn_start or k == 0:
            return start
        if not learned:
            first = read_shard(folder, shards[0], dims)
            learned.append(FittedStart.fit(first["x0"], first["theta"], ridge=start.ridge))
        return learned[0]

    for k in range(len(shards), plan.shards):
        if should_stop is not None and should_stop():
            stopped = True
            break
        first, last = plan.range(k)
        x0 = shard_states(initial, plan, seed, k)
        t0 = time.perf_counter()
        ck = Checkpointer.for_solve(
            folder / CURRENT, problem, solver, every=checkpoint_every, min_seconds=checkpoint_seconds
        )
        resume = _shard_resume(ck, solver, problem, x0)
        warm = start_of(k)
        theta0 = None if resume is not None or warm is None else warm(x0)
        sol = solver.solve(
            problem,
            x0,
            theta0=theta0,
            a0=a,
            callback=callback,
            resume=resume,
            checkpoint=ck,
            should_stop=should_stop,
            programs=programs,
        )
        if sol.stop_reason == "interrupted":  # mid-shard: its checkpoint is where the resume goes on
            stopped = True
            break
        if sol.stop_reason == "nonfinite":
            raise FloatingPointError(f"shard {k} (agents {first}..{last - 1}): {sol.fault}")
        parts = shard_partials(problem, sol)
        name = f"shard-{k:05d}.npz"
        _io.write_npz(
            folder / name,
            {"x0": x0, "theta": sol.theta, "states": sol.states},
            {"format": SHARD_FORMAT, "version": 1, "agents": [first, last], "fingerprint": problem.fingerprint()},
        )
        final = sol.final
        entry = {
            "file": name,
            "agents": [first, last],
            "sha256": _io.file_digest(folder / name),
            "passes": sol.outer_iterations,
            "converged": bool(sol.converged),
            "stop_reason": str(sol.stop_reason),
            "unconverged_agents": int(final.get("unconverged_agents", 0)),
            "worst_agent_grad_norm": float(final.get("worst_agent_grad_norm", np.nan)),
            "wall_time_s": time.perf_counter() - t0,
            "solve_time_s": sol.wall_time_s,
            "compile_time_s": sol.compile_time_s,
            "partials": parts,
        }
        shards.append(entry)
        del sol
        index = {"format": INDEX_FORMAT, "version": 1, "settings": settings, "shards": shards}
        _io.write_json(folder / INDEX_FILE, index)
        remove_checkpoint(folder / CURRENT)  # the shard is in the index: its checkpoint is done with
        if on_shard is not None:
            on_shard(entry)
    sol, summary = _gather(problem, a, plan, shards, folder, dims, sample, seed, stopped)
    if learn_start and len(shards) > 1:
        summary["streamed"]["start_after_first_shard"] = start_of(1).describe() | {"from_shard": 0}
    return sol, summary


def _gather(problem, a, plan, shards, folder, dims, sample, seed, stopped) -> tuple[Solution | None, dict]:
    """The sample of the finished shards (read one file at a time) and the whole swarm's summary."""
    done = shards[-1]["agents"][1] if shards else 0
    if not done:  # stopped in the first shard: nothing to summarise yet (its checkpoint is kept)
        return None, {"stopped": "interrupted", "converged": False, "streamed": {"shards": 0, "of_shards": plan.shards}}
    keep = sample_indices(done, sample, seed)
    rows: dict[str, list] = {"x0": [], "theta": [], "states": []}
    for entry in shards:
        first, last = entry["agents"]
        local = keep[(keep >= first) & (keep < last)] - first
        if local.size:
            arrays = read_shard(folder, entry, dims)
            for key in rows:
                rows[key].append(arrays[key][local])
    x0, theta, states = (np.concatenate(rows[k]) for k in ("x0", "theta", "states"))
    whole = combine_partials(problem, [e["partials"] for e in shards])
    converged = all(e["converged"] for e in shards) and done == plan.n_agents
    # unconverged: out of passes in some shard, else stalled in some (the stall rule: solver.stall)
    ended = "max_outer" if any(e["stop_reason"] == "max_outer" for e in shards) else "stalled"
    sampled = swarm_metrics(problem, x0, theta, states, exact=False, seed=seed)
    pairwise = {
        k: sampled[k] for k in ("min_pair_distance", "min_pair_distance_per_step", "kernel_rel_error") if k in sampled
    }
    summary = {
        **whole,
        **pairwise,
        "streamed": {
            "shards": len(shards),
            "of_shards": plan.shards,
            "shard_agents": plan.shard,
            "agents_done": done,
            "sample_agents": int(keep.size),
            "pairwise_from": "the sample (min_pair_distance, kernel_rel_error)",
            "passes_max": max(e["passes"] for e in shards),
            "passes_mean": float(np.mean([e["passes"] for e in shards])),
            "unconverged_agents": sum(e["unconverged_agents"] for e in shards),
            "worst_agent_grad_norm": max(e["worst_agent_grad_norm"] for e in shards),
            "wall_time_s": sum(e["wall_time_s"] for e in shards),
            "compile_time_s": sum(e["compile_time_s"] for e in shards),
        },
        "converged": converged,
        "stopped": "interrupted" if stopped or done < plan.n_agents else ("tolerance" if converged else ended),
    }
    sol = Solution(
        theta=theta,
        a=np.asarray(a),
        states=states,
        x0=x0,
        history=[],
        converged=converged,
        stop_reason=RESULTS(summary["stopped"]),
        wall_time_s=summary["streamed"]["wall_time_s"],
        compile_time_s=summary["streamed"]["compile_time_s"],
    )
    return sol, summary
