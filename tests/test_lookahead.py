"""The lane DualShield's turn-or-wait choice (planners.lookahead): a plan is proposed only if
the backup-verified shield would accept its first steps along its own rollout."""

import math

import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, LOWER_LANE_Y, POSTS_XY
from planners.lookahead import acceptable_steps, choose_proposal
from shield.backup import BackupLibrary, BackupShield

SMALL_LIBRARY = BackupLibrary.braking(holds=50, lead_holds=(0, 3, 8), n_yaw_rates=5)
EGO = np.array([2.0, 0.7, math.pi, 0.5])  # in its lane (upper), driving west
FAST_HV = np.array([[-2.0, LOWER_LANE_Y, 0.0, 2.0]])  # in the target lane, closing in
RECKLESS = np.array([EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_max])  # turn into the HV's lane, full throttle


class StubShield:
    """Accepts a control while its yaw rate is at most ``w_limit``; counts the calls."""

    def __init__(self, w_limit: float) -> None:
        self.w_limit, self.calls, self.last_manoeuvre = w_limit, 0, 7

    def accepts(self, ego, hvs, posts, control, hint=None):
        self.calls += 1
        return (0 if hint is None else hint, 1.0) if control[0] <= self.w_limit else (None, -1.0)


def _plan(w: float, steps: int = 20) -> np.ndarray:
    return np.tile([w, 0.0], (steps, 1))


def test_a_careful_plan_is_acceptable_and_a_reckless_turn_is_not():
    shield = BackupShield(library=SMALL_LIBRARY)
    braking = np.tile([0.0, EV_CONTROL_BOX.a_min], (15, 1))
    assert acceptable_steps(shield, EGO, FAST_HV, POSTS_XY, braking) == 15
    turning = np.tile(RECKLESS, (15, 1))
    assert acceptable_steps(shield, EGO, FAST_HV, POSTS_XY, turning) < 15
    assert acceptable_steps(shield, EGO, FAST_HV, POSTS_XY, turning[:0]) == 0


def test_the_nominal_then_the_first_acceptable_turn_then_the_wait():
    wait = np.tile([0.0, -1.0], (20, 1))
    proposals = np.stack([wait, _plan(0.9), _plan(0.5), _plan(0.3)])
    control, source = choose_proposal(StubShield(1.0), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "nominal" and control[0] == 0.8
    control, source = choose_proposal(StubShield(0.6), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "turn" and control[0] == 0.5  # the first acceptable turn, not the gentlest
    control, source = choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "wait"
    np.testing.assert_array_equal(control, wait[0])
    # Without proposals the nominal goes to the shield as it is; the shield itself decides.
    control, source = choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), None, 10)
    assert source == "nominal" and control[0] == 0.8


def test_the_lookahead_stops_at_the_first_refusal_and_checks_at_most_steps():
    stub = StubShield(0.5)
    plan = np.concatenate([_plan(0.2, 4), _plan(0.9, 16)])
    assert acceptable_steps(stub, EGO, FAST_HV, POSTS_XY, plan) == 4 and stub.calls == 5
    stub.calls = 0
    choose_proposal(stub, EGO, FAST_HV, POSTS_XY, _plan(0.2), None, 3)
    assert stub.calls == 3
    with pytest.raises(ValueError, match="steps"):
        choose_proposal(stub, EGO, FAST_HV, POSTS_XY, _plan(0.2), None, 0)
