"""The ledger's criteria discriminate: each threshold pinned by a case just inside and just
outside it, and deliberately wrong controllers (frozen, unconstrained) rejected on the runs
themselves."""

import math

import numpy as np
import pytest

import safecbf
from safecbf import ScenarioError
from safecbf.model import disturbances as D
from safecbf.model import scenarios
from safecbf.model.scenarios import paper
from safecbf.study import claims

SAFE = {"position_excess": 0.0, "position_excess_between_samples": 0.0, "velocity_excess": 0.0,
        "input_excess": 0.0, "infeasible_steps": 0, "min_h_plus": 0.07, "min_h_minus": 0.09,
        "min_h_s": 5.1}


def c5(rms_inside, rms_clf_inside=0.5):
    return {"safety": SAFE, "rms_reachable": 0.7, "rms_clf": 0.39, "rms_inside": rms_inside,
            "rms_clf_inside": rms_clf_inside, "rms_outside": 0.43}


def c8(reach, limits=(2.0,) * 5, p=(2, 3, 2, 4, 2)):
    return {"safety": SAFE, "reach": list(reach), "p": list(p), "leader_peak": 4.0,
            "limits": list(limits)}


# --------------------------------------------------------------------------- thresholds
@pytest.mark.parametrize(("ratio", "verdict"), [(1.99, "reproduced"), (2.0, "reproduced"),
                                                (2.01, "partly")])
def test_c5_tracking_factor_just_inside_and_outside(ratio, verdict):
    assert claims.judge("C5", c5(ratio * 0.5)) == verdict


@pytest.mark.parametrize(("shortfall", "verdict"), [(0.45, "partly"), (0.55, "reproduced")])
def test_c8_shortfall_just_inside_and_outside(shortfall, verdict):
    """Agent 4 (p = 4, leader peak 4) stays `shortfall` short; its limit allows that."""
    reach = [1.97, 2.95, 1.97, 4.0 - shortfall, 1.97]  # the others 0.03 and 0.05 short
    assert claims.judge("C8", c8(reach, limits=[2.0, 3.0, 2.0, 3.5, 2.0])) == verdict


@pytest.mark.parametrize(("gap", "verdict"), [(0.09, "reproduced"), (0.11, "partly")])
def test_c8_reach_tolerance_just_inside_and_outside(gap, verdict):
    """Every agent held back (agent 4 by 2.0); agent 1 ends `gap` short of its limit 2."""
    reach = [2.0 - gap, 1.98, 1.97, 1.99, 1.97]
    assert claims.judge("C8", c8(reach)) == verdict


def test_c8_an_agent_beyond_its_limit_is_not_short_of_it():
    # Fig. 5's team overshoots its consensus limit 4 (4.27 reached, the leader's dynamics)
    assert claims.judge("C8", c8([2.2, 2.3, 2.1, 2.4, 2.2])) == "reproduced"


def test_rms_inside_box_is_over_the_late_samples_with_the_leader_inside():
    """Written out: the window t >= 25 s and |x01| <= min p, with an error that changes at
    t = 40 s and a leader that leaves the box for part of the window."""
    t = np.arange(0.0, 50.0 + 1e-9, 0.5)
    leader = np.where((t >= 30.0) & (t < 35.0), 3.5, 1.0)
    err = np.where(t < 40.0, 1.0, 3.0)[:, None] * np.array([1.0, 2.0])
    window = (t >= 25.0) & (np.abs(leader) <= 3.0)
    want = math.sqrt(np.mean(err[window] ** 2))
    assert claims.rms_inside_box(t, leader, err, [3.0, 4.0]) == pytest.approx(want, rel=1e-14)
    assert want != pytest.approx(math.sqrt(np.mean(err[t >= 40.0] ** 2)))
    assert math.isnan(claims.rms_inside_box(t, leader + 10.0, err, 3.0))


def test_consensus_limits_are_the_clipped_consensus():
    """A path 1 - 2 - 3 with only agent 1 seeing the leader at 4: by hand."""
    a = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float)
    lead = [1.0, 0.0, 0.0]
    # no bound binds: everyone reaches the leader
    assert claims.consensus_limits(a, lead, [5, 5, 5], 4.0) == pytest.approx([4, 4, 4])
    # agent 2 held at 1: agent 3 (p = 5) sits at its only neighbour, agent 1 at (4 + 1) / 2
    assert claims.consensus_limits(a, lead, [5, 1, 5], 4.0) == pytest.approx([2.5, 1, 1])
    # agent 1 held at 2: the others follow it
    assert claims.consensus_limits(a, lead, [2, 3, 3], 4.0) == pytest.approx([2, 2, 2])
    with pytest.raises(ScenarioError, match=r"agent 3 \(index 2\) has neither"):
        claims.consensus_limits(np.zeros((3, 3)), [1.0, 1.0, 0.0], 3.0, 4.0)


