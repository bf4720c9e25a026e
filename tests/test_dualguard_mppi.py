"""DualGuard-MPPI baseline: the HJ guard inside the rollouts, the switching filter, the planner.

Uses the ``tiny`` value functions of the session fixture and small sample counts / horizons
so that the few compilations dominate (one per HV count and configuration).
"""

from __future__ import annotations

import itertools

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import (
    EV_CONTROL_BOX,
    EV_INITIAL_STATE,
    GOAL_STATE,
    POSTS_XY,
    SPEED_MAX,
    SPEED_MIN,
)
from planners.diffusion import to_normalised
from planners.dualguard_mppi import (
    DualGuardMPPIPlanner,
    MPPIConfig,
    guard_constraint,
    hv_states_over_horizon,
    make_dualguard_mppi,
    safe_control,
)
from planners.registry import make_planner, planner_names
from shield.values.relative import hv_control_jacobian, post_control_jacobian, post_relative_state, relative_state
from shield.values.value_function import world_values

LOW, HIGH = EV_CONTROL_BOX.low, EV_CONTROL_BOX.high
# One small configuration shared by the tests (one compilation per HV count).
SMALL = dict(n_samples=256, horizon=25, n_record=8)


def _obs(ego, hvs=None, posts=POSTS_XY):
    hvs = np.zeros((0, 4)) if hvs is None else np.asarray(hvs, float).reshape(-1, 4)
    return {"ego": np.asarray(ego, float), "hvs": hvs, "posts": np.asarray(posts, float)}


# An HV in the target lane 1.8 m west of the EV's turn, driving east: close enough that many
# rollouts enter the guard, far enough that the current state is not below the threshold.
HVS_NEAR = np.array([[0.3, -0.75, 0.0, 1.5], [-5.0, -0.75, 0.0, 1.0]])


# --- configuration ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"horizon": 0},
        {"n_samples": 1},
        {"noise_std": (0.5, 0.0)},
        {"noise_std": -1.0},
        {"temperature": 0.0},
        {"threshold": float("nan")},
        {"n_iterations": 0},
        {"n_posts": -1},
        {"n_record": 10**6},
    ],
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        MPPIConfig(**bad)


def test_config_broadcasts_scalar_noise():
    assert MPPIConfig(noise_std=0.3).noise_std == (0.3, 0.3)


def test_factory_rejects_unknown_option(tiny_value_functions):
    with pytest.raises(ValueError, match="unknown"):
        make_dualguard_mppi(tiny_value_functions, n_sample=10)
    with pytest.raises(ValueError):
        DualGuardMPPIPlanner(object())


def test_registered_by_name(tiny_value_functions):
    assert "dualguard_mppi" in planner_names()
    planner = make_planner("dualguard_mppi", game="paper", value_functions=tiny_value_functions, **SMALL)
    assert isinstance(planner, DualGuardMPPIPlanner) and planner.name == "dualguard_mppi"


# --- the safe control and the critical constraint -----------------------------------------


def test_safe_control_maximises_lie_derivative_over_the_box():
    rng = np.random.default_rng(0)
    lga = rng.normal(size=(200, 2))
    lga[:20, 0] = 0.0  # value insensitive to w: keep the sample's w
    lga[20:40, 1] = 0.0
    fallback = rng.uniform(-2, 2, size=(200, 2))  # partly outside the box: must be clipped
    u = np.asarray(safe_control(jnp.asarray(lga), jnp.asarray(fallback)))
    assert np.all(u >= LOW - 1e-6) and np.all(u <= HIGH + 1e-6)
    corners = np.array(list(itertools.product(*zip(LOW, HIGH))))
    best = np.max(lga @ corners.T, axis=1)
    np.testing.assert_allclose(np.sum(lga * u, axis=1), best, atol=1e-5)
    clipped = np.clip(fallback, LOW, HIGH)
    np.testing.assert_allclose(u[:20, 0], clipped[:20, 0], atol=1e-6)
    np.testing.assert_allclose(u[20:40, 1], clipped[20:40, 1], atol=1e-6)


def _ego_samples(count, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 4, count), rng.uniform(-1.2, 1.2, count),
                            rng.uniform(-np.pi, np.pi, count), rng.uniform(0, 4, count)])


