r"""The readable reference: one agent's QP stated as a cvxpy problem, row for row from the families.

:func:`cvxpy_problem` calls the very functions of :mod:`safecbf.model.constraints` and the
controller's rows on a cvxpy variable ``w``, so the printed problem is the paper's program
line for line (each constraint named by its equation,
:func:`~safecbf.control.rows.constraint_names`). :func:`plane_cvxpy_problem` does the same for
an agent of a team in R^m (:mod:`safecbf.control.plane_step`'s QP: the box rows of every
axis, the distance rows of :mod:`safecbf.model.distance`, the CLF row summed over the axes),
the reference the compiled plane step is held to (tests/test_plane_reference.py), and
:func:`plane_team_cvxpy_problem` one QP over the whole team from the same rows, each pair's
condition written once on both agents' inputs (the centralized comparison of issue 26).
"""

from __future__ import annotations

import numpy as np

from ..errors import ScenarioError
from ..model import constraints as C
from .rows import CONTROLLERS, constraint_names
from .step import StepController, _state, check_arguments

__all__ = ["affine_text", "cvxpy_problem", "joint_pair_row", "plane_cvxpy_problem",
           "plane_team_cvxpy_problem"]

def _num(x: float) -> str:
    return f"{x:.4g}"


def affine_text(a: float, b: float, var: str = "w") -> str:
    """Write ``a w + b`` with 4 significant digits, as one would by hand.

    Parameters
    ----------
    a, b : float
        Coefficient of ``var`` and constant.
    var : str
        The variable's name.

    Returns
    -------
    str
        For example ``"-1.6 w - 0.94"``.
    """
    scale = max(abs(a), abs(b))
    a = 0.0 if abs(a) <= 1e-12 * scale else a
    b = 0.0 if abs(b) <= 1e-12 * scale else b
    if a == 0.0:
        return _num(b)
    head = (f"-{var}" if a == -1 else var) if abs(a) == 1 else f"{_num(a)} {var}"
    if b == 0.0:
        return head
    return f"{head} {'-' if b < 0 else '+'} {_num(abs(b))}"


def _affine_coefficients(expr, w) -> tuple[float, float]:
    """Return ``(a, b)`` of an expression affine in the scalar ``w``: its values at 1 and 0."""
    saved = w.value
    try:
        w.value = 0.0
        b = float(expr.value)
        w.value = 1.0
        a = float(expr.value) - b
    finally:
        w.value = saved
    return a, b


_AGENT_PROBLEM: list = []  # the class, made once cvxpy is imported (import it lazily)


def _agent_problem_class():
    if _AGENT_PROBLEM:
        return _AGENT_PROBLEM[0]
    import cvxpy as cp

    class AgentProblem(cp.Problem):
        r"""One agent's QP as a :class:`cvxpy.Problem`, with its constraints named and printable.

        ``print(problem)`` shows each constraint under its paper equation, with the
        coefficients rounded to four digits and the inequality written out. Attributes
        beyond :class:`cvxpy.Problem`'s: ``w`` and ``delta`` (the variables), ``named``
        (constraint name -> cvxpy constraint, in order), ``coefficients`` (name -> ``(a, b)``
        of the row ``a w + b``), ``info`` (the agent's
        :class:`~safecbf.model.constraints.LocalInfo`) and ``header`` (which QP, agent, time
        and state).
        """

        def __init__(self, objective, constraints=None, *, w=None, delta=None, named=None,
                     coefficients=None, info=None, header="", slack_weight=1.0):
            super().__init__(objective, constraints)
            self.w, self.delta, self.info, self.header = w, delta, info, header
            self.named = dict(named or {})
            self.coefficients = dict(coefficients or {})
            self.slack_weight = slack_weight

        def __str__(self):
            lines = [self.header] if self.header else []
            lines.append(f"minimise    w^2 + {_num(self.slack_weight)} delta^2   over w, delta")
            lines.append("subject to")
            width = max((len(k) for k in self.named), default=0)
            for name, (a, b) in self.coefficients.items():
                rhs = "delta" if name.endswith("<= delta") else "0"
                sign = "<=" if rhs == "delta" else ">="
                lines.append(f"  {name:{width}s}   {affine_text(a, b)} {sign} {rhs}")
            return "\n".join(lines)

    _AGENT_PROBLEM.append(AgentProblem)
    return AgentProblem


