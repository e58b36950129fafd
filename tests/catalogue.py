"""The catalogues that solver tests run over: adding a primal solver, an outer loop or a backend here adds it to
every parametrised test (batched equals alone, the linear-quadratic optimum, bit-exact resume).

Entries are classes; a test makes one with its own budget (``iterations=...`` for primal solvers) and, for an
outer loop, with the settings the test names for that class (none: the loop's defaults).
"""

import pytest

import mfcx

PRIMAL_SOLVERS = [
    pytest.param(mfcx.LBFGS, id="lbfgs"),
    pytest.param(mfcx.ZoomLBFGS, id="zoom-lbfgs"),
    pytest.param(mfcx.ILQR, id="ilqr"),
]
# the solvers whose iterates are the same bits on every backend. Every solver gives the same bits on one device
# and on in-process shards (the same single-device program); across device counts (the SPMD program over two
# devices) optax's zoom L-BFGS and iLQR agree only to round-off (7.7e-13 and 4e-17 in controls of magnitude 10
# and 0.05, measured): XLA's CPU kernels for their vector products and Cholesky solves differ between the two
BIT_REPRODUCIBLE = (mfcx.LBFGS,)

# outer loops that estimate a; mfcx.Reuse (fixed a) is in REUSE_TOO
OUTER_LOOPS = [
    pytest.param(mfcx.ProximalDual, id="proximal"),
    pytest.param(mfcx.AndersonDual, id="anderson"),
    pytest.param(mfcx.ProximalJacobi, id="jacobi"),
    pytest.param(mfcx.Fallback, id="fallback"),
]
REUSE_TOO = [*OUTER_LOOPS, pytest.param(mfcx.Reuse, id="reuse")]

BACKENDS = [
    pytest.param(lambda: mfcx.LocalBackend(devices=1), id="local-1-device"),
    pytest.param(lambda: mfcx.LocalBackend(), id="local-all-devices"),
    pytest.param(lambda: mfcx.InProcessShards(shards=3), id="3-shards"),
]


def outer_loop(cls: type, settings: dict | None = None) -> mfcx.OuterLoop:
    """``cls`` with the settings a test names for it (``{cls: {...}}``), else its defaults."""
    return cls(**(settings or {}).get(cls, {}))
