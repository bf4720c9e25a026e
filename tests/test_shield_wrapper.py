"""shield.ShieldWrapper: the backup shield in front of a policy that knows nothing of it."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import highway_uturn  # noqa: F401  (registers uturn-v0)
from dualshield.margin import lane_leaving_hv, reckless_nominal
from highway_uturn.constants import EV_CONTROL_BOX
from shield import BackupShield, ShieldResult, ShieldWrapper, make_shield

OPTIONS = {"hv_modes": ["adversarial", "adversarial"], "hv_speeds": [1.0, 1.4], "hv_x": [-3.0, -7.0]}


def _episode(env, policy, seed=0, steps=100):
    obs, info = env.reset(seed=seed, options=OPTIONS)
    costs, infos = [], []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        costs.append(info.get("cost"))
        infos.append(info)
        if terminated or truncated:
            break
    return info, costs, infos


def test_the_reckless_policy_collides_alone_and_not_behind_the_shield():
    env = gymnasium.make("uturn-v0")
    try:
        alone, _, _ = _episode(env, reckless_nominal)
        assert alone["collision"]  # the scene is dangerous: the test could fail
        shielded = ShieldWrapper(env)
        info, costs, infos = _episode(shielded, reckless_nominal)
        assert not info["collision"] and set(costs) == {0.0}
        assert any(i["shield_intervened"] for i in infos) and all(i["shield_certified"] for i in infos)
        first = infos[0]
        assert {"nominal_action", "executed_action", "shield_slack", "shield_source"} <= set(first)
        assert first["executed_action"].shape == (2,) and first["nominal_action"].shape == (2,)
    finally:
        env.close()


def test_cost_is_one_on_the_collision_step():
    class Blind:
        def reset(self):
            pass

        def __call__(self, ego, hvs, posts, u_nom, divider=None):
            return ShieldResult(np.asarray(u_nom, float), np.asarray(u_nom, float), False, False, -1.0, "blind")

    env = ShieldWrapper(gymnasium.make("uturn-v0"), shield=Blind())
    try:
        info, costs, _ = _episode(env, reckless_nominal)
        assert info["collision"] and costs[-1] == 1.0 and set(costs[:-1]) == {0.0}
    finally:
        env.close()


def test_normalised_actions_reach_the_shield_in_physical_units_and_leave_it_normalised():
    seen = []

    class Recording(BackupShield):
        def __call__(self, ego, hvs, posts, u_nom, divider=None):
            seen.append(np.asarray(u_nom, float))
            return super().__call__(ego, hvs, posts, u_nom, divider)

    env = ShieldWrapper(gymnasium.make("uturn-v0", config={"action": {"type": "UnicycleAction", "normalized": True}}),
                        shield=Recording())
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([1.0, -1.0]))
        np.testing.assert_allclose(seen[0], [EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_min])
        assert np.all(np.abs(info["executed_action"]) <= 1.0)
        check_env(env.unwrapped)
    finally:
        env.close()


def test_reset_resets_the_shield_and_the_wrapper_passes_check_env():
    resets = []

    class Counting(BackupShield):
        def reset(self):
            resets.append(1)
            super().reset()

    env = ShieldWrapper(gymnasium.make("uturn-v0"), shield=Counting())
    try:
        check_env(env, skip_render_check=True)
        before = len(resets)
        env.reset(seed=3)
        assert len(resets) == before + 1
    finally:
        env.close()


def test_bad_shields_are_refused():
    env = gymnasium.make("uturn-v0")
    try:
        with pytest.raises(ValueError, match="unknown shield 'nope'"):
            ShieldWrapper(env, shield="nope")
        with pytest.raises(ValueError, match="must be one of"):
            ShieldWrapper(env, shield=object())
        with pytest.raises(ValueError, match="takes no game"):
            make_shield("backup", game="lane")
        with pytest.raises(ValueError, match="call reset"):
            ShieldWrapper(env).step(np.zeros(2))
    finally:
        env.close()


def test_the_paper_shield_by_name_reads_the_paper_games_values(tiny_value_functions, shield_cache_dir, monkeypatch):
    from shield import SafetyFilter

    monkeypatch.setenv("DUALSHIELD_CACHE_DIR", str(shield_cache_dir))
    shield = make_shield("cbvf", grid="tiny")
    assert isinstance(shield, SafetyFilter) and shield.hv_vf.game == "hv"  # the paper's relative game
    env = ShieldWrapper(gymnasium.make("uturn-v0"), shield=shield)
    try:
        _, _, infos = _episode(env, reckless_nominal, steps=5)
        assert all(i["shield_source"] in ("nominal", "qp", "fallback") for i in infos)
    finally:
        env.close()


def test_the_backup_shield_keeps_a_reckless_policy_off_the_solid_divider():
    env = ShieldWrapper(gymnasium.make("uturn-v0", config={"divider": "solid"}))
    try:
        for seed in range(3):
            info, _, infos = _episode(env, reckless_nominal, seed=seed)
            assert not info["collision"], info["collided_with"]
            assert min(float(i["clearance_divider_footprint"].min()) for i in infos) > 0
    finally:
        env.close()


def test_the_wrapper_flags_an_hv_that_leaves_its_lane():
    """``lane_leaving_hv`` overshoots onto the centre line: ``info`` names it while it is out
    of its band, and the shield's control is then not certified."""
    env = ShieldWrapper(gymnasium.make("uturn-v0"))
    try:
        env.reset(seed=0, options={"hv_policies": [lane_leaving_hv, None], "hv_speeds": [2.0, 1.0]})
        flags, certified = [], []
        for _ in range(40):
            _, _, terminated, truncated, info = env.step(np.zeros(2))
            flags.append(info["shield_hvs_out_of_lane"])
            certified.append(info["shield_certified"])
            if terminated or truncated:
                break
        assert flags[0] == () and (0,) in flags
        assert all(not c for f, c in zip(flags, certified) if f)
    finally:
        env.close()
