r"""The desired dynamics (3) integrated alone: the reference every controller is held to."""

from __future__ import annotations

import numpy as np

from ..control.step import canonical_laplacian
from ..errors import ScenarioError
from ..model import constraints as C
from ..model.scenario import Scenario, _positive_scalar, check_eps, check_memory

__all__ = ["simulate_desired_dynamics"]

def simulate_desired_dynamics(scenario: Scenario, eps: float | None = None,
                              dt: float | None = None) -> dict:
    r"""Integrate the first-order desired dynamics :math:`\dot x_{i1} = x^d_{i2}` (Theorem 1).

    Forward Euler with step ``dt`` (default: the scenario's); the followers know the leader
    only through :math:`\xi_i`.

    Parameters
    ----------
    scenario : Scenario
        Graph, gains, leader, initial positions.
    eps : float, optional
        Overrides ``scenario.eps``.
    dt : float, optional
        Integration step.

    Returns
    -------
    dict
        ``t`` (n + 1,), ``x1`` (n + 1, N), ``leader`` (n + 1,), ``error_norm`` (n + 1,)
        (the 2-norm of the tracking errors) and ``bound`` (Theorem 1's ultimate bound).

    Raises
    ------
    ScenarioError
        If ``eps`` is below :data:`~safecbf.model.scenario.EPS_MIN` or not a number, ``dt`` is not
        in ``(0, T]``, or the run would not fit in memory.
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario is {type(scenario).__name__}, expected a Scenario",
                            parameter="scenario")
    eps = scenario.eps if eps is None else check_eps(eps)
    dt = scenario.dt if dt is None else _positive_scalar("dt", dt)
    if dt > scenario.T:
        raise ScenarioError(f"dt = {dt:g} is larger than T = {scenario.T:g}, expected "
                            "0 < dt <= T", parameter="dt")
    n_steps = int(np.floor(scenario.T / dt + 1e-9))
    check_memory(8 * (n_steps + 1) * (scenario.n_agents + 6),
                 f"integrating the desired dynamics over T = {scenario.T:g} s at dt = {dt:g} s "
                 f"({n_steps:,} steps, N = {scenario.n_agents})",
                 "use a larger dt (at most about {fit} steps fit) or a shorter T", "dt",
                 unit_bytes=8 * (scenario.n_agents + 6))
    t = np.arange(n_steps + 1) * dt
    lead, _ = scenario.leader_state(t)
    x = np.empty((n_steps + 1, scenario.n_agents))
    x[0] = scenario.x1_0
    zero = np.zeros(scenario.n_agents)
    L = canonical_laplacian(scenario)
    for k in range(n_steps):
        xi, _ = C.consensus_errors(L, scenario.leader_weights, x[k], zero, lead[k], 0.0)
        x_d2, _ = C.desired_velocity(xi, zero, scenario.k1, scenario.k2, eps)
        x[k + 1] = x[k] + dt * x_d2
    err = np.linalg.norm(x - lead[:, None], axis=1)
    return {"t": t, "x1": x, "leader": lead, "error_norm": err,
            "bound": C.theorem1_bound(scenario, eps)}
