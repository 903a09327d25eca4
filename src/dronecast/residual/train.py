"""Training a residual forecaster (paper's protocol): AdamW (lr 1e-3, weight decay 1e-4), batch 128,
Smooth-L1 on the future boxes, gradient clipping at norm 10, seeded; evaluated on train-eval after
every epoch, the best checkpoint kept: the one with the lowest train-eval J = FDE_C + 0.25 ADE_C −
100 mIoU (px), the paper's own tuning objective, built from the quantities Table 1 reports (the
loss, a robust error of all four box channels, kept epoch 0 on small train-evals where every
trained epoch had the lower ADE_C and J). Beyond the paper, and off at ``--scale paper``: inputs
standardized on the training windows, left-right mirroring, and the untrained model (the CV filter)
as the "epoch 0" candidate.

A run folder holds ``run.json`` (configuration), ``metrics.jsonl`` (one line per epoch),
``last.pt`` (model, optimizer, epoch; written atomically after every epoch while the run is
unfinished), ``best.pt`` and, once the last epoch is done, ``finished.json`` (the best metrics;
``last.pt`` is then removed).
``resume=True`` continues from ``last.pt`` and, since each epoch's shuffle depends only on
(seed, epoch), reaches the same result as an uninterrupted run. Under ``torchrun`` the model runs
in DistributedDataParallel (gloo on CPU, nccl on CUDA); rank 0 evaluates and writes.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from dronecast.boxes import in_pixels
from dronecast.configs import TrainConfig
from dronecast.constants import RUN_FILE
from dronecast.datasets.root import FRED_FRAME, Frame
from dronecast.errors import DronecastError
from dronecast.filters.params import KalmanParams
from dronecast.metrics.accuracy import objective_j, summarize
from dronecast.outputs import json_file, output_folder, read_json, write_json, write_output_files
from dronecast.progress import progress_bar
from dronecast.residual.data import ForecastData, batches, predict
from dronecast.residual.model import ResidualConfig, ResidualForecaster
from dronecast.residual.run import (
    BEST_CHECKPOINT,
    FINISHED,
    LAST_CHECKPOINT,
    METRICS_LOG,
    OWNED,
    SCALE_FILE,
    UNCERTAINTY_FILE,
    atomic_save,
    build_forecaster,
    load_checkpoint,
    load_model,
    load_weights,
    run_cv_filter,
    run_description,
    run_frame,
)
from dronecast.residual.scale import ScaleConfig, fit_scale_head
from dronecast.residual.sequence import PAST_WEIGHT


def rank_device(device: str, env: dict[str, str] | None = None) -> str:
    """The device of this process: under torchrun (``WORLD_SIZE`` > 1) a bare ``cuda`` becomes
    ``cuda:<LOCAL_RANK>``, one GPU per process as PyTorch's DDP conventions have it."""
    env = os.environ if env is None else env
    if int(env.get("WORLD_SIZE", "1")) > 1 and device == "cuda":
        return f"cuda:{int(env.get('LOCAL_RANK', '0'))}"
    return device


def _distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, device), starting the process group when run under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = rank_device(device)
    if world > 1 and not dist.is_initialized():
        if device.startswith("cuda"):
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return (dist.get_rank(), world, device) if world > 1 else (0, 1, device)


def evaluate_model(model: ResidualForecaster, data: ForecastData, device: str = "cpu") -> dict[str, float]:
    """Smooth-L1 loss, J and the forecast metrics (px of the windows' sensor) of ``model`` on ``data``."""
    pred = predict(model, data, device)
    true = torch.from_numpy(data.windows.future_boxes).float()
    metrics = summarize(pred.double(), true.double(), data.windows.frame.sensor_px)
    return {"loss": float(box_loss(pred, true, data.windows.frame)), "j": objective_j(metrics)} | metrics


def box_loss(pred: torch.Tensor, true: torch.Tensor, frame: Frame) -> torch.Tensor:
    """The paper's Smooth-L1 on the future boxes [...,4], in pixels of ``frame``'s sensor. Its switch
    from squared to absolute error sits at 1: on boxes normalized by the frame every error lies far
    below that, and the loss was a plain squared error ruled by the few windows where the target or
    the camera jumps (Anti-UAV410: the median centre error at 0.4 s went from 1.5 px under CV to
    5.9 px, and mIoU from 0.59 to 0.46, while the mean fell). In pixels it is the robust loss it is
    meant to be."""
    return torch.nn.functional.smooth_l1_loss(in_pixels(pred, frame.sensor_px), in_pixels(true, frame.sensor_px))


