"""The HJ games against an HV, by name: where each one's coordinates and dynamics come from.

A value function knows which game it solves (``ValueFunction.game``); everything that turns
world states into game states or needs the game's Hamiltonian terms asks here, so that each
transform is written once:

- ``"hv"``: the paper's relative game over a horizon (:mod:`shield.relative`), the HV
  steering anywhere its box allows; disturbance ``[w_h, a_h]``.
- ``"lane"``: the lane-aware game solved to convergence (:mod:`shield.lane`), the HV inside
  its lane; disturbance ``[c, a_h]`` (its speed's share along the lane, its acceleration).

Both have the EV's control ``[w, a]``, a periodic heading on axis 2 and the speeds ``v, v_h``
on axes 3 and 4, so a 4D section at a fixed HV speed (``ValueFunction.section``) works alike.
The post game (:func:`shield.relative.post_relative_state`) has no disturbance and one form.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

from jax import Array

from highway_uturn.constants import HV_CONTROL_BOX, ControlBox
from shield import lane, relative


class HVGame(NamedTuple):
    """One EV–HV game's terms (all pure JAX, elementwise over leading axes).

    Attributes:
        name: the game's name (``"hv"`` or ``"lane"``).
        state: ``(ego (..., 4), other (..., 4)) -> x (..., 5)``, world to game coordinates.
        drift, control_jacobian, disturbance_jacobian: ``f0 (..., 5)``, ``G_A (..., 5, 2)``,
            ``G_B (..., 5, 2)`` at game states.
        disturbance_box: ``hv_box -> box of d`` for the HV's control bounds.
        value_margin: the shield's default ``δ`` for this game (units of V): the paper game's 0,
            the lane game's as measured on the ``default`` grid by closed-loop sampling behind
            the sampled-data shield (``benchmarks/discrete_lane/check_sampled.py``,
            docs/value_functions.md).
    """

    name: str
    state: Callable[[Array, Array], Array]
    drift: Callable[[Array], Array]
    control_jacobian: Callable[[Array], Array]
    disturbance_jacobian: Callable[[Array], Array]
    disturbance_box: Callable[[ControlBox], ControlBox]
    value_margin: float


# m; the default (discrete, one-hold) lane certificate behind the sampled-data shield, checked by
# closed-loop sampling on the default grid (docs/value_functions.md, "The margin")
LANE_VALUE_MARGIN = 0.2

HV_GAMES: dict[str, HVGame] = {
    "hv": HVGame("hv", relative.relative_state, relative.hv_drift, relative.hv_control_jacobian,
                 relative.hv_disturbance_jacobian, lambda hv_box: hv_box, 0.0),
    "lane": HVGame("lane", lane.lane_state, lane.lane_drift, lane.lane_control_jacobian,
                   lane.lane_disturbance_jacobian, lane.DEFAULT_BAND.disturbance_box, LANE_VALUE_MARGIN),
}


def hv_game(vf: Any) -> HVGame:
    """The game a value function ``vf`` solves (``vf.game``; ``"hv"`` for objects without one,
    e.g. analytic stand-ins in tests)."""
    name = getattr(vf, "game", "hv")
    if name not in HV_GAMES:
        raise ValueError(f"value function of game {name!r} is not an EV–HV game; known: {sorted(HV_GAMES)}")
    return HV_GAMES[name]


def disturbance_box(vf: Any, hv_box: ControlBox = HV_CONTROL_BOX) -> ControlBox:
    """The box of the disturbance of ``vf``'s game for HV control bounds ``hv_box``."""
    return hv_game(vf).disturbance_box(hv_box)
