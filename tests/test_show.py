"""dronecast show: decodable videos with one frame per label time; the real-time replay."""

from __future__ import annotations

import av
import numpy as np
import pytest
from PIL import Image

from dronecast.cli import main
from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.layout import find_recordings
from helpers import synthetic_fred


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth"), workers=2, recordings=2, duration_s=6.0, seed=4)


def _label_times(root, rec, start_s, seconds):
    t = np.unique(read_coordinates(find_recordings(root)[rec] / "coordinates.txt").t_us)
    return int(((t >= start_s * 1e6) & (t < (start_s + seconds) * 1e6)).sum())


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_show_writes_one_frame_per_label_time(root, tmp_path, suffix, capsys):
    rec = min(find_recordings(root))
    out = tmp_path / f"v{suffix}"
    assert main(["show", "--data", str(root), "--recording", str(rec), "--start", "2", "--seconds", "1.5",
                 "--out", str(out)]) == 0
    expected = _label_times(root, rec, 2.0, 1.5)
    assert expected > 30 and f"{expected} frames" in capsys.readouterr().out
    if suffix == ".mp4":
        with av.open(str(out)) as video:
            frames = [f.to_ndarray(format="rgb24") for f in video.decode(video=0)]
        assert len(frames) == expected and frames[0].shape == (360, 640, 3)
    else:
        with Image.open(out) as gif:
            assert gif.n_frames == expected and gif.size == (640, 360)
    assert not list(tmp_path.glob("*.partial*"))  # written whole, then moved into place


def test_replay_prints_latency_and_running_ade(root, capsys):
    rec = min(find_recordings(root))
    assert main(["show", "--data", str(root), "--recording", str(rec), "--start", "2", "--seconds", "2",
                 "--replay", "--speed", "0"]) == 0
    out = capsys.readouterr().out
    assert "t =    2.0" in out and "final: CV Kalman: latency p50" in out
    scored = int(out.rsplit("(", 1)[1].split()[0])
    assert scored > 0


def test_show_errors(root, tmp_path, capsys):
    assert main(["show", "--data", str(root), "--recording", "99", "--out", str(tmp_path / "v.mp4")]) == 2
    assert "no recording 99" in capsys.readouterr().err
    rec = str(min(find_recordings(root)))
    assert main(["show", "--data", str(root), "--recording", rec, "--out", str(tmp_path / "v.avi")]) == 2
    assert main(["show", "--data", str(root), "--recording", rec, "--start", "100", "--out",
                 str(tmp_path / "v.gif")]) == 2
    assert "nothing to show" in capsys.readouterr().err


def test_a_trained_rows_legend_name_gives_its_horizon_and_tells_runs_apart():
    from pathlib import Path
    from types import SimpleNamespace

    from dronecast.deploy.show import row_label

    def row(method, steps, period_s):
        return SimpleNamespace(method=method, row=SimpleNamespace(horizon_steps=steps,
                                                                  frame=SimpleNamespace(label_period_s=period_s)))

    assert row_label(row("mlp", 24, 1 / 30), Path("runs/mlp"), {}) == "mlp 0.8 s"
    assert row_label(row("mlp", 10, 0.04), Path("runs/short"), {}) == "mlp 0.4 s (short)"
    taken = {"mlp 0.8 s": None}
    assert row_label(row("mlp", 24, 1 / 30), Path("seed1/mlp"), taken) == "mlp 0.8 s (seed1/mlp)"
    taken = {"mlp 0.8 s (mlp-0.8)": None}  # two runs of one folder name: the parent tells them apart
    assert row_label(row("mlp", 24, 1 / 30), Path("b/mlp-0.8"), taken) == "mlp 0.8 s (b/mlp-0.8)"
    taken["mlp 0.8 s (b/mlp-0.8)"] = None
    assert row_label(row("mlp", 24, 1 / 30), Path("b/mlp-0.8"), taken) not in taken


def test_a_range_with_missing_labels_says_how_long_its_video_is(sample, tmp_path, capsys):
    """Real FRED recording 0 from 20 to 23 s: one frame per label time there (counted from the file
    itself), and the message says how many of the range's 90 label periods had no label."""
    from helpers import make_root

    root = make_root(tmp_path / "fred", sample, train=[0], test=[132])
    t_us = np.unique(read_coordinates(sample / "recordings" / "0" / "coordinates.txt").t_us)
    expected = int(((t_us >= 20_000_000) & (t_us < 23_000_000)).sum())
    assert 0 < expected < 90  # the range has gaps
    out = tmp_path / "v.gif"
    assert main(["show", "--data", str(root), "--recording", "0", "--start", "20", "--seconds", "3",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{out}: {expected} frames at 30 fps, one per label time in [20, 23) s; {90 - expected} of the range's " \
           f"90 label periods have no label" in printed
    with Image.open(out) as video:
        assert video.n_frames == expected
