"""The catalogues that solver tests run over: adding a primal solver, an outer loop or a backend here adds it to
every parametrised test (batched equals alone, the linear-quadratic optimum, bit-exact resume). The dual Newton
loop pairs only with the primal solvers that keep a curvature model (:data:`CURVATURE_MODELS`).

Entries are classes (or, for a solver made of others, a function of the same arguments); a test makes one with its own budget (``iterations=...`` for primal solvers) and, for an
outer loop, with the settings the test names for that class (none: the loop's defaults).
"""

import pytest

import mfcx


def switch(iterations: int) -> mfcx.Switch:
    """L-BFGS for the first 7 dual updates, then iLQR, each with the test's budget: the resume tests stop after
    update 6, so that the resumed solve starts in L-BFGS's phase and compiles iLQR's program at the switch."""
    return mfcx.Switch(first=mfcx.LBFGS(iterations=iterations), then=mfcx.ILQR(iterations=iterations), after=7)


def parallel(iterations: int) -> mfcx.LBFGS:
    """L-BFGS with the parallel line search (every step length at once: the earlier releases' default)."""
    return mfcx.LBFGS(iterations=iterations, search="parallel")


PRIMAL_SOLVERS = [
    pytest.param(mfcx.LBFGS, id="lbfgs"),
    pytest.param(parallel, id="lbfgs-parallel"),
    pytest.param(mfcx.ZoomLBFGS, id="zoom-lbfgs"),
    pytest.param(mfcx.ILQR, id="ilqr"),
    pytest.param(switch, id="switch"),
]
# the solvers whose iterates are the same bits on every backend. Every solver gives the same bits on one device
# and on in-process shards (the same single-device program); across device counts (the SPMD program over two
# devices) optax's zoom L-BFGS and iLQR agree only to round-off (7.7e-13 and 4e-17 in controls of magnitude 10
# and 0.05, measured): XLA's CPU kernels for their vector products and Cholesky solves differ between the two
BIT_REPRODUCIBLE = (mfcx.LBFGS, parallel)

# outer loops that estimate a; mfcx.Reuse (fixed a) is in REUSE_TOO
OUTER_LOOPS = [
    pytest.param(mfcx.ProximalDual, id="proximal"),
    pytest.param(mfcx.AndersonDual, id="anderson"),
    pytest.param(mfcx.ProximalJacobi, id="jacobi"),
    pytest.param(mfcx.Fallback, id="fallback"),
    pytest.param(mfcx.NewtonDual, id="newton"),
]
# the primal solvers that keep a curvature model (PrimalSolver.inverse_hessian), which the dual Newton step needs
CURVATURE_MODELS = (mfcx.LBFGS, parallel)
REUSE_TOO = [*OUTER_LOOPS, pytest.param(mfcx.Reuse, id="reuse")]

BACKENDS = [
    pytest.param(lambda: mfcx.LocalBackend(devices=1), id="local-1-device"),
    pytest.param(lambda: mfcx.LocalBackend(), id="local-all-devices"),
    pytest.param(lambda: mfcx.InProcessShards(shards=3), id="3-shards"),
]


def pairs(firsts: list, seconds: list, slow=lambda first, second: False) -> list:
    """Every (first, second) pair of two catalogues as one parameter, id ``"first-second"``, with both entries'
    marks, and marked slow (run by `pytest -m slow`, not by default) where ``slow(first, second)`` holds (called
    with the two ParameterSets)."""
    return [
        pytest.param(
            *a.values,
            *b.values,
            id=f"{a.id}-{b.id}",
            marks=(*a.marks, *b.marks, *((pytest.mark.slow,) if slow(a, b) else ())),
        )
        for a in firsts
        for b in seconds
        if b.values[0] is not mfcx.NewtonDual or a.values[0] in CURVATURE_MODELS  # the others refuse it (tested)
    ]


def slow_for(params: list, *ids: str) -> list:
    """``params`` with those whose id is one of ``ids`` marked slow (run by `pytest -m slow`, not by default)."""
    return [pytest.param(*p.values, id=p.id, marks=pytest.mark.slow) if p.id in ids else p for p in params]


def outer_loop(cls: type, settings: dict | None = None) -> mfcx.OuterLoop:
    """``cls`` with the settings a test names for it (``{cls: {...}}``), else its defaults."""
    return cls(**(settings or {}).get(cls, {}))
