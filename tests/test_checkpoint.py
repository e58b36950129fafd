"""Checkpoints, resume, graceful stops and numerical faults: real solves, killed and resumed for real.

The truth everywhere is an uninterrupted run of the same config: a resumed run must end on the same
iterates (float64 on CPU, to 1e-12; in practice bit for bit; float32, the command line's default, bit for bit).
Kills come at a seeded random moment (the seed is printed) and, deterministically, between the fsync of a new
checkpoint's temporary file and its rename.
"""

import json
import os
import random
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfcx
from catalogue import BIT_REPRODUCIBLE, PRIMAL_SOLVERS, REUSE_TOO, outer_loop, pairs
from helpers import ENV
from helpers import mfcx as mfcx_cli
from mfcx._agent import agent_cost
from mfcx._config import load_toml
from mfcx._presets import PRESETS
from mfcx._progress import Progress, RunLog, estimate_remaining
from mfcx._run_files import load_preconditioner, load_solution

# a float64 quadrotor solve long enough (tol unreachable) to be killed in the middle: LONG_OUTER outer iterations
# take about 5 s on 2 busy cores (measured: 100 took about 10 s)
LONG_OUTER = 50
LONG = [
    "--agents",
    "24",
    "--set",
    "solver.precision=float64",
    "--set",
    f"solver.max_outer={LONG_OUTER}",
    "--set",
    "solver.lbfgs.iterations=4",
    "--set",
    "solver.tol=1e-9",
    "--set",
    "problem.n=10",
    "--set",
    "expansion.tol=0",  # one stage: the checkpoints of a solve that refits its features are tested in test_refine_runs
    "--checkpoint-every",
    "1",
    "--no-plots",
    "--no-exact",
]


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mfcx.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"solve ended before {path.name} appeared: {proc.stderr.read()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"no {path.name} after {timeout} s")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference_dir(tmp_path_factory) -> Path:
    """The uninterrupted run of LONG."""
    out = tmp_path_factory.mktemp("ref") / "run"
    res = mfcx_cli("solve", "quadrotor", *LONG, "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="module")
def reference(reference_dir) -> dict:
    arrays, _ = load_solution(reference_dir / "solution.npz")
    return arrays


def _assert_same_iterates(run: Path, reference: dict) -> None:
    arrays, _ = load_solution(run / "solution.npz")
    np.testing.assert_allclose(arrays["a"], reference["a"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(arrays["theta"], reference["theta"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(arrays["states"], reference["states"], rtol=0, atol=1e-12)


def _test_seed() -> int:
    """A fresh seed each run, printed (pytest shows it with a failure); MFCX_TEST_SEED=S repeats run S."""
    seed = int(os.environ.get("MFCX_TEST_SEED") or secrets.randbelow(2**32))
    print(f"seed {seed} (repeat with MFCX_TEST_SEED={seed})")
    return seed


def _tmp_files(run: Path) -> list[Path]:
    return sorted(p for p in run.iterdir() if p.name.endswith(".tmp"))


def _meta(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return json.loads(str(f["__meta__"]))


def _load_checkpoint(run: Path, path: Path):
    """The checkpoint at ``path`` read as a resume of the run in ``run`` reads it: checked against the problem and
    solver settings of the run's own config, every array against its schema."""
    cfg = load_toml(run / "config.toml", PRESETS)
    problem, solver = mfcx.build_problem(cfg), mfcx.build_solver(cfg.solver)
    return mfcx.Checkpointer.for_solve(path, problem, solver).load(solver.snapshot_template(problem))


def _same_history(ours: list[dict], theirs: list[dict]) -> None:
    """Records of the same iterations, wall times aside."""
    assert len(ours) <= len(theirs)
    for mine, ref in zip(ours, theirs, strict=False):
        assert {k: v for k, v in mine.items() if k != "wall_time_s"} == {
            k: v for k, v in ref.items() if k != "wall_time_s"
        }


def test_sigkill_at_a_random_moment_then_resume_gives_the_uninterrupted_result(tmp_path, reference):
    out = tmp_path / "run"
    delay = random.Random(_test_seed()).uniform(0.0, 0.4)  # a random moment after the first checkpoint
    proc = _start("solve", "quadrotor", *LONG, "--out", str(out), "--quiet")
    _wait_for(out / "checkpoint.npz", proc)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    ck = _meta(out / "checkpoint.npz")
    print(f"killed {delay:.3f} s after the first checkpoint; the checkpoint holds iteration {ck['iteration']}")
    # 0.4 s after the first checkpoint the run is still going (LONG_OUTER iterations take about 5 s)
    assert not (out / "summary.json").exists()
    # whatever instant the kill hit, the checkpoint is whole and readable, and at most the one file being
    # written when the process died is left as a temporary file
    assert ck["format"] == "mfcx.checkpoint" and 1 <= ck["iteration"] < LONG_OUTER
    assert len(_tmp_files(out)) <= 1, _tmp_files(out)
    res = mfcx_cli("solve", "--resume", str(out), "--quiet", "--no-plots", "--no-exact")
    assert res.returncode == 0, res.stderr
    _assert_same_iterates(out, reference)
    assert _tmp_files(out) == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outer_iterations"] == LONG_OUTER and summary["stopped"] == "max_outer"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["resumed"][0]["from_iteration"] == ck["iteration"]


# Runs the command line in a process that SIGKILLs itself at its K-th rename of a temporary file onto
# checkpoint.npz: the new checkpoint is written and fsynced (mfcx._io._atomic), the rename has not happened.
KILL_AT_RENAME = """
import os, signal, sys
from pathlib import Path

k, renames, rename = int(sys.argv[1]), 0, os.replace


def replace(src, dst, *args, **kwargs):
    global renames
    if Path(dst).name == "checkpoint.npz":
        renames += 1
        if renames == k:
            os.kill(os.getpid(), signal.SIGKILL)
    return rename(src, dst, *args, **kwargs)


os.replace = replace
from mfcx.cli import main

sys.exit(main(sys.argv[2:]))
"""


def test_sigkill_between_the_temporary_checkpoint_and_its_rename_keeps_the_old_one(tmp_path, reference_dir, reference):
    out = tmp_path / "run"
    k = 3  # --checkpoint-every 1: the 3rd rename would replace iteration 2's checkpoint by iteration 3's
    res = subprocess.run(
        [sys.executable, "-c", KILL_AT_RENAME, str(k), "solve", "quadrotor", *LONG, "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert res.returncode == -signal.SIGKILL, (res.returncode, res.stderr)
    assert not (out / "summary.json").exists()
    # the old checkpoint is intact: it loads with the run's problem and settings, and it is iteration k - 1
    # of the uninterrupted run
    old = _load_checkpoint(out, out / "checkpoint.npz")
    assert old.iteration == k - 1 and len(old.history) == k - 1
    full = _meta(reference_dir / "checkpoint.npz")["history"]
    _same_history(old.history, full)
    # the new one was complete in its temporary file (nothing can remove it at a SIGKILL; the resume removes it
    # without reading it): proof that the kill came after the fsync and before the rename
    tmp = _tmp_files(out)
    assert len(tmp) == 1 and tmp[0].name.startswith(".checkpoint.npz."), tmp
    new = _load_checkpoint(out, tmp[0])
    assert new.iteration == k
    _same_history(new.history, full)
    res = mfcx_cli("solve", "--resume", str(out), "--quiet", "--no-plots", "--no-exact")
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "meta.json").read_text())["resumed"][0]["from_iteration"] == k - 1
    _assert_same_iterates(out, reference)
    assert _tmp_files(out) == []  # the resume removed what the killed writer left behind


@pytest.mark.slow  # 35 s; by default a SIGINT stops and resumes a real reuse process (below) and SIGTERM a solve
def test_sigint_stops_after_the_iteration_with_checkpoint_and_summary(tmp_path, reference):
    out = tmp_path / "run"
    proc = _start("solve", "quadrotor", *LONG, "--out", str(out))
    _wait_for(out / "checkpoint.npz", proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "SIGINT" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is False and summary["stopped"] == "interrupted"
    done = summary["outer_iterations"]
    assert 1 <= done < LONG_OUTER
    assert summary["checkpoint_iteration"] == done
    ck = json.loads(str(np.load(out / "checkpoint.npz", allow_pickle=False)["__meta__"]))
    assert ck["iteration"] == done and len(ck["history"]) == done
    assert "interrupted" in (out / "log.txt").read_text() or "SIGINT" in (out / "log.txt").read_text()
    # the interrupted run continues to the uninterrupted result
    res = mfcx_cli("solve", "--resume", str(out), "--quiet", "--no-plots", "--no-exact")
    assert res.returncode == 0, res.stderr
    _assert_same_iterates(out, reference)


def test_sigterm_stop_then_resume_refusals(tmp_path, reference):
    res = mfcx_cli("solve", "--resume", str(tmp_path / "nothing"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "not a run directory" in res.stderr
    out = tmp_path / "run"
    proc = _start("solve", "quadrotor", *LONG, "--out", str(out), "--quiet")
    _wait_for(out / "checkpoint.npz", proc)
    proc.send_signal(signal.SIGTERM)  # SIGTERM is a graceful stop too
    proc.communicate(timeout=120)
    assert proc.returncode == 143
    assert json.loads((out / "summary.json").read_text())["stopped"] == "interrupted"
    res = mfcx_cli("solve", "quadrotor", "--resume", str(out), "--agents", "25")
    assert res.returncode == 2 and "differs from the run's config" in res.stderr, res.stderr
    res = mfcx_cli("solve", "--resume", str(out), "--set", "solver.proximal.gamma=3")
    assert res.returncode == 2 and "would change the run's config" in res.stderr, res.stderr
    # the iteration budget alone may change: the run continues to the new max_outer
    done = json.loads((out / "summary.json").read_text())["outer_iterations"]
    more = ["--set", f"solver.max_outer={done + 2}", "--quiet", "--no-plots", "--no-exact"]
    res = mfcx_cli("solve", "--resume", str(out), *more)
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "summary.json").read_text())["outer_iterations"] == done + 2
    assert f"max_outer = {done + 2}" in (out / "config.toml").read_text()
    blob = (out / "checkpoint.npz").read_bytes()
    (out / "checkpoint.npz").write_bytes(blob[: len(blob) // 2])
    res = mfcx_cli("solve", "--resume", str(out))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "checkpoint.npz" in res.stderr and "Traceback" not in res.stderr


# ----------------------------------------------------------------------------- in-process (Python API)


def _point_mass_problem(dynamics=None, n=10):
    dyn = dynamics or mfcx.CustomDynamics(fn=lambda t, z, u: jnp.concatenate([z[3:], u - 0.5 * z[3:]]), d=6, q=3)
    return mfcx.Problem(
        dynamics=dyn,
        kernel=mfcx.GaussianKernel(alpha=50.0),
        expansion=mfcx.KernelExpansion(mfcx.RandomFourierFeatures.sample(jax.random.PRNGKey(0), r=16, alpha=50.0)),
        terminal_cost=mfcx.QuadraticTerminal(alpha3=200.0, target=(0.0, 0.0, 3.0, 0.0, 0.0, 0.0)),
        initial=mfcx.GaussianInitial(mean=np.zeros(6), cov=0.01),
        grid=mfcx.TimeGrid(T=1.0, n=n),
    )


def _checkpointer(problem, solver, path, every=1):
    return mfcx.Checkpointer.for_solve(path, problem, solver, every=every)


# the fallback switches at update 7 (every update counts as no progress), after the resume at 6: the resumed
# solve must restart from the start controls the checkpoint holds
SWITCH_AFTER_RESUME = {mfcx.Fallback: {"patience": 6, "progress": 1e-9}}


def _resume_cases() -> list:
    """Run by default: the shipped primal solvers (L-BFGS, iLQR) with the default outer loop (Fallback: the largest
    state, holding an AndersonDual and a ProximalJacobi state, with its switch and restart after the resume), and
    L-BFGS with Reuse and with NewtonDual (its adaptive step's share and last residual in its state); the other pairs (L-BFGS then iLQR, optax's zoom L-BFGS, the paper's ProximalDual, whose
    state is ``a`` alone, ...) by `pytest -m slow` (each case is mostly compilation: 15-45 s on 2 cores). The
    switch's resume runs by default from the command line: the checkpointed reuse below resumes the default reuse
    solver, L-BFGS then iLQR, and goes past its switch."""

    def default(p, o) -> bool:
        shipped = p.values[0] in (mfcx.LBFGS, mfcx.ILQR)
        lbfgs_with = p.values[0] is mfcx.LBFGS and o.values[0] in (mfcx.Reuse, mfcx.NewtonDual)
        return (shipped and o.values[0] is mfcx.Fallback) or lbfgs_with

    return pairs(PRIMAL_SOLVERS, REUSE_TOO, slow=lambda p, o: not default(p, o))


@pytest.mark.parametrize(("primal", "outer"), _resume_cases())
def test_api_resume_continues_with_the_same_iterates(tmp_path, primal, outer):
    """Every primal solver with every outer loop: interrupted, checkpointed and resumed, it goes on with the
    iterates of the uninterrupted solve, to the last bit (the solve runs on the 2 devices; the resume of the
    bit-reproducible solvers on in-process shards: the backend is not a setting)."""
    problem = _point_mass_problem()
    x0 = problem.initial.sample(10, 0)
    a0 = np.random.default_rng(2).normal(size=(problem.n, problem.r)) if outer.needs_prices else None
    solver = mfcx.PrimalDual(
        primal=primal(iterations=3), outer=outer_loop(outer, SWITCH_AFTER_RESUME), tol=1e-300, max_outer=9, chunk=4
    )
    full = solver.solve(problem, x0, a0=a0)
    if outer is mfcx.Fallback:  # the switch, with its restart from the start controls, comes after the resume
        assert [h["outer_stage"] for h in full.history] == [1] * 7 + [2] * 2
    ck = _checkpointer(problem, solver, tmp_path / "ck.npz", every=4)
    calls = iter(range(100))
    part = solver.solve(problem, x0, a0=a0, checkpoint=ck, should_stop=lambda: next(calls) >= 5)  # stop after it. 6
    assert part.stop_reason == "interrupted" and part.outer_iterations == 6 and part.checkpoint_iteration == 6
    state = ck.load(solver.snapshot_template(problem))
    assert state.iteration == 6 and len(state.history) == 6
    if primal in BIT_REPRODUCIBLE:
        solver = replace(solver, backend=mfcx.InProcessShards(shards=2))
    rest = solver.solve(problem, x0, resume=state, a0=a0)
    assert rest.outer_iterations == 9
    np.testing.assert_array_equal(rest.theta, full.theta)
    np.testing.assert_array_equal(rest.a, full.a)
    for h_full, h_rest in zip(full.history, rest.history, strict=True):
        assert h_full["objective_Jr"] == h_rest["objective_Jr"]


def test_float32_resume_continues_with_bit_identical_iterates(tmp_path):
    """The same in float32, the command line's default precision: the checkpoint keeps float32 arrays as they are.

    One uninterrupted checkpointed solve, whose checkpoint of iteration 6 is kept aside, and its resume.
    """
    path, kept = tmp_path / "ck.npz", tmp_path / "ck-6.npz"
    with jax.enable_x64(False):
        problem = _point_mass_problem()
        x0 = problem.initial.sample(10, 0)
        solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-9, max_outer=9)

        def keep(iteration: int) -> None:
            if iteration == 6:  # the index and its shard files
                mfcx._checkpoint.copy(path, kept)

        ck = mfcx.Checkpointer.for_solve(path, problem, solver, every=3, on_write=keep)
        full = solver.solve(problem, x0, checkpoint=ck)
        state = mfcx.Checkpointer.for_solve(kept, problem, solver).load(solver.snapshot_template(problem))
        assert state.iteration == 6 and state.theta.dtype == state.a.dtype == np.float32
        assert {leaf.dtype for leaf in state.primal if leaf.dtype.kind == "f"} == {np.dtype(np.float32)}
        rest = solver.solve(problem, x0, resume=state)
    assert full.theta.dtype == rest.theta.dtype == np.float32
    assert rest.outer_iterations == full.outer_iterations == 9
    np.testing.assert_array_equal(rest.theta, full.theta)
    np.testing.assert_array_equal(rest.a, full.a)
    np.testing.assert_array_equal(rest.states, full.states)
    _same_history(rest.history, full.history)


def test_same_config_and_seed_give_the_same_result():
    problem = _point_mass_problem()
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-9, max_outer=4)
    one = solver.solve(problem, problem.initial.sample(7, 3))
    two = solver.solve(problem, problem.initial.sample(7, 3))
    np.testing.assert_array_equal(one.theta, two.theta)
    np.testing.assert_array_equal(one.a, two.a)


def test_checkpoint_refuses_another_problem_or_other_settings(tmp_path):
    problem = _point_mass_problem()
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), tol=1e-9, max_outer=2)
    ck = _checkpointer(problem, solver, tmp_path / "ck.npz")
    solver.solve(problem, problem.initial.sample(5, 0), checkpoint=ck)
    other = _point_mass_problem(n=12)
    with pytest.raises(ValueError, match="checkpoint of another problem"):
        _checkpointer(other, solver, tmp_path / "ck.npz").load(solver.snapshot_template(problem))
    faster = mfcx.PrimalDual(
        primal=mfcx.LBFGS(iterations=3), outer=mfcx.ProximalDual(gamma=20.0), tol=1e-9, max_outer=2
    )
    with pytest.raises(ValueError, match="other solver settings"):
        _checkpointer(problem, faster, tmp_path / "ck.npz").load(solver.snapshot_template(problem))
    with pytest.raises(ValueError, match=r"entry 'primal\.0'"):  # another primal state (4 curvature pairs, not 10)
        ck.load(mfcx.PrimalDual(primal=mfcx.LBFGS(memory=4)).snapshot_template(problem))


VMAX = 2.0


def _speed_limited(t, z, u):
    """A defective user model: sqrt(max(0, .)) has a NaN gradient once an agent's speed exceeds VMAX."""
    v = z[3:]
    limit = jnp.sqrt(jnp.maximum(0.0, 1.0 - jnp.sum(v**2) / VMAX**2))
    return jnp.concatenate([v, u * limit - 0.5 * v])


def test_dynamics_that_blow_up_stop_with_a_report_and_keep_the_last_good_checkpoint(tmp_path):
    """With the parallel line search, which checks the trial values alone, an agent steps to where the defective
    model's gradient is NaN: the solve stops with a report. The default backtracking search evaluates the
    gradient at its trial point and refuses a non-finite one, so the same solve never leaves finite ground."""
    problem = _point_mass_problem(mfcx.CustomDynamics(fn=_speed_limited, d=6, q=3))
    x0 = problem.initial.sample(8, 0)
    solver = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=1, search="parallel"), tol=1e-9, max_outer=40)
    ck = _checkpointer(problem, solver, tmp_path / "ck.npz")
    sol = solver.solve(problem, x0, checkpoint=ck)
    assert sol.stop_reason == "nonfinite" and not sol.converged
    bad = sol.history[-1]
    k = bad["iteration"]
    assert k > 1, "the fault must come after good iterations for this test to mean anything"
    # independent count: agents whose gradient at the faulty iterate is not finite
    assert f"numerical fault at outer iteration {k}: {bad['nonfinite_agents']} of 8 agents" in sol.fault
    assert "first offending quantity: gradient" in sol.fault
    assert bad["nonfinite_agents"] >= 1
    # the checkpoint and the returned iterate are the last good ones: finite, iteration k - 1
    state = ck.load(solver.snapshot_template(problem))
    assert state.iteration == k - 1 == sol.checkpoint_iteration
    np.testing.assert_array_equal(state.theta, sol.theta)
    grads = jax.vmap(jax.grad(lambda th, x: agent_cost(problem, x, th, jnp.asarray(sol.a))))(
        jnp.asarray(sol.theta), jnp.asarray(x0)
    )
    assert np.all(np.isfinite(np.asarray(grads)))
    # the backtracking search goes past that iteration on finite ground
    careful = replace(solver, primal=mfcx.LBFGS(iterations=1), max_outer=k + 2).solve(problem, x0)
    assert careful.stop_reason == "max_outer" and np.all(np.isfinite(careful.theta)), careful.fault


def test_unconverged_agents_are_counted_against_an_independent_gradient():
    problem = _point_mass_problem()
    x0 = problem.initial.sample(12, 1)
    a = np.asarray(mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=3), max_outer=3, tol=1e-9).solve(problem, x0).a)
    tol = 0.05
    reuse = mfcx.PrimalDual(primal=mfcx.LBFGS(iterations=2), outer=mfcx.Reuse(), tol=tol, max_outer=1)
    sol = reuse.solve(problem, x0, a0=a)
    grads = jax.vmap(jax.grad(lambda th, x: agent_cost(problem, x, th, jnp.asarray(a))))(
        jnp.asarray(sol.theta), jnp.asarray(x0)
    )
    norms = np.linalg.norm(np.asarray(grads).reshape(12, -1), axis=1)
    assert sol.final["unconverged_agents"] == int(np.sum(norms > tol))
    assert 0 < sol.final["unconverged_agents"] <= 12


def test_a_checkpoint_due_by_count_waits_for_its_seconds_since_the_last_write(tmp_path):
    now = [100.0]
    ck = mfcx.Checkpointer(tmp_path / "ck.npz", every=2, min_seconds=10.0, clock=lambda: now[0])
    state = mfcx.Snapshot(
        iteration=2, theta=np.zeros((3, 2, 1)), a=np.zeros((2, 1)), primal=(), outer=(), x0_digest="0" * 64
    )
    now[0] = 105.0
    assert not ck.due(2) and not ck.due(3)  # 5 s since it was made
    now[0] = 110.0
    assert ck.due(2) and not ck.due(3)  # 10 s: every 2nd iteration again
    ck.write(state)
    assert (tmp_path / "ck.npz").is_file()
    now[0] = 119.0
    assert not ck.due(4)  # 9 s since the write
    now[0] = 120.5
    assert ck.due(4)
    assert all(mfcx.Checkpointer(tmp_path / "b.npz", every=2).due(i) for i in (2, 4, 6))  # 0 s: by count alone
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="checkpoint_seconds"):
            mfcx.Checkpointer(tmp_path / "c.npz", min_seconds=bad)


