"""Failure sets ``l(x_r)`` of the two games, evaluated on relative states (spec §3).

``l < 0`` is a collision of the modelled shapes. The EV sits at the origin with heading 0 and
the other object at the relative position (and heading ``φ_r``), so one geometry
implementation (``highway_uturn.geometry``) serves the simulator's metrics and the HJ grid.

- ``"footprint"`` (ours, default): dual-circle clearance in metres — the minimum over the four
  circle pairs of centre distance − 0.6 m (HV), over the EV's two circles of distance − 0.4 m
  (post). A car 0.8 m behind another overlaps it, as the 1.0 m footprints do.
- ``"point"`` (the paper): ``l = |p_r|² − r_s²`` in m², ``r_s = 0.6`` (HV) / ``0.4`` (post); the
  EV is a point and the other object's radius is inflated. It has the same zero level set as
  ``geometry.*_clearance_point`` (distance − r_s) but the paper's quadratic scale, so values and
  gradients match the paper's ``V`` (a shield tuned on it must use m²).

Shapes: HV states ``(..., 5)`` → ``(...)``; post states ``(..., 3)`` → ``(...)``.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from jax import Array

from highway_uturn import geometry
from highway_uturn.constants import POINT_MODEL_HV_RADIUS, POINT_MODEL_POST_RADIUS

FAILURE_SETS = ("footprint", "point")


def _check(failure: str) -> None:
    if failure not in FAILURE_SETS:
        raise ValueError(f"unknown failure set {failure!r}; choose one of {FAILURE_SETS}")


def _failure(x: Array, n_coords: int, footprint: Any, point: Any, radius: float, failure: str) -> Array:
    """``l`` of the object whose first ``n_coords`` relative coordinates are its pose, seen
    from the EV at the origin with heading 0."""
    _check(failure)
    x = jnp.asarray(x)
    ego = jnp.zeros(x.shape[:-1] + (3,), dtype=x.dtype)
    other = x[..., :n_coords]
    if failure == "footprint":
        return footprint(ego, other, xp=jnp)
    distance = point(ego, other, xp=jnp) + radius
    return distance**2 - radius**2


def hv_failure(x_r: Array, failure: str = "footprint") -> Array:
    """``l(x_r)`` of the EV–HV game for relative states ``x_r (..., 5)`` (m or m², see module)."""
    return _failure(x_r, 3, geometry.hv_clearance_footprint, geometry.hv_clearance_point,
                    POINT_MODEL_HV_RADIUS, failure)


def post_failure(x_p: Array, failure: str = "footprint") -> Array:
    """``l(x_p)`` of the EV–post game for relative states ``x_p (..., 3)`` (m or m², see module)."""
    return _failure(x_p, 2, geometry.post_clearance_footprint, geometry.post_clearance_point,
                    POINT_MODEL_POST_RADIUS, failure)
