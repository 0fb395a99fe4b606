"""The corridor with a narrow gap (issue 26): a block crossing a wall of discs in a column.

:func:`~safecbf.model.plane_scenarios.narrow_gap` validates, every parameter marked
reconstructed with a reason; its geometry is what its reasons say (the wall leaves the gap as
the only way through, the gap is narrower than two agents abreast need, the block wider than
the gap); it starts in the braking-distance safe set; QP2 (the default least-violation policy)
takes the whole column through at 10 ms with zero collisions and zero obstacle hits measured
exactly between samples, the infeasible agent-steps counted and shown. The same team keeping
its block as the formation does not get through: half of it stalls at the wall (measured).
"""

import numpy as np
import pytest

from safecbf.errors import ScenarioError
from safecbf.model import distance as D
from safecbf.model.plane import PlaneScenario
from safecbf.model.plane_scenarios import GAP_PROVENANCE, GAP_REASONS, narrow_gap
from safecbf.model.scenarios import RECON
from safecbf.run.plane import simulate_plane


def _safe(s):
    assert s["collisions"] == 0 and s["obstacle_hits"] == 0, s
    assert s["min_pair_distance"] >= s["D_s"] and s["min_obstacle_clearance"] >= s["D_s"]
    assert all(v == 0.0 for v in s["bound_excess"].values()), s["bound_excess"]


def _shown(name, r):
    s = r.summary()
    print(name, {k: s[k] for k in ("steps", "collisions", "obstacle_hits", "min_pair_distance",
                                   "min_obstacle_clearance", "infeasible_agent_steps",
                                   "agents_ever_infeasible", "final_formation_error_max")})
    return s


def test_every_parameter_is_reconstructed_with_a_reason():
    sc = narrow_gap()
    assert sc.name == "gap-16" and sc.n_agents == 16 and sc.n_axes == 2
    assert set(sc.provenance) == set(GAP_PROVENANCE) == set(GAP_REASONS)
    assert all(v == RECON for v in sc.provenance.values())
    assert all(isinstance(t, str) and len(t) > 10 for t in GAP_REASONS.values())


def test_the_gap_is_the_only_way_and_too_narrow_for_two_abreast():
    sc = narrow_gap(8)
    c, r, d_s = sc.obstacles, sc.radii, sc.D_s
    assert np.all(c[:, 0] == 0.0)  # one wall at x = 0
    ys = np.sort(c[:, 1])
    upper, lower = ys[ys > 0], ys[ys < 0]
    # neighbouring discs overlap: no centre passes between them
    assert np.all(np.diff(upper) < 2 * r[0]) and np.all(np.diff(lower) < 2 * r[0])
    # the wall reaches past the position bound (and the margin kept from it)
    assert upper.max() - r[0] - d_s > sc.p[:, 1].max()
    assert -lower.min() - r[0] - d_s > sc.p[:, 1].max()
    surface_gap = (upper.min() - r[0]) - (lower.max() + r[0])
    assert surface_gap == pytest.approx(0.55)
    lane = surface_gap - 2 * d_s  # where a centre can pass
    assert 0 < lane < d_s  # one agent at a time
    assert np.ptp(sc.x1_0[:, 1]) > surface_gap  # the block is wider than the gap
    assert np.all(sc.x1_0[:, 0] < -1.0)  # and starts left of the wall
    assert np.all(sc.offsets[:, 1] == 0.0)  # the formation is a column
    with pytest.raises(ScenarioError) as info:
        narrow_gap(8, gap=0.4)
    assert info.value.parameter == "gap"
    with pytest.raises(ScenarioError) as info:
        narrow_gap(6)
    assert info.value.parameter == "n"


def test_it_starts_in_the_braking_distance_safe_set():
    sc = narrow_gap(16)
    sc.check_braking_start()  # every pair within the sensing radius
    gam = sc.gamma_distance
    minded = 0
    for i in range(sc.n_agents):  # and every obstacle whose surface is within it
        for o in range(sc.n_obstacles):
            if np.linalg.norm(sc.x1_0[i] - sc.obstacles[o]) - sc.radii[o] <= sc.sensing_radius:
                s = D.obstacle_info(i, o, sc.x1_0[i], sc.x2_0[i], sc.obstacles[o],
                                    sc.radii[o], gam[i], sc.alpha[i], sc.f_hat[i], sc.D_s)
                assert D.braking_distance_barrier(s) >= 0
                minded += 1
    pairs = np.linalg.norm(sc.x1_0[:, None] - sc.x1_0[None], axis=2)
    assert np.count_nonzero(np.triu(pairs <= sc.sensing_radius, 1)) > 0
    assert minded == 0  # the block starts beyond the sensing radius of the wall


def test_the_column_passes_the_gap_without_a_collision():
    sc = narrow_gap(16, dt=1e-2)
    r = simulate_plane(sc, "qp2", record_every=10)
    s = _shown("gap-16 qp2 dt=1e-2:", r)
    _safe(s)
    assert s["complete"] and s["steps"] == sc.n_steps
    assert s["infeasible_agent_steps"] == int(r.series["infeasible"].sum())  # counted
    # the obstacles were met closely, and the whole team got through
    assert s["min_obstacle_clearance"] < 0.3
    assert np.all(r.x[-1, :, 0] > sc.radii[0] + sc.D_s)
    assert s["final_formation_error_max"] < 0.5


def test_the_block_kept_as_the_formation_stalls_at_the_wall():
    """Why the column: the same team with the block as its formation keeps every distance
    but deadlocks, half of it still left of the wall at the end."""
    sc = narrow_gap(16, dt=1e-2)
    block = sc.x1_0 - np.array([sc.x1_0[:, 0].max(), 0.0])  # the block, its front at the leader
    fields = {k: getattr(sc, k) for k in (
        "adjacency", "leader_weights", "x1_0", "x2_0", "leader", "p", "v", "q", "g", "alpha",
        "beta", "f_hat", "obstacles", "radii", "D_s", "sensing_radius", "k1", "k2", "eps",
        "lam", "rho", "slack_weight", "T", "dt", "provenance")}
    r = simulate_plane(PlaneScenario(**fields, offsets=block, name="gap-16 block"), "qp2",
                       record_every=10)
    s = _shown("gap-16, the block as formation:", r)
    _safe(s)
    through = int(np.count_nonzero(r.x[-1, :, 0] > 0))
    print("through the gap:", through, "of 16; furthest x of the others:",
          float(r.x[-1, r.x[-1, :, 0] <= 0, 0].max(initial=-np.inf)))
    assert through < 16 and s["final_formation_error_max"] > 5.0
