"""Benchmark: ``python -m safecbf.bench`` (``make bench``).

Prints, row by row as each is measured:

1. the paper run (fig3, QP2, 5 agents x 50 000 steps) and rings of N = 10^3, 10^4, 10^5
   agents (:func:`safecbf.model.scenarios.ring`; 10^5 with ``record="summary"``): nanoseconds per
   agent-step, bytes recorded per agent-step, a cold run (a new process that imports safecbf
   and runs once, the compiled code loaded from the disk cache; for the paper run the median
   of :data:`COLD_REPEATS` such processes) and the warm run, and the process's peak memory;
   and what a classroom's first cell waits on an empty cache (:func:`empty_cache_first_run`:
   import, compile and run in a new process; with ``--long`` also ``python -m safecbf warm``);
2. the floor (:func:`mathematics_floor`), one thread, for the paper run and the ring of
   10^4 (or the largest smaller size given): the run with states and with the summary
   against the mathematics alone (the run's own compiled loops of QPs and plant update,
   without metrics, records or infeasibility policy), so that a target can be read against
   what the mathematics costs on this machine;
3. the per-QP peers: the exact solver's time per agent-step against cvxpy + Clarabel (the
   reference of :class:`~safecbf.control.clarabel.ClarabelQP`) and against Clarabel called
   directly with one solver reused for every QP (only its data updated); and the plane's
   QP (:func:`active_set_per_solve`: m = 2, 4 rows, the compiled dual active set), wall and
   CPU time per solve;
4. :func:`safecbf.sweep` of paper-size scenarios with one worker and with every core (new
   workers, and the same workers kept for later sweeps; medians of alternated sweeps);
5. threads under load (:func:`threads_under_load`): a ring of 10^4 agents on one thread, on
   two threads and with the threads chosen automatically (which fall back to one thread
   where two do not pay), with the machine as it is and with a busy process per core
   started by the bench;
6. the plane (:func:`plane_runs`): the antipodal swap of 64 agents and the obstacle field of
   32 at dt = 10 ms (and 1 ms with ``--long``), with their collisions, closest distances and
   infeasible agent-steps measured between samples, and Fig. 3 as a team in R^1 through the
   plane's run against the line's run; (:func:`gap_runs`) the corridor with a narrow
   gap, 16 agents, in the same format; then (:func:`plane_scaling`) the random team of
   N = 10^2, 10^3, 10^4 agents in R^2 against the line's ring of N, ns per agent-step wall
   and CPU with a new process's peak memory, and Fig. 3's size as a team in R^2 (and R^1)
   against the line's run (``--plane``: these rows alone);
7. a machine reference, a fixed compiled loop's time per element, at the start and at the
   end, and in each run's process just before its warm runs: the column ``x ref`` is the
   run's time over it, comparable between days and between minutes of a shared machine;
8. the centralized comparison (:func:`centralized_plane`): one cvxpy + Clarabel QP over the
   whole swap of N = 10, 30, 100 agents against the distributed step at the same states,
   build and solve times and the steps each finds feasible.

Nothing is asserted: the speed goals are read off this output, not enforced by flaky tests.
The machine's load is printed first; other processes on a shared machine change every number.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

from .control.rows import row_names
from .errors import SafeCBFError, ScenarioError
from .model.disturbances import CONSTANT, plant
from .model.scenario import check_memory
from .model.scenarios import BYTES_PER_AGENT
from .run.result import recording_bytes
from .run.result_file import versions

#: Ring sizes, and the steps and record mode of each run.
SIZES = (1000, 10_000, 100_000)
RUNS = {1000: (1000, "states"), 10_000: (1000, "states"), 100_000: (1000, "summary")}
#: With ``--long``: the issue's full targets.
LONG_RUNS = {1000: (1000, "states"), 10_000: (1000, "states"), 100_000: (10_000, "summary")}

#: Sweeps with one worker and with the kept workers, each timed this many times (alternated):
#: their speed-up measured 1.5x in one run of the bench and 2.3x in another the same day.
SWEEP_REPEATS = 3

#: New processes timed for the paper run's cold start (the median is printed): one process
#: measured 1.46 s and the next 1.66 s on this kind of machine.
COLD_REPEATS = 5

#: Rounds of :func:`mathematics_floor` (each times the floor, the run with states and with
#: the summary, in turn, so that a slow minute slows all three).
FLOOR_REPEATS = 5
#: Its runs: fig3's whole run, and a ring of 10^4 agents, as in the rows above (with
#: ``--sizes`` and no 10^4 among them: the largest size below it).
FLOOR_RUNS = ((5, 50_000), (10_000, 1000))

#: :func:`threads_under_load`: the ring, its steps, and the rounds of alternated runs.
THREADS_RUN = (10_000, 400)
THREADS_REPEATS = 3

#: :func:`plane_runs`: the plane's scenarios and their sampling periods (``--long`` adds 1 ms),
#: and the steps of Fig. 3 run as a team in R^1 beside the line's run.
PLANE_DTS, PLANE_LONG_DTS, PLANE_LINE_STEPS = (1e-2,), (1e-2, 1e-3), 5000

#: :func:`plane_scaling`: the random team's sizes and steps (m = 2, dt = 10 ms: its whole
#: 10 s, where the agents cross paths; the first steps, from rest, cost less), and the
#: rounds of alternated plane and line runs; fig3's size in R^2 (5 agents, its 50 000 steps).
PLANE_SIZES = ((100, 1000), (1000, 1000), (10_000, 1000))
PLANE_ROUNDS, PLANE_FIG3_STEPS = 2, 50_000

_PLANE_CHILD = r"""
import json, resource, sys
from safecbf.model.plane_scenarios import random_team
from safecbf.run.plane import simulate_plane
for n in map(int, sys.argv[2:]):  # ascending: the peak so far is this size's
    simulate_plane(random_team(n), "qp2", steps=int(sys.argv[1]), record="summary")
    print(json.dumps({"n": n, "peak_mb":
                      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}), flush=True)
