"""Real box-track datasets imported as roots: the files written, the root's sensor and label rate,
and windows and metrics at that rate and size against plain references on the raw files."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dronecast.cli import main
from dronecast.datasets.fred.layout import find_recordings
from dronecast.datasets.imports import import_anti_uav, import_mot
from dronecast.datasets.root import Root
from dronecast.errors import DronecastError
from dronecast.evaluation.protocol import evaluate
from dronecast.filters.extrapolate import last_four_forecast
from dronecast.windows import SplitConfig, WindowConfig, recording_windows, split_windows
from helpers import train_run, window_tensors
from reference import anti_uav_windows, last_four_reference, metrics_reference

ANTI_UAV = Path(__file__).resolve().parents[2] / "shared" / "anti-uav410"


@pytest.fixture(scope="module")
def anti_uav_src(tmp_path_factory):
    """A few real Anti-UAV410 sequences in its annos layout: 4 train, 2 val."""
    if not (ANTI_UAV / "train").is_dir():
        pytest.skip(f"Anti-UAV410 annotations not found at {ANTI_UAV}")
    src = tmp_path_factory.mktemp("annos")
    for part, count in (("train", 4), ("val", 2)):
        (src / part).mkdir()
        for f in sorted((ANTI_UAV / part).glob("*.txt"))[:count]:
            shutil.copy(f, src / part / f.name)
    return src


@pytest.fixture(scope="module")
def anti_uav_root(anti_uav_src, tmp_path_factory):
    out = tmp_path_factory.mktemp("roots") / "anti-uav"
    assert main(["import", "anti-uav", str(anti_uav_src), str(out)]) == 0
    return out


def test_the_imported_root_describes_itself(anti_uav_root, anti_uav_src):
    root = Root.open(anti_uav_root)
    assert root.name == "Anti-UAV410" and root.frame.sensor_px == (640, 512)
    assert root.frame.label_rate_hz == pytest.approx(25.0) and root.frame.horizon_steps(0.8) == 20
    names = root.description["recordings"]
    assert sorted(names.values()) == sorted(f"{p.parent.name}/{p.stem}" for p in anti_uav_src.rglob("*.txt"))
    lists = anti_uav_root / "dataset_splits" / "canonical"
    assert (lists / "train_split.txt").read_text().split() == ["0/", "1/", "2/", "3/"]
    assert (lists / "train_eval_split.txt").read_text().split() == ["4/", "5/"]
    assert (lists / "test_split.txt").read_text() == ""


def test_windows_equal_a_plain_reading_of_the_raw_files(anti_uav_root, anti_uav_src):
    root = Root.open(anti_uav_root)
    windows, _ = split_windows(root, "train-all")
    expected = []
    for rec in range(4):
        name = root.description["recordings"][str(rec)]
        expected += anti_uav_windows(anti_uav_src / f"{name}.txt")
    assert len(windows) == len(expected) > 1000
    assert windows.future_boxes.shape[1] == 20 and windows.frame.sensor_px == (640, 512)
    picks = np.random.default_rng(0).choice(len(expected), 50, replace=False)
    for i in picks:
        hb, ht, fb, ft = expected[i]
        np.testing.assert_allclose(windows.history_boxes[i], hb, atol=1e-12)
        np.testing.assert_allclose(windows.future_boxes[i], fb, atol=1e-12)
        np.testing.assert_allclose(windows.history_t_s[i], ht, atol=1e-9)
        np.testing.assert_allclose(windows.future_t_s[i], ft, atol=1e-9)
    # metrics in px of the 640×512 sensor, 0.8 s = 20 steps at 25 Hz
    sub = windows.take(picks)
    result = evaluate({"last_four": last_four_forecast}, sub, (0.4, 0.8))
    ref = [last_four_reference(expected[i][0], expected[i][1], expected[i][3]) for i in picks]
    want = metrics_reference(ref, [expected[i][2] for i in picks], 640.0, 512.0)
    got = result["0.8"]["last_four"]
    for key in ("ade_center_px", "fde_center_px", "ade_bb_px", "miou"):
        assert got[key] == pytest.approx(want[key], rel=1e-9), key
    assert len(result["0.4"]["last_four"]["curves"]["center_px"]) == 10


def test_the_validation_part_is_train_eval(anti_uav_root):
    config = SplitConfig()
    train = split_windows(anti_uav_root, "train", config)[0]
    held = split_windows(anti_uav_root, "train-eval", config)[0]
    assert set(np.unique(train.recording)) == {0, 1, 2, 3}  # no folder holdout: the val list replaces it
    assert set(np.unique(held.recording)) == {4, 5}


def test_baselines_on_the_imported_root_score_in_its_own_pixels(anti_uav_root, tmp_path):
    import json

    out = tmp_path / "b.json"
    assert main(["baselines", "--data", str(anti_uav_root), "--split", "train-eval", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    held = split_windows(anti_uav_root, "train-eval")[0]
    assert results["0.8"]["last_four"]["windows"] == len(held)
    hb, ht, ft = window_tensors(held, future_boxes=False)
    pred = last_four_forecast(hb, ht, ft).numpy()
    want = metrics_reference(pred, held.future_boxes, 640.0, 512.0)
    assert results["0.8"]["last_four"]["ade_center_px"] == pytest.approx(want["ade_center_px"], rel=1e-9)


def _mot(src: Path, lines: str, name: str = "seq-a") -> Path:
    (src / name / "gt").mkdir(parents=True)
    (src / name / "gt" / "gt.txt").write_text(lines)
    return src


def test_mot_import_writes_each_id_as_a_track_at_its_frame_time(tmp_path):
    lines = "1,7,10,20,30,40,1,1,1\n2,7,12,20,30,40,1,1,1\n1,3,100,200,10,10,1,1,1\n2,3,0,0,5,5,0,1,1\n"
    src = _mot(tmp_path / "mot", lines)
    d = import_mot(src, tmp_path / "root", fps=20, size_px=(320, 240))
    assert d["sensor_px"] == [320, 240] and d["label_rate_hz"] == 20.0
    text = (tmp_path / "root" / "0" / "coordinates.txt").read_text().splitlines()
    assert text == ["0.000000: 100, 200, 110, 210, 3", "0.000000: 10, 20, 40, 60, 7", "0.050000: 12, 20, 42, 60, 7"]
    assert Root.open(tmp_path / "root").frame.max_step_us == 75_000  # 1.5 periods at 20 Hz


@pytest.mark.parametrize("lines, message", [
    ("1,7,10,20,30\n", "expected frame,id,x,y,w,h"),
    ("1,7,10,20,abc,40\n", "expected numbers"),
    ("-1,7,10,20,30,40\n", "frame and id must be non-negative integers"),
    ("1.5,7,10,20,30,40\n", "frame and id must be non-negative integers"),
    ("1,7,10,20,0,40\n", "width and height must be positive"),
    ("1,7,1000,20,30,40\n", "outside the 320x240 sensor"),
])
def test_bad_mot_lines_are_errors_naming_the_file_and_line(tmp_path, lines, message):
    src = _mot(tmp_path / "mot", "1,1,1,1,5,5\n" + lines)
    with pytest.raises(DronecastError, match=message) as exc:
        import_mot(src, tmp_path / "root", fps=20, size_px=(320, 240))
    assert str(exc.value).startswith(f"{src / 'seq-a' / 'gt' / 'gt.txt'}:2: ")
    assert not (tmp_path / "root").exists()  # refused before anything is written


def test_import_refuses_a_foreign_folder_and_bad_arguments(anti_uav_src, tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    assert main(["import", "anti-uav", str(anti_uav_src), str(foreign)]) == 2
    assert (foreign / "notes.txt").read_text() == "keep me" and not (foreign / "0").exists()
    assert main(["import", "mot", str(anti_uav_src), str(tmp_path / "x"), "--fps", "0", "--size", "64", "64"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--fps" in err[1]
    with pytest.raises(DronecastError, match="source folder not found"):
        import_anti_uav(tmp_path / "absent", tmp_path / "y")
    assert main(["import", "anti-uav", str(anti_uav_src), str(tmp_path / "ok")]) == 0  # train and val only
    printed = capsys.readouterr()
    assert "6 sequences (4 train, 2 val)" in printed.out and "no test part" in printed.err
    with pytest.raises(DronecastError, match="not whole label periods"):  # 0.4 s is 9.6 frames at 24 fps
        import_mot(_mot(tmp_path / "m24", "1,1,1,1,5,5\n"), tmp_path / "z", fps=24, size_px=(64, 64))


def test_a_row_trains_and_forecasts_at_the_roots_rate_and_sensor(anti_uav_root, real_root, tmp_path, capsys):
    import json

    from dronecast import Forecaster
    from dronecast.deploy.online import StreamConfig
    from dronecast.pipeline.stages import DataSource
    from dronecast.residual.run import TrainedRow, predict_distribution

    run = train_run(anti_uav_root, tmp_path / "linear", "linear", "--train-cap", "3000")
    assert "test list is empty" in capsys.readouterr().out
    desc = json.loads((run / "run.json").read_text())
    assert desc["frame"] == {"sensor_px": [640, 512], "label_period_s": 0.04} and desc["train"]["horizon_steps"] == 10
    # scored on train-eval in the root's pixels, the same numbers as a plain reading of its forecasts
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(run), "--split", "train-eval", "--json", str(out)]) == 0
    assert "Uncertainty, the methods' own spread, not calibrated:" in capsys.readouterr().out  # train-eval itself
    got = json.loads(out.read_text())["0.4"]
    # beside it, a reliability diagram for every method with a spread: the row's and the box filters'
    drawn = sorted(p.name for p in tmp_path.glob("eval_reliability_*.png"))
    assert drawn == sorted(f"eval_reliability_{m}.png" for m, r in got.items() if "reliability" in r)
    assert "eval_reliability_linear.png" in drawn
    data = DataSource(anti_uav_root).load(TrainedRow.load(run).model.config, "train-eval", 0.4)
    mean, _ = predict_distribution(run, data)
    want = metrics_reference(mean.double().numpy(), data.windows.future_boxes, 640.0, 512.0)
    assert got["linear"]["ade_center_px"] == pytest.approx(want["ade_center_px"], rel=1e-6)
    # the gated row: per window the row's forecast or that of the CV filter the row corrects (run.json's), where
    # the gate (on these windows, in the root's 25 Hz segments) says; both occur
    from dronecast.filters.kalman import kalman_forecast
    from dronecast.metrics.accuracy import window_ade_center_px
    from dronecast.residual.gate import outcome_gate, track_segments

    w, row = data.windows, TrainedRow.load(run)
    hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(getattr(w, n))) for n in
                      ("history_boxes", "history_t_s", "future_t_s", "future_boxes"))
    cv = kalman_forecast(hb, ht, ft, row.kalman).float()
    outside = row.model.outside_training_range(hb.float(), ht.float()).numpy()
    ade = lambda p: window_ade_center_px(p.double(), fb.double(), (640, 512)).numpy()
    gain = np.where(outside, 0.0, ade(mean) - ade(cv))
    use = outcome_gate(gain, track_segments(w.recording, w.track, w.anchor_t_us, w.frame.max_step_us), w.anchor_t_us,
                       w.anchor_t_us + np.rint(w.future_t_s[:, -1] * 1e6).astype(np.int64))
    assert 0 < use.mean() < 1 and got["linear_gated"]["row_used"] == pytest.approx(use.mean())
    gated = np.where(use[:, None, None], mean.double().numpy(), cv.double().numpy())
    want = metrics_reference(gated, w.future_boxes, 640.0, 512.0)
    assert got["linear_gated"]["ade_center_px"] == pytest.approx(want["ade_center_px"], rel=1e-5)
    # online, on the run's own 25 Hz grid and 640×512 sensor
    f = Forecaster.from_run(run, StreamConfig(outcome_gate=False))  # the row itself, not the outcome gate
    hb = data.windows.history_boxes[0]
    for k in range(13):
        cx, cy, w, h = hb[k] * [640, 512, 640, 512]
        f.update("a", k / 25, (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
    p = f.predict("a", [0.2, 0.4])
    np.testing.assert_allclose(p.t_s, 12 / 25 + np.array([0.2, 0.4]))
    row_mean = mean[0, [4, 9]].double().numpy() * [640, 512, 640, 512]
    centre = (p.boxes_xyxy_px[:, :2] + p.boxes_xyxy_px[:, 2:]) / 2
    np.testing.assert_allclose(centre, row_mean[:, :2], atol=1e-2)
    # scored on another root (real FRED, 1280×720 at 30 Hz): rolled out at its label times, in its pixels
    out = tmp_path / "fred.json"
    assert main(["evaluate", str(run), "--data", str(real_root), "--json", str(out)]) == 0
    got = json.loads(out.read_text())["0.4"]
    from dronecast.residual.data import predict
    from dronecast.residual.run import load_model

    fred = DataSource(real_root).load(load_model(run)[0].config, "test", 0.4)
    assert fred.windows.future_boxes.shape[1] == 12 and got["linear"]["windows"] == len(fred.windows)
    want = metrics_reference(predict(load_model(run)[0], fred).double().numpy(), fred.windows.future_boxes)
    assert got["linear"]["ade_center_px"] == pytest.approx(want["ade_center_px"], rel=1e-6)
    assert "cv_kalman" in got and "nll_center" not in got["linear"]  # a point forecast there
    # exported on the run's own 25 Hz grid: the graph equals the row's forecasts there
    assert main(["export", str(run), "--format", "torchscript", "--out", str(tmp_path / "x")]) == 0
    described = json.loads((tmp_path / "x" / "linear-0.4.torchscript.pt.json").read_text())
    assert "0.040000 s" in described["inputs"]["history_boxes"] and "640" in described["normalized"]
    assert (described["sensor_px"], described["label_period_s"], described["history_boxes"],
            described["horizon_steps"]) == ([640, 512], 0.04, 13, 10)  # what examples/run_onnx.py reads
    row = TrainedRow.load(run)
    hb = torch.from_numpy(data.windows.history_boxes[:5]).float()
    ht = torch.from_numpy(data.windows.history_t_s[:5]).float()
    ft = torch.from_numpy(data.windows.future_t_s[:5]).float()
    with torch.no_grad():
        got = torch.jit.load(str(tmp_path / "x" / "linear-0.4.torchscript.pt"))(hb)
    want = row.forecast(hb, ht, ft)
    np.testing.assert_allclose(got[0].numpy() * 640, want[0].numpy() * 640, atol=1e-2)
    np.testing.assert_allclose(got[1].numpy() * 640, want[1].numpy() * 640, atol=1e-2)


def test_short_runs_of_an_imported_dataset_are_skipped_and_counted(tmp_path):
    """A target out of view ends its track: routine in a tracking dataset, an error in FRED's labels."""
    long = "".join(f"{k + 1},1,{10 + k},20,30,40\n" for k in range(40))
    short = "".join(f"{k + 1},2,{100 + k},50,10,10\n" for k in range(5))
    src = _mot(tmp_path / "mot", long + short)
    import_mot(src, tmp_path / "root", fps=30, size_px=(320, 240))
    windows, report = split_windows(tmp_path / "root", "train-all")
    assert len(windows) == 40 - 37 + 1 and set(windows.track.tolist()) == {1}
    assert len(report.short_tracks) == 1
    (tmp_path / "root" / "dronecast_root.json").unlink()  # the same files read as a FRED root
    with pytest.raises(DronecastError, match="too short for any window"):
        split_windows(tmp_path / "root", "train-all")



