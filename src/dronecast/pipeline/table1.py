"""Table 1 of the paper on any FRED root: every row trained for both horizons, one protocol.

Stages are cached in the output folder (see :mod:`dronecast.pipeline.experiments`): prepared inputs,
one resumable training run per row and horizon, then the evaluation of all rows beside the
baselines on the same test windows (``results.json``, ``table1.md``, ``table1.tex``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from dronecast.datasets.root import Root
from dronecast.outputs import output_folder, write_json, write_text
from dronecast.pipeline.experiments import BASELINES, PEER_BASELINES, PEER_ROWS, ROWS, Experiment, ExperimentConfig
from dronecast.report.figures import reliability_diagram, reliability_methods, reliability_title
from dronecast.report.tables import (
    checkpoints_markdown,
    quoted_markdown,
    table1_latex,
    table1_markdown,
    uncertainty_markdown,
)
from dronecast.residual.run import kept_checkpoint
from dronecast.windows import SplitConfig, split_windows

__all__ = ["PEER_ROWS", "ROWS", "SCALES", "run_table1", "scaled"]

SCALES = {
    # the paper's recipe: epochs 1..20, inputs as given, no augmentation
    "paper": ExperimentConfig(untrained_candidate=False, mirror=False, standardize_inputs=False),
    "small": ExperimentConfig(epochs=4, split=SplitConfig(train_cap=4_000, train_eval_cap=1_000)),
    # the CNN rows' encoder at a quarter of ResNet-18's width: 1/14 of its training time on 2 CPU cores
    "demo": ExperimentConfig(epochs=3, split=SplitConfig(train_cap=2_000, train_eval_cap=500), image_channels=16),
}


OWNED = ("prepared", "runs", "results.json", "table1.md", "table1.tex", "figures")  # what table1 writes


def run_table1(root: str | Path, out: str | Path, config: ExperimentConfig = ExperimentConfig(),
               workers: int | None = None, progress: bool = True, force: bool = False) -> dict:
    """Train and evaluate every row; returns ``{horizon: {method: metrics}}`` and writes the tables.
    ``out``: new, empty or an earlier table1's (``force``: replace what table1 writes there)."""
    split_windows(root, "test", config.split)  # a wrong root fails here, before anything is written
    with output_folder(out, "table1", OWNED, force, signature="results.json"):
        return _run_table1(Path(root), Path(out), config, workers, progress)


def _run_table1(root: Path, out: Path, config: ExperimentConfig, workers: int | None, progress: bool) -> dict:
    exp = Experiment(root, out, config, workers, progress)
    exp.prepare_inputs()
    results = table1_results(exp)
    write_table1(exp.out, results, Root.open(exp.root).frame.sensor_px)
    return results


def table1_results(exp: Experiment, train: Callable[[str, float], str] | None = None) -> dict:
    """Table 1's numbers: every row of the experiment trained (``train(row, horizon)`` → the training
    it had; by default the canonical run, trained now unless finished) and scored beside every
    baseline on the same test windows, per horizon: ``{horizon: {method: metrics}}``; each learned
    row's metrics also say which epoch its run kept (``checkpoint``, :func:`kept_checkpoint`)."""
    def canonical(row: str, h: float) -> str:
        exp.model(row, h)
        return "canonical"

    train = train or canonical
    runs = {f"{h:g}": {row: train(row, h) for row in exp.config.rows} for h in exp.config.horizons}
    results = {f"{h:g}": exp.score(runs[f"{h:g}"], h, baselines=BASELINES + PEER_BASELINES)
               for h in exp.config.horizons}
    for h in exp.config.horizons:
        for row, training in runs[f"{h:g}"].items():
            results[f"{h:g}"][row]["checkpoint"] = kept_checkpoint(exp.run_dir(row, h, training))
    return results


def write_table1(out: Path, results: dict, sensor_px: tuple[int, int]) -> dict[str, Path]:
    """results.json, table1.md (with its uncertainty companion and the quoted rows), table1.tex and a
    reliability diagram per method under figures/; returns {method: diagram path}."""
    write_json(out / "results.json", results)
    diagrams = reliability_diagrams(out / "figures", results)
    write_text(out / "table1.md", table1_markdown(results, sensor_px) + "\n" + checkpoints_markdown(results) + "\n"
               + uncertainty_markdown(results) + "\n" + quoted_markdown() + "\n" + diagrams_markdown(diagrams, out))
    write_text(out / "table1.tex", table1_latex(results))
    return diagrams


def reliability_diagrams(folder: Path, results: dict) -> dict[str, Path]:
    """One reliability diagram per method that has an uncertainty: ``folder/reliability_<method>.png``."""
    return {m: reliability_diagram(folder / f"reliability_{m}.png",
                                   {h: r[m]["reliability"] for h, r in results.items()}, reliability_title(m))
            for m in reliability_methods(results)}


def diagrams_markdown(diagrams: dict[str, Path], out: Path) -> str:
    """The reliability diagrams as Markdown images, relative to ``out``."""
    return "".join(f"![reliability, {m}]({p.relative_to(out)})\n" for m, p in diagrams.items())


def scaled(name: str, **changes) -> ExperimentConfig:
    """A named scale (paper | small | demo) with fields changed."""
    return replace(SCALES[name], **changes)
