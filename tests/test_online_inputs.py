"""The streaming forecaster against bad inputs: each is an error for its own call and changes nothing
else (other tracks, stored events and frames, later calls); the segment rule follows each track's
own rate; many live tracks and their silence."""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pytest
import torch

from dronecast import forecast_boxes
from dronecast.datasets.fred.annotations import read_coordinates, segment_tracks
from dronecast.datasets.fred.events import Events
from dronecast.deploy.online import Forecaster, StreamConfig
from dronecast.errors import DronecastError
from dronecast.filters.params import FRED_PAPER_CV

HORIZONS_S = [0.2, 0.4]
STEP_S = 1 / 30
WIDTH_PX, HEIGHT_PX = 1280, 720


def _box(track: str, k: int) -> tuple[float, float, float, float]:
    """Track "a" drifts right, "b" drifts down: x1 y1 x2 y2 px at step k."""
    if track == "a":
        return 500 + 3 * k, 300, 540 + 3 * k, 324
    return 800, 200 + 2 * k, 830, 218 + 2 * k


@functools.cache  # the same steps feed every test; the forecaster copies what it keeps
def _events(k: int) -> tuple[np.ndarray, ...]:
    """Step k's events: 200 around each track's box, in time order over the step (µs)."""
    rng = np.random.default_rng(k)
    centres = np.array([[(x1 + x2) / 2, (y1 + y2) / 2] for x1, y1, x2, y2 in (_box("a", k), _box("b", k))])
    xy = np.rint(np.repeat(centres, 200, axis=0) + rng.normal(0, 12, (400, 2))).astype(np.int64)
    t_us = np.sort(rng.integers(round((k - 1) * STEP_S * 1e6) + 1, round(k * STEP_S * 1e6) + 1, 400))
    return (xy[:, 0].astype(np.uint16), xy[:, 1].astype(np.uint16), rng.integers(0, 2, 400).astype(np.uint8), t_us)


@functools.cache
def _frame(k: int) -> np.ndarray:
    """Step k's event frame: [2,H,W] masks, the pixels of that step's events set."""
    x, y, p, _ = _events(k)
    masks = np.zeros((2, HEIGHT_PX, WIDTH_PX), np.uint8)
    masks[p, y, x] = 1
    return masks


def _feed(f: Forecaster, steps: range, tracks: tuple[str, ...] = ("a", "b")) -> Forecaster:
    """Each step: its events, its frame, then a box of each track (b 10 ms after a)."""
    for k in steps:
        f.add_events(Events(*_events(k)))
        f.add_frame(round(k * STEP_S * 1e6), _frame(k))
        for i, track in enumerate(tracks):
            f.update(track, k * STEP_S + 0.01 * i, _box(track, k))
    return f


def _assert_same(f: Forecaster, ref: Forecaster) -> None:
    """The same clock, tracks, counts, stored events and frames, and forecasts."""
    assert f.now_s == ref.now_s and f.stats == ref.stats and list(f.tracks) == list(ref.tracks)
    for name in ("x", "y", "p", "t_us"):
        np.testing.assert_array_equal(getattr(f.events, name), getattr(ref.events, name))
    assert [t for t, _ in f.frames] == [t for t, _ in ref.frames]
    assert all(np.array_equal(got, want) for (_, got), (_, want) in zip(f.frames, ref.frames, strict=True))
    got, want = f.predict_all(HORIZONS_S), ref.predict_all(HORIZONS_S)
    for track in want:
        np.testing.assert_array_equal(got[track].boxes_xyxy_px, want[track].boxes_xyxy_px)
        np.testing.assert_array_equal(got[track].std_px, want[track].std_px)


NOW_S = 14 * STEP_S + 0.01  # the stream clock after _feed(range(15)): track b's last box
EVENT_NOW_US = round(14 * STEP_S * 1e6)


