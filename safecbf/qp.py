r"""The controllers' QPs: one data builder, two solvers (spec §5).

Each agent solves

.. math::

    \min_{w_i,\,\delta_i}\; w_i^2 + c\,\delta_i^2 \quad\text{s.t.}\quad
    a^{\rm clf}_i w_i + b^{\rm clf}_i \le \delta_i, \qquad
    a_{ki} w_i + b_{ki} \ge 0 \;\; (k = 1..R)

where the CLF row comes from :func:`~safecbf.constraints.clf_condition` and the CBF and input
rows from the families of the chosen controller (:data:`CONTROLLERS`). :func:`build_qp`
evaluates those families once, for all agents, and returns a :class:`QPData`; both
:func:`solve_exact` (closed form, vectorised) and :class:`ClarabelQP` (cvxpy + Clarabel, the
readable reference) read the same :class:`QPData`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from . import constraints as C
from .errors import ScenarioError

__all__ = [
    "CONTROLLERS",
    "STATUS_NAMES",
    "ClarabelQP",
    "QPData",
    "QPSolution",
    "build_qp",
    "solve_exact",
]

#: Rows of each controller, in the paper's numbering: (row name, family). A family that
#: returns two values (the input bound) contributes two rows.
CONTROLLERS = {
    "clf": (("input (16)", C.input_bound),),
    "qp1": (
        ("exponential position CBF (14)", C.exponential_position_cbf),
        ("velocity CBF (15)", C.velocity_cbf),
        ("input (16)", C.input_bound),
    ),
    "qp2": (
        ("braking CBF h+ (18)", C.braking_cbf_plus),
        ("braking CBF h- (19)", C.braking_cbf_minus),
        ("velocity CBF (20)", C.velocity_cbf),
        ("input (21)", C.input_bound),
    ),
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
    names = []
    for name, family in CONTROLLERS[check_controller(controller)]:
        if family is C.input_bound:
            names += [f"{name} upper", f"{name} lower"]
        else:
            names.append(name)
    return tuple(names)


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
            Bounds of the feasible interval (``lower > upper`` when empty).
        rows_without_w_hold : ndarray of bool, shape (N,)
            False where a row with ``a == 0`` has ``b < 0`` (no ``w`` can help).
        """
        a, b = self.a, self.b
        has_w = a != 0.0
        root = -b / np.where(has_w, a, 1.0)
        lower = np.where(a > 0.0, root, -np.inf).max(axis=0)
        upper = np.where(a < 0.0, root, np.inf).min(axis=0)
        rows_without_w_hold = (has_w | (b >= 0.0)).all(axis=0)
        return lower, upper, rows_without_w_hold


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
        Wall time per agent-QP in seconds (the exact solver's vectorised time divided by N).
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
    clf = C.clf_condition(w01, s)  # shape (2, N): values at w = 0 and w = 1
    values = []
    for _, family in CONTROLLERS[controller]:
        out = family(w01, s)
        if isinstance(out, tuple):
            values.extend(out)
        else:
            values.append(out)
    v = np.array(values)  # (R, 2, N)
    b = v[:, 0]
    return QPData(
        clf_a=clf[1] - clf[0], clf_b=clf[0], a=v[:, 1] - b, b=b,
        slack_weight=slack_weight, row_names=row_names(controller),
    )


def unconstrained_minimiser(clf_a, clf_b, slack_weight):
    r"""Minimiser of :math:`w^2 + c\max(0, a w + b)^2` over all ``w``.

    It is 0 when :math:`b \le 0`, else :math:`-c\,a\,b/(1 + c\,a^2)` (spec §5).

    Parameters
    ----------
    clf_a, clf_b : ndarray, shape (N,)
        CLF row coefficients.
    slack_weight : float
        ``c``.

    Returns
    -------
    ndarray, shape (N,)
    """
    c = slack_weight
    return np.where(clf_b > 0.0, -c * clf_a * clf_b / (1.0 + c * clf_a * clf_a), 0.0)


def solve_exact(qp: QPData):
    r"""Solve every agent's QP in closed form (spec §5).

    .. math::

        w_i^* = \operatorname{clip}(w_i^0, l_i, u_i), \qquad
        \delta_i^* = \max(0, a^{\rm clf}_i w_i^* + b^{\rm clf}_i)

    The objective :math:`w^2 + c\max(0, a w + b)^2` is convex in the scalar ``w``, so its
    minimiser over the interval :math:`[l_i, u_i]` is the clipped unconstrained minimiser.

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
    lower, upper, rows_ok = qp.interval()
    feasible = (lower <= upper) & rows_ok
    w = np.minimum(np.maximum(unconstrained_minimiser(qp.clf_a, qp.clf_b, qp.slack_weight),
                              lower), upper)
    delta = np.maximum(0.0, qp.clf_a * w + qp.clf_b)
    status = (~feasible).astype(np.int8)  # OPTIMAL = 0, INFEASIBLE = 1
    return w, delta, status, lower, upper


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


class ClarabelQP:
    r"""One agent's QP as a cvxpy problem, compiled once, solved with Clarabel.

    .. math::

        \min_{w,\delta}\; w^2 + c\,\delta^2 \quad\text{s.t.}\quad
        a^{\rm clf} w + b^{\rm clf} \le \delta, \qquad a w + b \ge 0

    The row coefficients are :class:`cvxpy.Parameter` objects (the problem is DPP), so a
    solve only updates numbers. Only status ``optimal`` is accepted as a solution: cvxpy can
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
        n_rows = len(row_names(controller))
        self.w = cp.Variable(name="w")
        self.delta = cp.Variable(name="delta")
        self.clf_a = cp.Parameter(name="clf_a")
        self.clf_b = cp.Parameter(name="clf_b")
        self.a = cp.Parameter(n_rows, name="a")
        self.b = cp.Parameter(n_rows, name="b")
        self.problem = cp.Problem(
            cp.Minimize(cp.square(self.w) + slack_weight * cp.square(self.delta)),
            [
                self.clf_a * self.w + self.clf_b <= self.delta,  # (13) / (17)
                self.a * self.w + self.b >= 0,                    # CBF and input rows
            ],
        )
        self.tolerances = dict(tolerances or {})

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
            Wall time of the solve call.
        """
        cp = self._cp
        self.clf_a.value = float(qp.clf_a[i])
        self.clf_b.value = float(qp.clf_b[i])
        self.a.value = qp.a[:, i]
        self.b.value = qp.b[:, i]
        start = time.perf_counter()
        try:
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
        """
        n = qp.clf_a.shape[0]
        w, delta, qp_time = np.empty(n), np.empty(n), np.empty(n)
        status = np.empty(n, dtype=np.int8)
        texts = []
        for i in range(n):
            w[i], delta[i], status[i], text, qp_time[i] = self.solve_agent(qp, i)
            texts.append(text)
        return w, delta, status, texts, qp_time
