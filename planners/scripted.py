"""A scripted feedback U-turn controller: a rule-based reference for ``dualshield run --planner scripted``.

It is not safe and not meant to be: it waits for a gap with a time-to-arrival rule, then
turns left on an arc of radius ``TURN_RADIUS`` and tracks the target lane with a heading
feedback. It implements :class:`planners.base.Planner` so it drops into the episode runner.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, GOAL_STATE, SPEED_MAX, SPEED_MIN
from highway_uturn.kinematics import clip_control, unicycle_step, wrap_angle
from planners.base import PlanRecord

TURN_RADIUS = 0.7  # m: the U-turn radius spec §2 assumes (crosses y = 0 near x = 1.3)
# rad/s at cruise speed: a slow turn tightens to cruise / TURN_RATE (a third of the EV's yaw-rate
# bound left for the feedback), so an EV stopped down to x = 1.1 can still clear the opening's west post.
TURN_RATE = 0.7
CRUISE_SPEED = GOAL_STATE[3]  # m/s
LATERAL_GAIN = 1.0  # 1/m: heading reference −atan(gain · lateral error)
HEADING_GAIN = 2.0  # 1/s
SPEED_GAIN = 2.0  # 1/s
GAP_TIME = 5.0  # s: wait while an HV would reach the crossing point within this time
CROSSING_X = 1.3  # m: where the arc crosses the centre line
PREVIEW_STEPS = 30  # length of the nominal rollout drawn in videos


class UTurnFeedbackController:
    """Gap-waiting left U-turn with lane-keeping feedback (see the module docstring)."""

    name = "scripted"

    def __init__(self, preview_steps: int = PREVIEW_STEPS, cruise_speed: float = CRUISE_SPEED) -> None:
        if preview_steps < 1:
            raise ValueError(f"preview_steps must be >= 1, got {preview_steps}")
        if not SPEED_MIN < cruise_speed <= SPEED_MAX:
            raise ValueError(f"cruise_speed must be in ({SPEED_MIN}, {SPEED_MAX}] m/s, got {cruise_speed}")
        self.preview_steps = preview_steps
        self.cruise_speed = float(cruise_speed)
        self._turning = False

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        self._turning = False

    def control(self, ev: np.ndarray, hvs: np.ndarray) -> np.ndarray:
        """``[w, a]`` for EV state ``ev`` (4,) and HV states ``hvs`` (M, 4)."""
        if not self._turning:
            self._turning = not self._must_wait(hvs)
        return self.track(ev) if self._turning else self.brake(ev)

    @staticmethod
    def brake(ev: np.ndarray) -> np.ndarray:
        """Brake to a stop on the spot, heading unchanged (``[w, a]``): how it waits."""
        return brake_control(np.asarray(ev, dtype=float))

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        started = time.perf_counter()
        ev, hvs = np.asarray(observation["ego"], dtype=float), np.asarray(observation["hvs"], dtype=float)
        action = self.control(ev, hvs)
        after = unicycle_step(ev, action)
        preview_controls, preview_states = self.track_rollout(after, self.preview_steps - 1)  # the tracking law alone
        record = PlanRecord(
            nominal_controls=np.vstack([action[None], preview_controls]),
            nominal_states=np.vstack([ev[None], preview_states]),
            candidate_states=np.zeros((0, self.preview_steps + 1, 4)),
            executed_control=action.copy(),
            timings={"total": time.perf_counter() - started},
            info={"turning": self._turning},
        )
        return action, record

    @staticmethod
    def _must_wait(hvs: np.ndarray) -> bool:
        for px, _, _, v in hvs:
            distance = CROSSING_X - px
            if -1.0 < distance and distance < GAP_TIME * max(v, 1e-6):
                return True
        return False

    def track_rollout(self, state: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The tracking law rolled out from ``state`` (4,) for ``steps``: controls ``(steps, 2)``
        and states ``(steps + 1, 4)``, ``state`` first."""
        return law_rollout(self.track, state, steps)

    def track(self, ev: np.ndarray) -> np.ndarray:
        """The turn and lane-tracking law ``[w, a]`` at EV state ``ev`` (4,), toward the
        target lane at :attr:`cruise_speed`."""
        return track_control(np.asarray(ev, dtype=float), self.cruise_speed)


def brake_control(ev: Any, xp: Any = np) -> Any:
    """:meth:`UTurnFeedbackController.brake` at EV states ``ev (..., 4)``: controls ``(..., 2)``;
    ``xp`` the array namespace (``numpy`` or ``jax.numpy``)."""
    return clip_control(xp.stack([xp.zeros_like(ev[..., 3]), -SPEED_GAIN * ev[..., 3]], axis=-1), EV_CONTROL_BOX, xp)


