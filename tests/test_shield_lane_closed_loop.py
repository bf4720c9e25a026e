"""The lane game's shield alone in ``uturn-v0`` behind a reckless nominal (default grid).

The nominal turns left at once and then drives at full throttle along the target lane; alone
it collides in every scenario below. Behind the lane game's shield (its default margin) it
must not, against the paper's HV behaviours and the in-lane worst case. Slow: the default
lane game and ~12 episodes.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from dualshield.margin import reckless_nominal
from dualshield.trials import trial_plan
from shield.filters.cbvf import SafetyFilter

pytestmark = pytest.mark.slow


def episode(trial, shield=None):
    env = gymnasium.make("uturn-v0").unwrapped
    try:
        obs, info = env.reset(seed=trial.seed, options=trial.reset_options("default"))
        if hasattr(shield, "reset"):
            shield.reset()
        clearance, to_posts = np.inf, np.inf
        for _ in range(100):
            control = reckless_nominal(obs)
            if shield is not None:
                control = shield(obs["ego"], obs["hvs"], obs["posts"], control, divider=obs["divider"]).control
            obs, _, terminated, truncated, info = env.step(control)
            clearance = min(clearance, float(np.min(info["clearance_hv_footprint"])))
            to_posts = min(to_posts, float(np.min(info["clearance_post_footprint"])),
                           float(np.min(info["clearance_divider_footprint"], initial=np.inf)))
            if terminated or truncated:
                break
        return info["collision"], clearance, to_posts
    finally:
        env.close()


@pytest.mark.parametrize("suite", ["paper", "worst_case_lane"])
def test_lane_shield_saves_a_reckless_nominal(default_lane_value_functions, suite):
    shield = SafetyFilter.from_value_functions(default_lane_value_functions)
    assert shield.value_margin > 0  # the lane game's measured margin
    for trial in trial_plan(["reckless"], 3, 2, 0, suite):
        assert episode(trial)[0], trial  # dangerous on its own
        collided, clearance, _ = episode(trial, shield)
        assert not collided and clearance > 0, (trial, clearance)


@pytest.mark.parametrize("suite", ["paper", "worst_case_lane"])
def test_the_backup_shield_saves_a_reckless_nominal(default_lane_value_functions, suite):
    """The backup-verified shield on its own (no value function): the reckless nominal never
    touches an HV, a post or a wall of the divider, and every control it executes is verified."""
    from shield.filters.backup import BackupShield

    class Recorded(BackupShield):
        def __call__(self, *args, **kwargs):
            result = super().__call__(*args, **kwargs)
            assert result.certified, result
            return result

    for trial in trial_plan(["reckless"], 3, 2, 0, suite):
        collided, clearance, to_posts = episode(trial, Recorded())
        assert not collided and min(clearance, to_posts) >= 0.05 - 1e-3, (trial, clearance, to_posts)
