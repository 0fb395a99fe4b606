r"""The paper's claims C1–C9 and the plane's P1–P3 as data: measurement and criterion.

A notebook measures; it never decides. It hands its numbers to :func:`record`, which judges
them by the claim's criterion, written here once as code (the claim's ``judge``) and once as
a sentence (its ``criterion``) that the report prints beside the verdict. A verdict is one
of :data:`VERDICTS`; "not reproduced" is a result like the others, recorded and shown.

Each criterion compares the measurement with the baseline the claim is about (the
unconstrained CLF-only run, the best any safe controller can do, the paper's own threshold),
with the tolerance stated in the sentence.

The plane's claims (:data:`PLANE_CLAIMS`, keys ``P1``, ``P2``, ``P3``) are ours, beyond the paper: a
team in R^2 with distance rows (``reports/mathematics.md`` §10, §11). They are kept apart from
the paper's (the report shows them in a section of their own) and judged the same way.

>>> CLAIMS["C3"].judge({"count": 12, "solver_failures": 0, "first_time": 11.6,
...                     "first_agent": 1, "agent_steps": 250000, "max_gap": 1e-3,
...                     "fallback_excess": 0.0})
'reproduced'
>>> CLAIMS["C3"].judge({"count": 0, "solver_failures": 0, "first_time": None,
...                     "first_agent": None, "agent_steps": 250000, "max_gap": 0.0,
...                     "fallback_excess": 0.0})
'not reproduced'
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from ..errors import SafeCBFError
from ..run.metrics import consensus_limits

__all__ = ["CLAIMS", "PLANE_BOUNDS", "PLANE_CLAIMS", "PLANE_RUN_KEYS", "VERDICTS", "Claim",
           "ClaimError", "consensus_limits", "format_record", "judge", "plane_run", "record",
           "rms_inside_box"]

REPRODUCED, PARTLY, NOT_REPRODUCED = "reproduced", "partly", "not reproduced"
#: The three verdicts, best first.
VERDICTS = (REPRODUCED, PARTLY, NOT_REPRODUCED)

#: C5: "tracks where the leader is inside the box" means QP2's RMS error from the leader over
#: the samples after :data:`AFTER_S` where the leader is inside the box is at most this many
#: times the unconstrained CLF-only run's over the same samples.
C5_TRACKING_FACTOR = 2.0
#: C7: with p = 5 the leader never leaves the box, so QP2 should track about as well as the
#: unconstrained CLF-only run: at most this many times its RMS error.
C7_TRACKING_FACTOR = 1.25
#: C2: "practical tracking" means an RMS error below this fraction of the error of an agent
#: that stays at the origin (the leader's own RMS).
C2_TRACKING_FRACTION = 0.25
#: C8: an agent is held back when it stays this far short of the nearer of its own bound and
#: the leader's peak |x_01|.
C8_SHORTFALL = 0.5
#: C8: "held back by its neighbours" means every agent gets within this distance of its
#: consensus limit (:func:`consensus_limits`): where its own and its neighbours' bounds let
#: it go with the leader held at its peak.
C8_REACH_TOLERANCE = 0.1
#: C9: the paper's bound on a local QP solve, in seconds.
C9_LIMIT_S = 0.05
#: Times after which tracking errors are measured (the second half of the 50 s run).
AFTER_S = 25.0


class ClaimError(SafeCBFError, ValueError):
    """A claim record is malformed: unknown claim, or a measurement without a needed value."""


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, with its measurement and its criterion.

    Attributes
    ----------
    key : str
        ``"C1"`` ... ``"C9"`` (the paper's), ``"P1"`` ... ``"P3"`` (the plane's).
    statement : str
        What the paper says (for the plane's: what we claim).
    measures : str
        What we measure, in words.
    criterion : str
        The criterion, as the sentence the ledger prints; :attr:`judge` is the same rule in
        code.
    judge : callable
        ``judge(values) -> verdict``.
    describe : callable
        ``describe(values) -> str``: the measurement in one sentence with its numbers.
    notebook : str
        The notebook (file stem) that measures it.
    section : str
        The anchor of the notebook section that shows it.
    """

    key: str
    statement: str
    measures: str
    criterion: str
    judge: Callable[[Mapping], str]
    describe: Callable[[Mapping], str]
    notebook: str
    section: str


