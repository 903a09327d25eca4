"""Bad arguments and environments that used to end in a traceback: each is now one line on stderr
naming the option or file and what was expected, exit status 2, and nothing written."""

from __future__ import annotations

import argparse
import errno
import os
import re
import resource
import shutil
import signal

import numpy as np
import pytest

from dronecast.cli import build_parser, main
from dronecast.errors import DronecastError
from helpers import tiny_trained_run


def _one_line_error(capsys, argv: list[str]) -> str:
    """The single stderr line of a command that must fail with status 2."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    progress = [line for line in lines[:-1] if re.search(r"\| \d+/\d+ \[.*/s\]$", line)]  # tqdm, \r-separated
    assert len(lines) == 1 + len(progress), err
    assert lines[-1].startswith("dronecast: error: ")
    return lines[-1]


# (command line with ROOT / OUT placeholders, the exact message after "dronecast: error: ")
OUT_OF_RANGE = [
    (["synth", "OUT", "--recordings", "0"], "--recordings must be a whole number ≥ 1, got 0"),
    (["synth", "OUT", "--recordings", "-3"], "--recordings must be a whole number ≥ 1, got -3"),
    (["synth", "OUT", "--seconds", "0.5"], "--seconds must be a number of seconds ≥ 1.24 and ≤ 3600, got 0.5"),
    (["synth", "OUT", "--seconds", "inf"], "--seconds must be a number of seconds ≥ 1.24 and ≤ 3600, got inf"),
    (["synth", "OUT", "--noise-rate", "-1"], "--noise-rate must be a finite rate ≥ 0, got -1.0"),
    (["synth", "OUT", "--seed", "-1"], "--seed must be a whole number ≥ 0 and ≤ 4294967295, got -1"),
    (["demo", "--out", "OUT", "--recordings", "2"], "--recordings must be a whole number ≥ 3, got 2"),
    (["demo", "--out", "OUT", "--workers", "0"], "--workers must be a whole number ≥ 1, got 0"),
    (["train", "--data", "ROOT", "--model", "linear", "--out", "OUT", "--train-cap", "-5"],
     "--train-cap must be a whole number ≥ 1, got -5"),
    (["train", "--data", "ROOT", "--model", "linear", "--out", "OUT", "--train-cap", "0"],
     "--train-cap must be a whole number ≥ 1, got 0"),
    (["train", "--data", "ROOT", "--model", "linear", "--out", "OUT", "--train-eval-cap", "0"],
     "--train-eval-cap must be a whole number ≥ 1, got 0"),
    (["train", "--data", "ROOT", "--model", "linear", "--out", "OUT", "--epochs", "0"],
     "--epochs must be a whole number ≥ 1, got 0"),
    (["train", "--data", "ROOT", "--model", "linear", "--out", "OUT", "--horizon", "nan"],
     "--horizon must be a finite number of seconds > 0, got nan"),
    (["windows", "--data", "ROOT", "--train-cap", "-1"], "--train-cap must be a whole number ≥ 1, got -1"),
    (["baselines", "--data", "ROOT", "--horizons", "0.4", "inf"],
     "--horizons must be a finite number of seconds > 0, got inf"),
    (["fit-kalman", "--data", "ROOT", "--steps", "0", "--out", "OUT"], "--steps must be a whole number ≥ 1, got 0"),
    (["fit-kalman", "--data", "ROOT", "--lr", "-0.1", "--out", "OUT"], "--lr must be a finite number > 0, got -0.1"),
    (["prepare", "--data", "ROOT", "--out", "OUT", "--workers", "0"], "--workers must be a whole number ≥ 1, got 0"),
    (["prepare", "--data", "ROOT", "--out", "OUT", "--window-s", "61"],
     "--window-s must be a finite number of seconds > 0 and ≤ 60, got 61.0"),
    (["show", "--data", "ROOT", "--recording", "0", "--seconds", "inf", "--replay"],
     "--seconds must be a finite number of seconds > 0, got inf"),
    (["show", "--data", "ROOT", "--recording", "0", "--seconds", "nan", "--out", "OUT"],
     "--seconds must be a finite number of seconds > 0, got nan"),
    (["show", "--data", "ROOT", "--recording", "0", "--seconds", "-1", "--replay"],
     "--seconds must be a finite number of seconds > 0, got -1.0"),
    (["show", "--data", "ROOT", "--recording", "0", "--start", "nan", "--replay"],
     "--start must be a finite number of seconds ≥ 0, got nan"),
    (["show", "--data", "ROOT", "--recording", "0", "--speed", "-2", "--replay"],
     "--speed must be a finite number ≥ 0, got -2.0"),
    (["table1", "--data", "ROOT", "--out", "OUT", "--epochs", "0"], "--epochs must be a whole number ≥ 1, got 0"),
    (["decorrelate", "--data", "ROOT", "--out", "OUT", "--keep", "0"], "--keep must be a fraction > 0 and ≤ 1, got 0.0"),
    (["decorrelate", "--data", "ROOT", "--out", "OUT", "--candidates", "0"],
     "--candidates must be a whole number ≥ 1, got 0"),
    (["compare", "ROOT", "ROOT", "--out", "OUT", "--cap", "0"], "--cap must be a whole number ≥ 1, got 0"),
]


@pytest.mark.parametrize(("argv", "message"), OUT_OF_RANGE, ids=[" ".join(a[:1] + a[-2:]) for a, _ in OUT_OF_RANGE])
def test_out_of_range_numbers_are_one_line(real_root, tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    line = _one_line_error(capsys, [real_root if a == "ROOT" else out if a == "OUT" else a for a in argv])
    assert line == f"dronecast: error: {message}"
    assert not out.exists()  # refused before the command claims its output


def test_every_numeric_option_has_a_range():
    """A new int or float option without a range would let its bad values through to a traceback."""
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    unranged = []
    for name, sub in commands.items():
        ranged = sub.get_default("number_ranges") or {}
        for action in sub._actions:
            if action.type in (int, float) and action.dest not in ranged and action.dest != "recording":
                unranged.append(f"{name} {action.option_strings[0]}")  # --recording: any id, checked by name
    assert unranged == []


def test_synth_limits_in_the_cli_are_the_library_ones():
    """The synth command's --seconds range is the one SynthConfig accepts, and its lower end holds a window."""
    from dronecast.cli import build_parser
    from dronecast.constants import LABEL_PERIOD_S
    from dronecast.synth.write import SynthConfig
    from dronecast.windows import WindowConfig

    allowed = build_parser()._subparsers._group_actions[0].choices["synth"].get_default("number_ranges")["seconds"][1]
    low, high = allowed.low, allowed.high
    assert int(low / LABEL_PERIOD_S) >= WindowConfig().length  # one window's labels
    SynthConfig(duration_s=low), SynthConfig(duration_s=high)  # both ends accepted by the library
    for outside in (low - 1e-3, high + 1e-3):
        assert not allowed.holds(outside)
        with pytest.raises(DronecastError):
            SynthConfig(duration_s=outside)
    for bad in ({"recordings": 0}, {"duration_s": 1.0}, {"duration_s": float("nan")}, {"seed": -1}):
        with pytest.raises(DronecastError):
            SynthConfig(**bad)


