"""Sweeps: rows equal single runs, locally and on a Dask LocalCluster; failures are rows."""

import ast
import doctest
import math
import os
import re
import signal
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from safecbf import CosineLeader, ScenarioError, simulate, sweep
from safecbf.model.scenarios import paper, vary
from safecbf.run.sweeps import CHUNKS_PER_WORKER, COLUMNS, SHRINK, task_sizes


@pytest.fixture(scope="module")
def scenarios():
    base = paper("fig3").replace(T=2.0)
    return vary(base, n=4, seed=3, p=(2.0, 4.0), k1=[1.5, 2.0])


def check_rows(table, scenarios):
    assert list(table["name"]) == [sc.name for sc in scenarios]
    assert "p" in table.columns
    for row, sc in zip(table.itertuples(), scenarios, strict=True):
        res = simulate(sc, "qp2")
        viol = res.violations()
        assert row.max_position_excess == viol["position"].max()
        assert row.max_velocity_excess == viol["velocity"].max()
        assert row.max_input_excess == viol["input"].max()
        assert row.infeasible_steps == res.infeasible_steps()["count"]
        assert row.tracking_rms == pytest.approx(res.tracking_rms(), rel=1e-12)
        assert row.p == pytest.approx(sc.p[0]) and pd.isna(row.error)
        check_new_columns(table.loc[row.Index], res, None)


def check_new_columns(row, res, after):
    """The columns beyond the safety maxima, each against the run's own methods."""
    window = res.t >= (res.t[-1] / 2 if after is None else after)
    margins = res.safety_margins()
    infeasible = res.infeasible_steps()
    assert row["reachable_tracking_rms"] == pytest.approx(
        res.tracking_rms(after, relative_to="reachable"), rel=1e-12)
    assert row["tracking_rms"] == pytest.approx(res.tracking_rms(after), rel=1e-12)
    assert row["standing_still_rms"] == pytest.approx(
        np.sqrt(np.mean(res.leader[window] ** 2)), rel=1e-12)
    assert row["leader_peak"] == np.abs(res.leader).max()
    assert row["max_abs_x1"] == tuple(np.abs(res.x1).max(axis=0))
    for key in ("position_excess_between_samples", "min_h_plus", "min_h_minus", "min_h_s"):
        assert row[key] == margins[key], key
    assert row["solver_failures"] == infeasible["solver_failures"]
    first = infeasible["first_agents"]
    assert (math.isnan(row["first_infeasible_agent"]) if not first
            else row["first_infeasible_agent"] == first[0])


@pytest.mark.parametrize(("figure", "controller", "after"),
                         [("fig3", "qp2", None), ("fig2", "qp1", 5.0), ("fig1", "clf", 1.5)])
def test_every_new_column_equals_the_single_run(figure, controller, after):
    sc = paper(figure).replace(T=12.5 if controller == "qp1" else 3.0)
    table = sweep([sc], controller=controller, workers=1, after=after)
    row = table.iloc[0]
    res = simulate(sc, controller)
    check_new_columns(row, res, after)
    if controller == "qp1":  # fig2 runs out of room at about 11.6 s
        assert row["infeasible_steps"] > 0 and not math.isnan(row["first_infeasible_agent"])


def test_after_must_be_a_time():
    with pytest.raises(ScenarioError, match="after = -1.0, expected a finite number"):
        sweep([paper("fig3").replace(T=0.1)], workers=1, after=-1.0)


@pytest.mark.parametrize("bad", [0, -3, 1.5, True, "2"])
def test_chunk_size_must_be_a_whole_number(bad):
    with pytest.raises(ScenarioError, match=f"chunk_size = {bad!r}, expected a whole number"):
        sweep([paper("fig3").replace(T=0.1)], workers=1, chunk_size=bad)


