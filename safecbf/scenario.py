"""The scenario model: graph, agents, bounds, gains, leader and time grid.

A :class:`Scenario` is a frozen, validated description of one simulation (spec §1 and §6).
Every per-agent parameter accepts a scalar (broadcast to all agents) or an array of shape
``(N,)``; after construction each is a read-only ``float64`` array of shape ``(N,)``.
Invalid input raises :class:`~safecbf.errors.ScenarioError` naming the parameter, the agent
and the value.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import ScenarioError

__all__ = ["CosineLeader", "Scenario"]

PER_AGENT = ("p", "v", "q", "g", "alpha", "beta", "f_hat", "x1_0", "x2_0")


@dataclass(frozen=True)
class CosineLeader:
    r"""Leader trajectory :math:`x_{01}(t) = A\cos(\omega t)`.

    Parameters
    ----------
    amplitude : float
        :math:`A`.
    omega : float
        :math:`\omega` in rad/s.
    """

    amplitude: float = 4.0
    omega: float = 0.2

    def __call__(self, t):
        """Return the leader's position and velocity at time(s) ``t``.

        Parameters
        ----------
        t : float or ndarray
            Time(s), any shape.

        Returns
        -------
        position, velocity : ndarray
            Same shape as ``t``.
        """
        t = np.asarray(t, dtype=float)
        return (
            self.amplitude * np.cos(self.omega * t),
            -self.amplitude * self.omega * np.sin(self.omega * t),
        )


def _agent(i: int) -> str:
    return f"agent {i + 1} (index {i})"


def _per_agent(name: str, value, n: int) -> np.ndarray:
    """Broadcast a scalar or check an (N,) array; reject NaN/inf."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.shape != (n,):
        raise ScenarioError(
            f"{name} has shape {arr.shape}, expected ({n},) or a scalar for N = {n} agents",
            parameter=name,
        )
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"{name}[{i}] ({_agent(i)}) is {arr[i]}, expected a finite number",
            parameter=name, agent=i,
        )
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


def _require(name: str, arr: np.ndarray, ok: np.ndarray, expected: str) -> None:
    bad = np.flatnonzero(~ok)
    if bad.size:
        i = int(bad[0])
        raise ScenarioError(
            f"{name}[{i}] ({_agent(i)}) = {arr[i]:g}, expected {expected}",
            parameter=name, agent=i,
        )


def _positive_scalar(name: str, value, allow_zero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name} = {value!r}, expected a number", parameter=name) from None
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ScenarioError(
            f"{name} = {value!r}, expected a finite number {'>= 0' if allow_zero else '> 0'}",
            parameter=name,
        )
    return x


