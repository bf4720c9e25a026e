"""shield.values.control: the bang-bang box maximiser and box minimum against brute force over corners."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX
from shield.values.control import INSENSITIVE, box_maximiser, box_minimum

BOXES = [EV_CONTROL_BOX, HV_CONTROL_BOX, (-0.5, 2.0, 0.25, 3.0)]  # the last one off-centre


def _low_high(box):
    box = tuple(box)
    return np.array([box[0], box[2]]), np.array([box[1], box[3]])


def _corners(low, high):
    return np.array(list(itertools.product((low[0], high[0]), (low[1], high[1]))))


@pytest.mark.parametrize("box", BOXES)
@pytest.mark.parametrize("xp", [np, jnp])
def test_box_maximiser_and_minimum_match_the_corners(box, xp):
    low, high = _low_high(box)
    rng = np.random.default_rng(0)
    g = rng.normal(size=(200, 2))
    corners = _corners(low, high)
    scores = g @ corners.T  # (200, 4): g · u at every corner
    u = np.asarray(box_maximiser(xp.asarray(g), low, high, keep=xp.zeros((200, 2)), xp=xp))
    np.testing.assert_allclose(u, corners[scores.argmax(-1)], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(box_minimum(xp.asarray(g), low, high, xp=xp)), scores.min(-1),
                               rtol=1e-5, atol=1e-6)
    # A linear function's optimum over the box is at a corner: no interior sample does better.
    samples = rng.uniform(low, high, size=(500, 2))
    assert np.all(np.sum(g * u, -1) >= (g @ samples.T).max(-1) - 1e-6)
    assert np.all(np.asarray(box_minimum(xp.asarray(g), low, high, xp=xp)) <= (g @ samples.T).min(-1) + 1e-5)


def test_box_minimum_by_hand():
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    np.testing.assert_allclose(box_minimum(np.array([2.0, -3.0]), low, high), 2 * -1 + -3 * 2)
    np.testing.assert_allclose(box_minimum(np.array([-2.0, 3.0]), low, high), -2 * 1 + 3 * 0)
    np.testing.assert_allclose(box_minimum(np.array([0.0, 0.0]), low, high), 0.0)


def test_keep_is_used_where_the_value_is_insensitive_and_clipped_to_the_box():
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    keep = np.array([[0.3, -0.4], [5.0, -7.0], [0.3, 0.4]])
    g = np.array([[0.0, 0.0], [0.0, 0.0], [INSENSITIVE / 2, -INSENSITIVE / 2]])
    u = box_maximiser(g, low, high, keep=keep)
    np.testing.assert_allclose(u, [[0.3, -0.4], [1.0, -2.0], [0.3, 0.4]])
    # Only the insensitive component keeps its value; the other goes to its bound.
    u = box_maximiser(np.array([0.0, -1.0]), low, high, keep=np.array([0.3, 0.4]))
    np.testing.assert_allclose(u, [0.3, -2.0])


def test_tol_sets_the_insensitive_band():
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    g = np.array([1e-4, -1e-4])
    keep = np.array([0.25, 0.5])
    np.testing.assert_allclose(box_maximiser(g, low, high, keep=keep), [1.0, -2.0])  # |g| > 1e-6
    np.testing.assert_allclose(box_maximiser(g, low, high, keep=keep, tol=1e-3), keep)
    # tol = 0: any nonzero sensitivity goes bang-bang, exactly zero keeps.
    np.testing.assert_allclose(box_maximiser(np.array([1e-12, 0.0]), low, high, keep=keep, tol=0.0), [1.0, 0.5])
    # At |g| == tol the value counts as insensitive.
    np.testing.assert_allclose(box_maximiser(np.array([1e-3, -1e-3]), low, high, keep=keep, tol=1e-3), keep)
