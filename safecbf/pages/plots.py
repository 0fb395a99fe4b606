"""Plots in one style for the notebooks and the report (matplotlib)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from ..control.exact import solve_agent_qp
from ..model import constraints as C
from ..model.scenario import Scenario
from ..run.result import SimulationResult
from ..study.analysis import feasible_region

__all__ = ["animate_plane", "animate_team", "barrier_panel", "barrier_panels",
           "compare_qp1_qp2", "draw_bounds", "draw_graph", "feasibility_map", "figure_panels",
           "infeasible_timeline",
           "interval_panel", "interval_picture", "legend_outside", "offline_jshtml"]

COLORS = plt.get_cmap("tab10").colors


#: Figure width for a projector: the full width of a notebook or report page, in inches.
WIDTH = 12.0


def draw_bounds(ax, bound, colors=None, label: str = "bound") -> None:
    """Draw plus and minus each distinct bound once (in the agent's colour if only it has it).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Where to draw.
    bound : ndarray, shape (N,)
        One bound per agent.
    colors : sequence, optional
        Agent colours (default :data:`COLORS`).
    label : str
        Name of the bound in the legend.
    """
    colors = COLORS if colors is None else colors
    bound = np.asarray(bound, dtype=float)
    for value in np.unique(np.round(bound, 12)):
        agents = np.flatnonzero(np.isclose(bound, value))
        c = colors[agents[0] % 10] if len(agents) == 1 and np.unique(bound).size > 1 else "k"
        names = ", ".join(str(i + 1) for i in agents)
        who = "" if len(agents) == bound.size else \
            f" (agent{'s' if len(agents) > 1 else ''} {names})"
        ax.axhline(value, color=c, ls="--", lw=0.9, label=f"{label} ±{value:g}{who}")
        ax.axhline(-value, color=c, ls="--", lw=0.9)


def legend_outside(ax, **kwargs):
    """Put the legend to the right of the axes, outside the data.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes.
    **kwargs
        Passed to :meth:`matplotlib.axes.Axes.legend`.

    Returns
    -------
    matplotlib.legend.Legend
    """
    kwargs.setdefault("fontsize", 10)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def figure_panels(result: SimulationResult, title: str = "", every: int = 10):
    """Draw the paper's three panels: positions and leader, velocities, inputs, with bounds.

    Sized for a projector (full page width); legends sit outside the data, and each distinct
    bound is drawn once.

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
    fig, axes = plt.subplots(3, 1, figsize=(WIDTH, 8.5), sharex=True, layout="constrained")
    t, tu = result.t[::every], result.t[:-1][::every]
    panels = [(axes[0], result.x1[::every], t, result.p, r"position $x_{i1}$", "p"),
              (axes[1], result.x2[::every], t, result.v, r"velocity $x_{i2}$", "v"),
              (axes[2], result.u[::every], tu, result.q, r"input $u_i$", "q")]
    for ax, data, tt, bound, label, name in panels:
        for i in range(result.n_agents):
            ax.plot(tt, data[:, i], color=COLORS[i % 10], lw=1.2, label=f"agent {i + 1}")
        if name == "p":
            ax.plot(t, result.leader[::every], "k", lw=1.8, label="leader")
        draw_bounds(ax, bound, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    bad = result.status != 0
    if bad.any():
        tb = result.t[:-1][bad.any(axis=1)]
        axes[2].plot(tb, np.full(tb.shape, -1.08 * result.q.max()), "r|", ms=6,
                     label="infeasible step")
    for ax in axes:
        legend_outside(ax)
    axes[2].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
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
                    result: SimulationResult | None = None, results: dict | None = None,
                    axes=None):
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
        Overlay this agent's trajectory (red dots: its infeasible steps).
    results : dict, optional
        Label -> SimulationResult: overlay several trajectories on every panel.
    axes : sequence of matplotlib.axes.Axes, optional
        Where to draw (one per controller).

    Returns
    -------
    matplotlib.figure.Figure
    """
    p, v = scenario.p[agent], scenario.v[agent]
    x1, x2 = np.meshgrid(np.linspace(-1.1 * p, 1.1 * p, n), np.linspace(-1.1 * v, 1.1 * v, n))
    if axes is None:
        fig, axes = plt.subplots(1, len(controllers), figsize=(WIDTH, 4.8), squeeze=False,
                                 layout="constrained")
        axes = axes[0]
    fig = axes[0].figure
    runs = dict(results or {})
    if result is not None:
        runs.setdefault(f"{result.controller.upper()} trajectory", result)
    styles = ["k", "m", "c", "y"]
    for ax, ctrl in zip(axes, controllers, strict=True):
        ok = feasible_region(scenario, ctrl, agent, x1, x2)
        ax.contourf(x1, x2, ok.astype(float), levels=[-0.5, 0.5, 1.5],
                    colors=["#f4a6a6", "#bfe3bf"])
        for sign in (1, -1):
            ax.axvline(sign * p, color="k", ls="--", lw=0.8)
            ax.axhline(sign * v, color="k", ls="--", lw=0.8)
        if ctrl == "qp2" or runs:
            xs = np.linspace(0, v, 100)
            g = scenario.gamma[agent]
            # the curves h+ = 0 and h- = 0: x1 = h+(0, x2) for x2 >= 0, x1 = -h-(0, x2) for x2 <= 0
            ax.plot(C.h_r_plus(0.0, xs, p, g), xs, "b", lw=1.2, label=r"$h^+=0$")
            ax.plot(-C.h_r_minus(0.0, -xs, p, g), -xs, "b--", lw=1.2, label=r"$h^-=0$")
        for k, (label, res) in enumerate(runs.items()):
            ax.plot(res.x1[:, agent], res.x2[:, agent], styles[k % 4], lw=1.0, label=label)
            bad = res.status[:, agent] != 0
            if bad.any():
                ax.plot(res.x1[:-1][bad, agent], res.x2[:-1][bad, agent], "r.", ms=2,
                        label=f"{label}: infeasible steps")
        ax.set_xlim(-1.1 * p, 1.1 * p)
        ax.set_ylim(-1.1 * v, 1.1 * v)
        ax.set_title(f"{ctrl.upper()} rows, agent {agent + 1}: green = some w exists")
        ax.set_xlabel(r"position $x_{i1}$")
        ax.set_ylabel(r"velocity $x_{i2}$")
    handles, labels = axes[-1].get_legend_handles_labels()
    if handles:
        legend_outside(axes[-1])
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
    ax = ax or plt.subplots(figsize=(WIDTH, 2.5), layout="constrained")[1]
    for i in range(result.n_agents):
        bad = result.status[:, i] != 0
        ax.plot(result.t[:-1][bad], np.full(bad.sum(), i + 1), "|", color=COLORS[i % 10], ms=10)
    ax.set_yticks(range(1, result.n_agents + 1))
    ax.set_ylabel("agent")
    ax.set_xlabel("t [s]")
    ax.set_xlim(result.t[0], result.t[-1])
    ax.grid(alpha=0.3)
    return ax


def barrier_panel(result: SimulationResult, ax=None, every: int = 10, title: str = ""):
    r"""Draw every barrier of every agent over time: :math:`h^\pm_{ri}` and :math:`h_{si}`.

    The barriers are positive exactly on the safe sets; the panel shows how close each
    comes to 0.

    Parameters
    ----------
    result : SimulationResult
        A simulation.
    ax : matplotlib.axes.Axes, optional
        Where to draw.
    every : int
        Plot every ``every``-th sample.
    title : str
        Axes title.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = ax or plt.subplots(figsize=(WIDTH, 4), layout="constrained")[1]
    t = result.t[::every]
    for i in range(result.n_agents):
        c = COLORS[i % 10]
        ax.plot(t, result.h_r_plus[::every, i], color=c, lw=1.2, label=f"agent {i + 1}: $h^+$")
        ax.plot(t, result.h_r_minus[::every, i], color=c, lw=1.2, ls="--", label="$h^-$")
        ax.plot(t, result.h_s[::every, i], color=c, lw=0.8, ls=":", label="$h_s$")
    ax.axhline(0.0, color="r", lw=1.2, label="0: the edge of the safe set")
    ax.set_yscale("symlog", linthresh=0.05)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("barrier value (symlog)")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    legend_outside(ax, ncol=2, fontsize=8)
    return ax


def interval_panel(result: SimulationResult, agent: int, ax=None, title: str = "",
                   t_range=None):
    """Draw the admissible interval :math:`[l_i, u_i]` of ``w`` over time, and the applied ``w``.

    Parameters
    ----------
    result : SimulationResult
        A simulation recorded with ``record="full"`` (the default keeps ``lower``/``upper``).
    agent : int
        Zero-based agent index.
    ax : matplotlib.axes.Axes, optional
        Where to draw.
    title : str
        Axes title.
    t_range : (float, float), optional
        Time window.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = ax or plt.subplots(figsize=(WIDTH, 3.5), layout="constrained")[1]
    t = result.t[:-1]
    sel = slice(None) if t_range is None else (t >= t_range[0]) & (t <= t_range[1])
    t, lo, up = t[sel], result.lower[sel, agent], result.upper[sel, agent]
    finite = np.r_[lo[np.isfinite(lo)], up[np.isfinite(up)]]
    lim = 1.2 * float(np.max(np.abs(finite), initial=1.0))
    lo_c, up_c = np.clip(lo, -lim, lim), np.clip(up, -lim, lim)
    ok = lo_c <= up_c
    ax.fill_between(t, lo_c, up_c, where=ok, color="#bfe3bf", step="post",
                    label="admissible $[l_i, u_i]$")
    ax.fill_between(t, up_c, lo_c, where=~ok, color="r", step="post",
                    label="empty: $l_i > u_i$")
    ax.plot(t, result.w[sel, agent], "k", lw=0.9, label="applied $w_i$")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"$w_{{{agent + 1}}}$")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    legend_outside(ax)
    return ax


def interval_picture(clf_a: float, clf_b: float, lower: float, upper: float,
                     slack_weight: float = 1.0, ax=None, title: str = ""):
    r"""Draw why the closed form is right: the objective, the interval, the clipped minimiser.

    With the slack eliminated the objective is :math:`w^2 + c\max(0, a w + b)^2`, convex in
    ``w``; its minimiser over :math:`[l, u]` is the unconstrained minimiser clipped into it.

    Parameters
    ----------
    clf_a, clf_b : float
        The CLF row ``a w + b <= delta``.
    lower, upper : float
        The interval the rows allow (empty when ``lower > upper``).
    slack_weight : float
        ``c``.
    ax : matplotlib.axes.Axes, optional
        Where to draw.
    title : str
        Axes title.

    Returns
    -------
    matplotlib.axes.Axes
    """
    ax = ax or plt.subplots(figsize=(WIDTH, 4), layout="constrained")[1]
    c = slack_weight
    # the closed form itself: without rows it returns the unconstrained minimiser w0, with
    # the two rows w >= lower and w <= upper the clipped one
    w0 = solve_agent_qp(clf_a, clf_b, np.empty(0), np.empty(0), c)[0]
    ends = [x for x in (lower, upper, w0) if np.isfinite(x)]
    span = max(max(ends) - min(ends), 1.0)
    ws = np.linspace(min(ends) - 0.3 * span, max(ends) + 0.3 * span, 400)
    obj = ws**2 + c * np.maximum(0.0, clf_a * ws + clf_b) ** 2
    ax.plot(ws, obj, "k", lw=1.5, label=r"$w^2 + c\,\max(0, a w + b)^2$")
    ax.axvline(w0, color="grey", ls=":", lw=1.2,
               label=f"unconstrained minimiser $w^0$ = {w0:.3g}")
    if lower <= upper:
        ax.axvspan(lower, upper, color="#bfe3bf", alpha=0.8,
                   label=f"$[l, u]$ = [{lower:.3g}, {upper:.3g}]")
        w = solve_agent_qp(clf_a, clf_b, np.array([1.0, -1.0]), np.array([-lower, upper]),
                           c)[0]
        ax.plot([w], [w**2 + c * max(0.0, clf_a * w + clf_b) ** 2], "o", color="b", ms=9,
                label=f"clipped minimiser $w^*$ = {w:.3g}")
    else:
        ax.axvspan(upper, lower, color="r", alpha=0.3,
                   label=f"empty: $l$ = {lower:.3g} > $u$ = {upper:.3g}")
    ax.set_xlabel("w")
    ax.set_ylabel("objective")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    legend_outside(ax)
    return ax


def compare_qp1_qp2(scenario: Scenario, res_qp1: SimulationResult, res_qp2: SimulationResult,
                    agent: int, n: int = 201):
    """Draw QP1 and QP2 side by side: both maps with both trajectories, both intervals.

    For one agent: the two feasibility maps, each with both runs' trajectories, and the
    admissible interval :math:`[l_i, u_i]` over time for each controller.

    Parameters
    ----------
    scenario : Scenario
        The scenario both ran.
    res_qp1, res_qp2 : SimulationResult
        The two runs.
    agent : int
        Zero-based agent index.
    n : int
        Grid points per axis of the maps.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig = plt.figure(figsize=(WIDTH, 9), layout="constrained")
    grid = fig.add_gridspec(3, 2, height_ratios=[2.2, 1, 1])
    maps = [fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])]
    feasibility_map(scenario, agent, ("qp1", "qp2"), n=n, axes=maps,
                    results={"QP1 trajectory": res_qp1, "QP2 trajectory": res_qp2})
    for row, (name, res) in enumerate((("QP1", res_qp1), ("QP2", res_qp2)), start=1):
        interval_panel(res, agent, ax=fig.add_subplot(grid[row, :]),
                       title=f"{name}: admissible interval of agent {agent + 1} over time")
    return fig


