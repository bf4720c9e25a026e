"""A shield in front of any policy: a gymnasium wrapper for ``uturn-v0``.

``env = ShieldWrapper(gymnasium.make("uturn-v0"))``: every action of the policy goes through the
shield before the environment (its observation dict ``"ego"``, ``"hvs"``, ``"posts"`` is what
the shield reads), the shield is reset with the environment, and ``info`` says what the shield
did. ``info["cost"]`` is 1.0 on a step that ends in a collision, 0.0 otherwise (the convention
of Safety-Gymnasium's cost signal).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX
from shield.filters.base import Shield, call_shield

SHIELDS = ("backup", "cbvf")


def make_shield(name: str, grid: str = "default", game: str | None = None) -> Shield:
    """The shield called ``name``: ``"backup"`` (the backup-verified shield, which reads no value
    function) or ``"cbvf"`` (the paper's CBVF-QP over ``game``'s values on ``grid``; ``None``:
    the paper's game, built and cached on first use).

    Raises:
        ValueError: an unknown name, or a grid or game for the backup shield, which has none.
    """
    if name == "backup":
        from shield.filters.backup import BackupShield

        if game is not None:
            raise ValueError(f"the backup shield reads no value function, so it takes no game (got {game!r})")
        return BackupShield()
    if name == "cbvf":
        from shield.filters.cbvf import SafetyFilter
        from shield.values.cache import load_value_functions

        return SafetyFilter.from_value_functions(load_value_functions(grid, game="paper" if game is None else game))
    raise ValueError(f"unknown shield {name!r}; choose one of {SHIELDS} or pass a shield.Shield")


class ShieldWrapper(gymnasium.ActionWrapper, gymnasium.utils.RecordConstructorArgs):
    """``env`` with ``shield`` between the policy and the EV (module docstring).

    Args:
        env: a ``uturn-v0`` environment (its observation dict holds the state the shield reads),
            with physical or normalised actions (``config["action"]["normalized"]``).
        shield: ``"backup"``, ``"cbvf"`` (:func:`make_shield`) or any :class:`shield.Shield`.
        grid, game: the value functions of the ``"cbvf"`` shield.

    ``info`` of every step adds ``nominal_action`` and ``executed_action`` (in the action space's
    units), ``shield_intervened``, ``shield_certified``, ``shield_slack``, ``shield_source``,
    ``shield_hvs_out_of_lane`` (the indices of the HVs outside the shield's model,
    ``ShieldResult.out_of_model``: a tuple, empty while every HV keeps its lane band)
    (:class:`shield.ShieldResult`) and ``cost``.
    """

    def __init__(self, env: gymnasium.Env, shield: str | Shield = "backup", grid: str = "default",
                 game: str | None = None) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, shield=shield, grid=grid, game=game)
        gymnasium.ActionWrapper.__init__(self, env)
        self.shield = make_shield(shield, grid, game) if isinstance(shield, str) else shield
        if not isinstance(self.shield, Shield):
            raise ValueError(f"shield must be one of {SHIELDS} or a shield.Shield, got {type(shield).__name__}")
        action_type = getattr(env.unwrapped, "action_type", None)
        self.normalized = bool(getattr(action_type, "normalized", False))
        self._observation: dict[str, np.ndarray] | None = None
        self._last: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        self.shield.reset()
        self._observation = observation
        return observation, info

    def action(self, action: Any) -> np.ndarray:
        """The shield's control for the policy's ``action``, in the action space's units."""
        if self._observation is None:
            raise ValueError("call reset() before step()")
        nominal = np.asarray(action, dtype=float).reshape(2)
        observation = self._observation
        self._last = call_shield(self.shield, observation["ego"], observation["hvs"], observation["posts"],
                                 self._physical(nominal), observation.get("divider"))
        return self._in_action_units(np.asarray(self._last.control, dtype=float))

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        executed = self.action(action)
        observation, reward, terminated, truncated, info = self.env.step(executed)
        self._observation = observation
        result = self._last
        info = {
            **info,
            "nominal_action": np.array(action, dtype=float).reshape(2),
            "executed_action": executed.copy(),
            "shield_intervened": bool(result.intervened),
            "shield_certified": bool(result.certified),
            "shield_slack": float(result.slack),
            "shield_source": result.source,
            "shield_hvs_out_of_lane": tuple(result.out_of_model),
            "cost": float(bool(info.get("collision", False))),
        }
        return observation, reward, terminated, truncated, info

    def _physical(self, action: np.ndarray) -> np.ndarray:
        if not self.normalized:
            return action
        box = EV_CONTROL_BOX
        return box.low + (np.clip(action, -1.0, 1.0) + 1.0) / 2 * (box.high - box.low)

    def _in_action_units(self, control: np.ndarray) -> np.ndarray:
        if not self.normalized:
            return control
        box = EV_CONTROL_BOX
        return np.clip(2 * (control - box.low) / (box.high - box.low) - 1.0, -1.0, 1.0)
