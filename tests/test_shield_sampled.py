"""shield.sampled: the sampled-data filter over the lane game (tiny lattice), posts included."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import DT, LOWER_LANE_Y, POSTS_XY
from shield.filter import SafetyFilter
from shield.sampled import SampledDataFilter, next_post_values, worst_next_values
from shield.discrete import DISTURBANCES

NO_HVS = np.zeros((0, 4))


@pytest.fixture(scope="module")
def base(tiny_lane_value_functions):
    return SafetyFilter.from_value_functions(tiny_lane_value_functions, value_margin=0.1, post_value_margin=0.0)


def test_refuses_a_bad_decay_and_the_paper_game(base, tiny_value_functions):
    for decay in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="decay"):
            SampledDataFilter(base, decay=decay)
        with pytest.raises(ValueError, match="post_decay"):
            SampledDataFilter(base, post_decay=decay)
    with pytest.raises(ValueError, match="lane game only"):
        SampledDataFilter(SafetyFilter.from_value_functions(tiny_value_functions))


def test_requirement(base):
    h = np.array([-0.2, 0.0, 0.05, 0.4])
    recovery = -0.2 - DT * float(base.alpha(np.array(-0.2)))
    assert recovery > -0.2  # below the margin every requirement is a recovery, at the base α
    np.testing.assert_allclose(SampledDataFilter(base, decay=1.0).required(h), [recovery, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(SampledDataFilter(base, decay=0.25).required(h), [recovery, 0.0, 0.0375, 0.3])
    # posts have their own decay; without one they take the HVs'
    split = SampledDataFilter(base, decay=0.25, post_decay=1.0)
    np.testing.assert_allclose(split.required(h, post=True), [recovery, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(split.required(h), [recovery, 0.0, 0.0375, 0.3])
    np.testing.assert_allclose(SampledDataFilter(base, decay=0.25).required(h, post=True), [recovery, 0.0, 0.0375, 0.3])
    by_alpha = SampledDataFilter(base).required(h)
    expected = h - DT * base.alpha(h)
    np.testing.assert_allclose(by_alpha, np.where(h >= 0, np.maximum(expected, 0.0), expected))


def test_a_post_ahead_is_avoided_and_only_with_its_constraint(base):
    """Full throttle at a post 1.5 m ahead at 2.5 m/s (safe now, not after a hold of it): the
    post constraint changes the control to one whose value at the end of the hold is higher,
    and meets the requirement where a candidate can; without post constraints the nominal
    passes as it is."""
    post = POSTS_XY[np.argmin(POSTS_XY[:, 0])]  # the westernmost: nothing lies beyond it
    ego = np.array([post[0] - 1.5, post[1], 0.0, 2.5])
    nominal = np.array([0.0, 1.0])
    result = SampledDataFilter(base, decay=1.0)(ego, NO_HVS, POSTS_XY, nominal)
    assert result.h >= 0 and not np.allclose(result.control, nominal)

    def after(control):
        return float(np.asarray(next_post_values(base.post_vf, jnp.asarray(ego, jnp.float32),
                                                 jnp.asarray(post[None], jnp.float32),
                                                 jnp.asarray(control[None], jnp.float32))).min())

    assert after(nominal) < base.post_value_margin < after(result.control) or not result.feasible
    assert after(result.control) > after(nominal)
    without_posts = SampledDataFilter(SafetyFilter.from_value_functions(_vfs(base), n_posts=0, value_margin=0.1), decay=1.0)
    np.testing.assert_allclose(without_posts(ego, NO_HVS, POSTS_XY, nominal).control, nominal)


def test_hv_requirement_holds_for_the_chosen_control(base):
    """An EV entering the HV's lane 1.5 m ahead of it: the chosen control's worst next value
    meets the requirement; the nominal (stop in the lane) does not."""
    ego = np.array([1.5, LOWER_LANE_Y + 0.3, -math.pi / 4, 1.0])
    hv = np.array([0.0, LOWER_LANE_Y, 0.0, 1.5])
    sampled = SampledDataFilter(base, decay=1.0)
    nominal = np.array([0.0, -1.0])
    result = sampled(ego, hv[None], np.zeros((0, 2)), nominal)
    worst = np.asarray(worst_next_values(base.hv_vf, jnp.asarray(ego, jnp.float32), jnp.asarray(hv, jnp.float32),
                                         jnp.asarray(np.stack([result.control, nominal]), jnp.float32),
                                         jnp.asarray(DISTURBANCES, jnp.float32)))
    if result.feasible:
        assert worst[0] - base.value_margin >= result.need - 1e-6
        assert worst[1] - base.value_margin < result.need or np.allclose(result.control, nominal)
    else:  # no candidate meets it: the one with the largest worst next value is taken
        assert worst[0] >= worst[1] - 1e-6


def test_post_constraints_use_their_own_margin(tiny_lane_value_functions):
    """``post_value_margin`` moves only the post rows' offsets; by default it is ``value_margin``."""
    vfs = tiny_lane_value_functions
    assert SafetyFilter.from_value_functions(vfs, value_margin=0.2).post_value_margin == 0.2
    ego = np.array([POSTS_XY[3, 0] - 0.2, LOWER_LANE_Y + 0.2, 0.0, 1.0])
    hv = np.array([[-3.0, LOWER_LANE_Y, 0.0, 1.0]])
    same = SafetyFilter.from_value_functions(vfs, value_margin=0.2).constraints(ego, hv, POSTS_XY)
    own = SafetyFilter.from_value_functions(vfs, value_margin=0.2, post_value_margin=0.0).constraints(ego, hv, POSTS_XY)
    posts = np.array([k == "post" for k in same.kinds])
    assert posts.any() and not posts.all()
    np.testing.assert_allclose(own.offsets[~posts], same.offsets[~posts])
    assert np.all(own.offsets[posts] > same.offsets[posts])
    with pytest.raises(ValueError, match="post_value_margin"):
        SafetyFilter.from_value_functions(vfs, post_value_margin=-0.1)


def _vfs(base):
    """The value functions a filter was built from, as ``from_value_functions`` reads them."""
    from types import SimpleNamespace

    return SimpleNamespace(hv=base.hv_vf, post=base.post_vf)


def test_post_decay_only_touches_the_post_constraints(base):
    """With posts only, the filter follows ``post_decay``: at a post 1.5 m ahead at 2.5 m/s a
    rate limit (0.2 of h per hold) changes full throttle where ``post_decay = 1`` asks only for
    the next value to stay above the margin; the requirement reported is the post one."""
    post = POSTS_XY[np.argmin(POSTS_XY[:, 0])]
    ego = np.array([post[0] - 3.0, post[1] + 0.8, 0.0, 1.0])
    nominal = np.array([0.0, 1.0])
    slow = SampledDataFilter(base, decay=1.0, post_decay=0.2)(ego, NO_HVS, POSTS_XY, nominal)
    free = SampledDataFilter(base, decay=0.2, post_decay=1.0)(ego, NO_HVS, POSTS_XY, nominal)
    assert free.need == pytest.approx(0.0) and slow.need == pytest.approx(0.8 * slow.h, rel=1e-5)
    assert free.h_plus >= 0.0
