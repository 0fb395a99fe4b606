"""The robustness study: valid, reproducible draws; the ledger's criteria; the stated rules."""

import dataclasses
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from safecbf import simulate
from safecbf.model.scenario import MASS_RTOL, Scenario
from safecbf.run.driver import check_initial_state
from safecbf.study import claims, robustness
from safecbf.study.robustness import RobustnessError

T, AFTER = 3.0, 1.5  # short runs: the tests check the plumbing, not the conclusions


@pytest.fixture(scope="module")
def draws():
    return robustness.draw_scenarios(40, seed=7, T=T)


@pytest.fixture(scope="module")
def table():
    return robustness.study(4, seed=3, workers=1, T=T, after=AFTER)


def test_draws_are_reproducible(draws):
    again = robustness.draw_scenarios(40, seed=7, T=T)
    other = robustness.draw_scenarios(40, seed=8, T=T)
    assert [d.parameters for d in draws] == [d.parameters for d in again]
    for d, e in zip(draws, again, strict=True):
        for run in robustness.RUNS:
            a, b = d.runs[run].to_dict(), e.runs[run].to_dict()
            assert a == b
    assert [d.parameters for d in draws] != [d.parameters for d in other]


def test_every_draw_is_valid_and_in_its_ranges(draws):
    R = robustness.RANGES
    graphs = set()
    for d in draws:
        par = d.parameters
        graphs.add(par["graph"])
        assert R["authority"][0] <= par["authority"] <= R["authority"][1]
        assert R["dt"][0] <= par["dt"] <= R["dt"][1]
        assert set(d.runs) == set(robustness.RUNS)
        for run, (controller, p) in robustness.RUNS.items():
            sc = d.runs[run]
            assert isinstance(sc, Scenario)
            Scenario(**{f.name: getattr(sc, f.name) for f in dataclasses.fields(sc)})  # again
            np.testing.assert_array_equal(sc.p, np.broadcast_to(p, (5,)))
            _, velocity = sc.leader_state(sc.time_grid)
            assert np.abs(velocity).max() < sc.k2                       # peak speed below k2
            drift = np.abs(1.0 / sc.true_mass - sc.g) * sc.q           # masses within alpha
            assert np.all(drift <= sc.alpha * (1 + MASS_RTOL))
            assert np.all(sc.alpha + sc.beta < sc.q * sc.g)
            assert np.all(np.abs(sc.x1_0) < sc.p) and np.all(np.abs(sc.x2_0) < sc.v)
            if controller == "qp1":
                check_initial_state(sc, "qp1")
        np.testing.assert_array_equal(d.runs["clf"].x1_0, d.runs["qp2_fig6"].x1_0)
        assert d.runs["clf"].adjacency.nnz == d.runs["qp2_fig6"].adjacency.nnz
    assert graphs == set(robustness.GRAPHS)


def test_bad_input_is_one_clear_error():
    with pytest.raises(RobustnessError, match="n = 0, expected a whole number >= 1"):
        robustness.draw_scenarios(0)
    with pytest.raises(RobustnessError, match="seed = -1"):
        robustness.draw_scenarios(2, seed=-1)
    with pytest.raises(RobustnessError, match="tracking window"):
        robustness.study(2, T=3.0)                       # after = 25 s is past T
    with pytest.raises(RobustnessError, match="non-empty sequence of Draw"):
        robustness.run_draws([])
    with pytest.raises(RobustnessError, match="'C4' is not judged per scenario"):
        robustness.claim_values("C4", {})
    with pytest.raises(RobustnessError, match="lacks the column 'clf_max_abs_x1'"):
        robustness.claim_values("C2", {})


def test_the_table_holds_what_each_run_gives_alone(table):
    draw = robustness.draw_scenarios(4, seed=3, T=T)[1]
    row = table.iloc[1]
    res = simulate(draw.runs["qp2_fig6"], "qp2")
    assert row["qp2_fig6_max_abs_x1"] == tuple(np.abs(res.x1).max(axis=0))
    assert row["qp2_fig6_tracking_rms"] == pytest.approx(res.tracking_rms(AFTER), rel=1e-12)
    assert table.attrs["simulations"] == 4 * len(robustness.RUNS)


def test_each_verdict_is_the_ledgers_criterion(table):
    verdicts = robustness.verdicts_of(table)
    for i, row in table.iterrows():
        for key in robustness.CLAIM_KEYS:
            values = robustness.claim_values(key, row)
            assert verdicts.loc[i, key] == claims.judge(key, values)
            claims.CLAIMS[key].describe(values)      # the ledger's sentence reads them too


