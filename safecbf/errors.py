"""Exceptions raised by safecbf.

The tree is small on purpose::

    SafeCBFError
    ├── ScenarioError (also ValueError)     bad input: a parameter, a shape, a graph, a state
    ├── InfeasibleStepError                 a QP had no solution and the policy is "raise"
    └── SolverFailureError                  the reference solver returned neither a solution
                                            nor a certificate of infeasibility

Errors raised in the middle of a simulation carry the part of the run that was already
computed in ``partial_result``, so nothing is lost.
"""

from __future__ import annotations


class SafeCBFError(Exception):
    """Base class of every error raised by safecbf."""


class ScenarioError(SafeCBFError, ValueError):
    """A scenario, state or argument is invalid.

    Parameters
    ----------
    message : str
        What is wrong, with the offending value and what was expected.
    parameter : str, optional
        Name of the offending parameter (``"p"``, ``"adjacency"``, ...).
    agent : int, optional
        Zero-based index of the offending agent, when one agent is at fault.
    """

    def __init__(self, message: str, parameter: str | None = None, agent: int | None = None):
        super().__init__(message)
        self.parameter = parameter
        self.agent = agent


class InfeasibleStepError(SafeCBFError):
    """A controller's QP has no solution at some agent and the policy is ``"raise"``.

    Parameters
    ----------
    message : str
        Which agents, at which time.
    agents : list of int
        Zero-based indices of the agents whose QP is infeasible.
    time : float
        Simulation time of the step.
    partial_result : object, optional
        The :class:`~safecbf.simulate.SimulationResult` truncated to the steps completed
        before the failing one (``None`` outside a simulation).
    """

    def __init__(self, message: str, agents: list[int], time: float, partial_result=None):
        super().__init__(message)
        self.agents = agents
        self.time = time
        self.partial_result = partial_result


class SolverFailureError(SafeCBFError):
    """The reference solver failed (status neither ``optimal`` nor ``infeasible``).

    Parameters
    ----------
    message : str
        Which agents, which solver status.
    agents : list of int
        Zero-based indices of the agents whose solve failed.
    statuses : list of str
        The solver's status strings for those agents.
    time : float
        Simulation time of the step.
    partial_result : object, optional
        The simulation up to the failing step, as for :class:`InfeasibleStepError`.
    """

    def __init__(
        self, message: str, agents: list[int], statuses: list[str], time: float,
        partial_result=None,
    ):
        super().__init__(message)
        self.agents = agents
        self.statuses = statuses
        self.time = time
        self.partial_result = partial_result
