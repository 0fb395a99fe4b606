"""The scenario model: graph, agents, bounds, gains, leader and time grid.

A :class:`Scenario` is a frozen, validated description of one simulation (the paper's
system of Section II and its simulation setup). Every per-agent parameter accepts a scalar
(broadcast to all agents) or an array of shape ``(N,)``; after construction each is a
read-only ``float64`` array of shape ``(N,)``. Invalid input raises
:class:`~safecbf.errors.ScenarioError` naming the parameter, the agent and the value.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import reprlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ScenarioError

__all__ = ["EPS_MIN", "MAX_STEPS", "SEARCH_MAX_AGENTS", "SEARCH_MAX_EDGES", "CosineLeader",
           "Scenario", "available_memory", "check_memory", "graph_components"]

PER_AGENT = ("p", "v", "q", "g", "alpha", "beta", "f_hat", "x1_0", "x2_0")

#: Smallest accepted boundary-layer width ``eps`` of (3). Below about 1e-12 the layer
#: ``tanh(xi/eps)`` is narrower than the round-off of the consensus errors, so a smaller
#: value changes nothing but round-off (measured on fig3: the runs for 1e-12 ... 1e-300
#: agree), and a subnormal ``eps`` (below about 2.2e-308) overflows ``k2/eps`` and makes
#: every step "infeasible".
EPS_MIN = 1e-12
#: Largest number of sampling periods ``T/dt`` a scenario may hold (beyond it the grid's
#: instants are no longer distinct in double precision).
MAX_STEPS = 10**15
#: Relative rounding allowed when ``true_mass`` is checked against ``alpha``: the paper's
#: scenarios set ``alpha_i = q_i |1/m_i - g_i|`` exactly, up to a few ulps.
MASS_RTOL = 1e-9
#: Horizons with more instants than this check the leader at this many evenly spaced grid
#: instants when the scenario is built; :func:`~safecbf.simulate` checks the rest.
LEADER_CHECK_POINTS = 2**21

_REPR = reprlib.Repr()
_REPR.maxstring, _REPR.maxother, _REPR.maxlist, _REPR.maxtuple = 40, 60, 6, 6


def _show(value) -> str:
    """Return a short repr of a user's value, for error messages."""
    if isinstance(value, np.ndarray):
        text = " ".join(np.array2string(value, threshold=6, edgeitems=3, separator=", ").split())
        return text if len(text) <= 80 else text[:77] + "..."
    if isinstance(value, np.generic):
        value = value.item()
    return " ".join(_REPR.repr(value).split())


def available_memory() -> int | None:
    """Bytes of memory this process can still allocate, or None when unknown.

    The smaller of the system's available memory (``MemAvailable`` of ``/proc/meminfo``,
    which is what ``psutil`` reports on Linux, without the 15-20 ms of importing it; else
    ``psutil``) and what the process's control group still allows (cgroup v2).

    Returns
    -------
    int or None
    """
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            import psutil

            avail = int(psutil.virtual_memory().available)
        except Exception:  # psutil missing or unsupported here
            pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit != "max":
            with open("/sys/fs/cgroup/memory.current") as f:
                room = int(limit) - int(f.read().strip())
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


#: Refuse a run whose recording would take more than this share of the available memory.
MEMORY_SHARE = 0.8


def check_memory(nbytes: float, what: str, advice: str, parameter: str,
                 unit_bytes: float | None = None) -> None:
    """Refuse an allocation of about ``nbytes`` that would not fit in memory.

    Parameters
    ----------
    nbytes : float
        Estimated size.
    what : str
        What needs it (starts the message).
    advice : str
        The cheaper option (ends the message); ``{fit}`` in it is replaced by how many units
        of ``unit_bytes`` would fit.
    parameter : str
        Parameter to blame.
    unit_bytes : float, optional
        Size of one unit (a step, an agent) for ``{fit}``.

    Raises
    ------
    ScenarioError
        If ``nbytes`` exceeds :data:`MEMORY_SHARE` of :func:`available_memory`.
    """
    avail = available_memory()
    if avail is not None and nbytes > MEMORY_SHARE * avail:
        if unit_bytes:
            advice = advice.replace("{fit}", f"{int(MEMORY_SHARE * avail // unit_bytes):,}")
        raise ScenarioError(
            f"{what} needs about {nbytes / 1e9:.3g} GB, more than the {avail / 1e9:.3g} GB of "
            f"memory available; {advice}", parameter=parameter)


