r"""A team in R^m (m = 1, 2, 3): formation, per-axis bounds, obstacles, safety distance, checked.

Beyond the paper (mathematics §10, §11). Agent :math:`i` is a double integrator in
:math:`\mathbb R^m`; the team tracks the leader in formation, :math:`p_i \to p_0(t) + d_i`,
keeps the paper's bounds axis by axis (:math:`|p_{ik}| \le p_{ik}`, :math:`|v_{ik}| \le
v_{ik}`, :math:`|u_{ik}| \le q_{ik}`: each axis obeys exactly the rows of the paper), a
distance :math:`D_s` between every two agents' centres and from every obstacle's surface.

A :class:`PlaneScenario` is frozen and validated as :class:`~safecbf.model.scenario.Scenario`
is: every invalid input raises :class:`~safecbf.errors.ScenarioError` in one line naming the
parameter, the agent and the value ("got ..., expected ..."). :meth:`PlaneScenario.from_line`
reads a line scenario as the same team with ``m = 1``, no formation, no obstacles and no
distance rows, which the plane's run reproduces bit for bit (tests/test_plane.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ScenarioError
from .constraints import braking_barriers
from .distance import DistanceInfo, braking_distance_barrier, usable_deceleration
from .scenario import (
    MAX_STEPS,
    Scenario,
    _json_data,
    _real_array,
    _real_scalar,
    _show,
    check_eps,
)

__all__ = ["MAX_LEADER_SAMPLES", "AxisLeader", "LineLeader", "PlaneScenario", "StillLeader"]

#: Largest number of instants :meth:`PlaneScenario.leader_samples` evaluates at once
#: (50 million instants of three axes are 1.2 GB each for the position and the velocity).
MAX_LEADER_SAMPLES = 50_000_000


def _agent(i: int) -> str:
    return f"agent {i + 1} (index {i})"


# --------------------------------------------------------------------------- leaders
@dataclass(frozen=True)
class StillLeader:
    r"""A leader that stays at ``point``, :math:`p_0(t) = o`, :math:`\dot p_0 = 0`.

    Parameters
    ----------
    point : array_like, shape (m,)
    """

    point: Any

    def __post_init__(self):
        object.__setattr__(self, "point", _leader_vector("StillLeader point", self.point))

    def __call__(self, t):
        """Return position and velocity, shape (m,) for a float ``t``, (K, m) for shape (K,)."""
        t = np.asarray(t, dtype=float)
        pos = np.broadcast_to(self.point, t.shape + self.point.shape).copy()
        return pos, np.zeros_like(pos)


@dataclass(frozen=True)
class LineLeader:
    r"""A leader on a straight line at constant velocity, :math:`p_0(t) = a + c\,t`.

    Parameters
    ----------
    start, velocity : array_like, shape (m,)
    """

    start: Any
    velocity: Any

    def __post_init__(self):
        object.__setattr__(self, "start", _leader_vector("LineLeader start", self.start))
        object.__setattr__(self, "velocity",
                           _leader_vector("LineLeader velocity", self.velocity,
                                          self.start.shape[0]))

    def __call__(self, t):
        """Return position and velocity, shape (m,) for a float ``t``, (K, m) for shape (K,)."""
        t = np.asarray(t, dtype=float)[..., None]
        return self.start + self.velocity * t, np.broadcast_to(self.velocity, t.shape[:-1]
                                                               + self.velocity.shape).copy()


@dataclass(frozen=True)
class AxisLeader:
    """A line scenario's leader as a leader of one axis (positions of shape (K, 1)), or of each.

    Parameters
    ----------
    line : callable
        ``line(t) -> (position, velocity)`` with numbers of ``t``'s shape (a line leader such
        as :class:`~safecbf.model.scenario.CosineLeader`).
    axes : int
        The line's leader on each of this many axes (1, 2 or 3; default 1).
    """

    line: Callable
    axes: int = 1

    def __post_init__(self):
        if isinstance(self.axes, bool) or self.axes not in (1, 2, 3):
            raise ScenarioError(f"axes: got {self.axes!r}, expected 1, 2 or 3",
                                parameter="leader")

    def __call__(self, t):
        """Return the line's position and velocity with a trailing axis of length ``axes``."""
        pos, vel = self.line(t)
        pos, vel = np.asarray(pos, dtype=float)[..., None], np.asarray(vel, dtype=float)[..., None]
        if self.axes == 1:
            return pos, vel
        reps = (1,) * (pos.ndim - 1) + (self.axes,)
        return np.tile(pos, reps), np.tile(vel, reps)


