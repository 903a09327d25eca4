from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.errors import DronecastError
from dronecast.windows import SplitConfig, annotation_windows, cap_windows, split_windows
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
    splits = root / "dataset_splits" / "canonical"
    splits.mkdir(parents=True)
    (splits / "train_split.txt").write_text("".join(f"{r}/\n" for r in range(recordings)))
    (splits / "test_split.txt").write_text(f"{recordings}/\n")  # not read: the tests use the train list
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
