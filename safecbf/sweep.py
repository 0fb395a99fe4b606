"""Sweeps: many scenarios in one call, on every local core or on a Dask cluster.

>>> from safecbf.scenarios import paper, vary
>>> table = sweep(vary(paper("fig3").replace(T=5.0), n=8, seed=1, p=(2.0, 4.0)),
...               workers=1)                                          # doctest: +SKIP

Each scenario is simulated exactly as :func:`safecbf.simulate` would (one thread per run,
``record="summary"`` by default, so a run keeps only its metrics), and becomes one row of a
:class:`pandas.DataFrame`. A scenario that fails becomes a row with its error message.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import pickle
import time
from collections.abc import Iterable

import numpy as np

from .errors import ScenarioError
from .scenario import Scenario

__all__ = ["COLUMNS", "run_one", "sweep", "varying_parameters"]

#: The metric columns of a sweep's table, after the scenario's name and varying parameters.
COLUMNS = ("max_position_excess", "max_velocity_excess", "max_input_excess",
           "infeasible_steps", "first_infeasible_time", "tracking_rms", "wall_s", "error")
_SKIP = {"name", "n_agents", "edges", "leader", "provenance"}


def run_one(scenario: Scenario, controller: str = "qp2", solver: str = "exact",
            record: str = "summary") -> dict:
    """Simulate one scenario and return its row of the sweep table (never raises).

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    controller, solver : str
        As for :func:`safecbf.simulate`.
    record : str
        As for :func:`safecbf.simulate`; the metrics are the same in every mode.

    Returns
    -------
    dict
        The :data:`COLUMNS` (``error`` is None, or the error's one-line message with every
        metric NaN).
    """
    from .simulate import simulate

    start = time.perf_counter()
    try:
        res = simulate(scenario, controller, solver=solver, record=record, threads=1,
                       progress=False)
        viol = res.violations()
        first = res.infeasible_steps()["first_time"]
        row = {"max_position_excess": float(viol["position"].max()),
               "max_velocity_excess": float(viol["velocity"].max()),
               "max_input_excess": float(viol["input"].max()),
               "infeasible_steps": int(res.infeasible_steps()["count"]),
               "first_infeasible_time": math.nan if first is None else first,
               "tracking_rms": res.tracking_rms(), "error": None}
    except Exception as exc:  # a failed scenario is a row, never a lost sweep
        row = {k: math.nan for k in COLUMNS}
        row["error"] = f"{type(exc).__name__}: {exc}"[:500]
    row["wall_s"] = time.perf_counter() - start
    return row


def _run_chunk(items, controller, solver, record):
    return [(i, run_one(sc, controller, solver, record)) for i, sc in items]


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


def sweep(scenarios: Iterable[Scenario], controller: str = "qp2", solver: str = "exact",
          record: str = "summary", workers: int | None = None, client=None,
          progress: bool | None = None, chunk_size: int | None = None):
    """Run many scenarios and return one row per scenario.

    Parameters
    ----------
    scenarios : iterable of Scenario
        What to run (for example :func:`safecbf.scenarios.vary`).
    controller, solver : str
        As for :func:`safecbf.simulate`.
    record : {"summary", "states", "full"}
        What each run keeps while it runs (the table is the same; ``"summary"`` is the
        cheapest).
    workers : int, optional
        Local processes (default: every core; 1 runs in this process). Workers are started
        with the ``spawn`` method (never ``fork``: a process that has started Numba's threads
        must not be forked); each loads the compiled code from the disk cache.
    client : dask.distributed.Client, optional
        Run on this Dask cluster instead: chunks of scenarios per task, results streamed
        back as they finish (Dask's dashboard shows the cluster's side).
    progress : bool, optional
        Report the scenarios done on stderr (default: in a terminal).
    chunk_size : int, optional
        Scenarios per task (default: about four tasks per worker).

    Returns
    -------
    pandas.DataFrame
        One row per scenario, in the given order: ``name``, the parameters that vary
        (:func:`varying_parameters`), then :data:`COLUMNS`. Every row equals what
        :func:`safecbf.simulate` gives for that scenario alone.

    Raises
    ------
    ScenarioError
        If an item is not a Scenario, ``workers`` is not a whole number >= 1, or a scenario
        cannot be sent to a worker process (a lambda leader), all before anything runs.
    """
    import pandas as pd

    from .control import check_arguments
    from .simulate import _Progress

    items = list(scenarios)
    for i, sc in enumerate(items):
        if not isinstance(sc, Scenario):
            raise ScenarioError(f"scenarios[{i}] is {type(sc).__name__}, expected a Scenario",
                                parameter="scenarios")
    if items:
        check_arguments(items[0], controller, solver, "midpoint")
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ScenarioError(f"workers = {workers!r}, expected a whole number >= 1",
                            parameter="workers")
    n = len(items)
    slots = workers if client is None else max(1, len(client.scheduler_info()["workers"]))
    size = chunk_size or max(1, math.ceil(n / (4 * slots)))
    chunks = [list(enumerate(items))[k:k + size] for k in range(0, n, size)]
    rows: list = [None] * n
    bar = _Progress(n, "sweep", progress)
    done = 0
    start = time.perf_counter()
    try:
        if client is not None:
            from distributed import as_completed

            futures = [client.submit(_run_chunk, chunk, controller, solver, record,
                                     pure=False) for chunk in chunks]
            for future in as_completed(futures):
                for i, row in future.result():
                    rows[i] = row
                    done += 1
                bar.update(done)
        elif workers == 1 or n <= 1:
            for chunk in chunks:
                for i, row in _run_chunk(chunk, controller, solver, record):
                    rows[i] = row
                    done += 1
                bar.update(done)
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            for i, sc in enumerate(items):
                _check_picklable(i, sc)
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(chunks)),
                                     mp_context=context) as pool:
                futures = [pool.submit(_run_chunk, chunk, controller, solver, record)
                           for chunk in chunks]
                for future in as_completed(futures):
                    for i, row in future.result():
                        rows[i] = row
                        done += 1
                    bar.update(done)
    except BaseException:
        bar.close(completed=False)
        raise
    bar.close()
    table = {"name": [sc.name for sc in items]}
    table.update(varying_parameters(items))
    for col in COLUMNS:
        table[col] = [r[col] for r in rows]
    df = pd.DataFrame(table)
    df.attrs["wall_s"] = time.perf_counter() - start
    df.attrs["workers"] = workers if client is None else slots
    return df