def _leader_vector(name, value, m=None):
    x = _real_array(name, value, per_agent=False)
    if x.ndim != 1 or x.shape[0] not in (1, 2, 3) or (m is not None and x.shape[0] != m):
        want = f"({m},)" if m is not None else "(m,) with m = 1, 2 or 3"
        raise ScenarioError(f"{name}: got shape {x.shape}, expected {want}", parameter="leader")
    if not np.all(np.isfinite(x)):
        raise ScenarioError(f"{name}: got {_show(x)}, expected finite numbers",
                            parameter="leader")
    x = x.copy()
    x.setflags(write=False)
    return x


# --------------------------------------------------------------------------- reading inputs
def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=float).copy()
    x.setflags(write=False)
    return x


def _finite(name: str, arr: np.ndarray, per_axis: bool) -> None:
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0][0])
        where = f"{name}[{i}, {int(bad[0][1])}]" if per_axis else f"{name}[{i}]"
        raise ScenarioError(f"{where} ({_agent(i)}): got {arr[tuple(bad[0])]}, expected a "
                            "finite number", parameter=name, agent=i)


def _per_agent(name: str, value, n: int) -> np.ndarray:
    """Read a scalar or an (N,) array of finite numbers as an (N,) array."""
    arr = _real_array(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ScenarioError(f"{name}: got shape {arr.shape}, expected a scalar or ({n},) for "
                            f"N = {n} agents", parameter=name)
    _finite(name, arr, False)
    return _frozen(arr)


def _per_axis(name: str, value, n: int, m: int) -> np.ndarray:
    """Read a scalar, an (N,) array (one value per agent, every axis) or an (N, m) array."""
    arr = _real_array(name, value)
    if arr.ndim == 0:
        arr = np.full((n, m), float(arr))
    elif arr.shape == (n,):
        arr = np.repeat(arr[:, None], m, axis=1)
    if arr.shape != (n, m):
        raise ScenarioError(f"{name}: got shape {arr.shape}, expected a scalar, ({n},) or "
                            f"({n}, {m}) for N = {n} agents in R^{m}", parameter=name)
    _finite(name, arr, True)
    return _frozen(arr)


def _scalar(name: str, value, allow_zero: bool = False) -> float:
    """Read one finite real number > 0 (or >= 0), refusing anything else in one line."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer
                                                            | np.floating):
        raise ScenarioError(f"{name}: got {_show(value)} ({type(value).__name__}), expected a "
                            "real number", parameter=name)
    x = float(value)
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ScenarioError(f"{name}: got {_show(value)}, expected a finite number "
                            f"{'>= 0' if allow_zero else '> 0'}", parameter=name)
    return x


def _require(name: str, arr: np.ndarray, ok: np.ndarray, expected: str) -> None:
    bad = np.argwhere(~ok)
    if bad.size:
        idx = tuple(int(k) for k in bad[0])
        where = f"{name}[{', '.join(map(str, idx))}]"
        raise ScenarioError(f"{where} ({_agent(idx[0])}): got {arr[idx]:g}, expected {expected}",
                            parameter=name, agent=idx[0])


# --------------------------------------------------------------------------- the scenario
@dataclass(frozen=True, eq=False)
class PlaneScenario:
    r"""A validated team in :math:`\mathbb R^m` tracking a leader in formation.

    Agent :math:`i` follows :math:`\ddot p_{ik} = f_{ik} + g_i u_{ik}` on each axis
    :math:`k` and must keep :math:`|p_{ik}| \le p_{ik}`, :math:`|\dot p_{ik}| \le v_{ik}`,
    :math:`|u_{ik}| \le q_{ik}`, :math:`\|p_i - p_j\| \ge D_s` and
    :math:`\|p_i - o_l\| \ge r_l + D_s` for every obstacle :math:`(o_l, r_l)`.

    Parameters
    ----------
    adjacency : array_like or scipy sparse, shape (N, N)
        The consensus graph (symmetric, non-negative, connected), as for
        :class:`~safecbf.model.scenario.Scenario`.
    leader_weights : array_like, shape (N,)
        :math:`a_{i0} \ge 0`, at least one positive.
    x1_0, x2_0 : array_like, shape (N, m)
        Initial positions and velocities; ``m`` (1, 2 or 3) is read from ``x1_0``.
    leader : callable
        ``leader(t) -> (position, velocity)``: arrays of shape (m,) for a float ``t`` and of
        shape (K, m) for ``t`` of shape (K,) (:class:`StillLeader`, :class:`LineLeader`,
        :class:`AxisLeader`).
    offsets : array_like, shape (N, m)
        Formation offsets :math:`d_i`: agent :math:`i` tracks :math:`p_0(t) + d_i`. Default 0.
    p, v, q : float or array_like, shape (N,) or (N, m)
        Per-axis position, velocity and input bounds (> 0); an (N,) array gives one value
        per agent for every axis.
    g, alpha, beta : float or array_like, shape (N,)
        The known gain, the per-axis bound on the unknown drift and on the known drift, as
        in the line's scenario, with :math:`\alpha_i + \beta_i < q_{ik} g_i` on every axis.
    f_hat : float or array_like, shape (N,) or (N, m)
        Known constant drift, :math:`|\hat f_{ik}| \le \beta_i`.
    true_mass : array_like, shape (N,), optional
        Plant :math:`m_i\ddot p_i = u_i` (checked against ``alpha`` as the line's is).
    obstacles : array_like, shape (K, m), optional
        Obstacle centres (discs for m = 2, balls for m = 3, intervals for m = 1).
    radii : float or array_like, shape (K,)
        Obstacle radii, ``>= 0``.
    D_s : float
        Safety distance between centres and from an obstacle's surface, ``>= 0``.
    sensing_radius : float
        An agent minds (keeps a distance row for) every neighbour whose centre and every
        obstacle whose surface is within this distance; 0: no distance rows at all (the
        line's QP, or the "wrong" controller of the tests). Otherwise above ``D_s``.
    leader_velocity_known, k1, k2, eps, lam, rho, slack_weight, T, dt, name, provenance
        As for :class:`~safecbf.model.scenario.Scenario`; ``k2`` must be at least the
        leader's peak speed on every axis (Theorem 1, axis by axis).

    Raises
    ------
    ScenarioError
        For any invalid parameter, in one line: shapes that disagree, a value that is not a
        finite real number, bounds that are not positive, an uncertainty the controller
        cannot absorb, a leader that fails or returns the wrong shape, an initial state
        outside the per-axis safe set, two agents closer than ``D_s`` or an agent inside an
        obstacle or its margin at t = 0.
    """

    adjacency: Any
    leader_weights: Any
    x1_0: Any
    x2_0: Any
    leader: Callable
    offsets: Any = 0.0
    p: Any = 3.0
    v: Any = 2.5
    q: Any = 1.5
    g: Any = 1.0
    alpha: Any = 0.0
    beta: Any = 0.0
    f_hat: Any = 0.0
    true_mass: Any = None
    obstacles: Any = None
    radii: Any = 0.0
    D_s: float = 0.0
    sensing_radius: float = 0.0
    leader_velocity_known: bool = False
    k1: float = 2.0
    k2: float = 1.5
    eps: float = 0.01
    lam: float = 0.1
    rho: tuple = (1.0, 1.0, 1.0, 1.0)
    slack_weight: float = 1.0
    T: float = 10.0
    dt: float = 1e-3
    name: str = "plane"
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        set_ = object.__setattr__
        adj = Scenario._read_adjacency(self.adjacency)
        n = adj.shape[0]
        x1 = _real_array("x1_0", self.x1_0)
        if x1.ndim != 2 or x1.shape[0] != n or x1.shape[1] not in (1, 2, 3):
            raise ScenarioError(f"x1_0: got shape {x1.shape}, expected (N, m) = ({n}, m) with "
                                "m = 1, 2 or 3 (the adjacency is "
                                f"{n}x{n})", parameter="x1_0")
        m = x1.shape[1]
        _finite("x1_0", x1, True)
        set_(self, "x1_0", _frozen(x1))
        x2 = _real_array("x2_0", self.x2_0)
        if x2.ndim == 0:
            x2 = np.full((n, m), float(x2))
        if x2.shape != (n, m):
            raise ScenarioError(f"x2_0: got shape {x2.shape}, expected ({n}, {m}) as x1_0",
                                parameter="x2_0")
        _finite("x2_0", x2, True)
        set_(self, "x2_0", _frozen(x2))
        set_(self, "offsets", _per_axis("offsets", self.offsets, n, m))
        lw = _per_agent("leader_weights", _real_array("leader_weights", self.leader_weights,
                                                      allow_bool=True), n)
        set_(self, "leader_weights", lw)
        for name in ("p", "v", "q", "f_hat"):
            set_(self, name, _per_axis(name, getattr(self, name), n, m))
        for name in ("g", "alpha", "beta"):
            set_(self, name, _per_agent(name, getattr(self, name), n))
        if self.true_mass is not None:
            set_(self, "true_mass", _per_agent("true_mass", self.true_mass, n))
            _require("true_mass", self.true_mass, self.true_mass > 0, "> 0")
        Scenario._check_graph(adj)
        set_(self, "adjacency", adj)
        _require("leader_weights", lw, lw >= 0, ">= 0")
        if not np.any(lw > 0):
            raise ScenarioError("leader_weights: got all 0, expected a_i0 > 0 for at least "
                                "one agent (otherwise H = L + A0 is singular)",
                                parameter="leader_weights")
        for name in ("p", "v", "q", "g"):
            arr = getattr(self, name)
            _require(name, arr, arr > 0, "> 0")
        for name in ("alpha", "beta"):
            arr = getattr(self, name)
            _require(name, arr, arr >= 0, ">= 0")
        _require("f_hat", self.f_hat, np.abs(self.f_hat) <= self.beta[:, None],
                 "|f_hat| <= beta (per axis)")
        room = self.w_max - (self.alpha + self.beta)[:, None]
        _require("q", self.q, room > 0, "q g > alpha + beta on every axis (Theorem 2: the "
                 "usable deceleration must be positive)")
        for name in ("k1", "k2", "slack_weight", "T", "dt"):
            set_(self, name, _scalar(name, getattr(self, name)))
        set_(self, "eps", check_eps(_scalar("eps", self.eps)))
        set_(self, "lam", _scalar("lam", self.lam, allow_zero=True))
        set_(self, "rho", Scenario._read_rho(self.rho))
        for name in ("D_s", "sensing_radius"):
            set_(self, name, _scalar(name, getattr(self, name), allow_zero=True))
        if self.sensing_radius > 0 and not self.sensing_radius > self.D_s:
            raise ScenarioError(f"sensing_radius: got {self.sensing_radius:g}, expected 0 (no "
                                f"distance rows) or more than D_s = {self.D_s:g}",
                                parameter="sensing_radius")
        if not isinstance(self.leader_velocity_known, bool | np.bool_):
            raise ScenarioError(f"leader_velocity_known: got {_show(self.leader_velocity_known)}"
                                ", expected True or False", parameter="leader_velocity_known")
        set_(self, "leader_velocity_known", bool(self.leader_velocity_known))
        if not isinstance(self.name, str):
            raise ScenarioError(f"name: got {_show(self.name)}, expected a str",
                                parameter="name")
        if not isinstance(self.provenance, Mapping):
            raise ScenarioError(f"provenance: got {_show(self.provenance)}, expected a mapping "
                                "of parameter names to 'paper' or 'reconstructed'",
                                parameter="provenance")
        set_(self, "provenance", _json_data("provenance", self.provenance))
        if self.dt > self.T:
            raise ScenarioError(f"dt: got {self.dt:g}, expected 0 < dt <= T = {self.T:g}",
                                parameter="dt")
        if self.T / self.dt > MAX_STEPS:
            raise ScenarioError(f"dt: got {self.dt:g}, which makes {self.T / self.dt:.3g} "
                                f"periods of T = {self.T:g}, expected at most {MAX_STEPS:.0e}",
                                parameter="dt")
        self._read_obstacles(m)
        self._check_true_mass()
        self._check_leader()
        self._check_initial_state()

    # ------------------------------------------------------------------ validation
    def _read_obstacles(self, m: int) -> None:
        set_ = object.__setattr__
        if self.obstacles is None:
            set_(self, "obstacles", _frozen(np.zeros((0, m))))
        else:
            c = _real_array("obstacles", self.obstacles, per_agent=False)
            if c.ndim != 2 or c.shape[1] != m:
                raise ScenarioError(f"obstacles: got shape {c.shape}, expected (K, {m}) "
                                    f"centres in R^{m}", parameter="obstacles")
            if not np.all(np.isfinite(c)):
                raise ScenarioError(f"obstacles: got {_show(c)}, expected finite centres",
                                    parameter="obstacles")
            set_(self, "obstacles", _frozen(c))
        k = self.obstacles.shape[0]
        r = _real_array("radii", self.radii, per_agent=False)
        if r.ndim == 0:
            r = np.full(k, float(r))
        if r.shape != (k,):
            raise ScenarioError(f"radii: got shape {r.shape}, expected a scalar or ({k},), one "
                                "per obstacle", parameter="radii")
        bad = np.flatnonzero(~(np.isfinite(r) & (r >= 0)))
        if bad.size:
            raise ScenarioError(f"radii[{bad[0]}] (obstacle {bad[0] + 1}): got {r[bad[0]]}, "
                                "expected a finite radius >= 0", parameter="radii")
        set_(self, "radii", _frozen(r))

    def _check_true_mass(self) -> None:
        if self.true_mass is None:
            return
        inv_m = 1.0 / self.true_mass
        q_max = self.q.max(axis=1)
        drift = np.abs(inv_m - self.g) * q_max + np.abs(self.f_hat).max(axis=1)
        slack = 1e-9 * np.maximum(self.alpha, np.maximum(inv_m, self.g) * q_max)
        bad = np.flatnonzero(drift > self.alpha + slack)
        if bad.size:
            i = int(bad[0])
            raise ScenarioError(f"true_mass[{i}] ({_agent(i)}): got {self.true_mass[i]:g}, an "
                                f"unmodelled drift of up to {drift[i]:.6g}, expected at most "
                                f"alpha = {self.alpha[i]:.6g}", parameter="true_mass", agent=i)

    def _check_leader(self) -> None:
        if not callable(self.leader):
            raise ScenarioError(f"leader: got {_show(self.leader)}, expected a callable t -> "
                                "(position, velocity)", parameter="leader")
        self.leader_state(0.0)
        t = np.linspace(0.0, self.T, min(self.n_steps + 1, 4097))
        _, vel = self.leader_state(t)
        self._check_speed(t, vel)

    def _check_speed(self, t, vel) -> None:
        peak = np.abs(vel).max(axis=0, initial=0.0)
        if np.any(self.k2 < peak):
            k = int(np.argmax(peak))
            at = float(t[int(np.argmax(np.abs(vel[:, k])))])
            raise ScenarioError(f"k2: got {self.k2:g}, below the leader's peak speed "
                                f"{peak[k]:g} on axis {k} (at t = {at:g} s); expected "
                                "k2 >= v_L on every axis (Theorem 1)", parameter="k2")

    def _check_initial_state(self) -> None:
        x1, x2 = self.x1_0, self.x2_0
        _require("x1_0", x1, np.abs(x1) < self.p, "strictly inside |x1| < p (per axis)")
        _require("x2_0", x2, np.abs(x2) < self.v, "strictly inside |x2| < v (per axis)")
        h_plus, h_minus = braking_barriers(x1, x2, self.p, self.gamma)
        _require("x1_0", x1, (h_plus > 0) & (h_minus > 0),
                 "both braking barriers h_r+ and h_r- > 0 on the axis (the agent can brake "
                 "before its bound at gamma)")
        n = self.n_agents
        if n > 1 and self.D_s > 0:
            from scipy.spatial import cKDTree

            close = cKDTree(x1).query_pairs(self.D_s, output_type="ndarray")
            if close.size:
                i, j = (int(k) for k in close[0])
                gap = float(np.linalg.norm(x1[i] - x1[j]))
                raise ScenarioError(f"x1_0: agents {i + 1} and {j + 1} (indices {i}, {j}) "
                                    f"collide at t = 0: got |p_i - p_j| = {gap:g}, expected > "
                                    f"D_s = {self.D_s:g}", parameter="x1_0", agent=i)
        for k in range(self.obstacles.shape[0]):
            gap = np.linalg.norm(x1 - self.obstacles[k], axis=1)
            inside = np.flatnonzero(~(gap > self.radii[k] + self.D_s))
            if inside.size:
                i = int(inside[0])
                raise ScenarioError(f"x1_0: agent {i + 1} (index {i}) is inside obstacle "
                                    f"{k + 1} or its margin at t = 0: got |p - o| = "
                                    f"{gap[i]:g}, expected > r + D_s = "
                                    f"{self.radii[k] + self.D_s:g}", parameter="x1_0", agent=i)

    def check_braking_start(self) -> None:
        r"""Refuse a start outside the braking-distance barriers' safe set (QP2's guarantee).

        Every pair within the sensing radius and every obstacle within it must start with
        :math:`h_{ij} \ge 0` (mathematics §10).

        Raises
        ------
        ScenarioError
            Naming the agent, the other and the value.
        """
        if self.sensing_radius == 0:
            return
        (i, j), s = self._start_pairs()
        h = braking_distance_barrier(s)
        bad = np.flatnonzero(~(h >= 0))
        if bad.size:
            i, j, h = int(i[bad[0]]), int(j[bad[0]]), float(h[bad[0]])
            raise ScenarioError(f"x2_0: agents {i + 1} and {j + 1} start closing in too "
                                f"fast: got h_ij(0) = {h:g}, expected >= 0 (they cannot "
                                "brake before D_s)", parameter="x2_0", agent=i)

    def _start_pairs(self):
        """Return the pairs within the sensing radius at t = 0, and what agent i knows of j.

        The pairs ``(i, j)`` in the kd-tree's order, and their
        :class:`~safecbf.model.distance.DistanceInfo` stacked, shape (K, m): a start check
        evaluates its barrier on every pair at once. The start has no pair within D_s
        (:meth:`_check_initial_state`).
        """
        from scipy.spatial import cKDTree

        x1, x2, gam = self.x1_0, self.x2_0, self.gamma_distance
        pairs = cKDTree(x1).query_pairs(self.sensing_radius, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        s = DistanceInfo(x1[i] - x1[j], x2[i] - x2[j], gam[i], gam[j], self.alpha[i],
                         self.f_hat[i], self.D_s, 1.0, 1.0, 1.0)  # scalars broadcast
        return (i, j), s

    def sampling_bound(self) -> np.ndarray:
        r"""Return each agent's longest sampling period for ``qp2_sd``'s box rows, shape (N,).

        §9's :math:`\Delta t^{\max}` (:func:`~safecbf.model.constraints.sampling_bound`) of
        every axis, the least over the axes: for :math:`\Delta t` within it each axis's rows
        (S1)-(S3) and (9) leave an input at every state of the sampled safe set. The
        distance rows have no such bound (§11: feasibility with neighbours is not proved).
        """
        from types import SimpleNamespace

        from .constraints import sampling_bound

        axes = SimpleNamespace(w_max=self.w_max, alpha=self.alpha[:, None],
                               beta=self.beta[:, None], gamma=self.gamma, v=self.v, p=self.p)
        return sampling_bound(axes).min(axis=1)

    def check_sampled_start(self) -> None:
        r"""Refuse a start outside ``qp2_sd``'s sampled safe sets (its guarantee's start).

        Every axis of every agent in §9's sampled safe set :math:`S_{\Delta t}`, and every
        pair within the sensing radius and every obstacle whose surface is within it with
        :func:`~safecbf.model.distance.sampled_distance_barrier` :math:`\ge 0` (§11).

        Raises
        ------
        ScenarioError
            Naming the agent (and the other, or the axis) and the value.
        """
        from . import constraints as C
        from . import distance as D

        n = self.n_agents
        info = C.LocalInfo(self.x1_0, self.x2_0, 0.0, 0.0, self.p, self.v, self.w_max,
                           self.alpha[:, None], self.f_hat, self.gamma, self.lam, *self.rho,
                           self.beta[:, None], self.dt)
        bad = np.argwhere(~C.in_sampled_safe_set(info))
        if bad.size:
            i, k = (int(x) for x in bad[0])
            raise ScenarioError(
                f"x1_0: agent {i + 1} (index {i}), axis {k + 1}: the state (p, v) = "
                f"({self.x1_0[i, k]:g}, {self.x2_0[i, k]:g}) is outside qp2_sd's sampled safe "
                f"set at dt = {self.dt:g} (mathematics §9); expected a state its guarantee "
                "starts from", parameter="x1_0", agent=i)
        if self.sensing_radius == 0:
            return
        x1, x2, gam, acc = self.x1_0, self.x2_0, self.gamma_distance, self.acceleration_bound
        (i, j), s = self._start_pairs()
        h = D.sampled_distance_barrier(s, self.dt, acc[i] + acc[j])
        bad = np.flatnonzero(~(h >= 0))
        if bad.size:
            i, j, h = int(i[bad[0]]), int(j[bad[0]]), float(h[bad[0]])
            raise ScenarioError(f"x2_0: agents {i + 1} and {j + 1} start too close or "
                                f"closing in too fast for qp2_sd: got h^s_ij(0) = {h:g}, "
                                f"expected >= 0 (mathematics §11)", parameter="x2_0",
                                agent=i)
        for i in range(n):
            for o in range(self.n_obstacles):
                if np.linalg.norm(x1[i] - self.obstacles[o]) - self.radii[o] > \
                        self.sensing_radius:
                    continue
                s = D.obstacle_info(i, o, x1[i], x2[i], self.obstacles[o], self.radii[o],
                                    gam[i], self.alpha[i], self.f_hat[i], self.D_s)
                h = float(D.sampled_distance_barrier(s, self.dt, acc[i]))
                if not h >= 0:
                    raise ScenarioError(f"x2_0: agent {i + 1} starts too close to obstacle "
                                        f"{o + 1} or closing in too fast for qp2_sd: got "
                                        f"h^s(0) = {h:g}, expected >= 0 (mathematics §11)",
                                        parameter="x2_0", agent=i)

    # ------------------------------------------------------------------ the leader
    def leader_state(self, t):
        """Return the leader's position and velocity at ``t``, checked.

        Parameters
        ----------
        t : float or ndarray, shape (K,)

        Returns
        -------
        position, velocity : ndarray, shape (m,) for a float ``t``, (K, m) for shape (K,)

        Raises
        ------
        ScenarioError
            If the leader fails or returns anything but two finite arrays of that shape.
        """
        scalar = np.ndim(t) == 0
        t = _real_scalar("t", t) if scalar else np.asarray(t, dtype=float)
        want = (self.n_axes,) if scalar else (t.shape[0], self.n_axes)
        where = f"leader({t!r})" if scalar else f"leader(t) for t of shape {t.shape}"
        try:
            out = self.leader(t)
        except Exception as exc:  # a user's callable may fail in any way
            raise ScenarioError(f"{where} failed: {type(exc).__name__}: {exc}; expected "
                                "(position, velocity)", parameter="leader") from exc
        if not isinstance(out, tuple | list) or len(out) != 2:
            raise ScenarioError(f"{where}: got {_show(out)}, expected a pair (position, "
                                "velocity)", parameter="leader")
        parts = []
        for label, part in zip(("position", "velocity"), out, strict=True):
            arr = _real_array(f"{where} {label}", part, per_agent=False)
            if arr.shape != want:
                raise ScenarioError(f"{where}: got a {label} of shape {arr.shape}, expected "
                                    f"{want}", parameter="leader")
            if not np.all(np.isfinite(arr)):
                raise ScenarioError(f"{where}: got a {label} with nan or inf, expected "
                                    "finite values", parameter="leader")
            parts.append(arr)
        return parts[0], parts[1]

    def leader_samples(self, n_total: int):
        """Return the leader at the first ``n_total + 1`` instants and the velocity used.

        The instants are ``np.arange(n_total + 1) * dt``, as the line's run takes them.

        Returns
        -------
        t : ndarray, shape (n_total + 1,)
        position, velocity, used_velocity : ndarray, shape (n_total + 1, m), C-contiguous
        """
        if n_total + 1 > MAX_LEADER_SAMPLES:
            raise ScenarioError(f"steps: got {n_total}, expected at most "
                                f"{MAX_LEADER_SAMPLES - 1} (the leader is sampled at once)",
                                parameter="steps")
        t = np.arange(n_total + 1) * self.dt
        pos, vel = self.leader_state(t)
        self._check_speed(t, vel)
        used = vel if self.leader_velocity_known else np.zeros_like(vel)
        return t, np.ascontiguousarray(pos), np.ascontiguousarray(vel), np.ascontiguousarray(
            used)

    # ------------------------------------------------------------------ derived quantities
    @classmethod
    def from_line(cls, scenario: Scenario, **changes) -> PlaneScenario:
        """Return a line scenario as a team in R^1: no formation, no obstacles, no distance rows.

        Parameters
        ----------
        scenario : Scenario
            Its disturbance must be ``None`` (the plane's plant is the model or a true mass).
        **changes
            Fields of :class:`PlaneScenario` to set as well (for example ``D_s``).

        Returns
        -------
        PlaneScenario
        """
        if not isinstance(scenario, Scenario):
            raise ScenarioError(f"scenario: got {type(scenario).__name__}, expected a Scenario",
                                parameter="scenario")
        if scenario.disturbance is not None:
            raise ScenarioError(f"scenario.disturbance: got {scenario.disturbance!r}, expected "
                                "None (the plane's plant is the model or a true mass)",
                                parameter="disturbance")
        sc = scenario
        fields = dict(
            adjacency=sc.adjacency, leader_weights=sc.leader_weights,
            x1_0=np.asarray(sc.x1_0)[:, None], x2_0=np.asarray(sc.x2_0)[:, None],
            leader=AxisLeader(sc.leader), p=sc.p, v=sc.v, q=sc.q, g=sc.g, alpha=sc.alpha,
            beta=sc.beta, f_hat=sc.f_hat, true_mass=sc.true_mass,
            leader_velocity_known=sc.leader_velocity_known, k1=sc.k1, k2=sc.k2, eps=sc.eps,
            lam=sc.lam, rho=sc.rho, slack_weight=sc.slack_weight, T=sc.T, dt=sc.dt,
            name=sc.name, provenance=dict(sc.provenance))
        fields.update(changes)
        return cls(**fields)

    @property
    def n_agents(self) -> int:
        """Number of follower agents N."""
        return self.adjacency.shape[0]

    @property
    def n_axes(self) -> int:
        """Dimension m."""
        return self.x1_0.shape[1]

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles K."""
        return self.obstacles.shape[0]

    @property
    def n_steps(self) -> int:
        """Number of sampling periods in [0, T]."""
        return int(math.floor(self.T / self.dt + 1e-9))

    @cached_property
    def laplacian(self) -> sp.csr_array:
        """Graph Laplacian L = D - A, sparse, shape (N, N)."""
        deg = np.asarray(self.adjacency.sum(axis=1)).ravel()
        return sp.csr_array(sp.diags_array(deg) - self.adjacency)

    @property
    def w_max(self) -> np.ndarray:
        """Per-axis bound of the transformed input, q g, shape (N, m)."""
        return self.q * self.g[:, None]

    @property
    def gamma(self) -> np.ndarray:
        """Per-axis usable deceleration q g - alpha - beta, shape (N, m) (the box rows')."""
        return self.w_max - (self.alpha + self.beta)[:, None]

    @property
    def gamma_distance(self) -> np.ndarray:
        r"""Usable deceleration of the distance rows, :math:`\min_k \gamma_{ik}`, shape (N,).

        Proposition 10.1 needs :math:`\hat n^\top w_i \ge \gamma_i\|\hat n\|_1` of its input
        :math:`w_{ik} = q_{ik}g_i\,s_k`; with per-axis authorities that holds with the least
        of them (for equal bounds on every axis it is the paper's :math:`\gamma_i`).
        """
        return usable_deceleration(self.w_max.min(axis=1), self.alpha, self.beta)

    @property
    def acceleration_bound(self) -> np.ndarray:
        r"""Bound on the norm of each agent's acceleration, shape (N,).

        :math:`\bar a_i = \big(\sum_k (q_{ik}g_i + \alpha_i + \beta_i)^2\big)^{1/2}`: every
        input in the box and every drift in the band give
        :math:`\|\ddot p_i\| \le \bar a_i`. A pair's bound is the sum of its two
        agents' (§11's :math:`\bar a`; :func:`~safecbf.model.distance.sampled_distance_bound`).
        """
        return np.sqrt(((self.w_max + (self.alpha + self.beta)[:, None]) ** 2).sum(axis=1))

    def to_dict(self) -> dict:
        """Return a JSON-serialisable description (graph as an edge list, leader as repr)."""
        coo = sp.triu(self.adjacency).tocoo()
        out = {"name": self.name, "n_agents": self.n_agents, "n_axes": self.n_axes,
               "edges": [[int(i), int(j), float(w)]
                         for i, j, w in zip(coo.row, coo.col, coo.data, strict=True)],
               "leader": repr(self.leader)}
        for name in ("leader_weights", "x1_0", "x2_0", "offsets", "p", "v", "q", "g", "alpha",
                     "beta", "f_hat", "true_mass", "obstacles", "radii", "D_s",
                     "sensing_radius", "leader_velocity_known", "k1", "k2", "eps", "lam",
                     "rho", "slack_weight", "T", "dt", "provenance"):
            val = getattr(self, name)
            out[name] = val.tolist() if isinstance(val, np.ndarray) else (
                list(val) if isinstance(val, tuple) else val)
        return out
