from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dronecast.cli import main
from dronecast.errors import DronecastError
from helpers import run_cli, synthetic_fred


def test_help_lists_subcommands():
    out = run_cli("--help")
    assert out.returncode == 0
    for cmd in ("demo", "baselines", "fit-kalman", "windows", "synth"):
        assert cmd in out.stdout


def test_bad_line_is_one_line_error_or_counted_skip(real_root):
    path = real_root / "132" / "coordinates.txt"
    lines = path.read_text().splitlines(keepends=True)
    lines[4] = "10.099899: 93.9, NaN, 265.5, 247.1\n"
    path.write_text("".join(lines))
    out = run_cli("baselines", "--data", str(real_root))
    assert out.returncode == 2
    assert out.stderr.strip() == f"dronecast: error: {path}:5: NaN or infinite value: '10.099899: 93.9, NaN, 265.5, 247.1'"
    assert "Traceback" not in out.stderr
    out = run_cli("baselines", "--data", str(real_root), "--skip-bad-lines")
    assert out.returncode == 0, out.stderr
    assert "skipped 1 bad annotation line(s): 1 not finite" in out.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["baselines", "--data", "/nonexistent/fred"], "root folder not found"),
        (["baselines", "--data", "ROOT", "--kalman-params", "nope.json"], "not a preset"),
        (["baselines", "--data", "ROOT", "--horizons", "0.41"], "not a positive multiple"),
        (["baselines", "--data", "ROOT", "--horizons", "1.0"], "future boxes"),
    ],
)
def test_errors_are_one_line(real_root, args, message):
    out = run_cli(*[str(real_root) if a == "ROOT" else a for a in args])
    assert out.returncode == 2 and message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_missing_coordinates(real_root):
    (real_root / "132" / "coordinates.txt").unlink()
    out = run_cli("baselines", "--data", str(real_root))
    assert out.returncode == 2 and "132/coordinates.txt: coordinates.txt not found" in out.stderr


def test_bad_params_file(real_root, tmp_path):
    bad = tmp_path / "k.json"
    bad.write_text('{"cv": {"initial_pos_std": -1}}')
    out = run_cli("baselines", "--data", str(real_root), "--kalman-params", str(bad))
    assert out.returncode == 2 and "missing" in out.stderr
    bad.write_text("{not json")
    out = run_cli("baselines", "--data", str(real_root), "--kalman-params", str(bad))
    assert out.returncode == 2 and f"{bad}:1: invalid JSON" in out.stderr


