"""Checks of arrays at the shield's API boundary: wrong shapes or non-finite values raise."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# Up to this many elements the finiteness check runs on Python floats: for the control loop's
# handful of numbers it is cheaper than a numpy ufunc and its reduction (benchmarks/bench_filter.py).
_SMALL = 64


def check_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (``None``: any length on that axis).

    Raises:
        ValueError: naming ``name``, when the shape differs or a value is NaN or infinite.
    """
    array = np.asarray(value, dtype=float)
    if array.shape != shape and (
        array.ndim != len(shape) or not all(s is None or s == n for s, n in zip(shape, array.shape))
    ):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {wanted}, got {array.shape}")
    finite = (all(map(math.isfinite, array.ravel().tolist())) if array.size <= _SMALL
              else np.isfinite(array).all())
    if not finite:
        raise ValueError(f"{name} must be finite, got {array!r}")
    return array
