"""The exact QP in R^m (control.active_set) against cvxpy + Clarabel, an enumeration, exact.py.

Each problem: minimise |w|^2 + c delta^2 subject to clf_a . w + clf_b <= delta and
A w + b >= 0, with w in R^m (m = 1, 2, 3) and 0-6 rows. The reference is cvxpy + Clarabel at
the tolerances of the library's reference solver (only status 'optimal' is a solution); for
m = 1 also the families' own cvxpy problem (cvxpy_problem) and today's closed form (exact.py).
"""

import itertools
import math

import numpy as np
import pytest
from numba import njit

from safecbf import cvxpy_problem
from safecbf.control import active_set as AS
from safecbf.control.exact import row_allowance as exact_allowance
from safecbf.control.exact import solve_agent_qp
from safecbf.control.problem import INFEASIBLE, OPTIMAL, SOLVER_FAILURE
from safecbf.control.step import CLARABEL_TOLERANCES
from safecbf.errors import ScenarioError

W_TOL = 1e-8  # the tolerance on w against Clarabel


# --------------------------------------------------------------------------- references
class Reference:
    """cvxpy + Clarabel with Parameters, one compiled problem per (m, R)."""

    def __init__(self):
        import cvxpy as cp

        self.cp = cp
        self.problems = {}

    def _problem(self, m, n_rows):
        cp = self.cp
        key = (m, n_rows)
        if key not in self.problems:
            w, d = cp.Variable(m), cp.Variable()
            ca, cb = cp.Parameter(m), cp.Parameter()
            c = cp.Parameter(nonneg=True)
            cons = [ca @ w + cb <= d]
            params = [ca, cb, c]
            if n_rows:
                A, b = cp.Parameter((n_rows, m)), cp.Parameter(n_rows)
                cons.append(A @ w + b >= 0)
                params += [A, b]
            prob = cp.Problem(cp.Minimize(cp.sum_squares(w) + c * cp.square(d)), cons)
            self.problems[key] = (prob, w, d, params)
        return self.problems[key]

    def solve(self, clf_a, clf_b, A, b, c):
        """Return (w, delta, status, cvxpy's status text)."""
        cp = self.cp
        prob, w, d, params = self._problem(len(clf_a), len(b))
        for par, val in zip(params, (clf_a, clf_b, c, A, b), strict=False):
            par.value = np.asarray(val, dtype=float)
        try:
            prob.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
            text = prob.status
        except cp.error.SolverError as exc:
            text = f"solver_error: {exc}"
        if text == cp.OPTIMAL:
            return np.array(w.value, dtype=float), float(d.value), OPTIMAL, text
        return None, None, INFEASIBLE if text == cp.INFEASIBLE else SOLVER_FAILURE, text


@pytest.fixture(scope="module")
def reference():
    return Reference()


def enumerate_active_sets(clf_a, clf_b, A, b, c):
    """Every independent set of at most m + 1 rows: the optimum is the feasible KKT point.

    In y = (w, sqrt(c) delta) the QP is the nearest point of a polyhedron to the origin; each
    candidate set S gives y = N_S u with N_S^T y = -o_S; it is the optimum if u >= 0 and y meets
    every row. Returns (w, delta) or None when no set qualifies (the rows are empty).
    """
    m, n_rows = len(clf_a), len(b)
    isc = 1.0 / math.sqrt(c)
    normals = np.vstack([np.column_stack([A.reshape(n_rows, m), np.zeros(n_rows)]),
                         np.append(-clf_a, isc)])
    offsets = np.append(b, -clf_b)
    keep = [k for k in range(n_rows + 1) if np.any(normals[k] != 0.0)]
    if any(np.all(A[k] == 0.0) and b[k] < 0 for k in range(n_rows)):
        return None
    scale = 1.0 + np.abs(offsets).max()
    for size in range(0, m + 2):
        for subset in itertools.combinations(keep, size):
            N = normals[list(subset)].T  # (m+1, size)
            if size:
                G = N.T @ N
                if np.linalg.matrix_rank(G, tol=1e-10 * np.abs(G).max()) < size:
                    continue
                u = np.linalg.solve(G, -offsets[list(subset)])
                y = N @ u
            else:
                u, y = np.zeros(0), np.zeros(m + 1)
            if np.all(u >= -1e-10 * scale) and \
                    np.all(normals @ y + offsets >= -1e-9 * scale * (1 + np.abs(y).sum())):
                return y[:m], y[m] * isc
    return None


