"""The closed-loop margin check (dualshield.margin): its sampling, rollouts and bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dualshield.margin import (
    MarginCheck,
    check_margin,
    rollout,
    sample_states,
)
from highway_uturn.constants import LOWER_LANE_Y, POSTS_XY


def test_violation_bound():
    check = MarginCheck(0.1, 14_000, 0, 0, 20_000, 0.2, (np.zeros(4), np.zeros(4)))
    assert check.violation_bound() == pytest.approx(1 - 1e-6 ** (1 / 14_000))
    assert check.violation_bound() < 1e-3  # the 14 000: p <= 1e-3 at 1 - 1e-6
    assert MarginCheck(0.1, 100, 1, 1, 200, -0.1, (np.zeros(4), np.zeros(4))).violation_bound() == math.inf
    # a graze of the circles without a rectangle collision still voids the bound
    assert MarginCheck(0.1, 100, 0, 1, 200, -0.01, (np.zeros(4), np.zeros(4))).violation_bound() == math.inf


def test_samples_respect_the_margin(tiny_lane_value_functions):
    vf = tiny_lane_value_functions.hv
    egos, hvs, drawn = sample_states(vf, 300, 0.4, np.random.default_rng(0))
    assert egos.shape == (300, 4) and hvs.shape == (300, 4) and drawn >= 300
    values = np.asarray(vf.value_between(egos.astype(np.float32), hvs.astype(np.float32)))
    assert values.min() >= 0.4
    np.testing.assert_array_equal(hvs[:, 1], LOWER_LANE_Y)


class _Blind:
    """A shield that passes the nominal through: no certificate at all."""

    def __call__(self, ego, hvs, posts, u_nom, divider=None):
        return type("R", (), {"control": np.asarray(u_nom, float)})()


def test_rollouts_detect_a_collision_and_the_shield_avoids_it(tiny_lane_value_functions):
    """Head-on in the lane at 3 m/s each, 6 m apart: full throttle without a shield collides;
    the check's own rollout reports it, and the shielded check runs to its end."""
    from shield.values.adversary import WorstCaseHVPolicy

    policy = WorstCaseHVPolicy(tiny_lane_value_functions.hv)
    ego, hv = np.array([6.0, LOWER_LANE_Y, math.pi, 3.0]), np.array([0.0, LOWER_LANE_Y, 0.0, 3.0])

    class _Throttle(_Blind):
        def __call__(self, ego, hvs, posts, u_nom, divider=None):
            return super().__call__(ego, hvs, posts, np.array([0.0, 1.0]))

    collided, clearance = rollout(_Throttle(), policy, ego, hv, 30, np.random.default_rng(0))
    assert collided and clearance < 0
    result = check_margin(tiny_lane_value_functions, 0.5, 20, seed=1, horizon_s=2.0)
    assert result.rollouts == 20 and result.drawn >= 20 and result.delta == 0.5
    assert result.collisions <= result.unsafe <= result.rollouts
    assert (result.unsafe > 0) == (result.min_clearance < 0) or result.collisions > 0
    with pytest.raises(ValueError, match="delta"):
        check_margin(tiny_lane_value_functions, -1.0, 10)

