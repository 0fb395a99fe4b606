"""The random team in a box (issue 26): its provenance, its safe start, rows that are active.

:func:`~safecbf.model.plane_scenarios.random_team` marks every parameter reconstructed with a
reason; its 10^4 agents start at rest in QP2's braking-distance safe set with respect to each
other (``check_braking_start``), at a bounded density, and its agents cross paths, so that a
short run keeps distance rows and keeps every distance.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from safecbf.errors import ScenarioError
from safecbf.model.plane import AxisLeader
from safecbf.model.plane_scenarios import (
    PLANE_PROVENANCE,
    PLANE_REASONS,
    antipodal_swap,
    obstacle_field,
    random_team,
)
from safecbf.model.scenario import CosineLeader
from safecbf.run.plane import simulate_plane


@pytest.fixture(scope="module")
def team():
    return random_team()


def test_every_parameter_is_reconstructed_with_a_reason(team):
    assert team.name == "random-10000" and team.n_agents == 10_000
    for sc in (team, antipodal_swap(16), obstacle_field(32)):
        assert set(sc.provenance) == set(PLANE_PROVENANCE)
        assert all(v == "reconstructed" for v in sc.provenance.values())
        assert set(sc.provenance) <= set(PLANE_REASONS)
    for key in ("N", "geometry", "offsets", "leader", "T", "dt"):
        assert "random team" in PLANE_REASONS[key], key


def test_the_start_is_safe_at_a_bounded_density(team):
    team.check_braking_start()  # raises if any pair within the sensing radius is not
    x = np.asarray(team.x1_0)
    assert np.all(team.x2_0 == 0.0)
    closest, _ = cKDTree(x).query(x, k=2)
    assert closest[:, 1].min() > 0.5 > team.D_s  # the jitter keeps 0.5 m
    sensed = cKDTree(x).query_ball_point(x, team.sensing_radius, return_length=True) - 1
    assert 3 <= sensed.mean() <= 12 and sensed.max() <= 20  # bounded density, neighbours
    reach = np.linalg.norm(np.asarray(team.offsets) - x, axis=1)
    assert 0.5 < reach.mean() < reach.max() <= 1.5


def test_the_team_moves_and_its_rows_are_active():
    sc = random_team(400)
    r = simulate_plane(sc, "qp2", record_every=500)  # its 10 s
    s = r.summary()
    assert s["mean_distance_rows"] > 1.0  # neighbours are minded, not left out as implied
    assert s["collisions"] == 0 and s["min_pair_distance"] >= sc.D_s
    assert all(v == 0.0 for v in s["bound_excess"].values())
    error = np.linalg.norm(r.x - (r.leader[:, None, :] + np.asarray(sc.offsets)), axis=2)
    assert error[-1].mean() < 0.5 * error[0].mean()  # the team heads for its places
    assert np.linalg.norm(r.x[-1] - r.x[0], axis=1).mean() > 1.0  # and moves


def test_the_team_is_reproducible_and_refuses_bad_sizes():
    a, b = random_team(50, seed=3), random_team(50, seed=3)
    assert np.array_equal(a.x1_0, b.x1_0) and np.array_equal(a.offsets, b.offsets)
    assert not np.array_equal(a.x1_0, random_team(50, seed=4).x1_0)
    for kwargs, parameter in (({"n": 1}, "n"), ({"n": 2.5}, "n"), ({"seed": -1}, "seed")):
        with pytest.raises(ScenarioError) as info:
            random_team(**kwargs)
        assert info.value.parameter == parameter and "\n" not in str(info.value)


def test_a_line_leader_on_every_axis():
    line = CosineLeader(2.0, 0.5)
    t = np.array([0.0, 0.5, 1.0])
    pos, vel = line(t)
    two = AxisLeader(line, axes=2)(t)
    assert two[0].shape == (3, 2) and np.array_equal(two[0], np.column_stack([pos, pos]))
    assert np.array_equal(two[1], np.column_stack([vel, vel]))
    one = AxisLeader(line)(0.5)
    assert one[0].shape == (1,)
    assert AxisLeader(line, axes=3)(0.5)[0].shape == (3,)
    with pytest.raises(ScenarioError):
        AxisLeader(line, axes=4)
