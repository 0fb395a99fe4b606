"""Every bad input gets one line naming the parameter, the agent and the value.

Each row: what a user might type, the error class, and a pattern the message must match.
Every error must be a ``SafeCBFError`` and a ``ValueError``, and be one line.
"""

import numpy as np
import pytest

import safecbf
from safecbf import (
    CosineLeader,
    ResultFileError,
    SafeCBFError,
    Scenario,
    ScenarioError,
    SimulationResult,
    StepController,
    simulate,
    solve_step,
)
from safecbf.model.scenarios import M_HAT, M_TRUE, paper, ring, vary

FIG3 = paper("fig3")
X1, X2 = FIG3.x1_0, FIG3.x2_0
R = FIG3.replace


def _custom(**changes):
    """A three-agent scenario from scratch, with ``changes``."""
    kw = dict(adjacency=ring(3).adjacency, leader_weights=1.0, p=3, v=2.5, q=6, g=0.25,
              alpha=0.1, beta=0, leader=CosineLeader(2.0, 0.2), x1_0=0, x2_0=0)
    kw.update(changes)
    return Scenario(**kw)


def _step(*args, **kw):
    return solve_step(FIG3, "qp2", 0.0, X1, X2, *args, **kw)


def _arrays_only(t):  # works on an ndarray t, fails on a float
    return np.cos(t) * np.ones(len(t)), 0 * t


def _scalars_only(t):  # works on a float t, fails on an array
    return float(t), 0.0


