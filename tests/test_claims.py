"""Each claim's criterion judges what it says it judges: it can say every verdict it names."""

import copy
import doctest
import json

import pytest

from safecbf.study import claims
from safecbf.study.claims import CLAIMS, VERDICTS, ClaimError, judge, record

SAFE = {"position_excess": 0.0, "position_excess_between_samples": 0.0, "velocity_excess": 0.0,
        "input_excess": 0.0, "infeasible_steps": 0, "min_h_plus": 0.07, "min_h_minus": 0.09,
        "min_h_s": 5.1}

#: A measurement per claim that meets its criterion (today's numbers, rounded; C6's are
#: today's with Fig. 3 and Fig. 4 swapped, since today Fig. 4 reverses more often, 1023
#: against 26 per agent, and C6 is not reproduced: see test_c6_not_reproduced_...).
PASSING = {
    "C1": {"eps": [1, 0.3, 0.1], "error": [3.4, 1.8, 0.8], "bound": [108, 52, 29]},
    "C2": {"max_abs_x1": 6.01, "p": 3.0, "max_agent": 4, "rms": 0.389,
           "rms_standing_still": 3.03},
    "C3": {"count": 1176, "solver_failures": 0, "first_time": 11.627, "first_agent": 1,
           "agent_steps": 250000, "max_gap": 0.19, "fallback_excess": 0.0},
    "C4": {"grid_states": 2514995, "qp2_infeasible_grid": 0, "random_states": 130530,
           "qp2_infeasible_random": 0, "qp1_infeasible_in_safe_set": 240697,
           "qp1_infeasible_in_box": 861071},
    "C5": {"safety": SAFE, "rms_reachable": 0.702, "rms_clf": 0.389, "rms_inside": 0.929,
           "rms_clf_inside": 0.563, "rms_outside": 0.43,
           "bound_use": {"position": 0.977, "velocity": 0.421, "input": 1.0},
           "bound_runs": [{"name": "fig3-velocity", "why": "v = 1, rho1 = 20", "safety": SAFE,
                           "bound_use": {"position": 0.977, "velocity": 0.976,
                                         "input": 1.0}}]},
    "C6": {"T": 50.0, "reversals_fig3": 1023, "reversals_fig4": 26, "tv_u_fig3": 137.3,
           "tv_u_fig4": 83.5, "tv_w_fig3": 13.0, "tv_w_fig4": 12.0},
    "C7": {"safety": SAFE, "rms": 0.426, "rms_clf": 0.389, "clf_max_abs_x1": 6.01},
    "C8": {"safety": SAFE, "reach": [1.97, 1.97, 1.97, 1.97, 1.97], "p": [2, 3, 2, 4, 2],
           "leader_peak": 4.0, "limits": [2.0, 2.0, 2.0, 2.0, 2.0]},
    "C9": {"machine": "test", "exact_median_s": 2.5e-6, "exact_p99_s": 4e-6,
           "exact_max_s": 1.6e-3, "exact_count": 250000, "clarabel_median_s": 1e-3,
           "clarabel_p99_s": 2.1e-3, "clarabel_max_s": 0.3, "clarabel_count": 2500,
           "longest_gc_s": 0.2},
}


def changed(key, path, value, *more):
    """PASSING[key] with the entry at ``path`` (a tuple of keys) replaced (and more pairs)."""
    v = copy.deepcopy(PASSING[key])
    pairs = [(path, value), *zip(more[::2], more[1::2], strict=True)]
    for p, x in pairs:
        target = v
        for k in p[:-1]:
            target = target[k]
        target[p[-1]] = x
    return v


