from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.errors import DronecastError
from dronecast.windows import SplitConfig, annotation_windows, cap_windows, split_windows
from helpers import write_split_lists
from reference import reference_windows


@pytest.mark.parametrize("rec", [0, 132])
def test_windows_match_reference_walk(sample, rec):
    path = sample / f"recordings/{rec}/coordinates.txt"
    win, short = annotation_windows(read_coordinates(path), rec)
    ref = reference_windows(path)
    assert len(win) == len(ref) and not short
    assert len(win) == (1078 if rec == 0 else 994)
    hb, ht, fb, ft = (np.array([r[i] for r in ref]) for i in range(4))
    np.testing.assert_allclose(win.history_boxes, hb, rtol=0, atol=1e-15)
    np.testing.assert_allclose(win.future_boxes, fb, rtol=0, atol=1e-15)
    np.testing.assert_allclose(win.history_t_s, ht, rtol=0, atol=1e-9)
    np.testing.assert_allclose(win.future_t_s, ft, rtol=0, atol=1e-9)
    assert (win.recording == rec).all()
    # anchors are label times of the file, history ends at 0
    assert (win.history_t_s[:, -1] == 0).all()
    assert np.isin(win.anchor_t_us, read_coordinates(path).t_us).all()


def test_horizon_uses_the_same_windows(sample):
    win, _ = annotation_windows(read_coordinates(sample / "recordings/0/coordinates.txt"), 0)
    short = win.horizon(12)
    assert len(short) == len(win)
    assert np.array_equal(short.future_boxes, win.future_boxes[:, :12])


def test_track_too_short(tmp_path):
    path = tmp_path / "coordinates.txt"
    path.write_text("".join(f"{k * 0.033333:.6f}: 10, 10, 20, 20\n" for k in range(40) if k != 20))
    with pytest.raises(DronecastError, match=r"coordinates.txt:1: track 0 \(lines 1-39\) is too short"):
        annotation_windows(read_coordinates(path), 5)
    win, short = annotation_windows(read_coordinates(path), 5, skip_short_tracks=True)
    assert len(win) == 0 and len(short) == 1


def test_cap_is_seeded_and_keeps_order(sample):
    win, _ = annotation_windows(read_coordinates(sample / "recordings/132/coordinates.txt"), 132)
    a = cap_windows(win, 100, seed=1)
    assert len(a) == 100 and np.all(np.diff(a.anchor_t_us) > 0)
    assert np.array_equal(a.anchor_t_us, cap_windows(win, 100, seed=1).anchor_t_us)
    assert not np.array_equal(a.anchor_t_us, cap_windows(win, 100, seed=2).anchor_t_us)


def test_split_windows_on_a_fred_root(real_root):
    test, _ = split_windows(real_root, "test")
    assert len(test) == 994 and set(test.recording.tolist()) == {132}
    train_all, _ = split_windows(real_root, "train-all")
    assert set(train_all.recording.tolist()) == {0}
    capped, _ = split_windows(real_root, "train", SplitConfig(holdout_fraction=0.0, train_cap=500))
    assert len(capped) == 500


def _long_annotations(root, recordings=2, labels=20_000):
    """A FRED root of long two-drone recordings, FRED's 5-column lines, a lost label every 500."""
    for rec in range(recordings):
        k = np.arange(labels)
        lines = [f"{i * 0.033333:.6f}: {300 + 200 * np.sin(i / 300 + d):.4f}, {200 + d * 90 + i % 50:.4f}, "
                 f"{340 + 200 * np.sin(i / 300 + d):.4f}, {230 + d * 90 + i % 50:.4f}, {d + 1}.0\n"
                 for i in k for d in (0, 1) if (i + 250 * d) % 500]
        (root / str(rec)).mkdir(parents=True)
        (root / str(rec) / "coordinates.txt").write_text("".join(lines))
    write_split_lists(root, range(recordings), [recordings])  # the test list is not read: the tests use the train list
    return root


def test_capped_split_builds_only_the_drawn_windows(tmp_path):
    """The capped part is the same seeded draw over every window, bit for bit, and its memory stays
    within 8× the annotation files: it used to build every window (1.5 kB each) before drawing."""
    import tracemalloc

    from dronecast.datasets.fred.layout import find_recordings
    from dronecast.windows import recording_windows

    root = _long_annotations(tmp_path / "fred")
    config = SplitConfig(holdout_fraction=0.0, train_cap=1000, seed=4)
    tracemalloc.start()
    capped, _ = split_windows(root, "train", config)
    peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    every, _ = recording_windows(find_recordings(root))
    drawn = cap_windows(every, 1000, seed=4)
    assert len(capped) == 1000 and len(every) > 70_000
    for name, values in capped.arrays().items():
        assert values.tobytes() == drawn.arrays()[name].tobytes(), name
    file_bytes = sum((root / str(r) / "coordinates.txt").stat().st_size for r in (0, 1))
    assert peak_bytes < 8 * file_bytes, peak_bytes / file_bytes


