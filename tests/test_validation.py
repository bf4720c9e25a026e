"""shield.validation.check_array: shapes with free axes, finiteness on both code paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shield.validation import check_array


def test_returns_a_float_array_of_the_value():
    out = check_array("x", [1, 2, 3], (3,))
    assert isinstance(out, np.ndarray) and out.dtype == float
    np.testing.assert_array_equal(out, [1.0, 2.0, 3.0])
    out = check_array("hvs", np.zeros((5, 4), np.float32), (None, 4))
    assert out.shape == (5, 4) and out.dtype == float
    assert check_array("hvs", np.zeros((0, 4)), (None, 4)).shape == (0, 4)
    assert check_array("s", 2.5, ()).shape == ()


@pytest.mark.parametrize(
    "value, shape, wanted",
    [
        (np.zeros(3), (4,), r"\(4\), got \(3,\)"),
        (np.zeros((2, 3)), (None, 4), r"\(N, 4\), got \(2, 3\)"),
        (np.zeros((2, 4, 1)), (None, 4), r"\(N, 4\), got \(2, 4, 1\)"),
        (np.zeros(4), (None, 4), r"\(N, 4\), got \(4,\)"),
        (np.zeros((1, 4)), (4,), r"\(4\), got \(1, 4\)"),
    ],
)
def test_a_wrong_shape_raises_naming_the_array(value, shape, wanted):
    with pytest.raises(ValueError, match=r"^ego must have shape " + wanted):
        check_array("ego", value, shape)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("size", [4, 64, 65, 500])  # both sides of the small-array path
def test_a_non_finite_value_raises_naming_the_array(bad, size):
    value = np.ones(size)
    value[size // 2] = bad
    with pytest.raises(ValueError, match="^posts must be finite"):
        check_array("posts", value, (None,))
    value[size // 2] = 1.0
    np.testing.assert_array_equal(check_array("posts", value, (None,)), value)
