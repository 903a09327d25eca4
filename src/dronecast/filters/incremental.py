"""The CV and CA box filters for a few windows at a time, each on its own clock: numba kernels.

The streaming forecaster (:mod:`dronecast.deploy.online`) forecasts a handful of tracks per call, each with
its own box times and history length. The batched torch path (:mod:`dronecast.filters.kalman`)
pays for that with one gain computation per distinct Δt sequence; here every window runs the exact
channel recursion of docs/protocol.md (Kalman filters) on scalars (covariance, gain, Joseph-form
update, clamp of positions to [0, 1]), then rolls the state and its covariance forward: the same numbers as
:func:`~dronecast.filters.kalman.kalman_forecast` and
:func:`~dronecast.filters.predictive.kalman_forecast_std`, in microseconds per window.
:func:`box_forecast_px` is a forecaster's whole forecast of a box method (the filters, or last-four) in
one call, from its tracks' boxes to corners in pixels; the kernels it calls live here with it, because
numba's cache of a kernel does not see changes to another file's kernels it calls.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from dronecast.constants import LABEL_PERIOD_S
from dronecast.filters.kalman import channel_noise
from dronecast.filters.params import KalmanParams
from dronecast.filters.predictive import GRID_TOLERANCE


def filter_noise(params: KalmanParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The channel filters' std (init [4,n], process [4,n], measurement [4]) as float64 arrays."""
    return tuple(x.numpy() for x in channel_noise(params.log_std(torch.float64), params.model))


def filter_forecast_windows(history_boxes: np.ndarray, history_count: np.ndarray, history_t_s: np.ndarray,
                            lead_s: np.ndarray, params: KalmanParams | tuple,
                            default_period_s: float = LABEL_PERIOD_S) -> tuple[np.ndarray, np.ndarray]:
    """Forecast boxes and their std, both [N,T,4] (normalized cx, cy, w, h), at ``lead_s`` [N,T]
    seconds after each window's last box. Window i's history is its last ``history_count[i]``
    (>= 1) rows of ``history_boxes`` [N,S,4] at ``history_t_s`` [N,S] (seconds, one clock per
    window); earlier rows are ignored. ``params``: the filter, or its :func:`filter_noise`. The std
    is rolled on each window's label grid (the median step of its own history; see
    :mod:`dronecast.filters.predictive`), so it does not depend on the other leads asked for."""
    return filter_windows(history_boxes, history_count, history_t_s, lead_s, params, default_period_s)[:2]