def test_judging_goes_through_claims_judge(table, monkeypatch):
    never = dataclasses.replace(claims.CLAIMS["C7"], judge=lambda v: claims.NOT_REPRODUCED)
    monkeypatch.setitem(claims.CLAIMS, "C7", never)
    assert (robustness.judge_table(table)["C7"] == claims.NOT_REPRODUCED).all()


def test_a_failing_run_lowers_the_fraction(table):
    before = robustness.summarize(table)
    bad = table.copy()
    safe = robustness.judge_table(bad)["C5"] == claims.REPRODUCED
    assert safe.any()
    i = safe.idxmax()
    bad.loc[i, "qp2_p3_max_position_excess"] = 0.1        # a hand-made unsafe QP2 run
    bad.loc[i, "qp1_error"] = "ScenarioError: made up"  # and a QP1 run that failed
    after = robustness.summarize(bad)
    assert after.loc["C5", "fraction"] == before.loc["C5", "fraction"] - 1 / len(table)
    assert after.loc["C5", "not reproduced"] == before.loc["C5", "not reproduced"] + 1
    assert after.loc["C3", "error"] == 1
    assert robustness.judge_table(bad).loc[i, "C3"] == "error"


def test_verdict_thresholds():
    v = robustness.verdict
    assert v(1.0) == v(robustness.ROBUST_AT) == "robust"
    assert v(np.nextafter(robustness.ROBUST_AT, 0)) == v(robustness.MOST_AT) == "holds in most"
    assert v(np.nextafter(robustness.MOST_AT, 0)) == v(0.0) == "fragile"
    assert f"{robustness.ROBUST_AT:.0%}" in robustness.VERDICT_RULE
    assert f"{robustness.MOST_AT:.0%}" in robustness.VERDICT_RULE
    for bad in (1.5, -0.1, True, "0.5", float("nan")):
        with pytest.raises(RobustnessError, match="expected a number in \\[0, 1\\]"):
            v(bad)


def test_influence_finds_the_parameter_that_decides():
    rng = np.random.default_rng(0)
    n = 400
    features = pd.DataFrame({"noise": rng.uniform(size=n), "decides": rng.uniform(size=n),
                             "kind": rng.choice(["a", "b", "c"], size=n),
                             "constant": np.ones(n)})
    fails = features["decides"].rank() > 0.75 * n           # exactly the top quartile
    ranked = robustness.influence(features, fails)
    assert ranked.index[0] == "decides" and ranked["decides"] == 1.0
    assert ranked["noise"] < 0.2 and ranked["kind"] < 0.2 and ranked["constant"] == 0.0
    by_kind = robustness.influence(features, features["kind"] == "b")
    assert by_kind.index[0] == "kind" and by_kind["kind"] == 1.0
    assert robustness.influence(features, np.zeros(n, bool)).max() == 0.0
    with pytest.raises(RobustnessError, match="one entry per scenario"):
        robustness.influence(features, fails[:10])
    assert str(robustness.INFLUENCE_BINS) in robustness.INFLUENCE_RULE


def test_summary_and_ranges_are_stated(table):
    summary = robustness.summarize(table, robustness.verdicts_of(table))
    assert list(summary.index) == list(robustness.CLAIM_KEYS)
    assert set(summary["verdict"]) <= set(robustness.VERDICTS)
    lines = robustness.summary_lines(summary)
    assert all(line.startswith(f"{k}: ") for k, line in zip(summary.index, lines, strict=True))
    assert len(robustness.range_lines()) == len(robustness.RANGES) == len(robustness.REASONS)


@pytest.mark.slow
def test_cli_robustness_writes_a_table(tmp_path):
    out = tmp_path / "robustness.csv"
    r = subprocess.run([sys.executable, "-m", "safecbf", "robustness", "--draws", "2",
                        "--T", str(T), "--after", str(AFTER), "--workers", "1", "--out",
                        str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "C8: " in r.stdout and "2 scenarios, 10 simulations" in r.stdout
    back = pd.read_csv(out)
    assert (robustness.judge_table(back).to_numpy()
            == robustness.verdicts_of(back).to_numpy()).all()
    r = subprocess.run([sys.executable, "-m", "safecbf", "robustness", "--out", "x.txt"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "expected a .csv or .parquet" in r.stderr