def test_time_left_follows_a_geometric_decrease():
    # criteria halving every iteration from 64 x tol: log2(ratio) iterations are left
    hist = [{"primal_grad_norm": 0.5 * 64 / 2**i, "dual_residual": 0.1, "mfc_grad_norm": 0.1} for i in range(5)]
    assert estimate_remaining(hist, 0.5, budget=100) == pytest.approx(2.0)
    assert estimate_remaining(hist, 0.5, budget=1) == 1.0
    rising = [{"primal_grad_norm": 1.0 + i, "dual_residual": 0.1, "mfc_grad_norm": 0.1} for i in range(5)]
    assert estimate_remaining(rising, 0.5, budget=100) is None
    # a reuse run stops on the primal criterion alone: a stalled dual residual does not matter there
    stalled = [{"primal_grad_norm": 0.5 * 64 / 2**i, "dual_residual": 50.0, "mfc_grad_norm": 0.1} for i in range(5)]
    assert estimate_remaining(stalled, 0.5, budget=100) is None
    assert estimate_remaining(stalled, 0.5, budget=100, keys=("primal_grad_norm",)) == pytest.approx(2.0)


def test_time_left_is_the_trend_of_the_current_stage_only():
    """After a refit (a new ``expansion_stage``) or the outer loop's switch (``outer_stage``) the criteria jump; the
    estimate is the trend of the records since then: "?" until it has three, then the new stage's own rate (over
    the jump it said 120 iterations left at quad-1k, which converged 8 updates later)."""
    import io

    def rec(i, value, expansion_stage=0, outer_stage=1):
        crit = {"primal_grad_norm": value, "dual_residual": 0.1, "mfc_grad_norm": 0.1, "worst_agent_grad_norm": value}
        crit |= {"objective_Jr": 1.0, "unconverged_agents": 0}
        return {"iteration": i, **crit, "wall_time_s": float(i), "expansion_stage": expansion_stage,
                "outer_stage": outer_stage}  # fmt: skip

    before = [rec(i + 1, 0.5 * 64 / 2**i) for i in range(5)]  # halving to 4 x tol
    after = [rec(6 + i, 0.5 * 32 / 4**i, expansion_stage=1) for i in range(3)]  # jumps to 32 x tol, then / 4
    with Progress(100, 0.5, mode="quiet", stream=io.StringIO(), live=False) as p:
        for r in before + after[:2]:
            p(r)
        assert p.eta_seconds() is None  # two records of the new stage: no trend yet
        p(after[2])
        # log2(32 / 16) / 2 = 0.5 iterations of the new stage's rate, at the run's 1 s per iteration
        assert p.eta_seconds() == pytest.approx(0.5)
        assert estimate_remaining(before + after, 0.5, budget=100) != pytest.approx(0.5)  # the mixed trend
    switched = before + [rec(6 + i, 0.5 * 32 / 4**i, outer_stage=2) for i in range(3)]
    with Progress(100, 0.5, mode="quiet", stream=io.StringIO(), live=False) as p:
        for r in switched:
            p(r)
        assert p.eta_seconds() == pytest.approx(0.5)


