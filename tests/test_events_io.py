"""The recording-level readers: npz column/shift detection, EVT3 + index clocks, cache, windows."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.errors import DronecastError
from dronecast.fred.events import (
    cached_recording_events,
    read_evt3_events,
    read_npz_events,
    read_recording_events,
)
from dronecast.fred.evt3 import INDEX_RECORD, encode_evt3


def _recording(tmp_path, shift=1_163_264, n=5000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, 3_000_000, n))
    x, y, p = rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n)
    event_dir = tmp_path / "7" / "Event"
    event_dir.mkdir(parents=True)
    raw = encode_evt3(x, y, p, t + shift)
    (event_dir / "events.raw").write_bytes(raw)
    records = np.zeros(3, dtype=INDEX_RECORD)
    records["t_us"] = [shift, shift + 1_000_000, shift + 2_000_000]
    records["offset"] = [44, 100, 200]
    (event_dir / "events.raw.tmp_index").write_bytes(f"% ts_shift_us {shift}\n% end\n".encode() + records.tobytes())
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


def test_cache_roundtrip(tmp_path):
    folder, (x, y, p, t), _ = _recording(tmp_path)
    first = cached_recording_events(folder, tmp_path / "cache")
    again = cached_recording_events(folder, tmp_path / "cache")
    assert isinstance(again.t_us, np.memmap) and np.array_equal(again.t_us, t) and np.array_equal(first.x, x)
    assert np.array_equal(again.y, y) and np.array_equal(again.p, p)
    assert not list((tmp_path / "cache").glob("*.partial"))
