"""shield.filters.constraints: the CBVF constraint terms against a numpy assembly from the spec's
matrices (tests/_shield_helpers.py), and the choice of the critical constraint."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from _shield_helpers import DiskValue, np_hv_terms, np_post_terms, np_relative_hv, np_relative_post
from highway_uturn.constants import HV_CONTROL_BOX, ControlBox
from shield.filters.constraints import constraint_terms, critical_constraint

HV_VF = DiskValue(5, 0.6, c_phi=0.3, c_v=-0.2, c_vh=-0.15)
POST_VF = DiskValue(3, 0.4, c_v=-0.1)


def _np_terms(ego, hvs, posts, n_posts, hv_box=HV_CONTROL_BOX):
    """``(values, lga, drift, post_index)`` at one EV state, from numpy and the stand-ins."""
    values, lga, drift = [], [], []
    for hv in hvs:
        x = np_relative_hv(ego, hv)
        v, g = HV_VF.np_value_and_grad(x)
        l_ga, l_f0, d_min = np_hv_terms(g, x, hv_box.low, hv_box.high)
        values.append(v), lga.append(l_ga), drift.append(l_f0 + d_min)
    order = np.argsort(np.linalg.norm(posts - ego[:2], axis=-1), kind="stable")
    index = order[: len(posts) if n_posts is None else n_posts]
    for i in index:
        x = np_relative_post(ego, posts[i])
        v, g = POST_VF.np_value_and_grad(x)
        l_ga, l_f0, _ = np_post_terms(g, x)
        values.append(v), lga.append(l_ga), drift.append(l_f0)
    return np.array(values), np.array(lga).reshape(-1, 2), np.array(drift), index


def _scene(seed):
    rng = np.random.default_rng(seed)
    ego = np.column_stack([rng.uniform(-2, 3, 6), rng.uniform(-1, 1, 6), rng.uniform(-np.pi, np.pi, 6),
                           rng.uniform(0, 3, 6)])
    hvs = np.column_stack([rng.uniform(-3, 3, 2), rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi, 2),
                           rng.uniform(0.5, 2, 2)])
    posts = np.column_stack([np.arange(-3.0, 5.0), np.zeros(8)])
    return ego, hvs, posts


@pytest.mark.parametrize("n_posts", [None, 3, 0])
@pytest.mark.parametrize("hv_box", [HV_CONTROL_BOX, ControlBox(-0.1, 0.3, -2.0, 0.5)])
def test_constraint_terms_match_the_numpy_assembly(n_posts, hv_box):
    ego, hvs, posts = _scene(0)
    terms = constraint_terms(HV_VF, POST_VF, jnp.asarray(ego), jnp.asarray(hvs), jnp.asarray(posts), n_posts,
                             hv_box=hv_box)
    k = 2 + (8 if n_posts is None else n_posts)
    assert terms.values.shape == (6, k) and terms.lga.shape == (6, k, 2) and terms.drift.shape == (6, k)
    for i, e in enumerate(ego):
        values, lga, drift, index = _np_terms(e, hvs, posts, n_posts, hv_box)
        np.testing.assert_array_equal(np.asarray(terms.post_index[i]), index)
        np.testing.assert_allclose(np.asarray(terms.values[i]), values, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(terms.lga[i]), lga, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(terms.drift[i]), drift, rtol=1e-5, atol=1e-5)


def test_constraint_terms_by_hand():
    # EV at the origin heading east at 1 m/s; an HV 2 m ahead heading north at 0.5 m/s:
    # x_r = [2, 0, π/2, 1, 0.5]. V = 2 − 0.6 + 0.3 cos φ_r − 0.2 v − 0.15 v_h = 1.125,
    # ∇V = [1, 0, −0.3 sin φ_r, −0.2, −0.15] = [1, 0, −0.3, −0.2, −0.15]:
    # L_GA V = [py_r·1 − px_r·0 − (−0.3), −0.2] = [0.3, −0.2]; L_f0 V = −v + v_h cos φ_r = −1;
    # min over u_h of [−0.3, −0.15]·u_h = −0.3 π/18 − 0.15 (the HV box's upper corner).
    # Posts (V = |p| − 0.4 − 0.1 v) at (1, 1) and (0, 1), the nearer first:
    # (0, 1): V = 0.5, ∇V = [0, 1, −0.1], L_GA V = [0·1 − 1·0, −0.1], L_f0 V = 0;
    # (1, 1): V = √2 − 0.5, ∇V = [1/√2, 1/√2, −0.1], L_GA V = [0, −0.1], L_f0 V = −1/√2.
    terms = constraint_terms(HV_VF, POST_VF, jnp.array([0.0, 0.0, 0.0, 1.0]),
                             jnp.array([[2.0, 0.0, np.pi / 2, 0.5]]), jnp.array([[1.0, 1.0], [0.0, 1.0]]))
    np.testing.assert_allclose(terms.values, [1.125, 0.5, np.sqrt(2) - 0.5], atol=1e-6)
    np.testing.assert_allclose(terms.lga, [[0.3, -0.2], [0, -0.1], [0, -0.1]], atol=1e-6)
    np.testing.assert_allclose(terms.drift, [-1.0 - 0.3 * np.pi / 18 - 0.15, 0.0, -1 / np.sqrt(2)], atol=1e-6)
    np.testing.assert_array_equal(terms.post_index, [1, 0])


def test_a_disturbance_that_matters_lowers_the_drift_term():
    # V rises with φ_r and v_h: the HV lowers it at its box's lower bounds by |∂V| · half-width.
    ego, hv = jnp.array([0.0, 0.0, 0.0, 1.0]), jnp.array([[2.0, 0.0, 0.0, 1.0]])
    plain = constraint_terms(DiskValue(5, 0.6), DiskValue(3, 0.4), ego, hv, jnp.zeros((0, 2)))
    sensitive = constraint_terms(DiskValue(5, 0.6, c_vh=0.5), DiskValue(3, 0.4), ego, hv, jnp.zeros((0, 2)))
    # φ_r = 0: ∂V/∂φ_r = 0 either way; ∂V/∂v_h = 0.5 -> min over a_h ∈ [−1, 1] is −0.5.
    np.testing.assert_allclose(sensitive.drift - plain.drift, [-0.5], atol=1e-6)


def test_no_hvs_no_posts_and_neither():
    ego, hvs, posts = _scene(1)
    only_posts = constraint_terms(HV_VF, POST_VF, jnp.asarray(ego), jnp.zeros((0, 4)), jnp.asarray(posts), 2)
    only_hvs = constraint_terms(HV_VF, POST_VF, jnp.asarray(ego), jnp.asarray(hvs), jnp.asarray(posts), 0)
    both = constraint_terms(HV_VF, POST_VF, jnp.asarray(ego), jnp.asarray(hvs), jnp.asarray(posts), 2)
    np.testing.assert_allclose(only_posts.values, np.asarray(both.values)[:, 2:], rtol=1e-6)
    np.testing.assert_allclose(only_hvs.values, np.asarray(both.values)[:, :2], rtol=1e-6)
    assert only_hvs.post_index.shape == (6, 0)
    neither = constraint_terms(HV_VF, POST_VF, jnp.asarray(ego), jnp.zeros((0, 4)), jnp.zeros((0, 2)))
    assert neither.values.shape == (6, 0) and neither.lga.shape == (6, 0, 2) and neither.drift.shape == (6, 0)
    assert neither.post_index.shape == (6, 0)


# --- critical_constraint ------------------------------------------------------------------


@pytest.mark.parametrize("xp", [np, jnp])
def test_critical_constraint_is_the_lowest_finite_value(xp):
    values = np.array([[0.5, -0.2, 0.1], [0.3, np.nan, 0.4], [np.inf, 2.0, -1.0], [-3.0, 1.0, 0.2]])
    lga = np.arange(24, dtype=float).reshape(4, 3, 2)
    lga[2, 2, 1] = np.nan  # row 2's lowest value has a broken gradient: skipped
    lga[3, 0, 0] = np.inf  # as row 3's
    v_min, g, index = critical_constraint(xp.asarray(values), xp.asarray(lga), xp=xp)
    np.testing.assert_array_equal(np.asarray(index), [1, 0, 1, 2])
    np.testing.assert_allclose(np.asarray(v_min), [-0.2, 0.3, 2.0, 0.2])
    np.testing.assert_allclose(np.asarray(g), lga[[0, 1, 2, 3], [1, 0, 1, 2]])


@pytest.mark.parametrize("xp", [np, jnp])
def test_critical_constraint_without_a_usable_constraint(xp):
    values = np.array([[np.nan, np.inf], [1.0, -np.inf]])
    lga = np.ones((2, 2, 2))
    lga[1, 0] = np.nan  # row 1: a finite value with a NaN gradient, and −inf
    v_min, g, index = critical_constraint(xp.asarray(values), xp.asarray(lga), xp=xp)
    np.testing.assert_array_equal(np.asarray(index), [-1, -1])
    assert np.all(np.isposinf(np.asarray(v_min)))
    np.testing.assert_array_equal(np.asarray(g), np.zeros((2, 2)))
    # No constraint at all (no HV, no post).
    v_min, g, index = critical_constraint(xp.zeros((3, 0)), xp.zeros((3, 0, 2)), xp=xp)
    assert np.asarray(v_min).shape == (3,) and np.all(np.isposinf(np.asarray(v_min)))
    np.testing.assert_array_equal(np.asarray(g), np.zeros((3, 2)))
    np.testing.assert_array_equal(np.asarray(index), [-1, -1, -1])