def _affine_row(expr, name: str, controller: str, w):
    """Check that a family's value is affine in ``w`` (cvxpy's curvature analysis)."""
    import cvxpy as cp

    if not isinstance(expr, cp.Expression):
        return cp.Constant(float(expr))  # a row without w
    if not expr.is_affine():
        raise ScenarioError(
            f"controller {controller!r}: constraint {name!r} is {expr.curvature.lower()} in w, "
            f"not affine ({expr}); every row of the QP must be affine in w (cvxpy's curvature "
            "check), which the closed form and the compiled step rely on",
            parameter="controller")
    if w not in expr.variables() and expr.variables():
        raise ScenarioError(f"controller {controller!r}: constraint {name!r} uses a variable "
                            "other than w", parameter="controller")
    return expr


def _concave_row(expr, name: str, controller: str, w):
    """Check that a condition ``expr >= 0`` is convex to impose: ``expr`` concave in ``w``."""
    import cvxpy as cp

    if not isinstance(expr, cp.Expression):
        return cp.Constant(float(expr))
    if not expr.is_concave():
        raise ScenarioError(
            f"controller {controller!r}: condition {name!r} is not concave in w ({expr}), so "
            "'>= 0' is not a convex constraint cvxpy can state", parameter="controller")
    return expr


def cvxpy_problem(scenario, controller: str, agent: int, x1, x2, t: float = 0.0):
    r"""One agent's QP built from the constraint families themselves, as a cvxpy problem.

    .. math::

        \min_{w_i,\delta_i}\; w_i^2 + c\,\delta_i^2 \quad\text{s.t.}\quad
        \text{(7)} \le \delta_i, \qquad \text{each CBF and input row} \ge 0

    Every constraint is the family function of :mod:`safecbf.model.constraints` (through the
    controller's row function) called with ``w`` a :class:`cvxpy.Variable` and the agent's
    local information at ``(t, x1, x2)``, one constraint per paper equation
    (:func:`constraint_names`). cvxpy's curvature analysis checks that each is affine in
    ``w``. A controller with ``conditions`` (``"qp2_sd"``) states those instead, each
    concave in ``w`` (a second-order cone constraint for Clarabel), while ``coefficients``
    and ``print`` show the affine rows the closed form solves. Solve it with
    ``problem.solve(solver="CLARABEL")``; only status ``"optimal"`` is a solution.

    Parameters
    ----------
    scenario : Scenario
        Graph, bounds, gains and leader.
    controller : str
        ``"clf"``, ``"qp1"``, ``"qp2"`` or a controller added to :data:`CONTROLLERS`.
    agent : int
        Zero-based agent index.
    x1, x2 : array_like, shape (N,)
        The team's positions and velocities (the agent's QP depends on its neighbours').
    t : float
        Time: the leader's position (and velocity, when the followers know it).

    Returns
    -------
    cvxpy.Problem
        An ``AgentProblem`` (a :class:`cvxpy.Problem`) with ``w``, ``delta``, ``named``,
        ``coefficients`` and a readable ``print``.

    Raises
    ------
    ScenarioError
        If an argument is invalid, or a row of the controller is not affine in ``w``
        (a family that squares ``w``, say), or calls a NumPy function on ``w``.
    """
    import cvxpy as cp

    from ..model.scenario import _real_scalar

    check_arguments(scenario, controller, "exact", "midpoint")
    n = scenario.n_agents
    if isinstance(agent, bool) or not isinstance(agent, int | np.integer) or \
            not 0 <= agent < n:
        raise ScenarioError(f"agent = {agent!r}, expected an integer with 0 <= agent < {n}",
                            parameter="agent")
    x1, x2 = _state("x1", x1, n), _state("x2", x2, n)
    t = _real_scalar("t", t)
    if not np.isfinite(t):
        raise ScenarioError(f"t = {t}, expected a finite time", parameter="t")
    x01, v01 = scenario.leader_state(t)
    x02 = v01 if scenario.leader_velocity_known else 0.0
    ctrl = StepController(scenario, controller, compile_step=False)  # nothing compiled
    info = ctrl.local_info(x1, x2, float(x01), float(x02)).agent(int(agent))
    w, delta = cp.Variable(name="w"), cp.Variable(name="delta")
    names = constraint_names(controller)
    try:
        values = (C.clf_condition(w, info),) + tuple(CONTROLLERS[controller].rows(w, info))
    except RuntimeError as exc:
        if "NumPy function on a CVXPY expression" not in str(exc):
            raise
        raise ScenarioError(f"controller {controller!r}: a row calls a NumPy function on w "
                            "(np.abs, np.maximum, ...), so it is not affine in w; every row "
                            "must be affine in w", parameter="controller") from None
    if len(values) != len(names):
        raise ScenarioError(f"controller {controller!r}: its rows function returned "
                            f"{len(values) - 1} rows for {len(names) - 1} row names",
                            parameter="controller")
    exprs = [_affine_row(v, name, controller, w) for v, name in zip(values, names, strict=True)]
    coefficients = {name: _affine_coefficients(e, w) for name, e in zip(names, exprs,
                                                                         strict=True)}
    conditions = CONTROLLERS[controller].conditions
    if conditions is not None:  # the same rows stated as the conditions (concave in w)
        stated = tuple(conditions(w, info))
        if len(stated) != len(names) - 1:
            raise ScenarioError(f"controller {controller!r}: its conditions function returned "
                                f"{len(stated)} rows for {len(names) - 1} row names",
                                parameter="controller")
        exprs = exprs[:1] + [_concave_row(v, name, controller, w)
                             for v, name in zip(stated, names[1:], strict=True)]
    cons = [exprs[0] <= delta] + [e >= 0 for e in exprs[1:]]
    c = scenario.slack_weight
    header = (f"{controller.upper()} of agent {agent + 1} at t = {t:g} s, "
              f"x1 = {_num(x1[agent])}, x2 = {_num(x2[agent])}")
    return _agent_problem_class()(
        cp.Minimize(cp.square(w) + c * cp.square(delta)), cons, w=w, delta=delta,
        named=dict(zip(names, cons, strict=True)), coefficients=coefficients, info=info,
        header=header, slack_weight=c)




