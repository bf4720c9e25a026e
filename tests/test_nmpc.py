"""Tests of the NMPC baseline (planners.nmpc, planners.nmpc_problem)."""

from __future__ import annotations

import casadi as ca
import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import (
    DT,
    EV_CONTROL_BOX,
    FOOTPRINT_HV_RADIUS,
    FOOTPRINT_POST_RADIUS,
    GOAL_STATE,
    OPENING_X_MAX,
    OPENING_X_MIN,
    POINT_MODEL_HV_RADIUS,
    POSTS_XY,
    SPEED_MAX,
    SPEED_MIN,
    SUCCESS_LATERAL_TOL,
)
from highway_uturn.geometry import hv_clearance_footprint, nearest_posts, post_clearance_footprint
from highway_uturn.kinematics import constant_velocity, unicycle_step, wrap_angle
from planners.base import PlanRecord
from planners.nmpc import BRAKE_CONTROL, NMPCPlanner, make_nmpc, rollout
from planners.nmpc_problem import (
    CORNER_GAP,
    CORNER_HV_MARGIN,
    DEFAULT_HV_MARGIN,
    DEFAULT_POST_MARGIN,
    NMPCConfig,
    body_circle_centres,
    smooth_max0,
    trajectory_cost,
    zoh_unicycle_step,
)

START = np.array([2.0, 0.7, -np.pi, 0.5])  # EV_INITIAL_STATE as the env reports it (wrapped)
TOL = 1e-4  # m: the NLP's constraint tolerance mapped to distances, with room


def _obs(ego=START, hvs=np.zeros((0, 4))):
    return {"ego": np.asarray(ego, float), "hvs": np.asarray(hvs, float).reshape(-1, 4), "posts": POSTS_XY}


@pytest.fixture(scope="module")
def planner() -> NMPCPlanner:
    return NMPCPlanner()


# --- the model ---------------------------------------------------------------------------


def test_casadi_step_is_the_simulator_step():
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    step = ca.Function("F", [x, u], [zoh_unicycle_step(x, u, DT)])
    rng = np.random.default_rng(0)
    yaw_rates = np.concatenate([rng.uniform(-1.0, 1.0, 200), rng.uniform(-0.02, 0.02, 200), [0.0, 0.01, -0.01]])
    for w in yaw_rates:
        state = np.array([rng.uniform(-5, 5), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 3.8)])
        control = np.array([w, rng.uniform(-1, 1)])  # keeps v inside the bounds over one period
        ours = np.asarray(step(state, control)).ravel()
        theirs = unicycle_step(state, control)
        difference = ours - theirs
        difference[2] = wrap_angle(difference[2])  # the NLP does not wrap the heading
        assert np.max(np.abs(difference)) < 1e-12


def test_smooth_max_bounds_max_from_above_within_half_eps():
    x = np.linspace(-2, 2, 401)
    eps = 0.05
    smooth = smooth_max0(x, eps)
    assert np.all(smooth >= np.maximum(x, 0))
    assert np.all(smooth - np.maximum(x, 0) <= eps / 2 + 1e-15)


def _wait_planner():
    from planners.costs import CostWeights

    return NMPCPlanner(weights=CostWeights(gamma_opening=4.0, gamma_edge=2.0))


@pytest.mark.parametrize("which", ["defaults", "wait terms"])
def test_nlp_objective_matches_numpy_cost(planner, which):
    problem = (planner if which == "defaults" else _wait_planner()).problem
    rng = np.random.default_rng(1)
    controls = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high, size=(problem.config.horizon, 2))
    states = rollout(START, controls)
    states[:, 2] = START[2] + np.cumsum(np.r_[0.0, controls[:, 0] * DT])  # continuous heading
    z = problem.pack(states, controls)
    p = np.zeros(problem.layout.size)
    assert float(problem.objective_function(z, p)) == pytest.approx(trajectory_cost(states, controls, problem.config), rel=1e-12)
    # On the rollout of the exact map the defects vanish: the NLP and the simulator agree.
    g = np.asarray(problem.constraint_function(z, p)).ravel()
    assert np.max(np.abs(g[: problem.n_defects])) < 1e-12


def test_cost_heading_term_is_periodic(planner):
    config = planner.problem.config
    states = np.tile(GOAL_STATE, (2, 1))
    turned = states.copy()
    turned[1, 2] += 2 * np.pi
    controls = np.zeros((1, 2))
    assert trajectory_cost(turned, controls, config) == pytest.approx(trajectory_cost(states, controls, config), abs=1e-9)


