"""Nothing lost, nothing foreign overwritten: every command holds its lock until its last file is
written, writes each file atomically and a set of files as one unit, replaces no file it did not
write (nor its own inputs) without --force, follows no symbolic link, refuses a recording listed in
both parts, and a Kalman fit from a cold start improves or says why not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dronecast.cli import main
from dronecast.errors import DronecastError
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.outputs import LOCK, LOCK_HOLDER, output_lock, read_json
from helpers import lock_held_elsewhere, make_root, run_cli, train_args, train_run, window_tensors

COLD_STD = 0.01
SMALL = ("--train-cap", "300", "--train-eval-cap", "200")  # windows enough for a run, quickly


def _refused(capsys, *names: str) -> str:
    """The one error line of a refused command, naming each of ``names``."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dronecast: error: ") and "Traceback" not in err[0], err
    for name in names:
        assert name in err[0], err[0]
    return err[0]


def _lock_taken_elsewhere(folder: Path) -> str:
    """What another process gets when it tries to take ``folder``'s lock: "free" or the error."""
    code = ("import sys\nfrom dronecast.errors import DronecastError\nfrom dronecast.outputs import output_lock\n"
            "try:\n    with output_lock(sys.argv[1]):\n        print('free')\n"
            "except DronecastError as exc:\n    print(exc)\n")
    return subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True).stdout.strip()


@pytest.fixture(scope="module")
def root(tmp_path_factory, sample):
    """The real sample as a root with a train-eval recording: 0 and 132 train, copies of them as
    train-eval (1000, drawn by the holdout) and test (1132)."""
    return make_root(tmp_path_factory.mktemp("fred") / "fred", sample, train=[0, 132, 1000], test=[1132],
                     copies={1000: 0, 1132: 132})


@pytest.fixture(scope="module")
def trained_run(root, tmp_path_factory):
    return train_run(root, tmp_path_factory.mktemp("runs") / "run", "linear", *SMALL)


def test_train_holds_its_lock_until_the_uncertainty_and_test_metrics_are_written(root, tmp_path, monkeypatch):
    import dronecast.pipeline.stages as stages

    run = tmp_path / "run"
    seen = {}
    fit, test_run = stages.fit_run_uncertainty, stages.score_run

    def fit_watched(run_dir, *args, **kwargs):
        seen["lock during the fit"] = _lock_taken_elsewhere(run_dir)
        second = run_cli(*train_args(root, run_dir, "linear", *SMALL, "--force"))
        seen["second train --force"] = (second.returncode, second.stderr)
        return fit(run_dir, *args, **kwargs)

    def test_run_watched(run_dir, *args, **kwargs):
        seen["lock during the test metrics"] = _lock_taken_elsewhere(run_dir)
        return test_run(run_dir, *args, **kwargs)

    monkeypatch.setattr(stages, "fit_run_uncertainty", fit_watched)
    monkeypatch.setattr(stages, "score_run", test_run_watched)
    train_run(root, run, "linear", *SMALL)
    assert "is writing here" in seen["lock during the fit"]
    assert "is writing here" in seen["lock during the test metrics"]
    code, err = seen["second train --force"]
    assert code == 2 and "is writing here" in err and len(err.strip().splitlines()) == 1
    assert (run / "test_metrics.json").is_file() and not (run / LOCK_HOLDER).exists()
    assert _lock_taken_elsewhere(run) == "free"
    assert not [p.name for p in run.iterdir() if ".tmp" in p.name]  # every file renamed into place


def test_a_failed_scale_head_write_keeps_the_previous_one(trained_run, root, monkeypatch):
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import SCALE_FILE, UNCERTAINTY_FILE, load_scale_head
    from dronecast.residual.scale import ScaleConfig
    from dronecast.residual.train import fit_run_uncertainty
    from dronecast.windows import SplitConfig

    before = {name: (trained_run / name).read_bytes() for name in (SCALE_FILE, UNCERTAINTY_FILE)}
    config = ResidualConfig.from_name("linear")
    train, held = (load_split(config, part, 12, root, None, SplitConfig()) for part in ("train", "train-eval"))

    def save_half_then_fail(obj, path, *args, **kwargs):
        Path(path).write_bytes(b"PK\x03\x04 half a checkpoint")
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", save_half_then_fail)
    with pytest.raises(DronecastError, match=f"{SCALE_FILE}: could not write it \\(disk full\\)"):
        fit_run_uncertainty(trained_run, train, held, config=ScaleConfig(epochs=1))
    monkeypatch.undo()
    assert {name: (trained_run / name).read_bytes() for name in before} == before
    load_scale_head(trained_run)  # still the complete previous head and its calibration
    assert not [p.name for p in trained_run.iterdir() if ".tmp" in p.name]


