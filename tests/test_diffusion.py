"""The model-based diffusion core (planners.diffusion) on problems whose answer is known."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import ControlBox
from planners.diffusion import (
    CostOutput,
    DiffusionConfig,
    cold_start,
    forward_noise,
    make_denoiser,
    noise_schedule,
    normalised_weights,
    to_normalised,
    to_physical,
    warm_start,
    warm_start_shift,
)

# A planar double integrator: state [px, py, vx, vy], control [ax, ay] in [-4, 4]^2 (m/s²).
DI_DT = 0.1
DI_HORIZON = 10
DI_TARGET = np.array([0.3, -0.2])
DI_BOX = ControlBox(-4.0, 4.0, -4.0, 4.0)
DI_EFFORT = 1e-2


def di_rollout(x0, controls):
    def step(x, u):
        v = x[2:] + DI_DT * u
        p = x[:2] + DI_DT * x[2:] + 0.5 * DI_DT**2 * u
        nxt = jnp.concatenate([p, v])
        return nxt, nxt

    _, xs = jax.lax.scan(step, x0, controls)
    return jnp.concatenate([x0[None], xs], axis=0)


def di_cost(controls, states, params):
    target = params
    pos_err = jnp.sum((states[..., 1:, :2] - target) ** 2, axis=(-1, -2))
    vel_final = jnp.sum(states[..., -1, 2:] ** 2, axis=-1)
    total = pos_err + vel_final + DI_EFFORT * jnp.sum(controls**2, axis=(-1, -2))
    return CostOutput(total, jnp.full(total.shape, jnp.inf))


def di_optimum(x0: np.ndarray) -> tuple[np.ndarray, float]:
    """Exact minimiser of the quadratic double-integrator cost (least squares, box inactive)."""
    n = DI_HORIZON
    # states are affine in u: x_{k} = A^k x0 + sum_j A^{k-1-j} B u_j
    a = np.array([[1, 0, DI_DT, 0], [0, 1, 0, DI_DT], [0, 0, 1, 0], [0, 0, 0, 1]])
    b = np.array([[0.5 * DI_DT**2, 0], [0, 0.5 * DI_DT**2], [DI_DT, 0], [0, DI_DT]])
    rows, rhs = [], []
    for k in range(1, n + 1):
        m = np.zeros((4, 2 * n))
        for j in range(k):
            m[:, 2 * j : 2 * j + 2] = np.linalg.matrix_power(a, k - 1 - j) @ b
        free = np.linalg.matrix_power(a, k) @ x0
        rows.append(m[:2])
        rhs.append(DI_TARGET - free[:2])
        if k == n:
            rows.append(m[2:])
            rhs.append(-free[2:])
    rows.append(np.sqrt(DI_EFFORT) * np.eye(2 * n))
    rhs.append(np.zeros(2 * n))
    u = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    u = u.reshape(n, 2)
    states = np.asarray(di_rollout(jnp.asarray(x0), jnp.asarray(u)))
    cost = float(di_cost(jnp.asarray(u)[None], jnp.asarray(states)[None], jnp.asarray(DI_TARGET)).total[0])
    return u, cost


def small_config(**kw) -> DiffusionConfig:
    base = dict(horizon=DI_HORIZON, n_samples=512, n_denoise=60, n_warm=5, n_record=8, control_box=DI_BOX)
    base.update(kw)
    return DiffusionConfig(**base)


def run_cold(config, seed=0, x0=np.zeros(4)):
    denoise = make_denoiser(config, di_rollout, di_cost)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return denoise(cold_start(config, k1), jnp.asarray(x0, jnp.float32), jnp.asarray(DI_TARGET), k2, config.n_denoise)


def test_finds_the_known_optimum_of_a_double_integrator():
    u_star, j_star = di_optimum(np.zeros(4))
    assert np.abs(u_star).max() < 4.0  # the box is inactive: the least-squares answer is the optimum
    result = run_cold(small_config())
    j = float(result.cost)
    # Zero control costs 10 * |target|^2 = 1.3; the optimum about a third of it.
    assert j_star < j < j_star + 0.05 * (1.3 - j_star)
    np.testing.assert_allclose(np.asarray(result.states[-1, :2]), np.asarray(DI_TARGET), atol=0.05)


def test_cost_falls_over_the_denoising_steps():
    config = small_config()
    steps = np.asarray(run_cold(config).step_cost)
    assert steps.shape == (config.n_denoise,) and np.all(np.isfinite(steps))
    quarter = config.n_denoise // 4
    assert steps[-quarter:].mean() < steps[:quarter].mean()
    assert steps[-1] < steps[0]


def test_deterministic_under_a_seed_and_different_across_seeds():
    config = small_config()
    a, b, c = run_cold(config, 3), run_cold(config, 3), run_cold(config, 4)
    np.testing.assert_array_equal(np.asarray(a.controls), np.asarray(b.controls))
    assert not np.array_equal(np.asarray(a.controls), np.asarray(c.controls))


def test_controls_stay_in_the_box():
    box = ControlBox(-0.1, 0.2, -0.05, 0.05)  # tight: the optimum wants more
    config = small_config(control_box=box, n_samples=64, n_denoise=10)
    result = run_cold(config)
    u = np.asarray(result.controls)
    assert np.all(u[:, 0] >= -0.1 - 1e-6) and np.all(u[:, 0] <= 0.2 + 1e-6)
    assert np.all(np.abs(u[:, 1]) <= 0.05 + 1e-6)


def test_reverse_step_is_the_papers_update():
    """z_{i-1} = (z_i + (1 - ab_i) score) / sqrt(a_i) equals sqrt(ab_{i-1}) zbar (module docstring)."""
    sched = noise_schedule(small_config())
    rng = np.random.default_rng(0)
    z, zbar = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    for i in (1, 7, 60):
        ab, a = sched.alpha_bar[i], sched.alpha[i]
        score = (-z + np.sqrt(ab) * zbar) / (1 - ab)
        paper = (z + (1 - ab) * score) / np.sqrt(a)
        np.testing.assert_allclose(paper, np.sqrt(sched.alpha_bar[i - 1]) * zbar, rtol=1e-10)


def test_schedule_is_the_linear_beta_one():
    config = small_config(beta_start=1e-4, beta_end=1e-2, n_denoise=100)
    sched = noise_schedule(config)
    assert sched.alpha_bar[0] == 1.0 and sched.alpha_bar.shape == (101,)
    np.testing.assert_allclose(1 - sched.alpha[1:], np.linspace(1e-4, 1e-2, 100))
    assert np.all(np.diff(sched.alpha_bar) < 0) and np.all(np.diff(sched.sigma) > 0)


def test_weights_favour_low_cost_and_ignore_scale_and_offset():
    costs = jnp.array([3.0, 1.0, 2.0, 10.0])
    w = np.asarray(normalised_weights(costs, 0.1, 1e-6))
    assert np.isclose(w.sum(), 1.0) and np.argmax(w) == 1
    w2 = np.asarray(normalised_weights(100.0 * costs + 7.0, 0.1, 1e-6))
    np.testing.assert_allclose(w, w2, rtol=1e-5)
    equal = np.asarray(normalised_weights(jnp.ones(4), 0.1, 1e-6))
    np.testing.assert_allclose(equal, 0.25)
    with_inf = np.asarray(normalised_weights(jnp.array([1.0, jnp.inf, 2.0]), 0.1, 1e-6))
    assert np.all(np.isfinite(with_inf)) and with_inf[1] <= with_inf[2]


def test_normalisation_round_trip():
    box = ControlBox(-1.0, 1.0, -0.5, 2.0)
    u = jnp.array([[0.3, 1.5], [-1.0, -0.5]])
    np.testing.assert_allclose(np.asarray(to_physical(to_normalised(u, box), box)), np.asarray(u), atol=1e-6)
    np.testing.assert_allclose(np.asarray(to_normalised(jnp.array([1.0, 2.0]), box)), [1.0, 1.0])


def test_warm_start_uses_the_previous_plan():
    config = small_config()
    z_prev = jnp.asarray(np.random.default_rng(1).uniform(-0.8, 0.8, (DI_HORIZON, 2)), jnp.float32)
    shifted = np.asarray(warm_start_shift(z_prev))
    np.testing.assert_array_equal(shifted[:-1], np.asarray(z_prev)[1:])
    np.testing.assert_array_equal(shifted[-1], np.asarray(z_prev)[-1])
    ab = noise_schedule(config).alpha_bar[config.n_warm]
    draws = np.stack([np.asarray(warm_start(config, z_prev, jax.random.PRNGKey(s))) for s in range(200)])
    np.testing.assert_allclose(draws.mean(0), np.sqrt(ab) * shifted, atol=4 * np.sqrt((1 - ab) / 200))
    np.testing.assert_allclose(draws.std(0).mean(), np.sqrt(1 - ab), rtol=0.15)
    one = forward_noise(jnp.asarray(shifted), float(ab), jax.random.PRNGKey(0))
    assert one.shape == shifted.shape


def test_warm_start_after_a_shifted_problem_stays_near_the_previous_plan():
    """A warm start with few steps refines the previous plan: it ends near it, not elsewhere."""
    config = small_config()
    denoise = make_denoiser(config, di_rollout, di_cost)
    cold = run_cold(config)
    z_ws = warm_start(config, cold.z, jax.random.PRNGKey(5))
    warm = denoise(z_ws, jnp.zeros(4), jnp.asarray(DI_TARGET), jax.random.PRNGKey(6), config.n_warm)
    assert np.isfinite(warm.step_cost[: config.n_warm]).all() and np.isnan(warm.step_cost[config.n_warm :]).all()
    dist_prev = np.abs(np.asarray(warm.z) - np.asarray(warm_start_shift(cold.z))).mean()
    fresh = np.asarray(jax.random.normal(jax.random.PRNGKey(9), (DI_HORIZON, 2)))
    assert dist_prev < 0.2 * np.abs(fresh - np.asarray(warm_start_shift(cold.z))).mean()


def test_candidate_states_and_shapes():
    result = run_cold(small_config())
    assert result.controls.shape == (DI_HORIZON, 2)
    assert result.states.shape == (DI_HORIZON + 1, 4)
    assert result.candidate_states.shape == (8, DI_HORIZON + 1, 4)
    assert np.all(np.asarray(result.candidate_states[:, 0]) == 0.0)  # all start at x0


@pytest.mark.parametrize(
    "kw",
    [dict(horizon=0), dict(n_samples=1), dict(n_warm=200), dict(beta_end=1.5), dict(temperature=0.0),
     dict(n_record=10_000), dict(control_box=ControlBox(1.0, -1.0, -1.0, 1.0))],
)
def test_bad_config_raises(kw):
    with pytest.raises(ValueError):
        small_config(**kw)


def test_bounded_defaults_follow_their_bound():
    assert DiffusionConfig().record_count == 32 and DiffusionConfig().warm_steps == 5  # the paper's N_ws
    small = DiffusionConfig(n_samples=16, n_denoise=3)
    assert small.record_count == 16 and small.warm_steps == 3
    # dataclasses.replace keeps them derived, not frozen at the old bound's value.
    assert replace(DiffusionConfig(), n_samples=16, n_denoise=2).record_count == 16
    assert replace(DiffusionConfig(), n_denoise=2).warm_steps == 2
    assert DiffusionConfig(n_samples=16, n_record=4, n_warm=2).record_count == 4
    with pytest.raises(ValueError, match=r"n_record must be in \[0, n_samples = 16\], got 32"):
        DiffusionConfig(n_samples=16, n_record=32)
    with pytest.raises(ValueError, match=r"n_warm must be in \[1, n_denoise = 3\], got 5"):
        DiffusionConfig(n_denoise=3, n_warm=5)
    with pytest.raises(ValueError, match="n_warm"):
        DiffusionConfig(n_warm=0)


def test_warm_start_rejects_wrong_shape():
    with pytest.raises(ValueError):
        warm_start(small_config(), jnp.zeros((3, 2)), jax.random.PRNGKey(0))


def test_an_anchor_at_the_optimum_is_taken_and_no_anchors_change_nothing():
    """A few cheap steps from a poor start cannot find the optimum alone; with the optimum as
    an anchor they return it (the softmax puts nearly all weight on the cheapest candidate).
    Without anchors the result equals that of an empty anchor array, bit for bit."""
    u_star, j_star = di_optimum(np.zeros(4))
    config = small_config(n_samples=64)
    denoise = make_denoiser(config, di_rollout, di_cost)
    z_start, x0, key = jnp.zeros((DI_HORIZON, 2)), jnp.zeros(4), jax.random.PRNGKey(2)
    alone = denoise(z_start, x0, jnp.asarray(DI_TARGET), key, 3)
    anchor = to_normalised(jnp.asarray(u_star, jnp.float32), DI_BOX)[None]
    anchored = denoise(z_start, x0, jnp.asarray(DI_TARGET), key, 3, anchor)
    assert float(anchored.cost) < j_star + 0.01 < float(alone.cost)
    empty = denoise(z_start, x0, jnp.asarray(DI_TARGET), key, 3, jnp.zeros((0, DI_HORIZON, 2)))
    np.testing.assert_array_equal(np.asarray(empty.controls), np.asarray(alone.controls))
    with pytest.raises(ValueError, match="anchors leave no noisy candidate"):
        denoise(z_start, x0, jnp.asarray(DI_TARGET), key, 3, jnp.zeros((63, DI_HORIZON, 2)))
