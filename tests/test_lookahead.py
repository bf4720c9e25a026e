"""The lane DualShield's turn-or-wait choice (planners.lookahead): a plan is proposed only if
the backup-verified shield accepts its first steps as one sequence, against every in-lane
motion of the HVs from now."""

import math

import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, LOWER_LANE_Y, POSTS_XY
from highway_uturn.kinematics import unicycle_step
from planners.lookahead import choose_proposal, committed
from planners.scripted import uturn_proposals
from shield.backup import BackupLibrary, BackupShield

SMALL_LIBRARY = BackupLibrary(np.concatenate([BackupLibrary.braking(holds=50, lead_holds=(0, 3, 8), n_yaw_rates=5).controls,
                                              BackupLibrary.running(holds=50, lead_holds=(0, 3, 8), n_yaw_rates=5).controls]))
EGO = np.array([2.0, 0.7, math.pi, 0.5])  # in its lane (upper), driving west
FAST_HV = np.array([[-2.0, LOWER_LANE_Y, 0.0, 2.0]])  # in the target lane, closing in
FAR_HV = np.array([[-9.0, LOWER_LANE_Y, 0.0, 0.5]])  # in the target lane, far and slow
RECKLESS = np.array([EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_max])  # turn into the HV's lane, full throttle


class StubShield:
    """Accepts a sequence while every yaw rate in it is at most ``w_limit``; counts the calls."""

    def __init__(self, w_limit: float) -> None:
        self.w_limit, self.calls, self.last_manoeuvre = w_limit, 0, 7

    def accepts(self, ego, hvs, posts, controls, hint=None):
        self.calls += 1
        controls = np.asarray(controls).reshape(-1, 2)
        return (0 if hint is None else hint, 1.0) if np.max(controls[:, 0]) <= self.w_limit else (None, -1.0)

    def stops_after(self, ego, hvs, posts, control):  # braking stays possible below half the limit
        return float(np.asarray(control).reshape(-1, 2)[:, 0].max()) <= self.w_limit / 2


def _plan(w: float, steps: int = 20) -> np.ndarray:
    return np.tile([w, 0.0], (steps, 1))


def test_a_careful_plan_is_committed_and_a_reckless_turn_is_not():
    shield = BackupShield(library=SMALL_LIBRARY)
    braking = np.tile([0.0, EV_CONTROL_BOX.a_min], (15, 1))
    assert committed(shield, EGO, FAST_HV, POSTS_XY, braking)
    assert not committed(shield, EGO, FAST_HV, POSTS_XY, np.tile(RECKLESS, (15, 1)))
    with pytest.raises(ValueError, match="at least one"):
        committed(shield, EGO, FAST_HV, POSTS_XY, braking[:0])


@pytest.mark.parametrize("hv_acceleration", [HV_CONTROL_BOX.a_min, 0.0, HV_CONTROL_BOX.a_max])
def test_a_committed_turn_is_accepted_step_by_step_whatever_the_hv_does(hv_acceleration):
    """The point of committing against the worst case: once the first k controls are
    committed, the shield accepts each of them in turn, however the in-lane HV drives."""
    shield = BackupShield(library=SMALL_LIBRARY)
    turn = uturn_proposals(EGO, 20, (3.0,))[1, :10]
    assert committed(shield, EGO, FAR_HV, POSTS_XY, turn)
    ego, hvs = EGO.copy(), FAR_HV.copy()
    for control in turn:
        assert shield.accepts(ego, hvs, POSTS_XY, control)[0] is not None
        ego = unicycle_step(ego, control)
        hvs = unicycle_step(hvs, np.array([[0.0, hv_acceleration]]), box=HV_CONTROL_BOX)


def test_the_nominal_then_the_first_committed_turn_then_the_wait():
    wait = np.tile([0.0, -1.0], (20, 1))
    proposals = np.stack([wait, _plan(0.9), _plan(0.5), _plan(0.3)])
    control, source = choose_proposal(StubShield(1.0), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "nominal" and control[0] == 0.8
    control, source = choose_proposal(StubShield(0.6), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "turn" and control[0] == 0.5  # the first committed turn, not the gentlest
    control, source = choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10)
    assert source == "wait"
    np.testing.assert_array_equal(control, wait[0])
    # Falling back on the nominal: the committed turn still comes first, then the nominal.
    control, source = choose_proposal(StubShield(0.6), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10, "nominal")
    assert source == "turn" and control[0] == 0.5
    control, source = choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10, "nominal")
    assert source == "nominal" and control[0] == 0.8
    # "stoppable": the nominal only while braking to rest stays verified after it.
    # The plans below turn harder later on, so that only their first control is stoppable.
    gentle_first, firm_first = (np.concatenate([_plan(w, 2), _plan(0.9, 18)]) for w in (0.2, 0.3))
    control, source = choose_proposal(StubShield(0.5), EGO, FAST_HV, POSTS_XY, gentle_first, proposals[:1], 10, "stoppable")
    assert source == "nominal" and control[0] == 0.2
    control, source = choose_proposal(StubShield(0.5), EGO, FAST_HV, POSTS_XY, firm_first, proposals[:1], 10, "stoppable")
    assert source == "wait"
    with pytest.raises(ValueError, match="fallback must be one of"):
        choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), proposals, 10, "brake")
    # Without proposals the nominal goes to the shield as it is; the shield itself decides.
    control, source = choose_proposal(StubShield(0.1), EGO, FAST_HV, POSTS_XY, _plan(0.8), None, 10)
    assert source == "nominal" and control[0] == 0.8


def test_only_the_first_steps_are_checked_in_one_call():
    stub = StubShield(0.5)
    late_turn = np.concatenate([_plan(0.2, 4), _plan(0.9, 16)])
    proposals = np.stack([np.tile([0.0, -1.0], (20, 1)), _plan(0.9)])
    control, source = choose_proposal(stub, EGO, FAST_HV, POSTS_XY, late_turn, proposals, 4)
    assert source == "nominal" and stub.calls == 1
    stub.calls = 0
    choose_proposal(stub, EGO, FAST_HV, POSTS_XY, late_turn, None, 4)
    assert stub.calls == 0  # nothing to choose between: no check
    assert not committed(stub, EGO, FAST_HV, POSTS_XY, late_turn[:5])
    with pytest.raises(ValueError, match="steps"):
        choose_proposal(stub, EGO, FAST_HV, POSTS_XY, _plan(0.2), None, 0)


def test_stops_after_tells_braking_to_rest_from_running_on():
    """``stops_after`` asks for a manoeuvre that ends at rest in the clear: an EV in its own lane
    can brake; one heading south through the opening in front of a fast HV can only run on."""
    shield = BackupShield(library=SMALL_LIBRARY)
    assert SMALL_LIBRARY.stops.sum() == len(BackupLibrary.braking(holds=50, lead_holds=(0, 3, 8), n_yaw_rates=5).controls)
    brake, throttle = np.array([0.0, EV_CONTROL_BOX.a_min]), np.array([0.0, EV_CONTROL_BOX.a_max])
    assert shield.stops_after(EGO, FAST_HV, POSTS_XY, brake)
    entering = np.array([1.0, 0.4, -1.5, 1.5])
    assert shield.accepts(entering, FAST_HV, POSTS_XY, throttle)[0] is not None
    assert not shield.stops_after(entering, FAST_HV, POSTS_XY, throttle)