def test_baselines_results_are_one_set_a_failed_rename_leaves_the_old_set(root, tmp_path, monkeypatch, capsys):
    import dronecast.outputs as outputs
    from dronecast.deploy.forecast import forecast_boxes
    from dronecast.metrics.uncertainty import load_calibration

    out = tmp_path / "b.json"
    names = ("b.json", "b_curves.json", "b_calibration.json")
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "0.8", "--json", str(out)]) == 0
    old = {n: (tmp_path / n).read_bytes() for n in names}
    assert len(json.loads(old["b_calibration.json"])["cv_kalman"]["temperature"]) == 24

    # the next run (0.4 s only: other curves, a 12-step calibration) fails after its curves are renamed
    replace, renamed = os.replace, []

    def replace_then_fail(src, dst):
        if Path(dst).name in names and ".old" not in Path(src).name:
            renamed.append(Path(dst).name)
            if len(renamed) == 2:
                raise OSError(5, "Input/output error")
        replace(src, dst)

    monkeypatch.setattr(outputs.os, "replace", replace_then_fail)
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "--json", str(out)]) == 2
    monkeypatch.undo()
    assert "previous files are back in place" in _refused(capsys, "b_calibration.json", "could not rename")
    assert renamed == ["b_curves.json", "b_calibration.json"]
    # the old set, every file of it, and readable as one: the stale calibration beside its own curves
    assert {n: (tmp_path / n).read_bytes() for n in names} == old
    for name in names:
        read_json(tmp_path / name)
    assert len(load_calibration(tmp_path / "b_calibration.json", "cv_kalman").temperature) == 24
    forecast_boxes(np.zeros((13, 4)) + [100, 100, 140, 130], np.arange(13) / 30, np.array([0.5]),
                   return_std=True, calibration=tmp_path / "b_calibration.json")
    assert not [p.name for p in tmp_path.iterdir() if ".tmp" in p.name or p.name.endswith(".old")]

    # rerun: the new set complete and readable
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "--json", str(out)]) == 0
    assert len(load_calibration(tmp_path / "b_calibration.json", "cv_kalman").temperature) == 12
    assert set(read_json(out)) == {"0.4"} and set(read_json(tmp_path / "b_curves.json")) == {"0.4"}
    # scoring train-eval writes no calibration: the test part's one of the set it replaces goes with it
    assert main(["baselines", "--data", str(root), "--split", "train-eval", "--json", str(out)]) == 0
    assert not (tmp_path / "b_calibration.json").exists()
    assert set(read_json(out)) == {"0.4", "0.8"}


def test_no_command_overwrites_a_file_it_did_not_write(root, trained_run, tmp_path, capsys):
    foreign = {tmp_path / name: f"my own {name}\n".encode() for name in
               ("notes.json", "params.json", "model.pt", "windows.npz", "e.json")}
    for path, content in foreign.items():
        path.write_bytes(content)
    run_files = {p: p.read_bytes() for p in trained_run.iterdir() if p.is_file()}
    cases = [
        (["baselines", "--data", str(root), "--json", str(tmp_path / "notes.json")], "notes.json"),
        (["fit-kalman", "--data", str(root), "--steps", "1", "--out", str(tmp_path / "params.json")], "params.json"),
        (["export", str(trained_run), "--format", "torchscript", "--out", str(tmp_path / "model.pt")], "model.pt"),
        (["windows", "--data", str(root), "--out", str(tmp_path / "windows.npz")], "windows.npz"),
        (["evaluate", str(trained_run), "--json", str(tmp_path / "e.json")], "e.json"),
        # a run's own files: its inputs to these commands
        (["export", str(trained_run), "--format", "torchscript", "--out", str(trained_run / "best.pt")], "best.pt"),
        (["evaluate", str(trained_run), "--json", str(trained_run / "run.json")], "run.json"),
    ]
    capsys.readouterr()
    for argv, name in cases:
        assert main(argv) == 2, argv
        line = _refused(capsys, name)
        assert "--force" in line and ("was not written by" in line or "is an input of" in line)
    assert {p: p.read_bytes() for p in foreign} == foreign
    assert {p: p.read_bytes() for p in run_files} == run_files
    assert not (trained_run / "best.pt.json").exists() and not (trained_run / "run_curves.json").exists()

    # what a command wrote itself it replaces; --force replaces a foreign file
    model = tmp_path / "exported.pt"
    for _ in range(2):
        assert main(["export", str(trained_run), "--format", "torchscript", "--out", str(model)]) == 0
    assert json.loads((tmp_path / "exported.pt.json").read_text())["format"] == "torchscript"
    assert main(["windows", "--data", str(root), "--out", str(tmp_path / "windows.npz"), "--force"]) == 0
    assert np.load(tmp_path / "windows.npz")["history_boxes"].shape[1:] == (13, 4)
    assert main(["windows", "--data", str(root), "--out", str(tmp_path / "windows.npz")]) == 0


