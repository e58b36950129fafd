"""Test set-up: float64 everywhere accuracy is asserted, and two CPU devices so the sharded agent axis runs."""

import os

os.environ.setdefault("MFCX_COMPILATION_CACHE", "off")

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)


@pytest.fixture(scope="session")
def toy_quad_run(tmp_path_factory):
    """ONE real toy quadrotor run (6 agents, 8 steps, 2 dual updates, figures drawn), solved once per session by
    the command line. Read-only: tests that damage or extend it work on a copy."""
    from helpers import TOY, mfcx

    out = tmp_path_factory.mktemp("toy-run") / "quad"
    res = mfcx("solve", "quadrotor", "--agents", "6", "--out", str(out), "--quiet", *TOY)
    assert res.returncode == 0, res.stderr
    return out
