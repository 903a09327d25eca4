"""The fused numba form of a box-only residual row (dronecast.residual.fused) gives the PyTorch row's
boxes, calibrated spread and abstentions on real FRED windows, and is what the online forecaster runs."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dronecast.deploy.online import Forecaster
from dronecast.filters.incremental import filter_noise, filter_windows
from dronecast.filters.kalman import filter_history
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.metrics.uncertainty import Calibration
from dronecast.residual.fused import FusedRow, inference_encoder
from dronecast.residual.model import ResNet18Encoder
from dronecast.residual.run import TrainedRow
from helpers import (
    random_windows,
    row_parts_with_random_layers,
    row_with_random_weights,
    same_forecasts_streamed,
    sample_window_tensors,
)

SENSOR_PX = np.array([1280, 720, 1280, 720])
STEPS = 24


class _Given(torch.nn.Module):
    """An image encoder that returns encodings computed before (so that only the rollout runs in float64)."""

    def __init__(self, encoded: torch.Tensor, module: torch.nn.Module | None = None):
        super().__init__()
        self.encoded, self.module = encoded, module

    def forward(self, image):
        return self.encoded


def _random_row(name: str, history_boxes: torch.Tensor, history_t_s: torch.Tensor) -> TrainedRow:
    """A row whose every layer has PyTorch's default random weights (the last ones too, a tenth of that:
    created zero, the row would be the CV filter; at full size it throws boxes to the frame's edge), inputs
    standardized and the training range fitted on the first half of the windows, and a calibration with a
    temperature per step and channel."""
    model, head, calibration = row_parts_with_random_layers(name, STEPS)
    for last in (model.head if name == "linear" else model.head[-1], head.net[-1]):
        last.weight.data *= 0.1
    _random_batch_norms(model)
    half = len(history_boxes) // 2
    model.fit_input_scaling(history_boxes.float(), history_t_s.float())
    model.fit_input_range(history_boxes[:half].float(), history_t_s[:half].float())
    return TrainedRow(model, head, calibration, FRED_PAPER_CV, STEPS)


def _random_batch_norms(model: torch.nn.Module) -> None:
    """Running statistics and affine parameters of every batch norm as training would leave them (created,
    they are the identity, and folding them into a convolution would be tested on nothing)."""
    g = torch.Generator().manual_seed(5)
    for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        for t, low, high in ((bn.running_mean, -0.2, 0.2), (bn.running_var, 0.3, 3.0), (bn.weight.data, 0.5, 1.5),
                             (bn.bias.data, -0.2, 0.2)):
            t.copy_(low + (high - low) * torch.rand(t.shape, generator=g))


def test_the_inference_encoder_folds_batch_norms_into_the_same_function():
    """Every batch norm folded into its convolution: no batch norm left, the same encodings as the
    encoder (float64: to 1e-12; float32: to its rounding), the encoder itself untouched."""
    torch.manual_seed(0)
    encoder = ResNet18Encoder(128, 16).eval()
    _random_batch_norms(encoder)
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    folded = inference_encoder(encoder)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert len([m for m in folded.modules() if isinstance(m, torch.nn.Conv2d)]) == 20  # 1 + 8·2 + 3 shortcuts
    image = torch.rand(8, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = encoder(image)
        assert want.std() > 0.01
        np.testing.assert_allclose(folded(image).numpy(), want.numpy(), rtol=0, atol=1e-5 * float(want.abs().max()))
        want64, got64 = copy.deepcopy(encoder).double()(image.double()), inference_encoder(encoder.double())(image.double())
        np.testing.assert_allclose(got64.numpy(), want64.numpy(), rtol=0, atol=1e-12)
    assert all(torch.equal(before[k], v.float()) for k, v in encoder.float().state_dict().items())


@pytest.mark.parametrize("name", ["linear", "mlp", "cnn-cstr"])
def test_fused_row_equals_the_torch_row_on_real_fred_windows(sample, name):
    hb, ht, _, _ = sample_window_tensors(sample, 0)
    pick = torch.from_numpy(np.random.default_rng(0).choice(len(hb), 400, replace=False))
    hb, ht = hb[pick], ht[pick]
    row = _random_row(name, hb, ht)
    grid = np.arange(1, STEPS + 1) / 30
    future = np.broadcast_to(grid, (len(hb), STEPS))
    boxes, times = hb.numpy(), ht.numpy()
    cv_mean, cv_std, state = filter_windows(boxes, np.full(len(hb), 13), times, future, filter_noise(FRED_PAPER_CV))

    # a CNN row's cutouts: random 8-bit images (the encoder's output is what the kernel takes)
    image = None if row.image is None else \
        np.random.default_rng(3).integers(0, 256, (len(hb), 3, 64, 64)).astype(np.float32) / 255
    mean, std, abstained = FusedRow.from_row(row).forecast(boxes, times, grid, state, cv_std, image)

    # the same arithmetic in float64 through PyTorch: the same numbers but for the order of sums (a CNN
    # row's encoder runs in float32 in both, its batch norms folded as the fused row has them (tested
    # above): its encoding is given to the float64 rollout)
    row64 = TrainedRow(row.model.double(), row.head.double(), row.calibration, FRED_PAPER_CV, STEPS)
    future64 = torch.from_numpy(future.copy())
    with torch.no_grad():
        if image is not None:
            encoder = row64.model.image.float()
            row64.model.image = _Given(inference_encoder(encoder)(torch.from_numpy(image)).double(), encoder)
        mean64 = row64.model(hb, ht, future64, None if image is None else torch.zeros(len(hb)))
        std64 = row64.calibration.apply(row64.head(hb, ht, mean64, torch.from_numpy(cv_std)), mean64)
    np.testing.assert_array_equal(abstained, row64.model.last_abstained.numpy())
    np.testing.assert_allclose(mean, mean64.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(std, std64.numpy(), rtol=1e-9, atol=1e-12)
    # and the float32 row a caller of TrainedRow.forecast gets: within 0.01 px
    if image is not None:
        row.model.image = row64.model.image.module
    row.model.float(), row.head.float()
    mean32, std32 = row.forecast(hb.float(), ht.float(), future64.float(),
                                 None if image is None else torch.from_numpy(image), torch.from_numpy(cv_std))
    np.testing.assert_array_equal(abstained, row.model.last_abstained.numpy())
    assert np.abs(mean - mean32.double().numpy()).max() * 1280 < 0.01
    assert np.abs(std - std32.double().numpy()).max() * 1280 < 0.01

    assert 0 < abstained.sum() < len(hb) / 2  # the range guard has work on the half it did not see
    moved_px = np.abs(mean - cv_mean) * SENSOR_PX
    assert moved_px[~abstained].max() > 20 and moved_px[abstained].max() < 1e-9  # a row, and abstaining is CV
    assert not np.allclose(std, cv_std * row.calibration.temperature)  # the scale head did something


def test_filter_state_equals_the_batched_filter_with_clamps():
    boxes, ht, ft = random_windows(300, seed=4, shared_steps=False, near_border=True)
    _, _, state = filter_windows(boxes.numpy(), np.full(300, 13), ht.numpy(), ft.numpy(), FRED_PAPER_CV)
    np.testing.assert_allclose(state, filter_history(boxes, ht, FRED_PAPER_CV).numpy(), rtol=0, atol=1e-12)


def test_the_online_forecaster_runs_residual_rows_fused_and_cnn_transformer_through_torch():
    row = row_with_random_weights
    assert isinstance(Forecaster.from_row(row("mlp"))._fused, FusedRow)
    assert isinstance(Forecaster.from_row(row("linear"))._fused, FusedRow)
    assert isinstance(Forecaster.from_row(row("cnn-cstr"))._fused, FusedRow)
    assert Forecaster.from_row(row("cnn-transformer"))._fused is None  # lstm, transformer: test_fused_sequence.py


def test_a_stream_keeping_fewer_boxes_than_a_row_reads_is_refused():
    from dronecast.deploy.online import StreamConfig
    from dronecast.errors import DronecastError

    row = row_with_random_weights("mlp")
    assert row.history_boxes == 13  # the paper's N_h = 12 boxes before the last
    with pytest.raises(DronecastError, match="reads 13 history boxes; the stream's config keeps 10"):
        Forecaster.from_row(row, StreamConfig(history_boxes=10))


COLD_PROCESS = """
import numpy as np
from dronecast.deploy import online
from dronecast.deploy.online import Forecaster
from dronecast.filters import incremental
from dronecast.residual import fused, gate
from helpers import row_with_random_weights

