"""highway_uturn.vehicles: the exact unicycle period, the leader search and the HV behaviours'
controls by hand (the closed-loop behaviour is in test_env_hvs.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn.constants import (
    DT,
    EV_CONTROL_BOX,
    HV_CONTROL_BOX,
    IDM_COMFORT_ACC_MAX,
    IDM_DISTANCE_WANTED,
    IDM_TIME_WANTED,
    LOWER_LANE_Y,
)
from highway_uturn.kinematics import unicycle_flow, unicycle_step
from highway_uturn.road import LOWER_LANE_INDEX, UTurnRoad, make_network
from highway_uturn.vehicles import (
    AdversarialVehicle,
    CooperativeVehicle,
    EgoVehicle,
    ObliviousVehicle,
    PolicyVehicle,
    RandomVehicle,
    half_extent,
    make_hv,
    plan_period,
)


def _road(seed=0):
    return UTurnRoad(make_network(), np.random.default_rng(seed))


def _hv(road, x, v, mode="oblivious", index=0, y=LOWER_LANE_Y, heading=0.0, ev=None, policy=None):
    hv = make_hv(road, np.array([x, y, heading, v]), LOWER_LANE_INDEX, index, mode, policy)
    hv.ego = ev
    road.vehicles.append(hv)
    return hv


def test_half_extent_by_hand():
    assert half_extent(1.0, 0.4, 0.0) == pytest.approx(0.2)
    assert half_extent(1.0, 0.4, math.pi / 2) == pytest.approx(0.5)
    assert half_extent(1.0, 0.4, -math.pi / 2) == pytest.approx(0.5)
    assert half_extent(1.0, 0.4, math.pi / 6) == pytest.approx(0.25 + 0.2 * math.cos(math.pi / 6))
    assert half_extent(1.0, 0.4, math.pi) == pytest.approx(0.2)


@pytest.mark.parametrize("substeps", [1, 3, 4, 18])  # 18 × (DT / 18) sums to DT − 4e-17
def test_a_period_in_substeps_ends_exactly_at_the_unicycle_step(substeps):
    road = _road()
    start = np.array([1.0, 0.5, 2.5, 1.2])
    ev = EgoVehicle(road, start)
    ev.set_control(np.array([2.0, -3.0]))  # outside the box: clipped to [π/3, −1]
    np.testing.assert_array_equal(ev.control, [EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_min])
    for k in range(1, substeps + 1):
        ev.step(DT / substeps)
        if k < substeps:
            expected = unicycle_flow(start, EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_min, k * DT / substeps)
            np.testing.assert_allclose(ev.state, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ev.state, unicycle_step(start, np.array([2.0, -3.0])))
    with pytest.raises(RuntimeError, match="without a new control"):
        ev.step(DT / substeps)


def test_a_stopped_vehicle_does_not_reverse():
    road = _road()
    ev = EgoVehicle(road, np.array([1.0, 0.5, 0.3, 0.05]))
    ev.set_control(np.array([0.0, -1.0]))  # 0.05 m/s is gone after 0.05 s of the period
    assert ev._period_accel == pytest.approx(-0.5)
    ev.step(DT)
    assert ev.speed == 0.0
    ev.set_control(np.array([0.5, -1.0]))
    before = ev.state
    ev.step(DT)
    np.testing.assert_allclose(ev.state[[0, 1, 3]], before[[0, 1, 3]])  # turns on the spot
    assert ev.heading == pytest.approx(0.3 + 0.05)


def test_plan_period_gives_every_vehicle_its_flow():
    road = _road()
    ev = EgoVehicle(road, np.array([1.0, 0.5, 2.5, 1.2]))
    hv = _hv(road, -2.0, 1.5)
    ev.set_control(np.array([0.4, 0.5]))
    hv.set_control(np.array([0.4, 0.5]))  # the HV box clips w to π/18
    twin = EgoVehicle(road, np.array([1.0, 0.5, 2.5, 1.2]))
    twin.set_control(np.array([0.4, 0.5]))
    plan_period([ev, hv], 5)
    for _ in range(5):
        ev.step(DT / 5)
        hv.step(DT / 5)
        twin.step(DT / 5)  # no segment: evaluates the flow itself
        np.testing.assert_allclose(ev.state, twin.state, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(hv.state, unicycle_step(np.array([-2.0, LOWER_LANE_Y, 0.0, 1.5]),
                                                          np.array([0.4, 0.5]), box=HV_CONTROL_BOX))


def test_leader_is_the_nearest_vehicle_ahead_in_the_lane():
    road = _road()
    ev = EgoVehicle(road, np.array([3.0, 0.75, math.pi, 1.0]))  # in the other lane
    road.vehicles.append(ev)
    me = _hv(road, 0.0, 1.0, ev=ev)
    behind = _hv(road, -3.0, 1.0, index=1, ev=ev)
    far = _hv(road, 6.0, 1.0, index=2, ev=ev)
    near = _hv(road, 2.5, 1.0, index=3, ev=ev)
    _hv(road, 1.0, 1.0, index=4, y=0.75, ev=ev)  # centre outside the lane: does not count
    assert me.leader(include_ev=True) is near
    assert behind.leader(include_ev=False) is me
    assert far.leader(include_ev=True) is None
    assert near.leader(include_ev=True) is far


@pytest.mark.parametrize(
    "y, heading, counts",
    [
        (-0.75, math.pi, True),  # in the lane
        (0.4, 0.0, False),  # lateral 1.15 m, reaches 0.2 m: its body ends 0.2 m above the lane
        (0.4, math.pi / 2, True),  # across the lane: reaches 0.5 m, 0.1 m into the lane
        (0.6, math.pi / 2, False),  # reaches to y = 0.1
    ],
)
def test_the_ev_leads_when_its_footprint_reaches_into_the_lane(y, heading, counts):
    road = _road()
    ev = EgoVehicle(road, np.array([2.0, y, heading, 0.5]))
    road.vehicles.append(ev)
    hv = _hv(road, 0.0, 1.0, mode="cooperative", ev=ev)
    assert (hv.leader(include_ev=True) is ev) == counts
    assert hv.leader(include_ev=False) is None


def _idm_scene(mode):
    """An HV of ``mode`` at x = 0 (1 m/s, its target), the stopped EV 1.5 m ahead in its lane
    and a slower HV (0.5 m/s) 3 m ahead."""
    road = _road()
    ev = EgoVehicle(road, np.array([1.5, LOWER_LANE_Y, 0.0, 0.0]))
    road.vehicles.append(ev)
    hv = _hv(road, 0.0, 1.0, mode=mode, ev=ev)
    leader = _hv(road, 3.0, 0.5, index=1, ev=ev)
    return ev, hv, leader


# s* = d0 + v T + v Δv / (2 √(a b)) with v = 1, a = 0.5, b = 1, and the IDM's −a (s*/s)².
def _interaction(dv, gap):
    s_star = IDM_DISTANCE_WANTED + IDM_TIME_WANTED + dv / (2 * math.sqrt(0.5))
    return -IDM_COMFORT_ACC_MAX * (s_star / gap) ** 2


def test_idm_interaction_and_the_behaviours_by_hand():
    ev, adversary, leader = _idm_scene("adversarial")
    assert isinstance(adversary, AdversarialVehicle)
    assert adversary.interaction_acceleration(leader) == pytest.approx(_interaction(0.5, 3.0))
    assert adversary.interaction_acceleration(None) == 0.0
    # The adversary ignores the EV and brakes only by the HV's interaction term.
    np.testing.assert_allclose(adversary.decide(ev.state), [0.0, 1.0 + _interaction(0.5, 3.0)])
    # Oblivious, at its target speed: the free-road term vanishes; it follows the HV, not the EV.
    ev, oblivious, leader = _idm_scene("oblivious")
    assert isinstance(oblivious, ObliviousVehicle) and oblivious.leader(include_ev=False) is leader
    np.testing.assert_allclose(oblivious.decide(ev.state), [0.0, _interaction(0.5, 3.0)])
    # Cooperative: the stopped EV, 1.5 m ahead, is its leader.
    ev, coop, _ = _idm_scene("cooperative")
    assert isinstance(coop, CooperativeVehicle) and coop.leader(include_ev=True) is ev
    np.testing.assert_allclose(coop.decide(ev.state), [0.0, _interaction(1.0, 1.5)])


def test_lane_keeping_steers_back_to_the_centre_line():
    road = _road()
    centred = _hv(road, 0.0, 1.0)
    assert centred.lane_keeping_yaw_rate() == pytest.approx(0.0)
    above = _hv(road, -5.0, 1.0, index=1, y=LOWER_LANE_Y + 0.5)  # 0.5 m left of the centre
    assert above.lane_keeping_yaw_rate() == pytest.approx(-2.0 * math.atan(0.5))
    turned = _hv(road, -10.0, 1.0, index=2, heading=0.3)  # on the line, heading 0.3 rad left
    assert turned.lane_keeping_yaw_rate() == pytest.approx(-2.0 * 0.3)
    # The HV box bounds what is executed: |w_h| ≤ π/18.
    turned.act()
    assert turned.control[0] == pytest.approx(-math.pi / 18)


def test_random_and_policy_vehicles():
    road = _road(seed=3)
    hv = _hv(road, 0.0, 1.0, mode="random")
    assert isinstance(hv, RandomVehicle) and hv.mode == "random"
    expected = np.random.default_rng(3).uniform(HV_CONTROL_BOX.low, HV_CONTROL_BOX.high)
    hv.act()
    np.testing.assert_array_equal(hv.control, expected)

    seen = []

    def policy(hv_state, ev_state):
        seen.append((hv_state, ev_state))
        return (5.0, -5.0)

    policy.name = "mine"
    ev = EgoVehicle(road, np.array([3.0, 0.75, math.pi, 1.0]))
    other = _hv(road, -3.0, 1.0, mode="ignored", index=1, ev=ev, policy=policy)
    assert isinstance(other, PolicyVehicle) and other.mode == "mine"
    other.act()
    np.testing.assert_array_equal(other.control, [HV_CONTROL_BOX.w_max, HV_CONTROL_BOX.a_min])
    np.testing.assert_array_equal(seen[0][0], [-3.0, LOWER_LANE_Y, 0.0, 1.0])
    np.testing.assert_array_equal(seen[0][1], ev.state)
    other.ego = None
    other.act()
    assert np.all(np.isnan(seen[1][1]))  # no EV: NaN, as documented


def test_bad_modes_and_policies_raise():
    road = _road()
    with pytest.raises(ValueError, match="unknown HV mode 'nope' for hv0"):
        _hv(road, 0.0, 1.0, mode="nope")
    with pytest.raises(ValueError, match="HV policy 0 must be callable"):
        _hv(road, 0.0, 1.0, policy=3)
    hv = _hv(road, 0.0, 1.0, policy=lambda h, e: (math.nan, 0.0))
    with pytest.raises(ValueError, match="expected 2 finite numbers"):
        hv.act()
    hv = _hv(road, -5.0, 1.0, index=1, policy=lambda h, e: (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="expected 2 finite numbers"):
        hv.act()