def test_hv_prediction_and_post_selection():
    planner = NMPCPlanner(horizon=10)
    hvs = np.array([[0.0, -0.75, 0.0, 1.0], [1.0, 0.75, np.pi / 2, 2.0]])
    params = planner._hv_parameters(hvs)  # the shared constant-velocity model, at steps 1..N
    prediction = constant_velocity(hvs, DT * np.arange(1, 11))
    centres = body_circle_centres(np.moveaxis(prediction, -1, 0), 2)
    np.testing.assert_array_equal(params[:, :2, 0, :2], np.stack(centres[0], axis=-1))
    np.testing.assert_array_equal(params[:, :2, 1, :2], np.stack(centres[1], axis=-1))
    np.testing.assert_allclose(prediction[-1, 1], [1.0, 2.75, np.pi / 2, 2.0], atol=1e-12)
    states = np.zeros((11, 4))
    states[:, 0] = 1.4
    post_params, indices = planner._post_parameters(states, POSTS_XY)
    np.testing.assert_array_equal(indices, nearest_posts(states[1:, :2], POSTS_XY, 3))
    assert sorted(post_params[0, :, 0].tolist()) == [-1.0, 0.0, 3.0]


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="collision_model"):
        NMPCConfig(collision_model="box")
    with pytest.raises(ValueError, match="horizon"):
        NMPCConfig(horizon=0)
    with pytest.raises(ValueError, match="unknown NMPC option"):
        NMPCPlanner(horizen=10)
    point = NMPCConfig(collision_model="point", hv_margin=0.05)
    assert point.hv_radius == pytest.approx(POINT_MODEL_HV_RADIUS + 0.05)
    assert NMPCConfig().hv_radius == pytest.approx(FOOTPRINT_HV_RADIUS + DEFAULT_HV_MARGIN)
    assert NMPCConfig().post_radius == pytest.approx(FOOTPRINT_POST_RADIUS + DEFAULT_POST_MARGIN)
    assert 0.02 < CORNER_GAP < 0.021  # the spec's "about 2 cm"
    assert DEFAULT_HV_MARGIN >= CORNER_HV_MARGIN  # the default never drops below both corner gaps


def test_bad_observation_raises(planner):
    with pytest.raises(ValueError, match="lacks"):
        planner.act({"ego": START, "hvs": np.zeros((0, 4))})
    with pytest.raises(ValueError, match="ego"):
        planner.act({"ego": START[:3], "hvs": np.zeros((0, 4)), "posts": POSTS_XY})
    with pytest.raises(ValueError, match="non-finite"):
        planner.act(_obs(ego=[2.0, np.nan, 0.0, 0.5]))


# --- solved steps -----------------------------------------------------------------------


def _check_bounds(record: PlanRecord) -> None:
    states = record.info["solution_states"]
    assert np.all(record.nominal_controls >= EV_CONTROL_BOX.low - 1e-9)
    assert np.all(record.nominal_controls <= EV_CONTROL_BOX.high + 1e-9)
    assert np.all(states[:, 3] >= SPEED_MIN - 1e-6) and np.all(states[:, 3] <= SPEED_MAX + 1e-6)
    # The multiple-shooting states are the exact rollout of the planned controls.
    difference = states - record.nominal_states
    difference[:, 2] = wrap_angle(difference[:, 2])
    assert np.max(np.abs(difference)) < 1e-5


def test_no_hv_step_heads_for_the_target_lane(planner):
    planner.reset(_obs(), seed=0)
    action, record = planner.act(_obs())
    assert record.info["outcome"] == "solved", record.info["solver_status"]
    assert record.nominal_controls.shape == (50, 2) and record.nominal_states.shape == (51, 4)
    assert record.timings["total"] > 0 and record.shield is None
    np.testing.assert_array_equal(action, record.executed_control)
    _check_bounds(record)
    states = record.nominal_states
    assert action[0] > 0  # a left turn: from west towards south
    # The plan reaches the target lane through the opening between the posts...
    assert np.min(np.abs(states[:, 1] - GOAL_STATE[1])) <= SUCCESS_LATERAL_TOL
    crossing = np.argmax(states[:, 1] < 0)
    assert crossing > 0 and OPENING_X_MIN < states[crossing, 0] < OPENING_X_MAX
    # ... and costs less than keeping straight on (zero controls).
    straight = np.zeros((50, 2))
    straight_states = rollout(START, straight)
    straight_states[:, 2] = START[2]
    assert record.info["objective"] < trajectory_cost(straight_states, straight, planner.config)


def test_constraints_hold_at_the_solution(planner):
    # One HV standing where the U-turn ends and one driving east towards the opening.
    hvs = np.array([[1.0, -0.75, 0.0, 0.0], [-2.0, -0.75, 0.0, 1.5]])
    planner.reset(_obs(hvs=hvs), seed=0)
    action, record = planner.act(_obs(hvs=hvs))
    assert record.info["outcome"] == "solved", record.info["solver_status"]
    _check_bounds(record)
    states = record.info["solution_states"]
    prediction = record.info["hv_prediction"]  # (N + 1, M, 4)
    hv_clear = hv_clearance_footprint(states[1:, None, :], prediction[1:])  # (N, M)
    post_clear = post_clearance_footprint(states[1:, None, :], POSTS_XY[None])  # (N, 20)
    hv_margin, post_margin = planner.config.hv_margin, planner.config.post_margin
    assert hv_clear.min() >= hv_margin - TOL and post_clear.min() >= post_margin - TOL
    # Some collision constraint is active.
    assert min(hv_clear.min() - hv_margin, post_clear.min() - post_margin) < 0.02
    assert record.info["constraint_violation"] <= planner.config.constraint_tol


