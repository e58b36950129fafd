"""The Ray backend: the agents' blocks in shards held by Ray actors, one JAX process each, on one machine or a cluster.

Shard ``i`` (a contiguous range of blocks, as :class:`mfcx.InProcessShards` splits them) lives in actor ``i``,
which holds its part of every resident array and runs :func:`block_program` over it, compiled once per program.
Per call the driver sends the keys of the resident arguments and the broadcast values (``a``, the anchor weight:
n x r numbers), and gets back the per-block partial sums; per-agent data crosses only when it is placed (the
start) and gathered (the result); checkpoints are written by each actor, of its own shard
(:meth:`RayBackend.write_blocks`). The host sums the partials in block order
(:func:`mfcx.backends.combine`), so a solve on Ray gives the same iterates, to the last bit, as on one device.

Faults. Every placement, compilation and run is written in a journal on the driver (the host's blocks of placed
arrays, the broadcast values of each run: n x r numbers a call). When an actor's process dies, the driver
starts a replacement, sends it its shard's placed blocks and replays that shard's journal in order; a block's
results depend only on its own inputs and the broadcast values, so the replay gives the same bits and the solve
goes on as if nothing had happened (the other shards wait). An actor that cannot be replaced
(``max_replacements`` used up, or the cluster refuses) ends the solve with :class:`WorkerLost`, naming the shard;
the solve's last checkpoint is then the place to resume from. Each checkpoint cuts the journal
(:meth:`_Session.cut`): a replacement loads its shard's file of the last checkpoint and replays what came after.
"""

from __future__ import annotations

import atexit
import gc
import itertools
import os
import uuid
import weakref
from dataclasses import dataclass, field

import jax
import numpy as np

from .._optional import install_hint
from ._blocks import BlockPlan
from ._protocol import Backend, BackendUnavailable, PerAgent, Run, WorkerLost


@dataclass(eq=False)
class Resident:
    """A resident array of the Ray backend: its key in every shard's actor (a leaf of the pytrees it hands out)."""

    key: str


def _resident(x: object) -> bool:
    return isinstance(x, Resident)


def _keys(tree: object) -> object:
    return jax.tree.map(lambda r: r.key, tree, is_leaf=_resident)


