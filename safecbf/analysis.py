"""Analysis helpers for the notebooks and the report: feasibility maps, claim records."""

from __future__ import annotations

import gc
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from . import constraints as C
from .qp import OPTIMAL, build_qp, check_controller, solve_exact
from .scenario import Scenario

__all__ = [
    "HEADLESS_ENV", "RECORD_DIR_ENV", "feasible_region", "garbage_collector_paused", "gc_pauses",
    "record_figure", "record_finding", "record_measurement", "record_safety", "safety_margins",
    "solver_agreement", "write_record",
]

#: Environment variable naming the directory where notebooks write their measurements.
RECORD_DIR_ENV = "SAFECBF_RECORD_DIR"
#: Environment variable set for the kernels of :func:`safecbf.execute.run_notebook` (the report,
#: the tests): no one is there to move a slider, so :func:`safecbf.widgets.sliders` shows none.
HEADLESS_ENV = "SAFECBF_HEADLESS"


def feasible_region(scenario: Scenario, controller: str, agent: int, x1, x2) -> np.ndarray:
    """Where the controller's CBF and input rows leave some ``w`` (any grid of states).

    The CLF row is relaxed by the slack, so feasibility depends only on the agent's own
    state and bounds, not on its neighbours.

    Parameters
    ----------
    scenario : Scenario
        Supplies the agent's bounds and rates.
    controller : {"clf", "qp1", "qp2", "qp2_sd"}
        Which rows.
    agent : int
        Zero-based agent index.
    x1, x2 : array_like
        Positions and velocities, broadcastable to one grid shape.

    Returns
    -------
    ndarray of bool
        True where the QP has a solution, shape of the broadcast grid.
    """
    check_controller(controller)
    if not (0 <= agent < scenario.n_agents):
        from .errors import ScenarioError

        raise ScenarioError(f"agent = {agent}, expected 0 <= agent < {scenario.n_agents}",
                            parameter="agent", agent=agent)
    x1, x2 = np.broadcast_arrays(np.asarray(x1, float), np.asarray(x2, float))
    i = agent
    zero = np.zeros(x1.shape)

    def grid(values):  # agent i's parameter on every grid point
        return np.full(x1.shape, values[i])

    s = C.LocalInfo(
        x1=x1, x2=x2, x_d2=zero, xdot_d2=zero, p=grid(scenario.p), v=grid(scenario.v),
        w_max=grid(scenario.w_max), alpha=grid(scenario.alpha), f_hat=grid(scenario.f_hat),
        gamma=grid(scenario.gamma), lam=scenario.lam, rho1=scenario.rho[0], rho2=scenario.rho[1],
        rho3=scenario.rho[2], rho4=scenario.rho[3], beta=grid(scenario.beta), dt=scenario.dt,
    )
    w01 = np.array([0.0, 1.0]).reshape((2,) + (1,) * x1.ndim)
    qp = build_qp(controller, s, scenario.slack_weight, w01=w01)
    # the solver's own verdict (it allows for rounding where a row's bound ties an input bound)
    return solve_exact(qp)[2] == OPTIMAL


