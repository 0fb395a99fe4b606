r"""Sampled-data simulation of the multi-agent system under a QP controller.

At every sampling instant :math:`t_k = k\,\Delta t` each agent solves its QP; the input is
held over :math:`[t_k, t_{k+1})` (zero-order hold) and the true plant
:math:`m_i \ddot x_{i1} = u_i` (or the model, :math:`\ddot x_{i1} = g_i u_i + \hat f_i`, when
``true_mass`` is ``None``) is integrated exactly: with a constant input the acceleration is
constant over the period.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import secrets
import sys
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba.extending import register_jitable

from . import constraints as C
from .control import POLICIES, StepController, check_arguments, infeasible_message
from .disturbances import DisturbanceError, plant
from .errors import InfeasibleStepError, ResultFileError, ScenarioError
from .qp import INFEASIBLE, SOLVER_FAILURE, active_rows, row_names
from .scenario import (
    LEADER_CHECK_POINTS,
    MEMORY_SHARE,
    Scenario,
    _positive_scalar,
    available_memory,
    check_eps,
    check_memory,
)

__all__ = [
    "FORMAT_VERSION", "SimulationResult", "arrays_checksum", "check_writable", "is_result_file",
    "recording_bytes", "result_path", "simulate", "simulate_desired_dynamics", "versions",
]


def versions() -> dict:
    """Versions of Python, the platform and the packages a run depends on.

    Returns
    -------
    dict
        Name -> version string (read once per process).
    """
    return dict(_versions())


@functools.cache
def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("safecbf", "numpy", "numba", "scipy", "cvxpy", "clarabel", "matplotlib"):
        # an imported package says its version itself; the installed metadata is looked up
        # only for the others (each lookup scans the installation: ~2-20 ms in a new process)
        imported = getattr(sys.modules.get(pkg), "__version__", None)
        if isinstance(imported, str):
            out[pkg] = imported
            continue
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# --------------------------------------------------------------------------- shared pieces
#: The exact zero-order-hold update over one period of constant acceleration:
#: :func:`safecbf.constraints.held_motion`, the same function the sampled-data rows use.
plant_step = C.held_motion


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
    :data:`STATE_ROWS`, :mod:`safecbf.kernels`). Passing the accumulator array itself would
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


RECORDS = ("states", "full", "summary")


class _Recorded:
    """A result array: as recorded, or recomputed from the states on first use."""

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return None  # the dataclass default
        value = obj.__dict__.get("_" + self.name)
        if value is None:
            value = obj._derive(self.name)
        return value

    def __set__(self, obj, value):
        obj.__dict__["_" + self.name] = value


@dataclass
class SimulationResult:
    """Everything one simulation recorded, and what can be recomputed from it.

    Arrays indexed by sample have ``n + 1`` rows (states at :math:`t_0..t_n`); arrays
    indexed by step have ``n`` rows (inputs applied over :math:`[t_k, t_{k+1})`). With
    ``record_every = k`` only every k-th sample and step is kept.

    **What is stored per record mode** (:func:`simulate`'s ``record``):

    * ``"states"`` (default): ``x1, x2, w, delta, status`` (and the time grid, leader and
      step times, and Clarabel's per-agent QP times). ``u``, ``rows_a, rows_b, lower,
      upper``, :attr:`active` and :meth:`row_margins` are recomputed on first use from the
      states and the scenario, by the same compiled code as the run, bit for bit what
      ``"full"`` records.
    * ``"full"``: every array recorded during the run.
    * ``"summary"``: no trajectory (reading ``x1`` and the like raises
      :class:`~safecbf.errors.ScenarioError`). :meth:`violations`,
      :meth:`infeasible_steps`, :meth:`tracking_rms` (any window, either reference),
      :meth:`input_total_variation`, :meth:`input_reversals` (default ``atol``),
      :meth:`barrier_minima`, :meth:`safety_margins` and :meth:`summary` come from
      accumulators the run updates at every step and sample (:data:`ACC_ROWS`).

    Every mode collects the accumulators; the metrics use the trajectory when it is complete
    (``"states"`` or ``"full"`` with ``record_every = 1``, exactly as before) and the
    accumulators otherwise (equal maxima, minima and counts; sums to rounding).

    **Timing.** ``step_time`` is the wall time of each control step. The compiled run
    (``metadata["engine"] == "compiled"``) solves a chunk of steps in one call, so each step
    of a chunk gets the chunk's time divided by its steps; ``qp_time`` is then ``step_time /
    N`` for every agent (a read-only broadcast view), as it is for the exact solver step by
    step. Only ``solver="clarabel"`` times each agent's QP. To time the exact solver's QPs
    one step at a time, use :func:`safecbf.control.time_qps`.

    Attributes
    ----------
    t : ndarray, shape (n + 1,)
        Sampling instants.
    x1, x2 : ndarray, shape (n + 1, N)
        Positions and velocities.
    leader, leader_velocity : ndarray, shape (n + 1,)
        The leader's true position and velocity.
    w, u, delta : ndarray, shape (n, N)
        Transformed input, applied input :math:`u = w/g`, CLF slack.
    status : ndarray of int8, shape (n, N)
        0 optimal, 1 infeasible, 2 solver failure.
    rows_a, rows_b : ndarray, shape (n, R, N)
        The CBF/input rows ``rows_a * w + rows_b >= 0`` of every step (names in
        ``row_names``); :attr:`active` and :meth:`row_margins` derive from them.
    lower, upper : ndarray, shape (n, N)
        The interval of ``w`` the rows allowed.
    step_time : ndarray, shape (n,)
        Wall time of each control step (all agents; see Timing).
    qp_time : ndarray, shape (n, N)
        Wall time per agent-QP (see Timing).
    p, v, q, gamma : ndarray, shape (N,)
        Bounds used to compute barrier values and violations.
    controller, solver, on_infeasible : str
        How the run was made.
    row_names : tuple of str
        Names of the rows of ``active``.
    metadata : dict
        Scenario description, provenance, versions, wall time of the run, ``setup_time_s``
        (building the controller: compiling or loading the compiled code, which no step
        time includes), ``engine`` (``"compiled"`` or ``"step"``) and ``threads``.
    record : {"states", "full", "summary"}
        What the run kept.
    record_every : int
        Every how many samples and steps it kept one.
    accumulators : dict
        ``acc`` (rows :data:`ACC_ROWS`, per agent), ``series`` (per-sample sums over agents
        of the squared tracking errors from the leader and from the reachable position) and
        ``first`` (first infeasible step, -1 if none).
    """

    t: np.ndarray = _Recorded()
    x1: np.ndarray = _Recorded()
    x2: np.ndarray = _Recorded()
    leader: np.ndarray = _Recorded()
    leader_velocity: np.ndarray = _Recorded()
    w: np.ndarray = _Recorded()
    u: np.ndarray = _Recorded()
    delta: np.ndarray = _Recorded()
    status: np.ndarray = _Recorded()
    rows_a: np.ndarray = _Recorded()
    rows_b: np.ndarray = _Recorded()
    lower: np.ndarray = _Recorded()
    upper: np.ndarray = _Recorded()
    step_time: np.ndarray = _Recorded()
    qp_time: np.ndarray = _Recorded()
    p: np.ndarray = _Recorded()
    v: np.ndarray = _Recorded()
    q: np.ndarray = _Recorded()
    gamma: np.ndarray = _Recorded()
    controller: str = ""
    solver: str = ""
    on_infeasible: str = ""
    row_names: tuple = ()
    metadata: dict = field(default_factory=dict)
    record: str = "full"
    record_every: int = 1
    accumulators: dict | None = None

    _ARRAYS = ("t", "x1", "x2", "leader", "leader_velocity", "w", "u", "delta", "status",
               "rows_a", "rows_b", "lower", "upper", "step_time", "qp_time", "p", "v", "q", "gamma")
    #: Arrays recomputed on demand (not stored) with ``record="states"``.
    RECOMPUTED = ("u", "rows_a", "rows_b", "lower", "upper")
    _TRAJECTORY = ("t", "x1", "x2", "leader", "leader_velocity", "w", "u", "delta", "status",
                   "rows_a", "rows_b", "lower", "upper", "step_time", "qp_time")

    # ----------------------------------------------------------------- recomputation
    def stored(self, name: str):
        """Return array ``name`` as stored (None when it is recomputed or not kept).

        Parameters
        ----------
        name : str
            One of the array names.

        Returns
        -------
        ndarray or None
        """
        if name in self.__dict__.get("_derived_names", ()):
            return None
        return self.__dict__.get("_" + name)

    def _derive(self, name: str):
        if self.record == "summary" and name in self._TRAJECTORY:
            raise ScenarioError(
                f"{name}: a run with record='summary' keeps no trajectory; its metrics are "
                "violations(), infeasible_steps(), tracking_rms(), input_total_variation(), "
                "input_reversals(), barrier_minima(), safety_margins() and summary(); "
                "simulate with record='states' for the trajectory", parameter="record")
        if name == "u":
            value = self.w / np.asarray(self.metadata["scenario"]["g"], dtype=float)
        elif name in ("rows_a", "rows_b", "lower", "upper"):
            self._recompute_rows()
            return self.__dict__["_" + name]
        elif name == "qp_time":
            st = self.step_time
            value = np.broadcast_to((st / self.n_agents)[:, None], (st.shape[0], self.n_agents))
        else:
            raise ScenarioError(f"{name} was not recorded in this result", parameter="record")
        self._keep_derived(name, value)
        return value

    def _keep_derived(self, name: str, value) -> None:
        self.__dict__["_" + name] = value
        self.__dict__.setdefault("_derived_names", set()).add(name)

    def _recompute_rows(self) -> None:
        """Rows and intervals at the recorded steps, by the code that made the run."""
        m = self.w.shape[0]
        sc = _scenario_from_dict(self.metadata["scenario"])
        used = self.leader_velocity if sc.leader_velocity_known else np.zeros_like(self.leader)
        if self.metadata.get("engine") == "compiled":
            from .kernels import CSR, run_kernels

            args = _kernel_constants(sc)
            a, b, lower, upper = run_kernels(self.controller).rows_at(
                np.ascontiguousarray(self.x1[:m]), np.ascontiguousarray(self.x2[:m]),
                np.ascontiguousarray(self.leader[:m]), np.ascontiguousarray(used[:m]),
                CSR(*args["csr"]), args["a0"], args["per_agent"], args["scalars"])
        else:
            ctrl = StepController(sc, self.controller, self.solver)
            n_rows = len(self.row_names)
            a, b = np.empty((m, n_rows, self.n_agents)), np.empty((m, n_rows, self.n_agents))
            lower, upper = np.empty((m, self.n_agents)), np.empty((m, self.n_agents))
            for k in range(m):
                qp, lower[k], upper[k] = ctrl.qp_data(self.x1[k], self.x2[k], self.leader[k],
                                                      used[k])
                a[k], b[k] = qp.a, qp.b
        for name, value in (("rows_a", a), ("rows_b", b), ("lower", lower), ("upper", upper)):
            self._keep_derived(name, value)

    @property
    def complete(self) -> bool:
        """Whether the whole trajectory is kept (``"states"``/``"full"``, every sample)."""
        return self.record != "summary" and self.record_every == 1

    def _acc(self, row: str) -> np.ndarray:
        if self.accumulators is None:
            raise ScenarioError("this result has no metric accumulators (a result of an older "
                                "safecbf): simulate again", parameter="record")
        return self.accumulators["acc"][ACC_ROWS.index(row)]

    @property
    def dt(self) -> float:
        """Sampling period of the run."""
        return float(self.metadata["scenario"]["dt"])

    @property
    def steps_completed(self) -> int:
        """Number of steps simulated (all of them, whatever was recorded)."""
        if "steps_completed" in self.metadata:
            return int(self.metadata["steps_completed"])
        return int(self.w.shape[0])

    # ----------------------------------------------------------------- derived quantities
    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return int(np.shape(self.p)[0])

    @property
    def feasible(self) -> np.ndarray:
        """Boolean mask, shape (n, N): the agent's QP was solved at that step."""
        return self.status == 0

    @property
    def active(self) -> np.ndarray:
        """Rows holding with equality at the applied input, shape (n, R, N)."""
        return active_rows(self.rows_a, self.rows_b, self.w, self.status)

    def row_margins(self) -> np.ndarray:
        """Value of every row at the applied input (negative: violated), shape (n, R, N).

        Returns
        -------
        ndarray
        """
        return self.rows_a * self.w[:, None, :] + self.rows_b

    @property
    def h_s(self) -> np.ndarray:
        """Velocity barrier :math:`v^2 - x_2^2`, shape (n + 1, N)."""
        return C.velocity_barrier(self.x2, self.v)

    @property
    def h_r(self) -> np.ndarray:
        """Position barrier :math:`p^2 - x_1^2`, shape (n + 1, N)."""
        return C.position_barrier(self.x1, self.p)

    @property
    def h_r_plus(self) -> np.ndarray:
        """Braking barrier :math:`h^+`, shape (n + 1, N)."""
        return C.h_r_plus(self.x1, self.x2, self.p, self.gamma)

    @property
    def h_r_minus(self) -> np.ndarray:
        """Braking barrier :math:`h^-`, shape (n + 1, N)."""
        return C.h_r_minus(self.x1, self.x2, self.p, self.gamma)

    @property
    def tracking_error(self) -> np.ndarray:
        r"""Tracking errors :math:`x_{i1} - x_{01}`, shape (n + 1, N)."""
        return self.x1 - self.leader[:, None]

    @property
    def reachable_tracking_error(self) -> np.ndarray:
        r"""Errors from the nearest position each agent may take, shape (n + 1, N).

        .. math::

            x_{i1} - \operatorname{clip}(x_{01}, -p_i, p_i)

        Where the leader leaves an agent's box, no safe controller can follow it, and the
        plain :attr:`tracking_error` has a floor that says nothing about the controller
        (0.55 RMS for the paper's leader :math:`4\cos(0.2t)` and :math:`p = 3`). This error
        is zero when the agent waits at the bound nearest the leader.
        """
        return self.x1 - reachable_position(self.leader[:, None], self.p)

    def violations(self, rtol: float = 1e-12) -> dict:
        """Largest excess over each bound, per agent (0 where the bound always held).

        Parameters
        ----------
        rtol : float
            Round-off allowance relative to the bound: ``u = w / g`` with ``w = q g``
            gives ``q`` only to within a few ulps, which is not a violation.

        Returns
        -------
        dict
            ``"position"``, ``"velocity"``, ``"input"`` -> ndarray, shape (N,).
        """
        def excess(over, bound):
            return np.where(over > rtol * bound, over, 0.0)

        if not self.complete:
            return {"position": excess(self._acc("position_excess"), self.p),
                    "velocity": excess(self._acc("velocity_excess"), self.v),
                    "input": excess(self._acc("input_excess"), self.q)}

        def maxima(x, bound):
            if x.shape[0] == 0:
                return np.zeros(bound.shape)
            return excess(np.max(np.abs(x) - bound, axis=0), bound)

        return {"position": maxima(self.x1, self.p), "velocity": maxima(self.x2, self.v),
                "input": maxima(self.u, self.q)}

    def infeasible_steps(self) -> dict:
        """Count and first occurrence of steps without a QP solution.

        Returns
        -------
        dict
            ``count`` (agent-steps), ``per_agent`` (list), ``first_time`` (s or None),
            ``first_agents`` (zero-based indices at the first time), ``solver_failures``.
        """
        if not self.complete:
            per_agent = self._acc("infeasible").astype(int)
            failures = int(self._acc("solver_failures").sum())
            first = int(self.accumulators["first"][0])
            return {
                "count": int(per_agent.sum()), "per_agent": per_agent.tolist(),
                "first_time": None if first < 0 else float(first * self.dt),
                "first_agents": [] if first < 0 else np.flatnonzero(
                    self._acc("first_infeasible_agents")).tolist(),
                "solver_failures": failures, "infeasible": int(per_agent.sum()) - failures,
            }
        bad = self.status != 0
        steps = np.flatnonzero(bad.any(axis=1))
        first = int(steps[0]) if steps.size else None
        return {
            "count": int(bad.sum()),
            "per_agent": bad.sum(axis=0).astype(int).tolist(),
            "first_time": None if first is None else float(self.t[first]),
            "first_agents": [] if first is None else np.flatnonzero(bad[first]).tolist(),
            "solver_failures": int((self.status == SOLVER_FAILURE).sum()),
            "infeasible": int((self.status == INFEASIBLE).sum()),
        }

    def tracking_rms(self, after: float | None = None, relative_to: str = "leader") -> float:
        """RMS tracking error over all agents for ``t >= after`` (default: second half).

        Parameters
        ----------
        after : float, optional
            Start of the window in seconds.
        relative_to : {"leader", "reachable"}
            ``"leader"``: :attr:`tracking_error`; ``"reachable"``: the distance to the leader
            saturated to each agent's position bound (:attr:`reachable_tracking_error`).

        Returns
        -------
        float

        Raises
        ------
        ScenarioError
            If ``relative_to`` is not one of the two choices.
        """
        errors = {"leader": "tracking_error", "reachable": "reachable_tracking_error"}
        if relative_to not in errors:
            raise ScenarioError(f"relative_to = {relative_to!r}, expected one of "
                                f"{sorted(errors)}", parameter="relative_to")
        if not self.complete:
            series = self.accumulators["series"][0 if relative_to == "leader" else 1]
            t = np.arange(series.shape[0]) * self.dt
            after = t[-1] / 2 if after is None else after
            window = t >= after
            count = int(window.sum()) * self.n_agents
            return float(np.sqrt(series[window].sum() / count)) if count else float("nan")
        after = self.t[-1] / 2 if after is None else after
        err = getattr(self, errors[relative_to])[self.t >= after]
        return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")

    def input_total_variation(self) -> np.ndarray:
        r"""Total variation :math:`\sum_k |u_{k+1} - u_k|` of each agent's input, shape (N,).

        Returns
        -------
        ndarray
        """
        if not self.complete:
            return self._acc("input_total_variation").copy()
        return np.abs(np.diff(self.u, axis=0)).sum(axis=0)

    def input_reversals(self, atol: float = REVERSAL_ATOL) -> np.ndarray:
        r"""How often each agent's input changes direction, shape (N,): a chattering count.

        The number of sign changes in the sequence of input increments
        :math:`u_{k+1} - u_k`, skipping increments of size ``atol`` or less (a held or
        saturated input does not count). A smooth input reverses a few times per swing of
        the leader; a chattering one about every other step.

        Parameters
        ----------
        atol : float
            Increments at most this large are skipped.

        Returns
        -------
        ndarray of int, shape (N,)

        Raises
        ------
        ScenarioError
            Without the complete trajectory, for an ``atol`` other than the default (the
            run counted with :data:`REVERSAL_ATOL`).
        """
        if not self.complete:
            if atol != REVERSAL_ATOL:
                raise ScenarioError(f"atol = {atol!r}: without the complete trajectory only "
                                    f"the reversals counted during the run (atol = "
                                    f"{REVERSAL_ATOL:g}) are known", parameter="atol")
            return self._acc("input_reversals").astype(int)
        du = np.diff(self.u, axis=0)
        counts = []
        for column in du.T:  # post-processing, once per agent
            signs = np.sign(column[np.abs(column) > atol])
            counts.append(int(np.count_nonzero(signs[1:] != signs[:-1])))
        return np.array(counts, dtype=int)

    def barrier_minima(self) -> dict:
        """Smallest value of each barrier over the samples, per agent.

        Returns
        -------
        dict
            ``h_r_plus``, ``h_r_minus``, ``h_s``, ``h_r`` -> ndarray, shape (N,).
        """
        if not self.complete:
            return {"h_r_plus": self._acc("min_h_plus").copy(),
                    "h_r_minus": self._acc("min_h_minus").copy(),
                    "h_s": self._acc("min_h_s").copy(), "h_r": self._acc("min_h_r").copy()}
        return {name: getattr(self, name).min(axis=0)
                for name in ("h_r_plus", "h_r_minus", "h_s", "h_r")}

    def safety_margins(self) -> dict:
        """Return the margins of :func:`safecbf.analysis.safety_margins`, from accumulators.

        Available in every record mode (the position between samples is checked at every
        step of the run, with the acceleration the run applied).

        Returns
        -------
        dict
            ``min_h_plus``, ``min_h_minus``, ``min_h_s``, ``position_excess``,
            ``position_excess_between_samples``, ``velocity_excess``, ``input_excess``,
            ``infeasible_steps``.
        """
        viol = self.violations()
        minima = self.barrier_minima()
        between = self._acc("position_excess_between_samples")
        between = np.where(between > 1e-12 * self.p, between, 0.0)
        return {
            "min_h_plus": float(minima["h_r_plus"].min()),
            "min_h_minus": float(minima["h_r_minus"].min()),
            "min_h_s": float(minima["h_s"].min()),
            "position_excess": float(viol["position"].max()),
            "position_excess_between_samples": float(between.max(initial=0.0)),
            "velocity_excess": float(viol["velocity"].max()),
            "input_excess": float(viol["input"].max()),
            "infeasible_steps": int(self.infeasible_steps()["count"]),
        }

    def summary(self) -> dict:
        """Headline numbers of the run (JSON-serialisable).

        Returns
        -------
        dict
        """
        viol = self.violations()
        steps = self.steps_completed
        if self.record == "summary":
            wall = float(self.metadata.get("wall_time_s") or 0.0)
            step_mean = wall / steps if steps else 0.0
            qp_mean = qp_max = step_mean / self.n_agents
            max_abs = self._acc("max_abs_x1")
            horizon = steps * self.dt
        else:
            qp = self.qp_time[self.qp_time > 0] if self.qp_time.size else self.qp_time
            step_mean = float(self.step_time.mean()) if self.step_time.size else 0.0
            qp_mean = float(qp.mean()) if qp.size else 0.0
            qp_max = float(qp.max()) if qp.size else 0.0
            max_abs = self._acc("max_abs_x1") if not self.complete else np.abs(self.x1).max(
                axis=0)
            horizon = float(self.t[-1]) if self.complete else steps * self.dt
        return {
            "scenario": self.metadata.get("scenario", {}).get("name"),
            "controller": self.controller, "solver": self.solver,
            "steps": int(steps), "T": float(horizon),
            "max_abs_x1": np.asarray(max_abs).tolist(),
            "violations": {k: v.tolist() for k, v in viol.items()},
            "max_violation": {k: float(v.max()) for k, v in viol.items()},
            "infeasible": self.infeasible_steps(),
            "tracking_rms_second_half": self.tracking_rms(),
            "reachable_tracking_rms_second_half": self.tracking_rms(relative_to="reachable"),
            "input_total_variation": self.input_total_variation().tolist(),
            "input_reversals": self.input_reversals().tolist(),
            "step_time_mean_s": step_mean,
            "qp_time_mean_s": qp_mean,
            "qp_time_max_s": qp_max,
            "wall_time_s": self.metadata.get("wall_time_s"),
        }

    # ----------------------------------------------------------------- persistence
    def save(self, path) -> Path:
        """Write the result to one self-describing ``.npz`` file, atomically.

        The file is a zip archive: ``safecbf.json`` (the format, its version, the checksum,
        the name, dtype and shape of every array, how the run was made, its metadata and
        summary) and one ``.npy`` member per array. The checksum is the sha256 of, for each
        array in name order, ``name``, ``dtype.str``, ``shape`` and the array's bytes (see
        :func:`arrays_checksum`). The file is written under a temporary name in the same
        directory and renamed into place, so a save that fails (a full disk, Ctrl-C) leaves
        the previous file, if any, as it was.

        Parameters
        ----------
        path : str or Path
            Target file. ``"x"`` and ``"x.npz"`` both write ``x.npz``; any other suffix gets
            ``.npz`` appended, except ``.json``, which is refused (the metadata lives inside
            the ``.npz``). Missing parent directories are created.

        Returns
        -------
        Path
            The ``.npz`` written.

        Raises
        ------
        ResultFileError
            If the target is a directory, an existing file that is not a safecbf result (it
            is never overwritten), cannot be written, or the metadata holds something JSON
            cannot store (checked before anything is written).
        """
        path = result_path(path)
        _check_replaceable(path)
        arrays = self._file_arrays()
        header = self._header(arrays, path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ResultFileError(f"cannot write {path}: {exc.strerror or exc} "
                                  f"({exc.filename or path.parent})", path) from exc
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as f:
                with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED,
                                     compresslevel=COMPRESS_LEVEL, allowZip64=True) as zf:
                    zf.writestr(HEADER, header)
                    for name, arr in arrays.items():
                        _write_array(zf, f"{name}.npy", arr)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if isinstance(exc, OSError):
                raise ResultFileError(
                    f"cannot write {path}: {exc.strerror or exc}; "
                    f"{'the previous file is unchanged' if path.exists() else 'nothing written'}",
                    path) from exc
            raise
        _fsync_directory(path.parent)
        return path

    def _file_arrays(self) -> dict:
        """Return the arrays a file holds: those stored (never recomputed ones), metrics."""
        arrays = {}
        derived = self.__dict__.get("_derived_names", set())
        for k in self._ARRAYS:
            value = None if k in derived else self.stored(k)
            if value is None and self.record == "full" and k in self._TRAJECTORY:
                value = getattr(self, k)  # every array of a full record is kept
            if value is not None and not (k == "qp_time" and self.solver != "clarabel"
                                          and self.record != "full"):
                arrays[k] = np.ascontiguousarray(value)
        if self.accumulators is not None:
            for k, value in self.accumulators.items():
                arrays[f"metrics_{k}"] = np.ascontiguousarray(value)
        return arrays

    def _header(self, arrays: dict, path: Path) -> str:
        header = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "record": self.record, "record_every": int(self.record_every),
            "checksum": arrays_checksum(arrays),
            "arrays": {k: {"dtype": a.dtype.str, "shape": list(a.shape)}
                       for k, a in arrays.items()},
            "controller": self.controller, "solver": self.solver,
            "on_infeasible": self.on_infeasible, "row_names": list(self.row_names),
            "metadata": self.metadata, "summary": self.summary(),
        }
        try:
            return json.dumps(header, indent=1, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise ResultFileError(
                f"cannot save {path}: the result's metadata holds data JSON cannot store "
                f"({exc}); keep only str, numbers, bools, None, lists and dicts in metadata "
                "(nothing was written)", path) from None

    @classmethod
    def load(cls, path) -> SimulationResult:
        """Read a result written by :meth:`save`.

        Parameters
        ----------
        path : str or Path
            The file, with or without its ``.npz`` suffix.

        Returns
        -------
        SimulationResult

        Raises
        ------
        ResultFileError
            Naming the file and what is wrong: not found, a directory, not a safecbf result
            (a text file, a foreign ``.npz``), truncated or corrupted (a bad zip, a bad
            CRC), written by a newer safecbf (format version above
            :data:`FORMAT_VERSION`), missing arrays or keys, or arrays whose checksum does
            not match the one recorded at save time.
        """
        path = _find_result(path)
        try:
            zf = zipfile.ZipFile(path)
        except zipfile.BadZipFile:
            with open(path, "rb") as f:
                start = f.read(4)
            if start.startswith(b"PK"):
                raise ResultFileError(f"{path} is truncated or corrupted: its zip archive "
                                      "cannot be opened", path) from None
            raise ResultFileError(f"{path} is not a safecbf result: not an .npz (zip) "
                                  f"archive (it starts with {start!r})", path) from None
        except OSError as exc:
            raise ResultFileError(f"cannot read {path}: {exc.strerror or exc}", path) from exc
        with zf:
            names = set(zf.namelist())
            if HEADER not in names:
                return cls._load_legacy(path, zf, names)
            try:
                header = json.loads(zf.read(HEADER).decode("utf-8"))
            except _CORRUPT as exc:
                raise ResultFileError(f"{path} is corrupted: its {HEADER} cannot be read "
                                      f"({exc})", path) from None
            cls._check_header(path, header)
            record = header.get("record", "full")
            required = _stored_arrays(record, header["solver"])
            listed = [k for k in header["arrays"] if isinstance(k, str)]
            arrays = {}
            for name in dict.fromkeys([*required, *listed]):
                member = f"{name}.npy"
                entry = header["arrays"].get(name)
                if member not in names or not isinstance(entry, dict):
                    raise ResultFileError(f"{path} is incomplete: the array {name!r} is "
                                          "missing", path)
                arr = _read_array(path, zf, member)
                if arr.dtype.str != entry.get("dtype") or list(arr.shape) != entry.get("shape"):
                    raise ResultFileError(
                        f"{path} is inconsistent: {name} is {arr.dtype.str} {arr.shape} but the "
                        f"header says {entry.get('dtype')} {entry.get('shape')}", path)
                arrays[name] = arr
        checksum = arrays_checksum(arrays)
        if checksum != header["checksum"]:
            raise ResultFileError(
                f"{path}: checksum mismatch (the arrays hash to {checksum[:19]}..., the file "
                f"records {str(header['checksum'])[:19]}...): the arrays are not the ones "
                "saved with this metadata", path)
        acc = {k[len("metrics_"):]: arrays.pop(k) for k in list(arrays)
               if k.startswith("metrics_")}
        fields = {k: v for k, v in arrays.items() if k in cls._ARRAYS}
        return cls(**fields, controller=header["controller"], solver=header["solver"],
                   on_infeasible=header["on_infeasible"],
                   row_names=tuple(header["row_names"]), metadata=header["metadata"],
                   record=record, record_every=int(header.get("record_every", 1)),
                   accumulators=acc or None)

    @staticmethod
    def _check_header(path: Path, header) -> None:
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ResultFileError(f"{path} is not a safecbf result: its {HEADER} does not "
                                  f"declare format {FORMAT!r}", path)
        version = header.get("format_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise ResultFileError(f"{path}: format_version = {version!r} in {HEADER}, expected "
                                  "a positive integer", path)
        if version > FORMAT_VERSION:
            raise ResultFileError(
                f"{path} was written in result format version {version} by a newer safecbf; "
                f"this one reads up to version {FORMAT_VERSION}: upgrade safecbf to load it",
                path)
        missing = [k for k in HEADER_KEYS if k not in header]
        if missing:
            raise ResultFileError(f"{path} is incomplete: {HEADER} lacks {missing}", path)
        if not isinstance(header["arrays"], dict):
            raise ResultFileError(f"{path}: 'arrays' in {HEADER} is not a mapping", path)

    @classmethod
    def _load_legacy(cls, path: Path, zf: zipfile.ZipFile, names: set) -> SimulationResult:
        """Read the first format: arrays in the ``.npz``, metadata in a ``.json`` beside it."""
        sidecar = path.with_suffix(".json")
        wanted = {f"{k}.npy" for k in cls._ARRAYS}
        if not wanted <= names or not sidecar.is_file():
            shown = ", ".join(sorted(names)[:6]) + (", ..." if len(names) > 6 else "")
            raise ResultFileError(f"{path} is not a safecbf result: a zip archive without "
                                  f"{HEADER} (it holds {shown or 'nothing'})", path)
        try:
            meta = json.loads(sidecar.read_text())
            fields = {k: meta[k] for k in ("controller", "solver", "on_infeasible",
                                           "row_names", "metadata")}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ResultFileError(f"{path}: its metadata file {sidecar} (first format) cannot "
                                  f"be read: {type(exc).__name__}: {exc}", path) from None
        arrays = {k: _read_array(path, zf, f"{k}.npy") for k in cls._ARRAYS}
        warnings.warn(f"{path} is in safecbf's first result format (metadata in {sidecar.name}, "
                      "no checksum); save it again to get one self-checking file",
                      stacklevel=3)
        fields["row_names"] = tuple(fields["row_names"])
        return cls(**arrays, **fields)


#: The ``format`` a result file's header declares, and the newest version this code reads.
FORMAT = "safecbf.SimulationResult"
FORMAT_VERSION = 2
#: The archive member that holds the header (JSON).
HEADER = "safecbf.json"
HEADER_KEYS = ("checksum", "arrays", "controller", "solver", "on_infeasible", "row_names",
               "metadata")
#: zlib level of the archive members: 1 is several times faster than 6 on these arrays and
#: compresses them almost as well.
COMPRESS_LEVEL = 1
_CORRUPT = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, UnicodeDecodeError,
            OSError, KeyError)


def _stored_arrays(record: str, solver: str) -> tuple:
    """Names of the result arrays a file of this record mode must hold."""
    bounds = ("p", "v", "q", "gamma")
    if record == "summary":
        return bounds
    states = ("t", "x1", "x2", "leader", "leader_velocity", "w", "delta", "status",
              "step_time")
    if record == "states":
        return states + bounds + (("qp_time",) if solver == "clarabel" else ())
    return SimulationResult._ARRAYS


def _scenario_from_dict(d: dict) -> Scenario:
    """Rebuild the scenario of a result's metadata (its leader's values are kept)."""
    import scipy.sparse as sp

    n = int(d["n_agents"])
    edges = np.asarray(d["edges"], dtype=float).reshape(-1, 3)
    i, j = edges[:, 0].astype(int), edges[:, 1].astype(int)
    adj = sp.coo_array((np.concatenate([edges[:, 2], edges[:, 2]]),
                        (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)).tocsr()
    # the leader and a disturbance are recorded by their repr only; neither is needed to
    # recompute the rows from recorded states
    skip = {"name", "n_agents", "edges", "leader", "provenance", "disturbance"}
    fields = {k: (tuple(v) if k == "rho" else v) for k, v in d.items() if k not in skip}
    fields.update(x1_0=0.0, x2_0=0.0)  # validated against the bounds; never used here
    return Scenario(adjacency=adj, leader=_StillLeader(), name=d.get("name", "custom"),
                    **fields)


class _StillLeader:
    """A leader at rest at 0 (rebuilding a scenario whose leader values were recorded)."""

    def __call__(self, t):
        z = np.zeros(np.shape(t))
        return (z, z) if np.ndim(t) else (0.0, 0.0)


def _kernel_constants(sc: Scenario) -> dict:
    """Return the compiled run's constant inputs (fresh, writable arrays)."""
    from .control import _canonical_laplacian

    L = _canonical_laplacian(sc)
    rho1, rho2, rho3, rho4 = sc.rho
    const = dict(p=sc.p, v=sc.v, w_max=sc.w_max, alpha=sc.alpha, f_hat=sc.f_hat,
                 gamma=sc.gamma, k1=sc.k1, k2=sc.k2, eps=sc.eps, lam=sc.lam, rho1=rho1,
                 rho2=rho2, rho3=rho3, rho4=rho4, slack_weight=sc.slack_weight, beta=sc.beta,
                 dt=sc.dt)
    from .kernels import PER_AGENT, SCALARS

    per_agent = np.ascontiguousarray(np.broadcast_arrays(
        *(np.asarray(const[k], dtype=float) for k in PER_AGENT), np.empty(sc.n_agents))[:-1])
    return {
        # unsigned offsets and columns: the compiled loop then indexes with them directly,
        # without the code a signed index needs in case it counts from the end (the same
        # sums; fig3 4 % faster, median of alternated runs in one process)
        "csr": (np.array(L.indptr, dtype=np.uint64), np.array(L.indices, dtype=np.uint64),
                np.array(L.data, dtype=float)),
        "a0": np.array(sc.leader_weights, dtype=float), "per_agent": per_agent,
        "scalars": np.array([const[k] for k in SCALARS], dtype=float),
    }


def arrays_checksum(arrays: dict) -> str:
    """Return the checksum a result file records: sha256 over its arrays, in name order.

    Parameters
    ----------
    arrays : dict of str to ndarray
        Name -> array.

    Returns
    -------
    str
        ``"sha256:"`` and the hex digest of, for each array, its name, ``dtype.str``, shape
        and C-order bytes.
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{arr.dtype.str}\0{arr.shape}\0".encode())
        h.update(memoryview(arr).cast("B") if arr.size else b"")
    return "sha256:" + h.hexdigest()


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} {obj!r:.60}")


def _write_array(zf: zipfile.ZipFile, member: str, arr: np.ndarray) -> None:
    """Write one array as an ``.npy`` member (the writer a failing-save test replaces)."""
    with zf.open(member, "w", force_zip64=True) as f:
        np.lib.format.write_array(f, arr, allow_pickle=False)


def _read_array(path: Path, zf: zipfile.ZipFile, member: str) -> np.ndarray:
    try:
        with zf.open(member) as f:
            return np.lib.format.read_array(f, allow_pickle=False)
    except _CORRUPT as exc:
        raise ResultFileError(f"{path} is truncated or corrupted: member {member} cannot be "
                              f"read ({type(exc).__name__}: {exc})", path) from None


def _fsync_directory(directory: Path) -> None:
    """Make a rename durable (best effort: not every system can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def result_path(path) -> Path:
    """Return the file :meth:`SimulationResult.save` writes for ``path``.

    Parameters
    ----------
    path : str or Path
        ``"x"``, ``"x.npz"`` (both give ``x.npz``) or another suffix (``.npz`` appended).

    Returns
    -------
    Path

    Raises
    ------
    ResultFileError
        If ``path`` is not a str or Path, names no file, or ends in ``.json``.
    """
    if not isinstance(path, str | os.PathLike):
        raise ResultFileError(f"path = {path!r}, expected a file name (str or Path)", path)
    p = Path(path)
    if p.name in ("", ".", ".."):
        raise ResultFileError(f"{str(path)!r} names no file, expected a file name such as "
                              "run.npz", path)
    if p.suffix.lower() == ".json":
        raise ResultFileError(
            f"{p}: a result is saved as one .npz file (its metadata is inside it); save to "
            f"{p.with_suffix('.npz')} or give the name without a suffix", p)
    if p.suffix.lower() != ".npz":
        p = p.with_name(p.name + ".npz")
    return p


def _find_result(path) -> Path:
    if not isinstance(path, str | os.PathLike):
        raise ResultFileError(f"path = {path!r}, expected a file name (str or Path)", path)
    p = Path(path)
    tried = [p] if p.suffix.lower() == ".npz" or not p.name else [
        p, p.with_name(p.name + ".npz")]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    if p.is_dir():
        raise ResultFileError(f"{p} is a directory, expected a result file (.npz)", p)
    raise ResultFileError(f"no result file {' or '.join(str(c) for c in tried)}: not found", p)


def is_result_file(path) -> bool:
    """Whether ``path`` is a file :meth:`SimulationResult.save` may replace.

    Parameters
    ----------
    path : str or Path
        An existing file.

    Returns
    -------
    bool
        True for a safecbf result (either format), False for anything else.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    if HEADER in names:
        return True
    legacy = {f"{k}.npy" for k in SimulationResult._ARRAYS}
    return legacy <= names and Path(path).with_suffix(".json").is_file()


def _check_replaceable(path: Path) -> None:
    if path.is_dir():
        raise ResultFileError(f"{path} is a directory; give a file name such as "
                              f"{path / 'run.npz'}", path)
    if path.exists() and not is_result_file(path):
        raise ResultFileError(
            f"{path} exists and is not a safecbf result; not overwriting it: choose another "
            "name or move that file away", path)


def check_writable(path) -> Path:
    """Check, before a run, that :meth:`SimulationResult.save` can write ``path``.

    Creates nothing but a probe file, removed at once, in the nearest existing directory.

    Parameters
    ----------
    path : str or Path
        Where the result will be saved (as for :meth:`SimulationResult.save`).

    Returns
    -------
    Path
        The ``.npz`` file that will be written.

    Raises
    ------
    ResultFileError
        If the name is refused, names a directory or a file that is not a safecbf result,
        or no file can be created there.
    """
    p = result_path(path)
    _check_replaceable(p)
    ancestor = p.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ResultFileError(f"cannot write {p}: {ancestor} is not a directory", p)
    probe = ancestor / f".safecbf-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise ResultFileError(f"cannot write {p}: {exc.strerror or exc} in {ancestor}",
                              p) from None
    return p


class _Progress:
    """Progress on stderr, by time: first after :attr:`FIRST` s, then every :attr:`EVERY` s.

    In a terminal the line is rewritten in place; otherwise (``progress=True`` with stderr
    redirected) each report is a line of its own.
    """

    FIRST, EVERY = 1.0, 2.0

    def __init__(self, total: int, label: str, enabled: bool | None):
        tty = sys.stderr.isatty()
        if enabled is None:
            enabled = tty and not os.environ.get("CI") and "PYTEST_CURRENT_TEST" not in os.environ
        self.enabled, self.total, self.label, self.tty = bool(enabled) and total > 0, total, \
            label, tty
        self.shown = False
        self.start = time.perf_counter()
        self.next = self.start + self.FIRST

    def update(self, k: int) -> None:
        """Report ``k`` completed steps if the time has come (cheap otherwise)."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if now < self.next:
            return
        self.next = now + self.EVERY
        elapsed = now - self.start
        left = elapsed * (self.total - k) / k if k else float("nan")
        self._print(f"{self.label}: step {k} of {self.total} ({100 * k / self.total:.0f}%), "
                    f"{elapsed:.0f} s, about {left:.0f} s left")

    def _print(self, msg: str, final: bool = False) -> None:
        if self.tty:
            print(f"\r{msg:<78}", end="\n" if final else "", file=sys.stderr, flush=True)
        else:
            print(msg, file=sys.stderr, flush=True)
        self.shown = not final

    def close(self, completed: bool = True) -> None:
        """End the progress line: "done" after a complete run, just a newline otherwise."""
        if not (self.enabled and self.shown):
            return
        if completed:
            self._print(f"{self.label}: done in {time.perf_counter() - self.start:.1f} s",
                        final=True)
        elif self.tty:
            print(file=sys.stderr, flush=True)
        self.shown = False


def recording_bytes(n_agents: int, n_steps: int, n_rows: int, record: str = "full",
                    record_every: int = 1, solver: str = "exact") -> int:
    """Memory a simulation of ``n_steps`` steps records (and briefly needs), in bytes.

    ``"full"``: per step positions, velocities, ``w``, ``u``, ``delta``, the interval and
    per-agent times (``8 (8 + 2 R) N`` bytes with ``R`` rows, the rows included), the status,
    and the time grid, leader and step-time columns. ``"states"``: ``8 * 4 + 1 = 33`` bytes
    per agent and recorded step (positions, velocities, ``w``, ``delta``, status; Clarabel's
    QP times add 8). ``"summary"``: only the per-step columns (time grid, leader, tracking
    sums) and the per-agent accumulators. Every mode evaluates the leader on the whole grid.

    Parameters
    ----------
    n_agents, n_steps, n_rows : int
        N, the number of steps and the controller's number of rows.
    record : {"full", "states", "summary"}
        What is kept.
    record_every : int
        Keep one sample and step in this many.
    solver : str
        ``"clarabel"`` also keeps per-agent QP times with ``"states"``.

    Returns
    -------
    int
    """
    grid = 8 * 6 * (n_steps + 1)  # time grid, leader position and velocity, tracking sums
    fixed = 8 * n_agents * (len(ACC_ROWS) + 40)  # accumulators, constants, step scratch
    kept = n_steps // record_every + 1
    if record == "summary":
        return grid + fixed
    if record == "states":
        per = n_agents * (33 + (8 if solver == "clarabel" else 0)) + 8
        return grid + fixed + kept * per
    per_step = 8 * (n_agents * (8 + 2 * n_rows) + 12) + n_agents
    return grid + fixed + kept * per_step


#: The compiled run is called in chunks of about this many seconds, so that progress is
#: reported and Ctrl-C is honoured between chunks.
CHUNK_SECONDS = 0.25
#: Agent-steps of the first chunk (before the speed of this run is known).
FIRST_CHUNK_AGENT_STEPS = 200_000
#: Teams of at least this many agents use every core by default. Measured on 2 cores, rings
#: of QP2, medians of 7-15 interleaved runs each: two threads ran 0.88-1.26x as fast as one
#: at 100-500 agents (their start-up every step costs about what they save), 1.16-1.33x at
#: 1000 and 1.25-1.49x from 2000 to 10^5 agents. The result is the same bits either way.
THREAD_MIN_AGENTS = 2000
#: ... and at most one thread per this many agents (a machine of many cores gives each thread
#: a block of agents as large as that measurement's).
AGENTS_PER_THREAD = THREAD_MIN_AGENTS // 2


def _choose_threads(threads, n_agents: int) -> int:
    import numba

    available = numba.config.NUMBA_NUM_THREADS
    if threads is None:
        if n_agents < THREAD_MIN_AGENTS:
            return 1
        return max(1, min(available, n_agents // AGENTS_PER_THREAD))
    if (isinstance(threads, bool | np.bool_) or not isinstance(threads, int | np.integer)
            or threads < 1):
        raise ScenarioError(f"threads = {threads!r}, expected None (automatic) or a whole "
                            f"number >= 1", parameter="threads")
    return int(min(threads, available))


def _check_record(record, record_every) -> int:
    if not isinstance(record, str) or record not in RECORDS:
        raise ScenarioError(f"record = {record!r}, expected one of {list(RECORDS)}",
                            parameter="record")
    if (isinstance(record_every, bool | np.bool_)
            or not isinstance(record_every, int | np.integer) or record_every < 1):
        raise ScenarioError(f"record_every = {record_every!r}, expected a whole number >= 1",
                            parameter="record_every")
    return int(record_every)


def simulate(
    scenario: Scenario, controller: str, solver: str = "exact", on_infeasible: str = "midpoint",
    steps: int | None = None, progress: bool | None = None,
    clarabel_tolerances: dict | None = None, record: str = "states", record_every: int = 1,
    threads: int | None = None, compiled: bool | None = None,
) -> SimulationResult:
    """Simulate the sampled-data closed loop on ``[0, T]``.

    With ``solver="exact"`` the whole time loop runs compiled (:mod:`safecbf.kernels`),
    called once per chunk of steps (about :data:`CHUNK_SECONDS` each) so that progress is
    reported and Ctrl-C stops the run between chunks; otherwise one
    :meth:`~safecbf.control.StepController.solve` per step.

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller : {"clf", "qp1", "qp2", "qp2_sd"}
        Which QP each agent solves (or a controller registered in ``qp.CONTROLLERS``).
    solver : {"exact", "clarabel"}
        Closed-form solver (fast) or cvxpy + Clarabel (reference).
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (:class:`~safecbf.control.StepController`).
    steps : int, optional
        Simulate only the first ``steps`` sampling periods (default: all of ``[0, T]``).
    progress : bool, optional
        Print progress on stderr (first after a second, then every two seconds); default:
        on in a terminal, off under CI and pytest.
    clarabel_tolerances : dict, optional
        Clarabel settings for ``solver="clarabel"``.
    record : {"states", "full", "summary"}
        What to keep (see :class:`SimulationResult`): the states and inputs, from which
        everything else is recomputed on demand (default); every array; or only the
        metrics' accumulators.
    record_every : int
        Keep every k-th sample and step (the metrics still see every step).
    threads : int, optional
        Threads over the agents for the compiled run; default: every core for teams of at
        least :data:`THREAD_MIN_AGENTS` agents (at most one per :data:`AGENTS_PER_THREAD`),
        one thread below. The result is the same bits
        whatever the number.
    compiled : bool, optional
        ``None`` (default): the compiled run for ``solver="exact"``; ``False``: one
        compiled step per Python loop iteration (the step-by-step path, which the tests
        compare with the compiled run); ``True``: require the compiled run.

    Returns
    -------
    SimulationResult

    Raises
    ------
    ScenarioError
        If an argument is invalid, or the run would record more than fits in memory (the
        message gives the estimate, the memory available, the cheaper record mode and the
        number of steps that fit).
    InfeasibleStepError, SolverFailureError
        With ``on_infeasible="raise"``.
    BaseException
        Whatever stops the run midway (these errors, a user controller's own error,
        ``KeyboardInterrupt``, ``MemoryError``) is re-raised with the run so far attached as
        ``exc.partial_result``: a :class:`SimulationResult` of exactly the steps completed,
        whose ``metadata["stopped_by"]`` names the exception.
    """
    if progress is not None and not isinstance(progress, bool | np.bool_):
        raise ScenarioError(f"progress = {progress!r}, expected True, False or None",
                            parameter="progress")
    every = _check_record(record, record_every)
    if compiled not in (None, True, False):
        raise ScenarioError(f"compiled = {compiled!r}, expected None, True or False",
                            parameter="compiled")
    check_arguments(scenario, controller, solver, on_infeasible)
    the_plant = plant(scenario)
    use_compiled = solver == "exact" and compiled is not False and the_plant.compiled
    if compiled and solver != "exact":
        raise ScenarioError(f"compiled = True needs solver='exact', not {solver!r}",
                            parameter="compiled")
    if compiled and not the_plant.compiled:
        raise ScenarioError(
            f"compiled = True: the disturbance {scenario.disturbance!r} is not one of "
            "safecbf.disturbances' ready-made ones, so it runs step by step only; use "
            "compiled=None", parameter="compiled")
    n_threads = _choose_threads(threads, scenario.n_agents)
    sc = scenario
    n_total = sc.n_steps
    if steps is not None:
        if not (isinstance(steps, int | np.integer) and not isinstance(steps, bool | np.bool_)
                and 0 <= steps <= n_total):
            raise ScenarioError(f"steps = {steps!r}, expected an integer in [0, {n_total}] "
                                f"(T / dt = {n_total} sampling periods)", parameter="steps")
        n_total = int(steps)
    check_initial_state(scenario, controller)
    n = sc.n_agents
    n_rows = len(row_names(controller))
    _check_recording_memory(sc, n_total, n_rows, record, every, solver)

    setup_start = time.perf_counter()
    ctrl = StepController(sc, controller, solver, on_infeasible, clarabel_tolerances,
                          compile_step=not use_compiled)
    if use_compiled:
        from . import kernels

        mod = kernels.run_kernels(controller)
    else:
        mod = kernels_for_metrics(controller)
    setup_time = time.perf_counter() - setup_start  # compilation, not counted in step_time

    t_grid, lead_pos, lead_vel, used_vel = leader_samples(sc, n_total)

    keep = record != "summary"
    full = record == "full"
    m_samples = n_total // every + 1 if keep else 0
    m_steps = (n_total + every - 1) // every if keep else 0
    x1 = np.empty((m_samples, n))
    x2 = np.empty((m_samples, n))
    if keep:
        x1[0], x2[0] = sc.x1_0, sc.x2_0
    w = np.empty((m_steps, n))
    delta = np.empty((m_steps, n))
    status = np.zeros((m_steps, n), dtype=np.int8)
    step_time = np.zeros(m_steps)
    rows_shape = (m_steps, n_rows, n) if full else (0, n_rows, n)
    rows_a, rows_b = np.zeros(rows_shape), np.zeros(rows_shape)
    lower = np.empty((m_steps if full else 0, n))
    upper = np.empty((m_steps if full else 0, n))
    qp_time = np.zeros((m_steps, n)) if (solver == "clarabel" and keep) else None
    metrics = new_accumulators(n, n_total + 1)

    # Plant: acceleration = gain * w + drift, constant over each period.
    gain = the_plant.gain
    dt = sc.dt
    half_dt2 = 0.5 * dt * dt
    bar = _Progress(n_total, f"{sc.name} {controller}", progress)
    info = {"engine": "compiled" if use_compiled else "step", "threads": n_threads,
            "chunks": 0}
    sampled = [-1]  # the last sample folded into the accumulators

    def result(k_done: int, wall: float, stopped_by: BaseException | None = None):
        m = k_done
        if sampled[0] < m:  # the state the run stopped at: count it as a sample
            mod.sample_metrics(m, xa, xb, lead_pos[m], bounds[0], bounds[1], bounds[2],
                               metrics["acc"], metrics["series"])
            sampled[0] = m
        compile_s = info.get("_compile_s", 0.0)
        public = {k: v for k, v in info.items() if not k.startswith("_")}
        metadata = {"scenario": sc.to_dict(), "provenance": dict(sc.provenance),
                    "versions": versions(), "wall_time_s": wall - compile_s,
                    "setup_time_s": setup_time + compile_s,
                    "steps_completed": m, "steps_requested": n_total,
                    "complete": stopped_by is None, "record": record, "record_every": every,
                    **public}
        if stopped_by is not None:
            text = str(stopped_by)
            metadata["stopped_by"] = (type(stopped_by).__name__ + (f": {text}" if text else "")
                                      )[:500]
        ms, mw = (m // every + 1, (m + every - 1) // every) if keep else (0, 0)
        acc = {"acc": metrics["acc"].copy(), "series": metrics["series"][:, : m + 1].copy(),
               "first": metrics["first"].copy()}
        arrays = {}
        if keep:
            arrays = dict(t=t_grid[: m + 1: every].copy(), x1=x1[:ms], x2=x2[:ms],
                          leader=np.array(lead_pos[: m + 1: every]),
                          leader_velocity=np.array(lead_vel[: m + 1: every]),
                          w=w[:mw], delta=delta[:mw], status=status[:mw],
                          step_time=step_time[:mw])
            if full:
                arrays.update(rows_a=rows_a[:mw], rows_b=rows_b[:mw], lower=lower[:mw],
                              upper=upper[:mw], u=w[:mw] / sc.g)
            if qp_time is not None:
                arrays["qp_time"] = qp_time[:mw]
        return SimulationResult(
            **arrays, p=np.array(sc.p), v=np.array(sc.v), q=np.array(sc.q),
            gamma=np.array(sc.gamma), controller=controller, solver=solver,
            on_infeasible=on_infeasible, row_names=row_names(controller), metadata=metadata,
            record=record, record_every=every, accumulators=acc,
        )

    bounds = (np.array(sc.p, dtype=float), np.array(sc.v, dtype=float),
              np.array(sc.gamma, dtype=float))
    xa, xb = np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float)
    start = time.perf_counter()
    perf = time.perf_counter
    done = 0
    try:
        if use_compiled:
            done = _run_compiled(mod, sc, n_total, every, POLICIES.index(on_infeasible),
                                 n_threads, xa, xb, lead_pos, used_vel, the_plant, dt,
                                 half_dt2, x1, x2, w, delta, status, full, lower, upper, rows_a,
                                 rows_b, step_time, metrics, sampled, bar, info, controller,
                                 t_grid)
        else:
            solve = ctrl.solve
            acc, series, first = metrics["acc"], metrics["series"], metrics["first"]
            g, q = np.array(sc.g, dtype=float), np.array(sc.q, dtype=float)
            for k in range(n_total):
                mod.sample_metrics(k, xa, xb, lead_pos[k], bounds[0], bounds[1], bounds[2],
                                   acc, series)
                sampled[0] = k
                t0 = perf()
                sol = solve(t_grid[k], xa, xb, lead_pos[k], used_vel[k])
                elapsed = perf() - t0
                wk = sol.w
                accel = gain * wk + the_plant.drift(t_grid[k], xa, xb)
                x1_new, x2_new = plant_step(xa, xb, accel, dt, half_dt2)
                mod.input_metrics(k, wk, sol.status, g, q, xa, xb, x2_new, accel, bounds[0],
                                  acc, first)
                if keep and k % every == 0:
                    j = k // every
                    step_time[j] = elapsed
                    w[j], delta[j], status[j] = wk, sol.delta, sol.status
                    if full:
                        lower[j], upper[j] = sol.lower, sol.upper
                        rows_a[j], rows_b[j] = sol.qp.a, sol.qp.b
                    if qp_time is not None:
                        qp_time[j] = sol.qp_time
                if keep and (k + 1) % every == 0:
                    x1[(k + 1) // every], x2[(k + 1) // every] = x1_new, x2_new
                xa, xb = x1_new, x2_new
                done = k + 1
                bar.update(done)
    except BaseException as exc:  # anything, Ctrl-C included: keep the run so far
        bar.close(completed=False)
        if use_compiled and "_progress" in info:
            done = int(info["_progress"][0])
        try:
            partial = result(done, perf() - start, stopped_by=exc)
        except Exception:  # e.g. no memory left even for the summary copies
            partial = None
        with contextlib.suppress(AttributeError, TypeError):
            exc.partial_result = partial
        raise
    bar.close()
    return result(n_total, perf() - start)


def kernels_for_metrics(controller: str):
    """Return the generated module whose accumulators the step-by-step path calls.

    Its metric functions do not involve the controller's rows, so a controller Numba
    cannot compile (run with Clarabel) still gets them: the module is then the one of the
    paper's controller ``"clf"``.

    Parameters
    ----------
    controller : str
        Controller name.

    Returns
    -------
    module
    """
    from . import kernels

    try:
        return kernels.run_kernels(controller)
    except ScenarioError:
        return kernels.run_kernels("clf")


def leader_samples(sc: Scenario, n_total: int) -> tuple[np.ndarray, ...]:
    """Return the first ``n_total + 1`` instants, the leader's state and the velocity used.

    The velocity the followers use is the leader's where the scenario says they know it,
    else zero. The leader's speed is checked at every instant where the scenario checked
    only a sample of them.

    Parameters
    ----------
    sc : Scenario
    n_total : int
        Steps.

    Returns
    -------
    t_grid, lead_pos, lead_vel, used_vel : ndarray, shape (n_total + 1,)
        ``lead_pos`` and ``used_vel`` C-contiguous, as the compiled run takes them.
    """
    t_grid = np.arange(n_total + 1) * sc.dt  # the first n_total + 1 instants of time_grid
    lead_pos, lead_vel = sc.leader_state(t_grid)
    if sc.n_steps + 1 > LEADER_CHECK_POINTS:  # the scenario checked only a sample
        sc._check_leader_speed(t_grid, lead_vel)
    used_vel = lead_vel if sc.leader_velocity_known else np.zeros_like(t_grid)
    return t_grid, np.ascontiguousarray(lead_pos), lead_vel, np.ascontiguousarray(used_vel)


def _run_compiled(mod, sc, n_total, every, policy, n_threads, xa, xb, lead_pos, used_vel,
                  the_plant, dt, half_dt2, x1, x2, w, delta, status, full, lower, upper,
                  rows_a, rows_b, step_time, metrics, sampled, bar, info, controller,
                  t_grid) -> int:
    """Run the compiled loop chunk by chunk; return the number of steps completed."""
    import numba

    from .kernels import CSR

    n = sc.n_agents
    const = _kernel_constants(sc)
    csr = CSR(*const["csr"])
    g, q = np.array(sc.g, dtype=float), np.array(sc.q, dtype=float)
    scratch = [np.empty(n), np.empty(n), np.zeros(n, dtype=np.int8), np.empty(n),
               np.empty(n)]
    progress = np.zeros(2, dtype=np.int64)
    progress[1] = -1
    pl = the_plant
    drift_now = np.array(pl.params[0], dtype=float)  # the constant drift, or overwritten
    band = np.full(1, -1, dtype=np.int64)  # the agent whose disturbance left its band
    info["_progress"] = progress
    kernel = mod.run_parallel if n_threads > 1 else mod.run_serial
    blocks = n_threads if n_threads > 1 else 1
    previous = numba.get_num_threads()

    def call(k0, k1):
        return kernel(k0, k1, every, policy, blocks, xa, xb, lead_pos, used_vel, csr,
                      const["a0"], const["per_agent"], const["scalars"], pl.gain, pl.kind,
                      pl.params, pl.table, pl.hold, drift_now, band, g, q,
                      dt, half_dt2, x1, x2, w, delta, status, full, lower, upper, rows_a,
                      rows_b, *scratch, metrics["acc"], metrics["first"], metrics["series"],
                      progress)

    if n_threads > 1:
        numba.set_num_threads(n_threads)
    try:
        t0 = time.perf_counter()
        call(0, 0)  # compile (or load from the disk cache) before anything is timed
        info["_compile_s"] = time.perf_counter() - t0
        k = 0
        chunk = first_chunk = max(1, FIRST_CHUNK_AGENT_STEPS // n)
        while k < n_total:
            k1 = min(n_total, k + chunk)
            t0 = time.perf_counter()
            stopped = call(k, k1)
            elapsed = time.perf_counter() - t0
            sampled[0] = int(progress[1])
            info["chunks"] += 1
            reached = int(progress[0])
            if reached > k:  # spread the chunk's time over its recorded steps
                j0, j1 = (k + every - 1) // every, (reached + every - 1) // every
                step_time[j0:j1] = elapsed / (reached - k)
            if band[0] >= 0:  # a disturbance left its band at step `stopped`
                t = float(t_grid[stopped])
                pl.drift(t, xa, xb)  # raises DisturbanceError, with the value
                raise DisturbanceError(f"agent {band[0] + 1} (index {band[0]}) at t = {t:g} s: "
                                       "the disturbance left its band", agent=int(band[0]),
                                       time=t)
            if stopped < k1:  # the raise policy stopped the run at step `stopped`
                bad = np.flatnonzero(scratch[2] != 0).tolist()
                t = float(t_grid[stopped])
                raise InfeasibleStepError(
                    infeasible_message(controller, t, bad, scratch[3], scratch[4]),
                    agents=bad, time=t)
            rate = (k1 - k) / max(elapsed, 1e-6)
            chunk = int(min(max(first_chunk, rate * CHUNK_SECONDS), 8 * chunk))
            k = k1
            bar.update(k)
    finally:
        if n_threads > 1:
            numba.set_num_threads(previous)
    return n_total


def _check_recording_memory(sc, n_total, n_rows, record, every, solver) -> None:
    n = sc.n_agents
    need = recording_bytes(n, n_total, n_rows, record, every, solver)
    cheaper = ""
    if record != "summary":
        small = recording_bytes(n, n_total, n_rows, "summary", 1, solver)
        if small < MEMORY_SHARE * (available_memory() or float("inf")):
            cheaper = (f"record='summary' (metrics only) needs about {small / 1e9:.3g} GB, "
                       f"or keep fewer samples with record_every; or ")
    per_step = max(1, need // max(1, n_total + 1))
    check_memory(
        need,
        f"simulating {sc.name} (record={record!r}) with T = {sc.T:g} s at dt = {sc.dt:g} s, "
        f"{n_total:,} steps for N = {n} agents,",
        cheaper + "simulate fewer steps (steps= in Python, --steps on the command line; at "
        "most about {fit} fit), a shorter T or a larger dt",
        "T", unit_bytes=per_step,
    )


def check_initial_state(scenario: Scenario, controller: str) -> None:
    r"""Check the initial state a controller's guarantee starts from (QP1's, ``qp2_sd``'s).

    Every controller needs the initial state inside the safe set (the scenario checks that);
    QP1 also needs :math:`\dot h_r(0) + \rho_2 h_r(0) > 0`, and ``qp2_sd`` a state of the
    sampled safe set of mathematics §9.

    Parameters
    ----------
    scenario : Scenario
    controller : str

    Raises
    ------
    ScenarioError
        Naming the agent and the condition.
    """
    if controller == "qp1":
        _check_qp1_initial(scenario)
    elif controller == "qp2_sd":
        _check_sampled_initial(scenario)


def _check_sampled_initial(sc: Scenario) -> None:
    r"""``qp2_sd`` is guaranteed from the sampled safe set :math:`S_{\Delta t}` (mathematics §9)."""
    s = StepController(sc, "qp2", compile_step=False).local_info(
        np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float), 0.0, 0.0)
    bad = np.flatnonzero(~C.in_sampled_safe_set(s))
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"agent {i + 1} (index {i}): the initial state (x1, x2) = ({sc.x1_0[i]:g}, "
            f"{sc.x2_0[i]:g}) is outside the sampled safe set of qp2_sd at dt = {sc.dt:g} "
            "(|x2| <= v and both braking barriers >= 0 with p - a_max dt^2/8 and 0.999 gamma); "
            "expected a state the guarantee starts from", parameter="x1_0", agent=i)


def _check_qp1_initial(sc: Scenario) -> None:
    r"""QP1 needs :math:`\dot h_r(0) + \rho_2 h_r(0) > 0` (the exponential CBF's precondition)."""
    hdot = -2 * sc.x1_0 * sc.x2_0
    cond = hdot + sc.rho[1] * C.position_barrier(sc.x1_0, sc.p)
    bad = np.flatnonzero(cond <= 0)
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"agent {i + 1} (index {i}): hdot_r(0) + rho2*h_r(0) = {cond[i]:g}, expected > 0 "
            "for the exponential CBF of QP1", parameter="x1_0", agent=i,
        )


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
        If ``eps`` is below :data:`~safecbf.scenario.EPS_MIN` or not a number, ``dt`` is not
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
    from .control import _canonical_laplacian

    L = _canonical_laplacian(scenario)
    for k in range(n_steps):
        xi, _ = C.consensus_errors(L, scenario.leader_weights, x[k], zero, lead[k], 0.0)
        x_d2, _ = C.desired_velocity(xi, zero, scenario.k1, scenario.k2, eps)
        x[k + 1] = x[k] + dt * x_d2
    err = np.linalg.norm(x - lead[:, None], axis=1)
    return {"t": t, "x1": x, "leader": lead, "error_norm": err,
            "bound": C.theorem1_bound(scenario, eps)}
