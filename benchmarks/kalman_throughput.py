"""CV-Kalman forecasting throughput at 800 ms, and fit-kalman wall time; prints a Markdown table.

    python benchmarks/kalman_throughput.py [--windows 1000000] [--repeats 5] [--fit-windows 160000]

Windows are the real FRED windows of shared/fred-sample (recordings 0 and 132) tiled to the
requested count, so every window has FRED's content and 33,333 µs steps. Forecasting runs on one
CPU thread; the fast formulation (inference: the fused numba kernel) and the differentiable torch path
are timed on all windows, the batched 8×8 filter and the
per-window filterpy loop on subsets (their cost is linear in the window count), all in this run.
The fit is timed on synthetic FRED windows with two threads.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import torch

from dronecast.configs import FitConfig
from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.filters.fit import fit_kalman_noise
from dronecast.filters.kalman import filter_history, forecast_states, kalman_forecast
from dronecast.filters.params import FRED_PAPER_CV
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import Windows, annotation_windows, split_windows
from timing import median_time

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the 8×8 textbook filter, a test reference
from kalman_oracle import filter_history_full, forecast_full

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample"
CHUNK = 32_768


def real_windows(n: int) -> list[torch.Tensor]:
    parts = [annotation_windows(read_coordinates(SAMPLE / f"recordings/{r}/coordinates.txt"), r)[0] for r in (0, 132)]
    w = Windows.concat(parts)
    idx = np.arange(n) % len(w)
    return [torch.from_numpy(np.ascontiguousarray(a[idx])) for a in (w.history_boxes, w.history_t_s, w.future_t_s)]


def fast_all(hb, ht, ft):
    with torch.no_grad():
        for s in range(0, len(hb), CHUNK):
            kalman_forecast(hb[s : s + CHUNK], ht[s : s + CHUNK], ft[s : s + CHUNK], FRED_PAPER_CV)


def differentiable_all(hb, ht, ft):
    """The torch path (shared-grid GEMM, clamp check, roll-forward) that fitting differentiates, run without grad."""
    with torch.no_grad():
        for s in range(0, len(hb), CHUNK):
            sl = slice(s, s + CHUNK)
            forecast_states(filter_history(hb[sl], ht[sl], FRED_PAPER_CV), ft[sl])


def full_all(hb, ht, ft):
    with torch.no_grad():
        for s in range(0, len(hb), CHUNK):
            sl = slice(s, s + CHUNK)
            forecast_full(filter_history_full(hb[sl], ht[sl], FRED_PAPER_CV), ft[sl], 2)


def filterpy_loop(hb, ht, ft):
    from filterpy.kalman import KalmanFilter

    v = FRED_PAPER_CV.values()
    init = np.square([v["initial_pos_std"]] * 2 + [v["initial_size_std"]] * 2 + [v["initial_vel_std"]] * 4)
    q = np.array([v["process_pos_std"]] * 2 + [v["process_size_std"]] * 2 + [v["process_vel_std"]] * 2
                 + [v["process_size_vel_std"]] * 2)
    R = np.diag(np.square([v["measurement_pos_std"]] * 2 + [v["measurement_size_std"]] * 2))
    H = np.hstack([np.eye(4), np.zeros((4, 4))])
    out = np.empty((len(hb), ft.shape[1], 4))
    for i, (boxes, t, tf) in enumerate(zip(hb.numpy(), ht.numpy(), ft.numpy(), strict=True)):
        kf = KalmanFilter(dim_x=8, dim_z=4)
        kf.x = np.concatenate([boxes[0], np.zeros(4)])[:, None]
        kf.P, kf.H, kf.R = np.diag(init), H, R
        for j in range(len(boxes)):
            if j:
                dt = t[j] - t[j - 1]
                kf.F = np.eye(8) + np.diag(np.full(4, dt), 4)
                kf.Q = np.diag((q * np.r_[np.full(4, dt), np.ones(4)]) ** 2)
                kf.predict()
            kf.update(boxes[j][:, None])
            kf.x[:4] = np.clip(kf.x[:4], 0, 1)
        x, prev = kf.x[:, 0], 0.0
        for k, tk in enumerate(tf):
            x = (np.eye(8) + np.diag(np.full(4, tk - prev), 4)) @ x
            prev = tk
            x[:4] = np.clip(x[:4], 0, 1)
            out[i, k] = x[:4]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--windows", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--full-windows", type=int, default=32_768, help="subset for the 8×8 filter")
    parser.add_argument("--filterpy-windows", type=int, default=500, help="subset for the filterpy loop")
    parser.add_argument("--fit-windows", type=int, default=160_000)
    args = parser.parse_args()

    torch.set_num_threads(1)
    hb, ht, ft = real_windows(args.windows)
    rows = []
    t_fast = median_time(lambda: fast_all(hb, ht, ft), args.repeats)
    rows.append(("fast formulation, float64", args.windows, t_fast))
    hb32, ht32, ft32 = hb.float(), ht.float(), ft.float()
    t_fast32 = median_time(lambda: fast_all(hb32, ht32, ft32), args.repeats)
    rows.append(("fast formulation, float32", args.windows, t_fast32))
    # the fused numba kernel is kept only while it beats the differentiable torch path by a clear margin
    rows.append(("differentiable torch path (GEMM), float64", args.windows,
                 median_time(lambda: differentiable_all(hb, ht, ft), args.repeats)))
    rows.append(("differentiable torch path (GEMM), float32", args.windows,
                 median_time(lambda: differentiable_all(hb32, ht32, ft32), args.repeats)))
    n = args.full_windows
    rows.append(("batched 8×8 filter (torch), float64", n,
                 median_time(lambda: full_all(hb[:n], ht[:n], ft[:n]), max(1, args.repeats // 2))))
    m = args.filterpy_windows
    rows.append(("per-window filterpy loop", m, median_time(lambda: filterpy_loop(hb[:m], ht[:m], ft[:m]), 1)))

    fast_rate = args.windows / t_fast
    print(f"CV Kalman forecasting, 13 history + 24 future boxes, 1 thread, median of {args.repeats}\n")
    print("| implementation | windows timed | seconds | windows/s | fast ÷ this |")
    print("|---|---|---|---|---|")
    for name, count, sec in rows:
        rate = count / sec
        print(f"| {name} | {count:,} | {sec:.3f} | {rate:,.0f} | {fast_rate / rate:,.1f}× |")

    torch.set_num_threads(2)
    numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
    with tempfile.TemporaryDirectory() as tmp:
        # about 590 train windows per 60 s recording (2026-12-17's generator); the fit reads no events
        recordings = int(np.ceil(args.fit_windows / 500))
        root = write_synthetic_fred(Path(tmp), SynthConfig(recordings=recordings, duration_s=60.0, test_fraction=0.01,
                                                           events=False))
        windows, _ = split_windows(root, "train-all")
        if len(windows) < args.fit_windows:  # the generator's yield per recording changed: size the root anew
            raise SystemExit(f"the synthetic root holds {len(windows):,} training windows, fewer than --fit-windows "
                             f"{args.fit_windows:,}")
        windows = windows.take(np.arange(args.fit_windows))
        t0 = time.perf_counter()
        result = fit_kalman_noise(windows, FRED_PAPER_CV, FitConfig(), progress=False)
        sec = time.perf_counter() - t0
    print(f"\nfit-kalman (CV, 2 threads): {len(windows):,} windows, {result.steps} Adam steps, {sec:.1f} s "
          f"({sec / result.steps * 1000:.0f} ms/step), validation J {result.initial_validation_j:.3f} → "
          f"{result.best_validation_j:.3f}")


if __name__ == "__main__":
    main()
