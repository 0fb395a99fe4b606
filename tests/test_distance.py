"""The distance barriers of mathematics §10 against transcriptions written here, term by term,
their derivatives along the motion against finite differences, what §10 proves checked on
random states (and where it is tight, and where it fails), and the exact smallest distance
between samples against dense sub-sampling.

Every random state has a nonzero drift bound alpha and nominal drift f_hat, unequal usable
decelerations, distinct rates, relative velocities that close in and that open out, and
m = 1, 2, 3. Tolerances are relative to the sum of the magnitudes of a formula's terms
(1e-12), and each term is checked to be far above that tolerance at most states, so that a
changed sign, factor or term of any one of them shows.
"""

import math

import numpy as np
import pytest
from numba import njit

from safecbf.errors import SafeCBFError, ScenarioError
from safecbf.model import constraints as C
from safecbf.model import distance as D

RTOL = 1e-12
RHO2, RHO3, RHO4 = 0.7, 1.9, 1.3


# --------------------------------------------------------------------------- transcriptions
def dot(x, y):
    return sum(float(a) * float(b) for a, b in zip(x, y, strict=True))


def ref_braking_terms(dp, dv, gamma_i, gamma_j, alpha, f_hat, reach, rho4, w):
    """Agent i's braking-distance row at w, term by term (§10), for one pair."""
    d = math.sqrt(dot(dp, dp))
    n = [x / d for x in dp]
    big = gamma_i + gamma_j
    share = gamma_i / big
    sigma = dot(n, dv)                      # radial speed, < 0 closing in
    z = math.sqrt(2 * big * (d - reach))    # sqrt(2 Gamma e)
    tangential2 = dot(dv, dv) - sigma**2
    return [dot(n, w), dot(n, f_hat), -alpha * sum(abs(x) for x in n),
            share * big * sigma / z, share * tangential2 / d, share * rho4 * z,
            share * rho4 * sigma]


def ref_exponential_terms(dp, dv, gamma_i, gamma_j, alpha, f_hat, reach, rho2, rho3, w):
    """Agent i's exponential distance row at w, term by term (§10), for one pair."""
    share = gamma_i / (gamma_i + gamma_j)
    h = dot(dp, dp) - reach**2
    return [2 * dot(dp, w), 2 * dot(dp, f_hat), -2 * alpha * sum(abs(x) for x in dp),
            share * 2 * dot(dv, dv), share * 2 * (rho2 + rho3) * dot(dp, dv),
            share * rho2 * rho3 * h]


def ref_h(dp, dv, big_gamma, reach):
    d = math.sqrt(dot(dp, dp))
    return math.sqrt(2 * big_gamma * (d - reach)) + dot(dp, dv) / d


def check_terms(got, terms, seen=0.9, zero=()):
    """got == sum(terms) to RTOL of sum |terms|, and every term is far above that tolerance
    at a fraction `seen` of the states (those listed in `zero` vanish identically)."""
    terms = np.array(terms, dtype=float)  # (T, n)
    scale = np.abs(terms).sum(axis=0)
    np.testing.assert_array_less(np.abs(np.asarray(got) - terms.sum(axis=0)), RTOL * scale)
    for k, t in enumerate(terms):
        if k in zero:
            np.testing.assert_array_less(np.abs(t), RTOL * scale)
        else:
            assert np.mean(np.abs(t) > 1e4 * RTOL * scale) >= seen, f"term {k} too small"


def random_pair(rng, m, obstacle=False):
    """One random pair (or agent and obstacle), with its pieces for the transcriptions."""
    reach = rng.uniform(0.2, 1.0)
    direction = rng.normal(size=m)
    direction /= np.linalg.norm(direction)
    dp = direction * (reach + rng.uniform(0.02, 3.0))
    gamma_i, gamma_j = rng.uniform(0.2, 2.0), 0.0 if obstacle else rng.uniform(0.2, 2.0)
    alpha = rng.uniform(0.05, 0.5)
    f_hat = rng.uniform(-0.5, 0.5, m)
    dv = rng.uniform(-2, 2, m)
    return dict(dp=dp, dv=dv, gamma=gamma_i, gamma_other=gamma_j, alpha=alpha, f_hat=f_hat,
                reach=reach, rho2=RHO2, rho3=RHO3, rho4=RHO4)


# --------------------------------------------------------------------------- the rows
@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("obstacle", [False, True])
def test_braking_distance_row_is_its_formula(m, obstacle):
    rng = np.random.default_rng(10 * m + obstacle)
    got, terms, closing = [], [], 0
    for _ in range(400):
        st = random_pair(rng, m, obstacle)
        s = D.DistanceInfo(**st)
        w = rng.uniform(-2, 2, m)
        a, b = D.braking_distance_row(s)
        np.testing.assert_allclose(a, st["dp"] / np.linalg.norm(st["dp"]), rtol=1e-15)
        got.append(a @ w + b)
        terms.append(ref_braking_terms(st["dp"], st["dv"], st["gamma"], st["gamma_other"],
                                       st["alpha"], st["f_hat"], st["reach"], RHO4, w))
        closing += dot(st["dp"], st["dv"]) < 0
        # the barrier itself
        h = D.braking_distance_barrier(s)
        want = ref_h(st["dp"], st["dv"], st["gamma"] + st["gamma_other"], st["reach"])
        assert abs(h - want) <= RTOL * (abs(want) + np.linalg.norm(st["dv"]))
    # in one dimension there is no tangential speed: that term is 0 (seen in m = 2, 3)
    check_terms(got, np.array(terms).T, zero=(4,) if m == 1 else ())
    assert 100 < closing < 300  # both signs of the radial speed


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("obstacle", [False, True])
def test_exponential_distance_row_is_its_formula(m, obstacle):
    rng = np.random.default_rng(100 + 10 * m + obstacle)
    got, terms, closing = [], [], 0
    for _ in range(400):
        st = random_pair(rng, m, obstacle)
        s = D.DistanceInfo(**st)
        w = rng.uniform(-2, 2, m)
        a, b = D.exponential_distance_row(s)
        np.testing.assert_array_equal(a, 2 * st["dp"])
        got.append(a @ w + b)
        terms.append(ref_exponential_terms(st["dp"], st["dv"], st["gamma"], st["gamma_other"],
                                           st["alpha"], st["f_hat"], st["reach"], RHO2, RHO3,
                                           w))
        closing += dot(st["dp"], st["dv"]) < 0
        psi1 = 2 * dot(st["dp"], st["dv"]) + RHO2 * (dot(st["dp"], st["dp"]) - st["reach"] ** 2)
        assert D.exponential_distance_psi1(s) == pytest.approx(psi1, rel=1e-13, abs=1e-13)
    check_terms(got, np.array(terms).T)
    assert 100 < closing < 300