def filter_windows(history_boxes: np.ndarray, history_count: np.ndarray, history_t_s: np.ndarray,
                   lead_s: np.ndarray, params: KalmanParams | tuple, default_period_s: float = LABEL_PERIOD_S
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`filter_forecast_windows`, and the filtered state at each window's last box [N,4,n]
    (per channel: position, velocity (, acceleration)), as :func:`~dronecast.filters.kalman.filter_history`."""
    init, proc, meas = filter_noise(params) if isinstance(params, KalmanParams) else params
    n, t = lead_s.shape
    mean, std, state = np.empty((n, t, 4)), np.empty((n, t, 4)), np.empty((n, 4, init.shape[1]))
    history_t_s = np.ascontiguousarray(history_t_s, dtype=np.float64)
    count = np.asarray(history_count, dtype=np.int64)
    filter_kernel(np.ascontiguousarray(history_boxes, dtype=np.float64), count, history_t_s,
            np.ascontiguousarray(lead_s, dtype=np.float64), init, proc, meas,
            float(default_period_s), mean, std, state)
    return mean, std, state


@numba.njit(cache=True)
def _window_period(t, first, default_s):
    """A window's label period: the median step of its own history times t[first:] (as
    :func:`~dronecast.filters.predictive.history_period_s`), ``default_s`` for a single box."""
    if t.shape[0] - first < 2:
        return default_s
    return np.median(t[first + 1 :] - t[first:-1])


@numba.njit(cache=True)
def _predict(x, P, tmp, dt, q, order):
    """x ← F x, P ← F P Fᵀ + Q for one channel (position noise per second: × Δt), in place."""
    half = 0.5 * dt * dt
    if order == 2:
        x[0] += x[1] * dt
    else:
        x[0] += x[1] * dt + half * x[2]
        x[1] += x[2] * dt
    for c in range(order):  # tmp = F P
        tmp[0, c] = P[0, c] + dt * P[1, c] + (half * P[2, c] if order == 3 else 0.0)
        tmp[1, c] = P[1, c] + (dt * P[2, c] if order == 3 else 0.0)
        if order == 3:
            tmp[2, c] = P[2, c]
    for r in range(order):  # P = tmp Fᵀ
        P[r, 0] = tmp[r, 0] + dt * tmp[r, 1] + (half * tmp[r, 2] if order == 3 else 0.0)
        P[r, 1] = tmp[r, 1] + (dt * tmp[r, 2] if order == 3 else 0.0)
        if order == 3:
            P[r, 2] = tmp[r, 2]
    P[0, 0] += (q[0] * dt) ** 2
    for k in range(1, order):
        P[k, k] += q[k] ** 2


@numba.njit(cache=True)
def _update(x, P, tmp, K, z, r2, order):
    """Measure the position z: gain, state, Joseph-form covariance (I − K h) P (I − K h)ᵀ + r² K Kᵀ."""
    s = P[0, 0] + r2
    for r in range(order):
        K[r] = P[r, 0] / s
    innovation = z - x[0]
    for r in range(order):
        x[r] += K[r] * innovation
    for r in range(order):  # tmp = (I − K h) P
        for c in range(order):
            tmp[r, c] = P[r, c] - K[r] * P[0, c]
    for r in range(order):  # P = tmp (I − K h)ᵀ + r² K Kᵀ
        for c in range(order):
            P[r, c] = tmp[r, c] - tmp[r, 0] * K[c] + r2 * K[r] * K[c]
    x[0] = min(max(x[0], 0.0), 1.0)


@numba.njit(cache=True)
def filter_kernel(boxes, count, t, lead, init, proc, meas, default_period_s, mean, std, state):
    """:func:`filter_windows` into ``mean``, ``std`` [N,T,4] and ``state`` [N,4,n] from float64 C arrays
    (``t``: the history's times relative to each window's last box; ``lead`` [N,T]): for other kernels."""
    n, s, _ = boxes.shape
    order = init.shape[1]
    x, K, spare = np.zeros(order), np.zeros(order), np.zeros(order)
    P, tmp = np.zeros((order, order)), np.zeros((order, order))
    P_filtered, P_grid, P_lead = np.zeros((order, order)), np.zeros((order, order)), np.zeros((order, order))
    for i in range(n):
        first = s - count[i]
        period = _window_period(t[i], first, default_period_s)
        for c in range(4):
            x[:] = 0.0
            x[0] = boxes[i, first, c]
            P[:, :] = 0.0
            for k in range(order):
                P[k, k] = init[c, k] ** 2
            r2 = meas[c] ** 2
            for j in range(first, s):
                if j > first:
                    _predict(x, P, tmp, t[i, j] - t[i, j - 1], proc[c], order)
                _update(x, P, tmp, K, boxes[i, j, c], r2, order)
            P_filtered[:, :] = P
            state[i, c, :] = x
            prev = 0.0
            for k in range(lead.shape[1]):  # the mean: straight to each asked time (exact for CV and CA)
                _predict(x, P, tmp, lead[i, k] - prev, proc[c], order)
                prev = lead[i, k]
                x[0] = min(max(x[0], 0.0), 1.0)
                mean[i, k, c] = x[0]
            # the spread: on the label grid up to each lead, then the rest (independent of the other leads)
            grid = 0
            P_grid[:, :] = P_filtered
            for k in range(lead.shape[1]):
                whole = max(int(np.floor(lead[i, k] / period + GRID_TOLERANCE)), 0)
                if whole < grid:
                    grid = 0
                    P_grid[:, :] = P_filtered
                while grid < whole:
                    _predict(spare, P_grid, tmp, period, proc[c], order)
                    grid += 1
                P_lead[:, :] = P_grid
                rest = lead[i, k] - whole * period
                if rest > GRID_TOLERANCE * period:
                    _predict(spare, P_lead, tmp, rest, proc[c], order)
                std[i, k, c] = np.sqrt(P_lead[0, 0] + r2)


@numba.njit(cache=True)
def last_four_kernel(boxes, count, t, lead, mean):
    """The last-four line (:func:`~dronecast.filters.extrapolate.last_four_forecast`) of each window's last
    min(count, 4) boxes into ``mean`` [N,T,4] (one box: held), from float64 C arrays as :func:`filter_kernel`
    takes them: for the streaming forecaster's few windows, without NumPy's per-call cost."""
    n, s, _ = boxes.shape
    for i in range(n):
        points = min(count[i], 4)
        first = s - points
        t_mean = 0.0
        for j in range(first, s):
            t_mean += t[i, j]
        t_mean /= points
        t_ss = 0.0
        for j in range(first, s):
            t_ss += (t[i, j] - t_mean) ** 2
        for c in range(4):
            slope = 0.0
            if points > 1:
                b_mean = 0.0
                for j in range(first, s):
                    b_mean += boxes[i, j, c]
                b_mean /= points
                for j in range(first, s):
                    slope += (t[i, j] - t_mean) * (boxes[i, j, c] - b_mean)
                slope /= t_ss
            for k in range(lead.shape[1]):
                mean[i, k, c] = boxes[i, s - 1, c] + slope * (lead[i, k] - t[i, s - 1])


@numba.njit(cache=True)
def corners_px(mean, std, scale, xyxy, spread, no_spread):
    """Forecasts [N,T,4] (normalized cx, cy, w, h and their std) → corners x1 y1 x2 y2 and their std in px
    (as :func:`~dronecast.boxes.to_corners` and :func:`~dronecast.boxes.corner_std`, in one call: the
    streaming forecaster's few windows without NumPy's per-call cost), and which tracks have no spread
    [N] (a NaN: last-four without a calibration)."""
    for i in range(mean.shape[0]):
        missing = False
        for k in range(mean.shape[1]):
            for c in range(2):
                centre, half = mean[i, k, c] * scale[c], 0.5 * mean[i, k, c + 2] * scale[c + 2]
                xyxy[i, k, c], xyxy[i, k, c + 2] = centre - half, centre + half
                s = np.sqrt(std[i, k, c] ** 2 + std[i, k, c + 2] ** 2 / 4)
                spread[i, k, c], spread[i, k, c + 2] = s * scale[c], s * scale[c + 2]
                missing = missing or np.isnan(s)
        no_spread[i] = missing


@numba.njit(cache=True)
def box_forecast_px(last_four, boxes, count, t_s, last_s, now_s, horizons_s, init, proc, meas, scale, times_s,
                    xyxy, spread, no_spread):
    """A box method's whole forecast of N tracks in one call (a filter's, or last-four's with
    ``last_four``): their boxes [N,S,4] (normalized, newest last; the last ``count`` [N] theirs) at
    ``t_s`` [N,S], forecast for ``horizons_s`` [T] after ``now_s`` (NaN: each track's last box,
    ``last_s`` [N]) into ``times_s`` [N,T] and corners and their std in px (as :func:`corners_px`).
    Returns the smallest lead (s); at or below 0 nothing but ``times_s`` was written."""
    n, s, _ = boxes.shape
    t_rel, lead = np.empty((n, s)), np.empty((n, horizons_s.shape[0]))
    smallest = np.inf
    for i in range(n):
        for j in range(s):
            t_rel[i, j] = t_s[i, j] - last_s[i]
        base = last_s[i] if np.isnan(now_s) else now_s
        for k in range(horizons_s.shape[0]):
            times_s[i, k] = base + horizons_s[k]
            lead[i, k] = times_s[i, k] - last_s[i]
            smallest = min(smallest, lead[i, k])
    if smallest <= 0:
        return smallest
    mean, std = np.empty((*lead.shape, 4)), np.empty((*lead.shape, 4))
    if last_four:
        last_four_kernel(boxes, count, t_rel, lead, mean)
        std[:] = np.nan  # no spread without a calibration
    else:
        filter_kernel(boxes, count, t_rel, lead, init, proc, meas, LABEL_PERIOD_S, mean, std,
                      np.empty((n, 4, init.shape[1])))
    corners_px(mean, std, scale, xyxy, spread, no_spread)
    return smallest
