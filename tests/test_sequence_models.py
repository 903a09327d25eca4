"""FRED's learned baselines (LSTM, Transformer, CNN+Transformer) in our training code path."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dronecast.configs import TrainConfig
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.residual.data import ForecastData, predict
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import build_forecaster, load_model
from dronecast.residual.sequence import SequenceForecaster
from dronecast.residual.train import train_model
from dronecast.windows import SplitConfig, split_windows
from helpers import synthetic_fred

EPOCHS = 12


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    root = synthetic_fred(tmp_path_factory.mktemp("s"), recordings=16, duration_s=40.0, seed=4, events=False)
    split = SplitConfig(train_cap=4000, train_eval_cap=1000)
    return {p: split_windows(root, p, split)[0] for p in ("train", "train-eval", "test")}


@pytest.mark.parametrize("name", ["lstm", "transformer", "cnn-transformer"])
def test_shapes_and_the_untrained_model_holds_the_last_box(name):
    model = build_forecaster(ResidualConfig.from_name(name), FRED_PAPER_CV, 24)
    assert isinstance(model, SequenceForecaster) and model.reconstructs_history
    hb = torch.rand(5, 13, 4) * 0.5 + 0.2
    ht = (torch.arange(13.0) - 12)[None].expand(5, -1) / 30
    ft = torch.arange(1, 13.0)[None].expand(5, -1) / 30  # a 0.4 s horizon from a model with 24-step heads
    image = torch.rand(5, 3, 64, 64) if name == "cnn-transformer" else None
    future, past = model(hb, ht, ft, image, with_past=True)
    assert future.shape == (5, 12, 4) and past.shape == (5, 13, 4)
    torch.testing.assert_close(future, hb[:, -1:].expand(-1, 12, -1))
    torch.testing.assert_close(past, hb[:, -1:].expand(-1, 13, -1))


def test_names_and_inputs():
    from dronecast.errors import DronecastError

    assert ResidualConfig.from_name("cnn-transformer").image == "ef"
    assert [ResidualConfig.from_name(n).name for n in ("lstm", "transformer", "cnn-transformer", "cnn-cstr")] == \
        ["lstm", "transformer", "cnn-transformer", "cnn-cstr"]
    with pytest.raises(DronecastError, match="event-frame"):
        ResidualConfig(variant="cnn-transformer", image="cstr")
    with pytest.raises(DronecastError, match="needs ef inputs"):
        build_forecaster(ResidualConfig.from_name("cnn-transformer"), FRED_PAPER_CV, 12)(
            torch.rand(1, 13, 4), torch.zeros(1, 13), torch.ones(1, 12))


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_short_training_beats_last_four_and_reloads(parts, name, tmp_path):
    """Twelve epochs on 2,425 synthetic windows: better than the last-four extrapolator on unseen test
    recordings (0.8 s), with the future + ½ history loss; the saved run reloads to the same forecasts."""
    from dronecast.evaluation.protocol import baseline_forecasters, evaluate

    run = tmp_path / "run"
    best = train_model(run, ResidualConfig.from_name(name), FRED_PAPER_CV, ForecastData(parts["train"]),
                       ForecastData(parts["train-eval"]), TrainConfig(epochs=EPOCHS, horizon_steps=24),
                       progress=False)
    assert best["epoch"] > 0  # training beat holding the last box on the held-out recordings
    test = ForecastData(parts["test"])
    model = load_model(run)[0]
    pred = predict(model, test)
    res = evaluate({"model": pred, **baseline_forecasters({})}, parts["test"], (0.8,))["0.8"]
    assert res["model"]["ade_center_px"] < res["last_four"]["ade_center_px"]
    assert torch.equal(predict(load_model(run)[0], test), pred)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == EPOCHS + 1 and all(np.isfinite(x.get("train_loss", 0.0)) for x in lines)


def test_trains_on_real_annotations_and_rpm_needs_events(sample, tmp_path, capsys):
    """FRED's box-only baselines train on the real sample's annotations through the CLI (both
    recordings listed for training, so that train-eval holds one, and a copy of one as the test
    recording: a recording may be in one part only); the RPM row asks for events,
    which that root does not have, and says so in one line."""
    from dronecast.cli import main
    from helpers import make_root, train_run

    real_root = make_root(tmp_path / "fred", sample, train=[0, 132], test=[1132], copies={1132: 132})
    train_run(real_root, tmp_path / "run", "transformer")
    assert "Transformer (FRED's)" in capsys.readouterr().out
    assert main(["baselines", "--data", str(real_root), "--rpm"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no event file" in err[0]
