from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.filters.extrapolate import last_four_forecast
from dronecast.metrics.accuracy import box_iou, forecast_metrics, kalman_objective, metric_curves, summarize
from reference import last_four_reference, metrics_reference


def test_hand_computed_case():
    # one window, two steps; boxes in px: true (640, 360, 100, 50) both steps,
    # predicted shifted by (30, 40) px at step 1 and by (0, 0) with width 200 at step 2
    scale = torch.tensor([1280.0, 720.0, 1280.0, 720.0], dtype=torch.float64)
    true = torch.tensor([[[640, 360, 100, 50], [640, 360, 100, 50]]], dtype=torch.float64) / scale
    pred = torch.tensor([[[670, 400, 100, 50], [640, 360, 200, 50]]], dtype=torch.float64) / scale
    m = summarize(pred, true)
    assert m["ade_center_px"] == pytest.approx((50 + 0) / 2)
    assert m["fde_center_px"] == pytest.approx(0.0)
    assert m["ade_bb_px"] == pytest.approx((50 + 100) / 2)
    assert m["fde_bb_px"] == pytest.approx(100.0)
    # step 1 overlap (70 × 10) / (5000 + 5000 − 700); step 2: 5000 / 10000
    assert m["miou"] == pytest.approx((700 / 9300 + 0.5) / 2)
    assert m["windows"] == 1
    curves = metric_curves(pred, true)
    assert curves["center_px"].tolist() == pytest.approx([50.0, 0.0])


def test_metrics_match_loop_reference():
    g = torch.Generator().manual_seed(0)
    true = torch.rand(50, 12, 4, generator=g, dtype=torch.float64) * torch.tensor([1, 1, 0.2, 0.2])
    pred = true + 0.03 * torch.randn(50, 12, 4, generator=g, dtype=torch.float64)
    ours = {k: float(v) for k, v in forecast_metrics(pred, true).items()}
    ref = metrics_reference(pred.numpy(), true.numpy())
    assert ours == pytest.approx(ref, rel=1e-12)
    j = float(kalman_objective(pred, true))
    assert j == pytest.approx(ref["fde_center_px"] + 0.25 * ref["ade_center_px"] - 100 * ref["miou"], rel=1e-12)


def test_iou_degenerate_boxes():
    a = torch.tensor([[0.5, 0.5, 0.0, 0.0]], dtype=torch.float64)
    assert box_iou(a, a).tolist() == [0.0]  # empty union
    b = torch.tensor([[0.5, 0.5, -0.1, 0.1]], dtype=torch.float64)  # negative width counts as 0
    c = torch.tensor([[0.5, 0.5, 0.1, 0.1]], dtype=torch.float64)
    assert box_iou(b, c).tolist() == [0.0]


def test_last_four_matches_polyfit():
    g = np.random.default_rng(0)
    hb = g.random((20, 13, 4))
    ht = np.tile((np.arange(13) - 12) * 0.033333, (20, 1))
    ft = np.tile(np.arange(1, 13) * 0.033333, (20, 1))
    ours = last_four_forecast(*(torch.from_numpy(a) for a in (hb, ht, ft))).numpy()
    for i in range(20):
        np.testing.assert_allclose(ours[i], last_four_reference(hb[i], ht[i], ft[i]), rtol=1e-10, atol=1e-12)
