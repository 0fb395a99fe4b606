"""Does each conclusion survive the reconstruction? Random scenarios, judged by the ledger.

The page of the paper with the simulation setup is missing, so many parameters are our
reconstruction (``provenance`` in :func:`safecbf.model.scenarios.paper`). This module draws
scenarios in which every reconstructed parameter varies over a range a reader could defend
(:data:`RANGES`, each with its reason in :data:`REASONS`), runs on each the controllers the
claims need (:data:`RUNS`) through :func:`safecbf.sweep`, and judges every claim in every
scenario with the ledger's own criterion (``safecbf.study.claims.CLAIMS[key].judge``, never a
restatement). Per claim it reports the fraction of scenarios in which the claim holds, a
verdict (:data:`VERDICT_RULE`) and which parameters matter most (:data:`INFLUENCE_RULE`).

>>> from safecbf import robustness
>>> table = robustness.study(200, seed=0, workers=2)               # doctest: +SKIP
>>> robustness.summarize(table)                                     # doctest: +SKIP

From the command line: ``python -m safecbf robustness --draws 1000 --out table.parquet``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import SafeCBFError
from ..model.scenario import CosineLeader
from . import claims

__all__ = [
    "CLAIM_KEYS", "FEATURES", "FEATURE_TEXT", "GRAPHS", "INFLUENCE_BINS", "INFLUENCE_RULE",
    "MOST_AT", "RANGES", "REASONS", "ROBUST_AT", "RUNS", "VERDICTS", "VERDICT_RULE", "Draw",
    "RobustnessError",
    "claim_values", "draw_scenarios", "influence", "judge_table", "range_lines", "run_draws",
    "study", "summarize", "summary_lines", "verdict", "verdicts_of",
]

#: Horizon of every run: the paper's 50 s, so that the claims' window ``t >= AFTER_S`` is
#: its second half, as in the ledger.
T = 50.0

#: The graphs drawn: undirected, unit weights, five agents.
GRAPHS = ("ring", "path", "star", "random")

#: What is varied, and over which range. A pair ``(low, high)`` is drawn uniformly (``dt``
#: log-uniformly), a tuple of choices with equal probability. Per-agent quantities
#: (initial states, mass mismatch, leader weights) are drawn for each agent separately.
RANGES = {
    "authority": (1.25, 3.0),
    "v": (1.5, 4.0),
    "graph": GRAPHS,
    "leader_seers": (1, 2, 3),
    "leader_weight": (0.5, 2.0),
    "amplitude": (3.3, 4.7),
    "omega": (0.1, 0.3),
    "x1_0": (-1.8, 1.8),
    "x2_0": (-1.0, 1.0),
    "mass_mismatch": (-1.0, 1.0),
    "dt": (2e-4, 2e-2),
}
#: Why each range is one a reader could defend (the notebook and the report print these).
REASONS = {
    "authority": "acceleration authority q_i/m_hat_i (g_i = 1/m_hat_i fixed, so q_i = "
                 "authority * m_hat_i), the same for every agent: from just above the largest "
                 "uncertainty bound alpha_1 = 1 (Theorem 2 needs alpha + beta < q g) to twice "
                 "the reconstructed 1.5",
    "v": "velocity bound, every agent: from the fastest leader we draw (just below k2 = 1.5) "
         "to beyond k1 + k2 = 3.5, the fastest the desired dynamics (3) ever ask for",
    "graph": "ring, path, star (hub drawn at random) or a random connected graph "
             "G(5, 1/2), unit weights: the graph figure is on the missing page",
    "leader_seers": "how many agents see the leader (which ones drawn at random): the paper "
                    "only needs one",
    "leader_weight": "the weight a_i0 of each agent that sees the leader, drawn per agent",
    "amplitude": "leader amplitude A of x_01 = A cos(omega t): it must leave the box p = 3 "
                 "(Figs. 1-3 are about that) and stay inside p = 5 (Fig. 5 is about full "
                 "tracking)",
    "omega": "leader frequency, rad/s: with A <= 4.7 the peak speed A*omega stays below "
             "k2 = 1.5 (Theorem 1 needs k2 >= the leader's speed); 0.1 gives most of a "
             "period in 50 s",
    "x1_0": "initial positions, per agent, within 90% of the tightest box (p = 2 in Fig. 6)",
    "x2_0": "initial velocities, per agent; a state whose braking barriers h_r+/h_r- are not "
            "positive in every box used is drawn again, so every run starts in its safe set",
    "mass_mismatch": "s_i in 1/m_i = g_i + s_i alpha_i/q_i, per agent: every true mass whose "
                     "drift |1/m_i - g_i| q_i stays within the bound alpha_i the controller "
                     "is robust to (the reconstruction takes s_i = -1, heavier than estimated)",
    "dt": "sampling period, log-uniform: from 5x finer to 20x coarser than the reconstructed "
          "1 ms (the theorems are for continuous time; a digital controller samples)",
}

#: The scalar features of a draw that the influence measure ranks (one column each).
FEATURES = ("authority", "v", "graph", "leader_seers", "leader_weight", "amplitude",
            "omega", "initial_offset", "initial_speed", "mass_mismatch", "dt")
FEATURE_TEXT = {
    "authority": "input authority q/m_hat", "v": "velocity bound v",
    "graph": "graph", "leader_seers": "agents that see the leader",
    "leader_weight": "mean leader weight a_i0", "amplitude": "leader amplitude A",
    "omega": "leader frequency omega", "initial_offset": "largest |x_i1(0)|",
    "initial_speed": "largest |x_i2(0)|", "mass_mismatch": "mean mass mismatch s",
    "dt": "sampling period dt",
}

#: Fig. 6's position bounds.
P_FIG6 = (2.0, 3.0, 2.0, 4.0, 2.0)
#: The runs each draw needs: name -> (controller, position bound). The CLF-only run ignores
#: the position bound, so one run (with the box p = 3 its claim C2 is about) is also the
#: unconstrained baseline of C5 and C7.
RUNS = {"clf": ("clf", 3.0), "qp1": ("qp1", 3.0), "qp2_p3": ("qp2", 3.0),
        "qp2_p5": ("qp2", 5.0), "qp2_fig6": ("qp2", P_FIG6)}
#: The claims judged per scenario, and the runs each one reads.
CLAIM_KEYS = ("C2", "C3", "C5", "C7", "C8")
CLAIM_RUNS = {"C2": ("clf",), "C3": ("qp1",), "C5": ("qp2_p3", "clf"),
              "C7": ("qp2_p5", "clf"), "C8": ("qp2_fig6",)}

ROBUST, MOST, FRAGILE = "robust", "holds in most", "fragile"
#: The three robustness verdicts, best first.
VERDICTS = (ROBUST, MOST, FRAGILE)
#: A claim is robust when it is reproduced in at least this fraction of the scenarios...
ROBUST_AT = 0.95
#: ... holds in most when in at least this fraction (and fewer than ROBUST_AT), fragile below.
MOST_AT = 0.5
VERDICT_RULE = (f"A claim is robust when the ledger's criterion finds it reproduced in at "
                f"least {ROBUST_AT:.0%} of the drawn scenarios, holds in most when in at least "
                f"{MOST_AT:.0%}, and is fragile below; a run that fails with an error counts "
                "as not reproduced.")
#: Influence measure: the number of quantile bins of a numeric parameter.
INFLUENCE_BINS = 4
INFLUENCE_RULE = (f"A parameter's influence on a claim is the largest difference in the "
                  f"claim's failure rate between the {INFLUENCE_BINS} quantile bins of the "
                  f"parameter (its categories, for a graph or a count with at most "
                  f"{INFLUENCE_BINS} values): 0 when the failures do not depend on it, 1 when "
                  "it decides them; ties go to the parameter listed first.")


class RobustnessError(SafeCBFError, ValueError):
    """Bad input to the robustness study (a count, a table, a fraction)."""


@dataclass(frozen=True)
class Draw:
    """One drawn scenario and the runs it needs.

    Attributes
    ----------
    index : int
        Position in the draw (0-based).
    parameters : dict
        The scalar features (:data:`FEATURES`) and ``n_steps``.
    runs : dict
        Run name (:data:`RUNS`) -> the validated :class:`~safecbf.Scenario` to simulate.
    """

    index: int
    parameters: dict
    runs: dict = field(repr=False)


def _count(name: str, n, minimum: int = 1) -> int:
    if isinstance(n, bool | np.bool_) or not isinstance(n, numbers.Integral) or n < minimum:
        raise RobustnessError(f"{name} = {n!r}, expected a whole number >= {minimum}")
    return int(n)


def _graph(kind: str, n: int, rng: np.random.Generator):
    from ..model.scenarios import (
        path_adjacency,
        random_connected_adjacency,
        ring_adjacency,
        star_adjacency,
    )

    if kind == "ring":
        return ring_adjacency(n)
    if kind == "path":
        return path_adjacency(n)
    if kind == "star":
        return star_adjacency(n, center=int(rng.integers(n)))
    return random_connected_adjacency(n, rng, edge_probability=0.5)


def _initial_states(rng, p_min, gamma, max_tries: int = 10_000):
    """Per agent, a state drawn in the ranges whose braking barriers are positive."""
    from ..model.constraints import braking_barriers

    lo1, hi1 = RANGES["x1_0"]
    lo2, hi2 = RANGES["x2_0"]
    x1, x2 = np.empty(p_min.size), np.empty(p_min.size)
    for i in range(p_min.size):
        for _ in range(max_tries):
            a, b = rng.uniform(lo1, hi1), rng.uniform(lo2, hi2)
            h_plus, h_minus = braking_barriers(a, b, p_min[i], gamma[i])
            if h_plus > 0 and h_minus > 0:
                x1[i], x2[i] = a, b
                break
        else:  # pragma: no cover - the ranges always leave room (x2 = 0 is inside)
            raise RobustnessError(f"agent {i + 1}: no safe initial state in {max_tries} draws")
    return x1, x2


def draw_scenarios(n: int, seed: int = 0, T: float = T) -> list[Draw]:
    """Draw ``n`` scenarios over :data:`RANGES`, reproducibly.

    Everything not in :data:`RANGES` is the paper's Fig. 3 scenario (masses m_hat, alpha,
    gains, eps, lam, rho). Each draw's runs (:data:`RUNS`) share every parameter but the
    position bound and the controller; each is validated by :class:`~safecbf.Scenario`
    (and QP1's run by QP1's own precondition).

    Parameters
    ----------
    n : int
        Number of scenarios.
    seed : int
        Seed of ``numpy.random.default_rng``: the same seed gives the same scenarios.
    T : float
        Horizon in seconds (the claims measure tracking over ``t >= claims.AFTER_S``; a
        shorter horizon is for quick tests).

    Returns
    -------
    list of Draw

    Raises
    ------
    RobustnessError
        If ``n`` is not a whole number >= 1 or ``seed`` is not a whole number >= 0.
    ScenarioError
        If ``T`` is not a valid horizon.
    """
    from ..model.scenarios import ALPHA, M_HAT, paper
    from ..run.driver import check_initial_state

    n = _count("n", n)
    seed = _count("seed", seed, minimum=0)
    rng = np.random.default_rng(seed)
    base = paper("fig3").replace(T=T)
    agents = base.n_agents
    g = 1.0 / M_HAT
    p_min = np.minimum(RUNS["qp2_p3"][1], np.asarray(P_FIG6))
    draws = []
    for k in range(n):
        authority = float(rng.uniform(*RANGES["authority"]))
        v = float(rng.uniform(*RANGES["v"]))
        kind = GRAPHS[int(rng.integers(len(GRAPHS)))]
        adjacency = _graph(kind, agents, rng)
        seers = int(RANGES["leader_seers"][int(rng.integers(len(RANGES["leader_seers"])))])
        who = rng.choice(agents, size=seers, replace=False)
        leader_weights = np.zeros(agents)
        leader_weights[who] = rng.uniform(*RANGES["leader_weight"], size=seers)
        amplitude = float(rng.uniform(*RANGES["amplitude"]))
        omega = float(rng.uniform(*RANGES["omega"]))
        s = rng.uniform(*RANGES["mass_mismatch"], size=agents)
        log_dt = rng.uniform(*np.log(RANGES["dt"]))
        dt = float(np.exp(log_dt))
        q = authority * M_HAT
        true_mass = 1.0 / (g + s * ALPHA / q)
        gamma = q * g - ALPHA  # beta = 0: the guaranteed deceleration of every box
        x1_0, x2_0 = _initial_states(rng, p_min, gamma)
        common = base.replace(
            adjacency=adjacency, leader_weights=leader_weights, v=v, q=q, g=g, alpha=ALPHA,
            leader=CosineLeader(amplitude, omega), x1_0=x1_0, x2_0=x2_0, true_mass=true_mass,
            dt=dt, name=f"robustness-{k}")
        runs = {}
        for run, (controller, p) in RUNS.items():
            runs[run] = common.replace(p=np.asarray(p, dtype=float) * np.ones(agents),
                                       name=f"robustness-{k}-{run}")
            if controller == "qp1":
                check_initial_state(runs[run], "qp1")
        parameters = {
            "authority": authority, "v": v, "graph": kind, "leader_seers": seers,
            "leader_weight": float(leader_weights[who].mean()), "amplitude": amplitude,
            "omega": omega, "initial_offset": float(np.abs(x1_0).max()),
            "initial_speed": float(np.abs(x2_0).max()), "mass_mismatch": float(s.mean()),
            "dt": dt, "n_steps": common.n_steps, "n_agents": agents,
        }
        draws.append(Draw(k, parameters, runs))
    return draws


def run_draws(draws: Sequence[Draw], workers: int | None = None,
              progress: bool | None = None, after: float | None = None):
    """Run every draw's runs with :func:`safecbf.sweep`; one row per draw.

    Parameters
    ----------
    draws : sequence of Draw
        From :func:`draw_scenarios`.
    workers : int, optional
        Local processes for the sweeps (default: every core).
    progress : bool, optional
        As for :func:`safecbf.sweep`.
    after : float, optional
        Start of the tracking window (default: :data:`safecbf.study.claims.AFTER_S`).

    Returns
    -------
    pandas.DataFrame
        ``draw``, the parameters of each draw, then each run's sweep columns
        (:data:`safecbf.run.sweeps.COLUMNS`) as ``<run>_<column>``. ``attrs["wall_s"]``: the
        time the sweeps took.

    Raises
    ------
    RobustnessError
        If ``draws`` is empty or holds anything but :class:`Draw`.
    ScenarioError
        As :func:`safecbf.sweep` (``workers``, ``after``).
    """
    import time

    import pandas as pd

    from ..run.sweeps import COLUMNS, sweep

    draws = list(draws)
    if not draws or not all(isinstance(d, Draw) for d in draws):
        raise RobustnessError("draws: expected a non-empty sequence of Draw "
                              "(safecbf.study.robustness.draw_scenarios)")
    after = claims.AFTER_S if after is None else after
    start = time.perf_counter()
    table = pd.DataFrame([{"draw": d.index, **d.parameters} for d in draws])
    by_controller: dict[str, list[str]] = {}
    for run, (controller, _) in RUNS.items():
        by_controller.setdefault(controller, []).append(run)
    columns = {}
    for controller, runs in by_controller.items():  # one sweep per controller
        scenarios = [d.runs[run] for run in runs for d in draws]
        rows = sweep(scenarios, controller=controller, workers=workers, progress=progress,
                     after=after)
        for j, run in enumerate(runs):
            part = rows.iloc[j * len(draws):(j + 1) * len(draws)].reset_index(drop=True)
            for col in COLUMNS:
                columns[f"{run}_{col}"] = part[col].to_numpy()
    table = pd.concat([table, pd.DataFrame(columns)], axis=1)
    table.attrs["wall_s"] = time.perf_counter() - start
    table.attrs["simulations"] = len(draws) * len(RUNS)
    return table


def _nan_none(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def _per_agent(value) -> np.ndarray:
    """Each agent's value: a tuple from a sweep, or its text read back from a CSV table."""
    if isinstance(value, str):
        import ast

        value = ast.literal_eval(value)
    return np.asarray(value, dtype=float)


