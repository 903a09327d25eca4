"""Kalman noise parameters (docs/protocol.md, Kalman filters): names, presets, JSON files, log-space vectors."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dronecast.constants import LABEL_PERIOD_S
from dronecast.errors import DronecastError
from dronecast.outputs import read_json

if TYPE_CHECKING:  # torch loads only when a tensor is asked for: the CLI reads the presets at start-up
    import torch

CV_NAMES = (
    "initial_pos_std",
    "initial_size_std",
    "initial_vel_std",
    "process_pos_std",
    "process_size_std",
    "process_vel_std",
    "process_size_vel_std",
    "measurement_pos_std",
    "measurement_size_std",
)
CA_NAMES = CV_NAMES + ("initial_acc_std", "process_acc_std")
MODELS = {"cv": CV_NAMES, "ca": CA_NAMES}


@dataclass(frozen=True)
class KalmanParams:
    """Standard deviations of a CV (8-D) or CA (12-D) box filter, in normalized units and seconds.

    ``model`` is "cv" or "ca"; the CA filter also has ``initial_acc_std`` and ``process_acc_std``
    (acceleration noise is not scaled by Δt, like velocity noise).
    """

    model: str
    initial_pos_std: float
    initial_size_std: float
    initial_vel_std: float
    process_pos_std: float
    process_size_std: float
    process_vel_std: float
    process_size_vel_std: float
    measurement_pos_std: float
    measurement_size_std: float
    initial_acc_std: float | None = None
    process_acc_std: float | None = None

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise DronecastError(f"unknown Kalman model {self.model!r}; expected 'cv' or 'ca'")
        for name in MODELS[self.model]:
            value = getattr(self, name)
            if value is None or not math.isfinite(value) or value <= 0:
                raise DronecastError(f"{self.model} Kalman parameter {name} must be a positive number, got {value}")

    @property
    def names(self) -> tuple[str, ...]:
        return MODELS[self.model]

    @property
    def order(self) -> int:
        """States per box channel: 2 (position, velocity) or 3 (with acceleration)."""
        return 2 if self.model == "cv" else 3

    def values(self) -> dict[str, float]:
        """The parameters by their names (docs/protocol.md, Kalman filters)."""
        return {name: getattr(self, name) for name in self.names}

    def log_std(self, dtype: torch.dtype | None = None) -> torch.Tensor:
        """[P] log standard deviations in ``names`` order (the space the optimizer works in; float64
        unless ``dtype`` is given)."""
        import torch

        return torch.tensor([math.log(v) for v in self.values().values()], dtype=dtype or torch.float64)

    @classmethod
    def from_log_std(cls, model: str, log_std: torch.Tensor) -> KalmanParams:
        values = log_std.detach().double().exp().tolist()
        return cls(model=model, **dict(zip(MODELS[model], values, strict=True)))

    def with_model(self, model: str, **extra: float) -> KalmanParams:
        """The same noise under another model, e.g. CV parameters extended to CA."""
        fields = {k: v for k, v in asdict(self).items() if k != "model"}
        fields.update(extra)
        if model == "cv":
            fields.update(initial_acc_std=None, process_acc_std=None)
        return KalmanParams(model=model, **fields)


# Tuned on FRED's canonical train split by the paper's authors (docs/protocol.md, Kalman filters).
FRED_PAPER_CV = KalmanParams(
    model="cv",
    initial_pos_std=9.6178901e-06,
    initial_size_std=0.020246828,
    initial_vel_std=0.0004936771,
    process_pos_std=4.2104816e-06,
    process_size_std=1.2950349,
    process_vel_std=0.13281414,
    process_size_vel_std=0.003452712,
    measurement_pos_std=0.010384851,
    measurement_size_std=0.11314614,
)
# No CA parameters are published. These were tuned by dronecast itself, with what is today
#   dronecast fit-kalman --data ROOT --model ca --init CV.json
# (then with a --split train-all option, since removed: fits use the train part) where CV.json holds
# only the "cv" set below (so the fit starts from it, with both acceleration stds at 0.05) and ROOT
# the real annotations of FRED recordings 0 and 132 (the real FRED sample the tests use) in its train list (fitted on
# 132, early-stopped on 0). Two recordings are a small sample: refit on the full train split for
# paper-scale work.
FRED_SAMPLE_CA = KalmanParams(
    model="ca",
    initial_pos_std=2.1693227e-06,
    initial_size_std=0.03187878,
    initial_vel_std=0.00011569585,
    process_pos_std=2.5732126e-06,
    process_size_std=2.1440083,
    process_vel_std=0.059250668,
    process_size_vel_std=0.001912279,
    measurement_pos_std=0.0065718037,
    measurement_size_std=0.088787879,
    initial_acc_std=0.01473441,
    process_acc_std=0.2372996,
)

CENTRE_NAMES = ("initial_pos_std", "initial_vel_std", "process_pos_std", "process_vel_std", "measurement_pos_std",
                "measurement_vel_std")


@dataclass(frozen=True)
class CentreKalmanParams:
    """Standard deviations of the centre filter (normalized units and seconds)."""

    initial_pos_std: float
    initial_vel_std: float
    process_pos_std: float
    process_vel_std: float
    measurement_pos_std: float
    measurement_vel_std: float

    def __post_init__(self) -> None:
        for name in CENTRE_NAMES:
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise DronecastError(f"centre Kalman parameter {name} must be a positive number, got {value}")

    def log_std(self, dtype: torch.dtype | None = None) -> torch.Tensor:
        import torch

        return torch.tensor([math.log(getattr(self, n)) for n in CENTRE_NAMES], dtype=dtype or torch.float64)

    @classmethod
    def from_log_std(cls, log_std: torch.Tensor) -> CentreKalmanParams:
        return cls(*(float(v) for v in log_std.detach().exp().tolist()))

    def values(self) -> dict[str, float]:
        return asdict(self)


# The centre filters' set ("centre" plain, "rpm" modulated; none is published): the published CV
# filter's centre noise, and the velocity measurement's spread that two such centres one label period
# apart give (√2 · rp / τ). Fitting it (fit_centre_kalman) on the two real sample recordings (fit on 132,
# early-stopped on 0) did not improve it: validation J 163.306 → 163.306 (2026-12-14).
CENTRE_START = CentreKalmanParams(
    initial_pos_std=FRED_PAPER_CV.initial_pos_std, initial_vel_std=FRED_PAPER_CV.initial_vel_std,
    process_pos_std=FRED_PAPER_CV.process_pos_std, process_vel_std=FRED_PAPER_CV.process_vel_std,
    measurement_pos_std=FRED_PAPER_CV.measurement_pos_std,
    measurement_vel_std=math.sqrt(2) * FRED_PAPER_CV.measurement_pos_std / LABEL_PERIOD_S)

CENTRE_MODELS = ("centre", "rpm")  # plain and RPM-modulated centre filters, one parameter set each
DEFAULT_PRESET = "fred-paper"  # the parameters every command starts from unless told otherwise
PRESETS: dict[str, dict] = {
    DEFAULT_PRESET: {"cv": FRED_PAPER_CV, "ca": FRED_SAMPLE_CA, "centre": CENTRE_START, "rpm": CENTRE_START},
}


def load_kalman_params(source: str | Path) -> dict:
    """Parameters by model from a preset name or a JSON file written by fit-kalman: "cv" and "ca"
    (:class:`KalmanParams`), "centre" and "rpm" (:class:`CentreKalmanParams`, the plain and the
    RPM-modulated centre filter; :mod:`dronecast.filters.rpm_kalman`).

    The file holds ``{"cv": {name: value, …}, "ca": {…}, …}`` (any model may be absent).
    """
    if str(source) in PRESETS:
        return dict(PRESETS[str(source)])
    path = Path(source)
    if not path.is_file():
        raise DronecastError(f"not a preset ({', '.join(PRESETS)}) and no such parameter file", path)
    data = read_json(path)
    names = dict(MODELS) | dict.fromkeys(CENTRE_MODELS, CENTRE_NAMES)
    if not isinstance(data, dict) or not set(data) & set(names):
        raise DronecastError(f"expected a JSON object with parameter sets ({', '.join(names)})", path)
    out: dict = {}
    for model, expected in names.items():
        if model not in data:
            continue
        given = data[model]
        if not isinstance(given, dict):
            raise DronecastError(f'"{model}" must map parameter names to numbers', path)
        missing = [n for n in expected if n not in given]
        unknown = [n for n in given if n not in expected]
        if missing or unknown:
            raise DronecastError(f'"{model}": missing {missing}, unknown {unknown}', path)
        try:
            values = {n: float(given[n]) for n in expected}
            out[model] = CentreKalmanParams(**values) if model in CENTRE_MODELS else KalmanParams(model=model, **values)
        except (TypeError, ValueError):
            raise DronecastError(f'"{model}": parameter values must be numbers', path) from None
        except DronecastError as exc:
            raise DronecastError(exc.reason, path) from None
    return out


def save_kalman_params(path: str | Path, params: dict, meta: dict | None = None) -> None:
    """Write parameters in the format ``load_kalman_params`` reads (plus an optional "meta" entry)."""
    data: dict = {model: p.values() for model, p in params.items()}
    if meta:
        data["meta"] = meta
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
