from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.filters.kalman import filter_history, kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA, KalmanParams
from helpers import random_windows, sample_window_tensors
from kalman_oracle import filter_history_full, forecast_full
from reference import kalman_forecast_reference

PRESETS = [FRED_PAPER_CV, FRED_SAMPLE_CA]


def _oracle(hb, ht, ft, params):
    return forecast_full(filter_history_full(hb, ht, params), ft - ht[:, -1:], params.order)


@pytest.mark.parametrize("params", PRESETS, ids=lambda p: p.model)
@pytest.mark.parametrize("rec", [0, 132])
def test_fast_equals_full_filter_on_real_windows(sample, params, rec):
    hb, ht, ft, _ = sample_window_tensors(sample, rec)
    np.testing.assert_allclose(kalman_forecast(hb, ht, ft, params), _oracle(hb, ht, ft, params), rtol=0, atol=1e-9)


@pytest.mark.parametrize("params", PRESETS, ids=lambda p: p.model)
@pytest.mark.parametrize("shared_steps", [True, False], ids=["shared-dt", "per-window-dt"])
def test_fast_equals_full_filter_with_clamping(params, shared_steps):
    hb, ht, ft = random_windows(400, seed=1, shared_steps=shared_steps)
    fast = kalman_forecast(hb, ht, ft, params)
    np.testing.assert_allclose(fast, _oracle(hb, ht, ft, params), rtol=0, atol=1e-9)
    state = filter_history(hb, ht, params)
    full = filter_history_full(hb, ht, params).reshape(len(hb), params.order, 4).transpose(1, 2)
    np.testing.assert_allclose(state, full, rtol=0, atol=1e-9)
    # the clamp really bound: filtered positions sit exactly on the border for some windows
    assert ((state[..., 0] == 0) | (state[..., 0] == 1)).any()


@pytest.mark.parametrize("params", PRESETS, ids=lambda p: p.model)
def test_gradients_equal_full_filter(params):
    hb, ht, ft = random_windows(200, seed=2)
    target = torch.rand(200, 24, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    grads = []
    for fast in (True, False):
        log_std = params.log_std().requires_grad_(True)
        if fast:
            pred = kalman_forecast(hb, ht, ft, params, log_std)
        else:
            pred = forecast_full(filter_history_full(hb, ht, params, log_std), ft, params.order)
        ((pred - target) ** 2).sum().backward()
        grads.append(log_std.grad)
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-9, atol=1e-12)


def _filterpy_forecast(boxes, t_s, future_t_s, p: KalmanParams):
    filterpy_kalman = pytest.importorskip("filterpy.kalman")  # the independent reference (test extra)
    v = p.values()
    acc = p.model == "ca"
    dim = 12 if acc else 8
    kf = filterpy_kalman.KalmanFilter(dim_x=dim, dim_z=4)
    init = [v["initial_pos_std"]] * 2 + [v["initial_size_std"]] * 2 + [v["initial_vel_std"]] * 4
    q = [v["process_pos_std"]] * 2 + [v["process_size_std"]] * 2 + [v["process_vel_std"]] * 2 \
        + [v["process_size_vel_std"]] * 2
    if acc:
        init += [v["initial_acc_std"]] * 4
        q += [v["process_acc_std"]] * 4
    kf.x = np.zeros((dim, 1))
    kf.x[:4, 0] = boxes[0]
    kf.P = np.diag(np.square(init))
    kf.H = np.hstack([np.eye(4), np.zeros((4, dim - 4))])
    kf.R = np.diag(np.square([v["measurement_pos_std"]] * 2 + [v["measurement_size_std"]] * 2))

    def set_dt(dt):
        F = np.eye(dim)
        F[:4, 4:8] = dt * np.eye(4)
        if acc:
            F[4:8, 8:12] = dt * np.eye(4)
            F[:4, 8:12] = dt * dt / 2 * np.eye(4)
        kf.F = F
        s = np.ones(dim)
        s[:4] = dt
        kf.Q = np.diag((np.array(q) * s) ** 2)

    for j in range(len(boxes)):
        if j:
            set_dt(t_s[j] - t_s[j - 1])
            kf.predict()
        kf.update(boxes[j].reshape(4, 1))
        kf.x[:4] = np.clip(kf.x[:4], 0, 1)
    out, prev = [], t_s[-1]
    for t in future_t_s:
        set_dt(t - prev)
        prev = t
        kf.predict()
        kf.x[:4] = np.clip(kf.x[:4], 0, 1)
        out.append(kf.x[:4, 0].copy())
    return np.array(out)