def _agent(i: int) -> str:
    return f"agent {i + 1} (index {i})"


def _is_real(x) -> bool:
    """Whether ``x`` is one real number (a bool is not)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


class _NotReal(Exception):
    """Internal: the entry at ``index`` of a value is not a real number."""

    def __init__(self, index, element, reason):
        super().__init__(reason)
        self.index, self.element, self.reason = index, element, reason


def _to_real(value, allow_bool: bool = False) -> np.ndarray:
    """Read ``value`` as a float64 array, or raise :class:`_NotReal` naming the culprit."""
    if value is None or isinstance(value, str | bytes):
        raise _NotReal(None, value, "expected a real number")
    if isinstance(value, Mapping | set | frozenset):
        raise _NotReal(None, value, f"a {type(value).__name__}, expected numbers")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):  # ragged nesting
        arr = None
    kind = None if arr is None else arr.dtype.kind
    if kind in ("i", "u", "f") or (kind == "b" and allow_bool):
        return arr.astype(float)
    if kind == "c":
        flat = arr.reshape(-1)
        nonreal = np.flatnonzero(flat.imag != 0)
        k = int(nonreal[0]) if nonreal.size else 0
        index = np.unravel_index(k, arr.shape) if arr.ndim else None
        raise _NotReal(index, flat[k] if flat.size else value,
                       "a complex number, expected a real number")
    try:
        objects = np.asarray(value, dtype=object)
    except (ValueError, TypeError):
        objects = np.empty((), dtype=object)
        objects[()] = value
    shape, flat = objects.shape, objects.reshape(-1)
    for k, element in enumerate(flat):
        if not _is_real(element):
            index = np.unravel_index(k, shape) if len(shape) else None
            if isinstance(element, bool | np.bool_):
                reason = "a bool, expected a number"
            elif isinstance(element, complex | np.complexfloating):
                reason = "a complex number, expected a real number"
            elif isinstance(element, list | tuple | np.ndarray):
                reason = "a nested sequence of a different length, expected a number"
            else:
                reason = "expected a real number"
            raise _NotReal(index, element, reason)
    try:
        return objects.astype(float)
    except (OverflowError, ValueError, TypeError) as exc:
        raise _NotReal(None, value, f"not convertible to float64 ({exc})") from None


def _where(name: str, index, per_agent: bool) -> str:
    if index is None:
        return name
    if per_agent and len(index) == 1:
        i = int(index[0])
        return f"{name}[{i}] ({_agent(i)})"
    return f"{name}[{', '.join(str(int(k)) for k in index)}]"


def _real_array(name: str, value, per_agent: bool = True, allow_bool: bool = False):
    """Read a user's array of real numbers; one clear ScenarioError otherwise."""
    try:
        return _to_real(value, allow_bool=allow_bool)
    except _NotReal as bad:
        agent = (int(bad.index[0]) if per_agent and bad.index is not None
                 and len(bad.index) == 1 else None)
        raise ScenarioError(
            f"{_where(name, bad.index, per_agent)} = {_show(bad.element)}: {bad.reason}"
            + ("" if bad.index is None else
               f" (the whole {name} is {_show(value)})"),
            parameter=name, agent=agent,
        ) from None


def _real_scalar(name: str, value) -> float:
    """Read one real number (a 0-d array is accepted; str, bool, complex, None are not)."""
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf":
        value = value[()]
    if not _is_real(value):
        what = ("a bool" if isinstance(value, bool | np.bool_) else
                "a complex number" if isinstance(value, complex | np.complexfloating) else
                f"a {type(value).__name__}")
        raise ScenarioError(f"{name} = {_show(value)} is {what}, expected a real number",
                            parameter=name)
    try:
        return float(value)
    except (OverflowError, ValueError, TypeError) as exc:
        raise ScenarioError(f"{name} = {_show(value)}: {exc}, expected a real number",
                            parameter=name) from None