def _three(both: bool, one: bool) -> str:
    return REPRODUCED if both else PARTLY if one else NOT_REPRODUCED


def _safe(v: Mapping) -> bool:
    """No excess over any bound (at the samples and between them), no infeasible step."""
    s = v["safety"]
    return (s["position_excess"] == 0.0 and s["position_excess_between_samples"] == 0.0
            and s["velocity_excess"] == 0.0 and s["input_excess"] == 0.0
            and s["infeasible_steps"] == 0)


#: A bound counts as exercised by a run that comes within this fraction of it (claim C5's,
#: C7's and C8's "keeps every constraint" says something about a bound only then).
EXERCISED = 0.95


def _closest_text(v: Mapping) -> str:
    """Say how close the claim's run came to each bound, and which it never approached."""
    use = v.get("bound_use")
    if not use:
        return ""
    parts = ", ".join(f"{k} {100 * use[k]:.1f} %" for k in ("position", "velocity", "input"))
    closest = max(use, key=use.get)
    idle = [k for k in ("position", "velocity", "input") if use[k] < EXERCISED]
    text = f"; closest to each bound (largest |x|/bound): {parts}, the {closest} bound closest"
    if idle:
        text += (f"; the {' and '.join(idle)} bound{'s' if len(idle) > 1 else ''} never came "
                 f"within {100 * (1 - EXERCISED):.0f} %, so this run tests "
                 f"{'them' if len(idle) > 1 else 'it'} little")
    return text


def _safety_text(s: Mapping) -> str:
    if (s["position_excess"] == s["position_excess_between_samples"] == s["velocity_excess"]
            == s["input_excess"] == 0.0):
        excess = "no excess over any bound"
    else:
        excess = (f"largest excess: position {s['position_excess']:.3g} "
                  f"({s['position_excess_between_samples']:.3g} between samples), velocity "
                  f"{s['velocity_excess']:.3g}, input {s['input_excess']:.3g}")
    return (f"{excess}, {s['infeasible_steps']} infeasible agent-steps, smallest barrier "
            f"values h+ {s['min_h_plus']:.3g}, h- {s['min_h_minus']:.3g}, h_s "
            f"{s['min_h_s']:.3g}")


# --------------------------------------------------------------------------- C1
def _judge_c1(v):
    err, bound = v["error"], v["bound"]  # ordered from the largest eps to the smallest
    within = all(e <= b for e, b in zip(err, bound, strict=True))
    shrink = all(b1 < b0 for b0, b1 in zip(bound, bound[1:], strict=False)) and \
        all(e1 < e0 for e0, e1 in zip(err, err[1:], strict=False))
    return REPRODUCED if within and shrink else PARTLY if within else NOT_REPRODUCED


def _describe_c1(v):
    pairs = "; ".join(f"eps = {e:g}: {x:.3g} (bound {b:.3g})"
                      for e, x, b in zip(v["eps"], v["error"], v["bound"], strict=True))
    return f"largest ||x~||_2 after t = {AFTER_S:g} s: {pairs}"


# --------------------------------------------------------------------------- C2
def _judge_c2(v):
    leaves = v["max_abs_x1"] > v["p"]
    tracks = v["rms"] < C2_TRACKING_FRACTION * v["rms_standing_still"]
    return _three(leaves and tracks, leaves or tracks)


def _describe_c2(v):
    return (f"max |x_i1| = {v['max_abs_x1']:.2f} against p = {v['p']:g} (agent "
            f"{v['max_agent']}); RMS error from the leader after t = {AFTER_S:g} s "
            f"{v['rms']:.3f}, against {v['rms_standing_still']:.3f} for an agent standing "
            f"still at the origin")


# --------------------------------------------------------------------------- C3
def _judge_c3(v):
    return REPRODUCED if v["count"] > 0 else NOT_REPRODUCED


def _describe_c3(v):
    if v["count"] == 0:
        return (f"no infeasible QP1 step in {v['agent_steps']} agent-steps "
                f"({v['solver_failures']} solver failures)")
    return (f"first infeasible QP1 step at t = {v['first_time']:.3f} s (agent "
            f"{v['first_agent']}); {v['count']} of {v['agent_steps']} agent-steps infeasible; "
            f"the empty interval is at most {v['max_gap']:.2g} wide (l - u); "
            + ("under the fallback input no position left the box" if v["fallback_excess"] == 0
               else f"under the fallback input a position left the box by "
                    f"{v['fallback_excess']:.3g}"))


