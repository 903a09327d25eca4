"""The streaming forecaster: online = offline on real FRED annotations and trained runs, track rules."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

import dronecast.deploy.online
from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.deploy.online import Forecaster, StreamConfig
from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.windows import annotation_windows
from helpers import synthetic_fred, train_run, window_tensors

SCALE = np.array([1280, 720, 1280, 720], dtype=np.float64)


def test_docstring_example():
    assert doctest.testmod(dronecast.deploy.online).failed == 0

UNGATED = StreamConfig(outcome_gate=False)  # the row's own forecasts, to compare with offline ones


def _stream(f, ann, windows, horizons_of, events=None, frames=None):
    """Feed every box in time order (with ``events`` or ``frames`` (label times, paths), every event or
    frame up to each box's time first); right after each window's anchor box, forecast its future
    times. Returns {window index: Prediction}."""
    anchors = {(int(tr), int(t)): i for i, (tr, t) in enumerate(zip(windows.track, windows.anchor_t_us, strict=True))}
    out, fed_us, next_frame = {}, 0, 0
    for k in np.argsort(ann.t_us, kind="stable"):
        t_us, track = int(ann.t_us[k]), int(ann.track_id[k])
        if events is not None and t_us + 1 > fed_us:
            ev = events.window(fed_us, t_us + 1)
            f.add_events(ev)
            fed_us = t_us + 1
        while frames is not None and next_frame < len(frames[0]) and frames[0][next_frame] <= t_us:
            f.add_frame(int(frames[0][next_frame]), frames[1][next_frame])
            next_frame += 1
        f.update(track, t_us / 1e6, ann.boxes_px[k])
        i = anchors.get((track, t_us))
        if i is not None:
            out[i] = f.predict(track, horizons_of(i))
    return out


def _xyxy(boxes):
    c = boxes * SCALE
    return np.concatenate([c[..., :2] - c[..., 2:] / 2, c[..., :2] + c[..., 2:] / 2], -1)


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
@pytest.mark.parametrize("rec", [0, 132])
def test_online_equals_offline_filters_on_real_annotations(sample, rec, params):
    ann = read_coordinates(sample / f"recordings/{rec}/coordinates.txt")
    windows, _ = annotation_windows(ann, rec)
    got = _stream(Forecaster(params.model, params), ann, windows, lambda i: windows.future_t_s[i])
    assert len(got) == len(windows)  # every offline window is forecast online, at its anchor
    hb, ht, ft = window_tensors(windows, future_boxes=False)
    ref, ref_std = _xyxy(kalman_forecast(hb, ht, ft, params).numpy()), kalman_forecast_std(ht, ft, params).numpy()
    order = sorted(got)
    np.testing.assert_allclose(np.stack([got[i].boxes_xyxy_px for i in order]), ref[order], atol=1e-6)
    corner_x = np.sqrt(ref_std[..., 0] ** 2 + ref_std[..., 2] ** 2 / 4) * 1280
    np.testing.assert_allclose(np.stack([got[i].std_px[:, 0] for i in order]), corner_x[order], rtol=1e-9)
    np.testing.assert_allclose(np.stack([got[i].t_s for i in order]),
                               windows.anchor_t_us[order, None] / 1e6 + windows.future_t_s[order], atol=1e-9)


def test_track_rules():
    f = Forecaster("cv", config=StreamConfig(drop_after_s=0.5))
    box = (600, 350, 640, 380)
    for k in range(5):
        assert f.update("a", k / 30, box)
    assert f.tracks["a"].count == 5 and f.stats["segments"] == 1
    assert not f.update("a", 1 / 30, box) and f.stats["late"] == 1  # older than the last: dropped, counted
    assert f.update("a", 4 / 30, box) and f.tracks["a"].count == 1  # same time as the last: a new segment
    assert f.update("a", 4 / 30 + 0.2, box) and f.tracks["a"].count == 1  # a gap > 1.5 label periods: new segment
    coast = f.predict("a", [0.1], now_s=4 / 30 + 0.3)  # coasting: from the last box, to now + 0.1 s
    assert coast.t_s[0] == pytest.approx(4 / 30 + 0.4)
    f.update("b", 1.0, box)  # the stream clock moves on: "a" has been silent for > 0.5 s
    assert set(f.tracks) == {"b"} and f.stats["dropped"] == 1
    with pytest.raises(DronecastError, match="no track 'a'"):
        f.predict("a", [0.1])
    with pytest.raises(DronecastError, match="4 finite numbers"):
        f.update("b", 1.1, (1, 2, 3))
    lf = Forecaster("last_four")
    lf.update("c", 0.0, box)
    np.testing.assert_allclose(lf.predict("c", [0.1]).boxes_xyxy_px[0], box)  # a lone box is held
    lf.update("c", 1 / 30, (603, 350, 643, 380))
    assert lf.predict("c", [0.1]).boxes_xyxy_px[0, 0] == pytest.approx(612)  # a line through the two boxes
    assert lf.predict("c", [0.1]).std_px is None  # no calibration: last-four has no spread


def test_predict_all_batches_every_live_track():
    f = Forecaster("cv")
    rng = np.random.default_rng(0)
    for k in range(13):
        for track in range(20):
            x = 100 + 40 * track + 2 * k
            f.update(track, k / 30 + 0.001 * track, (x, 300, x + 30, 320) + rng.normal(0, 0.5, 4))
    both = f.predict_all([0.2, 0.4])
    assert set(both) == set(range(20))
    for track in (0, 7, 19):
        one = f.predict(track, [0.2, 0.4])
        np.testing.assert_allclose(both[track].boxes_xyxy_px, one.boxes_xyxy_px, rtol=1e-12)


@pytest.fixture(scope="module")
def event_root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth"), workers=2, recordings=4, duration_s=6.0, seed=5)


def _test_stream(root, forecaster, windows, horizon_steps, with_events=False, with_frames=False):
    """Stream each test recording (boxes, and its events or event frames) through a new forecaster."""
    from dronecast.datasets.fred.events import RecordingEvents
    from dronecast.datasets.fred.frames import frames_on_label_clock
    from dronecast.datasets.fred.layout import find_recordings

    folders = find_recordings(root)
    got = {}
    grid = np.arange(1, horizon_steps + 1) / 30
    for rec in np.unique(windows.recording):
        ann = read_coordinates(folders[int(rec)] / "coordinates.txt")
        mine = np.flatnonzero(windows.recording == rec)
        events = RecordingEvents(folders[int(rec)]) if with_events else None
        frames = frames_on_label_clock(folders[int(rec)], ann.t_us)[:2] if with_frames else None
        for i, p in _stream(forecaster(), ann, windows.take(mine), lambda _: grid, events, frames).items():
            got[int(mine[i])] = p
    return got


@pytest.fixture(scope="module")
def mlp_run(event_root, tmp_path_factory):
    return train_run(event_root, tmp_path_factory.mktemp("run") / "run", "mlp")


def test_online_equals_offline_for_a_trained_run(event_root, mlp_run):
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import predict_distribution

    run = mlp_run
    test = load_split(ResidualConfig.from_name("mlp"), "test", 12, data=event_root)
    mean, std = predict_distribution(run, test)
    got = _test_stream(event_root, lambda: Forecaster.from_run(run, UNGATED), test.windows, 12)
    # the row, or (where a test window's inputs leave its training range) the CV forecast it gives offline too
    methods = [p.method for p in got.values()]
    assert len(got) == len(test) and set(methods) <= {"mlp", "cv (mlp: inputs outside its training range)"}
    assert methods.count("mlp") > 0.9 * len(methods)
    order = sorted(got)
    np.testing.assert_allclose(np.stack([got[i].boxes_xyxy_px for i in order]), _xyxy(mean.double().numpy()),
                               atol=1e-3)  # px; float32 model, batches of different sizes
    corner = torch.sqrt(std[..., 0].double() ** 2 + std[..., 2].double() ** 2 / 4).numpy() * 1280
    np.testing.assert_allclose(np.stack([got[i].std_px[:, 0] for i in order]), corner, rtol=1e-4)


def test_online_outcome_gate_equals_the_offline_one(event_root, mlp_run):
    """By default a row is behind the outcome gate: streamed box by box and asked after every box of a
    full history (not only at the test windows' anchors), each test window's forecast is the row's
    where the batch gate of ``dronecast evaluate`` uses it and the CV filter's elsewhere, and says which."""
    from dronecast.datasets.fred.layout import find_recordings
    from dronecast.deploy.online import NOT_AHEAD
    from dronecast.residual.data import load_split
    from dronecast.residual.gate import gated_forecasts
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import TrainedRow, predict_distribution

    run = mlp_run
    test = load_split(ResidualConfig.from_name("mlp"), "test", 12, data=event_root)
    mean, _ = predict_distribution(run, test)
    row = TrainedRow.load(run)
    w = test.windows
    outside = row.model.outside_training_range(torch.from_numpy(w.history_boxes).float(),
                                               torch.from_numpy(w.history_t_s).float()).numpy()
    boxes, use = gated_forecasts(mean.double(), w, row.kalman, outside)
    assert 0 < use.mean() < 1  # both decisions occur
    folders = find_recordings(event_root)
    got = {}
    for rec in np.unique(w.recording):
        ann = read_coordinates(folders[int(rec)] / "coordinates.txt")
        anchors = {(int(tr), int(t)): i for i, (tr, t, r) in enumerate(zip(w.track, w.anchor_t_us, w.recording,
                                                                           strict=True)) if r == rec}
        f = Forecaster.from_run(run)
        for k in np.argsort(ann.t_us, kind="stable"):
            t_us, track = int(ann.t_us[k]), int(ann.track_id[k])
            f.update(track, t_us / 1e6, ann.boxes_px[k])
            if f.tracks[track].count == f.config.history_boxes:  # every full-history box is asked
                p = f.predict(track, np.arange(1, 13) / 30)
                if (track, t_us) in anchors:
                    got[anchors[(track, t_us)]] = p
    assert sorted(got) == list(range(len(w)))
    methods = np.array([got[i].method for i in range(len(w))])
    gated, guarded = f"cv (mlp: {NOT_AHEAD})", "cv (mlp: inputs outside its training range)"
    assert set(methods) <= {"mlp", gated, guarded}
    # where the range guard abstains the row's forecast is the filter's either way; elsewhere the gate decides
    said = methods != guarded
    np.testing.assert_array_equal((methods == "mlp")[said], use[said])
    assert (methods == gated).sum() > 0
    np.testing.assert_allclose(np.stack([got[i].boxes_xyxy_px for i in range(len(w))]), _xyxy(boxes.numpy()),
                               atol=1e-3)


@pytest.mark.parametrize("image", ["cstr", "ef"])
def test_online_cutouts_equal_the_prepared_ones(event_root, tmp_path, image):
    """A CNN row whose head reads the image (random weights): online from the event stream (CSTR) or
    the event frames (EF) equals offline from ``dronecast prepare``'s stored cutouts."""
    from dronecast.cli import main
    from dronecast.metrics.uncertainty import Calibration
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig, ResidualForecaster
    from dronecast.residual.run import TrainedRow
    from dronecast.residual.scale import ScaleHead

    prepared = tmp_path / "prepared"
    assert main(["prepare", "--data", str(event_root), "--split", "test", "--out", str(prepared / "test"),
                 "--inputs", image, "--workers", "1"]) == 0
    config = ResidualConfig.from_name(f"cnn-{image}")
    torch.manual_seed(0)
    model = ResidualForecaster(config, FRED_PAPER_CV)
    torch.nn.init.normal_(model.head[-1].weight, std=0.5)  # the image now moves the forecast
    model.eval()
    row = TrainedRow(model, ScaleHead(12), Calibration(np.ones((12, 4)), np.full((12, 4), np.nan), 1),
                     FRED_PAPER_CV, 12)
    test = load_split(config, "test", 12, prepared=prepared)
    b = test.batch(np.arange(len(test)))
    mean, _ = row.forecast(b["history_boxes"], b["history_t_s"], b["future_t_s"], b["image"])
    blank, _ = row.forecast(b["history_boxes"], b["history_t_s"], b["future_t_s"], torch.zeros_like(b["image"]))
    assert float((mean - blank).abs().max()) * 1280 > 1.0  # the cutouts matter by more than a pixel
    got = _test_stream(event_root, lambda: Forecaster.from_row(row, UNGATED), test.windows, 12, with_events=image == "cstr",
                       with_frames=image == "ef")
    order = sorted(got)
    assert order == list(range(len(test)))
    np.testing.assert_allclose(np.stack([got[i].boxes_xyxy_px for i in order]), _xyxy(mean.double().numpy()),
                               atol=1e-3)


def test_a_drone_leaving_the_frame_is_forecast_stopped_on_its_edge_except_by_last_four():
    """A 40×30 box moving right at 10 px a label (300 px/s at 30 Hz), its centre at 1240 px at the anchor:
    CV stops the centre on the 1280 px edge; last-four's line runs on to 1240 + 300·t px."""
    boxes = {}
    for method in ("cv", "last_four"):
        f = Forecaster(method, frame_size_px=(1280, 720))
        for k in range(13):
            f.update("d", k / 30, (1100 + 10 * k, 350, 1140 + 10 * k, 380))
        boxes[method] = f.predict("d", [0.4, 0.8]).boxes_xyxy_px
    np.testing.assert_allclose((boxes["cv"][:, 0] + boxes["cv"][:, 2]) / 2, [1280, 1280], atol=1e-6)
    np.testing.assert_allclose((boxes["last_four"][:, 0] + boxes["last_four"][:, 2]) / 2, [1360, 1480], atol=1e-6)
    np.testing.assert_allclose(boxes["last_four"][:, 1::2], [[350, 380]] * 2, atol=1e-6)
