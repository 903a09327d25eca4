"""The outcome gate (dronecast.residual.gate): batch decisions against a per-window reference loop and a
hand-made case, and the online score (TrackOutcomes) fed a real FRED recording's labels against the
batch decisions for the same windows."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.root import FRED_FRAME, Frame
from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.metrics.accuracy import window_ade_center_px
from dronecast.residual.gate import TrackOutcomes, outcome_gate, track_segments
from dronecast.windows import annotation_windows


def reference_gate(gain, segment, anchor, resolved):
    """The rule written out window by window."""
    use = np.zeros(len(gain), bool)
    for i in range(len(gain)):
        same = (segment == segment[i]) & (resolved <= anchor[i])
        use[i] = same.any() and gain[same].sum() < 0
    return use


def test_a_hand_made_track():
    # anchors 0, 10, 20, 30 µs, each resolved 15 µs later; window 0 lost to the filter by 1 px,
    # window 1 beat it by 3 px
    gain = np.array([1.0, -3.0, 5.0, 0.0])
    anchor = np.array([0, 10, 20, 30])
    use = outcome_gate(gain, np.zeros(4, int), anchor, anchor + 15)
    # 0, 10: nothing resolved yet; 20: window 0 (+1) resolved; 30: windows 0 and 1 (+1 - 3 < 0)
    assert use.tolist() == [False, False, False, True]
    # another segment's evidence is not this one's
    use = outcome_gate(gain, np.array([0, 1, 0, 2]), anchor, anchor + 15)
    assert use.tolist() == [False, False, False, False]
    use = outcome_gate(gain, np.array([0, 1, 0, 1]), anchor, anchor + 15)
    assert use.tolist() == [False, False, False, True]  # 30 sees 10 (−3), its own segment's


def test_segments_break_at_a_gap_between_anchors_and_between_tracks():
    period_us = 40_000  # 25 Hz
    anchor = np.array([0, 40_000, 80_000, 2_000_000, 2_040_000, 0, 40_000, 90_000])
    track = np.array([1, 1, 1, 1, 1, 2, 2, 2])
    seg = track_segments(np.zeros(8, int), track, anchor, Frame(label_period_s=period_us / 1e6).max_step_us)
    # track 1: a 1.92 s step; track 2: 50 ms = 1.25 periods joins, its first windows start it
    assert (seg[:3] == seg[0]).all() and (seg[3:5] == seg[3]).all() and seg[3] != seg[0]
    assert (seg[5:] == seg[5]).all() and seg[5] not in seg[:5]
    other = track_segments(np.array([0, 1]), np.array([1, 1]), np.array([0, 40_000]), 60_000)
    assert other[0] != other[1]  # the same track id in another recording


def test_a_capped_part_keeps_its_windows_segments(sample):
    """Real FRED recording 132 (15 segments hold windows): with each window's last future label as its
    reach, every window gets the segments the root's gap rule gives (the same partition), every 4th
    window the full set's partition restricted to it, and a row that is always ahead is used on a capped
    part as on the whole (where one window per segment came first, before the fix it never was)."""
    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.residual.gate import gated_forecasts

    windows, _ = annotation_windows(read_coordinates(sample / "recordings/132/coordinates.txt"), 132)
    reach = np.rint(windows.future_t_s[:, -1] * 1e6).astype(np.int64)
    by_gap = track_segments(windows.recording, windows.track, windows.anchor_t_us, windows.frame.max_step_us)
    by_reach = track_segments(windows.recording, windows.track, windows.anchor_t_us, reach)

    def same_partition(a, b):
        return len(np.unique(a)) == len(np.unique(b)) == len(np.unique(np.stack([a, b]), axis=1).T)

    assert len(np.unique(by_gap)) >= 15 and same_partition(by_gap, by_reach)
    every_4th = np.arange(0, len(windows), 4)
    part = windows.take(every_4th)
    assert same_partition(track_segments(part.recording, part.track, part.anchor_t_us, reach[every_4th]),
                          by_gap[every_4th])
    # the gap rule on the anchors alone would cut the part at every window: 4 periods > 1.5
    assert len(np.unique(track_segments(part.recording, part.track, part.anchor_t_us, part.frame.max_step_us))) \
        == len(part)
    truth = torch.from_numpy(part.future_boxes)  # a "row" that is never behind the filter
    _, use = gated_forecasts(truth, part, FRED_PAPER_CV)
    cv = kalman_forecast(*(torch.from_numpy(getattr(part, n)) for n in ("history_boxes", "history_t_s", "future_t_s")),
                         FRED_PAPER_CV)
    gain = -window_ade_center_px(cv.double(), truth.double(), (1280, 720)).numpy()  # the row's error is 0
    resolved = part.anchor_t_us + reach[every_4th]
    assert use.tolist() == outcome_gate(gain, by_gap[every_4th], part.anchor_t_us, resolved).tolist()
    assert use.mean() > 0.5  # each segment's windows after its first forecast has resolved


def test_equals_the_reference_in_any_order():
    rng = np.random.default_rng(3)
    n = 600
    recording, track = rng.integers(0, 3, n), rng.integers(0, 4, n)
    anchor = rng.integers(0, 5_000_000, n)
    resolved = anchor + rng.integers(0, 800_000, n)
    gain = rng.normal(-0.2, 1.0, n)
    order = rng.permutation(n)
    segment = recording * 10 + track
    got = outcome_gate(gain[order], segment[order], anchor[order], resolved[order])
    np.testing.assert_array_equal(got, reference_gate(gain, segment, anchor, resolved)[order])
    assert 0.1 < got.mean() < 0.9  # both decisions occur: the comparison tests something


def test_bad_arrays_are_errors():
    with pytest.raises(DronecastError, match="one value per window"):
        outcome_gate(np.zeros(3), np.zeros(2), np.zeros(3), np.zeros(3))
    with pytest.raises(DronecastError, match="resolves before its anchor"):
        outcome_gate(np.zeros(1), np.zeros(1), np.array([10]), np.array([5]))
    assert outcome_gate(np.zeros(0), *(np.zeros(0, int),) * 3).shape == (0,)


def test_window_centre_error_by_hand():
    true = torch.zeros(1, 2, 4)
    boxes = torch.tensor([[[3 / 640, 4 / 512, 0, 0], [0, 0, 0.5, 0.5]]])  # 5 px off, then on the centre
    np.testing.assert_allclose(window_ade_center_px(boxes.double(), true.double(), (640, 512)), [2.5])


def test_online_score_equals_the_batch_gate_on_real_labels(sample):
    """Stream FRED recording 132's labels (a new score at each of its segments: gaps and repeated times
    cut it into 15 that hold windows); at each window's anchor, decide, then record two forecasts (a "row" and a
    "filter", each the true future off by a per-window offset); the decisions equal outcome_gate's on
    the windows' own errors and segments."""
    ann = read_coordinates(sample / "recordings/132/coordinates.txt")
    windows, _ = annotation_windows(ann, 132)
    windows = windows.horizon(24)
    rng = np.random.default_rng(0)
    n, scale = len(windows), np.array([1280.0, 720.0])
    true_px = windows.future_boxes[..., :2] * scale  # [N,T,2]
    # the "row" ahead over the first 40 % of windows, then far behind: the summed score flips
    row_off = rng.normal(0, 1, (n, 1, 2)) * np.where(np.arange(n) < 0.4 * n, 0.5, 8.0)[:, None, None]
    cv_off = rng.normal(0, 2.5, (n, 1, 2))
    row_px, cv_px = true_px + row_off, true_px + cv_off
    gain = (np.linalg.norm(row_off, axis=-1) - np.linalg.norm(cv_off, axis=-1)).ravel()
    resolved = windows.anchor_t_us + np.rint(windows.future_t_s[:, -1] * 1e6).astype(np.int64)
    segment = track_segments(windows.recording, windows.track, windows.anchor_t_us, FRED_FRAME.max_step_us)
    expected = outcome_gate(gain, segment, windows.anchor_t_us, resolved)
    assert 0.05 < expected.mean() < 0.95

    anchors = {(int(tr), int(t)): i for i, (tr, t) in enumerate(zip(windows.track, windows.anchor_t_us, strict=True))}
    tracks: dict[int, TrackOutcomes] = {}
    last_us: dict[int, int] = {}
    got = np.zeros(n, bool)
    for k in np.argsort(ann.t_us, kind="stable"):
        t_us, track = int(ann.t_us[k]), int(ann.track_id[k])
        step_us = t_us - last_us.get(track, -(10**12))
        last_us[track] = t_us
        if not 0 < step_us <= 1.5e6 / 30:  # FRED's segment rule: a new segment, a new score
            tracks[track] = TrackOutcomes(1 / 30)
        outcomes = tracks[track]
        x1, y1, x2, y2 = ann.boxes_px[k]
        outcomes.observe(t_us / 1e6, (x1 + x2) / 2, (y1 + y2) / 2)
        i = anchors.get((track, t_us))
        if i is not None:
            got[i] = outcomes.use_row
            outcomes.expect(t_us / 1e6 + windows.future_t_s[i], row_px[i], cv_px[i])
    np.testing.assert_array_equal(got, expected)


