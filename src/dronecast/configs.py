"""Stage configurations whose defaults the command line shows: plain dataclasses, importable
without torch or numba, so that ``dronecast --help`` and argument errors answer at once."""

from __future__ import annotations

from dataclasses import dataclass

from dronecast.errors import DronecastError


@dataclass(frozen=True)
class FitConfig:
    """Optimizer settings; the future boxes of the first ``horizon_s`` enter J (None: every future box of the
    windows, 0.8 s as :func:`~dronecast.windows.split_windows` builds them: 24 at FRED's 30 Hz, 20 at 25 Hz)."""

    horizon_s: float | None = None
    max_steps: int = 400
    learning_rate: float = 0.05
    patience: int = 40
    validation_fraction: float = 0.2
    seed: int = 0


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``horizon_steps`` None: every future box of the training windows (cut to the
    horizon asked in seconds, as :func:`~dronecast.pipeline.stages.train_row` does); a run's description
    records the steps it trained for."""

    epochs: int = 20
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    horizon_steps: int | None = None
    seed: int = 0
    untrained_candidate: bool = True  # the untrained model (= the CV filter) competes as "epoch 0"
    mirror: bool = True  # each training window is mirrored left-right with probability ½ (boxes and cutouts)
    standardize_inputs: bool = True  # φ_h and FS standardized with the training windows' mean and spread

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or (self.horizon_steps is not None and self.horizon_steps < 1):
            raise DronecastError(f"epochs, batch size and horizon steps must be at least 1, got {self.epochs}, "
                                 f"{self.batch_size} and {self.horizon_steps}")


@dataclass(frozen=True)
class SensorConfig:
    """Event-camera and airframe appearance parameters."""

    threshold: float = 0.2  # log-intensity contrast threshold, mean over pixels
    threshold_sigma: float = 0.04  # its spread across pixels
    refractory_us: int = 100
    noise_rate_hz: float = 30_000.0  # background events per second, whole frame
    drone_event_rate_limit_hz: float = 300_000.0  # a drone's events beyond it are dropped at random (rate control)
    blade_contrast: float = 0.35  # log contrast of a blade over the sky
    body_contrast: float = 0.5  # log contrast of the body edge
    blades: int = 2
    hover_rpm: float = 6_000.0
    rotor_radius_m: float = 0.06
    rotor_offset_m: float = 0.15
    rotor_height_m: float = 0.04
    blade_fire_probability: float = 0.35  # share of disc pixels a blade pass triggers
    edge_density: float = 0.6  # events per px of outline per px swept, before the threshold


@dataclass(frozen=True)
class DecorrelationConfig:
    """Greedy decorrelation (:mod:`dronecast.diagnostics.decorrelate`): keep ``keep_fraction`` of the
    pool, drawing ``candidates`` windows a step; α, β weigh the score's terms, ``ridge`` regularizes it."""

    keep_fraction: float = 0.5
    candidates: int = 64
    alpha: float = 1.0
    beta: float = 1.0
    ridge: float = 1e-3
    seed: int = 0
