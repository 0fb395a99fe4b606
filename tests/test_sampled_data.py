"""Disturbances in the plant and the sampled-data QP2 (mathematics §9), against transcriptions
written here, and the guarantee checked between samples on the exact trajectory."""

import math

import numpy as np
import pytest

from safecbf import ScenarioError, cvxpy_problem, simulate, solve_step
from safecbf.model import constraints as C
from safecbf.model import disturbances as D
from safecbf.model.band import DisturbanceError
from safecbf.model.scenarios import paper

DTS = (1e-3, 1e-2, 5e-2)
PAPER = ("fig1", "fig2", "fig3", "fig4", "fig5", "fig6")


def mixed_team(**changes):
    """Every per-agent parameter different, nonzero f_hat and beta (as test_compiled_run)."""
    sc = paper("fig3").replace(
        p=[3.0, 3.5, 4.0, 2.8, 5.0], v=[2.5, 2.0, 3.0, 1.8, 2.2],
        alpha=[1.0, 0.3, 0.6, 0.2, 0.45], beta=[0.1, 0.2, 0.05, 0.3, 0.02],
        f_hat=[0.05, -0.2, 0.0, 0.3, -0.01], rho=(0.7, 1.3, 2.1, 0.9), lam=1.7,
        slack_weight=3.0, true_mass=None, T=20.0,
    )
    return sc.replace(**changes) if changes else sc


def random_team(seed, **changes):
    """A random heterogeneous team that keeps alpha + beta < q g."""
    rng = np.random.default_rng(seed)
    n = 5
    q = rng.uniform(1.0, 12.0, n)
    g = 1 / rng.uniform(3.0, 9.0, n)
    w_max = q * g
    alpha = rng.uniform(0.05, 0.6, n) * w_max
    beta = rng.uniform(0.0, 0.3, n) * w_max
    f_hat = rng.uniform(-1, 1, n) * beta
    sc = paper("fig3").replace(
        p=rng.uniform(2.0, 5.0, n), v=rng.uniform(1.5, 3.0, n), q=q, g=g, alpha=alpha,
        beta=beta, f_hat=f_hat, true_mass=None, T=20.0, name=f"random-{seed}")
    return sc.replace(**changes) if changes else sc


def with_adversary(sc, name):
    return sc.replace(disturbance=D.ADVERSARIES[name](sc))


# --------------------------------------------------------------------------- the adversaries
@pytest.mark.parametrize("name", list(D.ADVERSARIES))
def test_each_ready_made_disturbance_stays_in_its_band(name):
    sc = mixed_team()
    d = D.random_band(sc, seed=2, hold=0.05) if name == "random_band" else \
        D.ADVERSARIES[name](sc)
    rng = np.random.default_rng(1)
    lo, hi = sc.f_hat - sc.alpha, sc.f_hat + sc.alpha
    seen = []
    for _ in range(400):
        x1 = rng.uniform(-1.2, 1.2, 5) * sc.p
        x2 = rng.uniform(-1.2, 1.2, 5) * sc.v
        x1[rng.random(5) < 0.1] = 0.0
        x2[rng.random(5) < 0.1] = 0.0
        val = d(rng.uniform(0, sc.T), x1, x2)
        assert val.shape == (5,)
        assert np.all(val >= lo - 1e-15) and np.all(val <= hi + 1e-15)
        seen.append(val)
    seen = np.array(seen)
    # each adversary uses the whole band, both ends (the random one: close to both ends)
    assert np.all(seen.max(axis=0) >= hi - 0.02 * sc.alpha)
    assert np.all(seen.min(axis=0) <= lo + 0.02 * sc.alpha)


def test_the_adversaries_are_their_formulas():
    sc = mixed_team()
    x1 = np.array([1.0, -2.0, 0.0, 2.5, -4.0])
    x2 = np.array([-0.5, 1.0, 2.0, 0.0, -1.0])
    fh, al = sc.f_hat, sc.alpha
    np.testing.assert_array_equal(D.outward(sc)(0.0, x1, x2), fh + al * np.sign(x1))
    np.testing.assert_array_equal(D.along_motion(sc)(0.0, x1, x2), fh + al * np.sign(x2))
    # towards the bound whose braking barrier is the smaller, transcribed here
    gamma = sc.q * sc.g - sc.alpha - sc.beta
    h_plus = sc.p - x1 - np.maximum(x2, 0) ** 2 / (2 * gamma)
    h_minus = sc.p + x1 - np.minimum(x2, 0) ** 2 / (2 * gamma)
    np.testing.assert_array_equal(D.worst_braking(sc)(0.0, x1, x2),
                                  np.where(h_plus <= h_minus, fh + al, fh - al))


