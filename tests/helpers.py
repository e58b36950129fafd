"""What the command-line tests share: one persistent JAX compilation cache for the whole test session (toy runs
compile the same programs; later subprocesses load them instead of compiling again), the toy solver settings, a
runner for ``python -m mfcx.cli`` and one for ``mfcx.cli.main`` in this process (refusals: no JAX start-up)."""

import os
import subprocess
import sys
import tempfile

# XLA compiles the tests' programs without its backend (LLVM) optimisation and without its CPU fusion emitters: most
# of the suite's time is compiling small programs that then run for milliseconds. Measured on 2 cores, the whole
# run: 790 s against 901 s for the first flag; with the second too, 858 s against 1,005 s the same evening (a toy
# solve's backend compile: 3.0 s against 5.4 s). The tests' tolerances hold either way. Set here, before JAX starts
# (tests/conftest.py imports this module first), and inherited by subprocesses; `XLA_FLAGS= pytest` compiles as
# users do (then the bit-for-bit tests below compare bit for bit, each in place).
USERS_FLAGS = "--xla_backend_optimization_level=0"  # XLA's fusions, as users compile (the LLVM passes aside)
XLA_TEST_FLAGS = USERS_FLAGS + " --xla_cpu_use_fusion_emitters=false"
os.environ.setdefault("XLA_FLAGS", XLA_TEST_FLAGS)
# Without the fusion emitters two differently built programs (a batched and a single-agent one, two backends, a
# packed and a full block) give other last bits; with them, the same bits. Tests of that bit-for-bit claim compare
# with a tolerance in these processes and bit for bit where FUSED (users' flags), or run in a process of users'
# flags (the ``users_xla`` marker, tests/conftest.py); the command-line ones take ENV_FUSED.
FUSED = "--xla_cpu_use_fusion_emitters=false" not in os.environ["XLA_FLAGS"]