def test_the_cli_defaults_are_the_library_ones():
    """Options whose default a config or library function also has show that one."""
    import inspect

    from dronecast.cli import build_parser
    from dronecast.inputs.prepare import PrepareConfig
    from dronecast.pipeline.stages import compare
    from dronecast.synth.write import SynthConfig

    commands = build_parser()._subparsers._group_actions[0].choices
    defaults = {name: {a.dest: a.default for a in sub._actions} for name, sub in commands.items()}
    assert defaults["synth"]["recordings"] == SynthConfig().recordings
    assert defaults["synth"]["seconds"] == SynthConfig().duration_s
    assert tuple(defaults["prepare"]["inputs"]) == PrepareConfig().inputs
    assert defaults["compare"]["cap"] == inspect.signature(compare).parameters["cap"].default


def test_shortest_synthetic_recordings_are_written(tmp_path):
    """At the lower limit every seed writes (a second drone's entry time was drawn from an empty range)."""
    from dronecast.constants import SYNTH_MIN_SECONDS

    for seed in range(1, 4):
        out = tmp_path / str(seed)
        assert main(["synth", str(out), "--recordings", "3", "--seconds", str(SYNTH_MIN_SECONDS), "--seed", str(seed),
                     "--annotations-only"]) == 0
        assert len(list(out.glob("*/coordinates.txt"))) == 3


