"""qp2_sd in the plane (issue 26 item 5): §9's rows on every axis and §11's distance row over
a held period, so that "no collision" is guaranteed between samples while every step is
feasible, not only measured.

* ``m = 1`` without distance rows is the line's ``qp2_sd`` bit for bit;
* the compiled step is its cvxpy + Clarabel reference on random states and run states;
* along runs of the swap and the field, every pair whose two agents' steps were feasible and
  that started a period in the sampled safe set (h^s >= 0) ends it there: §11's invariance,
  checked on the run's own states (and it is tight: many pairs end near h^s = 0);
* a sampling period above the box rows' bound, or a start outside the sampled safe sets, is
  refused in one line (or, asked, run with a warning kept in the result).
"""

import numpy as np
import pytest
from test_plane import _base
from test_plane_reference import Tally, compare_state, random_states, small_team_3d

import safecbf
from safecbf.errors import SamplingBoundWarning, ScenarioError
from safecbf.model import distance as D
from safecbf.model.plane import PlaneScenario
from safecbf.model.plane_scenarios import antipodal_swap, obstacle_field
from safecbf.model.scenarios import paper
from safecbf.run.plane import simulate_plane


def test_m1_without_distance_rows_is_the_lines_qp2_sd_bit_for_bit():
    sc = paper("fig3")
    line = safecbf.simulate(sc, "qp2_sd", steps=1500)
    plane = simulate_plane(PlaneScenario.from_line(sc), "qp2_sd", on_infeasible="midpoint",
                           steps=1500)
    assert np.array_equal(line.x1, plane.x[:, :, 0])
    assert np.array_equal(line.x2, plane.v[:, :, 0])
    assert np.array_equal(line.w, plane.w[:, :, 0])
    assert np.array_equal(line.delta, plane.delta)
    assert np.array_equal(line.status, plane.status)


def test_the_compiled_step_is_its_reference():
    rng = np.random.default_rng(3)
    swap, field, team = antipodal_swap(16, dt=1e-2), obstacle_field(32, dt=1e-2), \
        small_team_3d()
    tally = Tally("qp2_sd")
    for x, v, t in random_states(swap, rng, 3, (-2.0, 2.0)):
        compare_state(tally, swap, "qp2_sd", x, v, t, label="swap")
    for x, v, t in random_states(team, rng, 4, (-0.5, 2.5)):
        compare_state(tally, team, "qp2_sd", x, v, t, label="team-3d")
    r = simulate_plane(field, "qp2_sd")
    for k in range(0, r.steps_completed, 1500):
        compare_state(tally, field, "qp2_sd", r.x[k], r.v[k], r.t[k], label=f"k={k}")
    tally.check(least_infeasible=1, most_no_verdict=0, least_tight=10)


def _pair_barriers(sc, x, v, pairs):
    """h^s of each listed pair (vectorised over the pairs, the library's function)."""
    i, j = pairs[:, 0], pairs[:, 1]
    gam, acc = sc.gamma_distance, sc.acceleration_bound
    s = D.DistanceInfo(x[i] - x[j], v[i] - v[j], gam[i], gam[j], sc.alpha[i], sc.f_hat[i],
                       sc.D_s, *sc.rho[1:])
    return D.sampled_distance_barrier(s, sc.dt, acc[i] + acc[j])


@pytest.mark.parametrize("make", [lambda: antipodal_swap(16, dt=1e-2),
                                  lambda: obstacle_field(32, dt=1e-2)])
def test_a_pair_that_starts_a_feasible_period_in_the_safe_set_ends_it_there(make):
    sc = make()
    r = simulate_plane(sc, "qp2_sd")
    s = r.summary()
    assert s["collisions"] == 0 and s["obstacle_hits"] == 0
    assert all(v == 0.0 for v in s["bound_excess"].values()), s["bound_excess"]
    n = sc.n_agents
    iu = np.triu_indices(n, 1)
    all_pairs = np.stack(iu, axis=1)
    checked = tight = 0
    for k in range(r.steps_completed):
        x0, v0, x1, v1 = r.x[k], r.v[k], r.x[k + 1], r.v[k + 1]
        near = np.linalg.norm(x0[iu[0]] - x0[iu[1]], axis=1) <= sc.sensing_radius
        ok = (r.status[k][iu[0]] == 0) & (r.status[k][iu[1]] == 0)
        pairs = all_pairs[near & ok]
        if not pairs.size:
            continue
        start = _pair_barriers(sc, x0, v0, pairs)
        inside = pairs[start >= 0]
        if not inside.size:
            continue
        end = _pair_barriers(sc, x1, v1, inside)
        scale = 1e-12 * (1.0 + np.abs(end))
        assert np.all(end >= -scale), (k, inside[end < -scale][:3], end[end < -scale][:3])
        checked += inside.shape[0]
        tight += int(np.count_nonzero(end < 0.05))
    print(f"\n{sc.name}: {checked} pair-periods checked, {tight} ending with h^s < 0.05")
    assert checked > 1000 and tight > 0