# --------------------------------------------------------------------------- C4
def _judge_c4(v):
    qp2_ok = v["qp2_infeasible_grid"] == 0 and v["qp2_infeasible_random"] == 0
    return _three(qp2_ok and v["qp1_infeasible_in_safe_set"] > 0, qp2_ok)


def _describe_c4(v):
    return (f"QP2 infeasible at {v['qp2_infeasible_grid']} of {v['grid_states']} safe grid "
            f"states (5 agents) and at {v['qp2_infeasible_random']} of {v['random_states']} "
            f"random safe states; QP1 infeasible at {v['qp1_infeasible_in_safe_set']} of the "
            f"same safe grid states")


# --------------------------------------------------------------------------- C5
def rms_inside_box(t, leader, tracking_error, p) -> float:
    r"""Return the RMS tracking error over C5's window: the leader inside the box, late.

    The samples with :math:`t \ge` :data:`AFTER_S` and :math:`|x_{01}| \le \min_i p_i`.

    Parameters
    ----------
    t, leader : array_like, shape (K,)
        Sample times and the leader's positions.
    tracking_error : array_like, shape (K, N)
        :math:`x_{i1} - x_{01}` at the samples.
    p : float or array_like
        The position bounds.

    Returns
    -------
    float
        NaN when no sample is in the window.
    """
    import numpy as np

    t, leader = np.asarray(t, dtype=float), np.asarray(leader, dtype=float)
    window = (t >= AFTER_S) & (np.abs(leader) <= float(np.min(p)))
    err = np.asarray(tracking_error, dtype=float)[window]
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


def _judge_c5(v):
    tracks = v["rms_inside"] <= C5_TRACKING_FACTOR * v["rms_clf_inside"]
    safe = _safe(v) and all(_safe(run) for run in v.get("bound_runs", ()))
    return _three(safe and tracks, safe)


def _bound_runs_text(v: Mapping) -> str:
    """Describe the variants a claim is also judged on, each with its safety and reach."""
    return "".join(f"; on the reconstructed variant {run['name']} ({run['why']}): "
                   f"{_safety_text(run['safety'])}{_closest_text(run)}"
                   for run in v.get("bound_runs", ()))


def _describe_c5(v):
    return (f"{_safety_text(v['safety'])}{_closest_text(v)}; after t = {AFTER_S:g} s, while "
            f"the leader is "
            f"inside the box, RMS error from the leader {v['rms_inside']:.3f} against "
            f"{v['rms_clf_inside']:.3f} for the unconstrained CLF-only run "
            f"({v['rms_inside'] / v['rms_clf_inside']:.2f} times); while it is outside, "
            f"distance to the clipped leader {v['rms_outside']:.3f}; over the whole window, "
            f"distance to the clipped leader {v['rms_reachable']:.3f} against "
            f"{v['rms_clf']:.3f} for CLF-only's error from the leader{_bound_runs_text(v)}")


# --------------------------------------------------------------------------- C6
def _judge_c6(v):
    # Chattering is judged by the reversals alone: the total variation of u = w / g scales
    # with the mass the controller assumes, which Fig. 4 takes heavier (the true masses).
    return REPRODUCED if v["reversals_fig4"] < v["reversals_fig3"] else NOT_REPRODUCED


def _describe_c6(v):
    return (f"mean input reversals per agent over {v['T']:g} s: {v['reversals_fig4']:.0f} "
            f"(Fig. 4) against {v['reversals_fig3']:.0f} (Fig. 3); mean total variation of the "
            f"commanded acceleration w {v['tv_w_fig4']:.1f} against {v['tv_w_fig3']:.1f}, of u "
            f"{v['tv_u_fig4']:.1f} against {v['tv_u_fig3']:.1f}")


# --------------------------------------------------------------------------- C7
def _judge_c7(v):
    tracks = v["rms"] <= C7_TRACKING_FACTOR * v["rms_clf"]
    return _three(_safe(v) and tracks, _safe(v))


def _describe_c7(v):
    return (f"{_safety_text(v['safety'])}{_closest_text(v)}; RMS error from the leader after "
            f"t = {AFTER_S:g} s "
            f"{v['rms']:.3f}, against {v['rms_clf']:.3f} for the unconstrained CLF-only run "
            f"(which reaches |x_i1| = {v['clf_max_abs_x1']:.2f})")