kernels = (incremental.filter_kernel, fused.rollout_kernel, fused.spread_kernel, incremental.corners_px,
           incremental.box_forecast_px, gate.forecast_gain_px)
counts = [[len(k.signatures) for k in kernels]]
forecasters = [Forecaster.from_row(row_with_random_weights("mlp")), Forecaster("cv"), Forecaster("last_four")]
counts.append([len(k.signatures) for k in kernels])
for k in range(40):
    for f in forecasters:
        f.update(1, k / 30, (600 + 2 * k, 300, 630 + 2 * k, 318))
        f.predict(1, [0.4, 0.8])
        f.predict(1, [0.4], now_s=k / 30 + 0.01)
method = forecasters[0].predict(1, [0.4, 0.8]).method
assert method.startswith("cv (mlp") or method == "mlp", method
counts.append([len(k.signatures) for k in kernels])
print(counts)
"""


def test_a_new_forecaster_loads_its_kernels_with_the_types_its_forecasts_use(tmp_path):
    """In a new process: no kernel loaded before, every one loaded by construction, none loaded again (for
    other argument types) by 40 boxes and forecasts."""
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", COLD_PROCESS], capture_output=True, text=True, cwd=tmp_path,
                         env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).parent)}, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[[0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1]]"


@pytest.mark.parametrize("name", ["linear", "mlp"])
def test_a_forecaster_gives_the_same_forecasts_fused_as_through_pytorch(sample, name):
    """The real FRED recording 0 streamed box by box into two forecasters of one row, one on the fused
    kernel and one through PyTorch: the same boxes (0.01 px), spreads and methods after every box."""
    hb, ht, _, _ = sample_window_tensors(sample, 0)
    row = _random_row(name, hb, ht)
    fused, through_torch = Forecaster.from_row(row), Forecaster.from_row(row)
    through_torch._fused = None
    methods = same_forecasts_streamed(sample, fused, through_torch, 1500)
    assert name in methods and len(methods) >= 2, methods  # the row forecast, and the gate or a short history did not


def test_the_fused_row_refuses_what_its_kernel_cannot_read():
    """A history shorter than the row's steps, a horizon other than its scale head's, or a calibration of
    fewer steps: a DronecastError, not a kernel reading past its arrays."""
    from dronecast.errors import DronecastError

    row = row_with_random_weights("mlp")
    fused = FusedRow.from_row(row)
    grid = np.arange(1, STEPS + 1) / 30
    boxes, t = np.full((1, 13, 4), 0.5), (np.arange(13) - 12)[None] / 30
    _, cv_std, state = filter_windows(boxes, np.array([13]), t, grid[None], FRED_PAPER_CV)
    fused.forecast(boxes, t, grid, state, cv_std)  # the right sizes run
    with pytest.raises(DronecastError, match="at least 12 history boxes"):
        fused.forecast(boxes[:, -8:], t[:, -8:], grid, state, cv_std)
    with pytest.raises(DronecastError, match="forecast steps"):
        fused.forecast(boxes, t, grid[:12], state, cv_std[:, :12])
    short = TrainedRow(row.model, row.head, Calibration(np.ones((12, 4)), np.full((12, 4), np.nan), 1),
                       FRED_PAPER_CV, STEPS)
    with pytest.raises(DronecastError, match="calibration 12, for a horizon of 24"):
        FusedRow.from_row(short)