# --------------------------------------------------------------------------- real runs
@pytest.fixture(scope="module")
def runs(test_controllers):
    out = {"clf": safecbf.simulate(paper("fig1"), "clf")}
    for ctrl in ("qp2", "frozen_test", "unconstrained_test"):
        for fig in ("fig3", "fig5", "fig6"):
            out[ctrl, fig] = safecbf.simulate(paper(fig), ctrl)
    return out


def measurement(key, res, clf):
    """The measurement the notebooks record (05, 06), built from the runs."""
    safety = res.safety_margins()
    if key == "C5":
        p = float(res.p.min())
        late = res.t >= claims.AFTER_S
        outside = late & (np.abs(res.leader) > p)
        return {"safety": safety,
                "rms_reachable": res.tracking_rms(claims.AFTER_S, relative_to="reachable"),
                "rms_clf": clf.tracking_rms(claims.AFTER_S),
                "rms_inside": claims.rms_inside_box(res.t, res.leader, res.tracking_error, p),
                "rms_clf_inside": claims.rms_inside_box(clf.t, clf.leader, clf.tracking_error,
                                                        p),
                "rms_outside": float(np.sqrt(np.mean(
                    res.reachable_tracking_error[outside] ** 2)))}
    if key == "C7":
        return {"safety": safety, "rms": res.tracking_rms(claims.AFTER_S),
                "rms_clf": clf.tracking_rms(claims.AFTER_S),
                "clf_max_abs_x1": float(np.abs(clf.x1).max())}
    sc = paper("fig6")
    peak = float(np.abs(res.leader).max())
    return {"safety": safety, "reach": np.abs(res.x1).max(axis=0).tolist(), "p": sc.p.tolist(),
            "leader_peak": peak,
            "limits": claims.consensus_limits(sc.adjacency, sc.leader_weights, sc.p, peak)}


FIGURE = {"C5": "fig3", "C7": "fig5", "C8": "fig6"}


@pytest.mark.parametrize("key", ["C5", "C7", "C8"])
def test_qp2_reproduces_and_the_wrong_controllers_do_not(runs, key):
    fig = FIGURE[key]
    assert claims.judge(key, measurement(key, runs["qp2", fig], runs["clf"])) == "reproduced"
    frozen = measurement(key, runs["frozen_test", fig], runs["clf"])
    assert frozen["safety"]["infeasible_steps"] == 0  # safe, by never moving: "partly"
    assert claims.judge(key, frozen) == "partly"
    unconstrained = measurement(key, runs["unconstrained_test", fig], runs["clf"])
    assert claims.judge(key, unconstrained) == "not reproduced"


def test_todays_numbers_of_c5_and_c8(runs):
    """What the ledger says, and how far from each threshold it is."""
    v5 = measurement("C5", runs["qp2", "fig3"], runs["clf"])
    assert v5["rms_inside"] == pytest.approx(0.929, abs=1e-3)
    assert v5["rms_clf_inside"] == pytest.approx(0.563, abs=1e-3)
    v8 = measurement("C8", runs["qp2", "fig6"], runs["clf"])
    assert v8["limits"] == pytest.approx([2.0] * 5)
    gaps = np.subtract(v8["limits"], v8["reach"])
    assert np.all((gaps > 0.02) & (gaps < 0.04))  # 0.03 short: inside the tolerance 0.1
    frozen = measurement("C8", runs["frozen_test", "fig6"], runs["clf"])
    assert np.subtract(frozen["limits"], frozen["reach"]).max() == pytest.approx(1.8)


def test_the_velocity_variant_binds_every_bound_and_qp2_keeps_them(runs):
    """C5's second run: within 5 % of the velocity bound (and of the others), no excess.

    Fig. 3's run comes no closer than 42 % to v, so a wrong robust term of the velocity row
    (8) changes no verdict there; here it lets the speed past v and C5 fails.
    """
    sc = scenarios.velocity_binding()
    assert sc.provenance["v"] == sc.provenance["rho"] == "reconstructed"
    res = safecbf.simulate(sc, "qp2")
    use = res.bound_use()
    assert min(use.values()) >= claims.EXERCISED, use
    assert use["velocity"] <= 1.0
    safety = res.safety_margins()
    assert safety["velocity_excess"] == 0.0 and safety["infeasible_steps"] == 0
    # recomputed from the samples, not from the accumulators
    assert np.abs(res.x2).max() <= sc.v.max()
    assert np.abs(res.x2).max() >= claims.EXERCISED * sc.v.max()
    fig3 = runs["qp2", "fig3"].bound_use()
    assert fig3["velocity"] < claims.EXERCISED  # why the variant exists