#: The equation of each plane distance family (mathematics §10), for the constraints' names.
_DISTANCE_EQUATIONS = {"braking_distance_row": "braking distance (D1)",
                       "exponential_distance_row": "exponential distance (D3)",
                       "sampled_distance_row": "braking distance (D1) and over the period"}


def _plane_state(name: str, value, n: int, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n, m):
        raise ScenarioError(f"{name}: got shape {arr.shape}, expected ({n}, {m}) for N = {n} "
                            f"agents in R^{m}", parameter=name)
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{name}: expected finite numbers", parameter=name)
    return arr


def plane_cvxpy_problem(scenario, controller: str, agent: int, x, v, t: float = 0.0,
                        carried=None):
    r"""Agent ``i``'s QP in the plane built from the family functions, as a cvxpy problem.

    .. math::

        \begin{aligned}
        \min_{w_i \in \mathbb R^m,\ \delta_i}\quad & \|w_i\|^2 + c\,\delta_i^2 \\
        \text{s.t.}\quad & \textstyle\sum_{k=1}^m V_{ik}(w_{ik}) \le \delta_i
            && \text{(7) on each axis's formation error, summed} \\
        & r_{ik}(w_{ik}) \ge 0 && \text{the box rows of every axis } k \\
        & a_{ij}^\top w_i + b_{ij} - t_j \ge 0
            && j \text{ with } \|p_i - p_j\| \le R_s \\
        & a_{il}^\top w_i + b_{il} \ge 0
            && \text{obstacle } l \text{ with } \|p_i - o_l\| - r_l \le R_s
        \end{aligned}

    The same functions as the compiled step (:mod:`safecbf.control.plane_step`), called on a
    :class:`cvxpy.Variable` ``w`` of shape (m,): axis ``k``'s CLF term is
    :func:`~safecbf.model.constraints.clf_condition` of ``w[k]`` and the axis's
    :class:`~safecbf.model.constraints.LocalInfo` (its formation error by
    :func:`~safecbf.model.constraints.consensus_errors` on :math:`p_{\cdot k} - d_{\cdot k}`,
    its desired velocity by :func:`~safecbf.model.constraints.desired_velocity`); its box rows
    are the rows of ``CONTROLLERS[box].rows`` of ``w[k]``; each distance row is the family of
    :data:`~safecbf.control.plane_step.PLANE_CONTROLLERS` (QP2:
    :func:`~safecbf.model.distance.braking_distance_row`, QP1:
    :func:`~safecbf.model.distance.exponential_distance_row`) of the information
    :func:`~safecbf.model.distance.pair_info` and
    :func:`~safecbf.model.distance.obstacle_info` build. Neighbours and obstacles are found
    here by plain distances (no tree). Unlike the compiled step, rows that hold for every
    input of the box (implied by the input rows) are kept, so a solve of this checks that
    leaving them out changes nothing. :math:`t_j` is neighbour ``j``'s shortfall of the step
    before (``carried``, the least-violation policy's, mathematics §11). Only the QP is
    stated, never the policy of an infeasible step: solve it with
    ``problem.solve(solver="CLARABEL")``; only status ``"optimal"`` is a solution.

    Parameters
    ----------
    scenario : PlaneScenario
    controller : {"clf", "qp1", "qp2"}
    agent : int
        Zero-based agent index.
    x, v : array_like, shape (N, m)
        The team's positions and velocities.
    t : float
        Time: the leader's position (and velocity, when the followers know it).
    carried : array_like, shape (N,), optional
        Each agent's shortfall of the step before, ``>= 0`` (default 0): agent ``i``'s row
        about neighbour ``j`` asks ``carried[j]`` more, as the compiled step's does.

    Returns
    -------
    cvxpy.Problem
        With attributes ``w``, ``delta``, ``named`` (constraint name -> cvxpy constraint, in
        order: the CLF row, the box rows axis by axis, the neighbours', the obstacles'),
        ``rows`` (name -> ``(a, b)`` of each distance row, ``a @ w + b >= 0`` with the
        shortfall taken off) and ``infos`` (the axes' ``LocalInfo``).

    Raises
    ------
    ScenarioError
        For an invalid argument, or, for ``qp2``, a neighbour or obstacle within the
        sensing radius and within its safety distance (the braking-distance barrier is not
        defined there: the compiled step declares such a step infeasible). ``qp1``'s
        exponential rows are defined there, and its QP is built.
    """
    import cvxpy as cp

    sc, box, family, (n, m) = _plane_arguments(scenario, controller)
    if isinstance(agent, bool) or not isinstance(agent, int | np.integer) or \
            not 0 <= agent < n:
        raise ScenarioError(f"agent = {agent!r}, expected an integer with 0 <= agent < {n}",
                            parameter="agent")
    i = int(agent)
    x, v = _plane_state("x", x, n, m), _plane_state("v", v, n, m)
    carried = np.zeros(n) if carried is None else np.asarray(carried, dtype=float)
    if carried.shape != (n,) or not np.all(np.isfinite(carried) & (carried >= 0)):
        raise ScenarioError(f"carried: got shape {carried.shape}, expected ({n},) finite "
                            "shortfalls >= 0", parameter="carried")
    infos = _plane_axis_infos(sc, x, v, t, [i])[i]
    w, delta = cp.Variable(m, name="w"), cp.Variable(name="delta")
    named, rows = {}, {}
    _plane_box_rows(named, sc, box, infos, w, delta, "")
    if family is not None and sc.sensing_radius > 0:
        what = _DISTANCE_EQUATIONS[family]
        # the exponential rows are defined within the safety distance (the compiled step
        # solves QP1 there); the braking-distance rows are not: such a state is refused
        inside = family == "exponential_distance_row"
        acc = sc.acceleration_bound  # the pair's bound is the sum (§11; period rows only)
        for j, s in _plane_neighbours(sc, i, x, v, inside):
            a, b = _plane_row(family, s, sc.dt, acc[i] + acc[j])
            name = f"neighbour {j + 1}: {what} >= 0"
            rows[name] = (np.asarray(a, dtype=float), float(b) - float(carried[j]))
            named[name] = a @ w + (b - carried[j]) >= 0
        for o, s in _plane_obstacles(sc, i, x, v, inside):
            a, b = _plane_row(family, s, sc.dt, acc[i])
            name = f"obstacle {o + 1}: {what} >= 0"
            rows[name] = (np.asarray(a, dtype=float), float(b))
            named[name] = a @ w + b >= 0
    problem = cp.Problem(cp.Minimize(cp.sum_squares(w) + sc.slack_weight * cp.square(delta)),
                         list(named.values()))
    problem.w, problem.delta, problem.named = w, delta, named
    problem.rows, problem.infos = rows, infos
    return problem


