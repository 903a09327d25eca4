"""Latency of the streaming forecaster: ``update`` + ``predict`` per track and step, on one CPU thread.

    python benchmarks/online_latency.py [--steps 200] [--rows cv mlp ...] [--device cpu]

At 1, 10 and 100 simultaneous tracks, each step gives every track one box (30 Hz) and then asks for
every track's forecast at 0.4 and 0.8 s in one ``predict_all`` call; the CNN-CSTR rows also take the
step's events (from a synthetic FRED recording written to a temporary folder) and cut a CSTR cutout
per track, the CNN-EF rows the recording's event frame ending in the step (read into memory before
the clock starts) and one EF cutout per track. A step's time divided by its track count is one
"track-step"; the table gives its median and 99th percentile over the steps. Trained rows use random
weights (the time does not depend on their values); they run behind the outcome gate, as a
Forecaster does by default, and "mlp (outcome gate off)" gives what the gate costs. Targets (issue
24, one track): p99 ≤ 0.05 ms for the filters and last-four, ≤ 0.3 ms for the box-only learned rows,
≤ 5 ms for the CNN rows with their cutout. Two references run the same stream: filterpy's
KalmanFilter (the textbook 8×8 filter per track, as ``benchmarks/kalman_throughput.py`` runs it) for
the CV filter's work, and ONNX Runtime on the exported graph of the box-only learned rows
(``dronecast export``; one thread; the graph alone: no gate, no checks). A second table gives the
cold start: in a new process, the import, the forecaster's construction (it loads the numba kernels)
and the first forecast after 13 boxes.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dronecast.boxes import normalized, to_centre_size
from dronecast.constants import HISTORY_BOXES
from dronecast.datasets.fred.events import RecordingEvents
from dronecast.datasets.fred.frames import list_event_frames, read_event_frame
from dronecast.datasets.fred.layout import find_recordings
from dronecast.datasets.root import FRED_SENSOR_PX
from dronecast.deploy.online import Forecaster, StreamConfig
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.metrics.uncertainty import Calibration
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import TrainedRow, build_forecaster
from dronecast.residual.scale import ScaleHead
from dronecast.synth.write import SynthConfig, write_synthetic_fred

HORIZONS_S = (0.4, 0.8)
UNGATED = StreamConfig(outcome_gate=False)
STEPS_24 = 24


def trained_row(name: str, device: str, image_channels: int = 64) -> TrainedRow:
    torch.manual_seed(0)
    config = dataclasses.replace(ResidualConfig.from_name(name), image_channels=image_channels)
    model = build_forecaster(config, FRED_PAPER_CV, STEPS_24).to(device).eval()
    head = getattr(model, "head", None)
    if isinstance(head, torch.nn.Sequential):  # created zero: the row would be the CV filter itself
        torch.nn.init.normal_(head[-1].weight, std=0.01)
    calibration = Calibration(np.ones((STEPS_24, 4)), np.full((STEPS_24, 4), np.nan), 1)
    return TrainedRow(model, ScaleHead(STEPS_24).to(device).eval(), calibration, FRED_PAPER_CV, STEPS_24, device)


def _normalized(xyxy) -> list[float]:
    """A tracker's corners (px of FRED's sensor) as the references take them: normalized cx, cy, w, h."""
    return normalized(to_centre_size(np.asarray(xyxy, dtype=np.float64)), FRED_SENSOR_PX).tolist()


class FilterpyStream:
    """The reference: each track's last 13 boxes through filterpy's KalmanFilter at every forecast."""

    def __init__(self):
        self.history: dict[int, list] = {}

    def add_events(self, events) -> None:
        pass

    def update(self, track, t_s, xyxy) -> None:
        self.history.setdefault(track, []).append((t_s, _normalized(xyxy)))
        del self.history[track][:-13]

    def predict_all(self, horizons_s):
        from kalman_throughput import filterpy_loop

        out = {}
        for track, h in self.history.items():
            t = torch.tensor([[x[0] - h[-1][0] for x in h]], dtype=torch.float64)
            boxes = torch.tensor([[x[1] for x in h]], dtype=torch.float64)
            out[track] = filterpy_loop(boxes, t, torch.tensor([horizons_s], dtype=torch.float64))
        return out


class OnnxStream:
    """The exported graph of a row in ONNX Runtime (one thread): each track's last 13 boxes, every
    track in one run per step; the graph forecasts the whole label grid, the asked times are picked."""

    def __init__(self, path: Path):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.history: dict[int, list] = {}

    def add_events(self, events) -> None:
        pass

    def update(self, track, t_s, xyxy) -> None:
        self.history.setdefault(track, []).append(_normalized(xyxy))
        del self.history[track][:-13]

    def predict_all(self, horizons_s):
        ids = [k for k, h in self.history.items() if len(h) == 13]
        if not ids:
            return {}
        boxes = np.array([self.history[k] for k in ids], dtype=np.float32)
        mean, std = self.session.run(["boxes", "std"], {"history_boxes": boxes})
        steps = np.rint(np.asarray(horizons_s) * 30).astype(int) - 1
        return {k: (mean[i, steps], std[i, steps]) for i, k in enumerate(ids)}


def exported(name: str, folder: Path) -> Path:
    """The ONNX file of a random-weight ``name`` row, as ``dronecast export`` writes it."""
    from dronecast.deploy.export import ExportableRow, onnx_program

    path = folder / f"{name}.onnx"
    row = ExportableRow(trained_row(name, "cpu")).eval()
    onnx_program(row, (torch.full((2, HISTORY_BOXES, 4), 0.5),), ["history_boxes"]).save(str(path))
    return path


class Frames:
    """A synthetic recording's event frames as masks in memory (read before the clock starts), by label time."""

    def __init__(self, folder: Path, until_s: float):
        t_us, paths = list_event_frames(folder)
        keep = t_us <= round(until_s * 1e6)
        self.t_us = t_us[keep].tolist()
        self.masks = [read_event_frame(path) for path, k in zip(paths, keep, strict=True) if k]