def _ev(x=(640,), y=(360,), p=(1,), t_us=(EVENT_NOW_US + 5,)):
    """One well-formed event after the stored ones, with one field replaced."""
    return tuple(np.asarray(v) for v in (x, y, p, t_us))


BAD_CALLS = {  # each reviewer's reproduction, and its neighbours
    "box 1e9 s ahead": lambda f: f.update("a", 1e9, _box("a", 15)),
    "box 1e9 s behind": lambda f: f.update("c", -1e9, _box("a", 15)),
    "box at NaN s": lambda f: f.update("a", math.nan, _box("a", 15)),
    "box at inf s": lambda f: f.update("a", math.inf, _box("a", 15)),
    "box with NaN": lambda f: f.update("a", NOW_S + 0.01, (math.nan, 300, 540, 324)),
    "box with inf": lambda f: f.update("a", NOW_S + 0.01, (500, 300, math.inf, 324)),
    "box with x2 < x1": lambda f: f.update("a", NOW_S + 0.01, (540, 300, 500, 324)),
    "box with y2 < y1": lambda f: f.update("a", NOW_S + 0.01, (500, 324, 540, 300)),
    "box off the frame": lambda f: f.update("a", NOW_S + 0.01, (1300, 300, 1340, 324)),
    "box of 3 numbers": lambda f: f.update("a", NOW_S + 0.01, (500, 300, 540)),
    "box of words": lambda f: f.update("a", NOW_S + 0.01, ("left", 300, 540, 324)),
    "unhashable track id": lambda f: f.update(["a"], NOW_S + 0.01, _box("a", 15)),
    "event at 1e15 µs": lambda f: f.add_events(Events(*_ev(t_us=(10**15,)))),
    "events of unequal lengths": lambda f: f.add_events(Events(*_ev(x=(640, 641)))),
    "event x 66146 (past uint16)": lambda f: f.add_events(Events(*_ev(x=(66146,)))),
    "event x -1": lambda f: f.add_events(Events(*_ev(x=(-1,)))),
    "event x = width": lambda f: f.add_events(Events(*_ev(x=(WIDTH_PX,)))),
    "event y = height": lambda f: f.add_events(Events(*_ev(y=(HEIGHT_PX,)))),
    "event x not an integer": lambda f: f.add_events(Events(*_ev(x=(640.5,)))),
    "event polarity 2": lambda f: f.add_events(Events(*_ev(p=(2,)))),
    "event times decreasing": lambda f: f.add_events(Events(*_ev((640, 640), (360, 360), (1, 1),
                                                          (EVENT_NOW_US + 9, EVENT_NOW_US + 8)))),
    "event before the stored ones": lambda f: f.add_events(Events(*_ev(t_us=(0,)))),
    "event time past int64": lambda f: f.add_events(Events(*_ev(t_us=np.array([2**63], np.uint64)))),
    "events as a 2-D array": lambda f: f.add_events(Events(*_ev(x=[[640]]))),
    "events as a tuple": lambda f: f.add_events(_ev()),
    "frame of [5, 5]": lambda f: f.add_frame(EVENT_NOW_US + 33_333, np.zeros((5, 5))),
    "frame of the wrong size": lambda f: f.add_frame(EVENT_NOW_US + 33_333, np.zeros((2, 360, 640))),
    "NaN frame": lambda f: f.add_frame(EVENT_NOW_US + 33_333, np.full((2, HEIGHT_PX, WIDTH_PX), np.nan)),
    "frame of values above 1": lambda f: f.add_frame(EVENT_NOW_US + 33_333, np.full((2, HEIGHT_PX, WIDTH_PX), 7)),
    "frame at a float time": lambda f: f.add_frame(EVENT_NOW_US + 33_333.5, _frame(15)),
    "frame not after the previous": lambda f: f.add_frame(EVENT_NOW_US, _frame(15)),
    "frame 1e9 s ahead": lambda f: f.add_frame(10**15, _frame(15)),
    "NaN horizon": lambda f: f.predict("a", [0.2, math.nan]),
    "inf horizon": lambda f: f.predict_all([math.inf]),
    "zero horizon": lambda f: f.predict("a", [0.0, 0.2]),
    "decreasing horizons": lambda f: f.predict("a", [0.4, 0.2]),
    "no horizons": lambda f: f.predict("a", []),
    "NaN now_s": lambda f: f.predict("a", HORIZONS_S, now_s=math.nan),
    "inf now_s": lambda f: f.predict_all(HORIZONS_S, now_s=math.inf),
}


