"""Greedy decorrelation: rank-one downdates against direct recomputation of the score.

    python benchmarks/decorrelation.py [--pool 80000] [--direct-pool 400]

Features and targets are those of synthetic FRED windows (a 100-recording synthetic root is
written to a temporary folder). The downdate implementation runs 80k → 40k windows with 64
candidates per step; the direct recomputation (every candidate's score from its whole subset)
runs the same procedure on a small pool, and its time per candidate is compared with the
downdates' on that same pool, in this run. One thread.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from dronecast.configs import DecorrelationConfig
from dronecast.diagnostics.decorrelate import greedy_decorrelate, removal_uniforms
from dronecast.diagnostics.motion_prior import fit_constant_acceleration, predictability, prior_features
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import split_windows


def direct(x: np.ndarray, y: np.ndarray, cfg: DecorrelationConfig) -> None:
    remaining = list(range(len(x)))
    for u in removal_uniforms(len(x), cfg):
        m, best, best_pos = len(remaining), np.inf, -1
        for j in range(min(len(u), m)):
            k = j + int(u[j] * (m - j))
            remaining[j], remaining[k] = remaining[k], remaining[j]
            subset = remaining[:j] + remaining[j + 1 :]
            p = predictability(x[subset], y[subset], cfg.ridge)
            s = cfg.alpha * p["mean_abs_rho"] + cfg.beta * p["mean_r2"]
            if s < best:
                best, best_pos = s, j
        remaining[best_pos] = remaining[-1]
        remaining.pop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pool", type=int, default=80_000)
    parser.add_argument("--direct-pool", type=int, default=400)
    args = parser.parse_args()
    numba.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        recordings = int(np.ceil(args.pool / 350))  # about 400 train windows per 60 s recording (2026-12-17)
        root = write_synthetic_fred(Path(tmp), SynthConfig(recordings=recordings, duration_s=60.0, events=False))
        windows, _ = split_windows(root, "train-all")
    c0, v0, acc = fit_constant_acceleration(windows)
    x, y = prior_features(c0, v0), acc
    if len(x) < args.pool:  # the generator's yield per recording changed: size the root anew
        raise SystemExit(f"the synthetic root holds {len(x):,} training windows, fewer than --pool {args.pool:,}")
    pool = np.random.default_rng(0).choice(len(x), size=args.pool, replace=False)
    cfg = DecorrelationConfig()
    greedy_decorrelate(x[:100], y[:100], cfg)  # compile
    t0 = time.perf_counter()
    kept, scores = greedy_decorrelate(x[pool], y[pool], cfg)
    big = time.perf_counter() - t0
    small = pool[: args.direct_pool]
    t0 = time.perf_counter()
    greedy_decorrelate(x[small], y[small], cfg)
    ours_small = time.perf_counter() - t0
    t0 = time.perf_counter()
    direct(x[small], y[small], cfg)
    direct_small = time.perf_counter() - t0
    evaluations = (len(small) - round(cfg.keep_fraction * len(small))) * cfg.candidates
    print("| implementation | pool → kept | candidates/step | seconds | µs per candidate |")
    print("|---|---|---|---|---|")
    print(f"| rank-one downdates | {len(pool):,} → {len(kept):,} | {cfg.candidates} | {big:.2f} | "
          f"{big / ((len(pool) - len(kept)) * cfg.candidates) * 1e6:.2f} |")
    print(f"| rank-one downdates | {len(small)} → {len(small) // 2} | {cfg.candidates} | {ours_small:.3f} | "
          f"{ours_small / evaluations * 1e6:.2f} |")
    print(f"| direct recomputation | {len(small)} → {len(small) // 2} | {cfg.candidates} | {direct_small:.2f} | "
          f"{direct_small / evaluations * 1e6:.1f} |")
    print(f"\nscore {scores[0]:.3f} → {scores[-1]:.3f}; on the {len(small)}-window pool the downdates are "
          f"{direct_small / ours_small:,.0f}× faster")


if __name__ == "__main__":
    main()
