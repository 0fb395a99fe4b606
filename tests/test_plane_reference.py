"""The plane's compiled step against its reference: the families as cvxpy + Clarabel (issue 26).

Each agent's QP in the plane is built twice from the same family functions: by the compiled
step (:mod:`safecbf.control.plane_step`, solved by the active set) and by
:func:`~safecbf.control.reference.plane_cvxpy_problem` (a cvxpy problem, solved by Clarabel at
the library's reference tolerances). On random states of the swap, the obstacle field and a
small team in R^3, and on states of actual runs (every k-th step of swap-16 and field-32 at
10 ms, and their infeasible agent-steps), the two must give

* the same verdict: Clarabel's ``optimal`` is a solution, its ``infeasible`` the compiled
  step's INFEASIBLE; any other status of Clarabel is no verdict (counted, and at most a few);
* the same input where optimal: ``|w - w_ref| <= 1e-8 * W`` with ``W = max_k q_ik g_i`` the
  agent's input bound (1.5 here, so 1.5e-8 absolute), the scale of every ``w`` in the box.

Only the QP is compared, never the input an infeasible step's policy applies. The compiled
step leaves out distance rows that hold for every input of the box; the reference keeps them,
so the comparison checks that leaving them out changes nothing. A reference with one distance
row's sign flipped fails the comparison (the comparison can fail).
"""

import warnings

import numpy as np
import pytest

from safecbf.control.plane_step import neighbours, plane_arrays, plane_module, step_kernel
from safecbf.control.problem import INFEASIBLE, OPTIMAL
from safecbf.control.reference import plane_cvxpy_problem
from safecbf.control.step import CLARABEL_TOLERANCES
from safecbf.errors import ScenarioError
from safecbf.model import distance as D
from safecbf.model.plane import LineLeader, PlaneScenario
from safecbf.model.plane_scenarios import AGENT, antipodal_swap, entry_radius, obstacle_field
from safecbf.model.scenarios import ring_adjacency
from safecbf.run.plane import simulate_plane

W_TOL = 1e-8  # relative to the agent's input bound max_k q_ik g_i
#: Clarabel's tolerances, tightest first: the library's reference tolerances on
#: infeasibility, tighter ones on the optimum, because w's error goes as the square root of
#: the objective's gap (at a gap of 1e-10 Clarabel's w was seen 1.9e-8 off, on a team-3d
#: state whose exact w is 0). Where Clarabel fails at one (seen at 1e-14 on 3 of 173
#: field-32 states: "solver_error", and once "optimal_inaccurate") the next is tried; the
#: last is the library's own (CLARABEL_TOLERANCES).
LADDER = tuple({**CLARABEL_TOLERANCES, "tol_gap_abs": gap, "tol_gap_rel": gap,
                "tol_feas": min(10 * gap, 1e-10), "tol_ktratio": min(1e4 * gap, 1e-8)}
               for gap in (1e-14, 1e-12, 1e-10))
LEAST_VIOLATION = 3  # the run's default policy (its index in PLANE_POLICIES)


# --------------------------------------------------------------------------- the two sides
def compiled_step(sc, controller, x, v, t, carried=None):
    """One compiled plane step at (x, v, t), driven as simulate_plane drives it."""
    n, m = sc.n_agents, sc.n_axes
    ar = plane_arrays(sc)
    lead, lead_v = sc.leader_state(t)
    used = lead_v if sc.leader_velocity_known else np.zeros(m)
    xi, xi_dot = np.empty((n, m)), np.empty((n, m))
    plane_module(controller)._formation_errors(
        ar["indptr"], ar["indices"], ar["data"], ar["a0"], x, v, sc.offsets,
        np.ascontiguousarray(lead, dtype=float), np.ascontiguousarray(used, dtype=float), xi,
        xi_dot, *[np.empty(n) for _ in range(4)])
    indptr, indices, _ = neighbours(x, sc.sensing_radius)
    w, delta = np.zeros((n, m)), np.zeros(n)
    status, n_rows, violation = np.zeros(n, np.int8), np.zeros(n, np.int64), np.zeros(n)
    carried = np.zeros(n) if carried is None else np.ascontiguousarray(carried, dtype=float)
    step_kernel(controller)(LEAST_VIOLATION, np.ascontiguousarray(x), np.ascontiguousarray(v),
                            xi, xi_dot, ar["axis_data"], ar["agent_data"], ar["scalars"],
                            indptr, indices, ar["centres"], ar["radii"], w, delta, status,
                            n_rows, violation, carried)
    return w, status, n_rows


