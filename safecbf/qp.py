r"""The controllers' QPs: one data builder, two solvers (mathematics §5).

Each agent solves

.. math::

    \min_{w_i,\,\delta_i}\; w_i^2 + c\,\delta_i^2 \quad\text{s.t.}\quad
    a^{\rm clf}_i w_i + b^{\rm clf}_i \le \delta_i, \qquad
    a_{ki} w_i + b_{ki} \ge 0 \;\; (k = 1..R)

where the CLF row comes from :func:`~safecbf.constraints.clf_condition` and the CBF and input
rows from the controller's row function (:func:`qp2_rows` and so on, listed in
:data:`CONTROLLERS`), which calls the families of :mod:`safecbf.constraints`. :func:`build_qp`
evaluates them once, for all agents, and returns a :class:`QPData`; both :func:`solve_exact`
(the closed form :func:`solve_agent_qp`, compiled and applied to every agent) and
:class:`ClarabelQP` (cvxpy + Clarabel, the readable reference) read the same :class:`QPData`.
The simulator's fast path, :mod:`safecbf.kernels`, compiles the same row functions and
closed form into one call per step.

A new controller is a row function marked :func:`~safecbf.constraints.jittable`, added to
:data:`CONTROLLERS` as ``Controller(rows, row_names)``; both solvers then accept its name.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.extending import register_jitable

from . import constraints as C
from .errors import ScenarioError

__all__ = [
    "CONTROLLERS",
    "STATUS_NAMES",
    "ClarabelQP",
    "EQUATIONS",
    "constraint_names",
    "cvxpy_problem",
    "QPData",
    "QPSolution",
    "Controller",
    "build_qp",
    "clf_rows",
    "qp1_rows",
    "qp2_rows",
    "qp2_sd_conditions",
    "qp2_sd_rows",
    "ROUNDING_ALLOWANCE",
    "row_allowance",
    "solve_agent_qp",
    "solve_exact",
]


@C.jittable
def clf_rows(w, s: C.LocalInfo):
    """Rows of the CLF-only controller: the input bound (16).

    Parameters
    ----------
    w : ndarray, float or cvxpy.Expression
        Transformed input (see :mod:`safecbf.constraints`).
    s : LocalInfo
        Local information.

    Returns
    -------
    tuple
        ``(upper, lower)`` input rows, each ``>= 0``.
    """
    upper, lower = C.input_bound(w, s)
    return (upper, lower)


@C.jittable
def qp1_rows(w, s: C.LocalInfo):
    """Rows of QP1: exponential position CBF (14), velocity CBF (15), input bound (16).

    Parameters
    ----------
    w : ndarray, float or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    tuple
        Four rows, each ``>= 0``.
    """
    upper, lower = C.input_bound(w, s)
    return (C.exponential_position_cbf(w, s), C.velocity_cbf(w, s), upper, lower)


@C.jittable
def qp2_rows(w, s: C.LocalInfo):
    """Rows of QP2: braking CBFs (18)/(19), velocity CBF (20), input bound (21).

    Parameters
    ----------
    w : ndarray, float or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information.

    Returns
    -------
    tuple
        Five rows, each ``>= 0``.
    """
    upper, lower = C.input_bound(w, s)
    return (C.braking_cbf_plus(w, s), C.braking_cbf_minus(w, s), C.velocity_cbf(w, s),
            upper, lower)


@C.jittable
def qp2_sd_rows(w, s: C.LocalInfo):
    """Rows of the sampled-data QP2 (mathematics §9), each affine in ``w``: (S1)-(S3), (9).

    The braking rows (S1), (S2) are stated here by their solution sets, ``w`` at most
    :func:`~safecbf.constraints.sampled_braking_plus_bound` and at least
    :func:`~safecbf.constraints.sampled_braking_minus_bound` (closed form), so that the
    closed-form QP and the compiled run serve them; :func:`qp2_sd_conditions` states the same
    rows as the conditions themselves, concave in ``w``, for cvxpy + Clarabel.

    Parameters
    ----------
    w : ndarray, float or cvxpy.Expression
        Transformed input.
    s : LocalInfo
        Local information (with ``beta`` and ``dt``).

    Returns
    -------
    tuple
        Six rows, each ``>= 0``.
    """
    upper, lower = C.input_bound(w, s)
    v_upper, v_lower = C.sampled_velocity_cbf(w, s)
    return (C.sampled_braking_plus_bound(s) - w, w - C.sampled_braking_minus_bound(s),
            v_upper, v_lower, upper, lower)


def qp2_sd_conditions(w, s: C.LocalInfo):
    """Return the rows of :func:`qp2_sd_rows` as the conditions of mathematics §9 (for cvxpy).

    Parameters
    ----------
    w : cvxpy.Expression, ndarray or float
        Transformed input.
    s : LocalInfo
        One agent's local information.

    Returns
    -------
    tuple
        Six expressions, each ``>= 0``: (S1) and (S2) concave in ``w``, the others affine.
    """
    upper, lower = C.input_bound(w, s)
    v_upper, v_lower = C.sampled_velocity_cbf(w, s)
    return (C.sampled_braking_plus(w, s), C.sampled_braking_minus(w, s), v_upper, v_lower,
            upper, lower)


class Controller(NamedTuple):
    """A controller's CBF and input rows (the CLF row (7) is common to all).

    Attributes
    ----------
    rows : callable
        ``rows(w, s) -> tuple`` of the rows' left-hand sides, each ``>= 0`` and affine in
        ``w`` (the closed form and the compiled run need that).
    row_names : tuple of str
        One name per row, in the paper's numbering.
    conditions : callable, optional
        ``conditions(w, s) -> tuple``: the same rows as conditions that need not be affine in
        ``w``, only concave (each ``>= 0``), with the same solution set; the cvxpy
        reference (:func:`cvxpy_problem`) states these. ``None``: the rows themselves.
    """

    rows: object
    row_names: tuple
    conditions: object = None


#: The three controllers of the paper.
CONTROLLERS = {
    "clf": Controller(clf_rows, ("input (16) upper", "input (16) lower")),
    "qp1": Controller(qp1_rows, ("exponential position CBF (14)", "velocity CBF (15)",
                                 "input (16) upper", "input (16) lower")),
    "qp2": Controller(qp2_rows, ("braking CBF h+ (18)", "braking CBF h- (19)",
                                 "velocity CBF (20)", "input (21) upper", "input (21) lower")),
    # beyond the paper: QP2 for a held input and every drift in the band (mathematics §9)
    "qp2_sd": Controller(qp2_sd_rows, ("sampled braking h+ (S1)", "sampled braking h- (S2)",
                                       "sampled velocity (S3) upper",
                                       "sampled velocity (S3) lower", "input (9) upper",
                                       "input (9) lower"), qp2_sd_conditions),
}

#: ``QPSolution.status`` codes.
OPTIMAL, INFEASIBLE, SOLVER_FAILURE = 0, 1, 2
STATUS_NAMES = ("optimal", "infeasible", "solver_failure")

_W01 = np.array([[0.0], [1.0]])  # evaluate every family at w = 0 and w = 1 in one pass


def check_controller(controller: str) -> str:
    """Return ``controller`` if it names a controller, else raise.

    Parameters
    ----------
    controller : str
        ``"clf"``, ``"qp1"`` or ``"qp2"``.

    Returns
    -------
    str
        The same name.
    """
    if controller not in CONTROLLERS:
        raise ScenarioError(
            f"controller = {controller!r}, expected one of {sorted(CONTROLLERS)}",
            parameter="controller",
        )
    return controller


def row_names(controller: str) -> tuple[str, ...]:
    """Names of the CBF/input rows of ``controller``, in :class:`QPData` order.

    Parameters
    ----------
    controller : str
        Controller name.

    Returns
    -------
    tuple of str
        One name per row (the input bound gives ``"... upper"`` and ``"... lower"``).
    """
    return CONTROLLERS[check_controller(controller)].row_names


@dataclass(slots=True)
class QPData:
    """Affine data of every agent's QP at one instant.

    Attributes
    ----------
    clf_a, clf_b : ndarray, shape (N,)
        CLF row: ``clf_a * w + clf_b <= delta``.
    a, b : ndarray, shape (R, N)
        CBF and input rows: ``a * w + b >= 0``.
    slack_weight : float
        Weight ``c`` of ``delta**2``.
    row_names : tuple of str
        Names of the R rows.
    """

    clf_a: np.ndarray
    clf_b: np.ndarray
    a: np.ndarray
    b: np.ndarray
    slack_weight: float
    row_names: tuple

    def interval(self):
        """Interval of ``w`` allowed by the rows, and whether every ``w``-free row holds.

        Returns
        -------
        lower, upper : ndarray, shape (N,)
            Bounds of the feasible interval as computed. ``lower > upper`` by no more than
            the rows' rounding allowance still counts as feasible (see
            :func:`solve_agent_qp`): ask :func:`solve_exact` for the verdict.
        rows_without_w_hold : ndarray of bool, shape (N,)
            False where a row with ``a == 0`` has ``b < 0`` (no ``w`` can help).
        """
        _, _, _, lower, upper, rows_hold = _solve_arrays(self)
        return lower, upper, rows_hold


@dataclass(frozen=True, slots=True)
class QPSolution:
    """Solution of every agent's QP at one instant.

    Attributes
    ----------
    w, delta : ndarray, shape (N,)
        Applied transformed input and slack. Where the QP has no solution, ``w`` is the
        fallback chosen by the infeasibility policy and ``delta`` the slack it implies.
    status : ndarray of int8, shape (N,)
        0 optimal, 1 infeasible, 2 solver failure (:data:`STATUS_NAMES`).
    lower, upper : ndarray, shape (N,)
        The interval of ``w`` the rows allow.
    qp : QPData
        The rows the solution answers.
    qp_time : ndarray, shape (N,)
        Wall time per agent-QP in seconds (for the exact solver: the step's time divided by N).
    """

    w: np.ndarray
    delta: np.ndarray
    status: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    qp: QPData
    qp_time: np.ndarray

    @property
    def feasible(self) -> np.ndarray:
        """Boolean mask, shape (N,): the QP was solved to optimality."""
        return self.status == OPTIMAL

    @property
    def row_names(self) -> tuple:
        """Names of the R CBF/input rows."""
        return self.qp.row_names

    @property
    def active(self) -> np.ndarray:
        """Rows holding with equality (within 1e-9) at an optimal ``w``, shape (R, N)."""
        return active_rows(self.qp.a, self.qp.b, self.w, self.status)


def build_qp(controller: str, s: C.LocalInfo, slack_weight: float, w01=_W01) -> QPData:
    """Evaluate the controller's families on every agent and return the affine QP data.

    Parameters
    ----------
    controller : str
        ``"clf"``, ``"qp1"`` or ``"qp2"``.
    s : LocalInfo
        Local information, arrays of shape (N,) (or any common shape, with ``w01``).
    slack_weight : float
        Weight of ``delta**2``.
    w01 : ndarray
        The inputs 0 and 1 stacked on a leading axis, shaped to broadcast against ``s``
        (default shape (2, 1), for arrays of shape (N,)).

    Returns
    -------
    QPData
        Rows of every agent.
    """
    ctrl = CONTROLLERS[check_controller(controller)]
    if ctrl.rows is qp2_sd_rows and not np.all(np.asarray(s.dt) > 0):
        raise ScenarioError(f"controller 'qp2_sd' needs the sampling period: LocalInfo.dt = "
                            f"{s.dt!r}, expected > 0", parameter="dt")
    clf = C.clf_condition(w01, s)  # shape (2, N): values at w = 0 and w = 1
    v = np.array(np.broadcast_arrays(*ctrl.rows(w01, s)))  # (R, 2, N)
    b = v[:, 0]
    return QPData(
        clf_a=clf[1] - clf[0], clf_b=clf[0], a=v[:, 1] - b, b=b,
        slack_weight=slack_weight, row_names=ctrl.row_names,
    )


#: Relative rounding allowance of a row's computed values at ``w = 0`` and ``w = 1``
#: (:func:`solve_agent_qp`): 16 units in the last place, about 1.8e-15.
ROUNDING_ALLOWANCE = 16 * 2.0**-53


@C.jittable
def row_allowance(ak, bk, w):
    r"""Return the rounding allowance of the computed row :math:`a_k w + b_k` at ``w``.

    .. math::

        \tau_k(w) = \eta\,\big(|b_k|\,|1 - w| + |a_k + b_k|\,|w|\big),
        \qquad \eta = 16\,u, \quad u = 2^{-53}

    The row's value at ``w`` is :math:`(1 - w)\,r_k(0) + w\,r_k(1)`, and :math:`b_k = r_k(0)`,
    :math:`a_k + b_k = r_k(1)` are the two values the row was evaluated at; each carries a
    relative error of at most :math:`\eta` (see :func:`solve_agent_qp`).

    Parameters
    ----------
    ak, bk : float
        The row's coefficients.
    w : float
        Where the row is evaluated.

    Returns
    -------
    float
        :math:`\tau_k(w) \ge 0`.
    """
    return ROUNDING_ALLOWANCE * (abs(bk) * abs(1.0 - w) + abs(ak + bk) * abs(w))


@C.jittable
def solve_agent_qp(clf_a, clf_b, a, b, slack_weight):
    r"""Solve one agent's QP in closed form (mathematics §5).

    .. math::

        \min_{w,\delta}\; w^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf} w + b^{\rm clf} \le \delta, \qquad a_k w + b_k \ge 0 \;\;(k = 1..R)

    Each row with :math:`a_k > 0` is a lower bound :math:`w \ge -b_k/a_k`, each row with
    :math:`a_k < 0` an upper bound, and a row with :math:`a_k = 0` either always holds
    (:math:`b_k \ge 0`) or never. Eliminating :math:`\delta = \max(0, a^{\rm clf}w +
    b^{\rm clf})` leaves :math:`w^2 + c\max(0, a^{\rm clf}w + b^{\rm clf})^2`, convex in the
    scalar ``w``, whose unconstrained minimiser is 0 when :math:`b^{\rm clf} \le 0` and
    :math:`-c\,a^{\rm clf} b^{\rm clf}/(1 + c\,(a^{\rm clf})^2)` otherwise; the optimum is
    that minimiser clipped into :math:`[l, u]`.

    **Emptiness, with a rounding allowance.** Two rows' bounds can coincide exactly in real
    arithmetic: at a state on the braking barrier's boundary, :math:`h^+_{ri} = 0` with
    :math:`\hat f_i = \beta_i`, the bound of (11) is
    :math:`-(\hat f_i + \alpha_i + \gamma_i) + \rho_4 h^+_{ri}\gamma_i/x_{i2} = -q_i g_i`,
    the lower input bound (9), and so is the bound of (12) on :math:`+q_i g_i` where
    :math:`\hat f_i = -\beta_i`. The computed bounds then differ by a few rounding errors,
    and half of such states would come out "empty" by some 1e-16 (relative); with a small
    :math:`\gamma_i` (1e-9 and below) every state near the boundary is of this kind.

    The coefficients come from evaluating each row at :math:`w = 0` and :math:`w = 1`:
    :math:`b_k = r_k(0)`, :math:`a_k = r_k(1) - r_k(0)`, so the row at ``w`` is
    :math:`(1 - w) r_k(0) + w\,r_k(1)`. Each of the paper's rows (7)–(12) is a sum of at
    most six terms of at most three factors; its computed value has a relative error below
    :math:`\eta = 16u` (:math:`u = 2^{-53}`; a sum of :math:`m` such terms is within
    :math:`(m + 3)u` of its value relative to the terms' magnitudes, and the terms of a row
    whose bound sits at an input bound all carry the same sign, so their magnitudes add up to
    the row's value; 16 leaves a margin for the subtraction and the division). The computed
    row value at ``w`` is therefore uncertain by
    :math:`\tau_k(w) = \eta(|b_k||1 - w| + |a_k + b_k||w|)` (:func:`row_allowance`), and its
    bound :math:`w_k = -b_k/a_k` by :math:`\sigma_k = \tau_k(w_k)/|a_k|`. The QP is
    reported infeasible only when the interval is empty beyond that allowance,

    .. math::

        \max_{a_k > 0}(w_k - \sigma_k) \;>\; \min_{a_k < 0}(w_k + \sigma_k),

    that is, when no ``w`` satisfies every row to within its :math:`\tau_k`. An interval
    that is not empty keeps its verdict (:math:`\sigma_k \ge 0`), and an interval empty by
    more than about 1e-14 relative (QP1's infeasible states are empty by 6e-4 and more)
    stays infeasible. Where the interval is empty within the allowance, ``w`` is its upper
    end, which satisfies every row to within :math:`\tau_k`.

    Parameters
    ----------
    clf_a, clf_b : float
        CLF row.
    a, b : sequence of float, length R
        CBF and input rows.
    slack_weight : float
        ``c``.

    Returns
    -------
    w, delta : float
        Optimal input and slack (``w`` clipped into the interval even where it is empty).
    feasible : bool
        Whether some ``w`` satisfies every row to within its rounding allowance (False if any
        coefficient is NaN).
    lower, upper : float
        The interval :math:`[l, u]` of ``w`` (as computed, without the allowance).
    rows_without_w_hold : bool
        False where a row with :math:`a_k = 0` has :math:`b_k < 0`.
    """
    w, delta, feasible, judged, lower, upper, rows_hold = closed_form(clf_a, clf_b, a, b,
                                                                       slack_weight)
    if judged and not feasible:
        # Only an interval that looks empty needs the allowance: widening by sigma_k >= 0
        # never empties one (each widened bound is at or beyond its bound), so elsewhere the
        # verdict is the same without the second division per row.
        feasible = within_allowance(a, b)
    return w, delta, feasible, lower, upper, rows_hold


@register_jitable(inline="always")  # compiled inside its caller's loop over agents
def closed_form(clf_a, clf_b, a, b, slack_weight):
    """Solve one agent's QP as :func:`solve_agent_qp` does, without the rounding allowance.

    Arithmetic and comparisons only, so that a compiled loop over agents runs it on several
    agents at once; the allowance (:func:`within_allowance`) is then needed only where
    ``judged and not feasible``.

    Returns
    -------
    w, delta : float
    feasible : bool
        The interval is not empty as computed, and every row holds (no NaN).
    judged : bool
        No NaN coefficient and every row without ``w`` holds: the allowance decides.
    lower, upper : float
    rows_without_w_hold : bool
    """
    lower, upper, rows_hold = -np.inf, np.inf, True
    finite = clf_a == clf_a and clf_b == clf_b  # False for a NaN coefficient
    for k in range(len(a)):
        ak, bk = a[k], b[k]
        if not (ak == ak and bk == bk):  # a NaN coefficient
            finite = False
        elif ak > 0.0:
            lower = max(lower, -bk / ak)
        elif ak < 0.0:
            upper = min(upper, -bk / ak)
        elif bk < 0.0:
            rows_hold = False
    c = slack_weight
    w0 = -c * clf_a * clf_b / (1.0 + c * clf_a * clf_a) if clf_b > 0.0 else 0.0
    w = min(max(w0, lower), upper)
    delta = max(0.0, clf_a * w + clf_b)
    judged = rows_hold and finite
    return w, delta, judged and lower <= upper, judged, lower, upper, rows_hold


@C.jittable
def within_allowance(a, b):
    """Return whether the rows' interval is non-empty once each bound is widened by its allowance.

    The verdict of :func:`solve_agent_qp` where the interval looks empty (no NaN, every row
    without ``w`` holding).
    """
    lower_relaxed, upper_relaxed = -np.inf, np.inf
    for k in range(len(a)):
        ak, bk = a[k], b[k]
        if not (ak > 0.0 or ak < 0.0):  # a_k = 0 (judged above); no NaN gets here
            continue
        wk = -bk / ak
        relaxed = wk - row_allowance(ak, bk, wk) / ak
        if relaxed != relaxed:
            relaxed = wk
        if ak > 0.0:
            lower_relaxed = max(lower_relaxed, relaxed)
        else:
            upper_relaxed = min(upper_relaxed, relaxed)
    return lower_relaxed <= upper_relaxed


@njit(cache=True)
def _solve_columns(clf_a, clf_b, a, b, slack_weight):
    m = clf_a.shape[0]
    w, delta = np.empty(m), np.empty(m)
    lower, upper = np.empty(m), np.empty(m)
    status = np.empty(m, dtype=np.int8)
    rows_hold = np.empty(m, dtype=np.bool_)
    for i in range(m):
        w[i], delta[i], ok, lower[i], upper[i], rows_hold[i] = solve_agent_qp(
            clf_a[i], clf_b[i], a[:, i], b[:, i], slack_weight)
        status[i] = OPTIMAL if ok else INFEASIBLE
    return w, delta, status, lower, upper, rows_hold


def _solve_arrays(qp: QPData):
    """Apply :func:`solve_agent_qp` to every column of ``qp`` (any shape of agents)."""
    shape = np.shape(qp.clf_a)
    n_rows = qp.a.shape[0]
    flat = (np.ascontiguousarray(qp.clf_a, dtype=float).reshape(-1),
            np.ascontiguousarray(qp.clf_b, dtype=float).reshape(-1),
            np.ascontiguousarray(qp.a, dtype=float).reshape(n_rows, -1),
            np.ascontiguousarray(qp.b, dtype=float).reshape(n_rows, -1))
    out = _solve_columns(*flat, float(qp.slack_weight))
    return tuple(x.reshape(shape) for x in out)


def solve_exact(qp: QPData):
    r"""Solve every agent's QP in closed form (mathematics §5), compiled, no loop in Python.

    .. math::

        w_i^* = \operatorname{clip}(w_i^0, l_i, u_i), \qquad
        \delta_i^* = \max(0, a^{\rm clf}_i w_i^* + b^{\rm clf}_i)

    with :math:`w_i^0` the unconstrained minimiser and :math:`[l_i, u_i]` the interval the
    rows allow; see :func:`solve_agent_qp`, which this applies to every agent.

    Parameters
    ----------
    qp : QPData
        The rows.

    Returns
    -------
    w, delta : ndarray, shape (N,)
        Optimal input and slack (``w`` clipped into the interval even where it is empty).
    status : ndarray of int8, shape (N,)
        0 where the QP is feasible, 1 where it is not.
    lower, upper : ndarray, shape (N,)
        The interval.
    """
    return _solve_arrays(qp)[:5]


def active_rows(a, b, w, status, tol: float = 1e-9) -> np.ndarray:
    """Rows ``a * w + b >= 0`` that hold with equality at ``w`` (only where solved).

    Works on one step (``a`` of shape (R, N)) or a whole run (shape (n, R, N)).

    Parameters
    ----------
    a, b : ndarray, shape (..., R, N)
        Row coefficients.
    w : ndarray, shape (..., N)
        Input.
    status : ndarray, shape (..., N)
        Solution status.
    tol : float
        Relative tolerance.

    Returns
    -------
    ndarray of bool, shape (..., R, N)
    """
    w, status = np.expand_dims(w, -2), np.expand_dims(status, -2)
    return (np.abs(a * w + b) <= tol * (1.0 + np.abs(b))) & (status == OPTIMAL)


# --------------------------------------------------------------------------- cvxpy + Clarabel
#: The paper's equations behind each row of the built-in controllers, "family/row of the QP":
#: the CLF row, then the CBF and input rows in :class:`QPData` order.
EQUATIONS = {
    "clf": ("(7)/(13)", ("(9)/(16) upper", "(9)/(16) lower")),
    "qp1": ("(7)/(13)", ("(10)/(14)", "(8)/(15)", "(9)/(16) upper", "(9)/(16) lower")),
    "qp2": ("(7)/(17)", ("(11)/(18)", "(12)/(19)", "(8)/(20)", "(9)/(21) upper",
                         "(9)/(21) lower")),
    "qp2_sd": ("(7)", ("(S1)", "(S2)", "(S3) upper", "(S3) lower", "(9) upper",
                       "(9) lower")),
}
_BUILT_IN = dict(CONTROLLERS)


def constraint_names(controller: str) -> tuple[str, ...]:
    """One name per constraint of ``controller``'s QP: the paper's equation and the inequality.

    Parameters
    ----------
    controller : str
        Controller name.

    Returns
    -------
    tuple of str
        ``"(7)/(17) <= delta"`` for the CLF row, then ``"(11)/(18) >= 0"`` and so on; a
        controller a user added is named by its ``row_names``.
    """
    ctrl = CONTROLLERS[check_controller(controller)]
    if _BUILT_IN.get(controller) is ctrl:
        clf, rows = EQUATIONS[controller]
    else:
        clf, rows = "(7)", ctrl.row_names
    return (f"{clf} <= delta",) + tuple(f"{r} >= 0" for r in rows)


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
        of the row ``a w + b``), ``info`` (the agent's :class:`~safecbf.constraints.LocalInfo`)
        and ``header`` (which QP, agent, time and state).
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

    Every constraint is the family function of :mod:`safecbf.constraints` (through the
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

    from .control import StepController, _state, check_arguments
    from .scenario import _real_scalar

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


class ClarabelQP:
    r"""One agent's QP as a cvxpy problem with Parameters, compiled once, solved with Clarabel.

    .. math::

        \min_{w,\delta}\; w^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf} w + b^{\rm clf} \le \delta, \qquad a_k w + b_k \ge 0

    It is :func:`cvxpy_problem` with each row's two coefficients as a :class:`cvxpy.Parameter`
    (constraints in the same order, under the same :func:`constraint_names`, in
    :attr:`named`), fed by :func:`build_qp`, which evaluates the very same families. Why not
    the families themselves, with the state as Parameters: they call NumPy on the state
    (``np.abs``, ``np.maximum``), which cvxpy refuses on a Parameter, and they multiply state
    quantities (:math:`e\,\dot x^d`, :math:`x_1 x_2`, :math:`\max(x_2,0)^2`), which DPP does
    not allow, so cvxpy would compile the problem again at every solve: about 9 ms per QP
    against about 1 ms (measured on this project's machine; see the report). The problem is
    DPP; its one compilation happens here, at construction (:attr:`compile_seconds`), not in
    the first timed solve. For ``qp2_sd`` the Parameters carry the affine rows whose bounds
    the closed form computes (:func:`qp2_sd_rows`), so this checks the QP's solution, not the
    closed-form braking bounds: :func:`cvxpy_problem` states those conditions themselves.
    Only status ``optimal`` is accepted as a solution: cvxpy can
    report ``user_limit`` or ``optimal_inaccurate`` with a value filled in that is not the
    optimum.

    Parameters
    ----------
    controller : str
        ``"clf"``, ``"qp1"`` or ``"qp2"``.
    slack_weight : float
        ``c``.
    tolerances : dict, optional
        Clarabel settings (for example ``{"tol_gap_abs": 1e-10}``).
    """

    def __init__(self, controller: str, slack_weight: float, tolerances: dict | None = None):
        import cvxpy as cp

        self._cp = cp
        names = constraint_names(controller)
        n_rows = len(names) - 1
        self.w = cp.Variable(name="w")
        self.delta = cp.Variable(name="delta")
        self.clf_a = cp.Parameter(name="clf_a")
        self.clf_b = cp.Parameter(name="clf_b")
        self.a = cp.Parameter(n_rows, name="a")
        self.b = cp.Parameter(n_rows, name="b")
        constraints = [self.clf_a * self.w + self.clf_b <= self.delta]  # (7) <= delta
        constraints += [self.a[k] * self.w + self.b[k] >= 0 for k in range(n_rows)]
        #: Constraint name (as :func:`constraint_names`) -> cvxpy constraint.
        self.named = dict(zip(names, constraints, strict=True))
        self.problem = cp.Problem(
            cp.Minimize(cp.square(self.w) + slack_weight * cp.square(self.delta)), constraints)
        self.tolerances = dict(tolerances or {})
        # Compile the parametrised problem now (DPP: once), so that no timed solve pays it.
        start = time.perf_counter()
        for param in (self.clf_a, self.clf_b, self.a, self.b):
            param.value = np.zeros(param.shape)
        self.problem.get_problem_data(cp.CLARABEL)
        #: Seconds spent compiling the cvxpy problem at construction.
        self.compile_seconds = time.perf_counter() - start

    def load(self, qp: QPData, i: int) -> None:
        """Set the Parameters to agent ``i``'s rows.

        Parameters
        ----------
        qp : QPData
            Rows of all agents.
        i : int
            Zero-based agent index.
        """
        self.clf_a.value = float(qp.clf_a[i])
        self.clf_b.value = float(qp.clf_b[i])
        self.a.value = np.asarray(qp.a[:, i], dtype=float)
        self.b.value = np.asarray(qp.b[:, i], dtype=float)

    def solve_agent(self, qp: QPData, i: int):
        """Solve agent ``i``'s QP.

        Parameters
        ----------
        qp : QPData
            Rows of all agents.
        i : int
            Zero-based agent index.

        Returns
        -------
        w, delta : float
            Solution (nan unless the status is optimal).
        status : int
            0 optimal, 1 infeasible, 2 solver failure.
        status_text : str
            cvxpy's status (or the solver error's text).
        seconds : float
            Wall time of loading the rows and the solve call (cvxpy's work and the
            solver's).
        """
        cp = self._cp
        start = time.perf_counter()
        self.load(qp, i)
        try:
            with warnings.catch_warnings():
                # cvxpy warns "Solution may be inaccurate" for optimal_inaccurate; the status
                # is classified below (only "optimal" counts), so the warning says nothing more.
                warnings.filterwarnings("ignore", message="Solution may be inaccurate",
                                        category=UserWarning)
                self.problem.solve(solver=cp.CLARABEL, **self.tolerances)
            text = self.problem.status
        except cp.error.SolverError as exc:
            text = f"solver_error: {exc}"
        seconds = time.perf_counter() - start
        if text == cp.OPTIMAL:
            return float(self.w.value), float(self.delta.value), OPTIMAL, text, seconds
        code = INFEASIBLE if text == cp.INFEASIBLE else SOLVER_FAILURE
        return float("nan"), float("nan"), code, text, seconds

    def solve(self, qp: QPData):
        """Solve every agent's QP, one after the other (the reference, not the fast path).

        Parameters
        ----------
        qp : QPData
            Rows of all agents.

        Returns
        -------
        w, delta : ndarray, shape (N,)
        status : ndarray of int8, shape (N,)
        status_text : list of str
        qp_time : ndarray, shape (N,)
            Wall time of each solve call.
        """
        n = qp.clf_a.shape[0]
        w, delta, qp_time = np.empty(n), np.empty(n), np.empty(n)
        status = np.empty(n, dtype=np.int8)
        texts = []
        for i in range(n):
            w[i], delta[i], status[i], text, qp_time[i] = self.solve_agent(qp, i)
            texts.append(text)
        return w, delta, status, texts, qp_time
