r"""Distance barriers to neighbours and obstacles in R^m, what is proved of them, the held gap.

Beyond the paper (mathematics §10). Agent :math:`i` is a double integrator in
:math:`\mathbb R^m` (:math:`m = 1, 2, 3`), :math:`\ddot p_i = w_i + \hat f_i + d_i` with the
paper's bounds read axis by axis (our reconstruction): :math:`|d_{ik}| \le \alpha_i` for the
unknown drift, :math:`|\hat f_{ik}| \le \beta_i`, :math:`|w_{ik}| \le q_i g_i`, and the usable
deceleration :math:`\gamma_i = q_i g_i - \alpha_i - \beta_i` (:func:`usable_deceleration`).

Each condition is one function of a :class:`DistanceInfo` ``s`` that returns its row
coefficients ``(a, b)``: the condition is :math:`a^\top w_i + b \ge 0` in the agent's own
input :math:`w_i` alone, so that each agent solves its own QP. The same source serves every
caller, as the families of :mod:`safecbf.model.constraints` do:

* numpy: ``s`` of one pair (``dp`` of shape (m,)) gives ``a`` of shape (m,) and a float
  ``b``; ``s`` of K pairs stacked (``dp`` of shape (K, m), numbers of shape (K,) or scalars)
  gives ``a`` of shape (K, m) and ``b`` of shape (K,);
* cvxpy: ``a @ w + b >= 0`` with ``w`` a :class:`cvxpy.Variable` of shape (m,);
* Numba: the functions are :func:`~safecbf.model.constraints.jittable`, so compiled code
  calling them with one pair's float arrays gets the same arithmetic (the three primitives
  :func:`inner`, :func:`norm1` and :func:`times` have compiled versions of their own).

====================================  ==============================================
function                              condition
====================================  ==============================================
:func:`braking_distance_row`          :math:`\dot h_{ij} + \rho_4 h_{ij} \ge 0`, agent i's share
:func:`exponential_distance_row`      :math:`\dot\psi_1 + \rho_3\psi_1 \ge 0`, agent i's share
:func:`overlap_row`                   inside the safety distance: push apart at :math:`\gamma_i`
:func:`sampled_braking_distance_row`  over one held period (§11), agent i's share
:func:`sampled_distance_row`          both of the above (``qp2_sd`` in the plane)
====================================  ==============================================

A neighbour and an obstacle are one barrier: an obstacle is a neighbour that never brakes
(``gamma_other = 0``, so the agent takes the whole condition) at the safety distance
:math:`r + D_s` from its centre. :func:`pair_info` and :func:`obstacle_info` build the
information and refuse, in one line, the states the barriers are not defined at (agents at
one position or in collision, an agent inside an obstacle or its margin).

What is proved of feasibility (mathematics §10): :func:`push_away_input` satisfies every
braking-distance row at once when the others the agent must mind lie in one closed orthant as
seen from it; beyond :func:`idle_clearance` a row holds for every input in the box; braking
along :math:`-v` does not satisfy even one row in general. Nothing is proved for the
exponential rows. Between samples, :func:`held_min_distance` is the exact smallest distance
over a period of held accelerations
(:func:`held_gap` the same, compiled: the run's measurement).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.extending import overload, register_jitable

from ..errors import ScenarioError
from .constraints import (
    SAMPLED_DECELERATION_FRACTION,
    braking_end_velocity,
    positive_part,
)


def _inlined(fn):
    """Mark ``fn`` as :data:`~safecbf.model.constraints.jittable` does, inlined where compiled.

    The plane's agent loop calls a distance row once per neighbour; a call that is not
    inlined counts the references of every array of its :class:`DistanceInfo` in and out
    (atomic operations). A new decorator per function: ``register_jitable`` takes its
    ``inline`` keyword out of the keywords it was given, so a shared one inlines only the
    first function it marks. Python callers (numpy arrays, cvxpy) get ``fn`` itself.
    """
    return register_jitable(inline="always")(fn)


__all__ = [
    "DistanceInfo",
    "braking_distance_barrier",
    "braking_distance_hdot",
    "braking_distance_row",
    "braking_distance_row_along",
    "clearance",
    "common_orthant",
    "exponential_distance_barrier",
    "exponential_distance_psi1",
    "exponential_distance_row",
    "exponential_distance_row_along",
    "held_gap",
    "held_min_distance",
    "held_obstacle_distance",
    "held_pair_distance",
    "idle_clearance",
    "inner",
    "inner_along",
    "norm1",
    "norm1_along",
    "obstacle_info",
    "overlap_row",
    "overlap_row_along",
    "pair_info",
    "push_away_input",
    "responsibility",
    "sampled_braking_distance_row",
    "sampled_braking_distance_row_along",
    "sampled_distance_barrier",
    "sampled_distance_row",
    "sampled_distance_row_along",
    "sampled_distance_bound",
    "sampled_distance_margin",
    "times",
    "usable_deceleration",
]


class DistanceInfo(NamedTuple):
    r"""What agent ``i`` knows about one neighbour or obstacle (or K of them, stacked).

    Attributes
    ----------
    dp : ndarray, shape (m,) or (K, m)
        Relative position :math:`\Delta p = p_i - p_j` (obstacle: :math:`p_i - o`).
    dv : ndarray, shape (m,) or (K, m)
        Relative velocity :math:`\Delta v = v_i - v_j` (obstacle: :math:`v_i`).
    gamma : float or ndarray, shape (K,)
        The agent's usable deceleration :math:`\gamma_i`.
    gamma_other : float or ndarray, shape (K,)
        The neighbour's :math:`\gamma_j`; 0 for an obstacle, which does not brake.
    alpha : float or ndarray, shape (K,)
        The agent's per-axis bound on the unknown drift, :math:`|d_{ik}| \le \alpha_i`.
    f_hat : ndarray, shape (m,) or (K, m)
        The agent's nominal drift :math:`\hat f_i`.
    reach : float or ndarray, shape (K,)
        The distance the barriers keep between the centres: :math:`D_s` for a neighbour,
        :math:`r + D_s` for an obstacle of radius :math:`r`.
    rho2, rho3 : float
        Rates of the exponential distance barrier (those of (10)).
    rho4 : float
        Rate of the braking-distance barrier (that of (11)/(12)).
    """

    dp: np.ndarray
    dv: np.ndarray
    gamma: float
    gamma_other: float
    alpha: float
    f_hat: np.ndarray
    reach: float
    rho2: float
    rho3: float
    rho4: float


# --------------------------------------------------------------------------- primitives
def inner(x, y):
    r"""Return :math:`x^\top y` over the last axis (one number per pair).

    Parameters
    ----------
    x, y : ndarray, shape (m,) or (K, m)

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return np.sum(x * y, axis=-1)


