r"""The exact solver: the closed form of one agent's QP (mathematics §5), compiled.

With one decision variable the rows leave an interval of ``w``; the QP's solution is the
CLF-optimal input clipped into it (:func:`closed_form`), with a rounding allowance that keeps
a row computed at ``w = 0`` and ``w = 1`` from declaring a feasible QP empty
(:func:`solve_agent_qp`). :func:`solve_exact` applies it to a
:class:`~safecbf.control.problem.QPData`.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.extending import register_jitable

from ..model import constraints as C
from .problem import INFEASIBLE, OPTIMAL, QPData

__all__ = ["ROUNDING_ALLOWANCE", "closed_form", "interval", "row_allowance",
           "solve_agent_qp", "solve_exact", "within_allowance"]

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


def interval(qp: QPData):
    """Interval of ``w`` allowed by the rows of ``qp``, and whether every ``w``-free row holds.

    Parameters
    ----------
    qp : QPData
        Rows of all agents.

    Returns
    -------
    lower, upper : ndarray, shape (N,)
        Bounds of the feasible interval as computed. ``lower > upper`` by no more than
        the rows' rounding allowance still counts as feasible (see
        :func:`solve_agent_qp`): ask :func:`solve_exact` for the verdict.
    rows_without_w_hold : ndarray of bool, shape (N,)
        False where a row with ``a == 0`` has ``b < 0`` (no ``w`` can help).
    """
    _, _, _, lower, upper, rows_hold = _solve_arrays(qp)
    return lower, upper, rows_hold