def test_fit_kalman_refuses_to_overwrite_its_start(root, tmp_path, capsys):
    start = tmp_path / "start.json"
    assert main(["fit-kalman", "--data", str(root), "--steps", "1", "--out", str(start)]) == 0
    before = start.read_bytes()
    capsys.readouterr()
    assert main(["fit-kalman", "--data", str(root), "--steps", "1", "--init", str(start), "--out", str(start)]) == 2
    assert "is an input of this 'dronecast fit-kalman'" in _refused(capsys, "start.json")
    assert start.read_bytes() == before


def test_symbolic_links_in_outputs_are_not_followed(root, trained_run, tmp_path, capsys):
    target = tmp_path / "elsewhere.json"
    target.write_text('{"mine": true}\n')
    link = tmp_path / "b.json"
    link.symlink_to(target)
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "--json", str(link)]) == 2
    assert "symbolic link" in _refused(capsys, "b.json")
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "--json", str(link), "--force"]) == 0
    assert not link.is_symlink() and set(read_json(link)) == {"0.4"}  # the link replaced, not followed
    assert target.read_text() == '{"mine": true}\n'

    # a run's metrics.jsonl linked elsewhere: --resume would append through it
    run = train_run(root, tmp_path / "run", "linear", *SMALL)
    elsewhere = tmp_path / "metrics-elsewhere.jsonl"
    elsewhere.write_text('{"epoch": 7}\n')
    (run / "metrics.jsonl").unlink()
    (run / "metrics.jsonl").symlink_to(elsewhere)
    capsys.readouterr()
    assert main(["train", "--model", "linear", "--data", str(root), "--out", str(run), "--epochs", "2",
                 "--horizon", "0.4", *SMALL, "--resume"]) == 2
    assert "symbolic link" in _refused(capsys, "metrics.jsonl")
    assert elsewhere.read_text() == '{"epoch": 7}\n'


def test_an_unwritable_output_is_one_line_naming_it(trained_run, capsys):
    assert main(["export", str(trained_run), "--format", "torchscript", "--out", "/proc/x.pt"]) == 2
    _refused(capsys, "/proc/x.pt", "cannot write")


def test_a_stale_lock_whose_pid_was_reused_is_taken_over(root, tmp_path, capsys):
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / LOCK).write_text("")  # what a killed writer leaves: the lock file and its pid (1 lives: init)
    (folder / LOCK_HOLDER).write_text("1\n")
    assert main(["baselines", "--data", str(root), "--horizons", "0.4", "--json", str(folder / "b.json")]) == 0
    assert set(read_json(folder / "b.json")) == {"0.4"} and not (folder / LOCK_HOLDER).exists()
    assert _lock_taken_elsewhere(folder) == "free"
    with lock_held_elsewhere(folder) as pid:  # a live holder still refuses, naming it
        with pytest.raises(DronecastError, match=f"pid {pid}"):
            with output_lock(folder):
                pass


def test_a_recording_in_both_parts_is_one_line_naming_the_split_file(sample, tmp_path, capsys):
    both = make_root(tmp_path / "fred", sample, train=[0, 132], test=[132])
    assert main(["baselines", "--data", str(both)]) == 2
    line = _refused(capsys, "dataset_splits/canonical/train_split.txt", "test_split.txt", "(132)")
    assert "1 recording(s)" in line


def _validation_j(windows, params, steps=24):
    """J of ``params`` on the fit's held-out tracks, computed here from the windows."""
    from dronecast.filters.fit import track_holdout
    from dronecast.filters.kalman import kalman_forecast
    from dronecast.metrics.accuracy import kalman_objective

    _, val = track_holdout(windows, 0.2, 0)
    w = windows.take(val).horizon(steps)
    hb, ht, ft, fb = window_tensors(w)
    return float(kalman_objective(kalman_forecast(hb, ht, ft, params), fb))


