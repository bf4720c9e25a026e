"""The worst-case HV: the disturbance the HJ game allows that hurts the EV most.

``WorstCaseHVPolicy`` plays ``u_h* = argmin_{u_h ∈ U_h} ∇V(x_r) · G_B u_h`` at the current
relative state ``x_r`` of the HV seen from the EV (spec §2, "ours, beyond the paper"). Since
``G_B`` selects ``φ_r`` and ``v_h``, ``∇V · G_B = [∂V/∂φ_r, ∂V/∂v_h]`` and the minimiser is
bang-bang on its sign, per component: the lower bound where the derivative is positive, the
upper where negative, the box's centre (0 for both of the HV's symmetric bounds) where the
value does not depend on that component (e.g. beyond the grid, where ``∇V = 0``).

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

from highway_uturn.constants import HV_CONTROL_BOX, ControlBox
from shield.control import box_maximiser
from shield.relative import hv_disturbance_jacobian, relative_state
from shield.validation import check_array


def worst_case_disturbance(vf: Any, hv_state: jax.Array, ev_state: jax.Array,
                           box: ControlBox = HV_CONTROL_BOX) -> jax.Array:
    """``argmin_{u_h ∈ box} ∇V · G_B u_h`` for states ``(..., 4)``; returns ``(..., 2)``.

    Pure JAX, batched over leading axes; ``vf`` is a value function with ``value_and_grad``.
    """
    x_r = relative_state(ev_state, hv_state)
    _, grad = vf.value_and_grad(x_r)
    g = jnp.sum(grad[..., :, None] * hv_disturbance_jacobian(x_r), axis=-2)  # L_GB V, (..., 2)
    centre = (jnp.asarray(box.low, g.dtype) + jnp.asarray(box.high, g.dtype)) / 2
    return box_maximiser(-g, box.low, box.high, keep=centre, tol=0.0, xp=jnp)


@dataclass(frozen=True)
class WorstCaseHVPolicy:
    """HV policy playing the HJ game's optimal disturbance against the EV.

    Attributes:
        vf: the EV–HV value function (5D relative state, JAX pytree with ``value_and_grad``).
        box: the HV's control bounds (default: the scenario's).
        name: reported by the environment as the HV's mode.
    """

    vf: Any
    box: ControlBox = HV_CONTROL_BOX
    name: str = "worst_case"
    _step: Callable[..., jax.Array] = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not callable(getattr(self.vf, "value_and_grad", None)):
            raise ValueError("vf must have a value_and_grad(x) method")
        if self._step is None:
            box = self.box
            step = jax.jit(lambda vf, hv, ev: worst_case_disturbance(vf, hv, ev, box))
            object.__setattr__(self, "_step", step)

    def __call__(self, hv_state: Any, ev_state: Any) -> tuple[float, float]:
        """``(w_h, a_h)`` for the HV at ``hv_state (4,)`` facing the EV at ``ev_state (4,)``."""
        hv = check_array("hv_state", hv_state, (4,))
        ev = check_array("ev_state", ev_state, (4,))
        u_h = np.asarray(self._step(self.vf, hv, ev), dtype=float)
        if not np.all(np.isfinite(u_h)):  # a broken value function must not stop the episode
            return (0.0, 0.0)
        return (float(u_h[0]), float(u_h[1]))