@pytest.mark.parametrize("bad", BAD_CALLS.values(), ids=BAD_CALLS.keys())
def test_a_bad_input_is_an_error_for_its_call_only(bad):
    """(a) a DronecastError; (b) the forecaster equals one that never saw the input, now and after a
    second and a half more of stream in which track b falls silent and is dropped."""
    f, ref = _feed(Forecaster("cv"), range(15)), _feed(Forecaster("cv"), range(15))
    with pytest.raises(DronecastError):
        bad(f)
    _assert_same(f, ref)
    for forecaster in (f, ref):
        _feed(forecaster, range(15, 60), tracks=("a",))
    assert set(ref.tracks) == {"a"} and ref.stats["dropped"] == 1  # the later calls do happen
    _assert_same(f, ref)


def test_a_far_future_box_leaves_other_tracks_and_the_drop_rule_alone():
    """The reviewer's case in its own words: update("a", 1e9, box) no longer drops "b", makes a's next
    boxes late, or stops later drops."""
    f = _feed(Forecaster("cv"), range(15))
    with pytest.raises(DronecastError, match="from the stream clock"):
        f.update("a", 1e9, _box("a", 15))
    assert set(f.tracks) == {"a", "b"} and f.now_s == pytest.approx(NOW_S)
    assert f.update("a", 15 * STEP_S, _box("a", 15)) and f.stats["late"] == 0
    _feed(f, range(16, 60), tracks=("a",))
    assert set(f.tracks) == {"a"}  # b, silent since 14 / 30 s, is dropped


def _cnn_row(image: str):
    """A CNN row whose head reads the image (random weights, the last layer scaled up)."""
    from dronecast.metrics.uncertainty import Calibration
    from dronecast.residual.model import ResidualConfig, ResidualForecaster
    from dronecast.residual.run import TrainedRow
    from dronecast.residual.scale import ScaleHead

    torch.manual_seed(0)
    model = ResidualForecaster(ResidualConfig.from_name(f"cnn-{image}"), FRED_PAPER_CV)
    torch.nn.init.normal_(model.head[-1].weight, std=0.5)
    model.eval()
    return TrainedRow(model, ScaleHead(12), Calibration(np.ones((12, 4)), np.full((12, 4), np.nan), 1),
                      FRED_PAPER_CV, 12)


@pytest.mark.parametrize("image", ["cstr", "ef"])
def test_a_bad_event_or_frame_never_changes_a_later_cnn_forecast(image):
    """The CNN rows read the stored events (CSTR) or frames (EF): after each bad add_events /
    add_frame, their forecasts equal those of a forecaster that never saw it."""
    row = _cnn_row(image)
    ungated = StreamConfig(outcome_gate=False)  # the row's own forecast on every track
    ref = _feed(Forecaster.from_row(row, ungated), range(15))
    blank = Forecaster.from_row(row, ungated)
    for k in range(15):  # the same boxes, with blank events and frames: the image must matter
        blank.add_frame(round(k * STEP_S * 1e6), np.zeros((2, HEIGHT_PX, WIDTH_PX), np.uint8))
        for i, track in enumerate(("a", "b")):
            blank.update(track, k * STEP_S + 0.01 * i, _box(track, k))
    want = ref.predict_all(HORIZONS_S)
    assert {p.method for p in want.values()} == {f"cnn-{image}"}
    assert np.abs(want["a"].boxes_xyxy_px - blank.predict_all(HORIZONS_S)["a"].boxes_xyxy_px).max() > 1.0
    f = _feed(Forecaster.from_row(row, ungated), range(15))
    for name, bad in BAD_CALLS.items():
        if name.startswith(("event", "frame")):
            with pytest.raises(DronecastError):
                bad(f)
    got = f.predict_all(HORIZONS_S)
    for track in want:
        np.testing.assert_array_equal(got[track].boxes_xyxy_px, want[track].boxes_xyxy_px)
    _feed(f, range(15, 18))
    _feed(ref, range(15, 18))
    got, want = f.predict_all(HORIZONS_S), ref.predict_all(HORIZONS_S)
    for track in want:
        np.testing.assert_array_equal(got[track].boxes_xyxy_px, want[track].boxes_xyxy_px)