#: (claim, the change, the verdict the criterion must give)
CASES = [
    ("C1", (("error",), [3.4, 1.8, 30.0]), "not reproduced"),   # above the bound
    ("C1", (("error",), [3.4, 3.5, 0.8]), "partly"),            # within, not shrinking
    ("C1", (("bound",), [108, 110, 29]), "partly"),             # the bound does not shrink
    ("C2", (("max_abs_x1",), 2.9), "partly"),                   # tracks, stays in the box
    ("C2", (("rms",), 0.8), "partly"),                          # leaves, does not track
    ("C2", (("rms",), 0.8, ("max_abs_x1",), 2.9), "not reproduced"),
    ("C3", (("count",), 0), "not reproduced"),
    ("C4", (("qp1_infeasible_in_safe_set",), 0), "partly"),
    ("C4", (("qp2_infeasible_grid",), 1), "not reproduced"),
    ("C4", (("qp2_infeasible_random",), 3), "not reproduced"),
    ("C5", (("rms_inside",), 1.13), "partly"),                  # 1.13 > 2 x 0.563
    ("C5", (("rms_reachable",), 5.0), "reproduced"),            # shown, not judged
    ("C5", (("safety", "position_excess"), 1e-3), "not reproduced"),
    ("C5", (("safety", "position_excess_between_samples"), 1e-9), "not reproduced"),
    ("C5", (("safety", "velocity_excess"), 1e-3), "not reproduced"),
    ("C5", (("safety", "input_excess"), 1e-3), "not reproduced"),
    ("C5", (("safety", "infeasible_steps"), 1), "not reproduced"),
    # the variant that binds the velocity bound is judged as Fig. 3's run is
    ("C5", (("bound_runs", 0, "safety", "velocity_excess"), 1e-3), "not reproduced"),
    ("C5", (("bound_runs", 0, "safety", "position_excess_between_samples"), 1e-9),
     "not reproduced"),
    ("C5", (("bound_runs", 0, "safety", "infeasible_steps"), 1), "not reproduced"),
    ("C6", (("reversals_fig4",), 2000), "not reproduced"),
    ("C6", (("reversals_fig4",), 1023), "not reproduced"),      # as many: not fewer
    ("C6", (("tv_u_fig4",), 200.0), "reproduced"),              # u's variation is not judged
    ("C7", (("rms",), 0.49), "partly"),                         # 0.49 > 1.25 x 0.389
    ("C7", (("safety", "position_excess"), 0.2), "not reproduced"),
    ("C8", (("reach",), [1.97, 2.9, 1.97, 3.9, 1.97]), "partly"),  # each as far as its box
    ("C8", (("reach",), [1.97, 2.9, 1.97, 3.4, 1.97]), "reproduced"),  # agent 4 held back
    ("C8", (("safety", "infeasible_steps"), 4), "not reproduced"),
    ("C8", (("reach",), [1.8, 1.4, 1.0, 0.6, 0.2]), "partly"),     # standing still
    ("C9", (("clarabel_p99_s",), 0.06), "partly"),
    ("C9", (("exact_p99_s",), 0.06), "partly"),
    ("C9", (("clarabel_median_s",), 0.051, ("clarabel_p99_s",), 0.07), "not reproduced"),
]


@pytest.mark.parametrize("key", sorted(CLAIMS))
def test_passing_measurement_is_reproduced(key):
    assert judge(key, PASSING[key]) == "reproduced"
    assert CLAIMS[key].describe(PASSING[key])  # a sentence with the numbers


@pytest.mark.parametrize(("key", "change", "verdict"), CASES,
                         ids=[f"{k}-{'.'.join(map(str, c[0]))}" for k, c, _ in CASES])
def test_criterion_discriminates(key, change, verdict):
    assert judge(key, changed(key, *change)) == verdict


def test_every_claim_can_fail():
    """No criterion that can only say 'reproduced': each claim has a case that is not."""
    assert {k for k, _, v in CASES if v != "reproduced"} == set(CLAIMS)
    assert {k for k, _, v in CASES if v == "not reproduced"} == set(CLAIMS)


