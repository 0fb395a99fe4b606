"""Analysis helpers for the notebooks and the report: feasibility maps, claim records."""

from __future__ import annotations

import gc
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..control.exact import solve_exact
from ..control.problem import OPTIMAL, build_qp
from ..control.rows import check_controller
from ..model import constraints as C
from ..model.scenario import Scenario
from .records import HEADLESS_ENV, RECORD_DIR_ENV, record_dir, write_record

__all__ = [
    "HEADLESS_ENV", "RECORD_DIR_ENV", "feasible_region", "garbage_collector_paused", "gc_pauses",
    "record_figure", "record_finding", "record_measurement", "record_robustness_study",
    "record_safety", "record_sampled_data_study", "safety_margins", "solver_agreement",
    "write_record",
]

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
        from ..errors import ScenarioError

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
    from ..control.clarabel import ClarabelQP
    from ..control.exact import solve_exact
    from ..control.problem import OPTIMAL, SOLVER_FAILURE
    from ..control.step import CLARABEL_TOLERANCES, StepController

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


def safety_margins(result) -> dict:
    """How close a run came to each bound: barrier minima, excess, infeasible steps.

    The position is checked at the samples and between them: over a held period the
    acceleration is constant, so the velocity is monotone and the position is a parabola
    whose only interior extremum lies where the velocity crosses zero, at
    :math:`x_1(t_k) - x_2(t_k)^2 / (2a_k)`. Velocity and input extremes lie at the samples.
    The run keeps these maxima and minima as it goes, in every record mode (see
    :meth:`~safecbf.run.result.SimulationResult.safety_margins`); this reads them.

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
    d = record_dir()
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


def record_sampled_data_study(grids: dict, dts, t_grid: float, bounds: dict, tracking: list[dict],
                              agreement: dict, chatter: dict, chatter_dts, reversal_sources: dict,
                              reversals_wide: float, notebook: str = "07_sampled_data") -> dict:
    """Check ``qp2_sd``'s guarantee on notebook 07's runs, then record the study for the report.

    Every sentence and table cell is composed here from the measurements the notebook
    passes; nothing is measured here.

    Parameters
    ----------
    grids : dict
        ``{"QP2": grid, "qp2_sd": grid}``, each ``{(adversary, dt): margins}`` with the keys
        ``"excess"`` (largest excess over any bound) and ``"infeasible"`` (agent-steps).
    dts : array_like
        The grid's sampling periods (s).
    t_grid : float
        The grid runs' horizon (s).
    bounds : dict
        Scenario name -> :func:`safecbf.model.constraints.sampling_bound` per agent; ``"fig3"``
        is the grid's team.
    tracking : list of dict
        One row per case: ``case``, ``dt``, ``bound``, ``qp2_leader``, ``qp2_sd_leader``,
        ``qp2_reachable``, ``qp2_sd_reachable``, ``qp2_excess``, ``qp2_sd_excess``,
        ``qp2_sd_infeasible``; the first three rows are the paper's plants.
    agreement : dict
        The two solvers on ``qp2_sd``: ``qps``, ``feasible_both``, ``mismatches``,
        ``failures``, ``max_abs_dw``.
    chatter : dict
        ``{(scenario, controller, dt): {"reversals", "tv_u", "excess", "infeasible", ...}}``
        for ``scenario`` in fig3, fig4 and ``controller`` in qp2, qp2_sd.
    chatter_dts : sequence of float
        The sampling periods of ``chatter`` (1e-3 and 1e-4 among them).
    reversal_sources : dict
        Controller -> counts of Fig. 4's reversals (``total``, ``leader_outside``,
        ``braking_active``, ``median_step``) and the slopes ``G`` (and, for qp2, ``G_clf``,
        ``G_brake``) sampled at reversal states.
    reversals_wide : float
        Fig. 4's mean reversals with QP2 at 1 ms and the boundary layer ``eps = 0.1``.
    notebook : str
        The notebook's file stem.

    Returns
    -------
    dict
        The study's record (:func:`record_study`).

    Raises
    ------
    RuntimeError
        If ``qp2_sd`` left a bound or lacked a solution on a run below its bound, the solvers
        disagree, or no grid period lies below the bound.
    """
    from ..model.scenarios import paper

    dts = [float(dt) for dt in dts]
    grid_qp2, grid_sd = grids["QP2"], grids["qp2_sd"]
    adversaries = list(dict.fromkeys(a for a, _ in grid_qp2))
    team_bound = float(np.min(bounds["fig3"]))
    bad = lambda v: v["excess"] > 0 or v["infeasible"] > 0  # noqa: E731
    problems = [f"qp2_sd, {a}, dt = {dt:g}: excess {v['excess']:.3g}, {v['infeasible']} infeasible "
                "agent-steps" for (a, dt), v in grid_sd.items() if dt <= team_bound and bad(v)]
    problems += [f"qp2_sd, {r['case']}: excess {r['qp2_sd_excess']:.3g}, {r['qp2_sd_infeasible']} "
                 "infeasible agent-steps" for r in tracking
                 if r["dt"] <= r["bound"]
                 and (r["qp2_sd_excess"] > 0 or r["qp2_sd_infeasible"] > 0)]
    problems += [f"qp2_sd, {f}, dt = {dt:g}: excess {v['excess']:.3g}, {v['infeasible']} "
                 "infeasible agent-steps" for (f, c, dt), v in chatter.items()
                 if c == "qp2_sd" and dt <= float(C.sampling_bound(paper(f)).min()) and bad(v)]
    if agreement["mismatches"] or agreement["failures"] or agreement["max_abs_dw"] > 1e-6:
        problems.append(f"solvers disagree on qp2_sd: {agreement}")
    if not any(dt <= team_bound for dt in dts):
        problems.append("no grid period lies below the bound: the grid checks nothing")
    if problems:
        raise RuntimeError("qp2_sd's guarantee failed:\n" + "\n".join(problems))

    unsafe = [k for k, v in grid_qp2.items() if v["excess"] > 0]
    worst_key = max(grid_qp2, key=lambda k: grid_qp2[k]["excess"])
    worst = grid_qp2[worst_key]
    out = {dt: grid_qp2["outward", dt]["excess"] for dt in dts}
    pos = [dt for dt in dts if out[dt] > 0]
    slope = (float(np.polyfit(np.log10(pos), np.log10([out[dt] for dt in pos]), 1)[0])
             if len(pos) >= 2 else float("nan"))
    safe_dts = [dt for dt in dts if all(grid_qp2[a, dt]["excess"] == 0 for a in adversaries)]
    near = lambda target: min(dts, key=lambda dt: abs(np.log(dt / target)))  # noqa: E731
    out_1ms, out_10ms = grid_qp2["outward", near(1e-3)], grid_qp2["outward", near(1e-2)]
    sd_bad = [k for k, v in grid_sd.items() if bad(v)]
    ratio = np.array([r["qp2_sd_reachable"] / r["qp2_reachable"] for r in tracking[:3]])
    q, q_sd = reversal_sources["qp2"], reversal_sources["qp2_sd"]
    med = lambda xs: float(np.median(xs)) if len(xs) else float("nan")  # noqa: E731
    g_med, clf_med, brake_med = med(q["G"]), med(q["G_clf"]), med(q["G_brake"])
    source = ("the braking row" if abs(np.log(g_med / brake_med)) < abs(np.log(g_med / clf_med))
              else "the CLF row's boundary layer")
    share = lambda s, k: s[k] / max(s["total"], 1)  # noqa: E731
    rev = {k: v["reversals"] for k, v in chatter.items()}
    q4 = paper("fig4").q

    fmt = lambda v: "0" if not bad(v) else f"{v['excess']:.2g} ({v['infeasible']})"  # noqa: E731
    text = [
        "The paper's guarantees are for continuous time. With the input held over each sampling "
        "period "
        "and the drift chosen by an adversary inside the band the controller assumes, QP2 left "
        "a bound in "
        f"{len(unsafe)} of {len(grid_qp2)} runs of Fig. 3's team (T = {t_grid:g} s, sampling "
        "periods from "
        f"{dts[0]:g} to {dts[-1]:g} s, {len(adversaries)} adversaries). The worst excess was "
        f"{worst['excess']:.3g} ({worst_key[0]}, dt = {worst_key[1]:g} s, {worst['infeasible']} "
        "infeasible "
        f"agent-steps); under the outward drift it was {out_10ms['excess']:.2g} at 10 ms and "
        f"{out_1ms['excess']:.2g} at 1 ms, growing like dt^{slope:.2f} where it is not zero. "
        + ("No adversary made QP2 leave a bound at dt = "
           + ", ".join(f"{d:.3g}" for d in safe_dts) + " s." if safe_dts else ""),
        "The sampled-data QP2 asks that the worst end state of the held period (the drift at the "
        "edge of "
        "its band for the whole period) be brakable with 0.999 of the guaranteed deceleration "
        "inside a box "
        "shrunk by a_max dt^2/8, the largest bulge of the position between two samples. An "
        "explicit witness "
        "input proves it feasible on its safe set for every sampling period up to min(v/(a_max + "
        "2 alpha), "
        "sqrt(p/(a_max/8 + a_max + alpha + (a_max + 2 alpha)^2/(2 gamma_s)))): "
        + ", ".join(f"{np.min(b):.3f} s for {f}" for f, b in bounds.items()) + ". "
        f"On the same grid it never left a bound and never lacked a solution ({len(sd_bad)} runs "
        "with "
        "either).",
        ("It costs little or nothing in tracking here (it has no decay rate, so an agent may run "
         "up to its "
         "wall): its RMS distance to " if ratio.max() <= 1.1
         else "It costs some tracking: its RMS distance to ")
        + "the leader clipped to the box after 25 s (dt = 1 ms, the paper's plant) was "
        + ", ".join(f"{r['qp2_sd_reachable']:.3f} against QP2's {r['qp2_reachable']:.3f} "
                    f"({r['case'].split(' ')[0]})" for r in tracking[:3])
        + ". The closed-form solver and cvxpy + Clarabel (the concave conditions as a "
          "second-order-cone "
        f"program) agreed on {agreement['qps']} random agent-QPs: {agreement['feasible_both']} "
        "solved by "
        f"both with max |dw| = {agreement['max_abs_dw']:.2g}, {agreement['mismatches']} verdict "
        "mismatches.",
        ("Fig. 4's chattering is a sampling effect: "
         if rev["fig4", "qp2", 1e-4] < 0.1 * rev["fig4", "qp2", 1e-3]
         else "Fig. 4's chattering does not go away with a finer period: ")
        + f"QP2's inputs reverse {rev['fig4', 'qp2', 1e-3]:.0f} times per agent at 1 ms and "
        f"{rev['fig4', 'qp2', 1e-4]:.0f} at 0.1 ms (Fig. 3: {rev['fig3', 'qp2', 1e-3]:.0f}). At "
        "1 ms, "
        f"{share(q, 'leader_outside'):.0%} of the reversals fall while the leader is outside the "
        "box and "
        f"{share(q, 'braking_active'):.0%} with a braking row binding; the slope of the QP's "
        "input in the "
        f"agent's own velocity there has median {g_med:.3g} 1/s, closer to {source} "
        f"({brake_med:.3g} 1/s "
        f"for the braking row, {clf_med:.3g} 1/s for the boundary layer). Widening the boundary "
        "layer "
        f"tenfold (eps = 0.1) leaves {reversals_wide:.0f} reversals at 1 ms. The sampled-data QP2 "
        + ("reverses more often" if rev["fig4", "qp2_sd", 1e-3] > rev["fig4", "qp2", 1e-3]
           else "reverses less often")
        + f" in Fig. 4 ({rev['fig4', 'qp2_sd', 1e-3]:.0f} reversals per agent at 1 ms, "
        f"{rev['fig4', 'qp2_sd', 1e-4]:.0f} at 0.1 ms; {share(q_sd, 'braking_active'):.0%} of "
        "them with a "
        f"braking row binding), but in increments of median size {q_sd['median_step']:.2g} (QP2's: "
        f"{q['median_step']:.2g}; the input bounds are {q4.min():g} to {q4.max():g}): near the "
        "wall its "
        "braking bound is deadbeat, which lets a period-2 oscillation persist.",
    ]
    tables = [
        {"caption": "Largest excess over any bound (infeasible agent-steps in parentheses; "
                    f"0: neither), Fig. 3's team, T = {t_grid:g} s, by controller, adversary "
                    "and sampling period",
         "columns": ["controller", "adversary"] + [f"dt = {dt:.3g} s" for dt in dts],
         "rows": [[ctrl, a] + [fmt(g[a, dt]) for dt in dts]
                  for ctrl, g in (("QP2", grid_qp2), ("qp2_sd", grid_sd)) for a in adversaries]},
        {"caption": "Longest sampling period for which qp2_sd is guaranteed (s)",
         "columns": ["scenario", "team bound", "binding agent", "per agent"],
         "rows": [[f, f"{np.min(b):.3f}", str(int(np.argmin(b)) + 1),
                   ", ".join(f"{x:.3f}" for x in b)] for f, b in bounds.items()]},
        {"caption": "Tracking RMS after 25 s (T = 50 s, dt = 1 ms) and largest excess over any "
                    "bound",
         "columns": ["case", "QP2, from leader", "qp2_sd, from leader", "QP2, from clipped leader",
                     "qp2_sd, from clipped leader", "QP2 excess", "qp2_sd excess"],
         "rows": [[r["case"], f"{r['qp2_leader']:.3f}", f"{r['qp2_sd_leader']:.3f}",
                   f"{r['qp2_reachable']:.3f}", f"{r['qp2_sd_reachable']:.3f}",
                   f"{r['qp2_excess']:.2g}", f"{r['qp2_sd_excess']:.2g}"] for r in tracking]},
        {"caption": "Mean input reversals / mean total variation of u per agent, T = 50 s",
         "columns": ["scenario", "controller"] + [f"dt = {dt:g} s" for dt in chatter_dts],
         "rows": [[f, c] + [f"{chatter[f, c, dt]['reversals']:.0f} / "
                            f"{chatter[f, c, dt]['tv_u']:.0f}" for dt in chatter_dts]
                  for f in ("fig3", "fig4") for c in ("qp2", "qp2_sd")]},
    ]
    values = {
        "dts": dts, "T_grid": t_grid, "team_bound_fig3": team_bound,
        "bounds": {k: np.asarray(v).tolist() for k, v in bounds.items()},
        "grid_qp2": {f"{a}|{dt:g}": v for (a, dt), v in grid_qp2.items()},
        "grid_qp2_sd": {f"{a}|{dt:g}": v for (a, dt), v in grid_sd.items()},
        "outward_slope": slope, "tracking": tracking, "agreement": agreement,
        "chattering": {f"{f}|{c}|{dt:g}": v for (f, c, dt), v in chatter.items()},
        "reversal_sources": {c: {k: (v if not isinstance(v, list) else [float(x) for x in v])
                                 for k, v in s.items()} for c, s in reversal_sources.items()},
        "reversals_fig4_qp2_eps0.1": reversals_wide,
    }
    return record_study("sampled-data", "Sampled data: a held input and a bounded drift", notebook,
                        text=text, tables=tables,
                        figures=["sampled-data-excess", "sampled-data-chattering"], values=values)


def record_robustness_study(table, verdicts, summary, fig2_first: float, seed: int, workers: int,
                            n_draws: int, notebook: str = "08_robustness") -> dict:
    """Check notebook 08's robustness study, then record it for the report.

    Every sentence and table cell is composed here from the study's table, its verdicts and
    their summary (:mod:`safecbf.study.robustness`); nothing is measured here.

    Parameters
    ----------
    table : pandas.DataFrame
        :func:`safecbf.study.robustness.study`'s table (its ``attrs`` hold ``simulations`` and
        ``wall_s``).
    verdicts : pandas.DataFrame
        :func:`safecbf.study.robustness.verdicts_of` of the table.
    summary : pandas.DataFrame
        :func:`safecbf.study.robustness.summarize` of both.
    fig2_first : float
        QP1's first infeasible time in the reconstructed Fig. 2 (s).
    seed, workers, n_draws : int
        How the study was drawn and run.
    notebook : str
        The notebook's file stem.

    Returns
    -------
    dict
        The study's record (:func:`record_study`).

    Raises
    ------
    RuntimeError
        If the table does not have ``n_draws`` rows or the ledger's criteria, applied again,
        give other verdicts.
    """
    from . import claims, robustness

    rejudged = robustness.judge_table(table)
    problems = [k for k in robustness.CLAIM_KEYS if not (rejudged[k] == verdicts[k]).all()]
    if len(table) != n_draws or problems:
        raise RuntimeError(f"the study is inconsistent: {len(table)} rows, verdicts differ for "
                           f"{problems}")
    first = table["qp1_first_infeasible_time"].to_numpy(float)
    ever = np.isfinite(first)
    failed_runs = sum(int(table[f"{run}_error"].notna().sum()) for run in robustness.RUNS)
    full_min = table.attrs["wall_s"] / len(table) * 1000 / 60
    feature = robustness.FEATURE_TEXT

    def claim_sentence(key):
        s = summary.loc[key]
        where = ("it holds everywhere" if s["reproduced"] == s["scenarios"] else
                 f"its failures depend most on the {feature[s['first']]} (influence "
                 f"{s['first_influence']:.2f}) and the {feature[s['second']]} "
                 f"({s['second_influence']:.2f})")
        return (f"{key} ({claims.CLAIMS[key].statement}) is reproduced in {s['reproduced']} of "
                f"{s['scenarios']} scenarios ({s['fraction']:.1%}; partly {s['partly']}, not "
                f"reproduced {s['not reproduced']}): {s['verdict']}; {where}.")

    qp1_text = (f"QP1 becomes infeasible in {ever.sum()} of {len(table)} scenarios"
                + (f", first at a median of {np.median(first[ever]):.1f} s (from "
                   f"{first[ever].min():.2f} to {first[ever].max():.2f} s)" if ever.any() else "")
                + f"; in our reconstructed Fig. 2 first at {fig2_first:.2f} s.")
    text = [
        f"Every parameter we reconstructed was drawn anew in {len(table)} scenarios (seed {seed}), "
        f"each run {len(robustness.RUNS)} times as the claims need it: "
        f"{table.attrs['simulations']} simulations in {table.attrs['wall_s']:.0f} s on {workers} "
        f"workers, {failed_runs} of them failed. The full study of 1000 scenarios runs from the "
        f"command line (python -m safecbf robustness --draws 1000; about {full_min:.0f} min at "
        "this run's rate). Each claim was judged in each scenario by the ledger's own criterion.",
        *[claim_sentence(key) for key in robustness.CLAIM_KEYS],
        qp1_text,
        robustness.VERDICT_RULE + " " + robustness.INFLUENCE_RULE,
    ]
    rows = [[key, claims.CLAIMS[key].statement, int(s["reproduced"]), int(s["partly"]),
             int(s["not reproduced"]), int(s["error"]), f"{s['fraction']:.1%}", s["verdict"],
             f"{feature[s['first']]} ({s['first_influence']:.2f})",
             f"{feature[s['second']]} ({s['second_influence']:.2f})"]
            for key, s in summary.iterrows()]
    tables = [
        {"caption": f"Each claim over {len(table)} drawn scenarios, judged by the ledger's "
                    "criterion",
         "columns": ["claim", "statement", "reproduced", "partly", "not reproduced", "failed runs",
                     "reproduced share", "verdict", "most influential", "second"], "rows": rows},
        {"caption": "What was varied, over which range, and why",
         "columns": ["parameter", "range and reason"],
         "rows": [line.split(": ", 1) for line in robustness.range_lines()]},
    ]
    values = {"draws": len(table), "seed": seed, "simulations": table.attrs["simulations"],
              "wall_s": table.attrs["wall_s"], "failed_runs": failed_runs,
              "full_study_minutes": full_min,
              "summary": {key: {k: (v.item() if hasattr(v, "item") else v) for k, v in s.items()}
                          for key, s in summary.iterrows()},
              "qp1_first_infeasible_times": first[ever].tolist(),
              "fig2_first_infeasible_time": fig2_first,
              "thresholds": {"robust": robustness.ROBUST_AT, "most": robustness.MOST_AT},
              "influence_bins": robustness.INFLUENCE_BINS}
    return record_study("robustness", "Does each conclusion survive the reconstruction?", notebook,
                        text=text, tables=tables,
                        figures=["robustness-failures", "robustness-fractions",
                                 "robustness-qp1-first-infeasible"], values=values)
