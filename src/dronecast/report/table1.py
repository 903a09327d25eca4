"""Table 1 of the paper on any FRED root: every row trained for both horizons, one protocol.

Stages, each cached in the output folder and skipped when already done:
prepared inputs (``prepared/<part>``, only when an event model is asked for), one training run per
row and horizon (``runs/<row>-<horizon>``, resumable), and the evaluation of all rows beside the
baselines on the same test windows (``results.json``, ``table1.md``, ``table1.tex``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from dronecast.baselines import baseline_forecasters, evaluate, horizon_steps
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.kalman_params import load_kalman_params
from dronecast.report.tables import table1_latex, table1_markdown
from dronecast.residual.data import load_split
from dronecast.residual.model import ResidualConfig
from dronecast.residual.train import TrainConfig, load_model, predict, train_model
from dronecast.windows import SplitConfig

ROWS = ("linear", "mlp", "cnn-ef", "cnn-cstr")


@dataclass(frozen=True)
class Table1Config:
    """Rows, horizons and training budget; ``split`` holds the window caps."""

    rows: tuple[str, ...] = ROWS
    horizons: tuple[float, ...] = (0.4, 0.8)
    epochs: int = 20
    split: SplitConfig = SplitConfig()
    kalman_params: str = "fred-paper"
    device: str = "cpu"
    seed: int = 0


SCALES = {
    "paper": Table1Config(),
    "small": Table1Config(epochs=4, split=SplitConfig(train_cap=4_000, train_eval_cap=1_000)),
}


def run_table1(root: str | Path, out: str | Path, config: Table1Config = Table1Config(), workers: int | None = None,
               progress: bool = True) -> dict:
    """Train and evaluate every row; returns ``{horizon: {method: metrics}}`` and writes the tables."""
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    images = sorted({ResidualConfig.from_name(r).image for r in config.rows} - {None})
    prepared = None
    if images:
        prepared = out / "prepared"
        for part in ("train", "train-eval", "test"):
            prepare(root, prepared / part, PrepareConfig(part=part, split=config.split, inputs=tuple(images)),
                    workers=workers, progress=progress)
    kalman = load_kalman_params(config.kalman_params)
    results: dict = {}
    for horizon in config.horizons:
        steps = horizon_steps(horizon)
        label = f"{horizon:g}"
        predictions, test_windows = {}, None
        for row in config.rows:
            model_config = ResidualConfig.from_name(row)
            source = {"data": str(root), "prepared": str(prepared) if prepared else None,
                      "split": asdict(config.split), "kalman_params": config.kalman_params}
            load = {"data": root, "prepared": prepared if model_config.image else None, "split": config.split}
            run = out / "runs" / f"{row}-{label}"
            train_config = TrainConfig(epochs=config.epochs, horizon_steps=steps, seed=config.seed)
            if not _finished(run, config.epochs):
                train = load_split(model_config, "train", steps, **load)
                held = load_split(model_config, "train-eval", steps, **load)
                train_model(run, model_config, kalman["cv"], train, held, train_config, source,
                            resume=(run / "run.json").is_file(), device=config.device, progress=progress)
            model, _ = load_model(run)
            # every row is scored on the prepared test windows when there are any, so all share them
            test = load_split(model_config, "test", steps, data=root, prepared=prepared, split=config.split)
            test_windows = test.windows if test_windows is None else test_windows
            predictions[row] = predict(model, test, config.device)
        results[label] = {k: {m: v for m, v in r.items() if m != "curves"}
                          for k, r in evaluate({**baseline_forecasters(kalman), **predictions}, test_windows,
                                               [horizon])[label].items()}
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "table1.md").write_text(table1_markdown(results))
    (out / "table1.tex").write_text(table1_latex(results))
    return results


def _finished(run: Path, epochs: int) -> bool:
    metrics = run / "metrics.jsonl"
    return metrics.is_file() and len(metrics.read_text().splitlines()) >= epochs and (run / "best.pt").is_file()


def scaled(name: str, **changes) -> Table1Config:
    """A named scale (paper | small) with fields changed."""
    return replace(SCALES[name], **changes)