#: Graphs of at most this many agents and :data:`SEARCH_MAX_EDGES` stored entries are searched
#: here for their components rather than by scipy.sparse.csgraph, whose import takes about
#: 0.2 s of every new process (it imports scipy.sparse.linalg and scipy.linalg), more than
#: searching such a graph (5000 agents: a ring 5.5 ms, a random graph of degree 10 12.5 ms;
#: 5 million entries took 0.79 s, scipy 0.22 s).
SEARCH_MAX_AGENTS = 5000
#: See :data:`SEARCH_MAX_AGENTS`.
SEARCH_MAX_EDGES = 100_000


def graph_components(adj) -> tuple[int, np.ndarray]:
    """Return the connected components of an undirected graph, as scipy.sparse.csgraph does.

    Parameters
    ----------
    adj : scipy.sparse.csr_array, shape (N, N)
        Symmetric adjacency.

    Returns
    -------
    n_components : int
    labels : ndarray of int, shape (N,)
        The component of each agent (the same partition as ``connected_components(adj,
        directed=False)``; components are numbered in the order of their first agent).
    """
    import sys

    n = adj.shape[0]
    if (n > SEARCH_MAX_AGENTS or adj.nnz > SEARCH_MAX_EDGES
            or "scipy.sparse.csgraph" in sys.modules):  # (already paid for)
        from scipy.sparse.csgraph import connected_components

        return connected_components(adj, directed=False)
    indptr, indices = adj.indptr.tolist(), adj.indices.tolist()
    labels = [-1] * n
    count = 0
    for first in range(n):
        if labels[first] >= 0:
            continue
        labels[first] = count
        stack = [first]
        while stack:
            i = stack.pop()
            for j in indices[indptr[i]:indptr[i + 1]]:
                if labels[j] < 0:
                    labels[j] = count
                    stack.append(j)
        count += 1
    return count, np.array(labels, dtype=np.int32)


@dataclass(frozen=True)
class CosineLeader:
    r"""Leader trajectory :math:`x_{01}(t) = A\cos(\omega t)`.

    Parameters
    ----------
    amplitude : float
        :math:`A`.
    omega : float
        :math:`\omega` in rad/s.

    Raises
    ------
    ScenarioError
        If ``amplitude`` or ``omega`` is not a finite real number.
    """

    amplitude: float = 4.0
    omega: float = 0.2

    def __post_init__(self):
        for name in ("amplitude", "omega"):
            x = _real_scalar(f"leader CosineLeader {name}", getattr(self, name))
            if not math.isfinite(x):
                raise ScenarioError(f"leader CosineLeader {name} = {x}, expected a finite "
                                    "number", parameter="leader")
            object.__setattr__(self, name, x)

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