CASES = [
    # ---------------------------------------------------------------- types of values
    ("p str", lambda: R(p="abc"), ScenarioError, r"^p = 'abc': expected a real number$"),
    ("p complex", lambda: R(p=3 + 1j), ScenarioError, r"p = \(3\+1j\): a complex number"),
    ("p list with str", lambda: R(p=[3, "a", 3, 3, 3]), ScenarioError,
     r"p\[1\] \(agent 2 \(index 1\)\) = 'a': expected a real number"),
    ("p list with complex", lambda: R(p=[3, 3, 3 + 2j, 3, 3]), ScenarioError,
     r"p\[2\] \(agent 3 \(index 2\)\) = \(3\+2j\): a complex number"),
    ("p None", lambda: R(p=None), ScenarioError, r"p = None: expected a real number"),
    ("p bool", lambda: R(p=True), ScenarioError, r"p = True: a bool, expected a number"),
    ("p ragged", lambda: R(p=[3, [3, 3], 3, 3, 3]), ScenarioError,
     r"p\[1\] \(agent 2 \(index 1\)\) = \[3, 3\]: a nested sequence"),
    ("p dict", lambda: R(p={"a": 1}), ScenarioError, r"p = \{'a': 1\}: a dict"),
    ("q 2-d", lambda: R(q=np.ones((5, 1))), ScenarioError,
     r"q has shape \(5, 1\), expected \(5,\) or a scalar for N = 5 agents"),
    ("x1_0 str", lambda: R(x1_0="0"), ScenarioError, r"x1_0 = '0': expected a real number"),
    ("true_mass str", lambda: R(true_mass=[1, 1, "m", 1, 1]), ScenarioError,
     r"true_mass\[2\] \(agent 3 \(index 2\)\) = 'm'"),
    ("rho str", lambda: R(rho="abcd"), ScenarioError,
     r"rho = 'abcd', expected a sequence of 4 numbers"),
    ("rho scalar", lambda: R(rho=1.0), ScenarioError, r"rho = 1.0, expected a sequence of 4"),
    ("rho entry str", lambda: R(rho=(1, 1, 1, "a")), ScenarioError,
     r"rho4 = 'a' is a str, expected a real number"),
    ("eps str", lambda: R(eps="0.01"), ScenarioError, r"eps = '0.01' is a str"),
    ("T str", lambda: R(T="50"), ScenarioError, r"T = '50' is a str, expected a real number"),
    ("k1 complex", lambda: R(k1=2 + 0j), ScenarioError, r"k1 = \(2\+0j\) is a complex number"),
    ("k1 nan", lambda: R(k1=np.nan), ScenarioError, r"k1 = nan, expected a finite number"),
    ("leader_velocity_known str", lambda: R(leader_velocity_known="no"), ScenarioError,
     r"leader_velocity_known = 'no', expected True or False"),
    ("name not str", lambda: R(name=5), ScenarioError, r"name = 5, expected a str"),
    ("provenance str", lambda: R(provenance="paper"), ScenarioError,
     r"provenance = 'paper', expected a mapping"),
    ("provenance object", lambda: R(provenance={"alpha": object()}), ScenarioError,
     r"provenance\['alpha'\] = <object object .*> \(object\) is not JSON data"),
    ("provenance int key", lambda: R(provenance={1: "paper"}), ScenarioError,
     r"provenance has key 1 \(int\), expected str keys"),
    ("unknown field", lambda: R(velocity=1.0), ScenarioError,
     r"unknown Scenario field\(s\): \['velocity'\]; the fields are adjacency, "),
    # ---------------------------------------------------------------- graph
    ("adjacency str", lambda: R(adjacency="ring"), ScenarioError,
     r"adjacency = 'ring', expected an \(N, N\) array of weights .*ring_adjacency\(n\)"),
    ("adjacency None", lambda: R(adjacency=None), ScenarioError, r"adjacency = None"),
    ("adjacency complex", lambda: R(adjacency=np.eye(5) * 1j), ScenarioError,
     r"adjacency\[0, 0\] = 1j: a complex number"),
    ("adjacency ragged", lambda: R(adjacency=[[0, 1], [1]]), ScenarioError,
     r"adjacency\[0\] = \[0, 1\]: a nested sequence"),
    ("adjacency 3x3 with 5-agent parameters", lambda: R(adjacency=ring(3).adjacency),
     ScenarioError, r"^adjacency is 3x3 but leader_weights has 5 entries; expected 3"),
    ("adjacency 3x3, p of 5", lambda: _custom(p=[3, 3, 3, 3, 3]), ScenarioError,
     r"^adjacency is 3x3 but p has 5 entries; expected 3 \(one per agent\) or a scalar"),
    ("disconnected, right sizes", lambda: R(adjacency=np.zeros((5, 5))), ScenarioError,
     r"disconnected: 5 components"),
    # ---------------------------------------------------------------- the leader
    ("leader shape (3,)", lambda: R(leader=lambda t: np.zeros(3)), ScenarioError,
     r"leader\(0\.0\) returned 3 values \(\[0\., 0\., 0\.\]\), expected a pair"),
    ("leader strings", lambda: R(leader=lambda t: ("a", "b")), ScenarioError,
     r"leader\(0\.0\) returned the position 'a': expected a real number"),
    ("leader None", lambda: R(leader=lambda t: None), ScenarioError,
     r"leader\(0\.0\) returned None, expected a pair \(position, velocity\)"),
    ("leader arrays only", lambda: R(leader=_arrays_only), ScenarioError,
     r"leader\(0\.0\) failed: TypeError: .*takes a float t or an ndarray t"),
    ("leader scalars only", lambda: R(leader=_scalars_only), ScenarioError,
     r"leader\(t\) for t of shape \(50001,\) failed: TypeError"),
    ("leader position of shape 3 at scalar t", lambda: R(leader=lambda t: (np.zeros(3), 0.0)),
     ScenarioError, r"leader\(0\.0\) returned a position of shape \(3,\), expected one number"),
    ("leader wrong shape on the grid",
     lambda: R(leader=lambda t: (np.zeros(3), 0.0) if np.ndim(t) else (0.0, 0.0)),
     ScenarioError, r"returned a position of shape \(3,\), expected the shape of t, \(50001,\)"),
    ("leader nan on the grid",
     lambda: R(leader=lambda t: (np.where(np.asarray(t) > 10, np.nan, 0.0), 0 * t)),
     ScenarioError, r"returned a position of nan at t = 10\.001 s, expected finite values"),
    ("leader class not instance", lambda: R(leader=CosineLeader), ScenarioError,
     r"pass an instance, for example CosineLeader\(4\.0, 0\.2\), not the class"),
    ("leader not callable", lambda: R(leader=4.0), ScenarioError,
     r"leader = 4\.0, expected a callable"),
    ("CosineLeader str", lambda: CosineLeader("a", 0.2), ScenarioError,
     r"CosineLeader amplitude = 'a' is a str"),
    ("CosineLeader nan", lambda: CosineLeader(0.2, np.nan), ScenarioError,
     r"CosineLeader omega = nan, expected a finite number"),
    # ---------------------------------------------------------------- issue 8, item 5
    ("eps subnormal", lambda: R(eps=1e-310), ScenarioError,
     r"eps = 1e-310 is below the smallest accepted boundary layer 1e-12"),
    ("eps below minimum", lambda: R(eps=9e-13), ScenarioError, r"eps = 9e-13 is below"),
    ("true_mass too heavy for alpha", lambda: R(true_mass=[20.0, *M_TRUE[1:]]), ScenarioError,
     r"agent 1 \(index 0\): true_mass = 20 gives an unmodelled drift of up to "
     r"\|1/m - g\|\*q \+ \|f_hat\| = 1\.2, above alpha = 1;"),
    ("alpha too small for true_mass", lambda: R(alpha=[1.0, 0.39, 0.5, 0.46, 0.49]),
     ScenarioError, r"agent 3 \(index 2\): true_mass = .* = 0\.72, above alpha = 0\.5"),
    ("f_hat adds to the mismatch", lambda: R(beta=0.1, f_hat=[0.1, 0, 0, 0, 0]),
     ScenarioError, r"agent 1 \(index 0\).*= 1\.1, above alpha = 1; .*at least 1\.1"),
    # ---------------------------------------------------------------- scalars and sizes
    ("T/dt beyond a time grid", lambda: R(T=1e30), ScenarioError,
     r"T = 1e\+30 at dt = 0\.001 is 1e\+33 sampling periods"),
    ("ring(0)", lambda: ring(0), ScenarioError, r"^n = 0, expected at least 1 agent$"),
    ("ring(-3)", lambda: ring(-3), ScenarioError, r"^n = -3, expected at least 1 agent$"),
    ("ring('a')", lambda: ring("a"), ScenarioError, r"n = 'a', expected a whole number"),
    ("ring(1.5)", lambda: ring(1.5), ScenarioError, r"n = 1\.5, expected a whole number"),
    ("ring(True)", lambda: ring(True), ScenarioError, r"n = True, expected a whole number"),
    ("ring too large", lambda: ring(10**12), ScenarioError,
     r"ring\(1000000000000\): a scenario of .* agents needs about .* GB, more than the"),
    ("ring base", lambda: ring(5, base="fig9"), ScenarioError, r"paper scenario 'fig9'"),
    ("paper name", lambda: paper("Fig3"), ScenarioError,
     r"paper scenario 'Fig3' does not exist, expected one of"),
    # ---------------------------------------------------------------- solve_step
    ("solve_step t None", lambda: solve_step(FIG3, "qp2", None, X1, X2), ScenarioError,
     r"^t = None is a NoneType, expected a real number$"),
    ("solve_step t list", lambda: solve_step(FIG3, "qp2", [0, 1], X1, X2), ScenarioError,
     r"t = \[0, 1\], expected one time in seconds"),
    ("solve_step t str", lambda: solve_step(FIG3, "qp2", "0", X1, X2), ScenarioError,
     r"t = '0' is a str"),
    ("solve_step t inf", lambda: solve_step(FIG3, "qp2", np.inf, X1, X2), ScenarioError,
     r"t = inf, expected a finite time"),
    ("solve_step controller list", lambda: solve_step(FIG3, ["qp2"], 0.0, X1, X2),
     ScenarioError, r"controller = \['qp2'\], expected one of \['clf', 'qp1', 'qp2'.*not a list"),
    ("solve_step controller case", lambda: solve_step(FIG3, "QP2", 0.0, X1, X2),
     ScenarioError, r"controller = 'QP2', expected one of"),
    ("solve_step solver list", lambda: _step(solver=["exact"]), ScenarioError,
     r"solver = \['exact'\], expected one of \['exact', 'clarabel'\] \(one name, not a list\)"),
    ("solve_step policy", lambda: _step(on_infeasible="skip"), ScenarioError,
     r"on_infeasible = 'skip', expected one of \['midpoint', 'brake', 'raise'\]"),
    ("solve_step scenario name", lambda: solve_step("fig3", "qp2", 0.0, X1, X2), ScenarioError,
     r"scenario is str \('fig3'\), expected a Scenario \(for example .*paper\('fig3'\)\)"),
    ("solve_step x1 short", lambda: solve_step(FIG3, "qp2", 0.0, X1[:3], X2), ScenarioError,
     r"x1 has shape \(3,\), expected \(5,\)"),
    ("solve_step x2 str", lambda: solve_step(FIG3, "qp2", 0.0, X1, ["a"] * 5), ScenarioError,
     r"x2\[0\] \(agent 1 \(index 0\)\) = 'a'"),
    ("solve_step x2 nan", lambda: solve_step(FIG3, "qp2", 0.0, X1, [0, np.nan, 0, 0, 0]),
     ScenarioError, r"x2\[1\] \(agent 2\) is nan"),
    # ---------------------------------------------------------------- Clarabel settings
    ("clarabel unknown setting",
     lambda: StepController(FIG3, "qp2", "clarabel", clarabel_tolerances={"nope": 1}),
     ScenarioError, r"clarabel_tolerances\['nope'\]: not a Clarabel setting; valid names are "
                    r".*max_iter, .*tol_gap_abs, .*verbose$"),
    ("clarabel bad value",
     lambda: StepController(FIG3, "qp2", "clarabel", clarabel_tolerances={"max_iter": "a"}),
     ScenarioError, r"clarabel_tolerances\['max_iter'\] = 'a': Clarabel refuses it"),
    ("clarabel not a dict",
     lambda: StepController(FIG3, "qp2", "clarabel", clarabel_tolerances="tight"),
     ScenarioError, r"clarabel_tolerances = 'tight', expected a dict"),
    ("simulate clarabel unknown setting",
     lambda: simulate(FIG3, "qp2", "clarabel", clarabel_tolerances={"tolerance": 1e-9}),
     ScenarioError, r"clarabel_tolerances\['tolerance'\]: not a Clarabel setting"),
    # ---------------------------------------------------------------- simulate
    ("simulate steps float", lambda: simulate(FIG3, "qp2", steps=1.5), ScenarioError,
     r"steps = 1\.5, expected an integer in \[0, 50000\]"),
    ("simulate steps bool", lambda: simulate(FIG3, "qp2", steps=True), ScenarioError,
     r"steps = True, expected an integer"),
    ("simulate steps beyond T", lambda: simulate(FIG3, "qp2", steps=10**6), ScenarioError,
     r"steps = 1000000, expected an integer in \[0, 50000\]"),
    ("simulate progress str", lambda: simulate(FIG3, "qp2", steps=1, progress="yes"),
     ScenarioError, r"progress = 'yes', expected True, False or None"),
    ("simulate scenario function", lambda: simulate(paper, "qp2"), ScenarioError,
     r"scenario is function"),
    ("simulate T too long for memory", lambda: simulate(R(T=1e9), "qp2"), ScenarioError,
     r"1,000,000,000,000 steps for N = 5 agents, needs about .* GB.* a larger dt"),
    ("simulate dt too small for memory", lambda: simulate(R(dt=1e-12), "qp2"), ScenarioError,
     r"at dt = 1e-12 s, 50,000,000,000,000 steps .* needs about"),
    ("desired dynamics eps", lambda: safecbf.simulate_desired_dynamics(FIG3, eps=1e-300),
     ScenarioError, r"eps = 1e-300 is below the smallest accepted"),
    ("desired dynamics dt", lambda: safecbf.simulate_desired_dynamics(FIG3, dt="0.1"),
     ScenarioError, r"dt = '0\.1' is a str"),
    ("desired dynamics memory", lambda: safecbf.simulate_desired_dynamics(FIG3, dt=1e-12),
     ScenarioError, r"integrating the desired dynamics .* needs about .* use a larger dt"),
    # ---------------------------------------------------------------- vary and sweep
    ("vary reversed range", lambda: vary(FIG3, n=2, seed=1, p=(3.5, 2.0)), ScenarioError,
     r"^vary: p = \(3\.5, 2\.0\), expected \(low, high\) with low <= high, got low 3\.5 > "
     r"high 2$"),
    ("vary str range", lambda: vary(FIG3, n=2, seed=1, p=("a", "b")), ScenarioError,
     r"^vary: p = \('a', 'b'\), expected \(low, high\): two finite numbers$"),
    ("vary nan range", lambda: vary(FIG3, n=2, seed=1, p=(float("nan"), 3.0)), ScenarioError,
     r"^vary: p = \(nan, 3\.0\), expected \(low, high\): two finite numbers$"),
    ("vary bool range", lambda: vary(FIG3, n=2, seed=1, p=(True, 3.0)), ScenarioError,
     r"^vary: p = \(True, 3\.0\), expected \(low, high\): two finite numbers$"),
    ("vary three-number range", lambda: vary(FIG3, n=2, seed=1, p=(1.0, 2.0, 3.0)),
     ScenarioError, r"^vary: p = \(1\.0, 2\.0, 3\.0\), expected \(low, high\)"),
    ("vary infinite width", lambda: vary(FIG3, n=2, seed=1, k1=(-1e308, 1e308)),
     ScenarioError, r"^vary: k1 = .*expected \(low, high\) with a finite width, got high - "
                    r"low = inf$"),
    ("vary seed -1", lambda: vary(FIG3, n=2, seed=-1, p=(2.0, 3.0)), ScenarioError,
     r"^vary: seed = -1, expected a whole number >= 0 or None$"),
    ("vary seed 1.5", lambda: vary(FIG3, n=2, seed=1.5, p=(2.0, 3.0)), ScenarioError,
     r"^vary: seed = 1\.5, expected a whole number >= 0 or None$"),
    ("vary seed str", lambda: vary(FIG3, n=2, seed="x", p=(2.0, 3.0)), ScenarioError,
     r"^vary: seed = 'x', expected a whole number >= 0 or None$"),
    ("vary seed bool", lambda: vary(FIG3, n=2, seed=True, p=(2.0, 3.0)), ScenarioError,
     r"^vary: seed = True, expected a whole number"),
    ("vary draws beyond memory", lambda: vary(FIG3, n=10**12, seed=1, p=(2.0, 3.0)),
     ScenarioError, r"^vary: n = 1,000,000,000,000 scenarios of 5 agents and 50,001 samples "
                    r"\(about \d+ kB each\) needs about .* GB, more than the .* GB of memory "
                    r"available; expected fewer scenarios \(at most about [\d,]+\)"),
    ("vary grid beyond memory", lambda: vary(FIG3, p=[3.0] * 10**4, k1=[1.0] * 10**4),
     ScenarioError, r"^vary: a grid of 100,000,000 scenarios \(10000 p x 10000 k1\) of 5 "
                    r"agents .* needs about"),
    ("sweep one scenario", lambda: safecbf.sweep(FIG3), ScenarioError,
     r"^scenarios is one Scenario \('fig3'\), expected a list of scenarios: "
     r"sweep\(\[scenario\]\)"),
    ("sweep a number", lambda: safecbf.sweep(3), ScenarioError,
     r"^scenarios = 3, expected a list of scenarios"),
    ("sweep a str", lambda: safecbf.sweep("fig3"), ScenarioError,
     r"^scenarios = 'fig3', expected a list of scenarios"),
    ("sweep record", lambda: safecbf.sweep([FIG3], record="zzz", workers=1), ScenarioError,
     r"^record = 'zzz', expected one of \['states', 'full', 'summary'\]$"),
    # ---------------------------------------------------------------- result files
    ("load not a path", lambda: SimulationResult.load(3), ResultFileError,
     r"path = 3, expected a file name \(str or Path\)"),
    ("load missing", lambda: SimulationResult.load("/nonexistent/run"), ResultFileError,
     r"no result file /nonexistent/run or /nonexistent/run\.npz: not found"),
    ("load directory", lambda: SimulationResult.load("/"), ResultFileError,
     r"/ is a directory"),
]


