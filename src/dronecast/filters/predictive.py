"""The box filters' own predictive uncertainty: how far the future boxes may be from the forecast.

The noise of the CV and CA filters is diagonal, so the box channels are independent filters (see
:mod:`dronecast.filters.kalman`) and the predictive covariance of a future box is diagonal too:
per channel, the filtered covariance P is rolled forward, P ← F P Fᵀ + Q, and the box's
measurement noise is added, σ² = P[0,0] + r². Like the gains, it depends only on the times, not on
the boxes, so windows on one time grid share it. The clamp of positions to [0, 1] is ignored (it
only matters at the frame border).

The process noise enters once per prediction step (its velocity part does not scale with Δt), so
rolling straight to a lead and rolling there through intermediate times give different spreads.
The roll therefore always follows the filter's own clock: steps of the label period up to the last
grid time before the lead, then one step for the rest. The spread at a lead depends on that lead
alone, never on which other times are asked for, and on the label grid it is the filter's own.
"""

from __future__ import annotations

import torch

from dronecast.constants import LABEL_PERIOD_S
from dronecast.filters.kalman import (
    channel_filter,
    channel_noise,
    history_step_rows,
    process_covariance,
    rows_shared,
    transition,
)
from dronecast.filters.params import KalmanParams

GRID_TOLERANCE = 1e-6  # a lead within this fraction of a period of a grid time is on the grid


def history_period_s(history_t_s: torch.Tensor, default_s: float) -> torch.Tensor:
    """The label period [N] of each window: the median step of its history; ``default_s`` for a
    history of one box."""
    if history_t_s.shape[1] < 2:
        return torch.full((len(history_t_s),), default_s, dtype=history_t_s.dtype, device=history_t_s.device)
    return torch.quantile(history_t_s.diff(dim=1), 0.5, dim=1)  # the mean of the middle two for an even count


def grid_steps(lead_s: torch.Tensor, period_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For leads [N,T] and periods [N]: the whole label steps before each lead [N,T] (int64) and
    the remainder [N,T] (s, 0 on the grid)."""
    ratio = lead_s / period_s[:, None]
    steps = torch.floor(ratio + GRID_TOLERANCE).clamp_min(0)
    rest = lead_s - steps * period_s[:, None]
    rest = torch.where(rest > GRID_TOLERANCE * period_s[:, None], rest, torch.zeros_like(rest))
    return steps.long(), rest


def kalman_forecast_std(history_t_s: torch.Tensor, future_t_s: torch.Tensor, params: KalmanParams,
                        log_std: torch.Tensor | None = None, default_period_s: float = LABEL_PERIOD_S) -> torch.Tensor:
    """Standard deviations [N,T,4] (normalized units, channels cx, cy, w, h) of the boxes at future_t_s
    [N,T] after histories at history_t_s [N,S] (seconds, one clock), under the filter's own noise model,
    rolled on each window's label grid (:func:`history_period_s`, ``default_period_s`` for one box)."""
    dtype = history_t_s.dtype
    log_std = (params.log_std(dtype) if log_std is None else log_std).to(history_t_s)
    _, proc, meas = channel_noise(log_std, params.model)
    shared = rows_shared(history_t_s) and rows_shared(future_t_s)
    ht, ft = (history_t_s[:1], future_t_s[:1]) if shared else (history_t_s, future_t_s)
    dt_rows, group = history_step_rows(ht)  # the filtered covariance per distinct history clock
    P = channel_filter(dt_rows, log_std, params.model)[1]  # [G,4,n,n]
    period = history_period_s(ht, default_period_s)  # [M]
    group_period = torch.zeros(len(P), dtype=dtype, device=P.device).index_put_((group,), period)
    steps, rest = grid_steps(ft - ht[:, -1:], period)
    std = torch.empty(*ft.shape, 4, dtype=dtype, device=P.device)
    grid_F = transition(group_period, params.order)[:, None]  # [G,1,n,n]
    grid_Q = process_covariance(group_period, proc)
    for k in range(int(steps.max()) + 1 if steps.numel() else 0):
        if k:
            P = grid_F @ P @ grid_F.transpose(-1, -2) + grid_Q
        rows, cols = torch.nonzero(steps == k, as_tuple=True)
        if len(rows) == 0:
            continue
        Pk, r = P[group[rows]], rest[rows, cols]
        F = transition(r, params.order)[:, None]
        rolled = F @ Pk @ F.transpose(-1, -2) + process_covariance(r, proc)
        Pk = torch.where((r > 0)[:, None, None, None], rolled, Pk)
        std[rows, cols] = torch.sqrt(Pk[..., 0, 0] + meas**2)
    return std.expand(len(history_t_s), -1, -1) if shared else std
