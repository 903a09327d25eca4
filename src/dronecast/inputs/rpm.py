"""Propeller speed from the events inside a box (the estimator of Hari Prasanth et al. 2026).

A blade passing over a pixel changes its brightness once per blade pass, so the time between two
successive events of one polarity at one pixel is a multiple of the blade-pass period. Per window:

1. the events of the ``window_us`` (100 ms) before the anchor inside the box (the FIFO);
2. per pixel, its event count; the pixels with at least the ``active_percentile`` (70th) percentile
   of the counts are kept (rotor discs fire far more often than the body edge or noise);
3. per kept pixel and polarity, the intervals between successive events, histogrammed in
   ``bin_us`` (0.1 ms) bins over [0, ``bins`` · ``bin_us``) = [0, 25.6) ms;
4. the dominant period T̂: the fullest bin at or above ``min_period_us`` (shorter intervals are
   repeated events of one pass, not successive passes), refined by a parabola through it and its
   neighbours; RPM = 60 / (T̂ · ``blades``).

Everything runs in one numba pass over each window's events (no sort), batched over windows.
:func:`window_rpm` gives the RPM at each history label of forecast windows, each label estimated
once, the events read in one-second blocks per recording, recordings in parallel.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from dronecast.boxes import in_pixels, to_corners
from dronecast.datasets.fred.events import Events
from dronecast.errors import DronecastError
from dronecast.progress import progress_bar


@dataclass(frozen=True)
class RPMConfig:
    """Estimator settings (defaults: Hari Prasanth et al.'s, as issue 10 quotes them)."""

    window_us: int = 100_000  # the FIFO: events of the 100 ms before the anchor
    bin_us: int = 100  # histogram bins of 0.1 ms
    bins: int = 256  # over [0, 25.6) ms
    min_period_us: int = 1_000  # 30,000 RPM with two blades; shorter intervals are one pass's repeats
    active_percentile: float = 70.0
    blades: int = 2

    def __post_init__(self) -> None:
        if self.window_us <= 0 or self.bin_us <= 0 or self.bins < 3 or self.blades < 1:
            raise DronecastError("RPM estimator: window, bin width, bins (≥ 3) and blades must be positive")
        if not 0 <= self.min_period_us < self.bins * self.bin_us:
            raise DronecastError(f"RPM estimator: min_period_us must lie in [0, {self.bins * self.bin_us}) µs")


@numba.njit(cache=True)
def _histograms(x, y, p, t, first, last, x0, y0, x1, y1, bin_us, bins, percentile, out):
    """Interval histograms [N, bins] of windows n: events first[n]:last[n] inside [x0, x1) × [y0, y1)."""
    for n in range(first.shape[0]):
        w, h = x1[n] - x0[n], y1[n] - y0[n]
        if w <= 0 or h <= 0:
            continue
        counts = np.zeros(w * h, np.int64)
        for i in range(first[n], last[n]):
            u, v = x[i] - x0[n], y[i] - y0[n]
            if 0 <= u < w and 0 <= v < h:
                counts[v * w + u] += 1
        seen = counts[counts > 0]
        if seen.shape[0] == 0:
            continue
        threshold = np.percentile(seen, percentile)
        previous = np.full(2 * w * h, -1, np.int64)
        span = bin_us * bins
        for i in range(first[n], last[n]):
            u, v = x[i] - x0[n], y[i] - y0[n]
            if not (0 <= u < w and 0 <= v < h):
                continue
            pix = v * w + u
            if counts[pix] < threshold:
                continue
            slot = 2 * pix + (1 if p[i] else 0)
            if previous[slot] >= 0:
                interval = t[i] - previous[slot]
                if interval < span:
                    out[n, interval // bin_us] += 1
            previous[slot] = t[i]


def interval_histograms(events: Events, boxes_px: np.ndarray, anchor_t_us: np.ndarray,
                        config: RPMConfig = RPMConfig()) -> np.ndarray:
    """Histograms [N, bins] (int64) of same-pixel, same-polarity event intervals of the active pixels.

    events: one recording's, sorted by time (µs, the anchors' clock); boxes_px: [N,4] (x1, y1, x2,
    y2) in pixels; anchor_t_us: [N] window ends (events in [anchor − window_us, anchor))."""
    x, y, p = events.x, events.y, events.p
    t_us = np.asarray(events.t_us, dtype=np.int64)
    if len(t_us) > 1 and np.any(np.diff(t_us) < 0):
        raise DronecastError("RPM estimator: events must be sorted by time")
    boxes = np.asarray(boxes_px, dtype=np.float64).reshape(-1, 4)
    anchors = np.asarray(anchor_t_us, dtype=np.int64).reshape(-1)
    if len(boxes) != len(anchors):
        raise DronecastError(f"RPM estimator: {len(boxes)} boxes but {len(anchors)} anchor times")
    first = np.searchsorted(t_us, anchors - config.window_us)
    last = np.searchsorted(t_us, anchors)
    x0, y0 = np.floor(boxes[:, 0]).astype(np.int64), np.floor(boxes[:, 1]).astype(np.int64)
    x1, y1 = np.ceil(boxes[:, 2]).astype(np.int64), np.ceil(boxes[:, 3]).astype(np.int64)
    out = np.zeros((len(anchors), config.bins), dtype=np.int64)
    _histograms(np.asarray(x, np.int64), np.asarray(y, np.int64), np.asarray(p, np.int64), t_us, first, last,
                x0, y0, x1, y1, config.bin_us, config.bins, config.active_percentile, out)
    return out


def dominant_period_us(histograms: np.ndarray, config: RPMConfig = RPMConfig()) -> np.ndarray:
    """[N] blade-pass periods (µs) from histograms [N, bins]; NaN where no interval ≥ ``min_period_us``.

    The fullest bin k (from ``min_period_us`` on) is refined by the vertex of the parabola through
    bins k−1, k, k+1: T̂ = (k + ½ + δ) · bin_us, |δ| ≤ ½."""
    h = np.asarray(histograms, dtype=np.float64)
    lo = config.min_period_us // config.bin_us
    k = lo + np.argmax(h[:, lo:], axis=1)
    rows = np.arange(len(h))
    peak = h[rows, k]
    left = np.where(k > 0, h[rows, np.maximum(k - 1, 0)], 0.0)
    right = np.where(k < h.shape[1] - 1, h[rows, np.minimum(k + 1, h.shape[1] - 1)], 0.0)
    curvature = left - 2 * peak + right
    delta = np.where(curvature < 0, 0.5 * (left - right) / np.where(curvature < 0, curvature, -1.0), 0.0)
    period = (k + 0.5 + np.clip(delta, -0.5, 0.5)) * config.bin_us
    return np.where(peak > 0, period, np.nan)


def rpm_from_period(period_us: np.ndarray, blades: int = 2) -> np.ndarray:
    """RPM = 60 / (T̂ · blades), T̂ in seconds."""
    return 60.0 / (np.asarray(period_us, dtype=np.float64) * 1e-6 * blades)


def estimate_rpm(events: Events, boxes_px: np.ndarray, anchor_t_us: np.ndarray,
                 config: RPMConfig = RPMConfig()) -> np.ndarray:
    """[N] propeller RPM at each anchor from the events in its box (see the module docstring);
    NaN where the box saw no usable interval."""
    hist = interval_histograms(events, boxes_px, anchor_t_us, config)
    return rpm_from_period(dominant_period_us(hist, config), config.blades)


def label_rpm(folder: str | Path, anchor_t_us: np.ndarray, boxes: np.ndarray, config: RPMConfig = RPMConfig(),
              clock: str | int = "auto") -> np.ndarray:
    """[K] RPM of labels of one recording folder: their times [K] (µs, label clock) and normalized
    boxes [K,4] (cx, cy, w, h); the events are read in one-second blocks (memory bounded by a block)."""
    from dronecast.datasets.fred.events import RecordingEvents  # the readers load only when events are read
    from dronecast.inputs.prepare import EVENT_BLOCK_US, anchor_blocks

    events = RecordingEvents(folder, clock)
    corners = to_corners(in_pixels(np.asarray(boxes, dtype=np.float64), (events.width, events.height)))  # its sensor
    t_us = np.asarray(anchor_t_us, dtype=np.int64)
    out = np.full(len(t_us), np.nan)
    for rows in anchor_blocks(t_us, EVENT_BLOCK_US):
        ev = events.window(int(t_us[rows].min()) - config.window_us, int(t_us[rows].max()))
        out[rows] = estimate_rpm(ev, corners[rows], t_us[rows], config)
    return out


def _recording_job(job) -> tuple[int, np.ndarray]:
    rec, folder, t_us, boxes, config, clock = job
    return rec, label_rpm(folder, t_us, boxes, config, clock)


def window_rpm(folders: dict[int, Path], windows, config: RPMConfig = RPMConfig(), clock: str | int = "auto",
               workers: int | None = None, progress: bool = False) -> np.ndarray:
    """[N,S] RPM at the S history labels of each window (NaN where no interval was seen). Windows
    share labels, so each distinct (recording, track, time) is estimated once; ``folders`` maps a
    recording id to its folder (:func:`dronecast.datasets.fred.layout.find_recordings`)."""
    from dronecast.datasets.fred.events import find_event_file
    from dronecast.outputs import worker_pool

    recordings = sorted(set(windows.recording.tolist()))
    missing = [rec for rec in recordings if find_event_file(folders[rec]) is None]
    if missing:  # said before any work starts
        raise DronecastError(f"propeller RPM reads events, and recording(s) {', '.join(map(str, missing))} have no "
                             "event file (Event/events.raw, events.hdf5 or output_events.npz)", folders[missing[0]])
    n, s = windows.history_t_s.shape
    t_us = windows.anchor_t_us[:, None] + np.rint(windows.history_t_s * 1e6).astype(np.int64)
    out = np.full((n, s), np.nan)
    jobs, places = [], {}
    for rec in recordings:
        mine = np.flatnonzero(windows.recording == rec)
        keys = np.stack([np.repeat(windows.track[mine], s), t_us[mine].ravel()], 1)
        unique, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        boxes = windows.history_boxes[mine].reshape(-1, 4)[first]
        jobs.append((rec, folders[rec], unique[:, 1], boxes, config, clock))
        places[rec] = (mine, inverse.reshape(-1))
    workers = workers or min(os.cpu_count() or 1, 4, max(len(jobs), 1))
    bar = progress_bar(total=len(jobs), desc="propeller RPM", unit="rec", disable=not progress)
    pool = worker_pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        for rec, rpm in (pool.map(_recording_job, jobs) if pool else map(_recording_job, jobs)):
            mine, inverse = places[rec]
            out[mine] = rpm[inverse].reshape(len(mine), s)
            bar.update()
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
        bar.close()
    return out
