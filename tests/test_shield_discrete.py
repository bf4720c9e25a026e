"""shield.values.discrete: the lane game's one-hold dynamic programme (tiny lattice only)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn.constants import DT, EV_CONTROL_BOX, LOWER_LANE_Y
from highway_uturn.kinematics import held_control_flow
from shield.values import discrete, precompute
from shield.values.cache import CacheError, cache_key, cache_path, load, load_or_compute
from shield.values.grids import GridPreset
from shield.values.lane import lane_failure, lane_state
from shield.values.value_function import ValueFunction

GRID = GridPreset.tiny().lane


@pytest.fixture(scope="module")
def tiny_discrete(shield_cache_dir):
    """The tiny preset's discrete lane value function, cached, and its operator."""
    vf = load_or_compute("lane", "tiny", cache_dir=shield_cache_dir, progress=False, solver="discrete")
    return vf, discrete.DiscreteLaneGame(GRID)


def _world_q(vf, nodes, controls=discrete.CONTROLS, disturbances=discrete.DISTURBANCES):
    """``(U, N)`` ``min_d min(l(x_mid), V(x⁺))`` at lane states ``nodes (N, 5)``, by simulating
    the EV and the HV in the world frame (an implementation independent of the solver's)."""
    n = len(nodes)
    ego = nodes[:, :4]
    hv = np.column_stack([np.zeros(n), np.full(n, LOWER_LANE_Y), np.zeros(n), nodes[:, 4]])
    out = np.full((len(controls), n), np.inf)
    for i, u in enumerate(controls):
        for c, a_h in disturbances:
            for t in (DT / 2, DT):
                ego_t = held_control_flow(ego, np.broadcast_to(u, (n, 2)), t, DT, EV_CONTROL_BOX)
                travel, v_h = discrete.hv_travel(nodes[:, 4], np.full(n, a_h), t, DT)
                hv_t = np.column_stack([c * travel, hv[:, 1], hv[:, 2], v_h])
                x = lane_state(ego_t.astype(np.float32), hv_t.astype(np.float32))
                value = lane_failure(x) if t < DT else vf.value(x)
                out[i] = np.minimum(out[i], np.asarray(value))
    return out


def _random_nodes(rng, n):
    index = np.stack([rng.integers(0, m, n) for m in GRID.shape], axis=-1)
    coords = GRID.coordinates()
    return index, np.stack([coords[a][index[:, a]] for a in range(5)], axis=-1)


def test_operator_matches_a_world_frame_simulation():
    """The structured operator (slab shifts, 2-tap axes) equals the pointwise definition: the
    simulator's held-control flow for the EV, the HV along its lane, the shield's interpolant."""
    game = discrete.DiscreteLaneGame(GRID)
    rng = np.random.default_rng(0)
    values = (0.5 * np.asarray(game.failure) + rng.normal(0, 0.3, GRID.shape)).astype(np.float32)
    q = np.asarray(game.q_values(values))
    index, nodes = _random_nodes(rng, 2000)
    vf = ValueFunction.from_lattice(values, GRID, {"game": "lane"}, kernel="jax")
    expected = _world_q(vf, nodes)
    got = q[(slice(None),) + tuple(index.T)]
    np.testing.assert_allclose(got, expected, atol=2e-5)


def test_fixed_point_below_the_failure_and_one_hold_condition(tiny_discrete):
    vf, game = tiny_discrete
    values = np.asarray(vf.values)
    tol = vf.metadata["solver"]["tolerance"]
    assert tol == discrete.TOLERANCE
    assert np.max(np.abs(np.asarray(game.step(values)) - values)) <= tol  # one more iteration
    assert np.all(values <= np.asarray(game.failure) + 1e-6)  # V ≤ l
    best = np.asarray(game.q_values(values)).max(axis=0)
    assert np.all(best >= values - tol)  # some u ∈ U keeps min_d V(x⁺) ≥ V(x) − tol, every node
    # ... and so by the independent world-frame simulation, at sampled nodes
    index, nodes = _random_nodes(np.random.default_rng(1), 3000)
    world = _world_q(vf.with_kernel("jax"), nodes).max(axis=0)
    assert np.all(world >= values[tuple(index.T)] - tol - 2e-5)


