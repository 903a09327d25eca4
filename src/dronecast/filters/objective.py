"""The tuning objective of the CV filter as one fused kernel, with its analytic gradient.

J = FDE_C + 0.25·ADE_C − 100·mIoU of the CV forecast b_k = clamp(p + v·t_k, 0, 1) needs, per
window and step, a centre error and an IoU. In torch that is dozens of passes over [N,T,4]
tensors (forward and backward); here it is one numba loop that returns J and dJ/d(state), so
that fitting on 160k windows takes seconds per hundred steps. The torch expression in
:mod:`dronecast.metrics.accuracy` is the reference it is tested against. IoU is scale-invariant per
axis, so it is computed in normalized units.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from dronecast.constants import J_ADE_WEIGHT, J_IOU_WEIGHT
from dronecast.datasets.root import FRED_SENSOR_PX


@numba.njit(cache=True, fastmath=False)
def _window_objective(state, t_s, truth, grad, width_px, height_px):
    """j of one window (state [4,2], t_s [T], truth [T,4]) on a width_px × height_px sensor; writes
    dj/dstate into grad [4,2]."""
    n_steps = t_s.shape[0]
    for c in range(4):
        grad[c, 0] = 0.0
        grad[c, 1] = 0.0
    total = 0.0
    box = np.empty(4)
    live = np.empty(4)  # 1 where the clamp passes the gradient (inclusive, as torch.clamp)
    gbox = np.empty(4)
    for k in range(n_steps):
        t = t_s[k]
        for c in range(4):
            u = state[c, 0] + state[c, 1] * t
            live[c] = 1.0 if (u >= 0.0 and u <= 1.0) else 0.0
            box[c] = min(max(u, 0.0), 1.0)
            gbox[c] = 0.0
        # centre error in px: weight 0.25/T for ADE, plus 1 at the last step for FDE
        w_err = J_ADE_WEIGHT / n_steps + (1.0 if k == n_steps - 1 else 0.0)
        dx = (box[0] - truth[k, 0]) * width_px
        dy = (box[1] - truth[k, 1]) * height_px
        err = math.sqrt(dx * dx + dy * dy)
        total += w_err * err
        if err > 0.0:
            gbox[0] += w_err * dx * width_px / err
            gbox[1] += w_err * dy * height_px / err
        # IoU, weight −100/T
        w_iou = -J_IOU_WEIGHT / n_steps
        pw, ph = max(box[2], 0.0), max(box[3], 0.0)
        tw, th = max(truth[k, 2], 0.0), max(truth[k, 3], 0.0)
        px1, px2 = box[0] - pw / 2, box[0] + pw / 2
        py1, py2 = box[1] - ph / 2, box[1] + ph / 2
        tx1, tx2 = truth[k, 0] - tw / 2, truth[k, 0] + tw / 2
        ty1, ty2 = truth[k, 1] - th / 2, truth[k, 1] + th / 2
        ow = min(px2, tx2) - max(px1, tx1)
        oh = min(py2, ty2) - max(py1, ty1)
        inter = ow * oh if (ow > 0.0 and oh > 0.0) else 0.0
        area_p = (px2 - px1) * (py2 - py1)
        union = area_p + tw * th - inter
        if union > 0.0:
            total += w_iou * inter / union
            d_inter = w_iou * (area_p + tw * th) / (union * union)
            d_area = -w_iou * inter / (union * union)
            # area_p = pw·ph
            if box[2] > 0.0:
                gbox[2] += d_area * ph
            if box[3] > 0.0:
                gbox[3] += d_area * pw
            if inter > 0.0:
                # ∂inter/∂(px1, px2, py1, py2): the pred corner counts where it is the binding one
                g_px2 = oh if px2 < tx2 else 0.0
                g_px1 = -oh if px1 > tx1 else 0.0
                g_py2 = ow if py2 < ty2 else 0.0
                g_py1 = -ow if py1 > ty1 else 0.0
                gbox[0] += d_inter * (g_px1 + g_px2)
                gbox[1] += d_inter * (g_py1 + g_py2)
                if box[2] > 0.0:
                    gbox[2] += d_inter * 0.5 * (g_px2 - g_px1)
                if box[3] > 0.0:
                    gbox[3] += d_inter * 0.5 * (g_py2 - g_py1)
        for c in range(4):
            g = gbox[c] * live[c]
            grad[c, 0] += g
            grad[c, 1] += g * t
    return total


@numba.njit(parallel=True, cache=True)
def _objective_batch(state, t_s, truth, grad, width_px, height_px):
    n = state.shape[0]
    per_window = np.empty(n)
    for i in numba.prange(n):
        per_window[i] = _window_objective(state[i], t_s[i], truth[i], grad[i], width_px, height_px)
    return per_window


class _CVObjective(torch.autograd.Function):
    @staticmethod
    def forward(ctx, state, future_t_s, future_boxes, sensor_px):
        s = state.detach().double().contiguous().numpy()
        grad = np.empty_like(s)
        per_window = _objective_batch(s, future_t_s.double().contiguous().numpy(),
                                      future_boxes.double().contiguous().numpy(), grad, float(sensor_px[0]),
                                      float(sensor_px[1]))
        n = max(len(s), 1)
        ctx.save_for_backward(torch.from_numpy(grad / n).to(state.dtype))
        return state.new_tensor(per_window.sum() / n)

    @staticmethod
    def backward(ctx, grad_out):
        (grad,) = ctx.saved_tensors
        return grad_out * grad, None, None, None


def cv_forecast_objective(state: torch.Tensor, future_t_s: torch.Tensor, future_boxes: torch.Tensor,
                          sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> torch.Tensor:
    """J of CV forecasts from filtered states [N,4,2] at future times [N,T] (s after the last box)
    against true boxes [N,T,4], in px of a ``sensor_px`` (width, height) frame; differentiable in
    ``state``. Equals ``kalman_objective(forecast_states(state, future_t_s), future_boxes, sensor_px)``."""
    return _CVObjective.apply(state, future_t_s, future_boxes, tuple(sensor_px))