def clarabel(problem):
    """Solve a reference problem: (w or None, our status code or None: no verdict, statuses)."""
    import cvxpy as cp

    texts = []
    for tolerances in LADDER:
        try:
            with warnings.catch_warnings():  # optimal_inaccurate: classified below
                warnings.filterwarnings("ignore", message="Solution may be inaccurate",
                                        category=UserWarning)
                problem.solve(solver=cp.CLARABEL, **tolerances)
            text = problem.status
        except cp.error.SolverError:
            text = "solver_error"
        texts.append(text)
        if text == cp.OPTIMAL:
            return np.array(problem.w.value, dtype=float), OPTIMAL, texts
        if text == cp.INFEASIBLE:
            return None, INFEASIBLE, texts
    return None, None, texts


class Tally:
    """What a comparison found: states, verdicts, the largest |dw| / W, disagreements."""

    def __init__(self, name):
        self.name, self.n, self.worst = name, 0, 0.0
        self.counts = {"optimal": 0, "infeasible": 0, "no verdict": 0, "implied rows": 0,
                       "looser tolerances": 0, "distance row tight": 0}
        self.disagree, self.silent = [], []

    def add(self, where, w, status, n_kept, problem):
        self.n += 1
        w_ref, s_ref, text = clarabel(problem)
        self.counts["implied rows"] += int(len(problem.rows) - n_kept)
        self.counts["looser tolerances"] += len(text) > 1
        if s_ref is None:
            self.counts["no verdict"] += 1
            self.silent.append((where, int(status), text))
            return
        if s_ref != status:
            self.disagree.append((where, "verdict", int(status), text))
            return
        self.counts["optimal" if s_ref == OPTIMAL else "infeasible"] += 1
        if s_ref == OPTIMAL:
            scale = max(info.w_max for info in problem.infos)
            err = float(np.abs(w - w_ref).max()) / scale
            self.worst = max(self.worst, err)
            self.counts["distance row tight"] += any(  # the rows decide this minimiser
                a @ w + b <= 1e-9 * (1 + abs(b)) for a, b in problem.rows.values())
            if not err <= W_TOL:
                self.disagree.append((where, "w", err, w.tolist(), w_ref.tolist()))

    def check(self, least_infeasible=0, most_no_verdict=2, least_tight=1):
        print(f"\n{self.name}: {self.n} agent-QPs, {self.counts}, largest |dw|/W "
              f"{self.worst:.1e}, disagreements {len(self.disagree)}, no verdict {self.silent}")
        assert not self.disagree, self.disagree[:5]
        assert self.counts["no verdict"] <= most_no_verdict, self.counts
        assert self.counts["infeasible"] >= least_infeasible, self.counts
        assert self.counts["distance row tight"] >= least_tight, self.counts


def compare_state(tally, sc, controller, x, v, t=0.0, carried=None, agents=None, label=""):
    w, status, n_rows = compiled_step(sc, controller, x, v, t, carried)
    n_box = 0
    for i in range(sc.n_agents) if agents is None else agents:
        problem = plane_cvxpy_problem(sc, controller, int(i), x, v, t, carried)
        n_box = len(problem.named) - 1 - len(problem.rows)
        tally.add((label, int(i)), w[i], status[i], n_rows[i], problem)
    return n_box


# --------------------------------------------------------------------------- random states
def spread(rng, n, centre_box, min_gap, m=2, avoid=(), tries=10_000):
    """n random points in a box, pairwise farther apart than min_gap and off the discs."""
    lo, hi = centre_box
    pts = []
    for _ in range(tries):
        p = rng.uniform(lo, hi, m)
        if all(np.linalg.norm(p - q) > min_gap for q in pts) and all(
                np.linalg.norm(p - c) > r for c, r in avoid):
            pts.append(p)
            if len(pts) == n:
                return np.array(pts)
    raise AssertionError("could not place the points")


