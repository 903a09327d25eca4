"""Forecasting for users who bring their own tracker: boxes in pixels, times in seconds.

>>> import numpy as np
>>> t = np.arange(13) / 30
>>> boxes = np.stack([600 + 90 * t, 350 + 0 * t, 640 + 90 * t, 380 + 0 * t], 1)  # x1 y1 x2 y2 moving right at 90 px/s
>>> future = forecast_boxes(boxes, t, t[-1] + np.array([0.5]))
>>> np.round(future, 0).tolist()
[[680.0, 350.0, 720.0, 380.0]]
>>> np.round(forecast_boxes(boxes, t, t[-1] + np.array([0.5]), method="last_four"), 0).tolist()
[[681.0, 350.0, 721.0, 380.0]]
>>> future, std = forecast_boxes(boxes, t, t[-1] + np.array([0.1, 0.5]), return_std=True)
>>> bool(std[1, 0] > std[0, 0] > 0)  # px; wider the further ahead
True
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dronecast.boxes import corner_std, in_pixels, normalized, to_centre_size, to_corners
from dronecast.datasets.root import FRED_SENSOR_PX
from dronecast.errors import DronecastError
from dronecast.filters.extrapolate import last_four_forecast
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import DEFAULT_PRESET, KalmanParams, load_kalman_params
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.metrics.uncertainty import Calibration, load_calibration

METHODS = ("cv", "ca", "last_four")


def forecast_boxes(
    history_xyxy_px: np.ndarray,
    history_t_s: np.ndarray,
    future_t_s: np.ndarray,
    method: str = "cv",
    params: KalmanParams | str = DEFAULT_PRESET,
    frame_size_px: tuple[int, int] = FRED_SENSOR_PX,
    return_std: bool = False,
    calibration: Calibration | str | Path | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Forecast corner boxes (x1, y1, x2, y2) in pixels at ``future_t_s``.

    history_xyxy_px [S,4] or [N,S,4] (oldest first); history_t_s [S] or [N,S] and future_t_s
    [T] or [N,T] on one clock (any origin, seconds). ``method`` is "cv", "ca" (Kalman filters
    with ``params``: a preset name, a parameter file or :class:`KalmanParams`) or "last_four".
    Returns [T,4] or [N,T,4] in pixels of a frame of ``frame_size_px`` (width, height).

    ``return_std``: also return the standard deviation of each corner coordinate, same shape, in
    px: the filter's own predictive spread (Gaussian; the 90 % interval is ±1.645 σ), multiplied by
    ``calibration`` when given (a :class:`~dronecast.metrics.uncertainty.Calibration`, or the
    ``<stem>_calibration.json`` that ``dronecast baselines --json`` writes, its entry for this
    method). Its per-step factors apply to the nearest future step of the 30 Hz label grid, so
    leads beyond the calibrated horizon take the last step's. last_four has no spread of its own
    and needs a calibration.
    """
    if method not in METHODS:
        raise DronecastError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    boxes = np.asarray(history_xyxy_px, dtype=np.float64)
    single = boxes.ndim == 2
    boxes = boxes[None] if single else boxes
    n = boxes.shape[0]
    ht = np.broadcast_to(np.asarray(history_t_s, dtype=np.float64), boxes.shape[:2])
    ft = np.asarray(future_t_s, dtype=np.float64)
    ft = np.broadcast_to(ft if ft.ndim == 2 else ft[None], (n, ft.shape[-1]))
    if boxes.shape[-1] != 4 or boxes.shape[1] < 1:
        raise DronecastError(f"history boxes must be [S,4] or [N,S,4] with S >= 1, got {boxes.shape}")
    if not (np.isfinite(boxes).all() and np.isfinite(ht).all() and np.isfinite(ft).all()):
        raise DronecastError("history boxes and times must be finite")
    if (np.diff(ht, axis=1) <= 0).any():
        raise DronecastError("history times must increase strictly")
    norm = normalized(to_centre_size(boxes), frame_size_px)
    t_last = ht[:, -1:]
    args = [torch.from_numpy(np.ascontiguousarray(a)) for a in (norm, ht - t_last, ft - t_last)]
    chosen = None
    with torch.no_grad():
        if method == "last_four":
            if boxes.shape[1] < 2:
                raise DronecastError("the last-four extrapolator needs at least 2 history boxes")
            pred = last_four_forecast(*args)
        else:
            chosen = params if isinstance(params, KalmanParams) else load_kalman_params(params).get(method)
            if chosen is None or chosen.model != method:
                raise DronecastError(f"no {method} Kalman parameters in {params}")
            pred = kalman_forecast(*args, chosen)
        std = _box_std(method, chosen, calibration, args[1], args[2]) if return_std else None
    out = to_corners(in_pixels(pred.numpy(), frame_size_px))
    if not return_std:
        return out[0] if single else out
    corner = in_pixels(corner_std(std), frame_size_px)
    return (out[0], corner[0]) if single else (out, corner)


def _box_std(method: str, params: KalmanParams | None, calibration, history_t_s, future_t_s) -> np.ndarray:
    """Std [N,T,4] of (cx, cy, w, h), normalized: the filter's own, calibrated when asked."""
    if params is not None:
        std = kalman_forecast_std(history_t_s, future_t_s, params).numpy()
    else:
        std = np.full((*future_t_s.shape, 4), np.nan)
    if calibration is None:
        if method == "last_four":
            raise DronecastError("the last-four extrapolator has no spread of its own: pass calibration= (the "
                                 "<stem>_calibration.json of 'dronecast baselines --json')")
        return std
    key = "last_four" if method == "last_four" else f"{method}_kalman"
    return load_calibration(calibration, key).apply_at_leads(std, future_t_s.numpy())
