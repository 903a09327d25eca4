"""Propeller RPM from events: hand cases for each step, and the estimate against synthetic ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.events import Events
from dronecast.errors import DronecastError
from dronecast.inputs.rpm import RPMConfig, dominant_period_us, estimate_rpm, interval_histograms, rpm_from_period


def _periodic_pixel(period_us: int, n: int, start_us: int = 1_000):
    """One pixel: a negative event each period and a positive one 1 ms after it."""
    t = np.concatenate([start_us + period_us * np.arange(n), start_us + 1_000 + period_us * np.arange(n)])
    p = np.concatenate([np.zeros(n), np.ones(n)]).astype(np.uint8)
    order = np.argsort(t, kind="stable")
    return np.full(2 * n, 10), np.full(2 * n, 20), p[order], t[order]


def test_a_periodic_pixel_by_hand():
    x, y, p, t = _periodic_pixel(5_000, 19)  # 5 ms blade passes = 6,000 RPM with two blades
    hist = interval_histograms(Events(x, y, p, t), np.array([[0, 0, 40, 40]]), np.array([100_000]))
    # per polarity 18 intervals of exactly 5,000 µs: bin [5.0, 5.1) ms; the other polarity's are the same
    expected = np.zeros(256, np.int64)
    expected[50] = 36
    np.testing.assert_array_equal(hist[0], expected)
    # alone in its bin, the peak is that bin's centre: 5,050 µs, 60 / (5.05e-3 · 2) RPM
    period = dominant_period_us(hist)
    assert period[0] == pytest.approx(5_050.0)
    assert rpm_from_period(period, 2)[0] == pytest.approx(60 / (5.05e-3 * 2))
    assert estimate_rpm(Events(x, y, p, t), np.array([[0, 0, 40, 40]]), np.array([100_000]), RPMConfig(blades=3))[0] == \
        pytest.approx(60 / (5.05e-3 * 3))


def test_window_box_and_active_pixels():
    x, y, p, t = _periodic_pixel(4_000, 24)
    # a quiet pixel (three events 3 ms apart) is below the 70th percentile of counts and is left out
    x = np.concatenate([x, [30, 30, 30]])
    y = np.concatenate([y, [30, 30, 30]])
    p = np.concatenate([p, [0, 0, 0]]).astype(np.uint8)
    t = np.concatenate([t, [40_000, 43_000, 46_000]])
    order = np.argsort(t, kind="stable")
    x, y, p, t = x[order], y[order], p[order], t[order]
    box = np.array([[0, 0, 40, 40]])
    hist = interval_histograms(Events(x, y, p, t), box, np.array([100_000]))
    assert hist[0, 30] == 0 and hist[0, 40] == 2 * 23
    # only the 100 ms before the anchor: from 50 ms on, events 50_000..95_000 (12 per polarity)
    hist = interval_histograms(Events(x, y, p, t), box, np.array([150_000]))
    assert hist[0, 40] == sum(np.diff(t[(t >= 50_000) & (p == q) & (x == 10)]).size for q in (0, 1))
    # a box with only the quiet pixel: it is then the most active one, with its 3 ms interval
    hist = interval_histograms(Events(x, y, p, t), np.array([[11, 0, 40, 40]]), np.array([100_000]))
    assert hist[0, 40] == 0 and hist[0, 30] == 2
    # a box that misses both pixels sees nothing: no period
    hist = interval_histograms(Events(x, y, p, t), np.array([[11, 0, 25, 25]]), np.array([100_000]))
    assert hist.sum() == 0 and np.isnan(dominant_period_us(hist)[0])


def test_parabolic_refinement_by_hand():
    h = np.zeros((2, 256))
    h[0, 49:52] = [2, 4, 3]  # vertex at 50 + 0.5 (2 − 3) / (2 − 8 + 3) = 50 + 1/6
    h[1, 5] = 9  # below the 1 ms minimum: ignored, so bin 60 wins
    h[1, 60] = 1
    period = dominant_period_us(h)
    assert period[0] == pytest.approx((50 + 0.5 + 1 / 6) * 100)
    assert period[1] == pytest.approx(6_050)


def test_bad_inputs_say_what_is_wrong():
    with pytest.raises(DronecastError, match="sorted"):
        interval_histograms(Events(np.zeros(2), np.zeros(2), np.zeros(2), np.array([5, 3])), np.zeros((1, 4)), [10])
    with pytest.raises(DronecastError, match="2 boxes but 1"):
        interval_histograms(Events(np.zeros(1), np.zeros(1), np.zeros(1), np.array([5])), np.zeros((2, 4)), [10])
    with pytest.raises(DronecastError, match="min_period_us"):
        RPMConfig(min_period_us=30_000)


def test_estimate_against_synthetic_ground_truth(tmp_path):
    """On synthetic FRED, which knows every rotor's RPM: the box's estimate is within 0.1 ms bins
    of a rotor's blade-pass period. With 5 ms periods a bin is 2 %: the median error to the nearest
    rotor is below that, and to the mean of the four within 5 %."""
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.datasets.fred.events import read_recording_events
    from dronecast.synth.truth import read_rotor_rpm
    from helpers import synthetic_fred

    root = synthetic_fred(tmp_path / "s", workers=1, recordings=1, duration_s=6.0, seed=5)
    events = read_recording_events(root / "0")
    labels = read_coordinates(root / "0" / "coordinates.txt")
    truth = read_rotor_rpm(root / "0")
    keep = labels.t_us >= 100_000
    est = estimate_rpm(events, labels.boxes_px[keep], labels.t_us[keep])
    true = np.concatenate([truth[d][1] for d in sorted(truth)])
    t_true = np.concatenate([truth[d][0] for d in sorted(truth)])
    ids = np.concatenate([np.full(len(truth[d][0]), d) for d in sorted(truth)])
    row = {(round(t * 1e6), d): i for i, (t, d) in enumerate(zip(t_true, ids, strict=True))}
    true = true[[row[(int(t), int(d))] for t, d in zip(labels.t_us[keep], labels.track_id[keep], strict=True)]]
    assert np.isfinite(est).mean() > 0.95
    nearest = np.nanmin(np.abs(est[:, None] / true - 1), 1)
    assert np.nanmedian(nearest) < 0.02
    assert np.nanmedian(np.abs(est / true.mean(1) - 1)) < 0.05


def test_rotor_rpm_file_errors(tmp_path):
    from dronecast.synth.truth import read_rotor_rpm
    with pytest.raises(DronecastError, match="only for synthetic"):
        read_rotor_rpm(tmp_path)
    (tmp_path / "rotor_rpm.txt").write_text("0.0: 1, 2, 3, 4, 1.0\n0.033: 1, 2, x, 4, 1.0\n")
    with pytest.raises(DronecastError, match="line 2"):
        read_rotor_rpm(tmp_path)
