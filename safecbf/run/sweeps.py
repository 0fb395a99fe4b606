"""Sweeps: many scenarios in one call, on every local core or on a Dask cluster.

>>> from safecbf.scenarios import paper, vary
>>> table = sweep(vary(paper("fig3").replace(T=5.0), n=8, seed=1, p=(2.0, 4.0)),
...               workers=1)                                          # doctest: +SKIP

Each scenario is simulated exactly as :func:`safecbf.simulate` would (one thread per run,
``record="summary"`` by default, so a run keeps only its metrics), and becomes one row of a
:class:`pandas.DataFrame`. A scenario that fails becomes a row with its error message, and
so does one whose worker process dies running it; an interrupted sweep keeps its finished
rows (``exc.partial_result``).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import ScenarioError
from ..model.scenario import Scenario, _show

__all__ = ["COLUMNS", "close_workers", "run_one", "sweep", "task_sizes",
           "varying_parameters"]

#: The metric columns of a sweep's table, after the scenario's name and varying parameters.
#: Each equals what :func:`safecbf.simulate` and the :class:`~safecbf.SimulationResult`
#: methods give for the scenario alone (the tracking columns over ``t >= after``):
#:
#: * ``max_position_excess``, ``max_velocity_excess``, ``max_input_excess``: the largest
#:   entry of each of :meth:`~safecbf.SimulationResult.violations`;
#: * ``infeasible_steps``, ``first_infeasible_time``, ``solver_failures``,
#:   ``first_infeasible_agent`` (zero-based, NaN when none): from
#:   :meth:`~safecbf.SimulationResult.infeasible_steps`;
#: * ``tracking_rms``, ``reachable_tracking_rms``: :meth:`~safecbf.SimulationResult.tracking_rms`
#:   from the leader and from the leader clipped to each box;
#: * ``standing_still_rms``: the RMS error of an agent that stays at the origin, the RMS of
#:   the leader's position over the same window (``res.leader[res.t >= after]``);
#: * ``inside_tracking_rms``: the RMS error from the leader over the window's samples where
#:   the leader is inside every agent's box, ``|x_01| <= min(p)`` (C5's "where the leader is
#:   inside", :func:`safecbf.study.claims.rms_inside_box` when ``after`` is ``claims.AFTER_S``);
#: * ``leader_peak``: the largest ``|x_01|`` at the samples (``abs(res.leader).max()``);
#: * ``consensus_limits``: where each agent's own and its neighbours' bounds let it go with
#:   the leader at that peak (a tuple, :func:`safecbf.study.claims.consensus_limits`);
#: * ``max_abs_x1``: each agent's largest ``|x_i1|`` (a tuple, ``abs(res.x1).max(axis=0)``);
#: * ``position_excess_between_samples``, ``min_h_plus``, ``min_h_minus``, ``min_h_s``:
#:   from :meth:`~safecbf.SimulationResult.safety_margins`;
#: * ``wall_s``: the run's wall time; ``error``: None, or why the scenario failed.
COLUMNS = ("max_position_excess", "max_velocity_excess", "max_input_excess",
           "infeasible_steps", "first_infeasible_time", "tracking_rms",
           "reachable_tracking_rms", "standing_still_rms", "inside_tracking_rms",
           "leader_peak", "consensus_limits", "max_abs_x1",
           "position_excess_between_samples", "min_h_plus", "min_h_minus", "min_h_s",
           "solver_failures", "first_infeasible_agent", "wall_s", "error")
_SKIP = {"name", "n_agents", "edges", "leader", "provenance"}


def run_one(scenario: Scenario, controller: str = "qp2", solver: str = "exact",
            record: str = "summary", after: float | None = None) -> dict:
    """Simulate one scenario and return its row of the sweep table (never raises).

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller, solver : str
        As for :func:`safecbf.simulate`.
    record : str
        As for :func:`safecbf.simulate`; the metrics are the same in every mode.
    after : float, optional
        Start of the window of the tracking columns, in seconds (default: the second half
        of the run, as :meth:`~safecbf.SimulationResult.tracking_rms`).

    Returns
    -------
    dict
        The :data:`COLUMNS` (``error`` is None, or the error's one-line message with every
        metric NaN).
    """
    from .driver import simulate
    from .metrics import consensus_limits

    start = time.perf_counter()
    try:
        res = simulate(scenario, controller, solver=solver, record=record, threads=1,
                       progress=False)
        viol = res.violations()
        infeasible = res.infeasible_steps()
        first = infeasible["first_time"]
        margins = res.safety_margins()
        t = np.arange(res.steps_completed + 1) * res.dt  # the run's sampling instants
        leader = scenario.leader_state(t)[0]             # the positions the run saw
        window_start = t[-1] / 2 if after is None else after
        window = leader[t >= window_start]
        inside = (t >= window_start) & (np.abs(leader) <= float(np.min(scenario.p)))
        squares = res.accumulators["series"][0][: t.size]  # sum over agents, per sample
        peak = float(np.abs(leader).max())
        row = {"max_position_excess": float(viol["position"].max()),
               "max_velocity_excess": float(viol["velocity"].max()),
               "max_input_excess": float(viol["input"].max()),
               "infeasible_steps": int(infeasible["count"]),
               "first_infeasible_time": math.nan if first is None else first,
               "tracking_rms": res.tracking_rms(after),
               "reachable_tracking_rms": res.tracking_rms(after, relative_to="reachable"),
               "standing_still_rms": (float(np.sqrt(np.mean(window**2))) if window.size
                                      else math.nan),
               "inside_tracking_rms": (
                   float(np.sqrt(squares[inside].sum() / (inside.sum() * scenario.n_agents)))
                   if inside.any() else math.nan),
               "leader_peak": peak,
               "consensus_limits": tuple(consensus_limits(
                   scenario.adjacency, scenario.leader_weights, scenario.p, peak)),
               "max_abs_x1": tuple(float(x) for x in res.summary()["max_abs_x1"]),
               "position_excess_between_samples":
                   margins["position_excess_between_samples"],
               "min_h_plus": margins["min_h_plus"], "min_h_minus": margins["min_h_minus"],
               "min_h_s": margins["min_h_s"],
               "solver_failures": int(infeasible["solver_failures"]),
               "first_infeasible_agent": (float(infeasible["first_agents"][0])
                                          if infeasible["first_agents"] else math.nan),
               "error": None}
    except Exception as exc:  # a failed scenario is a row, never a lost sweep
        row = {k: math.nan for k in COLUMNS}
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["wall_s"] = time.perf_counter() - start
    return row


def _run_chunk(items, controller, solver, record, after=None, marks=None):
    """Rows of ``items`` (index, scenario); a local worker first notes each index in ``marks``.

    ``marks`` is a directory where the file named after this process's pid holds the index
    of the scenario it is running, so that the parent can tell which scenario a worker that
    died was running.
    """
    out = []
    for i, sc in items:
        if marks is not None:
            mark = Path(marks) / str(os.getpid())
            tmp = mark.with_suffix(".tmp")
            tmp.write_text(str(i))
            os.replace(tmp, mark)
        out.append((i, run_one(sc, controller, solver, record, after)))
    return out


def _error_row(error: str) -> dict:
    """Return the row of a scenario that has no metrics, only ``error``."""
    row = {k: math.nan for k in COLUMNS}
    row["error"] = error
    return row


def _died_row(code) -> dict:
    """Return the row of a scenario whose worker process died while running it."""
    how = f"exit code {code}"
    if isinstance(code, int) and code < 0:
        with contextlib.suppress(ValueError):
            how += f", {signal.Signals(-code).name}"
        if code == -signal.SIGKILL:
            how += ": killed, for example by the out-of-memory killer"
    return _error_row(f"WorkerDied: the worker process running this scenario ended ({how}); "
                      "the rest of the sweep ran on new workers")


def _dask_died_row(exc) -> dict:
    """Return the row of a scenario whose Dask workers died running it (``KilledWorker``)."""
    tries = getattr(exc, "allowed_failures", None)
    last = getattr(getattr(exc, "last_worker", None), "address", None)
    how = f"KilledWorker after {tries + 1} worker(s)" if isinstance(tries, int) else "KilledWorker"
    return _error_row(
        "WorkerDied: the Dask workers running this scenario died, in the sweep and again when "
        f"it was run alone ({how}, the last {last}): killed, for example by the out-of-memory "
        "killer, or a crash in compiled code; the rest of the sweep ran on the other workers")


def _describe(value):
    if isinstance(value, list):
        flat = np.asarray(value, dtype=object).ravel()
        if flat.size and all(v == flat[0] for v in flat):
            return flat[0]
        return str(value) if len(str(value)) <= 80 else str(value)[:77] + "..."
    return value


def varying_parameters(scenarios) -> dict:
    """Return the scenario parameters that differ between ``scenarios``, one column each.

    Parameters
    ----------
    scenarios : sequence of Scenario

    Returns
    -------
    dict
        Parameter name -> list of values (a per-agent parameter equal for every agent gives
        that number; one that differs between agents gives its list as text).
    """
    dicts = [sc.to_dict() for sc in scenarios]
    out = {}
    for key in dicts[0] if dicts else ():
        if key in _SKIP:
            continue
        values = [_describe(d.get(key)) for d in dicts]
        if any(v != values[0] for v in values[1:]):
            if any(isinstance(v, str) for v in values):  # one type per column (Parquet's)
                values = [v if isinstance(v, str) else str(v) for v in values]
            out[key] = values
    return out


def _check_picklable(index: int, sc: Scenario) -> None:
    try:
        pickle.dumps(sc)
    except Exception as exc:
        raise ScenarioError(
            f"scenario {index} ({sc.name!r}) cannot be sent to a worker process: its leader "
            f"{sc.leader!r} cannot be pickled ({type(exc).__name__}: {exc}); use a module-level "
            "function or a class such as safecbf.CosineLeader, or workers=1",
            parameter="leader") from None


#: Tasks per worker a sweep is cut into by default, at first. Tasks go to whichever worker is
#: free, so a sweep ends at most about one task after its first worker is idle: with 4 tasks
#: per worker 80 paper-size scenarios on 2 workers kept them busy 86-95 % of the sweep's
#: time, with tasks of 1-3 scenarios 93-95 %. A task costs a millisecond or two of sending.
CHUNKS_PER_WORKER = 16
#: Towards the end the tasks shrink (:func:`task_sizes`): each at most the scenarios left over
#: this many times the workers, down to one scenario, so the last tasks to finish are short.
SHRINK = 4


def task_sizes(n: int, slots: int, size: int | None = None) -> list[int]:
    """Return the sizes of the tasks ``n`` scenarios are cut into, in the order they are sent.

    Parameters
    ----------
    n : int
        Scenarios.
    slots : int
        Workers.
    size : int, optional
        Scenarios per task, all of them (the ``chunk_size`` of :func:`sweep`). By default
        tasks of ``ceil(n / (CHUNKS_PER_WORKER * slots))`` scenarios, each at most the
        scenarios not yet sent over ``SHRINK * slots`` (at least 1): the first tasks are as
        large as that allows and the last ones take a scenario each, so that no worker
        waits long at the end for the other's last task.

    Returns
    -------
    list of int
        Positive sizes summing to ``n``.

    Examples
    --------
    >>> task_sizes(20, 2)
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
    >>> task_sizes(200, 2)[:3], task_sizes(200, 2)[-3:], sum(task_sizes(200, 2))
    ([7, 7, 7], [1, 1, 1], 200)
    >>> task_sizes(10, 2, size=4)
    [4, 4, 2]
    """
    if size is not None:
        return [min(size, n - k) for k in range(0, n, size)]
    cap = max(1, math.ceil(n / (CHUNKS_PER_WORKER * slots)))
    sizes, left = [], n
    while left > 0:
        sizes.append(min(cap, max(1, left // (SHRINK * slots)), left))
        left -= sizes[-1]
    return sizes


def _dask_slots(client) -> int:
    """Tasks a Dask cluster runs at once: its workers' threads (at least 1)."""
    return max(1, sum(int(n) for n in client.nthreads().values()))


