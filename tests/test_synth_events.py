"""Synthetic FRED with events: read through the readers used for real FRED, and FRED-like where it matters."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.events import read_recording_events
from dronecast.datasets.fred.evt3 import decode_evt3, read_tmp_index
from dronecast.datasets.fred.frames import frame_clock_offset, list_event_frames, read_event_frame
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from helpers import reference_decode


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    return write_synthetic_fred(tmp_path_factory.mktemp("synth"), SynthConfig(recordings=2, duration_s=8.0, seed=3))


def test_layout_and_clock(synth_root):
    folder = synth_root / "0"
    shift, records = read_tmp_index(folder / "Event" / "events.raw.tmp_index")
    assert shift > 0
    raw = decode_evt3(folder / "Event" / "events.raw")
    events = read_recording_events(folder)
    assert np.array_equal(events.t_us, raw.t_us - shift) and "ts_shift_us" in events.clock
    # every index record points at the first event at or after its time
    assert (records["t_us"][1:] >= records["t_us"][:-1]).all()
    assert 0 <= events.t_us[0] and events.t_us[-1] < 8_000_000
    times, paths = list_event_frames(folder)
    assert len(paths) == 240 and frame_clock_offset(times, read_coordinates(folder / "coordinates.txt").t_us) == 0
    yolo = sorted((folder / "Event_YOLO").iterdir())
    cls, cx, cy, w, h = map(float, yolo[0].read_text().split())
    assert cls == 0 and 0 < cx < 1 and 0 < cy < 1 and 0 < w < 0.5 and 0 < h < 0.5


def test_evt3_decodes_identically_with_reference(synth_root):
    path = synth_root / "1" / "Event" / "events.raw"
    ours = decode_evt3(path)
    ref = np.array(reference_decode(path))
    assert np.array_equal(np.stack([ours.x, ours.y, ours.p, ours.t_us], 1), ref)


def test_frames_look_like_fred(synth_root, sample):
    folder = synth_root / "0"
    ann = read_coordinates(folder / "coordinates.txt")
    times, paths = list_event_frames(folder)
    k = len(ann) // 2
    frame = read_event_frame(paths[int(np.searchsorted(times, ann.t_us[k]))])  # FRED's palette or an error
    real = read_event_frame(sample / "event_frames" / "indoor_event_frame.png")
    active = frame.any(0)
    # background noise everywhere: every quarter of the frame has events, as in the real frame
    for img in (active, real.any(0)):
        quarters = [img[:360, :640], img[:360, 640:], img[360:, :640], img[360:, 640:]]
        assert all(q.mean() > 1e-4 for q in quarters)
    # a compact blob: around the box, events are far denser than in the frame at large
    x1, y1, x2, y2 = ann.boxes_px[k].astype(int)
    around = active[max(y1 - 10, 0) : y2 + 10, max(x1 - 10, 0) : x2 + 10]
    assert around.mean() > 20 * active.mean()
    assert frame[0].any() and frame[1].any()


def test_deterministic(tmp_path):
    cfg = SynthConfig(recordings=1, duration_s=2.0, seed=11)
    a = write_synthetic_fred(tmp_path / "a", cfg, workers=1)
    b = write_synthetic_fred(tmp_path / "b", cfg, workers=1)
    assert (a / "0/Event/events.raw").read_bytes() == (b / "0/Event/events.raw").read_bytes()


def test_events_show_the_tilt_that_leads_acceleration():
    """The rotor layout in the events (the x-y covariance of the last 10 ms of events around the
    box centre, a sideways lean turning it) follows the tilt and predicts the coming 400 ms of
    lateral acceleration."""
    from dronecast.configs import SensorConfig
    from dronecast.synth.flight import Camera, FlightConfig, flight_boxes, simulate_flights
    from dronecast.synth.sensor import recording_events

    cfg, cam, rng = FlightConfig(), Camera(), np.random.default_rng(0)
    flight = simulate_flights(1, 20.0, rng, cfg)
    x, y, _, t = recording_events([(flight, 0, np.ones(len(flight.t_s), bool))], 20.0, rng,
                                  SensorConfig(noise_rate_hz=0.0))
    boxes = flight_boxes(flight, cfg, cam)[0]
    rows = []
    for k in range(300, len(flight.t_s) - 300, 15):
        a, b = np.searchsorted(t, [flight.t_s[k] * 1e6 - 10_000, flight.t_s[k] * 1e6])
        if b - a < 50:
            continue
        dx = x[a:b] - (boxes[k, 0] + boxes[k, 2]) / 2
        dy = y[a:b] - (boxes[k, 1] + boxes[k, 3]) / 2
        layout = np.mean(dx * dy) / np.mean(dx * dx)
        rows.append((layout, np.tan(flight.tilt_rad[0, k, 0]), flight.acc_m_s2[0, k : k + 120, 0].mean()))
    rows = np.array(rows)
    assert len(rows) > 100
    assert np.corrcoef(rows[:, 0], rows[:, 1])[0, 1] > 0.8
    assert np.corrcoef(rows[:, 0], rows[:, 2])[0, 1] > 0.6


def test_synthetic_evt3_across_a_clock_wrap_decodes_the_same_with_the_evt3_package(tmp_path):
    """A recording longer than the 24-bit clock's 16.8 s wrap: the evt3 package (an independent
    decoder) reads exactly the events ours reads."""
    evt3 = pytest.importorskip("evt3")

    root = write_synthetic_fred(tmp_path / "fred", SynthConfig(recordings=1, duration_s=18.0, seed=6))
    path = root / "0" / "Event" / "events.raw"
    ours = decode_evt3(path)
    assert ours.t_us[-1] > 1 << 24  # the stream crosses a wrap
    theirs = evt3.decode_file(str(path))
    for a, b in ((ours.t_us, theirs.t), (ours.x, theirs.x), (ours.y, theirs.y), (ours.p, theirs.p)):
        assert np.array_equal(np.asarray(a, np.int64), np.asarray(b, np.int64))


def test_a_near_drone_is_rate_limited_evenly_not_cut_off():
    """A drone 1.3 m away gives far more rotor events than the rate limit: each second keeps about
    the limit's worth (refractory aside, never more), from the first second to the last; before the
    limit existed, a fixed buffer silently ended its events halfway through the recording."""
    from dronecast.configs import SensorConfig
    from dronecast.synth.flight import FlightConfig, simulate_flights
    from dronecast.synth.sensor import recording_events

    rng = np.random.default_rng(1)
    flight = simulate_flights(1, 6.0, rng, FlightConfig())
    flight.pos_m[..., :2] = 0.0  # in the middle of the view
    flight.pos_m[..., 2] = 1.3
    limit = 50_000
    *_, t = recording_events([(flight, 0, np.ones(len(flight.t_s), bool))], 6.0, rng,
                             SensorConfig(noise_rate_hz=0.0, drone_event_rate_limit_hz=limit))
    per_second = np.bincount(t // 1_000_000, minlength=6)
    assert per_second.max() <= limit
    assert per_second.min() >= 0.6 * limit
    # unlimited, the same flight gives several times as many: the limit is what binds
    x2, *_ = recording_events([(flight, 0, np.ones(len(flight.t_s), bool))], 1.0, np.random.default_rng(1),
                              SensorConfig(noise_rate_hz=0.0, drone_event_rate_limit_hz=1e9))
    assert len(x2) > 3 * limit
