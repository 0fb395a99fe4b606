"""The exact solver against the cvxpy + Clarabel reference, and against the QP's definition."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safecbf import StepController, simulate, solve_step
from safecbf.control.clarabel import ClarabelQP
from safecbf.control.exact import solve_agent_qp, solve_exact
from safecbf.control.problem import INFEASIBLE, OPTIMAL, SOLVER_FAILURE, QPData, build_qp
from safecbf.control.rows import row_names
from safecbf.control.step import CLARABEL_TOLERANCES
from safecbf.model import constraints as C
from safecbf.study.analysis import feasible_region


def objective(qp, w):
    return w**2 + qp.slack_weight * np.maximum(0.0, qp.clf_a * w + qp.clf_b) ** 2


@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2"])
def test_exact_matches_clarabel_on_random_states(fig3, controller, random_qps):
    ref = ClarabelQP(controller, fig3.slack_weight, CLARABEL_TOLERANCES)
    n_feasible = n_infeasible = n_failed = 0
    for qp in random_qps(fig3, controller, 240, seed={"clf": 1, "qp1": 2, "qp2": 3}[controller]):
        w, delta, status, _, _ = solve_exact(qp)
        w_ref, d_ref, s_ref, texts, _ = ref.solve(qp)
        # Clarabel at 1e-10 occasionally stops at its iteration limit (seen: 1 QP in 1200,
        # whose optimum has objective 0). That is recorded as a failure, never a solution.
        failed = s_ref == SOLVER_FAILURE
        n_failed += failed.sum()
        assert np.array_equal(status[~failed], s_ref[~failed]), (status, s_ref, texts)
        ok = s_ref == OPTIMAL
        assert np.all(np.abs(w[ok] - w_ref[ok]) <= 1e-6), np.abs(w[ok] - w_ref[ok]).max()
        assert np.all(np.abs(delta[ok] - d_ref[ok]) <= 1e-6)
        n_feasible += ok.sum()
        n_infeasible += (~ok).sum()
    assert n_feasible > 500 and n_failed <= 2
    if controller == "qp1":
        assert n_infeasible > 50  # the sample really exercises QP1's infeasibility


@pytest.mark.parametrize("controller", ["qp1", "qp2"])
def test_exact_solution_is_optimal_on_a_grid(fig3, controller, random_qps):
    """Brute force: no point of a fine grid of the feasible interval does better."""
    for qp in random_qps(fig3, controller, 40, seed=7):
        w, delta, status, lo, hi = solve_exact(qp)
        for i in np.flatnonzero(status == OPTIMAL):
            grid = np.linspace(lo[i], hi[i], 2001)
            one = QPData(qp.clf_a[i], qp.clf_b[i], qp.a[:, i], qp.b[:, i], qp.slack_weight,
                         qp.row_names)
            assert objective(one, w[i]) <= objective(one, grid).min() + 1e-12
            assert np.all(qp.a[:, i] * w[i] + qp.b[:, i] >= -1e-9)
            assert delta[i] == pytest.approx(max(0.0, qp.clf_a[i] * w[i] + qp.clf_b[i]))


def test_unconstrained_case_matches_spec_formula():
    qp = QPData(np.array([2.0, 2.0]), np.array([3.0, -1.0]), np.array([[1.0, 1.0]]),
                np.array([[100.0, 100.0]]), 1.0, ("wide",))
    w, delta, status, _, _ = solve_exact(qp)
    assert w[0] == pytest.approx(-2 * 3 / (1 + 4)) and w[1] == 0.0
    assert delta[1] == 0.0 and status.tolist() == [0, 0]


def test_row_without_w_and_negative_is_infeasible():
    qp = QPData(np.zeros(1), np.zeros(1), np.array([[0.0], [1.0]]), np.array([[-1e-3], [5.0]]),
                1.0, ("r1", "r2"))
    assert solve_exact(qp)[2][0] == INFEASIBLE


def test_clarabel_user_limit_is_a_failure_not_a_solution(fig3, random_qps):
    ref = ClarabelQP("qp2", 1.0, {"max_iter": 1})
    qp = random_qps(fig3, "qp2", 1, seed=3)[0]
    _, _, status, texts, _ = ref.solve(qp)
    assert np.all(status == SOLVER_FAILURE) and "user_limit" in texts[0]


@settings(max_examples=300, deadline=None)
@given(
    q=st.floats(0.5, 20), g=st.floats(0.05, 2), frac=st.floats(0.0, 0.99),
    split=st.floats(0, 1), p=st.floats(0.1, 10), v=st.floats(0.1, 5),
    u1=st.floats(-1, 1), u2=st.floats(-1, 1), fh=st.floats(-1, 1),
    x_d2=st.floats(-5, 5), xdot_d2=st.floats(-100, 100),
    rho=st.tuples(*[st.floats(0.01, 10)] * 4), lam=st.floats(0, 5),
)
def test_theorem2_qp2_always_feasible_inside_safe_set(q, g, frac, split, p, v, u1, u2, fh, x_d2,
                                                      xdot_d2, rho, lam):
    """Theorem 2: alpha + beta < q g and a strictly safe state => QP2 has a solution, and
    full braking w = -q g sgn(x2) satisfies every row."""
    w_max = q * g
    alpha, beta = frac * split * w_max, frac * (1 - split) * w_max
    gamma = w_max - alpha - beta
    x2 = u2 * v * 0.999
    # a position strictly inside both braking barriers
    room = 2 * p - x2**2 / (2 * gamma)
    if room <= 1e-9:
        return
    x1 = -p + x2**2 / (2 * gamma) * (x2 < 0) + (0.5 + 0.499 * u1) * room
    if not (C.h_r_plus(x1, x2, p, gamma) > 0 and C.h_r_minus(x1, x2, p, gamma) > 0):
        return
    arr = np.array
    s = C.LocalInfo(x1=arr([x1]), x2=arr([x2]), x_d2=arr([x_d2]), xdot_d2=arr([xdot_d2]),
                    p=arr([p]), v=arr([v]), w_max=arr([w_max]), alpha=arr([alpha]),
                    f_hat=arr([fh * beta]), gamma=arr([gamma]), lam=lam, rho1=rho[0],
                    rho2=rho[1], rho3=rho[2], rho4=rho[3])
    qp = build_qp("qp2", s, 1.0)
    assert solve_exact(qp)[2][0] == OPTIMAL
    brake = -w_max * np.sign(x2)
    margin = qp.a[:, 0] * brake + qp.b[:, 0]
    assert np.all(margin >= -1e-9 * (1 + np.abs(qp.b[:, 0]))), \
        dict(zip(qp.row_names, margin, strict=True))


def test_row_names_follow_the_paper():
    assert row_names("qp2") == ("braking CBF h+ (18)", "braking CBF h- (19)",
                                "velocity CBF (20)", "input (21) upper", "input (21) lower")


def test_solve_step_checks_state_shape(fig3):
    with pytest.raises(ValueError, match=r"x1 has shape \(4,\), expected \(5,\)"):
        solve_step(fig3, "qp2", 0.0, np.zeros(4), np.zeros(5))
    with pytest.raises(ValueError, match=r"x2\[1\] \(agent 2\) is nan"):
        solve_step(fig3, "qp2", 0.0, np.zeros(5), [0, np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="controller = 'qp3'"):
        solve_step(fig3, "qp3", 0.0, np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="solver = 'osqp'"):
        solve_step(fig3, "qp2", 0.0, np.zeros(5), np.zeros(5), solver="osqp")


def test_solve_step_both_solvers_agree(fig3):
    a = solve_step(fig3, "qp2", 1.0, fig3.x1_0, fig3.x2_0)
    b = solve_step(fig3, "qp2", 1.0, fig3.x1_0, fig3.x2_0, solver="clarabel")
    assert np.allclose(a.w, b.w, atol=1e-6) and a.feasible.all() and b.feasible.all()
    assert a.active.shape == (5, 5)


def test_cvxpy_expression_from_the_same_family(fig3):
    """The family builds a cvxpy expression too, equal to the numeric row."""
    import cvxpy as cp

    ctrl = StepController(fig3, "qp2")
    info = ctrl.local_info(np.array([1.0, 2, -1, 0.5, 2.5]), np.array([0.5, -1, 1, 0, 0.2]),
                           2.0, 0.0)
    qp = build_qp("qp2", info, 1.0)
    w = cp.Variable()
    for i in range(5):
        expr = C.velocity_cbf(w, info.agent(i))
        w.value = 0.37
        assert expr.value == pytest.approx(qp.a[2, i] * 0.37 + qp.b[2, i])


@pytest.fixture(scope="module")
def mixed_team(fig3):
    """fig3 with every per-agent parameter different, so that a mixed-up agent or parameter
    in the compiled step's inputs cannot go unnoticed."""
    return fig3.replace(
        p=[3.0, 3.5, 4.0, 2.8, 5.0], v=[2.5, 2.0, 3.0, 1.8, 2.2],
        alpha=[1.0, 0.3, 0.6, 0.2, 0.45], beta=[0.1, 0.2, 0.05, 0.3, 0.02],
        f_hat=[0.05, -0.2, 0.0, 0.3, -0.01], rho=(0.7, 1.3, 2.1, 0.9), lam=1.7,
        slack_weight=3.0, true_mass=None,  # the plant is the model: these alphas hold
    )


