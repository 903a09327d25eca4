from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.events import Events
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts, cutout_origin


def reference_cstr(x, y, p, t, t0, center, cfg, width=1280, height=720):
    """One window at a time, event by event: full-frame CSTR (counts normalized by the largest count
    in the cutout region), halved by 2×2 means, cut, padded with 0."""
    start = t0 - cfg.window_us
    count = np.zeros((2, height, width), np.int64)
    rel_sum = np.zeros((2, height, width), np.int64)
    for xi, yi, pi, ti in zip(x, y, p, t):
        if start <= ti <= t0:
            count[pi, yi, xi] += 1
            rel_sum[pi, yi, xi] += ti - start
    total = count.sum(0)
    ox, oy = cutout_origin(np.array([center]), cfg)[0] * cfg.scale
    side = cfg.size * cfg.scale
    region = total[max(oy, 0) : max(oy + side, 0), max(ox, 0) : max(ox + side, 0)]
    top = region.max() if region.size else 0  # the largest count of the cutout's own region
    img = np.zeros((3, height, width))
    with np.errstate(invalid="ignore", divide="ignore"):
        img[0] = np.where(count[0] > 0, rel_sum[0] / (count[0] * cfg.window_us), 0)
        img[2] = np.where(count[1] > 0, rel_sum[1] / (count[1] * cfg.window_us), 0)
    img[1] = total / top if top > 0 else 0
    s = cfg.scale
    half = img.reshape(3, height // s, s, width // s, s).mean((2, 4))
    ox, oy = cutout_origin(np.array([center]), cfg)[0]
    out = np.zeros((3, cfg.size, cfg.size))
    for i in range(cfg.size):
        for j in range(cfg.size):
            if 0 <= oy + i < height // s and 0 <= ox + j < width // s:
                out[:, i, j] = half[:, oy + i, ox + j]
    return out


def _events(n, duration_us, seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, duration_us, n))
    # half of them clustered around a moving "drone", the rest uniform noise
    drone = rng.random(n) < 0.5
    x = np.where(drone, (300 + t / duration_us * 400 + rng.normal(0, 15, n)).clip(0, 1279), rng.integers(0, 1280, n))
    y = np.where(drone, (100 + rng.normal(0, 10, n)).clip(0, 719), rng.integers(0, 720, n))
    return x.astype(np.uint16), y.astype(np.uint16), rng.integers(0, 2, n).astype(np.uint8), t


def test_matches_per_event_reference():
    cfg = CutoutConfig(window_s=0.05)
    x, y, p, t = _events(20_000, 300_000, seed=0)
    anchors = np.array([250_000, 60_000, 120_000, 120_000, 299_999, 10_000])  # unsorted, repeated
    centers = np.array([[500, 100], [40, 700], [650, 110], [1279, 0], [300.4, 99.6], [640, 360]])
    ours = cstr_cutouts(Events(x, y, p, t), anchors, centers, cfg)
    for k in range(len(anchors)):
        ref = reference_cstr(x, y, p, t, anchors[k], centers[k], cfg)
        np.testing.assert_allclose(ours[k], ref, rtol=1e-6, atol=1e-7)
        assert ours[k].any()


def test_never_sees_events_after_the_anchor():
    cfg = CutoutConfig(window_s=0.05)
    x, y, p, t = _events(20_000, 300_000, seed=1)
    anchors = np.array([100_000, 200_000])
    centers = np.array([[460, 100], [600, 100]])
    before = cstr_cutouts(Events(x, y, p, t), anchors, centers, cfg)
    later = t > 200_000
    x2, y2, p2 = x.copy(), y.copy(), p.copy()
    x2[later], y2[later], p2[later] = 600, 100, 1 - p2[later]  # every later event moved onto the cutout
    after = cstr_cutouts(Events(x2, y2, p2, t), anchors, centers, cfg)
    assert np.array_equal(before, after)


def test_unsorted_events_rejected():
    from dronecast.errors import DronecastError

    with pytest.raises(DronecastError, match="sorted"):
        cstr_cutouts(Events(np.zeros(2), np.zeros(2), np.zeros(2), np.array([5, 1])), np.array([3]), np.array([[0, 0]]))
