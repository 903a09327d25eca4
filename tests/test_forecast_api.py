from __future__ import annotations

import doctest

import numpy as np
import pytest

import dronecast.deploy.forecast
from dronecast.deploy.forecast import forecast_boxes
from dronecast.errors import DronecastError


def test_docstring_example():
    assert doctest.testmod(dronecast.deploy.forecast).failed == 0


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


def test_return_std_is_the_filters_spread_in_corner_pixels():
    import torch

    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.filters.predictive import kalman_forecast_std

    t = np.arange(13) / 30
    boxes = np.stack([600 + 90 * t, 350 + 0 * t, 640 + 90 * t, 380 + 0 * t], 1)
    lead = np.array([0.1, 0.4, 0.8])
    mean, std = forecast_boxes(boxes, t, t[-1] + lead, return_std=True)
    np.testing.assert_array_equal(mean, forecast_boxes(boxes, t, t[-1] + lead))
    box = kalman_forecast_std(torch.from_numpy(t - t[-1])[None], torch.from_numpy(lead)[None], FRED_PAPER_CV)[0].numpy()
    x = np.sqrt(box[:, 0] ** 2 + box[:, 2] ** 2 / 4) * 1280  # x1 = cx − w/2, independent channels
    y = np.sqrt(box[:, 1] ** 2 + box[:, 3] ** 2 / 4) * 720
    np.testing.assert_allclose(std, np.stack([x, y, x, y], 1), rtol=1e-12)


def test_return_std_with_a_calibration(tmp_path):
    from dronecast.metrics.uncertainty import Calibration

    t = np.arange(13) / 30
    boxes = np.stack([600 + 90 * t, 350 + 0 * t, 640 + 90 * t, 380 + 0 * t], 1)
    steps = 24
    temperature = np.tile(np.arange(1, steps + 1, dtype=float)[:, None], (1, 4))  # step k (1-based) → ×k
    empirical = np.full((steps, 4), 0.01)
    cal = Calibration(temperature, empirical, windows=100)
    lead = np.array([1, 12, 24, 40]) / 30  # the last is past the calibrated horizon: it takes step 24's factor
    raw = forecast_boxes(boxes, t, t[-1] + lead, return_std=True)[1]
    calibrated = forecast_boxes(boxes, t, t[-1] + lead, return_std=True, calibration=cal)[1]
    np.testing.assert_allclose(calibrated / raw, np.array([1, 12, 24, 24])[:, None] * np.ones(4), rtol=1e-12)
    # last-four: the empirical spread only, from a baselines calibration file
    path = tmp_path / "b_calibration.json"
    import json
    path.write_text(json.dumps({"last_four": cal.as_dict()}))
    std = forecast_boxes(boxes, t, t[-1] + lead[:1], method="last_four", return_std=True, calibration=path)[1]
    np.testing.assert_allclose(std[0, 0], np.sqrt(0.01**2 + 0.01**2 / 4) * 1280, rtol=1e-12)
    with pytest.raises(DronecastError, match="no spread of its own"):
        forecast_boxes(boxes, t, t[-1] + lead, method="last_four", return_std=True)
    with pytest.raises(DronecastError, match="no cv_kalman calibration"):
        forecast_boxes(boxes, t, t[-1] + lead, return_std=True, calibration=path)