def animate_team(results: dict, frames: int = 40, dpi: int = 50, every_s: float | None = None):
    """Animate the agents and the leader on the line, one panel per run, bounds drawn.

    Parameters
    ----------
    results : dict
        Title -> SimulationResult (for example QP1 and QP2 on the same scenario).
    frames : int
        Number of frames (few: the animation is embedded in the page).
    dpi : int
        Resolution of each frame.
    every_s : float, optional
        Seconds between frames (default: the run's length over ``frames``).

    Returns
    -------
    matplotlib.animation.FuncAnimation
        Embed it offline with ``HTML(offline_jshtml(anim))``.
    """
    from matplotlib.animation import FuncAnimation

    runs = list(results.items())
    first = runs[0][1]
    fig, axes = plt.subplots(len(runs), 1, figsize=(WIDTH, 1.6 * len(runs) + 0.6), dpi=dpi,
                             squeeze=False, layout="constrained")
    axes = axes[:, 0]
    t_end = float(first.t[-1])
    step = (t_end / frames) if every_s is None else every_s
    index = [np.searchsorted(first.t, k * step) for k in range(frames)]
    index = [min(k, first.t.size - 1) for k in index]
    dots, leaders, stamps = [], [], []
    reach = max(float(np.abs(first.leader).max()), float(max(r.p.max() for _, r in runs)))
    for ax, (title, res) in zip(axes, runs, strict=True):
        for value in np.unique(res.p):
            ax.axvline(value, color="k", ls="--", lw=1)
            ax.axvline(-value, color="k", ls="--", lw=1)
        ax.set_xlim(-1.15 * reach, 1.15 * reach)
        ax.set_ylim(-1, res.n_agents)
        ax.set_yticks([])
        ax.set_title(title, fontsize=11)
        dots.append(ax.scatter(res.x1[0], np.arange(res.n_agents),
                               c=[COLORS[i % 10] for i in range(res.n_agents)], s=120, zorder=3))
        leaders.append(ax.plot([res.leader[0]], [-0.5], "ks", ms=10)[0])
        stamps.append(ax.text(0.01, 0.85, "", transform=ax.transAxes, fontsize=10))
    axes[-1].set_xlabel("position (dashed: the bounds; black square: the leader)")

    def draw(k):
        j = index[k]
        for (_, res), dot, lead, stamp in zip(runs, dots, leaders, stamps, strict=True):
            jj = min(j, res.t.size - 1)
            dot.set_offsets(np.c_[res.x1[jj], np.arange(res.n_agents)])
            lead.set_data([res.leader[jj]], [-0.5])
            bad = (res.status[min(jj, res.status.shape[0] - 1)] != 0).sum()
            stamp.set_text(f"t = {res.t[jj]:5.1f} s" + (f", {bad} infeasible" if bad else ""))
        return dots + leaders + stamps

    anim = FuncAnimation(fig, draw, frames=frames, interval=150, blit=False)
    plt.close(fig)
    return anim


