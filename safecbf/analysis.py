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
from .qp import build_qp, check_controller
from .scenario import Scenario

__all__ = [
    "RECORD_DIR_ENV", "feasible_region", "garbage_collector_paused", "gc_pauses", "record_claim",
    "record_figure", "record_finding",
]

#: Environment variable naming the directory where notebooks write their measurements.
RECORD_DIR_ENV = "SAFECBF_RECORD_DIR"


def feasible_region(scenario: Scenario, controller: str, agent: int, x1, x2) -> np.ndarray:
    """Where the controller's CBF and input rows leave some ``w`` (any grid of states).

    The CLF row is relaxed by the slack, so feasibility depends only on the agent's own
    state and bounds, not on its neighbours.

    Parameters
    ----------
    scenario : Scenario
        Supplies the agent's bounds and rates.
    controller : {"clf", "qp1", "qp2"}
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
        rho3=scenario.rho[2], rho4=scenario.rho[3],
    )
    w01 = np.array([0.0, 1.0]).reshape((2,) + (1,) * x1.ndim)
    qp = build_qp(controller, s, scenario.slack_weight, w01=w01)
    lower, upper, rows_ok = qp.interval()
    return (lower <= upper) & rows_ok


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


def record_claim(claim: str, statement: str, measured: str, verdict: str, values: dict,
                 notebook: str, section: str) -> dict:
    """Record one claim's measurement for the report (written only when the report runs).

    Parameters
    ----------
    claim : str
        ``"C1"`` ... ``"C9"``.
    statement : str
        The paper's claim, in words.
    measured : str
        What we measured, with numbers.
    verdict : {"reproduced", "partly", "not reproduced"}
        The verdict.
    values : dict
        The raw numbers (JSON-serialisable).
    notebook : str
        Notebook file stem.
    section : str
        Anchor of the notebook section that shows it.

    Returns
    -------
    dict
        The record.
    """
    if verdict not in ("reproduced", "partly", "not reproduced"):
        raise ValueError(f"verdict = {verdict!r}, expected reproduced, partly or not reproduced")
    rec = {"claim": claim, "statement": statement, "measured": measured, "verdict": verdict,
           "values": values, "notebook": notebook, "section": section}
    d = _record_dir()
    if d is not None:
        (d / f"claim-{claim}.json").write_text(json.dumps(rec, indent=1, default=float))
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
    fig.savefig(path, dpi=90)
    (d / f"figure-{name}.json").write_text(json.dumps({"name": name, "caption": caption}))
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
    d = _record_dir()
    if d is not None:
        (d / f"finding-{key}.json").write_text(json.dumps(rec, indent=1, default=float))
    return rec
