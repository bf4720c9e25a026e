"""planners package: model-based diffusion, DualShield and the baselines.

Importing it changes no global state. :func:`enable_fast_noise` is the one process-wide
switch, an explicit opt-in (:mod:`planners.threefry`).
"""

from planners.threefry import enable_fast_noise

__all__ = ["enable_fast_noise"]
