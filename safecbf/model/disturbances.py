r"""Drifts that drive the plant: the uncertainty the controllers are designed for (mathematics §9).

The paper's robots are :math:`\dot x_{i2} = f_i + g_i u_i` with only :math:`\hat f_i` known and
:math:`|f_i - \hat f_i| \le \alpha_i`. A *disturbance* is that unknown drift :math:`f_i`
itself, as a function of time and state, ``disturbance(t, x1, x2) -> (N,)``; give it as
``Scenario(disturbance=...)`` and the plant becomes

.. math::

    \dot x_{i1} = x_{i2}, \qquad \dot x_{i2} = d_i(t_k, x_1(t_k), x_2(t_k)) + g_i u_i
    \quad\text{on } [t_k, t_k + \Delta t)

evaluated at each sample and held over the period (so the plant is still integrated
exactly). Every step checks that the drift stays in the band the controller was designed for,
:math:`|d_i - \hat f_i| \le \alpha_i`, and stops the run with a :class:`DisturbanceError`
naming the agent and the time where it does not.

The ready-made adversaries below push as hard as the band allows, each in its own way. They
run inside the compiled run (:mod:`safecbf.run.compiled`); any other callable runs on the
step-by-step path.

>>> from safecbf.scenarios import paper
>>> sc = paper("fig3").replace(true_mass=None)
>>> d = outward(sc)
>>> d(0.0, sc.x1_0, sc.x2_0).tolist()          # alpha * sgn(x1): every robot starts at x1 < 0
[-1.0, -0.39, -0.72, -0.46, -0.49]
>>> windy = sc.replace(disturbance=d)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import ScenarioError
from . import constraints as C
from .band import BAND_RTOL, DisturbanceError, band_excess, check_band
from .scenario import Scenario

__all__ = ["ADVERSARIES", "BAND_RTOL", "Disturbance", "DisturbanceError", "Plant", "along_motion",
           "band_excess", "check_band", "outward", "plant", "random_band", "worst_braking"]

#: Codes of the ready-made drifts inside compiled code (0: the plant's own constant drift).
CONSTANT, OUTWARD, ALONG_MOTION, WORST_BRAKING, RANDOM = 0, 1, 2, 3, 4


@C.jittable
def drift_value(kind, params, table, hold, i, t, x1, x2):
    r"""Agent ``i``'s drift at time ``t`` and state ``(x1, x2)``: one definition for every path.

    ``params`` holds the rows :math:`\hat f`, :math:`\alpha`, :math:`p`, :math:`\gamma`
    (for ``CONSTANT``, row 0 is the drift itself); ``table`` the random levels.

    Parameters
    ----------
    kind : int
        One of the codes above.
    params : ndarray, shape (4, N)
    table : ndarray, shape (S, N)
        Levels in [-1, 1] of :func:`random_band`, one row per ``hold`` seconds.
    hold : float
        Duration of one random level.
    i : int
        Agent.
    t, x1, x2 : float
        Time and the agent's state.

    Returns
    -------
    float
    """
    f_hat, alpha = params[0, i], params[1, i]
    if kind == OUTWARD:  # away from the origin, towards the nearer bound
        return f_hat + alpha * np.sign(x1)
    if kind == ALONG_MOTION:  # with the motion: lengthens every braking distance
        return f_hat + alpha * np.sign(x2)
    if kind == WORST_BRAKING:  # towards the bound whose braking barrier is closer to zero
        p, gamma = params[2, i], params[3, i]
        if C.h_r_plus(x1, x2, p, gamma) <= C.h_r_minus(x1, x2, p, gamma):
            return f_hat + alpha
        return f_hat - alpha
    if kind == RANDOM:
        k = min(int(t / hold), table.shape[0] - 1)
        return f_hat + alpha * table[k, i]
    return f_hat  # CONSTANT


@njit(cache=True)
def _values(kind, params, table, hold, t, x1, x2):
    out = np.empty(x1.shape[0])
    for i in range(x1.shape[0]):
        out[i] = drift_value(kind, params, table, hold, i, t, x1[i], x2[i])
    return out


@dataclass(frozen=True, eq=False)
class Disturbance:
    r"""A ready-made drift: callable as ``d(t, x1, x2) -> (N,)``, and compiled in the run.

    Build one with :func:`outward`, :func:`along_motion`, :func:`worst_braking` or
    :func:`random_band`; it takes the band from the scenario it is built for.

    Attributes
    ----------
    name : str
        Which adversary (a key of :data:`ADVERSARIES`).
    kind : int
        Its code in compiled code.
    params : ndarray, shape (4, N)
        :math:`\hat f`, :math:`\alpha`, :math:`p`, :math:`\gamma` of the scenario.
    table : ndarray, shape (S, N)
        Random levels (one row of zeros for the others).
    hold : float
        Seconds per random level.
    seed : int or None
        The random adversary's seed.
    """

    name: str
    kind: int
    params: np.ndarray
    table: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    hold: float = 1.0
    seed: int | None = None

    def __call__(self, t, x1, x2) -> np.ndarray:
        """Return every agent's drift at time ``t`` and state ``(x1, x2)``, shape (N,)."""
        x1 = np.ascontiguousarray(x1, dtype=float)
        x2 = np.ascontiguousarray(x2, dtype=float)
        n = self.params.shape[1]
        if x1.shape != (n,) or x2.shape != (n,):
            raise ScenarioError(f"{self!r} was built for {n} agents, got states of shape "
                                f"{x1.shape} and {x2.shape}, expected ({n},)",
                                parameter="disturbance")
        return _values(self.kind, self.params, self.table, float(self.hold), float(t), x1, x2)

    def __repr__(self) -> str:
        extra = f", seed={self.seed}, hold={self.hold:g}" if self.kind == RANDOM else ""
        return f"disturbances.{self.name}(N={self.params.shape[1]}{extra})"