@pytest.mark.parametrize("rate_hz", [5, 20, 30, 120])
def test_trackers_from_5_to_120_hz_forecast_from_their_history(rate_hz):
    """A constant-velocity drone (100 px/s right, 30 px/s up) boxed at rate_hz with 5 % jitter and
    0.5 px noise: every box joins one segment, and the forecast is forecast_boxes on the newest 13."""
    rng = np.random.default_rng(rate_hz)
    t_s = np.arange(20) / rate_hz + rng.uniform(-0.05, 0.05, 20) / rate_hz
    x, y = 300 + 100 * t_s, 400 - 30 * t_s
    boxes = np.stack([x, y, x + 40, y + 24], -1) + rng.normal(0, 0.5, (20, 4))
    f = Forecaster("cv")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "most boxes start a new segment" warning
        for t, box in zip(t_s, boxes, strict=True):
            assert f.update("d", t, box)
    assert f.stats["segments"] == 1 and f.tracks["d"].count == 13
    got = f.predict("d", HORIZONS_S)
    want = forecast_boxes(boxes[-13:], t_s[-13:], t_s[-1] + np.array(HORIZONS_S))
    np.testing.assert_allclose(got.boxes_xyxy_px, want, atol=1e-6)
    moved_px = got.boxes_xyxy_px[1, 0] - boxes[-1, 0]
    assert moved_px > 0.5 * 100 * HORIZONS_S[1]  # moving on, not frozen at the last box


@pytest.mark.parametrize("rate_hz", [5, 30, 120])
def test_a_gap_of_a_few_missed_boxes_starts_a_new_segment_at_any_rate(rate_hz):
    """A step of 2 periods (one box missed) is a gap: more than 1.5 typical steps, whatever the rate."""
    f = Forecaster("cv")
    for k in range(10):
        f.update("d", k / rate_hz, (300 + k, 400, 340 + k, 424))
    assert f.tracks["d"].count == 10
    f.update("d", 11 / rate_hz, (311, 400, 351, 424))
    assert f.tracks["d"].count == 1 and f.stats["segments"] == 2
    f.update("d", 12 / rate_hz, (312, 400, 352, 424))  # the rate is the track's: the next period joins
    assert f.tracks["d"].count == 2


def test_a_tracker_slower_than_5_hz_warns_that_most_boxes_start_a_segment():
    f = Forecaster("cv")
    with pytest.warns(UserWarning, match="started a new segment"):
        for k in range(14):  # 2 Hz: every step (0.5 s) is more than 1.5 × 0.2 s
            f.update("slow", k / 2, (300 + 10 * k, 400, 340 + 10 * k, 424))
    assert f.tracks["slow"].count == 1
    with pytest.warns(UserWarning, match="late"):
        for _ in range(30):
            f.update("slow", 0.0, (300, 400, 340, 424))


