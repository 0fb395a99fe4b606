r"""The band the controller is designed for: drifts with :math:`|d_i - \hat f_i| \le \alpha_i`.

The paper's robust terms assume the unknown drift stays within :math:`\alpha_i` of the model's
:math:`\hat f_i`; a scenario's disturbance is checked against that band when the scenario is
made (:func:`check_band`) and at every sample of a run (:func:`band_excess`, compiled).
"""

from __future__ import annotations

import numpy as np

from ..errors import ScenarioError
from . import constraints as C

__all__ = ["BAND_RTOL", "DisturbanceError", "band_excess", "check_band"]

#: Relative rounding allowed in the band check, of :math:`\alpha_i + |\hat f_i|`.
BAND_RTOL = 1e-12


class DisturbanceError(ScenarioError):
    r"""A disturbance left the band :math:`|d_i - \hat f_i| \le \alpha_i` the controller assumes.

    Parameters
    ----------
    message : str
        The agent, the time, the value and the band.
    agent : int
        Zero-based index of the agent.
    time : float
        Simulation time of the sample.
    """

    def __init__(self, message: str, agent: int | None = None, time: float | None = None):
        super().__init__(message, parameter="disturbance", agent=agent)
        self.time = time


@C.jittable
def band_excess(d, f_hat, alpha):
    r"""How far a drift lies outside its band, beyond rounding; ``<= 0`` inside (NaN: outside).

    .. math::

        |d_i - \hat f_i| - \alpha_i - \epsilon(\alpha_i + |\hat f_i|), \qquad \epsilon = 10^{-12}

    Parameters
    ----------
    d, f_hat, alpha : float or ndarray

    Returns
    -------
    float or ndarray
    """
    return np.abs(d - f_hat) - alpha - BAND_RTOL * (alpha + np.abs(f_hat))


def check_band(scenario, t: float, d) -> np.ndarray:
    r"""Check a drift evaluated at time ``t``; return it as floats, or raise.

    Parameters
    ----------
    scenario : Scenario
        Gives the band.
    t : float
        The sample's time (named in the error).
    d : array_like
        The drift's value, expected shape (N,).

    Returns
    -------
    ndarray, shape (N,)

    Raises
    ------
    DisturbanceError
        If ``d`` has the wrong shape, is not finite, or some agent's value leaves
        :math:`|d_i - \hat f_i| \le \alpha_i`.
    """
    n = scenario.n_agents
    try:
        arr = np.asarray(d, dtype=float)
    except (TypeError, ValueError):
        raise DisturbanceError(f"disturbance(t={t:g}, x1, x2) returned {d!r}, expected an "
                               f"array of {n} numbers", time=t) from None
    if arr.shape != (n,):
        raise DisturbanceError(f"disturbance(t={t:g}, x1, x2) returned shape {arr.shape}, "
                               f"expected ({n},)", time=t)
    excess = band_excess(arr, scenario.f_hat, scenario.alpha)
    bad = np.flatnonzero(~(excess <= 0))
    if bad.size:
        i = int(bad[0])
        raise DisturbanceError(
            f"agent {i + 1} (index {i}) at t = {t:g} s: disturbance = {arr[i]:.6g} leaves the "
            f"band the controller is designed for, |d - f_hat| <= alpha = {scenario.alpha[i]:g} "
            f"around f_hat = {scenario.f_hat[i]:g}; expected a value in "
            f"[{scenario.f_hat[i] - scenario.alpha[i]:g}, "
            f"{scenario.f_hat[i] + scenario.alpha[i]:g}]", agent=i, time=t)
    return arr