def test_saved_windows_load_without_pickle_and_tables_name_the_sensor(anti_uav_root, tmp_path, capsys):
    out = tmp_path / "w.npz"
    assert main(["windows", "--data", str(anti_uav_root), "--split", "train-eval", "--out", str(out)]) == 0
    saved = np.load(out)  # allow_pickle=False: plain arrays only
    assert saved["future_boxes"].shape[1:] == (20, 4) and saved["sensor_px"].tolist() == [640, 512]
    assert float(saved["label_period_s"]) == pytest.approx(0.04)
    capsys.readouterr()
    assert main(["baselines", "--data", str(anti_uav_root), "--split", "train-eval"]) == 0
    assert "ADE/FDE in px at 640×512" in capsys.readouterr().out


def test_motion_prior_and_decorrelation_on_the_imported_root_use_its_sensor(anti_uav_root, tmp_path):
    """analyze's train statistics equal those of a per-window np.polyfit of the centres in 640×512 px
    (position features centred on that sensor), and its acceleration fields span 640×512."""
    import json

    from dronecast.diagnostics.motion_prior import predictability

    assert main(["decorrelate", "--data", str(anti_uav_root), "--out", str(tmp_path / "subsets" / "train")]) == 0
    out = tmp_path / "analysis"
    assert main(["analyze", "--data", str(anti_uav_root), "--parts", "train", "--subsets", str(tmp_path / "subsets"),
                 "--out", str(out)]) == 0
    stats = json.loads((out / "motion_prior.json").read_text())["train"]
    windows = split_windows(anti_uav_root, "train")[0]
    t = np.concatenate([windows.history_t_s, windows.future_t_s], 1)
    centres = np.concatenate([windows.history_boxes[..., :2], windows.future_boxes[..., :2]], 1) * [640.0, 512.0]
    coef = np.array([[np.polyfit(t[n], centres[n, :, d], 2) for d in range(2)] for n in range(len(windows))])
    acc, v0, c0 = 2 * coef[..., 0], coef[..., 1], coef[..., 2]
    centred = c0 / [640.0, 512.0] - 0.5
    features = np.column_stack([centred, v0, np.linalg.norm(centred, axis=1), np.linalg.norm(v0, axis=1)])
    want = predictability(features, acc)
    assert stats["windows"] == len(windows)
    assert stats["before"]["mean_r2"] == pytest.approx(want["mean_r2"], rel=1e-6, abs=1e-9)
    assert stats["before"]["mean_abs_rho"] == pytest.approx(want["mean_abs_rho"], rel=1e-6)
    assert "after" in stats and (out / "acceleration_by_position_train_decorrelated.png").is_file()
    # compare's speeds are in the same pixels (all recordings: the root is below its window cap)
    assert main(["compare", f"a={anti_uav_root}", f"b={anti_uav_root}", "--out", str(tmp_path / "compare")]) == 0
    root = Root.open(anti_uav_root)
    every = recording_windows(find_recordings(anti_uav_root), WindowConfig.for_frame(root.frame), frame=root.frame)[0]
    t = np.concatenate([every.history_t_s, every.future_t_s], 1)
    centres = np.concatenate([every.history_boxes[..., :2], every.future_boxes[..., :2]], 1) * [640.0, 512.0]
    speed = [np.hypot(*[np.polyfit(t[n], centres[n, :, d], 2)[1] for d in range(2)]) for n in range(len(every))]
    compared = json.loads((tmp_path / "compare" / "compare.json").read_text())["a"]
    assert compared["windows"] == len(every)
    assert compared["speed_px_s"]["median"] == pytest.approx(np.median(speed), rel=1e-6)


