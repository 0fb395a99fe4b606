"""A team in R^m (issue 26): the line reproduced bit for bit, safety measured between samples.

The plane's run (:func:`safecbf.run.plane.simulate_plane`) with m = 1, no formation, no
obstacles and no distance rows is the line's :func:`safecbf.simulate` on every paper scenario,
bit for bit; the swap and the obstacle field keep every distance and every bound between
samples; the same team without distance rows collides; an infeasible step's least-violation
input is the one of the box that violates the distance rows least (checked against an LP and
against braking), and it keeps the dense 64-agent swap's distances where full braking collides;
bad inputs are refused in one line.
"""


import math

import numpy as np
import pytest

import safecbf
from safecbf.control.plane_step import neighbours, step_kernel
from safecbf.errors import InfeasibleStepError, ScenarioError
from safecbf.model import distance as D
from safecbf.model.distance import held_min_distance
from safecbf.model.plane import LineLeader, PlaneScenario, StillLeader
from safecbf.model.plane_scenarios import antipodal_swap, obstacle_field
from safecbf.model.scenarios import FIGURES, PAPER_CONTROLLER, paper
from safecbf.run.plane import held_gap, simulate_plane

#: Steps of the line comparison: fig2's QP1 first becomes infeasible at step 11627, so its
#: run covers the midpoint policy too.
LINE_STEPS = {"fig2": 12_000}


@pytest.mark.parametrize("figure", FIGURES)
def test_m1_is_the_line_bit_for_bit(figure):
    sc = paper(figure)
    steps = LINE_STEPS.get(figure, 1500)
    line = safecbf.simulate(sc, PAPER_CONTROLLER[figure], steps=steps)
    plane = simulate_plane(PlaneScenario.from_line(sc), PAPER_CONTROLLER[figure],
                           on_infeasible="midpoint", steps=steps)
    assert np.array_equal(line.x1, plane.x[:, :, 0])
    assert np.array_equal(line.x2, plane.v[:, :, 0])
    assert np.array_equal(line.w, plane.w[:, :, 0])
    assert np.array_equal(line.delta, plane.delta)
    assert np.array_equal(line.status, plane.status)
    assert plane.summary()["infeasible_agent_steps"] == int(np.count_nonzero(line.status))
    if figure == "fig2":
        assert np.count_nonzero(line.status) > 0  # the policy was exercised


def test_held_gap_is_held_min_distance_and_dense_sampling():
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(300):
        m = int(rng.integers(1, 4))
        cases.append((rng.normal(size=m), rng.normal(size=m) * 2, rng.normal(size=m) * 3,
                      float(rng.uniform(0.01, 1.5))))
    cases += [(np.array([1.0, 0.0]), np.array([-1.0, 0.0]), np.zeros(2), 2.0),  # through 0
              (np.array([1.0, 1.0]), np.zeros(2), np.zeros(2), 0.5),  # at rest
              (np.array([0.5, 0.0]), np.array([-1.0, 0.3]), np.array([2.0, 0.0]), 1.0)]
    for dp, dv, da, dt in cases:
        gap, tau = held_gap(dp, dv, da, dt)
        ref, _ = held_min_distance(dp, dv, da, dt)
        tt = np.linspace(0.0, dt, 20001)
        dense = np.linalg.norm(dp + dv * tt[:, None] + 0.5 * da * tt[:, None] ** 2, axis=1)
        assert 0.0 <= tau <= dt
        assert gap == pytest.approx(ref, abs=1e-12, rel=1e-10)
        assert gap <= dense.min() + 1e-12
        assert gap >= dense.min() - (np.linalg.norm(dv) + np.linalg.norm(da) * dt) * dt / 2e4


def test_neighbours_are_every_pair_within_the_radius():
    rng = np.random.default_rng(5)
    x = rng.uniform(-3, 3, size=(200, 2))
    indptr, indices, pairs = neighbours(x, 0.7)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    for i in range(200):
        expect = np.flatnonzero((d[i] <= 0.7) & (np.arange(200) != i))
        assert indices[indptr[i]:indptr[i + 1]].tolist() == expect.tolist()
    assert len(pairs) == int(np.count_nonzero(np.triu(d <= 0.7, 1)))


def _safe(summary):
    assert summary["collisions"] == 0
    assert summary["obstacle_hits"] == 0
    assert summary["min_pair_distance"] >= summary["D_s"]
    assert all(v == 0.0 for v in summary["bound_excess"].values()), summary["bound_excess"]


@pytest.fixture(scope="module")
def swap16():
    return simulate_plane(antipodal_swap(16, dt=1e-2), "qp2")  # least_violation, the default


@pytest.fixture(scope="module")
def swap16_brake():
    return simulate_plane(antipodal_swap(16, dt=1e-2), "qp2", on_infeasible="brake")


