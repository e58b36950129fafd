"""The Ray backend (issue 11): a solve on 2 local Ray workers equals the local one; a worker killed for real
(SIGKILL of its process) mid-solve is replaced and the solve ends with the same result; one that cannot come
back ends the solve with a clear error; a missing Ray gives one line and exit status 2.

The local cluster is bound to the loopback address. Truth: the local backend's solve of the same problem (the
blocks, and so the partial sums and every iterate, are the same whatever holds them).
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import json
import os
import signal

import jax
import numpy as np
import pytest

import mfcx
from helpers import ENV, ENV_FUSED, TOY, assert_same_bits
from helpers import mfcx as run_mfcx
from mfcx._pipeline import build_problem
from mfcx._presets import PRESETS, with_agents

ray = pytest.importorskip("ray", reason="the Ray extra is not installed (pip install -e '.[ray]'): CI installs it")

N_AGENTS = 12


@pytest.fixture(scope="module", autouse=True)
def _ray_session():
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def case():
    cfg = with_agents(PRESETS["quadrotor"], N_AGENTS, 0)
    cfg = dataclasses.replace(cfg, problem=dataclasses.replace(cfg.problem, n=10))
    problem = build_problem(cfg)
    x0 = np.asarray(problem.initial.sample(N_AGENTS, 0))
    # 3 blocks of 4 agents: 2 shards of 2 and 1 blocks
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=5), max_outer=5, chunk=4)
    return problem, x0, solver, solver.solve(problem, x0)


def _same(sol, ref) -> None:
    """The same bits where this process compiles as users do (XLA's fusions); the tests' own flags give the workers'
    one-device programs and the local two-device one other last bits: then equal to 1e-9 relative, as the issue
    asks (measured: 4e-11). The command-line tests below compare local and Ray processes bit for bit."""
    for name in ("theta", "a"):
        assert_same_bits(getattr(sol, name), getattr(ref, name), err_msg=name)
    # the rollout of those controls: a reuse's packed step (its moving check from the measures before) gave one
    # state near zero (0.004, where the states reach 3) 1.4e-9 apart element-wise, 1.4e-12 of the states' scale
    assert_same_bits(sol.states, ref.states, err_msg="states", of_scale=True)
    keys = ("primal_grad_norm", "dual_residual", "mfc_grad_norm", "objective_Jr", "worst_agent_grad_norm")
    assert len(sol.history) == len(ref.history)
    # None where an iteration did not measure it (a reuse's MFC criterion but in its last): NaN, at the same places
    rows = lambda history: [[np.nan if r[k] is None else r[k] for k in keys] for r in history]  # noqa: E731
    assert_same_bits(rows(sol.history), rows(ref.history))


def test_a_solve_on_two_ray_workers_equals_the_local_one(case):
    problem, x0, solver, local = case
    backend = mfcx.RayBackend(workers=2)
    sol = dataclasses.replace(solver, backend=backend).solve(problem, x0)
    _same(sol, local)  # float64: the same bits with users' flags (the issue asks 1e-9 relative)
    pids = backend.actor_pids()
    assert len(set(pids)) == 2 and os.getpid() not in pids  # two worker processes did the work
    # a local cluster's workers use the driver's precision and persistent compilation cache (conftest's): a later
    # solve of the same shapes (a streamed reuse's next shard) loads its programs instead of compiling them again
    driver = {
        "x64": True,
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
        "min_compile_time_s": float(jax.config.jax_persistent_cache_min_compile_time_secs),
    }
    assert driver["compilation_cache_dir"] and backend.worker_settings() == [driver, driver]
    # a reuse of that a, primal only with every agent's own stopping rule, too
    reuse = dataclasses.replace(solver, outer=mfcx.Reuse(), stop="agents", max_outer=4)
    _same(
        dataclasses.replace(reuse, backend=backend).solve(problem, x0, a0=local.a), reuse.solve(problem, x0, a0=local.a)
    )


def test_a_worker_killed_mid_solve_is_replaced_and_the_solve_ends_as_if_uninterrupted(case):
    problem, x0, solver, local = case
    backend = mfcx.RayBackend(workers=2)
    killed = []

    def kill_at_iteration_2(rec: dict) -> None:
        if rec["iteration"] == 2 and not killed:
            pid = backend.actor_pids()[1]
            os.kill(pid, signal.SIGKILL)  # for real: the worker's process dies with its agents' state
            killed.append(pid)

    sol = dataclasses.replace(solver, backend=backend).solve(problem, x0, callback=kill_at_iteration_2)
    assert killed and backend.replacements == 1  # this solve's own count (a new solve starts at 0)
    assert killed[0] not in backend.actor_pids()  # a new process holds shard 1 now
    _same(sol, local)


def test_after_a_checkpoint_a_replacement_replays_from_it_and_the_solve_ends_as_if_uninterrupted(case, tmp_path):
    """Each checkpoint cuts the driver's journal: a replacement loads its shard's file of the last checkpoint
    and replays only what came after it (here: the checkpoint after update 2, the kill after update 3). 11
    agents: the killed shard holds the last block, padded by one lane, which its file does not hold."""
    problem, _, solver, _ = case
    x0 = np.asarray(problem.initial.sample(N_AGENTS - 1, 0))
    local = solver.solve(problem, x0)
    backend = mfcx.RayBackend(workers=2)
    solver = dataclasses.replace(solver, backend=backend)
    ck = mfcx.Checkpointer.for_solve(tmp_path / "ck.npz", problem, solver, every=2)
    seen = {}

    def kill_at_iteration_3(rec: dict) -> None:
        if rec["iteration"] == 3 and not seen:
            journal = backend.session.journal
            seen["cuts"] = backend.session.cuts
            seen["kinds"] = [e[0] for e in journal]
            os.kill(backend.actor_pids()[1], signal.SIGKILL)

    sol = solver.solve(problem, x0, callback=kill_at_iteration_3, checkpoint=ck)
    assert backend.replacements == 1
    _same(sol, local)  # float64: as the local solve (_same)
    # the journal the replacement replayed: the programs, the initial states, the checkpoint's file, then the
    # runs of update 3 alone (its primal step and its MFC pass), not the solve's whole history
    assert seen["cuts"] >= 1
    kinds = [k for k in seen["kinds"] if k != "free"]
    assert "load" in kinds and kinds.count("put") == 1, kinds
    after = kinds[kinds.index("load") + 1 :]
    assert after.count("run") == 2 and set(kinds[: kinds.index("load")]) <= {"prepare", "put"}, kinds
    # the solve is over and holds nothing on the workers: its journal goes (it held the placed initial states)
    session = backend.session
    gc.collect()
    session.flush()
    assert not session.live and session.journal == []


# 50-56 s on 2 cores, by `pytest -m slow`: a real worker kill and its replacement stay in the default run (killed
# mid-solve; replayed from a checkpoint), and the switching reuse's resume too (test_checkpoint, the command line)
@pytest.mark.slow
def test_a_switching_reuse_survives_a_worker_killed_after_its_turn_with_the_one_device_result(case):
    """The reuse's default primal (L-BFGS, then iLQR) past its turn on Ray: the second phase is another
    compiled program, and a replacement for a worker killed after the turn replays both phases' runs from the
    journal. Truth: the same reuse on ONE local device, to the last bit (float64); a Ray worker runs one-device
    programs. The local backend's two-device mesh gives iLQR's steps other last bits (XLA compiles its small
    batched products differently inside a multi-device program), within the issue's 1e-9 relative."""
    problem, x0, solver, local = case
    primal = mfcx.Switch(first=mfcx.LBFGS(iterations=3), then=mfcx.ILQR(iterations=2), after=2)
    reuse = dataclasses.replace(solver, primal=primal, outer=mfcx.Reuse(), stop="agents", tol=1e-9, max_outer=4)
    one = dataclasses.replace(reuse, backend=mfcx.LocalBackend(devices=1)).solve(problem, x0, a0=local.a)
    assert len(one.history) == 4  # both phases ran: 2 passes of L-BFGS, then 2 of iLQR
    backend = mfcx.RayBackend(workers=2)
    killed = []

    def kill_after_the_turn(rec: dict) -> None:
        if rec["iteration"] == 3 and not killed:
            killed.append(backend.actor_pids()[0])
            os.kill(killed[0], signal.SIGKILL)

    sol = dataclasses.replace(reuse, backend=backend).solve(problem, x0, a0=local.a, callback=kill_after_the_turn)
    assert killed and backend.replacements == 1
    _same(sol, one)
    two = reuse.solve(problem, x0, a0=local.a)  # this session's two CPU devices
    np.testing.assert_allclose(two.theta, one.theta, rtol=1e-9, atol=0)
    np.testing.assert_allclose(two.a, one.a, rtol=1e-9, atol=0)


def test_a_worker_that_cannot_come_back_ends_the_solve_with_a_clear_error(case):
    problem, x0, solver, _ = case
    backend = mfcx.RayBackend(workers=2, max_replacements=0)

    def kill(rec: dict) -> None:
        if rec["iteration"] == 1:
            os.kill(backend.actor_pids()[0], signal.SIGKILL)

    with pytest.raises(mfcx.WorkerLost, match="shard 0"):
        dataclasses.replace(solver, backend=backend).solve(problem, x0, callback=kill)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"workers": 0}, "backend.workers"),
        ({"address": " "}, "backend.address"),
        ({"cpus_per_worker": -1}, "backend.cpus_per_worker"),
        ({"max_replacements": -1}, "backend.max_replacements"),
    ],
)
def test_bad_ray_settings_are_refused_by_name(kw, message):
    with pytest.raises(ValueError, match=message):
        mfcx.RayBackend(**kw)


