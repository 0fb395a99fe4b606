"""Each safety metric tested where it is nonzero, against a computation written here.

The between-sample position check against dense sub-sampling of the exact held motion, on
runs where it is positive; the sweep's columns on a run where each is nonzero and differs
from the others; the infeasibility policies on states where they give different inputs.
"""

import math

import numpy as np
import pytest

import safecbf
from safecbf.model import constraints as C
from safecbf.model import disturbances as D
from safecbf.model.scenarios import paper

# the one internal name: the per-agent accumulator of the between-sample check
from safecbf.run.metrics import ACC_ROWS

BETWEEN = ACC_ROWS.index("position_excess_between_samples")




def per_agent_between(res):
    """The run's own between-sample excess of each agent (-inf where no period reverses)."""
    return res.accumulators["acc"][BETWEEN]


def dense_excess(x1, x2, acc, dt, p, n_sub):
    """Largest |x1(t)| - p over every period, sub-sampled at n_sub + 1 points per period.

    ``x1``, ``x2``: (K, N) states at the start of each period, ``acc``: (K, N) the
    acceleration held over it. Returns the per-agent maximum over the closed periods
    (samples included) and over the open ones (the samples left out).
    """
    closed = np.full(x1.shape[1], -np.inf)
    inner = np.full(x1.shape[1], -np.inf)
    for j in range(n_sub + 1):
        tau = dt * j / n_sub
        pos = np.abs(x1 + x2 * tau + 0.5 * acc * tau * tau).max(axis=0) - p
        closed = np.maximum(closed, pos)
        if 0 < j < n_sub:
            inner = np.maximum(inner, pos)
    return closed, inner


# --------------------------------------------------------------------------- between samples
def test_between_sample_excess_is_dense_sampling_of_the_held_motion_qp2_outward():
    """QP2 under the outward adversary at 10 ms leaves the box between the samples.

    The acceleration of each period is read off the recorded velocities, so the motion
    sub-sampled here does not go through the simulator's accumulator. 2000 sub-steps per
    period put a sub-sample within 5e-6 s of the vertex: the parabola's peak is then missed
    by at most a dt'^2/8 < 1e-11, far below the between-sample terms (about 1e-5 beyond the
    samples for agents 2 to 5).
    """
    base = paper("fig3").replace(true_mass=None, dt=1e-2)
    sc = base.replace(disturbance=D.outward(base))
    res = safecbf.simulate(sc, "qp2")
    acc = np.diff(res.x2, axis=0) / sc.dt
    closed, inner = dense_excess(res.x1[:-1], res.x2[:-1], acc, sc.dt, sc.p, 2000)
    at_samples = res.violations()["position"]
    lib = per_agent_between(res)
    # the run's position check (samples and between them) is the dense maximum
    np.testing.assert_allclose(np.maximum(at_samples, lib), closed, rtol=0, atol=1e-10)
    # ... and the between-sample term is what makes it so for agents 2 to 5
    beyond = closed - at_samples
    assert np.all(beyond[1:] > 5e-8) and beyond[0] < 1e-12, beyond
    np.testing.assert_allclose(lib[1:], closed[1:], rtol=0, atol=1e-10)
    # the team's number: agent 1's interior excess, 0.13188 (below its sample excess 0.13198)
    assert lib[0] <= inner[0] + 1e-10
    m = res.safety_margins()
    assert m["position_excess_between_samples"] == pytest.approx(0.13188, abs=5e-6)
    assert m["position_excess_between_samples"] == pytest.approx(lib.max(), abs=0)
    assert m["position_excess"] == at_samples.max() > m["position_excess_between_samples"]


