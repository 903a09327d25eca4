"""Cost of one ``Forecaster.update`` against the number of live tracks, on one CPU core.

    python benchmarks/forecaster_updates.py [--runs 5] [--blocks 40]

Each step of a 30 Hz stream gives every live track one box (a drone swinging left and right), the
tracks' boxes spread over the step: each update has its own time, so each one moves the stream
clock. Tracks come and go: each step, each track ends with probability ``--churn`` and a new one
takes its place, so silent tracks are being dropped all along (a second after their last box).
After 13 warm-up steps (full histories) the stream is timed in blocks of at least 1000 updates
(whole steps), for at least 40 steps (past ``drop_after_s``); a block's CPU time (of this process:
other work on a shared machine does not count) divided by its updates is one update's cost. The
table gives the median over a run's blocks, then the median (and the range) over ``--runs`` runs.
Target (issue: a forecaster one input cannot poison): at most 20 µs per update at 10k tracks.

The second table: one tracker frame of N boxes given by ``update_frame`` against N ``update`` calls,
two forecasters fed the same frames in one process, taking turns going first; µs of CPU per frame,
median over a run's frames, then over the runs.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from dronecast.deploy.online import Forecaster

TRACK_COUNTS = (1, 100, 10_000)
TARGET_US = 20.0
WARM_UP_STEPS = 13
MIN_BLOCK_UPDATES = 1000  # the timer's own cost is lost in a block this long
MIN_TIMED_STEPS = 40  # 1.3 s of stream: tracks that ended are dropped within it


def run(tracks: int, blocks: int, churn: float, seed: int) -> float:
    """Median µs per update over the timed blocks of a stream of ``tracks`` live tracks."""
    f = Forecaster("cv")
    rng = np.random.default_rng(seed)
    ids = list(range(tracks))
    x0 = rng.uniform(100, 1100, tracks)
    y0 = rng.uniform(100, 600, tracks)
    next_id = tracks
    steps_per_block = math.ceil(MIN_BLOCK_UPDATES / tracks)
    blocks = max(blocks, math.ceil(MIN_TIMED_STEPS / steps_per_block))
    block_us, k = [], 0  # k: the step
    for block in range(-1, blocks):  # block −1: the warm-up, not timed
        updates = []  # (track, t_s, box) of the block's steps, built before the clock starts
        for _ in range(WARM_UP_STEPS if block < 0 else steps_per_block):
            t_s = ((k + np.arange(tracks) / tracks) / 30).tolist()
            x = (x0 + 80 * np.sin(k / 60)).tolist()  # stays in the frame however long the run
            updates += [(ids[i], t_s[i], (x[i], y0[i], x[i] + 30, y0[i] + 18)) for i in range(tracks)]
            for i in np.flatnonzero(rng.random(tracks) < churn):  # this track ends; a new one starts next step
                ids[i], next_id = next_id, next_id + 1
            k += 1
        t0 = time.process_time()
        for track, t, box in updates:
            f.update(track, t, box)
        if block >= 0:
            block_us.append((time.process_time() - t0) / len(updates) * 1e6)
    return float(np.median(block_us))


FRAME_SIZES = (1, 2, 4, 8, 32, 100, 1000)
FRAMES = 280


def _timed(call, *args) -> float:
    t0 = time.process_time()
    call(*args)
    return time.process_time() - t0


def _updates(forecaster: Forecaster, rows: list) -> None:
    for track, t_s, box in rows:
        forecaster.update(track, t_s, box)


def frame_costs(boxes: int, seed: int) -> tuple[float, float]:
    """Median µs of CPU per frame of ``boxes`` tracks: (update_frame, the same frame by update calls)."""
    rng = np.random.default_rng(seed)
    by_frame, by_box = Forecaster("cv"), Forecaster("cv")
    ids = np.arange(boxes)
    x0, y0 = rng.uniform(100, 1100, boxes), rng.uniform(100, 600, boxes)
    frame_us, box_us = [], []
    for k in range(WARM_UP_STEPS + FRAMES):
        t_s = k / 30
        x = x0 + 80 * np.sin(k / 60)
        frame = np.stack([x, y0, x + 30, y0 + 18], axis=1)
        rows = [(i, t_s, tuple(b)) for i, b in zip(ids.tolist(), frame.tolist(), strict=True)]
        if k % 2:  # taking turns going first
            frame_s = _timed(by_frame.update_frame, t_s, ids, frame)
            box_s = _timed(_updates, by_box, rows)
        else:
            box_s = _timed(_updates, by_box, rows)
            frame_s = _timed(by_frame.update_frame, t_s, ids, frame)
        if k >= WARM_UP_STEPS:
            frame_us.append(frame_s * 1e6)
            box_us.append(box_s * 1e6)
    return float(np.median(frame_us)), float(np.median(box_us))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--blocks", type=int, default=20, help="timed blocks per run (more where 40 steps need it)")
    parser.add_argument("--churn", type=float, default=0.01, help="chance per step that a track ends")
    args = parser.parse_args()
    print(f"µs of CPU per Forecaster('cv').update, 30 Hz stream, churn {args.churn:g} per step; median over a run's "
          f"blocks, then over {args.runs} runs\n")
    print("| live tracks | µs per update (median of runs) | runs' range µs | target µs |")
    print("|---|---|---|---|")
    for tracks in TRACK_COUNTS:
        runs = [run(tracks, args.blocks, args.churn, seed) for seed in range(args.runs)]
        print(f"| {tracks} | {np.median(runs):.1f} | {min(runs):.1f} – {max(runs):.1f} | {TARGET_US:g} |", flush=True)
    print(f"\nµs of CPU per tracker frame of N boxes, cv, {FRAMES} frames; median over frames, then over "
          f"{args.runs} runs\n")
    print("| boxes per frame | update_frame µs | N update calls µs | ratio |")
    print("|---|---|---|---|")
    for boxes in FRAME_SIZES:
        costs = np.array([frame_costs(boxes, seed) for seed in range(args.runs)])
        frame_us, box_us = np.median(costs, axis=0)
        print(f"| {boxes} | {frame_us:.1f} | {box_us:.1f} | {frame_us / box_us:.2f}× |", flush=True)


if __name__ == "__main__":
    main()