@pytest.mark.parametrize("m", [1, 2, 3])
def test_the_overlap_row_is_its_formula_and_pushing_away_meets_it(m):
    rng = np.random.default_rng(200 + m)
    got, terms = [], []
    for k in range(400):
        st = random_pair(rng, m, obstacle=k % 2 == 1)
        st["dp"] = st["dp"] * rng.uniform(0.05, 1.0) * st["reach"] / np.linalg.norm(st["dp"])
        s = D.DistanceInfo(**st)  # inside the safety distance: the barrier's row is not real
        with np.errstate(invalid="ignore"):
            assert not np.isfinite(D.braking_distance_row(s)[1])
        a, b = D.overlap_row(s)
        n = st["dp"] / np.linalg.norm(st["dp"])
        np.testing.assert_allclose(a, n, rtol=1e-15)
        w = rng.uniform(-2, 2, m)
        got.append(a @ w + b)
        terms.append([dot(n, w), dot(n, st["f_hat"]), -st["alpha"] * sum(abs(x) for x in n),
                      -st["gamma"]])
        # alone, it is met by full authority away from the other (Proposition 10.1's input)
        # whenever the drift is within its band: q g = gamma + alpha + beta
        beta = float(np.max(np.abs(st["f_hat"])))
        push = D.push_away_input(a[None, :], st["gamma"] + st["alpha"] + beta)
        assert a @ push + b >= -1e-12
    check_terms(got, np.array(terms).T)


def test_the_obstacle_row_is_the_pair_row_of_a_neighbour_that_does_not_brake():
    s = D.obstacle_info(2, 4, [1.0, 2.0], [0.4, -1.1], [-0.5, 0.3], 0.7, 0.9, 0.3, [0.1, -0.2],
                        0.25, RHO2, RHO3, RHO4)
    np.testing.assert_array_equal(s.dp, [1.5, 1.7])
    np.testing.assert_array_equal(s.dv, [0.4, -1.1])
    assert s.gamma_other == 0.0 and s.reach == 0.95 and D.responsibility(s) == 1.0
    terms = ref_braking_terms(s.dp, s.dv, 0.9, 0.0, 0.3, [0.1, -0.2], 0.95, RHO4, [0.0, 0.0])
    assert D.braking_distance_row(s)[1] == pytest.approx(sum(terms), rel=1e-14)


def test_rows_of_k_pairs_stacked_compiled_and_in_cvxpy_are_the_same_numbers():
    import cvxpy as cp

    rng = np.random.default_rng(7)
    pairs = [D.DistanceInfo(**random_pair(rng, 2, obstacle=k % 3 == 0)) for k in range(12)]
    stacked = D.DistanceInfo(*(np.stack(field) for field in zip(*pairs, strict=True)))

    @njit
    def compiled(s):
        a1, b1 = D.braking_distance_row(s)
        a2, b2 = D.exponential_distance_row(s)
        return a1, b1, a2, b2, D.braking_distance_barrier(s), D.braking_distance_hdot(s, s.dv)

    for row in (D.braking_distance_row, D.exponential_distance_row):
        a_all, b_all = row(stacked)
        assert a_all.shape == (12, 2) and b_all.shape == (12,)
        for k, s in enumerate(pairs):
            a, b = row(s)
            np.testing.assert_allclose(a_all[k], a, rtol=1e-15)
            assert b_all[k] == pytest.approx(b, rel=1e-14, abs=1e-14)
    for s in pairs:
        a1, b1, a2, b2, h, hdot = compiled(s)
        np.testing.assert_allclose(a1, D.braking_distance_row(s)[0], rtol=1e-15)
        assert b1 == pytest.approx(D.braking_distance_row(s)[1], rel=1e-14, abs=1e-14)
        np.testing.assert_array_equal(a2, D.exponential_distance_row(s)[0])
        assert b2 == pytest.approx(D.exponential_distance_row(s)[1], rel=1e-14, abs=1e-14)
        assert h == pytest.approx(D.braking_distance_barrier(s), rel=1e-14, abs=1e-14)
        assert hdot == pytest.approx(D.braking_distance_hdot(s, s.dv), rel=1e-14, abs=1e-14)
        w = cp.Variable(2)
        a, b = D.braking_distance_row(s)
        expr = a @ w + b
        assert expr.is_affine()
        w.value = np.array([0.3, -0.8])
        assert expr.value == pytest.approx(a @ w.value + b, rel=1e-14)


# --------------------------------------------------------------------------- along the motion
def motion(dp, dv, da, tau):
    return dp + dv * tau + 0.5 * da * tau * tau, dv + da * tau


