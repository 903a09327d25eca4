"""The box filters' own predictive uncertainty: how far the future boxes may be from the forecast.

The noise of the CV and CA filters is diagonal, so the box channels are independent filters (see
:mod:`dronecast.filters.kalman`) and the predictive covariance of a future box is diagonal too:
per channel, the filtered covariance P is rolled forward over the same steps as the state,
P ← F P Fᵀ + Q, and the box's measurement noise is added, σ² = P[0,0] + r². Like the gains, it
depends only on the times, not on the boxes, so windows on one time grid share it. The clamp of
positions to [0, 1] is ignored (it only matters at the frame border).
"""

from __future__ import annotations

import torch

from dronecast.filters.kalman import (
    _history_steps,
    _rows_shared,
    channel_filter,
    channel_noise,
    process_covariance,
    transition,
)
from dronecast.filters.params import KalmanParams


def kalman_forecast_std(history_t_s: torch.Tensor, future_t_s: torch.Tensor, params: KalmanParams,
                        log_std: torch.Tensor | None = None) -> torch.Tensor:
    """Standard deviations [N,T,4] (normalized units, channels cx, cy, w, h) of the boxes at future_t_s
    [N,T] after histories at history_t_s [N,S] (seconds, one clock), under the filter's own noise model."""
    dtype = history_t_s.dtype
    log_std = (params.log_std(dtype) if log_std is None else log_std).to(history_t_s)
    _, proc, meas = channel_noise(log_std, params.model)
    shared = _rows_shared(history_t_s) and _rows_shared(future_t_s)
    ht, ft = (history_t_s[:1], future_t_s[:1]) if shared else (history_t_s, future_t_s)
    dt_rows, group = _history_steps(ht)
    P = channel_filter(dt_rows, log_std, params.model)[1][group]  # [M,4,n,n]
    lead = ft - ht[:, -1:]
    dt = torch.diff(lead, dim=1, prepend=torch.zeros_like(lead[:, :1]))
    out = []
    for k in range(lead.shape[1]):
        F = transition(dt[:, k], params.order)[:, None]
        P = F @ P @ F.transpose(-1, -2) + process_covariance(dt[:, k], proc)
        out.append(torch.sqrt(P[..., 0, 0] + meas**2))
    std = torch.stack(out, 1) if out else torch.zeros(len(ht), 0, 4, dtype=dtype)
    return std.expand(len(history_t_s), -1, -1) if shared else std