def test_progress_plain_lines_and_log(tmp_path):
    import io

    stream = io.StringIO()
    log = RunLog(tmp_path / "run" / "log.txt")
    log.write("before the run directory exists")
    (tmp_path / "run").mkdir()
    rec = {
        "iteration": 1,
        "primal_grad_norm": 2.0,
        "dual_residual": 1.0,
        "mfc_grad_norm": 3.0,
        "worst_agent_grad_norm": 9.0,
        "objective_Jr": 5.0,
        "unconverged_agents": 4,
        "wall_time_s": 0.1,
    }
    with Progress(10, 0.5, mode="normal", log=log, stream=stream, live=False) as p:
        p(rec)
        p.note("verbose detail", verbose_only=True)
    log.close()
    assert "iter    1" in stream.getvalue() and "unconverged 4" in stream.getvalue()
    assert "verbose detail" not in stream.getvalue()
    text = (tmp_path / "run" / "log.txt").read_text().splitlines()
    assert text[0].endswith("before the run directory exists") and "primal 2.000e+00" in text[1]
    assert "verbose detail" in text[2]
    quiet = io.StringIO()
    with Progress(10, 0.5, mode="quiet", stream=quiet, live=False) as p:
        p(rec)
    assert quiet.getvalue() == ""


def test_reuse_is_checkpointed_and_resumes_to_the_uninterrupted_result(tmp_path, reference_dir):
    args = ["--agents", "24", "--seed", "5", "--checkpoint-every", "1", "--no-plots", "--no-exact"]
    # the default reuse solver (L-BFGS, then iLQR), its switch brought forward from pass 10 to 4: the resume crosses it
    args += ["--set", "solver.max_outer=7", "--set", "solver.switch.after=4"]
    full = tmp_path / "full"
    res = mfcx_cli("reuse", str(reference_dir), *args, "--out", str(full), "--quiet")
    assert res.returncode == 0, res.stderr
    summary = json.loads((full / "summary.json").read_text())  # the reuse's default solver (solver.primal auto)
    assert summary["primal_solver"] == "LBFGS for 4 updates, then ILQR", summary["primal_solver"]
    assert summary["precondition"]["agents"] > 0  # its L-BFGS preconditioned by the source run's solved agents
    out = tmp_path / "cut"
    proc = _start("reuse", str(reference_dir), *args, "--out", str(out), "--quiet")
    _wait_for(out / "checkpoint.npz", proc)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    cut = json.loads((out / "summary.json").read_text())
    assert cut["stopped"] == "interrupted" and cut["outer_iterations"] < 4, cut  # stopped before the switch
    kept = load_preconditioner(out / "precondition.npz")
    res = mfcx_cli("reuse", "--resume", str(out), "--quiet", "--no-plots", "--no-exact")
    assert res.returncode == 0, res.stderr
    assert load_preconditioner(out / "precondition.npz") == kept == load_preconditioner(full / "precondition.npz")
    ref, _ = load_solution(full / "solution.npz")
    _assert_same_iterates(out, ref)
    np.testing.assert_array_equal(ref["a"], load_solution(reference_dir / "solution.npz")[0]["a"])  # a fixed


