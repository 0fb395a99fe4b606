r"""Sampled-data simulation of the multi-agent system under a QP controller.

At every sampling instant :math:`t_k = k\,\Delta t` each agent solves its QP; the input is
held over :math:`[t_k, t_{k+1})` (zero-order hold) and the true plant
:math:`m_i \ddot x_{i1} = u_i` (or the model, :math:`\ddot x_{i1} = g_i u_i + \hat f_i`, when
``true_mass`` is ``None``) is integrated exactly: with a constant input the acceleration is
constant over the period.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import constraints as C
from .control import StepController
from .errors import InfeasibleStepError, ScenarioError, SolverFailureError
from .qp import INFEASIBLE, SOLVER_FAILURE, active_rows, row_names
from .scenario import Scenario

__all__ = ["SimulationResult", "simulate", "simulate_desired_dynamics", "versions"]


def versions() -> dict:
    """Versions of Python, the platform and the packages a run depends on.

    Returns
    -------
    dict
        Name -> version string.
    """
    import importlib.metadata as md

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("safecbf", "numpy", "numba", "scipy", "cvxpy", "clarabel", "matplotlib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


@dataclass
class SimulationResult:
    """Everything one simulation recorded.

    Arrays indexed by sample have ``n + 1`` rows (states at :math:`t_0..t_n`); arrays
    indexed by step have ``n`` rows (inputs applied over :math:`[t_k, t_{k+1})`).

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
        Wall time of each control step (all agents).
    qp_time : ndarray, shape (n, N)
        Wall time per agent-QP.
    p, v, q, gamma : ndarray, shape (N,)
        Bounds used to compute barrier values and violations.
    controller, solver, on_infeasible : str
        How the run was made.
    row_names : tuple of str
        Names of the rows of ``active``.
    metadata : dict
        Scenario description, provenance, versions, wall time of the run, and
        ``setup_time_s``: building the controller (compiling the exact step or the cvxpy
        problem), which no step time includes.
    """

    t: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    leader: np.ndarray
    leader_velocity: np.ndarray
    w: np.ndarray
    u: np.ndarray
    delta: np.ndarray
    status: np.ndarray
    rows_a: np.ndarray
    rows_b: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    step_time: np.ndarray
    qp_time: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    gamma: np.ndarray
    controller: str
    solver: str
    on_infeasible: str
    row_names: tuple
    metadata: dict = field(default_factory=dict)

    _ARRAYS = ("t", "x1", "x2", "leader", "leader_velocity", "w", "u", "delta", "status",
               "rows_a", "rows_b", "lower", "upper", "step_time", "qp_time", "p", "v", "q", "gamma")

    # ----------------------------------------------------------------- derived quantities
    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return self.x1.shape[1]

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
        reachable = np.clip(self.leader[:, None], -self.p, self.p)
        return self.x1 - reachable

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
        def excess(x, bound):
            if x.shape[0] == 0:
                return np.zeros(bound.shape)
            over = np.max(np.abs(x) - bound, axis=0)
            return np.where(over > rtol * bound, over, 0.0)

        return {"position": excess(self.x1, self.p), "velocity": excess(self.x2, self.v),
                "input": excess(self.u, self.q)}

    def infeasible_steps(self) -> dict:
        """Count and first occurrence of steps without a QP solution.

        Returns
        -------
        dict
            ``count`` (agent-steps), ``per_agent`` (list), ``first_time`` (s or None),
            ``first_agents`` (zero-based indices at the first time), ``solver_failures``.
        """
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
        """
        errors = {"leader": "tracking_error", "reachable": "reachable_tracking_error"}
        if relative_to not in errors:
            raise ScenarioError(f"relative_to = {relative_to!r}, expected one of "
                                f"{sorted(errors)}", parameter="relative_to")
        after = self.t[-1] / 2 if after is None else after
        err = getattr(self, errors[relative_to])[self.t >= after]
        return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")

    def input_total_variation(self) -> np.ndarray:
        r"""Total variation :math:`\sum_k |u_{k+1} - u_k|` of each agent's input, shape (N,).

        Returns
        -------
        ndarray
        """
        return np.abs(np.diff(self.u, axis=0)).sum(axis=0)

    def input_reversals(self, atol: float = 1e-9) -> np.ndarray:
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
        """
        du = np.diff(self.u, axis=0)
        counts = []
        for column in du.T:  # post-processing, once per agent
            signs = np.sign(column[np.abs(column) > atol])
            counts.append(int(np.count_nonzero(signs[1:] != signs[:-1])))
        return np.array(counts, dtype=int)

    def summary(self) -> dict:
        """Headline numbers of the run (JSON-serialisable).

        Returns
        -------
        dict
        """
        viol = self.violations()
        qp = self.qp_time[self.qp_time > 0] if self.qp_time.size else self.qp_time
        return {
            "scenario": self.metadata.get("scenario", {}).get("name"),
            "controller": self.controller, "solver": self.solver,
            "steps": int(self.w.shape[0]), "T": float(self.t[-1]),
            "max_abs_x1": np.abs(self.x1).max(axis=0).tolist(),
            "violations": {k: v.tolist() for k, v in viol.items()},
            "max_violation": {k: float(v.max()) for k, v in viol.items()},
            "infeasible": self.infeasible_steps(),
            "tracking_rms_second_half": self.tracking_rms(),
            "reachable_tracking_rms_second_half": self.tracking_rms(relative_to="reachable"),
            "input_total_variation": self.input_total_variation().tolist(),
            "input_reversals": self.input_reversals().tolist(),
            "step_time_mean_s": float(self.step_time.mean()) if self.step_time.size else 0.0,
            "qp_time_mean_s": float(qp.mean()) if qp.size else 0.0,
            "qp_time_max_s": float(qp.max()) if qp.size else 0.0,
            "wall_time_s": self.metadata.get("wall_time_s"),
        }

    # ----------------------------------------------------------------- persistence
    def save(self, path) -> Path:
        """Write the arrays to ``path`` (``.npz``) and the metadata beside it (``.json``).

        Parameters
        ----------
        path : str or Path
            Target file; ``.npz`` is appended when missing.

        Returns
        -------
        Path
            The ``.npz`` written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **{k: getattr(self, k) for k in self._ARRAYS})
        meta = {"controller": self.controller, "solver": self.solver,
                "on_infeasible": self.on_infeasible, "row_names": list(self.row_names),
                "metadata": self.metadata, "summary": self.summary()}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1))
        return path

    @classmethod
    def load(cls, path) -> SimulationResult:
        """Read a result written by :meth:`save`.

        Parameters
        ----------
        path : str or Path
            The ``.npz`` file (its ``.json`` must lie beside it).

        Returns
        -------
        SimulationResult
        """
        path = Path(path)
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path) as data:
            arrays = {k: data[k] for k in cls._ARRAYS}
        return cls(**arrays, controller=meta["controller"], solver=meta["solver"],
                   on_infeasible=meta["on_infeasible"], row_names=tuple(meta["row_names"]),
                   metadata=meta["metadata"])