@pytest.mark.parametrize("params", PRESETS, ids=lambda p: p.model)
def test_matches_filterpy(sample, params):
    hb, ht, ft, _ = sample_window_tensors(sample, 0)
    rb, rt, rf = random_windows(30, seed=3)
    hb, ht, ft = torch.cat([hb[::40], rb]), torch.cat([ht[::40], rt]), torch.cat([ft[::40], rf])
    fast = kalman_forecast(hb, ht, ft, params).numpy()
    for i in range(len(hb)):
        ref = _filterpy_forecast(hb[i].numpy(), ht[i].numpy(), ft[i].numpy(), params)
        np.testing.assert_allclose(fast[i], ref, rtol=0, atol=1e-9)
        ours = kalman_forecast_reference(hb[i].numpy(), ht[i].numpy(), ft[i].numpy(), params.values(),
                                         acc=params.model == "ca")
        np.testing.assert_allclose(fast[i], ours, rtol=0, atol=1e-9)


def test_two_box_history_by_hand():
    """CV gains of one channel written out: update, predict over dt, update, extrapolate."""
    p = FRED_PAPER_CV.values()
    sp, sv, qp, r = p["initial_pos_std"], p["initial_vel_std"], p["process_pos_std"], p["measurement_pos_std"]
    z0, z1, dt, t = 0.40, 0.41, 0.033333, 0.5
    p00 = sp**2 * r**2 / (sp**2 + r**2)  # after the first update
    pp00 = p00 + dt**2 * sv**2 + (qp * dt) ** 2
    pp01 = dt * sv**2
    s = pp00 + r**2
    pos = z0 + pp00 / s * (z1 - z0)
    vel = pp01 / s * (z1 - z0)
    hb = torch.tensor([[[z0, 0.5, 0.1, 0.1], [z1, 0.5, 0.1, 0.1]]], dtype=torch.float64)
    ht = torch.tensor([[-dt, 0.0]], dtype=torch.float64)
    out = kalman_forecast(hb, ht, torch.tensor([[t]], dtype=torch.float64), FRED_PAPER_CV)
    assert float(out[0, 0, 0]) == pytest.approx(pos + vel * t, rel=1e-12)
    assert out[0, 0, 1:].tolist() == pytest.approx([0.5, 0.1, 0.1], abs=1e-15)


def test_constant_boxes_stay_put():
    hb = torch.full((3, 13, 4), 0.25, dtype=torch.float64)
    ht = (torch.arange(13, dtype=torch.float64) - 12).expand(3, 13) * 0.033333
    ft = 0.033333 * torch.arange(1, 25, dtype=torch.float64).expand(3, 24)
    for params in PRESETS:
        np.testing.assert_allclose(kalman_forecast(hb, ht, ft, params), 0.25, rtol=0, atol=1e-14)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_kernel_equals_torch_path(sample, dtype):
    """Without gradients CV windows on one grid take the numba kernel; with log_std given, the torch path."""
    hb, ht, ft, _ = sample_window_tensors(sample, 0)
    rb, rt, rf = random_windows(300, seed=4)
    hb, ht, ft = (torch.cat(p).to(dtype) for p in ((hb, rb), (ht, rt), (ft, rf)))
    fused = kalman_forecast(hb, ht, ft, FRED_PAPER_CV)
    torch_path = kalman_forecast(hb, ht, ft, FRED_PAPER_CV, FRED_PAPER_CV.log_std(dtype))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(fused, torch_path, rtol=0, atol=tol)
    assert ((fused == 0) | (fused == 1)).any()  # clamped windows included


@pytest.mark.parametrize("params", PRESETS, ids=lambda p: p.model)
def test_explicit_noise_is_honoured_without_gradients(sample, params):
    """An explicit log_std wins over params on every path, also under no_grad (the fused kernel once
    ignored it there and forecast with the default parameters)."""
    hb, ht, ft, _ = sample_window_tensors(sample, 132)
    other_log_std = params.log_std() + torch.linspace(-1.0, 1.0, len(params.names), dtype=torch.float64)
    other = KalmanParams.from_log_std(params.model, other_log_std)
    expected = _oracle(hb, ht, ft, other)
    with torch.no_grad():
        got = kalman_forecast(hb, ht, ft, params, other_log_std)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    assert not np.allclose(got, _oracle(hb, ht, ft, params), atol=1e-6)  # the override changes the forecast