# --------------------------------------------------------------------------- shared pieces
def _plane_arguments(scenario, controller):
    """Check the scenario and controller; return (scenario, box, family, (N, m))."""
    from ..model.plane import PlaneScenario
    from .plane_step import PLANE_CONTROLLERS, check_plane_controller

    if not isinstance(scenario, PlaneScenario):
        raise ScenarioError(f"scenario: got {type(scenario).__name__}, expected a "
                            "PlaneScenario", parameter="scenario")
    box, family = PLANE_CONTROLLERS[check_plane_controller(controller)]
    return scenario, box, family, (scenario.n_agents, scenario.n_axes)


def _plane_axis_infos(sc, x, v, t, agents):
    """Each listed agent's per-axis LocalInfo at (x, v, t): {agent: [info of each axis]}."""
    from ..model.scenario import _real_scalar
    from .step import canonical_laplacian

    t = _real_scalar("t", t)
    if not np.isfinite(t):
        raise ScenarioError(f"t = {t}, expected a finite time", parameter="t")
    m = sc.n_axes
    lead_pos, lead_vel = sc.leader_state(t)
    used = lead_vel if sc.leader_velocity_known else np.zeros(m)
    L = canonical_laplacian(sc)
    rho1, rho2, rho3, rho4 = sc.rho
    out = {int(i): [] for i in agents}
    for k in range(m):  # each axis: the line's information about the formation error
        xi, xi_dot = C.consensus_errors(L, sc.leader_weights, x[:, k] - sc.offsets[:, k],
                                        v[:, k], float(lead_pos[k]), float(used[k]))
        for i in out:
            x_d2, xdot_d2 = C.desired_velocity(xi[i], xi_dot[i], sc.k1, sc.k2, sc.eps)
            out[i].append(C.LocalInfo(x[i, k], v[i, k], float(x_d2), float(xdot_d2),
                                      sc.p[i, k], sc.v[i, k], sc.w_max[i, k], sc.alpha[i],
                                      sc.f_hat[i, k], sc.gamma[i, k], sc.lam, rho1, rho2,
                                      rho3, rho4, sc.beta[i], sc.dt))
    return out


