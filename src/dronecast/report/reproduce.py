"""The whole paper on one FRED root (``dronecast reproduce``), every stage cached and resumable.

Stages, in ``out/``: ``kalman_params.json`` (CV and CA noise fitted on the train part), Table 1
(``runs/canonical``), decorrelated and random subsets of the train and test parts (``subsets/``),
the motion-prior analysis with Table 2 and the acceleration fields (Figure 3), Table 3 (rows trained
on the decorrelated vs the random half, canonical test), Table 4 (rows trained on canonical and on
decorrelated data, evaluated on the decorrelated test subset vs the canonical test), Figure 1
(forecasts over event frames) and Figure 2 (an event frame beside its CSTR), then ``report.md``.
A stage whose output exists is skipped, so an interrupted run redoes only what was unfinished.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from dronecast.configs import FitConfig
from dronecast.diagnostics.decorrelate import DecorrelationConfig, greedy_decorrelate, random_subset
from dronecast.diagnostics.motion_prior import fit_constant_acceleration, predictability, prior_features
from dronecast.diagnostics.subsets import save_subset, subset_mask
from dronecast.errors import DronecastError
from dronecast.fit_kalman import fit_kalman_noise
from dronecast.fred.events import find_event_file, read_recording_events
from dronecast.fred.frames import frame_at, list_event_frames
from dronecast.fred.layout import find_recordings
from dronecast.kalman import kalman_forecast
from dronecast.kalman_params import PRESETS, save_kalman_params
from dronecast.metrics import to_pixels
from dronecast.report.experiments import Experiment, ExperimentConfig
from dronecast.report.figures import acceleration_fields, forecast_examples, frame_and_cstr
from dronecast.report.table1 import SCALES, write_table1
from dronecast.report.tables import (
    METHOD_ROWS,
    relative_latex,
    relative_markdown,
    table1_markdown,
    table2_latex,
    table2_markdown,
)
from dronecast.residual.train import predict
from dronecast.windows import split_windows

FIT_STEPS = {"demo": 100, "small": 200, "paper": 400}


def reproduce(root: str | Path, out: str | Path, scale: str = "small", device: str = "cpu",
              workers: int | None = None, progress: bool = True, rows: tuple[str, ...] | None = None) -> Path:
    """Run (or resume) every stage at a scale (demo | small | paper); returns the path of ``report.md``."""
    root, out = Path(root).resolve(), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = replace(SCALES[scale], device=device, rows=tuple(rows or SCALES[scale].rows))
    _check_config(out, {"root": str(root), "scale": scale, "rows": list(base.rows)})
    _say(progress, "1/7 Kalman noise")
    kalman_path = _fit_kalman(root, out, base, FIT_STEPS[scale], progress)
    config = replace(base, kalman_params=str(kalman_path))
    exp = Experiment(root, out, config, workers, progress)
    _say(progress, "2/7 Table 1")
    table1 = {f"{h:g}": exp.score({r: exp.model(r, h) for r in config.rows}, h) for h in config.horizons}
    write_table1(out, table1)
    _say(progress, "3/7 decorrelation")
    subsets = {part: _subsets(root, out, config, part) for part in ("train", "test")}
    _say(progress, "4/7 motion priors (Table 2, Figure 3)")
    table2 = _analysis(root, out, config, subsets)
    _say(progress, "5/7 Table 3")
    table3 = []
    for h in config.horizons:
        for row in config.rows:
            dec = exp.score({row: exp.model(row, h, "decorrelated", subsets["train"]["decorrelated"])}, h,
                            baselines=False)[row]
            ran = exp.score({row: exp.model(row, h, "random", subsets["train"]["random"])}, h, baselines=False)[row]
            table3.append((_horizon(h), METHOD_ROWS[row][1], dec, ran))
    _write(out, "table3", relative_markdown(table3), relative_latex(table3))
    _say(progress, "6/7 Table 4")
    table4 = []
    for h in config.horizons:
        for training in ("canonical", "decorrelated"):
            for row in config.rows:
                model = exp.model(row, h, training, subsets["train"]["decorrelated"] if training != "canonical"
                                  else None)
                on_dec = exp.score({row: model}, h, subsets["test"]["decorrelated"], baselines=False)[row]
                on_can = exp.score({row: model}, h, baselines=False)[row]
                table4.append((_horizon(h), f"{METHOD_ROWS[row][1]} ({training} training)", on_dec, on_can))
    _write(out, "table4", relative_markdown(table4), relative_latex(table4))
    _say(progress, "7/7 Figures 1 and 2")
    figures = _figures(root, out, exp, config)
    return _report(out, scale, table1, table2, figures)


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"[reproduce] {text}", flush=True)


def _horizon(h: float) -> str:
    return f"{'Short' if h < 0.6 else 'Mid'} ({round(h * 1000)} ms)"


def _write(out: Path, name: str, markdown: str, latex: str) -> None:
    (out / f"{name}.md").write_text(markdown)
    (out / f"{name}.tex").write_text(latex)


def _check_config(out: Path, wanted: dict) -> None:
    path = out / "reproduce.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != wanted:
            raise DronecastError(f"this folder holds results for another configuration ({old}); choose a new --out",
                                 path)
    path.write_text(json.dumps(wanted, indent=2) + "\n")


def _fit_kalman(root: Path, out: Path, config: ExperimentConfig, steps: int, progress: bool) -> Path:
    path = out / "kalman_params.json"
    if path.is_file():
        return path
    windows, _ = split_windows(root, "train", config.split)
    fitted = {model: fit_kalman_noise(windows, PRESETS["fred-paper"][model], FitConfig(max_steps=steps),
                                      progress=progress).params for model in ("cv", "ca")}
    save_kalman_params(path, fitted, {"data": str(root), "part": "train", "windows": len(windows)})
    return path


def _subsets(root: Path, out: Path, config: ExperimentConfig, part: str) -> dict[str, Path]:
    folder = out / "subsets" / part
    paths = {"decorrelated": folder / "decorrelated.json", "random": folder / "random.json"}
    if all(p.is_file() for p in paths.values()):
        return paths
    windows, _ = split_windows(root, part, config.split)
    c0, v0, acc = fit_constant_acceleration(windows)
    cfg = DecorrelationConfig(seed=config.seed)
    kept, _ = greedy_decorrelate(prior_features(c0, v0), acc, cfg)
    meta = {"root": str(root), "split": config.split.split, "part": part, "config": asdict(cfg)}
    save_subset(paths["random"], windows, random_subset(len(windows), len(kept), config.seed + 1),
                meta | {"method": "random"})
    save_subset(paths["decorrelated"], windows, kept, meta | {"method": "greedy decorrelation"})
    return paths


def _analysis(root: Path, out: Path, config: ExperimentConfig, subsets: dict) -> dict:
    stats = {}
    for part in ("train", "test"):
        windows, _ = split_windows(root, part, config.split)
        c0, v0, acc = fit_constant_acceleration(windows)
        x = prior_features(c0, v0)
        mask = subset_mask(subsets[part]["decorrelated"], windows, root, config.split.split, part)
        stats[part] = {"before": predictability(x, acc), "after": predictability(x[mask], acc[mask])}
        if part == "train":
            acceleration_fields(c0, v0, acc, out / "figures", "train")
            acceleration_fields(c0[mask], v0[mask], acc[mask], out / "figures", "train_decorrelated")
    _write(out, "table2", table2_markdown(stats), table2_latex(stats))
    (out / "motion_prior.json").write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def _figures(root: Path, out: Path, exp: Experiment, config: ExperimentConfig) -> dict[str, Path]:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    horizon = max(config.horizons)
    row = next((r for r in ("cnn-cstr", "cnn-ef", "mlp", "linear") if r in config.rows), config.rows[0])
    model = exp.model(row, horizon)
    test = exp.data(row, "test", horizon, scored=True)
    residual = predict(model, test, config.device).double()
    w = test.windows
    hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                      (w.history_boxes, w.history_t_s, w.future_t_s, w.future_boxes))
    cv = kalman_forecast(hb, ht, ft, exp.kalman["cv"])
    err = lambda p: torch.linalg.vector_norm(to_pixels(p - fb)[..., :2], dim=-1).mean(1)  # noqa: E731
    gain = (err(cv) - err(residual)).numpy()
    folders = find_recordings(root)
    # the four windows the residual improves most, from distinct recordings first
    order = np.argsort(-gain)
    picked, seen = [], set()
    for i in order:
        if int(w.recording[i]) not in seen:
            picked.append(int(i))
            seen.add(int(w.recording[i]))
    picked = (picked + [int(i) for i in order if int(i) not in picked])[:4]
    examples = []
    for i in picked:
        rec = int(w.recording[i])
        times, paths = list_event_frames(folders[rec])
        k = int(frame_at(times, np.array([w.anchor_t_us[i]]))[0]) if len(times) else -1
        backdrop = np.asarray(Image.open(paths[k]).convert("RGB")) if k >= 0 else None
        boxes = {name: to_pixels(t[i]).numpy() for name, t in
                 (("history", hb), ("truth", fb), ("kalman", cv), ("residual", residual))}
        title = f"recording {rec}, t0 = {w.anchor_t_us[i] / 1e6:.2f} s"
        examples.append({"backdrop": backdrop, **boxes, "title": title})
    figures = {"figure1": forecast_examples(fig_dir / "figure1_forecasts.png", examples)}
    i = int(np.argsort(-gain)[0])
    folder = folders[int(w.recording[i])]
    times, paths = list_event_frames(folder)
    if find_event_file(folder) is not None and len(times):
        t0 = int(w.anchor_t_us[i])
        ev = read_recording_events(folder).window(t0 - 400_000, t0 + 1)
        frame = np.asarray(Image.open(paths[int(frame_at(times, np.array([t0]))[0])]).convert("RGB"))
        figures["figure2"] = frame_and_cstr(fig_dir / "figure2_frame_cstr.png", frame, _full_cstr(ev, t0),
                                            f"recording {int(w.recording[i])}, t0 = {t0 / 1e6:.2f} s, W = 400 ms")
    return figures


def _full_cstr(ev, t0: int, window_us: int = 400_000) -> np.ndarray:
    """Full-frame CSTR for a figure (count normalized by the frame's largest count)."""
    h, w = ev.height, ev.width
    start = t0 - window_us
    img = np.zeros((3, h, w))
    count = np.zeros((2, h * w))
    rel = np.zeros((2, h * w))
    pix = ev.y.astype(np.int64) * w + ev.x
    for pol in (0, 1):
        sel = ev.p == pol
        np.add.at(count[pol], pix[sel], 1)
        np.add.at(rel[pol], pix[sel], (ev.t_us[sel] - start) / window_us)
    with np.errstate(invalid="ignore", divide="ignore"):
        img[0] = np.where(count[0] > 0, rel[0] / count[0], 0).reshape(h, w)
        img[2] = np.where(count[1] > 0, rel[1] / count[1], 0).reshape(h, w)
    total = count.sum(0)
    img[1] = (total / total.max() if total.max() > 0 else total).reshape(h, w)
    return img


def _report(out: Path, scale: str, table1: dict, table2: dict, figures: dict) -> Path:
    parts = [
        "# Residual Kalman Dynamics on FRED — reproduction report", "",
        f"Scale: `{scale}`. Every figure below was computed by `dronecast reproduce`; LaTeX versions of the "
        "tables are beside this file (`table*.tex`).", "",
        "## Table 1 — canonical split", "", table1_markdown(table1),
        "## Table 2 — motion-prior predictability before → after decorrelation", "", table2_markdown(table2),
        "## Table 3 — trained on the decorrelated half vs the random half (canonical test)", "",
        "Values: trained on the decorrelated half; % relative to training on the random half (positive = worse).",
        "", (out / "table3.md").read_text(),
        "## Table 4 — evaluated on the decorrelated test subset", "",
        "Values on the decorrelated test subset; % relative to the same model on the canonical test split.", "",
        (out / "table4.md").read_text(),
        "## Figures", "",
    ]
    if "figure1" in figures:
        parts += ["Figure 1 — history blue, ground truth green, CV Kalman cyan, residual yellow:", "",
                  f"![forecasts]({figures['figure1'].relative_to(out)})", ""]
    if "figure2" in figures:
        parts += ["Figure 2 — an event frame beside its CSTR:", "",
                  f"![frame and CSTR]({figures['figure2'].relative_to(out)})", ""]
    parts += ["Figure 3 — mean fitted acceleration by anchor position and velocity (train, before and after "
              "decorrelation):", ""]
    for name in ("train", "train_decorrelated"):
        parts += [f"![position](figures/acceleration_by_position_{name}.png)",
                  f"![velocity](figures/acceleration_by_velocity_{name}.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(parts) + "\n")
    return path

