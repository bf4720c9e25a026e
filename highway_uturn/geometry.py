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
)


def circle_centres(state: Any, xp: Any = np) -> Any:
    """Centres ``(..., 2, 2)`` of the dual-circle model: ``[..., 0]`` front, ``[..., 1]`` rear."""
    heading = xp.stack([xp.cos(state[..., 2]), xp.sin(state[..., 2])], axis=-1)
    centre = state[..., :2]
    return xp.stack([centre + CIRCLE_OFFSET * heading, centre - CIRCLE_OFFSET * heading], axis=-2)


def _distance(a: Any, b: Any, xp: Any) -> Any:
    return xp.sqrt(xp.sum((a - b) ** 2, axis=-1))


def hv_clearance_point(ego: Any, other: Any, xp: Any = np) -> Any:
    """Paper's clearance to a vehicle: centre distance − 0.6 m."""
    return _distance(ego[..., :2], other[..., :2], xp) - POINT_MODEL_HV_RADIUS


def hv_clearance_footprint(ego: Any, other: Any, xp: Any = np) -> Any:
    """Dual-circle clearance to a vehicle: min over the 4 circle pairs of distance − 0.6 m."""
    ego_c = circle_centres(ego, xp)[..., :, None, :]  # (..., 2, 1, 2)
    other_c = circle_centres(other, xp)[..., None, :, :]  # (..., 1, 2, 2)
    pair_distances = _distance(ego_c, other_c, xp)  # (..., 2, 2)
    return xp.min(pair_distances.reshape(pair_distances.shape[:-2] + (4,)), axis=-1) - FOOTPRINT_HV_RADIUS


def post_clearance_point(ego: Any, post_xy: Any, xp: Any = np) -> Any:
    """Paper's clearance to a post: centre distance − 0.4 m."""
    return _distance(ego[..., :2], post_xy, xp) - POINT_MODEL_POST_RADIUS


def post_clearance_footprint(ego: Any, post_xy: Any, xp: Any = np) -> Any:
    """Dual-circle clearance to a post: min over the EV's 2 circles of distance − 0.4 m."""
    distances = _distance(circle_centres(ego, xp), post_xy[..., None, :], xp)  # (..., 2)
    return xp.min(distances, axis=-1) - FOOTPRINT_POST_RADIUS
