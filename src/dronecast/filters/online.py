"""The CV and CA box filters for a few windows at a time, each on its own clock: a numba kernel.

The streaming forecaster (:mod:`dronecast.online`) forecasts a handful of tracks per call, each with
its own box times and history length. The batched torch path (:mod:`dronecast.filters.kalman`)
pays for that with one gain computation per distinct Δt sequence; here every window runs the exact
channel recursion of SPEC §4 on scalars (covariance, gain, Joseph-form update, clamp of positions to
[0, 1]), then rolls the state and its covariance forward: the same numbers as
:func:`~dronecast.filters.kalman.kalman_forecast` and
:func:`~dronecast.filters.predictive.kalman_forecast_std`, in microseconds per window.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from dronecast.filters.kalman import channel_noise
from dronecast.filters.params import KalmanParams


def filter_forecast_windows(history_boxes: np.ndarray, history_count: np.ndarray, history_t_s: np.ndarray,
                            lead_s: np.ndarray, params: KalmanParams) -> tuple[np.ndarray, np.ndarray]:
    """Forecast boxes and their std, both [N,T,4] (normalized cx, cy, w, h), at ``lead_s`` [N,T]
    seconds after each window's last box. Window i's history is its last ``history_count[i]``
    (>= 1) rows of ``history_boxes`` [N,S,4] at ``history_t_s`` [N,S] (seconds, one clock per
    window); earlier rows are ignored."""
    init, proc, meas = (x.numpy() for x in channel_noise(params.log_std(torch.float64), params.model))
    n, t = lead_s.shape
    mean, std = np.empty((n, t, 4)), np.empty((n, t, 4))
    _kernel(np.ascontiguousarray(history_boxes, dtype=np.float64), np.asarray(history_count, dtype=np.int64),
            np.ascontiguousarray(history_t_s, dtype=np.float64), np.ascontiguousarray(lead_s, dtype=np.float64),
            init, proc, meas, mean, std)
    return mean, std


@numba.njit(cache=True)
def _predict(x, P, dt, q, order):
    """x ← F x, P ← F P Fᵀ + Q for one channel (position noise per second: × Δt)."""
    if order == 2:
        x[0] += x[1] * dt
    else:
        x[0] += x[1] * dt + 0.5 * x[2] * dt * dt
        x[1] += x[2] * dt
    F = np.eye(order)
    F[0, 1] = dt
    if order == 3:
        F[0, 2] = 0.5 * dt * dt
        F[1, 2] = dt
    P[:, :] = F @ P @ F.T
    P[0, 0] += (q[0] * dt) ** 2
    for k in range(1, order):
        P[k, k] += q[k] ** 2


@numba.njit(cache=True)
def _kernel(boxes, count, t, lead, init, proc, meas, mean, std):
    n, s, _ = boxes.shape
    order = init.shape[1]
    eye = np.eye(order)
    for i in range(n):
        first = s - count[i]
        for c in range(4):
            x = np.zeros(order)
            x[0] = boxes[i, first, c]
            P = np.diag(init[c] ** 2)
            r2 = meas[c] ** 2
            for j in range(first, s):
                if j > first:
                    _predict(x, P, t[i, j] - t[i, j - 1], proc[c], order)
                K = P[:, 0] / (P[0, 0] + r2)
                innovation = boxes[i, j, c] - x[0]
                x += K * innovation
                IKH = eye.copy()
                IKH[:, 0] -= K
                P = IKH @ P @ IKH.T + r2 * np.outer(K, K)
                x[0] = min(max(x[0], 0.0), 1.0)
            prev = 0.0
            for k in range(lead.shape[1]):
                _predict(x, P, lead[i, k] - prev, proc[c], order)
                prev = lead[i, k]
                x[0] = min(max(x[0], 0.0), 1.0)
                mean[i, k, c] = x[0]
                std[i, k, c] = np.sqrt(P[0, 0] + r2)
