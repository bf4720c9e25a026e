"""The turn commitment stage of the lane DualShield (:mod:`planners.commit`)."""

from __future__ import annotations

import numpy as np
import pytest

from highway_uturn.constants import DT, LOWER_LANE_Y, POSTS_XY, SPEED_MAX
from highway_uturn.task import off_road
from planners.commit import CommitSettings, TurnCommitment, arrival, drivable, predicted_hvs
from planners.scripted import jitted_uturn_proposals
from shield.filters.backup import BackupShield, throttle_travel

SPEEDS = (0.5, 1.0)
HORIZON = 50
WAITING_EV = np.array([2.0, 0.7, np.pi, 0.0])  # stopped at the start, facing west


def _rollouts(ego: np.ndarray) -> np.ndarray:
    from planners.commit import rollouts
    from planners.diffusion_planner import unicycle_rollout

    proposals = jitted_uturn_proposals(HORIZON, SPEEDS)(np.asarray(ego, np.float32))
    return np.asarray(rollouts(unicycle_rollout)(np.asarray(ego, np.float32), proposals), dtype=float)


def _hv(x: float, v: float) -> np.ndarray:
    return np.array([x, LOWER_LANE_Y, 0.0, v])


def test_predictions_follow_the_observed_acceleration_within_the_speed_bounds():
    hvs = np.stack([_hv(-5.0, 1.0), _hv(-8.0, 1.0), _hv(-2.0, 1.0)])
    times = DT * np.arange(1, 41)
    future = predicted_hvs(hvs, np.array([0.0, 3.0, -1.0]), times)  # 3 m/s² is clipped to the HV box's 1
    assert future.shape == (40, 3, 4)
    np.testing.assert_allclose(future[:, 0, 0], -5.0 + times)  # constant speed
    np.testing.assert_allclose(future[:, 1, 0], -8.0 + np.asarray(throttle_travel(1.0, times)), atol=1e-6)
    assert future[:, 1, 3].max() <= SPEED_MAX and future[-1, 1, 3] == pytest.approx(min(1.0 + 4.0, SPEED_MAX))
    assert future[-1, 2, 3] == 0.0 and future[-1, 2, 0] == pytest.approx(-2.0 + 0.5)  # braked to a stop, never back
    np.testing.assert_array_equal(future[..., 1], LOWER_LANE_Y)


def test_drivable_rollouts_stay_on_the_road_and_reach_the_lane():
    states = _rollouts(WAITING_EV)
    assert not drivable(states[:1])[0]  # waiting reaches no target state
    assert drivable(states[1:]).all()
    assert arrival(states[:1])[0] == states.shape[1] and 0 < arrival(states[1:2])[0] < states.shape[1]
    off = states[1:2].copy()
    off[0, 10, 1] = -1.45  # a corner beyond the road's edge
    assert off_road(off[0, 10]) and not drivable(off)[0]


def test_it_waits_a_step_then_commits_to_a_turn_through_an_empty_gap_and_keeps_it():
    commitment = TurnCommitment(BackupShield())
    states = _rollouts(WAITING_EV)
    far = np.stack([_hv(-20.0, 0.5), _hv(-24.0, 0.5)])
    assert commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[0]) == 0  # no acceleration seen yet
    assert commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[0]) == 1 == commitment.turn
    # Committed: the turn drives until the EV is across the centre line, however drivable the
    # diffusion's plan; beyond it the plan drives where it is drivable, the committed turn where not.
    assert commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[2]) == 1
    across = np.array([2.5, -0.2, -0.5, 1.0])
    assert commitment.choose(across, far, POSTS_XY, None, states, states[2]) is None
    assert commitment.choose(across, far, POSTS_XY, None, states, states[0]) == 1
    late = states[1].copy()
    late[: arrival(states[1:2])[0] + 1] = states[1, 0]  # drivable, but arrives after the committed turn
    assert drivable(late[None])[0] and commitment.choose(across, far, POSTS_XY, None, states, late) == 1
    commitment.reset()
    assert commitment.turn is None and commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[0]) == 0


