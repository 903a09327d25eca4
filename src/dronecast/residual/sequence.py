"""FRED's learned baselines (Magrini et al. 2025), trained by the same code as the residual rows.

They forecast the future boxes directly, with no Kalman prior, from the sequence of history boxes
(and, for ``cnn-transformer``, an event-frame cutout):

- ``lstm``: a 2-layer LSTM (hidden 128) over the history tokens, its last output → heads;
- ``transformer``: a Transformer encoder (4 heads, 4 layers, width 64, feed-forward 128) over the
  history tokens with learned position embeddings, mean-pooled → heads;
- ``cnn-transformer``: the same encoder with one more token, the ResNet-18-style encoding of the
  64×64 event-frame cutout (FRED's "EF+Boxes").

A history token is the box relative to the final history box and its relative time (standardized
like the residual models' φ_h). Two linear heads, on the encoding and the tokens (our choice: their
paper does not give the heads), give the future boxes and a reconstruction of the history, both as
offsets from the final box in units of their spread over the training windows;
training adds 0.5 × the history reconstruction loss (L_future + 0.5 · L_past, as in their paper).
The heads start at zero: an untrained model holds the final box.
"""

from __future__ import annotations

import torch
from torch import nn

from dronecast.errors import DronecastError
from dronecast.residual.model import SCALE_FLOOR, ResidualConfig, ResNet18Encoder

PAST_WEIGHT = 0.5  # L_future + 0.5 · L_past
WIDTH = 64


class SequenceForecaster(nn.Module):
    """Direct box forecaster over the history sequence; ``forward`` as the residual models'."""

    reconstructs_history = True  # training adds PAST_WEIGHT × the loss of forward(..., with_past=True)[1]

    def __init__(self, config: ResidualConfig, horizon_steps: int):
        super().__init__()
        self.config = config
        steps = config.history_steps + 1  # every history box, the final one included
        self.history_len, self.horizon_steps = steps, horizon_steps
        self.embed = nn.Linear(5, WIDTH if config.variant != "lstm" else 128)
        if config.variant == "lstm":
            self.encoder = nn.LSTM(128, 128, num_layers=2, batch_first=True)
            width = 128
        else:
            self.position = nn.Parameter(torch.zeros(steps + 1, WIDTH))
            nn.init.normal_(self.position, std=0.02)
            layer = nn.TransformerEncoderLayer(WIDTH, 4, dim_feedforward=128, dropout=0.0, batch_first=True)
            self.encoder = nn.TransformerEncoder(layer, 4, enable_nested_tensor=False)
            width = WIDTH
        self.image = ResNet18Encoder(WIDTH, config.image_channels) if config.variant == "cnn-transformer" else None
        # the heads see the encoding and the tokens themselves: a linear extrapolation of the history
        # (last-four is one) is then one layer away, and the encoder learns what it misses
        self.future_head = nn.Linear(width + steps * 5, horizon_steps * 4)
        self.past_head = nn.Linear(width + steps * 5, steps * 4)
        for head in (self.future_head, self.past_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self.register_buffer("token_shift", torch.zeros(5))
        self.register_buffer("token_scale", torch.ones(5))
        self.register_buffer("future_scale", torch.ones(horizon_steps, 4))
        self.register_buffer("past_scale", torch.ones(steps, 4))

    @staticmethod
    def _tokens(history_boxes: torch.Tensor, history_t_s: torch.Tensor) -> torch.Tensor:
        """[B,S,5]: each box relative to the final one, and its time relative to the final one."""
        return torch.cat([history_boxes - history_boxes[:, -1:], (history_t_s - history_t_s[:, -1:])[..., None]], -1)

    @torch.no_grad()
    def fit_input_scaling(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor,
                          future_boxes: torch.Tensor | None = None) -> None:
        """Standardize the tokens by their spread over training windows (scales at least
        :data:`dronecast.residual.model.SCALE_FLOOR`), and scale the heads' offsets by theirs (at
        least SCALE_FLOOR × their mean spread: the final box's offset is always zero)."""
        history_boxes, history_t_s = history_boxes.to(self.token_shift), history_t_s.to(self.token_shift)
        tokens = self._tokens(history_boxes, history_t_s).reshape(-1, 5)
        self.token_shift.copy_(tokens.mean(0))
        self.token_scale.copy_(tokens.std(0).clamp_min(SCALE_FLOOR))
        past = history_boxes - history_boxes[:, -1:]
        self.past_scale.copy_(past.std(0).clamp_min(SCALE_FLOOR * past.std(0).mean()).clamp_min(1e-6))
        if future_boxes is not None:
            future = future_boxes.to(self.token_shift)[:, : self.horizon_steps] - history_boxes[:, -1:]
            self.future_scale.copy_(future.std(0).clamp_min(SCALE_FLOOR * future.std(0).mean()).clamp_min(1e-6))

    def forward(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor,
                image: torch.Tensor | None = None, with_past: bool = False):
        """Boxes [B,T,4] (T = len of future_t_s ≤ the trained horizon) from history [B,S,4], [B,S];
        ``with_past``: also the reconstructed history [B,S,4]."""
        tokens = (self._tokens(history_boxes, history_t_s) - self.token_shift) / self.token_scale
        x = self.embed(tokens)
        if self.config.variant == "lstm":
            summary = self.encoder(x)[0][:, -1]
        else:
            if self.image is not None:
                if image is None:
                    raise DronecastError("model cnn-transformer needs ef inputs")
                x = torch.cat([self.image(image)[:, None], x], 1)
                x = x + self.position[: x.shape[1]]
            else:
                x = x + self.position[1 : x.shape[1] + 1]
            summary = self.encoder(x).mean(1)
        summary = torch.cat([summary, tokens.flatten(1)], 1)
        last = history_boxes[:, -1:]
        t = future_t_s.shape[1]
        future = last + self.future_head(summary).view(-1, self.horizon_steps, 4)[:, :t] * self.future_scale[:t]
        future = future.clamp(0.0, 1.0)
        if not with_past:
            return future
        past = last + self.past_head(summary).view(-1, self.history_len, 4) * self.past_scale
        return future, past