def _safety(row: Mapping, run: str) -> dict:
    """Return a run's safety margins, named as by ``SimulationResult.safety_margins``."""
    return {"position_excess": float(row[f"{run}_max_position_excess"]),
            "position_excess_between_samples":
                float(row[f"{run}_position_excess_between_samples"]),
            "velocity_excess": float(row[f"{run}_max_velocity_excess"]),
            "input_excess": float(row[f"{run}_max_input_excess"]),
            "infeasible_steps": int(row[f"{run}_infeasible_steps"]),
            "min_h_plus": float(row[f"{run}_min_h_plus"]),
            "min_h_minus": float(row[f"{run}_min_h_minus"]),
            "min_h_s": float(row[f"{run}_min_h_s"])}


def claim_values(key: str, row: Mapping) -> dict:
    """Build the measurement claim ``key``'s criterion reads from one draw's runs.

    The same keys the claim's notebook records (see :mod:`safecbf.study.claims`); the few that
    only the sentence uses and a summary run does not keep (QP1's gap width, C5's RMS while
    the leader is outside the box) are NaN.

    Parameters
    ----------
    key : str
        One of :data:`CLAIM_KEYS`.
    row : mapping
        One row of :func:`run_draws`' table.

    Returns
    -------
    dict

    Raises
    ------
    RobustnessError
        If ``key`` is not judged per scenario, or the row lacks a run's column.
    """
    if key not in CLAIM_RUNS:
        raise RobustnessError(f"claim {key!r} is not judged per scenario, expected one of "
                              f"{list(CLAIM_KEYS)}")
    try:
        return _claim_values(key, row)
    except KeyError as exc:
        raise RobustnessError(f"claim {key}: the row lacks the column {exc}") from None


