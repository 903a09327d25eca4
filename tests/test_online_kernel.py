"""The per-window numba filter against the batched torch filter and its predictive std."""

from __future__ import annotations

import numpy as np
import pytest

from dronecast.errors import DronecastError
from dronecast.filters.incremental import filter_forecast_windows
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA
from dronecast.filters.predictive import kalman_forecast_std
from helpers import random_windows, sample_window_tensors


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
@pytest.mark.parametrize("shared_steps", [True, False], ids=["shared-dt", "per-window-dt"])
def test_kernel_equals_the_batched_filter(params, shared_steps):
    hb, ht, ft = random_windows(300, seed=5, shared_steps=shared_steps)  # some cross the border: clamps bind
    mean, std = filter_forecast_windows(hb.numpy(), np.full(len(hb), hb.shape[1]), ht.numpy(),
                                        (ft - ht[:, -1:]).numpy(), params)
    np.testing.assert_allclose(mean, kalman_forecast(hb, ht, ft, params), rtol=0, atol=1e-9)
    np.testing.assert_allclose(std, kalman_forecast_std(ht, ft, params), rtol=1e-10)


def test_shorter_histories_are_the_last_boxes_alone(sample):
    hb, ht, ft, _ = sample_window_tensors(sample, 0)
    hb, ht, ft = hb[:50], ht[:50], ft[:50]
    count = np.random.default_rng(0).integers(1, hb.shape[1] + 1, len(hb))
    padded = hb.numpy().copy()
    for i, c in enumerate(count):
        padded[i, : hb.shape[1] - c] = 7.0  # garbage before the history: must be ignored
    mean, std = filter_forecast_windows(padded, count, ht.numpy(), (ft - ht[:, -1:]).numpy(), FRED_PAPER_CV)
    for i, c in enumerate(count):
        ref = kalman_forecast(hb[i : i + 1, -c:], ht[i : i + 1, -c:], ft[i : i + 1], FRED_PAPER_CV)
        np.testing.assert_allclose(mean[i], ref[0], atol=1e-9)
        np.testing.assert_allclose(std[i], kalman_forecast_std(ht[i : i + 1, -c:], ft[i : i + 1], FRED_PAPER_CV)[0],
                                   rtol=1e-10)


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
def test_kernel_spread_off_the_grid_and_whatever_else_is_asked(params):
    import torch

    hb, ht, ft = random_windows(80, seed=7, shared_steps=False)
    ft = ft * (1 + 0.3 * torch.rand(ft.shape[0], 1, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
    lead = (ft - ht[:, -1:]).numpy()
    full = np.full(len(hb), hb.shape[1])
    _, std = filter_forecast_windows(hb.numpy(), full, ht.numpy(), lead, params)
    np.testing.assert_allclose(std, kalman_forecast_std(ht, ft, params), rtol=1e-10)  # the oracle-checked path
    for cols in ([11], [23, 11], [0, 11, 5]):  # alone, after a later lead, among others
        _, some = filter_forecast_windows(hb.numpy(), full, ht.numpy(), np.ascontiguousarray(lead[:, cols]), params)
        np.testing.assert_allclose(some, std[:, cols], rtol=1e-12)


@pytest.mark.parametrize("method", ["cv", "ca", "last_four"])
def test_a_box_forecasters_one_call_forecast_equals_the_batched_references(sample, method):
    """50 real FRED windows as 50 live tracks of one forecaster, each holding only its last 1 to 13 boxes,
    forecast together (and one alone) from each last box and from a later ``now_s``: corners and their std
    as the batched torch filter (:func:`kalman_forecast`, :func:`kalman_forecast_std`) or the last-four line
    (a lone box held) give them, converted by ``boxes.py``."""
    import torch

    from dronecast.boxes import corner_std, in_pixels, to_corners
    from dronecast.deploy.online import Forecaster
    from dronecast.filters.extrapolate import last_four_forecast

    params = {"cv": FRED_PAPER_CV, "ca": FRED_SAMPLE_CA, "last_four": FRED_PAPER_CV}[method]
    hb, ht, _, _ = sample_window_tensors(sample, 0)
    pick = np.random.default_rng(1).choice(len(hb), 50, replace=False)
    hb, ht = hb[pick], ht[pick]
    count = np.random.default_rng(2).integers(1, hb.shape[1] + 1, len(hb))
    count[:4] = [1, 2, 3, 4]
    f = Forecaster(method, params if method != "last_four" else "fred-paper")
    corners = in_pixels(to_corners(hb), (1280, 720)).numpy()
    last_s = 2.0 + 0.001 * np.arange(len(hb))  # each track on its own times
    for i, c in enumerate(count):
        for j in range(hb.shape[1] - c, hb.shape[1]):
            f.update(i, float(last_s[i] + ht[i, j]), tuple(corners[i, j].tolist()))
    horizons = [0.1, 0.4, 0.8]
    for now_s in (None, 2.1):
        got = f.predict_all(horizons, now_s)
        alone = f.predict(7, horizons, now_s)
        for i, c in enumerate(count):
            lead = torch.tensor(horizons, dtype=torch.float64)[None] + (0.0 if now_s is None else now_s - last_s[i])
            past_b, past_t = hb[i : i + 1, -c:], ht[i : i + 1, -c:]
            if method == "last_four":
                mean = past_b[:, -1:].expand(1, 3, 4) if c == 1 else last_four_forecast(
                    past_b, past_t, lead, points=min(int(c), 4))
                std = None
            else:
                mean = kalman_forecast(past_b, past_t, lead, params)
                std = corner_std(kalman_forecast_std(past_t, lead, params)).numpy()[0] * np.array([1280, 720] * 2)
            np.testing.assert_allclose(got[i].boxes_xyxy_px, in_pixels(to_corners(mean), (1280, 720))[0],
                                       rtol=0, atol=1e-6)
            np.testing.assert_allclose(got[i].t_s, (last_s[i] if now_s is None else now_s) + np.array(horizons),
                                       rtol=0, atol=1e-12)
            assert (got[i].std_px is None) == (std is None) and got[i].method == method
            if std is not None:
                np.testing.assert_allclose(got[i].std_px, std, rtol=1e-9)
        np.testing.assert_array_equal(alone.boxes_xyxy_px, got[7].boxes_xyxy_px)
    with pytest.raises(DronecastError, match="after each track's last box"):
        f.predict_all(horizons, now_s=1.0)
