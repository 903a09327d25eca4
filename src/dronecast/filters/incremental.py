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
def _cv_predict(p00, p01, p10, p11, dt, q0, q1):
    """P ← F P Fᵀ + Q for one CV channel (order 2; P as four numbers, row-major), position noise per second
    (× Δt): F = [[1, Δt], [0, 1]], Q = diag((q0 Δt)², q1²)."""
    a00, a01 = p00 + dt * p10, p01 + dt * p11
    return a00 + dt * a01 + (q0 * dt) ** 2, a01, p10 + dt * p11, p11 + q1**2


@numba.njit(cache=True)
def _cv_channel(boxes, t, lead, init, proc, meas, period, first, i, c, mean, std, state):
    """:func:`filter_kernel`'s work for one channel ``c`` of window ``i`` of the CV filter, on scalars:
    filter the history (the Joseph-form update of the measured position, then the clamp of the position
    to [0, 1]), roll the state straight to each lead for the mean and the covariance on the window's
    label grid (then the rest of the way) for the std."""
    s = boxes.shape[1]
    q0, q1, r2 = proc[c, 0], proc[c, 1], meas[c] ** 2
    x0, x1 = boxes[i, first, c], 0.0
    p00, p01, p10, p11 = init[c, 0] ** 2, 0.0, 0.0, init[c, 1] ** 2
    for j in range(first, s):
        if j > first:
            dt = t[i, j] - t[i, j - 1]
            x0 += x1 * dt
            p00, p01, p10, p11 = _cv_predict(p00, p01, p10, p11, dt, q0, q1)
        # the measured position: gain, state, Joseph-form covariance (I − K h) P (I − K h)ᵀ + r² K Kᵀ
        total = p00 + r2
        k0, k1 = p00 / total, p10 / total
        innovation = boxes[i, j, c] - x0
        x0 += k0 * innovation
        x1 += k1 * innovation
        t00, t01, t10, t11 = p00 - k0 * p00, p01 - k0 * p01, p10 - k1 * p00, p11 - k1 * p01
        p00, p01 = t00 - t00 * k0 + r2 * k0 * k0, t01 - t00 * k1 + r2 * k0 * k1
        p10, p11 = t10 - t10 * k0 + r2 * k1 * k0, t11 - t10 * k1 + r2 * k1 * k1
        x0 = min(max(x0, 0.0), 1.0)
    state[i, c, 0], state[i, c, 1] = x0, x1
    prev = 0.0
    for k in range(lead.shape[1]):  # the mean: straight to each asked time
        x0 += x1 * (lead[i, k] - prev)
        prev = lead[i, k]
        x0 = min(max(x0, 0.0), 1.0)
        mean[i, k, c] = x0
    grid = 0  # the spread: on the label grid up to each lead, then the rest
    g00, g01, g10, g11 = p00, p01, p10, p11
    for k in range(lead.shape[1]):
        whole = max(int(np.floor(lead[i, k] / period + GRID_TOLERANCE)), 0)
        if whole < grid:
            grid = 0
            g00, g01, g10, g11 = p00, p01, p10, p11
        while grid < whole:
            g00, g01, g10, g11 = _cv_predict(g00, g01, g10, g11, period, q0, q1)
            grid += 1
        l00 = g00
        rest = lead[i, k] - whole * period
        if rest > GRID_TOLERANCE * period:
            l00 = _cv_predict(g00, g01, g10, g11, rest, q0, q1)[0]
        std[i, k, c] = np.sqrt(l00 + r2)


@numba.njit(cache=True)
def _ca_predict(p, dt, q0, q1, q2):
    """:func:`_cv_predict` for a CA channel (order 3; P a 9-tuple, row-major): F = [[1, Δt, Δt²/2], [0, 1, Δt],
    [0, 0, 1]], Q = diag((q0 Δt)², q1², q2²)."""
    half = 0.5 * dt * dt
    p00, p01, p02, p10, p11, p12, p20, p21, p22 = p
    a00, a01, a02 = p00 + dt * p10 + half * p20, p01 + dt * p11 + half * p21, p02 + dt * p12 + half * p22
    a10, a11, a12 = p10 + dt * p20, p11 + dt * p21, p12 + dt * p22
    a20, a21, a22 = p20, p21, p22
    return (a00 + dt * a01 + half * a02 + (q0 * dt) ** 2, a01 + dt * a02, a02,
            a10 + dt * a11 + half * a12, a11 + dt * a12 + q1**2, a12,
            a20 + dt * a21 + half * a22, a21 + dt * a22, a22 + q2**2)