"""

#: Runs of at most this many agent-steps time their warm run three times (the median): one
#: run of a few seconds on this kind of shared machine can take twice as long as the next.
WARM_REPEAT_AGENT_STEPS = 10**7

_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
import safecbf
from safecbf import simulate
from safecbf.scenarios import paper, ring
n, steps, record = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
sc = paper("fig3") if n == 5 else ring(n, T=steps * 1e-3)
imported = time.perf_counter() - t0
res = simulate(sc, "qp2", record=record, steps=steps)
cold = time.perf_counter() - t0
if sys.argv[4] == "0":  # the cold run alone
    print(json.dumps({"import_s": imported, "cold_s": cold}))
    raise SystemExit
from safecbf.bench import timed_runs  # after the cold run, which it must not slow
last = [res]  # the previous result and the one being computed, no more
del res
warm, reference = timed_runs(
    lambda: last.__setitem__(0, simulate(sc, "qp2", record=record, steps=steps)),
    int(sys.argv[4]))
res = last[0]
stored = sum(res.stored(k).nbytes for k in res._ARRAYS
             if res.stored(k) is not None and k not in ("p", "v", "q", "gamma"))
print(json.dumps({"import_s": imported, "cold_s": cold, "warm_s": warm, "reference_ns": reference,
                  "kernel_s": res.metadata["wall_time_s"], "threads": res.metadata["threads"],
                  "stored_bytes": stored,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def check_sizes(sizes, controller: str = "qp2") -> list[int]:
    """Check every size before anything is measured.

    Parameters
    ----------
    sizes : sequence of int
        Numbers of agents.
    controller : str
        Controller to time (its number of rows enters the memory estimate).

    Returns
    -------
    list of int

    Raises
    ------
    ScenarioError
        If a size is not a whole number >= 1, or its runs would not fit in memory.
    """
    from .model.scenarios import _agent_count

    out = []
    n_rows = len(row_names(controller))
    for n in sizes:
        n = _agent_count(n)
        steps, record = RUNS.get(n, (1000, "states"))
        check_memory(BYTES_PER_AGENT * n + recording_bytes(n, steps, n_rows, record),
                     f"the benchmark at N = {n} agents ({steps} steps)",
                     "expected a smaller --sizes", "n")
        out.append(n)
    return out


def measure_run(n: int, steps: int, record: str) -> dict:
    """Run fig3 (``n = 5``) or a ring of ``n`` agents in a new process, cold then warm.

    Parameters
    ----------
    n, steps : int
        Agents and steps.
    record : str
        Record mode.

    Returns
    -------
    dict
        ``import_s``, ``cold_s`` (import and first run), ``warm_s`` (the median of three
        further runs, one above :data:`WARM_REPEAT_AGENT_STEPS` agent-steps),
        ``kernel_s`` (the compiled loop alone), ``threads``, ``stored_bytes``, ``peak_mb``,
        ``ns_per_agent_step``, ``bytes_per_agent_step`` and ``reference_ns`` (of
        :func:`timed_runs`, in that process).
    """
    repeats = 3 if n * steps <= WARM_REPEAT_AGENT_STEPS else 1
    out = subprocess.run([sys.executable, "-c", _CHILD, str(n), str(steps), record,
                          str(repeats)], capture_output=True, text=True, check=True).stdout
    row = json.loads(out.strip().splitlines()[-1])
    row.update(n=n, steps=steps, record=record,
               ns_per_agent_step=row["warm_s"] / (n * steps) * 1e9,
               bytes_per_agent_step=row["stored_bytes"] / (n * steps))
    return row


def paper_cold(repeats: int = COLD_REPEATS) -> dict:
    """Import safecbf and run fig3 once, in each of ``repeats`` new processes.

    Parameters
    ----------
    repeats : int
        New processes.

    Returns
    -------
    dict
        ``cold_s`` and ``import_s``: the lists of each process's times (import and first
        run; import alone).
    """
    times = {"cold_s": [], "import_s": []}
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", _CHILD, "5", "50000", "states", "0"],
                             capture_output=True, text=True, check=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        for key in times:
            times[key].append(row[key])
    return times


def empty_cache_first_run(warm_all: bool = False) -> dict:
    """Time what a classroom's first cell waits: fig3 in a new process on an empty cache.

    Parameters
    ----------
    warm_all : bool
        Also time ``python -m safecbf warm`` (every controller) on another empty cache.

    Returns
    -------
    dict
        ``first_s`` (import, compile of QP2's run, the run) and, with ``warm_all``,
        ``warm_all_s``; each in a new process whose ``SAFECBF_CACHE_DIR`` is a new directory.
    """
    import tempfile

    out = {}
    with tempfile.TemporaryDirectory(prefix="safecbf-bench-cache-") as d:
        env = dict(os.environ, SAFECBF_CACHE_DIR=str(Path(d) / "first"))
        row = subprocess.run([sys.executable, "-c", _CHILD, "5", "50000", "states", "0"],
                             capture_output=True, text=True, check=True, env=env).stdout
        out["first_s"] = json.loads(row.strip().splitlines()[-1])["cold_s"]
        if warm_all:
            env["SAFECBF_CACHE_DIR"] = str(Path(d) / "warm")
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "safecbf", "warm"], capture_output=True,
                           check=True, env=env)
            out["warm_all_s"] = time.perf_counter() - start
    return out


def paper_warm(repeats: int = 5) -> tuple[float, float]:
    """Median wall time of the full fig3 QP2 run in this process (after one run to load).

    Parameters
    ----------
    repeats : int
        Timed runs.

    Returns
    -------
    seconds, reference_ns : float
        As :func:`timed_runs`.
    """
    from .model.scenarios import paper
    from .run.driver import simulate

    sc = paper("fig3")
    simulate(sc, "qp2")
    return timed_runs(lambda: simulate(sc, "qp2"), repeats)


def timed_runs(run, repeats: int) -> tuple[float, float]:
    """Time ``run()`` ``repeats`` times, each just after one timing of the machine reference.

    Parameters
    ----------
    run : callable
        What to time.
    repeats : int
        Timed calls.

    Returns
    -------
    seconds, reference_ns : float
        The median wall time of ``run``, and the median of :func:`machine_reference`
        (``best_of=1``) measured just before each call: the same minutes of the machine.
    """
    walls, references = [], []
    for _ in range(repeats):
        references.append(machine_reference(best_of=1))
        start = time.perf_counter()
        run()
        walls.append(time.perf_counter() - start)
    return float(np.median(walls)), float(np.median(references))


def qp_peers(n_qps: int = 300) -> dict:
    """Median time per agent-QP of cvxpy + Clarabel and of Clarabel with a reused solver.

    The QPs are those of the first steps of fig3 (QP2), taken from a recorded run.

    Parameters
    ----------
    n_qps : int
        QPs solved by each.

    Returns
    -------
    dict
        ``cvxpy_clarabel_s``, ``clarabel_direct_s``.
    """
    import clarabel
    import scipy.sparse as sp

    from .control.clarabel import ClarabelQP
    from .control.step import CLARABEL_TOLERANCES, StepController
    from .model.scenarios import paper
    from .run.driver import simulate

    sc = paper("fig3").replace(T=2.0)
    res = simulate(sc, "qp2")
    ctrl = StepController(sc, "qp2")
    qps = []
    for k in range(0, res.w.shape[0], max(1, res.w.shape[0] * 5 // n_qps)):
        qp, _, _ = ctrl.qp_data(res.x1[k], res.x2[k], res.leader[k], 0.0)
        qps.extend((qp, i) for i in range(sc.n_agents))
    qps = qps[:n_qps]
    ref = ClarabelQP("qp2", sc.slack_weight, CLARABEL_TOLERANCES)
    cvx = [ref.solve_agent(qp, i)[4] for qp, i in qps]

    settings = clarabel.DefaultSettings()
    settings.verbose, settings.presolve_enable = False, False
    for key, value in CLARABEL_TOLERANCES.items():
        setattr(settings, key, value)
    n_rows = qps[0][0].a.shape[0]

    def data(qp, i):  # z = (w, delta); A z + s = b, s >= 0
        a = np.vstack([[qp.clf_a[i], -1.0], np.column_stack([-qp.a[:, i], np.zeros(n_rows)])])
        return a, np.concatenate([[-qp.clf_b[i]], qp.b[:, i]])

    P = sp.csc_matrix(np.diag([2.0, 2.0 * sc.slack_weight]))
    dense0, b0 = data(*qps[0])
    A0 = sp.csc_matrix(np.ones_like(dense0))  # every entry stored: one sparsity pattern
    A0.data[:] = dense0.ravel(order="F")
    solver = clarabel.DefaultSolver(P, np.zeros(2), A0, b0,
                                    [clarabel.NonnegativeConeT(n_rows + 1)], settings)
    direct = []
    for qp, i in qps:
        dense, b = data(qp, i)
        A0.data[:] = dense.ravel(order="F")
        start = time.perf_counter()
        solver.update(A=A0, b=b)
        solver.solve()
        direct.append(time.perf_counter() - start)
    return {"cvxpy_clarabel_s": float(np.median(cvx)),
            "clarabel_direct_s": float(np.median(direct))}


#: :func:`active_set_per_solve`: random QPs per timing, and timings (the median is printed).
ACTIVE_SET_QPS, ACTIVE_SET_REPEATS = 100_000, 5


def active_set_per_solve(m: int = 2, n_rows: int = 4, n: int = ACTIVE_SET_QPS,
                         repeats: int = ACTIVE_SET_REPEATS, seed: int = 0) -> dict:
    """Nanoseconds per agent-QP of the compiled active-set solver, wall and CPU time.

    The QPs (:mod:`safecbf.control.active_set`) are random, as in its tests: half with rows
    around a point (feasible, about a third of the rows tight there), half with random
    constants (some empty). One call of the compiled loop
    :func:`~safecbf.control.active_set.solve_batch_into` solves them all, one thread; the
    first call (compiling or loading the cache) is not timed.

    Parameters
    ----------
    m, n_rows : int
        Axes and rows of each QP.
    n : int
        QPs per timing.
    repeats : int
        Timings.
    seed : int

    Returns
    -------
    dict
        ``m``, ``rows``, ``n``, ``repeats``, ``wall_ns`` and ``cpu_ns`` (medians per QP; CPU
        time of this process, :func:`time.process_time`), ``reference_ns`` (the median of
        :func:`machine_reference` just before each timing, as :func:`timed_runs`) and
        ``infeasible`` (the fraction of QPs found empty).
    """
    from .control.active_set import solve_batch_into

    rng = np.random.default_rng(seed)
    clf_a, clf_b = rng.normal(size=(n, m)), 3.0 * rng.normal(size=n)
    a = rng.normal(size=(n, n_rows, m))
    slack = np.where(rng.random((n, n_rows)) < 0.3, 0.0, rng.exponential(1.0, (n, n_rows)))
    b = slack - np.einsum("nrm,nm->nr", a, 2.0 * rng.normal(size=(n, m)))
    b[n // 2:] = 2.0 * rng.normal(size=(n - n // 2, n_rows))
    out = (np.zeros((n, m)), np.zeros(n), np.zeros(n, dtype=np.int8), np.zeros((n, n_rows)),
           np.zeros(n))
    solve_batch_into(clf_a, clf_b, a, b, 1.0, *out)  # compiles, or loads the cache
    walls, cpus, references = [], [], []
    for _ in range(repeats):  # each just after one timing of the machine reference
        references.append(machine_reference(best_of=1))
        wall, cpu = time.perf_counter(), time.process_time()
        solve_batch_into(clf_a, clf_b, a, b, 1.0, *out)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {"m": m, "rows": n_rows, "n": n, "repeats": repeats,
            "wall_ns": float(np.median(walls)) / n * 1e9,
            "cpu_ns": float(np.median(cpus)) / n * 1e9,
            "reference_ns": float(np.median(references)),
            "infeasible": float(np.mean(out[2] == 1))}


def sweep_speedup(n_scenarios: int) -> dict:
    """Wall time of :func:`safecbf.sweep` of paper-size scenarios, one worker and all cores.

    The local workers start once (each spawned process imports safecbf and loads the
    compiled code from the disk cache, a second or two) and are kept for later sweeps
    (:func:`safecbf.run.sweeps.close_workers`). So the start-up is timed on its own: a sweep of
    two scenarios with new workers less the same sweep with the workers it started. A first
    sweep of ``n`` scenarios (``cold``) costs the start-up and the sweep with kept workers
    (``warm``: every later sweep in the process, as the robustness study's second and third),
    and the projection to 1000 scenarios is start-up + 1000 x the warm time per scenario,
    rather than a short sweep scaled up. Each round measures the start-up, the sweep with
    one worker and the sweep with the kept workers; the medians of :data:`SWEEP_REPEATS`
    rounds are taken (a single first sweep of 200 scenarios read 4.6 s more than the kept
    workers' where the start-up alone measured 1.7-2.1 s).

    Parameters
    ----------
    n_scenarios : int
        Scenarios (random draws of fig3's position bound, T = 50 s, dt = 1e-3).

    Returns
    -------
    dict
        ``n``, ``workers``, ``one_s``, ``warm_s`` (medians, measured on ``n``), ``startup_s``
        (median), ``cold_s`` (``startup_s + warm_s``), and ``one_1000_s``, ``cold_1000_s``,
        ``warm_1000_s`` with the speed-ups ``speedup_cold_1000``, ``speedup_warm_1000``
        (projected to 1000 scenarios).
    """
    from .model.scenarios import paper, vary
    from .run.sweeps import close_workers, sweep

    scenarios = vary(paper("fig3"), n=n_scenarios, seed=0, p=(2.5, 5.0))
    workers = os.cpu_count() or 1
    sweep(scenarios[:2], workers=1)  # load the compiled code in this process
    close_workers()

    def timed(k: int, some=scenarios) -> float:
        start = time.perf_counter()
        sweep(some, workers=k)
        return time.perf_counter() - start

    ones, warms, startups = [], [], []
    for _ in range(SWEEP_REPEATS):  # alternated, so that a slow minute slows all three
        if workers > 1:
            close_workers()
            new = timed(workers, scenarios[:2])  # new workers
            startups.append(max(new - timed(workers, scenarios[:2]), 0.0))
        ones.append(timed(1))
        warms.append(timed(workers))  # the kept workers
    close_workers()
    one, warm = float(np.median(ones)), float(np.median(warms))
    startup = float(np.median(startups)) if startups else 0.0
    scale = 1000 / n_scenarios
    out = {"n": n_scenarios, "workers": workers, "one_s": one, "cold_s": startup + warm,
           "warm_s": warm, "startup_s": startup, "one_1000_s": one * scale,
           "cold_1000_s": startup + warm * scale, "warm_1000_s": warm * scale}
    out["speedup_cold_1000"] = out["one_1000_s"] / out["cold_1000_s"]
    out["speedup_warm_1000"] = out["one_1000_s"] / out["warm_1000_s"]
    return out


def mathematics_floor(scenario, steps: int, repeats: int = FLOOR_REPEATS,
                      controller: str = "qp2") -> dict:
    """One thread: the run against the mathematics it must compute, alternated in this process.

    The run is :func:`safecbf.simulate` with ``threads=1``, ``record="states"`` and
    ``"summary"``, timed by its time loop (``metadata["wall_time_s"]``); the floor is
    ``mathematics_only`` of the controller's kernel module (:mod:`safecbf.run.compiled`): the
    run's own loops of consensus errors, QPs and plant update, compiled as the one-thread
    run is, without metrics, records, statuses or the infeasibility policy. What the run
    takes beyond the floor is what those cost; a speed target below the floor needs the
    mathematics itself to run faster, not less bookkeeping around it.

    Parameters
    ----------
    scenario : Scenario
    steps : int
        Steps of each run.
    repeats : int
        Rounds of the three timings (the medians are returned).
    controller : str

    Returns
    -------
    dict
        ``n``, ``steps``, and nanoseconds per agent-step: ``states_ns``, ``summary_ns``,
        ``floor_ns``; ``same_states``: whether the floor ended in the run's final state
        (bit for bit; expected where every agent-step is feasible), and
        ``feasible_agent_steps``: the floor's agent-steps whose interval looked non-empty.

    Raises
    ------
    ScenarioError
        If the scenario's drift is not constant (a disturbance; the floor applies the
        constant drift of the model, or none for a true mass, only).
    """
    from .run.compiled import CSR, kernel_constants, run_kernels
    from .run.driver import leader_samples, simulate

    sc = scenario
    pl = plant(sc)
    if pl.kind != CONSTANT:
        raise ScenarioError(f"the floor runs without a disturbance; scenario {sc.name!r} has "
                            f"{sc.disturbance!r}", parameter="scenario")
    mod = run_kernels(controller)
    const = kernel_constants(sc)
    _, lead_pos, _, used_vel = leader_samples(sc, steps)
    csr = CSR(*const["csr"])
    drift = np.array(pl.params[0], dtype=float)  # the constant drift, as the run's
    x0, v0 = np.array(sc.x1_0, dtype=float), np.array(sc.x2_0, dtype=float)

    def floor() -> tuple[float, np.ndarray, np.ndarray, int]:
        xa, xb = x0.copy(), v0.copy()
        start = time.perf_counter()
        feasible = mod.mathematics_only(0, steps, xa, xb, lead_pos, used_vel, csr,
                                        const["a0"], const["per_agent"], const["scalars"],
                                        pl.gain, drift, sc.dt, 0.5 * sc.dt * sc.dt)
        return time.perf_counter() - start, xa, xb, feasible

    def run(record: str):
        return simulate(sc, controller, record=record, steps=steps, threads=1)

    last = run("states")
    _, xa, xb, feasible = floor()  # compiles (or loads) before anything is timed
    same = bool(np.array_equal(xa, last.x1[-1]) and np.array_equal(xb, last.x2[-1]))
    del last
    times: dict[str, list] = {"states_ns": [], "summary_ns": [], "floor_ns": []}
    for _ in range(repeats):
        times["floor_ns"].append(floor()[0])
        for record in ("states", "summary"):
            times[f"{record}_ns"].append(run(record).metadata["wall_time_s"])
    per = 1e9 / (sc.n_agents * steps)
    out = {k: float(np.median(v)) * per for k, v in times.items()}
    out.update(n=sc.n_agents, steps=steps, same_states=same, feasible_agent_steps=int(feasible))
    return out


def threads_under_load(n: int = THREADS_RUN[0], steps: int = THREADS_RUN[1],
                       repeats: int = THREADS_REPEATS) -> list[dict]:
    """Time a ring on one thread, on every core and with the automatic choice, idle and busy.

    ``threads=1``, ``threads=<cores>`` and ``threads=None`` (the default, which times both
    versions as it goes and keeps the faster) are alternated in this process, ``repeats``
    rounds; then again with one busy process per core started here (a loop that never
    sleeps), as a browser or another job would load a student's machine. Returns one dict
    per load: the medians of wall and CPU ns per agent-step of each, and the share of the
    automatic run's steps that ran on threads.
    """
    from .model.scenarios import ring
    from .run.driver import simulate

    cores = os.cpu_count() or 1
    sc = ring(n, T=steps * 1e-3)
    choices = {"1 thread": 1, f"{cores} threads": cores, "automatic": None}

    def timed(threads):
        w0, c0 = time.perf_counter(), time.process_time()
        res = simulate(sc, "qp2", record="summary", threads=threads)
        scale = 1e9 / (n * steps)
        return ((time.perf_counter() - w0) * scale, (time.process_time() - c0) * scale,
                res.metadata.get("threaded_steps", 0) / steps)

    for threads in choices.values():  # compile or load every version first
        timed(threads)
    rows = []
    for load in ("as it is", f"{cores} busy processes"):
        busy = []
        if load != "as it is":
            busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                    for _ in range(cores)]
            time.sleep(0.5)
        try:
            times = {k: [] for k in choices}
            for _ in range(repeats):
                for name, threads in choices.items():
                    times[name].append(timed(threads))
        finally:
            for proc in busy:
                proc.kill()
                proc.wait()
        rows.append({"load": load, "machine_load": _load(), **{
            name: {"wall_ns": statistics.median(t[0] for t in v),
                   "cpu_ns": statistics.median(t[1] for t in v),
                   "threaded_share": statistics.median(t[2] for t in v)}
            for name, v in times.items()}})
    return rows


def plane_runs(dts=PLANE_DTS, line_steps: int = PLANE_LINE_STEPS) -> list[dict]:
    """Time the plane's scenarios and Fig. 3 through the plane's run against the line's.

    Each scenario of :mod:`safecbf.model.plane_scenarios` (swap of 64, field of 32) runs once
    per sampling period in ``dts`` (after a short run that compiles or loads the step), with
    QP2 and the default policy; Fig. 3's first ``line_steps`` steps run through
    :func:`~safecbf.run.plane.simulate_plane` as a team in R^1 and through
    :func:`~safecbf.run.driver.simulate`, alternated three times (medians). Returns one dict
    per row: wall and CPU seconds, ns per agent-step, and the run's safety numbers.
    """
    from .model.plane import PlaneScenario
    from .model.plane_scenarios import antipodal_swap, obstacle_field
    from .model.scenarios import paper
    from .run.driver import simulate
    from .run.plane import simulate_plane

    rows = []
    for name, make in (("swap 64", lambda dt: antipodal_swap(64, dt=dt)),
                       ("field 32", lambda dt: obstacle_field(32, dt=dt))):
        for dt in dts:
            sc = make(dt)
            simulate_plane(sc, "qp2", steps=3)  # compile or load before timing
            w0, c0 = time.perf_counter(), time.process_time()
            res = simulate_plane(sc, "qp2", record="summary")
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            rows.append(_plane_run_row(f"{name} dt={dt:g}", res, wall, cpu))
    fig3 = paper("fig3")
    team = PlaneScenario.from_line(fig3)
    simulate_plane(team, "qp2", steps=3)
    timings = {"plane": [], "line": []}
    for _ in range(3):
        for kind in timings:
            w0, c0 = time.perf_counter(), time.process_time()
            if kind == "plane":
                simulate_plane(team, "qp2", steps=line_steps, record="summary")
            else:
                simulate(fig3, "qp2", steps=line_steps, record="summary", threads=1)
            timings[kind].append((time.perf_counter() - w0, time.process_time() - c0))
    agent_steps = line_steps * fig3.n_agents
    for kind, v in timings.items():
        rows.append({"run": f"fig3 in R^1, {kind}'s run", "agent_steps": agent_steps,
                     "ns_per_agent_step": statistics.median(t[0] for t in v) / agent_steps * 1e9,
                     "cpu_ns_per_agent_step": statistics.median(t[1] for t in v)
                     / agent_steps * 1e9, "load": _load()})
    return rows


def fig3_in_the_plane(m: int = 2):
    """Return Fig. 3's team in R^m: the paper's start and leader on every axis, no rows.

    Parameters
    ----------
    m : int
        Axes (1: :meth:`~safecbf.model.plane.PlaneScenario.from_line` itself).

    Returns
    -------
    PlaneScenario
    """
    from .model.plane import AxisLeader, PlaneScenario
    from .model.scenarios import paper

    fig3 = paper("fig3")
    if m == 1:
        return PlaneScenario.from_line(fig3)
    x1, x2 = np.asarray(fig3.x1_0), np.asarray(fig3.x2_0)
    return PlaneScenario.from_line(fig3, x1_0=np.repeat(x1[:, None], m, axis=1),
                                   x2_0=np.repeat(x2[:, None], m, axis=1),
                                   leader=AxisLeader(fig3.leader, axes=m),
                                   name=f"fig3 in R^{m}")


def _timed(run) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - w0, time.process_time() - c0


def plane_scaling(sizes=PLANE_SIZES, rounds: int = PLANE_ROUNDS,
                  fig3_steps: int = PLANE_FIG3_STEPS) -> list[dict]:
    """Time the plane's run in R^2 against the line's at the same sizes, and its peak memory.

    For each ``(N, steps)`` of ``sizes``: the random team of N agents
    (:func:`~safecbf.model.plane_scenarios.random_team`, QP2, the default policy, summary)
    and the line's ring of N agents (:func:`~safecbf.model.scenarios.ring`, QP2, one thread,
    summary), ``steps`` steps each, alternated ``rounds`` times in this process after a
    short run of each that compiles or loads it (medians); the peak resident memory of a new
    process running the random teams in ascending order (``ru_maxrss``, so each size's is
    the peak up to it, import and compiled code included). Then Fig. 3's size (5 agents,
    ``fig3_steps`` steps) as a team in R^2 and in R^1 through the plane's run, against the
    line's run, alternated the same way.

    Returns
    -------
    list of dict
        One per row: ``run``, ``agent_steps``, ``wall_ns`` and ``cpu_ns`` per agent-step
        (medians), ``line_wall_ns`` and ``line_cpu_ns`` of the line's run beside it,
        ``peak_mb`` where measured, the plane run's ``rows`` (mean distance rows),
        ``infeasible`` agent-steps and ``collisions``, and the ``load`` when measured.
    """
    from .model.plane_scenarios import random_team
    from .model.scenarios import paper, ring
    from .run.driver import simulate
    from .run.plane import simulate_plane

    peaks = {}
    child = subprocess.run([sys.executable, "-c", _PLANE_CHILD, "20",
                            *(str(n) for n, _ in sizes)], capture_output=True, text=True,
                           check=True).stdout
    for line in child.strip().splitlines():
        row = json.loads(line)
        peaks[row["n"]] = row["peak_mb"]
    rows = []
    for n, steps in sizes:
        team, chain = random_team(n), ring(n, T=steps * 1e-3)
        simulate_plane(team, "qp2", steps=2, record="summary")
        simulate(chain, "qp2", steps=2, record="summary", threads=1)
        times, last = {"plane": [], "line": []}, {}

        def plane_run(team=team, steps=steps, last=last):
            last["plane"] = simulate_plane(team, "qp2", steps=steps, record="summary")

        def line_run(chain=chain, steps=steps):
            simulate(chain, "qp2", steps=steps, record="summary", threads=1)

        for _ in range(rounds):
            times["plane"].append(_timed(plane_run))
            times["line"].append(_timed(line_run))
        s = last["plane"].summary()
        rows.append(_scaling_row(f"random team {n} x {steps}", n * steps, times,
                                 peak_mb=peaks.get(n), rows=s["mean_distance_rows"],
                                 infeasible=s["infeasible_agent_steps"],
                                 collisions=s["collisions"]))
    fig3 = paper("fig3")
    plane2, plane1 = fig3_in_the_plane(2), fig3_in_the_plane(1)
    for sc in (plane2, plane1):
        simulate_plane(sc, "qp2", on_infeasible="midpoint", steps=2, record="summary")
    simulate(fig3, "qp2", steps=2, record="summary", threads=1)
    times = {"plane": [], "plane m=1": [], "line": []}
    for _ in range(rounds + 1):
        times["plane"].append(_timed(lambda: simulate_plane(
            plane2, "qp2", on_infeasible="midpoint", steps=fig3_steps, record="summary")))
        times["plane m=1"].append(_timed(lambda: simulate_plane(
            plane1, "qp2", on_infeasible="midpoint", steps=fig3_steps, record="summary")))
        times["line"].append(_timed(lambda: simulate(fig3, "qp2", steps=fig3_steps,
                                                     record="summary", threads=1)))
    rows.append(_scaling_row(f"fig3 size in R^2 5 x {fig3_steps}", 5 * fig3_steps, times,
                             m1=times["plane m=1"]))
    return rows


def _scaling_row(run: str, agent_steps: int, times: dict, m1=None, **extra) -> dict:
    def med(v, k):
        return statistics.median(t[k] for t in v) / agent_steps * 1e9

    row = {"run": run, "agent_steps": agent_steps, "wall_ns": med(times["plane"], 0),
           "cpu_ns": med(times["plane"], 1), "line_wall_ns": med(times["line"], 0),
           "line_cpu_ns": med(times["line"], 1), "load": _load(), **extra}
    if m1 is not None:
        row.update(m1_wall_ns=med(m1, 0), m1_cpu_ns=med(m1, 1))
    return row


@njit(cache=False)
def _reference(x, reps):
    total = 0.0
    for _ in range(reps):
        for i in range(x.shape[0]):
            xi = x[i]
            total += np.tanh(xi) + np.tanh(xi * 10.0) + 1.0 / (1.5 + xi * xi)
    return total


def machine_reference(best_of: int = 5) -> float:
    """Nanoseconds per element of a fixed compiled loop (two tanh and a division).

    Not the mathematics: a yardstick of this machine's speed right now, printed next to the
    measurements, so that runs on different days (the same virtual machine has measured
    twice as slow from one day to the next) can be compared by their ratio to it.

    Parameters
    ----------
    best_of : int
        Timings of 10^6 elements (a few tens of milliseconds each) to take the best of.

    Returns
    -------
    float
        The best of ``best_of`` timings.
    """
    x = np.linspace(-2.0, 2.0, 10_000)
    _reference(x, 1)
    best = np.inf
    for _ in range(best_of):
        start = time.perf_counter()
        _reference(x, 100)
        best = min(best, time.perf_counter() - start)
    return best / 1e6 * 1e9


def _size(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of agents") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} agents: a size must be at least 1")
    return n


def main(argv=None) -> int:
    """Print the benchmark table, each line as soon as it is measured.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments.

    Returns
    -------
    int
        Exit status: 0, 2 for an invalid size (refused before anything runs), 130 on Ctrl-C.
    """
    from .__main__ import OneLineParser

    parser = OneLineParser(prog="python -m safecbf.bench",
                           description="Time the compiled run (paper run and rings of N "
                                       "agents), its per-QP peers, and sweeps.")
    parser.add_argument("--sizes", type=_size, nargs="+", default=list(SIZES),
                        metavar="N", help=f"numbers of agents (default: {list(SIZES)})")
    parser.add_argument("--long", action="store_true",
                        help="the issue's full targets: N = 10^5 x 10^4 steps, a sweep of "
                             "1000 scenarios (several minutes)")
    parser.add_argument("--sweep-scenarios", type=int, default=None,
                        help="scenarios in the sweep measurement (default 40; 1000 with "
                             "--long)")
    parser.add_argument("--plane", action="store_true",
                        help="only the plane's rows: the swap, the field, fig3 through the "
                             "plane, the random team of 10^2..10^4 against the line (about "
                             "a minute)")
    args = parser.parse_args(argv)
    try:
        check_sizes(args.sizes)
        if args.plane:
            _print_plane_only(args)
        else:
            _print_table(args)
    except SafeCBFError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def _print_table(args) -> None:
    def out(line: str = "") -> None:
        print(line, flush=True)

    v = versions()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    out(f"safecbf benchmark  python {v['python']}  numpy {v['numpy']}  numba {v['numba']}  "
        f"{platform.machine()}  {os.cpu_count()} cores  load average {load[0]:.2f} "
        f"{load[1]:.2f} {load[2]:.2f} (other processes slow every number)")
    out(f"machine reference at the start: {machine_reference():.1f} ns per element of a fixed "
        "compiled loop (two tanh and a division; not the mathematics: compare runs on "
        "different days by their ratio to it, the column 'x ref': each row's ns per "
        "agent-step over the median reference measured in its own process just before each "
        "of its warm runs, one thread's)")
    runs = LONG_RUNS if args.long else RUNS
    head = (f"{'run':>22} | {'ns/agent-step':>13} | {'x ref':>5} | {'B/agent-step':>12} | "
            f"{'cold s':>7} | {'warm s':>7} | {'peak MB':>8} | threads | load")
    out(head)
    out("-" * len(head))
    start = time.perf_counter()
    measure_run(5, 10, "states")  # a new cache directory compiles here, once per machine
    out(f"{'(priming the cache)':>22} | first process on this machine compiles; this one took "
        f"{time.perf_counter() - start:.1f} s")
    paper = measure_run(5, 50_000, "states")
    paper["warm_s"], paper["reference_ns"] = paper_warm()
    paper["ns_per_agent_step"] = paper["warm_s"] / 250_000 * 1e9
    cold = paper_cold()
    paper["cold_s"] = statistics.median(cold["cold_s"])
    rows = [("paper fig3 5 x 50000", paper)]
    out(_line(*rows[0]))
    out(f"{'':>22}   cold: median of {len(cold['cold_s'])} new processes, "
        f"{min(cold['cold_s']):.2f}-{max(cold['cold_s']):.2f} s, of which import "
        f"{statistics.median(cold['import_s']):.2f} s" + (
            "; PYTHONDONTWRITEBYTECODE is set, so every module is compiled from source "
            "(about 0.1 s more)" if os.environ.get("PYTHONDONTWRITEBYTECODE") else ""))
    first = empty_cache_first_run(warm_all=args.long)
    out(f"{'':>22}   empty cache (a classroom's first cell): fig3 in a new process "
        f"{first['first_s']:.1f} s, QP2's run compiled" + (
            f"; 'python -m safecbf warm' of every controller {first['warm_all_s']:.0f} s"
            if "warm_all_s" in first else " ('--long' also times 'python -m safecbf warm')")
        + f"  load {_load()}")
    for n in args.sizes:
        steps, record = runs.get(n, (1000, "states"))
        row = measure_run(n, steps, record)
        rows.append((f"ring {n} x {steps} {record}", row))
        out(_line(*rows[-1]))
    out("targets: paper warm <= 30 ms, cold <= 1.5 s; 10^4 x 1000 states <= 60 ns/agent-step; "
        "10^5 x 10^4 summary <= 60 s and <= 2 GB")
    _print_floor(out, args.sizes)
    peers = qp_peers()
    exact = paper["ns_per_agent_step"] * 1e-9
    out(f"\nper agent-QP: exact {exact * 1e9:.0f} ns (fig3's whole compiled run per "
        f"agent-step, so at most the QP's time); cvxpy + Clarabel "
        f"{peers['cvxpy_clarabel_s'] * 1e6:.1f} us ({peers['cvxpy_clarabel_s'] / exact:.0f}x); "
        f"Clarabel direct, reused solver {peers['clarabel_direct_s'] * 1e6:.1f} us "
        f"({peers['clarabel_direct_s'] / exact:.0f}x)")
    act = active_set_per_solve()
    out(f"per agent-QP in R^{act['m']} ({act['rows']} rows, compiled dual active set, "
        f"{act['n']} random QPs, {act['infeasible']:.0%} infeasible, medians of "
        f"{act['repeats']}): wall {act['wall_ns']:.0f} ns, CPU {act['cpu_ns']:.0f} ns per "
        f"solve, {act['wall_ns'] / act['reference_ns']:.1f} x ref  load {_load()}")
    n_sweep = args.sweep_scenarios or (1000 if args.long else 40)
    sw = sweep_speedup(n_sweep)
    k = sw["workers"]
    out(f"sweep of {sw['n']} paper-size scenarios (T = 50 s, dt = 1e-3): 1 worker "
        f"{sw['one_s']:.1f} s; {k} kept workers {sw['warm_s']:.1f} s; starting {k} new "
        f"workers {sw['startup_s']:.1f} s (medians of {SWEEP_REPEATS})  load {_load()}")
    out(f"  1000 scenarios projected: 1 worker {sw['one_1000_s']:.0f} s; {k} new workers "
        f"{sw['cold_1000_s']:.0f} s ({sw['speedup_cold_1000']:.2f}x); {k} kept workers "
        f"{sw['warm_1000_s']:.0f} s ({sw['speedup_warm_1000']:.2f}x)  "
        "(target <= 60 s and >= 1.7x)")
    _print_threads(out)
    _print_plane(out, PLANE_LONG_DTS if args.long else PLANE_DTS)
    _print_gap(out, PLANE_LONG_DTS if args.long else PLANE_DTS)
    _print_centralized(out)
    _print_plane_scaling(out)
    out(f"machine reference at the end: {machine_reference():.1f} ns per element  "
        f"load {_load()}")


def _print_plane_only(args) -> None:
    def out(line: str = "") -> None:
        print(line, flush=True)

    v = versions()
    out(f"safecbf benchmark, the plane's rows  python {v['python']}  numpy {v['numpy']}  "
        f"numba {v['numba']}  {platform.machine()}  {os.cpu_count()} cores  load {_load()} "
        "(other processes slow every number)")
    out(f"machine reference at the start: {machine_reference():.1f} ns per element")
    _print_plane(out, PLANE_LONG_DTS if args.long else PLANE_DTS)
    _print_gap(out, PLANE_LONG_DTS if args.long else PLANE_DTS)
    _print_plane_scaling(out)
    out(f"machine reference at the end: {machine_reference():.1f} ns per element  "
        f"load {_load()}")


def _print_floor(out, sizes) -> None:
    from .model.scenarios import paper, ring

    out(f"\nthe floor, one thread: ns/agent-step of the time loop alone (the rows above time "
        f"the whole simulate call),\nmedians of {FLOOR_REPEATS} alternated rounds in this "
        "process. 'mathematics alone' is the run's own loops of QPs and plant update without "
        "metrics,\nrecords or policy: a target below it needs faster mathematics, not less "
        "bookkeeping around it")
    rings = [n for n in sizes if n <= FLOOR_RUNS[1][0]]
    runs = [FLOOR_RUNS[0]] + ([(max(rings), FLOOR_RUNS[1][1])] if rings else [])
    for n, steps in runs:
        sc = paper("fig3") if n == 5 else ring(n, T=steps * 1e-3)
        f = mathematics_floor(sc, steps)
        label = "paper fig3" if n == 5 else f"ring {n}"
        alone_ms = f["floor_ns"] * n * steps * 1e-6
        out(f"{label + f' x {steps}':>22} | states {f['states_ns']:6.1f} | summary "
            f"{f['summary_ns']:6.1f} | mathematics alone {f['floor_ns']:6.1f} = "
            f"{alone_ms:.0f} ms for the run ({f['floor_ns'] / f['states_ns']:.0%} of the "
            f"states run) | ends in the run's state: {'yes' if f['same_states'] else 'no'} | "
            f"load {_load()}")


def _print_threads(out) -> None:
    n, steps = THREADS_RUN
    out(f"\nthreads under load: ring {n} x {steps} summary, QP2, ns/agent-step wall (CPU), "
        f"medians of {THREADS_REPEATS} alternated rounds; 'automatic' is the default, which "
        "falls back to one thread while threads do not pay (share of its steps on threads "
        "in brackets)")
    for row in threads_under_load():
        cells = []
        for name, r in row.items():
            if isinstance(r, dict):
                share = (f" [{r['threaded_share']:.0%}]" if name == "automatic" else "")
                cells.append(f"{name} {r['wall_ns']:6.1f} ({r['cpu_ns']:5.1f}){share}")
        out(f"{row['load']:>22} | " + " | ".join(cells) + f" | load {row['machine_load']}")


def _print_plane(out, dts) -> None:
    out("\nthe plane: QP2 with braking-distance distance rows, least-violation policy; wall "
        "(CPU) per agent-step; collisions and the closest distances measured exactly between "
        "samples (targets: zero collisions and zero excess for swap 64 and field 32 at 1 ms "
        "and 10 ms; <= 1 us per agent-step; fig3-size in the plane within 3x of the line)")
    for r in plane_runs(dts):
        out(_plane_row_text(r) + f" | load {r['load']}")


def _print_plane_scaling(out) -> None:
    out("\nthe plane in R^2 against the line (m = 1) at the same sizes: the random team of N "
        "agents (QP2, least violation, dt 10 ms) against the line's ring of N (QP2, one "
        f"thread), summary, medians of {PLANE_ROUNDS} alternated rounds in this process; ns "
        "per agent-step wall (CPU, time.process_time); peak: a new process's ru_maxrss "
        "(targets: N = 10^4 <= 1000 ns and <= 2 GB; fig3's size in R^2 within 3x of the line)")
    for r in plane_scaling():
        cells = (f"{r['run']:>30} | plane {r['wall_ns']:7.0f} ({r['cpu_ns']:6.0f}) | line "
                 f"{r['line_wall_ns']:5.0f} ({r['line_cpu_ns']:4.0f}) | plane/line "
                 f"{r['wall_ns'] / r['line_wall_ns']:5.1f}x "
                 f"({r['cpu_ns'] / r['line_cpu_ns']:.1f}x)")
        if "m1_wall_ns" in r:
            cells += (f" | in R^1 through the plane {r['m1_wall_ns']:4.0f} "
                      f"({r['m1_cpu_ns']:4.0f}), {r['m1_wall_ns'] / r['line_wall_ns']:.1f}x "
                      f"the line; R^2 / R^1 through the plane "
                      f"{r['wall_ns'] / r['m1_wall_ns']:.1f}x")
        else:
            peak = f"{r['peak_mb']:6.0f} MB" if r.get("peak_mb") is not None else "n/a"
            cells += (f" | peak {peak} | rows {r['rows']:4.1f} per agent | infeasible "
                      f"{r['infeasible']:,} | collisions {r['collisions']}")
        out(cells + f" | load {r['load']}")


def _line(label: str, r: dict) -> str:
    return (f"{label:>22} | {r['ns_per_agent_step']:13.1f} | "
            f"{r['ns_per_agent_step'] / r['reference_ns']:5.2f} | "
            f"{r['bytes_per_agent_step']:12.1f} | "
            f"{r['cold_s']:7.2f} | {r['warm_s']:7.3f} | {r['peak_mb']:8.0f} | {r['threads']:>7} | "
            f"{_load()}")


def _load() -> str:
    """Return the 1-minute load average now (each row carries the load it was measured under)."""
    return f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "n/a"



# --------------------------------------------------------------------------- the corridor
def gap_runs(dts=PLANE_DTS, n: int = 16) -> list[dict]:
    """Time the corridor with a narrow gap as :func:`plane_runs` times the swap and the field.

    :func:`~safecbf.model.plane_scenarios.narrow_gap` of ``n`` agents, once per sampling
    period (after a short run that compiles or loads the step), QP2 and the default policy;
    each row has :func:`plane_runs`' keys and ``through``, the agents past the wall at the end.
    """
    from .model.plane_scenarios import narrow_gap
    from .run.plane import simulate_plane

    rows = []
    for dt in dts:
        sc = narrow_gap(n, dt=dt)
        simulate_plane(sc, "qp2", steps=3)
        w0, c0 = time.perf_counter(), time.process_time()
        res = simulate_plane(sc, "qp2", record_every=sc.n_steps)  # the first and last states
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        rows.append(_plane_run_row(f"gap {n} dt={dt:g}", res, wall, cpu,
                                   through=int(np.count_nonzero(res.x[-1, :, 0] > 0.0)),
                                   n_agents=n))
    return rows


def _plane_run_row(run: str, res, wall: float, cpu: float, **more) -> dict:
    """One timed plane run as a row of the bench's plane table (its summary's numbers)."""
    s = res.summary()
    agent_steps = s["steps"] * s["n_agents"]
    return {"run": run, "wall_s": wall, "cpu_s": cpu,
            "ns_per_agent_step": wall / agent_steps * 1e9,
            "cpu_ns_per_agent_step": cpu / agent_steps * 1e9, "agent_steps": agent_steps,
            "collisions": s["collisions"], "obstacle_hits": s["obstacle_hits"],
            "min_pair_distance": s["min_pair_distance"],
            "min_obstacle_clearance": s["min_obstacle_clearance"], "D_s": s["D_s"],
            "excess": max(s["bound_excess"].values()),
            "infeasible_agent_steps": s["infeasible_agent_steps"], **more, "load": _load()}


def _plane_row_text(r: dict) -> str:
    """One row of the plane's table: the timing, and a run's safety where it has one."""
    head = (f"{r['run']:>24} | {r['ns_per_agent_step'] / 1e3:7.2f} us "
            f"({r['cpu_ns_per_agent_step'] / 1e3:6.2f})")
    if "collisions" not in r:  # fig3's timing rows
        return head
    clear = r["min_obstacle_clearance"]
    head += (f" | {r['agent_steps']:>9,} agent-steps in {r['wall_s']:6.1f} s | "
             f"collisions {r['collisions']}, obstacle hits {r['obstacle_hits']} | "
             f"closest pair {r['min_pair_distance']:.4f}"
             + (f", surface {clear:.4f}" if math.isfinite(clear) else "")
             + f" (D_s {r['D_s']:g}) | excess {r['excess']:.1e} | infeasible "
             f"{r['infeasible_agent_steps']:,}")
    return head


def _print_gap(out, dts) -> None:
    for r in gap_runs(dts):
        out(_plane_row_text(r) + f" | through the gap {r['through']} of {r['n_agents']} | "
            f"load {r['load']}")


# --------------------------------------------------------------------------- the centralized QP
#: :func:`centralized_plane`: the swaps' sizes, the states sampled along each run (half of
#: them evenly, half among its infeasible steps), and the wall time of one centralized solve
#: beyond which no larger team is tried.
CENTRAL_SIZES, CENTRAL_STATES, CENTRAL_MAX_SOLVE_S = (10, 30, 100), 8, 5.0
#: Repeats of the distributed step at each sampled state (the median is kept).
CENTRAL_STEP_REPEATS = 20


def _distributed_step(sc, prepared, x, v, t, carried):
    """Return the statuses of one distributed step of the whole team at (x, v, t).

    The compiled kernel driven as the run drives it: neighbours, formation errors per axis,
    every agent's QP and the default least-violation policy, ``carried`` the shortfalls
    taken on; ``prepared`` is the scenario's arrays and Laplacian (:func:`_prepare_step`).
    """
    from .control.plane_step import PLANE_POLICIES, neighbours, step_kernel
    from .model import constraints as C

    n, m = sc.n_agents, sc.n_axes
    ar, L = prepared
    lead, lead_v = sc.leader_state(t)
    used = lead_v if sc.leader_velocity_known else np.zeros(m)
    xi, xi_dot = np.empty((n, m)), np.empty((n, m))
    for k in range(m):
        xi[:, k], xi_dot[:, k] = C.consensus_errors(L, sc.leader_weights,
                                                    x[:, k] - sc.offsets[:, k], v[:, k],
                                                    float(lead[k]), float(used[k]))
    indptr, indices, _ = neighbours(x, sc.sensing_radius)
    w, delta = np.zeros((n, m)), np.zeros(n)
    status, n_rows, violation = np.zeros(n, np.int8), np.zeros(n, np.int64), np.zeros(n)
    policy = PLANE_POLICIES.index("least_violation")
    step_kernel("qp2")(policy, np.ascontiguousarray(x), np.ascontiguousarray(v), xi, xi_dot,
                       ar["axis_data"], ar["agent_data"], ar["scalars"], indptr, indices,
                       ar["centres"], ar["radii"], w, delta, status, n_rows, violation,
                       np.ascontiguousarray(carried, dtype=float))
    return status


def _prepare_step(sc):
    """Return what a scenario's distributed step needs that no state changes."""
    from .control.plane_step import plane_arrays
    from .control.step import canonical_laplacian

    return plane_arrays(sc), canonical_laplacian(sc)