def test_show_and_replay_run_at_the_roots_rate_and_sensor(anti_uav_root, tmp_path, capsys):
    """On a 25 Hz, 640×512 root: one video frame per label time, at 25 fps and 640 px wide (the sensor's
    whole 640×512; FRED's 1280×720 is halved), and forecasts that reach 0.8 s in 20 label steps of 0.04 s."""
    from PIL import Image

    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.deploy.online import Forecaster
    from dronecast.deploy.show import stream_recording

    folder = find_recordings(anti_uav_root)[0]
    t_us = read_coordinates(folder / "coordinates.txt").t_us
    shown = np.unique(t_us[(t_us >= 1_000_000) & (t_us < 3_000_000)])
    assert len(shown) > 10
    out = tmp_path / "v.gif"
    assert main(["show", "--data", str(anti_uav_root), "--recording", "0", "--start", "1", "--seconds", "2",
                 "--out", str(out)]) == 0
    assert f"{out}: {len(shown)} frames at 25 fps" in capsys.readouterr().out
    with Image.open(out) as video:
        assert video.size == (640, 512) and video.n_frames == len(shown) and video.info["duration"] == 40
    moments = list(stream_recording(folder, {"cv": Forecaster("cv", frame_size_px=(640, 512))}, 1.0, 1.5,
                                    frame=Root.open(anti_uav_root).frame))
    last = moments[-1]
    (p,) = last.forecasts["cv"].values()
    np.testing.assert_allclose(p.t_s - last.t_us / 1e6, np.arange(1, 21) * 0.04, atol=1e-9)
    assert main(["show", "--data", str(anti_uav_root), "--recording", "0", "--start", "1", "--seconds", "4",
                 "--replay", "--speed", "0"]) == 0
    final = capsys.readouterr().out.strip().splitlines()[-1]
    assert final.startswith("final: CV Kalman:") and "–" not in final  # both 0.4 and 0.8 s scored


