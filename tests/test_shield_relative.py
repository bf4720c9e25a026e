"""shield.values.relative: transforms by hand and the game dynamics against two simulated unicycles."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _shield_helpers import np_relative_hv, np_relative_post
from highway_uturn.constants import HV_CONTROL_BOX
from highway_uturn.kinematics import unicycle_step
from shield.values import relative


def test_relative_state_by_hand():
    ego = jnp.array([1.0, 2.0, math.pi / 2, 1.5])
    hv = jnp.array([1.0, 5.0, math.pi, 0.5])  # 3 m ahead of an EV heading north, facing west
    np.testing.assert_allclose(relative.relative_state(ego, hv), [3.0, 0.0, math.pi / 2, 1.5, 0.5], atol=1e-6)
    hv_left = jnp.array([0.0, 2.0, -math.pi / 2, 2.0])  # 1 m to the EV's left, facing south
    np.testing.assert_allclose(relative.relative_state(ego, hv_left), [0.0, 1.0, math.pi, 1.5, 2.0], atol=1e-6)
    np.testing.assert_allclose(relative.post_relative_state(ego, jnp.array([2.0, 2.0])), [0.0, -1.0, 1.5], atol=1e-6)


def test_relative_state_broadcasts_and_vmaps_to_the_formula():
    rng = np.random.default_rng(7)
    ego = rng.uniform([-3, -3, -4, 0], [3, 3, 4, 4], (7, 4))
    hvs = rng.uniform([-3, -3, -4, 0], [3, 3, 4, 4], (3, 4))
    posts = rng.uniform(-3, 3, (5, 2))
    expected = np.array([[np_relative_hv(e, h) for h in hvs] for e in ego])  # (7, 3, 5)
    got = np.asarray(relative.relative_state(jnp.asarray(ego[:, None, :]), jnp.asarray(hvs)))
    assert got.shape == (7, 3, 5)
    np.testing.assert_allclose(got, expected, atol=2e-6)
    assert np.all((got[..., 2] >= 0) & (got[..., 2] < 2 * np.pi))
    mapped = jax.vmap(relative.relative_state, in_axes=(0, None))(jnp.asarray(ego), jnp.asarray(hvs[1]))
    np.testing.assert_allclose(np.asarray(mapped), expected[:, 1], atol=2e-6)
    got_posts = np.asarray(relative.post_relative_state(jnp.asarray(ego[:, None, :]), jnp.asarray(posts)))
    np.testing.assert_allclose(got_posts, [[np_relative_post(e, q) for q in posts] for e in ego], atol=2e-6)


def test_game_matrices_by_hand():
    x_r = jnp.array([2.0, -1.0, math.pi / 2, 1.5, 0.5])
    np.testing.assert_allclose(relative.hv_drift(x_r), [-1.5, 0.5, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(relative.hv_control_jacobian(x_r), [[-1, 0], [-2, 0], [-1, 0], [0, 1], [0, 0]])
    np.testing.assert_allclose(relative.hv_disturbance_jacobian(x_r), [[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]])
    x_p = jnp.array([2.0, -1.0, 1.5])
    np.testing.assert_allclose(relative.post_drift(x_p), [-1.5, 0, 0])
    np.testing.assert_allclose(relative.post_control_jacobian(x_p), [[-1, 0], [-2, 0], [0, 1]])


def _random_states(rng, n):
    return np.column_stack(
        [rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(0.5, 3.5, n)]
    )


def _second_order_derivative(path, h):
    """d/dt at 0 from samples at 0, h, 2h (one-sided, O(h²)); headings unwrapped."""
    x0, x1, x2 = path(0.0), path(h), path(2 * h)
    return (-3 * x0 + 4 * x1 - x2) / (2 * h), x0


def _unwrap_phi(x, ref):
    x = x.copy()
    x[:, 2] = ref[:, 2] + np.mod(x[:, 2] - ref[:, 2] + np.pi, 2 * np.pi) - np.pi
    return x


@pytest.mark.parametrize("seed", range(3))
def test_hv_game_matches_two_world_frame_unicycles(seed):
    """ẋ_r = f0 + G_A u + G_B u_h equals the derivative of relative_state along two unicycles."""
    rng = np.random.default_rng(seed)
    n, h = 64, 1e-2
    ego, hv = _random_states(rng, n), _random_states(rng, n)
    u = rng.uniform([-1.0, -1.0], [1.0, 1.0], (n, 2))
    u_h = rng.uniform(HV_CONTROL_BOX.low, HV_CONTROL_BOX.high, (n, 2))
    x_ref = np.asarray(relative.relative_state(jnp.asarray(ego, jnp.float32), jnp.asarray(hv, jnp.float32)))

    def path(t):
        e = unicycle_step(ego, u, t) if t else ego
        o = unicycle_step(hv, u_h, t, box=HV_CONTROL_BOX) if t else hv
        x = relative.relative_state(jnp.asarray(e, jnp.float32), jnp.asarray(o, jnp.float32))
        return _unwrap_phi(np.asarray(x, np.float64), x_ref)

    derivative, x0 = _second_order_derivative(path, h)
    x_r = jnp.asarray(x0, jnp.float32)
    model = (
        relative.hv_drift(x_r)
        + jnp.einsum("nij,nj->ni", relative.hv_control_jacobian(x_r), jnp.asarray(u, jnp.float32))
        + jnp.einsum("nij,nj->ni", relative.hv_disturbance_jacobian(x_r), jnp.asarray(u_h, jnp.float32))
    )
    np.testing.assert_allclose(derivative, model, atol=2e-3)


def test_post_game_matches_a_world_frame_unicycle():
    rng = np.random.default_rng(3)
    n, h = 64, 1e-2
    ego = _random_states(rng, n)
    post = jnp.asarray(rng.uniform(-3, 3, (n, 2)), jnp.float32)
    u = rng.uniform([-1.0, -1.0], [1.0, 1.0], (n, 2))

    def path(t):
        e = unicycle_step(ego, u, t) if t else ego
        return np.asarray(relative.post_relative_state(jnp.asarray(e, jnp.float32), post), np.float64)

    derivative, x0 = _second_order_derivative(path, h)
    x_p = jnp.asarray(x0, jnp.float32)
    model = relative.post_drift(x_p) + jnp.einsum(
        "nij,nj->ni", relative.post_control_jacobian(x_p), jnp.asarray(u, jnp.float32)
    )
    np.testing.assert_allclose(derivative, model, atol=2e-3)
