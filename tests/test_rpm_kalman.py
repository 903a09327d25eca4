"""The RPM-modulated centre Kalman filter against a plain 4-state NumPy filter, and its modulation by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.constants import LABEL_PERIOD_S
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.filters.rpm_kalman import (
    CENTRE_START,
    centre_forecast,
    centre_forecast_std,
    filter_centres,
    rpm_modulation,
)

PRESET_CV = FRED_PAPER_CV.values()


def reference_centre_filter(boxes, t_s, params, alpha):
    """Textbook 4-state Kalman filter [cx, cy, vx, vy] with full matrices (one window)."""
    return reference_centre_covariance(boxes, t_s, params, alpha)[0]


def reference_centre_covariance(boxes, t_s, params, alpha):
    """The reference filter's state and covariance P [4,4] after the last box."""
    ip, iv, qp, qv, rp, rv = (params.initial_pos_std, params.initial_vel_std, params.process_pos_std,
                              params.process_vel_std, params.measurement_pos_std, params.measurement_vel_std)
    c = boxes[:, :2]
    x = np.array([c[0, 0], c[0, 1], 0.0, 0.0])
    P = np.diag([ip**2, ip**2, iv**2, iv**2])
    H0, R0 = np.hstack([np.eye(2), np.zeros((2, 2))]), np.eye(2) * rp**2
    K = P @ H0.T @ np.linalg.inv(H0 @ P @ H0.T + R0)
    x = x + K @ (c[0] - H0 @ x)
    P = (np.eye(4) - K @ H0) @ P @ (np.eye(4) - K @ H0).T + K @ R0 @ K.T
    R = np.diag([rp**2, rp**2, rv**2, rv**2])
    for k in range(1, len(c)):
        dt = t_s[k] - t_s[k - 1]
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Q = np.diag([(qp * dt) ** 2, (qp * dt) ** 2, alpha[k] * qv**2, alpha[k] * qv**2])
        x, P = F @ x, F @ P @ F.T + Q
        z = np.concatenate([c[k], (c[k] - c[k - 1]) / dt])
        K = P @ np.linalg.inv(P + R)
        x = x + K @ (z - x)
        P = (np.eye(4) - K) @ P @ (np.eye(4) - K).T + K @ R @ K.T
    return x, P


def test_forecast_std_equals_the_reference_covariance_rolled_forward():
    rng = np.random.default_rng(4)
    n, s = 4, 13
    t = np.cumsum(rng.uniform(0.02, 0.05, (n, s)), 1)
    t -= t[:, -1:]
    boxes = np.concatenate([0.5 + rng.normal(0, 0.01, (n, s, 2)), np.full((n, s, 2), 0.05)], -1)
    alpha = rng.uniform(0.5, 3.0, (n, s))
    ft = np.cumsum(rng.uniform(0.02, 0.05, (n, 6)), 1)
    p = CENTRE_START
    std = centre_forecast_std(*(torch.from_numpy(a) for a in (boxes, t, ft)), p, torch.from_numpy(alpha)).numpy()
    assert np.isnan(std[..., 2:]).all()  # the size is held, not modelled
    for i in range(n):
        P = reference_centre_covariance(boxes[i], t[i], p, alpha[i])[1]
        prev = 0.0
        for k in range(ft.shape[1]):
            dt, prev = ft[i, k] - prev, ft[i, k]
            F = np.eye(4)
            F[0, 2] = F[1, 3] = dt
            P = F @ P @ F.T + np.diag([(p.process_pos_std * dt) ** 2] * 2 + [p.process_vel_std**2] * 2)
            np.testing.assert_allclose(std[i, k, :2], np.sqrt(np.diag(P)[:2] + p.measurement_pos_std**2), rtol=1e-9)


def test_filter_equals_the_reference_with_and_without_modulation():
    rng = np.random.default_rng(0)
    n, s = 6, 13
    t = np.cumsum(rng.uniform(0.02, 0.05, (n, s)), 1)
    t -= t[:, -1:]
    boxes = np.concatenate([0.5 + 0.1 * t[..., None] * rng.normal(size=(n, 1, 2)) + rng.normal(0, 0.003, (n, s, 2)),
                            np.full((n, s, 2), 0.05)], -1)
    alpha = rng.uniform(0.5, 3.0, (n, s))
    for a in (alpha, np.ones((n, s))):
        ours = filter_centres(torch.from_numpy(boxes), torch.from_numpy(t), CENTRE_START, torch.from_numpy(a))
        for i in range(n):
            ref = reference_centre_filter(boxes[i], t[i], CENTRE_START, a[i])
            np.testing.assert_allclose(ours[i].numpy().T.ravel(), ref, rtol=1e-9, atol=1e-12)
    # α = 1 is the plain filter
    plain = filter_centres(torch.from_numpy(boxes), torch.from_numpy(t), CENTRE_START)
    ones = filter_centres(torch.from_numpy(boxes), torch.from_numpy(t), CENTRE_START, torch.ones(n, s, dtype=torch.float64))
    assert torch.equal(plain, ones)