def reversal_team(**changes):
    """Five agents whose constant drift f_hat is the whole acceleration (w = 0, gain 1).

    Agent 1 reverses inside period 1 and overshoots -p by more than at the sample after;
    agent 2 reverses inside period 2 and leaves its box (p = 2.05) only between samples;
    agent 3 reverses inside period 1 on the +p side; agent 4 moves without reversing;
    agent 5 rests.
    """
    m = np.array([4.0, 6.5, 6.0, 5.5, 9.0])
    sc = paper("fig3").replace(
        true_mass=None, q=100.0 * m, alpha=[0.1] * 5, beta=[1.0] * 5,
        f_hat=[1.0, 1.0, -1.0, 0.5, 0.0], p=[3.0, 2.05, 3.0, 3.0, 3.0],
        x1_0=[-2.9, -1.0, 2.9, 0.0, 0.5], x2_0=[-0.8, -1.5, 0.7, 0.5, 0.0],
        dt=1.0, T=2.0, name="reversals")
    return sc.replace(**changes) if changes else sc


# the exact held motion, by hand: vertex x1 - x2^2 / (2 a) where x2 changes sign
HAND_BETWEEN = np.array([-(-2.9 - 0.8**2 / 2) - 3.0,  # agent 1, period 1: 0.22
                         -(-2.0 - 0.5**2 / 2) - 2.05,  # agent 2, period 2: 0.075
                         2.9 + 0.7**2 / 2 - 3.0])     # agent 3, period 1: 0.145


def test_between_sample_excess_in_a_hand_made_two_step_case(test_controllers):
    sc = reversal_team()
    res = safecbf.simulate(sc, "frozen_test")
    assert np.all(res.w == 0.0)
    a = np.asarray(sc.f_hat)
    # the plant is the exact held motion (a transcription, not the simulator's plant)
    x1, x2 = np.asarray(sc.x1_0), np.asarray(sc.x2_0)
    for k in range(2):
        x1, x2 = x1 + x2 * sc.dt + a * sc.dt**2 / 2, x2 + a * sc.dt
        np.testing.assert_allclose(res.x1[k + 1], x1, rtol=0, atol=1e-15)
        np.testing.assert_allclose(res.x2[k + 1], x2, rtol=0, atol=1e-15)
    closed, inner = dense_excess(res.x1[:-1], res.x2[:-1], np.tile(a, (2, 1)), sc.dt,
                                 np.asarray(sc.p), 200_000)
    np.testing.assert_allclose(closed[:3], HAND_BETWEEN, rtol=0, atol=1e-10)
    lib = per_agent_between(res)
    np.testing.assert_allclose(lib[:3], HAND_BETWEEN, rtol=0, atol=1e-12)
    assert lib[3] == lib[4] == -np.inf  # no reversal, no interior extremum
    at_samples = res.violations()["position"]
    np.testing.assert_allclose(at_samples[:3], [0.2, 0.0, 0.1], rtol=0, atol=1e-12)
    m = res.safety_margins()
    assert m["position_excess_between_samples"] == pytest.approx(0.22, abs=1e-12)
    assert m["position_excess"] == pytest.approx(0.2, abs=1e-12)


# --------------------------------------------------------------------------- sweep columns
def unconstrained_team():
    """CLF-only without any bound, on a team with a small box, speed and input bound."""
    return paper("fig1").replace(T=6.0, dt=1e-2, v=[0.6] * 5, q=np.array(
        [4.0, 6.5, 6.0, 5.5, 9.0]) * 0.3, alpha=[0.1] * 5, true_mass=None,
        x1_0=[-0.9, -0.7, -0.5, -0.3, -0.1], p=[1.0] * 5, name="unconstrained")


def leader_position(t):
    """Fig. 1's leader, 4 cos(0.2 t), written out."""
    return 4.0 * np.cos(0.2 * t)


