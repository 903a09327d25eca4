"""The root a command reads: where its recordings are, how they are split, and the sensor and
label clock their boxes are on.

A FRED root (real, or written by ``dronecast synth``) has no description file: its sensor is the
1280×720 EVK4 and its labels come at ~30 Hz. A root written by ``dronecast import`` describes
itself in ``dronecast_root.json`` (:mod:`dronecast.datasets.imports`): its own sensor size and
label rate, and possibly a ``train_eval_split.txt`` that replaces the 20 % folder holdout.
Everything downstream takes these from :class:`Root`, never from the FRED constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from dronecast.constants import LABEL_PERIOD_S, SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.errors import DronecastError

FRED_SENSOR_PX = (SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX)
ROOT_FILE = "dronecast_root.json"
ROOT_FORMAT = 1
SYNTHETIC_MARKER = "dronecast_synthetic.json"  # written by ``dronecast synth`` at the root it makes
GAP_PERIODS = 1.5  # a step longer than this many label periods is a gap in a track


@dataclass(frozen=True)
class Frame:
    """The sensor (width, height px) and label period (s) that boxes and their times are on."""

    sensor_px: tuple[int, int] = FRED_SENSOR_PX
    label_period_s: float = LABEL_PERIOD_S

    def __post_init__(self) -> None:
        w, h = self.sensor_px
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise DronecastError(f"a sensor size is two positive integers (px), got {self.sensor_px}")
        if not (math.isfinite(self.label_period_s) and self.label_period_s > 0):
            raise DronecastError(f"a label period is a positive number of seconds, got {self.label_period_s}")

    @property
    def label_rate_hz(self) -> float:
        return 1.0 / self.label_period_s

    @property
    def max_step_us(self) -> int:
        """The longest step between two boxes of one track segment (longer: a gap), µs."""
        return int(GAP_PERIODS * self.label_period_s * 1e6)

    def horizon_steps(self, horizon_s: float) -> int:
        """Future boxes in a horizon at this label rate: 0.8 s → 24 at FRED's 30 Hz, 20 at 25 Hz."""
        steps = int(round(horizon_s / self.label_period_s)) if math.isfinite(horizon_s) else 0
        if steps < 1 or abs(steps * self.label_period_s - horizon_s) > 1e-3:
            raise DronecastError(f"horizon {horizon_s} s is not a positive multiple of the label period "
                                 f"{self.label_period_s:.6g} s ({self.label_rate_hz:g} Hz; e.g. 0.4 or 0.8)")
        return steps

    def periods_in(self, seconds: float) -> int:
        """The label periods nearest to ``seconds`` (at least 1), for spans that need not be a multiple
        of the period: 0.8 s → 24 at 30 Hz, 20 at 25 Hz; 0.1 s → 3 at 30 Hz."""
        return max(1, round(seconds / self.label_period_s))


FRED_FRAME = Frame()


@dataclass(frozen=True)
class Root:
    """A root folder and what it is: ``name`` ("FRED", "synthetic FRED", or an import's source),
    its ``frame`` and the description an import wrote (None for FRED)."""

    path: Path
    name: str
    frame: Frame
    description: dict | None = None

    @classmethod
    def open(cls, path: str | Path) -> Root:
        """The root at ``path``: FRED's frame unless ``dronecast_root.json`` describes another."""
        path = Path(path)
        if not path.is_dir():
            raise DronecastError("root folder not found", path)
        described = path / ROOT_FILE
        if not described.is_file():
            name = "synthetic FRED" if (path / SYNTHETIC_MARKER).is_file() else "FRED"
            return cls(path, name, FRED_FRAME)
        from dronecast.outputs import read_json

        d = read_json(described)
        try:
            if d["format"] != ROOT_FORMAT:
                raise DronecastError(f"root description of format {d['format']}, this dronecast reads {ROOT_FORMAT}")
            w, h = d["sensor_px"]
            frame = Frame((int(w), int(h)), 1.0 / float(d["label_rate_hz"]))
            name = str(d["source"])
        except DronecastError as exc:
            raise DronecastError(exc.reason, described) from None
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:
            what = f"no {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0][:100]
            raise DronecastError(f"invalid root description ({what}): written by 'dronecast import'?",
                                 described) from None
        return cls(path, name, frame, d)

    def recordings(self) -> dict[int, Path]:
        """Every recording: id → folder (either of FRED's layouts)."""
        from dronecast.datasets.fred.layout import find_recordings

        return find_recordings(self.path)

    def split(self, part: str, split: str = "canonical") -> dict[int, Path] | None:
        """The recordings of a split list's ``part``, in list order: ``train`` or ``test`` (``split``
        ``none``: every recording trains and there is no test part) or ``train-eval`` (None when the root
        has no train-eval list: the train-eval part is then a folder holdout of the train list)."""
        from dronecast.datasets.fred.layout import split_recordings, train_eval_recordings

        if part == "train-eval":
            return train_eval_recordings(self.path, split)
        return split_recordings(self.path, split, part)

    def __str__(self) -> str:
        return str(self.path)