def test_show_streams_a_run_trained_at_another_rate(anti_uav_root, sample, tmp_path, capsys):
    """A FRED run (30 Hz, 0.4 s) replayed on the 25 Hz Anti-UAV410 root: it forecasts as far as its horizon
    reaches (0.4 s: 10 of the root's steps), each step scored at the root's label of its time; a CNN row is
    refused another sensor."""
    from dronecast.deploy.online import Forecaster
    from dronecast.deploy.show import forecast_steps
    from helpers import make_root

    fred = make_root(tmp_path / "fred", sample, train=[0, 7], test=[132], copies={7: 132})  # 7: a copy of 132
    run = train_run(fred, tmp_path / "fred-linear", "linear", "--train-cap", "2000")
    capsys.readouterr()
    f = Forecaster.from_run(run, frame_size_px=(640, 512))
    assert forecast_steps(f, Root.open(anti_uav_root).frame) == 10 and forecast_steps(f) == 12
    assert main(["show", "--data", str(anti_uav_root), "--recording", "0", "--start", "1", "--seconds", "4",
                 "--replay", "--speed", "0", "--run", str(run)]) == 0
    final = capsys.readouterr().out.strip().splitlines()[-1]
    row = final.split("; ")[1]
    assert row.startswith("linear 0.4 s") and " / – over 0.4 / 0.8 s" in row  # scored over 0.4 s, not 0.8
    assert float(row.split("ADE_C ")[1].split(" px")[0]) > 0
    with pytest.raises(DronecastError, match="its own 1280x720 sensor"):
        Forecaster.from_row(_image_row(), frame_size_px=(640, 512))