def _params(scenario) -> np.ndarray:
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario is {type(scenario).__name__}, expected a Scenario "
                            "(the disturbance takes its band from it)", parameter="scenario")
    return np.ascontiguousarray(np.array(
        [scenario.f_hat, scenario.alpha, scenario.p, scenario.gamma], dtype=float))


def outward(scenario) -> Disturbance:
    r"""Push away from the origin: :math:`d_i = \hat f_i + \alpha_i\,\mathrm{sgn}(x_{i1})`.

    Towards the nearer position bound all the time: the adversary of a robot that must
    stop at a wall.

    Parameters
    ----------
    scenario : Scenario
        Gives :math:`\hat f` and :math:`\alpha`.

    Returns
    -------
    Disturbance
    """
    return Disturbance("outward", OUTWARD, _params(scenario))


def along_motion(scenario) -> Disturbance:
    r"""Push along the motion: :math:`d_i = \hat f_i + \alpha_i\,\mathrm{sgn}(x_{i2})`.

    Every braking takes the longest it may.

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    Disturbance
    """
    return Disturbance("along_motion", ALONG_MOTION, _params(scenario))


def worst_braking(scenario) -> Disturbance:
    r"""Push towards the bound whose braking barrier is closest to zero.

    .. math::

        d_i = \hat f_i + \alpha_i \quad\text{if } h^+_{ri} \le h^-_{ri}, \qquad
        \hat f_i - \alpha_i \quad\text{otherwise}

    (the barriers of the scenario's :math:`p_i` and :math:`\gamma_i`): the drift that
    decreases the nearest barrier fastest for any input.

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    Disturbance
    """
    return Disturbance("worst_braking", WORST_BRAKING, _params(scenario))


