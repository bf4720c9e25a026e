"""The task's success criterion (paper §IV-C, spec §6), shared by the environment and the metrics.

The EV succeeds when it enters the target lane-keeping state and stays in it for
``SUCCESS_HOLD_STEPS`` consecutive steps, without a collision and without having left the road
(a corner of its rectangle beyond ``[Y_MIN, Y_MAX]``); the completion time is the onset of that
period.
"""

from __future__ import annotations

import numpy as np

from highway_uturn.constants import (
    DT,
    GOAL_STATE,
    SUCCESS_HEADING_TOL,
    SUCCESS_HOLD_STEPS,
    SUCCESS_LATERAL_TOL,
    SUCCESS_MIN_SPEED,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
    Y_MAX,
    Y_MIN,
)
from highway_uturn.kinematics import wrap_angle


def in_target_state(state: np.ndarray) -> np.ndarray:
    """Whether EV states ``(..., 4)`` are in the target lane-keeping state (bool ``(...)``).

    ``|py − py_g| ≤ 0.2 m``, ``|wrap(θ − θ_g)| ≤ π/3`` and ``|v| ≥ 0.2 m/s``.
    """
    state = np.asarray(state, dtype=float)
    lateral_ok = np.abs(state[..., 1] - GOAL_STATE[1]) <= SUCCESS_LATERAL_TOL
    heading_ok = np.abs(wrap_angle(state[..., 2] - GOAL_STATE[2])) <= SUCCESS_HEADING_TOL
    speed_ok = np.abs(state[..., 3]) >= SUCCESS_MIN_SPEED
    return lateral_ok & heading_ok & speed_ok


def success_onset(in_target: np.ndarray, hold_steps: int = SUCCESS_HOLD_STEPS) -> int | None:
    """Index of the first step that starts ``hold_steps`` consecutive ``True`` flags, else ``None``.

    ``in_target[k]`` is the flag of the state at time ``k * DT``: index 0 is the initial
    state, index ``k`` the state after ``k`` steps, so the completion time is ``onset * DT``.
    """
    flags = np.asarray(in_target, dtype=bool).ravel()
    if hold_steps < 1:
        raise ValueError(f"hold_steps must be >= 1, got {hold_steps}")
    run = 0
    for index, flag in enumerate(flags):
        run = run + 1 if flag else 0
        if run == hold_steps:
            return index - hold_steps + 1
    return None


def completion_time(onset: int | None, dt: float = DT) -> float:
    """Completion time (s) of a success onset index, NaN when there is none."""
    return float("nan") if onset is None else onset * dt


def off_road(state: np.ndarray) -> np.ndarray:
    """Whether a corner of the EV's rectangle at states ``(..., 4)`` is outside ``[Y_MIN, Y_MAX]``
    (bool ``(...)``)."""
    state = np.asarray(state, dtype=float)
    reach = VEHICLE_LENGTH / 2 * np.abs(np.sin(state[..., 2])) + VEHICLE_WIDTH / 2 * np.abs(np.cos(state[..., 2]))
    return (state[..., 1] + reach > Y_MAX) | (state[..., 1] - reach < Y_MIN)