CACHE = os.environ.get("MFCX_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="mfcx-test-jax-cache-")
os.environ["MFCX_TEST_JAX_CACHE"] = CACHE  # the same folder for every module of the session
# The cache is given to JAX itself, with no minimum compile time: a toy solve compiles ~80 programs of 0.1-0.3 s,
# which mfcx's own cache setting (programs of 0.5 s and more) leaves out. Measured, a toy quadrotor solve
# (6 agents, 8 steps) on 2 busy cores: 15.5 s warm with mfcx's setting, 6.3 s with this one (14.7 s cold).
ENV = {
    **os.environ,
    "MFCX_COMPILATION_CACHE": "off",  # mfcx leaves JAX's cache settings alone ...
    "JAX_COMPILATION_CACHE_DIR": CACHE,  # ... so JAX reads these
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PLATFORMS": "cpu",
}
# The processes of users' flags: the command-line tests that compare a local process with a Ray one bit for bit,
# and the users_xla tests' own processes: these processes' flags less the fusion emitters' one.
ENV_FUSED = {**ENV, "XLA_FLAGS": " ".join(f for f in ENV["XLA_FLAGS"].split() if "fusion_emitters" not in f)}


def assert_same_bits(actual, desired, rtol: float = 1e-9, err_msg: str = "", *, of_scale: bool = False) -> None:
    """Two differently built programs' results: the same bits where the process compiles with XLA's fusions (as
    users do), else equal to ``rtol`` (the issue's 1e-9 relative for Ray against local, float64): element by
    element, or with ``of_scale`` relative to the largest magnitude of ``desired`` (the states of a rollout,
    where an element near zero is the difference of large terms)."""
    import numpy as np

    if FUSED:
        np.testing.assert_array_equal(actual, desired, err_msg=err_msg)
    else:
        atol = rtol * float(np.max(np.abs(desired))) if of_scale else 0.0
        np.testing.assert_allclose(actual, desired, rtol=rtol, atol=atol, err_msg=err_msg)


TOY = [
    "--set",
    "solver.max_outer=2",
    "--set",
    "solver.lbfgs.iterations=3",
    "--set",
    "solver.lbfgs.gd_iterations=2",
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


class JaxReached(Exception):
    """Raised by the stand-in for ``mfcx.cli.configure_jax``: the command line accepted its input and was about to
    start JAX (``precision`` is what it asked for)."""

    def __init__(self, precision: str):
        super().__init__(f"configure_jax({precision!r}) reached")
        self.precision = precision


def cli_in_process(argv: list[str], *, jax: str = "refuse") -> tuple[object, str, str]:
    """``mfcx.cli.main(argv)`` in this process: (exit status, stderr, stdout), no JAX start-up, no subprocess.

    ``jax`` says what reaching ``configure_jax`` means: ``"refuse"`` (the default: a refusal must come before it;
    reaching it fails the test), ``"accept"`` (the input was accepted: ``main`` stops there and the exit status
    returned is the :class:`JaxReached`, nothing is solved) or ``"allow"`` (a refusal that needs the problem built, e.g. a fingerprint check, may pass
    it: it is skipped, so the test process keeps its float64 setting, and a solve is a test failure).
    """
    import contextlib
    import io
    from unittest import mock

    from mfcx import cli

    def reached(precision: str = "float32") -> None:
        if jax == "refuse":
            raise AssertionError(f"configure_jax({precision!r}) reached: not refused before JAX starts")
        if jax == "accept":
            raise JaxReached(precision)

    def solved(*args, **kw):
        raise AssertionError("refused input was solved")

    err, out = io.StringIO(), io.StringIO()
    with (
        mock.patch.object(cli, "configure_jax", side_effect=reached),
        mock.patch.object(cli, "_run_checkpointed", side_effect=solved),
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(out),
    ):
        try:
            rc: object = cli.main(argv)
        except JaxReached as reached_jax:
            rc = reached_jax
    return rc, err.getvalue(), out.getvalue()


def assert_one_line_refusal(rc: object, stderr: str, *fragments: str) -> str:
    """Exit status 2, exactly one line ``mfcx: error: ...`` on stderr holding every fragment, no traceback."""
    assert rc == 2, (rc, stderr)
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("mfcx: error: "), stderr
    assert "Traceback" not in stderr, stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


class Recorder:
    """A checkpointer that keeps every iteration's state in memory (``PrimalDual.solve`` calls ``due`` and
    ``write``): the iterates theta^k, a^k of one solve, to compare solves iteration by iteration."""

    def __init__(self):
        self.states = []

    def due(self, iteration: int) -> bool:
        return True

    def write(self, state) -> None:
        self.states.append(state.materialised())


def record_prepares(monkeypatch) -> list:
    """The plans of every program :class:`mfcx.LocalBackend` prepares (traces and compiles) from now on, in order:
    what the tests of the compiled-programs cache (``PrimalDual.solve(programs=...)``) count."""
    from mfcx.backends import LocalBackend

    prepared: list = []
    original = LocalBackend.prepare

    def prepare(self, plan, *args, **kw):
        prepared.append(plan)
        return original(self, plan, *args, **kw)

    monkeypatch.setattr(LocalBackend, "prepare", prepare)
    return prepared


def synthetic_measures(problem, *, dual: float, jr: float = 0.0, c=None, newton=None):
    """:class:`mfcx.outer.Measures` with the given dual residual and J_r (and mean features ``c``, default 0, and
    Newton direction), the other criteria 0: what an outer loop's step rule reads, case by case."""
    import jax.numpy as jnp

    import mfcx

    n, r = problem.grid.n, problem.expansion.K_r.shape[0]
    zero = jnp.zeros((), jnp.float64)
    return mfcx.outer.Measures(
        c=jnp.zeros((n, r)) if c is None else c,
        primal=zero,
        dual=jnp.asarray(dual),
        mfc=zero,
        worst_agent=zero,
        objective_Jr=jnp.asarray(jr),
        lagrangian=zero,
        unconverged_agents=jnp.zeros((), jnp.int32),
        nonfinite=jnp.zeros((4,), jnp.int32),
        nonfinite_agents=jnp.zeros((), jnp.int32),
        newton=newton,
    )
