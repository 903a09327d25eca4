"""dronecast: drone bounding-box forecasting on FRED (event camera).

Readers, windows, filters, metrics and baselines, usable without the CLI::

    from dronecast import read_coordinates, split_windows, kalman_forecast, FRED_PAPER_CV, summarize
    from dronecast import kalman_forecast_std, fit_calibration, interval_scores  # how sure a forecast is

Names load on first use (PEP 562), so that importing the package, and ``dronecast --help``, do not
wait for torch and numba.
"""

from __future__ import annotations

import importlib

from dronecast import version

_SOURCES = {
    "dronecast.evaluation.protocol": ("baseline_forecasters", "evaluate"),
    "dronecast.metrics.accuracy": ("forecast_metrics", "metric_curves", "summarize"),
    "dronecast.configs": ("FitConfig", "SensorConfig", "TrainConfig"),
    "dronecast.constants": ("HORIZONS_S", "LABEL_PERIOD_S", "SENSOR_HEIGHT_PX", "SENSOR_WIDTH_PX"),
    "dronecast.errors": ("DronecastError",),
    "dronecast.filters.extrapolate": ("last_four_forecast",),
    "dronecast.filters.fit": ("fit_kalman_noise",),
    "dronecast.deploy.forecast": ("forecast_boxes",),
    "dronecast.datasets.fred.annotations": ("Annotations", "read_coordinates", "segment_tracks"),
    "dronecast.datasets.fred.events": ("Events",),
    "dronecast.inputs.rpm": ("RPMConfig", "estimate_rpm"),
    "dronecast.datasets.fred.layout": ("find_recordings", "read_split_list", "split_recordings", "validation_holdout"),
    "dronecast.filters.kalman": ("filter_history", "forecast_states", "kalman_forecast"),
    "dronecast.filters.predictive": ("kalman_forecast_std",),
    "dronecast.metrics.uncertainty": ("Calibration", "fit_calibration", "interval_scores"),
    "dronecast.deploy.online": ("Forecaster", "StreamConfig"),
    "dronecast.filters.params": ("FRED_PAPER_CV", "FRED_SAMPLE_CA", "PRESETS", "KalmanParams", "load_kalman_params"),
    "dronecast.windows": ("SplitConfig", "TrackSegments", "WindowConfig", "Windows", "annotation_windows",
                          "split_windows"),
}
_MODULE_OF = {name: module for module, names in _SOURCES.items() for name in names}
__all__ = sorted(_MODULE_OF)
__version__ = version.__version__  # dronecast/version.py holds the one copy


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'dronecast' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
