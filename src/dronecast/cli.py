"""The ``dronecast`` command: a thin layer over the library. Bad input → one line on stderr, exit 2."""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from dronecast.configs import DecorrelationConfig, FitConfig, SensorConfig, TrainConfig
from dronecast.constants import (
    COMPARE_CAP,
    CSTR_WINDOW_S,
    DEMO_RECORDINGS,
    DEMO_SECONDS,
    EVENT_INPUTS,
    HISTORY_BOXES,
    HORIZONS_S,
    J_TEXT,
    RUN_FILE,
    SYNTH_MAX_SECONDS,
    SYNTH_MIN_SECONDS,
    SYNTH_RECORDINGS,
    SYNTH_SECONDS,
    VIDEO_SUFFIXES,
)
from dronecast.datasets.root import FRED_SENSOR_PX, Root
from dronecast.errors import NOT_A_RUN, DronecastError
from dronecast.filters.params import DEFAULT_PRESET, PRESETS, load_kalman_params
from dronecast.version import __version__
from dronecast.windows import SplitConfig

# the trainable rows (dronecast.residual.model; named here so that --help needs no torch)
MODEL_ROWS = ("linear", "mlp", "cnn-cstr", "cnn-ef", "lstm", "transformer", "cnn-transformer")

# torch and numba load inside the commands that need them, so --help and argument errors answer at once; for
# the same reason the defaults of SynthConfig and PrepareConfig (whose modules load numba) are repeated in
# their commands' options, where other options take theirs from the config dataclass fields

PARTS = ("train", "train-eval", "test", "train-all")
SPLIT_DEFAULTS = SplitConfig()
SEED_MAX = 2**32 - 1  # numpy and torch both take it


@dataclass(frozen=True)
class NumberRange:
    """What a numeric option accepts: finite, from ``low`` (itself excluded when ``low_open``) to ``high``."""

    low: float
    low_open: bool = False
    high: float = math.inf
    what: str = "a finite number"

    def holds(self, value: float) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        return math.isfinite(value) and above and value <= self.high

    def expected(self) -> str:
        shown = lambda x: str(int(x)) if float(x).is_integer() else f"{x:g}"  # noqa: E731 (a seed bound in full)
        bound = f"> {shown(self.low)}" if self.low_open else f"≥ {shown(self.low)}"
        return f"{self.what} {bound}" + (f" and ≤ {shown(self.high)}" if math.isfinite(self.high) else "")


COUNT = NumberRange(1, what="a whole number")
SEED = NumberRange(0, high=SEED_MAX, what="a whole number")
SECONDS = NumberRange(0, low_open=True, what="a finite number of seconds")
SYNTH_SECONDS_RANGE = NumberRange(SYNTH_MIN_SECONDS, high=SYNTH_MAX_SECONDS, what="a number of seconds")


def _ranged(p: argparse.ArgumentParser, allowed: NumberRange, *flags: str, **kwargs) -> None:
    """add_argument, remembering the option's range: :func:`check_numbers` checks it after parsing, so
    that a value out of range is one line naming the option (an argparse type error prints the usage too)."""
    action = p.add_argument(*flags, **kwargs)
    ranges = dict(p.get_default("number_ranges") or {})
    ranges[action.dest] = (action.option_strings[0] if action.option_strings else action.dest, allowed)
    p.set_defaults(number_ranges=ranges)


def check_numbers(args: argparse.Namespace) -> None:
    """Every ranged option of the command within its range (None: not given, the command's default)."""
    for dest, (flag, allowed) in (getattr(args, "number_ranges", None) or {}).items():
        value = getattr(args, dest)
        for v in value if isinstance(value, list) else [value]:
            if v is not None and not allowed.holds(v):
                raise DronecastError(f"{flag} must be {allowed.expected()}, got {v!r}")


def check_inputs(args: argparse.Namespace) -> None:
    """The inputs a command names exist and are what they claim (the root ``--data``, run folders or
    pretrained names, ``--kalman-params``, ``--init``, ``--subset``), and show's video is .mp4 or .gif: a
    wrong one is a line at once, before torch loads (2–5 s)."""
    from dronecast.deploy.pretrained import resolve_run
    from dronecast.subsets import load_subset

    if isinstance(getattr(args, "data", None), Path):
        Root.open(args.data)
    for params in (getattr(args, "kalman_params", None), getattr(args, "init", None)):
        if params is not None:
            load_kalman_params(params)
    if isinstance(getattr(args, "subset", None), Path):
        load_subset(args.subset)
    runs = getattr(args, "run", None)
    for run in runs if isinstance(runs, list) else [runs] if runs is not None else []:
        if not (resolve_run(run) / RUN_FILE).is_file():
            raise DronecastError(NOT_A_RUN, run)
    if args.command == "show" and args.out is not None and args.out.suffix.lower() not in VIDEO_SUFFIXES:
        raise DronecastError(f"the video must be {' or '.join(VIDEO_SUFFIXES)}", args.out)