def test_random_band_is_seeded_and_piecewise_constant():
    sc = mixed_team()
    a, b, c = D.random_band(sc, seed=3), D.random_band(sc, seed=3), D.random_band(sc, seed=4)
    z = np.zeros(5)
    np.testing.assert_array_equal(a(1.2, z, z), b(1.2, z, z))
    assert not np.array_equal(a(1.2, z, z), c(1.2, z, z))
    np.testing.assert_array_equal(a(1.01, z, z), a(1.49, z, z))  # one level per 0.5 s
    assert not np.array_equal(a(1.49, z, z), a(1.51, z, z))
    np.testing.assert_array_equal(a(sc.T + 10.0, z, z), a(sc.T, z, z))  # past T: the last level


@pytest.mark.parametrize("kwargs, match", [
    ({"hold": 0.0}, "hold = 0.0, expected a positive number"),
    ({"hold": "1"}, "hold = '1'"),
    ({"seed": 1.5}, "seed = 1.5, expected an integer"),
])
def test_random_band_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ScenarioError, match=match):
        D.random_band(mixed_team(), **kwargs)


# --------------------------------------------------------------------------- out of the band
def test_a_disturbance_outside_its_band_is_refused_at_the_start():
    sc = mixed_team()
    with pytest.raises(DisturbanceError, match=r"agent 2 \(index 1\) at t = 0 s: disturbance "
                                               r"= 0\.2 leaves the band") as info:
        sc.replace(disturbance=lambda t, x1, x2: sc.f_hat + np.array([0, 0.4, 0, 0, 0]))
    assert isinstance(info.value, ValueError) and info.value.agent == 1


@pytest.mark.parametrize("bad, match", [
    ("not callable", "disturbance = 'not callable', expected a callable"),
    (lambda t, x1, x2: np.zeros(3), r"returned shape \(3,\), expected \(5,\)"),
    (lambda t, x1, x2: 1 / 0, "raised ZeroDivisionError"),
    (lambda t, x1, x2: np.full(5, np.nan), "disturbance = nan leaves the band"),
])
def test_a_bad_disturbance_gets_one_line(bad, match):
    with pytest.raises(ScenarioError, match=match):
        mixed_team(disturbance=bad)


def test_true_mass_and_a_disturbance_are_one_too_many():
    sc = paper("fig3")
    with pytest.raises(ScenarioError, match="true_mass and disturbance both describe"):
        sc.replace(disturbance=D.outward(sc.replace(true_mass=None)))


def leaves_band_later(sc):
    """In the band at t = 0, then 1.5 alpha away from f_hat from t = 1 s on."""
    def d(t, x1, x2):
        return sc.f_hat + (1.5 * sc.alpha if t >= 1.0 else 0.0)
    return d


def test_a_disturbance_leaving_its_band_mid_run_stops_the_run_with_what_was_done():
    sc = mixed_team()
    sc = sc.replace(disturbance=leaves_band_later(sc))
    with pytest.raises(DisturbanceError, match=r"agent 1 \(index 0\) at t = 1 s") as info:
        simulate(sc, "qp2")
    part = info.value.partial_result
    assert part.metadata["engine"] == "step" and part.steps_completed == 1000
    assert info.value.time == pytest.approx(1.0)


def test_the_compiled_run_checks_the_band_too():
    # along_motion built for a larger alpha: in the band at rest (t = 0), out once moving
    sc = mixed_team()
    wide = D.along_motion(sc.replace(alpha=sc.alpha * 1.3))
    run = sc.replace(disturbance=wide)
    with pytest.raises(DisturbanceError, match=r"agent \d \(index \d\) at t = 0\.001 s: "
                                               r"disturbance = .* leaves the band") as info:
        simulate(run, "qp2")
    part = info.value.partial_result
    assert part.metadata["engine"] == "compiled" and part.steps_completed == 1