def test_online_segments_are_freds_on_real_annotations(sample):
    """Streamed in time order, every box of real FRED annotations lands in FRED's own segment
    (segment_tracks: steps in (0, 1.5 label periods]) at the same position, capped at 13."""
    for rec in (0, 132):
        ann = read_coordinates(sample / f"recordings/{rec}/coordinates.txt")
        seg = segment_tracks(ann)
        position = np.empty(len(ann), np.int64)
        for start, length in zip(seg.start, seg.length, strict=True):
            position[seg.order[start:start + length]] = np.arange(length)
        f = Forecaster("cv")
        counts = []
        for k in np.lexsort((ann.track_id, ann.t_us)):
            assert f.update(int(ann.track_id[k]), ann.t_us[k] / 1e6, ann.boxes_px[k])
            counts.append(f.tracks[int(ann.track_id[k])].count)
        np.testing.assert_array_equal(counts, np.minimum(position[np.lexsort((ann.track_id, ann.t_us))] + 1, 13))
        assert f.stats["segments"] == len(seg.start)


def test_ten_thousand_live_tracks_and_exactly_the_silent_ones_dropped():
    """10k tracks at 30 Hz; the odd ones stop at 0.5 s. At 1.5 s (exactly drop_after_s later) all
    are live; one box later, exactly the odd ones are gone, and the even ones still forecast."""
    tracks = 10_000
    f = Forecaster("cv", config=StreamConfig(drop_after_s=1.0))
    x0 = 100 + (np.arange(tracks) % 1000)
    for k in range(46):  # 0 .. 1.5 s; 15 / 30 is exactly 0.5 and 45 / 30 exactly 1.5
        t_s = k / 30
        for i in range(tracks):
            if i % 2 == 0 or t_s <= 0.5:
                f.update(i, t_s, (x0[i] + k, 300, x0[i] + k + 20, 312))
    assert len(f.tracks) == tracks and f.stats["dropped"] == 0  # 1.5 − 0.5 is not more than 1 s
    f.update(0, 1.5 + 1 / 30, (x0[0] + 46, 300, x0[0] + 66, 312))
    assert set(f.tracks) == set(range(0, tracks, 2)) and f.stats["dropped"] == tracks // 2
    forecasts = f.predict_all(HORIZONS_S)
    assert len(forecasts) == tracks // 2
    i = 1234
    history_t_s = np.arange(33, 46) / 30
    history = np.array([(x0[i] + k, 300, x0[i] + k + 20, 312) for k in range(33, 46)], dtype=np.float64)
    np.testing.assert_allclose(forecasts[i].boxes_xyxy_px, forecast_boxes(history, history_t_s, 1.5 + np.array(
        HORIZONS_S)), atol=1e-6)


def test_the_event_buffer_keeps_what_a_plain_concatenation_keeps():
    """Appends of 0 to 3,000 events with a moving cutoff, through growth and compaction: after each, the
    buffer holds exactly the events a plain concatenate-and-trim keeps, with the buffer's dtypes."""
    from dronecast.deploy.online import EventBuffer

    rng = np.random.default_rng(7)
    buffer, want = EventBuffer(), {name: np.zeros(0, dtype) for name, dtype in EventBuffer.FIELDS}
    t_next = 0
    for _ in range(300):
        n = int(rng.integers(0, 3000))
        t = t_next + np.sort(rng.integers(0, 10_000, n)).astype(np.int64)
        t_next = int(t[-1]) if n else t_next
        new = {"x": rng.integers(0, 1280, n), "y": rng.integers(0, 720, n), "p": rng.integers(0, 2, n), "t_us": t}
        keep_from = t_next - int(rng.integers(0, 60_000))
        buffer.append(new, keep_from)
        start = int(np.searchsorted(want["t_us"], keep_from))
        want = {name: np.concatenate([want[name][start:], new[name].astype(dtype)]) for name, dtype in EventBuffer.FIELDS}
        for name, dtype in EventBuffer.FIELDS:
            got = getattr(buffer, name)
            assert got.dtype == dtype
            np.testing.assert_array_equal(got, want[name])