def test_fit_kalman_from_a_cold_start_improves_or_says_why_not(root, tmp_path, capsys):
    from dronecast.filters.params import CENTRE_START, KalmanParams, load_kalman_params
    from dronecast.windows import split_windows

    cold = {"cv": dict.fromkeys(FRED_PAPER_CV.values(), COLD_STD),
            "centre": dict.fromkeys(CENTRE_START.values(), COLD_STD)}
    start = tmp_path / "cold.json"
    start.write_text(json.dumps(cold))
    out = tmp_path / "k.json"
    assert main(["fit-kalman", "--data", str(root), "--model", "cv", "centre", "--init", str(start), "--steps", "3",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    windows = split_windows(root, "train")[0]
    assert sorted(set(windows.recording.tolist())) == [0, 132]  # the real train recordings
    fitted = load_kalman_params(out)
    cold_cv = KalmanParams(model="cv", **cold["cv"])
    assert _validation_j(windows, fitted["cv"]) < _validation_j(windows, cold_cv) - 1.0
    # the centre filter's held-out J only rises from this start (it rose for 16 steps and had not come
    # back after 200): it keeps the start, and says so
    meta = read_json(out)["meta"]
    assert meta["centre"]["best_validation_j"] == meta["centre"]["initial_validation_j"]
    assert fitted["centre"].values() == pytest.approx(cold["centre"], rel=1e-12)
    assert "kept the starting parameters" in meta["centre"]["note"] and "note" not in meta["cv"]
    assert printed.count("kept the starting parameters: the validation J never fell") == 1


def test_patience_counts_after_the_warm_up():
    """Validation J that rises for the first steps (here for 25) before it falls below the start's:
    patience alone (10) would stop at the start."""
    from dronecast.configs import FitConfig
    from dronecast.filters.fit import WARMUP_STEPS, minimize_objective

    def objective(target, x):  # fit: (x - 3)², Adam walks x from 0 towards 3; validation: x²(2 − x)
        return ((x - 3) ** 2).sum() if target == "fit" else (x**2 * (2 - x)).sum()

    config = FitConfig(max_steps=120, learning_rate=0.05, patience=10)
    best, best_val, initial_val, steps, trace = minimize_objective(torch.zeros(1, dtype=torch.float64), objective,
                                                                   "fit", "validation", config, "test", False)
    val = [t["validation_j"] for t in trace]
    falls = next(i for i in range(1, len(val)) if val[i] < val[i - 1])
    assert 10 < falls < WARMUP_STEPS  # it rose for longer than the patience, within the warm-up
    assert initial_val == 0.0 and best_val < 0.0 and float(best) > 2.0
    assert steps > WARMUP_STEPS


KILLED_WRITER = """
import os, sys
from pathlib import Path
import dronecast.outputs as outputs
folder, done = Path(sys.argv[1]), []
real = os.replace
def replace_then_die(src, dst):
    real(src, dst)
    done.append(dst)
    if len(done) == 2:
        os._exit(9)  # killed between the renames: no cleanup runs
outputs.os.replace = replace_then_die
outputs.write_output_files({folder / n: outputs.json_file({"version": "new", "n": n}) for n in ("a.json", "b.json", "c.json")},
                           "baselines")
"""


def test_a_writer_killed_between_its_renames_leaves_the_old_set(tmp_path):
    from dronecast.outputs import json_file, write_output_files

    folder = tmp_path / "out"
    names = ("a.json", "b.json", "c.json")
    write_output_files({folder / n: json_file({"version": "old", "n": n}) for n in names}, "baselines")
    old = {n: (folder / n).read_bytes() for n in names}
    killed = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(folder)], capture_output=True, text=True)
    assert killed.returncode == 9, killed.stderr
    assert json.loads((folder / "a.json").read_text())["version"] == "new"  # half renamed, as the kill left it
    assert json.loads((folder / "c.json").read_text())["version"] == "old"
    assert [read_json(folder / n)["version"] for n in names] == ["old"] * 3  # the first reader puts the old set back
    assert {n: (folder / n).read_bytes() for n in names} == old
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".old")]
    write_output_files({folder / n: json_file({"version": "next", "n": n}) for n in names}, "baselines")
    assert [read_json(folder / n)["version"] for n in names] == ["next"] * 3


KILLED_AFTER_RENAMES = """
import os, sys
from pathlib import Path
import dronecast.outputs as outputs
folder, calls = Path(sys.argv[1]), []
real = outputs.write_sets
def write_then_die(*args):
    real(*args)
    calls.append(1)
    if len(calls) == 2:  # the set recorded as done, the old files kept aside not yet removed
        os._exit(9)
outputs.write_sets = write_then_die
outputs.write_output_files({folder / n: outputs.json_file({"version": "new", "n": n}) for n in ("a.json", "b.json")},
                           "baselines")
"""


def test_a_writer_killed_after_its_renames_leaves_the_new_set(tmp_path):
    from dronecast.outputs import json_file, write_output_files

    folder = tmp_path / "out"
    write_output_files({folder / n: json_file({"version": "old", "n": n}) for n in ("a.json", "b.json")}, "baselines")
    killed = subprocess.run([sys.executable, "-c", KILLED_AFTER_RENAMES, str(folder)], capture_output=True, text=True)
    assert killed.returncode == 9, killed.stderr
    assert [read_json(folder / n)["version"] for n in ("a.json", "b.json")] == ["new", "new"]
    assert len([p for p in folder.iterdir() if p.name.endswith(".old")]) == 2  # kept aside, not yet removed
    write_output_files({folder / n: json_file({"version": "next", "n": n}) for n in ("a.json", "b.json")}, "baselines")
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".old")]  # the next writer clears them
