"""hj-reachability dynamics of the EV–HV (5D) and EV–post (3D) games.

Both wrap the game definition of :mod:`shield.relative` (``f0``, ``G_A``, ``G_B``), so the
solver, the shield and the tests share one definition. Avoidance with ``V ≥ 0`` safe: the EV
(control) maximises, the HV (disturbance) minimises. The post game has no disturbance; hj
needs a disturbance space, so it gets a one-dimensional box ``{0}``.

Instances compare and hash by their control boxes, so hj's jit cache (which takes the
dynamics as a static argument) is reused across equal instances.
"""

from __future__ import annotations

import hj_reachability as hj
import jax.numpy as jnp
from jax import Array

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from shield import relative


def _box(box: ControlBox) -> "hj.sets.Box":
    return hj.sets.Box(jnp.array(box.low, dtype=jnp.float32), jnp.array(box.high, dtype=jnp.float32))


class HvGameDynamics(hj.ControlAndDisturbanceAffineDynamics):
    """``ẋ_r = f0(x_r) + G_A(x_r) u + G_B u_h`` on ``x_r = [px_r, py_r, φ_r, v, v_h]``."""

    def __init__(self, ev_box: ControlBox = EV_CONTROL_BOX, hv_box: ControlBox = HV_CONTROL_BOX) -> None:
        self.ev_box = ControlBox(*map(float, ev_box))
        self.hv_box = ControlBox(*map(float, hv_box))
        super().__init__("max", "min", _box(self.ev_box), _box(self.hv_box))

    def open_loop_dynamics(self, state: Array, time: Array) -> Array:
        return relative.hv_drift(state)

    def control_jacobian(self, state: Array, time: Array) -> Array:
        return relative.hv_control_jacobian(state)

    def disturbance_jacobian(self, state: Array, time: Array) -> Array:
        return relative.hv_disturbance_jacobian(state)

    def _key(self) -> tuple:
        return (type(self).__name__, tuple(self.ev_box), tuple(self.hv_box))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, HvGameDynamics) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


class PostGameDynamics(hj.ControlAndDisturbanceAffineDynamics):
    """``ẋ_p = f0(x_p) + G_A(x_p) u`` on ``x_p = [px_r, py_r, v]``; no disturbance."""

    def __init__(self, ev_box: ControlBox = EV_CONTROL_BOX) -> None:
        self.ev_box = ControlBox(*map(float, ev_box))
        zero = hj.sets.Box(jnp.zeros(1, dtype=jnp.float32), jnp.zeros(1, dtype=jnp.float32))
        super().__init__("max", "min", _box(self.ev_box), zero)

    def open_loop_dynamics(self, state: Array, time: Array) -> Array:
        return relative.post_drift(state)

    def control_jacobian(self, state: Array, time: Array) -> Array:
        return relative.post_control_jacobian(state)

    def disturbance_jacobian(self, state: Array, time: Array) -> Array:
        return jnp.zeros(state.shape[:-1] + (relative.POST_STATE_DIM, 1), dtype=state.dtype)

    def _key(self) -> tuple:
        return (type(self).__name__, tuple(self.ev_box))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PostGameDynamics) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())
