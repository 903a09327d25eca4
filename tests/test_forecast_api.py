from __future__ import annotations

import doctest

import numpy as np
import pytest

import dronecast.forecast
from dronecast.errors import DronecastError
from dronecast.forecast import forecast_boxes


def test_docstring_example():
    assert doctest.testmod(dronecast.forecast).failed == 0


def test_linear_motion_is_extrapolated():
    t = 5.0 + np.arange(13) / 30  # any clock origin
    boxes = np.stack([100 + 300 * t, 200 + 0 * t, 160 + 300 * t, 240 + 0 * t], 1)
    out = forecast_boxes(boxes, t, t[-1] + np.array([0.1, 0.2]), method="last_four")
    np.testing.assert_allclose(out[:, 0], boxes[-1, 0] + 300 * np.array([0.1, 0.2]))
    batch = forecast_boxes(np.stack([boxes, boxes]), t, t[-1] + np.array([0.1]), method="ca")
    assert batch.shape == (2, 1, 4)


def test_bad_input():
    with pytest.raises(DronecastError, match="increase strictly"):
        forecast_boxes(np.zeros((3, 4)), [0, 0, 1], [2])
    with pytest.raises(DronecastError, match="unknown method"):
        forecast_boxes(np.zeros((3, 4)), [0, 1, 2], [3], method="spline")
