"""Residual forecasters: the rollout, training, resume after a kill, DDP, evaluation, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from dronecast.cli import main
from dronecast.configs import TrainConfig
from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.residual.data import ForecastData, load_split
from dronecast.residual.model import ResidualConfig, ResidualForecaster
from dronecast.residual.run import load_model
from dronecast.residual.train import train_model
from dronecast.windows import SplitConfig
from helpers import CLI, synthetic_fred


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth"), workers=2, recordings=6, duration_s=12.0, seed=8)


def _data(root, part, name="mlp", steps=12):
    return load_split(ResidualConfig.from_name(name), part, steps, data=root)


@pytest.mark.parametrize("name", ["linear", "mlp", "cnn-cstr"])
def test_untrained_model_is_the_cv_filter(root, name):
    data = _data(root, "test", "mlp")
    b = data.batch(np.arange(40))
    model = ResidualForecaster(ResidualConfig.from_name(name), FRED_PAPER_CV)
    image = torch.rand(40, 3, 64, 64) if name.startswith("cnn") else None
    out = model(b["history_boxes"], b["history_t_s"], b["future_t_s"], image)
    ref = kalman_forecast(b["history_boxes"].double(), b["history_t_s"].double(), b["future_t_s"].double(),
                          FRED_PAPER_CV)
    np.testing.assert_allclose(out.detach().double(), ref, atol=1e-5)


@pytest.mark.parametrize("name", ["linear", "mlp"])
def test_input_scaling_is_the_training_windows_mean_and_spread(root, name, tmp_path):
    """fit_input_scaling against NumPy on the same windows: φ_h (12 boxes relative to the final
    one, with relative times) and FS (centre mapped to [−1, 1]); scales floored at 0.01; an
    untrained standardized model still forecasts as the CV filter; training saves the scaling."""
    from dronecast.filters.kalman import filter_history
    from dronecast.residual.model import SCALE_FLOOR
    w = _data(root, "train").windows
    model = ResidualForecaster(ResidualConfig.from_name(name), FRED_PAPER_CV).double()
    hb, ht = torch.from_numpy(w.history_boxes), torch.from_numpy(w.history_t_s)
    model.fit_input_scaling(hb, ht)
    rel = np.concatenate([w.history_boxes[:, 1:] - w.history_boxes[:, -1:],
                          (w.history_t_s[:, 1:] - w.history_t_s[:, -1:])[..., None]], -1).reshape(len(w), -1)
    state = filter_history(hb, ht, FRED_PAPER_CV).numpy()  # [N,4,2]: channel, (position, velocity)
    fs = np.concatenate([state[:, :2, 0] * 2 - 1, state[:, 2:, 0], state[:, :, 1]], 1)
    for x, shift, scale in ((rel, model.history_shift, model.history_scale), (fs, model.state_shift, model.state_scale)):
        np.testing.assert_allclose(shift.numpy(), x.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(scale.numpy(), np.maximum(x.std(0, ddof=1), SCALE_FLOOR), rtol=1e-9)
    assert (model.state_scale[6:] == SCALE_FLOOR).all()  # the preset barely lets the size velocities move
    b = _data(root, "test").batch(np.arange(30))
    out = model(*(b[k].double() for k in ("history_boxes", "history_t_s", "future_t_s")))
    ref = kalman_forecast(*(b[k].double() for k in ("history_boxes", "history_t_s", "future_t_s")), FRED_PAPER_CV)
    np.testing.assert_allclose(out.detach(), ref, atol=1e-9)
    train_model(tmp_path / "run", ResidualConfig.from_name(name), FRED_PAPER_CV, _data(root, "train"),
                _data(root, "train-eval"), TrainConfig(epochs=1, horizon_steps=12), progress=False)
    saved = load_model(tmp_path / "run")[0]
    np.testing.assert_allclose(saved.state_shift.double().numpy(), fs.mean(0), rtol=1e-4, atol=1e-6)


def test_rollout_by_hand():
    """With a constant learned acceleration the rollout is b + v t + ½ a t² (clamped)."""
    model = ResidualForecaster(ResidualConfig.from_name("linear"), FRED_PAPER_CV)
    with torch.no_grad():
        model.head.bias[:] = torch.tensor([0.2, -0.1, 0.0, 0.0])
    hb = torch.full((1, 13, 4), 0.5)
    hb[..., 2:] = 0.1
    ht = (torch.arange(13.0) - 12) * 0.033333
    ft = torch.arange(1, 5.0) * 0.033333
    out = model(hb, ht[None], ft[None])
    expected = 0.5 + 0.5 * torch.tensor([0.2, -0.1])[None] * ft[:, None] ** 2
    np.testing.assert_allclose(out[0, :, :2].detach(), expected, atol=1e-6)


class _Interrupted(ForecastData):
    """Training data whose ``stop_after``-th batch raises KeyboardInterrupt, as a Ctrl-C would."""

    def __init__(self, data, stop_after):
        super().__init__(data.windows, data.images, data.image_rows)
        self.calls, self.stop_after = 0, stop_after

    def batch(self, index, device="cpu"):
        self.calls += 1
        if self.calls == self.stop_after:
            raise KeyboardInterrupt
        return super().batch(index, device)


def test_training_improves_over_the_filter_and_resume_matches(root, tmp_path):
    train, held = _data(root, "train"), _data(root, "train-eval")
    config = TrainConfig(epochs=3, horizon_steps=12, seed=1)
    cfg = ResidualConfig.from_name("mlp")
    full = train_model(tmp_path / "a", cfg, FRED_PAPER_CV, train, held, config, progress=False)
    # interrupted in the second epoch, then resumed
    steps_per_epoch = -(-len(train) // config.batch_size)
    with pytest.raises(KeyboardInterrupt):
        train_model(tmp_path / "b", cfg, FRED_PAPER_CV, _Interrupted(train, steps_per_epoch + 2), held, config,
                    progress=False)
    assert torch.load(tmp_path / "b" / "last.pt", weights_only=False)["epoch"] == 0
    resumed = train_model(tmp_path / "b", cfg, FRED_PAPER_CV, train, held, config, resume=True, progress=False)
    assert resumed == full
    a, b = (torch.load(tmp_path / d / "best.pt", weights_only=True)["model"] for d in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    lines = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1, 2, 3]  # 0: the untrained model, a checkpoint candidate
    # finished: the best metrics are kept, the optimizer-laden resume state is gone
    for d in ("a", "b"):
        assert not (tmp_path / d / "last.pt").exists()
        assert json.loads((tmp_path / d / "finished.json").read_text()) == full
    assert train_model(tmp_path / "b", cfg, FRED_PAPER_CV, train, held, config, resume=True, progress=False) == full
    # the best checkpoint is the epoch (0 = untrained) with the lowest held-out J = FDE_C + 0.25 ADE_C − 100 mIoU
    j = [x["eval_fde_center_px"] + 0.25 * x["eval_ade_center_px"] - 100 * x["eval_miou"] for x in lines]
    assert full["epoch"] == int(np.argmin(j)) and full["j"] == pytest.approx(min(j), rel=1e-12)
    from dronecast.residual.train import evaluate_model
    assert lines[0]["eval_loss"] == evaluate_model(ResidualForecaster(cfg, FRED_PAPER_CV), held)["loss"]


def test_training_beats_the_filter_on_held_out_recordings(tmp_path):
    """On a default synthetic FRED, a few epochs of the MLP row (the paper's recipe: inputs unscaled, no mirroring)
    lower the held-out loss below the CV filter it starts from (epoch 0), and the chosen checkpoint
    is a trained one."""
    root = synthetic_fred(tmp_path / "s", recordings=8, duration_s=60.0, events=False)
    split = SplitConfig(train_cap=4000, train_eval_cap=1000)
    train, held = (load_split(ResidualConfig.from_name("mlp"), p, 12, data=root, split=split)
                   for p in ("train", "train-eval"))
    best = train_model(tmp_path / "run", ResidualConfig.from_name("mlp"), FRED_PAPER_CV, train, held,
                       TrainConfig(epochs=8, horizon_steps=12, seed=0, mirror=False, standardize_inputs=False),
                       progress=False)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert best["epoch"] > 0 and best["loss"] < lines[0]["eval_loss"]


def test_killed_run_resumes_to_the_same_result(root, tmp_path):
    args = ["train", "--model", "linear", "--data", str(root), "--out", str(tmp_path / "run"), "--epochs", "6",
            "--horizon", "0.4"]
    ref = ["train", "--model", "linear", "--data", str(root), "--out", str(tmp_path / "ref"), "--epochs", "6",
           "--horizon", "0.4"]
    assert main(ref) == 0
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (tmp_path / "run" / "last.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=False)["epoch"] < 5  # killed mid-run
    assert not (tmp_path / "run" / "test_metrics.json").exists()
    assert main([*args, "--resume"]) == 0
    a, b = (torch.load(tmp_path / d / "best.pt", weights_only=True) for d in ("ref", "run"))
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert not (tmp_path / "run" / "last.pt").exists()
    assert (tmp_path / "run" / "finished.json").read_text() == (tmp_path / "ref" / "finished.json").read_text()
    assert json.loads((tmp_path / "run" / "test_metrics.json").read_text()) == \
        json.loads((tmp_path / "ref" / "test_metrics.json").read_text())


def test_run_folder_errors(root, tmp_path):
    train, held = _data(root, "train"), _data(root, "train-eval")
    config = TrainConfig(epochs=1, horizon_steps=12)
    train_model(tmp_path / "r", ResidualConfig.from_name("linear"), FRED_PAPER_CV, train, held, config, progress=False)
    with pytest.raises(DronecastError, match="another configuration"):
        train_model(tmp_path / "r", ResidualConfig.from_name("mlp"), FRED_PAPER_CV, train, held, config,
                    progress=False)
    with pytest.raises(DronecastError, match="pass --resume"):
        train_model(tmp_path / "r", ResidualConfig.from_name("linear"), FRED_PAPER_CV, train, held, config,
                    progress=False)
    with pytest.raises(DronecastError, match="nothing to resume"):
        train_model(tmp_path / "new", ResidualConfig.from_name("linear"), FRED_PAPER_CV, train, held, config,
                    resume=True, progress=False)
    # a run.json from before the image encoder's width was recorded is the same configuration (ResNet-18's)
    desc = json.loads((tmp_path / "r" / "run.json").read_text())
    (tmp_path / "r" / "run.json").write_text(json.dumps(desc | {"model": {
        k: v for k, v in desc["model"].items() if k != "image_channels"}}))
    assert train_model(tmp_path / "r", ResidualConfig.from_name("linear"), FRED_PAPER_CV, train, held, config,
                       resume=True, progress=False)["epoch"] in (0, 1)
    # a checkpoint of another model
    desc = json.loads((tmp_path / "r" / "run.json").read_text())
    desc["model"] = ResidualConfig.from_name("mlp").as_dict()
    (tmp_path / "r" / "run.json").write_text(json.dumps(desc))
    with pytest.raises(DronecastError, match="does not fit model mlp"):
        load_model(tmp_path / "r")
    with pytest.raises(DronecastError, match="no run.json"):
        load_model(tmp_path / "missing")


def test_nan_loss_stops_with_the_step(root, tmp_path):
    train, held = _data(root, "train"), _data(root, "train-eval")
    bad = ForecastData(train.windows.take(np.arange(len(train))))
    bad.windows.future_boxes = bad.windows.future_boxes.copy()
    bad.windows.future_boxes[:] = np.nan
    with pytest.raises(DronecastError, match=r"loss became nan at epoch 1, step 1"):
        train_model(tmp_path / "r", ResidualConfig.from_name("mlp"), FRED_PAPER_CV, bad, held,
                    TrainConfig(epochs=1, horizon_steps=12), progress=False)


def test_event_model_needs_event_inputs(root):
    with pytest.raises(DronecastError, match="needs event inputs: run 'dronecast prepare'"):
        _data(root, "train", "cnn-cstr")


def test_cnn_trains_on_prepared_inputs_and_evaluates(root, tmp_path, capsys):
    prepared = tmp_path / "prepared"
    for part in ("train", "train-eval", "test"):
        assert main(["prepare", "--data", str(root), "--split", part, "--out", str(prepared / part),
                     "--inputs", "cstr", "--workers", "1", "--train-cap", "256"]) == 0
    run = tmp_path / "run"
    train = ["train", "--model", "cnn-cstr", "--prepared", str(prepared), "--out", str(run), "--epochs", "1",
             "--horizon", "0.4"]
    # the store fixed its windows: a cap given to train would be ignored, so it is refused
    assert main([*train, "--train-cap", "100"]) == 2
    assert "--train-cap cannot be used with --prepared" in capsys.readouterr().err
    assert main(train) == 0
    recorded = json.loads((run / "run.json").read_text())["source"]["split"]
    assert recorded["train_cap"] == 256  # what the windows were cut with, not a default
    assert main(["evaluate", str(run), "--json", str(tmp_path / "eval.json")]) == 0
    results = json.loads((tmp_path / "eval.json").read_text())
    assert set(results["0.4"]) == {"cnn-cstr", "cnn-cstr_gated", "cv_kalman", "ca_kalman", "centre_kalman",
                                   "last_four"}
    gated = results["0.4"]["cnn-cstr_gated"]
    assert 0 <= gated["row_used"] <= 1 and "nll_center" not in gated  # points only
    out = capsys.readouterr()
    assert "| CNN→Acc | CSTR+Boxes+FS |" in out.out and "| CNN→Acc, outcome-gated | CSTR+Boxes+FS |" in out.out
    assert f"the row forecast {gated['row_used']:.1%} of these windows" in out.err
    with pytest.raises(DronecastError, match="needs ef inputs"):
        load_split(ResidualConfig.from_name("cnn-ef"), "train", 12, prepared=prepared)


@pytest.mark.skipif(sys.platform != "linux", reason="torchrun test on Linux")
def test_ddp_two_processes_on_gloo(root, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533", "-m",
           "dronecast.cli", "train", "--model", "mlp", "--data", str(root), "--out", str(tmp_path / "ddp"),
           "--epochs", "1", "--horizon", "0.4", "--train-cap", "257"]  # 257 = 2 × 128 + 1: unequal rank shares
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2 and (tmp_path / "ddp" / "test_metrics.json").is_file()  # epochs 0 (untrained) and 1


@pytest.mark.skipif(sys.platform != "linux", reason="torchrun test on Linux")
def test_ddp_ranks_stop_with_rank0s_refusal(root, tmp_path):
    """Rank 0 alone checks the run folder; when it refuses, every rank stops with its message
    instead of waiting in a collective."""
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "metrics.jsonl").write_text("not mine\n")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29534", "-m",
           "dronecast.cli", "train", "--model", "linear", "--data", str(root), "--out", str(foreign),
           "--epochs", "1", "--horizon", "0.4"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert out.returncode != 0
    assert out.stderr.count("was not written by 'dronecast train'") == 2  # both ranks say why
    assert (foreign / "metrics.jsonl").read_text() == "not mine\n"


@pytest.mark.parametrize(("n", "world", "batch"), [(257, 2, 128), (1000, 3, 128), (5, 4, 2), (130, 1, 64)])
def test_every_rank_runs_the_same_number_of_equal_steps(n, world, batch):
    from dronecast.residual.data import batches

    per_rank = [list(batches(n, batch, seed=3, epoch=1, rank=r, world=world)) for r in range(world)]
    assert len({len(b) for b in per_rank}) == 1  # the same number of steps
    assert len({tuple(len(x) for x in b) for b in per_rank}) == 1  # of the same sizes
    seen = np.concatenate([np.concatenate(b) for b in per_rank if b])
    assert len(seen) == len(set(seen.tolist())) == world * (n // world)  # disjoint, at most world − 1 dropped
    if world == 1:  # one process sees every window, in the epoch's own order
        assert sorted(seen.tolist()) == list(range(n))


def test_rank_device_follows_local_rank():
    from dronecast.residual.train import rank_device

    torchrun = {"WORLD_SIZE": "4", "RANK": "5", "LOCAL_RANK": "1"}
    assert rank_device("cuda", torchrun) == "cuda:1"
    assert rank_device("cuda:3", torchrun) == "cuda:3"  # an explicit device is honoured
    assert rank_device("cpu", torchrun) == "cpu"
    assert rank_device("cuda", {}) == "cuda"


def test_table1_runner_writes_tables_and_caches(root, tmp_path):
    from dronecast.pipeline.table1 import run_table1, scaled

    config = scaled("small", rows=("linear", "mlp"), epochs=1)
    results = run_table1(root, tmp_path / "t1", config, workers=1, progress=False)
    assert set(results) == {"0.4", "0.8"}
    # box-only rows: the plain centre filter is scored, the RPM one (it reads events) is not
    assert set(results["0.8"]) == {"cv_kalman", "ca_kalman", "centre_kalman", "last_four", "linear", "mlp"}
    md, tex = (tmp_path / "t1" / "table1.md").read_text(), (tmp_path / "t1" / "table1.tex").read_text()
    assert "| MLP→Acc | Boxes+FS |" in md and "\\begin{tabular}" in tex and "MLP$\\rightarrow$Acc" in tex
    assert "| Box Centers+RPM (Kalman) | Box centers+RPM | — | 15.35/34.85 |" in md  # quoted, marked as such
    assert "Quoted from their papers" in md
    # the uncertainty companion: every row calibrated on train-eval, with a reliability diagram each
    assert "400 ms NLL_C" in md and "![reliability, mlp](figures/reliability_mlp.png)" in md
    for method in results["0.8"]:
        assert 0.0 < results["0.8"][method]["cover90_center"] <= 1.0
        from PIL import Image
        assert Image.open(tmp_path / "t1" / "figures" / f"reliability_{method}.png").size[0] > 300
    # which epoch each row kept: the one of lowest train-eval J in its metrics log; epoch 0 is CV itself
    for h in ("0.4", "0.8"):
        for row in ("linear", "mlp"):
            log = [json.loads(line) for line in
                   (tmp_path / "t1" / "runs" / "canonical" / f"{row}-{h}" / "metrics.jsonl").read_text().splitlines()]
            kept = results[h][row]["checkpoint"]
            assert kept["epoch"] == min(log, key=lambda r: r["eval_j"])["epoch"] and kept["epochs"] == 1
            cell = f"{kept['epoch']} of 1" + (" (= CV)" if kept["epoch"] == 0 else "")
            assert cell in md
            if kept["epoch"] == 0:
                assert results[h][row]["ade_center_px"] == pytest.approx(results[h]["cv_kalman"]["ade_center_px"],
                                                                         rel=1e-5)
                assert "Tied with CV by construction" in md
    stamp = (tmp_path / "t1" / "runs" / "canonical" / "mlp-0.8" / "best.pt").stat().st_mtime_ns
    assert run_table1(root, tmp_path / "t1", config, workers=1, progress=False) == results
    assert (tmp_path / "t1" / "runs" / "canonical" / "mlp-0.8" / "best.pt").stat().st_mtime_ns == stamp  # cached, not retrained


def test_mirror_batch_flips_the_chosen_windows_only():
    from dronecast.residual.train import mirror_batch

    boxes = torch.tensor([[[0.2, 0.3, 0.05, 0.04]] * 2, [[0.7, 0.6, 0.05, 0.04]] * 2])  # [2 windows, 2 steps, 4]
    image = torch.arange(2 * 3 * 64 * 64, dtype=torch.float32).reshape(2, 3, 64, 64)
    batch = {"history_boxes": boxes, "future_boxes": boxes + 0.01, "image": image,
             "history_t_s": torch.zeros(2, 2), "future_t_s": torch.ones(2, 2)}
    out = mirror_batch(batch, np.array([True, False]))
    np.testing.assert_allclose(out["history_boxes"][0, :, 0], 0.8)  # x → 1 − x
    np.testing.assert_allclose(out["future_boxes"][0, :, 0], 1 - 0.21)
    assert torch.equal(out["history_boxes"][0, :, 1:], boxes[0, :, 1:])  # y, w, h unchanged
    assert torch.equal(out["history_boxes"][1], boxes[1]) and torch.equal(out["image"][1], image[1])
    assert torch.equal(out["image"][0, :, :, 0], image[0, :, :, 63])  # cutout columns reversed
    twice = mirror_batch(out, np.array([True, False]))
    assert all(torch.allclose(twice[k], batch[k]) for k in batch)
    assert torch.equal(batch["history_boxes"], boxes)  # the input batch is left as it was


def test_box_loss_is_smooth_l1_in_the_sensors_pixels():
    from dronecast.datasets.root import Frame
    from dronecast.residual.train import box_loss

    true = torch.zeros(1, 1, 4)
    pred = torch.tensor([[[0.5 / 640, 3 / 512, -2 / 640, 0.0]]])  # 0.5, 3, 2 and 0 px off
    expected = (0.5 * 0.5**2 + (3 - 0.5) + (2 - 0.5) + 0.0) / 4  # squared below 1 px, absolute above
    assert float(box_loss(pred, true, Frame((640, 512), 0.04))) == pytest.approx(expected, rel=1e-6)


def test_a_library_trained_runs_filter_is_the_one_it_corrects(tmp_path):
    """A run trained from the library on windows records no parameter source: the filter scored beside
    it is its own CV set (run.json's ``kalman``), not an error."""
    from dronecast.filters.params import FRED_PAPER_CV, KalmanParams
    from dronecast.residual.run import run_kalman_params

    fields = {k: v for k, v in vars(FRED_PAPER_CV).items() if k != "model"}
    got = run_kalman_params(tmp_path, {"kalman": fields, "source": {}})
    assert list(got) == ["cv"] and got["cv"] == KalmanParams(model="cv", **fields)
    assert run_kalman_params(tmp_path, {"kalman": fields})["cv"] == FRED_PAPER_CV


def test_the_image_encoders_width_is_part_of_the_model_and_defaults_to_resnet18s():
    """ResNet-18's layout at a given first width: stages of w, 2w, 4w, 8w channels (the paper's w = 64);
    a run.json from before the field existed reads as the paper's."""
    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.residual.model import ResidualConfig, ResidualForecaster

    narrow = ResidualConfig(variant="cnn", image="ef", image_channels=8)
    encoder = ResidualForecaster(ResidualConfig(**narrow.as_dict()), FRED_PAPER_CV).image
    assert encoder.stem[0].out_channels == 8 and encoder.project.in_features == 64
    widths = [m.out_channels for m in encoder.blocks.modules() if isinstance(m, torch.nn.Conv2d)]
    assert sorted(set(widths)) == [8, 16, 32, 64]
    old = {k: v for k, v in narrow.as_dict().items() if k != "image_channels"}
    assert ResidualForecaster(ResidualConfig(**old), FRED_PAPER_CV).image.project.in_features == 512
    with pytest.raises(DronecastError, match="positive integers"):
        ResidualConfig(variant="cnn", image="ef", image_channels=0)


def test_train_row_refuses_horizon_steps_that_are_not_its_seconds(sample, tmp_path):
    """The horizon is given once, in seconds: a config naming other steps is an error before any work."""
    from dronecast.pipeline.stages import DataSource, train_row

    with pytest.raises(DronecastError, match="12 horizon steps are not 0.8 s at 30 Hz"):
        train_row(tmp_path / "run", "linear", 0.8, DataSource(sample), "fred-paper", TrainConfig(horizon_steps=12),
                  progress=False)
    assert not (tmp_path / "run").exists()


def test_a_training_horizon_longer_than_the_windows_is_an_error(sample, tmp_path):
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.windows import annotation_windows

    windows = annotation_windows(read_coordinates(sample / "recordings/132/coordinates.txt"), 132)[0].horizon(12)
    data = ForecastData(windows)
    with pytest.raises(DronecastError, match="horizon of 24 steps is longer than the windows' 12 future boxes"):
        train_model(tmp_path / "run", ResidualConfig.from_name("linear"), FRED_PAPER_CV, data, data,
                    TrainConfig(epochs=1, horizon_steps=24), progress=False)
