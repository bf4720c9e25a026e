"""shield.values.failure and shield.values.grids: failure sets by hand, presets and lattice parameters."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from shield.values.failure import hv_failure, post_failure
from shield.values.grids import GameGrid, GridPreset


def test_hv_failure_by_hand():
    # Same lane, HV 1.5 m ahead, same heading: EV front circle at 0.25, HV rear at 1.25.
    assert np.isclose(hv_failure(jnp.array([1.5, 0.0, 0.0, 1.0, 1.0])), 1.0 - 0.6, atol=1e-6)
    # 0.8 m behind: the footprints overlap although the centres are 0.8 m apart (spec §3).
    assert hv_failure(jnp.array([-0.8, 0.0, 0.0, 1.0, 1.0])) < 0
    assert np.isclose(hv_failure(jnp.array([-0.8, 0.0, 0.0, 1.0, 1.0]), "point"), 0.8**2 - 0.6**2, atol=1e-6)
    # Side by side at 1 m, perpendicular HV: its circles at (0, 1 ± 0.25).
    expected = math.hypot(0.25, 0.75) - 0.6
    assert np.isclose(hv_failure(jnp.array([0.0, 1.0, math.pi / 2, 0.0, 0.0])), expected, atol=1e-6)


def test_post_failure_by_hand():
    assert np.isclose(post_failure(jnp.array([1.0, 0.0, 2.0])), 0.75 - 0.4, atol=1e-6)
    assert np.isclose(post_failure(jnp.array([0.0, 1.0, 2.0])), math.hypot(0.25, 1.0) - 0.4, atol=1e-6)
    assert np.isclose(post_failure(jnp.array([0.0, 1.0, 2.0]), "point"), 1.0 - 0.16, atol=1e-6)
    with pytest.raises(ValueError, match="failure set"):
        post_failure(jnp.zeros(3), "circle")


def test_presets():
    paper = GridPreset.paper()
    assert paper.hv.shape == (100, 100, 64, 8, 8) and paper.hv.size == 40_960_000
    assert paper.hv.lo == (-8.0, -8.0, 0.0, 0.0, 0.0) and paper.hv.hi[2] == pytest.approx(2 * math.pi)
    assert paper.hv.periodic == (False, False, True, False, False)
    for name in ("tiny", "default", "paper"):
        preset = GridPreset.from_name(name)
        assert preset.name == name and preset.hv.ndim == 5 and preset.post.ndim == 3
    with pytest.raises(ValueError, match="unknown grid preset"):
        GridPreset.from_name("huge")


def test_game_grid_lattice_matches_hj_reachability():
    grid = GameGrid.hv(5, 8, 3, 2.0, "low")
    hj_grid = grid.to_hj()
    for ours, theirs in zip(grid.coordinates(), hj_grid.coordinate_vectors):
        np.testing.assert_allclose(ours, theirs, atol=1e-6)
    assert grid.spacings[2] == pytest.approx(2 * math.pi / 8)
    assert GameGrid.from_dict(grid.to_dict()) == grid
    with pytest.raises(ValueError, match="accuracy"):
        GameGrid.hv(5, 8, 3, 2.0, "ultra")
    with pytest.raises(ValueError, match="lo < hi"):
        GameGrid((3,), (1.0,), (0.0,), (False,), "low")


def test_point_failure_on_a_grid_is_the_papers_quadratic():
    from shield.values.precompute import failure_values

    grid = GameGrid.hv(5, 4, 2, 2.0, "low")
    states = np.stack(np.meshgrid(*grid.coordinates(), indexing="ij"), axis=-1)
    expected = states[..., 0] ** 2 + states[..., 1] ** 2 - 0.6**2
    np.testing.assert_allclose(failure_values("hv", grid, "point"), expected, atol=1e-5)
    post = GameGrid.post(5, 2, 2.0, "low")
    states = np.stack(np.meshgrid(*post.coordinates(), indexing="ij"), axis=-1)
    np.testing.assert_allclose(failure_values("post", post, "point"), states[..., 0] ** 2 + states[..., 1] ** 2 - 0.4**2, atol=1e-5)
    with pytest.raises(ValueError, match="unknown game"):
        failure_values("bike", post, "point")
