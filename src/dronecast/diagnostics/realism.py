"""How a FRED root moves: the statistics that decide how forecasters compare on it, for putting a
synthetic FRED beside the real one (``dronecast compare``).

Everything is computed from the windows (13 + 24 boxes, stride 1) of every recording of a root, in
pixels and seconds of the root's own sensor and label rate (lags below: FRED's 30 Hz labels). Per
window, the constant-acceleration fit of the motion-prior analysis gives the anchor velocity v0
(px/s) and acceleration a (px/s²) of the box centre, smoothed over its 1.2 s, so that label noise
does not dominate (a second difference of 1 px jitter at 30 Hz alone is ~900 px/s²). Windows of one
track L labels apart give the acceleration autocorrelation at lag L (of a local fit over the last 9
history boxes, 0.27 s, so that it shows the motion rather than the 1.2 s fit), and, at L = 12 (0.4 s), the
jerk ‖Δa‖/Δt and the turn rate |Δ heading of v0|/Δt (where both speeds exceed 20 px/s). Beside them:
box size √(w·h), the forecast ratios that decide Table 1 (CA/CV and last-four/CV ADE_C at 0.4 and
0.8 s, with the preset filters) and the motion-prior predictability (mean |ρ|, R²).
"""

from __future__ import annotations

import numpy as np

from dronecast.constants import HORIZONS_S
from dronecast.diagnostics.motion_prior import fit_constant_acceleration, predictability, prior_features, quadratic_fit
from dronecast.evaluation.protocol import baseline_forecasters, evaluate
from dronecast.filters.params import KalmanParams
from dronecast.windows import Windows

MAX_LAG_S = 1.2  # acceleration autocorrelation up to this lag
LOCAL_FIT_S = 0.27  # span of the local fit whose acceleration the autocorrelation uses (9 boxes at 30 Hz)
JERK_S = 0.4  # jerk and turn rate over this time
AUTOCORRELATION_LAGS_S = (0.4, 0.8)  # the lags the comparison table shows
MIN_TURN_SPEED_PX_S = 20.0
DISTRIBUTIONS = ("speed_px_s", "acc_px_s2", "jerk_px_s3", "turn_rate_rad_s", "box_size_px")


