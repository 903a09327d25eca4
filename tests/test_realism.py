"""The realism report (dronecast compare): its statistics on hand cases and on the real sample."""

from __future__ import annotations

import json

import numpy as np

from dronecast.cli import main
from dronecast.datasets.root import FRED_FRAME, Frame
from dronecast.diagnostics.motion_prior import fit_constant_acceleration, prior_features
from dronecast.diagnostics.realism import acceleration_autocorrelation, lagged_pairs, motion_samples
from dronecast.windows import Windows
from reference import reference_windows


def _track_windows(centres_px: np.ndarray, size_px=(40.0, 20.0), recording=0, track=1,
                   frame: Frame = FRED_FRAME) -> Windows:
    """Stride-1 windows (13 + 24 boxes) of one track whose box centres are ``centres_px`` [K,2], one
    per label period of ``frame`` (FRED: 30 Hz), in pixels of its sensor."""
    tau = frame.label_period_s
    scale = np.array(frame.sensor_px, dtype=np.float64)
    boxes = np.column_stack([centres_px / scale, np.full((len(centres_px), 2), size_px) / scale])
    starts = np.arange(len(centres_px) - 36)
    hb = np.stack([boxes[s : s + 13] for s in starts])
    fb = np.stack([boxes[s + 13 : s + 37] for s in starts])
    ht = np.tile((np.arange(13) - 12) * tau, (len(starts), 1))
    ft = np.tile(np.arange(1, 25) * tau, (len(starts), 1))
    anchors = np.round((starts + 12) * tau * 1e6).astype(np.int64)
    n = len(starts)
    return Windows(hb, ht, fb, ft, np.full(n, recording), np.full(n, track), anchors, frame=frame)


def test_a_straight_constant_speed_track():
    """90 px/s to the right: speed 90 px/s, no acceleration, jerk or turning, box size √(40·20)."""
    t = np.arange(200) * 0.033333
    w = _track_windows(np.column_stack([100 + 90 * t, 300 + 0 * t]))
    _, v0, acc = fit_constant_acceleration(w)
    s = motion_samples(w, v0, acc)
    np.testing.assert_allclose(s["speed_px_s"], 90.0, rtol=1e-6)
    assert s["acc_px_s2"].max() < 1e-6 and s["jerk_px_s3"].max() < 1e-4 and s["turn_rate_rad_s"].max() < 1e-9
    np.testing.assert_allclose(s["box_size_px"], np.sqrt(800.0), rtol=1e-9)


def test_statistics_at_another_rate_and_sensor_are_in_its_pixels_and_seconds():
    """A turn at 25 Hz on a 640×512 sensor: speed, turn rate and box size in that sensor's pixels and
    in seconds; jerk and turn over 0.4 s = 10 labels; lagged pairs 0.04 s apart; the position feature
    centred on that sensor. Hand values: a circle of radius 100 px at 0.5 rad/s."""
    frame = Frame((640, 512), 0.04)
    t = np.arange(300) * 0.04
    w = _track_windows(np.column_stack([320 + 100 * np.cos(0.5 * t), 256 + 100 * np.sin(0.5 * t)]),
                       size_px=(30.0, 30.0), frame=frame)
    c0, v0, acc = fit_constant_acceleration(w)
    s = motion_samples(w, v0, acc)
    np.testing.assert_allclose(s["speed_px_s"], 50.0, rtol=0.01)  # r ω
    np.testing.assert_allclose(s["acc_px_s2"], 25.0, rtol=0.02)  # r ω²
    np.testing.assert_allclose(s["turn_rate_rad_s"], 0.5, rtol=0.01)
    np.testing.assert_allclose(s["box_size_px"], 30.0, rtol=1e-9)
    assert len(s["jerk_px_s3"]) == len(w) - 10  # pairs 0.4 s = 10 labels apart
    i, j = lagged_pairs(w, 3)
    assert len(i) == len(w) - 3 and (w.anchor_t_us[j] - w.anchor_t_us[i] == 120_000).all()
    features = prior_features(c0, v0, frame.sensor_px)
    np.testing.assert_allclose(features[:, :2], (c0 / [640, 512]) - 0.5)


def test_lagged_pairs_stay_within_a_track_and_skip_gaps():
    t = np.arange(100) * 0.033333
    a = _track_windows(np.column_stack([100 + 0 * t, 300 + 0 * t]), track=1)
    b = _track_windows(np.column_stack([100 + 0 * t, 300 + 0 * t]), track=2)
    shuffled = Windows.concat([b, a]).take(np.random.default_rng(0).permutation(2 * len(a)))
    for lag in (0, 1, 12):
        i, j = lagged_pairs(shuffled, lag)
        assert len(i) == 2 * (len(a) - lag)  # every track's pairs, none across tracks
        assert (shuffled.track[i] == shuffled.track[j]).all()
        np.testing.assert_allclose(shuffled.anchor_t_us[j] - shuffled.anchor_t_us[i], lag * 33_333, atol=lag + 1)


def test_autocorrelation_of_a_sinusoidal_acceleration():
    """a(t) = cos(ω t): its autocorrelation at lag L is cos(ω L τ) (over whole periods)."""
    period_labels = 60
    k = np.arange(20 * period_labels)
    acc = np.column_stack([np.cos(2 * np.pi * k / period_labels), np.zeros(len(k))])
    w = _track_windows(np.zeros((len(k) + 36, 2)))
    got = acceleration_autocorrelation(w.take(np.arange(len(k))), acc, max_lag=15)
    expected = np.cos(2 * np.pi * np.arange(16) / period_labels)
    np.testing.assert_allclose(got, expected, atol=0.02)


def test_compare_on_the_real_sample_against_synthetic(tmp_path, sample):
    synth = tmp_path / "synth"
    assert main(["synth", str(synth), "--recordings", "4", "--seconds", "30", "--annotations-only"]) == 0
    out = tmp_path / "cmp"
    assert main(["compare", f"real={sample / 'recordings'}", f"synthetic={synth}", "--out", str(out)]) == 0
    stats = json.loads((out / "compare.json").read_text())
    assert set(stats) == {"real", "synthetic"} and (out / "compare.png").stat().st_size > 10_000
    # the real column counts the windows of both recordings, as a plain per-track walk finds them
    expected = sum(len(reference_windows(sample / "recordings" / r / "coordinates.txt")) for r in ("0", "132"))
    assert stats["real"]["windows"] == expected and stats["real"]["recordings"] == 2
    # and its box-size median is that of the walk's anchor boxes (corners → √(w·h) in px)
    sizes = [np.sqrt(h[-1][2] * 1280 * h[-1][3] * 720) for r in ("0", "132")
             for h, *_ in reference_windows(sample / "recordings" / r / "coordinates.txt")]
    assert abs(stats["real"]["box_size_px"]["median"] - np.median(sizes)) < 1e-6
    table = (out / "compare.md").read_text()
    assert "| CA / CV ADE_C @0.8 s |" in table and "| statistic | real | synthetic |" in table
    assert main(["compare", f"real={sample / 'recordings'}", "--out", str(tmp_path / "one")]) == 2
    assert main(["compare", "a=/nonexistent", f"b={synth}", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()  # a wrong root fails before the folder is claimed
