"""The tracker-facing API of the streaming forecaster: a whole frame per call (update_frame) equals
update per row, a bad row changes nothing, remove and reset, one time unit, and README's example."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from dronecast.datasets.fred.events import Events
from dronecast.deploy.online import ROWS_CHECKED_AS_ARRAYS, Forecaster, StreamConfig, event_time_s
from dronecast.errors import DronecastError
from dronecast.filters.params import FRED_PAPER_CV
from helpers import row_with_random_weights

STEP_S = 1 / 30
HORIZONS_S = [0.2, 0.4]  # 6 and 12 label periods: on a trained row's grid
README = Path(__file__).resolve().parents[1] / "README.md"


def _mlp_row():
    """An mlp row with random weights on a 12-step grid (see helpers.row_with_random_weights)."""
    return row_with_random_weights("mlp", 12)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """The row's small batches on one thread: on a loaded machine two spin for 10 ms a layer."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


FORECASTERS = {  # a fresh forecaster of each kind; silent tracks dropped after 0.3 s, so they come and go
    "cv": lambda: Forecaster("cv", config=StreamConfig(drop_after_s=0.3)),
    "last_four": lambda: Forecaster("last_four", config=StreamConfig(drop_after_s=0.3)),
    "mlp row": lambda: Forecaster.from_row(_mlp_row(), StreamConfig(drop_after_s=0.3, outcome_gate=False)),
    "gated mlp row": lambda: Forecaster.from_row(_mlp_row(), StreamConfig(drop_after_s=0.3)),  # the default
}


def _random_frames(seed: int, pool: int, frames: int = 100):
    """A tracker's output: (t_s, ids [N] int array in a shuffled order, boxes [N,4] x1 y1 x2 y2 px) per
    frame. Tracks switch off and on (off for over 0.3 s now and then: dropped, then new); the frame clock
    mostly steps 1/30 s, sometimes 2/30 (a gap), 0 (a duplicate time) or -1/30 (late boxes)."""
    rng = np.random.default_rng(seed)
    phase, omega = rng.uniform(0, 2 * np.pi, (pool, 2)), rng.uniform(0.5, 3, (pool, 2))
    size = rng.uniform(10, 60, (pool, 2))
    on, t_s = rng.random(pool) < 0.6, 0.0
    for _ in range(frames):
        t_s += rng.choice([STEP_S, 2 * STEP_S, 0.0, -STEP_S], p=[0.94, 0.02, 0.02, 0.02])
        on ^= rng.random(pool) < np.where(on, 0.03, 0.08)
        ids = rng.permutation(np.flatnonzero(on))
        centre = np.array([640, 360]) + np.array([500, 300]) * np.sin(omega[ids] * t_s + phase[ids])
        centre = centre + rng.normal(0, 0.7, centre.shape)
        yield t_s, ids, np.concatenate([centre - size[ids] / 2, centre + size[ids] / 2], axis=1)


def _state(f: Forecaster) -> dict:
    """Everything a stream changes, as plain values."""
    tracks = {k: (tr.boxes.tolist(), tr.t_s.tolist(), list(tr.recent_steps_s), tr.count, tr.last_t_s,
                  tr.boxes_seen, tr.segment_starts,
                  None if tr.outcomes is None else (tr.outcomes.gain_px, tr.outcomes.counted))
              for k, tr in f.tracks.items()}
    return {"now_s": f.now_s, "stats": dict(f.stats), "track order": list(f.tracks), "tracks": tracks,
            "stream steps": list(f._recent_steps_s), "warned": set(f._warned),
            "events": [getattr(f.events, n).tolist() for n in ("x", "y", "p", "t_us")],
            "frames": [(t, m.shape, m.dtype.str, m.tobytes()) for t, m in f.frames]}


def _assert_same(f: Forecaster, ref: Forecaster, now_s: float | None = None) -> dict:
    """The same state and bit-for-bit the same forecasts of every live track; returns ref's forecasts."""
    assert _state(f) == _state(ref)
    got, want = f.predict_all(HORIZONS_S, now_s), ref.predict_all(HORIZONS_S, now_s)
    assert list(got) == list(want)
    for track, p in want.items():
        assert got[track].method == p.method
        for name in ("t_s", "boxes_xyxy_px", "std_px"):
            np.testing.assert_array_equal(getattr(got[track], name), getattr(p, name))
    return want


