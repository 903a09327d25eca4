"""Time and memory of building windows; prints two Markdown tables.

    python benchmarks/windows_build.py [--recordings 231] [--memory-mb 100] [--memory-recordings 4]
                                       [--memory-repeats 3]

Time: a FRED root made of the real annotations of shared/fred-sample (recordings 0 and 132, in
turn) copied to 231 recording folders, the size of FRED (about 510k annotation lines).

Memory: ``--memory-mb`` of synthetic annotations in FRED's format (5 columns, time-sorted, two
drones a recording with gaps; half the recordings with short corners like FRED's recording 0, half
with long float32 decimals like its recording 132), written to a temporary FRED root with split
lists. Each case runs in a fresh process (``--memory-repeats`` times; the table gives the medians)
and reports its peak resident memory (VmHWM, Linux) above that of the process once the imports are
done, over the bytes of the annotation files it reads:

- parse: parsing the largest file (read_coordinates; files are parsed one at a time);
- full: the uncapped build (train-all), as split_windows returns it;
- full, read in 32k chunks: the same, then every window's dense arrays read 32,768 windows at a time
  (``take(slice).horizon(24)``, as ``evaluation.protocol`` scores them);
- full, materialized: the same, then all dense float64 arrays of all windows at once (``arrays()``);
- full, scored: the same, then ``evaluation.protocol.evaluate`` of the last-four baseline on them;
- capped: the capped build (train, the default 80k cap), as returned;
- capped, materialized: the same, then its dense arrays (what training reads).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.layout import find_recordings, split_recordings, validation_holdout
from dronecast.windows import SplitConfig, recording_windows, split_windows

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"
LABEL_PERIOD_S = 0.033333
MEMORY_CASES = {"parse": "parse", "full": "full", "full-chunks": "full, read in 32k chunks",
                "full-dense": "full, materialized", "full-scored": "full, scored (last four)", "capped": "capped",
                "capped-dense": "capped, materialized"}
CHUNK_WINDOWS = 32_768  # as evaluation.protocol


def time_table(recordings: int, repeats: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for rec in range(recordings):
            (root / str(rec)).mkdir()
            source = SAMPLE / "recordings" / ("0" if rec % 2 == 0 else "132") / "coordinates.txt"
            shutil.copy(source, root / str(rec) / "coordinates.txt")
        folders = find_recordings(root)
        lines = sum(len(read_coordinates(f / "coordinates.txt")) for f in folders.values())
        times, count = [], 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            windows, _ = recording_windows(folders)
            times.append(time.perf_counter() - t0)
            count = len(windows)
    sec = statistics.median(times)
    print(f"| recordings | annotation lines | windows | seconds (median of {repeats}) | lines/s |")
    print("|---|---|---|---|---|")
    print(f"| {recordings} | {lines:,} | {count:,} | {sec:.2f} | {lines / sec:,.0f} |")


def _reflect(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """x folded back into [low, high] at its edges (a walk that bounces off the frame)."""
    span = high - low
    y = (x - low) % (2 * span)
    return low + np.where(y > span, 2 * span - y, y)


def _flight_px(labels: int, rng: np.random.Generator) -> np.ndarray:
    """[labels,4] x1 y1 x2 y2 of a drone wandering over the 1280×720 frame."""
    kernel = np.hanning(120)  # smooth velocity: about 4 s of memory
    velocity_px = np.stack([np.convolve(rng.normal(0, 0.5, labels), kernel, "same") for _ in range(2)], 1)
    centre = np.cumsum(velocity_px, axis=0) + [640.0, 360.0]
    centre[:, 0], centre[:, 1] = _reflect(centre[:, 0], 40, 1240), _reflect(centre[:, 1], 30, 690)
    half = (20 + 10 * np.sin(np.arange(labels) / 500))[:, None] * [1.0, 0.6]
    return np.concatenate([centre - half, centre + half], axis=1)


def write_annotations(root: Path, total_bytes: int, recordings: int, seed: int = 0) -> int:
    """A FRED root of ``recordings`` coordinates.txt files of about ``total_bytes`` together, with a
    canonical split (the last recording the test list); returns the bytes written."""
    rng = np.random.default_rng(seed)
    written = 0
    for rec in range(recordings):
        long_decimals = rec % 2 == 1
        line_bytes = 91 if long_decimals else 44  # about what each format takes, to size the flight
        labels = max(400, round(total_bytes / recordings / line_bytes / 1.5))  # 1.5 drones a label on average
        rows = []
        for drone in (1, 2):
            boxes = _flight_px(labels, rng)
            present = np.ones(labels, bool)
            if drone == 2:
                present[: labels // 4] = present[3 * labels // 4 :] = False  # in view half the time
            gaps = rng.integers(0, labels, labels // 600)
            for g in gaps:  # FRED's tracks break: a lost label now and then
                present[g : g + rng.integers(1, 40)] = False
            keep = np.flatnonzero(present)
            corners = boxes[keep].astype(np.float32).astype(np.float64) if long_decimals else np.round(boxes[keep])
            rows.extend(zip(keep.tolist(), [drone] * len(keep), corners.tolist(), strict=True))
        rows.sort()
        folder = root / str(rec)
        folder.mkdir(parents=True)
        if long_decimals:
            text = "".join(f"{k * LABEL_PERIOD_S:.6f}: {x1!r}, {y1!r}, {x2!r}, {y2!r}, {d}.0\n"
                           for k, d, (x1, y1, x2, y2) in rows)
        else:
            text = "".join(f"{k * LABEL_PERIOD_S:.6f}: {x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f}, {d}.0\n"
                           for k, d, (x1, y1, x2, y2) in rows)
        (folder / "coordinates.txt").write_text(text)
        written += len(text)
    splits = root / "dataset_splits" / "canonical"
    splits.mkdir(parents=True)
    (splits / "train_split.txt").write_text("".join(f"{r}/\n" for r in range(recordings - 1)))
    (splits / "test_split.txt").write_text(f"{recordings - 1}/\n")
    return written


def _files_read(root: Path, case: str) -> list[Path]:
    """The annotation files a case reads: parse, the largest (files are parsed one at a time)."""
    if case == "parse":
        return [max((f / "coordinates.txt" for f in find_recordings(root).values()), key=lambda p: p.stat().st_size)]
    folders = split_recordings(root, "canonical", "train")
    if case.startswith("capped"):
        train, _ = validation_holdout(list(folders), SplitConfig().holdout_fraction, SplitConfig().seed)
        folders = {rec: folders[rec] for rec in train}
    return [f / "coordinates.txt" for f in folders.values()]


def _resident_bytes(field: str) -> int:
    """VmRSS (now) or VmHWM (peak) of this process. Not ru_maxrss: Linux carries that over exec from
    the parent, so a child would report at least the parent's size when it forked."""
    with open("/proc/self/status") as f:
        kib = next(line.split()[1] for line in f if line.startswith(field + ":"))
    return int(kib) * 1024