def _claim_values(key: str, row: Mapping) -> dict:
    if key == "C2":
        reach = _per_agent(row["clf_max_abs_x1"])
        return {"max_abs_x1": float(reach.max()), "p": float(np.max(RUNS["clf"][1])),
                "max_agent": int(reach.argmax()) + 1, "rms": float(row["clf_tracking_rms"]),
                "rms_standing_still": float(row["clf_standing_still_rms"])}
    if key == "C3":
        first_agent = _nan_none(float(row["qp1_first_infeasible_agent"]))
        return {"count": int(row["qp1_infeasible_steps"]),
                "solver_failures": int(row["qp1_solver_failures"]),
                "first_time": _nan_none(float(row["qp1_first_infeasible_time"])),
                "first_agent": None if first_agent is None else int(first_agent) + 1,
                "agent_steps": int(row["n_steps"]) * int(row["n_agents"]),
                "max_gap": math.nan, "fallback_excess": float(row["qp1_max_position_excess"])}
    if key == "C5":
        return {"safety": _safety(row, "qp2_p3"),
                "rms_reachable": float(row["qp2_p3_reachable_tracking_rms"]),
                "rms_clf": float(row["clf_tracking_rms"]),
                "rms_inside": float(row["qp2_p3_inside_tracking_rms"]),
                "rms_clf_inside": float(row["clf_inside_tracking_rms"]),
                "rms_outside": math.nan}
    if key == "C7":
        return {"safety": _safety(row, "qp2_p5"), "rms": float(row["qp2_p5_tracking_rms"]),
                "rms_clf": float(row["clf_tracking_rms"]),
                "clf_max_abs_x1": float(_per_agent(row["clf_max_abs_x1"]).max())}
    return {"safety": _safety(row, "qp2_fig6"),
            "reach": _per_agent(row["qp2_fig6_max_abs_x1"]).tolist(), "p": list(P_FIG6),
            "leader_peak": float(row["qp2_fig6_leader_peak"]),
            "limits": _per_agent(row["qp2_fig6_consensus_limits"]).tolist()}