def run(make, tracks: int, steps: int, events: RecordingEvents | Frames | None) -> np.ndarray:
    """Seconds per track-step of ``steps`` measured steps (after 13 warm-up steps filling the histories);
    ``events``: the recording's events (CSTR rows) or its event frames (EF rows), given as they end."""
    f = make()
    next_frame = 0
    rng = np.random.default_rng(0)
    x0 = rng.uniform(100, 1100, tracks)
    y0 = rng.uniform(100, 600, tracks)
    per_step = []
    fed_us = 0
    for k in range(13 + steps):
        t_s = 1.0 + k / 30  # the synthetic recording's drone is in view from about 1 s
        t0 = time.perf_counter()
        if isinstance(events, Frames):
            while next_frame < len(events.t_us) and events.t_us[next_frame] <= round(t_s * 1e6):
                f.add_frame(events.t_us[next_frame], events.masks[next_frame])
                next_frame += 1
        elif events is not None:
            end_us = round(t_s * 1e6) + 1
            ev = events.window(fed_us, end_us)
            f.add_events(ev)
            fed_us = end_us
        for i in range(tracks):
            x, y = x0[i] + 60 * np.sin(k / 15), y0[i] + np.sin(k / 10)  # swings, stays in the frame
            f.update(i, t_s, (x, y, x + 30, y + 18))
        f.predict_all(HORIZONS_S)
        if k >= 13:
            per_step.append((time.perf_counter() - t0) / tracks)
    return np.array(per_step)


COLD = """
import sys, time
sys.path.insert(0, {benchmarks!r})
t0 = time.perf_counter()
from dronecast import Forecaster
t1 = time.perf_counter()
if {name!r} == "cv":
    f = Forecaster("cv")
else:
    from online_latency import trained_row
    row = trained_row({name!r}, "cpu")
    t1 = time.perf_counter()
    f = Forecaster.from_row(row)
t2 = time.perf_counter()
for k in range(13):
    f.update(1, k / 30, (600 + 2 * k, 300, 630 + 2 * k, 318))
t3 = time.perf_counter()
p = f.predict(1, [0.4, 0.8])
t4 = time.perf_counter()
print(1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t4 - t3), p.method)
"""