@overload(inner)
def _inner_compiled(x, y):
    def impl(x, y):
        total = 0.0
        for k in range(x.shape[0]):
            total += x[k] * y[k]
        return total
    return impl


def norm1(x):
    r"""Return :math:`\|x\|_1` over the last axis (one number per pair).

    Parameters
    ----------
    x : ndarray, shape (m,) or (K, m)

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return np.sum(np.abs(x), axis=-1)


@overload(norm1, inline="always")
def _norm1_compiled(x):
    def impl(x):
        total = 0.0
        for k in range(x.shape[0]):
            total += abs(x[k])
        return total
    return impl


def times(c, x):
    r"""Return :math:`c\,x`, with one number :math:`c` per pair (a vector :math:`x` per pair).

    Parameters
    ----------
    c : float or ndarray, shape (K,)
    x : ndarray, shape (m,) or (K, m)

    Returns
    -------
    ndarray, shape of ``x``
    """
    return np.asarray(c)[..., None] * x


@overload(times, inline="always")
def _times_compiled(c, x):
    return lambda c, x: c * x


def inner_along(c, x, y):
    r"""Return :math:`(c\,x)^\top y`, ``inner(times(c, x), y)`` (one number per pair).

    Compiled, the same sum (the same bits) without forming :math:`c\,x`: the rows along
    :math:`\Delta p` (``*_row_along``) are read so in the plane's step, which allocates
    nothing per neighbour.

    Parameters
    ----------
    c : float or ndarray, shape (K,)
    x, y : ndarray, shape (m,) or (K, m)

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return inner(times(c, x), y)


@overload(inner_along)  # not inlined: as inner, its inlined loop trips Numba's IR check
def _inner_along_compiled(c, x, y):
    def impl(c, x, y):
        total = 0.0
        for k in range(x.shape[0]):
            total += (c * x[k]) * y[k]
        return total
    return impl


def norm1_along(c, x):
    r"""Return :math:`\|c\,x\|_1`, ``norm1(times(c, x))``, as :func:`inner_along` does.

    Parameters
    ----------
    c : float or ndarray, shape (K,)
    x : ndarray, shape (m,) or (K, m)

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return norm1(times(c, x))


@overload(norm1_along, inline="always")
def _norm1_along_compiled(c, x):
    def impl(c, x):
        total = 0.0
        for k in range(x.shape[0]):
            total += abs(c * x[k])
        return total
    return impl


# --------------------------------------------------------------------------- barriers
@_inlined
def clearance(s: DistanceInfo):
    r"""Return the room before the safety distance, :math:`e = \|\Delta p\| - (r + D_s)`.

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return np.sqrt(inner(s.dp, s.dp)) - s.reach


