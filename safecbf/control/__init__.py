"""One control step: each agent's QP built from the families, solved, or declared infeasible.

Read in this order:

* :mod:`~safecbf.control.rows` — each controller's CBF and input rows, and their registry;
* :mod:`~safecbf.control.problem` — one instant's QPs as data
  (:class:`~safecbf.control.problem.QPData`) and the solution type;
* :mod:`~safecbf.control.exact` — the closed form (the fast, exact solver);
* :mod:`~safecbf.control.clarabel` — cvxpy + Clarabel on the same data (the reference solver);
* :mod:`~safecbf.control.policies` — the infeasibility policies;
* :mod:`~safecbf.control.codegen` and :mod:`~safecbf.control.compiled` — the compiled step;
* :mod:`~safecbf.control.step` — :class:`~safecbf.control.step.StepController` and
  :func:`~safecbf.control.step.solve_step`: local information -> QP -> input;
* :mod:`~safecbf.control.reference` — one agent's QP as a readable cvxpy problem.

Imports only from :mod:`safecbf.model` below it.
"""