def centralized_plane(sizes=CENTRAL_SIZES, n_states: int = CENTRAL_STATES,
                      max_solve_s: float = CENTRAL_MAX_SOLVE_S) -> list[dict]:
    """Time one centralized cvxpy + Clarabel QP over the whole team against the distributed step.

    For each size N, the antipodal swap of N agents runs once at 10 ms (QP2, least
    violation, the distributed run). At ``n_states`` of its states (half evenly along the
    run, half evenly among the steps where some agent was infeasible) the centralized problem
    (:func:`~safecbf.control.reference.plane_team_cvxpy_problem`) is built and solved by
    Clarabel at the library's reference tolerances (wall and CPU of each), and the
    distributed step is timed at the same state (the neighbour search, the formation errors
    and the compiled kernel of every agent's QP, median of :data:`CENTRAL_STEP_REPEATS`).
    The verdicts compared: the run's own (its statuses, with the shortfalls carried from the
    step before; the step replayed with them must give the same, counted) and the
    distributed step at the state with nothing carried (the rows the centralized problem
    sums). No larger N is tried once a solve (build + solve) took more than ``max_solve_s``.

    Returns
    -------
    list of dict
        One per size: medians of the times, the counts of verdicts, the run's own per-step
        time, the load.
    """
    import cvxpy as cp

    from .control.reference import plane_team_cvxpy_problem
    from .control.step import CLARABEL_TOLERANCES
    from .model.plane_scenarios import antipodal_swap
    from .run.plane import simulate_plane

    rows = []
    for n in sizes:
        sc = antipodal_swap(n, dt=1e-2)
        simulate_plane(sc, "qp2", steps=3)  # compile or load before timing
        run = simulate_plane(sc, "qp2")
        s = run.summary()
        prepared = _prepare_step(sc)
        bad = np.flatnonzero((run.status != 0).any(axis=1))
        half = n_states // 2
        along = np.linspace(0, run.steps_completed - 1, n_states - min(half, len(bad)))
        picked = sorted(set(along.astype(int).tolist())
                        | set(bad[np.linspace(0, len(bad) - 1, min(half, len(bad))).astype(int)]
                              .tolist() if len(bad) else []))
        row = {"n": n, "states": 0, "pairs": [], "build": [], "solve": [], "clarabel_s": [],
               "step": [], "run_infeasible": 0, "fresh_infeasible": 0,
               "central_feasible_where_run_not": 0, "central_feasible_where_fresh_not": 0,
               "central_infeasible": 0, "central_no_verdict": 0, "replay_differs": 0,
               "run_step_s": s["ns_per_agent_step"] * 1e-9 * n, "stopped": False}
        for k in picked:
            x, v, t = run.x[k], run.v[k], float(run.t[k])
            last = run.violation[k - 1] if k else np.zeros(n)
            carried = np.where(np.isfinite(last), last, 0.0)
            # the step as the run took it (its shortfalls carried) must give the run's verdicts
            replay = _distributed_step(sc, prepared, x, v, t, carried)
            row["replay_differs"] += not np.array_equal(replay != 0, run.status[k] != 0)
            times = []
            for _ in range(CENTRAL_STEP_REPEATS):
                w0, c0 = time.perf_counter(), time.process_time()
                fresh = _distributed_step(sc, prepared, x, v, t, np.zeros(n))
                times.append((time.perf_counter() - w0, time.process_time() - c0))
            row["step"].append((statistics.median(a for a, _ in times),
                                statistics.median(b for _, b in times)))
            run_bad = bool(np.any(run.status[k] != 0))
            fresh_bad = bool(np.any(fresh != 0))
            w0, c0 = time.perf_counter(), time.process_time()
            problem = plane_team_cvxpy_problem(sc, "qp2", x, v, t)
            w1, c1 = time.perf_counter(), time.process_time()
            try:
                problem.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
                status = problem.status
            except cp.error.SolverError:
                status = "solver_error"
            w2, c2 = time.perf_counter(), time.process_time()
            row["build"].append((w1 - w0, c1 - c0))
            row["solve"].append((w2 - w1, c2 - c1))
            row["clarabel_s"].append(float(problem.solver_stats.solve_time or 0.0)
                                     if problem.solver_stats else float("nan"))
            row["pairs"].append(len(problem.pair_rows))
            row["states"] += 1
            row["run_infeasible"] += run_bad
            row["fresh_infeasible"] += fresh_bad
            ok = status == cp.OPTIMAL
            row["central_infeasible"] += status == cp.INFEASIBLE
            row["central_no_verdict"] += status not in (cp.OPTIMAL, cp.INFEASIBLE)
            row["central_feasible_where_run_not"] += ok and run_bad
            row["central_feasible_where_fresh_not"] += ok and fresh_bad
            if w2 - w0 > max_solve_s:
                row["stopped"] = True
        row["load"] = _load()
        rows.append(row)
        if row["stopped"]:
            break
    return rows


