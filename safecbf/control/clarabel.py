r"""The reference solver: one agent's QP as a cvxpy problem with Parameters, solved by Clarabel."""

from __future__ import annotations

import time
import warnings

import numpy as np

from .problem import INFEASIBLE, OPTIMAL, SOLVER_FAILURE, QPData
from .rows import constraint_names

__all__ = ["ClarabelQP"]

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