@pytest.mark.parametrize("slots", [1, 2, 3, 8])
@pytest.mark.parametrize("n", [1, 2, 7, 31, 80, 200, 1000, 4099])
def test_tasks_shrink_to_one_scenario_at_the_end(n, slots):
    sizes = task_sizes(n, slots)
    cap = max(1, math.ceil(n / (CHUNKS_PER_WORKER * slots)))
    assert sum(sizes) == n and min(sizes) >= 1 and max(sizes) == cap
    assert all(a >= b for a, b in zip(sizes, sizes[1:], strict=False))  # never growing
    assert sizes[-min(n, slots):] == [1] * min(n, slots)  # each worker's last task: one
    left = n
    for size in sizes:  # each as large as the rule allows: the cap, or what is left over
        assert size == min(cap, max(1, left // (SHRINK * slots)))  # SHRINK x the workers
        left -= size


def test_a_given_chunk_size_is_kept_and_the_docstring_examples_hold():
    assert task_sizes(10, 2, size=4) == [4, 4, 2]
    assert task_sizes(3, 2, size=5) == [3]
    runner = doctest.DocTestRunner()
    for test in doctest.DocTestFinder().find(task_sizes, globs={"task_sizes": task_sizes}):
        runner.run(test)
    assert runner.failures == 0 and runner.tries == 3


def test_the_sweep_cuts_its_tasks_by_task_sizes(monkeypatch, sweep_module):
    sizes = []
    run_chunk = sweep_module._run_chunk

    def spy(chunk, *args):
        sizes.append(len(chunk))
        return run_chunk(chunk, *args)

    monkeypatch.setattr(sweep_module, "_run_chunk", spy)
    items = vary(paper("fig3").replace(T=0.05), n=6, seed=1, p=(2.0, 4.0))
    sweep(items, workers=1, chunk_size=4)
    assert sizes == [4, 2]
    sizes.clear()
    monkeypatch.setattr(sweep_module, "task_sizes", lambda n, slots, size: [3, 2, 1])
    table = sweep(items, workers=1)
    assert sizes == [3, 2, 1] and len(table) == 6


def test_a_dask_cluster_counts_its_threads():
    class Client:  # what _dask_slots asks of a dask.distributed.Client
        def __init__(self, threads):
            self.threads = threads

        def nthreads(self):
            return self.threads

    from safecbf.run.sweeps import _dask_slots

    assert _dask_slots(Client({"tcp://a": 4, "tcp://b": 2})) == 6
    assert _dask_slots(Client({})) == 1


def test_vary_grid_and_draws():
    base = paper("fig3")
    grid = vary(base, p=[2.0, 3.0], k1=[1.0, 2.0, 3.0])
    assert len(grid) == 6 and [sc.k1 for sc in grid[:3]] == [1.0, 2.0, 3.0]
    draws = vary(base, n=5, seed=1, p=(2.0, 4.0))
    assert all(2.0 <= sc.p[0] <= 4.0 for sc in draws) and draws[0].name == "fig3-0"
    assert [sc.p[0] for sc in draws] == [sc.p[0] for sc in vary(base, n=5, seed=1,
                                                                 p=(2.0, 4.0))]
    with pytest.raises(ScenarioError, match="'pp' is not a Scenario field"):
        vary(base, pp=[1.0])
    with pytest.raises(ScenarioError, match="give n= to draw"):
        vary(base, p=(2.0, 4.0))
    # a combination the model refuses: the message names it, the model's reason follows
    with pytest.raises(ScenarioError, match=r"^vary: scenario fig3-0 \(p = 2, alpha = 0\.1\): "
                       r"agent 1 \(index 0\): true_mass") as caught:
        vary(base, p=[2.0, 3.0], alpha=[0.1, 0.5])
    assert caught.value.parameter == "true_mass" and caught.value.agent == 0


def test_sweep_rows_equal_single_runs_in_one_process(scenarios):
    check_rows(sweep(scenarios, workers=1), scenarios)


@pytest.mark.slow
def test_sweep_on_two_local_processes(scenarios):
    table = sweep(scenarios, workers=2)
    assert table.attrs["workers"] == 2
    check_rows(table, scenarios)


def _worker_pids():
    from safecbf.run.sweeps import _POOL
    return sorted(_POOL[0][2]._processes) if _POOL else []


@pytest.fixture
def sweep_module():
    import importlib

    module = importlib.import_module("safecbf.run.sweeps")
    yield module
    module.close_workers()  # whatever the test left, even when it failed


@pytest.mark.slow
def test_workers_are_kept_for_the_next_sweep_and_restarted_when_the_code_changes(
        scenarios, monkeypatch, sweep_module):
    first = sweep(scenarios, workers=2)
    pids = _worker_pids()
    assert len(pids) == 2
    again = sweep(scenarios, workers=2)
    assert _worker_pids() == pids  # no second start-up
    pd.testing.assert_frame_equal(first.drop(columns="wall_s"), again.drop(columns="wall_s"))
    # a scenario refused before anything runs leaves the workers as they were
    with pytest.raises(ScenarioError, match="cannot be pickled"):
        sweep([scenarios[0], scenarios[1].replace(leader=lambda t: (0 * t, 0 * t))],
              workers=2)
    assert _worker_pids() == pids
    # an edited module of the package: the old workers would run the old code
    stamp = sweep_module._code_stamp()
    monkeypatch.setattr(sweep_module, "_code_stamp", lambda: stamp + (("edited.py", 1, 1),))
    check_rows(sweep(scenarios, workers=2), scenarios)
    fresh = _worker_pids()
    assert fresh and not set(fresh) & set(pids)
    # a worker that died (killed, out of memory) is replaced before the next sweep
    dead = next(iter(sweep_module._POOL[0][2]._processes.values()))
    dead.kill()
    dead.join(timeout=30)
    check_rows(sweep(scenarios, workers=2), scenarios)
    assert not set(_worker_pids()) & set(fresh)
    sweep_module.close_workers()
    assert _worker_pids() == []


class DyingLeader:
    """A leader whose evaluation kills the worker process evaluating it (as the OOM killer)."""

    def __call__(self, t):
        import multiprocessing

        if multiprocessing.parent_process() is not None:
            os.kill(os.getpid(), signal.SIGKILL)
        return CosineLeader()(t)


@pytest.mark.slow
def test_a_scenario_that_kills_its_worker_becomes_a_row(scenarios, sweep_module):
    dying = scenarios[1].replace(leader=DyingLeader(), name="dies")
    items = [scenarios[0], dying, *scenarios[2:]]
    # tasks of two: the dying one's partner and the other worker's task are lost with it
    table = sweep(items, workers=2, chunk_size=2)
    assert list(table["name"]) == [sc.name for sc in items] and table.attrs["complete"]
    error = table.loc[1, "error"]
    assert error.startswith("WorkerDied: ") and "SIGKILL" in error and "out-of-memory" in error
    assert table.loc[1, [c for c in COLUMNS if c != "error"]].isna().all()
    healthy = [sc for sc in items if sc is not dying]
    check_rows(table.drop(index=1), healthy)
    check_rows(sweep(healthy, workers=2), healthy)  # the next sweep gets healthy workers
    sweep_module.close_workers()


@pytest.mark.slow
def test_ctrl_c_stops_the_workers_at_once(scenarios, monkeypatch, sweep_module):
    import importlib

    progress = importlib.import_module("safecbf.run.progress").Progress
    sweep(scenarios[:2], workers=2)
    processes = list(sweep_module._POOL[0][2]._processes.values())

    def interrupt(self, done):
        raise KeyboardInterrupt

    monkeypatch.setattr(progress, "update", interrupt)
    with pytest.raises(KeyboardInterrupt) as stopped:
        sweep(scenarios, workers=2, chunk_size=1)
    assert not sweep_module._POOL
    monkeypatch.undo()
    partial = stopped.value.partial_result  # the scenario finished first is kept
    assert len(partial) == 1 and not partial.attrs["complete"]
    k = int(partial.index[0])
    check_rows(partial, [scenarios[k]])
    for process in processes:
        # stopped, with an exit code: the executor's thread reaps its workers too, and
        # is_alive() can read a worker it has just reaped as alive (one CI run of 520 tests)
        assert sweep_module._exit_code(process) is not None


def _sweep_in_a_child(queue):
    from safecbf import sweep
    from safecbf.model.scenarios import paper

    table = sweep([paper("fig3").replace(T=0.05, name=f"s{k}") for k in range(2)],
                  workers=2)
    queue.put(len(table))


@pytest.mark.slow
def test_a_child_process_that_sweeps_exits():
    # multiprocessing joins a child's children before its exit hooks: kept workers in a
    # child would never let it exit, so a child's sweep gets workers for that sweep only
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_sweep_in_a_child, args=(queue,))
    child.start()
    child.join(timeout=240)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0
    assert queue.get(timeout=10) == 2


@pytest.mark.slow
def test_a_script_without_a_main_guard_gets_one_clear_error(tmp_path):
    # spawned workers import the main script: an unguarded sweep there cannot start them
    script = tmp_path / "unguarded.py"
    script.write_text("from safecbf import sweep\nfrom safecbf.model.scenarios import paper\n"
                      "sweep([paper('fig3').replace(T=0.05, name=f's{k}') for k in range(2)],"
                      " workers=2)\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 1
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("safecbf.errors.SafeCBFError: sweep: the worker processes ended "
                           "before running any scenario"), last
    assert "if __name__ == \"__main__\":" in last
    assert "ScenarioError: sweep was called while a worker process was importing" in run.stderr


def test_a_failing_scenario_is_an_error_row(scenarios):
    bad = paper("fig2").replace(T=13.0)
    # a controller the scenario cannot run: qp1 needs hdot_r(0) + rho2 h_r(0) > 0
    bad = bad.replace(x1_0=[-1.8, 2.8, -1.0, -0.6, -0.2], x2_0=[0, 0.5, 0, 0, 0], name="bad")
    table = sweep([scenarios[0], bad], controller="qp1", workers=1)
    assert pd.isna(table["error"].iloc[0])
    assert "hdot_r(0) + rho2*h_r(0)" in table["error"].iloc[1]
    assert math.isnan(table["tracking_rms"].iloc[1])


def test_a_lambda_leader_is_named_before_anything_runs():
    sc = paper("fig3").replace(T=0.1, leader=lambda t: (np.cos(t) * 0, np.sin(t) * 0))
    with pytest.raises(ScenarioError, match="scenario 1 .* its leader .*lambda.* cannot be "
                                            "pickled"):
        sweep([paper("fig3").replace(T=0.1), sc], workers=2)


@pytest.mark.slow
def test_sweep_on_a_dask_local_cluster(scenarios):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        table = sweep(scenarios, client=client)
    check_rows(table, scenarios)
    assert table.attrs["workers"] == 2  # two workers of one thread each


@pytest.mark.slow
def test_a_scenario_that_kills_its_dask_worker_becomes_a_row(scenarios):
    """As on local workers: the task is retried alone, then the scenario is an error row."""
    dask = pytest.importorskip("dask")
    distributed = pytest.importorskip("distributed")
    dying = scenarios[1].replace(leader=DyingLeader(), name="dies")
    items = [scenarios[0], dying, *scenarios[2:]]
    # allowed-failures 0: the first death fails the task (and any other task on that worker);
    # the default, 3, kills three more workers first, to the same end
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                     dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        table = sweep(items, client=client, chunk_size=2)  # the dying one has a partner
    assert list(table["name"]) == [sc.name for sc in items] and table.attrs["complete"]
    error = table.loc[1, "error"]
    assert error.startswith("WorkerDied: the Dask workers running this scenario died, in the "
                            "sweep and again when it was run alone (KilledWorker after 1 ")
    assert "out-of-memory" in error and "\n" not in error
    assert table.loc[1, [c for c in COLUMNS if c != "error"]].isna().all()
    check_rows(table.drop(index=1), [sc for sc in items if sc is not dying])


@pytest.mark.slow
def test_cli_sweep_writes_a_table(tmp_path):
    spec = tmp_path / "sweep.toml"
    spec.write_text('base = "fig3"\nn = 3\nseed = 2\nworkers = 1\n[overrides]\nT = 1.0\n'
                    '[ranges]\np = [2.5, 4.0]\n')
    out = tmp_path / "table.csv"
    r = subprocess.run([sys.executable, "-m", "safecbf", "sweep", str(spec), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "3 scenarios (0 failed)" in r.stdout


    table = pd.read_csv(out)
    assert len(table) == 3 and table["p"].between(2.5, 4.0).all()
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".")] == []  # no temp file
    r = subprocess.run([sys.executable, "-m", "safecbf", "sweep", str(spec), "--out",
                        str(tmp_path / "t.parquet")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    parquet = pd.read_parquet(tmp_path / "t.parquet")  # the same table, Parquet's types
    assert list(parquet.columns) == list(table.columns) and len(parquet) == 3
    for col in ("name", "p", "max_position_excess", "tracking_rms", "infeasible_steps"):
        assert parquet[col].tolist() == table[col].tolist(), col
    assert [tuple(x) for x in parquet["max_abs_x1"]] == [ast.literal_eval(x)
                                                         for x in table["max_abs_x1"]]


def test_cli_sweep_interrupted_keeps_the_finished_rows(tmp_path, monkeypatch, capsys):
    import importlib

    from safecbf.__main__ import main

    spec = tmp_path / "sweep.toml"
    spec.write_text('base = "fig3"\nn = 3\nseed = 2\nworkers = 1\n[overrides]\nT = 0.5\n'
                    '[ranges]\np = [2.5, 4.0]\n')
    out = tmp_path / "table.csv"
    progress = importlib.import_module("safecbf.run.progress").Progress
    calls = []

    def interrupt_on_second(self, done):
        if self.label == "sweep":  # not the runs' own progress
            calls.append(done)
            if len(calls) == 2:
                raise KeyboardInterrupt

    monkeypatch.setattr(progress, "update", interrupt_on_second)
    earlier = "name,max_position_excess,error\nan earlier sweep's complete table,0.0,\n"
    out.write_text(earlier)
    assert main(["sweep", str(spec), "--out", str(out)]) == 130
    err = capsys.readouterr().err
    partial = tmp_path / "table.partial.csv"
    assert f"2 of 3 scenarios finished, saved to {partial}" in err
    assert err.strip().endswith("interrupted")
    assert out.read_text() == earlier  # never overwritten by a partial table
    table = pd.read_csv(partial)
    assert list(table["scenario"]) == [0, 1] and table["error"].isna().all()


def test_a_parameter_equal_for_some_scenarios_and_per_agent_for_others_is_text(tmp_path):
    from safecbf.__main__ import _write_table

    base = paper("fig3").replace(T=0.05)
    items = [base.replace(p=4.0, name="scalar"),
             base.replace(p=[4.0, 4.5, 5.0, 5.5, 6.0], name="per-agent")]
    table = sweep(items, workers=1)
    assert table["p"].tolist() == ["4.0", "[4.0, 4.5, 5.0, 5.5, 6.0]"]  # one type per column
    _write_table(table, str(tmp_path / "t.parquet"))
    assert pd.read_parquet(tmp_path / "t.parquet")["p"].tolist() == table["p"].tolist()


# --------------------------------------------------------------------------- sweep files
#: A sweep file's text (TOML, lines ending in a newline; else JSON, on one line) -> the one
#: line its error must match after "sweep file PATH" (each key's type and range, and sizes).
BAD_SWEEP_FILES = {
    "nan in a range": ('n = 3\nseed = 1\n[ranges]\np = [nan, 3.0]\n',
                       r": ranges\.p = \(nan, 3\.0\), expected \(low, high\): two finite "
                       r"numbers$"),
    "reversed range": ('n = 3\n[ranges]\np = [3.5, 2.0]\n',
                       r": ranges\.p = \(3\.5, 2\.0\), expected \(low, high\) with low <= "),
    "nan in a grid": ('[ranges]\np = [nan, 3.0]\n',
                      r": scenario fig3-0 \(p = nan\): p\[0\] \(agent 1 \(index 0\)\) is "
                      r"nan, expected a finite number$"),
    "seed str": ('n = 3\nseed = "x"\n[ranges]\np = [2.0, 3.0]\n',
                 r": seed = 'x', expected the draws' seed, a whole number >= 0$"),
    "seed negative": ('n = 3\nseed = -1\n', r": seed = -1, expected the draws' seed"),
    "seed float": ('n = 3\nseed = 1.5\n', r": seed = 1\.5, expected the draws' seed"),
    "n zero": ('n = 0\n', r": n = 0, expected a whole number of random draws >= 1$"),
    "n bool": ('n = true\n', r": n = True, expected a whole number of random draws"),
    "n str": ('{"n": "3"}', r": n = '3', expected a whole number of random draws"),
    "n too many": ('n = 1000000000000\nseed = 1\n[ranges]\np = [2.0, 3.0]\n',
                   r": n = 1,000,000,000,000 scenarios of 5 agents and 50,001 samples \(about "
                   r"\d+ kB each\) needs about .* GB, more than the .* GB of memory available"),
    "grid too large": ('{"ranges": {"p": ' + str([3.0] * 10**4) + ', "k1": '
                       + str([1.0] * 10**4) + '}}',
                       r": a grid of 100,000,000 scenarios \(10000 p x 10000 k1\) .* needs "),
    "workers zero": ('workers = 0\n', r": workers = 0, expected local processes, a whole "),
    "overrides list": ('{"overrides": [1, 2]}',
                       r": overrides = \[1, 2\], expected a table of Scenario fields"),
    "overrides bad value": ('[overrides]\nT = "long"\n',
                            r": overrides: T = 'long' is a str, expected a real number$"),
    "overrides unknown field": ('[overrides]\nTT = 1.0\n',
                                r": overrides: unknown Scenario field\(s\): \['TT'\]"),
    "ranges list": ('{"ranges": [1, 2]}', r": ranges = \[1, 2\], expected a table"),
    "range not a list": ('[ranges]\np = 3.0\n',
                         r": ranges\.p = 3\.0, expected a non-empty list of values$"),
    "range empty": ('[ranges]\np = []\n', r": ranges\.p = \[\], expected a non-empty list"),
    "range unknown field": ('[ranges]\npp = [1.0]\n', r": 'pp' is not a Scenario field"),
    "base unknown": ('base = "fig9"\n', r": base = 'fig9', expected one of \['fig1', "),
    "base int": ('{"base": 3}', r": base = 3, expected one of \['fig1', "),
    "controller int": ('{"controller": 5}', r": controller = 5, expected a controller's name"),
    "controller unknown": ('controller = "zzz"\n', r": controller = 'zzz', expected one of "),
    "solver unknown": ('solver = "fast"\n', r": solver = 'fast', expected one of "),
    "a str": ('"hello"', r" holds 'hello', expected a table of keys \(TOML\) or an object "
                         r"\(JSON\) with keys among \['base', "),
    "a list": ('[1, 2]', r" holds \[1, 2\], expected a table of keys"),
    "unknown key": ('nn = 3\n', r": unknown key\(s\) \['nn'\]; the keys are \['base', "),
    "not TOML": ('n = = 3\n', r": TOMLDecodeError: "),
    "not JSON": ('{"n": }', r": JSONDecodeError: "),
}


@pytest.mark.parametrize("kind", BAD_SWEEP_FILES)
def test_every_bad_sweep_file_gets_one_line_naming_the_key_and_the_value(tmp_path, kind):
    from safecbf import SafeCBFError
    from safecbf.__main__ import read_sweep_file

    text, match = BAD_SWEEP_FILES[kind]
    path = tmp_path / ("s.toml" if text.endswith("\n") else "s.json")
    path.write_text(text)
    with pytest.raises(ScenarioError, match="^sweep file " + re.escape(str(path)) + match) as e:
        read_sweep_file(path)
    assert isinstance(e.value, SafeCBFError) and isinstance(e.value, ValueError)
    assert "\n" not in str(e.value)


def test_a_bad_sweep_file_is_one_line_on_the_command_line_before_anything_runs(tmp_path,
                                                                               capsys):
    from safecbf.__main__ import main

    spec = tmp_path / "s.toml"
    spec.write_text('n = 1000000000000\nseed = 1\n[ranges]\np = [2.0, 3.0]\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: sweep file {spec}: n = 1,000,000,000,000 scenarios")
    assert err.count("\n") == 1 and not (tmp_path / "t.csv").exists()


# --------------------------------------------------------------------------- destinations
def _spec(tmp_path):
    spec = tmp_path / "sweep.toml"
    spec.write_text('base = "fig3"\nn = 2\nseed = 2\nworkers = 1\n[overrides]\nT = 0.2\n'
                    '[ranges]\np = [2.5, 4.0]\n')
    return spec


def test_cli_sweep_never_replaces_a_users_file_and_checks_the_place_first(tmp_path, capsys,
                                                                          monkeypatch):
    """A table is written over only a table safecbf wrote; a user's CSV, a folder, a path under
    a file or a read-only folder is refused before any scenario runs, and nothing is touched."""
    import os

    import safecbf.run.sweeps as sweeps_module
    from safecbf.__main__ import main

    ran = []
    real = sweeps_module.sweep
    monkeypatch.setattr(sweeps_module, "sweep", lambda *a, **k: ran.append(1) or real(*a, **k))
    spec = _spec(tmp_path)
    mine = tmp_path / "grades.csv"
    mine.write_text("student,grade\nada,20\n")
    under_file = tmp_path / "grades.csv" / "t.csv"
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    (tmp_path / "folder.csv").mkdir()
    cases = [(mine, "exists and is not a sweep table safecbf wrote; nothing was touched"),
             (tmp_path / "folder.csv", "is a directory"),
             (under_file, "is a file, not a folder")]
    if os.geteuid() != 0:  # root writes anywhere
        cases.append((locked / "t.csv", "cannot write in"))
    for out, message in cases:
        assert main(["sweep", str(spec), "--out", str(out)]) == 2, out
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert ran == [] and mine.read_text() == "student,grade\nada,20\n"
    # a table safecbf wrote is replaced; --force replaces the user's file when asked
    ours = tmp_path / "new" / "sweep.csv"  # its folder is made
    assert main(["sweep", str(spec), "--out", str(ours)]) == 0
    assert main(["sweep", str(spec), "--out", str(ours)]) == 0
    assert main(["sweep", str(spec), "--out", str(mine), "--force"]) == 0
    assert "max_position_excess" in mine.read_text().splitlines()[0]


def test_a_destination_without_room_is_refused_before_anything_runs(tmp_path, capsys,
                                                                   monkeypatch):
    """A full filesystem (free space reported as 300 bytes): the sweep, the simulation and the
    save are each refused at once, with the estimate and the space free, and nothing runs."""
    import shutil
    from collections import namedtuple

    import safecbf.run.driver as driver
    import safecbf.run.sweeps as sweeps_module
    from safecbf import SafeCBFError
    from safecbf.__main__ import main

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 300, 300))
    ran = []
    monkeypatch.setattr(sweeps_module, "sweep", lambda *a, **k: ran.append("sweep"))
    monkeypatch.setattr(driver, "simulate", lambda *a, **k: ran.append("simulate"))
    spec = _spec(tmp_path)  # two scenarios: 1 kB of table
    assert main(["sweep", str(spec), "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err
    assert "the sweep table needs about 1 kB" in err and "has 300 B free" in err, err
    assert err.count("\n") == 1
    assert main(["simulate", "fig3", "--out", str(tmp_path / "r.npz")]) == 2
    err = capsys.readouterr().err  # fig3's states: 5 agents x 50 000 steps (8.5 MB saved)
    assert re.search(r"the result needs about 1\d\.\d MB", err) and err.count("\n") == 1, err
    assert ran == [] and not list(tmp_path.glob("*.csv")) and not list(tmp_path.glob("*.npz"))
    monkeypatch.undo()  # the real simulate and disk, for a result to save
    result = simulate(paper("fig3").replace(T=0.1), "qp2")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 300, 300))
    with pytest.raises(SafeCBFError, match=r"path .*r\.npz: the result needs about .* kB "
                                           r"and .* has 300 B free; nothing was written"):
        result.save(tmp_path / "r.npz")
    assert not list(tmp_path.glob("*r.npz*"))


def test_interrupted_rows_never_go_over_a_users_file_and_a_failed_write_is_rescued(
        tmp_path, monkeypatch, capsys):
    import pandas as pd

    import safecbf.__main__ as cli

    out = tmp_path / "t.csv"
    users = tmp_path / "t.partial.csv"
    users.write_text("my,own\n1,2\n")
    assert cli._partial_path(str(out)) == str(tmp_path / "t.partial-1.csv")
    table = pd.DataFrame({"max_position_excess": [0.0], "error": [None]})
    cli._write_table(table, str(tmp_path / "t.partial-1.csv"), complete=False)
    assert cli._partial_path(str(out)) == str(tmp_path / "t.partial-1.csv")  # ours: replaced
    assert users.read_text() == "my,own\n1,2\n"
    # the rescue goes where it can be written, with a fresh name
    monkeypatch.chdir(tmp_path)
    (tmp_path / "t.unsaved.csv").write_text("older rescue")
    from safecbf.files import rescue_path
    assert rescue_path("t.unsaved.csv") == tmp_path / "t.unsaved-1.csv"
