"""How sure a trained row is: a scale head fitted after training, the row's mean forecasts frozen.

For every learned row (residual and FRED's sequence models alike) a small MLP predicts, per future
step and box channel, a factor on the CV filter's own predictive std
(:func:`dronecast.filters.predictive.kalman_forecast_std`, with the run's filter):
σ = σ_CV · exp(B tanh(g(φ_h, m − b_last, log σ_CV) / B)), B = ln 4, from the history offsets φ_h and
the row's own forecast offsets m − b_last. Its last layer starts at zero, so the untrained head is
the CV filter's spread; the bound keeps it within a factor 4 of it.
It is trained on the row's training windows with the Gaussian negative log-likelihood, the epoch
with the lowest train-eval NLL kept (epoch 0, the CV spread, competes), and then calibrated on
train-eval (:func:`dronecast.metrics.uncertainty.fit_calibration`).

Why a second stage rather than the NLL added to the paper's loss: the means, and so every Table 1
error figure, stay those of the paper's training; the head fits in seconds for any row, FRED's
included, and a run trained before it existed gains one without retraining.

A run folder gains ``scale.pt`` (the head) and ``uncertainty.json`` (its per-epoch NLL and the
calibration); :func:`predict_distribution` gives a run's calibrated forecasts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from dronecast.constants import HISTORY_BOXES
from dronecast.errors import DronecastError
from dronecast.filters.params import KalmanParams
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.metrics.uncertainty import Calibration, fit_calibration
from dronecast.residual.data import ForecastData, batches, predict
from dronecast.residual.model import SCALE_FLOOR, history_features

LOG_FACTOR_BOUND = math.log(4.0)  # the head scales the CV spread by 1/4 to 4 (tanh-squashed): unbounded, it
# made a few test windows 1/3000 as wide as their error, and those few dominated the mean NLL


@dataclass(frozen=True)
class ScaleConfig:
    epochs: int = 8
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 128
    history_steps: int = HISTORY_BOXES - 1  # the boxes before the last, as the residual rows' φ_h
    seed: int = 0


class ScaleHead(nn.Module):
    """Per-step, per-channel std [B,T,4] of a row's forecasts (normalized units)."""

    def __init__(self, horizon_steps: int, config: ScaleConfig = ScaleConfig()):
        super().__init__()
        self.config = config
        width = config.history_steps * 5 + 2 * horizon_steps * 4
        self.net = nn.Sequential(nn.Linear(width, config.hidden), nn.ReLU(), nn.Linear(config.hidden, config.hidden),
                                 nn.ReLU(), nn.Linear(config.hidden, horizon_steps * 4))
        nn.init.zeros_(self.net[-1].weight)  # start as the CV filter's spread
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("shift", torch.zeros(width))
        self.register_buffer("scale", torch.ones(width))

    def features(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, mean: torch.Tensor,
                 base_std: torch.Tensor) -> torch.Tensor:
        return torch.cat([history_features(history_boxes, history_t_s, self.config.history_steps),
                          (mean - history_boxes[:, -1:]).flatten(1), base_std.log().flatten(1)], 1)

    @torch.no_grad()
    def fit_input_scaling(self, features: torch.Tensor) -> None:
        self.shift.copy_(features.mean(0))
        self.scale.copy_(features.std(0).clamp_min(SCALE_FLOOR))

    def forward(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, mean: torch.Tensor,
                base_std: torch.Tensor) -> torch.Tensor:
        """history [B,S,4], [B,S]; the row's forecasts [B,T,4] and the CV std [B,T,4] → std [B,T,4]."""
        x = (self.features(history_boxes, history_t_s, mean, base_std) - self.shift) / self.scale
        bound = LOG_FACTOR_BOUND
        return base_std * torch.exp(bound * torch.tanh(self.net(x).view_as(mean) / bound))


def gaussian_nll(mean: torch.Tensor, std: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood per channel, log σ + ½ (e/σ)² (constant dropped)."""
    return (torch.log(std) + 0.5 * ((true - mean) / std) ** 2).mean()


@dataclass
class _Inputs:
    history_boxes: torch.Tensor
    history_t_s: torch.Tensor
    mean: torch.Tensor
    base_std: torch.Tensor
    true: torch.Tensor

    def take(self, index) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, k)[index] for k in ("history_boxes", "history_t_s", "mean", "base_std", "true"))


def _inputs(model: nn.Module, data: ForecastData, kalman: KalmanParams, device: str) -> _Inputs:
    w = data.windows
    hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in
                      (w.history_boxes, w.history_t_s, w.future_t_s, w.future_boxes))
    base = kalman_forecast_std(ht.double(), ft.double(), kalman).float()
    return _Inputs(hb, ht, predict(model, data, device), base, fb)


def _nll(head: ScaleHead, inputs: _Inputs) -> float:
    with torch.no_grad():
        hb, ht, mean, base, true = inputs.take(slice(None))
        return float(gaussian_nll(mean, head(hb, ht, mean, base), true))


def fit_scale_head(model: nn.Module, kalman: KalmanParams, train: ForecastData, held: ForecastData,
                   config: ScaleConfig = ScaleConfig(), device: str = "cpu") -> tuple[ScaleHead, Calibration, dict]:
    """Train the scale head of a trained row on ``train``, keep the epoch with the lowest ``held``
    NLL and calibrate it on ``held``. Returns (head, calibration, record of the fit)."""
    if len(train) == 0 or len(held) == 0:
        raise DronecastError("the scale head needs train and train-eval windows")
    torch.manual_seed(config.seed)
    fit, ev = _inputs(model, train, kalman, device), _inputs(model, held, kalman, device)
    head = ScaleHead(fit.mean.shape[1], config)
    head.fit_input_scaling(head.features(fit.history_boxes, fit.history_t_s, fit.mean, fit.base_std))
    optimizer = torch.optim.AdamW(head.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    history = [{"epoch": 0, "eval_nll": _nll(head, ev)}]
    best_state, best = {k: v.clone() for k, v in head.state_dict().items()}, history[0]
    for epoch in range(config.epochs):
        for index in batches(len(fit.mean), config.batch_size, config.seed, epoch):
            hb, ht, mean, base, true = fit.take(torch.from_numpy(index))
            loss = gaussian_nll(mean, head(hb, ht, mean, base), true)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        history.append({"epoch": epoch + 1, "eval_nll": _nll(head, ev)})
        if history[-1]["eval_nll"] < best["eval_nll"]:
            best, best_state = history[-1], {k: v.clone() for k, v in head.state_dict().items()}
    head.load_state_dict(best_state)
    with torch.no_grad():
        hb, ht, mean, base, true = ev.take(slice(None))
        calibration = fit_calibration(mean, true, head(hb, ht, mean, base), frame=held.windows.frame)
    return head, calibration, {"config": asdict(config), "epochs": history, "best_epoch": best["epoch"]}


