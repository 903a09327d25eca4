"""Writing a synthetic FRED root in FRED's own layout (Drive-release flavour).

For now this writes the annotation side: ``<id>/coordinates.txt`` (5 columns: time, corners, id)
and ``dataset_splits/`` (canonical and challenging lists). Boxes are the projected airframe with
label noise, clipped to the frame like FRED's, dropped while the drone is mostly out of view, with
occasional missed labels and longer gaps; some recordings have a second drone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronecast.fred.annotations import LABEL_PERIOD_S
from dronecast.synth.flight import Camera, FlightConfig, flight_boxes, simulate_flights
from dronecast.windows import WindowConfig


@dataclass(frozen=True)
class SynthConfig:
    """Size and randomness of a synthetic FRED root."""

    recordings: int = 16
    duration_s: float = 60.0
    test_fraction: float = 0.25
    second_drone_probability: float = 0.25
    label_noise_px: float = 1.0
    missed_label_probability: float = 0.01
    gap_start_probability: float = 0.002  # per label: start a 5–30 label gap
    seed: int = 0
    flight: FlightConfig = field(default_factory=FlightConfig)


def _labels(boxes_px: np.ndarray, present: np.ndarray, rng: np.random.Generator, cfg: SynthConfig,
            cam: Camera) -> np.ndarray:
    """Mask of labels kept: present, mostly visible, not missed, not inside a gap."""
    x1, y1, x2, y2 = boxes_px.T
    area = (x2 - x1) * (y2 - y1)
    inside = (np.clip(x2, 0, cam.width_px) - np.clip(x1, 0, cam.width_px)) * (
        np.clip(y2, 0, cam.height_px) - np.clip(y1, 0, cam.height_px))
    keep = present & (inside >= 0.3 * area)
    keep &= rng.random(len(keep)) >= cfg.missed_label_probability
    starts = np.flatnonzero(rng.random(len(keep)) < cfg.gap_start_probability)
    for s in starts:
        keep[s : s + rng.integers(5, 31)] = False
    return keep


def _longest_run(mask: np.ndarray) -> int:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max(initial=0))


def write_synthetic_fred(root: str | Path, cfg: SynthConfig = SynthConfig()) -> Path:
    """Write ``cfg.recordings`` recordings and the split lists under ``root``; deterministic for a seed."""
    root = Path(root)
    cam = Camera()
    rng = np.random.default_rng(cfg.seed)
    n_labels = int(cfg.duration_s / LABEL_PERIOD_S)
    label_t = np.arange(n_labels) * LABEL_PERIOD_S
    flights = simulate_flights(2 * cfg.recordings, cfg.duration_s, rng, cfg.flight, cam)
    sample = np.minimum(np.round(label_t / cfg.flight.step_s).astype(int), len(flights.t_s) - 1)
    boxes = flight_boxes(flights, cfg.flight, cam)[:, sample]
    for rec in range(cfg.recordings):
        lines = []
        for drone in (0, 1):
            present = np.ones(n_labels, dtype=bool)
            if drone == 1:
                if rng.random() >= cfg.second_drone_probability:
                    continue
                first = rng.integers(0, n_labels // 2)
                present[:first] = False  # the second drone enters later and stays a third or more
                present[first + rng.integers(n_labels // 3, n_labels // 2) :] = False
            b_px = boxes[2 * rec + drone] + rng.normal(0.0, cfg.label_noise_px, (n_labels, 4))
            b_px[:, 2:] = np.maximum(b_px[:, 2:], b_px[:, :2] + 1.0)
            keep = _labels(b_px, present, rng, cfg, cam)
            if _longest_run(keep) < WindowConfig().length:
                continue  # a drone seen too briefly to give a window is left out, as FRED's labels do
            clipped = np.clip(b_px, 0, [cam.width_px, cam.height_px] * 2)
            for k in np.flatnonzero(keep):
                x1, y1, x2, y2 = clipped[k]
                lines.append((k, drone, f"{label_t[k]:.6f}: {x1:.3f}, {y1:.3f}, {x2:.3f}, {y2:.3f}, {drone + 1}.0"))
        lines.sort()
        folder = root / str(rec)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "coordinates.txt").write_text("".join(line + "\n" for *_, line in lines))
    _write_splits(root, cfg.recordings, cfg.test_fraction, rng)
    return root


def _write_splits(root: Path, n: int, test_fraction: float, rng: np.random.Generator) -> None:
    n_test = max(1, int(round(test_fraction * n)))
    for name, files in (("canonical", ("train_split.txt", "test_split.txt")),
                        ("challenging", ("challenging_train_split.txt", "challenging_test_split.txt"))):
        order = rng.permutation(n)
        test, train = sorted(order[:n_test].tolist()), sorted(order[n_test:].tolist())
        folder = root / "dataset_splits" / name
        folder.mkdir(parents=True, exist_ok=True)
        for fname, ids in zip(files, (train, test), strict=True):
            (folder / fname).write_text("\n".join(f"{i}/" for i in ids) + "\n")
