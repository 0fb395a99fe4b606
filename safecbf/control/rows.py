r"""Each controller's rows: the CBF and input conditions one agent's QP keeps, and their registry.

A controller is a rows function of ``(w, s)`` — ``s`` an agent's
:class:`~safecbf.model.constraints.LocalInfo` — returning the values of its conditions, each
required ``>= 0``, built from the families of :mod:`safecbf.model.constraints` (QP1: (10), (8),
(9); QP2: (11), (12), (8), (9); QP2 held: (S1)-(S3), (9)). The CLF row (7) is common to all.
:data:`CONTROLLERS` lists them; a new controller is a rows function marked
:func:`~safecbf.model.constraints.jittable` added as ``Controller(rows, row_names)``, and every
solver then accepts its name.
"""

from __future__ import annotations

from typing import NamedTuple

from ..errors import ScenarioError
from ..model import constraints as C

__all__ = ["CONTROLLERS", "EQUATIONS", "Controller", "check_controller", "clf_rows",
           "constraint_names", "qp1_rows", "qp2_rows", "qp2_sd_conditions", "qp2_sd_rows",
           "row_names"]


@C.jittable
def clf_rows(w, s: C.LocalInfo):
    """Rows of the CLF-only controller: the input bound (16).

    Parameters
    ----------
    w : ndarray, float or cvxpy.Expression
        Transformed input (see :mod:`safecbf.model.constraints`).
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
    :func:`~safecbf.model.constraints.sampled_braking_plus_bound` and at least
    :func:`~safecbf.model.constraints.sampled_braking_minus_bound` (closed form), so that the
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
    upper, lower = C.sampled_input_bound(w, s)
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
    upper, lower = C.sampled_input_bound(w, s)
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


