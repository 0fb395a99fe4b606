r"""What an agent applies when its QP has no solution: the infeasibility policies.

``"midpoint"`` (the paper's runs) takes the middle of the empty interval the rows leave,
``"brake"`` decelerates at full authority, ``"raise"`` stops the run with
:class:`~safecbf.errors.InfeasibleStepError`. Every path (the closed form, Clarabel, the compiled
run) applies these same functions, so a policy gives the same input on each.
"""

from __future__ import annotations

import numpy as np

from ..model import constraints as C

__all__ = ["POLICIES", "fallback_input", "implied_slack", "infeasible_message"]

#: What to apply when an agent's QP has no solution (the paper's runs use ``"midpoint"``).
POLICIES = ("midpoint", "brake", "raise")

@C.jittable
def fallback_input(policy, lower, upper, x2, w_max):
    r"""Input applied where the QP has no solution (policy 0 ``"midpoint"``, 1 ``"brake"``).

    .. math::

        w^{\rm mid} = \operatorname{clip}\big(\tfrac{l + u}{2}, -q g, q g\big), \qquad
        w^{\rm brake} = -q g\,\operatorname{sgn}(x_2)

    Parameters
    ----------
    policy : int
        Index in :data:`POLICIES` (0 midpoint, 1 brake).
    lower, upper : float or ndarray
        The (empty) interval of ``w``.
    x2 : float or ndarray
        Velocity.
    w_max : float or ndarray
        The input bound :math:`q g`.

    Returns
    -------
    float or ndarray
    """
    if policy == 0:
        return np.minimum(np.maximum(0.5 * (lower + upper), -w_max), w_max)
    return -w_max * np.sign(x2)


@C.jittable
def implied_slack(clf_a, clf_b, w):
    r"""Return the CLF slack an input implies, :math:`\max(0, a^{\rm clf} w + b^{\rm clf})`.

    Parameters
    ----------
    clf_a, clf_b : float or ndarray
        CLF row.
    w : float or ndarray
        Input.

    Returns
    -------
    float or ndarray
    """
    return np.maximum(0.0, clf_a * w + clf_b)


def infeasible_message(controller: str, t: float, agents: list, lower, upper) -> str:
    """Return the message of :class:`~safecbf.errors.InfeasibleStepError` (both paths).

    Parameters
    ----------
    controller : str
        Controller name.
    t : float
        Time of the step.
    agents : list of int
        Zero-based indices of the infeasible agents.
    lower, upper : ndarray, shape (N,)
        The intervals.

    Returns
    -------
    str
    """
    return (f"t = {t:g} s: {controller} is infeasible for agent(s) "
            f"{[i + 1 for i in agents]} (indices {agents}): the rows allow "
            f"w in [{lower[agents[0]]:.6g}, {upper[agents[0]]:.6g}] for the first")