def run_case(case: str, root: Path) -> dict:
    """One case in this process (a fresh one): peak memory above the imports, in bytes (Linux)."""
    if case.endswith("-scored"):  # torch and the metrics: imports, not counted
        from dronecast.evaluation.protocol import baseline_forecasters, evaluate
    base = _resident_bytes("VmRSS")  # now; if the imports peaked higher, the figure errs high
    t0 = time.perf_counter()
    if case == "parse":
        count = sum(len(read_coordinates(path)) for path in _files_read(root, case))
    else:
        windows, _ = split_windows(root, "train-all" if case.startswith("full") else "train")
        count = len(windows)
        if case.endswith("-dense"):
            dense = windows.arrays()  # every array of every window at once, float64
            assert len(dense["history_boxes"]) == count
        elif case.endswith("-chunks"):
            steps = 24  # 0.8 s at 30 Hz: every future box
            for start in range(0, count, CHUNK_WINDOWS):
                part = windows.take(slice(start, start + CHUNK_WINDOWS)).horizon(steps)
                for a in (part.history_boxes, part.history_t_s, part.future_t_s, part.future_boxes):
                    np.ascontiguousarray(a)
        elif case.endswith("-scored"):
            evaluate(baseline_forecasters({}), windows)
    seconds = time.perf_counter() - t0
    peak = _resident_bytes("VmHWM")
    return {"case": case, "count": count, "seconds": seconds, "base_bytes": base,
            "peak_above_imports_bytes": peak - base,
            "file_bytes": sum(p.stat().st_size for p in _files_read(root, case))}


def memory_table(total_mb: float, recordings: int, repeats: int, cases: list[str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        written = write_annotations(root, int(total_mb * 1e6), recordings)
        print(f"\n{written / 1e6:.1f} MB of annotations in {recordings} recordings, written in "
              f"{time.perf_counter() - t0:.1f} s\n")
        print(f"| case | annotations read, MB | boxes or windows | seconds | peak above the imports, MB "
              f"| × the annotations (median of {repeats}; range) |")
        print("|---|---|---|---|---|---|")
        for case in cases:
            label = MEMORY_CASES[case]
            runs = []
            for _ in range(repeats):
                out = subprocess.run([sys.executable, __file__, "--child", case, str(root)], capture_output=True,
                                     text=True, check=True)
                runs.append(json.loads(out.stdout))
            r = runs[0]
            what = "boxes" if case == "parse" else "windows"
            peaks = [x["peak_above_imports_bytes"] for x in runs]
            peak, sec = statistics.median(peaks), statistics.median(x["seconds"] for x in runs)
            ratio = f"{peak / r['file_bytes']:.1f}"
            if repeats > 1:
                ratio += f" ({min(peaks) / r['file_bytes']:.1f}–{max(peaks) / r['file_bytes']:.1f})"
            print(f"| {label} | {r['file_bytes'] / 1e6:.1f} | {r['count']:,} {what} | {sec:.1f} | "
                  f"{peak / 1e6:.0f} | {ratio} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=231, help="folders of the time table (0: no time table)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--memory-mb", type=float, default=100.0, help="annotations of the memory table (0: none)")
    parser.add_argument("--memory-recordings", type=int, default=4)
    parser.add_argument("--memory-repeats", type=int, default=3, help="runs of each memory case (median)")
    parser.add_argument("--memory-cases", nargs="+", choices=list(MEMORY_CASES), default=list(MEMORY_CASES),
                        metavar="CASE", help=f"memory cases to run (default all: {', '.join(MEMORY_CASES)})")
    parser.add_argument("--child", nargs=2, metavar=("CASE", "ROOT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_case(args.child[0], Path(args.child[1]))))
        return
    if args.recordings > 0:
        time_table(args.recordings, args.repeats)
    if args.memory_mb > 0:
        memory_table(args.memory_mb, args.memory_recordings, args.memory_repeats, args.memory_cases)


if __name__ == "__main__":
    main()
