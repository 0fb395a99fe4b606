r"""One agent's QP as data: the affine rows of every agent at one instant, and the solution type.

Each agent solves

.. math::

    \min_{w_i,\,\delta_i}\; w_i^2 + c\,\delta_i^2 \quad\text{s.t.}\quad
    a^{\rm clf}_i w_i + b^{\rm clf}_i \le \delta_i, \qquad
    a_{ki} w_i + b_{ki} \ge 0 \;\; (k = 1..R)

:func:`build_qp` evaluates the CLF row (7) and the controller's rows
(:mod:`safecbf.control.rows`) once, for all agents, and returns a :class:`QPData`; every
solver of :data:`safecbf.control.solvers.SOLVERS` reads it and returns a :class:`QPSolution`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ScenarioError
from ..model import constraints as C
from .rows import CONTROLLERS, check_controller, qp2_sd_rows

__all__ = ["INFEASIBLE", "OPTIMAL", "SOLVER_FAILURE", "STATUS_NAMES", "QPData", "QPSolution",
           "active_rows", "build_qp"]

#: ``QPSolution.status`` codes.
OPTIMAL, INFEASIBLE, SOLVER_FAILURE = 0, 1, 2
STATUS_NAMES = ("optimal", "infeasible", "solver_failure")

_W01 = np.array([[0.0], [1.0]])  # evaluate every family at w = 0 and w = 1 in one pass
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


