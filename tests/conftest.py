"""Test set-up: float64 everywhere accuracy is asserted, and two CPU devices so the sharded agent axis runs."""

import os
import shutil

os.environ.setdefault("MFCX_COMPILATION_CACHE", "off")
# XLA compiles the tests' programs without its backend (LLVM) optimisation: most of the suite's time is compiling
# small programs that then run for milliseconds. Measured on 2 cores, the whole run: 790 s against 901 s. The
# results are the same programs' (the tests' tolerances hold either way); `XLA_FLAGS= pytest` compiles as users do.
# Set before JAX starts, and inherited by the command-line tests' subprocesses.
# Not also --xla_cpu_use_fusion_emitters=false: measured, it cuts a toy solve's time by about 40 % and (with
# block_program's single trace) the whole run from 1,122 to 907 s, an hour apart; but its fusions differ between
# a batched and a single-agent program and between backends in the last bits, which seven tests catch: four
# Ray-equals-local tests (bit for bit), two batched-equals-alone tests (to 1e-11: 4e-11 apart) and the LQ reuse
# (one more pass). Users compile with XLA's defaults, which give the same bits, and those tests must check that.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
_OWN_CACHE = "MFCX_TEST_JAX_CACHE" not in os.environ  # helpers makes the session's cache folder, shared by workers

import jax  # noqa: E402
import pytest  # noqa: E402

import helpers  # noqa: E402  (sets MFCX_TEST_JAX_CACHE before xdist starts its workers, which inherit it)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)
# the in-process solves share the session's persistent compilation cache with the command-line ones: a test that
# solves, stops and resumes the same problem, or solves it on two backends, compiles each program once
jax.config.update("jax_compilation_cache_dir", helpers.CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


@pytest.fixture(scope="session")
def toy_quad_run(tmp_path_factory):
    """ONE real toy quadrotor run (6 agents, 8 steps, 2 dual updates, figures drawn), solved once per session by
    the command line. Read-only: tests that damage or extend it work on a copy."""
    from helpers import TOY, mfcx

    out = tmp_path_factory.mktemp("toy-run") / "quad"
    res = mfcx("solve", "quadrotor", "--agents", "6", "--out", str(out), "--quiet", *TOY)
    assert res.returncode == 0, res.stderr
    return out


# The files whose tests take longest (measured: minutes each on 2 cores), handed out first: with --dist loadfile
# a worker takes a whole file, so a long file collected last runs alone at the end while the other worker idles.
LONG_FILES = (  # seconds of each file's tests in one default run on 2 cores (this release, on a slow day)
    "test_checkpoint.py",  # 388
    "test_linear_quadratic.py",  # 208
    "test_ray.py",  # 203
    "test_solver.py",  # 158
    "test_experiments.py",  # 154
    "test_refine_runs.py",  # 150
    "test_stream.py",  # 138
    "test_ilqr.py",  # 125
    "test_hermite.py",  # 95
    "test_outer_loops.py",  # 106
    "test_nystrom.py",  # 96
    "test_plots.py",  # 86
    "test_cli.py",  # 76
    "test_x0.py",  # 76
    "test_report.py",  # 68
    "test_stop_rule.py",  # 63
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the order inside a file is kept


def pytest_sessionfinish(session, exitstatus):
    """The session's compilation cache is removed at its end (the controller's, after the workers are done)."""
    if _OWN_CACHE and not os.environ.get("PYTEST_XDIST_WORKER"):
        shutil.rmtree(helpers.CACHE, ignore_errors=True)
