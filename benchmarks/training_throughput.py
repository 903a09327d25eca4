"""Training throughput of the residual models (windows/s): data loading alone, the model step
alone, and the two together, so it is visible which limits. Prints a Markdown table.

    python benchmarks/training_throughput.py [--device cpu|cuda] [--batches 20]

Data: a small synthetic FRED prepared with CSTR inputs (memory-mapped uint8 cutouts), batch 128.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from dronecast.filters.params import FRED_PAPER_CV
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.residual.data import batches, load_split
from dronecast.residual.model import ResidualConfig, ResidualForecaster
from dronecast.synth.write import SynthConfig, write_synthetic_fred


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batches", type=int, default=20)
    args = parser.parse_args()
    device = torch.device(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_fred(Path(tmp) / "synth", SynthConfig(recordings=4, duration_s=30.0, seed=1))
        prepare(root, Path(tmp) / "prepared" / "train", PrepareConfig(part="train-all", inputs=("cstr",)),
                progress=False)
        cpu = f"CPU, {torch.get_num_threads()} threads"
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu
        print(f"device: {name}; batch 128; {args.batches} batches each\n")
        print("| model | data loading (windows/s) | model step (windows/s) | both (windows/s) | limited by |")
        print("|---|---|---|---|---|")
        for row in ("mlp", "cnn-cstr"):
            cfg = ResidualConfig.from_name(row)
            data = load_split(cfg, "train", 24, prepared=Path(tmp) / "prepared")
            index = list(batches(len(data), 128, seed=0, epoch=0))[: args.batches]
            t0 = time.perf_counter()
            loaded = [data.batch(i, device) for i in index]
            load_rate = sum(len(i) for i in index) / (time.perf_counter() - t0)
            torch.manual_seed(0)
            model = ResidualForecaster(cfg, FRED_PAPER_CV).to(device)
            opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)

            def step(b, model=model, opt=opt):
                loss = torch.nn.functional.smooth_l1_loss(
                    model(b["history_boxes"], b["history_t_s"], b["future_t_s"], b.get("image")), b["future_boxes"])
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                opt.step()

            step(loaded[0])  # warm-up
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for b in loaded:
                step(b)
            if device.type == "cuda":
                torch.cuda.synchronize()
            step_rate = sum(len(i) for i in index) / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            for i in index:
                step(data.batch(i, device))
            if device.type == "cuda":
                torch.cuda.synchronize()
            both = sum(len(i) for i in index) / (time.perf_counter() - t0)
            limit = "data loading" if load_rate < step_rate else "model step"
            print(f"| {row} | {load_rate:,.0f} | {step_rate:,.0f} | {both:,.0f} | {limit} |")
            del loaded


if __name__ == "__main__":
    main()
