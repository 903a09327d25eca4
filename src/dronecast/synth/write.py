"""Writing a synthetic FRED root in FRED's own layout (Drive-release flavour; docs/protocol.md, Synthetic FRED).

Per recording: ``coordinates.txt`` (5 columns: time, corners, id), ``Event/events.raw`` (EVT3 on a
sensor clock shifted by a non-zero ``ts_shift_us``) with ``events.raw.tmp_index``,
``Event/Frames/Video_<id>_frame_<t_us>.png`` (33.333 ms of events in FRED's palette, named by the
label time that ends the accumulation), ``Event_YOLO/Video_<id>_frame_<t_us>.txt`` and
``rotor_rpm.txt`` (ground truth, ours: :mod:`dronecast.synth.truth`); then
``dataset_splits/`` and ``dronecast_synthetic.json`` (the generator settings; reports read it to say
"synthetic FRED"). Boxes are the projected airframe with label noise, clipped to the frame like
FRED's, dropped while the drone is mostly out of view, with occasional missed labels and longer
gaps; some recordings have a second drone. Recordings are written in parallel; the output depends
only on the seed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronecast.boxes import normalized, to_centre_size
from dronecast.configs import SensorConfig
from dronecast.constants import (
    FRAME_PERIOD_US,
    LABEL_PERIOD_S,
    SYNTH_MAX_SECONDS,
    SYNTH_MIN_SECONDS,
    SYNTH_RECORDINGS,
    SYNTH_SECONDS,
)
from dronecast.datasets.fred.evt3 import INDEX_RECORD, encode_evt3
from dronecast.datasets.fred.frames import write_event_frame
from dronecast.datasets.root import SYNTHETIC_MARKER
from dronecast.errors import DronecastError
from dronecast.outputs import output_folder, worker_pool
from dronecast.progress import progress_bar
from dronecast.synth.flight import Camera, Flight, FlightConfig, flight_boxes, simulate_flights
from dronecast.synth.sensor import recording_events, rotor_rpm
from dronecast.synth.truth import ROTOR_RPM_FILE, rotor_rpm_line
from dronecast.windows import WindowConfig

INDEX_PERIOD_US = 10_000


@dataclass(frozen=True)
class SynthConfig:
    """Size and randomness of a synthetic FRED root."""

    recordings: int = SYNTH_RECORDINGS
    duration_s: float = SYNTH_SECONDS
    test_fraction: float = 0.25
    second_drone_probability: float = 0.25
    label_noise_px: float = 3.05  # independent per corner and label
    label_drift_px: float = 0.365  # corner error that persists over a few labels, as a semi-automatic
    label_drift_time_s: float = 0.15  # labelling tool's box lags and overshoots (Ornstein–Uhlenbeck)
    label_grids_px: tuple[int, ...] = (1, 7)  # per recording: labels on a 1 px grid, or a coarser one (FRED's
    label_grid_weights: tuple[float, ...] = (0.56, 0.44)  # recording 0 moves its corners in 7 px steps)
    missed_label_probability: float = 0.01
    gap_start_probability: float = 0.002  # per label: start a 5–30 label gap
    events: bool = True  # write Event/ and Event_YOLO/ (False: annotations only)
    seed: int = 0
    flight: FlightConfig = field(default_factory=FlightConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        if self.recordings < 1:
            raise DronecastError(f"a synthetic FRED needs at least 1 recording, got {self.recordings}")
        if not SYNTH_MIN_SECONDS <= self.duration_s <= SYNTH_MAX_SECONDS:  # NaN fails too
            raise DronecastError(f"seconds per synthetic recording must be {SYNTH_MIN_SECONDS:g} to "
                                 f"{SYNTH_MAX_SECONDS:g} (one window is {WindowConfig().length} labels), got "
                                 f"{self.duration_s:g}")
        if not (np.isfinite(self.sensor.noise_rate_hz) and self.sensor.noise_rate_hz >= 0):
            raise DronecastError("the background event rate must be finite and ≥ 0 Hz, got "
                                 f"{self.sensor.noise_rate_hz:g}")
        if self.seed < 0:  # numpy's seed sequences take none
            raise DronecastError(f"the seed must be a whole number ≥ 0, got {self.seed}")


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


def _drift(n_labels: int, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """[n,4] corner errors (px) correlated over ``label_drift_time_s``, stationary with std ``label_drift_px``."""
    decay = np.exp(-LABEL_PERIOD_S / cfg.label_drift_time_s)
    shocks = rng.normal(0.0, cfg.label_drift_px * np.sqrt(1 - decay**2), (n_labels, 4))
    shocks[0] = rng.normal(0.0, cfg.label_drift_px, 4)
    out = np.empty_like(shocks)
    out[0] = shocks[0]
    for k in range(1, n_labels):
        out[k] = decay * out[k - 1] + shocks[k]
    return out


def _longest_run(mask: np.ndarray) -> int:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max(initial=0))


def _write_recording(folder: Path, rec: int, flight: Flight, cfg: SynthConfig, seed: np.random.SeedSequence) -> None:
    """One recording folder from its two simulated flights (the second used only when present)."""
    cam = Camera()
    rng = np.random.default_rng(seed)
    n_labels = int(cfg.duration_s / LABEL_PERIOD_S)
    label_t = np.arange(n_labels) * LABEL_PERIOD_S
    label_us = np.round(label_t * 1e6).astype(np.int64)
    sample = np.minimum(np.round(label_t / cfg.flight.step_s).astype(int), len(flight.t_s) - 1)
    boxes = flight_boxes(flight, cfg.flight, cam)[:, sample]
    lines, drones, yolo, rpm_lines = [], [], {}, []
    weights = np.asarray(cfg.label_grid_weights, dtype=np.float64)
    grid = float(cfg.label_grids_px[rng.choice(len(weights), p=weights / weights.sum())])
    for drone in (0, 1):
        present = np.ones(n_labels, dtype=bool)
        if drone == 1:
            if rng.random() >= cfg.second_drone_probability:
                continue
            first = rng.integers(0, n_labels // 2)
            present[:first] = False  # the second drone enters later and stays a third or more
            present[first + rng.integers(n_labels // 3, n_labels // 2) :] = False
        steps_present = np.zeros(len(flight.t_s), dtype=bool)
        on = np.flatnonzero(present)
        steps_present[sample[on[0]] : sample[on[-1]] + 1] = True
        drones.append((flight, drone, steps_present))
        # an annotator's corners: noisy, then on the recording's pixel grid (each corner on its own)
        error = rng.normal(0.0, cfg.label_noise_px, (n_labels, 4)) + _drift(n_labels, cfg, rng)
        b_px = np.round((boxes[drone] + error) / grid) * grid
        b_px[:, 2:] = np.maximum(b_px[:, 2:], b_px[:, :2] + grid)
        keep = _labels(b_px, present, rng, cfg, cam)
        if _longest_run(keep) < WindowConfig().length:
            continue  # a drone seen too briefly to give a window is left out, as FRED's labels do
        clipped = np.clip(b_px, 0, [cam.width_px, cam.height_px] * 2)
        yolo_boxes = normalized(to_centre_size(clipped), (cam.width_px, cam.height_px))
        for k in np.flatnonzero(keep):
            x1, y1, x2, y2 = clipped[k]
            lines.append((k, drone, f"{label_t[k]:.6f}: {x1:.3f}, {y1:.3f}, {x2:.3f}, {y2:.3f}, {drone + 1}.0"))
            yolo.setdefault(int(label_us[k]), []).append("0 " + " ".join(f"{v:.6f}" for v in yolo_boxes[k]))
            step = sample[k]
            rpm = rotor_rpm(flight.acc_m_s2[drone, step, 1], flight.tilt_rad[drone, step, 0],
                            flight.tilt_rad[drone, step, 1], cfg.sensor.hover_rpm)
            rpm_lines.append((k, drone, rotor_rpm_line(label_t[k], rpm, drone + 1)))
    lines.sort()
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "coordinates.txt").write_text("".join(line + "\n" for *_, line in lines))
    if cfg.events:
        (folder / ROTOR_RPM_FILE).write_text("".join(line + "\n" for *_, line in sorted(rpm_lines)))
        _write_events(folder, rec, drones, yolo, cfg, rng, cam)


def _write_events(folder: Path, rec: int, drones, yolo: dict, cfg: SynthConfig, rng: np.random.Generator,
                  cam: Camera) -> None:
    x, y, p, t = recording_events(drones, cfg.duration_s, rng, cfg.sensor, cfg.flight, cam)
    shift = int(rng.integers(64, 512)) * 4096  # sensor clock = label clock + shift, as in FRED
    event_dir = folder / "Event"
    (event_dir / "Frames").mkdir(parents=True, exist_ok=True)
    raw, word_of_event, header_bytes = encode_evt3(x, y, p, t + shift, with_offsets=True)
    (event_dir / "events.raw").write_bytes(raw)
    marks = np.arange(shift, shift + int(cfg.duration_s * 1e6), INDEX_PERIOD_US)
    first = np.searchsorted(t + shift, marks)
    records = np.zeros(len(marks), dtype=INDEX_RECORD)
    records["t_us"] = marks
    records["offset"] = header_bytes + 2 * np.append(word_of_event, len(raw) // 2)[first]
    records["count"] = first
    (event_dir / "events.raw.tmp_index").write_bytes(f"% ts_shift_us {shift}\n% end\n".encode() + records.tobytes())
    # frames: the polarity of each pixel's last event in the 33.333 ms before the frame time
    bounds = np.searchsorted(t, np.arange(0, int(cfg.duration_s * 1e6) + 1, FRAME_PERIOD_US))
    yolo_dir = folder / "Event_YOLO"
    yolo_dir.mkdir(exist_ok=True)
    image = np.zeros((cam.height_px, cam.width_px), dtype=np.uint8)
    for k in range(1, len(bounds)):
        a, b = bounds[k - 1], bounds[k]
        image[:] = 0
        image[y[a:b], x[a:b]] = p[a:b] + 1  # later events overwrite earlier ones
        write_event_frame(event_dir / "Frames" / f"Video_{rec}_frame_{k * FRAME_PERIOD_US}.png", image)
    for t_us, rows in yolo.items():
        (yolo_dir / f"Video_{rec}_frame_{t_us}.txt").write_text("\n".join(rows) + "\n")


def write_synthetic_fred(root: str | Path, cfg: SynthConfig = SynthConfig(), workers: int | None = None,
                         progress: bool = False, force: bool = False) -> Path:
    """Write ``cfg.recordings`` recordings and the split lists under ``root``; deterministic for a seed.
    ``root`` must be new, empty or an earlier ``synth``'s: an existing dataset is never written into
    (``force``: replace what synth writes there, keeping other files)."""
    root = Path(root)
    owned = [str(r) for r in range(cfg.recordings)] + ["dataset_splits", SYNTHETIC_MARKER]
    with output_folder(root, "synth", owned, force, signature=SYNTHETIC_MARKER):
        return _write_root(root, cfg, workers, progress)


def _write_root(root: Path, cfg: SynthConfig, workers: int | None, progress: bool) -> Path:
    seeds = np.random.SeedSequence(cfg.seed).spawn(cfg.recordings + 2)
    flights = simulate_flights(2 * cfg.recordings, cfg.duration_s, np.random.default_rng(seeds[0]), cfg.flight)
    per_recording = [Flight(flights.t_s, *(a[2 * r : 2 * r + 2] for a in (flights.pos_m, flights.vel_m_s,
                                                                        flights.acc_m_s2, flights.tilt_rad)))
                     for r in range(cfg.recordings)]
    jobs = [(root / str(r), r, per_recording[r], cfg, seeds[r + 2]) for r in range(cfg.recordings)]
    workers = workers or min(os.cpu_count() or 1, cfg.recordings, 4)
    bar = progress_bar(total=len(jobs), desc="synthetic recordings", disable=not progress)
    if workers > 1 and cfg.events:
        with worker_pool(workers) as pool:
            for _ in pool.map(_write_job, jobs):
                bar.update()
    else:
        for job in jobs:
            _write_job(job)
            bar.update()
    bar.close()
    _write_splits(root, cfg.recordings, cfg.test_fraction, np.random.default_rng(seeds[1]))
    marker = {"generator": "dronecast synth", "recordings": cfg.recordings, "duration_s": cfg.duration_s,
              "seed": cfg.seed, "events": cfg.events}
    (root / SYNTHETIC_MARKER).write_text(json.dumps(marker, indent=2) + "\n")
    return root


def _write_job(job) -> None:
    _write_recording(*job)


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
