"""shield.post_row: the post row as one obstacle (tiny lattice), and the sampled filter behind it."""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import POSTS_XY
from highway_uturn.geometry import post_clearance_footprint
from shield import post_row
from shield.filter import SafetyFilter
from shield.relative import post_relative_state
from shield.sampled import SampledDataFilter

NO_HVS = np.zeros((0, 4))


@pytest.fixture(scope="module")
def row(tiny_post_row):
    return tiny_post_row


def test_the_lattice_holds_the_row_and_refuses_bad_input():
    grid = post_row.row_grid(POSTS_XY, 0.25, 12, 5)
    assert grid.lo[0] <= POSTS_XY[:, 0].min() - post_row.X_MARGIN and grid.hi[0] >= POSTS_XY[:, 0].max() + post_row.X_MARGIN
    assert grid.lo[1] <= -2.0 and grid.hi[1] >= 2.0 and grid.spacings[0] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="at least one post"):
        post_row.row_grid(np.zeros((0, 2)), 0.25, 12, 5)
    with pytest.raises(ValueError, match="unknown grid preset"):
        post_row.load_post_row("huge")


def test_value_is_below_the_failure_and_equals_it_at_rest(row):
    from shield.discrete import _nodes

    grid = post_row.row_grid(POSTS_XY, *post_row.LATTICES["tiny"])
    failure = np.asarray(post_row.row_failure(POSTS_XY)(_nodes(grid)))
    values = np.asarray(row.vf.values)
    assert np.all(values <= failure + 1e-6) and np.any(values < failure - 0.1)
    at_rest = np.array([1.5, 0.0, 0.0, 0.0])  # stopped in the opening's middle, a lattice node
    assert float(row.value(at_rest)) == pytest.approx(float(post_clearance_footprint(at_rest[None], POSTS_XY).min()), abs=1e-4)


def test_the_row_sees_the_gap_no_single_post_value_sees(row, tiny_lane_value_functions):
    """Heading 35° at 4 m/s into the 1 m gap between the posts at (4, 0) and (5, 0), 1 m short of
    the row: every post alone reads above a 0.1 m margin, the row (the union) below it."""
    ego = np.array([4.5 - 1.0 / math.tan(math.radians(35)), -1.0, math.radians(35), 4.0])
    singles = np.asarray(tiny_lane_value_functions.post.value(
        post_relative_state(jnp.asarray(ego, jnp.float32)[None], jnp.asarray(POSTS_XY, jnp.float32))))
    assert singles.min() > 0.1 > float(row.value(ego)) + 0.04


def test_matches_only_its_posts(row):
    assert row.matches(POSTS_XY) and row.matches(POSTS_XY[::-1])
    assert not row.matches(POSTS_XY[:-1]) and not row.matches(POSTS_XY + np.array([0.5, 0.0]))


def test_a_cached_row_is_validated(row, shield_cache_dir):
    """The file is reused as it is; a corrupt one is refused with a warning and solved again;
    other posts get a file of their own."""
    path = row.vf.metadata["path"]
    again = post_row.load_post_row("tiny", cache_dir=shield_cache_dir, progress=False)
    np.testing.assert_array_equal(np.asarray(again.vf.values), np.asarray(row.vf.values))
    with open(path, "r+b") as handle:
        handle.seek(200)
        handle.write(b"\x00" * 64)
    with pytest.warns(RuntimeWarning, match="recomputing"):
        rebuilt = post_row.load_post_row("tiny", cache_dir=shield_cache_dir, progress=False)
    np.testing.assert_allclose(np.asarray(rebuilt.vf.values), np.asarray(row.vf.values), atol=1e-6)
    moved = POSTS_XY[POSTS_XY[:, 0] > 0]
    assert post_row.cache_key(post_row.row_grid(moved, 0.25, 12, 5), moved) != post_row.cache_key(
        post_row.row_grid(POSTS_XY, 0.25, 12, 5), POSTS_XY)


def test_the_sampled_filter_checks_the_row_as_one_constraint(row, tiny_lane_value_functions):
    """With the row, the post constraint is the row's value: full throttle into the gap is
    changed to a control whose row value after the hold meets the requirement; where the
    observed posts are another layout the filter warns once and checks the posts one by one."""
    base = SafetyFilter.from_value_functions(tiny_lane_value_functions, value_margin=0.1, post_value_margin=0.1)
    shielded = SampledDataFilter(base, decay=1.0, post_row=row)
    ego = np.array([4.5 - 1.5 / math.tan(math.radians(35)), -1.5, math.radians(35), 2.6])
    nominal = np.array([0.0, 1.0])
    result = shielded(ego, NO_HVS, POSTS_XY, nominal)
    after = np.asarray(row.next_values(ego, np.stack([result.control, nominal])))
    assert result.h == pytest.approx(float(row.value(ego)) - 0.1, abs=1e-5)
    if result.feasible:
        assert after[0] - 0.1 >= result.need - 1e-6
    assert after[0] >= after[1] - 1e-6
    other = POSTS_XY + np.array([0.5, 0.0])
    with pytest.warns(RuntimeWarning, match="not the post row"):
        shielded(ego, NO_HVS, other, nominal)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shielded(ego, NO_HVS, other, nominal)  # once only
