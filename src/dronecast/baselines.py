"""Evaluating forecasters on windows under one protocol (SPEC §3–4): last-four, CV and CA Kalman.

Forecasts are computed once for the longest horizon and cut for shorter ones, so every horizon
is scored on exactly the same windows. Work is chunked so memory stays bounded on all of FRED.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from dronecast.errors import DronecastError
from dronecast.extrapolate import last_four_forecast
from dronecast.fred.annotations import LABEL_PERIOD_S
from dronecast.kalman import kalman_forecast
from dronecast.kalman_params import KalmanParams
from dronecast.metrics import step_errors
from dronecast.windows import Windows

# history [N,S,4], history times [N,S], future times [N,T] → boxes [N,T,4]
Forecaster = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
CHUNK_WINDOWS = 32_768


def horizon_steps(horizon_s: float) -> int:
    """Future boxes in a horizon: 0.4 s → 12, 0.8 s → 24."""
    steps = int(round(horizon_s / LABEL_PERIOD_S))
    if steps < 1 or abs(steps * LABEL_PERIOD_S - horizon_s) > 1e-3:
        raise DronecastError(f"horizon {horizon_s} s is not a positive multiple of the label period "
                             f"{LABEL_PERIOD_S} s (e.g. 0.4 or 0.8)")
    return steps


def baseline_forecasters(kalman: dict[str, KalmanParams]) -> dict[str, Forecaster]:
    """The Table 1 baselines by result key: ``cv_kalman``, ``ca_kalman`` (when given) and ``last_four``."""
    out: dict[str, Forecaster] = {}
    for model in ("cv", "ca"):
        if model in kalman:
            params = kalman[model]
            out[f"{model}_kalman"] = lambda hb, ht, ft, p=params: kalman_forecast(hb, ht, ft, p)
    out["last_four"] = last_four_forecast
    return out


def evaluate(
    forecasters: dict[str, Forecaster | torch.Tensor], windows: Windows, horizons_s: Iterable[float] = (0.4, 0.8)
) -> dict[str, dict[str, dict]]:
    """Metrics per horizon ("0.4", "0.8") and method, with per-step curves. A method may also be
    given as its forecasts [N,T,4] for ``windows`` (e.g. a trained model's).

    Returns ``{horizon: {method: {ade_bb_px, fde_bb_px, ade_center_px, fde_center_px, miou,
    windows, curves: {center_px, bb_px, iou}}}}``.
    """
    horizons = {f"{h:g}": horizon_steps(h) for h in horizons_s}
    if len(windows) == 0:
        raise DronecastError("no windows to evaluate")
    longest = max(horizons.values())
    if longest > windows.future_boxes.shape[1]:
        raise DronecastError(f"windows hold {windows.future_boxes.shape[1]} future boxes, {longest} needed")
    sums = {name: {k: np.zeros(longest) for k in ("center_px", "bb_px", "iou")} for name in forecasters}
    with torch.no_grad():
        for start in range(0, len(windows), CHUNK_WINDOWS):
            part = windows.take(slice(start, start + CHUNK_WINDOWS)).horizon(longest)
            hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                              (part.history_boxes, part.history_t_s, part.future_t_s, part.future_boxes))
            for name, forecast in forecasters.items():
                if isinstance(forecast, torch.Tensor):
                    pred = forecast[start : start + CHUNK_WINDOWS, :longest].to(fb.dtype)
                else:
                    pred = forecast(hb, ht, ft)
                for key, err in step_errors(pred, fb).items():
                    sums[name][key] += err.sum(0).numpy()
    n = len(windows)
    results: dict[str, dict[str, dict]] = {}
    for label, steps in horizons.items():
        results[label] = {}
        for name, s in sums.items():
            curves = {k: (v[:steps] / n).tolist() for k, v in s.items()}
            results[label][name] = {
                "ade_bb_px": float(np.mean(curves["bb_px"])),
                "fde_bb_px": curves["bb_px"][-1],
                "ade_center_px": float(np.mean(curves["center_px"])),
                "fde_center_px": curves["center_px"][-1],
                "miou": float(np.mean(curves["iou"])),
                "windows": n,
                "curves": curves,
            }
    return results
