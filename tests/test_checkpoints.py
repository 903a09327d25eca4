"""No file in a run folder can run code when dronecast reads it, and every malformed one is a
one-line error naming it: checkpoints (best, last, scale) and the run description."""

from __future__ import annotations

import json
import pathlib
import shutil

import pytest
import torch

from dronecast.cli import main
from dronecast.errors import DronecastError
from helpers import tiny_trained_run, train_args, train_run


class _Planted:
    """Pickles to a call that creates a file: what a crafted checkpoint would do with os.system."""

    def __init__(self, target: pathlib.Path):
        self.target = target

    def __reduce__(self):
        return (pathlib.Path.touch, (self.target,))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return tiny_trained_run(tmp_path_factory, "linear", "linear", workers=1, recordings=5, duration_s=10.0, seed=4)


@pytest.fixture()
def run_copy(finished_run, tmp_path):
    root, run = finished_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    return root, copy


def _one_line_error(capsys, code: int, *names: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    for name in names:
        assert name in err, err
    return err


@pytest.mark.parametrize("name", ["best.pt", "scale.pt"])
def test_a_crafted_pickle_never_runs(run_copy, tmp_path, capsys, name):
    from dronecast.residual.run import TrainedRow

    _, run = run_copy
    planted = tmp_path / "planted"
    torch.save({"model": _Planted(planted), "config": {}, "horizon_steps": 12}, run / name)
    with pytest.raises(DronecastError, match="refused"):
        TrainedRow.load(run)
    err = _one_line_error(capsys, main(["evaluate", str(run)]), name, "refused")
    assert "weights_only" not in err  # never tell the user to turn the protection off
    assert not planted.exists()


def test_a_crafted_last_checkpoint_never_runs_on_resume(run_copy, tmp_path, capsys):
    root, run = run_copy
    planted = tmp_path / "planted"
    (run / "finished.json").unlink()  # an unfinished run, as a kill leaves it
    torch.save({"model": {}, "optimizer": _Planted(planted), "epoch": 0, "best": {"loss": 1.0, "epoch": 0}},
               run / "last.pt")
    code = main(train_args(root, run, "linear", "--resume"))
    _one_line_error(capsys, code, "last.pt", "refused")
    assert not planted.exists()


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", "json"], ids=["empty", "text", "foreign-dict"])
def test_unreadable_best_checkpoint(run_copy, capsys, content):
    _, run = run_copy
    if content == "json":
        torch.save({"weights": torch.zeros(3)}, run / "best.pt")  # a real torch file, not ours
    else:
        (run / "best.pt").write_bytes(content)
    _one_line_error(capsys, main(["evaluate", str(run)]), "best.pt")


@pytest.mark.parametrize("state", [
    {"model": {}},  # incomplete: no optimizer, epoch, best
    {"model": {}, "optimizer": {}, "epoch": 0, "best": {"loss": 1.0, "epoch": 0}},  # weights of another model
    {"model": {}, "optimizer": {}, "epoch": 7, "best": {"loss": 1.0, "epoch": 0}},  # an epoch this run never had
    {"model": {}, "optimizer": {}, "epoch": "0", "best": None},
], ids=["incomplete", "foreign-weights", "epoch-out-of-range", "wrong-types"])
def test_foreign_or_incomplete_resume_state(run_copy, capsys, state):
    root, run = run_copy
    (run / "finished.json").unlink()
    torch.save(state, run / "last.pt")
    code = main(train_args(root, run, "linear", "--resume"))
    _one_line_error(capsys, code, "last.pt")


@pytest.mark.parametrize("edit", [
    lambda d: d.pop("model"),
    lambda d: d["model"].update(hidden="wide"),
    lambda d: d["train"].update(horizon_steps=0),
    lambda d: d["kalman"].update(unknown_std=1.0),
    lambda d: d.update(source=[]),
], ids=["no-model", "bad-width", "zero-horizon", "unknown-parameter", "bad-source"])
def test_hand_edited_run_description(run_copy, capsys, edit):
    _, run = run_copy
    desc = json.loads((run / "run.json").read_text())
    edit(desc)
    (run / "run.json").write_text(json.dumps(desc))
    _one_line_error(capsys, main(["evaluate", str(run)]), "run.json")


def test_the_real_checkpoints_still_load(run_copy):
    """The protection refuses nothing dronecast writes: the finished run forecasts."""
    from dronecast.residual.run import TrainedRow

    _, run = run_copy
    row = TrainedRow.load(run)
    hb = torch.rand(3, 13, 4) * 0.1 + 0.4
    ht = (torch.arange(13) - 12).float()[None].expand(3, -1) / 30
    ft = (torch.arange(1, 13)).float()[None].expand(3, -1) / 30
    mean, std = row.forecast(hb, ht, ft)
    assert mean.shape == std.shape == (3, 12, 4) and bool((std > 0).all())


def test_a_run_from_before_runs_recorded_their_frame_still_resumes(run_copy):
    """run.json without "frame" (FRED's 30 Hz and 1280×720, as every run then was) is the same run."""
    root, run = run_copy
    desc = json.loads((run / "run.json").read_text())
    assert desc.pop("frame") == {"sensor_px": [1280, 720], "label_period_s": 0.033333}
    (run / "run.json").write_text(json.dumps(desc))
    train_run(root, run, "linear", "--resume")
