"""The U-turn planners' costs (planners.costs) against the paper's formulas."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import DT, GOAL_STATE, POSTS_XY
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
    assert (W.gamma_opening, W.gamma_edge, W.safety_threshold) == (0.0, 0.0, 0.0)  # ours, off in the paper's setting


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


def _np_wrap(angle):
    """Wrap to [−π, π) through the complex exponential (not the module's modulo)."""
    wrapped = np.angle(np.exp(1j * np.asarray(angle, float)))
    return np.where(np.isclose(wrapped, np.pi), -np.pi, wrapped)


def _np_performance(controls, states, weights):
    """``J_perf`` of each sequence by the paper's formulas, one step at a time in float64."""
    controls, states = np.asarray(controls, float), np.asarray(states, float)
    q, goal = np.asarray(weights.q_diag), np.asarray(weights.goal)
    total = np.zeros(states.shape[:-2])
    for k in range(controls.shape[-2]):
        x, w = states[..., k + 1, :], controls[..., k, 0]  # u_k pairs with x_{k+1}
        error = x - goal
        error[..., 2] = _np_wrap(error[..., 2])
        goal_term = (q * error**2).sum(-1)
        rule = weights.gamma_turn * np.clip(x[..., 1], 0, None) * np.clip(np.cos(x[..., 2]), 0, None)
        over = np.clip(x[..., 1] - weights.y_max, 0, None)
        under = np.clip(weights.y_min - x[..., 1], 0, None)
        boundary = weights.gamma_b * (over**2 + under**2)
        spin = weights.gamma_spin * w**2 * np.exp(-weights.c_v * x[..., 3] ** 2)
        wait = np.clip(x[..., 1], 0, None) * (
            weights.gamma_opening * np.clip(weights.opening_x - x[..., 0], 0, None)
            + weights.gamma_edge * np.clip(np.sin(x[..., 2]), 0, None)
        )
        total += weights.w_goal * goal_term + weights.w_reg * (rule + boundary + spin + wait)
    return total


def test_performance_cost_by_hand():
    # One step, x_1 = [3, 0.5, π/2, 1]: goal 20·1.2² + 5·(π/2)² + 1·0.5², rule 0 (cos = 0),
    # boundary 0, spin 1·0.4²·e^{−5}.
    states = jnp.asarray([[[9.0, 9.0, 9.0, 9.0], [3.0, 0.5, math.pi / 2, 1.0]]])
    controls = jnp.asarray([[[0.4, 0.3]]])
    weights = CostWeights(w_goal=0.3, w_reg=2.0)
    goal = 20 * 1.2**2 + 5 * (math.pi / 2) ** 2 + 0.25
    expected = 0.3 * goal + 2.0 * 0.16 * math.exp(-5.0)
    assert float(performance_cost(controls, states, weights)[0]) == pytest.approx(expected, rel=1e-5)
    # Upper lane heading east, above the road: the rule and boundary terms as well.
    states = jnp.asarray([[[0.0, 0.0, 0.0, 0.0], [0.0, 1.7, 0.0, 0.5]]])
    controls = jnp.asarray([[[0.0, 0.0]]])
    goal = 20 * 2.4**2 + 0.0
    expected = 0.3 * goal + 2.0 * (50 * 1.7 + 20 * 0.2**2)
    assert float(performance_cost(controls, states, weights)[0]) == pytest.approx(expected, rel=1e-5)


def test_performance_cost_sums_parts_with_u_k_paired_to_x_k_plus_1():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 6, 4)) + [0, 0, 0, 1.0]
    states[..., 1] *= 1.5  # some states beyond the road boundaries
    states[..., 2] = rng.uniform(-2 * math.pi, 2 * math.pi, size=(3, 6))  # errors to wrap
    controls = rng.normal(size=(3, 5, 2))
    for weights in (CostWeights(w_goal=0.3, w_reg=2.0), CostWeights(w_goal=0.3, w_reg=2.0, gamma_opening=7.0, opening_x=0.5, gamma_edge=3.0)):
        got = np.asarray(performance_cost(jnp.asarray(controls), jnp.asarray(states), weights))
        np.testing.assert_allclose(got, _np_performance(controls, states, weights), rtol=1e-5)
    # The current state x_0 does not matter.
    states2 = states.copy()
    states2[:, 0] += 10.0
    np.testing.assert_allclose(np.asarray(performance_cost(jnp.asarray(controls), jnp.asarray(states2), weights)), got)