def _image_row():
    """An untrained cnn-cstr row on FRED's sensor (its weights do not matter to the refusal)."""
    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.metrics.uncertainty import Calibration
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import TrainedRow, build_forecaster
    from dronecast.residual.scale import ScaleHead

    model = build_forecaster(ResidualConfig(variant="cnn", image="cstr", image_channels=8), FRED_PAPER_CV, 12)
    return TrainedRow(model.eval(), ScaleHead(12).eval(), Calibration(np.ones((12, 4)), np.full((12, 4), np.nan), 1),
                      FRED_PAPER_CV, 12)


def test_show_draws_full_histories_at_10_hz_on_a_sensor_wider_than_freds(tmp_path, capsys):
    """A 10 Hz, 1920×1080 MOT root (steps of 0.1 s, twice FRED's gap; boxes right of FRED's 1280 px): the
    video has one frame per label time, 640 px wide (a third of the sensor), each drawn history has 13 boxes (the
    root's gap rule, not FRED's), and replay scores both horizons."""
    from PIL import Image

    from dronecast.deploy.show import RecordingLabels

    lines = "".join(f"{k},1,{1400 + 3 * k},{500 + k},40,30,1,1,1\n" for k in range(1, 81))  # 8 s
    import_mot(_mot(tmp_path / "mot", lines), tmp_path / "root", fps=10, size_px=(1920, 1080))
    root = Root.open(tmp_path / "root")
    folder = find_recordings(root.path)[0]
    past, future = RecordingLabels.read(folder, root.frame).around(1, 3_000_000, 13, 8)
    assert len(past) == 13 and len(future) == 8
    assert past[-1].tolist() == [1400 + 3 * 31, 500 + 31, 1440 + 3 * 31, 530 + 31]  # frame 31: t = 3.0 s
    out = tmp_path / "v.gif"
    assert main(["show", "--data", str(root.path), "--recording", "0", "--start", "2", "--seconds", "2",
                 "--out", str(out)]) == 0
    with Image.open(out) as video:
        assert video.size == (640, 360) and video.n_frames == 20 and video.info["duration"] == 100
    capsys.readouterr()
    assert main(["show", "--data", str(root.path), "--recording", "0", "--start", "2", "--seconds", "5",
                 "--replay", "--speed", "0"]) == 0
    final = capsys.readouterr().out.strip().splitlines()[-1]
    assert final.startswith("final: CV Kalman:") and "–" not in final


