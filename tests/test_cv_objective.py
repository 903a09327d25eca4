from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.filters.kalman import forecast_states
from dronecast.filters.objective import cv_forecast_objective
from dronecast.metrics.accuracy import kalman_objective


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_value_and_gradient_equal_torch_expression(seed):
    g = torch.Generator().manual_seed(seed)
    n, t = 300, 24
    pos = torch.rand(n, 4, generator=g, dtype=torch.float64) * torch.tensor([1.1, 1.1, 0.2, 0.2]) - 0.02
    vel = 0.8 * torch.randn(n, 4, generator=g, dtype=torch.float64)  # many forecasts leave [0, 1]
    state = torch.stack([pos.clamp(0, 1), vel], -1)
    ft = 0.033333 * torch.arange(1, t + 1, dtype=torch.float64).expand(n, t)
    truth = forecast_states(state, ft) + 0.02 * torch.randn(n, t, 4, generator=g, dtype=torch.float64)
    truth[..., 2:] = truth[..., 2:].abs()
    a = state.clone().requires_grad_(True)
    b = state.clone().requires_grad_(True)
    ref = kalman_objective(forecast_states(a, ft), truth)
    ours = cv_forecast_objective(b, ft, truth)
    assert ours.item() == pytest.approx(ref.item(), rel=1e-12)
    ref.backward()
    ours.backward()
    np.testing.assert_allclose(b.grad, a.grad, rtol=1e-9, atol=1e-12)
    assert (forecast_states(state, ft) == 1).any()  # the clamp was exercised