def test_a_callable_disturbance_runs_step_by_step_and_compiled_true_says_why():
    sc = mixed_team(T=0.5)
    d = D.outward(sc)
    plain = sc.replace(disturbance=lambda t, x1, x2: d(t, x1, x2))
    assert simulate(plain, "qp2").metadata["engine"] == "step"
    with pytest.raises(ScenarioError, match="not one of safecbf.disturbances' ready-made"):
        simulate(plain, "qp2", compiled=True)


@pytest.mark.parametrize("controller", ["qp2", "qp2_sd"])
@pytest.mark.parametrize("name", list(D.ADVERSARIES))
def test_compiled_run_is_the_step_by_step_run_under_a_disturbance(controller, name):
    sc = with_adversary(mixed_team(T=4.0, dt=1e-2), name)
    a, b = simulate(sc, controller, record="full"), \
        simulate(sc, controller, record="full", compiled=False)
    assert a.metadata["engine"] == "compiled" and b.metadata["engine"] == "step"
    np.testing.assert_array_equal(a.status, b.status)
    for field in ("x1", "x2", "w", "delta", "lower", "upper"):
        x, y = getattr(a, field), getattr(b, field)
        assert np.all(np.abs(x - y) <= 1e-12 * (1 + np.abs(y))), field


# --------------------------------------------------------------------------- the rows (§9)
def random_info(rng, n, dt):
    """Local information with nonzero f_hat and beta, x2 of both signs and exactly 0."""
    w_max = rng.uniform(0.5, 3.0, n)
    alpha = rng.uniform(0.05, 0.5, n) * w_max
    beta = rng.uniform(0.01, 0.4, n) * w_max
    f_hat = rng.uniform(-1, 1, n) * beta
    p, v = rng.uniform(1.0, 5.0, n), rng.uniform(1.0, 3.0, n)
    x1, x2 = rng.uniform(-1.1, 1.1, n) * p, rng.uniform(-1.1, 1.1, n) * v
    x2[rng.random(n) < 0.1] = 0.0
    st = dict(x1=x1, x2=x2, x_d2=rng.uniform(-2, 2, n), xdot_d2=rng.uniform(-5, 5, n), p=p,
              v=v, w_max=w_max, alpha=alpha, f_hat=f_hat, gamma=w_max - alpha - beta,
              lam=0.3, rho1=1.1, rho2=0.9, rho3=1.3, rho4=0.7, beta=beta, dt=dt)
    return st


def transcription(st, w):
    """Mathematics §9 written out again: the worst-case end states and the four rows."""
    h = st["dt"]
    a_max = st["w_max"] + st["alpha"] + st["beta"]
    p_bar = st["p"] - a_max * h**2 / 8
    gamma_s = 0.999 * (st["w_max"] - st["alpha"] - st["beta"])
    a_hi = w + st["f_hat"] + st["alpha"]
    a_lo = w + st["f_hat"] - st["alpha"]
    x1_hi, x2_hi = st["x1"] + st["x2"] * h + a_hi * h**2 / 2, st["x2"] + a_hi * h
    x1_lo, x2_lo = st["x1"] + st["x2"] * h + a_lo * h**2 / 2, st["x2"] + a_lo * h
    s1 = p_bar - x1_hi - np.where(x2_hi > 0, x2_hi, 0.0) ** 2 / (2 * gamma_s)
    s2 = p_bar + x1_lo - np.where(x2_lo < 0, x2_lo, 0.0) ** 2 / (2 * gamma_s)
    v_s = (1 - 1e-12) * st["v"]  # (S3)'s rounding margin
    return s1, s2, v_s - x2_hi, v_s + x2_lo


@pytest.mark.parametrize("dt", [1e-4, 1e-2, 0.2])
def test_sampled_rows_are_their_formulas(dt):
    rng = np.random.default_rng(7)
    st = random_info(rng, 4000, dt)
    w = rng.uniform(-1.5, 1.5, 4000) * st["w_max"]
    s = C.LocalInfo(**st)
    ref = transcription(st, w)
    got = (C.sampled_braking_plus(w, s), C.sampled_braking_minus(w, s),
           *C.sampled_velocity_cbf(w, s))
    for r, g in zip(ref, got, strict=True):
        scale = st["p"] + st["v"] ** 2 / st["gamma"] + np.abs(w) * dt
        assert np.all(np.abs(r - g) <= 1e-13 * scale)
    assert (st["x2"] == 0).sum() > 100 and (st["x2"] > 0).sum() > 1000 \
        and (st["x2"] < 0).sum() > 1000