def train_model(
    run_dir: str | Path, model_config: ResidualConfig, kalman: KalmanParams, train_data: ForecastData,
    eval_data: ForecastData, config: TrainConfig = TrainConfig(), source: dict | None = None,
    resume: bool = False, device: str = "cpu", progress: bool = True, force: bool = False,
    then: Callable[[dict], None] | None = None,
) -> dict:
    """Train (or resume) a run; returns the best train-eval metrics. ``run_dir`` must be new, empty or
    a run folder (``force``: replace the run files there); one writer (rank 0) at a time, holding the
    folder's lock until ``then(best)`` (rank 0's last files of the run) has run too."""
    run_dir = Path(run_dir)
    if len(train_data) == 0 or len(eval_data) == 0:
        raise DronecastError(f"nothing to {'train on' if len(train_data) == 0 else 'choose a checkpoint on'}: "
                             f"{len(train_data)} train and {len(eval_data)} train-eval windows")
    if train_data.windows.frame != eval_data.windows.frame:
        raise DronecastError("train and train-eval windows come from roots with different sensors or label rates")
    config = _with_horizon(config, train_data, eval_data)
    rank, world, device = _distributed(device)
    desc = run_description(model_config, kalman, config, source or {}, train_data.windows.frame)
    args = (run_dir, model_config, kalman, train_data, eval_data, config, resume, device, progress, rank, world)
    if rank != 0:  # rank 0 checks and sets up the folder; the others wait for its word
        status, detail = _from_rank0(world)
        if status == "error":
            raise DronecastError(detail)
        return detail if detail is not None else _train(*args)
    told = False
    try:
        with output_folder(run_dir, "train", OWNED, force, signature=RUN_FILE):
            finished = _setup_run(run_dir, desc, resume)
            _to_ranks(world, ("ok", finished))
            told = True
            best = finished if finished is not None else _train(*args)
            if then is not None:
                then(best)
            return best
    except DronecastError as exc:
        if not told:
            _to_ranks(world, ("error", str(exc)))
        raise


def _with_horizon(config: TrainConfig, train_data: ForecastData, eval_data: ForecastData) -> TrainConfig:
    """``config`` with the future boxes it trains for: the windows' own (None) or those asked, which both
    parts must hold."""
    future = min(train_data.windows.future_steps, eval_data.windows.future_steps)
    steps = future if config.horizon_steps is None else config.horizon_steps
    if steps > future:
        raise DronecastError(f"a horizon of {steps} steps is longer than the windows' {future} future boxes")
    return replace(config, horizon_steps=steps)


def _to_ranks(world: int, message: tuple) -> None:
    if world > 1:
        dist.broadcast_object_list([message], src=0)