def central(barrier, s, da, step):
    """Central difference of barrier(s) along the motion of relative acceleration da."""
    at = [barrier(s._replace(dp=x, dv=y))
          for x, y in (motion(s.dp, s.dv, da, t) for t in (-step, step))]
    return (at[1] - at[0]) / (2 * step)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_the_two_shares_add_up_to_the_pair_condition_along_the_motion(m):
    """For every drift in both bands, hdot + rho4 h >= row_i(w_i) + row_j(w_j), with equality
    at the worst drifts; hdot is checked against a finite difference of h along the motion."""
    rng = np.random.default_rng(20 + m)
    eq_seen = 0
    for trial in range(300):
        D_s = rng.uniform(0.2, 1.0)
        p_i, p_j = rng.uniform(-3, 3, m), rng.uniform(-3, 3, m)
        if np.linalg.norm(p_i - p_j) <= D_s + 0.05:
            continue
        v_i, v_j = rng.uniform(-2, 2, m), rng.uniform(-2, 2, m)
        g_i, g_j = rng.uniform(0.2, 2.0, 2)
        al_i, al_j = rng.uniform(0.05, 0.5, 2)
        fh_i, fh_j = rng.uniform(-0.4, 0.4, m), rng.uniform(-0.4, 0.4, m)
        w_i, w_j = rng.uniform(-2, 2, m), rng.uniform(-2, 2, m)
        s_i = D.pair_info(0, 1, p_i, v_i, p_j, v_j, g_i, g_j, al_i, fh_i, D_s, RHO2, RHO3, RHO4)
        s_j = D.pair_info(1, 0, p_j, v_j, p_i, v_i, g_j, g_i, al_j, fh_j, D_s, RHO2, RHO3, RHO4)
        n = s_i.dp / np.linalg.norm(s_i.dp)
        worst = trial % 2 == 0
        d_i = -al_i * np.sign(n) if worst else rng.uniform(-al_i, al_i, m)
        d_j = al_j * np.sign(n) if worst else rng.uniform(-al_j, al_j, m)
        da = (w_i + fh_i + d_i) - (w_j + fh_j + d_j)
        # the braking-distance barrier
        a_i, b_i = D.braking_distance_row(s_i)
        a_j, b_j = D.braking_distance_row(s_j)
        rows = a_i @ w_i + b_i + a_j @ w_j + b_j
        h = D.braking_distance_barrier(s_i)
        assert D.braking_distance_barrier(s_j) == pytest.approx(h, rel=1e-13, abs=1e-13)
        hdot = D.braking_distance_hdot(s_i, da)
        step = 1e-4 * min(1.0, D.clearance(s_i))
        fd = central(D.braking_distance_barrier, s_i, da, step)
        assert fd == pytest.approx(hdot, rel=1e-5, abs=1e-6)
        cond = hdot + RHO4 * h
        scale = abs(cond) + abs(rows) + np.abs(da).sum() + abs(h)
        assert cond >= rows - 1e-12 * scale
        if worst:
            assert cond == pytest.approx(rows, abs=1e-12 * scale)
            eq_seen += 1
        # the exponential barrier: psi1' + rho3 psi1, psi1' by a finite difference
        a_i, b_i = D.exponential_distance_row(s_i)
        a_j, b_j = D.exponential_distance_row(s_j)
        rows = a_i @ w_i + b_i + a_j @ w_j + b_j
        # psi1 is a quartic in time: Richardson's step removes the central difference's error
        psi1_dot = (4 * central(D.exponential_distance_psi1, s_i, da, 5e-4)
                    - central(D.exponential_distance_psi1, s_i, da, 1e-3)) / 3
        cond = psi1_dot + RHO3 * D.exponential_distance_psi1(s_i)
        scale = abs(cond) + abs(rows) + 1.0
        assert cond >= rows - 1e-10 * scale
        if worst:
            assert cond == pytest.approx(rows, abs=1e-10 * scale)
    assert eq_seen > 100


def test_the_obstacle_row_bounds_hdot_along_the_agents_motion():
    rng = np.random.default_rng(3)
    for trial in range(200):
        m = 1 + trial % 3
        center = rng.uniform(-1, 1, m)
        p = center + rng.normal(size=m) * 3
        radius, D_s = 0.4, 0.2
        if np.linalg.norm(p - center) <= radius + D_s + 0.05:
            continue
        s = D.obstacle_info(0, 0, p, rng.uniform(-2, 2, m), center, radius, 0.8, 0.3,
                            rng.uniform(-0.3, 0.3, m), D_s, RHO2, RHO3, RHO4)
        w = rng.uniform(-1.5, 1.5, m)
        n = s.dp / np.linalg.norm(s.dp)
        d = -0.3 * np.sign(n) if trial % 2 else rng.uniform(-0.3, 0.3, m)
        acc = w + s.f_hat + d
        a, b = D.braking_distance_row(s)
        cond = D.braking_distance_hdot(s, acc) + RHO4 * D.braking_distance_barrier(s)
        scale = abs(cond) + abs(a @ w + b) + 1.0
        assert cond >= a @ w + b - 1e-12 * scale
        if trial % 2:
            assert cond == pytest.approx(a @ w + b, abs=1e-12 * scale)


def test_in_one_dimension_the_barrier_keeps_the_papers_set():
    """A wall at +p as an obstacle (centre p + r, radius r): h >= 0 exactly where h+ >= 0."""
    rng = np.random.default_rng(4)
    p, gamma, r = 3.0, 0.7, 5.0
    x1, x2 = rng.uniform(-3, 2.99, 4000), rng.uniform(-3, 3, 4000)
    for a, b in zip(x1, x2, strict=True):
        s = D.obstacle_info(0, 0, [a], [b], [p + r], r, gamma, 0.1, [0.0], 0.0)
        h = D.braking_distance_barrier(s)
        h_plus = C.h_r_plus(a, b, p, gamma)
        if abs(h_plus) > 1e-9:
            assert (h >= 0) == (h_plus >= 0)


# --------------------------------------------------------------------------- refused states
@pytest.mark.parametrize("case, text", [
    ("same", "agents 1 and 3 are at the same position: |p_1 - p_3| = 0.0, expected > D_s"),
    ("collision", "agents 1 and 3 are in collision: |p_1 - p_3| = 0.3, expected > D_s = 0.5"),
    ("inside", "agent 2 is inside obstacle 4 or its margin: |p_2 - o_4| = 1.0, expected > "
               "r + D_s = 1.5"),
    ("margin", "agent 2 is inside obstacle 4 or its margin: |p_2 - o_4| = 1.5, expected > "
               "r + D_s = 1.5"),
])
def test_states_the_barriers_are_not_defined_at_are_refused_in_one_line(case, text):
    with pytest.raises(ScenarioError) as info:
        if case in ("same", "collision"):
            far = 0.0 if case == "same" else 0.3
            D.pair_info(0, 2, [1.0, far], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0], 1.0, 1.0, 0.1,
                        [0.0, 0.0], 0.5)
        else:
            D.obstacle_info(1, 3, [0.0, 1.0 if case == "inside" else 1.5], [0.0, 0.0],
                            [0.0, 0.0], 1.0, 1.0, 0.1, [0.0, 0.0], 0.5)
    assert isinstance(info.value, SafeCBFError)
    assert str(info.value).startswith(text) and "\n" not in str(info.value)


