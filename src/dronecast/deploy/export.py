"""A trained row as one self-contained graph, to run without dronecast (ONNX Runtime, TorchScript).

The graph takes the run's own label grid as given (FRED's 30 Hz, or the rate of the root it trained
on): inputs ``history_boxes`` [B,13,4] (normalized cx, cy, w, h, the last box the anchor, one label
period apart) and, for CNN rows, ``image`` [B,3,64,64]
(the cutout in [0, 1]); outputs ``boxes`` [B,T,4] and ``std`` [B,T,4] at the T label periods after
the anchor. On that grid everything that depends only on the times is a constant of the graph: the
CV filter's gains (the filter then runs as the exact channel recursion, clamps included), its
predictive std (the scale head's base) and the calibration. Histories on another clock need the
Python model (:class:`dronecast.deploy.online.Forecaster` or :func:`dronecast.residual.run.predict_distribution`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
import warnings
from pathlib import Path

import torch
from torch import nn

from dronecast.errors import DronecastError
from dronecast.filters.kalman import channel_gains, channel_recursion
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.metrics.uncertainty import std_floor
from dronecast.outputs import check_output_files, json_file, write_output_files
from dronecast.residual.model import ResidualForecaster
from dronecast.residual.run import TrainedRow

FORMATS = {"onnx": ".onnx", "torchscript": ".torchscript.pt"}


class ExportableRow(nn.Module):
    """:class:`TrainedRow` on its own label grid (the run's frame: FRED's 30 Hz, or an imported root's
    rate) with the grid's constants folded in (float32)."""

    def __init__(self, row: TrainedRow):
        super().__init__()
        history_boxes = row.history_boxes
        self.model, self.head, self.image = row.model.cpu().eval(), row.head.cpu().eval(), row.image
        steps = row.horizon_steps
        period_s = row.frame.label_period_s
        history_t = (torch.arange(history_boxes, dtype=torch.float64) - (history_boxes - 1)) * period_s
        future_t = torch.arange(1, steps + 1, dtype=torch.float64) * period_s
        self.register_buffer("history_t_s", history_t.float()[None])
        self.register_buffer("future_t_s", future_t.float()[None])
        self.register_buffer("step_s", history_t.diff().float()[None])
        self.register_buffer("gains", channel_gains(history_t.diff()[None], row.kalman.log_std(), "cv").float())
        self.register_buffer("cv_std", kalman_forecast_std(history_t[None], future_t[None], row.kalman).float())
        self.register_buffer("temperature", torch.from_numpy(row.calibration.temperature[:steps]).float()[None])
        self.register_buffer("floor", std_floor(torch.zeros(1), row.frame.sensor_px).float())

    def forward(self, history_boxes: torch.Tensor, image: torch.Tensor | None = None):
        b = history_boxes.shape[0]
        ht, ft = self.history_t_s.expand(b, -1), self.future_t_s.expand(b, -1)
        if isinstance(self.model, ResidualForecaster):
            state = channel_recursion(history_boxes, self.step_s.expand(b, -1), self.gains.expand(b, -1, -1, -1))
            boxes = self.model.rollout(state, history_boxes, ht, ft, image)
        else:
            boxes = self.model(history_boxes, ht, ft, image)
        std = self.head(history_boxes, ht, boxes, self.cv_std.expand(b, -1, -1))
        return boxes, torch.maximum(std * self.temperature, self.floor)


def export_run(run: str | Path, out: str | Path, fmt: str = "onnx", force: bool = False, progress: bool = True
               ) -> Path:
    """Write a finished run's row as ``fmt`` (onnx | torchscript) to ``out`` (a file, or a folder
    for ``<row>-<horizon>.<ext>``), with ``<file>.json`` beside it saying what the inputs and
    outputs are: one set of ``export``'s output files (:func:`dronecast.outputs.write_output_files`;
    a file export did not write, a link or one of the run's own files is replaced only with
    ``force``). ``progress``: say on stderr when the ONNX export starts (it takes up to a minute on 2
    cores). Returns the model file."""
    from dronecast.residual.run import run_inputs

    if fmt not in FORMATS:
        raise DronecastError(f"unknown export format {fmt!r}; expected {' or '.join(FORMATS)}")
    if fmt == "onnx":
        try:
            import onnxscript  # noqa: F401 - torch's ONNX exporter needs it
        except ImportError:
            raise DronecastError("ONNX export needs the onnx and onnxscript packages: pip install "
                                 "'dronecast[export]'") from None
    row = TrainedRow.load(run)
    module = ExportableRow(row).eval()
    out = Path(out)
    period_s, (width, height) = row.frame.label_period_s, row.frame.sensor_px
    name = f"{row.model.config.name}-{row.horizon_steps * period_s:.1f}{FORMATS[fmt]}"
    path = out / name if out.is_dir() or not out.suffix else out
    described = path.with_name(path.name + ".json")
    check_output_files([path, described], "export", force, run_inputs(Path(run)))  # before the export's work
    example = (torch.full((2, row.history_boxes, 4), 0.5),) + ((torch.zeros(2, 3, 64, 64),) if row.image else ())
    names = ["history_boxes"] + (["image"] if row.image else [])
    if progress and fmt == "onnx":  # the one slow step (torch.jit.trace takes a second)
        print(f"export: tracing {path.name} (torch.export, then the ONNX exporter: up to a minute)", file=sys.stderr,
              flush=True)
    with torch.no_grad():
        if fmt == "onnx":
            graph = onnx_program(module, example, names)
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.jit is deprecated upstream; the format still loads
                graph = torch.jit.trace(module, example)
    write_output_files({path: lambda tmp: graph.save(str(tmp)), described: json_file({
        "row": row.model.config.name, "format": fmt, "inputs": {
            "history_boxes": f"[B,{row.history_boxes},4] float32: normalized (cx, cy, w, h) of the last "
                             f"{row.history_boxes} "
                             f"boxes, one label period ({period_s:.6f} s) apart, oldest first",
            **({"image": f"[B,3,64,64] float32 in [0, 1]: the {row.image} cutout at the last box"}
               if row.image else {})},
        "outputs": {"boxes": f"[B,{row.horizon_steps},4] float32: normalized (cx, cy, w, h) 1..{row.horizon_steps} "
                             "label periods after the last box",
                    "std": "[B,T,4] float32: calibrated standard deviation of each channel (Gaussian)"},
        "normalized": f"x / {width}, y / {height} (the sensor the row was trained on)",
        # the same facts as numbers, for a program that feeds the graph (examples/run_onnx.py)
        "sensor_px": [width, height], "label_period_s": period_s, "history_boxes": row.history_boxes,
        "horizon_steps": row.horizon_steps})}, "export", force,
        run_inputs(Path(run)))
    return path


def onnx_program(module: nn.Module, example: tuple, names: list[str]):
    """``module`` as an ONNX program (its ``save(path)`` writes the graph) with inputs ``names`` and a batch
    dimension of any size."""
    batch = torch.export.Dim("batch", min=1)
    shapes = {"history_boxes": {0: batch}} | ({"image": {0: batch}} if len(example) > 1 else {})
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the exporter logs every torchvision op it could register, and we use none
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(module, example, dynamo=True, input_names=names,
                                        output_names=["boxes", "std"], dynamic_shapes=shapes, external_data=False,
                                        verbose=False)
    finally:
        logger.setLevel(level)
    return program