def random_band(scenario, seed: int = 0, hold: float = 0.5) -> Disturbance:
    r"""Random piecewise-constant drift in the band: :math:`\hat f_i + \alpha_i r_{ik}`.

    Each agent draws a level :math:`r_{ik}` uniform in :math:`[-1, 1]` for every ``hold``
    seconds of :math:`[0, T]` (``numpy.random.default_rng(seed)``): the same seed gives the
    same drift.

    Parameters
    ----------
    scenario : Scenario
        Gives the band and the horizon ``T``.
    seed : int
        Seed of the levels.
    hold : float
        Seconds each level lasts (> 0).

    Returns
    -------
    Disturbance

    Raises
    ------
    ScenarioError
        If ``hold`` is not a positive number, or ``seed`` not an integer.
    """
    params = _params(scenario)
    if isinstance(hold, bool) or not isinstance(hold, int | float | np.floating) or \
            not np.isfinite(hold) or hold <= 0:
        raise ScenarioError(f"hold = {hold!r}, expected a positive number of seconds",
                            parameter="hold")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ScenarioError(f"seed = {seed!r}, expected an integer", parameter="seed")
    levels = int(np.floor(scenario.T / hold)) + 1
    table = np.random.default_rng(int(seed)).uniform(-1.0, 1.0, (levels, params.shape[1]))
    return Disturbance("random_band", RANDOM, params, np.ascontiguousarray(table),
                       float(hold), int(seed))


#: The ready-made adversaries by name: ``ADVERSARIES[name](scenario)``.
ADVERSARIES = {"outward": outward, "along_motion": along_motion,
               "worst_braking": worst_braking, "random_band": random_band}


@dataclass(frozen=True, eq=False)
class Plant:
    r"""The plant a scenario describes, as the simulators apply it.

    Acceleration over a period: ``gain * w + drift``, with ``drift`` constant (the model's
    :math:`\hat f`, or 0 for the plant of ``true_mass``) or a disturbance evaluated at the
    sample.

    Attributes
    ----------
    gain : ndarray, shape (N,)
        :math:`1/(g_i m_i)` for a true mass, else 1.
    kind, params, table, hold
        The drift in compiled form (:func:`drift_value`); ``kind`` is None for a callable
        that is not a ready-made :class:`Disturbance` (it runs step by step only).
    """

    scenario: object
    gain: np.ndarray
    kind: int | None
    params: np.ndarray
    table: np.ndarray
    hold: float

    @property
    def compiled(self) -> bool:
        """Whether the compiled run can evaluate this drift."""
        return self.kind is not None

    def drift(self, t: float, x1, x2) -> np.ndarray:
        """Return the drift held over the period that starts at ``t`` in state ``(x1, x2)``.

        Parameters
        ----------
        t : float
        x1, x2 : ndarray, shape (N,)

        Returns
        -------
        ndarray, shape (N,)

        Raises
        ------
        DisturbanceError
            If the disturbance leaves its band (or returns the wrong shape).
        """
        if self.kind == CONSTANT:
            return self.params[0]
        d = self.scenario.disturbance
        return check_band(self.scenario, float(t), d(t, np.array(x1), np.array(x2)))


def plant(scenario) -> Plant:
    """Return the plant of ``scenario`` (its gain and its drift).

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    Plant
    """
    sc = scenario
    n = sc.n_agents
    d = sc.disturbance
    if sc.true_mass is not None:
        gain = 1.0 / (sc.g * sc.true_mass)
    else:
        gain = np.ones(n)
    if d is None:
        params = np.zeros((4, n))
        if sc.true_mass is None:
            params[0] = sc.f_hat
        return Plant(sc, gain, CONSTANT, params, np.zeros((1, n)), 1.0)
    if isinstance(d, Disturbance):
        if d.params.shape != (4, n):
            raise ScenarioError(f"disturbance {d!r} was built for a team of "
                                f"{d.params.shape[1]} agents, the scenario has {n}; build it "
                                "from this scenario", parameter="disturbance")
        return Plant(sc, gain, d.kind, np.ascontiguousarray(d.params, dtype=float),
                     np.ascontiguousarray(d.table, dtype=float), float(d.hold))
    return Plant(sc, gain, None, np.zeros((4, n)), np.zeros((1, n)), 1.0)
