"""Uncertainty scores on hand cases, calibration against known spreads, and where calibration data comes from."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dronecast.cli import main
from dronecast.constants import SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.evaluation.protocol import evaluate
from dronecast.metrics.uncertainty import Calibration, fit_calibration, gaussian_crps, interval_scores
from dronecast.windows import split_windows
from helpers import synthetic_fred, train_run

PX = torch.tensor([SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX], dtype=torch.float64)


def _boxes_px(values):
    return torch.tensor(values, dtype=torch.float64)[:, None, :] / PX  # [N,1,4] normalized


def test_coverage_and_nll_by_hand():
    # σ = 10 px on cx, cy; the true centre 0, 5, 12, 30 px off along x: d² = 0, 0.25, 1.44, 9
    mean = _boxes_px([[600, 300, 40, 20]] * 4)
    std = _boxes_px([[10, 10, 1e-6, 1e-6]] * 4)
    true = _boxes_px([[600 + dx, 300, 40, 20] for dx in (0, 5, 12, 30)])
    s = interval_scores(mean, std, true)
    # the 50 % ellipse: d² <= 2 ln 2 = 1.386; the 90 % one: d² <= 2 ln 10 = 4.605
    assert s["cover50_center"][:, 0].tolist() == [1, 1, 0, 0]
    assert s["cover90_center"][:, 0].tolist() == [1, 1, 1, 0]
    nll = [math.log(2 * math.pi * 100) + d2 / 2 for d2 in (0, 0.25, 1.44, 9)]
    np.testing.assert_allclose(s["nll_center"][:, 0], nll, rtol=1e-12)
    # corners: x1 = cx − w/2 with σ ≈ 10 px: |e| = 0, 5, 12, 30 against 0.674·10 and 1.645·10, y1/y2 exact
    np.testing.assert_allclose(s["cover50_corners"][:, 0], [1, 1, 0.5, 0.5])
    np.testing.assert_allclose(s["cover90_corners"][:, 0], [1, 1, 1, 0.5])
    np.testing.assert_allclose(s["radius90_center_px"][:, 0], math.sqrt(2 * math.log(10)) * 10, rtol=1e-12)


def test_corner_std_adds_half_the_size_std():
    mean, true = _boxes_px([[600, 300, 40, 20]]), _boxes_px([[600, 300, 40, 20]])
    std = _boxes_px([[3, 4, 8, 6]])
    s = interval_scores(mean, std, true)
    corner = np.array([math.hypot(3, 4), math.hypot(4, 3)])  # x: √(3² + 8²/4), y: √(4² + 6²/4)
    np.testing.assert_allclose(s["width90_corners_px"][0, 0], 2 * 1.6448536 * corner.mean(), rtol=1e-6)


def test_crps_equals_numerical_integral():
    for e, sigma in ((0.0, 1.0), (1.3, 2.0), (-4.0, 0.5)):
        x = np.linspace(-60, 60, 400_001)
        cdf = 0.5 * (1 + np.array([math.erf(v / (sigma * math.sqrt(2))) for v in x[::100]]))
        cdf = np.interp(x, x[::100], cdf)
        integral = np.trapezoid((cdf - (x >= e)) ** 2, x)
        assert float(gaussian_crps(torch.tensor(e), torch.tensor(sigma))) == pytest.approx(integral, abs=2e-3)


def test_calibration_recovers_a_known_spread():
    g = torch.Generator().manual_seed(0)
    n, steps = 20_000, 3
    mean = torch.full((n, steps, 4), 0.5, dtype=torch.float64)
    model_std = torch.full_like(mean, 0.01)
    true_std = model_std * torch.tensor([2.0, 2.0, 0.5, 3.0], dtype=torch.float64)  # the model is wrong by these
    true = mean + true_std * torch.randn(n, steps, 4, generator=g, dtype=torch.float64)
    cal = fit_calibration(mean, true, model_std)
    np.testing.assert_allclose(cal.temperature, np.broadcast_to([2.0, 2.0, 0.5, 3.0], (steps, 4)), rtol=0.03)
    # on fresh windows from the same distribution the calibrated 90 % regions hold 90 %
    fresh = mean + true_std * torch.randn(n, steps, 4, generator=g, dtype=torch.float64)
    s = interval_scores(mean, cal.apply(model_std, mean), fresh)
    assert float(s["cover90_center"].mean()) == pytest.approx(0.9, abs=0.01)
    assert float(s["cover50_center"].mean()) == pytest.approx(0.5, abs=0.01)  # Gaussian errors: every level holds


def test_calibration_without_a_model_std_is_the_empirical_error():
    g = torch.Generator().manual_seed(1)
    mean = torch.zeros(5000, 2, 4, dtype=torch.float64)
    true = 0.02 * torch.randn(5000, 2, 4, generator=g, dtype=torch.float64)
    cal = fit_calibration(mean, true, None)
    np.testing.assert_allclose(cal.empirical_std, true.pow(2).mean(0).sqrt(), rtol=1e-12)
    np.testing.assert_allclose(cal.temperature, 1.0, atol=0.05)  # Gaussian errors: RMS already holds 90 %
    # a model std given for the centre only: the size is empirical, the centre keeps the model's
    std = torch.cat([torch.full((5000, 2, 2), 0.02, dtype=torch.float64),
                     torch.full((5000, 2, 2), float("nan"), dtype=torch.float64)], -1)
    cal = fit_calibration(mean, true, std)
    assert np.isnan(cal.empirical_std[:, :2]).all() and not np.isnan(cal.empirical_std[:, 2:]).any()
    back = Calibration.from_dict(json.loads(json.dumps(cal.as_dict())))
    assert torch.equal(back.apply(std, mean), cal.apply(std, mean))


def test_evaluate_reports_uncertainty_only_for_complete_spreads(real_root):
    windows, _ = split_windows(real_root, "test")
    w = windows.horizon(24)
    true = torch.from_numpy(w.future_boxes)
    nan = torch.full_like(true, float("nan"))
    res = evaluate({"exact": (true, torch.full_like(true, 1e-3)), "none": (true, nan), "point": true}, windows)
    assert res["0.8"]["exact"]["cover90_center"] == 1.0 and res["0.8"]["exact"]["reliability"]["center"][-1] == 1.0
    assert "nll_center" not in res["0.8"]["none"] and "nll_center" not in res["0.8"]["point"]


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth"), workers=2, recordings=6, duration_s=12.0, seed=3,
                          events=False)


def test_baselines_calibrate_on_train_eval_never_test(tmp_path, synth_root):
    out = tmp_path / "b.json"
    assert main(["baselines", "--data", str(synth_root), "--json", str(out)]) == 0
    calibration = json.loads(out.with_name("b_calibration.json").read_text())
    train_eval, test = split_windows(synth_root, "train-eval")[0], split_windows(synth_root, "test")[0]
    assert set(calibration) == {"cv_kalman", "ca_kalman", "centre_kalman", "last_four"}
    for c in calibration.values():
        assert c["windows"] == len(train_eval)
        assert c["recordings"] == sorted(set(train_eval.recording.tolist()))
        assert not set(c["recordings"]) & set(test.recording.tolist())
    results = json.loads(out.read_text())
    assert 0.0 < results["0.8"]["cv_kalman"]["cover90_center"] <= 1.0
    # scoring another part: the filters' own spread, uncalibrated, and no calibration file
    out2 = tmp_path / "c.json"
    assert main(["baselines", "--data", str(synth_root), "--split", "train-eval", "--json", str(out2)]) == 0
    assert not out2.with_name("c_calibration.json").exists()
    assert "nll_center" in json.loads(out2.read_text())["0.8"]["cv_kalman"]
    assert "nll_center" not in json.loads(out2.read_text())["0.8"]["last_four"]


def test_scale_head_starts_at_the_cv_spread_and_learns(synth_root):
    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig, ResidualForecaster
    from dronecast.residual.scale import ScaleConfig, ScaleHead, fit_scale_head

    head = ScaleHead(12)
    hb, ht, mean, base = torch.rand(5, 13, 4), torch.rand(5, 13), torch.rand(5, 12, 4), torch.rand(5, 12, 4) + 0.1
    assert torch.equal(head(hb, ht, mean, base), base)  # zero last layer: the CV filter's own spread
    config = ResidualConfig.from_name("mlp")
    train, held = (load_split(config, p, 12, data=synth_root) for p in ("train", "train-eval"))
    model = ResidualForecaster(config, FRED_PAPER_CV)  # untrained: the CV filter's forecasts
    _, calibration, record = fit_scale_head(model, FRED_PAPER_CV, train, held, ScaleConfig(epochs=4))
    nll = [e["eval_nll"] for e in record["epochs"]]
    assert record["best_epoch"] > 0 and min(nll) < nll[0]
    assert calibration.windows == len(held) and calibration.temperature.shape == (12, 4)


def test_trained_run_has_a_calibrated_uncertainty(synth_root, tmp_path, capsys):
    from dronecast.residual.run import UNCERTAINTY_FILE, predict_distribution, run_finished

    run = tmp_path / "run"
    train_run(synth_root, run, "linear")
    printed = capsys.readouterr().out
    assert "NLL_C" in printed and run_finished(run)
    record = json.loads((run / UNCERTAINTY_FILE).read_text())
    train_eval = split_windows(synth_root, "train-eval")[0]
    assert record["calibration"]["windows"] == len(train_eval)
    results = json.loads((run / "test_metrics.json").read_text())["0.4"]
    assert {"linear", "cv_kalman", "last_four"} <= {m for m, r in results.items() if "cover90_center" in r}
    # a run from before the scale head: not finished until 'train --resume' fits it, weights untouched
    (run / UNCERTAINTY_FILE).unlink()
    assert not run_finished(run)
    stamp = (run / "best.pt").stat().st_mtime_ns
    train_run(synth_root, run, "linear", "--resume")
    assert run_finished(run) and (run / "best.pt").stat().st_mtime_ns == stamp
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig

    test = load_split(ResidualConfig.from_name("linear"), "test", 12, data=synth_root)
    mean, std = predict_distribution(run, test)
    assert mean.shape == std.shape == (len(test), 12, 4) and bool((std > 0).all())


def test_a_track_held_still_gives_the_pixel_floor_not_zero():
    mean = torch.full((50, 3, 4), 0.5, dtype=torch.float64)
    cal = fit_calibration(mean, mean.clone(), None)  # every error exactly 0
    std = cal.apply(None, mean) * PX
    np.testing.assert_allclose(std, 0.5)  # px, every channel
    assert bool(torch.isfinite(interval_scores(mean, cal.apply(None, mean), mean)["nll_center"]).all())
