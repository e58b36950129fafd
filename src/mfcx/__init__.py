"""mfcx: mean-field control of huge swarms with non-local interactions, by kernel expansions.

The public API; see README.md for a tour. Numerics are JAX; plotting lives in :mod:`mfcx.plots`.
"""

from ._agent import AgentProblem as AgentProblem
from ._agent import agent_cost as agent_cost
from ._agent import private_cost as private_cost
from ._agent import rollout as rollout
from ._checkpoint import Checkpointer as Checkpointer
from ._checkpoint import Snapshot as Snapshot
from ._config import RunConfig as RunConfig
from ._costs import BoxGaussian as BoxGaussian
from ._costs import ControlEnergy as ControlEnergy
from ._costs import CustomRunningCost as CustomRunningCost
from ._costs import CustomStateCost as CustomStateCost
from ._costs import CustomTerminalCost as CustomTerminalCost
from ._costs import Obstacles as Obstacles
from ._costs import QuadraticTerminal as QuadraticTerminal
from ._costs import ZeroStateCost as ZeroStateCost
from ._costs import paper_obstacles as paper_obstacles
from ._coupled import Coupled as Coupled
from ._coupled import coupled_objective as coupled_objective
from ._coupled import exact_objective as exact_objective
from ._driver import RESULTS as RESULTS
from ._dual import dual_residual as dual_residual
from ._dual import dual_update as dual_update
from ._dynamics import CustomDynamics as CustomDynamics
from ._dynamics import DoubleIntegrator as DoubleIntegrator
from ._dynamics import Quadrotor as Quadrotor
from ._features import CustomFeatures as CustomFeatures
from ._features import KernelExpansion as KernelExpansion
from ._features import NeuralFeatures as NeuralFeatures
from ._features import PricedFeatures as PricedFeatures
from ._features import RandomFourierFeatures as RandomFourierFeatures
from ._fit import FitConfig as FitConfig
from ._fit import fit_features as fit_features
from ._grid import TimeGrid as TimeGrid
from ._initial import GaussianInitial as GaussianInitial
from ._initial import GivenStates as GivenStates
from ._interaction import PAIRS as PAIRS
from ._interaction import exact_interaction as exact_interaction
from ._interaction import exact_interaction_value_and_grad as exact_interaction_value_and_grad
from ._interaction import expanded_interaction as expanded_interaction
from ._interaction import kernel_relative_error as kernel_relative_error
from ._interaction import mean_features as mean_features
from ._interrupt import GracefulStop as GracefulStop
from ._kernels import CustomKernel as CustomKernel
from ._kernels import GaussianKernel as GaussianKernel
from ._kernels import InverseMultiquadricKernel as InverseMultiquadricKernel
from ._pipeline import load_run as load_run
from ._pipeline import reuse as reuse
from ._pipeline import solve_in_dir as solve_in_dir
from ._pipeline import summarise as summarise
from ._pipeline import write_run as write_run
from ._presets import PRESETS as PRESETS
from ._presets import build_problem as build_problem
from ._presets import build_solver as build_solver
from ._presets import preset as preset
from ._primal_dual import PrimalDual as PrimalDual
from ._primal_dual import Solution as Solution
from ._problem import Problem as Problem
from ._run_files import load_dual as load_dual
from ._run_files import save_dual as save_dual
from .backends import Backend as Backend
from .backends import InProcessShards as InProcessShards
from .backends import LocalBackend as LocalBackend
from .outer import AndersonDual as AndersonDual
from .outer import OuterLoop as OuterLoop
from .outer import ProximalDual as ProximalDual
from .outer import ProximalJacobi as ProximalJacobi
from .outer import Reuse as Reuse
from .primal import ILQR as ILQR
from .primal import LBFGS as LBFGS
from .primal import PrimalSolver as PrimalSolver
from .primal import ZoomLBFGS as ZoomLBFGS

__version__ = "0.1.0"
