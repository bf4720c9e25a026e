"""The lane-aware EV–HV game: the HV drives in its lane, the EV anywhere.

The paper's relative game lets the HV swerve anywhere its yaw rate allows, for 1 s. Here the
HV is known to stay in its lane — its body anywhere inside the lane's edges, its heading
within ``±LaneBand.heading`` of the lane's direction (spec §8) — so only its progress along
the lane is a dynamic state, and the game can be solved to convergence (no horizon).

Coordinates, in the frame of the HV's lane (x along the lane's direction of travel, y across
it, the same origin as the road)::

    x_l = [s, y, ψ, v, v_h],   s = x_ev − x_hv (along the lane), y = y_ev, ψ = θ_ev (wrapped
                               to [0, 2π)), v the EV's speed, v_h the HV's

    ẋ_l = f0(x_l) + G_A u + G_B(x_l) d
    f0  = [v cos ψ, v sin ψ, 0, 0, 0]
    G_A = [[0, 0], [0, 0], [1, 0], [0, 1], [0, 0]]          u = [w, a]
    G_B = [[−v_h, 0], [0, 0], [0, 0], [0, 0], [0, 1]]        d = [c, a_h]

The disturbance ``c ∈ [cos(heading band), 1]`` is the share of the HV's speed along the lane
(its heading inside the band), ``a_h`` its acceleration. Its lateral position and heading
inside the band are folded into the failure set: :func:`lane_failure` is the dual-circle
clearance from the EV to the union of every HV footprint the band allows (the distance to a
rectangle around the band's circle centres, so never larger than the true clearance).

The lower lane runs east (the paper's HVs); an HV in the upper, westbound lane is seen in its
own lane's frame by a half turn of the road (``s``, ``y`` negated, ``ψ`` turned by π), so one
value function serves both lanes. Shapes: world states ``(..., 4)`` ``[px, py, θ, v]``, lane
states ``(..., 5)``; units m, rad, m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
from jax import Array

from highway_uturn.constants import (
    CIRCLE_OFFSET,
    FOOTPRINT_HV_RADIUS,
    HV_CONTROL_BOX,
    LANE_WIDTH,
    LOWER_LANE_Y,
    VEHICLE_WIDTH,
    ControlBox,
)

LANE_STATE_DIM = 5


@dataclass(frozen=True)
class LaneBand:
    """Where an in-lane HV may be: its centre within ``±offset`` (m) of the lane centre, its
    heading within ``±heading`` (rad) of the lane's direction, and its body inside the lane's
    edges (spec §8).

    The default ``offset`` puts the 0.4 m-wide body anywhere inside the 1.5 m lane; the default
    ``heading`` is how far the HV's yaw-rate bound lets it turn at full speed and still steer
    back inside the band (``√(2 ω_max · 2 offset / v_max)`` ≈ 0.31 rad), rounded down.
    """

    offset: float = (LANE_WIDTH - VEHICLE_WIDTH) / 2
    heading: float = 0.3

    def __post_init__(self) -> None:
        if not (0 <= self.offset < LANE_WIDTH / 2 and 0 <= self.heading < math.pi / 2):
            raise ValueError(f"LaneBand needs 0 <= offset < {LANE_WIDTH / 2} m and 0 <= heading < π/2, got {self}")

    @property
    def circle_reach(self) -> float:
        """Largest lateral offset (m) of an HV circle centre from the lane centre.

        ``offset + L sin(heading)`` from the band, and never more than ``(lane − body width)/2``:
        the body's outer corner lies ``(l/2 − L) sin h + (W/2) cos h ≥ W/2`` beyond the circle
        centre for every ``h ∈ [0, π/2]`` (``l``, ``W`` the body's length and width), and the
        body stays inside the lane. (Without the second bound a turned HV at the band's edge
        would poke 0.07 m across the centre line, and an EV waiting on its own lane's centre
        would read as closer than it can be.)
        """
        return min(self.offset + CIRCLE_OFFSET * math.sin(self.heading), (LANE_WIDTH - VEHICLE_WIDTH) / 2)

    def disturbance_box(self, hv_box: ControlBox = HV_CONTROL_BOX) -> ControlBox:
        """The box of ``d = [c, a_h]``: ``c ∈ [cos heading, 1]``, ``a_h`` the HV's bounds."""
        return ControlBox(math.cos(self.heading), 1.0, hv_box.a_min, hv_box.a_max)


DEFAULT_BAND = LaneBand()
BAND_TOLERANCE = 1e-5  # m and rad: float32 rounding of a state on the band's edge (the shields' margins cover it)


def lane_sign(other: Array) -> Array:
    """``(...)``: the direction of travel along x of the lane an HV ``other (..., 4)`` is in,
    ``+1`` in the lower half of the road (eastbound), ``−1`` in the upper half (westbound)."""
    return jnp.where(jnp.asarray(other)[..., 1] >= 0, -1.0, 1.0)


def out_of_band(hvs: Any, band: LaneBand = DEFAULT_BAND, xp: Any = jnp) -> Any:
    """``(...)`` bool: whether each HV ``hvs (..., 4)`` is outside its lane's band, the set the
    lane model assumes it in: its centre more than ``band.offset`` (m) from its lane's centre,
    its heading more than ``band.heading`` (rad) from the lane's direction, or one of its circle
    centres more than :attr:`LaneBand.circle_reach` (m) from the lane's centre (its body across
    the lane's edge), each by more than :data:`BAND_TOLERANCE`. The lane is the half of the road
    the HV's centre is in (:func:`lane_sign`), so an HV across the centre line is out, heading
    against its new lane. ``xp``: ``jnp`` (traceable) or ``np``."""
    hvs = xp.asarray(hvs)
    sign = xp.where(hvs[..., 1] >= 0, -1.0, 1.0)
    lateral = xp.abs(sign * hvs[..., 1] - LOWER_LANE_Y)
    turned = hvs[..., 2] + xp.where(sign < 0, math.pi, 0.0)
    heading = xp.abs(xp.arctan2(xp.sin(turned), xp.cos(turned)))
    circles = lateral + CIRCLE_OFFSET * xp.abs(xp.sin(turned))  # the farther circle's offset
    return ((lateral > band.offset + BAND_TOLERANCE) | (heading > band.heading + BAND_TOLERANCE)
            | (circles > band.circle_reach + BAND_TOLERANCE))


def lane_state(ego: Array, other: Array) -> Array:
    """Lane state ``(..., 5)`` of the EV ``ego (..., 4)`` against an HV ``other (..., 4)``.

    An HV in the lower half of the road (``y < 0``) is in the eastbound lane; one in the upper
    half is seen in the westbound lane's frame (the road turned by π).
    """
    ego, other = jnp.asarray(ego), jnp.asarray(other)
    sign = lane_sign(other).astype(ego.dtype)
    s = sign * (ego[..., 0] - other[..., 0])
    y = sign * ego[..., 1]
    psi = jnp.mod(ego[..., 2] + jnp.where(sign < 0, jnp.pi, 0.0), 2 * jnp.pi)
    v = jnp.broadcast_to(ego[..., 3], s.shape)
    v_h = jnp.broadcast_to(other[..., 3], s.shape)
    return jnp.stack([s, y, psi, v, v_h], axis=-1)


def lane_drift(x: Array) -> Array:
    """``f0(x_l)`` ``(..., 5)``."""
    psi, v = x[..., 2], x[..., 3]
    zero = jnp.zeros_like(v)
    return jnp.stack([v * jnp.cos(psi), v * jnp.sin(psi), zero, zero, zero], axis=-1)


def lane_control_jacobian(x: Array) -> Array:
    """``G_A`` ``(..., 5, 2)`` (columns ``w``, ``a``); constant."""
    g_a = jnp.zeros((LANE_STATE_DIM, 2), dtype=jnp.result_type(x)).at[2, 0].set(1.0).at[3, 1].set(1.0)
    return jnp.broadcast_to(g_a, x.shape[:-1] + (LANE_STATE_DIM, 2))


def lane_disturbance_jacobian(x: Array) -> Array:
    """``G_B(x_l)`` ``(..., 5, 2)`` (columns ``c``, ``a_h``)."""
    v_h = x[..., 4]
    zero, one = jnp.zeros_like(v_h), jnp.ones_like(v_h)
    c_column = jnp.stack([-v_h, zero, zero, zero, zero], axis=-1)
    a_column = jnp.stack([zero, zero, zero, zero, one], axis=-1)
    return jnp.stack([c_column, a_column], axis=-1)


def lane_failure(x: Array, band: LaneBand = DEFAULT_BAND) -> Array:
    """``l(x_l)`` (m): dual-circle clearance from the EV to every HV footprint of the band.

    The HV's front circle centre lies in ``[L cos h, L] × [y_c − r, y_c + r]`` (``L`` the circle
    offset, ``h`` the heading band, ``r`` the band's :attr:`LaneBand.circle_reach`, ``y_c`` the
    lane centre), its rear one in the mirror image; the clearance is the smaller distance from
    the EV's two circle centres to those rectangles, minus the two radii.
    """
    x = jnp.asarray(x)
    s, y, psi = x[..., 0], x[..., 1], x[..., 2]
    near, far = CIRCLE_OFFSET * math.cos(band.heading), CIRCLE_OFFSET
    reach = band.circle_reach
    y_lo, y_hi = LOWER_LANE_Y - reach, LOWER_LANE_Y + reach
    cos, sin = jnp.cos(psi), jnp.sin(psi)
    nearest = None
    for side in (1.0, -1.0):  # the EV's front and rear circles
        cx, cy = s + side * CIRCLE_OFFSET * cos, y + side * CIRCLE_OFFSET * sin
        dy = jnp.maximum(jnp.maximum(y_lo - cy, cy - y_hi), 0.0)
        for x_lo, x_hi in ((near, far), (-far, -near)):  # the HV's front and rear circles
            dx = jnp.maximum(jnp.maximum(x_lo - cx, cx - x_hi), 0.0)
            d2 = dx * dx + dy * dy
            nearest = d2 if nearest is None else jnp.minimum(nearest, d2)
    return jnp.sqrt(nearest) - FOOTPRINT_HV_RADIUS
