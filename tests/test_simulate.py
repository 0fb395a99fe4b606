"""The simulator, its result object, and the paper's checkable claims C2, C3, C5, C8."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from safecbf import InfeasibleStepError, SimulationResult, SolverFailureError, simulate
from safecbf.model.scenarios import PAPER_CONTROLLER, paper


@pytest.fixture(scope="module")
def runs():
    return {name: simulate(paper(name), PAPER_CONTROLLER[name]) for name in
            ("fig1", "fig2", "fig3", "fig6")}


def test_c2_clf_only_violates_the_position_bound(runs):
    r = runs["fig1"]
    assert np.abs(r.x1).max() > 3.0 + 1.0
    assert r.violations()["position"].max() > 1.0
    assert r.infeasible_steps()["count"] == 0
    # ... but it tracks: the error in the second half is far smaller than the leader's swing
    assert r.tracking_rms() < 1.0


def test_c3_qp1_becomes_infeasible(runs):
    inf = runs["fig2"].infeasible_steps()
    assert inf["count"] > 0 and inf["solver_failures"] == 0
    assert 5.0 < inf["first_time"] < 20.0


@pytest.mark.parametrize("name", ["fig3", "fig6"])
def test_c5_c8_qp2_keeps_every_constraint_and_stays_feasible(runs, name):
    r = runs[name]
    assert all(v.max() == 0.0 for v in r.violations().values()), r.violations()
    assert r.infeasible_steps()["count"] == 0
    assert np.all(r.h_r_plus >= 0) and np.all(r.h_r_minus >= 0) and np.all(r.h_s >= 0)


def test_sampled_data_plant_is_integrated_exactly(runs):
    r = runs["fig3"]
    sc = paper("fig3")
    acc = r.w / (sc.g * sc.true_mass)
    k = 1234
    assert np.allclose(r.x2[k + 1], r.x2[k] + acc[k] * sc.dt)
    assert np.allclose(r.x1[k + 1], r.x1[k] + r.x2[k] * sc.dt + 0.5 * acc[k] * sc.dt**2)
    assert np.allclose(r.u, r.w / sc.g)


def test_save_load_roundtrip(tmp_path, runs):
    r = runs["fig2"]
    path = r.save(tmp_path / "fig2")
    back = SimulationResult.load(path)
    assert np.array_equal(back.x1, r.x1) and np.array_equal(back.status, r.status)
    assert back.summary()["infeasible"] == r.summary()["infeasible"]
    assert path == tmp_path / "fig2.npz" and sorted(p.name for p in tmp_path.iterdir()) == [
        "fig2.npz"]  # one file: the metadata is inside it
    assert back.metadata["provenance"]["alpha"] == "paper"
    assert back.metadata["versions"]["cvxpy"]
    assert np.array_equal(back.active, r.active)
    assert back.metadata["setup_time_s"] > 0


def test_raise_policy_keeps_what_was_computed():
    with pytest.raises(InfeasibleStepError, match=r"qp1 is infeasible for agent\(s\) \[1\]") as e:
        simulate(paper("fig2"), "qp1", on_infeasible="raise")
    part = e.value.partial_result
    assert part is not None and part.w.shape[0] == round(e.value.time / 1e-3)
    assert part.infeasible_steps()["count"] == 0 and 11.0 < e.value.time < 12.5


def test_brake_policy_applies_full_braking():
    r = simulate(paper("fig2"), "qp1", on_infeasible="brake", steps=13_000)
    bad = r.status != 0
    assert bad.any()
    assert np.allclose(r.w[bad], (-paper("fig2").w_max * np.sign(r.x2[:-1]))[bad])


@pytest.mark.slow
def test_clarabel_simulation_matches_exact_over_a_second():
    sc = paper("fig3").replace(T=1.0)
    a = simulate(sc, "qp2", solver="exact")
    b = simulate(sc, "qp2", solver="clarabel")
    assert np.abs(a.x1 - b.x1).max() < 1e-6
    assert b.qp_time.shape == (1000, 5) and np.all(b.qp_time > 0)


def test_clarabel_failure_is_raised_with_partial_result():
    sc = paper("fig3").replace(T=0.01)
    with pytest.raises(SolverFailureError, match="user_limit") as e:
        simulate(sc, "qp2", solver="clarabel", on_infeasible="raise",
                 clarabel_tolerances={"max_iter": 1})
    assert e.value.partial_result.w.shape[0] == 0


def test_steps_argument_is_checked():
    with pytest.raises(ValueError, match="steps = -1"):
        simulate(paper("fig3"), "qp2", steps=-1)


@pytest.mark.slow
def test_cli_prints_summary(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "safecbf", "simulate", "fig2", "--T", "13", "--out",
         str(tmp_path / "r.npz")], capture_output=True, text=True, check=True).stdout
    assert "infeasible agent-steps" in out and "first at t = 11.6" in out
    assert (tmp_path / "r.npz").exists() and not (tmp_path / "r.json").exists()
    bad = subprocess.run([sys.executable, "-m", "safecbf", "simulate", "fig3", "--dt", "-1"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "dt = -1" in bad.stderr


def test_reachable_tracking_error_discounts_what_the_box_forbids(fig3):
    r = simulate(fig3.replace(T=2.0), "qp2")
    np.testing.assert_array_equal(
        r.reachable_tracking_error, r.x1 - np.clip(r.leader[:, None], -fig3.p, fig3.p))
    # an agent parked at +p while the leader is beyond it has zero reachable error
    parked = dataclasses.replace(r, x1=np.full_like(r.x1, 3.0), leader=np.full_like(r.leader, 4.0))
    assert parked.tracking_rms(relative_to="reachable") == 0.0
    assert parked.tracking_rms() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="relative_to = 'box'"):
        r.tracking_rms(relative_to="box")


def test_input_reversals_count_direction_changes(fig3):
    r = simulate(fig3.replace(T=0.01), "qp2")
    u = np.zeros((7, 5))
    u[:, 0] = [0, 1, 2, 1, 1, 1 + 1e-12, 3]   # up, down, (held, a rounding step), up: 2
    u[:, 1] = [0, 1, 0, 1, 0, 1, 0]           # chattering: 5
    u[:, 2] = np.arange(7.0)                  # monotone: 0
    r = dataclasses.replace(r, u=u)
    np.testing.assert_array_equal(r.input_reversals(), [2, 5, 0, 0, 0])


def test_gc_pauses_are_recorded():
    import gc

    from safecbf.study.analysis import gc_pauses

    with gc_pauses() as pauses:
        gc.collect()
    assert pauses and pauses[-1][0] == 2 and pauses[-1][1] >= 0
    n = len(pauses)
    gc.collect()
    assert len(pauses) == n  # the callback is gone after the block


def test_garbage_collector_paused_restores_the_collector():
    import gc

    from safecbf.study.analysis import garbage_collector_paused

    assert gc.isenabled()
    with garbage_collector_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(RuntimeError), garbage_collector_paused():
        raise RuntimeError
    assert gc.isenabled()


def test_time_qps_times_each_step_of_both_solvers():
    from safecbf.control.step import time_qps

    sc = paper("fig3").replace(T=0.02)
    exact = time_qps(sc, "qp2")
    clar = time_qps(sc, "qp2", solver="clarabel", steps=5)
    assert exact["qp_time"].shape == (20, 5) and clar["qp_time"].shape == (5, 5)
    assert np.all(exact["qp_time"] > 0) and np.all(clar["qp_time"] > exact["qp_time"][:5])
    assert np.all(exact["qp_time"] * 5 <= exact["step_time"][:, None])  # its share of a step
    assert exact["setup_time_s"] >= 0 and isinstance(exact["gc_pauses"], list)
    # the same closed loop as simulate
    res = simulate(sc, "qp2")
    assert res.steps_completed == 20
