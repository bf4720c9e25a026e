"""Turn commitment: wait where a U-turn can start, and take one as soon as the shield certifies it.

Behind a sound certificate the EV has to wait for its gap and then take it within a step or
two. A sampler guided by the lane game's values does neither reliably: the values are more
cautious than the backup-verified shield (they price the worst case over a whole horizon), so
the turn stays expensive after the shield would allow it, and while it waits the EV drifts west
past the opening, where no turn through it can start. :class:`TurnCommitment` asks the shield
instead. At every step before the turn it rolls out the scripted U-turns started now
(:func:`planners.scripted.uturn_proposals`) and the HVs at the accelerations they were seen to
drive at over the last step (an adversarial HV is predicted flooring it), and takes the
first turn from whose every look-ahead state the shield has a verified manoeuvre (the question
it asks of every executed control: an HV out of its lane band is covered by its fan over the
manoeuvre, it does not veto the turn for ever); while none has, the EV brakes and waits where it is. Once committed it drives that turn's tracking law
until the EV is across the centre line (a plan that strays from the certified turn there is
what the shield refuses); from then on the diffusion's plan drives (warm-started around the
turn, with the proposals among its candidates) wherever it stays on the road and reaches the
target lane no later than the committed turn's tracking law would, and that law where not
(a receding plan that always arrives at the end of its horizon never arrives). A turn the shield refuses before the EV
crosses the centre line (an HV did not keep its predicted acceleration) is given up, and the
EV waits again.

Soundness is the shield's, not this stage's: the look-ahead reads a prediction, and the shield
still filters every executed control against every in-lane motion of the HVs. The stage only
decides when to ask the shield for the turn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, HV_CONTROL_BOX, SPEED_MAX

CENTRE_LINE_Y = 0.0  # m: the divider's line; the start lane is above it
from highway_uturn.task import in_target_state, off_road
from shield.filters.backup import BackupLibrary, BackupShield, braking_travel, throttle_travel


def lookahead_library() -> BackupLibrary:
    """The manoeuvres the look-ahead tries from each predicted state: brake at three yaw rates
    after a lead-in of up to 1.5 s, or run at full throttle after a short turn. A subset of the shield's library (fewer
    certified states, never more), small enough to check a turn's whole look-ahead at every
    step."""
    return BackupLibrary(np.concatenate([
        BackupLibrary.braking(lead_holds=(0, 2, 10, 15), n_yaw_rates=3, lead_accelerations=(-1.0, 1.0)).controls,
        BackupLibrary.running(lead_holds=(0, 5), n_yaw_rates=3).controls]))


@dataclass(frozen=True)
class CommitSettings:
    """When the EV commits to a U-turn.

    Attributes:
        lookahead: steps of a turn's rollout (``dt`` each) whose states must be certified.
        stride: every ``stride``-th state of the look-ahead is checked.
    """

    lookahead: int = 40
    stride: int = 4

    def __post_init__(self) -> None:
        if self.lookahead < 1 or not 1 <= self.stride <= self.lookahead:
            raise ValueError(f"need lookahead >= 1 and 1 <= stride <= lookahead, got {self.lookahead}, {self.stride}")


@dataclass
class TurnCommitment:
    """The commit stage (module docstring) over the proposals ``(1 + S, N, 2)`` of a planner:
    row 0 brakes, rows ``1..S`` turn at the proposal speeds, in order of preference."""

    shield: BackupShield
    settings: CommitSettings = field(default_factory=CommitSettings)
    library: BackupLibrary = field(default_factory=lookahead_library)
    _turn: int | None = field(default=None, init=False)
    _hvs: np.ndarray | None = field(default=None, init=False, repr=False)  # the last step's, for accelerations

    def __post_init__(self) -> None:
        if not isinstance(self.shield, BackupShield):
            raise ValueError(f"turn commitment asks a BackupShield for its certified states, got {type(self.shield).__name__}")

    def reset(self) -> None:
        """Forget the turn taken (a new episode)."""
        self._turn, self._hvs = None, None

    @property
    def turn(self) -> int | None:
        """The proposal row the EV has committed to, ``None`` while it waits."""
        return self._turn

    def shielded(self, ego: np.ndarray, accepted: bool) -> None:
        """Tell the stage whether the shield executed its choice at ``ego``: a committed turn the
        shield refused before the EV crossed the centre line is given up, and the EV waits again
        where the shield's manoeuvre leaves it."""
        if self._turn is not None and not accepted and ego[1] > CENTRE_LINE_Y:
            self._turn = None

    def choose(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, divider: np.ndarray,
               proposal_states: np.ndarray, plan_states: np.ndarray) -> int | None:
        """What to execute: ``None`` for the diffusion's plan (states ``plan_states (N + 1, 4)``)
        once the EV is across the centre line of a committed turn and that plan is drivable
        (:func:`drivable`) and arrives no later than the turn (:func:`arrival`), else a proposal
        row: the committed turn, else the first drivable turn certified along its look-ahead
        against the HVs at their observed accelerations (which is then committed to), else 0
        (wait). ``proposal_states (1 + S, N + 1, 4)``: the proposals' rollouts from ``ego``."""
        hvs = np.asarray(hvs, dtype=float).reshape(-1, 4)
        previous, self._hvs = self._hvs, hvs
        if self._turn is not None:
            across = ego[1] < CENTRE_LINE_Y  # until then the certified turn drives, not a plan that strays from it
            sooner = arrival(plan_states[None])[0] <= arrival(np.asarray(proposal_states)[self._turn][None])[0]
            return None if across and drivable(plan_states[None])[0] and sooner else self._turn
        if previous is None or previous.shape != hvs.shape:
            return 0  # no acceleration seen yet: wait a step
        steps = np.arange(self.settings.stride, min(self.settings.lookahead, proposal_states.shape[1] - 1) + 1,
                          self.settings.stride)
        turns = np.asarray(proposal_states)[1:, steps]  # (S, L, 4)
        future = predicted_hvs(hvs, (hvs[:, 3] - previous[:, 3]) / DT, DT * steps)  # (L, M, 4)
        others = np.broadcast_to(future[None], turns.shape[:2] + future.shape[1:])  # (S, L, M, 4)
        # Shapes spelled out, not inferred: with no HV (M = 0) a -1 is ambiguous.
        states = turns.shape[0] * turns.shape[1]
        certified = self.shield.certified(turns.reshape(states, 4), others.reshape(states, *future.shape[1:]), posts,
                                          divider, library=self.library, for_ever=False).reshape(turns.shape[:2])
        along = np.flatnonzero(certified.all(axis=1) & drivable(np.asarray(proposal_states)[1:]))
        if along.size:
            self._turn = int(along[0]) + 1
            return self._turn
        return 0