def test_every_sweep_column_on_a_run_where_each_is_nonzero_and_they_differ(test_controllers):
    """Each column against a transcription from the recorded states (not the accumulators)."""
    sc, after = unconstrained_team(), 2.0
    row = safecbf.sweep([sc], controller="unconstrained_test", workers=1, after=after).iloc[0]
    res = safecbf.simulate(sc, "unconstrained_test")
    p, v, q, g = (np.asarray(x) for x in (sc.p, sc.v, sc.q, sc.g))
    gamma = q * g - np.asarray(sc.alpha) - np.asarray(sc.beta)
    t = np.arange(res.x1.shape[0]) * sc.dt
    x01 = leader_position(t)
    x1, x2, u = res.x1, res.x2, res.w / g
    late = t >= after
    closed, inner = dense_excess(x1[:-1], x2[:-1], np.diff(x2, axis=0) / sc.dt, sc.dt, p, 2000)
    moving_up, moving_down = np.maximum(x2, 0.0), np.minimum(x2, 0.0)
    want = {
        "max_position_excess": (np.abs(x1) - p).max(),
        "max_velocity_excess": (np.abs(x2) - v).max(),
        "max_input_excess": (np.abs(u) - q).max(),
        "position_excess_between_samples": inner.max(),
        "tracking_rms": np.sqrt(np.mean((x1[late] - x01[late, None]) ** 2)),
        "reachable_tracking_rms": np.sqrt(np.mean(
            (x1[late] - np.clip(x01[late, None], -p, p)) ** 2)),
        "standing_still_rms": np.sqrt(np.mean(x01[late] ** 2)),
        "leader_peak": np.abs(x01).max(),
        "min_h_plus": (p - x1 - moving_up**2 / (2 * gamma)).min(),
        "min_h_minus": (p + x1 - moving_down**2 / (2 * gamma)).min(),
        "min_h_s": (v**2 - x2**2).min(),
    }
    for key, value in want.items():
        assert value != 0.0 and math.isfinite(value), key
        assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-9), key
    np.testing.assert_allclose(row["max_abs_x1"], np.abs(x1).max(axis=0), rtol=1e-15)
    # pairwise distinct, by more than the tolerance above: a column reading another fails
    values = sorted(want.values())
    assert min(b - a for a, b in zip(values, values[1:], strict=False)) > 1e-7
    assert inner.max() > (np.abs(x1) - p).max()  # between the samples it goes further


def test_the_sweep_infeasibility_columns_where_qp1_is_infeasible():
    sc = paper("fig2").replace(T=12.0)
    row = safecbf.sweep([sc], controller="qp1", workers=1).iloc[0]
    res = safecbf.simulate(sc, "qp1")
    bad = res.status != 0
    first = int(np.flatnonzero(bad.any(axis=1))[0])
    assert row["infeasible_steps"] == bad.sum() > 0
    assert row["first_infeasible_time"] == pytest.approx(first * sc.dt, rel=1e-12)
    assert row["first_infeasible_time"] > 11.0
    assert row["first_infeasible_agent"] == np.flatnonzero(bad[first])[0]
    assert row["solver_failures"] == 0


# --------------------------------------------------------------------------- policies
def conflict_team(**changes):
    """Fig. 2's QP1 team, every agent moving inwards from x1 < 0 near its speed limit.

    There the exponential position CBF (10) asks for w >= l > 0 (to keep ddot h_r + ... >= 0
    the agent must speed up) and the velocity CBF (8) for w <= u < 0: QP1's interval is
    empty well inside the input box |w| <= q g = 1.5, so the three candidate inputs differ.
    """
    sc = paper("fig2").replace(true_mass=None, alpha=[0.1] * 5,
                               x1_0=[-0.3, -0.31, -0.29, -0.3, -0.32],
                               x2_0=[2.49, 2.48, 2.47, 2.46, 2.49], T=0.4,
                               name="qp1-conflict")
    return sc.replace(**changes) if changes else sc


def qp1_interval(sc, x1, x2):
    """QP1's interval [l, u] at states with x1 < 0 < x2, from (8), (10) and (9) written out."""
    p, v, alpha = (np.asarray(x) for x in (sc.p, sc.v, sc.alpha))
    w_max = np.asarray(sc.q) * np.asarray(sc.g)
    rho1, rho2, rho3, _ = sc.rho
    assert np.all(x1 < 0) and np.all(x2 > 0) and np.all(np.asarray(sc.f_hat) == 0)
    # (10): -2 x1 w - 2 alpha |x1| - 2 x2^2 - 2 x1 x2 (rho2 + rho3) + rho2 rho3 (p^2 - x1^2) >= 0
    lower = (2 * alpha * np.abs(x1) + 2 * x2**2 + 2 * x1 * x2 * (rho2 + rho3)
             - rho2 * rho3 * (p**2 - x1**2)) / (-2 * x1)
    # (8): -2 x2 w - 2 alpha |x2| + rho1 (v^2 - x2^2) >= 0
    upper = (rho1 * (v**2 - x2**2) - 2 * alpha * x2) / (2 * x2)
    return np.maximum(lower, -w_max), np.minimum(upper, w_max), w_max


