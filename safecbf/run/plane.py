r"""A team in R^m in closed loop: held inputs, exact held motion, safety measured between samples.

Beyond the paper (mathematics §10, §11). :func:`simulate_plane` runs a
:class:`~safecbf.model.plane.PlaneScenario`: at every sampling instant each agent solves its QP
(:mod:`safecbf.control.plane_step`), the input is held over the period and the plant
:math:`\ddot p_{ik} = g_{ik}' w_{ik} + \hat f_{ik}` (or the true mass's) is integrated exactly,
as the line's run does axis by axis (:func:`~safecbf.model.constraints.held_motion`).

**What is measured, and where.** Over a period every relative acceleration is constant, so
each pair's and each agent-obstacle distance is exact on the held motion:
:func:`held_gap` finds the smallest distance over the period (the same quartic as
:func:`~safecbf.model.distance.held_min_distance`, compiled, its cubic's roots bracketed and
bisected; the tests hold the two equal, and both to dense sub-sampling). The pairs checked
are those within the monitor radius at the period's start,

.. math::

    R_{\rm mon} = \max(R_s, D_s) + 2\sqrt m\,(\bar v\,\Delta t + \bar a\,\Delta t^2/2)

(:math:`\bar v, \bar a` the largest velocity bound and plant acceleration of any axis): a pair
farther apart cannot come nearer than :math:`\max(R_s, D_s)` within the period, so every
distance below that is measured exactly, whatever the sensing radius. A pair is judged only
where its period's lower bound :math:`\|\Delta p\| - \|\Delta v\|\Delta t -
\|\Delta a\|\Delta t^2/2` could beat the run's smallest distance so far or ``D_s``; the
others cannot change either number. Per axis, the position's excess over its bound is measured
at the samples and at its extremum between them (where the velocity crosses zero), the
velocity's at the samples (monotone over a period) and the input's at every step.

A collision is a pair-period whose smallest distance is below :math:`D_s`; an obstacle hit an
agent-period whose smallest distance to the surface is below :math:`D_s`. Infeasible steps are
counted per agent-step, never relaxed (:data:`~safecbf.control.plane_step.PLANE_POLICIES`);
under the default ``"least_violation"`` policy each infeasible agent's shortfall is recorded
(``PlaneResult.violation``) and its neighbours take it on at the next step.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..control.plane_step import (
    PLANE_CONTROLLERS,
    PLANE_POLICIES,
    adjacency_lists,
    check_plane_controller,
    close_pairs,
    plane_arrays,
    step_kernel,
)
from ..errors import InfeasibleStepError, ScenarioError
from ..model import constraints as C
from ..model.plane import PlaneScenario
from ..model.scenario import check_memory

__all__ = ["EXCESS_RTOL", "PER_AGENT_ROWS", "PlaneResult", "held_gap", "monitor_radius",
           "simulate_plane"]

#: An excess over a bound below this fraction of it is rounding, not a violation (as the
#: line's :meth:`~safecbf.run.result.SimulationResult.violations`).
EXCESS_RTOL = 1e-12
#: Rows of the per-agent accumulators ``PlaneResult.per_agent`` (N of each).
PER_AGENT_ROWS = ("position_excess", "position_excess_between_samples", "velocity_excess",
                  "input_excess", "infeasible_steps", "min_pair_distance",
                  "min_obstacle_clearance", "distance_rows")


# --------------------------------------------------------------------------- compiled pieces
@njit(cache=True)
def _gap_at(dp, dv, da, t):
    s = 0.0
    for k in range(dp.shape[0]):
        y = dp[k] + dv[k] * t + 0.5 * da[k] * (t * t)
        s += y * y
    return math.sqrt(s)


@njit(cache=True)
def _cubic(c3, c2, c1, c0, t):
    return ((c3 * t + c2) * t + c1) * t + c0


@njit(cache=True)
def held_gap(dp, dv, da, dt):
    r"""Return the exact smallest :math:`\|\Delta p + \Delta v\tau + \Delta a\tau^2/2\|` on [0, dt].

    The quartic of :func:`~safecbf.model.distance.held_min_distance`: its minimum is at an end
    or at a root of the cubic :math:`\tfrac12\phi'`. The cubic's own stationary points (a
    quadratic's roots) split the period into at most three pieces on which it is monotone;
    a piece whose ends differ in sign holds one root, found by bisection to the last bit of
    :math:`\tau`. Every candidate is a point of the period, so the value is attained.

    Parameters
    ----------
    dp, dv, da : ndarray, shape (m,)
    dt : float

    Returns
    -------
    distance, tau : float
    """
    c3, c2, c1, c0 = 0.0, 0.0, 0.0, 0.0
    for k in range(dp.shape[0]):
        c3 += 0.5 * da[k] * da[k]
        c2 += 1.5 * dv[k] * da[k]
        c1 += dv[k] * dv[k] + dp[k] * da[k]
        c0 += dp[k] * dv[k]
    cuts = np.empty(4)
    cuts[0] = 0.0
    nc = 1
    # stationary points of the cubic: 3 c3 t^2 + 2 c2 t + c1 = 0
    qa, qb, qc = 3.0 * c3, 2.0 * c2, c1
    roots = np.empty(2)
    nr = 0
    if qa != 0.0:
        disc = qb * qb - 4.0 * qa * qc
        if disc >= 0.0:
            sq = math.sqrt(disc)
            qq = -0.5 * (qb + (sq if qb >= 0.0 else -sq))
            if qq != 0.0:
                roots[0], roots[1] = qq / qa, qc / qq
                nr = 2
            else:
                roots[0] = 0.0
                nr = 1
    elif qb != 0.0:
        roots[0] = -qc / qb
        nr = 1
    if nr == 2 and roots[0] > roots[1]:
        roots[0], roots[1] = roots[1], roots[0]
    for r in range(nr):
        if 0.0 < roots[r] < dt:
            cuts[nc] = roots[r]
            nc += 1
    cuts[nc] = dt
    nc += 1
    best, tau = _gap_at(dp, dv, da, 0.0), 0.0
    end = _gap_at(dp, dv, da, dt)
    if end < best:
        best, tau = end, dt
    for piece in range(nc - 1):
        lo, hi = cuts[piece], cuts[piece + 1]
        glo, ghi = _cubic(c3, c2, c1, c0, lo), _cubic(c3, c2, c1, c0, hi)
        if not (glo < 0.0 < ghi):  # a minimum of phi needs phi' rising through zero
            continue
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                break
            if _cubic(c3, c2, c1, c0, mid) < 0.0:
                lo = mid
            else:
                hi = mid
        for t in (lo, hi):
            val = _gap_at(dp, dv, da, t)
            if val < best:
                best, tau = val, t
    return best, tau


@njit(cache=True)
def _formation_errors(indptr, indices, data, a0, x, v, offsets, lead, used, xi, xi_dot,
                      col_x, col_v, out_x, out_v):
    """Per axis, the line's consensus errors of the formation errors p_i - d_i (in place)."""
    n, m = x.shape
    for k in range(m):
        for i in range(n):
            col_x[i] = x[i, k] - offsets[i, k]
            col_v[i] = v[i, k]
        C.consensus_errors_csr(indptr, indices, data, a0, col_x, col_v, lead[k], used[k],
                               out_x, out_v)
        for i in range(n):
            xi[i, k] = out_x[i]
            xi_dot[i, k] = out_v[i]