@pytest.mark.parametrize(("pool", "seed"), [(10, 0), (10, 1), (80, 2)],
                         ids=["10 tracks-0", "10 tracks-1", "80 tracks-2"])  # boxes checked one by one / as arrays
@pytest.mark.parametrize("kind", FORECASTERS)
def test_update_frame_equals_update_per_track_in_order(kind, pool, seed):
    """After every frame: the same taken / late flags, warnings, state and forecasts (from each last
    box, and for the filters coasting to the stream clock) as update called row by row."""
    by_frame, by_row = FORECASTERS[kind](), FORECASTERS[kind]()
    methods, rows = [], []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t_s, ids, boxes in _random_frames(seed, pool):
            rows.append(len(ids))
            taken = by_frame.update_frame(t_s, ids, boxes).tolist()
            frame_warnings, seen = [str(w.message) for w in caught], len(caught)
            assert taken == [by_row.update(track, t_s, box) for track, box in zip(ids.tolist(), boxes)]
            assert [str(w.message) for w in caught[seen:]] == frame_warnings
            caught.clear()
            methods += [p.method for p in _assert_same(by_frame, by_row).values()]
            if not kind.endswith("mlp row"):  # a trained row forecasts up to 12 label periods after the last box
                _assert_same(by_frame, by_row, now_s=by_row.now_s)
    stats = by_row.stats
    assert stats["late"] > 0 and stats["dropped"] > 0 and stats["segments"] > pool  # the stream has it all
    as_arrays = np.mean(np.array(rows) >= ROWS_CHECKED_AS_ARRAYS)
    assert as_arrays == 0 if pool < ROWS_CHECKED_AS_ARRAYS else as_arrays > 0.9
    if kind == "mlp row":  # the row itself is compared, not only its CV filter for short histories
        assert methods.count("mlp") > 0.1 * len(methods), set(methods)
    if kind == "gated mlp row":  # the gate scored forecasts and decided both ways
        from dronecast.deploy.online import NOT_AHEAD

        assert {"mlp", f"cv (mlp: {NOT_AHEAD})"} <= set(methods), set(methods)


def _good(n: int, k: int = 15) -> list:
    """Frame k's boxes of tracks 0 .. n-1, side by side."""
    return [[10 + 30 * i + k, 300, 30 + 30 * i + k, 320] for i in range(n)]


def _fed(n: int = 4, frames: int = 15) -> Forecaster:
    """A cv forecaster after ``frames`` frames of tracks 0 .. n-1."""
    f = Forecaster("cv")
    for k in range(frames):
        f.update_frame(k * STEP_S, list(range(n)), _good(n, k))
    return f


NEXT_S = 15 * STEP_S


def _with(n: int, rows: dict) -> list:
    """The next frame's good boxes, with ``rows`` {row: box} replaced."""
    return [rows.get(i, b) for i, b in enumerate(_good(n))]


def _ids(n: int, rows: dict) -> list:
    return [rows.get(i, i) for i in range(n)]


