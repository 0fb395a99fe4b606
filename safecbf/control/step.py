"""One control step for the team: local information -> every agent's QP -> inputs, with a policy.

:class:`StepController` computes each agent's local information from the graph, builds its QP
(:func:`~safecbf.control.problem.build_qp`) and solves it with the solver chosen
(:data:`SOLVERS`); :func:`solve_step` does one step from a scenario and a state.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Mapping
from functools import lru_cache

import numpy as np

from ..errors import InfeasibleStepError, ScenarioError, SolverFailureError
from ..model import constraints as C
from ..model.scenario import Scenario, _real_array, _real_scalar
from . import compiled
from .clarabel import ClarabelQP
from .exact import interval
from .policies import POLICIES, fallback_input, implied_slack, infeasible_message
from .problem import (
    OPTIMAL,
    SOLVER_FAILURE,
    QPData,
    QPSolution,
    build_qp,
)
from .rows import check_controller, row_names

__all__ = [
    "CLARABEL_TOLERANCES", "SOLVERS", "StepController", "canonical_laplacian", "check_arguments",
    "check_clarabel_tolerances", "clarabel_setting_names", "solve_step", "time_qps",
]

SOLVERS = ("exact", "clarabel")

#: Clarabel tolerances used by default: tighter than its defaults, so that the reference
#: agrees with the exact solver to 1e-6 and better.
CLARABEL_TOLERANCES = {
    "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
    "tol_infeas_abs": 1e-10, "tol_infeas_rel": 1e-10, "tol_ktratio": 1e-8,
}


def canonical_laplacian(sc):
    """Return the scenario's Laplacian with sorted indices, no duplicates, no stored zeros."""
    import scipy.sparse as sp

    L = sp.csr_array(sc.laplacian, copy=True)
    L.sum_duplicates()
    L.eliminate_zeros()
    L.sort_indices()
    return L


def _choice(name: str, value, choices) -> None:
    if not isinstance(value, str):
        hint = " (one name, not a list)" if isinstance(value, list | tuple) else ""
        raise ScenarioError(f"{name} = {value!r}, expected one of {list(choices)}{hint}",
                            parameter=name)
    if value not in choices:
        raise ScenarioError(f"{name} = {value!r}, expected one of {list(choices)}",
                            parameter=name)


