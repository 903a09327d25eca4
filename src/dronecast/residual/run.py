"""A run folder, read and written in one place: what each file is, the checks that make a foreign
or hand-edited one a one-line error, and a finished run loaded ready to forecast.

``run.json`` (:func:`run_description`: model, its CV filter, training settings, data, and the
sensor and label rate it was trained at), ``metrics.jsonl`` (one line per epoch), ``last.pt`` (the
resume state), ``best.pt`` (the chosen weights), ``finished.json`` (the best train-eval metrics),
``scale.pt`` and ``uncertainty.json`` (the scale head and its calibration,
:mod:`dronecast.residual.scale`). Every checkpoint loads with ``weights_only=True``.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dronecast.configs import TrainConfig
from dronecast.constants import HISTORY_BOXES, RUN_FILE
from dronecast.datasets.root import FRED_FRAME, Frame
from dronecast.errors import NOT_A_RUN, DronecastError
from dronecast.filters.params import PRESETS, KalmanParams, load_kalman_params
from dronecast.filters.predictive import kalman_forecast_std
from dronecast.metrics.uncertainty import Calibration
from dronecast.outputs import read_json
from dronecast.residual.data import ForecastData
from dronecast.residual.model import SEQUENCE_VARIANTS, ResidualConfig, ResidualForecaster
from dronecast.residual.scale import ScaleConfig, ScaleHead
from dronecast.residual.sequence import SequenceForecaster

RUN_VERSION = 2  # 2: input standardization buffers in the checkpoints (the frame in run.json is optional)
# a run folder's files (train.py writes them by these names; RUN_FILE, run.json, is in constants.py for the
# torch-free checks of the CLI and the pretrained catalogue)
BEST_CHECKPOINT = "best.pt"  # the kept epoch's weights
LAST_CHECKPOINT = "last.pt"  # the newest epoch's state, to resume from; removed when the run finishes
METRICS_LOG = "metrics.jsonl"  # one line an epoch
FINISHED = "finished.json"  # best train-eval metrics, written when the last epoch is done
SCALE_FILE = "scale.pt"
UNCERTAINTY_FILE = "uncertainty.json"  # written last: a run with it has its uncertainty
TEST_METRICS = "test_metrics.json"  # ``dronecast train``'s test scores beside the baselines
OWNED = (RUN_FILE, METRICS_LOG, f"{LAST_CHECKPOINT}*", f"{BEST_CHECKPOINT}*", f"{FINISHED}*", "test_metrics*.json",
         f"{SCALE_FILE}*", f"{UNCERTAINTY_FILE}*")


def atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(obj, tmp)
    except (OSError, RuntimeError) as exc:  # torch reports a full disk as a RuntimeError
        tmp.unlink(missing_ok=True)
        raise DronecastError(f"could not write {path.name} ({str(exc).splitlines()[0][:120]}; disk full?): the run "
                             "keeps its last complete checkpoint, rerun with --resume", path.parent) from None
    os.replace(tmp, path)


def load_checkpoint(path: Path, device: str = "cpu", keys: tuple[str, ...] = ("model",)) -> dict:
    """A checkpoint's content, loaded with ``weights_only=True``: tensors and plain values only, so a
    crafted file can never run code here. Anything else (a pickle of other objects, a truncated or
    foreign file, a dict without ``keys``) is a one-line error naming the file."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" in str(exc).lower() or "unsupported global" in str(exc).lower():
            raise DronecastError("refused: it holds Python objects besides tensors and plain values, which could "
                                 "run code when loaded; dronecast never writes such files (a crafted or foreign "
                                 "file: retrain, or ask its author for a plain state dict)", path) from None
        raise DronecastError("not a PyTorch checkpoint (unreadable pickle)", path) from None
    except (OSError, RuntimeError, EOFError, ValueError, KeyError, AttributeError) as exc:
        reason = str(exc).splitlines()[0][:120] if str(exc).strip() else ("empty file" if isinstance(exc, EOFError)
                                                                           else type(exc).__name__)
        raise DronecastError(f"unreadable checkpoint ({reason}): truncated or not written by dronecast", path) from None
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise DronecastError(f"not a dronecast checkpoint (no {', '.join(missing)})", path)
    if not isinstance(state["model"], dict) or not all(isinstance(v, torch.Tensor) for v in state["model"].values()):
        raise DronecastError("not a dronecast checkpoint (its model entry is not a dict of tensors)", path)
    return state


def run_description(model_config: ResidualConfig, kalman: KalmanParams, config: TrainConfig, source: dict,
                    frame: Frame = FRED_FRAME) -> dict:
    """``run.json``: what a run is (model, its CV filter, training settings, data) and the sensor and
    label rate of the windows it was trained on."""
    return {"version": RUN_VERSION, "model": model_config.as_dict(), "kalman": kalman.values(),
            "train": asdict(config), "source": source,
            "frame": {"sensor_px": list(frame.sensor_px), "label_period_s": frame.label_period_s}}