def test_critical_constraint_is_the_minimum_over_hvs_and_posts(tiny_value_functions):
    vfs = tiny_value_functions
    ego = _ego_samples(300, 1)
    posts = POSTS_XY[8:14]
    v_min, lga = jax.jit(guard_constraint)(vfs, jnp.asarray(ego), jnp.asarray(HVS_NEAR), jnp.asarray(posts))
    reference = world_values(vfs, ego, HVS_NEAR, posts)
    np.testing.assert_allclose(np.asarray(v_min), np.asarray(reference.min), atol=1e-5)
    # L_GA V of the argmin constraint, recomputed from the value functions' gradients.
    x_h = relative_state(ego[:, None, :], HVS_NEAR)
    x_p = post_relative_state(ego[:, None, :], posts)
    _, g_h = jax.jit(type(vfs.hv).value_and_grad)(vfs.hv, x_h)
    _, g_p = jax.jit(type(vfs.post).value_and_grad)(vfs.post, x_p)
    lie = np.concatenate([np.einsum("kmd,kmdc->kmc", g_h, hv_control_jacobian(x_h)),
                          np.einsum("kmd,kmdc->kmc", g_p, post_control_jacobian(x_p))], axis=1)
    values = np.concatenate([np.asarray(reference.hv), np.asarray(reference.post)], axis=1)
    expected = lie[np.arange(len(ego)), np.argmin(values, axis=1)]
    np.testing.assert_allclose(np.asarray(lga), expected, atol=1e-4)
    # Without HVs and posts nothing constrains the EV.
    v_none, lga_none = guard_constraint(vfs, jnp.asarray(ego), jnp.zeros((0, 4)), jnp.zeros((0, 2)))
    assert np.all(np.isinf(np.asarray(v_none))) and np.all(np.asarray(lga_none) == 0)


def _nearest(ego, posts, count):
    """The ``count`` posts nearest to each of ``ego (..., 4)``, by numpy: ``(..., count, 2)``."""
    order = np.argsort(np.linalg.norm(posts - ego[..., None, :2], axis=-1), axis=-1)[..., :count]
    return posts[order]


# V_min over HVs and the given per-state posts, vmapped over the states' batch axes.
_values_per_state = jax.jit(
    lambda vfs, ego, hvs, posts: jax.vmap(lambda e, p: world_values(vfs, e, hvs, p).min)(ego, posts)
)


def test_critical_constraint_selects_the_nearest_posts_of_each_state(tiny_value_functions):
    ego = _ego_samples(200, 2)
    posts = np.asarray(POSTS_XY)
    v_min, _ = jax.jit(guard_constraint, static_argnums=4)(
        tiny_value_functions, jnp.asarray(ego), jnp.asarray(HVS_NEAR), jnp.asarray(posts), 4)
    expected = _values_per_state(tiny_value_functions, ego, HVS_NEAR, _nearest(ego, posts, 4))
    np.testing.assert_allclose(np.asarray(v_min), np.asarray(expected), atol=1e-5)


# --- the planner ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def planner(tiny_value_functions):
    return make_dualguard_mppi(tiny_value_functions, **SMALL)


def test_act_requires_reset_and_valid_observation(tiny_value_functions):
    fresh = make_dualguard_mppi(tiny_value_functions, **SMALL)
    with pytest.raises(ValueError, match="reset"):
        fresh.act(_obs(EV_INITIAL_STATE))
    with pytest.raises(ValueError):
        fresh.reset({"ego": np.zeros(4)}, seed=0)
    fresh.reset(_obs(EV_INITIAL_STATE), seed=0)
    with pytest.raises(ValueError):
        fresh.act(_obs([0.0, np.nan, 0.0, 1.0]))


