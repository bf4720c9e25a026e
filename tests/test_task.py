"""The paper's success criterion on hand-made trajectories (highway_uturn.task)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn.constants import DT, GOAL_STATE, VEHICLE_LENGTH, VEHICLE_WIDTH, Y_MAX, Y_MIN
from highway_uturn.task import completion_time, in_target_state, off_road, success_onset


def test_target_state_tolerances():
    good = np.array([5.0, -0.7, 0.0, 0.5])
    assert in_target_state(good)
    assert in_target_state(good + [100.0, 0.19, 0.0, 0.0])  # no penalty on px
    assert not in_target_state(good + [0.0, 0.21, 0.0, 0.0])
    assert in_target_state(good + [0.0, 0.0, math.pi / 3 - 1e-9, 0.0])
    assert not in_target_state(good + [0.0, 0.0, math.pi / 3 + 1e-3, 0.0])
    assert in_target_state(np.array([0.0, -0.7, 2 * math.pi, 0.5]))  # heading error is wrapped
    assert not in_target_state(np.array([0.0, -0.7, 0.0, 0.19]))


def test_onset_needs_five_consecutive_steps():
    flags = [False, True, True, True, True, False, True, True, True, True, True, True]
    assert success_onset(flags) == 6
    assert completion_time(success_onset(flags)) == pytest.approx(6 * DT)
    assert success_onset([True] * 4) is None
    assert math.isnan(completion_time(None))


def test_trajectory_that_merges_succeeds_at_its_onset():
    ys = np.concatenate([np.linspace(0.7, -0.7, 30), np.full(20, -0.7)])
    heading = np.concatenate([np.linspace(math.pi, 2 * math.pi, 30), np.zeros(20)])
    states = np.column_stack([np.zeros(50), ys, heading, np.full(50, GOAL_STATE[3])])
    flags = in_target_state(states)
    onset = success_onset(flags)
    assert onset is not None and flags[onset] and not flags[onset - 1]
    assert all(flags[onset : onset + 5])


def test_hold_steps_must_be_positive():
    with pytest.raises(ValueError):
        success_onset([True], hold_steps=0)


def test_off_road_is_any_corner_of_the_rectangle_beyond_the_road():
    facing_west = Y_MAX - VEHICLE_WIDTH / 2  # the long side along the edge, touching it
    states = np.array([
        [0.0, facing_west - 1e-6, math.pi, 1.0],
        [0.0, facing_west + 1e-6, math.pi, 1.0],
        [0.0, Y_MIN + VEHICLE_WIDTH / 2 + 0.01, math.pi / 2, 1.0],  # facing north: the length reaches down
        [0.0, Y_MIN + VEHICLE_LENGTH / 2 + 0.01, -math.pi / 2, 1.0],
    ])
    assert off_road(states).tolist() == [False, True, True, False]
    assert off_road(states[0]).shape == ()
