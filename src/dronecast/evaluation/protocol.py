"""Scoring forecasts under one protocol (docs/protocol.md: Metrics, Kalman filters), the one place a
results number is computed: a method set (:func:`baseline_forecasters`, trained rows' forecasts,
:class:`WindowsMethod`), its uncertainty calibrated on train-eval when test is scored
(:func:`calibration_part`, :func:`calibrate_forecasters`), the metrics of :mod:`dronecast.metrics` on the same windows
(:func:`evaluate`) and the results JSON (:func:`score`).

Forecasts are computed once for the longest horizon and cut for shorter ones, so every horizon is
scored on exactly the same windows; work is chunked so memory stays bounded on all of FRED.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dronecast.constants import HORIZONS_S
from dronecast.datasets.root import Root
from dronecast.errors import DronecastError
from dronecast.filters.extrapolate import last_four_forecast
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import CentreKalmanParams, KalmanParams
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.filters.rpm_kalman import centre_forecast, centre_forecast_std, rpm_modulation
from dronecast.inputs.rpm import window_rpm
from dronecast.metrics.accuracy import curve_metrics, step_errors
from dronecast.metrics.uncertainty import (
    LEVELS,
    SCORES,
    Calibration,
    fit_calibration,
    interval_scores,
    reliability_counts,
)
from dronecast.outputs import json_file, write_output_files
from dronecast.windows import Windows

# history [N,S,4], history times [N,S], future times [N,T] → boxes [N,T,4], or (boxes, std [N,T,4])
# for a probabilistic forecaster (dronecast.metrics.uncertainty: NaN std where a channel has none)
ForecastFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor | tuple[torch.Tensor, torch.Tensor]]
CHUNK_WINDOWS = 32_768
CALIBRATION_PART = "train-eval"  # the part every method's uncertainty is calibrated on, for test only


@dataclass(frozen=True)
class WindowsMethod:
    """A method that forecasts whole windows at once, because it reads more than their boxes (the
    RPM-modulated filter reads the events in each history box): ``forecast(windows)`` gives
    (boxes [N,T,4], std [N,T,4]) at all of their future times."""

    forecast: Callable[[Windows], tuple[torch.Tensor, torch.Tensor]]


def calibration_part(part: str) -> str | None:
    """The part whose windows calibrate the uncertainty when ``part`` is scored: train-eval for the
    test part, none for the others (train-eval is the calibration's own part; train trained the rows)."""
    return CALIBRATION_PART if part == "test" else None


def baseline_forecasters(kalman: dict[str, KalmanParams], events_root: Path | None = None,
                         progress: bool = False) -> dict[str, ForecastFn | WindowsMethod]:
    """The box-only baselines by result key, each giving (boxes, std): ``cv_kalman``, ``ca_kalman``,
    ``centre_kalman`` (the plain centre filter of the RPM paper; each when ``kalman`` has its set;
    std from the filter's own covariance, NaN for the centre filter's held size) and ``last_four``
    (std all NaN: calibration gives it an empirical one). With ``events_root`` and an "rpm" set, also
    ``rpm_kalman``, the RPM-modulated filter, which reads that root's events (:func:`rpm_method`)."""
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
    if events_root is not None and "rpm" in kalman:
        out["rpm_kalman"] = rpm_method(events_root, kalman["rpm"], progress)
    return out


def rpm_method(root: Path, params: CentreKalmanParams, progress: bool = True) -> WindowsMethod:
    """The RPM-modulated centre filter as a method of the scoring protocol: it forecasts whole
    windows, the RPM estimated from the events in each history box of ``root``'s recordings (boxes
    [N,T,4], std [N,T,4]: the filter's own for the centre, NaN for the held size until calibrated)."""
    def forecast(w: Windows) -> tuple[torch.Tensor, torch.Tensor]:
        alpha = rpm_modulation(window_rpm(Root.open(root).recordings(), w, progress=progress), w.history_t_s)
        hb, ht, ft = (torch.from_numpy(np.ascontiguousarray(a)) for a in (w.history_boxes, w.history_t_s, w.future_t_s))
        with torch.no_grad():
            return centre_forecast(hb, ht, ft, params, alpha), centre_forecast_std(hb, ht, ft, params, alpha)

    return WindowsMethod(forecast)


def forecast_windows(forecast: ForecastFn, windows: Windows, steps: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    """All forecasts of ``forecast`` for ``windows`` at their first ``steps`` future times, chunked:
    (boxes [N,T,4], std [N,T,4] or None for a point forecaster)."""
    if isinstance(forecast, WindowsMethod):  # it reads more than boxes, once for all windows
        with torch.no_grad():
            return forecast.forecast(windows.horizon(steps))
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

        if isinstance(forecast, WindowsMethod):
            def calibrated_windows(w, f=forecast.forecast, c=calibration):
                mean, std = f(w)
                return mean, c.apply(std, mean)

            out[name] = WindowsMethod(calibrated_windows)
            continue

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
    if longest > windows.future_steps:
        period_s = windows.frame.label_period_s
        raise DronecastError(f"a horizon of {longest * period_s:.3g} s is longer than the windows' "
                             f"{windows.future_steps * period_s:.3g} s of future boxes: give horizons up to that "
                             "(e.g. 0.4 or 0.8)")
    with torch.no_grad():  # methods that read more than boxes forecast all windows once
        forecasters = {name: f.forecast(windows.horizon(longest)) if isinstance(f, WindowsMethod) else f
                       for name, f in forecasters.items()}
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
            results[label][name] = curve_metrics(curves) | {"windows": n}
            if spread[name]:
                results[label][name] |= {k: float(np.mean(curves[k])) for k in SCORES}
                results[label][name]["reliability"] = {
                    "levels": list(LEVELS), "center": (inside[name][:steps].mean(0) / n).tolist()}
            results[label][name]["curves"] = curves
    return results


def results_files(json_out: Path) -> tuple[Path, Path, Path]:
    """The files of one results set: the metrics, their per-step curves and the calibrations."""
    return json_out, json_out.with_name(json_out.stem + "_curves.json"), \
        json_out.with_name(json_out.stem + "_calibration.json")


def score(forecasters: dict[str, ForecastFn | WindowsMethod | object], windows: Windows,
          horizons_s: tuple[float, ...], json_out: Path | None = None, held_out: Windows | None = None,
          command: str = "baselines", force: bool = False, inputs: tuple[Path, ...] = (),
          notes: dict[str, dict] | None = None, figures: Callable[[dict, Path], dict] | None = None
          ) -> dict[str, dict[str, dict]]:
    """Metrics of every forecaster (a function, its forecasts [N,T,4] or (forecasts, std)) on the same
    windows, per horizon and method. With ``held_out`` windows (train-eval), each function's
    uncertainty is calibrated on them first (:func:`calibrate_forecasters`).
    With ``json_out``, the metrics are written there, the per-step curves beside it
    (``<stem>_curves.json``) and the calibrations too (``<stem>_calibration.json``), as one set of
    ``command``'s output files (:func:`dronecast.outputs.write_output_files`: a stale calibration of
    an earlier set goes; files it did not write, and ``inputs``, are replaced only with ``force``).
    ``notes``: ``{method: {key: value}}`` written beside that method's metrics. ``figures(results,
    json_out)``: more files of the set (path → writer), drawn from the metrics (e.g. reliability
    diagrams, by the report layer). Returns the metrics without the curves."""
    calibrations = {}
    if held_out is not None:
        steps = max(windows.frame.horizon_steps(h) for h in horizons_s)
        forecasters, calibrations = calibrate_forecasters(forecasters, held_out, steps)
    results = evaluate(forecasters, windows, horizons_s)
    for by_method in results.values():  # facts about a method beside its metrics (e.g. where a row abstained)
        for method, note in (notes or {}).items():
            by_method[method] |= note
    curves = {h: {m: r.pop("curves") for m, r in by_method.items()} for h, by_method in results.items()}
    if json_out is not None:
        metrics_path, curves_path, calibration_path = results_files(Path(json_out))
        files = {curves_path: json_file(curves)}
        if calibrations:
            used = {"recordings": sorted({int(r) for r in held_out.recording})}
            files[calibration_path] = json_file({name: c.as_dict() | used for name, c in calibrations.items()})
        files |= figures(results, metrics_path) if figures else {}
        files[metrics_path] = json_file(results)  # last: the set's name is in place once the rest is
        write_output_files(files, command, force, inputs)
    return results
