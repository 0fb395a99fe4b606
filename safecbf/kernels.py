r"""The exact solver's fast path: one compiled call per control step.

At every step :class:`~safecbf.control.StepController` needs, for all N agents, the desired
velocity (3), the CLF row (7), the controller's CBF and input rows and the closed-form
solution of mathematics §5 (``reports/mathematics.md``). Done with numpy on arrays of shape
(N,) that is about a hundred small array operations, and for a team of five robots their
fixed cost (about half a microsecond each) dominates. The step kernel does the same work in
one call compiled by Numba, looping over the agents in machine code.

It computes nothing of its own: every number comes from the functions a reader finds in the
paper's order, compiled from the same source,

* :func:`safecbf.constraints.desired_velocity` (3),
* :func:`safecbf.constraints.clf_condition` (7) and the controller's rows
  (:func:`safecbf.qp.qp2_rows` and so on), evaluated at ``w = 0`` and ``w = 1`` to get the
  affine coefficients, as :func:`safecbf.qp.build_qp` does with arrays,
* :func:`safecbf.qp.solve_agent_qp`, the closed-form solution that
  :func:`safecbf.qp.solve_exact` also applies.

The tests hold this path to :func:`~safecbf.qp.build_qp` + :func:`~safecbf.qp.solve_exact`
(and those to cvxpy + Clarabel). A kernel compiles when first asked for (about a second for
the first controller in a process, half that for the others), before any step is timed.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from numba import njit, types
from numba.core.errors import NumbaError

from . import constraints as C
from .errors import ScenarioError
from .qp import CONTROLLERS, INFEASIBLE, OPTIMAL, check_controller, solve_agent_qp

__all__ = ["PER_AGENT", "SCALARS", "step_kernel"]

#: Rows of the ``per_agent`` argument of a step kernel, shape (6, N).
PER_AGENT = ("p", "v", "w_max", "alpha", "f_hat", "gamma")
#: Entries of the ``scalars`` argument of a step kernel, shape (9,).
SCALARS = ("k1", "k2", "eps", "lam", "rho1", "rho2", "rho3", "rho4", "slack_weight")


# Arguments are typed read-only so that one compiled version serves every caller, including
# the frozen arrays of a Scenario; compiling for this signature happens at definition.
_VECTOR = types.Array(types.float64, 1, "C", readonly=True)
_MATRIX = types.Array(types.float64, 2, "C", readonly=True)
_STEP_SIGNATURE = (_VECTOR, _VECTOR, _VECTOR, _VECTOR, _MATRIX, _VECTOR)


def _make_step_kernel(rows, n_rows):
    @njit(_STEP_SIGNATURE)
    def step(xi, xi_dot, x1, x2, per_agent, scalars):
        k1, k2, eps, lam, rho1, rho2, rho3, rho4, c = (
            scalars[0], scalars[1], scalars[2], scalars[3], scalars[4], scalars[5],
            scalars[6], scalars[7], scalars[8])
        n = x1.shape[0]
        clf_a, clf_b = np.empty(n), np.empty(n)
        a, b = np.empty((n_rows, n)), np.empty((n_rows, n))
        w, delta, lower, upper = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        status = np.empty(n, dtype=np.int8)
        for i in range(n):
            x_d2, xdot_d2 = C.desired_velocity(xi[i], xi_dot[i], k1, k2, eps)
            s = C.LocalInfo(x1[i], x2[i], x_d2, xdot_d2, per_agent[0, i], per_agent[1, i],
                            per_agent[2, i], per_agent[3, i], per_agent[4, i],
                            per_agent[5, i], lam, rho1, rho2, rho3, rho4)
            clf_b[i] = C.clf_condition(0.0, s)
            clf_a[i] = C.clf_condition(1.0, s) - clf_b[i]
            at0, at1 = rows(0.0, s), rows(1.0, s)
            for k in range(n_rows):
                b[k, i] = at0[k]
                a[k, i] = at1[k] - at0[k]
            w[i], delta[i], ok, lower[i], upper[i], _ = solve_agent_qp(
                clf_a[i], clf_b[i], a[:, i], b[:, i], c)
            status[i] = OPTIMAL if ok else INFEASIBLE
        return clf_a, clf_b, a, b, w, delta, status, lower, upper

    return step


@cache
def _compiled(rows, n_rows, controller):
    try:
        return _make_step_kernel(rows, n_rows)
    except NumbaError as exc:
        said = str(exc).strip().splitlines()
        raise ScenarioError(
            f"controller {controller!r}: its rows function {rows.__name__!r} cannot be compiled "
            "for the exact solver; decorate it, and every function it calls, with "
            "safecbf.constraints.jittable and use only operations Numba supports, or use "
            f"solver='clarabel' (Numba: {' '.join(said[:2])})", parameter="controller",
        ) from exc


def step_kernel(controller: str):
    r"""Return the compiled step of ``controller``: local information in, all QPs solved.

    .. math::

        \xi_i, \dot\xi_i \;\mapsto\; x^d_{i2}, \dot x^d_{i2} \;\mapsto\;
        (a^{\rm clf}_i, b^{\rm clf}_i, a_{ki}, b_{ki}) \;\mapsto\; (w_i^*, \delta_i^*)

    Parameters
    ----------
    controller : str
        A key of :data:`~safecbf.qp.CONTROLLERS`: the paper's ``"clf"``, ``"qp1"``,
        ``"qp2"``, or a controller you added there.

    Returns
    -------
    callable
        ``step(xi, xi_dot, x1, x2, per_agent, scalars)``, all C-contiguous float64 arrays:
        ``xi, xi_dot, x1, x2`` of shape (N,), ``per_agent`` of shape (6, N) (rows
        :data:`PER_AGENT`) and ``scalars`` of shape (9,) (:data:`SCALARS`). It returns
        ``clf_a, clf_b`` (N,), ``a, b`` (R, N), ``w, delta`` (N,), ``status`` (N,) int8 and
        ``lower, upper`` (N,).

    Raises
    ------
    ScenarioError
        If the controller's rows function cannot be compiled (not marked
        :func:`~safecbf.constraints.jittable`, or using what Numba does not support).
    """
    ctrl = CONTROLLERS[check_controller(controller)]
    # cached by the rows function itself, so that a controller registered again under the
    # same name gets its own kernel
    return _compiled(ctrl.rows, len(ctrl.row_names), controller)
