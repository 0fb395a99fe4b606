"""The centralized comparison (issue 26): one cvxpy + Clarabel QP over the whole team.

:func:`~safecbf.control.reference.plane_team_cvxpy_problem` states every agent's CLF and box
rows as its own QP does, every obstacle's row as its own QP does, and each pair's distance
condition once, on both agents' inputs (:func:`~safecbf.control.reference.joint_pair_row`, the
sum of the two split rows). Here:

* the joint row is the pair's robust condition, transcribed independently: for QP2
  :math:`\\dot h_{ij} + \\rho_4 h_{ij}` of :func:`~safecbf.model.distance.braking_distance_hdot`
  and :func:`~safecbf.model.distance.braking_distance_barrier` at the worst drift of both
  bands, for QP1 the exponential condition written out; and no drift in the bands does worse;
* the team problem's agent rows are the agent's own problem's rows, value for value;
* on random states, wherever every agent's own QP is feasible the team's is (the stacked
  solutions satisfy each of its rows: the split rows' sum implies the joint row), and the
  team's solution satisfies every row; on the swap's infeasible steps the team QP is
  feasible where agents' own QPs are not (counted).
"""

import warnings

import cvxpy as cp
import numpy as np
import pytest

from safecbf.control.reference import (
    joint_pair_row,
    plane_cvxpy_problem,
    plane_team_cvxpy_problem,
)
from safecbf.control.rows import CONTROLLERS
from safecbf.control.step import CLARABEL_TOLERANCES
from safecbf.model import distance as D
from safecbf.model.plane_scenarios import antipodal_swap, narrow_gap
from safecbf.run.plane import simulate_plane

ROW_TOL = 1e-7  # a row's violation at Clarabel's solution (its tolerances are 1e-10)


def solve(problem):
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Solution may be inaccurate",
                                    category=UserWarning)
            problem.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
    except cp.error.SolverError:
        return "solver_error"
    return problem.status


# --------------------------------------------------------------------------- the joint row
def _pair(rng, m):
    while True:
        dp = rng.normal(size=m) * 1.5
        if np.linalg.norm(dp) > 0.35:
            break
    dv = rng.normal(size=m)
    g_i, g_j = rng.uniform(0.3, 2.0, 2)
    a_i, a_j = rng.uniform(0.0, 0.3, 2)
    f_i, f_j = rng.uniform(-0.2, 0.2, (2, m))
    rho = rng.uniform(0.3, 2.0, 3)
    s_ij = D.DistanceInfo(dp, dv, g_i, g_j, a_i, f_i, 0.2, *rho)
    s_ji = D.DistanceInfo(-dp, -dv, g_j, g_i, a_j, f_j, 0.2, *rho)
    return s_ij, s_ji, (a_i, a_j, f_i, f_j)


def _exponential_condition(s, da):
    """The exponential condition of the pair, written out: he'' + (r2 + r3) he' + r2 r3 he."""
    he = s.dp @ s.dp - s.reach ** 2
    return (2 * s.dv @ s.dv + 2 * s.dp @ da + (s.rho2 + s.rho3) * 2 * s.dp @ s.dv
            + s.rho2 * s.rho3 * he)


@pytest.mark.parametrize("family", ["braking_distance_row", "exponential_distance_row"])
def test_the_joint_row_is_the_pair_condition_at_the_worst_drift(family):
    rng = np.random.default_rng(11)
    for _ in range(300):
        m = int(rng.integers(1, 4))
        s_ij, s_ji, (al_i, al_j, f_i, f_j) = _pair(rng, m)
        a_i, a_j, b = joint_pair_row(family, s_ij, s_ji)
        w_i, w_j = rng.uniform(-1.5, 1.5, (2, m))
        joint = a_i @ w_i + a_j @ w_j + b

        def condition(d_i, d_j, s_ij=s_ij, w_i=w_i, w_j=w_j, f_i=f_i, f_j=f_j):
            da = (w_i + f_i + d_i) - (w_j + f_j + d_j)
            if family == "braking_distance_row":
                return float(D.braking_distance_hdot(s_ij, da)
                             + s_ij.rho4 * D.braking_distance_barrier(s_ij))
            return float(_exponential_condition(s_ij, da))

        sign = np.sign(s_ij.dp)  # the worst drift pushes i towards j and j towards i
        worst = condition(-al_i * sign, al_j * sign)
        assert joint == pytest.approx(worst, rel=1e-12, abs=1e-12 * (1 + abs(b)))
        for _ in range(5):  # no drift of the bands does worse
            d_i, d_j = rng.uniform(-al_i, al_i, m), rng.uniform(-al_j, al_j, m)
            assert condition(d_i, d_j) >= joint - 1e-12 * (1 + abs(b))