# --------------------------------------------------------------------------- C8
def _shortfalls(v):
    """How far each agent stays from where it may go: its own bound or the leader's peak."""
    return [min(p, v["leader_peak"]) - r for p, r in zip(v["p"], v["reach"], strict=True)]


def _limit_gaps(v):
    """How far each agent stays short of its consensus limit (negative: beyond it)."""
    return [lim - r for lim, r in zip(v["limits"], v["reach"], strict=True)]


def _judge_c8(v):
    held_back = max(_shortfalls(v)) > C8_SHORTFALL
    by_neighbours = max(_limit_gaps(v)) <= C8_REACH_TOLERANCE
    return _three(_safe(v) and held_back and by_neighbours, _safe(v))


def _describe_c8(v):
    reach = ", ".join(f"{r:.2f}" for r in v["reach"])
    bounds = ", ".join(f"{p:g}" for p in v["p"])
    worst = max(range(len(v["reach"])), key=lambda i: _shortfalls(v)[i])
    limits = ", ".join(f"{x:.2f}" for x in v["limits"])
    gaps = _limit_gaps(v)
    far = max(range(len(gaps)), key=lambda i: gaps[i])
    return (f"{_safety_text(v['safety'])}{_closest_text(v)}; max |x_i1| per agent: {reach} "
            f"(bounds {bounds}; "
            f"the leader reaches {v['leader_peak']:.2f}); agent {worst + 1} stays "
            f"{_shortfalls(v)[worst]:.2f} short of where its own bound would let it go; "
            f"where its own and its neighbours' bounds let each go: {limits}, agent "
            f"{far + 1} the furthest from it ({gaps[far]:.3f} short)")


# --------------------------------------------------------------------------- C9
def _judge_c9(v):
    p99 = max(v["exact_p99_s"], v["clarabel_p99_s"])
    median = max(v["exact_median_s"], v["clarabel_median_s"])
    return _three(p99 < C9_LIMIT_S, median < C9_LIMIT_S)


def _describe_c9(v):
    def ms(x):
        return f"{x * 1e3:.3g} ms"

    return (f"per agent-QP, garbage collector running, on {v['machine']}: exact solver median "
            f"{ms(v['exact_median_s'])}, 99th percentile {ms(v['exact_p99_s'])}, max "
            f"{ms(v['exact_max_s'])} ({v['exact_count']} QPs); cvxpy + Clarabel median "
            f"{ms(v['clarabel_median_s'])}, 99th percentile {ms(v['clarabel_p99_s'])}, max "
            f"{ms(v['clarabel_max_s'])} ({v['clarabel_count']} QPs); the longest garbage "
            f"collection during the Clarabel run took {ms(v['longest_gc_s'])}")


_SAFE_SENTENCE = ("no excess over the position, velocity or input bound at any sample or "
                  "between samples, and no infeasible step")

