"""Scoring forecasts under one protocol (SPEC §3–4): horizons, metrics in pixels of the sensor (FRED:
1280×720; an imported root: its own, carried by the windows), and :func:`evaluate`, which scores any
forecasters (the baselines, trained models' forecasts) on the same windows.

Metrics take normalized center-size boxes [N,T,4] and return torch values, so the same code serves
evaluation and the differentiable fitting objective. Forecasts are computed once for the longest
horizon and cut for shorter ones, so every horizon is scored on exactly the same windows; work is
chunked so memory stays bounded on all of FRED.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from dronecast.constants import HORIZONS_S
from dronecast.datasets.root import FRED_FRAME, FRED_SENSOR_PX, Frame
from dronecast.errors import DronecastError
from dronecast.filters.extrapolate import last_four_forecast
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.objective import ADE_WEIGHT, IOU_WEIGHT
from dronecast.filters.params import KalmanParams
from dronecast.uncertainty import LEVELS, SCORES, Calibration, fit_calibration, interval_scores, reliability_counts
from dronecast.windows import Windows


def to_pixels(boxes: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> torch.Tensor:
    """Normalized (cx, cy, w, h) [...,4] → pixels of a ``sensor_px`` (width, height) frame."""
    w, h = sensor_px
    return boxes * torch.tensor([w, h, w, h], dtype=boxes.dtype, device=boxes.device)


def box_iou(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """IoU of center-size boxes [...,4] (any consistent unit); 0 where the union is 0.

    A negative width or height (possible for an unclamped extrapolation) counts as 0.
    """
    def corners(b):
        half = b[..., 2:].clamp(min=0) / 2
        return b[..., :2] - half, b[..., :2] + half

    p_lo, p_hi = corners(pred)
    t_lo, t_hi = corners(true)
    overlap = (torch.minimum(p_hi, t_hi) - torch.maximum(p_lo, t_lo)).clamp(min=0).prod(-1)
    union = (p_hi - p_lo).prod(-1) + (t_hi - t_lo).prod(-1) - overlap
    return torch.where(union > 0, overlap / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(union))


def step_errors(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                ) -> dict[str, torch.Tensor]:
    """Per window and step [N,T]: center error, box (4-vector) error in px, and IoU."""
    p, t = to_pixels(pred, sensor_px), to_pixels(true, sensor_px)
    return {
        "center_px": torch.linalg.vector_norm(p[..., :2] - t[..., :2], dim=-1),
        "bb_px": torch.linalg.vector_norm(p - t, dim=-1),
        "iou": box_iou(p, t),
    }


def forecast_metrics(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                     ) -> dict[str, torch.Tensor]:
    """ADE/FDE (box and center, px) and mIoU over windows and future steps; tensors of shape []."""
    e = step_errors(pred, true, sensor_px)
    return {
        "ade_bb_px": e["bb_px"].mean(),
        "fde_bb_px": e["bb_px"][:, -1].mean(),
        "ade_center_px": e["center_px"].mean(),
        "fde_center_px": e["center_px"][:, -1].mean(),
        "miou": e["iou"].mean(),
    }


def metric_curves(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                  ) -> dict[str, torch.Tensor]:
    """Per-horizon-step curves [T]: mean center error, box error (px) and IoU at each future step."""
    return {name: v.mean(0) for name, v in step_errors(pred, true, sensor_px).items()}


def summarize(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> dict[str, float]:
    """:func:`forecast_metrics` as plain floats plus the window count (the results-JSON entry)."""
    with torch.no_grad():
        out = {k: float(v) for k, v in forecast_metrics(pred, true, sensor_px).items()}
    out["windows"] = int(pred.shape[0])
    return out


def kalman_objective(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                     ) -> torch.Tensor:
    """The paper's tuning objective J = FDE_C + 0.25·ADE_C − 100·mIoU (px)."""
    return objective_j(forecast_metrics(pred, true, sensor_px))