class _Progress:
    """A one-line progress report on stderr, every 10 %, when enabled."""

    def __init__(self, total: int, label: str, enabled: bool | None):
        if enabled is None:
            enabled = (sys.stderr.isatty() and not os.environ.get("CI")
                       and "PYTEST_CURRENT_TEST" not in os.environ and total >= 20000)
        self.enabled, self.total, self.label = enabled, total, label
        self.next = total // 10
        self.start = time.perf_counter()

    def update(self, k: int) -> None:
        if self.enabled and k >= self.next:
            self.next += self.total // 10
            elapsed = time.perf_counter() - self.start
            print(f"\r{self.label}: {100 * k // self.total:3d}% ({elapsed:.1f} s)", end="",
                  file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(f"\r{self.label}: done in {time.perf_counter() - self.start:.1f} s",
                  file=sys.stderr)


def simulate(
    scenario: Scenario, controller: str, solver: str = "exact", on_infeasible: str = "midpoint",
    steps: int | None = None, progress: bool | None = None,
    clarabel_tolerances: dict | None = None,
) -> SimulationResult:
    """Simulate the sampled-data closed loop on ``[0, T]``.

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller : {"clf", "qp1", "qp2"}
        Which QP each agent solves.
    solver : {"exact", "clarabel"}
        Closed-form solver (fast) or cvxpy + Clarabel (reference).
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (:class:`~safecbf.control.StepController`). With
        ``"raise"`` the exception carries the run so far in ``partial_result``.
    steps : int, optional
        Simulate only the first ``steps`` sampling periods (default: all of ``[0, T]``).
    progress : bool, optional
        Print progress on stderr; default: on for long runs in a terminal, off under CI
        and pytest.
    clarabel_tolerances : dict, optional
        Clarabel settings for ``solver="clarabel"``.

    Returns
    -------
    SimulationResult
    """
    setup_start = time.perf_counter()
    ctrl = StepController(scenario, controller, solver, on_infeasible, clarabel_tolerances)
    setup_time = time.perf_counter() - setup_start  # compilation, not counted in step_time
    n_total = scenario.n_steps
    if steps is not None:
        if not (isinstance(steps, int | np.integer) and 0 <= steps <= n_total):
            raise ScenarioError(f"steps = {steps!r}, expected an integer in [0, {n_total}]",
                                parameter="steps")
        n_total = int(steps)
    if controller == "qp1":
        _check_qp1_initial(scenario)
    sc = scenario
    n = sc.n_agents
    t_grid = sc.time_grid[: n_total + 1]
    lead_pos, lead_vel = (np.broadcast_to(np.asarray(a, dtype=float), t_grid.shape)
                          for a in sc.leader(t_grid))
    used_vel = lead_vel if sc.leader_velocity_known else np.zeros_like(t_grid)
    n_rows = len(row_names(controller))

    x1 = np.empty((n_total + 1, n))
    x2 = np.empty((n_total + 1, n))
    x1[0], x2[0] = sc.x1_0, sc.x2_0
    w = np.empty((n_total, n))
    delta = np.empty((n_total, n))
    lower = np.empty((n_total, n))
    upper = np.empty((n_total, n))
    status = np.zeros((n_total, n), dtype=np.int8)
    rows_a = np.zeros((n_total, n_rows, n))
    rows_b = np.zeros((n_total, n_rows, n))
    step_time = np.zeros(n_total)
    qp_time = np.zeros((n_total, n))

    # Plant: acceleration = gain * w + drift, constant over each period.
    if sc.true_mass is None:
        gain, drift = np.ones(n), sc.f_hat
    else:
        gain, drift = 1.0 / (sc.g * sc.true_mass), np.zeros(n)
    dt = sc.dt
    half_dt2 = 0.5 * dt * dt
    bar = _Progress(n_total, f"{sc.name} {controller}", progress)

    def result(k_done: int, wall: float) -> SimulationResult:
        m = k_done
        return SimulationResult(
            t=t_grid[: m + 1].copy(), x1=x1[: m + 1], x2=x2[: m + 1],
            leader=lead_pos[: m + 1].copy(), leader_velocity=lead_vel[: m + 1].copy(),
            w=w[:m], u=w[:m] / sc.g, delta=delta[:m], status=status[:m],
            rows_a=rows_a[:m], rows_b=rows_b[:m],
            lower=lower[:m], upper=upper[:m], step_time=step_time[:m], qp_time=qp_time[:m],
            p=np.array(sc.p), v=np.array(sc.v), q=np.array(sc.q), gamma=np.array(sc.gamma),
            controller=controller, solver=solver, on_infeasible=on_infeasible,
            row_names=row_names(controller),
            metadata={"scenario": sc.to_dict(), "provenance": dict(sc.provenance),
                      "versions": versions(), "wall_time_s": wall, "setup_time_s": setup_time,
                      "steps_completed": m,
                      "steps_requested": n_total},
        )

    start = time.perf_counter()
    perf = time.perf_counter
    solve = ctrl.solve
    xa, xb = x1[0], x2[0]
    k = 0
    try:
        for k in range(n_total):
            t0 = perf()
            sol = solve(t_grid[k], xa, xb, lead_pos[k], used_vel[k])
            step_time[k] = perf() - t0
            wk = sol.w
            w[k], delta[k], status[k] = wk, sol.delta, sol.status
            lower[k], upper[k], qp_time[k] = sol.lower, sol.upper, sol.qp_time
            rows_a[k], rows_b[k] = sol.qp.a, sol.qp.b
            acc = gain * wk + drift
            xa = x1[k + 1] = xa + xb * dt + acc * half_dt2
            xb = x2[k + 1] = xb + acc * dt
            bar.update(k)
    except (InfeasibleStepError, SolverFailureError) as exc:
        bar.close()
        exc.partial_result = result(k, perf() - start)
        raise
    bar.close()
    return result(n_total, perf() - start)


def _check_qp1_initial(sc: Scenario) -> None:
    r"""QP1 needs :math:`\dot h_r(0) + \rho_2 h_r(0) > 0` (spec §4)."""
    hdot = -2 * sc.x1_0 * sc.x2_0
    cond = hdot + sc.rho[1] * C.position_barrier(sc.x1_0, sc.p)
    bad = np.flatnonzero(cond <= 0)
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"agent {i + 1} (index {i}): hdot_r(0) + rho2*h_r(0) = {cond[i]:g}, expected > 0 "
            "for the exponential CBF of QP1 (spec §4)", parameter="x1_0", agent=i,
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
    """
    eps = scenario.eps if eps is None else float(eps)
    dt = scenario.dt if dt is None else float(dt)
    if not (eps > 0 and 0 < dt <= scenario.T):
        raise ScenarioError(f"eps = {eps:g}, dt = {dt:g}; expected eps > 0 and 0 < dt <= T",
                            parameter="eps" if eps <= 0 else "dt")
    n_steps = int(np.floor(scenario.T / dt + 1e-9))
    t = np.arange(n_steps + 1) * dt
    lead, _ = scenario.leader(t)
    lead = np.broadcast_to(np.asarray(lead, dtype=float), t.shape)
    x = np.empty((n_steps + 1, scenario.n_agents))
    x[0] = scenario.x1_0
    zero = np.zeros(scenario.n_agents)
    dense_L = scenario.laplacian.toarray()
    for k in range(n_steps):
        xi, _ = C.consensus_errors(dense_L, scenario.leader_weights, x[k], zero, lead[k], 0.0)
        x_d2, _ = C.desired_velocity(xi, zero, scenario.k1, scenario.k2, eps)
        x[k + 1] = x[k] + dt * x_d2
    err = np.linalg.norm(x - lead[:, None], axis=1)
    return {"t": t, "x1": x, "leader": lead, "error_norm": err,
            "bound": C.theorem1_bound(scenario, eps)}
