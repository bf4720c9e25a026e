"""HV behaviours of uturn-v0: the modes, caller policies, and the HV bounds (property test)."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import highway_uturn  # noqa: F401
from highway_uturn.constants import DT, EPISODE_STEPS, HV_CONTROL_BOX, HV_MODES, LOWER_LANE_Y, SPEED_MAX, SPEED_MIN
from highway_uturn.kinematics import unicycle_step, wrap_angle

EV_PARKED_IN_LANE = [0.0, LOWER_LANE_Y, 0.0, 0.0]
EV_AWAY = [30.0, 0.75, math.pi, 0.0]  # parked in the upper lane far east: no interaction


def make():
    return gymnasium.make("uturn-v0").unwrapped


def run(env, options, action=(0.0, -1.0), steps=EPISODE_STEPS, seed=0):
    obs, info = env.reset(seed=seed, options=options)
    history = [(obs, info)]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(np.array(action))
        history.append((obs, info))
        if terminated or truncated:
            break
    return history


def test_cooperative_hv_yields_to_an_ev_in_its_lane():
    options = {"ev_state": EV_PARKED_IN_LANE, "hv_x": [-3.0, -40.0], "hv_speeds": [1.5, 1.0],
               "hv_modes": ["cooperative", "oblivious"]}  # fmt: skip
    history = run(make(), options)
    assert len(history) == EPISODE_STEPS + 1 and not history[-1][1]["collision"]
    hv = history[-1][0]["hvs"][0]
    assert hv[3] == pytest.approx(0.0, abs=0.05)  # stopped behind the EV
    assert history[-1][1]["clearance_hv_footprint"][0] > 0


def test_cooperative_hv_ignores_an_ev_in_the_other_lane():
    options = {"ev_state": EV_AWAY, "hv_x": [-3.0, -40.0], "hv_speeds": [1.5, 1.0], "hv_modes": ["cooperative"] * 2}
    for obs, _ in run(make(), options):
        assert obs["hvs"][0, 3] == pytest.approx(1.5, abs=1e-9)


def test_oblivious_hv_keeps_its_speed_and_lane_past_the_posts():
    # It drives along all 20 posts (1 m from its centre line) without braking for them.
    options = {"ev_state": EV_AWAY, "hv_x": [-12.0, -40.0], "hv_speeds": [2.0, 0.5], "hv_modes": ["oblivious"] * 2}
    history = run(make(), options)
    assert len(history) == EPISODE_STEPS + 1
    for obs, info in history:
        assert obs["hvs"][0, 3] == pytest.approx(2.0, abs=1e-9)
        assert obs["hvs"][0, 1] == pytest.approx(LOWER_LANE_Y, abs=1e-9)
        assert obs["hvs"][0, 2] == pytest.approx(0.0, abs=1e-9)
        assert info["hv_collisions"] == ()
    assert history[-1][0]["hvs"][0, 0] == pytest.approx(-12.0 + 2.0 * EPISODE_STEPS * DT)


def test_oblivious_hv_keeps_a_gap_to_a_slower_hv_ahead():
    options = {"ev_state": EV_AWAY, "hv_x": [-3.0, -7.0], "hv_speeds": [0.5, 2.0], "hv_modes": ["oblivious"] * 2}
    history = run(make(), options)
    gaps = [obs["hvs"][0, 0] - obs["hvs"][1, 0] for obs, _ in history]
    assert min(gaps) > 1.0 and history[-1][1]["hv_collisions"] == ()


def test_adversarial_hv_accelerates_at_the_maximum_until_the_speed_bound():
    options = {"ev_state": EV_PARKED_IN_LANE, "hv_x": [-8.0, -40.0], "hv_speeds": [1.0, 1.0],
               "hv_modes": ["adversarial", "oblivious"]}  # fmt: skip
    history = run(make(), options, steps=40)
    for k, (obs, info) in enumerate(history):
        assert obs["hvs"][0, 3] == pytest.approx(min(1.0 + HV_CONTROL_BOX.a_max * DT * k, SPEED_MAX), abs=1e-9)
        if info["collision"]:
            assert info["collided_with"] == "hv0"  # it does not yield to the EV
            break
    else:
        pytest.fail("the adversarial HV should have hit the parked EV")


def test_random_hv_draws_bounded_controls_from_the_seeded_rng():
    options = {"ev_state": EV_AWAY, "hv_modes": ["random", "random"]}
    a = [info["hv_controls"] for _, info in run(make(), options, seed=3)[1:]]
    b = [info["hv_controls"] for _, info in run(make(), options, seed=3)[1:]]
    np.testing.assert_array_equal(a, b)
    controls = np.concatenate(a)
    assert np.all(controls >= HV_CONTROL_BOX.low) and np.all(controls <= HV_CONTROL_BOX.high)
    assert np.std(controls[:, 0]) > 0.05 and np.std(controls[:, 1]) > 0.3


def test_caller_policy_sees_start_of_step_states_and_is_clipped():
    calls = []

    def wild(hv_state, ev_state):
        calls.append((hv_state.copy(), ev_state.copy()))
        return (10.0, -10.0)

    wild.name = "wild"
    env = make()
    obs, info = env.reset(seed=0, options={"hv_policies": [wild, None], "hv_modes": ["oblivious", "cooperative"]})
    assert info["hv_modes"] == ("wild", "cooperative")
    new, _, _, _, info = env.step([0.0, 0.0])
    np.testing.assert_array_equal(calls[0][0], obs["hvs"][0])
    np.testing.assert_array_equal(calls[0][1], obs["ego"])
    np.testing.assert_array_equal(info["hv_controls"][0], [HV_CONTROL_BOX.w_max, HV_CONTROL_BOX.a_min])
    np.testing.assert_array_equal(new["hvs"][0], unicycle_step(obs["hvs"][0], np.array([10.0, -10.0]), box=HV_CONTROL_BOX))
    anonymous = make()
    assert anonymous.reset(seed=0, options={"hv_policies": [None, lambda h, e: (0.0, 0.0)]})[1]["hv_modes"][1] == "custom"


def test_caller_policy_returning_nan_is_an_error():
    env = make()
    env.reset(seed=0, options={"hv_policies": [lambda h, e: (math.nan, 0.0), None]})
    with pytest.raises(ValueError, match="hv0"):
        env.step([0.0, 0.0])


def _wild_policy(seed):
    rng = np.random.default_rng(seed)

    def policy(hv_state, ev_state):
        return rng.normal(scale=50.0, size=2)

    return policy


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    modes=st.lists(st.sampled_from(HV_MODES + ("policy",)), min_size=2, max_size=2),
    speeds=st.lists(st.floats(SPEED_MIN, SPEED_MAX), min_size=2, max_size=2),
)
def test_no_hv_ever_leaves_its_bounds(seed, modes, speeds):
    """Every mode, any EV behaviour: HV controls in the box, speeds in [0, 4], exact steps."""
    env = make()
    policies = [_wild_policy(seed + i) if mode == "policy" else None for i, mode in enumerate(modes)]
    env_modes = ["oblivious" if mode == "policy" else mode for mode in modes]
    options = {"hv_modes": env_modes, "hv_policies": policies, "hv_speeds": speeds}
    obs, _ = env.reset(seed=seed, options=options)
    actions = np.random.default_rng(seed).uniform(-2.0, 2.0, size=(EPISODE_STEPS, 2))
    for action in actions:
        new, _, terminated, truncated, info = env.step(action)
        controls = info["hv_controls"]
        assert np.all(controls >= HV_CONTROL_BOX.low) and np.all(controls <= HV_CONTROL_BOX.high)
        assert np.all(new["hvs"][:, 3] >= SPEED_MIN) and np.all(new["hvs"][:, 3] <= SPEED_MAX)
        turn = np.abs(wrap_angle(new["hvs"][:, 2] - obs["hvs"][:, 2]))
        assert np.all(turn <= HV_CONTROL_BOX.w_max * DT + 1e-12)
        assert np.all(np.abs(new["hvs"][:, 3] - obs["hvs"][:, 3]) <= HV_CONTROL_BOX.a_max * DT + 1e-12)
        for before, after, control in zip(obs["hvs"], new["hvs"], controls):
            np.testing.assert_array_equal(after, unicycle_step(before, control, box=HV_CONTROL_BOX))
        obs = new
        if terminated or truncated:
            break
