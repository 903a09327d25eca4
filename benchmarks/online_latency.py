"""Latency of the streaming forecaster: ``update`` + ``predict`` per track and step, on one CPU core.

    python benchmarks/online_latency.py [--steps 200] [--device cpu]

For 1 and 100 simultaneous tracks, each step gives every track one box (30 Hz) and then asks for
every track's forecast at 0.4 and 0.8 s in one ``predict_all`` call; the CNN-CSTR row also takes the
step's events (from a synthetic FRED recording written to a temporary folder) and cuts a CSTR
cutout per track. A step's time divided by its track count is one "track-step"; the table gives
its median and 99th percentile over the steps. Trained rows use untrained weights (the time does
not depend on them); trained rows run behind the outcome gate, as a Forecaster does by default, and
"mlp (outcome gate off)" gives what the gate costs. Targets (issue 12): p99 < 0.2 ms per track-step
for box-only rows, < 5 ms for the CNN rows including the cutout. The reference row does the CV
filter's work with filterpy (the textbook 8×8 filter per window, as ``benchmarks/kalman_throughput.py``
runs it) on the same stream.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dronecast.datasets.fred.events import RecordingEvents
from dronecast.datasets.fred.layout import find_recordings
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


def trained_row(name: str, device: str) -> TrainedRow:
    model = build_forecaster(ResidualConfig.from_name(name), FRED_PAPER_CV, STEPS_24).to(device).eval()
    calibration = Calibration(np.ones((STEPS_24, 4)), np.full((STEPS_24, 4), np.nan), 1)
    return TrainedRow(model, ScaleHead(STEPS_24).to(device).eval(), calibration, FRED_PAPER_CV, STEPS_24, device)


class FilterpyStream:
    """The reference: each track's last 13 boxes through filterpy's KalmanFilter at every forecast."""

    def __init__(self):
        self.history: dict[int, list] = {}

    def add_events(self, *events) -> None:
        pass

    def update(self, track, t_s, xyxy) -> None:
        x1, y1, x2, y2 = xyxy
        box = [(x1 + x2) / 2560, (y1 + y2) / 1440, (x2 - x1) / 1280, (y2 - y1) / 720]
        self.history.setdefault(track, []).append((t_s, box))
        del self.history[track][:-13]

    def predict_all(self, horizons_s):
        from kalman_throughput import filterpy_loop

        out = {}
        for track, h in self.history.items():
            t = torch.tensor([[x[0] - h[-1][0] for x in h]], dtype=torch.float64)
            boxes = torch.tensor([[x[1] for x in h]], dtype=torch.float64)
            out[track] = filterpy_loop(boxes, t, torch.tensor([horizons_s], dtype=torch.float64))
        return out


def run(make, tracks: int, steps: int, events: RecordingEvents | None) -> np.ndarray:
    """Seconds per track-step of ``steps`` measured steps (after 13 warm-up steps filling the histories)."""
    f = make()
    rng = np.random.default_rng(0)
    x0 = rng.uniform(100, 1100, tracks)
    y0 = rng.uniform(100, 600, tracks)
    per_step = []
    fed_us = 0
    for k in range(13 + steps):
        t_s = 1.0 + k / 30  # the synthetic recording's drone is in view from about 1 s
        t0 = time.perf_counter()
        if events is not None:
            end_us = round(t_s * 1e6) + 1
            ev = events.window(fed_us, end_us)
            f.add_events(ev.x, ev.y, ev.p, ev.t_us)
            fed_us = end_us
        for i in range(tracks):
            x, y = x0[i] + 60 * np.sin(k / 15), y0[i] + np.sin(k / 10)  # swings, stays in the frame
            f.update(i, t_s, (x, y, x + 30, y + 18))
        f.predict_all(HORIZONS_S)
        if k >= 13:
            per_step.append((time.perf_counter() - t0) / tracks)
    return np.array(per_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rows", nargs="+", help="only these rows (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_fred(Path(tmp), SynthConfig(recordings=1, duration_s=12.0, seed=1), workers=1,
                                    progress=False)
        events = RecordingEvents(next(iter(find_recordings(root).values())))
        rows = [("filterpy CV (reference)", FilterpyStream, None, 0.2), ("cv", lambda: Forecaster("cv"), None, 0.2),
                ("ca", lambda: Forecaster("ca"), None, 0.2),
                ("last_four", lambda: Forecaster("last_four"), None, 0.2)]
        for name in ("linear", "mlp", "lstm", "cnn-cstr"):
            row = trained_row(name, args.device)
            rows.append((name, lambda r=row: Forecaster.from_row(r), events if name == "cnn-cstr" else None,
                         5.0 if name.startswith("cnn") else 0.2))
            if name == "mlp":  # what the outcome gate's bookkeeping costs (it is on in every row above)
                rows.append(("mlp (outcome gate off)", lambda r=row: Forecaster.from_row(r, UNGATED), None, 0.2))
        print(f"one CPU thread (torch.set_num_threads(1)), device {args.device}; ms per track-step "
              f"(update + predict of 2 horizons), {args.steps} steps\n")
        print("| row | tracks | p50 ms | p99 ms | target p99 ms |")
        print("|---|---|---|---|---|")
        for name, make, ev, target in rows:
            if args.rows and name.split()[0] not in args.rows:
                continue
            for tracks in (1, 100):
                steps = args.steps if not name.startswith("cnn") or tracks == 1 else max(args.steps // 10, 10)
                t = run(make, tracks, steps, ev) * 1e3
                print(f"| {name} | {tracks} | {np.median(t):.3f} | {np.percentile(t, 99):.3f} | {target:g} |",
                      flush=True)


if __name__ == "__main__":
    main()
