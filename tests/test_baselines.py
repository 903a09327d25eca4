"""Baselines on real FRED annotations laid out as a FRED root, against the plain reference."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dronecast.cli import main
from dronecast.errors import DronecastError
from dronecast.evaluation.protocol import baseline_forecasters, evaluate
from dronecast.filters.params import PRESETS
from dronecast.metrics.uncertainty import SCORES
from dronecast.windows import split_windows
from reference import kalman_forecast_reference, last_four_reference, metrics_reference, reference_windows

PUBLISHED_CV = {  # SPEC §4, typed in again here on purpose
    "initial_pos_std": 9.6178901e-06, "initial_size_std": 0.020246828, "initial_vel_std": 0.0004936771,
    "process_pos_std": 4.2104816e-06, "process_size_std": 1.2950349, "process_vel_std": 0.13281414,
    "process_size_vel_std": 0.003452712, "measurement_pos_std": 0.010384851, "measurement_size_std": 0.11314614,
}


@pytest.fixture(scope="module")
def reference_results(sample):
    """Table 1 numbers of recording 132 by the reference: windows, filters and metrics in loops."""
    windows = reference_windows(sample / "recordings/132/coordinates.txt")
    ca = PRESETS["fred-paper"]["ca"].values()
    preds = {"cv_kalman": [], "ca_kalman": [], "last_four": []}
    truth = []
    for hb, ht, fb, ft in windows:
        preds["cv_kalman"].append(kalman_forecast_reference(hb, ht, ft, PUBLISHED_CV))
        preds["ca_kalman"].append(kalman_forecast_reference(hb, ht, ft, ca, acc=True))
        preds["last_four"].append(last_four_reference(hb, ht, ft))
        truth.append(fb)
    truth = np.array(truth)
    out = {}
    for label, steps in (("0.4", 12), ("0.8", 24)):
        out[label] = {m: metrics_reference(np.array(p)[:, :steps], truth[:, :steps]) | {"windows": len(truth)}
                      for m, p in preds.items()}
    return out


def test_evaluate_equals_reference(real_root, reference_results):
    assert PRESETS["fred-paper"]["cv"].values() == PUBLISHED_CV
    windows, _ = split_windows(real_root, "test")
    ours = evaluate(baseline_forecasters(PRESETS["fred-paper"]), windows, (0.4, 0.8))
    for label, by_method in reference_results.items():
        for method, ref in by_method.items():
            got = {k: v for k, v in ours[label][method].items() if k in ref}
            assert got == pytest.approx(ref, rel=1e-9), (label, method)


def test_cli_json(real_root, reference_results, tmp_path, capsys):
    out = tmp_path / "res" / "baselines.json"
    assert main(["baselines", "--data", str(real_root), "--split", "test", "--horizons", "0.4", "0.8",
                 "--kalman-params", "fred-paper", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| CV Opt. Kalman | Boxes |" in printed and "| CV Lin. Approx. | Last 4 boxes |" in printed
    data = json.loads(out.read_text())
    assert set(data) == {"0.4", "0.8"}
    for label in data:
        assert set(data[label]) == {"cv_kalman", "ca_kalman", "centre_kalman", "last_four"}
        for method, metrics in data[label].items():
            point = {"ade_bb_px", "fde_bb_px", "ade_center_px", "fde_center_px", "miou", "windows"}
            # one train recording, so no train-eval to calibrate on: the box filters give their own spread,
            # last-four none and the centre filter none for the size
            spread = set() if method in ("last_four", "centre_kalman") else set(SCORES) | {"reliability"}
            assert set(metrics) == point | spread
            if method != "centre_kalman":  # the reference implements the box filters (tests/test_rpm_kalman.py: the centre one)
                assert {k: metrics[k] for k in point} == pytest.approx(reference_results[label][method], rel=1e-9)
    # a reliability diagram beside the JSON for each method with a spread (here: uncalibrated ones)
    from PIL import Image

    drawn = {p.name for p in (tmp_path / "res").glob("baselines_reliability_*.png")}
    assert drawn == {f"baselines_reliability_{m}.png" for m in ("cv_kalman", "ca_kalman")}
    assert all(Image.open(tmp_path / "res" / name).size[0] > 300 for name in drawn)
    curves = json.loads((tmp_path / "res" / "baselines_curves.json").read_text())
    assert len(curves["0.8"]["cv_kalman"]["center_px"]) == 24
    assert curves["0.8"]["cv_kalman"]["center_px"][-1] == pytest.approx(data["0.8"]["cv_kalman"]["fde_center_px"])


def test_cli_kalman_params_file(real_root, tmp_path):
    params = tmp_path / "k.json"
    params.write_text(json.dumps({"cv": PUBLISHED_CV}))
    out = tmp_path / "b.json"
    assert main(["baselines", "--data", str(real_root), "--kalman-params", str(params), "--json", str(out)]) == 0
    assert set(json.loads(out.read_text())["0.8"]) == {"cv_kalman", "last_four"}


def test_a_horizon_past_the_windows_is_refused_in_seconds(real_root):
    windows, _ = split_windows(real_root, "test")
    with pytest.raises(DronecastError, match=r"a horizon of 1 s is longer than the windows' 0\.8 s of future boxes"):
        evaluate(baseline_forecasters(PRESETS["fred-paper"]), windows, (0.4, 1.0))
