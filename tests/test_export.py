"""Exported rows (ONNX Runtime, TorchScript) give the PyTorch forecasts; the example runs without dronecast."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dronecast.cli import main
from dronecast.deploy.export import ExportableRow, onnx_program
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.metrics.uncertainty import Calibration
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import TrainedRow, build_forecaster
from dronecast.residual.scale import ScaleHead
from helpers import tiny_trained_run

onnxruntime = pytest.importorskip("onnxruntime", reason="the export extra (onnxruntime) is not installed")

TOLERANCE_PX = 0.01  # float32 graph with the grid's constants folded in, against the float64-gain PyTorch path
REPO = Path(__file__).resolve().parents[1]


def _grid_windows(n, seed, steps):
    rng = np.random.default_rng(seed)
    hb = np.cumsum(rng.normal(0, 0.003, (n, 13, 4)), 1) + np.array([0.5, 0.5, 0.05, 0.04])
    ht = np.broadcast_to((np.arange(13) - 12) / 30, (n, 13))
    ft = np.broadcast_to(np.arange(1, steps + 1) / 30, (n, steps))
    return [torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in (hb, ht, ft)]


def _compare(got, row, hb, ht, ft, image=None):
    mean, std = row.forecast(hb, ht, ft, image)
    np.testing.assert_allclose(got[0] * 1280, mean.numpy() * 1280, atol=TOLERANCE_PX)
    np.testing.assert_allclose(got[1] * 1280, std.numpy() * 1280, atol=TOLERANCE_PX)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    return tiny_trained_run(tmp_path_factory, "mlp", "mlp", workers=2, recordings=5, duration_s=12.0, seed=2)[1]


def test_onnx_and_torchscript_equal_pytorch(trained_run, tmp_path, capsys):
    row = TrainedRow.load(trained_run)
    hb, ht, ft = _grid_windows(40, 0, 12)
    assert main(["export", str(trained_run), "--out", str(tmp_path)]) == 0
    path = tmp_path / "mlp-0.4.onnx"
    printed = capsys.readouterr()
    assert str(path) in printed.out and "export: tracing mlp-0.4.onnx (torch.export" in printed.err
    described = json.loads(path.with_name(path.name + ".json").read_text())
    assert set(described["inputs"]) == {"history_boxes"} and set(described["outputs"]) == {"boxes", "std"}
    got = onnxruntime.InferenceSession(str(path)).run(["boxes", "std"], {"history_boxes": hb.numpy()})
    _compare(got, row, hb, ht, ft)
    assert main(["export", str(trained_run), "--format", "torchscript", "--out", str(tmp_path / "m.pt")]) == 0
    with torch.no_grad():
        got = [t.numpy() for t in torch.jit.load(str(tmp_path / "m.pt"))(hb)]
    _compare(got, row, hb, ht, ft)


@pytest.mark.parametrize("name", ["cnn-cstr", "lstm", "cnn-transformer"])
def test_every_kind_of_row_exports(name, tmp_path):
    """Random weights everywhere (the image moves the forecast), so equality is not the filter's alone."""
    torch.manual_seed(1)
    model = build_forecaster(ResidualConfig.from_name(name), FRED_PAPER_CV, 12).eval()
    output = model.head if hasattr(model, "head") else model.future_head
    last = output[-1] if isinstance(output, torch.nn.Sequential) else output
    # untrained rows hold the filter (or the last box) otherwise; sized to keep the boxes in the frame
    torch.nn.init.normal_(last.weight, std=0.5 if hasattr(model, "head") else 0.02)
    head = ScaleHead(12)
    torch.nn.init.normal_(head.net[-1].weight, std=0.1)
    row = TrainedRow(model, head, Calibration(np.full((12, 4), 1.3), np.full((12, 4), np.nan), 1), FRED_PAPER_CV, 12)
    hb, ht, ft = _grid_windows(6, 1, 12)
    image = torch.rand(6, 3, 64, 64, generator=torch.Generator().manual_seed(0)) if row.image else None
    example = (hb[:2],) + ((image[:2],) if row.image else ())
    onnx_program(ExportableRow(row).eval(), example, ["history_boxes"] + (["image"] if row.image else [])).save(
        str(tmp_path / "m.onnx"))
    feeds = {"history_boxes": hb.numpy()} | ({"image": image.numpy()} if row.image else {})
    got = onnxruntime.InferenceSession(str(tmp_path / "m.onnx")).run(["boxes", "std"], feeds)
    _compare(got, row, hb, ht, ft, image)
    if row.image:
        blank = row.forecast(hb, ht, ft, torch.zeros_like(image))[0]
        assert float((row.forecast(hb, ht, ft, image)[0] - blank).abs().max()) * 1280 > 0.5


def test_example_runs_without_dronecast(trained_run, tmp_path):
    assert main(["export", str(trained_run), "--out", str(tmp_path)]) == 0
    # dronecast made unimportable: the example must need only NumPy and ONNX Runtime
    code = ("import sys, runpy; sys.modules['dronecast'] = None; sys.argv = ['run_onnx.py', sys.argv[1]]; "
            "runpy.run_path(sys.argv[0] if False else 'examples/run_onnx.py', run_name='__main__')")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "mlp-0.4.onnx")], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 12 and lines[-1].startswith("0.400 s: x1 y1 x2 y2 =")
    # the sensor and label period come from the sidecar: another camera's run, as its export would say
    described = tmp_path / "mlp-0.4.onnx.json"
    sidecar = json.loads(described.read_text())
    described.write_text(json.dumps(sidecar | {"sensor_px": [640, 512], "label_period_s": 0.04}))
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "mlp-0.4.onnx")], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 12 and lines[9].startswith("0.400 s:") and lines[-1].startswith("0.480 s:")
    first = [float(v) for v in lines[0].split("=")[1].split("(")[0].split()]
    assert 0 < first[0] < first[2] < 640 and 0 < first[1] < first[3] < 512  # around the 640×512 sensor's centre


def test_export_errors(tmp_path):
    assert main(["export", str(tmp_path / "nosuch")]) == 2