def _print_centralized(out) -> None:
    out("\nthe centralized comparison: one cvxpy + Clarabel QP over the whole swap (every "
        "agent's CLF and box rows, each pair's braking-distance condition once on both "
        "inputs) against the distributed step (every agent's own compiled QP) at the same "
        "states of the swap's run at 10 ms; times are medians over the states, wall (CPU); "
        "'infeasible' counts states where some agent's own QP was, as the run had it "
        "(shortfalls carried) / with nothing carried")
    for r in centralized_plane():
        def med(key, r=r):
            return (statistics.median(a for a, _ in r[key]),
                    statistics.median(b for _, b in r[key]))
        (bw, bc), (sw, sc_), (dw, dc) = med("build"), med("solve"), med("step")
        out(f"{'swap ' + str(r['n']):>24} | {r['states']} states, "
            f"{statistics.median(r['pairs']):.0f} pairs | centralized build {bw:6.2f} s "
            f"({bc:5.2f}) + solve {sw:6.2f} s ({sc_:5.2f}), largest build + solve "
            f"{max(b[0] + q[0] for b, q in zip(r['build'], r['solve'], strict=True)):.2f} s, "
            "Clarabel itself "
            f"{statistics.median(r['clarabel_s']) * 1e3:.1f} ms | distributed step "
            f"{dw * 1e3:7.3f} ms ({dc * 1e3:6.3f}), the run's own {r['run_step_s'] * 1e3:.3f} "
            f"ms per step | infeasible {r['run_infeasible']} / {r['fresh_infeasible']}, "
            f"centralized feasible there {r['central_feasible_where_run_not']} / "
            f"{r['central_feasible_where_fresh_not']}, centralized infeasible "
            f"{r['central_infeasible']}, no verdict {r['central_no_verdict']} | replayed "
            f"steps off the run's verdicts {r['replay_differs']}"
            + (" | stopped: a solve took over "
               f"{CENTRAL_MAX_SOLVE_S:g} s" if r["stopped"] else "")
            + f" | load {r['load']}")

if __name__ == "__main__":
    raise SystemExit(main())