def check_device(text: str) -> None:
    """A torch device this machine has: a missing GPU is one line here, not a traceback mid-run."""
    if text == "cpu":
        return  # needs no torch import
    import torch

    try:
        device = torch.device(text)
    except RuntimeError:
        raise DronecastError(f"--device must be cpu, cuda, cuda:N or mps, got {text!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            built = "" if torch.version.cuda else ", which was built without CUDA"
            raise DronecastError(f"--device {text}: CUDA is not available to torch {torch.__version__}{built}; "
                                 "use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise DronecastError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                                 f"numbered from 0")
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise DronecastError(f"--device {text}: MPS is not available here; use --device cpu")
    elif device.type != "cpu":
        raise DronecastError(f"--device must be cpu, cuda, cuda:N or mps, got {text!r}")


DATA_HELP = ("dataset root: FRED (flat <id>/ or train/<id>, test/<id>), a synthetic FRED, or one written by "
             "'dronecast import'")
FRED_DATA_HELP = "FRED root (flat <id>/ or train/<id>, test/<id>) or a synthetic FRED: event files at 30 Hz, 1280×720"


def _add_data_args(p: argparse.ArgumentParser, default_part: str | None, data_required: bool = True,
                   caps: tuple[int | None, int | None] = (SPLIT_DEFAULTS.train_cap, SPLIT_DEFAULTS.train_eval_cap),
                   caps_default: tuple[str, str] = ("", ""), data_help: str = DATA_HELP) -> None:
    """--data and the split options; ``default_part`` None: the command uses every part (no --split)."""
    p.add_argument("--data", required=data_required, type=Path, help=data_help)
    if default_part is not None:
        p.add_argument("--split", default=default_part, choices=PARTS,
                       help="which windows: train / train-eval (the root's train-eval list where it has one, "
                            "else a 20%% folder holdout of the train list; capped), test or train-all (whole train "
                            f"list); default {default_part}")
    p.add_argument("--split-list", default=SPLIT_DEFAULTS.split, choices=("canonical", "challenging", "none"),
                   help=f"split lists under dataset_splits/ (default {SPLIT_DEFAULTS.split}); none: a folder of "
                        "recordings without them (all train, train-eval a folder holdout, no test part)")
    shown = [f"default {c}" if c is not None else what for c, what in zip(caps, caps_default, strict=True)]
    _ranged(p, COUNT, "--train-cap", type=int, default=caps[0], help=f"max train windows, seeded draw ({shown[0]})")
    _ranged(p, COUNT, "--train-eval-cap", type=int, default=caps[1], help=f"max train-eval windows ({shown[1]})")
    _ranged(p, SEED, "--seed", type=int, default=SPLIT_DEFAULTS.seed,
            help=f"seed of the holdout and the caps (default {SPLIT_DEFAULTS.seed})")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="skip malformed annotation lines and too-short tracks, and count them, instead of stopping")


def _split_config(args: argparse.Namespace) -> SplitConfig:
    return SplitConfig(split=args.split_list, train_cap=args.train_cap, train_eval_cap=args.train_eval_cap,
                       seed=args.seed, skip_bad_lines=args.skip_bad_lines)


def _clock(args: argparse.Namespace):
    from dronecast.datasets.fred.events import parse_clock

    return parse_clock(args.clock)


def _add_clock_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", default="auto",
                   help="how event and frame times map to the label clock: auto (EVT3: the .tmp_index's "
                        "ts_shift_us, required; npz: detected; HDF5: as stored; frame names: a guessed offset, never "
                        "moved earlier; every guess is printed), label (event times and frame names are label "
                        "times), or N (event label time = stored − N µs; frame names as with auto)")


def _add_force_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="write into a folder that is not empty and not this command's output: what this command "
                        "writes there is replaced, other files are kept")


def _add_file_force_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="replace an output file this command did not write, or one it reads (a symbolic link is "
                        "replaced, not followed)")


def _windows(args: argparse.Namespace, part: str | None = None):
    from dronecast.windows import split_windows

    return split_windows(args.data, part or args.split, _split_config(args))


def _print_report(report) -> None:
    text = report.summary()
    if text:
        print(text, file=sys.stderr)


def _print_results(results: dict, json_out: Path | None, sensor_px: tuple[int, int] = FRED_SENSOR_PX,
                   calibrated_on: str | None = "train-eval") -> None:
    from dronecast.report.tables import table1_markdown, uncertainty_markdown

    print(table1_markdown(results, sensor_px))
    if any("nll_center" in m for by_method in results.values() for m in by_method.values()):
        print(uncertainty_markdown(results, calibrated_on))
    if json_out:
        print(f"results written to {json_out}")


def _add_baselines_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast baselines`` and its options."""
    p = sub.add_parser("baselines", help="evaluate last-four, CV, CA and centre Kalman on a split (Table 1 rows)",
                       description="Evaluate the baselines on one split; prints the Table 1 rows. With --json, "
                                   "writes metrics per horizon and method, and per-step curves to <stem>_curves.json.")
    _add_data_args(p, "test")
    _ranged(p, SECONDS, "--horizons", type=float, nargs="+", default=list(HORIZONS_S),
                   help=f"seconds (default {' '.join(map(str, HORIZONS_S))})")
    p.add_argument("--kalman-params", default=DEFAULT_PRESET,
                   help=f"preset ({', '.join(PRESETS)}) or a JSON file from fit-kalman (default {DEFAULT_PRESET})")
    p.add_argument("--rpm", action="store_true",
                   help="also the RPM-modulated centre Kalman filter (Hari Prasanth et al. 2026): reads the events "
                        "in every history box to estimate propeller RPM")
    p.add_argument("--json", type=Path, help="write the results as JSON here")
    _add_file_force_arg(p)
    p.set_defaults(func=cmd_baselines)


def _horizon_steps(data: Path, horizon_s: float) -> int:
    """Future boxes in a horizon at ``data``'s label rate, checked before anything heavy loads: a
    multiple of the label period, and no longer than the windows' future (the longest of HORIZONS_S)."""
    if horizon_s > max(HORIZONS_S) + 1e-9:
        raise DronecastError(f"a horizon of {horizon_s:g} s is longer than the windows' {max(HORIZONS_S):g} s of "
                             f"future boxes: give horizons up to that (e.g. {' or '.join(map(str, HORIZONS_S))})")
    return Root.open(data).frame.horizon_steps(horizon_s)


def cmd_baselines(args: argparse.Namespace) -> None:
    for h in args.horizons:  # horizons become steps at the root's label rate
        _horizon_steps(args.data, h)
    from dronecast.pipeline.stages import score_baselines

    results, calibrated_on, note, report = score_baselines(args.data, args.split, _split_config(args),
                                                           tuple(args.horizons), args.kalman_params, args.rpm,
                                                           args.json, args.force)
    _print_results(results, args.json, Root.open(args.data).frame.sensor_px, calibrated_on)
    if note:
        print(f"dronecast: {note}", file=sys.stderr)
    _print_report(report)


