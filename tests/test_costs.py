"""The U-turn planners' costs (planners.costs) against the paper's formulas."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import DT, GOAL_STATE, POSTS_XY
from highway_uturn.geometry import hv_clearance_footprint, post_clearance_footprint
from highway_uturn.kinematics import constant_velocity
from planners.costs import (
    CostWeights,
    Scene,
    boundary_cost,
    clearance_margins,
    goal_cost,
    hj_margins,
    make_cost,
    performance_cost,
    predict_constant_velocity,
    rule_cost,
    safety_penalty,
    spin_cost,
)

W = CostWeights()


def test_paper_weights():
    assert W.q_diag == (0.0, 20.0, 5.0, 1.0)
    assert (W.gamma_turn, W.gamma_b, W.gamma_spin, W.c_v, W.gamma, W.lambda_s) == (50, 20, 1, 5, 10, 1)
    np.testing.assert_array_equal(W.goal, GOAL_STATE)
    assert (W.y_min, W.y_max) == (-1.5, 1.5)


def test_goal_cost_ignores_px_and_wraps_heading():
    g = np.array(GOAL_STATE)
    a = jnp.asarray(g + [5.0, 0, 0, 0])
    assert float(goal_cost(a, W)) == pytest.approx(0.0)
    # Headings just left and right of ±π: the same error magnitude after wrapping.
    s1 = jnp.asarray([2.0, -0.7, math.pi - 0.1, 0.5])
    s2 = jnp.asarray([2.0, -0.7, -math.pi + 0.1, 0.5])
    assert float(goal_cost(s1, W)) == pytest.approx(float(goal_cost(s2, W)), rel=1e-5)
    assert float(goal_cost(s1, W)) == pytest.approx(5.0 * (math.pi - 0.1) ** 2, rel=1e-5)
    # Heading 2π − 0.2 is 0.2 rad from the goal, not 2π − 0.2.
    s3 = jnp.asarray([2.0, -0.7, 2 * math.pi - 0.2, 0.5])
    assert float(goal_cost(s3, W)) == pytest.approx(5.0 * 0.04, rel=1e-4)
    s4 = jnp.asarray([0.0, 0.3, 0.0, 1.5])
    assert float(goal_cost(s4, W)) == pytest.approx(20.0 * 1.0 + 1.0 * 1.0, rel=1e-5)


def test_rule_boundary_spin():
    east_upper = jnp.asarray([0.0, 0.75, 0.0, 1.0])
    west_upper = jnp.asarray([0.0, 0.75, math.pi, 1.0])
    east_lower = jnp.asarray([0.0, -0.75, 0.0, 1.0])
    assert float(rule_cost(east_upper, W)) == pytest.approx(50 * 0.75)
    assert float(rule_cost(west_upper, W)) == 0.0 and float(rule_cost(east_lower, W)) == 0.0
    assert float(boundary_cost(jnp.asarray([0, 1.7, 0, 0.0]), W)) == pytest.approx(20 * 0.04, rel=1e-5)
    assert float(boundary_cost(jnp.asarray([0, -1.6, 0, 0.0]), W)) == pytest.approx(20 * 0.01, rel=1e-4)
    assert float(boundary_cost(jnp.asarray([0, 1.4, 0, 0.0]), W)) == 0.0
    standing, moving = jnp.asarray([0, 0, 0, 0.0]), jnp.asarray([0, 0, 0, 1.0])
    w = jnp.asarray([0.5, 0.0])
    assert float(spin_cost(standing, w, W)) == pytest.approx(0.25)
    assert float(spin_cost(moving, w, W)) == pytest.approx(0.25 * math.exp(-5.0), rel=1e-5)


def test_performance_cost_sums_parts_with_u_k_paired_to_x_k_plus_1():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 6, 4)) + [0, 0, 0, 1.0]
    controls = rng.normal(size=(3, 5, 2))
    weights = CostWeights(w_goal=0.3, w_reg=2.0)
    reached = jnp.asarray(states[:, 1:])
    expected = np.sum(
        0.3 * np.asarray(goal_cost(reached, weights))
        + 2.0
        * np.asarray(
            rule_cost(reached, weights) + boundary_cost(reached, weights) + spin_cost(reached, jnp.asarray(controls), weights)
        ),
        axis=-1,
    )
    got = np.asarray(performance_cost(jnp.asarray(controls), jnp.asarray(states), weights))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # The current state x_0 does not matter.
    states2 = states.copy()
    states2[:, 0] += 10.0
    np.testing.assert_allclose(np.asarray(performance_cost(jnp.asarray(controls), jnp.asarray(states2), weights)), got)


def test_safety_penalty_is_gamma_lambda_hinge():
    margins = jnp.asarray([[0.5, -0.2, -0.1, 0.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(np.asarray(safety_penalty(margins, W)), [10 * 0.3, 0.0], rtol=1e-5)
    half = CostWeights(lambda_s=0.5)
    np.testing.assert_allclose(np.asarray(safety_penalty(margins, half)), [1.5, 0.0], rtol=1e-5)


def test_constant_velocity_prediction():
    hvs = jnp.asarray([[-4.0, -0.75, 0.0, 1.5], [0.0, 0.0, math.pi / 2, 1.0]])
    pred = np.asarray(predict_constant_velocity(hvs, 3, DT))
    assert pred.shape == (3, 2, 4)
    np.testing.assert_allclose(pred[:, 0, 0], [-3.85, -3.7, -3.55], atol=1e-6)
    np.testing.assert_allclose(pred[:, 1, 1], [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(pred[:, :, 2:], np.broadcast_to(np.asarray(hvs)[:, 2:], (3, 2, 2)))
    # The shared model at t = dt, 2 dt, 3 dt, bit for bit.
    shared = np.asarray(constant_velocity(hvs, DT * jnp.arange(1, 4), xp=jnp))
    np.testing.assert_array_equal(pred.view(np.uint32), shared.view(np.uint32))


def _scene(vfs=None):
    hvs = jnp.asarray([[-1.0, -0.75, 0.0, 1.0]])
    return Scene(predict_constant_velocity(hvs, 4), jnp.asarray(POSTS_XY[9:11]), vfs)


def test_clearance_margins_match_geometry():
    rng = np.random.default_rng(2)
    states = jnp.asarray(rng.uniform(-2, 2, size=(5, 5, 4)))
    scene = _scene()
    got = np.asarray(clearance_margins(states, scene))
    ego = np.asarray(states[:, 1:])
    hv = hv_clearance_footprint(ego[:, :, None], np.asarray(scene.hv_predictions)[None], xp=np)
    post = post_clearance_footprint(ego[:, :, None], np.asarray(scene.posts)[None, None], xp=np)
    np.testing.assert_allclose(got, np.minimum(hv.min(-1), post.min(-1)), rtol=1e-5, atol=1e-6)


class _Values:
    def __init__(self, hv, post):
        self.hv, self.post = hv, post
        self.min = jnp.minimum(hv.min(-1), post.min(-1))


def _standin_values(vfs, ego, hvs, posts):
    """V = centre distance − offset: shapes as shield.value_function.world_values."""
    d_hv = jnp.linalg.norm(ego[..., None, :2] - hvs[..., :2], axis=-1) - vfs
    d_post = jnp.linalg.norm(ego[..., None, :2] - posts, axis=-1) - vfs
    return _Values(d_hv, d_post)


def test_hj_margins_query_every_hv_and_post_at_the_reached_states():
    rng = np.random.default_rng(3)
    states = jnp.asarray(rng.uniform(-2, 2, size=(7, 5, 4)))
    scene = _scene(vfs=0.5)
    got = np.asarray(hj_margins(states, scene, _standin_values))
    assert got.shape == (7, 4)
    ego = np.asarray(states[:, 1:, :2])
    d_hv = np.linalg.norm(ego[:, :, None] - np.asarray(scene.hv_predictions)[None, :, :, :2], axis=-1).min(-1)
    d_post = np.linalg.norm(ego[:, :, None] - np.asarray(scene.posts)[None, None], axis=-1).min(-1)
    np.testing.assert_allclose(got, np.minimum(d_hv, d_post) - 0.5, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("safety", ["hj", "distance", "none"])
def test_make_cost_adds_the_right_penalty(safety):
    rng = np.random.default_rng(4)
    states = jnp.asarray(rng.uniform(-2, 2, size=(6, 5, 4)))
    controls = jnp.asarray(rng.uniform(-1, 1, size=(6, 4, 2)))
    scene = _scene(vfs=0.5)
    out = make_cost(W, safety, _standin_values)(controls, states, scene)
    perf = np.asarray(performance_cost(controls, states, W))
    if safety == "none":
        np.testing.assert_allclose(np.asarray(out.total), perf, rtol=1e-6)
        assert np.all(np.isinf(np.asarray(out.safety)))
        return
    margins = hj_margins(states, scene, _standin_values) if safety == "hj" else clearance_margins(states, scene)
    np.testing.assert_allclose(np.asarray(out.total), perf + np.asarray(safety_penalty(margins, W)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.safety), np.asarray(margins).min(-1), rtol=1e-6)


def test_bad_input_raises():
    with pytest.raises(ValueError):
        make_cost(W, "potential")
    with pytest.raises(ValueError):
        CostWeights(w_goal=-1.0)
    with pytest.raises(ValueError):
        CostWeights(q_diag=(1.0, 2.0))