def test_cli_numerical_fault_exits_3_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    """The command line with a model that blows up (swapped in for the preset's: configs cannot hold code), with
    the parallel line search, which steps there (the previous test)."""
    import mfcx._pipeline
    from mfcx import cli

    bad = _point_mass_problem(mfcx.CustomDynamics(fn=_speed_limited, d=6, q=3))
    monkeypatch.setattr(mfcx._pipeline, "build_problem", lambda cfg, **kw: bad)
    out = tmp_path / "run"
    argv = ["solve", "quadrotor", "--agents", "8", "--out", str(out), "--quiet", "--no-plots", "--no-exact"]
    argv += ["--set", "solver.precision=float64", "--set", "solver.lbfgs.iterations=1", "--set", "solver.tol=1e-9"]
    argv += ["--set", "solver.proximal.gamma=10", "--checkpoint-every", "1", "--set", 'solver.lbfgs.search="parallel"']
    assert cli.main(argv) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mfcx: error: numerical fault at outer iteration"), err
    summary = json.loads((out / "summary.json").read_text())
    k = summary["outer_iterations"]
    assert summary["stopped"] == "numerical_fault" and summary["converged"] is False
    assert f"outer iteration {k}" in summary["fault"] and f"last good checkpoint: iteration {k - 1}" in err[0]
    assert not (out / "dual.npz").exists()  # a faulty run's a is not offered for reuse
    ck = json.loads(str(np.load(out / "checkpoint.npz", allow_pickle=False)["__meta__"]))
    assert ck["iteration"] == k - 1 == summary["checkpoint_iteration"]
    assert "numerical fault" in (out / "log.txt").read_text()
    assert jax.config.jax_enable_x64  # the in-process run left the test session's precision alone