def judge_table(table):
    """Judge every claim of :data:`CLAIM_KEYS` in every draw, by the ledger's criterion.

    Parameters
    ----------
    table : pandas.DataFrame
        From :func:`run_draws`.

    Returns
    -------
    pandas.DataFrame
        One column per claim: the verdict of ``safecbf.study.claims.CLAIMS[key].judge`` on
        :func:`claim_values`, or ``"error"`` where a run the claim reads failed.

    Raises
    ------
    RobustnessError
        If the table lacks a run's column.
    """
    import pandas as pd

    out = {key: [] for key in CLAIM_KEYS}
    for _, row in table.iterrows():
        for key in CLAIM_KEYS:
            failed = any(_error(row, run) for run in CLAIM_RUNS[key])
            out[key].append("error" if failed else
                            claims.CLAIMS[key].judge(claim_values(key, row)))
    return pd.DataFrame(out, index=table.index)


def _error(row: Mapping, run: str) -> bool:
    try:
        err = row[f"{run}_error"]
    except KeyError:
        raise RobustnessError(f"the table lacks the column '{run}_error'") from None
    return err is not None and not (isinstance(err, float) and math.isnan(err))


def verdict(fraction: float) -> str:
    """Return the robustness verdict of a claim reproduced in ``fraction`` of the scenarios.

    Parameters
    ----------
    fraction : float
        In [0, 1].

    Returns
    -------
    str
        One of :data:`VERDICTS`, by :data:`VERDICT_RULE`.

    Raises
    ------
    RobustnessError
        If ``fraction`` is not a number in [0, 1].
    """
    if (isinstance(fraction, bool | np.bool_) or not isinstance(fraction, numbers.Real)
            or not 0.0 <= fraction <= 1.0):
        raise RobustnessError(f"fraction = {fraction!r}, expected a number in [0, 1]")
    return ROBUST if fraction >= ROBUST_AT else MOST if fraction >= MOST_AT else FRAGILE