def test_safety_penalty_is_gamma_lambda_hinge():
    margins = jnp.asarray([[0.5, -0.2, -0.1, 0.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(np.asarray(safety_penalty(margins, W)), [10 * 0.3, 0.0], rtol=1e-5)
    half = CostWeights(lambda_s=0.5)
    np.testing.assert_allclose(np.asarray(safety_penalty(margins, half)), [1.5, 0.0], rtol=1e-5)
    # A threshold s_0 charges max(s_0 − s, 0): here 0.3 − 0.5 < 0, then 0.5, 0.4, 0.3; 0 above
    raised = CostWeights(safety_threshold=0.3)
    np.testing.assert_allclose(np.asarray(safety_penalty(margins, raised)), [10 * 1.2, 0.0], rtol=1e-5)


def test_wait_cost_charges_rolling_past_the_opening_and_turning_north_in_the_westbound_lane():
    weights = CostWeights(w_goal=0.0, gamma_turn=0.0, gamma_opening=4.0, opening_x=1.0, gamma_edge=2.0)
    controls = jnp.zeros((1, 1, 2))

    def cost(px, py, theta=math.pi):
        states = jnp.asarray([[[0.0, 0.0, math.pi, 1.0], [px, py, theta, 1.0]]])
        return float(performance_cost(controls, states, weights)[0])

    assert cost(-0.5, 0.75) == pytest.approx(4.0 * 0.75 * 1.5, rel=1e-5)  # 1.5 m past, in the lane
    assert cost(1.5, 0.75) == pytest.approx(0.0, abs=1e-6)  # east of the line, facing west
    assert cost(-0.5, -0.75) == 0.0  # in the target lane: past the opening is where it drives
    assert cost(1.5, 0.75, math.pi / 2) == pytest.approx(2.0 * 0.75, rel=1e-5)  # facing north
    assert cost(1.5, 0.75, -math.pi / 2) == 0.0  # facing south, into the U-turn
    assert cost(1.5, -0.75, math.pi / 2) == 0.0  # north in the target lane: the rule is the westbound lane's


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
    expected = _np_clearance(np.asarray(states), np.asarray(scene.hv_predictions), np.asarray(scene.posts))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_clearance_margins_by_hand():
    # EV at the origin heading east, an HV 2 m ahead facing it: circles 2 − 0.5 apart at the
    # nearest pair, 1.5 − 0.6 = 0.9; a post 1 m to the EV's left: √(1 + 0.25²) − 0.4.
    states = jnp.asarray([[[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]])
    scene = Scene(jnp.asarray([[[2.0, 0.0, math.pi, 1.0]]]), jnp.asarray([[0.0, 1.0]]))
    np.testing.assert_allclose(np.asarray(clearance_margins(states, scene)), [[min(0.9, math.hypot(1, 0.25) - 0.4)]],
                               rtol=1e-6)
    scene = Scene(jnp.asarray([[[2.0, 0.0, math.pi, 1.0]]]), jnp.asarray([[0.0, 3.0]]))
    np.testing.assert_allclose(np.asarray(clearance_margins(states, scene)), [[0.9]], rtol=1e-6)


def _np_clearance(states, hv_predictions, posts):
    """Dual-circle clearance ``(K, N)`` by brute force over every pair of circle centres."""
    def centres(x):
        c, s = np.cos(x[2]), np.sin(x[2])
        return [x[:2] + 0.25 * np.array([c, s]), x[:2] - 0.25 * np.array([c, s])]

    out = np.empty((states.shape[0], states.shape[1] - 1))
    for k in range(states.shape[0]):
        for t in range(states.shape[1] - 1):
            ego = centres(states[k, t + 1])
            hv = [np.linalg.norm(a - b) - 0.6 for h in hv_predictions[t] for a in ego for b in centres(h)]
            post = [np.linalg.norm(a - p) - 0.4 for p in posts for a in ego]
            out[k, t] = min(hv + post)
    return out


class _Values:
    def __init__(self, hv, post):
        self.hv, self.post = hv, post
        self.min = jnp.minimum(hv.min(-1), post.min(-1))


def _standin_values(vfs, ego, hvs, posts):
    """V = centre distance − offset: shapes as shield.values.value_function.world_values."""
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
    perf = _np_performance(controls, states, W)
    if safety == "none":
        np.testing.assert_allclose(np.asarray(out.total), perf, rtol=1e-5)
        assert np.all(np.isinf(np.asarray(out.safety)))
        return
    x, hvs, posts = np.asarray(states), np.asarray(scene.hv_predictions), np.asarray(scene.posts)
    if safety == "hj":  # the stand-in: centre distance − 0.5 to every HV and post
        ego = x[:, 1:, None, :2]
        margins = np.minimum(np.linalg.norm(ego - hvs[None, :, :, :2], axis=-1).min(-1),
                             np.linalg.norm(ego - posts[None, None], axis=-1).min(-1)) - 0.5
    else:
        margins = _np_clearance(x, hvs, posts)
    assert np.any(margins < 0) and np.any(margins > 0), "the draw must exercise both sides of the hinge"
    penalty = W.lambda_s * W.gamma * np.clip(-margins, 0, None).sum(-1)
    np.testing.assert_allclose(np.asarray(out.total), perf + penalty, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.safety), margins.min(-1), rtol=1e-5, atol=1e-6)


def test_bad_input_raises():
    with pytest.raises(ValueError):
        make_cost(W, "potential")
    with pytest.raises(ValueError):
        CostWeights(w_goal=-1.0)
    with pytest.raises(ValueError):
        CostWeights(q_diag=(1.0, 2.0))