def test_c6_not_reproduced_when_fig4_is_no_smoother():
    v = dict(PASSING["C6"], reversals_fig4=1023, reversals_fig3=26, tv_u_fig4=137.3,
             tv_u_fig3=83.5)
    assert judge("C6", v) == "not reproduced"


def test_boundaries_of_the_stated_tolerances():
    assert judge("C5", changed("C5", ("rms_inside",), 2 * 0.563)) == "reproduced"
    assert judge("C7", changed("C7", ("rms",), 1.25 * 0.389)) == "reproduced"
    assert judge("C9", changed("C9", ("clarabel_p99_s",), 0.05)) == "partly"  # "below"
    assert judge("C2", changed("C2", ("max_abs_x1",), 3.0)) == "partly"       # "> p"


def test_c5_says_which_run_tests_which_bound():
    """The paper's run leaves velocity idle, the sentence says so, and names the variant."""
    text = CLAIMS["C5"].describe(PASSING["C5"])
    first, variant = text.split("; on the reconstructed variant ")
    assert "velocity 42.1 %" in first
    assert "the velocity bound never came within 5 %" in first
    assert variant.startswith("fig3-velocity (v = 1, rho1 = 20): no excess over any bound")
    assert "velocity 97.6 %" in variant and "never came within" not in variant


def test_unknown_claim_and_missing_value_are_named():
    with pytest.raises(ClaimError, match="claim 'C10' does not exist"):
        judge("C10", {})
    with pytest.raises(ClaimError, match="claim C3: the measurement lacks 'count'"):
        judge("C3", {"solver_failures": 0})
    assert isinstance(ClaimError("x"), ValueError)


def test_record_writes_only_during_a_build(tmp_path, monkeypatch):
    monkeypatch.delenv("SAFECBF_RECORD_DIR", raising=False)
    rec = record("C3", PASSING["C3"])
    assert rec["verdict"] == "reproduced" and not list(tmp_path.iterdir())
    monkeypatch.setenv("SAFECBF_RECORD_DIR", str(tmp_path))
    record("C3", changed("C3", ("count",), 0))
    written = json.loads((tmp_path / "claim-C3.json").read_text())
    assert written["verdict"] == "not reproduced"
    assert written["criterion"] == CLAIMS["C3"].criterion
    assert "no infeasible QP1 step" in written["measured"]
    assert [p.name for p in tmp_path.iterdir()] == ["claim-C3.json"]  # no temporary left


def test_record_converts_numpy_values():
    np = pytest.importorskip("numpy")
    v = changed("C8", ("reach",), np.array([1.97, 1.97, 1.97, 1.97, 1.97]),
                ("limits",), np.full(5, 2.0))
    v["leader_peak"] = np.float64(4.0)
    rec = record("C8", v)
    assert rec["values"]["reach"] == [1.97] * 5 and json.dumps(rec)


def test_verdicts_and_format():
    assert VERDICTS == ("reproduced", "partly", "not reproduced")
    text = claims.format_record(record("C1", PASSING["C1"]))
    assert text.startswith("C1: REPRODUCED") and "criterion: " in text


def test_module_examples_run():
    failures, tried = doctest.testmod(claims)
    assert tried >= 2 and failures == 0


# --------------------------------------------------------------------------- the plane
#: Notebook 09's crossing as it records it today (rounded): safe, with infeasible steps.
PLANE_QP2 = {"scenario": "obstacle-field-16", "controller": "qp2", "on_infeasible": "brake",
             "n_agents": 16, "dt": 0.01, "steps": 4666, "complete": True, "D_s": 0.2,
             "collisions": 0, "obstacle_hits": 0, "min_pair_distance": 0.2115,
             "min_obstacle_clearance": 0.2064,
             "bound_excess": {"position": 0.0, "position_between_samples": 0.0,
                              "velocity": 0.0, "input": 0.0},
             "infeasible_agent_steps": 52, "agents_ever_infeasible": 4,
             "final_formation_error_max": 2.26, "n_obstacles": 8,
             "infeasible_without_orthant": 52}