def _dense_reference(ann, recording, history=13, future=24):
    """Windows the plain way: every window's boxes and times stacked one by one from the parsed
    boxes, segment after segment (the arithmetic of the dense arrays built before the pool)."""
    from dronecast.datasets.fred.annotations import segment_tracks
    from dronecast.datasets.root import FRED_FRAME

    seg = segment_tracks(ann, FRED_FRAME.max_step_us)
    boxes, t_us = ann.normalized_boxes()[seg.order], ann.t_us[seg.order]
    out = {k: [] for k in ("history_boxes", "history_t_s", "future_boxes", "future_t_s", "recording", "track",
                           "anchor_t_us")}
    for first, length, track in zip(seg.start, seg.length, seg.track, strict=True):
        for k in range(length - history - future + 1):
            h = np.arange(first + k, first + k + history)
            f = np.arange(first + k + history, first + k + history + future)
            anchor = t_us[h[-1]]
            for name, value in (("history_boxes", boxes[h]), ("history_t_s", (t_us[h] - anchor) / 1e6),
                                ("future_boxes", boxes[f]), ("future_t_s", (t_us[f] - anchor) / 1e6),
                                ("recording", recording), ("track", track), ("anchor_t_us", anchor)):
                out[name].append(value)
    shapes = {"history_boxes": (0, history, 4), "history_t_s": (0, history), "future_boxes": (0, future, 4),
              "future_t_s": (0, future)}
    return {k: np.array(v, dtype=np.float64 if k in shapes else np.int64) if v else np.zeros(shapes.get(k, 0))
            for k, v in out.items()}


def _assert_same(windows, reference, what=""):
    assert len(windows) == len(reference["recording"]), what
    for name, want in reference.items():
        got = getattr(windows, name)
        assert got.dtype == want.dtype and got.shape == want.shape, (what, name)
        assert got.tobytes() == want.tobytes(), (what, name)  # bit for bit


def _synthetic_annotations(path):
    """Three interleaved tracks: gaps of 2 and 3 label periods, a repeated time, a track too short
    for any window, boxes past the frame's edge."""
    lines = []
    for k in range(400):
        t = f"{k * 0.033333:.6f}"
        if k % 97 not in (0, 1):  # gaps of two labels: a new segment each time
            lines.append(f"{t}: {100 + k * 0.7:.3f}, {50 + (k % 13)}, {140 + k * 0.7:.3f}, {80 + (k % 13)}, 1.0\n")
        if 30 <= k < 300 and k != 150:
            lines.append(f"{t}: {-5 + k % 40}, 600.5, {30 + k % 40}, 725.25, 2.0\n")
        if k == 200:  # the same time twice cuts track 2
            lines.append(f"{t}: 0, 600, 30, 720, 2.0\n")
        if 10 <= k < 40:
            lines.append(f"{t}: 900, 300, 950, 340, 3.0\n")
    path.write_text("".join(lines))
    return path


@pytest.mark.parametrize("case", ["0", "132", "synthetic"])
def test_pooled_windows_equal_a_dense_reference(sample, tmp_path, case):
    """Windows built from the pool equal the dense construction bit for bit: whole, taken (indices,
    mask, slice), cut to a horizon, read in chunks as the scoring protocol reads them, and joined."""
    from dronecast.windows import Windows, recording_windows

    if case == "synthetic":
        path = _synthetic_annotations(tmp_path / "coordinates.txt")
        rec = 7
    else:
        path, rec = sample / f"recordings/{case}/coordinates.txt", int(case)
    ann = read_coordinates(path)
    ref = _dense_reference(ann, rec)
    win, short = annotation_windows(ann, rec, skip_short_tracks=True)
    assert len(short) == (case == "synthetic") and len(win) > 300
    assert win.materialized == () and (win.history_steps, win.future_steps) == (13, 24)
    pick = np.random.default_rng(0).permutation(len(win))[:200]
    mask = np.arange(len(win)) % 3 == 1
    for name, got, want in [
        ("take", win.take(pick), {k: v[pick] for k, v in ref.items()}),
        ("mask", win.take(mask), {k: v[mask] for k, v in ref.items()}),
        ("horizon", win.take(pick).horizon(12),
         {k: v[pick][:, :12] if k.startswith("future") else v[pick] for k, v in ref.items()}),
    ]:
        _assert_same(got, want, name)
    for start in range(0, len(win), 128):  # chunks, as evaluation.protocol reads 32k windows at a time
        part = win.take(slice(start, start + 128)).horizon(12)
        _assert_same(part, {k: v[start : start + 128, :12] if k.startswith("future") else v[start : start + 128]
                            for k, v in ref.items()}, f"chunk {start}")
    assert win.materialized == ()  # reading chunks built only the chunks' arrays
    dense = Windows(**ref)
    joined = {k: np.concatenate([v[pick], v, v[:5]]) for k, v in ref.items()}
    _assert_same(Windows.concat([win.take(pick), win, win.take(slice(0, 5))]), joined, "concat pooled")
    _assert_same(Windows.concat([win.take(pick), dense, win.take(slice(0, 5))]), joined, "concat mixed")
    _assert_same(win, ref, "whole")
    assert win.materialized == ("history_boxes", "history_t_s", "future_boxes", "future_t_s")
    if case != "synthetic":  # as a one-recording root's build
        folder = tmp_path / "root" / str(rec)
        folder.mkdir(parents=True)
        (folder / "coordinates.txt").write_bytes(path.read_bytes())
        _assert_same(recording_windows({rec: folder})[0], ref, "recording_windows")