# --------------------------------------------------------------------------- random problems
def random_problem(rng, m, n_rows, kind):
    """One QP: 'random' rows, 'feasible' by construction or 'infeasible' by a Farkas combination."""
    clf_a = rng.normal(size=m) * rng.choice([0.3, 1.0, 3.0])
    clf_b = rng.normal() * 3.0
    c = float(rng.choice([0.1, 1.0, 10.0]))
    A = rng.normal(size=(n_rows, m))
    if kind == "random":
        b = rng.normal(size=n_rows) * 2.0
    elif kind == "feasible":  # rows through or around a point; some tight there
        w_star = rng.normal(size=m) * 2.0
        slack = np.where(rng.random(n_rows) < 0.4, 0.0, rng.exponential(1.0, n_rows))
        b = -A @ w_star + slack
    else:  # infeasible: k rows with sum lam_j A_j = 0 and sum lam_j b_j < 0
        k = int(rng.integers(2, min(n_rows, m + 1) + 1))
        lam = rng.uniform(0.2, 2.0, k)
        A[k - 1] = -(lam[:k - 1] @ A[:k - 1]) / lam[k - 1]
        b = rng.normal(size=n_rows) * 2.0
        b[k - 1] -= (lam[:k] @ b[:k] + rng.uniform(0.05, 2.0)) / lam[k - 1]
        order = rng.permutation(n_rows)
        A, b = A[order], b[order]
    return clf_a, float(clf_b), A, b, c


def problems(seed=0, per=6):
    rng = np.random.default_rng(seed)
    out = []
    for m in (1, 2, 3):
        for n_rows in range(7):
            kinds = ["random", "feasible"] + (["infeasible"] if n_rows >= 2 else [])
            for kind in kinds:
                for _ in range(per):
                    out.append((m, n_rows, kind, random_problem(rng, m, n_rows, kind)))
    return out


PROBLEMS = problems()


def check_solution(prob, sol, tol=1e-12):
    """KKT conditions to ``tol`` where optimal; where infeasible, a certificate of it."""
    res = AS.kkt_residuals(*prob, sol)
    if sol.status == OPTIMAL:
        assert max(res.values()) <= tol, res
    else:
        assert sol.status == INFEASIBLE
        assert res["certificate"] <= 1e-12 and res["gap"] < -1e-12, res


# --------------------------------------------------------------------------- against Clarabel
def test_matches_clarabel_on_random_problems(reference):
    assert len(PROBLEMS) > 300
    counts = {OPTIMAL: 0, INFEASIBLE: 0, SOLVER_FAILURE: 0}
    worst = 0.0
    for m, n_rows, kind, prob in PROBLEMS:
        sol = AS.solve(*prob)
        w_ref, d_ref, s_ref, text = reference.solve(*prob)
        counts[s_ref] += 1
        if s_ref == SOLVER_FAILURE:  # no verdict from Clarabel: never counted as one
            continue
        assert sol.status == s_ref, (m, n_rows, kind, sol, text)
        if kind == "infeasible":
            assert sol.status == INFEASIBLE
        if kind == "feasible":
            assert sol.status == OPTIMAL
        check_solution(prob, sol)
        if s_ref == OPTIMAL:
            err = np.abs(sol.w - w_ref).max()
            worst = max(worst, err)
            assert err <= W_TOL, (m, n_rows, kind, sol, w_ref, d_ref)
            # Clarabel's delta is the less accurate where its weight c is small (seen:
            # 1.7e-8 off at c = 0.1, with this solution's KKT residuals below 1e-12)
            assert abs(sol.delta - d_ref) <= 1e-7, (sol, d_ref)
    assert counts[SOLVER_FAILURE] <= 3, counts
    assert counts[OPTIMAL] > 200 and counts[INFEASIBLE] > 60, counts
    print(f"\nagainst Clarabel: {counts}, largest |w - w_ref| {worst:.1e}")