PLANE_QP1 = dict(PLANE_QP2, controller="qp1", min_pair_distance=0.3955,
                 min_obstacle_clearance=0.3118, infeasible_agent_steps=942,
                 agents_ever_infeasible=14, final_formation_error_max=11.84,
                 infeasible_without_orthant=None)


def test_the_plane_claims_are_apart_from_the_papers():
    assert list(claims.PLANE_CLAIMS) == ["P1", "P2", "P3"]
    assert not set(claims.PLANE_CLAIMS) & set(CLAIMS)
    for c in claims.PLANE_CLAIMS.values():
        assert c.notebook == ("10_collisions" if c.key == "P3" else "09_plane")
        assert c.criterion and c.measures and c.statement


#: Notebook 10's swap of 16 with qp2_sd as it records it today (rounded).
PLANE_SD = dict(PLANE_QP2, scenario="swap-16", controller="qp2_sd",
                on_infeasible="least_violation", steps=2000, min_pair_distance=0.2197,
                min_obstacle_clearance=float("inf"), infeasible_agent_steps=1544,
                agents_ever_infeasible=16, final_formation_error_max=0.05, n_obstacles=0,
                infeasible_without_orthant=None, pair_periods_checked=31_000,
                pair_periods_kept=31_000, smallest_end_barrier=1.3e-5)


def test_the_qp2_sd_record_is_judged_and_described():
    assert judge("P3", PLANE_SD) == "reproduced"
    text = claims.PLANE_CLAIMS["P3"].describe(PLANE_SD)
    assert "31000 pair-periods started with both agents' steps feasible" in text
    assert "31000 ended in it (smallest barrier at such an end 1.30e-05 m)" in text
    assert "closest pair 0.2197 m" in text and "1544 of 32000 agent-steps infeasible" in text
    assert "{" not in text and "inf m" not in text  # the swap has no obstacle: not shown


def test_todays_plane_records_are_judged_and_described():
    assert judge("P1", PLANE_QP2) == "partly"  # safe, but full braking acted 52 times
    text = claims.PLANE_CLAIMS["P1"].describe(PLANE_QP2)
    assert "closest pair 0.2115 m" in text and "52 of 74656 agent-steps infeasible" in text
    assert "52 of them with distance rows in no common closed orthant" in text
    assert "{" not in text
    p2 = {"qp1": PLANE_QP1, "qp2": PLANE_QP2}
    assert judge("P2", p2) == "reproduced"
    text = claims.PLANE_CLAIMS["P2"].describe(p2)
    assert "942 of 74656 agent-steps infeasible" in text and "52 at 4 agents" in text
    assert "11.84 m against QP2's 2.26 m" in text


def test_a_plane_record_is_written_as_the_papers_are(tmp_path, monkeypatch):
    monkeypatch.setenv("SAFECBF_RECORD_DIR", str(tmp_path))
    rec = record("P1", dict(PLANE_QP2, min_pair_distance=float("inf")))  # no pair ever close
    written = json.loads((tmp_path / "claim-P1.json").read_text())
    assert written == json.loads(json.dumps(rec))
    assert written["criterion"] == claims.PLANE_CLAIMS["P1"].criterion
    assert written["notebook"] == "09_plane" and written["section"] == "team"
    assert claims.format_record(rec).startswith("P1: PARTLY")


def test_plane_run_takes_the_summarys_keys():
    summary = dict(PLANE_QP2, wall_time_s=2.0, mean_distance_rows=3.1)
    del summary["n_obstacles"], summary["infeasible_without_orthant"]
    run = claims.plane_run(summary, 8, infeasible_without_orthant=52)
    assert run == PLANE_QP2
    with pytest.raises(KeyError):
        claims.plane_run({"collisions": 0}, 8)
