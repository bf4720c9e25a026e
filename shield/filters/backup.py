"""A backup-verified shield: a control is executed only when a braking manoeuvre after it is
proven to keep the EV clear of every in-lane HV and every post until the EV stands still
outside every lane band, where no in-lane HV can reach it. The divider's walls, where the world
has them, are obstacles like the posts.

Why: the lattice value functions (:mod:`shield.values.discrete`) are
optimistic by up to a few decimetres near their boundary, at the nodes as well as between
them (the semi-Lagrangian programme interpolates at every hold, and the error adds up along an
escape: docs/value_functions.md), so no margin makes ``V ≥ δ`` a proof. The check here reads no
lattice. The EV's motion is the simulator's exact held-control flow; an in-lane HV
(:mod:`shield.values.lane`: centre and heading inside its band, ``|a_h| ≤ 1``, speed in ``[0, 4]``) can
only be, at time ``t``, somewhere along its lane between ``x_h + cos(band) · braking travel``
and ``x_h + full-throttle travel``, so its reachable footprints over a time interval lie inside
one rectangle (the band across, that interval's progress along). A manoeuvre (a sequence of
held controls, :class:`BackupLibrary`) is *verified* when

- over every sub-interval of ``dt / substeps`` the EV's footprint circles, grown by how far they
  can move inside it, keep ``margin`` from every HV's rectangle, every post and every wall, and
- it ends at rest with both circles ``margin`` clear of every HV's whole band (beyond the end the
  EV holds still, which no in-lane HV can disturb).

The shield (:class:`BackupShield`) executes the proposed (nominal) control when some
library manoeuvre after it is verified, and stores that manoeuvre; else the verified library
manoeuvre from now that comes to rest nearest to where the EV is (one that runs on only when no
braking one is verified); else it follows the stored one, whose remainder stays verified (an
HV's reachable interval from where it is now lies inside the one from where it was). A state
with a verified manoeuvre therefore keeps one forever (up to float32 rounding, which ``margin``
covers with the dual-circle model's 2 cm at the rectangles' corners): the pattern of backup
control barrier functions (Gurriet et al., 2020) and gatekeeper (Agrawal & Panagou, 2024). The
HVs are taken jointly, so an EV squeezed between a braking leader and an accelerating follower
is seen, which the minimum of single-HV values is not.

An HV outside its band breaks the model: the shield names it (``ShieldResult.out_of_model``)
and verifies against the fan its centre can reach under the HV control box alone
(:func:`_fan_distance`) over the manoeuvre's horizon, without certifying (docs/shield_filter.md).

Coordinates: world states ``(..., 4)`` ``[px, py, θ, v]``, posts ``(P, 2)``; m, rad, m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import (
    CIRCLE_OFFSET,
    CIRCLE_RADIUS,
    DT,
    EV_CONTROL_BOX,
    FOOTPRINT_HV_RADIUS,
    HV_CONTROL_BOX,
    LOWER_LANE_Y,
    POST_RADIUS,
    SPEED_MAX,
)
from highway_uturn.geometry import circle_centres, segment_distance
from highway_uturn.kinematics import held_control_flow
from shield.filters.base import ShieldResult, intervened
from shield.values.lane import DEFAULT_BAND, LaneBand, lane_sign, out_of_band

MARGIN = 0.05  # m: the dual circles miss the rectangles' corners by up to 2 cm per vehicle
SUBSTEPS = 8  # sub-intervals per hold: the circles stray at most 2.7 cm from a sub-interval's middle
STOPPED = 1e-6  # m/s: the speed at the end of a verified manoeuvre


def braking_travel(v0: Any, t: Any, a: float = -HV_CONTROL_BOX.a_min) -> Any:
    """Distance (m) covered in ``t`` (s) from speed ``v0`` braking at ``a`` to a stop."""
    t_stop = v0 / a
    return jnp.where(t < t_stop, v0 * t - a * t * t / 2, v0 * v0 / (2 * a))


def throttle_travel(v0: Any, t: Any, a: float = HV_CONTROL_BOX.a_max, v_max: float = SPEED_MAX) -> Any:
    """Distance (m) covered in ``t`` (s) from speed ``v0`` accelerating at ``a`` up to ``v_max``."""
    t_top = (v_max - v0) / a
    return jnp.where(t < t_top, v0 * t + a * t * t / 2, v0 * t_top + a * t_top * t_top / 2 + v_max * (t - t_top))


def _yaw_rates(holds: int, lead_holds: tuple[int, ...], n_yaw_rates: int) -> np.ndarray:
    """``n_yaw_rates`` yaw rates spanning the EV box (0 alone for one), after checking the
    library's sizes."""
    if not lead_holds or holds <= max(lead_holds) or min(lead_holds) < 0 or n_yaw_rates < 1:
        raise ValueError(f"need 0 <= lead_holds < holds and n_yaw_rates >= 1, got {lead_holds}, {holds}, {n_yaw_rates}")
    box = EV_CONTROL_BOX
    return np.linspace(box.w_min, box.w_max, n_yaw_rates) if n_yaw_rates > 1 else np.zeros(1)