@njit(cache=True)
def _advance(x, v, w, gain, drift, dt, half_dt2, p, vb, q, g, acc, per_agent, x_old, v_old):
    """Apply the held inputs (exact motion) and fold the per-axis excesses into ``per_agent``."""
    n, m = x.shape
    for i in range(n):
        for k in range(m):
            x0, v0 = x[i, k], v[i, k]
            a = gain[i] * w[i, k] + drift[i, k]
            x1, v1 = C.held_motion(x0, v0, a, dt, half_dt2)
            x_old[i, k], v_old[i, k], acc[i, k] = x0, v0, a
            x[i, k], v[i, k] = x1, v1
            per_agent[0, i] = max(per_agent[0, i], abs(x1) - p[i, k])
            if v0 * v1 < 0.0 and a != 0.0:
                per_agent[1, i] = max(per_agent[1, i], abs(x0 - v0 * v0 / (2.0 * a)) - p[i, k])
            per_agent[2, i] = max(per_agent[2, i], abs(v1) - vb[i, k])
            per_agent[3, i] = max(per_agent[3, i], abs(w[i, k] / g[i]) - q[i, k])


@njit(cache=True)
def _pair_gaps(pairs, x, v, a, dt, d_s, best, per_agent):
    """Smallest held distance of the pairs that could matter; (step minimum, collisions)."""
    m = x.shape[1]
    dp, dv, da = np.empty(m), np.empty(m), np.empty(m)
    step_min = math.inf
    hits = 0
    for r in range(pairs.shape[0]):
        i, j = pairs[r, 0], pairs[r, 1]
        sp, sv, sa = 0.0, 0.0, 0.0
        for k in range(m):
            dp[k] = x[i, k] - x[j, k]
            dv[k] = v[i, k] - v[j, k]
            da[k] = a[i, k] - a[j, k]
            sp += dp[k] * dp[k]
            sv += dv[k] * dv[k]
            sa += da[k] * da[k]
        bound = math.sqrt(sp) - math.sqrt(sv) * dt - 0.5 * math.sqrt(sa) * dt * dt
        if bound >= max(d_s, best, step_min):
            continue
        gap, _ = held_gap(dp, dv, da, dt)
        step_min = min(step_min, gap)
        per_agent[5, i] = min(per_agent[5, i], gap)
        per_agent[5, j] = min(per_agent[5, j], gap)
        if gap < d_s:
            hits += 1
    return step_min, hits


