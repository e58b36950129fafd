"""Outer loops: how the prices ``a`` move between primal steps (one protocol, one module per loop)."""

from ._anderson import AndersonDual as AndersonDual
from ._anderson import AndersonState as AndersonState
from ._fallback import Fallback as Fallback
from ._fallback import FallbackState as FallbackState
from ._jacobi import JacobiState as JacobiState
from ._jacobi import ProximalJacobi as ProximalJacobi
from ._newton import NewtonDual as NewtonDual
from ._newton import NewtonState as NewtonState
from ._protocol import Measures as Measures
from ._protocol import OuterLoop as OuterLoop
from ._proximal import ProximalDual as ProximalDual
from ._reuse import Reuse as Reuse
