from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dronecast.datasets.fred.frames import frame_at, frame_clock_offset, read_event_frame, write_event_frame
from dronecast.errors import DronecastError
from dronecast.inputs.cstr import CutoutConfig
from dronecast.inputs.event_frames import event_frame_cutouts


def test_real_frame(sample):
    masks = read_event_frame(sample / "event_frames" / "indoor_event_frame.png")
    assert masks.shape == (2, 720, 1280)
    assert masks[0].sum() == 9831 and masks[1].sum() == 8318  # counted independently from the PNG's colours
    assert not (masks[0] & masks[1]).any()


def test_written_frame_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    polarity = rng.integers(0, 3, (720, 1280)).astype(np.uint8)
    write_event_frame(tmp_path / "f.png", polarity)
    masks = read_event_frame(tmp_path / "f.png")
    assert np.array_equal(masks[0], polarity == 1) and np.array_equal(masks[1], polarity == 2)
    rgb = np.asarray(Image.open(tmp_path / "f.png").convert("RGB"))
    assert {tuple(c) for c in rgb.reshape(-1, 3)[:5000]} <= {(30, 37, 52), (64, 126, 200), (255, 255, 255)}


def test_bad_frames(tmp_path):
    Image.new("RGB", (640, 360), (30, 37, 52)).save(tmp_path / "small.png")
    with pytest.raises(DronecastError, match="small.png: event frame is 640x360, expected 1280x720"):
        read_event_frame(tmp_path / "small.png")
    img = np.zeros((720, 1280, 3), np.uint8)
    img[...] = (30, 37, 52)
    img[5, 7] = (1, 2, 3)
    Image.fromarray(img).save(tmp_path / "odd.png")
    with pytest.raises(DronecastError, match=r"pixel \(7, 5\) has a colour"):
        read_event_frame(tmp_path / "odd.png")
    (tmp_path / "junk.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(DronecastError, match="not a readable PNG"):
        read_event_frame(tmp_path / "junk.png")


def test_clock_offset_and_anchor_frame():
    labels = 13_533_198 + 33_333 * np.arange(100)
    frames = 33_333 * np.arange(100)  # names on a clock that starts at 0
    offset = frame_clock_offset(frames, labels)
    assert offset == 13_533_198
    assert frame_clock_offset(labels, labels) == 0
    # the frame named labels[4] may hold events up to labels[5]: it is the newest usable one at labels[5]
    idx = frame_at(frames + offset, np.array([labels[0] - 1, labels[1] - 1, labels[5], labels[5] + 10]))
    assert idx.tolist() == [-1, -1, 4, 4]


def test_event_frame_cutout_channels(tmp_path):
    polarity = np.zeros((720, 1280), np.uint8)
    polarity[100, 200] = 1  # negative
    polarity[100, 201] = 2  # positive, same reduced pixel (100 // 2, 200 // 2)
    write_event_frame(tmp_path / "f.png", polarity)
    # one frame named 1000 µs: usable once its 33,333 µs period has passed, whichever end the name is
    cut, found = event_frame_cutouts(np.array([1000]), [tmp_path / "f.png"], np.array([34_333, 34_332]),
                                     np.array([[200.0, 100.0], [0, 0]]), CutoutConfig())
    assert found.tolist() == [True, False]
    # reduced pixel (50, 100) sits at the cutout centre (32, 32): 1 of 4 pixels negative, 1 positive, 2 either
    assert cut[0, :, 32, 32].tolist() == [0.25, 0.5, 0.25]
    assert cut[0].sum() == pytest.approx(1.0) and not cut[1].any()


@pytest.mark.parametrize("convention", ["start", "end"])
def test_event_frame_input_never_holds_events_after_t0(tmp_path, convention):
    """Frames named at the start or at the end of their 33.333 ms: the frame an input uses must
    hold only events at or before the anchor, and be at most two periods old."""
    period, n = 33_333, 30
    names, paths = [], []
    for k in range(n):  # frame k accumulates events of [k·P, (k+1)·P): one pixel at x = 580 + 4k marks it
        polarity = np.zeros((720, 1280), np.uint8)
        polarity[360, 580 + 4 * k] = 2
        path = tmp_path / f"f{k}.png"
        write_event_frame(path, polarity)
        names.append(k * period if convention == "start" else (k + 1) * period)
        paths.append(path)
    anchors = np.random.default_rng(0).integers(0, (n + 1) * period, size=300)
    anchors = np.concatenate([anchors, period * np.arange(1, n + 1), period * np.arange(1, n + 1) - 1])
    cut, found = event_frame_cutouts(np.array(names), paths, anchors, np.tile([640.0, 360.0], (len(anchors), 1)),
                                     CutoutConfig(size=128, scale=1))  # the cutout spans x 576…703
    for t0, c, ok in zip(anchors, cut, found):
        if not ok:
            assert t0 < 2 * period  # only the first frames' anchors lack a frame
            continue
        (column,) = np.nonzero(c[2].any(0))[0]
        k = (column + 576 - 580) // 4
        end_of_frame = (k + 1) * period
        assert end_of_frame <= t0 < end_of_frame + 2 * period
