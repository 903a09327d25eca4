"""The numba form of FRED's lstm and transformer rows (dronecast.residual.fused_sequence) gives the
PyTorch row's boxes and calibrated spread on real FRED windows, and is what the online forecaster runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dronecast.deploy.online import Forecaster, StreamConfig
from dronecast.filters.incremental import filter_noise, filter_windows
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.residual import fused, fused_sequence
from dronecast.residual.fused_sequence import FusedSequenceRow
from dronecast.residual.run import TrainedRow
from helpers import (
    row_parts_with_random_layers,
    row_with_random_weights,
    same_forecasts_streamed,
    sample_window_tensors,
)

STEPS = 24
SENSOR_PX = np.array([1280, 720, 1280, 720])


def _random_row(name: str, history_boxes: torch.Tensor, history_t_s: torch.Tensor,
                future_boxes: torch.Tensor) -> TrainedRow:
    """A row whose every layer has PyTorch's default random weights, its heads too (created zero, the row
    would hold the last box), tokens and offsets scaled on the windows, and a calibration with a
    temperature per step and channel; the scale head's last layer at a tenth (at full size it saturates)."""
    model, head, calibration = row_parts_with_random_layers(name, STEPS)
    head.net[-1].weight.data *= 0.1
    if name == "transformer":  # created at std 0.02, the position embeddings would hardly count
        torch.nn.init.normal_(model.position, std=1.0)
    model.fit_input_scaling(history_boxes.float(), history_t_s.float(), future_boxes.float())
    return TrainedRow(model, head, calibration, FRED_PAPER_CV, STEPS)


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_fused_sequence_row_equals_the_torch_row_on_real_fred_windows(sample, name):
    hb, ht, _, fb = sample_window_tensors(sample, 0)
    pick = torch.from_numpy(np.random.default_rng(0).choice(len(hb), 300, replace=False))
    hb, ht, fb = hb[pick], ht[pick], fb[pick]
    row = _random_row(name, hb, ht, fb)
    grid = np.arange(1, STEPS + 1) / 30
    future = np.broadcast_to(grid, (len(hb), STEPS))
    boxes, times = hb.numpy(), ht.numpy()
    _, cv_std, state = filter_windows(boxes, np.full(len(hb), boxes.shape[1]), times, future,
                                      filter_noise(FRED_PAPER_CV))
    mean, std, abstained = FusedSequenceRow.from_row(row).forecast(boxes, times, grid, state, cv_std)
    assert not abstained.any()  # these rows have no range guard

    # PyTorch in float64 (the fused row computes in float32, as PyTorch's row does): within 0.01 px
    row.model.double(), row.head.double()
    future64 = torch.from_numpy(future.copy())
    with torch.no_grad():
        mean64 = row.model(hb, ht, future64)
        std64 = row.calibration.apply(row.head(hb, ht, mean64, torch.from_numpy(cv_std)), mean64)
    assert np.abs(mean - mean64.numpy()).max() * 1280 < 0.01
    assert np.abs(std - std64.numpy()).max() * 1280 < 0.01
    # and the float32 row a caller of TrainedRow.forecast gets
    row.model.float(), row.head.float()
    mean32, std32 = row.forecast(hb.float(), ht.float(), future64.float(), None, torch.from_numpy(cv_std))
    assert np.abs(mean - mean32.double().numpy()).max() * 1280 < 0.01
    assert np.abs(std - std32.double().numpy()).max() * 1280 < 0.01

    moved_px = np.abs(mean - boxes[:, -1:]) * SENSOR_PX
    assert moved_px.max() > 20  # the row forecasts, it does not hold the last box (as in test_fused.py)
    # and the encoder counts: without its summary in the head the boxes are others
    row.model.future_head.weight.data[:, : row.model.future_head.in_features - 5 * boxes.shape[1]] = 0
    without, _, _ = FusedSequenceRow.from_row(row).forecast(boxes, times, grid, state, cv_std)
    assert np.abs(without - mean).max() * 1280 > 1


def test_the_online_forecaster_runs_lstm_and_transformer_fused_and_cnn_transformer_through_torch():
    assert isinstance(Forecaster.from_row(row_with_random_weights("lstm"))._fused, FusedSequenceRow)
    assert isinstance(Forecaster.from_row(row_with_random_weights("transformer"))._fused, FusedSequenceRow)
    assert FusedSequenceRow.from_row(row_with_random_weights("mlp")) is None
    assert FusedSequenceRow.from_row(row_with_random_weights("cnn-transformer")) is None


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_a_forecaster_gives_the_same_forecasts_fused_as_through_pytorch(sample, name):
    """The real FRED recording 0 streamed box by box into two forecasters of one row, one on the kernels
    and one through PyTorch: the same boxes (0.01 px), spreads and methods after every box (the outcome gate
    off: it would give a row of random weights' windows to the filter); construction loaded every kernel the
    forecasts use (no kernel gets a new signature while streaming)."""
    hb, ht, _, fb = sample_window_tensors(sample, 0)
    row = _random_row(name, hb, ht, fb)
    kernels = (fused.spread_kernel, fused_sequence.tokens_kernel, fused_sequence.boxes_kernel,
               fused_sequence.lstm_kernel if name == "lstm" else fused_sequence.transformer_kernel)
    config = StreamConfig(outcome_gate=False)
    fast, through_torch = Forecaster.from_row(row, config), Forecaster.from_row(row, config)
    through_torch._fused = None
    loaded = [len(k.signatures) for k in kernels]
    methods = same_forecasts_streamed(sample, fast, through_torch, 800)
    assert name in methods, methods
    assert [len(k.signatures) for k in kernels] == loaded


