"""Sliders for the classroom: each redraw is a plain function, so tests (and the report) call it.

Every ``*_explorer(scenario)`` returns a callback ``update(**values) -> Figure`` that draws a
new figure for the slider values in well under a second (the compiled fast path and the
vectorised families make that possible). In a notebook, :func:`sliders` puts the callback
behind ipywidgets sliders; the static HTML report shows the figure of one call instead.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..model import constraints as C
from ..study.analysis import feasible_region
from .plots import COLORS, WIDTH, legend_outside

__all__ = ["braking_explorer", "bounds_explorer", "sliders", "start_at", "theorem1_explorer"]


def theorem1_explorer(scenario, T: float = 30.0, dt: float = 5e-3):
    r"""Slider callback for :math:`\varepsilon` in Theorem 1: the error against its bound.

    Parameters
    ----------
    scenario : Scenario
        Graph, gains and leader.
    T, dt : float
        Horizon and step of the desired dynamics (short and coarse: the slider must be quick).

    Returns
    -------
    callable
        ``update(eps) -> Figure``: :math:`\|\tilde x(t)\|_2` under the desired dynamics with
        that :math:`\varepsilon`, and Theorem 1's ultimate bound.
    """
    from ..run.desired import simulate_desired_dynamics

    sc = scenario.replace(T=T)

    def update(eps: float = 0.01):
        run = simulate_desired_dynamics(sc, eps=float(eps), dt=dt)
        fig, ax = plt.subplots(figsize=(WIDTH, 4), layout="constrained")
        ax.semilogy(run["t"], run["error_norm"], color=COLORS[0], label=r"$\|\tilde x(t)\|_2$")
        ax.axhline(run["bound"], color="k", ls="--",
                   label=f"Theorem 1's bound {run['bound']:.3g}")
        late = run["error_norm"][run["t"] >= T / 2]
        ax.set_title(f"ε = {float(eps):g}: largest error after {T / 2:g} s = {late.max():.3g}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("tracking error")
        ax.grid(alpha=0.3)
        legend_outside(ax)
        return fig

    return update


def bounds_explorer(scenario, agent: int = 0, n: int = 151):
    r"""Slider callback for the position bound ``p`` and the rate :math:`\rho` (QP1 vs QP2).

    Parameters
    ----------
    scenario : Scenario
        The scenario whose agent is explored.
    agent : int
        Zero-based agent index.
    n : int
        Grid points per axis of the maps.

    Returns
    -------
    callable
        ``update(p, rho) -> Figure``: both feasibility maps with :math:`p_i = p` and
        :math:`\rho_1 = \dots = \rho_4 = \rho`, titled with the share of QP2's safe set where
        QP1 has no solution.
    """
    def update(p: float = 3.0, rho: float = 1.0):
        pp = np.array(scenario.p, dtype=float)
        pp[agent] = float(p)
        sc = scenario.replace(p=pp, rho=(float(rho),) * 4)
        v, g = sc.v[agent], sc.gamma[agent]
        x1, x2 = np.meshgrid(np.linspace(-1.1 * p, 1.1 * p, n), np.linspace(-1.1 * v, 1.1 * v, n))
        hp, hm = C.braking_barriers(x1, x2, p, g)
        safe = (hp > 0) & (hm > 0) & (C.velocity_barrier(x2, v) > 0)
        fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 4.5), layout="constrained")
        for ax, ctrl in zip(axes, ("qp1", "qp2"), strict=True):
            ok = feasible_region(sc, ctrl, agent, x1, x2)
            ax.contourf(x1, x2, ok.astype(float), levels=[-0.5, 0.5, 1.5],
                        colors=["#f4a6a6", "#bfe3bf"])
            ax.contour(x1, x2, safe.astype(float), levels=[0.5], colors="b", linewidths=1.2)
            bad = (safe & ~ok).mean() / max(safe.mean(), 1e-12)
            ax.set_title(f"{ctrl.upper()}: no solution at {100 * bad:.1f}% of QP2's safe set")
            ax.set_xlabel(r"position $x_{i1}$")
            ax.set_ylabel(r"velocity $x_{i2}$")
        fig.suptitle(f"agent {agent + 1}, p = {float(p):g}, ρ = {float(rho):g} "
                     "(blue: QP2's safe set; green: some w exists)")
        return fig

    return update


def braking_explorer(scenario, agent: int = 0, n: int = 201):
    r"""Slider callback for the uncertainty bound :math:`\alpha_i`: QP2's braking safe set.

    Parameters
    ----------
    scenario : Scenario
        The scenario whose agent is explored.
    agent : int
        Zero-based agent index.
    n : int
        Grid points per axis.

    Returns
    -------
    callable
        ``update(alpha) -> Figure``: the safe set :math:`\{h^+ \ge 0, h^- \ge 0\}` and QP2's
        feasibility with :math:`\gamma_i = q_i g_i - \alpha - \beta_i`.
    """
    w_max = float(scenario.w_max[agent])

    def update(alpha: float = float(scenario.alpha[agent])):
        aa = np.array(scenario.alpha, dtype=float)
        aa[agent] = float(alpha)
        sc = scenario.replace(alpha=aa)
        p, v, g = sc.p[agent], sc.v[agent], sc.gamma[agent]
        x1, x2 = np.meshgrid(np.linspace(-1.1 * p, 1.1 * p, n), np.linspace(-1.1 * v, 1.1 * v, n))
        ok = feasible_region(sc, "qp2", agent, x1, x2)
        fig, ax = plt.subplots(figsize=(WIDTH, 4.5), layout="constrained")
        ax.contourf(x1, x2, ok.astype(float), levels=[-0.5, 0.5, 1.5],
                    colors=["#f4a6a6", "#bfe3bf"])
        xs = np.linspace(0, v, 200)
        # h+ = 0 at x1 = h+(0, x2) (x2 >= 0); h- = 0 at x1 = -h-(0, x2) (x2 <= 0)
        ax.plot(C.h_r_plus(0.0, xs, p, g), xs, "b", lw=1.5, label=r"$h^+ = 0$")
        ax.plot(-C.h_r_minus(0.0, -xs, p, g), -xs, "b--", lw=1.5, label=r"$h^- = 0$")
        ax.set_xlim(-1.1 * p, 1.1 * p)
        ax.set_ylim(-1.1 * v, 1.1 * v)
        ax.set_title(f"α = {float(alpha):g}: γ = q g − α − β = {g:.3g} "
                     f"(full braking {w_max:g} against the worst drift)")
        ax.set_xlabel(r"position $x_{i1}$")
        ax.set_ylabel(r"velocity $x_{i2}$")
        legend_outside(ax)
        return fig

    return update


def sliders(update, **ranges):
    """Put ``update`` behind ipywidgets sliders (live in Jupyter; nothing in the static report).

    In a kernel that :func:`safecbf.pages.execute.run_notebook` started (the report, the tests; the
    environment variable :data:`~safecbf.study.records.HEADLESS_ENV` set) there is no one to move
    them, and nothing is built: executing ipywidgets' ``interactive`` headless makes nbclient
    miss the cell's reply, now and then, until the cell's whole timeout has passed
    (jupyter/nbclient#312; measured here in 4 of 8 runs of a notebook of one such cell, ten
    minutes each with the report's timeout). The cell's figure comes from ``update`` itself,
    called before; the live sliders are tested in-process (``tests/test_classroom.py``).

    Parameters
    ----------
    update : callable
        A callback from one of the ``*_explorer`` functions.
    **ranges
        Slider name -> ``(min, max, step)``.

    Returns
    -------
    ipywidgets.interactive or None
        Display it (the last expression of a cell); None in a headless kernel.
    """
    import os

    from ..study.records import HEADLESS_ENV

    if os.environ.get(HEADLESS_ENV):
        return None
    import ipywidgets

    def show(**values):
        update(**values)
        plt.show()

    controls = {name: ipywidgets.FloatSlider(min=lo, max=hi, step=step, continuous_update=False,
                                             value=lo + step * round((hi - lo) / (2 * step)))
                for name, (lo, hi, step) in ranges.items()}
    return ipywidgets.interactive(show, **controls)


def start_at(live, **values):
    """Move the sliders :func:`sliders` built to ``values`` (the scenario's, say); redraws once.

    Parameters
    ----------
    live : ipywidgets.interactive or None
        What :func:`sliders` returned (None in a headless kernel: nothing to move).
    **values
        Slider name -> the value it opens at.

    Returns
    -------
    ipywidgets.interactive or None
        ``live``, to display (the last expression of a cell).
    """
    if live is None:
        return None
    for control in live.children:
        if getattr(control, "description", None) in values:
            control.value = float(values[control.description])
    return live