#: The nine claims, in the paper's order.
CLAIMS = {c.key: c for c in [
    Claim("C1", "Theorem 1: the desired dynamics give practical consensus; the bound tends to "
          "0 as eps -> 0",
          "the largest tracking-error norm after t = 25 s under the desired dynamics, and "
          "Theorem 1's bound, for eps = 1, 0.3, 0.1, 0.03, 0.01",
          "reproduced when at every eps the error is within the bound and both the error and "
          "the bound shrink from each eps to the next smaller one; partly when within the "
          "bound without shrinking; not reproduced when the error exceeds the bound",
          _judge_c1, _describe_c1, "01_desired_dynamics", "c1"),
    Claim("C2", "Fig. 1: the CLF-only controller achieves practical tracking but violates "
          "p = 3",
          "the largest |x_i1| of the CLF-only run, and its RMS tracking error after t = 25 s",
          "reproduced when the run leaves the box (max |x_i1| > p) and tracks, with an RMS "
          f"error below {C2_TRACKING_FRACTION:g} times that of an agent standing still at the "
          "origin; partly when only one of the two holds; not reproduced when neither does",
          _judge_c2, _describe_c2, "02_clf_condition", "c2"),
    Claim("C3", "Fig. 2: with the exponential CBF, QP1 becomes infeasible",
          "infeasible QP1 agent-steps on Fig. 2's scenario (the rows' interval of w empty), "
          "when the first occurs, and how wide the gap is",
          "reproduced when at least one agent-step is infeasible (a solver failure does not "
          "count: the closed form decides); not reproduced otherwise",
          _judge_c3, _describe_c3, "04_qp1_infeasibility", "c3"),
    Claim("C4", "Theorem 2: with the modified CBF a feasible w exists at every safe state",
          "QP2's and QP1's feasibility on a dense grid of every agent's safe set "
          "{h+ > 0, h- > 0, h_s > 0} and on random safe states",
          "reproduced when QP2 is feasible at every safe state and QP1 is infeasible at some "
          "of the same states (the modified barrier makes the difference); partly when QP2 is "
          "always feasible but so is QP1; not reproduced when QP2 is infeasible at some safe "
          "state",
          _judge_c4, _describe_c4, "03_constraint_families", "c4"),
    Claim("C5", "Fig. 3: QP2 keeps all constraints; agents track only where the leader is "
          "inside [-3, 3]",
          "bound excess, barrier minima and infeasible steps of Fig. 3's run; its RMS error "
          f"from the leader after t = {AFTER_S:g} s while the leader is inside the box, against "
          "the CLF-only run's over the same samples; the same safety measurements on a "
          "reconstructed variant of it in which the velocity bound binds, because Fig. 3's "
          "run never comes near that bound",
          f"reproduced when there is {_SAFE_SENTENCE}, in Fig. 3's run and in the variant, "
          "and while the leader is inside the box "
          f"(t >= {AFTER_S:g} s) QP2 tracks it: its RMS error from the leader is at most "
          f"{C5_TRACKING_FACTOR:g} times the unconstrained CLF-only run's over the same "
          "samples; partly when safe but tracking worse; not reproduced when a bound is "
          "exceeded or a QP is infeasible",
          _judge_c5, _describe_c5, "05_qp2_safe_tracking", "c5"),
    Claim("C6", "Fig. 4: with the leader's information and the dynamics known the inputs are "
          "continuous (no chattering)",
          "how often each input reverses direction, and the inputs' total variation, in "
          "Fig. 4 against Fig. 3",
          "reproduced when Fig. 4's inputs reverse direction less often than Fig. 3's; not "
          "reproduced otherwise (the total variations are shown, not judged: u = w/g scales "
          "with the mass the controller assumes, and Fig. 4 assumes the heavier true masses)",
          _judge_c6, _describe_c6, "05_qp2_safe_tracking", "c6"),
    Claim("C7", "Fig. 5: with p = 5 the agents track the leader within the constraints",
          "bound excess and infeasible steps of Fig. 5's run, and its RMS tracking error "
          "after t = 25 s against the CLF-only run",
          f"reproduced when there is {_SAFE_SENTENCE}, and the RMS error is at most "
          f"{C7_TRACKING_FACTOR:g} times the unconstrained CLF-only run's (the leader never "
          "leaves this box, so the best safe controller tracks as well as the unconstrained "
          "one); partly when safe but tracking worse; not reproduced when unsafe",
          _judge_c7, _describe_c7, "06_position_bounds", "c7"),
    Claim("C8", "Fig. 6: with p = [2, 3, 2, 4, 2] not every agent can follow the leader, yet "
          "all stay safe",
          "bound excess and infeasible steps of Fig. 6's run, how far each agent gets, and "
          "where its own and its neighbours' bounds let it go (the box-constrained consensus "
          "with the leader at its peak)",
          f"reproduced when there is {_SAFE_SENTENCE}, some agent stays more than "
          f"{C8_SHORTFALL:g} short of the nearer of its own bound and the leader's peak, and "
          f"every agent gets within {C8_REACH_TOLERANCE:g} of where its own and its "
          "neighbours' bounds let it go (held back by its neighbours, not by standing still); "
          "partly when safe but not so; not reproduced when unsafe",
          _judge_c8, _describe_c8, "06_position_bounds", "c8"),
    Claim("C9", "The local QP solve time is below 0.05 s",
          "the distribution of wall times per agent-QP of both solvers, with Python's garbage "
          "collector running",
          "reproduced when the 99th percentile of both solvers is below 0.05 s; partly when "
          "only the median is; not reproduced when the median is not (the maximum is shown "
          "but not judged: in Python it measures the garbage collector's pauses as much as "
          "the solver)",
          _judge_c9, _describe_c9, "06_position_bounds", "c9"),
]}


