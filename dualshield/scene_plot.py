"""The U-turn scene on a matplotlib ``Axes``: the road, its posts, vehicles and their tracks.

Positions in m (world frame of ``uturn-v0``), times in s. Tracks fade with time as in the
paper: a vehicle's footprint every :data:`TRACK_EVERY` steps, pale at the start and full at
the end, on the colour map of its kind (EV blue, HVs red).
"""

from __future__ import annotations

from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import PolyCollection
from matplotlib.colors import LinearSegmentedColormap, Normalize
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from highway_uturn.constants import (DT, LOWER_LANE_Y, POST_RADIUS, POSTS_XY, UPPER_LANE_Y, VEHICLE_LENGTH,
                                     VEHICLE_WIDTH, Y_MAX, Y_MIN)

X_RANGE = (-10.0, 8.0)  # m: the HVs' starts, the opening (x 0–3 m) and the EV's exit
EV_CMAP, HV_CMAP = "Blues", "Reds"
TRACK_EVERY = 5  # steps between drawn footprints of the EV (0.5 s)
HV_TRACK_EVERY = 10  # ... and of an HV (1 s: they move faster and overlap less)
FADE_FROM = 0.25  # colour-map position of the first footprint (pale), the last one is at 1
COLLISION_STYLE = dict(marker="X", color="black", markersize=8, markeredgecolor="yellow", ls="")


def footprints(states: np.ndarray) -> np.ndarray:
    """``(T, 4, 2)`` corners (m) of the ``VEHICLE_LENGTH × VEHICLE_WIDTH`` rectangles of ``states (T, ≥3)``."""
    states = np.asarray(states, dtype=float).reshape(-1, states.shape[-1])
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2]
    cos, sin = np.cos(states[:, 2]), np.sin(states[:, 2])
    rotation = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (T, 2, 2)
    return states[:, None, :2] + np.einsum("tij,cj->tci", rotation, half)


def draw_road(axis: Axes, x_range: tuple[float, float] = X_RANGE) -> None:
    """Road edges, lane centres (dashed) and the posts of the centre line, in m."""
    for y in (Y_MIN, Y_MAX):
        axis.axhline(y, color="0.3", lw=1.0, zorder=1)
    for y in (LOWER_LANE_Y, UPPER_LANE_Y):
        axis.axhline(y, color="0.65", lw=0.6, ls=(0, (4, 4)), zorder=1)
    inside = (POSTS_XY[:, 0] >= x_range[0] - 1) & (POSTS_XY[:, 0] <= x_range[1] + 1)
    for x, y in POSTS_XY[inside]:
        axis.add_patch(Circle((x, y), POST_RADIUS * 1.5, color="0.15", zorder=3))
    axis.set_xlim(*x_range)
    axis.set_xticks(np.arange(np.ceil(x_range[0] / 2) * 2, x_range[1] + 0.1, 2.0))
    axis.set_ylim(Y_MIN - 0.25, Y_MAX + 0.25)
    axis.set_aspect("equal")
    axis.set_ylabel("y (m)")


def draw_track(axis: Axes, states: np.ndarray, cmap: str, t_max: float, every: int = TRACK_EVERY) -> None:
    """Footprints of ``states (T + 1, 4)`` every ``every`` steps (and the last), coloured by
    time on ``cmap`` from pale (t = 0) to full (t = ``t_max`` s), and the centre's path."""
    states = np.asarray(states, dtype=float)
    steps = np.unique(np.r_[np.arange(0, len(states), every), len(states) - 1])
    colours = _faded(cmap, steps * DT / max(t_max, DT))
    axis.add_collection(PolyCollection(footprints(states[steps]), facecolors=colours, edgecolors="0.2",
                                       linewidths=0.3, zorder=4))
    axis.plot(states[:, 0], states[:, 1], color=_faded(cmap, np.array([1.0]))[0], lw=0.8, zorder=5)


def draw_vehicles(axis: Axes, states: np.ndarray, cmap: str) -> None:
    """Footprints of ``states (K, 4)`` in the full colour of ``cmap`` (a snapshot's vehicles)."""
    axis.add_collection(PolyCollection(footprints(np.asarray(states, dtype=float).reshape(-1, 4)),
                                       facecolors=_faded(cmap, np.ones(1)), edgecolors="white", linewidths=0.8,
                                       zorder=7))


def _faded(cmap: str, fraction: np.ndarray) -> np.ndarray:
    return matplotlib.colormaps[cmap](FADE_FROM + (1 - FADE_FROM) * np.clip(fraction, 0.0, 1.0))


def draw_episode(axis: Axes, log: Any, t_max: float) -> None:
    """The road and an :class:`dualshield.episode.EpisodeLog`'s EV and HV tracks; a cross where
    it ended in a collision."""
    draw_road(axis)
    for hv in range(log.hv_states.shape[1]):
        draw_track(axis, log.hv_states[:, hv], HV_CMAP, t_max, HV_TRACK_EVERY)
    draw_track(axis, log.ev_states, EV_CMAP, t_max)
    if log.collision:
        axis.plot(*log.ev_states[-1, :2], zorder=6, **COLLISION_STYLE)


def outcome(log: Any) -> str:
    """``"success at 4.1 s"``, ``"collision with hv0 at 2.3 s"`` or ``"no success in 10.0 s"``."""
    end = len(log.actions) * DT
    if log.collision:
        return f"collision with {log.collided_with} at {end:.1f} s"
    completion = log.metrics().completion_time
    return f"success at {completion:.1f} s" if np.isfinite(completion) else f"no success in {end:.1f} s"


def scene_legend_handles(collision: bool = True) -> list[Line2D]:
    """Legend entries of :func:`draw_episode`: EV, HV, post (and the collision cross)."""
    handles = [
        Line2D([], [], marker="s", ls="", color=matplotlib.colormaps[EV_CMAP](0.9), label="EV"),
        Line2D([], [], marker="s", ls="", color=matplotlib.colormaps[HV_CMAP](0.9), label="HV"),
        Line2D([], [], marker="o", ls="", color="0.15", markersize=3, label="post"),
    ]
    if collision:
        handles.append(Line2D([], [], label="collision", **COLLISION_STYLE))
    return handles


def time_colorbar(figure: Any, axes: Any, t_max: float) -> None:
    """A colour bar of time (s) for the tracks' fading (the EV's colour map)."""
    base = matplotlib.colormaps[EV_CMAP]
    faded = LinearSegmentedColormap.from_list("faded", base(np.linspace(FADE_FROM, 1.0, 64)))
    bar = figure.colorbar(ScalarMappable(Normalize(0.0, t_max), faded), ax=axes, location="bottom",
                          shrink=0.6, aspect=30, pad=0.02)
    bar.set_label("time (s): pale early, dark late (HVs alike in red)")