def drivable(rollouts: np.ndarray) -> np.ndarray:
    """``(C,)``: whether each of ``rollouts (C, N + 1, 4)`` stays on the road and reaches the
    target lane-keeping state (the shield knows no road edges)."""
    return ~off_road(rollouts).any(axis=1) & in_target_state(rollouts).any(axis=1)


def arrival(rollouts: np.ndarray) -> np.ndarray:
    """``(C,)``: the first step at which each of ``rollouts (C, N + 1, 4)`` is in the target
    lane-keeping state, ``N + 1`` for one that never is."""
    reached = in_target_state(rollouts)
    return np.where(reached.any(axis=1), reached.argmax(axis=1), rollouts.shape[1])


def predicted_hvs(hvs: np.ndarray, accelerations: np.ndarray, times: np.ndarray) -> np.ndarray:
    """HV states ``(T, M, 4)`` after ``times (T,)`` (s) from ``hvs (M, 4)``, straight along their
    headings at constant ``accelerations (M,)`` (m/s², clipped to the HV box) until the speed
    reaches a bound of ``[0, SPEED_MAX]``."""
    t = np.asarray(times, dtype=float)[:, None]
    v0 = hvs[None, :, 3]
    a = np.clip(accelerations, HV_CONTROL_BOX.a_min, HV_CONTROL_BOX.a_max)[None]
    gaining = np.asarray(throttle_travel(v0, t, np.maximum(a, 1e-9)))
    losing = np.asarray(braking_travel(v0, t, np.maximum(-a, 1e-9)))
    travel = np.where(a > 0, gaining, np.where(a < 0, losing, v0 * t))
    speed = np.clip(v0 + a * t, 0.0, SPEED_MAX)
    heading = np.stack([np.cos(hvs[:, 2]), np.sin(hvs[:, 2])], axis=-1)  # (M, 2)
    xy = hvs[None, :, :2] + travel[..., None] * heading[None]
    return np.concatenate([xy, np.broadcast_to(hvs[None, :, 2:3], travel.shape + (1,)), speed[..., None]], axis=-1)


def rollouts(rollout: Any) -> Any:
    """``rollout(x0 (4,), controls (N, 2)) -> (N + 1, 4)`` batched over controls ``(C, N, 2)``, jitted."""
    return jax.jit(jax.vmap(rollout, in_axes=(None, 0)))
