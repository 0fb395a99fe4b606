r"""What a run measures as it goes: every bound's excess, barrier minima, tracking, per agent.

The compiled run and the step-by-step path call the same functions of numbers
(:func:`accumulate_state` at each sample, :func:`accumulate_input` for each held input, with
the position an agent reaches *between* samples), so both record the same bits; a
:class:`~safecbf.run.result.SimulationResult` reads its metrics from these rows.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

from ..errors import ScenarioError
from ..model import constraints as C

__all__ = ["ACC_ROWS", "INPUT_ROWS", "REVERSAL_ATOL", "STATE_ROWS", "accumulate_input",
           "accumulate_state", "consensus_limits", "new_accumulators", "note_first_infeasible",
           "reachable_position"]

@C.jittable
def reachable_position(x01, p):
    r"""Return the nearest position to the leader an agent may take, :math:`\mathrm{clip}`.

    Parameters
    ----------
    x01 : float or ndarray
        Leader position(s).
    p : float or ndarray
        Position bound(s).

    Returns
    -------
    float or ndarray
    """
    return np.minimum(np.maximum(x01, -p), p)


#: Rows of the per-agent metric accumulators (``SimulationResult.accumulators["acc"]``).
ACC_ROWS = ("position_excess", "velocity_excess", "input_excess", "min_h_plus", "min_h_minus",
            "min_h_s", "min_h_r", "max_abs_x1", "infeasible", "solver_failures",
            "input_total_variation", "input_reversals", "previous_u", "last_sign",
            "has_previous", "position_excess_between_samples", "first_infeasible_agents",
            "unused", "sample_sq_error", "sample_sq_reachable_error")
#: Increments of ``u`` at most this large do not count as reversals (as
#: :meth:`SimulationResult.input_reversals`' default).
REVERSAL_ATOL = 1e-9


def new_accumulators(n_agents: int, n_samples: int) -> dict:
    """Fresh metric accumulators for a run of ``n_samples`` samples.

    Parameters
    ----------
    n_agents, n_samples : int
        N and the number of samples (steps + 1).

    Returns
    -------
    dict
        ``acc`` (len(ACC_ROWS), N), ``series`` (2, n_samples), ``first`` (1,) int64.
        ``acc`` is C-ordered, each accumulator a row of N consecutive floats, so that the
        compiled run's loop of state accumulators runs on four agents at a time
        (:data:`safecbf.kernels.AGENT_STATES`).
    """
    acc = np.zeros((len(ACC_ROWS), n_agents))
    acc[[0, 1, 2, 7, 15]] = -np.inf
    acc[[3, 4, 5, 6]] = np.inf
    return {"acc": acc, "series": np.zeros((2, n_samples)),
            "first": np.full(1, -1, dtype=np.int64)}


#: The accumulator rows a sample updates, in the order :func:`accumulate_state` reads and
#: returns them.
STATE_ROWS = (0, 1, 3, 4, 5, 6, 7, 18, 19)
#: The accumulator rows a step's input updates, in the order of :func:`accumulate_input`.
INPUT_ROWS = (2, 8, 9, 10, 11, 12, 13, 14, 15)


@register_jitable
def accumulate_state(old, a, b, x01, p, v, gamma):
    """Return one agent's :data:`STATE_ROWS` accumulators after a sample (maxima, minima, errors).

    A function of numbers only, returning numbers: the compiled run reads the agent's
    accumulators into a tuple, calls this and writes the result back (code generated from
    :data:`STATE_ROWS`, :mod:`safecbf.run.compiled`). Passing the accumulator array itself would
    cost, per agent and step, Numba's reference counting of it (two atomic operations, a
    tenth of the compiled run's time).

    Parameters
    ----------
    old : tuple of float
        The agent's accumulators of :data:`STATE_ROWS` so far.
    a, b : float
        Its position and velocity at the sample.
    x01 : float
        Leader position.
    p, v, gamma : float
        Its bounds and guaranteed deceleration.

    Returns
    -------
    tuple of float
        The updated accumulators (the last two: the sample's squared tracking errors, which
        the caller sums into the per-sample series).
    """
    e = a - x01
    r = a - reachable_position(x01, p)
    return (max(old[0], abs(a) - p),
            max(old[1], abs(b) - v),
            min(old[2], C.h_r_plus(a, b, p, gamma)),
            min(old[3], C.h_r_minus(a, b, p, gamma)),
            min(old[4], C.velocity_barrier(b, v)),
            min(old[5], C.position_barrier(a, p)),
            max(old[6], abs(a)),
            e * e,
            r * r)


@register_jitable
def accumulate_input(old, w, status, g, q, x1_old, x2_old, x2_new, accel, p):
    """Return one agent's :data:`INPUT_ROWS` accumulators after a step's input.

    Input excess, infeasible counts, total variation and reversals of ``u = w / g``, and
    the position's extremum between the samples: over a held period the velocity is
    monotone, so the position's only interior extremum is where it crosses zero, at
    :math:`x_1 - x_2^2/(2a)`. Numbers in, numbers out, as :func:`accumulate_state`.

    Parameters
    ----------
    old : tuple of float
        The agent's accumulators of :data:`INPUT_ROWS` so far.
    w : float
        Applied transformed input.
    status : int
        Its QP's status.
    g, q : float
        Gain and input bound.
    x1_old, x2_old, x2_new : float
        State at the start of the period, velocity at its end.
    accel : float
        Acceleration held over the period.
    p : float
        Position bound.

    Returns
    -------
    tuple of float
        The updated accumulators.
    """
    excess, infeasible, failures, variation, reversals, previous_u, last_sign, has_previous, \
        between = old
    u = w / g
    excess = max(excess, abs(u) - q)
    if status != 0:
        infeasible += 1.0
        if status == 2:
            failures += 1.0
    if has_previous > 0.0:
        du = u - previous_u
        variation += abs(du)
        if abs(du) > REVERSAL_ATOL:
            sign = 1.0 if du > 0.0 else -1.0
            if last_sign != 0.0 and sign != last_sign:
                reversals += 1.0
            last_sign = sign
    if x2_old * x2_new < 0.0 and accel != 0.0:
        between = max(between, abs(x1_old - x2_old * x2_old / (2.0 * accel)) - p)
    return (excess, infeasible, failures, variation, reversals, u, last_sign, 1.0, between)


@C.jittable
def note_first_infeasible(k, status, acc, first):
    """Remember the first step with an infeasible agent, and which agents.

    Parameters
    ----------
    k : int
        Step.
    status : ndarray, shape (N,)
        The step's statuses.
    acc : ndarray
        Accumulators (row 16 receives the mask of agents).
    first : ndarray, shape (1,)
        First infeasible step, -1 until one occurs.
    """
    if first[0] >= 0:
        return
    for i in range(status.shape[0]):
        if status[i] != 0:
            first[0] = k
            break
    if first[0] >= 0:
        for i in range(status.shape[0]):
            acc[16, i] = 1.0 if status[i] != 0 else 0.0


def consensus_limits(adjacency, leader_weights, p, leader_peak) -> list:
    r"""Return where each agent can get with the leader held at its peak (clipped consensus).

    The fixed point of :math:`x_i = \mathrm{clip}\big((\sum_j a_{ij}x_j + a_{i0}x_{01})
    / (\sum_j a_{ij} + a_{i0}),\, -p_i,\, p_i\big)` with :math:`x_{01}` the leader's peak:
    an agent inside its box sits where its consensus error :math:`\xi_i` vanishes (the
    weighted mean of its neighbours and the leader), an agent that would pass its bound sits
    on it. It is the minimiser of Theorem 1's :math:`V = \tfrac12 \tilde x^\top H \tilde x`
    over the box, found by projected Gauss-Seidel sweeps (to 1e-13).

    Parameters
    ----------
    adjacency : array_like or sparse, shape (N, N)
        :math:`a_{ij}`.
    leader_weights : array_like, shape (N,)
        :math:`a_{i0}`.
    p : float or array_like
        Position bounds.
    leader_peak : float
        The leader's largest :math:`|x_{01}|`.

    Returns
    -------
    list of float

    Raises
    ------
    ScenarioError
        If an agent has neither a neighbour nor the leader.
    """
    a = np.asarray(adjacency.toarray() if hasattr(adjacency, "toarray") else adjacency,
                   dtype=float)
    a0 = np.asarray(leader_weights, dtype=float)
    n = a0.shape[0]
    p = np.broadcast_to(np.asarray(p, dtype=float), (n,))
    peak = float(leader_peak)
    degree = a.sum(axis=1) + a0
    if np.any(degree <= 0):
        i = int(np.flatnonzero(degree <= 0)[0])
        raise ScenarioError(f"consensus_limits: agent {i + 1} (index {i}) has neither a "
                            "neighbour nor the leader", parameter="adjacency", agent=i)
    x = np.minimum(p, abs(peak))
    for _ in range(100_000):
        old = x.copy()
        for i in range(n):
            x[i] = min(max((a[i] @ x + a0[i] * peak) / degree[i], -p[i]), p[i])
        if np.max(np.abs(x - old)) <= 1e-13:
            break
    return x.tolist()