@njit(cache=True)
def _obstacle_gaps(x, v, a, centres, radii, dt, d_s, best, per_agent):
    """Smallest held distance to an obstacle's surface; (step minimum, hits below D_s)."""
    n, m = x.shape
    dp, da = np.empty(m), np.empty(m)
    step_min = math.inf
    hits = 0
    for i in range(n):
        sv, sa = 0.0, 0.0
        for k in range(m):
            sv += v[i, k] * v[i, k]
            sa += a[i, k] * a[i, k]
        reach = math.sqrt(sv) * dt + 0.5 * math.sqrt(sa) * dt * dt
        for o in range(centres.shape[0]):
            sp = 0.0
            for k in range(m):
                dp[k] = x[i, k] - centres[o, k]
                da[k] = a[i, k]
                sp += dp[k] * dp[k]
            if math.sqrt(sp) - radii[o] - reach >= max(d_s, best, step_min):
                continue
            gap, _ = held_gap(dp, v[i], da, dt)
            gap -= radii[o]
            step_min = min(step_min, gap)
            per_agent[6, i] = min(per_agent[6, i], gap)
            if gap < d_s:
                hits += 1
    return step_min, hits


def monitor_radius(scenario: PlaneScenario) -> float:
    r"""Return the radius within which pairs are checked between samples (module text).

    .. math::

        R_{\rm mon} = \max(R_s, D_s) + 2\sqrt m\,(\bar v\,\Delta t + \bar a\,\Delta t^2/2)

    with :math:`\bar v` the largest velocity bound and :math:`\bar a` the largest plant
    acceleration (input at its bound plus the drift) of any agent on any axis.

    Parameters
    ----------
    scenario : PlaneScenario

    Returns
    -------
    float
    """
    sc = scenario
    gain, drift = _plant(sc)
    a_bar = float(np.max(gain[:, None] * sc.w_max + np.abs(drift)))
    v_bar = float(np.max(sc.v))
    travel = math.sqrt(sc.n_axes) * (v_bar * sc.dt + 0.5 * a_bar * sc.dt * sc.dt)
    return max(sc.sensing_radius, sc.D_s) + 2.0 * travel


def _plant(sc: PlaneScenario):
    """Return the plant's gain and constant drift (those of the line's ``disturbances.plant``)."""
    if sc.true_mass is not None:
        return 1.0 / (sc.g * sc.true_mass), np.zeros((sc.n_agents, sc.n_axes))
    return np.ones(sc.n_agents), np.array(sc.f_hat, dtype=float)


