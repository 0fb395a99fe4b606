"""safecbf: safe consensus tracking with CLF/CBF quadratic programs.

A reproduction of J. Fu, G. Wen, X. Yu, "Safe Consensus Tracking With Guaranteed Full State
and Input Constraints: A Control Barrier Function-Based Approach", IEEE TAC 68(12), 2023.

Main entry points: :class:`Scenario`, :func:`scenarios.paper`, :func:`solve_step`,
:func:`simulate`, :func:`sweep` (with :func:`scenarios.vary`), :func:`cvxpy_problem` and
:class:`SimulationResult`.

The package reads in the pipeline's order, each layer importing only from those below it:
:mod:`safecbf.model` (the paper's objects), :mod:`safecbf.control` (one control step),
:mod:`safecbf.run` (many steps), :mod:`safecbf.study` (judged conclusions) and
:mod:`safecbf.pages` (what a reader sees), on a floor of :mod:`safecbf.errors`,
:mod:`safecbf.files` and :mod:`safecbf.version`.
"""

from .control.exact import solve_exact
from .control.problem import QPData, QPSolution, build_qp
from .control.reference import cvxpy_problem as cvxpy_problem  # the families as a cvxpy problem
from .control.rows import CONTROLLERS
from .control.step import StepController, solve_step
from .errors import (
    InfeasibleStepError,
    ResultFileError,
    SafeCBFError,
    SamplingBoundWarning,
    ScenarioError,
    SolverFailureError,
)
from .model import constraints, scenarios
from .model.scenario import CosineLeader, Scenario
from .run.desired import simulate_desired_dynamics
from .run.driver import simulate
from .run.result import SimulationResult
from .run.sweeps import sweep
from .version import __version__ as __version__

__all__ = [
    "CONTROLLERS",
    "CosineLeader",
    "InfeasibleStepError",
    "QPData",
    "QPSolution",
    "ResultFileError",
    "SafeCBFError",
    "SamplingBoundWarning",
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
