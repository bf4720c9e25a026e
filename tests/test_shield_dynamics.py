"""shield.values.dynamics: the hj games' (EV–HV, lane, post) optimal control and disturbance over
speed-limited boxes.

At a speed bound the acceleration that would leave ``[SPEED_MIN, SPEED_MAX]`` is not
available (a stopped EV cannot "brake" into negative speeds), for the EV's control and the
HV's disturbance alike; the Hamiltonian is checked against brute force over the corners of
those restricted boxes.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, SPEED_MAX, SPEED_MIN
from shield.values.dynamics import HvGameDynamics, LaneGameDynamics, PostGameDynamics
from shield.values.lane import DEFAULT_BAND

HV_GAME, LANE_GAME, POST_GAME = HvGameDynamics(), LaneGameDynamics(), PostGameDynamics()
LANE_BOX = DEFAULT_BAND.disturbance_box(HV_CONTROL_BOX)  # d = [c, a_h], c ∈ [cos 0.3, 1]
SPEEDS = [SPEED_MIN - 0.1, SPEED_MIN, 2.0, SPEED_MAX, SPEED_MAX + 0.1]


def _limited(box, speed):
    """``(low, high)`` of ``[w, a]`` at ``speed``: by the module docstring's rule, in numpy."""
    low, high = box.low.copy(), box.high.copy()
    if speed <= SPEED_MIN:
        low[1] = max(low[1], 0.0)
    if speed >= SPEED_MAX:
        high[1] = min(high[1], 0.0)
    return low, high


def _corners(low, high):
    return [np.array(u) for u in itertools.product((low[0], high[0]), (low[1], high[1]))]


def _np_hv_matrices(x):
    px, py, phi, v, vh = x
    f0 = np.array([-v + vh * np.cos(phi), vh * np.sin(phi), 0, 0, 0])
    g_a = np.array([[py, 0], [-px, 0], [-1, 0], [0, 1], [0, 0]], float)
    g_b = np.array([[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]], float)
    return f0, g_a, g_b


def _np_lane_matrices(x):
    s, y, psi, v, vh = x
    f0 = np.array([v * np.cos(psi), v * np.sin(psi), 0, 0, 0])
    g_a = np.array([[0, 0], [0, 0], [1, 0], [0, 1], [0, 0]], float)
    g_b = np.array([[-vh, 0], [0, 0], [0, 0], [0, 0], [0, 1]], float)
    return f0, g_a, g_b


GAMES = {"hv": (HV_GAME, _np_hv_matrices, HV_CONTROL_BOX), "lane": (LANE_GAME, _np_lane_matrices, LANE_BOX)}


def _hv_state(rng, v, vh):
    return np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0, 2 * np.pi), v, vh])