@dataclass(frozen=True)
class BackupLibrary:
    """Manoeuvres ``controls (M, K, 2)``: ``M`` sequences of ``K`` held controls ``[w, a]``."""

    controls: np.ndarray

    def __post_init__(self) -> None:
        controls = np.asarray(self.controls, dtype=np.float32)
        if controls.ndim != 3 or controls.shape[2] != 2 or controls.shape[0] < 1 or controls.shape[1] < 1:
            raise ValueError(f"controls must have shape (M, K, 2) with M, K >= 1, got {controls.shape}")
        controls.setflags(write=False)
        object.__setattr__(self, "controls", controls)

    @classmethod
    def braking(cls, holds: int = 60, lead_holds: tuple[int, ...] = (0, 2, 5, 10, 15), n_yaw_rates: int = 5,
                lead_accelerations: tuple[float, ...] = (-1.0, 0.0, 1.0)) -> "BackupLibrary":
        """Lead-in, then brake: hold a lead control ``[w, a]`` (``n_yaw_rates`` yaw rates of the
        EV box × ``lead_accelerations``) for each of ``lead_holds`` holds (0: no lead), then
        brake at the box's limit at each of the yaw rates; ``holds`` in all (6 s by default,
        time to stop from 4 m/s after the longest lead)."""
        box, yaw_rates = EV_CONTROL_BOX, _yaw_rates(holds, lead_holds, n_yaw_rates)
        sequences = []
        for lead in sorted(set(lead_holds)):
            leads = [None] if lead == 0 else [(w, a) for w in yaw_rates for a in lead_accelerations]
            for control in leads:
                for w_brake in yaw_rates:
                    sequence = np.tile([w_brake, box.a_min], (holds, 1))
                    if control is not None:
                        sequence[:lead] = control
                    sequences.append(sequence)
        return cls(np.asarray(sequences))

    @classmethod
    def running(cls, holds: int = 60, lead_holds: tuple[int, ...] = (0, 1, 2, 3, 5, 8, 12), n_yaw_rates: int = 9
                ) -> "BackupLibrary":
        """Turn, then run straight: hold ``[w, a_max]`` (``n_yaw_rates`` yaw rates of the EV
        box) for each of ``lead_holds`` holds, then ``[0, a_max]``; ``holds`` in all (6 s: time
        to reach the top speed from rest). Verified only where the EV ends at top speed and
        its straight run from there is clear for ever (:func:`verify`)."""
        box, yaw_rates = EV_CONTROL_BOX, _yaw_rates(holds, lead_holds, n_yaw_rates)
        sequences = []
        for lead in sorted(set(lead_holds)):
            for w in [0.0] if lead == 0 else yaw_rates:
                sequence = np.tile([0.0, box.a_max], (holds, 1))
                sequence[:lead] = [w, box.a_max]
                sequences.append(sequence)
        return cls(np.asarray(sequences))

    @classmethod
    def default(cls, holds: int = 60) -> "BackupLibrary":
        """:meth:`braking` then :meth:`running` (the shield prefers the first verified)."""
        return cls(np.concatenate([cls.braking(holds).controls, cls.running(holds).controls]))

    @property
    def holds(self) -> int:
        return self.controls.shape[1]

    @property
    def stops(self) -> np.ndarray:
        """``(M,)`` bool: the manoeuvres that end braking (to rest), not running on."""
        return self.controls[:, -1, 1] < 0


