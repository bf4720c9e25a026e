"""Checks of arrays at the shield's API boundary: wrong shapes or non-finite values raise."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (``None``: any length on that axis).

    Raises:
        ValueError: naming ``name``, when the shape differs or a value is NaN or infinite.
    """
    array = np.asarray(value, dtype=float)
    if array.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, array.shape)):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {wanted}, got {array.shape}")
    if not np.isfinite(array).all():  # the method: np.all's dispatch costs µs per call
        raise ValueError(f"{name} must be finite, got {array!r}")
    return array