# --------------------------------------------------------------------------- the plane
#: The per-axis bounds a plane run's ``bound_excess`` reports, every one judged by P1: the
#: position at the samples and exactly between them, the velocity, the input.
PLANE_BOUNDS = ("position", "position_between_samples", "velocity", "input")
#: What a plane claim reads of a run: these keys of
#: :meth:`~safecbf.run.plane.PlaneResult.summary`, and ``n_obstacles`` (the scenario's).
PLANE_RUN_KEYS = ("scenario", "controller", "on_infeasible", "n_agents", "dt", "steps",
                  "complete", "D_s", "collisions", "obstacle_hits", "min_pair_distance",
                  "min_obstacle_clearance", "bound_excess", "infeasible_agent_steps",
                  "agents_ever_infeasible", "final_formation_error_max")


def plane_run(summary: Mapping, n_obstacles: int, **more) -> dict:
    """Return what a plane claim reads of a run: :data:`PLANE_RUN_KEYS` of its summary.

    Parameters
    ----------
    summary : mapping
        :meth:`~safecbf.run.plane.PlaneResult.summary` of the run.
    n_obstacles : int
        The scenario's obstacles.
    **more
        Further measurements of the run (``infeasible_without_orthant``: its infeasible
        agent-steps whose distance rows share no closed orthant).

    Returns
    -------
    dict
    """
    return {**{k: summary[k] for k in PLANE_RUN_KEYS}, "n_obstacles": int(n_obstacles), **more}


def _plane_kept(r: Mapping) -> bool:
    """Say whether the run finished with no distance below D_s and no per-axis excess."""
    excess = r["bound_excess"]
    return (bool(r["complete"]) and r["collisions"] == 0 and r["obstacle_hits"] == 0
            and r["min_pair_distance"] >= r["D_s"] and r["min_obstacle_clearance"] >= r["D_s"]
            and all(excess[k] == 0.0 for k in PLANE_BOUNDS))


def _plane_distances(r: Mapping) -> str:
    return (f"closest pair {r['min_pair_distance']:.4f} m and closest disc surface "
            f"{r['min_obstacle_clearance']:.4f} m between samples against D_s = "
            f"{r['D_s']:g} m ({r['collisions']} pair-periods and {r['obstacle_hits']} "
            f"agent-periods below it)")


def _plane_excess(r: Mapping) -> str:
    excess = r["bound_excess"]
    if all(excess[k] == 0.0 for k in PLANE_BOUNDS):
        return "no excess over any per-axis bound, at the samples or between them"
    return ("largest excess over a per-axis bound: " + ", ".join(
        f"{k.replace('_', ' ')} {excess[k]:.3g}" for k in PLANE_BOUNDS))


def _plane_infeasible(r: Mapping) -> str:
    total = r["steps"] * r["n_agents"]
    text = (f"{r['infeasible_agent_steps']} of {total} agent-steps infeasible "
            f"(full braking applied) at {r['agents_ever_infeasible']} of the agents")
    if r.get("infeasible_without_orthant") is not None and r["infeasible_agent_steps"]:
        text += (f", {r['infeasible_without_orthant']} of them with distance rows in no common "
                 "closed orthant (where §10 proves nothing)")
    return text


def _judge_p1(v):
    if v["controller"] != "qp2":
        raise ClaimError(f"claim P1 is QP2's; the record's run is {v['controller']}'s")
    if not _plane_kept(v):
        return NOT_REPRODUCED
    return REPRODUCED if v["infeasible_agent_steps"] == 0 else PARTLY


def _describe_p1(v):
    return (f"{v['n_agents']} agents crossing {v['n_obstacles']} discs in formation, "
            f"{v['steps']} steps of {v['dt']:g} s"
            + ("" if v["complete"] else " (the run did not finish)")
            + f": {_plane_distances(v)}; {_plane_excess(v)}; {_plane_infeasible(v)}; largest "
            f"formation error at the end {v['final_formation_error_max']:.2f} m (shown, not "
            "judged)")


