"""Closed loop in ``uturn-v0`` with the default grid: reckless nominal controllers that crash
on their own, made safe by the CBVF-QP shield alone, against adversarial and worst-case HVs.

The default filter (``α(h) = 0.5 h + h³``, tuned so that DualShield completes the task) saves
the post and adversarial-HV scenarios; stopping in the lane in front of a *worst-case* HV
needs the conservative ``α`` (``k_cubic = CONSERVATIVE_K_CUBIC``), which saves all four. The
test below records that the default does not save the worst-case ones: the price of the
1 s value function's myopia (docs/shield_filter.md).

Slow (the default value functions and ~10 episodes): ``pytest -m slow tests/test_shield_closed_loop.py``.
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from shield.values.adversary import WorstCaseHVPolicy
from shield.filters.cbvf import CONSERVATIVE_K_CUBIC, SafetyFilter

pytestmark = pytest.mark.slow

SOUTH = -math.pi / 2


def full_throttle(obs):
    return np.array([0.0, 1.0])


def into_lane_then_stop(obs):
    """Straight south into the target lane, then brake to a stop in it."""
    return np.array([0.0, 0.5]) if obs["ego"][1] > -0.75 else np.array([0.0, -1.0])


# (name, EV start, nominal, HV x, HV speeds, HV behaviour, steps)
SCENARIOS = [
    ("post_full_throttle", [3.0, 1.2, SOUTH, 1.0], full_throttle, [-20.0, -24.0], [0.5, 0.5], "oblivious", 40),
    ("lane_stop_adversarial", [1.5, 0.7, SOUTH, 1.0], into_lane_then_stop, [-2.5, -9.0], [1.5, 1.5], "adversarial", 60),
    ("lane_stop_worst_case", [1.5, 0.7, SOUTH, 1.0], into_lane_then_stop, [-2.5, -9.0], [1.5, 1.5], "worst_case", 60),
    ("lane_stop_worst_case_far", [1.5, 0.7, SOUTH, 1.0], into_lane_then_stop, [-3.5, -8.0], [1.5, 1.5], "worst_case", 60),
]


def run_episode(vfs, ev_state, nominal, hv_x, hv_speeds, behaviour, steps, shield=None):
    env = gymnasium.make("uturn-v0").unwrapped
    options = {"ev_state": ev_state, "hv_x": hv_x, "hv_speeds": hv_speeds}
    if behaviour == "worst_case":
        options["hv_policies"] = [WorstCaseHVPolicy(vfs.hv)] * 2
    else:
        options["hv_modes"] = [behaviour] * 2
    obs, info = env.reset(seed=0, options=options)
    log = {"modified": 0, "fallback": 0, "min_hv": math.inf, "min_post": math.inf, "modes": None}
    try:
        for _ in range(steps):
            control = nominal(obs)
            if shield is not None:
                result = shield(obs["ego"], obs["hvs"], obs["posts"], control)
                control = result.control
                log["modified"] += result.intervened
                log["fallback"] += result.source == "fallback"
            obs, _, terminated, truncated, info = env.step(control)
            log["min_hv"] = min(log["min_hv"], float(np.min(info["clearance_hv_footprint"])))
            log["min_post"] = min(log["min_post"], float(np.min(info["clearance_post_footprint"])))
            log["modes"] = info["hv_modes"]
            if terminated or truncated:
                break
    finally:
        env.close()
    log["collision"], log["collided_with"] = info["collision"], info["collided_with"]
    return log


@pytest.fixture(scope="module")
def shield(default_value_functions):
    return SafetyFilter.from_value_functions(default_value_functions)


@pytest.fixture(scope="module")
def conservative_shield(default_value_functions):
    return SafetyFilter.from_value_functions(default_value_functions, k_cubic=CONSERVATIVE_K_CUBIC)


WORST_CASE_SCENARIOS = [s for s in SCENARIOS if s[5] == "worst_case"]
OTHER_SCENARIOS = [s for s in SCENARIOS if s[5] != "worst_case"]


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[s[0] for s in SCENARIOS])
def test_reckless_nominal_crashes_without_shield(default_value_functions, scenario):
    _, *args = scenario
    log = run_episode(default_value_functions, *args)
    assert log["collision"], log  # the scenario is really dangerous


def _assert_saved(log, behaviour):
    assert not log["collision"], log
    assert log["min_hv"] > 0 and log["min_post"] > 0, log
    assert log["modified"] > 0 and log["fallback"] == 0, log
    if behaviour == "worst_case":
        assert log["modes"] == ("worst_case", "worst_case")


@pytest.mark.parametrize("scenario", OTHER_SCENARIOS, ids=[s[0] for s in OTHER_SCENARIOS])
def test_default_shield_alone_prevents_collision(default_value_functions, shield, scenario):
    _, *args = scenario
    _assert_saved(run_episode(default_value_functions, *args, shield=shield), args[-2])


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[s[0] for s in SCENARIOS])
def test_conservative_shield_alone_prevents_collision(default_value_functions, conservative_shield, scenario):
    _, *args = scenario
    _assert_saved(run_episode(default_value_functions, *args, shield=conservative_shield), args[-2])


@pytest.mark.parametrize("scenario", WORST_CASE_SCENARIOS, ids=[s[0] for s in WORST_CASE_SCENARIOS])
def test_default_shield_does_not_save_a_stop_in_front_of_a_worst_case_hv(default_value_functions, shield, scenario):
    """Documents the trade-off of the default α; if this starts passing, retune the default."""
    _, *args = scenario
    assert run_episode(default_value_functions, *args, shield=shield)["collision"]