# --------------------------------------------------------------------------- the result
@dataclass(eq=False)
class PlaneResult:
    """A plane run: recorded arrays, per-agent accumulators, per-step series, metadata.

    Attributes
    ----------
    t : ndarray, shape (n_rec + 1,)
    x, v : ndarray, shape (n_rec + 1, N, m)
        Positions and velocities at the recorded samples (empty with ``record="summary"``).
    w : ndarray, shape (n_rec, N, m)
        Applied transformed inputs.
    delta : ndarray, shape (n_rec, N)
    status : ndarray of int8, shape (n_rec, N)
        0 optimal, 1 infeasible, 2 solver failure.
    leader : ndarray, shape (n_rec + 1, m)
    violation : ndarray, shape (n_rec, N)
        Under ``on_infeasible="least_violation"``, each infeasible agent-step's largest
        violation of a distance row by the input applied (inf where the box rows alone were
        empty and full braking was applied); 0 elsewhere.
    per_agent : ndarray, shape (len(PER_AGENT_ROWS), N)
        Accumulators over every step (:data:`PER_AGENT_ROWS`): each agent's largest excess
        over its bounds (any axis), infeasible steps, most distance rows in one step, and
        its smallest pair distance and obstacle clearance among the periods judged (exact
        where it is below the run's smallest so far or ``D_s``; the run's minima in
        :meth:`summary` are exact).
    series : dict of ndarray, shape (steps,)
        ``min_pair_distance`` and ``min_obstacle_clearance`` of each period (inf where no
        pair or obstacle could matter), ``infeasible`` agents of each step,
        ``largest_violation`` of each step (see ``violation``).
    metadata : dict
    """

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    w: np.ndarray
    delta: np.ndarray
    status: np.ndarray
    leader: np.ndarray
    violation: np.ndarray
    per_agent: np.ndarray
    series: dict
    controller: str
    on_infeasible: str
    metadata: dict = field(default_factory=dict)

    def _row(self, name: str) -> np.ndarray:
        return self.per_agent[PER_AGENT_ROWS.index(name)]

    @property
    def steps_completed(self) -> int:
        """Number of periods run."""
        return int(self.metadata.get("steps_completed", 0))

    def summary(self) -> dict:
        """Headline numbers of the run (JSON-serialisable).

        Returns
        -------
        dict
            ``collisions`` (pair-periods below ``D_s``), ``obstacle_hits`` (agent-periods
            below ``D_s`` from a surface), ``min_pair_distance`` and
            ``min_obstacle_clearance`` (between samples, exact on the held motion),
            ``bound_excess`` per kind (0 where every bound held; largest over agents and
            axes), ``infeasible_agent_steps``, the formation error at the end, the timing.
        """
        md = self.metadata

        def excess(row, bound):
            over = self._row(row)  # an excess below 1e-12 of the bound is rounding (as the
            # line's violations(): u = w / g with w = q g gives q to a few ulps)
            over = np.where(over > EXCESS_RTOL * np.asarray(bound), over, 0.0)
            return float(np.max(over, initial=0.0))

        return {
            "scenario": md.get("scenario_name"), "controller": self.controller,
            "on_infeasible": self.on_infeasible, "n_agents": int(self.per_agent.shape[1]),
            "n_axes": md.get("n_axes"), "dt": md.get("dt"), "steps": self.steps_completed,
            "collisions": int(md.get("collisions", 0)),
            "obstacle_hits": int(md.get("obstacle_hits", 0)),
            "min_pair_distance": float(md.get("min_pair_distance", math.inf)),
            "min_obstacle_clearance": float(md.get("min_obstacle_clearance", math.inf)),
            "D_s": md.get("D_s"), "monitor_radius": md.get("monitor_radius"),
            "bound_excess": {name: excess(row, md["bounds_min"][kind]) for name, row, kind in (
                ("position", "position_excess", "p"),
                ("position_between_samples", "position_excess_between_samples", "p"),
                ("velocity", "velocity_excess", "v"), ("input", "input_excess", "q"))},
            "infeasible_agent_steps": int(self._row("infeasible_steps").sum()),
            "agents_ever_infeasible": int(np.count_nonzero(self._row("infeasible_steps"))),
            "mean_distance_rows": float(md.get("distance_rows_total", 0)
                                        / max(1, self.steps_completed * self.per_agent.shape[1])),
            "final_formation_error_max": md.get("final_formation_error_max"),
            "wall_time_s": md.get("wall_time_s"),
            "ns_per_agent_step": md.get("ns_per_agent_step"),
            "complete": bool(md.get("complete", False)),
        }

    def to_pandas(self):
        """Return the per-agent accumulators as a :class:`pandas.DataFrame`, one row per agent.

        Returns
        -------
        pandas.DataFrame
            Index ``agent`` (1-based), a column per :data:`PER_AGENT_ROWS`.
        """
        import pandas as pd

        frame = pd.DataFrame(self.per_agent.T, columns=list(PER_AGENT_ROWS))
        frame.index = pd.RangeIndex(1, self.per_agent.shape[1] + 1, name="agent")
        return frame