def influence(features, fails, bins: int = INFLUENCE_BINS):
    """Rank parameters by :data:`INFLUENCE_RULE`: the spread of the failure rate over bins.

    Parameters
    ----------
    features : pandas.DataFrame
        One column per parameter, one row per scenario.
    fails : array_like of bool
        Whether the claim failed in each scenario.
    bins : int
        Quantile bins of a numeric parameter (one with at most ``bins`` distinct values,
        or a non-numeric one, is binned by its values).

    Returns
    -------
    pandas.Series
        Parameter -> influence in [0, 1], largest first (ties in the columns' order).

    Raises
    ------
    RobustnessError
        If ``fails`` does not have one entry per row, or ``bins`` is not a whole number >= 2.
    """
    import pandas as pd

    bins = _count("bins", bins, minimum=2)
    fails = np.asarray(fails, dtype=bool)
    if fails.ndim != 1 or fails.size != len(features):
        raise RobustnessError(f"fails has shape {fails.shape}, expected ({len(features)},): "
                              "one entry per scenario")
    out = {}
    for name in features.columns:
        col = features[name]
        if not pd.api.types.is_numeric_dtype(col) or col.nunique() <= bins:
            groups = col.astype(str)
        else:
            groups = pd.qcut(col.rank(method="first"), bins, labels=False)
        rates = pd.Series(fails, index=features.index).groupby(groups).mean()
        out[name] = float(rates.max() - rates.min()) if len(rates) > 1 else 0.0
    series = pd.Series(out)
    order = sorted(range(len(series)), key=lambda i: (-series.iloc[i], i))
    return series.iloc[order]


