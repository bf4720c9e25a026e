"""Clearances between footprints: the paper's point model and the dual-circle model.

One implementation serves the environment (numpy, for ``info`` and metrics) and the HJ
failure sets (``jax.numpy``, evaluated on the grid with the EV at the origin), via ``xp``.
All functions are elementwise over leading batch axes. States are ``(..., ≥3)``
``[px, py, θ, ...]``; post positions ``(..., 2)``. Clearances are in metres, ``≤ 0`` means
the modelled shapes touch or overlap (spec §3, §6).

- Point model (paper): centre distance minus ``r_s`` (0.6 m to an HV, 0.4 m to a post).
- Footprint model (ours, default): each vehicle is two circles of radius 0.3 m centred
  0.25 m ahead of and behind its centre; clearance is the minimum over circle pairs of
  centre distance minus the sum of radii (0.6 m between vehicles, 0.4 m to a post).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from highway_uturn.constants import (
    CIRCLE_OFFSET,
    FOOTPRINT_HV_RADIUS,
    FOOTPRINT_POST_RADIUS,
    POINT_MODEL_HV_RADIUS,
    POINT_MODEL_POST_RADIUS,
    POST_SPACING,
)


def circle_centres(px: Any, py: Any, theta: Any, xp: Any = np) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    """Centres ``((front_x, front_y), (rear_x, rear_y))`` of a vehicle's two footprint circles,
    for its position ``px, py`` (m) and heading ``theta`` (rad), each of any shape ``xp``
    broadcasts (numpy, jax.numpy or CasADi symbols).

    The clearances below work on these components rather than on stacked ``(..., 2)``
    points: under ``jit`` on a CPU, XLA vectorises contiguous per-component arrays far better
    than strided slices.
    """
    cos, sin = xp.cos(theta), xp.sin(theta)
    return (px + CIRCLE_OFFSET * cos, py + CIRCLE_OFFSET * sin), (px - CIRCLE_OFFSET * cos, py - CIRCLE_OFFSET * sin)


def _centre_components(state: Any, xp: Any) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
    return circle_centres(state[..., 0], state[..., 1], state[..., 2], xp)


def _squared_distance(a: tuple[Any, Any], b: tuple[Any, Any]) -> Any:
    return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2


def hv_clearance_point(ego: Any, other: Any, xp: Any = np) -> Any:
    """Paper's clearance to a vehicle: centre distance − 0.6 m."""
    centre_distance = xp.sqrt(_squared_distance((ego[..., 0], ego[..., 1]), (other[..., 0], other[..., 1])))
    return centre_distance - POINT_MODEL_HV_RADIUS


def hv_clearance_footprint(ego: Any, other: Any, xp: Any = np) -> Any:
    """Dual-circle clearance to a vehicle: min over the 4 circle pairs of distance − 0.6 m."""
    ego_front, ego_rear = _centre_components(ego, xp)
    other_front, other_rear = _centre_components(other, xp)
    # The square root is monotonic: one of it, after the minimum over the pairs.
    nearest = xp.minimum(
        xp.minimum(_squared_distance(ego_front, other_front), _squared_distance(ego_front, other_rear)),
        xp.minimum(_squared_distance(ego_rear, other_front), _squared_distance(ego_rear, other_rear)),
    )
    return xp.sqrt(nearest) - FOOTPRINT_HV_RADIUS


def post_clearance_point(ego: Any, post_xy: Any, xp: Any = np) -> Any:
    """Paper's clearance to a post: centre distance − 0.4 m."""
    post = (post_xy[..., 0], post_xy[..., 1])
    return xp.sqrt(_squared_distance((ego[..., 0], ego[..., 1]), post)) - POINT_MODEL_POST_RADIUS


def post_clearance_footprint(ego: Any, post_xy: Any, xp: Any = np) -> Any:
    """Dual-circle clearance to a post: min over the EV's 2 circles of distance − 0.4 m."""
    front, rear = _centre_components(ego, xp)
    post = (post_xy[..., 0], post_xy[..., 1])
    return xp.sqrt(xp.minimum(_squared_distance(front, post), _squared_distance(rear, post))) - FOOTPRINT_POST_RADIUS


