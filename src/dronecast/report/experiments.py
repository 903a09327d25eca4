"""Training and scoring the residual rows under one protocol, with every run cached on disk.

An :class:`Experiment` owns an output folder: prepared inputs under ``prepared/<part>`` and one run
folder per (training set, row, horizon) under ``runs/<training>/<row>-<horizon>``. A finished run is
reused, an unfinished one resumed, so the tables built from it can be rebuilt at no cost.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dronecast.configs import TrainConfig
from dronecast.constants import HORIZONS_S
from dronecast.diagnostics.subsets import subset_mask
from dronecast.errors import DronecastError
from dronecast.evaluation import baseline_forecasters, evaluate, horizon_steps
from dronecast.filters.params import load_kalman_params
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.residual.data import ForecastData, load_split
from dronecast.residual.model import ResidualConfig, ResidualForecaster
from dronecast.residual.train import load_model, predict, run_finished, train_model
from dronecast.windows import SplitConfig, Windows

ROWS = ("linear", "mlp", "cnn-ef", "cnn-cstr")
BASELINES = ("cv_kalman", "ca_kalman", "last_four")


@dataclass(frozen=True)
class ExperimentConfig:
    """Rows, horizons and training budget; ``split`` holds the window caps."""

    rows: tuple[str, ...] = ROWS
    horizons: tuple[float, ...] = HORIZONS_S
    epochs: int = 20
    split: SplitConfig = field(default_factory=SplitConfig)
    kalman_params: str = "fred-paper"
    device: str = "cpu"
    seed: int = 0
    clock: str | int = "auto"  # event and frame clocks for prepared inputs (dronecast.fred.events.parse_clock)


@dataclass
class Experiment:
    root: Path
    out: Path
    config: ExperimentConfig
    workers: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.root, self.out = Path(self.root), Path(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.kalman = load_kalman_params(self.config.kalman_params)
        self._predictions: dict[tuple, tuple[torch.Tensor, Windows]] = {}
        images = sorted({ResidualConfig.from_name(r).image for r in self.config.rows} - {None})
        self.prepared = self.out / "prepared" if images else None
        if self.prepared is not None:
            for part in ("train", "train-eval", "test"):
                prepare(self.root, self.prepared / part, PrepareConfig(part=part, split=self.config.split,
                                                                      inputs=tuple(images), clock=self.config.clock),
                        workers=self.workers, progress=self.progress)

    def data(self, row: str, part: str, horizon: float, subset: Path | None = None, *,
             scored: bool = False) -> ForecastData:
        """A part for a row; ``scored`` data comes from the prepared windows when there are any, so
        that every row is scored on the same windows."""
        config = ResidualConfig.from_name(row)
        prepared = self.prepared if (config.image or (scored and self.prepared)) else None
        return load_split(config, part, horizon_steps(horizon), data=self.root, prepared=prepared,
                          split=self.config.split, subset=subset)

    def run_dir(self, row: str, horizon: float, training: str = "canonical") -> Path:
        """The run folder of a row trained on ``training`` windows (canonical, decorrelated, random)."""
        return self.out / "runs" / training / f"{row}-{horizon:g}"

    def model(self, row: str, horizon: float, training: str = "canonical",
              train_subset: Path | None = None) -> ResidualForecaster:
        """The trained model of a row (trained now unless its run has finished)."""
        run = self.run_dir(row, horizon, training)
        if not run_finished(run):
            steps = horizon_steps(horizon)
            source = {"data": str(self.root), "prepared": str(self.prepared) if self.prepared else None,
                      "split": asdict(self.config.split), "kalman_params": self.config.kalman_params}
            train_model(run, ResidualConfig.from_name(row), self.kalman["cv"],
                        self.data(row, "train", horizon, train_subset), self.data(row, "train-eval", horizon),
                        TrainConfig(epochs=self.config.epochs, horizon_steps=steps, seed=self.config.seed), source,
                        resume=(run / "run.json").is_file(), device=self.config.device, progress=self.progress)
        return load_model(run)[0]

    def predictions(self, row: str, horizon: float, training: str = "canonical",
                    test_subset: Path | None = None) -> torch.Tensor:
        """Forecasts [N,T,4] of a trained run on the scored test windows (or a subset of them),
        computed once per run: a subset's forecasts are rows of the whole test split's."""
        key = (row, horizon, training)
        if key not in self._predictions:
            run = self.run_dir(row, horizon, training)
            if not run_finished(run):
                raise DronecastError(f"run {row} {horizon:g} s ({training}) has not finished training", run)
            test = self.data(row, "test", horizon, scored=True)
            self._predictions[key] = (predict(load_model(run)[0], test, self.config.device), test.windows)
        full, windows = self._predictions[key]
        if test_subset is None:
            return full
        # the scored windows already lack those without inputs: the subset's other windows
        mask = subset_mask(test_subset, windows, self.root, self.config.split.split, "test", strict=False)
        return full[torch.from_numpy(mask)]

    def score(self, runs: dict[str, str], horizon: float, test_subset: Path | None = None,
              baselines: tuple[str, ...] = BASELINES, kalman: dict | None = None) -> dict[str, dict]:
        """Metrics of trained runs (row → training they had) and of the named baselines (filters
        with ``kalman``'s parameters, by default the experiment's) on the test windows, or a subset."""
        windows = self.data("mlp", "test", horizon, test_subset, scored=True).windows
        predictions = {row: self.predictions(row, horizon, training, test_subset) for row, training in runs.items()}
        chosen = {k: f for k, f in baseline_forecasters(kalman or self.kalman).items() if k in baselines}
        results = evaluate({**chosen, **predictions}, windows, [horizon])[f"{horizon:g}"]
        return {name: {k: v for k, v in m.items() if k != "curves"} for name, m in results.items()}