def _scored_track(horizon: int, anchors: int, labels: int) -> TrackOutcomes:
    """A track with a forecast of ``horizon`` label times at each of its first ``anchors`` labels, the row
    3 px right of each label and the filter 4 px above it (so each scored forecast gains −1 px), and
    ``labels`` labels 40 ms apart along x."""
    period = 0.04
    outcomes = TrackOutcomes(period)
    for k in range(1, labels + 1):
        outcomes.observe(k * period, 10.0 * k, 0.0)
        if k <= anchors:
            steps = np.arange(k + 1, k + 1 + horizon)
            outcomes.expect(steps * period, np.stack([10.0 * steps + 3, np.zeros(horizon)], 1),
                            np.stack([10.0 * steps, np.full(horizon, -4.0)], 1))
    return outcomes


def test_the_gates_label_buffer_grows_and_compacts_as_the_labels_stream():
    """Forecasts of 100 times (more labels waiting than half the first buffer: it grows) and many of 10
    times over 300 labels (few waiting when it fills: it compacts): every forecast whose labels all came
    is scored, its gain by hand."""
    long = _scored_track(horizon=100, anchors=3, labels=110)
    assert long.counted == 3 and long.gain_px == pytest.approx(-3.0)
    assert len(long._labels) > 64  # white box: the buffer did grow
    short = _scored_track(horizon=10, anchors=280, labels=300)
    assert short.counted == 280 and short.gain_px == pytest.approx(-280.0) and short.use_row


def test_a_nan_forecast_counts_and_keeps_the_filter():
    """A row forecast of NaN is scored (NaN gain), as the batch gate scores it: the filter from then on."""
    outcomes = TrackOutcomes(0.04)
    outcomes.observe(0.04, 0.0, 0.0)
    t = np.array([0.08, 0.12])
    outcomes.expect(t, np.full((2, 2), np.nan), np.zeros((2, 2)))
    outcomes.observe(0.08, 0.0, 0.0)
    outcomes.observe(0.12, 0.0, 0.0)
    assert outcomes.counted == 1 and not outcomes.use_row
