"""EVT3 on real Prophesee recordings (SPEC §9), a plain reference decoder, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dronecast.datasets.fred.evt3 import decode_evt3, encode_evt3, read_tmp_index
from dronecast.errors import DronecastError
from helpers import reference_decode


def test_evk3_sample_counts(sample):
    d = decode_evt3(sample / "evt3/gen41_evk3_sample.raw")  # old '% evt 3.0' header, no '% end'
    assert len(d.t_us) == 219_596
    assert (d.p == 0).sum() == 104_064 and (d.p == 1).sum() == 115_532
    assert d.t_us[0] == 11_718_656 and d.t_us[-1] == 11_727_457
    assert (d.width, d.height) == (1280, 720) and d.outside_geometry == 0


def test_pedestrians_first_and_last(sample):
    d = decode_evt3(sample / "evt3/gen41_pedestrians_5000.raw")
    assert len(d.t_us) == 5000
    assert (d.t_us[0], d.x[0], d.y[0], d.p[0]) == (5_840_504, 707, 297, 0)
    assert (d.t_us[-1], d.x[-1], d.y[-1], d.p[-1]) == (5_885_714, 598, 260, 0)


@pytest.mark.parametrize("name", ["gen41_pedestrians_5000.raw", "gen41_evk3_sample.raw"])
def test_matches_reference_decoder(sample, name):
    d = decode_evt3(sample / "evt3" / name)
    ref = np.array(reference_decode(sample / "evt3" / name))
    assert np.array_equal(np.stack([d.x, d.y, d.p, d.t_us], 1), ref)


def test_roundtrip_through_time_wraps(tmp_path):
    rng = np.random.default_rng(1)
    t = np.sort(rng.integers(0, 3 * 2**24, 20_000))  # three wraps of the 24-bit clock
    x, y, p = rng.integers(0, 1280, 20_000), rng.integers(0, 720, 20_000), rng.integers(0, 2, 20_000)
    path = tmp_path / "e.raw"
    path.write_bytes(encode_evt3(x, y, p, t))
    d = decode_evt3(path)
    assert np.array_equal(d.t_us, t) and np.array_equal(d.x, x) and np.array_equal(d.y, y) and np.array_equal(d.p, p)
    assert np.array_equal(np.array(reference_decode(path)), np.stack([x, y, p, t], 1))


def _file(tmp_path, data: bytes):
    path = tmp_path / "events.raw"
    path.write_bytes(data)
    return path


def test_truncated_mid_word(tmp_path, sample):
    data = (sample / "evt3/gen41_pedestrians_5000.raw").read_bytes()
    with pytest.raises(DronecastError, match=r"events.raw: truncated: .* \(the last word, at byte 36918, is cut\)"):
        decode_evt3(_file(tmp_path, data[:-1]))


def test_header_without_data(tmp_path):
    with pytest.raises(DronecastError, match="header ends at byte 42 and no event data follows"):
        decode_evt3(_file(tmp_path, b"% format EVT3;height=720;width=1280\n% end\n"))
    with pytest.raises(DronecastError, match="not an EVT3 file"):
        decode_evt3(_file(tmp_path, b"% format EVT2;height=720;width=1280\n% end\n\x00\x00"))


def test_invalid_word_names_byte(tmp_path):
    head = b"% format EVT3;height=720;width=1280\n% end\n"
    words = np.array([0x8001, 0x6002, 0x0010, 0x2005, 0x9ABC], dtype="<u2").tobytes()
    with pytest.raises(DronecastError, match=rf"invalid EVT3 word 0x9abc \(type 0x9\) at byte {len(head) + 8}"):
        decode_evt3(_file(tmp_path, head + words))


def test_events_outside_geometry_are_counted(tmp_path):
    head = b"% format EVT3;height=720;width=1280\n% end\n"
    words = np.array([0x8001, 0x6002, 0x0010, 0x2005, 0x2000 | 1300, 0x02FF, 0x2006], dtype="<u2").tobytes()
    d = decode_evt3(_file(tmp_path, head + words))  # x 1300 and y 767 are off the sensor
    assert len(d.t_us) == 1 and d.outside_geometry == 2


def test_tmp_index(tmp_path):
    records = np.array([(0, 44, 0), (1000, 100, 50)], dtype=[("t", "<i8"), ("o", "<i8"), ("c", "<i4")])
    path = tmp_path / "events.raw.tmp_index"
    path.write_bytes(b"% ts_shift_us 1163264\n% end\n" + records.tobytes())
    shift, got = read_tmp_index(path)
    assert shift == 1_163_264 and got["offset"].tolist() == [44, 100]
    path.write_bytes(b"% ts_shift_us 5\n" + records.tobytes()[:-3])
    with pytest.raises(DronecastError, match="not a whole number of 20-byte records"):
        read_tmp_index(path)
    path.write_bytes(records.tobytes())
    with pytest.raises(DronecastError, match="no '% ts_shift_us <int>' line"):
        read_tmp_index(path)
    header = b"% ts_shift_us 5\n% end\n"
    path.write_bytes(header + records[::-1].tobytes())  # range reads seek by these: an unordered index is refused
    with pytest.raises(DronecastError, match=f"index record 1 \\(at byte {len(header) + 20}\\) goes back"):
        read_tmp_index(path)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_mutated_files_raise_only_our_error(tmp_path, sample, data):
    original = bytearray((sample / "evt3/gen41_pedestrians_5000.raw").read_bytes()[:4000])
    for _ in range(data.draw(st.integers(1, 8))):
        original[data.draw(st.integers(0, len(original) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(original)))
    path = _file(tmp_path, bytes(original[:cut]))
    try:
        d = decode_evt3(path)
    except DronecastError as exc:
        assert str(exc).startswith(str(path))
    else:
        assert len(d.x) == len(d.t_us) and (d.x < 1280).all() and (d.y < 720).all()


@pytest.mark.parametrize("gap_us", [1 << 24, (1 << 24) + 4096, 3 << 24, 40_000_000])
def test_encoder_marks_every_wrap_for_any_decoder(tmp_path, gap_us):
    """Two events 2^24 µs apart have equal TIME_HIGH values: a writer that emits TIME_HIGH only when
    the clock's upper bits change lets decoders miss the wrap (they then decode the second event
    2^24 µs early). Ours writes one per period passed; the evt3 package decodes it the same."""
    evt3 = pytest.importorskip("evt3")

    t = np.array([100, 100, 5_000, 5_000 + gap_us, 5_000 + gap_us + 7], dtype=np.int64)
    x, y, p = np.array([1, 2, 3, 4, 5]), np.array([7, 7, 8, 9, 9]), np.array([0, 1, 1, 0, 1])
    path = tmp_path / "wrap.raw"
    path.write_bytes(encode_evt3(x, y, p, t))
    ours = decode_evt3(path)
    assert ours.t_us.tolist() == t.tolist() and ours.x.tolist() == x.tolist()
    theirs = evt3.decode_file(str(path))
    assert np.asarray(theirs.t).tolist() == t.tolist()
    assert np.asarray(theirs.x).tolist() == x.tolist() and np.asarray(theirs.y).tolist() == y.tolist()


@pytest.mark.parametrize("name", ["gen41_evk3_sample.raw", "gen41_pedestrians_5000.raw"])
def test_ranges_from_any_resume_point_equal_the_whole_decode(sample, name):
    """A range read starts at an index record inside the stream, where the row, vector base and
    clock are unknown; on real sensor data, from arbitrary word positions, it must still return
    exactly the whole decode's events of the range (the whole decode equals the reference above)."""
    from dronecast.datasets.fred.evt3 import INDEX_RECORD, decode_evt3_range, decode_words, open_body

    path = sample / "evt3" / name
    whole = decode_evt3(path)
    header, words = open_body(path)
    rng = np.random.default_rng(11)
    positions = np.sort(rng.choice(np.arange(1, len(words)), 12, replace=False))
    # a record's time: the clock of the last event before its position (what an indexer would write)
    prefix_t = [decode_words(path, header, words[:k], 0)[0].t_us for k in positions]
    records = np.zeros(len(positions), dtype=INDEX_RECORD)
    records["t_us"] = [t[-1] if len(t) else whole.t_us[0] for t in prefix_t]
    records["offset"] = header.data_offset + 2 * positions
    t = whole.t_us
    for _ in range(5):
        a = int(rng.integers(t[0], t[-1]))
        b = a + int(rng.integers(1_000, 200_000))
        got = decode_evt3_range(path, records, a, b)
        i, j = np.searchsorted(t, [a, b])
        assert j > i and np.array_equal(got.t_us, t[i:j]) and np.array_equal(got.x, whole.x[i:j]), (a, b)
        assert np.array_equal(got.y, whole.y[i:j]) and np.array_equal(got.p, whole.p[i:j])
