"""hj-reachability dynamics of the EV–HV (5D), lane (5D) and EV–post (3D) games.

Each wraps its game's definition (``f0``, ``G_A``, ``G_B``: :mod:`shield.values.relative`,
:mod:`shield.values.lane`), so the solver, the shield and the tests share one definition. Avoidance with ``V ≥ 0`` safe: the EV
(control) maximises, the HV (disturbance) minimises. The post game has no disturbance; hj
needs a disturbance space, so it gets a one-dimensional box ``{0}``.

Speeds live on ``[SPEED_MIN, SPEED_MAX]`` and nobody reverses (the simulator's unicycle clips
the acceleration at the bounds): at a speed bound the acceleration that would leave it is not
available, so the optimal control and disturbance are taken over the box restricted there
(``a ≥ 0`` at ``v = SPEED_MIN``, ``a ≤ 0`` at ``v = SPEED_MAX``). Without this the solver lets a
stopped EV "brake" into negative speeds and overestimates its safety.

Instances compare and hash by their control boxes, so hj's jit cache (which takes the
dynamics as a static argument) is reused across equal instances.
"""

from __future__ import annotations

import hj_reachability as hj
import jax.numpy as jnp
from jax import Array

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, SPEED_MAX, SPEED_MIN, ControlBox
from shield.values import lane, relative


def _box(box: ControlBox) -> "hj.sets.Box":
    return hj.sets.Box(jnp.array(box.low, dtype=jnp.float32), jnp.array(box.high, dtype=jnp.float32))


def _extreme_point(lo: Array, hi: Array, direction: Array) -> Array:
    """The box corner maximising ``direction · u`` (hj's convention: ``hi`` on ties)."""
    return jnp.where(direction < 0, lo, hi)


def _speed_limited(box: "hj.sets.Box", speed: Array) -> tuple[Array, Array]:
    """Bounds of ``[w, a]`` at ``speed``: no acceleration out of ``[SPEED_MIN, SPEED_MAX]``."""
    lo, hi = box.lo, box.hi
    lo = lo.at[1].set(jnp.where(speed <= SPEED_MIN, jnp.maximum(lo[1], 0.0), lo[1]))
    hi = hi.at[1].set(jnp.where(speed >= SPEED_MAX, jnp.minimum(hi[1], 0.0), hi[1]))
    return lo, hi


class _TwoPlayerGame(hj.ControlAndDisturbanceAffineDynamics):
    """A game of the EV (control ``[w, a]``, speed on axis 3) against an HV (disturbance whose
    second component is its acceleration, speed on axis 4), both speed-limited; subclasses
    give ``f0``, ``G_A`` and ``G_B``. Instances compare and hash by ``_key()``."""

    def optimal_control_and_disturbance(self, state: Array, time: Array, grad_value: Array):
        """EV: ``argmax_u ∇V·G_A u``; HV: ``argmin_d ∇V·G_B d``, speed-limited boxes."""
        u_lo, u_hi = _speed_limited(self.control_space, state[3])
        d_lo, d_hi = _speed_limited(self.disturbance_space, state[4])
        control = _extreme_point(u_lo, u_hi, grad_value @ self.control_jacobian(state, time))
        disturbance = _extreme_point(d_lo, d_hi, -(grad_value @ self.disturbance_jacobian(state, time)))
        return control, disturbance

    def _key(self) -> tuple:
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash((type(self).__name__, self._key()))


class HvGameDynamics(_TwoPlayerGame):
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
        return (tuple(self.ev_box), tuple(self.hv_box))


class LaneGameDynamics(_TwoPlayerGame):
    """``ẋ_l = f0(x_l) + G_A u + G_B(x_l) d`` on ``x_l = [s, y, ψ, v, v_h]`` (:mod:`shield.values.lane`),
    ``d = [c, a_h]`` in ``band``'s disturbance box."""

    def __init__(self, ev_box: ControlBox = EV_CONTROL_BOX, hv_box: ControlBox = HV_CONTROL_BOX,
                 band: lane.LaneBand = lane.DEFAULT_BAND) -> None:
        self.ev_box = ControlBox(*map(float, ev_box))
        self.hv_box = ControlBox(*map(float, hv_box))
        self.band = band
        super().__init__("max", "min", _box(self.ev_box), _box(band.disturbance_box(self.hv_box)))

    def open_loop_dynamics(self, state: Array, time: Array) -> Array:
        return lane.lane_drift(state)

    def control_jacobian(self, state: Array, time: Array) -> Array:
        return lane.lane_control_jacobian(state)

    def disturbance_jacobian(self, state: Array, time: Array) -> Array:
        return lane.lane_disturbance_jacobian(state)

    def _key(self) -> tuple:
        return (tuple(self.ev_box), tuple(self.hv_box), self.band)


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

    def optimal_control_and_disturbance(self, state: Array, time: Array, grad_value: Array):
        """EV: ``argmax_u ∇V·G_A u`` over the speed-limited box; the disturbance is 0."""
        u_lo, u_hi = _speed_limited(self.control_space, state[2])
        control = _extreme_point(u_lo, u_hi, grad_value @ self.control_jacobian(state, time))
        return control, jnp.zeros(1, dtype=state.dtype)

    def _key(self) -> tuple:
        return (type(self).__name__, tuple(self.ev_box))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PostGameDynamics) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())