DEVICE_COMMANDS = [
    ["train", "--data", "ROOT", "--model", "linear", "--out", "OUT"],
    ["show", "--data", "ROOT", "--recording", "0", "--replay"],
    ["table1", "--data", "ROOT", "--out", "OUT"],
    ["reproduce", "--data", "ROOT", "--out", "OUT"],
]


@pytest.mark.parametrize("argv", DEVICE_COMMANDS, ids=[a[0] for a in DEVICE_COMMANDS])
def test_cuda_without_cuda_is_one_line(real_root, tmp_path, capsys, monkeypatch, argv):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "out"
    args = [real_root if a == "ROOT" else out if a == "OUT" else a for a in argv]
    line = _one_line_error(capsys, [*args, "--device", "cuda"])
    assert line.startswith("dronecast: error: --device cuda: CUDA is not available to torch ")
    assert line.endswith("; use --device cpu")
    assert not out.exists()


def test_other_bad_devices_are_one_line(real_root, tmp_path, capsys, monkeypatch):
    import torch

    train = ["train", "--data", real_root, "--model", "linear", "--out", tmp_path / "out"]
    assert _one_line_error(capsys, [*train, "--device", "banana"]) == (
        "dronecast: error: --device must be cpu, cuda, cuda:N or mps, got 'banana'")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert _one_line_error(capsys, [*train, "--device", "cuda:3"]) == (
        "dronecast: error: --device cuda:3: this machine has 1 CUDA device(s), numbered from 0")


def test_folders_with_non_ascii_digit_names(real_root, tmp_path, capsys):
    """'²'.isdigit() is True but int('²') fails; int('١٣٢') is 132, which aliased recording 132.
    Neither is a recording folder; in a split list, either is a one-line error naming the line."""
    from dronecast.datasets.fred.layout import find_recordings

    before = find_recordings(real_root)
    (real_root / "²").mkdir()
    (real_root / "١٣٢").mkdir()  # Arabic-Indic digits
    assert find_recordings(real_root) == before == {0: real_root / "0", 132: real_root / "132"}
    assert main(["windows", "--data", str(real_root), "--split", "test"]) == 0
    assert "994 windows from 1 recordings" in capsys.readouterr().out
    split_list = real_root / "dataset_splits" / "canonical" / "train_split.txt"
    split_list.write_text("0/\n²/\n")
    assert _one_line_error(capsys, ["windows", "--data", real_root]) == (
        f"dronecast: error: {split_list}:2: expected a recording id like '12/', got '²/'")
    assert _one_line_error(capsys, ["prepare", "--data", real_root, "--out", tmp_path / "p", "--shard", "1/٣"]) == (
        "dronecast: error: --shard must be K/N with 1 <= K <= N (e.g. 2/8), got '1/٣'")


def test_root_and_outputs_named_with_a_superscript(real_root, tmp_path, capsys):
    root = tmp_path / "²"
    shutil.copytree(real_root, root)
    out = tmp_path / "²out" / "².npz"
    assert main(["windows", "--data", str(root), "--split", "test", "--out", str(out)]) == 0
    assert np.load(out)["history_boxes"].shape == (994, 13, 4)
    prepared = tmp_path / "²p"
    assert main(["prepare", "--data", str(root), "--out", str(prepared), "--split", "test", "--inputs", "cstr",
                 "--train-cap", "50", "--workers", "1"]) == 0
    assert np.load(prepared / "cstr.npy", mmap_mode="r").shape == (994, 3, 64, 64)


def _prepare(root, out):
    # no event file: the cutouts stay zero but are still written, 200 × 3 × 64 × 64 bytes = 2.5 MB
    return ["prepare", "--data", root, "--out", out, "--inputs", "cstr", "--train-cap", "200", "--workers", "1"]


