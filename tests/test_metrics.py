"""The evaluation metrics on hand-made trajectories."""

import math

import numpy as np
import pytest

from dualshield.metrics import format_table, mean_jerk, success_and_completion_time, table_row, trial_metrics
from highway_uturn.constants import DT, GOAL_STATE


def _trajectory(in_target_steps: list[bool]) -> np.ndarray:
    """EV states that are in the target state exactly where the flags say."""
    good = np.array(GOAL_STATE, dtype=float)
    bad = good.copy()
    bad[1] = 0.7  # upper lane
    return np.array([good if flag else bad for flag in in_target_steps])


def test_success_onset_is_the_start_of_the_first_five_step_hold():
    flags = [False, True, True, False, True, True, True, True, True, True]
    success, t = success_and_completion_time(_trajectory(flags), collision=False)
    assert success
    assert t == pytest.approx(4 * DT)


def test_four_steps_in_target_is_not_a_success():
    success, t = success_and_completion_time(_trajectory([False] + [True] * 4 + [False]), collision=False)
    assert not success and math.isnan(t)


def test_collision_cancels_success():
    success, t = success_and_completion_time(_trajectory([True] * 8), collision=True)
    assert not success and math.isnan(t)


def test_target_state_tolerances():
    base = np.tile(GOAL_STATE, (6, 1)).astype(float)
    for column, value, expected in [
        (1, GOAL_STATE[1] + 0.19, True),
        (1, GOAL_STATE[1] - 0.21, False),
        (2, math.pi / 3 - 1e-3, True),
        (2, -math.pi / 3 - 1e-2, False),
        (2, 2 * math.pi, True),  # heading error is wrapped
        (3, 0.19, False),
    ]:
        states = base.copy()
        states[:, column] = value
        assert success_and_completion_time(states, collision=False)[0] is expected, (column, value)


def test_jerk_of_a_constant_and_of_an_alternating_acceleration():
    constant = np.column_stack([np.zeros(10), np.full(10, 0.5)])
    assert mean_jerk(constant) == 0.0
    alternating = np.column_stack([np.zeros(5), [1.0, -1.0, 1.0, -1.0, 1.0]])
    assert mean_jerk(alternating) == pytest.approx(2.0 / DT)


def test_trial_metrics_takes_the_minimum_clearance_over_steps_and_objects():
    states = _trajectory([False] * 3 + [True] * 6)
    actions = np.zeros((8, 2))
    clearance = np.full((9, 3), 2.0)
    clearance[4, 2] = 0.12
    footprint = clearance - 0.05
    metrics = trial_metrics(states, actions, clearance, footprint, False, None, np.full(8, 0.01))
    assert metrics.min_clearance_paper == pytest.approx(0.12)
    assert metrics.min_clearance_footprint == pytest.approx(0.07)
    assert metrics.success and metrics.completion_time == pytest.approx(3 * DT)
    assert metrics.planning_time_mean == pytest.approx(0.01)


def test_table_row_and_markdown():
    trials = [
        dict(success=True, collision=False, completion_time=4.0, min_clearance_paper=0.3,
             min_clearance_footprint=0.2, jerk=2.0, planning_time_mean=0.1),
        dict(success=False, collision=True, completion_time=float("nan"), min_clearance_paper=-0.1,
             min_clearance_footprint=-0.2, jerk=4.0, planning_time_mean=0.3),
    ]
    row = table_row("dualshield", trials)
    assert row.success_rate == 50.0 and row.collision_rate == 50.0
    assert row.min_clearance == pytest.approx(0.1)
    assert row.completion_time == pytest.approx(4.0)
    assert row.jerk == pytest.approx(3.0) and row.planning_time == pytest.approx(0.2)
    text = format_table([row])
    assert "| dualshield | 50% | 50% | 0.10 | 4.00 | 3.00 | 0.200 | 2 |" in text


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="ev_states"):
        success_and_completion_time(np.zeros((5, 3)), collision=False)
    with pytest.raises(ValueError, match="no trials"):
        table_row("x", [])
