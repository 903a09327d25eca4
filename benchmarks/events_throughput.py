"""Event decoding, CSTR cutouts and prepare throughput; prints Markdown tables.

    python benchmarks/events_throughput.py [--repeats 5]

- EVT3: our decoder against the other packages we measured (evt3, from the test extras; expelliarmus
  and evlib, installed only for this script: ``pip install expelliarmus evlib``), on the real Gen4.1
  sample (219,596 events, with vector words) and on a 20M-event file in FRED's header form written by
  our encoder.
- ECF: our chunk decoder on the official codec's fixture chunks, repeated to 16M events.
- CSTR: cutouts per second at 2.7 M events/s (uniform over the frame), 400 ms windows, one anchor
  every 33.3 ms, one thread.
- prepare: windows per second on a synthetic FRED (2 workers).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numba
import numpy as np

from dronecast.datasets.fred.ecf import decode_chunks
from dronecast.datasets.fred.events import Events
from dronecast.datasets.fred.evt3 import decode_evt3, encode_evt3
from dronecast.inputs.cstr import cstr_cutouts
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from timing import median_time

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"


def evt3_rows(path: Path, repeats: int) -> list[tuple[str, int, float, str]]:
    n = len(decode_evt3(path).t_us)
    ours = decode_evt3(path)
    rows = [("dronecast", n, median_time(lambda: decode_evt3(path), repeats), "")]
    try:
        import evt3

        theirs = evt3.decode_file(str(path))
        same = all(np.array_equal(np.asarray(a, np.int64), np.asarray(b, np.int64)) for a, b in
                   ((ours.t_us, theirs.t), (ours.x, theirs.x), (ours.y, theirs.y), (ours.p, theirs.p)))
        rows.append(("evt3", len(theirs), median_time(lambda: evt3.decode_file(str(path)), repeats),
                     "every event equal to ours" if same else "events differ from ours"))
    except ImportError:
        rows.append(("evt3", n, float("nan"), "not installed"))
    try:
        from expelliarmus import Wizard

        last = Wizard(encoding="evt3", fpath=str(path)).read()["t"][-1]
        note = "last timestamp matches" if last == decode_evt3(path).t_us[-1] else f"last timestamp wrong ({last})"
        rows.append(("expelliarmus", n, median_time(lambda: Wizard(encoding="evt3", fpath=str(path)).read(), repeats),
                     note))
    except ImportError:
        rows.append(("expelliarmus", n, float("nan"), "not installed"))
    try:
        import evlib

        rows.append(("evlib", n, median_time(lambda: evlib.load_events(str(path)).collect(), repeats), ""))
    except ImportError:
        rows.append(("evlib", n, float("nan"), "not installed"))
    return rows


def ecf_rate(repeats: int) -> tuple[int, float]:
    chunks = []
    for name in ("ecf_xs_ps_packed", "ecf_runs_edges", "ecf_big_t0"):
        path = SAMPLE / "hdf5" / f"{name}.hdf5"
        with h5py.File(path, "r") as h5:
            dset = h5["CD/events"]
            for k in range(dset.id.get_num_chunks()):
                info = dset.id.get_chunk_info(k)
                raw = dset.id.read_direct_chunk(info.chunk_offset)[1]
                chunks.append((raw, int(np.frombuffer(raw[:4], "<u4")[0] >> 2)))
    reps = max(1, 16_000_000 // sum(c for _, c in chunks))
    buf = np.frombuffer(b"".join(raw for raw, _ in chunks) * reps, dtype=np.uint8)
    sizes = np.array([len(raw) for raw, _ in chunks] * reps, dtype=np.int64)
    counts = np.array([c for _, c in chunks] * reps, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    total = int(counts.sum())
    out = [np.empty(total + 16384, dt) for dt in (np.uint16, np.uint16, np.uint8, np.int64)]
    sec = median_time(lambda: decode_chunks(buf, starts, sizes, counts, *out), repeats)
    return total, sec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    numba.set_num_threads(1)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        n = 20_000_000
        t = np.sort(rng.integers(0, int(n / 2.7), n))
        big = tmp / "events.raw"
        big.write_bytes(encode_evt3(rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n), t))
        print(f"EVT3 decoding, one thread, median of {args.repeats}\n")
        print("| file | reader | events | seconds | M events/s | note |")
        print("|---|---|---|---|---|---|")
        for label, path in (("Gen4.1 sample (real)", SAMPLE / "evt3" / "gen41_evk3_sample.raw"),
                            ("20M events, FRED header", big)):
            for reader, count, sec, note in evt3_rows(path, args.repeats):
                print(f"| {label} | {reader} | {count:,} | {sec:.4f} | {count / sec / 1e6:,.1f} | {note} |")
        total, sec = ecf_rate(args.repeats)
        rate = total / sec / 1e6
        print(f"\nECF chunk decoding, one thread: {total:,} events in {sec:.3f} s = {rate:,.1f} M events/s")

        duration_us = 10_000_000
        m = int(2.7 * duration_us)
        et = np.sort(rng.integers(0, duration_us, m))
        ex, ey = rng.integers(0, 1280, m).astype(np.uint16), rng.integers(0, 720, m).astype(np.uint16)
        ep = rng.integers(0, 2, m).astype(np.uint8)
        anchors = np.arange(400_000, duration_us, 33_333)
        centers = np.stack([np.linspace(100, 1100, len(anchors)), np.full(len(anchors), 360.0)], 1)
        sec = median_time(lambda: cstr_cutouts(Events(ex, ey, ep, et), anchors, centers), args.repeats)
        print(f"\nCSTR cutouts, one thread, 2.7 M events/s, 400 ms windows: {len(anchors)} cutouts in {sec:.3f} s "
              f"= {len(anchors) / sec:,.0f} cutouts/s")

        root = write_synthetic_fred(tmp / "synth", SynthConfig(recordings=4, duration_s=30.0, seed=1))
        t0 = time.perf_counter()
        manifest = prepare(root, tmp / "prepared", PrepareConfig(part="train-all"), workers=2, progress=False)
        sec = time.perf_counter() - t0
        total = manifest["total_windows"]
        print(f"\nprepare (CSTR + EF, 2 workers): {total:,} windows of {len(manifest['windows'])} synthetic "
              f"recordings in {sec:.1f} s = {total / sec:,.0f} windows/s")


if __name__ == "__main__":
    main()