def _add_fit_kalman_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast fit-kalman`` and its options."""
    p = sub.add_parser("fit-kalman", help=f"tune Kalman noise by backpropagation on J = {J_TEXT}",
                       description="Optimize the log standard deviations of the CV, CA and/or centre filters (plain "
                                   "and RPM-modulated) with Adam on the train part, early-stopping on held-out "
                                   "(recording, track) pairs; writes JSON. 'rpm' reads the events of the root.")
    _add_data_args(p, None)  # always the train part: never the train-eval recordings, which choose checkpoints
    p.add_argument("--model", nargs="+", default=["cv"], choices=("cv", "ca", "centre", "rpm"),
                   help="filters to fit (default cv)")
    p.add_argument("--init", default=DEFAULT_PRESET, help="starting parameters: preset or JSON file")
    _ranged(p, SECONDS, "--horizon", type=float, default=max(HORIZONS_S),
            help=f"horizon of the objective, s (default {max(HORIZONS_S):g})")
    _ranged(p, COUNT, "--steps", type=int, default=FitConfig.max_steps, help="max Adam steps")
    _ranged(p, NumberRange(0, low_open=True), "--lr", type=float, default=FitConfig.learning_rate,
            help="Adam learning rate (log space)")
    p.add_argument("--out", type=Path, default=Path("kalman_params.json"), help="output JSON")
    _add_file_force_arg(p)
    p.set_defaults(func=cmd_fit_kalman)


def cmd_fit_kalman(args: argparse.Namespace) -> None:
    _horizon_steps(args.data, args.horizon)  # checked before the windows load
    config = FitConfig(horizon_s=args.horizon, max_steps=args.steps,
                       learning_rate=args.lr, seed=args.seed)
    from dronecast.pipeline.stages import fit_filters

    windows, report = _windows(args, "train")
    meta = {"data": str(args.data), "part": "train", "horizon_s": args.horizon}
    results = fit_filters(windows, args.out, tuple(args.model), args.init, config, meta, root=args.data,
                          force=args.force)
    for model, info in results.items():
        print(f"{model}: validation J {info['initial_validation_j']:.3f} → {info['best_validation_j']:.3f} "
              f"after {info['steps']} steps on {info['fit_windows']} + {info['validation_windows']} windows")
        if "note" in info:
            print(f"  {info['note']}")
        for name, value in info["parameters"].items():
            print(f"  {name:22s} {value:.8g}")
    print(f"parameters written to {args.out}")
    _print_report(report)


def _add_synth_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast synth`` and its options."""
    p = sub.add_parser("synth", help="write a synthetic FRED root (annotations, events, frames, splits)",
                       description="Simulate multirotor flights and their events and write them in FRED's layout: "
                                   "<id>/coordinates.txt, Event/events.raw (+ .tmp_index), Event/Frames/*.png, "
                                   "Event_YOLO/*.txt and dataset_splits/. See docs/synthetic.md.")
    p.add_argument("out", type=Path, help="folder to write the FRED root into")
    _ranged(p, COUNT, "--recordings", type=int, default=SYNTH_RECORDINGS,
            help=f"number of recordings (default {SYNTH_RECORDINGS})")
    _ranged(p, SYNTH_SECONDS_RANGE, "--seconds", type=float, default=SYNTH_SECONDS,
            help=f"seconds per recording (default {SYNTH_SECONDS:g})")
    _ranged(p, NumberRange(0, what="a finite rate"), "--noise-rate", type=float, default=SensorConfig.noise_rate_hz,
                   help=f"background events per second over the frame (default {SensorConfig.noise_rate_hz:g})")
    p.add_argument("--annotations-only", action="store_true", help="write no Event/ or Event_YOLO/ files")
    _add_force_arg(p)
    _ranged(p, SEED, "--seed", type=int, default=0, help="seed of the flights and events (default 0)")
    p.set_defaults(func=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> None:
    from dronecast.synth.write import SynthConfig, write_synthetic_fred

    sensor = SensorConfig(noise_rate_hz=args.noise_rate)
    cfg = SynthConfig(recordings=args.recordings, duration_s=args.seconds, seed=args.seed, sensor=sensor,
                      events=not args.annotations_only)
    write_synthetic_fred(args.out, cfg, progress=True, force=args.force)
    print(f"synthetic FRED ({args.recordings} recordings × {args.seconds:g} s) written to {args.out}")


def _add_import_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast import`` and its options."""
    from dronecast.datasets.imports import ANTI_UAV_FPS

    p = sub.add_parser("import", help="a real box-track dataset (Anti-UAV410, MOT-style gt.txt) as a root",
                       description="Write a dataset of box tracks as a root every command reads: <id>/coordinates.txt "
                                   "at the labels' true times, dataset_splits/canonical/ (train, test, and the "
                                   "validation part as train-eval) and dronecast_root.json (sensor size, label rate, "
                                   "which sequence each id is). See docs/data.md.")
    formats = p.add_subparsers(dest="format", required=True, metavar="FORMAT", help="anti-uav or mot")
    for name, text in (("anti-uav", "Anti-UAV410: SRC/{train,val,test}/ holding "
                                    "<sequence>.txt files of x,y,w,h per frame (0,0,0,0: not visible; the annos "
                                    "layout) or <sequence>/IR_label.json folders (the release's exist, gt_rect); "
                                    "thermal 640x512"),
                       ("mot", "MOT-style ground truth: one folder per sequence with gt/gt.txt or gt.txt "
                               "(frame,id,x,y,w,h[,conf,...]) and, optionally, MOTChallenge's seqinfo.ini, in "
                               "SRC/{train,val,test}/ or SRC/")):
        q = formats.add_parser(name, help=text, description=text)
        q.add_argument("src", type=Path, help="the dataset's annotation folder")
        q.add_argument("out", type=Path, help="root folder to write (new, empty, or an earlier import of it)")
        _ranged(q, NumberRange(0, low_open=True, high=10_000, what="a frame rate (Hz)"), "--fps", type=float,
                default=ANTI_UAV_FPS if name == "anti-uav" else None,
                help="label (video frame) rate" + (" (default 25, the Anti-UAV rig's)" if name == "anti-uav" else
                                                   "; default: each sequence's seqinfo.ini frameRate"))
        if name == "mot":
            _ranged(q, NumberRange(1, high=100_000, what="a size in px"), "--size", type=int, nargs=2,
                    metavar=("W", "H"), help="sensor width and height, px; default: each sequence's seqinfo.ini "
                                             "imWidth and imHeight")
        _ranged(q, NumberRange(0, high=0.99, what="a share"), "--hold-out", type=float,
                default=0.0, metavar="SHARE",
                help="for a source without a test part: move this share of the train sequences (seeded) to the test "
                     "list, as docs/real.md's figures do with 0.2 (default 0: none)")
        _add_force_arg(q)
        q.set_defaults(func=cmd_import)


def cmd_import(args: argparse.Namespace) -> None:
    from dronecast.datasets.imports import import_anti_uav, import_mot

    if args.format == "anti-uav":
        d = import_anti_uav(args.src, args.out, args.fps, args.force, args.hold_out)
    else:
        d = import_mot(args.src, args.out, args.fps, args.size and tuple(args.size), args.force, args.hold_out)
    parts = ", ".join(f"{n} {part}" for part, n in d["parts"].items() if n)
    n_held = len(d["held_out"]["recordings"]) if "held_out" in d else 0
    held = f"; the test part is {n_held} train sequence{'' if n_held == 1 else 's'} held out" if n_held else ""
    count = len(d["recordings"])
    print(f"{d['source']}: {count} sequence{'' if count == 1 else 's'} ({parts}{held}), {d['sensor_px'][0]}×"
          f"{d['sensor_px'][1]} px at {d['label_rate_hz']:g} Hz, written to {args.out}")
    if not d["parts"].get("test"):
        print(f"no test part in {args.src}: {args.out}/dataset_splits/canonical/test_split.txt is empty; train and "
              "evaluate --split train-eval work, and --hold-out 0.2 would hold a test part out of the train "
              "sequences", file=sys.stderr)


def _add_windows_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast windows`` and its options."""
    p = sub.add_parser("windows", help="count (and optionally save) the forecast windows of a split",
                       description=f"Build the windows of a split ({HISTORY_BOXES} history boxes and 0.8 s of future "
                                   "ones at the root's label rate: 24 at FRED's 30 Hz) and report their number.")
    _add_data_args(p, "train")
    p.add_argument("--out", type=Path, help="save the window arrays as .npz")
    _add_file_force_arg(p)
    p.set_defaults(func=cmd_windows)


def cmd_windows(args: argparse.Namespace) -> None:
    import numpy as np

    windows, report = _windows(args)
    recs = np.unique(windows.recording)
    print(f"{len(windows)} windows from {len(recs)} recordings ({args.split_list} {args.split})")
    if args.out:
        from dronecast.windows import save_windows

        save_windows(windows, args.out, args.force)
        print(f"windows written to {args.out}")
    _print_report(report)


def _add_prepare_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast prepare`` and its options."""
    p = sub.add_parser("prepare", help="compute windows and their CSTR / event-frame cutouts for a split",
                       description="Compute the windows of a split and their event inputs (64x64 cutouts of CSTR "
                                   "and event frames), stored as memory-mapped uint8 arrays with a manifest. "
                                   "Parallel over recordings; rerunning resumes; a changed configuration is refused.")
    _add_data_args(p, "train", data_help=FRED_DATA_HELP)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--inputs", nargs="+", default=list(EVENT_INPUTS), choices=EVENT_INPUTS,
                   help="CSTR and/or event-frame cutouts (default both)")
    # the kernel packs event times into 38 bits: a minute (dronecast.inputs.cstr.CutoutConfig)
    _ranged(p, NumberRange(0, low_open=True, high=60, what="a finite number of seconds"), "--window-s", type=float,
            default=CSTR_WINDOW_S, help=f"CSTR trailing window, s (default {CSTR_WINDOW_S:g})")
    _add_clock_arg(p)
    _ranged(p, COUNT, "--workers", type=int, default=None, help="processes (default: up to 4)")
    p.add_argument("--shard", metavar="K/N",
                   help="prepare only every N-th recording from the K-th (1 <= K <= N) into OUT/shard-K-of-N, e.g. "
                        "one job of a cluster job array; once all N have run, OUT is read as one store")
    _add_force_arg(p)
    p.set_defaults(func=cmd_prepare)


def cmd_prepare(args: argparse.Namespace) -> None:
    from dronecast.inputs.cstr import CutoutConfig
    from dronecast.inputs.prepare import PrepareConfig, parse_shard, prepare, shard_folder

    config = PrepareConfig(part=args.split, split=_split_config(args), inputs=tuple(args.inputs),
                           cutout=CutoutConfig(window_s=args.window_s), clock=_clock(args))
    shard = parse_shard(args.shard) if args.shard else None
    manifest = prepare(args.data, args.out, config, workers=args.workers, force=args.force, shard=shard)
    where = shard_folder(args.out, shard) if shard else args.out
    print(f"{manifest['total_windows']} windows of {len(manifest['windows'])} recordings prepared in {where}")
    for rec, note in sorted(manifest["notes"].items(), key=lambda kv: int(kv[0])):
        print(f"  recording {rec}: {note}")
    if manifest["skipped"]:
        print(manifest["skipped"], file=sys.stderr)


def _train_source(args: argparse.Namespace):
    """--data or --prepared: a prepared store fixes its windows, so no cap may be given with it."""
    from dataclasses import replace

    from dronecast.pipeline.stages import DataSource

    if args.prepared is None:
        split = replace(_split_config(args), train_cap=SPLIT_DEFAULTS.train_cap if args.train_cap is None
                        else args.train_cap, train_eval_cap=SPLIT_DEFAULTS.train_eval_cap
                        if args.train_eval_cap is None else args.train_eval_cap)
        return DataSource(args.data, None, split)
    caps = (("--train-cap", args.train_cap), ("--train-eval-cap", args.train_eval_cap))
    given = [flag for flag, value in caps if value is not None]
    if given:
        raise DronecastError(f"{' and '.join(given)} cannot be used with --prepared: the prepared windows were capped "
                             "by 'dronecast prepare'", args.prepared)
    return DataSource.from_prepared(args.data, args.prepared)


def _add_train_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast train`` and its options."""
    p = sub.add_parser("train", help="train a learned row: the paper's residual forecasters (linear, mlp, cnn-ef, "
                                     "cnn-cstr) or FRED's sequence models (lstm, transformer, cnn-transformer)",
                       description="Train a residual Kalman forecaster: AdamW, batch 128, Smooth-L1, clipping at 10; "
                                   "best checkpoint on train-eval; test metrics at the end. Box-only models read "
                                   "--data; event models need --prepared DIR with DIR/train, DIR/train-eval and "
                                   "DIR/test from 'dronecast prepare'. Runs under torchrun with DDP.")
    _add_data_args(p, None, data_required=False, caps=(None, None),
                   caps_default=(f"default {SPLIT_DEFAULTS.train_cap} with --data; with --prepared, prepare's",
                                 f"default {SPLIT_DEFAULTS.train_eval_cap} with --data; with --prepared, prepare's"))
    p.add_argument("--prepared", type=Path, help="folder with prepared train/, train-eval/ and test/")
    p.add_argument("--model", required=True, choices=MODEL_ROWS,
                   help="Table 1 row: linear (FS centre pos+vel), mlp (boxes+FS), cnn-cstr / cnn-ef (events too); "
                        "FRED's baselines, no Kalman prior: lstm, transformer (boxes), cnn-transformer (EF+boxes)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    _ranged(p, SECONDS, "--horizon", type=float, default=max(HORIZONS_S),
            help=f"forecast horizon, s (default {max(HORIZONS_S):g})")
    _ranged(p, COUNT, "--epochs", type=int, default=TrainConfig.epochs, help=f"default {TrainConfig.epochs}")
    p.add_argument("--kalman-params", default=DEFAULT_PRESET,
                   help=f"CV filter the residual starts from: preset or fit-kalman JSON (default {DEFAULT_PRESET})")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--subset", type=Path, help="train only on the windows of this subset file (dronecast decorrelate)")
    _add_force_arg(p)
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> None:
    if args.data is not None:
        _horizon_steps(args.data, args.horizon)
    from dronecast.pipeline.stages import has_test_part, train_row
    from dronecast.residual.run import TEST_METRICS

    source = _train_source(args)
    config = TrainConfig(epochs=args.epochs, seed=args.seed)  # its steps: the windows train_row cuts to args.horizon
    # a root without a test part (an imported dataset whose test annotations are kept apart) trains all the same
    json_out = args.out / TEST_METRICS if has_test_part(source) else None
    best, results = train_row(args.out, args.model, args.horizon, source, args.kalman_params, config,
                              args.subset, device=args.device, resume=args.resume, force=args.force,
                              test_json=json_out)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if "ade_center_px" not in best:
        raise DronecastError("no epoch gave a finite train-eval loss, so no checkpoint was kept", args.out)
    print(f"best epoch {best['epoch']}: train-eval ADE_C {best['ade_center_px']:.2f} px")
    if results is None:
        print("the root's test list is empty: no test metrics (score another root with 'dronecast evaluate')")
        return
    print(f"\ntest split ({next(iter(results.values()))['windows']} windows), beside the baselines:\n")
    _print_results({f"{args.horizon:g}": results}, json_out, source.frame.sensor_px)
    _say_where_the_row_gave_way(results)


def _add_evaluate_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast evaluate`` and its options."""
    p = sub.add_parser("evaluate", help="a trained run beside the CV/CA Kalman and last-four baselines",
                       description="Evaluate a run's best checkpoint and the baselines on the same windows. "
                                   "Beside the row, '<row>, outcome-gated': per track, the row only once its "
                                   "forecasts there, scored as their labels arrived, beat the CV filter's (as the "
                                   "online Forecaster does by default); points only.")
    p.add_argument("run", type=Path, help="run folder written by 'dronecast train', or a pretrained forecaster's name "
                   "('dronecast pretrained' lists them)")
    p.add_argument("--split", default="test", choices=PARTS,
                   help="part to evaluate on, with the run's own split configuration (default test)")
    p.add_argument("--subset", type=Path, help="evaluate only the windows of this subset file")
    p.add_argument("--data", type=Path,
                   help="score the run on another root's part instead (another dataset, sensor or label rate: "
                        "the row's forecasts as points, the baselines calibrated on that root's train-eval); "
                        + DATA_HELP)
    p.add_argument("--json", type=Path, help="write the results as JSON here")
    _add_file_force_arg(p)
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from dronecast.deploy.pretrained import is_pretrained, resolve_run

    args.run = resolve_run(args.run)
    if is_pretrained(args.run) and args.data is None:
        raise DronecastError("a pretrained forecaster has no data of its own: give --data ROOT to score it on")
    from dronecast.pipeline.stages import run_horizon_s, score_run
    from dronecast.residual.run import read_run_description, run_frame

    desc = read_run_description(args.run)
    horizon = run_horizon_s(desc)
    results, calibrated_on = score_run(args.run, args.split, args.subset, args.json, force=args.force,
                                       data_root=args.data)
    sensor = Root.open(args.data) if args.data else None
    _print_results({f"{horizon:g}": results}, args.json, (sensor.frame if sensor else run_frame(desc)).sensor_px,
                   calibrated_on)
    _say_where_the_row_gave_way(results)


def _say_where_the_row_gave_way(results: dict) -> None:
    """One line each on stderr: how often the outcome-gated row used the row, and where it abstained."""
    used = next((m["row_used"] for m in results.values() if "row_used" in m), None)
    outside = next((m["outside_training_range"] for m in results.values() if "outside_training_range" in m), 0.0)
    if used is not None:
        why = ("" if used > 0 else
               ": the row abstained on every window (outside its training range), so it was never ahead" if outside == 1
               else ": in no track segment had the row's scored forecasts beaten the filter's (a segment starts on the "
               "filter, and a forecast is scored only once its horizon's labels are in)")
        print(f"dronecast: behind the outcome gate (per track segment, the row only once its scored forecasts there "
              f"beat the CV filter's) the row forecast {used:.1%} of these windows, the CV filter the rest{why}",
              file=sys.stderr)
    if outside > 0:
        print(f"dronecast: on {outside:.1%} of these windows the inputs lie outside the row's training range: there "
              "it gives the CV filter's forecast", file=sys.stderr)


def _add_export_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast export`` and its options."""
    p = sub.add_parser("export", help="a trained run as one ONNX or TorchScript graph, to run without dronecast",
                       description="Export a run's row, its calibrated spread included, for its own label grid: "
                                   f"history_boxes [B,{HISTORY_BOXES},4] (and image [B,3,64,64] for CNN rows) -> "
                                   "boxes, std [B,T,4], normalized. ONNX needs pip install 'dronecast[export]'; see "
                                   "examples/run_onnx.py for running it with ONNX Runtime alone.")
    p.add_argument("run", type=Path, help="run folder written by 'dronecast train', or a pretrained forecaster's name "
                   "('dronecast pretrained' lists them)")
    p.add_argument("--format", default="onnx", choices=("onnx", "torchscript"), help="default onnx")
    p.add_argument("--out", type=Path, help="file or folder to write (default: the run folder)")
    _add_file_force_arg(p)
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> None:
    from dronecast.deploy.pretrained import is_pretrained, resolve_run

    args.run = resolve_run(args.run)
    if is_pretrained(args.run) and args.out is None:
        raise DronecastError("a pretrained forecaster's folder is part of the installation: give --out")
    from dronecast.deploy.export import export_run
    path = export_run(args.run, args.out or args.run, args.format, force=args.force)
    print(f"{path} (inputs and outputs: {path.name}.json)")


def _add_show_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast show`` and its options."""
    p = sub.add_parser("show", help="watch forecasts over a recording: a video (MP4/GIF), or a real-time replay",
                       description="Stream a recording's labels (and the events or event frames a CNN row reads) "
                                   "through the CV filter and each --run, and draw every label time over the event "
                                   "frame: history blue, ground truth green, CV cyan, trained rows yellow (then "
                                   "orange, pink). --replay instead streams at the recording's pace and prints the "
                                   "latency and running ADE.")
    p.add_argument("--data", required=True, type=Path, help=DATA_HELP)
    p.add_argument("--recording", required=True, type=int, help="recording id")
    _ranged(p, NumberRange(0, what="a finite number of seconds"), "--start", type=float, default=0.0,
            help="first label time shown, s (default 0)")
    _ranged(p, SECONDS, "--seconds", type=float, default=10.0, help="how long, s (default 10)")
    p.add_argument("--run", type=Path, action="append", default=[],
                   help="a trained run folder or pretrained forecaster's name to show (repeatable)")
    p.add_argument("--kalman-params", default=DEFAULT_PRESET,
                   help=f"the CV filter's parameters (default {DEFAULT_PRESET})")
    p.add_argument("--out", type=Path, help="video to write: .mp4 (H.264) or .gif")
    p.add_argument("--replay", action="store_true", help="stream in real time and print latency and ADE instead")
    _ranged(p, NumberRange(0), "--speed", type=float, default=1.0,
            help="replay pace, × real time (0: as fast as possible)")
    p.add_argument("--device", default="cpu", help="device of the trained rows (default cpu)")
    _add_clock_arg(p)
    p.set_defaults(func=cmd_show)


def cmd_show(args: argparse.Namespace) -> None:
    from dronecast.deploy.pretrained import resolve_run

    folders = Root.open(args.data).recordings()
    if args.recording not in folders:
        raise DronecastError(f"no recording {args.recording} (it has {len(folders)}: "
                             f"{', '.join(map(str, sorted(folders)[:8]))}{'…' if len(folders) > 8 else ''})", args.data)
    if args.out is None and not args.replay:
        raise DronecastError("give --out FILE.mp4 or FILE.gif, or --replay")
    from dronecast.deploy.show import replay, replay_summary_line, show, shown_forecasters

    frame = Root.open(args.data).frame  # its label rate and sensor: the video's pace and size
    forecasters = shown_forecasters(list(map(resolve_run, args.run)), args.kalman_params, frame, args.device)
    folder, clock = folders[args.recording], _clock(args)
    if args.replay:
        print(replay_summary_line(replay(folder, forecasters, args.start, args.seconds, args.speed, clock,
                                         frame=frame)))
        return
    count, last_s = show(folder, forecasters, args.out, args.start, args.seconds, clock,
                         title=f"recording {args.recording}", frame=frame)
    periods = round(args.seconds / frame.label_period_s)
    end = f"; its labels end at {last_s:.2f} s" if args.start + args.seconds > last_s + frame.label_period_s else ""
    gaps = (f"; {periods - count} of the range's {periods} label periods have no label{end}, so the video lasts "
            f"{count * frame.label_period_s:.1f} s" if count < periods else "")
    print(f"{args.out}: {count} frames at {frame.label_rate_hz:.4g} fps, one per label time in [{args.start:g}, "
          f"{args.start + args.seconds:g}) s{gaps}")


def _add_table1_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast table1`` and its options."""
    p = sub.add_parser("table1", help="train every Table 1 row for both horizons and write the table",
                       description="Prepare inputs, train linear, mlp, cnn-ef and cnn-cstr for 0.4 s and 0.8 s, and "
                                   "evaluate them beside the baselines on the test split; every stage is cached in "
                                   "--out. --scale small caps the windows (4k train) and trains 4 epochs for CPUs.")
    _add_data_args(p, None, caps=(None, None), caps_default=("default: the scale's", "default: the scale's"),
                   data_help=FRED_DATA_HELP)
    p.add_argument("--out", type=Path, required=True, help="output folder (cached stages; rerun to resume)")
    p.add_argument("--scale", choices=("demo", "small", "paper"), default="small",
                   help="window caps and epochs: demo 2k/3, small 4k/4, paper 80k/20 (default small)")
    p.add_argument("--rows", nargs="+", choices=MODEL_ROWS,
                   help="learned rows to train (default: every one; the Kalman rows are always scored)")
    _ranged(p, COUNT, "--epochs", type=int, help="override the scale's epochs")
    p.add_argument("--kalman-params", default=DEFAULT_PRESET,
                   help=f"filter parameters: preset or fit-kalman JSON (default {DEFAULT_PRESET})")
    p.add_argument("--device", default="cpu", help="torch device for training: cpu, cuda (default cpu)")
    _ranged(p, COUNT, "--workers", type=int, default=None, help="processes for preparing inputs (default: up to 4)")
    _add_clock_arg(p)
    _add_force_arg(p)
    p.set_defaults(func=cmd_table1)


def cmd_table1(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from dronecast.pipeline.table1 import run_table1, scaled
    from dronecast.report.tables import table1_markdown

    scale = scaled(args.scale)  # its caps, rows and epochs unless given
    split = replace(_split_config(args), train_cap=args.train_cap or scale.split.train_cap,
                    train_eval_cap=args.train_eval_cap or scale.split.train_eval_cap)
    config = scaled(args.scale, rows=tuple(args.rows or scale.rows), epochs=args.epochs or scale.epochs,
                    split=split, kalman_params=args.kalman_params, device=args.device, seed=args.seed,
                    clock=_clock(args))
    results = run_table1(args.data, args.out, config, workers=args.workers, force=args.force)
    print(table1_markdown(results, Root.open(args.data).frame.sensor_px))
    print(f"tables written to {args.out}/table1.md and table1.tex")


def _add_decorrelate_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast decorrelate`` and its options."""
    p = sub.add_parser("decorrelate", help="greedy decorrelation of a split's windows (and a random reference)",
                       description="Remove windows greedily until the motion-prior score (mean |rho| + mean R2 of "
                                   "the prior features for the fitted accelerations) is lowest at the keep fraction; "
                                   "writes OUT/decorrelated.json, OUT/random.json (same size) and OUT/stats.json.")
    _add_data_args(p, "train")
    p.add_argument("--out", type=Path, required=True, help="folder for decorrelated.json, random.json, stats.json")
    _ranged(p, NumberRange(0, low_open=True, high=1, what="a fraction"), "--keep", type=float,
            default=DecorrelationConfig.keep_fraction,
            help=f"fraction of the windows kept (default {DecorrelationConfig.keep_fraction:g})")
    _ranged(p, COUNT, "--candidates", type=int, default=DecorrelationConfig.candidates,
            help=f"candidates per step (default {DecorrelationConfig.candidates})")
    _add_force_arg(p)
    p.set_defaults(func=cmd_decorrelate)


def cmd_decorrelate(args: argparse.Namespace) -> None:
    from dronecast.pipeline.stages import decorrelate_command

    config = DecorrelationConfig(keep_fraction=args.keep, candidates=args.candidates, seed=args.seed)
    windows, report = _windows(args)
    print(f"decorrelating {len(windows)} {args.split} windows to {args.keep:g} of them …")
    meta = {"root": str(args.data.resolve()), "split": args.split_list, "part": args.split}
    stats = decorrelate_command(windows, args.out, config, meta, args.force)
    for name in ("pool", "decorrelated", "random"):
        print(f"  {name:12s} mean |rho| {stats[name]['mean_abs_rho']:.3f}  R2 {stats[name]['mean_r2']:.3f}")
    print(f"subsets written to {args.out} (decorrelated.json, random.json, stats.json)")
    _print_report(report)


def _add_analyze_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast analyze`` and its options."""
    p = sub.add_parser("analyze", help="motion-prior analysis: mean |rho|, R2, acceleration fields, Table 2",
                       description="Fit constant accelerations per window, report mean |rho| and ridge R2 of the "
                                   "prior features, draw the acceleration fields (PNG) and Table 2; with --subsets "
                                   "DIR (holding DIR/<part>/decorrelated.json) also after decorrelation.")
    _add_data_args(p, None)
    p.add_argument("--parts", nargs="+", default=["train", "test"], choices=PARTS,
                   help="split parts to analyze (default train test)")
    p.add_argument("--subsets", type=Path, help="folder of 'dronecast decorrelate' outputs, one per part")
    p.add_argument("--out", type=Path, required=True, help="folder for the figures, table2.md/.tex, motion_prior.json")
    _add_force_arg(p)
    p.set_defaults(func=cmd_analyze)


def cmd_analyze(args: argparse.Namespace) -> None:
    from dronecast.pipeline.stages import analyze_command
    from dronecast.report.tables import table2_markdown

    stats, reports = analyze_command(args.data, tuple(args.parts), _split_config(args), args.out, args.subsets,
                                     args.force)
    for report in reports:
        _print_report(report)
    print(table2_markdown(stats))
    print(f"figures and tables written to {args.out}")


def _add_compare_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast compare`` and its options."""
    p = sub.add_parser("compare", help="motion statistics of FRED roots side by side (is a synthetic FRED realistic?)",
                       description="Speed, acceleration, jerk, turn rate and box-size distributions, acceleration "
                                   "autocorrelation, the CA/CV and last-four/CV ratios at 0.4 and 0.8 s and the "
                                   "motion-prior R² and |rho| of every root's windows, in one table "
                                   "(OUT/compare.md, .json) and one figure (OUT/compare.png). For example your FRED "
                                   "copy against 'dronecast synth' output.")
    p.add_argument("roots", nargs="+", metavar="NAME=ROOT", help="roots to compare, each NAME=PATH or a PATH")
    p.add_argument("--out", type=Path, required=True, help="folder for compare.md, compare.json, compare.png")
    _ranged(p, COUNT, "--cap", type=int, default=COMPARE_CAP,
            help=f"windows per root: whole recordings in a seeded order until this many (default {COMPARE_CAP})")
    p.add_argument("--kalman-params", default=DEFAULT_PRESET, help="filters of the ratios: preset or JSON")
    _ranged(p, SEED, "--seed", type=int, default=0, help="seed of the recording order (default 0)")
    p.add_argument("--skip-bad-lines", action="store_true", help="skip malformed annotation lines, counted")
    _add_force_arg(p)
    p.set_defaults(func=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> None:
    roots = {}
    for text in args.roots:
        name, _, path = text.partition("=") if "=" in text else (None, "", text)  # a path may hold "="
        path = Path(path)
        roots[name or path.name or str(path)] = path
    if len(roots) < 2:
        raise DronecastError("give two or more roots with distinct names (NAME=PATH)")
    for root in roots.values():  # a wrong root fails before the output folder is claimed (and torch loads)
        Root.open(root).recordings()
    from dronecast.diagnostics.realism import compare_markdown
    from dronecast.pipeline.stages import compare

    stats = compare(roots, args.out, args.kalman_params, args.cap, args.seed, args.skip_bad_lines, args.force)
    print(compare_markdown(stats))
    print(f"table and figure written to {args.out} (compare.md, compare.json, compare.png)")


def _add_reproduce_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast reproduce`` and its options."""
    p = sub.add_parser("reproduce", help="the whole paper on a FRED root: Tables 1-4, Figures 1-3, report.md",
                       description="Fit the Kalman baselines, prepare inputs, train every row for both horizons, "
                                   "run the motion-prior diagnostics, decorrelation and the decorrelated experiments, "
                                   "and write OUT/report.md with the tables (Markdown and LaTeX) and figures. Every "
                                   "stage is cached: rerunning redoes only unfinished stages. --scale paper uses the "
                                   "paper's protocol (80k/20k caps, 20 epochs; meant for a GPU), small and demo less.")
    p.add_argument("--data", required=True, type=Path, help=FRED_DATA_HELP)
    p.add_argument("--out", required=True, type=Path,
                   help="output folder; rerunning with the same one resumes, another configuration is refused")
    p.add_argument("--scale", choices=("demo", "small", "paper"), default="small",
                   help="demo: 2k/500 windows, 3 epochs; small: 4k/1k, 4 epochs; paper: 80k/20k, 20 epochs "
                        "(default small)")
    p.add_argument("--device", default="cpu", help="torch device for training: cpu, cuda (default cpu)")
    _ranged(p, COUNT, "--workers", type=int, default=None, help="processes for preparing inputs (default: up to 4)")
    _add_clock_arg(p)
    _add_force_arg(p)
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> None:
    from dronecast.pipeline.reproduce import reproduce

    report = reproduce(args.data, args.out, args.scale, args.device, args.workers, clock=_clock(args), force=args.force)
    print(f"report written to {report}")


def _add_demo_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast demo`` and its options."""
    p = sub.add_parser("demo", help="reproduce the paper on a freshly generated small synthetic FRED",
                       description="Run the main job on the embedded default: write a small synthetic FRED in "
                                   "FRED's layout and run 'dronecast reproduce --scale demo' on it (Tables 1-4, "
                                   "Figures 1-3, report.md).")
    p.add_argument("--out", type=Path, default=Path("dronecast-demo"), help="output folder (default dronecast-demo)")
    # three: a test recording and two train ones, one of them held out as train-eval
    _ranged(p, NumberRange(3, what="a whole number"), "--recordings", type=int, default=DEMO_RECORDINGS,
            help=f"synthetic recordings, at least 3 (default {DEMO_RECORDINGS})")
    _ranged(p, SYNTH_SECONDS_RANGE, "--seconds", type=float, default=DEMO_SECONDS,
            help=f"seconds per recording (default {DEMO_SECONDS:g})")
    _ranged(p, COUNT, "--workers", type=int, default=None,
            help="processes for writing the data and preparing inputs (default: up to 4)")
    _ranged(p, SEED, "--seed", type=int, default=0, help="seed of the synthetic flights and events (default 0)")
    _add_force_arg(p)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> None:
    from dronecast.pipeline.reproduce import demo

    report = demo(args.out, args.recordings, args.seconds, args.seed, args.workers, args.force)
    print(f"\nthe whole paper on synthetic FRED: open {report}")


def _add_pretrained_parser(sub: argparse._SubParsersAction) -> None:
    """``dronecast pretrained``."""
    p = sub.add_parser("pretrained", help="list the forecasters shipped with dronecast (usable as RUN by evaluate, "
                                          "show, export, and Forecaster.from_pretrained)",
                       description="List the pretrained forecasters: the camera each is for, its training data and "
                                   "what it measured (model cards: docs/pretrained.md).")
    p.set_defaults(func=cmd_pretrained)


def cmd_pretrained(args: argparse.Namespace) -> None:
    from dronecast.deploy.pretrained import CATALOGUE

    for p in CATALOGUE.values():
        print(f"{p.name}\n  camera:     {p.camera}\n  trained on: {p.trained_on}\n  measured:   {p.measured}\n"
              f"  folder:     {p.run}")


# in the order --help lists them
SUBCOMMAND_PARSERS = (_add_demo_parser, _add_reproduce_parser, _add_baselines_parser, _add_fit_kalman_parser,
                      _add_prepare_parser, _add_train_parser, _add_evaluate_parser, _add_export_parser,
                      _add_pretrained_parser,
                      _add_show_parser, _add_table1_parser, _add_decorrelate_parser, _add_analyze_parser,
                      _add_compare_parser, _add_windows_parser, _add_import_parser, _add_synth_parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dronecast",
        description="Forecast drone bounding boxes on FRED: optimized Kalman baselines, residual models, diagnostics.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add_parser in SUBCOMMAND_PARSERS:
        add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        check_numbers(args)  # before the command claims an output folder or loads torch
        check_inputs(args)
        if getattr(args, "device", None) is not None:
            check_device(args.device)
        args.func(args)
    except DronecastError as exc:
        print(f"dronecast: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"dronecast: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dronecast: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
