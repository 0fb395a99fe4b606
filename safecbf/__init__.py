"""safecbf: safe consensus tracking with CLF/CBF quadratic programs.

A reproduction of J. Fu, G. Wen, X. Yu, "Safe Consensus Tracking With Guaranteed Full State
and Input Constraints: A Control Barrier Function-Based Approach", IEEE TAC 68(12), 2023.

Main entry points: :class:`Scenario`, :func:`scenarios.paper`, :func:`solve_step`,
:func:`simulate`, :func:`sweep` (with :func:`scenarios.vary`).
"""

from . import constraints, scenarios
from .control import StepController, solve_step
from .errors import (
    InfeasibleStepError,
    ResultFileError,
    SafeCBFError,
    ScenarioError,
    SolverFailureError,
)
from .qp import CONTROLLERS, QPData, QPSolution, build_qp, solve_exact
from .qp import cvxpy_problem as cvxpy_problem  # the families as a cvxpy problem
from .scenario import CosineLeader, Scenario
from .simulate import SimulationResult, simulate, simulate_desired_dynamics
from .sweep import sweep

__version__ = "0.1.0"

__all__ = [
    "CONTROLLERS",
    "CosineLeader",
    "InfeasibleStepError",
    "QPData",
    "QPSolution",
    "ResultFileError",
    "SafeCBFError",
    "Scenario",
    "ScenarioError",
    "SimulationResult",
    "SolverFailureError",
    "StepController",
    "build_qp",
    "constraints",
    "scenarios",
    "simulate",
    "simulate_desired_dynamics",
    "solve_exact",
    "solve_step",
    "sweep",
]
