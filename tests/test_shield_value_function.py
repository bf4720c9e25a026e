"""shield.values.value_function: the interpolant, its gradient, out-of-grid answers, jit/vmap, world_values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import POSTS_XY
from shield.values.grids import GameGrid
from shield.values.relative import post_relative_state, relative_state
from shield.values.value_function import (
    SafetyValueFunctions,
    ValueFunction,
    WorldValues,
    fix_hv_speeds,
    fixed_speed_world_values,
    world_values,
)


def _inside(vf: ValueFunction, n: int, seed: int = 0, margin: float = 0.0) -> jnp.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.array(vf.lo) + margin
    hi = np.array(vf.lo) + np.array(vf.spacing) * (np.array(vf.shape) - 1) - margin
    return jnp.asarray(rng.uniform(lo, hi, size=(n, vf.ndim)), dtype=jnp.float32)


@pytest.mark.parametrize("game", ["hv", "post"])
def test_interpolant_matches_hj_reachability(tiny_value_functions, game):
    vf = getattr(tiny_value_functions, game)
    grid = vf.grid.to_hj()
    x = _inside(vf, 500)
    expected = jax.vmap(lambda s: grid.interpolate(vf.values, s))(x)
    for k in range(vf.ndim + 1):
        layout = vf.with_packed_axes(k)
        value, _ = layout.value_and_grad(x)
        np.testing.assert_allclose(value, expected, atol=1e-5, err_msg=f"packed_axes={k}")
        np.testing.assert_allclose(layout.value(x), expected, atol=1e-5)


@pytest.mark.parametrize("game", ["hv", "post"])
def test_gradient_is_the_derivative_of_the_interpolant(tiny_value_functions, game):
    """Inside a cell the interpolant is linear along each axis: central differences are exact."""
    vf = getattr(tiny_value_functions, game)
    rng = np.random.default_rng(1)
    n, d = 300, vf.ndim
    cells = rng.integers(0, np.array(vf.shape) - 1, size=(n, d))
    fractions = rng.uniform(0.2, 0.8, size=(n, d))
    x = jnp.asarray(np.array(vf.lo) + (cells + fractions) * np.array(vf.spacing), dtype=jnp.float32)
    _, grad = jax.jit(lambda v, s: v.value_and_grad(s))(vf, x)
    for i in range(d):
        h = 0.1 * vf.spacing[i]
        step = jnp.zeros(d).at[i].set(h)
        fd = (vf.value(x + step) - vf.value(x - step)) / (2 * h)
        np.testing.assert_allclose(grad[:, i], fd, atol=2e-3, rtol=1e-3, err_msg=f"axis {i}")


def test_heading_is_periodic(tiny_value_functions):
    vf = tiny_value_functions.hv
    x = _inside(vf, 200, seed=2)
    value, grad = vf.value_and_grad(x)
    for shift in (2 * np.pi, -4 * np.pi):
        v2, g2 = vf.value_and_grad(x.at[:, 2].add(shift))
        np.testing.assert_allclose(v2, value, atol=1e-4)
        np.testing.assert_allclose(g2, grad, atol=1e-3)
    # Across the seam φ = 0 ≡ 2π the interpolant is continuous.
    seam = x.at[:, 2].set(0.0)
    np.testing.assert_allclose(vf.value(seam.at[:, 2].set(2 * np.pi - 1e-5)), vf.value(seam), atol=1e-3)


def test_out_of_grid_positions_are_clamped_with_zero_gradient(tiny_value_functions):
    vf = tiny_value_functions.hv
    half = vf.lo[1] + vf.spacing[1] * (vf.shape[1] - 1)
    x = _inside(vf, 100, seed=3)
    far = x.at[:, 0].set(jnp.where(x[:, 0] > 0, 1e3, -1e6)).at[:, 1].set(1e30)
    value, grad = vf.value_and_grad(far)
    assert np.all(np.isfinite(value)) and np.all(grad == 0.0)
    edge = far.at[:, 0].set(jnp.where(x[:, 0] > 0, half, -half)).at[:, 1].set(half)
    np.testing.assert_allclose(value, vf.value(edge), atol=1e-6)


def test_speeds_are_clamped(tiny_value_functions):
    vf = tiny_value_functions.hv
    x = _inside(vf, 100, seed=4)
    low, high = x.at[:, 3].set(-2.0).at[:, 4].set(-0.5), x.at[:, 3].set(9.0).at[:, 4].set(4.5)
    for query, clamped in ((low, x.at[:, 3].set(0.0).at[:, 4].set(0.0)), (high, x.at[:, 3].set(4.0).at[:, 4].set(4.0))):
        value, grad = vf.value_and_grad(query)
        np.testing.assert_allclose(value, vf.value(clamped), atol=1e-6)
        assert np.all(grad[:, 3:] == 0.0)
        assert np.any(grad[:, :3] != 0.0)


def test_batch_shapes_and_bad_input(tiny_value_functions):
    vf = tiny_value_functions.hv
    x = _inside(vf, 24, seed=5)
    flat_value, flat_grad = vf.value_and_grad(x)
    for shape in [(), (24,), (2, 3, 4)]:
        xs = x.reshape(shape + (5,)) if shape else x[0]
        value, grad = vf.value_and_grad(xs)
        assert value.shape == shape and grad.shape == shape + (5,)
        assert vf.value(xs).shape == shape
        # Each element is the query of its own state, wherever it sits in the batch.
        n = int(np.prod(shape))
        np.testing.assert_allclose(np.reshape(value, -1), flat_value[:n], atol=1e-6)
        np.testing.assert_allclose(np.reshape(grad, (-1, 5)), flat_grad[:n], atol=1e-5)
        np.testing.assert_allclose(np.reshape(vf.value(xs), -1), flat_value[:n], atol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        vf.value(jnp.zeros((3, 4)))


def test_pytree_jit_vmap_and_closure(tiny_value_functions):
    vfs = tiny_value_functions
    leaves, treedef = jax.tree_util.tree_flatten(vfs)
    assert len(leaves) == 4 and all(isinstance(leaf, jax.Array) for leaf in leaves)
    assert isinstance(jax.tree_util.tree_unflatten(treedef, leaves), SafetyValueFunctions)
    x = _inside(vfs.hv, 32, seed=6)
    eager = vfs.hv.value_and_grad(x)
    as_argument = jax.jit(lambda v, s: v.hv.value_and_grad(s))(vfs, x)
    closed_over = jax.jit(lambda s: vfs.hv.value_and_grad(s))(x)
    vmapped = jax.vmap(vfs.hv.value_and_grad)(x)
    for result in (as_argument, closed_over, vmapped):
        np.testing.assert_allclose(result[0], eager[0], atol=1e-6)
        np.testing.assert_allclose(result[1], eager[1], atol=1e-5)


def test_world_values(tiny_value_functions):
    vfs = tiny_value_functions
    rng = np.random.default_rng(7)
    ego = jnp.asarray(np.column_stack([rng.uniform(-2, 2, 6), rng.uniform(-1, 1, 6), rng.uniform(-3, 3, 6), rng.uniform(0, 3, 6)]), jnp.float32)
    hvs = jnp.asarray([[0.5, -0.7, 0.0, 1.0], [-3.0, -0.7, 0.1, 2.0]], jnp.float32)
    posts = jnp.asarray(POSTS_XY[8:12], jnp.float32)
    result = world_values(vfs, ego, hvs, posts)
    assert isinstance(result, WorldValues)
    assert result.hv.shape == (6, 2) and result.post.shape == (6, 4) and result.min.shape == (6,)
    np.testing.assert_allclose(result.hv, vfs.hv.value(relative_state(ego[:, None], hvs)), atol=1e-6)
    np.testing.assert_allclose(result.post, vfs.post.value(post_relative_state(ego[:, None], posts)), atol=1e-6)
    np.testing.assert_allclose(result.min, np.minimum(result.hv.min(-1), result.post.min(-1)), atol=1e-6)
    per_sample_hvs = jnp.broadcast_to(hvs, (6, 2, 4))
    np.testing.assert_allclose(world_values(vfs, ego, per_sample_hvs, posts).min, result.min, atol=1e-6)
    single = world_values(vfs, ego[0], hvs, posts)
    assert single.min.shape == () and np.isclose(single.min, result.min[0], atol=1e-6)
    with pytest.raises(ValueError):
        world_values(vfs, ego, hvs[0], posts)


# Linear lattices: a multilinear interpolant reproduces a linear function exactly, so values
# and gradients can be written down by hand. φ_r is periodic: queries stay below its last node.
HV_SLOPE, HV_OFFSET = np.array([0.5, -0.25, 0.125, -0.3, 0.2]), 0.7
POST_SLOPE, POST_OFFSET = np.array([-0.4, 0.6, 0.15]), -0.2


def _linear(grid, slope, offset):
    nodes = np.meshgrid(*grid.coordinates(), indexing="ij")
    values = offset + sum(c * n for c, n in zip(slope, nodes))
    return ValueFunction.from_lattice(values.astype(np.float32), grid)


@pytest.fixture(scope="module")
def linear_value_functions():
    return SafetyValueFunctions(hv=_linear(GameGrid.hv(9, 8, 3, 5.0, "low"), HV_SLOPE, HV_OFFSET),
                                post=_linear(GameGrid.post(9, 3, 5.0, "high"), POST_SLOPE, POST_OFFSET))


@pytest.mark.parametrize("kernel", ["auto", "jax"])
def test_a_linear_lattice_is_interpolated_exactly(linear_value_functions, kernel):
    vfs = linear_value_functions
    rng = np.random.default_rng(13)
    x = rng.uniform([-4.9, -4.9, 0.0, 0.0, 0.0], [4.9, 4.9, 2 * np.pi * 7 / 8, 4.0, 4.0], size=(200, 5))
    hv, post = vfs.hv.with_kernel(kernel), vfs.post.with_kernel(kernel)
    value, grad = hv.value_and_grad(jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(value, x @ HV_SLOPE + HV_OFFSET, atol=2e-5)
    np.testing.assert_allclose(hv.value(jnp.asarray(x, jnp.float32)), x @ HV_SLOPE + HV_OFFSET, atol=2e-5)
    np.testing.assert_allclose(grad, np.broadcast_to(HV_SLOPE, x.shape), atol=2e-5)
    xp = x[:, [0, 1, 3]]
    value, grad = post.value_and_grad(jnp.asarray(xp, jnp.float32))
    np.testing.assert_allclose(value, xp @ POST_SLOPE + POST_OFFSET, atol=2e-5)
    np.testing.assert_allclose(post.value(jnp.asarray(xp, jnp.float32)), xp @ POST_SLOPE + POST_OFFSET, atol=2e-5)
    np.testing.assert_allclose(grad, np.broadcast_to(POST_SLOPE, xp.shape), atol=2e-5)


def test_world_values_by_hand(linear_value_functions):
    """World states through the spec's relative-state formula (numpy) into the linear lattices."""
    from _shield_helpers import np_relative_hv, np_relative_post

    vfs = linear_value_functions
    ego = np.array([[1.0, 0.5, 0.3, 1.5], [-0.5, -0.2, 2.0, 0.5], [0.0, 0.7, 2.5, 2.5]])
    # HV headings chosen so that every φ_r = θ_h − θ (mod 2π) is below the last φ node (5.50)
    hvs = np.array([[2.0, -0.75, 0.5, 1.0], [-1.5, -0.75, 3.0, 3.0]])
    posts = np.array([[0.0, 0.0], [3.0, 0.0], [-2.0, 0.0]])
    x_hv = np.array([[np_relative_hv(e, h) for h in hvs] for e in ego])
    assert np.all(x_hv[..., 2] < 2 * np.pi * 7 / 8) and np.all(np.abs(x_hv[..., :2]) < 5)
    want_hv = x_hv @ HV_SLOPE + HV_OFFSET
    want_post = np.array([[np_relative_post(e, q) for q in posts] for e in ego]) @ POST_SLOPE + POST_OFFSET
    got = world_values(vfs, jnp.asarray(ego, jnp.float32), jnp.asarray(hvs, jnp.float32), jnp.asarray(posts, jnp.float32))
    np.testing.assert_allclose(got.hv, want_hv, atol=2e-5)
    np.testing.assert_allclose(got.post, want_post, atol=2e-5)
    np.testing.assert_allclose(got.min, np.minimum(want_hv.min(-1), want_post.min(-1)), atol=2e-5)


