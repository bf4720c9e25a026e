"""uturn-v0: registration, API, dynamics, determinism, episodes, collisions, info and reward."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import highway_uturn
from highway_uturn.constants import (
    DIVIDER_MODES,
    FOOTPRINT_POST_RADIUS,
    DT,
    EPISODE_STEPS,
    EV_CONTROL_BOX,
    EV_INITIAL_STATE,
    HV_CONTROL_BOX,
    HV_COUNT,
    HV_MODES_PAPER,
    HV_SPEED_RANGE,
    HV_X_RANGES,
    LOWER_LANE_Y,
    POSTS_XY,
)
from highway_uturn.geometry import divider_clearance_footprint, divider_segments, post_clearance_footprint
from highway_uturn.kinematics import unicycle_step, wrap_angle
from highway_uturn.task import completion_time, in_target_state, success_onset

FAR = {"hv_x": [-60.0, -70.0]}  # HVs that never reach the scene in 10 s

INFO_KEYS = {
    "step", "collision", "collided_with", "clearance_hv_paper", "clearance_hv_footprint",
    "clearance_post_paper", "clearance_post_footprint", "in_target_state", "success",
    "completion_time", "hv_modes", "ev_state", "hv_states",
}  # fmt: skip


def make(**config):
    return gymnasium.make("uturn-v0", render_mode="rgb_array", config=config).unwrapped


@pytest.fixture
def env():
    env = make()
    yield env
    env.close()


_IMPORTS_SCRIPT = """
import json, os, sys
import gymnasium, highway_env, pygame  # their own import-time settings are theirs
before = dict(os.environ)
import highway_uturn.rendering, highway_uturn.spaces, highway_uturn.task, highway_uturn.vehicles
one_way = "highway_uturn.env" not in sys.modules
import highway_uturn.env
print(json.dumps({"one_way": one_way, "environ_changed": sorted(set(os.environ.items()) ^ set(before.items()))}))
"""


def test_the_world_imports_one_way_and_leaves_the_environment_alone():
    # A fresh interpreter: this one has imported everything already.
    done = subprocess.run([sys.executable, "-c", _IMPORTS_SCRIPT], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["one_way"], "rendering, spaces, task or vehicles imported highway_uturn.env"
    assert report["environ_changed"] == []


def test_registration_is_idempotent():
    highway_uturn.register_envs()
    highway_uturn.register_envs()
    assert "uturn-v0" in gymnasium.registry


@pytest.mark.parametrize("normalized", [False, True])
def test_check_env_passes_without_our_warnings(normalized):
    env = gymnasium.make("uturn-v0", render_mode="rgb_array", config={"action": {"normalized": normalized}})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    messages = [str(w.message) for w in caught]
    if not normalized:
        # The physical action box [-π/3, π/3] × [-1, 1] is the requirement; gymnasium
        # recommends a normalised one, which config action.normalized provides.
        expected = [m for m in messages if "symmetric and normalized space" in m]
        assert len(expected) == 1
        messages = [m for m in messages if m not in expected]
    assert messages == []
    env.close()


def test_an_unknown_config_key_is_a_one_line_error_naming_it_and_the_known_ones():
    with pytest.raises(ValueError) as caught:
        gymnasium.make("uturn-v0", config={"episode_stepz": 5})
    message = str(caught.value)
    assert "\n" not in message and "unknown config key(s) 'episode_stepz'" in message
    assert "known: action, " in message and "episode_steps" in message and "simulation_frequency" in message


def test_every_way_in_of_a_config_refuses_unknown_keys_and_changes_nothing(env):
    with pytest.raises(ValueError, match="unknown config key.*'bogus'"):
        env.configure({"bogus": 1, "episode_steps": 7})
    assert "bogus" not in env.config and env.config["episode_steps"] == EPISODE_STEPS
    with pytest.raises(ValueError, match="unknown config key.*'bogus'"):
        env.reset(seed=0, options={"config": {"bogus": 1}})
    env.config["bogus"] = 1  # edited in place: found at the next reset
    with pytest.raises(ValueError, match="unknown config key.*'bogus'"):
        env.reset(seed=0)
    del env.config["bogus"]
    env.configure({"episode_steps": 7, "action": {"type": "UnicycleAction", "normalized": True}})
    env.reset(seed=0)
    assert env.config["episode_steps"] == 7 and env.action_type.normalized


@pytest.mark.parametrize(
    "config, words",
    [({"episode_steps": -5}, "episode_steps must be an integer >= 1, got -5"),
     ({"episode_steps": 0}, "episode_steps must be an integer >= 1, got 0"),
     ({"episode_steps": 2.5}, "episode_steps must be an integer"), ({"episode_steps": True}, "episode_steps"),
     ({"collision_reward": math.nan}, "collision_reward must be a finite number"),
     ({"screen_width": 0}, "screen_width must be an integer >= 1"), ({"scaling": -1.0}, "scaling must be"),
     ({"simulation_frequency": 25}, "multiple of policy_frequency"), ({"policy_frequency": 5}, "policy_frequency")],
)  # fmt: skip
def test_config_values_out_of_their_domain_are_refused(env, config, words):
    with pytest.raises(ValueError, match=words):
        gymnasium.make("uturn-v0", config=config)
    with pytest.raises(ValueError, match=words):
        env.configure(config)
    with pytest.raises(ValueError, match=words):
        env.reset(seed=0, options={"config": config})


def test_numpy_integers_are_integers_for_episode_steps():
    env = make(episode_steps=np.int64(2))
    env.reset(seed=0, options=FAR)
    env.step([0.0, 0.0])
    assert env.step([0.0, 0.0])[3]
    env.close()


@pytest.mark.parametrize("mode", ["human", "rgb_array_list", "ansi"])
def test_render_modes_other_than_rgb_array_are_refused(mode):
    with pytest.raises(ValueError, match=f"render_mode '{mode}' is not supported.*offscreen only.*rgb_array"):
        gymnasium.make("uturn-v0", render_mode=mode)
    from highway_uturn.env import UTurnEnv

    with pytest.raises(ValueError, match="offscreen only"):
        UTurnEnv(render_mode=mode)


def test_spaces_and_first_observation(env):
    obs, info = env.reset(seed=3)
    assert env.action_space.low.tolist() == list(EV_CONTROL_BOX.low)
    assert env.action_space.high.tolist() == list(EV_CONTROL_BOX.high)
    assert set(obs) == {"ego", "hvs", "posts", "divider"}
    assert obs["ego"].shape == (4,) and obs["hvs"].shape == (HV_COUNT, 4) and obs["posts"].shape == (20, 2)
    assert obs["divider"].shape == (2, 2, 2)  # the default world: each post row joined by one wall
    assert all(a.dtype == np.float64 for a in obs.values())
    assert obs in env.observation_space
    expected_ev = EV_INITIAL_STATE.copy()
    expected_ev[2] = wrap_angle(expected_ev[2])
    np.testing.assert_array_equal(obs["ego"], expected_ev)
    assert obs["ego"][2] == -math.pi  # wrapped to [-π, π)
    np.testing.assert_array_equal(obs["posts"], POSTS_XY)
    hvs = obs["hvs"]
    np.testing.assert_array_equal(hvs[:, 1], LOWER_LANE_Y)
    np.testing.assert_array_equal(hvs[:, 2], 0.0)
    for (low, high), x, v in zip(HV_X_RANGES, hvs[:, 0], hvs[:, 3]):
        assert low <= x <= high and HV_SPEED_RANGE[0] <= v <= HV_SPEED_RANGE[1]
    assert set(info["hv_modes"]) <= set(HV_MODES_PAPER)
    assert INFO_KEYS <= set(info)


def test_ev_and_hvs_move_exactly_by_the_shared_unicycle_step(env):
    rng = np.random.default_rng(1)
    for modes in (["cooperative", "adversarial"], ["oblivious", "random"]):
        obs, _ = env.reset(seed=5, options={"hv_modes": modes})
        for _ in range(60):
            action = rng.uniform(-1.5, 1.5, size=2)  # partly out of range: clipped
            new, _, terminated, _, info = env.step(action)
            np.testing.assert_array_equal(new["ego"], unicycle_step(obs["ego"], action))
            for before, after, control in zip(obs["hvs"], new["hvs"], info["hv_controls"]):
                np.testing.assert_array_equal(after, unicycle_step(before, control, box=HV_CONTROL_BOX))
            obs = new
            if terminated:
                break


def test_out_of_range_actions_are_clipped(env):
    obs, _ = env.reset(seed=0, options=FAR)
    new, *_, info = env.step([10.0, -10.0])
    np.testing.assert_array_equal(info["control"], [math.pi / 3, -1.0])
    np.testing.assert_array_equal(new["ego"], unicycle_step(obs["ego"], np.array([math.pi / 3, -1.0])))


@pytest.mark.parametrize(
    "action, words",
    [([np.nan, 0.0], "finite"), ([0.0, np.inf], "finite"), ([0.0, 0.0, 0.0], "shape"),
     ([[0.0, 0.0]], "shape"), ("go", "2 numbers"), (None, "shape")],
)  # fmt: skip
def test_bad_actions_raise_value_error_and_change_nothing(env, action, words):
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=words):
        env.step(action)
    assert env.step_count == 0
    np.testing.assert_array_equal(env.vehicle.state, obs["ego"])


def test_normalized_actions_map_onto_the_box():
    env = make(action={"normalized": True})
    obs, _ = env.reset(seed=0, options=FAR)
    new, *_, info = env.step([1.0, -0.5])
    np.testing.assert_allclose(info["control"], [math.pi / 3, -0.5])
    np.testing.assert_array_equal(new["ego"], unicycle_step(obs["ego"], info["control"]))


def _episode(env, seed, options, actions):
    out = [env.reset(seed=seed, options=options)]
    for action in actions:
        out.append(env.step(action))
        if out[-1][2] or out[-1][3]:
            break
    return out


def _assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b)
    else:
        assert a == b


def test_same_seed_and_options_give_the_same_episode_bit_for_bit():
    actions = np.random.default_rng(2).uniform(-1, 1, size=(EPISODE_STEPS, 2))
    options = {"hv_modes": ["random", "cooperative"]}
    first = _episode(make(), 11, options, actions)
    second = _episode(make(), 11, options, actions)
    _assert_same(first, second)
    other = _episode(make(), 12, options, actions)
    assert not np.array_equal(first[0][0]["hvs"], other[0][0]["hvs"])


def test_options_fix_the_scenario_and_leave_the_other_draws_alone(env):
    drawn, info = env.reset(seed=21)
    fixed, fixed_info = env.reset(seed=21, options={"hv_speeds": [0.7, 1.9]})
    np.testing.assert_array_equal(fixed["hvs"][:, 3], [0.7, 1.9])
    np.testing.assert_array_equal(fixed["hvs"][:, 0], drawn["hvs"][:, 0])
    assert fixed_info["hv_modes"] == info["hv_modes"]
    obs, info = env.reset(seed=99, options={"hv_x": [-2.0, -7.5], "hv_modes": ["adversarial", "oblivious"]})
    np.testing.assert_array_equal(obs["hvs"][:, 0], [-2.0, -7.5])
    assert info["hv_modes"] == ("adversarial", "oblivious")
    config_env = make(hv_modes=["random", "random"])
    assert config_env.reset(seed=0)[1]["hv_modes"] == ("random", "random")


@pytest.mark.parametrize(
    "options, words",
    [({"hv_speeds": [1.0]}, "shape"), ({"hv_speeds": [1.0, 9.0]}, "lie in"), ({"hv_x": [0.0, np.nan]}, "finite"),
     ({"hv_x": [-3.0, -3.5]}, "apart"), ({"hv_modes": ["polite", "oblivious"]}, "unknown HV mode"),
     ({"hv_modes": "oblivious"}, "sequence"), ({"hv_policies": [1, None]}, "callable"), ({"speeds": [1, 1]}, "unknown")],
)  # fmt: skip
def test_bad_options_raise_value_error(env, options, words):
    with pytest.raises(ValueError, match=words):
        env.reset(seed=0, options=options)


def test_truncation_after_exactly_episode_steps(env):
    env.reset(seed=0, options=FAR)
    for step in range(1, EPISODE_STEPS + 1):
        _, _, terminated, truncated, info = env.step([0.0, 0.0])
        assert info["step"] == step and not terminated
        assert truncated == (step == EPISODE_STEPS)


def test_collision_with_a_post_is_found_when_the_rectangle_reaches_the_circle(env):
    # EV heading south at 1 m/s towards the post at (3, 0): its front edge (y = py - 0.5)
    # reaches the post's top (y = 0.1) after 0.35 s, i.e. during step 4.
    env.reset(seed=0, options={**FAR, "ev_state": [3.0, 0.95, -math.pi / 2, 1.0]})
    for step in range(1, 4):
        _, _, terminated, _, info = env.step([0.0, 0.0])
        assert not terminated and not info["collision"] and info["collided_with"] is None
    _, reward, terminated, truncated, info = env.step([0.0, 0.0])
    assert terminated and not truncated
    assert info["collision"] and info["collided_with"] == "post10"
    assert POSTS_XY[10].tolist() == [3.0, 0.0]
    assert info["rewards"]["collision"] < 0 and reward < 0
    assert info["clearance_post_footprint"][10] < 0


def test_collision_with_an_oblivious_hv_that_does_not_brake(env):
    options = {"ev_state": [0.0, LOWER_LANE_Y, 0.0, 0.0], "hv_x": [-3.0, -40.0], "hv_speeds": [2.0, 1.0],
               "hv_modes": ["oblivious", "oblivious"]}  # fmt: skip
    env.reset(seed=0, options=options)
    for _ in range(EPISODE_STEPS):
        obs, _, terminated, _, info = env.step([0.0, -1.0])
        if terminated:
            break
    assert info["collided_with"] == "hv0"
    hv_front, ev_rear = obs["hvs"][0, 0] + 0.5, obs["ego"][0] - 0.5
    assert 0.0 <= hv_front - ev_rear < 2.0 * DT + 1e-9  # found within the step of contact


def test_success_and_completion_time_follow_the_papers_criterion(env):
    # Start already in the lower lane, heading east: in the target state from step 0.
    env.reset(seed=0, options={**FAR, "ev_state": [2.0, -0.7, 0.0, 0.5]})
    flags = [True]
    for step in range(1, 8):
        _, _, _, _, info = env.step([0.0, 0.0])
        flags.append(bool(in_target_state(info["ev_state"])))
        assert info["in_target_state"] == flags[-1]
        assert info["success"] == (step >= 4)
        if step < 4:
            assert info["completion_time"] is None
    assert info["completion_time"] == completion_time(success_onset(flags)) == 0.0


def test_info_has_the_agreed_keys_and_shapes(env):
    env.reset(seed=4)
    *_, info = env.step([0.1, 0.1])
    assert INFO_KEYS <= set(info)
    assert isinstance(info["step"], int) and isinstance(info["collision"], bool)
    assert info["clearance_hv_paper"].shape == info["clearance_hv_footprint"].shape == (HV_COUNT,)
    assert info["clearance_post_paper"].shape == info["clearance_post_footprint"].shape == (20,)
    assert info["ev_state"].shape == (4,) and info["hv_states"].shape == (HV_COUNT, 4)
    assert isinstance(info["hv_modes"], tuple) and len(info["hv_modes"]) == HV_COUNT
    assert info["completion_time"] is None  # no success yet
    distance = np.linalg.norm(info["hv_states"][:, :2] - info["ev_state"][:2], axis=1)
    np.testing.assert_allclose(info["clearance_hv_paper"], distance - 0.6)


def test_reward_is_the_sum_of_its_documented_parts(env):
    env.reset(seed=0, options=FAR)
    total = 0.0
    for _ in range(EPISODE_STEPS):
        _, reward, terminated, truncated, info = env.step([0.0, 0.0])
        assert reward == pytest.approx(sum(info["rewards"].values()))
        total += info["rewards"]["progress"]
        if terminated or truncated:
            break
    # Driving straight west: progress is the change of the shaping potential, 0 in sum.
    assert total == pytest.approx(0.0, abs=1e-12)
    env.reset(seed=0, options={**FAR, "ev_state": [5.0, 1.4, math.pi, 0.5]})
    *_, info = env.step([0.0, 0.0])
    assert info["off_road"] and info["rewards"]["off_road"] < 0


# --- the divider ---------------------------------------------------------------------


def _drive_south(x: float, divider: str, steps: int = 20) -> dict:
    """The EV starts in the upper lane at ``x`` heading south at 1 m/s and holds its control;
    the HVs far west. Returns the last step's info."""
    env = gymnasium.make("uturn-v0", config={"divider": divider})
    try:
        env.reset(seed=0, options={"ev_state": [x, 0.7, -math.pi / 2, 1.0], "hv_x": [-8.0, -12.0]})
        for _ in range(steps):
            _, _, terminated, _, info = env.step([0.0, 0.0])
            if terminated:
                break
        return info
    finally:
        env.close()