def _from_rank0(world: int) -> tuple:
    box = [None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def _setup_run(run_dir: Path, desc: dict, resume: bool) -> dict | None:
    """Check the run folder against this run and write its ``run.json``; returns the best metrics of
    an already finished run (nothing left to train), else None."""
    desc_path = run_dir / RUN_FILE
    if desc_path.is_file():
        old = read_json(desc_path)
        if isinstance(old, dict) and "frame" not in old:  # written before runs recorded their frame: FRED's
            old = old | {"frame": desc["frame"]} if run_frame(desc) == FRED_FRAME else old
        if isinstance(old, dict) and isinstance(old.get("model"), dict) and "image_channels" not in old["model"]:
            old = old | {"model": old["model"] | {"image_channels": ResidualConfig().image_channels}}  # ResNet-18's
        if old != desc:
            raise DronecastError("this run folder holds a run with another configuration; choose a new --out",
                                 desc_path)
        if not resume and ((run_dir / LAST_CHECKPOINT).is_file() or (run_dir / FINISHED).is_file()):
            raise DronecastError("this run folder already has checkpoints; pass --resume to continue", run_dir)
        if (run_dir / FINISHED).is_file():  # resuming a finished run: nothing left to do
            return read_json(run_dir / FINISHED)
    elif resume:
        raise DronecastError("nothing to resume: no run.json here", run_dir)
    write_json(desc_path, desc)
    return None


def _train(run_dir: Path, model_config: ResidualConfig, kalman: KalmanParams, train_data: ForecastData,
           eval_data: ForecastData, config: TrainConfig, resume: bool, device: str, progress: bool, rank: int,
           world: int) -> dict:
    torch.manual_seed(config.seed)
    model = build_forecaster(model_config, kalman, config.horizon_steps).to(device)
    w = train_data.windows  # fitted the same on every rank (each holds all training windows); resuming reloads it
    if config.standardize_inputs:
        model.fit_input_scaling(*(torch.from_numpy(a).float() for a in (w.history_boxes, w.history_t_s,
                                                                         w.future_boxes)))
    if hasattr(model, "fit_input_range"):
        model.fit_input_range(torch.from_numpy(w.history_boxes).float(), torch.from_numpy(w.history_t_s).float(),
                              mirrored=config.mirror)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    start_epoch, best = 0, {"loss": float("inf"), "j": float("inf"), "epoch": -1}
    if resume and (run_dir / LAST_CHECKPOINT).is_file():
        last = run_dir / LAST_CHECKPOINT
        state = load_checkpoint(last, device, keys=("model", "optimizer", "epoch", "best"))
        if not (isinstance(state["epoch"], int) and 0 <= state["epoch"] < config.epochs
                and isinstance(state["best"], dict) and isinstance(state["best"].get("loss"), float)
                and isinstance(state["best"].get("epoch"), int)):
            raise DronecastError(f"not this run's resume state (epoch {state['epoch']!r} of {config.epochs}, or no "
                                 "best metrics)", last)
        load_weights(model, state["model"], last)
        load_weights(optimizer, state["optimizer"], last)
        start_epoch, best = state["epoch"] + 1, state["best"]
        if "j" not in best and "miou" in best:  # resume state from before checkpoints were chosen on J
            best["j"] = objective_j(best)
        if rank == 0:
            _truncate_metrics(run_dir / METRICS_LOG, state["epoch"])
    trained = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    label = f"{model_config.name} {config.horizon_steps * train_data.windows.frame.label_period_s:.1f} s"
    if start_epoch == 0 and config.untrained_candidate and rank == 0:
        # the untrained model is the CV filter itself (zero-initialized head): a candidate like any epoch,
        # so that training that only hurts on the held-out recordings falls back to the filter
        metrics = evaluate_model(model, eval_data, device)
        best = metrics | {"epoch": 0}
        atomic_save({"model": model.state_dict()}, run_dir / BEST_CHECKPOINT)
        with open(run_dir / METRICS_LOG, "w") as f:  # a fresh start: lines of a run killed in epoch 1 go
            f.write(json.dumps({"epoch": 0} | {f"eval_{k}": v for k, v in metrics.items()}) + "\n")
    frame = train_data.windows.frame
    loss_fn = lambda p, t: box_loss(p, t, frame)  # noqa: E731
    for epoch in range(start_epoch, config.epochs):
        model.train()
        t0, seen, total = time.perf_counter(), 0, 0.0
        steps = list(batches(len(train_data), config.batch_size, config.seed, epoch, rank, world))
        bar = progress_bar(steps, desc=f"{label} epoch {epoch + 1}/{config.epochs}", disable=not progress or rank != 0,
                   leave=False)
        for step, index in enumerate(bar):
            b = train_data.batch(index, device)
            if config.mirror:
                b = mirror_batch(b, np.random.default_rng([config.seed, epoch, step, rank]).random(len(index)) < 0.5)
            if model.reconstructs_history:  # FRED's baselines: L_future + 0.5 · L_past
                pred, past = trained(b["history_boxes"], b["history_t_s"], b["future_t_s"], b.get("image"),
                                     with_past=True)
                loss = loss_fn(pred, b["future_boxes"]) + PAST_WEIGHT * loss_fn(past, b["history_boxes"])
            else:
                pred = trained(b["history_boxes"], b["history_t_s"], b["future_t_s"], b.get("image"))
                loss = loss_fn(pred, b["future_boxes"])
            if not torch.isfinite(loss.detach()):
                kept = f"last.pt keeps epoch {epoch}" if epoch else "no epoch had finished"
                raise DronecastError(f"the loss became {loss.item()} at epoch {epoch + 1}, step {step + 1}; stopped "
                                     f"({kept})", run_dir)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            seen += len(index)
            total += float(loss.detach()) * len(index)
            bar.set_postfix(loss=f"{total / seen:.2e}", windows_s=f"{seen / (time.perf_counter() - t0):.0f}")
        if rank != 0:
            dist.barrier()  # rank 0 evaluates and writes this epoch's checkpoint
            continue
        metrics = evaluate_model(model, eval_data, device)
        record = {"epoch": epoch + 1, "train_loss": total / max(seen, 1),
                  "train_windows_per_s": seen * world / (time.perf_counter() - t0)} | \
                 {f"eval_{k}": v for k, v in metrics.items()}
        if metrics["j"] < best.get("j", float("inf")):  # the checkpoint with the lowest train-eval J
            best = metrics | {"epoch": epoch + 1}
            atomic_save({"model": model.state_dict()}, run_dir / BEST_CHECKPOINT)
        # the metrics line before the checkpoint: a kill in between redoes the epoch, and resuming
        # drops the line the redone epoch writes again
        with open(run_dir / METRICS_LOG, "a") as f:
            f.write(json.dumps(record) + "\n")
        atomic_save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch,
                      "best": best}, run_dir / LAST_CHECKPOINT)
        if world > 1:
            dist.barrier()
        if progress:
            print(f"{label} epoch {epoch + 1}/{config.epochs}: train loss {record['train_loss']:.3e}, eval ADE_C "
                  f"{metrics['ade_center_px']:.2f} px, FDE_C {metrics['fde_center_px']:.2f} px")
    if rank == 0:
        # finished: the marker first, then the resume state goes (an optimizer-laden last.pt is 3× best.pt)
        write_json(run_dir / FINISHED, best)
        (run_dir / LAST_CHECKPOINT).unlink(missing_ok=True)
    return best