def test_section_is_the_interpolant_at_a_fixed_last_coordinate(tiny_value_functions):
    hv = tiny_value_functions.hv
    rng = np.random.default_rng(11)
    x = np.column_stack([rng.uniform(-6, 6, 500), rng.uniform(-6, 6, 500), rng.uniform(-7, 7, 500),
                         rng.uniform(-0.5, 4.5, 500)]).astype(np.float32)
    # every memory layout: the packed table's own route (k = 5) and the lattice's (k < 5)
    for layout in (hv, hv.with_packed_axes(3), hv.with_packed_axes(0)):
        for speed in (0.0, 1.37, 2.0, 4.0, 5.5, -1.0):  # nodes, between nodes, beyond both ends
            section = jax.jit(lambda vf, s: vf.section(s))(layout, speed)
            assert section.shape == hv.shape[:4] and section.packed_axes == min(layout.packed_axes, 4)
            full = hv.value(jnp.column_stack([x, np.full(500, speed, np.float32)]))
            np.testing.assert_allclose(section.value(x), full, atol=1e-5)
    with pytest.raises(ValueError, match="periodic"):
        ValueFunction.from_lattice(np.zeros((3, 4)), GameGrid((3, 4), (0, 0), (1, 1), (False, True), "low")).section(0.5)