@pytest.mark.parametrize("dt", [1e-4, 1e-2, 0.2])
def test_the_closed_form_bounds_are_the_roots_of_the_braking_rows(dt):
    rng = np.random.default_rng(8)
    st = random_info(rng, 2000, dt)
    s = C.LocalInfo(**st)
    w_plus, w_minus = C.sampled_braking_plus_bound(s), C.sampled_braking_minus_bound(s)
    s1, _, _, _ = transcription(st, w_plus)
    _, s2, _, _ = transcription(st, w_minus)
    # the row vanishes at the bound, to within its rounding (the end state is ~x2 dt away)
    slope = dt * dt / 2 + dt * (np.abs(st["x2"]) + 5 * dt) / st["gamma"]
    tol = 1e-13 * (st["p"] + st["v"] ** 2 / st["gamma"]) + 1e-15 * slope * np.abs(w_plus)
    assert np.all(np.abs(s1) <= tol + 1e-12 * slope * (1 + np.abs(w_plus)))
    assert np.all(np.abs(s2) <= tol + 1e-12 * slope * (1 + np.abs(w_minus)))
    # and it is the boundary: inside on one side, outside on the other
    step = 1e-6 * (1 + np.abs(w_plus))
    assert np.all(transcription(st, w_plus - step)[0] > 0)
    assert np.all(transcription(st, w_plus + step)[0] < 0)
    assert np.all(transcription(st, w_minus + step)[1] > 0)
    assert np.all(transcription(st, w_minus - step)[1] < 0)


def test_qp2_sd_rows_are_the_solution_sets_of_the_conditions():
    from safecbf.control.rows import qp2_sd_conditions, qp2_sd_rows

    rng = np.random.default_rng(9)
    st = random_info(rng, 3000, 2e-2)
    s = C.LocalInfo(**st)
    for w in (rng.uniform(-2, 2, 3000) * st["w_max"], np.zeros(3000)):
        rows, conds = qp2_sd_rows(w, s), qp2_sd_conditions(w, s)
        for r, c in zip(rows, conds, strict=True):
            clear = np.abs(c) > 1e-9  # away from the boundary the signs agree
            assert np.array_equal(r[clear] >= 0, c[clear] >= 0)


def test_sampling_bound_is_its_formula():
    sc = random_team(3)
    a_max = sc.q * sc.g + sc.alpha + sc.beta
    gamma_s = 0.999 * (sc.q * sc.g - sc.alpha - sc.beta)
    ref = np.minimum((1 - 1e-12) * sc.v / (a_max + 2 * sc.alpha),
                     np.sqrt(sc.p / (a_max / 8 + a_max + sc.alpha
                                     + (a_max + 2 * sc.alpha) ** 2 / (2 * gamma_s))))
    np.testing.assert_allclose(C.sampling_bound(sc), ref, rtol=1e-14)


@pytest.mark.parametrize("seed", range(4))
def test_qp2_sd_is_feasible_at_every_sampled_safe_state_up_to_the_bound(seed):
    """The feasibility half of §9's proof, at the bound itself, on states of the whole set."""
    rng = np.random.default_rng(seed)
    st = random_info(rng, 200_000, 1.0)
    from safecbf.control.exact import solve_exact
    from safecbf.control.problem import build_qp

    sc = random_team(seed)
    st["dt"] = 0.0
    # each state's own agent parameters, with dt at that agent's bound
    a_max = st["w_max"] + st["alpha"] + st["beta"]
    gamma_s = 0.999 * st["gamma"]
    st["dt"] = np.minimum(st["v"] / (a_max + 2 * st["alpha"]), np.sqrt(
        st["p"] / (a_max / 8 + a_max + st["alpha"] + (a_max + 2 * st["alpha"]) ** 2
                   / (2 * gamma_s))))
    s = C.LocalInfo(**st)
    inside = C.in_sampled_safe_set(s)
    assert inside.sum() > 50_000
    qp = build_qp("qp2_sd", s, sc.slack_weight)
    status = solve_exact(qp)[2]
    assert np.all(status[inside] == 0), np.flatnonzero(status[inside])[:5]