def test_a_fits_horizon_in_seconds_becomes_the_roots_steps(anti_uav_root):
    """A FitConfig without a horizon (as ``reproduce`` fits its filters) fits J over the windows' own
    future, 0.8 s: 20 label steps at 25 Hz; 0.4 s is 10 of them, and 1 s is more than the windows hold."""
    from dronecast.configs import FitConfig
    from dronecast.filters.fit import fit_kalman_noise, objective_steps
    from dronecast.filters.params import FRED_PAPER_CV

    windows = split_windows(anti_uav_root, "train", SplitConfig(train_cap=400))[0]
    assert windows.future_steps == 20
    result = fit_kalman_noise(windows, FRED_PAPER_CV, FitConfig(max_steps=2), progress=False)
    assert np.isfinite(result.best_validation_j) and result.fit_windows + result.validation_windows == 400
    assert objective_steps(windows, FitConfig()) == 20 and objective_steps(windows, FitConfig(horizon_s=0.4)) == 10
    short = fit_kalman_noise(windows, FRED_PAPER_CV, FitConfig(horizon_s=0.4, max_steps=2), progress=False)
    assert np.isfinite(short.best_validation_j) and short.best_validation_j != result.best_validation_j
    with pytest.raises(DronecastError, match="horizon of 25 steps"):
        fit_kalman_noise(windows, FRED_PAPER_CV, FitConfig(horizon_s=1.0, max_steps=2), progress=False)


def _seqinfo(folder: Path, fps: float, width: int, height: int) -> None:
    (folder / "seqinfo.ini").write_text(f"[Sequence]\nname={folder.name}\nimDir=img1\nframeRate={fps:g}\n"
                                        f"seqLength=100\nimWidth={width}\nimHeight={height}\nimExt=.jpg\n")


