"""Calibrate the synthetic FRED generator's physical parameters; prints the search and the best set.

    python tools/calibrate_synth.py [--trials 40] [--seeds 3] [--spread 1] [--seed 0]

Each trial draws the scale factors of a few physical parameters (camera distance, pilot speeds,
how often the stick changes, wind strength, the flight controller's velocity time constant, the
position-hold gain, the edge margin, the airframe size, the annotators' corner noise and drift, the
share of coarse-grid recordings), writes an
annotations-only synthetic FRED with them and measures the statistics of ``dronecast compare`` on
all its windows. The loss has two parts:
- the targets of the default generator (issue 9, from the paper's full-FRED ratios): CA/CV ADE_C
  @0.8 s in [0.93, 1.06], last-four/CV ADE_C @0.4 s in [1.03, 1.15], motion-prior R² in
  [0.12, 0.35] and mean |ρ| in [0.10, 0.20], CV ADE_C @0.8 s in [20, 60] px; distance outside the
  inner 60 % of an interval, relative to its width (so that other seeds stay inside);
- the real recordings of ``shared/fred-sample``: |log| ratio of the medians of speed,
  acceleration and box size, weighted 0.25 each, plus the difference of the acceleration
  autocorrelation at 0.4 s.
Each trial is measured on the test split of ``--seeds`` roots (the default generator's size), and
its loss is the mean over them. The defaults of ``synth/flight.py`` and ``synth/write.py`` come from
runs of this tool; docs/synthetic.md says which run, and what was set otherwise.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from dronecast.datasets.fred.layout import find_recordings
from dronecast.diagnostics.realism import motion_statistics
from dronecast.filters.params import load_kalman_params
from dronecast.synth.flight import FlightConfig
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import SplitConfig, recording_windows, split_windows

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "fred-sample" / "recordings"
TARGETS = {"ca_over_cv@0.8": (0.93, 1.06), "last_four_over_cv@0.4": (1.03, 1.15), "motion_prior_r2": (0.12, 0.35),
           "motion_prior_abs_rho": (0.10, 0.20), "cv_ade_center_px@0.8": (20.0, 60.0)}
MATCHED = ("speed_px_s", "acc_px_s2", "box_size_px")
SPACE = {  # factor ranges (log-uniform) around the current defaults, before --spread
    "depth": (0.35, 1.2), "speed": (0.6, 2.0), "switch": (0.5, 2.0), "gust": (0.3, 2.5),
    "velocity_tc": (0.5, 2.0), "hold_gain": (0.5, 2.0), "edge": (0.5, 1.8), "size": (0.6, 1.6),
    "label_noise": (0.3, 3.0), "coarse_grid": (0.4, 1.6), "label_drift": (0.2, 3.0),
}


def flight_config(base: FlightConfig, f: dict[str, float]) -> FlightConfig:
    styles = tuple(replace(s, max_speed_range_m_s=tuple(v * f["speed"] for v in s.max_speed_range_m_s),
                           switch_interval_s=s.switch_interval_s * f["switch"],
                           gust_std_m_s2=s.gust_std_m_s2 * f["gust"]) for s in base.styles)
    return replace(base, styles=styles, depth_range_m=tuple(d * f["depth"] for d in base.depth_range_m),
                   velocity_time_constant_s=base.velocity_time_constant_s * f["velocity_tc"],
                   hold_gain_per_s=base.hold_gain_per_s * f["hold_gain"], edge_margin=base.edge_margin * f["edge"],
                   size_m=tuple(v * f["size"] for v in base.size_m))


def statistics(root: Path, kalman, part: str | None = None) -> dict:
    """Statistics of all windows of a root, or of one split part."""
    if part is None:
        windows, _ = recording_windows(find_recordings(root))
    else:
        windows, _ = split_windows(root, part, SplitConfig(train_cap=None, train_eval_cap=None))
    return motion_statistics(windows, kalman)[0]


def loss(stats: dict, real: dict) -> tuple[float, float]:
    target = 0.0
    for key, (lo, hi) in TARGETS.items():  # the inner 60 % of each interval, so that other seeds stay inside
        inner_lo, inner_hi = lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo)
        v = stats[key]
        target += max(inner_lo - v, v - inner_hi, 0.0) / (hi - lo)
    matched = sum(0.25 * abs(np.log(stats[k]["median"] / real[k]["median"])) for k in MATCHED)
    # how long an acceleration lasts: the autocorrelation at 0.4 s of the local fits
    matched += abs(stats["acc_autocorrelation"][12] - real["acc_autocorrelation"][12])
    return target, matched


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--recordings", type=int, default=SynthConfig.recordings)
    parser.add_argument("--seeds", type=int, default=3, help="synthetic roots per trial (seeds 0..N-1)")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0, help="seed of the search")
    parser.add_argument("--spread", type=float, default=1.0,
                        help="scale of the log ranges: 1 the full ranges, 0.3 a local search around the defaults")
    args = parser.parse_args()
    kalman = load_kalman_params("fred-paper")
    real = statistics(SAMPLE, kalman)
    rng = np.random.default_rng(args.seed)
    base = FlightConfig()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for trial in range(args.trials):
            f = {k: 1.0 for k in SPACE} if trial == 0 else \
                {k: float(np.exp(args.spread * rng.uniform(np.log(lo), np.log(hi)))) for k, (lo, hi) in SPACE.items()}
            grid = SynthConfig().label_grid_weights
            per_seed = []
            for seed in range(args.seeds):  # the test split of each root, as the test of the defaults reads it
                cfg = SynthConfig(recordings=args.recordings, duration_s=args.seconds, seed=seed, events=False,
                                  flight=flight_config(base, f),
                                  label_noise_px=SynthConfig().label_noise_px * f["label_noise"],
                                  label_drift_px=SynthConfig().label_drift_px * f["label_drift"],
                                  label_grid_weights=(grid[0], grid[1] * f["coarse_grid"]))
                root = write_synthetic_fred(Path(tmp) / f"{trial}-{seed}", cfg)
                per_seed.append(statistics(root, kalman, "test"))
            losses = np.array([loss(st, real) for st in per_seed])
            target, matched = losses.mean(0)
            stats = {k: float(np.mean([st[k] for st in per_seed])) for k in TARGETS}
            rows.append((target + matched, target, matched, f, stats))
            print(f"trial {trial:3d}  loss {target + matched:.3f} (targets {target:.3f}, sample {matched:.3f})  "
                  + " ".join(f"{k}={v:.2f}" for k, v in f.items())
                  + f"  | CA/CV {stats['ca_over_cv@0.8']:.3f} L4/CV {stats['last_four_over_cv@0.4']:.3f} "
                  f"R2 {stats['motion_prior_r2']:.3f} rho {stats['motion_prior_abs_rho']:.3f} "
                  f"CV {stats['cv_ade_center_px@0.8']:.1f}px", flush=True)
    rows.sort(key=lambda r: r[0])
    print("\nbest five (factors of the current defaults):")
    for total, target, matched, f, _ in rows[:5]:
        print(f"  loss {total:.3f} (targets {target:.3f}, sample {matched:.3f}): "
              + ", ".join(f"{k} × {v:.3f}" for k, v in f.items()))
    best = flight_config(base, rows[0][3])
    print("\nbest FlightConfig:", best)
    print("best label_noise_px:", SynthConfig().label_noise_px * rows[0][3]["label_noise"],
          "coarse grid weight:", SynthConfig().label_grid_weights[1] * rows[0][3]["coarse_grid"],
          "label_drift_px:", SynthConfig().label_drift_px * rows[0][3]["label_drift"])
    print("real sample medians:", {k: round(real[k]["median"], 1) for k in MATCHED})


if __name__ == "__main__":
    main()
