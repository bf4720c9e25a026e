"""shield: HJ-reachability safety of the EV, pure math on states (no environment objects).

- :mod:`shield.values`: the HJ games, their value functions (precomputed with
  hj-reachability, cached on disk) and batched, jittable queries of them;
- :mod:`shield.filters`: the :class:`Shield` protocol and its two implementations, the
  backup-verified shield (:class:`BackupShield`, the default) and the paper's CBVF-QP
  (:class:`SafetyFilter`);
- :class:`ShieldWrapper`: a shield in front of any policy, as a gymnasium wrapper of ``uturn-v0``.
"""

from shield.filters.backup import BackupShield
from shield.filters.base import Shield, ShieldResult
from shield.filters.cbvf import SafetyFilter
from shield.values.cache import load_value_functions
from shield.values.games import DEFAULT_GAME, GAMES
from shield.values.post_field import build_post_field
from shield.wrapper import ShieldWrapper, make_shield
from shield.values.value_function import (
    FixedSpeedValueFunctions,
    SafetyValueFunctions,
    ValueFunction,
    WorldValues,
    fix_hv_speeds,
    fixed_speed_world_values,
    world_values,
)

__all__ = [
    "DEFAULT_GAME",
    "GAMES",
    "BackupShield",
    "FixedSpeedValueFunctions",
    "SafetyFilter",
    "SafetyValueFunctions",
    "Shield",
    "ShieldResult",
    "ShieldWrapper",
    "ValueFunction",
    "WorldValues",
    "build_post_field",
    "fix_hv_speeds",
    "fixed_speed_world_values",
    "load_value_functions",
    "make_shield",
    "world_values",
]
