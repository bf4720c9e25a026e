"""shield: HJ-reachability safety of the EV — relative dynamics, value functions, queries.

Pure math on states (no environment objects). The value functions are precomputed with
hj-reachability (:mod:`shield.precompute`), cached on disk (:mod:`shield.cache`) and queried
with batched, jittable interpolants (:mod:`shield.value_function`).
"""

from shield.value_function import (
    SafetyValueFunctions,
    ValueFunction,
    WorldValues,
    load_value_functions,
    world_values,
)

__all__ = ["SafetyValueFunctions", "ValueFunction", "WorldValues", "load_value_functions", "world_values"]