def test_matches_enumeration_of_active_sets():
    for m, n_rows, kind, prob in PROBLEMS:
        sol = AS.solve(*prob)
        ref = enumerate_active_sets(*prob)
        if ref is None:
            assert sol.status == INFEASIBLE, (m, n_rows, kind, sol)
            continue
        assert sol.status == OPTIMAL, (m, n_rows, kind, sol)
        np.testing.assert_allclose(sol.w, ref[0], rtol=0, atol=1e-9)
        assert sol.delta == pytest.approx(ref[1], abs=1e-9)


@njit
def compiled_caller(clf_a, clf_b, A, b, c):
    """A user's compiled loop calling the solver (no Python object inside)."""
    work, act = np.zeros((14, 4)), np.zeros(4, dtype=np.int64)
    w, lam = np.zeros((A.shape[0], A.shape[2])), np.zeros((A.shape[0], A.shape[1]))
    status = np.zeros(A.shape[0], dtype=np.int64)
    for i in range(A.shape[0]):
        _, _, status[i], _ = AS.solve_agent_into(clf_a[i], clf_b[i], A[i], b[i], c, w[i],
                                                 lam[i], work, act)
    return w, status


def test_batch_equals_one_by_one_and_runs_inside_compiled_code():
    rng = np.random.default_rng(5)
    for m in (1, 2, 3):
        items = [random_problem(rng, m, 4, kind) for kind in ("random", "feasible",
                                                              "infeasible") * 5]
        c = 1.0
        clf_a = np.array([p[0] for p in items])
        clf_b = np.array([p[1] for p in items])
        A = np.array([p[2] for p in items])
        b = np.array([p[3] for p in items])
        batch = AS.solve_batch(clf_a, clf_b, A, b, c)
        for i in range(len(items)):
            one = AS.solve(clf_a[i], clf_b[i], A[i], b[i], c)
            assert one.status == batch.status[i]
            assert np.array_equal(one.w, batch.w[i]) and one.delta == batch.delta[i]
            assert np.array_equal(one.lam, batch.lam[i])
        w, status = compiled_caller(clf_a, clf_b, A, b, c)
        assert np.array_equal(w, batch.w) and np.array_equal(status, batch.status)


# --------------------------------------------------------------------------- degenerate rows
def solve2(rows, clf_a=(1.0, 0.5), clf_b=2.0, c=1.0):
    A = np.array([r[:-1] for r in rows], dtype=float).reshape(len(rows), len(clf_a))
    b = np.array([r[-1] for r in rows], dtype=float)
    prob = (np.array(clf_a, dtype=float), float(clf_b), A, b, float(c))
    sol = AS.solve(*prob)
    check_solution(prob, sol)
    return sol, prob


def test_no_rows_is_the_clf_optimum():
    # unconstrained: w = -c b a / (1 + c |a|^2) where the CLF row binds
    sol, _ = solve2([])
    a, bc = np.array([1.0, 0.5]), 2.0
    np.testing.assert_allclose(sol.w, -bc * a / (1 + a @ a), rtol=1e-15)
    assert sol.delta == pytest.approx(a @ sol.w + bc, rel=1e-14)
    sol, _ = solve2([], clf_b=-1.0)
    assert sol.status == OPTIMAL and np.all(sol.w == 0.0) and sol.delta == 0.0


