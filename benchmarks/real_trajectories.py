"""Box-only residual rows on real FRED trajectories (shared/fred-sample), beside the baselines.

    python benchmarks/real_trajectories.py [--epochs 30]

Trains ``linear`` and ``mlp`` on recording 0 (its first 80 % of anchors; the last 20 % select the
checkpoint) and evaluates them with the CV/CA Kalman and last-four baselines on recording 132, for
both horizons. No event files are needed. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from dronecast.configs import TrainConfig
from dronecast.evaluation import baseline_forecasters, evaluate
from dronecast.filters.params import PRESETS
from dronecast.fred.annotations import read_coordinates
from dronecast.report.tables import table1_markdown
from dronecast.residual.data import ForecastData
from dronecast.residual.model import ResidualConfig
from dronecast.residual.train import load_model, predict, train_model
from dronecast.windows import annotation_windows

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epochs", type=int, default=30)
    args = parser.parse_args()
    windows = {r: annotation_windows(read_coordinates(SAMPLE / f"recordings/{r}/coordinates.txt"), r)[0]
               for r in (0, 132)}
    train_all = windows[0]
    cut = int(0.8 * len(train_all))
    kalman = PRESETS["fred-paper"]
    for horizon, steps in ((0.4, 12), (0.8, 24)):
        train = ForecastData(train_all.take(np.arange(cut)).horizon(steps))
        held = ForecastData(train_all.take(np.arange(cut, len(train_all))).horizon(steps))
        test = ForecastData(windows[132].horizon(steps))
        predictions = {}
        with tempfile.TemporaryDirectory() as tmp:
            for row in ("linear", "mlp"):
                run = Path(tmp) / row
                train_model(run, ResidualConfig.from_name(row), kalman["cv"], train, held,
                            TrainConfig(epochs=args.epochs, horizon_steps=steps), progress=False)
                predictions[row] = predict(load_model(run)[0], test)
        results = evaluate({**baseline_forecasters(kalman), **predictions}, test.windows, [horizon])
        print(f"train: recording 0 ({len(train)} + {len(held)} windows), test: recording 132, {horizon:g} s\n")
        print(table1_markdown(results))


if __name__ == "__main__":
    main()