def solver_agreement(scenario: Scenario, controller: str, n_states: int, seed: int = 0) -> dict:
    """Solve the QPs of random team states with both solvers and compare the answers.

    Each state draws every agent's position and velocity uniformly within 1.1 times its
    bounds (so inside and outside the safe sets) and the leader's position and velocity at
    random; every agent's QP is then solved in closed form and by cvxpy + Clarabel.

    Parameters
    ----------
    scenario : Scenario
        Bounds, gains and graph.
    controller : str
        Which QP.
    n_states : int
        Number of random team states (each gives N agent-QPs).
    seed : int
        Seed of the random states.

    Returns
    -------
    dict
        ``controller``, ``qps`` (agent-QPs compared), ``infeasible`` (by the closed form),
        ``verdict_mismatches`` (feasible by one solver, infeasible by the other; Clarabel's
        failures excluded), ``clarabel_failures`` (neither a solution nor a certificate),
        ``max_abs_dw`` and ``max_abs_ddelta`` (over the QPs both solved).
    """
    from .control import CLARABEL_TOLERANCES, StepController
    from .qp import OPTIMAL, SOLVER_FAILURE, ClarabelQP, solve_exact

    check_controller(controller)
    rng = np.random.default_rng(seed)
    ctrl = StepController(scenario, controller)
    ref = ClarabelQP(controller, scenario.slack_weight, CLARABEL_TOLERANCES)
    qps = infeasible = mismatches = failures = 0
    max_dw = max_dd = 0.0
    peak = max(scenario.k2, 1.0)
    for _ in range(n_states):
        x1 = rng.uniform(-1.1, 1.1, scenario.n_agents) * scenario.p
        x2 = rng.uniform(-1.1, 1.1, scenario.n_agents) * scenario.v
        info = ctrl.local_info(x1, x2, rng.uniform(-4, 4), rng.uniform(-peak, peak))
        qp = build_qp(controller, info, scenario.slack_weight)
        w, delta, status, _, _ = solve_exact(qp)
        w_ref, d_ref, s_ref, _, _ = ref.solve(qp)
        failed = s_ref == SOLVER_FAILURE
        both = (status == OPTIMAL) & (s_ref == OPTIMAL)
        qps += status.size
        infeasible += int((status != OPTIMAL).sum())
        failures += int(failed.sum())
        mismatches += int(((status == OPTIMAL) != (s_ref == OPTIMAL))[~failed].sum())
        if both.any():
            max_dw = max(max_dw, float(np.abs(w - w_ref)[both].max()))
            max_dd = max(max_dd, float(np.abs(delta - d_ref)[both].max()))
    return {"controller": controller, "qps": qps, "infeasible": infeasible,
            "verdict_mismatches": mismatches, "clarabel_failures": failures,
            "max_abs_dw": max_dw, "max_abs_ddelta": max_dd}


@contextmanager
def gc_pauses():
    """Record the pauses of Python's garbage collector while the block runs.

    Wall times measured in Python include these pauses; with large results and figures in
    memory a full collection can take a tenth of a second, whatever code it interrupts.

    Yields
    ------
    list of tuple
        Filled in as the block runs: ``(generation, seconds)`` per collection.
    """
    pauses = []
    started = [0.0]

    def callback(phase, info):
        if phase == "start":
            started[0] = time.perf_counter()
        else:
            pauses.append((info["generation"], time.perf_counter() - started[0]))

    gc.callbacks.append(callback)
    try:
        yield pauses
    finally:
        gc.callbacks.remove(callback)