def objective_j(metrics: dict):
    """J = FDE_C + 0.25·ADE_C − 100·mIoU of a metrics dict (floats or tensors): the filters' tuning
    objective, and what a trained row's checkpoint is chosen on."""
    return metrics["fde_center_px"] + ADE_WEIGHT * metrics["ade_center_px"] - IOU_WEIGHT * metrics["miou"]

# history [N,S,4], history times [N,S], future times [N,T] → boxes [N,T,4], or (boxes, std [N,T,4])
# for a probabilistic forecaster (dronecast.uncertainty: NaN std where a channel has none)
Forecaster = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor | tuple[torch.Tensor, torch.Tensor]]
CHUNK_WINDOWS = 32_768


def horizon_steps(horizon_s: float, frame: Frame = FRED_FRAME) -> int:
    """Future boxes in a horizon at ``frame``'s label rate: 0.4 s → 12, 0.8 s → 24 at FRED's 30 Hz."""
    return frame.horizon_steps(horizon_s)


def baseline_forecasters(kalman: dict[str, KalmanParams]) -> dict[str, Forecaster]:
    """The box-only baselines by result key, each giving (boxes, std): ``cv_kalman``, ``ca_kalman``,
    ``centre_kalman`` (the plain centre filter of the RPM paper; each when ``kalman`` has its set;
    std from the filter's own covariance, NaN for the centre filter's held size) and ``last_four``
    (std all NaN: calibration gives it an empirical one). The RPM-modulated filter reads events:
    :func:`dronecast.stages.rpm_forecasts`."""
    from dronecast.filters.predictive import kalman_forecast_std
    from dronecast.filters.rpm_kalman import centre_forecast, centre_forecast_std

    out: dict[str, Forecaster] = {}
    for model in ("cv", "ca"):
        if model in kalman:
            out[f"{model}_kalman"] = lambda hb, ht, ft, p=kalman[model]: (kalman_forecast(hb, ht, ft, p),
                                                                          kalman_forecast_std(ht, ft, p))
    if "centre" in kalman:
        out["centre_kalman"] = lambda hb, ht, ft, p=kalman["centre"]: (centre_forecast(hb, ht, ft, p),
                                                                       centre_forecast_std(hb, ht, ft, p))
    out["last_four"] = lambda hb, ht, ft: (last_four_forecast(hb, ht, ft), torch.full(
        (*ft.shape, 4), float("nan"), dtype=hb.dtype))
    return out