# --------------------------------------------------------------------------- the band
@pytest.mark.parametrize(("over", "refused"), [(1e-9, True), (1e-14, False)])
def test_a_drift_just_outside_its_band_is_refused_and_rounding_is_not(over, refused):
    """BAND_RTOL (1e-12 relative) tolerates rounding only: 1e-9 outside is outside."""
    base = paper("fig3").replace(true_mass=None, T=0.01)
    edge = base.f_hat + base.alpha * (1 + over)
    def run():
        return safecbf.simulate(base.replace(disturbance=lambda t, x1, x2: edge), "qp2")

    if refused:
        with pytest.raises(D.DisturbanceError, match=r"agent 1 \(index 0\) at t = 0 s"):
            run()
    else:
        assert run().steps_completed == 10


def test_bound_use_is_the_largest_fraction_of_each_bound_over_the_run():
    res = safecbf.simulate(paper("fig6").replace(T=8.0), "qp2")
    use = res.bound_use()
    want = {"position": np.max(np.abs(res.x1) / res.p),
            "velocity": np.max(np.abs(res.x2) / res.v),
            "input": np.max(np.abs(res.u) / res.q)}
    for k in want:
        assert use[k] == pytest.approx(want[k], rel=1e-14, abs=0), k
    assert 0.5 < use["position"] < 1.0 and use["velocity"] < 0.95


def test_the_ledger_says_which_bound_a_run_never_approached():
    safety = {"position_excess": 0.0, "position_excess_between_samples": 0.0,
              "velocity_excess": 0.0, "input_excess": 0.0, "infeasible_steps": 0,
              "min_h_plus": 0.1, "min_h_minus": 0.1, "min_h_s": 0.1}
    near = {"position": 0.977, "velocity": 0.951, "input": 1.0}
    text = claims._closest_text({"safety": safety, "bound_use": near})
    assert "position 97.7 %, velocity 95.1 %, input 100.0 %" in text and "never" not in text
    idle = dict(near, velocity=0.949)
    text = claims._closest_text({"safety": safety, "bound_use": idle})
    assert "the velocity bound never came within 5 %" in text
    assert claims._closest_text({"safety": safety}) == ""  # a robustness row has none


# --------------------------------------------------------------------------- the plane
def plane(**change):
    """Notebook 09's crossing, safe and feasible throughout, with ``change`` applied."""
    run = {"scenario": "obstacle-field-16", "controller": "qp2", "on_infeasible": "brake",
           "n_agents": 16, "dt": 0.01, "steps": 4666, "complete": True, "D_s": 0.2,
           "collisions": 0, "obstacle_hits": 0, "min_pair_distance": 0.2115,
           "min_obstacle_clearance": 0.2064,
           "bound_excess": dict.fromkeys(claims.PLANE_BOUNDS, 0.0),
           "infeasible_agent_steps": 0, "agents_ever_infeasible": 0,
           "final_formation_error_max": 2.26, "n_obstacles": 8, "infeasible_without_orthant": 0}
    excess = change.pop("excess", {})
    run.update(change)
    run["bound_excess"] = {**run["bound_excess"], **excess}
    return run


@pytest.mark.parametrize(("distance", "verdict"), [(0.2, "reproduced"),
                                                   (0.2 - 1e-12, "not reproduced")])
@pytest.mark.parametrize("key", ["min_pair_distance", "min_obstacle_clearance"])
def test_p1_distance_just_at_and_just_below_d_s(key, distance, verdict):
    assert claims.judge("P1", plane(**{key: distance})) == verdict


@pytest.mark.parametrize(("count", "verdict"), [(0, "reproduced"), (1, "not reproduced")])
@pytest.mark.parametrize("key", ["collisions", "obstacle_hits"])
def test_p1_one_collision_or_one_obstacle_hit_is_not_reproduced(key, count, verdict):
    assert claims.judge("P1", plane(**{key: count})) == verdict


@pytest.mark.parametrize(("excess", "verdict"), [(0.0, "reproduced"), (1e-15, "not reproduced")])
@pytest.mark.parametrize("bound", ["position", "position_between_samples", "velocity", "input"])
def test_p1_any_excess_over_any_per_axis_bound_is_not_reproduced(bound, excess, verdict):
    """The run's summary already drops rounding (below 1e-12 of the bound): any excess left
    is an excess."""
    assert claims.judge("P1", plane(excess={bound: excess})) == verdict


@pytest.mark.parametrize(("infeasible", "verdict"), [(0, "reproduced"), (1, "partly"),
                                                     (52, "partly")])
