"""Every planner reads however many HVs the observation holds, in both lanes.

The environment holds ``N`` in 0..8 HVs in the target (lower, eastbound) lane and ``K`` in 0..4
oncoming ones in the start (upper, westbound) lane, east of the EV; the observation's ``"hvs"``
is ``(N + K, 4)``. Each planner is built once with tiny settings and driven on synthetic
observations with 0, 1, 2 and 12 HVs (one compilation per count), and an HV in the upper lane
must count as an obstacle.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, EV_INITIAL_STATE, LOWER_LANE_Y, POSTS_XY, UPPER_LANE_Y
from highway_uturn.geometry import divider_segments, hv_clearance_footprint
from highway_uturn.kinematics import constant_velocity
from planners.costs import make_cost
from planners.diffusion_planner import unicycle_rollout
from planners.nmpc import NMPCPlanner
from planners.registry import make_planner

DIVIDER = divider_segments(POSTS_XY)  # the default "solid" divider's walls


def _lane(xs, lane_y, heading, speeds):
    xs = np.asarray(xs, float)
    return np.stack([xs, np.full_like(xs, lane_y), np.full_like(xs, heading), np.broadcast_to(speeds, xs.shape)], axis=1)


LOWER = _lane(np.linspace(-24.0, -1.5, 8), LOWER_LANE_Y, 0.0, np.linspace(0.5, 2.0, 8))  # 3.2 m apart
UPPER = _lane(np.linspace(9.0, 19.0, 4), UPPER_LANE_Y, np.pi, np.linspace(0.5, 2.0, 4))  # oncoming, east of the EV
SCENES = {
    0: np.zeros((0, 4)),
    1: UPPER[:1],  # one oncoming HV alone
    2: _lane([-4.0, -9.0], LOWER_LANE_Y, 0.0, [1.0, 1.5]),  # the paper's two
    12: np.concatenate([LOWER, UPPER]),  # the most the environment holds
}
EGO = np.array(EV_INITIAL_STATE, dtype=float)  # (2, 0.7, pi, 0.5): the upper lane, heading west


def observation(hvs, ego=EGO):
    return {"ego": np.asarray(ego, float), "hvs": np.asarray(hvs, float).reshape(-1, 4), "posts": POSTS_XY.copy(),
            "divider": DIVIDER.copy()}


def in_box(action):
    action = np.asarray(action)
    return action.shape == (2,) and np.all(np.isfinite(action)) and np.all(action >= EV_CONTROL_BOX.low - 1e-9) and \
        np.all(action <= EV_CONTROL_BOX.high + 1e-9)


TINY_DIFFUSION = dict(n_samples=32, n_denoise=3, n_warm=2, horizon=20, n_record=4)


@pytest.fixture(scope="module")
def planners(tiny_lane_value_functions):
    """The four planners of the registry by name, with tiny settings (the lane game where one
    is used: the default, and the game that reads the upper lane's HVs in their own frame)."""
    vfs = tiny_lane_value_functions
    return {
        "dualshield": make_planner("dualshield", game="lane", value_functions=vfs, **TINY_DIFFUSION),
        "mbd": make_planner("mbd", **TINY_DIFFUSION),
        "dualguard_mppi": make_planner("dualguard_mppi", game="lane", value_functions=vfs, n_samples=32, horizon=20,
                                       n_record=4),
        "nmpc": make_planner("nmpc", horizon=10, max_iter=100),
    }


@pytest.mark.parametrize("count", sorted(SCENES))
@pytest.mark.parametrize("name", ["dualshield", "mbd", "dualguard_mppi", "nmpc"])
def test_every_planner_acts_on_any_hv_count(planners, name, count):
    planner = planners[name]
    obs = observation(SCENES[count])
    planner.reset(obs, seed=count)
    # Two steps: the second is warm, and DualShield's turn commitment checks its turns only then
    # (once it has seen the HVs' accelerations). That check compiles once more per count
    # (seconds), so DualShield takes it at the extremes, 0 and 12 HVs.
    steps = 1 if name == "dualshield" and count in (1, 2) else 2
    for _ in range(steps):
        action, record = planner.act(obs)
        assert in_box(action), (name, count, action)
        assert np.all(np.isfinite(record.nominal_controls)) and np.all(np.isfinite(record.nominal_states))


def test_nmpc_slots_grow_and_shrink_between_episodes():
    planner = NMPCPlanner(horizon=8, max_iter=100, posts_per_step=2)
    base = planner.problem
    configured = planner.config.max_hvs
    counts = {}
    for count in (12, 0, 1, 12, 2):
        obs = observation(SCENES[count])
        planner.reset(obs, seed=0)
        counts[count] = planner.problem.layout.max_hvs
        action, record = planner.act(obs)
        assert in_box(action) and record.info["outcome"] in ("solved", "feasible_unconverged")
    assert counts == {12: 12, 0: configured, 1: configured, 2: configured}
    assert planner.problem is base and len(planner._problems) == 2  # 12 slots built once, kept for the second time


# --- an HV in the upper lane is an obstacle ---------------------------------------------

# Straight on west from the start, speeding up from 0.5 to 1.5 m/s: 2 m in 2 s, through an HV
# standing 1.3 m ahead in the EV's lane (0.2 m clear of the EV now).
STRAIGHT = jnp.tile(jnp.asarray([[0.0, 0.5]], jnp.float32), (20, 1))
AHEAD = _lane([0.7], UPPER_LANE_Y, np.pi, 0.0)
BEHIND = _lane([3.6], UPPER_LANE_Y, np.pi, 2.0)  # 1.6 m behind the EV, closing at 1.5 m/s


@pytest.mark.parametrize("name", ["dualshield", "mbd"])
def test_the_diffusion_costs_charge_a_plan_through_an_upper_lane_hv(planners, name):
    planner = planners[name]
    states = unicycle_rollout(jnp.asarray(EGO, jnp.float32), STRAIGHT)
    cost = make_cost(planner.weights, planner.safety, planner.values_fn)
    posts = np.asarray(POSTS_XY)
    free, blocked = (cost(STRAIGHT[None], states[None], planner.scene(EGO, hvs, posts)) for hvs in (SCENES[0], AHEAD))
    assert float(blocked.safety[0]) < float(free.safety[0]) and float(blocked.safety[0]) < 0.0
    assert float(blocked.total[0]) > float(free.total[0]) + 1.0
    # And among the other HVs of a full scene.
    crowded = cost(STRAIGHT[None], states[None], planner.scene(EGO, np.concatenate([SCENES[12], AHEAD]), posts))
    assert float(crowded.total[0]) > float(free.total[0]) + 1.0


def test_the_guard_of_dualguard_mppi_sees_an_upper_lane_hv_closing_from_behind(planners):
    planner = planners["dualguard_mppi"]
    values = {}
    for label, hvs in (("none", SCENES[0]), ("behind", BEHIND), ("crowded", np.concatenate([SCENES[12], BEHIND]))):
        planner.reset(observation(hvs), seed=0)
        _, record = planner.act(observation(hvs))
        values[label] = record.info["value_now"]
    assert values["behind"] < values["none"] and values["crowded"] <= values["behind"] + 1e-6


def test_nmpc_keeps_clear_of_an_upper_lane_hv_in_its_path():
    """Without HVs NMPC turns left at full throttle, a turn that would clip an HV standing
    1.3 m ahead in the EV's lane; with that HV it brakes into the turn and keeps its margin."""
    planner = NMPCPlanner(horizon=10, max_iter=200)
    decisions = {}
    for label, hvs in (("none", SCENES[0]), ("ahead", AHEAD)):
        obs = observation(hvs)
        planner.reset(obs, seed=0)
        action, record = planner.act(obs)
        assert record.info["outcome"] == "solved", record.info["solver_status"]
        decisions[label] = (action, record.info["solution_states"][1:])
    hv = constant_velocity(AHEAD, planner.config.dt * np.arange(1, planner.config.horizon + 1))  # (N, 1, 4)
    (free, free_states), (action, states) = decisions["none"], decisions["ahead"]
    margin = planner.config.hv_margin
    assert hv_clearance_footprint(free_states[:, None, :], hv).min() < margin - 0.02  # the HV is in the way
    assert hv_clearance_footprint(states[:, None, :], hv).min() >= margin - 1e-3
    assert action[1] < free[1] - 0.5  # slower into the turn


def test_the_lane_value_function_reads_an_upper_lane_hv_in_its_own_frame(tiny_lane_value_functions):
    """The guidance's sections (fixed HV speeds) agree with the 5D query for HVs in both lanes."""
    from shield.values.value_function import fix_hv_speeds, fixed_speed_world_values, world_values

    vfs = tiny_lane_value_functions
    hvs = jnp.asarray(SCENES[12], jnp.float32)
    rng = np.random.default_rng(0)
    ego = jnp.asarray(np.stack([rng.uniform(-6, 12, 500), rng.uniform(-1.4, 1.4, 500), rng.uniform(-4, 4, 500),
                                rng.uniform(0, 3, 500)], axis=1), jnp.float32)
    posts = jnp.asarray(POSTS_XY[:2], jnp.float32)
    got = fixed_speed_world_values(fix_hv_speeds(vfs, hvs[:, 3]), ego, hvs, posts).hv
    want = world_values(vfs, ego, hvs, posts).hv
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4)
    # The oncoming HV's frame is the westbound lane's: the EV right behind it, same heading,
    # reads as the EV right behind an eastbound HV in the lower lane (the road turned by π).
    mirrored = lambda s: jnp.asarray(s * np.array([-1, -1, 1, 1]) + np.array([0, 0, np.pi, 0]), jnp.float32)
    ev_up, hv_up = jnp.asarray([12.0, 0.75, np.pi, 1.0]), jnp.asarray(UPPER[1], jnp.float32)
    up = vfs.hv.value_between(ev_up, hv_up)
    down = vfs.hv.value_between(mirrored(np.asarray(ev_up)), mirrored(np.asarray(hv_up)))
    assert abs(float(up) - float(down)) < 1e-4
