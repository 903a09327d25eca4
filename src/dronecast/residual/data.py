"""Training and evaluation data for the residual models: windows, and event cutouts when needed.

Box-only models (``linear``, ``mlp``) read windows straight from a FRED root's annotations; event
models read a folder prepared by ``dronecast prepare``, whose uint8 cutouts stay memory-mapped and
are gathered batch by batch.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dronecast.errors import DronecastError
from dronecast.inputs.store import open_prepared
from dronecast.residual.model import ResidualConfig
from dronecast.subsets import subset_mask
from dronecast.windows import SplitConfig, Windows, split_windows


@dataclass
class ForecastData:
    """Windows cut to the training horizon, and the [N,3,64,64] uint8 cutouts of the model's input."""

    windows: Windows
    images: np.ndarray | None = None
    image_rows: np.ndarray | None = None  # row of each window in ``images`` (a subset of a store)

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, index: np.ndarray, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """Tensors (float32) of the windows at ``index``: history_boxes, history_t_s, future_t_s,
        future_boxes and, when present, image (cutouts scaled to [0, 1])."""
        index = np.sort(index)  # memory-mapped reads in file order
        w = self.windows
        out = {name: torch.from_numpy(np.ascontiguousarray(getattr(w, name)[index], dtype=np.float32)).to(device)
               for name in ("history_boxes", "history_t_s", "future_t_s", "future_boxes")}
        if self.images is not None:
            rows = index if self.image_rows is None else self.image_rows[index]
            out["image"] = torch.from_numpy(np.asarray(self.images[rows])).to(device).float().div_(255.0)
        return out


def batches(n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> Iterator[np.ndarray]:
    """Shuffled index batches of one epoch, the same for a given (seed, epoch) wherever training
    resumes. Under DDP each rank takes every world-th window of the permutation, cut to a multiple of
    ``world`` (as ``DistributedSampler(drop_last=True)`` does): every rank runs the same number of
    steps, so no rank waits in an all-reduce that the others never reach."""
    per_rank = n // world
    order = np.random.default_rng([seed, epoch]).permutation(n)[: per_rank * world][rank::world]
    for start in range(0, len(order), batch_size):
        yield order[start : start + batch_size]


def load_split(
    config: ResidualConfig, part: str, horizon_steps: int, data: str | Path | None = None,
    prepared: str | Path | None = None, split: SplitConfig = SplitConfig(), subset: str | Path | None = None,
) -> ForecastData:
    """One part (train, train-eval, test) from a FRED root (``data``) or prepared folders
    (``prepared``/<part>, each written by ``dronecast prepare --split <part>``), optionally only the
    windows of a subset file (``dronecast decorrelate``)."""
    if prepared is not None:
        return _load_prepared(config, part, horizon_steps, Path(prepared) / part, split, subset)
    if data is None:
        raise DronecastError("give a FRED root (--data) or prepared inputs (--prepared)")
    if config.image is not None:
        raise DronecastError(f"model {config.name} needs event inputs: run 'dronecast prepare' for train, "
                             "train-eval and test, then pass --prepared")
    windows, _ = split_windows(data, part, split)
    if subset is not None:
        windows = windows.take(subset_mask(subset, windows, data, split.split, part))
    return ForecastData(windows.horizon(horizon_steps))


def _load_prepared(config: ResidualConfig, part: str, horizon_steps: int, folder: Path, split: SplitConfig,
                   subset: str | Path | None) -> ForecastData:
    """A prepared store's windows that have their event inputs (every model reads the same ones, so
    that rows are scored alike), within ``subset`` when given; the others are counted and said."""
    store = open_prepared(folder)
    if config.image is not None and config.image not in store.inputs:
        raise DronecastError(f"model {config.name} needs {config.image} inputs; this folder has "
                             f"{', '.join(store.inputs) or 'none'}: run 'dronecast prepare --inputs "
                             f"{config.image}'", folder)
    images = store.inputs[config.image] if config.image is not None else None
    windows = store.windows.horizon(horizon_steps)
    # the subset is matched against every window of the store, then windows without inputs are dropped
    wanted = np.ones(len(windows), dtype=bool) if subset is None else \
        subset_mask(subset, store.windows, store.manifest["root"], split.split, part)
    keep = wanted & store.has_events
    if keep.sum() < wanted.sum():
        missing = sorted(set(store.windows.recording[wanted & ~store.has_events].tolist()))
        print(f"dronecast: {folder}: skipping {int(wanted.sum() - keep.sum())} of {int(wanted.sum())} windows that "
              f"have no event inputs (recording(s) {', '.join(map(str, missing))}: no event file or frame)",
              file=sys.stderr)
    if keep.all():
        return ForecastData(windows, images)
    rows = np.flatnonzero(keep)
    return ForecastData(windows.take(rows), images, rows)


def predict(model: torch.nn.Module, data: ForecastData, device: str = "cpu", batch_size: int = 1024) -> torch.Tensor:
    """Forecast boxes [N,T,4] (float32, CPU) for all windows of ``data``, in order."""
    model.eval()
    out = []
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            b = data.batch(torch.arange(start, min(start + batch_size, len(data))).numpy(), device)
            out.append(model(b["history_boxes"], b["history_t_s"], b["future_t_s"], b.get("image")).cpu())
    return torch.cat(out) if out else torch.zeros(0, data.windows.future_steps, 4)
