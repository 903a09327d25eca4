"""The box-only rows on real drone trajectories from a thermal camera (Anti-UAV410), by the product's
own commands: import, fit-kalman, baselines, train, evaluate.

    python benchmarks/anti_uav.py [--src ANNOS] [--epochs 8] [--rows linear mlp] [--train-cap 20000]

The source's train part fits (the CV filter's noise and every learned row), its val part chooses
checkpoints and calibrates. When the source has no test part (the shared copy holds train and val
only), ``dronecast import --hold-out 0.2`` moves a seeded 20 % of the train sequences to the test list
before anything is fitted: those sequences are scored and never trained or tuned on (the same ones
for every --seed, which seeds the training). Prints, per horizon, every row's ADE_C,
FDE_C and mIoU beside CV's, and the ratio to CV; the JSON results stay in --work.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from dronecast.cli import main as dronecast

ANNOS = Path(__file__).resolve().parents[2] / "shared" / "anti-uav410"


def run(*args) -> None:
    code = dronecast([str(a) for a in args])
    if code != 0:
        raise SystemExit(f"dronecast {' '.join(map(str, args))} failed ({code})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--src", type=Path, default=ANNOS, help="Anti-UAV410 annos folder (train/, val/, test/)")
    parser.add_argument("--work", type=Path, help="folder for the root, runs and results (default: a temporary one)")
    parser.add_argument("--rows", nargs="+", default=["linear", "mlp"])
    parser.add_argument("--horizons", nargs="+", type=float, default=[0.4, 0.8])
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--train-cap", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="anti-uav-"))
    root, started = work / "root", time.perf_counter()
    if not (root / "dronecast_root.json").is_file():
        # without test sequences, hold a test part out of train, before anything is fitted
        has_test = any((args.src / "test").glob("*.txt")) or any((args.src / "test").glob("*/IR_label.json"))
        run("import", "anti-uav", args.src, root, *([] if has_test else ["--hold-out", 0.2]))
    params = work / "kalman.json"
    if not params.is_file():
        run("fit-kalman", "--data", root, "--model", "cv", "--out", params)  # CA: the torch path, ~1 h on 2 cores
    rows: dict[float, dict[str, dict]] = {}
    for horizon in args.horizons:
        out = work / f"baselines_{horizon:g}.json"
        run("baselines", "--data", root, "--kalman-params", params, "--horizons", horizon, "--json", out, "--force")
        rows[horizon] = json.loads(out.read_text())[f"{horizon:g}"]
        for row in args.rows:
            run_dir = work / "runs" / f"{row}-{horizon:g}-s{args.seed}"
            if not (run_dir / "test_metrics.json").is_file():
                run("train", "--data", root, "--model", row, "--horizon", horizon, "--epochs", args.epochs,
                    "--kalman-params", params, "--train-cap", args.train_cap, "--seed", args.seed, "--out", run_dir,
                    "--force")
            rows[horizon][row] = json.loads((run_dir / "test_metrics.json").read_text())[f"{horizon:g}"][row]
    print(f"\nAnti-UAV410 ({args.src}), seed {args.seed}, {args.epochs} epochs, train cap {args.train_cap}; "
          f"{time.perf_counter() - started:.0f} s\n")
    print("| horizon | row | ADE_C px | FDE_C px | mIoU | ADE_C / CV | mIoU − CV |")
    print("|---|---|---|---|---|---|---|")
    for horizon, by_row in rows.items():
        cv = by_row["cv_kalman"]
        for name, m in by_row.items():
            print(f"| {horizon:g} s | {name} | {m['ade_center_px']:.2f} | {m['fde_center_px']:.2f} | {m['miou']:.3f} | "
                  f"{m['ade_center_px'] / cv['ade_center_px']:.3f} | {m['miou'] - cv['miou']:+.3f} |")
    print(f"\nresults in {work}")


if __name__ == "__main__":
    main()
