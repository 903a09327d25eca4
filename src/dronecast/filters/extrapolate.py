"""The last-four linear extrapolator (docs/protocol.md, Last-four extrapolator): per channel, a
least-squares line through the last four history boxes, propagated from the last box:
b̂(t_k) = b(t0) + v̂ (t_k − t0)."""

from __future__ import annotations

import numpy as np
import torch


def last_four_forecast(
    history_boxes: torch.Tensor | np.ndarray, history_t_s: torch.Tensor | np.ndarray,
    future_t_s: torch.Tensor | np.ndarray, points: int = 4
) -> torch.Tensor | np.ndarray:
    """history_boxes [N,S,4], history_t_s [N,S], future_t_s [N,T] (s, relative) → boxes [N,T,4];
    torch tensors or NumPy arrays (the online forecaster's few windows: no tensor's per-call cost).

    Not clamped: the paper's formula is a plain line.
    """
    b = history_boxes[:, -points:]
    t = history_t_s[:, -points:]
    t_c = t - t.mean(1)[:, None]
    slope = (t_c[..., None] * (b - b.mean(1)[:, None])).sum(1) / (t_c**2).sum(1)[:, None]
    lead = future_t_s - history_t_s[:, -1:]
    return history_boxes[:, -1:, :] + slope[:, None, :] * lead[..., None]
