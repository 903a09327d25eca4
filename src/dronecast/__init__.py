"""dronecast: drone bounding-box forecasting on FRED (event camera).

Readers, windows, filters, metrics and baselines, usable without the CLI::

    from dronecast import read_coordinates, split_windows, kalman_forecast, FRED_PAPER_CV, summarize
"""

from dronecast.baselines import baseline_forecasters, evaluate
from dronecast.errors import DronecastError
from dronecast.extrapolate import last_four_forecast
from dronecast.fit_kalman import FitConfig, fit_kalman_noise
from dronecast.forecast import forecast_boxes
from dronecast.fred.annotations import Annotations, read_coordinates, segment_tracks
from dronecast.fred.layout import find_recordings, read_split_list, split_recordings, validation_holdout
from dronecast.kalman import filter_history, forecast_states, kalman_forecast
from dronecast.kalman_params import FRED_PAPER_CV, FRED_SAMPLE_CA, PRESETS, KalmanParams, load_kalman_params
from dronecast.metrics import forecast_metrics, metric_curves, summarize
from dronecast.windows import SplitConfig, WindowConfig, Windows, annotation_windows, split_windows

__all__ = [
    "FRED_PAPER_CV", "FRED_SAMPLE_CA", "PRESETS", "Annotations", "DronecastError", "FitConfig", "KalmanParams",
    "SplitConfig", "WindowConfig", "Windows", "annotation_windows", "baseline_forecasters", "evaluate",
    "filter_history", "find_recordings", "fit_kalman_noise", "forecast_boxes", "forecast_metrics",
    "forecast_states", "kalman_forecast", "last_four_forecast", "load_kalman_params", "metric_curves",
    "read_coordinates", "read_split_list", "segment_tracks", "split_recordings", "split_windows", "summarize",
    "validation_holdout",
]
__version__ = "0.1.0"