def _plane_box_rows(named, sc, box, infos, w, delta, prefix, variable=None):
    """Add an agent's CLF row (summed over the axes) and its axes' box rows to ``named``.

    ``w`` is the agent's inputs (shape (m,)), ``variable`` the cvxpy Variable they are of
    (default ``w``; the team's for a row of the team problem).
    """
    import cvxpy as cp

    m = len(infos)
    variable = w if variable is None else variable
    named[f"{prefix}CLF (7), summed over the axes <= delta"] = \
        cp.sum([C.clf_condition(w[k], infos[k]) for k in range(m)]) <= delta
    ctrl = CONTROLLERS[box]
    for k in range(m):
        for name, row in zip(ctrl.row_names, ctrl.rows(w[k], infos[k]), strict=True):
            named[f"{prefix}axis {k + 1}: {name} >= 0"] = \
                _affine_row(row, name, box, variable) >= 0


def _plane_neighbours(sc, i, x, v, inside=False):
    """Agent i's information about each neighbour within the sensing radius: (j, info).

    ``inside``: accept a pair within the safety distance (the exponential rows are defined
    there; :func:`~safecbf.model.distance.pair_info`).
    """
    gaps = np.linalg.norm(x - x[i], axis=1)
    for j in np.flatnonzero((gaps <= sc.sensing_radius) & (np.arange(sc.n_agents) != i)):
        yield int(j), _plane_pair_info(sc, i, int(j), x, v, inside)