def test_p1_infeasible_steps_make_a_safe_crossing_partly(infeasible, verdict):
    v = plane(infeasible_agent_steps=infeasible, agents_ever_infeasible=min(infeasible, 1))
    assert claims.judge("P1", v) == verdict
    # and infeasible steps do not excuse a collision
    assert claims.judge("P1", dict(v, collisions=3)) == "not reproduced"


def test_p1_rejects_deliberately_wrong_records():
    """A collision the counter missed, an excess, a run cut short, a record of QP1's run."""
    assert claims.judge("P1", plane(min_pair_distance=0.15)) == "not reproduced"
    assert claims.judge("P1", plane(excess={"position_between_samples": 0.03})) == \
        "not reproduced"
    assert claims.judge("P1", plane(complete=False)) == "not reproduced"
    with pytest.raises(claims.ClaimError, match="P1 is QP2's; the record's run is qp1's"):
        claims.judge("P1", plane(controller="qp1"))
    missing = plane()
    del missing["bound_excess"]["input"]
    with pytest.raises(claims.ClaimError, match="P1: the measurement lacks 'input'"):
        claims.judge("P1", missing)


def p2(qp1_infeasible, qp2_infeasible, **qp1_change):
    return {"qp1": plane(controller="qp1", infeasible_agent_steps=qp1_infeasible,
                         **qp1_change),
            "qp2": plane(infeasible_agent_steps=qp2_infeasible)}


@pytest.mark.parametrize(("qp1", "qp2", "verdict"), [
    (53, 52, "reproduced"), (52, 52, "partly"), (51, 52, "partly"),
    (1, 0, "reproduced"), (0, 0, "not reproduced"), (0, 52, "not reproduced")])
def test_p2_qp1_just_more_and_just_not_more_infeasible(qp1, qp2, verdict):
    assert claims.judge("P2", p2(qp1, qp2)) == verdict


def test_p2_judges_feasibility_and_shows_qp1s_safety():
    """QP1's collisions are shown in the sentence, not judged (as C3 shows the fallback's)."""
    v = p2(942, 52, collisions=4, min_pair_distance=0.1)
    assert claims.judge("P2", v) == "reproduced"
    assert "4 pair-periods" in claims.PLANE_CLAIMS["P2"].describe(v)


@pytest.mark.parametrize("change", [{"dt": 0.001}, {"steps": 4000}, {"n_agents": 32},
                                    {"scenario": "swap-16"}, {"controller": "qp2"}])
def test_p2_refuses_a_record_of_two_different_runs(change):
    v = p2(942, 52)
    v["qp1"].update(change)
    with pytest.raises(claims.ClaimError, match="P2 compares qp1 and qp2 on one run"):
        claims.judge("P2", v)


def sd_run(**change):
    """A qp2_sd record that meets P3's criterion, changed as asked."""
    return plane(**{"controller": "qp2_sd", "min_obstacle_clearance": float("inf"),
                     "n_obstacles": 0, "pair_periods_checked": 500, "pair_periods_kept": 500,
                     "smallest_end_barrier": 1e-6, "infeasible_agent_steps": 40,
                     "agents_ever_infeasible": 3, **change})


@pytest.mark.parametrize(("kept", "verdict"), [(500, "reproduced"), (499, "not reproduced")])
def test_p3_every_checked_pair_period_must_end_in_the_safe_set(kept, verdict):
    assert claims.judge("P3", sd_run(pair_periods_kept=kept)) == verdict


@pytest.mark.parametrize(("checked", "verdict"), [(1, "reproduced"), (0, "not reproduced")])
def test_p3_needs_at_least_one_pair_period(checked, verdict):
    assert claims.judge("P3", sd_run(pair_periods_checked=checked,
                                     pair_periods_kept=checked)) == verdict


def test_p3_a_collision_elsewhere_is_partly_and_wrong_records_are_rejected():
    """A collision or excess after infeasible steps (nothing proved there) is partly; a run
    cut short, a controller that never moves (no pair-period is ever checked: its agents
    stay out of each other's sensing radius) and a record of QP2's run are not P3's."""
    assert claims.judge("P3", sd_run(collisions=2, min_pair_distance=0.19)) == "partly"
    assert claims.judge("P3", sd_run(excess={"velocity": 1e-3})) == "partly"
    assert claims.judge("P3", sd_run(complete=False)) == "not reproduced"
    frozen = sd_run(pair_periods_checked=0, pair_periods_kept=0, infeasible_agent_steps=0)
    assert claims.judge("P3", frozen) == "not reproduced"
    with pytest.raises(claims.ClaimError, match="P3 is qp2_sd's; the record's run is qp2's"):
        claims.judge("P3", sd_run(controller="qp2"))
    missing = sd_run()
    del missing["pair_periods_kept"]
    with pytest.raises(claims.ClaimError, match="P3: the measurement lacks 'pair_periods_kept'"):
        claims.judge("P3", missing)