def track_control(ev: Any, cruise_speed: Any, xp: Any = np) -> Any:
    """:meth:`UTurnFeedbackController.track` at EV states ``ev (..., 4)`` toward cruise speeds
    ``cruise_speed`` (m/s, broadcast against ``ev[..., 0]``): controls ``(..., 2)``; ``xp`` the
    array namespace. The turn's radius is :data:`TURN_RADIUS`, tighter for a cruise speed below
    ``TURN_RATE · TURN_RADIUS`` (:func:`turn_radius`)."""
    py, theta, v = ev[..., 1], ev[..., 2], ev[..., 3]
    reference = -xp.arctan(LATERAL_GAIN * (py - GOAL_STATE[1]))
    error = wrap_angle(reference - theta, xp)  # facing west it is > 0: turn left
    max_rate = xp.maximum(v, 0.05) / turn_radius(xp.asarray(cruise_speed, dtype=ev.dtype), xp)
    w = xp.clip(HEADING_GAIN * error, -max_rate, max_rate)
    a = SPEED_GAIN * (xp.asarray(cruise_speed, dtype=ev.dtype) - v)
    return clip_control(xp.stack(xp.broadcast_arrays(w, a), axis=-1), EV_CONTROL_BOX, xp)


def turn_radius(cruise_speed: Any, xp: Any = np) -> Any:
    """The U-turn's radius (m) at ``cruise_speed`` (m/s): :data:`TURN_RADIUS`, or the radius of
    :data:`TURN_RATE` at that speed where that is tighter."""
    return xp.minimum(TURN_RADIUS, cruise_speed / TURN_RATE)


def law_rollout(law: Callable[[Any], Any], state: Any, steps: int, xp: Any = np) -> tuple[Any, Any]:
    """A feedback law ``states (..., 4) -> controls (..., 2)`` rolled out in the simulator's
    step from ``state (..., 4)`` for ``steps``: controls ``(..., steps, 2)`` and states
    ``(..., steps + 1, 4)``, ``state`` first; ``xp`` the array namespace (in ``jax.numpy`` a
    ``lax.scan``, which compiles the step once; an unrolled loop would compile it ``steps`` times)."""
    start = _floats(state, xp)
    if xp is np:
        states, controls = [start], []
        for _ in range(steps):
            controls.append(law(states[-1]))
            states.append(unicycle_step(states[-1], controls[-1]))
        controls = np.stack(controls, axis=-2) if steps else np.zeros(start.shape[:-1] + (0, 2))
        return controls, np.stack(states, axis=-2)
    import jax

    def step(current: Any, _: Any) -> tuple[Any, tuple[Any, Any]]:
        control = law(current)
        after = unicycle_step(current, control, xp=xp)
        return after, (control, after)

    _, (controls, after) = jax.lax.scan(step, start, None, length=steps)  # (steps, ..., 2 | 4)
    controls, after = xp.moveaxis(controls, 0, -2), xp.moveaxis(after, 0, -2)
    return controls, xp.concatenate([start[..., None, :], after], axis=-2)


def uturn_proposals(state: Any, steps: int, cruise_speeds: Sequence[float], xp: Any = np) -> Any:
    """Control sequences ``(1 + S, steps, 2)`` from ``state`` (4,): braking to a stop where it
    is (how the scripted controller waits), then the U-turn started now at each of the ``S``
    cruise speeds (m/s). The two manoeuvres a planner behind a certificate chooses between at
    every step: wait for the gap, or take it. ``xp`` the array namespace: a planner jits it in
    ``jax.numpy`` (:func:`jitted_uturn_proposals`), since it runs at every control step."""
    speeds = np.asarray(cruise_speeds, dtype=float).reshape(-1)

    def wait_then_turns(states: Any) -> Any:  # row 0 waits, row i turns at speeds[i - 1]
        return xp.concatenate([brake_control(states[:1], xp), track_control(states[1:], speeds, xp)])

    # One batched rollout for all of them.
    start = xp.broadcast_to(_floats(state, xp).reshape(1, 4), (1 + len(speeds), 4))
    return law_rollout(wait_then_turns, start, steps, xp)[0]


def _floats(array: Any, xp: Any) -> Any:
    """``array`` as floats of ``xp``: float64 in numpy, JAX's default float (float32) in JAX."""
    return np.asarray(array, dtype=float) if xp is np else xp.asarray(array, dtype=xp.result_type(float))


def jitted_uturn_proposals(steps: int, cruise_speeds: Sequence[float]) -> Callable[[Any], Any]:
    """:func:`uturn_proposals` for ``steps`` and ``cruise_speeds``, compiled in ``jax.numpy``
    (JAX's default float, float32): ``state (4,) -> controls (1 + S, steps, 2)``."""
    import jax
    import jax.numpy as jnp

    speeds = tuple(float(c) for c in cruise_speeds)
    return jax.jit(lambda state: uturn_proposals(state, steps, speeds, jnp))