def small_team_3d():
    """Five agents in R^3, unequal per-axis authority, a known drift, a moving leader whose
    velocity they know, one ball: every term of the rows is exercised."""
    n = 5
    rng = np.random.default_rng(31)
    gamma = 1.2 - 0.1 - 0.05
    fields = {**AGENT, "beta": 0.05, "q": np.array([[1.5, 1.2, 1.8]] * n),
              "f_hat": rng.uniform(-0.05, 0.05, (n, 3)), "leader_velocity_known": True}
    return PlaneScenario(
        adjacency=ring_adjacency(n), leader_weights=np.array([1.0, 0, 0.5, 0, 1.0]),
        x1_0=np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]), x2_0=0.0,
        leader=LineLeader([0.0, 0.0, 0.0], [0.2, -0.1, 0.1]),
        offsets=rng.normal(size=(n, 3)) * 0.5, p=4.0, obstacles=np.array([[2.0, 0.5, 0.5]]),
        radii=np.array([0.4]), D_s=0.2,
        sensing_radius=entry_radius(2 * gamma, np.sqrt(3) * 2 * AGENT["v"], 0.2),
        T=10.0, dt=1e-2, name="team-3d", **fields)


def random_states(sc, rng, count, box, speed=0.9):
    avoid = [(c, r + sc.D_s) for c, r in zip(sc.obstacles, sc.radii, strict=True)]
    for _ in range(count):
        x = spread(rng, sc.n_agents, box, sc.D_s * 1.05, sc.n_axes, avoid)
        v = rng.uniform(-speed, speed, x.shape) * sc.v
        yield x, v, float(rng.uniform(0, sc.T))


def test_random_states_of_the_swap_the_field_and_a_team_in_r3():
    rng = np.random.default_rng(2026)
    tally = Tally("random states")
    swap, field, team = antipodal_swap(16, dt=1e-2), obstacle_field(32, dt=1e-2), \
        small_team_3d()
    for x, v, t in random_states(swap, rng, 6, (-2.0, 2.0)):
        compare_state(tally, swap, "qp2", x, v, t, label="swap")
    for x, v, t in random_states(swap, rng, 1, (-2.0, 2.0)):
        compare_state(tally, swap, "qp1", x, v, t, label="swap qp1")
    accepted = 0
    for _ in range(100):  # the formation where it meets the discs, jostled
        if accepted == 3:
            break
        t = float(rng.uniform(15, 35))
        lead, _ = field.leader_state(t)
        x = lead + field.offsets + rng.normal(size=field.offsets.shape) * 0.1
        for c, r in zip(field.obstacles, field.radii, strict=True):  # inside: to the margin
            out = x - c
            gap = np.linalg.norm(out, axis=1, keepdims=True)
            reach = r + field.D_s + rng.uniform(0.01, 0.3, gap.shape)
            x = np.where(gap < reach, c + out / gap * reach, x)
        d = np.linalg.norm(x[:, None] - x[None], axis=2) + np.eye(field.n_agents)
        if d.min() <= field.D_s:
            continue
        v = rng.uniform(-0.9, 0.9, x.shape)
        compare_state(tally, field, "qp2", x, v, t, label="field")
        accepted += 1
    assert accepted == 3
    for x, v, t in random_states(team, rng, 12, (-0.5, 2.5)):
        compare_state(tally, team, "qp2", x, v, t, label="team-3d")
    carried = rng.uniform(0, 0.3, 16) * (rng.random(16) < 0.5)  # shortfalls taken on
    for x, v, t in random_states(swap, rng, 1, (-2.0, 2.0)):
        compare_state(tally, swap, "qp2", x, v, t, carried=carried, label="swap carried")
    tally.check(least_infeasible=10, least_tight=50)
    assert tally.counts["optimal"] >= 100 and tally.counts["implied rows"] > 0


# --------------------------------------------------------------------------- states of runs
@pytest.mark.parametrize("make, every, stride", [
    (lambda: antipodal_swap(16, dt=1e-2), 250, 12),
    (lambda: obstacle_field(32, dt=1e-2), 1200, 1),
])
def test_states_of_runs_every_kth_step_and_infeasible_agent_steps(make, every, stride):
    """Every agent at every k-th step, and the run's infeasible agent-steps (every
    ``stride``-th of them), each with the shortfalls its neighbours carried from the step
    before (the least-violation policy's, the run's default)."""
    sc = make()
    r = simulate_plane(sc, "qp2")
    tally = Tally(f"{sc.name} run states")

    def carried(k):
        last = r.violation[k - 1] if k else np.zeros(sc.n_agents)
        return np.where(np.isfinite(last), last, 0.0)

    for k in range(0, r.steps_completed, every):
        compare_state(tally, sc, "qp2", r.x[k], r.v[k], r.t[k], carried(k), label=f"k={k}")
    bad = np.argwhere(r.status != 0)[::stride]
    for k in np.unique(bad[:, 0]):
        agents = bad[bad[:, 0] == k, 1]
        compare_state(tally, sc, "qp2", r.x[k], r.v[k], r.t[k], carried(k), agents=agents,
                      label=f"k={k}")
    tally.check(least_infeasible=min(len(bad), 20), least_tight=10)