@pytest.mark.parametrize(("make", "error", "match"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input_gets_one_line_naming_the_culprit(make, error, match):
    with pytest.raises(error, match=match) as info:
        make()
    assert isinstance(info.value, ValueError) and isinstance(info.value, SafeCBFError)
    assert "\n" not in str(info.value), str(info.value)


def test_errors_record_parameter_and_agent():
    with pytest.raises(ScenarioError) as e:
        R(p=[3, 3, "x", 3, 3])
    assert (e.value.parameter, e.value.agent) == ("p", 2)
    with pytest.raises(ScenarioError) as e:
        R(true_mass=[20.0, *M_TRUE[1:]])
    assert (e.value.parameter, e.value.agent) == ("true_mass", 0)
    with pytest.raises(ScenarioError) as e:
        solve_step(FIG3, "qp2", None, X1, X2)
    assert e.value.parameter == "t"


def test_save_to_a_json_name_is_refused(tmp_path):
    res = simulate(FIG3.replace(T=0.01), "qp2")
    with pytest.raises(ResultFileError, match=r"x\.json: a result is saved as one \.npz file"):
        res.save(tmp_path / "x.json")


def test_the_paper_scenarios_sit_exactly_on_the_true_mass_bound():
    """alpha_i = q_i |1/m_i - g_i| holds to rounding: accepted; a hair less alpha: refused."""
    for name in ("fig1", "fig3", "fig4", "fig6"):
        paper(name)  # builds
    drift = FIG3.q * np.abs(1 / M_TRUE - 1 / M_HAT)
    np.testing.assert_allclose(drift, FIG3.alpha, rtol=1e-12)
    with pytest.raises(ScenarioError, match="agent 1 .*above alpha"):
        R(alpha=FIG3.alpha * np.array([1 - 1e-6, 1, 1, 1, 1]))
    # the plant is the model when true_mass is None: no mismatch to check
    assert R(alpha=0.0, true_mass=None).true_mass is None


def test_smallest_eps_is_accepted():
    assert R(eps=1e-12).eps == 1e-12


def test_bench_rejects_impossible_sizes_before_running_anything(capsys):
    from safecbf import bench

    for sizes, match in [(["0"], "0 agents: a size must be at least 1"),
                         (["-3"], "-3 agents"), (["a"], "'a' is not a whole number")]:
        with pytest.raises(SystemExit) as e:
            bench.main(["--sizes", *sizes])
        err = capsys.readouterr()
        assert e.value.code == 2 and match in err.err and err.out == ""
        assert len(err.err.strip().splitlines()) == 1
    assert bench.main(["--sizes", "5", str(10**12)]) == 2  # checked before the first row
    err = capsys.readouterr()
    assert err.out == "" and "the benchmark at N = 1000000000000 agents" in err.err
