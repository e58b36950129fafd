"""The catalogues that solver tests run over: adding a primal solver, an outer loop or a backend here adds it to
every parametrised test (batched equals alone, the linear-quadratic optimum, bit-exact checkpoints)."""

import pytest

import mfcx

# primal solvers at a budget that the small test problems converge with; ids name them in test reports
PRIMAL_SOLVERS = [
    pytest.param(lambda iterations: mfcx.LBFGS(iterations=iterations), id="lbfgs"),
    pytest.param(lambda iterations: mfcx.ZoomLBFGS(iterations=iterations), id="zoom-lbfgs"),
]

# outer loops that estimate a (Reuse does not: it is tested wherever a saved a is reused)
OUTER_LOOPS = [
    pytest.param(lambda: mfcx.ProximalDual(), id="proximal-default"),
]

BACKENDS = [
    pytest.param(lambda: mfcx.LocalBackend(devices=1), id="local-1-device"),
    pytest.param(lambda: mfcx.LocalBackend(), id="local-all-devices"),
    pytest.param(lambda: mfcx.InProcessShards(shards=3), id="3-shards"),
]
