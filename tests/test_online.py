"""The streaming forecaster: online = offline on real FRED annotations and trained runs, track rules."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch

import dronecast.online
from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV, FRED_SAMPLE_CA
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.fred.annotations import read_coordinates
from dronecast.online import Forecaster, StreamConfig
from dronecast.windows import annotation_windows

SCALE = np.array([1280, 720, 1280, 720], dtype=np.float64)


def test_docstring_example():
    assert doctest.testmod(dronecast.online).failed == 0


def _stream(forecaster, ann, windows, horizons_of):
    """Feed every box in time order; right after each window's anchor box, forecast its future times.
    Returns {window index: Prediction}."""
    anchors = {(int(tr), int(t)): i for i, (tr, t) in enumerate(zip(windows.track, windows.anchor_t_us, strict=True))}
    out = {}
    for k in np.argsort(ann.t_us, kind="stable"):
        t_us, track = int(ann.t_us[k]), int(ann.track_id[k])
        forecaster.update(track, t_us / 1e6, ann.boxes_px[k])
        i = anchors.get((track, t_us))
        if i is not None:
            out[i] = forecaster.predict(track, horizons_of(i))
    return out


def _xyxy(boxes):
    c = boxes * SCALE
    return np.concatenate([c[..., :2] - c[..., 2:] / 2, c[..., :2] + c[..., 2:] / 2], -1)


@pytest.mark.parametrize("params", [FRED_PAPER_CV, FRED_SAMPLE_CA], ids=lambda p: p.model)
@pytest.mark.parametrize("rec", [0, 132])
def test_online_equals_offline_filters_on_real_annotations(sample, rec, params):
    ann = read_coordinates(sample / f"recordings/{rec}/coordinates.txt")
    windows, _ = annotation_windows(ann, rec)
    got = _stream(Forecaster(params.model, params), ann, windows, lambda i: windows.future_t_s[i])
    assert len(got) == len(windows)  # every offline window is forecast online, at its anchor
    hb, ht, ft = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                  (windows.history_boxes, windows.history_t_s, windows.future_t_s))
    ref, ref_std = _xyxy(kalman_forecast(hb, ht, ft, params).numpy()), kalman_forecast_std(ht, ft, params).numpy()
    order = sorted(got)
    np.testing.assert_allclose(np.stack([got[i].boxes_xyxy_px for i in order]), ref[order], atol=1e-6)
    corner_x = np.sqrt(ref_std[..., 0] ** 2 + ref_std[..., 2] ** 2 / 4) * 1280
    np.testing.assert_allclose(np.stack([got[i].std_px[:, 0] for i in order]), corner_x[order], rtol=1e-9)
    np.testing.assert_allclose(np.stack([got[i].t_s for i in order]),
                               windows.anchor_t_us[order, None] / 1e6 + windows.future_t_s[order], atol=1e-9)


def test_track_rules():
    f = Forecaster("cv", config=StreamConfig(drop_after_s=0.5))
    box = (600, 350, 640, 380)
    for k in range(5):
        assert f.update("a", k / 30, box)
    assert f.tracks["a"].count == 5 and f.stats["segments"] == 1
    assert not f.update("a", 1 / 30, box) and f.stats["late"] == 1  # older than the last: dropped, counted
    assert f.update("a", 4 / 30, box) and f.tracks["a"].count == 1  # same time as the last: a new segment
    assert f.update("a", 4 / 30 + 0.2, box) and f.tracks["a"].count == 1  # a gap > 1.5 label periods: new segment
    coast = f.predict("a", [0.1], now_s=4 / 30 + 0.3)  # coasting: from the last box, to now + 0.1 s
    assert coast.t_s[0] == pytest.approx(4 / 30 + 0.4)
    f.update("b", 1.0, box)  # the stream clock moves on: "a" has been silent for > 0.5 s
    assert set(f.tracks) == {"b"} and f.stats["dropped"] == 1
    with pytest.raises(DronecastError, match="no track 'a'"):
        f.predict("a", [0.1])
    with pytest.raises(DronecastError, match="4 finite numbers"):
        f.update("b", 1.1, (1, 2, 3))
    lf = Forecaster("last_four")
    lf.update("c", 0.0, box)
    with pytest.raises(DronecastError, match="last-four extrapolator needs 2 boxes"):
        lf.predict("c", [0.1])
    lf.update("c", 1 / 30, (603, 350, 643, 380))
    assert lf.predict("c", [0.1]).boxes_xyxy_px[0, 0] == pytest.approx(612)  # a line through the two boxes
    assert lf.predict("c", [0.1]).std_px is None  # no calibration: last-four has no spread


def test_predict_all_batches_every_live_track():
    f = Forecaster("cv")
    rng = np.random.default_rng(0)
    for k in range(13):
        for track in range(20):
            x = 100 + 40 * track + 2 * k
            f.update(track, k / 30 + 0.001 * track, (x, 300, x + 30, 320) + rng.normal(0, 0.5, 4))
    both = f.predict_all([0.2, 0.4])
    assert set(both) == set(range(20))
    for track in (0, 7, 19):
        one = f.predict(track, [0.2, 0.4])
        np.testing.assert_allclose(both[track].boxes_xyxy_px, one.boxes_xyxy_px, rtol=1e-12)