def test_a_period_above_the_bound_is_refused_or_run_with_a_warning():
    sc = antipodal_swap(16, dt=0.6)
    bound = float(sc.sampling_bound().min())
    assert bound < 0.6
    with pytest.raises(ScenarioError, match=r"^dt = 0\.6 s is above qp2_sd's guaranteed "
                                            r"sampling period for agent 1 \(index 0\) \(and "
                                            r"15 more agents\): Delta t_max = 0\.55+6? s") \
            as info:
        simulate_plane(sc, "qp2_sd", steps=2)
    assert "\n" not in str(info.value) and info.value.parameter == "dt"
    with pytest.warns(SamplingBoundWarning, match="running without the guarantee"):
        r = simulate_plane(sc, "qp2_sd", steps=2, beyond_sampling_bound=True)
    assert len(r.metadata["warnings"]) == 1
    assert "Delta t_max" in r.metadata["warnings"][0]
    assert simulate_plane(sc, "qp2", steps=2).metadata["warnings"] == []  # qp2: no bound
    with pytest.raises(ScenarioError, match="beyond_sampling_bound = 'yes', expected True"):
        simulate_plane(sc, "qp2_sd", steps=2, beyond_sampling_bound="yes")


@pytest.mark.parametrize("changes, text", [
    ({"x1_0": "braking", "x2_0": [[-0.9, 0.0], [0.0, 0.0]]},  # inside (12), not (S2)
     r"x1_0: agent 1 \(index 0\), axis 1: the state \(p, v\) = \(-2\.7\d+, -0\.9\) is "
     r"outside qp2_sd's sampled safe set at dt = 0\.1"),
    ({"x1_0": [[0.0, 0.0], [0.25, 0.0]], "x2_0": [[0.5, 0.0], [-0.5, 0.0]],
      "obstacles": [[0.0, 3.0]]},
     r"x2_0: agents 1 and 2 start too close or closing in too fast for qp2_sd: got h\^s_ij"),
    ({"x1_0": [[0.0, 1.25], [1.0, 0.0]], "x2_0": [[0.0, 0.6], [0.0, 0.0]]},
     r"x2_0: agent 1 starts too close to obstacle 1 or closing in too fast for qp2_sd"),
])
def test_a_start_outside_the_sampled_safe_sets_is_refused_in_one_line(changes, text):
    if changes.get("x1_0") == "braking":  # 1e-3 from (12)'s bound: inside the paper's set
        gamma = PlaneScenario(**_base(v=1.0, p=3.0, dt=0.1)).gamma[0, 0]
        changes = {**changes, "x1_0": [[-3.0 + 0.81 / (2 * gamma) + 1e-3, 0.0], [1.0, 0.0]]}
    sc = PlaneScenario(**_base(**changes, v=1.0, p=3.0, dt=0.1))
    with pytest.raises(ScenarioError, match=text) as info:
        simulate_plane(sc, "qp2_sd", steps=1)
    assert "\n" not in str(info.value) and info.value.agent == 0
    simulate_plane(PlaneScenario(**_base(v=1.0, p=3.0, dt=0.1)), "qp2_sd", steps=1)  # inside


@pytest.mark.parametrize("controller", ["qp2", "qp2_sd"])
def test_the_start_checks_name_the_first_pair_outside_in_the_kd_trees_order(controller):
    # three agents on a line, every pair within the sensing radius: 2 and 3 closing in fast,
    # the other pairs apart or closing in slowly; the message carries the value of the
    # pair's barrier written out here from pair_info, one pair at a time
    x1 = [[0.0, 0.0], [1.0, 0.0], [1.3, 0.0]]
    x2 = [[0.0, 0.0], [0.9, 0.0], [-0.9, 0.0]]
    sc = PlaneScenario(**_base(adjacency=[[0, 1, 0], [1, 0, 1], [0, 1, 0]],
                               leader_weights=[1, 0, 0], x1_0=x1, x2_0=x2, v=1.0, p=3.0,
                               dt=0.1))
    g, acc = sc.gamma_distance, sc.acceleration_bound
    s = D.pair_info(1, 2, sc.x1_0[1], sc.x2_0[1], sc.x1_0[2], sc.x2_0[2], g[1], g[2],
                    sc.alpha[1], sc.f_hat[1], sc.D_s)
    if controller == "qp2":
        h = float(D.braking_distance_barrier(s))
        text = rf"x2_0: agents 2 and 3 start closing in too fast: got h_ij\(0\) = {h:g}"
    else:
        h = float(D.sampled_distance_barrier(s, sc.dt, acc[1] + acc[2]))
        text = rf"x2_0: agents 2 and 3 start too close or closing in too fast for qp2_sd: " \
               rf"got h\^s_ij\(0\) = {h:g}"
    assert h < 0
    with pytest.raises(ScenarioError, match=text.replace(".", r"\.")) as info:
        simulate_plane(sc, controller, steps=1)
    assert info.value.agent == 1 and "\n" not in str(info.value)