def test_fixed_speed_world_values_equal_world_values(tiny_value_functions):
    vfs = tiny_value_functions
    rng = np.random.default_rng(12)
    ego = jnp.asarray(np.column_stack([rng.uniform(-3, 3, 60), rng.uniform(-1.5, 1.5, 60), rng.uniform(-3, 3, 60),
                                       rng.uniform(0, 3, 60)]).reshape(20, 3, 4), jnp.float32)
    # HVs moving at constant speeds (one beyond the grid's 4 m/s), predicted over 3 steps
    hvs = jnp.asarray(np.stack([[[0.5 + 0.1 * k, -0.7, 0.0, 1.3], [-3.0 + 0.4 * k, -0.7, 0.1, 4.5]] for k in range(3)]),
                      jnp.float32)
    posts = jnp.asarray(POSTS_XY[8:12], jnp.float32)
    fixed = fix_hv_speeds(vfs, hvs[0, :, 3])
    got, want = fixed_speed_world_values(fixed, ego, hvs, posts), world_values(vfs, ego, hvs, posts)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="fixed for 2 HVs"):
        fixed_speed_world_values(fixed, ego, hvs[:, :1], posts)


@pytest.mark.parametrize("shape, periodic", [((4, 5, 6), (False, True, False)), ((3, 4, 5, 3), (False, False, True, False))])
def test_build_table_under_jit_equals_the_numpy_build(shape, periodic):
    from shield.values.value_function import build_table

    values = np.random.default_rng(3).normal(size=shape).astype(np.float32)
    for k in range(len(shape) + 1):
        expected = build_table(values, periodic, k)
        got = jax.jit(lambda v, k=k: build_table(v, periodic, k, xp=jnp))(values)
        np.testing.assert_array_equal(np.asarray(got), expected, err_msg=f"packed_axes={k}")