def animate_plane(results: dict, scenario, frames: int = 30, dpi: int = 55):
    """Animate a team in the plane, one panel per run: agents as discs, obstacles, verdicts.

    Each agent is a disc of diameter ``D_s`` centred on its position, so two discs overlap
    exactly where the pair is closer than ``D_s`` at that sample; a disc is outlined in red
    at a step where the agent's QP had no solution. Obstacles are drawn at their radius.
    Each panel's stamp counts, at that frame, the infeasible agents, the pairs within
    ``D_s`` and the periods so far whose smallest distance (exact between samples, the
    run's own ``series["min_pair_distance"]``) was below ``D_s``.

    Parameters
    ----------
    results : dict
        Title -> :class:`~safecbf.run.plane.PlaneResult` with two axes, recorded with
        ``record="states"`` (for example the same scenario under two policies).
    scenario : PlaneScenario
        The runs' scenario (its ``D_s``, obstacles and team size).
    frames : int
        Number of frames, spread evenly over the first run's samples (few: the animation is
        embedded in the page).
    dpi : int
        Resolution of each frame.

    Returns
    -------
    matplotlib.animation.FuncAnimation
        Embed it offline with ``HTML(offline_jshtml(anim))``.

    Raises
    ------
    ValueError
        A run not in the plane, or without recorded states.
    """
    from matplotlib.animation import FuncAnimation
    from matplotlib.collections import EllipseCollection
    from matplotlib.patches import Circle

    from ..errors import ScenarioError

    runs = list(results.items())
    for title, run in runs:
        if run.x.ndim != 3 or run.x.shape[2] != 2 or run.x.shape[0] < 2:
            raise ScenarioError(f"results[{title!r}]: got states of shape {run.x.shape}, "
                               "expected a run in the plane recorded with record='states'",
                               parameter="results")
    first = runs[0][1]
    n_samples = min(first.status.shape[0], first.x.shape[0])
    index = np.linspace(0, n_samples - 1, frames).round().astype(int)
    reach = 1.1 * float(max(np.abs(run.x).max() for _, run in runs))
    if scenario.n_obstacles:
        reach = max(reach, 1.05 * float(np.max(np.abs(scenario.obstacles)
                                               + scenario.radii[:, None])))
    colours = plt.get_cmap("hsv")(np.arange(scenario.n_agents) / scenario.n_agents)
    red, clear = np.array([[0.85, 0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 0.0]])
    fig, axes = plt.subplots(1, len(runs), figsize=(WIDTH, 6.2), dpi=dpi, squeeze=False,
                             layout="constrained")
    discs, stamps = [], []
    for ax, (title, run) in zip(axes[0], runs, strict=True):
        for centre, radius in zip(scenario.obstacles, scenario.radii, strict=True):
            ax.add_patch(Circle(centre, radius, color="0.55", zorder=1))
        disc = EllipseCollection(scenario.D_s, scenario.D_s, 0.0, units="xy",
                                 offsets=run.x[0], offset_transform=ax.transData,
                                 facecolors=colours, edgecolors="none", linewidths=1.5,
                                 zorder=2)
        ax.add_collection(disc)
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=11)
        discs.append(disc)
        stamps.append(ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=10))
    pairs = np.triu_indices(scenario.n_agents, 1)

    def draw(f):
        for disc, stamp, (_, run) in zip(discs, stamps, runs, strict=True):
            k = min(index[f], run.status.shape[0] - 1, run.x.shape[0] - 1)
            disc.set_offsets(run.x[k])
            bad = run.status[k] != 0
            disc.set_edgecolors(np.where(bad[:, None], red, clear))
            gaps = np.linalg.norm(run.x[k][:, None] - run.x[k][None], axis=2)[pairs]
            step = int(round(run.t[k] / scenario.dt))  # the samples may be every k-th step
            so_far = int(np.count_nonzero(run.series["min_pair_distance"][:step]
                                          < scenario.D_s))
            stamp.set_text(f"t = {run.t[k]:4.1f} s: {int(bad.sum())} infeasible, "
                           f"{int(np.count_nonzero(gaps < scenario.D_s))} pairs within D_s;\n"
                           f"{so_far} periods below D_s so far")
        return discs + stamps

    anim = FuncAnimation(fig, draw, frames=frames, interval=200, blit=False)
    plt.close(fig)
    return anim