def test_the_solid_divider_leaves_only_the_opening():
    """Across y = 0 between two posts (x = -1.5 m) the EV hits the divider in the solid world
    and passes in the permissive one; through the opening it passes in both."""
    env = gymnasium.make("uturn-v0", config={"divider": "solid"})
    try:
        obs, _ = env.reset(seed=0)
        np.testing.assert_array_equal(obs["divider"], divider_segments(POSTS_XY))
        assert obs in env.observation_space
        check_env(env.unwrapped)
    finally:
        env.close()
    crossed = _drive_south(-1.5, "solid")
    assert crossed["collision"] and crossed["collided_with"] == "divider"
    assert crossed["clearance_divider_footprint"].shape == (2,) and crossed["clearance_divider_footprint"].min() < 0
    permissive = _drive_south(-1.5, "posts")
    assert not permissive["collision"] and permissive["clearance_divider_footprint"].shape == (0,)
    for divider in DIVIDER_MODES:
        through = _drive_south(1.5, divider)
        assert not through["collision"], divider
        assert np.all(through["clearance_divider_footprint"] > 0.9)


def test_the_divider_joins_each_row_of_posts():
    walls = divider_segments(POSTS_XY)
    np.testing.assert_allclose(walls, [[[-9.0, 0.0], [0.0, 0.0]], [[3.0, 0.0], [12.0, 0.0]]])
    assert divider_segments(np.array([[0.0, 0.0], [2.5, 0.0], [3.5, 0.0]])).tolist() == [[[2.5, 0.0], [3.5, 0.0]]]
    # Each circle's clearance is to its nearest point of the wall, as to a post there: above the
    # west wall both circles are 0.9 m off it; above the opening the nearest is the east wall's end.
    ego = np.array([[-4.3, 0.9, 0.0, 1.0], [1.5, 0.9, 0.0, 1.0]])
    got = divider_clearance_footprint(ego, walls)
    assert got[0, 0] == pytest.approx(0.9 - FOOTPRINT_POST_RADIUS, abs=1e-12)
    assert got[1].min() == pytest.approx(float(post_clearance_footprint(ego[1:], np.array([[3.0, 0.0]]))[0]), abs=1e-9)
    with pytest.raises(ValueError, match="divider must be one of"):
        gymnasium.make("uturn-v0", config={"divider": "glass"})
