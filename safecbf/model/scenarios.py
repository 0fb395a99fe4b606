"""The paper's six simulation scenarios and scaled-up variants.

Every number carries its provenance: :data:`PROVENANCE` says, for each parameter, whether it
is printed in the paper or reconstructed by this project (the page of the paper with the
simulation setup is missing from our source), and :data:`REASONS` says why.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import scipy.sparse as sp

from ..errors import ScenarioError
from .scenario import (
    LEADER_CHECK_POINTS,
    CosineLeader,
    Scenario,
    _is_real,
    _show,
    check_memory,
    graph_components,
)

__all__ = [
    "FIGURES", "PAPER_CONTROLLER", "PROVENANCE", "REASONS", "paper", "path_adjacency",
    "random_connected_adjacency", "ring", "ring_adjacency", "star_adjacency", "vary",
    "velocity_binding",
]

#: Estimated masses m_hat (paper).
M_HAT = np.array([4.0, 6.5, 6.0, 5.5, 9.0])
#: Uncertainty bounds alpha (paper).
ALPHA = np.array([1.0, 0.39, 0.72, 0.46, 0.49])
#: Acceleration authority q_i / m_hat_i (reconstructed).
AUTHORITY = 1.5
Q = AUTHORITY * M_HAT
#: True masses such that alpha_i = q_i |1/m_i - 1/m_hat_i| (reconstructed).
M_TRUE = 1.0 / (1.0 / M_HAT - ALPHA / Q)

FIGURES = ("fig1", "fig2", "fig3", "fig4", "fig5", "fig6")
#: Which controller each figure of the paper shows.
PAPER_CONTROLLER = {"fig1": "clf", "fig2": "qp1", "fig3": "qp2", "fig4": "qp2",
                    "fig5": "qp2", "fig6": "qp2"}
CAPTIONS = {
    "fig1": "CLF-only controller: practical tracking, but the position constraint p = 3 "
            "is violated.",
    "fig2": "QP1 (exponential CBF): the QP becomes infeasible.",
    "fig3": "QP2 (braking-distance CBF), p = 3: every constraint holds; agents track only "
            "where the leader is inside [-3, 3].",
    "fig4": "QP2 with the leader's velocity and the dynamics known (the paper: continuous "
            "inputs; see claim C6 for what we measured).",
    "fig5": "QP2, p = 5: full tracking within the constraints.",
    "fig6": "QP2, p = [2, 3, 2, 4, 2]: not every agent can follow the leader, yet all stay "
            "safe.",
}

PAPER, RECON = "paper", "reconstructed"
#: Parameter -> provenance, common to the six scenarios (fig-specific entries below).
PROVENANCE = {
    "N": PAPER, "m_hat (g = 1/m_hat)": PAPER, "alpha": PAPER, "beta": PAPER, "f_hat": PAPER,
    "k1": PAPER, "k2": PAPER, "eps": PAPER, "lam": PAPER, "rho": PAPER, "p": PAPER,
    "slack_weight": PAPER,
    "q": RECON, "v": RECON, "true_mass": RECON, "adjacency": RECON, "leader_weights": RECON,
    "leader": RECON, "x1_0": RECON, "x2_0": RECON, "T": RECON, "dt": RECON,
    "leader_velocity_known": RECON, "infeasibility policy": RECON,
}
REASONS = {
    "q": "input bounds q_i = 1.5 m_hat_i (acceleration authority 1.5): not in the surviving "
         "text; chosen so that alpha_i + beta_i < q_i g_i for every agent (Theorem 2).",
    "v": "velocity bound 2.5 for every agent: not in the surviving text.",
    "true_mass": "m_i = 1/(1/m_hat_i - alpha_i/q_i), so that alpha_i is exactly the bound of "
                 "the mass-mismatch drift (the paper's Remark 1); heavier than estimated.",
    "adjacency": "undirected ring 1-2-3-4-5-1 with unit weights: the graph figure is on the "
                 "missing page.",
    "leader_weights": "only agent 1 sees the leader (a_10 = 1).",
    "leader": "x_01(t) = 4 cos(0.2 t), peak speed 0.8 <= k2 = 1.5; leaves [-3, 3] so that "
              "the position constraint conflicts with tracking.",
    "x1_0": "[-1.8, -1.4, -1.0, -0.6, -0.2]: inside every position bound.",
    "x2_0": "all agents start at rest.",
    "T": "50 s (about 1.6 leader periods).",
    "dt": "control sampled every 1 ms and held (zero-order hold); plant integrated exactly.",
    "leader_velocity_known": "Figs. 1-3, 5, 6: the followers use x_02 = 0 in xi_dot "
                             "(our reading of 'unknown leader's information'); Fig. 4: known.",
    "infeasibility policy": "when QP1 has no solution the midpoint of the empty interval, "
                            "saturated to the input bound, is applied.",
    "slack_weight": "the paper's objective weighs w^2 and delta^2 equally.",
}
#: Fig. 4 ("leader's information available and dynamics known"): the controller's gains and
#: uncertainty bounds are our reading of that sentence, not numbers from the paper.
FIG4_PROVENANCE = {"m_hat (g = 1/m_hat)": RECON, "alpha": RECON}
FIG4_REASONS = {
    "m_hat (g = 1/m_hat)": "Fig. 4, 'dynamics known': the controller uses the true masses "
                           "(g = 1/m_true) instead of the estimates.",
    "alpha": "Fig. 4, 'dynamics known': no uncertainty left, alpha = 0.",
}
#: The reconstructed variant of Fig. 3 in which the velocity bound binds (see
#: :func:`velocity_binding`): what it changes, and why.
VELOCITY_BINDING_REASONS = {
    "v": "1.0 for every agent, below the 1.05 m/s the team reaches in Fig. 3's run, so that "
         "the transient towards the leader runs into the velocity bound.",
    "rho": "rho1 = 20 (the others as in the paper): at cruising speed (u = 0) the robust "
           "term of (8) stops the speed where rho1 (v^2 - x2^2) = 2 alpha x2, which is "
           "within 5 % of v only when rho1 v >= 19.5 alpha; with rho1 = 1 and v = 2.5 agent "
           "1 (alpha = 1) could cruise at 67 % of v at most.",
}
P_BOUNDS = {"fig5": 5.0, "fig6": np.array([2.0, 3.0, 2.0, 4.0, 2.0])}


#: Memory a scenario takes per agent while it is built (parameters, their copies, graph).
BYTES_PER_AGENT = 500


def _agent_count(n) -> int:
    """Check a number of agents: an integer >= 1 (an integral float such as 1e4 is accepted)."""
    if isinstance(n, bool | np.bool_) or not isinstance(n, numbers.Real):
        raise ScenarioError(f"n = {n!r}, expected a whole number of agents >= 1", parameter="n")
    if isinstance(n, numbers.Integral):
        count = int(n)
    elif math.isfinite(n) and float(n).is_integer():
        count = int(n)
    else:
        raise ScenarioError(f"n = {n!r}, expected a whole number of agents >= 1", parameter="n")
    if count < 1:
        raise ScenarioError(f"n = {n!r}, expected at least 1 agent", parameter="n")
    return count


def ring_adjacency(n: int) -> sp.csr_array:
    """Unit-weight undirected ring 1-2-...-n-1 (a path for n = 2, a single node for n = 1).

    Parameters
    ----------
    n : int
        Number of agents.

    Returns
    -------
    scipy.sparse.csr_array, shape (n, n)

    Raises
    ------
    ScenarioError
        If ``n`` is not a whole number >= 1.
    """
    n = _agent_count(n)
    if n == 1:
        return sp.csr_array((1, 1))
    i = np.arange(n)
    return _edges_adjacency(n, i, (i + 1) % n)  # n = 2: the one edge, listed twice


def _edges_adjacency(n: int, rows, cols) -> sp.csr_array:
    """Unit-weight undirected adjacency of the edges ``rows[k] - cols[k]`` (each once)."""
    rows, cols = np.asarray(rows, dtype=int), np.asarray(cols, dtype=int)
    both_r, both_c = np.concatenate([rows, cols]), np.concatenate([cols, rows])
    adj = sp.coo_array((np.ones(both_r.size), (both_r, both_c)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # an edge listed twice (both ways) is summed: weight 1 again
    return adj


def path_adjacency(n: int) -> sp.csr_array:
    """Unit-weight undirected path 1-2-...-n (the ring without its closing edge).

    Parameters
    ----------
    n : int
        Number of agents.

    Returns
    -------
    scipy.sparse.csr_array, shape (n, n)

    Raises
    ------
    ScenarioError
        If ``n`` is not a whole number >= 1.
    """
    n = _agent_count(n)
    i = np.arange(n - 1)
    return _edges_adjacency(n, i, i + 1)


def star_adjacency(n: int, center: int = 0) -> sp.csr_array:
    """Unit-weight undirected star: agent ``center`` (zero-based) linked to every other.

    Parameters
    ----------
    n : int
        Number of agents.
    center : int
        Zero-based index of the hub.

    Returns
    -------
    scipy.sparse.csr_array, shape (n, n)

    Raises
    ------
    ScenarioError
        If ``n`` is not a whole number >= 1 or ``center`` is not an agent's index.
    """
    n = _agent_count(n)
    if (isinstance(center, bool | np.bool_) or not isinstance(center, numbers.Integral)
            or not 0 <= center < n):
        raise ScenarioError(f"center = {center!r}, expected an agent index in 0..{n - 1}",
                            parameter="center")
    others = np.array([j for j in range(n) if j != center], dtype=int)
    return _edges_adjacency(n, np.full(others.size, int(center)), others)


def random_connected_adjacency(n: int, rng, edge_probability: float = 0.5,
                               max_tries: int = 1000) -> sp.csr_array:
    """Draw a random connected unit-weight graph: G(n, edge_probability) until connected.

    Each of the ``n (n - 1) / 2`` possible edges is present with ``edge_probability``,
    independently; a disconnected draw is discarded and drawn again (so every connected
    graph with the same number of edges is equally likely).

    Parameters
    ----------
    n : int
        Number of agents.
    rng : numpy.random.Generator
        The source of randomness (the same state gives the same graph).
    edge_probability : float
        Probability of each edge, in (0, 1].
    max_tries : int
        Draws before giving up.

    Returns
    -------
    scipy.sparse.csr_array, shape (n, n)

    Raises
    ------
    ScenarioError
        If ``n`` is not a whole number >= 1, ``rng`` is not a numpy Generator,
        ``edge_probability`` is not in (0, 1], or no connected graph came out of
        ``max_tries`` draws.
    """
    n = _agent_count(n)
    if not isinstance(rng, np.random.Generator):
        raise ScenarioError(f"rng is {type(rng).__name__}, expected a numpy.random.Generator "
                            "(numpy.random.default_rng(seed))", parameter="rng")
    if (isinstance(edge_probability, bool) or not isinstance(edge_probability, numbers.Real)
            or not 0 < edge_probability <= 1):
        raise ScenarioError(f"edge_probability = {edge_probability!r}, expected a number in "
                            "(0, 1]", parameter="edge_probability")
    rows, cols = np.triu_indices(n, k=1)
    for _ in range(max_tries):
        keep = rng.random(rows.size) < edge_probability
        adj = _edges_adjacency(n, rows[keep], cols[keep])
        if graph_components(adj)[0] == 1:
            return adj
    raise ScenarioError(f"no connected graph of {n} agents in {max_tries} draws at "
                        f"edge_probability = {edge_probability:g}; expected a larger "
                        "probability", parameter="edge_probability")


def paper(name: str) -> Scenario:
    """Return one of the paper's scenarios, ``"fig1"`` ... ``"fig6"``.

    Parameters
    ----------
    name : str
        Figure name.

    Returns
    -------
    Scenario
        With ``name`` and ``provenance`` set. The controller each figure uses is
        :data:`PAPER_CONTROLLER` ``[name]``.

    Raises
    ------
    ScenarioError
        If ``name`` is not one of :data:`FIGURES`.
    """
    if not isinstance(name, str) or name not in FIGURES:
        raise ScenarioError(f"paper scenario {name!r} does not exist, expected one of {FIGURES}",
                            parameter="name")
    known = name == "fig4"
    provenance = dict(PROVENANCE)
    if known:  # Fig. 4's "dynamics known" is our reading: true masses, no uncertainty
        provenance.update(FIG4_PROVENANCE)
    return Scenario(
        adjacency=ring_adjacency(5),
        leader_weights=np.array([1.0, 0, 0, 0, 0]),
        p=P_BOUNDS.get(name, 3.0),
        v=2.5,
        q=Q,
        # Fig. 4: "dynamics known": the controller uses the true masses and alpha = 0.
        g=1.0 / (M_TRUE if known else M_HAT),
        alpha=0.0 if known else ALPHA,
        beta=0.0,
        leader=CosineLeader(4.0, 0.2),
        x1_0=np.array([-1.8, -1.4, -1.0, -0.6, -0.2]),
        x2_0=0.0,
        true_mass=M_TRUE,
        leader_velocity_known=known,
        k1=2.0, k2=1.5, eps=0.01, lam=0.1, rho=(1.0, 1.0, 1.0, 1.0), slack_weight=1.0,
        T=50.0, dt=1e-3,
        name=name,
        provenance=provenance,
    )


def velocity_binding() -> Scenario:
    """Return Fig. 3's scenario with a velocity bound that binds (a reconstructed variant).

    In the paper's figures, with the reconstructed v = 2.5, no agent comes within 5 % of its
    velocity bound, so "QP2 keeps every constraint" says little about velocity there. This
    variant lowers the bound to v = 1.0 and raises the velocity barrier's rate to rho1 = 20
    (:data:`VELOCITY_BINDING_REASONS` says why both are needed); claim C5 is judged on it
    as well as on Fig. 3.

    Returns
    -------
    Scenario
        Named ``"fig3-velocity"``; ``provenance`` marks ``v`` and ``rho`` reconstructed.
    """
    sc = paper("fig3")
    provenance = dict(sc.provenance, v=RECON, rho=RECON)
    return sc.replace(v=1.0, rho=(20.0,) + tuple(sc.rho[1:]), name="fig3-velocity",
                      provenance=provenance)


def ring(n: int, base: str = "fig3", T: float | None = None) -> Scenario:
    """Return a paper scenario scaled to ``n`` agents on a ring (benchmarks, experiments).

    The five agents' masses, uncertainty bounds and initial positions repeat cyclically;
    agent 1 alone sees the leader.

    Parameters
    ----------
    n : int
        Number of agents.
    base : str
        Paper scenario whose parameters are tiled.
    T : float, optional
        Horizon (default: the base scenario's).

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        If ``n`` is not a whole number >= 1, ``base`` is not a paper scenario, or ``T`` is
        invalid.
    """
    n = _agent_count(n)
    check_memory(BYTES_PER_AGENT * n, f"ring({n}): a scenario of {n} agents",
                 "expected fewer agents", "n")
    sc = paper(base)
    idx = np.arange(n) % 5
    lw = np.zeros(n)
    lw[0] = 1.0
    return sc.replace(
        adjacency=ring_adjacency(n), leader_weights=lw,
        p=sc.p[idx], v=sc.v[idx], q=sc.q[idx], g=sc.g[idx], alpha=sc.alpha[idx],
        beta=sc.beta[idx], f_hat=sc.f_hat[idx], x1_0=sc.x1_0[idx], x2_0=sc.x2_0[idx],
        true_mass=sc.true_mass[idx], T=sc.T if T is None else T,
        name=f"{base}-ring{n}",
    )


def vary(base: Scenario, n: int | None = None, seed: int | None = None,
         **ranges) -> list[Scenario]:
    """Scenarios around ``base``: a grid of values, or ``n`` random draws.

    >>> grid = vary(paper("fig3"), p=[2.0, 3.0], k1=[1.0, 2.0])       # 4 scenarios
    >>> draws = vary(paper("fig3"), n=100, seed=1, p=(2.0, 4.0))      # 100 scenarios

    Parameters
    ----------
    base : Scenario
        Every other parameter is taken from it.
    n : int, optional
        Number of random draws. Without it, every range must be a list of values and the
        result is their grid (every combination, the last name varying fastest).
    seed : int, optional
        Seed of the draws (``numpy.random.default_rng``): a whole number >= 0, a
        ``numpy.random.SeedSequence`` or ``Generator``, or None (fresh entropy).
    **ranges
        Scenario field -> values. For draws, a pair ``(low, high)`` of finite numbers with
        ``low <= high`` draws uniformly in it (the same number for every agent of a
        per-agent parameter), a list picks one of its values at random.

    Returns
    -------
    list of Scenario
        Named ``"<base name>-<index>"``; a combination the scenario model refuses raises.

    Raises
    ------
    ScenarioError
        If a name is not a Scenario field, a range is not a list or a (low, high) pair of
        finite numbers with ``low <= high``, ``n`` is not a whole number >= 1 or ``seed``
        not a whole number >= 0; if the scenarios would not fit in memory (the estimate
        is in the message; nothing is built); or if the scenario model refuses a
        combination (the message names the scenario and its values, then the model's
        reason).
    """
    import dataclasses
    import itertools

    if not isinstance(base, Scenario):
        raise ScenarioError(f"base is {type(base).__name__}, expected a Scenario",
                            parameter="base")
    fields = {f.name for f in dataclasses.fields(Scenario)}
    for name, values in ranges.items():
        if name not in fields:
            raise ScenarioError(f"vary: {name!r} is not a Scenario field; the fields are "
                                f"{', '.join(sorted(fields))}", parameter=name)
        if not isinstance(values, list | tuple) or not values:
            raise ScenarioError(f"vary: {name} = {values!r}, expected a list of values or a "
                                "(low, high) pair", parameter=name)
    if not (seed is None or isinstance(seed, np.random.SeedSequence | np.random.Generator)
            or (isinstance(seed, numbers.Integral) and not isinstance(seed, bool | np.bool_)
                and seed >= 0)):
        raise ScenarioError(f"vary: seed = {_show(seed)}, expected a whole number >= 0 or None",
                            parameter="seed")
    if n is None:
        for name, values in ranges.items():
            if isinstance(values, tuple):
                raise ScenarioError(f"vary: {name} = {values!r} is a (low, high) range; give "
                                    "n= to draw from it, or a list for a grid", parameter=name)
        count = math.prod(len(values) for values in ranges.values())
    else:
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ScenarioError(f"vary: n = {n!r}, expected a whole number of scenarios >= 1",
                                parameter="n")
        for name, values in ranges.items():
            if not isinstance(values, tuple):
                continue
            if len(values) != 2 or not all(_is_real(x) and math.isfinite(x) for x in values):
                raise ScenarioError(f"vary: {name} = {_show(values)}, expected (low, high): two "
                                    "finite numbers", parameter=name)
            low, high = float(values[0]), float(values[1])
            if low > high:
                raise ScenarioError(f"vary: {name} = {_show(values)}, expected (low, high) with "
                                    f"low <= high, got low {low:g} > high {high:g}",
                                    parameter=name)
            if not math.isfinite(high - low):  # numpy's uniform overflows
                raise ScenarioError(f"vary: {name} = {_show(values)}, expected (low, high) "
                                    f"with a finite width, got high - low = {high - low:g}",
                                    parameter=name)
        count = int(n)
    # Each scenario holds its arrays, its time grid (the leader is checked on it) and a few
    # kilobytes of Python objects; a sweep adds a row of about as much. Refuse before
    # building anything that cannot fit (a grid of 10^12 combinations, n = 10^12).
    steps = base.n_steps
    for field, pick in (("T", max), ("dt", min)):
        numbers_given = [float(x) for x in ranges.get(field, ())
                         if _is_real(x) and math.isfinite(x) and x > 0]
        if numbers_given:
            T = pick(numbers_given) if field == "T" else base.T
            dt = pick(numbers_given) if field == "dt" else base.dt
            steps = max(steps, int(min(T / dt, 2.0**62)))
    per_scenario = (8 * min(steps + 1, LEADER_CHECK_POINTS) + 8 * 16 * base.n_agents
                    + 12 * base.adjacency.nnz + 8192)
    what = (f"n = {count:,} scenarios" if n is not None else
            f"a grid of {count:,} scenarios ("
            + " x ".join(f"{len(v)} {k}" for k, v in ranges.items()) + ")")
    check_memory(float(count) * per_scenario,
                 f"vary: {what} of {base.n_agents} agents and {steps + 1:,} samples (about "
                 f"{per_scenario / 1e3:.0f} kB each)",
                 "expected fewer scenarios (at most about {fit}), fewer samples (a larger dt "
                 "or a shorter T), or several smaller sweeps",
                 "n" if n is not None else next(iter(ranges), "n"), unit_bytes=per_scenario)
    if n is None:
        names = list(ranges)
        combos = [dict(zip(names, combo, strict=True))
                  for combo in itertools.product(*(ranges[k] for k in names))]
    else:
        rng = np.random.default_rng(seed)
        combos = []
        for _ in range(n):
            combo = {}
            for name, values in ranges.items():
                if isinstance(values, tuple):
                    combo[name] = float(rng.uniform(float(values[0]), float(values[1])))
                else:
                    combo[name] = values[int(rng.integers(len(values)))]
            combos.append(combo)
    out = []
    for i, combo in enumerate(combos):
        try:
            out.append(base.replace(name=f"{base.name}-{i}", **combo))
        except ScenarioError as exc:  # say which combination, the values as drawn
            values = ", ".join(f"{k} = {_short(v)}" for k, v in combo.items())
            raise ScenarioError(f"vary: scenario {base.name}-{i} ({values}): {exc}",
                                parameter=exc.parameter, agent=exc.agent) from None
    return out


def _short(value) -> str:
    """Return a drawn value as a message shows it: numbers to 6 significant digits."""
    if isinstance(value, float | np.floating):
        return f"{value:.6g}"
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    return repr(value)