def test_swap_keeps_every_distance_and_bound_between_samples(swap16):
    s = swap16.summary()
    print("swap-16 qp2 dt=1e-2:", {k: s[k] for k in ("min_pair_distance",
                                                      "infeasible_agent_steps",
                                                      "agents_ever_infeasible",
                                                      "final_formation_error_max")})
    _safe(s)
    assert s["complete"] and s["steps"] == 2500
    # infeasible agent-steps are counted, each one recorded in the statuses
    assert s["infeasible_agent_steps"] == int(np.count_nonzero(swap16.status))
    assert s["infeasible_agent_steps"] == int(swap16.series["infeasible"].sum())
    assert s["final_formation_error_max"] < 0.5  # the swap is done


def test_the_brake_policy_brakes_on_every_axis(swap16_brake):
    sc = antipodal_swap(16, dt=1e-2)
    bad = np.argwhere(swap16_brake.status != 0)
    assert bad.size  # the swap has some; the policy is what they apply
    for k, i in bad[:50]:
        expect = -sc.w_max[i] * np.sign(swap16_brake.v[k, i])
        assert np.array_equal(swap16_brake.w[k, i], expect)
    assert not np.any(swap16_brake.violation)  # only least_violation records a shortfall


def _distance_rows(sc, r, k, i):
    """Agent i's distance rows at step k, from distance.py, less the shortfalls carried from
    step k - 1 (each neighbour's recorded violation): (A, b)."""
    x, v = r.x[k], r.v[k]
    d = np.linalg.norm(x - x[i], axis=1)
    nb = np.flatnonzero((d <= sc.sensing_radius) & (np.arange(sc.n_agents) != i))
    s = D.DistanceInfo(x[i] - x[nb], v[i] - v[nb], sc.gamma_distance[i], sc.gamma_distance[nb],
                       sc.alpha[i], np.broadcast_to(sc.f_hat[i], (len(nb), sc.n_axes)),
                       sc.D_s, *sc.rho[1:])
    a, b = D.braking_distance_row(s)
    carried = r.violation[k - 1, nb] if k else np.zeros(len(nb))
    return a, b - np.where(np.isfinite(carried), carried, 0.0)


