"""The box filters' predictive standard deviations against the full-state oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.filters.oracle import filter_full, forecast_covariance_full
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA
from dronecast.filters.predictive import kalman_forecast_std
from test_kalman import _random_windows, _real


def _oracle_cov(hb, ht, ft, params):
    _, P = filter_full(hb, ht, params)
    return forecast_covariance_full(P, ft - ht[:, -1:], params)


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
@pytest.mark.parametrize("shared_steps", [True, False], ids=["shared-dt", "per-window-dt"])
def test_std_equals_oracle_covariance(params, shared_steps):
    hb, ht, ft = _random_windows(60, seed=3, shared_steps=shared_steps)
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
    hb, ht, ft, _ = _real(sample, rec)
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
    std = kalman_forecast_std(torch.zeros(1, 1, dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64), p)
    assert float(std[0, 0, 0]) == pytest.approx(expected, rel=1e-12)
