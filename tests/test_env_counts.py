"""Any number of HVs: ``hv_count`` in the target lane and ``oncoming_count`` in the start lane."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import (
    HV_CONTROL_BOX,
    HV_MODES,
    LOWER_LANE_Y,
    MAX_HV_COUNT,
    MAX_ONCOMING_COUNT,
    ONCOMING_X_RANGES,
    UPPER_LANE_Y,
    VEHICLE_LENGTH,
)

COUNTS = [(0, 0), (1, 0), (2, 0), (4, 2), (8, 4)]
TABLE_I_TRIALS = Path(__file__).resolve().parents[1] / "docs" / "results" / "table_i_solid" / "trials.csv"


def _env(n: int, k: int) -> gymnasium.Env:
    return gymnasium.make("uturn-v0", config={"hv_count": n, "oncoming_count": k})


@pytest.mark.parametrize("n, k", COUNTS)
def test_check_env_is_clean_for_every_count(n, k):
    env = _env(n, k)
    check_env(env.unwrapped, skip_render_check=True)
    observation, _ = env.reset(seed=3)
    assert observation["hvs"].shape == (n + k, 4) == env.observation_space["hvs"].shape
    assert env.observation_space.contains(observation)


def test_hvs_start_in_their_lanes_apart_and_able_to_stop_behind_their_leaders():
    env = _env(MAX_HV_COUNT, MAX_ONCOMING_COUNT)
    brake = -HV_CONTROL_BOX.a_min
    for seed in range(40):
        hvs, _ = env.reset(seed=seed)
        hvs = hvs["hvs"]
        target, oncoming = hvs[:MAX_HV_COUNT], hvs[MAX_HV_COUNT:]
        np.testing.assert_array_equal(target[:, 1:3], np.tile([LOWER_LANE_Y, 0.0], (MAX_HV_COUNT, 1)))
        np.testing.assert_allclose(oncoming[:, 1:3], np.tile([UPPER_LANE_Y, -math.pi], (MAX_ONCOMING_COUNT, 1)))
        for (low, high), x in zip(ONCOMING_X_RANGES, oncoming[:, 0]):
            assert low <= x <= high
        # each lane front first (the target lane's front is east); the paper's pair is as drawn
        for lane, unchecked in ((target, 1), (oncoming, 0)):
            front_first = lane[np.argsort(-lane[:, 0] * np.cos(lane[:, 2]))]
            gaps = np.abs(np.diff(front_first[:, 0])) - VEHICLE_LENGTH
            assert gaps.min() > 0.4  # bumpers apart: no two HVs start in contact
            closing = np.maximum(front_first[1:, 3] - front_first[:-1, 3], 0.0)
            assert np.all((closing**2 / (2 * brake) <= gaps)[unchecked:])


def test_a_dense_scene_drives_without_hv_contacts():
    env = _env(MAX_HV_COUNT, MAX_ONCOMING_COUNT)
    for seed in range(8):
        env.reset(seed=seed, options={"ev_state": [2.0, 0.7, math.pi, 4.0]})  # the EV runs off west
        for _ in range(100):
            _, _, terminated, truncated, info = env.step([0.0, 1.0])
            if terminated or truncated:
                break
        assert info["hv_collisions"] == ()


def test_oncoming_hvs_drive_west_in_the_start_lane_and_every_mode_works_for_every_hv():
    env = _env(3, 2)
    for mode in HV_MODES:
        observation, info = env.reset(seed=1, options={"hv_modes": [mode] * 5})
        assert info["hv_modes"] == (mode,) * 5
        start = observation["hvs"]
        for _ in range(10):
            observation, *_ = env.step([0.0, 0.0])
        moved = observation["hvs"][:, 0] - start[:, 0]
        assert np.all(moved[:3] >= 0) and np.all(moved[3:] <= 0)
        assert np.all(observation["hvs"][3:, 1] > 0.0)  # still in the upper half of the road
    policy = lambda hv, ev: (0.0, 1.0)  # noqa: E731
    observation, info = env.reset(seed=1, options={"hv_policies": [None, None, None, policy, policy]})
    observation, *_ = env.step([0.0, 0.0])
    np.testing.assert_allclose(env.unwrapped.hvs[4].control, [0.0, 1.0])


def test_reset_options_set_this_episodes_counts_only():
    env = _env(2, 0)
    observation, _ = env.reset(seed=0, options={"hv_count": 5, "oncoming_count": 1})
    assert observation["hvs"].shape == (6, 4) == env.observation_space["hvs"].shape
    assert env.unwrapped.hv_counts == (5, 1)
    observation, _ = env.reset(seed=0)
    assert observation["hvs"].shape == (2, 4)
    observation, _ = env.reset(seed=0, options={"config": {"oncoming_count": 2}, "hv_speeds": [1, 1, 1, 1]})
    assert observation["hvs"].shape == (4, 4)


@pytest.mark.parametrize("bad", [-1, 9, 1.5, True, "2"])
def test_counts_out_of_range_are_refused_with_what_is_allowed(bad):
    with pytest.raises(ValueError, match=r"hv_count must be an integer in 0\.\.8"):
        gymnasium.make("uturn-v0", config={"hv_count": bad})
    env = _env(2, 0)
    with pytest.raises(ValueError, match=r"hv_count must be an integer in 0\.\.8"):
        env.reset(options={"hv_count": bad})
    with pytest.raises(ValueError, match=r"oncoming_count must be an integer in 0\.\.4"):
        env.reset(options={"oncoming_count": bad})
    with pytest.raises(ValueError, match=r"oncoming_count must be an integer in 0\.\.4"):
        env.reset(options={"oncoming_count": 5})
    with pytest.raises(ValueError, match=r"hv_speeds must have shape \(3,\)"):
        env.reset(options={"hv_count": 3, "hv_speeds": [1.0, 1.0]})


def test_the_default_scene_draws_table_i_configurations():
    """The paper's scene is drawn as it always was: the configurations of the Table I results
    on record (10 × 10, master seed 0) come out of the new sampler unchanged."""
    from dualshield.trials import trial_plan

    with TABLE_I_TRIALS.open() as handle:
        recorded = {(int(row["config"]), int(row["trial"])): row for row in csv.DictReader(handle)}
    for trial in trial_plan(["dualshield"], 10, 10, 0):
        row = recorded[(trial.config, trial.trial)]
        assert int(row["seed"]) == trial.seed
        np.testing.assert_allclose([float(v) for v in row["hv_speeds"].split("|")], trial.hv_speeds, rtol=1e-5)
        np.testing.assert_allclose([float(x) for x in row["hv_x"].split("|")], trial.hv_x, rtol=1e-5)