# --------------------------------------------------------------------------- the guarantee
def excess_between_samples(res, sc, n_sub=9):
    """Sub-sample the exact held trajectory of every period: the worst excess of each bound.

    The acceleration held over period k is read off the recorded velocities,
    (x2[k+1] - x2[k]) / dt (independently of the simulator's plant code); its rounding moves
    a sub-sampled position by about 1e-16 dt, far below the tolerance 1e-12 p.
    """
    tau = np.linspace(0.0, sc.dt, n_sub)[:, None, None]  # (n_sub, 1, 1)
    x1, x2 = res.x1[:-1], res.x2[:-1]
    acc = np.diff(res.x2, axis=0) / sc.dt
    pos = x1 + x2 * tau + acc * tau**2 / 2
    vel = x2 + acc * tau
    # beyond rounding (1e-12 relative, as violations() allows; u = w/g at |w| = q g)
    return (float(np.max(np.abs(pos) - sc.p * (1 + 1e-12))),
            float(np.max(np.abs(vel) - sc.v * (1 + 1e-12))),
            float(np.max(np.abs(res.u) - sc.q * (1 + 1e-12))))


def assert_safe_under_every_adversary(base):
    """qp2_sd under each ready-made adversary: no infeasible step, no excess at any instant."""
    assert base.dt < C.sampling_bound(base).min()
    for adversary in D.ADVERSARIES:
        sc = with_adversary(base, adversary)
        res = simulate(sc, "qp2_sd")
        assert res.infeasible_steps()["count"] == 0, adversary
        pos, vel, inp = excess_between_samples(res, sc)
        assert pos <= 0 and vel <= 0 and inp <= 0, (adversary, pos, vel, inp)
        m = res.safety_margins()
        assert m["position_excess_between_samples"] == 0 and m["position_excess"] == 0


@pytest.mark.parametrize("dt", DTS)
@pytest.mark.parametrize("name", PAPER)
def test_qp2_sd_is_safe_between_samples_on_every_paper_scenario_under_every_adversary(name,
                                                                                         dt):
    assert_safe_under_every_adversary(paper(name).replace(true_mass=None, dt=dt))


@pytest.mark.parametrize("dt", DTS)
@pytest.mark.parametrize("seed", range(3))
def test_qp2_sd_is_safe_between_samples_on_random_heterogeneous_teams(seed, dt):
    assert_safe_under_every_adversary(random_team(seed, dt=dt))


def test_qp2_leaves_the_box_under_the_outward_adversary_at_10_ms():
    """The phenomenon qp2_sd answers is real, and stays visible."""
    base = paper("fig3").replace(true_mass=None, dt=1e-2)
    res = simulate(with_adversary(base, "outward"), "qp2")
    m = res.safety_margins()
    assert m["position_excess"] > 1e-2 and res.infeasible_steps()["count"] > 100
    # the same run with the sampled-data QP2 does not
    assert simulate(with_adversary(base, "outward"), "qp2_sd").safety_margins()[
        "position_excess"] == 0


def test_qp2_sd_needs_its_initial_state_in_the_sampled_safe_set():
    sc = paper("fig3").replace(x1_0=[-1.8, -1.4, -1.0, -0.6, 2.9999], dt=0.05)
    with pytest.raises(ScenarioError, match=r"agent 5 \(index 4\): the initial state .* "
                                            "outside the sampled safe set of qp2_sd"):
        simulate(sc, "qp2_sd")


# --------------------------------------------------------------------------- two solvers
def test_exact_and_clarabel_agree_on_qp2_sd_at_random_states():
    sc = mixed_team(dt=5e-2)
    rng = np.random.default_rng(11)
    compared = 0
    for _ in range(14):
        x1 = rng.uniform(-1.05, 1.05, 5) * sc.p
        x2 = rng.uniform(-1.05, 1.05, 5) * sc.v
        t = float(rng.uniform(0, sc.T))
        sol = solve_step(sc, "qp2_sd", t, x1, x2)
        for i in range(5):
            prob = cvxpy_problem(sc, "qp2_sd", i, x1, x2, t)
            prob.solve(solver="CLARABEL")
            if sol.status[i] == 0:
                assert prob.status == "optimal"
                assert abs(prob.w.value - sol.w[i]) <= 1e-6 * (1 + abs(sol.w[i]))
                compared += 1
            else:
                assert prob.status == "infeasible"
    assert compared > 35


