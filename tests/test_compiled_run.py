"""The compiled run against the step-by-step path; record modes; threads; the disk cache."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from safecbf import InfeasibleStepError, ScenarioError, SimulationResult, simulate
from safecbf.model import constraints as C
from safecbf.model.scenarios import PAPER_CONTROLLER, paper, ring

TOL = 1e-12
TRAJECTORY = ("x1", "x2", "w", "delta", "u", "rows_a", "rows_b", "lower", "upper")


def agree(a, b, tol=TOL):
    assert a.metadata["engine"] == "compiled" and b.metadata["engine"] == "step"
    np.testing.assert_array_equal(a.status, b.status)
    for name in TRAJECTORY:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        scale = 1.0 + np.abs(y)
        assert np.all(np.abs(x - y) <= tol * scale), (name, np.max(np.abs(x - y) / scale))


@pytest.fixture(scope="module")
def mixed_team():
    """fig3 with every per-agent parameter different (as in test_solvers.py)."""
    return paper("fig3").replace(
        p=[3.0, 3.5, 4.0, 2.8, 5.0], v=[2.5, 2.0, 3.0, 1.8, 2.2],
        alpha=[1.0, 0.3, 0.6, 0.2, 0.45], beta=[0.1, 0.2, 0.05, 0.3, 0.02],
        f_hat=[0.05, -0.2, 0.0, 0.3, -0.01], rho=(0.7, 1.3, 2.1, 0.9), lam=1.7,
        slack_weight=3.0, true_mass=None, T=3.0,
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fig1", "fig2", "fig3", "fig4", "fig5", "fig6"])
def test_compiled_run_is_the_step_by_step_run_on_every_paper_scenario(name):
    sc = paper(name).replace(T=13.0 if name == "fig2" else 3.0)  # fig2: past QP1's failure
    ctrl = PAPER_CONTROLLER[name]
    a, b = simulate(sc, ctrl), simulate(sc, ctrl, compiled=False)
    agree(a, b)
    if name == "fig2":
        assert (a.status != 0).any()


@pytest.mark.slow
def test_full_length_compiled_run_is_the_step_by_step_run():
    sc = paper("fig3")
    agree(simulate(sc, "qp2"), simulate(sc, "qp2", compiled=False))


@pytest.mark.parametrize("controller", ["clf", "qp1", "qp2"])
def test_compiled_run_on_a_heterogeneous_team(mixed_team, controller):
    sc = mixed_team
    if controller == "qp1":  # the exponential CBF needs hdot_r(0) + rho2 h_r(0) > 0
        sc = sc.replace(x1_0=[-1.8, -1.4, -1.0, -0.6, -0.2])
    agree(simulate(sc, controller), simulate(sc, controller, compiled=False))


def test_compiled_run_on_a_large_sparse_team():
    sc = ring(300, T=0.3)  # above the dense limit: both paths use the sparse Laplacian
    agree(simulate(sc, "qp2"), simulate(sc, "qp2", compiled=False))


@C.jittable
def braking_rows_only(w, s):
    """QP2 without its velocity row: a user-defined controller."""
    upper, lower = C.input_bound(w, s)
    return (C.braking_cbf_plus(w, s), C.braking_cbf_minus(w, s), upper, lower)


@pytest.mark.slow
def test_a_user_controller_runs_compiled(monkeypatch):
    from safecbf.control.rows import CONTROLLERS, Controller

    monkeypatch.setitem(CONTROLLERS, "braking", Controller(
        braking_rows_only, ("h+", "h-", "input upper", "input lower")))
    sc = paper("fig3").replace(T=1.0)
    a, b = simulate(sc, "braking"), simulate(sc, "braking", compiled=False)
    agree(a, b)
    assert a.rows_a.shape == (1000, 4, 5)


@pytest.mark.parametrize("policy", ["midpoint", "brake"])
def test_every_policy_compiled(policy):
    sc = paper("fig2").replace(T=13.0)
    a = simulate(sc, "qp1", on_infeasible=policy)
    agree(a, simulate(sc, "qp1", on_infeasible=policy, compiled=False))
    assert a.infeasible_steps()["count"] > 0


def test_raise_policy_compiled_stops_where_the_step_by_step_run_stops():
    sc = paper("fig2").replace(T=13.0)
    with pytest.raises(InfeasibleStepError) as ea:
        simulate(sc, "qp1", on_infeasible="raise")
    with pytest.raises(InfeasibleStepError) as eb:
        simulate(sc, "qp1", on_infeasible="raise", compiled=False)
    assert str(ea.value).split(": the rows")[0] == str(eb.value).split(": the rows")[0]
    assert ea.value.agents == eb.value.agents and ea.value.time == eb.value.time
    agree(ea.value.partial_result, eb.value.partial_result)
    assert ea.value.partial_result.steps_completed == 11627


def _owner(a):
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


@pytest.mark.parametrize("case", ["states", "summary", "full every 3", "policy",
                                  "random disturbance", "user controller"])
def test_compiled_run_arrays_are_distinct(monkeypatch, case):
    """The one-thread run is compiled with every array argument marked ``noalias``.

    That is a promise to LLVM (safecbf.run.compiled.DistinctArrays): no argument's data
    overlaps another's.
    A run that broke it could compute anything, so every call of every kind is checked.
    """
    from safecbf.control.rows import CONTROLLERS, Controller
    from safecbf.model import disturbances as D
    from safecbf.run import compiled as kernels

    sc, controller, options = paper("fig3").replace(T=0.2), "qp2", {}
    if case == "states":
        sc = sc.replace(leader_velocity_known=True)
    elif case == "summary":
        options = {"record": "summary"}
    elif case == "full every 3":
        options = {"record": "full", "record_every": 3}
    elif case == "policy":
        sc, controller, options = paper("fig2").replace(T=12.0), "qp1", {
            "on_infeasible": "midpoint"}
    elif case == "random disturbance":
        sc = sc.replace(true_mass=None)
        sc = sc.replace(disturbance=D.random_band(sc, seed=1, hold=0.05))
    else:
        monkeypatch.setitem(CONTROLLERS, "braking", Controller(
            braking_rows_only, ("h+", "h-", "input upper", "input lower")))
        controller = "braking"
    mod = kernels.run_kernels(controller)
    real, calls = mod.run_serial, []

    def spy(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(mod, "run_serial", spy)
    res = simulate(sc, controller, **options)
    assert res.metadata["engine"] == "compiled" and res.metadata["threads"] == 1
    assert len(calls) >= 2  # the compile call (no steps) and at least one chunk of steps
    for args in calls:
        arrays = [a for arg in args for a in (arg if isinstance(arg, tuple) else (arg,))
                  if isinstance(a, np.ndarray)]
        assert len(arrays) == 35, "the run's array arguments: update with its signature"
        owners = [_owner(a) for a in arrays]  # not even disjoint views of one buffer
        assert len({id(o) for o in owners}) == len(arrays), case
        for i, a in enumerate(arrays):
            for b in arrays[i + 1:]:
                assert not np.shares_memory(a, b), (case, a.shape, b.shape)
    if case == "policy":
        assert res.infeasible_steps()["count"] > 0  # the fallback branch ran


# --------------------------------------------------------------------------- record modes
@pytest.fixture(scope="module")
def fig2_modes():
    sc = paper("fig2").replace(T=14.0)
    return {mode: simulate(sc, "qp1", record=mode) for mode in ("full", "states", "summary")}


def test_states_recomputes_what_full_records_bit_for_bit(fig2_modes, tmp_path):
    full, states = fig2_modes["full"], fig2_modes["states"]
    assert states.stored("rows_a") is None and states.stored("u") is None
    back = SimulationResult.load(states.save(tmp_path / "s"))
    for res in (states, back):
        for name in SimulationResult._ARRAYS:
            if name not in ("step_time", "qp_time"):
                np.testing.assert_array_equal(getattr(res, name), getattr(full, name), name)
        np.testing.assert_array_equal(res.active, full.active)
        np.testing.assert_array_equal(res.row_margins(), full.row_margins())
    full_back = SimulationResult.load(full.save(tmp_path / "f"))
    np.testing.assert_array_equal(full_back.rows_a, full.rows_a)
    assert (tmp_path / "s.npz").stat().st_size < 0.6 * (tmp_path / "f.npz").stat().st_size


def test_every_record_mode_gives_the_same_metrics(fig2_modes, tmp_path):
    full, summary = fig2_modes["full"], fig2_modes["summary"]
    assert summary.record == "summary" and not summary.complete
    with pytest.raises(ValueError, match="record='summary' keeps no trajectory"):
        _ = summary.x1
    for res in (summary, SimulationResult.load(summary.save(tmp_path / "m"))):
        for k, v in full.violations().items():
            np.testing.assert_array_equal(res.violations()[k], v)
        assert res.infeasible_steps() == full.infeasible_steps()
        for after in (None, 3.0, 10.0):
            for rel in ("leader", "reachable"):
                assert res.tracking_rms(after, rel) == pytest.approx(
                    full.tracking_rms(after, rel), rel=1e-12)
        np.testing.assert_allclose(res.input_total_variation(), full.input_total_variation(),
                                   rtol=1e-12)
        np.testing.assert_array_equal(res.input_reversals(), full.input_reversals())
        for k, v in full.barrier_minima().items():
            np.testing.assert_array_equal(res.barrier_minima()[k], v)
        margins = res.safety_margins()
        for k, v in full.safety_margins().items():
            assert margins[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    from safecbf.study.analysis import safety_margins

    ours, theirs = full.safety_margins(), safety_margins(full)
    for k, v in theirs.items():
        assert ours[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_record_every_keeps_every_kth_sample_and_all_metrics():
    sc = paper("fig3").replace(T=2.0)
    full = simulate(sc, "qp2", record="full")
    dec = simulate(sc, "qp2", record_every=7)
    np.testing.assert_array_equal(dec.x1, full.x1[::7])
    np.testing.assert_array_equal(dec.t, full.t[::7])
    np.testing.assert_array_equal(dec.w, full.w[::7])
    np.testing.assert_array_equal(dec.rows_a, full.rows_a[::7])
    assert dec.infeasible_steps() == full.infeasible_steps()
    assert dec.tracking_rms() == pytest.approx(full.tracking_rms(), rel=1e-12)
    with pytest.raises(ValueError, match="record_every = 0"):
        simulate(sc, "qp2", record_every=0)
    with pytest.raises(ValueError, match="record = 'all'"):
        simulate(sc, "qp2", record="all")


@pytest.mark.slow
def test_threads_give_the_same_bits():
    sc = ring(64, T=0.5)
    one, two = simulate(sc, "qp2", threads=1), simulate(sc, "qp2", threads=2)
    assert one.metadata["threads"] == 1 and two.metadata["threads"] == 2
    for name in ("x1", "x2", "w", "status"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    assert one.tracking_rms() == two.tracking_rms()
    # decimated full records: each version counts samples and phases itself (QP2 again: the
    # versions do not depend on the controller, and each controller's threaded run costs
    # a minute to compile)
    one, two = (simulate(sc, "qp2", threads=t, record="full", record_every=3) for t in (1, 2))
    for name in ("x1", "x2", "w", "status", "rows_a", "rows_b", "lower", "upper"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    with pytest.raises(ValueError, match="threads = 0"):
        simulate(sc, "qp2", threads=0)


def test_large_teams_use_every_core_by_default(monkeypatch):
    import importlib

    import numba

    module = importlib.import_module("safecbf.run.driver")
    cores = numba.config.NUMBA_NUM_THREADS
    for n, expected in ((module.THREAD_MIN_AGENTS - 1, 1), (module.THREAD_MIN_AGENTS, 2)):
        res = simulate(ring(n, T=0.003), "qp2")
        assert res.metadata["threads"] == min(expected, cores), n
    # the rule on a machine of 32 cores: at most one thread per AGENTS_PER_THREAD agents
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 32)
    per = module.AGENTS_PER_THREAD
    assert [module._choose_threads(None, n) for n in
            (module.THREAD_MIN_AGENTS - 1, module.THREAD_MIN_AGENTS, 5 * per, 10**6)] == [
        1, module.THREAD_MIN_AGENTS // per, 5, 32]
    assert module._choose_threads(3, 10) == 3


def chunk_share(n_threads, seconds_per_step, n_total=20_000, first=50):
    """Drive Chunks on a fake clock; return the share of steps run on threads."""
    from safecbf.run.driver import Chunks

    chunks, k, threaded = Chunks(n_threads, adapt=True, first=first), 0, 0
    while k < n_total:
        th, steps = chunks.next()
        steps = min(steps, n_total - k)
        chunks.done(th, steps, steps * seconds_per_step[th])
        threaded += steps if th > 1 else 0
        k += steps
    return threaded / n_total


@pytest.mark.parametrize("slower, at_most", [(8.0, 0.02), (1.3, 0.10)])
def test_threads_step_aside_where_they_do_not_pay(slower, at_most):
    """A loaded machine (threads 8x or 1.3x slower): nearly every step on one thread."""
    assert chunk_share(2, {1: 1e-4, 2: slower * 1e-4}) <= at_most


@pytest.mark.parametrize("faster", [1.3, 1.8])
def test_threads_run_where_they_pay(faster):
    assert chunk_share(2, {1: 1e-4, 2: 1e-4 / faster}) >= 0.9


def test_a_run_that_switches_threads_gives_the_same_bits(monkeypatch):
    """The automatic run switches between one thread and two every chunk: the same bits."""
    import importlib

    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one core")
    module = importlib.import_module("safecbf.run.driver")
    monkeypatch.setattr(module, "THREAD_MIN_AGENTS", 64)
    monkeypatch.setattr(module, "AGENTS_PER_THREAD", 32)
    monkeypatch.setattr(module, "PROBE_EVERY", 1)  # try the other version every other chunk
    monkeypatch.setattr(module, "FIRST_CHUNK_AGENT_STEPS", 64 * 7)  # chunks of a few steps
    monkeypatch.setattr(module, "CHUNK_SECONDS", 1e-5)
    monkeypatch.setattr(module, "PROBE_SECONDS", 1e-5)
    sc = ring(64, T=0.3)
    auto, one = simulate(sc, "qp2", record="full"), simulate(sc, "qp2", threads=1, record="full")
    assert auto.metadata["threads"] == 2 and auto.metadata["chunks"] >= 20
    assert 0 < auto.metadata["threaded_steps"] < sc.n_steps  # it ran on both
    for name in ("x1", "x2", "w", "delta", "status", "rows_a", "rows_b", "lower", "upper"):
        np.testing.assert_array_equal(getattr(auto, name), getattr(one, name))
    assert auto.tracking_rms() == one.tracking_rms()
    assert auto.safety_margins() == one.safety_margins()


# --------------------------------------------------------------------------- disk cache
USER_MODULE = '''
from safecbf import constraints as C

GAIN = {gain}


@C.jittable
def my_family(w, s):
    return GAIN * (s.w_max - w)


@C.jittable
def my_rows(w, s):
    upper, lower = C.input_bound(w, s)
    return (my_family(w, s), lower)
'''

DRIVER = '''
import json, sys
sys.path.insert(0, sys.argv[1])
import my_controller
from safecbf import simulate
from safecbf.control.rows import CONTROLLERS, Controller
from safecbf.model.scenarios import paper
CONTROLLERS["mine"] = Controller(my_controller.my_rows, ("mine", "lower"))
from safecbf.run import compiled as kernels
res = simulate(paper("fig3").replace(T=0.05), "mine", record="full")
mod = kernels.run_kernels("mine")
print(json.dumps({"b0": float(res.rows_b[0, 0, 0]), "module": mod.__name__,
                  "hits": len(mod.run_serial.stats.cache_hits),
                  "misses": len(mod.run_serial.stats.cache_misses)}))
'''


def _run_driver(tmp_path, cache):
    env = dict(os.environ, SAFECBF_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", DRIVER, str(tmp_path)], capture_output=True,
                         text=True, env=env, check=True).stdout
    import json

    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_disk_cache_serves_a_new_process_and_never_stale_code(tmp_path):
    cache = tmp_path / "cache"
    (tmp_path / "my_controller.py").write_text(USER_MODULE.format(gain=1.0))
    first = _run_driver(tmp_path, cache)
    second = _run_driver(tmp_path, cache)
    assert first["misses"] == 1 and first["hits"] == 0  # compiled in the first process
    assert second["hits"] == 1 and second["misses"] == 0  # loaded from disk in the next
    assert second["module"] == first["module"]
    # edit the family the rows function calls (another function, same file: Numba's own
    # cache would key only on the file of the cached function)
    (tmp_path / "my_controller.py").write_text(USER_MODULE.format(gain=2.0))
    edited = _run_driver(tmp_path, cache)
    assert edited["module"] != first["module"] and edited["misses"] == 1
    assert edited["b0"] == pytest.approx(2 * first["b0"])


def _load_user_module(path, name, text):
    import importlib.util

    path.write_text(text)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cache_key_sees_global_arrays_and_tuples(tmp_path):
    from safecbf.control.codegen import source_key

    text = ("import numpy as np\nfrom safecbf import constraints as C\n"
            "WEIGHTS = np.array([1.0, 2.0])\nPAIR = (np.array([3.0]), 4.0)\n\n\n"
            "@C.jittable\ndef rows(w, s):\n"
            "    return (WEIGHTS[0] * PAIR[0][0] * (s.w_max - w),)\n")
    keys = [source_key((_load_user_module(tmp_path / f"m{k}.py", "key_user", t).rows,))
            for k, t in enumerate((
                text,
                text,  # the same code again, another module object: the same key
                # a global array is compiled in as a constant: another value, another key
                text.replace("[1.0, 2.0]", "[1.0, 2.5]"),
                # so is an array inside a tuple, whose repr would print 3.0 for both
                text.replace("[3.0]", "[3.0000000000001]"),
                text.replace("- w", "+ w")))]
    assert keys[0] == keys[1] and len(set(keys)) == 4


@pytest.mark.slow
def test_an_unwritable_cache_is_not_an_error(tmp_path):
    """One line on stderr (no warning machinery), the run goes on, nothing left behind
    (before: a two-line UserWarning and a module in a new /tmp/safecbf-kernel-*)."""
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    code = ("import warnings, sys; from safecbf import simulate; "
            "from safecbf.model.scenarios import paper\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    r = simulate(paper('fig3').replace(T=0.01), 'qp2')\n"
            "print(r.steps_completed, len(w))")
    env = dict(os.environ, SAFECBF_CACHE_DIR=str(blocked / "sub"), TMPDIR=str(scratch))
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, env=env, check=True)
    assert done.stdout.split() == ["10", "0"]
    assert done.stderr.splitlines() == [
        f"safecbf: cannot write the kernel cache in {blocked / 'sub'} (Not a directory); "
        "compiling in memory, for this process only (set SAFECBF_CACHE_DIR to a writable "
        "directory to keep compiled code between processes)"]
    assert list(scratch.iterdir()) == []


def test_the_accumulator_functions_return_one_value_per_row_they_update():
    # the compiled run writes the k-th value back to the k-th row: a function returning
    # fewer values than its rows would leave rows unwritten without any error
    from safecbf.run.metrics import (
        ACC_ROWS,
        INPUT_ROWS,
        STATE_ROWS,
        accumulate_input,
        accumulate_state,
    )

    state = accumulate_state((0.0,) * len(STATE_ROWS), 0.5, -0.25, 0.3, 2.0, 1.0, 0.7)
    inputs = accumulate_input((0.0,) * len(INPUT_ROWS), 0.4, 0, 2.0, 1.0, 0.5, 0.2, -0.1,
                              -0.3, 2.0)
    assert len(state) == len(STATE_ROWS) and len(inputs) == len(INPUT_ROWS)
    assert not set(STATE_ROWS) & set(INPUT_ROWS)
    assert max(STATE_ROWS + INPUT_ROWS) < len(ACC_ROWS)


@pytest.mark.slow
def test_the_benchmark_floor_computes_the_runs_mathematics(mixed_team):
    """The bench's floor is the run without metrics, records and policy: the same states."""
    from safecbf.bench import mathematics_floor

    for sc, controller, steps in ((paper("fig3"), "qp2", 600), (mixed_team, "qp2", 600),
                                  (paper("fig4").replace(T=1.0), "qp2", 1000),
                                  (ring(40, T=0.5), "qp1", 500)):
        f = mathematics_floor(sc, steps, repeats=1, controller=controller)
        assert f["same_states"], sc.name
        assert f["feasible_agent_steps"] == sc.n_agents * steps
        assert f["floor_ns"] > 0 and f["states_ns"] > 0 and f["summary_ns"] > 0
    # QP1 is infeasible in fig2 from t = 11.627 s (and no step is rescued by the rounding
    # allowance): the floor counts the run's infeasible steps. It even ends in the run's
    # state, by a property of fig2: its empty intervals lie above the input bound q g, so
    # the midpoint policy's input, clipped to the bound, is the closed form's clamped one.
    infeasible = simulate(paper("fig2"), "qp1", steps=12_000).summary()["infeasible"]["count"]
    f = mathematics_floor(paper("fig2"), 12_000, repeats=1, controller="qp1")
    assert infeasible > 0 and f["feasible_agent_steps"] == 5 * 12_000 - infeasible
    assert f["same_states"]


def test_the_benchmark_floor_refuses_a_disturbance():
    from safecbf.bench import mathematics_floor
    from safecbf.model.disturbances import outward

    sc = paper("fig3").replace(T=0.1, true_mass=None)
    sc = sc.replace(disturbance=outward(sc))
    with pytest.raises(ScenarioError, match="the floor runs without a disturbance; scenario") \
            as caught:
        mathematics_floor(sc, 10, repeats=1)
    assert caught.value.parameter == "scenario" and isinstance(caught.value, ValueError)