def _per_agent(name: str, value, n: int, allow_bool: bool = False) -> np.ndarray:
    """Broadcast a scalar or check an (N,) array of real numbers; reject NaN/inf."""
    arr = _real_array(name, value, allow_bool=allow_bool)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.ndim == 1 and arr.shape[0] != n:
        raise ScenarioError(
            f"adjacency is {n}x{n} but {name} has {arr.shape[0]} entries; expected {n} "
            f"(one per agent) or a scalar", parameter=name,
        )
    elif arr.shape != (n,):
        raise ScenarioError(
            f"{name} has shape {arr.shape}, expected ({n},) or a scalar for N = {n} agents "
            f"(the adjacency is {n}x{n})", parameter=name,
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


def _positive_scalar(name: str, value, allow_zero: bool = False,
                     minimum: float | None = None) -> float:
    x = _real_scalar(name, value)
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ScenarioError(
            f"{name} = {_show(value)}, expected a finite number "
            f"{'>= 0' if allow_zero else '> 0'}", parameter=name,
        )
    if minimum is not None and x < minimum:
        raise ScenarioError(f"{name} = {x:g} is below the smallest accepted value {minimum:g}",
                            parameter=name)
    return x


def check_eps(value) -> float:
    """Check a boundary-layer width ``eps`` of (3).

    Parameters
    ----------
    value : float
        Candidate ``eps``.

    Returns
    -------
    float

    Raises
    ------
    ScenarioError
        If ``eps`` is not a finite real number of at least :data:`EPS_MIN`.
    """
    x = _positive_scalar("eps", value)
    if x < EPS_MIN:
        raise ScenarioError(
            f"eps = {x:g} is below the smallest accepted boundary layer {EPS_MIN:g}: "
            "tanh(xi/eps) is then a sign function at the round-off of xi, and a subnormal "
            "eps overflows k2/eps; expected eps >= 1e-12", parameter="eps",
        )
    return x


def _json_data(where: str, value):
    """Return ``value`` as JSON data (numpy scalars and arrays converted), or refuse it."""
    if isinstance(value, np.generic):  # before float: np.float64 is a float subclass
        item = value.item()
        if not isinstance(item, np.generic):
            return _json_data(where, item)
    elif value is None or isinstance(value, str | bool):
        return str(value) if isinstance(value, str) else value
    elif isinstance(value, int | float):
        return float(value) if isinstance(value, float) else int(value)
    elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.tolist()
    elif isinstance(value, list | tuple):
        return [_json_data(f"{where}[{k}]", v) for k, v in enumerate(value)]
    elif isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ScenarioError(f"{where} has key {_show(k)} ({type(k).__name__}), "
                                    "expected str keys", parameter="provenance")
            out[k] = _json_data(f"{where}[{k!r}]", v)
        return out
    raise ScenarioError(
        f"{where} = {_show(value)} ({type(value).__name__}) is not JSON data; expected a "
        "str (for example 'paper' or 'reconstructed'), a number, a bool, None, or a list or "
        "dict of these", parameter="provenance",
    )


@dataclass(frozen=True, eq=False)
class Scenario:
    r"""A validated multi-agent consensus-tracking scenario.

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
        ``leader(t) -> (position, velocity)`` for a float ``t`` (one number each) and for an
        ndarray ``t`` (arrays of its shape). Both forms are checked here.
    x1_0, x2_0 : float or array_like, shape (N,)
        Initial positions and velocities; must lie strictly inside the safe set.
    true_mass : array_like, shape (N,), optional
        Plant :math:`m_i \ddot x_{i1} = u_i`. ``None`` (default): the plant is the model,
        :math:`\ddot x_{i1} = g_i u_i + \hat f_i`. With a true mass the drift the controller
        does not model, :math:`f_i - \hat f_i = (1/m_i - g_i) u_i - \hat f_i`, must stay
        within :math:`\alpha_i` for every :math:`|u_i| \le q_i`:
        :math:`|1/m_i - g_i|\,q_i + |\hat f_i| \le \alpha_i` (relative rounding
        :data:`MASS_RTOL` allowed).
    f_hat : float or array_like, shape (N,)
        Known nominal drift :math:`\hat f_i` (constant), default 0.
    leader_velocity_known : bool
        Whether followers use :math:`x_{02} = \dot x_{01}` in :math:`\dot\xi_i`
        (otherwise :math:`x_{02} = 0`).
    k1, k2 : float
        Desired-dynamics gains of (3); ``k2`` must be at least the leader's peak speed.
    eps : float
        Boundary-layer width of (3), at least :data:`EPS_MIN` (1e-12).
    lam : float
        CLF decay rate :math:`\lambda` of (7).
    rho : sequence of 4 floats
        CBF rates :math:`\rho_1..\rho_4` of (8), (10), (11)/(12).
    slack_weight : float
        Weight :math:`c` of :math:`\delta^2` in the QP objective :math:`w^2 + c\,\delta^2`.
    T, dt : float
        Horizon and sampling period (zero-order hold), ``0 < dt <= T``, at most
        :data:`MAX_STEPS` periods.
    name : str
        Label used in plots, files and reports.
    provenance : mapping
        Parameter name -> ``"paper"`` or ``"reconstructed"`` (any JSON data is accepted;
        numpy scalars and arrays are converted to numbers and lists here, so that a result
        can always be saved).
    disturbance : callable, optional
        The plant's unknown drift :math:`f_i` as ``disturbance(t, x1, x2) -> (N,)``,
        evaluated at each sample and held over the period: :math:`\dot x_{i2} = d_i + g_i u_i`
        (mathematics §9). It must stay in the band :math:`|d_i - \hat f_i| \le \alpha_i`;
        checked here at the initial state and at every step of a simulation. Ready-made
        adversaries are in :mod:`safecbf.model.disturbances` (they also run compiled). ``None``
        (default): the plant of ``true_mass``. The two describe the same unknown drift, so
        at most one may be given.

    Raises
    ------
    ScenarioError
        For any invalid parameter, naming the parameter, the agent and the value: a value
        that is not a real number (a string, a complex number, None), a per-agent array whose
        length differs from the adjacency's size, a graph that is not symmetric,
        non-negative, loop-free and connected, bounds that are not positive, an uncertainty
        the controller cannot absorb, a leader that fails or returns anything but two finite
        numbers (scalar ``t``) or two arrays of ``t``'s shape (array ``t``), or an initial
        state outside the safe set.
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
    disturbance: Callable | None = None

    # ------------------------------------------------------------------ validation
    def __post_init__(self):
        set_ = object.__setattr__
        # Sizes first: the adjacency fixes N, every per-agent parameter must agree with it
        # before the graph itself is judged (a 3x3 graph with 5-agent parameters is a size
        # mismatch, not a disconnected graph).
        adj = self._read_adjacency(self.adjacency)
        n = adj.shape[0]
        set_(self, "leader_weights",
             _per_agent("leader_weights", self.leader_weights, n, allow_bool=True))
        for name in PER_AGENT:
            set_(self, name, _per_agent(name, getattr(self, name), n))
        if self.true_mass is not None:
            set_(self, "true_mass", _per_agent("true_mass", self.true_mass, n))
            _require("true_mass", self.true_mass, self.true_mass > 0, "> 0")
        self._check_graph(adj)
        set_(self, "adjacency", adj)
        for name in ("k1", "k2", "slack_weight", "T", "dt"):
            set_(self, name, _positive_scalar(name, getattr(self, name)))
        set_(self, "eps", check_eps(self.eps))
        set_(self, "lam", _positive_scalar("lam", self.lam, allow_zero=True))
        set_(self, "rho", self._read_rho(self.rho))
        if not isinstance(self.leader_velocity_known, bool | np.bool_):
            raise ScenarioError(
                f"leader_velocity_known = {_show(self.leader_velocity_known)}, expected True "
                "or False", parameter="leader_velocity_known")
        set_(self, "leader_velocity_known", bool(self.leader_velocity_known))
        if not isinstance(self.name, str):
            raise ScenarioError(f"name = {_show(self.name)}, expected a str", parameter="name")
        if not isinstance(self.provenance, Mapping):
            raise ScenarioError(
                f"provenance = {_show(self.provenance)}, expected a mapping of parameter "
                "names to 'paper' or 'reconstructed'", parameter="provenance")
        set_(self, "provenance", _json_data("provenance", self.provenance))
        if self.dt > self.T:
            raise ScenarioError(
                f"dt = {self.dt:g} is larger than T = {self.T:g}, expected 0 < dt <= T",
                parameter="dt",
            )
        if self.T / self.dt > MAX_STEPS:
            raise ScenarioError(
                f"T = {self.T:g} at dt = {self.dt:g} is {self.T / self.dt:.3g} sampling "
                f"periods, more than the {MAX_STEPS:.0e} a time grid can hold; expected a "
                "shorter T or a larger dt", parameter="dt",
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
        self._check_true_mass()
        self._check_leader()
        self._check_disturbance()
        self._check_initial_state()

    @staticmethod
    def _read_rho(rho) -> tuple:
        if isinstance(rho, str | bytes) or not np.iterable(rho):
            raise ScenarioError(f"rho = {_show(rho)}, expected a sequence of 4 numbers "
                                "(rho1..rho4)", parameter="rho")
        rho = list(rho)
        if len(rho) != 4:
            raise ScenarioError(
                f"rho has {len(rho)} entries, expected 4 (rho1..rho4)", parameter="rho"
            )
        return tuple(_positive_scalar(f"rho{k + 1}", r) for k, r in enumerate(rho))

    @staticmethod
    def _read_adjacency(adjacency) -> sp.csr_array:
        """Read the adjacency as a float CSR matrix and check its shape and entries' types."""
        if sp.issparse(adjacency):
            if adjacency.dtype.kind not in "biuf":
                raise ScenarioError(
                    f"adjacency is a sparse matrix of dtype {adjacency.dtype}, expected real "
                    "weights", parameter="adjacency")
            adj = sp.csr_array(adjacency, dtype=float)
        else:
            if isinstance(adjacency, str):
                raise ScenarioError(
                    f"adjacency = {_show(adjacency)}, expected an (N, N) array of weights or a "
                    "scipy sparse matrix (for a ring: safecbf.model.scenarios.ring_adjacency(n))",
                    parameter="adjacency")
            dense = _real_array("adjacency", adjacency, per_agent=False, allow_bool=True)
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
        return adj

    @staticmethod
    def _check_graph(adj: sp.csr_array) -> None:
        """Non-negative, loop-free, symmetric, connected."""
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
        n_comp, labels = graph_components(adj)
        if n_comp > 1:
            cut = int(np.flatnonzero(labels != labels[0])[0])
            raise ScenarioError(
                f"the follower graph is disconnected: {n_comp} components; {_agent(cut)} "
                f"cannot reach {_agent(0)}; expected a connected graph", parameter="adjacency",
                agent=cut,
            )

    def _check_true_mass(self) -> None:
        if self.true_mass is None:
            return
        inv_m = 1.0 / self.true_mass
        drift = np.abs(inv_m - self.g) * self.q + np.abs(self.f_hat)
        slack = MASS_RTOL * np.maximum(self.alpha, np.maximum(inv_m, self.g) * self.q)
        bad = np.flatnonzero(drift > self.alpha + slack)
        if bad.size:
            i = int(bad[0])
            raise ScenarioError(
                f"{_agent(i)}: true_mass = {self.true_mass[i]:g} gives an unmodelled drift of "
                f"up to |1/m - g|*q + |f_hat| = {drift[i]:.6g}, above alpha = "
                f"{self.alpha[i]:.6g}; expected at most alpha (the bound on |f - f_hat| the "
                f"controller is robust to): raise alpha[{i}] to at least {drift[i]:.6g} or "
                "bring g closer to 1/true_mass", parameter="true_mass", agent=i,
            )

    def _check_disturbance(self) -> None:
        d = self.disturbance
        if d is None:
            return
        if not callable(d):
            raise ScenarioError(f"disturbance = {_show(d)}, expected a callable "
                                "disturbance(t, x1, x2) -> (N,) or None",
                                parameter="disturbance")
        if self.true_mass is not None:
            raise ScenarioError(
                "true_mass and disturbance both describe the plant's unknown drift; give one "
                "(true_mass=None with a disturbance: its value is the whole drift f_i)",
                parameter="disturbance")
        from .band import DisturbanceError, check_band

        try:
            value = d(0.0, np.array(self.x1_0, dtype=float), np.array(self.x2_0, dtype=float))
        except Exception as exc:
            raise DisturbanceError(
                f"disturbance(0, x1_0, x2_0) raised {type(exc).__name__}: {exc}; expected an "
                f"array of {self.n_agents} drifts", time=0.0) from exc
        check_band(self, 0.0, value)

    # ------------------------------------------------------------------ the leader
    def leader_state(self, t):
        """Return the leader's position and velocity at ``t``, checked.

        Parameters
        ----------
        t : float or ndarray
            A time in seconds, or an array of times.

        Returns
        -------
        position, velocity : float or ndarray
            Two floats for a scalar ``t``; two float64 arrays of ``t``'s shape otherwise.

        Raises
        ------
        ScenarioError
            If the leader fails, or returns anything but a pair of finite numbers (scalar
            ``t``) or of arrays broadcastable to ``t``'s shape.
        """
        scalar = np.ndim(t) == 0
        if scalar:
            t = _real_scalar("t", t)
        where = f"leader({float(t)!r})" if scalar else f"leader(t) for t of shape {np.shape(t)}"
        try:
            out = self.leader(t)
        except Exception as exc:  # a user's callable may fail in any way
            raise ScenarioError(
                f"{where} failed: {type(exc).__name__}: {exc}; expected a callable that takes "
                "a float t or an ndarray t and returns (position, velocity)",
                parameter="leader") from exc
        if isinstance(out, str | bytes) or out is None or not np.iterable(out) or (
                isinstance(out, np.ndarray) and out.ndim == 0):
            hint = (" (pass an instance, for example CosineLeader(4.0, 0.2), not the class)"
                    if isinstance(self.leader, type) else "")
            raise ScenarioError(f"{where} returned {_show(out)}, expected a pair (position, "
                                f"velocity){hint}", parameter="leader")
        parts = list(out) if not isinstance(out, np.ndarray) else [out[k] for k in
                                                                   range(out.shape[0])]
        if len(parts) != 2:
            raise ScenarioError(
                f"{where} returned {len(parts)} values ({_show(out)}), expected a pair "
                "(position, velocity)", parameter="leader")
        values = []
        for label, part in zip(("position", "velocity"), parts, strict=True):
            try:
                arr = _to_real(part)
            except _NotReal as bad:
                raise ScenarioError(f"{where} returned the {label} {_show(part)}: {bad.reason}",
                                    parameter="leader") from None
            if scalar:
                if arr.size != 1:
                    raise ScenarioError(
                        f"{where} returned a {label} of shape {arr.shape}, expected one "
                        "number for a scalar t", parameter="leader")
                arr = arr.reshape(())
            else:
                try:
                    arr = np.broadcast_to(arr, np.shape(t))
                except ValueError:
                    raise ScenarioError(
                        f"{where} returned a {label} of shape {arr.shape}, expected the shape "
                        f"of t, {np.shape(t)}", parameter="leader") from None
            bad = np.flatnonzero(~np.isfinite(arr.reshape(-1)))
            if bad.size:
                at = float(t) if scalar else float(np.asarray(t).reshape(-1)[bad[0]])
                raise ScenarioError(
                    f"{where} returned a {label} of {arr.reshape(-1)[bad[0]]} at t = {at:g} s, "
                    "expected finite values (nan or inf)", parameter="leader")
            values.append(float(arr) if scalar else arr)
        return values[0], values[1]

    def _check_leader(self) -> None:
        if not callable(self.leader):
            raise ScenarioError(f"leader = {_show(self.leader)}, expected a callable t -> "
                                "(position, velocity)", parameter="leader")
        self.leader_state(0.0)
        if self.n_steps + 1 <= LEADER_CHECK_POINTS:
            t = self.time_grid
        else:  # evenly spaced grid instants; simulate checks the instants it uses
            t = np.unique(np.linspace(0, self.n_steps, LEADER_CHECK_POINTS).round()) * self.dt
        self._check_leader_speed(t, self.leader_state(t)[1])

    def _check_leader_speed(self, t: np.ndarray, velocity: np.ndarray) -> None:
        if velocity.size == 0:
            return
        peak = float(np.max(np.abs(velocity)))
        if self.k2 < peak:
            k = int(np.argmax(np.abs(velocity)))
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

        Raises
        ------
        ScenarioError
            If a name is not a field of :class:`Scenario`, or the new scenario is invalid.
        """
        fields = [f.name for f in dataclasses.fields(self)]
        unknown = set(changes) - set(fields)
        if unknown:
            raise ScenarioError(f"unknown Scenario field(s): {sorted(unknown)}; the fields are "
                                f"{', '.join(fields)}", parameter=sorted(unknown)[0])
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
            "disturbance": None if self.disturbance is None else repr(self.disturbance),
        }
        for f in dataclasses.fields(self):
            if f.name in ("adjacency", "leader", "name", "disturbance"):
                continue
            val = getattr(self, f.name)
            if isinstance(val, np.ndarray):
                val = val.tolist()
            elif isinstance(val, tuple):
                val = list(val)
            out[f.name] = val
        return out
