"""Forecasters shipped with dronecast: finished run folders under ``dronecast/pretrained/``, each
described by a model card in docs/pretrained.md (data, license, measured tables in and out of domain).

Every command that takes a run folder (``evaluate``, ``show``, ``export``) also takes one of these
names, and ``Forecaster.from_pretrained(NAME)`` loads one. Nothing here imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dronecast.constants import RUN_FILE
from dronecast.errors import DronecastError

PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"


@dataclass(frozen=True)
class Pretrained:
    """One shipped forecaster: what camera it is for, what it learned from, what it measured."""

    name: str
    camera: str
    trained_on: str
    measured: str

    @property
    def run(self) -> Path:
        return PRETRAINED_DIR / self.name


CATALOGUE = {p.name: p for p in (
    Pretrained("anti-uav410-mlp-0.8", "ground-based thermal camera following a drone, 640×512 px at 25 Hz",
               "Anti-UAV410 (MIT): 160 train sequences; its val part chose the checkpoint and calibrated",
               "0.8 s ADE_C 0.607× the CV filter on 40 held-out sequences (mIoU 0.475 vs 0.439); on real FRED "
               "(another camera and rate) it abstains: 1.00× CV"),
    Pretrained("fred-synthetic-mlp-0.8", "a static event camera like FRED's, 1280×720 px, boxes at 30 Hz",
               "synthetic FRED only (64 simulated recordings of 60 s, seed 7); no real recording",
               "0.8 s ADE_C 0.803× the CV filter on real FRED recordings 0 and 132 (0.910× behind the outcome "
               "gate, as a Forecaster runs it; mIoU 0.428, gated 0.449, vs 0.445)"),
)}


def pretrained_run(name: str) -> Path:
    """The run folder of a shipped forecaster; an unknown name is a one-line error listing the known ones."""
    if name not in CATALOGUE:
        raise DronecastError(f"no pretrained forecaster {name!r}; 'dronecast pretrained' lists "
                             f"{', '.join(sorted(CATALOGUE))}")
    run = CATALOGUE[name].run
    if not (run / RUN_FILE).is_file():
        raise DronecastError(f"pretrained forecaster {name!r} is missing from this installation", run)
    return run


def resolve_run(text: str | Path) -> Path:
    """A run folder given as a path, or the folder of a pretrained forecaster given by its name."""
    path = Path(text)
    if path.exists() or str(text) not in CATALOGUE:
        return path
    return pretrained_run(str(text))


def is_pretrained(run: Path) -> bool:
    """Whether ``run`` is a shipped forecaster's folder (read-only: never written into)."""
    return any(Path(run).resolve() == p.run.resolve() for p in CATALOGUE.values())
