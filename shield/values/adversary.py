"""The worst-case HV: the disturbance the HJ game allows that hurts the EV most.

``WorstCaseHVPolicy`` plays ``d* = argmin_{d ∈ D} ∇V(x) · G_B d`` at the current game state
``x`` of the HV against the EV (spec §2, "ours, beyond the paper"), bang-bang on the sign of
``∇V · G_B`` per component (:func:`shield.values.control.box_maximiser` of its negative), the box's
centre where the value does not depend on that component (e.g. beyond the grid, where
``∇V = 0``). What it steers with depends on the value function's game (:mod:`shield.values.games`):

- the paper's relative game (``"hv"``): ``d = [w_h, a_h]``, an HV that swerves anywhere its
  box allows (``name = "worst_case"``);
- the lane game (``"lane"``): ``d = [c, a_h]``; the HV plays ``a_h*`` and keeps its lane with
  the simulator's lane keeping (``name = "worst_case_lane"``).

The callable matches the environment's caller-supplied HV policy:
``policy(hv_state (4,), ev_state (4,)) -> (w_h, a_h)`` (rad/s, m/s²) with states
``[px, py, θ, v]`` (m, m, rad, m/s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import HV_CONTROL_BOX, LOWER_LANE_Y, UPPER_LANE_Y, ControlBox
from highway_uturn.kinematics import lane_keeping_yaw_rate
from shield.values.control import box_maximiser
from shield.values.games import hv_game
from shield.validation import check_array


def worst_case_disturbance(vf: Any, hv_state: jax.Array, ev_state: jax.Array,
                           box: ControlBox = HV_CONTROL_BOX) -> jax.Array:
    """``argmin_{d ∈ D} ∇V · G_B d`` for states ``(..., 4)``; returns ``(..., 2)``.

    ``D`` is the disturbance box of ``vf``'s game for HV control bounds ``box``. Pure JAX,
    batched over leading axes; ``vf`` is a value function with ``value_and_grad``.
    """
    game = hv_game(vf)
    d_box = game.disturbance_box(box)
    x = game.state(ev_state, hv_state)
    _, grad = vf.value_and_grad(x)
    g = jnp.sum(grad[..., :, None] * game.disturbance_jacobian(x), axis=-2)  # L_GB V, (..., 2)
    centre = (jnp.asarray(d_box.low, g.dtype) + jnp.asarray(d_box.high, g.dtype)) / 2
    return box_maximiser(-g, d_box.low, d_box.high, keep=centre, tol=0.0, xp=jnp)


def _in_lane_yaw_rate(hv: np.ndarray) -> float:
    """The simulator's lane keeping for an HV in the lower (eastbound) or upper lane."""
    if hv[1] < 0:
        return lane_keeping_yaw_rate(hv[1] - LOWER_LANE_Y, hv[2])
    return lane_keeping_yaw_rate(UPPER_LANE_Y - hv[1], hv[2] - np.pi)


@dataclass(frozen=True)
class WorstCaseHVPolicy:
    """HV policy playing the HJ game's optimal disturbance against the EV.

    Attributes:
        vf: the EV–HV value function (JAX pytree with ``value_and_grad``; its game decides how
            the HV steers, see the module docstring).
        box: the HV's control bounds (default: the scenario's).
        name: reported by the environment as the HV's mode (default: by the game).
    """

    vf: Any
    box: ControlBox = HV_CONTROL_BOX
    name: str = ""
    _step: Callable[..., jax.Array] = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not callable(getattr(self.vf, "value_and_grad", None)):
            raise ValueError("vf must have a value_and_grad(x) method")
        if not self.name:
            object.__setattr__(self, "name", "worst_case_lane" if hv_game(self.vf).name == "lane" else "worst_case")
        if self._step is None:
            box = self.box
            step = jax.jit(lambda vf, hv, ev: worst_case_disturbance(vf, hv, ev, box))
            object.__setattr__(self, "_step", step)

    def __call__(self, hv_state: Any, ev_state: Any) -> tuple[float, float]:
        """``(w_h, a_h)`` for the HV at ``hv_state (4,)`` facing the EV at ``ev_state (4,)``."""
        hv = check_array("hv_state", hv_state, (4,))
        ev = check_array("ev_state", ev_state, (4,))
        d = np.asarray(self._step(self.vf, hv, ev), dtype=float)
        if not np.all(np.isfinite(d)):  # a broken value function must not stop the episode
            d = np.zeros(2)
        if hv_game(self.vf).name == "lane":
            return (_in_lane_yaw_rate(hv), float(d[1]))
        return (float(d[0]), float(d[1]))