# --------------------------------------------------------------------------- the run
def _check_choice(name, value, choices):
    if not isinstance(value, str) or value not in choices:
        raise ScenarioError(f"{name}: got {value!r}, expected one of {list(choices)}",
                            parameter=name)


def simulate_plane(scenario: PlaneScenario, controller: str = "qp2",
                   on_infeasible: str = "least_violation", steps: int | None = None,
                   record: str = "states", record_every: int = 1) -> PlaneResult:
    """Simulate a team in R^m on ``[0, T]`` (the sampled-data closed loop, exact held motion).

    Parameters
    ----------
    scenario : PlaneScenario
    controller : {"qp2", "qp1", "clf"}
        Box rows per axis and distance rows (:data:`~safecbf.control.plane_step.PLANE_CONTROLLERS`).
    on_infeasible : {"least_violation", "brake", "midpoint", "raise"}
        What an agent applies where its QP has no solution (default: the input of the box
        rows that violates the distance rows least, its shortfall taken on by the neighbours
        at the next step; mathematics §11); the step is counted as infeasible whatever the
        policy.
    steps : int, optional
        Only the first ``steps`` periods.
    record : {"states", "summary"}
        Keep the states, inputs and statuses, or only the accumulators and series.
    record_every : int
        Keep every k-th sample and step.

    Returns
    -------
    PlaneResult

    Raises
    ------
    ScenarioError
        For an argument that is invalid, a ``qp2`` start outside the braking-distance safe
        set, or a recording that does not fit in memory.
    InfeasibleStepError
        With ``on_infeasible="raise"``; the run so far is its ``partial_result``.
    """
    if not isinstance(scenario, PlaneScenario):
        raise ScenarioError(f"scenario: got {type(scenario).__name__}, expected a "
                            "PlaneScenario", parameter="scenario")
    check_plane_controller(controller)
    _check_choice("on_infeasible", on_infeasible, PLANE_POLICIES)
    _check_choice("record", record, ("states", "summary"))
    if (isinstance(record_every, bool) or not isinstance(record_every, int | np.integer)
            or record_every < 1):
        raise ScenarioError(f"record_every: got {record_every!r}, expected a whole number >= 1",
                            parameter="record_every")
    sc = scenario
    n_total = sc.n_steps
    if steps is not None:
        if (isinstance(steps, bool) or not isinstance(steps, int | np.integer)
                or not 0 <= steps <= n_total):
            raise ScenarioError(f"steps: got {steps!r}, expected an integer in [0, {n_total}]",
                                parameter="steps")
        n_total = int(steps)
    if controller == "qp2":
        sc.check_braking_start()
    n, m = sc.n_agents, sc.n_axes
    every = int(record_every)
    keep = record == "states"
    n_rec = (n_total + every - 1) // every if keep else 0
    n_samp = n_total // every + 1 if keep else 0
    check_memory(8.0 * n * (m * (3 * n_rec + 3 * n_samp) + 2 * n_rec) + 24.0 * n_total,
                 f"simulating {sc.name} in R^{m} for {n_total:,} steps of N = {n} agents",
                 "record='summary', a larger record_every or fewer steps", "steps")

    setup = time.perf_counter()
    kernel = step_kernel(controller)
    arrays = plane_arrays(sc)
    setup_s = time.perf_counter() - setup
    t_grid, lead_pos, lead_vel, used_vel = sc.leader_samples(n_total)
    gain, drift = _plant(sc)
    gain, drift = np.ascontiguousarray(gain, dtype=float), np.ascontiguousarray(drift)
    policy = PLANE_POLICIES.index(on_infeasible)
    has_rows = PLANE_CONTROLLERS[controller][1] is not None and sc.sensing_radius > 0
    r_mon = monitor_radius(sc)

    x = np.array(sc.x1_0, dtype=float)
    v = np.array(sc.x2_0, dtype=float)
    rec_x = np.empty((n_samp, n, m))
    rec_v = np.empty((n_samp, n, m))
    if keep:
        rec_x[0], rec_v[0] = x, v
    rec_w = np.empty((n_rec, n, m))
    rec_delta = np.empty((n_rec, n))
    rec_status = np.zeros((n_rec, n), dtype=np.int8)
    rec_violation = np.zeros((n_rec, n))
    per_agent = np.zeros((len(PER_AGENT_ROWS), n))
    per_agent[:4] = -np.inf
    per_agent[5:7] = np.inf
    series = {"min_pair_distance": np.full(n_total, np.inf),
              "min_obstacle_clearance": np.full(n_total, np.inf),
              "infeasible": np.zeros(n_total, dtype=np.int64),
              "largest_violation": np.zeros(n_total)}
    xi, xi_dot = np.empty((n, m)), np.empty((n, m))
    cols = [np.empty(n) for _ in range(4)]
    w = np.zeros((n, m))
    delta = np.zeros(n)
    status = np.zeros(n, dtype=np.int8)
    n_rows = np.zeros(n, dtype=np.int64)
    violation = np.zeros(n)
    carried = np.zeros(n)
    x_old, v_old, acc = np.empty((n, m)), np.empty((n, m)), np.empty((n, m))
    empty_ptr, empty_idx = np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ax = arrays["axis_data"]
    p_b, v_b, q_b = np.ascontiguousarray(sc.p), np.ascontiguousarray(sc.v), np.ascontiguousarray(
        sc.q)
    g = np.ascontiguousarray(sc.g, dtype=float)
    dt, half_dt2 = sc.dt, 0.5 * sc.dt * sc.dt
    state = {"collisions": 0, "obstacle_hits": 0, "best_pair": math.inf,
             "best_obstacle": math.inf, "rows": 0, "done": 0, "first_collision": None,
             "first_step_s": 0.0}

    def result(k_done: int, wall: float, stopped_by: BaseException | None = None):
        ms, mw = (k_done // every + 1, (k_done + every - 1) // every) if keep else (0, 0)
        target = lead_pos[k_done][None, :] + sc.offsets
        md = {"scenario_name": sc.name,
              "bounds_min": {name: np.min(getattr(sc, name), axis=1).tolist()
                             for name in ("p", "v", "q")},
              "scenario": sc.to_dict(), "n_axes": m, "dt": dt,
              "D_s": sc.D_s, "sensing_radius": sc.sensing_radius, "monitor_radius": r_mon,
              "steps_completed": k_done, "steps_requested": n_total,
              "complete": stopped_by is None, "collisions": state["collisions"],
              "first_collision_step": state["first_collision"],
              "obstacle_hits": state["obstacle_hits"], "min_pair_distance": state["best_pair"],
              "min_obstacle_clearance": state["best_obstacle"],
              "distance_rows_total": state["rows"],
              "final_formation_error_max": float(np.max(np.linalg.norm(x - target, axis=1))),
              "wall_time_s": wall, "setup_time_s": setup_s + state["first_step_s"],
              "ns_per_agent_step": 1e9 * (wall - state["first_step_s"])
              / max(1, (k_done - 1) * n),
              "provenance": dict(sc.provenance)}
        if stopped_by is not None:
            md["stopped_by"] = f"{type(stopped_by).__name__}: {stopped_by}"[:500]
        return PlaneResult(
            t=t_grid[: k_done + 1: every].copy() if keep else np.zeros(0),
            x=rec_x[:ms], v=rec_v[:ms], w=rec_w[:mw], delta=rec_delta[:mw],
            status=rec_status[:mw], violation=rec_violation[:mw],
            leader=lead_pos[: k_done + 1: every].copy() if keep else np.zeros((0, m)),
            per_agent=per_agent.copy(), series={k: s[:k_done].copy() for k, s in series.items()},
            controller=controller, on_infeasible=on_infeasible, metadata=md)

    start = time.perf_counter()
    done = 0
    try:
        for k in range(n_total):
            monitored = close_pairs(x, r_mon)  # one tree: the pairs checked and sensed
            if has_rows:
                gaps = np.linalg.norm(x[monitored[:, 0]] - x[monitored[:, 1]], axis=1)
                indptr, indices = adjacency_lists(monitored[gaps <= sc.sensing_radius], n)
            else:
                indptr, indices = empty_ptr, empty_idx
            _formation_errors(arrays["indptr"], arrays["indices"], arrays["data"], arrays["a0"],
                              x, v, sc.offsets, lead_pos[k], used_vel[k], xi, xi_dot, *cols)
            bad = kernel(policy, x, v, xi, xi_dot, ax, arrays["agent_data"],
                         arrays["scalars"], indptr, indices, arrays["centres"], arrays["radii"],
                         w, delta, status, n_rows, violation, carried)
            # each agent's shortfall, taken on by its neighbours at the next step
            # (least_violation only: other policies leave violation at 0; inf is not carried)
            np.copyto(carried, np.where(np.isfinite(violation), violation, 0.0))
            if bad and policy == 2:
                agents = np.flatnonzero(status != 0).tolist()
                raise InfeasibleStepError(
                    f"t = {t_grid[k]:g} s: {controller} is infeasible in R^{m} for agent(s) "
                    f"{[i + 1 for i in agents[:10]]} (indices {agents[:10]})",
                    agents=agents, time=float(t_grid[k]))
            series["infeasible"][k] = bad
            series["largest_violation"][k] = violation.max(initial=0.0)
            per_agent[4] += status != 0
            per_agent[7] = np.maximum(per_agent[7], n_rows)
            state["rows"] += int(n_rows.sum())
            if keep and k % every == 0:
                j = k // every
                rec_w[j], rec_delta[j], rec_status[j] = w, delta, status
                rec_violation[j] = violation
            _advance(x, v, w, gain, drift, dt, half_dt2, p_b, v_b, q_b, g, acc, per_agent,
                     x_old, v_old)
            gap, hits = _pair_gaps(monitored, x_old, v_old, acc, dt, sc.D_s,
                                   state["best_pair"], per_agent)
            series["min_pair_distance"][k] = gap
            state["best_pair"] = min(state["best_pair"], gap)
            if hits and state["first_collision"] is None:
                state["first_collision"] = k
            state["collisions"] += hits
            if sc.n_obstacles:
                gap, hits = _obstacle_gaps(x_old, v_old, acc, arrays["centres"],
                                           arrays["radii"], dt, sc.D_s,
                                           state["best_obstacle"], per_agent)
                series["min_obstacle_clearance"][k] = gap
                state["best_obstacle"] = min(state["best_obstacle"], gap)
                state["obstacle_hits"] += hits
            if keep and (k + 1) % every == 0:
                rec_x[(k + 1) // every], rec_v[(k + 1) // every] = x, v
            done = k + 1
            if k == 0:  # the first step compiles (or loads) the helpers: not timed
                state["first_step_s"] = time.perf_counter() - start
    except BaseException as exc:  # anything, Ctrl-C included: keep the run so far
        with contextlib.suppress(Exception):
            exc.partial_result = result(done, time.perf_counter() - start, stopped_by=exc)
        raise
    return result(n_total, time.perf_counter() - start)