def forecast_windows(forecast: Forecaster, windows: Windows, steps: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """All forecasts of ``forecast`` for ``windows`` at their first ``steps`` future times, chunked:
    (boxes [N,T,4], std [N,T,4] or None for a point forecaster)."""
    means, stds = [], []
    with torch.no_grad():
        for start in range(0, len(windows), CHUNK_WINDOWS):
            part = windows.take(slice(start, start + CHUNK_WINDOWS)).horizon(steps)
            out = forecast(*(torch.from_numpy(np.ascontiguousarray(a)) for a in
                             (part.history_boxes, part.history_t_s, part.future_t_s)))
            mean, std = out if isinstance(out, tuple) else (out, None)
            means.append(mean)
            stds.append(std)
    if not means:
        raise DronecastError("no windows to forecast")
    return torch.cat(means), None if stds[0] is None else torch.cat(stds)


def calibrate_forecasters(forecasters: dict[str, Forecaster | object], held_out: Windows, steps: int
                          ) -> tuple[dict[str, Forecaster | object], dict[str, Calibration]]:
    """Each forecaster function wrapped to give calibrated (boxes, std), the calibration fitted on
    its forecasts for the ``held_out`` windows (train-eval, never test) over ``steps`` future steps.
    Forecasts given as tensors are passed through unchanged (a trained run calibrates its own)."""
    out, calibrations = dict(forecasters), {}
    for name, forecast in forecasters.items():
        if isinstance(forecast, torch.Tensor | tuple):
            continue
        mean, std = forecast_windows(forecast, held_out, steps)
        true = torch.from_numpy(np.ascontiguousarray(held_out.horizon(steps).future_boxes))
        calibration = calibrations[name] = fit_calibration(mean, true, std, frame=held_out.frame)

        def calibrated(hb, ht, ft, f=forecast, c=calibration):
            result = f(hb, ht, ft)
            mean, std = result if isinstance(result, tuple) else (result, None)
            return mean, c.apply(std, mean)

        out[name] = calibrated
    return out, calibrations


def evaluate(
    forecasters: dict[str, Forecaster | torch.Tensor | tuple[torch.Tensor, torch.Tensor]], windows: Windows,
    horizons_s: Iterable[float] = HORIZONS_S
) -> dict[str, dict[str, dict]]:
    """Metrics per horizon ("0.4", "0.8") and method, with per-step curves. A method may also be
    given as its forecasts [N,T,4] for ``windows`` (e.g. a trained model's), or as (boxes, std).

    Returns ``{horizon: {method: {ade_bb_px, fde_bb_px, ade_center_px, fde_center_px, miou,
    windows, curves: {center_px, bb_px, iou}}}}``; a method whose std is complete (no NaN) also has
    the scores of :data:`dronecast.uncertainty.SCORES` (means over steps, and their curves) and
    ``reliability``: ``{levels, center}``, the share of true centres inside each level's ellipse.
    """
    horizons = {f"{h:g}": horizon_steps(h, windows.frame) for h in horizons_s}
    sensor = windows.frame.sensor_px
    if len(windows) == 0:
        raise DronecastError("no windows to evaluate")
    longest = max(horizons.values())
    if longest > windows.future_boxes.shape[1]:
        raise DronecastError(f"windows hold {windows.future_boxes.shape[1]} future boxes, {longest} needed")
    sums = {name: {k: np.zeros(longest) for k in ("center_px", "bb_px", "iou")} for name in forecasters}
    spread = dict.fromkeys(forecasters, True)  # methods whose std is complete in every chunk so far
    with torch.no_grad():
        for start in range(0, len(windows), CHUNK_WINDOWS):
            part = windows.take(slice(start, start + CHUNK_WINDOWS)).horizon(longest)
            hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                              (part.history_boxes, part.history_t_s, part.future_t_s, part.future_boxes))
            for name, forecast in forecasters.items():
                if isinstance(forecast, torch.Tensor | tuple):
                    out = tuple(f[start : start + CHUNK_WINDOWS, :longest].to(fb.dtype) for f in
                                (forecast if isinstance(forecast, tuple) else (forecast,)))
                else:
                    out = forecast(hb, ht, ft)
                    out = out if isinstance(out, tuple) else (out,)
                pred = out[0]
                for key, err in step_errors(pred, fb, sensor).items():
                    sums[name][key] += err.sum(0).numpy()
                spread[name] = spread[name] and len(out) == 2 and not bool(torch.isnan(out[1]).any())
                if spread[name]:
                    for key, score in interval_scores(pred, out[1].to(fb.dtype), fb, sensor).items():
                        sums[name][key] = sums[name].get(key, 0) + score.sum(0).numpy()
                    sums[name]["reliability"] = sums[name].get("reliability", 0) + reliability_counts(
                        pred, out[1].to(fb.dtype), fb, sensor).numpy()
    n = len(windows)
    inside = {name: s.pop("reliability", None) for name, s in sums.items()}  # [T, levels] counts
    results: dict[str, dict[str, dict]] = {}
    for label, steps in horizons.items():
        results[label] = {}
        for name, s in sums.items():
            curves = {k: (v[:steps] / n).tolist() for k, v in s.items() if spread[name] or k not in SCORES}
            results[label][name] = {
                "ade_bb_px": float(np.mean(curves["bb_px"])),
                "fde_bb_px": curves["bb_px"][-1],
                "ade_center_px": float(np.mean(curves["center_px"])),
                "fde_center_px": curves["center_px"][-1],
                "miou": float(np.mean(curves["iou"])),
                "windows": n,
            }
            if spread[name]:
                results[label][name] |= {k: float(np.mean(curves[k])) for k in SCORES}
                results[label][name]["reliability"] = {
                    "levels": list(LEVELS), "center": (inside[name][:steps].mean(0) / n).tolist()}
            results[label][name]["curves"] = curves
    return results