#: Matplotlib's animation player draws its buttons with Font Awesome icons fetched from a
#: CDN; offline, the same buttons get these characters instead, all of them in DejaVu Sans
#: (the media symbols U+23ED and U+23EE are not, and render as empty boxes).
_PLAYER_ICONS = {
    "fa fa-minus": "&minus;", "fa fa-plus": "+", "fa fa-fast-backward": "&#124;&#9664;&#9664;",
    "fa fa-step-backward": "&#9664;&#124;", "fa fa-play fa-flip-horizontal": "&#9664;",
    "fa fa-pause": "&#10074;&#10074;", "fa fa-play": "&#9654;",
    "fa fa-step-forward": "&#124;&#9654;", "fa fa-fast-forward": "&#9654;&#9654;&#124;",
}


def offline_jshtml(anim, default_mode: str = "once") -> str:
    """Return an animation as a self-contained HTML player that fetches nothing.

    :meth:`matplotlib.animation.Animation.to_jshtml` embeds every frame, but links a
    stylesheet from a CDN for the buttons' icons; a page that must open offline drops that
    link and labels the buttons with characters.

    Parameters
    ----------
    anim : matplotlib.animation.Animation
        The animation (for example from :func:`animate_team`).
    default_mode : {"once", "loop", "reflect"}
        What the player does at the last frame.

    Returns
    -------
    str
        HTML with the frames inline.
    """
    import re

    html = anim.to_jshtml(default_mode=default_mode)
    html = re.sub(r'<link rel="stylesheet"\s+href="https?://[^"]*font-awesome[^"]*">', "", html)
    for cls, char in _PLAYER_ICONS.items():
        html = html.replace(f'<i class="{cls}"></i>', char)
    return html