def _cut(items: list, sizes: list[int]) -> list[list]:
    out, k = [], 0
    for size in sizes:
        out.append(items[k:k + size])
        k += size
    return out


# --------------------------------------------------------------------------- worker pool
#: The local worker processes kept between sweeps: ``(workers, code stamp, executor)``.
_POOL: list = []
#: Held while a sweep uses the workers: sweeps from several threads take turns.
_POOL_LOCK = threading.RLock()


def _code_stamp() -> tuple:
    """Return what kept workers must share with this process.

    safecbf's modules on disk (size and modification time), the Numba and safecbf settings
    of the environment, and ``sys.path``.
    """
    package = Path(__file__).resolve().parents[1]  # safecbf/, every layer of it
    files = tuple((str(f.relative_to(package)), f.stat().st_mtime_ns, f.stat().st_size)
                  for f in sorted(package.rglob("*.py")))
    settings = tuple(sorted((k, v) for k, v in os.environ.items()
                            if k.startswith(("NUMBA_", "SAFECBF_"))))
    return files, settings, tuple(sys.path)


def _worker_start() -> None:
    """Start a worker: deaf to Ctrl-C, and gone as soon as its parent is.

    The parent stops its workers itself when interrupted (a terminal's Ctrl-C reaches the
    whole process group, a notebook's only the kernel), and a kept worker whose parent was
    killed (out of memory, SIGKILL) must not live on holding its memory.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = multiprocessing.parent_process()
    if parent is not None:
        def watch():
            multiprocessing.connection.wait([parent.sentinel])
            os._exit(1)

        threading.Thread(target=watch, name="safecbf-parent-watch", daemon=True).start()


def _processes(pool) -> list:
    return list((getattr(pool, "_processes", None) or {}).values())


def _healthy(pool) -> bool:
    return not getattr(pool, "_broken", False) and all(p.is_alive() for p in _processes(pool))


def _new_pool(workers: int):
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, initializer=_worker_start,
                               mp_context=multiprocessing.get_context("spawn"))


def _worker_pool(workers: int):
    """Return ``(pool, kept)``: a pool of ``workers`` local processes, and whether it is kept.

    Starting a worker costs a second or two (a new interpreter imports safecbf and loads the
    compiled run from the disk cache), which a sweep would otherwise pay every call: the
    robustness study makes one sweep per controller. So the main process keeps its pool for
    the next sweep, replaced when the number of workers or :func:`_code_stamp` changed or a
    worker died, and closed at exit or by :func:`close_workers`. Any other process (a worker
    of some pool itself) gets a pool of its own for this sweep only: multiprocessing joins a
    child's children before its exit hooks run, so a kept pool would never let it exit.
    """
    kept = multiprocessing.parent_process() is None
    stamp = _code_stamp() if kept else None
    if kept and _POOL:
        count, started_with, pool = _POOL[0]
        healthy = _healthy(pool)
        if count == workers and started_with == stamp and healthy:
            return pool, True
        _close_pool(terminate=not healthy)
    pool = _new_pool(workers)
    if kept:
        _POOL.append((workers, stamp, pool))
    return pool, kept


def close_workers() -> None:
    """Stop the worker processes that :func:`sweep` keeps between calls (if any).

    They also stop when this process exits, or is killed; call this to release their memory
    earlier (each holds an interpreter with safecbf and its compiled code, some 200 MB).
    """
    with _POOL_LOCK:
        _close_pool(terminate=False)


def _stop(pool, terminate: bool) -> None:
    if terminate:  # Ctrl-C, or a worker died: stop the others now, not after their chunks
        for process in _processes(pool):
            process.terminate()
    pool.shutdown(wait=not terminate, cancel_futures=True)


def _close_pool(terminate: bool) -> None:
    while _POOL:
        _stop(_POOL.pop()[2], terminate)


atexit.register(close_workers)
# a forked child must not use its parent's pool (its manager thread is not in the child)
os.register_at_fork(after_in_child=_POOL.clear)


def sweep(scenarios: Iterable[Scenario], controller: str = "qp2", solver: str = "exact",
          record: str = "summary", workers: int | None = None, client=None,
          progress: bool | None = None, chunk_size: int | None = None,
          after: float | None = None):
    """Run many scenarios and return one row per scenario.

    Parameters
    ----------
    scenarios : iterable of Scenario
        What to run (for example :func:`safecbf.model.scenarios.vary`).
    controller, solver : str
        As for :func:`safecbf.simulate`.
    record : {"summary", "states", "full"}
        What each run keeps while it runs (the table is the same; ``"summary"`` is the
        cheapest).
    workers : int, optional
        Local processes (default: every core; 1 runs in this process). Workers are started
        with the ``spawn`` method (never ``fork``: a process that has started Numba's threads
        must not be forked); each loads the compiled code from the disk cache. The main
        process keeps them for its next sweep with as many workers (no second start-up)
        until it exits or :func:`close_workers` is called; they are restarted if safecbf's
        code or settings changed or one died. Sweeps from several threads take turns.
    client : dask.distributed.Client, optional
        Run on this Dask cluster instead: chunks of scenarios per task, results streamed
        back as they finish (Dask's dashboard shows the cluster's side).
    progress : bool, optional
        Report the scenarios done on stderr (default: in a terminal).
    chunk_size : int, optional
        Scenarios per task (default: :func:`task_sizes`, about :data:`CHUNKS_PER_WORKER`
        tasks per worker at first, shrinking to one scenario towards the end).
    after : float, optional
        Start of the window of the tracking columns (default: each run's second half).

    Returns
    -------
    pandas.DataFrame
        One row per scenario, in the given order: ``name``, the parameters that vary
        (:func:`varying_parameters`), then :data:`COLUMNS`. Every row equals what
        :func:`safecbf.simulate` gives for that scenario alone. A scenario that fails is a
        row with its ``error``; so is one whose worker process died running it (killed,
        out of memory: it is run once more alone first), local or on a Dask cluster, while
        the other scenarios go on on new workers. ``attrs``: ``wall_s``, ``workers``,
        ``complete`` (True).

    Raises
    ------
    ScenarioError
        If ``scenarios`` is one Scenario rather than a list of them, an item is not a
        Scenario, ``controller``, ``solver`` or ``record`` is not one of its names,
        ``workers`` or ``chunk_size`` is not a whole number
        >= 1, ``after`` is not a finite number >= 0, or a scenario cannot be sent to a worker
        process (a lambda leader), all before anything runs; or if called while a worker
        process imports the main script (a script's sweep not under
        ``if __name__ == "__main__":``).
    SafeCBFError
        If the local workers die twice before running any scenario (the parent's side of
        the unguarded script).
    BaseException
        Whatever stops the sweep (``KeyboardInterrupt`` included) is re-raised with the rows
        finished so far as ``exc.partial_result``: the same columns, indexed by the
        scenarios' positions, ``attrs["complete"]`` False.
    """
    import pandas as pd

    from ..control.step import check_arguments
    from .driver import _check_record
    from .progress import Progress as _Progress

    if isinstance(scenarios, Scenario):
        raise ScenarioError(f"scenarios is one Scenario ({scenarios.name!r}), expected a list "
                            "of scenarios: sweep([scenario]) for a one-row table, or "
                            "safecbf.simulate(scenario) for the run itself",
                            parameter="scenarios")
    if isinstance(scenarios, str | bytes) or not isinstance(scenarios, Iterable):
        raise ScenarioError(f"scenarios = {_show(scenarios)}, expected a list of scenarios "
                            "(for example safecbf.model.scenarios.vary(...))",
                            parameter="scenarios")
    items = list(scenarios)
    for i, sc in enumerate(items):
        if not isinstance(sc, Scenario):
            raise ScenarioError(f"scenarios[{i}] is {type(sc).__name__}, expected a Scenario",
                                parameter="scenarios")
    if items:
        check_arguments(items[0], controller, solver, "midpoint")
    _check_record(record, 1)  # refused at once, not once per row
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ScenarioError(f"workers = {workers!r}, expected a whole number >= 1",
                            parameter="workers")
    local_workers = client is None and workers > 1 and len(items) > 1
    if local_workers and getattr(multiprocessing.current_process(), "_inheriting", False):
        raise ScenarioError(
            "sweep was called while a worker process was importing the main script: call "
            "sweep under 'if __name__ == \"__main__\":' in a script that uses workers > 1 "
            "(each worker starts by importing the script)", parameter="workers")
    if chunk_size is not None and (isinstance(chunk_size, bool)
                                   or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ScenarioError(f"chunk_size = {chunk_size!r}, expected a whole number >= 1 or "
                            "None (automatic)", parameter="chunk_size")
    if after is not None and (isinstance(after, bool) or not isinstance(after, int | float)
                              or not math.isfinite(after) or after < 0):
        raise ScenarioError(f"after = {after!r}, expected a finite number of seconds >= 0 "
                            "or None (the second half)", parameter="after")
    if local_workers:
        for i, sc in enumerate(items):
            _check_picklable(i, sc)
    n = len(items)
    slots = workers if client is None else _dask_slots(client)
    indexed = list(enumerate(items))
    chunks = _cut(indexed, task_sizes(n, slots, chunk_size))
    rows: list = [None] * n
    bar = _Progress(n, "sweep", progress)
    done = 0
    start = time.perf_counter()

    def take(pairs) -> None:
        nonlocal done
        for i, row in pairs:
            rows[i] = row
            done += 1
        bar.update(done)

    def table(complete: bool):  # the columns of the whole sweep, the rows that ran
        kept_rows = [k for k in range(n) if rows[k] is not None]
        out = {"name": [items[k].name for k in kept_rows]}
        out.update({key: [values[k] for k in kept_rows]
                    for key, values in varying_parameters(items).items()})
        for col in COLUMNS:
            out[col] = [rows[k][col] for k in kept_rows]
        df = pd.DataFrame(out, index=None if complete else pd.Index(kept_rows, name="scenario"))
        df.attrs.update(wall_s=time.perf_counter() - start, complete=complete,
                        workers=workers if client is None else slots)
        return df

    args = (controller, solver, record, after)
    try:
        if client is not None:
            _run_on_dask(client, chunks, args, take)
        elif local_workers:
            _run_on_workers(indexed, chunk_size, workers, args, take)
        else:
            for chunk in chunks:
                take(_run_chunk(chunk, *args))
    except BaseException as exc:  # Ctrl-C included: the rows so far go with the exception
        bar.close(completed=False)
        with contextlib.suppress(Exception):
            exc.partial_result = table(complete=False)
        raise
    bar.close()
    return table(complete=True)


def _run_on_dask(client, chunks: list, args, take) -> None:
    """Run ``chunks`` (lists of (index, scenario)) as tasks on a Dask cluster.

    The rows of each finished task go to ``take``, as they come. A worker that dies (killed,
    out of memory, a crash in compiled code) takes its tasks with it: the scheduler gives
    each of them to another worker, up to its ``distributed.scheduler.allowed-failures``
    (3 by default), then fails it with ``KilledWorker``. As on local workers
    (:func:`_run_on_workers`), each scenario of such a task is then run again alone, one
    at a time after the rest of the sweep, and becomes a row saying its worker died if
    that run's worker dies too: the scenarios that only shared a task or a worker with it
    keep their rows.
    """
    from distributed import KilledWorker, as_completed

    futures = [client.submit(_run_chunk, chunk, *args, pure=False,
                             priority=len(chunks) - k)  # the large tasks first
               for k, chunk in enumerate(chunks)]
    task_of = {future.key: chunk for future, chunk in zip(futures, chunks, strict=True)}
    suspects = []
    try:
        for future in as_completed(futures):
            try:
                pairs = future.result()
            except KilledWorker:
                suspects.extend(task_of[future.key])
                continue
            take(pairs)
        for item in suspects:
            future = client.submit(_run_chunk, [item], *args, pure=False)
            futures.append(future)
            try:
                take(future.result())
            except KilledWorker as exc:
                take([(item[0], _dask_died_row(exc))])
    except BaseException:  # leave no task of this sweep on the cluster
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise


def _discard(pool, kept: bool) -> None:
    """Stop a pool's workers now (Ctrl-C, or a worker died: no busy or broken workers)."""
    if kept:
        _close_pool(terminate=True)
    else:
        _stop(pool, terminate=True)


def _exit_code(process):
    """Return a stopped worker's exit code (None if it is still running after 30 s).

    The executor's own thread reaps its dead workers too, and a join that loses that race
    returns before the exit code is stored, so the code is awaited a little longer.
    """
    process.join(timeout=30)
    deadline = time.monotonic() + 5.0
    while process.exitcode is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return process.exitcode


def _running(marks: str, processes, finished: set) -> dict:
    """Scenario index -> exit code, for each dead worker's scenario that did not finish."""
    out = {}
    for process in processes:
        code = _exit_code(process)
        with contextlib.suppress(OSError, ValueError):
            i = int((Path(marks) / str(process.pid)).read_text())
            if i not in finished:
                out[i] = code
    return out


def _run_alone(item, args, marks: str) -> dict:
    """Run one scenario in a worker of its own: its row, or the row saying its worker died."""
    from concurrent.futures.process import BrokenProcessPool

    pool = _new_pool(1)
    try:
        future = pool.submit(_run_chunk, [item], *args, marks)
        processes = _processes(pool)
        try:
            return future.result()[0][1]
        except BrokenProcessPool:
            return _died_row(_exit_code(processes[0]) if processes else None)
    except BaseException:
        _stop(pool, terminate=True)
        raise
    finally:
        pool.shutdown(wait=True)


def _run_on_workers(items, size: int | None, workers: int, args, take) -> None:
    """Run ``items`` (index, scenario) on local worker processes, in tasks.

    The tasks' sizes are :func:`task_sizes` (all ``size`` if given). Each finished task's
    rows go to ``take``.

    A worker that dies (killed, out of memory, a crash in compiled code) breaks its pool:
    the executor stops the other workers (SIGTERM) and every unfinished task fails. The rows
    finished so far are kept. The scenario a worker was running when it died (its exit code
    not SIGTERM's) is run again alone, in a worker of its own, and becomes a row saying its
    worker died if that one dies too; the rest go to new workers. When no worker's death can
    be told from the others', each scenario they were running is run alone. Each break thus
    settles at least one scenario; breaks that settle none (workers dying before any
    scenario) get one second start, then the sweep stops with an error (its rows so far
    attached, as for any error).
    """
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    from ..errors import SafeCBFError

    finished: set = set()
    idle_breaks = 0  # consecutive breaks that settled no scenario
    with tempfile.TemporaryDirectory(prefix="safecbf-sweep-") as marks, _POOL_LOCK:
        while todo := [item for item in items if item[0] not in finished]:
            pool, kept = _worker_pool(workers)
            broken, processes, futures = False, [], []
            try:
                try:
                    for part in _cut(todo, task_sizes(len(todo), workers, size)):
                        futures.append(pool.submit(_run_chunk, part, *args, marks))
                except BrokenProcessPool:  # it broke while the tasks were being sent
                    broken = True
                processes = _processes(pool)
                for future in as_completed(futures):
                    try:
                        pairs = future.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    finished.update(i for i, _ in pairs)
                    take(pairs)
            except BaseException:
                _discard(pool, kept)
                raise
            if not broken:
                if not kept:
                    pool.shutdown(wait=True)
                return
            _discard(pool, kept)
            running = _running(marks, processes, finished)
            died = {i: code for i, code in running.items() if code != -signal.SIGTERM}
            alone = died or running  # the culprits, or everyone who might be one
            if not alone:
                idle_breaks += 1
                if idle_breaks > 1:
                    codes = sorted({_exit_code(p) for p in processes}, key=str)
                    if not finished:
                        raise SafeCBFError(
                            f"sweep: the worker processes ended before running any scenario "
                            f"(exit codes {codes}); a script that calls sweep with workers > "
                            "1 must call it under 'if __name__ == \"__main__\":' (each worker "
                            "starts by importing the script), or use workers=1")
                    raise SafeCBFError(
                        f"sweep: the worker processes ended twice without finishing a "
                        f"scenario (exit codes {codes}); {len(items) - len(finished)} "
                        "scenarios did not run (the rows finished are in the error's "
                        "partial_result)")
                continue
            idle_breaks = 0
            for item in todo:
                if item[0] in alone:
                    take([(item[0], _run_alone(item, args, marks))])
                    finished.add(item[0])