@contextmanager
def garbage_collector_paused():
    """Pause Python's garbage collector while the block runs, to time code without its pauses.

    The collector is switched back on afterwards if it was on before.

    Yields
    ------
    None
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _record_dir() -> Path | None:
    d = os.environ.get(RECORD_DIR_ENV)
    if not d:
        return None
    path = Path(d)
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_record(stem: str, record: dict) -> Path | None:
    """Write ``record`` as ``<stem>.json`` into the report's record directory, atomically.

    Nothing is written outside a report build (when :data:`RECORD_DIR_ENV` is unset).

    Parameters
    ----------
    stem : str
        File stem, for example ``"claim-C3"``.
    record : dict
        JSON-serialisable content.

    Returns
    -------
    Path or None
        The file written, or None outside a report build.
    """
    d = _record_dir()
    if d is None:
        return None
    path = d / f"{stem}.json"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=1, default=float))
    os.replace(tmp, path)
    return path


def safety_margins(result) -> dict:
    """How close a run came to each bound: barrier minima, excess, infeasible steps.

    The position is checked at the samples and between them: over a held period the
    acceleration is constant, so the velocity is monotone and the position is a parabola
    whose only interior extremum lies where the velocity crosses zero, at
    :math:`x_1(t_k) - x_2(t_k)^2 / (2a_k)`. Velocity and input extremes lie at the samples.
    The run keeps these maxima and minima as it goes, in every record mode (see
    :meth:`~safecbf.simulate.SimulationResult.safety_margins`); this reads them.

    Parameters
    ----------
    result : SimulationResult
        A simulation.

    Returns
    -------
    dict
        ``min_h_plus``, ``min_h_minus``, ``min_h_s`` (barrier minima over the samples),
        ``position_excess``, ``position_excess_between_samples``, ``velocity_excess``,
        ``input_excess`` (largest excess over the bound, 0 when it held) and
        ``infeasible_steps`` (agent-steps without a QP solution).
    """
    return result.safety_margins()


def record_safety(name: str, result) -> dict:
    """Record one run's :func:`safety_margins` for the report's safety table.

    Parameters
    ----------
    name : str
        The scenario's name (``"fig3"``).
    result : SimulationResult
        Its run.

    Returns
    -------
    dict
        ``scenario``, ``controller``, ``steps``, ``dt`` and the margins.
    """
    rec = {"scenario": name, "controller": result.controller, "steps": int(result.w.shape[0]),
           "dt": float(result.t[1] - result.t[0]) if result.t.size > 1 else None,
           **safety_margins(result)}
    write_record(f"safety-{name}", rec)
    return rec


def record_measurement(key: str, text: str, values: dict) -> dict:
    """Record a measurement the report quotes (for example the two solvers' agreement).

    Parameters
    ----------
    key : str
        File stem (``"solver-agreement"``).
    text : str
        The sentence the report prints, with the measured numbers.
    values : dict
        The raw numbers.

    Returns
    -------
    dict
        The record.
    """
    rec = {"key": key, "text": text, "values": values}
    write_record(f"measurement-{key}", rec)
    return rec


def record_figure(name: str, fig, caption: str) -> Path | None:
    """Save a reproduced figure as PNG for the report (only when the report runs).

    Parameters
    ----------
    name : str
        File stem (``"fig3"``).
    fig : matplotlib.figure.Figure
        The figure.
    caption : str
        The paper's caption.

    Returns
    -------
    Path or None
        The PNG written, or None outside a report build.
    """
    d = _record_dir()
    if d is None:
        return None
    path = d / f"figure-{name}.png"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fig.savefig(tmp, dpi=90, format="png")
    os.replace(tmp, path)
    write_record(f"figure-{name}", {"name": name, "caption": caption})
    return path


def record_finding(key: str, title: str, text: str, values: dict, notebook: str) -> dict:
    """Record a finding beyond the paper for the report (written only when the report runs).

    Parameters
    ----------
    key : str
        File stem.
    title : str
        One-line title.
    text : str
        What was found, with numbers.
    values : dict
        The raw numbers.
    notebook : str
        Notebook file stem.

    Returns
    -------
    dict
        The record.
    """
    rec = {"key": key, "title": title, "text": text, "values": values, "notebook": notebook}
    write_record(f"finding-{key}", rec)
    return rec


def record_study(key: str, title: str, notebook: str, text: list[str], tables: list[dict],
                 figures: list[str], values: dict) -> dict:
    """Record a study beyond the paper for the report's section "Beyond the paper".

    Every sentence in ``text`` and every cell in ``tables`` must come from what the
    notebook measured in this run; the report prints them as given, with the figures the
    notebook recorded under the names in ``figures`` (:func:`record_figure`).

    Parameters
    ----------
    key : str
        File stem (``"sampled-data"``, ``"robustness"``).
    title : str
        The study's heading.
    notebook : str
        Notebook file stem (the report links to its page).
    text : list of str
        Paragraphs, each composed from the measured numbers.
    tables : list of dict
        Each ``{"caption": str, "columns": [str, ...], "rows": [[cell, ...], ...]}``.
    figures : list of str
        Names of figures recorded with :func:`record_figure`, in the order shown.
    values : dict
        The raw numbers.

    Returns
    -------
    dict
        The record.
    """
    rec = {"key": key, "title": title, "notebook": notebook, "text": list(text),
           "tables": [dict(t) for t in tables], "figures": list(figures), "values": values}
    write_record(f"study-{key}", rec)
    return rec
