"""Box conversions (dronecast.boxes) against hand-computed boxes, on NumPy and torch alike, and the
annotation reader's normalized boxes against the formula of SPEC §1 on real FRED lines."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.boxes import corner_std, in_pixels, normalized, to_centre_size, to_corners
from dronecast.datasets.fred.annotations import read_coordinates

CENTRE_SIZE = [[640.0, 360.0, 100.0, 50.0], [10.0, 20.0, 4.0, 8.0]]
CORNERS = [[590.0, 335.0, 690.0, 385.0], [8.0, 16.0, 12.0, 24.0]]  # x1 = cx − w/2, …, by hand


@pytest.mark.parametrize("kind", [np.array, torch.tensor])
def test_centre_size_and_corners_by_hand(kind):
    boxes, corners = kind(CENTRE_SIZE), kind(CORNERS)
    assert type(to_corners(boxes)) is type(boxes)
    assert np.allclose(np.asarray(to_corners(boxes)), CORNERS)
    assert np.allclose(np.asarray(to_centre_size(corners)), CENTRE_SIZE)
    norm = normalized(boxes, (1280, 720))
    assert np.allclose(np.asarray(norm)[0], [0.5, 0.5, 100 / 1280, 50 / 720])
    assert np.allclose(np.asarray(in_pixels(norm, (1280, 720))), CENTRE_SIZE)


@pytest.mark.parametrize("kind", [np.array, torch.tensor])
def test_corner_std_by_hand(kind):
    # σ_cx = 3, σ_w = 8: σ_x1 = √(9 + 64/4) = 5; σ_cy = 6, σ_h = 16: σ_y1 = √(36 + 64) = 10
    out = corner_std(kind([[3.0, 6.0, 8.0, 16.0]]))
    assert np.allclose(np.asarray(out), [[5.0, 10.0, 5.0, 10.0]])


def test_real_annotations_normalize_as_the_spec_writes_it(sample):
    ann = read_coordinates(sample / "recordings" / "0" / "coordinates.txt")
    x1, y1, x2, y2 = ann.boxes_px.T
    expected = np.stack([(x1 + x2) / 2 / 1280, (y1 + y2) / 2 / 720, (x2 - x1) / 1280, (y2 - y1) / 720], 1)
    assert len(expected) > 1000
    np.testing.assert_array_equal(ann.normalized_boxes(), expected)