@_inlined
def responsibility(s: DistanceInfo):
    r"""Return the agent's share of the pair's condition, :math:`\gamma_i/(\gamma_i + \gamma_j)`.

    1 for an obstacle (:math:`\gamma_j = 0`): the agent takes the whole condition.

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return s.gamma / (s.gamma + s.gamma_other)


@_inlined
def braking_distance_barrier(s: DistanceInfo):
    r"""Braking-distance barrier :math:`h_{ij}` (§10; Wang, Ames & Egerstedt 2017).

    .. math::

        h_{ij} = \sqrt{2\Gamma_{ij}\,(\|\Delta p\| - r - D_s)}
        + \frac{\Delta p^\top\Delta v}{\|\Delta p\|}, \qquad
        \Gamma_{ij} = \gamma_i + \gamma_j

    (:math:`r = 0` for a neighbour, :math:`\gamma_j = 0` for an obstacle). Non-negative
    exactly when the pair, decelerating their relative motion along the line between them at
    :math:`\Gamma_{ij}`, stop closing in before the safety distance.

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    float or ndarray, shape (K,)
    """
    d = np.sqrt(inner(s.dp, s.dp))
    return np.sqrt(2.0 * (s.gamma + s.gamma_other) * (d - s.reach)) + inner(s.dp, s.dv) / d


@_inlined
def braking_distance_hdot(s: DistanceInfo, da):
    r"""Time derivative of :func:`braking_distance_barrier` at relative acceleration ``da``.

    With :math:`d = \|\Delta p\|`, :math:`\hat n = \Delta p/d`, the radial speed
    :math:`\sigma = \hat n^\top\Delta v` and :math:`z = \sqrt{2\Gamma_{ij}(d - r - D_s)}`:

    .. math::

        \dot h_{ij} = \frac{\Gamma_{ij}\,\sigma}{z} + \frac{\|\Delta v\|^2 - \sigma^2}{d}
        + \hat n^\top\Delta a

    Parameters
    ----------
    s : DistanceInfo
    da : ndarray, shape of ``s.dp``
        Relative acceleration :math:`\Delta a = \ddot p_i - \ddot p_j` (obstacle:
        :math:`\ddot p_i`).

    Returns
    -------
    float or ndarray, shape (K,)
    """
    d = np.sqrt(inner(s.dp, s.dp))
    big_gamma = s.gamma + s.gamma_other
    radial = inner(s.dp, s.dv) / d
    z = np.sqrt(2.0 * big_gamma * (d - s.reach))
    return (big_gamma * radial / z + (inner(s.dv, s.dv) - radial * radial) / d
            + inner(s.dp, da) / d)


@_inlined
def braking_distance_row(s: DistanceInfo):
    r"""Agent ``i``'s share of the robust braking-distance condition (§10): ``a @ w + b >= 0``.

    .. math::

        \hat n^\top w_i + \hat n^\top\hat f_i - \alpha_i\|\hat n\|_1
        + \frac{\gamma_i}{\gamma_i + \gamma_j}\Big(\frac{\Gamma_{ij}\,\sigma}{z}
        + \frac{\|\Delta v\|^2 - \sigma^2}{d} + \rho_4 h_{ij}\Big) \ge 0

    in the notation of :func:`braking_distance_hdot`: ``a`` is :math:`\hat n`, ``b`` the rest.
    :math:`-\alpha_i\|\hat n\|_1` is the least :math:`\hat n^\top d_i` over the box
    :math:`|d_{ik}| \le \alpha_i`. Agent ``j``'s row is the same function of its own
    information (:math:`\hat n` and :math:`\Delta v` change sign, the bracket does not), and
    the two rows add up to the pair's robust condition :math:`\dot h_{ij} + \rho_4 h_{ij} \ge 0`
    for every drift in both bands.

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    a : ndarray, shape (m,) or (K, m)
    b : float or ndarray, shape (K,)
    """
    c, b = braking_distance_row_along(s)
    return times(c, s.dp), b


@_inlined
def braking_distance_row_along(s: DistanceInfo):
    r"""Return :func:`braking_distance_row` as ``(c, b)``: its normal is ``c * s.dp``.

    The formula itself (:func:`braking_distance_row` forms the normal); :math:`c = 1/d`.
    Every normal of a distance row lies along :math:`\Delta p`, so the compiled step writes
    ``c * dp`` into its rows and allocates nothing per neighbour.

    Returns
    -------
    c, b : float or ndarray, shape (K,)
    """
    d = np.sqrt(inner(s.dp, s.dp))
    c = 1.0 / d
    big_gamma = s.gamma + s.gamma_other
    radial = inner_along(c, s.dp, s.dv)
    z = np.sqrt(2.0 * big_gamma * (d - s.reach))
    bracket = (big_gamma * radial / z + (inner(s.dv, s.dv) - radial * radial) / d
               + s.rho4 * (z + radial))
    return c, (inner_along(c, s.dp, s.f_hat) - s.alpha * norm1_along(c, s.dp)
               + responsibility(s) * bracket)


@_inlined
def sampled_distance_bound(s: DistanceInfo, dt, a_bar):
    r"""Distance kept at the samples, :math:`\bar D = r + D_s + \bar a\,\Delta t^2/8` (§11).

    Along the pair's direction :math:`\hat n` at a sample, :math:`s = \hat n^\top\Delta p` is
    a scalar double integrator whose acceleration is at most :math:`\bar a` in size, so it
    dips below its chord by at most :math:`\bar a\Delta t^2/8` (as §9's position bound); with
    both ends at :math:`\bar D` or beyond, :math:`\|\Delta p\| \ge s \ge r + D_s` throughout.

    Parameters
    ----------
    s : DistanceInfo
    dt : float
        Sampling period.
    a_bar : float
        Bound on the relative acceleration's norm :math:`\|\ddot p_i - \ddot p_j\|` over the
        period (obstacle: :math:`\|\ddot p_i\|`), for every input and drift allowed.

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return s.reach + a_bar * dt * dt / 8


@_inlined
def sampled_distance_margin(s: DistanceInfo, dt, a_bar):
    r"""Return the margin for the turn of the pair's direction, :math:`\varepsilon` (§11).

    :math:`\varepsilon = \bar a^2\Delta t^3/(16\bar D)`, a radial speed, with
    :math:`\bar D` of :func:`sampled_distance_bound` (positive whenever
    :math:`\bar a\Delta t > 0`, even with :math:`r + D_s = 0`).

    With :math:`\tau` the offset across :math:`\hat n` (0 at the sample), :math:`d\dot d =
    s\dot s + \tau^\top\dot\tau` and over a period :math:`\tau^\top\dot\tau \ge -\bar a^2
    \Delta t^3/16` for any acceleration of norm at most :math:`\bar a` (§11); the row keeps
    :math:`d \ge s \ge \bar D` at the period's end, so there :math:`\dot d \ge \dot s -
    \varepsilon` where :math:`\dot s \le 0`, and :math:`\dot d \ge -\varepsilon` otherwise.

    Parameters
    ----------
    s : DistanceInfo
    dt, a_bar : float
        As :func:`sampled_distance_bound`.

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return a_bar * a_bar * dt * dt * dt / (16 * sampled_distance_bound(s, dt, a_bar))


@_inlined
def sampled_distance_barrier(s: DistanceInfo, dt, a_bar):
    r"""Return the sampled-data distance barrier at a sample (§11): ``>= 0`` in its safe set.

    .. math::

        h^s_{ij} = \|\Delta p\| - \bar D - \frac{\max(-\sigma, 0)^2}{2\Gamma^s_{ij}},
        \qquad \Gamma^s_{ij} = 0.999\,(\gamma_i + \gamma_j)

    (§9's :math:`h^-` of the scalar :math:`s = \|\Delta p\|`, radial speed :math:`\sigma =
    \hat n^\top\Delta v`, bound :func:`sampled_distance_bound`): the pair, decelerating along
    :math:`\hat n` at :math:`\Gamma^s_{ij}`, stops before :math:`\bar D`.

    Parameters
    ----------
    s : DistanceInfo
    dt, a_bar : float
        As :func:`sampled_distance_bound`.

    Returns
    -------
    float or ndarray, shape (K,)
    """
    d = np.sqrt(inner(s.dp, s.dp))
    radial = inner(s.dp, s.dv) / d
    gamma_s = SAMPLED_DECELERATION_FRACTION * (s.gamma + s.gamma_other)
    return d - sampled_distance_bound(s, dt, a_bar) - positive_part(-radial) ** 2 / (2 * gamma_s)


@_inlined
def sampled_braking_distance_row(s: DistanceInfo, dt, a_bar):
    r"""Agent ``i``'s share of the pair's condition over one held period (§11): ``a @ w + b >= 0``.

    §9's (S2) for the scalar :math:`s = \hat n^\top\Delta p` with the lower bound
    :math:`\bar D + \varepsilon^2/(2\Gamma^s_{ij})` and the radial speed lowered by
    :math:`\varepsilon` (:func:`sampled_distance_margin`): the relative acceleration along
    :math:`\hat n`, at its worst over both drifts' bands, must be at least

    .. math::

        B = \frac{-y^*(R) - \sigma_\varepsilon}{\Delta t}, \qquad
        R = \|\Delta p\| - \bar D - \frac{\varepsilon^2}{2\Gamma^s_{ij}}
        + \sigma_\varepsilon\frac{\Delta t}{2}, \qquad \sigma_\varepsilon = \sigma - \varepsilon

    with :math:`y^*` of :func:`~safecbf.model.constraints.braking_end_velocity` at
    :math:`\Gamma^s_{ij}`. That acceleration is :math:`\sum (\pm\hat n)^\top w + (\pm\hat
    n)^\top\hat f - \alpha\|\hat n\|_1` over the two agents, linear in each one's input, so
    the condition is split by :func:`responsibility`:

    .. math::

        \hat n^\top w_i + \hat n^\top\hat f_i - \alpha_i\|\hat n\|_1
        - \frac{\gamma_i}{\gamma_i + \gamma_j}\,B \ge 0

    If both rows hold and the pair starts the period in :func:`sampled_distance_barrier`'s
    safe set, then for every drift in the bands the distance stays at least :math:`r + D_s`
    over the period and the pair is in the safe set again at the next sample (§11).

    Parameters
    ----------
    s : DistanceInfo
    dt, a_bar : float
        As :func:`sampled_distance_bound`.

    Returns
    -------
    a : ndarray, shape (m,) or (K, m)
    b : float or ndarray, shape (K,)
    """
    c, b = sampled_braking_distance_row_along(s, dt, a_bar)
    return times(c, s.dp), b


@_inlined
def sampled_braking_distance_row_along(s: DistanceInfo, dt, a_bar):
    r"""Return :func:`sampled_braking_distance_row` as ``(c, b)``: its normal is ``c * s.dp``.

    The formula itself, as :func:`braking_distance_row_along` is; :math:`c = 1/d`.

    Returns
    -------
    c, b : float or ndarray, shape (K,)
    """
    d = np.sqrt(inner(s.dp, s.dp))
    c = 1.0 / d
    gamma_s = SAMPLED_DECELERATION_FRACTION * (s.gamma + s.gamma_other)
    eps = sampled_distance_margin(s, dt, a_bar)
    rate = inner_along(c, s.dp, s.dv) - eps
    room = d - sampled_distance_bound(s, dt, a_bar) - eps * eps / (2 * gamma_s) + rate * dt / 2
    need = (-braking_end_velocity(room, dt, gamma_s) - rate) / dt
    return c, (inner_along(c, s.dp, s.f_hat) - s.alpha * norm1_along(c, s.dp)
               - responsibility(s) * need)


@_inlined
def sampled_distance_row(s: DistanceInfo, dt, a_bar):
    r"""Return the distance row of ``qp2_sd`` in the plane: (D1) and the period's at once (§11).

    :func:`braking_distance_row` and :func:`sampled_braking_distance_row` have the same
    normal :math:`\hat n`, so asking both is one row with the smaller ``b``. The period's row
    carries the guarantee between samples; (D1)'s decay term :math:`\rho_4 h_{ij}` slows the
    approach long before the braking distance, which the period's row alone does not (it
    lets a pair ride its boundary, where a step made infeasible by a squeeze has no room).
    Not finite where (D1) is not (a pair within the safety distance).

    Parameters
    ----------
    s : DistanceInfo
    dt, a_bar : float
        As :func:`sampled_distance_bound`.

    Returns
    -------
    a : ndarray, shape (m,) or (K, m)
    b : float or ndarray, shape (K,)
    """
    c, b = sampled_distance_row_along(s, dt, a_bar)
    return times(c, s.dp), b


@_inlined
def sampled_distance_row_along(s: DistanceInfo, dt, a_bar):
    r"""Return :func:`sampled_distance_row` as ``(c, b)``: its normal is ``c * s.dp``.

    Returns
    -------
    c, b : float or ndarray, shape (K,)
    """
    c, b_decay = braking_distance_row_along(s)
    _, b_period = sampled_braking_distance_row_along(s, dt, a_bar)
    return c, np.minimum(b_decay, b_period)


@_inlined
def exponential_distance_barrier(s: DistanceInfo):
    r"""Exponential (high-order) distance barrier :math:`h^e_{ij} = \|\Delta p\|^2 - (r + D_s)^2`.

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return inner(s.dp, s.dp) - s.reach * s.reach


@_inlined
def exponential_distance_psi1(s: DistanceInfo):
    r"""Return :math:`\psi_1 = \dot h^e_{ij} + \rho_2 h^e_{ij}` of the exponential barrier.

    :math:`\psi_1 = 2\Delta p^\top\Delta v + \rho_2 h^e_{ij}`. The exponential barrier's safe
    set is :math:`h^e_{ij} \ge 0` and :math:`\psi_1 \ge 0` (the two initial conditions of (10)).

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    float or ndarray, shape (K,)
    """
    return 2.0 * inner(s.dp, s.dv) + s.rho2 * exponential_distance_barrier(s)


@_inlined
def exponential_distance_row(s: DistanceInfo):
    r"""Agent ``i``'s share of the robust exponential distance condition (§10): ``a @ w + b >= 0``.

    :math:`\dot\psi_1 + \rho_3\psi_1 = \ddot h^e + (\rho_2 + \rho_3)\dot h^e + \rho_2\rho_3 h^e
    \ge 0`, the counterpart of (10), split as :func:`braking_distance_row` is:

    .. math::

        2\Delta p^\top w_i + 2\Delta p^\top\hat f_i - 2\alpha_i\|\Delta p\|_1
        + \frac{\gamma_i}{\gamma_i + \gamma_j}\Big(2\|\Delta v\|^2
        + 2(\rho_2 + \rho_3)\Delta p^\top\Delta v + \rho_2\rho_3 h^e_{ij}\Big) \ge 0

    Parameters
    ----------
    s : DistanceInfo

    Returns
    -------
    a : ndarray, shape (m,) or (K, m)
    b : float or ndarray, shape (K,)
    """
    c, b = exponential_distance_row_along(s)
    return times(c, s.dp), b


@_inlined
def exponential_distance_row_along(s: DistanceInfo):
    r"""Return :func:`exponential_distance_row` as ``(c, b)``: its normal is ``c * s.dp``, c = 2.

    Returns
    -------
    c, b : float or ndarray, shape (K,)
    """
    bracket = (2.0 * inner(s.dv, s.dv) + 2.0 * (s.rho2 + s.rho3) * inner(s.dp, s.dv)
               + s.rho2 * s.rho3 * exponential_distance_barrier(s))
    return 2.0, (2.0 * inner(s.dp, s.f_hat) - 2.0 * s.alpha * norm1(s.dp)
                 + responsibility(s) * bracket)


@_inlined
def overlap_row(s: DistanceInfo):
    r"""Return the row the least-violation policy keeps for a pair inside its safety distance.

    Inside :math:`\|\Delta p\| \le r + D_s` the braking-distance barrier is not defined (its
    square root is not real), so :func:`braking_distance_row` is not finite and the step is
    infeasible. What the least-violation policy (mathematics §11) asks for instead is the
    largest demand (D2) makes at :math:`h_{ij} = 0`, the agent's whole usable deceleration
    away from the other:

    .. math::

        \hat n^\top w_i + \hat n^\top\hat f_i - \alpha_i\|\hat n\|_1 - \gamma_i \ge 0

    One such row alone is met by :func:`push_away_input` (Proposition 10.1's argument, with
    :math:`\|\hat n\|_1 \ge 1`); it is never part of a feasible QP, only of the policy's
    problem.

    Parameters
    ----------
    s : DistanceInfo
        ``dp`` not zero (a direction is needed).

    Returns
    -------
    a : ndarray, shape (m,) or (K, m)
    b : float or ndarray, shape (K,)
    """
    c, b = overlap_row_along(s)
    return times(c, s.dp), b


@_inlined
def overlap_row_along(s: DistanceInfo):
    r"""Return :func:`overlap_row` as ``(c, b)``: its normal is ``c * s.dp``, :math:`c = 1/d`.

    Returns
    -------
    c, b : float or ndarray, shape (K,)
    """
    c = 1.0 / np.sqrt(inner(s.dp, s.dp))
    return c, inner_along(c, s.dp, s.f_hat) - s.alpha * norm1_along(c, s.dp) - s.gamma


# --------------------------------------------------------------------------- information
def usable_deceleration(w_max, alpha, beta):
    r"""Return the paper's usable deceleration :math:`\gamma_i = q_i g_i - \alpha_i - \beta_i`.

    Parameters
    ----------
    w_max, alpha, beta : float or ndarray, shape (N,)
        The input authority :math:`q_i g_i` and the two drift bounds, per axis.

    Returns
    -------
    float or ndarray, shape (N,)

    Raises
    ------
    ScenarioError
        If some :math:`\gamma_i \le 0` (Theorem 2's assumption fails).
    """
    gamma = np.asarray(w_max, dtype=float) - np.asarray(alpha, dtype=float) - np.asarray(
        beta, dtype=float)
    bad = np.flatnonzero(~(np.atleast_1d(gamma) > 0))
    if bad.size:
        k = int(bad[0])
        value = float(np.atleast_1d(gamma)[k])
        raise ScenarioError(f"agent {k + 1}: q g - alpha - beta = {value!r}, expected > 0 "
                            "(the usable deceleration)", parameter="gamma",
                            agent=k if gamma.ndim else None)
    return gamma if gamma.ndim else float(gamma)


def _vector(name, x, m=None):
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.shape[0] not in (1, 2, 3) or (m is not None and x.shape[0] != m):
        want = f"({m},)" if m is not None else "(m,) with m = 1, 2 or 3"
        raise ScenarioError(f"{name} has shape {x.shape}, expected {want}", parameter=name)
    if not np.all(np.isfinite(x)):
        raise ScenarioError(f"{name} = {x.tolist()}, expected finite numbers", parameter=name)
    return x


def _number(name, x, allow_zero=False):
    x = float(x)
    if not math.isfinite(x) or not (x >= 0 if allow_zero else x > 0):
        raise ScenarioError(f"{name} = {x!r}, expected {'>= 0' if allow_zero else '> 0'}",
                            parameter=name)
    return x


def pair_info(i, j, p_i, v_i, p_j, v_j, gamma_i, gamma_j, alpha_i, f_hat_i, D_s,
              rho2=1.0, rho3=1.0, rho4=1.0, inside: bool = False) -> DistanceInfo:
    r"""Return agent ``i``'s information about neighbour ``j``, refusing a collision.

    Parameters
    ----------
    i, j : int
        Zero-based indices of the agent and its neighbour (for the message).
    p_i, v_i, p_j, v_j : array_like, shape (m,)
        Positions and velocities.
    gamma_i, gamma_j : float
        Usable decelerations (:func:`usable_deceleration`).
    alpha_i : float
        Agent ``i``'s per-axis bound on the unknown drift.
    f_hat_i : array_like, shape (m,)
        Agent ``i``'s nominal drift.
    D_s : float
        Safety distance between the centres.
    rho2, rho3, rho4 : float
        Rates (:class:`DistanceInfo`).
    inside : bool
        Accept a pair within the safety distance, for the exponential rows, which are defined
        there (:func:`exponential_distance_row` needs no square root and no direction; the
        compiled QP1 step solves its QP at such a state, and the reference must too).

    Returns
    -------
    DistanceInfo

    Raises
    ------
    ScenarioError
        Shapes that disagree, a non-positive rate or deceleration, or (unless ``inside``)
        :math:`\|p_i - p_j\| \le D_s`: the braking-distance barrier is not defined there (at
        :math:`\Delta p = 0` not even a direction is).
    """
    p_i = _vector("p_i", p_i)
    m = p_i.shape[0]
    s = DistanceInfo(p_i - _vector("p_j", p_j, m), _vector("v_i", v_i, m) - _vector("v_j", v_j, m),
                     _number("gamma_i", gamma_i), _number("gamma_j", gamma_j),
                     _number("alpha_i", alpha_i, True), _vector("f_hat_i", f_hat_i, m),
                     _number("D_s", D_s, True), _number("rho2", rho2), _number("rho3", rho3),
                     _number("rho4", rho4))
    d = float(np.sqrt(inner(s.dp, s.dp)))
    if not (inside or d > s.reach):
        what = "at the same position" if d == 0 else "in collision"
        raise ScenarioError(f"agents {i + 1} and {j + 1} are {what}: |p_{i + 1} - p_{j + 1}| = "
                            f"{d!r}, expected > D_s = {s.reach!r}", parameter="p", agent=i)
    return s


def obstacle_info(i, k, p_i, v_i, center, radius, gamma_i, alpha_i, f_hat_i, D_s,
                  rho2=1.0, rho3=1.0, rho4=1.0, inside: bool = False) -> DistanceInfo:
    r"""Return agent ``i``'s information about obstacle ``k``, refusing an agent inside it.

    Parameters
    ----------
    i, k : int
        Zero-based indices of the agent and the obstacle (for the message).
    p_i, v_i : array_like, shape (m,)
        The agent's position and velocity.
    center : array_like, shape (m,)
        The obstacle's centre :math:`o` (a disc for m = 2, a ball for m = 3).
    radius : float
        Its radius :math:`r \ge 0`.
    gamma_i, alpha_i, f_hat_i, rho2, rho3, rho4, inside
        As for :func:`pair_info`.
    D_s : float
        Safety distance kept from the obstacle's surface.

    Returns
    -------
    DistanceInfo
        With ``gamma_other = 0`` (the agent takes the whole condition) and
        ``reach = radius + D_s``.

    Raises
    ------
    ScenarioError
        Shapes that disagree, or (unless ``inside``) :math:`\|p_i - o\| \le r + D_s`.
    """
    p_i = _vector("p_i", p_i)
    m = p_i.shape[0]
    reach = _number("radius", radius, True) + _number("D_s", D_s, True)
    s = DistanceInfo(p_i - _vector("center", center, m), _vector("v_i", v_i, m),
                     _number("gamma_i", gamma_i), 0.0, _number("alpha_i", alpha_i, True),
                     _vector("f_hat_i", f_hat_i, m), reach, _number("rho2", rho2),
                     _number("rho3", rho3), _number("rho4", rho4))
    d = float(np.sqrt(inner(s.dp, s.dp)))
    if not (inside or d > reach):
        raise ScenarioError(f"agent {i + 1} is inside obstacle {k + 1} or its margin: "
                            f"|p_{i + 1} - o_{k + 1}| = {d!r}, expected > r + D_s = {reach!r}",
                            parameter="p", agent=i)
    return s


# --------------------------------------------------------------------------- feasibility (§10)
def common_orthant(directions):
    r"""Return the closed orthant every row's direction lies in, as a sign vector, or ``None``.

    A sign vector :math:`\sigma \in \{-1, 1\}^m` with :math:`\sigma_k a_{lk} \ge 0` for every
    row :math:`l` and axis :math:`k`; ``None`` if the directions share no closed orthant.

    Parameters
    ----------
    directions : array_like, shape (K, m)
        The rows' ``a`` (any positive multiple of :math:`\hat n`, from the other to the agent).

    Returns
    -------
    ndarray of shape (m,), or None
        Where every direction has a zero component, :math:`\sigma_k = +1`.
    """
    a = np.atleast_2d(np.asarray(directions, dtype=float))
    up, down = np.all(a >= 0, axis=0), np.all(a <= 0, axis=0)
    if not np.all(up | down):
        return None
    return np.where(up, 1.0, -1.0)


def push_away_input(directions, w_max):
    r"""Return the input of Proposition 10.1: full authority away from every other, per axis.

    :math:`w_i = q_i g_i\,\sigma` with :math:`\sigma` of :func:`common_orthant`, so that
    :math:`\hat n_l^\top w_i = q_i g_i\|\hat n_l\|_1` for every row :math:`l`, the largest value
    the box allows. At every state where each barrier is non-negative it satisfies every
    braking-distance row at once (mathematics §10).

    Parameters
    ----------
    directions : array_like, shape (K, m)
        The rows' ``a``.
    w_max : float
        :math:`q_i g_i`.

    Returns
    -------
    ndarray of shape (m,), or None
        ``None`` when the directions share no closed orthant (nothing is proved then).
    """
    sigma = common_orthant(directions)
    return None if sigma is None else float(w_max) * sigma


def idle_clearance(gamma, gamma_other, a_max, speed, rho4, m):
    r"""Clearance beyond which a braking-distance row holds for every input (Lemma 10.2).

    With :math:`\Gamma = \gamma_i + \gamma_j`, :math:`V \ge |\hat n^\top\Delta v|`,
    :math:`K = \sqrt m\,a^{\max}_i\,\Gamma/\gamma_i` and
    :math:`a^{\max}_i = q_i g_i + \alpha_i + \beta_i`:

    .. math::

        e^* = \frac{z^{*2}}{2\Gamma}, \qquad
        z^* = \frac{\rho_4 V + K + \sqrt{(\rho_4 V + K)^2 + 4\rho_4\Gamma V}}{2\rho_4}

    At a clearance :math:`\|\Delta p\| - r - D_s \ge e^*` the row is non-negative for every
    :math:`w_i` in the box and every :math:`|\hat f_{ik}| \le \beta_i`.

    Parameters
    ----------
    gamma, gamma_other : float
        :math:`\gamma_i` and :math:`\gamma_j` (0 for an obstacle).
    a_max : float
        :math:`a^{\max}_i`.
    speed : float
        A bound :math:`V` on the relative speed (per-axis velocity bounds give
        :math:`\sqrt m\,(v_i + v_j)`, and :math:`\sqrt m\,v_i` for an obstacle).
    rho4 : float
    m : int
        Dimension.

    Returns
    -------
    float
    """
    big_gamma = gamma + gamma_other
    k = math.sqrt(m) * a_max * big_gamma / gamma
    lin = rho4 * speed + k
    z = (lin + math.sqrt(lin * lin + 4.0 * rho4 * big_gamma * speed)) / (2.0 * rho4)
    return z * z / (2.0 * big_gamma)


# --------------------------------------------------------------------------- between samples
def _held_min_one(dp, dv, da, dt):
    # (1/2) d/dtau |dp + dv tau + da tau^2/2|^2 = c3 tau^3 + c2 tau^2 + c1 tau + c0
    c3, c2 = 0.5 * float(np.dot(da, da)), 1.5 * float(np.dot(dv, da))
    c1, c0 = float(np.dot(dv, dv) + np.dot(dp, da)), float(np.dot(dp, dv))

    def slope(t):
        return ((c3 * t + c2) * t + c1) * t + c0

    def curvature(t):
        return (3.0 * c3 * t + 2.0 * c2) * t + c1

    candidates = [0.0, dt]
    if c3 != 0 or c2 != 0 or c1 != 0:  # else the slope is a constant: no stationary point
        for root in np.roots([c3, c2, c1, c0]):
            t = min(max(float(root.real), 0.0), dt)
            for _ in range(2):  # Newton on the cubic from the root found, kept in the period
                c = curvature(t)
                if c > 0:
                    t = min(max(t - slope(t) / c, 0.0), dt)
            candidates.append(t)
    best, tau = math.inf, 0.0
    for t in candidates:
        x = dp + dv * t + 0.5 * da * (t * t)
        val = math.sqrt(float(np.dot(x, x)))
        if val < best:
            best, tau = val, t
    return best, tau


def held_min_distance(dp, dv, da, dt):
    r"""Return the exact smallest :math:`\|\Delta p(\tau)\|` over a period of held accelerations.

    With the relative acceleration :math:`\Delta a` constant over the period,
    :math:`\Delta p(\tau) = \Delta p + \Delta v\,\tau + \Delta a\,\tau^2/2`, and
    :math:`\phi(\tau) = \|\Delta p(\tau)\|^2` is a quartic whose derivative is the cubic

    .. math::

        \tfrac12\phi'(\tau) = \tfrac12\|\Delta a\|^2\tau^3 + \tfrac32\Delta v^\top\Delta a\,\tau^2
        + (\|\Delta v\|^2 + \Delta p^\top\Delta a)\,\tau + \Delta p^\top\Delta v.

    The minimum over :math:`[0, \Delta t]` is at an end or at a real root of the cubic inside
    the period. The candidates are the two ends and the real parts of the cubic's roots
    (``numpy.roots``) clipped to the period and polished by two Newton steps; every candidate
    is a point of the period, so the value returned is attained, and it is the minimum up to
    rounding.

    Parameters
    ----------
    dp, dv, da : array_like, shape (m,) or (K, m)
        Relative position, velocity and held acceleration at the period's start; K pairs are
        done one after the other.
    dt : float
        The period, ``>= 0``.

    Returns
    -------
    distance : float or ndarray, shape (K,)
        :math:`\min_{0 \le \tau \le \Delta t}\|\Delta p(\tau)\|`.
    tau : float or ndarray, shape (K,)
        Where it is attained.

    Raises
    ------
    ScenarioError
        A negative or non-finite ``dt``, or shapes that disagree.
    """
    dt = float(dt)
    if not (dt >= 0 and math.isfinite(dt)):
        raise ScenarioError(f"dt = {dt!r}, expected a finite period >= 0", parameter="dt")
    dp, dv, da = (np.asarray(x, dtype=float) for x in (dp, dv, da))
    if not dp.shape == dv.shape == da.shape or dp.ndim not in (1, 2):
        raise ScenarioError(f"dp, dv, da have shapes {dp.shape}, {dv.shape}, {da.shape}; "
                            "expected one shape, (m,) or (K, m)", parameter="dp")
    if dp.ndim == 1:
        return _held_min_one(dp, dv, da, dt)
    out = np.array([_held_min_one(a, b, c, dt) for a, b, c in zip(dp, dv, da, strict=True)])
    out = out.reshape(-1, 2)
    return out[:, 0], out[:, 1]


@njit(cache=True)
def _gap_at(dp, dv, da, t):
    s = 0.0
    for k in range(dp.shape[0]):
        y = dp[k] + dv[k] * t + 0.5 * da[k] * (t * t)
        s += y * y
    return math.sqrt(s)


@njit(cache=True)
def _cubic(c3, c2, c1, c0, t):
    return ((c3 * t + c2) * t + c1) * t + c0


@njit(cache=True)
def held_gap(dp, dv, da, dt):
    r"""Return the exact smallest :math:`\|\Delta p + \Delta v\tau + \Delta a\tau^2/2\|` on [0, dt].

    The quartic of :func:`held_min_distance`, compiled (the plane run's measurement): its
    minimum is at an end or at a root of the cubic :math:`\tfrac12\phi'`. The cubic's own
    stationary points (a quadratic's roots) split the period into at most three pieces on which
    it is monotone; a piece whose ends differ in sign holds one root, found by bisection to the
    last bit of :math:`\tau`. Every candidate is a point of the period, so the value is attained.

    Parameters
    ----------
    dp, dv, da : ndarray, shape (m,)
    dt : float

    Returns
    -------
    distance, tau : float
    """
    c3, c2, c1, c0 = 0.0, 0.0, 0.0, 0.0
    for k in range(dp.shape[0]):
        c3 += 0.5 * da[k] * da[k]
        c2 += 1.5 * dv[k] * da[k]
        c1 += dv[k] * dv[k] + dp[k] * da[k]
        c0 += dp[k] * dv[k]
    cuts = np.empty(4)
    cuts[0] = 0.0
    nc = 1
    # stationary points of the cubic: 3 c3 t^2 + 2 c2 t + c1 = 0
    qa, qb, qc = 3.0 * c3, 2.0 * c2, c1
    roots = np.empty(2)
    nr = 0
    if qa != 0.0:
        disc = qb * qb - 4.0 * qa * qc
        if disc >= 0.0:
            sq = math.sqrt(disc)
            qq = -0.5 * (qb + (sq if qb >= 0.0 else -sq))
            if qq != 0.0:
                roots[0], roots[1] = qq / qa, qc / qq
                nr = 2
            else:
                roots[0] = 0.0
                nr = 1
    elif qb != 0.0:
        roots[0] = -qc / qb
        nr = 1
    if nr == 2 and roots[0] > roots[1]:
        roots[0], roots[1] = roots[1], roots[0]
    for r in range(nr):
        if 0.0 < roots[r] < dt:
            cuts[nc] = roots[r]
            nc += 1
    cuts[nc] = dt
    nc += 1
    best, tau = _gap_at(dp, dv, da, 0.0), 0.0
    end = _gap_at(dp, dv, da, dt)
    if end < best:
        best, tau = end, dt
    for piece in range(nc - 1):
        lo, hi = cuts[piece], cuts[piece + 1]
        glo, ghi = _cubic(c3, c2, c1, c0, lo), _cubic(c3, c2, c1, c0, hi)
        if not (glo < 0.0 < ghi):  # a minimum of phi needs phi' rising through zero
            continue
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                break
            if _cubic(c3, c2, c1, c0, mid) < 0.0:
                lo = mid
            else:
                hi = mid
        for t in (lo, hi):
            val = _gap_at(dp, dv, da, t)
            if val < best:
                best, tau = val, t
    return best, tau


def held_pair_distance(p_i, v_i, a_i, p_j, v_j, a_j, dt):
    r"""Exact smallest distance between two agents over one period of held accelerations.

    :func:`held_min_distance` of :math:`p_i - p_j`, :math:`v_i - v_j`, :math:`a_i - a_j`.

    Parameters
    ----------
    p_i, v_i, a_i, p_j, v_j, a_j : array_like, shape (m,) or (K, m)
        States at the period's start and the accelerations each agent holds over it (input
        plus drift).
    dt : float

    Returns
    -------
    distance, tau : float or ndarray, shape (K,)
    """
    return held_min_distance(np.subtract(p_i, p_j), np.subtract(v_i, v_j),
                             np.subtract(a_i, a_j), dt)


def held_obstacle_distance(p, v, a, center, radius, dt):
    r"""Exact smallest distance from an agent to an obstacle's surface over one held period.

    :math:`\min_\tau\|p(\tau) - o\| - r`: :func:`held_min_distance` of :math:`p - o`,
    :math:`v`, :math:`a`, less the radius (negative when the agent enters the obstacle).

    Parameters
    ----------
    p, v, a : array_like, shape (m,) or (K, m)
    center : array_like, shape (m,)
    radius : float
    dt : float

    Returns
    -------
    distance, tau : float or ndarray, shape (K,)
    """
    p = np.asarray(p, dtype=float)
    distance, tau = held_min_distance(p - np.asarray(center, dtype=float),
                                      np.broadcast_to(np.asarray(v, dtype=float), p.shape),
                                      np.broadcast_to(np.asarray(a, dtype=float), p.shape), dt)
    return distance - float(radius), tau
