"""The textbook Kalman filter on the full 8-D (CV) / 12-D (CA) box state, batched over windows.

Kept as the oracle that the fast formulation of :mod:`dronecast.filters.kalman` is tested against: every
matrix of SPEC §4 is built and used as written (F, Q, H, R, Joseph-form update, clamp).
"""

from __future__ import annotations

import torch

from dronecast.filters.kalman import channel_noise, transition
from dronecast.filters.params import KalmanParams


def full_model(params: KalmanParams, log_std: torch.Tensor):
    """Diagonal std vectors of the full filter: (init [D], process std [D] and which are per-Δt, meas [4])."""
    init, proc, meas = channel_noise(log_std, params.model)
    # state layout [cx, cy, w, h, vx, vy, vw, vh(, ax, ay, aw, ah)]: channel-major → block-major
    init_full = init.transpose(0, 1).reshape(-1)
    proc_full = proc.transpose(0, 1).reshape(-1)
    scaled = torch.zeros_like(proc_full, dtype=torch.bool)
    scaled[:4] = True
    return init_full, proc_full, scaled, meas


def block_transition(small: torch.Tensor) -> torch.Tensor:
    """[N, 4n, 4n] full transition from per-channel ones [N,n,n]: F ⊗ I₄ in the block-major layout."""
    n = small.shape[-1]
    eye = torch.eye(4, dtype=small.dtype, device=small.device)
    return (small[:, :, None, :, None] * eye[None, None, :, None, :]).reshape(len(small), 4 * n, 4 * n)


def filter_history_full(
    history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: KalmanParams, log_std: torch.Tensor | None = None
) -> torch.Tensor:
    """Oracle filter: the full state [N, 4n] after the history, with 4n×4n matrices throughout."""
    return filter_full(history_boxes, history_t_s, params, log_std)[0]


def filter_full(
    history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: KalmanParams, log_std: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Oracle filter: the full state [N, 4n] and its covariance [N, 4n, 4n] after the history."""
    n_win, n_steps = history_boxes.shape[:2]
    dtype = history_boxes.dtype
    if log_std is None:
        log_std = params.log_std(dtype).to(history_boxes.device)
    init, proc, scaled, meas = full_model(params, log_std)
    dim = init.shape[0]
    like = {"dtype": dtype, "device": history_boxes.device}
    H = torch.zeros(4, dim, **like)
    H[:, :4] = torch.eye(4, **like)
    R = torch.diag(meas**2)
    eye = torch.eye(dim, **like)
    x = torch.cat([history_boxes[:, 0], torch.zeros(n_win, dim - 4, **like)], 1)
    P = torch.diag(init**2).expand(n_win, dim, dim)
    for j in range(n_steps):
        if j > 0:
            dt = history_t_s[:, j] - history_t_s[:, j - 1]
            F = block_transition(transition(dt, params.order))
            std = torch.where(scaled, proc * dt[:, None], proc)
            x = (F @ x[..., None])[..., 0]
            P = F @ P @ F.transpose(1, 2) + torch.diag_embed(std**2)
        S = H @ P @ H.T + R
        K = torch.linalg.solve(S, H @ P).transpose(1, 2)  # P Hᵀ S⁻¹ (S, P symmetric)
        x = x + (K @ (history_boxes[:, j] - x[:, :4])[..., None])[..., 0]
        IKH = eye - K @ H
        P = IKH @ P @ IKH.transpose(1, 2) + K @ R @ K.transpose(1, 2)
        x = torch.cat([x[:, :4].clamp(0.0, 1.0), x[:, 4:]], 1)
    return x, P


def forecast_covariance_full(P: torch.Tensor, future_t_s: torch.Tensor, params: KalmanParams,
                             log_std: torch.Tensor | None = None) -> torch.Tensor:
    """Oracle predictive covariance of the measured box [N,T,4,4]: the full covariance P [N,4n,4n]
    rolled forward (F P Fᵀ + Q) to future times relative to the last box [N,T], plus R."""
    if log_std is None:
        log_std = params.log_std(P.dtype).to(P.device)
    _, proc, scaled, meas = full_model(params, log_std)
    out = []
    prev = torch.zeros_like(future_t_s[:, 0])
    for k in range(future_t_s.shape[1]):
        dt = future_t_s[:, k] - prev
        prev = future_t_s[:, k]
        F = block_transition(transition(dt, params.order))
        std = torch.where(scaled, proc * dt[:, None], proc)
        P = F @ P @ F.transpose(1, 2) + torch.diag_embed(std**2)
        out.append(P[:, :4, :4] + torch.diag(meas**2))
    return torch.stack(out, 1)


def forecast_full(state: torch.Tensor, future_t_s: torch.Tensor, order: int) -> torch.Tensor:
    """Oracle roll-forward: full states [N, 4n], future times relative to the last box [N,T] → [N,T,4]."""
    out = []
    prev = torch.zeros_like(future_t_s[:, 0])
    x = state
    for k in range(future_t_s.shape[1]):
        F = block_transition(transition(future_t_s[:, k] - prev, order))
        prev = future_t_s[:, k]
        x = (F @ x[..., None])[..., 0]
        x = torch.cat([x[:, :4].clamp(0.0, 1.0), x[:, 4:]], 1)
        out.append(x[:, :4])
    return torch.stack(out, 1)