def test_bad_shapes_rates_and_decelerations_are_refused():
    args = ([0.0, 2.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 1.0, 1.0, 0.1, [0.0, 0.0], 0.5)
    with pytest.raises(ScenarioError, match=r"p_j has shape \(3,\), expected \(2,\)"):
        D.pair_info(0, 1, args[0], args[1], [0.0, 0.0, 0.0], *args[3:])
    with pytest.raises(ScenarioError, match="rho4 = 0.0, expected > 0"):
        D.pair_info(0, 1, *args, rho4=0.0)
    with pytest.raises(ScenarioError, match="gamma_j = -1.0, expected > 0"):
        D.pair_info(0, 1, *args[:5], -1.0, *args[6:])
    with pytest.raises(ScenarioError, match=r"agent 2: q g - alpha - beta = -0.1"):
        D.usable_deceleration([1.0, 0.5], [0.2, 0.4], [0.1, 0.2])
    assert D.usable_deceleration(1.0, 0.25, 0.25) == 0.5


# --------------------------------------------------------------------------- feasibility (§10)
def boundary_state(rng, m, n, reach, big_gamma, on_boundary):
    """dp, dv along the unit vector n with h >= 0 (h = 0 when on_boundary)."""
    dp = n * (reach + rng.uniform(1e-3, 2.0))
    z = math.sqrt(2 * big_gamma * (np.linalg.norm(dp) - reach))
    sigma = -z if on_boundary else -z + rng.uniform(0, 2 * z + 1.0)
    tangent = rng.normal(size=m)
    tangent -= (tangent @ n) * n
    return dp, sigma * n + tangent * rng.uniform(0, 1.5)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_pushing_away_satisfies_every_row_when_the_others_share_an_orthant(m):
    """Proposition 10.1 on random states: K neighbours and obstacles in one closed orthant,
    every barrier >= 0 (a third of them exactly 0): full authority away from them keeps every
    braking-distance row >= 0."""
    rng = np.random.default_rng(30 + m)
    for _ in range(300):
        sign = rng.choice([-1.0, 1.0], m)
        w_max = rng.uniform(0.5, 3.0)
        alpha, beta = rng.uniform(0.05, 0.3) * w_max, rng.uniform(0.0, 0.3) * w_max
        gamma = D.usable_deceleration(w_max, alpha, beta)
        f_hat = rng.uniform(-1, 1, m) * beta
        infos = []
        for k in range(rng.integers(1, 6)):
            n = np.abs(rng.normal(size=m)) * sign
            n /= np.linalg.norm(n)
            gamma_j = 0.0 if k % 2 else rng.uniform(0.1, 3.0)
            reach = rng.uniform(0.1, 1.0)
            dp, dv = boundary_state(rng, m, n, reach, gamma + gamma_j, rng.random() < 1 / 3)
            infos.append(D.DistanceInfo(dp, dv, gamma, gamma_j, alpha, f_hat, reach, RHO2,
                                        RHO3, RHO4))
        rows = [D.braking_distance_row(s) for s in infos]
        assert all(D.braking_distance_barrier(s) >= -1e-12 for s in infos)
        w = D.push_away_input(np.array([a for a, _ in rows]), w_max)
        np.testing.assert_array_equal(np.abs(w), w_max)
        for a, b in rows:
            value = a @ w + b
            assert value >= -1e-12 * (abs(b) + w_max)


def test_pushing_away_is_tight_and_the_split_ratio_is_what_makes_it_hold():
    """On an axis, at h = 0, closing in radially, drift at the edge of its bound: the row is 0
    at the push-away input; any larger share than gamma_i/(gamma_i + gamma_j) would fail."""
    w_max, alpha, beta = 2.0, 0.3, 0.2
    gamma, gamma_j, reach = 1.5, 4.0, 0.5
    n = np.array([0.0, 1.0])
    dp = n * 1.7
    z = math.sqrt(2 * (gamma + gamma_j) * (1.7 - reach))
    s = D.DistanceInfo(dp, -z * n, gamma, gamma_j, alpha, -beta * n, reach, RHO2, RHO3, RHO4)
    assert D.braking_distance_barrier(s) == pytest.approx(0.0, abs=1e-14)
    a, b = D.braking_distance_row(s)
    w = D.push_away_input([a], w_max)
    assert a @ w + b == pytest.approx(0.0, abs=1e-13)
    # the same row with the pair's condition split evenly: the push-away input no longer holds
    terms = ref_braking_terms(dp, -z * n, gamma, gamma_j, alpha, -beta * n, reach, RHO4, w)
    even = terms[:3] + [t * 0.5 / (gamma / (gamma + gamma_j)) for t in terms[3:]]
    assert sum(even) < -0.5


def test_two_others_on_opposite_sides_can_leave_no_input_at_all():
    """Where Proposition 10.1's orthant is missing it can fail: squeezed between two others
    on one line, both at h = 0 and closing in, the two rows add up to a negative number
    whatever w_i is (their a's cancel)."""
    gamma, alpha, reach = 0.8, 0.25, 0.5
    n = np.array([0.6, 0.8])
    f_hat = np.array([0.1, -0.3])
    rows = []
    for side, gamma_j in ((1.0, 1.2), (-1.0, 0.0)):  # a neighbour, and an obstacle
        dp = side * n * 1.4
        z = math.sqrt(2 * (gamma + gamma_j) * (1.4 - reach))
        s = D.DistanceInfo(dp, -z * side * n, gamma, gamma_j, alpha, f_hat, reach, RHO2, RHO3,
                           RHO4)
        assert D.braking_distance_barrier(s) == pytest.approx(0.0, abs=1e-14)
        rows.append(D.braking_distance_row(s))
    (a1, b1), (a2, b2) = rows
    np.testing.assert_allclose(a1 + a2, 0.0, atol=1e-16)
    assert b1 + b2 == pytest.approx(-2 * alpha * 1.4 - 2 * gamma, rel=1e-13)
    assert D.common_orthant([a1, a2]) is None and D.push_away_input([a1, a2], 1.0) is None


@pytest.mark.parametrize("m", [1, 2, 3])
def test_rows_beyond_the_idle_clearance_hold_for_every_input(m):
    """Lemma 10.2 on random states (the least of a w + b over the box is b - w_max |a|_1), and
    its bound reached at the worst state (diagonal direction, sigma = -V, no tangential
    speed, nominal drift at the edge of its bound)."""
    rng = np.random.default_rng(40 + m)
    for trial in range(400):
        w_max = rng.uniform(0.5, 3.0)
        alpha, beta = rng.uniform(0.05, 0.3) * w_max, rng.uniform(0.0, 0.3) * w_max
        gamma = w_max - alpha - beta
        gamma_j = 0.0 if trial % 2 else rng.uniform(0.1, 3.0)
        speed = rng.uniform(0.1, 4.0)
        e_star = D.idle_clearance(gamma, gamma_j, w_max + alpha + beta, speed, RHO4, m)
        n = rng.normal(size=m)
        n /= np.linalg.norm(n)
        dv = rng.normal(size=m)
        dv *= rng.uniform(0, speed) / np.linalg.norm(dv)
        reach = rng.uniform(0.1, 1.0)
        s = D.DistanceInfo(n * (reach + e_star * rng.uniform(1.0, 3.0)), dv, gamma, gamma_j,
                           alpha, rng.uniform(-1, 1, m) * beta, reach, RHO2, RHO3, RHO4)
        a, b = D.braking_distance_row(s)
        assert b - w_max * np.abs(a).sum() >= -1e-12 * abs(b)
    # the worst state, at the clearance e* itself: the least value over the box is 0
    n = np.ones(m) / math.sqrt(m)
    w_max, alpha, beta, gamma_j, speed, reach = 2.0, 0.3, 0.2, 0.9, 1.7, 0.4
    gamma = w_max - alpha - beta
    e_star = D.idle_clearance(gamma, gamma_j, w_max + alpha + beta, speed, RHO4, m)
    s = D.DistanceInfo(n * (reach + e_star), -speed * n, gamma, gamma_j, alpha,
                       -beta * np.sign(n), reach, RHO2, RHO3, RHO4)
    a, b = D.braking_distance_row(s)
    assert b - w_max * np.abs(a).sum() == pytest.approx(0.0, abs=1e-12 * abs(b))


def test_obstacles_apart_leave_every_agent_a_feasible_input():
    """Corollary 10.3: obstacles whose surfaces are more than 2 (D_s + e*) apart; at random
    states with every barrier >= 0, pushing away from the one obstacle nearer than e* (if
    any) satisfies every obstacle row."""
    rng = np.random.default_rng(5)
    w_max, alpha, beta, v_max, D_s, radius = 2.0, 0.3, 0.2, 0.6, 0.2, 0.5
    gamma = w_max - alpha - beta
    e_star = D.idle_clearance(gamma, 0.0, w_max + alpha + beta, math.sqrt(2) * v_max, RHO4, 2)
    spacing = 2 * radius + 2 * (D_s + e_star) + 1e-6
    centers = np.array([[i * spacing, j * spacing] for i in range(4) for j in range(4)])
    near_seen = 0
    for _ in range(2000):
        p = rng.uniform(-1, 4 * spacing, 2)
        gaps = np.linalg.norm(centers - p, axis=1) - radius - D_s
        if gaps.min() <= 1e-3:
            continue
        v = rng.uniform(-v_max, v_max, 2)
        # all sixteen obstacles at once, stacked
        s = D.DistanceInfo(p - centers, np.tile(v, (16, 1)), gamma, 0.0, alpha,
                           rng.uniform(-beta, beta, 2), radius + D_s, RHO2, RHO3, RHO4)
        if D.braking_distance_barrier(s).min() < 0:
            continue
        near = np.flatnonzero(gaps < e_star)
        assert near.size <= 1
        a, b = D.braking_distance_row(s)
        w = D.push_away_input(a[near] if near.size else [[1.0, 1.0]], w_max)
        near_seen += near.size
        assert np.all(a @ w + b >= -1e-12 * (np.abs(b) + w_max))
    assert near_seen > 300


def test_braking_along_the_velocity_fails_a_row_and_does_enter_the_margin():
    """Not a proof but a counterexample: no drift, one obstacle, on h = 0 and closing in with
    a small tangential speed, nearer than 4/3 of the safety distance: braking along -v at
    gamma breaks the row, and the straight braking path does come closer than r + D_s."""
    gamma, reach = 1.0, 1.0
    d, tangential = 1.2, 0.05  # d < 4 reach / 3
    z = math.sqrt(2 * gamma * (d - reach))
    n, t = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    v = -z * n + tangential * t
    s = D.DistanceInfo(d * n, v, gamma, 0.0, 0.0, np.zeros(2), reach, RHO2, RHO3, RHO4)
    assert D.braking_distance_barrier(s) == pytest.approx(0.0, abs=1e-15)
    a, b = D.braking_distance_row(s)
    brake = -gamma * v / np.linalg.norm(v)
    want = tangential**2 * (1 / d - gamma / (np.linalg.norm(v) * (np.linalg.norm(v) + z)))
    assert a @ brake + b == pytest.approx(want, rel=1e-9) and want < 0
    stop = np.linalg.norm(v) / gamma  # the braking path until the agent stands still
    closest, _ = D.held_min_distance(d * n, v, brake, stop)
    assert closest < reach - 1e-4
    w = D.push_away_input([a], gamma)  # while pushing away keeps it
    assert a @ w + b >= 0


def test_the_exponential_barrier_can_ask_for_more_than_the_box():
    """Nothing is proved for the exponential rows: a state of their safe set (h >= 0 and
    psi1 >= 0) where no input in the box satisfies the row."""
    w_max, reach = 0.2, 1.0
    s = D.DistanceInfo(np.array([2.0, 0.0]), np.array([-0.75, 0.0]), 0.15, 0.0, 0.05,
                       np.zeros(2), reach, 1.0, 1.0, RHO4)
    assert D.exponential_distance_barrier(s) > 0 and D.exponential_distance_psi1(s) >= 0
    a, b = D.exponential_distance_row(s)
    assert b + w_max * np.abs(a).sum() < 0


# --------------------------------------------------------------------------- between samples
def sampled_min(dp, dv, da, dt, n=20001):
    tau = np.linspace(0, dt, n)[:, None]
    x = dp + dv * tau + 0.5 * da * tau * tau
    return np.linalg.norm(x, axis=1).min()


@pytest.mark.parametrize("m", [1, 2, 3])
def test_held_minimum_distance_against_dense_sampling(m):
    rng = np.random.default_rng(50 + m)
    dp, dv, da = rng.normal(size=(300, m)), rng.normal(size=(300, m)) * 3, rng.normal(
        size=(300, m)) * 5
    dt = 0.7
    dist, tau = D.held_min_distance(dp, dv, da, dt)
    inside = 0
    for k in range(300):
        dense = sampled_min(dp[k], dv[k], da[k], dt)
        # attained, so never below the true minimum; and no farther above it than the grid
        x = dp[k] + dv[k] * tau[k] + 0.5 * da[k] * tau[k] ** 2
        assert dist[k] == pytest.approx(np.linalg.norm(x), rel=1e-14)
        assert dist[k] <= dense + 1e-12
        speed = np.linalg.norm(dv[k]) + np.linalg.norm(da[k]) * dt
        assert dense - dist[k] <= speed * dt / 20000
        inside += 0 < tau[k] < dt
        assert 0 <= tau[k] <= dt
    assert inside > 50  # the minimum inside the period, not only at an end


def test_held_minimum_distance_exact_cases():
    # a straight line (no acceleration): closest approach at -dp.dv/|dv|^2
    dp, dv = np.array([1.0, 2.0]), np.array([-1.0, -0.5])
    t_star = -(dp @ dv) / (dv @ dv)
    dist, tau = D.held_min_distance(dp, dv, np.zeros(2), 10.0)
    assert tau == pytest.approx(t_star, rel=1e-14)
    assert dist == pytest.approx(np.linalg.norm(dp + dv * t_star), rel=1e-12)
    # a parabola through the origin at tau = 0.3: the distance reaches 0 there
    da, dv = np.array([2.0, -1.0]), np.array([0.5, 1.5])
    dp = -(dv * 0.3 + 0.5 * da * 0.09)
    dist, tau = D.held_min_distance(dp, dv, da, 1.0)
    assert dist == pytest.approx(0.0, abs=1e-12) and tau == pytest.approx(0.3, abs=1e-9)
    # standing still, and a period of length 0
    assert D.held_min_distance([3.0, 4.0], [0.0, 0.0], [0.0, 0.0], 1.0) == (5.0, 0.0)
    assert D.held_min_distance([3.0, 4.0], [1.0, 1.0], [1.0, 0.0], 0.0)[0] == 5.0
    # the helpers: a pair, and an obstacle's surface
    got = D.held_pair_distance([1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0],
                               [0.0, 0.0], 1.0)
    assert got == (1.0, 0.0)
    got, _ = D.held_obstacle_distance([2.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.5, 1.0)
    assert got == pytest.approx(0.5)
    with pytest.raises(ScenarioError, match="dt = -1.0, expected a finite period >= 0"):
        D.held_min_distance([1.0], [0.0], [0.0], -1.0)
    with pytest.raises(ScenarioError, match="expected one shape"):
        D.held_min_distance([1.0, 0.0], [0.0], [0.0], 1.0)


def test_inside_accepts_a_state_within_the_safety_distance_for_the_exponential_rows():
    """pair_info / obstacle_info(inside=True): the exponential row is defined there (and
    is what the compiled QP1 step uses); the braking-distance row is not finite."""
    s = D.pair_info(0, 1, [0.0, 0.0], [0.3, 0.0], [0.05, 0.0], [0.0, 0.0], 1.0, 1.0, 0.1,
                    [0.0, 0.0], 0.2, inside=True)
    a, b = D.exponential_distance_row(s)
    assert np.isfinite(a).all() and np.isfinite(b)
    with np.errstate(invalid="ignore"):  # the square root of a negative number: nan
        assert not np.isfinite(D.braking_distance_row(s)[1])
    s = D.obstacle_info(0, 0, [0.1, 0.0], [0.0, 0.0], [0.0, 0.0], 0.5, 1.0, 0.1, [0.0, 0.0],
                        0.2, inside=True)
    assert s.reach == 0.7 and np.isfinite(D.exponential_distance_row(s)[1])


# --------------------------------------------------------------------------- over one held period
def ref_sampled_need(d, sigma, big_gamma, reach, dt, a_bar):
    """The least worst-case radial acceleration over a period (§11), by bisection on the
    end-of-period condition written out here (not the closed form the library uses)."""
    gamma_s = 0.999 * big_gamma
    chord = reach + a_bar * dt**2 / 8
    eps = a_bar**2 * dt**3 / (16 * chord)
    bound = chord + eps**2 / (2 * gamma_s)
    rate = sigma - eps

    def end_room(a):  # increasing in a: a later stop, farther apart
        position, velocity = d + rate * dt + a * dt * dt / 2, rate + a * dt
        return position - bound - max(-velocity, 0.0) ** 2 / (2 * gamma_s)

    lo, hi = -1e7, 1e7
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (lo, mid) if end_room(mid) >= 0 else (mid, hi)
    return hi, eps


def sampled_pair(rng, m, obstacle=False):
    st = random_pair(rng, m, obstacle)
    dt = float(rng.choice([1e-3, 1e-2, 0.05, 0.2]))
    a_bar = rng.uniform(1.0, 6.0)
    return st, dt, a_bar


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("obstacle", [False, True])
def test_sampled_braking_distance_row_is_its_condition(m, obstacle):
    """b of the sampled row against the end-of-period condition solved by bisection, term by
    term; the margin and its square, the chord's dip and the split each change b by far more
    than the tolerance at most states."""
    rng = np.random.default_rng(70 + 10 * m + obstacle)
    got, terms, eps_seen = [], [], []
    for _ in range(300):
        st, dt, a_bar = sampled_pair(rng, m, obstacle)
        s = D.DistanceInfo(**st)
        w = rng.uniform(-2, 2, m)
        a, b = D.sampled_braking_distance_row(s, dt, a_bar)
        d = np.linalg.norm(st["dp"])
        n = st["dp"] / d
        np.testing.assert_allclose(a, n, rtol=1e-15)
        need, eps = ref_sampled_need(d, dot(n, st["dv"]), st["gamma"] + st["gamma_other"],
                                     st["reach"], dt, a_bar)
        share = st["gamma"] / (st["gamma"] + st["gamma_other"])
        got.append(a @ w + b)
        terms.append([dot(n, w), dot(n, st["f_hat"]), -st["alpha"] * np.abs(n).sum(),
                      -share * need])
        eps_seen.append(eps / dt > 1e-9 * abs(need))  # the margin shows in b
    scale = np.abs(np.array(terms)).sum(axis=1)
    np.testing.assert_array_less(np.abs(np.array(got) - np.array(terms).sum(axis=1)),
                                 1e-10 * scale)
    assert np.mean(eps_seen) > 0.5


def test_sampled_distance_functions_compile_to_the_same_numbers():
    rng = np.random.default_rng(5)

    @njit
    def compiled(s, dt, a_bar):
        a, b = D.sampled_braking_distance_row(s, dt, a_bar)
        return a, b, D.sampled_distance_barrier(s, dt, a_bar)

    for m in (1, 2, 3):
        st, dt, a_bar = sampled_pair(rng, m)
        s = D.DistanceInfo(**{k: (np.asarray(v, dtype=float) if k in ("dp", "dv", "f_hat")
                                  else float(v)) for k, v in st.items()})
        a, b, h = compiled(s, dt, a_bar)
        a0, b0 = D.sampled_braking_distance_row(s, dt, a_bar)
        np.testing.assert_array_equal(a, a0)
        assert b == b0 and h == D.sampled_distance_barrier(s, dt, a_bar)


def test_each_row_along_dp_is_its_row_bit_for_bit_in_numpy_and_compiled():
    # the plane's step reads each family as (c, b) and writes c * dp: the same bits as the
    # row's normal and constant, here and compiled (where inner_along and norm1_along sum
    # c * x without forming it), stacked too
    rng = np.random.default_rng(11)

    @njit
    def along(s, dt, a_bar):
        out = np.empty((5, s.dp.shape[0] + 1))
        rows = (D.braking_distance_row_along(s), D.exponential_distance_row_along(s),
                D.sampled_braking_distance_row_along(s, dt, a_bar),
                D.sampled_distance_row_along(s, dt, a_bar), D.overlap_row_along(s))
        for r in range(5):
            c, b = rows[r]
            for k in range(s.dp.shape[0]):
                out[r, k] = c * s.dp[k]
            out[r, -1] = b
        return out

    @njit
    def arrays(s, dt, a_bar):
        out = np.empty((5, s.dp.shape[0] + 1))
        rows = (D.braking_distance_row(s), D.exponential_distance_row(s),
                D.sampled_braking_distance_row(s, dt, a_bar),
                D.sampled_distance_row(s, dt, a_bar), D.overlap_row(s))
        for r in range(5):
            a, b = rows[r]
            out[r, :-1] = a
            out[r, -1] = b
        return out

    families = [(D.braking_distance_row, D.braking_distance_row_along, False),
                (D.exponential_distance_row, D.exponential_distance_row_along, False),
                (D.sampled_braking_distance_row, D.sampled_braking_distance_row_along, True),
                (D.sampled_distance_row, D.sampled_distance_row_along, True),
                (D.overlap_row, D.overlap_row_along, False)]
    infos = []
    for m in (1, 2, 3):
        for _ in range(4):
            st, dt, a_bar = sampled_pair(rng, m)
            s = D.DistanceInfo(**{k: (np.asarray(v, dtype=float) if k in ("dp", "dv", "f_hat")
                                      else float(v)) for k, v in st.items()})
            infos.append(s)
            got = along(s, dt, a_bar)
            np.testing.assert_array_equal(got, arrays(s, dt, a_bar))
            for r, (row, row_along, period) in enumerate(families):
                args = (s, dt, a_bar) if period else (s,)
                a, b = row(*args)
                c, b2 = row_along(*args)
                np.testing.assert_array_equal(D.times(c, s.dp), a)
                assert b2 == b
                np.testing.assert_array_equal(got[r, :-1], a)  # compiled = numpy, bit for bit
                assert got[r, -1] == b
    stacked = D.DistanceInfo(*(np.stack(f) for f in zip(*infos[4:8], strict=True)))
    for row, row_along, period in families:
        args = (stacked, dt, a_bar) if period else (stacked,)
        (a, b), (c, b2) = row(*args), row_along(*args)
        np.testing.assert_array_equal(D.times(c, stacked.dp), a)
        np.testing.assert_array_equal(b2, b)


def held_distances(dp, dv, acc_pieces, dt, n=4001):
    """Distance at n instants of a period whose relative acceleration changes at dt/3 and
    2dt/3 (three held pieces), and the end state."""
    taus = np.linspace(0.0, dt, n)
    out = np.empty(n)
    p, v, t0 = np.array(dp, dtype=float), np.array(dv, dtype=float), 0.0
    cuts = [dt / 3, 2 * dt / 3, dt]
    k = 0
    for piece, end in enumerate(cuts):
        a = acc_pieces[piece]
        while k < n and taus[k] <= end + 1e-18:
            tau = taus[k] - t0
            out[k] = np.linalg.norm(p + v * tau + 0.5 * a * tau * tau)
            k += 1
        tau = end - t0
        p, v, t0 = p + v * tau + 0.5 * a * tau * tau, v + a * tau, end
    return out, p, v


@pytest.mark.parametrize("m", [2, 3])
def test_the_sampled_rows_keep_the_pair_apart_between_samples_and_in_the_safe_set(m):
    """Both agents on their sampled rows' boundaries (each takes exactly its share), the
    drifts at their worst along the pair's direction or anywhere in their bands and switching
    within the period: the distance, sampled densely, never goes below r + D_s, and at the
    next sample the pair is again in the sampled barrier's safe set (judged along its new
    direction)."""
    rng = np.random.default_rng(90 + m)
    tested, tight = 0, 0
    q, alpha_i, alpha_j = 1.5, 0.1, 0.15
    for k in range(30_000):
        if tested == 300:
            break
        reach = rng.uniform(0.2, 0.6)
        dt = float(rng.choice([1e-2, 0.05, 0.1]))
        direction = rng.normal(size=m)
        direction /= np.linalg.norm(direction)
        dp = direction * (reach + rng.uniform(0.0, 0.5))
        along = k % 2 == 0  # half of them closing in head on: the barrier is then tight
        dv = rng.uniform(-1.5, 1.5, m) * (0.02 if along else 1.0) + \
            (direction * rng.uniform(-1.5, 0.0) if along else 0.0)
        f_i, f_j = rng.uniform(-0.05, 0.05, m), rng.uniform(-0.05, 0.05, m)
        g_i, g_j = q - alpha_i - 0.05, q - alpha_j - 0.05
        a_bar = math.sqrt(m) * (2 * q + alpha_i + alpha_j + 0.1)  # |a_i - a_j| for any w, d
        s_i = D.DistanceInfo(dp, dv, g_i, g_j, alpha_i, f_i, reach, 1.0, 1.0, 1.0)
        s_j = D.DistanceInfo(-dp, -dv, g_j, g_i, alpha_j, f_j, reach, 1.0, 1.0, 1.0)
        if not D.sampled_distance_barrier(s_i, dt, a_bar) >= 0:
            continue
        rows = []
        for s in (s_i, s_j):  # the input that meets the row exactly, plus a sideways part
            a, b = D.sampled_braking_distance_row(s, dt, a_bar)
            side = rng.uniform(-q, q, m) * (0.02 if along else 1.0)
            w = side - a * (a @ side + b)  # a @ w + b = 0
            rows.append((a, b, w))
        (a_i, b_i, w_i), (a_j, b_j, w_j) = rows
        if np.abs(w_i).max() > q or np.abs(w_j).max() > q:
            continue  # outside the box: a_bar would not bound it
        n = dp / np.linalg.norm(dp)
        pieces = []
        for _piece in range(3):
            if rng.random() < 0.6:  # the worst drifts along n: pushing the pair together
                d_i, d_j = f_i - alpha_i * np.sign(n), f_j + alpha_j * np.sign(n)
            else:
                d_i = f_i + rng.uniform(-alpha_i, alpha_i, m)
                d_j = f_j + rng.uniform(-alpha_j, alpha_j, m)
            pieces.append((w_i + d_i) - (w_j + d_j))
        dist, p_end, v_end = held_distances(dp, dv, pieces, dt)
        assert dist.min() >= reach * (1 - 1e-12), (dist.min(), reach)
        end = D.DistanceInfo(p_end, v_end, g_i, g_j, alpha_i, f_i, reach, 1.0, 1.0, 1.0)
        h_end = D.sampled_distance_barrier(end, dt, a_bar)
        assert h_end >= -1e-12, h_end
        tested += 1
        tight += h_end < 1e-3
    assert tested == 300 and tight >= 30, (tested, tight)


def test_qp2_sd_asks_both_rows_and_each_binds_somewhere():
    """sampled_distance_row: (D1) and the period's row have the same normal, so the row is
    the smaller b of the two; on random pairs each is the smaller at some states."""
    rng = np.random.default_rng(8)
    which = []
    for _ in range(400):
        st, dt, a_bar = sampled_pair(rng, int(rng.integers(1, 4)))
        s = D.DistanceInfo(**st)
        a, b = D.sampled_distance_row(s, dt, a_bar)
        a1, b1 = D.braking_distance_row(s)
        a2, b2 = D.sampled_braking_distance_row(s, dt, a_bar)
        np.testing.assert_array_equal(a, a1)
        np.testing.assert_array_equal(a, a2)
        assert b == min(b1, b2)
        which.append(b1 < b2)
    assert 5 <= sum(which) <= len(which) - 5, sum(which)  # (D1) is the tighter at most
    inside = D.DistanceInfo(**{**st, "dp": st["dp"] / np.linalg.norm(st["dp"]) * 0.5 * st["reach"]})
    with np.errstate(invalid="ignore"):
        assert not np.isfinite(D.sampled_distance_row(inside, dt, a_bar)[1])  # (D1) is not


def _best_input_on_the_boundary(dt, obstacle):
    """The least, over states on h^s = 0 closing in along an axis, of an agent's row at its
    best input along n (q g on the axis), with the plane scenarios' bounds."""
    qg, alpha, d_s = 1.5, 0.1, 0.2
    gamma, other = qg - alpha, (0.0 if obstacle else qg - alpha)
    a_bar = (1 if obstacle else 2) * math.sqrt(2) * (qg + alpha)  # every input and drift
    worst = np.inf
    for gap in np.linspace(0.0, 2.0, 401):
        probe = D.DistanceInfo(np.array([1.0, 0.0]), np.zeros(2), gamma, other, alpha,
                               np.zeros(2), d_s, 1.0, 1.0, 1.0)
        d = D.sampled_distance_bound(probe, dt, a_bar) + gap
        sigma = -math.sqrt(2 * 0.999 * (gamma + other) * gap)  # on the boundary h^s = 0
        s = probe._replace(dp=np.array([d, 0.0]), dv=np.array([sigma, 0.0]))
        assert abs(D.sampled_distance_barrier(s, dt, a_bar)) <= 1e-12 * (1 + d)
        a, b = D.sampled_braking_distance_row(s, dt, a_bar)
        worst = min(worst, float(np.abs(a).sum() * qg + b))
    return worst


def test_one_sampled_row_alone_can_ask_for_more_than_the_box_at_a_longer_period():
    """What is not proved, measured: a single pair (or a point obstacle, r = 0) on the
    boundary h^s = 0, closing in along an axis, with the plane scenarios' bounds (q g = 1.5,
    alpha = 0.1, D_s = 0.2). The agent's best input along n meets its row at every such state
    at 10 ms (the obstacle: 20 ms) and falls short at some at 20 ms (30 ms), so the box rows'
    sampling bound does not cover the distance rows. With r + D_s = 0 the row is finite."""
    assert _best_input_on_the_boundary(1e-2, False) > 0 > _best_input_on_the_boundary(2e-2, False)
    assert _best_input_on_the_boundary(2e-2, True) > 0 > _best_input_on_the_boundary(3e-2, True)
    s = D.DistanceInfo(np.array([0.3, 0.1]), np.array([-0.2, 0.0]), 1.4, 1.4, 0.1,
                       np.zeros(2), 0.0, 1.0, 1.0, 1.0)
    assert np.isfinite(D.sampled_braking_distance_row(s, 1e-2, 4.5)[1])


def _turning_worst_case(dt):
    """A pair on the boundary h^s = 0 closing head on, both on their rows' boundaries (the
    radial relative acceleration exactly B), the rest of the acceleration bound spent across
    the pair with the worst initial rate across it, -3/4 a_t dt (§11, step 2): returns the
    barrier at the period's end and eps * dt."""
    gamma, a_bar, reach, sigma = 1.4, 4.5, 0.2, -1.0
    probe = D.DistanceInfo(np.array([1.0, 0.0]), np.zeros(2), gamma, gamma, 0.0, np.zeros(2),
                           reach, 1.0, 1.0, 1.0)
    d = D.sampled_distance_bound(probe, dt, a_bar) + sigma**2 / (2 * 0.999 * 2 * gamma)
    s = probe._replace(dp=np.array([d, 0.0]), dv=np.array([sigma, 0.0]))
    assert abs(D.sampled_distance_barrier(s, dt, a_bar)) < 1e-12
    _, b = D.sampled_braking_distance_row(s, dt, a_bar)
    need = -2.0 * b  # each agent takes half (no drift): b = -B / 2
    across = math.sqrt(a_bar**2 - need**2)
    dv, da = np.array([sigma, -0.75 * across * dt]), np.array([need, across])
    end = probe._replace(dp=s.dp + dv * dt + 0.5 * da * dt * dt, dv=dv + da * dt)
    return D.sampled_distance_barrier(end, dt, a_bar), D.sampled_distance_margin(s, dt, a_bar) * dt


@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_the_turn_of_the_direction_needs_its_margin(dt, monkeypatch):
    """The worst turn of §11's step 2, built: with the margin eps the pair ends the period in
    the safe set, within a few eps * dt of its boundary (the margin is used, not slack);
    without it (eps = 0) the same construction ends outside."""
    h_end, slack = _turning_worst_case(dt)
    assert 0.0 <= h_end < 6.0 * slack, (h_end, slack)
    monkeypatch.setattr(D, "sampled_distance_margin", lambda s, dt, a_bar: 0.0)
    h_end, _ = _turning_worst_case(dt)
    assert h_end < 0.0, h_end
