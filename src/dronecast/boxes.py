"""Box conversions, written once: centre-size boxes (cx, cy, w, h) ↔ corners (x1, y1, x2, y2), in
pixels or normalized by the sensor, and the corner spread of a Gaussian box.

Every function takes NumPy arrays or torch tensors [...,4] and returns the same kind; torch is never
imported here (a tensor argument means it is loaded), so the readers below can use these without
making ``dronecast --help`` wait for it.
"""

from __future__ import annotations

import numpy as np


def _concat(parts: list, like):
    if type(like).__module__.startswith("torch"):
        import torch

        return torch.cat(parts, -1)
    return np.concatenate(parts, -1)


def _sqrt(x):
    return x.sqrt() if type(x).__module__.startswith("torch") else np.sqrt(x)


def _sensor_scale(sensor_px: tuple[int, int], like):
    w, h = sensor_px
    if type(like).__module__.startswith("torch"):
        return like.new_tensor([w, h, w, h])
    return np.array([w, h, w, h], dtype=np.result_type(like, np.float32))


def to_corners(boxes):
    """Centre-size boxes [...,4] → corners (x1, y1, x2, y2) [...,4], in the same unit."""
    half = boxes[..., 2:] / 2
    return _concat([boxes[..., :2] - half, boxes[..., :2] + half], boxes)


def to_centre_size(corners):
    """Corners (x1, y1, x2, y2) [...,4] → centre-size boxes (cx, cy, w, h) [...,4], in the same unit."""
    return _concat([(corners[..., :2] + corners[..., 2:]) / 2, corners[..., 2:] - corners[..., :2]], corners)


def normalized(boxes_px, sensor_px: tuple[int, int]):
    """Boxes [...,4] in pixels of a ``sensor_px`` (width, height) frame → normalized by it (either layout)."""
    return boxes_px / _sensor_scale(sensor_px, boxes_px)


def in_pixels(boxes, sensor_px: tuple[int, int]):
    """Normalized boxes [...,4] → pixels of a ``sensor_px`` (width, height) frame (either layout)."""
    return boxes * _sensor_scale(sensor_px, boxes)


def corner_std(std):
    """Std [...,4] of the corners of a box whose (cx, cy, w, h) are independent Gaussians with std
    ``std`` [...,4]: x1 = cx − w/2, so σ_x1² = σ_cx² + σ_w²/4 (the same for x2, y1, y2)."""
    s = _sqrt(std[..., :2] ** 2 + std[..., 2:] ** 2 / 4)
    return _concat([s, s], std)
