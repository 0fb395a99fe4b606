"""Every piece of the mathematics against its formula, written out again here term by term.

The expected values in this file never come from the library: each formula of the paper is
transcribed below (`ref_*`), piecewise where the paper is piecewise, and the library's
numbers are compared with it at random states of a team in which every per-agent parameter
differs, with a nonzero known drift ``f_hat`` and its bound ``beta``, a slack weight
``c != 1``, distinct rates, and velocities of both signs and exactly 0. Tolerances are
relative to the sum of the magnitudes of a formula's terms (1e-12 and tighter), so that a
changed sign, factor or term of any one of them shows.
"""

import dataclasses
import math

import numpy as np
import pytest

from safecbf import InfeasibleStepError, Scenario, StepController, simulate, solve_step
from safecbf.control.exact import interval, solve_agent_qp, solve_exact
from safecbf.control.problem import OPTIMAL, QPData, active_rows, build_qp
from safecbf.control.rows import row_names
from safecbf.model import constraints as C
from safecbf.model.scenario import CosineLeader
from safecbf.run.desired import simulate_desired_dynamics

RTOL = 1e-12
U = 2.0**-53  # unit roundoff of float64

# --------------------------------------------------------------------------- the team
# A symmetric graph with unequal weights and a chord; two agents see the leader.
ADJ = np.array([
    [0.0, 0.7, 0.6, 0.0, 0.9],
    [0.7, 0.0, 1.3, 0.0, 0.0],
    [0.6, 1.3, 0.0, 0.4, 0.0],
    [0.0, 0.0, 0.4, 0.0, 2.1],
    [0.9, 0.0, 0.0, 2.1, 0.0],
])
TEAM = dict(
    adjacency=ADJ,
    leader_weights=np.array([1.2, 0.0, 0.5, 0.0, 0.0]),
    p=np.array([3.0, 3.6, 2.7, 4.1, 3.3]),
    v=np.array([2.5, 2.1, 2.9, 1.7, 2.3]),
    q=np.array([6.0, 9.5, 7.2, 8.3, 12.5]),
    g=np.array([0.25, 0.16, 0.19, 0.21, 0.11]),
    alpha=np.array([0.62, 0.35, 0.51, 0.45, 0.47]),
    beta=np.array([0.11, 0.23, 0.07, 0.31, 0.19]),
    f_hat=np.array([0.08, -0.17, 0.05, -0.31, 0.13]),
    x1_0=np.array([-1.1, 0.4, 0.9, -0.3, 1.5]),
    x2_0=np.array([0.3, -0.5, 0.0, 0.7, -0.2]),
    k1=1.7, k2=1.1, eps=0.35, lam=0.45, rho=(0.6, 1.4, 2.3, 0.85), slack_weight=2.5,
    T=1.0, dt=1e-2,
)
# Heavier than modelled, the mass mismatch using half of what alpha leaves beside f_hat.
TEAM["true_mass"] = 1.0 / (TEAM["g"] - 0.5 * (TEAM["alpha"] - np.abs(TEAM["f_hat"])) / TEAM["q"])
A_LEAD, W_LEAD = 3.2, 0.25  # leader 3.2 cos(0.25 t): peak speed 0.8 <= k2
N = 5
Q_G = TEAM["q"] * TEAM["g"]                                   # bound on w, (9)
GAMMA = TEAM["q"] * TEAM["g"] - TEAM["alpha"] - TEAM["beta"]  # guaranteed deceleration
LAM, (RHO1, RHO2, RHO3, RHO4) = TEAM["lam"], TEAM["rho"]
C_SLACK = TEAM["slack_weight"]


def make_team(**changes):
    kw = dict(TEAM, leader=CosineLeader(A_LEAD, W_LEAD), name="heterogeneous")
    kw.update(changes)
    return Scenario(**kw)


@pytest.fixture(scope="module")
def team():
    return make_team()


def leader(t):
    return A_LEAD * math.cos(W_LEAD * t), -A_LEAD * W_LEAD * math.sin(W_LEAD * t)


def random_states(rng, n, scale=1.15):
    """Positions and velocities in and around the box; some velocities exactly 0."""
    x1 = rng.uniform(-scale, scale, (n, N)) * TEAM["p"]
    x2 = rng.uniform(-scale, scale, (n, N)) * TEAM["v"]
    x2[rng.random((n, N)) < 0.15] = 0.0
    return x1, x2


def close(got, want, scale, rtol=RTOL):
    """|got - want| <= rtol * scale, elementwise, with a message naming the worst entry."""
    got, want, scale = np.broadcast_arrays(*(np.asarray(x, dtype=float)
                                             for x in (got, want, scale)))
    err = np.abs(got - want)
    ratio = np.where(err == 0, 0.0, err / np.where(scale > 0, scale, np.inf))
    bad = ~(err <= rtol * scale)
    k = np.argmax(np.where(bad, np.inf, ratio)) if bad.any() else 0
    assert not bad.any(), (
        f"{bad.sum()} entries differ; worst at {np.unravel_index(k, err.shape)}: "
        f"got {got.flat[k]!r}, want {want.flat[k]!r}, scale {scale.flat[k]:g}")


# --------------------------------------------------------------------------- transcriptions
def ref_consensus(x1, x2, x01, x02):
    """xi_i = sum_j a_ij (x_i1 - x_j1) + a_i0 (x_i1 - x01), the same with velocities."""
    a0 = TEAM["leader_weights"]
    xi, xi_dot = np.zeros(N), np.zeros(N)
    scale, scale_dot = np.zeros(N), np.zeros(N)
    for i in range(N):
        for j in range(N):
            xi[i] += ADJ[i, j] * (x1[i] - x1[j])
            xi_dot[i] += ADJ[i, j] * (x2[i] - x2[j])
            scale[i] += ADJ[i, j] * (abs(x1[i]) + abs(x1[j]))
            scale_dot[i] += ADJ[i, j] * (abs(x2[i]) + abs(x2[j]))
        xi[i] += a0[i] * (x1[i] - x01)
        xi_dot[i] += a0[i] * (x2[i] - x02)
        scale[i] += a0[i] * (abs(x1[i]) + abs(x01))
        scale_dot[i] += a0[i] * (abs(x2[i]) + abs(x02))
    return xi, xi_dot, scale, scale_dot


def sech2(x):
    return 1.0 / np.cosh(x) ** 2


def ref_desired(xi, xi_dot, k1, k2, eps):
    """(3): x_d2 = -k1 tanh(xi) - k2 tanh(xi/eps) and its time derivative."""
    x_d2 = -k1 * np.tanh(xi) - k2 * np.tanh(xi / eps)
    gain = k1 * sech2(xi) + (k2 / eps) * sech2(xi / eps)
    return x_d2, -gain * xi_dot


def ref_h_plus(x1, x2, p, gamma):
    return np.where(x2 >= 0, p - x1 - x2 * x2 / (2 * gamma), p - x1)


def ref_h_minus(x1, x2, p, gamma):
    return np.where(x2 <= 0, p + x1 - x2 * x2 / (2 * gamma), p + x1)