@pytest.mark.parametrize("game", sorted(GAMES))
@pytest.mark.parametrize("v, vh", itertools.product(SPEEDS, SPEEDS))
def test_two_player_hamiltonian_is_max_min_over_the_speed_limited_corners(game, v, vh):
    dynamics, matrices, d_box = GAMES[game]
    rng = np.random.default_rng(int(10 * (v + 1) + 100 * (vh + 1)))
    for _ in range(8):
        x, grad = _hv_state(rng, v, vh), rng.normal(size=5)
        f0, g_a, g_b = matrices(x)
        controls, disturbances = _corners(*_limited(EV_CONTROL_BOX, v)), _corners(*_limited(d_box, vh))
        brute = max(min(grad @ (f0 + g_a @ u + g_b @ d) for d in disturbances) for u in controls)
        u_best = max(controls, key=lambda u: grad @ g_a @ u)
        d_best = min(disturbances, key=lambda d: grad @ g_b @ d)
        xs, gs = jnp.asarray(x, jnp.float32), jnp.asarray(grad, jnp.float32)
        u, d = (np.asarray(z, float) for z in dynamics.optimal_control_and_disturbance(xs, 0.0, gs))
        np.testing.assert_allclose(u, u_best, rtol=1e-6)
        # The best corner, or on a tie (the lane game at v_h = 0 cannot use c) an equally good one.
        d_low, d_high = _limited(d_box, vh)
        assert np.all(d >= d_low - 1e-7) and np.all(d <= d_high + 1e-7)
        assert grad @ g_b @ d == pytest.approx(grad @ g_b @ d_best, rel=1e-5, abs=1e-6)
        if np.all(np.abs(grad @ g_b) > 1e-6):
            np.testing.assert_allclose(d, d_best, rtol=1e-6)
        assert float(dynamics.hamiltonian(xs, 0.0, 0.0, gs)) == pytest.approx(brute, rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("v", SPEEDS)
def test_post_game_hamiltonian_is_max_over_the_speed_limited_corners(v):
    rng = np.random.default_rng(int(10 * (v + 1)))
    for _ in range(8):
        px, py = rng.uniform(-3, 3, 2)
        x, grad = np.array([px, py, v]), rng.normal(size=3)
        f0 = np.array([-v, 0, 0])
        g_a = np.array([[py, 0], [-px, 0], [0, 1]])
        controls = _corners(*_limited(EV_CONTROL_BOX, v))
        u_best = max(controls, key=lambda u: grad @ g_a @ u)
        xs, gs = jnp.asarray(x, jnp.float32), jnp.asarray(grad, jnp.float32)
        u, d = POST_GAME.optimal_control_and_disturbance(xs, 0.0, gs)
        np.testing.assert_allclose(np.asarray(u), u_best, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(d), [0.0])
        brute = max(grad @ (f0 + g_a @ u) for u in controls)
        assert float(POST_GAME.hamiltonian(xs, 0.0, 0.0, gs)) == pytest.approx(brute, rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("game", sorted(GAMES))
def test_a_stopped_ev_cannot_brake_and_a_fast_one_cannot_accelerate(game):
    dynamics = GAMES[game][0]
    # ∂V/∂v < 0 (slower is safer): the EV wants a = a_min, but at v = 0 the best it has is 0.
    slower_is_safer = jnp.array([0.0, 0.0, 0.0, -1.0, 0.0])
    faster_is_safer = -slower_is_safer
    u, _ = dynamics.optimal_control_and_disturbance(jnp.array([1.0, 0.5, 1.0, SPEED_MIN, 1.0]), 0.0, slower_is_safer)
    assert float(u[1]) == 0.0
    u, _ = dynamics.optimal_control_and_disturbance(jnp.array([1.0, 0.5, 1.0, 1.0, 1.0]), 0.0, slower_is_safer)
    assert float(u[1]) == EV_CONTROL_BOX.a_min
    u, _ = dynamics.optimal_control_and_disturbance(jnp.array([1.0, 0.5, 1.0, SPEED_MAX, 1.0]), 0.0, faster_is_safer)
    assert float(u[1]) == 0.0
    u, _ = dynamics.optimal_control_and_disturbance(jnp.array([1.0, 0.5, 1.0, 1.0, 1.0]), 0.0, faster_is_safer)
    assert float(u[1]) == EV_CONTROL_BOX.a_max


def test_a_stopped_ev_cannot_brake_in_the_post_game():
    # The post game: speed is component 2.
    u, _ = POST_GAME.optimal_control_and_disturbance(jnp.array([1.0, 0.5, SPEED_MIN]), 0.0, jnp.array([0.0, 0.0, -1.0]))
    assert float(u[1]) == 0.0
    u, _ = POST_GAME.optimal_control_and_disturbance(jnp.array([1.0, 0.5, 1.0]), 0.0, jnp.array([0.0, 0.0, -1.0]))
    assert float(u[1]) == EV_CONTROL_BOX.a_min
    u, _ = POST_GAME.optimal_control_and_disturbance(jnp.array([1.0, 0.5, SPEED_MAX]), 0.0, jnp.array([0.0, 0.0, 1.0]))
    assert float(u[1]) == 0.0


@pytest.mark.parametrize("game", sorted(GAMES))
def test_a_stopped_hv_cannot_brake_and_a_fast_one_cannot_accelerate(game):
    dynamics, _, d_box = GAMES[game]
    # ∂V/∂v_h > 0: the HV (minimising) wants a_h = a_min; stopped it can only hold, a_h = 0.
    hv_slower_is_safer = jnp.array([0.0, 0.0, 0.0, 0.0, -1.0])
    hv_faster_is_safer = -hv_slower_is_safer
    best = dynamics.optimal_control_and_disturbance
    _, d = best(jnp.array([1.0, 0.5, 1.0, 1.0, SPEED_MIN]), 0.0, hv_faster_is_safer)
    assert float(d[1]) == 0.0
    _, d = best(jnp.array([1.0, 0.5, 1.0, 1.0, 2.0]), 0.0, hv_faster_is_safer)
    assert float(d[1]) == d_box.a_min
    _, d = best(jnp.array([1.0, 0.5, 1.0, 1.0, SPEED_MAX]), 0.0, hv_slower_is_safer)
    assert float(d[1]) == 0.0
    _, d = best(jnp.array([1.0, 0.5, 1.0, 1.0, 2.0]), 0.0, hv_slower_is_safer)
    assert float(d[1]) == d_box.a_max
    # The EV's speed bound does not limit the HV, nor the HV's the EV.
    _, d = best(jnp.array([1.0, 0.5, 1.0, SPEED_MIN, 2.0]), 0.0, hv_faster_is_safer)
    assert float(d[1]) == d_box.a_min
    u, _ = best(jnp.array([1.0, 0.5, 1.0, 2.0, SPEED_MIN]), 0.0, jnp.array([0.0, 0.0, 0.0, -1.0, 0.0]))
    assert float(u[1]) == EV_CONTROL_BOX.a_min


def test_the_dynamics_are_the_games():
    rng = np.random.default_rng(5)
    x = _hv_state(rng, 1.5, 0.7)
    u, d = np.array([0.3, -0.4]), np.array([0.1, 0.6])
    f0, g_a, g_b = _np_hv_matrices(x)
    got = HV_GAME(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(d, jnp.float32), 0.0)
    np.testing.assert_allclose(np.asarray(got), f0 + g_a @ u + g_b @ d, rtol=1e-5, atol=1e-6)
    f0, g_a, g_b = _np_lane_matrices(x)
    d_lane = np.array([0.98, 0.6])
    got = LANE_GAME(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(d_lane, jnp.float32), 0.0)
    np.testing.assert_allclose(np.asarray(got), f0 + g_a @ u + g_b @ d_lane, rtol=1e-5, atol=1e-6)
    xp = np.array([1.0, -2.0, 1.5])
    got = POST_GAME(jnp.asarray(xp, jnp.float32), jnp.asarray(u, jnp.float32), jnp.zeros(1), 0.0)
    np.testing.assert_allclose(np.asarray(got), [-1.5 + -2.0 * 0.3, -1.0 * 0.3, -0.4], rtol=1e-6)


def test_equal_boxes_compare_and_hash_equal():
    assert HvGameDynamics() == HV_GAME and hash(HvGameDynamics()) == hash(HV_GAME)
    assert PostGameDynamics() == POST_GAME and hash(PostGameDynamics()) == hash(POST_GAME)
    assert LaneGameDynamics() == LANE_GAME and hash(LaneGameDynamics()) == hash(LANE_GAME)
    assert HvGameDynamics(hv_box=EV_CONTROL_BOX) != HV_GAME
    assert LaneGameDynamics() != HV_GAME
    assert PostGameDynamics() != HV_GAME
