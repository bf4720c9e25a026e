"""highway_uturn.spaces: action validation, the physical and normalised action maps, and the
observation's spaces and arrays (on a stand-in environment: the types need only a few attributes)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, OBS_POSITION_BOUND, POSTS_XY, SPEED_MAX, SPEED_MIN
from highway_uturn.road import LOWER_LANE_INDEX, UTurnRoad, make_network
from highway_uturn.spaces import UnicycleAction, UTurnObservation, validate_action
from highway_uturn.vehicles import EgoVehicle, make_hv

W_MAX = math.pi / 3


def _env(n_hvs=2):
    road = UTurnRoad(make_network(), np.random.default_rng(0))
    ev = EgoVehicle(road, np.array([2.0, 0.7, math.pi, 0.5]))
    hvs = [make_hv(road, np.array([-2.0 - 3 * i, -0.75, 0.1 * i, 1.0 + i]), LOWER_LANE_INDEX, i, "oblivious")
           for i in range(n_hvs)]
    return SimpleNamespace(hv_count=n_hvs, hvs=hvs, vehicle=ev, divider=np.zeros((0, 2, 2)))


def test_validate_action_accepts_two_finite_numbers():
    out = validate_action([1, -0.5])
    assert out.dtype == float and out.shape == (2,)
    np.testing.assert_array_equal(out, [1.0, -0.5])
    np.testing.assert_array_equal(validate_action(np.array([3.0, 4.0], np.float32)), [3.0, 4.0])


@pytest.mark.parametrize(
    "action, words",
    [
        ("ab", "2 numbers"),
        ([1.0, "x"], "2 numbers"),
        (None, "shape"),  # np.asarray(None, float) is a 0-d NaN
        ([1.0], r"shape \(2,\)"),
        ([[1.0, 2.0]], r"got shape \(1, 2\)"),
        ([1.0, math.nan], "finite"),
        ([math.inf, 0.0], "finite"),
    ],
)
def test_validate_action_rejects(action, words):
    with pytest.raises(ValueError, match=words):
        validate_action(action)


def test_physical_actions_are_clipped_to_the_box():
    action = UnicycleAction(_env())
    assert action.space().shape == (2,)
    np.testing.assert_array_equal(action.space().low, EV_CONTROL_BOX.low)
    np.testing.assert_array_equal(action.space().high, EV_CONTROL_BOX.high)
    np.testing.assert_allclose(action.to_control([0.5, -0.25]), [0.5, -0.25])
    np.testing.assert_allclose(action.to_control([5.0, -3.0]), [W_MAX, -1.0])
    np.testing.assert_allclose(action.to_control([-5.0, 3.0]), [-W_MAX, 1.0])


def test_normalised_actions_map_linearly_onto_the_box():
    action = UnicycleAction(_env(), normalized=True)
    np.testing.assert_array_equal(action.space().low, [-1.0, -1.0])
    np.testing.assert_array_equal(action.space().high, [1.0, 1.0])
    np.testing.assert_allclose(action.to_control([1.0, -1.0]), [W_MAX, -1.0])
    np.testing.assert_allclose(action.to_control([0.0, 0.0]), [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(action.to_control([0.5, -0.25]), [W_MAX / 2, -0.25])
    np.testing.assert_allclose(action.to_control([-0.5, 0.75]), [-W_MAX / 2, 0.75])
    np.testing.assert_allclose(action.to_control([3.0, -7.0]), [W_MAX, -1.0])  # clipped first


def test_act_hands_the_clipped_control_to_the_ev():
    env = _env()
    action = UnicycleAction(env)
    action.act([9.0, 0.5])
    np.testing.assert_allclose(action.last_control, [W_MAX, 0.5])
    np.testing.assert_allclose(env.vehicle.control, [W_MAX, 0.5])
    assert action.vehicle_class is EgoVehicle


@pytest.mark.parametrize("n_hvs", [0, 2, 3])
def test_observation_space_and_arrays(n_hvs):
    env = _env(n_hvs)
    observation = UTurnObservation(env)
    space = observation.space()
    assert set(space.spaces) == {"ego", "hvs", "posts", "divider"}
    assert space["ego"].shape == (4,) and space["hvs"].shape == (n_hvs, 4) and space["posts"].shape == POSTS_XY.shape
    bound = OBS_POSITION_BOUND
    np.testing.assert_array_equal(space["ego"].low, [-bound, -bound, -math.pi, SPEED_MIN])
    np.testing.assert_array_equal(space["ego"].high, [bound, bound, math.pi, SPEED_MAX])
    np.testing.assert_array_equal(space["hvs"].low, np.tile(space["ego"].low, (n_hvs, 1)))
    obs = observation.observe()
    np.testing.assert_array_equal(obs["ego"], [2.0, 0.7, math.pi, 0.5])
    expected = np.array([[-2.0 - 3 * i, -0.75, 0.1 * i, 1.0 + i] for i in range(n_hvs)]).reshape(n_hvs, 4)
    np.testing.assert_array_equal(obs["hvs"], expected, strict=True)
    np.testing.assert_array_equal(obs["posts"], POSTS_XY)
    assert all(v.dtype == np.float64 for v in obs.values())
    obs["posts"][0, 0] = 99.0  # a copy: the scenario's posts are unchanged
    assert POSTS_XY[0, 0] != 99.0
