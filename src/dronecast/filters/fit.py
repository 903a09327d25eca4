"""Tuning the Kalman noise by backpropagation through the filter (docs/protocol.md, Kalman filters).

The log standard deviations are optimized with Adam on J = FDE_C + 0.25·ADE_C − 100·mIoU over the
training windows (full batch, deterministic; the CV objective runs as a fused kernel). Windows are
split by (recording, track) into an internal fit and validation part; the parameters with the
best validation J are kept and the optimization stops after ``patience`` steps without improvement,
counted once the first :data:`WARMUP_STEPS` are done. A fit that never improved on its start keeps
the start and says why (:func:`kept_start_note`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dronecast.configs import FitConfig
from dronecast.constants import J_TEXT
from dronecast.errors import DronecastError
from dronecast.filters.kalman import filter_history, kalman_forecast
from dronecast.filters.objective import cv_forecast_objective
from dronecast.filters.params import KalmanParams
from dronecast.metrics.accuracy import kalman_objective
from dronecast.progress import progress_bar
from dronecast.windows import Windows

# Adam's first steps from a poor start can raise the validation J for a while before it falls (from
# every std 0.01 on the FRED sample, the CV filter's rose over steps 3-10 and the centre filter's over
# its first 16): patience counts only after these steps
WARMUP_STEPS = 60


@dataclass
class FitResult:
    params: KalmanParams
    best_validation_j: float
    initial_validation_j: float
    steps: int
    fit_windows: int
    validation_windows: int
    trace: list[dict] = field(default_factory=list)

    def meta(self) -> dict:
        return fit_meta(self.initial_validation_j, self.best_validation_j, self.steps, self.fit_windows,
                        self.validation_windows)


def fit_meta(initial_validation_j: float, best_validation_j: float, steps: int, fit_windows: int,
             validation_windows: int) -> dict:
    """What a fit file says of its fit (the objective, the held-out J before and after, the sizes)."""
    return {"objective": J_TEXT, "initial_validation_j": initial_validation_j,
            "best_validation_j": best_validation_j, "steps": steps, "fit_windows": fit_windows,
            "validation_windows": validation_windows}


def track_holdout(windows: Windows, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (fit, validation) holding out whole (recording, track) pairs."""
    keys = windows.recording * 1_000_003 + windows.track
    pairs, inverse = np.unique(keys, return_inverse=True)
    if len(pairs) < 2:
        raise DronecastError(
            f"fitting needs windows from at least 2 tracks for early stopping, got {len(pairs)}"
        )
    n_val = min(max(1, int(round(fraction * len(pairs)))), len(pairs) - 1)
    val_pairs = np.random.default_rng(seed).permutation(len(pairs))[:n_val]
    val = np.isin(inverse, val_pairs)
    return ~val, val


def fit_tensors(windows: Windows, steps: int) -> tuple[torch.Tensor, ...]:
    """(history boxes, history times, future times, future boxes) of ``windows`` at ``steps`` future steps."""
    w = windows.horizon(steps)
    return tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in
                 (w.history_boxes, w.history_t_s, w.future_t_s, w.future_boxes))


def objective_steps(windows: Windows, config: FitConfig) -> int:
    """The future boxes J reads: those of ``config.horizon_s`` at the windows' label rate, or all of them."""
    return windows.future_steps if config.horizon_s is None else windows.frame.horizon_steps(config.horizon_s)


def fit_kalman_noise(
    windows: Windows, init: KalmanParams, config: FitConfig = FitConfig(), progress: bool = True
) -> FitResult:
    """Optimize the noise of ``init``'s model on ``windows``; returns the best-validation parameters."""
    if len(windows) == 0:
        raise DronecastError("no windows to fit the Kalman filter on")
    fit_mask, val_mask = track_holdout(windows, config.validation_fraction, config.seed)
    steps = objective_steps(windows, config)
    fit = fit_tensors(windows.take(fit_mask), steps)
    val = fit_tensors(windows.take(val_mask), steps)
    log_std = init.log_std(torch.float64)
    sensor = windows.frame.sensor_px  # J in px of the windows' own sensor

    def objective(data, log_std) -> torch.Tensor:
        hb, ht, ft, fb = data
        if init.model == "cv":  # fused kernel with its own gradient; same value as the torch path
            return cv_forecast_objective(filter_history(hb, ht, init, log_std), ft - ht[:, -1:], fb, sensor)
        return kalman_objective(kalman_forecast(hb, ht, ft, init, log_std), fb, sensor)

    best, best_val, initial_val, steps, trace = minimize_objective(log_std, objective, fit, val, config,
                                                                   f"fit {init.model} Kalman", progress)
    return FitResult(
        params=KalmanParams.from_log_std(init.model, best),
        best_validation_j=best_val,
        initial_validation_j=initial_val,
        steps=steps,
        fit_windows=int(fit_mask.sum()),
        validation_windows=int(val_mask.sum()),
        trace=trace,
    )


def minimize_objective(log_std: torch.Tensor, objective, fit, val, config: FitConfig, desc: str,
                       progress: bool = True) -> tuple[torch.Tensor, float, float, int, list[dict]]:
    """Adam on ``objective(fit, log_std)`` from ``log_std``, keeping the parameters of the best
    ``objective(val, log_std)`` and stopping after ``config.patience`` steps without improvement
    (counted after the first :data:`WARMUP_STEPS`). Returns (best log_std, best and initial
    validation value, steps run, per-step trace)."""
    log_std = log_std.detach().clone().requires_grad_(True)
    optimizer = torch.optim.Adam([log_std], lr=config.learning_rate)
    with torch.no_grad():
        best_val = initial_val = float(objective(val, log_std))
    best = log_std.detach().clone()
    since_best = 0
    trace = []
    bar = progress_bar(range(config.max_steps), desc=desc, disable=not progress, leave=False)
    step = 0
    for step in bar:
        optimizer.zero_grad()
        loss = objective(fit, log_std)
        if not torch.isfinite(loss):
            raise DronecastError(f"the fitting objective became {float(loss)} at step {step}; lower --lr")
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            val_j = float(objective(val, log_std))
        fit_j = float(loss.detach())
        trace.append({"step": step, "fit_j": fit_j, "validation_j": val_j})
        bar.set_postfix(fit_j=f"{fit_j:.3f}", val_j=f"{val_j:.3f}")
        if val_j < best_val - 1e-9:
            best_val, best, since_best = val_j, log_std.detach().clone(), 0
        elif step >= WARMUP_STEPS:
            since_best += 1
            if since_best >= config.patience:
                break
    return best, best_val, initial_val, step + 1, trace


def kept_start_note(meta: dict) -> str | None:
    """Why a fit returned its starting parameters (its validation J never fell below the start's),
    from the fit metadata; None when it improved."""
    if meta["best_validation_j"] < meta["initial_validation_j"]:
        return None
    return (f"kept the starting parameters: the validation J never fell below the start's "
            f"{meta['initial_validation_j']:.3f} in {meta['steps']} steps (what lowered J on the "
            f"{meta['fit_windows']} fit windows did not carry over to the {meta['validation_windows']} held-out "
            "ones, other tracks: more train recordings, more --steps or a lower --lr may)")
