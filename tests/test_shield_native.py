"""The native interpolation kernel (shield.values.native) against the pure-JAX interpolant as the
reference: values and gradients, under jit, vmap and grad, non-finite states, the kernel choice
of ValueFunction (value_between included), the build and its fallbacks."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shield.values import native
from shield.values.relative import relative_state
from shield.values.value_function import ValueFunction, build_table

pytestmark = pytest.mark.skipif(not native.available(), reason="no C++ compiler: the native kernel is off")


def _states(vf: ValueFunction, n: int, seed: int, beyond: float = 1.3) -> jax.Array:
    """Random relative states over the grid and ``beyond`` times past it (out-of-grid positions,
    clamped speeds, headings of several turns), plus the grid's nodes and bounds exactly."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(vf.grid.lo), np.array(vf.grid.hi)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    x = rng.uniform(centre - beyond * half, centre + beyond * half, size=(n, vf.ndim))
    corners = np.stack(np.meshgrid(*[[l, h] for l, h in zip(lo, hi)], indexing="ij"), -1).reshape(-1, vf.ndim)
    return jnp.asarray(np.concatenate([x, corners]), jnp.float32)


@pytest.fixture(scope="module", params=["hv", "post"])
def vf(request, tiny_value_functions) -> ValueFunction:
    return getattr(tiny_value_functions, request.param)


# -- the kernel on its own: a lattice, a table, states ------------------------------------------


def _linear_lattice() -> tuple[jax.Array, native.Lattice, np.ndarray, np.ndarray]:
    """A 3D lattice (axes: position, periodic, clamped) of the linear ``f = w · x + 1``, packed
    one row of 8 corners per cell; ``(table, lattice, nodes per axis, w)``. Multilinear
    interpolation reproduces a linear function exactly inside the lattice (the periodic axis
    only away from its seam, where ``f`` jumps)."""
    nodes = [np.linspace(-2.0, 2.0, 5), np.arange(6) * (2 * np.pi / 6), np.linspace(0.0, 4.0, 3)]
    w = np.array([0.5, -0.25, 2.0])
    grid = np.stack(np.meshgrid(*nodes, indexing="ij"), -1)
    values = grid @ w + 1.0
    periodic = (False, True, False)
    table = jnp.asarray(build_table(values.astype(np.float32), periodic, 3))
    lattice = native.Lattice(
        shape=values.shape, lo=(-2.0, 0.0, 0.0), inv_spacing=(1.0, 6 / (2 * np.pi), 0.5),
        periodic=periodic, position=(True, False, False),
    )
    return table, lattice, nodes, w


def _no_reference(table, x):
    raise AssertionError("the reference is for a vmapped table only")