def test_the_cvxpy_reference_states_the_concave_conditions():
    sc = mixed_team(dt=5e-2)
    prob = cvxpy_problem(sc, "qp2_sd", 0, sc.x1_0, sc.x2_0, 0.0)
    s1 = prob.named["(S1) >= 0"]
    assert not s1.args[0].is_affine() or not s1.args[1].is_affine()  # not a linear row
    assert prob.is_dcp()
    assert "(S1) >= 0" in str(prob) and "(7) <= delta" in str(prob)


def test_simulate_with_clarabel_agrees_with_exact_on_qp2_sd():
    sc = with_adversary(mixed_team(T=0.6, dt=1e-2), "worst_braking")
    a, b = simulate(sc, "qp2_sd"), simulate(sc, "qp2_sd", solver="clarabel")
    np.testing.assert_array_equal(a.status, b.status)
    assert np.max(np.abs(a.x1 - b.x1)) < 1e-6
    assert math.isfinite(float(np.max(b.w)))


@pytest.mark.parametrize("fraction", [1.0, 0.3])
def test_qp2_sd_is_feasible_on_the_boundary_of_the_sampled_safe_set(fraction):
    """States exactly on h+ = 0 (moving towards +p), with the drift's bound at f_hat = beta:
    there full braking holds h+ exactly in place without the 0.999 margin."""
    from safecbf.control.exact import solve_exact
    from safecbf.control.problem import build_qp

    rng = np.random.default_rng(12)
    n = 50_000
    st = random_info(rng, n, 1.0)
    st["f_hat"] = st["beta"] * rng.choice([-1.0, 1.0], n)
    a_max = st["w_max"] + st["alpha"] + st["beta"]
    gamma_s = 0.999 * st["gamma"]
    st["dt"] = fraction * np.minimum(st["v"] / (a_max + 2 * st["alpha"]), np.sqrt(
        st["p"] / (a_max / 8 + a_max + st["alpha"] + (a_max + 2 * st["alpha"]) ** 2
                   / (2 * gamma_s))))
    p_bar = st["p"] - a_max * st["dt"] ** 2 / 8
    x2 = rng.uniform(0, 1, n) * np.minimum(st["v"], np.sqrt(2 * gamma_s * 2 * p_bar))
    st["x2"], st["x1"] = x2, p_bar - x2**2 / (2 * gamma_s)
    st["x2"][:100], st["x1"][:100] = 0.0, p_bar[:100]  # at rest on the wall
    s = C.LocalInfo(**st)
    assert np.all(np.abs(C.sampled_braking_plus(np.zeros(n), s)
                         - transcription(st, np.zeros(n))[0]) < 1e-9)
    status = solve_exact(build_qp("qp2_sd", s, 1.0))[2]
    assert np.all(status == 0), np.flatnonzero(status)[:5]


def test_a_hand_built_local_info_without_dt_is_refused_for_qp2_sd():
    from safecbf.control.problem import build_qp

    st = random_info(np.random.default_rng(1), 3, 0.0)
    with pytest.raises(ScenarioError, match="controller 'qp2_sd' needs the sampling period"):
        build_qp("qp2_sd", C.LocalInfo(**st), 1.0)


def test_a_disturbance_built_for_another_team_is_refused():
    sc = mixed_team()
    d = D.outward(sc)
    with pytest.raises(ScenarioError, match=r"built for 5 agents, got states of shape \(7,\)"):
        d(0.0, np.zeros(7), np.zeros(7))
    small = paper("fig3").replace(true_mass=None, adjacency=np.array(
        [[0, 1, 0], [1, 0, 1], [0, 1, 0]]), leader_weights=[1, 0, 0], p=3.0, v=2.5, q=6.0,
        g=0.25, alpha=0.5, beta=0.0, f_hat=0.0, x1_0=[0, 0.1, 0.2], x2_0=0.0)
    with pytest.raises(ScenarioError, match="built for"):
        small.replace(disturbance=d)
