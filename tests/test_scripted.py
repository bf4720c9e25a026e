"""planners.scripted: the gap rule, the stop, the tracking law by hand, the record, an episode."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import EV_CONTROL_BOX, EV_INITIAL_STATE
from highway_uturn.kinematics import unicycle_step
from planners.scripted import CROSSING_X, GAP_TIME, TURN_RADIUS, UTurnFeedbackController

EV = np.array(EV_INITIAL_STATE, dtype=float)  # [2, 0.7, π, 0.5]


def _obs(hvs=()):
    return {"ego": EV.copy(), "hvs": np.asarray(hvs, float).reshape(-1, 4), "posts": np.zeros((20, 2))}


@pytest.mark.parametrize(
    "hv, waits",
    [
        ([-3.0, -0.75, 0.0, 1.0], True),  # 4.3 m from the crossing at 1 m/s: 4.3 s < 5 s
        ([-3.0, -0.75, 0.0, 0.5], False),  # 8.6 s away
        ([CROSSING_X - 4.9, -0.75, 0.0, 1.0], True),
        ([CROSSING_X - 5.1, -0.75, 0.0, 1.0], False),
        ([CROSSING_X + 0.9, -0.75, 0.0, 1.0], True),  # still alongside the crossing point
        ([CROSSING_X + 1.1, -0.75, 0.0, 1.0], False),  # past it
        ([0.0, -0.75, 0.0, 0.0], False),  # a stopped HV 1.3 m short never arrives
    ],
)
def test_the_gap_rule(hv, waits):
    assert UTurnFeedbackController._must_wait(np.array([hv])) == waits
    assert GAP_TIME == 5.0


def test_waiting_brakes_on_the_spot_then_the_turn_is_latched():
    controller = UTurnFeedbackController()
    controller.reset(_obs(), seed=0)
    near = np.array([[-3.0, -0.75, 0.0, 1.0]])
    np.testing.assert_allclose(controller.control(EV, near), [0.0, -1.0])  # −2 · 0.5, at the box
    slow = EV.copy()
    slow[3] = 0.2
    np.testing.assert_allclose(controller.control(slow, near), [0.0, -0.4])
    turn = controller.control(EV, np.zeros((0, 4)))  # the gap opens
    assert turn[0] > 0
    np.testing.assert_allclose(controller.control(EV, near), turn)  # committed: no more waiting
    controller.reset(_obs(), seed=0)
    np.testing.assert_allclose(controller.control(EV, near), [0.0, -1.0])


def test_the_tracking_law_by_hand():
    # Facing west at y = 0.7: reference −atan(1.4), error wrap(−atan(1.4) − π) = π − atan(1.4) > 0,
    # 2 · error = 4.4 rad/s, limited to v / R = 0.5 / 0.7; at the cruise speed a = 0.
    np.testing.assert_allclose(UTurnFeedbackController().track(EV), [0.5 / TURN_RADIUS, 0.0])
    # In the target lane, heading east, 0.1 m left of its centre and slow: a gentle right turn.
    state = np.array([4.0, -0.6, 0.0, 0.3])
    w = 2.0 * -math.atan(0.1)
    np.testing.assert_allclose(UTurnFeedbackController().track(state), [w, 2.0 * 0.2], rtol=1e-12)
    # Standing still: the turn-rate limit uses 0.05 m/s; the speed error saturates the box.
    state = np.array([2.0, 0.7, math.pi, 0.0])
    np.testing.assert_allclose(UTurnFeedbackController().track(state), [0.05 / TURN_RADIUS, 1.0])
    fast = np.array([4.0, -0.7, math.pi / 2, 3.0])  # heading north: turn right as hard as the box lets
    np.testing.assert_allclose(UTurnFeedbackController().track(fast), [EV_CONTROL_BOX.w_min, -1.0])
    # A faster cruise: the same slow state accelerates harder toward 0.6 m/s
    np.testing.assert_allclose(UTurnFeedbackController(cruise_speed=0.6).track(np.array([4.0, -0.7, 0.0, 0.3])),
                               [0.0, 2.0 * 0.3], atol=1e-12)
    for bad in (0.0, -1.0, 5.0):
        with pytest.raises(ValueError, match="cruise_speed"):
            UTurnFeedbackController(cruise_speed=bad)


def test_act_returns_the_control_and_its_preview():
    controller = UTurnFeedbackController(preview_steps=4)
    obs = _obs()
    obs["ego"] = np.array([4.0, -0.4, 0.2, 0.3])  # in the target lane, off its centre, slow
    controller.reset(obs, seed=0)
    action, record = controller.act(obs)
    np.testing.assert_allclose(action, UTurnFeedbackController().track(obs["ego"]))
    np.testing.assert_array_equal(record.executed_control, action)
    assert record.nominal_controls.shape == (4, 2) and record.nominal_states.shape == (5, 4)
    np.testing.assert_array_equal(record.nominal_states[0], obs["ego"])
    for k in range(4):
        np.testing.assert_array_equal(record.nominal_states[k + 1],
                                      unicycle_step(record.nominal_states[k], record.nominal_controls[k]))
        # The preview plays the tracking law from each previewed state.
        np.testing.assert_array_equal(record.nominal_controls[k],
                                      UTurnFeedbackController().track(record.nominal_states[k]))
    assert not np.allclose(record.nominal_controls[0], record.nominal_controls[3])
    assert record.candidate_states.shape == (0, 5, 4)
    assert record.info == {"turning": True} and record.timings["total"] >= 0
    with pytest.raises(ValueError, match="preview_steps"):
        UTurnFeedbackController(preview_steps=0)


def test_an_episode_against_cooperative_hvs_waits_then_succeeds():
    env = gymnasium.make("uturn-v0")
    try:
        obs, _ = env.reset(seed=0, options={"hv_modes": ["cooperative", "cooperative"]})
        controller = UTurnFeedbackController()
        controller.reset(obs, seed=0)
        waited, done = 0, False
        while not done:
            action, record = controller.act(obs)
            waited += not record.info["turning"]
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        assert waited > 10, "the front HV is within the gap time at the start"
        assert info["success"] and not info["collision"]
    finally:
        env.close()


def test_compiled_proposals_are_the_numpy_ones_in_float32():
    """The planner's jitted proposals run the same law and step as the numpy ones (one
    implementation over two array namespaces); only float32 rounding separates them."""
    from planners.scripted import jitted_uturn_proposals, uturn_proposals

    compiled = jitted_uturn_proposals(40, (0.5, 2.0))
    rng = np.random.default_rng(3)
    for _ in range(5):
        ego = np.array([rng.uniform(-4, 4), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi), rng.uniform(0, 4)])
        fast = np.asarray(compiled(ego))
        assert fast.dtype == np.float32 and fast.shape == (3, 40, 2)
        np.testing.assert_allclose(fast, uturn_proposals(ego, 40, (0.5, 2.0)), atol=1e-4)


def test_proposals_are_braking_then_the_turn_at_each_cruise_speed():
    from planners.scripted import law_rollout, uturn_proposals

    ego = np.array([2.0, 0.7, math.pi, 1.2])
    proposals = uturn_proposals(ego, 40, (0.5, 2.0))
    assert proposals.shape == (3, 40, 2)
    np.testing.assert_array_equal(proposals[0], law_rollout(UTurnFeedbackController.brake, ego, 40)[0])
    for sequence, cruise in zip(proposals[1:], (0.5, 2.0)):
        controls, states = UTurnFeedbackController(cruise_speed=cruise).track_rollout(ego, 40)
        np.testing.assert_array_equal(sequence, controls)
        assert abs(states[-1, 3] - cruise) < 0.05 and states[-1, 1] < 0  # turned, at its speed
    stopped = law_rollout(UTurnFeedbackController.brake, ego, 40)[1]
    assert stopped[-1, 3] < 0.01 and np.allclose(np.cos(stopped[:, 2]), -1.0)  # braked on the spot, facing west
