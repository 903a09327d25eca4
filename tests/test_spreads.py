"""A forecast's spread depends on its own lead only, calibration files are checked, and the
README's snippets run as written on the files its own commands write."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from dronecast import forecast_boxes
from dronecast.cli import main
from dronecast.errors import DronecastError
from dronecast.metrics.uncertainty import Calibration, load_calibration
from helpers import synthetic_fred

REPO_README = __import__("pathlib").Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def baselines_run(tmp_path_factory):
    """A tiny synthetic FRED and the files 'dronecast baselines --json results/b.json' writes there."""
    base = tmp_path_factory.mktemp("spreads")
    root = synthetic_fred(base / "fred", workers=1, recordings=6, duration_s=12.0, seed=5, events=False)
    out = base / "results" / "b.json"
    assert main(["baselines", "--data", str(root), "--json", str(out)]) == 0
    return root, out


def _test_histories(root):
    from dronecast.windows import split_windows

    w = split_windows(root, "test")[0]
    scale = np.array([1280, 720, 1280, 720])
    c = w.history_boxes * scale
    xyxy = np.concatenate([c[..., :2] - c[..., 2:] / 2, c[..., :2] + c[..., 2:] / 2], -1)
    return xyxy, w.history_t_s


@pytest.mark.parametrize("method", ["cv", "ca", "last_four"])
def test_spread_is_the_same_whichever_leads_are_asked(baselines_run, method):
    root, out = baselines_run
    calibration = out.with_name("b_calibration.json")
    boxes, t = _test_histories(root)
    boxes, t = boxes[:200], t[:200]
    grid = t[:, -1:] + np.arange(1, 25) / 30
    kw = {"method": method, "return_std": True, "calibration": calibration}
    _, full = forecast_boxes(boxes, t, grid, **kw)
    _, pair = forecast_boxes(boxes, t, t[:, -1:] + np.array([0.4, 0.8]), **kw)
    _, alone = forecast_boxes(boxes, t, t[:, -1:] + np.array([0.4]), **kw)
    np.testing.assert_allclose(pair, full[:, [11, 23]], rtol=1e-9)
    np.testing.assert_allclose(alone[:, 0], full[:, 11], rtol=1e-9)
    if method != "last_four":  # the filter's own spread, uncalibrated, too
        raw_full = forecast_boxes(boxes, t, grid, method=method, return_std=True)[1]
        raw_pair = forecast_boxes(boxes, t, t[:, -1:] + np.array([0.2, 0.4]), method=method, return_std=True)[1]
        np.testing.assert_allclose(raw_pair, raw_full[:, [5, 11]], rtol=1e-9)


def _write_calibration(path, **change):
    good = Calibration(np.ones((24, 4)), np.full((24, 4), np.nan), windows=10).as_dict()
    entry = good | change
    path.write_text(json.dumps({"cv_kalman": entry}))
    return path


@pytest.mark.parametrize("change, message", [
    ({"temperature": [[0.0] * 4] * 24}, "positive"),
    ({"temperature": [[-1.0] * 4] * 24}, "positive"),
    ({"temperature": [[None] * 4] * 24}, "positive"),
    ({"temperature": [[1.0] * 3] * 24}, "[T,4]"),
    ({"windows": 0}, "out of range"),
    ({"period_s": -0.1}, "out of range"),
    ({"empirical_std": [[0.0] * 4] * 24}, "empirical"),
    ({"level": None}, "invalid calibration"),
])
def test_malformed_calibration_is_a_one_line_error_naming_the_file(tmp_path, change, message):
    path = _write_calibration(tmp_path / "c.json", **change)
    with pytest.raises(DronecastError, match=re.escape(message)) as exc:
        load_calibration(path, "cv_kalman")
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    t = np.arange(13) / 30
    boxes = np.stack([600 + 90 * t, 350 + 0 * t, 640 + 90 * t, 380 + 0 * t], 1)
    with pytest.raises(DronecastError, match=str(path)):
        forecast_boxes(boxes, t, t[-1] + np.array([0.4]), return_std=True, calibration=path)


def test_missing_or_foreign_calibration_files(tmp_path):
    with pytest.raises(DronecastError, match="no such calibration file"):
        load_calibration(tmp_path / "absent.json", "cv_kalman")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(DronecastError, match="not a calibration file"):
        load_calibration(tmp_path / "list.json", "cv_kalman")
    with pytest.raises(DronecastError, match="no ca_kalman calibration"):
        load_calibration(_write_calibration(tmp_path / "c.json"), "ca_kalman")


def test_a_calibration_without_an_empirical_spread_cannot_stand_in_for_one():
    c = Calibration(np.ones((4, 4)), np.full((4, 4), np.nan), windows=3)
    with pytest.raises(DronecastError, match="no empirical"):
        c.apply_at_leads(np.full((1, 4), np.nan), np.array([1 / 30]))


def test_readme_snippets_run_as_written(baselines_run, monkeypatch):
    """Every Python block of the README, in a folder where the README's own baselines command wrote."""
    _, out = baselines_run
    blocks = re.findall(r"```python\n(.*?)```", REPO_README.read_text(), re.S)
    assert blocks, "the README has Python snippets"
    monkeypatch.chdir(out.parent.parent)
    assert "results/b_calibration.json" in blocks[0]
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
