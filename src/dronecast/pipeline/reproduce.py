"""The whole paper on one FRED root (``dronecast reproduce``), every stage cached and resumable.

Stages, in ``out/``: ``kalman_params.json`` (CV and CA noise fitted on the train part), Table 1
(``runs/canonical``), decorrelated and random subsets of the train and test parts (``subsets/``),
the motion-prior analysis with Table 2 and the acceleration fields (Figure 3, train and test),
Table 3 (rows, and filters fitted, on the decorrelated vs the random half; canonical test), Table 4
(rows and filters from canonical and from decorrelated training, on the decorrelated test subset vs
the canonical test), Figure 1 (forecasts over event frames) and Figure 2 (the model inputs of one
window), then ``report.md`` with the paper's claims checked against the measured tables. A stage
whose output exists is skipped, so an interrupted run redoes only what was unfinished.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from dronecast.boxes import in_pixels
from dronecast.configs import DecorrelationConfig, FitConfig
from dronecast.constants import DEMO_RECORDINGS, DEMO_SECONDS, horizon_label
from dronecast.datasets.fred.events import RecordingEvents, find_event_file
from dronecast.datasets.fred.frames import frame_at, frames_on_label_clock
from dronecast.datasets.root import SYNTHETIC_MARKER, Root
from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import DEFAULT_PRESET, load_kalman_params
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts, cutout_origin
from dronecast.inputs.event_frames import event_frame_cutouts
from dronecast.metrics.accuracy import window_ade_center_px
from dronecast.outputs import output_folder, read_json, write_json, write_text
from dronecast.pipeline.experiments import ROWS, Experiment, ExperimentConfig
from dronecast.pipeline.stages import DECORRELATED_SUBSET, RANDOM_SUBSET, analyze, decorrelate, fit_filters
from dronecast.pipeline.table1 import SCALES, diagrams_markdown, table1_results, write_table1
from dronecast.report.claims import claims_markdown, table1_claims, table2_claims, table3_claims, table4_claims
from dronecast.report.figures import forecast_examples, model_inputs
from dronecast.report.tables import (
    METHOD_ROWS,
    checkpoints_markdown,
    quoted_markdown,
    relative_latex,
    relative_markdown,
    table1_markdown,
    table2_markdown,
    uncertainty_markdown,
)
from dronecast.residual.model import ResidualConfig
from dronecast.residual.run import run_finished
from dronecast.subsets import part_masks, subset_mask
from dronecast.synth.write import SynthConfig, write_synthetic_fred
from dronecast.windows import Windows, split_windows

FIT_STEPS = {"demo": 100, "small": 200, "paper": 400}
FILTER_ROWS = ("cv_kalman", "ca_kalman")  # the filters beside the learned rows in Tables 3 and 4
TRAININGS = ("canonical", "decorrelated", "random")
STAGES = 7


class ReproduceProgress:
    """Stage lines with the elapsed time and, once a training run has finished, an estimate of the
    training time left: each planned run not done yet costs the mean time of its row's runs so far
    (or of the slowest row seen, for a row not trained yet)."""

    def __init__(self, enabled: bool, planned: list[tuple[str, str]]) -> None:
        self.enabled, self.planned = enabled, set(planned)  # (row, run label)
        self.start = time.perf_counter()
        self.done: set[tuple[str, str]] = set()
        self.seconds: dict[str, list[float]] = {}
        self.stage = ""

    def left_s(self) -> float:
        """Estimated seconds of training left (NaN before any run has trained: nothing to go by)."""
        means = {row: sum(v) / len(v) for row, v in self.seconds.items()}
        if not means:
            return math.nan
        slowest = max(means.values())
        return sum(means.get(row, slowest) for row, _ in self.planned - self.done)

    def _line(self, text: str) -> None:
        if not self.enabled:
            return
        parts = [text, f"{_duration(time.perf_counter() - self.start)} elapsed"]
        if self.seconds:
            parts.append(f"training runs {len(self.done & self.planned)}/{len(self.planned)}, about "
                         f"{_duration(self.left_s())} of training left")
        print(f"[reproduce] {' · '.join(parts)}", flush=True)

    def begin(self, number: int, name: str) -> None:
        self.stage = f"{number}/{STAGES} {name}"
        self._line(self.stage)

    def trained(self, row: str, label: str, seconds: float | None) -> None:
        """Run ``label`` of ``row`` is available: ``seconds`` it took to train now, None when cached."""
        self.done.add((row, label))
        if seconds is not None:
            self.seconds.setdefault(row, []).append(seconds)
            self._line(f"{self.stage}: {label} trained")


def _duration(seconds: float) -> str:
    minutes, s = divmod(int(round(seconds)), 60)
    return f"{minutes} min {s:02d} s" if minutes else f"{s} s"


OWNED = ("kalman_params*.json", "runs", "prepared", "subsets", "figures", "table*.md", "table*.tex", "report.md",
         "claims.md", "results.json", "reproduce.json", "motion_prior.json")  # what reproduce writes


DEMO_OWNED = ("synthetic-fred", "reproduction")  # what demo writes


def demo(out: str | Path, recordings: int = DEMO_RECORDINGS, seconds: float = DEMO_SECONDS, seed: int = 0,
         workers: int | None = None, force: bool = False) -> Path:
    """The main job on the embedded default: a small synthetic FRED written to ``out/synthetic-fred``
    (``recordings`` × ``seconds``, ``seed``), then :func:`reproduce` at the demo scale into
    ``out/reproduction``; returns the report's path. ``out`` is held until the report is written;
    rerunning resumes (an interrupted synthetic root is written again)."""
    with output_folder(out, "demo", DEMO_OWNED, force, signature="reproduction/reproduce.json") as folder:
        data = folder / "synthetic-fred"
        if not (data / SYNTHETIC_MARKER).is_file():  # written last: an interrupted synth is redone
            print(f"writing a small synthetic FRED to {data} …")
            write_synthetic_fred(data, SynthConfig(recordings=recordings, duration_s=seconds, seed=seed),
                                 workers=workers, progress=True, force=True)
        return reproduce(data, folder / "reproduction", "demo", workers=workers)


def reproduce(root: str | Path, out: str | Path, scale: str = "small", device: str = "cpu",
              workers: int | None = None, progress: bool = True, rows: tuple[str, ...] | None = None,
              clock: str | int = "auto", force: bool = False) -> Path:
    """Run (or resume) every stage at a scale (demo | small | paper); returns the path of ``report.md``.
    ``clock`` maps event and frame times to the label clock (:func:`dronecast.datasets.fred.events.parse_clock`)."""
    root, out = Path(root).resolve(), Path(out)
    for part in ("train", "test"):  # a wrong root fails here, before the folder records it
        split_windows(root, part, SCALES[scale].split)
    with output_folder(out, "reproduce", OWNED, force, signature="reproduce.json"):
        return _reproduce(root, out, scale, device, workers, progress, rows, clock)


def _reproduce(root: Path, out: Path, scale: str, device: str, workers: int | None, progress: bool,
               rows: tuple[str, ...] | None, clock: str | int) -> Path:
    base = replace(SCALES[scale], device=device, rows=tuple(rows or SCALES[scale].rows), clock=clock)
    _check_config(out, {"root": str(root), "scale": scale, "rows": list(base.rows),
                        "image_channels": base.image_channels})  # a folder of 64-wide CNN runs is another one
    dataset = Root.open(root).name  # what every report names it: FRED, synthetic FRED or an import's source
    paper_rows = tuple(r for r in base.rows if r in ROWS)  # Tables 3 and 4 are about the paper's rows
    planned = [(r, _run_label(r, h, t)) for r in base.rows for h in base.horizons for t in TRAININGS
               if t == "canonical" or r in paper_rows]
    bar = ReproduceProgress(progress, planned)
    bar.begin(1, "Kalman noise")
    kalman_path = _fit_kalman(root, out, base, FIT_STEPS[scale], progress)
    config = replace(base, kalman_params=str(kalman_path))
    exp = Experiment(root, out, config, workers, progress)
    exp.prepare_inputs()

    def train(row: str, h: float, training: str = "canonical", subset: Path | None = None) -> str:
        """Train a run unless it has finished; returns its training name, as ``exp.score`` takes it."""
        cached = run_finished(exp.run_dir(row, h, training))
        t0 = time.perf_counter()
        exp.model(row, h, training, subset)
        bar.trained(row, _run_label(row, h, training), None if cached else time.perf_counter() - t0)
        return training

    bar.begin(2, "Table 1")
    table1 = table1_results(exp, train)
    sensor_px = Root.open(root).frame.sensor_px
    diagrams = write_table1(out, table1, sensor_px)
    bar.begin(3, "decorrelation")
    subsets = {part: _subsets(root, out, config, part) for part in ("train", "test")}
    bar.begin(4, "motion priors (Table 2, Figure 3)")
    table2 = _analysis(root, out, config, subsets, dataset)
    bar.begin(5, "Table 3")
    filters = {t: load_kalman_params(_fit_kalman(root, out, base, FIT_STEPS[scale], progress, t,
                                                 subsets["train"][t])) for t in ("decorrelated", "random")}
    filters["canonical"] = exp.kalman
    table3: dict[str, dict] = {}
    for h in config.horizons:
        by_training = {}
        for t in ("decorrelated", "random"):
            runs = {r: train(r, h, t, subsets["train"][t]) for r in paper_rows}
            by_training[t] = exp.score(runs, h, baselines=FILTER_ROWS, kalman=filters[t])
        table3[f"{h:g}"] = {r: (by_training["decorrelated"][r], by_training["random"][r])
                            for r in (*FILTER_ROWS, *paper_rows)}
    _write_relative(out, "table3", [(horizon_label(h), r, *v) for h, rs in table3.items() for r, v in rs.items()])
    bar.begin(6, "Table 4")
    table4: dict[str, dict] = {}
    for h in config.horizons:
        entries = {}
        for t in ("canonical", "decorrelated"):
            runs = {r: train(r, h, t, subsets["train"][t] if t != "canonical" else None) for r in paper_rows}
            on_dec = exp.score(runs, h, subsets["test"]["decorrelated"], baselines=FILTER_ROWS, kalman=filters[t])
            on_can = exp.score(runs, h, baselines=FILTER_ROWS, kalman=filters[t])
            entries |= {(r, t): (on_dec[r], on_can[r]) for r in (*FILTER_ROWS, *paper_rows)}
        table4[f"{h:g}"] = entries
    _write_relative(out, "table4", [(horizon_label(h), r, *v, t) for h, es in table4.items()
                                    for (r, t), v in es.items()])
    bar.begin(7, "Figures 1 and 2")
    figures = _figures(root, out, exp, config, dataset)
    claims = table1_claims(table1) + table2_claims(table2) + table3_claims(table3) + table4_claims(table4)
    write_text(out / "claims.md", claims_markdown(claims, dataset))
    return _report(out, scale, dataset, table1, table2, figures, diagrams, sensor_px)


def _run_label(row: str, h: float, training: str) -> str:
    return f"{row} {h:g} s ({training} training)"


def _write(out: Path, name: str, markdown: str, latex: str) -> None:
    write_text(out / f"{name}.md", markdown)
    write_text(out / f"{name}.tex", latex)


def _write_relative(out: Path, name: str, entries: list[tuple]) -> None:
    """Tables 3 and 4: (horizon, row, value, reference[, training]) → "value (±x %)" cells."""
    labelled = []
    for horizon, row, value, reference, *training in entries:
        label = METHOD_ROWS[row][0] if row in FILTER_ROWS else METHOD_ROWS[row][1]
        labelled.append((horizon, label + (f" ({training[0]} training)" if training else ""), value, reference))
    _write(out, name, relative_markdown(labelled), relative_latex(labelled))


def _check_config(out: Path, wanted: dict) -> None:
    path = out / "reproduce.json"
    if path.is_file():
        old = read_json(path)
        if old != wanted:
            raise DronecastError(f"this folder holds results for another configuration ({old}); choose a new --out",
                                 path)
    write_json(path, wanted)


def _fit_kalman(root: Path, out: Path, config: ExperimentConfig, steps: int, progress: bool,
                training: str = "canonical", subset: Path | None = None) -> Path:
    """CV and CA noise fitted from the presets on the train part (or a subset of it), cached; for the
    canonical training also the centre filters (the RPM one when the rows read events: it reads them too)."""
    path = out / ("kalman_params.json" if training == "canonical" else f"kalman_params_{training}.json")
    if path.is_file():
        return path
    windows, _ = split_windows(root, "train", config.split)
    if subset is not None:
        windows = windows.take(subset_mask(subset, windows, root, config.split.split, "train"))
    meta = {"data": str(root), "part": "train", "training": training}
    models = ("cv", "ca")
    if training == "canonical":
        events = any(ResidualConfig.from_name(r).image for r in config.rows)
        models += ("centre", "rpm") if events else ("centre",)
    fit_filters(windows, path, models, DEFAULT_PRESET, FitConfig(max_steps=steps), meta, progress, root=root,
                command="reproduce")
    return path


def _subsets(root: Path, out: Path, config: ExperimentConfig, part: str) -> dict[str, Path]:
    folder = out / "subsets" / part
    paths = {"decorrelated": folder / DECORRELATED_SUBSET, "random": folder / RANDOM_SUBSET}
    if not all(p.is_file() for p in paths.values()):
        windows, _ = split_windows(root, part, config.split)
        meta = {"root": str(root), "split": config.split.split, "part": part}
        decorrelate(windows, folder, DecorrelationConfig(seed=config.seed), meta)
    return paths


def _analysis(root: Path, out: Path, config: ExperimentConfig, subsets: dict, dataset: str) -> dict:
    by_part = {part: split_windows(root, part, config.split)[0] for part in ("train", "test")}
    masks = part_masks({part: subsets[part]["decorrelated"] for part in by_part}, by_part, root, config.split.split)
    return analyze(by_part, masks, out, out / "figures", dataset)


def distinct_examples(windows: Windows, gain: np.ndarray, count: int = 4) -> list[int]:
    """``count`` windows with the largest ``gain``, each from a track not shown yet (recording and
    track id); when there are fewer tracks, windows of one track whose spans (37 boxes) do not overlap."""
    order = np.argsort(-np.asarray(gain), kind="stable")
    picked: list[int] = []
    tracks: set[tuple[int, int]] = set()
    for i in order:
        key = (int(windows.recording[i]), int(windows.track[i]))
        if key not in tracks:
            picked.append(int(i))
            tracks.add(key)
        if len(picked) == count:
            return picked
    span_us = float((windows.future_t_s[:, -1] - windows.history_t_s[:, 0]).max()) * 1e6 if len(windows) else 0.0
    for i in order:
        if len(picked) == count:
            break
        same = [j for j in picked if (windows.recording[j], windows.track[j]) == (windows.recording[i],
                                                                                 windows.track[i])]
        if int(i) not in picked and all(abs(int(windows.anchor_t_us[i]) - int(windows.anchor_t_us[j])) > span_us
                                        for j in same):
            picked.append(int(i))
    return picked


def _figures(root: Path, out: Path, exp: Experiment, config: ExperimentConfig, dataset: str) -> dict[str, Path]:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    horizon = max(config.horizons)
    row = next((r for r in ("cnn-cstr", "cnn-ef", "mlp", "linear") if r in config.rows), config.rows[0])
    test = exp.data(row, "test", horizon, scored=True)
    residual = exp.predictions(row, horizon)[0].double()
    w = test.windows
    hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                      (w.history_boxes, w.history_t_s, w.future_t_s, w.future_boxes))
    cv = kalman_forecast(hb, ht, ft, exp.kalman["cv"])
    sensor = w.frame.sensor_px
    gain = (window_ade_center_px(cv, fb, sensor) - window_ade_center_px(residual, fb, sensor)).numpy()
    folders = Root.open(root).recordings()
    frames = {}  # recording → (frame times on the label clock, paths), found as prepare finds them
    for rec in np.unique(w.recording):
        times, paths, _, _ = frames_on_label_clock(folders[int(rec)], w.anchor_t_us[w.recording == rec], config.clock)
        frames[int(rec)] = (times, paths)
    picked = distinct_examples(w, gain)
    name = " ".join(METHOD_ROWS[row])
    examples = []
    for i in picked:
        rec, t0 = int(w.recording[i]), int(w.anchor_t_us[i])
        times, paths = frames[rec]
        k = int(frame_at(times, np.array([t0]))[0])
        backdrop = np.asarray(Image.open(paths[k]).convert("RGB")) if k >= 0 else None
        boxes = {key: in_pixels(t[i], sensor).numpy() for key, t in
                 (("history", hb), ("truth", fb), ("kalman", cv), ("residual", residual))}
        title = f"recording {rec}, track {int(w.track[i])}, t0 = {t0 / 1e6:.2f} s"
        examples.append({"backdrop": backdrop, **boxes, "title": title})
    figures = {"figure1": forecast_examples(fig_dir / "figure1_forecasts.png", examples, f"residual: {name}")}
    i = picked[0]
    rec, t0 = int(w.recording[i]), int(w.anchor_t_us[i])
    times, paths = frames[rec]
    k = int(frame_at(times, np.array([t0]))[0])
    if find_event_file(folders[rec]) is not None and k >= 0:
        cut = CutoutConfig()
        centre = in_pixels(hb[i, -1], sensor).numpy()[None, :2]
        ev = RecordingEvents(folders[rec], config.clock).window(t0 - cut.window_us, t0 + 1)  # 0.4 s, not the file
        cstr = cstr_cutouts(ev, np.array([t0]), centre, cut)[0]
        ef = event_frame_cutouts(times, paths, np.array([t0]), centre, cut)[0][0]
        x0, y0 = cutout_origin(centre, cut)[0] * cut.scale
        frame = np.asarray(Image.open(paths[k]).convert("RGB"))
        figures["figure2"] = model_inputs(fig_dir / "figure2_model_inputs.png", frame,
                                          (int(x0), int(y0), cut.size * cut.scale), ef, cstr,
                                          f"{dataset}, recording {rec}, t0 = {t0 / 1e6:.2f} s: the CNN rows' inputs "
                                          f"(CSTR over the last {cut.window_s * 1000:.0f} ms)")
    return figures


def _report(out: Path, scale: str, dataset: str, table1: dict, table2: dict, figures: dict,
            diagrams: dict[str, Path], sensor_px: tuple[int, int]) -> Path:
    synthetic = dataset != "FRED"
    parts = [
        f"# Residual Kalman Dynamics on {dataset} — reproduction report", "",
        *([f"Every number and figure below comes from **{dataset}** written by `dronecast synth`: none is a "
           "result on the real FRED dataset.", ""] if synthetic else []),
        f"Scale: `{scale}`. Every figure below was computed by `dronecast reproduce`; LaTeX versions of the "
        "tables are beside this file (`table*.tex`).", "",
        "## The paper's claims on these measurements", "", (out / "claims.md").read_text(),
        f"## Table 1 — {dataset}, canonical split", "", table1_markdown(table1, sensor_px),
        checkpoints_markdown(table1), quoted_markdown(),
        f"## Table 1's companion — {dataset}: how sure each row is", "",
        "Every row's predictive spread (the filters' own covariance, the learned rows' scale head, last-four's "
        "train-eval errors), calibrated on train-eval and scored on the same test windows (docs/uncertainty.md). "
        "Reliability diagrams: the share of true centres inside each nominal region.", "",
        uncertainty_markdown(table1), diagrams_markdown(diagrams, out),
        f"## Table 2 — {dataset}: motion-prior predictability before → after decorrelation", "",
        table2_markdown(table2),
        f"## Table 3 — {dataset}: trained on the decorrelated half vs the random half (canonical test)", "",
        "Values: trained (learned rows) or fitted (Kalman filters) on the decorrelated half of the train windows; "
        "% relative to the same row trained on the random half. Positive = worse: higher ADE/FDE, lower mIoU.",
        "", (out / "table3.md").read_text(),
        f"## Table 4 — {dataset}: evaluated on the decorrelated test subset", "",
        "Values on the decorrelated test subset; % relative to the same model on the canonical test split. "
        "Positive = worse: higher ADE/FDE, lower mIoU. Rows trained (or filters fitted) on the canonical and "
        "on the decorrelated train windows.", "",
        (out / "table4.md").read_text(),
        "## Figures", "",
    ]
    if "figure1" in figures:
        parts += [f"Figure 1 — {dataset}: four test tracks where the residual gains most over the CV filter "
                  "(centre traces; rectangles: last box):", "",
                  f"![forecasts]({figures['figure1'].relative_to(out)})", ""]
    if "figure2" in figures:
        parts += [f"Figure 2 — {dataset}: the event frame of one window and the two 64×64 inputs the CNN rows see "
                  "there:", "", f"![model inputs]({figures['figure2'].relative_to(out)})", ""]
    parts += [f"Figure 3 — {dataset}: mean fitted acceleration by anchor position and by anchor velocity, "
              "train and test, before and after decorrelation:", ""]
    for name in ("train", "train_decorrelated", "test", "test_decorrelated"):
        parts += [f"![position, {name}](figures/acceleration_by_position_{name}.png)",
                  f"![velocity, {name}](figures/acceleration_by_velocity_{name}.png)", ""]
    path = out / "report.md"
    write_text(path, "\n".join(parts) + "\n")
    return path
