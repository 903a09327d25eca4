"""Residual Kalman forecasters (docs/protocol.md, Residual model; the paper's "Residual Kalman Forecaster").

From the final filtered state of the optimized CV Kalman filter, a learned head predicts a
4-channel acceleration a_k at every forecast step and the state is rolled forward:
b_{k+1} = b_k + v_k Δt_k + ½ a_k Δt_k², v_{k+1} = v_k + a_k Δt_k, boxes clamped to [0, 1].
One module covers the rows of Table 1, switched by :class:`ResidualConfig`:

- ``linear``: a_k is one linear map of the filtered centre position and velocity, x_k and Δt_k;
- ``mlp``: a 2-layer head (hidden 256) on [φ_h, FS, x_k, Δt_k] (boxes and filter state);
- ``cnn``: the same head with φ_R, a ResNet-18-style encoder of the 64×64 event cutout (CSTR or EF).

φ_h encodes the final 12 history boxes relative to the final box plus their relative times; FS is
the filtered 8-D state with the centre mapped to [−1, 1] (frame centre 0). Both can be standardized
(:meth:`ResidualForecaster.fit_input_scaling`, from the training windows): history offsets are a few
thousandths of the frame and filtered velocities a tenth of it per second, so unscaled they reach the
head a hundred times smaller than the centre position, and AdamW at lr 1e-3 takes far more steps to
use them.

Outside its training data a learned row is not to be trusted, so it abstains there: a window whose
φ_h or filtered velocities lie outside the range the training windows spanned
(:meth:`ResidualForecaster.fit_input_range`, by more than 25 % of that range; the history's times also
by more than a quarter label period; the box's position and size in the frame are not checked) gets
no residual, and so exactly the CV filter's forecast
(:meth:`ResidualForecaster.outside_training_range`). A camera at another label rate is outside at
once (the history's relative times were one value in training); Anti-UAV410's test sequences are
outside on almost none (1 of 41,025 windows, for one of three training seeds).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from dronecast.constants import EVENT_INPUTS, HISTORY_BOXES
from dronecast.errors import DronecastError
from dronecast.filters.kalman import filter_history
from dronecast.filters.params import KalmanParams

VARIANTS = ("linear", "mlp", "cnn")
SEQUENCE_VARIANTS = ("lstm", "transformer", "cnn-transformer")  # FRED's baselines: dronecast.residual.sequence
SCALE_FLOOR = 0.01  # smallest standardizing scale: a feature nearly constant in training (the size
# velocities under the published CV preset) is not blown up when the rollout moves it
RANGE_MARGIN = 0.25  # how far, as a share of its training range, an input may lie outside it before the row abstains
RANGE_FLOOR = 1e-4  # and at least this (normalized units, s)
TIME_SLACK_PERIODS = 0.25  # the history's relative times may also be off by a quarter label period (clock jitter;
# another camera's rate is off by more: 25 → 30 Hz moves the 12th box's time by 1.8 periods)

@dataclass(frozen=True)
class ResidualConfig:
    """Which Table 1 row: ``variant`` (linear | mlp | cnn, or FRED's lstm | transformer |
    cnn-transformer) and, for cnn, ``image`` (cstr | ef; cnn-transformer: ef)."""

    variant: str = "mlp"
    image: str | None = None
    history_steps: int = HISTORY_BOXES - 1  # φ_h: the boxes before the last, relative to it (the paper's N_h = 12)
    hidden: int = 256
    history_dim: int = 128
    image_dim: int = 128
    image_channels: int = 64  # the image encoder's first width (ResNet-18: 64, the paper's); the demo's is smaller

    def __post_init__(self) -> None:
        sizes = {k: getattr(self, k) for k in ("history_steps", "hidden", "history_dim", "image_dim", "image_channels")}
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in sizes.values()):
            raise DronecastError(f"model sizes must be positive integers, got {sizes}")
        if self.variant not in VARIANTS + SEQUENCE_VARIANTS:
            raise DronecastError(f"unknown model variant {self.variant!r}; expected one of "
                                 f"{', '.join(VARIANTS + SEQUENCE_VARIANTS)}")
        if self.variant.startswith("cnn") != (self.image is not None):
            raise DronecastError("a cnn model needs an image input (cstr or ef); the others take none")
        if self.image is not None and self.image not in EVENT_INPUTS:
            raise DronecastError(f"unknown image input {self.image!r}; expected cstr or ef")
        if self.variant == "cnn-transformer" and self.image != "ef":
            raise DronecastError("cnn-transformer reads event-frame (ef) cutouts, as in FRED's baseline")

    @property
    def name(self) -> str:
        return f"{self.variant}-{self.image}" if self.variant == "cnn" else self.variant

    @classmethod
    def from_name(cls, name: str) -> ResidualConfig:
        """'linear', 'mlp', 'cnn-cstr', 'cnn-ef', 'lstm', 'transformer' or 'cnn-transformer'."""
        if name in SEQUENCE_VARIANTS:
            return cls(variant=name, image="ef" if name == "cnn-transformer" else None)
        variant, _, image = name.partition("-")
        return cls(variant=variant, image=image or None)

    def as_dict(self) -> dict:
        return asdict(self)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 convolutions with batch norm and a shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut = nn.Sequential()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.relu(self.bn1(self.conv1(x)))
        return torch.relu(self.bn2(self.conv2(out)) + self.shortcut(x))


class ResNet18Encoder(nn.Module):
    """ResNet-18 (torchvision's layout: 7×7 stride-2 stem, max-pool, 2-2-2-2 basic blocks,
    ``channels``→8×``channels`` channels, 64→512 in the paper's) on 3×64×64 cutouts, average-pooled
    and projected to ``out_dim`` features. Its cost goes with ``channels`` squared."""

    def __init__(self, out_dim: int = 128, channels: int = 64):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, channels, 7, 2, 3, bias=False), nn.BatchNorm2d(channels), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        layers, c_in = [], channels
        for c_out, stride in ((channels, 1), (2 * channels, 2), (4 * channels, 2), (8 * channels, 2)):
            layers += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.blocks = nn.Sequential(*layers)
        self.project = nn.Linear(8 * channels, out_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image [B,3,64,64] in [0, 1] → [B, out_dim]."""
        return self.project(self.blocks(self.stem(image)).mean((2, 3)))


def filter_state_features(state: torch.Tensor) -> torch.Tensor:
    """[B,4,2] channel-major CV state → [B,8] (cx, cy, w, h, vx, vy, vw, vh), centre in [−1, 1]."""
    pos, vel = state[..., 0], state[..., 1]
    centred = torch.cat([2 * pos[:, :2] - 1, pos[:, 2:]], 1)
    return torch.cat([centred, vel], 1)


def history_features(history_boxes: torch.Tensor, history_t_s: torch.Tensor, steps: int) -> torch.Tensor:
    """[B, steps·5]: the final ``steps`` boxes relative to the final box, with their relative times."""
    boxes = history_boxes[:, -steps:] - history_boxes[:, -1:]
    times = (history_t_s[:, -steps:] - history_t_s[:, -1:])[..., None]
    return torch.cat([boxes, times], -1).flatten(1)


class ResidualForecaster(nn.Module):
    """Acceleration-residual rollout on top of a CV Kalman filter with fixed noise ``kalman``."""

    reconstructs_history = False  # trained on the future boxes only

    def __init__(self, config: ResidualConfig, kalman: KalmanParams):
        super().__init__()
        if kalman.model != "cv":
            raise DronecastError("the residual forecaster starts from a CV Kalman filter; got CA parameters")
        self.config = config
        self.kalman = kalman
        step_dim = 8 + 1  # x_k and Δt_k
        if config.variant == "linear":
            self.head = nn.Linear(4 + step_dim, 4)  # filtered centre position and velocity
        else:
            self.history = nn.Sequential(nn.Linear(config.history_steps * 5, config.history_dim), nn.ReLU(),
                                         nn.Linear(config.history_dim, config.history_dim), nn.ReLU())
            self.image = ResNet18Encoder(config.image_dim, config.image_channels) if config.variant == "cnn" else None
            width = config.history_dim + 8 + step_dim + (config.image_dim if self.image is not None else 0)
            self.head = nn.Sequential(nn.Linear(width, config.hidden), nn.ReLU(), nn.Linear(config.hidden, 4))
        last = self.head if isinstance(self.head, nn.Linear) else self.head[-1]
        nn.init.zeros_(last.weight)  # start as the plain CV filter
        nn.init.zeros_(last.bias)
        # input standardization (x − shift) / scale, identity unless fitted; saved with the weights
        self.register_buffer("history_shift", torch.zeros(config.history_steps * 5))
        self.register_buffer("history_scale", torch.ones(config.history_steps * 5))
        self.register_buffer("state_shift", torch.zeros(8))
        self.register_buffer("state_scale", torch.ones(8))
        # the range of [φ_h, FS] over the training windows; unbounded (never abstain) unless fitted
        self.register_buffer("range_low", torch.full((config.history_steps * 5 + 8,), -torch.inf))
        self.register_buffer("range_high", torch.full((config.history_steps * 5 + 8,), torch.inf))
        self.last_abstained: torch.Tensor | None = None  # [B] bool of the last forecast outside training mode

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a checkpoint from before the range keeps this model's own: unbounded for a model built to load a
        # run (such runs never abstain), the range just fitted when training resumes from one
        for name in ("range_low", "range_high"):
            state_dict.setdefault(prefix + name, getattr(self, name).clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _range_features(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, state: torch.Tensor
                        ) -> torch.Tensor:
        return torch.cat([history_features(history_boxes, history_t_s, self.config.history_steps),
                          filter_state_features(state)], 1)

    @torch.no_grad()
    def fit_input_range(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, mirrored: bool = False) -> None:
        """Set the range of [φ_h, FS] to that of the training windows [N,S,4], [N,S] (and of their
        left-right mirror images, when training mirrors them)."""
        history_boxes, history_t_s = history_boxes.to(self.state_shift), history_t_s.to(self.state_shift)
        parts = [history_boxes]
        if mirrored:
            flipped = history_boxes.clone()
            flipped[..., 0] = 1.0 - flipped[..., 0]
            parts.append(flipped)
        features = torch.cat([self._range_features(b, history_t_s, filter_history(b, history_t_s, self.kalman))
                              for b in parts])
        # the relative times of the history (every fifth entry of φ_h) get a quarter label period either side
        period_s = history_t_s.diff(dim=1).abs().median() if history_t_s.shape[1] > 1 else history_t_s.new_tensor(0.0)
        slack = torch.zeros_like(features[0])
        slack[4 : self.config.history_steps * 5 : 5] = TIME_SLACK_PERIODS * period_s
        self.range_low.copy_(features.amin(0) - slack)
        self.range_high.copy_(features.amax(0) + slack)

    def outside_training_range(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor,
                               state: torch.Tensor | None = None) -> torch.Tensor:
        """[B] bool: windows whose φ_h or FS lies outside the training range by more than
        :data:`RANGE_MARGIN` of it (at least :data:`RANGE_FLOOR`); the row gives them the CV forecast."""
        if state is None:
            with torch.no_grad():
                state = filter_history(history_boxes, history_t_s, self.kalman)
        features = self._range_features(history_boxes, history_t_s, state)
        slack = RANGE_MARGIN * (self.range_high - self.range_low) + RANGE_FLOOR
        outside = (features < self.range_low - slack) | (features > self.range_high + slack)
        # where the drone is in the frame, and how large, is not checked: a drone elsewhere, or nearer, is
        # not another camera (the filter state's position and size: the first four of its eight entries)
        checked = torch.ones(outside.shape[1], dtype=torch.bool, device=outside.device)
        checked[self.config.history_steps * 5 : self.config.history_steps * 5 + 4] = False
        return (outside & checked).any(1)

    @torch.no_grad()
    def fit_input_scaling(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor,
                          future_boxes: torch.Tensor | None = None) -> None:
        """Set the standardization of φ_h and FS (also applied to x_k) to the mean and standard
        deviation over training windows [N,S,4], [N,S], scales at least :data:`SCALE_FLOOR`. The
        forecasts of an untrained model do not change (its last layer is zero). ``future_boxes``
        are not used (the sequence models scale their outputs by them)."""
        history_boxes, history_t_s = history_boxes.to(self.state_shift), history_t_s.to(self.state_shift)
        history = history_features(history_boxes, history_t_s, self.config.history_steps)
        state = filter_state_features(filter_history(history_boxes, history_t_s, self.kalman))
        for name, x in (("history", history), ("state", state)):
            getattr(self, f"{name}_shift").copy_(x.mean(0))
            getattr(self, f"{name}_scale").copy_(x.std(0).clamp_min(SCALE_FLOOR))

    def _state_input(self, state: torch.Tensor) -> torch.Tensor:
        return (filter_state_features(state) - self.state_shift) / self.state_scale

    def forward(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor,
                image: torch.Tensor | None = None) -> torch.Tensor:
        """Boxes [B,T,4] at future_t_s [B,T] (s after the anchor) from history [B,S,4], [B,S]
        and, for cnn models, the cutout [B,3,64,64] in [0, 1]."""
        with torch.no_grad():
            state = filter_history(history_boxes, history_t_s, self.kalman)
        return self.rollout(state, history_boxes, history_t_s, future_t_s, image)

    def rollout(self, state: torch.Tensor, history_boxes: torch.Tensor, history_t_s: torch.Tensor,
                future_t_s: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`forward` from the CV filter's final state [B,4,2] (the filter already run)."""
        fs = self._state_input(state)
        if self.config.variant == "linear":
            context = torch.cat([fs[:, :2], fs[:, 4:6]], 1)
        else:
            history = history_features(history_boxes, history_t_s, self.config.history_steps)
            parts = [self.history((history - self.history_shift) / self.history_scale), fs]
            if self.image is not None:
                if image is None:
                    raise DronecastError(f"model {self.config.name} needs {self.config.image} inputs")
                parts.append(self.image(image))
            context = torch.cat(parts, 1)
        pos, vel = state[..., 0], state[..., 1]
        # outside its training range the row abstains (the CV forecast); training windows are inside
        keep = 1.0
        if not self.training:
            self.last_abstained = self.outside_training_range(history_boxes, history_t_s, state)  # [B], for callers
            keep = (~self.last_abstained).to(pos.dtype)[:, None]
        lead = future_t_s - history_t_s[:, -1:]
        dt = torch.diff(lead, dim=1, prepend=torch.zeros_like(lead[:, :1]))
        out = []
        for k in range(lead.shape[1]):
            x_k = self._state_input(torch.stack([pos, vel], -1))
            step = dt[:, k : k + 1]
            acc = self.head(torch.cat([context, x_k, step], 1)) * keep
            pos = (pos + vel * step + 0.5 * acc * step * step).clamp(0.0, 1.0)
            vel = vel + acc * step
            out.append(pos)
        return torch.stack(out, 1)