def test_the_kernel_interpolates_a_linear_function_exactly():
    table, lattice, _, w = _linear_lattice()
    assert native.supports(table, lattice)
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(0, 2 * np.pi * 5 / 6, 200), rng.uniform(0, 4, 200)])
    value, grad = native.value_and_grad(table, jnp.asarray(x), lattice, _no_reference)
    np.testing.assert_allclose(value, x @ w + 1.0, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(grad, np.broadcast_to(w, x.shape), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(native.value(table, jnp.asarray(x), lattice, _no_reference), value, atol=1e-6)


def test_the_kernel_axis_flags_periodic_clamped_and_position():
    table, lattice, _, w = _linear_lattice()
    x = jnp.asarray([[0.3, 1.0, 1.5]], jnp.float32)
    value, grad = native.value_and_grad(table, x, lattice, _no_reference)
    turned = native.value_and_grad(table, x.at[:, 1].add(2 * np.pi * 3), lattice, _no_reference)
    np.testing.assert_allclose(turned[0], value, atol=1e-4)  # periodic: any number of turns
    # a clamped axis: the value at its edge, a zero component on that axis only
    fast, g_fast = native.value_and_grad(table, x.at[:, 2].set(9.0), lattice, _no_reference)
    np.testing.assert_allclose(fast, native.value(table, x.at[:, 2].set(4.0), lattice, _no_reference), atol=1e-6)
    np.testing.assert_allclose(g_fast, [[w[0], w[1], 0.0]], atol=1e-5)
    # a position axis: the value at its edge, the whole gradient zero
    far, g_far = native.value_and_grad(table, x.at[:, 0].set(-7.0), lattice, _no_reference)
    np.testing.assert_allclose(far, native.value(table, x.at[:, 0].set(-2.0), lattice, _no_reference), atol=1e-6)
    np.testing.assert_array_equal(g_far, np.zeros((1, 3)))
    np.testing.assert_allclose(grad, [w], atol=1e-5)


def test_the_kernel_refuses_what_it_does_not_read():
    table, lattice, _, _ = _linear_lattice()
    assert not native.supports(table.astype(jnp.float16), lattice)
    assert not native.supports(table[:, :4], lattice)  # not one row of 2^d corners
    assert not native.supports(table[1:], lattice)  # not one row per cell
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        native.value(table, jnp.zeros((2, 4)), lattice, _no_reference)


def test_a_vmapped_table_goes_to_the_reference():
    table, lattice, _, _ = _linear_lattice()
    x = jnp.asarray([[0.3, 1.0, 1.5], [1.0, 2.0, 3.0]], jnp.float32)
    calls = []

    def reference(t, s):  # a stand-in that says where it was called from
        calls.append(t.shape)
        return jnp.sum(t) + jnp.zeros(s.shape[:-1]), jnp.zeros(s.shape)

    tables = jnp.stack([table, 2.0 * table])
    got = jax.vmap(lambda t: native.value(t, x, lattice, reference))(tables)
    assert calls and calls[0] == table.shape
    np.testing.assert_allclose(got, np.broadcast_to(np.asarray(jnp.sum(tables, axis=(1, 2)))[:, None], (2, 2)), rtol=1e-6)


# -- ValueFunction on the kernel against its pure-JAX path ----------------------------------------


def test_native_equals_the_jax_interpolant(vf):
    x = _states(vf, 4000, 0)
    value_n, grad_n = jax.jit(lambda s: vf.with_kernel("native").value_and_grad(s))(x)
    value_j, grad_j = jax.jit(lambda s: vf.with_kernel("jax").value_and_grad(s))(x)
    np.testing.assert_allclose(value_n, value_j, rtol=0, atol=2e-6)
    np.testing.assert_allclose(grad_n, grad_j, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(vf.with_kernel("native").value(x), value_j, rtol=0, atol=2e-6)
    assert np.isfinite(np.asarray(value_n)).all() and np.isfinite(np.asarray(grad_n)).all()
    assert np.ptp(np.asarray(value_j)) > 0.1 and np.abs(np.asarray(grad_j)).max() > 0.1  # not a flat case


def test_native_keeps_the_batch_shape_and_the_auto_choice(vf):
    x = _states(vf, 60, 1)[:60].reshape(3, 4, 5, vf.ndim)
    value, grad = vf.value_and_grad(x)  # "auto": native for the fully packed layout
    assert value.shape == (3, 4, 5) and grad.shape == (3, 4, 5, vf.ndim)
    np.testing.assert_allclose(value, vf.with_kernel("jax").value(x), atol=2e-6)
    lattice = vf.with_packed_axes(0)  # not packed: "auto" takes the JAX path, same values
    np.testing.assert_allclose(lattice.value(x), value, atol=2e-6)


def test_native_under_vmap_with_batched_states_and_batched_tables(vf):
    x = _states(vf, 300, 2)[:300].reshape(6, 50, vf.ndim)
    native_vf, jax_vf = vf.with_kernel("native"), vf.with_kernel("jax")
    np.testing.assert_allclose(jax.vmap(native_vf.value)(x), jax_vf.value(x), atol=2e-6)
    v, g = jax.vmap(native_vf.value_and_grad)(x)
    v_j, g_j = jax_vf.value_and_grad(x)
    np.testing.assert_allclose(v, v_j, atol=2e-6)
    np.testing.assert_allclose(g, g_j, rtol=1e-5, atol=2e-5)
    # One table per vmapped element (here the same one twice, scaled): the pure-JAX fallback.
    tables = jnp.stack([native_vf.table, 2.0 * native_vf.table])
    scaled = jax.vmap(lambda t, s: native_vf.replace_table(t).value(s))(tables, x[:2])
    np.testing.assert_allclose(scaled[0], jax_vf.value(x[0]), atol=2e-6)
    np.testing.assert_allclose(scaled[1], 2.0 * jax_vf.value(x[1]), rtol=1e-5, atol=4e-6)
    _, g_scaled = jax.vmap(lambda t, s: native_vf.replace_table(t).value_and_grad(s))(tables, x[:2])
    np.testing.assert_allclose(g_scaled[1], 2.0 * g_j[1], rtol=1e-5, atol=4e-5)


def test_native_value_is_differentiable_with_the_kernels_gradient(vf):
    x = _states(vf, 500, 3)[:500]  # out-of-grid and clamped states too: the gradient is the kernel's
    native_vf = vf.with_kernel("native")
    by_autodiff = jax.jit(jax.grad(lambda s: jnp.sum(native_vf.value(s))))(x)
    np.testing.assert_allclose(by_autodiff, vf.with_kernel("jax").value_and_grad(x)[1], rtol=1e-5, atol=2e-5)
    by_vmap = jax.vmap(jax.grad(native_vf.value))(x)
    np.testing.assert_allclose(by_vmap, by_autodiff, rtol=1e-6, atol=1e-6)


def test_non_finite_states_give_what_the_jax_path_gives(vf):
    x = np.tile(np.asarray(vf.grid.lo) * 0.5 + np.asarray(vf.grid.hi) * 0.5, (vf.ndim * 3, 1))
    for i in range(vf.ndim):
        x[3 * i : 3 * i + 3, i] = [np.nan, np.inf, -np.inf]
    x = jnp.asarray(x, jnp.float32)
    native_out = vf.with_kernel("native").value_and_grad(x)
    jax_out = vf.with_kernel("jax").value_and_grad(x)
    assert np.isnan(np.asarray(jax_out[0])).any()  # the comparison below includes NaN cases
    for got, expected in zip(native_out, jax_out):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=2e-6)  # NaN where NaN


def test_bad_kernel_requests_are_refused(vf):
    with pytest.raises(ValueError, match="kernel must be one of"):
        vf.with_kernel("fortran")
    with pytest.raises(ValueError, match="fully packed"):
        vf.with_packed_axes(1).with_kernel("native").value(jnp.zeros((2, vf.ndim)))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., %d\)" % vf.ndim):
        vf.with_kernel("native").value(jnp.zeros((2, vf.ndim + 1)))


# -- value_between: the world -> relative transform in JAX, then either kernel -----------------


def _world_pairs(seed: int, batch: tuple[int, ...], other_batch: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    rng = np.random.default_rng(seed)

    def states(shape):
        return np.concatenate(
            [rng.uniform(-6, 6, shape + (2,)), rng.uniform(-7, 7, shape + (1,)), rng.uniform(-0.5, 4.5, shape + (1,))], -1
        )

    return jnp.asarray(states(batch), jnp.float32), jnp.asarray(states(other_batch), jnp.float32)


@pytest.fixture(scope="module")
def hv_and_section(tiny_value_functions) -> tuple[ValueFunction, ValueFunction]:
    hv = tiny_value_functions.hv
    return hv, jax.jit(lambda v: v.section(1.3))(hv)


@pytest.mark.parametrize("other_batch", [(50,), (1, 50), (7, 1), ()])
def test_value_between_is_the_relative_state_query_on_both_kernels(hv_and_section, other_batch):
    ego, other = _world_pairs(4, (7, 50), other_batch)
    for vf in hv_and_section:
        expected = vf.with_kernel("jax").value(relative_state(ego, other)[..., : vf.ndim])
        by_native = jax.jit(lambda v, e, o: v.value_between(e, o))(vf.with_kernel("native"), ego, other)
        by_jax = vf.with_kernel("jax").value_between(ego, other)
        assert by_native.shape == by_jax.shape == (7, 50)
        np.testing.assert_allclose(by_native, expected, rtol=0, atol=2e-6)
        np.testing.assert_allclose(by_jax, expected, rtol=0, atol=2e-6)
        assert np.ptp(np.asarray(expected)) > 0.1


def test_value_between_under_vmap_and_grad(hv_and_section):
    ego, other = _world_pairs(5, (4, 30), (30,))
    for vf in hv_and_section:
        native_vf, jax_vf = vf.with_kernel("native"), vf.with_kernel("jax")
        expected = jax_vf.value_between(ego, other)
        by_vmap = jax.vmap(native_vf.value_between, in_axes=(0, None))(ego, other)
        np.testing.assert_allclose(by_vmap, expected, atol=2e-6)
        others = jnp.stack([other, other[::-1]])  # a vmapped HV: a bigger batch of the kernel
        both = jax.vmap(native_vf.value_between, in_axes=(None, 0))(ego, others)
        np.testing.assert_allclose(both[1], jax_vf.value_between(ego, other[::-1]), atol=2e-6)
        # the derivative: the kernel's gradient through the transform (chain rule by hand)
        d = vf.ndim
        x, pullback = jax.vjp(lambda e: relative_state(e, other)[..., :d], ego)
        want = pullback(jax_vf.value_and_grad(x)[1])[0]
        grad = jax.jit(jax.grad(lambda e: jnp.sum(native_vf.value_between(e, other))))(ego)
        np.testing.assert_allclose(grad, want, rtol=1e-5, atol=2e-5)
        assert np.abs(np.asarray(want)).max() > 0.1


def test_value_between_of_non_finite_world_states(hv_and_section):
    ego, other = _world_pairs(6, (12,), (12,))
    ego = ego.at[0:3, 0].set(jnp.asarray([np.nan, np.inf, -np.inf])).at[3:6, 2].set(jnp.asarray([np.nan, np.inf, -np.inf]))
    for vf in hv_and_section:
        got = vf.with_kernel("native").value_between(ego, other)
        want = vf.with_kernel("jax").value_between(ego, other)
        assert np.isnan(np.asarray(want)).any()
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)  # NaN where NaN


def test_value_between_refuses_other_games(tiny_value_functions):
    with pytest.raises(ValueError, match="EV–HV game"):
        tiny_value_functions.post.value_between(jnp.zeros((2, 4)), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\) world states"):
        tiny_value_functions.hv.value_between(jnp.zeros((2, 5)), jnp.zeros((2, 4)))


# -- the build, the cache of the library and the fallbacks ---------------------------------------


def test_native_imports_nothing_of_the_shield_but_its_paths():
    tree = ast.parse(Path(native.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert {name for name in imported if name.startswith("shield")} == {"shield.values.paths"}


def test_build_without_a_compiler_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.raises(native.NativeKernelUnavailable, match="no C\\+\\+ compiler"):
        native.build(cache_dir=tmp_path)
    assert not any(tmp_path.rglob("*.so"))


def test_build_is_cached_and_leaves_no_temporary_files(tmp_path):
    path = native.build(cache_dir=tmp_path)
    assert path.exists() and path.parent == tmp_path / "native"
    mtime = path.stat().st_mtime_ns
    assert native.build(cache_dir=tmp_path) == path and path.stat().st_mtime_ns == mtime
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_a_corrupt_cached_library_is_built_again(tmp_path):
    path = native.library_path(cache_dir=tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a shared library")
    with pytest.warns(RuntimeWarning, match=re.escape(str(path)) + ".*does not load"):
        library = native.open_library(cache_dir=tmp_path)
    assert hasattr(library, "MultilinearValue") and path.read_bytes() != b"not a shared library"


def test_switched_off_the_queries_fall_back_to_jax_with_a_warning(tmp_path):
    code = (
        "import warnings, jax.numpy as jnp, numpy as np\n"
        "from shield.values import native\n"
        "from shield.values.grids import GameGrid\n"
        "from shield.values.value_function import ValueFunction\n"
        "grid = GameGrid((3, 4), (0.0, 0.0), (2.0, 3.0), (False, False), 'low')\n"
        "vf = ValueFunction.from_lattice(np.arange(12.0).reshape(3, 4), grid)\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    print(float(vf.value(jnp.array([1.5, 1.0]))), native.available())\n"
        "print([str(w.message) for w in caught])\n"
    )
    env = dict(os.environ, DUALSHIELD_NATIVE="0", DUALSHIELD_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    first, second = out.splitlines()
    assert first == "7.0 False"  # (1.5, 1.0) on 4 columns: 1.5 * 4 + 1
    assert "native value-function kernel is off ($DUALSHIELD_NATIVE=0)" in second