class _Shard:
    """One shard's actor: its blocks of every resident array, by key, and the compiled programs."""

    def __init__(self, x64: bool, cores: tuple[int, ...] | None, nice: int | None, cache: tuple | None = None):
        if cores:  # before jax: XLA sizes its thread pool from the affinity
            os.sched_setaffinity(0, cores)
        if nice is not None:  # Ray starts its workers at nice 15: on a busy machine they would all but stop
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:  # not allowed to raise its priority: it stays at Ray's
                pass
        import jax

        jax.config.update("jax_enable_x64", x64)
        if cache is not None:  # the driver's persistent compilation cache: a later solve's programs load from it
            jax.config.update("jax_compilation_cache_dir", cache[0])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", cache[1])
        self.arrays: dict[str, object] = {}
        self.programs: dict[int, tuple] = {}

    def pid(self) -> int:
        return os.getpid()

    def program_ids(self) -> list[int]:
        """The ids of the compiled programs this worker holds."""
        return sorted(self.programs)

    def jax_settings(self) -> dict:
        """What this worker's JAX was set to (precision, compilation cache): for a check against the driver's."""
        import jax

        return {
            "x64": bool(jax.config.jax_enable_x64),
            "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
            "min_compile_time_s": float(jax.config.jax_persistent_cache_min_compile_time_secs),
        }

    def put(self, items: dict) -> None:
        import jax

        for key, value in items.items():
            self.arrays[key] = jax.device_put(value)

    def free(self, keys: list, programs: list = ()) -> None:
        for key in keys:
            self.arrays.pop(key, None)
        for pid in programs:  # programs the driver no longer holds (another problem's, after a refit)
            self.programs.pop(pid, None)

    def _resolve(self, keys: object) -> object:
        """Resident arrays by key; a shape spec (a program prepared again in a replacement) stands for itself."""
        import jax

        return jax.tree.map(lambda k: self.arrays[k] if isinstance(k, str) else k, keys)

    def prepare(self, pid: int, fn, n_args: int, donate: tuple, keys: tuple, shared: tuple, count, mask):
        # ``fn`` arrives through Ray's own transport from this solve's driver (never read from a file)
        import jax
        import jax.numpy as jnp

        from mfcx.backends._program import block_program

        program = block_program(fn, n_args)
        jitted = jax.jit(program, donate_argnums=tuple(2 + i for i in donate))
        count, mask = jnp.asarray(count), jnp.asarray(mask)
        args = self._resolve(keys)
        lowered = jitted.lower(count, mask, *args, *shared)
        self.programs[pid] = (lowered.compile(), count, mask, donate)
        kept, _ = lowered.out_info  # the outputs' shapes from the trace just made (not a second trace)
        leaves, treedef = jax.tree.flatten(kept)
        skeleton = jax.tree.unflatten(treedef, list(range(len(leaves))))  # the kept outputs' structure, numbered
        # the arguments' shapes: what a replacement prepares the same program from, once these arrays are gone
        specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), args)
        return skeleton, specs

    def run(self, pid: int, keys: tuple, shared: tuple, out: str) -> dict:
        import jax

        compiled, count, mask, donate = self.programs[pid]
        args = self._resolve(keys)
        kept, partials = compiled(count, mask, *args, *shared)
        for i in donate:  # their buffers were given to the program
            for key in jax.tree.leaves(keys[i]):
                self.arrays.pop(key, None)
        for i, leaf in enumerate(jax.tree.leaves(kept)):
            self.arrays[f"{out}:{i}"] = leaf
        return {k: np.asarray(v) for k, v in partials.items()}

    def get(self, keys: list) -> list:
        return [np.asarray(self.arrays[k]) for k in keys]

    def write(self, folder: str, name: str, keys: dict, plan, start: int) -> dict:
        """This shard's rows (its blocks from block ``start``) of the resident arrays ``keys`` (entry name -> key)
        as one shard file."""
        from pathlib import Path

        from mfcx._checkpoint import write_shard

        arrays = {k: plan.rows(np.asarray(self.arrays[key]), start) for k, key in keys.items()}
        rows = next(iter(arrays.values())).shape[0]  # this shard's real agents
        entry = write_shard(Path(folder), name, arrays, (start * plan.block, start * plan.block + rows))
        return entry | {"arrays": {k: (list(x.shape), x.dtype.kind) for k, x in arrays.items()}}

    def load(self, folder: str, entry: dict, keys: dict, blocks: int, block: int) -> None:
        """A replacement's start after a journal cut: the resident arrays ``keys`` (entry name -> key) from this
        shard's file of the last checkpoint (``entry``: what :meth:`write` returned), as ``blocks`` blocks of
        ``block`` agents (a padded last block gets copies of the shard's first agent: padding lanes are masked
        out of every reduction and never touch a real agent's lane)."""
        from pathlib import Path

        import jax

        from mfcx._checkpoint import read_shard_file

        arrays = read_shard_file(Path(folder), entry)
        for name, key in keys.items():
            rows = arrays[name]
            pad = blocks * block - rows.shape[0]
            if pad:
                rows = np.concatenate([rows, np.repeat(rows[:1], pad, axis=0)])
            self.arrays[key] = jax.device_put(rows.reshape(blocks, block, *rows.shape[1:]))


def _compilation_cache() -> tuple[str, float] | None:
    """The driver's persistent compilation cache (its folder and the shortest compile it keeps), or None.

    Each solve prepares its programs again (a streamed reuse: once per shard of agents); with the cache a worker
    loads what an earlier solve of the same shapes compiled instead of compiling it again."""
    folder = jax.config.jax_compilation_cache_dir
    if not folder:
        return None
    return str(folder), float(jax.config.jax_persistent_cache_min_compile_time_secs)


