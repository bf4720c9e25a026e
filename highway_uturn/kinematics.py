"""Exact discrete-time unicycle kinematics shared by the simulator and the planners.

The control ``[w, a]`` is held constant over one period ``dt`` (zero-order hold) and the
unicycle ODE ``px' = v cos θ, py' = v sin θ, θ' = w, v' = a`` is integrated in closed form.
Speed bounds are hard: the acceleration is reduced, for the whole period, to the value that
brings ``v`` exactly onto the bound at the end of the period, so ``v`` stays inside
``[SPEED_MIN, SPEED_MAX]`` at every instant and the path is still an exact solution.

Every function takes an array namespace ``xp`` (``numpy`` or ``jax.numpy``), so the
environment and the JAX planners run the very same arithmetic; the functions are
elementwise over leading batch axes (states ``(..., 4)``, controls ``(..., 2)``) and free of
Python branches, so they can be ``jit``-ed and ``vmap``-ed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from highway_uturn.constants import (
    DT,
    EV_CONTROL_BOX,
    HV_LANE_GAIN_HEADING,
    HV_LANE_GAIN_LATERAL,
    SPEED_MAX,
    SPEED_MIN,
    ControlBox,
)

# Below this |w| (rad/s) a Taylor expansion replaces the closed form, which divides by w and
# w²: in float32 (the planners' rollouts) its rounding error a·eps/w² is ~6e-4 m per step at
# w = 0.01 rad/s and ~6e-6 m at 0.1; the expansion's truncation error O(|w|³ dt⁴ (v + a dt))
# is < 1e-7 m up to 0.1 rad/s (v ≤ 4 m/s, dt = 0.1 s).
SMALL_YAW_RATE = 0.1


def wrap_angle(angle: Any, xp: Any = np) -> Any:
    """Wrap angles (rad) to [-π, π)."""
    return (angle + xp.pi) % (2 * xp.pi) - xp.pi


def clip_control(control: Any, box: ControlBox = EV_CONTROL_BOX, xp: Any = np) -> Any:
    """Clip controls ``(..., 2)`` = ``[w, a]`` to ``box``."""
    return xp.clip(control, xp.asarray(box.low), xp.asarray(box.high))


def effective_acceleration(speed: Any, accel: Any, dt: float = DT, xp: Any = np) -> Any:
    """Acceleration (m/s²) that keeps the speed in ``[SPEED_MIN, SPEED_MAX]`` over ``dt``."""
    return xp.clip(accel, (SPEED_MIN - speed) / dt, (SPEED_MAX - speed) / dt)


def speed_after(speed: Any, accel: Any, t: Any, xp: Any = np) -> Any:
    """Speed (m/s) after ``t`` at ``accel`` that already respects the bounds (see
    :func:`effective_acceleration`); the clip only removes rounding (``v − v/dt·dt = −7e-18``)."""
    return xp.clip(speed + accel * t, SPEED_MIN, SPEED_MAX)


def flow_displacement(theta: Any, v: Any, w: Any, a: Any, t: Any, v1: Any, xp: Any = np) -> tuple[Any, Any]:
    """Displacement ``(dx, dy)`` (m) over ``t`` (s) from heading ``theta`` and speed ``v`` at
    constant yaw rate ``w`` and acceleration ``a``, ending at speed ``v1 = v + a t``: the closed
    form, or its Taylor expansion below :data:`SMALL_YAW_RATE`. ``xp`` needs ``abs``, ``where``,
    ``cos`` and ``sin`` (numpy, jax.numpy, or the NMPC's CasADi namespace)."""
    small = xp.abs(w) < SMALL_YAW_RATE
    w_safe = xp.where(small, 1.0, w)  # keeps the unused branch (and its gradients) finite
    theta1 = theta + w * t
    c0, s0, c1, s1 = xp.cos(theta), xp.sin(theta), xp.cos(theta1), xp.sin(theta1)
    dx_exact = (v1 * s1 - v * s0) / w_safe + a * (c1 - c0) / w_safe**2
    dy_exact = (-v1 * c1 + v * c0) / w_safe + a * (s1 - s0) / w_safe**2
    # Taylor expansion of the same integrals to second order in w.
    m0 = v * t + a * t**2 / 2
    m1 = v * t**2 / 2 + a * t**3 / 3
    m2 = v * t**3 / 6 + a * t**4 / 8
    dx_series = c0 * m0 - w * s0 * m1 - w**2 * c0 * m2
    dy_series = s0 * m0 + w * c0 * m1 - w**2 * s0 * m2
    return xp.where(small, dx_series, dx_exact), xp.where(small, dy_series, dy_exact)


def unicycle_flow(state: Any, yaw_rate: Any, accel: Any, t: Any, xp: Any = np) -> Any:
    """State ``(..., 4)`` after time ``t`` (s) at constant yaw rate and acceleration.

    ``accel`` must already respect the speed bounds over ``t`` (see
    :func:`effective_acceleration`); the heading of the result is wrapped to [-π, π).
    """
    px, py, theta, v = (state[..., i] for i in range(4))
    theta1 = theta + yaw_rate * t
    v1 = speed_after(v, accel, t, xp)
    dx, dy = flow_displacement(theta, v, yaw_rate, accel, t, v1, xp)
    return xp.stack([px + dx, py + dy, wrap_angle(theta1, xp), v1], axis=-1)


def unicycle_step(
    state: Any, control: Any, dt: float = DT, box: ControlBox = EV_CONTROL_BOX, xp: Any = np
) -> Any:
    """One control period: clip ``control`` to ``box``, enforce the speed bounds, integrate.

    Args:
        state: ``(..., 4)`` ``[px, py, θ, v]`` in m, m, rad, m/s.
        control: ``(..., 2)`` ``[w, a]`` in rad/s, m/s².
        dt: period (s).
        box: control bounds (EV by default; pass ``HV_CONTROL_BOX`` for an HV).
        xp: ``numpy`` or ``jax.numpy``.

    Returns:
        ``(..., 4)`` state after ``dt``.
    """
    return held_control_flow(state, control, dt, dt, box, xp)


def held_control_flow(
    state: Any, control: Any, t: Any, dt: float = DT, box: ControlBox = EV_CONTROL_BOX, xp: Any = np
) -> Any:
    """State ``(..., 4)`` a time ``t`` ∈ ``[0, dt]`` (s) into a control period of ``dt`` that
    holds ``control`` (clipped to ``box``), with the speed bounds enforced over the whole period
    as :func:`unicycle_step` does (``t = dt`` is that step)."""
    control = clip_control(control, box, xp)
    accel = effective_acceleration(state[..., 3], control[..., 1], dt, xp)
    return unicycle_flow(state, control[..., 0], accel, t, xp)


def constant_velocity(states: Any, times: Any, xp: Any = np) -> Any:
    """States ``(T, M, 4)`` of vehicles ``states (M, 4)`` after ``times (T,)`` (s) of driving
    straight at constant speed: the unicycle with zero controls, and the planners' HV
    prediction. Heading and speed are held; positions move ``t · v`` along the heading (m)."""
    states = xp.asarray(states)
    t = xp.asarray(times, dtype=states.dtype)[:, None]
    heading = xp.stack([xp.cos(states[:, 2]), xp.sin(states[:, 2])], axis=-1)  # (M, 2)
    xy = states[None, :, :2] + t[..., None] * states[None, :, 3:4] * heading[None]
    rest = xp.broadcast_to(states[None, :, 2:], (t.shape[0],) + states[:, 2:].shape)
    return xp.concatenate([xy, rest], axis=-1)


def lane_keeping_yaw_rate(lateral: float, heading_error: float) -> float:
    """The HVs' lane keeping: yaw rate (rad/s, before the HV box's clip) that steers back to the
    lane centre from ``lateral`` (m, to the left of the centre line) and ``heading_error``
    (rad, against the lane's direction): heading reference ``−atan(K_lat · lateral)``, yaw rate
    ``K_heading · (reference − heading_error)`` (wrapped). Scalars, in Python's math: the
    simulator's HVs and the shield's in-lane adversary steer by the very same numbers."""
    reference = -math.atan(HV_LANE_GAIN_LATERAL * lateral)
    return HV_LANE_GAIN_HEADING * float(wrap_angle(reference - wrap_angle(heading_error)))