def run_frame(desc: dict) -> Frame:
    """The sensor and label rate a run was trained at (runs from before the field: FRED's)."""
    f = desc.get("frame")
    return FRED_FRAME if f is None else Frame(tuple(int(v) for v in f["sensor_px"]), float(f["label_period_s"]))


def read_run_description(run_dir: str | Path) -> dict:
    """A run folder's ``run.json``, checked: every field this dronecast reads is there and valid (a
    hand-edited or foreign file is a one-line error naming it)."""
    desc_path = Path(run_dir) / RUN_FILE
    if not desc_path.is_file():
        raise DronecastError(NOT_A_RUN, run_dir)
    desc = read_json(desc_path)
    if not isinstance(desc, dict) or desc.get("version") != RUN_VERSION:
        found = desc.get("version") if isinstance(desc, dict) else None
        raise DronecastError(f"run written by format version {found}, this dronecast reads {RUN_VERSION}; "
                             "train again", desc_path)
    try:
        ResidualConfig(**desc["model"])
        run_cv_filter(desc)
        TrainConfig(**desc["train"])
        run_frame(desc)
        if not isinstance(desc["source"], dict):
            raise TypeError("source is not an object")
    except DronecastError as exc:
        raise DronecastError(f"invalid run description: {exc.reason}", desc_path) from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        what = f"no field {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0][:120]
        raise DronecastError(f"invalid run description ({what}): hand-edited or not written by dronecast",
                             desc_path) from None
    return desc


def load_model(run_dir: str | Path, checkpoint: str = BEST_CHECKPOINT) -> tuple[ResidualForecaster, dict]:
    """The model of a run folder, with the weights of ``checkpoint``; errors say what is wrong."""
    run_dir = Path(run_dir)
    desc = read_run_description(run_dir)
    model = build_forecaster(ResidualConfig(**desc["model"]), run_cv_filter(desc),
                             desc["train"]["horizon_steps"])
    path = run_dir / checkpoint
    if not path.is_file():
        raise DronecastError(f"no {checkpoint}: the run has not finished an epoch", run_dir)
    load_weights(model, load_checkpoint(path)["model"], path)
    return model, desc


def load_weights(module: torch.nn.Module, weights: dict, path: Path) -> None:
    """``module.load_state_dict(weights)``; weights of another model are a one-line error naming ``path``."""
    try:
        module.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        name = getattr(getattr(module, "config", None), "name", type(module).__name__)
        raise DronecastError(f"checkpoint does not fit model {name}: {str(exc).splitlines()[0][:160]}",
                             path) from None


def build_forecaster(config: ResidualConfig, kalman: KalmanParams, horizon_steps: int) -> torch.nn.Module:
    """The model of a row: a residual forecaster on the CV filter ``kalman``, or one of FRED's
    sequence baselines (no filter) with heads for ``horizon_steps`` future boxes."""
    if config.variant in SEQUENCE_VARIANTS:
        return SequenceForecaster(config, horizon_steps)
    return ResidualForecaster(config, kalman)


def run_finished(run_dir: str | Path) -> bool:
    """Whether a run folder holds a finished run (its best checkpoint chosen and its uncertainty
    fitted, :mod:`dronecast.residual.scale`: nothing to resume)."""
    run_dir = Path(run_dir)
    return (run_dir / FINISHED).is_file() and (run_dir / BEST_CHECKPOINT).is_file() and has_uncertainty(run_dir)


def kept_checkpoint(run_dir: str | Path) -> dict:
    """Which epoch a finished run kept: ``{"epoch": E, "epochs": N, "train_eval_j": J, "untrained": U}``.
    Epoch 0 is the untrained model: U = "cv" for a residual row (its residual is zero: the CV filter's
    own forecasts), "last box" for FRED's sequence models (their heads start by holding the last box)."""
    finished = read_json(Path(run_dir) / FINISHED)
    desc = read_run_description(run_dir)
    untrained = "last box" if desc["model"]["variant"] in SEQUENCE_VARIANTS else "cv"
    try:
        return {"epoch": int(finished["epoch"]), "epochs": int(desc["train"]["epochs"]),
                "train_eval_j": float(finished["j"]), "untrained": untrained}
    except (KeyError, TypeError, ValueError):
        raise DronecastError("no kept epoch and train-eval J in it: not written by this dronecast",
                             Path(run_dir) / FINISHED) from None


def has_uncertainty(run_dir: str | Path) -> bool:
    return (Path(run_dir) / UNCERTAINTY_FILE).is_file() and (Path(run_dir) / SCALE_FILE).is_file()


