"""Point-model and dual-circle clearances on hand-computed cases (highway_uturn.geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn import geometry


def test_point_model_is_centre_distance_minus_the_inflated_radius():
    ego = np.array([0.0, 0.0, 0.0, 1.0])
    assert geometry.hv_clearance_point(ego, np.array([3.0, 4.0, 1.0, 0.0])) == pytest.approx(5.0 - 0.6)
    assert geometry.post_clearance_point(ego, np.array([0.0, 1.0])) == pytest.approx(1.0 - 0.4)


def test_footprint_clearance_uses_the_nearest_circle_pair():
    ego = np.array([0.0, 0.0, 0.0, 1.0])  # circles at x = ±0.25
    behind = np.array([-2.0, 0.0, 0.0, 1.0])  # circles at x = -1.75, -2.25
    assert geometry.hv_clearance_footprint(ego, behind) == pytest.approx(1.5 - 0.6)
    crossing = np.array([0.0, 1.0, math.pi / 2, 1.0])  # circles at y = 1.25, 0.75
    assert geometry.hv_clearance_footprint(ego, crossing) == pytest.approx(math.hypot(0.25, 0.75) - 0.6)


def test_footprint_sees_the_overlap_the_point_model_misses():
    ego = np.array([0.0, 0.0, 0.0, 1.0])
    tailgater = np.array([-0.8, 0.0, 0.0, 1.0])  # 1 m long cars 0.8 m apart overlap
    assert geometry.hv_clearance_point(ego, tailgater) > 0
    assert geometry.hv_clearance_footprint(ego, tailgater) < 0


def test_post_footprint_clearance_and_batching():
    egos = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, math.pi / 2, 1.0]])
    post = np.array([1.0, 0.0])
    np.testing.assert_allclose(
        geometry.post_clearance_footprint(egos, post), [0.75 - 0.4, math.hypot(1.0, 0.25) - 0.4]
    )
    posts = np.array([[1.0, 0.0], [0.0, 2.0]])
    out = geometry.post_clearance_footprint(egos[0][None, :], posts)
    np.testing.assert_allclose(out, [0.75 - 0.4, math.hypot(0.25, 2.0) - 0.4])
