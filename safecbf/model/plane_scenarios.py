r"""Teams in the plane, with provenance: an antipodal swap, an obstacle field, a random team.

Beyond the paper (issue 26): every number here is ours, so :data:`PLANE_PROVENANCE` marks
each parameter ``"reconstructed"`` and :data:`PLANE_REASONS` says why it was chosen, as
:mod:`safecbf.model.scenarios` does for the paper's scenarios. The agents share the bounds
:data:`AGENT` (per axis): the authority, the uncertainty and the velocity bound give
:math:`\gamma_i = q_i g_i - \alpha_i - \beta_i = 1.4`, and the sensing radius is chosen so
that a neighbour or obstacle entering it is already in its braking-distance safe set
(:func:`entry_radius`).
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from ..errors import ScenarioError
from .plane import LineLeader, PlaneScenario, StillLeader
from .scenarios import RECON, ring_adjacency

__all__ = ["AGENT", "PLANE_PROVENANCE", "PLANE_REASONS", "antipodal_swap", "entry_radius",
           "obstacle_field", "random_team"]

#: Bounds and gains every agent of these scenarios shares (per axis where a bound).
AGENT = {"v": 1.0, "q": 1.5, "g": 1.0, "alpha": 0.1, "beta": 0.0, "k1": 0.5, "k2": 0.5,
         "eps": 0.1, "lam": 0.1, "rho": (1.0, 1.0, 1.0, 1.0), "slack_weight": 1.0}
#: Safety distance between centres and from a surface [m].
D_S = 0.2

PLANE_PROVENANCE = {name: RECON for name in (
    "N", "geometry", "offsets", "leader", "adjacency", "leader_weights", "v", "q", "g",
    "alpha", "beta", "k1", "k2", "eps", "lam", "rho", "slack_weight", "D_s",
    "sensing_radius", "obstacles", "T", "dt")}
PLANE_REASONS = {
    "N": "the issue's sizes: a swap of 64 agents (16 in the tests), a formation of 32, a "
         "random team of 10^4 (10^2 and 10^3 in the bench beside it, fewer in the tests).",
    "geometry": "swap: agents evenly on a circle whose arc between two is 0.5 m (at least "
                "3 m of radius); field: a 4 x 8 grid 0.6 m apart; random team: a square "
                "lattice 1.2 m apart, each point moved by up to 0.35 m per axis (seeded), so "
                "that the density is bounded (about 0.7 agents per m^2, some 7 within the "
                "sensing radius) and no two start closer than 0.5 m > D_s, centred on the "
                "origin.",
    "offsets": "swap: each agent's target is its antipode turned by 0.1 rad, so that the "
               "team does not meet in one symmetric jam at the centre (a braking-distance "
               "QP has no way out of a perfectly symmetric deadlock); field: the grid; "
               "random team: its start plus a displacement drawn uniformly in a disc of "
               "1.5 m (seeded), so that every agent heads for a place near another's and "
               "neighbours cross paths: their distance rows are active all over the team, "
               "not only at one jam.",
    "leader": "swap: still at the origin (the offsets are the targets); field and random "
              "team: a straight line at 0.3 m/s (the team drifts as it shuffles).",
    "adjacency": "a ring over the team (the graph must be connected); the random team's "
                 "ring follows its lattice row by row, so its links are short.",
    "leader_weights": "every agent sees the leader (a_i0 = 1): the formation is anchored.",
    "v": "1 m/s per axis.",
    "q": "1.5 per axis with g = 1: authority 1.5 m/s^2, as the paper's scenarios have.",
    "g": "1: the model's gain.",
    "alpha": "0.1 m/s^2 of unknown drift per axis, kept by the robust terms.",
    "beta": "no known drift.",
    "k1": "0.5, k2 = 0.5: a desired speed of at most 1 m/s per axis, the velocity bound.",
    "k2": "0.5 >= the leader's 0.3 m/s (Theorem 1).",
    "eps": "0.1: a boundary layer wide enough for a team that stops near its targets.",
    "lam": "as the paper (0.1).",
    "rho": "as the paper (1, 1, 1, 1).",
    "slack_weight": "as the paper (1).",
    "D_s": "0.2 m between centres and from a surface.",
    "sensing_radius": "D_s + V^2/(2 Gamma) + 0.2 m with V = sqrt(m)(v_i + v_j): a "
                      "neighbour entering it is inside its braking-distance safe set "
                      "(entry_radius).",
    "obstacles": "field: discs of radius 0.3-0.5 m on the leader's path, drawn with seed 7 "
                 "and kept 1.2 m apart (surface to surface) and off the start.",
    "T": "swap: 25 s (the swap takes about 15); field: the leader's crossing, 14 m at 0.3 m/s; "
         "random team: 10 s, long enough for every agent to reach its place (1.5 m at most, "
         "at up to 1 m/s per axis).",
    "dt": "1 ms, as the paper's scenarios; the bench also runs 10 ms; the random team 10 ms "
          "(10^4 agents: the bench's 1000 steps are the 10 s).",
}


def entry_radius(gamma: float, speed: float, D_s: float, margin: float = 0.2) -> float:
    r"""Return a sensing radius at whose edge every braking-distance barrier is positive.

    :math:`h_{ij} = \sqrt{2\Gamma(\|\Delta p\| - D)} + \sigma \ge \sqrt{2\Gamma(R_s - D)} - V`
    at :math:`\|\Delta p\| = R_s`, which is positive once :math:`R_s > D + V^2/(2\Gamma)`:
    a neighbour (:math:`\Gamma = \gamma_i + \gamma_j`, :math:`V = \sqrt m(v_i + v_j)`) or an
    obstacle (:math:`\Gamma = \gamma_i`, :math:`V = \sqrt m\,v_i`, :math:`D = r + D_s`)
    entering the radius is already in its safe set, so the row that appears is one the QP
    can keep (mathematics §11).

    Parameters
    ----------
    gamma : float
        :math:`\Gamma`.
    speed : float
        :math:`V`.
    D_s : float
        The distance kept.
    margin : float
        Added to the bound.

    Returns
    -------
    float
    """
    return D_s + speed * speed / (2.0 * gamma) + margin


def _count(name, n, smallest):
    if (isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < smallest):
        raise ScenarioError(f"{name}: got {n!r}, expected a whole number >= {smallest}",
                            parameter=name)
    return int(n)


def _sensing(m: int) -> float:
    gamma = AGENT["q"] * AGENT["g"] - AGENT["alpha"] - AGENT["beta"]
    return entry_radius(2 * gamma, math.sqrt(m) * 2 * AGENT["v"], D_S)


#: :func:`narrow_gap`'s parameters, every one ours (its own reasons, :data:`GAP_REASONS`).
GAP_PROVENANCE = {name: RECON for name in (
    "N", "geometry", "offsets", "ordering", "leader", "wall", "gap", "adjacency",
    "leader_weights", "p", "v", "q", "g", "alpha", "beta", "k1", "k2", "eps", "lam", "rho",
    "slack_weight", "D_s", "sensing_radius", "T", "dt")}
GAP_REASONS = {
    "N": "16 agents (the tests run 16, and 8 for the geometry and the centralized QP's "
         "states): four ranks of a block, a column long enough that the agents queue at "
         "the gap.",
    "geometry": "the team starts at rest as a block of 4 rows 0.6 m apart (1.8 m wide "
                "between the outer centres), left of a wall across the plane at x = 0.",
    "offsets": "a column along the direction of travel, 0.6 m between slots, its front at "
               "the leader: every slot passes through the middle of the gap. Each agent "
               "solves its own QP and a braking-distance row only ever slows it, so nothing "
               "in the controller decides who goes first when two agents arrive at the gap "
               "abreast (two such agents brake each other to a standstill); the formation "
               "decides it instead, and the team re-forms from its block into the column "
               "before the front reaches the wall.",
    "ordering": "slots are given front to back in the block's order front to back and, "
                "within a rank of the block, from the middle outwards (|y| first, then y), "
                "so that the agents that reach y = 0 soonest take the earlier slots and "
                "paths cross as little as possible.",
    "leader": "a straight line at 0.3 m/s along the x axis from x = -6 m, the column's "
              "front 6 m left of the wall: the column has formed (within about 15 s in the "
              "runs, every agent within 0.06 m of y = 0) before its front arrives at 20 s.",
    "wall": "discs of radius 0.25 m with centres 0.4 m apart on x = 0 (neighbouring discs "
            "overlap, so no agent can slip between them; Corollary 10.3's spacing does not "
            "hold, nothing of it is claimed) from the gap's edge to past the position bound "
            "|y| <= 3 m, so that the gap is the only way through inside the box.",
    "gap": "0.55 m between the surfaces of the two discs beside it: with D_s = 0.2 m kept "
           "from each, the centres pass within a lane 0.15 m wide, less than D_s, so two "
           "agents cannot pass abreast, and the block (1.8 m) cannot pass as it starts.",
    "adjacency": "a ring over the team (the graph must be connected).",
    "leader_weights": "every agent sees the leader (a_i0 = 1): the formation is anchored.",
    "p": "per-axis position bounds 0.6 (N - 1) + 7 m along the corridor (16 m for 16 "
         "agents: the column's last slot at the start and its front at the end, with room) "
         "and 3 m across it, the wall reaching past the latter.",
    "v": "1 m/s per axis, as the other plane scenarios.",
    "q": "1.5 per axis with g = 1, as the other plane scenarios.",
    "g": "1: the model's gain.",
    "alpha": "0.1 m/s^2 of unknown drift per axis, as the other plane scenarios.",
    "beta": "no known drift.",
    "k1": "0.5, k2 = 0.5, as the other plane scenarios.",
    "k2": "0.5 >= the leader's 0.3 m/s (Theorem 1).",
    "eps": "0.1, as the other plane scenarios.",
    "lam": "as the paper (0.1).",
    "rho": "as the paper (1, 1, 1, 1).",
    "slack_weight": "as the paper (1).",
    "D_s": "0.2 m between centres and from a surface, as the other plane scenarios.",
    "sensing_radius": "entry_radius, as the other plane scenarios (1.83 m).",
    "T": "the leader's 6 m to the wall, the column's length and 3 m beyond, at 0.3 m/s "
         "(16 agents: 60 s).",
    "dt": "1 ms, as the paper's scenarios; the tests and the bench run 10 ms.",
}


def narrow_gap(n: int = 16, dt: float = 1e-3, T: float | None = None,
               gap: float = 0.55) -> PlaneScenario:
    """Return a block of ``n`` agents crossing a wall of discs through a gap, in a column.

    The corridor with a narrow gap of issue 26: the team starts as a block of 4 rows left of
    a wall at x = 0 made of overlapping discs, with one gap (``gap`` between the two discs'
    surfaces) narrower than two agents abreast need; its formation is a column behind the
    leader, which walks through the gap (:data:`GAP_REASONS` says why each number).

    Measured (tests/test_plane_gap.py, QP2, least violation, dt = 10 ms): 16 agents all
    through, no collision or obstacle hit between samples, closest surface 0.236 m, no
    infeasible agent-step; the same team keeping its block as the formation stays safe but
    deadlocks, 8 of 16 left of the wall at the end, with 4 374 infeasible agent-steps.

    Parameters
    ----------
    n : int
        Agents, a multiple of 4 (a block of 4 rows and ``n // 4`` ranks).
    dt : float
        Sampling period.
    T : float, optional
        Horizon; default until the column's last slot is 3 m past the wall.
    gap : float
        Distance between the surfaces of the two discs beside the gap [m], more than
        ``2 D_s`` (else no centre can pass).

    Returns
    -------
    PlaneScenario
        Named ``"gap-{n}"``, every parameter marked reconstructed (:data:`GAP_PROVENANCE`).
    """
    n = _count("n", n, 4)
    if n % 4:
        raise ScenarioError(f"n: got {n}, expected a multiple of 4 (a block of 4 rows)",
                            parameter="n")
    if isinstance(gap, bool) or not isinstance(gap, numbers.Real) or not (
            math.isfinite(gap) and gap > 2 * D_S):
        raise ScenarioError(f"gap: got {gap!r}, expected a number > 2 D_s = {2 * D_S:g} m "
                            "(else no centre can pass)", parameter="gap")
    spacing, radius, pitch, width = 0.6, 0.25, 0.4, 3.0
    start_x, speed = -6.0, 0.3
    ranks = n // 4
    slots = np.column_stack([-spacing * np.arange(n), np.zeros(n)])
    # the block: ranks front to back, 4 rows; centred on the column's middle
    middle = start_x - spacing * (n - 1) / 2
    bx, by = np.meshgrid(middle + (np.arange(ranks)[::-1] - (ranks - 1) / 2) * spacing,
                         (np.arange(4) - 1.5) * spacing, indexing="ij")
    block = np.column_stack([bx.ravel(), by.ravel()])
    order = np.lexsort((block[:, 1], np.abs(block[:, 1]), -block[:, 0]))
    start = block[order]  # agent k starts at the k-th block position and takes slot k
    edge = gap / 2 + radius  # the first disc's centre beside the gap
    ys = edge + pitch * np.arange(int(math.ceil((width + radius + D_S - edge) / pitch)) + 1)
    wall = np.vstack([np.column_stack([np.zeros_like(ys), ys]),
                      np.column_stack([np.zeros_like(ys), -ys])])
    length = -start_x + spacing * (n - 1) + 3.0
    return PlaneScenario(
        adjacency=ring_adjacency(n), leader_weights=1.0, x1_0=start, x2_0=0.0,
        leader=LineLeader([start_x, 0.0], [speed, 0.0]), offsets=slots,
        p=np.array([spacing * (n - 1) + 7.0, width]) * np.ones((n, 2)), obstacles=wall,
        radii=radius, D_s=D_S,
        sensing_radius=_sensing(2), T=length / speed if T is None else T, dt=dt,
        name=f"gap-{n}", provenance=dict(GAP_PROVENANCE), **AGENT)


__all__ += ["GAP_PROVENANCE", "GAP_REASONS", "narrow_gap"]


def antipodal_swap(n: int = 64, dt: float = 1e-3, T: float = 25.0) -> PlaneScenario:
    """Return the antipodal swap: ``n`` agents on a circle, each going to the opposite point.

    Parameters
    ----------
    n : int
        Agents (at least 2).
    dt, T : float
        Sampling period and horizon.

    Returns
    -------
    PlaneScenario
        Named ``"swap-{n}"``, every parameter marked reconstructed (:data:`PLANE_REASONS`).
    """
    n = _count("n", n, 2)
    radius = max(3.0, 0.5 * n / (2 * math.pi))
    theta = 2 * math.pi * np.arange(n) / n
    start = radius * np.column_stack([np.cos(theta), np.sin(theta)])
    turned = theta + math.pi + 0.1
    target = radius * np.column_stack([np.cos(turned), np.sin(turned)])
    return PlaneScenario(
        adjacency=ring_adjacency(n), leader_weights=1.0, x1_0=start, x2_0=0.0,
        leader=StillLeader([0.0, 0.0]), offsets=target, p=radius + 1.0, D_s=D_S,
        sensing_radius=_sensing(2), T=T, dt=dt, name=f"swap-{n}",
        provenance=dict(PLANE_PROVENANCE), **AGENT)


def obstacle_field(n: int = 32, dt: float = 1e-3, T: float | None = None,
                   n_obstacles: int = 8) -> PlaneScenario:
    """Return a formation of ``n`` agents (a grid of 4 rows) crossing a field of discs.

    Parameters
    ----------
    n : int
        Agents, a multiple of 4 (a grid of 4 rows and ``n // 4`` columns).
    dt : float
        Sampling period.
    T : float, optional
        Horizon; default the leader's crossing (14 m at 0.3 m/s, about 46.7 s).
    n_obstacles : int
        Discs drawn on the path.

    Returns
    -------
    PlaneScenario
        Named ``"field-{n}"``, every parameter marked reconstructed.
    """
    n = _count("n", n, 4)
    if n % 4:
        raise ScenarioError(f"n: got {n}, expected a multiple of 4 (a grid of 4 rows)",
                            parameter="n")
    n_obstacles = _count("n_obstacles", n_obstacles, 0)
    cols = n // 4
    spacing = 0.6
    gx, gy = np.meshgrid((np.arange(cols) - (cols - 1) / 2) * spacing,
                         (np.arange(4) - 1.5) * spacing)
    offsets = np.column_stack([gx.ravel(), gy.ravel()])
    start_x, speed, length = -7.0, 0.3, 14.0
    width = (cols - 1) * spacing / 2
    rng = np.random.default_rng(7)
    centres, radii = [], []
    for _ in range(10_000):
        if len(centres) == n_obstacles:
            break
        c = np.array([rng.uniform(start_x + width + 2.5, start_x + length), rng.uniform(-1.8,
                                                                                        1.8)])
        r = float(rng.uniform(0.3, 0.5))
        if all(np.linalg.norm(c - o) > r + ro + 1.2 for o, ro in zip(centres, radii,
                                                                     strict=True)):
            centres.append(c)
            radii.append(r)
    return PlaneScenario(
        adjacency=ring_adjacency(n), leader_weights=1.0,
        x1_0=offsets + np.array([start_x, 0.0]), x2_0=0.0,
        leader=LineLeader([start_x, 0.0], [speed, 0.0]), offsets=offsets,
        p=np.array([start_x * -1 + width + 3.0, 4.0]) * np.ones((n, 2)),
        obstacles=np.array(centres).reshape(-1, 2), radii=np.array(radii), D_s=D_S,
        sensing_radius=_sensing(2), T=length / speed if T is None else T, dt=dt,
        name=f"field-{n}", provenance=dict(PLANE_PROVENANCE), **AGENT)


def random_team(n: int = 10_000, dt: float = 1e-2, T: float = 10.0,
                seed: int = 26) -> PlaneScenario:
    """Return a random team of ``n`` agents in a box, each heading for a place near another's.

    The agents start at rest on a jittered square lattice (1.2 m apart, each point moved by up
    to 0.35 m per axis), so that the density is bounded whatever ``n`` and no two start within
    0.5 m (at rest every braking-distance barrier is positive: the start is in QP2's safe set);
    each agent's offset is its start plus a displacement drawn in a disc of 1.5 m, and the
    leader moves at 0.3 m/s along the first axis, so the team drifts while its neighbours
    cross paths (:data:`PLANE_REASONS`).

    Parameters
    ----------
    n : int
        Agents (at least 2).
    dt, T : float
        Sampling period and horizon.
    seed : int
        Seed of the lattice's jitter and the displacements.

    Returns
    -------
    PlaneScenario
        Named ``"random-{n}"``, every parameter marked reconstructed.
    """
    n = _count("n", n, 2)
    seed = _count("seed", seed, 0)
    rng = np.random.default_rng(seed)
    spacing, jitter, reach, speed = 1.2, 0.35, 1.5, 0.3
    cols = math.ceil(math.sqrt(n))
    row, col = np.divmod(np.arange(n), cols)
    lattice = spacing * (np.column_stack([col, row]) - (cols - 1) / 2)
    start = lattice + rng.uniform(-jitter, jitter, size=(n, 2))
    angle = rng.uniform(0.0, 2 * math.pi, size=n)
    length = reach * np.sqrt(rng.uniform(0.0, 1.0, size=n))  # uniform in the disc
    offsets = start + length[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    bound = spacing * cols / 2 + reach + speed * T + 3.0
    return PlaneScenario(
        adjacency=ring_adjacency(n), leader_weights=1.0, x1_0=start, x2_0=0.0,
        leader=LineLeader([0.0, 0.0], [speed, 0.0]), offsets=offsets, p=bound, D_s=D_S,
        sensing_radius=_sensing(2), T=T, dt=dt, name=f"random-{n}",
        provenance=dict(PLANE_PROVENANCE), **AGENT)
