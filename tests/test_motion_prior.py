from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.diagnostics.motion_prior import (
    fit_constant_acceleration,
    predictability,
    prior_features,
    window_predictability,
)
from dronecast.windows import Windows, annotation_windows, split_windows
from helpers import synthetic_fred


@pytest.fixture(scope="module")
def real_windows(sample):
    return Windows.concat([annotation_windows(read_coordinates(sample / f"recordings/{r}/coordinates.txt"), r)[0]
                           for r in (0, 132)])


def test_fit_matches_polyfit(real_windows):
    c0, v0, acc = fit_constant_acceleration(real_windows)
    for i in range(0, len(real_windows), 97):
        t = np.concatenate([real_windows.history_t_s[i], real_windows.future_t_s[i]])
        for axis, scale in ((0, 1280), (1, 720)):
            c = np.concatenate([real_windows.history_boxes[i, :, axis], real_windows.future_boxes[i, :, axis]]) * scale
            quad, lin, const = np.polyfit(t, c, 2)
            assert (c0[i, axis], v0[i, axis], acc[i, axis]) == pytest.approx((const, lin, 2 * quad), rel=1e-6, abs=1e-6)


def test_predictability_against_direct_formulas():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5000, 6)) * [1, 2, 30, 40, 0.1, 50]
    y = np.column_stack([x[:, 0] * 3 + rng.normal(size=5000), rng.normal(size=5000)])
    out = predictability(x, y)
    rho = np.array([[np.corrcoef(x[:, f], y[:, t])[0, 1] for t in range(2)] for f in range(6)])
    assert out["mean_abs_rho"] == pytest.approx(np.abs(rho).mean(), rel=1e-9)
    # least squares with an intercept, computed directly (λ = 1e-3 on unit-variance features is negligible)
    design = np.column_stack([x, np.ones(5000)])
    for t in range(2):
        resid = y[:, t] - design @ np.linalg.lstsq(design, y[:, t], rcond=None)[0]
        r2 = 1 - (resid**2).sum() / ((y[:, t] - y[:, t].mean()) ** 2).sum()
        assert out["r2"][t] == pytest.approx(r2, abs=1e-6)
    assert out["r2"][0] == pytest.approx(0.9, abs=0.01)  # 9 / (9 + 1)
    assert out["mean_r2"] == pytest.approx((out["r2"][0] + max(out["r2"][1], 0)) / 2)


def test_features(real_windows):
    c0, v0, _ = fit_constant_acceleration(real_windows)
    f = prior_features(c0, v0)
    assert f.shape == (len(real_windows), 6)
    assert f[:, 4] == pytest.approx(np.hypot(c0[:, 0] / 1280 - 0.5, c0[:, 1] / 720 - 0.5))


def test_synthetic_motion_priors_are_fred_like(tmp_path, real_windows):
    root = synthetic_fred(tmp_path, recordings=12, duration_s=40.0, seed=4, events=False)
    train, _ = split_windows(root, "train-all")
    synthetic = window_predictability(train)
    real = window_predictability(real_windows)
    # FRED's train split: mean |ρ| 0.128, R² 0.244 (paper); the two real sample recordings: see docs
    assert synthetic["mean_r2"] > 0.1 and synthetic["mean_abs_rho"] > 0.05
    assert real["mean_r2"] > 0.1