@dataclass
class _Session:
    """The Ray connection and the shards' actors of one :class:`RayBackend` configuration (shared by its solves),
    with the journal that a replacement actor replays."""

    address: str | None
    workers: int
    cpus_per_worker: float
    max_replacements: int
    actors: list = field(default_factory=list)
    x64: bool = False
    # in order: ("put", key, parts) | ("prepare", args_of, pid) | ("run", args_of) | ("free", keys) | ("load", args_of)
    journal: list = field(default_factory=list)
    live: set = field(default_factory=set)  # keys the driver holds
    pending: list = field(default_factory=list)  # keys the driver let go of, to free in the actors
    replacements: int = 0
    cuts: int = 0  # journal cuts at checkpoints (see :meth:`cut`)
    consumed: set = field(default_factory=set)  # live keys whose buffers a program was given (donated): gone
    generation: int = 0  # counts the times the actors lost their programs (started afresh): a program prepared
    # before is prepared again at its next run
    dropped: list = field(default_factory=list)  # programs the driver let go of, to forget in the actors

    def connect(self) -> None:
        try:
            import ray
        except ImportError:
            raise BackendUnavailable(
                "backend.type: ray: " + install_hint(["ray"]) + " (or: pip install 'mfcx[ray]')"
            ) from None
        if ray.is_initialized():
            return
        if self.address and self.address != "auto":
            _reachable(self.address)
        try:
            if self.address:
                ray.init(address=self.address, log_to_driver=False)
            else:
                ray.init(
                    # room for this many workers and more (logical CPUs: Ray does not pin them; mfcx does)
                    num_cpus=max(int(np.ceil(self.workers * self.cpus_per_worker)), os.cpu_count() or 1),
                    include_dashboard=False,
                    _node_ip_address="127.0.0.1",
                    log_to_driver=False,
                )
                atexit.register(ray.shutdown)
        except Exception as exc:  # a bad address, a cluster that is not up: one clear line
            where = f"the Ray cluster at {self.address}" if self.address else "a local Ray cluster"
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise BackendUnavailable(f"backend.address: cannot connect to {where} ({msg})") from None

    def _cores(self, i: int) -> tuple[int, ...] | None:
        """A local cluster's shard ``i``: its share of this machine's cores (None on a cluster: Ray places it)."""
        if self.address:
            return None
        cores = sorted(os.sched_getaffinity(0))
        per = max(1, len(cores) // self.workers)
        start = (i * per) % len(cores)
        return tuple(cores[start : start + per])

    def _new_actor(self, i: int):
        import ray

        remote = ray.remote(num_cpus=self.cpus_per_worker, max_restarts=0)(_Shard)
        local = not self.address  # a local cluster's workers run at the driver's priority and share its cache
        actor = remote.remote(
            self.x64,
            self._cores(i),
            os.getpriority(os.PRIO_PROCESS, 0) if local else None,
            _compilation_cache() if local else None,
        )
        try:
            ray.get(actor.pid.remote(), timeout=START_TIMEOUT_S)  # started (or the error now)
        except ray.exceptions.GetTimeoutError:
            ray.kill(actor)
            free = ray.available_resources().get("CPU", 0.0)
            raise WorkerLost(
                f"backend: worker {i} did not start within {START_TIMEOUT_S:.0f} s (it asks for "
                f"{self.cpus_per_worker:g} CPU; the cluster has {free:g} free)"
            ) from None
        return actor

    def ensure(self, backend: RayBackend, shards: int) -> None:
        """Connected, with ``shards`` actors of ``backend``'s settings (started again if they changed)."""
        self.connect()
        x64 = bool(jax.config.jax_enable_x64)
        wanted = (backend.workers, backend.cpus_per_worker)
        if self.actors and (self.x64 != x64 or (self.workers, self.cpus_per_worker) != wanted):
            self.close_actors()
        self.x64, self.workers, self.cpus_per_worker = x64, *wanted
        self.max_replacements = backend.max_replacements
        self.actors = [a if a is not None else self._new_actor(i) for i, a in enumerate(self.actors)]  # lost ones
        while len(self.actors) < shards:
            self.actors.append(self._new_actor(len(self.actors)))

    def close_actors(self) -> None:
        import ray

        for actor in self.actors:
            ray.kill(actor)
        self.actors = []
        self.start_afresh()

    def start_afresh(self) -> None:
        """The actors lost their state (killed, or one gone for good): nothing is placed, the journal is empty, and
        every program is prepared again at its next run (a new generation)."""
        self.journal, self.pending, self.live, self.consumed, self.dropped = [], [], set(), set(), []
        self.generation += 1

    def resident(self, key: str) -> Resident:
        """The driver's handle of ``key``: when it is garbage, the key is freed in the actors (at the next call)."""
        r = Resident(key)
        self.live.add(key)
        # through the session, not ``self.pending.append``: flush replaces that list, and a finaliser bound to an
        # old one would leave its key live for good (the journal then never started afresh)
        weakref.finalize(r, self.let_go, key)
        return r

    def let_go(self, key: str) -> None:
        """The driver no longer holds ``key``: freed in the actors at the next call."""
        self.pending.append(key)

    def flush(self) -> None:
        """Frees in the actors the keys the driver let go of. With nothing live the journal starts afresh from the
        programs the driver still holds (a later solve of the same shapes runs them: a streamed reuse's next shard),
        and the actors forget the programs it let go of."""
        if not self.pending:
            return
        keys, self.pending = list(self.pending), []
        self.live.difference_update(keys)
        self.consumed.difference_update(keys)
        if not self.live:  # nothing a replacement would need but the programs: a new journal and solve
            gone, self.dropped = set(self.dropped), []
            self.journal = [e for e in self.journal if e[0] == "prepare" and e[2] not in gone]
            self.replacements = 0
            self.call_all("free", lambda i: (keys, sorted(gone)), journaled=False)
        else:
            self.journal.append(("free", keys))
            self.call_all("free", lambda i: (keys,), journaled=True)

    def drop_program(self, pid: int) -> None:
        """The driver no longer holds program ``pid``: forgotten in the actors when the journal next starts afresh
        (until then a replacement may replay its runs)."""
        self.dropped.append(pid)

    def cut(self, folder: str, entries: list[dict], keys: dict, layout: list[tuple[int, int]]) -> None:
        """The journal after a checkpoint whose shard files (``entries``, shard by shard) hold the resident arrays
        ``keys``: the programs (prepared again from their shapes), the placements the files do not hold (the
        initial states), and a load of each shard's file, then what follows. A replacement then replays the
        solve from its last checkpoint instead of from its start, and the driver lets go of the placed blocks
        it no longer needs. Not cut when a live array is in neither (nothing is lost: the journal stays whole)."""
        gc.collect()  # arrays of an earlier solve held only by reference cycles are let go of now (pending)
        written = set(keys.values())
        placed = {e[1] for e in self.journal if e[0] == "put"}
        live = self.live - set(self.pending) - self.consumed
        if not live <= written | placed:
            return
        kept_puts = [e for e in self.journal if e[0] == "put" and e[1] in live - written]
        prepares = [e for e in self.journal if e[0] == "prepare"]

        def load_args(i):
            return (folder, entries[i], keys, *layout[i])

        self.journal = [*prepares, *kept_puts, ("load", load_args)]
        self.cuts += 1

    def call_all(self, method: str, args_of, *, journaled: bool = True) -> list:
        """``method`` on every shard at once (``args_of(i)``: shard i's arguments). A dead actor is replaced, the
        journal replayed into the new one (up to this call, the journal's last entry when ``journaled``), and the
        call made again."""
        import ray

        refs = [getattr(actor, method).remote(*args_of(i)) for i, actor in enumerate(self.actors)]
        out = []
        for i, ref in enumerate(refs):
            try:
                out.append(ray.get(ref))
            except ray.exceptions.RayActorError:
                self.replace(i, self.journal[:-1] if journaled else self.journal)
                out.append(ray.get(getattr(self.actors[i], method).remote(*args_of(i))))
        return out

    def lose(self, i: int) -> None:
        """Shard ``i``'s actor is gone for good: the solve ends, and a later one starts afresh (a new actor)."""
        self.actors[i] = None
        self.start_afresh()

    def replace(self, i: int, journal: list) -> None:
        """A new actor for shard ``i``, brought to the state of the one that died by replaying ``journal``."""
        import ray

        if self.replacements >= self.max_replacements:
            self.lose(i)  # a later solve starts afresh
            raise WorkerLost(
                f"backend: the worker of shard {i} died and the {self.max_replacements} replacement(s) allowed are "
                "used up; resume the run from its last checkpoint"
            )
        self.replacements += 1
        try:
            actor = self._new_actor(i)
        except Exception as exc:
            self.lose(i)
            raise WorkerLost(f"backend: the worker of shard {i} died and could not be started again ({exc})") from None
        self.actors[i] = actor
        for kind, *payload in journal:
            if kind == "put":
                key, parts = payload
                ray.get(actor.put.remote({key: parts[i]}))
            elif kind == "free":
                ray.get(actor.free.remote(payload[0]))
            else:  # "prepare" / "run" / "load": the shard's own arguments
                ray.get(getattr(actor, kind).remote(*payload[0](i)))


_SESSIONS: dict[str | None, _Session] = {}
START_TIMEOUT_S = 300.0  # a worker that has not started by then (no room in the cluster) ends the solve
_PROGRAMS = itertools.count()  # program ids, unique in this process


@dataclass(frozen=True)
class RayBackend(Backend):
    """The blocks in ``workers`` shards, each held by a Ray actor (see the module docstring).

    Attributes:
        workers: shards (and actors); at most one per block.
        address: an existing cluster's address (``ray start --head`` prints it; ``"auto"``: the one this machine
            belongs to); None starts a local cluster of ``workers`` actors, each pinned to its share of this
            machine's cores, bound to the loopback address, stopped at exit.
        cpus_per_worker: the CPUs each actor asks Ray for.
        max_replacements: how many dead actors are replaced during one solve before it ends with WorkerLost.
    """

    workers: int = 2
    address: str | None = None
    cpus_per_worker: float = 1.0
    max_replacements: int = 3
    # a run names its program in the actors, which keep it while the driver holds the run (prepared again if the
    # actors were started afresh in between; see _Session.flush)
    programs_outlive_solve = True

    def __post_init__(self) -> None:
        w = self.workers
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"backend.workers: expected a positive integer, got {w!r}")
        if self.address is not None and (not isinstance(self.address, str) or not self.address.strip()):
            raise ValueError(f"backend.address: expected a Ray address such as 10.0.0.1:6379, got {self.address!r}")
        c = self.cpus_per_worker
        if isinstance(c, bool) or not isinstance(c, int | float) or not c > 0:
            raise ValueError(f"backend.cpus_per_worker: expected a positive number, got {c!r}")
        m = self.max_replacements
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise ValueError(f"backend.max_replacements: expected a non-negative integer, got {m!r}")

    @property
    def session(self) -> _Session:
        """The connection and actors this process keeps for the address (one set of workers at a time: a backend
        with other settings replaces them)."""
        if self.address not in _SESSIONS:
            _SESSIONS[self.address] = _Session(self.address, self.workers, self.cpus_per_worker, self.max_replacements)
        return _SESSIONS[self.address]

    def connect(self) -> None:
        """Join the cluster (or start the local one) now: a missing Ray or a bad address is reported at once
        (:class:`BackendUnavailable`) instead of at the solve's first placement."""
        self.session.connect()

    def actor_pids(self) -> list[int]:
        """The process ids of the shards' actors (for tests that kill one)."""
        return self.session.call_all("pid", lambda i: (), journaled=False)

    def worker_programs(self) -> list[list[int]]:
        """The ids of the compiled programs each shard's actor holds (a streamed reuse's shards share theirs)."""
        return self.session.call_all("program_ids", lambda i: (), journaled=False)

    def worker_settings(self) -> list[dict]:
        """Each shard's actor's JAX settings (precision, compilation cache): a local cluster's are the driver's."""
        return self.session.call_all("jax_settings", lambda i: (), journaled=False)

    @property
    def replacements(self) -> int:
        """How many dead actors this configuration's session has replaced."""
        return self.session.replacements

    def ranges(self, plan: BlockPlan) -> list[tuple[int, int]]:
        """The (start, stop) block range of each shard, as even as possible (none empty)."""
        edges = np.linspace(0, plan.blocks, min(self.workers, plan.blocks) + 1).round().astype(int)
        return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    def place(self, plan: BlockPlan, tree: object, dtype=None) -> object:
        s = self.session
        ranges = self.ranges(plan)
        s.ensure(self, len(ranges))
        s.flush()

        def put(x):
            blocks = np.asarray(plan.split(x))
            if blocks.dtype.kind == "f" and dtype is not None:
                blocks = blocks.astype(dtype)
            parts = [np.ascontiguousarray(blocks[a:b]) for a, b in ranges]
            r = s.resident(uuid.uuid4().hex)
            s.journal.append(("put", r.key, parts))
            s.call_all("put", lambda i: ({r.key: parts[i]},))
            return r

        return jax.tree.map(put, tree)

    def gather(self, plan: BlockPlan, placed: object) -> object:
        s = self.session
        leaves, treedef = jax.tree.flatten(placed, is_leaf=lambda x: isinstance(x, Resident))
        keys = [r.key for r in leaves]
        per_shard = s.call_all("get", lambda i: (keys,), journaled=False)
        joined = [plan.join(np.concatenate([part[j] for part in per_shard])) for j in range(len(keys))]
        return jax.tree.unflatten(treedef, joined)

    def write_blocks(self, plan: BlockPlan, named: dict[str, object], folder, prefix: str) -> list[dict]:
        """Each worker writes its own shard's file (the folder must be on storage every worker can write to)."""
        s = self.session
        ranges = self.ranges(plan)
        keys = {k: r.key for k, r in named.items()}
        entries = s.call_all(
            "write",
            lambda i: (str(folder), f"{prefix}-{i:04d}.npz", keys, plan, ranges[i][0]),
            journaled=False,
        )
        s.cut(str(folder), entries, keys, [(b - a, plan.block) for a, b in ranges])
        return [{k: v for k, v in e.items() if k != "arrays"} for e in entries]

    def prepare(
        self, plan: BlockPlan, fn: PerAgent, args: tuple, shared: tuple, *, donate: tuple[int, ...] = ()
    ) -> Run:
        import ray

        s = self.session
        ranges = self.ranges(plan)
        s.ensure(self, len(ranges))
        mask = plan.mask()
        counts = [np.int32(b - a) for a, b in ranges]
        masks = [mask[a:b] for a, b in ranges]
        fn_ref = ray.put(fn)  # sent once, to every actor (and to a replacement)
        pid = next(_PROGRAMS)
        shared0 = _host(shared)
        keys0 = _keys(args)

        specs: list = [keys0] * len(ranges)  # each shard's arguments: their keys, then their shapes
        n_args, donated = len(args), tuple(donate)  # the journal's entry must not hold the arguments themselves

        def prepare_args(i):
            return (pid, fn_ref, n_args, donated, specs[i], shared0, counts[i], masks[i])

        def install() -> list:  # in every actor, journaled for a replacement
            s.journal.append(("prepare", prepare_args, pid))
            return s.call_all("prepare", prepare_args)

        made = install()
        skeleton = made[0][0]
        specs[:] = [shapes for _, shapes in made]  # a replay prepares from the shapes: the keys may be gone
        made_in = [s.generation]

        def run(args: tuple, shared: tuple):
            s.flush()
            if made_in[0] != s.generation:  # the actors were started afresh since (a lost worker, other settings)
                s.ensure(self, len(ranges))
                install()
                made_in[0] = s.generation
            out = uuid.uuid4().hex
            keys, values = _keys(args), _host(shared)

            def run_args(i):
                return (pid, keys, values, out)

            s.journal.append(("run", run_args))
            partials = s.call_all("run", run_args)
            s.consumed.update(r.key for i in donate for r in jax.tree.leaves(args[i], is_leaf=_resident))
            kept = jax.tree.map(lambda j: s.resident(f"{out}:{j}"), skeleton)
            return kept, {k: np.concatenate([p[k] for p in partials]) for k in partials[0]}

        weakref.finalize(run, s.drop_program, pid)  # a cached program is kept as long as its run (see flush)
        return run


REACH_TIMEOUT_S = 5.0  # how long a cluster's head may take to accept a connection before it counts as unreachable


def _reachable(address: str) -> None:
    """A ``HOST:PORT`` (or ``ray://HOST:PORT``) address whose port accepts a TCP connection within
    :data:`REACH_TIMEOUT_S` (``ray.init`` itself retries for minutes on a wrong address)."""
    import socket

    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise BackendUnavailable(f"backend.address: expected HOST:PORT (or auto), got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=REACH_TIMEOUT_S).close()
    except OSError as exc:
        raise BackendUnavailable(
            f"backend.address: no Ray cluster answers at {address} ({exc.strerror or exc}); "
            "start one with `ray start --head` or leave the address out for a local cluster"
        ) from None


def _host(tree: object) -> tuple:
    """Broadcast values as numpy (what crosses to the actors)."""
    return jax.tree.map(np.asarray, tree)
