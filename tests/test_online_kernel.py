"""The per-window numba filter against the batched torch filter and its predictive std."""

from __future__ import annotations

import numpy as np
import pytest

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
