"""What the command-line tests share: one persistent JAX compilation cache for the whole test session (toy runs
compile the same programs; later subprocesses load them instead of compiling again), the toy solver settings and
a runner for ``python -m mfcx.cli``."""

import os
import subprocess
import sys
import tempfile

CACHE = os.environ.get("MFCX_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="mfcx-test-jax-cache-")
os.environ["MFCX_TEST_JAX_CACHE"] = CACHE  # the same folder for every module of the session
ENV = {**os.environ, "MFCX_COMPILATION_CACHE": CACHE, "JAX_PLATFORMS": "cpu"}
TOY = [
    "--set",
    "solver.max_outer=2",
    "--set",
    "solver.iterations=3",
    "--set",
    "solver.gd_iterations=2",
    "--set",
    "problem.n=8",
]


def mfcx(*args: str, env: dict | None = None, cwd=None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``mfcx ARGS`` in a fresh process (as a user would) and capture its output."""
    return subprocess.run(
        [sys.executable, "-m", "mfcx.cli", *args],
        capture_output=True,
        text=True,
        env=env or ENV,
        cwd=cwd,
        timeout=timeout,
    )