def summarize(table, verdicts=None):
    """Per claim: how often it holds, the robustness verdict, the two most influential.

    Parameters
    ----------
    table : pandas.DataFrame
        From :func:`run_draws` (or :func:`study`).
    verdicts : pandas.DataFrame, optional
        From :func:`judge_table` (default: judged now).

    Returns
    -------
    pandas.DataFrame
        Index: the claims; columns ``scenarios``, ``reproduced``, ``partly``,
        ``not reproduced``, ``error``, ``fraction`` (reproduced / scenarios), ``verdict``,
        ``first``, ``first_influence``, ``second``, ``second_influence``.

    Raises
    ------
    RobustnessError
        As :func:`judge_table`.
    """
    import pandas as pd

    verdicts = judge_table(table) if verdicts is None else verdicts
    features = table[list(FEATURES)]
    rows = {}
    for key in CLAIM_KEYS:
        v = verdicts[key]
        n = len(v)
        fraction = float((v == claims.REPRODUCED).mean()) if n else 0.0
        ranked = influence(features, (v != claims.REPRODUCED).to_numpy())
        rows[key] = {"scenarios": n, **{name: int((v == name).sum()) for name in
                                        (*claims.VERDICTS, "error")},
                     "fraction": fraction, "verdict": verdict(fraction),
                     "first": ranked.index[0], "first_influence": float(ranked.iloc[0]),
                     "second": ranked.index[1], "second_influence": float(ranked.iloc[1])}
    return pd.DataFrame.from_dict(rows, orient="index")