ROWS = [4, ROWS_CHECKED_AS_ARRAYS + 8]  # frames whose boxes are checked one by one, and as arrays
BAD_FRAMES = {  # n, r -> (ids, boxes, the error); row r = n - 2 is the bad one
    "NaN in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [math.nan, 300, 200, 320]}),
                                  rf"row {r} \(track {r}\): a box is 4 finite"),
    "inf in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [235, 300, math.inf, 320]}), rf"row {r} \(.*finite"),
    "-inf in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [-math.inf, 300, 5, 320]}), rf"row {r} \(.*finite"),
    "x2 < x1 in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [160, 300, 150, 320]}), rf"row {r} \(.*x1 <= x2"),
    "y2 < y1 in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [160, 300, 170, 290]}), rf"row {r} \(.*y1 <= y2"),
    "off the frame in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [1300, 300, 1340, 320]}),
                                            rf"row {r} \(.*overlap"),
    "rows r and r+1 bad: r named": lambda n, r: (_ids(n, {}), _with(n, {r: [9, 9, 1, 1], r + 1: [1, 1, math.nan, 1]}),
                                                 rf"row {r} \(.*x1 <= x2"),
    "3 numbers in row r": lambda n, r: (_ids(n, {}), _with(n, {r: [160, 300, 190]}), rf"row {r} \(.*4 finite"),
    "words in row r": lambda n, r: (_ids(n, {}), _with(n, {r: ["left", 300, 200, 320]}), rf"row {r} \(.*4 finite"),
    "5 columns": lambda n, r: (_ids(n, {}), np.zeros((n, 5)), r"row 0 \(track 0\).*4 finite"),
    "unhashable id in row r": lambda n, r: (_ids(n, {r: [r]}), _good(n), rf"row {r}: a track id must be hashable"),
    "duplicate id": lambda n, r: (_ids(n, {r: 0}), _good(n), rf"track id 0 appears twice in one frame, in rows 0 and {r}"),
    "duplicate id, 1 and 1.0": lambda n, r: (_ids(n, {r: 1.0}), _good(n), rf"track id 1.0 appears twice.*rows 1 and {r}"),
    "fewer boxes than ids": lambda n, r: (_ids(n, {}), _good(n)[:-1], rf"a row for each of the {n} ids; got {n - 1} rows"),
    "boxes of 16 numbers": lambda n, r: (_ids(n, {}), np.zeros(16), rf"each of the {n} ids; got 16 rows"),
    "boxes a number": lambda n, r: (_ids(n, {}), 5.0, r"each of the .* ids; got float 5.0"),
    "ids as one string": lambda n, r: ("abcd", _good(n), r"1-D sequence of track ids"),
    "ids as a 2-D array": lambda n, r: (np.arange(n).reshape(2, -1), _good(n), r"1-D sequence of track ids"),
    "ids not a sequence": lambda n, r: (4, _good(n), r"sequence of track ids"),
}


@pytest.mark.parametrize("n", ROWS, ids=lambda n: f"{n} rows")
@pytest.mark.parametrize("bad", BAD_FRAMES.values(), ids=BAD_FRAMES.keys())
def test_a_bad_row_is_an_error_naming_it_and_changes_nothing(bad, n):
    ids, boxes, message = bad(n, n - 2)
    f, ref = _fed(n), _fed(n)
    with pytest.raises(DronecastError, match=message):
        f.update_frame(NEXT_S, ids, boxes)
    _assert_same(f, ref)
    f.update_frame(NEXT_S, list(range(n)), _good(n))  # and the next good frame is taken as if it never came
    ref.update_frame(NEXT_S, list(range(n)), _good(n))
    _assert_same(f, ref)


EDGE_BOXES = [(0, 0, 0, 0), (-5, -5, 0.5, 0.5), (1279.9, 719.9, 1300, 800), (1280, 0, 1290, 10), (0, 720, 5, 730),
              (5, 5, 5, 5), (5, 5, 4.999, 6), (-1e308, -1e308, 1e308, 1e308), (1, 1, 2, np.nextafter(1, 0))]


@pytest.mark.parametrize("n", ROWS, ids=lambda n: f"{n} rows")
def test_update_frame_takes_exactly_the_boxes_update_takes(n):
    """Boxes on the frame's edges and at the limits of float64, in row 1 of a frame."""
    for box in EDGE_BOXES:
        f, by_row = _fed(n), _fed(n)
        try:
            for track, row in enumerate(_with(n, {1: list(box)})):
                by_row.update(track, NEXT_S, row)
        except DronecastError:
            with pytest.raises(DronecastError, match=r"row 1 \(track 1\)"):
                f.update_frame(NEXT_S, list(range(n)), _with(n, {1: list(box)}))
            continue
        f.update_frame(NEXT_S, list(range(n)), np.array(_with(n, {1: list(box)})))
        assert _state(f) == _state(by_row), box


@pytest.mark.parametrize("t_s", [math.nan, math.inf, 1e9, "soon"])
def test_a_bad_frame_time_changes_nothing(t_s):
    f, ref = _fed(), _fed()
    with pytest.raises(DronecastError, match="box time"):
        f.update_frame(t_s, [0, 1, 2, 3], _good(4))
    _assert_same(f, ref)


def test_an_empty_frame_moves_the_clock():
    """No boxes at t_s (the tracker lost every drone): the clock moves and silent tracks are dropped."""
    f = _fed()
    assert f.update_frame(NEXT_S, [], []).shape == (0,)
    assert f.now_s == NEXT_S and len(f.tracks) == 4
    f.update_frame(14 * STEP_S + 1.01, np.zeros(0, np.int64), np.zeros((0, 4)))
    assert f.tracks == {} and f.stats["dropped"] == 4 and f.stats["boxes"] == 60


def test_update_frame_returns_which_boxes_were_taken():
    f = _fed()
    f.update("late", NEXT_S + STEP_S, (500, 500, 520, 520))
    taken = f.update_frame(NEXT_S, np.array(["late", "new"]), [[500, 500, 520, 520], [600, 500, 620, 520]])
    assert taken.tolist() == [False, True] and f.stats["late"] == 1
    assert type(next(reversed(f.tracks))) is str  # an array's items are taken as Python scalars


def test_remove_forgets_one_track():
    f = Forecaster("cv", config=StreamConfig(drop_after_s=0.5))
    for k in range(10):
        f.update_frame(k * STEP_S, ["a", "b"], [[100 + k, 300, 130 + k, 320], [400, 300 + k, 430, 320 + k]])
    assert f.remove("a") and set(f.tracks) == {"b"}
    with pytest.raises(DronecastError, match="no track 'a'"):
        f.predict("a", HORIZONS_S)
    assert not f.remove("a") and not f.remove("never seen")  # unknown: a no-op, and False says so
    with pytest.raises(DronecastError, match="hashable"):
        f.remove(["a"])
    f.update("a", 10 * STEP_S, (500, 300, 530, 320))  # the id again: a new track, with a segment of one box
    assert f.tracks["a"].count == 1 and f.tracks["a"].boxes_seen == 1
    for k in range(11, 60):  # 1.6 s more: the removed track's heap entry reaches the front and is let go
        f.update_frame(k * STEP_S, ["a"], [[500 + k, 300, 530 + k, 320]])
    assert set(f.tracks) == {"a"} and f.tracks["a"].boxes_seen == 50
    assert f.stats["dropped"] == 1  # b, silent for over 0.5 s; the removed track is not counted


def _events(t0_us: int, k: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(k)
    t_us = np.sort(rng.integers(t0_us + round((k - 1) * STEP_S * 1e6) + 1, t0_us + round(k * STEP_S * 1e6) + 1,
                                100))
    return rng.integers(0, 1280, 100), rng.integers(0, 720, 100), rng.integers(0, 2, 100), t_us


def _stream(f: Forecaster, t0_s: float, frames: int) -> Forecaster:
    """Frames of events, an event frame and boxes of two tracks, from ``t0_s`` (a whole number of s) on."""
    t0_us = round(t0_s * 1e6)
    for k in range(frames):
        f.add_events(Events(*_events(t0_us, k)))
        f.add_frame(t0_us + round(k * STEP_S * 1e6), np.full((2, 720, 1280), k % 2, np.uint8))
        f.update_frame(t0_s + k * STEP_S, [7, 9], [[300 + 2 * k, 300, 330 + 2 * k, 320], [900, 200 + k, 940, 230 + k]])
    return f


@pytest.mark.parametrize("kind", ["cv", "mlp row"])
def test_reset_is_a_new_forecaster(kind):
    """After reset, a stream 1000 s later (another clock: refused without it) gives exactly what a new
    forecaster gives; the row and configuration stay."""
    f = _stream(FORECASTERS[kind](), 0.0, 20)
    with pytest.warns(UserWarning, match="late"):
        for _ in range(50):
            f.update(7, 0.0, (300, 300, 330, 320))
    with pytest.raises(DronecastError, match="another clock"):
        f.update(7, 1000.0, (300, 300, 330, 320))
    f.reset()
    _assert_same(f, FORECASTERS[kind]())
    _assert_same(_stream(f, 1000.0, 16), _stream(FORECASTERS[kind](), 1000.0, 16))
    assert f.config.drop_after_s == 0.3 and (f.row is None) == (kind == "cv")


def test_one_time_unit_seconds_and_the_event_converter():
    """Box, clock, forecast and config times are s; events and event frames µs, event_time_s(t_us) = t_us / 1e6."""
    assert event_time_s(1_500_000) == 1.5
    np.testing.assert_array_equal(event_time_s(np.array([0, 33_333, 2_000_000])), [0.0, 0.033333, 2.0])
    f = Forecaster("cv")
    f.add_events(Events(np.array([10]), np.array([10]), np.array([1]), np.array([2_000_000])))
    assert f.now_s == event_time_s(2_000_000) == 2.0  # the clock, in s, moved by an event time in µs
    f.add_frame(2_033_333, np.zeros((2, 720, 1280)))
    assert f.now_s == event_time_s(2_033_333)
    f.update_frame(2.05, [1], [[100, 100, 120, 120]])
    p = f.predict(1, [0.4])
    assert p.t_s[0] == pytest.approx(2.45) and f.now_s == 2.05


def _readme_block(heading: str) -> str:
    """The first ```python block after ``heading`` in README.md."""
    text = README.read_text(encoding="utf-8")
    after = text[text.index(heading):]
    return re.search(r"```python\n(.*?)```", after, re.DOTALL).group(1)


def test_readme_tracker_example_runs():
    code = _readme_block("### A tracker's frames, one call each")
    assert "update_frame" in code and "predict_all" in code
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    forecasts = namespace["forecasts"]
    assert set(forecasts) == {7, 9} and forecasts[7].boxes_xyxy_px.shape == (2, 4)
    assert namespace["f"].tracks == {} and namespace["f"].now_s == -math.inf  # reset: as new


def test_a_trained_rows_times_are_the_label_steps_it_forecast():
    """Asked for 0.11 and 0.39 s after the last box, a row trained on the 30 Hz grid forecasts steps 3
    and 12 (0.1 and 0.4 s on its 0.033333 s grid) and says so; a filter forecasts the times asked."""
    boxes = [(600.0 + 2 * k, 300.0, 630.0 + 2 * k, 318.0) for k in range(13)]
    row, cv = Forecaster.from_row(_mlp_row()), Forecaster("cv", FRED_PAPER_CV)
    for f in (row, cv):
        for k, box in enumerate(boxes):
            f.update("a", k / 30, box)
    last_s = 12 / 30
    period_s = 0.033333  # FRED's label period, the grid the row was trained on
    np.testing.assert_allclose(row.predict("a", [0.11, 0.39]).t_s, last_s + np.array([3, 12]) * period_s, atol=1e-12)
    np.testing.assert_allclose(cv.predict("a", [0.11, 0.39]).t_s, last_s + np.array([0.11, 0.39]), atol=1e-12)


@pytest.mark.parametrize("kind", list(FORECASTERS))
def test_warm_up_leaves_a_new_forecaster(kind):
    """After warm_up a forecaster gives what a fresh one gives on the same stream; once it has a box,
    warm_up is refused (it would reset the stream)."""
    warmed, fresh = FORECASTERS[kind](), FORECASTERS[kind]()
    warmed.warm_up()
    for f in (warmed, fresh):
        _stream(f, 5.0, 20)
    _assert_same(warmed, fresh)
    with pytest.raises(DronecastError, match="for a new forecaster"):
        warmed.warm_up()


def test_warm_up_at_a_slow_rows_rate():
    """A row trained at 10 Hz warms up on its own grid (a 0.04 s step would be no label step of it)."""
    from dataclasses import replace

    from dronecast.datasets.root import Frame

    f = Forecaster.from_row(replace(_mlp_row(), frame=Frame((1280, 720), 0.1)))
    f.warm_up()
    assert not f.tracks and f.now_s == -np.inf