@dataclass(frozen=True, eq=False)
class Scenario:
    r"""A validated multi-agent consensus-tracking scenario (spec §1, §6).

    Agent :math:`i` follows :math:`\dot x_{i1} = x_{i2}`,
    :math:`\dot x_{i2} = f_i + g_i u_i` and must keep :math:`|x_{i1}| \le p_i`,
    :math:`|x_{i2}| \le v_i`, :math:`|u_i| \le q_i`.

    Parameters
    ----------
    adjacency : array_like or scipy sparse, shape (N, N)
        Symmetric, non-negative follower adjacency :math:`a_{ij}`, zero diagonal, connected.
    leader_weights : array_like, shape (N,)
        :math:`a_{i0} \ge 0`; at least one agent must see the leader.
    p, v, q : float or array_like, shape (N,)
        Position, velocity and input bounds (all > 0).
    g : float or array_like, shape (N,)
        The known control gain :math:`g_i`, used as its lower bound :math:`\underline g_i`
        (> 0); the controller applies :math:`u_i = w_i / g_i`.
    alpha, beta : float or array_like, shape (N,)
        Uncertainty bounds :math:`|f_i - \hat f_i| \le \alpha_i`, :math:`|\hat f_i| \le \beta_i`.
    leader : callable
        ``leader(t) -> (position, velocity)``, vectorised over an array ``t``.
    x1_0, x2_0 : float or array_like, shape (N,)
        Initial positions and velocities; must lie strictly inside the safe set.
    true_mass : array_like, shape (N,), optional
        Plant :math:`m_i \ddot x_{i1} = u_i`. ``None`` (default): the plant is the model,
        :math:`\ddot x_{i1} = g_i u_i + \hat f_i`.
    f_hat : float or array_like, shape (N,)
        Known nominal drift :math:`\hat f_i` (constant), default 0.
    leader_velocity_known : bool
        Whether followers use :math:`x_{02} = \dot x_{01}` in :math:`\dot\xi_i`
        (otherwise :math:`x_{02} = 0`, spec §3).
    k1, k2, eps : float
        Desired-dynamics gains of (3); ``k2`` must be at least the leader's peak speed.
    lam : float
        CLF decay rate :math:`\lambda` of (7).
    rho : tuple of 4 floats
        CBF rates :math:`\rho_1..\rho_4` of (8), (10), (11)/(12).
    slack_weight : float
        Weight :math:`c` of :math:`\delta^2` in the QP objective :math:`w^2 + c\,\delta^2`.
    T, dt : float
        Horizon and sampling period (zero-order hold), ``0 < dt <= T``.
    name : str
        Label used in plots, files and reports.
    provenance : mapping
        Parameter name -> ``"paper"`` or ``"reconstructed"``.
    """

    adjacency: Any
    leader_weights: Any
    p: Any
    v: Any
    q: Any
    g: Any
    alpha: Any
    beta: Any
    leader: Callable
    x1_0: Any
    x2_0: Any
    true_mass: Any = None
    f_hat: Any = 0.0
    leader_velocity_known: bool = False
    k1: float = 2.0
    k2: float = 1.5
    eps: float = 0.01
    lam: float = 0.1
    rho: tuple = (1.0, 1.0, 1.0, 1.0)
    slack_weight: float = 1.0
    T: float = 50.0
    dt: float = 1e-3
    name: str = "custom"
    provenance: Mapping[str, str] = field(default_factory=dict)

    # ------------------------------------------------------------------ validation
    def __post_init__(self):
        set_ = object.__setattr__
        adj = self._check_adjacency(self.adjacency)
        n = adj.shape[0]
        set_(self, "adjacency", adj)
        set_(self, "leader_weights", _per_agent("leader_weights", self.leader_weights, n))
        for name in PER_AGENT:
            set_(self, name, _per_agent(name, getattr(self, name), n))
        if self.true_mass is not None:
            set_(self, "true_mass", _per_agent("true_mass", self.true_mass, n))
            _require("true_mass", self.true_mass, self.true_mass > 0, "> 0")
        for name in ("k1", "k2", "eps", "slack_weight", "T", "dt"):
            set_(self, name, _positive_scalar(name, getattr(self, name)))
        set_(self, "lam", _positive_scalar("lam", self.lam, allow_zero=True))
        rho = tuple(np.atleast_1d(np.asarray(self.rho, dtype=float)).tolist())
        if len(rho) != 4:
            raise ScenarioError(
                f"rho has {len(rho)} entries, expected 4 (rho1..rho4)", parameter="rho"
            )
        set_(self, "rho", tuple(_positive_scalar(f"rho{k + 1}", r) for k, r in enumerate(rho)))
        set_(self, "leader_velocity_known", bool(self.leader_velocity_known))
        set_(self, "provenance", dict(self.provenance))
        if self.dt > self.T:
            raise ScenarioError(
                f"dt = {self.dt:g} is larger than T = {self.T:g}, expected 0 < dt <= T",
                parameter="dt",
            )
        lw = self.leader_weights
        _require("leader_weights", lw, lw >= 0, ">= 0")
        if not np.any(lw > 0):
            raise ScenarioError(
                "no agent sees the leader: leader_weights are all 0, expected a_i0 > 0 "
                "for at least one agent (otherwise H = L + A0 is singular)",
                parameter="leader_weights",
            )
        for name in ("p", "v", "q", "g"):
            arr = getattr(self, name)
            _require(name, arr, arr > 0, "> 0")
        for name in ("alpha", "beta"):
            arr = getattr(self, name)
            _require(name, arr, arr >= 0, ">= 0")
        _require("f_hat", self.f_hat, np.abs(self.f_hat) <= self.beta,
                 "|f_hat| <= beta (the bound beta of the known drift)")
        w_max = self.q * self.g
        bad = np.flatnonzero(self.alpha + self.beta >= w_max)
        if bad.size:
            i = int(bad[0])
            raise ScenarioError(
                f"{_agent(i)}: alpha + beta = {self.alpha[i] + self.beta[i]:g} is not below "
                f"q*g = {w_max[i]:g}; expected alpha + beta < q*g (Theorem 2, QP2's "
                "precondition: the guaranteed braking deceleration must be positive)",
                parameter="alpha", agent=i,
            )
        self._check_leader()
        self._check_initial_state()

    @staticmethod
    def _check_adjacency(adjacency) -> sp.csr_array:
        if sp.issparse(adjacency):
            adj = sp.csr_array(adjacency, dtype=float)
        else:
            dense = np.asarray(adjacency, dtype=float)
            if dense.ndim != 2:
                raise ScenarioError(
                    f"adjacency has shape {dense.shape}, expected (N, N)", parameter="adjacency"
                )
            adj = sp.csr_array(dense)
        n, m = adj.shape
        if n != m or n == 0:
            raise ScenarioError(
                f"adjacency has shape {adj.shape}, expected a square (N, N) matrix, N >= 1",
                parameter="adjacency",
            )
        adj.sum_duplicates()
        adj.eliminate_zeros()
        if not np.all(np.isfinite(adj.data)):
            raise ScenarioError("adjacency contains nan or inf, expected finite weights",
                                parameter="adjacency")
        coo = adj.tocoo()
        neg = np.flatnonzero(coo.data < 0)
        if neg.size:
            i, j = int(coo.row[neg[0]]), int(coo.col[neg[0]])
            raise ScenarioError(
                f"adjacency[{i}, {j}] = {coo.data[neg[0]]:g} between {_agent(i)} and "
                f"{_agent(j)}, expected >= 0", parameter="adjacency", agent=i,
            )
        diag = np.flatnonzero(coo.row == coo.col)
        if diag.size:
            i = int(coo.row[diag[0]])
            raise ScenarioError(
                f"adjacency[{i}, {i}] = {coo.data[diag[0]]:g}, expected 0 (no self-loop at "
                f"{_agent(i)})", parameter="adjacency", agent=i,
            )
        asym = (adj - adj.T).tocoo()
        off = np.flatnonzero(np.abs(asym.data) > 1e-12 * max(1.0, np.abs(adj.data).max(initial=0)))
        if off.size:
            i, j = int(asym.row[off[0]]), int(asym.col[off[0]])
            raise ScenarioError(
                f"adjacency is not symmetric: a[{i}, {j}] = {adj[i, j]:g} but "
                f"a[{j}, {i}] = {adj[j, i]:g} ({_agent(i)} and {_agent(j)}); expected an "
                "undirected graph", parameter="adjacency", agent=i,
            )
        n_comp, labels = connected_components(adj, directed=False)
        if n_comp > 1:
            cut = int(np.flatnonzero(labels != labels[0])[0])
            raise ScenarioError(
                f"the follower graph is disconnected: {n_comp} components; {_agent(cut)} "
                f"cannot reach {_agent(0)}; expected a connected graph", parameter="adjacency",
                agent=cut,
            )
        return adj

    def _check_leader(self) -> None:
        if not callable(self.leader):
            raise ScenarioError(f"leader = {self.leader!r}, expected a callable t -> "
                                "(position, velocity)", parameter="leader")
        t = self.time_grid
        try:
            pos, vel = self.leader(t)
        except Exception as exc:  # a user's callable may fail in any way
            raise ScenarioError(f"leader(t) failed on the time grid: {exc!r}",
                                parameter="leader") from exc
        pos, vel = np.broadcast_to(pos, t.shape), np.broadcast_to(vel, t.shape)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise ScenarioError("leader(t) returned nan or inf on [0, T], expected finite values",
                                parameter="leader")
        peak = float(np.max(np.abs(vel)))
        if self.k2 < peak:
            k = int(np.argmax(np.abs(vel)))
            raise ScenarioError(
                f"k2 = {self.k2:g} is below the leader's peak speed {peak:g} (at t = {t[k]:g} s) "
                "on [0, T]; expected k2 >= v_L (Theorem 1)", parameter="k2",
            )

    def _check_initial_state(self) -> None:
        x1, x2 = self.x1_0, self.x2_0
        _require("x1_0", x1, np.abs(x1) < self.p, "strictly inside |x1| < p")
        _require("x2_0", x2, np.abs(x2) < self.v, "strictly inside |x2| < v (h_s(0) > 0)")
        from .constraints import braking_barriers  # local: constraints imports nothing here

        h_plus, h_minus = braking_barriers(x1, x2, self.p, self.gamma)
        _require("x1_0", x1, h_plus > 0,
                 "h_r_plus(0) > 0: the agent cannot brake before +p at the guaranteed "
                 "deceleration gamma")
        _require("x1_0", x1, h_minus > 0,
                 "h_r_minus(0) > 0: the agent cannot brake before -p at the guaranteed "
                 "deceleration gamma")

    # ------------------------------------------------------------------ derived quantities
    def replace(self, **changes) -> Scenario:
        """Return a copy with some fields changed, validated again.

        Parameters
        ----------
        **changes
            Field names and their new values (see :class:`Scenario`).

        Returns
        -------
        Scenario
            The new, validated scenario.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ScenarioError(f"unknown Scenario field(s): {sorted(unknown)}",
                                parameter=sorted(unknown)[0])
        return dataclasses.replace(self, **changes)

    @property
    def n_agents(self) -> int:
        """Number of follower agents N."""
        return self.adjacency.shape[0]

    @property
    def n_steps(self) -> int:
        """Number of sampling periods in [0, T]."""
        return int(math.floor(self.T / self.dt + 1e-9))

    @cached_property
    def time_grid(self) -> np.ndarray:
        """Sampling instants ``k*dt``, k = 0..n_steps, shape (n_steps + 1,)."""
        return np.arange(self.n_steps + 1) * self.dt

    @cached_property
    def laplacian(self) -> sp.csr_array:
        """Graph Laplacian L = D - A, sparse, shape (N, N)."""
        deg = np.asarray(self.adjacency.sum(axis=1)).ravel()
        return sp.csr_array(sp.diags_array(deg) - self.adjacency)

    @cached_property
    def H(self) -> np.ndarray:
        """H = L + A0 as a dense array, shape (N, N) (for analysis, small N only)."""
        return self.laplacian.toarray() + np.diag(self.leader_weights)

    @property
    def w_max(self) -> np.ndarray:
        """Bound of the transformed input, q * g (the right side of (9)), shape (N,)."""
        return self.q * self.g

    @property
    def gamma(self) -> np.ndarray:
        """Guaranteed braking deceleration gamma = q*g - alpha - beta, shape (N,)."""
        return self.q * self.g - self.alpha - self.beta

    def to_dict(self) -> dict:
        """Return a JSON-serialisable description (graph as an edge list).

        Returns
        -------
        dict
            Every field; arrays as lists, the leader as its ``repr``.
        """
        coo = sp.triu(self.adjacency).tocoo()
        out = {
            "name": self.name,
            "n_agents": self.n_agents,
            "edges": [[int(i), int(j), float(w)]
                      for i, j, w in zip(coo.row, coo.col, coo.data, strict=True)],
            "leader": repr(self.leader),
        }
        for f in dataclasses.fields(self):
            if f.name in ("adjacency", "leader", "name"):
                continue
            val = getattr(self, f.name)
            if isinstance(val, np.ndarray):
                val = val.tolist()
            elif isinstance(val, tuple):
                val = list(val)
            out[f.name] = val
        return out
