"""Turn or wait: the lane DualShield's choice of what to propose to the backup-verified shield.

The backup-verified shield (:class:`shield.backup.BackupShield`) accepts a control when some
library manoeuvre after it is verified, one step at a time. A nominal that keeps proposing a
U-turn while an HV is near has the turn's first controls accepted while braking still ends
clear of the HV's lane, then refused once it no longer does; the shield's backups then steer
back and run on along the EV's lane, and the EV rolls west past the opening while it waits
(docs/results.md, the stalls). So before a plan is proposed, its first ``steps`` controls are put
through the shield's own test as one sequence: a plan is *committed* when some library
manoeuvre after all of them is verified from now, against every in-lane motion of the HVs. The
shield will then accept each of those controls in turn, whatever the HVs do. The nominal is
proposed when it is committed, else the first committed U-turn of the proposals, else the wait
(braking to a stop, heading held), where the EV can start the turn once the gap opens, or
(``fallback="nominal"``) the nominal after all, which the shield accepts or replaces one step at
a time: that keeps the default's inching into a gap that a cooperative HV opens by slowing,
which no worst-case commitment can promise. ``fallback="stoppable"`` inches only as far as the
EV can still brake to rest in the clear: past that point the shield's only escapes run on at
full throttle, which is how a waiting EV rolls west.

This chooses what to propose; the proof stays the shield's, which checks every executed control.

Shapes: ``ego (4,)`` ``[px, py, θ, v]``, ``hvs (H, 4)``, ``posts (P, 2)``, plans ``(C, N, 2)``
of ``[w, a]``; m, rad, m/s.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def committed(shield: Any, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, controls: np.ndarray,
              hint: int | None = None) -> bool:
    """Whether ``shield.accepts`` the ``(m, 2)`` controls held one after another from ``ego``
    (some library manoeuvre after them verified against every in-lane HV motion from now);
    ``hint``: the library manoeuvre to try first."""
    if len(controls) == 0:
        raise ValueError("controls must hold at least one control")
    return shield.accepts(ego, hvs, posts, controls, hint)[0] is not None


FALLBACKS = ("wait", "nominal", "stoppable")


def choose_proposal(shield: Any, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, nominal: np.ndarray,
                    proposals: np.ndarray | None, steps: int, fallback: str = "wait") -> tuple[np.ndarray, str]:
    """The control ``(2,)`` to propose and where it came from (``"nominal"``, ``"turn"`` or
    ``"wait"``): the nominal ``(N, 2)`` if its first ``steps`` controls are committed, else the
    first committed U-turn of ``proposals`` (``(1 + S, N, 2)``: the wait, then the turns, as
    :func:`planners.scripted.uturn_proposals` returns them), else, by ``fallback``, the wait's
    first control (``"wait"``), the nominal's, for the shield to accept one step at a time
    (``"nominal"``), or the nominal's only while the EV can still brake to rest in the clear
    after it (``"stoppable"``: :meth:`shield.backup.BackupShield.stops_after`), else the wait's
    (without proposals: the nominal's)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    if proposals is None:
        # Nothing to choose between: the nominal goes to the shield unchecked.
        return np.asarray(nominal[0], dtype=float), "nominal"
    hint = shield.last_manoeuvre
    if committed(shield, ego, hvs, posts, nominal[:steps], hint):
        return np.asarray(nominal[0], dtype=float), "nominal"
    for turn in proposals[1:]:
        if committed(shield, ego, hvs, posts, turn[:steps], hint):
            return np.asarray(turn[0], dtype=float), "turn"
    if fallback == "nominal" or (fallback == "stoppable" and shield.stops_after(ego, hvs, posts, nominal[0])):
        return np.asarray(nominal[0], dtype=float), "nominal"
    return np.asarray(proposals[0, 0], dtype=float), "wait"