def mirror_batch(batch: dict[str, torch.Tensor], flip: np.ndarray) -> dict[str, torch.Tensor]:
    """The windows at ``flip`` [B] mirrored left-right: box centres x → 1 − x (history and future) and
    the event cutouts flipped along their width, as the mirrored scene would give them. Motion seen
    from the side is left-right symmetric (gravity is not), so this doubles what one recording shows."""
    mask = torch.from_numpy(flip).to(batch["history_boxes"].device)
    out = dict(batch)
    for key in ("history_boxes", "future_boxes"):
        boxes = batch[key].clone()
        boxes[mask, :, 0] = 1.0 - boxes[mask, :, 0]
        out[key] = boxes
    if "image" in batch:
        out["image"] = torch.where(mask[:, None, None, None], batch["image"].flip(-1), batch["image"])
    return out


def _truncate_metrics(path: Path, last_epoch: int) -> None:
    """Drop metric lines of epochs after the checkpoint's (0-based ``last_epoch``), written before a kill."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except ValueError:  # a line cut by a kill: the epoch is redone
            continue
        if isinstance(record, dict) and record.get("epoch", last_epoch + 2) <= last_epoch + 1:
            keep.append(line)
    path.write_text("".join(line + "\n" for line in keep))


def fit_run_uncertainty(run_dir: str | Path, train: ForecastData, held: ForecastData, device: str = "cpu",
                        config: ScaleConfig = ScaleConfig()) -> dict:
    """Fit a finished run's scale head and calibration (rank 0 only) and write them into the run
    folder; returns the record written to ``uncertainty.json``."""
    run_dir = Path(run_dir)
    model, desc = load_model(run_dir)
    kalman = run_cv_filter(desc)
    head, calibration, record = fit_scale_head(model, kalman, train, held, config, device)
    state = {"model": head.state_dict(), "config": asdict(config), "horizon_steps": desc["train"]["horizon_steps"]}
    record["calibration"] = calibration.as_dict()
    # one set, each file renamed into place (uncertainty.json last, its presence marking the set complete):
    # a kill never leaves a half-written head, nor a head read with another fit's calibration
    write_output_files({run_dir / SCALE_FILE: lambda tmp: torch.save(state, tmp),
                        run_dir / UNCERTAINTY_FILE: json_file(record)}, "train")
    return record
