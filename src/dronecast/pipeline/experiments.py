"""Training and scoring the residual rows under one protocol, with every run cached on disk.

An :class:`Experiment` names the places in an output folder: prepared inputs under
``prepared/<part>`` (written by :meth:`Experiment.prepare_inputs`, the one step that must run
before event rows train) and one run folder per (training set, row, horizon) under
``runs/<training>/<row>-<horizon>``. Creating one prepares, trains and writes nothing. A finished run
is reused, an unfinished one resumed, so the tables built from it can be rebuilt at no cost.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from dronecast.configs import TrainConfig
from dronecast.constants import HORIZONS_S, RUN_FILE
from dronecast.errors import DronecastError
from dronecast.evaluation.protocol import baseline_forecasters, calibration_part, score
from dronecast.filters.params import DEFAULT_PRESET, load_kalman_params
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.pipeline.stages import DataSource, train_row
from dronecast.residual.data import ForecastData
from dronecast.residual.model import ResidualConfig, ResidualForecaster
from dronecast.residual.run import load_model, predict_distribution, run_finished
from dronecast.subsets import subset_mask
from dronecast.windows import SplitConfig, Windows

ROWS = ("linear", "mlp", "cnn-ef", "cnn-cstr")  # the paper's learned rows (Tables 1, 3 and 4)
PEER_ROWS = ("lstm", "transformer", "cnn-transformer")  # FRED's baselines under our protocol (Table 1)
BASELINES = ("cv_kalman", "ca_kalman", "last_four")
PEER_BASELINES = ("centre_kalman", "rpm_kalman")  # Hari Prasanth et al.'s filter, plain and RPM-modulated


@dataclass(frozen=True)
class ExperimentConfig:
    """Rows, horizons and training budget; ``split`` holds the window caps."""

    rows: tuple[str, ...] = ROWS + PEER_ROWS
    horizons: tuple[float, ...] = HORIZONS_S
    epochs: int = 20
    split: SplitConfig = field(default_factory=SplitConfig)
    kalman_params: str = DEFAULT_PRESET
    device: str = "cpu"
    seed: int = 0
    clock: str | int = "auto"  # event and frame clocks for prepared inputs (dronecast.datasets.fred.events.parse_clock)
    untrained_candidate: bool = True  # the untrained model (= CV filter) competes as epoch 0; the paper's scale: no
    mirror: bool = True  # left-right mirror augmentation of training windows; the paper's scale: no
    standardize_inputs: bool = True  # inputs standardized on the training windows; the paper's scale: no
    image_channels: int = 64  # the CNN rows' encoder width (ResNet-18's, the paper's: 64; cost goes with its square)


@dataclass
class Experiment:
    root: Path
    out: Path
    config: ExperimentConfig
    workers: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.root, self.out = Path(self.root), Path(self.out)
        self.kalman = load_kalman_params(self.config.kalman_params)
        self._predictions: dict[tuple, tuple[tuple[torch.Tensor, torch.Tensor], Windows]] = {}
        self.images = tuple(sorted({ResidualConfig.from_name(r).image for r in self.config.rows} - {None}))
        self.prepared = self.out / "prepared" if self.images else None

    def prepare_inputs(self) -> None:
        """Prepare (or resume preparing) the event inputs of train, train-eval and test, when a row needs them."""
        if self.prepared is None:
            return
        for part in ("train", "train-eval", "test"):
            prepare(self.root, self.prepared / part, PrepareConfig(part=part, split=self.config.split,
                                                                  inputs=self.images, clock=self.config.clock),
                    workers=self.workers, progress=self.progress)

    def source(self, row: str, *, scored: bool = False) -> DataSource:
        """Where a row's windows come from; ``scored`` windows are the prepared ones when there are
        any, so that every row is scored on the same windows."""
        image = ResidualConfig.from_name(row).image is not None
        return DataSource(self.root, self.prepared if (image or scored) else None, self.config.split)

    def data(self, row: str, part: str, horizon: float, subset: Path | None = None, *,
             scored: bool = False) -> ForecastData:
        """A part for a row (see :meth:`source`)."""
        return self.source(row, scored=scored).load(ResidualConfig.from_name(row), part, horizon, subset)

    def run_dir(self, row: str, horizon: float, training: str = "canonical") -> Path:
        """The run folder of a row trained on ``training`` windows (canonical, decorrelated, random)."""
        return self.out / "runs" / training / f"{row}-{horizon:g}"

    def model(self, row: str, horizon: float, training: str = "canonical",
              train_subset: Path | None = None) -> ResidualForecaster:
        """The trained model of a row (trained now unless its run has finished)."""
        run = self.run_dir(row, horizon, training)
        if not run_finished(run):
            config = TrainConfig(epochs=self.config.epochs, seed=self.config.seed,
                                 untrained_candidate=self.config.untrained_candidate, mirror=self.config.mirror,
                                 standardize_inputs=self.config.standardize_inputs)
            model = ResidualConfig.from_name(row)
            if model.image is not None:  # the CNN rows' encoder width; the other rows have none
                model = replace(model, image_channels=self.config.image_channels)
            train_row(run, model, horizon, self.source(row), self.config.kalman_params, config, train_subset,
                      device=self.config.device, resume=(run / RUN_FILE).is_file(), progress=self.progress)
        return load_model(run)[0]

    def predictions(self, row: str, horizon: float, training: str = "canonical",
                    test_subset: Path | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Forecasts (boxes [N,T,4], calibrated std [N,T,4]) of a trained run on the scored test
        windows (or a subset of them), computed once per run: a subset's are rows of the whole
        test split's."""
        key = (row, horizon, training)
        if key not in self._predictions:
            run = self.run_dir(row, horizon, training)
            if not run_finished(run):
                raise DronecastError(f"run {row} {horizon:g} s ({training}) has not finished training", run)
            test = self.data(row, "test", horizon, scored=True)
            self._predictions[key] = (predict_distribution(run, test, self.config.device), test.windows)
        full, windows = self._predictions[key]
        if test_subset is None:
            return full
        # the scored windows already lack those without inputs: the subset's other windows
        mask = torch.from_numpy(subset_mask(test_subset, windows, self.root, self.config.split.split, "test",
                                            strict=False))
        return full[0][mask], full[1][mask]

    def score(self, runs: dict[str, str], horizon: float, test_subset: Path | None = None,
              baselines: tuple[str, ...] = BASELINES, kalman: dict | None = None) -> dict[str, dict]:
        """Metrics of trained runs (row → training they had) and of the named baselines (filters
        with ``kalman``'s parameters, by default the experiment's) on the test windows, or a subset;
        every row's uncertainty calibrated on the scored train-eval windows."""
        windows = self.data("mlp", "test", horizon, test_subset, scored=True).windows
        held_out = self.data("mlp", calibration_part("test"), horizon, scored=True).windows
        predictions = {row: self.predictions(row, horizon, training, test_subset) for row, training in runs.items()}
        kalman = kalman or self.kalman
        events = self.root if self.prepared is not None else None  # the RPM-modulated filter reads them
        chosen = {k: f for k, f in baseline_forecasters(kalman, events, self.progress).items() if k in baselines}
        return score({**chosen, **predictions}, windows, (horizon,), held_out=held_out)[f"{horizon:g}"]