def test_far_is_safe_and_stopped_ahead_of_a_fast_hv_is_unsafe(tiny_discrete):
    vf, _ = tiny_discrete
    for x_hv in (-6.0, -1.0, 0.0, 2.0, 5.0):  # the EV in the other lane, heading west
        for v_h in (0.0, 2.0, 4.0):
            ego = np.array([0.0, 0.9, math.pi, 1.0], np.float32)
            hv = np.array([x_hv, LOWER_LANE_Y, 0.0, v_h], np.float32)
            assert float(vf.value_between(ego, hv)) > 0.1, (x_hv, v_h)
    ego = np.array([3.0, LOWER_LANE_Y, 0.0, 0.0], np.float32)  # stopped in the lane, 3 m ahead
    hv = np.array([0.0, LOWER_LANE_Y, 0.0, 2.0], np.float32)
    assert float(vf.value_between(ego, hv)) < 0
    ego = np.array([3.0, LOWER_LANE_Y, 0.0, 4.0], np.float32)  # ahead at the HV's top speed
    hv = np.array([0.0, LOWER_LANE_Y, 0.0, 4.0], np.float32)
    assert float(vf.value_between(ego, hv)) > 0.5


def test_cache_keys_and_refusals(tiny_discrete, shield_cache_dir, tmp_path, monkeypatch):
    vf, _ = tiny_discrete
    assert vf.game == "lane" and vf.metadata["solver"]["name"] == "discrete"
    key = cache_key("lane", GRID, "footprint", None, solver="discrete")
    path = cache_path(key, "tiny", shield_cache_dir)
    assert path.is_file() and path != cache_path(cache_key("lane", GRID, "footprint", None), "tiny", shield_cache_dir)
    assert "solver" not in cache_key("lane", GRID, "footprint", None)  # the hj solver's keys are unchanged
    for field, other in (("controls", discrete.control_set(n_w=3)), ("disturbances", discrete.DISTURBANCES[:2])):
        mismatched = dict(key, solver=dict(key["solver"], **{field: other.tolist()}))
        with pytest.raises(CacheError, match="differ: \\['solver'\\]"):
            load(path, mismatched)
    with pytest.raises(CacheError, match="differ"):
        load(path, dict(key, solver=dict(key["solver"], dt=0.05)))
    with pytest.raises(ValueError, match="lane game only"):
        cache_key("hv", GridPreset.tiny().hv, "footprint", None, solver="discrete")
    with pytest.raises(ValueError, match="unknown solver"):
        load_or_compute("lane", "tiny", cache_dir=tmp_path, solver="exact")
    monkeypatch.setattr(discrete, "MAX_ITERATIONS", 3)
    with pytest.raises(precompute.NotConvergedError, match="nothing was cached"):
        load_or_compute("lane", "tiny", cache_dir=tmp_path, progress=False, solver="discrete")
    assert not any(tmp_path.iterdir())


def test_a_static_obstacle_is_solved_with_its_own_failure_function():
    """The operator takes any failure set of the EV's pose (``failure``): one post at the origin,
    the "HV" at rest (``c = 0``). At rest beside the post the value is the clearance itself; at
    4 m/s 1.25 m short of it and heading at it no held control avoids it (stopping takes 8 m, the
    tightest turn a radius of 3.8 m), though the clearance there is still positive."""
    import jax.numpy as jnp

    from highway_uturn.geometry import post_clearance_footprint
    from shield.values.grids import GameGrid

    def failure(x):
        return post_clearance_footprint(x[..., :3], jnp.zeros(2), jnp)

    grid = GameGrid(shape=(25, 17, 16, 5, 2), lo=(-4.0, -2.0, 0.0, 0.0, 0.0), hi=(4.0, 2.0, 2 * math.pi, 4.0, 4.0),
                    periodic=(False, False, True, False, False), accuracy="low")
    result = discrete.solve(grid, disturbances=np.array([[0.0, 0.0]]), failure=failure, progress=False)
    game = discrete.DiscreteLaneGame(grid, disturbances=np.array([[0.0, 0.0]]), failure=failure)
    assert np.all(result.values <= np.asarray(game.failure) + 1e-6)
    assert not np.allclose(np.asarray(game.failure), np.asarray(lane_failure(discrete._nodes(grid))))
    vf = ValueFunction.from_lattice(result.values, grid, packed_axes=0)
    at_rest = np.array([-2.0, 0.0, 0.0, 0.0, 0.0], np.float32)  # a node: 2 m west, stopped
    rushing = np.array([-1.25, 0.0, 0.0, 4.0, 0.0], np.float32)  # 0.6 m of clearance, 4 m/s
    assert float(vf.value(jnp.asarray(at_rest))) == pytest.approx(float(failure(jnp.asarray(at_rest))), abs=1e-5)
    assert float(failure(jnp.asarray(rushing))) > 0 > float(vf.value(jnp.asarray(rushing)))