def lagged_pairs(windows: Windows, lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of windows of one track whose anchors are ``lag`` labels apart (within
    half a label), whatever the order of ``windows``."""
    order = np.lexsort((windows.anchor_t_us, windows.track, windows.recording))
    if len(order) <= lag:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = order[:-lag] if lag else order, order[lag:]
    same = (windows.recording[i] == windows.recording[j]) & (windows.track[i] == windows.track[j])
    step = windows.anchor_t_us[j] - windows.anchor_t_us[i]
    period_us = windows.frame.label_period_s * 1e6
    same &= np.abs(step - lag * period_us) < period_us / 2
    return i[same], j[same]


def local_acceleration(windows: Windows, points: int | None = None) -> np.ndarray:
    """[N,2] acceleration (px/s²) at each anchor from a quadratic fit to the last ``points`` history
    centres only (default: those of the last :data:`LOCAL_FIT_S`): short enough that its
    autocorrelation shows the motion, not the 1.2 s fit."""
    points = windows.frame.periods_in(LOCAL_FIT_S) + 1 if points is None else points
    if len(windows) == 0:
        return np.zeros((0, 2))
    centers = windows.history_boxes[:, -points:, :2] * np.array(windows.frame.sensor_px)
    return quadratic_fit(windows.history_t_s[:, -points:], centers)[2]


def acceleration_autocorrelation(windows: Windows, acc: np.ndarray, max_lag: int | None = None) -> list[float]:
    """Pearson correlation of accelerations ``acc`` [N,2] (both axes pooled) of windows L labels
    apart, L = 0..max_lag (default: the labels of :data:`MAX_LAG_S`)."""
    max_lag = windows.frame.periods_in(MAX_LAG_S) if max_lag is None else max_lag
    centred = acc - acc.mean(0)
    out = []
    for lag in range(max_lag + 1):
        i, j = lagged_pairs(windows, lag)
        a, b = centred[i].ravel(), centred[j].ravel()
        denom = np.sqrt((a * a).sum() * (b * b).sum())
        out.append(float((a * b).sum() / denom) if denom > 0 else float("nan"))
    return out


def motion_samples(windows: Windows, v0: np.ndarray, acc: np.ndarray) -> dict[str, np.ndarray]:
    """Per-window (or per-pair) samples of the distributions in :data:`DISTRIBUTIONS`, from the
    windows' fitted velocities v0 [N,2] (px/s) and accelerations [N,2] (px/s²)."""
    lag = windows.frame.periods_in(JERK_S)
    i, j = lagged_pairs(windows, lag)
    dt_s = lag * windows.frame.label_period_s
    moving = (np.linalg.norm(v0[i], axis=1) > MIN_TURN_SPEED_PX_S) & (np.linalg.norm(v0[j], axis=1)
                                                                        > MIN_TURN_SPEED_PX_S)
    heading = np.arctan2(v0[:, 1], v0[:, 0])
    turn = np.angle(np.exp(1j * (heading[j] - heading[i])))[moving]
    box = windows.history_boxes[:, -1]
    width_px, height_px = windows.frame.sensor_px
    size = np.sqrt(box[:, 2] * width_px * box[:, 3] * height_px)
    return {"speed_px_s": np.linalg.norm(v0, axis=1), "acc_px_s2": np.linalg.norm(acc, axis=1),
            "jerk_px_s3": np.linalg.norm(acc[j] - acc[i], axis=1) / dt_s,
            "turn_rate_rad_s": np.abs(turn) / dt_s, "box_size_px": size}


def motion_statistics(windows: Windows, kalman: dict[str, KalmanParams]) -> tuple[dict, dict[str, np.ndarray]]:
    """The scalar statistics of a set of windows (see the module docstring), JSON-ready, and the
    samples of the distributions they summarize."""
    c0, v0, acc = fit_constant_acceleration(windows)
    samples = motion_samples(windows, v0, acc)
    stats: dict = {"windows": len(windows), "recordings": int(len(np.unique(windows.recording)))}
    for name, values in samples.items():
        stats[name] = {"median": float(np.median(values)) if len(values) else float("nan"),
                       "p90": float(np.percentile(values, 90)) if len(values) else float("nan")}
    curve = acceleration_autocorrelation(windows, local_acceleration(windows))
    stats["acc_autocorrelation"] = curve
    for lag_s in AUTOCORRELATION_LAGS_S:
        stats[f"acc_autocorrelation@{lag_s:g}"] = curve[windows.frame.periods_in(lag_s)]
    results = evaluate(baseline_forecasters(kalman), windows, HORIZONS_S)
    for h, by_method in results.items():
        cv = by_method["cv_kalman"]["ade_center_px"]
        stats[f"cv_ade_center_px@{h}"] = cv
        stats[f"ca_over_cv@{h}"] = by_method["ca_kalman"]["ade_center_px"] / cv
        stats[f"last_four_over_cv@{h}"] = by_method["last_four"]["ade_center_px"] / cv
    prior = predictability(prior_features(c0, v0, windows.frame.sensor_px), acc)
    stats["motion_prior_r2"], stats["motion_prior_abs_rho"] = prior["mean_r2"], prior["mean_abs_rho"]
    return stats, samples


ROWS = (  # (key, label, format) of the comparison table
    ("windows", "windows", "{:,}"), ("recordings", "recordings", "{:,}"),
    *((f"{name}/{q}", f"{name} {q}", "{:.3g}") for name in DISTRIBUTIONS for q in ("median", "p90")),
    *((f"{kind}@{h:g}", f"{label} ADE_C @{h:g} s", fmt) for h in HORIZONS_S
      for kind, label, fmt in (("cv_ade_center_px", "CV", "{:.1f} px"), ("ca_over_cv", "CA / CV", "{:.3f}"),
                               ("last_four_over_cv", "last-four / CV", "{:.3f}"))),
    ("motion_prior_r2", "motion-prior R²", "{:.3f}"), ("motion_prior_abs_rho", "motion-prior mean \\|ρ\\|", "{:.3f}"),
    *((f"acc_autocorrelation@{lag:g}", f"acc. autocorrelation @{lag:g} s", "{:.3f}") for lag in AUTOCORRELATION_LAGS_S),
)


def _value(stats: dict, key: str):
    for part in key.split("/"):
        stats = stats[int(part)] if isinstance(stats, list) else stats[part]
    return stats


def compare_markdown(stats: dict[str, dict]) -> str:
    """One row per statistic, one column per root (``{name: motion_statistics(...)}``)."""
    names = list(stats)
    lines = ["| statistic | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for key, label, fmt in ROWS:
        lines.append(f"| {label} | " + " | ".join(fmt.format(_value(stats[n], key)) for n in names) + " |")
    return "\n".join(lines) + "\n"
