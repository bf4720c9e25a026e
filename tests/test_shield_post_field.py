"""shield.values.post_field: the world-frame minimum over fixed posts, against the exact per-post values."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import POSTS_XY
from shield.values.post_field import build_post_field
from shield.values.relative import post_relative_state
from shield.values.value_function import fix_hv_speeds, fixed_speed_world_values, world_values

POSTS = np.asarray(POSTS_XY[7:13], np.float32)  # both sides of the opening
LO, HI = (-6.0, -2.0), (9.0, 2.0)


def _exact(post_vf, ego, posts=POSTS):
    return jnp.min(post_vf.value(post_relative_state(jnp.asarray(ego)[..., None, :], jnp.asarray(posts))), axis=-1)


def _states(n, seed, lo=LO, hi=HI):
    rng = np.random.default_rng(seed)
    return np.column_stack([
        rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n), rng.uniform(-4, 8, n), rng.uniform(0, 4, n),
    ]).astype(np.float32)


@pytest.fixture(scope="module")
def field(tiny_value_functions):
    return build_post_field(tiny_value_functions.post, POSTS, LO, HI, spacing=0.25, n_headings=32)


def test_lattice_holds_the_exact_minimum_over_the_posts(tiny_value_functions, field):
    assert field.ndim == 4 and field.periodic == (False, False, True, False)
    assert field.shape[3] == tiny_value_functions.post.shape[2]  # the post game's speed nodes
    nodes = np.stack(np.meshgrid(*field.grid.coordinates(), indexing="ij"), axis=-1).astype(np.float32)
    np.testing.assert_allclose(field.values, _exact(tiny_value_functions.post, nodes), atol=1e-5)
    assert field.metadata["kind"] == "post_field" and len(field.metadata["posts"]) == len(POSTS)


def test_between_nodes_close_to_exact_and_closer_when_finer(tiny_value_functions, field):
    ego = _states(4000, 1)
    exact = _exact(tiny_value_functions.post, ego)
    error = np.abs(np.asarray(field.value(ego) - exact))
    finer = build_post_field(tiny_value_functions.post, POSTS, LO, HI, spacing=0.125, n_headings=64)
    finer_error = np.abs(np.asarray(finer.value(ego) - exact))
    assert error.mean() < 0.05 and np.quantile(error, 0.99) < 0.3
    assert finer_error.mean() < 0.6 * error.mean()
    # Heading is periodic: θ and θ + 2π are the same state.
    shifted = ego.copy()
    shifted[:, 2] += 2 * math.pi
    np.testing.assert_allclose(field.value(shifted), field.value(ego), atol=1e-5)


def test_outside_the_bounds_the_query_is_clamped_onto_them(field):
    ego = _states(50, 2)
    far = ego.copy()
    far[:, 1] = HI[1] + 5.0
    edge = ego.copy()
    edge[:, 1] = HI[1]
    values, grads = field.value_and_grad(far)
    np.testing.assert_allclose(values, field.value(edge), atol=1e-6)
    assert np.all(np.isfinite(values)) and np.all(np.asarray(grads) == 0.0)


def test_world_values_with_the_field_add_one_post_column(tiny_value_functions, field):
    ego = jnp.asarray(_states(30, 3).reshape(10, 3, 4))
    hvs = jnp.asarray([[1.0, -0.7, 0.0, 1.2], [-3.0, -0.7, 0.0, 0.8]], jnp.float32)
    with_field = fix_hv_speeds(tiny_value_functions, hvs[:, 3], field)
    got = fixed_speed_world_values(with_field, ego, hvs, jnp.zeros((0, 2), jnp.float32))
    assert got.post.shape == (10, 3, 1)
    np.testing.assert_allclose(got.post[..., 0], field.value(ego), atol=1e-6)
    exact = world_values(tiny_value_functions, ego, hvs, jnp.asarray(POSTS))
    np.testing.assert_allclose(got.hv, exact.hv, atol=1e-5)
    np.testing.assert_allclose(got.min, jnp.minimum(exact.hv.min(-1), got.post[..., 0]), atol=1e-6)
    # Posts given explicitly come first, the field's minimum last.
    both = fixed_speed_world_values(with_field, ego, hvs, jnp.asarray(POSTS[:2]))
    assert both.post.shape == (10, 3, 3)
    np.testing.assert_allclose(both.post[..., :2], exact.post[..., :2], atol=1e-5)
    alone = fix_hv_speeds(tiny_value_functions, hvs[:0, 3], field)
    assert fixed_speed_world_values(alone, ego, hvs[:0], jnp.zeros((0, 2))).min.shape == (10, 3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"posts": np.zeros((0, 2))}, "shape"),
        ({"posts": np.zeros((3,))}, "shape"),
        ({"posts": np.array([[0.0, np.nan]])}, "non-finite"),
        ({"lo": (1.0, -2.0), "hi": (0.0, 2.0)}, "lo < hi"),
        ({"spacing": 0.0}, "spacing"),
        ({"n_headings": 2}, "n_headings"),
    ],
)
def test_bad_arguments_are_refused(tiny_value_functions, kwargs, match):
    args = {"posts": POSTS, "lo": LO, "hi": HI} | kwargs
    with pytest.raises(ValueError, match=match):
        build_post_field(tiny_value_functions.post, **args)
    with pytest.raises(ValueError, match="3D"):
        build_post_field(tiny_value_functions.hv, POSTS, LO, HI)