def test_it_waits_for_an_hv_about_to_pass_the_opening():
    commitment = TurnCommitment(BackupShield())
    states = _rollouts(WAITING_EV)
    close = np.stack([_hv(-2.0, 1.0), _hv(-20.0, 0.5)])  # reaches the turn as the EV does
    for _ in range(3):
        assert commitment.choose(WAITING_EV, close, POSTS_XY, None, states, states[0]) == 0
    assert commitment.turn is None


def test_a_far_hv_out_of_its_band_does_not_veto_the_turn():
    """A far HV drifting across its band's edge: the for-ever certificate no longer holds against
    it, but the shield's own question (its fan over each manoeuvre) passes, so the EV turns."""
    states = _rollouts(WAITING_EV)
    drifting = np.stack([np.array([-24.0, -0.1, 0.3, 0.5]), _hv(-20.0, 0.5)])
    shield = BackupShield()
    assert shield.out_of_model(drifting).tolist() == [True, False]
    assert not shield.certified(WAITING_EV[None], drifting[None], POSTS_XY)[0]
    assert shield.certified(WAITING_EV[None], drifting[None], POSTS_XY, for_ever=False)[0]
    commitment = TurnCommitment(shield)
    commitment.choose(WAITING_EV, drifting, POSTS_XY, None, states, states[0])
    assert commitment.choose(WAITING_EV, drifting, POSTS_XY, None, states, states[0]) == 1


def test_an_ev_stopped_west_of_the_wide_turn_still_has_the_slow_tight_one():
    """Stopped at x = 1.14 m (where a refused turn left an EV of the random suite), the 0.7 m
    turn passes too close to the opening's west post; the preset's last, slow proposal turns
    tighter (:func:`planners.scripted.turn_radius`) and is taken."""
    from planners.dualshield import LANE
    from planners.scripted import TURN_RADIUS, turn_radius

    speeds = LANE.guidance.proposal_speeds
    assert turn_radius(speeds[-1]) < TURN_RADIUS and all(turn_radius(v) == TURN_RADIUS for v in speeds[:-1])
    from planners.commit import rollouts
    from planners.diffusion_planner import unicycle_rollout

    stopped = np.array([1.14, 0.46, 3.11, 0.0])
    proposals = jitted_uturn_proposals(HORIZON, speeds)(np.asarray(stopped, np.float32))
    states = np.asarray(rollouts(unicycle_rollout)(np.asarray(stopped, np.float32), proposals), dtype=float)
    far = np.stack([_hv(-20.0, 0.5), _hv(-24.0, 0.5)])
    commitment = TurnCommitment(BackupShield())
    commitment.choose(stopped, far, POSTS_XY, None, states, states[0])
    assert commitment.choose(stopped, far, POSTS_XY, None, states, states[0]) == len(speeds)


def test_a_refused_turn_before_the_centre_line_is_given_up():
    commitment = TurnCommitment(BackupShield())
    states = _rollouts(WAITING_EV)
    far = np.stack([_hv(-20.0, 0.5), _hv(-24.0, 0.5)])
    commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[0])
    assert commitment.choose(WAITING_EV, far, POSTS_XY, None, states, states[0]) == 1
    commitment.shielded(np.array([1.0, -0.3, -1.6, 1.0]), accepted=False)  # across the line: kept
    assert commitment.turn == 1
    commitment.shielded(np.array([1.5, 0.5, -2.5, 0.8]), accepted=False)
    assert commitment.turn is None


def test_bad_settings_and_shields_are_refused():
    from shield.filters.cbvf import SafetyFilter

    with pytest.raises(ValueError, match="lookahead"):
        CommitSettings(lookahead=0)
    with pytest.raises(ValueError, match="stride"):
        CommitSettings(lookahead=10, stride=11)
    with pytest.raises(ValueError, match="BackupShield"):
        TurnCommitment(object.__new__(SafetyFilter))
