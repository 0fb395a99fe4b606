r"""The result of a run: its arrays, the metrics read from them, and what can be recomputed.

:class:`SimulationResult` stores what :func:`~safecbf.run.driver.simulate` recorded (states,
inputs, statuses; with ``record="full"`` the rows and intervals too) and answers the
questions the paper's claims ask of a run: :meth:`~SimulationResult.violations`,
:meth:`~SimulationResult.infeasible_steps`, :meth:`~SimulationResult.tracking_rms`,
:meth:`~SimulationResult.safety_margins` and :meth:`~SimulationResult.summary`. Its file
format lives in :mod:`safecbf.run.result_file`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..control.problem import INFEASIBLE, SOLVER_FAILURE, active_rows
from ..control.step import StepController
from ..errors import ScenarioError
from ..model import constraints as C
from ..model.scenario import Scenario
from . import result_file
from .compiled import CSR, kernel_constants, run_kernels
from .metrics import ACC_ROWS, REVERSAL_ATOL, reachable_position

__all__ = ["RECORDS", "SimulationResult", "recording_bytes"]



RECORDS = result_file.RECORDS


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
    one step at a time, use :func:`safecbf.control.step.time_qps`.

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

    _ARRAYS = result_file.ARRAYS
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
            args = kernel_constants(sc)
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

    def bound_use(self) -> dict:
        r"""Return how close the run came to each bound, as a fraction of it.

        The largest :math:`|x_{i1}|/p_i`, :math:`|x_{i2}|/v_i` and :math:`|u_i|/q_i` over every
        agent and sample (the input over every step), from the accumulators, so in
        every record mode. 1 means a bound was reached; above 1 it was exceeded (by
        :meth:`violations`' excess).

        Returns
        -------
        dict
            ``"position"``, ``"velocity"``, ``"input"`` -> float.
        """
        return {name: float(np.max(1.0 + self._acc(row) / bound))
                for name, row, bound in (("position", "position_excess", self.p),
                                         ("velocity", "velocity_excess", self.v),
                                         ("input", "input_excess", self.q))}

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
        """Return the margins of :func:`safecbf.study.analysis.safety_margins`, from accumulators.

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
    def save(self, path, overwrite: bool = False) -> Path:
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
        overwrite : bool
            Replace an existing file even if it is not a safecbf result (by default such a
            file is never replaced; a result is).

        Returns
        -------
        Path
            The ``.npz`` written.

        Raises
        ------
        ResultFileError
            If the target is a directory, an existing file that is not a safecbf result
            (never overwritten unless ``overwrite``), cannot be written, or the metadata
            holds something JSON cannot store (checked before anything is written).
        """
        return result_file.save(self, path, overwrite)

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
        return result_file.load(cls, path)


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
