"""The RPM-modulated centre Kalman filter of Hari Prasanth et al. 2026, as issue 10 and
docs/protocol.md (Peers) describe it.

State per window: the box centre and its velocity, [cx, cy, vx, vy] (normalized units, seconds).
The two axes are independent 2-state filters (diagonal noise), batched over windows:

- init: x = [c_first, 0], P0 = diag(initial_pos_std², initial_vel_std²); update with the first centre;
- for each later history box, Δt after the previous: predict with F = [[1, Δt], [0, 1]] and
  Q = diag((process_pos_std·Δt)², α_v · process_vel_std²); then update with z = [c_k, (c_k − c_{k−1})/Δt]
  (the centre and the velocity from consecutive centres), H = I, R = diag(measurement_pos_std²,
  measurement_vel_std²), Joseph form;
- forecast: predicted without measurements, c(t) = c_0 + v_0 t; the box size is the last history
  box's, held (the filter has no size state).

α_v = max(0.5, 1 + 2 r + max(0, ṙ)) scales the velocity process noise at each history step: more
propeller thrust than usual (r > 0) or rising thrust (ṙ > 0) means the drone is accelerating, so the
velocity is allowed to change faster. Our normalization (the paper defines r only as "the normalized
RPM deviation"): r_k = RPM_k / RPM_ref − 1 with RPM_ref the median of the window's own history RPM
estimates, and ṙ_k = (r_k − r_{k−1}) · τ / Δt_k, the change per label period τ. A missing estimate
gives r_k = 0 and ṙ_k = 0 (and ṙ_{k+1} = 0). With α_v = 1 it is the plain centre filter.
"""

from __future__ import annotations

import numpy as np
import torch

from dronecast.constants import LABEL_PERIOD_S
from dronecast.errors import DronecastError
from dronecast.filters.params import CENTRE_START, CentreKalmanParams


def rpm_modulation(rpm: np.ndarray | torch.Tensor, history_t_s: np.ndarray | torch.Tensor) -> torch.Tensor:
    """α_v [N,S] from history RPM estimates [N,S] (NaN where missing) and their times [N,S] (s)."""
    rpm = torch.as_tensor(np.asarray(rpm, dtype=np.float64))
    t = torch.as_tensor(np.asarray(history_t_s, dtype=np.float64))
    finite = torch.isfinite(rpm)
    ref = torch.nanmedian(rpm, dim=1, keepdim=True).values
    r = torch.where(finite & (ref > 0), rpm / ref - 1.0, torch.zeros_like(rpm))
    dt = torch.diff(t, dim=1).clamp_min(1e-9)
    rate = (r[:, 1:] - r[:, :-1]) * LABEL_PERIOD_S / dt  # per 1/30 s (FRED's period) at any label rate: a unit
    rate = torch.where(finite[:, 1:] & finite[:, :-1], rate, torch.zeros_like(rate))
    rate = torch.cat([torch.zeros_like(r[:, :1]), rate], 1)
    return torch.clamp(1.0 + 2.0 * r + rate.clamp_min(0.0), min=0.5)


def filter_centres(history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: CentreKalmanParams,
                   alpha: torch.Tensor | None = None, log_std: torch.Tensor | None = None) -> torch.Tensor:
    """Final filtered [N,2,2] state (axis, (position, velocity)) from history [N,S,4], [N,S] (s).
    ``alpha`` [N,S]: α_v of each step (entry k scales the prediction into box k; None: 1);
    ``log_std``: the parameters as a log tensor (for fitting; overrides ``params``)."""
    return centre_filter(history_boxes, history_t_s, params, alpha, log_std)[0]


def centre_filter(history_boxes: torch.Tensor, history_t_s: torch.Tensor, params: CentreKalmanParams,
                  alpha: torch.Tensor | None = None, log_std: torch.Tensor | None = None):
    """:func:`filter_centres` with the filtered covariance: (state [N,2,2], (P00, P01, P11) each [N,2])."""
    std = (log_std if log_std is not None else params.log_std(history_boxes.dtype)).to(history_boxes).exp()
    ip, iv, qp, qv, rp, rv = std
    c = history_boxes[..., :2]  # [N,S,2]
    s = c.shape[1]
    zero = torch.zeros_like(c[:, 0])
    # init and the first update (position only; P0 diagonal, so the velocity is untouched)
    gain = ip**2 / (ip**2 + rp**2)
    x = torch.stack([c[:, 0], zero], -1)  # [N, 2 axes, (position, velocity)]
    p00, p01, p11 = zero + (1 - gain) ** 2 * ip**2 + gain**2 * rp**2, zero.clone(), zero + iv**2
    for k in range(1, s):
        dt = (history_t_s[:, k] - history_t_s[:, k - 1])[:, None]
        a = torch.ones_like(dt) if alpha is None else alpha[:, k : k + 1].to(dt)
        # predict
        x = torch.stack([x[..., 0] + dt * x[..., 1], x[..., 1]], -1)
        p00, p01, p11 = p00 + 2 * dt * p01 + dt**2 * p11 + (qp * dt) ** 2, p01 + dt * p11, p11 + a * qv**2
        # update with [centre, centre difference / Δt]: S = P + R, K = P S⁻¹
        z = torch.stack([c[:, k], (c[:, k] - c[:, k - 1]) / dt], -1)
        s00, s01, s11 = p00 + rp**2, p01, p11 + rv**2
        det = s00 * s11 - s01**2
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        g00, g01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
        g10, g11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
        e0, e1 = z[..., 0] - x[..., 0], z[..., 1] - x[..., 1]
        x = torch.stack([x[..., 0] + g00 * e0 + g01 * e1, x[..., 1] + g10 * e0 + g11 * e1], -1)
        # Joseph form: (I − K) P (I − K)ᵀ + K R Kᵀ
        a00, a01, a10, a11 = 1 - g00, -g01, -g10, 1 - g11
        m00, m01 = a00 * p00 + a01 * p01, a00 * p01 + a01 * p11
        m10, m11 = a10 * p00 + a11 * p01, a10 * p01 + a11 * p11
        p00 = m00 * a00 + m01 * a01 + g00**2 * rp**2 + g01**2 * rv**2
        p01 = m00 * a10 + m01 * a11 + g00 * g10 * rp**2 + g01 * g11 * rv**2
        p11 = m10 * a10 + m11 * a11 + g10**2 * rp**2 + g11**2 * rv**2
    return x, (p00, p01, p11)


