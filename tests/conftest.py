"""Test set-up: float64 everywhere accuracy is asserted, and two CPU devices so the sharded agent axis runs."""

import os
import shutil

os.environ.setdefault("MFCX_COMPILATION_CACHE", "off")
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


def pytest_sessionfinish(session, exitstatus):
    """The session's compilation cache is removed at its end (the controller's, after the workers are done)."""
    if _OWN_CACHE and not os.environ.get("PYTEST_XDIST_WORKER"):
        shutil.rmtree(helpers.CACHE, ignore_errors=True)