@numba.njit(cache=True)
def _ca_channel(boxes, t, lead, init, proc, meas, period, first, i, c, mean, std, state):
    """:func:`_cv_channel` for the CA filter: the covariance as nine numbers."""
    s = boxes.shape[1]
    q0, q1, q2, r2 = proc[c, 0], proc[c, 1], proc[c, 2], meas[c] ** 2
    x0, x1, x2 = boxes[i, first, c], 0.0, 0.0
    p = (init[c, 0] ** 2, 0.0, 0.0, 0.0, init[c, 1] ** 2, 0.0, 0.0, 0.0, init[c, 2] ** 2)
    for j in range(first, s):
        if j > first:
            dt = t[i, j] - t[i, j - 1]
            x0 += x1 * dt + 0.5 * dt * dt * x2
            x1 += x2 * dt
            p = _ca_predict(p, dt, q0, q1, q2)
        p00, p01, p02, p10, p11, p12, p20, p21, p22 = p
        total = p00 + r2
        k0, k1, k2 = p00 / total, p10 / total, p20 / total
        innovation = boxes[i, j, c] - x0
        x0 += k0 * innovation
        x1 += k1 * innovation
        x2 += k2 * innovation
        t00, t01, t02 = p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02
        t10, t11, t12 = p10 - k1 * p00, p11 - k1 * p01, p12 - k1 * p02
        t20, t21, t22 = p20 - k2 * p00, p21 - k2 * p01, p22 - k2 * p02
        p = (t00 - t00 * k0 + r2 * k0 * k0, t01 - t00 * k1 + r2 * k0 * k1, t02 - t00 * k2 + r2 * k0 * k2,
             t10 - t10 * k0 + r2 * k1 * k0, t11 - t10 * k1 + r2 * k1 * k1, t12 - t10 * k2 + r2 * k1 * k2,
             t20 - t20 * k0 + r2 * k2 * k0, t21 - t20 * k1 + r2 * k2 * k1, t22 - t20 * k2 + r2 * k2 * k2)
        x0 = min(max(x0, 0.0), 1.0)
    state[i, c, 0], state[i, c, 1], state[i, c, 2] = x0, x1, x2
    prev = 0.0
    for k in range(lead.shape[1]):  # the mean: straight to each asked time (exact for CA)
        dt = lead[i, k] - prev
        x0 += x1 * dt + 0.5 * dt * dt * x2
        x1 += x2 * dt
        prev = lead[i, k]
        x0 = min(max(x0, 0.0), 1.0)
        mean[i, k, c] = x0
    grid, g = 0, p  # the spread: on the label grid up to each lead, then the rest
    for k in range(lead.shape[1]):
        whole = max(int(np.floor(lead[i, k] / period + GRID_TOLERANCE)), 0)
        if whole < grid:
            grid, g = 0, p
        while grid < whole:
            g = _ca_predict(g, period, q0, q1, q2)
            grid += 1
        l00 = g[0]
        rest = lead[i, k] - whole * period
        if rest > GRID_TOLERANCE * period:
            l00 = _ca_predict(g, rest, q0, q1, q2)[0]
        std[i, k, c] = np.sqrt(l00 + r2)


@numba.njit(cache=True)
def filter_kernel(boxes, count, t, lead, init, proc, meas, default_period_s, mean, std, state):
    """:func:`filter_windows` into ``mean``, ``std`` [N,T,4] and ``state`` [N,4,n] from float64 C arrays
    (``t``: the history's times relative to each window's last box; ``lead`` [N,T]): for other kernels.
    Each channel of each window runs on scalars (the covariance as 4 or 9 numbers)."""
    n, s, _ = boxes.shape
    for i in range(n):
        first = s - count[i]
        period = _window_period(t[i], first, default_period_s)
        for c in range(4):
            if init.shape[1] == 2:
                _cv_channel(boxes, t, lead, init, proc, meas, period, first, i, c, mean, std, state)
            else:
                _ca_channel(boxes, t, lead, init, proc, meas, period, first, i, c, mean, std, state)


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