def _ev_segments(ego: jax.Array, sequences: jax.Array, substeps: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The EV's circle centres at the middle of each sub-interval ``(C, S)`` per coordinate
    (front x, front y, rear x, rear y), how far a circle may stray from them ``(C, S)``, the
    sub-intervals' start and end times ``(S,)`` and the final states ``(C, 4)``."""
    tau = DT / substeps
    offsets = tau * jnp.arange(1, substeps + 1, dtype=jnp.float32)

    def hold(state, control):
        inside = held_control_flow(state[:, None, :], control[:, None, :], offsets[None, :], DT, EV_CONTROL_BOX, jnp)
        points = jnp.concatenate([state[:, None, :], inside], axis=1)  # (C, n + 1, 4)
        return inside[:, -1], points

    start = jnp.broadcast_to(ego, (sequences.shape[0], 4))
    end, points = jax.lax.scan(hold, start, jnp.swapaxes(sequences, 0, 1))  # (K, C, n + 1, 4)
    (fx, fy), (rx, ry) = circle_centres(points[..., 0], points[..., 1], points[..., 2], jnp)
    mids = [(c[..., :-1] + c[..., 1:]) / 2 for c in (fx, fy, rx, ry)]  # (K, C, n)
    speed = jnp.maximum(points[..., :-1, 3], points[..., 1:, 3])  # monotone inside a hold
    turn = jnp.abs(jnp.clip(jnp.swapaxes(sequences, 0, 1)[..., 0], EV_CONTROL_BOX.w_min, EV_CONTROL_BOX.w_max))
    # A path of length ℓ between two points stays within ℓ/2 of their middle.
    stray = (speed + CIRCLE_OFFSET * turn[..., None]) * tau / 2
    k, c, n = stray.shape

    def flat(a):  # (K, C, n) -> (C, K·n), in time order
        return jnp.swapaxes(a, 0, 1).reshape(c, k * n)

    t0 = (DT * jnp.arange(k)[:, None] + tau * jnp.arange(n)[None, :]).reshape(-1).astype(jnp.float32)
    return tuple(flat(m) for m in mids), flat(stray), (t0, t0 + tau), end


def _box_distance_squared(px, py, x_lo, x_hi, y_lo, y_hi):
    """Squared distance (m²) from the points ``(px, py)`` to the boxes ``[x_lo, x_hi] × [y_lo,
    y_hi]``, all broadcast together (the root is taken after the minimum over HVs, once)."""
    dx = jnp.maximum(jnp.maximum(x_lo - px, px - x_hi), 0.0)
    dy = jnp.maximum(jnp.maximum(y_lo - py, py - y_hi), 0.0)
    return dx * dx + dy * dy


RUN_HORIZON = 1e4  # s: how long a straight run at top speed is followed (for ever, in effect)


def _wall_distance(px: jax.Array, py: jax.Array, walls: jax.Array) -> jax.Array:
    """Distance (m) from points ``(...)`` to the nearest of ``walls (W, 2, 2)`` (segments)."""
    return jnp.min(segment_distance(px, py, walls, jnp), axis=-1)


def _ray_wall_distance(px: jax.Array, py: jax.Array, cos: jax.Array, sin: jax.Array, walls: jax.Array) -> jax.Array:
    """Distance (m) from the rays from ``(px, py)`` along ``(cos, sin)`` (each ``(C,)``) to the
    nearest of ``walls (W, 2, 2)``: 0 where a ray crosses a wall, else the least of the ray's
    origin to the wall and the wall's ends to the ray."""
    ax, ay, bx, by = (walls[None, :, i, j] for i in (0, 1) for j in (0, 1))
    ox, oy, ux, uy = px[:, None], py[:, None], cos[:, None], sin[:, None]

    def to_ray(qx, qy):  # distance of the points q to the rays
        s = jnp.maximum((qx - ox) * ux + (qy - oy) * uy, 0.0)
        return jnp.sqrt((qx - ox - s * ux) ** 2 + (qy - oy - s * uy) ** 2)

    ex, ey = bx - ax, by - ay
    denominator = ux * ey - uy * ex
    safe = jnp.where(jnp.abs(denominator) > 1e-12, denominator, 1.0)
    along_ray = ((ax - ox) * ey - (ay - oy) * ex) / safe
    along_wall = ((ax - ox) * uy - (ay - oy) * ux) / safe
    crosses = (jnp.abs(denominator) > 1e-12) & (along_ray >= 0.0) & (along_wall >= 0.0) & (along_wall <= 1.0)
    apart = jnp.minimum(jnp.minimum(to_ray(ax, ay), to_ray(bx, by)),
                        _wall_distance(px, py, walls)[:, None])
    return jnp.min(jnp.where(crosses, 0.0, apart), axis=1)


def _hv_interval(hv: jax.Array, t: jax.Array, band: LaneBand) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The lane signs of the HVs ``hv (..., 4)`` and the bounds (m) of their centres' reachable
    progress, in their lanes' frames, at times ``t`` (s): ``hv[..., 0]`` broadcast with ``t``."""
    sign = lane_sign(hv)
    x0 = sign * hv[..., 0]
    return sign, x0 + math.cos(band.heading) * braking_travel(hv[..., 3], t), x0 + throttle_travel(hv[..., 3], t)


def _fan_distance(cx: jax.Array, cy: jax.Array, hv: jax.Array, t: jax.Array) -> jax.Array:
    """Distance (m) from the points ``(cx, cy)`` to every place the centre of the HV ``hv (..., 4)``
    can reach by ``t`` (s) under its control box alone, in no lane: a fan about its heading,
    half-angle ``ω_max t`` (a displacement whose direction turned by at most that lies inside
    it, while the fan is convex), radius its full-throttle travel; a disc once the fan would
    open past a half-plane. The points, ``hv[..., 0]`` and ``t`` broadcast together."""
    dx, dy = cx - hv[..., 0], cy - hv[..., 1]
    cos, sin = jnp.cos(hv[..., 2]), jnp.sin(hv[..., 2])
    along, across = dx * cos + dy * sin, jnp.abs(dy * cos - dx * sin)
    radius = throttle_travel(hv[..., 3], t)
    half_angle = HV_CONTROL_BOX.w_max * t
    centre = jnp.hypot(along, across)
    inside = jnp.maximum(centre - radius, 0.0)
    edge_cos, edge_sin = jnp.cos(half_angle), jnp.sin(half_angle)
    foot = jnp.clip(along * edge_cos + across * edge_sin, 0.0, radius)  # nearest point of the fan's edge
    beside = jnp.hypot(along - foot * edge_cos, across - foot * edge_sin)
    in_fan = (jnp.arctan2(across, along) <= half_angle) | (half_angle >= math.pi / 2)
    return jnp.where(in_fan, inside, beside)


def _stop_slack(rest: tuple, end_time: float, hvs: jax.Array, outside: jax.Array, margin: float, band: LaneBand
                ) -> jax.Array:
    """``(C,)``: at rest at ``end_time`` with the circles ``rest`` for ever: clear of every HV
    across its band, or behind the least it can have progressed (an HV never reverses); no
    condition from the HVs ``outside (H,)`` their bands (verified over the horizon only)."""
    reach, far, gap = band.circle_reach, CIRCLE_OFFSET, FOOTPRINT_HV_RADIUS + margin
    slack = jnp.full(rest[0][0].shape, jnp.inf, jnp.float32)
    sign, low, _ = _hv_interval(hvs, jnp.float32(end_time), band)  # (H,)
    for cx, cy in rest:
        cx, cy = cx[:, None], cy[:, None]  # (C, 1): the HVs along the last axis
        across = jnp.maximum(LOWER_LANE_Y - reach - sign * cy, sign * cy - LOWER_LANE_Y - reach) - gap
        behind = low - far - gap - sign * cx
        per_hv = jnp.where(outside, jnp.inf, jnp.maximum(across, behind))  # (C, H)
        # The initial value makes the minimum over no HVs +inf (no condition), as before any HV.
        slack = jnp.minimum(slack, jnp.min(per_hv, axis=-1, initial=jnp.inf))
    return slack


def _run_slack(end: jax.Array, rest: tuple, end_time: float, hvs: jax.Array, outside: jax.Array, posts: jax.Array,
               walls: jax.Array, margin: float, band: LaneBand) -> jax.Array:
    """``(C,)``: at top speed at ``end_time``, then straight on at it for ever: against each HV
    in its band, while the circles are within the band's lateral reach, either ahead of the
    farthest it can have got (which gains at most top speed) or behind the least it can have
    got (which never decreases), and nothing against the HVs ``outside (H,)`` their bands
    (verified over the horizon only); clear of every post along the ray."""
    reach, far, gap = band.circle_reach, CIRCLE_OFFSET, FOOTPRINT_HV_RADIUS + margin
    cos, sin = jnp.cos(end[:, 2]), jnp.sin(end[:, 2])
    slack = jnp.full(end.shape[:1], jnp.inf, jnp.float32)
    sign, low, high = _hv_interval(hvs, jnp.float32(end_time), band)  # (H,)
    # (C, H), the HVs along the last axis: the circles' lane-frame velocity.
    along, across = sign * cos[:, None] * SPEED_MAX, sign * sin[:, None] * SPEED_MAX
    for cx, cy in rest:
        x, y = sign * cx[:, None], sign * cy[:, None]
        edge_a, edge_b = LOWER_LANE_Y - reach - gap, LOWER_LANE_Y + reach + gap
        moving = jnp.abs(across) > 1e-9
        rate = jnp.where(moving, across, 1.0)
        t_a, t_b = (edge_a - y) / rate, (edge_b - y) / rate
        inside_now = (y > edge_a) & (y < edge_b)
        t_in = jnp.where(moving, jnp.maximum(jnp.minimum(t_a, t_b), 0.0), 0.0)
        t_out = jnp.where(moving, jnp.minimum(jnp.maximum(t_a, t_b), RUN_HORIZON),
                          jnp.where(inside_now, RUN_HORIZON, -1.0))
        meets = t_out > t_in

        def ahead(t):
            return x + along * t - (high + SPEED_MAX * t) - far - gap

        def behind(t):
            return low - far - gap - (x + along * t)

        clear = jnp.maximum(jnp.minimum(ahead(t_in), ahead(t_out)), jnp.minimum(behind(t_in), behind(t_out)))
        per_hv = jnp.where(meets & ~outside, clear, jnp.inf)  # (C, H)
        # The initial value makes the minimum over no HVs +inf (no condition), as before any HV.
        slack = jnp.minimum(slack, jnp.min(per_hv, axis=-1, initial=jnp.inf))
    if posts.shape[0]:
        for cx, cy in rest:
            dx, dy = posts[None, :, 0] - cx[:, None], posts[None, :, 1] - cy[:, None]  # (C, P)
            s = jnp.maximum(dx * cos[:, None] + dy * sin[:, None], 0.0)
            off = jnp.sqrt((dx - s * cos[:, None]) ** 2 + (dy - s * sin[:, None]) ** 2)
            slack = jnp.minimum(slack, jnp.min(off, axis=1) - (CIRCLE_RADIUS + POST_RADIUS) - margin)
    if walls.shape[0]:
        for cx, cy in rest:
            slack = jnp.minimum(slack, _ray_wall_distance(cx, cy, cos, sin, walls) - (CIRCLE_RADIUS + POST_RADIUS) - margin)
    return slack


@partial(jax.jit, static_argnames=("substeps", "band"))
def verify(ego: jax.Array, sequences: jax.Array, hvs: jax.Array, posts: jax.Array, margin: float = MARGIN,
           substeps: int = SUBSTEPS, band: LaneBand = DEFAULT_BAND, walls: jax.Array | None = None,
           outside: jax.Array | None = None) -> jax.Array:
    """``(C,)``: each manoeuvre's slack (m), ``≥ 0`` where it is verified (module docstring),
    for the EV at ``ego (4,)``, manoeuvres ``sequences (C, K, 2)``, HVs ``hvs (H, 4)``,
    ``posts (P, 2)`` and the divider's ``walls (W, 2, 2)`` (segments as thick as a post; none by
    default). ``outside (H,)`` bool: the HVs outside their bands, each covered by its reachable
    fan (:func:`_fan_distance`) over the ``K`` holds instead of its lane's rectangles (``None``: :func:`out_of_band`
    of ``hvs``). Beyond its ``K`` holds a manoeuvre that ends at rest stays there (it
    must then be clear of every in-band HV's band, or behind the HV: :func:`_stop_slack`), one
    that ends at top speed runs straight on (:func:`_run_slack`); any other is ``-inf``."""
    return verify_with_ends(ego, sequences, hvs, posts, margin, substeps, band, walls, outside)[0]


@partial(jax.jit, static_argnames=("substeps", "band"))
def verify_with_ends(ego: jax.Array, sequences: jax.Array, hvs: jax.Array, posts: jax.Array, margin: float = MARGIN,
                     substeps: int = SUBSTEPS, band: LaneBand = DEFAULT_BAND, walls: jax.Array | None = None,
                     outside: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """:func:`verify`'s slack ``(C,)`` and the states ``(C, 4)`` the manoeuvres leave the EV in
    (the simulator's held-control flow, the motion the slack was computed on)."""
    return _verify(ego, sequences, hvs, posts, margin, substeps, band, walls, outside, fans=True)


def _verify(ego: jax.Array, sequences: jax.Array, hvs: jax.Array, posts: jax.Array, margin: float, substeps: int,
            band: LaneBand, walls: jax.Array | None, outside: jax.Array | None, fans: bool
            ) -> tuple[jax.Array, jax.Array]:
    """:func:`verify_with_ends`, traced; ``fans=False`` leaves the fans out, for a caller that
    has checked that no HV is out of its band (a batch under ``vmap``, where the check inside
    would compute them anyway)."""
    walls = jnp.zeros((0, 2, 2), jnp.float32) if walls is None else walls
    # A mask, not a Python branch: one compiled function serves every pattern of HVs out of band.
    outside = out_of_band(hvs, band) if outside is None else jnp.asarray(outside, bool).reshape(hvs.shape[:1])
    (fx, fy, rx, ry), stray, (t0, t1), end = _ev_segments(ego, sequences, substeps)
    rest = circle_centres(end[:, 0], end[:, 1], end[:, 2], jnp)  # the circles at the end
    end_time = DT * sequences.shape[1]
    slack = jnp.full(stray.shape, jnp.inf, jnp.float32)
    far = CIRCLE_OFFSET
    y_lo, y_hi = LOWER_LANE_Y - band.circle_reach, LOWER_LANE_Y + band.circle_reach
    # The HVs along a last axis after the circles' (C, S), reduced by a minimum as the posts
    # are: one compiled graph serves any count, and XLA fuses the reduction over it.
    sign, low, _ = _hv_interval(hvs, t0[:, None], band)  # (S, H)
    _, _, high = _hv_interval(hvs, t1[:, None], band)
    for cx, cy in ((fx, fy), (rx, ry)):
        cx, cy = cx[..., None], cy[..., None]  # (C, S, 1)
        d2 = _box_distance_squared(sign * cx, sign * cy, low - far, high + far, y_lo, y_hi)  # (C, S, H)
        # The initial value makes the nearest of no HVs +inf away; the root and the
        # subtractions below are monotone, so they commute with the minimum.
        in_lane = jnp.sqrt(jnp.min(jnp.where(outside, jnp.inf, d2), axis=-1, initial=jnp.inf))

        def nearest_fan(cx=cx, cy=cy):  # (C, S): the nearest fan of the HVs out of their bands
            return jnp.min(jnp.where(outside, _fan_distance(cx, cy, hvs, t1[:, None]) - far, jnp.inf), axis=-1,
                           initial=jnp.inf)

        # The fans cost most of the HV terms and serve only HVs out of their bands (rare): skipped
        # when there are none (under vmap the cond becomes a select, computing both).
        nowhere = jnp.full(stray.shape, jnp.inf, jnp.float32)
        anywhere = jax.lax.cond(jnp.any(outside), nearest_fan, lambda: nowhere) if fans else nowhere
        slack = jnp.minimum(slack, jnp.minimum(in_lane, anywhere) - FOOTPRINT_HV_RADIUS - stray - margin)
    if posts.shape[0]:
        for cx, cy in ((fx, fy), (rx, ry)):
            d2 = (cx[..., None] - posts[:, 0]) ** 2 + (cy[..., None] - posts[:, 1]) ** 2  # (C, S, P)
            gap = jnp.sqrt(jnp.min(d2, axis=-1))
            slack = jnp.minimum(slack, gap - (CIRCLE_RADIUS + POST_RADIUS) - stray - margin)
    if walls.shape[0]:
        for cx, cy in ((fx, fy), (rx, ry)):
            slack = jnp.minimum(slack, _wall_distance(cx, cy, walls) - (CIRCLE_RADIUS + POST_RADIUS) - stray - margin)
    stopped = jnp.where(end[:, 3] <= STOPPED, _stop_slack(rest, end_time, hvs, outside, margin, band), -jnp.inf)
    running = jnp.where(end[:, 3] >= SPEED_MAX - STOPPED,
                        _run_slack(end, rest, end_time, hvs, outside, posts, walls, margin, band), -jnp.inf)
    return jnp.minimum(jnp.min(slack, axis=1), jnp.maximum(stopped, running)), end


@partial(jax.jit, static_argnames=("substeps",))
def certified_slack(egos: jax.Array, sequences: jax.Array, hvs: jax.Array, posts: jax.Array, margin: float = MARGIN,
                    substeps: int = SUBSTEPS, walls: jax.Array | None = None) -> jax.Array:
    """``(B,)``: the best slack over ``sequences (C, K, 2)`` from each of ``egos (B, 4)`` among
    ``hvs (B, H, 4)`` (those out of their bands by their fans: :func:`verify`), ``posts (P, 2)``
    and ``walls (W, 2, 2)``."""
    outside = out_of_band(hvs, DEFAULT_BAND)  # (B, H)

    def batch(fans: bool) -> jax.Array:
        return jax.vmap(lambda e, h, o: jnp.max(_verify(e, sequences, h, posts, margin, substeps, DEFAULT_BAND, walls,
                                                        o, fans)[0]))(egos, hvs, outside)

    # Decided for the whole batch, outside the vmap: under it the fans would be computed for every state.
    return jax.lax.cond(jnp.any(outside), lambda: batch(True), lambda: batch(False))


@dataclass
class BackupShield:
    """The backup-verified shield (module docstring), a :class:`shield.filters.base.Shield`.

    It holds the last verified manoeuvre between calls: :meth:`reset` it at an episode's start.
    A refused proposal is replaced by the verified braking manoeuvre from now that brings the
    EV to rest nearest to where it is, else the running one that ends nearest
    (:meth:`fallback_manoeuvre`): the EV waits where it stands instead of rolling on.

    Each call checks the HVs against the model (:func:`shield.values.lane.out_of_band`) and
    names those outside it in the result's ``out_of_model``; the verification covers them by
    their reachable discs over the manoeuvre's horizon, and the result is then not
    ``certified`` (the for-ever certificate does not hold against them).
    """

    library: BackupLibrary = field(default_factory=BackupLibrary.default)
    margin: float = MARGIN
    substeps: int = SUBSTEPS
    _plan: np.ndarray | None = field(default=None, init=False, repr=False)
    _last: int | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {self.margin!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")

    def reset(self) -> None:
        """Forget the stored manoeuvre (a new episode)."""
        self._plan, self._last = None, None

    def slack(self, ego: Any, hvs: Any, posts: Any, sequences: Any, divider: Any = None,
              outside: Any = None) -> np.ndarray:
        """``(C,)``: :func:`verify` of ``sequences (C, K, 2)`` from ``ego``; ``outside (H,)``: the
        HVs out of their bands (``None``: :meth:`out_of_model`)."""
        ego, sequences, hvs, posts, walls, outside = self._arrays(ego, hvs, posts, sequences, divider, outside)
        return np.asarray(verify(ego, sequences, hvs, posts, self.margin, self.substeps, DEFAULT_BAND, walls, outside))

    def slack_and_ends(self, ego: Any, hvs: Any, posts: Any, sequences: Any, divider: Any = None,
                       outside: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`slack` and the end states ``(C, 4)`` of ``sequences`` (:func:`verify_with_ends`)."""
        ego, sequences, hvs, posts, walls, outside = self._arrays(ego, hvs, posts, sequences, divider, outside)
        slack, ends = verify_with_ends(ego, sequences, hvs, posts, self.margin, self.substeps, DEFAULT_BAND, walls,
                                       outside)
        return np.asarray(slack), np.asarray(ends)

    @staticmethod
    def out_of_model(hvs: Any) -> np.ndarray:
        """``(H,)`` bool: the HVs ``hvs (H, 4)`` outside their lane bands (as float32, the
        precision the verification reads them in: :func:`shield.values.lane.out_of_band`)."""
        return out_of_band(np.asarray(hvs, np.float32).reshape(-1, 4), DEFAULT_BAND, np)

    @classmethod
    def _arrays(cls, ego: Any, hvs: Any, posts: Any, sequences: Any, divider: Any, outside: Any
                ) -> tuple[jax.Array, ...]:
        hvs = np.asarray(hvs, np.float32).reshape(-1, 4)
        outside = cls.out_of_model(hvs) if outside is None else np.asarray(outside, bool).reshape(len(hvs))
        return (jnp.asarray(np.asarray(ego, np.float32)), jnp.asarray(sequences, jnp.float32), jnp.asarray(hvs),
                jnp.asarray(np.asarray(posts, np.float32).reshape(-1, 2)), _walls(divider), jnp.asarray(outside))

    def certified(self, egos: Any, hvs: Any, posts: Any, divider: Any = None,
                  library: BackupLibrary | None = None, for_ever: bool = True) -> np.ndarray:
        """``(B,)``: whether some manoeuvre of ``library`` (default: the shield's) is verified
        from each of ``egos (B, 4)`` among ``hvs (B, H, 4)``, ``posts (P, 2)`` and the
        ``divider``'s walls. ``for_ever`` (the certificate's set): every HV must also be in its
        band, since the stop and run tails beyond the horizon hold only against in-band HVs;
        ``False`` asks what :meth:`accepts` asks of one control, a manoeuvre verified against
        every HV, those out of their bands by their fans over its horizon."""
        library = self.library if library is None else library
        hvs = np.asarray(hvs, np.float32).reshape(len(egos), -1, 4)
        slack = certified_slack(jnp.asarray(np.asarray(egos, np.float32).reshape(-1, 4)),
                                jnp.asarray(library.controls), jnp.asarray(hvs),
                                jnp.asarray(np.asarray(posts, np.float32).reshape(-1, 2)), self.margin, self.substeps,
                                _walls(divider))
        verified = np.asarray(slack) >= 0
        return verified & ~out_of_band(hvs, DEFAULT_BAND, np).any(axis=-1) if for_ever else verified

    def accepts(self, ego: Any, hvs: Any, posts: Any, control: Any, hint: int | None = None,
                divider: Any = None) -> tuple[int | None, float]:
        """Whether ``control`` (one ``(2,)``, or ``(m, 2)`` held one after another) from ``ego``
        has a verified library manoeuvre after it, against every in-lane motion of the HVs in
        their bands from now (and every motion of those out of them over the horizon):
        ``(index, slack)`` of manoeuvre ``hint`` if it is verified (the usual case, one
        check), else of the first verified in library order; ``(None, best slack)`` if none is.
        The manoeuvre's last hold is dropped, so a single control is checked over the library's
        own length (the shield's step)."""
        found, slack, _ = self._first_verified(ego, hvs, posts, control, hint, divider, self.out_of_model(hvs))
        return found, slack

    def _first_verified(self, ego: Any, hvs: Any, posts: Any, control: Any, hint: int | None, divider: Any,
                        outside: np.ndarray) -> tuple[int | None, float, np.ndarray | None]:
        """:meth:`accepts` with the HVs ``outside (H,)`` their bands, plus the verified sequence
        ``(m + K − 1, 2)`` (the controls, then the manoeuvre less its last hold), ``None`` when
        none is."""
        controls = np.asarray(control, np.float32)
        if controls.shape[-1:] != (2,) or controls.ndim > 2:
            raise ValueError(f"control must have shape (2,) or (m, 2) of [w, a], got {controls.shape}")
        controls = controls.reshape(-1, 2)
        library = self.library.controls
        if hint is not None:  # most steps: the manoeuvre that worked last time still does
            after = np.concatenate([controls[None], library[hint, None, :-1]], axis=1)
            slack = float(self.slack(ego, hvs, posts, after, divider, outside)[0])
            if slack >= 0:
                return hint, slack, after[0]
        after = np.concatenate([np.broadcast_to(controls, (len(library),) + controls.shape), library[:, :-1]], axis=1)
        slack = self.slack(ego, hvs, posts, after, divider, outside)
        if slack.max() >= 0:
            first = int(np.argmax(slack >= 0))
            return first, float(slack[first]), after[first]
        return None, float(slack.max()), None

    def fallback_manoeuvre(self, ego: Any, verified: np.ndarray, ends: np.ndarray) -> int:
        """The library index that replaces a refused proposal among the ``verified (M,)`` ones
        (at least one): the braking one that comes to rest nearest to ``ego``, else the running
        one that ends nearest; ``ends (M, 4)``: where each library manoeuvre leaves the EV from
        ``ego`` (:meth:`slack_and_ends`)."""
        verified = np.asarray(verified, dtype=bool)
        if not verified.any():
            raise ValueError("no verified manoeuvre to choose from")
        stopping = verified & self.library.stops
        candidates = np.flatnonzero(stopping if stopping.any() else verified)
        ends = np.asarray(ends)[candidates]
        return int(candidates[np.argmin(np.hypot(ends[:, 0] - ego[0], ends[:, 1] - ego[1]))])

    @property
    def last_manoeuvre(self) -> int | None:
        """The library index of the manoeuvre behind the last executed control (``None`` after
        :meth:`reset` or a step without one)."""
        return self._last

    def __call__(self, ego: Any, hvs: Any, posts: Any, u_nom: Any, divider: Any = None) -> ShieldResult:
        nominal = np.asarray(u_nom, dtype=float).reshape(2)
        proposed = np.clip(nominal.astype(np.float32), EV_CONTROL_BOX.low, EV_CONTROL_BOX.high).astype(np.float32)
        library = self.library.controls
        outside = self.out_of_model(hvs)
        flagged = tuple(int(i) for i in np.flatnonzero(outside))
        found, slack, after = self._first_verified(ego, hvs, posts, proposed, self._last, divider, outside)
        if found is not None:
            return self._follow(nominal, after, "proposed", slack, found, flagged)
        slack, ends = self.slack_and_ends(ego, hvs, posts, library, divider, outside)
        if slack.max() >= 0:
            chosen = self.fallback_manoeuvre(ego, slack >= 0, ends)
            return self._follow(nominal, library[chosen], "backup", float(slack[chosen]), chosen, flagged)
        if self._plan is not None:
            plan_slack = float(self.slack(ego, hvs, posts, self._plan[None], divider, outside)[0])
            # Only an HV that left its band (the model), or one out of it whose disc covers the
            # manoeuvre, can have broken the stored manoeuvre: it still clears the posts, and
            # the proposal may not.
            holds = plan_slack >= 0
            result = self._follow(nominal, self._plan, "plan" if holds else "unverified", plan_slack, None, flagged)
            return result if holds else replace(result, certified=False)
        self._last = None
        control = proposed.astype(float)
        return ShieldResult(control, nominal, intervened(control, nominal), False, float(slack.max()), "unverified",
                            out_of_model=flagged)

    def _follow(self, nominal: np.ndarray, sequence: np.ndarray, source: str, slack: float,
                manoeuvre: int | None, out_of_model: tuple[int, ...]) -> ShieldResult:
        """Execute the first control of ``sequence`` and store the rest, continued as
        :func:`verify` continues it (straight on, braking or at full throttle as it ended);
        ``manoeuvre``: the library index behind it, tried first at the next step. Certified
        only with every HV in its band (``out_of_model`` empty)."""
        box = EV_CONTROL_BOX
        tail = np.array([0.0, box.a_max if sequence[-1, 1] > 0 else box.a_min], dtype=np.float32)
        self._plan = np.concatenate([sequence[1:], tail[None]], axis=0)
        self._last = manoeuvre
        control = np.asarray(sequence[0], dtype=float)
        return ShieldResult(control, nominal, intervened(control, nominal), not out_of_model, slack, source,
                            out_of_model=out_of_model)


def _walls(divider: Any) -> jax.Array:
    """The divider's walls ``(W, 2, 2)`` as float32 (none for ``None``)."""
    return jnp.asarray(np.zeros((0, 2, 2)) if divider is None else np.asarray(divider, np.float32).reshape(-1, 2, 2),
                       jnp.float32)
