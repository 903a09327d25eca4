"""The propeller RPM estimator against synthetic ground truth, and its throughput; prints Markdown.

    python benchmarks/rpm_estimator.py [--data ROOT] [--recordings 4] [--seconds 20] [--repeats 5]

Without ``--data`` it writes a synthetic FRED (events included) to a temporary folder. Every label
with 100 ms of events before it is estimated from the events in its box and compared with the
rotor speeds the simulator used there (``rotor_rpm.txt``): the relative error to the nearest of the
four rotors and to their mean. Throughput, one thread: the estimator on events already in memory,
and ``window_rpm`` from the event file (decoding included, one worker), both in windows per second.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numba
import numpy as np

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.events import read_recording_events
from dronecast.datasets.fred.layout import find_recordings
from dronecast.inputs.rpm import estimate_rpm, window_rpm
from dronecast.synth.truth import read_rotor_rpm
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import recording_windows
from timing import median_time


def label_truth(folder: Path, t_us: np.ndarray, track: np.ndarray) -> np.ndarray:
    """[K,4] simulator RPM of the labels (t_us, track) of a recording."""
    truth = read_rotor_rpm(folder)
    rows = {(round(t * 1e6), d): rpm for d, (times, rpms) in truth.items() for t, rpm in zip(times, rpms, strict=True)}
    return np.array([rows[(int(t), int(d))] for t, d in zip(t_us, track, strict=True)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a synthetic FRED root (default: write one)")
    parser.add_argument("--recordings", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    numba.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or write_synthetic_fred(Path(tmp) / "synth", SynthConfig(recordings=args.recordings,
                                                                                  duration_s=args.seconds))
        folders = find_recordings(root)
        nearest, to_mean, found, speeds = [], [], [], []
        for _, folder in sorted(folders.items()):
            labels = read_coordinates(folder / "coordinates.txt")
            keep = labels.t_us >= 100_000
            events = read_recording_events(folder)
            boxes, t_us = labels.boxes_px[keep], labels.t_us[keep]
            est = estimate_rpm(events, boxes, t_us)
            true = label_truth(folder, t_us, labels.track_id[keep])
            found.append(np.isfinite(est))
            nearest.append(np.min(np.abs(est[:, None] / true - 1), 1))
            to_mean.append(np.abs(est / true.mean(1) - 1))
            seconds = median_time(lambda e=events, b=boxes, t=t_us: estimate_rpm(e, b, t),
                                  args.repeats)
            speeds.append((len(t_us), seconds))
        nearest, to_mean, found = (np.concatenate(x) for x in (nearest, to_mean, found))
        windows, _ = recording_windows(folders)
        end_to_end = median_time(lambda: window_rpm(folders, windows, workers=1), max(1, args.repeats // 2))
    labels_n = sum(n for n, _ in speeds)
    print(f"## Error against the simulator's rotor speeds ({labels_n} labels, {len(folders)} recordings)\n")
    print("| error | median | p90 | p99 | share > 10 % |\n|---|---|---|---|---|")
    for name, err in (("to the nearest rotor", nearest), ("to the mean of the four", to_mean)):
        e = err[np.isfinite(err)]
        print(f"| {name} | {np.median(e):.2%} | {np.percentile(e, 90):.2%} | {np.percentile(e, 99):.2%} | "
              f"{np.mean(e > 0.1):.2%} |")
    print(f"\nNo estimate (no interval ≥ 1 ms in the box): {1 - found.mean():.2%} of labels.\n")
    print("## Throughput, one thread (median of the repeats)\n")
    print("| path | windows | windows/s |\n|---|---|---|")
    print(f"| estimator, events in memory | {labels_n} | {labels_n / sum(s for _, s in speeds):,.0f} |")
    print(f"| window_rpm from the event files (13 labels a window, each once) | {len(windows)} | "
          f"{len(windows) / end_to_end:,.0f} |")


if __name__ == "__main__":
    main()