def test_warm_start_needs_fewer_iterations(planner):
    hvs = np.array([[-4.0, -0.75, 0.0, 1.0]])
    planner.reset(_obs(hvs=hvs), seed=0)
    _, first = planner.act(_obs(hvs=hvs))
    ego = unicycle_step(START, first.executed_control)
    hvs_next = constant_velocity(hvs, [DT])[0]
    _, second = planner.act(_obs(ego=ego, hvs=hvs_next))
    assert first.info["outcome"] == second.info["outcome"] == "solved"
    assert second.info["iterations"] < first.info["iterations"]
    assert second.info["counts"]["solved"] == 2


def test_failed_solves_fall_back_to_shifted_plan_then_brake(planner):
    # An HV standing on the EV: every plan collides at step 1, the NLP is infeasible.
    blocked = _obs(hvs=[[START[0] - 0.1, START[1], START[2], 0.0]])
    planner.reset(blocked, seed=0)
    action, record = planner.act(blocked)
    assert record.info["outcome"] == "brake" and not record.info["solver_success"]
    np.testing.assert_array_equal(action, BRAKE_CONTROL)
    assert record.info["counts"]["brake"] == 1

    planner.reset(_obs(), seed=0)
    _, good = planner.act(_obs())
    ego = unicycle_step(START, good.executed_control)
    action, record = planner.act(_obs(ego=ego, hvs=[[ego[0] - 0.1, ego[1], ego[2], 0.0]]))
    assert record.info["outcome"] == "shifted"
    np.testing.assert_allclose(action, good.nominal_controls[1])
    assert record.info["counts"]["shifted"] == 1 and record.info["counts"]["solved"] == 1


def test_more_hvs_than_slots_rebuilds():
    planner = NMPCPlanner(max_hvs=1, horizon=10, posts_per_step=2)
    hvs = np.array([[-4.0, -0.75, 0.0, 1.0], [-7.0, -0.75, 0.0, 1.0], [6.0, 0.75, np.pi, 1.0]])
    planner.reset(_obs(hvs=hvs), seed=0)
    assert planner.problem.layout.max_hvs == 3
    action, record = planner.act(_obs(hvs=hvs))
    assert record.info["outcome"] == "solved"
    assert np.all(np.abs(action) <= EV_CONTROL_BOX.high + 1e-9)
    # reset means reset: the next episode, with one HV, runs on the configured slots again and
    # acts bit for bit as a fresh planner; the grown problem is kept for the next such episode
    grown = planner.problem
    one = _obs(hvs=hvs[:1])
    planner.reset(one, seed=1)
    assert planner.config.max_hvs == 1 and planner.problem.layout.max_hvs == 1
    fresh = NMPCPlanner(max_hvs=1, horizon=10, posts_per_step=2)
    fresh.reset(one, seed=1)
    np.testing.assert_array_equal(planner.act(one)[0], fresh.act(one)[0])
    planner.reset(_obs(hvs=hvs), seed=2)
    assert planner.problem is grown


# --- closed loop -----------------------------------------------------------------------


def test_short_closed_loop_episode_runs_to_its_end(planner):
    steps = 12
    env = gymnasium.make("uturn-v0", config={"episode_steps": steps})
    try:
        obs, _ = env.reset(seed=3)
        planner.reset(obs, seed=3)
        done, count = False, 0
        while not done:
            action, record = planner.act(obs)
            assert np.all(action >= EV_CONTROL_BOX.low) and np.all(action <= EV_CONTROL_BOX.high)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            count += 1
        assert count == steps and truncated and not info["collision"]
        counts = record.info["counts"]
        assert sum(counts[k] for k in ("solved", "feasible_unconverged", "shifted", "brake")) == steps
        assert obs["ego"][1] < START[1]  # it has started its turn towards the lower lane
    finally:
        env.close()


def test_factory_rejects_unknown_options():
    planner = make_nmpc(horizon=5)
    assert planner.name == "nmpc" and planner.config.horizon == 5
    with pytest.raises(ValueError, match="unknown NMPC option"):
        make_nmpc(temperature=0.1)


def test_registered_by_name():
    from planners.registry import make_planner, planner_names

    assert "nmpc" in planner_names()
    # The registry's shared options (grid, sample count) do not apply to the NMPC.
    planner = make_planner("nmpc", grid="tiny", n_samples=10, horizon=5)
    assert isinstance(planner, NMPCPlanner) and planner.config.horizon == 5


def test_nmpc_reads_the_divider_as_posts(planner, monkeypatch):
    from highway_uturn.geometry import divider_segments
    from planners.base import posts_with_walls

    walls = divider_segments(POSTS_XY)
    seen = []
    solve = planner._solve
    monkeypatch.setattr(planner, "_solve", lambda guess, hv, posts, *rest: seen.append(posts) or solve(guess, hv, posts, *rest))
    observation = {"ego": np.array([2.0, 0.7, np.pi, 0.5]), "hvs": np.zeros((0, 4)), "posts": POSTS_XY.copy(),
                   "divider": walls}
    planner.reset(observation, 0)
    planner.act(observation)
    np.testing.assert_array_equal(seen[0], posts_with_walls(POSTS_XY, walls))
