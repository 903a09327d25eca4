"""The box filters' predictive standard deviations against the full-state oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA
from dronecast.filters.predictive import kalman_forecast_std
from helpers import random_windows, sample_window_tensors
from kalman_oracle import filter_full, forecast_covariance_full


def _oracle_cov(hb, ht, ft, params):
    """The oracle's covariance at each lead, rolled on the window's label grid (its median history
    step) up to the lead, one lead at a time: what the filter's clock gives whatever else is asked."""
    _, P = filter_full(hb, ht, params)
    lead = (ft - ht[:, -1:]).numpy()
    out = torch.empty(*lead.shape, 4, 4, dtype=P.dtype)
    for i in range(lead.shape[0]):
        period = float(np.median(np.diff(ht[i].numpy())))
        for k in range(lead.shape[1]):
            whole = int(np.floor(lead[i, k] / period + 1e-6))
            path = [period * (j + 1) for j in range(whole)]
            if lead[i, k] - whole * period > 1e-6 * period or not path:
                path.append(lead[i, k])
            out[i, k] = forecast_covariance_full(P[i : i + 1], torch.tensor([path], dtype=P.dtype), params)[0, -1]
    return out


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
@pytest.mark.parametrize("shared_steps", [True, False], ids=["shared-dt", "per-window-dt"])
def test_std_equals_oracle_covariance(params, shared_steps):
    hb, ht, ft = random_windows(60, seed=3, shared_steps=shared_steps)
    if not shared_steps:  # uneven future steps too
        ft = ft * (1 + 0.3 * torch.rand(ft.shape[0], 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1)))
    cov = _oracle_cov(hb, ht, ft, params)
    std = kalman_forecast_std(ht, ft, params)
    np.testing.assert_allclose(std, torch.diagonal(cov, dim1=-2, dim2=-1).sqrt(), rtol=1e-10, atol=0)
    # the diagonal representation loses nothing: the oracle's channels are uncorrelated
    off = cov - torch.diag_embed(torch.diagonal(cov, dim1=-2, dim2=-1))
    assert float(off.abs().max()) == 0.0


@pytest.mark.parametrize("rec", [0, 132])
def test_std_on_real_windows(sample, rec):
    hb, ht, ft, _ = sample_window_tensors(sample, rec)
    std = kalman_forecast_std(ht, ft, FRED_PAPER_CV)
    cov = _oracle_cov(hb, ht, ft, FRED_PAPER_CV)
    np.testing.assert_allclose(std, torch.diagonal(cov, dim1=-2, dim2=-1).sqrt(), rtol=1e-10, atol=0)
    assert (std.diff(dim=1) > 0).all()  # uncertainty grows with the lead time


def test_std_hand_case():
    """One step of 1 s after a single box: P = diag(ip², iv²) updated by z, then F P Fᵀ + Q, plus r²."""
    p = FRED_PAPER_CV
    v = p.values()
    ip, iv, r = v["initial_pos_std"], v["initial_vel_std"], v["measurement_pos_std"]
    qp = v["process_pos_std"]
    k = ip**2 / (ip**2 + r**2)
    p00 = (1 - k) ** 2 * ip**2 + k**2 * r**2
    expected = np.sqrt(p00 + iv**2 + qp**2 + r**2)  # Δt = 1: P00 + 2·P01 + P11 + q_p², P01 = 0
    one = torch.ones(1, 1, dtype=torch.float64)
    std = kalman_forecast_std(torch.zeros(1, 1, dtype=torch.float64), one, p, default_period_s=1.0)
    assert float(std[0, 0, 0]) == pytest.approx(expected, rel=1e-12)
    # two label periods: P00 + 2 P01 + P11 + q_p² after the first, P01 = iv², P11 = iv² + q_v²
    qv = v["process_vel_std"]
    two = np.sqrt(p00 + 4 * iv**2 + 2 * qp**2 + qv**2 + r**2)
    for leads in ([2.0], [1.0, 2.0], [0.5, 2.0]):
        std = kalman_forecast_std(torch.zeros(1, 1, dtype=torch.float64), torch.tensor([leads], dtype=torch.float64),
                                  p, default_period_s=1.0)
        assert float(std[0, -1, 0]) == pytest.approx(two, rel=1e-12)


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
def test_std_does_not_depend_on_the_other_leads_asked(sample, params):
    """A lead's spread is the same asked alone, with another lead, or on the whole label grid
    (it used to be 358.9 / 273.9 / 210.5 px for x1 at 0.4 s)."""
    _, ht, ft, _ = sample_window_tensors(sample, 0)
    ht, grid = ht[:50], ft[:50]
    lead = grid - ht[:, -1:]
    at = {k: kalman_forecast_std(ht, ht[:, -1:] + lead[:, [k]], params)[:, 0] for k in (5, 11, 23)}
    full = kalman_forecast_std(ht, grid, params)
    pair = kalman_forecast_std(ht, ht[:, -1:] + lead[:, [5, 11]], params)
    off_grid = kalman_forecast_std(ht, ht[:, -1:] + torch.cat([lead[:, [5]] * 0.77, lead[:, [11]]], 1), params)
    for k in (5, 11, 23):
        np.testing.assert_allclose(at[k], full[:, k], rtol=1e-12)
    np.testing.assert_allclose(pair[:, 1], at[11], rtol=1e-12)
    np.testing.assert_allclose(off_grid[:, 1], at[11], rtol=1e-12)
