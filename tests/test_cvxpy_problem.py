"""The families as a cvxpy problem: the closed form's QP, named as the paper numbers it."""

import re

import numpy as np
import pytest

from safecbf import ScenarioError, solve_step
from safecbf.control.clarabel import ClarabelQP
from safecbf.control.problem import INFEASIBLE, OPTIMAL
from safecbf.control.reference import cvxpy_problem
from safecbf.control.rows import CONTROLLERS, Controller, constraint_names
from safecbf.control.step import CLARABEL_TOLERANCES
from safecbf.model import constraints as C


def random_states(scenario, n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (rng.uniform(-1.1, 1.1, 5) * scenario.p, rng.uniform(-1.1, 1.1, 5) * scenario.v,
               rng.uniform(0.0, scenario.T))


@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2"])
def test_cvxpy_problem_equals_the_closed_form(fig3, controller):
    """Same rows, same verdict, same optimum; only status "optimal" counts as a solution."""
    import cvxpy as cp

    n_optimal = n_infeasible = n_failed = 0
    for x1, x2, t in random_states(fig3, 30, seed={"clf": 11, "qp1": 12, "qp2": 13}[controller]):
        exact = solve_step(fig3, controller, t, x1, x2)
        for i in range(fig3.n_agents):
            prob = cvxpy_problem(fig3, controller, i, x1, x2, t)
            a = np.r_[exact.qp.clf_a[i], exact.qp.a[:, i]]
            b = np.r_[exact.qp.clf_b[i], exact.qp.b[:, i]]
            got = np.array(list(prob.coefficients.values()))
            np.testing.assert_allclose(got[:, 0], a, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(got[:, 1], b, rtol=1e-12, atol=1e-12)
            prob.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
            if prob.status == cp.OPTIMAL:
                assert exact.status[i] == OPTIMAL, (x1, x2, t, i)
                assert abs(prob.w.value - exact.w[i]) <= 1e-6
                assert abs(prob.delta.value - exact.delta[i]) <= 1e-6
                n_optimal += 1
            elif prob.status == cp.INFEASIBLE:
                assert exact.status[i] == INFEASIBLE, (x1, x2, t, i)
                n_infeasible += 1
            else:  # user_limit, optimal_inaccurate: never a solution
                n_failed += 1
    assert n_optimal > 60 and n_failed <= 2
    if controller == "qp1":
        assert n_infeasible > 5


def test_the_problem_prints_as_the_paper_writes_it(fig3):
    x1 = np.array([2.0, 0.5, 0.0, -0.5, -1.0])
    x2 = np.array([0.6, 0.0, 0.1, 0.0, 0.0])
    prob = cvxpy_problem(fig3, "qp2", 0, x1, x2, 1.0)
    text = str(prob)
    assert list(prob.named) == list(constraint_names("qp2"))
    assert constraint_names("qp2") == ("(7)/(17) <= delta", "(11)/(18) >= 0", "(12)/(19) >= 0",
                                       "(8)/(20) >= 0", "(9)/(21) upper >= 0",
                                       "(9)/(21) lower >= 0")
    for name in prob.named:
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(name))
        assert line.rstrip().endswith("<= delta" if "delta" in name else ">= 0"), line
    assert "minimise    w^2 + 1 delta^2" in text
    assert not re.search(r"\d\.\d{5,}", text), text  # rounded coefficients
    assert "+ -" not in text and "agent 1" in text
    assert constraint_names("qp1")[1:3] == ("(10)/(14) >= 0", "(8)/(15) >= 0")


def test_the_clarabel_reference_is_the_same_problem_with_parameters(fig3):
    """Same constraints in the same order under the same names; its Parameters take the
    coefficients of the families' problem; DPP, so cvxpy compiles it once."""
    x1, x2, t = next(random_states(fig3, 1, seed=5))
    exact = solve_step(fig3, "qp2", t, x1, x2)
    ref = ClarabelQP("qp2", fig3.slack_weight, CLARABEL_TOLERANCES)
    assert ref.problem.is_dpp() and list(ref.named) == list(constraint_names("qp2"))
    for i in range(fig3.n_agents):
        prob = cvxpy_problem(fig3, "qp2", i, x1, x2, t)
        ref.load(exact.qp, i)
        params = [(ref.clf_a.value, ref.clf_b.value)] + list(zip(ref.a.value, ref.b.value,
                                                                 strict=True))
        np.testing.assert_allclose(np.array(params), np.array(list(prob.coefficients.values())),
                                   rtol=1e-12, atol=1e-12)


@C.jittable
def squared_rows(w, s):
    upper, lower = C.input_bound(w, s)
    return (upper, lower, 4.0 - w**2)   # not affine: a user's mistake


def numpy_rows(w, s):
    upper, lower = C.input_bound(w, s)
    return (upper, lower, 4.0 - np.abs(w))


def test_a_family_that_is_not_affine_is_refused(fig3, monkeypatch):
    monkeypatch.setitem(CONTROLLERS, "squared", Controller(squared_rows, ("up", "lo", "disc")))
    with pytest.raises(ScenarioError, match=r"controller 'squared': constraint 'disc >= 0' is "
                                            r"concave in w, not affine"):
        cvxpy_problem(fig3, "squared", 0, fig3.x1_0, fig3.x2_0, 0.0)
    monkeypatch.setitem(CONTROLLERS, "numpy", Controller(numpy_rows, ("up", "lo", "abs")))
    with pytest.raises(ScenarioError, match=r"controller 'numpy': a row calls a NumPy function "
                                            r"on w"):
        cvxpy_problem(fig3, "numpy", 0, fig3.x1_0, fig3.x2_0, 0.0)


def test_bad_arguments_are_named(fig3):
    with pytest.raises(ScenarioError, match=r"agent = 5, expected"):
        cvxpy_problem(fig3, "qp2", 5, fig3.x1_0, fig3.x2_0)
    with pytest.raises(ScenarioError, match=r"x1 has shape \(4,\)"):
        cvxpy_problem(fig3, "qp2", 0, fig3.x1_0[:4], fig3.x2_0)
    with pytest.raises(ScenarioError, match=r"controller = 'qp3'"):
        cvxpy_problem(fig3, "qp3", 0, fig3.x1_0, fig3.x2_0)
