from __future__ import annotations

import numpy as np
import pytest

from dronecast.configs import FitConfig
from dronecast.errors import DronecastError
from dronecast.filters.fit import fit_kalman_noise, track_holdout
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA, KalmanParams
from dronecast.windows import split_windows
from helpers import synthetic_fred


@pytest.fixture(scope="module")
def synth_windows(tmp_path_factory):
    root = synthetic_fred(tmp_path_factory.mktemp("synth"), recordings=6, duration_s=30.0, seed=5, events=False)
    return split_windows(root, "train-all")[0]


def test_holdout_splits_whole_tracks(synth_windows):
    fit, val = track_holdout(synth_windows, 0.2, seed=0)
    assert (fit ^ val).all() and val.any()
    pairs = lambda m: set(zip(synth_windows.recording[m], synth_windows.track[m]))
    assert pairs(fit).isdisjoint(pairs(val))


@pytest.mark.parametrize("start", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=["cv", "ca"])
def test_fit_lowers_validation_objective_from_a_poor_start(synth_windows, start):
    poor = KalmanParams(**{**start.__dict__, "measurement_pos_std": 0.2, "process_vel_std": 0.005})
    config = FitConfig(max_steps=60, learning_rate=0.1, patience=60)
    result = fit_kalman_noise(synth_windows, poor, config, progress=False)
    assert result.best_validation_j < result.initial_validation_j - 1.0
    assert result.params.model == start.model
    again = fit_kalman_noise(synth_windows, poor, config, progress=False)
    assert again.params == result.params  # deterministic


def test_fit_needs_two_tracks(sample):
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.windows import annotation_windows

    win, _ = annotation_windows(read_coordinates(sample / "recordings/0/coordinates.txt"), 0)
    with pytest.raises(DronecastError, match="at least 2 tracks"):
        fit_kalman_noise(win, FRED_PAPER_CV, progress=False)
    assert np.unique(win.track).size == 1
