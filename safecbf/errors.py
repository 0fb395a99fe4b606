"""Exceptions raised by safecbf.

The tree is small on purpose::

    SafeCBFError
    ├── ScenarioError (also ValueError)     bad input: a parameter, a shape, a graph, a state
    ├── ResultFileError (also ValueError)   a result file that cannot be read or written
    ├── InfeasibleStepError                 a QP had no solution and the policy is "raise"
    └── SolverFailureError                  the reference solver returned neither a solution
                                            nor a certificate of infeasibility

Any exception that stops :func:`safecbf.simulate` in the middle of a run (these, a user's own
controller failing, ``KeyboardInterrupt``, ``MemoryError``) leaves the part of the run already
computed in its ``partial_result`` attribute, so nothing is lost.

One warning: :class:`SamplingBoundWarning`, when a ``qp2_sd`` run was asked, explicitly, to
go beyond the sampling period its guarantee holds for.
"""

from __future__ import annotations

__all__ = [
    "InfeasibleStepError", "ResultFileError", "SafeCBFError", "SamplingBoundWarning",
    "DestinationError", "ScenarioError", "SolverFailureError", "Terminated",
]


class SafeCBFError(Exception):
    """Base class of every error raised by safecbf.

    Attributes
    ----------
    partial_result : SimulationResult or None
        The run so far, when the error stopped a simulation (``None`` otherwise).
    """

    partial_result = None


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


class ResultFileError(SafeCBFError, ValueError):
    """A result file cannot be read or written.

    Raised by :meth:`safecbf.SimulationResult.load` for a missing, foreign, truncated or
    corrupted file, a checksum mismatch or a newer format, and by
    :meth:`~safecbf.SimulationResult.save` when the target cannot be written.

    Parameters
    ----------
    message : str
        The file and what is wrong with it.
    path : str or Path
        The file concerned.
    """

    def __init__(self, message: str, path=None):
        super().__init__(message)
        self.path = path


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
        The :class:`~safecbf.run.result.SimulationResult` truncated to the steps completed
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


class SamplingBoundWarning(UserWarning):
    """``qp2_sd`` runs at a sampling period above its guaranteed bound (mathematics §9).

    Issued once per run of :func:`safecbf.simulate` with ``beyond_sampling_bound=True``;
    the same sentence is kept in the result's ``metadata["warnings"]``.
    """


class Terminated(KeyboardInterrupt):
    """SIGTERM (or a closed terminal's SIGHUP), handled as Ctrl-C is, so that work is kept.

    The command line raises it from its signal handler; every writer treats it as an
    interruption and says "terminated"; the exit status is 143.
    """


class DestinationError(SafeCBFError):
    """A place to write that cannot be used: a file safecbf did not write, a folder, no access.

    Raised before any work starts, so that nothing is computed for a table that could not be
    kept, and nothing of the user's is replaced.
    """