def test_least_violation_applies_the_input_of_the_box_that_violates_the_rows_least(swap16):
    """At every infeasible agent-step the input applied keeps the input box, its largest
    violation of a distance row is the one recorded, it is never above the brake input's and
    no input of the box does better by more than the policy's weighting allows (an LP over
    the input box alone, a relaxation: the policy keeps the axes' rows too)."""
    from scipy.optimize import linprog

    sc = antipodal_swap(16, dt=1e-2)
    r = swap16
    bad = np.argwhere(r.status != 0)
    assert len(bad) == r.summary()["infeasible_agent_steps"] > 0
    assert np.all(r.violation[r.status == 0] == 0.0)
    differs = 0
    for k, i in bad[:: max(1, len(bad) // 150)]:
        a, b = _distance_rows(sc, r, k, i)
        w = r.w[k, i]
        t = r.violation[k, i]
        assert np.all(np.abs(w) <= sc.w_max[i] * (1 + 1e-12))
        assert t > 0 and np.max(-(a @ w + b)) == pytest.approx(t, abs=1e-9)
        m = sc.n_axes  # min t over |w_k| <= q g, a w + b + t >= 0
        lp = linprog(np.r_[np.zeros(m), 1.0], A_ub=-np.c_[a, np.ones(len(b))], b_ub=b,
                     bounds=[(-q, q) for q in sc.w_max[i]] + [(None, None)])
        assert lp.status == 0 and lp.fun > 0  # the rows are empty indeed
        assert t >= lp.fun - 1e-9
        brake = -sc.w_max[i] * np.sign(r.v[k, i])
        assert t <= np.max(-(a @ brake + b)) + 1e-9
        differs += not np.array_equal(w, brake)
    assert differs > 0


def test_raise_stops_at_the_first_infeasible_step_with_the_run_so_far(swap16):
    first = int(np.flatnonzero(swap16.series["infeasible"])[0])
    with pytest.raises(InfeasibleStepError) as info:
        simulate_plane(antipodal_swap(16, dt=1e-2), "qp2", on_infeasible="raise")
    partial = info.value.partial_result
    assert partial.steps_completed == first
    assert np.array_equal(partial.x, swap16.x[:first + 1])


def _shown(name, s):
    print(name, {k: s[k] for k in ("collisions", "min_pair_distance", "infeasible_agent_steps",
                                   "final_formation_error_max")})


def test_the_dense_swap_keeps_its_distances_where_braking_collides():
    """The 64-agent swap's first 700 periods at 10 ms (full braking collides from period 511):
    the least-violation policy, its shortfalls taken on by the neighbours, keeps every
    distance; the infeasible agent-steps are counted and shown."""
    sc = antipodal_swap(64, dt=1e-2)
    brake = simulate_plane(sc, "qp2", on_infeasible="brake", steps=700,
                           record="summary").summary()
    least = simulate_plane(sc, "qp2", steps=700, record="summary").summary()
    _shown("swap-64 brake, 700 steps:", brake)
    _shown("swap-64 least_violation, 700 steps:", least)
    assert brake["collisions"] > 0 and brake["min_pair_distance"] < sc.D_s
    _safe(least)
    assert 0 < least["infeasible_agent_steps"] < brake["infeasible_agent_steps"]


@pytest.mark.slow
def test_the_whole_dense_swap_at_10_ms_keeps_every_distance():
    r = simulate_plane(antipodal_swap(64, dt=1e-2), "qp2", record="summary")
    s = r.summary()
    _shown("swap-64 least_violation dt=1e-2:", s)
    _safe(s)
    assert s["complete"] and s["infeasible_agent_steps"] == int(r.series["infeasible"].sum())


def test_obstacle_field_in_formation_keeps_every_distance():
    r = simulate_plane(obstacle_field(32, dt=1e-2), "qp2", record="summary")
    s = r.summary()
    print("field-32 qp2 dt=1e-2:", {k: s[k] for k in ("min_pair_distance",
                                                       "min_obstacle_clearance",
                                                       "infeasible_agent_steps",
                                                       "final_formation_error_max")})
    _safe(s)
    assert math.isfinite(s["min_obstacle_clearance"])  # the obstacles were met
    assert s["min_obstacle_clearance"] < 1.0
    assert s["infeasible_agent_steps"] == int(r.per_agent[4].sum())


def test_without_distance_rows_the_swap_collides():
    sc = antipodal_swap(16, dt=1e-2)
    wrong = PlaneScenario(**{**_fields(sc), "sensing_radius": 0.0})
    s = simulate_plane(wrong, "qp2", record="summary").summary()
    assert s["collisions"] > 0
    assert s["min_pair_distance"] < sc.D_s


def test_qp1_in_the_plane_runs_and_counts():
    s = simulate_plane(antipodal_swap(16, dt=1e-2), "qp1", record="summary").summary()
    print("swap-16 qp1 dt=1e-2:", {k: s[k] for k in ("collisions", "min_pair_distance",
                                                      "infeasible_agent_steps")})
    assert s["steps"] == 2500 and s["infeasible_agent_steps"] >= 0


def _fields(sc):
    names = ("adjacency", "leader_weights", "x1_0", "x2_0", "leader", "offsets", "p", "v",
             "q", "g", "alpha", "beta", "f_hat", "true_mass", "obstacles", "radii", "D_s",
             "sensing_radius", "leader_velocity_known", "k1", "k2", "eps", "lam", "rho",
             "slack_weight", "T", "dt", "name", "provenance")
    return {k: getattr(sc, k) for k in names}


def _base(**changes):
    fields = dict(adjacency=[[0, 1], [1, 0]], leader_weights=[1, 0],
                  x1_0=[[0.0, 0.0], [1.0, 0.0]], x2_0=0.0, leader=StillLeader([0.0, 0.0]),
                  D_s=0.2, sensing_radius=1.5, obstacles=[[0.0, 2.0]], radii=0.5, T=1.0)
    fields.update(changes)
    return fields


BAD = [
    ({"x1_0": [[0.0, 0.0, 0.0, 0.0], [1.0, 0, 0, 0]]}, "x1_0"),
    ({"x2_0": [[0.0], [0.0]]}, "x2_0"),
    ({"x1_0": [[0.0, 0.0], [0.1, 0.0]]}, "x1_0"),          # a collision at t = 0
    ({"x1_0": [[0.0, 1.6], [1.0, 0.0]]}, "x1_0"),          # inside an obstacle's margin
    ({"x1_0": [[0.0, 0.0], [4.0, 0.0]]}, "x1_0"),          # outside the box
    ({"p": [[3.0, -1.0], [3.0, 3.0]]}, "p"),
    ({"q": 0.05, "alpha": 0.1}, "q"),                       # no usable deceleration
    ({"offsets": [[0.0, 0.0]]}, "offsets"),
    ({"obstacles": [[0.0, 2.0, 1.0]]}, "obstacles"),
    ({"radii": -1.0}, "radii"),
    ({"D_s": -0.1}, "D_s"),
    ({"sensing_radius": 0.1}, "sensing_radius"),
    ({"leader": StillLeader([0.0, 0.0, 0.0])}, "leader"),
    ({"leader": LineLeader([0.0, 0.0], [3.0, 0.0])}, "k2"),
    ({"x1_0": [[0.0, float("nan")], [1.0, 0.0]]}, "x1_0"),
    ({"f_hat": 0.5}, "f_hat"),
]


@pytest.mark.parametrize("changes, parameter", BAD)
def test_bad_inputs_are_refused_in_one_line(changes, parameter):
    with pytest.raises(ScenarioError) as info:
        PlaneScenario(**_base(**changes))
    text = str(info.value)
    assert "\n" not in text and "expected" in text and "got" in text, text
    assert info.value.parameter == parameter


@pytest.mark.parametrize("kwargs, parameter", [
    ({"controller": "qp3"}, "controller"), ({"on_infeasible": "relax"}, "on_infeasible"),
    ({"steps": -1}, "steps"), ({"record": "full"}, "record"), ({"record_every": 0},
                                                               "record_every")])
def test_bad_run_arguments_are_refused_in_one_line(kwargs, parameter):
    with pytest.raises(ScenarioError) as info:
        simulate_plane(PlaneScenario(**_base()), **kwargs)
    assert "\n" not in str(info.value) and "expected" in str(info.value)
    assert info.value.parameter == parameter


def test_the_step_kernel_is_compiled_once_per_controller():
    assert step_kernel("qp2") is step_kernel("qp2")


@pytest.mark.filterwarnings("ignore:Animation was deleted")  # its frames drawn by hand
def test_the_plane_animation_draws_each_runs_own_verdicts(swap16_brake):
    """plots.animate_plane: a frame shows the run's positions, outlines in red exactly the
    agents infeasible at that step, and counts the periods below D_s from the run's series."""
    import gc

    import matplotlib.pyplot as plt

    from safecbf.pages import plots

    sc = antipodal_swap(16, dt=1e-2)
    run = swap16_brake
    k = int(np.flatnonzero(run.series["infeasible"])[0])  # a step with an infeasible agent
    frames = run.steps_completed  # one frame per step: frame k shows step k
    anim = plots.animate_plane({"brake": run, "again": run}, sc, frames=frames, dpi=20)
    discs, stamps = anim._func(k)[:2], anim._func(k)[2:]
    for disc, stamp in zip(discs, stamps, strict=True):
        np.testing.assert_array_equal(disc.get_offsets(), run.x[k])
        red = disc.get_edgecolors()[:, 3] > 0
        np.testing.assert_array_equal(red, run.status[k] != 0)
        assert red.any()
        below = int(np.count_nonzero(run.series["min_pair_distance"][:k] < sc.D_s))
        assert f"t = {run.t[k]:4.1f} s: {int(red.sum())} infeasible" in stamp.get_text()
        assert f"{below} periods below D_s so far" in stamp.get_text()
    del anim, discs, stamps
    gc.collect()  # its warning about frames never rendered is raised here, under the filter
    html = plots.offline_jshtml(plots.animate_plane({"brake": run}, sc, frames=2, dpi=20))
    assert html.count("data:image/png;base64,") == 2
    plt.close("all")
    summary = simulate_plane(sc, "qp2", steps=3, record="summary")
    with pytest.raises(ValueError, match=r"results\['s'\]: got states of shape \(0, 16, 2\), "
                                         r"expected a run in the plane recorded with "
                                         r"record='states'"):
        plots.animate_plane({"s": summary}, sc)


@pytest.mark.parametrize("vx", [0.5, -0.5])
def test_a_pair_exactly_at_the_safety_distance_is_infeasible_not_solved(vx):
    # at |dp| = D_s the braking-distance row's constant is infinite (the barrier's square
    # root is 0 under a division): the step has no defined QP, whichever way the agent moves,
    # and says so; it must not take the box's minimiser for a solution (-inf >= -inf)
    from safecbf.control.plane_step import plane_arrays

    sc = PlaneScenario(**_base())
    x = np.array([[0.0, 0.0], [sc.D_s, 0.0]])
    v = np.array([[vx, 0.0], [0.0, 0.0]])
    ar = plane_arrays(sc)
    indptr, indices, _ = neighbours(x, sc.sensing_radius)
    s = D.pair_info(0, 1, x[0], v[0], x[1], v[1], 1.0, 1.0, 0.0, [0.0, 0.0], sc.D_s,
                    inside=True)
    with np.errstate(divide="ignore"):
        assert not math.isfinite(D.braking_distance_row(s)[1])
    for policy in (0, 1):  # midpoint, brake
        w, delta = np.zeros((2, 2)), np.zeros(2)
        status, n_rows, violation = np.zeros(2, np.int8), np.zeros(2, np.int64), np.zeros(2)
        bad = step_kernel("qp2")(policy, x, v, np.zeros((2, 2)), np.zeros((2, 2)),
                                 ar["axis_data"], ar["agent_data"], ar["scalars"], indptr,
                                 indices, ar["centres"], ar["radii"], w, delta, status, n_rows,
                                 violation, np.zeros(2))
        assert bad == 2 and status.tolist() == [1, 1], (policy, status)