def ref_rows(st):
    """Every row of the paper as (coefficient of w, terms of the constant part).

    ``st`` holds arrays x1, x2, x_d2, xdot_d2, p, v, w_max, alpha, f_hat, gamma and the
    scalars lam, rho1..rho4. Returns name -> (a, [terms of b]).
    """
    x1, x2, p, v, alpha, fh, gam = (st[k] for k in
                                    ("x1", "x2", "p", "v", "alpha", "f_hat", "gamma"))
    zero = np.zeros(np.shape(x1))
    e = st["x2"] - st["x_d2"]
    rows = {
        # (7): 2 e w + 2 alpha |e| + 2 e (f_hat - xdot_d2) + lam e^2
        "clf": (2 * e, [2 * alpha * np.abs(e), 2 * e * fh, -2 * e * st["xdot_d2"],
                        st["lam"] * e * e]),
        # (8): -2 x2 w - 2 x2 f_hat - 2 alpha |x2| + rho1 (v^2 - x2^2)
        "velocity": (-2 * x2, [-2 * x2 * fh, -2 * alpha * np.abs(x2), st["rho1"] * v * v,
                               -st["rho1"] * x2 * x2]),
        # (9): q g - w >= 0 and q g + w >= 0
        "input upper": (zero - 1.0, [st["w_max"] + zero]),
        "input lower": (zero + 1.0, [st["w_max"] + zero]),
        # (10): -2 x1 w - 2 x1 f_hat - 2 alpha |x1| - 2 x2^2 - 2 x1 x2 (rho2 + rho3)
        #       + rho2 rho3 (p^2 - x1^2)
        "exponential": (-2 * x1, [-2 * x1 * fh, -2 * alpha * np.abs(x1), -2 * x2 * x2,
                                  -2 * x1 * x2 * (st["rho2"] + st["rho3"]),
                                  st["rho2"] * st["rho3"] * p * p,
                                  -st["rho2"] * st["rho3"] * x1 * x1]),
    }
    # (11) for x2 > 0; for x2 <= 0 the condition -x2 + rho4 (p - x1) has no w.
    pos = x2 > 0
    rows["braking plus"] = (
        np.where(pos, -x2 / gam, 0.0),
        [np.where(pos, -x2 * fh / gam, 0.0), np.where(pos, -alpha * np.abs(x2) / gam, 0.0),
         -x2, st["rho4"] * (p - x1), np.where(pos, -st["rho4"] * x2 * x2 / (2 * gam), 0.0)])
    # (12) for x2 < 0; for x2 >= 0 the condition x2 + rho4 (p + x1) has no w.
    neg = x2 < 0
    rows["braking minus"] = (
        np.where(neg, -x2 / gam, 0.0),
        [np.where(neg, -x2 * fh / gam, 0.0), np.where(neg, -alpha * np.abs(x2) / gam, 0.0),
         x2, st["rho4"] * (p + x1), np.where(neg, -st["rho4"] * x2 * x2 / (2 * gam), 0.0)])
    return rows


#: Each controller's CBF/input rows, in the order and with the names of the paper.
PAPER_ROWS = {
    "clf": [("input upper", "input (16) upper"), ("input lower", "input (16) lower")],
    "qp1": [("exponential", "exponential position CBF (14)"),
            ("velocity", "velocity CBF (15)"),
            ("input upper", "input (16) upper"), ("input lower", "input (16) lower")],
    "qp2": [("braking plus", "braking CBF h+ (18)"), ("braking minus", "braking CBF h- (19)"),
            ("velocity", "velocity CBF (20)"),
            ("input upper", "input (21) upper"), ("input lower", "input (21) lower")],
}


def ref_solve(clf_a, clf_b, a, b, c):
    """min w^2 + c delta^2, clf_a w + clf_b <= delta, a_k w + b_k >= 0: the closed form.

    delta = max(0, clf_a w + clf_b); the objective's minimiser without rows is 0 if clf_b <= 0
    and solves w + c clf_a (clf_a w + clf_b) = 0 otherwise; clip into [l, u].
    """
    lo = max([-bk / ak for ak, bk in zip(a, b, strict=True) if ak > 0], default=-math.inf)
    hi = min([-bk / ak for ak, bk in zip(a, b, strict=True) if ak < 0], default=math.inf)
    w_free = -c * clf_a * clf_b / (1 + c * clf_a**2) if clf_b > 0 else 0.0
    w = min(max(w_free, lo), hi)  # clip into [l, u] (its upper end where l > u)
    feasible = lo <= hi and all(bk >= 0 for ak, bk in zip(a, b, strict=True) if ak == 0)
    return w, max(0.0, clf_a * w + clf_b), feasible, lo, hi


def state_info(x1, x2, x_d2, xdot_d2, **overrides):
    """The rows' inputs at one state of the team (arrays of shape (N,)), as a dict."""
    st = dict(x1=x1, x2=x2, x_d2=x_d2, xdot_d2=xdot_d2, p=TEAM["p"], v=TEAM["v"],
              w_max=Q_G, alpha=TEAM["alpha"], f_hat=TEAM["f_hat"], gamma=GAMMA, lam=LAM,
              rho1=RHO1, rho2=RHO2, rho3=RHO3, rho4=RHO4)
    st.update(overrides)
    return st


def ref_step(controller, x1, x2, x01, x02):
    """Everything one control step computes, from the formulas: rows, interval, solution."""
    xi, xi_dot, _, _ = ref_consensus(x1, x2, x01, x02)
    x_d2, xdot_d2 = ref_desired(xi, xi_dot, TEAM["k1"], TEAM["k2"], TEAM["eps"])
    rows = ref_rows(state_info(x1, x2, x_d2, xdot_d2))
    clf_a, clf_b_terms = rows["clf"]
    a = np.array([rows[key][0] for key, _ in PAPER_ROWS[controller]])
    b_terms = [rows[key][1] for key, _ in PAPER_ROWS[controller]]
    b = np.array([sum(t) for t in b_terms])
    b_scale = np.array([sum(np.abs(x) for x in t) for t in b_terms])
    clf_b = sum(clf_b_terms)
    clf_scale = sum(np.abs(x) for x in clf_b_terms)
    sols = [ref_solve(clf_a[i], clf_b[i], a[:, i], b[:, i], C_SLACK) for i in range(N)]
    w, delta, feasible, lo, hi = (np.array(z) for z in zip(*sols, strict=True))
    return dict(x_d2=x_d2, xdot_d2=xdot_d2, clf_a=clf_a, clf_b=clf_b, clf_scale=clf_scale,
                a=a, b=b, b_scale=b_scale, w=w, delta=delta, feasible=feasible, lower=lo,
                upper=hi)


def check_rows(qp, ref, controller):
    """QPData against the transcription: row order, names, and every coefficient."""
    assert qp.row_names == tuple(name for _, name in PAPER_ROWS[controller])
    assert row_names(controller) == qp.row_names
    close(qp.clf_b, ref["clf_b"], ref["clf_scale"])
    close(qp.clf_a, ref["clf_a"], 2 * ref["clf_scale"] + np.abs(ref["clf_a"]))
    assert qp.a.shape == ref["a"].shape
    close(qp.b, ref["b"], ref["b_scale"])
    close(qp.a, ref["a"], 2 * ref["b_scale"] + np.abs(ref["a"]))
    assert qp.slack_weight == C_SLACK


