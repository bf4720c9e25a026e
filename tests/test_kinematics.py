"""The shared exact unicycle step against closed forms (highway_uturn.kinematics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn.constants import DT, EV_CONTROL_BOX, HV_CONTROL_BOX, SPEED_MAX, SPEED_MIN
from highway_uturn.kinematics import clip_control, effective_acceleration, unicycle_flow, unicycle_step, wrap_angle


def test_straight_line_with_acceleration_is_the_closed_form():
    state = np.array([1.0, -2.0, 0.3, 1.5])
    out = unicycle_step(state, np.array([0.0, 0.8]))
    distance = 1.5 * DT + 0.8 * DT**2 / 2
    np.testing.assert_allclose(out, [1.0 + distance * math.cos(0.3), -2.0 + distance * math.sin(0.3), 0.3, 1.5 + 0.08], atol=1e-14)


def test_constant_speed_turn_stays_on_its_circle():
    v, w = 0.5, math.pi / 3
    radius = v / w
    state = np.array([2.0, 0.7, math.pi, v])
    centre = state[:2] + radius * np.array([-math.sin(math.pi), math.cos(math.pi)])  # left of the heading
    for _ in range(30):
        state = unicycle_step(state, np.array([w, 0.0]))
        assert abs(np.linalg.norm(state[:2] - centre) - radius) < 1e-12
    assert state[2] == pytest.approx(wrap_angle(math.pi + 30 * w * DT), abs=1e-12)


def test_matches_fine_numerical_integration_when_turning_and_accelerating():
    state, control = np.array([0.0, 0.0, 1.0, 0.3]), np.array([0.9, -0.7])
    x = state.copy()
    n = 20000
    h = DT / n
    for _ in range(n):  # midpoint rule on the ODE
        mid = x + h / 2 * np.array([x[3] * math.cos(x[2]), x[3] * math.sin(x[2]), control[0], control[1]])
        x = x + h * np.array([mid[3] * math.cos(mid[2]), mid[3] * math.sin(mid[2]), control[0], control[1]])
    np.testing.assert_allclose(unicycle_step(state, control), x, atol=1e-9)


def test_small_yaw_rate_series_is_continuous_with_the_exact_branch():
    state = np.array([0.0, 0.0, 0.4, 2.0])
    below = unicycle_step(state, np.array([0.00999999, 0.5]))
    above = unicycle_step(state, np.array([0.01000001, 0.5]))
    np.testing.assert_allclose(below, above, atol=1e-8)


@pytest.mark.parametrize("speed, accel, expected", [(0.05, -1.0, SPEED_MIN), (3.95, 1.0, SPEED_MAX)])
def test_speed_bounds_are_hard_and_landed_on_exactly(speed, accel, expected):
    state = np.array([0.0, 0.0, 0.0, speed])
    out = unicycle_step(state, np.array([0.0, accel]))
    assert out[3] == pytest.approx(expected, abs=1e-15)
    a_eff = effective_acceleration(speed, accel)
    for t in np.linspace(0, DT, 11):  # inside the period as well
        assert SPEED_MIN - 1e-15 <= unicycle_flow(state, 0.0, a_eff, t)[3] <= SPEED_MAX + 1e-15


def test_controls_are_clipped_to_the_given_box():
    np.testing.assert_allclose(clip_control(np.array([5.0, -5.0]), EV_CONTROL_BOX), [math.pi / 3, -1.0])
    np.testing.assert_allclose(clip_control(np.array([-5.0, 5.0]), HV_CONTROL_BOX), [-math.pi / 18, 1.0])
    state = np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(
        unicycle_step(state, np.array([5.0, 0.0]), box=HV_CONTROL_BOX),
        unicycle_step(state, np.array([math.pi / 18, 0.0]), box=HV_CONTROL_BOX),
    )


def test_heading_is_wrapped_to_minus_pi_pi():
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    out = unicycle_step(np.array([0.0, 0.0, math.pi - 0.01, 1.0]), np.array([1.0, 0.0]))
    assert -math.pi <= out[2] < math.pi


def test_batched_steps_equal_single_steps():
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.normal(size=(50, 3)), rng.uniform(0, 4, 50)])
    controls = rng.uniform(-1.5, 1.5, size=(50, 2))
    batched = unicycle_step(states, controls)
    for state, control, out in zip(states, controls, batched):
        np.testing.assert_allclose(unicycle_step(state, control), out, rtol=0, atol=1e-15)
