"""Time to build the windows of a FRED-sized annotation set; prints a Markdown table.

    python benchmarks/windows_build.py [--recordings 231]

The FRED root is made of the real annotations of shared/fred-sample (recordings 0 and 132, in turn)
copied to 231 recording folders, the size of FRED (about 510k annotation lines).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from dronecast.fred.annotations import read_coordinates
from dronecast.fred.layout import find_recordings
from dronecast.windows import recording_windows

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=231)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for rec in range(args.recordings):
            (root / str(rec)).mkdir()
            source = SAMPLE / "recordings" / ("0" if rec % 2 == 0 else "132") / "coordinates.txt"
            shutil.copy(source, root / str(rec) / "coordinates.txt")
        folders = find_recordings(root)
        lines = sum(len(read_coordinates(f / "coordinates.txt")) for f in folders.values())
        times, count = [], 0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            windows, _ = recording_windows(folders)
            times.append(time.perf_counter() - t0)
            count = len(windows)
    sec = statistics.median(times)
    print(f"| recordings | annotation lines | windows | seconds (median of {args.repeats}) | lines/s |")
    print("|---|---|---|---|---|")
    print(f"| {args.recordings} | {lines:,} | {count:,} | {sec:.2f} | {lines / sec:,.0f} |")


if __name__ == "__main__":
    main()
