"""What the timing benchmarks share: the compiled-call timer and the planning scene.

The scripts run as ``python benchmarks/<name>.py``, which puts this folder on ``sys.path``,
so they import it as ``timing``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

# The task's start with two HVs in the target lane, rows (x, y, heading, speed) in m, rad, m/s:
# one about to reach the opening, one further west and slower.
PLANNING_SCENE_HVS = np.array([[-4.0, -0.75, 0.0, 1.4], [-9.0, -0.75, 0.0, 0.9]])


def time_compiled(fn: Callable, *args, repeats: int = 5) -> float:
    """Median wall time (s) of ``fn(*args)`` over ``repeats`` calls, after one call that compiles.

    The median, not the mean, because a shared CPU adds rare long stalls.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    jax.block_until_ready(fn(*args))
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        samples.append(time.perf_counter() - start)
    return float(np.median(samples))