# --------------------------------------------------------------------------- scenario
def test_gamma_w_max_laplacian_and_h_follow_their_definitions(team):
    np.testing.assert_allclose(team.w_max, TEAM["q"] * TEAM["g"], rtol=1e-15)
    np.testing.assert_allclose(
        team.gamma, TEAM["q"] * TEAM["g"] - TEAM["alpha"] - TEAM["beta"], rtol=1e-14)
    assert np.all(TEAM["beta"] > 0.05) and np.all(np.abs(TEAM["f_hat"]) <= TEAM["beta"])
    lap = np.diag(ADJ.sum(axis=1)) - ADJ
    np.testing.assert_allclose(team.laplacian.toarray(), lap, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(team.H, lap + np.diag(TEAM["leader_weights"]), rtol=1e-15,
                               atol=1e-15)
    t = np.array([0.0, 0.7, 3.1])
    pos, vel = team.leader(t)
    np.testing.assert_allclose(pos, A_LEAD * np.cos(W_LEAD * t), rtol=1e-15)
    np.testing.assert_allclose(vel, -A_LEAD * W_LEAD * np.sin(W_LEAD * t), rtol=1e-15)


def test_barriers_follow_their_definitions():
    rng = np.random.default_rng(1)
    x1, x2 = random_states(rng, 400, scale=1.3)
    p, v = TEAM["p"], TEAM["v"]
    close(C.velocity_barrier(x2, v), v * v - x2 * x2, v * v + x2 * x2)
    close(C.position_barrier(x1, p), p * p - x1 * x1, p * p + x1 * x1)
    scale = p + np.abs(x1) + x2 * x2 / (2 * GAMMA)
    close(C.h_r_plus(x1, x2, p, GAMMA), ref_h_plus(x1, x2, p, GAMMA), scale)
    close(C.h_r_minus(x1, x2, p, GAMMA), ref_h_minus(x1, x2, p, GAMMA), scale)
    hp, hm = C.braking_barriers(x1, x2, p, GAMMA)
    close(hp, ref_h_plus(x1, x2, p, GAMMA), scale)
    close(hm, ref_h_minus(x1, x2, p, GAMMA), scale)
    assert (x2 == 0).any() and (x2 > 0).any() and (x2 < 0).any()


# --------------------------------------------------------------------------- desired dynamics
@pytest.mark.parametrize("x02", [0.0, -0.63])
def test_consensus_errors_with_weights_and_leader_velocity(team, x02):
    rng = np.random.default_rng(2)
    for _ in range(50):
        x1, x2 = rng.uniform(-3, 3, N), rng.uniform(-2, 2, N)
        x01 = rng.uniform(-3, 3)
        xi, xi_dot = C.consensus_errors(team.laplacian, team.leader_weights, x1, x2, x01, x02)
        want, want_dot, scale, scale_dot = ref_consensus(x1, x2, x01, x02)
        close(xi, want, scale)
        close(xi_dot, want_dot, scale_dot)


def test_desired_velocity_and_its_derivative():
    rng = np.random.default_rng(3)
    xi = rng.uniform(-3, 3, 2000)
    xi_dot = rng.uniform(-4, 4, 2000)
    k1, k2, eps = 1.7, 1.1, 0.35
    x_d2, xdot_d2 = C.desired_velocity(xi, xi_dot, k1, k2, eps)
    want, want_dot = ref_desired(xi, xi_dot, k1, k2, eps)
    close(x_d2, want, k1 * np.abs(np.tanh(xi)) + k2 * np.abs(np.tanh(xi / eps)))
    close(xdot_d2, want_dot, (k1 * sech2(xi) + k2 / eps * sech2(xi / eps)) * np.abs(xi_dot))


@pytest.mark.parametrize("eps", [0.35, 0.01, 1e-4])
def test_theorem1_bound(team, eps):
    k1, k2 = TEAM["k1"], TEAM["k2"]
    target = k2 * N * 0.2785 * eps / k1
    c = target + 1.0  # Newton on c tanh(c) = target, from above (convex, increasing)
    for _ in range(100):
        c -= (c * math.tanh(c) - target) / (math.tanh(c) + c / math.cosh(c) ** 2)
    lam = np.linalg.eigvalsh(np.diag(ADJ.sum(axis=1)) - ADJ + np.diag(TEAM["leader_weights"]))
    want = c * math.sqrt(N * lam.max() / lam.min() ** 3)
    assert C.theorem1_bound(team, eps) == pytest.approx(want, rel=1e-12)
    assert C.theorem1_bound(team.replace(eps=eps)) == pytest.approx(want, rel=1e-12)


# --------------------------------------------------------------------------- families
def random_info(rng, n):
    """Random rows' inputs, one independent set of parameters per sample, and random w."""
    p, v = rng.uniform(1, 5, n), rng.uniform(0.5, 3, n)
    w_max = rng.uniform(0.5, 3, n)
    alpha = rng.uniform(0.05, 0.4, n) * w_max
    beta = rng.uniform(0.05, 0.4, n) * w_max
    st = dict(
        x1=rng.uniform(-1.2, 1.2, n) * p, x2=rng.uniform(-1.2, 1.2, n) * v,
        x_d2=rng.uniform(-3, 3, n), xdot_d2=rng.uniform(-5, 5, n), p=p, v=v, w_max=w_max,
        alpha=alpha, f_hat=rng.uniform(-1, 1, n) * beta, gamma=w_max - alpha - beta,
        lam=LAM, rho1=RHO1, rho2=RHO2, rho3=RHO3, rho4=RHO4)
    st["x2"][rng.random(n) < 0.1] = 0.0
    return st, rng.uniform(-2, 2, n) * w_max


FAMILIES = {
    "clf": C.clf_condition, "velocity": C.velocity_cbf,
    "exponential": C.exponential_position_cbf, "braking plus": C.braking_cbf_plus,
    "braking minus": C.braking_cbf_minus,
}


@pytest.mark.parametrize("name", list(FAMILIES))
def test_each_family_is_its_formula(name):
    rng = np.random.default_rng(4)
    st, w = random_info(rng, 3000)
    a, b_terms = ref_rows(st)[name]
    got = FAMILIES[name](w, C.LocalInfo(**st))
    scale = np.abs(a * w) + sum(np.abs(t) for t in b_terms)
    close(got, a * w + sum(b_terms), scale)
    assert (st["x2"] == 0).sum() > 100


def test_input_bound_is_its_formula():
    rng = np.random.default_rng(5)
    st, w = random_info(rng, 500)
    upper, lower = C.input_bound(w, C.LocalInfo(**st))
    close(upper, st["w_max"] - w, st["w_max"] + np.abs(w))
    close(lower, st["w_max"] + w, st["w_max"] + np.abs(w))


# --------------------------------------------------------------------------- QP data and step
@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2"])
@pytest.mark.parametrize("known", [False, True])
def test_build_qp_and_compiled_step_against_the_formulas(team, controller, known):
    """Row order, names and coefficients of build_qp and of the compiled step, the interval,
    the verdict and the solution, at random states (x02 = 0 and x02 != 0)."""
    rng = np.random.default_rng(6)
    ctrl = StepController(team, controller)
    x1s, x2s = random_states(rng, 150)
    n_infeasible = n_clipped = 0
    for x1, x2 in zip(x1s, x2s, strict=True):
        x01, x02 = rng.uniform(-3.2, 3.2), (rng.uniform(-0.8, 0.8) if known else 0.0)
        ref = ref_step(controller, x1, x2, x01, x02)
        info = ctrl.local_info(x1, x2, x01, x02)
        close(info.x_d2, ref["x_d2"], TEAM["k1"] + TEAM["k2"])
        # 1 - tanh^2 has an absolute error of a few ulps: allow 1e-3 of the gain's maximum
        close(info.xdot_d2, ref["xdot_d2"], np.abs(ref["xdot_d2"]) + 1e-3 * np.abs(
            ref_consensus(x1, x2, x01, x02)[1]) * (TEAM["k1"] + TEAM["k2"] / TEAM["eps"]))
        check_rows(build_qp(controller, info, C_SLACK), ref, controller)
        sol = ctrl.solve(0.0, x1, x2, x01, x02)
        check_rows(sol.qp, ref, controller)
        ok = ref["feasible"]
        np.testing.assert_array_equal(sol.status, np.where(ok, 0, 1))
        close(sol.lower[ok], ref["lower"][ok], 1 + np.abs(ref["lower"][ok]), rtol=1e-11)
        close(sol.upper[ok], ref["upper"][ok], 1 + np.abs(ref["upper"][ok]), rtol=1e-11)
        close(sol.w[ok], ref["w"][ok], 1 + np.abs(ref["w"][ok]), rtol=1e-11)
        close(sol.delta[ok], ref["delta"][ok], 1 + np.abs(ref["delta"][ok]), rtol=1e-11)
        n_infeasible += (~ok).sum()
        n_clipped += (ok & ((ref["w"] == ref["lower"]) | (ref["w"] == ref["upper"]))).sum()
    assert n_clipped > 20
    if controller == "qp1":
        assert n_infeasible > 20


def test_solve_step_uses_the_leader_and_its_velocity_only_when_known(team):
    t = 2.3
    x01, v01 = leader(t)
    assert abs(v01) > 0.4
    rng = np.random.default_rng(7)
    x1, x2 = rng.uniform(-1, 1, N) * TEAM["p"], rng.uniform(-0.5, 0.5, N) * TEAM["v"]
    for sc, x02 in [(team, 0.0), (make_team(leader_velocity_known=True), v01)]:
        sol = solve_step(sc, "qp2", t, x1, x2)
        ref = ref_step("qp2", x1, x2, x01, x02)
        check_rows(sol.qp, ref, "qp2")
        assert ref["feasible"].all()
        close(sol.w, ref["w"], 1 + np.abs(ref["w"]), rtol=1e-11)


def test_clarabel_reference_against_the_formulas(team):
    """The cvxpy + Clarabel path: same rows (via local_info), same optimum with c != 1, same
    verdicts, and the midpoint policy from the interval it reports."""
    rng = np.random.default_rng(13)
    for controller in ("qp1", "qp2"):
        ctrl = StepController(team, controller, solver="clarabel")
        x1s, x2s = random_states(rng, 12)
        for x1, x2 in zip(x1s, x2s, strict=True):
            x01, x02 = rng.uniform(-3, 3), rng.uniform(-0.8, 0.8)
            ref = ref_step(controller, x1, x2, x01, x02)
            sol = ctrl.solve(0.0, x1, x2, x01, x02)
            check_rows(sol.qp, ref, controller)
            ok = ref["feasible"]
            np.testing.assert_array_equal(sol.status, np.where(ok, 0, 1))
            assert np.all(np.abs(sol.w[ok] - ref["w"][ok]) <= 1e-6)
            assert np.all(np.abs(sol.delta[ok] - ref["delta"][ok]) <= 1e-6)
            mid = np.clip(0.5 * (ref["lower"] + ref["upper"]), -Q_G, Q_G)
            close(sol.w[~ok], mid[~ok], 1 + np.abs(mid[~ok]), rtol=1e-11)
    # a solver failure (iteration limit) gets the policy's input too, not the solver's NaN
    for policy in ("midpoint", "brake"):
        ctrl = StepController(team, "qp2", solver="clarabel", on_infeasible=policy,
                              clarabel_tolerances={"max_iter": 1})
        x1, x2 = TEAM["x1_0"], TEAM["x2_0"]
        ref = ref_step("qp2", x1, x2, 1.0, 0.0)
        sol = ctrl.solve(0.0, x1, x2, 1.0, 0.0)
        assert np.all(sol.status == 2)
        want = (np.clip(0.5 * (ref["lower"] + ref["upper"]), -Q_G, Q_G) if policy == "midpoint"
                else -Q_G * np.sign(x2))
        close(sol.w, want, 1 + np.abs(want), rtol=1e-11)


@pytest.mark.parametrize("controller", ["qp1", "qp2"])
def test_feasible_region_is_the_interval_verdict(team, controller):
    from safecbf.study.analysis import feasible_region

    rng = np.random.default_rng(14)
    for i in range(N):
        x1 = rng.uniform(-1.2, 1.2, 400) * TEAM["p"][i]
        x2 = rng.uniform(-1.2, 1.2, 400) * TEAM["v"][i]
        x2[:40] = 0.0
        got = feasible_region(team, controller, i, x1, x2)
        par = {k: np.full(400, np.asarray(TEAM[k])[i]) for k in ("p", "v", "alpha", "f_hat")}
        st = state_info(x1, x2, np.zeros(400), np.zeros(400), w_max=np.full(400, Q_G[i]),
                        gamma=np.full(400, GAMMA[i]), **par)
        rows = ref_rows(st)
        want = [ref_solve(0.0, 0.0, [rows[key][0][j] for key, _ in PAPER_ROWS[controller]],
                          [sum(rows[key][1])[j] for key, _ in PAPER_ROWS[controller]],
                          C_SLACK)[2] for j in range(400)]
        np.testing.assert_array_equal(got, want)
        assert 0 < got.sum() < 400


def test_qp1_initial_condition_of_the_exponential_cbf():
    """QP1 needs hdot_r(0) + rho2 h_r(0) > 0, hdot_r = -2 x1 x2, h_r = p^2 - x1^2."""
    x1_0, x2_0 = TEAM["x1_0"].copy(), TEAM["x2_0"].copy()
    x1_0[3] = 3.8
    for x2, fails in [(0.6, True), (0.3, False)]:
        x2_0[3] = x2
        cond = -2 * 3.8 * x2 + RHO2 * (TEAM["p"][3] ** 2 - 3.8**2)
        assert (cond <= 0) == fails and -2 * 3.8 * x2 + RHO3 * (TEAM["p"][3] ** 2 - 3.8**2) > 0
        sc = make_team(x1_0=x1_0, x2_0=x2_0)
        if fails:
            with pytest.raises(ValueError, match=r"agent 4 \(index 3\): hdot_r\(0\) \+ rho2"):
                simulate(sc, "qp1", steps=1)
        else:
            assert simulate(sc, "qp1", steps=1).w.shape == (1, N)
    # exactly 0 is not enough: -2 * 2 * 0.625 + 0.5 * (9 - 4) = 0
    x1_0, x2_0 = TEAM["x1_0"].copy(), TEAM["x2_0"].copy()
    x1_0[0], x2_0[0] = 2.0, 0.625
    sc = make_team(x1_0=x1_0, x2_0=x2_0, rho=(0.6, 0.5, 2.3, 0.85))
    with pytest.raises(ValueError, match=r"agent 1 \(index 0\): hdot_r\(0\) \+ rho2"):
        simulate(sc, "qp1", steps=1)


def test_initial_state_strictly_inside_every_barrier():
    """Theorem 2 asks h+(0) > 0, h-(0) > 0 and h_s(0) > 0: a state on a boundary is rejected."""
    q, g = TEAM["q"].copy(), TEAM["g"].copy()
    alpha, beta, f_hat = TEAM["alpha"].copy(), TEAM["beta"].copy(), TEAM["f_hat"].copy()
    q[0], g[0], alpha[0], beta[0], f_hat[0] = 4.0, 0.25, 0.25, 0.25, 0.0  # gamma = 0.5
    base = dict(q=q, g=g, alpha=alpha, beta=beta, f_hat=f_hat, true_mass=None)
    x1_0, x2_0 = TEAM["x1_0"].copy(), TEAM["x2_0"].copy()
    for x1, x2, v0, bad in [(2.75, 0.5, 2.5, "x1_0"),    # h+ = 3 - 2.75 - 0.25 / 1 = 0
                            (2.75, 0.499, 2.5, None),
                            (-2.75, -0.5, 2.5, "x1_0"),  # h- = 0
                            (-2.75, -0.499, 2.5, None),
                            (0.0, 0.5, 0.5, "x2_0"),     # |x2| = v, both h > 0
                            (0.0, -0.5, 0.5, "x2_0"),
                            (0.0, 0.4999, 0.5, None)]:
        x1_0[0], x2_0[0] = x1, x2
        v = np.r_[v0, TEAM["v"][1:]]
        if bad is None:
            assert make_team(x1_0=x1_0, x2_0=x2_0, v=v, **base).gamma[0] == 0.5
        else:
            with pytest.raises(ValueError, match=rf"{bad}\[0\]") as info:
                make_team(x1_0=x1_0, x2_0=x2_0, v=v, **base)
            assert info.value.parameter == bad


# --------------------------------------------------------------------------- closed form
def test_closed_form_optimum_with_slack_weight():
    c, ca, cb = 3.0, 0.8, 1.5
    free = -c * ca * cb / (1 + c * ca * ca)  # stationary point of w^2 + c (ca w + cb)^2
    assert 2 * free + 2 * c * ca * (ca * free + cb) == pytest.approx(0.0, abs=1e-15)
    cases = [  # (rows a, rows b, expected w)
        ([1.0, -1.0], [10.0, 10.0], free),    # w in [-10, 10]: the free minimiser
        ([2.0, -1.0], [1.0, 10.0], -0.5),     # w in [-0.5, 10]: clipped up to the lower end
        ([1.0, -4.0], [10.0, -8.0], -2.0),    # w in [-10, -2]: clipped down to the upper end
    ]
    for a, b, want in cases:
        w, delta, feasible, lo, hi, rows_hold = solve_agent_qp(ca, cb, np.array(a),
                                                                np.array(b), c)
        assert feasible and rows_hold
        assert w == pytest.approx(want, rel=1e-14)
        assert delta == pytest.approx(max(0.0, ca * want + cb), rel=1e-14)
    # clipped to the upper end: CLF pulls to +, rows allow w <= 0.25
    w, *_ = solve_agent_qp(-0.8, 1.5, np.array([1.0, -1.0]), np.array([10.0, 0.25]), c)
    assert w == 0.25
    # clf_b <= 0: w = 0, delta = 0
    w, delta, *_ = solve_agent_qp(0.8, -1.5, np.array([1.0, -1.0]), np.array([1.0, 1.0]), c)
    assert w == 0.0 and delta == 0.0


def test_closed_form_edge_cases():
    # an interval of one point is feasible
    w, _, feasible, lo, hi, _ = solve_agent_qp(0.0, 0.0, np.array([1.0, -1.0]),
                                               np.array([0.0, 0.0]), 2.0)
    assert feasible and lo == hi == 0.0 and w == 0.0
    # a w-free row at exactly 0 holds; one below 0 does not
    assert solve_agent_qp(0.0, 0.0, np.array([0.0]), np.array([0.0]), 2.0)[2]
    out = solve_agent_qp(0.0, 0.0, np.array([0.0, 1.0]), np.array([-1e-300, 1.0]), 2.0)
    assert not out[2] and not out[5]
    # an empty interval: reported infeasible, w is the upper end (clip into [l, u])
    w, _, feasible, lo, hi, _ = solve_agent_qp(0.5, 2.0, np.array([1.0, -1.0]),
                                               np.array([-2.0, 1.0]), 2.0)
    assert not feasible and (lo, hi) == (2.0, 1.0) and w == 1.0
    # no row with w: the free minimiser
    w, *_ = solve_agent_qp(0.5, 2.0, np.array([0.0]), np.array([1.0]), 2.0)
    assert w == pytest.approx(-2.0 * 0.5 * 2.0 / (1 + 2.0 * 0.25), rel=1e-15)


def test_solve_exact_on_random_rows():
    rng = np.random.default_rng(8)
    n, r = 3000, 4
    a = rng.normal(size=(r, n))
    a[rng.random((r, n)) < 0.1] = 0.0
    qp = QPData(clf_a=rng.normal(size=n), clf_b=rng.normal(size=n), a=a,
                b=rng.normal(size=(r, n)) + 1.5, slack_weight=C_SLACK,
                row_names=tuple("abcd"))
    w, delta, status, lo, hi = solve_exact(qp)
    lo2, hi2, _ = interval(qp)
    n_seen = {"free": 0, "lower": 0, "upper": 0, "empty": 0}
    for i in range(n):
        rw, rd, rf, rl, rh = ref_solve(qp.clf_a[i], qp.clf_b[i], a[:, i], qp.b[:, i], C_SLACK)
        assert status[i] == (0 if rf else 1)
        assert (lo[i], hi[i]) == (rl, rh) == (lo2[i], hi2[i])
        assert w[i] == pytest.approx(rw, rel=1e-14, abs=1e-300)
        assert delta[i] == pytest.approx(rd, rel=1e-13, abs=1e-15)
        key = ("empty" if rl > rh else "lower" if rw == rl else "upper" if rw == rh
               else "free")
        n_seen[key] += 1
    assert min(n_seen.values()) > 100, n_seen


def test_active_rows():
    a = np.array([[1.0, 2.0, 1.0], [-1.0, 1.0, 0.0]])
    b = np.array([[-1.0, 3.0, 0.5], [1.0 + 0.5e-9 * 4.0, -0.5, 3.0]])
    w = np.array([1.0, -1.5, 0.2])
    got = active_rows(a, b, w, np.array([0, 0, 1]))
    # rows at 0 (agent 1 row 1), within 1e-9 (1 + |b|) (agent 1 row 2), not (agent 2 row 2
    # at -2), an agent without a solution (agent 3): none active
    np.testing.assert_array_equal(got, [[True, True, False], [True, False, False]])


# --------------------------------------------------------------------------- policies
@pytest.fixture(scope="module")
def qp1_infeasible_states():
    """States where QP1 has no solution for some agent: where the empty interval's midpoint
    lies inside the input bound (found only outside the box), and ordinary ones."""
    rng = np.random.default_rng(9)
    inside, other = [], []
    while len(inside) < 20 or len(other) < 60:
        x1 = rng.uniform(-1.3, 1.3, N) * TEAM["p"]
        x2 = rng.uniform(-1.6, 1.6, N) * TEAM["v"]
        x2[rng.random(N) < 0.1] = 0.0
        x01 = rng.uniform(-3, 3)
        ref = ref_step("qp1", x1, x2, x01, 0.0)
        bad = ~ref["feasible"]
        mid = 0.5 * (ref["lower"] + ref["upper"])
        if (bad & (np.abs(mid) < 0.9 * Q_G)).any() and len(inside) < 20:
            inside.append((x1, x2, x01, ref))
        elif bad.any() and len(other) < 60:
            other.append((x1, x2, x01, ref))
    return inside + other


@pytest.mark.parametrize("policy", ["midpoint", "brake", "raise"])
def test_infeasibility_policies(team, qp1_infeasible_states, policy):
    ctrl = StepController(team, "qp1", on_infeasible=policy)
    n_bad = n_clipped = n_inside = n_zero_velocity = 0
    for x1, x2, x01, ref in qp1_infeasible_states:
        bad = ~ref["feasible"]
        if policy == "raise":
            with pytest.raises(InfeasibleStepError) as info:
                ctrl.solve(1.5, x1, x2, x01, 0.0)
            assert info.value.agents == np.flatnonzero(bad).tolist()
            n_bad += bad.sum()
            continue
        sol = ctrl.solve(1.5, x1, x2, x01, 0.0)
        np.testing.assert_array_equal(sol.status, bad.astype(int))
        if policy == "midpoint":
            mid = 0.5 * (ref["lower"] + ref["upper"])
            want = np.minimum(np.maximum(mid, -Q_G), Q_G)
            n_clipped += (bad & (mid > Q_G)).sum()
            n_clipped += (bad & (mid < -Q_G)).sum()
            n_inside += (bad & (np.abs(mid) < Q_G)).sum()
        else:
            want = -Q_G * np.sign(x2)
            n_zero_velocity += (bad & (x2 == 0)).sum()
        want = np.where(bad, want, ref["w"])
        close(sol.w, want, 1 + np.abs(want), rtol=1e-11)
        delta = np.maximum(0.0, ref["clf_a"] * want + ref["clf_b"])
        close(sol.delta, delta, 1 + ref["clf_scale"] + np.abs(ref["clf_a"] * want), rtol=1e-11)
        n_bad += bad.sum()
    assert n_bad > 80
    if policy == "midpoint":
        assert n_clipped > 5 and n_inside >= 20, (n_clipped, n_inside)
    if policy == "brake":
        assert n_zero_velocity > 0


# --------------------------------------------------------------------------- plant
@pytest.mark.parametrize("true_mass", [True, False])
@pytest.mark.parametrize("known", [False, True])
def test_plant_update_is_the_exact_zero_order_hold(true_mass, known):
    sc = make_team(true_mass=TEAM["true_mass"] if true_mass else None,
                   leader_velocity_known=known)
    r = simulate(sc, "qp2", steps=40)
    np.testing.assert_array_equal(r.x1[0], TEAM["x1_0"])
    np.testing.assert_array_equal(r.x2[0], TEAM["x2_0"])
    dt = TEAM["dt"]
    n_visible = 0
    for k in range(40):
        tk = k * dt
        assert r.t[k] == pytest.approx(tk, rel=1e-15, abs=1e-15)
        x01, v01 = leader(tk)
        assert r.leader[k] == pytest.approx(x01, rel=1e-14)
        assert r.leader_velocity[k] == pytest.approx(v01, rel=1e-14, abs=1e-16)
        ref = ref_step("qp2", r.x1[k], r.x2[k], x01, v01 if known else 0.0)
        assert ref["feasible"].all()
        close(r.w[k], ref["w"], 1 + np.abs(ref["w"]), rtol=1e-11)
        close(r.row_margins()[k], ref["a"] * r.w[k] + ref["b"],
              ref["b_scale"] + np.abs(ref["a"] * r.w[k]), rtol=1e-11)
        np.testing.assert_allclose(r.u[k], r.w[k] / TEAM["g"], rtol=1e-15)
        if true_mass:  # m x1'' = u, u = w / g
            acc = r.w[k] / (TEAM["g"] * TEAM["true_mass"])
        else:  # the model: x1'' = w + f_hat
            acc = r.w[k] + TEAM["f_hat"]
        x2_next = r.x2[k] + acc * dt
        x1_next = r.x1[k] + r.x2[k] * dt + 0.5 * acc * dt * dt
        close(r.x2[k + 1], x2_next, np.abs(r.x2[k]) + np.abs(acc * dt), rtol=1e-14)
        close(r.x1[k + 1], x1_next, np.abs(r.x1[k]) + np.abs(r.x2[k] * dt), rtol=1e-14)
        n_visible += (np.abs(0.5 * acc * dt * dt) > 1e-9 * np.abs(r.x1[k])).sum()
    assert n_visible > 0.8 * 40 * N  # the half a dt^2 term is far above the tolerance
    # the barriers the result reports
    close(r.h_r_plus, ref_h_plus(r.x1, r.x2, TEAM["p"], GAMMA), 10.0)
    close(r.h_r_minus, ref_h_minus(r.x1, r.x2, TEAM["p"], GAMMA), 10.0)
    close(r.h_s, TEAM["v"] ** 2 - r.x2**2, 10.0)
    close(r.h_r, TEAM["p"] ** 2 - r.x1**2, 20.0)
    close(r.gamma, GAMMA, 1.0)


def test_violations_measure_the_excess_over_each_bound(team):
    r = simulate(team, "qp2", steps=3)
    p, v, q = TEAM["p"], TEAM["v"], TEAM["q"]
    x1 = np.zeros_like(r.x1)
    x1[1] = [p[0] + 0.3, -p[1] - 0.2, p[2], 0.0, -p[4] * (1 + 1e-14)]
    x1[2, 3] = p[3] + 2e-12  # within the allowance 1e-12 * p: rounding, not a violation
    x2 = np.zeros_like(r.x2)
    x2[2] = [0.0, v[1] + 0.05, -v[2] - 0.4, v[3], 0.0]
    u = np.zeros_like(r.u)
    u[0] = [-q[0] - 0.7, 0.0, q[2] + 0.01, q[3] * (1 - 1e-9), 0.0]
    got = dataclasses.replace(r, x1=x1, x2=x2, u=u).violations()
    np.testing.assert_allclose(got["position"], [0.3, 0.2, 0, 0, 0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(got["velocity"], [0, 0.05, 0.4, 0, 0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(got["input"], [0.7, 0, 0.01, 0, 0], rtol=1e-12, atol=0)


def test_paper_scenarios_follow_the_reconstructed_setup():
    """Section 6's numbers: masses, alpha = q |1/m - 1/m_hat|, q = 1.5 m_hat, the ring."""
    from safecbf.model.scenarios import paper, ring_adjacency

    m_hat = np.array([4.0, 6.5, 6.0, 5.5, 9.0])
    alpha = np.array([1.0, 0.39, 0.72, 0.46, 0.49])
    ring = np.roll(np.eye(5), 1, axis=1) + np.roll(np.eye(5), -1, axis=1)
    np.testing.assert_array_equal(ring_adjacency(5).toarray(), ring)
    for name in ("fig1", "fig2", "fig3", "fig4", "fig5", "fig6"):
        sc = paper(name)
        m = sc.true_mass
        np.testing.assert_allclose(sc.q, 1.5 * m_hat, rtol=1e-15)
        np.testing.assert_allclose(alpha, sc.q * np.abs(1 / m - 1 / m_hat), rtol=1e-13)
        np.testing.assert_allclose(m, [12.0, 8.78, 11.54, 7.93, 13.37], atol=0.01)
        np.testing.assert_array_equal(sc.adjacency.toarray(), ring)
        np.testing.assert_array_equal(sc.leader_weights, [1, 0, 0, 0, 0])
        known = name == "fig4"
        np.testing.assert_allclose(sc.g, 1 / (m if known else m_hat), rtol=1e-15)
        np.testing.assert_array_equal(sc.alpha, 0.0 if known else alpha)
        assert sc.leader_velocity_known == known
        assert np.all(sc.beta == 0) and np.all(sc.f_hat == 0) and np.all(sc.v == 2.5)
        assert (sc.k1, sc.k2, sc.eps, sc.lam, sc.rho, sc.slack_weight) == \
            (2.0, 1.5, 0.01, 0.1, (1.0, 1.0, 1.0, 1.0), 1.0)
        np.testing.assert_array_equal(sc.x1_0, [-1.8, -1.4, -1.0, -0.6, -0.2])
        assert (sc.T, sc.dt, sc.n_steps) == (50.0, 1e-3, 50_000)
        pos, vel = sc.leader(np.array([0.0, 2.0]))
        np.testing.assert_allclose(pos, [4.0, 4 * math.cos(0.4)], rtol=1e-15)
        np.testing.assert_allclose(vel, [0.0, -0.8 * math.sin(0.4)], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(paper("fig5").p, 5.0)
    np.testing.assert_array_equal(paper("fig6").p, [2, 3, 2, 4, 2])
    np.testing.assert_array_equal(paper("fig3").p, 3.0)


def test_time_grid_and_input_total_variation(team):
    assert team.n_steps == 100
    np.testing.assert_allclose(team.time_grid, np.arange(101) * 0.01, rtol=1e-15, atol=0)
    r = simulate(team, "qp2", steps=4)
    u = np.array([[0.0, 1.0, 0, 0, 0], [1.5, -1.0, 0, 0, 0], [1.0, 0.5, 0, 0, 0],
                  [1.0, 0.5, 0, 0, 0]])
    np.testing.assert_allclose(dataclasses.replace(r, u=u).input_total_variation(),
                               [2.0, 3.5, 0, 0, 0], rtol=1e-15)


def test_tracking_errors_and_their_rms(team):
    r = simulate(team, "qp2", steps=10)
    rng = np.random.default_rng(15)
    x1 = rng.uniform(-3, 3, r.x1.shape)
    lead = rng.uniform(-5, 5, r.leader.shape)
    r = dataclasses.replace(r, x1=x1, leader=lead)
    window = r.t >= 0.045
    err = x1 - lead[:, None]
    reach = x1 - np.clip(lead[:, None], -TEAM["p"], TEAM["p"])
    assert r.tracking_rms(after=0.045) == pytest.approx(
        math.sqrt((err[window] ** 2).sum() / (window.sum() * N)), rel=1e-14)
    assert r.tracking_rms(after=0.045, relative_to="reachable") == pytest.approx(
        math.sqrt((reach[window] ** 2).sum() / (window.sum() * N)), rel=1e-14)
    second_half = r.t >= r.t[-1] / 2
    assert r.tracking_rms() == pytest.approx(math.sqrt(np.mean(err[second_half] ** 2)),
                                             rel=1e-14)
    np.testing.assert_allclose(r.tracking_error, err, rtol=1e-15)


def test_scaled_ring_tiles_the_paper_team():
    from safecbf.model.scenarios import paper, ring

    sc, base = ring(7), paper("fig3")
    idx = [0, 1, 2, 3, 4, 0, 1]
    for name in ("p", "v", "q", "g", "alpha", "beta", "f_hat", "x1_0", "x2_0", "true_mass"):
        np.testing.assert_array_equal(getattr(sc, name), getattr(base, name)[idx])
    np.testing.assert_array_equal(sc.leader_weights, [1, 0, 0, 0, 0, 0, 0])
    ring7 = np.roll(np.eye(7), 1, axis=1) + np.roll(np.eye(7), -1, axis=1)
    np.testing.assert_array_equal(sc.adjacency.toarray(), ring7)


def test_gamma_must_be_positive():
    """alpha + beta = q g exactly leaves no guaranteed deceleration (gamma = 0): rejected."""
    q, g = TEAM["q"].copy(), TEAM["g"].copy()
    q[2], g[2] = 4.0, 0.25  # q g = 1 exactly
    alpha, beta, f_hat = TEAM["alpha"].copy(), TEAM["beta"].copy(), TEAM["f_hat"].copy()
    alpha[2], beta[2], f_hat[2] = 0.75, 0.25, 0.0
    with pytest.raises(ValueError, match=r"agent 3.*alpha \+ beta = 1 is not below"):
        make_team(q=q, g=g, alpha=alpha, beta=beta, f_hat=f_hat, true_mass=None)
    sc = make_team(q=q, g=g, alpha=alpha - [0, 0, 2**-20, 0, 0], beta=beta, f_hat=f_hat,
                   true_mass=None)
    assert sc.gamma[2] == 2**-20


def test_desired_dynamics_simulation_is_forward_euler(team):
    out = simulate_desired_dynamics(team, dt=0.05)
    x, t = out["x1"], out["t"]
    np.testing.assert_array_equal(x[0], TEAM["x1_0"])
    for k in (0, 1, 7):
        x01, _ = leader(t[k])
        xi, _, scale, _ = ref_consensus(x[k], np.zeros(N), x01, 0.0)
        x_d2, _ = ref_desired(xi, np.zeros(N), TEAM["k1"], TEAM["k2"], TEAM["eps"])
        close(x[k + 1], x[k] + 0.05 * x_d2, np.abs(x[k]) + 0.05 * 3)
    close(out["error_norm"], np.linalg.norm(x - A_LEAD * np.cos(W_LEAD * t)[:, None], axis=1),
          10.0)


# --------------------------------------------------------------------------- numerical edges
ETA = 16 * U  # the relative rounding allowance solve_agent_qp documents


def allowance(a, b, w):
    """The documented uncertainty of a computed row a w + b: eta (|b| |1 - w| + |a + b| |w|)."""
    return ETA * (np.abs(b) * np.abs(1 - w) + np.abs(a + b) * np.abs(w))


def test_emptiness_is_decided_with_the_rounding_allowance():
    # a lower bound from the input row (w >= -1.37) and an upper bound from a steep row,
    # as the braking row (11) is when gamma is small
    a1, b1 = 1.0, 1.37
    a2 = -1e5
    lo = -b1 / a1
    sigma1 = allowance(a1, b1, lo) / a1
    sigma2 = allowance(a2, -lo * a2, lo) / abs(a2)
    for factor, feasible in [(0.9, True), (1.1, False), (0.0, True), (-1.0, True)]:
        up = lo - factor * (sigma1 + sigma2)
        b2 = -up * a2
        w, _, ok, lower, upper, _ = solve_agent_qp(0.3, 0.4, np.array([a1, a2]),
                                                   np.array([b1, b2]), C_SLACK)
        assert ok == feasible, (factor, lower - upper, sigma1 + sigma2)
        assert (lower, upper) == (lo, -b2 / a2) and w == min(max(w, lower), upper)
    # an interval empty by 1e-9 (relative) is far beyond it
    w, _, ok, *_ = solve_agent_qp(0.0, 0.0, np.array([1.0, -1.0]),
                                  np.array([1.37, -1.37 * (1 + 1e-9)]), C_SLACK)
    assert not ok


def boundary_states(rng, n, p, v, gamma):
    """Safe states of one agent within 1e-12 of the boundary of its QP2 safe set."""
    reach = math.sqrt(4 * p * gamma)  # the largest speed with h+ >= 0 and h- >= 0
    x2max = min(v, reach)
    d = rng.uniform(0, 1e-12, n)
    mode = rng.integers(0, 5, n)
    s = rng.uniform(0, 1, n) * x2max
    x2 = np.select([mode == 0, mode == 1, mode == 2, mode == 3],
                   [s, -s, np.zeros(n), np.where(rng.random(n) < 0.5, x2max, -x2max)], s)
    brake = x2 * x2 / (2 * gamma)
    x1 = np.select(
        [mode == 0, mode == 1, mode == 2, mode == 3],
        [p - brake - d, -p + brake + d, np.where(rng.random(n) < 0.5, p - d, -p + d),
         np.where(x2 > 0, p - brake - d, -p + brake + d)],
        -p + d)  # mode 4: moving away from -p, right next to it
    safe = (ref_h_plus(x1, x2, p, gamma) >= 0) & (ref_h_minus(x1, x2, p, gamma) >= 0) & \
        (np.abs(x2) <= v)
    return x1[safe], x2[safe]


@pytest.mark.parametrize("gamma", [1e-6, 1e-9, 1e-12])
def test_qp2_is_feasible_at_safe_states_next_to_the_boundary(gamma):
    """gamma = q g - alpha - beta down to 1e-12: every safe state has a solution, also where
    the braking row's bound and the input bound coincide (f_hat = +-beta)."""
    beta = TEAM["beta"]
    alpha = Q_G - beta - gamma
    f_hat = np.array([1.0, -1.0, 0.3, 1.0, -1.0]) * beta
    gam = Q_G - alpha - beta  # as the scenario computes it: within 1e-16 of gamma
    v = TEAM["v"].copy()
    v[3] = 0.6 * math.sqrt(4 * TEAM["p"][3] * gam[3])  # |x2| = v is part of the boundary
    sc = make_team(alpha=alpha, f_hat=f_hat, v=v, true_mass=None, x2_0=0.0)
    np.testing.assert_allclose(sc.gamma, gamma, rtol=1e-3)
    rng = np.random.default_rng(10)
    cols = [boundary_states(rng, 3000, TEAM["p"][i], v[i], gam[i]) for i in range(N)]
    m = min(len(c[0]) for c in cols)
    assert m > 2000
    x1 = np.stack([c[0][:m] for c in cols], axis=1)
    x2 = np.stack([c[1][:m] for c in cols], axis=1)
    assert (x2 == 0).any() and (x2 > 0).any() and (x2 < 0).any()
    assert (np.abs(x2[:, 3]) == v[3]).sum() > 100
    ctrl = StepController(sc, "qp2")
    n_ties = 0
    for k in range(m):
        x01 = 3.0 * math.sin(k)
        sol = ctrl.solve(0.0, x1[k], x2[k], x01, 0.0)
        assert sol.feasible.all(), (k, x1[k], x2[k], sol.lower - sol.upper)
        qp = build_qp("qp2", ctrl.local_info(x1[k], x2[k], x01, 0.0), sc.slack_weight)
        assert (solve_exact(qp)[2] == OPTIMAL).all()
        n_ties += (sol.lower > sol.upper).sum()  # empty before the allowance
        a, b = sol.qp.a, sol.qp.b
        brake = -Q_G * np.sign(x2[k])
        assert np.all(a * brake + b >= -allowance(a, b, brake)), (k, a * brake + b)
        assert np.all(a * sol.w + b >= -allowance(a, b, sol.w)), (k, a * sol.w + b)
    assert n_ties > 20  # the sample does sit on the coincidences


def test_ordinary_verdicts_are_unchanged(team):
    """QP1's infeasible states are empty by far more than the allowance, and every verdict
    at random states is that of the interval itself (l <= u)."""
    rng = np.random.default_rng(12)
    for sc in (team, make_team(alpha=np.array([0.2, 0.3, 0.1, 0.4, 0.25]), true_mass=None)):
        ctrl = StepController(sc, "qp1")
        gaps = []
        for _ in range(400):
            x1 = rng.uniform(-1.1, 1.1, N) * TEAM["p"]
            x2 = rng.uniform(-1.1, 1.1, N) * TEAM["v"]
            sol = ctrl.solve(0.0, x1, x2, rng.uniform(-3, 3), 0.0)
            np.testing.assert_array_equal(sol.status, (sol.lower > sol.upper).astype(int))
            gaps.extend((sol.lower - sol.upper)[sol.lower > sol.upper])
        assert len(gaps) > 100 and min(gaps) > 1e-6


# --------------------------------------------------------------------------- tanh of (3)
def _compiled_tanh(x):
    from numba import njit

    @njit
    def loop(values, out):  # a loop the compiler vectorises, with a scalar tail
        for i in range(values.shape[0]):
            out[i] = C.tanh(values[i])

    out = np.empty_like(x)
    loop(x, out)
    return out


@pytest.mark.skipif(np.finfo(np.longdouble).nmant < 63,
                    reason="needs an extended-precision long double as the reference")
def test_compiled_tanh_is_accurate_to_the_last_bits_against_extended_precision():
    # the reference: numpy's tanh in x87 extended precision (64-bit mantissa), not ours
    rng = np.random.default_rng(7)
    samples = [rng.uniform(-1, 1, 200_001), rng.uniform(0.6, 0.65, 100_000),
               rng.uniform(-30, 30, 200_000), rng.uniform(19, 23, 50_000),
               np.exp(rng.uniform(-700, 0, 100_000)) * rng.choice([-1.0, 1.0], 100_000)]
    x = np.concatenate(samples)
    got = _compiled_tanh(x)
    want = np.tanh(x.astype(np.longdouble))
    ulps = np.abs((got.astype(np.longdouble) - want)
                  / np.spacing(np.abs(want).astype(np.float64)).astype(np.longdouble))
    assert float(ulps.max()) <= 1.5  # measured 1.42; the C library's tanh: 2.15 here
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 0.625, -0.625, 22.0, 5e-324])
    out = _compiled_tanh(special)
    assert out[0] == 0.0 and not np.signbit(out[0]) and np.signbit(out[1])
    assert list(out[2:4]) == [1.0, -1.0] and np.isnan(out[4])
    assert out[5] == -out[6] and out[7] == 1.0 and out[8] == 5e-324
    np.testing.assert_array_equal(C.tanh(x), np.tanh(x))  # numpy keeps its own


def test_tuple_difference_item_by_item_compiled_and_not():
    from numba import njit

    x, y = (1.0, -2.5, 3.25), (0.5, 0.25, -1.0)
    assert C.tuple_difference(x, y) == (0.5, -2.75, 4.25)
    assert njit(lambda a, b: C.tuple_difference(a, b))(x, y) == (0.5, -2.75, 4.25)
