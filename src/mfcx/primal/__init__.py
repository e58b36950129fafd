"""Primal solvers: each agent minimises its own decoupled cost (paper eq. primal_update).

One protocol (:class:`PrimalSolver`: ``init`` / ``step`` over one inner budget) and one module per solver.
"""

from ._ilqr import ILQR as ILQR
from ._ilqr import ILQRState as ILQRState
from ._lbfgs import LBFGS as LBFGS
from ._lbfgs import CurvatureMemory as CurvatureMemory
from ._precondition import Preconditioner as Preconditioner
from ._precondition import mean_curvature as mean_curvature
from ._precondition import with_preconditioner as with_preconditioner
from ._protocol import PrimalSolver as PrimalSolver
from ._switch import Switch as Switch
from ._switch import SwitchState as SwitchState
from ._zoom import ZoomLBFGS as ZoomLBFGS
