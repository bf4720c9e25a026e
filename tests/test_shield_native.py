"""The native CPU kernel of the value-function queries (shield.native) against the pure-JAX
interpolant, its transformations (jit, vmap, grad) and its fallbacks."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shield import native
from shield.value_function import ValueFunction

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


def test_native_equals_the_jax_interpolant(vf):
    x = _states(vf, 4000, 0)
    value_n, grad_n = jax.jit(lambda s: vf.with_kernel("native").value_and_grad(s))(x)
    value_j, grad_j = jax.jit(lambda s: vf.with_kernel("jax").value_and_grad(s))(x)
    np.testing.assert_allclose(value_n, value_j, rtol=0, atol=2e-6)
    np.testing.assert_allclose(grad_n, grad_j, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(vf.with_kernel("native").value(x), value_j, rtol=0, atol=2e-6)
    assert np.isfinite(np.asarray(value_n)).all() and np.isfinite(np.asarray(grad_n)).all()


def test_native_keeps_the_batch_shape_and_the_auto_choice(vf):
    x = _states(vf, 60, 1)[:60].reshape(3, 4, 5, vf.ndim)
    value, grad = vf.value_and_grad(x)  # "auto": native for the fully packed layout
    assert value.shape == (3, 4, 5) and grad.shape == (3, 4, 5, vf.ndim)
    np.testing.assert_allclose(value, vf.with_kernel("jax").value(x), atol=2e-6)
    lattice = vf.with_packed_axes(0)  # not packed: "auto" takes the JAX path, same values
    np.testing.assert_allclose(lattice.value(x), value, atol=2e-6)


def test_native_under_vmap_with_batched_states_and_batched_tables(vf):
    x = _states(vf, 300, 2)[:300].reshape(6, 50, vf.ndim)
    native_vf = vf.with_kernel("native")
    by_vmap = jax.vmap(native_vf.value)(x)
    np.testing.assert_allclose(by_vmap, native_vf.value(x), atol=2e-6)
    _, g = jax.vmap(native_vf.value_and_grad)(x)
    np.testing.assert_allclose(g, vf.with_kernel("jax").value_and_grad(x)[1], rtol=1e-5, atol=2e-5)
    # One table per vmapped element (here the same one twice, scaled): the pure-JAX fallback.
    tables = jnp.stack([native_vf.table, 2.0 * native_vf.table])
    scaled = jax.vmap(lambda t, s: native_vf.replace_table(t).value(s))(tables, x[:2])
    np.testing.assert_allclose(scaled[1], 2.0 * native_vf.value(x[1]), rtol=1e-5, atol=4e-6)


def test_native_value_is_differentiable_with_the_kernels_gradient(vf):
    x = _states(vf, 500, 3, beyond=1.0)[:500]
    native_vf = vf.with_kernel("native")
    by_autodiff = jax.grad(lambda s: jnp.sum(native_vf.value(s)))(x)
    np.testing.assert_allclose(by_autodiff, native_vf.value_and_grad(x)[1], rtol=1e-6, atol=1e-6)


def test_bad_kernel_requests_are_refused(vf):
    with pytest.raises(ValueError, match="kernel must be one of"):
        vf.with_kernel("fortran")
    with pytest.raises(ValueError, match="fully packed"):
        vf.with_packed_axes(1).with_kernel("native").value(jnp.zeros((2, vf.ndim)))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., %d\)" % vf.ndim):
        vf.with_kernel("native").value(jnp.zeros((2, vf.ndim + 1)))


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


def test_switched_off_the_queries_fall_back_to_jax_with_a_warning(tmp_path):
    code = (
        "import warnings, jax.numpy as jnp, numpy as np\n"
        "from shield import native\n"
        "from shield.grids import GameGrid\n"
        "from shield.value_function import ValueFunction\n"
        "grid = GameGrid((3, 4), (0.0, 0.0), (2.0, 3.0), (False, False), 'low')\n"
        "vf = ValueFunction.from_lattice(np.arange(12.0).reshape(3, 4), grid)\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    print(float(vf.value(jnp.array([1.5, 1.0]))), native.available())\n"
        "print([str(w.message) for w in caught])\n"
        "print(native.small_qp_solver() is None)\n"
    )
    env = dict(os.environ, DUALSHIELD_NATIVE="0", DUALSHIELD_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    first, second, third = out.splitlines()
    assert first == "7.0 False"  # (1.5, 1.0) on 4 columns: 1.5 * 4 + 1
    assert "native value-function kernel is off ($DUALSHIELD_NATIVE=0)" in second
    assert third == "True"  # the filter's exact small QP takes the Python path too


def _world_pairs(seed: int, batch: tuple[int, ...], other_batch: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    rng = np.random.default_rng(seed)

    def states(shape):
        return np.concatenate(
            [rng.uniform(-6, 6, shape + (2,)), rng.uniform(-7, 7, shape + (1,)), rng.uniform(-0.5, 4.5, shape + (1,))], -1
        )

    return jnp.asarray(states(batch), jnp.float32), jnp.asarray(states(other_batch), jnp.float32)


@pytest.mark.parametrize("other_batch", [(50,), (1, 50), (7, 1), ()])
def test_value_between_equals_the_relative_state_query(tiny_value_functions, other_batch):
    from shield.relative import relative_state

    hv = tiny_value_functions.hv
    section = jax.jit(lambda v: v.section(1.3))(hv)
    ego, other = _world_pairs(4, (7, 50), other_batch)
    for vf in (hv, section):
        expected = vf.with_kernel("jax").value(relative_state(ego, other)[..., : vf.ndim])
        got = jax.jit(lambda v, e, o: v.value_between(e, o))(vf.with_kernel("native"), ego, other)
        assert got.shape == (7, 50)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
        np.testing.assert_allclose(vf.with_kernel("jax").value_between(ego, other), expected, atol=1e-6)


def test_value_between_under_vmap_and_grad(tiny_value_functions):
    from shield.relative import relative_state

    hv = tiny_value_functions.hv.with_kernel("native")
    ego, other = _world_pairs(5, (4, 30), (30,))
    by_vmap = jax.vmap(hv.value_between, in_axes=(0, None))(ego, other)
    np.testing.assert_allclose(by_vmap, hv.value_between(ego, other), atol=1e-6)
    others = jnp.stack([other, other[::-1]])  # a batched HV: the pure-JAX path
    both = jax.vmap(hv.value_between, in_axes=(None, 0))(ego, others)
    np.testing.assert_allclose(both[1], hv.value_between(ego, other[::-1]), atol=1e-5)
    grad = jax.grad(lambda e: jnp.sum(hv.value_between(e, other)))(ego)
    expected = jax.grad(lambda e: jnp.sum(hv.with_kernel("jax").value(relative_state(e, other))))(ego)
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-5)


def test_value_between_refuses_other_games(tiny_value_functions):
    with pytest.raises(ValueError, match="EV–HV game"):
        tiny_value_functions.post.value_between(jnp.zeros((2, 4)), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\) world states"):
        tiny_value_functions.hv.value_between(jnp.zeros((2, 5)), jnp.zeros((2, 4)))


def test_a_corrupt_cached_library_is_built_again(tmp_path):
    path = native.library_path(cache_dir=tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a shared library")
    library = native.open_library(cache_dir=tmp_path)
    assert hasattr(library, "MultilinearValue") and path.read_bytes() != b"not a shared library"


def test_non_finite_states_give_what_the_jax_path_gives(vf):
    x = np.tile(np.asarray(vf.grid.lo) * 0.5 + np.asarray(vf.grid.hi) * 0.5, (vf.ndim * 3, 1))
    for i in range(vf.ndim):
        x[3 * i : 3 * i + 3, i] = [np.nan, np.inf, -np.inf]
    x = jnp.asarray(x, jnp.float32)
    native_out = vf.with_kernel("native").value_and_grad(x)
    jax_out = vf.with_kernel("jax").value_and_grad(x)
    for got, expected in zip(native_out, jax_out):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=2e-6)  # NaN where NaN


# -- the shield's constraint terms and exact small QP, called without XLA ---------------------


def _scenes(seed: int, n: int, n_hv: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    """EV and HV states near the posts, some beyond the tiny grid."""
    rng = np.random.default_rng(seed)
    scenes = []
    for _ in range(n):
        ego = np.array([rng.uniform(-2, 5), rng.uniform(-1.5, 1.5), rng.uniform(-7, 7), rng.uniform(0, 1.6)])
        hvs = np.column_stack([ego[0] + rng.uniform(-4, 4, n_hv), rng.uniform(-1.5, 1.5, n_hv),
                               rng.uniform(-4, 4, n_hv), rng.uniform(0, 2.0, n_hv)])
        scenes.append((ego, hvs))
    return scenes


@pytest.mark.parametrize("n_hv, n_nearest", [(2, 3), (0, 3), (3, 0), (1, 5)])
def test_native_filter_terms_equal_the_jitted_jax_terms(tiny_value_functions, n_hv, n_nearest):
    from highway_uturn.constants import HV_CONTROL_BOX, POSTS_XY
    from shield.filter import _constraint_terms

    vfs = tiny_value_functions
    terms = native.filter_terms(vfs.hv, vfs.post, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high)
    assert isinstance(terms, native.FilterTerms)
    jax_hv, jax_post = vfs.hv.with_kernel("jax"), vfs.post.with_kernel("jax")
    by_jax = jax.jit(_constraint_terms, static_argnames=("n_posts",))
    posts = np.asarray(POSTS_XY, float)
    for ego, hvs in _scenes(n_hv + 10 * n_nearest, 60, n_hv):
        got = terms(ego, hvs, posts, n_nearest)
        vehicles = np.vstack([ego, hvs]).astype(np.float32)
        want = np.asarray(by_jax(jax_hv, jax_post, vehicles, jnp.asarray(posts, jnp.float32), n_posts=n_nearest))
        assert got.shape == (n_hv + n_nearest, 5)
        np.testing.assert_array_equal(got[:, 4], want[:, 4])  # the same posts, nearest first
        np.testing.assert_allclose(got[:, :4], want[:, :4], rtol=2e-5, atol=2e-5)


def test_native_filter_terms_buffers_grow_and_results_are_fresh(tiny_value_functions):
    from highway_uturn.constants import HV_CONTROL_BOX, POSTS_XY

    vfs = tiny_value_functions
    terms = native.filter_terms(vfs.hv, vfs.post, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high)
    posts = np.asarray(POSTS_XY, float)
    ego, hvs = _scenes(0, 1)[0]
    first = terms(ego, hvs, posts, 3)
    many = np.tile(hvs, (20, 1))  # 40 HVs and 300 posts: beyond the first buffers
    big = terms(ego, many, np.tile(posts, (10, 1)), 3)
    np.testing.assert_array_equal(big[:2], first[:2])
    again = terms(ego, hvs, posts, 3)
    np.testing.assert_array_equal(again, first)
    assert not np.shares_memory(again, first)
    with pytest.raises(ValueError, match="bad counts"):
        terms(ego, hvs, posts, posts.shape[0] + 1)


def test_filter_terms_follow_the_kernel_choice(tiny_value_functions):
    from highway_uturn.constants import HV_CONTROL_BOX
    from shield.filter import SafetyFilter

    vfs = tiny_value_functions
    assert native.filter_terms(vfs.hv.with_kernel("jax"), vfs.post, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high) is None
    assert SafetyFilter(vfs.hv, vfs.post)._native_terms is not None
    assert SafetyFilter(vfs.hv.with_kernel("jax"), vfs.post.with_kernel("jax"))._native_terms is None


def test_the_filter_gives_the_same_answer_with_and_without_the_native_path(tiny_value_functions):
    from highway_uturn.constants import EV_CONTROL_BOX, POSTS_XY
    from shield.filter import SafetyFilter

    vfs = tiny_value_functions
    fast = SafetyFilter(vfs.hv, vfs.post)
    slow = SafetyFilter(vfs.hv.with_kernel("jax"), vfs.post.with_kernel("jax"))
    rng = np.random.default_rng(3)
    statuses = set()
    for ego, hvs in _scenes(3, 80):
        u_nom = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        a, b = fast(ego, hvs, POSTS_XY, u_nom), slow(ego, hvs, POSTS_XY, u_nom)
        assert a.labels == b.labels
        np.testing.assert_allclose(a.values, b.values, rtol=2e-5, atol=2e-5)
        if a.status == b.status:  # a constraint within float32 rounding of binding may flip it
            np.testing.assert_allclose(a.control, b.control, atol=1e-3)
        statuses.add(a.status)
    assert {"NOMINAL_FEASIBLE", "PIQP_SOLVED"} <= statuses


def _random_qp(rng: np.random.Generator, m: int) -> tuple[np.ndarray, ...]:
    """A CBVF-QP-like problem over ``z = [w, a, ε]``: rows, slack column, bounds as rows."""
    rows = rng.normal(size=(m, 2)) * rng.choice([0.0, 0.05, 1.0, 5.0], size=(m, 1))
    if rng.random() < 0.3:
        rows[:, rng.integers(2)] = 0.0
    a = np.vstack([np.column_stack([rows, np.ones(m)]),
                   [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]]])
    b = np.concatenate([rng.normal(size=m) * rng.choice([0.1, 1.0, 10.0]), [-1.0, -1.0, -2.0, -1.0, 0.0]])
    u_nom = rng.uniform(-2, 2, 2)
    return np.array([2.0, 2.0, 2e8]), np.array([-2 * u_nom[0], -2 * u_nom[1], 0.0]), a, b


def test_native_small_qp_equals_the_python_solver():
    from shield import small_qp

    solver = native.small_qp_solver()
    assert solver is not None
    rng = np.random.default_rng(0)
    hows = set()
    for trial in range(300):
        h, q, a, b = _random_qp(rng, int(rng.integers(1, 6)))
        reference = small_qp.solve_by_enumeration(h, q, a, b)
        assert reference is not None
        for hint in (reference.active, (), tuple(range(min(3, b.size)))):
            z, how = solver(h, q, a, b, hint)
            # another set may pass the same KKT check (feasibility to 1e-9 of the row's scale)
            np.testing.assert_allclose(z, reference.z, rtol=1e-8, atol=1e-8)
            if hint == reference.active:
                assert how == "kkt"
            hows.add(how)
    assert hows == {"kkt", "enumeration"}


def test_native_small_qp_refuses_what_it_cannot_hold_and_reports_infeasible():
    solver = native.small_qp_solver()
    with pytest.raises(ValueError, match="n <= 4"):
        solver(np.ones(5), np.zeros(5), np.zeros((2, 5)), np.zeros(2))
    with pytest.raises(ValueError, match="m <= 32"):
        solver(np.ones(2), np.zeros(2), np.zeros((33, 2)), np.zeros(33))
    # z >= 1 and -z >= 0: infeasible
    assert solver(np.ones(1), np.zeros(1), np.array([[1.0], [-1.0]]), np.array([1.0, 0.0])) is None
