"""Constant-velocity and constant-acceleration Kalman filters over the full box state (SPEC §4).

The state per window is x = [cx, cy, w, h, vx, vy, vw, vh] (CV) or with four accelerations more
(CA), in normalized units and seconds. P0, Q and R are diagonal, so the filter is four
independent filters, one per box channel, with 2 (CV) or 3 (CA) states each; their covariances
and gains depend only on the Δt sequence, not on the boxes. This module therefore has:

- :func:`channel_gains`: the gains of the four channel filters for G distinct Δt sequences;
- :func:`filter_history`: the fast filter. When all windows share one Δt sequence, the filtered
  state is a fixed linear map of the history boxes (one GEMM); windows for which the [0, 1] clamp
  might bind are re-run through the exact channel recursion;
- :func:`filter_history_full`: the textbook 8×8 / 12×12 batched filter, kept as the test oracle.

All functions are batched torch code and differentiable in the noise parameters.
"""

from __future__ import annotations

import torch

from dronecast.kalman_params import KalmanParams


def channel_noise(log_std: torch.Tensor, model: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-channel standard deviations from the log-std vector (``KalmanParams.names`` order).

    Returns init [4,n], process [4,n] (the position entry is per second: multiply by Δt) and
    measurement [4], channels ordered cx, cy, w, h.
    """
    s = torch.exp(log_std)
    ip, is_, iv, qp, qs, qv, qsv, rp, rs = s[:9]
    pos_size = lambda a, b: torch.stack([a, a, b, b])  # noqa: E731 - cx, cy share; w, h share
    init = [pos_size(ip, is_), iv.expand(4)]
    proc = [pos_size(qp, qs), pos_size(qv, qsv)]
    if model == "ca":
        ia, qa = s[9], s[10]
        init.append(ia.expand(4))
        proc.append(qa.expand(4))
    return torch.stack(init, -1), torch.stack(proc, -1), pos_size(rp, rs)


def transition(dt_s: torch.Tensor, order: int) -> torch.Tensor:
    """[..., n, n] constant-velocity (n=2) or constant-acceleration (n=3) transition for Δt [...]."""
    one, zero = torch.ones_like(dt_s), torch.zeros_like(dt_s)
    if order == 2:
        rows = [[one, dt_s], [zero, one]]
    else:
        rows = [[one, dt_s, 0.5 * dt_s * dt_s], [zero, one, dt_s], [zero, zero, one]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def channel_gains(dt_s: torch.Tensor, log_std: torch.Tensor, model: str) -> torch.Tensor:
    """Kalman gains K [G,4,S,n] of the channel filters for G Δt sequences dt_s [G,S-1].

    Step 0 updates the initial covariance with the first box; step j >= 1 predicts over
    dt_s[:, j-1] and updates. Covariance update in Joseph form.
    """
    init, proc, meas = channel_noise(log_std.to(dt_s.dtype), model)
    order = init.shape[-1]
    n_groups, n_steps = dt_s.shape[0], dt_s.shape[1] + 1
    eye = torch.eye(order, dtype=dt_s.dtype)
    P = torch.diag_embed(init**2).expand(n_groups, 4, order, order)
    r2 = (meas**2)[None, :]
    gains = []
    for j in range(n_steps):
        if j > 0:
            dt = dt_s[:, j - 1]
            F = transition(dt, order)[:, None]  # [G,1,n,n]
            scale = torch.ones(n_groups, order, dtype=dt.dtype)
            scale[:, 0] = dt
            Q = torch.diag_embed((proc[None] * scale[:, None, :]) ** 2)  # [G,4,n,n]
            P = F @ P @ F.transpose(-1, -2) + Q
        K = P[..., :, 0] / (P[..., 0, 0] + r2)[..., None]  # [G,4,n]
        IKH = eye - K[..., :, None] * eye[0]
        P = IKH @ P @ IKH.transpose(-1, -2) + r2[..., None, None] * (K[..., :, None] * K[..., None, :])
        gains.append(K)
    return torch.stack(gains, 2)


def _history_steps(history_t_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct Δt rows [G,S-1] of the windows and each window's row index [N]."""
    dt = history_t_s.diff(dim=1)
    if len(dt) == 0 or bool((dt == dt[:1]).all()):
        return dt[:1], torch.zeros(len(dt), dtype=torch.long)
    return torch.unique(dt, dim=0, return_inverse=True)


def channel_recursion(
    boxes: torch.Tensor, dt_s: torch.Tensor, gains: torch.Tensor
) -> torch.Tensor:
    """Exact decoupled filter: boxes [N,S,4], per-window dt_s [N,S-1] and gains [N,4,S,n] → state [N,4,n].

    x ← F x; x ← x + K (z − x_pos); clamp x_pos to [0, 1] — for the four channels at once.
    """
    order = gains.shape[-1]
    x = torch.zeros(boxes.shape[0], 4, order, dtype=boxes.dtype)
    x = torch.cat([boxes[:, 0, :, None].clamp(0.0, 1.0), x[..., 1:]], -1)
    for j in range(1, boxes.shape[1]):
        F = transition(dt_s[:, j - 1], order)[:, None]  # [N,1,n,n]
        x = (F @ x[..., None])[..., 0]
        x = x + gains[:, :, j] * (boxes[:, j, :] - x[..., 0])[..., None]
        x = torch.cat([x[..., :1].clamp(0.0, 1.0), x[..., 1:]], -1)
    return x


def linear_map(dt_s: torch.Tensor, gains: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter without clamps as a linear map of the boxes, for one Δt sequence.

    dt_s [S-1], gains [4,S,n] → final-state weights W [4,S,n] (x_c = Σ_i W[c,i] z_{c,i}) and
    the bound L [4] = max_j Σ_i |C[c,j,i]| of the position after each update (C: its weights).
    Each row of C sums to 1, so |p_j − m| <= L·ρ when the boxes lie in [m − ρ, m + ρ].
    """
    order, n_steps = gains.shape[-1], gains.shape[1]
    eye = torch.eye(order, dtype=gains.dtype)
    M = torch.zeros(4, order, n_steps, dtype=gains.dtype)  # state weights over z_0..z_{S-1}
    M = M.index_put((torch.arange(4), torch.zeros(4, dtype=torch.long), torch.zeros(4, dtype=torch.long)),
                    torch.ones(4, dtype=gains.dtype))
    pos_weights = [M[:, 0, :]]
    for j in range(1, n_steps):
        K = gains[:, j]  # [4,n]
        A = (eye - K[..., :, None] * eye[0]) @ transition(dt_s[j - 1], order)
        step = torch.zeros(n_steps, dtype=gains.dtype)
        step[j] = 1.0
        M = A @ M + K[..., None] * step
        pos_weights.append(M[:, 0, :])
    bound = torch.stack(pos_weights, 1).abs().sum(-1).amax(-1)
    return M.transpose(1, 2), bound


def filter_history(
    history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: KalmanParams,
    log_std: torch.Tensor | None = None,
) -> torch.Tensor:
    """Filter each window's history (fast formulation): boxes [N,S,4], times [N,S] → state [N,4,n].

    ``log_std`` overrides ``params`` (for optimization); the result is differentiable in it.
    """
    if log_std is None:
        log_std = params.log_std(history_boxes.dtype)
    dt_rows, group = _history_steps(history_t_s)
    gains = channel_gains(dt_rows, log_std, params.model)  # [G,4,S,n]
    if len(dt_rows) != 1:
        return channel_recursion(history_boxes, history_t_s.diff(dim=1), gains[group])
    W, bound = linear_map(dt_rows[0], gains[0])
    n_win, n_steps = history_boxes.shape[:2]
    # x[n, c, k] = Σ_i boxes[n, i, c] W[c, i, k], as one GEMM against a channel-block matrix
    blocks = torch.zeros(n_steps, 4, 4, W.shape[-1], dtype=W.dtype)
    blocks[:, torch.arange(4), torch.arange(4)] = W.transpose(0, 1)
    state = (history_boxes.reshape(n_win, -1) @ blocks.reshape(n_steps * 4, -1)).reshape(n_win, 4, -1)
    # windows whose positions may leave [0, 1] while filtering go through the exact recursion
    hi, lo = history_boxes.amax(1), history_boxes.amin(1)
    mid, radius = (hi + lo) / 2, (hi - lo) / 2
    reach = bound.detach() * radius
    risky = ((mid - reach) < 0) | ((mid + reach) > 1)
    rows = torch.nonzero(risky.any(-1)).squeeze(-1)
    if len(rows):
        exact = channel_recursion(history_boxes[rows], history_t_s[rows].diff(dim=1),
                                  gains[0].expand(len(rows), -1, -1, -1))
        state = state.index_copy(0, rows, exact)
    return state


def forecast_states(state: torch.Tensor, future_t_s: torch.Tensor) -> torch.Tensor:
    """Roll filtered states [N,4,n] forward without measurements to times future_t_s [N,T] → boxes [N,T,4].

    Times are relative to the last history box. Boxes are clamped to [0, 1] after every step; for
    CV that equals clamping p + v·t, since the velocity is constant.
    """
    order = state.shape[-1]
    if order == 2:
        pos, vel = state[..., 0], state[..., 1]
        return torch.addcmul(pos[:, None, :], vel[:, None, :], future_t_s[:, :, None]).clamp_(0.0, 1.0)
    dt = torch.diff(future_t_s, dim=1, prepend=torch.zeros_like(future_t_s[:, :1]))
    out = []
    x = state
    for k in range(future_t_s.shape[1]):
        x = (transition(dt[:, k], order)[:, None] @ x[..., None])[..., 0]
        x = torch.cat([x[..., :1].clamp(0.0, 1.0), x[..., 1:]], -1)
        out.append(x[..., 0])
    return torch.stack(out, 1)


def kalman_forecast(
    history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor, params: KalmanParams,
    log_std: torch.Tensor | None = None,
) -> torch.Tensor:
    """Forecast boxes [N,T,4] from history boxes [N,S,4] at times [N,S] for future times [N,T] (s, relative)."""
    state = filter_history(history_boxes, history_t_s, params, log_std)
    return forecast_states(state, future_t_s - history_t_s[:, -1:])


# ---------------------------------------------------------------------------------------------
# Oracle: the textbook filter on the full 8-D / 12-D state, batched over windows.


def full_model(params: KalmanParams, dtype: torch.dtype = torch.float64):
    """Diagonal std vectors of the full filter: (init [D], process per-Δt mask and std [D], meas [4])."""
    init, proc, meas = channel_noise(params.log_std(dtype), params.model)
    # state layout [cx, cy, w, h, vx, vy, vw, vh(, ax, ay, aw, ah)]: channel-major → block-major
    init_full = init.transpose(0, 1).reshape(-1)
    proc_full = proc.transpose(0, 1).reshape(-1)
    scaled = torch.zeros_like(proc_full, dtype=torch.bool)
    scaled[:4] = True
    return init_full, proc_full, scaled, meas


def block_transition(small: torch.Tensor) -> torch.Tensor:
    """[N, 4n, 4n] full transition from per-channel ones [N,n,n]: F ⊗ I₄ in the block-major layout."""
    n = small.shape[-1]
    eye = torch.eye(4, dtype=small.dtype)
    return (small[:, :, None, :, None] * eye[None, None, :, None, :]).reshape(len(small), 4 * n, 4 * n)


def filter_history_full(history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: KalmanParams) -> torch.Tensor:
    """Oracle filter: the full state [N, 4n] after the history, with 4n×4n matrices throughout."""
    n_win, n_steps = history_boxes.shape[:2]
    dtype = history_boxes.dtype
    init, proc, scaled, meas = full_model(params, dtype)
    dim = init.shape[0]
    H = torch.zeros(4, dim, dtype=dtype)
    H[:, :4] = torch.eye(4, dtype=dtype)
    R = torch.diag(meas**2)
    eye = torch.eye(dim, dtype=dtype)
    x = torch.zeros(n_win, dim, dtype=dtype)
    x[:, :4] = history_boxes[:, 0]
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
    return x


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