# --------------------------------------------------------------------------- the comparison bites
def test_a_flipped_distance_row_fails_the_comparison(monkeypatch):
    """One distance row's sign flipped in the reference (the first row the family returns
    for each problem): the comparison finds the difference at every state where the row
    counts."""
    sc = antipodal_swap(16, dt=1e-2)
    rng = np.random.default_rng(4)
    x, v, t = next(random_states(sc, rng, 1, (-2.0, 2.0)))
    honest = Tally("honest")
    compare_state(honest, sc, "qp2", x, v, t, label="honest")
    assert not honest.disagree

    family = D.braking_distance_row
    calls = {"n": 0}

    def one_flipped(s):
        a, b = family(s)
        calls["n"] += 1
        return (-a, -b) if calls["n"] == 1 else (a, b)

    monkeypatch.setattr(D, "braking_distance_row", one_flipped)
    flipped = Tally("flipped")
    w, status, n_rows = compiled_step(sc, "qp2", x, v, t)
    for i in range(sc.n_agents):
        calls["n"] = 0
        problem = plane_cvxpy_problem(sc, "qp2", i, x, v, t)
        if problem.rows:
            flipped.add(i, w[i], status[i], n_rows[i], problem)
    assert flipped.n >= 10
    assert len(flipped.disagree) >= flipped.n - 1, (flipped.n, flipped.disagree)


def test_a_pair_inside_the_safety_distance_is_refused_and_infeasible():
    sc = antipodal_swap(16, dt=1e-2)
    x = np.array(sc.x1_0, dtype=float)
    x[1] = x[0] + np.array([0.1, 0.05])  # inside D_s = 0.2
    v = np.zeros_like(x)
    _, status, _ = compiled_step(sc, "qp2", x, v, 0.0)
    assert status[0] == INFEASIBLE and status[1] == INFEASIBLE
    with pytest.raises(ScenarioError, match="agents 1 and 2 are in collision"):
        plane_cvxpy_problem(sc, "qp2", 0, x, v)


def test_qp1_within_the_safety_distance_and_the_clf_controller_agree_with_the_reference():
    """QP1's exponential rows are defined inside the safety distance (no square root), so the
    compiled step solves QP1 there and the reference must build the same QP: pairs 0.1 and
    0.02 m apart (D_s = 0.2), one at the same position, an agent inside an obstacle's margin
    and one inside the obstacle. The CLF controller (box rows (9) only) on random states."""
    rng = np.random.default_rng(11)
    swap, field = antipodal_swap(16, dt=1e-2), obstacle_field(32, dt=1e-2)
    tally = Tally("qp1 inside D_s")
    for gap in (0.1, 0.02, 0.0):
        x, v, t = next(random_states(swap, rng, 1, (-2.0, 2.0)))
        x[1] = x[0] + gap * np.array([0.6, 0.8])
        assert (compiled_step(swap, "qp1", x, v, t)[2][:2] > 0).all()  # their rows are kept
        compare_state(tally, swap, "qp1", x, v, t, label=f"swap gap {gap}")
        with pytest.raises(ScenarioError, match="agents 1 and 2 are"):
            plane_cvxpy_problem(swap, "qp2", 0, x, v, t)
    t = 20.0
    lead, _ = field.leader_state(t)
    x = lead + field.offsets
    c, r = field.obstacles[0], field.radii[0]
    x[0] = c + np.array([r + 0.5 * field.D_s, 0.0])  # in the margin
    x[1] = c + np.array([0.0, 0.5 * r])  # inside the disc
    v = rng.uniform(-0.9, 0.9, x.shape)
    v[:2] = 0.0  # at rest inside: the two agents' obstacle rows are not implied by the box
    assert (compiled_step(field, "qp1", x, v, t)[2][:2] > 0).all()
    compare_state(tally, field, "qp1", x, v, t, label="field inside")
    tally.check(least_infeasible=0, least_tight=1)
    assert tally.n == 3 * swap.n_agents + field.n_agents
    clf = Tally("clf")
    for x, v, t in random_states(swap, rng, 2, (-2.0, 2.0)):
        compare_state(clf, swap, "clf", x, v, t, label="swap clf")
    clf.check(least_infeasible=0, most_no_verdict=0, least_tight=0)
    assert clf.counts["optimal"] == 2 * swap.n_agents