def test_one_share_alone_is_not_the_joint_row():
    """The test above can fail: agent i's split row alone misses agent j's share."""
    rng = np.random.default_rng(12)
    s_ij, s_ji, _ = _pair(rng, 2)
    a_i, b_i = D.braking_distance_row(s_ij)
    _, _, b = joint_pair_row("braking_distance_row", s_ij, s_ji)
    assert abs(b - b_i) > 1e-3


# --------------------------------------------------------------------------- the team problem
def _spread(rng, sc, box, tries=20_000):
    lo, hi = box
    pts = []
    for _ in range(tries):
        p = rng.uniform(lo, hi, sc.n_axes)
        if all(np.linalg.norm(p - q) > 1.05 * sc.D_s for q in pts) and all(
                np.linalg.norm(p - c) > r + 1.05 * sc.D_s
                for c, r in zip(sc.obstacles, sc.radii, strict=True)):
            pts.append(p)
            if len(pts) == sc.n_agents:
                return np.array(pts)
    raise AssertionError("could not place the agents")


def _states(seed, count=10, speed=0.5):
    """Random states of swap-10 (crowded near the centre) and gap-8 (at the wall)."""
    rng = np.random.default_rng(seed)
    swap, gap = antipodal_swap(10, dt=1e-2), narrow_gap(8, dt=1e-2)
    for _ in range(count):
        yield swap, _spread(rng, swap, (np.array([-2.0, -2.0]), np.array([2.0, 2.0]))), \
            rng.uniform(-speed, speed, (10, 2)), float(rng.uniform(0, 20))
    for _ in range(count):  # at the wall: obstacle rows on both sides of the gap
        yield gap, _spread(rng, gap, (np.array([-2.0, -1.2]), np.array([1.2, 1.2]))), \
            rng.uniform(-speed, speed, (8, 2)), float(rng.uniform(15, 30))


def _rows_hold(team, tol):
    """Every constraint of the team problem at its variables' values, and the pair rows
    evaluated from their coefficients: the largest violation."""
    worst = max(float(np.max(c.violation())) for c in team.named.values())
    w = team.w.value
    for (i, j), (a_i, a_j, b) in team.pair_rows.items():
        worst = max(worst, -(a_i @ w[i] + a_j @ w[j] + b))
    for (i, _), (a, b) in team.obstacle_rows.items():
        worst = max(worst, -(a @ w[i] + b))
    return worst <= tol, worst


def test_the_team_rows_of_an_agent_are_its_own_problems_rows():
    sc, x, v, t = next(_states(3))
    team = plane_team_cvxpy_problem(sc, "qp2", x, v, t)
    rng = np.random.default_rng(3)
    w = rng.uniform(-1.5, 1.5, x.shape)
    delta = rng.uniform(0, 1, sc.n_agents)
    team.w.value, team.delta.value = w, delta
    compared = 0
    for i in range(sc.n_agents):
        own = plane_cvxpy_problem(sc, "qp2", i, x, v, t)
        own.w.value, own.delta.value = w[i], delta[i]
        for name, con in own.named.items():
            if name.startswith(("neighbour", "obstacle")):
                continue
            other = team.named[f"agent {i + 1}: {name}"]
            assert float(other.expr.value) == pytest.approx(float(con.expr.value), abs=1e-12)
            compared += 1
        for name, (a, b) in own.rows.items():  # obstacle rows: the same coefficients
            if name.startswith("obstacle"):
                o = int(name.split()[1].rstrip(":")) - 1
                ta, tb = team.obstacle_rows[(i, o)]
                assert np.array_equal(ta, a) and tb == b
    assert compared == sc.n_agents * (1 + len(CONTROLLERS["qp2"].row_names) * sc.n_axes)