def test_rollouts_never_keep_a_sampled_control_below_the_threshold(planner, tiny_value_functions):
    ego = np.array([1.3, 0.3, -2.0, 1.0])  # mid-turn, heading into the HVs' lane
    obs = _obs(ego, HVS_NEAR)
    planner.reset(obs, seed=3)
    action, record = planner.act(obs)
    step = planner.last_step
    roll = jax.tree_util.tree_map(np.asarray, step.rollouts)
    threshold = planner.config.threshold
    k, n = roll.values.shape
    assert (k, n) == (SMALL["n_samples"], SMALL["horizon"])

    # The returned values are V_min at the state each control starts from, HVs at that time
    # and the posts nearest to it; recomputed with the shield's own query (world_values).
    posts = np.asarray(planner.last_posts)
    hv_t = hv_states_over_horizon(jnp.asarray(HVS_NEAR), n)  # (n, M, 4)
    starts = np.swapaxes(roll.states[:, :-1], 0, 1)  # (n, K, 4)
    near = _nearest(starts, posts, planner.config.n_posts)  # (n, K, n_posts, 2)
    recomputed = np.stack([np.asarray(_values_per_state(tiny_value_functions, starts[t], hv_t[t], near[t]))
                           for t in range(n)], axis=1)
    np.testing.assert_allclose(roll.values, recomputed, atol=1e-4)

    below = roll.values < threshold
    assert 0.02 < below.mean() < 0.98, "the scene must exercise both branches of the guard"
    np.testing.assert_array_equal(roll.replaced, below)
    # Above the threshold the sampled control is kept exactly ...
    np.testing.assert_array_equal(roll.controls[~below], roll.sampled[~below])
    # ... below it, the control is the safe control of the critical constraint at that state.
    lga = jax.jit(jax.vmap(guard_constraint, in_axes=(None, 0, 0, None, None)), static_argnums=4)(
        tiny_value_functions, jnp.asarray(starts), hv_t, jnp.asarray(posts), planner.config.n_posts)[1]
    expected = np.swapaxes(np.asarray(safe_control(lga, jnp.swapaxes(jnp.asarray(roll.sampled), 0, 1))), 0, 1)
    np.testing.assert_allclose(roll.controls[below], expected[below], atol=1e-6)
    assert np.any(np.abs(roll.controls[below] - roll.sampled[below]) > 1e-3)

    # The rollouts' states follow the controls actually used.
    from planners.diffusion_planner import unicycle_rollout

    again = np.asarray(jax.vmap(unicycle_rollout, in_axes=(None, 0))(jnp.asarray(ego, jnp.float32),
                                                                          jnp.asarray(roll.controls)))
    np.testing.assert_allclose(roll.states, again, atol=1e-4)

    # The MPPI update is the weighted mean of the *replaced* controls.
    weights = np.asarray(step.weights, dtype=float)
    used_mean = np.tensordot(weights, np.asarray(to_normalised(roll.controls, EV_CONTROL_BOX)), axes=1)
    sampled_mean = np.tensordot(weights, np.asarray(to_normalised(roll.sampled, EV_CONTROL_BOX)), axes=1)
    np.testing.assert_allclose(np.asarray(step.z), used_mean, atol=1e-4)
    assert np.max(np.abs(used_mean - sampled_mean)) > 1e-3


def test_switching_filter_executes_the_safe_control_below_the_threshold(planner, tiny_value_functions):
    # An HV 0.9 m ahead in the EV's own lane, closing: V at the current state is low.
    ego = np.array([2.0, -0.75, 0.0, 1.0])
    hvs = np.array([[2.9, -0.75, np.pi, 1.5], [-20.0, -0.75, 0.0, 1.0]])
    obs = _obs(ego, hvs)
    planner.reset(obs, seed=0)
    action, record = planner.act(obs)
    assert record.info["filter_active"] and record.info["value_now"] < planner.config.threshold
    posts = np.asarray(planner.last_posts)
    _, lga = jax.jit(guard_constraint, static_argnums=4)(
        tiny_value_functions, jnp.asarray(ego), jnp.asarray(hvs), jnp.asarray(posts), planner.config.n_posts)
    expected = np.asarray(safe_control(lga, jnp.asarray(record.nominal_controls[0])))
    np.testing.assert_allclose(action, expected, atol=1e-6)
    np.testing.assert_allclose(record.executed_control, action)
    box = planner.config.control_box
    assert np.all(action >= box.low) and np.all(action <= box.high)  # exactly, in float64
    assert np.any(np.isin(action, np.concatenate([box.low, box.high])))  # bang-bang: on a bound

    # Far from everything the filter passes the MPPI control through.
    far = _obs([-16.0, -0.75, 0.0, 1.0], np.array([[-30.0, -0.75, 0.0, 1.0], [-40.0, -0.75, 0.0, 1.0]]))
    planner.reset(far, seed=0)
    action, record = planner.act(far)
    assert not record.info["filter_active"] and record.info["value_now"] >= planner.config.threshold
    np.testing.assert_allclose(action, record.nominal_controls[0], atol=1e-6)


