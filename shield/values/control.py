"""Linear functions of a control over its box: the closed forms every HJ player uses.

The games' Hamiltonians are linear in each player's control, so each player's optimum over
an axis-aligned box is bang-bang on the sign of its sensitivity ``g`` (per component):

- :func:`box_maximiser` — ``argmax_{u ∈ [low, high]} g · u``: the EV's HJ-optimal safe
  control (``g = L_GA V``; the shield's fallback, DualGuard-MPPI's guard), and the worst-case
  HV's disturbance as the maximiser of ``−g`` (``g = L_GB V``);
- :func:`box_minimum` — ``min_{u ∈ [low, high]} g · u``: the disturbance term of the CBVF
  constraint.

Functions are elementwise over leading batch axes (``g (..., 2)``) and take an array
namespace ``xp`` (``numpy`` or ``jax.numpy``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

# |g| at or below this means the value does not depend on that control component (float32
# tables resolve no finer): every control is then optimal and the caller's choice is kept.
INSENSITIVE = 1e-6


def box_maximiser(g: Any, low: Any, high: Any, keep: Any, tol: float = INSENSITIVE, xp: Any = np) -> Any:
    """``argmax_{u ∈ [low, high]} g · u`` ``(..., 2)`` for sensitivities ``g (..., 2)``.

    The upper bound where ``g > tol``, the lower where ``g < −tol``, and ``keep`` (clipped to
    the box) where ``|g| ≤ tol``, so that the least-restrictive choice survives where the
    value is indifferent.
    """
    low, high = xp.asarray(low, dtype=g.dtype), xp.asarray(high, dtype=g.dtype)
    kept = xp.clip(keep, low, high)
    return xp.where(g > tol, high, xp.where(g < -tol, low, kept))


def box_minimum(g: Any, low: Any, high: Any, xp: Any = np) -> Any:
    """``min_{u ∈ [low, high]} g · u`` ``(...)`` for ``g (..., 2)``: ``g · mid − |g| · half``."""
    low, high = xp.asarray(low), xp.asarray(high)
    mid, half = (low + high) / 2, (high - low) / 2
    return xp.sum(g * mid - xp.abs(g) * half, axis=-1)
