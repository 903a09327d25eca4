"""Constant-velocity and constant-acceleration Kalman filters over the full box state
(docs/protocol.md, Kalman filters).

The state per window is x = [cx, cy, w, h, vx, vy, vw, vh] (CV) or with four accelerations more
(CA), in normalized units and seconds. P0, Q and R are diagonal, so the filter is four
independent filters, one per box channel, with 2 (CV) or 3 (CA) states each; their covariances
and gains depend only on the Δt sequence, not on the boxes. This module therefore has:

- :func:`channel_gains`: the gains of the four channel filters for G distinct Δt sequences;
- :func:`filter_history`: the fast filter. When all windows share one Δt sequence, the filtered
  state is a fixed linear map of the history boxes (one GEMM); windows for which the [0, 1] clamp
  might bind are re-run through the exact channel recursion;
- :func:`kalman_forecast`: filter and roll forward; without gradients, CV windows on one time grid
  take a fused numba kernel doing the same per window in one pass;
- the textbook 8×8 / 12×12 batched filter is the tests' oracle (``tests/kalman_oracle.py``), not a path here.

The torch functions are batched and differentiable in the noise parameters.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from dronecast.filters.params import KalmanParams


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
    return channel_filter(dt_s, log_std, model)[0]


def process_covariance(dt_s: torch.Tensor, proc: torch.Tensor) -> torch.Tensor:
    """Q [G,4,n,n] of one prediction over Δt [G]: the position std is per second (× Δt), the rest per step."""
    scale = torch.ones(len(dt_s), proc.shape[-1], dtype=dt_s.dtype, device=dt_s.device)
    scale[:, 0] = dt_s
    return torch.diag_embed((proc[None] * scale[:, None, :]) ** 2)


def channel_filter(dt_s: torch.Tensor, log_std: torch.Tensor, model: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Gains K [G,4,S,n] and the filtered covariance P [G,4,n,n] after the last box, of the channel
    filters for G Δt sequences dt_s [G,S-1] (see :func:`channel_gains`)."""
    init, proc, meas = channel_noise(log_std.to(dt_s), model)
    order = init.shape[-1]
    n_groups, n_steps = dt_s.shape[0], dt_s.shape[1] + 1
    eye = torch.eye(order, dtype=dt_s.dtype, device=dt_s.device)
    P = torch.diag_embed(init**2).expand(n_groups, 4, order, order)
    r2 = (meas**2)[None, :]
    gains = []
    for j in range(n_steps):
        if j > 0:
            F = transition(dt_s[:, j - 1], order)[:, None]  # [G,1,n,n]
            P = F @ P @ F.transpose(-1, -2) + process_covariance(dt_s[:, j - 1], proc)
        K = P[..., :, 0] / (P[..., 0, 0] + r2)[..., None]  # [G,4,n]
        IKH = eye - K[..., :, None] * eye[0]
        P = IKH @ P @ IKH.transpose(-1, -2) + r2[..., None, None] * (K[..., :, None] * K[..., None, :])
        gains.append(K)
    return torch.stack(gains, 2), P


