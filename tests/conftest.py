"""Test set-up: float64 everywhere accuracy is asserted, and two CPU devices so the sharded agent axis runs."""

import os
import shutil

os.environ.setdefault("MFCX_COMPILATION_CACHE", "off")
_OWN_CACHE = "MFCX_TEST_JAX_CACHE" not in os.environ  # helpers makes the session's cache folder, shared by workers

# Before JAX starts: helpers sets the tests' XLA flags (helpers.XLA_TEST_FLAGS, where it says why) and makes the
# session's compilation cache folder (MFCX_TEST_JAX_CACHE, set before xdist starts its workers, which inherit it).
import helpers  # noqa: E402, I001
import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)
# the in-process solves share the session's persistent compilation cache with the command-line ones: a test that
# solves, stops and resumes the same problem, or solves it on two backends, compiles each program once
jax.config.update("jax_compilation_cache_dir", helpers.CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


@pytest.fixture(scope="session")
def toy_quad_run(tmp_path_factory):
    """ONE real toy quadrotor run (6 agents, 8 steps, 2 dual updates, figures drawn), solved once per test session
    by the command line: the first xdist worker to need it solves it under a file lock in the folder the workers
    share, the other reads it (measured: about 25 s of a worker's time on 2 cores). Read-only: tests that damage or
    extend it work on a copy."""
    import fcntl

    from helpers import TOY, mfcx

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # the session's folder, above each worker's own
    out = shared / "toy-run" / "quad"
    out.parent.mkdir(exist_ok=True)
    with open(shared / "toy-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not (out / "summary.json").is_file():  # (the lock is held until the run is complete)
            res = mfcx("solve", "quadrotor", "--agents", "6", "--out", str(out), "--quiet", "--force", *TOY)
            assert res.returncode == 0, res.stderr
    return out


# The files by the time their tests took, longest first (measured: one default run on 2 cores, this release's
# flags), handed out in that order: with --dist loadfile a worker takes a whole file, so a long file handed out last
# runs alone at the end while the other worker idles (longest first keeps the two workers' ends close). Files not
# listed go last.
LONG_FILES = (  # seconds of each file's tests
    "test_checkpoint.py",  # 209
    "test_linear_quadratic.py",  # 185
    "test_ray.py",  # 137
    "test_refine_runs.py",  # 101
    "test_stream.py",  # 95 (118 with the slow run's stream from the start controls)
    "test_solver.py",  # 91
    "test_experiments.py",  # 89
    "test_stop_rule.py",  # 80 (its users_xla test in a process of its own: 40 s)
    "test_ilqr.py",  # 80
    "test_outer_loops.py",  # 63
    "test_plots.py",  # 45
    "test_cli.py",  # 42
    "test_x0.py",  # 37
    "test_nystrom.py",  # 30
    "test_commands.py",  # 30
    "test_report.py",  # 28
    "test_config_fuzz.py",  # 28
    "test_bare_install.py",  # 28
    "test_warm.py",  # 26
    "test_interaction.py",  # 25
    "test_hermite.py",  # 24
    "test_hostile_files.py",  # 22
    "test_viewer.py",  # 21
    "test_coupled_target.py",  # 20
    "test_features.py",  # 19
    "test_readme.py",  # 17
    "test_agent_problem.py",  # 13
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the order inside a file is kept


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """A ``users_xla`` test runs in a process of its own that compiles with XLA's fusions, as users do (this one
    compiles without them: helpers.FUSED), where it is a claim about the same bits of two differently built
    programs. That process runs pytest on the test alone (its fixtures are built there again); its report is
    this test's. Where this process already compiles as users do, the test runs here."""
    if pyfuncitem.get_closest_marker("users_xla") is None or helpers.FUSED:
        return None
    import subprocess
    import sys
    import tempfile

    env = {k: v for k, v in helpers.ENV_FUSED.items() if not k.startswith("PYTEST_XDIST")}
    env.pop("PYTEST_ADDOPTS", None)
    with tempfile.TemporaryDirectory(prefix="mfcx-users-xla-") as base:
        cmd = [sys.executable, "-m", "pytest", pyfuncitem.nodeid, "-n", "0", "-q", "-m", "users_xla"]
        cmd += ["-p", "no:cacheprovider", f"--basetemp={base}/t"]
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=pyfuncitem.config.rootpath, timeout=900)
    if res.returncode != 0:  # (5 where it collected nothing)
        pytest.fail(
            f"in a process of users' XLA flags ({env.get('XLA_FLAGS')!r}):\n{res.stdout[-6000:]}\n{res.stderr[-3000:]}"
        )
    return True


def pytest_sessionfinish(session, exitstatus):
    """The session's compilation cache is removed at its end (the controller's, after the workers are done)."""
    if _OWN_CACHE and not os.environ.get("PYTEST_XDIST_WORKER"):
        shutil.rmtree(helpers.CACHE, ignore_errors=True)