def divider_segments(posts: np.ndarray, spacing: float = POST_SPACING) -> np.ndarray:
    """The walls ``(S, 2, 2)`` that join each row of ``posts (P, 2)``: consecutive posts on one
    line ``y`` no farther than ``spacing`` (m) apart are one wall, from the first centre to the
    last (a run of a single post is no wall)."""
    posts = np.asarray(posts, dtype=float).reshape(-1, 2)
    segments = []
    for y in np.unique(posts[:, 1]):
        xs = np.sort(posts[posts[:, 1] == y, 0])
        breaks = np.flatnonzero(np.diff(xs) > spacing + 1e-9)
        for run in np.split(xs, breaks + 1):
            if len(run) > 1:
                segments.append([[run[0], y], [run[-1], y]])
    return np.asarray(segments, dtype=float).reshape(-1, 2, 2)


def wall_points(segments: np.ndarray, spacing: float) -> np.ndarray:
    """Points ``(Q, 2)`` along each of ``segments (S, 2, 2)``, its ends included, at most
    ``spacing`` (m) apart: a wall as a row of posts, for costs that read posts one by one."""
    points = []
    for start, end in np.asarray(segments, dtype=float).reshape(-1, 2, 2):
        count = max(2, int(np.ceil(np.hypot(*(end - start)) / spacing)) + 1)
        points.append(start + np.linspace(0.0, 1.0, count)[:, None] * (end - start))
    return np.concatenate(points) if points else np.zeros((0, 2))


def nearest_segment_points(px: Any, py: Any, segments: Any, xp: Any = np) -> tuple[Any, Any]:
    """The point of each of ``segments (S, 2, 2)`` nearest to the points ``(px, py)`` (each
    ``(...)``), as ``(qx, qy)``, each ``(..., S)`` (m); ``xp`` numpy or jax.numpy."""
    ax, ay = segments[:, 0, 0], segments[:, 0, 1]
    dx, dy = segments[:, 1, 0] - ax, segments[:, 1, 1] - ay
    rx, ry = px[..., None] - ax, py[..., None] - ay
    t = xp.clip((rx * dx + ry * dy) / xp.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
    return ax + t * dx, ay + t * dy


def segment_distance(px: Any, py: Any, segments: Any, xp: Any = np) -> Any:
    """Distance (m) from the points ``(px, py)`` (each ``(...)``) to each of ``segments (S, 2,
    2)``: ``(..., S)``."""
    qx, qy = nearest_segment_points(px, py, segments, xp)
    return xp.sqrt((px[..., None] - qx) ** 2 + (py[..., None] - qy) ** 2)


def divider_clearance_point(ego: Any, segments: Any, xp: Any = np) -> Any:
    """Paper's clearance to each wall ``(..., S)``: centre distance − 0.4 m, as to a post."""
    return segment_distance(ego[..., 0], ego[..., 1], segments, xp) - POINT_MODEL_POST_RADIUS


def divider_clearance_footprint(ego: Any, segments: Any, xp: Any = np) -> Any:
    """Dual-circle clearance to each wall ``(..., S)``: min over the EV's 2 circles of distance −
    0.4 m, as to a post (a wall is a post swept along its segment)."""
    front, rear = _centre_components(ego, xp)
    return xp.minimum(segment_distance(*front, segments, xp), segment_distance(*rear, segments, xp)) \
        - FOOTPRINT_POST_RADIUS


def nearest_posts(positions: Any, posts: Any, count: int, xp: Any = np) -> Any:
    """Indices ``(..., min(count, P))`` of the posts ``posts (P, 2)`` nearest (centre to
    centre) to each of ``positions (..., 2)`` (m), nearest first; ``xp`` numpy or jax.numpy
    (jittable, ``count`` static)."""
    count = min(int(count), posts.shape[0])
    dist2 = xp.sum((posts - positions[..., None, :2]) ** 2, axis=-1)  # (..., P)
    if xp is np:
        return np.argsort(dist2, axis=-1, kind="stable")[..., :count]
    from jax import lax  # the environment itself never needs JAX

    return lax.top_k(-dist2, count)[1]