def test_the_team_qp_is_feasible_wherever_every_agents_qp_is():
    counts = {"states": 0, "all agents feasible": 0, "team feasible, some agent not": 0,
              "both infeasible": 0, "pair rows": 0, "obstacle rows": 0}
    worst = 0.0
    for sc, x, v, t in _states(2026):
        counts["states"] += 1
        own = [plane_cvxpy_problem(sc, "qp2", i, x, v, t) for i in range(sc.n_agents)]
        verdicts = [solve(p) for p in own]
        assert set(verdicts) <= {"optimal", "infeasible"}, verdicts
        team = plane_team_cvxpy_problem(sc, "qp2", x, v, t)
        counts["pair rows"] += len(team.pair_rows)
        counts["obstacle rows"] += len(team.obstacle_rows)
        if all(s == "optimal" for s in verdicts):
            counts["all agents feasible"] += 1
            # the agents' solutions, stacked, satisfy every row of the team problem
            team.w.value = np.array([p.w.value for p in own])
            team.delta.value = np.array([float(p.delta.value) for p in own])
            ok, by = _rows_hold(team, ROW_TOL)
            assert ok, (counts, by)
            assert solve(team) == "optimal"
        else:
            status = solve(team)
            assert status in ("optimal", "infeasible"), status
            key = "team feasible, some agent not" if status == "optimal" else "both infeasible"
            counts[key] += 1
        if team.status == "optimal":
            ok, by = _rows_hold(team, ROW_TOL)
            worst = max(worst, by)
            assert ok, by
    print("\nteam QP on random states:", counts,
          f"largest row violation {worst:.1e} (0: every row held)")
    assert counts["all agents feasible"] >= 8 and counts["pair rows"] > 0
    assert counts["obstacle rows"] > 0


def test_on_the_swaps_infeasible_steps_the_team_qp_is_feasible_where_agents_are_not():
    """States of a swap-16 run at 10 ms where some agent's own QP (no shortfall carried) is
    infeasible: the team QP is solved there and its solution checked; the count is shown."""
    sc = antipodal_swap(16, dt=1e-2)
    r = simulate_plane(sc, "qp2")
    steps = np.flatnonzero((r.status != 0).any(axis=1))
    tally = {"states": 0, "some agent infeasible": 0, "team feasible there": 0}
    for k in steps[:: max(1, len(steps) // 8)]:
        x, v, t = r.x[k], r.v[k], r.t[k]
        verdicts = [solve(plane_cvxpy_problem(sc, "qp2", i, x, v, t)) for i in range(16)]
        team = plane_team_cvxpy_problem(sc, "qp2", x, v, t)
        status = solve(team)
        tally["states"] += 1
        if any(s == "infeasible" for s in verdicts):
            tally["some agent infeasible"] += 1
            tally["team feasible there"] += status == "optimal"
        if status == "optimal":
            ok, by = _rows_hold(team, ROW_TOL)
            assert ok, (k, by)
    print("\nswap-16 infeasible steps:", tally)
    assert tally["some agent infeasible"] >= 4
    assert tally["team feasible there"] >= 1


def test_the_benchmarks_comparison_replays_the_runs_verdicts():
    """The bench's distributed step, with the run's shortfalls carried, gives the run's own
    verdicts; its counts are consistent (the centralized QP is counted feasible only where it
    was solved, at most at every state where an agent's QP was infeasible)."""
    from safecbf.bench import centralized_plane

    (row,) = centralized_plane(sizes=(10,), n_states=4, max_solve_s=60.0)
    print("\nbench swap-10:", {k: row[k] for k in (
        "states", "run_infeasible", "fresh_infeasible", "central_feasible_where_run_not",
        "central_feasible_where_fresh_not", "central_infeasible", "replay_differs")})
    assert row["states"] == 4 and row["replay_differs"] == 0
    assert row["run_infeasible"] >= 1  # half the states are taken among infeasible steps
    assert row["central_feasible_where_run_not"] <= row["run_infeasible"]
    assert row["central_feasible_where_fresh_not"] <= row["fresh_infeasible"]
    assert row["central_no_verdict"] == 0 and not row["stopped"]
    assert len(row["build"]) == len(row["solve"]) == len(row["step"]) == 4