def barrier_panels(result: SimulationResult, every: int = 10, title: str = ""):
    r"""Draw each barrier in its own panel, one line per agent: small multiples.

    Three panels share the time axis: :math:`h^+_{ri}`, :math:`h^-_{ri}` and :math:`h_{si}`,
    each with one line per agent and the zero line (the edge of the safe set), so a panel
    holds at most ``N + 1`` lines; one legend, to the right of the top panel.

    Parameters
    ----------
    result : SimulationResult
        A simulation.
    every : int
        Plot every ``every``-th sample.
    title : str
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, axes = plt.subplots(3, 1, figsize=(WIDTH, 7.5), sharex=True, layout="constrained")
    t = result.t[::every]
    panels = ((r"$h^+_{ri}$ (braking towards $+p_i$)", result.h_r_plus),
              (r"$h^-_{ri}$ (braking towards $-p_i$)", result.h_r_minus),
              (r"$h_{si}$ (velocity)", result.h_s))
    for ax, (name, values) in zip(axes, panels, strict=True):
        for i in range(result.n_agents):
            ax.plot(t, values[::every, i], color=COLORS[i % 10], lw=1.2, label=f"agent {i + 1}")
        ax.axhline(0.0, color="k", ls="--", lw=1.5, label="0: the edge of the safe set")
        ax.set_yscale("symlog", linthresh=0.05)
        ax.set_ylim(bottom=-0.01)
        ax.set_ylabel(name, fontsize=12)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    legend_outside(axes[0], fontsize=11)
    if title:
        fig.suptitle(title)
    return fig
