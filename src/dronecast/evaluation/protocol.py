"""Scoring forecasts under one protocol (SPEC §3–4): :func:`evaluate` scores any forecasters (the
baselines, trained models' forecasts) on the same windows with the metrics of
:mod:`dronecast.metrics`, in pixels of the windows' sensor. Forecasts are computed once for the longest
horizon and cut for shorter ones, so every horizon is scored on exactly the same windows; work is
chunked so memory stays bounded on all of FRED.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from dronecast.constants import HORIZONS_S
from dronecast.errors import DronecastError
from dronecast.filters.extrapolate import last_four_forecast
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import KalmanParams
from dronecast.metrics.accuracy import step_errors
from dronecast.metrics.uncertainty import (
    LEVELS,
    SCORES,
    Calibration,
    fit_calibration,
    interval_scores,
    reliability_counts,
)
from dronecast.windows import Windows

# history [N,S,4], history times [N,S], future times [N,T] → boxes [N,T,4], or (boxes, std [N,T,4])
# for a probabilistic forecaster (dronecast.metrics.uncertainty: NaN std where a channel has none)
ForecastFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor | tuple[torch.Tensor, torch.Tensor]]
CHUNK_WINDOWS = 32_768


def baseline_forecasters(kalman: dict[str, KalmanParams]) -> dict[str, ForecastFn]:
    """The box-only baselines by result key, each giving (boxes, std): ``cv_kalman``, ``ca_kalman``,
    ``centre_kalman`` (the plain centre filter of the RPM paper; each when ``kalman`` has its set;
    std from the filter's own covariance, NaN for the centre filter's held size) and ``last_four``
    (std all NaN: calibration gives it an empirical one). The RPM-modulated filter reads events:
    :func:`dronecast.pipeline.stages.rpm_forecasts`."""
    from dronecast.filters.predictive import kalman_forecast_std
    from dronecast.filters.rpm_kalman import centre_forecast, centre_forecast_std

    out: dict[str, ForecastFn] = {}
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


def forecast_windows(forecast: ForecastFn, windows: Windows, steps: int) -> tuple[torch.Tensor, torch.Tensor | None]:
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


def calibrate_forecasters(forecasters: dict[str, ForecastFn | object], held_out: Windows, steps: int
                          ) -> tuple[dict[str, ForecastFn | object], dict[str, Calibration]]:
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
    forecasters: dict[str, ForecastFn | torch.Tensor | tuple[torch.Tensor, torch.Tensor]], windows: Windows,
    horizons_s: Iterable[float] = HORIZONS_S
) -> dict[str, dict[str, dict]]:
    """Metrics per horizon ("0.4", "0.8") and method, with per-step curves. A method may also be
    given as its forecasts [N,T,4] for ``windows`` (e.g. a trained model's), or as (boxes, std).

    Returns ``{horizon: {method: {ade_bb_px, fde_bb_px, ade_center_px, fde_center_px, miou,
    windows, curves: {center_px, bb_px, iou}}}}``; a method whose std is complete (no NaN) also has
    the scores of :data:`dronecast.metrics.uncertainty.SCORES` (means over steps, and their curves) and
    ``reliability``: ``{levels, center}``, the share of true centres inside each level's ellipse.
    """
    horizons = {f"{h:g}": windows.frame.horizon_steps(h) for h in horizons_s}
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