def test_progress_live_display_shows_iteration_criteria_and_notes(monkeypatch):
    import io

    monkeypatch.setenv("COLUMNS", "200")  # rich's width off a terminal
    stream = io.StringIO()
    rec = {
        "iteration": 3,
        "primal_grad_norm": 2.0,
        "dual_residual": 1.0,
        "mfc_grad_norm": 3.0,
        "worst_agent_grad_norm": 9.0,
        "objective_Jr": 5.0,
        "wall_time_s": 0.3,
    }
    with Progress(10, 0.5, mode="verbose", stream=stream, live=True) as p:
        p(rec)
        p.note("checkpoint written after iteration 3", verbose_only=True)
    out = stream.getvalue()
    assert "3/10" in out and "primal 2.00e+00" in out and "(tol 0.5)" in out
    assert "checkpoint written after iteration 3" in out


def test_graceful_stop_turns_the_first_signal_into_a_request_and_restores_handlers():
    before = signal.getsignal(signal.SIGINT)
    seen = []
    with mfcx.GracefulStop(on_signal=seen.append) as stop:
        assert not stop()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert stop() and stop.name == "SIGTERM" and seen == ["SIGTERM"]
        with pytest.raises(KeyboardInterrupt):  # a second Ctrl-C aborts at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is before