def test_pooled_windows_keep_what_is_written(sample):
    """A dense array, once read, is the windows' own: writes into it (or one set in its place) stay,
    and what is taken from the windows afterwards carries them."""
    win, _ = annotation_windows(read_coordinates(sample / "recordings/0/coordinates.txt"), 0)
    assert win.future_boxes is win.future_boxes
    win.future_boxes[:, 0] = np.nan
    win.history_t_s = np.zeros_like(win.history_t_s)
    part = win.take(np.arange(3, 50)).horizon(5)
    assert np.isnan(part.future_boxes[:, 0]).all() and not np.isnan(part.future_boxes[:, 1:]).any()
    assert (part.history_t_s == 0).all() and part.future_t_s.shape == (47, 5)
    with pytest.raises(DronecastError, match="outside 1..24"):
        win.horizon(25)
    assert "1078 windows, 13 history + 24 future boxes" in repr(win)


def test_uncapped_build_within_8x_the_annotations(tmp_path):
    """The whole train list's windows, built and then read in chunks (as they are scored), stay
    within 8× the annotation files in memory; all of them dense in float64 would be about 26×. A
    chunk takes 1.5 kB a window whatever the files' size: 4k windows here (the protocol's 32k windows,
    48 MB, on files of 4.5 MB rather than 100)."""
    import tracemalloc

    root = _long_annotations(tmp_path / "fred")
    file_bytes = sum((root / str(r) / "coordinates.txt").stat().st_size for r in (0, 1))
    tracemalloc.start()
    every, _ = split_windows(root, "train-all")
    built_bytes = tracemalloc.get_traced_memory()[1]
    for start in range(0, len(every), 4096):
        part = every.take(slice(start, start + 4096)).horizon(24)
        assert part.future_boxes.shape[1:] == (24, 4) and part.history_boxes.shape[1:] == (13, 4)
        del part
    read_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(every) > 70_000 and every.materialized == ()
    assert built_bytes < 8 * file_bytes, built_bytes / file_bytes
    assert read_bytes < 8 * file_bytes, read_bytes / file_bytes


def _around_by_walking(t_us, track_id, track, at_us, before, after, max_step_us):
    """Rows of ``track`` around ``at_us`` found by walking the track's boxes one by one: its boxes in
    time order (ties in file order), the last at or before ``at_us``, then back and forth while each
    step stays in (0, max_step_us]."""
    rows = sorted(np.flatnonzero(track_id == track).tolist(), key=lambda r: (t_us[r], r))
    at = [k for k, r in enumerate(rows) if t_us[r] <= at_us]
    if not at:
        return [], []
    i = at[-1]
    def joined(a: int, b: int) -> bool:
        return 0 < t_us[rows[b]] - t_us[rows[a]] <= max_step_us

    first = last = i
    while i - first + 1 < before and first > 0 and joined(first - 1, first):
        first -= 1
    while last - i < after and last + 1 < len(rows) and joined(last, last + 1):
        last += 1
    past, future = range(first, i + 1), range(i + 1, last + 1)
    return [rows[k] for k in past], [rows[k] for k in future]


@pytest.mark.parametrize("rec", [0, 132])
def test_track_segments_around_walks_each_segment(sample, rec):
    """The windows ``show`` draws (shorter near a segment's ends) against a walk of the real file, at
    label times, between them, before a track's first box and past its last; the full ones are the
    batch windows."""
    from dronecast.datasets.root import FRED_FRAME
    from dronecast.windows import TrackSegments

    ann = read_coordinates(sample / f"recordings/{rec}/coordinates.txt")
    segments = TrackSegments.of(ann, FRED_FRAME)
    rng = np.random.default_rng(rec)
    times = np.concatenate([rng.choice(ann.t_us, 60), rng.integers(ann.t_us.min() - 10**6, ann.t_us.max() + 10**6, 30)])
    for track in np.unique(ann.track_id):
        for at_us in times.tolist():
            past, future = segments.around(int(track), at_us, 13, 24)
            want = _around_by_walking(ann.t_us, ann.track_id, track, at_us, 13, 24, FRED_FRAME.max_step_us)
            assert (past.tolist(), future.tolist()) == want, (track, at_us)
    assert segments.track_rows(10**6) == slice(len(ann.t_us), len(ann.t_us))  # no such track: no rows
    win, _ = annotation_windows(ann, rec)
    boxes = ann.normalized_boxes()
    for k in rng.choice(len(win), 20).tolist():
        past, future = segments.around(int(win.track[k]), int(win.anchor_t_us[k]), 13, 24)
        assert np.array_equal(boxes[past], win.history_boxes[k]) and np.array_equal(boxes[future], win.future_boxes[k])