def compiled_and_step(sc, controller, policy):
    a = safecbf.simulate(sc, controller, on_infeasible=policy, record="full")
    b = safecbf.simulate(sc, controller, on_infeasible=policy, record="full", compiled=False)
    assert a.metadata["engine"] == "compiled" and b.metadata["engine"] == "step"
    np.testing.assert_array_equal(a.status, b.status)
    for name in ("x1", "x2", "w", "delta", "lower", "upper"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.all(np.abs(x - y) <= 1e-12 * (1 + np.abs(y))), name
    return a


def test_the_conflict_team_separates_the_three_inputs():
    sc = conflict_team()
    lo, up, w_max = qp1_interval(sc, np.asarray(sc.x1_0), np.asarray(sc.x2_0))
    mid, brake = np.clip((lo + up) / 2, -w_max, w_max), -w_max * np.sign(sc.x2_0)
    assert np.all(lo - up > 0.3)                                  # empty, by far
    assert np.all(np.abs(lo) < 0.9 * w_max) and np.all(np.abs(up) < 0.9 * w_max)
    for x, y in ((mid, brake), (mid, up), (brake, up)):
        assert np.all(np.abs(x - y) > 0.1)


@pytest.mark.parametrize("policy", ["midpoint", "brake"])
def test_each_policy_applies_its_input_compiled_and_step_by_step(policy):
    sc = conflict_team()
    res = compiled_and_step(sc, "qp1", policy)
    lo, up, w_max = qp1_interval(sc, np.asarray(sc.x1_0), np.asarray(sc.x2_0))
    assert np.all(res.status[0] == 1)
    np.testing.assert_allclose(res.lower[0], lo, rtol=1e-12)
    np.testing.assert_allclose(res.upper[0], up, rtol=1e-12)
    want = (np.clip((lo + up) / 2, -w_max, w_max) if policy == "midpoint"
            else -w_max * np.sign(sc.x2_0))
    np.testing.assert_allclose(res.w[0], want, rtol=1e-12)
    assert res.infeasible_steps()["count"] > 5


def test_the_two_policies_give_different_runs_here():
    sc = conflict_team()
    mid = safecbf.simulate(sc, "qp1", on_infeasible="midpoint")
    brake = safecbf.simulate(sc, "qp1", on_infeasible="brake")
    assert np.max(np.abs(mid.x2[-1] - brake.x2[-1])) > 0.05


def test_raise_stops_at_the_first_step_compiled_and_step_by_step():
    sc = conflict_team()
    errors = []
    for compiled in (None, False):
        with pytest.raises(safecbf.InfeasibleStepError) as info:
            safecbf.simulate(sc, "qp1", on_infeasible="raise", compiled=compiled)
        errors.append(info.value)
    for e in errors:
        assert e.agents == [0, 1, 2, 3, 4] and e.time == 0.0
        assert e.partial_result.steps_completed == 0


# --------------------------------------------------------------------------- qp2_sd's bound
def fig3_along_motion(factor):
    """Fig. 3's team, the drift along the motion, dt = factor x the team's bound of §9."""
    base = paper("fig3").replace(true_mass=None)
    sc = base.replace(dt=factor * float(C.sampling_bound(base).min()))
    return sc.replace(disturbance=D.along_motion(sc))


def test_qp2_sd_above_its_sampling_bound_is_refused_in_one_line():
    sc = fig3_along_motion(3.0)
    with pytest.raises(safecbf.ScenarioError) as info:
        safecbf.simulate(sc, "qp2_sd")
    e = info.value
    text = str(e)
    assert isinstance(e, ValueError) and isinstance(e, safecbf.SafeCBFError)
    assert "\n" not in text and e.parameter == "dt" and e.agent == 0
    assert f"dt = {sc.dt:g} s" in text and "agent 1 (index 0)" in text
    assert "Delta t_max = 0.352945 s" in text and "beyond_sampling_bound=True" in text
    # QP2 is not refused: its guarantee is the paper's, in continuous time
    assert safecbf.simulate(sc, "qp2", steps=3).steps_completed == 3


def test_qp2_sd_above_its_bound_runs_when_asked_warned_once_and_recorded():
    sc = fig3_along_motion(3.0)
    with pytest.warns(safecbf.SamplingBoundWarning) as caught:
        res = safecbf.simulate(sc, "qp2_sd", beyond_sampling_bound=True)
    assert len(caught) == 1
    assert res.metadata["warnings"] == [str(caught[0].message)]
    assert "without the guarantee" in res.metadata["warnings"][0]
    m = res.safety_margins()  # and there the guarantee is indeed gone
    assert m["infeasible_steps"] > 0 and m["position_excess"] > 1.0


def test_qp2_sd_just_inside_its_bound_runs_without_a_word_and_safely():
    import warnings

    sc = fig3_along_motion(0.999)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = safecbf.simulate(sc, "qp2_sd")
    assert "warnings" not in res.metadata
    m = res.safety_margins()
    assert m["infeasible_steps"] == 0
    assert m["position_excess"] == m["position_excess_between_samples"] == 0.0
    assert m["velocity_excess"] == m["input_excess"] == 0.0


def test_beyond_sampling_bound_must_be_a_bool():
    with pytest.raises(safecbf.ScenarioError, match="beyond_sampling_bound = 'yes', expected"):
        safecbf.simulate(paper("fig3"), "qp2_sd", beyond_sampling_bound="yes")


def mixed_team(**changes):
    """Every per-agent parameter different, nonzero f_hat and beta (as test_sampled_data)."""
    sc = paper("fig3").replace(
        p=[3.0, 3.5, 4.0, 2.8, 5.0], v=[2.5, 2.0, 3.0, 1.8, 2.2],
        alpha=[1.0, 0.3, 0.6, 0.2, 0.45], beta=[0.1, 0.2, 0.05, 0.3, 0.02],
        f_hat=[0.05, -0.2, 0.0, 0.3, -0.01], rho=(0.7, 1.3, 2.1, 0.9), lam=1.7,
        slack_weight=3.0, true_mass=None, T=20.0,
    )
    return sc.replace(**changes) if changes else sc


@pytest.mark.parametrize("case", ["fig4", "mixed-5ms-outward", "mixed-50ms-along"])
def test_no_recorded_velocity_or_input_of_qp2_sd_exceeds_its_bound_at_all(case):
    """Not even by a rounding error: (S3) and the input row have their margins (§9).

    Without them these runs recorded |u| = q + 1.8e-15 (Fig. 4, where g is the true mass)
    and |x2| = v + 2.2e-16 and v + 4.4e-16 (the mixed team at its speed limit).
    """
    if case == "fig4":
        sc = paper("fig4")
    else:
        base = mixed_team(dt=5e-3 if "5ms" in case else 5e-2)
        sc = base.replace(disturbance=(D.outward if "outward" in case else D.along_motion)(
            base))
    res = safecbf.simulate(sc, "qp2_sd")
    assert res.infeasible_steps()["count"] == 0
    speed, effort = np.abs(res.x2) - np.asarray(sc.v), np.abs(res.u) - np.asarray(sc.q)
    assert speed.max() <= 0.0 and effort.max() <= 0.0, (speed.max(), effort.max())
    # and the bounds are reached, to within 1e-9: the margins are rounding-sized
    assert (speed.max() > -1e-9) if case != "fig4" else (effort.max() > -1e-9)