def _plane_pair_info(sc, i, j, x, v, inside=False):
    """Agent i's information about agent j (pair_info with the scenario's numbers)."""
    from ..model import distance as D

    gam = sc.gamma_distance
    _, rho2, rho3, rho4 = sc.rho
    return D.pair_info(i, j, x[i], v[i], x[j], v[j], gam[i], gam[j], sc.alpha[i], sc.f_hat[i],
                       sc.D_s, rho2, rho3, rho4, inside=inside)


def _plane_obstacles(sc, i, x, v, inside=False):
    """Agent i's information about each obstacle whose surface is within the radius."""
    from ..model import distance as D

    gam = sc.gamma_distance
    _, rho2, rho3, rho4 = sc.rho
    for o in range(sc.n_obstacles):
        if np.linalg.norm(x[i] - sc.obstacles[o]) - sc.radii[o] <= sc.sensing_radius:
            yield o, D.obstacle_info(i, o, x[i], v[i], sc.obstacles[o], sc.radii[o], gam[i],
                                     sc.alpha[i], sc.f_hat[i], sc.D_s, rho2, rho3, rho4,
                                     inside=inside)


def _plane_row(family, s, dt=None, a_bar=None):
    """Return the distance family's row (a, b) of one DistanceInfo (looked up when called).

    A family that judges a held period also takes the sampling period and the pair's
    acceleration bound.
    """
    from ..model import distance as D
    from .plane_step import PERIOD_FAMILIES

    if family in PERIOD_FAMILIES:
        return getattr(D, family)(s, dt, a_bar)
    return getattr(D, family)(s)


def joint_pair_row(family, s_ij, s_ji):
    r"""Return the pair's whole distance condition on both agents' inputs, from the split rows.

    With :math:`(a_i, b_i)` agent ``i``'s row of ``s_ij`` and :math:`(a_j, b_j)` agent
    ``j``'s row of ``s_ji`` (the same family, each of its own information), the pair's robust
    condition is :math:`a_i^\top w_i + a_j^\top w_j + b_i + b_j \ge 0`: the two shares
    :math:`\gamma_i/\Gamma` and :math:`\gamma_j/\Gamma` of the bracket add up to 1, so the sum
    is the condition written once, not split (mathematics §10, (D1): "the two left-hand sides
    add up to the least value of :math:`\dot h_{ij} + \rho_4 h_{ij}` over every drift in both
    bands"). No formula of its own: the row functions of :mod:`safecbf.model.distance`,
    added (tests/test_plane_team.py holds the sum to
    :func:`~safecbf.model.distance.braking_distance_hdot` and
    :func:`~safecbf.model.distance.braking_distance_barrier` at the worst drift).

    Parameters
    ----------
    family : str
        ``"braking_distance_row"`` or ``"exponential_distance_row"``.
    s_ij, s_ji : DistanceInfo
        Agent ``i``'s information about ``j`` and agent ``j``'s about ``i``.

    Returns
    -------
    a_i, a_j : ndarray, shape (m,)
    b : float
    """
    a_i, b_i = _plane_row(family, s_ij)
    a_j, b_j = _plane_row(family, s_ji)
    return np.asarray(a_i, dtype=float), np.asarray(a_j, dtype=float), float(b_i) + float(b_j)