def test_planner_respects_its_bounds(planner):
    obs = _obs(EV_INITIAL_STATE, HVS_NEAR)
    planner.reset(obs, seed=1)
    for _ in range(3):
        action, record = planner.act(obs)
        roll = planner.last_step.rollouts
        for controls in (action[None], record.nominal_controls, np.asarray(roll.controls).reshape(-1, 2)):
            assert np.all(controls >= LOW - 1e-6) and np.all(controls <= HIGH + 1e-6)
        speeds = np.asarray(roll.states)[..., 3]
        assert np.all(speeds >= SPEED_MIN - 1e-5) and np.all(speeds <= SPEED_MAX + 1e-5)
        assert record.nominal_controls.shape == (SMALL["horizon"], 2)
        assert record.nominal_states.shape == (SMALL["horizon"] + 1, 4)
        assert record.candidate_states.shape == (SMALL["n_record"], SMALL["horizon"] + 1, 4)
        assert record.timings["total"] > 0 and np.all(np.isfinite(record.nominal_states))


def test_solved_step_without_hvs_heads_for_the_target_lane(tiny_value_functions):
    planner = make_dualguard_mppi(tiny_value_functions, n_iterations_cold=30, **SMALL)
    obs = _obs(EV_INITIAL_STATE)
    planner.reset(obs, seed=0)
    action, record = planner.act(obs)
    assert action[0] > 0.3, "a left U-turn from heading π starts with a positive yaw rate"
    end = record.nominal_states[-1]
    assert end[1] < -0.3, f"the plan must end in the lower lane, ends at y = {end[1]:.2f}"
    # 2.5 s of horizon do not finish the turn, but it is more than half done, on the left.
    heading_error = abs((end[2] - GOAL_STATE[2] + np.pi) % (2 * np.pi) - np.pi)
    assert heading_error < np.pi / 2 and np.sin(end[2]) <= 0.0
    assert not record.info["filter_active"]


def test_closed_loop_episode_runs_to_its_end(tiny_value_functions):
    planner = make_dualguard_mppi(tiny_value_functions, **SMALL)
    env = gymnasium.make("uturn-v0", config={"episode_steps": 12})
    try:
        obs, _ = env.reset(seed=4, options={"hv_modes": ["oblivious", "adversarial"]})
        planner.reset(obs, seed=4)
        done, steps, clearance = False, 0, np.inf
        while not done:
            action, record = planner.act(obs)
            assert env.action_space.contains(action.astype(env.action_space.dtype))
            obs, _, terminated, truncated, info = env.step(action)
            done, steps = terminated or truncated, steps + 1
            clearance = min(clearance, info["clearance_hv_footprint"].min(), info["clearance_post_footprint"].min())
            assert steps <= 12
        # It ends by truncation after all 12 steps, not by a collision or leaving the road.
        assert steps == 12 and truncated and not terminated
        assert not info["collision"] and info["collided_with"] is None and not info["off_road"]
        assert clearance > 0.0, f"the EV came within {clearance:.3f} m of contact"
        assert info["hv_modes"] == ("oblivious", "adversarial")
    finally:
        env.close()


def test_the_guard_reads_the_divider_as_posts(tiny_value_functions):
    from highway_uturn.geometry import divider_segments
    from planners.base import posts_with_walls

    planner = DualGuardMPPIPlanner(tiny_value_functions, MPPIConfig(**SMALL))
    walls = divider_segments(POSTS_XY)
    observation = {"ego": np.array([2.0, 0.7, np.pi, 0.5]), "hvs": np.zeros((0, 4)), "posts": POSTS_XY.copy(),
                   "divider": walls}
    planner.reset(observation, 0)
    planner.act(observation)
    np.testing.assert_array_equal(planner.last_posts, posts_with_walls(POSTS_XY, walls))