def _same_run(v: Mapping) -> None:
    """P2 compares two controllers on one scenario: refuse a record of two different runs."""
    a, b = v["qp1"], v["qp2"]
    differ = [k for k in ("scenario", "dt", "steps", "n_agents", "n_obstacles") if a[k] != b[k]]
    if differ or (a["controller"], b["controller"]) != ("qp1", "qp2"):
        raise ClaimError(f"claim P2 compares qp1 and qp2 on one run; the record's runs are "
                         f"{a['controller']} and {b['controller']}, differing in {differ}")


def _judge_p2(v):
    _same_run(v)
    q1, q2 = v["qp1"]["infeasible_agent_steps"], v["qp2"]["infeasible_agent_steps"]
    return REPRODUCED if q1 > 0 and q1 > q2 else PARTLY if q1 > 0 else NOT_REPRODUCED


def _describe_p2(v):
    a, b = v["qp1"], v["qp2"]
    return (f"on the same crossing ({a['n_agents']} agents, {a['n_obstacles']} discs, "
            f"{a['steps']} steps of {a['dt']:g} s), the exponential rows (D3, QP1): "
            f"{_plane_infeasible(a)}; the braking-distance rows (D1, QP2): "
            f"{b['infeasible_agent_steps']} at {b['agents_ever_infeasible']} agents; QP1's run, "
            f"shown, not judged: {_plane_distances(a)}, {_plane_excess(a)}, largest formation "
            f"error at the end {a['final_formation_error_max']:.2f} m against QP2's "
            f"{b['final_formation_error_max']:.2f} m")


def _judge_p3(v):
    if v["controller"] != "qp2_sd":
        raise ClaimError(f"claim P3 is qp2_sd's; the record's run is {v['controller']}'s")
    checked, kept = v["pair_periods_checked"], v["pair_periods_kept"]
    if not v["complete"] or checked == 0 or kept < checked:
        return NOT_REPRODUCED
    return REPRODUCED if _plane_kept(v) else PARTLY


def _describe_p3(v):
    return (f"the swap of {v['n_agents']} with qp2_sd, {v['steps']} steps of {v['dt']:g} s"
            + ("" if v["complete"] else " (the run did not finish)")
            + f": {v['pair_periods_checked']} pair-periods started with both agents' steps "
            f"feasible and in the sampled safe set, {v['pair_periods_kept']} ended in it "
            f"(smallest barrier at such an end {v['smallest_end_barrier']:.2e} m); closest "
            f"pair {v['min_pair_distance']:.4f} m between samples against D_s = {v['D_s']:g} m "
            f"({v['collisions']} pair-periods below it); {_plane_excess(v)}; "
            f"{v['infeasible_agent_steps']} of {v['steps'] * v['n_agents']} agent-steps "
            "infeasible (the policy acts there; nothing is proved)")


_PLANE_KEPT_SENTENCE = ("over the whole crossing no two agents come closer than D_s and no "
                        "agent comes closer than D_s to a disc's surface (both measured exactly "
                        "on the held motion between samples) and no per-axis position (at the "
                        "samples and between them), velocity or input bound is exceeded")

