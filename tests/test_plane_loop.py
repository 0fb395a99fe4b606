"""The plane's compiled run loop (issue 26) is the Python loop it replaced, bit for bit.

:func:`~safecbf.run.plane.simulate_plane` runs its steps in compiled chunks
(``run_chunk`` of the generated plane module). The reference here is the Python loop the run
had before, kept in this file only: per step a kd-tree of the positions
(:func:`~safecbf.control.plane_step.close_pairs`, its pairs sorted by i then j, the order the
compiled loop judges them in), the sensed pairs by ``numpy.linalg.norm``, the neighbour lists,
then the generated module's pieces one by one (formation errors, the step, the held motion,
the pairs' and the obstacles' held gaps) with the bookkeeping in numpy. The swap of 16 and the
obstacle field of 32 under every policy, recording every state, every third, or only the
summary; the raise policy's stop; a Ctrl-C between chunks keeps the run so far; buffers too
small for the pairs grow and the step is redone.
"""

import dataclasses
import math

import numpy as np
import pytest

from safecbf.control.plane_step import (
    PLANE_CONTROLLERS,
    PLANE_POLICIES,
    adjacency_lists,
    close_pairs,
    plane_arrays,
    plane_module,
)
from safecbf.errors import InfeasibleStepError
from safecbf.model.plane_scenarios import antipodal_swap, obstacle_field
from safecbf.run import plane as P
from safecbf.run.plane import monitor_radius, simulate_plane


