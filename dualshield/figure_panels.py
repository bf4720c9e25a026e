"""The paper's figures of closed-loop episodes, one plain ``Figure`` each (outside pyplot).

Sized for one paper column (3.5 in wide) with fonts of at least 7 pt; draw them inside
``matplotlib.rc_context(dualshield.figures.PAPER_RC)``. Positions in m, times in s.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize, TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from dualshield.scene_plot import (EV_CMAP, HV_CMAP, X_RANGE, draw_episode, draw_road, draw_vehicles, outcome,
                                   scene_legend_handles, time_colorbar)
from dualshield.video import value_slice
from highway_uturn.constants import DT, EPISODE_STEPS, Y_MAX, Y_MIN

WIDTH_IN = 3.5
PANEL_IN = 0.8  # height of one road panel (the road is 18 m × 3 m)
VALUE_LEVELS = np.linspace(-1.0, 2.0, 13)  # V (m); 0, the safe set's edge, in black
CANDIDATES_DRAWN = 16
PLAN_COLOUR, CANDIDATE_COLOUR = "#00a000", "tab:cyan"
DENOISING_VIEW = ((-4.0, 8.0), (-3.5, 3.0))  # m: around the EV's start, the noisiest candidates' excursions


def top_legend(axis: Any, handles: list[Any], ncol: int, above: float = 1.3) -> None:
    """A frameless legend of ``handles`` above ``axis`` (above its title), clear of the data."""
    axis.legend(handles=handles, ncol=ncol, loc="lower center", bbox_to_anchor=(0.5, above), borderaxespad=0.0,
                frameon=False, columnspacing=0.9, handlelength=1.5)


def episode_panels(episodes: Sequence[tuple[str, Any]], title: str) -> Figure:
    """One road panel per ``(label, EpisodeLog)``, the tracks fading with time, titled with
    the label and the outcome; a shared time colour bar and legend."""
    t_max = EPISODE_STEPS * DT
    figure = Figure(figsize=(WIDTH_IN, PANEL_IN * len(episodes) + 1.0), layout="constrained")
    axes = figure.subplots(len(episodes), 1, sharex=True, squeeze=False)[:, 0]
    for axis, (label, log) in zip(axes, episodes):
        draw_episode(axis, log, t_max)
        axis.set_title(f"{label}: {outcome(log)}", loc="left")
    axes[-1].set_xlabel("x (m)")
    top_legend(axes[0], scene_legend_handles(), ncol=4)
    time_colorbar(figure, list(axes), t_max)
    figure.suptitle(title)
    return figure


def snapshot_steps(steps: int, count: int = 5, include: int | None = None) -> list[int]:
    """``count`` steps evenly spread over an episode of ``steps`` plans (first and last
    included), the one nearest to ``include`` (e.g. the shield's first step in) moved onto it."""
    chosen = [int(round(k)) for k in np.linspace(0, max(steps - 1, 0), count)]
    if include is not None and chosen:
        chosen[int(np.argmin([abs(k - include) for k in chosen]))] = include
    return sorted(set(chosen))


def snapshots(log: Any, value_functions: Any, steps: Sequence[int], title: str) -> Figure:
    """One panel per step ``k`` of ``steps``: the game's value against the most threatening HV
    over the EV's position (heading and speed the EV's at ``k``; :func:`dualshield.video.value_slice`),
    its zero level in black, the vehicles, step ``k``'s plan and some of its candidates."""
    xs = np.arange(X_RANGE[0], X_RANGE[1] + 0.05, 0.1)
    ys = np.arange(Y_MIN, Y_MAX + 0.05, 0.05)
    norm = TwoSlopeNorm(0.0, VALUE_LEVELS[0], VALUE_LEVELS[-1])
    figure = Figure(figsize=(WIDTH_IN, PANEL_IN * len(steps) + 1.0), layout="constrained")
    axes = figure.subplots(len(steps), 1, sharex=True, squeeze=False)[:, 0]
    filled = None
    for axis, k in zip(axes, steps):
        ego, hvs, record = log.ev_states[k], log.hv_states[k], log.records[k]
        values = value_slice(value_functions, ego, hvs, xs, ys)
        filled = axis.contourf(xs, ys, values, levels=VALUE_LEVELS, cmap="RdBu", norm=norm, extend="both", zorder=0)
        axis.contour(xs, ys, values, levels=[0.0], colors="black", linewidths=1.0, zorder=2)
        draw_road(axis)
        for states in np.asarray(record.candidate_states)[:CANDIDATES_DRAWN]:
            axis.plot(states[:, 0], states[:, 1], color=CANDIDATE_COLOUR, lw=0.5, alpha=0.6, zorder=5)
        axis.plot(record.nominal_states[:, 0], record.nominal_states[:, 1], color=PLAN_COLOUR, lw=1.4, zorder=6)
        draw_vehicles(axis, ego, EV_CMAP)
        draw_vehicles(axis, hvs, HV_CMAP)
        stepped_in = record.shield is not None and record.shield.intervened
        axis.set_title(f"t = {k * DT:.1f} s" + (f", shield stepped in ({record.shield.source})" * stepped_in),
                       loc="left")
    axes[-1].set_xlabel("x (m)")
    handles = [Line2D([], [], color=PLAN_COLOUR, label="plan"), Line2D([], [], color=CANDIDATE_COLOUR, label="candidates"),
               Line2D([], [], color="black", lw=1.0, label="V = 0"), *scene_legend_handles(False)[:2]]
    top_legend(axes[0], handles, ncol=5)
    bar = figure.colorbar(filled, ax=list(axes), location="bottom", shrink=0.6, aspect=30, pad=0.02)
    bar.set_label("V (m) against the most threatening HV")
    figure.suptitle(title)
    return figure


def denoising_levels(n_steps: int, count: int = 6) -> list[int]:
    """Rows of a :class:`planners.diffusion.DenoiseTrace` from noise (row 0, level ``n_steps``)
    to the last step (level 1), ``count`` of them evenly spread."""
    return sorted({int(round(j)) for j in np.linspace(0, n_steps - 1, count)})


def denoising(trace: Any, plan_states: np.ndarray, rows: Sequence[int], title: str) -> Figure:
    """One panel per trace row: its candidates' paths coloured by cost (the colour scale the
    5th–95th percentile of every drawn cost) and the step's weighted mean; the plan in the last."""
    costs = np.asarray(trace.candidate_cost)[list(rows)]
    low, high = np.nanpercentile(costs[np.isfinite(costs)], [5, 95])
    norm = Normalize(low, max(high, low + 1e-9))
    grid_rows = -(-len(rows) // 2)
    figure = Figure(figsize=(WIDTH_IN, 0.9 * grid_rows + 0.9), layout="constrained")
    axes = figure.subplots(grid_rows, 2, sharex=True, sharey=True).ravel()
    for axis in axes[len(rows):]:
        axis.set_visible(False)
    mappable = None
    for axis, j in zip(axes, rows):
        draw_road(axis, DENOISING_VIEW[0])
        axis.set_ylim(*DENOISING_VIEW[1])
        axis.label_outer()
        states, cost = np.asarray(trace.candidate_states[j]), np.asarray(trace.candidate_cost[j])
        order = np.argsort(-np.nan_to_num(cost, nan=np.inf))  # the cheapest drawn last, on top
        lines = LineCollection([states[i, :, :2] for i in order], cmap="viridis_r", norm=norm, lw=0.6, zorder=4)
        lines.set_array(cost[order])
        mappable = axis.add_collection(lines)
        mean = np.asarray(trace.mean_states[j])
        axis.plot(mean[:, 0], mean[:, 1], color="black", lw=1.2, zorder=6)
        axis.set_title(f"level {int(trace.level[j])} of {int(trace.level[0])}", loc="left", fontsize=7)
    axes[len(rows) - 1].plot(plan_states[:, 0], plan_states[:, 1], color="tab:red", lw=1.2, ls="--", zorder=7)
    for axis in axes[len(rows) - 2:len(rows)]:
        axis.set_xlabel("x (m)")
    handles = [Line2D([], [], color="black", label="weighted mean"), Line2D([], [], color="tab:red", ls="--", label="plan"),
               Line2D([], [], color="tab:green", lw=0.6, label="candidates")]
    figure.legend(handles=handles, ncol=3, loc="outside lower center", frameon=False)
    bar = figure.colorbar(mappable, ax=list(axes), location="right", shrink=0.8, aspect=25, pad=0.02)
    bar.set_label("cost J (low: yellow)")
    figure.suptitle(title)
    return figure


def shield_activity(log: Any, slack_unit: str, title: str) -> Figure:
    """Over an episode with a shield: nominal and executed ``w`` (rad/s) and ``a`` (m/s²), the
    certificate's slack, and per step where the executed control came from (filled red
    where the shield stepped in)."""
    results = [record.shield for record in log.records]
    t = np.arange(len(results)) * DT
    nominal = np.array([r.nominal for r in results], dtype=float).reshape(-1, 2)
    executed = np.array([r.control for r in results], dtype=float).reshape(-1, 2)
    stepped_in = np.array([r.intervened for r in results], dtype=bool)
    figure = Figure(figsize=(WIDTH_IN, 4.8), layout="constrained")
    axes = figure.subplots(4, 1, sharex=True, height_ratios=(1, 1, 1, 0.8))
    for axis, channel, label in ((axes[0], 0, "w (rad/s)"), (axes[1], 1, "a (m/s²)")):
        axis.step(t, nominal[:, channel], where="post", color="0.55", lw=1.0)
        axis.step(t, executed[:, channel], where="post", color="tab:blue", lw=1.0)
        axis.set_ylabel(label)
    slack = np.array([r.slack for r in results], dtype=float)
    certified = np.array([r.certified for r in results], dtype=bool)
    axes[2].plot(t, slack, color="tab:purple", lw=1.0)
    axes[2].plot(t[~certified], slack[~certified], "x", color="tab:red", markersize=4)
    axes[2].axhline(0.0, color="black", lw=0.6, ls="--")
    axes[2].set_ylabel(f"slack ({slack_unit})")
    sources = sorted({r.source for r in results})
    where = np.array([sources.index(r.source) for r in results])
    axes[3].scatter(t[~stepped_in], where[~stepped_in], s=6, facecolors="none", edgecolors="0.5")
    axes[3].scatter(t[stepped_in], where[stepped_in], s=8, color="tab:red")
    axes[3].set_yticks(range(len(sources)), sources)
    axes[3].set_ylim(-0.6, len(sources) - 0.4)
    axes[3].set_ylabel("source")
    axes[3].set_xlabel("time (s)")
    for axis in axes[:3]:
        for k in np.flatnonzero(stepped_in):
            axis.axvspan(t[k], t[k] + DT, color="tab:red", alpha=0.15, lw=0)
    handles = [Line2D([], [], color="0.55", label="nominal"), Line2D([], [], color="tab:blue", label="executed"),
               Patch(color="tab:red", alpha=0.3, label="shield stepped in"),
               Line2D([], [], color="tab:purple", label="slack"),
               Line2D([], [], marker="x", ls="", color="tab:red", label="not certified"),
               Line2D([], [], marker="o", ls="", markerfacecolor="none", color="0.5", markersize=3, label="passed")]
    top_legend(axes[0], handles, ncol=3, above=1.04)
    figure.suptitle(f"{title}:\nthe shield stepped in at {stepped_in.sum()} of {len(results)} steps")
    return figure
