"""The recording-level readers: npz column/shift detection, EVT3 + index clocks, time-range reads."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.events import (
    RecordingEvents,
    read_evt3_events,
    read_npz_events,
    read_recording_events,
)
from dronecast.datasets.fred.evt3 import INDEX_RECORD
from dronecast.errors import DronecastError
from helpers import traced_peak, write_raw


def _recording(tmp_path, shift=1_163_264, n=5000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 3_000_000, n))
    x, y, p = rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n)
    event_dir = tmp_path / "7" / "Event"
    event_dir.mkdir(parents=True)
    write_raw(event_dir, x, y, p, t + shift, shift)
    return tmp_path / "7", (x, y, p, t), shift


def test_evt3_with_index_is_on_label_clock(tmp_path):
    folder, (x, y, p, t), _ = _recording(tmp_path)
    ev = read_recording_events(folder)
    assert np.array_equal(ev.t_us, t) and np.array_equal(ev.x, x) and "1163264" in ev.clock
    assert np.array_equal(ev.y, y) and np.array_equal(ev.p, p)
    part = ev.window(1_000_000, 2_000_000)
    assert np.array_equal(part.t_us, t[(t >= 1_000_000) & (t < 2_000_000)])
    assert len(ev.window(5_000_000, 6_000_000)) == 0  # an empty window is an empty result


def test_index_of_another_file_is_refused(tmp_path):
    folder, _, shift = _recording(tmp_path)
    index = folder / "Event" / "events.raw.tmp_index"
    records = np.zeros(1, dtype=INDEX_RECORD)
    records["offset"] = 10**9
    index.write_bytes(f"% ts_shift_us {shift}\n".encode() + records.tobytes())
    with pytest.raises(DronecastError, match="past the end of events.raw"):
        read_evt3_events(folder / "Event" / "events.raw", index)


@pytest.mark.parametrize("order", [(0, 1, 2, 3), (3, 0, 1, 2), (1, 0, 3, 2)])
@pytest.mark.parametrize("shifted", [False, True])
def test_npz_columns_and_shift(tmp_path, order, shifted):
    folder, (x, y, p, t), shift = _recording(tmp_path)
    stored_t = t if shifted else t + shift
    cols = {0: x, 1: y, 2: p, 3: stored_t}
    data = np.stack([cols[c] for c in order], 1)
    path = folder / "Event" / "output_events.npz"
    np.savez(path, data=data)
    ev = read_npz_events(path, folder / "Event" / "events.raw.tmp_index")
    assert np.array_equal(ev.t_us, t) and np.array_equal(ev.x, x) and np.array_equal(ev.y, y)
    assert np.array_equal(ev.p, p)
    assert ("already" in ev.clock) == shifted


def test_npz_bad_shape(tmp_path):
    path = tmp_path / "output_events.npz"
    np.savez(path, data=np.zeros((5, 3)))
    with pytest.raises(DronecastError, match=r"shape \(5, 3\), expected \(N, 4\)"):
        read_npz_events(path)


def test_missing_event_file_is_reported(tmp_path):
    (tmp_path / "3").mkdir()
    with pytest.raises(DronecastError, match="no event file"):
        read_recording_events(tmp_path / "3")


def test_time_ranges_equal_the_whole_decode_across_a_clock_wrap(tmp_path):
    """RecordingEvents reads a range from the index's nearest record; the events must be exactly
    those of the whole decode, also when the 24-bit sensor clock wraps inside the range."""
    rng = np.random.default_rng(5)
    n, shift = 60_000, 2**24 - 1_500_000  # the sensor clock wraps 1.5 s into the recording
    t = np.sort(rng.integers(0, 3_000_000, n))
    x, y, p = rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n)
    event_dir = tmp_path / "7" / "Event"
    event_dir.mkdir(parents=True)
    write_raw(event_dir, x, y, p, t + shift, shift)
    events = RecordingEvents(tmp_path / "7")
    for a, b in [(0, 10_000), (1_400_000, 1_600_000), (1_500_000, 1_500_001), (2_990_000, 4_000_000), (-10, 5)]:
        got = events.window(a, b)
        keep = (t >= a) & (t < b)
        assert np.array_equal(got.t_us, t[keep]) and np.array_equal(got.x, x[keep]), (a, b)
        assert np.array_equal(got.y, y[keep]) and np.array_equal(got.p, p[keep])
    assert np.array_equal(events.all().t_us, t)


def test_range_reads_do_not_grow_with_the_recording(tmp_path):
    """Reading 0.5 s of a recording costs the same memory whether it lasts 20 s or 200 s, and far
    less than decoding it whole (a real FRED recording holds gigabytes of events)."""
    rng = np.random.default_rng(1)
    peaks = {}
    for seconds in (20, 200):
        n = 10_000 * seconds  # 10k events/s
        t = np.sort(rng.integers(0, seconds * 1_000_000, n))
        event_dir = tmp_path / str(seconds) / "Event"
        event_dir.mkdir(parents=True)
        write_raw(event_dir, rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n), t + 4096, 4096)
        events = RecordingEvents(tmp_path / str(seconds))
        events.window(0, 1000)  # numba compiled before measuring
        peaks[seconds] = traced_peak(lambda ev=events: ev.window(10_000_000, 10_500_000))
        whole = n * 13  # bytes of x, y, p and t
    assert peaks[200] < 2 * peaks[20] + 200_000
    assert peaks[200] < whole / 20