def test_fit_kalman_writes_named_parameters(tmp_path):
    data = tmp_path / "synth"
    assert main(["synth", str(data), "--recordings", "4", "--seconds", "20", "--annotations-only"]) == 0
    out = tmp_path / "k.json"
    assert main(["fit-kalman", "--data", str(data), "--model", "cv", "ca", "--steps", "5", "--out", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert set(saved["cv"]) == {
        "initial_pos_std", "initial_size_std", "initial_vel_std", "process_pos_std", "process_size_std",
        "process_vel_std", "process_size_vel_std", "measurement_pos_std", "measurement_size_std"}
    assert set(saved["ca"]) == set(saved["cv"]) | {"initial_acc_std", "process_acc_std"}
    # fitted on the train part only: never on the train-eval recordings that choose residual checkpoints
    from dronecast.windows import split_windows

    assert saved["meta"]["part"] == "train"
    train = len(split_windows(data, "train")[0])
    assert saved["meta"]["cv"]["fit_windows"] + saved["meta"]["cv"]["validation_windows"] == train
    assert train < len(split_windows(data, "train-all")[0])
    assert main(["baselines", "--data", str(data), "--kalman-params", str(out)]) == 0
    with pytest.raises(SystemExit):  # there is no other part to fit on
        main(["fit-kalman", "--data", str(data), "--split", "train-all", "--out", str(out)])


def test_windows_command_saves_arrays(real_root, tmp_path):
    import numpy as np

    out = tmp_path / "w.npz"
    assert main(["windows", "--data", str(real_root), "--split", "test", "--out", str(out)]) == 0
    saved = np.load(out)
    assert saved["history_boxes"].shape == (994, 13, 4) and saved["future_boxes"].shape == (994, 24, 4)


def test_reproduce_writes_the_report(tmp_path):
    """Every stage of reproduce on tiny synthetic data, box-only rows (event rows: see test_residual)."""
    from dronecast.pipeline.reproduce import reproduce

    root = synthetic_fred(tmp_path / "fred", workers=2, recordings=5, duration_s=20.0, seed=2)
    report = reproduce(root, tmp_path / "out", "demo", rows=("linear", "mlp"), progress=False)
    text = report.read_text()
    assert text.startswith("# Residual Kalman Dynamics on synthetic FRED")
    for heading in ("## The paper's claims", "## Table 1 — synthetic FRED", "## Table 2 — synthetic FRED",
                    "## Table 3 — synthetic FRED", "## Table 4 — synthetic FRED", "Figure 1", "Figure 2", "Figure 3"):
        assert heading in text
    assert "Where the measurements differ from the paper" in text
    for name in ("table1", "table2", "table3", "table4"):
        assert (tmp_path / "out" / f"{name}.tex").is_file()
    assert (tmp_path / "out" / "figures" / "figure1_forecasts.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "figures" / "figure2_model_inputs.png").is_file()
    assert (tmp_path / "out" / "figures" / "acceleration_by_velocity_test_decorrelated.png").is_file()
    table3 = (tmp_path / "out" / "table3.md").read_text()
    # the CV and CA filters (fitted on each half) and the two learned rows
    assert table3.count("| Short (400 ms) |") == 4 and "| Short (400 ms) | CA Opt. Kalman |" in table3
    table4 = (tmp_path / "out" / "table4.md").read_text()
    assert table4.count("| Mid (800 ms) |") == 8 and "CV Opt. Kalman (decorrelated training)" in table4
    assert (tmp_path / "out" / "kalman_params_decorrelated.json").is_file()
    # a rerun redoes nothing: the cached stages are reused
    stamp = (tmp_path / "out" / "runs" / "random" / "mlp-0.8" / "best.pt").stat().st_mtime_ns
    reproduce(root, tmp_path / "out", "demo", rows=("linear", "mlp"), progress=False)
    assert (tmp_path / "out" / "runs" / "random" / "mlp-0.8" / "best.pt").stat().st_mtime_ns == stamp
    with pytest.raises(DronecastError, match="another configuration"):
        reproduce(root, tmp_path / "out", "small", rows=("linear", "mlp"), progress=False)


def test_help_and_argument_errors_load_neither_torch_nor_numba():
    """--help and argument errors must answer at once: the heavy imports wait for a command to run."""
    code = (
        "import sys\n"
        "from dronecast.cli import build_parser\n"
        "parser = build_parser()\n"
        "commands = parser._subparsers._group_actions[0].choices\n"
        "for argv in [['--help']] + [[c, '--help'] for c in commands] + [['train', '--model', 'nope']]:\n"
        "    try:\n"
        "        parser.parse_args(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(sorted(m for m in ('torch', 'numba', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_every_option_has_a_help_text():
    import argparse

    from dronecast.cli import build_parser

    parser = build_parser()
    missing = [f"{name} {a.option_strings or a.dest}" for name, sub in parser._subparsers._group_actions[0].choices.items()
               for a in sub._actions if not a.help and not isinstance(a, argparse._HelpAction)]
    assert missing == []


def test_analyze_refuses_a_missing_subset_folder(real_root, tmp_path):
    out = run_cli("analyze", "--data", str(real_root), "--parts", "train", "--subsets", str(tmp_path / "nosuch"),
                  "--out", str(tmp_path / "a"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "nosuch/train/decorrelated.json" in out.stderr and "dronecast decorrelate" in out.stderr
    assert not (tmp_path / "a").exists()


def _mains_in_a_new_process(values: dict[str, str], calls: list[str]) -> tuple[str, list[str]]:
    """Run ``dronecast.cli.main(argv)`` for each of ``calls`` (Python list expressions over the names of
    ``values``) in a fresh interpreter: its last stdout line, "[exit codes] [torch/numba if imported]",
    and its stderr lines."""
    code = ("import sys\nfrom dronecast.cli import main\n"
            + "".join(f"{name} = {value!r}\n" for name, value in values.items())
            + "codes = [" + ", ".join(f"main({c})" for c in calls) + "]\n"
            + "print(codes, sorted(m for m in ('torch', 'numba') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    return (out.stdout.strip().splitlines() or [out.stderr])[-1], out.stderr.strip().splitlines()


def test_a_wrong_path_is_refused_before_torch_loads(real_root, tmp_path):
    """A missing root, run folder, parameter file or subset file is one line naming it, before torch or
    numba is imported (they take seconds to load)."""
    missing = str(tmp_path / "nosuch")
    last, errors = _mains_in_a_new_process({"root": str(real_root), "missing": missing}, [
        "['evaluate', missing]", "['export', missing, '--out', missing + '.onnx']",
        "['table1', '--data', missing, '--out', missing]",
        "['show', '--data', root, '--recording', '0', '--run', missing, '--replay']",
        "['train', '--data', root, '--model', 'mlp', '--kalman-params', missing + '.json', '--out', missing]",
        "['train', '--data', root, '--model', 'mlp', '--subset', missing + '.json', '--out', missing]",
        "['evaluate', 'anti-uav410-mlp-0.8']",
        "['show', '--data', root, '--recording', '0', '--run', 'fred-synthetic-mlp-0.8', '--out', missing + '.avi']",
        "['fit-kalman', '--data', root, '--init', missing + '.json', '--out', missing + '.k.json']",
        "['compare', root, missing, '--out', missing]"])
    assert last == "[2, 2, 2, 2, 2, 2, 2, 2, 2, 2] []", errors
    assert len(errors) == 10
    assert errors[0] == errors[1] == errors[3] == (f"dronecast: error: {missing}: not a training run folder (no "
                                                   "run.json); run 'dronecast train' first")
    assert errors[2] == f"dronecast: error: {missing}: root folder not found"
    assert errors[4].startswith(f"dronecast: error: {missing}.json: not a preset")
    assert errors[5] == f"dronecast: error: {missing}.json: subset file not found"
    assert "give --data ROOT" in errors[6]
    assert errors[7] == f"dronecast: error: {missing}.avi: the video must be .mp4 or .gif"  # the name resolved
    assert errors[8].startswith(f"dronecast: error: {missing}.json: not a preset")
    assert errors[9] == f"dronecast: error: {missing}: root folder not found"
    assert not (tmp_path / "nosuch").exists()


def test_a_bad_horizon_is_refused_in_seconds_before_torch_loads(real_root):
    """1.0 s is past the windows' 0.8 s of future, 0.41 s no multiple of the label period: both
    refused by baselines, fit-kalman and train before torch or numba is imported."""
    last, errors = _mains_in_a_new_process({"root": str(real_root)}, [
        "['baselines', '--data', root, '--horizons', '0.4', '1.0']",
        "['fit-kalman', '--data', root, '--horizon', '1.0', '--out', '/nonexistent/k.json']",
        "['train', '--data', root, '--model', 'mlp', '--horizon', '0.41', '--out', '/nonexistent/r']"])
    assert last == "[2, 2, 2] []", errors
    assert errors[0] == errors[1] == ("dronecast: error: a horizon of 1 s is longer than the windows' 0.8 s of "
                                      "future boxes: give horizons up to that (e.g. 0.4 or 0.8)")
    assert errors[2].startswith("dronecast: error: horizon 0.41 s is not a positive multiple of the label period")