def plane_team_cvxpy_problem(scenario, controller: str, x, v, t: float = 0.0):
    r"""One QP over the whole team's inputs and slacks, as a cvxpy problem (the centralized one).

    .. math::

        \begin{aligned}
        \min_{w \in \mathbb R^{N \times m},\ \delta \in \mathbb R^N}\quad
            & \textstyle\sum_i \|w_i\|^2 + c\,\delta_i^2 \\
        \text{s.t.}\quad & \textstyle\sum_k V_{ik}(w_{ik}) \le \delta_i,
            \quad r_{ik}(w_{ik}) \ge 0 && \text{every agent, as in its own QP} \\
        & a_i^\top w_i + a_j^\top w_j + b_i + b_j \ge 0
            && i < j,\ \|p_i - p_j\| \le R_s \text{ (once per pair)} \\
        & a_{il}^\top w_i + b_{il} \ge 0
            && \text{obstacle } l \text{ within } R_s \text{ of agent } i
        \end{aligned}

    The comparison issue 26 asks for beside the distributed step: each agent's CLF row and
    box rows are those of :func:`plane_cvxpy_problem` (the same helpers), each obstacle's row
    too; each pair's condition is :func:`joint_pair_row`, the sum of the two agents' split
    rows, in which the shares :math:`\gamma_i/(\gamma_i + \gamma_j)` cancel. So a state where
    every agent's own QP is feasible makes this one feasible (the agents' solutions, stacked,
    satisfy every row: the pair row is the sum of two rows that hold), and this one can be
    feasible where some agent's is not (a squeeze the neighbour's input resolves). No
    shortfall is carried (one QP, no policy); rows implied by the box are kept. Solve with
    ``problem.solve(solver="CLARABEL")``; only ``"optimal"`` is a solution.

    Parameters
    ----------
    scenario : PlaneScenario
    controller : {"clf", "qp1", "qp2"}
    x, v : array_like, shape (N, m)
    t : float

    Returns
    -------
    cvxpy.Problem
        With attributes ``w`` (shape (N, m)), ``delta`` (shape (N,)), ``named`` (name -> cvxpy
        constraint: each agent's CLF and box rows under ``"agent i: "``, then the pairs', then
        the obstacles'), ``pair_rows`` (``(i, j)`` -> ``(a_i, a_j, b)``), ``obstacle_rows``
        (``(i, l)`` -> ``(a, b)``) and ``infos`` (agent -> its axes' ``LocalInfo``).

    Raises
    ------
    ScenarioError
        For an invalid argument, or a pair or obstacle within the sensing radius and its
        safety distance (as :func:`plane_cvxpy_problem`).
    """
    import cvxpy as cp

    sc, box, family, (n, m) = _plane_arguments(scenario, controller)
    from .plane_step import PERIOD_FAMILIES

    if family in PERIOD_FAMILIES:  # two conditions per pair in one row: no joint row of it
        raise ScenarioError(f"controller: got {controller!r}, expected 'clf', 'qp1' or 'qp2' "
                            "(the team problem writes each pair's condition once; qp2_sd's "
                            "row is two conditions, the smaller b of each agent)",
                            parameter="controller")
    x, v = _plane_state("x", x, n, m), _plane_state("v", v, n, m)
    infos = _plane_axis_infos(sc, x, v, t, range(n))
    w, delta = cp.Variable((n, m), name="w"), cp.Variable(n, name="delta")
    named, pair_rows, obstacle_rows = {}, {}, {}
    for i in range(n):
        _plane_box_rows(named, sc, box, infos[i], w[i], delta[i], f"agent {i + 1}: ", w)
    if family is not None and sc.sensing_radius > 0:
        what = _DISTANCE_EQUATIONS[family]
        for i in range(n):
            for j, s_ij in _plane_neighbours(sc, i, x, v):
                if j < i:
                    continue
                s_ji = _plane_pair_info(sc, j, i, x, v)  # j's own information about i
                a_i, a_j, b = joint_pair_row(family, s_ij, s_ji)
                pair_rows[(i, j)] = (a_i, a_j, b)
                named[f"agents {i + 1} and {j + 1}: {what}, joint >= 0"] = \
                    a_i @ w[i] + a_j @ w[j] + b >= 0
        for i in range(n):
            for o, s in _plane_obstacles(sc, i, x, v):
                a, b = _plane_row(family, s)
                obstacle_rows[(i, o)] = (np.asarray(a, dtype=float), float(b))
                named[f"agent {i + 1}, obstacle {o + 1}: {what} >= 0"] = a @ w[i] + b >= 0
    problem = cp.Problem(cp.Minimize(cp.sum_squares(w) + sc.slack_weight
                                     * cp.sum_squares(delta)), list(named.values()))
    problem.w, problem.delta, problem.named = w, delta, named
    problem.pair_rows, problem.obstacle_rows, problem.infos = pair_rows, obstacle_rows, infos
    return problem
