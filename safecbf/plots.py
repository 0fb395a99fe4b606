"""Plots in one style for the notebooks and the report (matplotlib)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .analysis import feasible_region
from .scenario import Scenario
from .simulate import SimulationResult

__all__ = ["draw_graph", "feasibility_map", "figure_panels", "infeasible_timeline"]

COLORS = plt.get_cmap("tab10").colors


def figure_panels(result: SimulationResult, title: str = "", every: int = 10):
    """Draw the paper's three panels: positions and leader, velocities, inputs, with bounds.

    Parameters
    ----------
    result : SimulationResult
        A simulation.
    title : str
        Figure title.
    every : int
        Plot every ``every``-th sample (keeps figures light).

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    t, tu = result.t[::every], result.t[:-1][::every]
    panels = [(axes[0], result.x1[::every], t, result.p, r"position $x_{i1}$"),
              (axes[1], result.x2[::every], t, result.v, r"velocity $x_{i2}$"),
              (axes[2], result.u[::every], tu, result.q, r"input $u_i$")]
    for ax, data, tt, bound, label in panels:
        per_agent = np.unique(bound).size > 1  # one dashed pair per agent, or one in black
        for i in range(result.n_agents):
            c = COLORS[i % 10]
            ax.plot(tt, data[:, i], color=c, lw=1, label=f"agent {i + 1}")
            if per_agent or i == 0:
                for sign in (1, -1):
                    ax.axhline(sign * bound[i], color=c if per_agent else "k", ls="--", lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].plot(t, result.leader[::every], "k", lw=1.5, label="leader")
    axes[0].legend(ncol=6, fontsize=7, loc="upper right")
    axes[2].set_xlabel("t [s]")
    bad = result.status != 0
    if bad.any():
        tb = result.t[:-1][bad.any(axis=1)]
        axes[2].plot(tb, np.full(tb.shape, -1.05 * result.q.max()), "r|", ms=6,
                     label="infeasible step")
        axes[2].legend(fontsize=7, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def draw_graph(scenario: Scenario, ax=None):
    """Draw the follower graph on a circle, with the leader and its links.

    Parameters
    ----------
    scenario : Scenario
        Supplies the adjacency and leader weights.
    ax : matplotlib.axes.Axes, optional
        Where to draw.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = ax or plt.subplots(figsize=(4, 4))[1]
    n = scenario.n_agents
    ang = np.pi / 2 - 2 * np.pi * np.arange(n) / n
    xy = np.c_[np.cos(ang), np.sin(ang)]
    coo = scenario.adjacency.tocoo()
    for i, j in zip(coo.row, coo.col, strict=True):
        if i < j:
            ax.plot(*xy[[i, j]].T, "k-", lw=1)
    leader = np.array([0.0, 1.8])
    for i in np.flatnonzero(scenario.leader_weights > 0):
        ax.annotate("", xy=xy[i], xytext=leader, arrowprops={"arrowstyle": "->"})
    ax.scatter(*xy.T, s=500, c=[COLORS[i % 10] for i in range(n)], zorder=3)
    for i in range(n):
        ax.text(*xy[i], str(i + 1), ha="center", va="center", color="w", zorder=4)
    ax.scatter(*leader, s=500, c="k", marker="s", zorder=3)
    ax.text(*leader, "0", ha="center", va="center", color="w", zorder=4)
    ax.set_aspect("equal")
    ax.axis("off")
    return ax


def feasibility_map(scenario: Scenario, agent: int, controllers=("qp1", "qp2"), n: int = 301,
                    result: SimulationResult | None = None):
    """Phase plane (x1, x2) of one agent, shaded where each controller's QP has a solution.

    Parameters
    ----------
    scenario : Scenario
        Bounds and rates.
    agent : int
        Zero-based agent index.
    controllers : sequence of str
        One panel each.
    n : int
        Grid points per axis.
    result : SimulationResult, optional
        Overlay this agent's trajectory.

    Returns
    -------
    matplotlib.figure.Figure
    """
    p, v = scenario.p[agent], scenario.v[agent]
    x1, x2 = np.meshgrid(np.linspace(-1.1 * p, 1.1 * p, n), np.linspace(-1.1 * v, 1.1 * v, n))
    fig, axes = plt.subplots(1, len(controllers), figsize=(5 * len(controllers), 4),
                             squeeze=False)
    for ax, ctrl in zip(axes[0], controllers, strict=True):
        ok = feasible_region(scenario, ctrl, agent, x1, x2)
        ax.contourf(x1, x2, ok.astype(float), levels=[-0.5, 0.5, 1.5],
                    colors=["#f4a6a6", "#bfe3bf"])
        ax.axvline(p, color="k", ls="--", lw=0.8)
        ax.axvline(-p, color="k", ls="--", lw=0.8)
        ax.axhline(v, color="k", ls="--", lw=0.8)
        ax.axhline(-v, color="k", ls="--", lw=0.8)
        if ctrl == "qp2":
            xs = np.linspace(0, v, 100)
            g = scenario.gamma[agent]
            ax.plot(p - xs**2 / (2 * g), xs, "b", lw=1, label=r"$h^+=0$")
            ax.plot(-p + xs**2 / (2 * g), -xs, "b", lw=1, label=r"$h^-=0$")
            ax.legend(fontsize=8, loc="lower left")
        if result is not None:
            ax.plot(result.x1[:, agent], result.x2[:, agent], "k", lw=0.8)
            bad = result.status[:, agent] != 0
            if bad.any():
                ax.plot(result.x1[:-1][bad, agent], result.x2[:-1][bad, agent], "r.", ms=2)
        ax.set_title(f"{ctrl.upper()} rows, agent {agent + 1}: green = some w exists")
        ax.set_xlabel(r"$x_{i1}$")
        ax.set_ylabel(r"$x_{i2}$")
    fig.tight_layout()
    return fig


def infeasible_timeline(result: SimulationResult, ax=None):
    """Per agent, the times at which its QP had no solution.

    Parameters
    ----------
    result : SimulationResult
        A simulation.
    ax : matplotlib.axes.Axes, optional
        Where to draw.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = ax or plt.subplots(figsize=(8, 2.5))[1]
    for i in range(result.n_agents):
        bad = result.status[:, i] != 0
        ax.plot(result.t[:-1][bad], np.full(bad.sum(), i + 1), "|", color=COLORS[i % 10], ms=10)
    ax.set_yticks(range(1, result.n_agents + 1))
    ax.set_ylabel("agent")
    ax.set_xlabel("t [s]")
    ax.set_xlim(result.t[0], result.t[-1])
    ax.grid(alpha=0.3)
    return ax