@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2"])
def test_compiled_step_matches_build_qp_and_solve_exact(mixed_team, controller):
    """StepController's compiled step gives the rows and solution of the readable path."""
    sc = mixed_team
    ctrl = StepController(sc, controller)
    rng = np.random.default_rng(11)
    n_infeasible = 0
    for _ in range(300):
        x1 = rng.uniform(-1.1, 1.1, 5) * sc.p
        x2 = rng.uniform(-1.1, 1.1, 5) * sc.v
        x01, x02 = rng.uniform(-4, 4), rng.uniform(-0.8, 0.8)
        sol = ctrl.solve(0.0, x1, x2, x01, x02)
        qp = build_qp(controller, ctrl.local_info(x1, x2, x01, x02), sc.slack_weight)
        w, delta, status, lower, upper = solve_exact(qp)
        for got, want in [(sol.qp.clf_a, qp.clf_a), (sol.qp.clf_b, qp.clf_b),
                          (sol.qp.a, qp.a), (sol.qp.b, qp.b), (sol.lower, lower),
                          (sol.upper, upper)]:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(sol.status, status)
        ok = status == OPTIMAL
        np.testing.assert_allclose(sol.w[ok], w[ok], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sol.delta[ok], delta[ok], rtol=1e-12, atol=1e-12)
        n_infeasible += (~ok).sum()
    assert sol.qp.row_names == row_names(controller)
    if controller == "qp1":
        assert n_infeasible > 20


