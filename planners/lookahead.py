"""Turn or wait: the lane DualShield's choice of what to propose to the backup-verified shield.

The backup-verified shield (:class:`shield.backup.BackupShield`) accepts a control when some
library manoeuvre after it is verified, one step at a time. A nominal that keeps proposing a
U-turn while an HV is near has the turn's first control accepted, then refused, then accepted
again; in between, the shield's backups brake or run on along the EV's lane, and the EV rolls
west past the opening while it waits (docs/results.md, the stalls). So before a plan is
proposed, its first ``steps`` controls are put through the shield's own test along the plan's
rollout, with the HVs driving on at constant velocity (the planner's prediction): a plan is
*acceptable* when the shield would accept every one of them. The nominal is proposed when it
is acceptable, else the first acceptable U-turn of the proposals, else the wait (braking to a
stop, heading held), where the EV can start the turn once the gap opens.

This is a planner's rule, not a proof: the shield still checks the executed control against
the HVs' worst case, so a mispredicted HV (one that accelerates) costs progress, not safety.

Shapes: ``ego (4,)`` ``[px, py, θ, v]``, ``hvs (H, 4)``, ``posts (P, 2)``, plans ``(C, N, 2)``
of ``[w, a]``; m, rad, m/s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from highway_uturn.constants import DT
from highway_uturn.kinematics import constant_velocity, unicycle_step


def acceptable_steps(shield: Any, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, controls: np.ndarray,
                     hint: int | None = None) -> int:
    """How many of ``controls (m, 2)``, from ``ego`` in the simulator's step with ``hvs``
    driving on at constant velocity, ``shield.accepts`` in a row (``m`` for all); ``hint``: the
    library manoeuvre to try first at the first step."""
    state = np.asarray(ego, dtype=float)
    futures = constant_velocity(np.asarray(hvs, dtype=float), DT * np.arange(len(controls)))
    for k, control in enumerate(controls):
        hint, _ = shield.accepts(state, futures[k], posts, control, hint)
        if hint is None:
            return k
        state = unicycle_step(state, control)
    return len(controls)


def choose_proposal(shield: Any, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, nominal: np.ndarray,
                    proposals: np.ndarray | None, steps: int) -> tuple[np.ndarray, str]:
    """The control ``(2,)`` to propose and where it came from (``"nominal"``, ``"turn"`` or
    ``"wait"``): the nominal ``(N, 2)`` if its first ``steps`` controls are acceptable, else the
    first acceptable U-turn of ``proposals`` (``(1 + S, N, 2)``: the wait, then the turns, as
    :func:`planners.scripted.uturn_proposals` returns them), else the wait's first control
    (without proposals: the nominal's)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    hint = shield.last_manoeuvre
    if acceptable_steps(shield, ego, hvs, posts, nominal[:steps], hint) == min(steps, len(nominal)):
        return np.asarray(nominal[0], dtype=float), "nominal"
    if proposals is None:
        return np.asarray(nominal[0], dtype=float), "nominal"
    for turn in proposals[1:]:
        if acceptable_steps(shield, ego, hvs, posts, turn[:steps], hint) == min(steps, len(turn)):
            return np.asarray(turn[0], dtype=float), "turn"
    return np.asarray(proposals[0, 0], dtype=float), "wait"