def check_arguments(scenario, controller, solver: str, on_infeasible: str) -> None:
    """Check the arguments of :func:`solve_step`, :func:`~safecbf.simulate`, StepController.

    Parameters
    ----------
    scenario : Scenario
        Must be a :class:`~safecbf.Scenario`.
    controller, solver, on_infeasible : str
        Must name a registered controller, one of :data:`SOLVERS`, one of :data:`POLICIES`.

    Raises
    ------
    ScenarioError
        Naming the first argument that is wrong and the value.
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario is {type(scenario).__name__} ({_short(scenario)}), "
                            "expected a Scenario (for example "
                            "safecbf.model.scenarios.paper('fig3'))",
                            parameter="scenario")
    from .rows import CONTROLLERS

    _choice("controller", controller, sorted(CONTROLLERS))
    _choice("solver", solver, SOLVERS)
    _choice("on_infeasible", on_infeasible, POLICIES)


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def clarabel_setting_names() -> list[str]:
    """Names of Clarabel's settings (the attributes of ``clarabel.DefaultSettings()``).

    Returns
    -------
    list of str
    """
    import clarabel

    settings = clarabel.DefaultSettings()
    return sorted(a for a in dir(settings)
                  if not a.startswith("_") and not callable(getattr(settings, a)))


def check_clarabel_tolerances(tolerances) -> dict:
    """Check Clarabel settings: known names, values Clarabel accepts.

    Parameters
    ----------
    tolerances : mapping or None
        Setting name -> value.

    Returns
    -------
    dict
        A copy (empty for None).

    Raises
    ------
    ScenarioError
        If ``tolerances`` is not a mapping, names an unknown setting (the message lists the
        valid names) or gives a value Clarabel refuses.
    """
    if tolerances is None:
        return {}
    if not isinstance(tolerances, Mapping):
        raise ScenarioError(f"clarabel_tolerances = {_short(tolerances)}, expected a dict of "
                            "Clarabel settings such as {'tol_gap_abs': 1e-10}",
                            parameter="clarabel_tolerances")
    import clarabel

    names = clarabel_setting_names()
    settings = clarabel.DefaultSettings()
    for key, value in tolerances.items():
        if key not in names:
            raise ScenarioError(
                f"clarabel_tolerances[{key!r}]: not a Clarabel setting; valid names are "
                f"{', '.join(names)}", parameter="clarabel_tolerances")
        try:
            setattr(settings, key, value)
        except Exception as exc:  # Clarabel's own type and range checks
            raise ScenarioError(
                f"clarabel_tolerances[{key!r}] = {_short(value)}: Clarabel refuses it "
                f"({type(exc).__name__}: {exc}); its default is {getattr(settings, key)!r}",
                parameter="clarabel_tolerances") from None
    return dict(tolerances)


class StepController:
    r"""A controller bound to a scenario, ready to be evaluated at any state.

    Parameters
    ----------
    scenario : Scenario
        The scenario (graph, bounds, gains).
    controller : {"clf", "qp1", "qp2", "qp2_sd"}
        Which QP.
    solver : {"exact", "clarabel"}
        Closed-form solver or the cvxpy + Clarabel reference.
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (or, for Clarabel, fails): ``"midpoint"`` applies
        the midpoint of the empty interval saturated to the input bound;
        ``"brake"`` applies full braking :math:`-q_i g_i\,\mathrm{sgn}(x_{i2})`;
        ``"raise"`` raises :class:`~safecbf.errors.InfeasibleStepError` (or
        :class:`~safecbf.errors.SolverFailureError`).
    clarabel_tolerances : dict, optional
        Clarabel settings (names of ``clarabel.DefaultSettings``) overriding
        :data:`CLARABEL_TOLERANCES`; checked for every solver, used by ``"clarabel"``.
    compile_step : bool
        Compile the exact solver's step now (default), so that no timed step includes it;
        :func:`~safecbf.simulate` passes False when the compiled run does the work.

    Raises
    ------
    ScenarioError
        If ``scenario`` is not a :class:`~safecbf.Scenario`, a name is not one of the
        choices (or not a string), or a Clarabel setting is unknown or has a value Clarabel
        refuses.
    """

    def __init__(
        self, scenario: Scenario, controller: str, solver: str = "exact",
        on_infeasible: str = "midpoint", clarabel_tolerances: dict | None = None,
        compile_step: bool = True,
    ):
        check_arguments(scenario, controller, solver, on_infeasible)
        tolerances = check_clarabel_tolerances(clarabel_tolerances)
        self.scenario = scenario
        self.controller = check_controller(controller)
        self.solver, self.on_infeasible = solver, on_infeasible
        sc = scenario
        # The sparse Laplacian for every team: scipy sums each row in stored order, as the
        # compiled run does, so both paths compute the same consensus errors, bit for bit.
        self._L = canonical_laplacian(sc)
        self._a0 = sc.leader_weights
        rho1, rho2, rho3, rho4 = sc.rho
        self._const = dict(
            p=sc.p, v=sc.v, w_max=sc.w_max, alpha=sc.alpha, f_hat=sc.f_hat, gamma=sc.gamma,
            lam=sc.lam, rho1=rho1, rho2=rho2, rho3=rho3, rho4=rho4, beta=sc.beta, dt=sc.dt,
        )
        self._per_agent = np.ascontiguousarray(
            np.broadcast_arrays(*(np.asarray(self._const[k], dtype=float)
                                  for k in compiled.PER_AGENT), np.empty(sc.n_agents))[:-1])
        scalars = dict(self._const, k1=sc.k1, k2=sc.k2, eps=sc.eps, slack_weight=sc.slack_weight)
        self._scalars = np.array([scalars[k] for k in compiled.SCALARS], dtype=float)
        self._row_names = row_names(self.controller)
        self._step = None
        if solver == "exact" and compile_step:
            self._step = compiled.step_kernel(self.controller)
        self._clarabel = None
        if solver == "clarabel":
            tol = dict(CLARABEL_TOLERANCES)
            tol.update(tolerances)
            self._clarabel = ClarabelQP(self.controller, sc.slack_weight, tol)

    @property
    def _kernel(self):
        """The compiled step (compiled on first use when the controller was built without)."""
        if self._step is None and self.solver == "exact":
            self._step = compiled.step_kernel(self.controller)
        return self._step

    def local_info(self, x1, x2, x01, x02) -> C.LocalInfo:
        """Local information of every agent at state ``(x1, x2)``.

        Parameters
        ----------
        x1, x2 : ndarray, shape (N,)
            Follower positions and velocities.
        x01, x02 : float
            Leader position and the leader velocity used by the followers.

        Returns
        -------
        LocalInfo
        """
        sc = self.scenario
        xi, xi_dot = C.consensus_errors(self._L, self._a0, x1, x2, x01, x02)
        x_d2, xdot_d2 = C.desired_velocity(xi, xi_dot, sc.k1, sc.k2, sc.eps)
        return C.LocalInfo(x1=x1, x2=x2, x_d2=x_d2, xdot_d2=xdot_d2, **self._const)

    def solve(self, t: float, x1, x2, x01: float, x02: float) -> QPSolution:
        """Solve every agent's QP and apply the infeasibility policy.

        Parameters
        ----------
        t : float
            Time (used in error messages).
        x1, x2 : ndarray, shape (N,)
            Follower state.
        x01, x02 : float
            Leader position and the leader velocity the followers use.

        Returns
        -------
        QPSolution

        Raises
        ------
        InfeasibleStepError
            With ``on_infeasible="raise"``, when an agent's QP has no solution.
        SolverFailureError
            With ``on_infeasible="raise"``, when Clarabel fails for an agent.
        """
        start = time.perf_counter()
        if self._clarabel is None:
            qp, w, delta, status, lower, upper = self._exact(x1, x2, x01, x02)
            qp_time = np.full(w.shape, (time.perf_counter() - start) / w.shape[0])
        else:
            qp = self._build(x1, x2, x01, x02)
            w, delta, status, texts, qp_time = self._clarabel.solve(qp)
            lower, upper, _ = interval(qp)
        if status.any():
            w, delta = self._fallback(t, qp, w, delta, status, lower, upper, x2,
                                      texts if self._clarabel is not None else None)
        return QPSolution(w=w, delta=delta, status=status, lower=lower, upper=upper, qp=qp,
                          qp_time=qp_time)

    def _exact(self, x1, x2, x01, x02):
        x1, x2 = np.ascontiguousarray(x1, dtype=float), np.ascontiguousarray(x2, dtype=float)
        xi, xi_dot = C.consensus_errors(self._L, self._a0, x1, x2, x01, x02)
        clf_a, clf_b, a, b, w, delta, status, lower, upper = self._kernel(
            xi, xi_dot, x1, x2, self._per_agent, self._scalars)
        qp = QPData(clf_a=clf_a, clf_b=clf_b, a=a, b=b,
                    slack_weight=self.scenario.slack_weight, row_names=self._row_names)
        return qp, w, delta, status, lower, upper

    def _build(self, x1, x2, x01, x02) -> QPData:
        return build_qp(self.controller, self.local_info(x1, x2, x01, x02),
                        self.scenario.slack_weight)

    def qp_data(self, x1, x2, x01: float, x02: float):
        """Every agent's QP rows and interval at a state, computed as :meth:`solve` does.

        Parameters
        ----------
        x1, x2 : ndarray, shape (N,)
            Follower state.
        x01, x02 : float
            Leader position and the leader velocity the followers use.

        Returns
        -------
        qp : QPData
        lower, upper : ndarray, shape (N,)
            The interval of ``w`` the rows allow.
        """
        if self._clarabel is None:
            qp, _, _, _, lower, upper = self._exact(x1, x2, x01, x02)
            return qp, lower, upper
        qp = self._build(x1, x2, x01, x02)
        lower, upper, _ = interval(qp)
        return qp, lower, upper

    def _fallback(self, t, qp, w, delta, status, lower, upper, x2, texts):
        bad = status != OPTIMAL
        agents = np.flatnonzero(bad).tolist()
        if self.on_infeasible == "raise":
            failed = np.flatnonzero(status == SOLVER_FAILURE).tolist()
            if failed:
                raise SolverFailureError(
                    f"t = {t:g} s: Clarabel failed for agent(s) {[i + 1 for i in failed]} "
                    f"(indices {failed}), status {[texts[i] for i in failed]}",
                    agents=failed, statuses=[texts[i] for i in failed], time=t,
                )
            raise InfeasibleStepError(
                infeasible_message(self.controller, t, agents, lower, upper),
                agents=agents, time=t,
            )
        fallback = fallback_input(POLICIES.index(self.on_infeasible), lower, upper, x2,
                                  self.scenario.w_max)
        w = np.where(bad, fallback, w)
        delta = np.where(bad, implied_slack(qp.clf_a, qp.clf_b, w), delta)
        return w, delta


@lru_cache(maxsize=16)
def _cached_controller(scenario, controller, solver, on_infeasible):
    return StepController(scenario, controller, solver, on_infeasible)


def _state(name: str, value, n: int) -> np.ndarray:
    arr = _real_array(name, value)
    if arr.shape != (n,):
        raise ScenarioError(f"{name} has shape {arr.shape}, expected ({n},)", parameter=name)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(f"{name}[{i}] (agent {i + 1}) is {arr[i]}, expected a finite number",
                            parameter=name, agent=i)
    return arr


def solve_step(
    scenario: Scenario, controller: str, t: float, x1, x2, solver: str = "exact",
    on_infeasible: str = "midpoint",
) -> QPSolution:
    r"""Solve every agent's QP at time ``t`` and state ``(x1, x2)``.

    .. math::

        \min_{w_i,\delta_i}\; w_i^2 + c\,\delta_i^2 \quad\text{s.t. the rows of the
        controller}

    Parameters
    ----------
    scenario : Scenario
        The scenario; its leader gives :math:`x_{01}(t)` and, if known, :math:`x_{02}(t)`.
    controller : {"clf", "qp1", "qp2", "qp2_sd"}
        Which QP.
    t : float
        Time in seconds.
    x1, x2 : array_like, shape (N,)
        Follower positions and velocities.
    solver : {"exact", "clarabel"}
        Closed form or cvxpy + Clarabel.
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy where a QP has no solution (see :class:`StepController`).

    Returns
    -------
    QPSolution
        ``w``, ``delta``, ``status`` (and ``feasible``), active rows, interval, times.

    Raises
    ------
    ScenarioError
        If an argument is invalid: not a Scenario, an unknown (or non-string) controller,
        solver or policy, a time that is not one finite number, states of the wrong shape or
        not finite real numbers, or a leader that fails at ``t``.
    InfeasibleStepError, SolverFailureError
        With ``on_infeasible="raise"``, as for :class:`StepController`.
    """
    check_arguments(scenario, controller, solver, on_infeasible)
    ctrl = _cached_controller(scenario, controller, solver, on_infeasible)
    n = scenario.n_agents
    x1, x2 = _state("x1", x1, n), _state("x2", x2, n)
    if np.ndim(t) != 0:
        raise ScenarioError(f"t = {_short(t)}, expected one time in seconds (a number)",
                            parameter="t")
    t = _real_scalar("t", t)
    if not np.isfinite(t):
        raise ScenarioError(f"t = {t}, expected a finite time", parameter="t")
    x01, v01 = scenario.leader_state(t)
    x02 = v01 if scenario.leader_velocity_known else 0.0
    return ctrl.solve(t, x1, x2, x01, x02)



def time_qps(scenario: Scenario, controller: str, solver: str = "exact",
             steps: int | None = None, on_infeasible: str = "midpoint") -> dict:
    """Time every agent's QP of a run, step by step, with the garbage collector running.

    The compiled run of :func:`~safecbf.simulate` solves thousands of steps in one call and
    cannot time a QP; this is the honest measurement. It runs the closed loop with
    :meth:`StepController.solve`, one call per step (the zero-order hold as in the run),
    and records, for the exact solver, the step's wall time divided by N (the compiled step
    solves all agents in one call), for Clarabel the wall time of each agent's solve. The
    garbage collector is left running, as a user would; its pauses are recorded.

    Parameters
    ----------
    scenario : Scenario
        What to run.
    controller : str
        Controller name.
    solver : {"exact", "clarabel"}
        Which solver to time.
    steps : int, optional
        Number of steps (default: the whole scenario).
    on_infeasible : {"midpoint", "brake", "raise"}
        Policy (see :class:`StepController`).

    Returns
    -------
    dict
        ``qp_time`` (ndarray, shape (steps, N), seconds per agent-QP), ``step_time``
        (shape (steps,)), ``gc_pauses`` (list of (generation, seconds)) and ``setup_time_s``
        (building the controller: compiling, or loading the compiled step).

    Raises
    ------
    ScenarioError
        If an argument is invalid.
    InfeasibleStepError, SolverFailureError
        With ``on_infeasible="raise"``.
    """
    start = time.perf_counter()
    ctrl = StepController(scenario, controller, solver, on_infeasible)
    setup = time.perf_counter() - start
    sc = scenario
    n_steps = sc.n_steps if steps is None else int(steps)
    if not 0 <= n_steps <= sc.n_steps:
        raise ScenarioError(f"steps = {steps!r}, expected an integer in [0, {sc.n_steps}]",
                            parameter="steps")
    t = np.arange(n_steps + 1) * sc.dt
    lead_pos, lead_vel = sc.leader_state(t)
    used = lead_vel if sc.leader_velocity_known else np.zeros_like(t)
    from ..model.disturbances import plant

    the_plant = plant(sc)
    qp_time = np.empty((n_steps, sc.n_agents))
    step_time = np.empty(n_steps)
    pauses: list = []
    began = {}

    def on_gc(phase, info):
        if phase == "start":
            began["t"] = time.perf_counter()
        elif "t" in began:
            pauses.append((info.get("generation"), time.perf_counter() - began.pop("t")))

    x1, x2 = np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float)
    half_dt2 = 0.5 * sc.dt * sc.dt
    gc.callbacks.append(on_gc)
    try:
        for k in range(n_steps):
            t0 = time.perf_counter()
            sol = ctrl.solve(t[k], x1, x2, lead_pos[k], used[k])
            step_time[k] = time.perf_counter() - t0
            qp_time[k] = sol.qp_time
            accel = the_plant.gain * sol.w + the_plant.drift(t[k], x1, x2)
            x1, x2 = C.held_motion(x1, x2, accel, sc.dt, half_dt2)
    finally:
        gc.callbacks.remove(on_gc)
    return {"qp_time": qp_time, "step_time": step_time, "gc_pauses": pauses,
            "setup_time_s": setup}