def test_solve_agent_qp_reads_the_rows():
    # w >= 1 (row 0), w <= 3 (row 1), a w-free row that holds; CLF pulls towards w = 2.
    w, delta, feasible, lower, upper, rows_hold = solve_agent_qp(
        -1.0, 2.0, np.array([1.0, -1.0, 0.0]), np.array([-1.0, 3.0, 0.5]), 1e6)
    assert feasible and rows_hold and (lower, upper) == (1.0, 3.0)
    assert w == pytest.approx(2.0, abs=1e-5) and delta == pytest.approx(0.0, abs=1e-5)
    # a w-free row that fails makes the QP infeasible whatever the interval
    *_, feasible, _, _, rows_hold = solve_agent_qp(0.0, 0.0, [1.0, 0.0], [0.0, -1e-3], 1.0)
    assert not feasible and not rows_hold
    # an empty interval: the answer is clipped but reported infeasible
    w, _, feasible, lower, upper, _ = solve_agent_qp(0.0, 0.0, [1.0, -1.0], [-2.0, 1.0], 1.0)
    assert not feasible and (lower, upper) == (2.0, 1.0)


@pytest.mark.parametrize("where", ["clf_b", "a", "b"])
def test_a_nan_coefficient_is_infeasible_not_a_solution(where):
    qp = QPData(clf_a=np.array([1.0, 1.0]), clf_b=np.array([0.5, 0.5]),
                a=np.array([[1.0, 1.0], [-1.0, -1.0]]), b=np.array([[1.0, 1.0], [1.0, 1.0]]),
                slack_weight=1.0, row_names=("r1", "r2"))
    getattr(qp, where)[..., 1] = np.nan
    status = solve_exact(qp)[2]
    assert status.tolist() == [OPTIMAL, INFEASIBLE]


