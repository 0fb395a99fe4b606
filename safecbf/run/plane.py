r"""A team in R^m in closed loop: held inputs, exact held motion, safety measured between samples.

Beyond the paper (mathematics §10, §11). :func:`simulate_plane` runs a
:class:`~safecbf.model.plane.PlaneScenario`: at every sampling instant each agent solves its QP
(:mod:`safecbf.control.plane_step`), the input is held over the period and the plant
:math:`\ddot p_{ik} = g_{ik}' w_{ik} + \hat f_{ik}` (or the true mass's) is integrated exactly,
as the line's run does axis by axis (:func:`~safecbf.model.constraints.held_motion`).

**What is measured, and where.** Over a period every relative acceleration is constant, so
each pair's and each agent-obstacle distance is exact on the held motion:
:func:`~safecbf.model.distance.held_gap` finds the smallest distance over the period (the
same quartic as :func:`~safecbf.model.distance.held_min_distance`, compiled, its cubic's
roots bracketed and bisected; the tests hold the two equal, and both to dense sub-sampling).
The pairs checked are those within the monitor radius at the period's start,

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

**How it runs.** The whole time loop is compiled, in the plane's generated module
(:func:`~safecbf.control.plane_step.plane_module`, cached per controller as the step is):
this function allocates every record, accumulator and workspace once, then calls its
``run_chunk`` on chunks of steps (:class:`~safecbf.run.driver.Chunks`, about a quarter of a
second each), so that Ctrl-C or any exception between chunks keeps the steps completed
(``partial_result``), and the raise policy's stop is raised here with the agents and the
time. Each step finds the pairs within the monitor radius by a compiled cell list
(:func:`~safecbf.control.plane_step.cell_pairs`, :math:`O(N)` for a team of bounded density),
run at :math:`(1 + s)` times the radius (:data:`~safecbf.control.plane_step.SKIN` :math:`= s`)
and its pairs kept as candidates until an agent has moved :math:`s/2` of the radius (a
Verlet list: exactly the cell list's pairs, in its order, at every step), and judges them
in ascending :math:`(i, j)` order; the sensed pairs among them give the
neighbour lists. The per-agent ``min_pair_distance`` depends on that order where it is not
exact (a pair is skipped once the period's smallest so far is below its bound); the run's
numbers (collisions, the smallest distances, the series) do not.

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

from ..control.plane_step import (
    PLANE_CONTROLLERS,
    PLANE_POLICIES,
    cell_workspace,
    check_plane_controller,
    plane_arrays,
    plane_module,
)
from ..errors import InfeasibleStepError, ScenarioError
from ..model.distance import held_gap
from ..model.plane import PlaneScenario
from ..model.scenario import check_memory
from .driver import FIRST_CHUNK_AGENT_STEPS, Chunks, refuse_beyond_sampling_bound

__all__ = ["EXCESS_RTOL", "PER_AGENT_ROWS", "PlaneResult", "held_gap", "monitor_radius",
           "simulate_plane"]

#: An excess over a bound below this fraction of it is rounding, not a violation (as the
#: line's :meth:`~safecbf.run.result.SimulationResult.violations`).
EXCESS_RTOL = 1e-12
#: Room for this many monitored pairs per agent at first (the run grows it where a step has
#: more, and redoes that step).
PAIRS_PER_AGENT = 8
#: Rows of the per-agent accumulators ``PlaneResult.per_agent`` (N of each).
PER_AGENT_ROWS = ("position_excess", "position_excess_between_samples", "velocity_excess",
                  "input_excess", "infeasible_steps", "min_pair_distance",
                  "min_obstacle_clearance", "distance_rows")


# --------------------------------------------------------------------------- the monitor radius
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
        where it is below the run's smallest so far or ``D_s``; pairs are judged in
        ascending ``(i, j)`` order, agents in index order; the run's minima in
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


def _check_sampled(sc: PlaneScenario, controller: str, beyond: bool) -> str | None:
    """Check a ``qp2_sd`` run's preconditions; return the warning's sentence, if any.

    A dt above the box rows' bound is refused (or, asked, warned about); a start outside the
    sampled safe sets is refused.
    """
    if not isinstance(beyond, bool | np.bool_):
        raise ScenarioError(f"beyond_sampling_bound = {beyond!r}, expected True or False",
                            parameter="beyond_sampling_bound")
    if controller != "qp2_sd":
        return None
    sc.check_sampled_start()
    return refuse_beyond_sampling_bound(sc.dt, sc.sampling_bound(), beyond,
                                        "PlaneScenario.sampling_bound")


def simulate_plane(scenario: PlaneScenario, controller: str = "qp2",
                   on_infeasible: str = "least_violation", steps: int | None = None,
                   record: str = "states", record_every: int = 1,
                   beyond_sampling_bound: bool = False) -> PlaneResult:
    """Simulate a team in R^m on ``[0, T]`` (the sampled-data closed loop, exact held motion).

    Parameters
    ----------
    scenario : PlaneScenario
    controller : {"qp2", "qp1", "clf", "qp2_sd"}
        Box rows per axis and distance rows (:data:`~safecbf.control.plane_step.PLANE_CONTROLLERS`);
        ``"qp2_sd"``: §9's rows per axis and §11's distance rows over a held period.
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
    beyond_sampling_bound : bool
        ``qp2_sd`` only: run a sampling period above the box rows' guaranteed bound
        (:meth:`~safecbf.model.plane.PlaneScenario.sampling_bound`) with a warning, issued
        once and kept in ``metadata["warnings"]``, instead of refusing it.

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
    warning = _check_sampled(sc, controller, beyond_sampling_bound)
    n, m = sc.n_agents, sc.n_axes
    every = int(record_every)
    keep = record == "states"
    n_rec = (n_total + every - 1) // every if keep else 0
    n_samp = n_total // every + 1 if keep else 0
    check_memory(8.0 * n * (m * (3 * n_rec + 3 * n_samp) + 2 * n_rec) + 24.0 * n_total,
                 f"simulating {sc.name} in R^{m} for {n_total:,} steps of N = {n} agents",
                 "record='summary', a larger record_every or fewer steps", "steps")

    setup = time.perf_counter()
    mod = plane_module(controller)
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
    # collisions, obstacle hits, distance rows, first collision step (-1: none), pairs the
    # buffers lacked room for (0: none), steps completed; the smallest distances so far
    counts = np.array([0, 0, 0, -1, 0, 0], dtype=np.int64)
    bests = np.full(2, np.inf)
    # every workspace once per run: the step's rows (at most N - 1 neighbours), the cell list
    work = [np.empty((n, m)), np.empty((n, m)), *(np.empty(n) for _ in range(4)),
            np.zeros((n, m)), np.zeros(n), np.zeros(n, dtype=np.int8),
            np.zeros(n, dtype=np.int64), np.zeros(n), np.zeros(n), np.empty((n, m)),
            np.empty((n, m)), np.empty((n, m)), *cell_workspace(n, m)]
    step_ws = mod.workspace(m, mod.N_ROWS * m + max(n - 1, 0) + sc.n_obstacles)
    status = work[8]  # each agent's status of the last step (the raise policy names them)

    def buffers(pairs: int):  # the monitored and sensed pairs, each agent's neighbours, the
        # candidate pairs (as many: the others are among them), where the agents were when
        # they were found, and their number (-1: none yet; new buffers start over)
        return [np.empty((pairs, 2), dtype=np.int64), np.empty((pairs, 2), dtype=np.int64),
                np.zeros(n + 1, dtype=np.int64), np.empty(2 * pairs, dtype=np.int64),
                np.empty((pairs, 2), dtype=np.int64), np.empty((n, m)),
                np.full(1, -1, dtype=np.int64)]

    lists = buffers(PAIRS_PER_AGENT * n + 16)
    ax = arrays["axis_data"]
    p_b, v_b, q_b = (np.ascontiguousarray(getattr(sc, k)) for k in ("p", "v", "q"))
    g = np.ascontiguousarray(sc.g, dtype=float)
    dt, half_dt2 = sc.dt, 0.5 * sc.dt * sc.dt
    timing = {"compile_s": 0.0}

    def chunk(k0: int, k1: int) -> int:
        return mod.run_chunk(
            k0, k1, every, keep, policy, has_rows, r_mon, x, v, lead_pos, used_vel,
            arrays["indptr"], arrays["indices"], arrays["data"], arrays["a0"], sc.offsets, ax,
            arrays["agent_data"], arrays["scalars"], arrays["centres"], arrays["radii"], gain,
            drift, dt, half_dt2, p_b, v_b, q_b, g, rec_x, rec_v, rec_w, rec_delta, rec_status,
            rec_violation, per_agent, series["min_pair_distance"],
            series["min_obstacle_clearance"], series["infeasible"],
            series["largest_violation"], counts, bests, *work, *lists, *step_ws)

    def result(k_done: int, wall: float, stopped_by: BaseException | None = None):
        ms, mw = (k_done // every + 1, (k_done + every - 1) // every) if keep else (0, 0)
        target = lead_pos[k_done][None, :] + sc.offsets
        first = int(counts[3])
        md = {"scenario_name": sc.name,
              "bounds_min": {name: np.min(getattr(sc, name), axis=1).tolist()
                             for name in ("p", "v", "q")},
              "scenario": sc.to_dict(), "n_axes": m, "dt": dt,
              "D_s": sc.D_s, "sensing_radius": sc.sensing_radius, "monitor_radius": r_mon,
              "steps_completed": k_done, "steps_requested": n_total,
              "complete": stopped_by is None, "collisions": int(counts[0]),
              "first_collision_step": first if first >= 0 else None,
              "obstacle_hits": int(counts[1]), "min_pair_distance": float(bests[0]),
              "min_obstacle_clearance": float(bests[1]),
              "distance_rows_total": int(counts[2]),
              "final_formation_error_max": float(np.max(np.linalg.norm(x - target, axis=1))),
              "wall_time_s": wall, "setup_time_s": setup_s + timing["compile_s"],
              "ns_per_agent_step": 1e9 * (wall - timing["compile_s"]) / max(1, k_done * n),
              "provenance": dict(sc.provenance), "warnings": [warning] if warning else []}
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
    try:
        chunk(0, 0)  # compile (or load from the disk cache) before anything is timed
        timing["compile_s"] = time.perf_counter() - start
        chunks = Chunks(1, False, max(1, FIRST_CHUNK_AGENT_STEPS // max(n, 1)))
        k = 0
        while k < n_total:
            _, steps_next = chunks.next()
            k1 = min(n_total, k + steps_next)
            t0 = time.perf_counter()
            reached = chunk(k, k1)
            elapsed = time.perf_counter() - t0
            if reached < k1 and counts[4]:  # more pairs than room: grow, redo the step
                lists = buffers(2 * int(counts[4]))
                counts[4] = 0
            elif reached < k1:  # the raise policy stopped the run at step `reached`
                agents = np.flatnonzero(status != 0).tolist()
                raise InfeasibleStepError(
                    f"t = {t_grid[reached]:g} s: {controller} is infeasible in R^{m} for "
                    f"agent(s) {[i + 1 for i in agents[:10]]} (indices {agents[:10]})",
                    agents=agents, time=float(t_grid[reached]))
            if reached > k:
                chunks.done(1, reached - k, elapsed)
            k = reached
    except BaseException as exc:  # anything, Ctrl-C included: keep the run so far
        with contextlib.suppress(Exception):  # the steps the compiled loop completed
            exc.partial_result = result(int(counts[5]), time.perf_counter() - start,
                                        stopped_by=exc)
        raise
    return result(n_total, time.perf_counter() - start)