def reference_loop(sc, controller, on_infeasible, steps=None):
    """The run's former Python loop: every step's records, accumulators and counts."""
    mod = plane_module(controller)
    n, m = sc.n_agents, sc.n_axes
    n_total = sc.n_steps if steps is None else steps
    arrays = plane_arrays(sc)
    t_grid, lead_pos, _, used_vel = sc.leader_samples(n_total)
    gain, drift = P._plant(sc)
    gain, drift = np.ascontiguousarray(gain, dtype=float), np.ascontiguousarray(drift)
    policy = PLANE_POLICIES.index(on_infeasible)
    has_rows = PLANE_CONTROLLERS[controller][1] is not None and sc.sensing_radius > 0
    r_mon = monitor_radius(sc)
    x, v = np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float)
    rec = {"x": [x.copy()], "v": [v.copy()], "w": [], "delta": [], "status": [],
           "violation": []}
    per_agent = np.zeros((len(P.PER_AGENT_ROWS), n))
    per_agent[:4] = -np.inf
    per_agent[5:7] = np.inf
    series = {"min_pair_distance": np.full(n_total, np.inf),
              "min_obstacle_clearance": np.full(n_total, np.inf),
              "infeasible": np.zeros(n_total, dtype=np.int64),
              "largest_violation": np.zeros(n_total)}
    xi, xi_dot = np.empty((n, m)), np.empty((n, m))
    cols = [np.empty(n) for _ in range(4)]
    w, delta = np.zeros((n, m)), np.zeros(n)
    status, n_rows = np.zeros(n, dtype=np.int8), np.zeros(n, dtype=np.int64)
    violation, carried = np.zeros(n), np.zeros(n)
    x_old, v_old, acc = np.empty((n, m)), np.empty((n, m)), np.empty((n, m))
    scratch = [np.empty(m) for _ in range(3)]
    p_b, v_b, q_b = (np.ascontiguousarray(getattr(sc, k)) for k in ("p", "v", "q"))
    g = np.ascontiguousarray(sc.g, dtype=float)
    dt, half_dt2 = sc.dt, 0.5 * sc.dt * sc.dt
    state = {"collisions": 0, "obstacle_hits": 0, "best_pair": math.inf,
             "best_obstacle": math.inf, "rows": 0, "first_collision": None, "done": 0,
             "raised": None}
    for k in range(n_total):
        monitored = close_pairs(x, r_mon)
        monitored = monitored[np.lexsort((monitored[:, 1], monitored[:, 0]))]
        if has_rows:
            gaps = np.linalg.norm(x[monitored[:, 0]] - x[monitored[:, 1]], axis=1)
            indptr, indices = adjacency_lists(monitored[gaps <= sc.sensing_radius], n)
        else:
            indptr, indices = np.zeros(n + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
        mod._formation_errors(arrays["indptr"], arrays["indices"], arrays["data"],
                              arrays["a0"], x, v, sc.offsets, lead_pos[k], used_vel[k], xi,
                              xi_dot, *cols)
        bad = mod.step(policy, x, v, xi, xi_dot, arrays["axis_data"], arrays["agent_data"],
                       arrays["scalars"], indptr, indices, arrays["centres"], arrays["radii"],
                       w, delta, status, n_rows, violation, carried)
        np.copyto(carried, np.where(np.isfinite(violation), violation, 0.0))
        if bad and policy == 2:
            state["raised"] = (np.flatnonzero(status != 0).tolist(), float(t_grid[k]))
            break
        series["infeasible"][k] = bad
        series["largest_violation"][k] = violation.max(initial=0.0)
        per_agent[4] += status != 0
        per_agent[7] = np.maximum(per_agent[7], n_rows)
        state["rows"] += int(n_rows.sum())
        for name, value in (("w", w), ("delta", delta), ("status", status),
                            ("violation", violation)):
            rec[name].append(value.copy())
        mod._advance(x, v, w, gain, drift, dt, half_dt2, p_b, v_b, q_b, g, acc, per_agent,
                     x_old, v_old)
        gap, hits = mod._pair_gaps(monitored, x_old, v_old, acc, dt, sc.D_s,
                                   state["best_pair"], per_agent, *scratch)
        series["min_pair_distance"][k] = gap
        state["best_pair"] = min(state["best_pair"], gap)
        if hits and state["first_collision"] is None:
            state["first_collision"] = k
        state["collisions"] += hits
        if sc.n_obstacles:
            gap, hits = mod._obstacle_gaps(x_old, v_old, acc, arrays["centres"],
                                           arrays["radii"], dt, sc.D_s,
                                           state["best_obstacle"], per_agent, *scratch[:2])
            series["min_obstacle_clearance"][k] = gap
            state["best_obstacle"] = min(state["best_obstacle"], gap)
            state["obstacle_hits"] += hits
        rec["x"].append(x.copy())
        rec["v"].append(v.copy())
        state["done"] = k + 1
    done = state["done"]
    out = {name: np.array(value) for name, value in rec.items()}
    out["per_agent"] = per_agent
    out["series"] = {name: s[:done] for name, s in series.items()}
    out["state"] = state
    return out


def run(sc, controller, policy, **kwargs):
    try:
        return simulate_plane(sc, controller, on_infeasible=policy, **kwargs), None
    except InfeasibleStepError as exc:
        return exc.partial_result, exc


def same(a, b):
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def check_equal(res, ref, every=1, states=True):
    st = ref["state"]
    md = res.metadata
    assert res.steps_completed == st["done"]
    assert same(res.per_agent, ref["per_agent"])
    for name, s in ref["series"].items():
        assert same(res.series[name], s), name
    assert md["collisions"] == st["collisions"]
    assert md["obstacle_hits"] == st["obstacle_hits"]
    assert md["first_collision_step"] == st["first_collision"]
    assert md["distance_rows_total"] == st["rows"]
    assert same(np.float64(md["min_pair_distance"]), np.float64(st["best_pair"]))
    assert same(np.float64(md["min_obstacle_clearance"]), np.float64(st["best_obstacle"]))
    if states:
        for name in ("x", "v", "w", "delta", "status", "violation"):
            assert same(getattr(res, name), ref[name][::every]), name
    else:
        assert res.x.size == 0 and res.w.size == 0


CASES = {"swap-16": lambda: antipodal_swap(16, dt=1e-2),
         "field-32": lambda: obstacle_field(32, dt=1e-2)}


@pytest.fixture(scope="module")
def references():
    return {}


@pytest.mark.parametrize("policy", PLANE_POLICIES)
@pytest.mark.parametrize("case", sorted(CASES))
def test_the_compiled_loop_is_the_python_loop_bit_for_bit(case, policy, references):
    sc = CASES[case]()
    ref = reference_loop(sc, "qp2", policy)
    res, raised = run(sc, "qp2", policy)
    check_equal(res, ref)
    if policy == "raise":
        assert raised is not None and ref["state"]["raised"] is not None
        assert (raised.agents, raised.time) == ref["state"]["raised"]
        assert res.steps_completed < sc.n_steps
    else:
        assert raised is None and res.summary()["complete"]
    every, _ = run(sc, "qp2", policy, record_every=3)
    check_equal(every, ref, every=3)
    summary, _ = run(sc, "qp2", policy, record="summary")
    check_equal(summary, ref, states=False)
    if policy != "midpoint":
        return
    # the run was exercised: infeasible steps, obstacles met, distance rows kept
    assert ref["series"]["infeasible"].sum() > 0
    assert ref["state"]["rows"] > 0
    if case == "field-32":
        assert math.isfinite(ref["state"]["best_obstacle"])


@pytest.mark.parametrize("controller", ["qp1", "clf"])
def test_the_other_controllers_loops_are_the_python_loop(controller):
    sc = antipodal_swap(16, dt=1e-2)
    check_equal(run(sc, controller, "least_violation", steps=800)[0],
                reference_loop(sc, controller, "least_violation", steps=800))


def test_a_team_in_r3_with_a_known_drift_and_a_ball_loops_alike():
    from test_plane_reference import small_team_3d

    sc = small_team_3d()
    ref = reference_loop(sc, "qp2", "least_violation")
    assert ref["state"]["rows"] > 0 and math.isfinite(ref["state"]["best_obstacle"])
    check_equal(run(sc, "qp2", "least_violation")[0], ref)
    heavy = dataclasses.replace(sc, true_mass=np.full(sc.n_agents, 0.985), name="team-3d-mass")
    check_equal(run(heavy, "qp2", "brake", steps=400)[0],
                reference_loop(heavy, "qp2", "brake", steps=400))


def test_a_blind_team_collides_and_its_collisions_are_counted_alike():
    sc = antipodal_swap(16, dt=1e-2)
    blind = dataclasses.replace(sc, sensing_radius=0.0)
    ref = reference_loop(blind, "qp2", "least_violation")
    assert ref["state"]["collisions"] > 0 and ref["state"]["first_collision"] > 0
    check_equal(run(blind, "qp2", "least_violation")[0], ref)


def test_ctrl_c_between_chunks_keeps_the_run_so_far(monkeypatch):
    sc = antipodal_swap(16, dt=1e-2)
    full = simulate_plane(sc, "qp2")
    mod = plane_module("qp2")
    real = mod.run_chunk
    calls = []
    monkeypatch.setattr(P, "FIRST_CHUNK_AGENT_STEPS", 16 * 100)  # chunks of 100 steps

    def interrupted(*args):
        reached = real(*args)
        calls.append(reached)
        if len(calls) == 3:  # the compile call, then two chunks: Ctrl-C after the second
            raise KeyboardInterrupt
        return reached

    monkeypatch.setattr(mod, "run_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt) as info:
        simulate_plane(sc, "qp2")
    part = info.value.partial_result
    k = calls[-1]
    assert 100 < k < sc.n_steps and part.steps_completed == k
    assert not part.summary()["complete"]
    assert same(part.x, full.x[:k + 1]) and same(part.w, full.w[:k])
    for name, s in part.series.items():
        assert same(s, full.series[name][:k])


def test_buffers_too_small_for_the_pairs_grow_and_the_step_is_redone(monkeypatch):
    sc = obstacle_field(32, dt=1e-2)
    roomy = simulate_plane(sc, "qp2", steps=600)
    monkeypatch.setattr(P, "PAIRS_PER_AGENT", 0)  # room for 16 pairs: the field has more
    tight = simulate_plane(sc, "qp2", steps=600)
    for name in ("x", "v", "w", "delta", "status", "violation", "per_agent"):
        assert same(getattr(tight, name), getattr(roomy, name)), name
    assert tight.metadata["distance_rows_total"] == roomy.metadata["distance_rows_total"] > 0


def test_the_loop_is_in_the_generated_module_whose_name_hashes_what_it_calls(monkeypatch):
    from safecbf.control import codegen, plane_step
    from safecbf.model import constraints as C
    from safecbf.model import distance as D

    text = plane_step.module_text("qp2")
    assert "def run_chunk(" in text and "def step_into(" in text
    roots = plane_step.module_roots("qp2")
    for fn in (D.held_gap, C.held_motion, C.consensus_errors_csr, plane_step._cell_pairs,
               plane_step._kept_pairs, plane_step._counting_lists):
        assert fn in roots
    name = codegen.module_name("plane", "qp2", text, roots)
    assert plane_module("qp2").__name__ == name
    monkeypatch.setattr(plane_step, "RUN_TEMPLATE",
                        plane_step.RUN_TEMPLATE.replace("counts[5] = k + 1", "counts[5] = k+1"))
    edited = plane_step.module_text("qp2")
    assert edited != text and codegen.module_name("plane", "qp2", edited, roots) != name
    # the cell list's own source is hashed: its threshold is read in its body
    assert "SMALL_TEAM" in plane_step._cell_pairs.py_func.__code__.co_names