def test_a_run_config_written_before_the_backtracking_default_resumes_with_the_parallel_search(tmp_path):
    """A run's config.toml from a release whose L-BFGS had only the parallel search has a [solver.lbfgs] table
    without ``search``: read as a run's config (resume, reuse) it is that search, so the solver's settings
    fingerprint is the one its checkpoint was written with; read as a user's config it is the new default."""
    from mfcx._checkpoint import settings_fingerprint
    from mfcx._config import load_run_config, load_toml
    from mfcx._presets import build_solver

    cfg = PRESETS["quadrotor"]
    text = cfg.to_toml()
    assert 'search = "backtracking"' in text
    (tmp_path / "config.toml").write_text(text.replace('search = "backtracking"\n', ""))
    earlier = replace(cfg, solver=replace(cfg.solver, lbfgs=replace(cfg.solver.lbfgs, search="parallel")))
    stored = load_run_config(tmp_path / "config.toml", PRESETS)
    assert stored == earlier and load_toml(tmp_path / "config.toml", PRESETS) == cfg
    assert (
        settings_fingerprint(build_solver(stored.solver).settings())
        == settings_fingerprint(build_solver(earlier.solver).settings())
        != settings_fingerprint(build_solver(cfg.solver).settings())
    )
    # a run written with the key keeps it
    (tmp_path / "config.toml").write_text(text)
    assert load_run_config(tmp_path / "config.toml", PRESETS) == cfg