#: The plane's claims, beyond the paper (notebooks 09 and 10 measure them).
PLANE_CLAIMS = {c.key: c for c in [
    Claim("P1", "QP2 with braking-distance distance rows (D1) keeps a formation crossing an "
          "obstacle field free of collisions and inside every per-axis bound, measured exactly "
          "between samples",
          "the smallest distance between agents and to the discs' surfaces on the exact held "
          "motion between samples, the per-axis bound excess, and the infeasible agent-steps "
          "(and whether their distance rows share a closed orthant) of notebook 09's crossing",
          f"reproduced when {_PLANE_KEPT_SENTENCE}, and no agent-step is infeasible; "
          "partly when so kept but with infeasible agent-steps (full braking acted there, not "
          "the QP: where an agent's neighbours and discs share no closed orthant §10 proves no "
          "feasible input, so safety there is measured, not guaranteed); not reproduced when a "
          "distance falls below D_s, a bound is exceeded or the run does not finish",
          _judge_p1, _describe_p1, "09_plane", "team"),
    Claim("P2", "As on the line (C3, C4), the exponential distance rows (D3, QP1's family) "
          "leave a formation's QPs infeasible more often than the braking-distance rows (D1, "
          "QP2's)",
          "the infeasible agent-steps of notebook 09's crossing run again with QP1's rows, "
          "against QP2's on the same crossing; QP1's distances, excess and formation error "
          "beside",
          "reproduced when QP1 has at least one infeasible agent-step and more than QP2 on the "
          "same crossing; partly when QP1 has some but no more than QP2; not reproduced when "
          "QP1 has none (QP1's safety and tracking are shown, not judged; a record of two "
          "different runs is refused)",
          _judge_p2, _describe_p2, "09_plane", "qp1"),
    Claim("P3", "With qp2_sd's distance rows (D1 and the held period's row, §11) a pair that "
          "starts a sampling period in its sampled safe set, both agents' steps feasible, "
          "ends it there and never comes closer than D_s in between: safety between samples "
          "is proved, not only measured, wherever the steps are feasible",
          "on notebook 10's swap of 16 with qp2_sd, every pair within the sensing radius "
          "whose two agents' steps were feasible and whose sampled barrier h^s was >= 0 at a "
          "period's start: h^s at the period's end, from the run's own states; the run's "
          "collisions, bound excess and infeasible agent-steps beside",
          "reproduced when the run finishes, at least one such pair-period is checked, every "
          "one ends with h^s >= 0 (to 1e-12), and no distance falls below D_s and no "
          "per-axis bound is exceeded anywhere in the run; partly when every such "
          "pair-period ends in the set but the run collides or exceeds a bound elsewhere "
          "(after infeasible steps, where the policy acts and nothing is proved); not "
          "reproduced when one such pair-period ends outside the set, none is checked, or "
          "the run does not finish",
          _judge_p3, _describe_p3, "10_collisions", "qp2-sd"),
]}
#: Every claim, the paper's then the plane's: what :func:`judge` and :func:`record` know.
_ALL = {**CLAIMS, **PLANE_CLAIMS}


def judge(key: str, values: Mapping) -> str:
    """Judge a measurement by claim ``key``'s criterion.

    Parameters
    ----------
    key : str
        ``"C1"`` ... ``"C9"``, ``"P1"`` ... ``"P3"``.
    values : mapping
        The measurement (the keys the claim's ``judge`` reads).

    Returns
    -------
    str
        One of :data:`VERDICTS`.

    Raises
    ------
    ClaimError
        If the claim is unknown, the measurement lacks a value the criterion needs, or (P2)
        its two runs are not of one scenario.
    """
    if key not in _ALL:
        raise ClaimError(f"claim {key!r} does not exist, expected one of {list(_ALL)}")
    try:
        return _ALL[key].judge(values)
    except (KeyError, TypeError) as exc:
        raise ClaimError(f"claim {key}: the measurement lacks {exc}") from None


def _jsonable(value):
    """Plain JSON types for a measurement (numpy scalars and arrays included)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else value
    return value


def record(key: str, values: Mapping) -> dict:
    """Judge claim ``key`` on ``values`` and record it for the report.

    The record is written (as ``claim-<key>.json``) only while the report is being built;
    outside a build it is just returned, so a notebook can print it.

    Parameters
    ----------
    key : str
        ``"C1"`` ... ``"C9"``, ``"P1"`` ... ``"P3"``.
    values : mapping
        The measurement.

    Returns
    -------
    dict
        ``claim``, ``statement``, ``measures``, ``criterion``, ``measured`` (the sentence
        with the numbers), ``verdict``, ``values``, ``notebook``, ``section``.

    Raises
    ------
    ClaimError
        As :func:`judge`.
    """
    from .records import write_record

    values = _jsonable(values)
    verdict = judge(key, values)
    c = _ALL[key]
    rec = {"claim": key, "statement": c.statement, "measures": c.measures,
           "criterion": c.criterion, "measured": c.describe(values), "verdict": verdict,
           "values": values, "notebook": c.notebook, "section": c.section}
    json.dumps(rec)  # fail here, in the notebook, if something is not JSON
    write_record(f"claim-{key}", rec)
    return rec


def format_record(rec: Mapping) -> str:
    """Format a claim record as the notebook prints it: verdict, measurement, criterion.

    Parameters
    ----------
    rec : mapping
        A record returned by :func:`record`.

    Returns
    -------
    str
        Three lines.
    """
    return (f"{rec['claim']}: {rec['verdict'].upper()}\n  measured: {rec['measured']}\n"
            f"  criterion: {rec['criterion']}")