def test_zero_rows():
    base, _ = solve2([(1.0, 0.0, 1.0)])
    for b0 in (0.0, 3.0):  # a = 0, b >= 0: always holds, changes nothing
        sol, _ = solve2([(0.0, 0.0, b0), (1.0, 0.0, 1.0)])
        assert sol.status == OPTIMAL and np.array_equal(sol.w, base.w)
        assert sol.lam[0] == 0.0
    sol, prob = solve2([(1.0, 0.0, 1.0), (0.0, 0.0, -1e-300)])  # a = 0, b < 0: never holds
    assert sol.status == INFEASIBLE and sol.lam.tolist() == [0.0, 1.0]


def test_duplicate_rows_give_the_single_rows_answer(reference):
    # the CLF optimum (-0.8, -0.4) violates w1 >= -0.2; the same row three times
    one, _ = solve2([(1.0, 0.0, 0.2)])
    for copies in (2, 3, 5):
        sol, prob = solve2([(1.0, 0.0, 0.2)] * copies + [(0.0, 1.0, 10.0)])
        assert sol.status == OPTIMAL
        np.testing.assert_allclose(sol.w, one.w, rtol=0, atol=1e-15)
        assert sol.lam[:copies].sum() == pytest.approx(one.lam[0], rel=1e-13)
        w_ref, _, s_ref, _ = reference.solve(*prob)
        assert s_ref == OPTIMAL and np.abs(sol.w - w_ref).max() <= W_TOL


def test_parallel_rows(reference):
    # same direction, different constants: the tighter one decides
    tight, _ = solve2([(1.0, 0.0, 0.1)])
    sol, prob = solve2([(1.0, 0.0, 0.3), (2.0, 0.0, 0.2), (3.0, 0.0, 0.9)])
    np.testing.assert_allclose(sol.w, tight.w, rtol=0, atol=1e-15)
    assert sol.lam[0] == 0.0 and sol.lam[2] == 0.0 and sol.lam[1] > 0.0
    # opposite directions: a slab (feasible, also of width zero) or empty
    for width, expect in ((1.0, OPTIMAL), (0.0, OPTIMAL), (-1e-3, INFEASIBLE)):
        sol, prob = solve2([(1.0, 1.0, -1.0), (-2.0, -2.0, 2.0 + 2.0 * width)])
        assert sol.status == expect, (width, sol)
        w_ref, _, s_ref, _ = reference.solve(*prob)
        assert s_ref == expect
        if expect == OPTIMAL:
            assert np.abs(sol.w - w_ref).max() <= W_TOL
            assert sol.w.sum() == pytest.approx(1.0, abs=1e-15)  # on the slab's near side
        else:
            assert sol.lam[0] > 0 and sol.lam[1] > 0