def study(n: int, seed: int = 0, workers: int | None = None, progress: bool | None = None,
          T: float = T, after: float | None = None):
    """Draw ``n`` scenarios, run them, judge every claim: the study in one call.

    Parameters
    ----------
    n : int
        Number of scenarios (each needs len(:data:`RUNS`) simulations).
    seed : int
        Seed of the draws.
    workers : int, optional
        Local processes (default: every core).
    progress : bool, optional
        As for :func:`safecbf.sweep`.
    T : float
        Horizon (default 50 s, the paper's).
    after : float, optional
        Start of the tracking window (default :data:`safecbf.study.claims.AFTER_S`); must be
        below ``T``.

    Returns
    -------
    pandas.DataFrame
        :func:`run_draws`' table with one verdict column per claim (``verdict_C2``, ...).

    Raises
    ------
    RobustnessError
        If ``n`` or ``seed`` is invalid, or the tracking window starts at or after ``T``.
    ScenarioError
        If ``T`` or ``workers`` is invalid.
    """
    after = claims.AFTER_S if after is None else after
    if not isinstance(after, numbers.Real) or not isinstance(T, numbers.Real) or after >= T:
        raise RobustnessError(f"after = {after!r} with T = {T!r}: the tracking window "
                              "t >= after must start before the horizon T")
    table = run_draws(draw_scenarios(n, seed=seed, T=T), workers=workers, progress=progress,
                      after=after)
    verdicts = judge_table(table)
    for key in CLAIM_KEYS:
        table[f"verdict_{key}"] = verdicts[key].to_numpy()
    table.attrs.update(seed=seed, T=T, after=after)
    return table


def verdicts_of(table):
    """Return the verdict columns of a :func:`study` table, named by claim.

    Parameters
    ----------
    table : pandas.DataFrame
        From :func:`study`.

    Returns
    -------
    pandas.DataFrame

    Raises
    ------
    RobustnessError
        If the table has no verdict columns (judge a :func:`run_draws` table with
        :func:`judge_table`).
    """
    missing = [k for k in CLAIM_KEYS if f"verdict_{k}" not in table.columns]
    if missing:
        raise RobustnessError(f"the table has no verdict column for {missing}; expected a "
                              "table from safecbf.study.robustness.study")
    return table[[f"verdict_{k}" for k in CLAIM_KEYS]].set_axis(list(CLAIM_KEYS), axis=1)


def range_lines() -> list[str]:
    """One line per varied parameter: its range and the reason it is defensible.

    Returns
    -------
    list of str
    """
    lines = []
    for name, values in RANGES.items():
        if isinstance(values[0], str) or name == "leader_seers":
            shown = "one of " + ", ".join(str(v) for v in values)
        elif name == "dt":
            shown = f"log-uniform in [{values[0]:g}, {values[1]:g}] s"
        else:
            shown = f"uniform in [{values[0]:g}, {values[1]:g}]"
        lines.append(f"{name}: {shown}: {REASONS[name]}")
    return lines


def summary_lines(summary) -> list[str]:
    """Return the per-claim lines the notebook and the command line print.

    Parameters
    ----------
    summary : pandas.DataFrame
        From :func:`summarize`.

    Returns
    -------
    list of str
    """
    lines = []
    for key, r in summary.iterrows():
        lines.append(
            f"{key}: {r['verdict'].upper()}: reproduced in {r['reproduced']} of "
            f"{r['scenarios']} scenarios ({r['fraction']:.1%}; partly {r['partly']}, not "
            f"reproduced {r['not reproduced']}, failed runs {r['error']}); most influential: "
            f"{FEATURE_TEXT[r['first']]} ({r['first_influence']:.2f}), "
            f"{FEATURE_TEXT[r['second']]} ({r['second_influence']:.2f})")
    return lines