def test_the_fused_sequence_row_refuses_what_its_kernels_cannot_read():
    from dronecast.errors import DronecastError

    row = row_with_random_weights("transformer")
    fast = FusedSequenceRow.from_row(row)
    steps = row.model.history_len
    grid = np.arange(1, STEPS + 1) / 30
    boxes, t = np.full((1, steps, 4), 0.5), (np.arange(steps) - steps + 1)[None] / 30
    _, cv_std, state = filter_windows(boxes, np.array([steps]), t, grid[None], FRED_PAPER_CV)
    fast.forecast(boxes, t, grid, state, cv_std)  # the right sizes run
    with pytest.raises(DronecastError, match=f"at least {steps} history boxes"):
        fast.forecast(boxes[:, 1:], t[:, 1:], grid, state, cv_std)
    more_t = np.concatenate([t[:, :1] - 1 / 30, t], axis=1)
    with pytest.raises(DronecastError, match=f"reads {steps} history boxes"):
        fast.forecast(np.concatenate([boxes[:, :1], boxes], axis=1), more_t, grid, state, cv_std)
    with pytest.raises(DronecastError, match="forecast steps"):
        fast.forecast(boxes, t, grid[:12], state, cv_std[:, :12])


@pytest.mark.parametrize("name", ["lstm", "transformer"])
def test_many_tracks_go_through_pytorch_and_give_what_one_track_gets_from_the_kernels(sample, name, monkeypatch):
    """Beyond ``max_batch`` tracks in one call the forecaster runs the PyTorch row (faster there); each
    track's forecast is then what a call for that track alone gets from the kernels (0.01 px)."""
    hb, ht, _, fb = sample_window_tensors(sample, 0)
    config = StreamConfig(outcome_gate=False)
    f = Forecaster.from_row(_random_row(name, hb, ht, fb), config)
    tracks = f._fused.max_batch + 2
    rng = np.random.default_rng(4)
    start = rng.uniform([100, 100], [1100, 600], (tracks, 2))
    velocity = rng.normal(0, 120, (tracks, 2))
    for k in range(20):
        corner = start + velocity * k / 30
        f.update_frame(k / 30, np.arange(tracks), np.concatenate([corner, corner + [40, 24]], axis=1))
    calls = []
    monkeypatch.setattr(f, "_fused", _Counting(f._fused, calls))
    together = f.predict_all([0.4, 0.8])
    assert calls == []  # every track at once: PyTorch
    last = np.concatenate([corner, corner + [40, 24]], axis=1)  # the last frame's boxes, x1 y1 x2 y2 px
    moved = [np.abs(together[track].boxes_xyxy_px[-1] - last[track]).max() for track in range(tracks)]
    assert max(moved) > 20  # the row forecasts, it does not hold the last box
    for track in range(tracks):
        alone = f.predict(track, [0.4, 0.8])
        assert alone.method == together[track].method == name
        np.testing.assert_allclose(alone.boxes_xyxy_px, together[track].boxes_xyxy_px, rtol=0, atol=0.01)
        np.testing.assert_allclose(alone.std_px, together[track].std_px, rtol=1e-4, atol=1e-3)
    assert calls == [1] * tracks  # one track at a time: the kernels


class _Counting:
    """A fused row that records the batch size of each call."""

    def __init__(self, row, calls):
        self.row, self.calls, self.max_batch = row, calls, row.max_batch

    def forecast(self, history_boxes, *args):
        self.calls.append(len(history_boxes))
        return self.row.forecast(history_boxes, *args)


def test_a_sequence_model_built_otherwise_runs_through_pytorch():
    """A layer the kernels do not compute (pre-norm in one Transformer layer, an LSTM without biases):
    no fused form, so the forecaster keeps PyTorch's, which computes it."""
    row = row_with_random_weights("transformer")
    row.model.encoder.layers[2].norm_first = True
    assert FusedSequenceRow.from_row(row) is None and Forecaster.from_row(row)._fused is None
    row = row_with_random_weights("lstm")
    row.model.encoder = torch.nn.LSTM(128, 128, num_layers=2, batch_first=True, bias=False)
    assert FusedSequenceRow.from_row(row) is None