def load_scale_head(run_dir: str | Path) -> tuple[ScaleHead, Calibration]:
    run_dir = Path(run_dir)
    if not has_uncertainty(run_dir):
        raise DronecastError("this run has no uncertainty yet (no scale.pt / uncertainty.json): rerun "
                             "'dronecast train' with --resume to fit it", run_dir)
    path = run_dir / SCALE_FILE
    state = load_checkpoint(path, keys=("model", "config", "horizon_steps"))
    try:
        head = ScaleHead(int(state["horizon_steps"]), ScaleConfig(**state["config"]))
    except (TypeError, ValueError) as exc:
        raise DronecastError(f"unreadable scale head ({str(exc).splitlines()[0][:120]})", path) from None
    load_weights(head, state["model"], path)
    record_path = run_dir / UNCERTAINTY_FILE
    record = read_json(record_path)
    if not isinstance(record, dict) or not isinstance(record.get("calibration"), dict):
        raise DronecastError("no calibration in it: not written by dronecast", record_path)
    return head, Calibration.from_dict(record["calibration"], record_path, steps=head.net[-1].out_features // 4)


@dataclass
class TrainedRow:
    """A finished run ready to forecast: the row's model, its scale head and calibration, and the CV
    filter the head scales (the run's)."""

    model: nn.Module
    head: ScaleHead
    calibration: Calibration
    kalman: KalmanParams
    horizon_steps: int
    device: str = "cpu"
    frame: Frame = FRED_FRAME  # the sensor and label rate it was trained at

    @classmethod
    def load(cls, run_dir: str | Path, device: str = "cpu") -> TrainedRow:
        model, desc = load_model(run_dir)
        head, calibration = load_scale_head(run_dir)
        model.to(device).eval()
        return cls(model, head.to(device).eval(), calibration, run_cv_filter(desc),
                   int(desc["train"]["horizon_steps"]), device, run_frame(desc))

    @property
    def history_boxes(self) -> int:
        """The boxes a forecast reads, the last one included: a sequence row's tokens, a residual row's
        training windows (its CV filter runs over all of them, whatever its φ_h reaches): 13 by default."""
        return int(getattr(self.model, "history_len", HISTORY_BOXES))

    @property
    def image(self) -> str | None:
        """The event input the row reads (cstr | ef), or None."""
        return self.model.config.image

    def forecast(self, history_boxes: torch.Tensor, history_t_s: torch.Tensor, future_t_s: torch.Tensor,
                 image: torch.Tensor | None = None, cv_std: torch.Tensor | None = None,
                 state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(boxes, calibrated std) [B,T,4], float32 on the CPU, for float32 history [B,S,4], [B,S], future
        times [B,T] (s after the last box) and, for CNN rows, cutouts [B,3,64,64] in [0, 1].
        ``cv_std``: the CV filter's std at those times, and ``state`` its final state [B,4,2] (a residual
        row's start), when the caller has them."""
        with torch.no_grad():
            d = self.device
            args = (history_boxes.to(d), history_t_s.to(d), future_t_s.to(d), None if image is None else image.to(d))
            if state is not None and isinstance(self.model, ResidualForecaster):
                mean = self.model.rollout(state.to(d).float(), *args)
            else:
                mean = self.model(*args)
            base = cv_std if cv_std is not None else kalman_forecast_std(history_t_s.double(), future_t_s.double(),
                                                                         self.kalman)
            base = base.float()
            std = self.head(history_boxes.to(d), history_t_s.to(d), mean, base.to(d))
            mean, std = mean.cpu(), std.cpu()
        return mean, self.calibration.apply(std, mean)


def predict_distribution(run_dir: str | Path, data: ForecastData, device: str = "cpu", batch_size: int = 1024
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """A run's forecasts for all windows of ``data``, in order: (boxes [N,T,4], calibrated std
    [N,T,4]), float32 on the CPU, normalized units."""
    row = TrainedRow.load(run_dir, device)
    means, stds = [], []
    for start in range(0, len(data), batch_size):
        b = data.batch(np.arange(start, min(start + batch_size, len(data))))
        mean, std = row.forecast(b["history_boxes"], b["history_t_s"], b["future_t_s"], b.get("image"))
        means.append(mean)
        stds.append(std)
    if not means:
        empty = torch.zeros(0, data.windows.future_steps, 4)
        return empty, empty.clone()
    return torch.cat(means), torch.cat(stds)


def run_inputs(run: Path) -> tuple[Path, ...]:
    """The files of a run folder that evaluating or exporting it reads (never to be written over)."""
    return tuple(Path(run) / name for name in (RUN_FILE, BEST_CHECKPOINT, SCALE_FILE, UNCERTAINTY_FILE))


def run_cv_filter(desc: dict) -> KalmanParams:
    """The CV filter a run's row corrects, from its ``run.json`` (``kalman``)."""
    return KalmanParams(model="cv", **desc["kalman"])


def run_kalman_params(run_dir: str | Path, desc: dict) -> dict[str, KalmanParams]:
    """The filter sets scored beside a run's row: its ``kalman_params`` (a preset, a path, or a path
    relative to the run folder, as a shipped forecaster holds its own); a run trained from the library
    on windows (no parameter source recorded): the CV filter it corrects."""
    name = desc.get("source", {}).get("kalman_params")
    if name is None:
        return {"cv": run_cv_filter(desc)}
    beside = Path(run_dir) / str(name)
    return load_kalman_params(str(beside) if name not in PRESETS and beside.is_file() else name)