def cold_start(name: str) -> list[float]:
    """In a new process: ms to import dronecast's Forecaster, to build one (``name``: cv, or a row with
    random weights), and the first forecast after 13 boxes; and that forecast's method."""
    import subprocess
    import sys

    code = COLD.format(benchmarks=str(Path(__file__).resolve().parent), name=name)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return [float(v) for v in out[:3]] + [" ".join(out[3:])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rows", nargs="+", help="only these rows, by their first word (default: all)")
    parser.add_argument("--cold-runs", type=int, default=3, help="new processes per cold-start row")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_fred(Path(tmp), SynthConfig(recordings=1, duration_s=12.0, seed=1), workers=1,
                                    progress=False)
        folder = next(iter(find_recordings(root).values()))
        events = RecordingEvents(folder)
        frames = Frames(folder, 1.0 + (13 + args.steps) / 30) if not args.rows or "cnn-ef" in args.rows else None
        rows = [("filterpy CV (reference)", FilterpyStream, None, 0.05), ("cv", lambda: Forecaster("cv"), None, 0.05),
                ("ca", lambda: Forecaster("ca"), None, 0.05),
                ("last_four", lambda: Forecaster("last_four"), None, 0.05)]
        for name in ("linear", "mlp", "lstm", "transformer", "cnn-ef", "cnn-cstr"):
            if args.rows and name not in args.rows and f"onnxruntime-{name}" not in args.rows:
                continue
            row = trained_row(name, args.device)
            inputs = {"cnn-cstr": events, "cnn-ef": frames}.get(name)
            rows.append((name, lambda r=row: Forecaster.from_row(r), inputs, 5.0 if name.startswith("cnn") else 0.3))
            if name == "mlp":  # what the outcome gate's bookkeeping costs (it is on in every row above)
                rows.append(("mlp (outcome gate off)", lambda r=row: Forecaster.from_row(r, UNGATED), None, 0.3))
            if name.startswith("cnn"):  # the demo's encoder: ResNet-18 at a quarter of its width
                narrow = trained_row(name, args.device, 16)
                rows.append((f"{name} (16-channel encoder)", lambda r=narrow: Forecaster.from_row(r), inputs, 5.0))
            if not name.startswith("cnn"):  # the same graph in ONNX Runtime (a CNN row's needs its cutouts)
                path = exported(name, Path(tmp))
                rows.append((f"onnxruntime-{name} (exported graph)", lambda p=path: OnnxStream(p), None, 0.3))
        print(f"one CPU thread (torch.set_num_threads(1)), device {args.device}; ms per track-step "
              f"(update + predict of 2 horizons), {args.steps} steps\n")
        print("| row | tracks | p50 ms | p99 ms | target p99 ms (1 track) |")
        print("|---|---|---|---|---|")
        for name, make, ev, target in rows:
            if args.rows and name.split()[0] not in args.rows:
                continue
            for tracks in (1, 10, 100):
                steps = args.steps if not name.startswith("cnn") or tracks == 1 else max(args.steps // 10, 10)
                t = run(make, tracks, steps, ev) * 1e3
                print(f"| {name} | {tracks} | {np.median(t):.3f} | {np.percentile(t, 99):.3f} | "
                      f"{target:g} |", flush=True)
    if torch.cuda.is_available():
        print("\n(a GPU is here, but this table is the CPU's: the online forecaster runs box rows on the CPU)")
    else:
        print("\nno GPU here: batched tracks on a GPU not measured")
    print(f"\ncold start, new process (median of {args.cold_runs}; import includes PyTorch):\n")
    print("| forecaster | import ms | construct ms (loads the kernels) | first forecast ms | its method |")
    print("|---|---|---|---|---|")
    for name in ("cv", "mlp"):
        runs = [cold_start(name) for _ in range(args.cold_runs)]
        med = [float(np.median([r[i] for r in runs])) for i in range(3)]
        print(f"| {name} | {med[0]:.0f} | {med[1]:.0f} | {med[2]:.2f} | {runs[0][3]} |", flush=True)


if __name__ == "__main__":
    main()