def test_without_ray_installed_the_command_line_says_so_in_one_line(tmp_path):
    fake = tmp_path / "site" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named ray')\n")
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), ENV.get("PYTHONPATH", "")])}
    res = run_mfcx(
        "solve", "quadrotor", "--agents", "4", *TOY, "--backend", "ray", "--out", str(tmp_path / "r"), env=env
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "ray" in lines[0] and "pip install" in lines[0], res.stderr
    assert not (tmp_path / "r").exists()  # nothing half-written


def test_workers_without_the_ray_backend_are_refused():
    res = run_mfcx("solve", "quadrotor", "--agents", "4", "--workers", "2")
    assert res.returncode == 2 and "--backend ray" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_an_address_where_no_cluster_answers_gives_one_line_and_status_2(tmp_path):
    res = run_mfcx(
        "solve", "quadrotor", "--agents", "4", *TOY, "--backend", "ray", "--address", "127.0.0.1:1",
        "--out", str(tmp_path / "r"), timeout=120,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "backend.address" in lines[0] and "127.0.0.1:1" in lines[0], res.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow  # two command-line solves and a Ray start (about 2 minutes on 2 busy cores); the in-process
# equality above and benchmarks/backends.py --ray cover the same blocks
def test_the_command_line_solves_on_ray_workers_with_the_local_result(tmp_path):
    args = ["solve", "quadrotor", "--agents", "6", *TOY, "--no-plots", "--quiet"]
    local = run_mfcx(*args, "--out", str(tmp_path / "local"), env=ENV_FUSED)  # bit for bit: XLA's fusions
    on_ray = run_mfcx(*args, "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray"), env=ENV_FUSED)
    assert local.returncode == 0 and on_ray.returncode == 0, (local.stderr, on_ray.stderr)
    with np.load(tmp_path / "local" / "solution.npz") as a, np.load(tmp_path / "ray" / "solution.npz") as b:
        for key in ("theta", "states", "a"):
            np.testing.assert_array_equal(a[key], b[key])
    assert 'type = "ray"' in (tmp_path / "ray" / "config.toml").read_text()


# a float64 solve of 12 quadrotors checkpointed at every outer iteration, long enough to be killed in the middle
DRIVER_RUN = [
    "--agents",
    "12",
    *("--set", "solver.precision=float64", "--set", "solver.max_outer=8", "--set", "solver.tol=1e-9"),
    *("--set", "solver.lbfgs.iterations=4", "--set", "problem.n=10", "--set", "expansion.tol=0"),
    *("--set", "solver.chunk=4", "--checkpoint-every", "1", "--no-plots", "--no-exact", "--quiet"),
]


def _index(path):
    import json

    with np.load(path, allow_pickle=False) as f:
        return json.loads(str(f["__meta__"]))


def test_a_killed_driver_resumes_from_the_workers_shard_checkpoints(tmp_path):
    import subprocess
    import sys
    import time

    # XLA's fusions in all three processes: the workers' one-device programs give the local backend's bits with them
    local = run_mfcx("solve", "quadrotor", *DRIVER_RUN, "--out", str(tmp_path / "local"), env=ENV_FUSED)
    assert local.returncode == 0, local.stderr
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "mfcx.cli", "solve", "quadrotor", *DRIVER_RUN, "--backend", "ray", "--workers", "2"]
    proc = subprocess.Popen([*cmd, "--out", str(out)], env=ENV_FUSED, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not ((out / "checkpoint.npz").exists() and _index(out / "checkpoint.npz")["iteration"] >= 3):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() - t0 < 400, "no checkpoint of iteration 3"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # the driver, mid-solve: its workers' cluster goes with it
    proc.wait()
    index = _index(out / "checkpoint.npz")
    assert not (out / "summary.json").exists() and index["iteration"] < 8
    # per shard: two files, one per worker, each of its own 2 and 1 blocks of 4 agents; no file holds them all
    assert [e["agents"] for e in index["shards"]] == [[0, 8], [8, 12]]
    assert "theta" not in mfcx._io.entry_names(out / "checkpoint.npz")
    # resumed on the local backend (the backend never changes the iterates): the shards the workers wrote are read
    # by another kind of process, and no second Ray cluster is started
    res = run_mfcx(
        "solve", "--resume", str(out), "--backend", "local", "--quiet", "--no-plots", "--no-exact", env=ENV_FUSED
    )
    assert res.returncode == 0, res.stderr
    with np.load(tmp_path / "local" / "solution.npz") as a, np.load(out / "solution.npz") as b:
        for key in ("theta", "states", "a"):
            np.testing.assert_array_equal(a[key], b[key])


# about 30 s on 2 cores (two streams of three shards, a worker's restart), by `pytest -m slow`; the default run keeps a
# replacement's replay within one solve (above), and `python benchmarks/scale.py --backend ray` streams on workers
@pytest.mark.slow
def test_a_streamed_reuse_on_ray_prepares_each_program_once_and_survives_a_kill_in_a_later_shard(case, tmp_path):
    """The shards of one size share their programs on the workers as on the local backend (a million agents: 40
    shards of 25,000 each prepared them again, 150 s of 2,658). Truth: the same stream on ONE local device, to the
    last bit, shard file by shard file; a worker killed in the second shard is replaced by one that prepares the kept programs
    from the journal (the driver no longer holds the first shard's arrays) and gives the same bits. Once the
    stream has let go of its programs, the workers forget them at the next flush (a solve's first placement)."""
    from mfcx import _stream

    problem, _, solver, local = case
    reuse = dataclasses.replace(solver, outer=mfcx.Reuse(), stop="agents", max_outer=2, chunk=2)
    backend = mfcx.RayBackend(workers=2)
    args = (problem, local.a)
    kw = {"shard_agents": 5, "sample": 4}
    one = dataclasses.replace(reuse, backend=mfcx.LocalBackend(devices=1))  # the workers' one-device programs
    ref, ref_summary = _stream.stream_reuse(*args, one, problem.initial, N_AGENTS, 1, tmp_path / "local", **kw)
    prepares, firsts, killed, replaced = [], [], [], []
    original = mfcx.RayBackend.prepare

    def count(self, plan, *a, **k):
        prepares.append(plan)
        return original(self, plan, *a, **k)

    def kill_in_shard_2(rec: dict) -> None:
        firsts.append(rec["iteration"] == 1)
        if sum(firsts) == 2 and not killed:  # the second shard's first pass: its programs are the first shard's
            killed.append(backend.actor_pids()[1])
            os.kill(killed[0], signal.SIGKILL)

    on_ray = dataclasses.replace(reuse, backend=backend)
    mp = pytest.MonkeyPatch()
    mp.setattr(mfcx.RayBackend, "prepare", count)
    try:
        sol, summary = _stream.stream_reuse(
            *args, on_ray, problem.initial, N_AGENTS, 1, tmp_path / "ray", callback=kill_in_shard_2,
            on_shard=lambda entry: replaced.append(backend.replacements), **kw,
        )  # fmt: skip
    finally:
        mp.undo()
    assert killed and replaced == [0, 1, 0] and killed[0] not in backend.actor_pids()  # each shard: its own count
    # shards of 5, 5 and 2 agents: one set of programs for the first two (3 blocks of 2: both workers), one for the
    # last (1 block: one worker)
    sizes = collections.Counter(prepares)
    assert len(sizes) == 2 and len(set(sizes.values())) == 1, sizes
    # the swarm's metrics: from the shards' sums (as on the local backend: the same numbers, to round-off)
    assert summary.keys() == ref_summary.keys()
    for key in ("objective_Jr", "mean_final_distance", "max_final_distance", "fraction_within_0_5"):
        assert summary[key] == pytest.approx(ref_summary[key], rel=1e-12), key
    dims = (problem.dynamics.state_dim, problem.n, problem.dynamics.control_dim)
    index = json.loads((tmp_path / "local" / "agents" / "index.json").read_text())["shards"]
    for entry in index:
        mine = _stream.read_shard(tmp_path / "ray" / "agents", entry, dims)
        theirs = _stream.read_shard(tmp_path / "local" / "agents", entry, dims)
        assert_same_bits(mine["theta"], theirs["theta"], err_msg=entry["file"])
    assert_same_bits(sol.theta, ref.theta)
    held = backend.worker_programs()
    assert len(held[0]) == len(prepares)  # both sizes' programs, each once
    del sol, ref
    gc.collect()
    backend.session.flush()  # what the next solve does first
    assert backend.worker_programs() == [[], []]  # the stream let go of its programs: the workers forgot them


@pytest.mark.slow  # two small solves and two Ray worker starts (about 15 s), by `pytest -m slow`
def test_a_kept_program_is_prepared_again_on_workers_started_afresh(case):
    """A program kept by the driver (``PrimalDual.solve``'s cache) whose workers were replaced by new ones (other
    settings, or a worker lost for good) is prepared in the new workers at its next run, not re-traced by the
    driver. Truth: the first solve's result, which the second repeats."""
    problem, x0, solver, _ = case
    backend = mfcx.RayBackend(workers=2)
    on_ray = dataclasses.replace(solver, backend=backend, max_outer=2)
    programs: dict = {}
    first = on_ray.solve(problem, x0, programs=programs)
    backend.session.close_actors()  # new workers at the next placement: none of the kept programs
    prepares = []
    mp = pytest.MonkeyPatch()
    mp.setattr(mfcx.RayBackend, "prepare", lambda self, *a, **k: prepares.append(a) or None)
    try:
        again = on_ray.solve(problem, x0, programs=programs)
    finally:
        mp.undo()
    assert prepares == []  # every program came from the cache
    _same(again, first)
    assert all(backend.worker_programs())  # the new workers hold them
