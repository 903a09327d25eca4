"""Box-only residual rows on real FRED trajectories (shared/fred-sample), beside the baselines.

    python benchmarks/real_trajectories.py [--epochs 30]

Trains ``linear`` and ``mlp`` on one recording (its first 80 % of anchors; the last 20 %, never
trained on, select the checkpoint, the untrained filter being a candidate) and evaluates them with
the CV/CA Kalman and last-four baselines on the other, in both directions (0 → 132, 132 → 0) and
for both horizons, each also behind the outcome gate (``<row>_gated``: per track, the row only once
it has been ahead of the CV filter there, as ``dronecast evaluate`` scores it). No event files are
needed. Every row's uncertainty is calibrated on the held-out 20 % of the training recording (the
learned rows' scale heads are fitted on its first 80 %). Prints Markdown tables, their uncertainty
companions, and summaries of the ratios to the CV filter and of the 90 % coverage and NLL.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from dronecast.configs import TrainConfig
from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.evaluation.protocol import baseline_forecasters, calibrate_forecasters, evaluate
from dronecast.filters.params import PRESETS
from dronecast.report.tables import table1_markdown, uncertainty_markdown
from dronecast.residual.data import ForecastData
from dronecast.residual.gate import gated_forecasts
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import predict_distribution
from dronecast.residual.train import fit_run_uncertainty, train_model
from dronecast.windows import annotation_windows

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epochs", type=int, default=30)
    args = parser.parse_args()
    windows = {r: annotation_windows(read_coordinates(SAMPLE / f"recordings/{r}/coordinates.txt"), r)[0]
               for r in (0, 132)}
    kalman = PRESETS["fred-paper"]
    summary, spread = [], []
    for source, target in ((0, 132), (132, 0)):
        train_all = windows[source]
        cut = int(0.8 * len(train_all))
        for horizon, steps in ((0.4, 12), (0.8, 24)):
            train = ForecastData(train_all.take(np.arange(cut)).horizon(steps))
            held = ForecastData(train_all.take(np.arange(cut, len(train_all))).horizon(steps))
            test = ForecastData(windows[target].horizon(steps))
            predictions, epochs = {}, {}
            with tempfile.TemporaryDirectory() as tmp:
                for row in ("linear", "mlp"):
                    run = Path(tmp) / row
                    best = train_model(run, ResidualConfig.from_name(row), kalman["cv"], train, held,
                                       TrainConfig(epochs=args.epochs, horizon_steps=steps), progress=False)
                    fit_run_uncertainty(run, train, held)
                    predictions[row], epochs[row] = predict_distribution(run, test), best["epoch"]
                    predictions[f"{row}_gated"] = gated_forecasts(predictions[row][0], test.windows, kalman["cv"])[0]
            baselines, _ = calibrate_forecasters(baseline_forecasters(kalman), held.windows, steps)
            results = evaluate({**baselines, **predictions}, test.windows, [horizon])
            print(f"train: recording {source} ({len(train)} + {len(held)} windows), test: recording {target}, "
                  f"{horizon:g} s; chosen epochs {epochs} (0 = the untrained filter)\n")
            print(table1_markdown(results, test.windows.frame.sensor_px))
            print(uncertainty_markdown(results))
            by = results[f"{horizon:g}"]
            spread.append((source, target, horizon, {m: (r["cover90_center"], r["nll_center"])
                                                     for m, r in by.items() if "cover90_center" in r}))
            cv = by["cv_kalman"]["ade_center_px"]
            rows = ("linear", "mlp", "linear_gated", "mlp_gated")
            summary.append((source, target, horizon, cv, [by[r]["ade_center_px"] / cv for r in rows],
                            epochs["linear"], epochs["mlp"]))
    print("| train → test | horizon | CV ADE_C (px) | linear / CV | mlp / CV | linear gated / CV | mlp gated / CV "
          "| chosen epochs (linear, mlp) |")
    print("|---|---|---|---|---|---|---|---|")
    for source, target, horizon, cv, ratios, e_lin, e_mlp in summary:
        print(f"| {source} → {target} | {horizon:g} s | {cv:.2f} | " + " | ".join(f"{r:.3f}" for r in ratios)
              + f" | {e_lin}, {e_mlp} |")
    methods = list(spread[0][3])  # the gated rows are points: no spread
    print("\n| train → test | horizon | " + " | ".join(f"{m} cover90 / NLL_C" for m in methods) + " |")
    print("|---|---|" + "---|" * len(methods))
    for source, target, horizon, by in spread:
        print(f"| {source} → {target} | {horizon:g} s | "
              + " | ".join(f"{by[m][0]:.1%} / {by[m][1]:.2f}" for m in methods) + " |")


if __name__ == "__main__":
    main()