def test_solve_exact_keeps_the_shape_of_a_grid(fig3):
    """build_qp/solve_exact work on any grid of states (the feasibility maps use 2-D grids)."""
    x1, x2 = np.meshgrid(np.linspace(-3.2, 3.2, 7), np.linspace(-2.6, 2.6, 4))
    region = feasible_region(fig3, "qp2", 0, x1, x2)
    assert region.shape == (4, 7) and region.dtype == bool
    inside = (C.h_r_plus(x1, x2, 3.0, fig3.gamma[0]) > 0) & \
        (C.h_r_minus(x1, x2, 3.0, fig3.gamma[0]) > 0) & (np.abs(x2) < 2.5)
    assert region[inside].all()  # Theorem 2 on the grid


def test_step_kernel_is_compiled_before_the_first_step(fig3):
    """Compilation happens when the controller is built, so no timed step includes it."""
    from safecbf.control import compiled as kernels

    ctrl = StepController(fig3, "qp1")
    assert kernels.step_kernel("qp1") is ctrl._kernel
    assert len(ctrl._kernel.signatures) == 1
    ctrl.solve(0.0, fig3.x1_0, fig3.x2_0, 0.0, 0.0)
    ctrl.solve(0.0, fig3.x1_0[::-1].copy(), np.zeros(5, dtype=int), 0.0, 0.0)
    assert len(ctrl._kernel.signatures) == 1  # the same compiled code for any input arrays


def test_clarabel_problem_is_compiled_at_construction():
    ref = ClarabelQP("qp2", 1.0, CLARABEL_TOLERANCES)
    assert ref.compile_seconds > 0
    cache = ref.problem._cache  # cvxpy's DPP cache: filled, so the first solve reuses it
    assert cache.param_prog is not None


@C.jittable
def braking_rows_only(w, s):
    """QP2 without its velocity row: a user-defined controller."""
    upper, lower = C.input_bound(w, s)
    return (C.braking_cbf_plus(w, s), C.braking_cbf_minus(w, s), upper, lower)


def test_a_controller_added_by_a_user_runs_on_both_solvers(fig3, monkeypatch):
    from safecbf.control.rows import CONTROLLERS, Controller

    monkeypatch.setitem(CONTROLLERS, "braking", Controller(
        braking_rows_only, ("h+", "h-", "input upper", "input lower")))
    sc = fig3.replace(T=0.3)
    a = simulate(sc, "braking")
    b = simulate(sc, "braking", solver="clarabel")
    assert a.row_names == ("h+", "h-", "input upper", "input lower")
    assert np.abs(a.w - b.w).max() < 1e-6 and a.feasible.all()


def test_a_rows_function_numba_cannot_compile_is_named(fig3, monkeypatch):
    from safecbf.control.rows import CONTROLLERS, Controller

    def plain_rows(w, s):  # not marked jittable
        return C.input_bound(w, s)

    monkeypatch.setitem(CONTROLLERS, "plain", Controller(plain_rows, ("up", "lo")))
    with pytest.raises(ValueError, match=r"controller 'plain': its rows function 'plain_rows' "
                                         r"cannot be compiled.*solver='clarabel'"):
        StepController(fig3, "plain")
    ref = StepController(fig3, "plain", solver="clarabel")  # the reference needs no compiling
    assert ref.solve(0.0, fig3.x1_0, fig3.x2_0, 0.0, 0.0).feasible.all()
