r"""Teams in the plane, with provenance: an antipodal swap, an obstacle field crossed in formation.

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
           "obstacle_field"]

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
    "N": "the issue's sizes: a swap of 64 agents (16 in the tests), a formation of 32.",
    "geometry": "swap: agents evenly on a circle whose arc between two is 0.5 m (at least "
                "3 m of radius); field: a 4 x 8 grid 0.6 m apart.",
    "offsets": "swap: each agent's target is its antipode turned by 0.1 rad, so that the "
               "team does not meet in one symmetric jam at the centre (a braking-distance "
               "QP has no way out of a perfectly symmetric deadlock); field: the grid.",
    "leader": "swap: still at the origin (the offsets are the targets); field: a straight "
              "line at 0.3 m/s through the field.",
    "adjacency": "a ring over the team (the graph must be connected).",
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
    "T": "swap: 25 s (the swap takes about 15); field: the leader's crossing, 14 m at 0.3 m/s.",
    "dt": "1 ms, as the paper's scenarios; the bench also runs 10 ms.",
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