def history_step_rows(history_t_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct Δt rows [G,S-1] of the windows and each window's row index [N]."""
    if rows_shared(history_t_s):
        dt = history_t_s[:1].diff(dim=1)
        return dt, torch.zeros(len(history_t_s), dtype=torch.long, device=dt.device)
    return torch.unique(history_t_s.diff(dim=1), dim=0, return_inverse=True)


@numba.njit(cache=True)
def _rows_equal(a: np.ndarray) -> bool:
    for i in range(1, a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != a[0, j]:
                return False
    return True


def rows_shared(x: torch.Tensor) -> bool:
    """Whether every row of x [N,K] equals the first (windows on one time grid)."""
    if len(x) == 0:
        return True
    if x.device.type == "cpu":
        return bool(_rows_equal(x.detach().numpy()))
    return bool((x == x[:1]).all())


@numba.njit(cache=True, inline="always")  # inlined into both kernels, as if written there
def _clamp_may_bind(boxes: np.ndarray, i: int, c: int, bound_c: float) -> bool:
    """Whether filtering channel ``c`` of window ``i`` might clamp: its boxes span [lo, hi], and a
    filtered position lies within ``bound_c``·(hi − lo)/2 of their middle (see :func:`linear_map`)."""
    lo = hi = boxes[i, 0, c]
    for j in range(1, boxes.shape[1]):
        lo = min(lo, boxes[i, j, c])
        hi = max(hi, boxes[i, j, c])
    reach = bound_c * (hi - lo) / 2
    return (hi + lo) / 2 - reach < 0 or (hi + lo) / 2 + reach > 1


@numba.njit(cache=True)
def _clamp_risk_kernel(boxes: np.ndarray, bound: np.ndarray) -> np.ndarray:
    n, _, channels = boxes.shape
    risky = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for c in range(channels):
            if _clamp_may_bind(boxes, i, c, bound[c]):
                risky[i] = True
                break
    return risky


def _clamp_risk(boxes: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """[N] bool: windows whose filtered positions might leave [0, 1] (see :func:`linear_map`)."""
    bound = bound.detach()
    if boxes.device.type == "cpu":
        return torch.from_numpy(_clamp_risk_kernel(boxes.detach().numpy(), bound.to(boxes.dtype).numpy()))
    hi, lo = boxes.amax(1), boxes.amin(1)  # the same test as _clamp_may_bind, on the GPU
    reach = bound * (hi - lo) / 2
    return (((hi + lo) / 2 - reach < 0) | ((hi + lo) / 2 + reach > 1)).any(-1)


def channel_recursion(
    boxes: torch.Tensor, dt_s: torch.Tensor, gains: torch.Tensor
) -> torch.Tensor:
    """Exact decoupled filter: boxes [N,S,4], per-window dt_s [N,S-1] and gains [N,4,S,n] → state [N,4,n].

    Per step, for the four channels at once: predict (p += v·Δt (+ ½a·Δt²), v += a·Δt), update
    with the gain (x += K·(z − p)), clamp p to [0, 1].
    """
    order = gains.shape[-1]
    pos = boxes[:, 0].clamp(0.0, 1.0)
    vel = torch.zeros_like(pos)
    acc = torch.zeros_like(pos) if order == 3 else None
    for j in range(1, boxes.shape[1]):
        dt = dt_s[:, j - 1, None]
        if acc is None:
            pos = pos + vel * dt
        else:
            pos = pos + vel * dt + 0.5 * acc * dt * dt
            vel = vel + acc * dt
        innovation = boxes[:, j] - pos
        k = gains[:, :, j]
        pos = (pos + k[..., 0] * innovation).clamp(0.0, 1.0)
        vel = vel + k[..., 1] * innovation
        if acc is not None:
            acc = acc + k[..., 2] * innovation
    return torch.stack([pos, vel] if acc is None else [pos, vel, acc], -1)


def linear_map(dt_s: torch.Tensor, gains: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter without clamps as a linear map of the boxes, for one Δt sequence.

    dt_s [S-1], gains [4,S,n] → final-state weights W [4,S,n] (x_c = Σ_i W[c,i] z_{c,i}) and
    the bound L [4] = max_j Σ_i |C[c,j,i]| of the position after each update (C: its weights).
    Each row of C sums to 1, so |p_j − m| <= L·ρ when the boxes lie in [m − ρ, m + ρ].
    """
    order, n_steps = gains.shape[-1], gains.shape[1]
    like = {"dtype": gains.dtype, "device": gains.device}
    eye = torch.eye(order, **like)
    M = torch.zeros(4, order, n_steps, **like)  # state weights over z_0..z_{S-1}
    M[:, 0, 0] = 1.0  # x_0 = [z_0, 0(, 0)]
    pos_weights = [M[:, 0, :]]
    for j in range(1, n_steps):
        K = gains[:, j]  # [4,n]
        A = (eye - K[..., :, None] * eye[0]) @ transition(dt_s[j - 1], order)
        step = torch.zeros(n_steps, **like)
        step[j] = 1.0
        M = A @ M + K[..., None] * step
        pos_weights.append(M[:, 0, :])
    bound = torch.stack(pos_weights, 1).abs().sum(-1).amax(-1)
    return M.transpose(1, 2), bound


def shared_operator(dt_s: torch.Tensor, log_std: torch.Tensor, model: str):
    """Gains [4,S,n], the channel-block GEMM matrix [4S, 4n] and the clamp bound [4] for one Δt row.

    They depend only on Δt and the noise, so without gradients they are memoized: forecasting
    many chunks of windows computes them once.
    """
    if log_std.requires_grad or dt_s.requires_grad:
        return _operator(dt_s, log_std, model)
    key = (tuple(dt_s.tolist()), tuple(log_std.tolist()), model, dt_s.dtype, str(dt_s.device))
    if key not in _OPERATORS:
        if len(_OPERATORS) >= 16:
            _OPERATORS.clear()
        _OPERATORS[key] = _operator(dt_s, log_std, model)
    return _OPERATORS[key]


_OPERATORS: dict = {}


def _operator(dt_s: torch.Tensor, log_std: torch.Tensor, model: str):
    gains = channel_gains(dt_s[None], log_std, model)[0]
    W, bound = linear_map(dt_s, gains)
    n_steps, order = W.shape[1], W.shape[2]
    # x[n, c, k] = Σ_i boxes[n, i, c] W[c, i, k]: one GEMM of the flattened boxes [N, 4S]
    blocks = torch.zeros(n_steps, 4, 4, order, dtype=W.dtype, device=W.device)
    channel = torch.arange(4, device=W.device)
    blocks[:, channel, channel] = W.transpose(0, 1)
    return gains, blocks.reshape(n_steps * 4, 4 * order), bound


def filter_history(
    history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: KalmanParams,
    log_std: torch.Tensor | None = None,
) -> torch.Tensor:
    """Filter each window's history (fast formulation): boxes [N,S,4], times [N,S] → state [N,4,n].

    ``log_std`` overrides ``params`` (for optimization); the result is differentiable in it.
    """
    if log_std is None:
        log_std = params.log_std(history_boxes.dtype)
    dt_rows, group = history_step_rows(history_t_s)
    if len(dt_rows) != 1:
        gains = channel_gains(dt_rows, log_std, params.model)  # [G,4,S,n]
        return channel_recursion(history_boxes, history_t_s.diff(dim=1), gains[group])
    gains, blocks, bound = shared_operator(dt_rows[0], log_std, params.model)
    n_win = history_boxes.shape[0]
    state = (history_boxes.reshape(n_win, -1) @ blocks).reshape(n_win, 4, -1)
    # windows whose positions may leave [0, 1] while filtering go through the exact recursion
    rows = torch.nonzero(_clamp_risk(history_boxes, bound)).squeeze(-1)
    if len(rows):
        exact = channel_recursion(history_boxes[rows], history_t_s[rows].diff(dim=1),
                                  gains.expand(len(rows), -1, -1, -1))
        state = state.index_copy(0, rows, exact)
    return state


def forecast_states(state: torch.Tensor, future_t_s: torch.Tensor) -> torch.Tensor:
    """Roll filtered states [N,4,n] forward without measurements to times future_t_s [N,T] → boxes [N,T,4].

    Times are relative to the last history box. Boxes are clamped to [0, 1] after every step; for
    CV that equals clamping p + v·t, since the velocity is constant.
    """
    order = state.shape[-1]
    n_win, n_future = future_t_s.shape
    if order == 2 and rows_shared(future_t_s):
        # boxes[n, k, c] = p[n, c] + v[n, c]·t_k for all windows at once: one GEMM [N, 8] @ [8, 4T]
        weights = torch.zeros(4, 2, n_future, 4, dtype=state.dtype, device=state.device)
        channel = torch.arange(4, device=state.device)
        weights[channel, 0, :, channel] = 1.0
        weights[channel, 1, :, channel] = future_t_s[0].to(state.dtype)
        out = state.reshape(n_win, 8) @ weights.reshape(8, 4 * n_future)
        return out.reshape(n_win, n_future, 4).clamp_(0.0, 1.0)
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
    """Forecast boxes [N,T,4] from history boxes [N,S,4] at times [N,S] for future times [N,T] (s, relative).

    Without gradients, CV windows on one time grid take a fused numba kernel (filter, clamp check,
    roll-forward in one pass over each window); everything else the differentiable torch path.
    ``log_std`` (in ``params.names`` order) overrides ``params`` on either path.
    """
    needs_grad = torch.is_grad_enabled() and (history_boxes.requires_grad or log_std is not None)
    if (params.model == "cv" and not needs_grad and history_boxes.device.type == "cpu" and len(history_boxes)
            and rows_shared(history_t_s) and rows_shared(future_t_s)):
        return _fused_cv_forecast(history_boxes, history_t_s, future_t_s, params, log_std)
    state = filter_history(history_boxes, history_t_s, params, log_std)
    anchored = bool((history_t_s[:, -1] == 0).all())  # windows: times already relative to the last box
    return forecast_states(state, future_t_s if anchored else future_t_s - history_t_s[:, -1:])


def _fused_cv_forecast(history_boxes, history_t_s, future_t_s, params, log_std=None) -> torch.Tensor:
    dtype = history_boxes.dtype
    dt = history_t_s[0].diff()
    noise = params.log_std(dtype) if log_std is None else log_std.detach().to(dtype)  # an explicit one wins
    gains, blocks, bound = shared_operator(dt, noise, "cv")
    weights = blocks.reshape(-1, 4, 4, 2)[:, torch.arange(4), torch.arange(4)].transpose(0, 1)  # [4,S,2]
    lead = (future_t_s[0] - history_t_s[0, -1]).to(dtype)
    out = torch.empty(len(history_boxes), len(lead), 4, dtype=dtype)
    _fused_cv_kernel(history_boxes.detach().contiguous().numpy(), weights.contiguous().numpy(),
                     bound.to(dtype).numpy(), gains.contiguous().numpy(), dt.numpy(), lead.numpy(), out.numpy())
    return out


@numba.njit(cache=True, fastmath=False)
def _fused_cv_kernel(boxes, weights, bound, gains, dt, lead, out):
    """Per window: the linear map when no clamp can bind during filtering (see :func:`linear_map`),
    else the exact channel recursion; then clamp(p + v·t) at every future time."""
    n, steps, _ = boxes.shape
    for i in range(n):
        for c in range(4):
            if _clamp_may_bind(boxes, i, c, bound[c]):
                pos = min(max(boxes[i, 0, c], 0.0), 1.0)
                vel = 0.0 * pos
                for j in range(1, steps):
                    pos = pos + vel * dt[j - 1]
                    innovation = boxes[i, j, c] - pos
                    pos = min(max(pos + gains[c, j, 0] * innovation, 0.0), 1.0)
                    vel = vel + gains[c, j, 1] * innovation
            else:
                pos = 0.0 * boxes[i, 0, c]
                vel = 0.0 * pos
                for j in range(steps):
                    pos += weights[c, j, 0] * boxes[i, j, c]
                    vel += weights[c, j, 1] * boxes[i, j, c]
            for k in range(lead.shape[0]):
                out[i, k, c] = min(max(pos + vel * lead[k], 0.0), 1.0)
