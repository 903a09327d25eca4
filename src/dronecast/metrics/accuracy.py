"""How close a box forecast is (docs/protocol.md: Metrics, Tuning objective): ADE/FDE of the box and
of its centre, mIoU, per-step curves, and the paper's tuning objective J, in pixels of the sensor
(FRED: 1280×720; an imported root: its own, carried by its windows' frame).

Metrics take normalized centre-size boxes [N,T,4] and return torch values, so the same code scores a
forecast and is the differentiable objective the filters are fitted on and a trained row's checkpoint
is chosen by. Nothing here knows a filter or a model: it sits below both.
"""

from __future__ import annotations

import numpy as np
import torch

from dronecast.boxes import in_pixels
from dronecast.constants import J_ADE_WEIGHT, J_IOU_WEIGHT
from dronecast.datasets.root import FRED_SENSOR_PX


def box_iou(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """IoU of center-size boxes [...,4] (any consistent unit); 0 where the union is 0.

    A negative width or height (possible for an unclamped extrapolation) counts as 0.
    """
    def corners(b):
        half = b[..., 2:].clamp(min=0) / 2
        return b[..., :2] - half, b[..., :2] + half

    p_lo, p_hi = corners(pred)
    t_lo, t_hi = corners(true)
    overlap = (torch.minimum(p_hi, t_hi) - torch.maximum(p_lo, t_lo)).clamp(min=0).prod(-1)
    union = (p_hi - p_lo).prod(-1) + (t_hi - t_lo).prod(-1) - overlap
    return torch.where(union > 0, overlap / union.clamp(min=torch.finfo(union.dtype).tiny), torch.zeros_like(union))


def step_errors(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                ) -> dict[str, torch.Tensor]:
    """Per window and step [N,T]: center error, box (4-vector) error in px, and IoU."""
    p, t = in_pixels(pred, sensor_px), in_pixels(true, sensor_px)
    return {
        "center_px": torch.linalg.vector_norm(p[..., :2] - t[..., :2], dim=-1),
        "bb_px": torch.linalg.vector_norm(p - t, dim=-1),
        "iou": box_iou(p, t),
    }


def window_ade_center_px(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                         ) -> torch.Tensor:
    """Each window's own ADE_C [N] (px): its mean centre error over the future steps."""
    return torch.linalg.vector_norm(in_pixels(pred - true, sensor_px)[..., :2], dim=-1).mean(-1)


def curve_metrics(curves: dict) -> dict:
    """ADE/FDE (box and center, px) and mIoU from per-step mean curves [T] (:func:`metric_curves`' keys;
    tensors or arrays): the mean over the steps, the last step."""
    mean = (lambda v: v.mean()) if isinstance(curves["bb_px"], torch.Tensor) else (lambda v: float(np.mean(v)))
    return {
        "ade_bb_px": mean(curves["bb_px"]),
        "fde_bb_px": curves["bb_px"][-1],
        "ade_center_px": mean(curves["center_px"]),
        "fde_center_px": curves["center_px"][-1],
        "miou": mean(curves["iou"]),
    }


def forecast_metrics(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                     ) -> dict[str, torch.Tensor]:
    """ADE/FDE (box and center, px) and mIoU over windows and future steps; tensors of shape []."""
    return curve_metrics(metric_curves(pred, true, sensor_px))


def metric_curves(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                  ) -> dict[str, torch.Tensor]:
    """Per-horizon-step curves [T]: mean center error, box error (px) and IoU at each future step."""
    return {name: v.mean(0) for name, v in step_errors(pred, true, sensor_px).items()}


def summarize(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> dict[str, float]:
    """:func:`forecast_metrics` as plain floats plus the window count (the results-JSON entry)."""
    with torch.no_grad():
        out = {k: float(v) for k, v in forecast_metrics(pred, true, sensor_px).items()}
    out["windows"] = int(pred.shape[0])
    return out


def kalman_objective(pred: torch.Tensor, true: torch.Tensor, sensor_px: tuple[int, int] = FRED_SENSOR_PX
                     ) -> torch.Tensor:
    """The paper's tuning objective J = FDE_C + 0.25·ADE_C − 100·mIoU (px)."""
    return objective_j(forecast_metrics(pred, true, sensor_px))


def objective_j(metrics: dict):
    """J = FDE_C + 0.25·ADE_C − 100·mIoU of a metrics dict (floats or tensors): the filters' tuning
    objective, and what a trained row's checkpoint is chosen on."""
    return metrics["fde_center_px"] + J_ADE_WEIGHT * metrics["ade_center_px"] - J_IOU_WEIGHT * metrics["miou"]
