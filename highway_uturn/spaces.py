"""Action and observation types of ``uturn-v0`` (highway-env ``ActionType``/``ObservationType``).

- Action: ``[w, a]`` (rad/s, m/s²) in ``EV_CONTROL_BOX``; out-of-range values are clipped to
  the box, NaN/inf or a wrong shape raise ``ValueError``. With ``normalized=True`` the action
  is ``[-1, 1]²`` mapped linearly onto the box instead (for RL libraries that expect it).
- Observation: a gymnasium ``Dict`` of float64 arrays, in world coordinates:
  ``"ego"`` ``(4,)`` ``[px, py, θ, v]``, ``"hvs"`` ``(M, 4)`` the same per HV, ``"posts"``
  ``(P, 2)`` post centres. Headings are wrapped to ``[-π, π)``. Built with numpy only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv  # a highway_uturn.env.UTurnEnv
from highway_env.envs.common.action import ActionType
from highway_env.envs.common.observation import ObservationType

from highway_uturn.constants import EV_CONTROL_BOX, OBS_POSITION_BOUND, POSTS_XY, SPEED_MAX, SPEED_MIN


def validate_action(action: Any) -> np.ndarray:
    """``action`` as a float ``(2,)`` array; ``ValueError`` if it is not 2 finite numbers."""
    try:
        array = np.asarray(action, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"action must be 2 numbers [w, a], got {action!r}") from error
    if array.shape != (2,):
        raise ValueError(f"action must have shape (2,) = [w, a], got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action must be finite, got {array.tolist()}")
    return array


class UnicycleAction(ActionType):
    """Continuous ``[w, a]`` for the EV, clipped to ``EV_CONTROL_BOX``."""

    def __init__(self, env: AbstractEnv, normalized: bool = False, **kwargs: Any) -> None:
        super().__init__(env)
        self.normalized = bool(normalized)
        self.last_control = np.zeros(2)

    def space(self) -> spaces.Box:
        if self.normalized:
            return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        return spaces.Box(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high, dtype=np.float64)

    @property
    def vehicle_class(self) -> type:
        from highway_uturn.vehicles import EgoVehicle

        return EgoVehicle

    def to_control(self, action: Any) -> np.ndarray:
        """The physical control ``[w, a]`` of ``action``, clipped to the EV box."""
        array = validate_action(action)
        if self.normalized:
            array = np.clip(array, -1.0, 1.0)
            array = EV_CONTROL_BOX.low + (array + 1.0) / 2 * (EV_CONTROL_BOX.high - EV_CONTROL_BOX.low)
        return np.clip(array, EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)

    def act(self, action: Any) -> None:
        control = self.to_control(action)
        self.last_control = control
        self.controlled_vehicle.set_control(control)


class UTurnObservation(ObservationType):
    """EV, HV and post states and the divider's walls ``(W, 2, 2)`` as float64 arrays (world frame)."""

    def __init__(self, env: AbstractEnv, **kwargs: Any) -> None:
        super().__init__(env)

    def space(self) -> spaces.Dict:
        hv_count = self.env.hv_count
        bound = OBS_POSITION_BOUND
        low = np.array([-bound, -bound, -np.pi, SPEED_MIN])
        high = np.array([bound, bound, np.pi, SPEED_MAX])
        return spaces.Dict(
            {
                "ego": spaces.Box(low, high, dtype=np.float64),
                "hvs": spaces.Box(np.tile(low, (hv_count, 1)), np.tile(high, (hv_count, 1)), dtype=np.float64),
                "posts": spaces.Box(-bound, bound, shape=POSTS_XY.shape, dtype=np.float64),
                "divider": spaces.Box(-bound, bound, shape=self.env.divider.shape, dtype=np.float64),
            }
        )

    def observe(self) -> dict[str, np.ndarray]:
        env = self.env
        hvs = np.array([hv.state for hv in env.hvs]).reshape(env.hv_count, 4)
        return {"ego": env.vehicle.state, "hvs": hvs, "posts": np.array(POSTS_XY, dtype=np.float64),
                "divider": np.array(env.divider, dtype=np.float64)}
