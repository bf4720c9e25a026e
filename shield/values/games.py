"""The HJ games, by name: the one home of their names, the default, solvers and margins.

A *game* is what a user picks (``--game``, ``make_planner(..., game=...)``): a pair of value
functions, one against an HV and one against a post.

- ``"paper"``: the paper's relative EV–HV game over the horizon ``T_hj`` (:mod:`shield.values.relative`,
  the HV steering anywhere its box allows) and the post game over the same horizon, both
  solved by hj-reachability.
- ``"lane"`` (ours, :data:`DEFAULT_GAME`): the lane-aware EV–HV game (:mod:`shield.values.lane`, the
  HV inside its lane) and the post game, both solved to convergence; the EV–HV game by default
  in discrete time for the 10 Hz hold (:mod:`shield.values.discrete`).

Each value function knows which problem it solves (``ValueFunction.game``): ``"hv"`` (the
relative EV–HV game), ``"lane"`` (the lane-aware one) or ``"post"``; those names are the cache's
keys. Everything that turns world states into game states or needs an EV–HV game's Hamiltonian
terms asks :func:`hv_game` here, so that each transform is written once. Both EV–HV games have
the EV's control ``[w, a]``, a periodic heading on axis 2 and the speeds ``v, v_h`` on axes 3
and 4, so a 4D section at a fixed HV speed (``ValueFunction.section``) works alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

from jax import Array

from highway_uturn.constants import HV_CONTROL_BOX, ControlBox
from shield.values import lane, relative


class HVGame(NamedTuple):
    """One EV–HV game's terms (all pure JAX, elementwise over leading axes).

    Attributes:
        name: the game's name (``"hv"`` or ``"lane"``).
        state: ``(ego (..., 4), other (..., 4)) -> x (..., 5)``, world to game coordinates.
        drift, control_jacobian, disturbance_jacobian: ``f0 (..., 5)``, ``G_A (..., 5, 2)``,
            ``G_B (..., 5, 2)`` at game states.
        disturbance_box: ``hv_box -> box of d`` for the HV's control bounds.
        value_margin: the margin ``δ`` (units of V) of the game (:attr:`Game.value_margin`).
    """

    name: str
    state: Callable[[Array, Array], Array]
    drift: Callable[[Array], Array]
    control_jacobian: Callable[[Array], Array]
    disturbance_jacobian: Callable[[Array], Array]
    disturbance_box: Callable[[ControlBox], ControlBox]
    value_margin: float


@dataclass(frozen=True)
class Game:
    """One game a user picks (module docstring).

    Attributes:
        name: ``"paper"`` or ``"lane"``.
        hv: the EV–HV problem it solves (``"hv"``, the relative game, or ``"lane"``).
        converged: whether both value functions are solved to convergence (no horizon).
        solver: how its EV–HV value function is solved by default: ``"hj"`` (hj-reachability)
            or ``"discrete"`` (:mod:`shield.values.discrete`; the lane game only).
        value_margin: ``δ`` (units of V): how far above 0 a value must be to count as safe: the
            paper game's 0; the lane game's, measured on the ``default`` grid by closed-loop
            sampling (docs/value_functions.md, "The margin"). DualShield's lane guidance
            charges values below it; the CBVF-QP keeps ``V − δ ≥ 0``.
    """

    name: str
    hv: str
    converged: bool
    solver: str
    value_margin: float


GAMES: dict[str, Game] = {
    "paper": Game("paper", hv="hv", converged=False, solver="hj", value_margin=0.0),
    "lane": Game("lane", hv="lane", converged=True, solver="discrete", value_margin=0.2),
}
GAME_NAMES = tuple(GAMES)
# The lane game: the paper's myopic 1 s game makes the EV enter in front of HVs it cannot
# escape (docs/results.md); the paper's setting stays one flag away (--game paper).
DEFAULT_GAME = "lane"


def check_game(name: str) -> str:
    """``name`` if it names a game of :data:`GAMES`, else a ``ValueError`` listing them."""
    if name not in GAMES:
        raise ValueError(f"unknown game {name!r}; choose one of {GAME_NAMES}")
    return name


HV_GAMES: dict[str, HVGame] = {
    "hv": HVGame("hv", relative.relative_state, relative.hv_drift, relative.hv_control_jacobian,
                 relative.hv_disturbance_jacobian, lambda hv_box: hv_box, GAMES["paper"].value_margin),
    "lane": HVGame("lane", lane.lane_state, lane.lane_drift, lane.lane_control_jacobian,
                   lane.lane_disturbance_jacobian, lane.DEFAULT_BAND.disturbance_box, GAMES["lane"].value_margin),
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