def test_three_rows_through_one_vertex(reference):
    # 2-D: three rows tight at (1, -2), the optimum there; and with the box of m = 3
    rows = [(1.0, 0.0, -1.0), (0.0, -1.0, -2.0), (1.0, -1.0, -3.0)]
    sol, prob = solve2(rows, clf_a=(1.0, 1.0), clf_b=-5.0)
    np.testing.assert_allclose(sol.w, [1.0, -2.0], rtol=0, atol=1e-15)
    w_ref, _, s_ref, _ = reference.solve(*prob)
    assert s_ref == OPTIMAL and np.abs(sol.w - w_ref).max() <= W_TOL
    box = [(*e, -1.0) for e in np.eye(3)] + [(1.0, 1.0, 1.0, -3.0), (1.0, 2.0, 0.0, -3.0)]
    sol, prob = solve2(box, clf_a=(0.0, 0.0, 0.0), clf_b=-1.0)
    np.testing.assert_allclose(sol.w, [1.0, 1.0, 1.0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("eps", [1e-3, 1e-6, 1e-9])
def test_near_parallel_rows(eps):
    # w1 >= 1 and w1 + eps w2 <= 1 - 2 eps: their vertex (1, -2), the optimum
    sol, _ = solve2([(1.0, 0.0, -1.0), (-1.0, -eps, 1.0 - 2.0 * eps)], clf_b=-1.0)
    np.testing.assert_allclose(sol.w, [1.0, -2.0], rtol=0, atol=1e-15 / eps)
    # the same rows 'w1 + eps w2 <= 1 - 2 eps' against w1 >= 1 + eps, w2 >= -1: empty
    sol, _ = solve2([(1.0, 0.0, -1.0 - eps), (-1.0, -eps, 1.0 - 2.0 * eps),
                     (0.0, 1.0, 1.0)], clf_b=-1.0)
    assert sol.status == INFEASIBLE


def test_non_finite_data_is_infeasible_as_in_exact():
    prob = (np.array([1.0]), 0.0, np.array([[1.0], [np.nan]]), np.array([0.0, 1.0]), 1.0)
    sol = AS.solve(*prob)
    assert sol.status == INFEASIBLE and not np.any(sol.lam)
    assert solve_agent_qp(1.0, 0.0, np.array([1.0, np.nan]), np.array([0.0, 1.0]), 1.0)[2] \
        is False
    for bad in (np.inf, -np.inf, np.nan):
        assert AS.solve([1.0, 0.0], bad, np.zeros((0, 2)), np.zeros(0), 1.0).status == \
            INFEASIBLE
    # a weight that is not > 0 is no verdict in compiled code, refused from Python
    w, lam = np.zeros(2), np.zeros(0)
    work, act = AS.workspace()
    assert AS.solve_agent_into(np.ones(2), 0.0, np.zeros((0, 2)), np.zeros(0), 0.0, w, lam,
                               work, act)[2] == SOLVER_FAILURE
    with pytest.raises(ScenarioError, match="slack_weight"):
        AS.solve([1.0], 0.0, [[1.0]], [0.0], -1.0)


def test_arguments_are_checked():
    with pytest.raises(ScenarioError, match="4 axes"):
        AS.solve(np.ones(4), 0.0, np.ones((1, 4)), np.ones(1), 1.0)
    with pytest.raises(ScenarioError, match="b: got shape"):
        AS.solve(np.ones(2), 0.0, np.ones((2, 2)), np.ones(3), 1.0)
    with pytest.raises(ScenarioError, match="a: got shape"):
        AS.solve(np.ones(2), 0.0, np.ones((2, 3)), np.ones(2), 1.0)
    with pytest.raises(ScenarioError, match="clf_b"):
        AS.solve_batch(np.ones((3, 2)), np.ones(2), np.ones((3, 1, 2)), np.ones((3, 1)), 1.0)


# --------------------------------------------------------------------------- m = 1: exact.py
def paper_qps(qps):
    """Each agent's one-axis QP of ``qps`` (QPData of 5 agents each), as the active set takes it."""
    return [(np.array([qp.clf_a[i]]), float(qp.clf_b[i]),
             np.ascontiguousarray(qp.a[:, i:i + 1]), qp.b[:, i].copy(), float(qp.slack_weight))
            for qp in qps for i in range(5)]


@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2", "qp2_sd"])
def test_one_axis_agrees_with_the_closed_form(fig3, controller, random_qps):
    n_infeasible = 0
    for clf_a, clf_b, A, b, c in paper_qps(random_qps(fig3, controller, 200, seed=11)):
        w, delta, feasible, _, _, _ = solve_agent_qp(clf_a[0], clf_b, A[:, 0], b, c)
        sol = AS.solve(clf_a, clf_b, A, b, c)
        assert sol.status == (OPTIMAL if feasible else INFEASIBLE), (clf_a, clf_b, A, b)
        n_infeasible += not feasible
        if feasible:
            assert sol.w[0] == pytest.approx(w, rel=1e-13, abs=1e-13)
            assert sol.delta == pytest.approx(delta, rel=1e-12, abs=1e-13)
    if controller == "qp1":
        assert n_infeasible > 50


@pytest.mark.parametrize("w_k", [0.3, 1.0 - 1e-9, -2.5, 40.0, 1e-3, 1e3])
@pytest.mark.parametrize("a_lo, a_up", [(1.7, -0.6), (0.01, -50.0)])
def test_one_axis_rounding_allowance_is_the_closed_forms(w_k, a_lo, a_up):
    """Bounds a few rounding errors apart: the verdict of exact.py's widened interval.

    The upper bound is moved below the lower one in 400 equal steps. exact.py turns
    infeasible where the gap passes the two bounds' allowances sigma; this solver at that
    edge or later by at most its loop's tolerance, 16u(|b_k| + |a_k| |y|) on the upper row at
    the lower bound, y = (w, sqrt(c) delta) (16u (|w_k| + |y|) in w), never earlier (the
    module's text).
    """
    A = np.array([[a_lo], [a_up]])
    b_lo, b_up0 = -a_lo * w_k, -a_up * w_k
    sigma = exact_allowance(a_lo, b_lo, w_k) / a_lo + exact_allowance(a_up, b_up0, w_k) / -a_up
    loop = AS.ALLOWANCE * (abs(w_k) + math.hypot(w_k, max(0.0, 0.3 * w_k - 1.0)))
    step = max(sigma, loop) / 100
    exact, ours = [], []
    for j in range(400):
        b = np.array([b_lo, b_up0 - j * step * -a_up])
        exact.append(bool(solve_agent_qp(0.3, -1.0, A[:, 0], b, 1.0)[2]))
        sol = AS.solve([0.3], -1.0, A, b, 1.0)
        ours.append(sol.status == OPTIMAL)
        if sol.status == OPTIMAL:  # within the rows' allowances and the loop's tolerance
            assert -b_lo / a_lo - sigma - loop <= sol.w[0] <= -b[1] / a_up + sigma + loop
        else:
            res = AS.kkt_residuals([0.3], -1.0, A, b, 1.0, sol)
            assert res["certificate"] <= 1e-15 and res["gap"] < 0.0, res
    edge, our_edge = exact.index(False), ours.index(False)
    assert exact == [True] * edge + [False] * (400 - edge)  # one edge each
    assert ours == [True] * our_edge + [False] * (400 - our_edge)
    assert abs(edge - 100 * sigma / max(sigma, loop)) <= 4  # exact.py: at the allowance
    assert edge - 1 <= our_edge <= edge + 110 * loop / max(sigma, loop) + 3


def test_a_box_of_one_point_is_feasible_whatever_the_clf_rows_size():
    """The loop's tolerance sees the whole iterate: the CLF row's slack included.

    Two bounds that meet at one point (each row's constant rounded from the same bound), a
    CLF row whose offset is far larger than the bound: exact.py finds the interval feasible,
    so must the active set. The iterate is solved from the CLF row too, so its w carries an
    error of the order of u |y| (y = (w, sqrt(c) delta)); a tolerance of the box row's own
    terms (u |b_k|) saw it as a violation, and the two parallel rows as a Farkas certificate
    whose gap was positive (the reproducer: 1.7 w - 0.0017 >= 0, -0.6 w + 0.0006 >= 0).
    """
    rng = np.random.default_rng(26)
    cases = [(1.7, -0.6, 1e-3, -0.5, 3.0, 1.0)]
    for _ in range(300):
        cases.append((10 ** rng.uniform(-2, 2), -(10 ** rng.uniform(-2, 2)),
                      rng.choice([-1, 1]) * 10 ** rng.uniform(-5, 1), rng.normal(),
                      rng.choice([-1, 1]) * 10 ** rng.uniform(-1, 3), 10 ** rng.uniform(-1, 2)))
    for a_lo, a_up, w_k, ca, cb, c in cases:
        A = np.array([[a_lo], [a_up]])
        b = np.array([-a_lo * w_k, -a_up * w_k])
        w, delta, ok, lo, up, _ = solve_agent_qp(ca, cb, A[:, 0], b, c)
        assert ok, (a_lo, a_up, w_k)  # exact.py: the bounds within their allowances
        sol = AS.solve([ca], cb, A, b, c)
        assert sol.status == OPTIMAL, (a_lo, a_up, w_k, ca, cb, c, sol)
        # w within the loop's tolerance of the point (in w: 16u (|w_k| + |y|)), delta its slack
        loop = AS.ALLOWANCE * (abs(w_k) + math.hypot(w, math.sqrt(c) * delta))
        assert abs(sol.w[0] - w) <= loop, (a_lo, a_up, w_k, ca, cb, c, sol.w[0] - w, loop)
        assert sol.delta == pytest.approx(max(0.0, ca * sol.w[0] + cb), rel=1e-14, abs=1e-300)


def test_row_allowance_is_exact_pys_for_one_axis():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = rng.normal(size=2) * 10 ** rng.uniform(-3, 3, 2)
        ours = AS.row_allowance(0, np.array([[a]]), np.array([b]))
        assert ours == exact_allowance(a, b, -b / a)


@pytest.mark.parametrize("controller", ["qp1", "qp2"])
def test_one_axis_against_clarabel_on_the_families_cvxpy_problem(fig3, controller):
    """The reference the issue names: cvxpy_problem (the families on a cvxpy variable)."""
    rng = np.random.default_rng({"qp1": 21, "qp2": 22}[controller])
    verdicts = {OPTIMAL: 0, INFEASIBLE: 0}
    for _ in range(40):
        x1 = rng.uniform(-1.1, 1.1, 5) * fig3.p
        x2 = rng.uniform(-1.1, 1.1, 5) * fig3.v
        agent, t = int(rng.integers(5)), float(rng.uniform(0, 20))
        prob = cvxpy_problem(fig3, controller, agent, x1, x2, t)
        (clf_a, clf_b), *rows = prob.coefficients.values()
        A = np.array([[r[0]] for r in rows])
        b = np.array([r[1] for r in rows])
        sol = AS.solve([clf_a], clf_b, A, b, fig3.slack_weight)
        prob.solve(solver="CLARABEL", **CLARABEL_TOLERANCES)
        if prob.status not in ("optimal", "infeasible"):
            continue
        ref = OPTIMAL if prob.status == "optimal" else INFEASIBLE
        assert sol.status == ref, (x1, x2, agent, t, prob.status)
        verdicts[ref] += 1
        if ref == OPTIMAL:
            assert abs(sol.w[0] - float(prob.w.value)) <= W_TOL
    assert verdicts[OPTIMAL] >= 20


# --------------------------------------------------------------------------- the box shortcut
def box_as_rows(lower, upper):
    """The box l <= w <= u as rows A w + b >= 0 (a finite side each)."""
    A, b = [], []
    for k in range(len(lower)):
        e = np.zeros(len(lower))
        e[k] = 1.0
        if math.isfinite(lower[k]):
            A.append(e)
            b.append(-lower[k])
        if math.isfinite(upper[k]):
            A.append(-e)
            b.append(upper[k])
    return np.array(A, dtype=float).reshape(len(b), len(lower)), np.array(b, dtype=float)


def box_by_bisection(clf_a, clf_b, lower, upper, c):
    """The box QP's minimiser written independently: its multiplier by bisection on
    mu = c max(0, a . clip(-mu a, l, u) + b), which has one root."""
    def g(mu):
        return max(0.0, float(clf_a @ np.clip(-mu * clf_a, lower, upper)) + clf_b)

    lo, hi = 0.0, 1.0
    while hi < c * g(hi):
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid < c * g(mid) else (lo, mid)
    w = np.clip(-hi * clf_a, lower, upper)
    return w, max(0.0, float(clf_a @ w) + clf_b)


def random_boxes(seed=3, per=40):
    rng = np.random.default_rng(seed)
    out = []
    for m in (1, 2, 3):
        for _ in range(per):
            clf_a = rng.normal(size=m) * rng.choice([0.3, 1.0, 3.0])
            clf_a[rng.random(m) < 0.15] = 0.0  # an axis the CLF row does not see
            clf_b = float(rng.normal() * 3.0)
            centre = rng.normal(size=m) * rng.choice([0.1, 1.0, 3.0])  # 0 inside or not
            half = rng.exponential(1.0, size=m)
            half[rng.random(m) < 0.1] = 0.0  # a side pair that meets: w_k fixed
            lower, upper = centre - half, centre + half
            lower[rng.random(m) < 0.1] = -np.inf
            upper[rng.random(m) < 0.1] = np.inf
            out.append((clf_a, clf_b, lower, upper, float(rng.choice([0.1, 1.0, 10.0]))))
    return out


def test_box_minimiser_is_the_box_qps_minimiser():
    # against the active set on the same box written as rows, and against the bisection on
    # the multiplier written above; every piece of the multiplier's search is met: the free
    # axes, axes at a side, 0 outside the box, a CLF row that holds at 0
    pieces = set()
    for clf_a, clf_b, lower, upper, c in random_boxes():
        w = np.empty(len(clf_a))
        delta = AS.box_minimiser(clf_a, clf_b, lower, upper, c, w)
        A, b = box_as_rows(lower, upper)
        sol = AS.solve(clf_a, clf_b, A, b, c)
        assert sol.status == OPTIMAL
        scale = 1.0 + np.abs(sol.w).max()
        np.testing.assert_allclose(w, sol.w, rtol=0, atol=1e-13 * scale)
        assert delta == pytest.approx(sol.delta, rel=1e-12, abs=1e-13 * scale)
        w_ref, d_ref = box_by_bisection(clf_a, clf_b, lower, upper, c)
        np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-12 * scale)
        assert delta == pytest.approx(d_ref, rel=1e-11, abs=1e-12 * scale)
        at_side = (w == lower) | (w == upper)
        pieces.add((bool(delta > 0), bool(at_side.any()), bool(at_side.all())))
    assert pieces >= {(False, False, False), (True, False, False), (True, True, False),
                      (True, True, True), (False, True, True)}, pieces


def test_box_minimiser_in_one_axis_is_the_closed_forms_clip():
    rng = np.random.default_rng(8)
    for _ in range(200):
        a, bc, c = rng.normal() * 2, rng.normal() * 3, float(rng.choice([0.1, 1.0, 10.0]))
        lo = rng.normal() * 2
        up = lo + rng.exponential(1.0)
        w = np.empty(1)
        delta = AS.box_minimiser(np.array([a]), bc, np.array([lo]), np.array([up]), c, w)
        w_cf, d_cf, ok, _, _, _ = solve_agent_qp(a, bc, np.array([1.0, -1.0]),
                                                 np.array([-lo, up]), c)
        assert ok
        assert w[0] == pytest.approx(w_cf, rel=1e-14, abs=1e-15)
        assert delta == pytest.approx(d_cf, rel=1e-13, abs=1e-15)


def test_rows_hold_is_the_active_sets_tolerance():
    # a row holds down to -16 u (|b_k| + sum_i |A_ki w_i|), the tolerance written out here:
    # 3/4 of it below the row's boundary holds (on the boundary |b_k| is as large as the
    # terms when they share a sign, so a tolerance without |b_k| would refuse it), twice not
    A = np.array([[1.0, 0.0], [0.5, -2.0], [1.0, 1.0], [0.0, 3.0]])
    w = np.array([0.7, -0.2])
    for k in range(4):
        b = np.full(4, 10.0)
        b[k] = -(A[k] @ w)  # on the boundary
        tol = 16 * 2.0**-53 * (abs(b[k]) + np.abs(A[k] * w).sum())
        assert AS.rows_hold(A, b, 0, 4, w)
        for factor, holds in ((0.75, True), (2.0, False), (1e3, False)):
            b[k] = -(A[k] @ w) - factor * tol
            assert AS.rows_hold(A, b, 0, 4, w) is holds, (k, factor)
        assert AS.rows_hold(A, b, k + 1, 4, w) and AS.rows_hold(A, b, 0, k, w)  # not asked
        for bad in (math.nan, -math.inf, math.inf):  # a row that is not finite never holds
            b[k] = bad
            assert not AS.rows_hold(A, b, 0, 4, w), bad
