"""Forecast metrics in pixels of the 1280×720 frame (SPEC §3), batched over windows.

Inputs are normalized center-size boxes [N,T,4]; outputs are torch scalars (or [T] curves)
so the same code serves evaluation and the differentiable fitting objective.
"""

from __future__ import annotations

import torch

from dronecast.fred.annotations import FRAME_HEIGHT_PX, FRAME_WIDTH_PX


def to_pixels(boxes: torch.Tensor) -> torch.Tensor:
    """Normalized (cx, cy, w, h) [...,4] → pixels."""
    scale = torch.tensor([FRAME_WIDTH_PX, FRAME_HEIGHT_PX, FRAME_WIDTH_PX, FRAME_HEIGHT_PX], dtype=boxes.dtype,
                         device=boxes.device)
    return boxes * scale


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


def step_errors(pred: torch.Tensor, true: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per window and step [N,T]: center error, box (4-vector) error in px, and IoU."""
    p, t = to_pixels(pred), to_pixels(true)
    return {
        "center_px": torch.linalg.vector_norm(p[..., :2] - t[..., :2], dim=-1),
        "bb_px": torch.linalg.vector_norm(p - t, dim=-1),
        "iou": box_iou(p, t),
    }


def forecast_metrics(pred: torch.Tensor, true: torch.Tensor) -> dict[str, torch.Tensor]:
    """ADE/FDE (box and center, px) and mIoU over windows and future steps; tensors of shape []."""
    e = step_errors(pred, true)
    return {
        "ade_bb_px": e["bb_px"].mean(),
        "fde_bb_px": e["bb_px"][:, -1].mean(),
        "ade_center_px": e["center_px"].mean(),
        "fde_center_px": e["center_px"][:, -1].mean(),
        "miou": e["iou"].mean(),
    }


def metric_curves(pred: torch.Tensor, true: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-horizon-step curves [T]: mean center error, box error (px) and IoU at each future step."""
    return {name: v.mean(0) for name, v in step_errors(pred, true).items()}


def summarize(pred: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    """:func:`forecast_metrics` as plain floats plus the window count (the results-JSON entry)."""
    with torch.no_grad():
        out = {k: float(v) for k, v in forecast_metrics(pred, true).items()}
    out["windows"] = int(pred.shape[0])
    return out


def kalman_objective(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """The paper's tuning objective J = FDE_C + 0.25·ADE_C − 100·mIoU (px)."""
    m = forecast_metrics(pred, true)
    return m["fde_center_px"] + 0.25 * m["ade_center_px"] - 100.0 * m["miou"]
