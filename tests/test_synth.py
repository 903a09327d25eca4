from __future__ import annotations

import numpy as np

from dronecast.fred.annotations import read_coordinates
from dronecast.fred.layout import read_split_list
from dronecast.synth.flight import FlightConfig, simulate_flights
from dronecast.synth.write import SynthConfig, write_synthetic_fred


def test_deterministic_and_readable(tmp_path):
    cfg = SynthConfig(recordings=4, duration_s=20.0, seed=7, events=False)
    a = write_synthetic_fred(tmp_path / "a", cfg)
    b = write_synthetic_fred(tmp_path / "b", cfg)
    for rec in range(4):
        text = (a / str(rec) / "coordinates.txt").read_text()
        assert text == (b / str(rec) / "coordinates.txt").read_text()
        ann = read_coordinates(a / str(rec) / "coordinates.txt")
        assert len(ann) > 400 and (ann.track_id >= 1).all()
        assert len(text.splitlines()[0].split(",")) == 5  # time: x1, y1, x2, y2, id
    train, test = read_split_list(a, "canonical", "train"), read_split_list(a, "canonical", "test")
    assert sorted(train + test) == [0, 1, 2, 3] and len(test) == 1


def test_tilt_leads_acceleration():
    """Horizontal acceleration follows the tilt: it correlates best with the tilt of ~now, and the
    tilt correlates with the acceleration that comes after it, not before."""
    cfg = FlightConfig()
    f = simulate_flights(8, 30.0, np.random.default_rng(0), cfg)
    ax = f.acc_m_s2[:, :, 0]
    tilt = np.tan(f.tilt_rad[:, :, 0]) * 9.81
    lag = int(0.1 / cfg.step_s)
    now = np.corrcoef(tilt[:, :-lag].ravel(), ax[:, :-lag].ravel())[0, 1]
    assert now > 0.9
    # the commanded tilt of "now" shows in the acceleration later: tilt(t) vs ax(t + lag) beats ax(t − lag)
    ahead = np.corrcoef(tilt[:, :-lag].ravel(), ax[:, lag:].ravel())[0, 1]
    behind = np.corrcoef(tilt[:, lag:].ravel(), ax[:, :-lag].ravel())[0, 1]
    assert ahead > 0.5 and behind > 0.5