def test_forecast_rolls_the_centre_and_holds_the_size():
    # boxes moving at a constant 0.3 /s in x: the filter's velocity follows, the size is the last box's
    t = (np.arange(13) - 12) * LABEL_PERIOD_S
    boxes = np.stack([0.5 + 0.3 * t, np.full(13, 0.4), np.linspace(0.05, 0.06, 13), np.full(13, 0.03)], 1)[None]
    ft = np.arange(1, 25)[None] * LABEL_PERIOD_S
    out = centre_forecast(torch.from_numpy(boxes), torch.from_numpy(t[None]), torch.from_numpy(ft), CENTRE_START)
    x = filter_centres(torch.from_numpy(boxes), torch.from_numpy(t[None]), CENTRE_START)[0]
    np.testing.assert_allclose(out[0, :, 0].numpy(), (x[0, 0] + x[0, 1] * torch.from_numpy(ft[0])).numpy())
    np.testing.assert_allclose(out[0, :, 2:], np.broadcast_to([0.06, 0.03], (24, 2)))
    assert abs(float(x[0, 1]) - 0.3) < 0.01  # a clean constant velocity is measured directly


def test_modulation_by_hand():
    t = np.array([[-2, -1, 0]]) * LABEL_PERIOD_S
    rpm = np.array([[6000.0, 6600.0, 5400.0]])  # median 6000: r = 0, 0.1, -0.1; ṙ = 0.1, -0.2
    alpha = rpm_modulation(rpm, t).numpy()
    np.testing.assert_allclose(alpha, [[1.0, 1 + 0.2 + 0.1, max(0.5, 1 - 0.2)]])
    # a missing estimate: r = 0 there and no rate into or out of it
    alpha = rpm_modulation(np.array([[6000.0, np.nan, 6600.0, 6000.0]]), (np.arange(4)[None] - 3) * LABEL_PERIOD_S)
    ref = np.nanmedian([6000, 6600, 6000])
    np.testing.assert_allclose(alpha.numpy(), [[1 + 2 * (6000 / ref - 1), 1.0, 1 + 2 * (6600 / ref - 1),
                                                max(0.5, 1 + 2 * (6000 / ref - 1))]])
    # twice the label period between two estimates: the rate is per label period
    alpha = rpm_modulation(np.array([[6000.0, 6600.0, 6000.0]]), np.array([[-3, -2, 0]]) * LABEL_PERIOD_S)
    assert alpha[0, 1] == pytest.approx(1 + 0.2 + 0.1)


def test_fit_lowers_the_objective_on_held_out_tracks(tmp_path):
    """From the CV preset's centre noise, fitting lowers J on tracks it did not fit (synthetic FRED:
    the shared real pair is one fast and one hovering recording, too unlike for a holdout)."""
    from dronecast.configs import FitConfig
    from dronecast.filters.rpm_kalman import fit_centre_kalman
    from dronecast.windows import split_windows
    from helpers import synthetic_fred

    root = synthetic_fred(tmp_path / "s", recordings=8, duration_s=30.0, events=False)
    windows, _ = split_windows(root, "train")
    params, meta = fit_centre_kalman(windows, None, config=FitConfig(max_steps=60), progress=False)
    assert meta["best_validation_j"] < meta["initial_validation_j"] - 0.1
    assert params != CENTRE_START


def test_parameter_files_hold_the_centre_sets(tmp_path):
    from dronecast.errors import DronecastError
    from dronecast.filters.params import PRESETS, load_kalman_params, save_kalman_params

    path = tmp_path / "k.json"
    save_kalman_params(path, {"centre": CENTRE_START, "cv": PRESETS["fred-paper"]["cv"]})
    loaded = load_kalman_params(path)
    assert loaded["centre"] == CENTRE_START and loaded["cv"] == PRESETS["fred-paper"]["cv"]
    path.write_text('{"rpm": {"initial_pos_std": 1.0}}')
    with pytest.raises(DronecastError, match='"rpm": missing'):
        load_kalman_params(path)


def test_fit_and_baselines_commands_on_synthetic_events(tmp_path, capsys):
    """fit-kalman --model centre rpm writes both sets (rpm reading the events); baselines --rpm scores
    the RPM row beside the plain one on the same windows, and it differs from it."""
    import json

    from dronecast.cli import main
    from helpers import synthetic_fred

    root = synthetic_fred(tmp_path / "s", workers=2, recordings=4, duration_s=8.0, seed=2)
    params = tmp_path / "k.json"
    assert main(["fit-kalman", "--data", str(root), "--model", "centre", "rpm", "--steps", "5",
                 "--out", str(params)]) == 0
    fitted = json.loads(params.read_text())
    assert {"centre", "rpm"} <= set(fitted) and fitted["meta"]["rpm"]["fit_windows"] > 0
    out = tmp_path / "b.json"
    assert main(["baselines", "--data", str(root), "--kalman-params", str(params), "--rpm", "--json", str(out)]) == 0
    assert "| Centre Kalman+RPM | Box centers+RPM |" in capsys.readouterr().out
    res = json.loads(out.read_text())["0.8"]
    assert res["rpm_kalman"]["windows"] == res["centre_kalman"]["windows"] > 0
    assert res["rpm_kalman"]["ade_center_px"] != res["centre_kalman"]["ade_center_px"]
    # a parameter file without the set says so
    (tmp_path / "cv.json").write_text(json.dumps({"cv": PRESET_CV}))
    assert main(["baselines", "--data", str(root), "--kalman-params", str(tmp_path / "cv.json"), "--rpm"]) == 2
    assert 'no "rpm" parameter set' in capsys.readouterr().err