def test_mot_rate_and_sensor_come_from_seqinfo_and_are_checked_against_it(tmp_path, capsys):
    """MOTChallenge's seqinfo.ini gives --fps and --size where they are left out; a sequence whose file
    differs from the others, or from what is given, is an error naming that file."""
    src = _mot(tmp_path / "mot", "1,1,10,20,30,40,1\n2,1,12,20,30,40,1\n")
    _mot(src, "1,2,50,60,10,10,1\n", name="seq-b")
    _seqinfo(src / "seq-a", 25, 640, 512)
    with pytest.raises(DronecastError, match="give --fps F and --size W H: sequence seq-b has no seqinfo.ini"):
        import_mot(src, tmp_path / "r0")
    _seqinfo(src / "seq-b", 25, 640, 512)
    assert main(["import", "mot", str(src), str(tmp_path / "r1")]) == 0
    assert "2 sequences (2 train), 640×512 px at 25 Hz" in capsys.readouterr().out
    frame = Root.open(tmp_path / "r1").frame
    assert frame.sensor_px == (640, 512) and frame.label_period_s == pytest.approx(0.04)
    lines = (tmp_path / "r1" / "0" / "coordinates.txt").read_text().splitlines()
    assert lines == ["0.000000: 10, 20, 40, 60, 1", "0.040000: 12, 20, 42, 60, 1"]
    with pytest.raises(DronecastError, match="frameRate 25 against --fps 30") as err:
        import_mot(src, tmp_path / "r2", fps=30)
    assert str(err.value).startswith(str(src / "seq-a" / "seqinfo.ini"))
    _seqinfo(src / "seq-b", 25, 1920, 1080)
    with pytest.raises(DronecastError, match="imWidth, imHeight 1920 1080 against 640 512 in") as err:
        import_mot(src, tmp_path / "r3", fps=25)
    assert str(err.value).startswith(str(src / "seq-b" / "seqinfo.ini"))
    (src / "seq-b" / "seqinfo.ini").write_text("[Sequence]\nframeRate=25\n")
    assert main(["import", "mot", str(src), str(tmp_path / "r4"), "--size", "640", "512"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seq-b/seqinfo.ini" in err[0] and "imWidth" in err[0]


def test_hold_out_moves_a_seeded_share_of_train_to_the_empty_test_list(anti_uav_src, tmp_path, capsys):
    """--hold-out 0.25 of the 4 train sequences: one of them, the same on every import, is the test part;
    train keeps the other three, val stays train-eval, and the description names the one held out."""
    import json

    lists = {}
    for name in ("a", "b"):
        assert main(["import", "anti-uav", str(anti_uav_src), str(tmp_path / name), "--hold-out", "0.25"]) == 0
        folder = tmp_path / name / "dataset_splits" / "canonical"
        lists[name] = {f: (folder / f"{f}_split.txt").read_text().split() for f in ("train", "test", "train_eval")}
    assert lists["a"] == lists["b"]
    train, test, val = (lists["a"][k] for k in ("train", "test", "train_eval"))
    # the draw docs/real.md's held-out part was made with: NumPy's seed-0 choice over the train ids in order
    assert test == [f"{np.random.default_rng(0).choice([0, 1, 2, 3], size=1, replace=False)[0]}/"]
    assert len(train) == 3 and len(test) == 1 and len(val) == 2 and sorted(train + test) == ["0/", "1/", "2/", "3/"]
    described = json.loads((tmp_path / "a" / "dronecast_root.json").read_text())
    assert described["held_out"]["recordings"] == [int(test[0].rstrip("/"))]
    assert described["recordings"][test[0].rstrip("/")].startswith("train/")
    assert "6 sequences (3 train, 2 val, 1 test; the test part is 1 train sequence held out)" in \
        capsys.readouterr().out
    assert len(split_windows(tmp_path / "a", "test")[0]) > 0
    with pytest.raises(DronecastError, match="holds out none"):
        import_anti_uav(anti_uav_src, tmp_path / "c", hold_out=0.1)
    with pytest.raises(DronecastError, match="holds out all of them"):
        import_anti_uav(anti_uav_src, tmp_path / "c", hold_out=0.9)
    assert main(["import", "anti-uav", str(anti_uav_src), str(tmp_path / "c"), "--hold-out", "1"]) == 2
    assert "--hold-out must be a share ≥ 0 and ≤ 0.99" in capsys.readouterr().err
    withtest = tmp_path / "withtest"
    shutil.copytree(anti_uav_src, withtest)
    (withtest / "val").rename(withtest / "test")
    with pytest.raises(DronecastError, match="without a test part; this one has 2 test sequences"):
        import_anti_uav(withtest, tmp_path / "d", hold_out=0.2)


def test_mot_layouts_and_missing_settings_are_one_line_each(tmp_path, capsys):
    """A sequence beside the part folders is an error naming it, not left out; a source without seqinfo.ini
    asks for --fps and --size at once; a seqinfo.ini rate that no window fits is named; one sequence is
    'sequence'."""
    _mot(tmp_path / "mixed" / "train", "1,1,10,20,30,40\n")
    _mot(tmp_path / "mixed", "1,1,10,20,30,40\n", name="stray")
    with pytest.raises(DronecastError, match="sequence folder.s. stray beside the part folders train/"):
        import_mot(tmp_path / "mixed", tmp_path / "r0", fps=25, size_px=(64, 64))
    bare = _mot(tmp_path / "bare", "1,1,10,20,30,40\n")
    with pytest.raises(DronecastError, match="give --fps F and --size W H: sequence seq-a has no seqinfo.ini"):
        import_mot(bare, tmp_path / "r1")
    _seqinfo(bare / "seq-a", 24, 640, 512)
    with pytest.raises(DronecastError, match="at 24 fps .*seq-a/seqinfo.ini. the horizons"):
        import_mot(bare, tmp_path / "r2")
    _seqinfo(bare / "seq-a", 25, 640, 512)
    assert main(["import", "mot", str(bare), str(tmp_path / "r3")]) == 0
    assert "1 sequence (1 train), 640×512 px at 25 Hz" in capsys.readouterr().out


def _as_release(txt: Path, folder: Path, quirks: bool = False) -> None:
    """The Anti-UAV release's layout of one annos file: <sequence>/IR_label.json with exist and gt_rect
    ([] where the drone is not visible); ``quirks``: also the release's exist = 1 with [] and with a
    zero-size box on two invisible frames."""
    import json

    rects = [[float(v) for v in line.split(",")] for line in txt.read_text().split()]
    exist = [int(r[2] > 0 and r[3] > 0) for r in rects]
    gt_rect = [r if e else [] for r, e in zip(rects, exist, strict=True)]
    if quirks:
        hidden = [k for k, e in enumerate(exist) if not e][:2]
        assert len(hidden) == 2
        exist[hidden[0]], exist[hidden[1]] = 1, 1
        gt_rect[hidden[1]] = [5.0, 5.0, 0.0, 0.0]
    (folder / txt.stem).mkdir(parents=True)
    (folder / txt.stem / "IR_label.json").write_text(json.dumps({"exist": exist, "gt_rect": gt_rect}))


def test_the_release_layout_imports_as_the_annos_layout_does(anti_uav_src, tmp_path):
    """<part>/<sequence>/IR_label.json (the release) and <part>/<sequence>.txt (annos) of the same real
    sequences give byte-identical roots; the release's exist = 1 frames without a box are left out."""
    release = tmp_path / "release"
    files = [(part, txt) for part in ("train", "val") for txt in sorted((anti_uav_src / part).glob("*.txt"))]
    hidden = [sum(line.split(",")[2] == "0" for line in txt.read_text().split()) for _, txt in files]
    quirky = next(k for k, n in enumerate(hidden) if n >= 2)  # the first sequence with two invisible frames
    for k, (part, txt) in enumerate(files):
        _as_release(txt, release / part, quirks=k == quirky)
    import_anti_uav(anti_uav_src, tmp_path / "from-txt")
    import_anti_uav(release, tmp_path / "from-json")
    for rec in range(6):
        a = (tmp_path / "from-txt" / str(rec) / "coordinates.txt").read_bytes()
        assert a == (tmp_path / "from-json" / str(rec) / "coordinates.txt").read_bytes()
    for name in ("train_split.txt", "train_eval_split.txt"):
        assert (tmp_path / "from-txt" / "dataset_splits" / "canonical" / name).read_text() == \
            (tmp_path / "from-json" / "dataset_splits" / "canonical" / name).read_text()


@pytest.mark.parametrize("text, message", [
    ("{not json", "not JSON"),
    ('{"exist": [1]}', "with a gt_rect list"),
    ('{"exist": [1, 1], "gt_rect": [[1, 2, 3, 4]]}', "exist must be a list as long as gt_rect"),
    ('{"exist": [1, 1], "gt_rect": [[1, 2, 3, 4], [1, 2, 3]]}', "gt_rect of frame 2 must be"),
    ('{"exist": [1], "gt_rect": [[1, 2, -3, 4]]}', "negative box size in gt_rect of frame 1"),
    ('{"exist": [1, "0"], "gt_rect": [[1, 2, 3, 4], []]}', "exist of frame 2 must be 0 or 1"),
])
def test_bad_release_labels_are_errors_naming_the_file(tmp_path, text, message):
    (tmp_path / "src" / "test" / "seq").mkdir(parents=True)
    (tmp_path / "src" / "test" / "seq" / "IR_label.json").write_text(text)
    with pytest.raises(DronecastError, match=message) as exc:
        import_anti_uav(tmp_path / "src", tmp_path / "root")
    assert str(exc.value).startswith(f"{tmp_path / 'src' / 'test' / 'seq' / 'IR_label.json'}: ")


def test_a_sequence_in_both_layouts_is_refused(anti_uav_src, tmp_path):
    src = tmp_path / "both"
    shutil.copytree(anti_uav_src, src)
    _as_release(sorted((src / "train").glob("*.txt"))[0], src / "train")
    with pytest.raises(DronecastError, match="is there twice"):
        import_anti_uav(src, tmp_path / "root")


def test_release_labels_as_booleans_and_integers_read_as_numbers(tmp_path):
    """exist as true/false and integer corners give what 1/0 and floats give (hand-written: frames 1 and 3
    visible, frame 2 not)."""
    for name, text in (("ints", '{"exist": [true, false, true], "gt_rect": [[10, 20, 30, 40], [], [12, 20, 30, 40]]}'),
                       ("floats", '{"exist": [1, 0, 1], "gt_rect": [[10.0, 20.0, 30.0, 40.0], [], [12.0, 20.0, '
                                  '30.0, 40.0]]}')):
        (tmp_path / name / "test" / "seq").mkdir(parents=True)
        (tmp_path / name / "test" / "seq" / "IR_label.json").write_text(text)
        import_anti_uav(tmp_path / name, tmp_path / f"root-{name}")
    lines = (tmp_path / "root-ints" / "0" / "coordinates.txt").read_text()
    assert lines == "0.000000: 10, 20, 40, 60, 0\n0.080000: 12, 20, 42, 60, 0\n"
    assert lines == (tmp_path / "root-floats" / "0" / "coordinates.txt").read_text()


def test_mot_lines_from_other_exporters_read_alike(tmp_path):
    """Whitespace instead of commas, a trailing comma, and frames counted from 0 give the root that
    MOT's own form (commas, frames from 1) gives: the same boxes at the same times (hand-written)."""
    forms = {"mot": "1,1,10,20,30,40,1\n2,1,12,20,30,40,1\n",
             "spaces": "1 1 10 20 30 40 1\n2 1 12 20 30 40 1\n",
             "trailing": "1,1,10,20,30,40,1,\n2,1,12,20,30,40,1,\n",
             "from-zero": "0,1,10,20,30,40,1\n1,1,12,20,30,40,1\n"}
    for name, lines in forms.items():
        import_mot(_mot(tmp_path / name, lines), tmp_path / f"root-{name}", fps=25, size_px=(64, 64))
        text = (tmp_path / f"root-{name}" / "0" / "coordinates.txt").read_text()
        assert text == "0.000000: 10, 20, 40, 60, 1\n0.040000: 12, 20, 42, 60, 1\n", name
