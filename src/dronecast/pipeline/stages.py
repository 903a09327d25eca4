"""The stages of the work, each defined once: ``cli`` maps arguments onto them, ``reproduce`` and
``table1`` compose them.

    windows      :func:`dronecast.windows.split_windows`
    fit          :func:`fit_filters`           CV/CA/centre/RPM noise on the train part → kalman_params.json
    baselines    :func:`dronecast.evaluation.protocol.score`   any methods on the same windows → results JSON
                 (:func:`dronecast.evaluation.protocol.rpm_method`: the RPM-modulated centre filter, reads events)
    prepare      :func:`dronecast.inputs.prepare.prepare`
    train        :func:`train_row`             one residual row → run folder
    evaluate     :func:`score_run`             a run beside the baselines → results JSON
    decorrelate  :func:`decorrelate`           decorrelated + random subsets, stats.json
    analyze      :func:`analyze`               motion-prior statistics, Table 2, acceleration fields
    compare      :func:`compare`               two or more roots' motion statistics side by side
    tables, figures: :mod:`dronecast.report.tables`, :mod:`dronecast.report.figures`

Each takes its configuration and returns what it wrote or computed; none prints unless asked to.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dronecast.configs import DecorrelationConfig, FitConfig, TrainConfig
from dronecast.constants import COMPARE_CAP
from dronecast.datasets.fred.layout import NO_SPLIT_LISTS
from dronecast.datasets.root import FRED_FRAME, Frame, Root
from dronecast.diagnostics.decorrelate import greedy_decorrelate, random_subset
from dronecast.diagnostics.motion_prior import fit_constant_acceleration, predictability, prior_features
from dronecast.diagnostics.realism import compare_markdown, motion_statistics
from dronecast.errors import DronecastError
from dronecast.evaluation.protocol import baseline_forecasters, calibration_part, results_files, score
from dronecast.filters.fit import fit_kalman_noise, kept_start_note
from dronecast.filters.params import (
    CENTRE_MODELS,
    CENTRE_START,
    DEFAULT_PRESET,
    PRESETS,
    KalmanParams,
    load_kalman_params,
    save_kalman_params,
)
from dronecast.filters.rpm_kalman import fit_centre_kalman
from dronecast.inputs.rpm import window_rpm
from dronecast.inputs.store import open_prepared
from dronecast.outputs import (
    check_output_files,
    output_folder,
    output_set_intact,
    write_json,
    write_output_files,
    write_text,
)
from dronecast.report.figures import acceleration_fields, realism_figure, reliability_writers
from dronecast.report.tables import table2_latex, table2_markdown
from dronecast.residual.data import ForecastData, load_split, predict
from dronecast.residual.gate import gated_forecasts
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import (
    UNCERTAINTY_FILE,
    has_uncertainty,
    load_model,
    predict_distribution,
    run_cv_filter,
    run_frame,
    run_inputs,
    run_kalman_params,
)
from dronecast.residual.train import fit_run_uncertainty, rank_device, train_model
from dronecast.subsets import part_masks, save_subset
from dronecast.windows import SplitConfig, WindowConfig, WindowReport, Windows, recording_windows, split_windows


@dataclass(frozen=True)
class DataSource:
    """Where a row's windows come from: a FRED root (box-only rows), a folder of prepared parts
    ``<prepared>/{train,train-eval,test}`` (event rows; every row is then scored on its windows), and
    the split that cuts both."""

    data: Path | None = None
    prepared: Path | None = None
    split: SplitConfig = field(default_factory=SplitConfig)

    @classmethod
    def from_prepared(cls, data: Path | None, prepared: Path) -> DataSource:
        """Prepared parts, cut by the split they were prepared with (their manifest's)."""
        return cls(data, prepared, SplitConfig(**open_prepared(prepared / "train").manifest["config"]["split"]))

    @property
    def frame(self) -> Frame:
        """The sensor and label rate of the windows: the root's (prepared parts: FRED's)."""
        return Root.open(self.data).frame if self.data else FRED_FRAME

    def load(self, model: ResidualConfig, part: str, horizon_s: float, subset: Path | None = None) -> ForecastData:
        """One part's windows (and the model's event inputs), within ``subset`` when given."""
        return load_split(model, part, self.frame.horizon_steps(horizon_s), self.data, self.prepared, self.split,
                          subset)

    def as_dict(self) -> dict:
        return {"data": str(self.data) if self.data else None,
                "prepared": str(self.prepared) if self.prepared else None, "split": asdict(self.split)}

    @classmethod
    def from_dict(cls, d: dict) -> DataSource:
        return cls(Path(d["data"]) if d.get("data") else None, Path(d["prepared"]) if d.get("prepared") else None,
                   SplitConfig(**d["split"]))


def start_params(init: dict[str, KalmanParams], model: str, source: str) -> KalmanParams:
    """The starting point of a fit: the model's own set, or for CA the CV set plus acceleration noise."""
    if model in init:
        return init[model]
    if model == "ca" and "cv" in init:
        return init["cv"].with_model("ca", initial_acc_std=0.05, process_acc_std=0.05)
    raise DronecastError(f"{source} has no {model} parameters to start from")


def fit_filters(train_windows: Windows, out: Path, models: tuple[str, ...] = ("cv", "ca"),
                init: str = DEFAULT_PRESET, config: FitConfig = FitConfig(), meta: dict | None = None,
                progress: bool = True, root: Path | None = None, command: str = "fit-kalman",
                force: bool = False) -> dict[str, dict]:
    """Fit the noise of each filter (cv, ca, centre, rpm) on windows of the train part (never
    train-eval, which later chooses residual checkpoints), starting from ``init`` (preset or JSON),
    and write them to ``out`` as ``command``'s output (:func:`dronecast.outputs.write_output_files`:
    a file it did not write, or ``init`` itself, only with ``force``); "rpm" reads the events of
    ``root``. Returns {model: fit metadata}, with a "note" where a fit kept its start and why, and its
    fitted "parameters" (name → value)."""
    inputs = parameter_inputs(init)
    check_output_files([out], command, force, inputs)  # before minutes of fitting
    start = load_kalman_params(init)
    fitted, record = {}, dict(meta or {}) | {"init": init, "windows": len(train_windows)}
    for model in models:
        t0 = time.perf_counter()
        if model in CENTRE_MODELS:
            rpm = None if model == "centre" else _history_rpm(root, train_windows, progress)
            fitted[model], info = fit_centre_kalman(train_windows, rpm, start.get(model, CENTRE_START), config,
                                                    progress)
        else:
            result = fit_kalman_noise(train_windows, start_params(start, model, init), config, progress=progress)
            fitted[model], info = result.params, result.meta()
        note = kept_start_note(info)
        record[model] = info | {"seconds": round(time.perf_counter() - t0, 2)} | ({"note": note} if note else {})
    write_output_files({Path(out): lambda tmp: save_kalman_params(tmp, fitted, record)}, command, force, inputs)
    return {m: record[m] | {"parameters": fitted[m].values()} for m in models}


def _history_rpm(root: Path | None, windows: Windows, progress: bool) -> np.ndarray:
    if root is None:
        raise DronecastError("the RPM-modulated filter reads events: give the FRED root")
    return window_rpm(Root.open(root).recordings(), windows, progress=progress)


def train_row(run: Path, row: str | ResidualConfig, horizon_s: float, source: DataSource, kalman_params: str,
              config: TrainConfig, subset: Path | None = None, *, device: str = "cpu", resume: bool = False,
              force: bool = False, progress: bool = True, test_json: Path | None = None
              ) -> tuple[dict, dict | None]:
    """Train (or resume) one residual row on the train part (within ``subset``), choosing the best
    checkpoint on train-eval; the filter it corrects is ``kalman_params``' CV set. Then its
    uncertainty is fitted and, with ``test_json``, its test metrics beside the baselines written
    there (:func:`score_run`), all under the run folder's lock. ``row``: a Table 1 row's name, or its
    model configuration. Returns (the best epoch's train-eval metrics, the test metrics or None)."""
    kalman = load_kalman_params(kalman_params)
    if "cv" not in kalman:
        raise DronecastError(f"{kalman_params} has no CV parameters for the residual model's filter")
    if config.horizon_steps is not None and config.horizon_steps != source.frame.horizon_steps(horizon_s):
        raise DronecastError(f"the training config's {config.horizon_steps} horizon steps are not {horizon_s:g} s "
                             f"at {source.frame.label_rate_hz:.4g} Hz: leave them out (the horizon is given in s)")
    model = row if isinstance(row, ResidualConfig) else ResidualConfig.from_name(row)
    row = model.name
    train, held = source.load(model, "train", horizon_s, subset), source.load(model, "train-eval", horizon_s)
    if progress:
        print(f"training {row} ({horizon_s:g} s) on {len(train)} windows, checkpoint selection on {len(held)}",
              flush=True)
    described = source.as_dict() | {"kalman_params": kalman_params, "subset": str(subset) if subset else None}
    tested = {}

    def finish(best: dict) -> None:
        """Rank 0's last files, still under the run folder's lock: released after the checkpoints, a
        second 'train --force' would write them concurrently."""
        if "ade_center_px" not in best:
            return
        # a set a kill left mixed (scale.pt new, uncertainty.json old) is fitted again, not read
        if not has_uncertainty(run) or not output_set_intact(run / UNCERTAINTY_FILE):
            if progress:
                print(f"fitting the uncertainty of {row} ({horizon_s:g} s): scale head on train, calibration on "
                      "train-eval", flush=True)
            fit_run_uncertainty(run, train, held, rank_device(device))
        if test_json is not None:
            tested["results"] = score_run(run, json_out=test_json, command="train")[0]

    best = train_model(run, model, kalman["cv"], train, held, config, described, resume=resume, device=device,
                       progress=progress, force=force, then=finish)
    return best, tested.get("results")


def parameter_inputs(kalman_params: str | Path) -> tuple[Path, ...]:
    """The parameter file a command reads (none for a preset): never one of its outputs without --force."""
    return () if str(kalman_params) in PRESETS else (Path(kalman_params),)


def calibration_windows(root: Path, part: str, split: SplitConfig) -> tuple[Windows | None, str | None]:
    """The windows that calibrate the baselines' spread when scoring ``part`` (train-eval for test), or
    None with a note saying why there are none (another part is scored, or the root has no such windows)."""
    held_part = calibration_part(part)
    if held_part is None:
        return None, (f"scoring {part}: the uncertainty is the filters' own, not calibrated (calibration uses "
                      "train-eval and applies to test)")
    try:
        return split_windows(root, held_part, split)[0], None
    except DronecastError as exc:
        return None, f"the uncertainty is the filters' own, not calibrated: {exc}"


def score_baselines(root: Path, part: str, split: SplitConfig, horizons_s: tuple[float, ...],
                    kalman_params: str = DEFAULT_PRESET, rpm: bool = False, json_out: Path | None = None,
                    force: bool = False, progress: bool = True) -> tuple[dict, str | None, str | None, WindowReport]:
    """The baselines (last-four, CV, CA, centre Kalman; with ``rpm`` the RPM-modulated one, which reads the
    events) on ``part`` of ``root``'s split, their spread calibrated on the part that calibrates it, written
    to ``json_out`` as :func:`score` writes it. Returns (metrics per horizon and method, the part the spread
    was calibrated on or None, a note on why it was not, the windows' report)."""
    inputs = parameter_inputs(kalman_params)
    if json_out:  # refused now, not after the scoring (the calibration is written for the test part only)
        check_output_files(results_files(json_out)[:3 if calibration_part(part) else 2], "baselines", force, inputs)
    windows, report = split_windows(root, part, split)
    kalman = load_kalman_params(kalman_params)
    if rpm and "rpm" not in kalman:
        raise DronecastError(f"{kalman_params} has no \"rpm\" parameter set; fit one with "
                             "'dronecast fit-kalman --model rpm' or use the fred-paper preset")
    forecasters = baseline_forecasters(kalman, root if rpm else None, progress=progress)
    held_out, note = calibration_windows(root, part, split)
    calibrated_on = calibration_part(part) if held_out is not None else None
    results = score(forecasters, windows, horizons_s, json_out, held_out, "baselines", force, inputs,
                    figures=lambda r, path: reliability_writers(r, path, part, calibrated_on))
    return results, calibrated_on, note, report


def run_horizon_s(desc: dict) -> float:
    """The horizon (s) a run was trained for, from its ``run.json``."""
    return round(desc["train"]["horizon_steps"] * run_frame(desc).label_period_s, 1)


def score_run(run: Path, part: str = "test", subset: Path | None = None, json_out: Path | None = None,
              device: str = "cpu", command: str = "evaluate", force: bool = False,
              data_root: Path | None = None) -> tuple[dict[str, dict], str | None]:
    """A trained run's best checkpoint beside the baselines (with the run's filter parameters) on the
    same windows of ``part``; returns ``{method: metrics}`` at the run's horizon and the part the
    baselines' spread was calibrated on (None: their own spread), the metrics written to
    ``json_out`` (as :func:`score` does) as ``command``'s output. The run's uncertainty is its own
    calibrated one; on the test part the baselines' is calibrated on the run's train-eval windows,
    elsewhere it is the filters' raw spread. Beside the row, ``<row>_gated``: the row behind the
    outcome gate (:mod:`dronecast.residual.gate`: per track segment, the row only once it has been
    ahead of the CV filter there), as points, with the share of windows it used the row (``row_used``).

    ``data_root``: score the run on another root instead (its ``part``, at that root's sensor and
    label rate, the horizon in seconds): the row rolls out at that root's label times and its
    forecasts are scored as points (its learned spread belongs to its own label grid); the
    baselines are calibrated on that root's train-eval part."""
    inputs = run_inputs(run) + ((subset,) if subset else ())
    if json_out is not None:  # refused before the scoring, not after (the calibration only on the test part)
        check_output_files(results_files(Path(json_out))[:3 if calibration_part(part) else 2], command, force, inputs)
    model, desc = load_model(run)
    horizon = run_horizon_s(desc)
    source = DataSource.from_dict(desc["source"]) if data_root is None else DataSource(Path(data_root))
    if data_root is not None and model.reconstructs_history and source.frame != run_frame(desc):
        raise DronecastError(f"{model.config.name} forecasts a fixed number of label steps; it cannot be scored at "
                             "another label rate", data_root)
    data = source.load(model.config, part, horizon, subset)
    row = model.config.name
    forecasters = {row: predict_distribution(run, data, device) if data_root is None else predict(model, data, device)}
    notes, outside = {}, None
    if hasattr(model, "outside_training_range"):  # the share of windows the row abstained on (the CV forecast)
        w = data.windows
        outside = model.outside_training_range(torch.from_numpy(w.history_boxes).float(),
                                               torch.from_numpy(w.history_t_s).float()).numpy()
        notes[row] = {"outside_training_range": float(outside.mean())}
    boxes = forecasters[row][0] if isinstance(forecasters[row], tuple) else forecasters[row]
    # the row behind the outcome gate, against the filter it corrects (as points: its spread is the row's)
    forecasters[f"{row}_gated"], used = gated_forecasts(boxes, data.windows, run_cv_filter(desc),
                                                        outside)
    notes[f"{row}_gated"] = {"row_used": float(used.mean())}
    forecasters |= baseline_forecasters(run_kalman_params(run, desc))
    held_out = None
    if calibration_part(part):
        try:
            held_out = source.load(model.config, calibration_part(part), horizon).windows
        except DronecastError:
            if data_root is None:
                raise
            # another root without a train-eval part (e.g. test recordings only): the filters' own spread
    calibrated_on = calibration_part(part) if held_out is not None else None
    own = {model.config.name: "the run's train-eval"} if data_root is None else {}
    results = score(forecasters, data.windows, (horizon,), json_out, held_out, command, force, inputs, notes,
                    lambda r, path: reliability_writers(r, path, part, calibrated_on, own))[f"{horizon:g}"]
    return results, calibrated_on


def decorrelate(windows: Windows, out: Path, config: DecorrelationConfig = DecorrelationConfig(),
                meta: dict | None = None) -> dict:
    """Greedy decorrelation of one part's windows and a random subset of the same size: writes
    ``out/decorrelated.json``, ``out/random.json`` (random written first: a folder whose
    ``decorrelated.json`` exists is complete) and ``out/stats.json``; returns the stats."""
    c0, v0, acc = fit_constant_acceleration(windows)
    features = prior_features(c0, v0, windows.frame.sensor_px)
    kept, scores = greedy_decorrelate(features, acc, config)
    reference = random_subset(len(windows), len(kept), seed=config.seed + 1)
    meta = dict(meta or {}) | {"config": asdict(config)}
    stats = {"pool": predictability(features, acc), "decorrelated": predictability(features[kept], acc[kept]),
             "random": predictability(features[reference], acc[reference]),
             "score_before": float(scores[0]), "score_after": float(scores[-1])}
    write_json(out / "stats.json", stats)
    save_subset(out / RANDOM_SUBSET, windows, reference, meta | {"method": "random"})
    save_subset(out / DECORRELATED_SUBSET, windows, kept, meta | {"method": "greedy decorrelation"})
    return stats


def analyze_command(root: Path, parts: tuple[str, ...], split: SplitConfig, out: Path, subsets: Path | None = None,
                    force: bool = False) -> tuple[dict, list]:
    """:func:`analyze` as the ``analyze`` command writes it: the windows of each of ``parts`` of ``root``
    (and, with ``subsets``, a folder of :func:`decorrelate_command` outputs ``subsets/<part>/``, their
    decorrelated windows too), tables and figures together in ``out`` (new, empty or analyze's own;
    ``force``: replace what analyze writes in another folder). Returns (the stats, each part's
    windows report)."""
    files = {} if subsets is None else {part: Path(subsets) / part / DECORRELATED_SUBSET for part in parts}
    missing = [str(path) for path in files.values() if not path.is_file()]
    if missing:
        raise DronecastError(f"no subset file {', '.join(missing)}; run 'dronecast decorrelate --split PART "
                             f"--out {subsets}/PART' for each of {', '.join(parts)}", subsets)
    built = {part: split_windows(root, part, split) for part in parts}  # bad input fails before the folder is made
    by_part = {part: w for part, (w, _) in built.items()}
    masks = part_masks(files, by_part, Path(root).resolve(), split.split)
    with output_folder(out, "analyze", ANALYZE_OWNED, force, signature="motion_prior.json"):
        return analyze(by_part, masks, out, out, Root.open(root).name), [r for _, r in built.values()]


def has_test_part(source: DataSource) -> bool:
    """Whether ``source`` has test recordings to score a finished run on (a prepared store: its test part
    was prepared with it; an imported root may keep its test annotations apart)."""
    if source.data is None:
        return True
    return source.split.split != NO_SPLIT_LISTS and bool(Root.open(source.data).split("test", source.split.split))


def decorrelate_command(windows: Windows, out: Path, config: DecorrelationConfig = DecorrelationConfig(),
                        meta: dict | None = None, force: bool = False) -> dict:
    """:func:`decorrelate` as the ``decorrelate`` command writes it: ``out`` new, empty or decorrelate's
    own (``force``: replace what decorrelate writes in another folder)."""
    with output_folder(out, "decorrelate", DECORRELATE_OWNED, force, signature=DECORRELATED_SUBSET):
        return decorrelate(windows, out, config, meta)


def analyze(by_part: dict[str, Windows], masks: dict[str, np.ndarray], out: Path, figures: Path,
            dataset: str = "FRED") -> dict:
    """Motion-prior predictability (mean |ρ|, ridge R²) of each part before and, where a part has a
    decorrelated ``mask``, after decorrelation; writes ``out/motion_prior.json``, ``out/table2.md``
    and ``.tex``, and the acceleration fields (Figure 3) into ``figures``. Returns the statistics."""
    stats = {}
    for part, windows in by_part.items():
        c0, v0, acc = fit_constant_acceleration(windows)
        features = prior_features(c0, v0, windows.frame.sensor_px)
        stats[part] = {"before": predictability(features, acc), "windows": len(windows)}
        acceleration_fields(c0, v0, acc, figures, part, dataset=dataset, sensor_px=windows.frame.sensor_px)
        if part in masks:
            m = masks[part]
            stats[part]["after"] = predictability(features[m], acc[m])
            acceleration_fields(c0[m], v0[m], acc[m], figures, f"{part}_decorrelated", dataset=dataset,
                                sensor_px=windows.frame.sensor_px)
    write_json(out / "motion_prior.json", stats)
    write_text(out / "table2.md", table2_markdown(stats))
    write_text(out / "table2.tex", table2_latex(stats))
    return stats


COMPARE_OWNED = ("compare.json*", "compare.md", "compare.png")
DECORRELATED_SUBSET, RANDOM_SUBSET = "decorrelated.json", "random.json"  # decorrelate's subset files
DECORRELATE_OWNED = (f"{DECORRELATED_SUBSET}*", f"{RANDOM_SUBSET}*", "stats.json*")
ANALYZE_OWNED = ("motion_prior.json*", "table2.*", "acceleration_by_*.png")


def compare(roots: dict[str, Path], out: Path, kalman_params: str = DEFAULT_PRESET, cap: int | None = COMPARE_CAP,
            seed: int = 0, skip_bad_lines: bool = False, force: bool = False) -> dict[str, dict]:
    """The motion statistics of the windows of each root (``{name: root}``; whole recordings in a
    seeded order until ``cap`` windows), side by side: writes ``out/compare.json``, ``compare.md``
    and ``compare.png`` (``out``: new, empty or compare's own; ``force``: replace what compare writes
    in another folder); returns ``{name: statistics}``."""
    with output_folder(out, "compare", COMPARE_OWNED, force, signature="compare.json"):
        return _compare(roots, out, kalman_params, cap, seed, skip_bad_lines)


def _compare(roots: dict[str, Path], out: Path, kalman_params: str, cap: int | None, seed: int,
             skip_bad_lines: bool) -> dict[str, dict]:
    kalman = load_kalman_params(kalman_params)
    stats, samples, periods_s = {}, {}, {}
    for name, root in roots.items():
        opened = Root.open(root)
        folders, frame = opened.recordings(), opened.frame
        # whole recordings in a seeded order until the cap: lagged pairs need a track's consecutive windows
        parts, count = [], 0
        for rec in np.random.default_rng(seed).permutation(sorted(folders)):
            windows, _ = recording_windows({int(rec): folders[int(rec)]}, WindowConfig.for_frame(frame),
                                           skip_bad_lines, frame)
            parts.append(windows)
            count += len(windows)
            if cap is not None and count >= cap:
                break
        windows = Windows.concat(parts)
        if len(windows) == 0:
            raise DronecastError("no forecast windows in any recording", root)
        stats[name], samples[name] = motion_statistics(windows, kalman)
        stats[name]["root"] = str(root)
        periods_s[name] = frame.label_period_s
    write_json(out / "compare.json", stats)
    write_text(out / "compare.md", compare_markdown(stats))
    realism_figure(out / "compare.png", samples, {n: s["acc_autocorrelation"] for n, s in stats.items()}, periods_s)
    return stats