def centre_forecast(history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor,
                    params: CentreKalmanParams, alpha: torch.Tensor | None = None,
                    log_std: torch.Tensor | None = None) -> torch.Tensor:
    """Boxes [N,T,4] at future_t_s [N,T]: the filtered centre rolled forward, the last history box's
    size held, clamped to [0, 1]. ``alpha``: see :func:`filter_centres`."""
    x = filter_centres(history_boxes, history_t_s, params, alpha, log_std)
    lead = (future_t_s - history_t_s[:, -1:])[..., None]  # [N,T,1]
    centre = x[:, None, :, 0] + lead * x[:, None, :, 1]
    size = history_boxes[:, -1:, 2:].expand(-1, future_t_s.shape[1], -1)
    return torch.cat([centre, size], -1).clamp(0.0, 1.0)


def centre_forecast_std(history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor,
                        params: CentreKalmanParams, alpha: torch.Tensor | None = None) -> torch.Tensor:
    """Standard deviations [N,T,4] of the future centres under the filter's own model (the filtered
    covariance rolled forward step by step with α_v = 1, plus the centre's measurement noise); NaN
    for the size, which the filter does not model."""
    _, (p00, p01, p11) = centre_filter(history_boxes, history_t_s, params, alpha)
    _, _, qp, qv, rp, _ = params.log_std(history_boxes.dtype).to(history_boxes).exp()
    lead = future_t_s - history_t_s[:, -1:]
    dt = torch.diff(lead, dim=1, prepend=torch.zeros_like(lead[:, :1]))[..., None]
    out = []
    for k in range(lead.shape[1]):
        d = dt[:, k]
        p00, p01, p11 = p00 + 2 * d * p01 + d**2 * p11 + (qp * d) ** 2, p01 + d * p11, p11 + qv**2
        out.append(torch.sqrt(p00 + rp**2))
    centre = torch.stack(out, 1) if out else p00.new_zeros(len(p00), 0, 2)
    return torch.cat([centre, torch.full_like(centre, float("nan"))], -1)


def fit_centre_kalman(windows, rpm: np.ndarray | None, init: CentreKalmanParams = CENTRE_START,
                      config=None, progress: bool = True):
    """The centre filter's noise fitted like the box filters' (:func:`dronecast.filters.fit.fit_kalman_noise`:
    Adam on J over the windows, early stopping on held-out tracks). ``rpm`` [N,S]: history RPM of
    the windows for the modulated filter, None for the plain one. Returns (params, fit metadata)."""
    from dronecast.configs import FitConfig
    from dronecast.filters.fit import fit_meta, fit_tensors, minimize_objective, objective_steps, track_holdout
    from dronecast.metrics.accuracy import kalman_objective

    config = config or FitConfig()
    if len(windows) == 0:
        raise DronecastError("no windows to fit the centre Kalman filter on")
    fit_mask, val_mask = track_holdout(windows, config.validation_fraction, config.seed)
    alpha = None if rpm is None else rpm_modulation(rpm, windows.history_t_s)

    def part(mask):
        a = None if alpha is None else alpha[torch.from_numpy(mask)]
        return fit_tensors(windows.take(mask), objective_steps(windows, config)) + (a,)

    def objective(data, log_std):
        hb, ht, ft, fb, a = data
        return kalman_objective(centre_forecast(hb, ht, ft, init, a, log_std), fb, windows.frame.sensor_px)

    name = "plain" if rpm is None else "RPM-modulated"
    best, best_val, initial_val, steps, _ = minimize_objective(
        init.log_std(), objective, part(fit_mask), part(val_mask), config, f"fit {name} centre Kalman", progress)
    meta = fit_meta(initial_val, best_val, steps, int(fit_mask.sum()), int(val_mask.sum()))
    return CentreKalmanParams.from_log_std(best), meta
