"""shield: HJ-reachability safety of the EV — relative dynamics, value functions, queries.

Pure math on states (no environment objects). The value functions are precomputed with
hj-reachability (:mod:`shield.precompute`), cached on disk (:mod:`shield.cache`) and queried
with batched, jittable interpolants (:mod:`shield.value_function`); fixed posts also as one
world-frame field (:mod:`shield.post_field`).
"""

from shield.cache import load_value_functions
from shield.post_field import build_post_field
from shield.value_function import (
    FixedSpeedValueFunctions,
    SafetyValueFunctions,
    ValueFunction,
    WorldValues,
    fix_hv_speeds,
    fixed_speed_world_values,
    world_values,
)

__all__ = [
    "FixedSpeedValueFunctions",
    "SafetyValueFunctions",
    "ValueFunction",
    "WorldValues",
    "build_post_field",
    "fix_hv_speeds",
    "fixed_speed_world_values",
    "load_value_functions",
    "world_values",
]