def test_prepare_write_failure_names_the_file(real_root, tmp_path, capsys):
    """A real failed write, in this process: files may not grow past 1 MB (RLIMIT_FSIZE, the signal
    ignored so that write() fails with EFBIG instead). The error names the cutout file; nothing
    half-written is kept, the lock is released, and the same command then resumes."""
    out = tmp_path / "p"
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1_000_000, limits[1]))
    try:
        line = _one_line_error(capsys, _prepare(real_root, out))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
        signal.signal(signal.SIGXFSZ, handler)
    assert line == f"dronecast: error: {out}/shards/0.partial/cstr.npy: could not write it: File too large"
    assert not (out / "shards" / "0.partial").exists()
    assert main([str(a) for a in _prepare(real_root, out)]) == 0
    assert np.load(out / "cstr.npy", mmap_mode="r").shape == (200, 3, 64, 64)


def test_prepare_full_disk_names_the_file_and_the_free_space(real_root, tmp_path, capsys, monkeypatch):
    """A full disk shows when the cutout file's blocks are reserved (before, a write into the sparse
    mapping killed the process with SIGBUS and no message)."""
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    out = tmp_path / "p"
    line = _one_line_error(capsys, _prepare(real_root, out))
    free_mb = shutil.disk_usage(tmp_path).free / 1e6
    prefix = f"dronecast: error: {out}/shards/0.partial/cstr.npy: could not write it: No space left on device ("
    assert line.startswith(prefix) and line.endswith(" MB free there)")
    assert abs(float(line[len(prefix):].split()[0]) - free_mb) < 0.01 * free_mb + 50
    assert not (out / "shards" / "0.partial").exists()


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A run trained for 0.4 s (12 label periods) on a small synthetic root."""
    return tiny_trained_run(tmp_path_factory, "linear", "linear-0.4", workers=1, recordings=4, duration_s=8.0, seed=3)


def test_show_a_run_trained_for_0_4_s(short_run, tmp_path, capsys):
    """It forecasts its own 12 steps (it said "asked for up to 0.800 s"); the CV filter still 24."""
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.datasets.fred.layout import find_recordings

    root, run = short_run
    rec = min(find_recordings(root))
    capsys.readouterr()
    assert main(["show", "--data", str(root), "--recording", str(rec), "--run", str(run), "--start", "2",
                 "--seconds", "3", "--replay", "--speed", "0"]) == 0
    final = capsys.readouterr().out.strip().splitlines()[-1]
    cv, row = final.removeprefix("final: ").split("; ")
    assert row.startswith("linear 0.4 s (linear-0.4): latency p50")
    assert " / – over 0.4 / 0.8 s" in row  # no 0.8 s ADE for a 0.4 s row
    assert float(row.split("ADE_C ")[1].split(" px")[0]) > 0
    assert int(row.rsplit("(", 1)[1].split()[0]) > 0 and int(cv.rsplit("(", 1)[1].split()[0]) > 0
    assert " / – " not in cv  # the filter is scored over 0.8 s
    video = tmp_path / "v.gif"
    assert main(["show", "--data", str(root), "--recording", str(rec), "--run", str(run), "--start", "2",
                 "--seconds", "1", "--out", str(video)]) == 0
    t = np.unique(read_coordinates(find_recordings(root)[rec] / "coordinates.txt").t_us)
    expected = int(((t >= 2_000_000) & (t < 3_000_000)).sum())
    assert f"{video}: {expected} frames at 30 fps" in capsys.readouterr().out


def test_a_folder_of_recordings_without_split_lists(sample, tmp_path, capsys):
    """The sample's bare recordings: refused in one line that offers --split-list none; with it the
    baselines score train-eval (one recording, the folder holdout), and a test part is refused."""
    import json

    root = tmp_path / "recordings"
    shutil.copytree(sample / "recordings", root)
    assert "--split-list none" in _one_line_error(capsys, ["baselines", "--data", root])
    assert "has no test part" in _one_line_error(capsys, ["baselines", "--data", root, "--split-list", "none"])
    out = tmp_path / "b.json"
    assert main(["baselines", "--data", str(root), "--split-list", "none", "--split", "train-eval",
                 "--json", str(out)]) == 0
    assert "Uncertainty, the methods' own spread, not calibrated:" in capsys.readouterr().out  # nothing to calibrate on
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.windows import annotation_windows

    per_recording = [len(annotation_windows(read_coordinates(root / str(r) / "coordinates.txt"), r)[0]) for r in (0, 132)]
    assert json.loads(out.read_text())["0.8"]["cv_kalman"]["windows"] in per_recording  # one whole recording
