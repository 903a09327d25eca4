"""Clock mappings that cannot leak the future into a window's inputs: a missing EVT3 index is an
error unless the user names the clock, HDF5 times are never shifted earlier by a guess, frame names
are never moved earlier by a guess, and every guess is said."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from dronecast.datasets.fred.events import parse_clock, read_recording_events
from dronecast.datasets.fred.evt3 import INDEX_RECORD, encode_evt3, read_tmp_index
from dronecast.datasets.fred.frames import frame_at, frames_on_label_clock, write_event_frame
from dronecast.errors import DronecastError
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.inputs.store import open_prepared
from helpers import synthetic_fred, write_tmp_index

SHIFT = 1_163_264  # recording 7's ts_shift_us (SPEC §1)


def _evt3_recording(folder, with_index=True, n=3000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 2_000_000, n))
    x, y, p = rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n)
    event_dir = folder / "Event"
    event_dir.mkdir(parents=True)
    (event_dir / "events.raw").write_bytes(encode_evt3(x, y, p, t + SHIFT))
    if with_index:
        records = np.zeros(1, dtype=INDEX_RECORD)
        records["t_us"], records["offset"] = SHIFT, 44
        write_tmp_index(event_dir, SHIFT, records)
    return t


def test_evt3_without_index_needs_the_clock_named(tmp_path):
    t = _evt3_recording(tmp_path / "7", with_index=False)
    with pytest.raises(DronecastError, match="no events.raw.tmp_index beside it") as err:
        read_recording_events(tmp_path / "7")
    assert "--clock label" in str(err.value) and "events.raw" in str(err.value)
    assert np.array_equal(read_recording_events(tmp_path / "7", "label").t_us, t + SHIFT)
    assert np.array_equal(read_recording_events(tmp_path / "7", SHIFT).t_us, t)


def test_explicit_clock_overrides_the_index(tmp_path):
    t = _evt3_recording(tmp_path / "7")
    assert np.array_equal(read_recording_events(tmp_path / "7").t_us, t)
    assert np.array_equal(read_recording_events(tmp_path / "7", "label").t_us, t + SHIFT)


@pytest.mark.parametrize(("text", "value"), [("auto", "auto"), ("label", "label"), ("1163264", 1_163_264),
                                             ("-5", -5)])
def test_parse_clock(text, value):
    assert parse_clock(text) == value


@pytest.mark.parametrize("text", ["sensor", "1.5", str(10**15)])
def test_parse_clock_refuses(text):
    with pytest.raises(DronecastError, match="--clock"):
        parse_clock(text)


def test_huge_ts_shift_is_an_error_not_an_overflow(tmp_path):
    path = tmp_path / "events.raw.tmp_index"
    path.write_bytes(b"% ts_shift_us 99999999999999999999999\n% end\n")
    with pytest.raises(DronecastError, match="not plausible"):
        read_tmp_index(path)


def test_hdf5_starting_late_is_not_shifted_earlier(tmp_path):
    """Events at 1.5 s on the label clock stay there; the old guess moved them to 0, so every CSTR
    input was the true one 1.5 s later."""
    rows = np.zeros(100, dtype=[("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    rows["t"] = 1_500_000 + np.arange(100) * 1000
    (tmp_path / "3" / "Event").mkdir(parents=True)
    with h5py.File(tmp_path / "3" / "Event" / "events.hdf5", "w") as h5:
        h5.create_dataset("CD/events", data=rows)
    ev = read_recording_events(tmp_path / "3")
    assert np.array_equal(ev.t_us, rows["t"]) and "1.500 s" in ev.warning and "--clock" in ev.warning
    assert np.array_equal(read_recording_events(tmp_path / "3", 500_000).t_us, rows["t"] - 500_000)


def _frames(folder, names_us):
    frame_dir = folder / "Event" / "Frames"
    frame_dir.mkdir(parents=True)
    blank = np.zeros((720, 1280), np.uint8)
    for t in names_us:
        write_event_frame(frame_dir / f"Video_0_frame_{t}.png", blank)


def test_missing_early_frames_do_not_move_names_earlier(tmp_path):
    """Labels for 10 s, frames from 1 s to 11 s on the same clock: matching the first times would
    shift every name 1 s earlier (the reported −999,990 µs), giving each window a frame from ~1 s
    after its anchor. The guess is refused, said, and inputs stay at or before t0."""
    period = 33_333
    labels = 10 + period * np.arange(300)
    names = period * np.arange(30, 330)
    _frames(tmp_path / "0", names)
    times, paths, offset, warning = frames_on_label_clock(tmp_path / "0", labels)
    assert offset == 0 and "not shifted earlier" in warning and len(paths) == 300
    chosen = frame_at(times, labels)
    ok = chosen >= 0
    assert (names[chosen[ok]] + period <= labels[ok]).all()  # never a frame that may end after t0


def test_a_positive_frame_offset_is_used_and_said(tmp_path):
    labels = 13_533_198 + 33_333 * np.arange(100)
    _frames(tmp_path / "0", 33_333 * np.arange(100))
    _, _, offset, warning = frames_on_label_clock(tmp_path / "0", labels)
    assert offset == 13_533_198 and "+13533198 µs" in warning
    assert frames_on_label_clock(tmp_path / "0", labels, "label")[2] == 0


def test_prepare_refuses_evt3_without_index_and_accepts_a_named_clock(tmp_path):
    root = synthetic_fred(tmp_path / "fred", recordings=3, duration_s=4.0, seed=5)
    config = PrepareConfig(part="test", inputs=("cstr",))  # one recording
    reference = prepare(root, tmp_path / "with-index", config, workers=1, progress=False)
    (rec,) = reference["windows"]
    shift = read_tmp_index(root / rec / "Event" / "events.raw.tmp_index")[0]
    expected = np.array(open_prepared(tmp_path / "with-index").inputs["cstr"])  # the index is one of its sources
    for index in root.glob("*/Event/events.raw.tmp_index"):
        index.unlink()
    with pytest.raises(DronecastError, match="no events.raw.tmp_index"):
        prepare(root, tmp_path / "p", config, workers=1, progress=False)
    named = prepare(root, tmp_path / "q", PrepareConfig(part="test", inputs=("cstr",), clock=shift), workers=1,
                    progress=False)
    assert f"{shift} µs (--clock)" in named["notes"][rec]
    np.testing.assert_array_equal(open_prepared(tmp_path / "q").inputs["cstr"], expected)
    with pytest.raises(DronecastError, match="stale"):  # without its index the first store is out of date
        open_prepared(tmp_path / "with-index")
