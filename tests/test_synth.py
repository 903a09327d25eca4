from __future__ import annotations

import numpy as np

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.layout import read_split_list
from dronecast.synth.flight import FlightConfig, simulate_flights
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import WindowConfig


def test_deterministic_and_readable(tmp_path):
    cfg = SynthConfig(recordings=4, duration_s=20.0, seed=7, events=False)
    a = write_synthetic_fred(tmp_path / "a", cfg)
    b = write_synthetic_fred(tmp_path / "b", cfg)
    for rec in range(4):
        text = (a / str(rec) / "coordinates.txt").read_text()
        assert text == (b / str(rec) / "coordinates.txt").read_text()
        ann = read_coordinates(a / str(rec) / "coordinates.txt")
        assert len(ann) >= WindowConfig().length and (ann.track_id >= 1).all()  # a drone is kept for >= 1 window
        assert len(text.splitlines()[0].split(",")) == 5  # time: x1, y1, x2, y2, id
    train, test = read_split_list(a, "canonical", "train"), read_split_list(a, "canonical", "test")
    assert sorted(train + test) == [0, 1, 2, 3] and len(test) == 1


def test_tilt_leads_acceleration():
    """The tilt seen now predicts the coming 400 ms of acceleration better than the acceleration of
    the past 400 ms does (the best a box history could reveal): the attitude leads the motion."""
    cfg = FlightConfig()
    f = simulate_flights(8, 30.0, np.random.default_rng(0), cfg)
    ax = f.acc_m_s2[:, :, 0]
    tilt = 9.81 * np.tan(f.tilt_rad[:, :, 0])
    w = int(0.4 / cfg.step_s)
    at = np.arange(w, ax.shape[1] - w, 10)
    future = np.stack([ax[:, i + 1 : i + 1 + w].mean(1) for i in at], 1).ravel()
    past = np.stack([ax[:, i - w : i].mean(1) for i in at], 1).ravel()
    now = tilt[:, at].ravel()
    tilt_corr = np.corrcoef(now, future)[0, 1]
    past_corr = np.corrcoef(past, future)[0, 1]
    assert tilt_corr > 0.8 and tilt_corr > past_corr + 0.05


def test_default_generator_behaves_like_fred_where_table1_depends_on_it(tmp_path):
    """The targets of the calibrated default generator (issue 9) on its test split, with the
    preset filters: the paper's full-FRED ratios (CA ≈ CV, last-four a little worse than CV), FRED's
    motion-prior predictability and CV error size."""
    from dronecast.diagnostics.realism import motion_statistics
    from dronecast.filters.params import load_kalman_params
    from dronecast.windows import SplitConfig, split_windows

    # the default generator, 32 recordings so that its test split holds 8 (4 vary too much: see docs/synthetic.md)
    root = write_synthetic_fred(tmp_path / "s", SynthConfig(recordings=32, events=False))
    windows, _ = split_windows(root, "test", SplitConfig(train_cap=None, train_eval_cap=None))
    stats, _ = motion_statistics(windows, load_kalman_params("fred-paper"))
    assert 0.93 <= stats["ca_over_cv@0.8"] <= 1.06
    assert 1.03 <= stats["last_four_over_cv@0.4"] <= 1.15
    assert 0.12 <= stats["motion_prior_r2"] <= 0.35
    assert 0.10 <= stats["motion_prior_abs_rho"] <= 0.20
    assert 20.0 <= stats["cv_ade_center_px@0.8"] <= 60.0
